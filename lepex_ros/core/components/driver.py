"""``DriverComponent``: the ROS-free policy of the ``hydraulic_driver`` node, stepped by hand or by the node.

The node (:mod:`lepex_ros.nodes.hydraulic_driver`, whose docstring is the specification) owns the
parameters, topics, services, the sampling thread and its timing; this component owns what is
decided per sample, on a :class:`~lepex_ros.core.hardware.Hardware` backend:

- which voltage goes on the valve at each commit: the command answering sample k-d (d =
  ``loop.delay_samples``), saturated at ``valve_limit_V``; none there: the previous voltage held,
  counted late, then the watchdog's ramp to 0 V (:class:`~lepex_ros.core.watchdog.StallPolicy`);
  0 V at once while the e-stop is latched, commands are persistently rejected or a sensor fault
  is latched (:meth:`DriverComponent.realtime_voltage`, :meth:`DriverComponent.lockstep_command`);
- command rejects (malformed, non-finite: counted, the streak; beyond ``max_consecutive_rejects``
  in a row, 0 V until a valid one);
- the limits (relief pressure, force, joint angle: one check, :func:`limit_violation`) and the
  sensor fault latch, judged on every new sample (:meth:`DriverComponent.read`);
- the e-stop latch and its reset (refused while a fault persists), the loop manager's fault;
- the duration, the loop statistics (periods, deadline misses, late commands, latency) and the
  1 Hz status (:meth:`DriverComponent.status`).

Usage (what the node does; the caller holds its lock around each call)::

    s = check_settings(values, cfg)                  # ValueError: configure refused, naming key and range
    hw, device = open_hardware(cfg, s, daq_values)   # ValueError: the device's error, nothing written
    core = DriverComponent(log)
    core.configure(cfg, s, hw, device)
    core.activate(now_ns)
    # realtime tick: core.commit_tick(now_ns); m = core.read(stamp, now_ns); ... hw.integrate()
    # a command: core.realtime_command(stamp, u_or_BadMessage, arrival_ns, latency_ns)
    # lockstep: if core.lockstep_command(stamp, u_or_BadMessage): publish core.read(...)

Events are reported to ``log(level, text)`` (``"info"``, ``"warning"``, ``"error"``); the per-sample
methods format no strings on the good path.
"""
from __future__ import annotations

import dataclasses
import math
from collections import deque
from typing import Any, Callable, Mapping, Optional

from ..checks import NON_FINITE, BadMessage, is_number
from ..hardware import Hardware, sensor_fault
from ..loop import Measurement, SimDriver
from ..loopstats import ERROR as STATS_ERROR, LatencyWindow, PeriodStats, Thresholds, judge
from ..params import Config, ParameterError
from ..scenarios import SCENARIOS, get_scenario
from ..watchdog import DEFAULT_HOLD_S, DEFAULT_RAMP_S, StallPolicy

__all__ = ["DriverComponent", "DriverSettings", "check_settings", "open_hardware", "limit_violation", "velocity_mismatch",
           "BACKENDS", "MODES", "DEFAULT_MAX_REJECTS", "SETTING_DEFAULTS", "SETTING_DOCS"]

BACKENDS = ("sim", "daq")
MODES = ("lockstep", "realtime")
DEFAULT_MAX_REJECTS = 3      # more consecutive rejected commands than this: valve held at 0 V
DEFAULT_FORCE_LIMIT_N = 1200.0
DEFAULT_RELIEF_PA = 6.0e6

# what check_settings reads (the node's parameter names), with the node's defaults
SETTING_DEFAULTS: dict[str, Any] = {
    "backend": "sim", "scenario": "paper", "mode": "realtime", "command_timeout_s": DEFAULT_HOLD_S,
    "safe_ramp_s": DEFAULT_RAMP_S, "valve_limit_V": None, "duration_s": 0.0, "lockstep_resend_s": 1.0,
    "force_limit_N": DEFAULT_FORCE_LIMIT_N, "relief_pressure_Pa": DEFAULT_RELIEF_PA,
    "max_consecutive_rejects": DEFAULT_MAX_REJECTS,
    **{f"diag_{f.name}": float(f.default) for f in dataclasses.fields(Thresholds)},
}
# their descriptions (the node's parameter descriptors)
SETTING_DOCS: dict[str, str] = {
    "backend": f"hardware backend, one of {', '.join(BACKENDS)}",
    "scenario": f"sim backend plant/sensors, one of {', '.join(SCENARIOS)}",
    "mode": "'realtime': 1 kHz on the wall clock; 'lockstep': one sample per command, sim time on /clock",
    "command_timeout_s": "command watchdog: no fresh command for this long (wall clock): the held voltage starts "
                         "its ramp to the safe 0 V (core.watchdog.StallPolicy) [unit: s]",
    "safe_ramp_s": "command watchdog: the ramp from the held voltage to 0 V after command_timeout_s; the valve "
                   "is safe command_timeout_s + safe_ramp_s after the last fresh command; 0: a step [unit: s]",
    "valve_limit_V": "command saturation +- (at most plant.valve_voltage_limit_V) [unit: V]",
    "duration_s": "0: sample for ever; else stop after round(duration_s/T)+1 samples [unit: s]",
    "lockstep_resend_s": "lockstep: re-publish an unanswered sample after this long; 0: never [unit: s]",
    "force_limit_N": "|measured F_L| above this: latched safe stop [unit: N]",
    "relief_pressure_Pa": "a measured chamber pressure above this: latched safe stop [unit: Pa]",
    "max_consecutive_rejects": "more rejected valve commands in a row than this: the valve at 0 V until a valid one",
    **{f"diag_{f.name}": f"diagnostics: {f.name.replace('_', ' ')} of a 1 s window above which the status is "
                         f"{'WARN' if '_warn_' in f.name else 'ERROR'}" + (" [unit: s]" if f.name.endswith("_s") else "")
       for f in dataclasses.fields(Thresholds)},
}
LOCKSTEP_STALL_NS = 500_000_000    # lockstep: no answer for this long and the status names the missing input


