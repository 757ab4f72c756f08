"""What ``lepex analyze`` reports for a loaded run, ROS-free: the metrics (:func:`analysis_metrics`),
the recorded parameter file next to a bag (:func:`read_recorded_params`), the side-by-side table.

The command itself (parsing, figures, ``lepex export``) is :mod:`lepex_ros.app.analyze`.
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import yaml

from ..core.params import Config, ParameterError, load_config
from ..core.mismatch import MISMATCH_SECTION
from .bagdata import RunData
from .run_metrics import run_metrics

__all__ = ["SUMMARY_KEYS", "TABLE_COLUMNS", "RecordedParams", "analysis_metrics", "format_table_csv",
           "format_table_markdown", "read_recorded_params", "recorded_params_path", "table_rows"]

# (column, where in the metrics dict: key or (key, subkey))
TABLE_COLUMNS: tuple[tuple[str, object], ...] = (
    ("bag", "label"),
    ("complete", "bag_complete"),
    ("mode", "mode"),
    ("scenario", "scenario"),
    ("controller", "controller"),
    ("duration_s", "duration_s"),
    ("samples", "n_samples_total"),
    ("max_abs_error_N", "max_abs_error_N"),
    ("rms_error_N", "rms_error_N"),
    ("max_abs_error_all_N", "max_abs_error_all_N"),
    ("peak_abs_u_V", "peak_abs_u_V"),
    ("rms_u_V", "rms_u_V"),
    ("saturation_fraction", "saturation_fraction"),
    ("saturation_time_s", "saturation_time_s"),
    ("observer_rms_error_FL_N", "observer_rms_error_FL_N"),
    ("observer_rms_error_xv_A", "observer_rms_error_xv_A"),
    ("latency_p50_ms", ("sample_to_command_latency_ms", "p50")),
    ("latency_p99_ms", ("sample_to_command_latency_ms", "p99")),
    ("latency_max_ms", ("sample_to_command_latency_ms", "max")),
    ("late_command_ratio", "late_command_ratio"),
    ("deadline_miss_ratio", "deadline_miss_ratio"),
    ("error", "error"),
)

SUMMARY_KEYS = ("max_abs_error_N", "rms_error_N", "max_abs_error_all_N", "peak_abs_u_V", "rms_u_V",
                "saturation_fraction", "saturation_time_s", "observer_rms_error_FL_N", "observer_rms_error_xv_A",
                "sample_to_command_latency_ms", "late_command_ratio", "deadline_miss_ratio", "n_samples_total",
                "bag_complete")


# --------------------------------------------------------------------------- recorded parameters

def recorded_params_path(bag: str | Path) -> Path | None:
    """The parameter file recorded with ``bag``, the first that exists of: ``<bag>_logs/params.yaml``
    (written by ``lepex run``), ``<bag>.params.yaml`` (the sample bags of bags/), ``<bag>/params.yaml``;
    for a bare ``x.mcap`` also ``x_logs/params.yaml``. None if none."""
    bag = Path(bag)
    candidates = [bag.parent / f"{bag.name}_logs" / "params.yaml", bag.parent / f"{bag.name}.params.yaml"]
    if bag.is_dir():
        candidates.append(bag / "params.yaml")
    elif bag.suffix == ".mcap":
        candidates.append(bag.parent / f"{bag.stem}_logs" / "params.yaml")
    return next((p for p in candidates if p.is_file()), None)


class RecordedParams:
    """The recorded ROS parameter file (``/**`` schema section plus one section per node)."""

    def __init__(self, path: Path, doc: dict):
        self.path, self.doc = path, doc

    def node(self, name: str) -> dict:
        """The node's ``ros__parameters``; a namespaced stack keys them by the full name (``/left/name``:
        rcl applies only those), so a key ending in ``/name`` is taken when it is the only one."""
        body = self.doc.get(name)
        if body is None:
            full = [k for k in self.doc if isinstance(k, str) and k.rsplit("/", 1)[-1] == name and k != name]
            body = self.doc.get(full[0]) if len(full) == 1 else None
        params = body.get("ros__parameters") if isinstance(body, dict) else None
        return params if isinstance(params, dict) else {}

    def value(self, key: str, nodes: tuple[str, ...]) -> tuple[object, str] | tuple[None, None]:
        for node in nodes:
            if key in self.node(node):
                return self.node(node)[key], f"{self.path} ({node}.{key})"
        return None, None

    def config(self) -> Config:
        return load_config(self.path)


def read_recorded_params(bag: str | Path, warnings: list[str] | None = None) -> RecordedParams | None:
    path = recorded_params_path(bag)
    if path is None:
        return None
    try:
        doc = yaml.safe_load(path.read_text())
        if not isinstance(doc, dict):
            raise TypeError("not a mapping")
    except Exception as exc:   # noqa: BLE001 - an unreadable side file must not stop the analysis
        if warnings is not None:
            warnings.append(f"recorded parameters {path}: unreadable ({type(exc).__name__}: {exc}); ignored")
        return None
    return RecordedParams(path, doc)


# --------------------------------------------------------------------------- metrics

def analysis_metrics(run: RunData, cfg: Config | None = None, *, eval_start_s: float | None = None,
                     recorded: RecordedParams | None = None, config_source: str | None = None) -> dict:
    """The metrics of ``lepex run --json`` from a loaded run, plus saturation time and counts.

    Same values as :func:`run_metrics` (which ``lepex run`` calls) for the same ``u_limit_V``,
    ``sample_period_s`` and ``eval_start_s`` (from ``cfg``; ``eval_start_s`` overrides
    ``cfg.loop.eval_start_s``). Added: ``saturation_time_s`` (saturated samples x T, a sample's
    voltage being held for one period), ``n_saturated_samples``, ``n_deadline_misses``,
    ``scenario`` / ``controller`` / ``reference`` / ``requested_duration_s`` (the driver's
    ``duration_s``; from the recorded parameters, None without them; ``duration_s`` itself is the
    recorded span, last stamp - first stamp, which in realtime can exceed the requested duration),
    ``recorded_params`` (its path or None) and ``analysis_config`` (what was used)."""
    cfg = cfg or Config()
    T = cfg.loop.sample_period_s
    limit = cfg.plant.valve_voltage_limit_V
    ev = cfg.loop.eval_start_s if eval_start_s is None else float(eval_start_s)
    delay = cfg.loop.delay_samples
    if recorded is not None:   # the loop's computation delay decides when a command is late
        try:
            delay = recorded.config().loop.delay_samples
        except (ParameterError, OSError):
            pass
    m = run_metrics(run, eval_start_s=ev, u_limit_V=limit, sample_period_s=T, delay_samples=delay)

    force = run.force_true_N if run.has_truth else run.force_meas_N
    u = run.u_applied_V
    ok = np.isfinite(force) & np.isfinite(run.ref_N) & np.isfinite(u)
    n_sat = int(np.sum(np.abs(u[ok]) >= limit * (1.0 - 1e-9)))
    m["n_saturated_samples"] = n_sat
    m["saturation_time_s"] = float(n_sat * T)
    t = run.t_s
    m["n_deadline_misses"] = int(np.sum(np.diff(t) * 1e3 > 1.5 * T * 1e3)) if len(run) >= 2 else 0

    warnings = m["warnings"]
    scenario = controller = reference = requested = None
    if recorded is not None:
        scenario, _ = recorded.value("scenario", ("hydraulic_driver", "rbf_observer", "force_controller"))
        controller, _ = recorded.value("controller_kind", ("force_controller",))
        reference, _ = recorded.value("reference", ("force_reference",))
        requested, _ = recorded.value("duration_s", ("hydraulic_driver",))
        try:
            rc = recorded.config()
        except (ParameterError, ValueError, OSError) as exc:
            warnings.append(f"recorded parameters {recorded.path}: not a valid parameter file ({exc})")
        else:
            for key, used in (("plant.valve_voltage_limit_V", limit), ("loop.sample_period_s", T)):
                if rc.flat()[key] != used:
                    warnings.append(f"the run was recorded with {key} = {rc.flat()[key]!r} ({recorded.path}), "
                                    f"analysed with {used!r}; pass --config {recorded.path} to use the recorded value")
    mismatch = recorded.node(MISMATCH_SECTION) if recorded is not None else {}
    m.update({
        "scenario": scenario,
        # lepex run's --model-scale / --truth-set, as the params file records them (issue 13)
        "model_scale": dict(mismatch.get("model_scale") or {}),
        "truth_set": dict(mismatch.get("truth_set") or {}),
        "controller": controller,
        "reference": reference,
        "requested_duration_s": float(requested) if isinstance(requested, (int, float)) else None,
        "recorded_params": str(recorded.path) if recorded is not None else None,
        "analysis_config": {"source": config_source or cfg.source, "u_limit_V": float(limit),
                            "sample_period_s": float(T), "eval_start_s": float(ev)},
    })
    return m


def _lookup(m: dict, where):
    if isinstance(where, tuple):
        sub = m.get(where[0])
        return sub.get(where[1]) if isinstance(sub, dict) else None
    return m.get(where)


def table_rows(entries: list[dict]) -> list[dict]:
    """One dict per bag: table column -> raw value (None where not available)."""
    return [{col: _lookup(m, where) for col, where in TABLE_COLUMNS} for m in entries]


def _cell(v, *, md: bool) -> str:
    if v is None:
        return "-" if md else ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}" if md else repr(v)
    s = str(v)
    return s.replace("|", "\\|").replace("\n", " ") if md else s


def format_table_markdown(entries: list[dict]) -> str:
    rows = table_rows(entries)
    cols = [c for c, _ in TABLE_COLUMNS if c != "error" or any(r["error"] for r in rows)]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(_cell(r[c], md=True) for c in cols) + " |")
    return "\n".join(lines) + "\n"


def format_table_csv(entries: list[dict]) -> str:
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    cols = [c for c, _ in TABLE_COLUMNS]
    w.writerow(cols)
    for r in table_rows(entries):
        w.writerow([_cell(r[c], md=False) for c in cols])
    return buf.getvalue()


