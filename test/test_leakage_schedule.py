"""Leakage rescheduling (core/loop_gain.py LeakageSchedule, DesignBank; the observer's and the law's
``design``/``use_design``; issue 13, the campaign)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from lepex_ros.core.batch_loop import BatchLoop
from lepex_ros.core.closed_loop import ClosedLoop
from lepex_ros.core.controllers import ControlInput
from lepex_ros.core.loop import Estimator, ForceLoop, design_model
from lepex_ros.core.loop_gain import DesignBank, LeakageSchedule, leakage_scaled
from lepex_ros.core.mismatch import Mismatch, apply
from lepex_ros.core.model import coefficients
from lepex_ros.core.params import load_config
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.core.sim import run_closed_loop

T = 1e-3
KC = "flow_pressure_coeff_m3_per_s_Pa"


@pytest.fixture(scope="module")
def cfg():
    return load_config("config/paper_rig.yaml")


def _sched(cfg, **kw):
    c = cfg.replace(**{f"controller.{k}": v for k, v in kw.items()}) if kw else cfg
    return LeakageSchedule(c.controller, T)


def test_the_grid_and_the_wanted_level(cfg):
    s = _sched(cfg)          # floor 0.5, ratio 1.25, up to 16
    assert s.factors[0] == 1.0 and s.factors[-1] <= 16.0 < s.factors[-1] * 1.25
    assert_allclose(np.diff(np.log(s.factors)), math.log(1.25))
    assert s.wanted(0.5) == 0.0 and s.wanted(3.0) == 0.0        # no rescheduling at or above the floor
    assert_allclose(s.wanted(0.5 / 1.25 ** 3), 3.0)             # s = floor / g, in grid steps


def test_the_level_moves_with_hysteresis_not_before_the_start_and_clipped(cfg):
    s = _sched(cfg)          # band 0.5 + 0.3 steps, start 50 samples
    g = lambda steps: 0.5 / 1.25 ** steps        # noqa: E731  the ratio that wants this many steps
    assert not s.update(g(5.0), 10) and s.level == 0              # the estimator's prior: not yet
    assert s.update(g(5.0), 50) and s.level == 5
    assert not s.update(g(5.75), 51) and s.level == 5             # within 0.8 steps: stays
    assert not s.update(g(4.25), 52) and s.level == 5
    assert s.update(g(5.9), 53) and s.level == 6                  # beyond: the nearest level
    assert s.update(0.9, 54) and s.level == 0                     # back above the floor: the model as is
    assert s.update(1e-6, 55) and s.level == len(s.factors) - 1   # clipped at the grid's top
    assert not s.update(math.nan, 56) and s.level == len(s.factors) - 1
    assert s.changes == 4
    s.reset()
    assert s.level == 0 and s.changes == 0


def test_leakage_scaled_moves_n3_and_n4_only(cfg):
    p = cfg.plant
    c, c2 = coefficients(p), coefficients(leakage_scaled(p, 3.0))
    assert_allclose((c2.n3, c2.n4), (3.0 * c.n3, 3.0 * c.n4), rtol=1e-12)
    assert (c2.n1, c2.n2, c2.ks, c2.tau, c2.null_force_N) == (c.n1, c.n2, c.ks, c.tau, c.null_force_N)
    assert leakage_scaled(p, 1.0) is p


def test_design_bank_lazy_equals_precomputed(cfg):
    est = Estimator(cfg.plant, cfg)
    factors = _sched(cfg).factors
    model = design_model(cfg.plant, cfg)        # what Estimator designs on (the design valve time constant)
    lazy = DesignBank(est.observer.design, model, factors)
    pre = DesignBank(est.observer.design, model, factors, precompute=True)
    assert len(pre._cache) == len(factors) and not lazy._cache
    for j in (0, 4, len(factors) - 1):
        assert lazy[j].ld == pre[j].ld and lazy[j].c == pre[j].c
    assert lazy[0].ld == est.observer.ld                           # level 0: the configured model's design


def test_node_cores_precompute_every_design(cfg):
    from lepex_ros.core.components.controller import ControllerComponent
    from lepex_ros.core.components.observer import ObserverComponent

    n = len(_sched(cfg).factors)
    sc = get_scenario("robust")
    assert len(ControllerComponent._new_loop(cfg, sc, "adaptive")._designs._cache) == n
    assert len(ObserverComponent._new_estimator(cfg, sc)._designs._cache) == n
    assert ControllerComponent._new_loop(cfg, sc, "pid")._designs is None     # PID keeps its model


def test_observer_switch_is_bumpless(cfg):
    """RbfObserver.use_design: the next prediction is the same with the new design (the residual state
    took up eq. (1)'s -n3 F + n4 change), to the rounding of the larger terms."""
    est = Estimator(cfg.plant, cfg)
    obs = est.observer
    obs.reset(force_N=150.0, spool_A=2e-3)
    obs.disturbance_N_s = 1234.0
    c0 = obs.c
    f_dot = lambda o: o.c.n1 * o.spool_A - o.c.n3 * o.force_N + o.c.n4 + o.disturbance_N_s   # noqa: E731
    before = f_dot(obs)
    obs.use_design(obs.design(leakage_scaled(cfg.plant, 4.0)))
    assert obs.c.n3 == pytest.approx(4.0 * c0.n3)
    assert f_dot(obs) == pytest.approx(before, abs=1e-9 * abs(c0.n4) * 4)


def test_controller_switch_keeps_the_gains_state(cfg):
    """AdaptiveBackstepping.use_design: the gains in use follow the latched fallback and the hold level."""
    fl = ForceLoop("adaptive", cfg.plant, cfg)
    ctrl = fl.ctrl
    d = ctrl.design(leakage_scaled(cfg.plant, 2.0))
    ctrl.use_design(d)
    assert (ctrl._kf, ctrl._kx) == d.k_nominal and ctrl._volts_per_N == d.volts_per_N
    ctrl.hold_level = 0.5
    ctrl.use_design(d)
    assert_allclose((ctrl._kf, ctrl._kx), np.array(d.k_nominal) + 0.5 * (np.array(d.k_hold) - np.array(d.k_nominal)))
    ctrl.fallback = True
    ctrl.use_design(d)
    assert (ctrl._kf, ctrl._kx) == d.k_fallback
    assert isinstance(fl.inp, ControlInput)


def _max_error(cfg, scenario, model_scale, duration_s=4.0, **sets):
    c = cfg.replace(**{f"controller.{k}": v for k, v in sets.items()}) if sets else cfg
    mm = apply(c, get_scenario(scenario), Mismatch.parse(model_scale))
    return run_closed_loop(mm.cfg, mm.scenario, "adaptive", duration_s=duration_s).metrics["max_abs_error_N"]


def test_a_truth_leakier_than_the_model_needs_the_rescheduling(cfg):
    """`robust_kinematic` with the model's K_c at 0.25 x robust's 0.5 (the truth's loop gain ~0.11x the
    model's, its force pole ~8x faster), the design valve time constant at 1 (the rescheduling alone):
    17.41 N without, 0.67 N with (4 s runs). With the default design tau 0.52 both are small (1.67 N off)."""
    ms = f"{KC}=0.25"
    off = _max_error(cfg, "robust_kinematic", ms, leakage_schedule=False, design_tau_factor=1.0)
    on = _max_error(cfg, "robust_kinematic", ms, design_tau_factor=1.0)
    assert off > 5.0
    assert on < 1.5


def test_the_cores_switch_at_the_same_sample_and_stay(cfg):
    """The observer's and the controller's cores each run the schedule on their own estimate: the same
    level at every sample; on `paper` with the model's K_c 0.1x it steps up to level 7 (measured: the
    last step at 0.55 s, the ratio then 0.11 -> 0.101 at 2 s) and stays."""
    mm = apply(cfg, get_scenario("paper"), Mismatch.parse(f"{KC}=0.1"))
    cl = ClosedLoop(mm.cfg, mm.scenario, "adaptive", None)
    cl.driver.enable()
    levels = []
    for m, *_ in cl.run(2001):
        a, b = cl.estimator.loop_gain.leakage_level, cl.loop.loop_gain.leakage_level
        assert a == b == cl.estimator._level == cl.loop._level, m.sample
        levels.append(a)
    levels = np.array(levels)
    assert levels[-1] >= 7                       # s = 0.5 / 0.1 = 5: 1.25^7 = 4.8
    assert np.all(levels[700:] == levels[-1])    # no chatter once learnt
    assert np.all(np.diff(levels) >= 0)          # the estimate falls from the prior g = 1: up only


def _lossy_run(cfg, carried: bool):
    """`paper` with the model's K_c 0.1x, 3 s, the controller's core missing 10 % of the samples in its
    loop-gain estimator (a late or dropped pair on the node stack); ``carried`` False: the estimate
    carries no level (a bag from before it did), so the controller follows its own schedule."""
    mm = apply(cfg, get_scenario("paper"), Mismatch.parse(f"{KC}=0.1"))
    cl = ClosedLoop(mm.cfg, mm.scenario, "adaptive", None)
    cl.driver.enable()
    lg, loop = cl.loop.loop_gain, cl.loop
    fed, compute = lg.observe, loop.compute
    rng = np.random.default_rng(1)

    def lossy(sample, *args):
        return lg.estimator.gain if rng.random() < 0.1 else fed(sample, *args)

    def legacy(m, e, ref):
        e.leakage_level = -1
        return compute(m, e, ref)

    lg.observe = lossy
    if not carried:
        loop.compute = legacy
    apart, err = [], []
    for m, e, r, *_ in cl.run(3001):
        apart.append(cl.estimator._level - loop._level)
        err.append(m.true_force_N - r[0])
    return np.array(apart), float(np.abs(err[1000:]).max()), loop._level


def test_the_controller_follows_the_level_its_estimate_carries(cfg):
    """Each core feeds its own loop-gain estimator, and a controller that misses samples lags the
    observer's schedule. Measured with 10 % missed: following its own schedule, the controller's level
    differs from the observer's on 168 samples (during the climb to level 7, up to 0.63 s) and the
    double-shifted residual states cost 4.53 N over t >= 1 s against 0.29 N (without the NN's delay
    compensation, as found; with it 0.49 N against 0.29 N: the NN no longer rings on the kicks); following
    the level the estimate carries, the levels never differ and the error is that of the loss-free run."""
    apart, err, level = _lossy_run(cfg, carried=True)
    assert not apart.any() and level >= 7
    own_apart, own_err, own_level = _lossy_run(cfg, carried=False)
    assert np.count_nonzero(own_apart) > 50 and own_level == level
    mm = apply(cfg, get_scenario("paper"), Mismatch.parse(f"{KC}=0.1"))
    clean = run_closed_loop(mm.cfg, mm.scenario, "adaptive", duration_s=3.0).metrics["max_abs_error_N"]
    assert err == pytest.approx(clean, rel=1e-9)
    assert own_err > 1.5 * err
    plain = cfg.replace(**{"controller.nn_delay_compensation": False})
    assert _lossy_run(plain, carried=False)[1] > 5 * _lossy_run(plain, carried=True)[1]


def test_a_level_outside_the_grid_is_refused(cfg):
    """The controller's core refuses an estimate's level its grid does not have (the node's input check
    rejects it first: test_codecs); the level it uses stays."""
    mm = apply(cfg, get_scenario("paper"), Mismatch.parse(f"{KC}=0.1"))
    cl = ClosedLoop(mm.cfg, mm.scenario, "adaptive", None)
    cl.driver.enable()
    compute = cl.loop.compute
    n = len(cl.loop._designs.factors)

    def bad(m, e, ref):
        e.leakage_level = n
        return compute(m, e, ref)

    cl.loop.compute = bad
    with pytest.raises(ValueError, match=f"estimate leakage level {n}: this controller's leakage schedule has {n} levels"):
        for _ in cl.run(100):
            pass
    assert cl.loop._level == 0


def test_reset_restores_the_configured_designs(cfg):
    mm = apply(cfg, get_scenario("paper"), Mismatch.parse(f"{KC}=0.1"))
    model = mm.scenario.model_params(mm.cfg.plant)
    cl = ClosedLoop(mm.cfg, mm.scenario, "adaptive", None)
    cl.driver.enable()
    for _ in cl.run(600):
        pass
    assert cl.loop._level > 0 and cl.estimator._level > 0
    cl.loop.reset()
    cl.estimator.reset()
    base = coefficients(model)
    assert cl.loop.ctrl.c.n3 == base.n3 and cl.estimator.observer.c.n3 == base.n3
    assert cl.loop.loop_gain.leakage_level == 0


def _levels_of_scalar_runs(els):
    out = []
    for el in els:
        cl = ClosedLoop(el.cfg, el.scenario, "adaptive", el.reference)
        cl.driver.enable()
        for _ in cl.run(round(el.duration_s / T) + 1):
            pass
        out.append(cl.loop.loop_gain.leakage_level)
    return out


def test_batch_loop_reschedules_as_the_scalar_loop(cfg):
    """Elements that reschedule (weak truths, another grid) and ones with the schedule off or a strong
    truth, in one batch per plant: each equals its scalar ClosedLoop and the levels agree."""
    from test_batch_loop import ROBUST_KINEMATIC, _assert_each_equals_its_scalar_run, _element

    groups = [
        [_element(cfg, "paper", f"{KC}=0.1", duration_s=1.2),
         _element(cfg, "paper", f"{KC}=0.1", duration_s=1.2, controller__leakage_schedule=False),
         _element(cfg, "paper", f"{KC}=0.3,flow_gain_m3_per_s_A=1.4", duration_s=1.2, controller__leakage_grid_ratio=1.1)],
        [_element(cfg, ROBUST_KINEMATIC, f"{KC}=0.25,bulk_modulus_Pa=1.3", "mass_kg=90,coulomb_friction_N=250",
                  None, 1.2, sensors__seed=5),
         _element(cfg, ROBUST_KINEMATIC, f"{KC}=3.0", None, None, 1.2, sensors__seed=9)],    # strong: the map
    ]
    for els, want in zip(groups, ([True, False, True], [True, False])):
        _assert_each_equals_its_scalar_run(els)
        bl = BatchLoop(els)
        bl.run(record=False)
        levels = _levels_of_scalar_runs(els)
        assert bl.lk_level.tolist() == levels
        assert [lv > 0 for lv in levels] == want
        bl.reset_state()       # back to the configured designs
        base = coefficients(els[0].scenario.model_params(els[0].cfg.plant))
        assert bl.lk_level.tolist() == [0] * len(els) and bl.c_n3[0] == base.n3 and bl.o_n3[0] == base.n3
