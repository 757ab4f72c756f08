"""``lepex analyze`` and ``lepex export``: offline analysis of recorded runs (ROS-free, no rclpy).

``lepex analyze BAG [BAG ...] [--json PATH] [--plots DIR] [--table PATH.md] [--csv PATH.csv]
[--eval-start S] [--config FILE] [--set KEY=VALUE ...] [--mode lockstep|realtime] [--namespace NAME]
[--no-progress]``

    From the bag alone: the metrics JSON of ``lepex sim`` / ``lepex run`` (:func:`analysis_metrics`:
    :func:`~lepex_ros.analysis.run_metrics.run_metrics` plus ``saturation_time_s``,
    ``n_saturated_samples``, ``n_deadline_misses`` and what the recorded parameters say:
    ``scenario``, ``controller``, ``reference``), figures like the paper's Figs. 4-7 plus the latency
    and loop-period histograms. One bag: the JSON is that bag's metrics dict (the shape of ``lepex
    run --json``) and figures go straight into DIR. Several bags: the JSON is ``{"runs": [one entry per
    bag, in argument order, each with its "label"], "table_columns": [...]}``, figures go into
    ``DIR/<label>/`` and a side-by-side table (one row per bag) is printed and written as Markdown
    (``--table``) and CSV (``--csv``). A cut bag is analysed up to the cut, its warnings printed on
    stderr and kept in the JSON (``warnings``, ``bag_complete: false``). A bag that cannot be read or
    lacks required topics is reported (the error names the missing topics), the other bags are still
    analysed, and the exit status is 2. ``--namespace NAME`` reads the stack ``lepex run --namespace
    NAME`` recorded from a bag holding several (a bag of several stacks without it is refused, the
    error lists their namespaces; a bag of one stack needs none).

``lepex analyze BAG --rerun observer|controller [--config FILE] [--set KEY=VALUE ...] [--scenario NAME]
[--controller KIND] [--feed answered|all] [--json PATH] [--plots DIR]``

    Re-runs the observer or the controller core offline (:mod:`lepex_ros.analysis.rerun`) with the
    parameters of FILE (+ ``--set``) and reports the per-sample difference against the recording.
    Defaults, each read from the recorded parameter file (:func:`recorded_params_path`: the
    ``<bag>_logs/params.yaml`` ``lepex run`` writes next to the bag, ``<bag>.params.yaml`` as the sample
    bags of bags/ ship it, or ``params.yaml`` inside the bag directory) when there is one: ``--config`` that file itself (so the plain re-run reproduces the
    recording), ``--scenario`` the re-run node's ``scenario`` parameter (``rbf_observer`` /
    ``force_controller``), ``--controller`` ``force_controller``'s ``controller_kind``; without a
    recorded file ``--config`` is required, the scenario is ``paper`` and the controller ``adaptive``
    (a warning says so). ``scenario_source`` in the JSON says where the scenario came from. ``--feed``:
    which samples are fed (see :mod:`lepex_ros.analysis.rerun`; default ``answered``, the samples the
    recorded node answered, which reproduces realtime runs too).

``lepex export BAG --csv DIR [--config FILE] [--eval-start S] [--mode ...]``

    ``DIR/samples.csv``: one row per sample, columns ``stamp_ns`` and every :class:`RunData` field
    (names end in their unit, e.g. ``force_meas_N``, ``t_s``; ``has_*`` are 0/1; ``*_log_ns`` are int64
    ns with :data:`~lepex_ros.analysis.bagdata.MISSING_NS` for "no message"; floats are written with
    17 significant digits, so they read back bit-exact; NaN is ``nan``), ``DIR/metrics.json``: the
    metrics of ``lepex analyze`` plus ``columns`` (each column's meaning and unit).

Analysis parameters (``--config``, default the schema defaults, i.e. the values of
config/paper_rig.yaml): ``plant.valve_voltage_limit_V`` (saturation), ``loop.sample_period_s``
(deadline misses, saturation time), ``loop.eval_start_s`` (``--eval-start`` overrides it; 1.0 s).
When the recorded parameter file says otherwise for one of them, a warning says so.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ..core.metrics import format_metric_rows
from ..core.params import Config, load_config
from ..analysis.bagdata import FIELD_DOC, BagDataError, RunData, load_run

from ..analysis.summary import (SUMMARY_KEYS, TABLE_COLUMNS, RecordedParams, analysis_metrics,  # noqa: F401
                                format_table_csv, format_table_markdown, read_recorded_params)

__all__ = ["cmd_analyze", "cmd_export", "register", "write_run_figures", "write_samples_csv"]

PROG = "lepex analyze"

def _summary(label: str, m: dict) -> str:
    head = (f"{PROG}: {label}: mode={m.get('mode')} scenario={m.get('scenario')} controller={m.get('controller')} "
            f"duration={m.get('duration_s', float('nan')):g} s, error from {m.get('error_source')}")
    return "\n".join([head] + format_metric_rows(m, SUMMARY_KEYS))


# --------------------------------------------------------------------------- figures

def write_run_figures(run: RunData, m: dict, out_dir, *, title: str = "") -> list[Path]:
    """Figs. 4-7 (force, reference, applied voltage, estimate; samples where force, reference and
    voltage are all recorded) plus the latency and loop-period histograms."""
    from .plots import LATENCY_LABELS, plot_histograms, plot_paper_figures

    force = run.force_true_N if m.get("error_source") == "sim_truth" else run.force_meas_N
    ok = np.isfinite(force) & np.isfinite(run.ref_N) & np.isfinite(run.u_applied_V)
    ac = m["analysis_config"]
    paths = plot_paper_figures(out_dir, run.t_s[ok], force[ok], run.ref_N[ok], run.u_applied_V[ok],
                               est_FL_N=run.force_hat_N[ok], title=title, eval_start_s=m["eval_start_s"],
                               u_limit_V=ac["u_limit_V"])
    lat = run.latency_s
    per = run.period_s
    paths += plot_histograms(out_dir, latency_ms=1e3 * lat[np.isfinite(lat)], period_ms=1e3 * per[np.isfinite(per)],
                             nominal_period_ms=1e3 * ac["sample_period_s"],
                             latency_label=LATENCY_LABELS[run.latency_source])
    return [Path(p) for p in paths]


# --------------------------------------------------------------------------- helpers

def _progress(total: int, desc: str, disabled: bool, unit: str = "step"):
    from tqdm import tqdm

    # disable=None: tqdm switches itself off when stderr is not a terminal
    return tqdm(total=total, desc=desc, unit=unit, disable=True if disabled else None, leave=False,
                file=sys.stderr, dynamic_ncols=True)


def _labels(bags: list[Path]) -> list[str]:
    names = [b.name for b in bags]
    if len(set(names)) == len(names):
        return names
    longer = [f"{b.parent.name}_{b.name}" if b.parent.name else b.name for b in bags]
    if len(set(longer)) == len(longer):
        return longer
    return [f"{i + 1}_{n}" for i, n in enumerate(names)]


def _config(args, *, need: bool = False, recorded: RecordedParams | None = None) -> tuple[Config, str]:
    from ..core.params import parse_set_overrides

    overrides = parse_set_overrides(args.set)
    if args.config is not None:
        return load_config(args.config, overrides=overrides), str(args.config)
    if recorded is not None and need:
        return load_config(recorded.path, overrides=overrides), str(recorded.path)
    if need:
        raise ValueError("--rerun needs --config FILE (no recorded params.yaml found next to the bag: "
                         "looked for <bag>_logs/params.yaml, <bag>.params.yaml and <bag>/params.yaml)")
    cfg = Config().replace(**overrides) if overrides else Config()
    return cfg, "schema defaults (the values of config/paper_rig.yaml)"


def _write_json(path: Path, data) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, sort_keys=True, default=str, allow_nan=True) + "\n")


def _stderr(text: str) -> None:
    from tqdm import tqdm

    tqdm.write(text, file=sys.stderr)   # clears and redraws an active progress bar around the text


def _error(msg: str) -> None:
    _stderr(f"{PROG}: error: {msg}")


def _warn(label: str, msg: str) -> None:
    _stderr(f"{PROG}: warning: {label}: {msg}")


# --------------------------------------------------------------------------- lepex analyze

def cmd_analyze(args: argparse.Namespace) -> int:
    if args.rerun:
        return cmd_rerun(args)
    only_rerun = [opt for opt, given in (("--scenario", args.scenario), ("--controller", args.controller),
                                         ("--feed", args.feed != "answered")) if given]
    if only_rerun:
        _error(f"{', '.join(only_rerun)}: only meaningful with --rerun observer|controller")
        return 2
    cfg, source = _config(args)
    bags = [Path(b) for b in args.bags]
    labels = _labels(bags)
    several = len(bags) > 1
    stages = 3 if args.plots else 2
    entries: list[dict] = []
    status = 0
    with _progress(len(bags) * stages, "analyze", args.no_progress) as bar:
        for bag, label in zip(bags, labels):
            bar.set_postfix_str(f"{label}: loading")
            try:
                run = load_run(bag.resolve(), mode=args.mode, namespace=args.namespace)
            except BagDataError as exc:
                _error(str(exc))
                entries.append({"label": label, "bag": str(bag.resolve()), "error": str(exc)})
                status = 2
                bar.update(stages)
                continue
            bar.update(1)
            bar.set_postfix_str(f"{label}: metrics")
            extra: list[str] = []
            recorded = read_recorded_params(bag, extra)
            try:
                m = analysis_metrics(run, cfg, eval_start_s=args.eval_start, recorded=recorded, config_source=source)
            except ValueError as exc:
                _error(f"{bag}: {exc}")
                entries.append({"label": label, "bag": str(bag.resolve()), "error": str(exc)})
                status = 2
                bar.update(stages - 1)
                continue
            m["warnings"] = m["warnings"] + extra
            m["label"] = label
            for w in m["warnings"]:
                _warn(label, w)
            bar.update(1)
            if args.plots:
                bar.set_postfix_str(f"{label}: figures")
                out = Path(args.plots) / label if several else Path(args.plots)
                title = " / ".join(str(x) for x in (label, m.get("scenario"), m.get("controller"), m.get("mode"))
                                   if x is not None)
                m["figures"] = [str(p) for p in write_run_figures(run, m, out, title=title)]
                bar.update(1)
            entries.append(m)

    good = [e for e in entries if "error" not in e]
    if several:
        print(format_table_markdown(entries), end="")
    elif good:
        print(_summary(good[0]["label"], good[0]))
    if args.json and (several or good):
        _write_json(args.json, {"runs": entries, "table_columns": [c for c, _ in TABLE_COLUMNS]}
                    if several else good[0])
        print(f"  metrics written to {args.json}")
    if args.table:
        Path(args.table).parent.mkdir(parents=True, exist_ok=True)
        Path(args.table).write_text(format_table_markdown(entries))
        print(f"  table written to {args.table}")
    if args.csv:
        Path(args.csv).parent.mkdir(parents=True, exist_ok=True)
        Path(args.csv).write_text(format_table_csv(entries))
        print(f"  table (CSV) written to {args.csv}")
    for e in good:
        if e.get("figures"):
            print(f"  figures ({e['label']}): {', '.join(e['figures'])}")
    return status


# --------------------------------------------------------------------------- lepex analyze --rerun

def cmd_rerun(args: argparse.Namespace) -> int:
    from ..core.scenarios import get_scenario
    from ..analysis.rerun import rerun
    from .plots import plot_rerun

    if len(args.bags) != 1:
        _error(f"--rerun takes one bag, got {len(args.bags)}")
        return 2
    if args.table or args.csv:
        _error("--table / --csv compare several bags; they do not apply to --rerun")
        return 2
    bag = Path(args.bags[0]).resolve()
    warnings: list[str] = []
    recorded = read_recorded_params(bag, warnings)
    cfg, source = _config(args, need=True, recorded=recorded)
    try:
        run = load_run(bag, mode=args.mode, namespace=args.namespace)
    except BagDataError as exc:
        _error(str(exc))
        return 2
    warnings = list(run.warnings) + warnings
    node = "rbf_observer" if args.rerun == "observer" else "force_controller"
    if args.scenario:
        scenario, scenario_source = args.scenario, "--scenario"
    else:
        scenario, scenario_source = (recorded.value("scenario", (node, "hydraulic_driver"))
                                     if recorded is not None else (None, None))
        if scenario is None:
            scenario, scenario_source = "paper", "default (no recorded scenario)"
            warnings.append("no recorded scenario (no params.yaml next to the bag): the model is scenario "
                            "'paper'; pass --scenario to choose")
    get_scenario(str(scenario))  # ValueError (exit 2) for an unknown name
    kind, kind_source = None, None
    if args.rerun == "controller":
        if args.controller:
            kind, kind_source = args.controller, "--controller"
        else:
            kind, kind_source = (recorded.value("controller_kind", ("force_controller",))
                                 if recorded is not None else (None, None))
            if kind is None:
                kind, kind_source = "adaptive", "default (no recorded controller_kind)"
                warnings.append("no recorded controller_kind: re-running 'adaptive'; pass --controller to choose")
    runout = (recorded.value("preview_runout", ("force_controller",))[0] if recorded is not None else None) or "wait"
    for w in warnings:
        _warn(bag.name, w)

    with _progress(len(run), f"re-run {args.rerun}", args.no_progress or len(run) < 20000, unit="sample") as bar:
        res = rerun(run, args.rerun, cfg, str(scenario), kind=kind or "adaptive", feed=args.feed,
                    eval_start_s=args.eval_start, progress=bar.update, runout_mode=runout)
    s = res.summary
    s.update({"bag": str(bag), "config": source, "overrides": list(args.set), "scenario_source": scenario_source,
              "bag_complete": bool(run.complete), "mode": run.mode, "warnings": warnings})
    if kind_source:
        s["controller_source"] = kind_source

    print(f"{PROG} --rerun {args.rerun}: {bag.name}, config {source}"
          + (f" + {', '.join(args.set)}" if args.set else "")
          + f", scenario {scenario} ({scenario_source})" + (f", controller {kind} ({kind_source})" if kind else ""))
    for name, st in s["difference"].items():
        if st["n"]:
            first = "" if st["first_t_s"] is None else f", first above {st['tolerance']:.3g} at t = {st['first_t_s']:.4f} s"
            print(f"  {name:<28} max |re-run - recorded| {st['max_abs']:.6g} (t = {st['t_max_s']:.4f} s), "
                  f"rms {st['rms']:.6g}, n = {st['n']}{first}")
    print(f"  {'reproduced':<28} {s['reproduced']}")
    for note in s["notes"]:
        print(f"  note: {note}")
    for key, value in s["rerun_metrics"].items():
        rec = s["recorded_metrics"].get(key)
        fmt = (lambda v: "-" if v is None else (f"{v:.6g}" if isinstance(v, float) else str(v)))
        print(f"  {key:<28} re-run {fmt(value)}  recorded {fmt(rec)}")
    if args.plots:
        title = f"{bag.name} / {scenario}" + (f" / {kind}" if kind else "")
        s["figures"] = [str(p) for p in plot_rerun(res, args.plots, title=title)]
        print(f"  figures: {', '.join(s['figures'])}")
    if args.json:
        _write_json(args.json, s)
        print(f"  report written to {args.json}")
    return 0


# --------------------------------------------------------------------------- lepex export

def write_samples_csv(run: RunData, path, *, progress=None, chunk: int = 5000) -> Path:
    """``stamp_ns`` + every field of ``run``, one row per sample (see the module docstring)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = ["stamp_ns", *run.fields]
    cols = [run.samples, *run.fields.values()]
    N = len(run)
    with open(path, "w", newline="") as fh:
        fh.write(",".join(names) + "\n")
        for start in range(0, N, chunk):
            stop = min(N, start + chunk)
            parts = []
            for c in cols:
                part = c[start:stop]
                if part.dtype == bool:
                    parts.append(part.astype(np.int8).astype(str).tolist())
                elif np.issubdtype(part.dtype, np.integer):
                    parts.append([str(int(v)) for v in part.tolist()])
                else:
                    parts.append([("nan" if v != v else repr(v)) for v in part.tolist()])
            fh.write("".join(",".join(row) + "\n" for row in zip(*parts)))
            if progress is not None:
                progress(stop - start)
    return path


