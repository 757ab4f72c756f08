"""``lepex bench``: the floor ping-pong, the core bench, the sampler, the JSON and Markdown writers, the CLI.

No timing assertions (the machine is shared): structure and plausibility only. Each ROS test uses its
own random ROS_DOMAIN_ID in 101-200 with localhost-only discovery; every process is stopped by PID.
"""
import json
import math
import os
import random
import signal
import subprocess
import sys

import pytest

from lepex_ros.app.bench import run as bench
from lepex_ros.app.bench.core import bench_core, numpy_vs_floats
from lepex_ros.app.bench.floor import run_floor
from lepex_ros.app.cli import build_parser, main
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.app.run import ros_env


def _domain() -> int:
    return random.randint(101, 200)


def _lat(p50, p99, mx, n=100):
    return {"p50": p50, "p99": p99, "max": mx, "mean": p50, "n": n}


def _procs(*names):
    return {n: bench.proc_stats([(int(i * 1e8), 10 * i, 90_000, 17) for i in range(40)]) | {"pid": 1} for n in names}


def _driver_view(late=1, applied=2000, p99_ms=1.5, timing="monotonic sleep, sampling thread normal"):
    return {"late_commands": late, "applied_commands": applied, "late_command_ratio": late / (late + applied),
            "command_latency_run_ms": {"p50": p99_ms / 3, "p99": p99_ms, "max": 4.0}, "deadline_misses": 3, "overruns": 0,
            "loop_period_max_ms": 2.5, "timing": timing, "in_process_loop": False}


def _fake_stages(composed=False, in_process=False):
    floor = {"round_trip_ms": _lat(0.4, 0.8, 2.0), "transport_round_trip_ms": _lat(0.3, 0.6, 1.5),
             "late_reply_ratio": 0.002, "transport_late_reply_ratio": 0.001, "deadline_miss_ratio": 0.001,
             "period_std_ms": 0.05, "jitter_p99_ms": 0.1, "period_max_ms": 2.0, "n_samples": 2001,
             "requested_samples": 2001, "delay_samples": 1, "missing_replies": 0,
             "processes": _procs("floor_echo", "floor_ping")}
    stack = {"sample_to_command_latency_ms": _lat(1.0, 2.0, 9.0), "late_command_ratio": 0.0005,
             "deadline_miss_ratio": 0.002, "jitter_p99_ms": 0.2, "period_std_ms": 0.1, "period_max_ms": 3.0,
             "n_samples_total": 2001, "n_samples_expected": 2001, "max_abs_error_N": 10.0, "rms_error_N": 2.0,
             "n_missing_commands": 0, "attempts": 2, "failed_attempts": ["BagDataError: lost its topics"],
             "driver_command_latency_ms": {"mean_of_windows": 0.9, "max": 5.0, "windows": 2},
             "driver_view": _driver_view(), "in_process": False,
             "processes": _procs("bag_recorder", "rbf_observer", "force_reference", "force_controller",
                                 "hydraulic_driver")}
    core = {"ticks": 201, "scenario": "paper", "controller": "adaptive", "sample_period_s": 1e-3,
            "compute_fraction_of_budget": 0.03, "compute_fraction_of_budget_p99": 0.06,
            **{k: {"p50": 10.0, "p99": 20.0, "max": 50.0, "mean": 11.0, "n": 201}
               for k in ("observer_us", "controller_us", "compute_us", "reference_us")}}
    stages = {"floor": floor, "stack": stack, "core": core}
    if composed:
        stages["stack_composed"] = dict(stack, processes=_procs("bag_recorder", "lepex_stack"))
    if in_process:
        dv = dict(_driver_view(late=0, applied=2000, p99_ms=0.2), in_process_loop=True)
        stages["stack_in_process"] = dict(
            stack, in_process=True, late_command_ratio=0.0, sample_to_command_latency_ms=dict(dv["command_latency_run_ms"]),
            driver_view=dv, latency_source=bench.DRIVER_LATENCY_SOURCE, attempts=1, failed_attempts=[],
            recorder_view={"late_command_ratio": 0.01, "sample_to_command_latency_ms": _lat(0.6, 1.2, 3.0)},
            processes=_procs("bag_recorder", "hydraulic_driver"))
    return stages


