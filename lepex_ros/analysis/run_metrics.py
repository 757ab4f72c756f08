"""The metrics of ``lepex sim`` computed from a recorded run, plus loop-timing metrics.

Same definitions as :func:`lepex_ros.core.sim.run_closed_loop`, through the same functions
(:func:`~lepex_ros.core.metrics.tracking_metrics`, :func:`~lepex_ros.core.metrics.observer_metrics`):

* tracking error e_k = F(t_k) - r(t_k), F the TRUE load force (``/lepex/sim_truth``) when it was
  recorded, else the measured one (``error_source``: ``"sim_truth"`` | ``"measurement"``);
* u_k = the voltage held over [t_k, t_k+1) (``u_applied_V``, from the measurement), not the
  command computed at t_k;
* observer errors: F_L_hat - F and x_v_hat - x_v (x_v only with truth, else None);
* the evaluation window is t >= eval_start_s, or the whole run when the run is not longer than
  eval_start_s (``eval_start_s`` in the result says which was used), t = stamp - first stamp.

So a complete lockstep run (stamps k T from 0, with truth) gives ``lepex sim``'s values for the
same config, scenario, controller and duration. Keys of ``lepex sim`` that a bag cannot give
(:data:`SIM_KEYS_NOT_FROM_BAG`: controller, scenario, wall time, compute time, weight norms) are
left out, so comparing the keys both dicts hold is a like-for-like comparison.

Samples on which the force, reference or applied voltage is missing (NaN) are left out of the
tracking metrics (``n_samples`` counts the samples used, ``n_samples_total`` all of them); samples
missing an estimate are left out of the observer metrics.

Timing (from the stamps and the bag's log times, see :mod:`lepex_ros.analysis.bagdata`):

* ``period_*``, ``jitter_p99_ms``, ``deadline_miss_ratio``: :func:`~lepex_ros.core.metrics.period_stats`
  of the measurement stamps against ``sample_period_s`` (lockstep stamps are exactly k T);
* ``sample_to_command_latency_ms``: {p50, p99, max, mean, n} of ``RunData.latency_s`` over the
  samples that got a command (``latency_source`` "stamp" in realtime, "log" in lockstep);
* ``late_command_ratio``: fraction of the samples k = 0 .. N-2 (those followed by a recorded sample)
  whose command was missing or had not arrived when sample k+1 was taken
  (``late_command_basis`` says how that is decided):

  - realtime: command log time > stamp of sample k+1 (the driver picks the voltage at that
    instant; stamps and log times are the same wall clock);
  - lockstep: missing only. The driver takes sample k+1 only when command k arrives, so a command
    cannot be late; comparing log times there measures the recorder, not the loop: its log time is
    the time its callback ran, and when command k and measurement k+1 wait in the same executor
    round the callback order decides (a real lockstep run of the paper scenario, 1501 samples,
    every command present, gave 6.9 % "late" by log time).

  ``late_command_ratio_log`` is the log-time definition (command log time > log time of
  measurement k+1, or missing) in both modes, with that caveat; in realtime it grants the command
  the measurement's driver -> recorder delay as well;
* ``n_missing_commands`` / ``missing_command_ratio``: samples (all N) without a command.
"""
from __future__ import annotations

import numpy as np

from ..core.metrics import latency_stats_ms, observer_metrics, period_stats, tracking_metrics
from .bagdata import RunData

__all__ = ["SIM_KEYS_NOT_FROM_BAG", "run_metrics"]

SIM_KEYS_NOT_FROM_BAG = (
    "controller", "scenario", "plant", "wall_s", "real_time_factor", "compute_per_tick_median_s",
    "compute_per_tick_p99_s", "compute_fraction_of_budget", "controller_weight_norm",
    "observer_weight_norm",
)


