"""The one parameter schema: every tunable value, with type, unit, range and the paper's source.

Each parameter group is a frozen dataclass whose fields carry their schema in ``metadata``
(declared once, here). The same declarations drive YAML loading (:func:`load_config`), ROS
parameter declaration (``lepex_ros.ros.params`` builds descriptors from :func:`iter_schema`)
and runtime ``set_parameters`` validation (:func:`validate_value`, :func:`check_constraints`).

Flat keys are ``group.field``, e.g. ``plant.bulk_modulus_Pa``; YAML nests them by group.

Interpretations of the paper (Table 2 and the text) are written next to the fields; see also
``docs/interpretation.md``.
"""
from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping

import yaml


class _Loader(yaml.SafeLoader):
    """SafeLoader that reads ``1.5e9`` as a float (YAML 1.2 and ROS's parser do; PyYAML's 1.1 does not)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                   |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                   |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                   |[-+]?\.(?:inf|Inf|INF)
                   |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def yaml_load(text: str):
    """Parse YAML with :class:`_Loader`."""
    return yaml.load(text, Loader=_Loader)


FILE_KEY = "<file>"      # ParameterError.key when the problem is the file, not one of its keys


class ParameterError(ValueError):
    """A parameter value, key or file is invalid.

    The message names the source (file), the key, the offending value and the allowed range.
    """

    def __init__(self, source: str, key: str, value: Any, allowed: str, problem: str = "invalid value"):
        self.source, self.key, self.value, self.allowed, self.problem = source, key, value, allowed, problem
        if key == FILE_KEY and value is None:     # the file itself: there is no value to show
            super().__init__(f"{source}: {problem}; expected: {allowed}")
        else:
            super().__init__(f"{source}: {key}: {problem}: got {value!r}; allowed: {allowed}")


def P(default, unit: str, lo: float | None = None, hi: float | None = None, doc: str = "",
      paper: str = "", lo_open: bool = False, choices: tuple | None = None, required: bool = False,
      runtime: bool = True):
    """Declare one schema field: default, unit, closed range [lo, hi] (``lo_open`` makes lo exclusive)."""
    meta = dict(unit=unit, lo=lo, hi=hi, doc=doc, paper=paper, lo_open=lo_open, choices=choices,
                required=required, runtime=runtime)
    if isinstance(default, (list, tuple)):
        return field(default_factory=lambda d=tuple(default): d, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class PlantParams:
    """Electro-hydraulic ankle actuator (Table 2 with the unit readings of docs/interpretation.md)."""

    bulk_modulus_Pa: float = P(1.517e9, "Pa", 1e7, 1e11, "effective bulk modulus beta", "Table 2 (unit '(s-1)' read as Pa)", lo_open=True, required=True)
    density_kg_m3: float = P(830.4, "kg/m^3", 100.0, 2000.0, "hydraulic fluid density rho", "Table 2", required=True)
    supply_pressure_Pa: float = P(5.5e6, "Pa", 1e5, 5e7, "supply pressure p_s", "Table 2 P_L = 5.5 MPa read as p_s", required=True)
    area_A_m2: float = P(3.25e-4, "m^2", 1e-6, 1e-1, "piston area, chamber A (cap side) A1", "Table 2", lo_open=True, required=True)
    area_B_m2: float = P(2.1e-4, "m^2", 1e-6, 1e-1, "annulus area, chamber B (rod side) A2", "Table 2", lo_open=True, required=True)
    flow_gain_m3_per_s_A: float = P(18.2e-3, "m^3/(s A)", 1e-6, 10.0, "valve flow gain Kq, x_v as equivalent current", "Table 2 K_q", lo_open=True, required=True)
    valve_gain_A_per_V: float = P(1.54e-3, "A/V", 1e-6, 1.0, "valve DC gain k_s from voltage to x_v", "Table 2 k_s = 1.54 '(m/Ma)' read as 1.54 mA/V", lo_open=True, required=True)
    valve_time_constant_s: float = P(3.5e-3, "s", 1e-5, 1.0, "spool time constant tau", "Table 2", lo_open=True, required=True)
    flow_pressure_coeff_m3_per_s_Pa: float = P(2.0e-11, "m^3/(s Pa)", 0.0, 1e-8, "valve null leakage / flow-pressure coefficient K_c", "Table 2", required=True)
    leakage_m3_per_s_Pa: float = P(2.0e-14, "m^3/(s Pa)", 0.0, 1e-8, "cylinder internal + external leakage C_in + C_ec", "Table 2", required=True)
    viscous_friction_N_s_per_m: float = P(1.0e4, "N s/m", 0.0, 1e7, "piston viscous friction F_V", "Table 2", required=True)
    coulomb_friction_N: float = P(4.0, "N", 0.0, 1e5, "piston Coulomb friction F_C", "Table 2", required=True)
    coulomb_smoothing_m_per_s: float = P(1e-3, "m/s", 1e-6, 1.0, "velocity scale of tanh-smoothed Coulomb friction", "assumed", lo_open=True)
    mass_kg: float = P(40.0, "kg", 0.01, 1000.0, "mass m of the driven segment", "Table 2", lo_open=True, required=True)
    mass_center_m: float = P(0.1, "m", 0.0, 2.0, "distance r of the mass centre from the ankle axis", "assumed (paper silent)", lo_open=True, required=True)
    gravity_m_s2: float = P(9.81, "m/s^2", 0.0, 20.0, "gravitational acceleration g", "eq. (1)")
    initial_volume_m3: float = P(2.0e-5, "m^3", 1e-8, 1e-2, "V0: mean chamber volume at the neutral position", "assumed (paper silent)", lo_open=True, required=True)
    dead_length_m: float = P(0.23, "m", 0.01, 2.0, "cylinder dead (fully retracted) length", "Table 2", lo_open=True, required=True)
    stroke_m: float = P(0.1016, "m", 1e-3, 2.0, "cylinder stroke", "Table 2", lo_open=True, required=True)
    neutral_length_m: float = P(0.28, "m", 0.01, 4.0, "cylinder pin-to-pin length l0 at the neutral joint angle", "Table 2 l_0", lo_open=True, required=True)
    moment_arm_m: float = P(0.05, "m", 1e-3, 1.0, "moment arm M at the neutral angle (lever perpendicular to the cylinder there)", "assumed", lo_open=True, required=True)
    valve_voltage_limit_V: float = P(10.0, "V", 0.1, 100.0, "valve input saturation |u| <= limit", "assumed", required=True)
    joint_angle_limit_rad: float = P(0.6, "rad", 0.01, 3.0, "mechanical joint range +- (plant clamps the stroke ends)", "assumed")


@dataclass(frozen=True)
class ObserverParams:
    """RBF-NN state observer, eq. (8) with update law (11); Table 1."""

    neurons: int = P(16, "", 1, 4096, "hidden neurons of the RBF net (a 4 x 2 x 2 grid over F_L, x_v, u for 16)", "Table 1")
    learning_rate: float = P(45.0, "1/s", 0.0, 1e6, "eta in eq. (11)", "Table 1")
    damping: float = P(1.5, "1/(N s)", 0.0, 1e6, "theta in eq. (11): e-modification gain", "Table 1")
    weight_init_max: float = P(0.3, "", 0.0, 100.0, "initial weights uniform in [0, max]", "Table 1")
    seed: int = P(1, "", 0, 2**31 - 1, "seed of the initial weights", "")
    pole_fast_rad_s: float = P(12000.0, "rad/s", 1.0, 1e5, "faster pole of A - L C (sets L)", "eq. (4): A - LC Hurwitz", lo_open=True)
    pole_slow_rad_s: float = P(4000.0, "rad/s", 1.0, 1e5, "slower pole of A - L C (sets L)", "eq. (4)", lo_open=True)
    disturbance_pole_rad_s: float = P(4000.0, "rad/s", 0.0, 1e5, "pole of the extended lumped-residual state(s) of dF_L/dt (0: off, the paper's observer as printed)", "extension")
    disturbance_order: int = P(1, "", 1, 2, "1: residual held per sample; 2: residual and its rate (tracks ramps: lag error ~ (w/p)^2)", "extension")
    nn_output_scale: float = P(0.0, "", 0.0, 1e3, "gain on the NN term of eq. (8) in normalised units (1 = as printed; W0 ~ U[0, 0.3] then biases x_v_hat by ~3e-5 A, i.e. ~10 N of force); 0, the default: the NN term and eq. (11) off, because measured it does not earn its place (at 1e-3, the default before 2026-12-24 15:00 UTC: the shipped campaign 0.957 success, p95 1.81 N against 0.961, 1.73 N with it off; docs/interpretation.md, 'Observer NN that learns')", "interpretation of eq. (7)")
    force_range_N: float = P(400.0, "N", 1.0, 1e6, "half range of F_L spanned by the RBF centres", "", lo_open=True)
    residual_learning_rate: float = P(0.0, "1/s", 0.0, 1e4, "> 0: the NN's force row learns the lumped residual state d instead of following eq. (11) (0, the default: eq. (11) as printed; measured not to earn its place, docs/results.md); the NLMS rate eta_r (RLS: any value > 0 switches it on). Needs disturbance_pole_rad_s > 0", "interpretation of eq. (8), (11) (issue 13 item 4)")
    residual_dead_zone_N_s: float = P(100.0, "N/s", 0.0, 1e9, "no residual learning while |d| <= this (`paper`'s exact model leaves |d| <= 62 N/s after start-up)", "safe adaptation")
    residual_weight_max: float = P(100.0, "", 0.0, 1e6, "projection bound on the norm of the NN's learnt force row (units of n3 * force_range_N)", "safe adaptation", lo_open=True)
    residual_velocity_range_m_s: float = P(0.0, "m/s", 0.0, 10.0, "0: the NN's inputs are (F_L, x_v, u) as eq. (7); > 0: (F_L, x_v, x_c') with this half range of x_c' spanned by the RBF centres", "interpretation of eq. (7) (issue 13 item 4)")
    residual_spool_range_A: float = P(0.0, "A", 0.0, 1.0, "half range of x_v spanned by the RBF centres (0: k_s u_max as eq. (11)'s normalisation)", "interpretation of eq. (7) (issue 13 item 4)")
    residual_memory_s: float = P(0.0, "s", 0.0, 1e4, "0: the NN's force row learns by NLMS at residual_learning_rate; > 0: by recursive least squares with this forgetting time", "interpretation of eq. (11) (issue 13 item 4)")
    residual_rls_p0: float = P(100.0, "", 0.0, 1e9, "initial (and cap of the mean) RLS weight covariance, normalised weights^2", "", lo_open=True)
    measurement_noise_std_N: float = P(0.0, "N", 0.0, 1e4, "F_L measurement noise std the observer gain is designed for (robust's sensors: 0.1664 N, observer.force_noise_std_N): 0, the default: the configured poles; > 0: the steady-state Kalman gain (solve_discrete_are) for it and disturbance_walk (measured: quieter holds, worse tracking, docs/results.md)", "noise-aware bandwidth (issue 13 item 6)")
    disturbance_walk: float = P(1e4, "N/s/sqrt(s)", 0.0, 1e12, "random-walk intensity of the lumped residual (order 2: of its rate, N/s^2/sqrt(s)) in the Kalman design (measurement_noise_std_N > 0)", "noise-aware bandwidth", lo_open=True)
    start_at_rest: bool = P(True, "", doc="the first measurement is taken at rest: x_v_hat = k_s u of the held voltage and the lumped residual from F_L' = 0 there (bumpless start); false: the model's holding opening and a zero residual", paper="interpretation (the paper starts at zero)")


@dataclass(frozen=True)
class ControllerParams:
    """Adaptive RBF-NN backstepping force controller, eq. (14), (18), (20); Table 1."""

    neurons: int = P(256, "", 1, 65536, "hidden neurons (a square grid over x_v_hat, alpha_1)", "Table 1")
    adaptation_gain: float = P(100.0, "1/s", 0.0, 1e6, "Gamma in eq. (20)", "Table 1 Gamma_1 = Gamma_2")
    sigma: float = P(0.02, "", 0.0, 100.0, "sigma-modification in eq. (20)", "Table 1 sigma_1 = sigma_2")
    weight_init_max: float = P(0.0, "V", 0.0, 100.0, "initial weights uniform in [0, max]; Table 1 prints 0.2, measured to set up a +-20 N oscillation on `paper` (docs/results.md)", "Table 1 (deviation)")
    nn_enabled: bool = P(True, "", doc="add the NN term W_c^T S_2(Z) of eq. (18) with update (20)", paper="eq. (18), (20)")
    seed: int = P(2, "", 0, 2**31 - 1, "seed of the initial weights", "")
    K1: float = P(585.0, "1/s", 0.0, 1e6, "virtual-control gain K_1, eq. (14)", "Table 1", lo_open=True)
    K2: float = P(24.0, "1/s", 1.0, 1e6, "gain K_2, eq. (18)", "Table 1; Theorem 2 needs K_2 > 1", lo_open=True)
    feedback_pole_fast_rad_s: float = P(4000.0, "rad/s", 0.0, 1e5, "faster closed-loop error pole of the sampled law; 0 with the slow one 0: the poles of eq. (15), from K1, K2", "sampled-data design")
    feedback_pole_slow_rad_s: float = P(600.0, "rad/s", 0.0, 1e5, "slower closed-loop error pole of the sampled law (see fast)", "sampled-data design")
    feedforward: str = P("flat", "", choices=("exact", "flat"), doc="'exact': one-step model inverse of the sampled eq. (1); 'flat': continuous flat-output inverse of eq. (1) at mid-interval", paper="sampled-data design")
    residual_filter_rad_s: float = P(1500.0, "rad/s", 0.0, 1e6, "first-order filter on the observer's residual before the feedforward (0: off)", "sampled-data design")
    spool_range_A: float = P(0.0154, "A", 1e-6, 1.0, "half range of x_v_hat spanned by the RBF centres (default k_s * 10 V)", "")
    alpha_range_N_s: float = P(8000.0, "N/s", 1.0, 1e9, "half range of alpha_1 spanned by the RBF centres (8000: wide RBFs smooth the learned map, noise-free robust error 0.57 -> 0.42 N)", "", lo_open=True)
    nn_weight_radius_V: float = P(0.1, "V", 0.0, 1e6, "projection of the NN weights onto the ball norm(W) <= radius after every update of eq. (20) (norm(S_2) <= 1.78, so the NN term stays within +-1.78 radius); 0: no projection", "safe adaptation (issue 13)")
    nn_dead_zone_N: float = P(0.15, "N", 0.0, 1e5, "dead zone on the (filtered) force error driving eq. (20): the part of abs(z_1) below it does not learn, so sensor noise does not random-walk the weights; 0: off (measured: campaign 0.961 -> 0.977, samples where the NN is worse than off 36 -> 18, docs/results.md)", "safe adaptation (issue 13)")
    nn_error_filter_rad_s: float = P(0.0, "rad/s", 0.0, 1e6, "first-order low-pass on the force error before the dead zone and eq. (20); 0: off (measured: 300 costs `paper` 0.0311 -> 0.0393 N)", "safe adaptation (issue 13)")
    nn_input_error_clip_N: float = P(10.0, "N", 0.0, 1e6, "the NN input alpha_1 = -K1 z_1 + r' is evaluated with z_1 clipped to +-this, so the weights learnt at small errors stay in use during an error excursion (without it the input leaves their support, the NN's output falls to 0 and the error grows: campaign sample 20, 43.4 N against 24.9 N with the NN off); 0: off", "safe adaptation (issue 13)")
    nn_delay_compensation: bool = P(True, "", doc="eq. (20) learns from the measured error plus the model's prediction of what the NN's own recent outputs will still do to F_L over the loop's delay (a Smith predictor on the NN term, the nominal feedback included), so the adaptation's integral action does not ring through the delay (measured: shipped campaign worse-than-NN-off samples 18 -> 15, worst ratio 1.78 -> 1.42, p95 1.74 -> 1.68 N, docs/results.md); false: the measured error alone", paper="safe adaptation (issue 13)")
    oscillation_step_N: float = P(2.0, "N", 0.0, 1e6, "oscillation monitor: a sign change of the per-sample force-error step counts when both steps exceed this; 0: monitor off", "safe adaptation (issue 13)")
    oscillation_swing_N: float = P(2.0, "N", 0.0, 1e6, "oscillation monitor: a swing of the force error about its mean (low-passed at oscillation_min_hz / 4) from beyond +-this to beyond -+this counts as a sign change too, so an oscillation slower than the sample rate (whose per-sample steps are small at its peaks) is counted (measured: a 125 Hz +-5 N limit cycle of the NN the step rule missed, docs/results.md); 0: off", "safe adaptation (issue 13)")
    oscillation_min_hz: float = P(40.0, "Hz", 0.0, 500.0, "oscillation monitor: adaptation freezes when counted sign changes exceed 2 x this rate, averaged over oscillation_window_s", "safe adaptation (issue 13)", lo_open=True)
    oscillation_window_s: float = P(0.05, "s", 0.0, 10.0, "oscillation monitor: averaging time constant of the sign-change rate", "safe adaptation (issue 13)", lo_open=True)
    robust_fallback: bool = P(True, "", doc="on a detected oscillation also switch the sampled law to the fallback feedback poles and residual filter below (latched until reset)", paper="safe adaptation (issue 13)")
    fallback_pole_fast_rad_s: float = P(500.0, "rad/s", 1.0, 1e5, "faster closed-loop error pole of the robust fallback", "safe adaptation (issue 13)")
    fallback_pole_slow_rad_s: float = P(286.0, "rad/s", 1.0, 1e5, "slower closed-loop error pole of the robust fallback (286: the valve's own 1/tau, no speed-up)", "safe adaptation (issue 13)")
    fallback_residual_filter_rad_s: float = P(500.0, "rad/s", 0.0, 1e6, "residual filter of the robust fallback (see residual_filter_rad_s)", "safe adaptation (issue 13)")
    fallback_nn_relearn: bool = P(True, "", doc="on the robust fallback the frozen NN adapts again (eq. (20)), the oscillation monitor watching it: a further trip freezes it for good", paper="safe adaptation (issue 13)")
    nn_freeze_decay_s: float = P(0.05, "s", 0.0, 100.0, "after a freeze the NN weights decay to 0 with this time constant (0: keep the frozen output)", "safe adaptation (issue 13)")
    residual_regression_memory_s: float = P(2.0, "s", 0.0, 1000.0, "residual anticipation: RLS memory of the regression of the observer's residual on phi(r, r'); the law adds the fit's change between t_k and where its feedforward is evaluated (t_k+1, mid-interval) to the held residual; 0: off", "residual regression (issue 13)")
    residual_regression_order: int = P(1, "", 1, 2, "features of the residual regression: 1: [1, r, r'] (default since the leakage rescheduling: campaign 0.844 -> 0.875 success, docs/results.md), 2: also r^2, r r', r'^2", "residual regression (issue 13)")
    residual_regression_prior_ratio: float = P(10.0, "", 0.0, 1e6, "initial RLS covariance P0 = ratio^2 I: prior std of a (normalised) coefficient over the residual's noise std; sets how fast the fit moves before memory_s of data", "residual regression (issue 13)", lo_open=True)
    residual_regression_gate_N: float = P(1.0, "N", 0.0, 1e6, "the regression learns only while the measured abs(force error) <= this (a transient is not the state-dependent residual)", "residual regression (issue 13)", lo_open=True)
    gain_adaptation: bool = P(True, "", doc="loop-gain adaptation: estimate g = the truth's valve-to-force gain k_s n1/n3 over the model's online (RLS on the quasi-static eq. (1), core/loop_gain.py) and run the observer and the law on the effective voltage g u (sent: v / g); with gain_min 1 it only ever lowers the voltage (a truth stronger than the model)", paper="loop-gain adaptation (issue 13, the campaign)")
    gain_memory_s: float = P(1.0, "s", 1e-3, 1e4, "forgetting time of the loop-gain RLS", "loop-gain adaptation (issue 13)", lo_open=True)
    gain_initial: float = P(1.0, "", 1e-3, 1e3, "g before anything is learnt (1: the model's gain)", "loop-gain adaptation (issue 13)", lo_open=True)
    gain_min: float = P(1.0, "", 1e-3, 1e3, "lower clip of g (1: never raise the loop gain above the design; measured: 0.05 turns the weak-truth samples of the campaign from 0.51 to 0.03 success, docs/results.md)", "loop-gain adaptation (issue 13)", lo_open=True)
    gain_max: float = P(20.0, "", 1e-3, 1e3, "upper clip of g", "loop-gain adaptation (issue 13)", lo_open=True)
    gain_smoothing_s: float = P(0.02, "s", 0.0, 10.0, "first-order smoothing of the applied g (0: the RLS value each sample)", "loop-gain adaptation (issue 13)")
    gain_filter_hz: float = P(10.0, "Hz", 0.0, 500.0, "first-order low-pass on the force and the regressors of the loop-gain RLS alike (0: off)", "loop-gain adaptation (issue 13)")
    gain_prior: float = P(10.0, "", 1e-6, 1e6, "initial RLS covariance sqrt (normalised units): how fast g moves before memory_s of data", "loop-gain adaptation (issue 13)", lo_open=True)
    design_tau_factor: float = P(0.52, "", 0.1, 10.0, "the observer and the model-based laws are designed on the model with its valve time constant tau times this (PID keeps the model's): < 1 designs for a valve faster than the model says, the side the sampled law tolerates (measured on the shipped campaign: 1 -> 0.875 success, 0.6 -> 0.938, 0.52 -> 0.957, 0.5 -> 0.961 but `robust` 0.63 N; `paper`'s exact model pays 0.031 -> 0.114 N; docs/results.md, 'Design valve time constant'); 1: the model as configured", "design margin (issue 13, the campaign)", lo_open=True)
    gain_regressors: str = P("tied", "", choices=("separate", "tied"), doc="the loop-gain RLS's model: 'separate': F_L = g G_m x_vu - k (n2/n3) x_c' + c (g, k, c estimated); 'tied': F_L = g (G_m x_vu - (n2/n3) x_c') + c, one g on the model's whole quasi-static force (what a leakage error alone makes; the x_c' and x_vu columns are collinear where the joint's viscous friction makes x_c' follow F_L)", paper="loop-gain adaptation (issue 13)")
    leakage_schedule: bool = P(True, "", doc="leakage rescheduling (needs gain_adaptation): a model gain more than 1 / leakage_gain_floor times the truth's (g < leakage_gain_floor) is read as the model's leakage K_c + C_in + C_ec being too low, so its force pole n3 too slow, and the observer and the law switch to designs (precomputed, on a grid) for the model with its leakage scaled by s = leakage_gain_floor / g (core/loop_gain.py, docs/results.md)", paper="leakage rescheduling (issue 13, the campaign)")
    leakage_gain_floor: float = P(0.5, "", 1e-3, 1.0, "the loop gain ratio g below which the model's leakage is rescheduled, and the g the rescheduled model then reads (measured on the shipped campaign with the factors' g: 0.4 -> 0.73 success, 0.5 -> 0.86, 1 -> 0.76)", "leakage rescheduling (issue 13)", lo_open=True)
    leakage_max_factor: float = P(16.0, "", 1.0, 1e3, "largest leakage factor s of the design grid", "leakage rescheduling (issue 13)")
    leakage_grid_ratio: float = P(1.25, "", 1.01, 4.0, "ratio of neighbouring leakage factors of the design grid (1, r, r^2, ... up to leakage_max_factor)", "leakage rescheduling (issue 13)", lo_open=True)
    leakage_hysteresis: float = P(0.3, "", 0.0, 10.0, "the design moves when the wanted factor is more than 0.5 + this grid steps (log scale) from the one in use", "leakage rescheduling (issue 13)")
    leakage_start_s: float = P(0.05, "s", 0.0, 100.0, "no rescheduling before the loop-gain estimate has seen this much data (its first samples are its prior)", "leakage rescheduling (issue 13)")
    hold_detect_s: float = P(0.05, "s", 0.0, 10.0, "quiet hold: the law switches to the hold settings below once the reference (and the joint) has been still this long; 0: off", "quiet hold (issue 13 item 6)")
    hold_band_N: float = P(0.5, "N", 0.0, 1e5, "quiet hold: the reference counts as still while abs(r') hold_detect_s + abs(r'') hold_detect_s^2 / 2 <= this", "quiet hold (issue 13 item 6)", lo_open=True)
    hold_velocity_m_s: float = P(0.005, "m/s", 0.0, 10.0, "quiet hold: and the measured abs(x_c') <= this (a joint moved by the wearer is a disturbance the fast law must reject); 0: not checked", "quiet hold (issue 13 item 6)")
    hold_pole_fast_rad_s: float = P(3000.0, "rad/s", 1.0, 1e5, "faster closed-loop error pole of the sampled law while holding (2000 before the design valve time constant: with it the held step rms 0.0388 N against PID 0.0348 N, 3000 / 300 0.0311 N)", "quiet hold (issue 13 item 6)")
    hold_pole_slow_rad_s: float = P(300.0, "rad/s", 1.0, 1e5, "slower closed-loop error pole while holding (200 before the design valve time constant)", "quiet hold (issue 13 item 6)")
    hold_residual_filter_rad_s: float = P(30.0, "rad/s", 0.0, 1e6, "residual filter while holding (see residual_filter_rad_s; 0: unfiltered)", "quiet hold (issue 13 item 6)")
    hold_adaptation_gain: float = P(20.0, "1/s", 0.0, 1e6, "quiet hold: Gamma of eq. (20) while holding (the NN still removes a slow offset, with less noise in its weights); 0: adaptation frozen, weights kept", "quiet hold (issue 13 item 6)")
    hold_blend_s: float = P(0.02, "s", 0.0, 10.0, "quiet hold: gains and filter move from the tracking to the hold settings linearly over this time (leaving a hold is immediate); 0: a switch", "quiet hold (issue 13 item 6)")


@dataclass(frozen=True)
class PidParams:
    """PID + feedforward baseline (SIMC tuning on the first-order-plus-dead-time valve model)."""

    tuning: str = P("simc", "", choices=("simc", "manual"), doc="'simc': gains from the model; 'manual': use kp/ti/td below")
    closed_loop_time_constant_s: float = P(0.0, "s", 0.0, 1.0, "SIMC tau_c; 0 means tau_c = effective dead time", "Skogestad 2003")
    kp_V_per_N: float = P(2.5e-3, "V/N", 0.0, 10.0, "proportional gain (manual)")
    ti_s: float = P(3.5e-3, "s", 1e-6, 100.0, "integral time (manual)", lo_open=True)
    td_s: float = P(0.0, "s", 0.0, 1.0, "derivative time (manual)")
    feedforward: bool = P(True, "", doc="add the model-inverse feedforward of the reference")


@dataclass(frozen=True)
class LoopParams:
    """Sampled-data loop: sample period, hold, computation delay, plant integration."""

    sample_period_s: float = P(1e-3, "s", 1e-5, 0.1, "sample period T (1 kHz in the paper)", "Sec. 4.1", lo_open=True)
    delay_samples: int = P(1, "", 1, 5, "computation delay: the command computed at t_k acts from t_{k+delay} (>= 1: it cannot act at the sample it answers)", "sampled-data design")
    plant_substeps: int = P(3, "", 1, 10000, "sub-steps per sample of the plant's integrator (rk4: n3 T / substeps must stay below RK4's 2.78 stability limit; etd4: no such bound)", "explicit Euler at 1 ms is unstable (n3 T = 3 > 2); rk4 at 10: <= 6e-4 N from 200 sub-steps, etd4 at 3: 1.2e-3 N (python -m lepex_ros.app.bench.plant)")
    plant_integrator: str = P("etd4", "", choices=("rk4", "etd4"), doc="truth plant integrator: 'rk4' classical RK4 on every state; 'etd4' ETDRK4 with the stiff linear rates (valve spool, chamber/leakage pole) integrated exactly (core/plants.py)", paper="exponential integrator (Cox & Matthews 2002)")
    eval_start_s: float = P(1.0, "s", 0.0, 1e6, "metrics window start")
    start_blend_s: float = P(0.2, "s", 0.0, 10.0, "bumpless start: the delivered force reference starts at the first measured force F0 and blends into the profile over this time, r = F0 + s(t/T_b) (r_profile(t) - F0) with the quintic smoothstep s (r', r'' continuous); the profile exactly from then on. Applied where the loop's first measurement is off the profile's start by more than start_blend_min_N (a rig pressurised with the valve closed: 316 N); 0: off. The tracking metrics are against this delivered reference", "bumpless start (docs/rig.md)")
    start_blend_min_N: float = P(1.0, "N", 0.0, 1e6, "bumpless start: no blend when abs(F0 - r_profile(0)) is at most this (sensor noise at a start at rest on the profile, e.g. the sim backend's: its runs stay as they were)", "bumpless start (docs/rig.md)")
    start_blend_min_rate_N_s: float = P(100.0, "N/s", 0.0, 1e9, "bumpless start: blend too when the profile starts moving faster than this, abs(r_profile'(0)) > it, though on the measured force (the rig starts at rest and cannot follow a rate step: `robust`'s 200 sin(3 pi t) starts at 1885 N/s, 4.5 N of error in the first 10 ms without the blend); 0: any start rate", "bumpless start (docs/rig.md)")


@dataclass(frozen=True)
class SensorParams:
    """Pressure transducers and A/D (robust scenario, 4.2 Experiment)."""

    pressure_noise_std_Pa: float = P(0.0, "Pa", 0.0, 1e7, "white noise standard deviation per pressure sensor")
    pressure_range_Pa: float = P(21e6, "Pa", 1e5, 1e9, "sensor full scale (0..range)", lo_open=True)
    adc_bits: int = P(0, "bit", 0, 32, "A/D resolution; 0 means no quantisation")
    seed: int = P(7, "", 0, 2**31 - 1, "noise seed")


GROUPS: dict[str, type] = {
    "plant": PlantParams,
    "observer": ObserverParams,
    "controller": ControllerParams,
    "pid": PidParams,
    "loop": LoopParams,
    "sensors": SensorParams,
}


@dataclass(frozen=True)
class Config:
    """A validated configuration: one instance of every group."""

    plant: PlantParams = field(default_factory=PlantParams)
    observer: ObserverParams = field(default_factory=ObserverParams)
    controller: ControllerParams = field(default_factory=ControllerParams)
    pid: PidParams = field(default_factory=PidParams)
    loop: LoopParams = field(default_factory=LoopParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    source: str = "<defaults>"

    def flat(self) -> dict[str, Any]:
        """All values as ``{'group.field': value}``."""
        return {f"{g}.{f.name}": getattr(getattr(self, g), f.name)
                for g, cls in GROUPS.items() for f in dataclasses.fields(cls)}

    def replace(self, **flat_values: Any) -> "Config":
        """A new Config with ``group.field`` values changed (validated, constraints checked)."""
        return config_from_flat({**self.flat(), **flat_values}, source=self.source, fill_defaults=False)


@dataclass(frozen=True)
class Spec:
    """Schema of one flat key, as exposed to YAML, ROS descriptors and validation."""

    key: str
    type: type
    default: Any
    unit: str
    lo: float | None
    hi: float | None
    lo_open: bool
    choices: tuple | None
    doc: str
    paper: str
    required: bool
    runtime: bool

    def allowed(self) -> str:
        """Human-readable allowed range."""
        if self.choices:
            return "one of " + ", ".join(map(repr, self.choices))
        if self.type is bool:
            return "true or false"
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        kind = "integer" if self.type is int else "finite number"
        return f"{kind} in {'(' if self.lo_open else '['}{lo}, {hi}]" + (f" {self.unit}" if self.unit else "")


def spec_of(group: str, f: dataclasses.Field) -> Spec:
    """The :class:`Spec` of dataclass field ``f`` declared with :func:`P`, keyed ``group.name``."""
    m = f.metadata
    default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
    typ = {"float": float, "int": int, "bool": bool, "str": str}[f.type] if isinstance(f.type, str) else f.type
    return Spec(f"{group}.{f.name}", typ, default, m["unit"], m["lo"], m["hi"], m["lo_open"], m["choices"],
                m["doc"], m["paper"], m["required"], m["runtime"])


SCHEMA: dict[str, Spec] = {s.key: s for g, cls in GROUPS.items() for s in (spec_of(g, f) for f in dataclasses.fields(cls))}


def iter_schema() -> Iterator[Spec]:
    """Every parameter spec, in declaration order."""
    return iter(SCHEMA.values())


def validate_value(key: str, value: Any, source: str = "<input>") -> Any:
    """Check one value against the schema and return it converted to the declared type.

    Raises
    ------
    ParameterError
        Unknown key, wrong type, non-finite number, out of range, or not one of the choices.
    """
    spec = SCHEMA.get(key)
    if spec is None:
        raise ParameterError(source, key, value, "one of the schema keys (see docs/parameters.md)", "unknown key")
    return check_spec_value(spec, value, source)


def check_spec_value(spec: "Spec", value: Any, source: str = "<input>") -> Any:
    """:func:`validate_value` against a given spec (also used by schemas outside ``SCHEMA``, e.g. the DAQ map)."""
    key = spec.key
    if spec.type is bool:
        if not isinstance(value, bool):
            raise ParameterError(source, key, value, spec.allowed(), "wrong type")
        return value
    if spec.type is str:
        if not isinstance(value, str):
            raise ParameterError(source, key, value, spec.allowed(), "wrong type")
        if spec.choices and value not in spec.choices:
            raise ParameterError(source, key, value, spec.allowed(), "not an allowed choice")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(source, key, value, spec.allowed(), "wrong type")
    if spec.type is int:
        if isinstance(value, float) and not value.is_integer():
            raise ParameterError(source, key, value, spec.allowed(), "wrong type")
        value = int(value)
    else:
        try:
            value = float(value)
        except OverflowError:
            raise ParameterError(source, key, value, spec.allowed(), "not finite") from None
        if not math.isfinite(value):
            raise ParameterError(source, key, value, spec.allowed(), "not finite")
    too_low = spec.lo is not None and (value <= spec.lo if spec.lo_open else value < spec.lo)
    too_high = spec.hi is not None and value > spec.hi
    if too_low or too_high:
        note = f" ({spec.paper})" if spec.paper else ""
        raise ParameterError(source, key, value, spec.allowed() + note, "out of range")
    return value


def check_constraints(cfg: Config) -> list[tuple[str, Any, str]]:
    """Cross-parameter conditions; returns ``(key, value, allowed)`` for each violation."""
    p, c = cfg.plant, cfg.controller
    bad = []
    if not p.dead_length_m <= p.neutral_length_m <= p.dead_length_m + p.stroke_m:
        bad.append(("plant.neutral_length_m", p.neutral_length_m,
                    f"within the stroke [{p.dead_length_m:g}, {p.dead_length_m + p.stroke_m:g}] m"))
    if p.area_B_m2 > p.area_A_m2:
        bad.append(("plant.area_B_m2", p.area_B_m2, f"<= plant.area_A_m2 = {p.area_A_m2:g} (rod side is the annulus)"))
    if not c.K2 > 1.0:  # Theorem 2
        bad.append(("controller.K2", c.K2, "> 1 (Theorem 2)"))
    if c.feedforward == "exact" and cfg.loop.delay_samples > 1:
        bad.append(("controller.feedforward", c.feedforward, "'flat' when loop.delay_samples > 1"))
    if (c.feedback_pole_fast_rad_s == 0.0) != (c.feedback_pole_slow_rad_s == 0.0):
        bad.append(("controller.feedback_pole_slow_rad_s", c.feedback_pole_slow_rad_s,
                    "0 together with controller.feedback_pole_fast_rad_s (paper poles), or both > 0"))
    if c.feedback_pole_slow_rad_s > c.feedback_pole_fast_rad_s:
        bad.append(("controller.feedback_pole_slow_rad_s", c.feedback_pole_slow_rad_s,
                    f"<= controller.feedback_pole_fast_rad_s = {c.feedback_pole_fast_rad_s:g} rad/s"))
    if c.hold_pole_slow_rad_s > c.hold_pole_fast_rad_s:
        bad.append(("controller.hold_pole_slow_rad_s", c.hold_pole_slow_rad_s,
                    f"<= controller.hold_pole_fast_rad_s = {c.hold_pole_fast_rad_s:g} rad/s"))
    if not c.gain_min <= c.gain_initial <= c.gain_max:
        bad.append(("controller.gain_initial", c.gain_initial,
                    f"within [controller.gain_min, controller.gain_max] = [{c.gain_min:g}, {c.gain_max:g}]"))
    n3 = p.bulk_modulus_Pa * (2 * p.flow_pressure_coeff_m3_per_s_Pa + p.leakage_m3_per_s_Pa) / p.initial_volume_m3
    if cfg.loop.plant_integrator == "rk4" and n3 * cfg.loop.sample_period_s / cfg.loop.plant_substeps >= 2.5:  # RK4's real-axis limit is 2.785
        need = math.ceil(n3 * cfg.loop.sample_period_s / 2.5 + 1e-9)
        bad.append(("loop.plant_substeps", cfg.loop.plant_substeps,
                    f">= {need} (RK4 stability: the leakage pole n3 = {n3:.0f} 1/s times the sub-step < 2.5)"))
    if cfg.observer.pole_slow_rad_s > cfg.observer.pole_fast_rad_s:
        bad.append(("observer.pole_slow_rad_s", cfg.observer.pole_slow_rad_s,
                    f"<= observer.pole_fast_rad_s = {cfg.observer.pole_fast_rad_s:g} rad/s"))
    return bad


def config_from_flat(values: Mapping[str, Any], source: str = "<input>", fill_defaults: bool = True) -> Config:
    """Validate ``{'group.field': value}`` into a :class:`Config` (missing keys take defaults if allowed)."""
    checked = {k: validate_value(k, v, source) for k, v in values.items()}
    groups = {}
    for g, cls in GROUPS.items():
        kw = {}
        for f in dataclasses.fields(cls):
            key = f"{g}.{f.name}"
            if key in checked:
                kw[f.name] = checked[key]
            elif not fill_defaults or SCHEMA[key].required:
                raise ParameterError(source, key, None, SCHEMA[key].allowed(), "missing required key")
        groups[g] = cls(**kw)
    cfg = Config(**groups, source=source)
    for key, value, allowed in check_constraints(cfg):
        raise ParameterError(source, key, value, allowed, "violates a constraint")
    return cfg


def flatten_mapping(data: Mapping[str, Any], source: str) -> dict[str, Any]:
    """Nested ``{group: {field: value}}`` to flat keys, refusing unknown groups."""
    flat = {}
    for group, body in data.items():
        if group not in GROUPS:
            raise ParameterError(source, str(group), body, "one of the groups " + ", ".join(GROUPS), "unknown key")
        if not isinstance(body, Mapping):
            raise ParameterError(source, str(group), body, "a mapping of parameters", "wrong type")
        for k, v in body.items():
            flat[f"{group}.{k}"] = v
    return flat


def read_yaml_file(path: str | Path, what: str = "a readable YAML file") -> tuple[Any, str]:
    """(parsed document, source name); :class:`ParameterError` for an unreadable file or bad YAML
    (naming the file and, for a syntax error, line and column)."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ParameterError(source, FILE_KEY, None, what, f"cannot read ({exc.strerror})") from None
    try:
        return yaml_load(text), source
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "unknown position"
        raise ParameterError(source, "<file>", where, "valid YAML", f"YAML syntax error ({getattr(exc, 'problem', exc)})") from None


