"""``hydraulic_driver``: the valve/sensor side of the loop as a ROS 2 lifecycle node.

The node declares, wires, spins and publishes; what it does is docs/driver.md (parameters, the
realtime and lockstep modes, the valve voltage at every lifecycle transition, the daq backend, the
loop manager's ticks). The policy (which voltage, saturation, watchdog, e-stop, limits, rejects,
duration, statistics, status) is the ROS-free :class:`lepex_ros.core.components.driver.DriverComponent`;
the backend a :class:`lepex_ros.core.hardware.Hardware` (sim or daq); the sampling thread and its
timing :mod:`lepex_ros.rt.timing`; the loop manager's tick :meth:`lepex_ros.ros.loop_manager.LoopManager.tick`;
the raw commands :func:`lepex_ros.ros.codecs.take_commands`; who is missing or not yet matched
:class:`lepex_ros.ros.peers.Peers`; lifecycle helpers :mod:`lepex_ros.ros.lifecycle`; spinning and the
safe shutdown order :func:`lepex_ros.ros.spin.spin_with_driver`.
docs/ros_interfaces.md is the topic contract, docs/safety.md the safe-state table.
"""
from __future__ import annotations

import sys
import threading
import time
from typing import Optional

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from lepex_ros.core.components.driver import (DEFAULT_MAX_REJECTS, SETTING_DEFAULTS, SETTING_DOCS, DriverComponent,
                                              check_settings, open_hardware)
from lepex_ros.core.params import ParameterError
from lepex_ros.ros import codecs, conversions as conv
from lepex_ros.ros import lifecycle, scheduling
from lepex_ros.ros.node_utils import CLOCK_QOS, COMMAND_QOS, LOOP_WRITER_QOS, DiagnosticsPublisher, component_log
from lepex_ros.ros.params import declare_schema
from lepex_ros.ros.peers import Peers
from lepex_ros.ros.spin import spin_with_driver
from lepex_ros.rt.timing import AbsoluteSleeper, Ticker, run_sampling

from ..interfaces import CLOCK_TOPIC, COMMAND_TOPIC, MEASUREMENT_TOPIC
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
_DAQ = ("daq_config", "device", "emulator_socket")

# the node's own parameters besides the component's settings (SETTING_DEFAULTS / SETTING_DOCS)
_NODE_PARAMETERS = {
    "daq_config": ("", "daq: channel map and calibration YAML ('': config/rig_daq.yaml)"),
    "device": ("", "daq: 'comedi' or 'emulated' ('': rig_daq.yaml device.driver)"),
    "emulator_socket": ("", "daq, emulated: socket path of lepex rig-emulator ('': rig_daq.yaml)"),
    "autostart": (False, "configure and activate at start"),
    "min_measurement_readers": (1, "the first sample waits for this many matched measurement readers "
                                   "(lepex run: observer, reference, controller and recorder, so none misses sample 0)"),
    "sampling_priority": (0, "realtime: SCHED_FIFO priority of the sampling thread (1..99); 0: normal scheduling"),
    "sampling_cpu": (-1, "realtime: CPU the sampling thread is pinned to; -1: no pinning"),
    "lock_memory": (False, "realtime: mlockall(MCL_CURRENT|MCL_FUTURE) before sampling"),
}


