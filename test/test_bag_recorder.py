"""BagWriter (rosbag2 + MCAP) and the bag_recorder node, checked with the rosbags and mcap
readers."""
from __future__ import annotations

import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from lepex_ros.bag.writer import (
    DELIMITER,
    BagError,
    BagWriter,
    message_definition,
    read_mcap_messages_tolerant,
)

JS = "sensor_msgs/msg/JointState"
JT = "trajectory_msgs/msg/JointTrajectory"
BIN = Path(sys.executable).parent
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def joint_state(i: int) -> JointState:
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(i * 1_000_000, 1_000_000_000)
    msg.header.frame_id = f"f{i}"
    msg.name = ["ankle", "load_force"]
    msg.position = [0.001 * i, 10.0 * i]
    msg.velocity = [float(i), math.nan]
    msg.effort = []
    return msg


def trajectory(i: int) -> JointTrajectory:
    msg = JointTrajectory()
    msg.header.stamp.sec = i
    msg.joint_names = ["load_force"]
    point = JointTrajectoryPoint()
    point.positions, point.velocities, point.accelerations = [1.5 * i], [2.5 * i], [-3.5 * i]
    msg.points = [point]
    return msg


def cdr(msg, type_name: str) -> bytes:
    """serialize_message(msg) cut to the CDR's real end.

    Under rmw_fastrtps_cpp 8.4.3, rclpy.serialization.serialize_message returns a buffer longer than
    the serialized message (e.g. 108 bytes for a 104-byte JointState, 44 for an empty one's 36; the
    extra bytes are uninitialised memory) and rosbags refuses more than 3 trailing bytes ("CDR
    message size mismatch"). Messages taken from the middleware (raw subscriptions, i.e. what the
    recorder stores) have the exact length; the node tests below use those, untrimmed."""
    data = serialize_message(msg)
    msgdef = TYPESTORE.get_msgdef(type_name)
    _, end = msgdef.deserialize_cdr_le(data[4:], 0, msgdef.cls, TYPESTORE)
    return data[:4 + end]


def load_metadata(bag: Path) -> dict:
    return yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]


def read_rosbags(bag: Path) -> tuple[dict, dict[str, list]]:
    """(topic -> (type, count) from the connections, topic -> [(log time, message)])."""
    out: dict[str, list] = {}
    with Reader(bag) as reader:
        conns = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        # Decode with types built from the bag's own definitions (what Foxglove does), and check
        # they agree with the Jazzy typestore.
        own = get_typestore(Stores.EMPTY)
        for c in reader.connections:
            assert c.msgdef.data == message_definition(c.msgtype)
            own.register(get_types_from_msg(c.msgdef.data, c.msgtype))
        for conn, stamp, data in reader.messages():
            ref = TYPESTORE.deserialize_cdr(data, conn.msgtype)
            assert repr(own.deserialize_cdr(data, conn.msgtype)) == repr(ref)
            out.setdefault(conn.topic, []).append((stamp, ref))
    return conns, out


def read_mcap(path: Path) -> tuple[object, dict[str, list]]:
    """(summary, topic -> [(schema, channel, message)]), checking the ros2 profile and encodings."""
    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        assert reader.get_header().profile == "ros2"
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "ros2msg"
            assert channel.message_encoding == "cdr"
            out.setdefault(channel.topic, []).append((schema, channel, message))
        summary = reader.get_summary()
    return summary, out


# --------------------------------------------------------------------------- BagWriter