@dataclasses.dataclass(frozen=True)
class DriverSettings:
    """The driver's own parameters, checked (units in the names)."""

    backend: str
    scenario: str
    mode: str
    command_timeout_s: float
    safe_ramp_s: float
    valve_limit_V: float
    duration_s: float
    lockstep_resend_s: float
    force_limit_N: float
    relief_pressure_Pa: float
    max_consecutive_rejects: int
    thresholds: Thresholds


def _num(v) -> float:
    return float(v) if is_number(v) else math.nan


def check_settings(values: Mapping[str, Any], cfg: Config) -> DriverSettings:
    """The settings in ``values`` (missing keys: :data:`SETTING_DEFAULTS`) if the driver can use them;
    else ValueError naming the parameter, its value and what is allowed."""
    v = {**SETTING_DEFAULTS, **values}
    limit = cfg.plant.valve_voltage_limit_V
    if v["valve_limit_V"] is None:
        v["valve_limit_V"] = limit
    f = {k: _num(v[k]) for k in ("command_timeout_s", "safe_ramp_s", "valve_limit_V", "duration_s",
                                 "lockstep_resend_s", "force_limit_N", "relief_pressure_Pa")}
    if v["backend"] not in BACKENDS:
        raise ValueError(f"backend {v['backend']!r}: unknown; allowed: {', '.join(BACKENDS)}")
    if v["scenario"] not in SCENARIOS:
        raise ValueError(f"scenario {v['scenario']!r}: unknown; allowed: {', '.join(SCENARIOS)}")
    if v["mode"] not in MODES:
        raise ValueError(f"mode {v['mode']!r}: unknown; allowed: {', '.join(MODES)}")
    if not (math.isfinite(f["command_timeout_s"]) and f["command_timeout_s"] > 0):
        raise ValueError(f"command_timeout_s {v['command_timeout_s']!r}: must be a finite number > 0")
    if not (math.isfinite(f["safe_ramp_s"]) and f["safe_ramp_s"] >= 0):
        raise ValueError(f"safe_ramp_s {v['safe_ramp_s']!r}: must be a finite number >= 0 (0: a step to 0 V)")
    if not 0 < f["valve_limit_V"] <= limit:
        raise ValueError(f"valve_limit_V {v['valve_limit_V']!r}: must be in (0, plant.valve_voltage_limit_V = "
                         f"{limit:g}] V")
    if not (math.isfinite(f["duration_s"]) and f["duration_s"] >= 0):
        raise ValueError(f"duration_s {v['duration_s']!r}: must be a finite number >= 0 (0: for ever)")
    if not f["lockstep_resend_s"] >= 0:
        raise ValueError(f"lockstep_resend_s {v['lockstep_resend_s']!r}: must be a number >= 0 (0: never)")
    for k in ("force_limit_N", "relief_pressure_Pa"):
        if not (math.isfinite(f[k]) and f[k] > 0):
            raise ValueError(f"{k} {v[k]!r}: must be a finite number > 0")
    rejects = v["max_consecutive_rejects"]
    if isinstance(rejects, bool) or not isinstance(rejects, int) or not 0 <= rejects <= 1000:
        raise ValueError(f"max_consecutive_rejects {rejects!r}: must be an integer in [0, 1000]")
    th = {fl.name: v[f"diag_{fl.name}"] for fl in dataclasses.fields(Thresholds)}
    bad = [k for k, x in th.items() if not is_number(x)]
    if bad:
        raise ValueError(f"diag_{bad[0]} {th[bad[0]]!r}: must be a number")
    thresholds = Thresholds(**{k: float(x) for k, x in th.items()})
    if thresholds.problems():
        raise ValueError("diagnostics thresholds: " + "; ".join(thresholds.problems()))
    return DriverSettings(v["backend"], v["scenario"], v["mode"], f["command_timeout_s"], f["safe_ramp_s"],
                          f["valve_limit_V"], f["duration_s"], f["lockstep_resend_s"], f["force_limit_N"],
                          f["relief_pressure_Pa"], rejects, thresholds)


