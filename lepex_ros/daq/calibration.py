"""``config/rig_daq.yaml``: the DAQ channel map, calibration and sensor-fault limits (ROS-free).

Every field is declared once with :func:`lepex_ros.core.params.P` (type, unit, range) and
validated with the parameter schema's own checker, so a bad file gets the same kind of error as a
bad rig file: file, key, value, allowed range.

Conversions (per analog channel, linear, volts at the converter)::

    physical = gain * volts + offset          (inputs: Pa, m, rad)
    volts    = (command - offset) / gain      (the valve output: amplifier input V -> D/A V)

A converter maps ``range_min_V .. range_max_V`` onto counts ``0 .. 2**bits - 1``
(:class:`lepex_ros.daq.device.AnalogChannel`).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from ..core.params import P, ParameterError, check_spec_value, read_yaml_file, spec_of
from ..shipped import shipped_path
from .device import AnalogChannel, DeviceChannels, DigitalChannel

#: input channel name -> required physical unit (what the driver's Measurement needs)
INPUTS = {"pressure_A": "Pa", "pressure_B": "Pa", "cylinder_position": "m", "joint_angle": "rad"}
OUTPUTS = {"valve": "V"}
DIGITAL = ("valve_enable", "pump_enable")
DEVICE_DRIVERS = ("comedi", "emulated")
DEFAULT_PATH = "config/rig_daq.yaml"
# the plants the rig emulator runs (a scenario's plant; robust_kinematic is robust's plant sensed otherwise)
EMULATOR_SCENARIOS = ("paper", "robust", "wearer")


@dataclass(frozen=True)
class DeviceSection:
    """Which device serves the channels."""

    driver: str = P("comedi", "", choices=DEVICE_DRIVERS, doc="comedi: a DAQ card; emulated: the rig emulator")
    filename: str = P("/dev/comedi0", "", doc="comedi device file")
    analog_input_subdevice: int = P(-1, "", -1, 255, doc="comedi AI subdevice; -1: the first of its type")
    analog_output_subdevice: int = P(-1, "", -1, 255, doc="comedi AO subdevice; -1: the first of its type")
    digital_subdevice: int = P(-1, "", -1, 255, doc="comedi DIO subdevice; -1: the first of its type")
    emulator_socket: str = P("", "", doc="emulated: AF_UNIX socket path; '': /tmp/lepex_rig_emulator_<uid>.sock")
    read_timeout_s: float = P(0.002, "s", 1e-5, 1.0, lo_open=True,
                              doc="emulated, wall clock: a scan not answered in this time is missed (scan clock: 1 s)")


@dataclass(frozen=True)
class AnalogCalibration:
    """One analog channel: converter range and resolution, linear calibration, plausibility limits."""

    channel: int = P(0, "", 0, 255, doc="channel number on the subdevice", required=True)
    range_min_V: float = P(0.0, "V", -100.0, 100.0, doc="converter range, low end (count 0)", required=True)
    range_max_V: float = P(10.0, "V", -100.0, 100.0, doc="converter range, high end (count 2**bits - 1)", required=True)
    bits: int = P(16, "bit", 1, 24, doc="converter resolution", required=True)
    units: str = P("", "", doc="physical unit: Pa, m or rad (inputs), V (the valve output)", required=True)
    gain: float = P(1.0, "unit/V", doc="physical = gain * volts + offset", required=True)
    offset: float = P(0.0, "unit", doc="physical value at 0 V", required=True)
    physical_min: float = P(-math.inf, "unit", doc="plausible range, low end: below it is an out-of-range fault")
    physical_max: float = P(math.inf, "unit", doc="plausible range, high end")
    max_rate: float = P(0.0, "unit/s", 0.0, None, doc="larger |change| per second between samples is a fault; 0: off")
    frozen_samples: int = P(0, "", 0, 100000, doc="this many identical readings in a row is a frozen-sensor fault; 0: off")
    noise_std: float = P(0.0, "unit", 0.0, None, doc="rig emulator only: white noise added before the A/D")

    def channel_spec(self, name: str) -> AnalogChannel:
        return AnalogChannel(name, self.channel, (self.range_min_V, self.range_max_V), self.bits)

    def to_physical(self, volts: float) -> float:
        return self.gain * volts + self.offset

    def to_volts(self, physical: float) -> float:
        return (physical - self.offset) / self.gain


@dataclass(frozen=True)
class DigitalCalibration:
    channel: int = P(0, "", 0, 255, doc="DIO channel (output)", required=True)


@dataclass(frozen=True)
class FilterSection:
    """Velocity (and x_c'') from position and angle: :mod:`.velocity`'s filters."""

    velocity_bandwidth_hz: float = P(20.0, "Hz", 0.0, 400.0, lo_open=True,
                                     doc="error bandwidth of the velocity filter (double pole at exp(-2 pi f T); "
                                         "kinematic: its multiple pole)")
    velocity_method: str = P("model", "", choices=("model", "kinematic"),
                             doc="model: the joint model predicts (eq. (1) line 1; a joint the cylinder alone "
                                 "moves); kinematic: the model-free filter, whose x_c'' the measurement carries too "
                                 "(a person moves the joint: the joint model's acceleration is wrong)")
    kinematic_order: int = P(4, "", 3, 4, doc="kinematic: 3 constant acceleration, 4 constant jerk "
                                              "(core.sensors.KinematicFilter)")


