"""Recording faults: kill -9 of the recorder mid-run, an unwritable output directory, a disk that
fills up mid-run (docs/safety.md, "Recording faults").

Levels: BagWriter with an injected ENOSPC (a file object whose write fails), the recorder process
refusing an unwritable output_dir, the recorder node in this process with an injected ENOSPC, and
the real stack (separate processes, realtime) with the recorder killed / its disk (a 2 MiB-ish
tmpfs, skipped where mount is not permitted) full. Each ROS test has its own ROS_DOMAIN_ID
(230..232; the refusal tests and the in-process node test run one after the other in 232) with
localhost-only discovery, and every process is stopped by PID
(StackProcesses.stop / kill + wait).
"""
from __future__ import annotations

import errno
import json
import os
import signal
import struct
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from lepex_ros.app.cli import main as lepex_main
from lepex_ros.interfaces import (COMMAND_NAMES, ESTIMATE_NAMES, LOOP_TOPIC_TYPES, MEASUREMENT_NAMES,
                                  RECORDED_TOPICS, TRUTH_NAMES, qualified_topics)
# the contract names loop topics relative; the bags here hold them as named in the default namespace
LOOP_TOPIC_TYPES, RECORDED_TOPICS = qualified_topics(LOOP_TOPIC_TYPES), qualified_topics(RECORDED_TOPICS)
from lepex_ros.bag import writer as bagmod
from lepex_ros.bag.writer import (BagError, BagWriteError, BagWriter, McapRecordScan, read_mcap_messages_tolerant,
                               recover_bag, scan_mcap_records)

BIN = Path(sys.executable).parent
TS = get_typestore(Stores.ROS2_JAZZY)
JS, JT = "sensor_msgs/msg/JointState", "trajectory_msgs/msg/JointTrajectory"
MEAS, TRUTH, EST, REF, CMD = ("/lepex/measurement", "/lepex/sim_truth", "/lepex/estimate", "/lepex/reference",
                              "/lepex/valve_command")
# Fast DDS derives its ports from the domain id (7400 + 250 * id + offsets <= 65535): 232 is the
# highest usable id, so of the range given to these tests (230..249) only 230..232 work.
DOMAIN_KILL9, DOMAIN_DISK_FULL, DOMAIN_REFUSE, DOMAIN_NODE = 230, 231, 232, 232


# --------------------------------------------------------------------------- helpers

class ENOSPCFile:
    """Wraps the bag writer's raw file: writes go through until ``budget`` bytes, then the write is
    short (as the kernel does when the disk fills in the middle of a write) and the next one raises
    OSError(ENOSPC). ``budget=None``: unlimited, until set."""

    def __init__(self, raw, budget: int | None = None):
        self.raw, self.budget, self.failures = raw, budget, 0

    def write(self, data) -> int:
        view = memoryview(data)
        if self.budget is None:
            return self.raw.write(view)
        if self.budget <= 0:
            self.failures += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = self.raw.write(view[:self.budget])
        self.budget -= n
        return n

    def fileno(self) -> int:
        return self.raw.fileno()

    def close(self) -> None:
        self.raw.close()


def inject_enospc(writer: BagWriter, budget: int | None = None) -> ENOSPCFile:
    fake = ENOSPCFile(writer._stream._raw, budget)
    writer._stream._raw = fake
    return fake


def _header(ns: int):
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return TS.types["std_msgs/msg/Header"](stamp=TS.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                           frame_id="")


def _js(ns: int, names, position, velocity=(), effort=()) -> bytes:
    msg = TS.types[JS](header=_header(ns), name=list(names), position=np.asarray(position, dtype=float),
                       velocity=np.asarray(velocity, dtype=float), effort=np.asarray(effort, dtype=float))
    return bytes(TS.serialize_cdr(msg, JS))


def _jt(ns: int, r: float) -> bytes:
    point = TS.types["trajectory_msgs/msg/JointTrajectoryPoint"](
        positions=np.array([r]), velocities=np.array([0.0]), accelerations=np.array([0.0]),
        effort=np.array([], dtype=float), time_from_start=TS.types["builtin_interfaces/msg/Duration"](sec=0, nanosec=0))
    return bytes(TS.serialize_cdr(TS.types[JT](header=_header(ns), joint_names=["load_force"], points=[point]), JT))


