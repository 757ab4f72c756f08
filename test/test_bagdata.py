"""lepex_ros.analysis: load_run (rosbag2 + MCAP -> per-sample arrays) and run_metrics.

The bags are built here, as rosbags' own tests do: BagWriter (the recorder's writer) fed with CDR
produced by rosbags' Jazzy typestore from synthetic per-sample data with known values, so every
array and metric has a hand-computed expectation. No ROS needed.
"""
from __future__ import annotations

import json
import math
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from rosbags.typesys import Stores, get_typestore

from lepex_ros.analysis import MissingTopicsError, RunData, load_run, run_metrics
from lepex_ros.analysis.bagdata import MISSING_NS, scan_mcap
from lepex_ros.analysis.run_metrics import SIM_KEYS_NOT_FROM_BAG
from lepex_ros.bag.writer import BagWriter

TS = get_typestore(Stores.ROS2_JAZZY)
JS, JT = "sensor_msgs/msg/JointState", "trajectory_msgs/msg/JointTrajectory"
Time = TS.types["builtin_interfaces/msg/Time"]
Duration = TS.types["builtin_interfaces/msg/Duration"]
Header = TS.types["std_msgs/msg/Header"]
JointState = TS.types[JS]
JointTrajectory = TS.types[JT]
JointTrajectoryPoint = TS.types["trajectory_msgs/msg/JointTrajectoryPoint"]

MEAS, TRUTH, EST, REF, CMD = ("/lepex/measurement", "/lepex/sim_truth", "/lepex/estimate",
                              "/lepex/reference", "/lepex/valve_command")
TOPIC_TYPES = {MEAS: JS, TRUTH: JS, EST: JS, REF: JT, CMD: JS}
NAN = math.nan

N = 2000
T_NS = 1_000_000
WALL0 = 1_700_000_000_123_000_000          # a wall-clock epoch stamp [ns]
GAPS_AT = (400, 1200, 1700)               # the period ending at these samples is 1.6 ms
MISSING_CMD = (100, 900, 1500, N - 1)     # samples that get no command
LATE_BOTH = tuple(range(10, N - 1, 250))  # command 1.5 ms after the sample: after the next one
LATE_STAMP = tuple(range(130, N - 1, 250))  # 1.02 ms: after the next stamp, before its log time
MEAS_LOG_DELAY = 50_000                   # measurement reaches the recorder 50 us after its stamp


# --------------------------------------------------------------------------- CDR helpers

def _header(ns: int):
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return Header(stamp=Time(sec=sec, nanosec=nsec), frame_id="")


def joint_state(ns, names, position, velocity=(), effort=()) -> bytes:
    msg = JointState(header=_header(ns), name=list(names),
                     position=np.asarray(position, dtype=np.float64),
                     velocity=np.asarray(velocity, dtype=np.float64),
                     effort=np.asarray(effort, dtype=np.float64))
    return TS.serialize_cdr(msg, JS)


def trajectory(ns, r, rd, rdd) -> bytes:
    point = JointTrajectoryPoint(positions=np.array([r]), velocities=np.array([rd]),
                                 accelerations=np.array([rdd]), effort=np.array([], dtype=np.float64),
                                 time_from_start=Duration(sec=0, nanosec=0))
    msg = JointTrajectory(header=_header(ns), joint_names=["load_force"], points=[point])
    return TS.serialize_cdr(msg, JT)


# --------------------------------------------------------------------------- synthetic run

@dataclass
class Synthetic:
    lockstep: bool
    stamps: np.ndarray        # int64 ns
    wall: np.ndarray          # int64 ns: the wall-clock instant of each sample
    cmd_latency: np.ndarray   # int64 ns after `wall`
    has_cmd: np.ndarray
    v: dict                   # field name -> float array (N)

    def log(self, topic: str) -> np.ndarray:
        offsets = {MEAS: MEAS_LOG_DELAY, TRUTH: 60_000, REF: 70_000, EST: 120_000}
        if topic == CMD:
            return self.wall + self.cmd_latency
        return self.wall + offsets[topic]


