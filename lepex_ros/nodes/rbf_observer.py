"""``rbf_observer``: answers every /lepex/measurement with an /lepex/estimate at the same stamp.

Wraps :class:`lepex_ros.core.loop.Estimator` (the RBF-NN observer, eq. (8) + (11)). The sample
index and time of a measurement come from its stamp (t = stamp seconds, k = round(t / T)).

The node is a thin adapter: everything below but decoding, parsing (with the bounds), encoding and
publishing is done by the ROS-free :class:`lepex_ros.core.components.observer.ObserverComponent`
(stamp gate, reject counting and streak, restart, divergence latch, ``~/reset``, the status), which
``test/test_observer_component.py`` steps by hand.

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
fails the :class:`~lepex_ros.core.checks.StampGate` (``stamp_past``: older than the last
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

import threading
import time

from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from lepex_ros.core.components.observer import DIVERGENCE_SPECS, FAULT_FLAG, REPEAT, SAFETY_SPECS, ObserverComponent  # noqa: F401
from lepex_ros.core.loop import Estimator, Measurement
from lepex_ros.core.params import ParameterError
from lepex_ros.core.scenarios import Scenario
from lepex_ros.interfaces import ESTIMATE_NAMES, MEASUREMENT_NAMES
from lepex_ros.ros.codecs import JointStateCodec, encode_estimate, encode_estimate_invalid
from lepex_ros.core.checks import check_measurement, checked
from lepex_ros.ros.conversions import BadMessage, parse_measurement
from lepex_ros.ros.node_utils import (ESTIMATE_TOPIC, LOOP_QOS, LOOP_WRITER_QOS, MEASUREMENT_TOPIC, DiagnosticsPublisher,
                                      TimingStats, component_log, declare_node_parameters, declare_scenario, input_bounds,
                                      run_node)
from lepex_ros.ros.params import declare_schema

NODE_NAME = "rbf_observer"



class RbfObserverNode(Node):
    """``stepped``: built for the loop manager (``ros.loop_manager``): no subscription, :meth:`step` per
    sample; ``lock``: the lock the manager's tick holds (parameter changes, ``~/reset`` and diagnostics
    take it); ``outbox``: where :meth:`step` hands its estimates to be published."""

    def __init__(self, stepped: bool = False, lock=None, outbox=None, **node_kwargs):
        super().__init__(NODE_NAME, **node_kwargs)
        self._lock = lock if lock is not None else threading.RLock()
        self.stepped = stepped
        self.core = ObserverComponent(log=component_log(self))
        self.params = declare_schema(self)
        self.scenario = declare_scenario(self, self._set_scenario)
        self.safety = declare_node_parameters(self, SAFETY_SPECS, self._set_safety, check=self.core.check_safety)
        self.params.on_change.append(lambda cfg, changes: self._configure(rebuild=True))
        try:
            self._configure_now(rebuild=True)
        except ValueError as exc:
            raise ParameterError(f"{self.get_fully_qualified_name()} (start-up parameters)", "observer",
                                 "<schema, scenario and safety parameters>", "values the observer can use",
                                 str(exc)) from None

        self.timing = TimingStats()
        self._meas = Measurement()
        # raw CDR both ways (ros.codecs): ~45 us per message on the EventsExecutor instead of ~100 us
        self._meas_codec = JointStateCodec(MEASUREMENT_NAMES, "measurement")
        self._est_codec = JointStateCodec(ESTIMATE_NAMES, "estimate")
        self._msg = encode_estimate(self.core.estimator.est, 0, self._est_codec)   # the last published (re-sent on a repeat)
        self._pub = self.create_publisher(JointState, ESTIMATE_TOPIC, LOOP_WRITER_QOS)
        self._outbox = outbox
        self._sub = None if stepped else self.create_subscription(JointState, MEASUREMENT_TOPIC, self._on_measurement,
                                                                  LOOP_QOS, raw=True)
        self._reset_srv = self.create_service(Trigger, "~/reset", self._on_reset)
        self.diagnostics = DiagnosticsPublisher(self, self._diagnostics)

    @property
    def estimator(self) -> Estimator:
        return self.core.estimator

    # ------------------------------------------------------------ parameters
    def _set_scenario(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._configure(rebuild=True)

    def _set_safety(self, changes) -> None:
        self.safety.update(changes)
        self._configure(rebuild=None)     # the stamp, reject and divergence bounds; no rebuild

    def _configure_now(self, rebuild: bool | None) -> None:
        cfg = self.params.config
        self.core.configure(cfg, self.scenario, self.safety, rebuild=rebuild)
        self.bounds = input_bounds(cfg.plant, self.safety)

    def _configure(self, rebuild: bool | None) -> None:
        """After an accepted change (the value is stored): configure the component; if it cannot use
        the values it keeps the previous ones, which is logged."""
        try:
            with self._lock:
                self._configure_now(rebuild)
        except ValueError as exc:
            self.get_logger().error(f"parameter change not applied, the observer keeps its previous values: {exc}")

    # ------------------------------------------------------------ per sample
    def _on_measurement(self, data: bytes) -> None:
        t0 = time.perf_counter()
        core = self.core
        try:
            msg = self._meas_codec.decode(data)
        except BadMessage as exc:
            core.step(None, exc)
            return
        stamp = msg.header.stamp
        ns = stamp.sec * 1_000_000_000 + stamp.nanosec
        time_s = ns / 1e9
        try:
            m = parse_measurement(msg, round(time_s / core.period_s), time_s, self._meas, self.bounds)
        except BadMessage as exc:
            m = exc
        out = core.step(stamp, m)   # the stamp checks first: a bad stamp is rejected as such, a re-send repeated
        if out is None:
            return
        if out is REPEAT:
            self._pub.publish(self._msg)
            return
        if out is FAULT_FLAG:
            self._msg = encode_estimate_invalid(ns, self._est_codec)
            self._pub.publish(self._msg)
            return
        self._msg = encode_estimate(out, ns, self._est_codec)
        self._pub.publish(self._msg)
        self.timing.add(time.perf_counter() - t0)

    # ------------------------------------------------------------ stepped by the loop manager
    @property
    def loop_publisher(self):
        return self._pub

    def step(self, stamp_ns: int, m: Measurement):
        """The loop manager's call (its tick, the lock held): the measurement the driver just read,
        checked with this node's bounds as its topic callback checks a message, then the component.
        Returns the component's answer (an Estimate, ``FAULT_FLAG``, ``REPEAT`` or None: rejected);
        the estimate (or the fault flag) is queued for publishing at the stamp."""
        t0 = time.perf_counter()
        out = self.core.step(stamp_ns, checked(check_measurement, m, self.bounds))
        if out is None or out is REPEAT:
            return out
        if out is FAULT_FLAG:
            self._outbox.put(self._pub, encode_estimate_invalid(stamp_ns, self._est_codec))
            return out
        self._outbox.put(self._pub, encode_estimate(out, stamp_ns, self._est_codec))
        self.timing.add(time.perf_counter() - t0)
        return out

    def restart_stepped(self) -> None:
        """A new activation of the manager's driver: latches and stamps cleared, the observer rebuilt as
        at start-up (the next measurement initialises it, the spool at the scenario's holding opening)."""
        self.core.reset(keep_weights=False)
        self._configure_now(rebuild=True)

    # ------------------------------------------------------------ ~/reset
    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success = True
        with self._lock:
            response.message = self.core.reset(keep_weights=self.safety["keep_weights_on_reset"])   # logged by the core
        return response

    # ------------------------------------------------------------ 1 Hz
    def _diagnostics(self):
        with self._lock:
            level, message, values = self.core.status()
            values.update(self.timing.report())
        if self.stepped:
            values["stepped_by"] = "lepex_loop (loop manager: no subscription)"
        return level, message, values


def main(args=None) -> int:
    return run_node(RbfObserverNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
