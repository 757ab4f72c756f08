"""``rbf_observer``: answers every /lepex/measurement with an /lepex/estimate at the same stamp.

Wraps :class:`lepex_ros.core.loop.Estimator` (the RBF-NN observer, eq. (8) + (11)). The sample
index and time of a measurement come from its stamp (t = stamp seconds, k = round(t / T)).

Parameters: the whole schema (``declare_schema``) plus ``scenario`` (default ``paper``; the
observer uses ``get_scenario(scenario).model_params(plant)``). Any accepted change of these
rebuilds the Estimator from the new values: the next measurement re-initialises the observer (its
force estimate from the measured force, its weights from the seed), as at start-up. The fault
handling parameters below take effect at once without a rebuild.

Bad input (rejected, counted, never fed to the observer; no estimate is published for it)
-------------------------------------------------------------------------------------------
A measurement is rejected when :func:`~lepex_ros.ros.conversions.parse_measurement` with the
plausibility bounds (:func:`~lepex_ros.ros.node_utils.input_bounds` of the schema's ``plant`` and
the ``input_check.*`` parameters) fails: wrong names or sizes (``layout``), a NaN/inf
(``non_finite``), a value beyond the bounds (``out_of_range``: e.g. |F_L| > 3 A1 p_s, a pressure
outside [-1 MPa, 2 p_s], |phi| > joint limit + 0.2 rad, |u| > the valve limit), or when its stamp
fails the :class:`~lepex_ros.ros.node_utils.StampGate` (``stamp_past``: older than the last
answered; ``stamp_future``: more than ``input_check.max_clock_lead_s`` ahead of the wall clock or
``input_check.max_stamp_jump_samples`` periods after the previous stamp). A measurement with the
stamp of the last answered one (a lockstep re-send) is answered again with the same estimate.
/diagnostics: ``rejected``, ``rejected_<reason>``, ``last_rejection`` (text),
``last_rejection_reason``, ``consecutive_rejects``; WARN for rejections in the last period, ERROR
while more than ``max_consecutive_rejects`` (default 3) in a row were rejected. The first valid
measurement after such a streak restarts the observer's state from that measurement (as at
start-up, except that the spool estimate is k_s u of the voltage the measurement reports held, the
value the spool settles to; the NN weights are kept: the input was at fault, not the learning),
because the samples missed cannot be integrated.

Divergence (latched fault, cleared only by ``~/reset``)
-------------------------------------------------------
After every update :meth:`~lepex_ros.core.observer.RbfObserver.divergence` checks: a non-finite
state, |innovation| > ``divergence.max_innovation_N`` (default 2000 N, above the paper rig's stall
force A1 p_s = 1788 N: a prediction off by more than the actuator's whole range), |force residual|
> ``divergence.max_residual_force_N_s`` (default 1e8 N/s, ~6x eq. (1)'s fastest dF_L/dt on the
paper rig), weight norm > ``divergence.max_weight_norm`` (default 1000). On a fault the node logs
an error, reports ERROR on /diagnostics (``divergence_fault`` names it) and from that sample on
publishes, for every valid measurement, the *fault flag* instead of an estimate: an estimate at the
measurement's stamp whose values are all NaN (:func:`~lepex_ros.ros.conversions.fill_estimate_invalid`).
The controller recognises the flag (reason ``observer_fault``) and answers that sample with 0 V:
it never commands from a diverged observer, and the lockstep loop goes on with the valve safe
(stopping the estimates instead would stall it).

``~/reset`` (std_srvs/Trigger): clears the latched fault and the reject streak, forgets the stamps
(a restarted driver's may start again at 0) and restarts the Estimator: the next measurement
re-initialises it (force from the measurement, spool k_s u of the held voltage), with the seeded
initial weights, or with the current ones if
``keep_weights_on_reset`` (default false) and they are finite and within the bound (otherwise the
response says the seeded ones were used).
"""
from __future__ import annotations

