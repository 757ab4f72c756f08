"""`lepex analyze`, `lepex analyze --rerun`, `lepex export` and `lepex_ros.analysis.load`.

Bags: one real stack run (`lepex run --mode lockstep`, once per module), and synthetic runs written
by the rosbags library's own Writer (MCAP storage, not our recorder) from messages of the contract
types serialised with rosbags' Jazzy typestore, so that every metric has a hand-computed value.
"""
from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from lepex_ros import analysis
from lepex_ros.app.cli import main

pytestmark = pytest.mark.timeout(300)

TS = get_typestore(Stores.ROS2_JAZZY)
JS, JT = "sensor_msgs/msg/JointState", "trajectory_msgs/msg/JointTrajectory"
MEAS, TRUTH, EST, REF, CMD = ("/lepex/measurement", "/lepex/sim_truth", "/lepex/estimate", "/lepex/reference",
                              "/lepex/valve_command")
TYPES = {MEAS: JS, TRUTH: JS, EST: JS, REF: JT, CMD: JS}
ALL = (MEAS, TRUTH, EST, REF, CMD)
NAN = math.nan
T_NS = 1_000_000
WALL0 = 1_700_000_000_000_000_000
N_SYN = 3000                       # samples written (one more is skipped: a deadline miss)
SKIPPED = 1800                     # sample index never recorded: one 2 ms period
SATURATED = {700: 10.0, 701: -10.0, 2500: 10.0}
NO_COMMAND = (100, 1200, N_SYN)   # the last one: the last sample (not counted as late)


# --------------------------------------------------------------------------- synthetic bags (rosbags Writer)

def _header(ns: int):
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return TS.types["std_msgs/msg/Header"](stamp=TS.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                           frame_id="")


def _js(ns, names, position, velocity=(), effort=()) -> bytes:
    msg = TS.types[JS](header=_header(ns), name=list(names), position=np.asarray(position, dtype=np.float64),
                       velocity=np.asarray(velocity, dtype=np.float64), effort=np.asarray(effort, dtype=np.float64))
    return TS.serialize_cdr(msg, JS)


def _traj(ns, r, rd, rdd) -> bytes:
    point = TS.types["trajectory_msgs/msg/JointTrajectoryPoint"](
        positions=np.array([r]), velocities=np.array([rd]), accelerations=np.array([rdd]),
        effort=np.array([], dtype=np.float64), time_from_start=TS.types["builtin_interfaces/msg/Duration"](sec=0, nanosec=0))
    return TS.serialize_cdr(TS.types[JT](header=_header(ns), joint_names=["load_force"], points=[point]), JT)


def synthetic_values() -> dict:
    """Per-sample values of a lockstep run (stamps k T; sample SKIPPED missing)."""
    k = np.array([i for i in range(N_SYN + 1) if i != SKIPPED])
    t = k * 1e-3
    w = 2 * np.pi
    ref = 100 * np.sin(w * t)
    force_true = ref + 2 * np.sin(w * 5 * t)
    force_true[k == 500] += 30.0                      # before the evaluation window
    u = 5 * np.sin(w * t)
    for i, v in SATURATED.items():
        u[k == i] = v
    spool_true = 1e-3 * np.cos(w * 3 * t)
    return {
        "k": k, "stamps": k.astype(np.int64) * T_NS,
        "meas_log": WALL0 + k.astype(np.int64) * 1_700_000,          # the recorder's wall clock
        "cmd_latency_ns": 300_000 + 1_000 * (k % 7),
        "has_cmd": ~np.isin(k, NO_COMMAND),
        "joint_angle_rad": 0.1 * np.sin(t), "cylinder_position_m": 0.02 * np.cos(t),
        "force_meas_N": force_true + 0.25 * np.cos(w * 9 * t), "pressure_A_Pa": 4e6 + 10.0 * k,
        "pressure_B_Pa": 3e6 - 5.0 * k, "u_applied_V": u, "joint_velocity_rad_s": 0.1 * np.cos(t),
        "cylinder_velocity_m_s": -0.02 * np.sin(t), "force_true_N": force_true, "spool_true_A": spool_true,
        "force_hat_N": force_true + 0.1 * np.cos(w * 13 * t), "spool_hat_A": spool_true + 1e-5,
        "residual_force_N_s": 3 * np.sin(t), "residual_spool_A_s": 1e-4 * np.cos(t), "innovation_N": 1e-3 * k,
        "residual_force_accel_N_s2": -0.1 * k, "ref_N": ref, "ref_rate_N_s": 100 * w * np.cos(w * t),
        "ref_accel_N_s2": -100 * w * w * np.sin(w * t), "u_cmd_V": np.append(u[1:], 0.0),
    }


