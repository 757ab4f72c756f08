"""Tests for lepex_ros.core.controllers: pole placement, the NN sigma-modification, SIMC gains,
equilibrium, saturation and the mode-name factory.

Paper rig (config/paper_rig.yaml): n1 = 7.3855145e8 N/(s A), n3 = 3035.517 1/s,
n4 = 959982.25 N/s, k_s = 1.54e-3 A/V, tau = 3.5e-3 s, T = 1 ms, u limit 10 V;
Gamma = 100 1/s, sigma = 0.02, K1 = 585, K2 = 24.
"""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from lepex_ros.core.controllers import (AdaptiveBackstepping, ControlInput, LiteralBackstepping,
                                        PidFeedforward, _NnCompensator, make_controller,
                                        state_feedback_gain)
from lepex_ros.core.discrete import linear_step
from lepex_ros.core.model import holding_spool_A

T = 1e-3


def _controllers(cf):
    return [AdaptiveBackstepping(cf.plant, cf.controller, T),
            LiteralBackstepping(cf.plant, cf.controller, T),
            PidFeedforward(cf.plant, cf.pid, T)]


# ----------------------------------------------------------------- state feedback
@pytest.mark.parametrize("poles", [
    (math.exp(-4000 * T), math.exp(-600 * T)),   # 0.0183156, 0.5488116 (the default design)
    (0.9, 0.2),
    (0.3 + 0.1j, 0.3 - 0.1j),
])
def test_state_feedback_gain_places_poles(c, poles):
    lin = linear_step(c, T)
    k = np.real_if_close(state_feedback_gain(lin.phi, lin.gu, poles))
    closed = lin.phi - np.outer(lin.gu, k)
    want = np.real(np.poly(poles))
    assert_allclose(np.poly(closed), want, atol=1e-9)
    assert_allclose(np.sort_complex(np.linalg.eigvals(closed)), np.sort_complex(np.asarray(poles, dtype=complex)),
                    atol=1e-7)


def test_adaptive_feedback_poles(cfg, c):
    ctrl = AdaptiveBackstepping(cfg.plant, cfg.controller, T)
    assert_allclose(ctrl.error_poles_z, (math.exp(-4.0), math.exp(-0.6)), rtol=1e-12)
    lin = linear_step(c, T)
    closed = lin.phi - np.outer(lin.gu, [ctrl._kf, ctrl._kx])
    assert_allclose(np.poly(closed), np.poly(ctrl.error_poles_z), atol=1e-9)
    # with both feedback poles 0: the error poles of eq. (15), eig([[-K1, 1], [-1, -K2]]):
    # lambda = (-609 +- sqrt(609^2 - 4 (585 * 24 + 1)))/2 = (-609 +- sqrt(314717))/2
    #        = -24.00178, -584.99822 1/s
    cf = cfg.replace(**{"controller.feedback_pole_fast_rad_s": 0.0, "controller.feedback_pole_slow_rad_s": 0.0})
    ctrl0 = AdaptiveBackstepping(cf.plant, cf.controller, T)
    lam = sorted(math.log(z) / T for z in ctrl0.error_poles_z)
    assert_allclose(lam, [(-609 - math.sqrt(314717)) / 2, (-609 + math.sqrt(314717)) / 2], rtol=1e-9)
    assert_allclose(lam, [-584.99822, -24.00178], rtol=1e-6)


def test_adaptive_paper_poles_complex_pair(cfg, c):
    # K1 = K2 = 24: eig([[-24, 1], [-1, -24]]) = -24 +- 1j 1/s, so the sampled error poles should be
    # exp((-24 +- 1j) T) = 0.97628522 +- 0.00097629j, characteristic polynomial
    # z^2 - 2 e^{-0.024} cos(0.001) z + e^{-0.048} = z^2 - 1.95257044 z + 0.95313379.
    # The code places z^2 - 1.95257142 z + 0.95313379 (double pole e^{-0.024} = 0.97628571);
    # the z^1 coefficient is off by 9.8e-7.
    cf = cfg.replace(**{"controller.feedback_pole_fast_rad_s": 0.0, "controller.feedback_pole_slow_rad_s": 0.0,
                        "controller.K1": 24.0, "controller.K2": 24.0})
    ctrl = AdaptiveBackstepping(cf.plant, cf.controller, T)
    lin = linear_step(c, T)
    closed = lin.phi - np.outer(lin.gu, [ctrl._kf, ctrl._kx])
    want = np.exp(np.array([-24.0 + 1.0j, -24.0 - 1.0j]) * T)
    assert_allclose(np.poly(closed), np.real(np.poly(want)), atol=1e-9)


