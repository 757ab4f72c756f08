"""``hydraulic_driver``: the valve/sensor side of the loop as a ROS 2 lifecycle node.

The node is thin: the plant, the sensors and the valve hold are :class:`lepex_ros.core.loop.SimDriver`
(the ``sim`` backend); the node decides *which* voltage the driver gets each sample (fresh command,
hold, or the safe 0 V), stamps and publishes the samples, and reports what it did.

Interfaces (docs/ros_interfaces.md is the contract)
---------------------------------------------------
Publishes ``/lepex/measurement`` and ``/lepex/sim_truth`` (sensor_msgs/JointState, one per sample,
stamped with the sample's stamp), ``/clock`` (rosgraph_msgs/Clock, lockstep only, published before
the measurement of the same sample) and ``/diagnostics`` (diagnostic_msgs/DiagnosticArray, 1 Hz on
the steady clock, in every lifecycle state). Subscribes ``/lepex/valve_command``. Services
``~/estop`` and ``~/reset_estop`` (std_srvs/Trigger) plus the standard lifecycle services
(``~/change_state``, ``~/get_state``, ...).

Parameters: the ``plant``, ``loop`` and ``sensors`` groups of the schema (:func:`declare_schema`)
and the node's own (read at configure; a change takes effect at the next configure):

``backend``            'sim' | 'daq' (the rig's A/D and D/A through a device, config/rig_daq.yaml)
``scenario``           'paper' | 'robust': which plant and sensors the sim backend runs
``daq_config``         daq: channel map and calibration file ('' : config/rig_daq.yaml of the package)
``device``             daq: 'comedi' | 'emulated' ('' : rig_daq.yaml's device.driver)
``emulator_socket``    daq, emulated: the rig emulator's socket ('' : rig_daq.yaml's)
``mode``               'lockstep' | 'realtime'
``command_timeout_s``  0.005: command watchdog (realtime, wall clock)
``valve_limit_V``      plant.valve_voltage_limit_V: command saturation (<= the plant's limit)
``duration_s``         0 = forever; else sampling stops after round(duration_s / T) + 1 samples
``autostart``          false; true: configure + activate at start (``lepex run``)
``lockstep_resend_s``  1.0: lockstep only, re-publish the current sample (same stamp) when no
                       command answered it for this long (a sample published before the controller
                       subscribed is otherwise lost for ever); 0 disables. A repeated stamp
                       *replaces* the earlier message of that stamp.
``sampling_priority``  0: realtime only, SCHED_FIFO priority of the sampling thread (0: normal
                       scheduling; refused priorities are logged and the thread runs normally)
``sampling_cpu``       -1: realtime only, pin the sampling thread to this CPU (-1: no pinning)
``lock_memory``        false: realtime only, mlockall(MCL_CURRENT | MCL_FUTURE) before sampling
                       (all three report in diagnostics ``timing`` when refused; docs/rig.md)

The daq backend
---------------
:class:`lepex_ros.daq.driver.DaqDriver` replaces the SimDriver: the node steps it the same way; a
device that cannot be opened (Comedi library or device file missing, emulator not running)
refuses configure with the device's error and nothing is ever written to it. Lockstep needs a
scan-clocked device (the emulator with ``--clock scan``). A sensor fault (``daq.faults``: rail,
out of range, rate, frozen, missed scan, device failure) puts the rig in the safe state at the
scan that shows it (0 V, valve and pump enables low), latches until cleanup + configure
(``~/reset_estop`` cannot clear it), is reported as ERROR on ``/diagnostics`` (``sensor_fault``)
and logged; sampling goes on with the valve safe. ``/lepex/sim_truth`` is not published.

Valve voltage, precisely
------------------------
The measurement of sample k reports the voltage the driver holds over [t_k, t_k+1), and the sim
integrates that interval with exactly that voltage.

* Unconfigured / inactive / finished: nothing is sampled or integrated, nothing is published, no
  command is stored (commands received then are dropped, not queued: ``ignored_inactive_commands``).
* Right after configure the SimDriver is at rest with the valve at its rest voltage
  (``SimDriver.hold_V``, -0.844 V on the paper rig: the opening that holds the scenario's initial
  force against the leakage), which ``lepex sim`` also starts from, so a lockstep run equals
  ``lepex sim`` sample for sample. The first measurement after configure + activate therefore
  reports ``hold_V``.
* deactivate / cleanup / shutdown / error / SIGINT / SIGTERM / the end of ``duration_s`` set the
  held voltage to 0 V; the first measurement after a re-activation reports 0.0 V (lockstep
  re-publishes the current sample, same stamp k*T, with 0 V; realtime commits 0 V for the next
  sample, the interval already integrated keeps the voltage its measurement reported).
* The e-stop, the watchdog and persistent bad commands act at the next commit, i.e. from the next
  sample on (realtime: within one period; the sim never changes the voltage of an interval whose
  measurement is already published). A DAQ backend would write 0 V to the output at once.

realtime mode
    A dedicated thread samples every T on absolute CLOCK_MONOTONIC deadlines with
    ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` called through ctypes (Python has no
    binding; the call releases the GIL), falling back to ``time.sleep`` of the remaining time to
    the same absolute deadlines where libc's call is unavailable (diagnostics ``timing`` says
    which). A deadline passed by more than one period is skipped (counted as ``overruns``); the
    plant always advances exactly T per tick. ``main()`` lowers CPython's GIL switch interval to
    0.1 ms so that a busy executor thread delays a tick by at most that. The stamp is the wall
    clock (``time.time_ns``) at the tick. Tick k: take the newest command, choose the voltage (that
    command if it answers sample k-1, i.e. its stamp equals that sample's; otherwise the voltage
    held is kept and the tick counted as late), commit it, sample, publish, then integrate
    [t_k, t_k+1). The integration does not depend on the next command, so it runs while the
    controller computes and the measurement leaves before it (0.16 ms paper, 0.24 ms robust)
    instead of after it. The command subscription is not served by the executor: the sampling
    thread takes from it at each tick (it lives on a hidden node of the same context,
    ``_hydraulic_driver_commands``, that no executor spins), so a command only has to reach the
    DDS reader before the deadline, without a wake-up of the executor thread on the critical path;
    its arrival time is the DDS ``received_timestamp``. No fresh command for more than
    ``command_timeout_s`` since the arrival of the last applied one (or since activation) trips
    the watchdog: 0 V until a fresh command arrives (one warning per trip, at most one per second
    if it flaps; one info on recovery).
lockstep mode
    Sample k is stamped k*T (sim time; /clock carries it too); the driver advances exactly one
    sample (``SimDriver.advance``) per command whose stamp equals the current sample's, from the
    command callback (all in the executor thread). Other stamps are ignored
    (``unmatched_commands``). The first sample of an activation is published once the measurement
    publisher has matched a reader and the command subscription a writer (checked every 10 ms;
    a sample published before the controller matched would be lost and the loop would wait for
    ever); ``lockstep_resend_s`` re-sends an unanswered sample as a further guard. The watchdog
    does not apply: sim time stands still without commands, so no command can be stale.

Commands are saturated at +-``valve_limit_V``; a malformed or non-finite command
(:class:`~lepex_ros.ros.conversions.BadMessage`) is rejected and counted, the held voltage is kept
(lockstep: the sim does not advance), and after more than ``REJECT_LIMIT`` consecutive rejected
commands the valve is held at 0 V until a valid one arrives. The e-stop latches 0 V (commands are
ignored) across all lifecycle transitions until ``~/reset_estop``, which is refused while a fault
persists (realtime watchdog tripped, commands being rejected, a sampling-thread failure).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import math
from collections import deque
import os
import signal
import sys
import threading
import time
from typing import Optional

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from lifecycle_msgs.srv import ChangeState
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from lepex_ros.core.loop import SimDriver
from lepex_ros.core.loopstats import ERROR as STATS_ERROR, WARN as STATS_WARN, LatencyWindow, PeriodStats, Thresholds, judge
from lepex_ros.core.params import ParameterError
from lepex_ros.core.scenarios import SCENARIOS, get_scenario
from lepex_ros.ros import codecs, conversions as conv
from lepex_ros.core.watchdog import DEFAULT_HOLD_S, DEFAULT_RAMP_S, StallPolicy
from lepex_ros.ros import scheduling
from lepex_ros.ros.gc_pauses import freeze_heap, monitor as gc_monitor
from lepex_ros.ros.node_utils import CLOCK_QOS, COMMAND_QOS, COMMAND_WRITER_QOS, DIAGNOSTICS_QOS, LOOP_QOS, LOOP_WRITER_QOS, make_executor, spin_until_stopped, take_all
from lepex_ros.ros.params import declare_schema

NODE_NAME = "hydraulic_driver"
from ..interfaces import CLOCK_TOPIC, COMMAND_TOPIC, DIAGNOSTICS_TOPIC, MEASUREMENT_TOPIC  # noqa: E402
from ..interfaces import ESTIMATE_TOPIC, REFERENCE_TOPIC  # noqa: E402
from ..interfaces import COMMAND_NAMES, ESTIMATE_NAMES, MEASUREMENT_NAMES, TRUTH_NAMES  # noqa: E402
from ..interfaces import PreviewError, preview_span_ns  # noqa: E402
from ..interfaces import SIM_TRUTH_TOPIC as TRUTH_TOPIC  # noqa: E402

BACKENDS = ("sim", "daq")
MODES = ("lockstep", "realtime")
REJECT_LIMIT = 3          # more consecutive rejected commands than this: valve held at 0 V
DIAGNOSTICS_PERIOD_S = 1.0
SCHEMA_GROUPS = ("plant", "loop", "sensors", "observer", "controller", "pid")   # the last three: in_process_loop
GIL_SWITCH_INTERVAL_S = 1e-4     # lepex_stack only: four nodes' callbacks share the GIL with the sampling thread
LOCKSTEP_POLL_S = 0.01    # lockstep: first-sample gate and re-send check
REALTIME_READER_WAIT_S = 10.0   # realtime: the first sample waits at most this long for its readers
LOG_THROTTLE_S = 1.0      # watchdog trip/recovery and reject logs: at most one per second each


_SUCCESS, _FAILURE, _ERROR = (TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE,
                              TransitionCallbackReturn.ERROR)


# ----------------------------------------------------------------------------- timing
class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class AbsoluteSleeper:
    """Sleep to absolute ``time.monotonic_ns()`` deadlines (Linux CLOCK_MONOTONIC)."""

    CLOCK_MONOTONIC = 1
    TIMER_ABSTIME = 1
    EINTR = 4

    def __init__(self):
        self._fn = None
        if sys.platform.startswith("linux"):
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
                fn = libc.clock_nanosleep
                fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.POINTER(_Timespec)]
                fn.restype = ctypes.c_int
                self._fn, self._ts = fn, _Timespec()
            except (OSError, AttributeError):
                self._fn = None
        self.method = ("clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)" if self._fn is not None
                       else "time.sleep to absolute monotonic deadlines")

    def sleep_until(self, deadline_ns: int) -> None:
        if self._fn is None:
            remaining = deadline_ns - time.monotonic_ns()
            if remaining > 0:
                time.sleep(remaining * 1e-9)
            return
        ts = self._ts
        ts.tv_sec, ts.tv_nsec = divmod(deadline_ns, 1_000_000_000)
        while self._fn(self.CLOCK_MONOTONIC, self.TIMER_ABSTIME, ctypes.byref(ts), None) == self.EINTR:
            pass


def realtime_setup(priority: int, cpu: int, lock_memory: bool, log) -> str:
    """SCHED_FIFO ``priority`` and affinity ``cpu`` for the calling thread, mlockall if asked.

    Returns the description for diagnostics ``timing``; what the system refuses is named there and
    logged as a warning, and the thread runs on (normal scheduling, any CPU, pageable memory).
    """
    parts = []
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(int(priority), 99)))  # this thread only
            parts.append(f"SCHED_FIFO {priority}")
        except (OSError, AttributeError) as exc:
            parts.append(f"normal (SCHED_FIFO {priority} refused: {exc}; see docs/rig.md, rtprio)")
    else:
        parts.append("normal")
    if cpu >= 0:
        try:
            os.sched_setaffinity(0, {int(cpu)})          # on Linux pid 0 is the calling thread
            parts.append(f"CPU {cpu}")
        except (OSError, AttributeError, ValueError) as exc:
            parts.append(f"any CPU (affinity {cpu} refused: {exc})")
    if lock_memory:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.mlockall(3) != 0:                    # MCL_CURRENT | MCL_FUTURE
                raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
            parts.append("memory locked")
        except (OSError, AttributeError) as exc:
            parts.append(f"memory not locked (mlockall refused: {exc}; see docs/rig.md, memlock)")
    text = ", ".join(parts)
    if "refused" in text:
        log.warning(f"sampling thread: {text}")
    return text


# ----------------------------------------------------------------------------- the node
class HydraulicDriver(LifecycleNode):
    """The lifecycle driver node (see the module docstring for the behaviour)."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        self._guard_change_state_service()
        self.bridge = declare_schema(self, groups=SCHEMA_GROUPS)
        self._declare("backend", "sim", f"hardware backend, one of {', '.join(BACKENDS)}")
        self._declare("daq_config", "", "daq: channel map and calibration YAML ('': config/rig_daq.yaml)")
        self._declare("device", "", "daq: 'comedi' or 'emulated' ('': rig_daq.yaml device.driver)")
        self._declare("emulator_socket", "", "daq, emulated: socket path of lepex rig-emulator ('': rig_daq.yaml)")
        self._declare("scenario", "paper", f"sim backend plant/sensors, one of {', '.join(SCENARIOS)}")
        self._declare("mode", "realtime",
                      "'realtime': 1 kHz on the wall clock; 'lockstep': one sample per command, sim time on /clock")
        self._declare("command_timeout_s", DEFAULT_HOLD_S,
                      "command watchdog: no fresh command for this long (wall clock): the held voltage starts "
                      "its ramp to the safe 0 V (core.watchdog.StallPolicy) [unit: s]")
        self._declare("safe_ramp_s", DEFAULT_RAMP_S,
                      "command watchdog: the ramp from the held voltage to 0 V after command_timeout_s; the valve "
                      "is safe command_timeout_s + safe_ramp_s after the last fresh command; 0: a step [unit: s]")
        self._declare("valve_limit_V", float(self.bridge.config.plant.valve_voltage_limit_V),
                      "command saturation +- (at most plant.valve_voltage_limit_V) [unit: V]")
        self._declare("duration_s", 0.0, "0: sample for ever; else stop after round(duration_s/T)+1 samples [unit: s]")
        self._declare("autostart", False, "configure and activate at start")
        self._declare("lockstep_resend_s", 1.0,
                      "lockstep: re-publish an unanswered sample after this long; 0: never [unit: s]")
        self._declare("min_measurement_readers", 1,
                      "the first sample waits for this many matched measurement readers "
                      "(lepex run: observer, reference, controller and recorder, so none misses sample 0)")
        self._declare("sampling_priority", 0,
                      "realtime: SCHED_FIFO priority of the sampling thread (1..99); 0: normal scheduling")
        self._declare("sampling_cpu", -1, "realtime: CPU the sampling thread is pinned to; -1: no pinning")
        self._declare("lock_memory", False, "realtime: mlockall(MCL_CURRENT|MCL_FUTURE) before sampling")
        for f in dataclasses.fields(Thresholds):
            self._declare(f"diag_{f.name}", float(f.default),
                          f"diagnostics: {f.name.replace('_', ' ')} of a 1 s window above which the status is "
                          f"{'WARN' if '_warn_' in f.name else 'ERROR'}" + (" [unit: s]" if f.name.endswith("_s") else ""))
        self._declare("in_process_loop", False,
                      "realtime: observer, reference and controller run in the sampling thread (no topic hops); "
                      "estimate, reference and command are still published")
        self._declare("controller_kind", "adaptive", "in_process_loop: adaptive, pid or literal")
        self._declare("reference", "", "in_process_loop: KIND:key=value,... ('': the scenario's)")
        self._declare("force_limit_N", 1200.0, "|measured F_L| above this: latched safe stop [unit: N]")
        self._declare("relief_pressure_Pa", 6.0e6, "a measured chamber pressure above this: latched safe stop [unit: Pa]")

        self._lock = threading.RLock()
        self._sleeper = AbsoluteSleeper()
        self._sim: Optional[SimDriver] = None
        self._local = None               # in_process_loop: core.loop.InProcessLoop
        self._pubs: dict = {}
        self._cmd_sub = None
        self._cmd_node = None
        self._lockstep_timer = None
        self._thread: Optional[threading.Thread] = None
        self._sampling = False           # True while active and not finished
        self._stopping = False           # SIGINT/SIGTERM: valve safe, publish nothing more
        self._estop = False              # the e-stop latch (survives every lifecycle transition)
        self._fault = ""                 # an exception in the sampling thread
        self._sensor_fault = ""          # daq: the latched sensor fault
        self._device = ""
        self._reset_counters()
        self._mode, self._backend, self._scenario = "", "", ""
        self._priority = "normal"
        self._period_ns = int(round(self.bridge.config.loop.sample_period_s * 1e9))

        self.scheduling = scheduling.declare_scheduling(self, NODE_NAME)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        self._diag_timer = self.create_timer(DIAGNOSTICS_PERIOD_S, self.publish_diagnostics, clock=steady)
        self.create_service(Trigger, "~/estop", self._on_estop)
        self.create_service(Trigger, "~/reset_estop", self._on_reset_estop)

    # ------------------------------------------------------------------ setup helpers
    def _declare(self, name, default, description):
        # numbers are dynamically typed so that `valve_limit_V: 5` (an integer in YAML) is accepted
        d = ParameterDescriptor(name=name, description=description, dynamic_typing=isinstance(default, float))
        self.declare_parameter(name, default, d)

    def _guard_change_state_service(self) -> None:
        """An invalid transition requested over ``~/change_state`` makes rclpy 7.1 raise RCLError out of
        the service callback, i.e. out of ``executor.spin`` (it would kill the node): answer
        ``success=False`` instead."""
        srv = getattr(self, "_service_change_state", None)
        if srv is None:
            return
        inner = srv.callback

        def change_state(req: ChangeState.Request, resp: ChangeState.Response):
            try:
                return inner(req, resp)
            except _rclpy.RCLError as exc:
                self.get_logger().warning(f"transition {req.transition.id} {req.transition.label!r} refused in state "
                                          f"{self.lifecycle_state}: {exc}")
                resp.success = False
                return resp

        srv.callback = change_state

    def _reset_counters(self) -> None:
        self._k_published: Optional[int] = None  # sim.k of the sample last published (for re-activation)
        self._prev_stamp_ns: Optional[int] = None  # stamp of the last published sample in this activation
        self._cmds: dict = {}            # realtime: valid commands by answered stamp: (u_V, arrival monotonic ns)
        self._stamps = deque(maxlen=1)   # realtime: stamps of the last d published samples
        self._delay = 1
        self._u_committed = 0.0
        self._cmd_fresh_ns = 0
        self._ahead = False              # realtime: the plant is integrated over the interval of the last sample
        self._wd_tripped = False
        self._wd_trips = 0
        self._wd_last_reaction_s = math.nan
        self._wd_missing = ""
        self._wd_unreported = 0          # trips not yet logged (the tick never formats strings)
        self._wd_recovered = 0           # recoveries not yet logged
        self._late = 0
        self._applied = 0
        self._unmatched = 0
        self._clamped = 0
        self._rejected = 0
        self._reject_streak = 0
        self._last_reject_exc = None     # the newest rejected command's BadMessage (formatted at 1 Hz only)
        self._rejected_logged = 0
        self._ignored_inactive = 0
        self._overruns = 0
        self._resends = 0
        self._finished = False
        self._awaiting_peers = False     # lockstep: first sample of the activation not yet published
        self._last_publish_ns = 0
        self._stats = PeriodStats(getattr(self, "_period_ns", 1_000_000))
        self._latency = LatencyWindow()     # realtime, sample stamp -> command arrival, per diagnostics window
        self._latency_run = LatencyWindow()  # the same since configure
        self._late_window = 0
        self._samples_window = 0
        self._inputs = {}                   # topic -> [newest stamp ns, reader]: which input went missing
        self._limit_fault = ""

    @property
    def lifecycle_state(self) -> str:
        sm = getattr(self, "_state_machine", None)
        return sm.current_state[1] if sm is not None else "unknown"

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            return self._configure()
        except Exception as exc:  # noqa: BLE001 - rclpy would swallow it silently
            self.get_logger().error(f"configure failed: {exc!r}")
            self._teardown()
            return _ERROR

    def _configure(self) -> TransitionCallbackReturn:
        log = self.get_logger()
        p = {n: self.get_parameter(n).value for n in ("backend", "scenario", "mode", "command_timeout_s",
                                                      "safe_ramp_s", "valve_limit_V", "duration_s", "lockstep_resend_s")}
        for n in ("command_timeout_s", "safe_ramp_s", "valve_limit_V", "duration_s", "lockstep_resend_s"):
            v = p[n]
            p[n] = float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan
        cfg = self.bridge.config
        problem = None
        if p["backend"] not in BACKENDS:
            problem = f"backend {p['backend']!r}: unknown; allowed: {', '.join(BACKENDS)}"
        elif p["scenario"] not in SCENARIOS:
            problem = f"scenario {p['scenario']!r}: unknown; allowed: {', '.join(SCENARIOS)}"
        elif p["mode"] not in MODES:
            problem = f"mode {p['mode']!r}: unknown; allowed: {', '.join(MODES)}"
        elif not (math.isfinite(p["command_timeout_s"]) and p["command_timeout_s"] > 0):
            problem = f"command_timeout_s {p['command_timeout_s']!r}: must be a finite number > 0"
        elif not (math.isfinite(p["safe_ramp_s"]) and p["safe_ramp_s"] >= 0):
            problem = f"safe_ramp_s {p['safe_ramp_s']!r}: must be a finite number >= 0 (0: a step to 0 V)"
        elif not 0 < p["valve_limit_V"] <= cfg.plant.valve_voltage_limit_V:
            problem = (f"valve_limit_V {p['valve_limit_V']!r}: must be in (0, plant.valve_voltage_limit_V = "
                       f"{cfg.plant.valve_voltage_limit_V:g}] V")
        elif not (math.isfinite(p["duration_s"]) and p["duration_s"] >= 0):
            problem = f"duration_s {p['duration_s']!r}: must be a finite number >= 0 (0: for ever)"
        elif not p["lockstep_resend_s"] >= 0:
            problem = f"lockstep_resend_s {p['lockstep_resend_s']!r}: must be a number >= 0 (0: never)"
        else:
            th = {f.name: self.get_parameter(f"diag_{f.name}").value for f in dataclasses.fields(Thresholds)}
            bad = [k for k, v in th.items() if isinstance(v, bool) or not isinstance(v, (int, float))]
            limits = {n: self.get_parameter(n).value for n in ("force_limit_N", "relief_pressure_Pa")}
            if bad:
                problem = f"diag_{bad[0]} {th[bad[0]]!r}: must be a number"
            elif Thresholds(**{k: float(v) for k, v in th.items()}).problems():
                problem = "diagnostics thresholds: " + "; ".join(Thresholds(**{k: float(v) for k, v in th.items()}).problems())
            elif not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
                         for v in limits.values()):
                problem = f"force_limit_N / relief_pressure_Pa {limits}: must be finite numbers > 0"
            else:
                self._thresholds = Thresholds(**{k: float(v) for k, v in th.items()})
                self._force_limit_N, self._relief_Pa = float(limits["force_limit_N"]), float(limits["relief_pressure_Pa"])
        if problem:
            log.error(f"configure refused: {problem}")
            return _FAILURE

        self._backend, self._scenario, self._mode = p["backend"], p["scenario"], p["mode"]
        self._timeout_ns = int(round(p["command_timeout_s"] * 1e9))
        self._stall = StallPolicy(p["command_timeout_s"], p["safe_ramp_s"])
        self._limit_V = p["valve_limit_V"]
        self._angle_limit = cfg.plant.joint_angle_limit_rad
        self._resend_ns = int(round(p["lockstep_resend_s"] * 1e9))
        T = cfg.loop.sample_period_s
        self._period_ns = int(round(T * 1e9))
        self._n_samples = int(round(p["duration_s"] / T)) + 1 if p["duration_s"] > 0 else 0
        with self._lock:
            # realtime picks the command answering sample k-d itself (so it may arrive up to d samples
            # late); lockstep commits through SimDriver's own d-sample queue, exactly as lepex sim
            self._delay = cfg.loop.delay_samples
            sim_cfg = cfg if self._mode == "lockstep" else cfg.replace(**{"loop.delay_samples": 1})
            if self._backend == "daq":
                problem = self._open_daq(sim_cfg)
                if problem:
                    log.error(f"configure refused: {problem}")
                    return _FAILURE
            else:
                self._sim = SimDriver(sim_cfg, get_scenario(self._scenario))
                self._device = f"sim:{self._scenario}"
            self._local = None
            if self.get_parameter("in_process_loop").value:
                problem = self._make_local_loop(cfg)
                if problem:
                    log.error(f"configure refused: {problem}")
                    self._sim = None
                    return _FAILURE
            self._reset_counters()
            self._u_committed = self._sim.u_now_V
            self._fault = ""
            self._sensor_fault = ""
            self._limit_fault = ""
        # raw CDR (ros.codecs): the floats patched into a byte template, ~2 us instead of ~14 us for a message
        # object; the driver's own codec instances (a codec is not thread-safe; lepex_stack shares the module)
        self._meas_codec, self._truth_codec = codecs.JointStateCodec(MEASUREMENT_NAMES, "measurement"), \
            codecs.JointStateCodec(TRUTH_NAMES, "sim truth")
        self._clock_msg = ClockMsg()
        self._pubs = {"measurement": self.create_publisher(JointState, MEASUREMENT_TOPIC, LOOP_WRITER_QOS)}
        if self._backend == "sim":        # a rig has no truth to publish
            self._pubs["truth"] = self.create_publisher(JointState, TRUTH_TOPIC, LOOP_WRITER_QOS)
        if self._local is not None:       # what the three nodes would publish, for the recorder
            self._pubs["estimate"] = self.create_publisher(JointState, ESTIMATE_TOPIC, LOOP_WRITER_QOS)
            self._pubs["reference"] = self.create_publisher(JointTrajectory, REFERENCE_TOPIC, LOOP_WRITER_QOS)
            self._pubs["command"] = self.create_publisher(JointState, COMMAND_TOPIC, COMMAND_WRITER_QOS)
        if self._mode == "lockstep":
            self._pubs["clock"] = self.create_publisher(ClockMsg, CLOCK_TOPIC, CLOCK_QOS)
            self._lockstep_timer = self.create_timer(LOCKSTEP_POLL_S, self._lockstep_poll,
                                                   clock=Clock(clock_type=ClockType.STEADY_TIME))
        # a private node of the same context that no executor spins (hidden name, no global arguments:
        # topics resolve with this node's remappings first): the realtime command reader, and the
        # readers that tell which input went missing (keep last 1, taken only when asked)
        self._cmd_node = rclpy.create_node(f"_{self.get_name()}_commands", context=self.context,
                                           namespace=self.get_namespace(), use_global_arguments=False,
                                           enable_rosout=False, start_parameter_services=False)
        self._inputs = {
            topic: [None, self._cmd_node.create_subscription(ty, self.resolve_topic_name(topic), lambda msg: None,
                                                             COMMAND_QOS, raw=True)]
            for topic, ty in ((ESTIMATE_TOPIC, JointState), (REFERENCE_TOPIC, JointTrajectory))}
        if self._mode == "realtime" and self._local is not None:
            self._cmd_sub = None                  # commands are computed here, none are taken
        elif self._mode == "realtime":
            # Polled by the sampling thread at each tick instead of delivered by the executor: the
            # command then needs only to reach the DDS reader before the deadline, not also to be
            # scheduled through the executor thread (one wake-up less on the critical path). A
            # subscription of this node would be waited on by the executor, so it lives on a private
            # node of the same context that no executor spins (hidden name, no global arguments:
            # the topic is resolved with this node's remappings first).
            self._cmd_sub = self._cmd_node.create_subscription(
                JointState, self.resolve_topic_name(COMMAND_TOPIC), lambda msg: None, COMMAND_QOS, raw=True)
        else:
            self._cmd_sub = self.create_subscription(JointState, COMMAND_TOPIC, self._on_command, COMMAND_QOS,
                                                     raw=True)
        self._cmd_codec = codecs.JointStateCodec(COMMAND_NAMES, "valve command")
        log.info(f"configured: backend {self._backend} ({self._device}), scenario {self._scenario}, mode {self._mode}, T {T:g} s, "
                 f"command timeout {self._timeout_ns * 1e-9:g} s, valve limit +-{self._limit_V:g} V, "
                 f"{'duration for ever' if not self._n_samples else f'{self._n_samples} samples'}"
                 + (f", timing: {self._sleeper.method}" if self._mode == "realtime" else ""))
        return _SUCCESS

    def _make_local_loop(self, cfg) -> str:
        from lepex_ros.core.loop import InProcessLoop
        from lepex_ros.core.references import ReferenceSpecError, parse_reference_spec

        if self._mode != "realtime":
            return "in_process_loop: realtime only (lockstep over topics is exact already)"
        kind, spec = self.get_parameter("controller_kind").value, self.get_parameter("reference").value
        if kind not in ("adaptive", "pid", "literal"):
            return f"controller_kind {kind!r}: unknown; allowed: adaptive, pid, literal"
        scenario = get_scenario(self._scenario)
        try:
            ref = parse_reference_spec(spec) if spec else scenario.reference
        except ReferenceSpecError as exc:
            return f"reference: {exc}"
        self._local = InProcessLoop(kind, scenario.model_params(cfg.plant), cfg.replace(**{"loop.delay_samples": 1}),
                                    ref, scenario.initial_force_N)
        self._est_codec, self._ref_msg = codecs.JointStateCodec(ESTIMATE_NAMES, "estimate"), conv.new_reference_msg()
        self._out_cmd_codec = codecs.JointStateCodec(COMMAND_NAMES, "valve command")
        return ""

    def _open_daq(self, cfg) -> str:
        """Build and open the daq backend into ``self._sim``; return the problem ('' if none). Caller holds the lock."""
        from lepex_ros.daq.calibration import default_daq_config_path, load_daq_config
        from lepex_ros.daq.device import DeviceError
        from lepex_ros.daq.driver import DaqDriver, make_device

        path = self.get_parameter("daq_config").value or str(default_daq_config_path())
        try:
            daq = load_daq_config(path)
            device = make_device(daq, self.get_parameter("device").value, self.get_parameter("emulator_socket").value)
        except (ParameterError, ValueError) as exc:
            return f"daq_config: {exc}"
        try:
            drv = DaqDriver(cfg, daq, device, cfg.loop.delay_samples)
        except DeviceError as exc:
            device.close()
            return f"device: {exc} (nothing was written to the device)"
        if self._mode == "lockstep" and not device.scan_clocked:
            drv.close()
            return (f"mode lockstep needs a scan-clocked device (the rig emulator with --clock scan); "
                    f"{device.describe()} runs on the wall clock: use mode realtime")
        self._sim, self._device = drv, device.describe()
        return ""

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            with self._lock:
                if self._finished:
                    self.get_logger().error("activate refused: the configured duration has been run; "
                                            "clean up and configure again")
                    return _FAILURE
                self._stats.restart()
                self._prev_stamp_ns = None
                self._cmds.clear()
                self._stamps = deque(maxlen=self._delay)
                self._cmd_fresh_ns = time.monotonic_ns()
                self._wd_tripped = False
                self._stall.reset()
                self._sampling = True
                self._sim.enable()
                if self._mode == "lockstep":
                    self._awaiting_peers = True
                    self._lockstep_poll()        # publishes the first sample now if a controller is there
            if self._mode == "realtime":
                self._drain_commands()
                self._thread = threading.Thread(target=self._run_realtime, name="hydraulic_driver_sampling",
                                                daemon=True)
                self._thread.start()
            self.get_logger().info(f"active: sampling ({self._mode})")
            return _SUCCESS
        except Exception as exc:  # noqa: BLE001
            self.get_logger().error(f"activate failed: {exc!r}")
            self.make_safe()
            return _ERROR

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.make_safe()
        self.get_logger().info("inactive: valve 0 V")
        return _SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown()
        return _SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown()
        return _SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.get_logger().error(f"lifecycle error (from {state.label}): valve 0 V, back to unconfigured")
        self._teardown()
        return _SUCCESS

    def make_safe(self) -> None:
        """Stop sampling and put 0 V on the valve (idempotent; any thread but the sampling one)."""
        with self._lock:
            self._sampling = False
            if self._sim is not None:
                self._sim.force_valve(0.0)
            self._u_committed = 0.0
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=1.0)
        self._thread = None

    def _teardown(self) -> None:
        self.make_safe()
        for pub in self._pubs.values():
            self.destroy_publisher(pub)
        self._pubs = {}
        if self._cmd_sub is not None and self._mode == "lockstep":
            self.destroy_subscription(self._cmd_sub)
        if self._cmd_node is not None:
            self._cmd_node.destroy_node()
            self._cmd_node = None
        self._inputs = {}
        self._cmd_sub = None
        if self._lockstep_timer is not None:
            self.destroy_timer(self._lockstep_timer)
            self._lockstep_timer = None
        with self._lock:
            sim, self._sim = self._sim, None
            if sim is not None and hasattr(sim, "close"):
                sim.close()                  # daq: safe state, device released

    def request_stop(self) -> None:
        """From a signal handler: no lock taken; the next tick puts 0 V on the valve and publishes nothing."""
        self._stopping = True
        self._sampling = False
        sim = self._sim
        if isinstance(sim, SimDriver):
            sim.force_valve(0.0)
        # a device is never touched from a signal handler (it may be mid-transfer in this thread):
        # the sampling thread's next tick, or spin_with_driver's make_safe, writes the safe state

    def autostart(self) -> bool:
        """Configure and activate (the ``autostart`` parameter); False (logged) if either fails."""
        for name, trigger in (("configure", self.trigger_configure), ("activate", self.trigger_activate)):
            try:
                ok = trigger() == _SUCCESS
            except _rclpy.RCLError as exc:
                self.get_logger().error(f"autostart: {name} not possible in state {self.lifecycle_state}: {exc}")
                return False
            if not ok:
                self.get_logger().error(f"autostart: {name} failed (state {self.lifecycle_state})")
                return False
        return True

    # ------------------------------------------------------------------ the loop
    def _publish_sample(self, stamp_ns: int, now_ns: int) -> None:
        """Sample (or re-publish the stored sample after a re-activation) and publish it; caller holds the lock."""
        sim = self._sim
        if self._k_published == sim.k:
            m = sim.meas                       # same plant state: keep the sample, report the voltage now held
            m.valve_command_V = sim.u_now_V
        else:
            m = sim.sample()
            if not self._limit_fault:
                self._check_limits(m)
            fault = getattr(sim, "fault", None)
            if fault is not None and not self._sensor_fault:
                self._sensor_fault = str(fault)
                self.get_logger().error(f"{self._sensor_fault}: valve 0 V, valve and pump disabled (latched until "
                                        "cleanup + configure)")
        if self._mode == "lockstep":
            c = self._clock_msg
            conv.set_stamp_ns(c.clock, stamp_ns)
            self._pubs["clock"].publish(c)
        self._pubs["measurement"].publish(codecs.encode_measurement(m, stamp_ns, self._meas_codec))
        if "truth" in self._pubs:
            self._pubs["truth"].publish(codecs.encode_truth(m, stamp_ns, self._truth_codec))
        self._k_published = sim.k
        if stamp_ns != self._prev_stamp_ns:
            self._stamps.append(stamp_ns)
        self._prev_stamp_ns = stamp_ns
        self._last_publish_ns = now_ns
        self._stats.add(now_ns, count_misses=self._mode == "realtime")
        if self._n_samples and sim.k + 1 >= self._n_samples:
            self._finished = True
            self._sampling = False
            sim.force_valve(0.0)
            self._u_committed = 0.0
            self.get_logger().info(f"duration reached after {sim.k + 1} samples: sampling stopped, valve 0 V")

    def _check_limits(self, m) -> None:
        """Pressure above relief, |F_L| above the force limit, |phi| beyond the joint limit: latched
        safe stop (the e-stop latch with this reason; ``~/reset_estop`` once the value is back in range)."""
        why = ""
        if max(m.pressure_A_Pa, m.pressure_B_Pa) > self._relief_Pa:
            why = (f"pressure above relief: p_A {m.pressure_A_Pa:.4g} Pa, p_B {m.pressure_B_Pa:.4g} Pa "
                   f"> relief_pressure_Pa {self._relief_Pa:g}")
        elif abs(m.force_N) > self._force_limit_N:
            why = f"force beyond limit: |F_L| {abs(m.force_N):.4g} N > force_limit_N {self._force_limit_N:g}"
        elif abs(m.joint_angle_rad) > self._angle_limit:
            why = (f"joint angle beyond limit: |phi| {abs(m.joint_angle_rad):.4g} rad > plant.joint_angle_limit_rad "
                   f"{self._angle_limit:g}")
        if why:
            self._limit_fault = f"limit at sample {m.sample}: {why}"
            self._estop = True
            if self._backend == "daq":
                self._sim.force_valve(0.0)       # a rig: 0 V and the enables low now, not at the next commit
            self.get_logger().error(f"{self._limit_fault}: latched safe stop, valve 0 V (reset with ~/reset_estop "
                                    "once back in range)")

    def _limits_exceeded(self) -> bool:
        m = self._sim.meas if self._sim is not None else None
        return m is not None and (max(m.pressure_A_Pa, m.pressure_B_Pa) > self._relief_Pa
                                  or abs(m.force_N) > self._force_limit_N or abs(m.joint_angle_rad) > self._angle_limit)

    def _missing_inputs(self) -> str:
        """Which loop input stopped: the newest estimate / reference stamp against the newest sample
        (caller holds the lock; takes from never-spun keep-last-1 readers, so it costs nothing per sample)."""
        newest = self._prev_stamp_ns
        if newest is None or not self._inputs:
            return ""
        behind = []
        for topic, entry in self._inputs.items():
            sub = entry[1]
            for data, _info in take_all(sub):
                try:                  # raw: a preview's end is a few struct reads, its deserialization ~2 ms
                    entry[0] = (preview_span_ns(data)[1] if topic == REFERENCE_TOPIC
                                else codecs.stamp_ns(data, topic))
                except (conv.BadMessage, PreviewError):
                    pass              # a malformed message says nothing about who is missing
            last = entry[0]
            node = "rbf_observer" if topic == ESTIMATE_TOPIC else "force_reference"
            if last is None:
                behind.append(f"{topic} ({node}): none received")
            elif newest - last > max(self._timeout_ns, 2 * self._period_ns * max(self._delay, 1)):   # lagging is not missing
                behind.append(f"{topic} ({node}): newest {1e-6 * (newest - last):.1f} ms behind the newest sample")
        if not behind:
            return f"{COMMAND_TOPIC} (force_controller): estimate and reference are current"
        return "; ".join(behind)

    def _unmatched_readers(self, readers: int) -> list[str]:
        """Publishers of the sampling thread still short of readers: measurement below ``readers``, any
        topic below the subscriptions the graph already lists for it (DDS matches lag the graph)."""
        short = []
        for key, pub in self._pubs.items():
            if key == "clock":
                continue
            want = self.count_subscribers(pub.topic_name)
            if key == "measurement":
                want = max(want, readers)
            if pub.get_subscription_count() < want:
                short.append(f"{pub.topic_name} {pub.get_subscription_count()}/{want}")
        return short

    def _run_realtime(self) -> None:
        own = self.get_parameter("sampling_priority").value > 0 or self.get_parameter("sampling_cpu").value >= 0
        if own:    # this thread's own setting; the process's scheduling (ros.scheduling) leaves it alone
            scheduling.OWN_SCHEDULING_TIDS.add(threading.get_native_id())
        self._priority = realtime_setup(self.get_parameter("sampling_priority").value,
                                        self.get_parameter("sampling_cpu").value,
                                        self.get_parameter("lock_memory").value, self.get_logger())
        if not own:
            self._priority = f"as the process: {self.scheduling_text}"
        T = self._period_ns
        # like lockstep's first sample: a sample published before the recorder (and the observer,
        # controller) matched is lost to them (volatile topics), so wait for min_measurement_readers
        # and for every reader the graph lists on the other topics this thread publishes (sim_truth, ...)
        readers = max(0, int(self.get_parameter("min_measurement_readers").value))   # 0: start at once
        self._awaiting_peers = True
        give_up = time.monotonic() + REALTIME_READER_WAIT_S      # a rig must not wait for ever on a monitor
        while self._sampling and not self._stopping:
            short = self._unmatched_readers(readers)
            if not short:
                break
            if time.monotonic() > give_up:
                self.get_logger().warning(f"realtime: readers not matched after {REALTIME_READER_WAIT_S:g} s "
                                          f"({', '.join(short)}): sampling anyway")
                break
            time.sleep(LOCKSTEP_POLL_S)
        with self._lock:
            self._awaiting_peers = False
            self._cmd_fresh_ns = time.monotonic_ns()       # the watchdog counts from the first sample
        deadline = time.monotonic_ns()
        try:
            while self._sampling:
                self._sleeper.sleep_until(deadline)
                now = time.monotonic_ns()
                lag = now - deadline
                if lag >= T:                       # skip the deadlines already passed
                    skipped = lag // T
                    self._overruns += skipped
                    deadline += skipped * T
                with self._lock:
                    if not self._sampling or self._stopping:
                        if self._stopping and self._sim is not None:
                            self._sim.force_valve(0.0)     # daq: the safe state from the thread owning the device
                        break
                    stamp = time.time_ns()
                    if self._local is None:
                        self._poll_commands(now)
                    sim = self._sim
                    if self._ahead:
                        # the first tick of a re-activation has no sample to answer: it commits the held (safe) voltage
                        u = self._realtime_voltage(now) if self._prev_stamp_ns is not None else self._u_committed
                        sim.commit(u)
                        self._u_committed = u
                        self._ahead = False
                    self._publish_sample(stamp, now)
                    integrate = self._sampling
                    if integrate and self._local is not None:
                        self._answer_locally(stamp)
                if integrate:
                    # outside the lock (0.1-0.3 ms): the executor thread's services and diagnostics need not
                    # wait for it; it touches only the plant, which nothing else steps
                    sim.integrate()
                    self._ahead = True
                deadline += T
        except Exception as exc:  # noqa: BLE001 - report, go safe, stop
            self._fault = f"sampling thread failed: {exc!r}"
            self.get_logger().error(self._fault + "; valve 0 V, sampling stopped")
            with self._lock:
                self._sampling = False
                if self._sim is not None:
                    self._sim.force_valve(0.0)

    def _answer_locally(self, stamp: int) -> None:
        """in_process_loop: the command answering the sample just published, computed here (caller holds the lock)."""
        loop = self._local
        u = loop.step(self._sim.meas)
        done = time.monotonic_ns()
        self._cmds[stamp] = (u, done)
        latency = time.time_ns() - stamp
        self._latency.add(latency)
        self._latency_run.add(latency)
        self._pubs["estimate"].publish(codecs.encode_estimate(loop.estimator.est, stamp, self._est_codec))
        self._pubs["reference"].publish(conv.fill_reference(self._ref_msg, loop.ref, stamp))
        self._pubs["command"].publish(codecs.encode_command(u, stamp, self._out_cmd_codec))

    def _realtime_voltage(self, now_ns: int) -> float:
        """The voltage to commit at this tick (caller holds the lock); no string work here (1 kHz path)."""
        # the command for [t_k, t_k+1) answers sample k-d (d = loop.delay_samples)
        cmd = self._cmds.pop(self._stamps[0], None) if len(self._stamps) == self._stamps.maxlen else None
        stall = self._stall
        if cmd is not None:
            self._cmd_fresh_ns = cmd[1]
            self._applied += 1
            if self._wd_tripped:
                self._wd_tripped = False
                self._wd_recovered += 1           # logged by the diagnostics callback
            stall.fresh()
        else:
            self._late += 1
            self._late_window += 1
        if cmd is not None:
            u = self._saturate(cmd[0])
        elif self._local is not None:
            # in_process_loop: this thread computed the answer to every sample it published, so a late
            # tick of its own (a stall) is no missing controller: hold; the watchdog guards the topic path
            u = self._u_committed
        else:
            # no fresh command: hold, then ramp to the safe 0 V (core.watchdog: a stall is not a dead
            # controller); judged under a fault too, so that ~/reset_estop sees a missing controller
            u = stall.voltage(now_ns - self._cmd_fresh_ns, self._u_committed)
            if stall.tripped and not self._wd_tripped:
                self._wd_tripped = True
                self._wd_trips += 1
                self._wd_last_reaction_s = (now_ns - self._cmd_fresh_ns) * 1e-9
                self._wd_unreported += 1          # the diagnostics callback names the missing input and logs
        if self._estop or self._reject_streak > REJECT_LIMIT or self._sensor_fault:
            return 0.0                            # faults are no stall: safe at once
        return u

    def _saturate(self, u: float) -> float:
        if abs(u) > self._limit_V:
            self._clamped += 1
            return math.copysign(self._limit_V, u)
        return u

    def _parse(self, data: bytes) -> Optional[tuple[float, int]]:
        """``(voltage, stamp ns)`` of a raw command, or None (rejected and counted: malformed or non-finite;
        logged by the diagnostics callback, not here)."""
        try:
            msg = self._cmd_codec.decode(data)
            u = conv.parse_command(msg)
            stamp = conv.stamp_to_ns(msg.header.stamp)
        except conv.BadMessage as exc:
            self._rejected += 1
            self._reject_streak += 1
            self._last_reject_exc = exc
            return None
        self._reject_streak = 0
        return u, stamp

    def _poll_commands(self, now_ns: int) -> None:
        """realtime: take what the command subscription holds (from the sampling thread, at the tick)."""
        sub = self._cmd_sub
        wall = time.time_ns()
        with sub.handle:
            while True:
                taken = sub.handle.take_message(sub.msg_type, sub.raw)
                if taken is None:
                    return
                msg, info = taken
                if not self._sampling:
                    self._ignored_inactive += 1
                    continue
                parsed = self._parse(msg)
                if parsed is None:
                    continue
                u, stamp = parsed
                received = info.get("received_timestamp", 0) or wall      # DDS arrival, system clock
                if self._stamps and stamp >= self._stamps[0]:   # older answers can never be applied
                    self._cmds[stamp] = (u, now_ns - max(0, wall - received))  # arrival, monotonic clock
                    if len(self._cmds) > 4 * self._delay + 4:
                        for old in [k for k in self._cmds if k < self._stamps[0]]:
                            del self._cmds[old]
                latency = received - stamp                                # sample stamp -> command arrival
                if 0 <= latency < 1_000_000_000:
                    self._latency.add(latency)
                    self._latency_run.add(latency)

    def _drain_commands(self) -> None:
        """realtime, at activation: drop what arrived while inactive (commands are never queued)."""
        if self._local is not None:
            self._local.reset()               # every activation starts the observer and controller afresh
        if self._mode == "realtime" and self._cmd_sub is not None:
            sampling, self._sampling = self._sampling, False
            self._poll_commands(time.monotonic_ns())
            self._sampling = sampling

    def _on_command(self, data: bytes) -> None:
        """lockstep: the command answering the current sample advances the sim by one sample."""
        if not self._sampling:
            self._ignored_inactive += 1
            return
        parsed = self._parse(data)
        if parsed is None:
            return
        u, stamp = parsed
        with self._lock:
            if not self._sampling or stamp != self._prev_stamp_ns:
                self._unmatched += 1
                return
            v = 0.0 if self._estop else self._saturate(u)
            self._applied += 1
            self._sim.advance(v)
            self._u_committed = v
            self._publish_sample(self._sim.k * self._period_ns, time.monotonic_ns())

    def _peers(self) -> bool:
        """A measurement reader and a command writer matched (DDS matches, not the graph cache)."""
        readers = max(1, int(self.get_parameter("min_measurement_readers").value))
        # every reader the graph lists on any topic this node publishes (the recorder's of sim_truth too:
        # a volatile sample sent before a reader matched is lost to it)
        return not self._unmatched_readers(readers) and self._cmd_sub.get_publisher_count() > 0

    def _lockstep_poll(self) -> None:
        """lockstep, every LOCKSTEP_POLL_S: publish the first sample of an activation once a controller is
        matched (a sample nobody receives would leave the loop waiting for ever), re-send an unanswered one."""
        with self._lock:
            if not self._sampling:
                return
            now = time.monotonic_ns()
            if self._awaiting_peers:
                if self._peers():
                    self._awaiting_peers = False
                    self._publish_sample(self._sim.k * self._period_ns, now)
            elif self._resend_ns > 0 and now - self._last_publish_ns > self._resend_ns:
                self._resends += 1
                self._publish_sample(self._prev_stamp_ns, now)

    # ------------------------------------------------------------------ e-stop
    def _on_estop(self, req: Trigger.Request, resp: Trigger.Response) -> Trigger.Response:
        with self._lock:               # the next commit (next sample) is 0 V; a rig's output at once
            was = self._estop
            self._estop = True
            if self._backend == "daq" and self._sim is not None:
                self._sim.force_valve(0.0)
        if not was:
            self.get_logger().warning("E-STOP latched: valve 0 V until ~/reset_estop")
        resp.success, resp.message = True, "e-stop latched: valve 0 V" + (" (already latched)" if was else "")
        return resp

    def _on_reset_estop(self, req: Trigger.Request, resp: Trigger.Response) -> Trigger.Response:
        with self._lock:
            faults = self._faults()
            if not self._estop:
                resp.success, resp.message = True, "e-stop was not latched"
            elif faults:
                resp.success, resp.message = False, "reset refused while a fault persists: " + "; ".join(faults)
            else:
                self._estop = False
                self._limit_fault = ""
                if self._sim is not None and self._sampling:
                    self._sim.enable()           # daq: the enables the e-stop dropped
                resp.success, resp.message = True, "e-stop cleared: valve follows commands again"
        if self._estop and not resp.success:
            self.get_logger().warning(resp.message)
        elif resp.message.startswith("e-stop cleared"):
            self.get_logger().info(resp.message)
        return resp

    @property
    def _last_reject(self) -> str:
        exc = self._last_reject_exc
        return "" if exc is None else str(exc)

    def _faults(self) -> list[str]:
        out = []
        if self._sampling and self._mode == "realtime" and self._wd_tripped:
            out.append("command watchdog tripped (no fresh valve commands)")
        if self._reject_streak > REJECT_LIMIT:
            out.append(f"valve commands being rejected ({self._last_reject})")
        if self._fault:
            out.append(self._fault)
        if self._sensor_fault:
            out.append(self._sensor_fault + " (latched until cleanup + configure)")
        if self._limit_fault and self._limits_exceeded():
            out.append(self._limit_fault + " (still beyond the limit)")
        return out

    # ------------------------------------------------------------------ diagnostics
    def publish_diagnostics(self) -> None:
        # Under the lock only the numbers are copied (the sampling thread waits for it); reading the
        # input monitors, formatting and logging happen after it is released.
        with self._lock:
            mean, std, mx = self._stats.summary()
            window_misses = self._stats.window_misses
            samples = self._stats.n
            self._stats.reset_window()
            lw = self._latency
            lat_mean, lat_p50, lat_p99 = lw.mean_s(), lw.quantile_s(0.5), lw.quantile_s(0.99)
            lat_max = lw.max * 1e-9 if lw.n else math.nan
            lw.reset()
            late_window, self._late_window = self._late_window, 0
            trips, self._wd_unreported = self._wd_unreported, 0
            recovered, self._wd_recovered = self._wd_recovered, 0
            tripped = self._wd_tripped
            stalled = (self._mode == "lockstep" and not self._awaiting_peers
                       and time.monotonic_ns() - self._last_publish_ns > 500_000_000)   # no answer for 0.5 s
            sim = self._sim
            applied = sim.u_now_V if (sim is not None and self._sampling) else 0.0
            stall_state = self._stall.state if hasattr(self, "_stall") else "ok"
        missing = self._missing_inputs() if (tripped or stalled or trips) and sim is not None else ""
        if missing and (tripped or trips):
            self._wd_missing = missing            # the newest view while the trip lasts
        if trips:
            self.get_logger().warning(
                f"command watchdog tripped ({trips} time(s) in the last period, {self._wd_trips} in all): no fresh "
                f"valve command for {self._wd_last_reaction_s * 1e3:.1f} ms (> {self._timeout_ns * 1e-6:g} ms): "
                f"valve ramping to 0 V over {self._stall.ramp_ns * 1e-6:g} ms; missing: {self._wd_missing}")
        rejected = self._rejected
        if rejected != self._rejected_logged:
            self.get_logger().warning(f"valve commands rejected: {rejected - self._rejected_logged} in the last period, "
                                      f"{rejected} so far (last: {self._last_reject})")
            self._rejected_logged = rejected
        if recovered and not tripped:
            self.get_logger().info(f"valve commands resumed: watchdog cleared (trip {self._wd_trips})")
        # formatted without the lock: a value read while the sampling thread updates it is at most one tick old
        state = self.lifecycle_state
        realtime = self._mode == "realtime"
        watchdog = ("tripped" if self._wd_tripped else "ok") if (realtime and self._sampling) else (
            "n/a (lockstep)" if self._mode == "lockstep" else "idle")
        values = {
            "lifecycle_state": state,
            "backend": self._backend, "scenario": self._scenario, "mode": self._mode, "device": self._device,
            "sensor_fault": self._sensor_fault or "none",
            "missed_scans": str(getattr(sim, "missed", 0)),
            "timing": (f"{self._sleeper.method}, sampling thread {self._priority}" if realtime
                       else "lockstep (one sample per command)"),
            "sampling": str(self._sampling).lower(),
            "sample": "" if sim is None else str(sim.k),
            "sim_time_s": "" if sim is None else f"{sim.k * self._period_ns * 1e-9:.6f}",
            "loop_period_mean_s": f"{mean:.6g}", "loop_period_std_s": f"{std:.6g}",
            "loop_period_max_s": f"{mx:.6g}",
            "deadline_misses": str(self._stats.misses), "deadline_misses_window": str(window_misses),
            "overruns": str(self._overruns),
            "late_commands": str(self._late), "applied_commands": str(self._applied),
            "command_latency_mean_s": f"{lat_mean:.6g}", "command_latency_max_s": f"{lat_max:.6g}",
            "command_latency_p50_s": f"{lat_p50:.6g}", "command_latency_p99_s": f"{lat_p99:.6g}",
            "samples_window": str(samples),
            "measurement_readers_matched": str(self._pubs["measurement"].get_subscription_count()
                                               if "measurement" in self._pubs else 0),
            "command_latency_run_p50_s": f"{self._latency_run.quantile_s(0.5):.6g}",
            "command_latency_run_p99_s": f"{self._latency_run.quantile_s(0.99):.6g}",
            "command_latency_run_max_s": f"{self._latency_run.max * 1e-9 if self._latency_run.n else math.nan:.6g}",
            "in_process_loop": str(self._local is not None).lower(),
            "late_ratio_window": f"{late_window / samples:.6g}" if samples else "nan",
            "deadline_miss_ratio_window": f"{window_misses / samples:.6g}" if samples else "nan",
            "missing_input": missing or self._wd_missing or "none",
            "limit_fault": self._limit_fault or "none",
            "unmatched_commands": str(self._unmatched), "clamped_commands": str(self._clamped),
            "ignored_inactive_commands": str(self._ignored_inactive),
            "watchdog": watchdog, "watchdog_trips": str(self._wd_trips), "watchdog_state": stall_state,
            "watchdog_time_to_safe_s": f"{self._stall.time_to_safe_s:.6g}" if hasattr(self, "_stall") else "nan",
            "scheduling": self.scheduling_text,
            "watchdog_last_reaction_s": f"{self._wd_last_reaction_s:.6g}",
            "estop": "latched" if self._estop else "clear",
            "rejected_commands": str(self._rejected), "last_reject_reason": self._last_reject,
            "lockstep_resends": str(self._resends),
            "applied_voltage_V": f"{applied:.6g}",
            "finished": str(self._finished).lower(),
        }
        gcm = gc_monitor()
        if gcm is not None:
            values.update(gcm.values())
        level, message = self._summary(state, watchdog, window_misses)
        if realtime and self._sampling and level == DiagnosticStatus.OK:
            stats_level, stats_msg = judge(self._thresholds, samples, late_window, window_misses, lat_p99)
            if stats_level:
                level = DiagnosticStatus.ERROR if stats_level == STATS_ERROR else DiagnosticStatus.WARN
                message = f"loop statistics: {stats_msg}"
        status = DiagnosticStatus(level=level, name=f"{self.get_name()}: loop", message=message,
                                  hardware_id=f"{self._backend or 'none'}:{self._scenario or 'none'}",
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(arr)

    def _summary(self, state: str, watchdog: str, window_misses: int) -> tuple[bytes, str]:
        if self._fault:
            return DiagnosticStatus.ERROR, self._fault + ": valve 0 V"
        if self._sensor_fault:
            return DiagnosticStatus.ERROR, self._sensor_fault + ": valve 0 V (latched)"
        if self._limit_fault:
            return DiagnosticStatus.ERROR, self._limit_fault + ": latched safe stop, valve 0 V"
        if self._estop:
            return DiagnosticStatus.ERROR, "e-stop latched: valve 0 V"
        if self._sampling and self._reject_streak > REJECT_LIMIT:
            return DiagnosticStatus.WARN, "rejecting valve commands: valve 0 V"
        if watchdog == "tripped":
            return DiagnosticStatus.WARN, (f"command watchdog tripped: valve {self._stall.state} (ramp to 0 V; missing: "
                                           f"{self._wd_missing or '?'})")
        if self._finished:
            return DiagnosticStatus.OK, "duration reached: sampling stopped, valve 0 V"
        if not self._sampling:
            return DiagnosticStatus.OK, f"{state}: not sampling, valve 0 V"
        if self._awaiting_peers:
            return DiagnosticStatus.OK, ("lockstep: waiting for a controller (measurement reader + command writer)"
                                         if self._mode == "lockstep" else
                                         "realtime: waiting for min_measurement_readers measurement readers")
        return DiagnosticStatus.OK, f"sampling ({self._mode})"


# ----------------------------------------------------------------------------- entry point
def spin_with_driver(driver: "HydraulicDriver", others=(), executor_kind: str = "events") -> int:
    """Spin ``driver`` (and ``others``, the composed loop) until SIGINT/SIGTERM; return the exit code.

    ``executor_kind``: rclpy's EventsExecutor (~100 us per message against the SingleThreadedExecutor's
    ~400 us, ../shared/rt_probe; ``LEPEX_EXECUTOR=single`` forces the latter). An earlier measurement
    blamed it for a recorder that lost realtime samples; those were samples published before DDS had
    matched the recorder's readers, which the sampling thread now waits for.
    The valve goes safe before anything is torn down: the signal handler only asks the driver to
    stop (no lock taken in the handler), the loop ends within one 0.1 s spin, then make_safe,
    the lifecycle shutdown transition, and the nodes are destroyed. Autostart failure exits 1.
    """
    freeze_heap()                    # ros.gc_pauses: no full collection walks the start-up heap
    executor = make_executor(prefer=executor_kind)
    for n in (*others, driver):
        executor.add_node(n)
    stop = threading.Event()

    def on_signal(signum, frame):
        driver.request_stop()
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    rc = 0
    try:
        if driver.get_parameter("autostart").value and not driver.autostart():
            rc = 1
            stop.set()
        spin_until_stopped(executor, driver, stop)   # returns within 0.1 s of a signal
    finally:
        driver.make_safe()
        driver.get_logger().info("shutting down: valve 0 V")
        if driver.lifecycle_state in ("unconfigured", "inactive", "active"):
            try:
                driver.trigger_shutdown()
            except Exception as exc:  # noqa: BLE001 - best effort; the valve is already safe
                driver.get_logger().warning(f"lifecycle shutdown transition failed: {exc!r}")
        executor.shutdown(timeout_sec=1.0)
        for n in (*others, driver):
            n.destroy_node()
        rclpy.try_shutdown()
        for s, h in previous.items():
            signal.signal(s, h)
    return rc


def main(args=None) -> int:
    """Run the node until SIGINT/SIGTERM (see :func:`spin_with_driver`)."""
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except _rclpy.RCLError as exc:          # e.g. a params file rcl cannot parse (names file and line)
        print(f"{NODE_NAME}: refusing to start: {exc}", file=sys.stderr)
        return 2
    try:
        driver = HydraulicDriver()
    except ParameterError as exc:
        rclpy.logging.get_logger(NODE_NAME).fatal(f"refusing to start: {exc}")
        rclpy.try_shutdown()
        return 2
    return spin_with_driver(driver)


if __name__ == "__main__":
    sys.exit(main())