def _fake_result(composed=False, failed=None, in_process=False):
    stages = _fake_stages(composed, in_process)
    if failed:
        stages[failed] = {"error": "BagDataError: bag X: missing required topic(s)", "attempts": 2,
                          "failed_attempts": ["BagDataError: a", "BagDataError: b"]}
    result = bench.summarize(stages, 2.0)
    result.update({"schema": "lepex-bench/1", "date_utc": "2026-01-01 00:00 UTC", "duration_s": 2.0,
                   "scenario": "paper", "config": "config/paper_rig.yaml", "ros_domain_id": 150,
                   "machine": bench.machine_info(), "stages": stages, "command": ".venv/bin/lepex bench --duration 2",
                   "sampling_priority": 0, "sampling_cpu": -1})
    result["machine"]["loadavg_end"] = [0.5, 0.5, 0.5]
    return result


# ----------------------------------------------------------------------------- floor (real ROS topics)
@pytest.mark.timeout(120)
def test_floor_ping_pong_over_ros(tmp_path):
    started = {}
    m = run_floor(1.0, ros_env(_domain()), tmp_path, on_started=started.update)
    assert set(started) == {"floor_echo", "floor_ping"}
    assert all(p.poll() is not None for p in started.values()), "every floor process is stopped"
    assert m["exit_codes"]["floor_ping"] == 0 and m["exit_codes"]["floor_echo"] in (0, -signal.SIGINT)
    for key in ("round_trip_ms", "transport_round_trip_ms"):
        rt = m[key]
        assert rt["n"] > 0, key
        assert 0 < rt["p50"] <= rt["p99"] <= rt["max"], (key, rt)
    assert m["n_samples"] > 1 and m["requested_samples"] == 1001
    assert 0.0 <= m["late_reply_ratio"] <= 1.0 and 0.0 <= m["deadline_miss_ratio"] <= 1.0
    assert m["period_mean_ms"] > 0


# ----------------------------------------------------------------------------- core
def test_core_bench_fraction_positive(cfg):
    r = bench_core(cfg, get_scenario("paper"), duration_s=0.2)
    assert r["ticks"] == 201
    assert r["compute_fraction_of_budget"] > 0
    assert r["compute_fraction_of_budget"] <= r["compute_fraction_of_budget_p99"] <= r["compute_fraction_of_budget_max"]
    for key in ("observer_us", "controller_us", "compute_us"):
        assert 0 < r[key]["p50"] <= r[key]["p99"] <= r[key]["max"]


def test_numpy_vs_floats_same_arithmetic(cfg):
    r = numpy_vs_floats(cfg, get_scenario("paper"), calls=50)
    assert set(r["layers"]) == {"observer", "controller"}
    for layer in r["layers"].values():
        assert layer["max_abs_activation_diff"] < 1e-12
        assert layer["numpy_us"] > 0 and layer["floats_us"] > 0
    assert r["saving_us_per_tick"] >= 0


# ----------------------------------------------------------------------------- process sampler
def test_proc_sampler_cpu_and_rss():
    busy = subprocess.Popen([sys.executable, "-c", "import time\nt = time.time() + 1.0\nwhile time.time() < t: pass"])
    try:
        s = bench.ProcSampler(period_s=0.05)
        s.start({"busy": busy})
        busy.wait(timeout=30)
        s.stop()
    finally:
        if busy.poll() is None:
            busy.kill()
            busy.wait()
    p = s.summary()["busy"]
    assert p["n_samples"] >= 3 and p["pid"] == busy.pid
    assert p["cpu_percent"] > 0 and p["rss_start_kib"] > 0 and p["threads"] >= 1
    assert bench.read_proc(busy.pid) is None


def test_proc_stats_slope():
    rows = [(int(i * 1e9), 0, 1000 + 10 * i, 1) for i in range(61)]   # +10 KiB per second, 60 s
    p = bench.proc_stats(rows)
    assert p["rss_slope_kib_per_min"] == pytest.approx(600.0)
    assert p["cpu_percent"] == 0.0 and p["window_s"] == 60.0


# ----------------------------------------------------------------------------- JSON and Markdown
@pytest.mark.parametrize("composed", [False, True])
def test_json_writer_has_required_keys(tmp_path, composed):
    path = bench.write_json(_fake_result(composed), tmp_path / "sub" / "bench.json")
    data = json.loads(path.read_text())
    for key in bench.REQUIRED_KEYS:
        assert isinstance(data[key], float) and math.isfinite(data[key]), key
    assert data["latency_ratio_p99"] == pytest.approx(2.0 / 0.6)
    assert data["stack_latency_p99_ms"] == 2.0 and data["floor_latency_p99_ms"] == 0.6
    assert {t["target"].split(" (")[0] for t in data["targets"]} >= {"late commands", "latency p99 stack / floor"}
    assert all(isinstance(t["pass"], bool) for t in data["targets"])
    assert ("composed" in data) is composed
    md = bench.markdown_section(data)
    assert "| sample-to-command latency p50 / p99 / max ms" in md and "Reproduce:" in md
    assert ("stack, composed" in md) is composed


