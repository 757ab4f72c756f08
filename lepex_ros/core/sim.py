"""The offline sampled-data closed loop: the pieces of ``core.loop`` wired in one process.

Per sample: the driver samples the plant at t_k, the estimator advances to t_k, the controller
computes the voltage for [t_k+1, t_k+2), the driver integrates [t_k, t_k+1) with the voltage
committed one sample earlier (zero-order hold, one-sample computation delay). That order is
:class:`~lepex_ros.core.closed_loop.ClosedLoop`'s; this module records its trace and metrics.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .closed_loop import ClosedLoop
from .metrics import observer_metrics, tracking_metrics
from .params import Config
from .references import Reference
from .scenarios import Scenario

TRACE_FIELDS = ("t_s", "ref_N", "force_N", "force_meas_N", "force_hat_N", "spool_A", "spool_hat_A",
                "u_V", "u_cmd_V", "joint_angle_rad", "cylinder_velocity_m_s", "compute_s")


@dataclass
class SimResult:
    trace: dict[str, np.ndarray]
    metrics: dict


def run_closed_loop(cfg: Config, scenario: Scenario, controller: str = "adaptive", duration_s: float | None = None,
                    reference: Reference | None = None, driver=None) -> SimResult:
    """Run the loop and return the trace (arrays, one row per sample) and the metrics dict.

    ``driver``: the backend to step (default a :class:`SimDriver` of ``scenario``); e.g. a
    ``daq.driver.DaqDriver`` on an in-process rig emulator. Without a truth signal (NaN), the
    tracking metrics use the measured force.
    """
    T = cfg.loop.sample_period_s
    duration = scenario.duration_s if duration_s is None else duration_s
    n = int(round(duration / T)) + 1
    clock = time.perf_counter
    cl = ClosedLoop(cfg, scenario, controller, reference, driver, clock=clock)
    cl.driver.enable()
    estimator, ctrl = cl.estimator, cl.loop.ctrl

    rows = []       # why: one tuple per sample, one array at the end (12 numpy item writes a sample cost more)
    append = rows.append
    wall0 = clock()
    for m, e, r, u_cmd, stamps in cl.run(n):
        append((m.time_s, r[0], m.true_force_N, m.force_N, e.force_N, m.true_spool_A, e.spool_A, m.valve_command_V,
                u_cmd, m.joint_angle_rad, m.cylinder_velocity_m_s, stamps[3] - stamps[0]))
    wall = clock() - wall0
    table = np.array(rows, dtype=float).reshape(len(rows), len(TRACE_FIELDS))
    tr = {k: table[:, i].copy() for i, k in enumerate(TRACE_FIELDS)}
    m = closed_loop_metrics(cfg, scenario, controller, duration, tr, wall,
                            float(ctrl.nn.weight_norm()) if hasattr(ctrl, "nn") else None,
                            estimator.observer.weight_norm())
    return SimResult(tr, m)


def closed_loop_metrics(cfg: Config, scenario: Scenario, controller: str, duration: float, tr: dict, wall: float,
                        controller_weight_norm: float | None, observer_weight_norm: float) -> dict:
    """The metrics dict of one run's trace ``tr`` (TRACE_FIELDS arrays; ``force_N`` replaced by the
    measured force when there is no truth): run_closed_loop's, shared with core.batch_loop."""
    T = cfg.loop.sample_period_s
    truth = cfg.plant
    # a run shorter than the evaluation start is evaluated whole (the metrics say so in eval_start_s)
    eval_start = cfg.loop.eval_start_s if duration > cfg.loop.eval_start_s else 0.0
    if np.isnan(tr["force_N"]).all():           # no truth (a rig): the measured force
        tr["force_N"] = tr["force_meas_N"].copy()
    m = tracking_metrics(tr["t_s"], tr["force_N"], tr["ref_N"], tr["u_V"], eval_start_s=eval_start,
                         u_limit_V=truth.valve_voltage_limit_V)
    spool = None if np.isnan(tr["spool_A"]).all() else tr["spool_A"]
    om = observer_metrics(tr["t_s"], tr["force_N"], tr["force_hat_N"], spool, tr["spool_hat_A"],
                          eval_start_s=eval_start)
    compute = tr["compute_s"]
    m.update(om)
    m.update({
        "controller": controller, "scenario": scenario.name, "plant": scenario.plant,
        "duration_s": float(duration), "sample_period_s": T, "wall_s": float(wall),
        "real_time_factor": float(duration / wall) if wall > 0 else None,
        "compute_per_tick_median_s": float(np.median(compute)),
        "compute_per_tick_p99_s": float(np.percentile(compute, 99)),
        "compute_fraction_of_budget": float(np.median(compute) / T),
        "controller_weight_norm": controller_weight_norm,
        "observer_weight_norm": observer_weight_norm,
    })
    return m
