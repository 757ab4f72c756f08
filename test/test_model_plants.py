"""Tests for lepex_ros.core.model (eq. (1) coefficients, geometry) and lepex_ros.core.plants.

Paper rig = config/paper_rig.yaml (Song et al., Table 2 with the unit readings of
docs/interpretation.md): beta = 1.517e9 Pa, A1 = 3.25e-4 m^2, A2 = 2.1e-4 m^2, Kq = 18.2e-3
m^3/(s A), Kc = 2e-11, Cin + Cec = 2e-14 m^3/(s Pa), V0 = 2e-5 m^3, p_s = 5.5e6 Pa,
k_s = 1.54e-3 A/V, tau = 3.5e-3 s, l0 = 0.28 m, M(0) = b = 0.05 m, m = 40 kg, r = 0.1 m.
"""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.optimize import brentq

from lepex_ros.core.model import (Geometry, coefficients, cylinder_acceleration,
                                  holding_spool_A, joint_acceleration)
from lepex_ros.core.plants import Eq1Plant, TwoChamberPlant, make_plant

T = 1e-3  # sample period of the paper, s


@pytest.fixture(scope="module")
def p(cfg):
    return cfg.plant


@pytest.fixture(scope="module")
def c(p):
    return coefficients(p)


@pytest.fixture(scope="module")
def geom(p):
    return Geometry.from_params(p)


# ----------------------------------------------------------------- eq. (1) coefficients
def test_coefficients_hand_computed(c):
    # n1 = beta (A1 + A2) Kq / V0 = 1.517e9 * 5.35e-4 * 18.2e-3 / 2e-5
    #    = 811595 * 18.2e-3 / 2e-5 = 14771.029 / 2e-5 = 7.3855145e8 N/(s A)
    assert_allclose(c.n1, 7.3855145e8, rtol=1e-9)
    # n2 = beta (A1 + A2)^2 / (2 V0) = 1.517e9 * 2.86225e-7 / 4e-5 = 434.203325 / 4e-5
    #    = 1.0855083125e7 N/m
    assert_allclose(c.n2, 1.0855083125e7, rtol=1e-9)
    # n3 = beta (2 Kc + Cin + Cec) / V0 = 1.517e9 * 4.002e-11 / 2e-5 = 0.06071034 / 2e-5
    #    = 3035.517 1/s
    assert_allclose(c.n3, 3035.517, rtol=1e-9)
    # null force = (A1 - A2) p_s / 2 = 1.15e-4 * 2.75e6 = 316.25 N (physical sign, positive)
    assert_allclose(c.null_force_N, 316.25, rtol=1e-9)
    # n4 = +n3 (A1 - A2) p_s / 2 = 3035.517 * 316.25 = 959982.25125 N/s (the paper prints the
    # opposite sign; model.py documents the physical choice)
    assert_allclose(c.n4, 959982.25125, rtol=1e-9)
    assert c.n4 > 0.0
    assert_allclose(c.n4 / c.n3, 316.25, rtol=1e-9)
    assert_allclose((c.ks, c.tau), (1.54e-3, 3.5e-3), rtol=1e-12)


def test_holding_spool_hand_computed(c):
    # x_v = (n3 F - n4) / n1; at F = 0: -959982.25125 / 7.3855145e8 = -1.2998177e-3 A,
    # i.e. u = x_v / k_s = -0.84403747 V; at the null force the valve is centred.
    assert_allclose(holding_spool_A(c, 0.0), -1.2998177056588e-3, rtol=1e-9)
    assert_allclose(holding_spool_A(c, 0.0) / c.ks, -0.84403747120703, rtol=1e-9)
    assert abs(holding_spool_A(c, c.null_force_N)) < 1e-18
    # linear in F with slope n3 / n1 = 4.1100896e-6 A/N
    assert_allclose(holding_spool_A(c, 100.0) - holding_spool_A(c, 0.0), 100.0 * 3035.517 / 7.3855145e8,
                    rtol=1e-9)