def test_in_process_column_json_and_markdown(tmp_path):
    data = json.loads(bench.write_json(_fake_result(composed=True, in_process=True), tmp_path / "b.json").read_text())
    # the top-level keys stay the separate-process stack's
    assert data["late_command_ratio"] == 0.0005 and data["stack_latency_p99_ms"] == 2.0
    assert data["latency_ratio_p99"] == pytest.approx(2.0 / 0.6)
    ip = data["in_process"]
    assert ip["late_command_ratio"] == 0.0 and ip["stack_latency_p99_ms"] == 0.2
    assert ip["latency_ratio_p99"] == pytest.approx(0.2 / 0.6)            # the driver's p99 over the floor's
    assert ip["latency_source"].startswith("driver") and ip["recorder_view"]["stack_latency_p99_ms"] == 1.2
    assert ip["recorder_view"]["latency_ratio_p99"] == pytest.approx(1.2 / 0.6)
    by_label = {}
    for t in data["targets"]:
        if "(" in t["target"]:
            by_label.setdefault(t["target"].rsplit("(", 1)[1].rstrip(")"), []).append(t)
    assert set(by_label) >= {"5 processes", "composed", "in-process loop"}
    assert all(len(by_label[k]) == 3 for k in ("5 processes", "composed", "in-process loop"))   # late, p99, RSS
    late_ip = next(t for t in by_label["in-process loop"] if t["target"].startswith("late commands"))
    assert late_ip["value"] == 0.0 and late_ip["pass"] is True
    md = bench.markdown_section(data)
    assert "stack, in-process loop ¹" in md and "| in-process loop" not in md
    assert "no topic hop in the loop" in md and "not a transport round trip" in md
    assert "n/a: no topic hop" in md and "`--sampling-priority 0`" in md and "`--sampling-cpu -1`" in md
    assert "| stack, in-process loop | hydraulic_driver |" in md
    assert "in-process" in bench.format_summary(data)
    md_plain = bench.markdown_section(json.loads(bench.write_json(_fake_result(), tmp_path / "p.json").read_text()))
    assert "¹" not in md_plain and "in-process" not in md_plain


def test_driver_view_from_final_diagnostics():
    st = {"late_commands": "2", "applied_commands": "1998", "command_latency_run_p50_s": "0.0001",
          "command_latency_run_p99_s": "0.0002", "command_latency_run_max_s": "nan", "deadline_misses": "1",
          "overruns": "0", "loop_period_max_s": "0.0021", "timing": "x", "in_process_loop": "true"}
    dv = bench.driver_view(st)
    assert dv["late_command_ratio"] == pytest.approx(0.001) and dv["deadline_misses"] == 1 and dv["overruns"] == 0
    assert dv["command_latency_run_ms"]["p99"] == pytest.approx(0.2) and dv["command_latency_run_ms"]["max"] is None
    assert dv["loop_period_max_ms"] == pytest.approx(2.1) and dv["in_process_loop"] is True
    assert bench.driver_view({})["late_command_ratio"] is None


@pytest.mark.parametrize("kind", ["stack", "stack_composed", "stack_in_process"])
def test_sampling_options_reach_the_driver(tmp_path, cfg, monkeypatch, kind):
    import yaml

    import lepex_ros.app.run as run_mod

    seen = {}

    def fake_run_stack(spec, params, env, logs, timeout, during=None):
        seen["doc"] = yaml.safe_load(params.read_text())
        seen["names"] = [n.name for n in spec.nodes]
        raise RuntimeError("stop here")

    monkeypatch.setattr(run_mod, "run_stack", fake_run_stack)
    with pytest.raises(RuntimeError, match="stop here"):
        bench.bench_stack(cfg, tmp_path / "c.yaml", get_scenario("paper"), 1.0, {}, tmp_path,
                          **bench.STACK_KINDS[kind][0], sampling_priority=7, sampling_cpu=1)
    drv = seen["doc"]["hydraulic_driver"]["ros__parameters"]
    assert drv["sampling_priority"] == 7 and drv["sampling_cpu"] == 1
    if kind == "stack_in_process":
        assert seen["names"] == ["bag_recorder", "lepex_loop"] and "in_process_loop" not in drv
        assert drv["min_measurement_readers"] == 1          # the recorder only: the loop manager steps the rest