@dataclass(frozen=True)
class FaultSection:
    rail_margin_counts: int = P(0, "counts", 0, 1000, doc="a reading within this many counts of 0 or full scale is 'at the rail'")
    missed_samples_limit: int = P(0, "", 0, 1000, doc="consecutive missed scans tolerated; one more is a fault (0: the first)")


@dataclass(frozen=True)
class EmulatorSection:
    """The rig emulator's own settings (ignored by a real device)."""

    scenario: str = P("robust", "", choices=EMULATOR_SCENARIOS,
                      doc="which plant the emulator runs (core.scenarios; wearer: a person moves the ankle)")
    seed: int = P(11, "", 0, 2**31 - 1, doc="sensor noise seed")
    start: str = P("valve_closed", "", choices=("valve_closed", "held_force"),
                   doc="the plant's initial state. valve_closed: at rest with 0 V on the valve (spool closed, both "
                       "chambers at p_s/2, (A1 - A2) p_s/2 = 316 N, the joint where that balances gravity), what a "
                       "rig pressurised with the valve closed settles to; the one start consistent with the 0 V "
                       "the emulator holds until the first write. held_force: at rest holding the scenario's "
                       "initial force (the spool open against the leakage, the sim backend's start), which the "
                       "0 V held before the first write leaves at once (before 2026-12-25 the only start)")


@dataclass(frozen=True)
class DaqConfig:
    device: DeviceSection
    inputs: dict[str, AnalogCalibration]
    outputs: dict[str, AnalogCalibration]
    digital: dict[str, DigitalCalibration]
    filter: FilterSection
    faults: FaultSection
    emulator: EmulatorSection
    source: str = "<defaults>"

    def channels(self) -> DeviceChannels:
        """The device's channel list, in the driver's fixed order (INPUTS, OUTPUTS, DIGITAL)."""
        return DeviceChannels(tuple(self.inputs[n].channel_spec(n) for n in INPUTS),
                              tuple(self.outputs[n].channel_spec(n) for n in OUTPUTS),
                              tuple(DigitalChannel(n, self.digital[n].channel) for n in DIGITAL))

    def socket_path(self) -> str:
        import os
        return self.device.emulator_socket or f"/tmp/lepex_rig_emulator_{os.getuid()}.sock"


def _section(cls, body: Any, source: str, key: str):
    """Validate one mapping into dataclass ``cls``; errors name ``key.field``."""
    if body is None:
        body = {}
    if not isinstance(body, Mapping):
        raise ParameterError(source, key, body, "a mapping", "wrong type")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for k in body:
        if k not in fields:
            raise ParameterError(source, f"{key}.{k}", body[k], "one of " + ", ".join(fields), "unknown key")
    kw = {}
    for name, f in fields.items():
        spec = spec_of(key, f)
        if name in body:
            v = body[name]
            if spec.type is float and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            if spec.type is float and isinstance(v, float) and math.isinf(v) and spec.lo is None and spec.hi is None:
                kw[name] = v            # +-.inf is allowed for an open plausibility bound
                continue
            kw[name] = check_spec_value(spec, v, source)
        elif spec.required:
            raise ParameterError(source, f"{key}.{name}", None, spec.allowed(), "missing required key")
    return cls(**kw)


