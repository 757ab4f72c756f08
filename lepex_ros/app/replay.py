"""``lepex replay``: publish a recorded bag onto its topics with the recorded timing, as ``ros2 bag play`` does.

```sh
lepex replay BAG [--rate R] [--min-interval S] [--loop] [--topics T ...] [--start S] [--clock [HZ]] [--domain-id N]
                 [--wait-for-subscribers N] [--wait-timeout S] [--delay S]
```

so that any node can be run live against recorded data (e.g. a new observer against a rig recording).

Reading
    ``BAG`` is a rosbag2 directory with MCAP storage (or a bare ``.mcap`` file). A complete bag is
    streamed with ``rosbags.rosbag2.Reader`` (in log-time order, nothing held in memory); a bag cut
    short by a crash (no footer, no metadata.yaml, or one rosbags refuses) is read with the tolerant
    :func:`lepex_ros.analysis.bagdata.scan_mcap` up to the cut, into memory, and a warning names the cut.
Timing
    Message i is published at ``wall0 + (log_i - log_start) / rate`` on ``time.monotonic`` (absolute
    deadlines: a late message is published at once and the ones after it keep their schedule, lateness
    never accumulates). ``log`` is the bag's log time (the recorder's receive time). ``--start S``
    skips the first S seconds of the bag (counted from the bag's first message on any topic).
    ``--loop`` replays the same span again and again (``--start`` applies to every pass).
    ``--min-interval S`` publishes no two messages closer than S: a burst of the recording (the
    recorder logs a drained backlog microseconds apart) is spread out and the rest of the schedule is
    shifted by what that cost (deadlines stay absolute, so lateness still does not accumulate).
Publishing
    The recorded CDR bytes go out as they are (``Publisher.publish(bytes)`` is rclpy's raw publish on
    a publisher created for the message class); nothing is deserialized. A topic whose type cannot be
    imported (``pkg.msg.Type``) is skipped with a warning naming topic and type.
QoS
    reliable, keep last 100 (the nodes subscribe reliable keep-last 10/1, docs/ros_interfaces.md; the
    deeper publisher history lets a subscriber that fell behind for a moment catch up), volatile,
    transient local only for a topic whose recorded publishers all offered transient local.
    ``/clock``: reliable, keep last 1 (compatible with rclpy's best-effort time-source subscription).
``--clock [HZ]``
    publishes ``rosgraph_msgs/Clock`` carrying the recorded log time: without HZ right before every
    message whose log time is later than the last clock published (the finest a sim-time node can
    see); with HZ at that frequency of bag time (``ros2 bag play --clock`` defaults to 40 Hz). A
    recorded ``/clock`` topic is then not replayed.
Start and stop
    ``--wait-for-subscribers N`` waits (at most ``--wait-timeout`` s) until the first replayed topic
    (the first of ``--topics``, else the first playable topic of the bag) has N matched subscriptions,
    then ``--delay`` more seconds (0.5 s when waiting for subscribers, so that the readers match the
    publisher too). At the end the replay waits (at most 2 s; 0.5 s after a signal) until every reliable
    subscriber has acknowledged the last messages, so that they are not lost with the publishers.
    SIGINT and SIGTERM stop the replay at once (between two messages) and the command exits 0 after
    printing its one-line summary: messages per topic, wall time, achieved rate, late messages.
Discovery
    ROS_DOMAIN_ID from ``--domain-id`` or the environment; ROS_AUTOMATIC_DISCOVERY_RANGE and
    RMW_IMPLEMENTATION from the environment (unlike ``lepex run``, nothing is forced: the replay is
    meant to reach whatever the user runs next to it).
"""
from __future__ import annotations

import argparse
import itertools
import math
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from ..analysis.bagdata import has_footer
from ..interfaces import CLOCK_TOPIC  # noqa: F401 (re-exported) absolute: rclpy's TimeSource reads /clock

__all__ = ["BagSource", "ReplayError", "register", "cmd_replay"]

# the bag's topics are replayed under their recorded, fully qualified names (a namespaced stack's
# /left/lepex/... stay there), as ros2 bag play does
QOS_DEPTH = 100
SLEEP_SLICE_S = 0.05          # the longest sleep between two checks of the stop flag
LATE_S = 1e-3                 # a message published this much after its deadline counts as late
WAIT_SETTLE_S = 0.5           # after the subscribers are matched (default --delay then)
ACK_TIMEOUT_S = 2.0           # at the end: wait this long for the subscribers to acknowledge the last messages
ACK_TIMEOUT_SIGNAL_S = 0.5    # ... after SIGINT/SIGTERM