def cmd_export(args: argparse.Namespace) -> int:
    cfg, source = _config(args)
    bag = Path(args.bag).resolve()
    out = Path(args.csv)
    try:
        run = load_run(bag, mode=args.mode, namespace=args.namespace)
    except BagDataError as exc:
        print(f"lepex export: error: {exc}", file=sys.stderr)
        return 2
    extra: list[str] = []
    recorded = read_recorded_params(bag, extra)
    try:
        m = analysis_metrics(run, cfg, eval_start_s=args.eval_start, recorded=recorded, config_source=source)
    except ValueError as exc:
        print(f"lepex export: error: {bag}: {exc}", file=sys.stderr)
        return 2
    m["warnings"] = m["warnings"] + extra
    for w in m["warnings"]:
        print(f"lepex export: warning: {bag.name}: {w}", file=sys.stderr)
    with _progress(len(run), "export", args.no_progress or len(run) < 20000, unit="row") as bar:
        csv_path = write_samples_csv(run, out / "samples.csv", progress=bar.update)
    m["columns"] = {"stamp_ns": "int64 driver sample stamp [ns] (sim time k*T in lockstep, wall clock in realtime)",
                    **{name: FIELD_DOC.get(name, "") for name in run.fields}}
    _write_json(out / "metrics.json", m)
    print(f"lepex export: {len(run)} samples x {len(run.fields) + 1} columns -> {csv_path}; metrics -> "
          f"{out / 'metrics.json'}")
    return 0


