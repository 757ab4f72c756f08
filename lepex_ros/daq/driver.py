"""``DaqDriver``: the ``daq`` backend, stepped by ``hydraulic_driver`` exactly like the sim backend.

It has :class:`lepex_ros.core.loop.SimDriver`'s interface (``sample``, ``integrate``, ``commit``,
``advance``, ``force_valve``, ``u_now_V``, ``k``, ``meas``) over an :class:`~.device.AnalogDevice`:

- ``commit(u)`` writes the valve output (saturated; non-finite -> 0 V) before the scan of the next
  sample, so the measurement of sample k reports the voltage written for [t_k, t_k+1), as the sim
  does. ``integrate()`` does nothing: the rig's plant runs by itself.
- ``sample()`` scans the inputs and converts them (config/rig_daq.yaml): p_A, p_B in Pa, x_c in m,
  phi in rad; F_L = A1 p_A - A2 p_B (eq. 1's load force from the measured pressures); x_c' and phi'
  by the model-aided alpha-beta filter of :mod:`.velocity` (``filter.velocity_bandwidth_hz``), 0 at
  the first sample; with ``filter.velocity_method: kinematic`` by the model-free kinematic filter
  instead, whose x_c'' the measurement carries (a wearer moves the joint).
- Every scan goes through :class:`~.faults.SensorFaultDetector` (on a device that does not pace
  the plant by its scans, with the time that really passed since the previous good scan, so that
  a late tick of a realtime driver is not taken for a spike). A fault puts the rig in the safe
  state at once (valve output 0 V, valve amplifier and pump enables low) and latches: every later
  commit writes 0 V, until a new DaqDriver (the node's cleanup + configure). A missed scan repeats
  the last good values in the measurement (the valve is already safe then).
- ``enable()`` raises the valve and pump enables (the node calls it at activation); ``force_valve(0)``
  is the safe state (0 V and both enables low).

The device is used from one thread at a time (the node's lock), never from a signal handler.
"""
from __future__ import annotations

import math
import time
from collections import deque
from typing import Optional

from ..core.loop import Measurement
from ..core.params import Config
from .calibration import INPUTS, DaqConfig
from .device import AnalogDevice, DeviceError, SampleMissed
from .faults import SensorFault, SensorFaultDetector
from .velocity import joint_velocity

NAN = float("nan")


