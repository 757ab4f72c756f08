"""bag_recorder: record chosen topics to a rosbag2 directory with MCAP storage (like
``ros2 bag record -s mcap``), readable by Foxglove, ``ros2 bag info``, rosbags and mcap.

Parameters:

* ``output_dir`` (string, required): the bag directory to create; an existing non-empty directory
  is refused.
* ``topics`` (string array): the topics to record (default: the loop topics and /diagnostics).
  Names resolve as the node's (relative ones in its namespace, remaps applied) and the bag holds the
  fully qualified names: the recorder of a stack in ``/left`` (``lepex run --namespace left``)
  records ``/left/lepex/...`` and the one global ``/diagnostics`` (every stack's statuses, each
  named after its stack: ``left/...``; docs/ros_interfaces.md "Namespaces").
* ``topic_types`` (string array, optional): ``"topic:pkg/msg/Type"`` entries, so a topic can be
  subscribed before its publisher exists; other topics get their type from the ROS graph, retried
  until they appear. Quote the entries on the command line (rcl's YAML parser rejects a plain
  ``a:b`` in a flow list): ``-p 'topic_types:=["/lepex/measurement:sensor_msgs/msg/JointState"]'``.

* ``rt_priority``, ``cpu_affinity``, ``nice`` (:func:`lepex_ros.ros.scheduling.declare_scheduling`;
  defaults 0, any CPU, **nice 19**): applied to the whole process at start-up (and once more 1 s
  later for threads created since); what the system granted is the diagnostics value
  ``scheduling``. The loop runs SCHED_FIFO 80/79/78; the recorder lags behind it and catches up,
  the loop never waits for it.

Each subscription is ``raw=True`` (the CDR bytes from the middleware go straight into the bag, no
deserialisation in the 1 kHz path), reliable, keep-last 1000. A message is stored as Jazzy's
rosbag2 stores it: MCAP ``publish_time`` = the send time (the DDS source timestamp), ``log_time`` =
the receive time: the DDS reception time on the system clock, or with ``use_sim_time`` the node
clock (/clock) when the message is taken.

Why the subscriptions are polled. rclpy 7.1.6's EventsExecutor cannot call a subscription
callback that takes the message info (``SystemError: null argument to internal routine``, raw or
not; checked here), and the message info is where the send time is. So the readers live on a
hidden node of the same context that no executor spins (as the driver's command reader), and a
timer of the recorder node (``POLL_PERIOD_S``) takes everything they hold, with its info, and
writes it in reception order. The reader keeps 1000 samples per topic, so a poll that comes late
(nice 19) loses nothing below ~1 s of backlog.

Keeping every sample at nice 19 (issue 11). Figures measured on this 2-core VM (rclpy 7.1.6,
rmw_fastrtps_cpp 8.4.3 / Fast DDS 2.14.5, shared-memory transport, raw 1 kHz feeds of the five
loop topics), with the subscription *callbacks* the recorder had until 2026-12-19 (the polled
readers since then take the same messages without an executor dispatch each; their cost is in
/diagnostics, ``cpu_per_message_us``):

* Executor: rclpy's EventsExecutor (:func:`~lepex_ros.ros.node_utils.make_executor`;
  ``LEPEX_EXECUTOR=single`` forces the SingleThreadedExecutor). With the SingleThreadedExecutor
  the recorder cost 356-532 us of process CPU per message and, fed 5 x 1 kHz, took only 74 % of
  the messages (it is saturated above ~2 topics x 1 kHz). With the EventsExecutor, same feed,
  120 s: 47 us (median; p10-p90 42-52) of executor-thread CPU per message (take + dispatch +
  callback + bag write), 66 us (60-75) for the whole process (Fast DDS's receive threads
  included), the callback alone 22-24 us; nothing lost. The recorder once lost messages on it
  (182 of 3000); re-measured, those were samples published before DDS had matched its readers
  (the driver now waits for them), lost with either executor.
* The callback: receive time from ``time.time_ns()`` (0.5 us; ``Clock.now()`` takes 19 us here)
  unless ``use_sim_time``; the bag writer appends the MCAP record itself (7-9 us instead of
  14-23 us, :mod:`lepex_ros.bag.writer`).
* Spinning: one ``spin_until_future_complete(stopped, timeout_sec=5)`` call, whose future the
  signal handler completes; the handler runs inside the next Python callback, so a stop takes
  effect within one tick timer period (0.25 s). Not ``spin_once`` in a loop: it returns after
  every event (~100 us per call here). Not many short ``spin_until_future_complete`` windows
  either: each call of this rclpy's EventsExecutor leaks ~24 B of Python and ~170-300 B of
  native memory (measured: 0.1 s windows grow an idle node's RSS by 107 KiB/min, 5 s windows
  by 8). :func:`drain` takes what DDS still holds after the stop in 10 ms windows (at most 1 s,
  once).
* Depth: the reader keeps the last 1000 samples per topic (1 s at 1 kHz: DDS's backlog while
  the executor catches up), and the publishers of the loop topics keep 1000 too
  (:func:`~lepex_ros.ros.node_utils.writer_qos`): a full KEEP_LAST writer history drops its
  oldest sample acknowledged or not, so the writer's depth, not the reader's, is what lets DDS
  repair what a stopped reader could not receive. A stopped recorder can hold what fits the
  shared-memory port (512 messages of all topics: ~100 ms at 5 kHz; measured, writers keeping 10
  lost nothing in 100 ms stopped, 18 per topic in 120 ms); beyond that, samples come back by repair
  from the writers' history. Measured (test_bag_recorder.py::
  test_recorder_stopped_mid_burst_loses_no_sample): SIGSTOPped for 250 samples of 5 topics at
  1 kHz, writers keeping 10 lost 148 of 850 per topic, keeping 1000 none; 600 ms stopped: none
  lost; 900 ms: 19 lost on one topic (the bound: ~1 s of samples). At nice 19 the recorder gets
  little CPU against *normal-priority* load: with two recorders and the feeder on these 2 cores
  (load average 3-9 from other work) it fell > 1 s behind and lost 5-25 %; alone beside the feeder
  it lost nothing.
* CPU per message in /diagnostics: ``cpu_per_message_us`` (executor thread),
  ``process_cpu_per_message_us`` (whole process), both over the last 1 s window, and
  ``callback_cpu_us``/``callback_cpu_max_us`` (thread CPU time of 1 callback in 16, since start;
  the max is a chunk completion, zstd of ~1 MiB and the metadata.yaml rewrite, 12-30 ms once a
  second). The per-callback clock is sampled because one ``thread_time_ns`` costs ~3 us here.
* Memory (RSS): flat once Fast DDS's histories have been through a first stall. Real growth found
  (and removed): (1) glibc's heap, fragmented by the ~1 MiB chunk buffers once its dynamic mmap
  threshold had risen: [heap] +4 MiB in 90 s, RSS +0.8-2 MiB/min; :func:`main` fixes the
  threshold (:func:`fix_malloc_mmap_threshold`); (2) mcap's list of chunk indexes, ~580 B of
  Python objects per chunk (one a second: ~35 KiB/min), kept serialised now (~130 B,
  :mod:`lepex_ros.bag.writer`); (3) per-window ``spin_until_future_complete`` calls (above).
  tracemalloc (60-96 s at 5 kHz) found no other Python growth: no per-message objects, counts
  dicts or statistics accumulate. A one-off plateau, not a slope: Fast DDS allocates reader
  history entries as it needs them, up to 1000 per topic, i.e. a step each time the recorder lags
  further than ever before (+3 MiB at a 1.2 s stall, measured); after a 1.5 s stop at the start
  the RSS over the next 100 s rose 22-50 KiB/min (fit after 20-30 s; [heap] constant), within the
  +-0.5 MiB the chunk buffers make it swing every second.

SIGINT and SIGTERM both stop the recorder and close the bag (exactly once); the bag path and the
per-topic counts are printed at exit. Crash robustness (kill -9) is described in
:mod:`lepex_ros.bag.writer`.

Recording faults (docs/safety.md, "Recording faults"). The control loop never depends on the
recorder: no loop node waits for it once running, so every recording fault ends the *recording*,
never the run.

* Unusable ``output_dir`` at start (cannot be created, not a directory, read-only, disk already
  full, not empty): the recorder refuses to start, exit code 2, and its log (stderr) says
  ``bag_recorder: error: ...`` naming the directory or file, the errno and its symbol (e.g.
  ``Not a directory (errno 20 ENOTDIR)``). ``lepex run`` then reports the node as exited early
  and stops the stack before the loop starts.
* A write failing mid-run (disk full ``ENOSPC``, quota, ``EIO``, read-only remount: any
  ``OSError`` on the MCAP file or metadata.yaml): the recorder **stops recording and stays
  alive**. The bag writer cuts the MCAP file back to its last completed chunk (at most about one
  second of data, the open chunk, is lost), closes it and rewrites metadata.yaml for what is on
  disk; the recorder then destroys its subscriptions (no more messages taken, no more writes),
  logs one ERROR naming the error and the file, and publishes ``ERROR`` on /diagnostics every
  second: message ``recording stopped: ...`` with ``errno``, ``error``, ``failed_path``,
  ``messages_on_disk`` among the values. At SIGINT/SIGTERM it exits with code 1 (0 otherwise), so
  a supervisor sees that the recording is incomplete. The part written reads like a crashed
  recording (``lepex analyze`` warns and reads it up to the cut; ``python -m lepex_ros.bag
  recover`` makes a complete bag of it).
* kill -9 of the recorder: the loop keeps running (the driver's watchdog and valve do not involve
  the recorder); the bag holds every completed chunk (see :mod:`lepex_ros.bag.writer`).
"""
from __future__ import annotations

