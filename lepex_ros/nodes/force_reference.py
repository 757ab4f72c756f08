"""``force_reference``: answers every /lepex/measurement with a /lepex/reference at the same stamp.

The profile is sampled at t = (stamp - stamp of the first measurement this node saw), so a
lockstep run (stamps k T) samples it at k T and a realtime run (wall-clock stamps) starts it at
0. Only the stamp of a measurement is used, so every measurement is answered, whatever its
content (the observer and controller judge the content).

Parameters:
- ``reference`` (string, default ``sine``: the paper's 200 sin(3 pi t) N): the profile in the CLI
  form ``KIND:key=value,...`` (:func:`lepex_ros.core.references.parse_reference_spec`).
  ``set_parameters`` switches the profile at the next measurement, on the same time base; a bad
  spec is refused with the parser's message (kinds and keys) and the old profile kept.
- the whole schema (``declare_schema``), of which only ``loop.sample_period_s`` is used (the gap
  count in diagnostics).
"""
from __future__ import annotations

from rclpy.node import Node
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from lepex_ros.core.references import Reference, describe_reference_kinds, format_reference_spec, parse_reference_spec
from lepex_ros.ros.conversions import fill_reference, new_reference_msg, stamp_to_ns
from lepex_ros.ros.node_utils import (LOOP_QOS, MEASUREMENT_TOPIC, OK, REFERENCE_TOPIC, WARN,
                                      DiagnosticsPublisher, declare_checked_parameter, run_node)
from lepex_ros.ros.params import declare_schema

NODE_NAME = "force_reference"


class ForceReferenceNode(Node):
    def __init__(self, **node_kwargs):
        super().__init__(NODE_NAME, **node_kwargs)
        # All groups, although only loop.sample_period_s is read: cross-group constraints (e.g.
        # loop.plant_substeps against the plant's leakage pole) are then checked against the rig's
        # own plant, not the schema defaults, exactly as in the other nodes.
        self.params = declare_schema(self)
        self.reference: Reference = declare_checked_parameter(
            self, "reference", "sine",
            "force reference profile KIND:key=value,... (list items separated by '|'); a change switches "
            "the profile at the next measurement, keeping the time base", parse_reference_spec,
            self._set_reference, allowed=describe_reference_kinds())
        self.switches = 0
        self.answered = 0
        self.t0_ns: int | None = None
        self.last_ns = 0
        self._missing = 0
        self._msg = new_reference_msg()
        self._pub = self.create_publisher(JointTrajectory, REFERENCE_TOPIC, LOOP_QOS)
        self._sub = self.create_subscription(JointState, MEASUREMENT_TOPIC, self._on_measurement, LOOP_QOS)
        self.diagnostics = DiagnosticsPublisher(self, self._diagnostics)

    def _set_reference(self, reference: Reference) -> None:
        self.reference = reference
        self.switches += 1

    def _on_measurement(self, msg: JointState) -> None:
        ns = stamp_to_ns(msg.header.stamp)
        if self.t0_ns is None:
            self.t0_ns = ns
        self._pub.publish(fill_reference(self._msg, self.reference.sample((ns - self.t0_ns) / 1e9), ns))
        self.answered += 1
        self.last_ns = ns

    def _diagnostics(self):
        values = {"reference": format_reference_spec(self.reference), "answered": self.answered,
                  "switches": self.switches}
        if self.t0_ns is None:
            return OK, "waiting for the first measurement", values
        elapsed_s = (self.last_ns - self.t0_ns) / 1e9
        # samples since the first one that got no measurement (gaps in the stream, or duplicates if < 0)
        missing = round(elapsed_s / self.params.config.loop.sample_period_s) + 1 - self.answered
        new_missing, self._missing = missing - self._missing, missing
        values.update(profile_time_s=f"{elapsed_s:.6f}", missing_samples=missing)
        if new_missing > 0:
            return WARN, f"{new_missing} sample(s) missing from the measurement stream in the last period", values
        return OK, "ok", values


def main(args=None) -> int:
    return run_node(ForceReferenceNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
