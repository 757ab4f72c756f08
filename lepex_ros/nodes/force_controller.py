"""``force_controller``: one /lepex/valve_command per (measurement, estimate, reference) of one stamp.

Wraps :class:`lepex_ros.core.loop.ForceLoop`. The three inputs of a sample arrive on three
topics in any order; they are matched by stamp in a small pool of preallocated slots. When a
slot holds all three, ``ForceLoop.compute`` gives the voltage for [t_k+1, t_k+2), published
stamped with the sample's stamp (so sample-to-command latency is readable from a bag). Then
that slot and every older pending one are released: a sample is answered once, in stamp order.

Rejected (counted in /diagnostics, never fed to the core):
- a message that fails its ``parse_*`` (wrong layout, non-finite value);
- a message whose stamp is not newer than the last answered sample (``stale``: duplicates, late
  arrivals). Stamps must increase over a run: restart this node with the driver.
At most :data:`PENDING_SAMPLES` incomplete samples are kept; the oldest is dropped
(``incomplete``) for a new one.

Parameters: the whole schema (``declare_schema``), ``scenario`` (default ``paper``: the model is
``get_scenario(scenario).model_params(plant)``) and ``controller_kind`` (``adaptive``, ``pid`` or
``literal``; the ROS name ``controller`` is taken by the schema group ``controller.*``: a params
file cannot hold both ``controller: pid`` and ``controller: {K1: ...}``). Any accepted change
rebuilds the ForceLoop (controller states and NN weights start afresh at the next sample).
"""
from __future__ import annotations

import time

from rclpy.node import Node
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from lepex_ros.core.loop import Estimate, ForceLoop, Measurement
from lepex_ros.core.scenarios import Scenario
from lepex_ros.ros.conversions import (BadMessage, fill_command, new_command_msg, parse_estimate,
                                       parse_measurement, parse_reference, stamp_to_ns)
from lepex_ros.ros.node_utils import (COMMAND_QOS, COMMAND_TOPIC, ESTIMATE_TOPIC, LOOP_QOS, MEASUREMENT_TOPIC,
                                      OK, REFERENCE_TOPIC, WARN, DiagnosticsPublisher, TimingStats,
                                      declare_checked_parameter, declare_scenario, run_node, stamp_sample)
from lepex_ros.ros.params import declare_schema

NODE_NAME = "force_controller"
CONTROLLER_KINDS = ("adaptive", "pid", "literal")   # lepex_ros.core.controllers.make_controller
PENDING_SAMPLES = 8

_MEAS, _EST, _REF = 1, 2, 4
_ALL = _MEAS | _EST | _REF


def _controller_kind(value: str) -> str:
    if value not in CONTROLLER_KINDS:
        raise ValueError(f"unknown controller kind {value!r}; allowed: {', '.join(CONTROLLER_KINDS)}")
    return value


