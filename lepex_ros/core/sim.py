"""The offline sampled-data closed loop: plant, sensors, observer, controller at one sample period.

Timing per sample k (t_k = k T):
1. sample the plant at t_k (sensors: noise, quantisation);
2. the observer advances from t_k-1 to t_k with the voltage held over that interval;
3. the controller computes the voltage for [t_k+delay, t_k+delay+1) (one-sample computation delay
   by default: the command computed from the sample at t_k acts from t_k+1);
4. the plant integrates over [t_k, t_k+1) with the voltage due now held (zero-order hold).
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from .controllers import ControlInput, make_controller
from .metrics import observer_metrics, tracking_metrics
from .model import Geometry, coefficients, cylinder_acceleration, holding_spool_A
from .observer import RbfObserver
from .params import Config
from .plants import make_plant
from .references import Reference
from .scenarios import Scenario
from .sensors import PressureSensors

TRACE_FIELDS = ("t_s", "ref_N", "force_N", "force_meas_N", "force_hat_N", "spool_A", "spool_hat_A",
                "u_V", "u_cmd_V", "joint_angle_rad", "cylinder_velocity_m_s", "compute_s")


@dataclass
class SimResult:
    trace: dict[str, np.ndarray]
    metrics: dict


def run_closed_loop(cfg: Config, scenario: Scenario, controller: str = "adaptive", duration_s: float | None = None,
                    reference: Reference | None = None) -> SimResult:
    """Run the loop and return the trace (arrays, one row per sample) and the metrics dict."""
    T = cfg.loop.sample_period_s
    duration = scenario.duration_s if duration_s is None else duration_s
    n = int(round(duration / T)) + 1
    ref = reference or scenario.reference
    truth = cfg.plant
    model = scenario.model_params(truth)
    # start at rest, holding the initial force: the valve open just enough against the leakage
    x0_true = holding_spool_A(coefficients(truth), scenario.initial_force_N)
    plant = make_plant(scenario.plant, truth, force_N=scenario.initial_force_N, spool_A=x0_true)
    sensors = PressureSensors(scenario.sensor_params(cfg), truth)
    observer = RbfObserver(model, cfg.observer, T)
    ctrl = make_controller(controller, model, cfg.controller, cfg.pid, T)
    geom_model = Geometry.from_params(model)

    tr = {k: np.zeros(n) for k in TRACE_FIELDS}
    c_model = coefficients(model)
    x0_model = holding_spool_A(c_model, scenario.initial_force_N)
    u_hold = x0_true / truth.valve_gain_A_per_V        # the rig was holding the force before t = 0
    pending = deque([u_hold] * cfg.loop.delay_samples)  # voltages committed for the next samples
    inp = ControlInput()
    u_now = u_hold                                     # held over [t_k, t_k+1)
    out = plant.out
    _, _, y0 = sensors.measure(out.pressure_A_Pa, out.pressure_B_Pa)
    observer.reset(force_N=y0, spool_A=x0_model)
    prev_u, prev_v, prev_a = u_hold, out.cylinder_velocity_m_s, 0.0
    clock = time.perf_counter
    wall0 = clock()
    for k in range(n):
        t = k * T
        _, _, y = sensors.measure(out.pressure_A_Pa, out.pressure_B_Pa)
        phi, dphi, v = out.joint_angle_rad, out.joint_velocity_rad_s, out.cylinder_velocity_m_s
        c0 = clock()
        acc = cylinder_acceleration(model, geom_model, phi, dphi, y)
        if k:
            observer.update(y, prev_u, prev_v, prev_a)
        u_now = pending.popleft() if pending else u_now
        r, dr, ddr = ref.sample(t)
        inp.time_s, inp.force_N, inp.cylinder_velocity_m_s, inp.cylinder_accel_m_s2 = t, y, v, acc
        inp.force_hat_N, inp.spool_hat_A = observer.force_N, observer.spool_A
        inp.nn_force_rate_N_s, inp.nn_spool_rate_A_s = observer.nn_rate
        inp.ref_N, inp.ref_rate_N_s, inp.ref_accel_N_s2 = r, dr, ddr
        inp.u_applied_V = u_now
        inp.moment_arm_m = out.moment_arm_m
        u_cmd = ctrl.compute(inp)
        if cfg.loop.delay_samples:
            pending.append(u_cmd)
        else:
            u_now = u_cmd
        c1 = clock()
        row = (t, r, out.force_N, y, observer.force_N, out.spool_A, observer.spool_A, u_now, u_cmd, phi, v, c1 - c0)
        for key, val in zip(TRACE_FIELDS, row):
            tr[key][k] = val
        prev_u, prev_v, prev_a = u_now, v, acc
        if k < n - 1:
            plant.step(u_now, T, cfg.loop.plant_substeps)
    wall = clock() - wall0

    # a run shorter than the evaluation start is evaluated whole (the metrics say so in eval_start_s)
    eval_start = cfg.loop.eval_start_s if duration > cfg.loop.eval_start_s else 0.0
    m = tracking_metrics(tr["t_s"], tr["force_N"], tr["ref_N"], tr["u_V"], eval_start_s=eval_start,
                         u_limit_V=truth.valve_voltage_limit_V)
    om = observer_metrics(tr["t_s"], tr["force_N"], tr["force_hat_N"], tr["spool_A"], tr["spool_hat_A"],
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
        "controller_weight_norm": float(ctrl.nn.weight_norm()) if hasattr(ctrl, "nn") else None,
        "observer_weight_norm": observer.weight_norm(),
    })
    return SimResult(tr, m)