def loop_messages(n: int):
    """(log ns, topic, CDR) of a synthetic lockstep run of n samples (stamps k T), in log order."""
    for k in range(n):
        ns, t = k * 1_000_000, k * 1e-3
        ref = 100.0 + 50.0 * np.sin(4 * np.pi * t)
        force, u = ref + np.sin(10 * np.pi * t), 5.0 * np.sin(2 * np.pi * t)
        log = 1_700_000_000_000_000_000 + ns
        yield log, MEAS, _js(ns, MEASUREMENT_NAMES, [0.1, 0.01, force + 0.1, 5e6, 2e6, u], [0.0, 0.0])
        yield log + 10_000, TRUTH, _js(ns, TRUTH_NAMES, [force, 0.0])
        yield log + 20_000, REF, _jt(ns, ref)
        yield log + 30_000, EST, _js(ns, ESTIMATE_NAMES, [force, 0.0], [0.0, 0.0], [0.0, 0.0])
        yield log + 40_000, CMD, _js(ns, COMMAND_NAMES, [u])


def metadata(bag: Path) -> dict:
    return yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]


def meta_counts(bag: Path) -> dict[str, int]:
    return {t["topic_metadata"]["name"]: t["message_count"] for t in metadata(bag)["topics_with_message_count"]}


def mcap_stream_read(path: Path) -> tuple[dict[int, int], int, str]:
    """With the mcap package's own StreamReader (CRCs checked): messages per channel id, complete
    chunks, and how reading ended (a cut file ends in EndOfFile, or struct.error inside a record)."""
    per_channel: dict[int, int] = {}
    chunks = 0
    with open(path, "rb") as fh:
        records = StreamReader(fh, skip_magic=False, emit_chunks=True, validate_crcs=True).records
        try:
            for record in records:
                if isinstance(record, Chunk):
                    chunks += 1
                    for inner in breakup_chunk(record, validate_crc=True):
                        if isinstance(inner, Message):
                            per_channel[inner.channel_id] = per_channel.get(inner.channel_id, 0) + 1
                elif isinstance(record, Message):
                    per_channel[record.channel_id] = per_channel.get(record.channel_id, 0) + 1
            end = "complete"
        except (McapError, struct.error) as exc:
            end = type(exc).__name__
    return per_channel, chunks, end


def tolerant_counts(path: Path) -> dict[str, int]:
    out: dict[str, int] = {}
    for topic, _, _ in read_mcap_messages_tolerant(path):
        out[topic] = out.get(topic, 0) + 1
    return out


def check_recovered(cut: Path, dst: Path, expected: dict[str, int]) -> None:
    """recover_bag gives a complete bag that rosbags and the seeking mcap reader read whole."""
    summary, scans = recover_bag(cut, dst)
    assert summary.error is None and not any(s.complete for s in scans)
    with Reader(dst) as reader:
        got = {c.topic: c.msgcount for c in reader.connections if c.msgcount}
        assert sum(1 for _ in reader.messages()) == sum(expected.values())
    assert got == {t: n for t, n in expected.items() if n}
    with open(summary.mcap_path, "rb") as fh:
        mcap_summary = make_reader(fh, validate_crcs=True).get_summary()
    assert mcap_summary.statistics.message_count == sum(expected.values())


def analyze(bag: Path, out: Path, capsys) -> tuple[dict, str]:
    """`lepex analyze BAG --json OUT`: exit 0, returns (metrics, stderr)."""
    capsys.readouterr()
    code = lepex_main(["analyze", str(bag), "--json", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 0, err
    return json.loads(out.read_text()), err


@pytest.fixture
def small_tmpfs(tmp_path):
    """A factory of tmpfs mounts (``size`` as mount(8) takes it); all unmounted in teardown.
    Skips the test when mounting is not permitted here."""
    mounts: list[Path] = []

    def make(size: str, *options: str) -> Path:
        d = tmp_path / f"tmpfs{len(mounts)}"
        d.mkdir()
        opts = ",".join([f"size={size}", *options])
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(d)], capture_output=True, text=True)
        if proc.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here (mount -t tmpfs -o {opts}: {proc.stderr.strip() or proc.returncode})")
        mounts.append(d)
        return d

    yield make
    for d in reversed(mounts):
        if subprocess.run(["umount", str(d)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(d)], capture_output=True)


