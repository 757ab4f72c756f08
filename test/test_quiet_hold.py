"""Quiet hold and residual anticipation of the sampled law (issue 13, item 6 and the `robust` target).

Unit tests step the law sample by sample (states, not time); the closed-loop regressions run 3 s
(the held step) or 10 s (`robust`) through core.sim.run_closed_loop, ~1-3 s wall each.
"""
import functools
import math
from pathlib import Path

import numpy as np
import pytest

from lepex_ros.core.components.controller import ControllerComponent
from lepex_ros.core.controllers import AdaptiveBackstepping, ControlInput, _ResidualRegression
from lepex_ros.core.params import ParameterError, load_config
from lepex_ros.core.references import make_reference
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.core.sim import run_closed_loop
from lepex_ros.nodes.force_controller import SAFETY_SPECS

T = 1e-3
RIG = Path(__file__).resolve().parent.parent / "config" / "paper_rig.yaml"


@pytest.fixture
def cfg(repo_root):
    return load_config(repo_root / "config" / "paper_rig.yaml")


@functools.lru_cache(maxsize=None)
def _held(controller: str, scenario: str = "robust", **over) -> float:
    """rms |F_L - r| over t >= 1 s of a 120 N step at 0.3 s, held (3 s run)."""
    cfg = load_config(RIG)
    if over:
        cfg = cfg.replace(**{k.replace("__", "."): v for k, v in over.items()})
    r = run_closed_loop(cfg, get_scenario(scenario), controller, duration_s=3.0,
                        reference=make_reference("step", amplitude_N=120.0, time_s=0.3))
    t, e = r.trace["t_s"], r.trace["force_N"] - r.trace["ref_N"]
    return float(np.sqrt(np.mean(e[t >= 1.0] ** 2)))


def _law(cfg, **over):
    cf = cfg.replace(**over) if over else cfg
    law = AdaptiveBackstepping(cf.plant, cf.controller, T)
    return law, ControlInput()


def _feed(law, inp, n, ref_rate=0.0, velocity=0.0):
    for k in range(n):
        inp.time_s = k * T
        inp.ref_rate_N_s = ref_rate
        inp.cylinder_velocity_m_s = velocity
        law.compute(inp)


# ----------------------------------------------------------------------------------------- quiet hold

def test_hold_is_entered_after_the_detect_time_and_blended(cfg):
    law, inp = _law(cfg)
    n_detect = round(cfg.controller.hold_detect_s / T)
    _feed(law, inp, n_detect - 1)
    assert law.hold_level == 0.0 and not law.holding
    _feed(law, inp, 2)
    assert 0.0 < law.hold_level < 1.0                       # blending in over hold_blend_s
    _feed(law, inp, round(cfg.controller.hold_blend_s / T) + 1)
    assert law.hold_level == 1.0
    assert (law._kf, law._kx) == pytest.approx(law._k_hold)
    assert law._a_res == pytest.approx(law._a_res_hold)
    # the hold design places the sampled loop's error poles at exp(-hold_pole * T)
    k = np.array(law._k_hold)
    poles = np.sort(np.linalg.eigvals(law.lin.phi - np.outer(law.lin.gu, k)).real)
    want = np.sort(np.exp(-np.array([cfg.controller.hold_pole_fast_rad_s, cfg.controller.hold_pole_slow_rad_s]) * T))
    assert poles == pytest.approx(want, abs=1e-9)


def test_hold_is_left_at_once_when_the_reference_moves(cfg):
    law, inp = _law(cfg)
    _feed(law, inp, 200)
    assert law.hold_level == 1.0
    _feed(law, inp, 1, ref_rate=50.0)     # 50 N/s x 50 ms = 2.5 N > hold_band_N: not still
    assert law.hold_level == 0.0
    assert (law._kf, law._kx) == pytest.approx(law._k_nominal)
    assert law._a_res == pytest.approx(law._a_res_nominal)


def test_hold_needs_the_joint_still_too(cfg):
    law, inp = _law(cfg)
    _feed(law, inp, 200, velocity=2.0 * cfg.controller.hold_velocity_m_s)
    assert law.hold_level == 0.0
    _feed(law, inp, 200, velocity=0.5 * cfg.controller.hold_velocity_m_s)
    assert law.hold_level == 1.0


def test_hold_off_and_never_on_the_fallback(cfg):
    law, inp = _law(cfg, **{"controller.hold_detect_s": 0.0})
    _feed(law, inp, 200)
    assert law.hold_level == 0.0
    law, inp = _law(cfg)
    law.fallback = True
    law._kf, law._kx = law._k_fallback
    _feed(law, inp, 200)
    assert law.hold_level == 0.0 and (law._kf, law._kx) == pytest.approx(law._k_fallback)


def test_adaptation_uses_the_hold_gain_while_holding(cfg):
    """Eq. (20) with Gamma = hold_adaptation_gain on a hold: the same error moves W that much less."""
    steps = {}
    for gain in (cfg.controller.hold_adaptation_gain, 0.0):
        law, inp = _law(cfg, **{"controller.hold_adaptation_gain": gain})
        _feed(law, inp, 200)
        assert law.hold_level == 1.0
        w0 = law.nn.W.copy()
        inp.force_N = 0.5            # a 0.5 N error, within the band: still a hold
        law.compute(inp)
        steps[gain] = float(np.linalg.norm(law.nn.W - w0))
    assert steps[0.0] == 0.0
    assert steps[cfg.controller.hold_adaptation_gain] > 0.0


