"""``hydraulic_driver``: the valve/sensor side of the loop as a ROS 2 lifecycle node.

The node declares, wires, spins and publishes; what it does is docs/driver.md (parameters, the
realtime and lockstep modes, the valve voltage at every lifecycle transition, the daq backend, the
loop manager's ticks). The policy (which voltage, saturation, watchdog, e-stop, limits, rejects,
duration, statistics, status) is the ROS-free :class:`lepex_ros.core.components.driver.DriverComponent`;
the backend a :class:`lepex_ros.core.hardware.Hardware` (sim or daq); the sampling thread's timing
:mod:`lepex_ros.rt.timing`; who is missing or not yet matched :class:`lepex_ros.ros.peers.Peers`;
spinning and the safe shutdown order :func:`lepex_ros.ros.spin.spin_with_driver`.
docs/ros_interfaces.md is the topic contract, docs/safety.md the safe-state table.
"""
from __future__ import annotations

import dataclasses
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

from lepex_ros.core.components.driver import (BACKENDS, DEFAULT_MAX_REJECTS, SETTING_DEFAULTS,
                                              DriverComponent, check_settings, open_hardware)
from lepex_ros.core.loopstats import ERROR as STATS_ERROR, Thresholds, judge
from lepex_ros.core.params import ParameterError
from lepex_ros.core.scenarios import SCENARIOS
from lepex_ros.ros import codecs, conversions as conv
from lepex_ros.ros import scheduling
from lepex_ros.ros.gc_pauses import monitor as gc_monitor
from lepex_ros.ros.node_utils import CLOCK_QOS, COMMAND_QOS, DIAGNOSTICS_QOS, LOOP_WRITER_QOS, component_log
from lepex_ros.ros.params import declare_schema
from lepex_ros.ros.peers import Peers
from lepex_ros.ros.spin import spin_with_driver
from lepex_ros.rt.timing import AbsoluteSleeper, realtime_setup

from ..interfaces import CLOCK_TOPIC, COMMAND_TOPIC, DIAGNOSTICS_TOPIC, MEASUREMENT_TOPIC, status_prefix
from ..interfaces import COMMAND_NAMES, MEASUREMENT_NAMES, TRUTH_NAMES
from ..interfaces import SIM_TRUTH_TOPIC as TRUTH_TOPIC

NODE_NAME = "hydraulic_driver"
REJECT_LIMIT = DEFAULT_MAX_REJECTS      # the default of max_consecutive_rejects (kept for readers of this name)
DIAGNOSTICS_PERIOD_S = 1.0
# the whole schema, although the driver reads plant, loop and sensors only: a parameter file is then
# refused by every node alike (a bad controller.K2 too), and cross-group constraints are checked
# against the rig's own values (as force_reference does)
SCHEMA_GROUPS = None
GIL_SWITCH_INTERVAL_S = 1e-4     # lepex_stack only: four nodes' callbacks share the GIL with the sampling thread
LOCKSTEP_POLL_S = 0.01    # lockstep: first-sample gate and re-send check
REALTIME_READER_WAIT_S = 10.0   # realtime: the first sample waits at most this long for its readers

_SUCCESS, _FAILURE, _ERROR = (TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE,
                              TransitionCallbackReturn.ERROR)
_LEVELS = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR)

# the node's own parameters: name -> description (defaults: core.components.driver.SETTING_DEFAULTS)
_OWN = {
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
}