def synthetic(lockstep: bool) -> Synthetic:
    k = np.arange(N)
    shift = np.zeros(N, dtype=np.int64)
    for g in GAPS_AT:
        shift[g:] += 600_000
    wall = WALL0 + k.astype(np.int64) * T_NS + shift
    stamps = k.astype(np.int64) * T_NS if lockstep else wall.copy()
    lat = 200_000 + 1_000 * (k % 97)
    lat[list(LATE_BOTH)] = 1_500_000
    lat[list(LATE_STAMP)] = 1_020_000
    has_cmd = np.ones(N, dtype=bool)
    has_cmd[list(MISSING_CMD)] = False
    t = k * 1e-3
    w = 2 * np.pi
    ref = 100 + 50 * np.sin(w * 2 * t)
    err = 3 * np.sin(w * 5 * t)
    err[300] = 40.0                               # before the evaluation window
    force_true = ref + err
    u_applied = 8 * np.sin(w * 1 * t)
    u_applied[[700, 701, 1800]] = [10.0, -10.0, 10.0]   # saturated
    u_cmd = np.append(u_applied[1:], 0.0)         # the command for [t_k+1, t_k+2)
    spool_true = 1e-3 * np.sin(w * 3 * t)
    v = {
        "joint_angle_rad": 0.2 * np.sin(t),
        "cylinder_position_m": 0.01 * np.cos(t),
        "force_meas_N": force_true + 0.5 * np.cos(w * 7 * t),
        "pressure_A_Pa": 5e6 + 1e3 * k,
        "pressure_B_Pa": 2e6 - 5e2 * k,
        "u_applied_V": u_applied,
        "joint_velocity_rad_s": 0.2 * np.cos(t),
        "cylinder_velocity_m_s": -0.01 * np.sin(t),
        "force_true_N": force_true,
        "spool_true_A": spool_true,
        "force_hat_N": force_true + 0.2 * np.sin(w * 11 * t),
        "spool_hat_A": spool_true + 1e-5,
        "residual_force_N_s": 10 * np.sin(t),
        "residual_spool_A_s": 1e-3 * np.cos(t),
        "innovation_N": 0.01 * k,
        "residual_force_accel_N_s2": -0.5 * k,
        "ref_N": ref,
        "ref_rate_N_s": 50 * w * 2 * np.cos(w * 2 * t),
        "ref_accel_N_s2": -50 * (w * 2) ** 2 * np.sin(w * 2 * t),
        "u_cmd_V": u_cmd,
    }
    return Synthetic(lockstep, stamps, wall, lat.astype(np.int64), has_cmd, v)


def run_messages(s: Synthetic, topics) -> list[tuple[int, str, bytes]]:
    """(log time, topic, CDR) of every message, in log-time order (as a recorder writes them)."""
    v = s.v
    out = []
    for k in range(N):
        ns = int(s.stamps[k])
        per = {
            MEAS: lambda: joint_state(ns, ["ankle", "cylinder", "load_force", "pressure_A", "pressure_B", "valve"],
                                      [v["joint_angle_rad"][k], v["cylinder_position_m"][k], v["force_meas_N"][k],
                                       v["pressure_A_Pa"][k], v["pressure_B_Pa"][k], v["u_applied_V"][k]],
                                      [v["joint_velocity_rad_s"][k], v["cylinder_velocity_m_s"][k],
                                       NAN, NAN, NAN, NAN]),
            TRUTH: lambda: joint_state(ns, ["load_force", "spool"], [v["force_true_N"][k], v["spool_true_A"][k]]),
            EST: lambda: joint_state(ns, ["load_force", "spool"], [v["force_hat_N"][k], v["spool_hat_A"][k]],
                                     [v["residual_force_N_s"][k], v["residual_spool_A_s"][k]],
                                     [v["innovation_N"][k], v["residual_force_accel_N_s2"][k]]),
            REF: lambda: trajectory(ns, v["ref_N"][k], v["ref_rate_N_s"][k], v["ref_accel_N_s2"][k]),
            CMD: lambda: joint_state(ns, ["valve"], [v["u_cmd_V"][k]]),
        }
        for topic in topics:
            if topic == CMD and not s.has_cmd[k]:
                continue
            out.append((int(s.log(topic)[k]), topic, per[topic]()))
    out.sort(key=lambda m: m[0])
    return out


def write_bag(path: Path, messages, topics, *, chunk_size=256 * 1024) -> Path:
    with BagWriter(path, {t: TOPIC_TYPES[t] for t in topics}, chunk_size=chunk_size,
                   flush_interval_s=None) as bag:
        for log_ns, topic, data in messages:
            bag.write(topic, log_ns, data)
    return path


ALL = (MEAS, TRUTH, EST, REF, CMD)
NO_TRUTH = (MEAS, EST, REF, CMD)


@pytest.fixture(scope="module")
def rt(tmp_path_factory):
    """A realtime run (wall-clock stamps) with truth, in small chunks (for the truncation tests)."""
    s = synthetic(lockstep=False)
    path = write_bag(tmp_path_factory.mktemp("rt") / "run", run_messages(s, ALL), ALL, chunk_size=32 * 1024)
    return s, path


