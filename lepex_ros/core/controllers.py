"""Force controllers: the adaptive RBF-NN backstepping law (eq. (14), (18), (20)) designed for the
sampled-data loop, the paper's continuous-time law applied literally, and a PID + feedforward baseline.

Every controller is a plain class stepped once per sample: ``compute(inp) -> u_next_V``, where
``inp`` (a :class:`ControlInput`, filled in place by the caller) holds the sample at t_k and the
voltage already committed for [t_k, t_k+1); the returned voltage acts from t_k+1 (one-sample
computation delay). References arrive as (r, r', r'') at t_k, as on the /reference topic, and are
extrapolated by their Taylor series over the 1-2 samples ahead (error < 1e-4 N for the paper's
200 sin(3 pi t)).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .discrete import LinearStep, ackermann, linear_step
from .model import Coefficients, coefficients
from .params import ControllerParams, PidParams, PlantParams
from .rbf import RbfLayer


@dataclass
class ControlInput:
    """One sample's inputs to a controller (SI units). Preallocate once and overwrite per tick."""

    time_s: float = 0.0
    force_N: float = 0.0             # measured F_L = A1 p_A - A2 p_B
    cylinder_velocity_m_s: float = 0.0
    cylinder_accel_m_s2: float = 0.0  # from the joint model at the measured force
    force_hat_N: float = 0.0         # observer estimates at t_k
    spool_hat_A: float = 0.0
    nn_force_rate_N_s: float = 0.0   # the observer's NN term (its residual model), N/s and A/s
    nn_spool_rate_A_s: float = 0.0
    nn_force_accel_N_s2: float = 0.0  # rate of the residual (observer with disturbance_order 2)
    ref_N: float = 0.0
    ref_rate_N_s: float = 0.0
    ref_accel_N_s2: float = 0.0
    u_applied_V: float = 0.0         # committed for [t_k, t_k+1)
    moment_arm_m: float = 0.05       # M(phi) at t_k


def saturate(u_V: float, limit_V: float) -> float:
    """Clamp to +-limit; a non-finite command becomes 0 V, the valve's safe state."""
    if not math.isfinite(u_V):
        return 0.0
    return min(max(u_V, -limit_V), limit_V)


def _ref_ahead(inp: ControlInput, h: float) -> tuple[float, float]:
    """(r, r') at t_k + h from the Taylor series of the reference at t_k."""
    return (inp.ref_N + h * inp.ref_rate_N_s + 0.5 * h * h * inp.ref_accel_N_s2,
            inp.ref_rate_N_s + h * inp.ref_accel_N_s2)


class _NnCompensator:
    """The adaptive NN term W_c^T S_2(Z) of eq. (18) with update law (20), made safe (issue 13).

    Interpretation: eq. (20) is driven by z_hat_2 in the paper, in units that make Gamma = 100
    meaningless for a force loop in N (z_2 is in N/s and reaches 1e5). The update here is driven
    by the volt-equivalent force error e_V = z_hat_1 n3 / (n1 k_s) (V): the steady voltage the
    model says removes the error, so Gamma is in 1/s. W' = -Gamma (S_2 e_V + sigma W), the sigma
    part integrated exactly per sample. Inputs Z = [x_v_hat, alpha_1] on a square grid (16 x 16
    for 256 neurons). W0 ~ U[0, weight_init_max] as in Table 1.

    Safe adaptation (not in the paper; docs/interpretation.md, "Safe adaptation"):
    - noise: e_V is low-passed (``nn_error_filter_rad_s``: the learnable error is the slow,
      state-dependent part; white sensor noise is mostly above it) and only the part of the
      filtered |e_V| beyond the dead zone ``nn_dead_zone_N`` (in N of force error, continuous at
      the edge) drives eq. (20), so sensor noise on F_L does not random-walk the weights;
    - projection: after each update W is scaled back onto |W| <= ``nn_weight_radius_V``, so the
      NN term never exceeds 1.8 x radius V (|S_2| <= 1.77 on the grid) whatever the error does;
    - :meth:`freeze` (by the law's :class:`OscillationMonitor`): adaptation stops and W decays to
      0 with ``nn_freeze_decay_s``, so the loop falls back to the NN-off law. Latched until a
      reset without ``keep_weights``.
    """

    def __init__(self, cp: ControllerParams, spool_range_A: float, period_s: float, volts_per_N: float = 0.0):
        self.cp = cp
        self.basis = RbfLayer(cp.neurons, (spool_range_A, cp.alpha_range_N_s))
        self.W = np.zeros(cp.neurons)
        self._dW = np.zeros(cp.neurons)   # preallocated: no per-sample arrays in the update
        self.period_s = period_s
        self.output_V = 0.0
        self._dead_V = cp.nn_dead_zone_N * volts_per_N   # the dead zone on e_V (V)
        w = cp.nn_error_filter_rad_s
        self._a_err = 1.0 - math.exp(-w * period_s) if w > 0.0 else 1.0
        self.error_filtered_V = 0.0
        self._radius2 = cp.nn_weight_radius_V ** 2 if cp.nn_weight_radius_V > 0.0 else math.inf
        self._decay = math.exp(-period_s / cp.nn_freeze_decay_s) if cp.nn_freeze_decay_s > 0.0 else 1.0
        self.frozen_reason = ""
        self.freezes = 0
        self.projections = 0              # samples at which the projection was active

    def reset(self, spool_A: float = 0.0, alpha_N_s: float = 0.0, keep_weights: bool = False) -> None:
        """Output 0; the weights back to the seeded W0 and the freeze cleared, unless ``keep_weights``
        (then a frozen NN stays frozen: the weights it keeps are the frozen ones)."""
        if not keep_weights:
            self.W[:] = np.random.default_rng(self.cp.seed).uniform(0.0, self.cp.weight_init_max, self.W.size)
            self.frozen_reason = ""
        self.output_V = 0.0
        self.error_filtered_V = 0.0

    @property
    def frozen(self) -> bool:
        return bool(self.frozen_reason)

    def output(self, spool_A: float, alpha_N_s: float) -> float:
        if not self.cp.nn_enabled:
            return 0.0
        self.output_V = float(self.W @ self.basis(spool_A, alpha_N_s))
        return self.output_V

    def adapt(self, error_V: float, gain: float | None = None) -> None:
        """Eq. (20) over one sample with the activations of the last :meth:`output` (dead zone,
        projection); when frozen, the weights decay instead. ``gain``: Gamma for this sample
        (default ``adaptation_gain``; the quiet hold's is lower)."""
        if not self.cp.nn_enabled:
            return
        if self.frozen_reason:
            if self._decay < 1.0:
                self.W *= self._decay
            return
        g, s, T = self.cp.adaptation_gain if gain is None else gain, self.cp.sigma, self.period_s
        if g <= 0.0:
            return
        ef = self.error_filtered_V = self.error_filtered_V + self._a_err * (error_V - self.error_filtered_V)
        dead = self._dead_V
        e = ef - dead if ef > dead else (ef + dead if ef < -dead else 0.0)
        if e != 0.0:
            self.W -= np.multiply(self.basis.out, g * T * e, out=self._dW)
        self.W *= math.exp(-g * s * T)
        w2 = float(self.W @ self.W)
        if w2 > self._radius2:     # projection onto the ball (NaN skips it: the divergence latch sees it)
            self.W *= math.sqrt(self._radius2 / w2)
            self.projections += 1

    def freeze(self, reason: str) -> None:
        """Stop adaptation from now on (latched until a reset without ``keep_weights``); W then decays."""
        if not self.frozen_reason:
            self.freezes += 1
            self.frozen_reason = reason

    def weight_norm(self) -> float:
        return float(np.linalg.norm(self.W))

    def weight_norm_squared(self) -> float:
        """|W|^2 (one dot product; NaN/inf when a weight is)."""
        return float(self.W @ self.W)


