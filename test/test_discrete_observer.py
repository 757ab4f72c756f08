"""Tests for lepex_ros.core.discrete (exact sampling of eq. (1)'s (F_L, x_v) part) and
lepex_ros.core.observer (gains and convergence of the RBF-NN observer).

Paper rig (config/paper_rig.yaml): n1 = 7.3855145e8 N/(s A), n2 = 1.0855083e7 N/m,
n3 = 3035.517 1/s, n4 = 959982.25 N/s, k_s = 1.54e-3 A/V, tau = 3.5e-3 s, T = 1 ms;
observer poles 6000 and 1500 rad/s.
"""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.integrate import solve_ivp

from lepex_ros.core.discrete import linear_step
from lepex_ros.core.model import Geometry, coefficients, cylinder_acceleration, holding_spool_A
from lepex_ros.core.observer import RbfObserver, continuous_gain, discrete_gain
from lepex_ros.core.plants import Eq1Plant

T = 1e-3


# ----------------------------------------------------------------- exact discretisation
def _integrate(c, f0, xv0, u, d0, d1, ex, period):
    """dF = -n3 F + n1 x_v + d0 + d1 t, dx_v = (k_s u - x_v)/tau + e_x over one period."""
    def rhs(t, z):
        f, xv = z
        return [-c.n3 * f + c.n1 * xv + d0 + d1 * t, (c.ks * u - xv) / c.tau + ex]
    sol = solve_ivp(rhs, (0.0, period), [f0, xv0], method="DOP853", rtol=1e-12, atol=[1e-9, 1e-15])
    assert sol.success
    return sol.y[:, -1]


@pytest.mark.parametrize("period", [1e-3, 2.5e-4, 5e-3])
def test_linear_step_matches_ode_integration(c, period):
    lin = linear_step(c, period)
    rng = np.random.default_rng(12345)
    for _ in range(10):
        f0 = rng.uniform(-500.0, 500.0)          # N
        xv0 = rng.uniform(-3e-3, 3e-3)           # A
        u = rng.uniform(-10.0, 10.0)             # V
        d0 = rng.uniform(-2e6, 2e6)              # N/s  (-n2 x_c' + n4 + NN: x_c' ~ 0.1 m/s)
        d1 = rng.uniform(-1e9, 1e9)              # N/s^2 (-n2 x_c'': x_c'' ~ 100 m/s^2)
        ex = rng.uniform(-0.5, 0.5)              # A/s
        got = lin.propagate(f0, xv0, u, d0, d1, ex)
        want = _integrate(c, f0, xv0, u, d0, d1, ex, period)
        # measured agreement: ~1e-10 N and ~1e-16 A (numpy 2.4 needs a scalar atol, hence two calls)
        assert_allclose(got[0], want[0], rtol=1e-8, atol=1e-6)
        assert_allclose(got[1], want[1], rtol=1e-8, atol=1e-13)


def test_linear_step_hand_values(c):
    lin = linear_step(c, T)
    # Phi = expm(A T), A = [[-n3, n1], [0, -1/tau]]:
    # Phi11 = exp(-3.035517) = 0.04804981, Phi22 = exp(-T/tau) = exp(-0.2857143) = 0.7514773,
    # Phi12 = n1 (e^{-T/tau} - e^{-n3 T}) / (n3 - 1/tau) = 7.3855145e8 * 0.7034275 / 2749.8027
    #       = 188928.97 N/A, Phi21 = 0
    e3, et = math.exp(-c.n3 * T), math.exp(-T / c.tau)
    assert_allclose(e3, 0.04804981, rtol=1e-6)
    assert_allclose(et, 0.75147729, rtol=1e-7)
    phi12 = c.n1 * (et - e3) / (c.n3 - 1.0 / c.tau)
    assert_allclose(phi12, 188928.97, rtol=1e-7)
    assert_allclose(lin.phi, [[e3, phi12], [0.0, et]], rtol=1e-12, atol=1e-15)
    # ZOH on u: G_u2 = k_s (1 - e^{-T/tau}) = 1.54e-3 * 0.2485227 = 3.827250e-4 A/V
    assert_allclose(lin.gu[1], c.ks * (1 - et), rtol=1e-12)
    # constant d0 only enters F: G_d0 = [(1 - e^{-n3 T})/n3, 0] = [0.9519502/3035.517, 0] = [3.13604e-4 s, 0]
    assert_allclose(lin.gd0, [(1 - e3) / c.n3, 0.0], rtol=1e-12, atol=1e-18)
    # equilibrium: the holding spool and its voltage keep F = 0 exactly under d0 = n4
    xv0 = holding_spool_A(c, 0.0)
    f1, x1 = lin.propagate(0.0, xv0, xv0 / c.ks, c.n4)
    assert abs(f1) < 1e-9
    assert_allclose(x1, xv0, rtol=1e-13)