def unwritable(kind: str, tmp_path: Path, small_tmpfs) -> tuple[Path, str]:
    """An output directory that cannot be created / written even as root, and the errno symbol."""
    if kind == "parent-is-a-file":
        (tmp_path / "a_file").write_text("x")
        return tmp_path / "a_file" / "bag", "ENOTDIR"
    if kind == "proc":
        return Path(f"/proc/lepex_no_such_dir_{uuid.uuid4().hex[:8]}") / "bag", "ENOENT"
    return small_tmpfs("64k", "ro"), "EROFS"        # an empty, read-only directory


UNWRITABLE = ("parent-is-a-file", "proc", "read-only-tmpfs")


# --------------------------------------------------------------------------- BagWriter

def test_bagwriter_enospc_mid_run_stops_and_keeps_completed_chunks(tmp_path, capsys):
    bag = tmp_path / "full"
    writer = BagWriter(bag, LOOP_TOPIC_TYPES, chunk_size=16 * 1024, flush_interval_s=None)
    fake = inject_enospc(writer, budget=120_000)          # several chunks, then the disk is full
    written = 0
    with pytest.raises(BagWriteError) as info:
        for log_ns, topic, data in loop_messages(3000):
            writer.write(topic, log_ns, data)
            written += 1
    exc = info.value
    assert exc.errno == errno.ENOSPC and exc.path == writer.mcap_path
    assert "No space left on device" in str(exc) and "ENOSPC" in str(exc) and str(writer.mcap_path) in str(exc)
    assert writer.failed and writer.error is exc and 0 < writer.durable_message_count < written
    failures = fake.failures
    with pytest.raises(BagWriteError):                     # no more writes
        writer.write(MEAS, 1, b"")
    writer.tick()                                          # a no-op once failed
    with pytest.raises(BagWriteError):
        writer.flush()
    assert fake.failures == failures

    # the partly written chunk was cut off: the file ends on a record boundary, after the last
    # completed chunk; metadata.yaml counts exactly what a reader finds
    scan = McapRecordScan(writer.mcap_path)
    n = sum(isinstance(r, Message) for r in scan_mcap_records(writer.mcap_path, scan))
    assert scan.good_offset == scan.size == writer.mcap_path.stat().st_size and "record boundary" in scan.reason
    assert n == writer.durable_message_count == metadata(bag)["message_count"]
    counts = tolerant_counts(writer.mcap_path)
    assert counts == {t: c for t, c in meta_counts(bag).items() if c} == writer.durable_counts
    per_channel, chunks, end = mcap_stream_read(writer.mcap_path)
    assert sum(per_channel.values()) == n and chunks == scan.n_chunks >= 3 and end == "EndOfFile"
    assert not list(bag.glob(".*.tmp"))

    summary = writer.close()                               # does not raise
    assert summary.error == str(exc) and summary.message_count == n and summary.counts == counts
    assert writer.close() == summary
    check_recovered(bag, tmp_path / "recovered", counts)

    m, err = analyze(bag, tmp_path / "m.json", capsys)
    assert m["bag_complete"] is False and m["n_samples_total"] == counts[MEAS]
    assert "warning" in err and writer.mcap_path.name in err, err


def test_bagwriter_metadata_write_failure_stops_and_never_overclaims(tmp_path, monkeypatch):
    """ENOSPC on the metadata.yaml rewrite (after a chunk landed): the writer fails the same way;
    the previous metadata.yaml stays (it counts fewer messages than are on disk, never more) and
    no temporary file is left behind."""
    bag = tmp_path / "meta_full"
    writer = BagWriter(bag, {MEAS: JS}, chunk_size=4096, flush_interval_s=None)
    real_open = open
    full = {"on": False}

    class FullFile:
        def __init__(self, fh):
            self.fh = fh

        def write(self, text):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

    def fake_open(path, *args, **kwargs):
        fh = real_open(path, *args, **kwargs)
        return FullFile(fh) if full["on"] and str(path).endswith(".tmp") else fh

    monkeypatch.setattr(bagmod, "open", fake_open, raising=False)
    msgs = [_js(k * 1_000_000, ["x"], [float(k)]) for k in range(400)]
    k = 0
    while writer.durable_message_count == 0:
        writer.write(MEAS, k, msgs[k])
        k += 1
    before = metadata(bag)["message_count"]
    assert before == writer.durable_message_count
    full["on"] = True
    with pytest.raises(BagWriteError) as info:
        for k in range(k, 400):
            writer.write(MEAS, k, msgs[k])
    assert info.value.errno == errno.ENOSPC and info.value.path.name == ".metadata.yaml.tmp"
    on_disk = sum(1 for _ in read_mcap_messages_tolerant(writer.mcap_path))
    assert metadata(bag)["message_count"] == before <= on_disk == writer.durable_message_count
    assert not list(bag.glob(".*.tmp"))
    assert writer.close().error