@pytest.fixture(scope="module")
def ls(tmp_path_factory):
    """A lockstep run (stamps k T, recorder on the wall clock) without /lepex/sim_truth."""
    s = synthetic(lockstep=True)
    return s, write_bag(tmp_path_factory.mktemp("ls") / "run", run_messages(s, NO_TRUTH), NO_TRUTH)


def _expected_t(s: Synthetic) -> np.ndarray:
    return (s.stamps - s.stamps[0]) / 1e9


def _rms(x):
    return math.sqrt(sum(e * e for e in x) / len(x))


# --------------------------------------------------------------------------- load_run

def test_arrays_equal_the_synthetic_values(rt):
    s, path = rt
    run = load_run(path)
    assert isinstance(run, RunData)
    assert run.source == "rosbags" and run.complete
    assert run.warnings == [f"/lepex/valve_command: {len(MISSING_CMD)} of {N} samples have no message (NaN there)"]
    assert run.mode == "realtime" and run.stamp_clock == run.log_clock == "wall"
    assert len(run) == N
    np.testing.assert_array_equal(run.samples, s.stamps)
    assert run.samples.dtype == np.int64
    for name, expected in s.v.items():
        got = run[name]
        assert got.dtype == np.float64, name
        if name == "u_cmd_V":
            np.testing.assert_array_equal(got[s.has_cmd], expected[s.has_cmd])
            assert np.isnan(got[~s.has_cmd]).all()
        else:
            np.testing.assert_array_equal(got, expected, err_msg=name)
    np.testing.assert_array_equal(run.t_s, _expected_t(s))
    assert run.t_s[0] == 0.0 and np.isnan(run.period_s[0])
    np.testing.assert_allclose(run.period_s[1:], np.diff(s.stamps) / 1e9, rtol=0, atol=1e-15)
    assert run.period_s[GAPS_AT[0]] == pytest.approx(1.6e-3, abs=1e-12)
    np.testing.assert_array_equal(run.has_command, s.has_cmd)
    assert run.has_truth and run.has_estimate.all() and run.has_reference.all()
    np.testing.assert_array_equal(run.measurement_log_ns, s.log(MEAS))
    np.testing.assert_array_equal(run.command_log_ns[s.has_cmd], s.log(CMD)[s.has_cmd])
    assert (run.command_log_ns[~s.has_cmd] == MISSING_NS).all()
    # realtime: the stamp-based latency is the true one (command arrival - sampling instant)
    lat = s.cmd_latency / 1e9
    np.testing.assert_allclose(run.latency_stamp_s[s.has_cmd], lat[s.has_cmd], rtol=0, atol=1e-15)
    np.testing.assert_allclose(run.latency_log_s[s.has_cmd], lat[s.has_cmd] - MEAS_LOG_DELAY / 1e9,
                               rtol=0, atol=1e-15)
    assert run.latency_source == "stamp"
    np.testing.assert_array_equal(run.sample_to_command_latency_s, run.latency_stamp_s)
    assert np.isnan(run.latency_s[~s.has_cmd]).all()
    d = run.as_dict()
    assert d["stamp_ns"] is run.samples and set(d) == {"stamp_ns", *run.fields}
    assert all(len(a) == N for a in d.values())
    assert run.topic_counts == {MEAS: N, TRUTH: N, EST: N, REF: N, CMD: N - len(MISSING_CMD)}


