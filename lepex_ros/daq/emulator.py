"""The rig emulator: the plant of a scenario behind the DAQ device interface (ROS-free).

:class:`RigEmulator` is the rig as the converters see it: the scenario's plant (``robust``: the
two-chamber plant of [1/6]), transducers calibrated as in ``config/rig_daq.yaml`` (physical ->
volts by the inverse calibration), white noise (``noise_std`` per channel), the 16-bit A/D
(counts, clipped at the rails) and D/A, the valve and pump enables, and injectable sensor faults.

Timing (``clock``):

``scan``  the plant advances exactly one sample period per scan of the inputs: the loop may run at
          any speed (lockstep runs, tests) and the emulator is *scan-clocked*. The D/A output
          written before scan k is latched at scan k and held over [t_k, t_k+1) (as a card's
          scan-synchronous output update); after answering a scan the emulator integrates the next
          interval at once, so the answer to the next scan is immediate.
``wall``  the plant follows the wall clock: at every request (scan or write) it is first integrated
          from its last instant to now with the voltage held, then the request acts, so a write takes
          effect when it is made (as ``comedi_data_write`` does) and a late scan finds the plant
          further on. The scan number is the wall time since the first scan in periods.

Start (``start``, rig_daq.yaml ``emulator.start``): ``valve_closed`` (default) puts the plant at
rest with 0 V on the valve (:func:`~lepex_ros.core.plants.closed_valve_rest`: spool closed, both
chambers at p_s/2, the load force (A1 - A2) p_s/2 = 316 N, the joint where that balances gravity).
Why: the emulator holds 0 V until the first write, as the DaqDriver does (a real rig has no model
rest voltage), so any other start is not a rest: ``held_force`` (the old start, kept as an option)
is the plant at rest holding the scenario's initial force with the spool open (-1.47 mA at 0 N on
``robust``), which the 0 V held over the first samples leaves at once (the measured force went -0.1,
51.7, 111.7, 130.6 N over the first four samples). A real rig pressurised with the valve closed is
at the ``valve_closed`` state when the loop starts.

The valve gets the D/A voltage (through the output calibration) only while both enables are high,
else 0 V (amplifier off / no supply: both leave the valve powerless; the emulator does not model
the pump's pressure decay). Digital writes are recorded with their wall time (``events``).

Injected faults (``FAULT`` strings, :func:`parse_fault`), ``KIND:CHANNEL@SCAN[+N][=VALUE]``:

``stuck``  the channel repeats the counts of scan SCAN-1 (N scans, default for ever)
``open``   open wire: the channel reads count 0, the low rail (N, default for ever)
``spike``  VALUE (physical units, default 5x the channel's max_rate x T) added for N scans (default 1)
``drop``   the scan is not answered with data (N scans, default 1): ``drop@1500`` or ``drop:*@1500+3``

Transport to the driver (:class:`EmulatedDevice` <-> :func:`serve`): an AF_UNIX SOCK_SEQPACKET
socket (reliable, ordered, message-framed), one request -> one reply, little-endian
``<4sHHQ`` headers (magic ``LPXE``, op or status, count, sequence number) and int32 counts.
"""
from __future__ import annotations

import json
import math
import os
import socket
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..core.params import Config
from ..core.plants import closed_valve_rest, make_plant
from ..core.scenarios import get_scenario
from .calibration import DIGITAL, EMULATOR_SCENARIOS, INPUTS, DaqConfig
from .device import AnalogDevice, DeviceChannels, DeviceError, SampleMissed

CLOCKS = ("scan", "wall")
STARTS = ("valve_closed", "held_force")     # the plant's initial state (daq.calibration EmulatorSection.start)
FAULT_KINDS = ("stuck", "open", "spike", "drop")

MAGIC = b"LPXE"
HEADER = struct.Struct("<4sHHQ")
OP_HELLO, OP_SCAN, OP_WRITE_AO, OP_WRITE_DO, OP_INJECT, OP_STATUS = 1, 2, 3, 4, 5, 6
ST_OK, ST_DROPPED, ST_ERROR = 0, 1, 2
MAX_MSG = 65536
SCAN_CLOCKED_TIMEOUT_S = 1.0
# A write (D/A, digital) answered late is a stalled machine, not a failed device: a card's write
# never times out, and a loaded 2-core VM pauses for tens of milliseconds now and then (a 50 ms
# bound here latched a false 'device' fault in a test). Only no answer at all counts.
WRITE_TIMEOUT_S = 1.0