@pytest.mark.parametrize("kind", UNWRITABLE)
def test_bagwriter_refuses_an_unwritable_directory(kind, tmp_path, small_tmpfs):
    out, symbol = unwritable(kind, tmp_path, small_tmpfs)
    with pytest.raises(BagError) as info:
        BagWriter(out, {MEAS: JS})
    text = str(info.value)
    assert str(out) in text and symbol in text, text
    if kind == "read-only-tmpfs":
        assert list(out.iterdir()) == []


def test_bagwriter_disk_already_full_at_start_refuses_and_cleans_up(tmp_path, small_tmpfs):
    disk = small_tmpfs("64k")
    filler = disk / "filler"
    with open(filler, "wb", buffering=0) as fh:     # fill the disk
        with pytest.raises(OSError) as full:
            while True:
                fh.write(b"\0" * 4096)
    assert full.value.errno == errno.ENOSPC
    out = disk / "bag"
    with pytest.raises(BagError) as info:
        BagWriter(out, {MEAS: JS})
    assert "ENOSPC" in str(info.value) and str(out) in str(info.value), info.value
    assert not out.exists()            # what was created is removed again: a retry is not "not empty"
    filler.unlink()
    BagWriter(out, {MEAS: JS}).close()


# --------------------------------------------------------------------------- the recorder process

@pytest.fixture
def ros_env(monkeypatch):
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("RCUTILS_LOGGING_BUFFERED_STREAM", "0")
    return dict(os.environ)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("kind", UNWRITABLE)