import time

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from lepex_ros.core.loop import Estimator, Measurement
from lepex_ros.core.scenarios import Scenario
from lepex_ros.interfaces import ESTIMATE_NAMES, MEASUREMENT_NAMES
from lepex_ros.ros.codecs import JointStateCodec, encode_estimate, encode_estimate_invalid
from lepex_ros.ros.conversions import BadMessage, parse_measurement
from lepex_ros.ros.node_utils import (ERROR, ESTIMATE_TOPIC, INPUT_CHECK_SPECS, KEEP_WEIGHTS_SPEC, LOOP_QOS, LOOP_WRITER_QOS,
                                      MAX_REJECTS_SPEC, MEASUREMENT_TOPIC, OK, WARN, DiagnosticsPublisher,
                                      RejectStats, TimingStats, declare_node_parameters, declare_scenario,
                                      input_bounds, node_spec, run_node, stamp_gate)
from lepex_ros.ros.params import declare_schema

NODE_NAME = "rbf_observer"

DIVERGENCE_SPECS = (
    node_spec("divergence.max_innovation_N", 2000.0, "N", 0.0, 1e9,
              "observer fault when |innovation| exceeds this", lo_open=True),
    node_spec("divergence.max_residual_force_N_s", 1e8, "N/s", 0.0, 1e15,
              "observer fault when |force residual (NN term + disturbance state)| exceeds this", lo_open=True),
    node_spec("divergence.max_weight_norm", 1000.0, "", 0.0, 1e12,
              "observer fault when the NN weight norm exceeds this", lo_open=True),
)
SAFETY_SPECS = (MAX_REJECTS_SPEC, KEEP_WEIGHTS_SPEC) + INPUT_CHECK_SPECS + DIVERGENCE_SPECS