# ----------------------------------------------------------------------------- faults
@dataclass(frozen=True)
class InjectedFault:
    kind: str
    channel: str            # input name, or '*' for drop
    start_scan: int
    n_scans: int            # 0: for ever
    value: float = math.nan

    def active(self, scan: int) -> bool:
        return scan >= self.start_scan and (self.n_scans == 0 or scan < self.start_scan + self.n_scans)


def parse_fault(text: str) -> InjectedFault:
    """``KIND:CHANNEL@SCAN[+N][=VALUE]`` (see the module docstring); ValueError naming the problem."""
    allowed = f"KIND:CHANNEL@SCAN[+N][=VALUE], KIND one of {', '.join(FAULT_KINDS)}, CHANNEL one of {', '.join(INPUTS)}"
    s = text.strip()
    value = math.nan
    if "=" in s:
        s, _, v = s.partition("=")
        try:
            value = float(v)
        except ValueError:
            raise ValueError(f"fault {text!r}: VALUE {v!r} is not a number; allowed: {allowed}") from None
    head, at, when = s.partition("@")
    if not at:
        raise ValueError(f"fault {text!r}: missing @SCAN; allowed: {allowed}")
    kind, _, channel = head.partition(":")
    if kind not in FAULT_KINDS:
        raise ValueError(f"fault {text!r}: unknown kind {kind!r}; allowed: {allowed}")
    if kind == "drop":
        channel = channel or "*"
    elif channel not in INPUTS:
        raise ValueError(f"fault {text!r}: unknown channel {channel!r}; allowed: {allowed}")
    start, plus, n = when.partition("+")
    try:
        start_scan, n_scans = int(start), (int(n) if plus else (1 if kind in ("spike", "drop") else 0))
    except ValueError:
        raise ValueError(f"fault {text!r}: SCAN and N must be integers; allowed: {allowed}") from None
    if start_scan < 0 or n_scans < 0:
        raise ValueError(f"fault {text!r}: SCAN and N must be >= 0; allowed: {allowed}")
    return InjectedFault(kind, channel, start_scan, n_scans, value)


