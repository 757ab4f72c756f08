"""The wearer (issue 13, item 7): core/wearer.py's gait, the worn plant, the kinematic velocity path, scenario `wearer`."""

import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from lepex_ros.core.closed_loop import ClosedLoop, KinematicSimDriver, sim_driver
from lepex_ros.core.model import Geometry
from lepex_ros.core.params import ParameterError
from lepex_ros.core.plants import TwoChamberPlant, WornTwoChamberPlant, make_plant
from lepex_ros.core.scenarios import SCENARIOS
from lepex_ros.core.sensors import KinematicFilter
from lepex_ros.core.sim import run_closed_loop
from lepex_ros.core.wearer import AnkleGait, Wearer

T = 1e-3


# ----------------------------------------------------------------- the gait profile
def test_gait_amplitude_speed_cadence():
    g = AnkleGait(ramp_s=0.0)
    t = np.arange(0.0, 2.0, 1e-4)
    phi, dphi, ddphi = g.sample_array(t)
    assert_allclose([phi.min(), phi.max()], [-0.3, 0.3], atol=1e-6)     # +-0.3 rad exactly (numerically scaled)
    assert 2.9 < np.abs(dphi).max() < 3.5                                # near 3 rad/s (3.20 measured)
    assert 0.45 < t[np.argmax(np.abs(dphi[t < 1.0]))] < 0.55            # at push-off, 50 % of stride
    # 1 Hz: one stride later it repeats, half a stride later it does not (its 2nd harmonic is strong)
    assert_allclose(g.sample_array(t + 1.0)[0], phi, atol=1e-12)
    assert np.abs(g.sample_array(t + 0.5)[0] - phi).max() > 0.2
    # derivatives are those of the series
    assert_allclose(np.gradient(phi, t)[5:-5], dphi[5:-5], atol=1e-4 * 3.2)
    assert_allclose(np.gradient(dphi, t)[5:-5], ddphi[5:-5], atol=1e-4 * 50.0)


def test_gait_starts_from_standing_and_scales():
    g = AnkleGait()                                   # 0.5 s ramp
    assert g.sample(0.0) == (0.0, 0.0, 0.0)
    t = np.arange(0.0, 1.0, 1e-4)
    phi, dphi, ddphi = g.sample_array(t)
    assert_allclose(np.gradient(dphi, t)[5:-5], ddphi[5:-5], atol=5e-3 * 50.0)   # C2 through the ramp
    slow = AnkleGait(amplitude_rad=0.15, cadence_hz=0.5, ramp_s=0.0)
    assert_allclose(np.abs(slow.sample_array(np.arange(0.0, 2.0, 1e-4))[1]).max(), 3.204 * 0.5 * 0.5, rtol=2e-3)


@pytest.mark.parametrize("kw, key", [({"amplitude_rad": -0.1}, "amplitude_rad"), ({"cadence_hz": 0.0}, "cadence_hz"),
                                     ({"ramp_s": float("nan")}, "ramp_s")])
def test_gait_bad_values_named(kw, key):
    with pytest.raises(ParameterError, match=key):
        AnkleGait(**kw)


def test_wearer_bad_values_named():
    with pytest.raises(ParameterError, match="coupling"):
        Wearer(coupling="glue")
    with pytest.raises(ParameterError, match="cuff_stiffness_Nm_per_rad"):
        Wearer(cuff_stiffness_Nm_per_rad=0.0)


# ----------------------------------------------------------------- the worn plant
def test_imposed_joint_is_the_person(cfg):
    w = Wearer(coupling="imposed")
    plant = WornTwoChamberPlant(cfg.plant, wearer=w)
    rest = plant.out.spool_A / cfg.plant.valve_gain_A_per_V
    for k in range(1, 1201):
        o = plant.step(rest, T, 10)
        phi, dphi, _ = w.motion.sample(k * T)
        assert_allclose((o.joint_angle_rad, o.joint_velocity_rad_s), (phi, dphi), rtol=0, atol=1e-12)