class DaqDriver:
    """The rig behind a device, with sensor fault detection (see the module docstring)."""

    def __init__(self, cfg: Config, daq: DaqConfig, device: AnalogDevice, delay_samples: int = 1):
        self.T = cfg.loop.sample_period_s
        self.daq, self.device = daq, device
        self.area_A, self.area_B = cfg.plant.area_A_m2, cfg.plant.area_B_m2
        self.u_limit_V = cfg.plant.valve_voltage_limit_V
        self.cal = tuple(daq.inputs[n] for n in INPUTS)
        self.valve = daq.outputs["valve"]
        self.hold_V = 0.0            # a real rig has no model rest voltage: it starts closed
        self.u_now_V = 0.0
        self.pending = deque([0.0] * (delay_samples - 1))
        self.k = 0
        self.meas = Measurement(true_force_N=NAN, true_spool_A=NAN)
        self.detector = SensorFaultDetector(daq, self.T)
        self.fault: Optional[SensorFault] = None
        self.enabled = False
        self._volts = [0.0] * len(self.cal)
        self._phys = [0.0] * len(self.cal)
        self.velocity_method = daq.filter.velocity_method
        self.velocity = joint_velocity(cfg.plant, self.T, daq.filter)
        self.missed = 0
        self._scan_t: Optional[float] = None     # monotonic time of the last good scan (wall-clock devices)
        device.open()
        self._write_safe()

    # ------------------------------------------------------------------ outputs
    def _write_valve(self, u_V: float) -> None:
        self.device.write_analog((self.valve.to_volts(u_V),))

    def _write_safe(self) -> None:
        self.device.write_analog((self.valve.to_volts(0.0),))
        self.device.write_digital((False, False))
        self.enabled = False

    def enable(self) -> None:
        """Valve amplifier and pump on (refused while a fault is latched)."""
        if self.fault is None:
            self.device.write_digital((True, True))
            self.enabled = True

    def _latch(self, fault: SensorFault) -> None:
        if self.fault is None:
            self.fault = fault
        self.u_now_V = 0.0
        for i in range(len(self.pending)):
            self.pending[i] = 0.0
        try:
            self._write_safe()
        except DeviceError:
            pass       # the device is gone: nothing more can be written; the fault stays latched

    # ------------------------------------------------------------------ the SimDriver interface
    def sample(self) -> Measurement:
        """Scan at t_k into the (reused) measurement; a fault found here makes the rig safe at once."""
        m = self.meas
        m.sample, m.time_s = self.k, self.k * self.T
        m.valve_command_V = self.u_now_V            # written before this scan: held over [t_k, t_k+1)
        try:
            self.device.read_analog(self._volts)
        except SampleMissed as exc:
            self.missed += 1
            fault = self.detector.missed(self.k, str(exc))
        except DeviceError as exc:
            fault = SensorFault("device", "device", self.k, f"failed: {exc}")
        else:
            fault = self._convert(m)
        if fault is not None:
            self._latch(fault)
        return m

    def _convert(self, m: Measurement) -> Optional[SensorFault]:
        v, x = self._volts, self._phys
        for i, c in enumerate(self.cal):
            x[i] = c.gain * v[i] + c.offset
        elapsed = None
        if not self.device.scan_clocked:        # the plant moved on for as long as the scan was late
            now = time.monotonic()
            if self._scan_t is not None:
                elapsed = now - self._scan_t
            self._scan_t = now
        fault = self.detector.check(self.k, v, x, elapsed)
        pa, pb, pos, phi = x
        force = self.area_A * pa - self.area_B * pb
        dphi, dxc = self.velocity.update(phi, pos, force)
        m.pressure_A_Pa, m.pressure_B_Pa, m.force_N = pa, pb, force
        m.cylinder_position_m, m.cylinder_velocity_m_s = pos, dxc
        m.joint_angle_rad, m.joint_velocity_rad_s = phi, dphi
        m.cylinder_accel_m_s2 = self.velocity.cylinder_accel_m_s2     # NaN unless filter.velocity_method kinematic
        return fault

    def integrate(self) -> None:
        """Nothing to do: the rig's plant moves on its own."""

    def commit(self, u_cmd_V: float) -> None:
        """Write the command for the next interval (saturated; non-finite or faulted -> 0 V); move to k+1."""
        u = min(max(u_cmd_V, -self.u_limit_V), self.u_limit_V) if math.isfinite(u_cmd_V) else 0.0
        if self.fault is not None:
            u = 0.0
        self.pending.append(u)
        self.u_now_V = self.pending.popleft()
        try:
            self._write_valve(self.u_now_V)
        except DeviceError as exc:
            self._latch(SensorFault("device", "device", self.k, f"write failed: {exc}"))
        self.k += 1

    def advance(self, u_cmd_V: float) -> None:
        self.commit(u_cmd_V)

    def force_valve(self, u_V: float) -> None:
        """0 V: the safe state now (0 V, enables low); otherwise write ``u_V`` now. Flushes commands in flight."""
        self.u_now_V = u_V
        for i in range(len(self.pending)):
            self.pending[i] = u_V
        try:
            if u_V == 0.0:
                self._write_safe()
            else:
                self._write_valve(u_V)
        except DeviceError as exc:
            self._latch(SensorFault("device", "device", self.k, f"write failed: {exc}"))

    def close(self) -> None:
        """Safe state, then release the device."""
        try:
            self._write_safe()
        except DeviceError:
            pass
        self.device.close()


DEVICES = ("comedi", "emulated")


def make_device(daq: DaqConfig, driver: str = "", socket_path: str = "") -> AnalogDevice:
    """The device of ``daq`` (``driver`` / ``socket_path`` override rig_daq.yaml's); not opened yet."""
    kind = driver or daq.device.driver
    if kind == "emulated":
        from .emulator import EmulatedDevice
        return EmulatedDevice(daq.channels(), socket_path or daq.socket_path(), daq.device.read_timeout_s)
    if kind == "comedi":
        from .comedi import ComediDevice
        d = daq.device
        return ComediDevice(daq.channels(), filename=d.filename, ai_subdevice=d.analog_input_subdevice,
                            ao_subdevice=d.analog_output_subdevice, dio_subdevice=d.digital_subdevice)
    raise ValueError(f"device {kind!r}: unknown; allowed: {', '.join(DEVICES)}")
