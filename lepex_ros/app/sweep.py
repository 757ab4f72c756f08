"""``lepex sweep``: run a parameter grid of offline closed-loop simulations across processes.

```sh
lepex sweep --grid FILE [--jobs N] [--engine local|dask] [--scheduler ADDRESS] [--batch B] [--out PATH.csv] [--json PATH] [--markdown PATH] [--no-progress]
            [--model-scale FIELD=FACTOR,...] [--truth-set FIELD=VALUE,...]
```

``--model-scale`` / ``--truth-set`` (as ``lepex sim``'s, :mod:`lepex_ros.core.mismatch`) apply to every
point of the grid: checked on every point before the first run, recorded in the JSON.

Grid file (YAML)::

    config: paper_rig.yaml          # rig YAML; a relative path is relative to THE GRID FILE's folder
    scenario: paper                 # paper | robust                       (default paper)
    controller: adaptive            # adaptive | pid | literal             (default adaptive)
    duration_s: 3.0                 # simulated seconds per point          (default: the scenario's)
    reference: "sine:amplitude_N=200,frequency_hz=1.5"   # optional, as `lepex sim --reference`
    fixed:                          # optional: flat schema keys held for every point
      controller.residual_filter_rad_s: 1500.0
    grid:                           # flat schema keys -> non-empty lists; the points are the
      controller.adaptation_gain: [30.0, 100.0]       #   cartesian product, first key slowest
      controller.feedback_pole_slow_rad_s: [300.0, 600.0, 1200.0]

Validation
    Everything is checked before the first run: the top-level keys, scenario, controller,
    duration, reference spec, every ``fixed`` and ``grid`` key and value against the parameter
    schema (:func:`~lepex_ros.core.params.validate_value`), and every grid point as a whole
    configuration (:meth:`Config.replace`, i.e. the cross-parameter constraints such as
    ``controller.K2 > 1``). The first problem is raised as a
    :class:`~lepex_ros.core.params.ParameterError` naming the grid file, the key, the value and the
    allowed range; an invalid combination is named with all its grid values (and how many points
    are invalid). A refused grid runs nothing (``lepex`` exits 2).
Running
    Each point is one :func:`lepex_ros.core.sim.run_closed_loop` call, run by the engine of
    :mod:`lepex_ros.app.engine` (``--engine dask``, ``--scheduler``, ``--batch``: docs/campaign.md;
    ``--workers`` is another name for ``--jobs``). With the local engine ``--jobs N`` (default: the
    CPUs this process may use) runs them in a :class:`concurrent.futures.ProcessPoolExecutor` with
    the ``spawn`` start method (fresh interpreters, no forked threads); ``--jobs 1`` runs them one
    after the other in this process. A point whose run raises (e.g. a diverging loop's non-finite
    signals) is recorded with ``status`` ``error`` and the exception text, and the sweep goes on.
    With ``--batch B`` >= 16 the points of a batch that can share a vectorised batch loop
    (core/batch_loop.py: ``adaptive``, one plant kind, period, sub-steps, integrator and length) run
    in one (their metrics carry ``batch_size``; ``point_wall_s`` is their share of its wall time).
    A tqdm progress bar on stderr counts the points (off with ``--no-progress`` or when stderr is
    not a terminal). Ctrl-C stops the sweep: the running points finish, the others are recorded as
    ``cancelled`` and the outputs are still written (exit 130).
Determinism
    The numbers depend only on the grid: every random draw is seeded from the configuration
    (``observer.seed``, ``controller.seed``, ``sensors.seed``), so any ``--jobs`` gives the same
    metrics (only the timings differ); the batch loop changes them by float rounding only (<= 1e-9 N). Put a seed key in ``grid`` to repeat a point with other draws.
Output
    stdout: the results as a Markdown table sorted by ``max_abs_error_N`` (failed points last),
    then the total wall time, the sum and mean of the per-point wall times (each point timed in its
    worker around the whole run: set-up, loop and metrics) and the speed-up (sum / total), and the
    best point. The per-point walls are measured under the sweep's own load (on 2 cores two busy
    workers run slower than one lone run), so the speed-up says how much the pool overlapped the
    points; compare the total with ``--jobs 1`` for the gain over a serial sweep. ``--markdown``
    writes the same table. ``--out`` writes a CSV, one row per point in
    grid order: ``point`` (1-based), the grid keys, ``max_abs_error_N``, ``rms_error_N``,
    ``peak_abs_u_V``, ``wall_s`` and ``real_time_factor`` (of the simulated loop, as in ``lepex
    sim``), ``point_wall_s``, ``status`` (ok | error | cancelled) and ``error``; floats at full
    precision. ``--json`` writes the sweep (grid, timings) with every point's full ``lepex sim``
    metrics dict.
Exit status
    0 when every point was attempted and at least one succeeded, 1 when every point failed,
    2 when the grid file is refused, 130 after Ctrl-C.
"""
from __future__ import annotations

