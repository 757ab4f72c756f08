"""``lepex replay``: a recorded bag published live, with its timing, onto its topics.

Every test runs the replay (and the observer) as subprocesses in its own ROS_DOMAIN_ID with
localhost-only discovery, listens from this process, and stops every process it started by PID
(SIGINT, wait, SIGKILL) in teardown.
"""
import os
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lepex_ros.analysis.bagdata import load_run
from lepex_ros.app.replay import BagSource

pytestmark = pytest.mark.timeout(120)

BIN = Path(sys.executable).parent
LEPEX = BIN / "lepex"
OBSERVER = BIN / "rbf_observer"
MEASUREMENT, ESTIMATE, REFERENCE, COMMAND = ("/lepex/measurement", "/lepex/estimate", "/lepex/reference",
                                              "/lepex/valve_command")


def _domain(offset: int) -> int:
    return 200 + (os.getpid() + offset) % 30


@pytest.fixture
def procs():
    """Processes started by a test; all stopped by PID at teardown."""
    started: list[subprocess.Popen] = []
    yield started
    for p in started:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


class Listener:
    """An rclpy participant of the test in the test's domain, collecting messages per topic."""

    def __init__(self, domain_id: int):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.rclpy = rclpy
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        self.node = rclpy.create_node("test_replay_listener", context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.got: dict[str, list] = {}
        self.subs = {}

    def listen(self, topic: str, msg_type, raw: bool = False) -> None:
        """Keep every message (reliable, keep all); ``raw``: the CDR bytes, deserialized by the test
        afterwards (a fast callback: this process must keep up with a 10-deep publisher history)."""
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

        qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
        box = self.got.setdefault(topic, [])
        self.subs[topic] = self.node.create_subscription(msg_type, topic, box.append, qos, raw=raw)

    def spin_until(self, done, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)
            if done():
                return True
        return False

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.ctx)


@pytest.fixture
def ros_env(monkeypatch):
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("PYTHONUNBUFFERED", "1")
    made: list[Listener] = []

    def make(domain_id: int) -> tuple[Listener, dict]:
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
        listener = Listener(domain_id)
        made.append(listener)
        return listener, env

    yield make
    for listener in made:
        listener.close()


def _replay(procs, env, bag, *args, tmp_path: Path, name: str = "replay") -> tuple[subprocess.Popen, Path, Path]:
    out, err = tmp_path / f"{name}.out", tmp_path / f"{name}.err"
    with open(out, "wb") as fo, open(err, "wb") as fe:
        p = subprocess.Popen([str(LEPEX), "replay", str(bag), *map(str, args)], env=env, stdout=fo, stderr=fe,
                             stdin=subprocess.DEVNULL)
    procs.append(p)
    return p, out, err


def _summary_counts(stdout: str) -> dict[str, int]:
    line = [ln for ln in stdout.splitlines() if " messages (" in ln][-1]
    return {t: int(n) for t, n in re.findall(r"(/[\w/]+)=(\d+)", line)}


def _stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


# --------------------------------------------------------------------------- (a) replay into a live observer