# ----------------------------------------------------------------- gains
def _sorted_eigs(m):
    return np.sort_complex(np.linalg.eigvals(m))


def test_continuous_gain_places_poles(c):
    l1, l2 = continuous_gain(c.n1, c.n3, c.tau, 6000.0, 1500.0)
    # trace: -n3 - L1 - 1/tau = -7500 -> L1 = 7500 - 3035.517 - 285.714 = 4178.769 1/s
    assert_allclose(l1, 7500.0 - 3035.517 - 1.0 / 3.5e-3, rtol=1e-12)
    ac = np.array([[-c.n3 - l1, c.n1], [-l2, -1.0 / c.tau]])  # A - L C with C = [1, 0]
    assert_allclose(_sorted_eigs(ac), [-6000.0, -1500.0], rtol=1e-9)
    # also for other pole pairs
    for pf, ps_ in [(20000.0, 100.0), (3000.0, 3000.0 - 1e-3), (800.0, 400.0)]:
        l1, l2 = continuous_gain(c.n1, c.n3, c.tau, pf, ps_)
        ac = np.array([[-c.n3 - l1, c.n1], [-l2, -1.0 / c.tau]])
        assert_allclose(np.poly(ac), np.poly([-pf, -ps_]), rtol=1e-9)


@pytest.mark.parametrize("poles", [
    (math.exp(-6000 * T), math.exp(-1500 * T)),    # 0.00247875, 0.22313016 (the rig's observer)
    (0.5, 0.1),
    (0.6 + 0.2j, 0.6 - 0.2j),                     # a conjugate pair gives a real gain
])
def test_discrete_gain_two_state(c, poles):
    lin = linear_step(c, T)
    ld = discrete_gain(lin.phi, poles)
    assert ld.shape == (2,)
    assert np.isrealobj(ld)
    C = np.array([[1.0, 0.0]])
    closed = (np.eye(2) - np.outer(ld, C)) @ lin.phi
    # compare characteristic polynomials (entries of Phi span 0.05 .. 1.9e5)
    assert_allclose(np.poly(closed), np.real(np.poly(poles)), atol=1e-9)
    assert_allclose(_sorted_eigs(closed), np.sort_complex(np.asarray(poles, dtype=complex)), atol=1e-7)


def test_discrete_gain_three_state_extended_observer(cfg, c):
    # the form RbfObserver builds when observer.disturbance_pole_rad_s > 0: a lumped residual
    # delta of dF/dt held over the sample, state [F, x_v, delta]
    cf = cfg.replace(**{"observer.disturbance_pole_rad_s": 300.0, "observer.pole_fast_rad_s": 6000.0,
                        "observer.pole_slow_rad_s": 1500.0, "observer.disturbance_order": 1})
    obs = RbfObserver(cf.plant, cf.observer, T)
    assert obs.disturbance_order == 1 and obs.ld[3] == 0.0
    lin = linear_step(c, T)
    phi = np.zeros((3, 3))
    phi[:2, :2] = lin.phi
    phi[:2, 2] = lin.gd0
    phi[2, 2] = 1.0
    ld = np.asarray(obs.ld[:3])
    closed = (np.eye(3) - np.outer(ld, [1.0, 0.0, 0.0])) @ phi
    want = [math.exp(-6000 * T), math.exp(-1500 * T), math.exp(-300 * T)]   # 0.0024788, 0.22313, 0.74082
    assert_allclose(np.poly(closed), np.poly(want), atol=1e-9)
    assert_allclose(np.sort(np.linalg.eigvals(closed).real), np.sort(want), atol=1e-6)
    # and the paper-form observer (no extension) has L3 = 0 with the 2-state poles
    cf2 = cf.replace(**{"observer.disturbance_pole_rad_s": 0.0})
    obs2 = RbfObserver(cf2.plant, cf2.observer, T)
    assert obs2.disturbance_order == 0 and obs2.ld[2] == 0.0
    closed2 = (np.eye(2) - np.outer(obs2.ld[:2], [1.0, 0.0])) @ lin.phi
    assert_allclose(np.poly(closed2), np.poly(want[:2]), atol=1e-9)