# ----------------------------------------------------------------------------- the rig
class _Log:
    """Per-scan record of what the plant got and did (numpy columns, grown by doubling)."""

    COLUMNS = ("scan", "wall_time_s", "plant_time_s", "valve_applied_V", "dac_V", "valve_enable", "pump_enable",
               "true_force_N", "true_spool_A", "true_pressure_A_Pa", "true_pressure_B_Pa",
               "true_cylinder_position_m", "true_joint_angle_rad", "dropped")

    def __init__(self, capacity: int = 65536):
        self.n = 0
        self.data = np.zeros((capacity, len(self.COLUMNS)))

    def add(self, row: Sequence[float]) -> None:
        if self.n == len(self.data):
            self.data = np.concatenate([self.data, np.zeros_like(self.data)])
        self.data[self.n] = row
        self.n += 1

    def arrays(self) -> dict[str, np.ndarray]:
        return {c: self.data[: self.n, i].copy() for i, c in enumerate(self.COLUMNS)}

    def save(self, path: str | Path, **extra: np.ndarray) -> Path:
        """Write atomically (a reader never sees half a file)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, **self.arrays(), **extra)
        os.replace(tmp, path)
        return path


class RigEmulator:
    """The emulated rig (see the module docstring); all values in volts at the converters."""

    def __init__(self, cfg: Config, daq: DaqConfig, scenario: str | None = None, clock: str = "scan",
                 seed: int | None = None, faults: Sequence[InjectedFault] = (), start: str | None = None):
        """``start`` (None: ``daq.emulator.start``): ``valve_closed`` (the plant at rest at 0 V, the
        default) or ``held_force`` (at rest holding the scenario's initial force, the spool open)."""
        if clock not in CLOCKS:
            raise ValueError(f"clock {clock!r}: allowed: {', '.join(CLOCKS)}")
        self.scenario = get_scenario(scenario or daq.emulator.scenario)
        self.cfg, self.daq, self.clock = cfg, daq, clock
        p = cfg.plant
        self.T, self.substeps = cfg.loop.sample_period_s, cfg.loop.plant_substeps
        self.start = start or daq.emulator.start
        if self.start not in STARTS:
            raise ValueError(f"emulator start {self.start!r}: allowed: {', '.join(STARTS)}")
        if self.start == "valve_closed":
            # the valve holds 0 V until the first write (valve_voltage: D/A 0 V, enables low), as the
            # DaqDriver does: the only consistent start is the plant at rest at 0 V
            initial = closed_valve_rest(self.scenario.plant, p)
        else:       # held_force: the plant's own rest holding the scenario's initial force (spool open)
            initial = {"force_N": self.scenario.initial_force_N}
        self.plant = make_plant(self.scenario.plant, p, **initial)
        self.plant.integrator = cfg.loop.plant_integrator
        self.channels = daq.channels()
        self.cal_in = tuple(daq.inputs[n] for n in INPUTS)
        self.cal_out = daq.outputs["valve"]
        self._rng = np.random.default_rng(daq.emulator.seed if seed is None else seed)
        self._noise_std = np.array([c.noise_std for c in self.cal_in])
        self._noise = np.zeros((0, len(INPUTS)))
        self._ni = 0
        self.dac_V = [0.0]            # as last written
        self.digital = [False] * len(DIGITAL)
        self.held_V = 0.0             # valve voltage over the current interval
        self.scans = 0
        self.plant_time_s = 0.0
        self._ahead = False           # the interval after the last scan is integrated already
        self._t0_wall: Optional[float] = None
        self._last_counts = [0] * len(INPUTS)
        self._stuck: dict[int, int] = {}
        self.faults = list(faults)
        self.log = _Log()
        self.events: list[tuple[float, int, str]] = []   # (wall time s, scan, what): digital writes
        self._plant_wall: Optional[float] = None          # wall clock: wall time of the plant's state

    # ------------------------------------------------------------------ device side
    def write_dac_counts(self, counts: Sequence[int]) -> None:
        self._catch_up()
        self.dac_V = [ch.to_volts(int(c)) for ch, c in zip(self.channels.outputs, counts)]
        if self.clock == "wall":
            self.held_V = self.valve_voltage()

    def write_digital(self, values: Sequence[bool]) -> None:
        self._catch_up()
        new = [bool(v) for v in values]
        if new != self.digital:
            self.events.append((time.monotonic(), self.scans, "digital " + " ".join(
                f"{n}={int(v)}" for n, v in zip(DIGITAL, new))))
        self.digital = new
        if self.clock == "wall":
            self.held_V = self.valve_voltage()

    def _catch_up(self) -> None:
        """Wall clock: integrate the plant from its last instant to now with the voltage held."""
        if self.clock != "wall" or self._plant_wall is None:
            return
        now = time.monotonic()
        dt = now - self._plant_wall
        while dt > 1e-7:
            h = min(dt, self.T)
            self.plant.step(self.held_V, h, max(1, math.ceil(self.substeps * h / self.T)))
            self.plant_time_s += h
            dt -= h
        self._plant_wall = now

    def inject(self, fault: InjectedFault) -> None:
        self.faults.append(fault)

    def valve_voltage(self) -> float:
        """Amplifier input from the D/A (calibration), 0 V unless valve and pump are enabled."""
        return self.cal_out.gain * self.dac_V[0] + self.cal_out.offset if all(self.digital) else 0.0

    def _advance(self, periods: int) -> None:
        for _ in range(periods):
            self.plant.step(self.held_V, self.T, self.substeps)
            self.plant_time_s += self.T

    def step_ahead(self) -> None:
        """Scan clock: integrate the interval after the last scan (the server calls it right after answering)."""
        if self.clock == "scan" and not self._ahead and self.scans:
            self._advance(1)
            self._ahead = True

    def scan(self) -> tuple[int, list[int]]:
        """One scan: (status, counts per input). The plant is first brought to this scan's instant."""
        now = time.monotonic()
        if self.clock == "wall":
            if self._plant_wall is None:
                self._t0_wall = self._plant_wall = now
            self._catch_up()
            k = max(self.scans, int(math.floor((now - self._t0_wall) / self.T + 0.5)))
        else:
            k = self.scans
            if k and not self._ahead:
                self._advance(1)
            self._ahead = False
            self.held_V = self.valve_voltage()
        o = self.plant.out
        dropped = any(f.kind == "drop" and f.active(k) for f in self.faults)
        counts = self._convert(k, (o.pressure_A_Pa, o.pressure_B_Pa, o.cylinder_position_m, o.joint_angle_rad))
        self.log.add((k, now, self.plant_time_s, self.held_V, self.dac_V[0], self.digital[0], self.digital[1],
                      o.force_N, o.spool_A, o.pressure_A_Pa, o.pressure_B_Pa, o.cylinder_position_m,
                      o.joint_angle_rad, dropped))
        self.scans = k + 1
        return (ST_DROPPED, counts) if dropped else (ST_OK, counts)

    def _convert(self, k: int, physical: Sequence[float]) -> list[int]:
        if self._ni >= len(self._noise):
            self._noise = self._rng.standard_normal((4096, len(INPUTS))) * self._noise_std
            self._ni = 0
        noise = self._noise[self._ni]
        self._ni += 1
        counts = []
        for i, (x, cal, ch) in enumerate(zip(physical, self.cal_in, self.channels.inputs)):
            name = ch.name
            x = x + float(noise[i])
            for f in self.faults:
                if f.kind == "spike" and f.channel == name and f.active(k):
                    x += f.value if math.isfinite(f.value) else 5.0 * cal.max_rate * self.T
            c = ch.to_counts(cal.to_volts(x))
            for f in self.faults:
                if f.channel != name or not f.active(k):
                    continue
                if f.kind == "open":
                    c = 0
                elif f.kind == "stuck":
                    c = self._stuck.setdefault(id(f), self._last_counts[i])
            counts.append(c)
        self._last_counts = counts
        return counts

    def save_log(self, path: str | Path) -> Path:
        """The per-scan record plus the digital-write events (``event_time_s``, ``event_scan``, ``event``)."""
        ev = self.events
        return self.log.save(path, event_time_s=np.array([e[0] for e in ev], dtype=float),
                             event_scan=np.array([e[1] for e in ev], dtype=np.int64),
                             event=np.array([e[2] for e in ev], dtype=str))

    def status(self) -> dict:
        o = self.plant.out
        return {"scans": self.scans, "plant_time_s": self.plant_time_s, "clock": self.clock,
                "scenario": self.scenario.name, "valve_applied_V": self.held_V, "dac_V": self.dac_V,
                "digital": dict(zip(DIGITAL, self.digital)), "true_force_N": o.force_N,
                "faults": [f"{f.kind}:{f.channel}@{f.start_scan}+{f.n_scans}" for f in self.faults]}


# ----------------------------------------------------------------------------- in-process device
class LocalEmulatedDevice(AnalogDevice):
    """The device interface straight onto a :class:`RigEmulator` in this process (tests, offline runs)."""

    def __init__(self, emulator: RigEmulator):
        super().__init__(emulator.channels)
        self.emu = emulator
        self.scan_clocked = emulator.clock == "scan"

    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    def read_analog(self, out: list[float]) -> None:
        status, counts = self.emu.scan()
        self.emu.step_ahead()
        if status != ST_OK:
            raise SampleMissed(f"emulator scan {self.emu.scans - 1} dropped")
        for i, (ch, c) in enumerate(zip(self.channels.inputs, counts)):
            out[i] = ch.to_volts(c)

    def write_analog(self, volts: Sequence[float]) -> None:
        self.emu.write_dac_counts([ch.to_counts(v) for ch, v in zip(self.channels.outputs, volts)])

    def write_digital(self, values: Sequence[bool]) -> None:
        self.emu.write_digital(values)

    def describe(self) -> str:
        return f"emulated (in-process, {self.emu.scenario.name}, clock {self.emu.clock})"


# ----------------------------------------------------------------------------- socket transport
def _channel_map(ch: DeviceChannels) -> dict:
    return {"inputs": [[c.name, c.channel, list(c.range_V), c.bits] for c in ch.inputs],
            "outputs": [[c.name, c.channel, list(c.range_V), c.bits] for c in ch.outputs],
            "digital": [[d.name, d.channel] for d in ch.digital]}


def _reply(conn: socket.socket, status: int, seq: int, payload: bytes = b"", n: int = 0) -> None:
    conn.send(HEADER.pack(MAGIC, status, n, seq) + payload)


def serve(emulator: RigEmulator, path: str, stop: threading.Event, on_ready=None) -> None:
    """Serve ``emulator`` on the AF_UNIX socket ``path`` (one driver at a time) until ``stop`` is set."""
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    srv.bind(path)
    os.chmod(path, 0o600)          # only this user's driver may drive the emulated valve
    srv.listen(1)
    srv.settimeout(0.1)
    if on_ready:
        on_ready()
    want = _channel_map(emulator.channels)
    n_in = len(emulator.channels.inputs)
    try:
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except socket.timeout:
                continue
            conn.settimeout(0.1)
            with conn:
                while not stop.is_set():
                    try:
                        msg = conn.recv(MAX_MSG)
                    except socket.timeout:
                        continue
                    except OSError:
                        break
                    if not msg:
                        break                      # the driver closed: wait for the next one
                    if len(msg) < HEADER.size:
                        continue
                    magic, op, n, seq = HEADER.unpack_from(msg)
                    body = msg[HEADER.size:]
                    if magic != MAGIC:
                        continue
                    try:
                        if op == OP_SCAN:
                            status, counts = emulator.scan()
                            _reply(conn, status, seq, struct.pack(f"<{n_in}i", *counts), n_in)
                            emulator.step_ahead()
                        elif op == OP_WRITE_AO:
                            emulator.write_dac_counts(struct.unpack_from(f"<{n}i", body))
                            _reply(conn, ST_OK, seq)
                        elif op == OP_WRITE_DO:
                            emulator.write_digital(list(body[:n]))
                            _reply(conn, ST_OK, seq)
                        elif op == OP_HELLO:
                            got = json.loads(body.decode())
                            if got != want:
                                _reply(conn, ST_ERROR, seq, json.dumps(
                                    {"error": f"channel map differs from the emulator's: driver {got}, emulator {want}"}).encode())
                            else:
                                _reply(conn, ST_OK, seq, json.dumps(
                                    {"clock": emulator.clock, "scenario": emulator.scenario.name,
                                     "period_s": emulator.T, "pid": os.getpid()}).encode())
                        elif op == OP_INJECT:
                            emulator.inject(parse_fault(body.decode()))
                            _reply(conn, ST_OK, seq)
                        elif op == OP_STATUS:
                            _reply(conn, ST_OK, seq, json.dumps(emulator.status()).encode())
                        else:
                            _reply(conn, ST_ERROR, seq, json.dumps({"error": f"unknown op {op}"}).encode())
                    except (ValueError, struct.error) as exc:
                        _reply(conn, ST_ERROR, seq, json.dumps({"error": str(exc)}).encode())
                    except OSError:
                        break
    finally:
        srv.close()
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass


class EmulatedDevice(AnalogDevice):
    """The device interface over the emulator's socket (what ``hydraulic_driver`` uses with ``device: emulated``)."""

    def __init__(self, channels: DeviceChannels, path: str, timeout_s: float = 0.002, connect_timeout_s: float = 0.5):
        super().__init__(channels)
        self.path, self.timeout_s, self.connect_timeout_s = path, timeout_s, connect_timeout_s
        self._sock: Optional[socket.socket] = None
        self._seq = 0
        self._lock = threading.Lock()
        self.info: dict = {}
        self._n_in = len(channels.inputs)

    def open(self) -> None:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        s.settimeout(self.connect_timeout_s)
        try:
            s.connect(self.path)
        except OSError as exc:
            s.close()
            raise DeviceError(f"emulated device {self.path}: cannot connect ({exc.strerror or exc}); is the rig "
                              "emulator running (lepex rig-emulator --socket PATH)?") from None
        self._sock = s
        try:
            status, body = self._call(OP_HELLO, json.dumps(_channel_map(self.channels)).encode(), timeout=self.connect_timeout_s)
        except DeviceError:
            self.close()
            raise
        info = json.loads(body.decode() or "{}")
        if status != ST_OK:
            self.close()
            raise DeviceError(f"emulated device {self.path}: refused: {info.get('error', status)}")
        self.info = info
        self.scan_clocked = info.get("clock") == "scan"
        if self.scan_clocked:
            # the emulated plant waits for the scan: a slow answer (a loaded machine) is no lost sample;
            # only a dropped scan, or none for SCAN_CLOCKED_TIMEOUT_S, is
            self.timeout_s = max(self.timeout_s, SCAN_CLOCKED_TIMEOUT_S)

    def close(self) -> None:
        s, self._sock = self._sock, None
        if s is not None:
            s.close()

    def _call(self, op: int, payload: bytes = b"", n: int = 0, timeout: float | None = None) -> tuple[int, bytes]:
        s = self._sock
        if s is None:
            raise DeviceError(f"emulated device {self.path}: not open")
        with self._lock:
            self._seq += 1
            seq = self._seq
            try:
                s.settimeout(timeout or self.timeout_s)
                s.send(HEADER.pack(MAGIC, op, n, seq) + payload)
                while True:
                    msg = s.recv(MAX_MSG)
                    if not msg:
                        raise DeviceError(f"emulated device {self.path}: the emulator closed the connection")
                    magic, status, _, rseq = HEADER.unpack_from(msg)
                    if rseq == seq:
                        return status, msg[HEADER.size:]
                    # a late answer to a request that already timed out: drop it
            except socket.timeout:
                if op == OP_SCAN:
                    raise SampleMissed(f"emulated device {self.path}: scan not answered within "
                                       f"{(timeout or self.timeout_s) * 1e3:g} ms") from None
                raise DeviceError(f"emulated device {self.path}: no answer within {(timeout or self.timeout_s) * 1e3:g} ms") from None
            except OSError as exc:
                raise DeviceError(f"emulated device {self.path}: {exc.strerror or exc}") from None

    def read_analog(self, out: list[float]) -> None:
        status, body = self._call(OP_SCAN)
        if status == ST_DROPPED:
            raise SampleMissed(f"emulated device {self.path}: scan dropped")
        if status != ST_OK:
            raise DeviceError(f"emulated device {self.path}: scan failed ({body[:200]!r})")
        counts = struct.unpack_from(f"<{self._n_in}i", body)
        for i, (ch, c) in enumerate(zip(self.channels.inputs, counts)):
            out[i] = ch.to_volts(c)

    def write_analog(self, volts: Sequence[float]) -> None:
        counts = [ch.to_counts(v) for ch, v in zip(self.channels.outputs, volts)]
        status, _ = self._call(OP_WRITE_AO, struct.pack(f"<{len(counts)}i", *counts), len(counts), timeout=WRITE_TIMEOUT_S)
        if status != ST_OK:
            raise DeviceError(f"emulated device {self.path}: analog write refused")

    def write_digital(self, values: Sequence[bool]) -> None:
        status, _ = self._call(OP_WRITE_DO, bytes(int(bool(v)) for v in values), len(values), timeout=WRITE_TIMEOUT_S)
        if status != ST_OK:
            raise DeviceError(f"emulated device {self.path}: digital write refused")

    def inject(self, fault: str) -> None:
        status, body = self._call(OP_INJECT, fault.encode(), timeout=0.5)
        if status != ST_OK:
            raise ValueError(json.loads(body.decode()).get("error", "refused"))

    def status(self) -> dict:
        return json.loads(self._call(OP_STATUS, timeout=0.5)[1].decode())

    def describe(self) -> str:
        return f"emulated:{self.path} ({self.info.get('scenario', '?')}, clock {self.info.get('clock', '?')})"


# ----------------------------------------------------------------------------- lepex rig-emulator
EMULATOR_RT_PRIORITY = 85


def cmd_rig_emulator(args) -> int:
    """Run the emulator until SIGINT/SIGTERM; write the per-scan log if asked."""
    import signal
    import sys

    from ..core.params import load_config
    from .calibration import default_daq_config_path, load_daq_config

    cfg = load_config(args.config)
    daq = load_daq_config(args.daq_config or default_daq_config_path())
    faults = [parse_fault(f) for f in args.fault]
    if args.rt_priority:
        # it stands in for the rig's hardware, which never waits for software: above the loop's chain
        from ..ros.scheduling import apply_scheduling
        print(f"lepex rig-emulator: scheduling {apply_scheduling(args.rt_priority)}", flush=True)
    emu = RigEmulator(cfg, daq, scenario=args.scenario, clock=args.clock, seed=args.seed, faults=faults,
                      start=args.start)
    path = args.socket or daq.socket_path()
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())

    def ready():
        print(f"lepex rig-emulator: serving {emu.scenario.name} ({emu.scenario.plant} plant), clock {emu.clock}, "
              f"T {emu.T:g} s, start {emu.start} on {path}; faults: {', '.join(args.fault) or 'none'}", flush=True)

    try:
        serve(emu, path, stop, on_ready=ready)
    finally:
        if args.log:
            emu.save_log(args.log)
            print(f"lepex rig-emulator: {emu.scans} scans, log {args.log}", flush=True)
    sys.stdout.flush()
    return 0