def write_rosbags_bag(path: Path, v: dict, topics=ALL, storage=StoragePlugin.MCAP) -> Path:
    msgs = []
    for i, ns in enumerate(v["stamps"].tolist()):
        log = int(v["meas_log"][i])
        g = {name: v[name][i] for name in v if name not in ("stamps", "meas_log", "has_cmd", "has_est", "k")}
        msgs.append((log, MEAS, _js(ns, ["ankle", "cylinder", "load_force", "pressure_A", "pressure_B", "valve"],
                                    [g["joint_angle_rad"], g["cylinder_position_m"], g["force_meas_N"],
                                     g["pressure_A_Pa"], g["pressure_B_Pa"], g["u_applied_V"]],
                                    [g["joint_velocity_rad_s"], g["cylinder_velocity_m_s"], NAN, NAN, NAN, NAN])))
        msgs.append((log + 20_000, TRUTH, _js(ns, ["load_force", "spool"], [g["force_true_N"], g["spool_true_A"]])))
        msgs.append((log + 40_000, REF, _traj(ns, g["ref_N"], g["ref_rate_N_s"], g["ref_accel_N_s2"])))
        if v.get("has_est") is None or v["has_est"][i]:
            msgs.append((log + 120_000, EST, _js(ns, ["load_force", "spool"], [g["force_hat_N"], g["spool_hat_A"]],
                                                [g["residual_force_N_s"], g["residual_spool_A_s"]],
                                                [g["innovation_N"], g["residual_force_accel_N_s2"]])))
        if v["has_cmd"][i]:
            msgs.append((log + int(g["cmd_latency_ns"]), CMD, _js(ns, ["valve"], [g["u_cmd_V"]])))
    msgs.sort(key=lambda m: m[0])
    with Writer(path, version=9, storage_plugin=storage) as writer:
        conns = {t: writer.add_connection(t, TYPES[t], typestore=TS) for t in topics}
        for log, topic, data in msgs:
            if topic in conns:
                writer.write(conns[topic], log, data)
    return path


