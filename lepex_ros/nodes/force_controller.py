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

import math
import time

from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from lepex_ros.core.loop import Estimate, ForceLoop, Measurement
from lepex_ros.core.scenarios import Scenario
from lepex_ros.interfaces import WALL_CLOCK_MIN_NS, PreviewRing
from lepex_ros.interfaces import COMMAND_NAMES, ESTIMATE_NAMES, MEASUREMENT_NAMES
from lepex_ros.ros.codecs import JointStateCodec, encode_command
from lepex_ros.ros.conversions import (OBSERVER_FAULT, STAMP_FUTURE, BadMessage, parse_estimate, parse_measurement,
                                       parse_preview)
from lepex_ros.ros.node_utils import (COMMAND_TOPIC, COMMAND_WRITER_QOS, ERROR, ESTIMATE_TOPIC, INPUT_CHECK_SPECS,
                                      KEEP_WEIGHTS_SPEC, LOOP_QOS, MAX_REJECTS_SPEC, MEASUREMENT_TOPIC, OK,
                                      REFERENCE_TOPIC, WARN, DiagnosticsPublisher, RejectStats, TimingStats,
                                      declare_checked_parameter, declare_node_parameters, declare_scenario,
                                      input_bounds, node_spec, run_node, stamp_gate)
from lepex_ros.ros.params import declare_schema

NODE_NAME = "force_controller"
CONTROLLER_KINDS = ("adaptive", "pid", "literal")   # lepex_ros.core.controllers.make_controller
PENDING_SAMPLES = 8
PREVIEW_RING = 4                 # reference previews kept (~80 ms of them at 50 Hz)
RUNOUT_MODES = ("auto", "hold", "wait")

DIVERGENCE_SPECS = (
    node_spec("divergence.max_weight_norm", 1000.0, "", 0.0, 1e12,
              "controller fault when the NN weight norm exceeds this", lo_open=True),
)
SAFETY_SPECS = (MAX_REJECTS_SPEC, KEEP_WEIGHTS_SPEC) + INPUT_CHECK_SPECS + DIVERGENCE_SPECS

_MEAS, _EST = 1, 2
_ALL = _MEAS | _EST
_COVERED, _BEFORE, _BEYOND = PreviewRing.COVERED, PreviewRing.BEFORE, PreviewRing.BEYOND


def _controller_kind(value: str) -> str:
    if value not in CONTROLLER_KINDS:
        raise ValueError(f"unknown controller kind {value!r}; allowed: {', '.join(CONTROLLER_KINDS)}")
    return value


def _runout_mode(value: str) -> str:
    if value not in RUNOUT_MODES:
        raise ValueError(f"unknown preview_runout {value!r}; allowed: {', '.join(RUNOUT_MODES)}")
    return value


class _Slot:
    """The inputs of one sample, filled in place as they arrive."""

    __slots__ = ("ns", "have", "meas", "est", "waiting")

    def __init__(self):
        self.ns, self.have, self.waiting = 0, 0, False
        self.meas, self.est = Measurement(), Estimate()


