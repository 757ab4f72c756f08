"""Safe adaptation of the controller NN (issue 13, item 3), stepped in samples.

Projection onto the weight ball, the dead zone on the adaptation error, the oscillation monitor
(freeze, decay, robust fallback) and its report in the controller component's status; and the
mismatch cases of the issue on short closed-loop runs (3 s each, ~0.6 s wall).
"""
import functools
import math
from pathlib import Path

import numpy as np
import pytest

from lepex_ros.core.components.controller import WARN, ControllerComponent
from lepex_ros.core.controllers import AdaptiveBackstepping, ControlInput, OscillationMonitor, _NnCompensator
from lepex_ros.core.mismatch import Mismatch, apply
from lepex_ros.core.model import coefficients
from lepex_ros.core.params import load_config
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.core.sim import run_closed_loop
from lepex_ros.nodes.force_controller import SAFETY_SPECS

T = 1e-3
# issue 13: the controller's and observer's model vs an eq. (1) truth (`paper`)
MISMATCH = "bulk_modulus_Pa=0.5,flow_gain_m3_per_s_A=1.5,flow_pressure_coeff_m3_per_s_Pa=0.4,valve_time_constant_s=1.5"
VALVE = "valve_time_constant_s=2,valve_gain_A_per_V=0.7"


@pytest.fixture
def cfg(repo_root):
    return load_config(repo_root / "config" / "paper_rig.yaml")


def _nn(cfg, **over):
    cf = cfg.replace(**{"controller.nn_enabled": True, **over})
    c = coefficients(cf.plant)
    nn = _NnCompensator(cf.controller, cf.controller.spool_range_A, T, c.n3 / (c.n1 * c.ks))
    nn.reset()
    return nn, c


# ----------------------------------------------------------------- projection
@pytest.mark.parametrize("radius", [0.1, 0.02])
def test_projection_holds_the_weight_norm(cfg, radius):
    """A one-signed 1 V error drives eq. (20) towards |W| = |S| e / sigma ~ 60 V; the projection
    keeps |W| <= radius at every sample (and the NN term <= 1.78 radius); without it the norm
    goes far past the radius."""
    nn, _ = _nn(cfg, **{"controller.nn_weight_radius_V": radius})
    rng = np.random.default_rng(5)
    peak = peak_out = 0.0
    for _ in range(3000):
        out = nn.output(rng.uniform(-0.0154, 0.0154), rng.uniform(-8000.0, 8000.0))
        nn.adapt(1.0)
        peak, peak_out = max(peak, nn.weight_norm()), max(peak_out, abs(out))
    assert peak <= radius * (1 + 1e-12)
    assert nn.weight_norm() == pytest.approx(radius, rel=1e-9)   # on the boundary: the error pushes outwards
    assert nn.projections > 2900
    assert peak_out <= 1.78 * radius
    free, _ = _nn(cfg, **{"controller.nn_weight_radius_V": 0.0})
    for _ in range(3000):
        free.output(rng.uniform(-0.0154, 0.0154), rng.uniform(-8000.0, 8000.0))
        free.adapt(1.0)
    assert free.weight_norm() > 20 * radius


# ----------------------------------------------------------------- dead zone
def test_dead_zone_stops_learning_on_pure_noise(cfg):
    """Force-error noise bounded inside the dead zone (0.3 N) does not move W0 = 0 at all; the same
    noise without the dead zone does; an error beyond it learns only the part beyond it."""
    dz = 0.3
    nn, c = _nn(cfg, **{"controller.nn_dead_zone_N": dz})
    free, _ = _nn(cfg, **{"controller.nn_dead_zone_N": 0.0})
    v_per_N = c.n3 / (c.n1 * c.ks)
    rng = np.random.default_rng(11)
    for _ in range(5000):
        x, a = rng.uniform(-0.0154, 0.0154), rng.uniform(-8000.0, 8000.0)
        e_V = rng.uniform(-0.999 * dz, 0.999 * dz) * v_per_N
        for m in (nn, free):
            m.output(x, a)
            m.adapt(e_V)
    assert np.all(nn.W == 0.0)
    assert free.weight_norm() > 1e-5
    # 0.5 N of error with a 0.3 N dead zone learns as 0.2 N does without one
    a, b = _nn(cfg, **{"controller.nn_dead_zone_N": dz})[0], _nn(cfg, **{"controller.nn_dead_zone_N": 0.0})[0]
    for m, e in ((a, 0.5), (b, 0.2)):
        m.output(1e-3, 100.0)
        m.adapt(e * v_per_N)
    np.testing.assert_allclose(a.W, b.W, rtol=1e-12, atol=0)
    assert a.weight_norm() > 0


