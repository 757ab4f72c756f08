"""``force_controller``: one /lepex/valve_command per (measurement, estimate) of one stamp.

Wraps :class:`lepex_ros.core.loop.ForceLoop`. The two per-sample inputs of a sample arrive on two
topics in any order; they are matched by stamp in a small pool of preallocated slots. When a
slot holds both, the reference is sampled from the newest reference preview (below) at the
sample's stamp and ``ForceLoop.compute`` gives the voltage for [t_k+1, t_k+2), published
stamped with the sample's stamp (so sample-to-command latency is readable from a bag). Then
that slot and every older pending one are released: a sample is answered once, in stamp order.
At most :data:`PENDING_SAMPLES` incomplete samples are kept; the oldest is dropped
(``incomplete``) for a new one. A measurement with the stamp of the last answered sample (a
lockstep re-send) is answered again with the same command; an estimate with it is ignored
(``repeated_stamps``).

This node is the ROS adapter around :class:`~lepex_ros.core.components.controller.ControllerComponent`,
which holds all of the policy below and can be stepped by hand (test_controller_component.py): the
node declares the parameters (every accepted change calls the component's ``configure``, whose
``ValueError`` refuses it), decodes and parses the three raw subscriptions (``ros.codecs``,
``ros.conversions.parse_*`` with the plausibility bounds), hands the component the parsed input or
the ``BadMessage``, publishes the commands it returns, serves ``~/reset`` with its ``reset`` and
publishes its ``status()`` (plus the ``compute_*`` times measured here) on /diagnostics.

The reference: a preview, off the per-sample path
-------------------------------------------------
/lepex/reference carries, ~50 times a second, a preview of the next ~100 ms of the reference
(``force_reference``; docs/ros_interfaces.md). It is taken raw (a 101-point JointTrajectory costs
~2 ms to deserialize in rclpy, its bytes ~0.1 ms to read with numpy) into the newest of
:data:`PREVIEW_RING` preallocated previews (:class:`~lepex_ros.interfaces.PreviewRing`). The
reference of sample k is taken from the newest received preview whose first stamp is <= k: point
i = round((k - start) / T), then a second-order Taylor step dt = k - (start + i T) from it (realtime
stamps are the wall clock at sampling, jittered, not on the grid): r = r_i + r'_i dt + r''_i dt^2/2,
r' = r'_i + r''_i dt, r'' = r''_i. Lockstep stamps are k T, so dt = 0 and the point is used as is.

- a sample whose stamp is before every stored preview (none received yet): **pending**, it waits
  for one, as a missing input waits (``waited_for_preview``);
- a sample beyond the end of that preview (the reference node stopped publishing):
  ``preview_runout`` decides: ``hold`` answers it with the safe 0 V like a rejected input
  (``_answer_safe``, counted in ``preview_runouts``, ERROR on /diagnostics naming ``reference
  preview ran out``), latch-free: the first sample a new preview covers is computed again (the
  law's states restarted, NN weights kept); ``wait`` (default) keeps it pending, i.e. no command:
  in realtime the driver's watchdog then holds the last voltage and ramps to the safe 0 V
  (``core.watchdog``: one reaction for every missing input, and the driver names the reference as
  the missing one), in lockstep the sim waits; ``auto`` holds for wall-clock stamps (realtime) and
  waits for sim-time stamps (lockstep, stamps below 1e17 ns). Why ``wait`` by default: an answer
  of 0 V is a step of the valve voltage (tens to hundreds of N on this rig, docs/safety.md), the
  driver's ramp is not;
- a preview is checked (:func:`~lepex_ros.ros.conversions.parse_preview`: layout, joint name,
  points evenly spaced by ``loop.sample_period_s`` with time_from_start = i T, finite values, |r|
  and |r'| within the plausibility bounds, its stamp not more than
  ``input_check.max_clock_lead_s`` ahead of the wall clock): a bad one is rejected and counted like
  any bad input (``rejected_reference``, ``rejected_<reason>``), the stored previews are kept.
  Preview stamps are not held to the stamp order of samples (a preview starts at the newest sample
  its publisher knew, which this node may have answered already).

/diagnostics: ``previews_received``, ``preview_start_ns``, ``preview_points``,
``preview_age_ms`` (last answered stamp - newest preview's start), ``preview_ahead_ms`` (newest
preview's end - last answered stamp: what is left if the reference stops now),
``preview_ahead_min_ms`` (its least value over the period), ``preview_received_age_ms`` (wall
time since a preview arrived), ``preview_runouts``, ``preview_runout_episodes``,
``waited_for_preview``.

Parameters: the whole schema (``declare_schema``), ``scenario`` (default ``paper``: the model is
``get_scenario(scenario).model_params(plant)``) and ``controller_kind`` (``adaptive``, ``pid`` or
``literal``; the ROS name ``controller`` is taken by the schema group ``controller.*``: a params
file cannot hold both ``controller: pid`` and ``controller: {K1: ...}``). Any accepted change of
these rebuilds the ForceLoop (controller states and NN weights start afresh at the next sample).
``preview_runout`` (``auto`` | ``hold`` | ``wait``, above) and the fault handling parameters
below take effect at once without a rebuild.

Bad input: rejected, counted, never fed to the core
---------------------------------------------------
An input is rejected when its ``parse_*`` with the plausibility bounds fails
(:func:`~lepex_ros.ros.node_utils.input_bounds` of the schema's ``plant`` and ``input_check.*``):
``layout`` (names, sizes), ``non_finite``, ``out_of_range`` (|F_L|, |F_L_hat|, |r| > 3 A1 p_s,
pressures outside [-1 MPa, 2 p_s], |phi| > joint limit + 0.2 rad, |u| > valve limit, |x_v_hat| >
3 k_s u_max, |r'| or a residual beyond 3x eq. (1)'s fastest rate), or when its stamp fails the
:class:`~lepex_ros.ros.node_utils.StampGate`: ``stamp_past`` (older than the last answered sample:
stamps must increase over a run; restart or ``~/reset`` this node with the driver),
``stamp_future`` (more than ``input_check.max_clock_lead_s`` ahead of the wall clock, or more than
``input_check.max_stamp_jump_samples`` periods after the previous stamp).

Reaction: up to ``max_consecutive_rejects`` (default 3) rejected messages in a row, the sample is
simply not answered (the driver holds its voltage; realtime: its 5 ms watchdog puts 0 V on the
valve if this lasts). Beyond that, every further rejected message whose stamp is usable (newer
than the last answered one and not itself rejected) is answered at once with the **safe command
0 V** at its stamp (published rather than withheld: the driver, also in lockstep, then applies
and records 0 V instead of waiting), until a complete valid sample arrives; that sample restarts
the control law's states (the held 0 V broke their continuity; NN weights kept) and is answered
normally. An estimate carrying the observer's fault flag (all NaN, reason ``observer_fault``) is
answered with 0 V at once, whatever the streak: the controller never commands from a diverged
observer. /diagnostics: ``rejected``, ``rejected_<topic>``, ``rejected_<reason>``,
``last_rejection``, ``last_rejection_reason``, ``consecutive_rejects``, ``safe_commands``; ERROR
while the valve is held at 0 V, WARN for rejections in the last period.

Divergence (latched fault, cleared only by ``~/reset``)
-------------------------------------------------------
After every compute the law's ``divergence()`` checks for a non-finite state (errors, feedforward,
filter, NN output, PID integrator) and an NN weight norm above ``divergence.max_weight_norm``
(default 1000; the paper run stays below 0.06). On a fault the command of that very sample is
replaced by 0 V, the node logs an error, reports ERROR on /diagnostics (``divergence_fault``
names it) and answers every later measurement at once with 0 V without stepping the core.

``~/reset`` (std_srvs/Trigger): clears the latched fault and the reject streak, forgets the stamps
and rebuilds the ForceLoop: controller states afresh, NN weights seeded (W0), or the current ones
if ``keep_weights_on_reset`` (default false) and they are finite and within the bound.
"""
from __future__ import annotations

