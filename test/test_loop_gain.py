"""Loop-gain adaptation (core/loop_gain.py; issue 13, the campaign): the estimator, the map, the loop."""
from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from lepex_ros.core.batch_loop import BatchElement, unsupported
from lepex_ros.core.loop import design_model
from lepex_ros.core.loop_gain import LoopGainEstimator, LoopGainMap
from lepex_ros.core.mismatch import Mismatch, apply
from lepex_ros.core.model import coefficients
from lepex_ros.core.params import load_config
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.core.sim import run_closed_loop

T = 1e-3


@pytest.fixture(scope="module")
def cfg():
    return load_config("config/paper_rig.yaml")


def _on(cfg, **kw):
    return cfg.replace(**{"controller.gain_adaptation": True, **{f"controller.{k}": v for k, v in kw.items()}})


def _off(cfg):
    return cfg.replace(**{"controller.gain_adaptation": False})


@pytest.mark.parametrize("regressors", ["separate", "tied"])
@pytest.mark.parametrize("filter_hz", [0.0, 10.0])
@pytest.mark.parametrize("g_true", [0.15, 1.0, 3.0, 8.0])
def test_estimator_recovers_the_gain_of_a_quasi_static_plant(cfg, g_true, filter_hz, regressors):
    """A plant F = g G x_v - (n2/n3) x_c' + F0 ('separate': g on the valve's part only; 'tied': a leakage
    error, g on both parts) with the model's valve, driven by two sines: the RLS's g (the same low-pass
    on both sides keeps the static relation); the unmapped ratio equals it here."""
    p = cfg.plant
    c = coefficients(p)
    est = LoopGainEstimator(p, _on(cfg, gain_min=0.05, gain_filter_hz=filter_hz, gain_regressors=regressors).controller, T)
    kv_scale = g_true if regressors == "tied" else 1.0
    a = math.exp(-T / c.tau)
    xv, G, kv = 0.0, c.n1 / c.n3, c.n2 / c.n3
    rng = np.random.default_rng(3)
    for k in range(3000):
        t = k * T
        u = 0.8 * math.sin(2 * math.pi * 1.5 * t) + 0.3 * math.sin(2 * math.pi * 7.0 * t)
        v = 0.01 * math.cos(2 * math.pi * 1.1 * t)
        force = g_true * G * xv - kv_scale * kv * v + 42.0 + rng.normal(0.0, 0.1)
        est.update(force, u, v)
        xv = a * xv + (1.0 - a) * c.ks * u
    assert_allclose(est.gain, g_true, rtol=0.02)
    assert_allclose(est.ratio, g_true, rtol=0.02)


def test_the_ratio_is_not_clipped_at_gain_min(cfg):
    """The map's g stops at gain_min (1); the ratio the leakage schedule reads goes on to 1 / gain_max."""
    est = LoopGainEstimator(cfg.plant, cfg.controller, T)
    c = coefficients(cfg.plant)
    a, xv = math.exp(-T / c.tau), 0.0
    for k in range(2000):
        u = 0.8 * math.sin(2 * math.pi * 1.5 * k * T)
        est.update(0.2 * c.n1 / c.n3 * xv, u, 0.0)
        xv = a * xv + (1.0 - a) * c.ks * u
    assert est.gain == pytest.approx(1.0) and est.ratio == pytest.approx(0.2, rel=0.02)


def test_map_divides_and_saturates(cfg):
    m = LoopGainMap(cfg.plant, cfg.controller, T)
    m.estimator.gain = 4.0
    assert m.command(2.0) == pytest.approx(0.5)
    m.estimator.gain = 0.1
    assert m.command(2.0) == cfg.plant.valve_voltage_limit_V
    assert m.command(-2.0) == -cfg.plant.valve_voltage_limit_V
    assert not LoopGainMap(cfg.plant, _off(cfg).controller, T).active      # off: the identity
    assert LoopGainMap(cfg.plant, _off(cfg).controller, T).command(3.0) == 3.0


def test_a_sample_is_fed_once(cfg):
    m = LoopGainMap(cfg.plant, _on(cfg).controller, T)
    m.observe(5, 100.0, 1.0, 0.0)
    n = m.estimator.samples
    m.observe(5, 100.0, 1.0, 0.0)      # the controller's core sees the observer's sample again
    assert m.estimator.samples == n


def _max_error(cfg, scenario, model_scale, duration_s=4.0):
    mm = apply(cfg, get_scenario(scenario), Mismatch.parse(model_scale))
    return run_closed_loop(mm.cfg, mm.scenario, "adaptive", duration_s=duration_s).metrics["max_abs_error_N"]


