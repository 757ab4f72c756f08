"""Online estimate of the valve-to-force gain the model misses (issue 13, the campaign; not in the paper).

Why: with the leakage pole n3 (3035 1/s) faster than the loop, the force follows the spool
quasi-statically, F_L ~ (n1/n3) x_v - (n2/n3) x_c' + n4/n3 (eq. (1), F_L' small against n3 F_L), so
the loop gain from the voltage to the force is G = k_s n1/n3 = k_s a K_q / (2 K_c + C_in + C_ec)
(core.model.coefficients). The issue's box draws the model's K_q, k_s and K_c apart from the truth's:
the truth's G is 0.13-8.2 times the model's (docs/results.md, "Loop-gain adaptation"). The law's
gains and the observer's are designed for the model's G; measured on `paper` with only K_c wrong,
a truth 2.6 times stronger than the model trips the oscillation monitor at the start and leaves the
fallback at 4.7 N, while the same error with K_q scaled alike (G right) gives 0.076 N.

What: :class:`LoopGainEstimator` regresses the measured force on the quasi-static relation of the
model, y = F_L, phi = [G_m x_vu, -(n2/n3) x_c', F_s] with x_vu the spool the model's valve (k_s, tau,
exact zero-order-hold step) makes of the *sent* voltages (so the estimate does not depend on its own
output), by recursive least squares with forgetting (``memory_s``; the covariance forgets only while
its trace is below the prior's, no wind-up on a hold). Its first coefficient is g = G_truth / G_model.
:class:`LoopGainMap` applies it as a voltage map around the observer and the law, like
core.loop.ValveFlowMap: both see the effective voltage g u of the applied u, and the law's voltage v
is sent as v / g. So both keep their designed poles with the truth's gain. g is clipped to
[``min``, ``max``], and smoothed (``smoothing_s``) so the map moves slower than the loop.

The observer's and the controller's cores each hold an estimator fed by the same measurements, so
they compute the same g (one node does not wait for the other's).

Leakage rescheduling (:class:`LeakageSchedule`): a truth *weaker* than the model (g < 1) is not
mapped (measured worse, ``gain_min`` 1); below ``leakage_gain_floor`` the gain excess is read as the
model's leakage K_c + C_in + C_ec being too low. Why that field: in G only the leakage varies by
more than 2x between rigs and over time (K_c is the valve's null linearisation), and the
widened box draws it over 0.125-4x against 0.7-1.7x for K_q and k_s. A too low leakage is a
too slow model force pole n3 (down to ~400 1/s against the truth's 3035 1/s), which the sampled law
cannot absorb: measured on the shipped campaign, the model's n3 set to the truth's turns 0.62 into
0.89 success. n3 itself is not observable here (beta cancels out of the quasi-static relation and
the pole is faster than the loop), but the gain is: the observer and the law switch to the design for
the model with its leakage scaled by s = floor / g, so the rescheduled model reads g = floor (its
force pole faster than the base model's by s). The designs are precomputed on a geometric grid
(``leakage_grid_ratio``, up to ``leakage_max_factor``) before the loop runs, and the factor in use
moves with a hysteresis of ``leakage_hysteresis`` grid steps.
"""
from __future__ import annotations

import dataclasses
import math

from .model import coefficients
from .params import ControllerParams, PlantParams

__all__ = ["DesignBank", "LeakageSchedule", "LoopGainEstimator", "LoopGainMap", "leakage_scaled"]