def test_metrics_equal_hand_computed_ones(rt):
    s, path = rt
    m = run_metrics(load_run(path), eval_start_s=1.0, u_limit_V=10.0, sample_period_s=1e-3)
    json.dumps(m)
    t = _expected_t(s)
    err = s.v["force_true_N"] - s.v["ref_N"]                  # the truth is recorded
    window = [e for tk, e in zip(t, err) if tk >= 1.0]
    assert m["error_source"] == "sim_truth"
    assert m["max_abs_error_N"] == pytest.approx(max(abs(e) for e in window), abs=1e-12)
    assert m["rms_error_N"] == pytest.approx(_rms(window), abs=1e-12)
    assert m["max_abs_error_all_N"] == pytest.approx(40.0, abs=1e-12)        # the spike at k = 300
    assert m["peak_abs_u_V"] == 10.0
    assert m["saturation_fraction"] == pytest.approx(3 / N)
    assert m["eval_start_s"] == 1.0 and m["n_samples"] == N and m["n_samples_total"] == N
    obs_w = [h - f for tk, h, f in zip(t, s.v["force_hat_N"], s.v["force_true_N"]) if tk >= 1.0]
    assert m["observer_rms_error_FL_N"] == pytest.approx(_rms(obs_w), abs=1e-12)
    assert m["observer_rms_error_xv_A"] == pytest.approx(1e-5, rel=1e-9)
    # timing: 3 periods of 1.6 ms among N - 1
    assert m["deadline_miss_ratio"] == pytest.approx(len(GAPS_AT) / (N - 1))
    assert m["period_max_ms"] == pytest.approx(1.6, abs=1e-9)
    # late: k = 0..N-2 with the command missing or logged after the next sample's stamp
    late_stamp = late_log = 0
    for k in range(N - 1):
        if not s.has_cmd[k]:
            late_stamp += 1
            late_log += 1
            continue
        arrival = s.wall[k] + s.cmd_latency[k]
        late_stamp += arrival > s.stamps[k + 1]
        late_log += arrival > s.wall[k + 1] + MEAS_LOG_DELAY
    assert late_stamp == 3 + len(LATE_BOTH) + len(LATE_STAMP)
    assert late_log == 3 + len(LATE_BOTH)
    assert m["late_command_ratio"] == pytest.approx(late_stamp / (N - 1))
    assert m["n_late_commands"] == late_stamp
    assert m["late_command_ratio_log"] == pytest.approx(late_log / (N - 1))
    assert m["n_missing_commands"] == len(MISSING_CMD)
    # latency percentiles (linear interpolation between closest ranks), in ms
    lat_ms = sorted(s.cmd_latency[k] / 1e6 for k in range(N) if s.has_cmd[k])

    def pct(q):
        pos = q / 100 * (len(lat_ms) - 1)
        lo = int(math.floor(pos))
        hi = min(lo + 1, len(lat_ms) - 1)
        return lat_ms[lo] + (lat_ms[hi] - lat_ms[lo]) * (pos - lo)

    lat = m["sample_to_command_latency_ms"]
    assert m["latency_source"] == "stamp"
    assert lat["n"] == N - len(MISSING_CMD)
    assert lat["max"] == pytest.approx(1.5, abs=1e-9)
    assert lat["p50"] == pytest.approx(pct(50), abs=1e-9)
    assert lat["p99"] == pytest.approx(pct(99), abs=1e-9)


def test_lockstep_latency_from_log_times_and_measured_force(ls):
    s, path = ls
    run = load_run(path)
    assert run.mode == "lockstep" and run.stamp_clock == "sim" and run.log_clock == "wall"
    assert run.warnings == [f"/lepex/valve_command: {len(MISSING_CMD)} of {N} samples have no message (NaN there)"]
    np.testing.assert_array_equal(run.samples, np.arange(N) * T_NS)
    assert not run.has_truth and np.isnan(run.force_true_N).all() and np.isnan(run.spool_true_A).all()
    assert run.latency_source == "log"
    np.testing.assert_array_equal(run.latency_s, run.latency_log_s)
    expected = (s.cmd_latency - MEAS_LOG_DELAY) / 1e9
    np.testing.assert_allclose(run.latency_s[s.has_cmd], expected[s.has_cmd], rtol=0, atol=1e-15)
    m = run_metrics(run)
    err = s.v["force_meas_N"] - s.v["ref_N"]       # no truth: the measured force
    t = np.arange(N) * 1e-3
    assert m["error_source"] == "measurement"
    assert m["rms_error_N"] == pytest.approx(_rms(err[t >= 1.0]), abs=1e-12)
    assert m["observer_rms_error_xv_A"] is None
    assert m["deadline_miss_ratio"] == 0.0                       # stamps exactly k T
    # lockstep: only a missing command is late (sample k+1 waits for command k); the log-time
    # comparison is reported on the side
    assert m["late_command_ratio"] == pytest.approx(3 / (N - 1))
    assert m["late_command_ratio_log"] == pytest.approx((3 + len(LATE_BOTH)) / (N - 1))
    assert m["sample_to_command_latency_ms"]["max"] == pytest.approx(1.45, abs=1e-9)


def test_missing_reference_raises_naming_it(tmp_path):
    s = synthetic(lockstep=False)
    topics = (MEAS, TRUTH, EST, CMD)
    path = write_bag(tmp_path / "noref", run_messages(s, topics), topics)
    with pytest.raises(MissingTopicsError) as info:
        load_run(path)
    assert info.value.missing == (REF,)
    assert REF in str(info.value) and str(path) in str(info.value)
    # listed in the bag, but no message: also missing, and said so
    path2 = write_bag(tmp_path / "emptyref", run_messages(s, topics), ALL)
    with pytest.raises(MissingTopicsError, match="/lepex/reference \\(listed, but no message\\)"):
        load_run(path2)
    # but optional when the caller says so
    run = load_run(path, required=(MEAS, CMD))
    assert np.isnan(run.ref_N).all() and not run.has_reference.any()