import argparse
import csv
import io
import itertools
import json
import dataclasses
import math
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..core.params import Config, ParameterError, SCHEMA, load_config, read_yaml_mapping, validate_value
from ..core.references import ReferenceSpecError, parse_reference_spec
from ..core.scenarios import SCENARIOS, check_overrides, get_scenario
from .engine import EngineSpec, add_engine_options, default_workers, engine_from_args, run_tasks

__all__ = ["METRIC_COLUMNS", "GridSpec", "PointTask", "cmd_sweep", "format_csv", "format_markdown", "load_grid",
           "register", "run_point", "run_sweep"]

PROG = "lepex sweep"
CONTROLLERS = ("adaptive", "pid", "literal")
TOP_KEYS = ("config", "scenario", "controller", "duration_s", "reference", "fixed", "grid")
METRIC_COLUMNS = ("max_abs_error_N", "rms_error_N", "peak_abs_u_V", "wall_s", "real_time_factor")
ERROR_CELL_CHARS = 80


# --------------------------------------------------------------------------- the grid file

@dataclass(frozen=True)
class PointTask:
    """One grid point, everything a worker process needs (picklable)."""

    index: int                      # 1-based, grid order
    values: dict[str, Any]          # grid key -> value of this point
    cfg: Config
    scenario: str
    controller: str
    duration_s: float | None
    reference: str | None
    mismatch: Any = None            # core.mismatch.Mismatch applied to the point (None: none)


@dataclass(frozen=True)
class GridSpec:
    """A validated grid file."""

    path: Path
    config_path: Path
    scenario: str
    controller: str
    duration_s: float | None
    reference: str | None
    fixed: dict[str, Any]
    grid: dict[str, list]
    points: list[PointTask] = field(repr=False)

    @property
    def keys(self) -> list[str]:
        return list(self.grid)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(v) for v in self.grid.values())


def _fmt_value(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v).lower() if isinstance(v, bool) else str(v)


def _combo(values: Mapping[str, Any]) -> str:
    return ", ".join(f"{k}={_fmt_value(v)}" for k, v in values.items())


def _flat_section(data: Any, source: str, section: str, *, lists: bool) -> dict[str, Any]:
    """``fixed`` / ``grid``: a mapping of flat schema keys; each value (grid: each list item) validated."""
    if data is None and not lists:
        return {}
    if not isinstance(data, Mapping) or (lists and not data):
        allowed = ("a non-empty mapping of flat schema keys (group.key) to lists of values" if lists
                   else "a mapping of flat schema keys (group.key) to values")
        raise ParameterError(source, section, data, allowed, "wrong type")
    src = f"{source} ({section})"
    out: dict[str, Any] = {}
    for key, value in data.items():
        key = str(key)
        if key not in SCHEMA:
            allowed = "a flat schema key such as controller.K1 (see docs/parameters.md)"
            if isinstance(value, Mapping):
                allowed += "; write group.key, not nested groups"
            raise ParameterError(src, key, value, allowed, "unknown key")
        if not lists:
            out[key] = validate_value(key, value, src)
            continue
        if not isinstance(value, list) or not value:
            raise ParameterError(src, key, value, f"a non-empty list of values, each {SCHEMA[key].allowed()}",
                                 "wrong type")
        checked = [validate_value(key, v, src) for v in value]
        dupes = sorted({_fmt_value(v) for v in checked if checked.count(v) > 1})
        if dupes:
            raise ParameterError(src, key, value, "distinct values (each point runs once)",
                                 f"repeated value(s) {', '.join(dupes)}")
        out[key] = checked
    return out