# ----------------------------------------------------------------- oscillation monitor
def test_monitor_ignores_noise_and_steps_and_trips_on_an_oscillation(cfg):
    cp = cfg.controller
    mon = OscillationMonitor(cp, T)
    rng = np.random.default_rng(3)
    k = 0
    for _ in range(3000):                        # `robust`-like noise on F_L (0.16 N std): steps ~0.23 N
        assert not mon(rng.normal(0.0, 0.16), k * T)
        k += 1
    for i in range(500):                         # a 120 N reference step and its decay: one large step
        assert not mon(120.0 * math.exp(-i / 5.0) + rng.normal(0.0, 0.16), k * T)
        k += 1
    for i in range(300):                         # a +-49 N error at 296 Hz (the mismatch case)
        if mon(49.0 * math.sin(2 * math.pi * 296.0 * i * T), k * T):
            break
        k += 1
    else:
        raise AssertionError("the monitor did not trip")
    assert i < 20                                 # within 20 ms
    assert "oscillation" in mon.reason and "Hz" in mon.reason
    assert mon(0.0) is True                       # latched
    mon.reset(hard=True)
    assert mon.reason == "" and not mon(0.0)
    # off: never trips
    off = OscillationMonitor(cfg.replace(**{"controller.oscillation_step_N": 0.0,
                                            "controller.oscillation_swing_N": 0.0}).controller, T)
    assert not any(off(49.0 * math.sin(2 * math.pi * 296.0 * i * T)) for i in range(300))


def test_swing_detector_counts_an_oscillation_slower_than_the_sample_rate(cfg):
    """A +-5 N error at 125 Hz (the NN limit cycle of campaign sample 193, below): its per-sample steps
    are small at the peaks, so the step rule alone never counts it; the swing rule (beyond +-2 N about
    the mean, alternating) trips within 30 ms. Neither trips on sensor noise, a reference step's
    decay or a slow, large tracking error (+-8 N at 5 Hz: a gait reference's error in a bad sample)."""
    cp = cfg.controller
    assert cp.oscillation_swing_N == 2.0                              # on by default
    steps_only = cfg.replace(**{"controller.oscillation_swing_N": 0.0}).controller

    def osc(i):
        return 5.0 * math.sin(2 * math.pi * 125.0 * i * T + 0.3)

    mon = OscillationMonitor(steps_only, T)
    assert not any(mon(osc(i), i * T) for i in range(300))
    mon = OscillationMonitor(cp, T)
    trip = next(i for i in range(300) if mon(osc(i), i * T))
    assert trip < 30 and "swings beyond +-2 N" in mon.reason
    rng = np.random.default_rng(4)
    quiet = OscillationMonitor(cp, T)
    k = 0
    for _ in range(3000):                         # noise on F_L as on `robust`
        assert not quiet(rng.normal(0.0, 0.16), k * T)
        k += 1
    for i in range(500):                          # a 120 N step's decay
        assert not quiet(120.0 * math.exp(-i / 5.0) + rng.normal(0.0, 0.16), k * T)
        k += 1
    for i in range(3000):                         # slow and large: not an oscillation
        assert not quiet(8.0 * math.sin(2 * math.pi * 5.0 * i * T) + rng.normal(0.0, 0.16), k * T)
        k += 1
    # a trip resets the swing state: a hard reset starts counting afresh
    mon.reset(hard=True)
    assert mon.reason == "" and mon._side == 0 and not mon(0.0)


def _oscillating_input(k: int) -> ControlInput:
    inp = ControlInput()
    inp.time_s = k * T
    inp.force_N = inp.force_hat_N = 316.25 + 30.0 * (1 if k % 2 else -1)   # 500 Hz, +-30 N
    inp.spool_hat_A = 0.0
    return inp