def _complete_chunks_end_log_time(mcap: Path, cut: int) -> int:
    with open(mcap, "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    done = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
    assert done, "the cut must leave at least one complete chunk"
    return max(c.message_end_time for c in done)


def _cut_points(mcap: Path) -> dict[str, int]:
    """Byte offsets to cut at: the middle of the chunk around 60 % of the file, just inside the
    message-index records that follow that chunk, and exactly at the end of that chunk's indexes."""
    size = mcap.stat().st_size
    with open(mcap, "rb") as fh:
        summary = make_reader(fh).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    target = int(size * 0.6)
    chunk = next(c for c in chunks if c.chunk_start_offset + c.chunk_length > target)
    end = chunk.chunk_start_offset + chunk.chunk_length
    return {"mid_chunk": chunk.chunk_start_offset + chunk.chunk_length // 2,
            "in_message_index": end + 20,
            "record_boundary": end + chunk.message_index_length}


@pytest.mark.parametrize("where", ["mid_chunk", "in_message_index", "record_boundary"])
@pytest.mark.parametrize("metadata", ["zero_counts", "absent"])
def test_truncated_mcap_loads_up_to_the_cut(rt, tmp_path, where, metadata):
    s, path = rt
    crashed = tmp_path / "crashed"
    shutil.copytree(path, crashed)
    mcap = next(crashed.glob("*.mcap"))
    cut = _cut_points(mcap)[where]
    assert 0.5 * mcap.stat().st_size < cut < 0.8 * mcap.stat().st_size
    last_log = _complete_chunks_end_log_time(mcap, cut)
    with open(mcap, "r+b") as fh:
        fh.truncate(cut)
    meta_path = crashed / "metadata.yaml"
    if metadata == "absent":
        meta_path.unlink()
    else:   # as a crashed recorder leaves it: counts never updated
        meta = yaml.safe_load(meta_path.read_text())
        info = meta["rosbag2_bagfile_information"]
        info["message_count"] = 0
        info["files"][0]["message_count"] = 0
        for entry in info["topics_with_message_count"]:
            entry["message_count"] = 0
        meta_path.write_text(yaml.safe_dump(meta))

    run = load_run(crashed)
    assert run.source == "mcap-stream" and not run.complete
    cut_warnings = [w for w in run.warnings if mcap.name in w and "byte" in w]
    assert cut_warnings, run.warnings
    if where != "record_boundary":
        assert f"of {cut} bytes" in cut_warnings[0]
    # exactly the messages of the complete chunks (messages are written in log-time order)
    meas_log = s.log(MEAS)
    kept = meas_log <= last_log
    assert 0 < kept.sum() < N
    np.testing.assert_array_equal(run.samples, s.stamps[kept])
    n = int(kept.sum())
    for name in ("force_meas_N", "u_applied_V", "pressure_A_Pa", "cylinder_velocity_m_s"):
        np.testing.assert_array_equal(run[name], s.v[name][:n])
    for topic, has, name in ((EST, run.has_estimate, "force_hat_N"), (REF, run.has_reference, "ref_N"),
                             (TRUTH, run.has_truth, "force_true_N")):
        expect = s.log(topic)[:n] <= last_log
        np.testing.assert_array_equal(has, expect, err_msg=topic)
        np.testing.assert_array_equal(run[name][has], s.v[name][:n][has])
    expect_cmd = s.has_cmd[:n] & (s.log(CMD)[:n] <= last_log)
    np.testing.assert_array_equal(run.has_command, expect_cmd)
    np.testing.assert_array_equal(run.u_cmd_V[expect_cmd], s.v["u_cmd_V"][:n][expect_cmd])
    m = run_metrics(run)           # metrics of the part that survived, no crash
    assert m["bag_complete"] is False and m["n_samples_total"] == n


def test_scan_of_a_complete_file_reads_everything(rt):
    s, path = rt
    seen = []
    scan = scan_mcap(next(path.glob("*.mcap")), lambda topic, log, data: seen.append(topic))
    assert scan.complete and scan.data_complete and scan.reason == ""
    assert scan.n_messages == len(seen) == 5 * N - len(MISSING_CMD)


def test_repeated_off_grid_and_malformed_messages(tmp_path):
    n = 20
    msgs = []
    names = ["ankle", "cylinder", "load_force", "pressure_A", "pressure_B", "valve"]
    for k in range(n):
        ns, log = k * T_NS, WALL0 + k * T_NS
        msgs.append((log, MEAS, joint_state(ns, names, [0, 0, float(k), 0, 0, 1.0], [0, 0, NAN, NAN, NAN, NAN])))
        msgs.append((log + 1, EST, joint_state(ns, ["load_force", "spool"], [float(k), 0.0], [0, 0], [0, 0])))
        msgs.append((log + 2, REF, trajectory(ns, 10.0 * k, 0.0, 0.0)))
        msgs.append((log + 3, CMD, joint_state(ns, ["valve"], [0.1 * k])))
    # lockstep re-publication of sample 5 (same stamp, now 0 V held): replaces the first one
    msgs.append((WALL0 + 5 * T_NS + 500, MEAS, joint_state(5 * T_NS, names, [0, 0, 5.0, 0, 0, 0.0],
                                                           [0, 0, NAN, NAN, NAN, NAN])))
    # a second command for sample 5: the driver applied the first one
    msgs.append((WALL0 + 5 * T_NS + 600, CMD, joint_state(5 * T_NS, ["valve"], [99.0])))
    # a command for a sample that is not in the bag, and one with a broken layout
    msgs.append((WALL0 + 30 * T_NS, CMD, joint_state(999 * T_NS, ["valve"], [1.0])))
    msgs.append((WALL0 + 7 * T_NS + 700, CMD, joint_state(8 * T_NS, ["wrong"], [1.0])))
    msgs.sort(key=lambda m: m[0])
    path = write_bag(tmp_path / "odd", msgs, NO_TRUTH)
    run = load_run(path)
    assert len(run) == n
    assert run.u_applied_V[5] == 0.0 and run.u_applied_V[4] == 1.0
    assert run.u_cmd_V[5] == pytest.approx(0.5) and run.u_cmd_V[8] == pytest.approx(0.8)
    text = "\n".join(run.warnings)
    assert "/lepex/measurement: 1 message(s) repeat a stamp" in text
    assert "/lepex/valve_command: 1 message(s) repeat a stamp; the first" in text
    assert "/lepex/valve_command: 1 message(s) with a stamp of no recorded measurement" in text
    assert "/lepex/valve_command: 1 of 23 message(s) could not be decoded" in text
    # the run is shorter than eval_start_s: evaluated whole, as lepex sim does
    m = run_metrics(run)
    assert m["eval_start_s"] == 0.0 and m["n_samples"] == n


def test_to_dataframe_or_a_clear_import_error(rt, monkeypatch):
    run = load_run(rt[1])
    try:
        import pandas  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="needs pandas.*pip install pandas"):
            run.to_dataframe()
    else:
        df = run.to_dataframe()
        assert len(df) == N and df.index.name == "stamp_ns"
        assert set(df.columns) == set(run.fields)
        np.testing.assert_array_equal(df["force_meas_N"].to_numpy(), run.force_meas_N)
    monkeypatch.setitem(sys.modules, "pandas", None)      # import pandas -> ImportError
    with pytest.raises(ImportError, match="needs pandas.*as_dict"):
        run.to_dataframe()