def test_a_truth_stronger_than_the_model_needs_the_gain_adaptation(cfg):
    """`paper` with the model's K_c 2.6x the truth's (the truth's loop gain 2.6x the model's): without
    the adaptation the monitor trips at the start and the fallback leaves ~4.7 N; with it 0.35 N
    (0.1 N with the order-2 residual regression of before 2026-12-24 15:00)."""
    ms = "flow_pressure_coeff_m3_per_s_Pa=2.6"
    c = cfg.replace(**{"controller.design_tau_factor": 1.0})   # the adaptation alone (measured 4.72 / 0.35 N;
    # with the design valve time constant 0.52 off gives 1.0 N)
    off = _max_error(_off(c), "paper", ms)
    on = _max_error(c, "paper", ms)
    assert off > 3.0
    assert on < 0.5


def test_nominal_paper_unchanged_by_the_adaptation(cfg):
    base = run_closed_loop(_off(cfg), get_scenario("paper"), "adaptive", duration_s=3.0).metrics["max_abs_error_N"]
    on = run_closed_loop(cfg, get_scenario("paper"), "adaptive", duration_s=3.0).metrics["max_abs_error_N"]
    assert on <= 1.1 * base


def _batch_elements(cfg):
    """Mixed on/off elements of one batch: `paper` with the model's K_c 2.6x (on, off, gain_min 1, the
    setting to ship), K_q 2x (a truth weaker than the model) with no smoothing and the separate
    regressors, and K_c 2.6x with a short memory and a wide prior."""
    from test_batch_loop import _element

    kc = "flow_pressure_coeff_m3_per_s_Pa=2.6"
    # the NN as it was when these were measured (no dead zone, no swing rule): the off element oscillates
    # on the fallback, and its trajectory with the dead zone amplifies the plant's last-bit differences
    # between the batch and the scalar integration (1e-19 m/s in x_c' at 35 ms) to 1.8e-8 N by 45 ms
    was = {"controller__nn_dead_zone_N": 0.0, "controller__oscillation_swing_N": 0.0}
    on = {"controller__gain_adaptation": True, "controller__design_tau_factor": 1.0, **was}
    return [
        _element(cfg, "paper", kc, **on, controller__gain_min=0.05, controller__gain_filter_hz=0.0),
        _element(cfg, "paper", kc, controller__gain_adaptation=False, controller__design_tau_factor=1.0, **was),
        _element(cfg, "paper", kc, **on),     # the defaults: gain_min 1, the 10 Hz filter
        _element(cfg, "paper", "flow_gain_m3_per_s_A=2.0", **on, controller__gain_min=0.05, controller__gain_smoothing_s=0.0,
                 controller__gain_regressors="separate"),
        _element(cfg, "paper", kc, **on, controller__gain_memory_s=0.3, controller__gain_prior=1e3),
    ]


def test_batch_loop_gain_is_each_elements_scalar_estimator_bit_for_bit(cfg):
    """BatchLoop's loop-gain RLS and its voltage map, fed per element the same (force, voltage, x_c')
    as a scalar LoopGainEstimator / LoopGainMap: every state equal, exactly (no tolerance), including
    the covariance's forgetting test both ways, the clip, and a non-finite estimate keeping g."""
    from lepex_ros.core.batch_loop import BatchLoop

    els = _batch_elements(cfg)
    bl = BatchLoop(els)
    B = bl.B
    assert bl.lg_on.tolist() == [True, False, True, True, True]
    models = [design_model(el.scenario.model_params(el.cfg.plant), el.cfg) for el in els]   # as Estimator's
    ests = [LoopGainEstimator(m, el.cfg.controller, T) for m, el in zip(models, els)]
    maps = [LoopGainMap(m, el.cfg.controller, T) for m, el in zip(models, els)]
    rng = np.random.default_rng(11)
    shrunk = grown = 0
    for k in range(2500):
        t = k * T
        u = np.array([0.8 * math.sin(2 * math.pi * (1.0 + 0.3 * i) * t) + 0.2 * math.sin(40.0 * t) for i in range(B)])
        v = 0.01 * np.cos(2 * math.pi * 1.1 * t + np.arange(B))
        force = 300.0 * np.arange(1, B + 1) * u + 42.0 + rng.normal(0.0, 0.5, B)
        if k == 2000:
            force[4] = math.nan          # element 4: theta goes NaN, g is kept (the finite rule)
        before = [sum(e.P[i][i] for i in range(3)) for e in ests]
        bl._loop_gain_update(force, u, v)
        for i, e in enumerate(ests):
            e.update(float(force[i]), float(u[i]), float(v[i]))
            after = e.P[0][0] + e.P[1][1] + e.P[2][2]
            shrunk += after < before[i]
            grown += after > before[i]
            assert bl.lg_gain[i] == (e.gain if bl.lg_on[i] else e.g0) and bl.lg_xvu[i] == e.xvu_A, (k, i)
            assert bl.lg_ratio[i] == (e.ratio if bl.lg_on[i] else e.g0), (k, i)
            # exact (assert_array_equal: no tolerance; NaN equals NaN)
            np.testing.assert_array_equal([th[i] for th in bl.lg_th], e.theta, err_msg=f"sample {k} element {i}")
            np.testing.assert_array_equal([[bl.lg_P[r][c][i] for c in range(3)] for r in range(3)], e.P,
                                          err_msg=f"sample {k} element {i}")
        # the map: v / g saturated, the same floats (elements off: v as it is)
        vv = np.array([(-1) ** k * 3.0 * (k % 7), 1e6, -1e6, math.inf, math.nan][: B])
        for i, mp in enumerate(maps):
            if mp.active:
                mp.estimator.gain = e_gain = ests[i].gain
                assert e_gain == bl.lg_gain[i]
        got = bl._loop_gain_command(vv)
        for i, mp in enumerate(maps):
            want = mp.command(float(vv[i])) if mp.active else vv[i]
            np.testing.assert_array_equal(got[i], want, err_msg=f"sample {k} element {i}")
    assert shrunk > 0 and grown > 0                     # the forgetting both ways
    assert math.isnan(ests[4].theta[0]) and math.isfinite(ests[4].gain)
    assert bl.lg_gain[2] >= 1.0                         # gain_min 1