def test_bagwriter_roundtrip_rosbags_mcap_and_metadata(tmp_path):
    bag = tmp_path / "run1"
    writer = BagWriter(bag, {"/lepex/measurement": JS, "/lepex/reference": JT})
    # metadata.yaml exists from the start, with zero counts
    meta = load_metadata(bag)
    assert meta["message_count"] == 0
    assert [t["message_count"] for t in meta["topics_with_message_count"]] == [0, 0]

    t0 = 1_700_000_000_000_000_000
    for i in range(5):
        writer.write("/lepex/measurement", t0 + i * 1_000_000, cdr(joint_state(i), JS))
        if i < 3:
            writer.write("/lepex/reference", t0 + i * 1_000_000 + 500, cdr(trajectory(i), JT))
    summary = writer.close()
    assert writer.close() == summary                       # idempotent
    assert summary.counts == {"/lepex/measurement": 5, "/lepex/reference": 3}
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "run1_0.mcap"]

    # rosbags
    conns, msgs = read_rosbags(bag)
    assert conns == {"/lepex/measurement": (JS, 5), "/lepex/reference": (JT, 3)}
    for i, (stamp, msg) in enumerate(msgs["/lepex/measurement"]):
        assert stamp == t0 + i * 1_000_000
        assert msg.header.stamp.nanosec == i * 1_000_000 and msg.header.frame_id == f"f{i}"
        assert list(msg.name) == ["ankle", "load_force"]
        assert msg.position.tolist() == [0.001 * i, 10.0 * i]
        assert msg.velocity[0] == i and math.isnan(msg.velocity[1]) and len(msg.effort) == 0
    for i, (stamp, msg) in enumerate(msgs["/lepex/reference"]):
        assert stamp == t0 + i * 1_000_000 + 500
        assert msg.header.stamp.sec == i and list(msg.joint_names) == ["load_force"]
        point = msg.points[0]
        assert (point.positions[0], point.velocities[0], point.accelerations[0]) == \
            (1.5 * i, 2.5 * i, -3.5 * i)

    # mcap
    mcap_summary, by_topic = read_mcap(bag / "run1_0.mcap")
    assert {t: len(v) for t, v in by_topic.items()} == \
        {"/lepex/measurement": 5, "/lepex/reference": 3}
    assert mcap_summary.statistics.message_count == 8
    assert len(mcap_summary.chunk_indexes) >= 1
    assert all(c.compression == "zstd" for c in mcap_summary.chunk_indexes)
    schema = by_topic["/lepex/reference"][0][0]
    assert schema.name == JT
    text = schema.data.decode()
    assert text.startswith("# The header is used")            # the root .msg, no delimiter
    for dep in ("std_msgs/Header", "builtin_interfaces/Time",
                "trajectory_msgs/JointTrajectoryPoint", "builtin_interfaces/Duration"):
        assert f"\n{DELIMITER}MSG: {dep}\n" in text
    channel = by_topic["/lepex/measurement"][0][1]
    assert channel.metadata["topic_type_hash"].startswith("RIHS01_")
    with open(bag / "run1_0.mcap", "rb") as fh:
        records = list(make_reader(fh).iter_metadata())
    assert [m.name for m in records] == ["rosbag2"]
    assert yaml.safe_load(records[0].metadata["serialized_metadata"])["message_count"] == 8

    # metadata.yaml (rosbag2 version 9)
    meta = load_metadata(bag)
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["relative_file_paths"] == ["run1_0.mcap"]
    assert meta["message_count"] == 8
    assert meta["starting_time"]["nanoseconds_since_epoch"] == t0
    assert meta["duration"]["nanoseconds"] == 4 * 1_000_000
    assert meta["compression_format"] == "" and meta["compression_mode"] == ""
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert {k: v["message_count"] for k, v in topics.items()} == \
        {"/lepex/measurement": 5, "/lepex/reference": 3}
    assert topics["/lepex/measurement"]["topic_metadata"]["type"] == JS
    assert topics["/lepex/measurement"]["topic_metadata"]["serialization_format"] == "cdr"
    assert topics["/lepex/measurement"]["topic_metadata"]["type_description_hash"] == \
        TYPESTORE.hash_rihs01(JS)
    assert meta["files"][0]["path"] == "run1_0.mcap" and meta["files"][0]["message_count"] == 8