# ----------------------------------------------------------------- NN sigma-modification
def _nn(cfg, c, **over):
    cf = cfg.replace(**{"controller.nn_enabled": True, **over})
    nn = _NnCompensator(cf.controller, c.ks * cf.plant.valve_voltage_limit_V, T)
    nn.reset()
    return nn, cf.controller


def test_nn_disabled_is_inert(cfg, c):
    cp = cfg.replace(**{"controller.nn_enabled": False, "controller.weight_init_max": 0.2}).controller
    nn = _NnCompensator(cp, c.ks * 10.0, T)
    nn.reset()
    w0 = nn.W.copy()
    assert nn.output(1e-3, 100.0) == 0.0
    nn.adapt(5.0)
    assert_allclose(nn.W, w0, rtol=0, atol=0)


def test_nn_sigma_modification_constant_error_fixed_point(cfg, c):
    # eq. (20) itself: the projection (test_safe_adaptation.py) off, its fixed point is beyond the ball
    nn, cp = _nn(cfg, c, **{"controller.nn_weight_radius_V": 0.0})
    rng_w0 = np.random.default_rng(cp.seed).uniform(0.0, cp.weight_init_max, cp.neurons)
    assert_allclose(nn.W, rng_w0, rtol=0, atol=0)      # W0 ~ U[0, 0.2], seeded
    nn.output(4e-3, 1500.0)          # sets the activations S that adapt() uses
    s = nn.basis.out.copy()
    e = 0.37   # V
    g, sig = cp.adaptation_gain, cp.sigma
    # continuous law W' = -Gamma (S e + sigma W): fixed point W* = -S e / sigma, ||W*|| = ||S|| |e| / sigma
    w_cont = -s * e / sig
    # the per-sample update is W <- (W - Gamma T e S) q, q = exp(-Gamma sigma T) = exp(-0.002):
    # W_k = W_d + q^k (W0 - W_d), W_d = -Gamma T q/(1 - q) e S = -(S e/sigma) x/(e^x - 1), x = 0.002,
    # i.e. 0.99900033 of the continuous fixed point
    q = math.exp(-g * sig * T)
    w_disc = -g * T * q / (1.0 - q) * e * s
    assert_allclose(g * T * q / (1.0 - q) * sig, 0.99900033333, rtol=1e-9)
    w0 = nn.W.copy()
    n = 15000
    for _ in range(n):
        nn.adapt(e)
    # exact discrete trajectory
    assert_allclose(nn.W, w_disc + q**n * (w0 - w_disc), rtol=1e-9, atol=1e-12)
    # q^15000 = exp(-30) ~ 1e-13: converged to the fixed point
    assert_allclose(nn.W, w_disc, rtol=1e-9, atol=1e-10)
    # and to the analytic continuous bound within the O(Gamma sigma T / 2) = 1e-3 sampling bias
    assert_allclose(nn.weight_norm(), np.linalg.norm(s) * abs(e) / sig, rtol=1.5e-3)
    assert_allclose(nn.W, w_cont, rtol=1.5e-3, atol=1e-9)
    assert nn.weight_norm() < np.linalg.norm(s) * abs(e) / sig