def test_explicit_euler_unstable_rk4_substeps_bounded(p, c):
    # n3 T = 3.035517 > 2: the explicit Euler factor 1 - n3 T = -2.035517 has modulus > 1.
    assert c.n3 * T > 2.0
    assert_allclose(1.0 - c.n3 * T, -2.035517, rtol=1e-9)
    # explicit Euler of dF/dt = -n3 F at 1 ms from F = 100 N: |F_k| = 100 * 2.035517^k,
    # 100 * 2.035517^20 ~ 1.5e8 N after 20 ms
    f = 100.0
    for _ in range(20):
        f = f + T * (-c.n3 * f)
    assert_allclose(abs(f), 100.0 * 2.035517**20, rtol=1e-9)
    assert abs(f) > 1e8
    # Eq1Plant with RK4 sub-steps (h = 50 us, n3 h = 0.15) from the null + 100 N, valve closed:
    # bounded, and converged in the step size (20 vs 200 sub-steps: 7e-5 N apart at 1 ms). The force
    # does not return to the null within 20 ms because the joint (at phi = 0, F > 0) starts to
    # move and -n2 x_c' pulls F down (measured F = 249.58 N at 20 ms).
    runs = {}
    for substeps in (20, 200):
        plant = Eq1Plant(p, force_N=c.null_force_N + 100.0)
        plant.integrator = "rk4"
        runs[substeps] = np.array([plant.step(0.0, T, substeps).force_N for _ in range(20)])
    assert np.all(np.isfinite(runs[20]))
    assert np.max(np.abs(runs[20] - c.null_force_N)) <= 100.0
    assert_allclose(runs[20], runs[200], atol=1e-3)
    # even RK4 with a single step per sample is unstable here: its amplification factor for the
    # leakage mode, R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24 at z = -n3 T = -3.035517, is
    # 1 - 3.035517 + 4.607182 - 4.661780 + 3.537681 = 1.447626 (RK4's real stability limit is 2.785)
    z = -c.n3 * T
    assert_allclose(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24, 1.4476258223, rtol=1e-9)
    plant = Eq1Plant(p, force_N=c.null_force_N + 100.0)
    plant.integrator = "rk4"
    f1 = np.array([plant.step(0.0, T, 1).force_N for _ in range(20)])
    assert np.max(np.abs(f1 - c.null_force_N)) > 1e4
    # etd4 integrates the leakage pole exactly: one step per sample stays bounded
    plant = Eq1Plant(p, force_N=c.null_force_N + 100.0)
    plant.integrator = "etd4"
    f1 = np.array([plant.step(0.0, T, 1).force_N for _ in range(20)])
    assert np.max(np.abs(f1 - c.null_force_N)) <= 100.0


# ----------------------------------------------------------------- geometry
def test_geometry_neutral_position(p, geom):
    # a = sqrt(l0^2 + b^2) = sqrt(0.0784 + 0.0025) = 0.284429253 m, gamma0 = acos(b/a) = 1.394087 rad
    assert_allclose(geom.a_m, 0.28442925306656, rtol=1e-12)
    assert_allclose(geom.gamma0_rad, 1.39408747072486, rtol=1e-12)
    xc, arm, darm, length = geom.kinematics(0.0, 0.0)
    # L(0) = sqrt(a^2 - b^2) = l0 -> x_c(0) = 0; M(0) = a b sin(gamma0)/l0 = a b (l0/a)/l0 = b
    assert abs(xc) < 1e-15
    assert_allclose(length, 0.28, rtol=1e-12)
    assert_allclose(arm, 0.05, rtol=1e-12)
    # dM/dphi(0) = (a b cos gamma0 - b^2)/l0 = (b^2 - b^2)/l0 = 0: the arm is maximal at phi = 0
    assert abs(darm) < 1e-15