def test_recorder_refuses_an_unwritable_output_dir(kind, tmp_path, small_tmpfs, ros_env):
    out, symbol = unwritable(kind, tmp_path, small_tmpfs)
    env = {**ros_env, "ROS_DOMAIN_ID": str(DOMAIN_REFUSE)}
    proc = subprocess.Popen([str(BIN / "bag_recorder"), "--ros-args", "-p", f"output_dir:={out}"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 2, err
    assert "bag_recorder: error:" in err and str(out) in err and symbol in err, err


# --------------------------------------------------------------------------- the recorder node (in process)

@pytest.mark.timeout(60)
def test_recorder_node_enospc_stops_recording_reports_error_and_stays_alive(tmp_path):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from lepex_ros.nodes.bag_recorder import BagRecorder, format_summary
    from lepex_ros.ros.node_utils import DIAGNOSTICS_QOS

    bag = tmp_path / "node_bag"
    ctx = Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_NODE)
    executor = SingleThreadedExecutor(context=ctx)
    recorder = None
    try:
        # nice 0: the node applies its scheduling to the whole process, here pytest's (nice 19, the
        # recorder's default, would stay with every later test and the processes it starts)
        recorder = BagRecorder(context=ctx, parameter_overrides=[
            Parameter("nice", value=0),
            Parameter("output_dir", value=str(bag)), Parameter("topics", value=[MEAS, "/diagnostics"]),
            Parameter("topic_types", value=[f"{MEAS}:{JS}", "/diagnostics:diagnostic_msgs/msg/DiagnosticArray"])])
        fake = inject_enospc(recorder.bag)        # unlimited until a budget is set
        peer = rclpy.create_node("recorder_fault_peer", context=ctx)
        pub = peer.create_publisher(JointState, MEAS, QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        statuses = []
        peer.create_subscription(DiagnosticArray, "/diagnostics",
                                 lambda m: statuses.extend(s for s in m.status if s.name == "bag_recorder"),
                                 DIAGNOSTICS_QOS)
        executor.add_node(recorder)
        executor.add_node(peer)

        def spin(seconds: float, until=lambda: False) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end and not until():
                executor.spin_once(timeout_sec=0.02)

        spin(10.0, lambda: pub.get_subscription_count() > 0)
        assert pub.get_subscription_count() == 1

        def publish(first: int, n: int) -> None:
            for i in range(first, first + n):
                msg = JointState(name=["x"], position=[float(i)])
                msg.header.stamp.nanosec = i
                pub.publish(msg)
                executor.spin_once(timeout_sec=0)

        publish(0, 200)
        spin(5.0, lambda: recorder.bag.durable_counts[MEAS] >= 200)   # the 1 s flush: a chunk on disk
        durable = recorder.bag.durable_counts[MEAS]
        assert durable == 200
        fake.budget = 100                      # the disk is (nearly) full: the next chunk fails
        publish(200, 200)
        spin(5.0, lambda: recorder.write_error is not None and any(s.level == DiagnosticStatus.ERROR for s in statuses))
        exc = recorder.write_error
        assert exc is not None and exc.errno == errno.ENOSPC and exc.path == recorder.bag.mcap_path
        error = next(s for s in statuses if s.level == DiagnosticStatus.ERROR)
        values = {kv.key: kv.value for kv in error.values}
        assert error.message.startswith("recording stopped:") and "No space left on device" in error.message
        assert str(recorder.bag.mcap_path) in error.message
        assert values["errno"] == f"{errno.ENOSPC} ENOSPC" and values["failed_path"] == str(recorder.bag.mcap_path)
        assert values["recording"] == "false" and int(values["messages_on_disk"]) == recorder.bag.durable_message_count

        # stays alive, takes nothing more, writes nothing more, keeps reporting ERROR
        spin(1.0, lambda: pub.get_subscription_count() == 0)
        assert pub.get_subscription_count() == 0
        failures, count = fake.failures, recorder.bag.message_count
        publish(400, 100)
        n_err = sum(s.level == DiagnosticStatus.ERROR for s in statuses)
        spin(1.5)
        assert fake.failures == failures and recorder.bag.message_count == count
        assert sum(s.level == DiagnosticStatus.ERROR for s in statuses) > n_err     # still reporting, 1 Hz

        summary = recorder.close()
        assert summary.error and "RECORDING FAILED" in format_summary(summary, [])
        on_disk = tolerant_counts(recorder.bag.mcap_path)
        assert on_disk.get(MEAS, 0) == summary.counts[MEAS] == meta_counts(bag)[MEAS] >= durable
        stamps = [log for topic, log, _ in read_mcap_messages_tolerant(recorder.bag.mcap_path) if topic == MEAS]
        assert stamps == sorted(stamps)
    finally:
        executor.shutdown()
        if recorder is not None:
            recorder.close()
            recorder.destroy_node()
        rclpy.try_shutdown(context=ctx)


# --------------------------------------------------------------------------- the real stack

def _stack(tmp_path: Path, record_dir: Path, duration_s: float, domain: int):
    from lepex_ros.core.params import load_config
    from lepex_ros.app.launch_spec import stack_spec
    from lepex_ros.app.run import ros_env as stack_env

    cfg = load_config(Path(__file__).resolve().parent.parent / "config" / "paper_rig.yaml")
    spec = stack_spec(cfg, scenario="paper", mode="realtime", duration_s=duration_s, record_dir=record_dir)
    return spec, spec.write_params_file(tmp_path / "params.yaml"), stack_env(domain)


class DiagLog:
    """Every /diagnostics status the monitor sees from now on, by node: (monotonic s, level, message, values)."""

    def __init__(self, monitor):
        from diagnostic_msgs.msg import DiagnosticArray

        from lepex_ros.ros.node_utils import DIAGNOSTICS_QOS

        self.by_node: dict[str, list] = {}
        monitor.node.create_subscription(DiagnosticArray, "/diagnostics", self._on, DIAGNOSTICS_QOS)

    def _on(self, msg) -> None:
        for st in msg.status:
            self.by_node.setdefault(st.name.split(":")[0], []).append(
                (time.monotonic(), st.level[0] if isinstance(st.level, bytes) else int(st.level), st.message,
                 {kv.key: kv.value for kv in st.values}))

    def driver(self) -> list:
        return self.by_node.get("hydraulic_driver", [])   # its status "hydraulic_driver: loop"


def _spin_until(monitor, procs, done, timeout_s: float, what: str, allow_dead=()) -> None:
    deadline = time.monotonic() + timeout_s
    while not done():
        monitor.executor.spin_once(timeout_sec=0.05)
        dead = [n for n in procs.dead() if n not in allow_dead]
        assert not dead, f"{dead} exited while waiting for {what}:\n" + "\n".join(procs.log_tail(n) for n in dead)
        assert time.monotonic() < deadline, f"no {what} within {timeout_s} s; driver: {monitor.driver_status}"


def _check_driver_kept_running(status: dict, diag: DiagLog, after_s: float, duration_s: float) -> None:
    """The driver ran to the end and finished safe, and reported no fault after ``after_s``."""
    assert status["finished"] == "true", status
    assert int(status["sample"]) >= round(duration_s / 1e-3) - 1, status
    assert float(status["applied_voltage_V"]) == 0.0 and status["_message"].startswith("duration reached"), status
    assert status["estop"] == "clear" and status["sensor_fault"] == "none", status
    later = [d for d in diag.driver() if d[0] > after_s]
    assert len(later) >= 2, "too few driver diagnostics after the fault"
    # no fault, e-stop or latched stop after it; an ERROR of the loop-statistics thresholds (late
    # commands, deadline misses of Python processes on a loaded 2-core machine) is a timing
    # verdict, not a reaction to the recorder, and allowed here
    for _, level, message, v in later:
        assert v.get("estop") == "clear" and v.get("sensor_fault", "none") == "none", (message, v)
        assert v.get("limit_fault", "none") == "none", (message, v)
        assert level < 2 or message.startswith("loop statistics"), message
    samples = [int(v["sample"]) for _, _, _, v in later if v.get("sample")]
    assert samples == sorted(samples) and samples[-1] > samples[0], samples    # kept sampling


@pytest.mark.timeout(240)
def test_kill_9_recorder_mid_run_stack_keeps_running_bag_recoverable(tmp_path, capsys):
    from lepex_ros.app.run import run_stack

    duration = 5.0
    bag = tmp_path / "bag"
    spec, params, env = _stack(tmp_path, bag, duration, DOMAIN_KILL9)
    seen: dict = {}

    def during(monitor, procs):
        diag = seen["diag"] = DiagLog(monitor)
        _spin_until(monitor, procs, lambda: int(monitor.driver_status.get("sample") or 0) >= 1500, 90,
                    "1.5 s of realtime samples")
        rec = procs.procs["bag_recorder"]
        rec.send_signal(signal.SIGKILL)
        rec.wait(10)
        seen["killed_at"] = time.monotonic()
        seen["killed_at_sample"] = int(monitor.driver_status["sample"])
        # the rest keeps running to the end (run_stack's own wait would count the recorder as a
        # node that exited early, so the wait for `finished` is done here)
        _spin_until(monitor, procs, lambda: monitor.driver_status.get("finished") == "true", 60,
                    "the end of the run", allow_dead=("bag_recorder",))
        seen["alive_at_end"] = [n for n, p in procs.procs.items() if p.poll() is None]
        seen["diag"] = diag

    status, _, codes = run_stack(spec, params, env, tmp_path / "logs", timeout_s=120, during=during)
    assert codes["bag_recorder"] == -signal.SIGKILL
    assert seen["alive_at_end"] == [n.name for n in spec.nodes if n.name != "bag_recorder"]
    assert all(c == 0 for n, c in codes.items() if n != "bag_recorder"), codes
    _check_driver_kept_running(status, seen["diag"], seen["killed_at"], duration)
    assert seen["killed_at_sample"] < int(status["sample"]) - 1000

    # the bag: every completed chunk readable, metadata.yaml never claims more
    mcap_file = bag / "bag_0.mcap"
    scan = McapRecordScan(mcap_file)
    n = sum(isinstance(r, Message) for r in scan_mcap_records(mcap_file, scan))
    assert not scan.complete and scan.n_chunks >= 1 and n > 0, scan
    assert scan.size - scan.good_offset <= 2 * bagmod.DEFAULT_CHUNK_SIZE, scan   # at most a partial record lost
    per_channel, chunks, end = mcap_stream_read(mcap_file)
    assert sum(per_channel.values()) == n and chunks == scan.n_chunks and end in ("EndOfFile", "error"), end
    counts = tolerant_counts(mcap_file)
    assert counts[MEAS] >= 500, counts         # killed after >= 1.5 s of samples; at most ~1 s is lost
    meta = meta_counts(bag)
    assert set(meta) == set(RECORDED_TOPICS)
    assert all(meta[t] <= counts.get(t, 0) for t in meta), (meta, counts)
    assert metadata(bag)["message_count"] <= n
    # rosbags 0.11.9's Reader needs the MCAP summary a killed recorder never wrote ("File end magic
    # is invalid"): the recovered copy is what it reads
    check_recovered(bag, tmp_path / "recovered", counts)

    m, err = analyze(bag, tmp_path / "m.json", capsys)
    assert m["bag_complete"] is False and m["mode"] == "realtime" and m["n_samples_total"] >= 500
    assert "warning" in err and mcap_file.name in err, err


@pytest.mark.timeout(240)
def test_disk_full_mid_run_recorder_stops_stays_alive_stack_unaffected(tmp_path, small_tmpfs, capsys):
    from lepex_ros.app.run import run_stack

    duration = 6.0
    disk = small_tmpfs("768k")   # a realtime recording is ~0.3 MB/s: full after ~2.5 s of the 6 s
    bag = disk / "bag"
    spec, params, env = _stack(tmp_path, bag, duration, DOMAIN_DISK_FULL)
    seen: dict = {}

    def during(monitor, procs):
        diag = seen["diag"] = DiagLog(monitor)

        def recorder_error():
            return any(level == 2 for _, level, _, _ in diag.by_node.get("bag_recorder", []))

        _spin_until(monitor, procs, recorder_error, 60, "the recorder's ERROR (disk full)")
        seen["error_at"] = time.monotonic()
        _spin_until(monitor, procs, lambda: monitor.driver_status.get("finished") == "true", 60, "the end of the run")
        seen["alive_at_end"] = [n for n, p in procs.procs.items() if p.poll() is None]

    status, _, codes = run_stack(spec, params, env, tmp_path / "logs", timeout_s=120, during=during)
    diag = seen["diag"]
    # the recorder stayed alive to the end, reported the fault, and exits 1 (recording incomplete)
    assert seen["alive_at_end"] == [n.name for n in spec.nodes]
    assert codes["bag_recorder"] == 1 and all(c == 0 for n, c in codes.items() if n != "bag_recorder"), codes
    _check_driver_kept_running(status, diag, seen["error_at"], duration)
    rec = diag.by_node["bag_recorder"]
    errors = [(m, v) for _, level, m, v in rec if level == 2]
    mcap_file = bag / "bag_0.mcap"
    message, values = errors[-1]
    assert "No space left on device" in message and str(mcap_file) in message, message
    assert values["errno"] == f"{errno.ENOSPC} ENOSPC" and values["failed_path"] == str(mcap_file)
    assert all(level == 2 for _, level, _, _ in rec[rec.index(next(r for r in rec if r[1] == 2)):]), \
        "the recorder reported OK again after the disk-full error"
    log = (tmp_path / "logs" / "bag_recorder.log").read_text()
    assert "recording stopped" in log and "ENOSPC" in log and "RECORDING FAILED" in log, log[-3000:]

    # the part written: cut after its last completed chunk, metadata.yaml consistent with it
    scan = McapRecordScan(mcap_file)
    n = sum(isinstance(r, Message) for r in scan_mcap_records(mcap_file, scan))
    assert scan.good_offset == scan.size and "record boundary" in scan.reason, scan
    counts = tolerant_counts(mcap_file)
    assert n == int(values["messages_on_disk"]) and counts[MEAS] > 100, (n, values)
    assert metadata(bag)["message_count"] <= n
    assert all(c <= counts.get(t, 0) for t, c in meta_counts(bag).items())
    assert not list(bag.glob(".*.tmp"))
    check_recovered(bag, tmp_path / "recovered", counts)
    m, err = analyze(bag, tmp_path / "m.json", capsys)
    assert m["bag_complete"] is False and m["n_samples_total"] > 100
    assert "warning" in err and mcap_file.name in err, err