def test_nn_sigma_modification_bounded_for_random_errors(cfg, c):
    nn, cp = _nn(cfg, c, **{"controller.nn_weight_radius_V": 0.0})   # eq. (20)'s own bound, no projection
    w0_norm = nn.weight_norm()
    rng = np.random.default_rng(2024)
    e_max = 2.0   # V
    s_max = 0.0
    peak = 0.0
    for _ in range(20000):
        # activations move as in the loop: random (x_v_hat, alpha_1) inside the grid box
        nn.output(rng.uniform(-0.0154, 0.0154), rng.uniform(-4000.0, 4000.0))
        s_max = max(s_max, float(np.linalg.norm(nn.basis.out)))
        nn.adapt(rng.uniform(-e_max, e_max))
        peak = max(peak, nn.weight_norm())
    # ||W_k+1|| <= q (||W_k|| + Gamma T e_max s_max)  =>  ||W_k|| <= ||W0|| + s_max e_max / sigma
    bound = s_max * e_max / cp.sigma + w0_norm
    assert np.all(np.isfinite(nn.W))
    assert peak < bound
    # a one-signed error drives it up to (nearly) the bound of the constant case
    for _ in range(15000):
        nn.output(0.0, 0.0)
        nn.adapt(e_max)
    assert nn.weight_norm() < bound
    assert_allclose(nn.weight_norm(), np.linalg.norm(nn.basis.out) * e_max / cp.sigma, rtol=1.5e-3)


# ----------------------------------------------------------------- PID SIMC
def test_pid_simc_gains_hand_formula(cfg, c):
    pid = PidFeedforward(cfg.plant, cfg.pid, T)
    # K = n1 k_s / n3 = 7.3855145e8 * 1.54e-3 / 3035.517 = 374.68716 N/V
    # theta = 1.5 T + 1/n3 = 1.5e-3 + 3.2943317e-4 = 1.8294332e-3 s, tau_c = theta
    # Kp = tau / (K (tau_c + theta)) = 3.5e-3 / (374.68716 * 3.6588663e-3) = 2.5530110e-3 V/N
    # Ti = min(tau, 4 (tau_c + theta)) = min(3.5e-3, 1.4635e-2) = 3.5e-3 s, Td = 0
    k = 7.3855145e8 * 1.54e-3 / 3035.517
    theta = 1.5e-3 + 1.0 / 3035.517
    assert_allclose(k, 374.68716, rtol=1e-7)
    assert_allclose(theta, 1.8294332e-3, rtol=1e-7)
    assert_allclose(pid.kp, 3.5e-3 / (k * 2 * theta), rtol=1e-9)
    assert_allclose(pid.kp, 2.5530110e-3, rtol=1e-7)
    assert_allclose(pid.ti, 3.5e-3, rtol=1e-12)
    assert pid.td == 0.0
    # an explicit tau_c = 10 ms: Kp = 3.5e-3 / (374.68716 * 11.829433e-3) = 7.8965121e-4 V/N,
    # Ti = min(3.5e-3, 4 * 11.83e-3) = 3.5e-3 s
    cf = cfg.replace(**{"pid.closed_loop_time_constant_s": 0.01})
    pid2 = PidFeedforward(cf.plant, cf.pid, T)
    assert_allclose(pid2.kp, 3.5e-3 / (k * (0.01 + theta)), rtol=1e-9)
    assert_allclose(pid2.kp, 7.8965121e-4, rtol=1e-7)
    assert_allclose(pid2.ti, 3.5e-3, rtol=1e-12)
    # manual tuning passes the configured gains through
    cf = cfg.replace(**{"pid.tuning": "manual", "pid.kp_V_per_N": 1e-3, "pid.ti_s": 0.02, "pid.td_s": 1e-4})
    pid3 = PidFeedforward(cf.plant, cf.pid, T)
    assert (pid3.kp, pid3.ti, pid3.td) == (1e-3, 0.02, 1e-4)


# ----------------------------------------------------------------- equilibrium and saturation
def _rest_input(c, force=0.0, ref=None):
    xv = holding_spool_A(c, force)
    return ControlInput(time_s=0.0, force_N=force, cylinder_velocity_m_s=0.0, cylinder_accel_m_s2=0.0,
                        force_hat_N=force, spool_hat_A=xv, ref_N=force if ref is None else ref,
                        ref_rate_N_s=0.0, ref_accel_N_s2=0.0, u_applied_V=xv / c.ks, moment_arm_m=0.05)