def expected_metrics(v: dict, eval_start_s: float = 1.0, u_limit_V: float = 10.0, T: float = 1e-3) -> dict:
    """The metrics of the synthetic run, computed here by hand (numpy only)."""
    t = (v["stamps"] - v["stamps"][0]) / 1e9
    w = t >= eval_start_s
    e = v["force_true_N"] - v["ref_N"]
    u = v["u_applied_V"]
    lat_ms = (v["cmd_latency_ns"][v["has_cmd"]] / 1e9) * 1e3
    sat = np.abs(u) >= u_limit_V * (1 - 1e-9)
    periods_ms = np.diff(t) * 1e3
    return {
        "max_abs_error_N": np.max(np.abs(e[w])), "rms_error_N": np.sqrt(np.mean(e[w] ** 2)),
        "max_abs_error_all_N": np.max(np.abs(e)), "peak_abs_u_V": np.max(np.abs(u)), "rms_u_V": np.sqrt(np.mean(u ** 2)),
        "saturation_fraction": sat.mean(), "saturation_time_s": sat.sum() * T, "n_saturated_samples": len(SATURATED),
        "observer_rms_error_FL_N": np.sqrt(np.mean((v["force_hat_N"] - v["force_true_N"])[w] ** 2)),
        "observer_max_abs_error_FL_N": np.max(np.abs(v["force_hat_N"] - v["force_true_N"])[w]),
        "observer_rms_error_xv_A": np.sqrt(np.mean((v["spool_hat_A"] - v["spool_true_A"])[w] ** 2)),
        "duration_s": t[-1], "n_samples_total": t.size, "n_samples": t.size,
        "n_missing_commands": len(NO_COMMAND), "n_late_commands": len(NO_COMMAND) - 1,   # the last sample's is not counted
        "late_command_ratio": (len(NO_COMMAND) - 1) / (t.size - 1),
        "n_deadline_misses": 1, "deadline_miss_ratio": 1 / (t.size - 1), "period_max_ms": 2.0,
        "latency_p50": np.percentile(lat_ms, 50), "latency_p99": np.percentile(lat_ms, 99), "latency_max": lat_ms.max(),
        "latency_n": int(v["has_cmd"].sum()),
        "periods_mean_ms": periods_ms.mean(),
    }


# --------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def stack(tmp_path_factory, repo_root):
    """A real stack run: `lepex run --mode lockstep` (paper, 1.5 s), bag + metrics JSON + params.yaml."""
    out = tmp_path_factory.mktemp("stack")
    argv = ["run", "--config", str(repo_root / "config" / "paper_rig.yaml"), "--scenario", "paper", "--duration", "1.5",
            "--mode", "lockstep", "--record", str(out / "bag"), "--json", str(out / "m.json"),
            "--domain-id", str(170 + os.getpid() % 30)]
    assert main(argv) == 0
    assert (out / "bag_logs" / "params.yaml").is_file()
    return out


@pytest.fixture(scope="module")
def syn(tmp_path_factory):
    v = synthetic_values()
    return v, write_rosbags_bag(tmp_path_factory.mktemp("syn") / "synthetic", v)


def _analyze(*argv) -> int:
    return main(["analyze", *map(str, argv), "--no-progress"])


# --------------------------------------------------------------------------- the stack bag

RUN_ONLY_KEYS = {"wall_s", "exit_codes", "driver_diagnostics", "config", "composed", "in_process",
                 # the model's and the truth's values after the scenario's factors: the run computed them
                 # from its flags and scenario; the bag's params hold the flags (model_scale, truth_set)
                 "mismatch_values"}   # what a bag cannot know


def test_analyze_reproduces_the_run_json_and_writes_figures(stack, tmp_path):
    assert _analyze(stack / "bag", "--json", tmp_path / "a.json", "--plots", tmp_path / "figs") == 0
    run = json.loads((stack / "m.json").read_text())
    got = json.loads((tmp_path / "a.json").read_text())
    keys = set(run) - RUN_ONLY_KEYS
    assert keys <= set(got), keys - set(got)
    for key in sorted(keys):
        assert got[key] == run[key], key
    assert got["scenario"] == "paper" and got["controller"] == "adaptive" and got["bag_complete"] is True
    assert got["saturation_time_s"] == 0.0 and got["n_deadline_misses"] == 0
    for name in ("fig4_tracking", "fig5_zoom", "fig6_error", "fig7_control", "latency_hist"):
        png = tmp_path / "figs" / f"{name}.png"
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    # lockstep: every period is T exactly, a one-bar histogram says nothing and is not drawn
    assert not (tmp_path / "figs" / "period_hist.png").exists()