# --------------------------------------------------------------------------- argparse

def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=None,
                   help="parameter file for the analysis (u limit, sample period, eval start; a ROS params file "
                        "such as <bag>_logs/params.yaml works too); default: the schema defaults")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one parameter of the config (repeatable), e.g. controller.K2=30")
    p.add_argument("--eval-start", type=float, default=None, metavar="S",
                   help="evaluation window start [s] (default: the config's loop.eval_start_s, 1.0)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default=None,
                   help="override the run mode detected from the stamps")
    p.add_argument("--namespace", default=None, metavar="NAME",
                   help="the stack to read in a bag holding several (lepex run --namespace NAME; e.g. left); "
                        "default: the bag's only one (a bag of several without it is refused, naming them)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def register(subparsers) -> None:
    """Add ``analyze`` and ``export`` to the ``lepex`` subcommands."""
    from ..core.scenarios import SCENARIOS

    a = subparsers.add_parser(
        "analyze", help="metrics, figures and tables of recorded runs, or an offline re-run (no ROS needed)",
        description="Analyse recorded runs (rosbag2/MCAP) without ROS: the metrics of lepex sim, figures, a "
                    "side-by-side table for several bags; or --rerun the observer/controller with other parameters.")
    a.add_argument("bags", nargs="+", type=Path, metavar="BAG", help="rosbag2 directory (or .mcap file)")
    a.add_argument("--json", type=Path, help="write the metrics JSON (one bag: its metrics; several: {runs: [...]})")
    a.add_argument("--plots", type=Path, metavar="DIR",
                   help="write Figs. 4-7 and latency/period histograms (several bags: DIR/<bag>/)")
    a.add_argument("--table", type=Path, metavar="PATH.md", help="write the side-by-side table as Markdown")
    a.add_argument("--csv", type=Path, metavar="PATH.csv", help="write the side-by-side table as CSV")
    a.add_argument("--rerun", choices=("observer", "controller"),
                   help="re-run the observer or the controller offline with --config (+ --set) and report the "
                        "difference against the recording")
    a.add_argument("--scenario", choices=sorted(SCENARIOS), default=None,
                   help="--rerun: the model's scenario (default: the recorded one from <bag>_logs/params.yaml, "
                        "else paper)")
    a.add_argument("--controller", choices=("adaptive", "pid", "literal"), default=None,
                   help="--rerun controller: control law (default: the recorded controller_kind, else adaptive)")
    a.add_argument("--feed", choices=("answered", "all"), default="answered",
                   help="--rerun: feed the samples the recorded node answered (default; what it integrated, also in "
                        "realtime where it misses some) or every recorded sample")
    _common(a)
    a.set_defaults(func=cmd_analyze)

    e = subparsers.add_parser("export", help="write a recorded run's sample-aligned arrays to CSV (+ metrics.json)",
                              description="Load a recorded run (every topic aligned on the driver's sample stamps, "
                                          "NaN where a sample has no message) and write samples.csv with one column "
                                          "per field, units in the names, plus metrics.json as lepex analyze "
                                          "computes it.")
    e.add_argument("bag", type=Path, metavar="BAG", help="rosbag2 directory (or .mcap file)")
    e.add_argument("--csv", type=Path, required=True, metavar="DIR", help="output directory (samples.csv, metrics.json)")
    _common(e)
    e.set_defaults(func=cmd_export)