@pytest.mark.parametrize("phi", [-0.55, -0.3, -0.1, 0.0, 0.2, 0.45, 0.6])
def test_geometry_derivatives_finite_difference(geom, phi):
    h = 1e-6
    xc_p, arm_p, _, len_p = geom.kinematics(phi + h, 0.0)
    xc_m, arm_m, _, len_m = geom.kinematics(phi - h, 0.0)
    _, arm, darm, _ = geom.kinematics(phi, 0.0)
    # central differences, truncation error ~ h^2 |L'''| / 6 ~ 1e-14
    assert_allclose((len_p - len_m) / (2 * h), arm, rtol=1e-7)
    assert_allclose((xc_p - xc_m) / (2 * h), arm, rtol=1e-7)
    assert_allclose((arm_p - arm_m) / (2 * h), darm, rtol=1e-6, atol=1e-10)


def test_cylinder_acceleration_is_chain_rule(p, geom):
    # x_c'' = M phi'' + M' phi'^2 with phi'' from eq. (1) at x_c' = M phi'
    phi, dphi, force = 0.3, 1.7, 150.0
    _, arm, darm, _ = geom.kinematics(phi, dphi)
    phi_dd = joint_acceleration(p, arm, force, arm * dphi, phi)
    assert_allclose(cylinder_acceleration(p, geom, phi, dphi, force), arm * phi_dd + darm * dphi**2, rtol=1e-12)
    # at rest at phi = 0 with F = 100 N: phi'' = M F / J = 0.05 * 100 / (40 * 0.1^2) = 12.5 rad/s^2
    assert_allclose(joint_acceleration(p, 0.05, 100.0, 0.0, 0.0), 12.5, rtol=1e-12)


# ----------------------------------------------------------------- closed valve: physical null
def _equilibrium_angle(p, c, geom):
    """phi where M(phi) F_null = m g r sin(phi) (the joint at rest under the null force)."""
    def f(phi):
        return geom.kinematics(phi, 0.0)[1] * c.null_force_N - p.mass_kg * p.gravity_m_s2 * p.mass_center_m * math.sin(phi)
    return brentq(f, 0.01, 1.0, xtol=1e-14)


@pytest.mark.parametrize("kind", ["eq1", "two_chamber"])
def test_closed_valve_settles_at_physical_null(p, c, geom, kind):
    # started at the angle where gravity balances the null force (phi_eq = 0.3848 rad:
    # M(phi_eq) = 0.04657 m, 0.04657 * 316.25 = 39.24 sin(0.3848) = 14.73 N m), from F = 0
    phi_eq = _equilibrium_angle(p, c, geom)
    assert_allclose(phi_eq, 0.38475, atol=1e-4)
    plant = make_plant(kind, p, force_N=0.0, phi_rad=phi_eq, spool_A=0.0)
    for _ in range(1000):
        out = plant.step(0.0, T, 20)
    # measured: |F - 316.25| = 0.008 N after 1 s (the joint creeps back with tau ~ 1 s)
    assert abs(out.force_N - 316.25) < 0.5
    assert abs(out.spool_A) < 1e-18


@pytest.mark.parametrize("kind", ["eq1", "two_chamber"])
def test_closed_valve_from_neutral_angle_reaches_null(p, c, geom, kind):
    # from phi = 0, F = 0 the joint swings up to phi_eq and the force creeps to the null with the
    # mechanical time constant (J_eff damping (F_V + n2/n3) M^2 = 34 N m s over stiffness ~36 N m):
    # measured |F - null| = 6.4 N at 2 s, 0.20 N at 5 s. 5 s with 5 RK4 sub-steps (n3 h = 0.6).
    plant = make_plant(kind, p)
    for _ in range(5000):
        out = plant.step(0.0, T, 5)
    assert abs(out.force_N - 316.25) < 0.5
    assert_allclose(out.joint_angle_rad, _equilibrium_angle(p, c, geom), atol=2e-3)


# ----------------------------------------------------------------- two-chamber linearisation
def _op_point(p):
    half = 0.5 * p.supply_pressure_Pa
    return [0.0, 0.0, half, half, 0.0]


def _force_rate(p, rhs):
    return p.area_A_m2 * rhs[2] - p.area_B_m2 * rhs[3]