class ReplayError(ValueError):
    """The bag cannot be replayed (the text says why); ``lepex`` prints it and exits 2."""


# --------------------------------------------------------------------------- reading the bag

@dataclass
class BagSource:
    """One bag to replay: topics, types, log-time span, and its messages in log-time order."""

    path: Path
    types: dict[str, str]                 # topic -> type (bag order)
    counts: dict[str, int]                # topic -> messages in the bag (as listed / read)
    start_ns: int                         # first log time (any topic)
    end_ns: int                           # last log time (any topic)
    complete: bool = True
    warnings: list[str] = field(default_factory=list)
    qos: dict[str, list[dict]] = field(default_factory=dict)   # recorded offered QoS profiles
    _memory: list[tuple[str, int, bytes]] | None = None          # tolerant path: every message

    @classmethod
    def open(cls, bag: str | Path) -> BagSource:
        bag = Path(bag)
        if not bag.exists():
            raise ReplayError(f"bag {bag} does not exist")
        meta = _metadata(bag) if bag.is_dir() else None
        files = _mcap_files(bag, meta)
        if meta is not None and all(has_footer(p) for p in files):
            try:
                return cls._open_rosbags(bag, meta)
            except Exception as exc:   # noqa: BLE001 - fall back to the tolerant stream reader
                warning = (f"bag {bag}: rosbags Reader failed ({type(exc).__name__}: {exc}); "
                           "read with the tolerant MCAP stream reader instead")
                src = cls._open_tolerant(bag, meta, files)
                src.warnings.insert(0, warning)
                return src
        return cls._open_tolerant(bag, meta, files)

    @classmethod
    def _open_rosbags(cls, bag: Path, meta: dict) -> BagSource:
        from rosbags.rosbag2 import Reader

        with Reader(bag) as reader:
            types: dict[str, str] = {}
            counts: dict[str, int] = {}
            for conn in reader.connections:
                types.setdefault(conn.topic, conn.msgtype)
                counts[conn.topic] = counts.get(conn.topic, 0) + conn.msgcount
            start, end = reader.start_time, reader.end_time
        if not sum(counts.values()):
            start = end = 0
        return cls(bag, types, counts, int(start), max(int(end) - 1, int(start)), True, [], _qos_profiles(meta))

    @classmethod
    def _open_tolerant(cls, bag: Path, meta: dict | None, files: list[Path]) -> BagSource:
        from ..analysis.bagdata import scan_mcap

        messages: list[tuple[str, int, bytes]] = []
        types: dict[str, str] = {}
        warnings: list[str] = []
        complete = True
        if meta is None and bag.is_dir():
            warnings.append(f"bag {bag}: no usable metadata.yaml; reading every *.mcap file in it")
        for path in files:
            scan = scan_mcap(path, lambda topic, log_ns, data: messages.append((topic, log_ns, data)))
            for topic, schema in scan.types.items():
                types.setdefault(topic, schema)
            if not scan.complete:
                if not scan.data_complete:
                    complete = False
                warnings.append(f"bag {bag}: {scan.describe()}")
        for entry in (meta or {}).get("topics_with_message_count") or []:
            try:
                tm = entry["topic_metadata"]
                types.setdefault(tm["name"], tm["type"])
            except (KeyError, TypeError):
                continue
        messages.sort(key=lambda m: m[1])        # stable: ties keep file order
        counts = {t: 0 for t in types}
        for topic, _, _ in messages:
            counts[topic] = counts.get(topic, 0) + 1
        start = messages[0][1] if messages else 0
        end = messages[-1][1] if messages else 0
        return cls(bag, types, counts, start, end, complete, warnings, _qos_profiles(meta or {}), messages)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    def messages(self, topics: set[str], start_ns: int | None = None) -> Iterator[tuple[str, int, bytes]]:
        """(topic, log_ns, cdr bytes) of the given topics at or after ``start_ns``, in log-time order."""
        start_ns = self.start_ns if start_ns is None else start_ns
        if self._memory is not None:
            for topic, log_ns, data in self._memory:
                if log_ns >= start_ns and topic in topics:
                    yield topic, log_ns, data
            return
        from rosbags.rosbag2 import Reader

        with Reader(self.path) as reader:
            conns = [c for c in reader.connections if c.topic in topics]
            if not conns:
                return
            for conn, log_ns, data in reader.messages(connections=conns, start=start_ns):
                yield conn.topic, log_ns, bytes(data)