class RbfObserverNode(Node):
    def __init__(self, **node_kwargs):
        super().__init__(NODE_NAME, **node_kwargs)
        self.params = declare_schema(self)
        self.scenario = declare_scenario(self, self._set_scenario)
        self.safety = declare_node_parameters(self, SAFETY_SPECS, self._set_safety)
        self.params.on_change.append(lambda cfg, changes: self._build())
        self.rebuilds = -1
        self.rejects = RejectStats(self.safety["max_consecutive_rejects"])
        self._restore_W = None
        self.fault = ""              # latched divergence fault ('' = none)
        self.faults = 0
        self.flagged = 0             # fault flags published
        self.resets = 0
        self.restarts = 0            # observer restarts after a reject streak
        self._build()

        self.answered = 0
        self.timing = TimingStats()
        self._meas = Measurement()
        # raw CDR both ways (ros.codecs): ~45 us per message on the EventsExecutor instead of ~100 us
        self._meas_codec = JointStateCodec(MEASUREMENT_NAMES, "measurement")
        self._est_codec = JointStateCodec(ESTIMATE_NAMES, "estimate")
        self._msg = encode_estimate(self.estimator.est, 0, self._est_codec)   # the last published (re-sent on a repeat)
        self._pub = self.create_publisher(JointState, ESTIMATE_TOPIC, LOOP_WRITER_QOS)
        self._sub = self.create_subscription(JointState, MEASUREMENT_TOPIC, self._on_measurement, LOOP_QOS,
                                             raw=True)
        self._reset_srv = self.create_service(Trigger, "~/reset", self._on_reset)
        self.repeated = 0
        self.diagnostics = DiagnosticsPublisher(self, self._diagnostics)

    # ------------------------------------------------------------ parameters
    def _set_scenario(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._build()

    def _set_safety(self, changes) -> None:
        self.safety.update(changes)
        self.rejects.limit = self.safety["max_consecutive_rejects"]
        self._apply_safety()

    def _apply_safety(self) -> None:
        cfg, s = self.params.config, self.safety
        self.bounds = input_bounds(cfg.plant, s)
        self.gate = stamp_gate(s, cfg.loop.sample_period_s, keep=getattr(self, "gate", None))
        self._limits = (s["divergence.max_innovation_N"], s["divergence.max_residual_force_N_s"],
                        s["divergence.max_weight_norm"])

    def _build(self) -> None:
        cfg = self.params.config
        self.period_s = cfg.loop.sample_period_s
        self._apply_safety()
        self.gate.reset()
        self._make_estimator()
        self.rebuilds += 1

    def _make_estimator(self) -> None:
        cfg = self.params.config
        self.estimator = Estimator(self.scenario.model_params(cfg.plant), cfg, self.scenario.initial_force_N)
        self._restore_W = None
        self._restarting = False

    def _restarted(self, m: Measurement, est) -> None:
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

    # ------------------------------------------------------------ per sample
    def _reject(self, exc: BadMessage) -> None:
        if self.rejects.reject(exc) and self.rejects.streak == self.rejects.limit + 1:
            self.get_logger().error(f"{self.rejects.streak} measurements rejected in a row (last: {exc}); "
                                    "no estimates until valid ones resume")

    def _on_measurement(self, data: bytes) -> None:
        t0 = time.perf_counter()
        gate = self.gate
        try:
            msg = self._meas_codec.decode(data)
            ns = gate.check(msg.header.stamp)
        except BadMessage as exc:
            self._reject(exc)
            return
        if ns == gate.last_ns:
            # a lockstep re-send (same stamp) is answered again without integrating the sample twice
            self.repeated += 1
            self._pub.publish(self._msg)
            return
        time_s = ns / 1e9
        try:
            m = parse_measurement(msg, round(time_s / self.period_s), time_s, self._meas, self.bounds)
        except BadMessage as exc:
            self._reject(exc)
            return
        gate.accept(ns)
        if self.rejects.streak:
            if self.rejects.persistent:   # samples were missed: start again from this measurement
                self._restart(keep_weights=True)
                self.restarts += 1
            self.rejects.accepted()
        if self.fault:
            self._flag(ns)
            return
        est = self.estimator.update(m)
        if self._restarting:
            self._restarted(m, est)
        fault = self.estimator.observer.divergence(*self._limits)
        if fault:
            self.fault = fault
            self.faults += 1
            self.get_logger().error(f"observer diverged at stamp {ns} ns: {fault}; estimates flagged invalid "
                                    "until ~/reset")
            self._flag(ns)
            return
        self._msg = encode_estimate(est, ns, self._est_codec)
        self._pub.publish(self._msg)
        self.answered += 1
        self.timing.add(time.perf_counter() - t0)

    def _flag(self, ns: int) -> None:
        self._msg = encode_estimate_invalid(ns, self._est_codec)
        self._pub.publish(self._msg)
        self.flagged += 1

    def _restart(self, keep_weights: bool) -> str:
        """Re-initialise the observer at the next measurement; returns what happened to the weights."""
        W = self.estimator.observer.W.copy()
        self._make_estimator()
        self._restarting = True
        if not keep_weights:
            return "seeded initial weights"
        norm = float(np.linalg.norm(W))
        if not norm <= self._limits[2]:
            return f"seeded initial weights (the current ones, norm {norm:.6g}, are beyond divergence.max_weight_norm)"
        self._restore_W = W
        return f"weights kept (norm {norm:.6g})"

    # ------------------------------------------------------------ ~/reset
    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        was = self.fault
        weights = self._restart(keep_weights=self.safety["keep_weights_on_reset"])
        self.fault = ""
        self.rejects.accepted()
        self.gate.reset()
        self.resets += 1
        response.success = True
        response.message = (f"observer reset ({f'fault cleared: {was}' if was else 'no fault latched'}); "
                            f"re-initialised at the next measurement with {weights}")
        self.get_logger().info(response.message)
        return response

    # ------------------------------------------------------------ 1 Hz
    def _diagnostics(self):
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
            **self.timing.report(),
        }
        if self.fault:
            return ERROR, f"observer diverged: {self.fault}; estimates flagged invalid until ~/reset", values
        if self.rejects.persistent:
            return ERROR, (f"{self.rejects.streak} measurements rejected in a row (last: {self.rejects.last}); "
                           "no estimates"), values
        if new_rejections:
            return WARN, f"{new_rejections} measurement(s) rejected in the last period", values
        return OK, "ok", values


def main(args=None) -> int:
    return run_node(RbfObserverNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