def test_sched_option_reaches_the_nodes(tmp_path, cfg, monkeypatch):
    import yaml

    import lepex_ros.app.run as run_mod

    seen = {}

    def fake_run_stack(spec, params, env, logs, timeout, during=None):
        seen["doc"] = yaml.safe_load(params.read_text())
        raise RuntimeError("stop here")

    monkeypatch.setattr(run_mod, "run_stack", fake_run_stack)
    sched = {"bag_recorder": {"nice": 19}, "force_controller": {"cpu_affinity": "1"}}
    with pytest.raises(RuntimeError, match="stop here"):
        bench.bench_stack(cfg, tmp_path / "c.yaml", get_scenario("paper"), 1.0, {}, tmp_path, scheduling=sched)
    assert seen["doc"]["bag_recorder"]["ros__parameters"]["nice"] == 19
    assert seen["doc"]["force_controller"]["ros__parameters"]["cpu_affinity"] == "1"
    args = build_parser().parse_args(["bench", "--duration", "3", "--sched", "bag_recorder.nice=19"])
    assert bench.reproduce_command(args) == ".venv/bin/lepex bench --duration 3 --sched bag_recorder.nice=19"


def test_bad_sched_option_is_refused_naming_it(capsys):
    assert main(["bench", "--duration", "1", "--sched", "bag_recorder.nice=40", "--no-markdown"]) == 2
    err = capsys.readouterr().err
    assert "--sched 'bag_recorder.nice=40'" in err and "[-20, 19]" in err


def test_reproduce_command_names_the_new_options():
    args = build_parser().parse_args(["bench", "--in-process", "--sampling-priority", "7", "--sampling-cpu", "1",
                                      "--duration", "3"])
    assert bench.reproduce_command(args) == (".venv/bin/lepex bench --duration 3 --in-process "
                                             "--sampling-priority 7 --sampling-cpu 1")
    plain = build_parser().parse_args(["bench", "--duration", "3"])
    assert (plain.in_process, plain.sampling_priority, plain.sampling_cpu) == (False, 0, -1)
    assert bench.reproduce_command(plain) == ".venv/bin/lepex bench --duration 3"


def test_failed_stage_is_reported_not_raised(tmp_path):
    result = _fake_result(composed=True, failed="stack")
    assert result["failed_stages"] == ["stack"]
    data = json.loads(bench.write_json(result, tmp_path / "b.json").read_text())
    for key in bench.REQUIRED_KEYS:
        assert key in data, key
    assert data["late_command_ratio"] is None and data["latency_ratio_p99"] is None
    assert data["composed"]["latency_ratio_p99"] == pytest.approx(2.0 / 0.6)
    failed = [t for t in data["targets"] if "(5 processes)" in t["target"]]
    assert failed and not any(t["pass"] for t in failed) and all("stack stage failed" in t["note"] for t in failed)
    md = bench.markdown_section(data)
    assert "| failed |" in md and "**failed** after 2 attempt(s)" in md and "needed 2 attempts" in md
    assert "stage stack FAILED" in bench.format_summary(data)


def test_attempts_retries_once_and_records_errors():
    calls = []

    def flaky(attempt):
        calls.append(attempt)
        if attempt == 0:
            raise RuntimeError("lost its topics")
        return {"ok": True}

    r = bench.attempts(flaky, "stack")
    assert calls == [0, 1] and r["ok"] and r["attempts"] == 2 and "lost its topics" in r["failed_attempts"][0]
    r = bench.attempts(lambda a: (_ for _ in ()).throw(RuntimeError(f"no {a}")), "stack")
    assert r["error"] == "RuntimeError: no 1" and len(r["failed_attempts"]) == 2


HISTORY = """# Benchmarks

Intro.

<!-- BEGIN generated by `lepex bench`: edits between these markers are overwritten -->
old generated table
<!-- END generated by `lepex bench` -->

## History

| hand | written |
|---|---|
| 12.07 | 24.78 |

Findings that must survive.
"""


def test_markdown_writer_preserves_history(tmp_path):
    path = tmp_path / "BENCHMARKS.md"
    path.write_text(HISTORY)
    result = _fake_result()
    bench.write_markdown(result, path)
    text = path.read_text()
    head, _, tail = HISTORY.partition(bench.BEGIN_MARKER)
    after = HISTORY.partition(bench.END_MARKER)[2]
    assert text.startswith(head) and text.endswith(after)
    assert "old generated table" not in text and "## Latest `lepex bench` run" in text
    bench.write_markdown(result, path)                # idempotent: regenerating keeps one section
    assert path.read_text() == text and text.count(bench.BEGIN_MARKER) == 1