def test_no_rclpy_needed(rt):
    """The analysis package must not pull in rclpy (it runs where ROS is not installed)."""
    import subprocess
    code = ("import sys, lepex_ros.analysis as a; a.load_run(sys.argv[1]); "
            "assert 'rclpy' not in sys.modules, 'rclpy imported'")
    subprocess.run([sys.executable, "-c", code, str(rt[1])], check=True)


def test_lockstep_bag_metrics_equal_lepex_sim(tmp_path):
    """A lockstep bag holding exactly what lepex sim computes gives lepex sim's metrics."""
    from lepex_ros.core.params import Config
    from lepex_ros.core.scenarios import get_scenario
    from lepex_ros.core.sim import run_closed_loop

    cfg = Config()
    res = run_closed_loop(cfg, get_scenario("robust"), "adaptive", duration_s=1.5)
    tr, T = res.trace, cfg.loop.sample_period_s
    names = ["ankle", "cylinder", "load_force", "pressure_A", "pressure_B", "valve"]
    msgs = []
    for k in range(tr["t_s"].size):
        ns, log = k * T_NS, WALL0 + k * 1_300_000
        msgs.append((log, MEAS, joint_state(ns, names, [tr["joint_angle_rad"][k], 0, tr["force_meas_N"][k], 0, 0,
                                                         tr["u_V"][k]],
                                            [0, tr["cylinder_velocity_m_s"][k], NAN, NAN, NAN, NAN])))
        msgs.append((log + 10_000, TRUTH, joint_state(ns, ["load_force", "spool"], [tr["force_N"][k], tr["spool_A"][k]])))
        msgs.append((log + 20_000, EST, joint_state(ns, ["load_force", "spool"],
                                                    [tr["force_hat_N"][k], tr["spool_hat_A"][k]], [0, 0], [0, 0])))
        msgs.append((log + 30_000, REF, trajectory(ns, tr["ref_N"][k], 0.0, 0.0)))
        msgs.append((log + 300_000, CMD, joint_state(ns, ["valve"], [tr["u_cmd_V"][k]])))
    path = write_bag(tmp_path / "lockstep", msgs, ALL)
    m = run_metrics(load_run(path), eval_start_s=cfg.loop.eval_start_s,
                    u_limit_V=cfg.plant.valve_voltage_limit_V, sample_period_s=T)
    sim = res.metrics
    common = set(sim) & set(m)
    assert set(sim) - common == set(SIM_KEYS_NOT_FROM_BAG)
    for key in sorted(common):
        if isinstance(sim[key], float):
            assert m[key] == pytest.approx(sim[key], rel=1e-12, abs=1e-9), key
        else:
            assert m[key] == sim[key], key
    assert m["error_source"] == "sim_truth" and m["mode"] == "lockstep"
    assert m["sample_to_command_latency_ms"]["max"] == pytest.approx(0.3)