def test_hydraulics_see_the_motion_valve_closed(cfg):
    """Spool closed, no leakage: each chamber's pressure is beta ln(V0/V) of the volume the person's
    motion sweeps (dp/dt = -/+ beta A_i x_c' / V_i), the flow eq. (1) writes as n2 x_c'."""
    p = dataclasses.replace(cfg.plant, flow_pressure_coeff_m3_per_s_Pa=0.0, leakage_m3_per_s_Pa=0.0)
    w = Wearer(motion=AnkleGait(amplitude_rad=0.001, ramp_s=0.0), coupling="imposed")
    plant = WornTwoChamberPlant(p, force_N=0.0, spool_A=0.0, wearer=w)
    pa0, pb0 = plant.x[2], plant.x[3]
    xc0 = plant.out.cylinder_position_m
    va, vb = p.area_A_m2 * (plant.h0 + xc0), p.area_B_m2 * (plant.h0 - xc0)
    moved = []
    for _ in range(400):
        o = plant.step(0.0, T, 10)
        dx = o.cylinder_position_m - xc0
        assert_allclose(o.pressure_A_Pa - pa0, -p.bulk_modulus_Pa * math.log1p(p.area_A_m2 * dx / va), rtol=1e-6, atol=1.0)
        assert_allclose(o.pressure_B_Pa - pb0, -p.bulk_modulus_Pa * math.log1p(-p.area_B_m2 * dx / vb), rtol=1e-6, atol=1.0)
        moved.append(abs(o.pressure_A_Pa - pa0))
    assert max(moved) > 5e5            # the motion is seen: 0.001 rad moves p_A by > 0.5 MPa


def _cuff_loop(cfg, stiffness_Nm_per_rad, n=2000):
    """Scenario `wearer` with a cuff of this stiffness (damping ratio 0.3 on J = 0.4 kg m^2), n samples:
    (max |phi_h - phi| rad, max |F_L - r| N over t >= 1 s)."""
    sc = SCENARIOS["wearer"]
    w = Wearer(coupling="cuff", cuff_stiffness_Nm_per_rad=stiffness_Nm_per_rad,
               cuff_damping_Nm_s_per_rad=2 * 0.3 * math.sqrt(stiffness_Nm_per_rad * 0.4))
    drv = KinematicSimDriver(cfg, sc)
    drv.plant = WornTwoChamberPlant(cfg.plant, force_N=sc.initial_force_N, wearer=w)
    cl = ClosedLoop(cfg, sc, "adaptive", driver=drv)
    dev, err = 0.0, 0.0
    for k, tick in enumerate(cl.run(n)):
        dev = max(dev, abs(w.motion.sample(k * T)[0] - drv.plant.x[0]))
        if k * T >= 1.0:
            err = max(err, abs(drv.plant.out.force_N - tick.reference[0]))
    return dev, err


def test_cuff_joint_follows_the_person_in_the_loop(cfg):
    """A shell-stiff cuff (3000 N m/rad, ~1 cm at 0.3 m) keeps the joint within 0.05 rad of the person
    (the torque it carries: ~80 N m of piston viscous friction at 0.16 m/s, inertia, gravity, assistance);
    the strap-like 405 N m/rad lets it lag by more than 0.1 rad (why `imposed` is the default)."""
    dev_stiff, _ = _cuff_loop(cfg, 3000.0)
    dev_soft, _ = _cuff_loop(cfg, 405.0)
    assert dev_stiff < 0.05
    assert dev_soft > 0.1


def test_existing_plants_are_not_worn(cfg):
    assert type(make_plant("two_chamber", cfg.plant)) is TwoChamberPlant
    assert isinstance(make_plant("wearer", cfg.plant), WornTwoChamberPlant)