import threading
import time

from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from lepex_ros.core.checks import OBSERVER_FAULT, check_estimate, check_measurement, checked
from lepex_ros.core.components.observer import FAULT_FLAG
from lepex_ros.core.components.controller import (CONTROLLER_KINDS, DIVERGENCE_SPECS, PENDING_SAMPLES,  # noqa: F401
                                                  PREVIEW_RING, RUNOUT_MODES, SAFETY_SPECS, ControllerComponent,
                                                  check_controller_kind, check_runout_mode)
from lepex_ros.core.params import ParameterError, check_spec_value, config_from_flat, validate_value
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.interfaces import COMMAND_NAMES, ESTIMATE_NAMES, MEASUREMENT_NAMES
from lepex_ros.ros.codecs import JointStateCodec, encode_command
from lepex_ros.ros.conversions import BadMessage, parse_estimate, parse_measurement, parse_preview
from lepex_ros.ros.node_utils import (COMMAND_TOPIC, COMMAND_WRITER_QOS, ESTIMATE_TOPIC, LOOP_QOS, MEASUREMENT_TOPIC,
                                      REFERENCE_TOPIC, DiagnosticsPublisher, TimingStats,
                                      component_log, declare_checked_parameter, declare_node_parameters, declare_scenario,
                                      input_bounds, run_node)