def load_grid(path: str | Path) -> GridSpec:
    """Read and validate a grid file and every point of its grid; nothing is run.

    Raises
    ------
    ParameterError
        The first problem, naming the grid file, the key, the value and the allowed range.
    """
    path = Path(path)
    data, source = read_yaml_mapping(path, "a readable YAML grid file", TOP_KEYS, known="one of the top-level keys")
    for key in ("config", "grid"):
        if key not in data:
            raise ParameterError(source, key, None, "config: a rig YAML path; grid: {group.key: [values...]}",
                                 "missing required key")

    scenario = data.get("scenario", "paper")
    if scenario not in SCENARIOS:
        raise ParameterError(source, "scenario", scenario, "one of " + ", ".join(map(repr, SCENARIOS)),
                             "not an allowed choice")
    controller = data.get("controller", "adaptive")
    if controller not in CONTROLLERS:
        raise ParameterError(source, "controller", controller, "one of " + ", ".join(map(repr, CONTROLLERS)),
                             "not an allowed choice")
    duration = data.get("duration_s")
    if duration is not None:
        if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not (
                math.isfinite(duration) and duration > 0):
            raise ParameterError(source, "duration_s", duration, "finite number > 0 s (or absent: the scenario's)",
                                 "invalid value")
        duration = float(duration)
    reference = data.get("reference")
    if reference is not None:
        if not isinstance(reference, str):
            raise ParameterError(source, "reference", reference, "a spec string KIND:key=value,...", "wrong type")
        try:
            parse_reference_spec(reference)
        except ReferenceSpecError as exc:
            raise ParameterError(source, "reference", reference, "a valid reference spec (as lepex sim --reference)",
                                 str(exc).splitlines()[0]) from None

    cfg_entry = data["config"]
    if not isinstance(cfg_entry, str) or not cfg_entry:
        raise ParameterError(source, "config", cfg_entry, "a rig YAML path (relative: to the grid file's folder)",
                             "wrong type")
    config_path = Path(cfg_entry)
    if not config_path.is_absolute():
        config_path = path.parent / config_path
    if not config_path.is_file():
        raise ParameterError(source, "config", cfg_entry, "a rig YAML path (relative: to the grid file's folder)",
                             f"no such file {str(config_path)!r}")
    base = load_config(config_path)   # its errors name the rig file

    fixed = _flat_section(data.get("fixed"), source, "fixed", lists=False)
    grid = _flat_section(data["grid"], source, "grid", lists=True)
    check_overrides(get_scenario(scenario), fixed, f"{source} (fixed)")
    check_overrides(get_scenario(scenario), {k: v[0] for k, v in grid.items()}, f"{source} (grid)")
    both = [k for k in grid if k in fixed]
    if both:
        raise ParameterError(source, both[0], grid[both[0]], "a key in either fixed or grid, not both",
                             "key in fixed and grid")
    try:
        base = base.replace(**fixed)
    except ParameterError as exc:
        raise ParameterError(f"{source} (fixed, on {config_path})", exc.key, exc.value, exc.allowed, exc.problem) from None

    points: list[PointTask] = []
    bad: list[tuple[int, dict, ParameterError]] = []
    keys = list(grid)
    for i, combo in enumerate(itertools.product(*grid.values()), start=1):
        values = dict(zip(keys, combo))
        try:
            cfg = base.replace(**values)
        except ParameterError as exc:
            bad.append((i, values, exc))
            continue
        points.append(PointTask(i, values, cfg, scenario, controller, duration, reference))
    if bad:
        i, values, exc = bad[0]
        n = math.prod(len(v) for v in grid.values())
        more = f"; {len(bad)} of {n} points are invalid, the first is shown" if len(bad) > 1 else ""
        raise ParameterError(f"{source}: grid point {i} ({_combo(values)})", exc.key, exc.value, exc.allowed,
                             exc.problem + more)
    return GridSpec(path, config_path, scenario, controller, duration, reference, fixed, grid, points)