def test_bagwriter_fast_path_and_packed_indexes_give_mcaps_own_file(tmp_path, monkeypatch):
    """The writer appends messages itself (no mcap Message object per message) and keeps its chunk
    indexes serialised (a flat RSS over a long recording); the MCAP file is byte for byte the one
    mcap's own ``add_message`` and list of ChunkIndex objects give (log times out of order
    included), and the seeking reader finds every chunk through its summary."""
    from lepex_ros.bag import writer as bagmod

    msgs = [cdr(joint_state(i), JS) for i in range(3000)]
    stamps = [1_000_000 + i * 1000 + (-1) ** i * 700 * (i % 5) for i in range(len(msgs))]  # not monotonic

    def write(parent: str) -> bytes:     # same bag name: metadata.yaml, also in the MCAP, names the file
        writer = BagWriter(tmp_path / parent / "bag", {"/a": JS, "/b": JS}, chunk_size=8 * 1024,
                           flush_interval_s=None)
        assert (writer._fast is not None) == (parent == "fast")
        for i, data in enumerate(msgs):     # publish (send) times before the log (receive) times
            writer.write("/a" if i % 3 else "/b", stamps[i], data, stamps[i] - 250 - i % 7)
        writer.close()
        return (tmp_path / parent / "bag" / "bag_0.mcap").read_bytes()

    fast = write("fast")
    monkeypatch.setattr(bagmod, "_pack_chunk_indexes", lambda writer: None)
    monkeypatch.setattr(bagmod._FastMessages, "create", classmethod(lambda cls, writer: None))
    assert write("plain") == fast
    summary, by_topic = read_mcap(tmp_path / "fast" / "bag" / "bag_0.mcap")
    assert len(summary.chunk_indexes) > 20 and summary.statistics.chunk_count == len(summary.chunk_indexes)
    assert summary.statistics.message_start_time == min(stamps)
    assert summary.statistics.message_end_time == max(stamps)
    assert {t: len(v) for t, v in by_topic.items()} == {"/a": 2000, "/b": 1000}
    assert sorted(m.log_time for _, _, m in by_topic["/b"]) == sorted(stamps[::3])
    assert sorted((m.log_time, m.publish_time) for _, _, m in by_topic["/b"]) == \
        sorted((stamps[i], stamps[i] - 250 - i % 7) for i in range(0, len(msgs), 3))


def test_bagwriter_refuses_non_empty_dir_and_accepts_empty_one(tmp_path):
    full = tmp_path / "full"
    full.mkdir()
    (full / "x").write_text("keep me")
    with pytest.raises(BagError, match=str(full)):
        BagWriter(full, {"/a": JS})
    assert (full / "x").read_text() == "keep me" and len(list(full.iterdir())) == 1
    empty = tmp_path / "empty"
    empty.mkdir()
    BagWriter(empty, {"/a": JS}).close()
    assert (empty / "metadata.yaml").is_file() and (empty / "empty_0.mcap").is_file()


def test_bagwriter_time_flush_makes_messages_durable_before_close(tmp_path):
    now = [0.0]
    writer = BagWriter(tmp_path / "b", {"/a": JS}, flush_interval_s=1.0, monotonic=lambda: now[0])
    writer.write("/a", 10, cdr(joint_state(1), JS))
    writer.tick()
    assert load_metadata(tmp_path / "b")["message_count"] == 0      # still in the open chunk
    now[0] = 1.5
    writer.tick()                                                     # chunk older than 1 s
    assert load_metadata(tmp_path / "b")["message_count"] == 1
    assert [m[:2] for m in read_mcap_messages_tolerant(writer.mcap_path)] == [("/a", 10)]
    writer.close()