def _metadata(bag: Path) -> dict | None:
    path = bag / "metadata.yaml"
    if not path.is_file():
        return None
    try:
        info = yaml.safe_load(path.read_text(encoding="utf-8"))["rosbag2_bagfile_information"]
        return info if isinstance(info, dict) else None
    except Exception:   # noqa: BLE001 - unreadable metadata: the tolerant reader does without
        return None


def _mcap_files(bag: Path, meta: dict | None) -> list[Path]:
    if bag.is_file():
        if bag.suffix != ".mcap":
            raise ReplayError(f"{bag}: expected a rosbag2 directory or an .mcap file")
        return [bag]
    files: list[Path] = []
    if meta is not None:
        storage = meta.get("storage_identifier", "mcap")
        if storage != "mcap":
            raise ReplayError(f"bag {bag}: storage {storage!r} is not supported (only mcap)")
        files = [bag / Path(p).name for p in meta.get("relative_file_paths") or []]
        files = [p for p in files if p.is_file()]
    files = files or sorted(bag.glob("*.mcap"))
    if not files:
        raise ReplayError(f"bag {bag}: no MCAP file found")
    return files


def _qos_profiles(meta: dict) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for entry in meta.get("topics_with_message_count") or []:
        try:
            tm = entry["topic_metadata"]
            profiles = tm.get("offered_qos_profiles") or []
            if isinstance(profiles, str):       # rosbag2 < v9 stored a YAML string
                profiles = yaml.safe_load(profiles) or []
            out[tm["name"]] = [p for p in profiles if isinstance(p, dict)]
        except (KeyError, TypeError, yaml.YAMLError):
            continue
    return out


# --------------------------------------------------------------------------- message classes

# --------------------------------------------------------------------------- the command

def register(subparsers) -> argparse.ArgumentParser:
    """Add ``lepex replay`` to ``lepex``'s subcommands."""
    p = subparsers.add_parser(
        "replay", help="publish a recorded bag onto its topics with the recorded timing (like ros2 bag play)",
        description="Publish a recorded bag (rosbag2 directory, MCAP) onto its topics with the recorded "
                    "timing (log times), scaled by --rate, so that nodes can run live against recorded data.")
    p.add_argument("bag", type=Path, metavar="BAG", help="rosbag2 directory (MCAP storage) or .mcap file")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (2 = twice as fast; default 1)")
    p.add_argument("--min-interval", type=float, default=0.0, metavar="S",
                   help="publish no two messages closer than S seconds: a burst of the recording (a recorder "
                        "that drained a backlog logs messages microseconds apart) is spread out and the schedule "
                        "after it shifted by what that cost (default 0: the recorded timing)")
    p.add_argument("--loop", action="store_true", help="replay again and again until SIGINT/SIGTERM")
    p.add_argument("--topics", nargs="+", metavar="T", default=None,
                   help="replay only these topics (default: every topic whose type is installed)")
    p.add_argument("--start", type=float, default=0.0, metavar="S",
                   help="skip the first S seconds of the bag (from its first message)")
    p.add_argument("--clock", type=float, nargs="?", const=0.0, default=None, metavar="HZ",
                   help="publish /clock (rosgraph_msgs/Clock) with the recorded log time: before every "
                        "message (no HZ, or 0) or at HZ of bag time")
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: the environment's)")
    p.add_argument("--wait-for-subscribers", type=int, default=0, metavar="N",
                   help="before starting, wait until the first replayed topic has N subscribers (default 0)")
    p.add_argument("--wait-timeout", type=float, default=60.0, metavar="S",
                   help="give up waiting for subscribers after S seconds (exit 1; default 60)")
    p.add_argument("--delay", type=float, default=None, metavar="S",
                   help="seconds to wait after start-up (and after the subscribers matched) before the "
                        f"first message (default {WAIT_SETTLE_S:g} with --wait-for-subscribers, else 0)")
    p.set_defaults(func=cmd_replay)
    return p


def _warn(text: str) -> None:
    print(f"lepex replay: warning: {text}", file=sys.stderr, flush=True)


