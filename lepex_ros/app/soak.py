"""Soak benchmark: the realtime stack for a long run, watching for memory growth and loop decay.

``python -m lepex_ros.app.soak --duration 1800 --json PATH [--markdown PATH] [--config FILE]
[--scenario NAME] [--controller KIND] [--interval S] [--warmup S] [--out DIR] [--domain-id N]
[--no-bag-metrics] [--delete-bag]``

Not run in CI (a 30 min realtime run; test/test_soak.py checks the structure with a 5 s run).

What it does: the ``lepex run`` machinery (:func:`~lepex_ros.app.launch_spec.stack_spec` +
:func:`~lepex_ros.app.run.run_stack`: every node its own process, the recorder included, realtime mode)
for ``--duration`` seconds. A thread started from run_stack's ``during`` callback samples the
resident set size (``VmRSS`` of ``/proc/PID/status``) of every stack process, and of this process
(the monitor), every ``--interval`` seconds (10), together with the driver's diagnostics counters.

At the end, per process: RSS at the start and end, min/max, and the trend (least-squares slope in
KiB/min over the samples after ``--warmup``, default 60 s, which leaves out start-up growth: imports,
DDS discovery, first chunk buffers); the loop counters (deadline misses, late commands, watchdog
trips, overruns) from the driver's final diagnostics, and the same from the bag
(:func:`lepex_ros.analysis.run_metrics.metrics_for_config` on :func:`~lepex_ros.analysis.bagdata.load_run`,
plus the last driver status recorded on /diagnostics). It writes the JSON (``--json``), prints a
Markdown report, and with ``--markdown PATH`` appends it as a dated section to PATH (e.g.
docs/BENCHMARKS.md).

Costs to know for long runs: the bag is ~0.3 MB per second of run (~0.55 GB for 30 min; ``--out``
chooses where, ``--delete-bag`` removes it at the end); the bag metrics load every sample into
memory (~1 GB and a few minutes for 30 min; ``--no-bag-metrics`` skips them).

Exit status: 0 when the run finished and every process stopped cleanly (exit 0 or SIGINT), 1 when
a process exited otherwise (the report still written), 2 for bad arguments.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

__all__ = ["RssSampler", "format_markdown", "main", "read_rss_kib", "rss_trend", "soak"]

REPO_CONFIG = Path(__file__).resolve().parents[2] / "config" / "paper_rig.yaml"
MONITOR_NAME = "soak_monitor"   # this process (the run_stack monitor), sampled as well
DRIVER_COUNTERS = ("sample", "deadline_misses", "late_commands", "watchdog_trips", "overruns",
                   "applied_commands", "missed_scans")


def read_rss_kib(pid: int) -> int | None:
    """``VmRSS`` of a process [KiB] from /proc/PID/status; None when it is gone (or a zombie)."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def rss_trend(samples: list[tuple[float, int]], warmup_s: float = 0.0) -> dict:
    """Trend of ``[(t s, RSS KiB), ...]``: start/end/min/max [KiB] and the least-squares slope
    [KiB/min] over the samples at ``t >= warmup_s`` (all samples when fewer than two are left)."""
    out = {"n_samples": len(samples), "start_kib": None, "end_kib": None, "min_kib": None,
           "max_kib": None, "delta_kib": None, "slope_kib_per_min": None, "slope_n": 0,
           "slope_from_s": None}
    if not samples:
        return out
    rss = [kib for _, kib in samples]
    out.update(start_kib=rss[0], end_kib=rss[-1], min_kib=min(rss), max_kib=max(rss),
               delta_kib=rss[-1] - rss[0])
    fit = [(t, kib) for t, kib in samples if t >= warmup_s]
    if len(fit) < 2:
        fit = list(samples)
    if len(fit) >= 2:
        n = len(fit)
        mt = sum(t for t, _ in fit) / n
        mr = sum(k for _, k in fit) / n
        var = sum((t - mt) ** 2 for t, _ in fit)
        if var > 0:
            slope_per_s = sum((t - mt) * (k - mr) for t, k in fit) / var
            out["slope_kib_per_min"] = slope_per_s * 60.0
        out.update(slope_n=n, slope_from_s=fit[0][0])
    return out


