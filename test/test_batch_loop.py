"""lepex_ros.core.batch_loop: B closed loops per tick equal B scalar runs (issue 15 item 1).

Each element of a batch of mixed model errors (model_scale), truths (truth_set / truth_scale),
references, sensor seeds and controller settings must equal its own :func:`run_closed_loop` to
<= 1e-9 N in force (true, measured, estimated), the command to <= 1e-9 V, and give the same metrics.
The `paper` batch exercises every masked branch of the law: an NN freeze by the oscillation monitor,
the robust fallback after a second trip, the quiet hold on a step, the exact feedforward, the NN off
(controller and observer ablations) and noisy quantised sensors; the `robust` batch is a campaign's
(two-chamber truth, noisy sensors, the box's factors); the `robust_kinematic` batch is the same on the
angle/position channels and the model-free kinematic filter (joint_sensing 'kinematic', orders 3 and 4);
elements starting off their profile get ClosedLoop's bumpless start (loop.start_blend_s).
Short runs (1-1.5 s).
"""
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from lepex_ros.core.batch_loop import BatchElement, BatchLoop, batch_key, run_batch_closed_loop, unsupported
from lepex_ros.core.mismatch import Mismatch, apply
from lepex_ros.core.references import make_reference, parse_reference_spec
from lepex_ros.core.scenarios import SCENARIOS, get_scenario
from lepex_ros.core.sim import run_closed_loop

MISMATCH = "bulk_modulus_Pa=0.5,flow_gain_m3_per_s_A=1.5,flow_pressure_coeff_m3_per_s_Pa=0.4,valve_time_constant_s=1.5"
VALVE = "valve_time_constant_s=2,valve_gain_A_per_V=0.7"
SIGNALS_N = ("force_N", "force_meas_N", "force_hat_N", "ref_N")
SIGNALS_V = ("u_cmd_V", "u_V")
TIMING = {"wall_s", "real_time_factor", "compute_per_tick_median_s", "compute_per_tick_p99_s",
          "compute_fraction_of_budget", "batch_size"}


# the uncertainty campaign's kinematic-sensed scenario (built here, not shipped in scenarios.py)
ROBUST_KINEMATIC = dataclasses.replace(SCENARIOS["robust"], name="robust_kinematic", joint_sensing="kinematic",
                                       kinematic_bandwidth_hz=20.0, kinematic_filter_order=4)


# the law as it was before the leakage rescheduling and the design valve time constant (2026-12-24): the
# mismatch and valve cases then trip the monitor and fall back, which exercises those masked branches
# (the regression order is batch-wide, so it stays the default here)
BEFORE = {"controller__design_tau_factor": 1.0, "controller__gain_regressors": "separate",
          "controller__leakage_schedule": False, "controller__nn_dead_zone_N": 0.0,
          "controller__oscillation_swing_N": 0.0}


def _element(cfg, scenario, model_scale=None, truth_set=None, reference=None, duration_s=1.5, **sets):
    c = cfg.replace(**{k.replace("__", "."): v for k, v in sets.items()}) if sets else cfg
    sc = get_scenario(scenario) if isinstance(scenario, str) else scenario
    a = apply(c, sc, Mismatch.parse(model_scale, truth_set))
    return BatchElement(a.cfg, a.scenario, reference, duration_s)