def run_metrics(run: RunData, *, eval_start_s: float = 1.0, u_limit_V: float = 10.0,
                sample_period_s: float = 1e-3, deadline_factor: float = 1.5, delay_samples: int = 1) -> dict:
    """Metrics of a recorded run (JSON-ready: floats, ints, None, str, lists, dicts).

    ``eval_start_s``, ``u_limit_V`` and ``sample_period_s`` play the roles of
    ``cfg.loop.eval_start_s``, ``cfg.plant.valve_voltage_limit_V`` and ``cfg.loop.sample_period_s``
    in ``lepex sim``. Raises ValueError when no sample has force, reference and voltage.
    """
    t = run.fields["t_s"]
    N = len(run)
    with_truth = run.has_truth
    force = run.fields["force_true_N"] if with_truth else run.fields["force_meas_N"]
    ref = run.fields["ref_N"]
    u = run.fields["u_applied_V"]
    ok = np.isfinite(force) & np.isfinite(ref) & np.isfinite(u)
    if not ok.any():
        raise ValueError(f"run {run.bag_dir}: no sample has force, reference and applied voltage")
    duration = float(t[-1])
    # as lepex sim: a run not longer than the evaluation start is evaluated whole
    eval_start = float(eval_start_s) if duration > eval_start_s else 0.0

    out: dict = {}
    out.update(tracking_metrics(t[ok], force[ok], ref[ok], u[ok], eval_start_s=eval_start,
                                u_limit_V=u_limit_V))

    est = run.fields["force_hat_N"]
    ok_obs = np.isfinite(force) & np.isfinite(est)
    spool_true = spool_hat = None
    if with_truth:
        spool_true, spool_hat = run.fields["spool_true_A"], run.fields["spool_hat_A"]
        ok_obs &= np.isfinite(spool_true) & np.isfinite(spool_hat)
    if ok_obs.any() and (t[ok_obs] >= eval_start).any():
        out.update(observer_metrics(
            t[ok_obs], force[ok_obs], est[ok_obs],
            spool_true[ok_obs] if with_truth else None, spool_hat[ok_obs] if with_truth else None,
            eval_start_s=eval_start))
    else:
        out.update(observer_rms_error_FL_N=None, observer_rms_error_xv_A=None,
                   observer_max_abs_error_FL_N=None)

    out.update({
        "duration_s": duration,
        "sample_period_s": float(sample_period_s),
        "error_source": "sim_truth" if with_truth else "measurement",
        "n_samples_total": int(N),
        "n_samples_observer": int(ok_obs.sum()),
        "mode": run.mode,
        "bag": str(run.bag_dir),
        "bag_complete": bool(run.complete),
        "bag_reader": run.source,
    })

    # ---- timing
    if N >= 2:
        out.update(period_stats(t, sample_period_s, deadline_factor=deadline_factor))
    else:
        out.update(period_mean_ms=None, period_std_ms=None, period_min_ms=None, period_max_ms=None,
                   jitter_p99_ms=None, deadline_miss_ratio=None,
                   nominal_period_ms=float(sample_period_s) * 1e3, n_periods=0)

    has_cmd = run.fields["has_command"]
    cmd_log = run.fields["command_log_ns"]
    meas_log = run.fields["measurement_log_ns"]
    n_missing = int((~has_cmd).sum())
    out["n_missing_commands"] = n_missing
    out["missing_command_ratio"] = float(n_missing / N)
    d = max(1, int(delay_samples))   # the command answering sample k is due at sample k+d
    if N > d:
        answered = has_cmd[:-d]
        late_log = ~answered | (cmd_log[:-d] > meas_log[d:])
        late_stamp = ~answered | (cmd_log[:-d] > run.samples[d:])
        late = late_stamp if run.mode == "realtime" else ~answered
        out["late_command_ratio"] = float(np.mean(late))
        out["n_late_commands"] = int(late.sum())
        out["late_command_ratio_log"] = float(np.mean(late_log))
    else:
        out.update(late_command_ratio=None, n_late_commands=0, late_command_ratio_log=None)
    due = "next sample's stamp" if d == 1 else f"the stamp of sample k+{d} (loop.delay_samples)"
    out["late_command_basis"] = (f"command log time > {due}" if run.mode == "realtime"
                                 else "missing command (lockstep: sample k+1 waits for command k)")

    lat = run.latency_s
    out["sample_to_command_latency_ms"] = latency_stats_ms(lat[np.isfinite(lat)])
    out["latency_source"] = run.latency_source
    out["warnings"] = list(run.warnings)
    return out


def metrics_for_config(run: RunData, cfg, duration_s: float) -> dict:
    """:func:`run_metrics` with a run's own configuration (``core.params.Config``): its u limit,
    period and computation delay; a run not longer than ``loop.eval_start_s`` is evaluated whole,
    as ``lepex sim`` does."""
    return run_metrics(run, eval_start_s=cfg.loop.eval_start_s if duration_s > cfg.loop.eval_start_s else 0.0,
                       u_limit_V=cfg.plant.valve_voltage_limit_V, sample_period_s=cfg.loop.sample_period_s,
                       delay_samples=cfg.loop.delay_samples)