class LoopGainEstimator:
    """RLS estimate of g = G_truth / G_model (see the module doc). Plain floats: 3 parameters."""

    def __init__(self, model: PlantParams, cp: ControllerParams, period_s: float):
        c = coefficients(model)
        self.G_N_per_A = c.n1 / c.n3                 # quasi-static force per A of spool
        self.kv_N_s_per_m = c.n2 / c.n3              # quasi-static force per m/s of x_c'
        self.force_scale_N = cp.spool_range_A * self.G_N_per_A   # normalises y and phi
        self.a = math.exp(-period_s / c.tau)
        self.b = (1.0 - self.a) * c.ks
        self.lam = math.exp(-period_s / cp.gain_memory_s)
        self.g_min, self.g_max = cp.gain_min, cp.gain_max
        self.r_min = 1.0 / cp.gain_max     # the unmapped ratio's clip (LeakageSchedule), symmetric in log
        self.g0 = cp.gain_initial
        self.beta = 1.0 - math.exp(-period_s / cp.gain_smoothing_s) if cp.gain_smoothing_s > 0.0 else 1.0
        self.p0 = cp.gain_prior ** 2
        self.tied = cp.gain_regressors == "tied"
        # the same low-pass on y and phi: the static relation holds between the filtered signals, and
        # what the model's valve gets wrong (tau) and a transient's oscillation stay out of the fit
        self.af = 1.0 - math.exp(-2.0 * math.pi * cp.gain_filter_hz * period_s) if cp.gain_filter_hz > 0.0 else 1.0
        self.reset()

    def reset(self) -> None:
        self.xvu_A = None
        self.theta = [self.g0, 1.0, 0.0]
        p0 = self.p0
        self.P = [[p0, 0.0, 0.0], [0.0, p0, 0.0], [0.0, 0.0, p0]]
        self.gain = self.g0
        self.ratio = self.g0      # g smoothed alike but clipped to [1 / gain_max, gain_max] only
        self.samples = 0
        self.yf = self.p1f = self.p2f = None

    def update(self, force_N: float, u_sent_V: float, velocity_m_s: float) -> float:
        """One sample: the force measured at t_k, the voltage sent over [t_k, t_k+1), x_c' at t_k; returns g."""
        if self.xvu_A is None:
            # the model's valve at rest on the voltage held at the start
            self.xvu_A = u_sent_V * self.b / (1.0 - self.a)
        s = 1.0 / self.force_scale_N
        p1, p2, p3 = self.G_N_per_A * self.xvu_A * s, -self.kv_N_s_per_m * velocity_m_s * s, 1.0
        if self.tied:   # one g on the model's whole quasi-static force (the x_c' column left at 0)
            p1, p2 = p1 + p2, 0.0
        y = force_N * s
        if self.yf is None:
            self.yf, self.p1f, self.p2f = y, p1, p2
        else:
            af = self.af
            self.yf += af * (y - self.yf)
            self.p1f += af * (p1 - self.p1f)
            self.p2f += af * (p2 - self.p2f)
        y, p1, p2 = self.yf, self.p1f, self.p2f
        P, th = self.P, self.theta
        q1 = P[0][0] * p1 + P[0][1] * p2 + P[0][2] * p3
        q2 = P[1][0] * p1 + P[1][1] * p2 + P[1][2] * p3
        q3 = P[2][0] * p1 + P[2][1] * p2 + P[2][2] * p3
        den = self.lam + p1 * q1 + p2 * q2 + p3 * q3
        k1, k2, k3 = q1 / den, q2 / den, q3 / den
        err = y - (th[0] * p1 + th[1] * p2 + th[2] * p3)
        th[0] += k1 * err
        th[1] += k2 * err
        th[2] += k3 * err
        q = (q1, q2, q3)
        k = (k1, k2, k3)
        for i in range(3):
            Pi = P[i]
            for j in range(3):
                Pi[j] -= k[i] * q[j]
        if P[0][0] + P[1][1] + P[2][2] < 3.0 * self.p0:
            inv = 1.0 / self.lam
            for Pi in P:
                Pi[0] *= inv
                Pi[1] *= inv
                Pi[2] *= inv
        self.xvu_A = self.a * self.xvu_A + self.b * u_sent_V
        if math.isfinite(th[0]):
            g, r = min(max(th[0], self.g_min), self.g_max), min(max(th[0], self.r_min), self.g_max)
        else:
            g, r = self.gain, self.ratio
        self.gain += self.beta * (g - self.gain)
        self.ratio += self.beta * (r - self.ratio)
        self.samples += 1
        return self.gain