def _check_args(args) -> None:
    if not (math.isfinite(args.rate) and args.rate > 0):
        raise ReplayError(f"--rate: got {args.rate}; allowed: finite number > 0")
    if not (math.isfinite(args.min_interval) and 0 <= args.min_interval <= 10.0):
        raise ReplayError(f"--min-interval: got {args.min_interval}; allowed: finite number in [0, 10] s")
    if not (math.isfinite(args.start) and args.start >= 0):
        raise ReplayError(f"--start: got {args.start}; allowed: finite number >= 0 s")
    if args.clock is not None and not (math.isfinite(args.clock) and args.clock >= 0):
        raise ReplayError(f"--clock: got {args.clock}; allowed: a frequency > 0 Hz, or no value (or 0): every message")
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        raise ReplayError(f"--domain-id: got {args.domain_id}; allowed: 0..232")
    if args.wait_for_subscribers < 0:
        raise ReplayError(f"--wait-for-subscribers: got {args.wait_for_subscribers}; allowed: >= 0")
    if args.delay is not None and not (math.isfinite(args.delay) and args.delay >= 0):
        raise ReplayError(f"--delay: got {args.delay}; allowed: finite number >= 0 s")


def _select(src: BagSource, wanted: list[str] | None, clock: bool) -> tuple[list[str], dict[str, object]]:
    """The topics to replay (in bag order, or --topics order) and their message classes."""
    if wanted is not None:
        if missing := [t for t in wanted if t not in src.types]:
            _warn(f"topic(s) not in bag {src.path}: {', '.join(missing)} "
                  f"(the bag has: {', '.join(src.types) or 'none'})")
        order = [t for t in dict.fromkeys(wanted) if t in src.types]
    else:
        order = list(src.types)
    classes: dict[str, object] = {}
    for topic in order:
        if clock and topic == CLOCK_TOPIC:
            _warn(f"the bag's own {CLOCK_TOPIC} is not replayed (--clock publishes it)")
            continue
        try:
            from ..ros.node_utils import message_class   # rclpy: only when replaying
            classes[topic] = message_class(src.types[topic])
        except ImportError as exc:
            _warn(f"skipping topic {topic}: {exc}")
    return [t for t in order if t in classes], classes


def cmd_replay(args: argparse.Namespace) -> int:
    _check_args(args)
    stop = {"signal": None}

    def on_signal(signum, frame):
        stop["signal"] = signum

    # from the start (reading a cut bag into memory takes a while): SIGINT/SIGTERM only set the flag
    old_handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        src = BagSource.open(args.bag)
        for w in src.warnings:
            _warn(w)
        topics, classes = _select(src, args.topics, args.clock is not None)
        if not topics:
            raise ReplayError(f"bag {args.bag}: nothing to replay (no selected topic with an installed type)")
        if stop["signal"] is not None:
            print(f"lepex replay: stopped by {signal.Signals(stop['signal']).name} before the start", flush=True)
            return 0
        return _play(args, src, topics, classes, stop)
    finally:
        for s, h in old_handlers.items():
            signal.signal(s, h)