class OscillationMonitor:
    """Detects a sustained oscillation of the force error, sample by sample (issue 13, safe adaptation).

    Counts a sign change of the per-sample error step dz_k = z_k - z_k-1 when |dz_k| and |dz_k-1|
    both exceed ``oscillation_step_N`` (white sensor noise makes steps far smaller, 0.23 N rms on
    `robust`; a reference step gives one large step, not an alternating pair), averages the count
    with time constant ``oscillation_window_s`` and trips when it exceeds 2 ``oscillation_min_hz`` T
    (a sinusoid at f Hz alternates 2 f times a second). The swing rule (``oscillation_swing_N`` > 0)
    counts into the same rate: the error about its mean (first-order low-pass at ``oscillation_min_hz``
    / 4) crossing from beyond +swing to beyond -swing or back (a Schmitt trigger), which an oscillation
    well below the sample rate does while its per-sample steps stay small at its peaks (the NN's
    125 Hz limit cycle of docs/results.md, "The NN's own feedback"). A few float operations per sample.
    Latched: ``reason`` stays set until :meth:`reset` (``hard``).
    """

    def __init__(self, cp: ControllerParams, period_s: float):
        self.step_N = cp.oscillation_step_N
        self.swing_N = cp.oscillation_swing_N
        self.cp, self.T = cp, period_s
        self._a = period_s / cp.oscillation_window_s
        # the swing detector's mean: a quarter of the slowest frequency it is meant to count
        self._a_mean = 1.0 - math.exp(-2.0 * math.pi * cp.oscillation_min_hz / 4.0 * period_s)
        self._rate_max = 2.0 * cp.oscillation_min_hz * period_s     # counted sign changes per sample
        self.reason = ""
        self.reset(hard=True)

    def reset(self, hard: bool = False) -> None:
        """Forget the error history; ``hard`` also clears a trip."""
        self._z_prev = None
        self._dz_prev = 0.0
        self._mean = 0.0      # the swing detector's low-passed error, N
        self._side = 0        # the side (+1, -1) of the mean the error last swung beyond; 0: none yet
        self.rate = 0.0       # averaged counted sign changes per sample
        if hard:
            self.reason = ""

    def __call__(self, error_N: float, time_s: float = math.nan) -> bool:
        """Feed this sample's force error (N); True when tripped (now or before)."""
        if self.reason or (self.step_N <= 0.0 and self.swing_N <= 0.0):
            return bool(self.reason)
        zp = self._z_prev
        self._z_prev = error_N
        if zp is None:
            self._mean = error_N
            return False
        dz, dzp, step = error_N - zp, self._dz_prev, self.step_N
        self._dz_prev = dz
        hit = 1.0 if (step > 0.0 and dz * dzp < 0.0 and abs(dz) > step and abs(dzp) > step) else 0.0
        sw = self.swing_N
        if sw > 0.0:
            self._mean += self._a_mean * (error_N - self._mean)
            dev = error_N - self._mean
            side = 1 if dev > sw else (-1 if dev < -sw else 0)
            if side != 0 and side != self._side:
                if self._side != 0:
                    hit = 1.0
                self._side = side
        self.rate += self._a * (hit - self.rate)
        if self.rate > self._rate_max:
            what = " or ".join(w for w, on in ((f"force-error steps > {step:g} N", step > 0.0),
                                                (f"swings beyond +-{sw:g} N about the mean", sw > 0.0)) if on)
            self.reason = (f"oscillation at t = {time_s:.4f} s: {what} alternating in sign "
                           f"at {self.rate / (2.0 * self.T):.1f} Hz (> {self.cp.oscillation_min_hz:g} Hz) averaged "
                           f"over {self.cp.oscillation_window_s:g} s")
            return True
        return False