class LoopGainMap:
    """The voltage map of g: effective = g u for the observer and the law, sent = v / g (saturated)."""

    def __init__(self, model: PlantParams, cp: ControllerParams, period_s: float, enabled: bool = True):
        """``enabled`` False: the identity whatever ``cp.gain_adaptation`` (the PID baseline as tuned)."""
        self.estimator = LoopGainEstimator(model, cp, period_s) if cp.gain_adaptation and enabled else None
        # leakage rescheduling rides on the estimate: the owner (core.loop) switches its designs to
        # :attr:`leakage_level` (the same level in the observer's and the controller's core)
        self.schedule = LeakageSchedule(cp, period_s) if self.estimator is not None and cp.leakage_schedule else None
        self.u_limit_V = model.valve_voltage_limit_V
        self._k = None

    @property
    def active(self) -> bool:
        return self.estimator is not None

    @property
    def gain(self) -> float:
        return self.estimator.gain if self.estimator is not None else 1.0

    @property
    def leakage_level(self) -> int:
        """Index of the leakage design in use (0: the model as configured)."""
        return self.schedule.level if self.schedule is not None else 0

    def reset(self) -> None:
        if self.estimator is not None:
            self.estimator.reset()
            self._k = None
        if self.schedule is not None:
            self.schedule.reset()

    def observe(self, sample: int, force_N: float, u_sent_V: float, velocity_m_s: float) -> float:
        """Feed the measurement of ``sample`` once (a repeat of the same sample is not fed twice); g."""
        if self.estimator is None:
            return 1.0
        if sample != self._k:
            self._k = sample
            est = self.estimator
            est.update(force_N, u_sent_V, velocity_m_s)
            if self.schedule is not None:
                self.schedule.update(est.ratio, est.samples)
        return self.estimator.gain

    def command(self, v_V: float) -> float:
        u = v_V / self.gain
        return min(max(u, -self.u_limit_V), self.u_limit_V) if math.isfinite(u) else 0.0


def leakage_scaled(model: PlantParams, factor: float) -> PlantParams:
    """``model`` with its leakage (K_c and C_in + C_ec) times ``factor``: n3 and n4 times it (eq. (1))."""
    if factor == 1.0:
        return model
    return dataclasses.replace(model, flow_pressure_coeff_m3_per_s_Pa=model.flow_pressure_coeff_m3_per_s_Pa * factor,
                               leakage_m3_per_s_Pa=model.leakage_m3_per_s_Pa * factor)


class LeakageSchedule:
    """Which leakage factor of the design grid is in use, from the unmapped loop-gain ratio g.

    The grid: ``factors[j] = leakage_grid_ratio ** j``, j = 0 (the model as configured) up to
    ``leakage_max_factor``. The wanted factor is s = max(1, floor / g); on the log grid it is
    ``w = log(s) / log(ratio)`` steps, and the level in use moves to round(w) (clipped to the grid)
    when |w - level| > 0.5 + hysteresis. Not before ``leakage_start_s`` of estimator data."""

    def __init__(self, cp: ControllerParams, period_s: float):
        self.floor = cp.leakage_gain_floor
        self.log_step = math.log(cp.leakage_grid_ratio)
        n = int(math.floor(math.log(cp.leakage_max_factor) / self.log_step + 1e-9))
        self.factors = tuple(cp.leakage_grid_ratio ** j for j in range(n + 1))
        self.band = 0.5 + cp.leakage_hysteresis
        self.start_samples = int(round(cp.leakage_start_s / period_s))
        self.reset()

    def reset(self) -> None:
        self.level = 0
        self.changes = 0

    def wanted(self, ratio: float) -> float:
        """Grid steps (real) of the factor wanted for the ratio g: log(max(1, floor / g)) / log(ratio)."""
        return math.log(self.floor / ratio) / self.log_step if ratio < self.floor else 0.0

    def update(self, ratio: float, samples: int) -> bool:
        """One estimate (``samples``: how many the estimator has seen); True if the level moved."""
        if samples < self.start_samples or not math.isfinite(ratio):
            return False
        w = self.wanted(ratio)
        if abs(w - self.level) <= self.band:
            return False
        level = min(max(int(math.floor(w + 0.5)), 0), len(self.factors) - 1)
        if level == self.level:
            return False
        self.level = level
        self.changes += 1
        return True


class DesignBank:
    """The designs of a schedule's levels: ``bank[j]`` is ``design(leakage_scaled(model, factors[j]))``.

    ``precompute`` True computes them all here (a node, before its real-time phase: one design
    costs ~5 ms, far beyond a 1 ms sample); False computes each when first asked for (offline runs,
    where most levels are never visited)."""

    def __init__(self, design, model: PlantParams, factors, precompute: bool = False):
        self._design, self._model, self.factors = design, model, tuple(factors)
        self._cache: dict = {}
        if precompute:
            for j in range(len(self.factors)):
                self[j]

    def computed(self) -> dict:
        """{level: design} computed so far (every level after ``precompute``)."""
        return dict(sorted(self._cache.items()))

    def __getitem__(self, j: int):
        d = self._cache.get(j)
        if d is None:
            d = self._cache[j] = self._design(leakage_scaled(self._model, self.factors[j]))
        return d