def test_controller_freezes_decays_then_falls_back_and_the_component_reports_it(cfg):
    """Stepped in samples through the component's own law: an injected oscillation freezes the NN
    (W decays to 0), a second one after 3 nn_freeze_decay_s switches to the fallback gains;
    status() says so (WARN, adaptation_frozen, the reason, robust_fallback) and ~/reset clears it."""
    cf = cfg.replace(**{"controller.weight_init_max": 0.01})     # non-zero weights to watch decay
    comp = ControllerComponent()
    comp.configure(cf, get_scenario("paper"), "adaptive", {s.key: s.default for s in SAFETY_SPECS})
    ctrl = comp.loop.ctrl
    assert isinstance(ctrl, AdaptiveBackstepping)
    level, _, values = comp.status()
    assert values["adaptation_frozen"] is False and values["adaptation_freeze_reason"] == "none"
    k_nominal = (ctrl._kf, ctrl._kx)
    w0 = ctrl.nn.weight_norm()
    k = 0
    while not ctrl.adaptation_frozen:
        ctrl.compute(_oscillating_input(k))
        k += 1
        assert k < 100
    assert not ctrl.fallback
    for _ in range(int(3 * cf.controller.nn_freeze_decay_s / T) - 1):   # the decay; the monitor waits
        ctrl.compute(_oscillating_input(k))
        k += 1
    assert not ctrl.fallback
    assert ctrl.nn.weight_norm() < 0.06 * w0                               # exp(-3) = 0.05
    while not ctrl.fallback:
        ctrl.compute(_oscillating_input(k))
        k += 1
        assert k < 300
    assert (ctrl._kf, ctrl._kx) == ctrl._k_fallback != k_nominal
    # on the fallback the NN adapts again (controller.fallback_nn_relearn), the monitor watching it
    level, message, values = comp.status()
    assert level == WARN and message.startswith("controller on the robust fallback after oscillation")
    assert values["adaptation_frozen"] is False and values["robust_fallback"] is True
    for _ in range(int(3 * cf.controller.nn_freeze_decay_s / T) - 1):   # the monitor waits again
        ctrl.compute(_oscillating_input(k))
        k += 1
        assert not ctrl.adaptation_frozen
    while not ctrl.adaptation_frozen:                                      # still oscillating: frozen for good
        ctrl.compute(_oscillating_input(k))
        k += 1
        assert k < 500
    level, message, values = comp.status()
    assert level == WARN and message.startswith("controller NN adaptation frozen: oscillation")
    assert values["adaptation_frozen"] is True and values["robust_fallback"] is True
    assert "oscillation at t = " in values["adaptation_freeze_reason"]
    assert "relearning on the robust fallback" in values["adaptation_freeze_reason"]
    assert "robust fallback" in values["adaptation_freeze_reason"]
    for _ in range(200):                                                   # latched: nothing more happens
        ctrl.compute(_oscillating_input(k))
        k += 1
    assert ctrl.adaptation_frozen and ctrl.fallback and ctrl._rearm_s == math.inf
    comp.reset(keep_weights=False)
    _, _, values = comp.status()
    assert values["adaptation_frozen"] is False and values["robust_fallback"] is False
    assert (comp.loop.ctrl._kf, comp.loop.ctrl._kx) == k_nominal


# ----------------------------------------------------------------- closed loop, the cases
# The law as it was on 2026-12-24 at 13:50 UTC, before the leakage rescheduling, the tied loop-gain
# regressors, the order-1 residual regression, the design valve time constant, the rate start, the
# observer NN off, the new hold poles, the NN dead zone, the swing detector and the NN's delay compensation: the cases below then oscillate or saturate, which is what the
# safety mechanisms (the monitor, the fallback, the NN input clip, relearning) are tested on; the tests
# also check what today's default makes of each case.
BEFORE = {"controller__design_tau_factor": 1.0, "controller__gain_regressors": "separate",
          "controller__leakage_schedule": False, "controller__residual_regression_order": 2,
          "controller__hold_pole_fast_rad_s": 2000.0, "controller__hold_pole_slow_rad_s": 200.0,
          "observer__nn_output_scale": 1e-3, "loop__start_blend_min_rate_N_s": 1e9,
          "controller__nn_dead_zone_N": 0.0, "controller__oscillation_swing_N": 0.0,
          "controller__nn_delay_compensation": False}