class _ResidualRegression:
    """The reference-driven variation of the observer's residual, learnt by RLS (issue 13; not in the paper).

    The lumped residual d of dF_L/dt that the observer reports (its NN term plus disturbance state,
    N/s) is almost all a function of the plant state (docs/interpretation.md, "Observer NN that
    learns"), and on a tracked reference the state follows (r, r'). So d is regressed on the
    noise-free features phi(r, r') = [1, r, r', r^2, r r', r'^2] (``order`` 2; order 1 drops the
    squares), r normalised by the force the valve's full spool range holds (``spool_range_A`` n1/n3),
    r' by ``alpha_range_N_s``. Recursive least squares with exponential forgetting over ``memory_s``,
    P0 = ``prior_ratio``^2 I (prior std of a coefficient over the residual's noise std; the gain does
    not depend on the units of d); the covariance forgets only while its trace is below its initial
    one (no wind-up on a hold, where phi is constant). The law uses only differences of the fit
    along the reference's Taylor series (no lag, no sensor noise; a learning step moves every
    evaluation of one sample alike, so it adds nothing).
    """

    def __init__(self, cp: ControllerParams, force_scale_N: float, period_s: float):
        self.order = cp.residual_regression_order
        n = 3 if self.order == 1 else 6
        self.scale_r, self.scale_dr = 1.0 / force_scale_N, 1.0 / cp.alpha_range_N_s
        self._p0 = cp.residual_regression_prior_ratio ** 2
        self.lam = math.exp(-period_s / cp.residual_regression_memory_s)
        self._trace_max = n * self._p0
        self.theta = np.zeros(n)        # N/s per normalised feature
        self.P = np.zeros((n, n))
        self._phi = np.zeros(n)
        self.reset()

    def reset(self) -> None:
        self.theta[:] = 0.0
        self.P[:] = np.eye(self.theta.size) * self._p0
        self.box = [math.inf, -math.inf, math.inf, -math.inf]   # learnt (r, r') range, normalised

    def _features(self, r_N: float, dr_N_s: float) -> np.ndarray:
        x, v, ph = r_N * self.scale_r, dr_N_s * self.scale_dr, self._phi
        ph[0], ph[1], ph[2] = 1.0, x, v
        if self.order == 2:
            ph[3], ph[4], ph[5] = x * x, x * v, v * v
        return ph

    def update(self, r_N: float, dr_N_s: float, d_N_s: float) -> None:
        """One RLS step on the residual d (N/s) observed at the reference (r, r')."""
        b = self.box
        x, v = r_N * self.scale_r, dr_N_s * self.scale_dr
        b[0], b[1], b[2], b[3] = min(b[0], x), max(b[1], x), min(b[2], v), max(b[3], v)
        ph = self._features(r_N, dr_N_s)
        Pp = self.P @ ph
        k = Pp / (self.lam + float(ph @ Pp))
        self.theta += k * (d_N_s - float(ph @ self.theta))
        self.P -= np.outer(k, Pp)
        if float(np.trace(self.P)) < self._trace_max:
            self.P /= self.lam

    def __call__(self, r_N: float, dr_N_s: float) -> float:
        """The fitted residual at (r, r'), N/s, with (r, r') clipped into the range learnt so far: the
        fit interpolates, never extrapolates (a step's rise after a hold sees the hold's value)."""
        b, x, v = self.box, r_N * self.scale_r, dr_N_s * self.scale_dr
        if b[0] > b[1]:
            return 0.0
        x, v = min(max(x, b[0]), b[1]), min(max(v, b[2]), b[3])
        return float(self._features(x / self.scale_r, v / self.scale_dr) @ self.theta)


def _first_non_finite(named) -> str:
    for name, v in named:
        if v is not None and not math.isfinite(v):
            return f"controller state {name} is not finite ({v})"
    return ""


def state_feedback_gain(phi: np.ndarray, gamma: np.ndarray, z_poles) -> np.ndarray:
    """K with eig(Phi - Gamma K) = z_poles (Ackermann, single input)."""
    return ackermann(phi, gamma, z_poles)


class ControllerDesign(NamedTuple):
    """What :meth:`AdaptiveBackstepping.design` computes for a model (see there)."""

    c: Coefficients
    lin: LinearStep
    k_nominal: tuple
    k_fallback: tuple
    k_hold: tuple
    volts_per_N: float


