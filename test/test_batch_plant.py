"""lepex_ros.core.batch_plant: B plants stepped together equal B scalar plants (issue 15, item 1 brick).

Mixed per-element parameters, initial forces and voltages (random walks, some saturating, some
reversing the spool), both plant kinds and both integrators: each element must equal its own
scalar plant (core/plants.py) within 1e-9 N over 300 samples.
"""
import dataclasses

import numpy as np
import pytest

from lepex_ros.core.batch_plant import BatchPlant, etdrk4_coefficients, phi_functions
from lepex_ros.core.discrete import etdrk4_coefficients as scalar_coefficients
from lepex_ros.core.discrete import phi_functions as scalar_phi
from lepex_ros.core.plants import make_plant

T = 1e-3


def mixed_params(p, n, seed=3):
    """``n`` plants around ``p``: bulk modulus, leakage, supply pressure, mass, volume, friction scaled."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        s = rng.uniform(0.7, 1.3, 7)
        out.append(dataclasses.replace(
            p, bulk_modulus_Pa=p.bulk_modulus_Pa * s[0], flow_pressure_coeff_m3_per_s_Pa=p.flow_pressure_coeff_m3_per_s_Pa * s[1],
            supply_pressure_Pa=p.supply_pressure_Pa * s[2], mass_kg=p.mass_kg * s[3],
            initial_volume_m3=p.initial_volume_m3 * s[4], viscous_friction_N_s_per_m=p.viscous_friction_N_s_per_m * s[5],
            valve_time_constant_s=p.valve_time_constant_s * s[6]))
    return out


@pytest.mark.parametrize("kind", ["eq1", "two_chamber"])
@pytest.mark.parametrize("integrator,substeps", [("rk4", 10), ("etd4", 3), ("etd4", 1)])
def test_each_element_equals_its_scalar_plant(cfg, kind, integrator, substeps):
    b, n = 6, 300
    params = mixed_params(cfg.plant, b)
    forces = np.array([0.0, 150.0, -300.0, 50.0, -80.0, 200.0])
    rng = np.random.default_rng(11)
    # per element: a random walk about its holding voltage; element 3 saturates (+-10 V), element 4 reverses
    u = np.cumsum(rng.normal(0.0, 0.08, (n, b)), axis=0) - 0.8
    u[:, 3] *= 40.0
    u[:, 4] = 2.0 * np.sin(np.arange(n) * 0.05)
    batch = BatchPlant(kind, params, force_N=forces, integrator=integrator)
    scalars = [make_plant(kind, p, force_N=float(f)) for p, f in zip(params, forces)]
    for pl in scalars:
        pl.integrator = integrator
    assert np.max(np.abs(batch.force_N - [pl.out.force_N for pl in scalars])) <= 1e-9
    worst = 0.0
    for row in u:
        fb = batch.step(row, T, substeps)
        fs = np.array([pl.step(float(v), T, substeps).force_N for pl, v in zip(scalars, row)])
        worst = max(worst, float(np.max(np.abs(fb - fs))))
    assert worst <= 1e-9
    assert np.ptp(batch.force_N) > 50.0            # the elements did differ
    assert np.allclose(batch.spool_A, [pl.out.spool_A for pl in scalars], rtol=0, atol=1e-12)
    assert np.allclose(batch.joint_angle_rad, [pl.out.joint_angle_rad for pl in scalars], rtol=0, atol=1e-12)


def test_phi_functions_match_the_scalar_ones_across_the_series_switch():
    z = np.array([-40.0, -3.4, -1.0000001, -0.9999999, -0.3, -1e-9, 0.0, 0.7])
    got = np.array(phi_functions(z)).T
    want = np.array([scalar_phi(float(v)) for v in z])
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=0)
    # phi_1 = (e^z - 1) / z far from 0, and the ETDRK4 weights are RK4's at L = 0
    np.testing.assert_allclose(got[1, 1], np.expm1(-3.4) / -3.4, rtol=1e-15)
    np.testing.assert_allclose(np.array(etdrk4_coefficients(np.zeros(1), 0.1)).ravel(),
                               [1.0, 1.0, 0.05, 0.1 / 6, 0.1 / 3, 0.1 / 6], rtol=1e-15)
    np.testing.assert_allclose(np.array(etdrk4_coefficients(np.array([3035.5]), 1e-4)).ravel(),
                               scalar_coefficients(3035.5, 1e-4), rtol=1e-14)


def test_bad_kind_and_integrator_are_refused(cfg):
    with pytest.raises(ValueError, match="kind 'x'.*eq1, two_chamber"):
        BatchPlant("x", [cfg.plant])
    with pytest.raises(ValueError, match="integrator 'euler'.*rk4, etd4"):
        BatchPlant("eq1", [cfg.plant], integrator="euler")