def test_bagwriter_kill_9_leaves_completed_chunks_and_matching_metadata(tmp_path):
    bag = tmp_path / "crashed"
    script = textwrap.dedent(f"""
        import os, signal
        from rclpy.serialization import serialize_message
        from sensor_msgs.msg import JointState
        from lepex_ros.bag.writer import BagWriter
        w = BagWriter({str(bag)!r}, {{"/a": {JS!r}}}, chunk_size=4096, flush_interval_s=None)
        m = JointState(); m.name = ["x"]
        for i in range(1000):
            m.position = [float(i)]
            w.write("/a", 1000 + i, serialize_message(m))
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=20)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    meta = load_metadata(bag)
    got = list(read_mcap_messages_tolerant(bag / "crashed_0.mcap"))
    assert 0 < len(got) < 1000                   # the open chunk is lost, completed ones are not
    assert meta["message_count"] == len(got)     # metadata.yaml never claims more than is on disk
    assert meta["topics_with_message_count"][0]["message_count"] == len(got)
    assert [stamp for _, stamp, _ in got] == list(range(1000, 1000 + len(got)))
    assert not list(bag.glob(".*.tmp"))


# --------------------------------------------------------------------------- the node

@pytest.fixture
def ros_env(monkeypatch):
    domain = str(60 + os.getpid() % 30)
    monkeypatch.setenv("ROS_DOMAIN_ID", domain)
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("RCUTILS_LOGGING_BUFFERED_STREAM", "0")
    return dict(os.environ)


def start_recorder(env, *params: str) -> subprocess.Popen:
    args = [str(BIN / "bag_recorder"), "--ros-args"]
    for p in params:
        args += ["-p", p]
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def stop(proc: subprocess.Popen, sig: int, timeout: float = 10.0) -> tuple[int, str, str]:
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


N = 200


@pytest.mark.timeout(60)
@pytest.mark.parametrize("sig,use_topic_types", [(signal.SIGINT, False), (signal.SIGTERM, True)],
                         ids=["SIGINT-graph-types", "SIGTERM-topic_types"])
def test_recorder_records_published_messages(tmp_path, ros_env, sig, use_topic_types):
    import rclpy
    from rclpy.context import Context
    from rclpy.duration import Duration
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    bag = tmp_path / "rec"
    params = [f"output_dir:={bag}",
              "topics:=[/lepex/measurement, /lepex/reference, /lepex/estimate]", "nice:=19"]
    if use_topic_types:   # subscribed before any publisher exists; /lepex/reference never has one
        params.append('topic_types:=["/lepex/measurement:sensor_msgs/msg/JointState", '
                      '"/lepex/reference:trajectory_msgs/msg/JointTrajectory"]')
    proc = start_recorder(ros_env, *params)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    try:
        node = rclpy.create_node("bag_recorder_test_pub", context=ctx)
        pub = node.create_publisher(
            JointState, "/lepex/measurement",
            QoSProfile(depth=N, reliability=ReliabilityPolicy.RELIABLE))
        deadline = time.monotonic() + 15
        while pub.get_subscription_count() == 0:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "recorder never subscribed"
            time.sleep(0.05)
        with open(f"/proc/{proc.pid}/stat") as fh:      # the scheduling asked for: normal, nice 19
            assert int(fh.read().rsplit(")", 1)[1].split()[16]) == 19
        sent = []
        for i in range(N):
            before = time.time_ns()
            pub.publish(joint_state(i))
            sent.append((before, time.time_ns()))
            time.sleep(0.001)
        assert pub.wait_for_all_acked(Duration(seconds=5))
        code, out, err = stop(proc, sig)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        rclpy.shutdown(context=ctx)
    assert code == 0, err
    assert str(bag.resolve()) in out and f"{N} messages" in out, out
    assert "/lepex/measurement" in out

    conns, msgs = read_rosbags(bag)
    expected = {"/lepex/measurement": (JS, N)}
    if use_topic_types:
        expected["/lepex/reference"] = (JT, 0)
    else:
        assert "not recorded" in out and "/lepex/reference" in out
    assert conns == expected
    got = msgs["/lepex/measurement"]
    assert [m.position.tolist() for _, m in got] == [[0.001 * i, 10.0 * i] for i in range(N)]
    assert [m.header.frame_id for _, m in got] == [f"f{i}" for i in range(N)]
    stamps = [s for s, _ in got]
    assert stamps == sorted(stamps) and abs(stamps[0] - time.time_ns()) < 60e9  # receive times

    mcap_summary, by_topic = read_mcap(bag / "rec_0.mcap")
    assert len(by_topic["/lepex/measurement"]) == N
    # as Jazzy's rosbag2: publish_time is the send time (within the publish() call), log_time the
    # receive time (not before it)
    msgs = [m for _, _, m in by_topic["/lepex/measurement"]]
    assert all(a <= m.publish_time <= b for (a, b), m in zip(sent, msgs))
    assert all(m.log_time >= m.publish_time for m in msgs)
    channels = {c.topic: c for c in mcap_summary.channels.values()}
    assert sorted(channels) == sorted(expected)
    channel_qos = yaml.safe_load(channels["/lepex/measurement"].metadata["offered_qos_profiles"])
    assert channel_qos and channel_qos[0]["reliability"] == "reliable"
    if use_topic_types:
        assert channels["/lepex/reference"].metadata["offered_qos_profiles"] == "[]"
    meta = load_metadata(bag)
    assert meta["message_count"] == N
    topic_meta = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    qos = topic_meta["/lepex/measurement"]["topic_metadata"]["offered_qos_profiles"]
    assert qos and qos[0]["reliability"] == "reliable"         # the publisher's offered QoS


def test_recorder_refuses_non_empty_output_dir(tmp_path, ros_env):
    bag = tmp_path / "old_bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("precious\n")
    proc = start_recorder(ros_env, f"output_dir:={bag}")
    try:
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode != 0
    assert str(bag) in err and "not empty" in err, err
    assert (bag / "metadata.yaml").read_text() == "precious\n"
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml"]


# --------------------------------------------------------------------------- a stalled recorder

STALL_TOPICS = {"/lepex/measurement": JS, "/lepex/sim_truth": JS, "/lepex/estimate": JS,
                "/lepex/reference": JT, "/lepex/valve_command": JS}
STALL_SAMPLES = 250     # 250 ms at 1 kHz, 5 topics: 1250 messages while stopped (see the test)
STALL_DOMAINS = [220 + (os.getpid() + i) % 10 for i in range(10)]   # the first free one is used


def _stamped_templates() -> dict[str, bytes]:
    """One CDR message per loop topic, in the stack's layout; the header stamp (the first field of
    both types) sits at bytes 4..12, after the 4-byte encapsulation header."""
    def js(names, n_velocity=0, n_effort=0):
        msg = JointState()
        msg.name = list(names)
        msg.position = [0.5] * len(names)
        msg.velocity = [0.25] * n_velocity
        msg.effort = [0.125] * n_effort
        return cdr(msg, JS)

    from lepex_ros.interfaces import COMMAND_NAMES, ESTIMATE_NAMES, MEASUREMENT_NAMES, TRUTH_NAMES
    return {"/lepex/measurement": js(MEASUREMENT_NAMES, 6), "/lepex/sim_truth": js(TRUTH_NAMES),
            "/lepex/estimate": js(ESTIMATE_NAMES, 2, 2), "/lepex/reference": cdr(trajectory(0), JT),
            "/lepex/valve_command": js(COMMAND_NAMES)}


def _with_stamp(template: bytes, ns: int) -> bytes:
    out = bytearray(template)
    struct.pack_into("<iI", out, 4, *divmod(ns, 1_000_000_000))
    return bytes(out)


def _process_state(pid: int) -> str:
    with open(f"/proc/{pid}/stat") as fh:
        return fh.read().rsplit(")", 1)[1].split()[0]


def record_while_stopped(bag: Path, env: dict, writer_qos, stopped: int, before: int = 300,
                         after: int = 300, interrupt_while_stopped: bool = False
                         ) -> tuple[dict[str, list[int]], list[int], str]:
    """Record the loop topics with a real recorder process while a publisher in this process sends
    every topic at 1 kHz: ``before`` samples, then ``stopped`` samples while the recorder is
    SIGSTOPped (sent only once /proc shows it stopped), SIGCONT, ``after`` samples; then wait until
    every sample is acknowledged, stop the recorder (SIGINT) and read the bag back.
    ``interrupt_while_stopped``: SIGINT while it is stopped, then SIGCONT (no ``after`` samples):
    what it has not taken yet at the stop request is what :func:`drain` must take.

    ``writer_qos(topic)`` gives each publisher's profile. Returns (topic -> header stamps in the
    bag, in bag order; the stamps sent; the recorder's stdout)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.duration import Duration
    from rclpy.executors import SingleThreadedExecutor

    from lepex_ros.ros.node_utils import DIAGNOSTICS_QOS

    topics = list(STALL_TOPICS)
    # nice 0, not the recorder's default 19: the stall here is the SIGSTOP, in samples; at nice 19
    # unrelated load on the test machine would add stalls of its own (what lepex bench measures)
    proc = start_recorder(env, f"output_dir:={bag}", f"topics:=[{', '.join(topics)}]", "nice:=0",
                          "topic_types:=[" + ", ".join(f'"{t}:{ty}"' for t, ty in STALL_TOPICS.items()) + "]")
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(env["ROS_DOMAIN_ID"]))
    executor = SingleThreadedExecutor(context=ctx)
    t0 = 1_700_000_000 * 1_000_000_000
    after = 0 if interrupt_while_stopped else after
    stamps = [t0 + k * 1_000_000 for k in range(before + stopped + after)]
    try:
        node = rclpy.create_node("stall_test_pub", context=ctx)
        executor.add_node(node)
        status: dict[str, str] = {}

        def on_diag(msg) -> None:
            for st in msg.status:
                if st.name == "bag_recorder":
                    status.update({kv.key: kv.value for kv in st.values})

        node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, DIAGNOSTICS_QOS)
        pubs = {t: node.create_publisher(JointTrajectory if ty == JT else JointState, t, writer_qos(t))
                for t, ty in STALL_TOPICS.items()}
        templates = _stamped_templates()

        def matched() -> bool:     # both sides: our writers see the reader, its readers our writers
            return (all(p.get_subscription_count() >= 1 for p in pubs.values())
                    and all(int(status.get(f"matched_{t}", "0")) >= 1 for t in topics))

        deadline = time.monotonic() + 30
        while not matched():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, f"recorder never matched every publisher: {status}"
            executor.spin_once(timeout_sec=0.05)
        assert status.get("scheduling", "").startswith("normal"), status

        next_t = time.monotonic()

        def send(ks) -> None:
            nonlocal next_t
            for k in ks:
                next_t += 1e-3
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                for t, pub in pubs.items():
                    pub.publish(_with_stamp(templates[t], stamps[k]))

        send(range(before))
        os.kill(proc.pid, signal.SIGSTOP)
        try:
            for _ in range(1000):
                if _process_state(proc.pid) == "T":
                    break
                time.sleep(0.001)
            assert _process_state(proc.pid) == "T"
            next_t = time.monotonic()
            send(range(before, before + stopped))
            if interrupt_while_stopped:
                os.kill(proc.pid, signal.SIGINT)      # pending until it runs again
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        if interrupt_while_stopped:
            out, err = proc.communicate(timeout=20)
            code = proc.returncode
        else:
            send(range(before + stopped, len(stamps)))
            for t, pub in pubs.items():
                assert pub.wait_for_all_acked(Duration(seconds=20)), f"{t}: not every sample acknowledged"
            code, out, err = stop(proc, signal.SIGINT, timeout=20)
        assert code == 0, err
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGCONT)
            proc.kill()
            proc.wait(5)
        executor.shutdown()
        rclpy.shutdown(context=ctx)
    got: dict[str, list[int]] = {t: [] for t in topics}
    for topic, _, data in read_mcap_messages_tolerant(bag / f"{bag.name}_0.mcap"):
        sec, nsec = struct.unpack_from("<iI", data, 4)
        got[topic].append(sec * 1_000_000_000 + nsec)
    return got, stamps, out


