"""Re-run the observer or the controller offline on a recorded run (what-if tuning without the rig).

ROS-free: no rclpy import. The cores are the ones the nodes run (:class:`~lepex_ros.core.loop.Estimator`,
:class:`~lepex_ros.core.loop.ForceLoop`), fed sample by sample, in stamp order, with exactly what the
nodes were fed, rebuilt from the bag the way ``lepex_ros.ros.conversions`` parses the messages:

* a :class:`~lepex_ros.core.loop.Measurement` from the recorded ``/lepex/measurement`` fields
  (angle, x_c, F_L, p_A, p_B, **the held valve voltage u over [t_k, t_k+1)**, phi', x_c'), with
  ``time_s`` = stamp seconds and ``sample`` = round(time_s / T) (``stamp_sample`` of the nodes).
  A sample whose measurement has a non-finite value is skipped, as ``parse_measurement`` rejects it;
* which samples (``feed``): ``"answered"`` (default) the samples the recorded node answered, i.e.
  that have a recorded estimate (observer) or command (controller): a node integrates exactly the
  samples it answers, and in realtime it does not answer them all (a node that falls behind loses
  measurements from its keep-last-10 queue; the controller skips incomplete samples). Measured on
  ``bags/paper_realtime``: feeding every recorded measurement diverges at the first sample the
  observer missed (x_v_hat 8e-6 A off), feeding the answered ones reproduces it bit for bit. The price:
  a sample the node answered but whose answer the recorder lost is skipped too. ``"all"``: every
  recorded sample with valid inputs (in lockstep, where every sample is answered, the two agree);
* observer: the node's own component (:class:`~lepex_ros.core.components.observer.ObserverComponent`)
  steps each fed measurement, checked with the node's value checks (``core.checks.check_measurement``
  with the default ``input_check.*`` bounds, or the ``safety`` given): a rejected one is counted by
  reason as the node counts it, a reject streak restarts the observer as in the node, a divergence
  latches its fault flag. The first one re-initialises it (as at node start), so a bag whose
  recorder missed the first samples, or a run whose parameters were changed while it ran (the nodes
  rebuild their cores then), is not reproduced from the start;
* controller: the node's own component (:class:`~lepex_ros.core.components.controller.ControllerComponent`)
  gets the fed samples' recorded measurements and estimates and every recorded ``/lepex/reference``
  preview, in the recorder's log order, each checked as the node parses it (``check_measurement`` /
  ``check_estimate`` with the node's default ``input_check.*`` bounds or ``safety``'s; an estimate
  whose force and spool are both non-finite is the observer's fault flag; a preview against the
  preview contract): the component matches measurement and estimate by stamp, samples the
  reference from its stored previews (so bit-identical to the recorded run's), counts rejects by
  reason and answers a reject streak with the safe 0 V, latches a divergence, and waits or holds at
  a preview's end (``runout_mode``, the node's ``preview_runout``: ``lepex analyze`` reads it from
  the recorded parameters). What it publishes is the re-run's command.
  It is an open-loop re-run: the recorded plant never saw the new commands, so from the first
  differing command on, the controller is fed measurements it would not have seen in closed loop.

The model is ``get_scenario(scenario).model_params(cfg.plant)``, the observer's initial state
``scenario.initial_force_N``, as in the nodes. With the parameters, scenario and controller kind the
run was recorded with, the re-run reproduces the recorded estimates / commands (bit for bit on a
lockstep bag of ``lepex run``).

Reported (:class:`RerunResult`): the re-run's outputs per sample, the per-sample differences
re-run - recorded (max |.|, rms, where) on the samples both have, and the re-run's own metrics
next to the recorded ones: for the observer the estimation errors against ``/lepex/sim_truth``
(when recorded) and the estimate-minus-measured-force residual; for the controller the command
effort (peak, rms, saturation) -- tracking cannot be re-measured open loop.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.checks import (OBSERVER_FAULT, BadMessage, check_estimate, check_measurement, checked, input_bounds,
                           spec_defaults)
from ..core.components.observer import FAULT_FLAG as OBSERVER_FAULT_FLAG, SAFETY_SPECS as OBSERVER_SAFETY_SPECS
from ..core.components.observer import ObserverComponent
from ..core.components.controller import SAFETY_SPECS as CONTROLLER_SAFETY_SPECS, ControllerComponent
from ..core.loop import Estimate, Measurement
from ..core.metrics import observer_metrics
from ..core.params import Config
from ..core.scenarios import Scenario, get_scenario
from ..interfaces import REFERENCE_TOPIC, PreviewError, check_preview, qualify
from .bagdata import RunData, _decode_preview

__all__ = ["COMPONENTS", "FEEDS", "OBSERVER_FIELDS", "RerunResult", "diff_stats", "rerun", "rerun_controller",
           "rerun_observer"]

COMPONENTS = ("observer", "controller")
FEEDS = ("answered", "all")
OBSERVER_FIELDS = ("force_hat_N", "spool_hat_A", "residual_force_N_s", "residual_spool_A_s", "innovation_N",
                   "residual_force_accel_N_s2")
MEASUREMENT_FIELDS = ("joint_angle_rad", "cylinder_position_m", "force_meas_N", "pressure_A_Pa",
                      "pressure_B_Pa", "u_applied_V", "joint_velocity_rad_s", "cylinder_velocity_m_s")
REPRODUCTION_RTOL = 1e-9   # |re-run - recorded| <= RTOL * max|recorded| counts as reproduced

Progress = Callable[[int], None]


@dataclass
class RerunResult:
    """What a re-run computed and how it differs from the recording.

    ``fields``: the re-run's outputs per sample on the run's grid (NaN where it computed nothing):
    the six estimate fields of :data:`OBSERVER_FIELDS` (observer) or ``u_cmd_V`` (controller).
    ``computed``: bool per sample. ``diff``: ``re-run - recorded`` per compared field (NaN where
    either is missing). ``summary``: the JSON-ready report (see :func:`rerun`)."""

    component: str
    run: RunData
    fields: dict[str, np.ndarray]
    computed: np.ndarray
    diff: dict[str, np.ndarray]
    summary: dict = field(default_factory=dict)

    @property
    def reproduced(self) -> bool:
        return bool(self.summary.get("reproduced"))


# --------------------------------------------------------------------------- helpers

def _scenario(scenario: str | Scenario) -> Scenario:
    return scenario if isinstance(scenario, Scenario) else get_scenario(scenario)


def _float(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def diff_stats(t_s: np.ndarray, rerun_values: np.ndarray, recorded: np.ndarray) -> dict:
    """``{max_abs, rms, n, t_max_s, first_t_s, peak_abs_recorded, tolerance, reproduced}`` of
    ``rerun - recorded`` over the samples where both are finite (``first_t_s``: the first sample
    whose difference exceeds ``tolerance`` = :data:`REPRODUCTION_RTOL` x max|recorded|)."""
    ok = np.isfinite(rerun_values) & np.isfinite(recorded)
    n = int(ok.sum())
    if n == 0:
        return {"max_abs": None, "rms": None, "n": 0, "t_max_s": None, "first_t_s": None,
                "peak_abs_recorded": None, "tolerance": None, "reproduced": None}
    d = rerun_values[ok] - recorded[ok]
    ad = np.abs(d)
    k = int(np.argmax(ad))
    peak = float(np.max(np.abs(recorded[ok])))
    tol = REPRODUCTION_RTOL * peak
    above = np.flatnonzero(ad > tol)
    t = t_s[ok]
    return {
        "max_abs": float(ad[k]),
        "rms": float(np.sqrt(np.mean(d * d))),
        "n": n,
        "t_max_s": float(t[k]),
        "first_t_s": float(t[above[0]]) if above.size else None,
        "peak_abs_recorded": peak,
        "tolerance": tol,
        "reproduced": bool(above.size == 0),
    }


def _eval_start(run: RunData, eval_start_s: float) -> float:
    # as run_metrics / lepex sim: a run not longer than the evaluation start is evaluated whole
    return float(eval_start_s) if float(run.t_s[-1]) > eval_start_s else 0.0


def _measurement_rows(run: RunData, T: float):
    """Per sample: (valid, sample index, time s, the eight measurement values and the measured x_c''
    (NaN when the driver carried none, as the node reads it)) as Python floats."""
    accel = run.fields.get("cylinder_accel_m_s2")
    cols = [run.fields[name].tolist() for name in MEASUREMENT_FIELDS] + [
        accel.tolist() if accel is not None else [math.nan] * len(run)]
    stamps = run.samples.tolist()
    valid = np.all(np.isfinite(np.column_stack([run.fields[n] for n in MEASUREMENT_FIELDS])), axis=1).tolist()
    for k, ns in enumerate(stamps):
        time_s = ns / 1e9
        yield valid[k], round(time_s / T), time_s, [c[k] for c in cols]


def _fill(m: Measurement, sample: int, time_s: float, v: list[float]) -> Measurement:
    m.sample, m.time_s = sample, time_s
    (m.joint_angle_rad, m.cylinder_position_m, m.force_N, m.pressure_A_Pa, m.pressure_B_Pa,
     m.valve_command_V, m.joint_velocity_rad_s, m.cylinder_velocity_m_s, m.cylinder_accel_m_s2) = v
    return m


# --------------------------------------------------------------------------- observer

def _feed_mask(run: RunData, feed: str, answered: np.ndarray) -> np.ndarray:
    if feed == "answered":
        return answered.copy()
    if feed == "all":
        return np.ones(len(run), dtype=bool)
    raise ValueError(f"feed must be one of {', '.join(FEEDS)}, not {feed!r}")


def rerun_observer(run: RunData, cfg: Config, scenario: str | Scenario = "paper", *, feed: str = "answered",
                   eval_start_s: float | None = None, progress: Progress | None = None,
                   safety: dict | None = None) -> RerunResult:
    """Run the observer node's component on the recorded measurements (see the module docstring);
    ``safety``: its fault-handling parameters over the node's defaults (``input_check.*``,
    ``max_consecutive_rejects``, ``divergence.*``)."""
    fed = _feed_mask(run, feed, run.has_estimate).tolist()
    sc = _scenario(scenario)
    T = cfg.loop.sample_period_s
    N = len(run)
    # the node's own policy (core.components.observer: stamp gate, rejects and their streak, restart,
    # divergence latch) with the node's default fault-handling parameters, and the node's value checks
    safety = {**spec_defaults(OBSERVER_SAFETY_SPECS), **(safety or {})}
    comp = ObserverComponent()
    comp.configure(cfg, sc, safety)
    bounds = input_bounds(cfg.plant, safety)
    out = np.full((N, len(OBSERVER_FIELDS)), np.nan)
    computed = np.zeros(N, dtype=bool)
    flagged = 0
    m = Measurement()
    stamps = run.samples.tolist()
    for k, (valid, sample, time_s, values) in enumerate(_measurement_rows(run, T)):
        if fed[k]:
            e = comp.step(int(stamps[k]), checked(check_measurement, _fill(m, sample, time_s, values), bounds))
            if isinstance(e, Estimate):
                out[k] = (e.force_N, e.spool_A, e.residual_force_N_s, e.residual_spool_A_s, e.innovation_N,
                          e.residual_force_accel_N_s2)
                computed[k] = True
            elif e is OBSERVER_FAULT_FLAG:
                flagged += 1
        if progress is not None and (k + 1) % 1000 == 0:
            progress(1000)
    if progress is not None and N % 1000:
        progress(N % 1000)
    fields = {name: out[:, j] for j, name in enumerate(OBSERVER_FIELDS)}
    t = run.t_s
    diff, stats = {}, {}
    for name in OBSERVER_FIELDS:
        rec = run.fields[name]
        diff[name] = np.where(computed & run.has_estimate, fields[name] - rec, np.nan)
        stats[name] = diff_stats(t, np.where(run.has_estimate, fields[name], np.nan), rec)
    res = RerunResult("observer", run, fields, computed, diff)

    ev = _eval_start(run, cfg.loop.eval_start_s if eval_start_s is None else eval_start_s)

    def own(fh, xh) -> dict:
        out: dict = {}
        force_meas = run.force_meas_N
        ok = np.isfinite(fh) & np.isfinite(force_meas) & (t >= ev)
        r = fh[ok] - force_meas[ok]
        out["estimate_minus_measured_rms_N"] = float(np.sqrt(np.mean(r * r))) if r.size else None
        out["estimate_minus_measured_max_abs_N"] = float(np.max(np.abs(r))) if r.size else None
        if run.has_truth:
            ft, xt = run.force_true_N, run.spool_true_A
            okt = np.isfinite(fh) & np.isfinite(xh) & np.isfinite(ft) & np.isfinite(xt)
            if okt.any() and (t[okt] >= ev).any():
                out.update(observer_metrics(t[okt], ft[okt], fh[okt], xt[okt], xh[okt], eval_start_s=ev))
        else:
            out.update(observer_rms_error_FL_N=None, observer_rms_error_xv_A=None,
                       observer_max_abs_error_FL_N=None)
        return out

    res.summary = {
        "rerun": "observer",
        "scenario": sc.name,
        "feed": feed,
        "n_samples": N,
        "n_rerun": int(computed.sum()),
        "n_not_fed": int(N - sum(fed)),
        "n_rejected_measurements": int(comp.rejects.total),
        "rejected_by_reason": {r: int(n) for r, n in comp.rejects.by_reason.items() if n},
        "n_fault_flagged": flagged,
        "observer_restarts": int(comp.restarts),      # after more than max_consecutive_rejects in a row
        "observer_fault": comp.fault or None,
        "n_compared": stats["force_hat_N"]["n"],
        "max_abs_diff_force_N": stats["force_hat_N"]["max_abs"],
        "rms_diff_force_N": stats["force_hat_N"]["rms"],
        "max_abs_diff_spool_A": stats["spool_hat_A"]["max_abs"],
        "rms_diff_spool_A": stats["spool_hat_A"]["rms"],
        "reproduced": bool(stats["force_hat_N"]["reproduced"] and stats["spool_hat_A"]["reproduced"]),
        "difference": stats,
        "eval_start_s": ev,
        "rerun_metrics": own(fields["force_hat_N"], fields["spool_hat_A"]),
        "recorded_metrics": own(run.force_hat_N, run.spool_hat_A),
        "notes": _notes(run, T, "/lepex/estimate", run.has_estimate),
    }
    return res


# --------------------------------------------------------------------------- controller

def _previews(run: RunData) -> tuple[list[int], list[bytes]]:
    """The recorded reference previews of the run's namespace: (log ns, CDR bytes), in bag order."""
    from .bagdata import _read_bag

    topic = qualify(REFERENCE_TOPIC, run.namespace)
    raw = _read_bag(Path(run.bag_dir), lambda t: t == topic)
    return raw.messages.get(topic, ([], []))


