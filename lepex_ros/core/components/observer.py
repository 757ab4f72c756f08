"""``ObserverComponent``: the ROS-free policy of the ``rbf_observer`` node, stepped by hand or by the node.

The node (:mod:`lepex_ros.nodes.rbf_observer`, whose docstring is the specification) decodes and
parses each /lepex/measurement and hands the component the result; the component does the rest:

- the stamp gate (:class:`~lepex_ros.core.checks.StampGate`: ``stamp_past``, ``stamp_future``,
  malformed stamps as ``layout``); a stamp equal to the last answered one is a lockstep re-send:
  :data:`REPEAT` (publish the last output again), nothing integrated;
- counting rejects by reason and the reject streak (:class:`~lepex_ros.core.checks.RejectStats`,
  ``max_consecutive_rejects``); the first valid measurement after a persistent streak restarts
  the observer from it (spool estimate k_s u of the held voltage, NN weights kept);
- the divergence latch: after each update :meth:`~lepex_ros.core.observer.RbfObserver.divergence`;
  from a fault on, :data:`FAULT_FLAG` (publish the all-NaN estimate) for every valid measurement
  until :meth:`~ObserverComponent.reset`;
- ``reset(keep_weights)`` with the weight-norm check, the rebuild on a parameter/scenario change
  (:meth:`~ObserverComponent.configure`) and the 1 Hz status (:meth:`~ObserverComponent.status`).

Usage (what the node does per sample)::

    core = ObserverComponent(log=lambda level, text: ...)
    core.configure(cfg, scenario, safety)         # ValueError: refuse the values, keep the old ones
    out = core.step(stamp, measurement_or_bad_message)
    if out is None: ...                           # rejected: publish nothing
    elif out is REPEAT: ...                       # publish the last output again
    elif out is FAULT_FLAG: ...                   # publish the fault flag at the stamp
    else: ...                                     # out is the Estimate (reused object) at the stamp

Events the node logs today are reported to ``log(level, text)`` (``level``: ``"info"`` or
``"error"``); without a ``log`` they collect in :attr:`ObserverComponent.events`.

Nothing here imports rclpy (and no wall clock is read but the stamp gate's lead check).
"""
from __future__ import annotations

import math
from collections import deque
from typing import Any, Callable, Mapping

import numpy as np

from ..checks import (COMMON_SAFETY_KEYS, INPUT_CHECK_SPECS, KEEP_WEIGHTS_SPEC, LAYOUT, MAX_REJECTS_SPEC, BadMessage,
                      RejectStats, StampGate, check_safety_values, is_number, node_spec, stamp_gate)
from ..loop import Estimate, Estimator, Measurement
from ..params import Config
from ..scenarios import Scenario

__all__ = ["ObserverComponent", "Output", "REPEAT", "FAULT_FLAG", "OK", "WARN", "ERROR", "SAFETY_KEYS", "SAFETY_SPECS",
           "DIVERGENCE_SPECS"]

# diagnostic_msgs/DiagnosticStatus levels (= lepex_ros.ros.node_utils.OK, WARN, ERROR)
OK, WARN, ERROR = 0, 1, 2


class Output:
    """What :meth:`ObserverComponent.step` asks the node to publish besides an Estimate or nothing."""

    __slots__ = ("name",)

    def __init__(self, name: str):
        self.name = name

    def __repr__(self) -> str:
        return self.name


REPEAT = Output("REPEAT")           # a re-sent stamp: publish the last output again
FAULT_FLAG = Output("FAULT_FLAG")   # the divergence latch: publish the all-NaN estimate at the stamp

# the node parameters the component reads (the node's SAFETY_SPECS; the other input_check.* keys
# are the plausibility bounds, which the node's parse applies)
# the node's fault-handling parameters (rbf_observer declares them; the offline re-run takes their defaults)
DIVERGENCE_SPECS = (
    node_spec("divergence.max_innovation_N", 2000.0, "N", 0.0, 1e9,
              "observer fault when |innovation| exceeds this", lo_open=True),
    node_spec("divergence.max_residual_force_N_s", 1e8, "N/s", 0.0, 1e15,
              "observer fault when |force residual (NN term + disturbance state)| exceeds this", lo_open=True),
    node_spec("divergence.max_weight_norm", 1000.0, "", 0.0, 1e12,
              "observer fault when the NN weight norm exceeds this", lo_open=True),
)
SAFETY_SPECS = (MAX_REJECTS_SPEC, KEEP_WEIGHTS_SPEC) + INPUT_CHECK_SPECS + DIVERGENCE_SPECS

SAFETY_KEYS = COMMON_SAFETY_KEYS + ("divergence.max_innovation_N", "divergence.max_residual_force_N_s",
                                    "divergence.max_weight_norm")
_DIVERGENCE_KEYS = SAFETY_KEYS[4:]


_number = is_number