class RssSampler(threading.Thread):
    """Samples every running stack process's RSS (and this process's) every ``interval_s`` until
    :meth:`stop` or the driver reports ``finished`` (one last sample then)."""

    def __init__(self, procs, monitor, interval_s: float):
        super().__init__(name="soak-rss-sampler", daemon=True)
        self.procs, self.monitor, self.interval_s = procs, monitor, float(interval_s)
        self.t0 = time.monotonic()
        self.rss: dict[str, list[tuple[float, int]]] = {}
        self.pids: dict[str, int] = {}
        self.driver: list[dict] = []
        self.errors: list[str] = []
        self._stop_event = threading.Event()

    def sample(self) -> None:
        t = round(time.monotonic() - self.t0, 3)
        targets = {name: p.pid for name, p in list(self.procs.procs.items()) if p.poll() is None}
        targets[MONITOR_NAME] = os.getpid()
        for name, pid in targets.items():
            kib = read_rss_kib(pid)
            if kib is not None:
                self.pids.setdefault(name, pid)
                self.rss.setdefault(name, []).append((t, kib))
        status = dict(self.monitor.driver_status)       # replaced whole by the monitor's thread
        if status:
            self.driver.append({"t_s": t, **{k: _int(status.get(k)) for k in DRIVER_COUNTERS}})

    def run(self) -> None:
        due = time.monotonic()
        try:
            while True:
                self.sample()
                if self.monitor.driver_status.get("finished") == "true":
                    return
                due += self.interval_s
                if self._stop_event.wait(max(0.0, due - time.monotonic())):
                    return
        except Exception as exc:   # noqa: BLE001 - a sampler failure must not hang the run
            self.errors.append(f"{type(exc).__name__}: {exc}")

    def stop(self) -> None:
        self._stop_event.set()
        if self.is_alive():
            self.join(timeout=5.0)


def _int(v) -> int | None:
    try:
        return int(v)
    except (TypeError, ValueError):
        return None