def test_two_chamber_operating_point_is_rest(p, c):
    plant = TwoChamberPlant(p)
    x0 = _op_point(p)
    r = plant._rhs(x0, 0.0)
    assert_allclose(r, [0.0, r[1], 0.0, 0.0, 0.0], atol=1e-12)
    # at the operating point the force is the null: A1 p_s/2 - A2 p_s/2 = 316.25 N
    assert_allclose(p.area_A_m2 * x0[2] - p.area_B_m2 * x0[3], 316.25, rtol=1e-12)
    # phi'' = M F_null / J = 0.05 * 316.25 / 0.4 = 39.53125 rad/s^2
    assert_allclose(r[1], 39.53125, rtol=1e-12)


def test_two_chamber_linearisation_matches_eq1(p, c):
    plant = TwoChamberPlant(p)
    x0 = _op_point(p)
    rhs = plant._rhs

    # d F'/d x_v == n1 (central difference with h = 1e-6 A; the sqrt law is flat at the null)
    h = 1e-6
    xp, xm = list(x0), list(x0)
    xp[4], xm[4] = h, -h
    dfdxv = (_force_rate(p, rhs(xp, 0.0)) - _force_rate(p, rhs(xm, 0.0))) / (2 * h)
    assert_allclose(dfdxv, c.n1, rtol=1e-4)

    # d F'/d x_c' == -n2, perturbing the joint velocity w (x_c' = M(0) w = 0.05 w)
    hw = 1e-4
    xp, xm = list(x0), list(x0)
    xp[1], xm[1] = hw, -hw
    arm0 = plant.geom.kinematics(0.0, 0.0)[1]
    dfdv = (_force_rate(p, rhs(xp, 0.0)) - _force_rate(p, rhs(xm, 0.0))) / (2 * hw * arm0)
    assert_allclose(dfdv, -c.n2, rtol=1e-4)

    # d F'/d F == -n3, with the force perturbation split as the plant splits it
    hf = 1.0
    xp, xm = list(x0), list(x0)
    xp[2:4] = plant.pressures_for_force(c.null_force_N + hf)
    xm[2:4] = plant.pressures_for_force(c.null_force_N - hf)
    assert_allclose(p.area_A_m2 * xp[2] - p.area_B_m2 * xp[3], c.null_force_N + hf, rtol=1e-12)
    dfdf = (_force_rate(p, rhs(xp, 0.0)) - _force_rate(p, rhs(xm, 0.0))) / (2 * hf)
    assert_allclose(dfdf, -c.n3, rtol=1e-4)

    # and the valve line is eq. (1)'s: d x_v'/d u = k_s / tau = 0.44 A/(V s)
    assert_allclose(rhs(x0, 1.0)[4], 1.54e-3 / 3.5e-3, rtol=1e-12)


@pytest.mark.parametrize("pa_frac, pb_frac", [(0.5, 0.5), (0.8, 0.2), (0.2, 0.8), (0.95, 0.9), (0.05, 0.1)])
def test_two_chamber_orifice_flow_sign(p, pa_frac, pb_frac):
    plant = TwoChamberPlant(p)
    ps = p.supply_pressure_Pa
    x = [0.0, 0.0, pa_frac * ps, pb_frac * ps, 0.0]
    r0 = plant._rhs(x, 0.0)            # leakage only (x_v = 0)
    x[4] = 1e-4
    r_pos = plant._rhs(x, 0.0)
    x[4] = -1e-4
    r_neg = plant._rhs(x, 0.0)
    # x_v > 0: P -> A, B -> T: the valve raises p_A and lowers p_B; x_v < 0: the reverse.
    # The leakage toward p_s/2 (C_A = 2.43e-11 m^3/(s Pa), ~4e-5 m^3/s at 1.65 MPa offset) is far
    # larger than the orifice flow at 1e-4 A (~2e-6 m^3/s), so the valve part is r(x_v) - r(0).
    assert r_pos[2] - r0[2] > 0.0 and r_pos[3] - r0[3] < 0.0
    assert r_neg[2] - r0[2] < 0.0 and r_neg[3] - r0[3] > 0.0
    assert _force_rate(p, r_pos) > _force_rate(p, r0) > _force_rate(p, r_neg)
    if (pa_frac, pb_frac) == (0.5, 0.5):   # no leakage at the null: the signs of the rates themselves
        assert r_pos[2] > 0.0 > r_pos[3] and r_neg[2] < 0.0 < r_neg[3]


