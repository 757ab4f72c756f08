"""RBF-NN state observer, eq. (8) with weight update law (11), in the sampled-data loop.

State z = [F_L, x_v]^T, output y = C z = F_L (from the chamber pressures), x_v unmeasured.

Interpretation (docs/interpretation.md, eq. (3)-(8)):
- A is the linear part of eq. (1), A = [[-n3, n1], [0, -1/tau]] (Hurwitz, (C, A) observable), and
  G(z, u) is split into its known part (-n2 x_c' + n4, k_s u / tau) and an unknown residual that the
  NN W S_1(H z_bar) approximates (eq. (5)); with an exact model the residual is zero and the NN
  only has to stay small. A 16-neuron NN cannot learn the known input term k_s u / tau itself.
- The NN works in normalised coordinates z_n = N^{-1} z, N = diag(force_range, k_s u_max), with
  H = diag(1/force_range, 1/(k_s u_max), 1/u_max) on z_bar = [F_L, x_v, u]; the paper's eta and
  theta then apply to the dimensionless output error y_tilde / force_range.
- Sampled data: instead of integrating eq. (8) with a held measurement, each sample does an exact
  one-sample prediction of the linear part (ZOH on u, x_c' ramped with the model's x_c'') and a
  correction with the discrete gain L_d that puts the eigenvalues of (I - L_d C) Phi at
  exp(-p T) for the two configured continuous poles p. Eq. (11) is integrated once per sample
  with the prediction error y - C z_hat^- and A_c = A - L C, L placing the same continuous poles.
- Residual learning (issue 13 item 4, ``observer.residual_learning_rate`` > 0, off by default): the
  force row of W no longer follows eq. (11) but takes over the lumped residual state d (the part of
  dF_L/dt the model misses) as a function of the NN's inputs, by NLMS or RLS on d, moving what it
  learns out of d (bumpless). Measured: it learns (94-99 % of d's variance on `robust`) but does not
  improve tracking at any observer bandwidth tried; docs/interpretation.md, "Observer NN that learns".
- Noise-aware gain (issue 13 item 6, ``observer.measurement_noise_std_N`` > 0, off by default): L_d
  is the steady-state Kalman gain for that F_L noise and a random walk of d (scipy's DARE) instead
  of the pole placement. Measured: quieter holds, worse tracking on `robust`; same section.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy.linalg import solve_discrete_are

from .discrete import LinearStep, ackermann, linear_step
from .model import Coefficients, coefficients
from .params import ObserverParams, PlantParams, SensorParams
from .rbf import RbfLayer


def continuous_gain(n1: float, n3: float, tau: float, p_fast: float, p_slow: float) -> tuple[float, float]:
    """L = [L1, L2] with eig(A - L C) = {-p_fast, -p_slow}, A = [[-n3, n1], [0, -1/tau]], C = [1, 0]."""
    l1 = p_fast + p_slow - n3 - 1.0 / tau
    l2 = (p_fast * p_slow - (n3 + l1) / tau) / n1
    return l1, l2


def discrete_gain(phi: np.ndarray, z_poles) -> np.ndarray:
    """Predictor-corrector gain L_d with eig((I - L_d C) Phi) = z_poles, C = [1, 0, ...].

    (I - L C) Phi = Phi - L (C Phi): the dual of state feedback on (Phi^T, (C Phi)^T).
    """
    return ackermann(phi.T, phi[0, :], z_poles)


def kalman_gain(phi: np.ndarray, q_diag, r: float) -> np.ndarray:
    """Steady-state predictor-corrector (Kalman) gain for x+ = Phi x + w, y = C x + v, C = [1, 0, ...].

    ``q_diag``: per-sample variances of w (state units^2), ``r``: variance of v (N^2). The a-priori
    covariance P solves the filter DARE (scipy's control DARE on (Phi^T, C^T)); L = P C^T / (C P C^T + r).
    """
    n = phi.shape[0]
    c = np.zeros((n, 1))
    c[0, 0] = 1.0
    p = solve_discrete_are(phi.T, c, np.diag(np.asarray(q_diag, dtype=float)), np.array([[r]]))
    return p[:, 0] / (p[0, 0] + r)


def force_noise_std_N(plant: PlantParams, sensors: SensorParams) -> float:
    """Std of the measured F_L = A1 p_A - A2 p_B (N): per channel white noise plus the A/D's uniform
    quantisation (lsb^2 / 12), the two channels independent. The ``measurement_noise_std_N`` that
    matches a sensor model (``robust``: 420 Pa, 16 bit over 21 MPa -> 0.1665 N)."""
    lsb = sensors.pressure_range_Pa / (2**sensors.adc_bits - 1) if sensors.adc_bits else 0.0
    var_p = sensors.pressure_noise_std_Pa ** 2 + lsb * lsb / 12.0
    return math.sqrt((plant.area_A_m2 ** 2 + plant.area_B_m2 ** 2) * var_p)


class ObserverDesign(NamedTuple):
    """What :meth:`RbfObserver.design` computes for a model (see there)."""

    c: Coefficients
    lin: LinearStep
    ld: tuple
    dir: np.ndarray


class RbfObserver:
    """Estimates (F_L N, x_v A) once per sample; see the module docstring for the equations."""

    def __init__(self, model: PlantParams, op: ObserverParams, period_s: float):
        self.op = op
        self.period_s = period_s
        # optional extended states: a lumped residual delta of dF_L/dt (order 1: held over a sample;
        # order 2: with its rate, ramped over a sample), estimated by the same predictor-corrector
        self.disturbance_order = op.disturbance_order if op.disturbance_pole_rad_s > 0.0 else 0
        u_max = model.valve_voltage_limit_V
        self._norm = np.array([op.force_range_N, model.valve_gain_A_per_V * u_max])   # N = diag(...)
        self.c, self.lin, self.ld, self._dir = self.design(model)
        c = self.c
        self._out = self._norm * op.nn_output_scale
        # residual learning (issue 13 item 4): the force row of W learns the lumped residual in units of
        # the model's own F_L rate scale n3 * force_range (weights O(1) for a residual O(n4))
        # nn_output_scale = 0 switches the whole NN off (the campaign's observer_nn_off), this row too
        self.learn = op.residual_learning_rate > 0.0 and op.nn_output_scale > 0.0 and self.disturbance_order >= 1
        if self.learn:
            self._out[0] = c.n3 * op.force_range_N
            self._mu = min(op.residual_learning_rate * period_s, 1.0)
        # third NN input: u as eq. (7)'s z_bar, or the cylinder velocity (the residual's n2 x_c' part;
        # u would make the learnt residual a function of the command the controller computes from it)
        self._by_velocity = op.residual_velocity_range_m_s > 0.0
        third = op.residual_velocity_range_m_s if self._by_velocity else u_max
        spool = op.residual_spool_range_A if op.residual_spool_range_A > 0.0 else c.ks * u_max
        self.basis = RbfLayer(op.neurons, (op.force_range_N, spool, third))
        # RLS (residual_memory_s > 0): the weight covariance of the force row, forgetting factor, cap
        self._rls = self.learn and op.residual_memory_s > 0.0
        self._lam = math.exp(-period_s / op.residual_memory_s) if self._rls else 1.0
        self._P = np.zeros((op.neurons, op.neurons))
        self._Ps = np.zeros(op.neurons)
        self.W = np.zeros((2, op.neurons))
        self._dW = np.zeros_like(self.W)   # preallocated: no per-sample arrays in the update
        self._g = np.zeros(2)
        self.reset()

    def design(self, model: PlantParams) -> ObserverDesign:
        """The model-dependent part of the observer: eq. (1)'s coefficients, the exact one-sample step,
        the predictor-corrector gain L_d and eq. (11)'s direction (for leakage rescheduling,
        core.loop_gain.LeakageSchedule; the NN's normalisation stays the configured model's)."""
        op, period_s = self.op, self.period_s
        c = coefficients(model)
        lin = linear_step(c, period_s)
        zp = [math.exp(-op.pole_fast_rad_s * period_s), math.exp(-op.pole_slow_rad_s * period_s)]
        n = 2 + self.disturbance_order
        phi = np.zeros((n, n))
        phi[:2, :2] = lin.phi
        if self.disturbance_order >= 1:
            phi[:2, 2], phi[2, 2] = lin.gd0, 1.0
        if self.disturbance_order == 2:
            phi[:2, 3], phi[2, 3], phi[3, 3] = lin.gd1, period_s, 1.0
        zp += [math.exp(-op.disturbance_pole_rad_s * period_s)] * self.disturbance_order
        if op.measurement_noise_std_N > 0.0 and self.disturbance_order >= 1:
            # noise-aware bandwidth (issue 13 item 6): the gain trades the F_L noise variance against a
            # random walk of the lumped residual (and of its rate for order 2); no process noise on
            # F_L, x_v: what the model misses is in the residual, not in white noise on them
            q = np.zeros(n)
            q[-1] = op.disturbance_walk ** 2 * period_s
            ld = kalman_gain(phi, q, op.measurement_noise_std_N ** 2).tolist()
        else:
            ld = discrete_gain(phi, zp).tolist()
        l1, l2 = continuous_gain(c.n1, c.n3, c.tau, op.pole_fast_rad_s, op.pole_slow_rad_s)
        ac = np.array([[-c.n3 - l1, c.n1], [-l2, -1.0 / c.tau]])
        acn = np.diag(1.0 / self._norm) @ ac @ np.diag(self._norm)
        # eq. (11) direction (y_n^T C A_cn^{-1})^T, per unit normalised output error
        direction = np.linalg.solve(acn.T, np.array([1.0, 0.0])) * op.nn_output_scale
        return ObserverDesign(c, lin, tuple(ld + [0.0] * (4 - n)), direction)

    def use_design(self, d: ObserverDesign) -> None:
        """Switch to design ``d`` between two samples, bumpless: the lumped residual state takes up the
        change of eq. (1)'s -n3 F_L + n4 at the current estimate, so the next prediction is unchanged."""
        if self.disturbance_order >= 1:
            self.disturbance_N_s += (d.c.n3 - self.c.n3) * self.force_N - (d.c.n4 - self.c.n4)
        self.c, self.lin, self.ld, self._dir = d

    def reset(self, force_N: float = 0.0, spool_A: float = 0.0) -> None:
        """Start from (force_N, spool_A) with fresh seeded initial weights W0 ~ U[0, weight_init_max]."""
        self.force_N, self.spool_A = float(force_N), float(spool_A)
        self.W[:] = np.random.default_rng(self.op.seed).uniform(0.0, self.op.weight_init_max, self.W.shape)
        if self.learn:
            self.W[0] = 0.0   # a learnt residual starts from the model (W0 of Table 1 would be a bias of ~n4)
            self._P[:] = np.eye(self.op.neurons) * self.op.residual_rls_p0
        self.innovation_N = 0.0
        self._taken = 0.0           # residual moved from the disturbance state into the NN at the last sample, N/s
        self.disturbance_N_s = 0.0
        self.disturbance_rate_N_s2 = 0.0
        self.nn_rate = (0.0, 0.0)   # NN term of eq. (8) in physical units (N/s, A/s)

    def start_at_rest(self, u_held_V: float, dxc_m_s: float) -> None:
        """After :meth:`reset` at the first measurement, taken with the plant at rest (``observer.start_at_rest``):
        the spool where the held voltage settles, x_v = k_s u (eq. (1)'s valve at rest), and the lumped
        residual that makes eq. (8)'s F_L' zero there, -(n1 x_v - n2 x_c' - n3 F_L + n4 + NN term).

        Interpretation (the paper starts its observer at zero): the model's own holding opening
        (reset's default) and a zero residual claim that the model holds the measured force with
        the model's voltage; a model with other leakage/flow gains than the rig then asks at once for
        its own holding voltage instead of the one holding the rig, a step of 0.7 V on `robust`
        (a 68 N kick in the first 2 ms). Starting from what the rig shows (at rest, this voltage)
        the first command is the held one (bumpless)."""
        c = self.c
        self.spool_A = c.ks * u_held_V
        if self.disturbance_order >= 1:
            nf, _ = self.nn_term(self.force_N, self.spool_A, dxc_m_s if self._by_velocity else u_held_V)
            self.disturbance_N_s = -(c.n1 * self.spool_A - c.n2 * dxc_m_s - c.n3 * self.force_N + c.n4 + nf)
            self.nn_rate = (nf + self.disturbance_N_s, self.nn_rate[1])

    def nn_term(self, force_N: float, spool_A: float, u_V: float) -> tuple[float, float]:
        """W_hat S_1(H z_bar_hat) of eq. (7)-(8) in physical units (N/s, A/s); ``u_V`` is the cylinder
        velocity (m/s) instead when ``residual_velocity_range_m_s`` > 0."""
        s = self.basis(force_N, spool_A, u_V)
        g0, g1 = np.dot(self.W, s, out=self._g).tolist()
        o0, o1 = self._out.tolist()      # plain floats: the same products as numpy's scalars, cheaper
        return g0 * o0, g1 * o1

    def update(self, y_force_N: float, u_applied_V: float, dxc_m_s: float, ddxc_m_s2: float) -> tuple[float, float]:
        """Advance from the previous sample to this one and correct with the new measurement.

        Parameters
        ----------
        y_force_N : measured F_L at this sample, N.
        u_applied_V : valve voltage that was held over the past sample, V.
        dxc_m_s, ddxc_m_s2 : cylinder velocity and acceleration at the previous sample.
        Returns the corrected estimate (F_L N, x_v A).
        """
        c = self.c
        nf, nx = self.nn_term(self.force_N, self.spool_A, dxc_m_s if self._by_velocity else u_applied_V)
        d0 = -c.n2 * dxc_m_s + c.n4 + nf + self.disturbance_N_s
        d1 = -c.n2 * ddxc_m_s2 + self.disturbance_rate_N_s2
        f_pred, x_pred = self.lin.propagate(self.force_N, self.spool_A, u_applied_V, d0, d1, nx)
        innov = y_force_N - f_pred
        self.force_N = f_pred + self.ld[0] * innov
        self.spool_A = x_pred + self.ld[1] * innov
        self.disturbance_N_s += self.period_s * self.disturbance_rate_N_s2 + self.ld[2] * innov
        self.disturbance_rate_N_s2 += self.ld[3] * innov
        # eq. (11): W' = -eta (y~^T C A_c^{-1})^T S^T - theta |y~| W  (normalised y~), one Euler step
        yn = innov / self.op.force_range_N
        s = self.basis.out  # activations at the prediction's start, as used in the prediction
        T = self.period_s
        dw = np.multiply.outer(self._dir, s, out=self._dW)
        dw *= T * self.op.learning_rate * yn
        if self.learn:
            dw[0] = 0.0
            w0 = self.W[0].copy()   # e-modification would leak the learnt residual: row 0 is not damped
            self.W -= dw
            self.W *= 1.0 - T * self.op.damping * abs(yn)
            self.W[0] = w0
            self._transfer(s)
        else:
            self.W -= dw
            self.W *= 1.0 - T * self.op.damping * abs(yn)
        # the residual the prediction used plus the correction (the transfer leaves the sum as it is)
        if self.learn:
            # the learnt residual at the corrected state (third input as in the prediction): the controller
            # predicts from here, and the NN at the last state lags a residual swinging at ~4e6 N/s^2 on
            # `robust` (measured: robust 1.07 -> 0.84 N with NLMS, 1.84 -> 1.35 N with RLS)
            third = dxc_m_s if self._by_velocity else u_applied_V
            nf_now, _ = self.nn_term(self.force_N, self.spool_A, third)
            self.innovation_N, self.nn_rate = innov, (nf_now + self.disturbance_N_s, nx)
        else:
            self.innovation_N, self.nn_rate = innov, (nf + self.disturbance_N_s, nx)
        return self.force_N, self.spool_A

    def _transfer(self, s: np.ndarray) -> None:
        """Residual learning, the force row's replacement of eq. (11): the error of the NN's model of
        the total residual nf + d at the activations ``s`` is d itself. NLMS (``residual_memory_s`` 0)
        moves the NN output at ``s`` by mu d (mu = eta_r T) whatever the activations; RLS (memory > 0)
        by the least-squares gain over the past ~memory seconds (16 x 16 covariance, forgetting only
        while its trace is below p0 * neurons: no wind-up on a hold). What the NN took is taken off
        d, so the corrected estimate and the residual at ``s`` are unchanged (bumpless); over the
        states the loop visits the NN carries the state-dependent part of the residual and d the
        rest. A dead zone on |d| keeps an exact model's numerical residual from moving the weights;
        a projection keeps |W_force| <= residual_weight_max."""
        d = self.disturbance_N_s
        op = self.op
        self._taken = 0.0
        if abs(d) <= op.residual_dead_zone_N_s:
            return
        ss = float(np.dot(s, s))
        if ss <= 1e-12:
            return
        w = self.W[0]
        old = float(np.dot(w, s))
        if self._rls:
            # recursive least squares of the total residual on S: the error is d (what W does not explain)
            P, ps = self._P, np.dot(self._P, s, out=self._Ps)
            k = ps / (self._lam + float(np.dot(s, ps)))
            w += (d / self._out[0]) * k
            P -= np.outer(k, ps)
            if np.trace(P) < self.op.residual_rls_p0 * s.size:   # forgetting with a bounded covariance (no wind-up)
                P /= self._lam
        else:
            w += (self._mu * d / (self._out[0] * ss)) * s
        norm = float(np.linalg.norm(w))
        if norm > op.residual_weight_max:     # projection onto the ball; the state keeps what the NN could not take
            w *= op.residual_weight_max / norm
        self._taken = (float(np.dot(w, s)) - old) * self._out[0]
        self.disturbance_N_s = d - self._taken

    def weight_norm(self) -> float:
        return float(np.linalg.norm(self.W))

    def divergence(self, max_innovation_N: float = math.inf, max_residual_N_s: float = math.inf,
                   max_weight_norm: float = math.inf) -> str:
        """``''`` while the observer is sane, else the fault: a non-finite state, or the last
        innovation, the force residual (NN term + disturbance state, N/s) or the weight norm beyond
        its bound. A few float comparisons and one 2 x neurons dot product (NaN fails every one).
        """
        w2 = float(np.vdot(self.W, self.W))
        if not (abs(self.innovation_N) <= max_innovation_N and abs(self.nn_rate[0]) <= max_residual_N_s
                and w2 <= max_weight_norm * max_weight_norm
                and math.isfinite(self.force_N + self.spool_A + self.disturbance_N_s + self.disturbance_rate_N_s2
                                  + self.nn_rate[1])):
            for name, v in (("force_hat_N", self.force_N), ("spool_hat_A", self.spool_A),
                            ("disturbance_N_s", self.disturbance_N_s),
                            ("disturbance_rate_N_s2", self.disturbance_rate_N_s2),
                            ("residual_spool_A_s", self.nn_rate[1]), ("weights", w2)):
                if not math.isfinite(v):
                    return f"observer state {name} is not finite ({v})"
            if not abs(self.innovation_N) <= max_innovation_N:
                return f"innovation |{self.innovation_N:.6g}| N > {max_innovation_N:g} N"
            if not abs(self.nn_rate[0]) <= max_residual_N_s:
                return f"force residual |{self.nn_rate[0]:.6g}| N/s > {max_residual_N_s:g} N/s"
            return f"observer weight norm {math.sqrt(w2):.6g} > {max_weight_norm:g}"
        return ""