def last_recorded_driver_status(bag: Path) -> dict | None:
    """The last ``hydraulic_driver: loop`` status recorded on /diagnostics in the bag."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    last = None
    with Reader(bag) as reader:
        conns = [c for c in reader.connections if c.topic == "/diagnostics"]
        if not conns:
            return None
        for conn, _, data in reader.messages(connections=conns):
            msg = store.deserialize_cdr(data, conn.msgtype)
            for st in msg.status:
                if st.name.rsplit("/", 1)[-1].startswith("hydraulic_driver:"):   # "left/hydraulic_driver: loop" too
                    last = {kv.key: kv.value for kv in st.values}
                    last["_message"] = st.message
    return last


def bag_metrics(bag: Path, cfg, duration_s: float) -> dict:
    """Loop counters from the recorded bag alone (run_metrics), plus its last driver diagnostics."""
    import numpy as np

    from ..analysis.bagdata import load_run
    from ..analysis.run_metrics import metrics_for_config

    t0 = time.monotonic()
    run = load_run(bag)
    m = metrics_for_config(run, cfg, duration_s)
    T = cfg.loop.sample_period_s
    t = run.t_s
    out = {
        "n_samples": int(len(run)),
        "complete": bool(run.complete),
        "deadline_misses": int(np.sum(np.diff(t) > 1.5 * T)) if len(run) >= 2 else 0,
        "deadline_miss_ratio": m.get("deadline_miss_ratio"),
        "late_commands": m.get("n_late_commands"),
        "late_command_ratio": m.get("late_command_ratio"),
        "missing_commands": m.get("n_missing_commands"),
        "period_max_ms": m.get("period_max_ms"),
        "jitter_p99_ms": m.get("jitter_p99_ms"),
        "sample_to_command_latency_ms": m.get("sample_to_command_latency_ms"),
        "rms_error_N": m.get("rms_error_N"),
        "warnings": list(run.warnings),
    }
    del run
    try:
        diag = last_recorded_driver_status(bag)
    except Exception as exc:   # noqa: BLE001 - informative only
        diag, out["diagnostics_error"] = None, f"{type(exc).__name__}: {exc}"
    out["recorded_driver_diagnostics"] = {k: diag.get(k) for k in (*DRIVER_COUNTERS, "_message")} if diag else None
    out["watchdog_trips"] = _int(diag.get("watchdog_trips")) if diag else None
    out["analysis_s"] = round(time.monotonic() - t0, 3)
    return out


def soak(*, duration_s: float, config: Path, scenario: str = "paper", controller: str = "adaptive",
         interval_s: float = 10.0, warmup_s: float = 60.0, out_dir: Path | None = None,
         domain_id: int | None = None, bag_metrics_on: bool = True, delete_bag: bool = False) -> dict:
    """One soak run; returns the report (what ``--json`` writes)."""
    from ..core.params import load_config
    from ..core.scenarios import get_scenario
    from .launch_spec import stack_spec
    from .run import ros_env, run_stack

    cfg = load_config(config)
    get_scenario(scenario)
    started = _dt.datetime.now().astimezone()
    out_dir = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="lepex_soak_"))
    bag = out_dir / "bag"
    if bag.exists() and any(bag.iterdir()):
        raise ValueError(f"{bag} exists and is not empty; choose a new --out")
    logs = out_dir / "bag_logs"      # where lepex run puts them: lepex analyze finds params.yaml
    logs.mkdir(parents=True, exist_ok=True)
    spec = stack_spec(cfg, scenario=scenario, controller=controller, mode="realtime", duration_s=duration_s,
                      record_dir=bag)
    params = spec.write_params_file(logs / "params.yaml")
    env = ros_env(domain_id)
    holder: dict = {}

    def during(monitor, procs) -> None:
        holder["sampler"] = sampler = RssSampler(procs, monitor, interval_s)
        sampler.start()

    print(f"lepex soak: realtime, {duration_s:g} s, {len(spec.nodes)} processes, ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}, "
          f"RSS every {interval_s:g} s, bag {bag}", flush=True)
    error = None
    status: dict = {}
    wall = None
    codes: dict = {}
    try:
        status, wall, codes = run_stack(spec, params, env, logs, timeout_s=60.0 + 2.0 * duration_s, during=during)
    except RuntimeError as exc:
        error = str(exc)
    finally:
        sampler = holder.get("sampler")
        if sampler is not None:
            sampler.stop()
    sampler = holder.get("sampler")
    report: dict = {
        "kind": "lepex soak",
        "started": started.isoformat(timespec="seconds"),
        "mode": "realtime", "duration_s": float(duration_s), "wall_s": wall,
        "config": str(config), "scenario": scenario, "controller": controller,
        "interval_s": float(interval_s), "warmup_s": float(warmup_s),
        "host": {"hostname": platform.node(), "kernel": platform.release(), "cpus": os.cpu_count(),
                 "python": platform.python_version()},
        "domain_id": int(env["ROS_DOMAIN_ID"]),
        "out_dir": str(out_dir), "bag": str(bag), "logs": str(logs),
        "error": error, "exit_codes": codes,
    }
    rss = {}
    if sampler is not None:
        for name, samples in sampler.rss.items():
            rss[name] = {"pid": sampler.pids.get(name), **rss_trend(samples, warmup_s),
                         "samples": [[t, kib] for t, kib in samples]}
        report["driver_timeline"] = sampler.driver
        report["sampler_errors"] = sampler.errors
    report["rss"] = rss
    report["driver_final"] = {
        **{k: _int(status.get(k)) for k in DRIVER_COUNTERS},
        "message": status.get("_message"), "finished": status.get("finished"),
        "applied_voltage_V": status.get("applied_voltage_V"),
    }
    if bag_metrics_on and error is None and bag.exists():
        try:
            report["bag_metrics"] = bag_metrics(bag, cfg, duration_s)
        except Exception as exc:   # noqa: BLE001 - the RSS report is still worth writing
            report["bag_metrics"] = {"error": f"{type(exc).__name__}: {exc}"}
    else:
        report["bag_metrics"] = None
    report["bag_size_bytes"] = sum(p.stat().st_size for p in bag.glob("*")) if bag.exists() else None
    if delete_bag and bag.exists():
        shutil.rmtree(bag)
        report["bag_deleted"] = True
    return report


def _mib(kib) -> str:
    return "-" if kib is None else f"{kib / 1024:.1f}"


def _num(v, fmt: str = "{}") -> str:
    return "-" if v is None else fmt.format(v)


def format_markdown(report: dict, *, heading_level: int = 2) -> str:
    """The report as Markdown: a dated heading, the RSS table, the loop-counter table."""
    h = "#" * heading_level
    lines = [f"{h} Soak {report['started'][:16].replace('T', ' ')}: realtime {report['duration_s']:g} s, "
             f"{report['scenario']} / {report['controller']}", ""]
    host = report["host"]
    wall = report.get("wall_s")
    lines += [f"Host {host['hostname']} ({host['cpus']} CPUs, Linux {host['kernel']}, Python {host['python']}); "
              f"RSS (VmRSS) sampled every {report['interval_s']:g} s, trend = least-squares slope after "
              f"{report['warmup_s']:g} s of warm-up" + (f"; wall {wall:.1f} s." if wall is not None else "."), ""]
    if report.get("error"):
        lines += [f"**Run failed:** {report['error'].splitlines()[0]}", ""]
    lines += ["| process | samples | RSS start [MiB] | RSS end [MiB] | RSS max [MiB] | trend [KiB/min] |",
              "|---|---|---|---|---|---|"]
    for name, r in report["rss"].items():
        slope = r.get("slope_kib_per_min")
        lines.append(f"| {name} | {r['n_samples']} | {_mib(r['start_kib'])} | {_mib(r['end_kib'])} | "
                     f"{_mib(r['max_kib'])} | {_num(slope, '{:+.1f}')} |")
    d = report["driver_final"]
    b = report.get("bag_metrics") or {}
    lines += ["", "| loop counter | driver diagnostics (final) | bag |", "|---|---|---|",
              f"| samples | {_num(d.get('sample'))} | {_num(b.get('n_samples'))} |",
              f"| deadline misses (period > 1.5 T) | {_num(d.get('deadline_misses'))} | "
              f"{_num(b.get('deadline_misses'))} |",
              f"| late commands | {_num(d.get('late_commands'))} | {_num(b.get('late_commands'))} |",
              f"| watchdog trips | {_num(d.get('watchdog_trips'))} | {_num(b.get('watchdog_trips'))} "
              "(last recorded diagnostics) |",
              f"| overruns (skipped deadlines) | {_num(d.get('overruns'))} | - |"]
    lat = b.get("sample_to_command_latency_ms") or {}
    if lat.get("n"):
        lines += ["", f"Sample-to-command latency (bag): p50 {lat['p50']:.3f} ms, p99 {lat['p99']:.3f} ms, "
                      f"max {lat['max']:.3f} ms over {lat['n']} commands."]
    bad = {n: c for n, c in (report.get("exit_codes") or {}).items() if c not in (0, -signal.SIGINT)}
    if bad:
        lines += ["", f"Processes that did not stop cleanly: {bad}."]
    return "\n".join(lines) + "\n"


DESCRIPTION = ("Soak benchmark: the realtime stack for a long run; RSS trend per process, deadline misses, late "
               "commands, watchdog trips.")


def build_parser() -> argparse.ArgumentParser:
    """``python -m lepex_ros.app.soak``'s parser (the same options as ``lepex soak``)."""
    p = argparse.ArgumentParser(prog="python -m lepex_ros.app.soak", description=DESCRIPTION)
    _add_options(p)
    return p