import ctypes
import errno as errno_mod
import os
import signal
import sys
import time

import rclpy
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from ..core.params import ParameterError
from ..interfaces import RECORDED_TOPICS
from ..bag.writer import BagError, BagSummary, BagWriteError, BagWriter
from ..ros.gc_pauses import freeze_heap
from ..ros.node_utils import ERROR, OK, WARN, DiagnosticsPublisher, make_executor, take_all
from ..ros.node_utils import message_class as _message_class
from ..ros.scheduling import declare_scheduling

NODE_NAME = "bag_recorder"
DEFAULT_TOPICS = list(RECORDED_TOPICS)
# why 1000: the reader history holds what DDS has received (and acknowledged) but the executor has
# not taken yet; after a stall the backlog of each topic must fit (1 s at 1 kHz). The writers' depth
# is the other half (node_utils.LOOP_WRITER_QOS): it is what lets DDS repair what never arrived.
SUBSCRIPTION_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1000,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
DISCOVERY_PERIOD_S = 0.2     # graph polling for topics whose type or publishers are not known yet
TICK_PERIOD_S = 0.25         # completes chunks older than 1 s when messages stop arriving
WAITING_LOG_PERIOD_S = 5.0
SPIN_SAFETY_S = 5.0          # the main spin returns at a signal; at the latest after this
CALLBACK_SAMPLE_EVERY = 16   # thread CPU time of 1 poll in 16 (a clock read costs ~3 us here)
POLL_PERIOD_S = 0.002        # the readers are drained this often (1 kHz topics: ~2 messages each)