class _Slot:
    """The inputs of one sample, filled in place as they arrive."""

    __slots__ = ("ns", "have", "meas", "est", "ref")

    def __init__(self):
        self.ns, self.have = 0, 0
        self.meas, self.est, self.ref = Measurement(), Estimate(), (0.0, 0.0, 0.0)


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
        self.params.on_change.append(lambda cfg, changes: self._build())
        self.rebuilds = -1
        self._build()

        self._free = [_Slot() for _ in range(PENDING_SAMPLES)]
        self._pending: dict[int, _Slot] = {}
        self.last_ns: int | None = None       # stamp of the last answered sample
        self.last_u_V = 0.0
        self.commands = 0
        self.rejected = {"measurement": 0, "estimate": 0, "reference": 0}
        self.last_rejection = ""
        self.stale = 0
        self.incomplete = 0
        self.timing = TimingStats()
        self._window = (0, 0, 0)

        self._cmd = new_command_msg()
        self._pub = self.create_publisher(JointState, COMMAND_TOPIC, COMMAND_QOS)
        self._subs = [
            self.create_subscription(JointState, MEASUREMENT_TOPIC, self._on_measurement, LOOP_QOS),
            self.create_subscription(JointState, ESTIMATE_TOPIC, self._on_estimate, LOOP_QOS),
            self.create_subscription(JointTrajectory, REFERENCE_TOPIC, self._on_reference, LOOP_QOS),
        ]
        self.diagnostics = DiagnosticsPublisher(self, self._diagnostics)

    # ------------------------------------------------------------ parameters
    def _set_scenario(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._build()

    def _set_kind(self, kind: str) -> None:
        self.kind = kind
        self._build()

    def _build(self) -> None:
        cfg = self.params.config
        self.period_s = cfg.loop.sample_period_s
        self.loop = ForceLoop(self.kind, self.scenario.model_params(cfg.plant), cfg)
        self.rebuilds += 1

    # ------------------------------------------------------------ matching by stamp
    def _slot(self, ns: int) -> _Slot | None:
        if self.last_ns is not None and ns <= self.last_ns:
            self.stale += 1
            return None
        slot = self._pending.get(ns)
        if slot is None:
            if not self._free:
                self._free.append(self._pending.pop(min(self._pending)))
                self.incomplete += 1
            slot = self._free.pop()
            slot.ns, slot.have = ns, 0
            self._pending[ns] = slot
        return slot

    def _reject(self, slot: _Slot, topic: str, exc: BadMessage) -> None:
        self.rejected[topic] += 1
        self.last_rejection = str(exc)
        if not slot.have:  # nothing else arrived for this stamp: give the slot back
            self._free.append(self._pending.pop(slot.ns))

    def _arrived(self, slot: _Slot, part: int) -> None:
        slot.have |= part
        if slot.have != _ALL:
            return
        t0 = time.perf_counter()
        u = self.loop.compute(slot.meas, slot.est, slot.ref)
        self._pub.publish(fill_command(self._cmd, u, slot.ns))
        self.timing.add(time.perf_counter() - t0)
        self.last_u_V = u
        self.commands += 1
        self.last_ns = ns = slot.ns
        if len(self._pending) > 1:
            for old in [k for k in self._pending if k < ns]:
                self._free.append(self._pending.pop(old))
                self.incomplete += 1
        self._free.append(self._pending.pop(ns))

    # ------------------------------------------------------------ callbacks
    def _on_measurement(self, msg: JointState) -> None:
        ns, sample, time_s = stamp_sample(msg.header.stamp, self.period_s)
        slot = self._slot(ns)
        if slot is None:
            return
        try:
            parse_measurement(msg, sample, time_s, slot.meas)
        except BadMessage as exc:
            self._reject(slot, "measurement", exc)
            return
        self._arrived(slot, _MEAS)

    def _on_estimate(self, msg: JointState) -> None:
        slot = self._slot(stamp_to_ns(msg.header.stamp))
        if slot is None:
            return
        try:
            parse_estimate(msg, slot.est)
        except BadMessage as exc:
            self._reject(slot, "estimate", exc)
            return
        self._arrived(slot, _EST)

    def _on_reference(self, msg: JointTrajectory) -> None:
        slot = self._slot(stamp_to_ns(msg.header.stamp))
        if slot is None:
            return
        try:
            slot.ref = parse_reference(msg)
        except BadMessage as exc:
            self._reject(slot, "reference", exc)
            return
        self._arrived(slot, _REF)

    # ------------------------------------------------------------ 1 Hz
    def _diagnostics(self):
        ctrl = self.loop.ctrl
        rejected = sum(self.rejected.values())
        window = (rejected, self.stale, self.incomplete)
        new = [now - before for now, before in zip(window, self._window)]
        self._window = window
        values = {
            "controller_kind": self.kind,
            "scenario": self.scenario.name,
            "commands": self.commands,
            "last_command_V": f"{self.last_u_V:.6g}",
            "rejected": rejected,
            **{f"rejected_{topic}": n for topic, n in self.rejected.items()},
            "last_rejection": self.last_rejection,
            "stale": self.stale,
            "incomplete": self.incomplete,
            "pending": len(self._pending),
            "nn_weight_norm": f"{ctrl.nn.weight_norm():.6g}" if hasattr(ctrl, "nn") else "n/a",
            "rebuilds": self.rebuilds,
            **self.timing.report(),
        }
        if any(new):
            return WARN, (f"last period: {new[0]} rejected, {new[1]} stale, {new[2]} incomplete sample(s)"), values
        return OK, "ok", values


def main(args=None) -> int:
    return run_node(ForceControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