def register(sub) -> None:
    """``lepex soak`` (the CLI's subcommand; ``python -m lepex_ros.app.soak`` takes the same options)."""
    p = sub.add_parser("soak", help="soak benchmark: the realtime stack for a long run (not in CI)",
                       description=DESCRIPTION)
    _add_options(p)
    p.set_defaults(func=lambda args: run_args(args, "lepex soak"))


def _add_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=1800.0, help="run length [s] (default 1800)")
    p.add_argument("--json", type=Path, help="write the report JSON here")
    p.add_argument("--markdown", type=Path, metavar="PATH",
                   help="append the report as a dated section to this Markdown file (e.g. docs/BENCHMARKS.md)")
    p.add_argument("--config", type=Path, default=REPO_CONFIG if REPO_CONFIG.exists() else None,
                   help=f"rig YAML (default {REPO_CONFIG})")
    p.add_argument("--scenario", default="paper", help="scenario name (default paper)")
    p.add_argument("--controller", default="adaptive", choices=("adaptive", "pid", "literal"))
    p.add_argument("--interval", type=float, default=10.0, help="RSS sampling period [s] (default 10)")
    p.add_argument("--warmup", type=float, default=60.0,
                   help="samples before this many seconds are left out of the trend (default 60)")
    p.add_argument("--out", type=Path, help="directory for the bag and logs (default: a new /tmp/lepex_soak_*)")
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: the environment's, else random)")
    p.add_argument("--no-bag-metrics", action="store_true", help="skip the metrics from the bag (memory, time)")
    p.add_argument("--delete-bag", action="store_true", help="remove the bag at the end (the logs stay)")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_args(args, "python -m lepex_ros.app.soak", argv)