def open_hardware(cfg: Config, s: DriverSettings, daq: Mapping[str, str] | None = None) -> tuple[Hardware, str]:
    """The backend of ``s`` and its description: a SimDriver of the scenario, or the rig's DaqDriver
    (``daq``: ``daq_config``, ``device``, ``emulator_socket``; '' = rig_daq.yaml's). Realtime picks
    the command for sample k-d itself, so its backend queues one sample (lockstep: the config's d).
    ValueError (the device's error; nothing was written to it) when it cannot be opened."""
    hw_cfg = cfg if s.mode == "lockstep" else cfg.replace(**{"loop.delay_samples": 1})
    if s.backend == "sim":
        # joint_sensing 'kinematic' (wearer, robust_kinematic): a KinematicSimDriver, whose measurement
        # carries the filter's x_c'' (effort[1]) for the observer and controller nodes
        from ..closed_loop import sim_driver

        return sim_driver(hw_cfg, get_scenario(s.scenario)), f"sim:{s.scenario}"
    from ...daq.calibration import default_daq_config_path, load_daq_config
    from ...daq.device import DeviceError
    from ...daq.driver import DaqDriver, make_device

    daq = daq or {}
    path = daq.get("daq_config") or str(default_daq_config_path())
    try:
        conf = load_daq_config(path)
        device = make_device(conf, daq.get("device", ""), daq.get("emulator_socket", ""))
    except (ParameterError, ValueError) as exc:
        raise ValueError(f"daq_config: {exc}") from None
    try:
        drv = DaqDriver(hw_cfg, conf, device, hw_cfg.loop.delay_samples)
    except DeviceError as exc:
        device.close()
        raise ValueError(f"device: {exc} (nothing was written to the device)") from None
    if s.mode == "lockstep" and not device.scan_clocked:
        drv.close()
        raise ValueError(f"mode lockstep needs a scan-clocked device (the rig emulator with --clock scan); "
                         f"{device.describe()} runs on the wall clock: use mode realtime")
    return drv, device.describe()


def velocity_mismatch(s: DriverSettings, hw: Hardware) -> str:
    """The warning ('' if none) for a rig backend whose velocity filter leans on the joint model while
    the scenario says a person moves the joint (``joint_sensing`` 'kinematic', e.g. ``wearer``): the
    model-aided filter and the joint model's x_c'' are then wrong (measured on the emulator's wearer,
    3 s: 22.2 N against 1.28 N with ``filter.velocity_method: kinematic``; docs/rig.md)."""
    if s.backend != "daq" or get_scenario(s.scenario).joint_sensing != "kinematic":
        return ""
    if getattr(hw, "velocity_method", None) == "model":
        return (f"scenario {s.scenario!r}: a person moves the joint, but the rig's velocity filter is model-aided "
                f"(daq config filter.velocity_method: model): phi', x_c' and x_c'' come from the joint model, which "
                f"has no person in it (22.2 N against 1.28 N on the emulator's wearer); set "
                f"filter.velocity_method: kinematic")
    return ""


def limit_violation(m: Measurement, relief_Pa: float, force_limit_N: float, angle_limit_rad: float) -> str:
    """What of ``m`` is beyond a limit ('' if nothing): a chamber pressure above relief, |F_L| above
    the force limit, |phi| beyond the joint limit (the first of them, named with its value)."""
    if max(m.pressure_A_Pa, m.pressure_B_Pa) > relief_Pa:
        return (f"pressure above relief: p_A {m.pressure_A_Pa:.4g} Pa, p_B {m.pressure_B_Pa:.4g} Pa "
                f"> relief_pressure_Pa {relief_Pa:g}")
    if abs(m.force_N) > force_limit_N:
        return f"force beyond limit: |F_L| {abs(m.force_N):.4g} N > force_limit_N {force_limit_N:g}"
    if abs(m.joint_angle_rad) > angle_limit_rad:
        return (f"joint angle beyond limit: |phi| {abs(m.joint_angle_rad):.4g} rad > plant.joint_angle_limit_rad "
                f"{angle_limit_rad:g}")
    return ""