# --------------------------------------------------------------------------- running

def run_point(task: PointTask) -> dict:
    """Run one point (top level, so that spawned workers can import it); never raises for a failing run."""
    from ..core import sim

    t0 = time.perf_counter()
    try:
        cfg, scenario, reference = _point_inputs(task)
        result = sim.run_closed_loop(cfg, scenario, task.controller, duration_s=task.duration_s, reference=reference)
        metrics, status, error = result.metrics, "ok", ""
    except Exception as exc:   # the run failed: record it, the sweep goes on
        metrics, status, error = {}, "error", f"{type(exc).__name__}: {exc}"
    return {"point": task.index, "values": dict(task.values), "status": status, "error": error,
            "point_wall_s": time.perf_counter() - t0, "metrics": metrics}


def _point_inputs(task: PointTask):
    reference = parse_reference_spec(task.reference) if task.reference else None
    cfg, scenario = task.cfg, get_scenario(task.scenario)
    if task.mismatch is not None:
        from ..core.mismatch import apply

        mm = apply(cfg, scenario, task.mismatch)
        cfg, scenario = mm.cfg, mm.scenario
    return cfg, scenario, reference


def run_points(tasks: list[PointTask]) -> list[dict]:
    """Several points (one submitted batch, ``--batch B``): those that can share a
    :class:`~lepex_ros.core.batch_loop.BatchLoop` run vectorised together (``point_wall_s``: their
    share of its wall time), any other (and a group smaller than
    :func:`~lepex_ros.core.batch_loop.min_batch`, 16: the scalar loop is faster there) by :func:`run_point`."""
    from ..core.batch_loop import BatchElement, batch_key, min_batch, run_batch_closed_loop, unsupported

    rows: list[dict | None] = [None] * len(tasks)
    groups: dict[tuple, list] = {}
    for i, task in enumerate(tasks):
        try:
            cfg, scenario, reference = _point_inputs(task)
        except Exception:
            rows[i] = run_point(task)
            continue
        el = BatchElement(cfg, scenario, reference, task.duration_s, task.controller)
        if unsupported(el):
            rows[i] = run_point(task)
        else:
            groups.setdefault(batch_key(el), []).append((i, el))
    smallest = min_batch()
    for members in groups.values():
        t0 = time.perf_counter()
        try:
            batch = run_batch_closed_loop([el for _, el in members]) if len(members) >= max(2, smallest) else None
        except Exception:
            batch = None
        if batch is None:
            for i, _ in members:
                rows[i] = run_point(tasks[i])
            continue
        share = (time.perf_counter() - t0) / len(members)
        for (i, _), res in zip(members, batch):
            task = tasks[i]
            if isinstance(res, Exception):
                metrics, status, error = {}, "error", f"{type(res).__name__}: {res}"
            else:
                metrics, status, error = res.metrics, "ok", ""
            rows[i] = {"point": task.index, "values": dict(task.values), "status": status, "error": error,
                       "point_wall_s": share, "metrics": metrics}
    return rows


def _not_run(task: PointTask, status: str, error: str) -> dict:
    return {"point": task.index, "values": dict(task.values), "status": status, "error": error,
            "point_wall_s": None, "metrics": {}}


def default_jobs() -> int:
    return default_workers()


def _plant_seconds(task: PointTask) -> float:
    return task.duration_s if task.duration_s is not None else get_scenario(task.scenario).duration_s


def run_sweep(spec: GridSpec, jobs: EngineSpec | int, progress: bool = True) -> tuple[list[dict], float, bool]:
    """Run every point on ``jobs`` (an :class:`EngineSpec`, or a worker count for the local engine);
    returns (rows in grid order, total wall seconds, interrupted)."""
    from tqdm import tqdm

    engine = jobs if isinstance(jobs, EngineSpec) else EngineSpec("local", int(jobs))
    best = math.inf

    def done(row: dict) -> None:
        nonlocal best
        if row["status"] == "ok":
            best = min(best, row["metrics"]["max_abs_error_N"])
        else:
            tqdm.write(f"{PROG}: point {row['point']} ({_combo(row['values'])}): {row['status']}: {row['error']}",
                       file=sys.stderr)

    t0 = time.perf_counter()
    results, interrupted = run_tasks(
        run_point, spec.points, engine, weight=_plant_seconds, unit="plant-s", desc=PROG, progress=progress,
        on_error=lambda t, exc: _not_run(t, "error", f"{type(exc).__name__}: {exc}"), on_result=done,
        batch_fn=run_points)
    total = time.perf_counter() - t0
    rows = [r if r is not None else _not_run(t, "cancelled", "not run (interrupted)")
            for t, r in zip(spec.points, results)]
    return rows, total, interrupted