def test_two_chamber_no_flow_into_full_chamber(p):
    # sqrt law: with p_A = p_s no flow P -> A for x_v > 0; with p_B = p_s none P -> B for x_v < 0
    plant = TwoChamberPlant(p)
    ps, half = p.supply_pressure_Pa, 0.5 * p.supply_pressure_Pa
    x = [0.0, 0.0, ps, half, 0.0]
    r0 = plant._rhs(x, 0.0)
    x[4] = 1e-4
    assert_allclose(plant._rhs(x, 0.0)[2], r0[2], rtol=1e-12)
    x = [0.0, 0.0, half, ps, 0.0]
    r0 = plant._rhs(x, 0.0)
    x[4] = -1e-4
    assert_allclose(plant._rhs(x, 0.0)[3], r0[3], rtol=1e-12)


def test_two_chamber_orifice_flow_magnitude(p):
    # at p_A = 0.8 p_s with x_v = 1e-4 A: q_A = k_qA x_v sqrt((p_s - p_A)/(p_s/2)) = k_qA x_v sqrt(0.4),
    # k_qA = 2 Kq A1/(A1 + A2) = 2 * 18.2e-3 * 3.25e-4 / 5.35e-4 = 0.0221121 m^3/(s A)
    plant = TwoChamberPlant(p)
    ps, half = p.supply_pressure_Pa, 0.5 * p.supply_pressure_Pa
    pa = 0.8 * ps
    x = [0.0, 0.0, pa, half, 1e-4]
    kqa = 2 * 18.2e-3 * 3.25e-4 / 5.35e-4
    cleak_a = 2 * 3.25e-4 * (2 * 2e-11 + 2e-14) / 5.35e-4
    va = 3.25e-4 * (2 * 2e-5 / 5.35e-4)  # A1 h0 at x_c = 0
    expected = 1.517e9 / va * (kqa * 1e-4 * math.sqrt(0.4) - cleak_a * (pa - half))
    assert_allclose(plant._rhs(x, 0.0)[2], expected, rtol=1e-12)


# ----------------------------------------------------------------- holding spool
def test_holding_spool_holds_force_at_rest(p, c):
    # F = 0 at phi = 0: no torque (sin 0 = 0, M F = 0), x_v = -n4/n1 cancels the leakage offset
    # -> a true equilibrium of eq. (1); the force stays put
    x0 = holding_spool_A(c, 0.0)
    plant = Eq1Plant(p, force_N=0.0, spool_A=x0)
    u = x0 / c.ks
    for _ in range(5):
        out = plant.step(u, T, 20)
        assert abs(out.force_N) < 1e-6
        assert_allclose(out.spool_A, x0, rtol=1e-12)


@pytest.mark.parametrize("force", [-200.0, 0.0, 150.0, 316.25, 500.0])
def test_holding_spool_zeroes_force_rate(p, c, force):
    # at rest, the eq. (1) force and spool derivatives vanish at t = 0 (the joint itself accelerates
    # under M F - m g r sin(phi) for F != 0, so only the t = 0 derivative is exact)
    x0 = holding_spool_A(c, force)
    plant = Eq1Plant(p, force_N=force, spool_A=x0)
    r = plant._rhs(plant.x, x0 / c.ks)
    # terms of dF/dt are ~1e6 N/s; rounding ~1e-10 N/s
    assert abs(r[2]) < 1e-6
    assert abs(r[3]) < 1e-15
    assert r[0] == 0.0