from lepex_ros.ros.params import declare_schema

NODE_NAME = "force_controller"

_SAFETY_BY_KEY = {spec.key: spec for spec in SAFETY_SPECS}
_OK = SetParametersResult(successful=True)


def _forwarded(name: str) -> property:
    return property(lambda self: getattr(self.component, name), doc=f"``component.{name}``")


class ForceControllerNode(Node):
    # what tests and tools read of the node: the component's state
    loop = _forwarded("loop")
    scenario = _forwarded("scenario")
    kind = _forwarded("kind")
    runout_mode = _forwarded("runout_mode")
    gate = _forwarded("gate")
    rejects = _forwarded("rejects")
    rejected = _forwarded("rejected")
    fault = _forwarded("fault")
    faults = _forwarded("faults")
    resets = _forwarded("resets")
    restarts = _forwarded("restarts")
    rebuilds = _forwarded("rebuilds")
    commands = _forwarded("commands")
    safe_commands = _forwarded("safe_commands")
    last_u_V = _forwarded("last_u_V")
    repeated = _forwarded("repeated")
    incomplete = _forwarded("incomplete")
    previews_received = _forwarded("previews_received")
    preview_runouts = _forwarded("preview_runouts")
    runout_episodes = _forwarded("runout_episodes")
    waited_for_preview = _forwarded("waited_for_preview")
    last_ns = _forwarded("last_ns")

    def __init__(self, stepped: bool = False, lock=None, outbox=None, **node_kwargs):
        """``stepped``, ``lock``, ``outbox``: built for the loop manager (as ``RbfObserverNode``)."""
        super().__init__(NODE_NAME, **node_kwargs)
        self._lock = lock if lock is not None else threading.RLock()
        self.stepped = stepped
        self._outbox = outbox
        self.component = ControllerComponent(log=component_log(self))
        self._live = False
        # registered before every other parameter callback, so rclpy calls it last: once each declared
        # check agreed, the component is configured with the candidate values or refuses them
        self.add_on_set_parameters_callback(self._configure_on_set)
        self.params = declare_schema(self)
        scenario = declare_scenario(self)
        kind = declare_checked_parameter(
            self, "controller_kind", "adaptive",
            "control law: adaptive (eq. 14, 18, 20 sampled), pid (PID + feedforward), literal; a change "
            "rebuilds the controller", check_controller_kind, allowed="one of " + ", ".join(CONTROLLER_KINDS))
        runout = declare_checked_parameter(
            self, "preview_runout", "wait",
            "a sample beyond the end of the newest reference preview: wait (keep it pending: the driver holds, then "
            "ramps to 0 V), hold (answer 0 V until a covering preview arrives), auto (hold for wall-clock stamps, "
            "wait for lockstep sim time)",
            check_runout_mode, allowed="one of " + ", ".join(RUNOUT_MODES))
        self.safety = declare_node_parameters(self, SAFETY_SPECS)
        cfg = self.params.config
        try:
            self.component.configure(cfg, scenario, kind, self.safety, runout)
        except ValueError as exc:
            raise ParameterError(f"{self.get_fully_qualified_name()} (start-up parameters)", "controller_kind", kind,
                                 "a control law the configured values can build", str(exc)) from None
        self.bounds = input_bounds(cfg.plant, self.safety, cfg.controller)
        self.timing = TimingStats()

        # the 1 kHz topics as raw CDR (ros.codecs): ~45 us per message on the EventsExecutor instead of ~100 us
        self._meas_codec = JointStateCodec(MEASUREMENT_NAMES, "measurement")
        self._est_codec = JointStateCodec(ESTIMATE_NAMES, "estimate")
        self._cmd_codec = JointStateCodec(COMMAND_NAMES, "valve command")
        self._cmd = encode_command(0.0, 0, self._cmd_codec)    # the last published (a lockstep re-send gets it again)
        self._pub = self.create_publisher(JointState, COMMAND_TOPIC, COMMAND_WRITER_QOS)
        self._subs = [] if stepped else [
            self.create_subscription(JointState, MEASUREMENT_TOPIC, self._on_measurement, LOOP_QOS, raw=True),
            self.create_subscription(JointState, ESTIMATE_TOPIC, self._on_estimate, LOOP_QOS, raw=True),
            self.create_subscription(JointTrajectory, REFERENCE_TOPIC, self._on_reference, LOOP_QOS, raw=True),
        ]
        self._reset_srv = self.create_service(Trigger, "~/reset", self._on_reset)
        self.diagnostics = DiagnosticsPublisher(self, self._diagnostics)
        self._live = True

    @property
    def _answer(self):
        """The component's answer step (test_reference_preview wraps it to record the stamp answered)."""
        return self.component._answer

    @_answer.setter
    def _answer(self, fn) -> None:
        self.component._answer = fn

    # ------------------------------------------------------------ parameters
    def _configure_on_set(self, params) -> SetParametersResult:
        """The last on-set check: configure the component with the candidate values (refused on its ValueError)."""
        if not self._live:                         # declarations during __init__: configured at its end
            return _OK
        changed = {p.name: p.value for p in params}
        schema = [p for p in params if p.name in self.params.keys]
        safety = [k for k in changed if k in _SAFETY_BY_KEY]
        rebuild = bool(schema) or "scenario" in changed or "controller_kind" in changed
        if not (rebuild or safety or "preview_runout" in changed):
            return _OK
        comp = self.component
        source = f"{self.get_fully_qualified_name()} (set_parameters)"
        try:
            cfg = self.params.config
            if schema:
                values = {p.name: validate_value(p.name, p.value, source) for p in schema}
                cfg = config_from_flat({**cfg.flat(), **values}, source=source, fill_defaults=False)
            values = dict(self.safety)
            for k in safety:
                values[k] = check_spec_value(_SAFETY_BY_KEY[k], changed[k], source)
            bounds = input_bounds(cfg.plant, values, cfg.controller)
            scenario = get_scenario(changed["scenario"]) if "scenario" in changed else comp.scenario
            with self._lock:           # the loop manager's tick boundary (stepped); uncontended otherwise
                commands = comp.configure(cfg, scenario, changed.get("controller_kind", comp.kind), values,
                                          changed.get("preview_runout", comp.runout_mode), rebuild=rebuild)
                self.safety, self.bounds = values, bounds
                self._publish(commands)
        except (ValueError, TypeError) as exc:     # ParameterError is a ValueError
            return SetParametersResult(successful=False, reason=str(exc))
        return _OK

    # ------------------------------------------------------------ callbacks
    def _publish(self, commands, stamp_ns: int = -1):
        """Publish ``commands`` (stepped: queue them on the outbox); the volts answering ``stamp_ns``, or None."""
        answer = None
        for c in commands:
            if not c.resend:           # a re-send publishes the last message again
                self._cmd = encode_command(c.volts, c.stamp_ns, self._cmd_codec)
            if self._outbox is not None:
                self._outbox.put(self._pub, self._cmd)
            else:
                self._pub.publish(self._cmd)
            if c.stamp_ns == stamp_ns:
                answer = c.volts
        return answer

    # ------------------------------------------------------------ stepped by the loop manager
    @property
    def loop_publisher(self):
        return self._pub

    def step(self, stamp_ns: int, m, estimate, preview):
        """The loop manager's call (its tick, the lock held): a new reference preview (or None), the
        measurement the driver read and the observer's answer to it (an Estimate, the observer's
        ``FAULT_FLAG``, or None: the observer rejected it, so no estimate exists), each checked with
        this node's bounds as its topic callbacks check the messages, then handed to the component
        in the order the topics deliver them. Returns the volts answering ``stamp_ns`` (None: no
        answer at this tick: an input rejected, or waiting for a preview); every command the
        component gives is queued for publishing."""
        comp = self.component
        n = comp.commands
        answer = None
        if preview is not None:
            answer = self._publish(comp.on_preview(preview), stamp_ns)
        got = self._publish(comp.on_measurement(stamp_ns, checked(check_measurement, m, self.bounds)), stamp_ns)
        if got is not None:
            answer = got
        if estimate is not None:
            e = (BadMessage("estimate: flagged invalid by the observer (all NaN: observer fault)", OBSERVER_FAULT)
                 if estimate is FAULT_FLAG else checked(check_estimate, estimate, self.bounds))
            got = self._publish(comp.on_estimate(stamp_ns, e), stamp_ns)
            if got is not None:
                answer = got
        if comp.commands != n:
            self.timing.add(time.perf_counter() - comp.answer_started)
        return answer

    def restart_stepped(self) -> None:
        """A new activation of the manager's driver: stamps and pending samples forgotten, the law afresh."""
        self.component.reset(keep_weights=False)

    def _on_measurement(self, data: bytes) -> None:
        comp = self.component
        try:
            msg = self._meas_codec.decode(data)
        except BadMessage as exc:
            self._publish(comp.on_measurement(None, exc))   # no usable stamp: counted, nothing to answer
            return
        try:   # sample index and time: the component sets them from the stamp it accepts
            m = parse_measurement(msg, 0, 0.0, comp.measurement_in, self.bounds)
        except BadMessage as exc:
            m = exc
        n = comp.commands
        commands = comp.on_measurement(msg.header.stamp, m)
        if commands:
            self._publish(commands)
            if comp.commands != n:         # a sample computed: its time, publishing included
                self.timing.add(time.perf_counter() - comp.answer_started)

    def _on_estimate(self, data: bytes) -> None:
        comp = self.component
        try:
            msg = self._est_codec.decode(data)
        except BadMessage as exc:
            self._publish(comp.on_estimate(None, exc))
            return
        try:
            e = parse_estimate(msg, comp.estimate_in, self.bounds)
        except BadMessage as exc:
            e = exc
        n = comp.commands
        commands = comp.on_estimate(msg.header.stamp, e)
        if commands:
            self._publish(commands)
            if comp.commands != n:
                self.timing.add(time.perf_counter() - comp.answer_started)

    def _on_reference(self, data: bytes) -> None:
        """A reference preview (raw CDR): parsed into the component's spare preview, committed there if valid."""
        comp = self.component
        p = comp.preview_buffer()
        try:
            parse_preview(data, p, comp.period_ns, self.bounds)
        except BadMessage as exc:
            p = exc
        n = comp.commands
        commands = comp.on_preview(p)
        if commands:
            self._publish(commands)
            if comp.commands != n:
                self.timing.add(time.perf_counter() - comp.answer_started)

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        with self._lock:
            response.message = self.component.reset(self.safety["keep_weights_on_reset"])
        response.success = True
        return response

    def _diagnostics(self):
        with self._lock:
            level, message, values = self.component.status()
            values.update(self.timing.report())
        if self.stepped:
            values["stepped_by"] = "lepex_loop (loop manager: no subscription)"
        return level, message, values


def main(args=None) -> int:
    return run_node(ForceControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