class HydraulicDriver(LifecycleNode):
    """The lifecycle driver node (see the module docstring for the behaviour)."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        self._local = None               # the loop manager (ros.loop_manager) stepping the other nodes, if any
        lifecycle.guard_change_state_service(self)
        self.bridge = declare_schema(self, groups=SCHEMA_GROUPS)
        limit = float(self.bridge.config.plant.valve_voltage_limit_V)
        for name, default in SETTING_DEFAULTS.items():
            self._declare(name, limit if default is None else default, SETTING_DOCS[name])
        for name, (default, description) in _NODE_PARAMETERS.items():
            self._declare(name, default, description)

        self._lock = threading.RLock()
        self._sleeper = AbsoluteSleeper()
        self.core = DriverComponent(log=component_log(self))
        self._pubs: dict = {}
        self._cmd_sub = None
        self._peers_view: Peers | None = None    # which input went missing, which reader is not matched
        self._lockstep_timer = None
        self._thread: Optional[threading.Thread] = None
        self._stopping = False           # SIGINT/SIGTERM: valve safe, publish nothing more
        self._priority = "normal"

        self.scheduling = scheduling.declare_scheduling(self, NODE_NAME)
        # the status (ros.node_utils: the process's scheduling and GC pauses appended) on the steady clock
        self.diagnostics = DiagnosticsPublisher(self, self._status, DIAGNOSTICS_PERIOD_S, f"{self.get_name()}: loop",
                                                "none:none", Clock(clock_type=ClockType.STEADY_TIME))
        self.create_service(Trigger, "~/estop", self._on_estop)
        self.create_service(Trigger, "~/reset_estop", self._on_reset_estop)

    def _declare(self, name, default, description):
        # numbers are dynamically typed so that `valve_limit_V: 5` (an integer in YAML) is accepted
        d = ParameterDescriptor(name=name, description=description, dynamic_typing=isinstance(default, float))
        self.declare_parameter(name, default, d)

    def _param(self, name: str):
        return self.get_parameter(name).value

    @property
    def lifecycle_state(self) -> str:
        return lifecycle.state_label(self)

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
        """Let ``manager`` (:class:`lepex_ros.ros.loop_manager.LoopManager`) run every tick of the sampling
        thread (realtime only; takes effect at the next configure): no command subscription."""
        with self._lock:
            self._local = manager

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            return self._configure()
        except Exception as exc:  # noqa: BLE001 - rclpy would swallow it silently
            self.get_logger().error(f"configure failed: {exc!r}")
            self._teardown()
            return _ERROR

    def _configure(self) -> TransitionCallbackReturn:
        cfg = self.bridge.config
        try:
            s = check_settings({n: self._param(n) for n in SETTING_DEFAULTS}, cfg)
            if self._local is not None and s.mode != "realtime":
                raise ValueError("the loop manager (lepex_loop, --in-process) runs realtime only (lockstep over "
                                 "topics equals lepex sim already)")
            with self._lock:
                hw, device = open_hardware(cfg, s, {n: self._param(n) for n in _DAQ})
                self.core.configure(cfg, s, hw, device)
        except ValueError as exc:
            self.get_logger().error(f"configure refused: {exc}")
            return _FAILURE
        # raw CDR (ros.codecs): the floats patched into a byte template, ~2 us instead of ~14 us for a message
        # object; the driver's own codec instances (a codec is not thread-safe; lepex_stack shares the module)
        self._meas_codec = codecs.JointStateCodec(MEASUREMENT_NAMES, "measurement")
        self._truth_codec = codecs.JointStateCodec(TRUTH_NAMES, "sim truth")
        self._cmd_codec = codecs.JointStateCodec(COMMAND_NAMES, "valve command")
        self._clock_msg = ClockMsg()
        self._pubs = {"measurement": self.create_publisher(JointState, MEASUREMENT_TOPIC, LOOP_WRITER_QOS)}
        if s.backend == "sim":        # a rig has no truth to publish
            self._pubs["truth"] = self.create_publisher(JointState, TRUTH_TOPIC, LOOP_WRITER_QOS)
        if s.mode == "lockstep":
            self._pubs["clock"] = self.create_publisher(ClockMsg, CLOCK_TOPIC, CLOCK_QOS)
            self._lockstep_timer = self.create_timer(LOCKSTEP_POLL_S, self._lockstep_poll,
                                                     clock=Clock(clock_type=ClockType.STEADY_TIME))
        # the realtime command reader and the input monitors (ros.peers)
        self._peers_view = Peers(self, monitor_inputs=self._local is None,
                                 poll_commands=self._local is None and s.mode == "realtime")
        self._cmd_sub = self._peers_view.commands
        if s.mode == "lockstep":
            self._cmd_sub = self.create_subscription(JointState, COMMAND_TOPIC, self._on_command, COMMAND_QOS,
                                                     raw=True)
        self.get_logger().info(self.core.describe(self._sleeper.method))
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

    on_shutdown = on_cleanup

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
        if self._peers_view is not None:
            self._peers_view.close()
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
        return lifecycle.autostart(self)

    # ------------------------------------------------------------------ the loop
    def sample_messages(self, m, stamp_ns: int) -> list:
        """``(publisher, bytes)`` of sample ``m``: the measurement, and the sim's truth."""
        out = [(self._pubs["measurement"], codecs.encode_measurement(m, stamp_ns, self._meas_codec))]
        if "truth" in self._pubs:
            out.append((self._pubs["truth"], codecs.encode_truth(m, stamp_ns, self._truth_codec)))
        return out

    def _publish_sample(self, stamp_ns: int, now_ns: int) -> None:
        """Read (or re-publish the stored sample after a re-activation) and publish it; caller holds the lock."""
        m = self.core.read(stamp_ns, now_ns, count_misses=self._mode == "realtime")
        if self._mode == "lockstep":
            conv.set_stamp_ns(self._clock_msg.clock, stamp_ns)
            self._pubs["clock"].publish(self._clock_msg)
        for pub, data in self.sample_messages(m, stamp_ns):
            pub.publish(data)

    def _tick(self, now_ns: int, deadline_ns: int) -> None:
        """Realtime, one tick over the topics (lock held): the commands taken, the voltage committed, the sample out."""
        stamp = time.time_ns()
        for command in codecs.take_commands(self._cmd_sub, self._cmd_codec, now_ns):
            self.core.realtime_command(*command)     # the component drops it if inactive (ignored_inactive)
        self.core.commit_tick(now_ns)
        self._publish_sample(stamp, now_ns)

    def _loop_publishers(self) -> list:
        pubs = list(self._pubs.items())
        if self._local is not None:       # the stepped nodes' outputs: the recorder must not miss their first
            pubs += [("stepped", pub) for pub in self._local.publishers]
        return pubs

    def _run_realtime(self) -> None:
        self._priority = scheduling.setup_sampling_thread(self._param("sampling_priority"), self._param("sampling_cpu"),
                                                          self._param("lock_memory"), self.get_logger(),
                                                          self.scheduling_text)
        # before the first sample: min_measurement_readers and every reader the graph lists on the other
        # topics (at most REALTIME_READER_WAIT_S: a rig must not wait for ever on a monitor); 0: at once
        self.core.awaiting_peers = True
        self._peers_view.wait_for_readers(self._loop_publishers, max(0, int(self._param("min_measurement_readers"))),
                                          lambda: self.core.sampling and not self._stopping,
                                          REALTIME_READER_WAIT_S, LOCKSTEP_POLL_S, log=self.get_logger())
        with self._lock:
            self.core.start_watchdog(time.monotonic_ns())
        run_sampling(self.core, self._lock, Ticker(self.core.period_ns, self._sleeper),
                     self._local.tick if self._local is not None else self._tick, lambda: self._stopping)

    def _drain_commands(self) -> None:
        """realtime, at activation: drop what arrived while inactive (commands are never queued)."""
        if self._local is not None:
            self._local.reset()               # every re-activation starts the stepped nodes afresh
        if self._mode == "realtime" and self._cmd_sub is not None:
            for command in codecs.take_commands(self._cmd_sub, self._cmd_codec, time.monotonic_ns()):
                self.core.ignored_inactive += 1

    def _on_command(self, data: bytes) -> None:
        """lockstep: the command answering the current sample advances the sim by one sample."""
        core = self.core
        item, stamp = codecs.decode_command(data, self._cmd_codec)
        with self._lock:                             # the component drops it if inactive (ignored_inactive)
            if core.lockstep_command(stamp, item):
                self._publish_sample(core.lockstep_stamp_ns, time.monotonic_ns())

    def _peers(self) -> bool:
        return self._peers_view.ready(self._loop_publishers(), max(1, int(self._param("min_measurement_readers"))),
                                      self._cmd_sub)

    def _lockstep_poll(self) -> None:
        """lockstep, every LOCKSTEP_POLL_S: the first sample once peers are there, or a re-send (core.lockstep_due)."""
        with self._lock:
            now = time.monotonic_ns()
            stamp = self.core.lockstep_due(now, self._peers)
            if stamp is not None:
                self._publish_sample(stamp, now)

    # ------------------------------------------------------------------ e-stop
    def _on_estop(self, req: Trigger.Request, resp: Trigger.Response) -> Trigger.Response:
        with self._lock:               # the next commit (next sample) is 0 V; a rig's output at once
            resp.success, resp.message = self.core.estop_request()
        return resp

    def _on_reset_estop(self, req: Trigger.Request, resp: Trigger.Response) -> Trigger.Response:
        with self._lock:
            resp.success, resp.message = self.core.reset_request()
            if resp.success and self._local is not None:
                self._local.clear_fault()
        return resp

    # ------------------------------------------------------------------ diagnostics
    def _status(self):
        # Under the lock only the numbers are copied (the sampling thread waits for it); reading the
        # input monitors, formatting and logging happen after it is released.
        core, s = self.core, self.core.settings
        with self._lock:
            w = core.take_window(time.monotonic_ns())
            values = core.values(w)
            local = self._local.values() if self._local is not None else {}
        missing = ""
        if core.inputs_in_question(w) and self._peers_view is not None:
            missing = self._peers_view.missing_inputs(core.prev_stamp_ns, core.input_stale_ns)
        self.diagnostics.set_hardware_id(f"{(s.backend if s else '') or 'none'}:{(s.scenario if s else '') or 'none'}")
        return core.status(self.lifecycle_state, w, values, missing, {
            "timing": (f"{self._sleeper.method}, sampling thread {self._priority}" if self._mode == "realtime"
                       else "lockstep (one sample per command)"),
            "measurement_readers_matched": str(self._pubs["measurement"].get_subscription_count()
                                               if "measurement" in self._pubs else 0),
            "in_process_loop": str(self._local is not None).lower(), **local})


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