def test_batch_loop_with_gain_adaptation_equals_the_scalar_loop(cfg):
    """Mixed on/off elements in one batch each equal their own scalar ClosedLoop (test_batch_loop's
    comparison: traces <= 1e-9, metrics equal), and the batch adapts as the scalar does."""
    from lepex_ros.core.batch_loop import BatchLoop, batch_key
    from test_batch_loop import _assert_each_equals_its_scalar_run

    els = _batch_elements(cfg)
    assert not any(unsupported(el) for el in els) and len({batch_key(el) for el in els}) == 1
    got = _assert_each_equals_its_scalar_run(els)
    err = [r.metrics["max_abs_error_N"] for r in got]
    assert err[1] > 3.0 and err[0] < 0.5 and err[2] < 0.5          # off: the fallback's 4.7 N; on: 0.32-0.35 N
    bl = BatchLoop(els)
    bl.run(record=False)
    assert bl.lg_gain[0] > 1.5 and bl.lg_gain[2] > 1.5 and bl.lg_gain[3] < 0.8
    assert bl.lg_gain[1] == 1.0                                     # off: g stays gain_initial (unused)


def test_batch_loop_with_gain_adaptation_robust_kinematic(cfg):
    """The campaign's `robust_kinematic` (angle/position channels, the kinematic filter's x_c') with the
    box's factors, gain adaptation on with gain_min 1 (the setting to ship) and off, in one batch."""
    from test_batch_loop import ROBUST_KINEMATIC, _assert_each_equals_its_scalar_run, _element

    on = {"controller__gain_adaptation": True, "controller__gain_min": 1.0}
    els = [
        _element(cfg, ROBUST_KINEMATIC, "flow_pressure_coeff_m3_per_s_Pa=2.6", None, None, 1.1, sensors__seed=7, **on),
        _element(cfg, ROBUST_KINEMATIC, "flow_pressure_coeff_m3_per_s_Pa=2.6", None, None, 1.1, sensors__seed=7,
                 controller__gain_adaptation=False),
        _element(cfg, ROBUST_KINEMATIC, "bulk_modulus_Pa=1.3,flow_gain_m3_per_s_A=0.8,leakage_m3_per_s_Pa=3.0",
                 "mass_kg=90,coulomb_friction_N=250", None, 1.1, sensors__seed=123, **on),
        _element(cfg, ROBUST_KINEMATIC, "valve_time_constant_s=1.8,valve_gain_A_per_V=0.75", None, None, 1.1,
                 sensors__seed=999, controller__gain_adaptation=True, controller__gain_min=0.05),
    ]
    assert not any(unsupported(el) for el in els)
    _assert_each_equals_its_scalar_run(els)


def test_gain_initial_outside_the_clip_is_refused(cfg):
    from lepex_ros.core.params import ParameterError
    with pytest.raises(ParameterError, match="gain_initial"):
        cfg.replace(**{"controller.gain_initial": 0.5})      # below the default gain_min 1


def test_the_default_map_only_lowers_the_voltage(cfg):
    """gain_min 1 (the default): with the leakage schedule off, a truth weaker than the model (`robust`:
    g ~ 0.31) leaves the loop as without the adaptation, bit for bit; the map's g never goes below 1."""
    robust = get_scenario("robust")
    c = cfg.replace(**{"controller.leakage_schedule": False})
    on = run_closed_loop(c, robust, "adaptive", duration_s=1.5).trace
    off = run_closed_loop(_off(c), robust, "adaptive", duration_s=1.5).trace
    assert np.array_equal(on["u_V"], off["u_V"]) and np.array_equal(on["force_N"], off["force_N"])