class AdaptiveBackstepping:
    """Eq. (14), (18), (20) made for the 1 kHz sampled-data loop (mode ``adaptive``).

    The continuous law (18) with exact cancellation gives the error dynamics of eq. (15),
    z' = A_z z with A_z = [[-K1, 1], [-1, -K2]], eigenvalues lambda_i (-24.0 and -585.0 1/s for
    Table 1). Sampled naively it fails here because the leakage pole n3 = 3035 1/s is faster than
    the 1 kHz sample rate and the command acts one sample late. So, per sample:

    1. Delay compensation by model prediction: (F_L, x_v) at t_k+1 is predicted from the observer's
       estimate and the committed voltage by the exact discretisation of eq. (1)'s linear part.
    2. Exact discrete reference state: the model's spool sequence xi_k that keeps F_L = x_r at
       every sample (one-step model inverse; its zero dynamics, the sampling zero at -0.35 on this
       rig, are stable) and the feedforward voltage u_ff that realises it.
    3. State feedback on the predicted error [F - x_r, x_v - xi] with eig(Phi - Gamma K) =
       exp(lambda_i T). With ``feedback_pole_*_rad_s = 0`` lambda_i are the continuous design's own
       error poles (-24.0, -585.0 1/s). Measured: those are slower than the plant's open-loop poles
       (-286, -3035 1/s), so the feedback slows the valve and amplifies per-sample prediction
       errors ~50x (1.15 N max error on ``paper`` vs 0.02 N); the default places them at
       -600 and -4000 1/s instead (docs/results.md).
    4. The NN term of eq. (18) with update (20) adds what the model misses (see _NnCompensator).
    5. Residual anticipation (issue 13, not in the paper): the observer's residual, held from t_k, is
       moved to where steps 1-2 use it by a regression on the reference (see _ResidualRegression).
    6. Quiet hold (issue 13 item 6): on a still reference and joint, slower feedback poles, residual
       filter and adaptation gain (see :meth:`_update_hold`); any reference motion restores 3-4.
    """

    name = "adaptive"

    def __init__(self, model: PlantParams, cp: ControllerParams, period_s: float, delay_samples: int = 1):
        self.c = coefficients(model)
        self.cp = cp
        self.T = period_s
        self.delay = int(delay_samples)
        if self.delay > 1 and cp.feedforward == "exact":
            raise ValueError("controller.feedforward 'exact' supports loop.delay_samples = 1 only; use 'flat'")
        self.u_limit_V = model.valve_voltage_limit_V
        if cp.feedback_pole_fast_rad_s > 0.0:
            lam = -np.array([cp.feedback_pole_fast_rad_s, cp.feedback_pole_slow_rad_s])
        else:  # the continuous design's own error poles, eq. (15) closed by (18)
            lam = np.linalg.eigvals(np.array([[-cp.K1, 1.0], [-1.0, -cp.K2]]))  # complex pair if |K1-K2| < 2
        self.error_poles_z = tuple(complex(z) if abs(complex(z).imag) > 0 else float(z.real) for z in np.exp(lam * period_s))
        d = self.design(model)
        self.c, self.lin, self._k_nominal, self._k_fallback, self._k_hold, self._volts_per_N = d
        wf = cp.fallback_residual_filter_rad_s
        self._a_res_fallback = 1.0 - math.exp(-wf * period_s) if wf > 0.0 else 1.0
        wh = cp.hold_residual_filter_rad_s
        self._a_res_hold = 1.0 - math.exp(-wh * period_s) if wh > 0.0 else 1.0
        self._hold_ramp = period_s / cp.hold_blend_s if cp.hold_blend_s > 0.0 else 1.0
        self.monitor = OscillationMonitor(cp, period_s)
        self.nn = _NnCompensator(cp, cp.spool_range_A, period_s, self._volts_per_N)
        w = cp.residual_filter_rad_s
        self._a_res_nominal = 1.0 - math.exp(-w * period_s) if w > 0.0 else 1.0
        self.regression = (_ResidualRegression(cp, cp.spool_range_A * self.c.n1 / self.c.n3, period_s)
                           if cp.residual_regression_memory_s > 0.0 else None)
        inertia = model.mass_kg * model.mass_center_m**2
        self._accel_per_force = 1.0 / inertia                       # x_c'' per N, times M^2
        self._accel_per_vel = model.viscous_friction_N_s_per_m / inertia
        self.reset()

    def design(self, model: PlantParams) -> ControllerDesign:
        """The model-dependent part of the law: eq. (1)'s coefficients, the exact one-sample step, the
        state feedback gains of the tracking, fallback and hold designs and e_V per N of eq. (20)
        (for leakage rescheduling, core.loop_gain.LeakageSchedule; the NN's input grid and the
        residual regression's normalisation stay the configured model's)."""
        cp, T = self.cp, self.T
        c = coefficients(model)
        lin = linear_step(c, T)
        k = state_feedback_gain(lin.phi, lin.gu, self.error_poles_z)
        # the robust fallback (docs/interpretation.md, "Safe adaptation"): slower feedback and residual
        # filter, for a loop the oscillation monitor found oscillating
        zf = np.exp(-np.array([cp.fallback_pole_fast_rad_s, cp.fallback_pole_slow_rad_s]) * T)
        kf = state_feedback_gain(lin.phi, lin.gu, tuple(float(z) for z in zf))
        # the quiet hold (docs/interpretation.md, "Quiet hold"): slower feedback and residual filter
        # while the reference and the joint are still, where only the sensor noise excites the loop
        zh = np.exp(-np.array([cp.hold_pole_fast_rad_s, cp.hold_pole_slow_rad_s]) * T)
        kh = state_feedback_gain(lin.phi, lin.gu, tuple(float(z) for z in zh))
        return ControllerDesign(c, lin, (float(k[0]), float(k[1])), (float(kf[0]), float(kf[1])),
                                (float(kh[0]), float(kh[1])), c.n3 / (c.n1 * c.ks))

    def use_design(self, d: ControllerDesign, force_N: float = 0.0) -> None:
        """Switch to design ``d`` between two samples, keeping every state; the gains in use follow the
        latched fallback or the hold level as they did. The observer's residual takes up the model
        change (RbfObserver.use_design), a step of (n3' - n3) F_L - (n4' - n4) at ``force_N``: the
        filtered residual and the residual regression's fit take the same step, so the feedforward
        does not see it as a transient."""
        dn3, dn4 = d.c.n3 - self.c.n3, d.c.n4 - self.c.n4
        if self._nf is not None:
            self._nf += dn3 * force_N - dn4
        if self.regression is not None:
            th = self.regression.theta     # the fit's features: [1, r s_r, ...]
            th[0] -= dn4
            th[1] += dn3 / self.regression.scale_r
        self.c, self.lin, self._k_nominal, self._k_fallback, self._k_hold, self._volts_per_N = d
        self.nn._dead_V = self.cp.nn_dead_zone_N * self._volts_per_N
        if self.fallback:
            self._kf, self._kx = self._k_fallback
        else:
            (kf, kx), level = self._k_nominal, self.hold_level
            if level > 0.0:
                hf, hx = self._k_hold
                kf, kx = kf + level * (hf - kf), kx + level * (hx - kx)
            self._kf, self._kx = kf, kx

    def reset(self, keep_weights: bool = False) -> None:
        """Start afresh (as at construction); ``keep_weights`` keeps the NN weights learnt so far, and
        with them a freeze and the robust fallback (the rig that oscillated is the same rig)."""
        self.nn.reset(keep_weights=keep_weights)
        self.monitor.reset(hard=not keep_weights)
        if not keep_weights:
            self.fallback = False
            self.fallback_reason = ""
            self._rearm_s = -math.inf     # the monitor is not fed before this time (after a freeze)
        # the gains of the latched state (a restart out of a quiet hold must not keep the hold's)
        (self._kf, self._kx), self._a_res = ((self._k_fallback, self._a_res_fallback) if self.fallback
                                             else (self._k_nominal, self._a_res_nominal))
        self._still_s = 0.0   # how long the reference and the joint have been still
        self.hold_level = 0.0  # 0: tracking settings, 1: hold settings (blended in between)
        self.z1_N = self.z2_N_s = 0.0
        self._xi = None      # reference spool at t_k, A
        self._sent = deque(maxlen=max(self.delay - 1, 0) or None)  # voltages sent for [t_k+1, t_k+d)
        self._nf = None      # filtered residual of dF_L/dt, N/s
        self._fit_k = 0.0    # the regression's residual at t_k, N/s
        if self.regression is not None and not keep_weights:   # learnt, like the NN weights
            self.regression.reset()
        self._u_ff = 0.0     # feedforward over [t_k, t_k+1), V
        # the NN's own contribution (F_L N, x_v A) and its voltages committed for [t_k, t_k+d): _nn_delay_step
        self._nn_model = (0.0, 0.0)
        self._nn_volts = deque([0.0] * self.delay)

    def _nominal(self, inp: ControlInput) -> float:
        c, T, lin = self.c, self.T, self.lin
        (p11, p12), (_, p22) = lin._phi
        gu0, gu1 = lin._g[0]
        nx = inp.nn_spool_rate_A_s
        # the residual's variation over the prediction horizon, from a regression on the reference
        # (docs/interpretation.md, "Residual anticipation"): the observer's d is the residual at t_k,
        # late by its own and the filter's lag; the fit's change from t_k to where the law uses it
        # (the ramp over [t_k, t_k+1], x_v ref at t_k+1, u_ff at mid-interval) is noise-free.
        # Off on the fallback (the conservative design stays as measured).
        reg = self.regression if not self.fallback else None
        if reg is not None:
            if abs(inp.force_N - inp.ref_N) <= self.cp.residual_regression_gate_N:
                # a transient (start, a step's rise) is not the state-dependent residual: not learnt
                reg.update(inp.ref_N, inp.ref_rate_N_s, inp.nn_force_rate_N_s)
            self._fit_k = reg(inp.ref_N, inp.ref_rate_N_s)
        # why: the residual estimate carries the sensor noise at the observer's bandwidth straight into
        # the spool feedforward; a first-order filter trades that noise for a periodic lag error,
        # which the NN term learns (noise it cannot)
        if self._nf is None or self._a_res >= 1.0:
            self._nf = inp.nn_force_rate_N_s
        else:
            self._nf += self._a_res * (inp.nn_force_rate_N_s - self._nf)
        nf = self._nf
        v0, acc = inp.cylinder_velocity_m_s, inp.cylinder_accel_m_s2
        d0_k = -c.n2 * v0 + c.n4 + nf
        # x_c'' changes within a sample as F_L changes (hydraulic-mechanical coupling, ~260 rad/s):
        # predict it at t_k+1 from the joint model, d(x_c'')/dF = M^2 / J, and ramp the mean
        f1_free, _ = lin.propagate(inp.force_hat_N, inp.spool_hat_A, inp.u_applied_V, d0_k, -c.n2 * acc, nx)
        acc1 = acc + self._accel_per_force * inp.moment_arm_m**2 * (f1_free - inp.force_hat_N) - self._accel_per_vel * inp.moment_arm_m**2 * T * acc
        d1 = -c.n2 * 0.5 * (acc + acc1)
        d0_1 = d0_k - c.n2 * T * 0.5 * (acc + acc1)
        d1_next = -c.n2 * acc1
        if reg is not None:   # the fitted residual where the law uses it, not held from t_k
            d1 += (reg(*_ref_ahead(inp, T)) - self._fit_k) / T     # its ramp over the committed interval
            d0_1 += reg(*_ref_ahead(inp, self.delay * T)) - self._fit_k
        r0 = inp.ref_N
        r1, _ = _ref_ahead(inp, T)
        r2, _ = _ref_ahead(inp, 2.0 * T)
        if self._xi is None:  # start on the continuous (flat-output) reference state
            self._xi = (inp.ref_rate_N_s + c.n3 * r0 - d0_k) / c.n1
            self._u_ff = inp.u_applied_V
            self._sent.extend([inp.u_applied_V] * (self.delay - 1))
        # 1. predicted state at t_k+1 under the committed voltage
        f1, x1 = lin.propagate(inp.force_hat_N, inp.spool_hat_A, inp.u_applied_V, d0_k, d1, nx)
        if self.delay > 1:
            # a longer computation delay: also run the voltages already sent for [t_k+1, t_k+d) through
            # the model (x_c'' held at its predicted value) and design for t_k+d instead of t_k+1
            for u_j in self._sent:
                f1, x1 = lin.propagate(f1, x1, u_j, d0_1, d1_next, nx)
                d0_1 -= c.n2 * T * acc1
            h = self.delay * T
            r1, dr1 = _ref_ahead(inp, h)
            rm, drm = _ref_ahead(inp, h + 0.5 * T)
            xi1 = (dr1 + c.n3 * r1 - d0_1) / c.n1
            d0_m = d0_1 - c.n2 * 0.5 * T * acc1
            if reg is not None:
                d0_m += reg(rm, drm) - reg(r1, dr1)
            xim = (drm + c.n3 * rm - d0_m) / c.n1
            dxim = (inp.ref_accel_N_s2 + c.n3 * drm + c.n2 * acc1 - inp.nn_force_accel_N_s2) / c.n1
            u_ff = (c.tau * (dxim - nx) + xim) / c.ks
            self._xi, self._u_ff = xi1, u_ff
            u = u_ff - self._kf * (f1 - r1) - self._kx * (x1 - xi1)
            return u
        if self.cp.feedforward == "exact":
            # 2. reference state at t_k+1 and the feedforward that holds F = x_r at t_k+2
            _, w1 = lin.propagate(0.0, 0.0, 0.0, d0_k, d1, nx)
            xi1 = p22 * self._xi + gu1 * self._u_ff + w1
            w0, _ = lin.propagate(0.0, 0.0, 0.0, d0_1, d1_next, nx)
            u_ff = (r2 - p11 * r1 - p12 * xi1 - w0) / gu0
        else:
            # 2'. flat-output feedforward of eq. (1): x_v = (x_r' + n3 x_r - d)/n1, u = (tau x_v' + x_v)/k_s,
            # x_v at t_k+1 and u at the middle of the held interval (no one-step inversion)
            _, dr1 = _ref_ahead(inp, T)
            xi1 = (dr1 + c.n3 * r1 - d0_1) / c.n1
            rm, drm = _ref_ahead(inp, 1.5 * T)
            ddr = inp.ref_accel_N_s2
            d0_m = d0_1 - c.n2 * 0.5 * T * acc1
            if reg is not None:
                # why no d_fit' term in dxim (eq. (16)'s x_v' part): measured, `robust` 0.42 -> 1.47 N
                d0_m += reg(rm, drm) - reg(r1, dr1)
            xim = (drm + c.n3 * rm - d0_m) / c.n1
            dxim = (ddr + c.n3 * drm + c.n2 * acc1 - inp.nn_force_accel_N_s2) / c.n1
            u_ff = (c.tau * (dxim - nx) + xim) / c.ks
        self._xi, self._u_ff = xi1, u_ff
        # 3. feedback with the design's error poles
        return u_ff - self._kf * (f1 - r1) - self._kx * (x1 - xi1)

    def _update_hold(self, inp: ControlInput) -> None:
        """Quiet hold (issue 13 item 6): on a held force only sensor noise excites the loop, and the
        fast tracking design (feedback poles, residual filter ~ the observer's bandwidth) passes it to
        the valve. Once the reference has been still for ``hold_detect_s`` (its Taylor excursion over
        that time within ``hold_band_N``) and the joint too, the gains and the residual filter move to
        the hold design over ``hold_blend_s``; any motion of the reference restores the tracking
        design at once. Gains are blended linearly (both ends are stable designs; the error is
        small on a hold, so the switch back is near bumpless)."""
        cp, T = self.cp, self.T
        h = cp.hold_detect_s
        if self.fallback:
            # the latched fallback is the conservative design for a loop seen oscillating; the hold
            # design is tuned on the tracking design's margins (hold poles 2000/400 destabilise the
            # tau 2x / k_s 0.7x case), so it is not applied on top of the fallback
            self.hold_level = 0.0
            return
        still = (abs(inp.ref_rate_N_s) * h + 0.5 * abs(inp.ref_accel_N_s2) * h * h <= cp.hold_band_N
                 and (cp.hold_velocity_m_s <= 0.0 or abs(inp.cylinder_velocity_m_s) <= cp.hold_velocity_m_s))
        self._still_s = self._still_s + T if still else 0.0
        level = min(1.0, self.hold_level + self._hold_ramp) if self._still_s >= h else 0.0
        if level == self.hold_level:    # gains already set (a fallback trip while holding sets its own)
            return
        self.hold_level = level
        (kf, kx), a = self._k_nominal, self._a_res_nominal
        if level > 0.0:
            (hf, hx), ah = self._k_hold, self._a_res_hold
            kf, kx, a = kf + level * (hf - kf), kx + level * (hx - kx), a + level * (ah - a)
        (self._kf, self._kx), self._a_res = (kf, kx), a

    @property
    def holding(self) -> bool:
        return self.hold_level > 0.0

    def compute(self, inp: ControlInput) -> float:
        c = self.c
        if self.cp.hold_detect_s > 0.0:
            self._update_hold(inp)
        u_nom = self._nominal(inp)
        # 4. NN compensation, eq. (18) + (20), driven by the measured error now
        zh1 = inp.force_N - inp.ref_N
        dfl0 = c.n1 * inp.spool_hat_A - c.n2 * inp.cylinder_velocity_m_s - c.n3 * inp.force_hat_N + c.n4 + inp.nn_force_rate_N_s
        alpha0 = -self.cp.K1 * zh1 + inp.ref_rate_N_s
        zh2 = dfl0 - alpha0
        zc = self.cp.nn_input_error_clip_N
        if zc > 0.0 and abs(zh1) > zc:
            # the NN's input alpha_1 with the error part clipped: the weights learnt at small errors
            # stay in use during an excursion instead of the input leaving their support (docs/results.md)
            u = u_nom + self.nn.output(inp.spool_hat_A, -self.cp.K1 * math.copysign(zc, zh1) + inp.ref_rate_N_s)
        else:
            u = u_nom + self.nn.output(inp.spool_hat_A, alpha0)
        if inp.time_s >= self._rearm_s and self.monitor(zh1, inp.time_s):
            self._tripped(inp.time_s)
        e_adapt = zh1 + self._nn_delay_step() if self.cp.nn_delay_compensation else zh1
        if self.hold_level > 0.0:
            g = self.cp.adaptation_gain
            self.nn.adapt(e_adapt * self._volts_per_N, g + self.hold_level * (self.cp.hold_adaptation_gain - g))
        else:
            self.nn.adapt(e_adapt * self._volts_per_N)
        if self.delay > 1:
            self._sent.append(saturate(u, self.u_limit_V))
        self.z1_N, self.z2_N_s = zh1, zh2
        return saturate(u, self.u_limit_V)

    def _nn_delay_step(self) -> float:
        """The Smith-predictor term of eq. (20)'s error (N) for this sample, and the model moved on.

        Why (docs/results.md, "The NN's integral action through the delay"): with small weights eq. (20)
        is an integral action on the error at Gamma |S_2|^2, and the NN's output of t_k reaches F_L only
        from t_k+d+1 (d = ``delay_samples``); learning from the error of t_k alone, it rings through that
        delay where the truth's gain exceeds the model's (~65 Hz on campaign sample 111). A linear model
        of the NN's own contribution to F_L is run along: state (F, x_v) of eq. (1)'s exact step driven by
        the NN's voltages and by the nominal feedback's reaction to them (the gains in use; saturation
        ignored), with the voltages already committed for [t_k, t_k+d). The term is that model's F at
        t_k+d minus at t_k: what the NN's past outputs will still do to the error, added to the
        measured error (P0 - P with P = z^-d P0). It has no feedforward, residual or sensor part, so a
        model error there does not bias what the NN learns."""
        step = self.lin.propagate          # no disturbance terms: the NN's part alone
        f0, x0 = self._nn_model
        f, x = f0, x0
        q = self._nn_volts
        for u in q:                       # [t_k, t_k+1), ..., [t_k+d-1, t_k+d)
            f, x = step(f, x, u, 0.0)
        # this sample's NN voltage and the feedback's reaction to the predicted state, for [t_k+d, t_k+d+1)
        q.append(self.nn.output_V - self._kf * f - self._kx * x)
        self._nn_model = step(f0, x0, q.popleft(), 0.0)
        return f - f0

    def _tripped(self, time_s: float) -> None:
        """The monitor found an oscillation. First trip (NN on): freeze the NN, which decays to 0,
        and watch again after 3 ``nn_freeze_decay_s`` (the NN-off law may be stable: the `paper`
        mismatch case is). A trip with the NN frozen or off, with ``controller.robust_fallback``:
        switch to the fallback feedback poles and residual filter (latched); with
        ``fallback_nn_relearn`` the NN then adapts again (from its decayed weights) on the fallback,
        and a further trip freezes it for good."""
        reason = self.monitor.reason
        if self.fallback:
            # a trip while the NN relearns on the fallback: freeze it for good (the fallback as designed)
            self.nn.freeze(reason + " (NN relearning on the robust fallback)")
        elif self.cp.nn_enabled and not self.nn.frozen_reason:
            self.nn.freeze(reason)
            self.monitor.reset(hard=True)
            self._rearm_s = time_s + 3.0 * self.cp.nn_freeze_decay_s
            return
        elif self.cp.robust_fallback:
            self.fallback, self.fallback_reason = True, reason
            (self._kf, self._kx), self._a_res = self._k_fallback, self._a_res_fallback
            if self.cp.nn_enabled and self.cp.fallback_nn_relearn:
                # the NN (decayed to ~0 by now) adapts again on the slower design, the monitor watching
                # it: the oscillation it was frozen for was the nominal design's (docs/results.md)
                self.nn.frozen_reason = ""
                self.monitor.reset(hard=True)
                self._rearm_s = time_s + 3.0 * self.cp.nn_freeze_decay_s
                return
        self.monitor.reset(hard=True)
        self._rearm_s = math.inf          # nothing more to fall back to

    @property
    def adaptation_frozen(self) -> bool:
        return self.nn.frozen

    @property
    def freeze_reason(self) -> str:
        """Why adaptation is frozen (``''``: it is not) and what the law did about it."""
        r = self.nn.frozen_reason
        if not r:
            return ""
        r += "; NN decaying to 0" if self.cp.nn_freeze_decay_s > 0.0 else "; NN output held"
        return r + (f"; robust fallback feedback on after a second {self.fallback_reason}" if self.fallback else "")

    def divergence(self, max_weight_norm: float = math.inf) -> str:
        """``''`` while the law's state is finite and the NN weight norm within ``max_weight_norm``,
        else the fault. A few float operations and one dot product over the weights.
        """
        w2 = self.nn.weight_norm_squared()
        xi, nf = self._xi, self._nf
        s = self.z1_N + self.z2_N_s + self._u_ff + self.nn.output_V + (0.0 if xi is None else xi) + (0.0 if nf is None else nf)
        if w2 <= max_weight_norm * max_weight_norm and math.isfinite(s):
            return ""
        bad = _first_non_finite((("z1_N", self.z1_N), ("z2_N_s", self.z2_N_s), ("u_ff_V", self._u_ff),
                                 ("nn_output_V", self.nn.output_V), ("xi_A", xi), ("residual_filter_N_s", nf),
                                 ("nn_weights", w2)))
        return bad or f"controller NN weight norm {math.sqrt(w2):.6g} > {max_weight_norm:g}"