class DriverComponent:
    """The driver node's per-sample policy around a :class:`~lepex_ros.core.hardware.Hardware` (module docstring).

    Public state the node reads: ``hw`` (the backend, None before configure), ``settings``,
    ``device``, ``sampling`` (active and not finished), ``finished``, ``awaiting_peers``,
    ``estop``, ``sensor_fault``, ``limit_fault``, ``loop_fault``, ``thread_fault``, the counters
    of :meth:`status`, ``stats`` (:class:`PeriodStats`), ``latency`` / ``latency_run``.
    """

    def __init__(self, log: Callable[[str, str], None] | None = None):
        self.events: deque[tuple[str, str]] = deque(maxlen=1000)
        self._log = log if log is not None else (lambda level, text: self.events.append((level, text)))
        self.wd_missing = ""              # the input found missing at the last watchdog trip (report_window)
        self.rejected_logged = 0
        self.hw: Optional[Hardware] = None
        self.settings: Optional[DriverSettings] = None
        self.device = ""
        self.period_ns = 1_000_000
        self.estop = False           # the e-stop latch (survives every lifecycle transition)
        self.thread_fault = ""       # the sampling thread failed
        self.sensor_fault = ""       # daq: the latched sensor fault
        self.sampling = False        # active and not finished
        self._reset_counters()

    def _reset_counters(self) -> None:
        self.cmds: dict[int, tuple[float, int]] = {}   # realtime: stamp -> (volts, arrival monotonic ns)
        self.stamps: deque = deque(maxlen=1)           # the newest d sample stamps
        self.k_published = -1
        self.prev_stamp_ns: Optional[int] = None
        self.delay = 1
        self.u_committed = 0.0
        self.cmd_fresh_ns = 0
        self.ahead = False           # realtime: the plant is integrated over the interval of the last sample
        self.wd_tripped = False
        self.wd_trips = 0
        self.wd_last_reaction_s = math.nan
        self.wd_unreported = 0       # trips not yet logged (the tick never formats strings)
        self.wd_recovered = 0        # recoveries not yet logged
        self.late = 0
        self.late_window = 0
        self.applied = 0
        self.unmatched = 0
        self.clamped = 0
        self.rejected = 0
        self.reject_streak = 0
        self.last_reject_exc: Optional[BadMessage] = None
        self.ignored_inactive = 0
        self.overruns = 0
        self.resends = 0
        self.finished = False
        self.awaiting_peers = False
        self.last_publish_ns = 0
        self.stats = PeriodStats(self.period_ns)
        self.latency = LatencyWindow()       # per diagnostics window
        self.latency_run = LatencyWindow()   # since configure
        self.limit_fault = ""
        self.loop_fault = ""
        self.n_samples = 0

    # ------------------------------------------------------------------ lifecycle
    def configure(self, cfg: Config, s: DriverSettings, hw: Hardware, device: str) -> None:
        """Take the checked settings and the opened backend; counters and latches afresh (not the e-stop)."""
        self.settings, self.hw, self.device = s, hw, device
        T = cfg.loop.sample_period_s
        self.period_ns = int(round(T * 1e9))
        self._reset_counters()
        self.delay = cfg.loop.delay_samples
        self.timeout_ns = int(round(s.command_timeout_s * 1e9))
        self.stall = StallPolicy(s.command_timeout_s, s.safe_ramp_s)
        self.limit_V = s.valve_limit_V
        self.angle_limit_rad = cfg.plant.joint_angle_limit_rad
        self.resend_ns = int(round(s.lockstep_resend_s * 1e9))
        self.n_samples = int(round(s.duration_s / T)) + 1 if s.duration_s > 0 else 0
        self.u_committed = hw.u_now_V
        self.thread_fault = ""
        self.sensor_fault = ""
        note = velocity_mismatch(s, hw)
        if note:
            self._log("warning", note)

    def describe(self, timing: str = "") -> str:
        """The configure log line (``timing``: the sampling thread's method, realtime)."""
        s = self.settings
        return (f"configured: backend {s.backend} ({self.device}), scenario {s.scenario}, mode {s.mode}, "
                f"T {self.period_ns * 1e-9:g} s, command timeout {s.command_timeout_s:g} s, valve limit "
                f"+-{s.valve_limit_V:g} V, {'duration for ever' if not self.n_samples else f'{self.n_samples} samples'}"
                + (f", timing: {timing}" if s.mode == "realtime" and timing else ""))

    def activate(self, now_ns: int) -> str:
        """Start sampling (monotonic ``now_ns``); the problem ('' if none) when it cannot."""
        if self.finished:
            return "the configured duration has been run; clean up and configure again"
        self.stats.restart()
        self.prev_stamp_ns = None
        self.cmds.clear()
        self.stamps = deque(maxlen=self.delay)
        self.cmd_fresh_ns = now_ns
        self.wd_tripped = False
        self.stall.reset()
        self.sampling = True
        self.hw.enable()
        return ""

    def start_watchdog(self, now_ns: int) -> None:
        """Realtime, the readers matched (or given up on): the first sample follows; the watchdog counts from now."""
        self.awaiting_peers = False
        self.cmd_fresh_ns = now_ns

    def make_safe(self) -> None:
        """Stop sampling and put 0 V on the valve (idempotent)."""
        self.sampling = False
        if self.hw is not None:
            self.hw.force_valve(0.0)
        self.u_committed = 0.0

    def thread_failed(self, text: str) -> None:
        """The sampling thread raised: latched in ``thread_fault``, logged, sampling stopped at 0 V."""
        self.thread_fault = text
        self._log("error", text + "; valve 0 V, sampling stopped")
        self.make_safe()

    def close(self) -> None:
        """The backend released (a rig: safe state first)."""
        hw, self.hw = self.hw, None
        if hw is not None and hasattr(hw, "close"):
            hw.close()

    # ------------------------------------------------------------------ per sample
    def read(self, stamp_ns: int, now_ns: int, count_misses: bool) -> Measurement:
        """The sample to publish at ``stamp_ns`` (monotonic ``now_ns``): a new one, or after a
        re-activation the stored one reporting the voltage now held; judged against the limits and
        for a sensor fault; the duration ends sampling (valve 0 V) at its last sample."""
        hw = self.hw
        if self.k_published == hw.k:
            m = hw.meas                       # same plant state: keep the sample, report the voltage now held
            m.valve_command_V = hw.u_now_V
        else:
            m = hw.sample()
            if not self.limit_fault:
                self._check_limits(m)
            fault = sensor_fault(hw)
            if fault is not None and not self.sensor_fault:
                self.sensor_fault = str(fault)
                self._log("error", f"{self.sensor_fault}: valve 0 V, valve and pump disabled (latched until "
                                   "cleanup + configure)")
        self.k_published = hw.k
        if stamp_ns != self.prev_stamp_ns:
            self.stamps.append(stamp_ns)
        self.prev_stamp_ns = stamp_ns
        self.last_publish_ns = now_ns
        self.stats.add(now_ns, count_misses=count_misses)
        if self.n_samples and hw.k + 1 >= self.n_samples:
            self.finished = True
            self.sampling = False
            hw.force_valve(0.0)
            self.u_committed = 0.0
            self._log("info", f"duration reached after {hw.k + 1} samples: sampling stopped, valve 0 V")
        return m

    def _check_limits(self, m: Measurement) -> None:
        s = self.settings
        why = limit_violation(m, s.relief_pressure_Pa, s.force_limit_N, self.angle_limit_rad)
        if why:
            self.limit_fault = f"limit at sample {m.sample}: {why}"
            self.estop = True
            if s.backend == "daq":
                self.hw.force_valve(0.0)      # a rig: 0 V and the enables low now, not at the next commit
            self._log("error", f"{self.limit_fault}: latched safe stop, valve 0 V (reset with ~/reset_estop once "
                               "back in range)")

    def limits_exceeded(self) -> bool:
        """The newest sample is still beyond a limit."""
        m = self.hw.meas if self.hw is not None else None
        s = self.settings
        return m is not None and bool(limit_violation(m, s.relief_pressure_Pa, s.force_limit_N, self.angle_limit_rad))

    def commit_tick(self, now_ns: int) -> None:
        """Realtime, at a tick: commit the voltage for the interval starting now (the first tick of an
        activation has no sample to answer: it commits the held, i.e. safe, voltage)."""
        if self.ahead:
            u = self.realtime_voltage(now_ns) if self.prev_stamp_ns is not None else self.u_committed
            self.hw.commit(u)
            self.u_committed = u
            self.ahead = False

    def integrated(self) -> None:
        """The node ran ``hw.integrate()`` for the sample just published (outside its lock)."""
        self.ahead = True

    def realtime_voltage(self, now_ns: int) -> float:
        """The voltage to commit at this tick; no string work here (1 kHz path)."""
        # the command for [t_k, t_k+1) answers sample k-d (d = loop.delay_samples)
        cmd = self.cmds.pop(self.stamps[0], None) if len(self.stamps) == self.stamps.maxlen else None
        stall = self.stall
        if cmd is not None:
            self.cmd_fresh_ns = cmd[1]
            self.applied += 1
            if self.wd_tripped:
                self.wd_tripped = False
                self.wd_recovered += 1           # logged by the node's diagnostics
            stall.fresh()
            u = self.saturate(cmd[0])
        else:
            self.late += 1
            self.late_window += 1
            # no fresh command: hold, then ramp to the safe 0 V (core.watchdog: a stall is not a dead
            # controller); judged under a fault too, so that ~/reset_estop sees a missing controller
            u = stall.voltage(now_ns - self.cmd_fresh_ns, self.u_committed)
            if stall.tripped and not self.wd_tripped:
                self.wd_tripped = True
                self.wd_trips += 1
                self.wd_last_reaction_s = (now_ns - self.cmd_fresh_ns) * 1e-9
                self.wd_unreported += 1          # the node's diagnostics name the missing input and log
        if self.estop or self.reject_streak > self.settings.max_consecutive_rejects or self.sensor_fault:
            return 0.0                            # faults are no stall: safe at once
        return u

    def saturate(self, u: float) -> float:
        if abs(u) > self.limit_V:
            self.clamped += 1
            return math.copysign(self.limit_V, u)
        return u

    def _accept(self, item) -> bool:
        """Count a command: True if usable (a finite number), else a reject (the streak grows)."""
        if isinstance(item, BadMessage):
            self.rejected += 1
            self.reject_streak += 1
            self.last_reject_exc = item
            return False
        self.reject_streak = 0
        return True

    def realtime_command(self, stamp_ns: int, item, arrival_ns: int, latency_ns: int) -> None:
        """Realtime: a command taken at a tick (its volts, or the BadMessage its parse raised),
        ``arrival_ns`` (monotonic) and ``latency_ns`` (sample stamp -> arrival, or -1)."""
        if not self.sampling:
            self.ignored_inactive += 1
            return
        if not self._accept(item):
            return
        stamps = self.stamps
        if stamps and stamp_ns >= stamps[0]:          # older answers can never be applied
            self.cmds[stamp_ns] = (item, arrival_ns)
            if len(self.cmds) > 4 * self.delay + 4:
                for old in [k for k in self.cmds if k < stamps[0]]:
                    del self.cmds[old]
        if 0 <= latency_ns < 1_000_000_000:
            self.latency.add(latency_ns)
            self.latency_run.add(latency_ns)

    def local_answer(self, stamp_ns: int, u: Optional[float], done_ns: int, latency_ns: int) -> None:
        """The loop manager's answer to the sample just read (None: none; non-finite: rejected as on the topic)."""
        if u is None:
            return
        if not -math.inf < u < math.inf:
            self._accept(BadMessage(f"loop manager: non-finite command {u!r}", NON_FINITE))
            return
        self.reject_streak = 0
        self.cmds[stamp_ns] = (u, done_ns)
        self.latency.add(latency_ns)
        self.latency_run.add(latency_ns)

    def lockstep_command(self, stamp_ns: int, item) -> bool:
        """Lockstep: a command; True if it answered the current sample and the sim advanced one sample
        (the node then publishes the next one)."""
        if not self.sampling:
            self.ignored_inactive += 1
            return False
        if not self._accept(item):
            return False
        if stamp_ns != self.prev_stamp_ns:
            self.unmatched += 1
            return False
        v = 0.0 if self.estop else self.saturate(item)
        self.applied += 1
        self.hw.advance(v)
        self.u_committed = v
        return True

    @property
    def lockstep_stamp_ns(self) -> int:
        """Lockstep: the stamp of the current sample (sim time k T)."""
        return self.hw.k * self.period_ns

    def lockstep_due(self, now_ns: int, peers_ready: Callable[[], bool]) -> Optional[int]:
        """Lockstep, polled: the stamp of the sample to publish now, or None. The first of an activation
        once ``peers_ready()`` (a sample nobody receives would leave the loop waiting for ever); an
        unanswered one again after ``lockstep_resend_s`` (counted in ``resends``)."""
        if not self.sampling:
            return None
        if self.awaiting_peers:
            if peers_ready():
                self.awaiting_peers = False
                return self.lockstep_stamp_ns
        elif self.resend_ns > 0 and now_ns - self.last_publish_ns > self.resend_ns:
            self.resends += 1
            return self.prev_stamp_ns
        return None

    def stop_now(self) -> None:
        """SIGINT/SIGTERM, from a signal handler (no lock): a sim's valve at 0 V now; a device is never
        touched from a handler (the sampling thread's next tick, or the node's make_safe, writes it)."""
        self.sampling = False
        hw = self.hw
        if isinstance(hw, SimDriver):
            hw.force_valve(0.0)

    # ------------------------------------------------------------------ e-stop and faults
    def latch_estop(self) -> bool:
        """Latch the e-stop (the next commit is 0 V; a rig's output at once); True if it was latched already."""
        was = self.estop
        self.estop = True
        if self.settings is not None and self.settings.backend == "daq" and self.hw is not None:
            self.hw.force_valve(0.0)
        return was

    def estop_request(self) -> tuple[bool, str]:
        """``~/estop``: latch (logged the first time); (success, message) of the answer."""
        was = self.latch_estop()
        if not was:
            self._log("warning", "E-STOP latched: valve 0 V until ~/reset_estop")
        return True, "e-stop latched: valve 0 V" + (" (already latched)" if was else "")

    def reset_request(self) -> tuple[bool, str]:
        """``~/reset_estop``: :meth:`reset_estop`, a refusal logged as a warning, a clearing as info."""
        ok, message = self.reset_estop()
        if self.estop and not ok:
            self._log("warning", message)
        elif message.startswith("e-stop cleared"):
            self._log("info", message)
        return ok, message

    def latch_loop_fault(self, text: str) -> None:
        """A loop manager step raised: the e-stop latched with this reason."""
        self.loop_fault = text
        self.latch_estop()

    def reset_estop(self) -> tuple[bool, str]:
        """``~/reset_estop``: (success, message); refused while a fault persists."""
        faults = self.faults()
        if not self.estop:
            return True, "e-stop was not latched"
        if faults:
            return False, "reset refused while a fault persists: " + "; ".join(faults)
        self.estop = False
        self.limit_fault = ""
        self.loop_fault = ""
        if self.hw is not None and self.sampling:
            self.hw.enable()           # daq: the enables the e-stop dropped
        return True, "e-stop cleared: valve follows commands again"

    @property
    def last_reject(self) -> str:
        return "" if self.last_reject_exc is None else str(self.last_reject_exc)

    def faults(self) -> list[str]:
        """The faults that persist now (each refuses ``~/reset_estop``)."""
        out = []
        realtime = self.settings is not None and self.settings.mode == "realtime"
        if self.sampling and realtime and self.wd_tripped:
            out.append("command watchdog tripped (no fresh valve commands)")
        if self.settings is not None and self.reject_streak > self.settings.max_consecutive_rejects:
            out.append(f"valve commands being rejected ({self.last_reject})")
        if self.thread_fault:
            out.append(self.thread_fault)
        if self.sensor_fault:
            out.append(self.sensor_fault + " (latched until cleanup + configure)")
        if self.limit_fault and self.limits_exceeded():
            out.append(self.limit_fault + " (still beyond the limit)")
        return out

    # ------------------------------------------------------------------ 1 Hz
    def take_window(self, now_ns: Optional[int] = None) -> dict[str, Any]:
        """The numbers of the diagnostics window, copied and reset (the caller holds the lock);
        ``stalled``: lockstep, no answer for LOCKSTEP_STALL_NS before monotonic ``now_ns``."""
        s = self.settings
        stalled = (now_ns is not None and s is not None and s.mode == "lockstep" and not self.awaiting_peers
                   and now_ns - self.last_publish_ns > LOCKSTEP_STALL_NS)
        mean, std, mx = self.stats.summary()
        lw = self.latency
        w = {"period_mean_s": mean, "period_std_s": std, "period_max_s": mx, "misses": self.stats.window_misses,
             "samples": self.stats.n, "latency_mean_s": lw.mean_s(), "latency_p50_s": lw.quantile_s(0.5),
             "latency_p99_s": lw.quantile_s(0.99), "latency_max_s": lw.max * 1e-9 if lw.n else math.nan,
             "late": self.late_window, "trips": self.wd_unreported, "recovered": self.wd_recovered,
             "tripped": self.wd_tripped,
             "applied_V": self.hw.u_now_V if (self.hw is not None and self.sampling) else 0.0,
             "stall_state": self.stall.state if hasattr(self, "stall") else "ok", "stalled": stalled,
             "have_hw": self.hw is not None}
        self.stats.reset_window()
        lw.reset()
        self.late_window = self.wd_unreported = self.wd_recovered = 0
        return w

    def inputs_in_question(self, w: Mapping[str, Any]) -> bool:
        """Window ``w`` calls for naming the missing input (a watchdog trip, a lockstep stall)."""
        return bool(w["tripped"] or w["stalled"] or w["trips"]) and w["have_hw"]

    @property
    def input_stale_ns(self) -> int:
        """An input this far behind the newest sample counts as missing."""
        return max(self.timeout_ns, 2 * self.period_ns * max(self.delay, 1))

    def report_window(self, w: Mapping[str, Any], missing: str) -> str:
        """Log what window ``w`` saw (a watchdog trip naming ``missing``, the input found missing; new
        rejects; a recovery), once each; return the missing input to report while the trip lasts."""
        if missing and (w["tripped"] or w["trips"]):
            self.wd_missing = missing            # the newest view while the trip lasts
        if w["trips"]:
            self._log("warning", f"command watchdog tripped ({w['trips']} time(s) in the last period, {self.wd_trips} "
                                 f"in all): no fresh valve command for {self.wd_last_reaction_s * 1e3:.1f} ms (> "
                                 f"{self.timeout_ns * 1e-6:g} ms): valve ramping to 0 V over {self.stall.ramp_ns * 1e-6:g} "
                                 f"ms; missing: {self.wd_missing}")
        if self.rejected != self.rejected_logged:
            self._log("warning", f"valve commands rejected: {self.rejected - self.rejected_logged} in the last period, "
                                 f"{self.rejected} so far (last: {self.last_reject})")
            self.rejected_logged = self.rejected
        if w["recovered"] and not w["tripped"]:
            self._log("info", f"valve commands resumed: watchdog cleared (trip {self.wd_trips})")
        return self.wd_missing

    def values(self, w: Mapping[str, Any]) -> dict[str, str]:
        """The policy's /diagnostics values for window ``w`` (:meth:`take_window`)."""
        s, hw, run = self.settings, self.hw, self.latency_run
        samples = w["samples"]
        realtime = s is not None and s.mode == "realtime"
        return {
            "backend": s.backend if s else "", "scenario": s.scenario if s else "", "mode": s.mode if s else "",
            "device": self.device,
            "sensor_fault": self.sensor_fault or "none",
            "missed_scans": str(getattr(hw, "missed", 0)),
            "sampling": str(self.sampling).lower(),
            "sample": "" if hw is None else str(hw.k),
            "sim_time_s": "" if hw is None else f"{hw.k * self.period_ns * 1e-9:.6f}",
            "loop_period_mean_s": f"{w['period_mean_s']:.6g}", "loop_period_std_s": f"{w['period_std_s']:.6g}",
            "loop_period_max_s": f"{w['period_max_s']:.6g}",
            "deadline_misses": str(self.stats.misses), "deadline_misses_window": str(w["misses"]),
            "overruns": str(self.overruns),
            "late_commands": str(self.late), "applied_commands": str(self.applied),
            "command_latency_mean_s": f"{w['latency_mean_s']:.6g}", "command_latency_max_s": f"{w['latency_max_s']:.6g}",
            "command_latency_p50_s": f"{w['latency_p50_s']:.6g}", "command_latency_p99_s": f"{w['latency_p99_s']:.6g}",
            "samples_window": str(samples),
            "command_latency_run_p50_s": f"{run.quantile_s(0.5):.6g}",
            "command_latency_run_p99_s": f"{run.quantile_s(0.99):.6g}",
            "command_latency_run_max_s": f"{run.max * 1e-9 if run.n else math.nan:.6g}",
            "late_ratio_window": f"{w['late'] / samples:.6g}" if samples else "nan",
            "deadline_miss_ratio_window": f"{w['misses'] / samples:.6g}" if samples else "nan",
            "limit_fault": self.limit_fault or "none",
            "unmatched_commands": str(self.unmatched), "clamped_commands": str(self.clamped),
            "ignored_inactive_commands": str(self.ignored_inactive),
            "watchdog": ("tripped" if self.wd_tripped else "ok") if (realtime and self.sampling) else (
                "n/a (lockstep)" if s is not None and s.mode == "lockstep" else "idle"),
            "watchdog_trips": str(self.wd_trips), "watchdog_state": w["stall_state"],
            "watchdog_time_to_safe_s": f"{self.stall.time_to_safe_s:.6g}" if hasattr(self, "stall") else "nan",
            "watchdog_last_reaction_s": f"{self.wd_last_reaction_s:.6g}",
            "estop": "latched" if self.estop else "clear",
            "rejected_commands": str(self.rejected), "last_reject_reason": self.last_reject,
            "max_consecutive_rejects": str(s.max_consecutive_rejects) if s else "",
            "lockstep_resends": str(self.resends),
            "applied_voltage_V": f"{w['applied_V']:.6g}",
            "finished": str(self.finished).lower(),
        }

    def status(self, state: str, w: Mapping[str, Any], values: Mapping[str, str], missing: str,
               node_values: Mapping[str, str]) -> tuple[int, str, dict[str, str]]:
        """The 1 Hz status: (level 0/1/2, message, values) for window ``w``, whose :meth:`values` were
        copied under the lock; logs the window (:meth:`report_window`). ``missing``: the input the
        node found missing ('' if not asked); ``node_values`` follow the policy's, ``missing_input``
        ends them. Realtime and sampling, an OK status is judged by the loop statistics."""
        wd_missing = self.report_window(w, missing)
        out = {"lifecycle_state": state, **values, **node_values, "missing_input": missing or wd_missing or "none"}
        level, message = self.summary(state, wd_missing)
        s = self.settings
        if s is not None and s.mode == "realtime" and self.sampling and level == 0:
            stats_level, stats_msg = judge(s.thresholds, w["samples"], w["late"], w["misses"], w["latency_p99_s"])
            if stats_level:
                level = 2 if stats_level == STATS_ERROR else 1
                message = f"loop statistics: {stats_msg}"
        return level, message, out

    def summary(self, state: str, missing: str) -> tuple[int, str]:
        """(level 0/1/2, message) of the status; ``state`` the lifecycle state, ``missing`` the input the
        node found missing on a watchdog trip."""
        s = self.settings
        if self.thread_fault:
            return 2, self.thread_fault + ": valve 0 V"
        if self.sensor_fault:
            return 2, self.sensor_fault + ": valve 0 V (latched)"
        if self.limit_fault:
            return 2, self.limit_fault + ": latched safe stop, valve 0 V"
        if self.loop_fault:
            return 2, f"loop manager: {self.loop_fault}: valve 0 V, e-stop latched"
        if self.estop:
            return 2, "e-stop latched: valve 0 V"
        if self.sampling and s is not None and self.reject_streak > s.max_consecutive_rejects:
            return 1, "rejecting valve commands: valve 0 V"
        if self.sampling and s is not None and s.mode == "realtime" and self.wd_tripped:
            return 1, (f"command watchdog tripped: valve {self.stall.state} (ramp to 0 V; missing: "
                       f"{missing or '?'})")
        if self.finished:
            return 0, "duration reached: sampling stopped, valve 0 V"
        if not self.sampling:
            return 0, f"{state}: not sampling, valve 0 V"
        if self.awaiting_peers:
            return 0, ("lockstep: waiting for a controller (measurement reader + command writer)"
                       if s.mode == "lockstep" else
                       "realtime: waiting for min_measurement_readers measurement readers")
        return 0, f"sampling ({s.mode})"