def read_yaml_mapping(path: str | Path, what: str, keys: tuple[str, ...],
                      known: str = "one of the keys") -> tuple[Mapping[str, Any], str]:
    """:func:`read_yaml_file` of a file whose document must be a mapping with keys from ``keys``;
    :class:`ParameterError` names the file and the first wrong top-level type or unknown key."""
    data, source = read_yaml_file(path, what)
    if not isinstance(data, Mapping):
        raise ParameterError(source, "<file>", type(data).__name__, "a mapping with the keys " + ", ".join(keys),
                             "wrong top-level type")
    for key in data:
        if key not in keys:
            raise ParameterError(source, str(key), data[key], f"{known} " + ", ".join(keys), "unknown key")
    return data, source


def load_config(path: str | Path, overrides: Mapping[str, Any] | None = None) -> Config:
    """Load and validate a rig YAML file (``plant:``, ``observer:``, ... groups).

    A ROS parameter file (``node: ros__parameters: {...}``) is also accepted: the parameters of
    every node are merged. Errors name the file, key, value and allowed range.
    """
    data, source = read_yaml_file(path)
    if not isinstance(data, Mapping):
        raise ParameterError(source, "<file>", type(data).__name__, "a mapping of parameter groups", "wrong top-level type")
    if any(isinstance(v, Mapping) and "ros__parameters" in v for v in data.values()):
        flat = {}
        for node, body in data.items():
            params = (body or {}).get("ros__parameters", {}) if isinstance(body, Mapping) else {}
            flat.update(ros_params_to_flat(params, source))
    else:
        flat = flatten_mapping(data, source)
    flat.update(overrides or {})
    return config_from_flat(flat, source=source)


