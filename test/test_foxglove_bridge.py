"""foxglove_bridge (issue 14, item 4): the loop topics served to the Foxglove app over its WebSocket.

A real bridge process, real rclpy publishers (own context, own ROS_DOMAIN_ID, localhost-only
discovery), and a WebSocket client written against the protocol with the ``websockets`` package
(not the bridge's own client): the advertised channels (cdr, ros2msg, the bag writer's schema
texts), MessageData frames (opcode 1, subscription id u32, log time u64, payload) whose payload
deserializes to what was published, and the decimation by message time. Every process started is
stopped by PID. No assertion on wall-clock durations (the timeouts only end a test that hangs).
"""
import importlib.util
import json
import math
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lepex_ros.interfaces import (COMMAND_TOPIC, DIAGNOSTICS_TOPIC, ESTIMATE_TOPIC, MEASUREMENT_TOPIC,
                                  RECORDED_TOPICS, REFERENCE_TOPIC)
from lepex_ros.nodes.foxglove_bridge import BRIDGE_TOPIC_TYPES, Decimator, stamp_ns
from lepex_ros.interfaces import qualified_topics, qualify

# the contract names loop topics relative (docs/ros_interfaces.md "Namespaces"); the bridge's channels,
# the bags and the layout carry them as named in the default namespace, where this test runs
COMMAND_TOPIC, ESTIMATE_TOPIC, MEASUREMENT_TOPIC, REFERENCE_TOPIC = map(
    qualify, (COMMAND_TOPIC, ESTIMATE_TOPIC, MEASUREMENT_TOPIC, REFERENCE_TOPIC))
RECORDED_TOPICS = qualified_topics(RECORDED_TOPICS)

BIN = Path(sys.executable).parent
DOMAINS = [170 + (os.getpid() + i) % 12 for i in range(12)]     # the first free one is used
SDK_SUBPROTOCOL = "foxglove.sdk.v1"
OLD_SUBPROTOCOL = "foxglove.websocket.v1"
S0 = 1_000_000_000_000          # the first stamp of a burst: 1000 s, a multiple of 10 ms
MS = 1_000_000
HANG_S = 60.0                   # only ends a test that hangs; never a pass/fail criterion


# --------------------------------------------------------------------------- ROS-free parts
def test_decimator_forwards_one_message_per_period_of_message_time():
    d = Decimator(100.0)
    stamps = [S0 + i * MS for i in range(1000)]                  # 1 s of a 1 kHz topic
    fwd = [s for s in stamps if d(s)]
    assert fwd == [S0 + 10 * MS * j for j in range(100)]         # every 10th sample, exactly
    jitter = [S0 + i * MS + (137 * i % 400_000) for i in range(1000)]   # realtime stamps, up to 0.4 ms late
    d = Decimator(100.0)
    fwd = [s for s in jitter if d(s)]
    assert min(b - a for a, b in zip(fwd, fwd[1:])) >= 10 * MS and 90 <= len(fwd) <= 100
    d = Decimator(0.0)                                           # 0: every message
    assert all(d(s) for s in stamps)
    d = Decimator(100.0)
    assert d(S0 + 50 * MS) and not d(S0 + 55 * MS) and d(S0)     # a stamp back in time: a new run, forwarded
    d.set_rate(1000.0)
    assert d(S0 + MS)


def test_stamp_ns_reads_the_stamp_of_every_served_type():
    from rclpy.serialization import serialize_message

    from lepex_ros.ros.node_utils import message_class

    for topic, type_name in BRIDGE_TOPIC_TYPES.items():
        msg = message_class(type_name)()
        stamp = msg.clock if type_name.endswith("Clock") else msg.header.stamp
        stamp.sec, stamp.nanosec = 1797, 123_456_789
        assert stamp_ns(serialize_message(msg)) == 1797_123_456_789, topic
    assert stamp_ns(b"\x00\x01\x00\x00") == 0