class ObserverComponent:
    """The observer node's policy around :class:`~lepex_ros.core.loop.Estimator` (module docstring).

    Attributes read by the node and tests: ``estimator`` (the current Estimator; a restart or a
    rebuild replaces it), ``cfg``, ``scenario``, ``period_s``, ``gate``, ``rejects``, ``fault``
    (the latched divergence fault, ``''`` for none), the counters ``answered``, ``repeated``,
    ``flagged``, ``faults``, ``restarts``, ``resets``, ``rebuilds`` (0 after the first
    :meth:`configure`).
    """

    def __init__(self, log: Callable[[str, str], None] | None = None):
        self.events: deque[tuple[str, str]] = deque(maxlen=1000)
        self._log = log if log is not None else (lambda level, text: self.events.append((level, text)))
        self.cfg: Config | None = None
        self.scenario: Scenario | None = None
        self.safety: dict[str, Any] = {}
        self.estimator: Estimator | None = None
        self.period_s = math.nan
        self.gate: StampGate | None = None
        self.rejects = RejectStats(0)
        self._limits = (math.inf, math.inf, math.inf)
        self._restore_W: np.ndarray | None = None
        self._restarting = False
        self.fault = ""              # latched divergence fault ('' = none)
        self.faults = 0
        self.flagged = 0             # fault flags asked for
        self.resets = 0
        self.restarts = 0            # observer restarts after a reject streak
        self.rebuilds = -1
        self.answered = 0
        self.repeated = 0

    # ------------------------------------------------------------ configuration
    @staticmethod
    def check_safety(safety: Mapping[str, Any]) -> dict[str, Any]:
        """The values of :data:`SAFETY_KEYS` in ``safety`` if the component can use them, else ValueError."""
        return check_safety_values(safety, SAFETY_KEYS, "observer")

    def configure(self, cfg: Config, scenario: Scenario, safety: Mapping[str, Any],
                  rebuild: bool | None = None) -> None:
        """(Re)build from the schema config, the scenario and the node's safety parameters.

        ``rebuild`` (default: when ``cfg`` or ``scenario`` is not the object configured last, and
        at the first call): a new Estimator from ``scenario.model_params(cfg.plant)``, so the next
        measurement re-initialises the observer (force from the measurement, weights from the
        seed) as at start-up, and the stamps are forgotten. Without a rebuild only the safety
        values change: reject limit, stamp bounds (the stamp history is kept), divergence bounds.
        A latched fault and a reject streak survive both (``reset`` clears them).

        Raises ValueError (and changes nothing) for values it cannot use.
        """
        s = self.check_safety(safety)
        if self.estimator is None:
            rebuild = True
        elif rebuild is None:
            rebuild = cfg is not self.cfg or scenario is not self.scenario
        period_s = cfg.loop.sample_period_s
        if not (_number(period_s) and math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"loop.sample_period_s: {period_s!r} is not a finite number > 0")
        estimator = self._new_estimator(cfg, scenario) if rebuild else self.estimator
        gate = stamp_gate(s, period_s, keep=None if rebuild else self.gate)
        # commit (nothing below raises)
        self.cfg, self.scenario, self.safety, self.period_s = cfg, scenario, s, period_s
        self.gate = gate
        self.rejects.limit = s["max_consecutive_rejects"]
        self._limits = tuple(float(s[k]) for k in _DIVERGENCE_KEYS)
        if rebuild:
            self._set_estimator(estimator)
            self.rebuilds += 1

    @staticmethod
    def _new_estimator(cfg: Config, scenario: Scenario) -> Estimator:
        try:
            est = Estimator(scenario.model_params(cfg.plant), cfg, scenario.initial_force_N,
                            valve_flow=scenario.model_valve_flow, precompute_designs=True)
        except (ArithmeticError, ValueError) as exc:     # numpy's LinAlgError is a ValueError
            raise ValueError(f"cannot build the observer from these values: {exc}") from None
        gains = est.observer.ld
        if not all(math.isfinite(g) for g in gains):
            raise ValueError(f"cannot build the observer from these values: its gains are not finite {gains}")
        for j, d in (est._designs.computed().items() if est._designs is not None else ()):
            if not all(math.isfinite(g) for g in d.ld):
                raise ValueError(f"cannot build the observer from these values: the gains of leakage design {j} "
                                 f"(factor {est._designs.factors[j]:g}) are not finite {d.ld}")
        return est

    def _set_estimator(self, estimator: Estimator) -> None:
        self.estimator = estimator
        self._restore_W = None
        self._restarting = False

    # ------------------------------------------------------------ per sample
    def step(self, stamp, item) -> Estimate | Output | None:
        """Handle one input sample; returns what to publish (module docstring). Never raises for bad input.

        ``stamp``: the message's header stamp (``.sec``, ``.nanosec``), an int in ns, or None when
        the message could not be decoded at all. ``item``: the parsed :class:`Measurement` (its
        sample index and time from the stamp) or the ``BadMessage`` the node's parse raised.
        """
        if stamp is None:                      # undecodable: nothing to judge but the error
            self._reject(item if isinstance(item, Exception) else BadMessage("measurement without a stamp", LAYOUT))
            return None
        gate = self.gate
        try:
            ns = gate.check_ns(stamp) if stamp.__class__ is int else gate.check(stamp)
        except BadMessage as exc:
            self._reject(exc)
            return None
        if ns == gate.last_ns:
            # a lockstep re-send (same stamp) is answered again without integrating the sample twice
            self.repeated += 1
            return REPEAT
        if not isinstance(item, Measurement):
            self._reject(item if isinstance(item, Exception) and hasattr(item, "reason")
                         else BadMessage(f"measurement: not a Measurement ({type(item).__name__})", LAYOUT))
            return None
        gate.accept(ns)
        rejects = self.rejects
        if rejects.streak:
            if rejects.persistent:   # samples were missed: start again from this measurement
                self._restart(keep_weights=True)
                self.restarts += 1
            rejects.accepted()
        if self.fault:
            self.flagged += 1
            return FAULT_FLAG
        estimator = self.estimator
        est = estimator.update(item)
        if self._restarting:
            self._restarted(item, est)
        fault = estimator.observer.divergence(*self._limits)
        if fault:
            self.fault = fault
            self.faults += 1
            self._log("error", f"observer diverged at stamp {ns} ns: {fault}; estimates flagged invalid "
                               "until ~/reset")
            self.flagged += 1
            return FAULT_FLAG
        self.answered += 1
        return est

    def _reject(self, exc) -> None:
        rejects = self.rejects
        if rejects.reject(exc) and rejects.streak == rejects.limit + 1:
            self._log("error", f"{rejects.streak} measurements rejected in a row (last: {exc}); "
                               "no estimates until valid ones resume")

    def _restarted(self, m: Measurement, est: Estimate) -> None:
        """After the update that re-initialised the observer on a restart (not at start-up): the
        spool estimate is the one the held voltage settles to (k_s u; at start-up that is the
        scenario's holding spool, which a loop that held another voltage has left), and kept
        weights are put back (the re-initialisation seeded them)."""
        obs = self.estimator.observer
        obs.spool_A = est.spool_A = obs.c.ks * m.valve_command_V
        if self._restore_W is not None:
            obs.W[:] = self._restore_W
            self._restore_W = None
        self._restarting = False

    def _restart(self, keep_weights: bool) -> str:
        """Re-initialise the observer at the next measurement; returns what happened to the weights."""
        W = self.estimator.observer.W.copy()
        self._set_estimator(self._new_estimator(self.cfg, self.scenario))
        self._restarting = True
        if not keep_weights:
            return "seeded initial weights"
        norm = float(np.linalg.norm(W))
        if not norm <= self._limits[2]:
            return f"seeded initial weights (the current ones, norm {norm:.6g}, are beyond divergence.max_weight_norm)"
        self._restore_W = W
        return f"weights kept (norm {norm:.6g})"

    # ------------------------------------------------------------ ~/reset
    def reset(self, keep_weights: bool | None = None) -> str:
        """Clear the latched fault and the reject streak, forget the stamps, restart the Estimator
        (re-initialised at the next measurement, spool k_s u of the held voltage) with the seeded
        initial weights, or the current ones if ``keep_weights`` (default: the configured
        ``keep_weights_on_reset``) and they are finite and within ``divergence.max_weight_norm``.
        Returns the ~/reset response message (also logged)."""
        if keep_weights is None:
            keep_weights = self.safety["keep_weights_on_reset"]
        was = self.fault
        weights = self._restart(keep_weights=keep_weights)
        self.fault = ""
        self.rejects.accepted()
        self.gate.reset()
        self.resets += 1
        message = (f"observer reset ({f'fault cleared: {was}' if was else 'no fault latched'}); "
                   f"re-initialised at the next measurement with {weights}")
        self._log("info", message)
        return message

    # ------------------------------------------------------------ 1 Hz
    def status(self) -> tuple[int, str, dict[str, Any]]:
        """``(level, message, values)`` for /diagnostics; starts a new reject window.

        The node appends its compute-time values (``compute_*``, measured around the whole
        callback) to ``values``."""
        est, obs = self.estimator.est, self.estimator.observer
        new_rejections = self.rejects.new_in_window()
        values = {
            "scenario": self.scenario.name,
            "answered": self.answered,
            **self.rejects.values(),
            "repeated_stamps": self.repeated,
            "divergence_fault": self.fault or "none",
            "divergence_faults": self.faults,
            "flagged_estimates": self.flagged,
            "restarts_after_rejects": self.restarts,
            "resets": self.resets,
            "last_sample": est.sample,
            "force_hat_N": f"{est.force_N:.6g}",
            "spool_hat_A": f"{est.spool_A:.6g}",
            "innovation_N": f"{est.innovation_N:.6g}",
            "residual_force_N_s": f"{est.residual_force_N_s:.6g}",
            "residual_spool_A_s": f"{est.residual_spool_A_s:.6g}",
            "observer_weight_norm": f"{obs.weight_norm():.6g}",
            "rebuilds": self.rebuilds,
        }
        if self.fault:
            return ERROR, f"observer diverged: {self.fault}; estimates flagged invalid until ~/reset", values
        if self.rejects.persistent:
            return ERROR, (f"{self.rejects.streak} measurements rejected in a row (last: {self.rejects.last}); "
                           "no estimates"), values
        if new_rejections:
            return WARN, f"{new_rejections} measurement(s) rejected in the last period", values
        return OK, "ok", values
