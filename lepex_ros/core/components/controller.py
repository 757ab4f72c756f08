"""``ControllerComponent``: the ROS-free policy of the ``force_controller`` node, stepped by hand or by the node.

The node (:mod:`lepex_ros.nodes.force_controller`, whose docstring is the specification) decodes
and parses each /lepex/measurement, /lepex/estimate and /lepex/reference message (``ros.codecs``,
``ros.conversions.parse_*`` with the plausibility bounds) and hands the component the result, the
parsed object or the ``BadMessage``; the component does the rest:

- matching measurement and estimate by stamp in :data:`PENDING_SAMPLES` preallocated slots (the
  oldest incomplete one dropped for a new one: ``incomplete``), answering in stamp order and
  releasing the older pending samples, the lockstep re-send (a repeated measurement stamp is
  answered again with the same command, a repeated estimate ignored: ``repeated_stamps``);
- the reference preview ring (:class:`~lepex_ros.interfaces.PreviewRing`, :data:`PREVIEW_RING`
  previews): the newest covering preview sampled at the stamp (point + Taylor step), a sample
  before every preview waits, one beyond the newest preview's end is decided by ``preview_runout``
  (``wait``, ``hold``, ``auto``), pending samples are judged again when a preview arrives; a
  preview stamp more than ``input_check.max_clock_lead_s`` ahead of the wall clock is rejected
  here (``stamp_future``), the rest of its checks are the node's ``parse_preview``;
- the stamp gate (:class:`~lepex_ros.core.checks.StampGate`), reject counting by topic and
  reason, the reject streak and the safe 0 V beyond ``max_consecutive_rejects``, the 0 V answer to
  the observer's fault flag, the restart of the law's states after a safe hold;
- the divergence latch, ``reset(keep_weights)`` (``~/reset``), the rebuild on a parameter change
  (:meth:`~ControllerComponent.configure`) and the 1 Hz status (:meth:`~ControllerComponent.status`).

Usage (what the node does)::

    core = ControllerComponent(log=lambda level, text: ...)
    core.configure(cfg, scenario, kind, safety, runout_mode)  # ValueError: refuse, the old values stay
    try:                                                      # k, t: set from the stamp it accepts
        m = parse_measurement(msg, 0, 0.0, core.measurement_in, bounds)
    except BadMessage as exc:
        m = exc
    for c in core.on_measurement(msg.header.stamp, m):        # also on_estimate, on_preview, configure
        if not c.resend:                                       # a re-send: the last message again
            last = encode_command(c.volts, c.stamp_ns)
        publish(last)

Every input method returns the commands to publish now, in order: a reused list of reused
:class:`Command` objects (valid until the next call; usually zero or one, a few when a preview
answers several waiting samples). No input raises: a bad one is counted and maybe answered 0 V.

Events the node logs are reported to ``log(level, text)`` (``level``: ``"info"`` or ``"error"``);
without a ``log`` they collect in :attr:`ControllerComponent.events`. Nothing here imports rclpy;
the wall clock is read for the stamp checks only, the monotonic clock for the preview's age, and
``perf_counter`` where a sample's answer starts (:attr:`~ControllerComponent.answer_started`: the node
times the answer to the end of its publishing, the ``compute_*`` values of /diagnostics).
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from typing import Any, Callable, Mapping

from ..checks import (COMMON_SAFETY_KEYS, INPUT_CHECK_SPECS, KEEP_WEIGHTS_SPEC, LAYOUT, MAX_REJECTS_SPEC, OBSERVER_FAULT,
                      STAMP_FUTURE, BadMessage, RejectStats, StampGate, check_safety_values, is_number, node_spec,
                      stamp_gate)
from ..loop import Estimate, ForceLoop, Measurement
from ..params import Config
from ..scenarios import Scenario
from ...interfaces import WALL_CLOCK_MIN_NS, Preview, PreviewRing

__all__ = ["ControllerComponent", "Command", "CONTROLLER_KINDS", "RUNOUT_MODES", "PENDING_SAMPLES", "PREVIEW_RING",
           "SAFETY_KEYS", "SAFETY_SPECS", "DIVERGENCE_SPECS", "OK", "WARN", "ERROR", "check_controller_kind", "check_runout_mode"]

# diagnostic_msgs/DiagnosticStatus levels (= lepex_ros.ros.node_utils.OK, WARN, ERROR)
OK, WARN, ERROR = 0, 1, 2

CONTROLLER_KINDS = ("adaptive", "pid", "literal")   # lepex_ros.core.controllers.make_controller
PENDING_SAMPLES = 8              # incomplete samples kept, waiting for their other input (or a preview)
PREVIEW_RING = 4                 # reference previews kept (~80 ms of them at 50 Hz)
RUNOUT_MODES = ("auto", "hold", "wait")

# the node parameters the component reads (the node's SAFETY_SPECS; the other input_check.* keys
# are the plausibility bounds, which the node's parse applies)
SAFETY_KEYS = COMMON_SAFETY_KEYS + ("divergence.max_weight_norm",)
DIVERGENCE_SPECS = (
    node_spec("divergence.max_weight_norm", 1000.0, "", 0.0, 1e12,
              "controller fault when the NN weight norm exceeds this", lo_open=True),
)
# the controller node's fault-handling parameters (declared by the node, read by lepex analyze --rerun controller)
SAFETY_SPECS = (MAX_REJECTS_SPEC, KEEP_WEIGHTS_SPEC) + INPUT_CHECK_SPECS + DIVERGENCE_SPECS

_MEAS, _EST = 1, 2
_ALL = _MEAS | _EST
_COVERED, _BEFORE, _BEYOND = PreviewRing.COVERED, PreviewRing.BEFORE, PreviewRing.BEYOND
_TOPICS = ("measurement", "estimate", "reference")
_MEAS_FIELDS = tuple(f.name for f in dataclasses.fields(Measurement))
_EST_FIELDS = tuple(f.name for f in dataclasses.fields(Estimate))


def check_controller_kind(value: str) -> str:
    """``value`` if it is one of :data:`CONTROLLER_KINDS`, else ValueError (the ``controller_kind`` check)."""
    if value not in CONTROLLER_KINDS:
        raise ValueError(f"unknown controller kind {value!r}; allowed: {', '.join(CONTROLLER_KINDS)}")
    return value


def check_runout_mode(value: str) -> str:
    """``value`` if it is one of :data:`RUNOUT_MODES`, else ValueError (the ``preview_runout`` check)."""
    if value not in RUNOUT_MODES:
        raise ValueError(f"unknown preview_runout {value!r}; allowed: {', '.join(RUNOUT_MODES)}")
    return value


_number = is_number


def _bad(item: Any, what: str) -> Exception:
    """``item`` if it is a rejection the counters can read (``reason``), else a BadMessage (layout) naming it."""
    if isinstance(item, Exception) and hasattr(item, "reason"):
        return item
    return BadMessage(f"{what}: not a parsed {what} ({type(item).__name__}: {item})", LAYOUT)


class Command:
    """One valve command to publish: ``volts`` at ``stamp_ns``; ``resend``: a lockstep re-send of the
    last published command (publish the same message again). Reused: read it before the next call."""

    __slots__ = ("stamp_ns", "volts", "resend")

    def __init__(self, stamp_ns: int = 0, volts: float = 0.0, resend: bool = False):
        self.stamp_ns, self.volts, self.resend = stamp_ns, volts, resend

    def __iter__(self):                     # ns, u = command
        return iter((self.stamp_ns, self.volts))

    def __repr__(self) -> str:
        return f"Command({self.stamp_ns}, {self.volts!r}{', resend' if self.resend else ''})"


class _Slot:
    """The inputs of one sample, filled in place as they arrive."""

    __slots__ = ("ns", "have", "meas", "est", "waiting")

    def __init__(self):
        self.ns, self.have, self.waiting = 0, 0, False
        self.meas, self.est = Measurement(), Estimate()


class _Stamp:
    __slots__ = ("sec", "nanosec")


class ControllerComponent:
    """The controller node's policy around :class:`~lepex_ros.core.loop.ForceLoop` (module docstring).

    Attributes read by the node and tests: ``loop`` (the current ForceLoop; a rebuild or a reset
    replaces it), ``cfg``, ``scenario``, ``kind``, ``safety``, ``runout_mode``, ``period_s``,
    ``period_ns``, ``gate``, ``rejects``, ``fault`` (the latched divergence fault, ``''`` for none),
    ``last_u_V``, ``measurement_in`` / ``estimate_in`` (the objects to parse into),
    ``answer_started`` and the counters of :meth:`status` (``commands``, ``safe_commands``, ``rejected``
    per topic, ``repeated``, ``incomplete``, ``previews_received``, ``preview_runouts``,
    ``runout_episodes``, ``waited_for_preview``, ``faults``, ``restarts``, ``resets``,
    ``rebuilds``: 0 after the first :meth:`configure`).
    """

    def __init__(self, log: Callable[[str, str], None] | None = None):
        self.events: deque[tuple[str, str]] = deque(maxlen=1000)
        self._log = log if log is not None else (lambda level, text: self.events.append((level, text)))
        self.cfg: Config | None = None
        self.scenario: Scenario | None = None
        self.kind = ""
        self.safety: dict[str, Any] = {}
        self.runout_mode = "wait"
        self.loop: ForceLoop | None = None
        self.period_s = math.nan
        self.period_ns = 0
        self.gate: StampGate | None = None
        self.max_weight_norm = math.inf
        self.rejects = RejectStats(0)
        self.fault = ""                # latched divergence fault ('' = none)
        self.faults = 0
        self.resets = 0
        self.safe_commands = 0         # 0 V answered for rejected inputs, a run-out preview or while faulted
        self.restarts = 0              # law restarts after a safe hold
        self._held_safe = False        # the last answer was the safe 0 V: restart the law's states first
        self.rebuilds = -1
        self._freeze_logged = False    # the safe-adaptation freeze of the current law was logged

        self._free = [_Slot() for _ in range(PENDING_SAMPLES)]
        self._pending: dict[int, _Slot] = {}
        # the node parses into these; handed back, they are swapped into a slot (no copy)
        self.measurement_in, self.estimate_in = Measurement(), Estimate()
        self._stamp = _Stamp()
        self._out: list[Command] = []
        self._pool = [Command() for _ in range(PENDING_SAMPLES + 1)]   # at most one answer per pending sample
        self.last_u_V = 0.0
        self.commands = 0              # samples computed (a divergence's 0 V included)
        self.answer_started = 0.0      # perf_counter() when the last computed sample began (the node's timing)
        self.rejected = dict.fromkeys(_TOPICS, 0)
        self.repeated = 0
        self.incomplete = 0
        self._window = (0, 0, 0, 0)

        self._previews = PreviewRing(size=PREVIEW_RING)
        self.previews_received = 0
        self.preview_runouts = 0       # samples answered 0 V because the newest preview had ended
        self.runout_episodes = 0
        self.waited_for_preview = 0    # samples that had to wait for a preview
        self._runout = ""              # while the preview has run out: what the status says
        self._ahead_min_ns: int | None = None

    @property
    def last_ns(self) -> int | None:
        """Stamp of the last answered sample."""
        return self.gate.last_ns if self.gate is not None else None

    @property
    def pending(self) -> int:
        """Samples held in the slots (incomplete, or complete and waiting for a preview)."""
        return len(self._pending)

    @property
    def previews(self) -> PreviewRing:
        return self._previews

    # ------------------------------------------------------------ configuration
    @staticmethod
    def check_safety(safety: Mapping[str, Any]) -> dict[str, Any]:
        """The values of :data:`SAFETY_KEYS` in ``safety`` if the component can use them, else ValueError."""
        return check_safety_values(safety, SAFETY_KEYS, "controller")

    def configure(self, cfg: Config, scenario: Scenario, kind: str, safety: Mapping[str, Any],
                  runout_mode: str = "wait", rebuild: bool | None = None) -> list[Command]:
        """(Re)build from the schema config, the scenario, the control law and the node's parameters.

        ``rebuild`` (default: at the first call and when ``cfg``, ``scenario`` or ``kind`` differ
        from the configured ones; the node passes True for every accepted change of them, as a
        ``set_parameters`` call is one): a new ForceLoop, so controller states and NN weights start
        afresh at the next sample. Without a rebuild only ``safety`` (reject limit, stamp bounds
        with the stamp history kept, ``divergence.max_weight_norm``) and ``runout_mode`` change, at
        once. A latched fault, a reject streak, the pending samples and the previews survive both
        (:meth:`reset` clears the first ones).

        Returns the commands to publish now: a changed ``runout_mode`` judges the waiting samples
        again. Raises ValueError (and changes nothing) for values it cannot use.
        """
        kind = check_controller_kind(kind)
        mode = check_runout_mode(runout_mode)
        s = self.check_safety(safety)
        period_s = cfg.loop.sample_period_s
        if not (_number(period_s) and math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"loop.sample_period_s: {period_s!r} is not a finite number > 0")
        if self.loop is None:
            rebuild = True
        elif rebuild is None:
            rebuild = cfg != self.cfg or scenario != self.scenario or kind != self.kind
        loop = self._new_loop(cfg, scenario, kind) if rebuild else self.loop
        gate = stamp_gate(s, period_s, keep=self.gate)
        # commit (nothing below raises)
        mode_changed = self.loop is not None and mode != self.runout_mode
        self.cfg, self.scenario, self.kind, self.safety, self.runout_mode = cfg, scenario, kind, s, mode
        self.period_s, self.period_ns = period_s, round(period_s * 1e9)
        self.gate = gate
        self.rejects.limit = s["max_consecutive_rejects"]
        self.max_weight_norm = s["divergence.max_weight_norm"]
        if rebuild:
            self.loop = loop
            self._freeze_logged = False
            self._held_safe = False
            self.rebuilds += 1
        out = self._out
        out.clear()
        if mode_changed and self._pending and not self.fault:   # samples waiting past the preview's end
            self._retry_pending()
        return out

    @staticmethod
    def _new_loop(cfg: Config, scenario: Scenario, kind: str) -> ForceLoop:
        try:
            # the leakage designs before the loop runs (one costs ~5 ms; a switch then only swaps them)
            loop = ForceLoop(kind, scenario.model_params(cfg.plant), cfg, valve_flow=scenario.model_valve_flow,
                             precompute_designs=True)
        except (ArithmeticError, ValueError) as exc:
            raise ValueError(f"cannot build the {kind} controller from these values: {exc}") from None
        for j, d in (loop._designs.computed().items() if loop._designs is not None else ()):
            gains = d.k_nominal + d.k_fallback + d.k_hold + (d.volts_per_N,)
            if not all(math.isfinite(g) for g in gains):
                raise ValueError(f"cannot build the {kind} controller from these values: the gains of leakage "
                                 f"design {j} (factor {loop._designs.factors[j]:g}) are not finite {gains}")
        return loop

    # ------------------------------------------------------------ inputs
    def preview_buffer(self) -> Preview:
        """The Preview the node parses the next reference preview into (the ring's spare)."""
        return self._previews.spare()

    def on_measurement(self, stamp, measurement) -> list[Command]:
        """One /lepex/measurement: the commands to publish now. Never raises for bad input.

        ``stamp``: the message's header stamp (``.sec``, ``.nanosec``), an int in ns, or None when
        the message could not be decoded at all. ``measurement``: the parsed :class:`Measurement`
        (best :attr:`measurement_in`, swapped into a slot, else it is copied; its ``time_s`` and
        ``sample`` are set here from the stamp: t = ns / 1e9, k = round(t / T)) or the
        ``BadMessage`` the node's parse raised.
        """
        out = self._out
        out.clear()
        gate = self.gate
        ns = self._gate(stamp, measurement, "measurement")
        if ns is None:                     # no usable stamp: counted, nothing to answer
            return out
        if ns == gate.last_ns:             # a lockstep re-send: answer it again
            self.repeated += 1
            self._emit(ns, self.last_u_V, True)
            return out
        if self.fault:
            self._answer_safe(ns)
            return out
        slot = self._slot(ns)
        if not isinstance(measurement, Measurement):
            self._reject(slot, "measurement", _bad(measurement, "measurement"))
            return out
        if measurement is self.measurement_in:
            slot.meas, self.measurement_in = measurement, slot.meas
        else:
            for f in _MEAS_FIELDS:
                setattr(slot.meas, f, getattr(measurement, f))
        m = slot.meas
        m.time_s = time_s = ns / 1e9                    # the sample's time and index are its stamp's
        m.sample = round(time_s / self.period_s)
        self._arrived(slot, _MEAS)
        return out

    def on_estimate(self, stamp, estimate) -> list[Command]:
        """One /lepex/estimate (arguments as :meth:`on_measurement`: the parsed :class:`Estimate`, best
        :attr:`estimate_in`, or the ``BadMessage``, reason ``observer_fault`` for the observer's fault flag)."""
        out = self._out
        out.clear()
        gate = self.gate
        ns = self._gate(stamp, estimate, "estimate")
        if ns is None:                     # no usable stamp: counted, nothing to answer
            return out
        if ns == gate.last_ns:             # the estimate of an answered sample: nothing to do
            self.repeated += 1
            return out
        if self.fault:
            return out
        slot = self._slot(ns)
        if not isinstance(estimate, Estimate):
            self._reject(slot, "estimate", _bad(estimate, "estimate"))
            return out
        if estimate is self.estimate_in:
            slot.est, self.estimate_in = estimate, slot.est
        else:
            dst = slot.est
            for f in _EST_FIELDS:
                setattr(dst, f, getattr(estimate, f))
        self._arrived(slot, _EST)
        return out

    def on_preview(self, preview) -> list[Command]:
        """One /lepex/reference preview: the :class:`~lepex_ros.interfaces.Preview` as ``parse_preview``
        checked it (best into :meth:`preview_buffer`, else it is copied) or the ``BadMessage`` it
        raised. A valid one becomes the newest stored preview and the waiting samples are judged
        again; a bad one is counted, the stored previews are kept."""
        out = self._out
        out.clear()
        if not isinstance(preview, Preview):
            self._count("reference", _bad(preview, "reference preview"))
            return out
        ring = self._previews
        p = ring.spare()
        if preview is not p:
            p.copy_from(preview)
        max_lead_ns = self.gate.max_lead_ns
        if p.start_ns - time.time_ns() > max_lead_ns:
            self._count("reference", BadMessage(f"reference preview: stamp {p.start_ns} ns is more than "
                                                f"{max_lead_ns / 1e9:g} s ahead of the wall clock", STAMP_FUTURE))
            return out
        p.received_ns = time.monotonic_ns()
        ring.commit()
        self.previews_received += 1
        if self._pending and not self.fault:
            self._retry_pending()
        return out

    # ------------------------------------------------------------ matching by stamp
    def _gate(self, stamp, item, topic: str) -> int | None:
        """The stamp in ns if it passes the gate, else None (counted under ``topic``)."""
        try:
            return self.gate.check(stamp)
        except BadMessage as exc:
            self._count(topic, exc)
            return None
        except AttributeError:                 # an int, or None
            return self._check_other(stamp, item, topic)

    def _check_other(self, stamp, item, topic: str) -> int | None:
        """A stamp in ns (int) or None (undecodable): the stamp if it passes the gate, else None (counted)."""
        if not isinstance(stamp, int) or isinstance(stamp, bool):   # undecodable: nothing to judge but the error
            self._count(topic, _bad(item, topic))
            return None
        try:
            if stamp < 0:
                st = self._stamp
                st.sec, st.nanosec = divmod(stamp, 1_000_000_000)
                return self.gate.check(st)    # malformed (layout), as a header stamp would be
            return self.gate.check_ns(stamp)
        except BadMessage as exc:
            self._count(topic, exc)
            return None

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

    def _emit(self, ns: int, u: float, resend: bool = False) -> None:
        out = self._out
        cmd = self._pool[len(out)]
        cmd.stamp_ns, cmd.volts, cmd.resend = ns, u, resend
        out.append(cmd)

    def _count(self, topic: str, exc) -> bool:
        self.rejected[topic] += 1
        rejects = self.rejects
        persistent = rejects.reject(exc)
        if persistent and rejects.streak == rejects.limit + 1:
            self._log("error", f"{rejects.streak} input messages rejected in a row (last: {exc}); "
                               "valve command 0 V until valid inputs resume")
        return persistent

    def _reject(self, slot: _Slot, topic: str, exc) -> None:
        if self._count(topic, exc) or exc.reason == OBSERVER_FAULT:
            self._answer_safe(slot.ns)
        elif not slot.have:  # nothing else arrived for this stamp: give the slot back
            self._free.append(self._pending.pop(slot.ns))

    def _answer_safe(self, ns: int) -> None:
        """Answer sample ``ns`` with the safe 0 V."""
        self._emit(ns, 0.0)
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
        self.answer_started = time.perf_counter()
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
        ns = slot.ns
        ctrl = loop.ctrl
        fault = ctrl.divergence(self.max_weight_norm)
        if not self._freeze_logged and getattr(ctrl, "adaptation_frozen", False):
            self._freeze_logged = True
            self._log("error", f"controller NN adaptation frozen at stamp {ns} ns: {ctrl.freeze_reason}")
        if fault:
            u = 0.0
            self._latch(fault, ns)
        out = self._out                 # self._emit(ns, u), inlined: the per-sample path
        cmd = self._pool[len(out)]
        cmd.stamp_ns, cmd.volts, cmd.resend = ns, u, False
        out.append(cmd)
        self.last_u_V = u
        self.commands += 1
        self.rejects.accepted()
        self.gate.accept(ns)
        self._release_up_to(ns)
        if self._runout:
            self._runout = ""
            self._log("info", f"reference preview resumed at stamp {ns} ns: commanding again")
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
            self._log("error", f"{text}; valve command 0 V until a covering preview arrives "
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
        self._log("error", f"controller diverged at stamp {ns} ns: {fault}; valve command 0 V until ~/reset")

    # ------------------------------------------------------------ ~/reset
    def reset(self, keep_weights: bool | None = None) -> str:
        """Clear the latched fault and the reject streak, forget the stamps and the pending samples,
        rebuild the ForceLoop: controller states afresh, NN weights seeded (W0), or the current ones
        if ``keep_weights`` (default: the configured ``keep_weights_on_reset``) and they are finite
        and within ``divergence.max_weight_norm``. Returns the ~/reset response message (also logged)."""
        if keep_weights is None:
            keep_weights = self.safety["keep_weights_on_reset"]
        was = self.fault
        nn = getattr(self.loop.ctrl, "nn", None)
        W = nn.W.copy() if nn is not None else None
        self.loop = self._new_loop(self.cfg, self.scenario, self.kind)   # a freeze is cleared too
        self._freeze_logged = False
        weights = "no NN weights" if W is None else "seeded initial weights"
        if W is not None and keep_weights:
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
        message = (f"controller reset ({f'fault cleared: {was}' if was else 'no fault latched'}); "
                   f"states afresh, {weights}")
        self._log("info", message)
        return message

    # ------------------------------------------------------------ 1 Hz
    def status(self) -> tuple[int, str, dict[str, Any]]:
        """``(level, message, values)`` for /diagnostics; starts a new window (the WARN counts, the
        least preview lead). The node appends its compute-time values (``compute_*``, measured around
        the component's calls that answered a sample, publishing included)."""
        ctrl = self.loop.ctrl
        rejects = self.rejects
        window = (rejects.total, self.repeated, self.incomplete, self.preview_runouts)
        new = [now - before for now, before in zip(window, self._window)]
        self._window = window
        p = self._previews.newest
        last = self.gate.last_ns
        ahead_min, self._ahead_min_ns = self._ahead_min_ns, None
        freeze_reason = getattr(ctrl, "freeze_reason", "")   # the safe-adaptation monitor (issue 13)
        frozen = bool(freeze_reason)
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
            "adaptation_frozen": frozen,
            "adaptation_freeze_reason": freeze_reason or "none",
            "robust_fallback": bool(getattr(ctrl, "fallback", False)),
            # quiet hold (issue 13 item 6): 0 tracking design, 1 hold design, between: blending in
            "quiet_hold_level": f"{getattr(ctrl, 'hold_level', 0.0):.3g}",
            "rebuilds": self.rebuilds,
            **preview,
        }
        if self.fault:
            return ERROR, f"controller diverged: {self.fault}; valve command 0 V until ~/reset", values
        if rejects.persistent or (rejects.streak and rejects.last_reason == OBSERVER_FAULT):
            return ERROR, (f"inputs rejected ({rejects.streak} in a row, last: {rejects.last}); "
                           "valve command 0 V until valid inputs resume"), values
        if self._runout:
            return ERROR, f"{self._runout}; valve command 0 V until a covering preview arrives", values
        if frozen:
            return WARN, f"controller NN adaptation frozen: {freeze_reason}", values
        if values["robust_fallback"]:       # NN relearning on the fallback (controller.fallback_nn_relearn)
            return WARN, (f"controller on the robust fallback after {getattr(ctrl, 'fallback_reason', '')}; "
                          "NN adapting again"), values
        if any(new):
            return WARN, (f"last period: {new[0]} rejected, {new[1]} repeated, {new[2]} incomplete sample(s), "
                          f"{new[3]} answered 0 V for a reference preview that ran out"), values
        return OK, "ok", values