def register(sub) -> None:
    p = sub.add_parser("rig-emulator", help="run the rig emulator (the plant behind the DAQ device interface)",
                       description="Serve the scenario's plant behind the DAQ device interface on an AF_UNIX socket: "
                                   "analog inputs in raw counts through the calibration of rig_daq.yaml, the valve "
                                   "output, the enables; what hydraulic_driver's daq backend talks to when no "
                                   "Comedi device is present (lepex run --backend daq --device emulated starts it).")
    p.add_argument("--config", type=Path, default=Path("config/paper_rig.yaml"), help="rig YAML (plant, loop)")
    p.add_argument("--daq-config", type=Path, default=None, help="channel map and calibration (default config/rig_daq.yaml)")
    p.add_argument("--scenario", default=None, choices=EMULATOR_SCENARIOS, help="plant (default: rig_daq.yaml emulator.scenario)")
    p.add_argument("--socket", default=None, help="AF_UNIX socket path (default: rig_daq.yaml device.emulator_socket)")
    p.add_argument("--clock", default="scan", choices=CLOCKS,
                   help="scan: one period per scan (lockstep, tests); wall: the plant follows the wall clock")
    p.add_argument("--fault", action="append", default=[], metavar="KIND:CHANNEL@SCAN[+N][=VALUE]",
                   help=f"inject a sensor fault ({', '.join(FAULT_KINDS)}; repeatable)")
    p.add_argument("--seed", type=int, default=None, help="noise seed (default: rig_daq.yaml emulator.seed)")
    p.add_argument("--start", default=None, choices=STARTS,
                   help="the plant's initial state (default: rig_daq.yaml emulator.start, valve_closed): "
                        "valve_closed: at rest at 0 V, the force a closed valve settles to; held_force: at rest "
                        "holding the scenario's initial force with the spool open (the sim backend's start, which "
                        "the 0 V held before the first write leaves at once)")
    p.add_argument("--log", type=Path, default=None, help="write the per-scan record (npz) here at exit")
    p.add_argument("--rt-priority", type=int, default=0, metavar="PRIO",
                   help="SCHED_FIFO priority of the emulator (it stands in for hardware: lepex run gives it "
                        f"{EMULATOR_RT_PRIORITY} with --clock wall, above the loop's 80); 0: normal")
    p.set_defaults(func=cmd_rig_emulator)


def load_log(path: str | Path) -> dict[str, np.ndarray]:
    """The per-scan record written by ``lepex rig-emulator --log``."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def truth_metrics(log: dict, t_s: np.ndarray, ref_N: np.ndarray, eval_start_s: float, u_limit_V: float) -> dict:
    """Tracking metrics on the emulator's TRUE force, scan k against sample k (scan clock only).

    Keys of :func:`lepex_ros.core.metrics.tracking_metrics` prefixed ``emulator_true_``.
    """
    from ..core.metrics import tracking_metrics

    n = min(len(t_s), len(log["true_force_N"]))
    ok = np.isfinite(ref_N[:n])
    eval_start = eval_start_s if t_s[n - 1] > eval_start_s else 0.0
    m = tracking_metrics(t_s[:n][ok], log["true_force_N"][:n][ok], ref_N[:n][ok], log["valve_applied_V"][:n][ok],
                         eval_start_s=eval_start, u_limit_V=u_limit_V)
    return {f"emulator_true_{k}": v for k, v in m.items()}