def rerun_controller(run: RunData, cfg: Config, scenario: str | Scenario = "paper", kind: str = "adaptive", *,
                     feed: str = "answered", eval_start_s: float | None = None,
                     progress: Progress | None = None, safety: dict | None = None,
                     runout_mode: str = "wait") -> RerunResult:
    """Run the controller node's component on the recorded measurements, estimates and reference
    previews, in the order the recorder logged them (open loop; module docstring). Each measurement
    and estimate is checked with the node's value checks (``input_check.*`` defaults, or ``safety``'s),
    each preview with the preview contract; the component then does what the node does: matches
    the two inputs by stamp, samples the reference from its previews, rejects (a reject streak
    answers 0 V), latches a divergence, waits or holds at a preview's end (``runout_mode``)."""
    fed_mask = _feed_mask(run, feed, run.has_command)
    sc = _scenario(scenario)
    T = cfg.loop.sample_period_s
    N = len(run)
    safety = {**spec_defaults(CONTROLLER_SAFETY_SPECS), **(safety or {})}
    comp = ControllerComponent()
    comp.configure(cfg, sc, kind, safety, runout_mode)
    bounds = input_bounds(cfg.plant, safety, cfg.controller)
    f = run.fields
    est_cols = [f[n].tolist() for n in ("force_hat_N", "spool_hat_A", "residual_force_N_s", "residual_spool_A_s",
                                        "innovation_N", "residual_force_accel_N_s2", "leakage_level")]
    flagged = (run.has_estimate & ~np.isfinite(f["force_hat_N"]) & ~np.isfinite(f["spool_hat_A"])).tolist()
    # the events in log order: (log ns, topic order, index); a tie keeps measurement, estimate, preview
    events = []
    fed = fed_mask.tolist()
    m_logs = f["measurement_log_ns"].tolist()
    e_logs, has_e = f["estimate_log_ns"].tolist(), run.has_estimate.tolist()
    for k in range(N):
        if fed[k]:
            events.append((m_logs[k], 0, k))
            if has_e[k]:
                events.append((e_logs[k], 1, k))
    p_logs, p_datas = _previews(run)
    events += [(log, 2, j) for j, log in enumerate(p_logs)]
    events.sort()
    period_ns = round(T * 1e9)
    index = {ns: k for k, ns in enumerate(run.samples.tolist())}
    rows = list(_measurement_rows(run, T))
    u = np.full(N, np.nan)
    computed = np.zeros(N, dtype=bool)
    n_unrecorded = 0
    m, e = Measurement(), Estimate()
    done = 0
    for _, topic, k in events:
        if topic == 0:
            valid, sample, time_s, values = rows[k]
            out = comp.on_measurement(int(run.samples[k]), checked(check_measurement, _fill(m, sample, time_s, values),
                                                                  bounds))
        elif topic == 1:
            if flagged[k]:
                item = BadMessage("estimate: the observer's fault flag", OBSERVER_FAULT)
            else:
                (e.force_N, e.spool_A, e.residual_force_N_s, e.residual_spool_A_s, e.innovation_N,
                 accel, level) = (c[k] for c in est_cols)
                e.residual_force_accel_N_s2 = accel if math.isfinite(accel) else 0.0
                # NaN: a bag from before the level; any other value is judged as the node's parse judges it
                e.leakage_level = -1 if math.isnan(level) else level
                item = checked(check_estimate, e, bounds)
                if item is e:                   # passed: an integer (or -1), the index the law uses
                    e.leakage_level = int(e.leakage_level)
            out = comp.on_estimate(int(run.samples[k]), item)
        else:
            try:                           # as the node's parse_preview: decode, then the preview contract
                item = _decode_preview(p_datas[k], comp.preview_buffer())
                check_preview(item, period_ns, bounds.force_N, bounds.force_rate_N_s)
            except PreviewError as exc:
                item = BadMessage(str(exc), exc.reason)
            out = comp.on_preview(item)
        for c in out:
            j = index.get(c.stamp_ns)
            if j is None:
                n_unrecorded += 1
            elif not c.resend and not computed[j]:
                u[j], computed[j] = c.volts, True
        if progress is not None and topic == 0:
            done += 1
            if done % 1000 == 0:
                progress(1000)
    if progress is not None and done % 1000:
        progress(done % 1000)
    rejects = comp.rejects
    t = run.t_s
    rec = f["u_cmd_V"]
    stats = {"u_cmd_V": diff_stats(t, np.where(run.has_command, u, np.nan), rec)}
    res = RerunResult("controller", run, {"u_cmd_V": u}, computed,
                      {"u_cmd_V": np.where(computed & run.has_command, u - rec, np.nan)})
    limit = cfg.plant.valve_voltage_limit_V
    ev = _eval_start(run, cfg.loop.eval_start_s if eval_start_s is None else eval_start_s)

    def effort(values: np.ndarray) -> dict:
        ok = np.isfinite(values)
        if not ok.any():
            return {"peak_abs_u_V": None, "rms_u_V": None, "peak_abs_u_eval_V": None, "saturation_fraction": None,
                    "saturation_time_s": None, "n": 0}
        v = values[ok]
        sat = np.abs(v) >= limit * (1.0 - 1e-9)
        w = values[ok & (t >= ev)]
        return {"peak_abs_u_V": float(np.max(np.abs(v))), "rms_u_V": float(np.sqrt(np.mean(v * v))),
                "peak_abs_u_eval_V": float(np.max(np.abs(w))) if w.size else None,
                "saturation_fraction": float(np.mean(sat)), "saturation_time_s": float(sat.sum() * T),
                "n": int(v.size)}

    st = stats["u_cmd_V"]
    res.summary = {
        "rerun": "controller",
        "scenario": sc.name,
        "controller": kind,
        "feed": feed,
        "n_samples": N,
        "n_rerun": int(computed.sum()),
        "n_not_fed": int(N - fed_mask.sum()),
        "n_rejected_inputs": int(rejects.total),
        "rejected_by_reason": {r: int(n) for r, n in rejects.by_reason.items() if n},
        "rejected_by_topic": {t: int(n) for t, n in comp.rejected.items() if n},
        "n_safe_commands": int(comp.safe_commands),
        "n_preview_runouts": int(comp.preview_runouts),
        "n_previews": len(p_logs),
        "controller_fault": comp.fault or None,
        "n_commands_for_unrecorded_samples": n_unrecorded,
        "n_compared": st["n"],
        "max_abs_diff_u_V": st["max_abs"],
        "rms_diff_u_V": st["rms"],
        "reproduced": bool(st["reproduced"]),
        "difference": stats,
        "eval_start_s": ev,
        "u_limit_V": float(limit),
        "rerun_metrics": effort(u),
        "recorded_metrics": effort(np.where(run.has_command, rec, np.nan)),
        "notes": _notes(run, T, "/lepex/valve_command", run.has_command) + [
            "open-loop re-run: the recorded plant never received the re-run's commands; after the first "
            "differing command the controller sees measurements it would not have seen in closed loop, so "
            "tracking cannot be re-measured, only the command effort"],
    }
    return res