@functools.lru_cache(maxsize=None)
def _run(model_scale: str, **over) -> dict:
    cfg = load_config("config/paper_rig.yaml")
    if over:
        cfg = cfg.replace(**{k.replace("__", "."): v for k, v in over.items()})
    a = apply(cfg, get_scenario("paper"), Mismatch.parse(model_scale))
    return run_closed_loop(a.cfg, a.scenario, "adaptive", duration_s=3.0).metrics   # window t >= 1 s


@pytest.fixture(autouse=True)
def _repo_cwd(repo_root, monkeypatch):
    monkeypatch.chdir(repo_root)


def test_mismatch_case_nn_no_worse_than_without():
    """Bulk 0.5, Kq 1.5, Kc 0.4, tau 1.5: the NN used to set up a +-49 N, 296 Hz oscillation
    (44.4 N here with the monitor off, projection on) against 5.63 N without the NN; the monitor
    freezes and decays it: within 1 % of NN off."""
    on, off = _run(MISMATCH, **BEFORE), _run(MISMATCH, controller__nn_enabled=False, **BEFORE)
    unmonitored = _run(MISMATCH, controller__oscillation_step_N=0.0, **BEFORE)
    assert on["max_abs_error_N"] <= 1.01 * off["max_abs_error_N"]
    assert unmonitored["max_abs_error_N"] > 3 * off["max_abs_error_N"]
    assert on["controller_weight_norm"] < 1e-6       # frozen and decayed
    # today's default: no oscillation to freeze; the NN is what holds the case (3 s: 0.116 N vs 3.56 N off)
    now, now_off = _run(MISMATCH), _run(MISMATCH, controller__nn_enabled=False)
    assert now["max_abs_error_N"] <= 0.5 * now_off["max_abs_error_N"] and now["max_abs_error_N"] < 2.0


def test_valve_mismatch_stable_with_the_fallback():
    """Model tau 2x, k_s 0.7x: the nominal law saturates (1272 N); the fallback holds 1.6 N (<= 5 N)."""
    m = _run(VALVE, **BEFORE)
    assert m["max_abs_error_N"] <= 5.0 and m["rms_error_N"] < 2.0
    nofb = _run(VALVE, controller__robust_fallback=False, **BEFORE)
    assert nofb["max_abs_error_N"] > 100.0
    # today's default holds it without the fallback (3 s: 0.044 N; the tied regressors and the design tau)
    now = _run(VALVE, controller__robust_fallback=False)
    assert now["max_abs_error_N"] < 1.0


# the box the samples below were found in (the shipped box was widened on 2026-12-24; its draws differ)
FORMER_BOX = Path(__file__).parent / "data" / "uncertainty_box_2026-12-24.yaml"


def _campaign_sample(shipped_box, index: int, **over) -> dict:
    """Sample ``index`` of the 32-sample campaign of the former shipped box (seed 1), 3 s, as `lepex campaign` runs it."""
    shipped_box = FORMER_BOX
    from lepex_ros.app.campaign import load_box, draw_samples

    s = draw_samples(load_box(shipped_box), 32, 1)[index - 1]
    assert s.reference == "scenario" and s.noise_seed is not None
    cfg = load_config("config/paper_rig.yaml").replace(**{"sensors.seed": s.noise_seed},
                                                     **{k.replace("__", "."): v for k, v in over.items()})
    a = apply(cfg, get_scenario("robust"), s.mismatch(cfg))
    return run_closed_loop(a.cfg, a.scenario, "adaptive", duration_s=3.0).metrics


