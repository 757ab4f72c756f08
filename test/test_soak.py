"""lepex_ros.app.soak (the soak benchmark, not run in CI at length): its report structure, from a 5 s
realtime run of the real stack (ROS_DOMAIN_ID 230, localhost-only discovery; run_stack stops
every process by PID), and the RSS trend arithmetic."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from lepex_ros.app.soak import format_markdown, read_rss_kib, rss_trend

DOMAIN_ID = 230      # Fast DDS's highest usable ids are <= 232; 230..232 are this work's (see test_recorder_faults)
STACK = ("bag_recorder", "rbf_observer", "force_reference", "force_controller", "hydraulic_driver")


def test_rss_trend_least_squares_and_warmup():
    r = rss_trend([(0.0, 1000), (60.0, 1060), (120.0, 1120)])
    assert r["slope_kib_per_min"] == pytest.approx(60.0)
    assert (r["start_kib"], r["end_kib"], r["min_kib"], r["max_kib"], r["delta_kib"]) == (1000, 1120, 1000, 1120, 120)
    # start-up growth before the warm-up is left out of the slope, not of start/end
    r = rss_trend([(0.0, 100), (10.0, 5000), (70.0, 5010), (130.0, 5020)], warmup_s=60.0)
    assert r["slope_kib_per_min"] == pytest.approx(10.0) and r["slope_n"] == 2 and r["start_kib"] == 100
    assert rss_trend([(0.0, 7)])["slope_kib_per_min"] is None and rss_trend([])["n_samples"] == 0
    assert read_rss_kib(os.getpid()) > 0 and read_rss_kib(2**22 + 12345) is None


@pytest.mark.timeout(240)
def test_soak_5s_report_structure(tmp_path):
    out_json, md = tmp_path / "soak.json", tmp_path / "BENCH.md"
    md.write_text("# Benchmarks\n\nkept as is\n")
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    proc = subprocess.run([sys.executable, "-m", "lepex_ros.app.soak", "--duration", "5", "--interval", "1", "--warmup", "1",
                           "--json", str(out_json), "--markdown", str(md), "--out", str(tmp_path / "run"),
                           "--domain-id", str(DOMAIN_ID)],
                          env=env, capture_output=True, text=True, timeout=200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    r = json.loads(out_json.read_text())

    assert r["kind"] == "lepex soak" and r["mode"] == "realtime" and r["duration_s"] == 5.0 and r["error"] is None
    assert r["domain_id"] == DOMAIN_ID and set(r["exit_codes"]) == set(STACK)
    assert set(STACK) <= set(r["rss"]) and "soak_monitor" in r["rss"]
    for name in STACK:
        t = r["rss"][name]
        assert t["n_samples"] >= 3 and len(t["samples"]) == t["n_samples"], (name, t)
        assert all(kib > 0 for _, kib in t["samples"])
        times = [s for s, _ in t["samples"]]
        assert times == sorted(times) and times[-1] - times[0] >= 2.0
        assert t["start_kib"] == t["samples"][0][1] and t["end_kib"] == t["samples"][-1][1]
        assert isinstance(t["slope_kib_per_min"], float) and t["pid"] > 0
    d = r["driver_final"]
    assert d["sample"] >= 4999 and d["finished"] == "true"
    for key in ("deadline_misses", "late_commands", "watchdog_trips", "overruns"):
        assert isinstance(d[key], int) and d[key] >= 0, (key, d)
    assert r["driver_timeline"] and all(isinstance(x["sample"], int) for x in r["driver_timeline"])
    b = r["bag_metrics"]
    assert b["n_samples"] >= 4999 and b["complete"] is True
    for key in ("deadline_misses", "late_commands", "watchdog_trips", "missing_commands"):
        assert isinstance(b[key], int) and b[key] >= 0, (key, b)
    assert b["watchdog_trips"] == d["watchdog_trips"]          # the bag's last driver diagnostics
    assert 0.0 <= b["deadline_miss_ratio"] <= 1.0 and 0.0 <= b["late_command_ratio"] <= 1.0
    assert r["bag_size_bytes"] > 0

    # stdout: the Markdown tables; --markdown appends a dated section, keeping what was there
    assert "| process | samples | RSS start [MiB]" in proc.stdout and "| watchdog trips |" in proc.stdout
    text = md.read_text()
    assert text.startswith("# Benchmarks\n\nkept as is\n")
    assert f"## Soak {r['started'][:10]}" in text and all(f"| {n} |" in text for n in STACK)
    assert "Command: `python -m lepex_ros.app.soak --duration 5" in text
    assert format_markdown(r) in text


def test_lepex_soak_is_the_same_command():
    """`lepex soak` (issue 12: the orchestration commands under one CLI) takes exactly the options of
    `python -m lepex_ros.app.soak` and runs the same function."""
    import argparse

    from lepex_ros.app import soak
    from lepex_ros.app.cli import build_parser

    def options(p: argparse.ArgumentParser) -> set:
        return {s for a in p._actions for s in a.option_strings}

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert options(sub.choices["soak"]) == options(soak.build_parser())
    args = build_parser().parse_args(["soak", "--duration", "0"])
    assert args.func(args) == 2            # refused before anything starts: --duration must be positive
