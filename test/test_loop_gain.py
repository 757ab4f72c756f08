"""Loop-gain adaptation (core/loop_gain.py; issue 13, the campaign): the estimator, the map, the loop."""
from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from lepex_ros.core.batch_loop import BatchElement, unsupported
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


@pytest.mark.parametrize("filter_hz", [0.0, 10.0])
@pytest.mark.parametrize("g_true", [0.15, 1.0, 3.0, 8.0])
def test_estimator_recovers_the_gain_of_a_quasi_static_plant(cfg, g_true, filter_hz):
    """A plant F = g G x_v - (n2/n3) x_c' + F0 with the model's valve, driven by two sines: the RLS's g
    (the same low-pass on both sides keeps the static relation)."""
    p = cfg.plant
    c = coefficients(p)
    est = LoopGainEstimator(p, _on(cfg, gain_min=0.05, gain_filter_hz=filter_hz).controller, T)
    a = math.exp(-T / c.tau)
    xv, G, kv = 0.0, c.n1 / c.n3, c.n2 / c.n3
    rng = np.random.default_rng(3)
    for k in range(3000):
        t = k * T
        u = 0.8 * math.sin(2 * math.pi * 1.5 * t) + 0.3 * math.sin(2 * math.pi * 7.0 * t)
        v = 0.01 * math.cos(2 * math.pi * 1.1 * t)
        force = g_true * G * xv - kv * v + 42.0 + rng.normal(0.0, 0.1)
        est.update(force, u, v)
        xv = a * xv + (1.0 - a) * c.ks * u
    assert_allclose(est.gain, g_true, rtol=0.02)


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
    the adaptation the monitor trips at the start and the fallback leaves ~4.7 N; with it ~0.1 N."""
    ms = "flow_pressure_coeff_m3_per_s_Pa=2.6"
    off = _max_error(_off(cfg), "paper", ms)
    on = _max_error(cfg, "paper", ms)          # the default
    assert off > 3.0
    assert on < 0.3


def test_nominal_paper_unchanged_by_the_adaptation(cfg):
    base = run_closed_loop(_off(cfg), get_scenario("paper"), "adaptive", duration_s=3.0).metrics["max_abs_error_N"]
    on = run_closed_loop(cfg, get_scenario("paper"), "adaptive", duration_s=3.0).metrics["max_abs_error_N"]
    assert on <= 1.1 * base


def test_batch_loop_refuses_it(cfg):
    el = BatchElement(cfg, get_scenario("paper"), None, 1.0)
    assert "gain_adaptation" in unsupported(el)
    assert unsupported(BatchElement(_off(cfg), get_scenario("paper"), None, 1.0)) == ""


def test_gain_initial_outside_the_clip_is_refused(cfg):
    from lepex_ros.core.params import ParameterError
    with pytest.raises(ParameterError, match="gain_initial"):
        cfg.replace(**{"controller.gain_initial": 0.5})      # below the default gain_min 1


def test_the_default_only_lowers_the_voltage(cfg):
    """gain_min 1 (the default): a truth weaker than the model (`robust`: g ~ 0.43) leaves the loop as
    without the adaptation, bit for bit; the map's g never goes below 1."""
    robust = get_scenario("robust")
    on = run_closed_loop(cfg, robust, "adaptive", duration_s=1.5).trace
    off = run_closed_loop(_off(cfg), robust, "adaptive", duration_s=1.5).trace
    assert np.array_equal(on["u_V"], off["u_V"]) and np.array_equal(on["force_N"], off["force_N"])