def test_campaign_sample_20_nn_no_worse_than_without(shipped_box):
    """Campaign sample 20 (model beta 1.44x, Kq 1.23x, truth Coulomb friction 156 N, 60 kg): the NN
    carries ~0.026 V at the sine's negative peak; an error excursion moved its input alpha_1 =
    -K1 z_1 + r' off the learnt support, its output fell to 0 and the error grew to 43.4 N (24.9 N with
    the NN off). With z_1 clipped to +-10 N in the NN's input: 15.3 N (docs/results.md)."""
    on = _campaign_sample(shipped_box, 20, **BEFORE)
    off = _campaign_sample(shipped_box, 20, controller__nn_enabled=False, **BEFORE)
    unclipped = _campaign_sample(shipped_box, 20, controller__nn_input_error_clip_N=0.0, **BEFORE)
    assert on["max_abs_error_N"] <= 0.8 * off["max_abs_error_N"]
    assert unclipped["max_abs_error_N"] > 1.5 * off["max_abs_error_N"]
    now = _campaign_sample(shipped_box, 20)         # today's default: NN no worse than off
    assert now["max_abs_error_N"] <= _campaign_sample(shipped_box, 20, controller__nn_enabled=False)["max_abs_error_N"]


def test_nn_relearning_on_the_fallback(shipped_box):
    """Campaign sample 8 of the former shipped box (seed 1; `gait`, model tau 1.62x / k_s 0.76x times robust's):
    the nominal law oscillates at the start, the monitor freezes the NN, then falls back (~0.18 s). With
    the NN frozen on the fallback 20.93 N (NN off 20.70 N); adapting again there (the monitor watching)
    5.46 N (3 s, t >= 1 s; docs/results.md)."""
    from lepex_ros.app.campaign import RunTask, draw_samples, load_box, run_one

    box = load_box(FORMER_BOX)
    s = draw_samples(box, 32, 1)[7]
    cfg = load_config("config/paper_rig.yaml").replace(**{k.replace("__", "."): v for k, v in BEFORE.items()})
    on = run_one(RunTask(s, "full", cfg, box.scenario, 3.0, 0.01))
    frozen = run_one(RunTask(s, "full", cfg.replace(**{"controller.fallback_nn_relearn": False}), box.scenario, 3.0, 0.01))
    off = run_one(RunTask(s, "controller_nn_off", cfg, box.scenario, 3.0, 0.01))
    assert on["stable"] and on["max_abs_error_N"] <= 0.4 * off["max_abs_error_N"], (on, off)
    assert frozen["max_abs_error_N"] > 0.9 * off["max_abs_error_N"]


def _shipped_sample_193(**over):
    """Sample 193 of the shipped campaign (seed 1; `multisine`, model K_c 7.2x, tau 0.76x, truth Coulomb
    friction 277 N) with its noise seed + 1000, as `lepex campaign` runs it, 3 s."""
    import dataclasses

    from lepex_ros.app.campaign import RunTask, draw_samples, load_box, run_one

    box = load_box("config/uncertainty_box.yaml")
    s = draw_samples(box, 256, 1)[192]
    assert s.index == 193 and s.reference == "multisine"
    s = dataclasses.replace(s, noise_seed=s.noise_seed + 1000)
    cfg = load_config("config/paper_rig.yaml")
    cfg = cfg.replace(**{k.replace("__", "."): v for k, v in over.items()}) if over else cfg
    return run_one(RunTask(s, "full", cfg, box.scenario, 3.0, 0.01))


def test_the_swing_detector_stops_the_nn_limit_cycle_of_sample_193():
    """The learnt NN map, at its projection radius, acts as a steep feedback of the force error through
    its input alpha_1 = -K1 z_1 + r' and holds a +-5 N, 125 Hz limit cycle from the start: 6.65 N with
    the step rule alone against 0.79 N with the NN off. The swing rule freezes the NN at 0.118 s:
    0.68 N (docs/results.md, "The NN's own feedback"). As found, without the NN's delay compensation:
    with it the limit cycle (a feedback through alpha_1, not the adaptation's integral action) is still
    there, and both rules trip on it (swing at 0.084 s, steps alone at 0.117 s)."""
    as_found = {"controller__nn_delay_compensation": False}
    on, steps_only = _shipped_sample_193(**as_found), _shipped_sample_193(controller__oscillation_swing_N=0.0, **as_found)
    off = _shipped_sample_193(controller__nn_enabled=False)
    assert steps_only["max_abs_error_N"] > 5.0 * off["max_abs_error_N"]
    assert on["max_abs_error_N"] <= off["max_abs_error_N"]
    assert _shipped_sample_193()["max_abs_error_N"] <= off["max_abs_error_N"]      # today's default