class RecorderError(RuntimeError):
    """Bad parameters or an unusable output directory (the text says which)."""


def message_class(type_name: str):
    """'pkg/msg/Type' -> the generated Python class; RecorderError when it is not installed."""
    try:
        return _message_class(type_name)
    except ImportError as exc:
        raise RecorderError(str(exc)) from exc


def qos_to_rosbag2(profile) -> dict:
    """An rclpy QoSProfile as rosbag2 (metadata version 9) writes an offered QoS profile."""
    def duration(d) -> dict:
        sec, nsec = divmod(int(d.nanoseconds), 1_000_000_000)
        return {"sec": sec, "nsec": nsec}

    return {
        "history": profile.history.name.lower(),
        "depth": int(profile.depth),
        "reliability": profile.reliability.name.lower(),
        "durability": profile.durability.name.lower(),
        "deadline": duration(profile.deadline),
        "lifespan": duration(profile.lifespan),
        "liveliness": profile.liveliness.name.lower(),
        "liveliness_lease_duration": duration(profile.liveliness_lease_duration),
        "avoid_ros_namespace_conventions": bool(profile.avoid_ros_namespace_conventions),
    }


def parse_topic_types(entries: list[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for entry in entries:
        topic, sep, type_name = entry.partition(":")
        topic, type_name = topic.strip(), type_name.strip()
        if not sep or not topic or not type_name:
            raise RecorderError(
                f"topic_types entry {entry!r} is not 'topic:pkg/msg/Type'")
        out[topic] = type_name
    return out


class BagRecorder(Node):
    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        # rt_priority / cpu_affinity / nice (default nice 19: the recorder lags and catches up, the
        # loop never waits for it); applied to this process now, text in diagnostics `scheduling`
        self.scheduling = declare_scheduling(self)
        output_dir = self.declare_parameter(
            "output_dir", "", ParameterDescriptor(
                type=ParameterType.PARAMETER_STRING, read_only=True,
                description="bag directory to create (required; must not exist or be empty)"),
        ).value
        topics = self.declare_parameter(
            "topics", DEFAULT_TOPICS, ParameterDescriptor(
                type=ParameterType.PARAMETER_STRING_ARRAY, read_only=True,
                description="topics to record"),
        ).value
        # Declared by type only: an empty-list default would make it a BYTE_ARRAY parameter.
        topic_types = self.declare_parameter(
            "topic_types", Parameter.Type.STRING_ARRAY, ParameterDescriptor(
                type=ParameterType.PARAMETER_STRING_ARRAY, read_only=True,
                description="optional 'topic:pkg/msg/Type' entries (subscribe before publishers)"),
        ).value or []
        if not output_dir:
            raise RecorderError("parameter output_dir is required (-p output_dir:=PATH)")
        topics = list(dict.fromkeys(self._resolve(t) for t in topics if t.strip()))
        if not topics:
            raise RecorderError("parameter topics is empty: nothing to record")
        known = {self._resolve(t): typ
                 for t, typ in parse_topic_types([e for e in topic_types if e.strip()]).items()}
        for topic in known:
            if topic not in topics:
                raise RecorderError(f"topic_types names {topic}, which is not in topics")
        for type_name in known.values():
            message_class(type_name)     # fail early on a type that is not installed

        self.bag = BagWriter(output_dir)      # BagError: exists and not empty, or not writable
        try:
            self._start(topics, known)
        except BaseException:
            self.bag.close()
            raise

    def _resolve(self, topic: str) -> str:
        """Fully qualified name as the graph reports it (relative names, ~, remapping)."""
        try:
            return self.resolve_topic_name(topic.strip())
        except Exception as exc:   # noqa: BLE001 - rclpy raises its RCLError / ValueError
            raise RecorderError(f"invalid topic name {topic!r}: {exc}") from exc

    def _start(self, topics: list[str], known: dict[str, str]) -> None:
        self._closed_summary: BagSummary | None = None
        self.write_error: BagWriteError | None = None
        self._clock_now = self.get_clock().now
        # Receive time: the node clock. Without use_sim_time that is the system clock, which
        # time.time_ns() reads in 0.5 us where Clock.now().nanoseconds takes 19 us (measured here).
        self._sim_time = bool(self.get_parameter("use_sim_time").value)
        self.add_post_set_parameters_callback(self._on_parameters_set)
        self._subscriptions_by_topic = {}
        # a node no executor spins: its readers are taken by _poll (module docstring, "Why ... polled")
        self._readers = rclpy.create_node(f"_{self.get_name()}_readers", context=self.context,
                                          namespace=self.get_namespace(), use_global_arguments=False,
                                          enable_rosout=False, start_parameter_services=False)
        self._types: dict[str, str] = {}
        self._waiting_type = [t for t in topics if t not in known]
        self._waiting_qos: set[str] = set()    # recorded, but no publisher QoS known yet
        self._unseen: set[str] = set()         # recorded, no message taken yet
        self._failed: list[str] = []
        self._last_waiting_log = time.monotonic()
        self._discovery_timer = self._tick_timer = None
        self.diagnostics: DiagnosticsPublisher | None = None
        for topic, type_name in known.items():
            self._record(topic, type_name)
        self._resolve_from_graph()
        if self.write_error is not None:     # the disk failed already: refuse to start
            raise self.write_error
        self._discovery_timer = self.create_timer(DISCOVERY_PERIOD_S, self._resolve_from_graph)
        self._tick_timer = self.create_timer(TICK_PERIOD_S, self._tick)
        self._poll_timer = self.create_timer(POLL_PERIOD_S, self._poll)
        self._batch: list = []
        self._last_counts: dict[str, int] = {}
        self._cpu = _CpuWindow()
        self._callback_cpu_ns = 0        # of the sampled callbacks
        self._callback_samples = 0
        self._callback_max_ns = 0
        self._callback_seq = 0
        self.diagnostics = DiagnosticsPublisher(self, self._diagnostics)
        self.get_logger().info(
            f"recording {len(topics)} topic(s) to {self.bag.path}: {', '.join(topics)}")

    def _on_parameters_set(self, params) -> None:
        for p in params:
            if p.name == "use_sim_time":
                self._sim_time = bool(p.value)

    # ----------------------------------------------------------------- topics

    def _publishers_qos(self, topic: str):
        infos = self.get_publishers_info_by_topic(topic)
        return [qos_to_rosbag2(i.qos_profile) for i in infos], infos

    def _record(self, topic: str, type_name: str, graph_hash: str | None = None) -> None:
        msg_class = message_class(type_name)
        profiles, infos = self._publishers_qos(topic)
        if graph_hash is None and infos:
            graph_hash = str(infos[0].topic_type_hash) or None
        if graph_hash and not graph_hash.startswith("RIHS"):
            graph_hash = None
        self.bag.add_topic(topic, type_name, offered_qos_profiles=profiles, type_hash=graph_hash)
        if not profiles:
            self._waiting_qos.add(topic)
        self._unseen.add(topic)
        self._types[topic] = type_name
        self._subscriptions_by_topic[topic] = self._readers.create_subscription(
            msg_class, topic, lambda msg: None, SUBSCRIPTION_QOS, raw=True)
        self.get_logger().debug(f"subscribed to {topic} [{type_name}]")

    def _resolve_from_graph(self) -> None:
        if self._waiting_type:
            graph = dict(self.get_topic_names_and_types())
            for topic in list(self._waiting_type):
                types = graph.get(topic)
                if not types:
                    continue
                if len(types) > 1:
                    self.get_logger().warning(
                        f"{topic} has several types {types}; recording {types[0]}")
                self._waiting_type.remove(topic)
                try:
                    self._record(topic, types[0])
                except BagWriteError as exc:
                    self._write_failed(exc)
                    return
                except (BagError, RecorderError) as exc:
                    self._failed.append(topic)
                    self.get_logger().error(f"not recording {topic}: {exc}")
        try:
            for topic in list(self._waiting_qos):
                self._update_qos(topic)
        except BagWriteError as exc:
            self._write_failed(exc)
            return
        if self._waiting_type:
            now = time.monotonic()
            if now - self._last_waiting_log >= WAITING_LOG_PERIOD_S:
                self._last_waiting_log = now
                self.get_logger().info(
                    f"waiting for topic(s) to appear: {', '.join(self._waiting_type)}")

    def _update_qos(self, topic: str) -> None:
        profiles, infos = self._publishers_qos(topic)
        if not profiles:
            return
        self._waiting_qos.discard(topic)
        self.bag.set_offered_qos_profiles(topic, profiles)
        graph_type = infos[0].topic_type
        if graph_type != self._types[topic]:
            self.get_logger().error(
                f"{topic}: publishers use {graph_type}, topic_types says "
                f"{self._types[topic]}; the bag holds {self._types[topic]}")

    # ----------------------------------------------------------------- hot path

    def _poll(self) -> None:
        """Take what every reader holds, with its info, and write it in reception order."""
        self._callback_seq += 1
        sampled = self._callback_seq % CALLBACK_SAMPLE_EVERY == 0
        if sampled:
            t0 = time.thread_time_ns()
        batch = self._batch
        for topic, sub in self._subscriptions_by_topic.items():
            for data, info in take_all(sub):
                batch.append((info.get("received_timestamp", 0), info.get("source_timestamp", 0), topic, data))
        if not batch:
            return
        batch.sort(key=_received)
        sim_now = self._clock_now().nanoseconds if self._sim_time else 0
        wall = time.time_ns()
        try:
            for received, sent, topic, data in batch:
                if self._unseen and topic in self._unseen:
                    # First message: its publisher exists, so its QoS can go into the MCAP channel,
                    # which the bag writer registers with this message.
                    self._unseen.discard(topic)
                    if topic in self._waiting_qos:
                        self._update_qos(topic)
                self.bag.write(topic, sim_now if self._sim_time else (received or wall), data, sent or None)
        except BagWriteError as exc:
            self._write_failed(exc)
        finally:
            batch.clear()
        if sampled:
            dt = time.thread_time_ns() - t0
            self._callback_cpu_ns += dt
            self._callback_samples += 1
            if dt > self._callback_max_ns:
                self._callback_max_ns = dt

    def _tick(self) -> None:
        try:
            self.bag.tick()
        except BagWriteError as exc:
            self._write_failed(exc)

    # ----------------------------------------------------------------- write failure

    def _write_failed(self, exc: BagWriteError) -> None:
        """The bag writer failed (it has already cut the file back to its last completed chunk and
        closed it): stop taking messages, say so once in the log and from now on in /diagnostics.
        The node stays up; nothing of the control loop waits for it."""
        if self.write_error is not None:
            return
        self.write_error = exc
        for sub in self._subscriptions_by_topic.values():
            self._readers.destroy_subscription(sub)
        self._subscriptions_by_topic.clear()
        for timer in (self._discovery_timer, self._tick_timer):
            if timer is not None:
                timer.cancel()
        lost = self.bag.message_count - self.bag.durable_message_count
        self.get_logger().error(
            f"recording stopped: {exc}. On disk: {self.bag.durable_message_count} messages in "
            f"{self.bag.mcap_path} (the open chunk, {lost} messages, is lost); no further messages are "
            "taken. The rest of the stack keeps running; restart the recorder with a new output_dir "
            "on a disk with space to record again.")
        if self.diagnostics is not None:
            self.diagnostics.publish()     # now, not at the next 1 Hz tick

    def _diagnostics(self):
        """1 Hz: bag path, per-topic counts and rates, topics still waiting for a type."""
        if self.write_error is not None:
            exc = self.write_error
            code = exc.errno
            return ERROR, f"recording stopped: {exc}", {
                "bag": str(self.bag.path), "error": str(exc.os_error.strerror or exc.os_error),
                "errno": f"{code} {errno_mod.errorcode.get(code, '?')}" if code is not None else "",
                "failed_path": str(exc.path),
                "messages_on_disk": self.bag.durable_message_count,
                **{f"count_{t}": c for t, c in self.bag.durable_counts.items()},
                "recording": "false"}
        counts = self.bag.counts
        rates = {f"rate_{t}": counts.get(t, 0) - self._last_counts.get(t, 0) for t in counts}
        self._last_counts = dict(counts)
        # DDS-matched writers per topic (the graph can list a writer this reader has not matched yet):
        # lepex run waits on these before the loop starts, so no topic goes unrecorded
        matched = {f"matched_{t}": sub.get_publisher_count() for t, sub in self._subscriptions_by_topic.items()}
        values = {"bag": str(self.bag.path), "messages": self.bag.message_count,
                  **{f"count_{t}": c for t, c in counts.items()}, **rates, **matched,
                  "waiting_topics": ",".join(self.waiting_topics), "recording": "true",
                  **self._cpu_values(), "scheduling": getattr(self, "scheduling_text", "")}
        if self.waiting_topics:
            return WARN, f"recording; waiting for {len(self.waiting_topics)} topic(s)", values
        return OK, "recording", values

    def _cpu_values(self) -> dict[str, str]:
        """CPU per message over the last diagnostics window (this runs on the executor thread):
        ``cpu_per_message_us`` the executor thread (take + dispatch + callback + bag write),
        ``process_cpu_per_message_us`` the whole process (DDS receive threads included),
        ``callback_cpu_us``/``callback_cpu_max_us`` the callback alone (1 in 16 sampled, since start)."""
        thread_s, process_s, messages = self._cpu.window(self.bag.message_count)

        def per(x: float) -> str:
            return f"{x * 1e6 / messages:.1f}" if messages else "nan"
        n = self._callback_samples
        return {"cpu_per_message_us": per(thread_s), "process_cpu_per_message_us": per(process_s),
                "callback_cpu_us": f"{self._callback_cpu_ns / n / 1e3:.1f}" if n else "nan",
                "callback_cpu_max_us": f"{self._callback_max_ns / 1e3:.1f}"}

    # ----------------------------------------------------------------- closing

    @property
    def waiting_topics(self) -> list[str]:
        """Topics never recorded: never appeared, or their type could not be recorded."""
        return list(self._waiting_type) + list(self._failed)

    def close(self) -> BagSummary:
        """Close the bag (once; later calls return the same summary)."""
        if self._closed_summary is None:
            self._poll()                     # what the readers still hold
            for sub in self._subscriptions_by_topic.values():
                self._readers.destroy_subscription(sub)
            self._subscriptions_by_topic.clear()
            self._readers.destroy_node()
            self._closed_summary = self.bag.close()
        return self._closed_summary


MALLOC_MMAP_THRESHOLD = 128 * 1024   # glibc's initial default, made fixed (see below)


def fix_malloc_mmap_threshold(nbytes: int = MALLOC_MMAP_THRESHOLD) -> bool:
    """``mallopt(M_MMAP_THRESHOLD, nbytes)``: allocations of ``nbytes`` and more get their own
    mapping, returned to the system when freed. glibc's default threshold is *dynamic*: once such a
    block is freed the threshold rises to its size (up to 32 MiB), so the ~1 MiB chunk buffers
    of the bag writer (the chunk being built, its copy, the zstd output, once per second) come
    from the main heap from then on, which fragments and only grows: measured here, the
    recorder's [heap] grew 16.8 -> 20.8 MiB in 90 s (RSS +2 MiB/min after warm-up) with the
    default and stayed at 17.2 MiB with the fixed threshold (RSS slope ~0), same feed, same run.
    A no-op returning False where there is no glibc ``mallopt`` or the environment already sets
    ``MALLOC_MMAP_THRESHOLD_``."""
    if "MALLOC_MMAP_THRESHOLD_" in os.environ:
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    m_mmap_threshold = -3        # <malloc.h>
    return bool(mallopt(ctypes.c_int(m_mmap_threshold), ctypes.c_int(int(nbytes))))


class _CpuWindow:
    """CPU time of the calling thread and of the process between two :meth:`window` calls."""

    def __init__(self) -> None:
        self._thread, self._process, self._messages = time.thread_time(), self._process_s(), 0

    @staticmethod
    def _process_s() -> float:
        t = os.times()
        return t.user + t.system

    def window(self, messages: int) -> tuple[float, float, int]:
        thread, process = time.thread_time(), self._process_s()
        out = (thread - self._thread, process - self._process, messages - self._messages)
        self._thread, self._process, self._messages = thread, process, messages
        return out


def format_summary(summary: BagSummary, never_seen: list[str]) -> str:
    lines = [f"{NODE_NAME}: bag {summary.path.resolve()}: {summary.message_count} messages "
             f"over {summary.duration_ns / 1e9:.3f} s"
             + (" (on disk; the recording stopped early)" if summary.error else "")]
    if summary.error:
        lines.append(f"  RECORDING FAILED: {summary.error}")
    width = max((len(t) for t in summary.counts), default=0)
    lines += [f"  {topic:<{width}}  {count}" for topic, count in summary.counts.items()]
    if never_seen:
        lines.append(f"  not recorded (never appeared or unusable type): {', '.join(never_seen)}")
    return "\n".join(lines)


def _received(item) -> int:
    return item[0]


def spin_window(executor, seconds: float) -> None:
    """Dispatch every event that arrives within ``seconds`` (a never-completed future: with the
    EventsExecutor one call dispatches a whole window, where ``spin_once`` returns after each
    event and costs ~100 us per call here; the SingleThreadedExecutor accepts the same call).
    For a bounded number of calls only (:func:`drain`): each call leaks ~200 B with rclpy 7.1.6's
    EventsExecutor, so the main loop waits on one future instead (see :func:`main`)."""
    executor.spin_until_future_complete(Future(), timeout_sec=seconds)


def drain(executor, node: BagRecorder, quiet_s: float = 0.05, max_s: float = 1.0) -> None:
    """After a stop request, take what the middleware already holds for us (messages acknowledged
    to the publishers but not yet taken), until nothing arrives for ``quiet_s`` (at most
    ``max_s``). Spins in windows of ``quiet_s / 5``, each dispatching all its events."""
    deadline = time.monotonic() + max_s
    count = node.bag.message_count
    quiet_since = time.monotonic()
    while rclpy.ok() and time.monotonic() < deadline:
        spin_window(executor, quiet_s / 5)
        now = time.monotonic()
        if node.bag.message_count != count:
            count, quiet_since = node.bag.message_count, now
        elif now - quiet_since >= quiet_s:
            return


def main(args: list[str] | None = None) -> int:
    stop: list[str] = []
    stopped = Future()       # completed by the first signal: ends the spin at once

    def on_signal(signum, _frame) -> None:
        # Only note the request (and complete the future the spin waits on: Python runs this
        # handler inside the next callback, at most a tick timer period, 0.25 s, after the
        # signal); the bag is closed from the main flow, so a second signal during close cannot
        # interrupt it.
        stop.append(signal.Signals(signum).name)
        if not stopped.done():
            stopped.set_result(stop[0])

    # Our own handlers, installed before anything can raise KeyboardInterrupt, and rclpy's
    # handlers disabled: its SIGINT handler would shut the context down under our feet
    # (ExternalShutdownException / KeyboardInterrupt from spin).
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    fix_malloc_mmap_threshold()     # a flat RSS (see there); this process only, not for in-process users
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:   # noqa: BLE001 - RCLError for malformed --ros-args
        print(f"{NODE_NAME}: error: {exc}", file=sys.stderr)
        return 2
    node = None
    try:
        try:
            node = BagRecorder()
        except (RecorderError, BagError, ParameterError) as exc:
            print(f"{NODE_NAME}: error: {exc}", file=sys.stderr)
            return 2
        # The EventsExecutor (make_executor; LEPEX_EXECUTOR=single forces the other): see the
        # module docstring, "Executor", for why and for the figures.
        freeze_heap()                # ros.gc_pauses: no full collection walks the start-up heap
        executor = make_executor()
        executor.add_node(node)
        try:
            while not stop and rclpy.ok():
                # One call per SPIN_SAFETY_S, not per window: each spin_until_future_complete
                # call of rclpy 7.1.6's EventsExecutor leaks ~24 B of Python and ~170-300 B of
                # native memory (measured here), i.e. ~3 KiB/s at 10 calls/s.
                executor.spin_until_future_complete(stopped, timeout_sec=SPIN_SAFETY_S)
            drain(executor, node)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            never_seen = node.waiting_topics
            summary = node.close()
            executor.shutdown(timeout_sec=1.0)
        node.get_logger().info(f"stopped ({stop[0] if stop else 'shutdown'})")
        if summary.error and node.write_error is None:    # the last chunk or the footer failed
            node.get_logger().error(f"closing the bag failed: {summary.error}")
        print(format_summary(summary, never_seen), flush=True)
        return 1 if summary.error else 0
    finally:
        if node is not None:
            node.close()           # no-op when already closed; closes after an unexpected error
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