def test_stack_bag_records_previews_and_gives_lepex_sims_reference(stack, repo_root):
    """The stack records the reference as previews (~50 Hz, 101 points); derived per sample by the
    controller's rule it is lepex sim's reference, for every sample."""
    from lepex_ros.core.params import load_config
    from lepex_ros.core.references import parse_reference_spec
    from lepex_ros.core.scenarios import get_scenario
    from lepex_ros.core.sim import run_closed_loop
    from lepex_ros.interfaces import decode_preview

    run = analysis.load(stack / "bag")
    assert run.has_reference.all() and len(run) == 1501
    assert 5 <= run.topic_counts[REF] < len(run) / 5          # previews, not one message per sample
    from rosbags.rosbag2 import Reader
    with Reader(stack / "bag") as reader:
        conns = [c for c in reader.connections if c.topic == REF]
        first = decode_preview(next(data for _, _, data in reader.messages(connections=conns)))
    assert first.start_ns == 0 and first.n == 101
    cfg = load_config(repo_root / "config" / "paper_rig.yaml")
    sim = run_closed_loop(cfg, get_scenario("paper"), "adaptive", duration_s=1.5, reference=parse_reference_spec("sine"))
    np.testing.assert_allclose(run.ref_N, sim.trace["ref_N"], rtol=0, atol=1e-12)


@pytest.mark.parametrize("component", ["observer", "controller"])
def test_rerun_with_the_recorded_parameters_reproduces_the_recording(stack, repo_root, tmp_path, component):
    out = tmp_path / "r.json"
    assert _analyze(stack / "bag", "--rerun", component, "--config", repo_root / "config" / "paper_rig.yaml",
                    "--json", out) == 0
    r = json.loads(out.read_text())
    assert r["scenario"] == "paper" and r["scenario_source"].endswith(
        f"({'rbf_observer' if component == 'observer' else 'force_controller'}.scenario)")
    assert r["n_compared"] == r["n_samples"] == 1501
    if component == "observer":
        assert r["max_abs_diff_force_N"] <= 1e-9 and r["max_abs_diff_spool_A"] <= 1e-9
    else:
        assert r["controller"] == "adaptive" and r["max_abs_diff_u_V"] <= 1e-9
    assert r["reproduced"] is True
    # the Python API gives the same, and with the recorded params.yaml as the default config
    run = analysis.load(stack / "bag")
    from lepex_ros.core.params import load_config
    res = analysis.rerun(run, component, load_config(stack / "bag_logs" / "params.yaml"), "paper")
    name = "force_hat_N" if component == "observer" else "u_cmd_V"
    np.testing.assert_allclose(res.fields[name], run[name], rtol=0, atol=1e-9)


@pytest.mark.parametrize("component, override, key", [
    ("observer", "observer.pole_slow_rad_s=2000", "max_abs_diff_force_N"),
    ("controller", "controller.feedback_pole_slow_rad_s=400", "max_abs_diff_u_V"),
    ("controller", "controller.K2=30", None),   # K2 only acts with feedback_pole_*_rad_s = 0 (eq. (15)'s poles)
])
def test_rerun_with_a_changed_parameter_reports_the_difference(stack, tmp_path, component, override, key, capsys):
    out = tmp_path / "r.json"
    assert _analyze(stack / "bag", "--rerun", component, "--set", override, "--json", out,
                    "--plots", tmp_path / "figs") == 0
    r = json.loads(out.read_text())
    assert r["config"].endswith("bag_logs/params.yaml") and r["overrides"] == [override]
    assert (tmp_path / "figs" / f"rerun_{component}.png").is_file()
    if key is None:
        assert r["max_abs_diff_u_V"] == 0.0 and r["reproduced"] is True
        return
    assert r[key] > 0 and r["reproduced"] is False
    assert r["rerun_metrics"] != r["recorded_metrics"]
    assert "reproduced                   False" in capsys.readouterr().out