def test_stack_spec_adds_the_bridge_before_the_loop_in_every_variant(cfg, tmp_path):
    from lepex_ros.app.launch_spec import stack_spec

    for kw in ({}, {"composed": True}, {"in_process": True, "mode": "realtime"}):
        plain = stack_spec(cfg, scenario="paper", record_dir=tmp_path / "b", **kw)
        spec = stack_spec(cfg, scenario="paper", record_dir=tmp_path / "b", foxglove_port=9001,
                          scheduling={"foxglove_bridge": {"cpu_affinity": "0"}}, **kw)
        names = [n.name for n in spec.nodes]
        assert names == ["bag_recorder", "foxglove_bridge"] + [n.name for n in plain.nodes][1:], kw
        assert spec.node("foxglove_bridge").parameters == {"port": 9001, "rt_priority": 0, "nice": 19,
                                                            "cpu_affinity": "0"}
        assert [n.name for n in spec.composed] == [n.name for n in plain.composed]
        assert spec.loop_process == plain.loop_process

        def gate(sp):      # the driver starts once this many measurement readers matched: the bridge is one
            return next(n for n in (*sp.nodes, *sp.composed) if n.name == "hydraulic_driver").parameters[
                "min_measurement_readers"]
        assert gate(spec) == gate(plain) + 1
        assert spec.params_document()["foxglove_bridge"]["ros__parameters"]["port"] == 9001
    lockstep = stack_spec(cfg, scenario="paper", mode="lockstep", foxglove_port=8765)
    assert lockstep.nodes[0].name == "foxglove_bridge" and lockstep.nodes[0].parameters["nice"] == 19
    with pytest.raises(ValueError, match=r"foxglove port 70000.*\[0, 65535\]"):
        stack_spec(cfg, scenario="paper", foxglove_port=70000)


