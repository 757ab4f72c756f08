"""The driver's view of its peers: which loop input went missing, which reader is not matched yet,
and the realtime command reader.

The readers live on a private node of the driver's context that no executor spins (hidden name, no
global arguments: topics resolve with the driver's remappings first). The input readers are
keep-last-1 raw subscriptions taken only when a status is due, so they cost nothing per sample; the
command reader is polled by the sampling thread at each tick instead of delivered by the executor:
the command then needs only to reach the DDS reader before the deadline, not also to be scheduled
through the executor thread (one wake-up less on the critical path). The reader counts are DDS
matches (the graph cache lists a subscription before DDS matched it, and a volatile sample sent to
an unmatched reader is lost to it).
"""
from __future__ import annotations

import time
from collections.abc import Callable, Iterable

import rclpy
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from ..interfaces import COMMAND_TOPIC, ESTIMATE_TOPIC, REFERENCE_TOPIC, PreviewError, preview_span_ns
from . import codecs, conversions as conv
from .node_utils import COMMAND_QOS, take_all

__all__ = ["INPUT_PUBLISHERS", "Peers"]

INPUT_PUBLISHERS = {ESTIMATE_TOPIC: "rbf_observer", REFERENCE_TOPIC: "force_reference"}


class Peers:
    """``node``: the driver; ``monitor_inputs``: False under the loop manager (its nodes are stepped in
    the driver's thread, and a reader would cost a delivery per sample); ``poll_commands``: the
    realtime command reader ``commands`` (else None). :meth:`close` destroys the private node."""

    def __init__(self, node, monitor_inputs: bool, poll_commands: bool):
        self.node = node
        self.reader_node = reader_node = rclpy.create_node(
            f"_{node.get_name()}_commands", context=node.context, namespace=node.get_namespace(),
            use_global_arguments=False, enable_rosout=False, start_parameter_services=False)
        self.commands = None if not poll_commands else reader_node.create_subscription(
            JointState, node.resolve_topic_name(COMMAND_TOPIC), lambda msg: None, COMMAND_QOS, raw=True)
        self.inputs = {} if not monitor_inputs else {
            topic: [None, reader_node.create_subscription(ty, node.resolve_topic_name(topic), lambda msg: None,
                                                          COMMAND_QOS, raw=True)]
            for topic, ty in ((ESTIMATE_TOPIC, JointState), (REFERENCE_TOPIC, JointTrajectory))}

    def close(self) -> None:
        self.reader_node.destroy_node()

    def missing_inputs(self, newest_ns: int | None, stale_ns: int) -> str:
        """Which loop input stopped: each input's newest stamp (a preview's: its end) against the newest
        sample ``newest_ns``; behind by more than ``stale_ns`` or none received names the topic and its node."""
        if newest_ns is None or not self.inputs:
            return ""
        behind = []
        for topic, entry in self.inputs.items():
            for data, _info in take_all(entry[1]):
                try:                  # raw: a preview's end is a few struct reads, its deserialization ~2 ms
                    entry[0] = preview_span_ns(data)[1] if topic == REFERENCE_TOPIC else codecs.stamp_ns(data, topic)
                except (conv.BadMessage, PreviewError):
                    pass              # a malformed message says nothing about who is missing
            last = entry[0]
            name = self.node.resolve_topic_name(topic)     # as the graph names it (/lepex/..., /left/lepex/...)
            if last is None:
                behind.append(f"{name} ({INPUT_PUBLISHERS[topic]}): none received")
            elif newest_ns - last > stale_ns:
                behind.append(f"{name} ({INPUT_PUBLISHERS[topic]}): newest {1e-6 * (newest_ns - last):.1f} ms "
                              "behind the newest sample")
        if not behind:
            return f"{self.node.resolve_topic_name(COMMAND_TOPIC)} (force_controller): estimate and reference are current"
        return "; ".join(behind)

    def unmatched_readers(self, publishers: Iterable[tuple[str, object]], readers: int) -> list[str]:
        """``publishers`` ((key, publisher) pairs) still short of readers: ``measurement`` below
        ``readers``, any topic below the subscriptions the graph already lists for it."""
        short = []
        for key, pub in publishers:
            if key == "clock":
                continue
            want = self.node.count_subscribers(pub.topic_name)
            if key == "measurement":
                want = max(want, readers)
            if pub.get_subscription_count() < want:
                short.append(f"{pub.topic_name} {pub.get_subscription_count()}/{want}")
        return short

    def ready(self, publishers: Iterable[tuple[str, object]], readers: int, command_sub) -> bool:
        """Lockstep's first sample may go: every reader matched (the recorder's of sim_truth too) and
        ``command_sub`` has a writer (DDS matches)."""
        return not self.unmatched_readers(publishers, readers) and command_sub.get_publisher_count() > 0

    def wait_for_readers(self, publishers: Callable[[], list], readers: int, keep_waiting: Callable[[], bool],
                         give_up_s: float, poll_s: float, log=None) -> list[str]:
        """Block until every publisher is matched (:meth:`unmatched_readers`), ``keep_waiting()`` turns
        False or ``give_up_s`` passed; return what is still short (empty when all matched), a warning to
        ``log`` (a logger) if that is not empty."""
        give_up = time.monotonic() + give_up_s
        short: list[str] = []
        while keep_waiting():
            short = self.unmatched_readers(publishers(), readers)
            if not short or time.monotonic() > give_up:
                break
            time.sleep(poll_s)
        else:
            short = []
        if short and log is not None:
            log.warning(f"realtime: readers not matched after {give_up_s:g} s ({', '.join(short)}): sampling anyway")
        return short