@pytest.mark.parametrize("index", [0, 1, 2], ids=["adaptive", "literal", "pid"])
def test_exact_model_holds_equilibrium(cfg, c, index):
    # at rest, F = F_hat = ref = 0, x_v_hat = -n4/n1 = -1.2998177e-3 A, u = -0.8440375 V:
    # the command keeps the voltage that holds the force (the NN term starts from W0 = 0 and sees no
    # error, so it stays 0)
    assert cfg.controller.weight_init_max == 0.0
    ctrl = _controllers(cfg)[index]
    inp = _rest_input(c)
    u0 = inp.u_applied_V
    assert_allclose(u0, -0.84403747120703, rtol=1e-9)
    for _ in range(5):
        u = ctrl.compute(inp)
        assert_allclose(u, u0, rtol=0, atol=1e-9)
        inp.u_applied_V = u
        inp.time_s += T


@pytest.mark.parametrize("force", [-150.0, 200.0])
def test_adaptive_holds_nonzero_force_equilibrium(cfg, c, force):
    # same at another held force (the joint is assumed at rest, x_c' = x_c'' = 0)
    ctrl = AdaptiveBackstepping(cfg.plant, cfg.controller, T)
    inp = _rest_input(c, force)
    for _ in range(3):
        u = ctrl.compute(inp)
        assert_allclose(u, inp.u_applied_V, rtol=0, atol=1e-9)


@pytest.mark.parametrize("nn_enabled", [False, True])
@pytest.mark.parametrize("ref, limit", [(1e6, 10.0), (-1e6, -10.0)])
def test_controllers_clamp_absurd_errors(cfg, c, nn_enabled, ref, limit):
    cf = cfg.replace(**{"controller.nn_enabled": nn_enabled})
    for ctrl in _controllers(cf):
        inp = _rest_input(c, 0.0, ref=ref)
        for _ in range(3):
            u = ctrl.compute(inp)
            assert u == limit, (ctrl.name, u)
            inp.u_applied_V = u


def test_pid_no_integral_windup_while_saturated(cfg, c):
    pid = PidFeedforward(cfg.plant, cfg.pid, T)
    inp = _rest_input(c, 0.0, ref=1e6)
    for _ in range(100):
        assert pid.compute(inp) == 10.0
    assert pid.integral_V == 0.0


# ----------------------------------------------------------------- factory
def test_make_controller_names(cfg):
    for name, cls in [("adaptive", AdaptiveBackstepping), ("literal", LiteralBackstepping), ("pid", PidFeedforward)]:
        ctrl = make_controller(name, cfg.plant, cfg.controller, cfg.pid, T)
        assert type(ctrl) is cls and ctrl.name == name


def test_make_controller_unknown_name(cfg):
    with pytest.raises(ValueError, match="unknown controller 'mpc'") as info:
        make_controller("mpc", cfg.plant, cfg.controller, cfg.pid, T)
    for name in ("adaptive", "literal", "pid"):
        assert name in str(info.value)


def test_non_finite_command_becomes_safe_zero():
    from lepex_ros.core.controllers import saturate
    assert saturate(float("nan"), 10.0) == 0.0
    assert saturate(float("inf"), 10.0) == 0.0
    assert saturate(-12.0, 10.0) == -10.0 and saturate(3.0, 10.0) == 3.0


def test_two_sample_delay_is_predicted_over(cfg):
    """loop.delay_samples = 2: the adaptive law predicts over both held samples; tracking on `paper`
    stays inside the paper's figure (measured 0.077 N over 10 s)."""
    from lepex_ros.core.scenarios import get_scenario
    from lepex_ros.core.sim import run_closed_loop
    cf = cfg.replace(**{"loop.delay_samples": 2})
    m = run_closed_loop(cf, get_scenario("paper"), "adaptive", duration_s=3.0).metrics
    assert m["max_abs_error_N"] <= 0.774
    with pytest.raises(ValueError, match="delay_samples"):
        AdaptiveBackstepping(cf.plant, cf.replace(**{"controller.feedforward": "exact"}).controller, T, 2)