# ----------------------------------------------------------------- the NN's delay compensation
@pytest.mark.parametrize("delay", [1, 2])
def test_delay_compensation_term_is_what_the_nns_past_outputs_still_do_over_the_delay(cfg, delay):
    """The term added to eq. (20)'s error at t_k is y(t_k+d) - y(t_k), y the NN's own contribution to F_L
    through the model's sampled closed loop (exact step of eq. (1), the voltages committed for the
    delay, the nominal feedback's reaction). Checked against that closed loop built as one augmented
    state matrix, driven by a random sequence of NN outputs (the future outputs do not reach y(t_k+d))."""
    law = AdaptiveBackstepping(cfg.plant, cfg.controller, T, delay_samples=delay)
    phi, g = law.lin.phi, law.lin.gu
    k = np.array([law._kf, law._kx])
    n = 2 + delay                       # [F, x_v, q_0 .. q_d-1], q_0 applied over [t_k, t_k+1)
    A, B = np.zeros((n, n)), np.zeros(n)
    A[:2, :2], A[:2, 2] = phi, g
    for i in range(delay - 1):
        A[2 + i, 3 + i] = 1.0
    pred = np.zeros((2, n))             # the state at t_k+d from the state at t_k
    pred[:, :2] = np.linalg.matrix_power(phi, delay)
    for i in range(delay):
        pred[:, 2 + i] = np.linalg.matrix_power(phi, delay - 1 - i) @ g
    A[n - 1] = -k @ pred
    B[n - 1] = 1.0
    rng = np.random.default_rng(3)
    v = rng.uniform(-0.02, 0.02, 400)   # V, the NN's outputs
    z, y = np.zeros(n), []
    for vk in v:
        y.append(z[0])
        z = A @ z + B * vk
    got = []
    for vk in v:
        law.nn.output_V = vk
        got.append(law._nn_delay_step())
    want = np.array(y[delay:]) - np.array(y[:-delay])
    np.testing.assert_allclose(got[:len(want)], want, rtol=1e-9, atol=1e-12 * np.abs(want).max())
    assert np.abs(want).max() > 1e-3                     # the term is not trivially 0 (N)


def _shipped_sample(index: int, variant: str = "full", **over) -> dict:
    """Sample ``index`` of the shipped campaign (seed 1, 256 samples), as `lepex campaign` runs it, 10 s."""
    from lepex_ros.app.campaign import RunTask, draw_samples, load_box, run_one

    box = load_box("config/uncertainty_box.yaml")
    s = draw_samples(box, 256, 1)[index - 1]
    assert s.index == index
    cfg = load_config("config/paper_rig.yaml")
    cfg = cfg.replace(**{k.replace("__", "."): v for k, v in over.items()}) if over else cfg
    return run_one(RunTask(s, variant, cfg, box.scenario, 10.0, 0.01))


def test_delay_compensation_damps_the_nns_ringing_and_keeps_its_help():
    """Shipped campaign sample 111 (`multisine`; model Kq 0.78x, K_c 3.9x, beta 1.9x, k_s 0.81x; truth
    Coulomb friction 147 N): learning from the measured error alone, the NN's integral action rings at
    ~60 Hz, and the friction's kick at a velocity reversal (7.45 s) reaches 1.64 N (NN off 0.92 N); with
    the compensation 1.31 N. Sample 21 (NN off 9.1 N) keeps what the NN gives it (1.26 -> 1.22 N)."""
    on, plain = _shipped_sample(111), _shipped_sample(111, controller__nn_delay_compensation=False)
    assert on["max_abs_error_N"] <= 0.85 * plain["max_abs_error_N"], (on, plain)
    helped, helped_off = _shipped_sample(21), _shipped_sample(21, "controller_nn_off")
    assert helped["max_abs_error_N"] <= 0.2 * helped_off["max_abs_error_N"], (helped, helped_off)