@pytest.mark.timeout(120)
def test_recorder_stopped_mid_burst_loses_no_sample(tmp_path, monkeypatch):
    """The recorder is SIGSTOPped while every loop topic goes on at 1 kHz, then continued: every
    sample of every topic is in the bag, in order. What makes it work
    is the writers' history (node_utils.writer_qos, keep-last 1000): a stopped reader cannot take
    what reaches it, DDS repairs the rest from the writer's history. With the old writer depth (10)
    this loses samples (the report of issue 11 has the figures)."""
    from ros_test_utils import free_domain

    from lepex_ros.ros.node_utils import writer_qos

    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("RCUTILS_LOGGING_BUFFERED_STREAM", "0")
    monkeypatch.setenv("ROS_DOMAIN_ID", free_domain(STALL_DOMAINS))
    got, sent, out = record_while_stopped(tmp_path / "stall", dict(os.environ), writer_qos, stopped=STALL_SAMPLES)
    missing = {t: len(set(sent) - set(s)) for t, s in got.items()}
    assert missing == dict.fromkeys(STALL_TOPICS, 0), (missing, out)
    assert {t: s for t, s in got.items()} == dict.fromkeys(STALL_TOPICS, sent), "duplicates or out of order"
    assert f"{len(sent) * len(STALL_TOPICS)} messages" in out, out


@pytest.mark.timeout(120)
def test_recorder_stop_request_with_a_backlog_drains_it(tmp_path, monkeypatch):
    """A stop request that finds the recorder behind (SIGINT sent while it is SIGSTOPped with 80
    samples of each loop topic waiting for it, then SIGCONT): it stops spinning at once, and
    drain() takes what DDS holds for it; every sample is in the bag."""
    from ros_test_utils import free_domain

    from lepex_ros.ros.node_utils import writer_qos

    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("RCUTILS_LOGGING_BUFFERED_STREAM", "0")
    monkeypatch.setenv("ROS_DOMAIN_ID", free_domain(STALL_DOMAINS))
    got, sent, out = record_while_stopped(tmp_path / "backlog", dict(os.environ), writer_qos, stopped=80,
                                          before=100, interrupt_while_stopped=True)
    assert {t: s for t, s in got.items()} == dict.fromkeys(STALL_TOPICS, sent), (
        {t: len(set(sent) - set(s)) for t, s in got.items()}, out)
    assert f"{len(sent) * len(STALL_TOPICS)} messages" in out, out