def test_restart_out_of_a_hold_restores_the_tracking_gains(cfg):
    law, inp = _law(cfg)
    _feed(law, inp, 200)
    assert law.hold_level == 1.0
    law.reset(keep_weights=True)          # the restart after a safe hold keeps the weights
    assert law.hold_level == 0.0 and (law._kf, law._kx) == pytest.approx(law._k_nominal)


def test_component_reports_the_hold_level(cfg):
    comp = ControllerComponent()
    comp.configure(cfg, get_scenario("paper"), "adaptive", {s.key: s.default for s in SAFETY_SPECS})
    assert comp.status()[2]["quiet_hold_level"] == "0"
    _feed(comp.loop.ctrl, ControlInput(), 200)
    assert comp.status()[2]["quiet_hold_level"] == "1"


def test_hold_pole_order_is_validated(cfg):
    with pytest.raises(ParameterError, match="hold_pole_slow_rad_s"):
        cfg.replace(**{"controller.hold_pole_fast_rad_s": 100.0, "controller.hold_pole_slow_rad_s": 200.0})
    with pytest.raises(ParameterError, match="hold_detect_s"):
        cfg.replace(**{"controller.hold_detect_s": -1.0})


def test_step_held_is_no_noisier_than_pid():
    """Issue 13 item 6. Measured (3 s, rms over t >= 1 s): adaptive 0.0245 N, PID 0.0348 N; without the
    quiet hold (hold_detect_s 0) 0.1085 N."""
    adaptive, pid = _held("adaptive"), _held("pid")
    assert adaptive <= pid
    assert _held("adaptive", controller__hold_detect_s=0.0) > 2.0 * pid     # the hold does the work


# --------------------------------------------------------------------------------- residual anticipation

@pytest.mark.parametrize("order", [1, 2])
def test_regression_learns_a_function_of_the_reference(cfg, order):
    """Order 2 (features up to r^2, r r', r'^2) a quadratic residual, order 1 (the default) a linear one."""
    reg = _ResidualRegression(cfg.replace(**{"controller.residual_regression_order": order}).controller, 3000.0, T)
    t = np.arange(0.0, 4.0, T)
    r, dr = 200.0 * np.sin(3 * np.pi * t), 600.0 * np.pi * np.cos(3 * np.pi * t)
    truth = 6e5 + 800.0 * r - 20.0 * dr + (0.5 * r * r if order == 2 else 0.0)
    rng = np.random.default_rng(0)
    for k in range(t.size):
        reg.update(r[k], dr[k], truth[k] + rng.normal(0.0, 1e3))
    err = [reg(r[k], dr[k]) - truth[k] for k in range(t.size - 500, t.size)]
    assert np.max(np.abs(err)) < 0.01 * np.ptp(truth)


def test_regression_interpolates_only(cfg):
    """Learnt on a hold, the fit is the same constant at a step's rise: no anticipation from it."""
    reg = _ResidualRegression(cfg.controller, 3000.0, T)
    for _ in range(200):
        reg.update(100.0, 0.0, 5e5)        # a 100 N hold: 1, r and r^2 all learn part of it
    assert reg(100.0, 0.0) == pytest.approx(5e5, rel=1e-3)
    assert reg(220.0, 9000.0) == reg(0.0, -300.0) == reg(100.0, 0.0)


def test_regression_covariance_does_not_wind_up_on_a_hold(cfg):
    reg = _ResidualRegression(cfg.controller, 3000.0, T)
    for _ in range(20000):          # 20 s on a hold: phi constant, 5 of 6 directions unexcited
        reg.update(100.0, 0.0, 5e5)
    assert np.trace(reg.P) <= reg._trace_max / reg.lam * (1.0 + 1e-9)   # one forgetting step past the bound at most
    assert np.all(np.isfinite(reg.P))


def test_regression_does_not_learn_a_transient(cfg):
    law, inp = _law(cfg)
    inp.nn_force_rate_N_s = 5e5
    inp.force_N = 10.0 * cfg.controller.residual_regression_gate_N     # a large error: not learnt
    _feed(law, inp, 10)
    assert not np.any(law.regression.theta)
    inp.force_N = 0.0
    _feed(law, inp, 10)
    assert law.regression.theta[0] > 0.0


def test_regression_off_and_dropped_on_the_fallback(cfg):
    law, _ = _law(cfg, **{"controller.residual_regression_memory_s": 0.0})
    assert law.regression is None
    law, inp = _law(cfg)
    law.fallback = True
    inp.nn_force_rate_N_s = 5e5
    _feed(law, inp, 10)
    assert not np.any(law.regression.theta)


@functools.lru_cache(maxsize=None)
def _robust(**over) -> float:
    cfg = load_config(RIG)
    if over:
        cfg = cfg.replace(**{k.replace("__", "."): v for k, v in over.items()})
    return run_closed_loop(cfg, get_scenario("robust"), "adaptive", duration_s=10.0).metrics["max_abs_error_N"]


def test_anticipation_earns_its_place_on_robust():
    """Measured (10 s, max over t >= 1 s): 0.408 N with, 0.7528 N without (residual_regression_memory_s 0);
    since the leakage rescheduling, the order-1 regression and the design valve time constant
    (2026-12-24): 0.587 N with, 0.690 N without (the robust target 0.6 N met only with it)."""
    on, off = _robust(), _robust(controller__residual_regression_memory_s=0.0)
    assert on <= 0.6 < off
    assert math.isfinite(on)
