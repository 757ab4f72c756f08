"""Issue 13 items 4 and 6: the observer NN learning the lumped residual, and the noise-aware gain.

Everything is judged in samples (states, weights, errors), never in wall-clock time. Runs are short
(2-3 s of the closed loop, ~0.5 s each).
"""
import dataclasses
import functools
import math

import numpy as np
import pytest

from lepex_ros.core.closed_loop import ClosedLoop
from lepex_ros.core.discrete import linear_step
from lepex_ros.core.model import coefficients
from lepex_ros.core.observer import RbfObserver, discrete_gain, force_noise_std_N, kalman_gain
from lepex_ros.core.params import ObserverParams, load_config
from lepex_ros.core.references import make_reference
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.core.sim import run_closed_loop

# residual learning lives in the observer NN's force row: the NN on (off by default since 2026-12-24)
LEARN = {"observer.residual_learning_rate": 100.0, "observer.residual_dead_zone_N_s": 100.0,
         "observer.nn_output_scale": 1e-3}


@pytest.fixture(autouse=True)
def _repo_cwd(repo_root, monkeypatch):
    monkeypatch.chdir(repo_root)


def _cfg(**flat):
    cfg = load_config("config/paper_rig.yaml")
    return cfg.replace(**flat) if flat else cfg


def _trace_residual(cfg, scenario: str, n: int):
    """(t_s, disturbance state N/s, total force residual N/s) per sample, and the final observer."""
    cl = ClosedLoop(cfg, get_scenario(scenario), "adaptive")
    rows = []
    for tick in cl.run(n):
        obs = cl.estimator.observer
        rows.append((tick.measurement.time_s, obs.disturbance_N_s, obs.nn_rate[0]))
    return np.array(rows), cl.estimator.observer


# ----------------------------------------------------------------- item 4: the NN learns the residual

@functools.lru_cache(maxsize=None)
def _robust_residuals(learn: bool):
    return _trace_residual(_cfg(**(LEARN if learn else {})), "robust", 2001)


def test_nn_weights_move_and_take_over_the_residual_on_a_mismatched_plant():
    """`robust` (two-chamber truth, model beta 0.8, Kq 1.15, tau 1.2, leakage 0.5): the disturbance
    state carries ~4e5 N/s rms of residual; with learning the NN's force row takes most of it over
    (the total residual the controller sees stays the same size): measured over [1.5, 2) s,
    d rms 3.6e5 -> 3.4e4 N/s, total residual rms 3.64e5 vs 3.65e5 N/s."""
    off, obs_off = _robust_residuals(False)
    on, obs_on = _robust_residuals(True)
    assert not obs_off.learn and obs_on.learn
    w = on[:, 0] >= 1.5
    assert float(np.linalg.norm(obs_on.W[0])) > 0.1          # started at 0
    d_off, d_on = np.std(off[w, 1]), np.std(on[w, 1])
    assert d_on < 0.2 * d_off
    # the NN output (total - d) explains the residual the state carried without learning
    assert abs(np.std(on[w, 2]) - np.std(off[w, 2])) < 0.05 * np.std(off[w, 2])


def test_transfer_is_bumpless_and_the_dead_zone_moves_no_weight():
    cfg = _cfg(**LEARN)
    model = cfg.plant
    a, b = (RbfObserver(model, cfg.observer, cfg.loop.sample_period_s) for _ in range(2))
    for obs in (a, b):
        obs.reset(force_N=100.0, spool_A=1e-3)
        obs.start_at_rest(0.5, 0.0)
        assert np.all(obs.W[0] == 0.0)
    b.learn = False
    # a measurement the model did not predict: the residual state moves, and part of it into the NN
    for obs in (a, b):
        obs.update(103.0, 0.5, 0.0, 0.0)
    assert a._taken != 0.0 and np.any(a.W[0] != 0.0)
    # bumpless: the same estimate as without the transfer, and what the NN took is off the state
    assert a.force_N == b.force_N and a.spool_A == b.spool_A
    assert a.disturbance_N_s == pytest.approx(b.disturbance_N_s - a._taken, rel=1e-12)
    # the reported residual is the NN at the corrected state plus the state
    nf_now, _ = a.nn_term(a.force_N, a.spool_A, 0.5)
    assert a.nn_rate[0] == pytest.approx(nf_now + a.disturbance_N_s, rel=1e-12)
    # the dead zone: a residual state within it moves no weight (here all of robust's, a dead zone of 1e9 N/s)
    _, frozen = _trace_residual(_cfg(**{**LEARN, "observer.residual_dead_zone_N_s": 1e9}), "robust", 301)
    assert frozen.learn and np.all(frozen.W[0] == 0.0)


def test_nn_output_scale_zero_switches_the_learning_off_too():
    """The campaign's observer_nn_off ablation (nn_output_scale = 0) must switch this row off as well."""
    cfg = _cfg(**{**LEARN, "observer.nn_output_scale": 0.0})
    obs = RbfObserver(cfg.plant, cfg.observer, cfg.loop.sample_period_s)
    assert not obs.learn


@pytest.mark.xfail(strict=True, reason="measured: the learnt residual does not improve tracking; robust 10 s "
                   "max |error| 0.753 N without, 0.840 N with NLMS at 100 1/s, 1.33-1.35 N with RLS; "
                   "docs/results.md, 'Observer: residual learning and noise-aware gain'")