def ros_params_to_flat(params: Mapping[str, Any], source: str) -> dict[str, Any]:
    """ROS parameter dict (nested or dotted names) to schema keys; non-schema node keys are skipped."""
    out: dict[str, Any] = {}

    def walk(prefix: str, node: Any):
        if isinstance(node, Mapping):
            for k, v in node.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        elif prefix.split(".")[0] in GROUPS:
            out[prefix] = node

    walk("", params)
    return out


def dump_config(cfg: Config) -> dict[str, dict[str, Any]]:
    """Nested plain-dict form of a Config (for YAML/JSON output)."""
    out: dict[str, dict[str, Any]] = {}
    for key, value in cfg.flat().items():
        g, f = key.split(".", 1)
        out.setdefault(g, {})[f] = list(value) if isinstance(value, tuple) else value
    return out


def parse_set_overrides(items: list[str]) -> dict:
    """The CLI's ``--set group.key=value`` overrides (every command that takes a config); values are
    parsed as YAML scalars (``true``, ``1.5e9``) and checked against the schema (ParameterError)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in SCHEMA:
            raise ParameterError("--set", key, item, "KEY=VALUE with KEY a schema key (e.g. controller.K2=24)",
                                 "unknown key" if sep else "malformed override")
        try:
            out[key] = validate_value(key, yaml_load(value), source="--set")
        except yaml.YAMLError:
            raise ParameterError("--set", key, value, SCHEMA[key].allowed(), "not a YAML scalar") from None
    return out