def _play(args, src: BagSource, topics: list[str], classes: dict, stop: dict) -> int:
    import rclpy
    from builtin_interfaces.msg import Time
    from rclpy.context import Context
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    ctx = Context()
    rclpy.init(context=ctx, domain_id=args.domain_id, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = rclpy.create_node("lepex_replay", context=ctx, start_parameter_services=False)
        pubs = {}
        for topic in topics:
            profiles = src.qos.get(topic) or []
            transient = bool(profiles) and all(str(p.get("durability", "")).lower() == "transient_local"
                                               for p in profiles)
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=QOS_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE)
            pubs[topic] = node.create_publisher(classes[topic], topic, qos)
        clock_pub = clock_msg = None
        if args.clock is not None:
            from rosgraph_msgs.msg import Clock

            clock_pub = node.create_publisher(Clock, CLOCK_TOPIC, QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.VOLATILE))
            clock_msg = Clock(clock=Time())

        def sleep_until(deadline: float) -> bool:
            """Sleep to the absolute monotonic deadline in slices; False when a signal stopped us."""
            while stop["signal"] is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return True
                time.sleep(min(left, SLEEP_SLICE_S))
            return False

        # ---- start-up: subscribers, delay
        first = topics[0]
        if args.wait_for_subscribers > 0:
            need = args.wait_for_subscribers
            print(f"lepex replay: waiting for {need} subscriber(s) on {first}", flush=True)
            give_up = time.monotonic() + args.wait_timeout
            while pubs[first].get_subscription_count() < need:
                if stop["signal"] is not None:
                    break
                if time.monotonic() > give_up:
                    print(f"lepex replay: error: {first} has {pubs[first].get_subscription_count()} "
                          f"subscriber(s), waited {args.wait_timeout:g} s for {need}", file=sys.stderr)
                    return 1
                time.sleep(0.01)
        delay = args.delay if args.delay is not None else (WAIT_SETTLE_S if args.wait_for_subscribers > 0 else 0.0)
        if delay > 0:
            sleep_until(time.monotonic() + delay)

        start_ns = src.start_ns + int(round(args.start * 1e9))
        if start_ns > src.end_ns:
            _warn(f"--start {args.start:g} s is past the end of the bag ({src.duration_s:.3f} s): nothing to replay")
        wanted = set(topics)
        clock_period_ns = int(round(1e9 / args.clock)) if args.clock else 0
        counts = {t: 0 for t in topics}
        n_clock = late = passes = 0
        max_late = 0.0
        bag_span_ns = 0
        print(f"lepex replay: {src.path} ({src.duration_s:.3f} s), {len(topics)} topic(s), rate {args.rate:g}"
              f"{', from ' + format(args.start, 'g') + ' s' if args.start else ''}{', loop' if args.loop else ''}"
              f"{', /clock' if clock_pub else ''}", flush=True)
        wall0 = time.monotonic()
        while stop["signal"] is None:
            passes += 1
            stream = src.messages(wanted, start_ns)
            head = next(stream, None)          # open the bag and decompress the first chunk off the clock
            if head is None:
                break
            t0 = time.monotonic()
            last_clock_ns = None
            next_tick_ns = start_ns
            last_ns = None
            shift = 0.0                        # --min-interval: how far bursts pushed the schedule back (s)
            last_deadline = -math.inf
            for topic, log_ns, data in itertools.chain((head,), stream):
                if clock_pub is not None:
                    ticks = []
                    if clock_period_ns:
                        while next_tick_ns <= log_ns:
                            ticks.append(next_tick_ns)
                            next_tick_ns += clock_period_ns
                    elif last_clock_ns is None or log_ns > last_clock_ns:
                        ticks.append(log_ns)
                    for tick_ns in ticks:
                        if not sleep_until(t0 + (tick_ns - start_ns) / 1e9 / args.rate + shift):
                            break
                        clock_msg.clock.sec, clock_msg.clock.nanosec = divmod(tick_ns, 1_000_000_000)
                        clock_pub.publish(clock_msg)
                        last_clock_ns = tick_ns
                        n_clock += 1
                deadline = t0 + (log_ns - start_ns) / 1e9 / args.rate + shift
                if deadline < last_deadline + args.min_interval:
                    shift += last_deadline + args.min_interval - deadline
                    deadline = last_deadline + args.min_interval
                last_deadline = deadline
                if not sleep_until(deadline):
                    break
                pubs[topic].publish(data)
                lag = time.monotonic() - deadline
                if lag > LATE_S:
                    late += 1
                max_late = max(max_late, lag)
                counts[topic] += 1
                last_ns = log_ns
            if last_ns is not None:
                bag_span_ns += last_ns - start_ns
            if not args.loop:
                break
        wall = time.monotonic() - wall0
        # the last messages may still be on their way (reliable: until acknowledged); destroying the
        # publishers now would lose them, so wait for the acknowledgements, bounded
        from rclpy.duration import Duration

        give_up = time.monotonic() + (ACK_TIMEOUT_SIGNAL_S if stop["signal"] is not None else ACK_TIMEOUT_S)
        unacked = [t for t, pub in [*pubs.items(), *([(CLOCK_TOPIC, clock_pub)] if clock_pub else [])]
                   if not pub.wait_for_all_acked(Duration(nanoseconds=max(0, int((give_up - time.monotonic()) * 1e9))))]
        if unacked:
            _warn(f"not every subscriber acknowledged the last messages of {', '.join(unacked)} in time "
                  "(a slow or vanished subscriber?)")
        total = sum(counts.values())
        achieved = bag_span_ns / 1e9 / wall if wall > 0 and bag_span_ns else float("nan")
        per_topic = ", ".join(f"{t}={n}" for t, n in counts.items())
        clock_txt = f", /clock={n_clock}" if clock_pub is not None else ""
        why = f" (stopped by {signal.Signals(stop['signal']).name})" if stop["signal"] is not None else ""
        print(f"lepex replay: {total} messages ({per_topic}{clock_txt}) in {wall:.3f} s wall for "
              f"{bag_span_ns / 1e9:.3f} s of bag, {passes} pass(es): achieved rate {achieved:.3f} "
              f"(requested {args.rate:g}), {late} late > {LATE_S * 1e3:g} ms (max {max_late * 1e3:.2f} ms){why}",
              flush=True)
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)
