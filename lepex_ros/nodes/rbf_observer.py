"""``rbf_observer``: answers every /lepex/measurement with an /lepex/estimate at the same stamp.

Wraps :class:`lepex_ros.core.loop.Estimator` (the RBF-NN observer, eq. (8) + (11)). The sample
index and time of a measurement come from its stamp (t = stamp seconds, k = round(t / T)).
A measurement that fails :func:`~lepex_ros.ros.conversions.parse_measurement` (wrong layout,
non-finite value) is rejected, counted in /diagnostics and not fed to the observer.

Parameters: the whole schema (``declare_schema``) plus ``scenario`` (default ``paper``; the
observer uses ``get_scenario(scenario).model_params(plant)``). Any accepted change rebuilds the
Estimator from the new values: the next measurement re-initialises the observer (its force
estimate from the measured force, its weights from the seed), as at start-up.
"""
from __future__ import annotations

import time

from rclpy.node import Node
from sensor_msgs.msg import JointState

from lepex_ros.core.loop import Estimator, Measurement
from lepex_ros.core.scenarios import Scenario
from lepex_ros.ros.conversions import BadMessage, fill_estimate, new_estimate_msg, parse_measurement
from lepex_ros.ros.node_utils import (ESTIMATE_TOPIC, LOOP_QOS, MEASUREMENT_TOPIC, OK, WARN,
                                      DiagnosticsPublisher, TimingStats, declare_scenario, run_node,
                                      stamp_sample)
from lepex_ros.ros.params import declare_schema

NODE_NAME = "rbf_observer"


class RbfObserverNode(Node):
    def __init__(self, **node_kwargs):
        super().__init__(NODE_NAME, **node_kwargs)
        self.params = declare_schema(self)
        self.scenario = declare_scenario(self, self._set_scenario)
        self.params.on_change.append(lambda cfg, changes: self._build())
        self.rebuilds = -1
        self._build()

        self.answered = 0
        self.rejected = 0
        self.last_rejection = ""
        self.timing = TimingStats()
        self._meas = Measurement()
        self._msg = new_estimate_msg()
        self._pub = self.create_publisher(JointState, ESTIMATE_TOPIC, LOOP_QOS)
        self._sub = self.create_subscription(JointState, MEASUREMENT_TOPIC, self._on_measurement, LOOP_QOS)
        self._window_rejected = 0
        self._last_ns = None
        self.repeated = 0
        self.diagnostics = DiagnosticsPublisher(self, self._diagnostics)

    # ------------------------------------------------------------ parameters
    def _set_scenario(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._build()

    def _build(self) -> None:
        cfg = self.params.config
        self._last_ns = None
        self.period_s = cfg.loop.sample_period_s
        self.estimator = Estimator(self.scenario.model_params(cfg.plant), cfg, self.scenario.initial_force_N)
        self.rebuilds += 1

    # ------------------------------------------------------------ per sample
    def _on_measurement(self, msg: JointState) -> None:
        t0 = time.perf_counter()
        ns, sample, time_s = stamp_sample(msg.header.stamp, self.period_s)
        if self._last_ns is not None and ns <= self._last_ns:
            # a lockstep resend (same stamp) is answered again without integrating the sample twice;
            # an older stamp is dropped
            self.repeated += 1
            if ns == self._last_ns:
                self._pub.publish(self._msg)
            return
        try:
            m = parse_measurement(msg, sample, time_s, self._meas)
        except BadMessage as exc:
            self.rejected += 1
            self.last_rejection = str(exc)
            return
        self._pub.publish(fill_estimate(self._msg, self.estimator.update(m), ns))
        self._last_ns = ns
        self.answered += 1
        self.timing.add(time.perf_counter() - t0)

    # ------------------------------------------------------------ 1 Hz
    def _diagnostics(self):
        est, obs = self.estimator.est, self.estimator.observer
        new_rejections = self.rejected - self._window_rejected
        self._window_rejected = self.rejected
        values = {
            "scenario": self.scenario.name,
            "answered": self.answered,
            "rejected": self.rejected,
            "repeated_or_old_stamps": self.repeated,
            "last_rejection": self.last_rejection,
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
        if new_rejections:
            return WARN, f"{new_rejections} measurement(s) rejected in the last period", values
        return OK, "ok", values


def main(args=None) -> int:
    return run_node(RbfObserverNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