class HydraulicDriver(LifecycleNode):
    """The lifecycle driver node (see the module docstring for the behaviour)."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        self._local = None               # the loop manager (ros.loop_manager) stepping the other nodes, if any
        self._guard_change_state_service()
        self.bridge = declare_schema(self, groups=SCHEMA_GROUPS)
        for name, description in _OWN.items():
            default = SETTING_DEFAULTS[name]
            self._declare(name, float(self.bridge.config.plant.valve_voltage_limit_V) if default is None else default,
                          description)
        for name, description in (
                ("daq_config", "daq: channel map and calibration YAML ('': config/rig_daq.yaml)"),
                ("device", "daq: 'comedi' or 'emulated' ('': rig_daq.yaml device.driver)"),
                ("emulator_socket", "daq, emulated: socket path of lepex rig-emulator ('': rig_daq.yaml)")):
            self._declare(name, "", description)
        self._declare("autostart", False, "configure and activate at start")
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

        self._lock = threading.RLock()
        self._sleeper = AbsoluteSleeper()
        self.core = DriverComponent(log=component_log(self))
        self._pubs: dict = {}
        self._cmd_sub = None
        self._cmd_node = None
        self._peers_view: Peers | None = None    # which input went missing, which reader is not matched
        self._lockstep_timer = None
        self._thread: Optional[threading.Thread] = None
        self._stopping = False           # SIGINT/SIGTERM: valve safe, publish nothing more
        self._priority = "normal"
        self._stamp0_ns = None           # loop manager: wall-clock ns of sample 0 of this activation
        self._deadline_ns = 0
        self._thresholds = Thresholds()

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

    @property
    def lifecycle_state(self) -> str:
        sm = getattr(self, "_state_machine", None)
        return sm.current_state[1] if sm is not None else "unknown"

    @property
    def _sim(self):
        """The backend (``core.hw``)."""
        return self.core.hw

    @property
    def _mode(self) -> str:
        return self.core.settings.mode if self.core.settings is not None else ""

    # ------------------------------------------------------------------ the loop manager
    @property
    def loop_lock(self) -> threading.RLock:
        """The lock of the sampling thread's tick: the loop manager's nodes take it in their callbacks."""
        return self._lock

    def attach_loop(self, manager) -> None:
        """Let ``manager`` (:class:`lepex_ros.ros.loop_manager.LoopManager`) answer every sample in the
        sampling thread (realtime only; takes effect at the next configure): no command subscription,
        the manager's ``answer(stamp_ns, measurement)`` gives the voltage for the next sample."""
        with self._lock:
            self._local = manager

    def latch_loop_fault(self, text: str) -> None:
        """A loop manager step raised: e-stop latched with this reason (caller: the sampling thread, lock held)."""
        self.core.latch_loop_fault(text)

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
        cfg = self.bridge.config
        values = {n: self.get_parameter(n).value for n in SETTING_DEFAULTS}
        try:
            s = check_settings(values, cfg)
            if self._local is not None and s.mode != "realtime":
                raise ValueError("the loop manager (lepex_loop, --in-process) runs realtime only (lockstep over "
                                 "topics equals lepex sim already)")
            with self._lock:
                hw, device = open_hardware(cfg, s, {n: self.get_parameter(n).value
                                                    for n in ("daq_config", "device", "emulator_socket")})
                self.core.configure(cfg, s, hw, device)
        except ValueError as exc:
            log.error(f"configure refused: {exc}")
            return _FAILURE
        self._thresholds = s.thresholds
        self._period_ns = self.core.period_ns
        # raw CDR (ros.codecs): the floats patched into a byte template, ~2 us instead of ~14 us for a message
        # object; the driver's own codec instances (a codec is not thread-safe; lepex_stack shares the module)
        self._meas_codec, self._truth_codec = codecs.JointStateCodec(MEASUREMENT_NAMES, "measurement"), \
            codecs.JointStateCodec(TRUTH_NAMES, "sim truth")
        self._cmd_codec = codecs.JointStateCodec(COMMAND_NAMES, "valve command")
        self._clock_msg = ClockMsg()
        self._pubs = {"measurement": self.create_publisher(JointState, MEASUREMENT_TOPIC, LOOP_WRITER_QOS)}
        if s.backend == "sim":        # a rig has no truth to publish
            self._pubs["truth"] = self.create_publisher(JointState, TRUTH_TOPIC, LOOP_WRITER_QOS)
        if s.mode == "lockstep":
            self._pubs["clock"] = self.create_publisher(ClockMsg, CLOCK_TOPIC, CLOCK_QOS)
            self._lockstep_timer = self.create_timer(LOCKSTEP_POLL_S, self._lockstep_poll,
                                                   clock=Clock(clock_type=ClockType.STEADY_TIME))
        # a private node of the same context that no executor spins (hidden name, no global arguments:
        # topics resolve with this node's remappings first): the realtime command reader, and the
        # readers that tell which input went missing (keep last 1, taken only when asked; not with the
        # loop manager: its nodes are stepped here, and a reader would cost a delivery per sample)
        self._cmd_node = rclpy.create_node(f"_{self.get_name()}_commands", context=self.context,
                                           namespace=self.get_namespace(), use_global_arguments=False,
                                           enable_rosout=False, start_parameter_services=False)
        self._peers_view = Peers(self, self._cmd_node, monitor_inputs=self._local is None)
        if self._local is not None:
            self._cmd_sub = None                  # commands are computed here, none are taken
        elif s.mode == "realtime":
            # Polled by the sampling thread at each tick instead of delivered by the executor: the
            # command then needs only to reach the DDS reader before the deadline, not also to be
            # scheduled through the executor thread (one wake-up less on the critical path).
            self._cmd_sub = self._cmd_node.create_subscription(
                JointState, self.resolve_topic_name(COMMAND_TOPIC), lambda msg: None, COMMAND_QOS, raw=True)
        else:
            self._cmd_sub = self.create_subscription(JointState, COMMAND_TOPIC, self._on_command, COMMAND_QOS,
                                                     raw=True)
        c = self.core
        log.info(f"configured: backend {s.backend} ({c.device}), scenario {s.scenario}, mode {s.mode}, "
                 f"T {c.period_ns * 1e-9:g} s, command timeout {s.command_timeout_s:g} s, valve limit +-{s.valve_limit_V:g} V, "
                 f"{'duration for ever' if not c.n_samples else f'{c.n_samples} samples'}"
                 + (f", timing: {self._sleeper.method}" if s.mode == "realtime" else ""))
        return _SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            with self._lock:
                problem = self.core.activate(time.monotonic_ns())
                if problem:
                    self.get_logger().error(f"activate refused: {problem}")
                    return _FAILURE
                if self._mode == "lockstep":
                    self.core.awaiting_peers = True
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
            self.core.make_safe()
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
        self._peers_view = None
        self._cmd_sub = None
        if self._lockstep_timer is not None:
            self.destroy_timer(self._lockstep_timer)
            self._lockstep_timer = None
        with self._lock:
            self.core.close()                # daq: safe state, device released

    def request_stop(self) -> None:
        """From a signal handler: no lock taken; the next tick puts 0 V on the valve and publishes nothing."""
        self._stopping = True
        self.core.stop_now()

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
        """Read (or re-publish the stored sample after a re-activation) and publish it; caller holds the lock."""
        m = self.core.read(stamp_ns, now_ns, count_misses=self._mode == "realtime")
        if self._mode == "lockstep":
            c = self._clock_msg
            conv.set_stamp_ns(c.clock, stamp_ns)
            self._pubs["clock"].publish(c)
        if self._local is not None:     # the loop manager's outbox publishes them off the tick, with the rest
            box = self._local.outbox
            box.put(self._pubs["measurement"], codecs.encode_measurement(m, stamp_ns, self._meas_codec))
            if "truth" in self._pubs:
                box.put(self._pubs["truth"], codecs.encode_truth(m, stamp_ns, self._truth_codec))
            if not self.core.sampling:       # the last sample: no answer (and no flush) follows it
                box.flush()
            return
        self._pubs["measurement"].publish(codecs.encode_measurement(m, stamp_ns, self._meas_codec))
        if "truth" in self._pubs:
            self._pubs["truth"].publish(codecs.encode_truth(m, stamp_ns, self._truth_codec))

    def _loop_publishers(self) -> list:
        pubs = list(self._pubs.items())
        if self._local is not None:       # the stepped nodes' outputs: the recorder must not miss their first
            pubs += [("stepped", pub) for pub in self._local.publishers]
        return pubs

    def _wait_for_readers(self) -> None:
        """Realtime, before the first sample: wait for min_measurement_readers and every reader the graph
        lists on the other topics (at most REALTIME_READER_WAIT_S: a rig must not wait for ever on a monitor)."""
        readers = max(0, int(self.get_parameter("min_measurement_readers").value))   # 0: start at once
        self.core.awaiting_peers = True
        short = self._peers_view.wait_for_readers(self._loop_publishers, readers,
                                                  lambda: self.core.sampling and not self._stopping,
                                                  REALTIME_READER_WAIT_S, LOCKSTEP_POLL_S)
        if short:
            self.get_logger().warning(f"realtime: readers not matched after {REALTIME_READER_WAIT_S:g} s "
                                      f"({', '.join(short)}): sampling anyway")
        with self._lock:
            self.core.awaiting_peers = False
            self.core.cmd_fresh_ns = time.monotonic_ns()       # the watchdog counts from the first sample

    def _run_realtime(self) -> None:
        own = self.get_parameter("sampling_priority").value > 0 or self.get_parameter("sampling_cpu").value >= 0
        if own:    # this thread's own setting; the process's scheduling (ros.scheduling) leaves it alone
            scheduling.OWN_SCHEDULING_TIDS.add(threading.get_native_id())
        self._priority = realtime_setup(self.get_parameter("sampling_priority").value,
                                        self.get_parameter("sampling_cpu").value,
                                        self.get_parameter("lock_memory").value, self.get_logger())
        if not own:
            self._priority = f"as the process: {self.scheduling_text}"
        T = self.core.period_ns
        core = self.core
        self._wait_for_readers()
        deadline = time.monotonic_ns()
        try:
            while core.sampling:
                self._sleeper.sleep_until(deadline)
                now = time.monotonic_ns()
                lag = now - deadline
                if lag >= T:                       # skip the deadlines already passed
                    skipped = lag // T
                    core.overruns += skipped
                    deadline += skipped * T
                with self._lock:
                    if not core.sampling or self._stopping:
                        if self._stopping and core.hw is not None:
                            core.hw.force_valve(0.0)     # daq: the safe state from the thread owning the device
                        break
                    if self._local is None:
                        stamp = time.time_ns()
                        self._poll_commands(now)
                    core.commit_tick(now)
                    if self._local is not None:
                        stamp = self._loop_stamp(deadline)     # after the commit: sample k's
                    self._publish_sample(stamp, now)
                    integrate = core.sampling
                    if integrate and self._local is not None:
                        self._answer_locally(stamp, deadline)
                    hw = core.hw
                if integrate:
                    # outside the lock (0.1-0.3 ms): the executor thread's services and diagnostics need not
                    # wait for it; it touches only the plant, which nothing else steps
                    hw.integrate()
                    core.integrated()
                deadline += T
        except Exception as exc:  # noqa: BLE001 - report, go safe, stop
            core.thread_fault = f"sampling thread failed: {exc!r}"
            self.get_logger().error(core.thread_fault + "; valve 0 V, sampling stopped")
            with self._lock:
                core.make_safe()

    def _loop_stamp(self, deadline_ns: int) -> int:
        """The stamp of this tick's sample under the loop manager (ros.loop_manager docstring): sim, the
        plant's clock t_first + k T; daq, the tick's deadline on the wall clock. Set at an activation's first tick."""
        hw = self.core.hw
        if self._stamp0_ns is None:
            self._stamp0_ns, self._deadline0_ns, self._k0 = time.time_ns(), deadline_ns, hw.k
        if self.core.settings.backend == "sim":
            return self._stamp0_ns + (hw.k - self._k0) * self.core.period_ns
        return self._stamp0_ns + (deadline_ns - self._deadline0_ns)

    def _answer_locally(self, stamp: int, deadline_ns: int) -> None:
        """Loop manager: the command answering the sample just published, computed in this thread by the
        stepped nodes (caller holds the lock); none (the tick is late at the next commit) if it has none."""
        self._deadline_ns = deadline_ns
        u = self._local.answer(stamp, self.core.hw.meas)
        done = time.monotonic_ns()
        # the tick's deadline -> the command computed (wake-up lateness included): the stamps are the
        # plant's clock here (sim), which a stall does not move, so stamp -> now would measure the stall for ever
        self.core.local_answer(stamp, u, done, done - deadline_ns)

    def _parse(self, data: bytes):
        """``(volts or the BadMessage, stamp ns)`` of a raw command (logged by the diagnostics callback, not here)."""
        try:
            msg = self._cmd_codec.decode(data)
            return conv.parse_command(msg), conv.stamp_to_ns(msg.header.stamp)
        except conv.BadMessage as exc:
            return exc, -1

    def _poll_commands(self, now_ns: int) -> None:
        """realtime: take what the command subscription holds (from the sampling thread, at the tick)."""
        sub = self._cmd_sub
        wall = time.time_ns()
        core = self.core
        with sub.handle:
            while True:
                taken = sub.handle.take_message(sub.msg_type, sub.raw)
                if taken is None:
                    return
                data, info = taken
                item, stamp = self._parse(data)      # the component drops it if inactive (ignored_inactive)
                received = info.get("received_timestamp", 0) or wall      # DDS arrival, system clock
                core.realtime_command(stamp, item, now_ns - max(0, wall - received),   # arrival, monotonic clock
                                      received - stamp if stamp >= 0 else -1)

    def _drain_commands(self) -> None:
        """realtime, at activation: drop what arrived while inactive (commands are never queued)."""
        if self._local is not None:
            self._local.reset()               # every re-activation starts the stepped nodes afresh
            self._stamp0_ns = None
        if self._mode == "realtime" and self._cmd_sub is not None:
            core = self.core
            sampling, core.sampling = core.sampling, False
            self._poll_commands(time.monotonic_ns())
            core.sampling = sampling

    def _on_command(self, data: bytes) -> None:
        """lockstep: the command answering the current sample advances the sim by one sample."""
        core = self.core
        item, stamp = self._parse(data)
        with self._lock:                             # the component drops it if inactive (ignored_inactive)
            if core.lockstep_command(stamp, item):
                self._publish_sample(core.hw.k * core.period_ns, time.monotonic_ns())

    def _peers(self) -> bool:
        """Every reader matched (the recorder's of sim_truth too) and a command writer (DDS matches)."""
        readers = max(1, int(self.get_parameter("min_measurement_readers").value))
        return (not self._peers_view.unmatched_readers(self._loop_publishers(), readers)
                and self._cmd_sub.get_publisher_count() > 0)

    def _lockstep_poll(self) -> None:
        """lockstep, every LOCKSTEP_POLL_S: publish the first sample of an activation once a controller is
        matched (a sample nobody receives would leave the loop waiting for ever), re-send an unanswered one."""
        core = self.core
        with self._lock:
            if not core.sampling:
                return
            now = time.monotonic_ns()
            if core.awaiting_peers:
                if self._peers():
                    core.awaiting_peers = False
                    self._publish_sample(core.hw.k * core.period_ns, now)
            elif core.resend_ns > 0 and now - core.last_publish_ns > core.resend_ns:
                core.resends += 1
                self._publish_sample(core.prev_stamp_ns, now)

    # ------------------------------------------------------------------ e-stop
    def _on_estop(self, req: Trigger.Request, resp: Trigger.Response) -> Trigger.Response:
        with self._lock:               # the next commit (next sample) is 0 V; a rig's output at once
            was = self.core.latch_estop()
        if not was:
            self.get_logger().warning("E-STOP latched: valve 0 V until ~/reset_estop")
        resp.success, resp.message = True, "e-stop latched: valve 0 V" + (" (already latched)" if was else "")
        return resp

    def _on_reset_estop(self, req: Trigger.Request, resp: Trigger.Response) -> Trigger.Response:
        with self._lock:
            resp.success, resp.message = self.core.reset_estop()
            if resp.success and self._local is not None:
                self._local.clear_fault()
        if self.core.estop and not resp.success:
            self.get_logger().warning(resp.message)
        elif resp.message.startswith("e-stop cleared"):
            self.get_logger().info(resp.message)
        return resp

    # ------------------------------------------------------------------ diagnostics
    def publish_diagnostics(self) -> None:
        # Under the lock only the numbers are copied (the sampling thread waits for it); reading the
        # input monitors, formatting and logging happen after it is released.
        core = self.core
        with self._lock:
            w = core.take_window()
            stalled = (self._mode == "lockstep" and not core.awaiting_peers
                       and time.monotonic_ns() - core.last_publish_ns > 500_000_000)   # no answer for 0.5 s
            have_hw = core.hw is not None
            values = core.values(w)
            local = self._local.values() if self._local is not None else {}
        missing = ""
        if (w["tripped"] or stalled or w["trips"]) and have_hw and self._peers_view is not None:
            stale_ns = max(core.timeout_ns, 2 * core.period_ns * max(core.delay, 1))
            missing = self._peers_view.missing_inputs(core.prev_stamp_ns, stale_ns)
        wd_missing = core.report_window(w, missing)
        state = self.lifecycle_state
        realtime = self._mode == "realtime"
        values = {
            "lifecycle_state": state, **values,
            "timing": (f"{self._sleeper.method}, sampling thread {self._priority}" if realtime
                       else "lockstep (one sample per command)"),
            "measurement_readers_matched": str(self._pubs["measurement"].get_subscription_count()
                                               if "measurement" in self._pubs else 0),
            "in_process_loop": str(self._local is not None).lower(), **local,
            "missing_input": missing or wd_missing or "none",
            "scheduling": self.scheduling_text,
        }
        gcm = gc_monitor()
        if gcm is not None:
            values.update(gcm.values())
        level, message = core.summary(state, wd_missing)
        if realtime and core.sampling and level == 0:
            stats_level, stats_msg = judge(self._thresholds, w["samples"], w["late"], w["misses"], w["latency_p99_s"])
            if stats_level:
                level = 2 if stats_level == STATS_ERROR else 1
                message = f"loop statistics: {stats_msg}"
        ns = status_prefix(self.get_namespace())     # "left/" beside other stacks on the one /diagnostics
        status = DiagnosticStatus(level=_LEVELS[level], name=f"{ns}{self.get_name()}: loop", message=message,
                                  hardware_id=f"{ns}{(core.settings.backend if core.settings else '') or 'none'}:"
                                              f"{(core.settings.scenario if core.settings else '') or 'none'}",
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(arr)


# ----------------------------------------------------------------------------- entry point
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