def _assert_each_equals_its_scalar_run(elements):
    got = run_batch_closed_loop(elements)
    assert len(got) == len(elements)
    for i, (el, rb) in enumerate(zip(elements, got)):
        rs = run_closed_loop(el.cfg, el.scenario, "adaptive", duration_s=el.duration_s, reference=el.reference)
        for f in SIGNALS_N:
            np.testing.assert_allclose(rb.trace[f], rs.trace[f], rtol=0, atol=1e-9, err_msg=f"element {i} {f}")
        for f in SIGNALS_V:
            np.testing.assert_allclose(rb.trace[f], rs.trace[f], rtol=0, atol=1e-9, err_msg=f"element {i} {f}")
        np.testing.assert_allclose(rb.trace["spool_hat_A"], rs.trace["spool_hat_A"], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(rb.trace["t_s"], rs.trace["t_s"])
        mb = {k: v for k, v in rb.metrics.items() if k not in TIMING}
        ms = {k: v for k, v in rs.metrics.items() if k not in TIMING}
        assert mb.keys() == ms.keys()
        for k, v in ms.items():
            if isinstance(v, float):
                assert mb[k] == pytest.approx(v, rel=1e-9, abs=1e-9), f"element {i} metric {k}"
            else:
                assert mb[k] == v, f"element {i} metric {k}"
    return got


@pytest.fixture(scope="module")
def paper_batch(cfg):
    step = make_reference("step", amplitude_N=120.0, time_s=0.3)
    return [
        _element(cfg, "paper"),                                          # nominal
        _element(cfg, "paper", MISMATCH, **BEFORE),                      # the monitor freezes the NN
        _element(cfg, "paper", VALVE, **BEFORE),                         # freeze, then the robust fallback
        _element(cfg, "paper", reference=step),                          # quiet hold on the step
        _element(cfg, "paper", VALVE, reference=step, **BEFORE),         # fallback: no hold
        _element(cfg, "paper", reference=parse_reference_spec("multisine"),
                 sensors__pressure_noise_std_Pa=300.0, sensors__adc_bits=16, sensors__seed=5),
        _element(cfg, "paper", MISMATCH, controller__nn_enabled=False),  # ablation controller_nn_off
        _element(cfg, "paper", observer__nn_output_scale=1e-3),          # the observer NN on (off by default)
        _element(cfg, "paper", "valve_gain_A_per_V=1.2", "coulomb_friction_N=200", step,
                 controller__feedforward="exact"),
    ]


def test_paper_batch_exercises_every_masked_branch(paper_batch):
    bl = BatchLoop(paper_batch)
    bl.run(record=False)
    froze, fell = np.isfinite(bl.freeze_time_s), np.isfinite(bl.fallback_time_s)
    # element 8 ('exact' feedforward, k_s 1.2x, 200 N friction, a held step) freezes its NN since the design
    # valve time constant (0.52x): 2.17 N over t >= 1 s
    assert froze.tolist() == [False, True, True, False, True, False, False, False, True]
    assert fell.tolist() == [False, False, True, False, True, False, False, False, False]
    assert bl.hold_level.tolist() == [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]   # the step is held
    assert bool(bl.fallback[4]) and bl.hold_level[4] == 0.0                          # never on the fallback
    assert np.linalg.norm(bl.nn_W[1]) < 1e-6 < np.linalg.norm(bl.nn_W[0])            # frozen and decayed


def test_each_paper_element_equals_its_scalar_run(paper_batch):
    _assert_each_equals_its_scalar_run(paper_batch)


def test_each_robust_element_equals_its_scalar_run(cfg):
    """A campaign's mix on the two-chamber truth: box factors, truth changes, references, seeds, ablations."""
    els = [
        _element(cfg, "robust", duration_s=1.0, sensors__seed=7),
        _element(cfg, "robust", "bulk_modulus_Pa=1.3,flow_gain_m3_per_s_A=0.8,leakage_m3_per_s_Pa=3.0",
                 "mass_kg=90,coulomb_friction_N=250", parse_reference_spec("multisine"), 1.0, sensors__seed=123),
        _element(cfg, "robust", "valve_time_constant_s=1.8,valve_gain_A_per_V=0.75", None,
                 parse_reference_spec("gait"), 1.0, sensors__seed=999),
        _element(cfg, "robust", "flow_pressure_coeff_m3_per_s_Pa=0.3", "coulomb_friction_N=40",
                 make_reference("step", amplitude_N=80.0, time_s=0.2), 1.0, sensors__seed=42,
                 controller__nn_enabled=False),
    ]
    _assert_each_equals_its_scalar_run(els)


def test_each_kinematic_element_equals_its_scalar_run(cfg):
    """`robust_kinematic` (KinematicSimDriver: angle/position channels, the model-free filter's x_c' and
    x_c'') in a campaign's mix: box factors, truth changes (mass, Coulomb friction), references, seeds,
    filter orders 3 and 4 and bandwidths in one batch; 1.1 s crosses a joint-noise block refill (1024)."""
    rk3 = dataclasses.replace(ROBUST_KINEMATIC, kinematic_filter_order=3, kinematic_bandwidth_hz=40.0)
    els = [
        _element(cfg, ROBUST_KINEMATIC, duration_s=1.1, sensors__seed=7),
        _element(cfg, ROBUST_KINEMATIC, "bulk_modulus_Pa=1.3,flow_gain_m3_per_s_A=0.8,leakage_m3_per_s_Pa=3.0",
                 "mass_kg=90,coulomb_friction_N=250", parse_reference_spec("multisine"), 1.1, sensors__seed=123),
        _element(cfg, rk3, "valve_time_constant_s=1.8,valve_gain_A_per_V=0.75", None,
                 parse_reference_spec("gait"), 1.1, sensors__seed=999),
        _element(cfg, rk3, "flow_pressure_coeff_m3_per_s_Pa=0.3", "coulomb_friction_N=40",
                 make_reference("step", amplitude_N=80.0, time_s=0.2), 1.1, sensors__seed=42),
        _element(cfg, ROBUST_KINEMATIC, "flow_gain_m3_per_s_A=1.2", "mass_kg=60", parse_reference_spec("gait"),
                 1.1, sensors__seed=5, controller__nn_enabled=False),
    ]
    assert len({batch_key(el) for el in els}) == 1 and not any(unsupported(el) for el in els)
    got = _assert_each_equals_its_scalar_run(els)
    for i, el in enumerate(els):     # the measured angle and the filtered x_c' are what the trace records
        rs = run_closed_loop(el.cfg, el.scenario, "adaptive", duration_s=el.duration_s, reference=el.reference)
        for f in ("joint_angle_rad", "cylinder_velocity_m_s"):
            np.testing.assert_array_equal(got[i].trace[f], rs.trace[f], err_msg=f"element {i} {f}")


@pytest.mark.parametrize("scenario,integrator", [("paper", "rk4"), ("robust", "etd4")])
def test_a_batch_of_one_equals_the_scalar_run(cfg, scenario, integrator):
    c = cfg.replace(**{"loop.plant_integrator": integrator, "loop.plant_substeps": 10 if integrator == "rk4" else 3})
    _assert_each_equals_its_scalar_run([BatchElement(c, get_scenario(scenario), None, 0.5)])


def test_what_is_not_batched_is_named(cfg):
    sc = get_scenario("robust")
    assert unsupported(BatchElement(cfg, sc)) == ""
    assert "pid" in unsupported(BatchElement(cfg, sc, controller="pid"))
    assert "delay_samples" in unsupported(BatchElement(cfg.replace(**{"loop.delay_samples": 2}), sc))
    assert "wearer" in unsupported(BatchElement(cfg, get_scenario("wearer")))    # its imposed motion
    assert unsupported(BatchElement(cfg, ROBUST_KINEMATIC)) == ""
    assert "joint_sensing" in unsupported(BatchElement(cfg, dataclasses.replace(sc, joint_sensing="vision")))
    # truth-sensed and kinematic-sensed elements never share a batch
    t, k = BatchElement(cfg, sc, duration_s=0.5), BatchElement(cfg, ROBUST_KINEMATIC, duration_s=0.5)
    assert batch_key(t) != batch_key(k)
    with pytest.raises(ValueError, match="joint sensing"):
        BatchLoop([t, k])
    orifice = dataclasses.replace(sc, model_valve_flow="orifice")     # the wearer's valve map, on a truth-sensed plant
    assert "model_valve_flow" in unsupported(BatchElement(cfg, orifice))
    assert "residual learning" in unsupported(BatchElement(cfg.replace(**{"observer.residual_learning_rate": 1.0,
                                                                         "observer.nn_output_scale": 1e-3}), sc))
    a, b = BatchElement(cfg, sc, duration_s=0.5), BatchElement(cfg, get_scenario("paper"), duration_s=0.5)
    assert batch_key(a) != batch_key(b)
    with pytest.raises(ValueError, match="differ"):
        BatchLoop([a, b])
    with pytest.raises(ValueError, match="pid"):
        BatchLoop([BatchElement(cfg, sc, controller="pid")])


def test_sensor_noise_blocks_are_each_elements_scalar_draws(cfg):
    """The first block and the refills (every 4096 samples, past these tests' runs) per element are the
    blocks its scalar PressureSensors draws from the same seed."""
    from lepex_ros.core.sensors import PressureSensors

    sc = get_scenario("robust")
    els = [BatchElement(cfg.replace(**{"sensors.seed": s}), sc, duration_s=0.01) for s in (3, 77)]
    bl = BatchLoop(els)
    first, second = bl._noise.copy(), bl._draw_noise()
    for i, el in enumerate(els):
        ps = PressureSensors(sc.sensor_params(el.cfg), el.cfg.plant)
        np.testing.assert_array_equal(first[i], np.array(ps._noise))
        std = ps.sp.pressure_noise_std_Pa
        np.testing.assert_array_equal(second[i], ps._rng.standard_normal((PressureSensors.BLOCK, 2)) * std)
        assert bl._lsb[i] == ps.lsb_Pa and bool(bl._exact[i]) == ps.exact


def test_joint_noise_blocks_are_each_elements_scalar_draws(cfg):
    """JointChannels draws standard_normal(2) a sample; the batch's blocks (and refills) are those draws."""
    from lepex_ros.core.closed_loop import joint_channels

    els = [BatchElement(cfg.replace(**{"sensors.seed": s}), ROBUST_KINEMATIC, duration_s=0.01) for s in (3, 77)]
    bl = BatchLoop(els)
    blocks = np.concatenate((bl._j_noise, bl._draw_joint_noise()), axis=1)
    for i, el in enumerate(els):
        ch = joint_channels(el.cfg, el.scenario)
        scalar = np.array([ch._rng.standard_normal(2) for _ in range(2 * bl.JOINT_BLOCK)])
        np.testing.assert_array_equal(blocks[bl._j_grp[i]], scalar)
        np.testing.assert_array_equal(bl._j_lsb[i], ch.lsb)
        np.testing.assert_array_equal(bl._j_std[i], ch.noise)


def test_bumpless_start_blends_each_element_as_the_scalar_loop(cfg):
    """ClosedLoop's bumpless start (loop.start_blend_s): an element whose first measured force is off its
    profile's start gets the blend from that force (its own reference row), one on the start and one
    with the blend off get the profile; on the `robust_kinematic` campaign mix too (gait references)."""
    off_start = make_reference("multisine", offset_N=40.0)        # the loop starts at rest at 0 N
    els = [
        _element(cfg, "paper", reference=off_start, duration_s=0.5),
        _element(cfg, "paper", "valve_gain_A_per_V=1.2", reference=off_start, duration_s=0.5,
                 loop__start_blend_s=0.05),
        _element(cfg, "paper", reference=off_start, duration_s=0.5, loop__start_blend_s=0.0),
        _element(cfg, "paper", duration_s=0.5),
    ]
    got = _assert_each_equals_its_scalar_run(els)
    r0 = [g.trace["ref_N"][0] for g in got]
    assert r0[0] == got[0].trace["force_meas_N"][0] and r0[1] == got[1].trace["force_meas_N"][0]   # blended
    assert r0[2] == pytest.approx(40.0) and r0[3] == pytest.approx(0.0)                            # the profile
    k = int(round(0.2 / els[0].cfg.loop.sample_period_s))
    assert got[0].trace["ref_N"][k] == got[2].trace["ref_N"][k]   # the profile's own floats after the blend


def test_the_swing_detector_trips_each_element_as_the_scalar_loop():
    """Shipped campaign sample 193 at noise seed + 1000 (the NN's 125 Hz limit cycle; the swing rule
    freezes it at 0.118 s), beside the same sample with the swing rule off and with the NN off. Without
    the NN's delay compensation, as the case was found: with it the limit cycle (the NN's feedback through
    alpha_1, not its integral action) is still there, and the step rule also trips on it."""
    from lepex_ros.app.campaign import RunTask, _prepare, draw_samples, load_box
    from lepex_ros.core.params import load_config

    box = load_box(Path(__file__).parent.parent / "config" / "uncertainty_box.yaml")
    s = draw_samples(box, 256, 1)[192]
    s = dataclasses.replace(s, noise_seed=s.noise_seed + 1000)
    cfg = load_config(Path(__file__).parent.parent / "config" / "paper_rig.yaml",
                      overrides={"controller.nn_delay_compensation": False})
    els = []
    for sets in ({}, {"controller.oscillation_swing_N": 0.0}, {"controller.nn_enabled": False}):
        c, sc, ref = _prepare(RunTask(s, "full", cfg.replace(**sets) if sets else cfg, box.scenario, 0.6, 0.01))
        els.append(BatchElement(c, sc, ref, 0.6))
    bl = BatchLoop(els)
    bl.run(record=False)
    assert np.isfinite(bl.freeze_time_s).tolist() == [True, False, False]
    assert bl.freeze_time_s[0] == pytest.approx(0.118)
    _assert_each_equals_its_scalar_run(els)