def test_learning_earns_its_place_on_robust():
    n = 3001
    off = run_closed_loop(_cfg(), get_scenario("robust"), "adaptive", duration_s=(n - 1) * 1e-3).metrics
    on = run_closed_loop(_cfg(**LEARN), get_scenario("robust"), "adaptive", duration_s=(n - 1) * 1e-3).metrics
    assert on["max_abs_error_N"] < 0.9 * off["max_abs_error_N"]


# ----------------------------------------------------------------- item 6: the noise-aware gain

def test_force_noise_std_of_the_robust_sensors():
    cfg = _cfg()
    sp = get_scenario("robust").sensor_params(cfg)
    assert force_noise_std_N(cfg.plant, sp) == pytest.approx(0.16641, rel=1e-4)
    assert force_noise_std_N(cfg.plant, cfg.sensors) == 0.0     # paper: exact F_L


def test_zero_noise_keeps_the_pole_placement_gain_exactly():
    """measurement_noise_std_N = 0 (the default, `paper`): the configured poles, bit for bit."""
    cfg = _cfg()
    obs = RbfObserver(cfg.plant, cfg.observer, cfg.loop.sample_period_s)
    phi = np.zeros((3, 3))
    phi[:2, :2], phi[:2, 2], phi[2, 2] = obs.lin.phi, obs.lin.gd0, 1.0
    T = cfg.loop.sample_period_s
    op = cfg.observer
    zp = [math.exp(-p * T) for p in (op.pole_fast_rad_s, op.pole_slow_rad_s, op.disturbance_pole_rad_s)]
    assert list(obs.ld[:3]) == discrete_gain(phi, zp).tolist()


def test_kalman_gain_is_the_steady_state_of_the_riccati_recursion():
    """The DARE gain equals the limit of the plain Kalman recursion, and (I - L C) Phi is stable."""
    model = get_scenario("robust").model_params(_cfg().plant)
    lin = linear_step(coefficients(model), 1e-3)
    phi = np.zeros((3, 3))
    phi[:2, :2], phi[:2, 2], phi[2, 2] = lin.phi, lin.gd0, 1.0
    q, r = np.array([0.0, 0.0, 3e3**2 * 1e-3]), 0.1664**2
    L = kalman_gain(phi, q, r)
    P = np.eye(3) * 1e3
    C = np.array([1.0, 0.0, 0.0])
    for _ in range(20000):
        K = P @ C / (C @ P @ C + r)
        P = phi @ (P - np.outer(K, C @ P)) @ phi.T + np.diag(q)
    np.testing.assert_allclose(L, P @ C / (C @ P @ C + r), rtol=1e-6, atol=1e-12)
    assert np.all(np.abs(np.linalg.eigvals((np.eye(3) - np.outer(L, C)) @ phi)) < 1.0)
    assert 0.0 < L[0] < 0.9          # the estimate trusts the model's prediction, not the noisy sample


def _hold_rms(controller: str, **flat) -> float:
    """rms |F_L - r| over t >= 1 s of a 120 N step at 0.3 s held to 3 s on `robust` (420 Pa, 16 bit)."""
    ref = make_reference("step", amplitude_N=120.0, time_s=0.3)
    tr = run_closed_loop(_cfg(**flat), get_scenario("robust"), controller, duration_s=3.0, reference=ref).trace
    w = tr["t_s"] >= 1.0
    return float(np.sqrt(np.mean((tr["force_N"][w] - tr["ref_N"][w]) ** 2)))


QUIET = {"observer.measurement_noise_std_N": 0.1664, "observer.disturbance_walk": 1e4}


HOLD_OFF = {"controller.hold_detect_s": 0.0}   # the law's quiet hold (issue 13 item 6) off


def test_noise_aware_gain_makes_the_hold_quieter_without_the_quiet_hold():
    """Measured (3 s, this test, the law's quiet hold off): default gain 0.108 N, Kalman gain for the
    robust sensors' 0.1664 N with a residual walk of 1e4 N/s/sqrt(s) 0.058 N; PID 0.0348 N. The
    quieter gain costs tracking on robust (10 s max |error| 0.753 -> 2.03 N): not the default. With
    the quiet hold on (the default since 2026-12-19) the Kalman gain adds nothing: 0.0250 vs 0.0245 N
    (docs/results.md, "Quiet hold and residual anticipation"). Since the design valve time constant
    (0.52x, 2026-12-24): default gain 0.0989 N, Kalman gain 0.0769 N (quiet hold off)."""
    assert _hold_rms("adaptive", **QUIET, **HOLD_OFF) < 0.85 * _hold_rms("adaptive", **HOLD_OFF)


def test_default_adaptive_holds_a_step_no_noisier_than_pid():
    """Issue 13 item 6. A strict xfail until the quiet hold of the law (not the observer's gain):
    0.108 N vs PID 0.0348 N before, 0.0245 N since (3 s, this test); 0.0311 N since the design valve
    time constant (0.52x) with the hold poles 3000 / 300 rad/s (2000 / 200: 0.0388 N)."""
    assert _hold_rms("adaptive") <= _hold_rms("pid")