def _channels(body: Any, names, source: str, key: str, cls) -> dict:
    if not isinstance(body, Mapping):
        raise ParameterError(source, key, body, f"a mapping with the channels {', '.join(names)}", "wrong type")
    for k in body:
        if k not in names:
            raise ParameterError(source, f"{key}.{k}", body[k], "one of " + ", ".join(names), "unknown key")
    missing = [n for n in names if n not in body]
    if missing:
        raise ParameterError(source, f"{key}.{missing[0]}", None, f"a channel entry for each of {', '.join(names)}",
                             "missing required key")
    return {n: _section(cls, body[n], source, f"{key}.{n}") for n in names}


def _check(cfg: DaqConfig) -> None:
    src = cfg.source
    for group, chans, units in (("analog_inputs", cfg.inputs, INPUTS), ("analog_outputs", cfg.outputs, OUTPUTS)):
        seen: dict[int, str] = {}
        for name, c in chans.items():
            key = f"{group}.{name}"
            if c.units != units[name]:
                raise ParameterError(src, f"{key}.units", c.units, repr(units[name]), "wrong unit")
            if not c.range_max_V > c.range_min_V:
                raise ParameterError(src, f"{key}.range_max_V", c.range_max_V, f"> range_min_V = {c.range_min_V:g} V",
                                     "violates a constraint")
            if c.gain == 0.0:
                raise ParameterError(src, f"{key}.gain", c.gain, "a finite number != 0", "out of range")
            if not c.physical_max > c.physical_min:
                raise ParameterError(src, f"{key}.physical_max", c.physical_max,
                                     f"> physical_min = {c.physical_min:g} {c.units}", "violates a constraint")
            if c.channel in seen:
                raise ParameterError(src, f"{key}.channel", c.channel, f"a channel not used by {group}.{seen[c.channel]}",
                                     "duplicate channel")
            seen[c.channel] = name
    dseen: dict[int, str] = {}
    for name, d in cfg.digital.items():
        if d.channel in dseen:
            raise ParameterError(src, f"digital_outputs.{name}.channel", d.channel,
                                 f"a channel not used by digital_outputs.{dseen[d.channel]}", "duplicate channel")
        dseen[d.channel] = name


def daq_config_from_mapping(data: Any, source: str = "<input>") -> DaqConfig:
    """Validate a parsed rig_daq document."""
    if not isinstance(data, Mapping):
        raise ParameterError(source, "<file>", type(data).__name__, "a mapping of sections", "wrong top-level type")
    sections = ("device", "analog_inputs", "analog_outputs", "digital_outputs", "filter", "fault_detection", "emulator")
    for k in data:
        if k not in sections:
            raise ParameterError(source, str(k), data[k], "one of the sections " + ", ".join(sections), "unknown key")
    for k in ("device", "analog_inputs", "analog_outputs", "digital_outputs"):
        if k not in data:
            raise ParameterError(source, k, None, "a section (see config/rig_daq.yaml)", "missing required key")
    cfg = DaqConfig(
        device=_section(DeviceSection, data["device"], source, "device"),
        inputs=_channels(data["analog_inputs"], tuple(INPUTS), source, "analog_inputs", AnalogCalibration),
        outputs=_channels(data["analog_outputs"], tuple(OUTPUTS), source, "analog_outputs", AnalogCalibration),
        digital=_channels(data["digital_outputs"], DIGITAL, source, "digital_outputs", DigitalCalibration),
        filter=_section(FilterSection, data.get("filter"), source, "filter"),
        faults=_section(FaultSection, data.get("fault_detection"), source, "fault_detection"),
        emulator=_section(EmulatorSection, data.get("emulator"), source, "emulator"),
        source=source)
    _check(cfg)
    return cfg


def load_daq_config(path: str | Path) -> DaqConfig:
    """Load and validate ``rig_daq.yaml``; :class:`ParameterError` names file, key, value, allowed."""
    data, source = read_yaml_file(path)
    return daq_config_from_mapping(data, source)


def default_daq_config_path() -> Path:
    """``config/rig_daq.yaml`` of this checkout, else of the installed package (``share/lepex_ros/config``)."""
    return shipped_path(DEFAULT_PATH)