@pytest.mark.parametrize("force", [-200.0, 0.0, 150.0, 500.0])
def test_two_chamber_starts_at_rest_holding_its_force(p, c, force):
    """Without a spool the two-chamber plant starts at its own rest state: both chambers' pressure
    rates vanish at the holding voltage, the force is the one asked for, the spool is settled (eq. (1)'s
    holding opening with a symmetric split was no rest of this model: a 31 N kick in 1 ms on `robust`)."""
    plant = TwoChamberPlant(p, force_N=force)
    phi, w, pa, pb, xv = plant.x
    assert_allclose(p.area_A_m2 * pa - p.area_B_m2 * pb, force, atol=1e-6)
    r = plant._rhs(plant.x, xv / c.ks)
    assert abs(r[2]) < 1e-3 * p.supply_pressure_Pa and abs(r[3]) < 1e-3 * p.supply_pressure_Pa   # Pa/s: vs ~1e9
    assert abs(p.area_A_m2 * r[2] - p.area_B_m2 * r[3]) < 1e-2      # dF/dt, N/s (terms ~1e6 N/s)
    assert r[4] == 0.0
    old = TwoChamberPlant(p, force_N=force, spool_A=holding_spool_A(c, force))   # the former start
    r_old = old._rhs(old.x, old.x[4] / c.ks)
    assert abs(p.area_A_m2 * r_old[2] - p.area_B_m2 * r_old[3]) > 1e3


def test_sim_driver_starts_at_rest_on_the_two_chamber_plant(cfg):
    from lepex_ros.core.loop import SimDriver
    from lepex_ros.core.scenarios import get_scenario
    drv = SimDriver(cfg, get_scenario("robust"))
    f0 = drv.sample().true_force_N
    for _ in range(20):
        drv.advance(drv.hold_V)                       # the holding voltage, held
    assert abs(drv.sample().true_force_N - f0) < 1e-3
    assert drv.hold_V == drv.plant.out.spool_A / cfg.plant.valve_gain_A_per_V


# ----------------------------------------------------------------- the plants' fast stepping
def test_inlined_joint_terms_equal_the_model_functions(p, geom):
    # plants.joint_terms is an inlined copy of Geometry.kinematics + joint_acceleration (plus the
    # end stops, zero inside the stroke): equal at random states inside the stroke
    from lepex_ros.core.plants import joint_terms
    joint = joint_terms(p, geom)
    rng = np.random.default_rng(7)
    for phi, w, force in zip(rng.uniform(-0.3, 0.3, 200), rng.uniform(-3.0, 3.0, 200), rng.uniform(-2e3, 2e3, 200)):
        xc, arm, _, _ = geom.kinematics(phi, w)
        got = joint(phi, w, force)
        assert_allclose(got, (xc, arm * w, joint_acceleration(p, arm, force, arm * w, phi)), rtol=1e-12, atol=1e-12)


def test_end_stop_pushes_back_past_the_stroke(p, geom):
    from lepex_ros.core.plants import END_STOP_STIFFNESS_N_PER_M, joint_terms
    joint = joint_terms(p, geom)
    hi = p.dead_length_m - p.neutral_length_m + p.stroke_m   # x_c of the long end (the short one is
    phi = brentq(lambda a: geom.kinematics(a, 0.0)[0] - (hi + 1e-3), 1.0, 1.5)   # beyond the lever's reach)
    xc, arm, _, _ = geom.kinematics(phi, 0.0)
    _, _, acc = joint(phi, 0.0, 0.0)
    # 1 mm into the stop: 2e4 N on the piston toward shorter x_c
    assert_allclose(acc, joint_acceleration(p, arm, -END_STOP_STIFFNESS_N_PER_M * (xc - hi), 0.0, phi), rtol=1e-9)
    assert acc * arm < 0


