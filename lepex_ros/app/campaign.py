"""``lepex campaign``: Monte Carlo of the closed loop over an uncertainty box (issue 13, item 2).

```sh
lepex campaign --config config/paper_rig.yaml --box config/uncertainty_box.yaml --samples N --seed S \\
    [--duration S] [--scenario robust] [--threshold 2.0] [--workers N] --json PATH --markdown PATH
```

Every sample draws, from the box (docs/campaign.md has the format): factors on the observer's and
controller's model (``model_scale``, as ``--model-scale``), factors and values of the plant truth
(``truth_scale``, ``truth_set``: as ``--truth-set``), a reference and a sensor-noise seed; and runs
the offline closed loop of ``lepex sim`` four times: the full design, the two ablations
``controller_nn_off`` (``controller.nn_enabled=false``) and ``observer_nn_off``
(``observer.nn_output_scale=0``: the NN term of eq. (8) and its update (11) are zero; the observer's
lumped-residual state stays; since the observer NN is off by default this equals the full design) and
``observer_nn_on`` (``observer.nn_output_scale=1e-3``, the paper's observer NN at the scale it had). Sampling: a Latin hypercube (``scipy.stats.qmc.LatinHypercube``) over
the box's continuous fields, references and seeds by ``Generator.integers``, everything from
``numpy.random.default_rng(--seed)`` in the parent: the numbers depend only on the box, the config
and the seed, not on ``--workers``.

Per run (the error is true F_L minus the reference over the evaluation window, t >= loop.eval_start_s):

- ``stable``: the run finished and every traced signal was finite (a run whose observer or command
  turns non-finite raises in the metrics and is recorded unstable, its errors null);
- ``saturated``: the applied valve voltage was at its limit (|u| >= limit (1 - 1e-9)) on more than
  ``--saturation-fraction`` (default 1 %) of the evaluation window's samples;
- ``success``: stable, not saturated and max |error| <= ``--threshold`` (default 2 N).

The JSON holds ``samples``, ``seed``, ``threshold_N``, ``success_ratio``, ``max_abs_error_N`` and
``rms_error_N`` as ``{p50, p95, max}`` over the samples (an unstable sample counts as +inf; a
non-finite figure is written as null), ``worst`` (``factors``, ``max_abs_error_N`` and the ``lepex
sim`` command that reproduces it), ``ablations`` (the same figures per ablation) and ``rows`` (one per
sample: its draws and every run's figures). The Markdown has the summary and the per-sample table.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shlex
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..core.mismatch import PLANT_FIELDS, Mismatch
from ..core.params import SCHEMA, Config, ParameterError, dump_config, load_config, parse_set_overrides, read_yaml_mapping, validate_value
from ..core.references import ReferenceSpecError, parse_reference_spec
from ..core.scenarios import SCENARIOS, check_overrides, get_scenario
from .engine import ChunkStore, EngineSpec, add_engine_options, engine_from_args, run_tasks

__all__ = ["ABLATIONS", "Box", "VARIANTS", "cmd_campaign", "draw_samples", "load_box", "register", "run_campaign",
           "summarize"]

PROG = "lepex campaign"
ABLATIONS: dict[str, dict[str, Any]] = {
    "controller_nn_off": {"controller.nn_enabled": False},
    "observer_nn_off": {"observer.nn_output_scale": 0.0},
    # the observer NN is off by default since 2026-12-24 (measured not to earn its place): this variant
    # keeps reporting it on, at the scale it had (docs/interpretation.md, "Observer NN that learns")
    "observer_nn_on": {"observer.nn_output_scale": 1e-3},
}
VARIANTS: dict[str, dict[str, Any]] = {"full": {}, **ABLATIONS}
BOX_KEYS = ("scenario", "duration_s", "threshold_N", "model_scale", "truth_scale", "truth_set", "references",
            "noise_seeds")
DISTS = ("uniform", "log-uniform")
SCENARIO_REFERENCE = "scenario"      # in ``references``: the scenario's own reference
DEFAULT_THRESHOLD_N = 2.0
DEFAULT_SATURATION_FRACTION = 0.01


# --------------------------------------------------------------------------- the box file

@dataclass(frozen=True)
class Dim:
    """One continuous dimension of the box: ``section`` (model_scale | truth_scale | truth_set), field, range."""

    section: str
    name: str
    lo: float
    hi: float
    dist: str

    @property
    def key(self) -> str:
        return f"{self.section}.{self.name}"

    def value(self, u: float) -> float:
        """The value at ``u`` in [0, 1): uniform or log-uniform over [lo, hi]."""
        if self.dist == "log-uniform":
            return float(math.exp(math.log(self.lo) + u * (math.log(self.hi) - math.log(self.lo))))
        return float(self.lo + u * (self.hi - self.lo))


@dataclass(frozen=True)
class Box:
    """A validated uncertainty box."""

    path: Path
    dims: tuple[Dim, ...]
    references: tuple[str, ...] = (SCENARIO_REFERENCE,)
    noise_seeds: tuple[int, int] | None = None
    scenario: str | None = None
    duration_s: float | None = None
    threshold_N: float | None = None
    raw: dict = field(default_factory=dict, repr=False)


def _number(source: str, key: str, v: Any, allowed: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ParameterError(source, key, v, allowed, "not a finite number")
    return float(v)


def _dims(data: Any, source: str, section: str) -> list[Dim]:
    if data is None:
        return []
    if not isinstance(data, Mapping):
        raise ParameterError(source, section, data, "a mapping FIELD: {range: [lo, hi], dist: uniform|log-uniform}",
                             "wrong type")
    out = []
    for name, spec in data.items():
        key = f"{section}.{name}"
        if name not in PLANT_FIELDS:
            raise ParameterError(source, key, spec, "a PlantParams field: " + ", ".join(PLANT_FIELDS), "unknown field")
        if not isinstance(spec, Mapping) or "range" not in spec or set(spec) - {"range", "dist"}:
            raise ParameterError(source, key, spec, "{range: [lo, hi], dist: uniform|log-uniform} (dist default "
                                 "uniform)", "wrong type")
        rng = spec["range"]
        if not isinstance(rng, list) or len(rng) != 2:
            raise ParameterError(source, f"{key}.range", rng, "[lo, hi] with lo <= hi", "wrong type")
        lo, hi = (_number(source, f"{key}.range", v, "[lo, hi], finite numbers") for v in rng)
        dist = spec.get("dist", "uniform")
        if dist not in DISTS:
            raise ParameterError(source, f"{key}.dist", dist, "one of " + ", ".join(DISTS), "not an allowed choice")
        if lo > hi:
            raise ParameterError(source, f"{key}.range", rng, "[lo, hi] with lo <= hi", "invalid value")
        if section in ("model_scale", "truth_scale") and lo <= 0.0:
            raise ParameterError(source, f"{key}.range", rng, "factors > 0", "out of range")
        if dist == "log-uniform" and lo <= 0.0:
            raise ParameterError(source, f"{key}.range", rng, "lo > 0 for log-uniform", "out of range")
        if section == "truth_set":
            for v in (lo, hi):
                try:
                    validate_value(f"plant.{name}", v, source)
                except ParameterError as exc:
                    raise ParameterError(source, f"{key}.range", rng, exc.allowed, exc.problem) from None
        out.append(Dim(section, name, lo, hi, dist))
    return out


def load_box(path: str | Path) -> Box:
    """Read and validate a box file (docs/campaign.md). :class:`ParameterError` names file, key and value."""
    path = Path(path)
    data, source = read_yaml_mapping(path, "a readable YAML uncertainty box", BOX_KEYS)
    dims = _dims(data.get("model_scale"), source, "model_scale") + _dims(data.get("truth_scale"), source, "truth_scale") \
        + _dims(data.get("truth_set"), source, "truth_set")
    truth = [d.name for d in dims if d.section != "model_scale"]
    twice = sorted({n for n in truth if truth.count(n) > 1})
    if twice:
        raise ParameterError(source, f"truth_set.{twice[0]}", None, "a field in truth_scale or truth_set, not both",
                             "repeated field")
    if not dims:
        raise ParameterError(source, "model_scale", None, "at least one field in model_scale, truth_scale or truth_set",
                             "missing required key")
    refs = data.get("references", [SCENARIO_REFERENCE])
    if not isinstance(refs, list) or not refs or not all(isinstance(r, str) and r for r in refs):
        raise ParameterError(source, "references", refs, f"a non-empty list of reference specs ('{SCENARIO_REFERENCE}': "
                             "the scenario's own)", "wrong type")
    for r in refs:
        if r != SCENARIO_REFERENCE:
            try:
                parse_reference_spec(r)
            except ReferenceSpecError as exc:
                raise ParameterError(source, "references", r, "a reference spec (as lepex sim --reference)",
                                     str(exc).splitlines()[0]) from None
    seeds = data.get("noise_seeds")
    if seeds is not None:
        spec = SCHEMA["sensors.seed"]
        if not (isinstance(seeds, list) and len(seeds) == 2 and all(isinstance(s, int) and not isinstance(s, bool)
                                                                   for s in seeds) and seeds[0] <= seeds[1]):
            raise ParameterError(source, "noise_seeds", seeds, "[lo, hi]: integers, lo <= hi (sensors.seed drawn "
                                 "uniformly from them)", "wrong type")
        for s in seeds:
            validate_value(spec.key, s, f"{source} (noise_seeds)")
        seeds = (int(seeds[0]), int(seeds[1]))
    scenario = data.get("scenario")
    if scenario is not None and scenario not in SCENARIOS:
        raise ParameterError(source, "scenario", scenario, "one of " + ", ".join(SCENARIOS), "not an allowed choice")
    duration = data.get("duration_s")
    if duration is not None:
        duration = _number(source, "duration_s", duration, "finite number > 0 s")
        if duration <= 0:
            raise ParameterError(source, "duration_s", duration, "finite number > 0 s", "out of range")
    threshold = data.get("threshold_N")
    if threshold is not None:
        threshold = _number(source, "threshold_N", threshold, "finite number > 0 N")
        if threshold <= 0:
            raise ParameterError(source, "threshold_N", threshold, "finite number > 0 N", "out of range")
    return Box(path, tuple(dims), tuple(refs), seeds, scenario, duration, threshold, dict(data))


# --------------------------------------------------------------------------- sampling

@dataclass(frozen=True)
class Sample:
    """One draw: ``factors`` {section.field: value}, the reference, the noise seed (None: the config's)."""

    index: int                       # 1-based
    factors: dict
    reference: str
    noise_seed: int | None

    def mismatch(self, cfg: Config) -> Mismatch:
        """As ``--model-scale`` / ``--truth-set``: truth_scale factors become truth values of ``cfg``'s plant."""
        model = {k.split(".", 1)[1]: v for k, v in self.factors.items() if k.startswith("model_scale.")}
        truth = {}
        for k, v in self.factors.items():
            section, name = k.split(".", 1)
            if section == "truth_scale":
                truth[name] = getattr(cfg.plant, name) * v
            elif section == "truth_set":
                truth[name] = v
        return Mismatch(model, truth)


def draw_samples(box: Box, n: int, seed: int) -> list[Sample]:
    """``n`` samples of ``box`` from ``numpy.random.default_rng(seed)``: a Latin hypercube over the
    continuous fields (one stratum per sample in every dimension), then a reference and a noise seed each."""
    from scipy.stats import qmc

    rng = np.random.default_rng(seed)
    u = qmc.LatinHypercube(d=len(box.dims), rng=rng).random(n)
    refs = rng.integers(0, len(box.references), size=n)
    seeds = rng.integers(box.noise_seeds[0], box.noise_seeds[1] + 1, size=n) if box.noise_seeds else [None] * n
    return [Sample(i + 1, {d.key: d.value(float(u[i, j])) for j, d in enumerate(box.dims)},
                   box.references[int(refs[i])], None if seeds[i] is None else int(seeds[i]))
            for i in range(n)]


# --------------------------------------------------------------------------- running

@dataclass(frozen=True)
class RunTask:
    """One closed-loop run (picklable for the process pool)."""

    sample: Sample
    variant: str
    cfg: Config
    scenario: str
    duration_s: float | None
    saturation_fraction: float


def _command(task: RunTask, config_path: str) -> str:
    """The ``lepex sim`` command line that reproduces a run."""
    mm = task.sample.mismatch(task.cfg)
    argv = ["lepex", "sim", "--config", config_path, "--scenario", task.scenario]
    if task.duration_s is not None:
        argv += ["--duration", f"{task.duration_s:g}"]
    if task.sample.reference != SCENARIO_REFERENCE:
        argv += ["--reference", task.sample.reference]
    if mm.model_scale:
        argv += ["--model-scale", ",".join(f"{k}={v!r}" for k, v in mm.model_scale.items())]
    if mm.truth_set:
        argv += ["--truth-set", ",".join(f"{k}={v!r}" for k, v in mm.truth_set.items())]
    sets = dict(VARIANTS[task.variant])
    if task.sample.noise_seed is not None:
        sets["sensors.seed"] = task.sample.noise_seed
    for k, v in sets.items():
        argv += ["--set", f"{k}={str(v).lower() if isinstance(v, bool) else v!r}"]
    return shlex.join(argv)


def _empty(task: RunTask) -> dict:
    return {"sample": task.sample.index, "variant": task.variant, "max_abs_error_N": None, "rms_error_N": None,
            "peak_abs_u_V": None, "saturation_fraction_eval": None, "stable": False, "saturated": False,
            "success": False, "error": ""}


def _prepare(task: RunTask):
    """(truth config, model scenario, reference or None) of a run: the variant's sets, the sample's seed
    and mismatch applied (raises ParameterError for a value out of range)."""
    from ..core.mismatch import apply

    sets = dict(VARIANTS[task.variant])
    if task.sample.noise_seed is not None:
        sets["sensors.seed"] = task.sample.noise_seed
    cfg = task.cfg.replace(**sets) if sets else task.cfg
    mm = apply(cfg, get_scenario(task.scenario), task.sample.mismatch(cfg))
    ref = None if task.sample.reference == SCENARIO_REFERENCE else parse_reference_spec(task.sample.reference)
    return mm.cfg, mm.scenario, ref


def _figures(task: RunTask, out: dict, res, limit_V: float) -> dict:
    tr, m = res.trace, res.metrics
    finite = all(bool(np.all(np.isfinite(tr[k]))) for k in ("force_N", "force_hat_N", "spool_hat_A", "u_V", "u_cmd_V"))
    window = tr["t_s"] >= m["eval_start_s"]
    sat = float(np.mean(np.abs(tr["u_V"][window]) >= limit_V * (1.0 - 1e-9)))
    out.update(max_abs_error_N=float(m["max_abs_error_N"]), rms_error_N=float(m["rms_error_N"]),
               peak_abs_u_V=float(m["peak_abs_u_V"]), saturation_fraction_eval=sat, stable=finite,
               saturated=sat > task.saturation_fraction)
    if not finite:
        out["error"] = "non-finite signal in the trace"
    return out


def run_one(task: RunTask) -> dict:
    """One run's figures (top level, so spawned workers can import it); never raises for a failing run."""
    from ..core.sim import run_closed_loop

    out = _empty(task)
    try:
        cfg, scenario, ref = _prepare(task)
        res = run_closed_loop(cfg, scenario, "adaptive", duration_s=task.duration_s, reference=ref)
    except Exception as exc:   # non-finite signals (a diverged loop) raise in the metrics: unstable
        out["error"] = f"{type(exc).__name__}: {exc}"
        return out
    return _figures(task, out, res, cfg.plant.valve_voltage_limit_V)


def run_many(tasks: list[RunTask]) -> list[dict]:
    """The figures of several runs (one submitted batch, ``--batch B``): the runs that can share a
    :class:`~lepex_ros.core.batch_loop.BatchLoop` (same plant kind, period, sub-steps, integrator,
    length) run vectorised together, any other (and a group smaller than
    :func:`~lepex_ros.core.batch_loop.min_batch`, 16: the scalar loop is faster there) by :func:`run_one`. Equal to
    :func:`run_one` per task to float rounding (test_engine.py)."""
    from ..core.batch_loop import BatchElement, batch_key, min_batch, run_batch_closed_loop, unsupported

    results: list[dict | None] = [None] * len(tasks)
    groups: dict[tuple, list] = {}
    for i, task in enumerate(tasks):
        try:
            cfg, scenario, ref = _prepare(task)
        except Exception:          # run_one records the error as the scalar path does
            results[i] = run_one(task)
            continue
        el = BatchElement(cfg, scenario, ref, task.duration_s)
        if unsupported(el):
            results[i] = run_one(task)
            continue
        groups.setdefault(batch_key(el), []).append((i, el))
    smallest = min_batch()
    for members in groups.values():
        try:
            batch = run_batch_closed_loop([el for _, el in members]) if len(members) >= max(2, smallest) else None
        except Exception:              # e.g. an element's plant has no rest state: each on its own, as scalar runs
            batch = None
        if batch is None:
            for i, _ in members:
                results[i] = run_one(tasks[i])
            continue
        for (i, el), res in zip(members, batch):
            out = _empty(tasks[i])
            if isinstance(res, Exception):   # this element's metrics raised (non-finite): unstable
                out["error"] = f"{type(res).__name__}: {res}"
                results[i] = out
            else:
                results[i] = _figures(tasks[i], out, res, el.cfg.plant.valve_voltage_limit_V)
    return results


RESULT_COLUMNS = ("sample", "variant", "max_abs_error_N", "rms_error_N", "peak_abs_u_V", "saturation_fraction_eval",
                  "stable", "saturated", "success", "error")


def _failed(task: RunTask, exc: BaseException) -> dict:
    """The result of a run whose worker died."""
    return {"sample": task.sample.index, "variant": task.variant, "max_abs_error_N": None, "rms_error_N": None,
            "peak_abs_u_V": None, "saturation_fraction_eval": None, "stable": False, "saturated": False,
            "success": False, "error": f"{type(exc).__name__}: {exc}"}


def _plant_seconds(task: RunTask) -> float:
    return task.duration_s if task.duration_s is not None else get_scenario(task.scenario).duration_s


def run_campaign(tasks: list[RunTask], engine: EngineSpec | int, progress: bool = True, *,
                 store: ChunkStore | None = None, done: dict[int, dict] | None = None) -> tuple[list[dict | None], bool]:
    """Every run on ``engine`` (an :class:`EngineSpec`, or a worker count for the local engine);
    (results in task order, interrupted). The bar's rate is in plant-seconds per second."""
    spec = engine if isinstance(engine, EngineSpec) else EngineSpec("local", int(engine))
    return run_tasks(run_one, tasks, spec, on_error=_failed, done=done, store=store, weight=_plant_seconds,
                     unit="plant-s", desc=PROG, progress=progress, batch_fn=run_many)


# --------------------------------------------------------------------------- figures

def _inf(v) -> float:
    return math.inf if v is None or not math.isfinite(v) else float(v)


def _json_num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def quantiles(values: list) -> dict:
    """{p50, p95, max} (numpy's linear percentiles; an unstable run, None, counts as +inf; written as null)."""
    x = sorted(_inf(v) for v in values)
    if not x:
        return {"p50": None, "p95": None, "max": None}
    out = {}
    for name, q in (("p50", 50.0), ("p95", 95.0)):
        h = (len(x) - 1) * q / 100.0          # numpy's default 'linear' method, written out so that an
        lo = int(math.floor(h))               # inf neighbour at weight 0 does not give inf * 0 = nan
        frac = h - lo
        if frac == 0.0 or lo + 1 >= len(x):
            v = x[lo]
        else:
            v = math.inf if math.isinf(x[lo + 1]) else x[lo] + frac * (x[lo + 1] - x[lo])
        out[name] = _json_num(v)
    out["max"] = _json_num(x[-1])
    return out


def summarize(runs: list[dict], samples: list[Sample], threshold_N: float) -> dict:
    """success_ratio, quantiles and worst sample of one variant's runs (one per sample, same order)."""
    for r in runs:
        err = r["max_abs_error_N"]
        r["success"] = bool(r["stable"] and not r["saturated"] and err is not None and err <= threshold_N)
    errors = [_inf(r["max_abs_error_N"]) for r in runs]
    worst = int(np.argmax(errors)) if runs else None
    return {
        "success_ratio": sum(r["success"] for r in runs) / len(runs) if runs else None,
        "n_success": sum(r["success"] for r in runs), "n_unstable": sum(not r["stable"] for r in runs),
        "n_saturated": sum(bool(r["saturated"]) for r in runs),
        "max_abs_error_N": quantiles([r["max_abs_error_N"] for r in runs]),
        "rms_error_N": quantiles([r["rms_error_N"] for r in runs]),
        "worst": None if worst is None else {
            "sample": samples[worst].index, "factors": dict(samples[worst].factors),
            "reference": samples[worst].reference, "noise_seed": samples[worst].noise_seed,
            "max_abs_error_N": _json_num(errors[worst])},
    }


def paired(full_runs: list[dict], other_runs: list[dict], samples: list[Sample]) -> dict:
    """The full design against one ablation sample by sample (same draws, same noise): on how many samples
    its max |error| is worse, worse by more than 10 % and by more than 0.1 N, and the worst ratio (issue 13
    item 3, "the NN never worse than without it on any sample"); on how many it is worse in rms too
    (``worse_in_max_and_rms``), and the ablation's largest rms error among the samples where the full
    design is worse in max (``worse_where_ablation_rms_below_N``: where the loop without the part already
    runs that well; None when it is never worse). A failed run counts as infinite error."""
    a = np.array([_inf(r["max_abs_error_N"]) for r in full_runs])
    b = np.array([_inf(r["max_abs_error_N"]) for r in other_runs])
    a_rms = np.array([_inf(r["rms_error_N"]) for r in full_runs])
    b_rms = np.array([_inf(r["rms_error_N"]) for r in other_runs])
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(a == b, 1.0, a / b)          # equal (0 and 0, inf and inf): 1
    ratio = np.where(np.isnan(ratio), 1.0, ratio)
    worse = a > b
    j = int(np.argmax(ratio)) if len(a) else None
    return {"worse": int(worse.sum()), "worse_by_10_percent": int((a > 1.1 * b).sum()),
            "worse_by_0.1_N": int((a > b + 0.1).sum()),
            "worst_ratio": None if j is None else _json_num(float(ratio[j])),
            "worst_ratio_sample": None if j is None else samples[j].index,
            "worse_in_max_and_rms": int((worse & (a_rms > b_rms)).sum()),
            "worse_where_ablation_rms_below_N": _json_num(float(b_rms[worse].max())) if worse.any() else None}


def _fmt(v, digits: int = 4) -> str:
    if v is None:
        return "inf"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


SHORT = {"bulk_modulus_Pa": "beta", "flow_gain_m3_per_s_A": "Kq", "flow_pressure_coeff_m3_per_s_Pa": "Kc",
         "leakage_m3_per_s_Pa": "Cl", "valve_time_constant_s": "tau", "valve_gain_A_per_V": "k_s", "mass_kg": "m",
         "coulomb_friction_N": "F_C"}


def _short(key: str) -> str:
    section, name = key.split(".", 1)
    s = SHORT.get(name, name)
    return {"model_scale": f"{s} model x", "truth_scale": f"{s} truth x", "truth_set": f"{s} truth"}[section]


def format_markdown(doc: dict) -> str:
    """The campaign as Markdown: the summary per variant, then one row per sample."""
    lines = [f"# Uncertainty campaign: {doc['samples']} samples, seed {doc['seed']}", "",
             f"Scenario `{doc['scenario']}`, config `{doc['config']}`, box `{doc['box']}`, "
             f"{_fmt(doc['duration_s'])} s per run, success: stable, saturated <= "
             f"{100 * doc['saturation_limit_fraction']:g} % of the window, max |error| <= {_fmt(doc['threshold_N'])} N.",
             "", "| variant | success ratio | max err p50 N | p95 | max | rms err p50 N | p95 | max | unstable "
             "| saturated | worst sample |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in VARIANTS:
        s = doc if name == "full" else doc["ablations"][name]
        e, r = s["max_abs_error_N"], s["rms_error_N"]
        lines.append(f"| {name} | {s['success_ratio']:.3f} | {_fmt(e['p50'])} | {_fmt(e['p95'])} | {_fmt(e['max'])} "
                     f"| {_fmt(r['p50'])} | {_fmt(r['p95'])} | {_fmt(r['max'])} | {s['n_unstable']} | "
                     f"{s['n_saturated']} | {s['worst']['sample'] if s['worst'] else '-'} |")
    lines += ["", "The full design against each ablation, sample by sample (same draws, same noise): "
              + "; ".join(f"{name}: worse on {p['worse']} ({p['worse_by_10_percent']} by > 10 %, "
                          f"{p['worse_by_0.1_N']} by > 0.1 N), worst ratio {_fmt(p['worst_ratio'], 3)} "
                          f"(sample {p['worst_ratio_sample']})"
                          for name, p in ((n, doc["ablations"][n]["full_against_it"]) for n in ABLATIONS)) + "."]
    if doc.get("noise_seed_offset"):
        lines += ["", f"Noise seeds: the box's + {doc['noise_seed_offset']} (--noise-seed-offset)."]
    w = doc["worst"]
    if w:
        lines += ["", f"Worst sample of the full design: {w['sample']} ({_fmt(w['max_abs_error_N'])} N): "
                  + ", ".join(f"{_short(k)} {_fmt(v)}" for k, v in w["factors"].items())
                  + f", reference {w['reference']}, noise seed {w['noise_seed']}.",
                  "", "```sh", w["command"], "```"]
    keys = list(doc["rows"][0]["factors"]) if doc["rows"] else []
    lines += ["", "| sample | " + " | ".join(_short(k) for k in keys)
              + " | reference | seed | max err N | rms err N | sat % | stable | success | ctrl NN off max err N "
                "| obs NN off max err N |",
              "|" + "---|" * (len(keys) + 10)]
    for row in doc["rows"]:
        ab = row["ablations"]
        sat = row["saturation_fraction_eval"]
        lines.append(f"| {row['sample']} | " + " | ".join(_fmt(row["factors"][k], 3) for k in keys)
                     + f" | {row['reference']} | {row['noise_seed']} | {_fmt(row['max_abs_error_N'])} | "
                       f"{_fmt(row['rms_error_N'])} | {'-' if sat is None else f'{100 * sat:.2g}'} | "
                       f"{_fmt(row['stable'])} | {_fmt(row['success'])} | "
                       f"{_fmt(ab['controller_nn_off']['max_abs_error_N'])} | "
                       f"{_fmt(ab['observer_nn_off']['max_abs_error_N'])} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- the command

def register(subparsers) -> argparse.ArgumentParser:
    """Add ``lepex campaign`` to ``lepex``'s subcommands."""
    p = subparsers.add_parser(
        "campaign", help="Monte Carlo of the closed loop over an uncertainty box (success ratio, percentiles)",
        description="Draw --samples model/plant mismatches from an uncertainty box (Latin hypercube, seeded by "
                    "--seed), run each with the offline closed loop of `lepex sim` (full design and the ablations "
                    "controller_nn_off, observer_nn_off, observer_nn_on) in a process pool, and report the success ratio "
                    "(stable, not saturated, max |error| <= threshold), error percentiles and the worst sample. "
                    "Box format: docs/campaign.md.")
    p.add_argument("--config", required=True, type=Path, help="rig YAML, e.g. config/paper_rig.yaml")
    p.add_argument("--box", required=True, type=Path, metavar="FILE", help="uncertainty box YAML, e.g. "
                   "config/uncertainty_box.yaml")
    p.add_argument("--samples", required=True, type=int, metavar="N", help="number of samples (>= 1)")
    p.add_argument("--seed", required=True, type=int, metavar="S", help="seed of numpy's Generator (>= 0)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated seconds per run (default: the box's duration_s, else the scenario's)")
    p.add_argument("--scenario", default=None, choices=sorted(SCENARIOS),
                   help="scenario (default: the box's, else robust)")
    p.add_argument("--threshold", type=float, default=None, metavar="N",
                   help=f"success threshold on max |error| in N (default: the box's threshold_N, else "
                        f"{DEFAULT_THRESHOLD_N:g})")
    p.add_argument("--noise-seed-offset", type=int, default=0, metavar="K",
                   help="add K to every sample's noise seed (the same draws of the box under another sensor "
                        "noise realisation: how much of a difference between variants is the noise's; needs "
                        "the box's noise_seeds; default 0)")
    p.add_argument("--saturation-fraction", type=float, default=DEFAULT_SATURATION_FRACTION, metavar="F",
                   help="saturated: the valve at its limit on more than this fraction of the evaluation window "
                        f"(default {DEFAULT_SATURATION_FRACTION:g})")
    add_engine_options(p)
    p.add_argument("--chunks", type=Path, default=None, metavar="DIR",
                   help="where finished results are written as they finish (CSV + JSON parts; default: "
                        "the --json path with _chunks instead of its suffix)")
    p.add_argument("--resume", action="store_true",
                   help="continue the campaign whose parts are in the --chunks directory (same options)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one parameter for every run (repeatable)")
    p.add_argument("--json", required=True, type=Path, metavar="PATH", help="write the campaign JSON here")
    p.add_argument("--markdown", required=True, type=Path, metavar="PATH", help="write the Markdown tables here")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_campaign)
    return p


def build(args: argparse.Namespace) -> tuple[dict, list[Sample], list[RunTask]]:
    """Validate everything and make the tasks (nothing is run): (settings, samples, tasks)."""
    from ..core.mismatch import apply
    if args.samples < 1:
        raise ValueError(f"--samples: got {args.samples}; allowed: integer >= 1")
    if args.seed < 0:
        raise ValueError(f"--seed: got {args.seed}; allowed: integer >= 0")
    engine = engine_from_args(args)
    if not (0.0 <= args.saturation_fraction < 1.0):
        raise ValueError(f"--saturation-fraction: got {args.saturation_fraction}; allowed: [0, 1)")
    box = load_box(args.box)
    overrides = parse_set_overrides(args.set)
    cfg = load_config(args.config, overrides=overrides)
    scenario = args.scenario or box.scenario or "robust"
    check_overrides(get_scenario(scenario), overrides)
    duration = args.duration if args.duration is not None else box.duration_s
    threshold = args.threshold if args.threshold is not None else (box.threshold_N or DEFAULT_THRESHOLD_N)
    if not (math.isfinite(threshold) and threshold > 0):
        raise ValueError(f"--threshold: got {threshold}; allowed: finite number > 0 N")
    for d in box.dims:   # the box's corners must be valid values of the config's plant
        for v in (d.lo, d.hi):
            s = Sample(0, {d.key: v}, SCENARIO_REFERENCE, None)
            try:
                apply(cfg, get_scenario(scenario), s.mismatch(cfg))
            except ParameterError as exc:
                raise ParameterError(f"{box.path}: {d.key} = {v:g} on {cfg.source}", exc.key, exc.value, exc.allowed,
                                     exc.problem) from None
    samples = draw_samples(box, args.samples, args.seed)
    if args.noise_seed_offset:
        if args.noise_seed_offset < 0 or not box.noise_seeds:
            raise ValueError(f"--noise-seed-offset: got {args.noise_seed_offset}; allowed: integer >= 0, and only "
                             f"with a box that draws noise seeds ({box.path} has no noise_seeds)")
        samples = [dataclasses.replace(s, noise_seed=s.noise_seed + args.noise_seed_offset) for s in samples]
    tasks = [RunTask(s, v, cfg, scenario, duration, args.saturation_fraction) for s in samples for v in VARIANTS]
    settings = {"scenario": scenario, "duration_s": duration if duration is not None else
                get_scenario(scenario).duration_s, "threshold_N": float(threshold),
                "workers": min(engine.n_workers, len(tasks)), "engine": engine, "box": box, "cfg": cfg}
    return settings, samples, tasks


def cmd_campaign(args: argparse.Namespace) -> int:
    settings, samples, tasks = build(args)
    box, cfg = settings["box"], settings["cfg"]
    print(f"{PROG}: {len(samples)} samples x {len(VARIANTS)} variants ({', '.join(VARIANTS)}), box {args.box} "
          f"({len(box.dims)} fields), scenario {settings['scenario']}, {settings['duration_s']:g} s per run, seed "
          f"{args.seed}, engine {settings['engine'].describe()}", flush=True)
    chunks = args.chunks if args.chunks is not None else args.json.with_name(args.json.stem + "_chunks")
    identity = {"config": dump_config(cfg), "box": box.raw, "samples": len(samples), "seed": int(args.seed),
                "scenario": settings["scenario"], "duration_s": settings["duration_s"],
                "saturation_fraction": float(args.saturation_fraction), "variants": VARIANTS,
                "noise_seed_offset": int(args.noise_seed_offset)}
    store = ChunkStore(chunks, identity, RESULT_COLUMNS)
    done = store.open(resume=args.resume)
    if done:
        print(f"{PROG}: --resume: {len(done)} of {len(tasks)} runs already in {chunks}", flush=True)
    t0 = time.perf_counter()
    results, interrupted = run_campaign(tasks, settings["engine"], progress=not args.no_progress, store=store,
                                        done=done)
    wall = time.perf_counter() - t0
    if interrupted:
        n = sum(r is not None for r in results)
        print(f"{PROG}: interrupted: {n} of {len(tasks)} runs finished, kept in {chunks}; the same command with "
              f"--resume continues", file=sys.stderr)
        return 130
    by = {v: [r for r in results if r["variant"] == v] for v in VARIANTS}
    threshold = settings["threshold_N"]
    full = summarize(by["full"], samples, threshold)
    ablations = {v: summarize(by[v], samples, threshold) for v in ABLATIONS}
    for v in ABLATIONS:
        ablations[v]["full_against_it"] = paired(by["full"], by[v], samples)
    rows = []
    for i, s in enumerate(samples):
        mm = s.mismatch(cfg)
        r = by["full"][i]
        rows.append({"sample": s.index, "factors": dict(s.factors), "reference": s.reference,
                     "noise_seed": s.noise_seed, **mm.as_dict(),
                     **{k: r[k] for k in ("max_abs_error_N", "rms_error_N", "peak_abs_u_V", "saturation_fraction_eval",
                                          "stable", "saturated", "success", "error")},
                     "ablations": {v: {k: by[v][i][k] for k in ("max_abs_error_N", "rms_error_N", "peak_abs_u_V",
                                                                 "saturation_fraction_eval", "stable", "saturated",
                                                                 "success", "error")} for v in ABLATIONS}})
    config_path = str(args.config)
    if full["worst"] is not None:
        worst_task = next(t for t in tasks if t.sample.index == full["worst"]["sample"] and t.variant == "full")
        full["worst"]["command"] = _command(worst_task, config_path)
        for v in ABLATIONS:
            w = ablations[v]["worst"]
            w["command"] = _command(next(t for t in tasks if t.sample.index == w["sample"] and t.variant == v),
                                    config_path)
    doc = {"samples": len(samples), "seed": int(args.seed), "noise_seed_offset": int(args.noise_seed_offset),
           "threshold_N": threshold,
           "success_ratio": full["success_ratio"], "max_abs_error_N": full["max_abs_error_N"],
           "rms_error_N": full["rms_error_N"], "worst": full["worst"], "n_success": full["n_success"],
           "n_unstable": full["n_unstable"], "n_saturated": full["n_saturated"], "ablations": ablations,
           "ablation_settings": {k: dict(v) for k, v in ABLATIONS.items()},
           "saturation_limit_fraction": float(args.saturation_fraction), "scenario": settings["scenario"],
           "duration_s": float(settings["duration_s"]), "config": config_path, "box": str(args.box),
           "box_contents": box.raw, "sampling": "scipy.stats.qmc.LatinHypercube over the box's fields, "
           "numpy.random.default_rng(seed); references and noise seeds by Generator.integers",
           "workers": settings["workers"], **{k: v for k, v in settings["engine"].as_dict().items() if k != "workers"},
           "resumed_runs": len(done), "chunks": str(chunks), "wall_s": wall, "rows": rows}
    for path, text in ((args.json, json.dumps(doc, indent=2, sort_keys=True, allow_nan=False) + "\n"),
                       (args.markdown, format_markdown(doc))):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text)
    e = full["max_abs_error_N"]
    print(f"{PROG}: success ratio {full['success_ratio']:.3f} at {threshold:g} N ({full['n_success']}/{len(samples)}; "
          f"{full['n_unstable']} unstable, {full['n_saturated']} saturated); max |error| p50 {_fmt(e['p50'])} N, "
          f"p95 {_fmt(e['p95'])} N, max {_fmt(e['max'])} N; " + "; ".join(
              f"{v}: success {ablations[v]['success_ratio']:.3f}, p50 {_fmt(ablations[v]['max_abs_error_N']['p50'])} N"
              for v in ABLATIONS) + f"; wall {wall:.1f} s")
    print(f"  JSON written to {args.json}\n  table written to {args.markdown}")
    return 0