def test_replayed_measurements_into_a_live_observer_reproduce_the_recorded_estimates(repo_root, procs, ros_env, tmp_path):
    """Only /lepex/measurement of the lockstep paper bag, at half the recorded pace, into a fresh
    rbf_observer with the recorded parameters: the observer answers every measurement (its own
    /diagnostics count, and an estimate for every stamp), and every estimate equals the recorded one
    of the same stamp (the observer integrates every sample, so a lost measurement would show in
    every later estimate).

    Why --rate 0.5: the observer takes 0.5-1 ms per sample (up to 6 ms under load) and subscribes
    keep-last 10, and the lockstep recording's log times come in bursts (0.23 ms apart at the
    least); at --rate 2 one measurement in a few thousand was lost now and then on this 2-core
    machine. --start skips the bag's first ~2.6 s, which hold only /diagnostics (the stack waiting
    for the graph)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    bag = repo_root / "bags" / "paper_lockstep"
    src = BagSource.open(bag)
    first_meas = next(ns for _, ns, _ in src.messages({MEASUREMENT}))
    start_s = max(0.0, np.floor((first_meas - src.start_ns) / 1e8) / 10 - 0.1)
    listener, env = ros_env(_domain(0))
    listener.listen(ESTIMATE, JointState, raw=True)
    listener.listen("/diagnostics", DiagnosticArray)
    log = open(tmp_path / "observer.log", "wb")
    obs = subprocess.Popen([str(OBSERVER), "--ros-args", "--params-file",
                            str(repo_root / "bags" / "paper_lockstep.params.yaml")],
                           env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    log.close()
    procs.append(obs)
    assert listener.spin_until(lambda: listener.subs[ESTIMATE].get_publisher_count() >= 1, 30.0), \
        "the observer's estimate publisher never matched"
    # --min-interval 2 ms: the re-recorded lockstep bags (2026-12-18) log bursts of measurements tens of
    # microseconds apart (the recorder drained a backlog); at --rate 0.25 alone 4 of 3001 were lost now
    # and then (keep-last-10 reader, ~0.3 ms per callback). 2 ms apart, a lost one needs a 20 ms stall.
    rep, out, err = _replay(procs, env, bag, "--topics", MEASUREMENT, "--rate", 0.5, "--min-interval", 0.002,
                            "--start", start_s, "--wait-for-subscribers", 1, tmp_path=tmp_path)

    recorded = load_run(bag)
    want = set(recorded.samples.tolist())
    got: dict[int, object] = {}     # stamp -> the last estimate of that stamp
    seen = [0]

    def done() -> bool:
        box = listener.got[ESTIMATE]
        for data in box[seen[0]:]:
            msg = deserialize_message(data, JointState)
            got[_stamp_ns(msg)] = msg
        seen[0] = len(box)
        return rep.poll() is not None and want <= got.keys()

    listener.spin_until(done, 60.0)
    assert rep.wait(timeout=30) == 0, err.read_text()
    counts = _summary_counts(out.read_text())
    assert counts == {MEASUREMENT: recorded.topic_counts[MEASUREMENT]}, out.read_text()
    assert obs.poll() is None, (tmp_path / "observer.log").read_text()

    def observer_status() -> dict:
        for arr in reversed(listener.got["/diagnostics"]):
            for st in arr.status:
                if st.name.startswith("rbf_observer"):
                    return {kv.key: kv.value for kv in st.values}
        return {}

    listener.spin_until(lambda: observer_status().get("answered") == str(len(want)), 3.0)
    status = observer_status()
    missing = sorted(want - got.keys())
    assert status.get("answered") == str(len(want)) and status.get("rejected") == "0", \
        f"the observer answered {status.get('answered')} of {len(want)} measurements: {status}"
    assert not missing, f"{len(missing)} of {len(want)} estimates not received (first {missing[:5]})"

    order = np.argsort(recorded.samples)
    stamps = recorded.samples[order]
    live = np.array([[got[s].position[0], got[s].position[1], got[s].velocity[0], got[s].velocity[1],
                      got[s].effort[0], got[s].effort[1]] for s in stamps.tolist()])
    rec = np.column_stack([recorded[f][order] for f in ("force_hat_N", "spool_hat_A", "residual_force_N_s",
                                                        "residual_spool_A_s", "innovation_N",
                                                        "residual_force_accel_N_s2")])
    assert live.shape == rec.shape == (3001, 6)
    scale = np.maximum(1.0, np.abs(rec))
    worst = np.max(np.abs(live - rec) / scale, axis=0)
    print(f"replay -> observer: worst |live - recorded| / max(1, |recorded|) per field: {worst}")
    assert np.all(worst <= 1e-9), worst


# --------------------------------------------------------------------------- (b) --topics and --start

def test_topics_filter_and_start_skip(repo_root, procs, ros_env, tmp_path):
    """--topics replays only the named topics; --start S skips every message logged in the first S
    seconds of the bag (counted from its first message); the counts are exact."""
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    bag = repo_root / "bags" / "step_lockstep"
    src = BagSource.open(bag)
    meas = [ns for _, ns, _ in src.messages({MEASUREMENT})]
    # the middle of the loop's stretch of the bag (its head is /diagnostics only; a lockstep loop's
    # pace, hence the stretch's length, depends on the machine and the code that recorded it)
    start_s = round((meas[0] + (meas[-1] - meas[0]) / 2 - src.start_ns) / 1e9, 3)
    start_ns = src.start_ns + int(round(start_s * 1e9))
    expected = {t: sum(1 for _, ns, _ in src.messages({t}) if ns >= start_ns) for t in (REFERENCE, COMMAND)}
    total = src.counts[REFERENCE]
    assert total / 4 < expected[REFERENCE] < 3 * total / 4 and expected[COMMAND] > 100   # --start does cut the run

    listener, env = ros_env(_domain(1))
    listener.listen(REFERENCE, JointTrajectory)
    listener.listen(COMMAND, JointState)
    listener.listen(MEASUREMENT, JointState)
    rep, out, err = _replay(procs, env, bag, "--topics", REFERENCE, COMMAND, "--start", start_s, "--rate", 4,
                            "--wait-for-subscribers", 1, tmp_path=tmp_path)
    listener.spin_until(lambda: rep.poll() is not None
                        and all(len(listener.got[t]) >= n for t, n in expected.items()), 60.0)
    assert rep.wait(timeout=30) == 0, err.read_text()
    assert _summary_counts(out.read_text()) == expected, out.read_text()
    assert {t: len(listener.got[t]) for t in expected} == expected
    assert listener.got[MEASUREMENT] == []
    # the first reference replayed is the first one logged at or after the start
    first_ref = next(data for _, ns, data in src.messages({REFERENCE}) if ns >= start_ns)
    from rclpy.serialization import deserialize_message
    assert _stamp_ns(listener.got[REFERENCE][0]) == _stamp_ns(deserialize_message(first_ref, JointTrajectory))


# --------------------------------------------------------------------------- (c) a type that is not installed

def _tiny_bag(path: Path, monkeypatch, n: int = 40, period_ns: int = 10_000_000, t0_ns: int = 1_000_000_000_000):
    """A bag with /fake (fake_msgs/msg/Nope, not installed) and /lepex/valve_command, n each."""
    from rosbags.typesys import Stores, get_typestore

    from lepex_ros.bag import writer as bagmod

    real = bagmod.message_definition
    monkeypatch.setattr(bagmod, "message_definition",
                        lambda t: "int32 x\n" if t.startswith("fake_msgs/") else real(t))
    store = get_typestore(Stores.ROS2_JAZZY)
    JointState, Header, Time = (store.types[t] for t in ("sensor_msgs/msg/JointState", "std_msgs/msg/Header",
                                                          "builtin_interfaces/msg/Time"))
    empty = np.array([], dtype=np.float64)
    logs = []
    with bagmod.BagWriter(path, {"/fake": "fake_msgs/msg/Nope", COMMAND: "sensor_msgs/msg/JointState"}) as w:
        for k in range(n):
            t = t0_ns + k * period_ns
            w.write("/fake", t, b"\x00\x01\x00\x00" + struct.pack("<i", k))
            msg = JointState(header=Header(stamp=Time(sec=0, nanosec=k * 1000), frame_id=""), name=["valve"],
                             position=np.array([0.5 * k]), velocity=empty, effort=empty)
            w.write(COMMAND, t + 1000, bytes(store.serialize_cdr(msg, "sensor_msgs/msg/JointState")))
            logs += [t, t + 1000]
    return logs


def test_topic_of_an_uninstalled_type_is_skipped_with_a_warning(procs, ros_env, tmp_path, monkeypatch):
    from sensor_msgs.msg import JointState

    bag = tmp_path / "tiny"
    _tiny_bag(bag, monkeypatch)
    listener, env = ros_env(_domain(2))
    listener.listen(COMMAND, JointState)
    rep, out, err = _replay(procs, env, bag, "--rate", 2, "--wait-for-subscribers", 1, tmp_path=tmp_path)
    listener.spin_until(lambda: rep.poll() is not None and len(listener.got[COMMAND]) >= 40, 30.0)
    assert rep.wait(timeout=30) == 0, err.read_text()
    stderr = err.read_text()
    assert "/fake" in stderr and "fake_msgs/msg/Nope" in stderr and "not installed" in stderr, stderr
    assert _summary_counts(out.read_text()) == {COMMAND: 40}
    received = [m.position[0] for m in listener.got[COMMAND]]
    assert received == [0.5 * k for k in range(40)], received


# --------------------------------------------------------------------------- (d) signals

@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_stops_the_replay_promptly_with_exit_0(repo_root, procs, ros_env, tmp_path, sig):
    _, env = ros_env(_domain(3 + (sig == signal.SIGTERM)))
    bag = repo_root / "bags" / "paper_lockstep"
    src = BagSource.open(bag)
    head_s = (next(ns for _, ns, _ in src.messages({MEASUREMENT})) - src.start_ns) / 1e9   # /diagnostics only
    rep, out, err = _replay(procs, env, bag, "--loop", tmp_path=tmp_path)
    deadline = time.monotonic() + 30
    while "rate 1" not in out.read_text():          # the start line: publishing has begun
        assert rep.poll() is None and time.monotonic() < deadline, err.read_text()
        time.sleep(0.05)
    time.sleep(head_s + 1.0)                         # past the diagnostics-only head: loop topics flowing
    t0 = time.monotonic()
    rep.send_signal(sig)
    assert rep.wait(timeout=5) == 0, err.read_text()
    assert time.monotonic() - t0 < 2.0
    text = out.read_text()
    assert f"stopped by {sig.name}" in text and _summary_counts(text)[MEASUREMENT] > 0, text


# --------------------------------------------------------------------------- (e) /clock

@pytest.mark.parametrize("hz", [None, 50.0], ids=["per-message", "50Hz"])
def test_clock_publishes_the_recorded_log_time(procs, ros_env, tmp_path, monkeypatch, hz):
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    bag = tmp_path / "tiny"
    logs = _tiny_bag(bag, monkeypatch)
    listener, env = ros_env(_domain(5 + (hz is not None)))
    listener.listen("/clock", Clock)
    listener.listen(COMMAND, JointState)
    clock_args = ["--clock"] if hz is None else ["--clock", hz]
    rep, out, err = _replay(procs, env, bag, *clock_args, "--rate", 2, "--wait-for-subscribers", 1, "--delay", 1.0,
                            tmp_path=tmp_path)
    listener.spin_until(lambda: rep.poll() is not None and len(listener.got[COMMAND]) >= 40, 30.0)
    assert rep.wait(timeout=30) == 0, err.read_text()
    listener.spin_until(lambda: False, 0.3)
    clock = [m.clock.sec * 1_000_000_000 + m.clock.nanosec for m in listener.got["/clock"]]
    assert clock == sorted(clock) and clock, clock
    valve_logs = logs[1::2]
    if hz is None:
        # the /fake topic is skipped, so the clock steps to each replayed message's log time
        assert clock == valve_logs
    else:
        period = int(1e9 / hz)
        assert clock == list(range(logs[0], valve_logs[-1] + 1, period))
    assert _summary_counts(out.read_text())["/clock"] == len(clock)


@pytest.mark.parametrize("value", ["-0.001", "nan", "11"])
def test_bad_min_interval_is_refused_naming_it(repo_root, value, capsys):
    from lepex_ros.app.cli import main
    assert main(["replay", str(repo_root / "bags" / "paper_lockstep"), "--min-interval", value]) == 2
    err = capsys.readouterr().err
    assert "--min-interval" in err and "[0, 10] s" in err