# ----------------------------------------------------------------- the velocity path
def test_kinematic_filter_exact_on_a_parabola_and_checked():
    f = KinematicFilter(T, 40.0)
    t = np.arange(0.0, 0.5, T)
    for tk in t:
        v, a = f.update(0.5 * 3.0 * tk * tk + 0.1 * tk)
    assert_allclose((v, a), (3.0 * t[-1] + 0.1, 3.0), rtol=1e-9)
    with pytest.raises(ParameterError, match="bandwidth_hz"):
        KinematicFilter(T, 600.0)
    with pytest.raises(ParameterError, match="order"):
        KinematicFilter(T, 20.0, order=5)


def test_constant_jerk_filter_exact_on_a_cubic():
    f = KinematicFilter(T, 20.0, order=4)
    t = np.arange(0.0, 1.0, T)
    for tk in t:
        v, a = f.update(2.0 * tk**3 - 0.5 * tk * tk + 0.1 * tk)
    assert_allclose((v, a), (6.0 * t[-1] ** 2 - t[-1] + 0.1, 12.0 * t[-1] - 1.0), rtol=1e-7)
    g = KinematicFilter(T, 20.0)              # constant acceleration: lags a cubic by its jerk
    for tk in t:
        v3, a3 = g.update(2.0 * tk**3 - 0.5 * tk * tk + 0.1 * tk)
    assert abs(a3 - (12.0 * t[-1] - 1.0)) > 0.1


def test_scenario_wires_the_measured_kinematics(cfg):
    sc = SCENARIOS["wearer"]
    assert sc.plant == "wearer" and sc.joint_sensing == "kinematic"
    assert sc.reference.cadence_hz == Wearer().motion.cadence_hz          # phase-locked
    cl = ClosedLoop(cfg, sc, "adaptive")
    assert isinstance(cl.driver, KinematicSimDriver)
    assert cl.loop.accel is cl.estimator.accel          # one x_c'' per sample for both
    m = cl.driver.sample()                               # the measurement carries the filter's x_c''
    assert m.cylinder_accel_m_s2 == cl.driver.joint.cylinder_accel_m_s2
    assert cl.loop.accel(m) == (m.cylinder_accel_m_s2, Geometry.from_params(sc.model_params(cfg.plant)).kinematics(
        m.joint_angle_rad, m.joint_velocity_rad_s)[1])
    assert type(sim_driver(cfg, SCENARIOS["robust"])) is not KinematicSimDriver
    with pytest.raises(ParameterError, match="joint_sensing"):
        sim_driver(cfg, dataclasses.replace(sc, joint_sensing="psychic"))


def test_measured_acceleration_is_what_makes_the_wearer_trackable(cfg):
    """The logic (the 2 N target is test_wearer_meets_the_2N_target): with the joint model's x_c''
    (the cuff torque is not in eq. (1) line 1) the loop is off by
    ~140 N; with x_c' and x_c'' from the measured position it is within a few N. 2 s runs."""
    sc = SCENARIOS["wearer"]
    good = run_closed_loop(cfg, sc, "adaptive", duration_s=2.0).metrics
    bad = run_closed_loop(cfg, dataclasses.replace(sc, joint_sensing="truth"), "adaptive", duration_s=2.0).metrics
    assert good["max_abs_error_N"] < 5.0
    assert bad["max_abs_error_N"] > 50.0
    assert good["max_abs_error_N"] < bad["max_abs_error_N"] / 10.0


# ----------------------------------------------------------------- the valve's orifice law (issue 13 item 7, the 2 N target)
def test_orifice_flow_gains_are_the_two_chamber_valve(cfg):
    """n1 g+- x_v is the rate of F_L the two-chamber plant's square-root valve gives at the joint's
    neutral position, no motion and no leakage; both gains are 1 at the null (eq. (1)'s linearisation)."""
    from lepex_ros.core.model import coefficients, orifice_flow_gains

    p = dataclasses.replace(cfg.plant, flow_pressure_coeff_m3_per_s_Pa=0.0, leakage_m3_per_s_Pa=0.0)
    half = 0.5 * p.supply_pressure_Pa
    assert_allclose(orifice_flow_gains(p, half, half), (1.0, 1.0), rtol=1e-12)
    plant = TwoChamberPlant(p, force_N=0.0, spool_A=0.0)
    n1 = coefficients(p).n1
    for pa, pb in ((2.18e6, 3.32e6), (1.9e6, 3.6e6), (3.0e6, 2.0e6)):
        gp, gn = orifice_flow_gains(p, pa, pb)
        assert (gp > 1.0 > gn) == (pa < half < pb)        # a load below the null: the opening side is stronger
        for xv, g in ((1e-3, gp), (-1e-3, gn)):
            _, _, dpa, dpb, _ = plant._f(0.0, 0.0, pa, pb, xv, 0.0)
            assert_allclose(p.area_A_m2 * dpa - p.area_B_m2 * dpb, n1 * g * xv, rtol=1e-9)