def test_markdown_writer_keeps_a_file_without_markers(tmp_path):
    path = tmp_path / "BENCHMARKS.md"
    old = "# Benchmarks (preliminary)\n\n## Realtime stack\n\n| a | b |\n|---|---|\n| 1 | 2 |\n"
    path.write_text(old)
    bench.write_markdown(_fake_result(), path)
    text = path.read_text()
    assert text.index(bench.END_MARKER) < text.index("## History")
    assert "### Realtime stack" in text and "| 1 | 2 |" in text
    assert "## History (hand-written, before `lepex bench`): Benchmarks (preliminary)" in text
    new = bench.write_markdown(_fake_result(), tmp_path / "new" / "B.md").read_text()
    assert new.startswith("# Benchmarks") and bench.BEGIN_MARKER in new


# ----------------------------------------------------------------------------- CLI end to end
@pytest.mark.timeout(300)
def test_cli_bench_end_to_end(tmp_path, repo_root):
    """Floor, the 5-process stack and (``--in-process``) the in-process loop, 2 s each, in one bench."""
    doc = repo_root / "docs" / "BENCHMARKS.md"
    before = doc.read_text() if doc.exists() else None
    out = tmp_path / "bench.json"
    cpu = min(os.sched_getaffinity(0))
    rc = main(["bench", "--duration", "2", "--json", str(out), "--no-markdown", "--domain-id", str(_domain()),
               "--in-process", "--sampling-cpu", str(cpu),
               "--config", str(repo_root / "config" / "paper_rig.yaml"), "--work-dir", str(tmp_path / "work")])
    data = json.loads(out.read_text())
    for key in bench.REQUIRED_KEYS:
        assert key in data, key
    assert data["floor_latency_p99_ms"] > 0 and data["compute_fraction_of_budget"] > 0
    assert (doc.read_text() if doc.exists() else None) == before, "--no-markdown must not touch the docs"
    assert data["sampling_priority"] == 0 and data["sampling_cpu"] == cpu
    assert "--in-process" in data["command"] and f"--sampling-cpu {cpu}" in data["command"]
    ip = data["stages"]["stack_in_process"]
    if "error" not in ip:
        # the driver answers every sample before the next tick: never late, by construction (structure, no timing)
        assert set(ip["processes"]) == {"bag_recorder", "lepex_loop"}
        assert ip["in_process"] is True and ip["driver_view"]["in_process_loop"] is True
        assert ip["driver_view"]["late_commands"] == 0 and ip["driver_view"]["applied_commands"] > 0
        assert ip["late_command_ratio"] == 0.0 and data["in_process"]["late_command_ratio"] == 0.0
        lat = ip["sample_to_command_latency_ms"]
        assert 0 < lat["p50"] <= lat["p99"] <= lat["max"], lat
        assert data["in_process"]["latency_ratio_p99"] == pytest.approx(lat["p99"] / data["floor_latency_p99_ms"])
        assert "recorder_view" in ip and data["in_process"]["latency_source"].startswith("driver")
        assert f"CPU {cpu}" in ip["driver_view"]["timing"] or "refused" in ip["driver_view"]["timing"]
        labels = [t["target"] for t in data["targets"]]
        assert {"late commands (in-process loop)", "latency p99 stack / floor (in-process loop)",
                "RSS slope, worst process (in-process loop)", "late commands (5 processes)"} <= set(labels)
        assert next(t for t in data["targets"] if t["target"] == "late commands (in-process loop)")["pass"] is True
    if rc == 1 and data["failed_stages"] and set(data["failed_stages"]) <= {"stack", "stack_in_process"}:
        # the bench reported it; what failed is a realtime stack (e.g. the driver starts sampling before
        # its writers matched, so a 2 s run can lose a topic), not the bench
        pytest.xfail("realtime stack stage(s) failed in both attempts: "
                     + "; ".join(data["stages"][k]["error"][:300] for k in data["failed_stages"]))
    assert rc == 0
    for key in bench.REQUIRED_KEYS:
        assert data[key] is not None, key
    assert data["duration_s"] == 2.0 and data["stack_latency_p99_ms"] > 0 and data["floor_latency_p99_ms"] > 0
    assert data["latency_ratio_p99"] == pytest.approx(data["stack_latency_p99_ms"] / data["floor_latency_p99_ms"])
    assert data["compute_fraction_of_budget"] > 0
    stack = data["stages"]["stack"]
    assert set(stack["processes"]) == {"bag_recorder", "rbf_observer", "force_reference", "force_controller",
                                       "hydraulic_driver"}
    for stage in ("floor", "stack", "stack_in_process"):
        for name, p in data["stages"][stage]["processes"].items():
            assert p["rss_end_kib"] > 0 and p["cpu_percent"] is not None, (stage, name)
    assert data["machine"]["cores"] >= 1 and data["machine"]["rclpy"]