def test_lepex_run_foxglove_option_and_launch_argument(repo_root, tmp_path):
    from lepex_ros.app.cli import build_parser

    parser = build_parser()
    base = ["run", "--config", "config/paper_rig.yaml", "--scenario", "paper", "--record", str(tmp_path / "bag")]
    assert parser.parse_args(base).foxglove is None
    assert parser.parse_args(base + ["--foxglove"]).foxglove == 8765
    assert parser.parse_args(base + ["--foxglove", "9002"]).foxglove == 9002
    with pytest.raises(SystemExit):
        parser.parse_args(base + ["--foxglove", "70000"])

    spec = importlib.util.spec_from_file_location("ankle_launch_fox", repo_root / "launch" / "ankle.launch.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.ARGUMENTS["foxglove"] == ""
    values = {"config": str(repo_root / "config" / "paper_rig.yaml"), "mode": "realtime", "duration": "1.0"}
    off, p1 = mod.nodes_for(values)
    on, p2 = mod.nodes_for({**values, "foxglove": "8766"})
    assert "foxglove_bridge" not in [n.name for n in off.nodes]
    assert on.nodes[0].name == "foxglove_bridge" and on.nodes[0].parameters["port"] == 8766
    assert [n.name for n in on.nodes][1:] == [n.name for n in off.nodes]
    with pytest.raises(ValueError, match="foxglove:='x'"):
        mod.nodes_for({**values, "foxglove": "x"})
    for p in (p1, p2):
        mod.remove_params(p)


# --------------------------------------------------------------------------- the layout, against real bags
_TOKEN = re.compile(r"\.(\w+)|\[(\d+)\]")


def _resolve(msg, path: str):
    """A Foxglove message path's value (the subset the layout uses: .field and [index])."""
    pos, value = 0, msg
    while pos < len(path):
        m = _TOKEN.match(path, pos)
        assert m, f"unsupported path syntax at {path[pos:]!r}"
        value = getattr(value, m.group(1)) if m.group(1) else value[int(m.group(2))]
        pos = m.end()
    return value


def _split_path(value: str) -> tuple[str, str]:
    topic = min((t for t in (*RECORDED_TOPICS, "/foxglove_script/lepex_tracking_error") if value.startswith(t + ".")),
                key=len, default=None)
    assert topic is not None, f"layout path {value} names no lepex topic"
    return topic, value[len(topic):]


@pytest.mark.parametrize("bag", ["paper_realtime", "step_lockstep"])
def test_layout_paths_resolve_to_numbers_on_the_recorded_bags(repo_root, bag):
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message

    from lepex_ros.ros.node_utils import message_class

    layout = json.loads((repo_root / "config" / "foxglove_layout.json").read_text())
    panels = layout["configById"]
    plots = {k: v for k, v in panels.items() if k.startswith("Plot!")}
    assert len(plots) >= 4 and any(k.startswith("DiagnosticSummary!") for k in panels)
    script = next(iter(layout["userNodes"].values()))["sourceCode"]
    wanted: dict[str, set[str]] = {}
    for pid, cfgp in plots.items():
        for s in cfgp["paths"]:
            topic, path = _split_path(s["value"])
            wanted.setdefault(topic, set()).add(path)
    # the four things the issue asks for are there
    assert ".position[2]" in wanted[MEASUREMENT_TOPIC] and ".points[0].positions[0]" in wanted[REFERENCE_TOPIC]
    assert ".position[0]" in wanted[COMMAND_TOPIC] and ".position[1]" in wanted[ESTIMATE_TOPIC]
    script_topic = "/foxglove_script/lepex_tracking_error"
    assert f'export const output = "{script_topic}"' in script
    assert 'export const inputs = ["/lepex/measurement", "/lepex/reference"]' in script
    for path in wanted.pop(script_topic):
        assert re.search(rf"\b{path[1:]}:", script), f"the script does not output {path}"

    seen: dict[str, int] = {}
    mcap = next((repo_root / "bags" / bag).glob("*.mcap"))
    with open(mcap, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(topics=list(wanted) + [DIAGNOSTICS_TOPIC]):
            if seen.get(channel.topic, 0) >= 50:
                continue
            assert (schema.encoding, channel.message_encoding) == ("ros2msg", "cdr")
            msg = deserialize_message(message.data, message_class(schema.name))
            for path in wanted.get(channel.topic, ()):
                v = _resolve(msg, path)
                assert isinstance(v, float) and math.isfinite(v), (bag, channel.topic, path, v)
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
    assert set(seen) >= set(wanted) | {DIAGNOSTICS_TOPIC}, f"{bag}: topics of the layout missing: {seen}"


# --------------------------------------------------------------------------- the bridge process
@pytest.fixture
def ros_domain(monkeypatch):
    from ros_test_utils import free_domain

    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("RCUTILS_LOGGING_BUFFERED_STREAM", "0")
    domain = free_domain(DOMAINS)
    monkeypatch.setenv("ROS_DOMAIN_ID", domain)
    return int(domain)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Bridge:
    """The foxglove_bridge executable as a child process, stopped by PID (SIGINT, then SIGKILL)."""

    def __init__(self, log: Path, *params: str):
        args = [str(BIN / "foxglove_bridge"), "--ros-args"]
        for p in params:
            args += ["-p", p]
        self.log = log
        with open(log, "wb") as fh:
            self.proc = subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode

    def text(self) -> str:
        return self.log.read_text(errors="replace")


def _connect(port: int, bridge: Bridge, subprotocols=(SDK_SUBPROTOCOL,)):
    from websockets.sync.client import connect

    deadline = time.monotonic() + HANG_S
    while True:
        try:
            # frames queue up unread while the test spins rclpy: unbounded queue, no keepalive pings
            return connect(f"ws://127.0.0.1:{port}", subprotocols=list(subprotocols), proxy=None,
                           compression=None, max_size=None, max_queue=None, ping_interval=None, open_timeout=5)
        except OSError:
            assert bridge.proc.poll() is None, bridge.text()
            assert time.monotonic() < deadline, "the bridge never listened:\n" + bridge.text()
            time.sleep(0.1)


def _joint_state(stamp: int, i: int, names: list[str]):
    from sensor_msgs.msg import JointState

    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
    m.name = list(names)
    m.position = [100.0 * i + k + 0.25 for k in range(len(names))]
    m.velocity = [-float(i)] * 2 + [math.nan] * (len(names) - 2) if len(names) > 2 else [-float(i)] * len(names)
    return m


def _preview(stamp: int, n: int, r0: float):
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    m = JointTrajectory()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
    m.joint_names = ["load_force"]
    for i in range(n):
        m.points.append(JointTrajectoryPoint(positions=[r0 + i], velocities=[2.0 * i], accelerations=[-1.0],
                                             time_from_start=Duration(sec=0, nanosec=i * MS)))
    return m


def _same_joint_state(a, b) -> bool:
    def eq(x, y):
        return len(x) == len(y) and all((u == v) or (math.isnan(u) and math.isnan(v)) for u, v in zip(x, y))
    return (a.header == b.header and list(a.name) == list(b.name) and eq(a.position, b.position)
            and eq(a.velocity, b.velocity) and eq(a.effort, b.effort))


def _serve_and_publish(tmp_path, rate_hz: float, n_burst: int):
    """Bridge at ``rate_hz``; a client subscribed to every channel; a burst of ``n_burst`` measurements
    (stamps 1 ms apart), 3 estimates and commands 10 ms apart, 2 previews 1 ms apart, one diagnostics
    array. Returns (advertised channels, frames by topic [(log time, payload)], published, bridge status)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.context import Context
    from rclpy.serialization import deserialize_message  # noqa: F401 (used by the callers)

    from lepex_ros.ros.node_utils import DIAGNOSTICS_QOS, message_class, writer_qos
    from websockets.exceptions import InvalidStatus

    port = _free_port()
    bridge = Bridge(tmp_path / "bridge.log", f"port:={port}", f"display_rate_hz:={rate_hz}")
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    ws = None
    try:
        # foxglove-sdk 0.30's server speaks foxglove.sdk.v1 and refuses the old name on its own
        with pytest.raises(InvalidStatus):
            _connect(port, bridge, subprotocols=(OLD_SUBPROTOCOL,)).close()
        ws = _connect(port, bridge, subprotocols=(OLD_SUBPROTOCOL, SDK_SUBPROTOCOL))
        assert ws.subprotocol == SDK_SUBPROTOCOL
        channels: dict[int, dict] = {}
        info = None
        while len(channels) < len(RECORDED_TOPICS):
            msg = json.loads(ws.recv(timeout=HANG_S))
            if msg["op"] == "serverInfo":
                info = msg
            elif msg["op"] == "advertise":
                channels.update({c["id"]: c for c in msg["channels"]})
        assert info is not None
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1000 + cid, "channelId": cid}
                                                                 for cid in channels]}))

        node = rclpy.create_node("foxglove_bridge_test", context=ctx)
        types = {t: message_class(ty) for t, ty in RECORDED_TOPICS.items()}
        pubs = {t: node.create_publisher(types[t], t, writer_qos(t)) for t in
                (MEASUREMENT_TOPIC, ESTIMATE_TOPIC, COMMAND_TOPIC, REFERENCE_TOPIC)}
        pubs[DIAGNOSTICS_TOPIC] = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        status: dict = {}
        n_status = [0]

        def on_diag(msg):
            for st in msg.status:
                if st.name == "foxglove_bridge":
                    status.clear()
                    status.update({kv.key: kv.value for kv in st.values})
                    n_status[0] += 1
        node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, on_diag, DIAGNOSTICS_QOS)
        from rclpy.executors import SingleThreadedExecutor
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)

        def spin_until(cond, what):
            deadline = time.monotonic() + HANG_S
            while not cond():
                assert bridge.proc.poll() is None, bridge.text()
                assert time.monotonic() < deadline, f"{what}; bridge status {status}\n{bridge.text()}"
                ex.spin_once(timeout_sec=0.05)
        # the bridge's readers matched every publisher, and the server has the client's subscriptions
        spin_until(lambda: all(p.get_subscription_count() >= 1 for p in pubs.values()), "readers not matched")
        spin_until(lambda: status.get("client_subscriptions") == str(len(channels)), "client not subscribed")
        # its status comes once run_node applied its scheduling: normal, nice 19 (the default of this node)
        with open(f"/proc/{bridge.proc.pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        assert (int(fields[15]), int(fields[16])) == (39, 19), fields[14:18]
        assert status["scheduling"].startswith("normal, nice 19"), status["scheduling"]

        published: dict[str, list] = {t: [] for t in pubs}
        for i in range(n_burst):
            m = _joint_state(S0 + i * MS, i, ["ankle", "cylinder", "load_force", "pressure_A", "pressure_B", "valve"])
            pubs[MEASUREMENT_TOPIC].publish(m)
            published[MEASUREMENT_TOPIC].append(m)
            time.sleep(0.001)                              # about 1 kHz; stamps are what counts
        for j in range(3):
            for topic, names in ((ESTIMATE_TOPIC, ["load_force", "spool"]), (COMMAND_TOPIC, ["valve"])):
                m = _joint_state(S0 + 10 * MS * j, j + 7, names)
                pubs[topic].publish(m)
                published[topic].append(m)
        for j in range(2):                                 # 1 ms apart: previews are never decimated
            m = _preview(S0 + j * MS, 101, 50.0 * j)
            pubs[REFERENCE_TOPIC].publish(m)
            published[REFERENCE_TOPIC].append(m)
        d = DiagnosticArray()
        d.header.stamp.sec, d.header.stamp.nanosec = 1234, 5678
        d.status = [DiagnosticStatus(level=b"\x01", name="lepex_test", message="hello", hardware_id="lepex",
                                     values=[KeyValue(key="k", value="v")])]
        pubs[DIAGNOSTICS_TOPIC].publish(d)
        published[DIAGNOSTICS_TOPIC].append(d)

        # the bridge's own count of what it received and forwarded, once it has seen everything sent
        def settled():
            return (status.get(f"received_{ESTIMATE_TOPIC}") == "3" and status.get(f"received_{COMMAND_TOPIC}") == "3"
                    and status.get(f"received_{REFERENCE_TOPIC}") == "2" and int(status.get(
                        f"received_{MEASUREMENT_TOPIC}", 0)) > 0)
        spin_until(settled, "the bridge did not receive what was published")
        after = n_status[0]
        spin_until(lambda: n_status[0] > after, "no further status")     # counts of a later window: final
        final = dict(status)

        frames: dict[str, list[tuple[int, bytes]]] = {}
        by_sub = {1000 + cid: c["topic"] for cid, c in channels.items()}
        want = {t: int(final[f"forwarded_{t}"]) for t in pubs if t != DIAGNOSTICS_TOPIC}
        deadline = time.monotonic() + HANG_S
        while True:
            got = {t: len(frames.get(t, [])) for t in want}
            test_diag = [p for _, p in frames.get(DIAGNOSTICS_TOPIC, []) if b"lepex_test" in p]
            if all(got[t] >= want[t] for t in want) and test_diag:
                break
            assert time.monotonic() < deadline, f"frames {got}, bridge forwarded {want}"
            try:
                frame = ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                continue
            assert frame[0] == 1, f"opcode {frame[0]}"                # MessageData
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            assert sub_id in by_sub, sub_id
            frames.setdefault(by_sub[sub_id], []).append((log_time, bytes(frame[13:])))
        return channels, frames, published, final
    finally:
        if ws is not None:
            ws.close()
        rclpy.shutdown(context=ctx)
        code = bridge.stop()
        assert code == 0, bridge.text()


@pytest.mark.timeout(180)
def test_bridge_advertises_the_loop_topics_and_forwards_the_published_bytes_decimated(tmp_path, ros_domain):
    from rclpy.serialization import deserialize_message

    from lepex_ros.bag.writer import message_definition
    from lepex_ros.ros.node_utils import message_class

    n = 300
    channels, frames, published, final = _serve_and_publish(tmp_path, 100.0, n)
    # advertised: every recorded topic, cdr, ros2msg, the bag writer's schema text
    assert sorted(c["topic"] for c in channels.values()) == sorted(RECORDED_TOPICS)
    for c in channels.values():
        ty = RECORDED_TOPICS[c["topic"]]
        assert (c["encoding"], c["schemaEncoding"], c["schemaName"]) == ("cdr", "ros2msg", ty)
        assert c["schema"] == message_definition(ty)

    def decoded(topic):
        cls = message_class(RECORDED_TOPICS[topic])
        out = []
        for log_time, payload in frames.get(topic, []):
            msg = deserialize_message(payload, cls)
            assert log_time == msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec   # log time = stamp
            out.append(msg)
        return out

    # the 1 kHz burst: one message per 10 ms of message time, each exactly as published
    meas = decoded(MEASUREMENT_TOPIC)
    by_stamp = {S0 + i * MS: m for i, m in enumerate(published[MEASUREMENT_TOPIC])}
    stamps = [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in meas]
    assert all(_same_joint_state(m, by_stamp[s]) for m, s in zip(meas, stamps))
    assert all(b - a >= 10 * MS for a, b in zip(stamps, stamps[1:])), stamps
    assert 1 <= len(meas) <= n // 10 and len(meas) == int(final[f"forwarded_{MEASUREMENT_TOPIC}"])
    if int(final[f"received_{MEASUREMENT_TOPIC}"]) == n:         # nothing lost on the best-effort reader
        assert stamps == [S0 + 10 * MS * j for j in range(n // 10)]
    # estimates and commands 10 ms apart: all of them; previews 1 ms apart and diagnostics: never decimated
    for topic in (ESTIMATE_TOPIC, COMMAND_TOPIC):
        got = decoded(topic)
        assert len(got) == 3 and all(_same_joint_state(a, b) for a, b in zip(got, published[topic])), topic
    refs = decoded(REFERENCE_TOPIC)
    assert [(m.header, [list(p.positions) + list(p.velocities) + list(p.accelerations) for p in m.points])
            for m in refs] == [(m.header, [list(p.positions) + list(p.velocities) + list(p.accelerations)
                                           for p in m.points]) for m in published[REFERENCE_TOPIC]]
    diags = [m for m in decoded(DIAGNOSTICS_TOPIC) if m.status and m.status[0].name == "lepex_test"]
    assert len(diags) == 1 and diags[0] == published[DIAGNOSTICS_TOPIC][0]
    assert any(m.status and m.status[0].name == "foxglove_bridge" for m in decoded(DIAGNOSTICS_TOPIC))


@pytest.mark.timeout(180)
def test_display_rate_zero_forwards_every_message(tmp_path, ros_domain):
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    n = 60
    _, frames, published, final = _serve_and_publish(tmp_path, 0.0, n)
    meas = [deserialize_message(p, JointState) for _, p in frames[MEASUREMENT_TOPIC]]
    assert int(final[f"received_{MEASUREMENT_TOPIC}"]) == n      # reliable readers at rate 0
    assert len(meas) == n and all(_same_joint_state(a, b) for a, b in zip(meas, published[MEASUREMENT_TOPIC]))


@pytest.mark.timeout(120)
@pytest.mark.parametrize("param,expect", [
    ("display_rate_hz:=2000.0", ["display_rate_hz", "1000"]),
    ("port:=70000", ["port", "65535"]),
    ("topics:=[/lepex/measurement, /nope]", ["topics", "/nope", "/lepex/measurement, /lepex/sim_truth"]),
    ("log_time:=sometimes", ["log_time", "sometimes", "stamp, receive"]),
], ids=["rate", "port", "topics", "log_time"])
def test_bad_parameters_are_refused_naming_parameter_value_and_range(tmp_path, ros_domain, param, expect):
    bridge = Bridge(tmp_path / "bad.log", param)
    try:
        code = bridge.proc.wait(HANG_S)
    finally:
        bridge.stop()
    text = bridge.text()
    assert code == 2, text
    for word in expect:
        assert word in text, (word, text)


@pytest.mark.timeout(120)
def test_a_port_in_use_is_refused_naming_it(tmp_path, ros_domain):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        bridge = Bridge(tmp_path / "busy.log", f"port:={port}")
        try:
            code = bridge.proc.wait(HANG_S)
        finally:
            bridge.stop()
    text = bridge.text()
    assert code == 2 and "port" in text and f"127.0.0.1:{port}" in text, text