class LiteralBackstepping(AdaptiveBackstepping):
    """The paper's continuous-time law, eq. (16)/(18), sampled as it stands (mode ``literal``).

    Evaluated at t_k on the latest estimates and held (ZOH) from t_k+1: no delay compensation, no
    discretisation. No oscillation monitor either (it would freeze this law's NN within 0.25 s
    on `paper`: the law as printed oscillates). Eq. (16)'s f_hat prints alpha_1 where the derivation of eq. (15) needs alpha_1'
    (dimensional check); alpha_1' is used. The NN term and eq. (20) are as in ``adaptive``.
    """

    name = "literal"

    def compute(self, inp: ControlInput) -> float:
        c, K1, K2 = self.c, self.cp.K1, self.cp.K2
        v, acc, nf = inp.cylinder_velocity_m_s, inp.cylinder_accel_m_s2, inp.nn_force_rate_N_s
        z1 = inp.force_N - inp.ref_N
        dfl = c.n1 * inp.spool_hat_A - c.n2 * v - c.n3 * inp.force_N + c.n4 + nf
        alpha1 = -K1 * z1 + inp.ref_rate_N_s                           # eq. (14)
        z2 = dfl - alpha1
        dalpha1 = -K1 * (dfl - inp.ref_rate_N_s) + inp.ref_accel_N_s2
        g = c.tau / (c.n1 * c.ks)
        f_hat = inp.spool_hat_A / c.ks + g * (c.n2 * acc + c.n3 * dfl + dalpha1)   # eq. (16), alpha_1 -> alpha_1'
        u = -g * (z1 + K2 * z2) + f_hat + self.nn.output(inp.spool_hat_A, alpha1)  # eq. (18)
        # no oscillation monitor: the law as printed oscillates by design (the comparator of ``adaptive``);
        # the NN's dead zone, filter and projection apply (they are part of _NnCompensator)
        self.nn.adapt(z1 * self._volts_per_N)
        self.z1_N, self.z2_N_s = z1, z2
        return saturate(u, self.u_limit_V)