def _notes(run: RunData, T: float, topic: str, answered: np.ndarray) -> list[str]:
    notes = []
    extra = int(run.topic_counts.get(topic, 0) - answered.sum())
    if extra > 0:
        notes.append(f"{extra} recorded {topic} message(s) answer no recorded measurement or repeat a stamp: "
                     "the node saw samples the recorder did not record, which the re-run cannot feed")
    if len(run) >= 2:
        gaps = int(np.sum(np.diff(run.samples) > 1.5 * T * 1e9))
        if gaps:
            notes.append(f"{gaps} gap(s) longer than 1.5 T between recorded samples: if the nodes saw samples "
                         "the recorder missed, the re-run cannot reproduce them")
    if not run.complete:
        notes.append("the bag was cut: the re-run covers the recorded part only")
    if run.stamp_clock == "sim" and run.samples[0] != 0:
        notes.append("the recording does not start at sample 0: the re-run starts from there, the nodes "
                     "started earlier")
    return notes


def rerun(run: RunData, component: str, cfg: Config, scenario: str | Scenario = "paper", *,
          kind: str = "adaptive", feed: str = "answered", eval_start_s: float | None = None,
          progress: Progress | None = None, runout_mode: str = "wait") -> RerunResult:
    """:func:`rerun_observer` or :func:`rerun_controller` by name (``"observer"`` / ``"controller"``)."""
    if component == "observer":
        return rerun_observer(run, cfg, scenario, feed=feed, eval_start_s=eval_start_s, progress=progress)
    if component == "controller":
        return rerun_controller(run, cfg, scenario, kind, feed=feed, eval_start_s=eval_start_s, progress=progress,
                                runout_mode=runout_mode)
    raise ValueError(f"unknown component {component!r}; allowed: {', '.join(COMPONENTS)}")