# --------------------------------------------------------------------------- tables

def _sort_key(row: dict):
    v = row["metrics"].get("max_abs_error_N")
    ok = row["status"] == "ok" and isinstance(v, (int, float)) and math.isfinite(v)
    return (0 if ok else 1, v if ok else math.inf, row["point"])


def _cell(v: Any, *, md: bool) -> str:
    if v is None:
        return "-" if md else ""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:.6g}" if md else repr(v)
    s = str(v)
    return s.replace("|", "\\|").replace("\n", " ") if md else s


def format_markdown(spec: GridSpec, rows: list[dict]) -> str:
    """The results as a Markdown table, best (smallest max_abs_error_N) first, failed points last."""
    cols = ["rank", "point", *spec.keys, *METRIC_COLUMNS, "status"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for rank, row in enumerate(sorted(rows, key=_sort_key), start=1):
        status = row["status"]
        if row["error"]:
            err = row["error"] if len(row["error"]) <= ERROR_CELL_CHARS else row["error"][:ERROR_CELL_CHARS - 3] + "..."
            status = f"{status}: {err}"
        cells = [rank, row["point"], *(row["values"][k] for k in spec.keys),
                 *(row["metrics"].get(k) for k in METRIC_COLUMNS), status]
        lines.append("| " + " | ".join(_cell(c, md=True) for c in cells) + " |")
    return "\n".join(lines) + "\n"


def format_csv(spec: GridSpec, rows: list[dict]) -> str:
    """One row per point in grid order; floats at full precision (repr)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["point", *spec.keys, *METRIC_COLUMNS, "point_wall_s", "status", "error"])
    for row in rows:
        w.writerow([_cell(c, md=False) for c in (row["point"], *(row["values"][k] for k in spec.keys),
                                                   *(row["metrics"].get(k) for k in METRIC_COLUMNS),
                                                   row["point_wall_s"], row["status"], row["error"])])
    return buf.getvalue()


def _timing(rows: list[dict], total: float) -> dict:
    walls = [r["point_wall_s"] for r in rows if r["point_wall_s"] is not None]
    s = float(sum(walls))
    return {"total_wall_s": total, "sum_point_wall_s": s, "mean_point_wall_s": s / len(walls) if walls else None,
            "speedup": s / total if total > 0 and walls else None}


def _write(path: Path, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


# --------------------------------------------------------------------------- the command

def register(subparsers) -> argparse.ArgumentParser:
    """Add ``lepex sweep`` to ``lepex``'s subcommands."""
    p = subparsers.add_parser(
        "sweep", help="run a parameter grid of offline simulations across processes (results table)",
        description="Run every point of a parameter grid (cartesian product, YAML grid file) with the offline "
                    "closed loop of `lepex sim`, in parallel processes, and tabulate the metrics. The grid "
                    "file is validated completely before the first run.")
    p.add_argument("--grid", required=True, type=Path, metavar="FILE",
                   help="grid YAML (config, scenario, controller, duration_s, reference, fixed, grid); "
                        "see config/sweep_example.yaml")
    add_engine_options(p, workers_aliases=("--jobs",))
    p.add_argument("--out", type=Path, metavar="PATH.csv", help="write the results CSV (one row per point, grid order)")
    p.add_argument("--json", type=Path, metavar="PATH", help="write the sweep and every point's full metrics as JSON")
    p.add_argument("--markdown", type=Path, metavar="PATH", help="write the sorted results table (Markdown)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    from .cli import add_mismatch_options

    add_mismatch_options(p)   # --model-scale, --truth-set: applied to every point
    p.set_defaults(func=cmd_sweep)
    return p


def with_mismatch(spec: GridSpec, mismatch) -> GridSpec:
    """Every point with ``mismatch`` (a ``core.mismatch.Mismatch``), checked on each point first.

    Raises :class:`ParameterError` naming the first point on which the scaled / set values are refused.
    """
    import dataclasses

    from ..core.mismatch import apply

    if mismatch is None or mismatch.empty:
        return spec
    points = []
    for t in spec.points:
        try:
            apply(t.cfg, get_scenario(t.scenario), mismatch)
        except ParameterError as exc:
            raise ParameterError(f"{exc.source}, grid point {t.index} ({_combo(t.values)})", exc.key, exc.value,
                                 exc.allowed, exc.problem) from None
        points.append(dataclasses.replace(t, mismatch=mismatch))
    return dataclasses.replace(spec, points=points)


def cmd_sweep(args: argparse.Namespace) -> int:
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--jobs/--workers: got {args.workers}; allowed: integer >= 1")
    engine = engine_from_args(args)
    jobs = engine.n_workers
    from ..core.mismatch import Mismatch

    mismatch = Mismatch.parse(getattr(args, "model_scale", None), getattr(args, "truth_set", None))
    spec = with_mismatch(load_grid(args.grid), mismatch)
    n = len(spec.points)
    jobs = min(jobs, n)
    shape = " x ".join(map(str, spec.shape))
    print(f"{PROG}: {args.grid}: {n} points ({shape}: {', '.join(spec.keys)}), scenario={spec.scenario} "
          f"controller={spec.controller} duration={'scenario default' if spec.duration_s is None else f'{spec.duration_s:g} s'}"
          f", config {spec.config_path}, engine {dataclasses.replace(engine, workers=jobs).describe()}", flush=True)
    rows, total, interrupted = run_sweep(spec, dataclasses.replace(engine, workers=jobs), progress=not args.no_progress)
    table = format_markdown(spec, rows)
    print(table, end="")
    t = _timing(rows, total)
    n_ok = sum(r["status"] == "ok" for r in rows)
    n_err = sum(r["status"] == "error" for r in rows)
    n_cancel = n - n_ok - n_err
    mean = "-" if t["mean_point_wall_s"] is None else f"{t['mean_point_wall_s']:.3f} s"
    speed = "-" if t["speedup"] is None else f"{t['speedup']:.2f}x"
    print(f"{PROG}: {n_ok} ok, {n_err} failed" + (f", {n_cancel} cancelled" if n_cancel else "")
          + f"; total wall {total:.2f} s with {jobs} job(s), sum of per-point walls {t['sum_point_wall_s']:.2f} s "
            f"(mean {mean}), speed-up {speed}")
    ranked = sorted(rows, key=_sort_key)
    best = ranked[0] if ranked and ranked[0]["status"] == "ok" else None
    if best is not None:
        bm = best["metrics"]
        print(f"{PROG}: best: point {best['point']} ({_combo(best['values'])}): max_abs_error_N "
              f"{bm['max_abs_error_N']:.6g}, rms_error_N {bm['rms_error_N']:.6g}")
    if args.out:
        _write(args.out, format_csv(spec, rows))
        print(f"  CSV written to {args.out}")
    if args.markdown:
        _write(args.markdown, table)
        print(f"  table written to {args.markdown}")
    if args.json:
        doc = {"grid_file": str(args.grid), "config": str(spec.config_path), "scenario": spec.scenario,
               "controller": spec.controller, "duration_s": spec.duration_s, "reference": spec.reference,
               "fixed": spec.fixed, "grid": spec.grid, **mismatch.as_dict(), "jobs": jobs,
               **{k: v for k, v in engine.as_dict().items() if k != "workers"}, "n_points": n, "n_ok": n_ok, "n_failed": n_err,
               "n_cancelled": n_cancel, "interrupted": interrupted, **t,
               "best_point": None if best is None else best["point"], "points": rows}
        _write(args.json, json.dumps(doc, indent=2, sort_keys=True, default=str, allow_nan=True) + "\n")
        print(f"  JSON written to {args.json}")
    if interrupted:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    return 0 if n_ok else 1