class ForceControllerNode(Node):
    def __init__(self, **node_kwargs):
        super().__init__(NODE_NAME, **node_kwargs)
        self.params = declare_schema(self)
        self.scenario = declare_scenario(self, self._set_scenario)
        self.kind = declare_checked_parameter(
            self, "controller_kind", "adaptive",
            "control law: adaptive (eq. 14, 18, 20 sampled), pid (PID + feedforward), literal; a change "
            "rebuilds the controller", _controller_kind, self._set_kind,
            allowed="one of " + ", ".join(CONTROLLER_KINDS))
        self.runout_mode = declare_checked_parameter(
            self, "preview_runout", "wait",
            "a sample beyond the end of the newest reference preview: wait (keep it pending: the driver holds, then "
            "ramps to 0 V), hold (answer 0 V until a covering preview arrives), auto (hold for wall-clock stamps, "
            "wait for lockstep sim time)",
            _runout_mode, self._set_runout, allowed="one of " + ", ".join(RUNOUT_MODES))
        self.safety = declare_node_parameters(self, SAFETY_SPECS, self._set_safety)
        self.params.on_change.append(lambda cfg, changes: self._build())
        self.rejects = RejectStats(self.safety["max_consecutive_rejects"])
        self.fault = ""                # latched divergence fault ('' = none)
        self.faults = 0
        self.resets = 0
        self.safe_commands = 0         # 0 V published for rejected inputs or while faulted
        self.restarts = 0              # law restarts after a safe hold
        self._held_safe = False        # the last answer was the safe 0 V: restart the law's states first
        self.rebuilds = -1
        self._build()

        self._free = [_Slot() for _ in range(PENDING_SAMPLES)]
        self._pending: dict[int, _Slot] = {}
        self.last_u_V = 0.0
        self.commands = 0
        self.rejected = {"measurement": 0, "estimate": 0, "reference": 0}
        self.repeated = 0
        self.incomplete = 0
        self.timing = TimingStats()
        self._window = (0, 0, 0, 0)

        self._previews = PreviewRing(size=PREVIEW_RING)
        self.previews_received = 0
        self.preview_runouts = 0       # samples answered 0 V because the newest preview had ended
        self.runout_episodes = 0
        self.waited_for_preview = 0    # samples that had to wait for a preview
        self._runout = ""              # while the preview has run out: what the diagnostics say
        self._ahead_min_ns: int | None = None

        # the 1 kHz topics as raw CDR (ros.codecs): ~45 us per message on the EventsExecutor instead of ~100 us
        self._codecs = {"measurement": JointStateCodec(MEASUREMENT_NAMES, "measurement"),
                        "estimate": JointStateCodec(ESTIMATE_NAMES, "estimate")}
        self._cmd_codec = JointStateCodec(COMMAND_NAMES, "valve command")
        self._cmd = encode_command(0.0, 0, self._cmd_codec)    # the last published (a lockstep re-send gets it again)
        self._pub = self.create_publisher(JointState, COMMAND_TOPIC, COMMAND_WRITER_QOS)
        self._subs = [
            self.create_subscription(JointState, MEASUREMENT_TOPIC, self._on_measurement, LOOP_QOS, raw=True),
            self.create_subscription(JointState, ESTIMATE_TOPIC, self._on_estimate, LOOP_QOS, raw=True),
            self.create_subscription(JointTrajectory, REFERENCE_TOPIC, self._on_reference, LOOP_QOS, raw=True),
        ]
        self._reset_srv = self.create_service(Trigger, "~/reset", self._on_reset)
        self.diagnostics = DiagnosticsPublisher(self, self._diagnostics)

    @property
    def last_ns(self) -> int | None:
        """Stamp of the last answered sample."""
        return self.gate.last_ns

    # ------------------------------------------------------------ parameters
    def _set_scenario(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._build()

    def _set_kind(self, kind: str) -> None:
        self.kind = kind
        self._build()

    def _set_runout(self, mode: str) -> None:
        self.runout_mode = mode
        if self._pending and not self.fault:     # samples waiting past the preview's end: judged again
            self._retry_pending()

    def _set_safety(self, changes) -> None:
        self.safety.update(changes)
        self.rejects.limit = self.safety["max_consecutive_rejects"]
        self._apply_safety()

    def _apply_safety(self) -> None:
        cfg, s = self.params.config, self.safety
        self.bounds = input_bounds(cfg.plant, s)
        self.gate = stamp_gate(s, cfg.loop.sample_period_s, keep=getattr(self, "gate", None))
        self.max_weight_norm = s["divergence.max_weight_norm"]

    def _build(self) -> None:
        cfg = self.params.config
        self.period_s = cfg.loop.sample_period_s
        self.period_ns = round(self.period_s * 1e9)
        self._apply_safety()
        self.loop = ForceLoop(self.kind, self.scenario.model_params(cfg.plant), cfg)
        self._held_safe = False
        self.rebuilds += 1

    # ------------------------------------------------------------ matching by stamp
    def _slot(self, ns: int) -> _Slot:
        slot = self._pending.get(ns)
        if slot is None:
            if not self._free:
                self._free.append(self._pending.pop(min(self._pending)))
                self.incomplete += 1
            slot = self._free.pop()
            slot.ns, slot.have, slot.waiting = ns, 0, False
            self._pending[ns] = slot
        return slot

    def _release_up_to(self, ns: int) -> None:
        """Release the slot of ``ns`` and every older pending one (those count as incomplete)."""
        pending = self._pending
        if len(pending) > 1:
            for old in [k for k in pending if k < ns]:
                self._free.append(pending.pop(old))
                self.incomplete += 1
        slot = pending.pop(ns, None)
        if slot is not None:
            self._free.append(slot)

    def _stamp(self, data: bytes, topic: str):
        """``(decoded message, stamp)`` of a new sample's raw message, or None (rejected, or a repeat of
        the last answered). The message is the codec's view: valid until the next decode of this topic."""
        try:
            msg = self._codecs[topic].decode(data)
            ns = self.gate.check(msg.header.stamp)
        except BadMessage as exc:
            self._count(topic, exc)    # no usable stamp: nothing to answer
            return None
        if ns == self.gate.last_ns:
            self.repeated += 1
            if topic == "measurement":   # a lockstep re-send: answer it again
                self._pub.publish(self._cmd)
            return None
        return msg, ns

    def _count(self, topic: str, exc: BadMessage) -> bool:
        self.rejected[topic] += 1
        persistent = self.rejects.reject(exc)
        if persistent and self.rejects.streak == self.rejects.limit + 1:
            self.get_logger().error(f"{self.rejects.streak} input messages rejected in a row (last: {exc}); "
                                    "valve command 0 V until valid inputs resume")
        return persistent

    def _reject(self, slot: _Slot, topic: str, exc: BadMessage) -> None:
        if self._count(topic, exc) or exc.reason == OBSERVER_FAULT:
            self._answer_safe(slot.ns)
        elif not slot.have:  # nothing else arrived for this stamp: give the slot back
            self._free.append(self._pending.pop(slot.ns))

    def _answer_safe(self, ns: int) -> None:
        """Answer sample ``ns`` with the safe 0 V."""
        self._cmd = encode_command(0.0, ns, self._cmd_codec)
        self._pub.publish(self._cmd)
        self.gate.accept(ns)
        self.last_u_V = 0.0
        self.safe_commands += 1
        self._held_safe = True
        self._release_up_to(ns)

    def _arrived(self, slot: _Slot, part: int) -> None:
        slot.have |= part
        if slot.have == _ALL:
            self._answer(slot)

    def _hold_on_runout(self, ns: int) -> bool:
        mode = self.runout_mode
        return mode == "hold" or (mode == "auto" and ns >= WALL_CLOCK_MIN_NS)

    def _answer(self, slot: _Slot) -> None:
        """Answer a complete sample, with the reference of the newest preview covering it (or wait, or hold)."""
        t0 = time.perf_counter()
        status, ref = self._previews.sample(slot.ns)
        if status != _COVERED:
            if status == _BEYOND and self._hold_on_runout(slot.ns):
                self._ran_out(slot.ns)
            elif not slot.waiting:
                slot.waiting = True
                self.waited_for_preview += 1
            return
        loop = self.loop
        if self._held_safe:   # the valve was held at 0 V: restart the law's states from this sample
            loop.ctrl.reset(keep_weights=True)
            self._held_safe = False
            self.restarts += 1
        u = loop.compute(slot.meas, slot.est, ref)
        fault = loop.ctrl.divergence(self.max_weight_norm)
        if fault:
            u = 0.0
            self._latch(fault, slot.ns)
        ns = slot.ns
        self._cmd = encode_command(u, ns, self._cmd_codec)
        self._pub.publish(self._cmd)
        self.timing.add(time.perf_counter() - t0)
        self.last_u_V = u
        self.commands += 1
        self.rejects.accepted()
        self.gate.accept(ns)
        self._release_up_to(ns)
        if self._runout:
            self._runout = ""
            self.get_logger().info(f"reference preview resumed at stamp {ns} ns: commanding again")
        ahead = self._previews.newest.end_ns - ns
        if self._ahead_min_ns is None or ahead < self._ahead_min_ns:
            self._ahead_min_ns = ahead

    def _ran_out(self, ns: int) -> None:
        """The newest preview ends before sample ``ns``: the safe 0 V for it (latch-free)."""
        p = self._previews.newest
        age_ms = (time.monotonic_ns() - p.received_ns) / 1e6
        text = (f"reference preview ran out: sample {ns} ns is {(ns - p.end_ns) / 1e6:.3f} ms past the end of "
                f"the newest preview (start {p.start_ns} ns, {p.n} points, received {age_ms:.1f} ms ago)")
        if not self._runout:
            self.runout_episodes += 1
            self.get_logger().error(f"{text}; valve command 0 V until a covering preview arrives "
                                    "(force_reference stopped?)")
        self._runout = text
        self.preview_runouts += 1
        self._answer_safe(ns)

    def _retry_pending(self) -> None:
        """A new preview (or mode): answer the complete samples that were waiting, oldest first."""
        for ns in sorted(self._pending):
            slot = self._pending.get(ns)
            if slot is not None and slot.have == _ALL:
                self._answer(slot)

    def _latch(self, fault: str, ns: int) -> None:
        self.fault = fault
        self.faults += 1
        self._held_safe = True
        self.get_logger().error(f"controller diverged at stamp {ns} ns: {fault}; valve command 0 V until ~/reset")

    # ------------------------------------------------------------ callbacks
    def _on_measurement(self, data: bytes) -> None:
        got = self._stamp(data, "measurement")
        if got is None:
            return
        msg, ns = got
        if self.fault:
            self._answer_safe(ns)
            return
        slot = self._slot(ns)
        time_s = ns / 1e9
        try:
            parse_measurement(msg, round(time_s / self.period_s), time_s, slot.meas, self.bounds)
        except BadMessage as exc:
            self._reject(slot, "measurement", exc)
            return
        self._arrived(slot, _MEAS)

    def _on_estimate(self, data: bytes) -> None:
        got = self._stamp(data, "estimate")
        if got is None or self.fault:
            return
        msg, ns = got
        slot = self._slot(ns)
        try:
            parse_estimate(msg, slot.est, self.bounds)
        except BadMessage as exc:
            self._reject(slot, "estimate", exc)
            return
        self._arrived(slot, _EST)

    def _on_reference(self, data: bytes) -> None:
        """A reference preview (raw CDR): checked into the spare preview, committed if valid."""
        ring = self._previews
        p = ring.spare()
        try:
            parse_preview(data, p, self.period_ns, self.bounds)
            lead = p.start_ns - time.time_ns()
            if lead > self.gate.max_lead_ns:
                raise BadMessage(f"reference preview: stamp {p.start_ns} ns is more than "
                                 f"{self.gate.max_lead_ns / 1e9:g} s ahead of the wall clock", STAMP_FUTURE)
        except BadMessage as exc:
            self._count("reference", exc)
            return
        p.received_ns = time.monotonic_ns()
        ring.commit()
        self.previews_received += 1
        if self._pending and not self.fault:
            self._retry_pending()

    # ------------------------------------------------------------ ~/reset
    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        was = self.fault
        nn = getattr(self.loop.ctrl, "nn", None)
        W = nn.W.copy() if nn is not None else None
        cfg = self.params.config
        self.loop = ForceLoop(self.kind, self.scenario.model_params(cfg.plant), cfg)
        weights = "no NN weights" if W is None else "seeded initial weights"
        if W is not None and self.safety["keep_weights_on_reset"]:
            norm = math.sqrt(float(W @ W))
            if norm <= self.max_weight_norm:
                self.loop.ctrl.nn.W[:] = W
                weights = f"weights kept (norm {norm:.6g})"
            else:
                weights = (f"seeded initial weights (the current ones, norm {norm:.6g}, are beyond "
                           "divergence.max_weight_norm)")
        self.fault = ""
        self._held_safe = False
        self._runout = ""
        self.rejects.accepted()
        self.gate.reset()
        for ns in list(self._pending):
            self._free.append(self._pending.pop(ns))
        self.resets += 1
        response.success = True
        response.message = (f"controller reset ({f'fault cleared: {was}' if was else 'no fault latched'}); "
                            f"states afresh, {weights}")
        self.get_logger().info(response.message)
        return response

    # ------------------------------------------------------------ 1 Hz
    def _diagnostics(self):
        ctrl = self.loop.ctrl
        rejects = self.rejects
        window = (rejects.total, self.repeated, self.incomplete, self.preview_runouts)
        new = [now - before for now, before in zip(window, self._window)]
        self._window = window
        p = self._previews.newest
        last = self.gate.last_ns
        ahead_min, self._ahead_min_ns = self._ahead_min_ns, None
        preview = {
            "preview_runout": self.runout_mode,
            "previews_received": self.previews_received,
            "preview_start_ns": p.start_ns if p else "none",
            "preview_points": p.n if p else 0,
            "preview_age_ms": f"{(last - p.start_ns) / 1e6:.3f}" if p and last is not None else "none",
            "preview_ahead_ms": f"{(p.end_ns - last) / 1e6:.3f}" if p and last is not None else "none",
            "preview_ahead_min_ms": f"{ahead_min / 1e6:.3f}" if ahead_min is not None else "none",
            "preview_received_age_ms": f"{(time.monotonic_ns() - p.received_ns) / 1e6:.1f}" if p else "none",
            "preview_runouts": self.preview_runouts,
            "preview_runout_episodes": self.runout_episodes,
            "waited_for_preview": self.waited_for_preview,
        }
        values = {
            "controller_kind": self.kind,
            "scenario": self.scenario.name,
            "commands": self.commands,
            "safe_commands": self.safe_commands,
            "last_command_V": f"{self.last_u_V:.6g}",
            **rejects.values(),
            **{f"rejected_{topic}": n for topic, n in self.rejected.items()},
            "repeated_stamps": self.repeated,
            "incomplete": self.incomplete,
            "pending": len(self._pending),
            "divergence_fault": self.fault or "none",
            "divergence_faults": self.faults,
            "restarts_after_safe_hold": self.restarts,
            "resets": self.resets,
            "nn_weight_norm": f"{ctrl.nn.weight_norm():.6g}" if hasattr(ctrl, "nn") else "n/a",
            "rebuilds": self.rebuilds,
            **preview,
            **self.timing.report(),
        }
        if self.fault:
            return ERROR, f"controller diverged: {self.fault}; valve command 0 V until ~/reset", values
        if rejects.persistent or (rejects.streak and rejects.last_reason == OBSERVER_FAULT):
            return ERROR, (f"inputs rejected ({rejects.streak} in a row, last: {rejects.last}); "
                           "valve command 0 V until valid inputs resume"), values
        if self._runout:
            return ERROR, f"{self._runout}; valve command 0 V until a covering preview arrives", values
        if any(new):
            return WARN, (f"last period: {new[0]} rejected, {new[1]} repeated, {new[2]} incomplete sample(s), "
                          f"{new[3]} answered 0 V for a reference preview that ran out"), values
        return OK, "ok", values


def main(args=None) -> int:
    return run_node(ForceControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