@pytest.mark.parametrize("kind, tol_N", [("eq1", 1e-3), ("two_chamber", 5e-3)])
def test_default_substeps_converged(cfg, kind, tol_N):
    # the configured integrator and sub-steps (etd4 at 3 since 2026-12-24; rk4 at 10 before) against
    # RK4 at 200, over 2 s of a random-walk voltage (range ~700-1100 N): measured etd4 at 3 8.4e-4 N
    # (eq1), 1.16e-3 N (two_chamber); at 2 3.5e-3 / 4.3e-3 N, at 1 3.3e-2 / 3.0e-2 N; rk4 at 10
    # 1.0e-4 / 5.4e-4 N
    from lepex_ros.app.bench.plant import substep_error_N
    assert (cfg.loop.plant_integrator, cfg.loop.plant_substeps) == ("etd4", 3)
    assert substep_error_N(kind, cfg.plant, cfg.loop.plant_substeps, integrator="etd4") < tol_N
    assert substep_error_N(kind, cfg.plant, 1, integrator="etd4") > tol_N   # the check can fail: too few sub-steps do
    assert substep_error_N(kind, cfg.plant, 10, integrator="rk4") < tol_N


# ----------------------------------------------------------------- the etd4 integrator (issue 15)
@pytest.mark.parametrize("kind, substeps, tol_N", [("eq1", 3, 2e-3), ("two_chamber", 3, 3e-3), ("eq1", 5, 3e-4),
                                                   ("two_chamber", 5, 5e-4)])
def test_etd4_converges_to_the_rk4_reference(cfg, kind, substeps, tol_N):
    # measured (python -m lepex_ros.app.bench.plant): eq1 8.4e-4 / 1.3e-4 N, two_chamber 1.2e-3 / 1.9e-4 N
    # at 3 / 5 sub-steps against RK4 at 200; one sub-step is ~30x worse (the check can fail)
    from lepex_ros.app.bench.plant import substep_error_N
    assert substep_error_N(kind, cfg.plant, substeps, integrator="etd4") < tol_N
    assert substep_error_N(kind, cfg.plant, 1, integrator="etd4") > 10 * tol_N


@pytest.mark.parametrize("kind", ["eq1", "two_chamber"])
def test_etd4_spool_is_exact(p, kind):
    # x_v' = (k_s u - x_v) / tau with u held: x_v(T) = k_s u + (x_v0 - k_s u) exp(-T / tau), whatever the
    # sub-steps (RK4 at one sub-step misses it by ~(T/tau)^5/120 = 2e-5 relative)
    plant = make_plant(kind, p, force_N=100.0)
    plant.integrator = "etd4"
    x0, u = plant.x[-1], 2.5
    plant.step(u, T, 1)
    want = p.valve_gain_A_per_V * u + (x0 - p.valve_gain_A_per_V * u) * math.exp(-T / p.valve_time_constant_s)
    assert plant.x[-1] == pytest.approx(want, rel=1e-14)


def test_etd4_worn_plant_follows_its_rk4_reference(cfg):
    from lepex_ros.core.plants import WornTwoChamberPlant
    from lepex_ros.core.wearer import Wearer

    u = -0.844 + np.cumsum(np.random.default_rng(2).normal(0.0, 0.05, 1000))
    out = {}
    for integ, n in (("rk4", 200), ("etd4", 3), ("etd4", 1)):
        plant = WornTwoChamberPlant(cfg.plant, force_N=0.0, wearer=Wearer())
        plant.integrator = integ
        out[integ, n] = np.array([plant.step(v, T, n).force_N for v in u])
    dev3 = np.max(np.abs(out["etd4", 3] - out["rk4", 200]))
    assert dev3 < 5e-3 < np.max(np.abs(out["etd4", 1] - out["rk4", 200]))


def test_integrator_choice_is_validated(p, cfg):
    from lepex_ros.core.params import ParameterError
    plant = make_plant("eq1", p)
    with pytest.raises(ValueError, match="integrator 'euler'; allowed: rk4, etd4"):
        plant.integrator = "euler"
    with pytest.raises(ParameterError, match="loop.plant_integrator"):
        cfg.replace(**{"loop.plant_integrator": "euler"})
    # RK4's stability bound on the sub-steps does not apply to etd4 (the leakage pole is exact there)
    assert cfg.replace(**{"loop.plant_integrator": "etd4", "loop.plant_substeps": 1}).loop.plant_substeps == 1
    with pytest.raises(ParameterError, match="loop.plant_substeps"):
        cfg.replace(**{"loop.plant_integrator": "rk4", "loop.plant_substeps": 1})