def run_args(args: argparse.Namespace, prog: str, argv: list[str] | None = None) -> int:
    """Run the soak for parsed ``args``; the exit code (2: bad options, 1: the run failed)."""
    if args.config is None:
        print("lepex soak: error: --config is required (no config/paper_rig.yaml next to the package)", file=sys.stderr)
        return 2
    if args.duration <= 0 or args.interval <= 0:
        print("lepex soak: error: --duration and --interval must be positive", file=sys.stderr)
        return 2
    try:
        report = soak(duration_s=args.duration, config=args.config, scenario=args.scenario,
                      controller=args.controller, interval_s=args.interval, warmup_s=args.warmup,
                      out_dir=args.out, domain_id=args.domain_id, bag_metrics_on=not args.no_bag_metrics,
                      delete_bag=args.delete_bag)
    except ValueError as exc:
        print(f"lepex soak: error: {exc}", file=sys.stderr)
        return 2
    report["command"] = " ".join([prog, *(sys.argv[2 if prog == "lepex soak" else 1:] if argv is None else argv)])
    text = format_markdown(report)
    print(text, end="")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2, default=str) + "\n")   # keys in report order
        print(f"  report written to {args.json}")
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        with open(args.markdown, "a", encoding="utf-8") as fh:
            fh.write("\n" + text + f"\nCommand: `{report['command']}`\n")
        print(f"  section appended to {args.markdown}")
    if report.get("error"):
        print(f"lepex soak: the run failed: {report['error']}", file=sys.stderr)
        return 1
    bad = {n: c for n, c in report["exit_codes"].items() if c not in (0, -signal.SIGINT)}
    if bad:
        print(f"lepex soak: processes did not stop cleanly: {bad} (logs in {report['logs']})", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