class PidFeedforward:
    """PID on the measured force error plus the model-inverse feedforward of the reference.

    Tuning (``pid.tuning: simc``): Skogestad's SIMC rules on the first-order-plus-dead-time model of
    the valve-dominated loop, G(s) = K e^{-theta s} / (tau s + 1) with K = n1 k_s / n3 (N/V),
    theta = delay T + T/2 (hold) + 1/n3 (the leakage lag), tau_c = theta:
    Kp = tau / (K (tau_c + theta)), Ti = min(tau, 4 (tau_c + theta)), Td = 0.
    Feedforward: x_v^ff = (x_r' + n3 x_r - n4 + n2 x_c') / n1, u^ff = (tau x_v^ff' + x_v^ff) / k_s
    (eq. (1) inverted, x_c'' terms included), evaluated one sample ahead for the delay.
    """

    name = "pid"

    def __init__(self, model: PlantParams, pp: PidParams, period_s: float):
        self.c = c = coefficients(model)
        self.pp, self.T = pp, period_s
        self.u_limit_V = model.valve_voltage_limit_V
        if pp.tuning == "simc":
            k = c.n1 * c.ks / c.n3
            theta = 1.5 * period_s + 1.0 / c.n3
            tc = pp.closed_loop_time_constant_s or theta
            self.kp, self.ti, self.td = c.tau / (k * (tc + theta)), min(c.tau, 4.0 * (tc + theta)), 0.0
        else:
            self.kp, self.ti, self.td = pp.kp_V_per_N, pp.ti_s, pp.td_s
        self.reset()

    def reset(self, keep_weights: bool = False) -> None:
        """Start afresh (``keep_weights``: no weights here, accepted for a uniform interface)."""
        self.integral_V = 0.0
        self.prev_error_N = 0.0
        self.z1_N = self.z2_N_s = 0.0

    def divergence(self, max_weight_norm: float = math.inf) -> str:
        """``''`` while the integrator and errors are finite, else the fault (no weights to bound)."""
        if math.isfinite(self.integral_V + self.prev_error_N + self.z1_N):
            return ""
        return _first_non_finite((("integral_V", self.integral_V), ("prev_error_N", self.prev_error_N),
                                  ("z1_N", self.z1_N)))

    def compute(self, inp: ControlInput) -> float:
        c, T = self.c, self.T
        e = inp.ref_N - inp.force_N
        u_ff = 0.0
        if self.pp.feedforward:
            h = T
            r = inp.ref_N + h * inp.ref_rate_N_s + 0.5 * h * h * inp.ref_accel_N_s2
            dr = inp.ref_rate_N_s + h * inp.ref_accel_N_s2
            v = inp.cylinder_velocity_m_s + h * inp.cylinder_accel_m_s2
            xv = (dr + c.n3 * r - c.n4 + c.n2 * v) / c.n1
            dxv = (inp.ref_accel_N_s2 + c.n3 * dr + c.n2 * inp.cylinder_accel_m_s2) / c.n1
            u_ff = (c.tau * dxv + xv) / c.ks
        p = self.kp * e
        d = self.kp * self.td * (e - self.prev_error_N) / T
        u = u_ff + p + self.integral_V + d
        sat = saturate(u, self.u_limit_V)
        if sat == u:  # conditional integration: no wind-up while saturated
            self.integral_V += self.kp * T / self.ti * e
        self.prev_error_N = e
        self.z1_N = -e
        return sat


def make_controller(kind: str, model: PlantParams, cp: ControllerParams, pp: PidParams, period_s: float,
                    delay_samples: int = 1):
    """Controller by mode name: ``adaptive`` (default), ``literal`` or ``pid``.

    ``delay_samples``: the loop's computation delay; ``adaptive`` predicts over it (``literal`` and
    ``pid`` ignore it, as printed / as tuned).
    """
    if kind == "adaptive":
        return AdaptiveBackstepping(model, cp, period_s, delay_samples)
    if kind == "literal":
        return LiteralBackstepping(model, cp, period_s)
    if kind == "pid":
        return PidFeedforward(model, pp, period_s)
    raise ValueError(f"unknown controller {kind!r}; allowed: adaptive, pid, literal")