def test_truncated_stack_bag_is_analysed_up_to_the_cut(stack, tmp_path, capsys):
    cut_bag = tmp_path / "bag"
    shutil.copytree(stack / "bag", cut_bag)
    mcap = next(cut_bag.glob("*.mcap"))
    with open(mcap, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    # the recorder flushes chunks by time, so their sizes vary: cut in the middle of the chunk that
    # holds the byte at 60 % of the file
    target = int(0.6 * mcap.stat().st_size)
    chunk = next(c for c in chunks if c.chunk_start_offset + c.chunk_length > target)
    assert chunk is not chunks[0]
    cut = chunk.chunk_start_offset + chunk.chunk_length // 2
    with open(mcap, "r+b") as fh:
        fh.truncate(cut)
    assert _analyze(cut_bag, "--json", tmp_path / "a.json") == 0
    err = capsys.readouterr().err
    m = json.loads((tmp_path / "a.json").read_text())
    assert m["bag_complete"] is False and 0 < m["n_samples_total"] < 1501
    cut_warnings = [w for w in m["warnings"] if mcap.name in w and f"of {cut} bytes" in w]
    assert cut_warnings, m["warnings"]
    assert f"warning: bag: {cut_warnings[0]}" in err


def test_rerun_feeds_the_samples_the_node_answered(stack, tmp_path):
    """As in realtime: the observer and controller missed samples (no estimate / command at them) that
    the recorder has. The default feed (the answered samples) reproduces them, feeding all does not."""
    from lepex_ros.core.loop import Estimate, Estimator, ForceLoop, Measurement
    from lepex_ros.core.params import load_config
    from lepex_ros.core.scenarios import get_scenario

    run = analysis.load(stack / "bag")
    cfg = load_config(stack / "bag_logs" / "params.yaml")
    model = get_scenario("paper").model_params(cfg.plant)
    skip = {400, 401, 950}
    est, loop = Estimator(model, cfg), ForceLoop("adaptive", model, cfg)
    v = {name: run[name].copy() for name in run.fields}
    # the synthetic topics are logged at fixed offsets after each measurement (up to 250 us): its log
    # times must be spaced wider than that, and the recorded ones need not be (DDS reception times
    # arrive in bursts a few us apart under load), so the bag gets its own 1 ms grid
    meas_log = int(run.measurement_log_ns[0]) + np.arange(len(run), dtype=np.int64) * 1_000_000
    v.update(stamps=run.samples, meas_log=meas_log, k=np.arange(len(run)),
             cmd_latency_ns=np.full(len(run), 250_000), has_cmd=np.ones(len(run), bool), has_est=np.ones(len(run), bool))
    m = Measurement()
    for k in range(len(run)):
        if k in skip:
            v["has_cmd"][k] = v["has_est"][k] = False
            continue
        m.time_s = run.samples[k] / 1e9
        m.sample = round(m.time_s / 1e-3)
        (m.joint_angle_rad, m.cylinder_position_m, m.force_N, m.pressure_A_Pa, m.pressure_B_Pa, m.valve_command_V,
         m.joint_velocity_rad_s, m.cylinder_velocity_m_s) = (float(run[n][k]) for n in (
            "joint_angle_rad", "cylinder_position_m", "force_meas_N", "pressure_A_Pa", "pressure_B_Pa", "u_applied_V",
            "joint_velocity_rad_s", "cylinder_velocity_m_s"))
        e = est.update(m)
        (v["force_hat_N"][k], v["spool_hat_A"][k], v["residual_force_N_s"][k], v["residual_spool_A_s"][k],
         v["innovation_N"][k], v["residual_force_accel_N_s2"][k]) = (
            e.force_N, e.spool_A, e.residual_force_N_s, e.residual_spool_A_s, e.innovation_N, e.residual_force_accel_N_s2)
        v["u_cmd_V"][k] = loop.compute(m, Estimate(**vars(e)), (run.ref_N[k], run.ref_rate_N_s[k], run.ref_accel_N_s2[k]))
    bag = write_rosbags_bag(tmp_path / "missed", v)
    cfg_file = stack / "bag_logs" / "params.yaml"
    for component, key in (("observer", "max_abs_diff_spool_A"), ("controller", "max_abs_diff_u_V")):
        assert _analyze(bag, "--rerun", component, "--config", cfg_file, "--scenario", "paper", "--json",
                        tmp_path / "r.json") == 0
        r = json.loads((tmp_path / "r.json").read_text())
        assert r["feed"] == "answered" and r["n_not_fed"] == len(skip) and r[key] == 0.0, component
    assert _analyze(bag, "--rerun", "observer", "--config", cfg_file, "--feed", "all", "--json", tmp_path / "r.json") == 0
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["n_not_fed"] == 0 and r["max_abs_diff_spool_A"] > 0 and r["reproduced"] is False
    assert r["scenario_source"].startswith("default") and r["warnings"]


# --------------------------------------------------------------------------- rosbags-written bags

def test_rosbags_writer_bag_gives_the_hand_computed_metrics(syn, tmp_path, capsys):
    v, bag = syn
    assert not (bag / "metadata.yaml").read_text().count("bag_recorder")
    assert _analyze(bag, "--json", tmp_path / "a.json", "--eval-start", 1.0) == 0
    m = json.loads((tmp_path / "a.json").read_text())
    x = expected_metrics(v)
    assert m["mode"] == "lockstep" and m["error_source"] == "sim_truth" and m["bag_complete"] is True
    assert m["scenario"] is None and m["recorded_params"] is None
    for key in ("max_abs_error_N", "rms_error_N", "max_abs_error_all_N", "peak_abs_u_V", "rms_u_V", "saturation_fraction",
                "saturation_time_s", "observer_rms_error_FL_N", "observer_max_abs_error_FL_N", "observer_rms_error_xv_A",
                "duration_s", "late_command_ratio", "deadline_miss_ratio", "period_max_ms"):
        assert m[key] == pytest.approx(x[key], rel=1e-12, abs=1e-15), key
    for key in ("n_samples_total", "n_samples", "n_saturated_samples", "n_missing_commands", "n_late_commands",
                "n_deadline_misses"):
        assert m[key] == x[key], key
    lat = m["sample_to_command_latency_ms"]
    assert m["latency_source"] == "log" and lat["n"] == x["latency_n"]
    for q in ("p50", "p99", "max"):
        assert lat[q] == pytest.approx(x[f"latency_{q}"], rel=1e-9), q
    assert m["max_abs_error_all_N"] > 30 > m["max_abs_error_N"]   # the spike at 0.5 s is outside the window
    assert "max_abs_error_N" in capsys.readouterr().out


def test_rosbags_writer_bag_cut_mid_chunk(syn, tmp_path, capsys):
    v, bag = syn
    cut_bag = tmp_path / "cut"
    shutil.copytree(bag, cut_bag)
    mcap = next(cut_bag.glob("*.mcap"))
    with open(mcap, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 2, "the synthetic bag must span several chunks"
    cut = chunks[1].chunk_start_offset + chunks[1].chunk_length // 2
    with open(mcap, "r+b") as fh:
        fh.truncate(cut)
    assert _analyze(cut_bag, "--json", tmp_path / "a.json") == 0
    assert mcap.name in capsys.readouterr().err
    m = json.loads((tmp_path / "a.json").read_text())
    # exactly the measurements of the first (complete) chunk, written in log-time order
    n = int(np.sum(v["meas_log"] <= chunks[0].message_end_time))
    assert m["bag_complete"] is False and m["n_samples_total"] == n
    assert any(f"of {cut} bytes" in w for w in m["warnings"]), m["warnings"]


def test_missing_reference_exits_2_naming_it(syn, tmp_path, capsys):
    v, _ = syn
    bag = write_rosbags_bag(tmp_path / "noref", v, topics=(MEAS, TRUTH, EST, CMD))
    assert _analyze(bag, "--json", tmp_path / "a.json") == 2
    err = capsys.readouterr().err
    assert "/lepex/reference" in err and "missing required topic" in err
    assert not (tmp_path / "a.json").exists()
    # among several bags: the others are still analysed, the bad one is an error entry, exit 2
    assert _analyze(syn[1], bag, "--json", tmp_path / "b.json", "--csv", tmp_path / "t.csv") == 2
    runs = json.loads((tmp_path / "b.json").read_text())["runs"]
    assert "error" not in runs[0] and "/lepex/reference" in runs[1]["error"]
    rows = list(csv.DictReader(open(tmp_path / "t.csv")))
    assert rows[0]["error"] == "" and "/lepex/reference" in rows[1]["error"]
    # and a bag of rosbags' default storage (sqlite3) is refused clearly
    db = write_rosbags_bag(tmp_path / "sqlite", {k: a[:5] for k, a in v.items()}, storage=StoragePlugin.SQLITE3)
    assert _analyze(db) == 2 and "sqlite3" in capsys.readouterr().err


def test_two_bags_give_a_side_by_side_table(stack, syn, tmp_path, capsys):
    md, cs, js = tmp_path / "t.md", tmp_path / "t.csv", tmp_path / "a.json"
    assert _analyze(stack / "bag", syn[1], "--table", md, "--csv", cs, "--json", js, "--plots", tmp_path / "figs") == 0
    printed = capsys.readouterr().out
    runs = json.loads(js.read_text())["runs"]
    assert [r["label"] for r in runs] == ["bag", "synthetic"]
    lines = md.read_text().strip().splitlines()
    assert lines[0] in printed and len(lines) == 4 and set(lines[1]) <= set("|-")
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in lines[2:]]
    assert all(len(c) == len(header) for c in cells)
    assert [c[header.index("bag")] for c in cells] == ["bag", "synthetic"]
    rows = list(csv.DictReader(open(cs)))
    assert len(rows) == 2
    for row, m in zip(rows, runs):
        assert float(row["max_abs_error_N"]) == m["max_abs_error_N"]
        assert float(row["latency_p99_ms"]) == m["sample_to_command_latency_ms"]["p99"]
        assert row["mode"] == m["mode"] == "lockstep"
    for label, bag in (("bag", stack / "bag"), ("synthetic", syn[1])):
        assert (tmp_path / "figs" / label / "fig4_tracking.png").is_file()
        # a period histogram only where the periods vary (the stack's lockstep bag: all T, one bar)
        periods = analysis.load(bag).period_s
        varies = bool(np.ptp(periods[np.isfinite(periods)]) > 0)
        assert (tmp_path / "figs" / label / "period_hist.png").exists() == varies, label
    assert not (tmp_path / "figs" / "bag" / "period_hist.png").exists()


# --------------------------------------------------------------------------- export and the Python API

def test_export_csv_round_trips_the_arrays(syn, tmp_path):
    v, bag = syn
    assert main(["export", str(bag), "--csv", str(tmp_path / "out"), "--no-progress"]) == 0
    run = analysis.load(bag)
    assert isinstance(run, analysis.RunData) and len(run) == v["stamps"].size
    np.testing.assert_array_equal(run.samples, v["stamps"])
    np.testing.assert_array_equal(run.force_true_N, v["force_true_N"])
    with open(tmp_path / "out" / "samples.csv", newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        data = list(reader)
    assert header == ["stamp_ns", *run.fields] and len(data) == len(run)
    cols = dict(zip(header, zip(*data)))
    np.testing.assert_array_equal(np.array(cols["stamp_ns"], dtype=np.int64), run.samples)
    for name, arr in run.fields.items():
        if arr.dtype == bool:
            back = np.array(cols[name], dtype=np.int8).astype(bool)
        elif np.issubdtype(arr.dtype, np.integer):
            back = np.array(cols[name], dtype=np.int64)
        else:
            back = np.array(cols[name], dtype=np.float64)
        np.testing.assert_array_equal(back, arr, err_msg=name)   # NaN == NaN for assert_array_equal
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["max_abs_error_N"] == pytest.approx(expected_metrics(v)["max_abs_error_N"], rel=1e-12)
    assert set(m["columns"]) == set(header) and "[N]" in m["columns"]["force_meas_N"]


def test_analysis_runs_without_ros(syn, tmp_path):
    """`lepex analyze` / `export` with rclpy made unimportable (the analysis must run where ROS is not)."""
    code = ("import sys; sys.modules['rclpy'] = None\n"
            "from lepex_ros.app.cli import main\n"
            "assert main(['analyze', sys.argv[1], '--json', sys.argv[2] + '/a.json', '--no-progress']) == 0\n"
            "assert main(['export', sys.argv[1], '--csv', sys.argv[2] + '/csv', '--no-progress']) == 0\n"
            "assert main(['analyze', sys.argv[1], '--rerun', 'observer', '--config', sys.argv[3],"
            " '--no-progress']) == 0\n")
    cfg = Path(__file__).resolve().parent.parent / "config" / "paper_rig.yaml"
    subprocess.run([sys.executable, "-c", code, str(syn[1]), str(tmp_path), str(cfg)], check=True,
                   capture_output=True)


def test_rerun_observer_applies_the_nodes_input_checks(repo_root):
    """`lepex analyze --rerun observer` steps the node's own component with the node's value checks
    (issue 12): implausible recorded measurements are rejected and counted by reason as the node would
    (|F_L| beyond 3 A1 p_s: out_of_range), and more than max_consecutive_rejects in a row restart the
    observer as the node does; the other samples are re-run exactly as recorded."""
    from lepex_ros.analysis.rerun import rerun_observer
    from lepex_ros.core.params import load_config

    run = analysis.load(repo_root / "bags" / "paper_lockstep")
    cfg = load_config(repo_root / "config" / "paper_rig.yaml")
    clean = rerun_observer(run, cfg, "paper")
    assert clean.summary["n_rejected_measurements"] == 0 and clean.summary["reproduced"]
    bad = slice(1500, 1505)
    run.fields["force_meas_N"][bad] = 1e5                 # 5 samples of an implausible force
    res = rerun_observer(run, cfg, "paper")
    s = res.summary
    assert s["n_rejected_measurements"] == 5 and s["rejected_by_reason"] == {"out_of_range": 5}
    assert not res.computed[bad].any() and res.computed[:1500].all() and res.computed[1505:].all()
    np.testing.assert_array_equal(res.fields["force_hat_N"][:1500], clean.fields["force_hat_N"][:1500])
    # the streak (5 > 3) restarts the observer at the next valid sample, as the node does
    assert s["observer_restarts"] == 1 and clean.summary["observer_restarts"] == 0
    three = analysis.load(repo_root / "bags" / "paper_lockstep")
    three.fields["force_meas_N"][1500:1503] = 1e5          # 3 in a row, not more than 3: no restart
    s3 = rerun_observer(three, cfg, "paper").summary
    assert s3["n_rejected_measurements"] == 3 and s3["observer_restarts"] == 0


def test_rerun_controller_applies_the_nodes_value_checks(repo_root):
    """`--rerun controller`: a sample whose recorded measurement or estimate the controller node would
    reject (an implausible force, a non-finite estimate) is counted by reason and not answered; the
    rest is computed as before (the clean re-run reproduces the recording)."""
    from lepex_ros.analysis.rerun import rerun_controller
    from lepex_ros.core.params import load_config

    cfg = load_config(repo_root / "config" / "paper_rig.yaml")
    run = analysis.load(repo_root / "bags" / "paper_lockstep")
    clean = rerun_controller(run, cfg, "paper")
    assert clean.summary["n_rejected_inputs"] == 0 and clean.summary["reproduced"]
    run.fields["force_meas_N"][1200] = 1e5
    run.fields["innovation_N"][1300] = float("inf")
    s = rerun_controller(run, cfg, "paper")
    assert s.summary["rejected_by_reason"] == {"out_of_range": 1, "non_finite": 1}
    assert not s.computed[1200] and not s.computed[1300] and s.computed[1201] and s.computed[1299]