# ----------------------------------------------------------------- observer convergence
def _run_open_loop(cf, duration_s=0.5, spool0_hat=0.0):
    """Eq1Plant driven by u = -0.84 + 0.5 sin(2 pi 3 t) V, observer called as in core/sim.py."""
    p = cf.plant
    c = coefficients(p)
    geom = Geometry.from_params(p)
    plant = Eq1Plant(p, force_N=0.0, spool_A=holding_spool_A(c, 0.0))
    obs = RbfObserver(p, cf.observer, T)
    out = plant.out
    obs.reset(force_N=out.force_N, spool_A=spool0_hat)
    n = int(round(duration_s / T)) + 1
    err_x, err_f, force = np.zeros(n), np.zeros(n), np.zeros(n)
    prev_u = prev_v = prev_a = 0.0
    for k in range(n):
        t = k * T
        y = out.force_N
        acc = cylinder_acceleration(p, geom, out.joint_angle_rad, out.joint_velocity_rad_s, y)
        if k:
            obs.update(y, prev_u, prev_v, prev_a)
        err_x[k] = obs.spool_A - out.spool_A
        err_f[k] = obs.force_N - out.force_N
        force[k] = out.force_N
        u = -0.84 + 0.5 * math.sin(2 * math.pi * 3 * t)
        prev_u, prev_v, prev_a = u, out.cylinder_velocity_m_s, acc
        plant.step(u, T, 20)
    return err_x, err_f, force, obs


@pytest.mark.parametrize("overrides", [{}, {"observer.disturbance_pole_rad_s": 300.0}],
                         ids=["paper_form", "with_disturbance_state"])
def test_observer_converges_on_open_loop_signal(cfg, overrides):
    cf = cfg.replace(**overrides)
    err_x, err_f, force, obs = _run_open_loop(cf)
    # initial x_v error: 0 - (-n4/n1) = 1.2998e-3 A
    assert_allclose(abs(err_x[0]), 1.2998177e-3, rtol=1e-6)
    # the signal is not trivial: the force swings over tens of N
    assert np.ptp(force) > 10.0
    # measured (paper form): |x_v error| / initial = 0.225, 0.050, 0.011 after 1, 2, 3 samples
    # (the slow pole exp(-1.5) = 0.223 per sample), ~2e-5 after 50 ms; F error <= 1.1e-4 N after 50 ms
    # (with the 300 rad/s disturbance state: 5e-5 and 1.5e-5 N)
    tail_x = np.max(np.abs(err_x[50:]))
    assert tail_x < 0.01 * abs(err_x[0])
    assert np.max(np.abs(err_f[50:])) < 0.05
    assert np.all(np.isfinite(obs.W)) and obs.weight_norm() < 10.0


def test_observer_force_estimate_exact_at_start(cfg):
    # reset on the measurement: the estimate equals the measured force before the first update
    err_x, err_f, _, _ = _run_open_loop(cfg, duration_s=0.002)
    assert err_f[0] == 0.0


@pytest.mark.parametrize("scale", [0.5, 2.0])
def test_start_at_rest_state_is_the_rigs_rest(cfg, scale):
    """observer.start_at_rest: the rig at rest holds 120 N with a voltage the model (leakage scaled)
    would not hold it with. Started from what the rig shows, the spool estimate is k_s u and the
    residual cancels eq. (8)'s F_L' there (the model then explains the rig at rest, and the estimate
    stays put while the rig does). Started cold the first estimate is the model's holding opening
    with a zero residual, which the controller answers with the model's holding voltage
    (test_closed_loop.py::test_first_command_is_the_held_voltage_when_the_observer_starts_at_rest)."""
    from dataclasses import replace
    model = replace(cfg.plant, leakage_m3_per_s_Pa=cfg.plant.leakage_m3_per_s_Pa * scale)
    c = coefficients(model)
    u_held = holding_spool_A(coefficients(cfg.plant), 120.0) / c.ks       # the rig's holding voltage
    obs = RbfObserver(model, cfg.observer, cfg.loop.sample_period_s)
    obs.reset(force_N=120.0, spool_A=holding_spool_A(c, 120.0))
    obs.start_at_rest(u_held, 0.0)
    assert obs.spool_A == c.ks * u_held
    nf, _ = obs.nn_term(obs.force_N, obs.spool_A, u_held)
    assert abs(c.n1 * obs.spool_A - c.n3 * 120.0 + c.n4 + nf + obs.disturbance_N_s) < 1e-6 * c.n3 * 120.0
    for _ in range(20):                                  # and the estimate stays there while the rig does
        obs.update(120.0, u_held, 0.0, 0.0)
    assert abs(obs.spool_A - c.ks * u_held) < 1e-3 * abs(c.ks * u_held)