def test_valve_flow_map_round_trip_and_identity(cfg):
    from lepex_ros.core.loop import Measurement, ValveFlowMap

    with pytest.raises(ValueError, match="valve flow"):
        ValveFlowMap(cfg.plant, "cubic")
    assert not ValveFlowMap(cfg.plant).active
    vm = ValveFlowMap(cfg.plant, "orifice")
    g = vm.gains(Measurement(pressure_A_Pa=2.18e6, pressure_B_Pa=3.32e6))
    assert g[0] != g[1]
    for ue in (1.3, -0.7, 0.0):
        assert_allclose(vm.effective(vm.command(ue, g), g), ue, rtol=1e-15)
    assert vm.command(100.0, g) == cfg.plant.valve_voltage_limit_V


def test_wearer_meets_the_2N_target(cfg):
    """The wearer target (docs/results.md "The wearer"): 10 s, max |F_L - r| over t >= 1 s <= 2 N,
    1.874 N measured (PID 15.68 N); each of its two parts is needed: eq. (1)'s linear valve instead of
    the orifice map 3.63 N (the gain step where the spool crosses zero at loads away from the null),
    the constant-acceleration kinematic filter at 40 Hz instead of the constant-jerk one at 20 Hz
    2.41 N (its x_c', x_c'' lag the gait by its jerk). Since the design valve time constant (2026-12-24):
    1.567 N; the linear valve still fails the target (4.79 N), the constant-acceleration filter now meets it
    (1.825 N) but stays worse than the constant-jerk one."""
    sc = SCENARIOS["wearer"]
    assert sc.model_valve_flow == "orifice" and sc.kinematic_filter_order == 4
    cl = ClosedLoop(cfg, sc, "adaptive")
    assert cl.loop.valve.active and cl.estimator.valve.active
    assert not ClosedLoop(cfg, sc, "pid").loop.valve.active          # the baseline keeps eq. (1)
    shipped = run_closed_loop(cfg, sc, "adaptive").metrics["max_abs_error_N"]
    assert shipped <= 2.0
    linear = dataclasses.replace(sc, model_valve_flow="linear")
    assert run_closed_loop(cfg, linear, "adaptive").metrics["max_abs_error_N"] > 3.0      # 4.79 N
    accel_filter = dataclasses.replace(sc, kinematic_filter_order=3, kinematic_bandwidth_hz=40.0)
    assert run_closed_loop(cfg, accel_filter, "adaptive").metrics["max_abs_error_N"] > 1.1 * shipped


def test_node_components_build_the_scenarios_valve_map(cfg):
    """The observer and controller components build their Estimator/ForceLoop with the scenario's valve
    flow model, as ClosedLoop does (the driver still refuses `wearer` on the node stack)."""
    from lepex_ros.core.components.controller import ControllerComponent
    from lepex_ros.core.components.observer import ObserverComponent

    assert ObserverComponent._new_estimator(cfg, SCENARIOS["wearer"]).valve.active
    assert ControllerComponent._new_loop(cfg, SCENARIOS["wearer"], "adaptive").valve.active
    assert not ObserverComponent._new_estimator(cfg, SCENARIOS["robust"]).valve.active
    assert not ControllerComponent._new_loop(cfg, SCENARIOS["robust"], "adaptive").valve.active