# --------------------------------------------------------------------------- reference previews

def preview_cdr(start_ns, r, rd, rdd, period_ns=T_NS) -> bytes:
    """A preview serialized by rosbags (its own CDR writer, not ours)."""
    points = [JointTrajectoryPoint(positions=np.array([a]), velocities=np.array([b]), accelerations=np.array([c]),
                                   effort=np.array([], dtype=np.float64),
                                   time_from_start=Duration(sec=(i * period_ns) // 10**9, nanosec=(i * period_ns) % 10**9))
              for i, (a, b, c) in enumerate(zip(r, rd, rdd))]
    return TS.serialize_cdr(JointTrajectory(header=_header(start_ns), joint_names=["load_force"], points=points), JT)


def _preview_run(lockstep: bool, n=700, stop_at=450, switch_at=200):
    """Samples with measurement, estimate, command; a preview every 20 samples from the newest stamp
    (101 points of 100 sin(2 pi 2 t) on the grid), a switch to another profile starting 2 samples after
    sample ``switch_at``, no preview after ``stop_at`` (the reference node died)."""
    from lepex_ros.interfaces import PreviewEncoder

    rng = np.random.default_rng(11)
    k = np.arange(n)
    jitter = np.zeros(n, dtype=np.int64) if lockstep else rng.integers(-150_000, 150_001, n)
    jitter[0] = 0
    stamps = (k * T_NS if lockstep else WALL0 + k * T_NS + jitter).astype(np.int64)
    t0 = int(stamps[0])
    w = 2 * np.pi * 2

    def profile(ns, switched):
        t = (np.asarray(ns) - t0) / 1e9
        amp, off = (60.0, 20.0) if switched else (100.0, 0.0)
        return off + amp * np.sin(w * t), amp * w * np.cos(w * t), -amp * w * w * np.sin(w * t)

    enc = PreviewEncoder(101, T_NS)
    names = ["ankle", "cylinder", "load_force", "pressure_A", "pressure_B", "valve"]
    msgs, previews = [], []            # previews: (start, r, rd, rdd) in publication (log) order
    for i in range(n):
        ns, log = int(stamps[i]), WALL0 + i * T_NS + 50_000
        msgs.append((log, MEAS, joint_state(ns, names, [0, 0, 1.0, 0, 0, 0.5], [0, 0, NAN, NAN, NAN, NAN])))
        msgs.append((log + 100_000, EST, joint_state(ns, ["load_force", "spool"], [1.0, 0.0], [0, 0], [0, 0])))
        msgs.append((log + 300_000, CMD, joint_state(ns, ["valve"], [0.1])))
        starts = []
        if i % 20 == 0 and i < stop_at:
            starts.append((ns, i > switch_at))
        if i == switch_at:
            starts.append((ns + 2 * T_NS, True))
        for j, (start, switched) in enumerate(starts):
            r, rd, rdd = profile(start + np.arange(101) * T_NS, switched)
            data = enc.encode(start, r, rd, rdd) if len(previews) % 2 else preview_cdr(start, r, rd, rdd)
            msgs.append((log + 200_000 + j, REF, data))
            previews.append((start, r, rd, rdd))
    msgs.sort(key=lambda m: m[0])
    return stamps, previews, msgs


@pytest.mark.parametrize("lockstep", [False, True], ids=["realtime", "lockstep"])
def test_preview_bag_gives_the_controller_rule(tmp_path, lockstep):
    """A bag of previews: the reference of every sample is what the controller computes from them
    (PreviewRing.sample, bit for bit), NaN past the last preview; a switch applies from its start."""
    from lepex_ros.interfaces import Preview, PreviewRing

    stamps, previews, msgs = _preview_run(lockstep)
    path = write_bag(tmp_path / "previews", msgs, NO_TRUTH)
    run = load_run(path)
    assert len(run) == stamps.size and run.topic_counts[REF] == len(previews)
    ring = PreviewRing(size=len(previews))
    for start, r, rd, rdd in previews:
        ring.spare().set_points(start, T_NS, r, rd, rdd)
        ring.commit()
    covered = 0
    for i, ns in enumerate(stamps.tolist()):
        status, want = ring.sample(ns)
        got = (run.ref_N[i], run.ref_rate_N_s[i], run.ref_accel_N_s2[i])
        if status == ring.COVERED:
            covered += 1
            assert got == want and run.has_reference[i], i           # the controller's floats exactly
        else:
            assert np.isnan(got).all() and not run.has_reference[i], i
    # the last preview starts at sample 440 and covers 100 more: samples 541.. have none
    assert covered == 541 and not run.has_reference[541:].any()
    assert f"{REF}: {stamps.size - 541} of {stamps.size} samples are covered by no preview (NaN there)" in run.warnings
    if lockstep:     # on the grid: exactly the profile's points
        t = stamps / 1e9
        np.testing.assert_array_equal(run.ref_N[:200], 100.0 * np.sin(2 * np.pi * 2 * t[:200]))
    # before the switch's start (sample 202) the old profile, from there on the new one
    assert abs(run.ref_N[201] - 100 * np.sin(2 * np.pi * 2 * (stamps[201] - stamps[0]) / 1e9)) < 1e-5
    assert abs(run.ref_N[202] - (20 + 60 * np.sin(2 * np.pi * 2 * (stamps[202] - stamps[0]) / 1e9))) < 1e-5
    # the log time of the preview each sample used
    assert run.reference_log_ns[5] == run.reference_log_ns[0] and run.reference_log_ns[25] > run.reference_log_ns[5]
    m = run_metrics(run)
    assert m["n_samples"] == 541 and m["n_samples_total"] == stamps.size


def test_bad_previews_in_a_bag_are_skipped_as_the_controller_rejects_them(tmp_path):
    stamps, previews, msgs = _preview_run(True, n=100, stop_at=100, switch_at=1000)
    msgs = [m for m in msgs if m[1] != REF]
    for j, (start, r, rd, rdd) in enumerate(previews):
        if j == 1:
            r = r.copy()
            r[3] = NAN                                       # non-finite: the controller rejects it
        data = preview_cdr(start, r, rd, rdd, period_ns=2 * T_NS if j == 2 else T_NS)   # j 2: wrong spacing
        msgs.append((WALL0 + j * 20 * T_NS + 250_000, REF, data))
    msgs.sort(key=lambda m: m[0])
    run = load_run(write_bag(tmp_path / "bad", msgs, NO_TRUTH))
    text = "\n".join(run.warnings)
    assert f"{REF}: 2 of 5 message(s) could not be decoded or break the preview contract" in text
    # samples 20..59 fall back on the preview of sample 0 (covers 0..100): same profile, same values
    t = stamps / 1e9
    np.testing.assert_array_equal(run.ref_N, 100.0 * np.sin(2 * np.pi * 2 * t))
    assert run.reference_log_ns[45] == run.reference_log_ns[0]


def test_one_point_references_of_older_bags_load_by_the_same_rule(ls):
    """The one-message-per-sample bags (before previews; the in-process loop still): each sample's own
    message, a sample without one has none (not the previous sample's, extrapolated)."""
    s, path = ls
    run = load_run(path)
    np.testing.assert_array_equal(run.ref_N, s.v["ref_N"])
    drop = set(s.log(REF)[[10, 11, 500]].tolist())
    msgs = [m for m in run_messages(s, NO_TRUTH) if not (m[1] == REF and m[0] in drop)]
    run = load_run(write_bag(path.parent / "gaps", msgs, NO_TRUTH))
    assert not run.has_reference[[10, 11, 500]].any() and run.has_reference.sum() == N - 3
    assert f"{REF}: 3 of {N} samples are covered by no preview (NaN there)" in run.warnings
