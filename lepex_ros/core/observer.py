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
"""
from __future__ import annotations

import math

import numpy as np

from .discrete import ackermann, linear_step
from .model import coefficients
from .params import ObserverParams, PlantParams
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


class RbfObserver:
    """Estimates (F_L N, x_v A) once per sample; see the module docstring for the equations."""

    def __init__(self, model: PlantParams, op: ObserverParams, period_s: float):
        self.c = c = coefficients(model)
        self.op = op
        self.period_s = period_s
        self.lin = linear_step(c, period_s)
        zp = [math.exp(-op.pole_fast_rad_s * period_s), math.exp(-op.pole_slow_rad_s * period_s)]
        # optional extended states: a lumped residual delta of dF_L/dt (order 1: held over a sample;
        # order 2: with its rate, ramped over a sample), estimated by the same predictor-corrector
        self.disturbance_order = op.disturbance_order if op.disturbance_pole_rad_s > 0.0 else 0
        n = 2 + self.disturbance_order
        phi = np.zeros((n, n))
        phi[:2, :2] = self.lin.phi
        if self.disturbance_order >= 1:
            phi[:2, 2], phi[2, 2] = self.lin.gd0, 1.0
        if self.disturbance_order == 2:
            phi[:2, 3], phi[2, 3], phi[3, 3] = self.lin.gd1, period_s, 1.0
        zp += [math.exp(-op.disturbance_pole_rad_s * period_s)] * self.disturbance_order
        ld = discrete_gain(phi, zp).tolist()
        self.ld = tuple(ld + [0.0] * (4 - n))
        l1, l2 = continuous_gain(c.n1, c.n3, c.tau, op.pole_fast_rad_s, op.pole_slow_rad_s)
        ac = np.array([[-c.n3 - l1, c.n1], [-l2, -1.0 / c.tau]])
        u_max = model.valve_voltage_limit_V
        self._norm = np.array([op.force_range_N, c.ks * u_max])          # N = diag(...)
        self._out = self._norm * op.nn_output_scale
        acn = np.diag(1.0 / self._norm) @ ac @ np.diag(self._norm)
        # eq. (11) direction (y_n^T C A_cn^{-1})^T, per unit normalised output error
        self._dir = np.linalg.solve(acn.T, np.array([1.0, 0.0])) * op.nn_output_scale
        self.basis = RbfLayer(op.neurons, (op.force_range_N, c.ks * u_max, u_max))
        self.W = np.zeros((2, op.neurons))
        self._dW = np.zeros_like(self.W)   # preallocated: no per-sample arrays in the update
        self._g = np.zeros(2)
        self.reset()

    def reset(self, force_N: float = 0.0, spool_A: float = 0.0) -> None:
        """Start from (force_N, spool_A) with fresh seeded initial weights W0 ~ U[0, weight_init_max]."""
        self.force_N, self.spool_A = float(force_N), float(spool_A)
        self.W[:] = np.random.default_rng(self.op.seed).uniform(0.0, self.op.weight_init_max, self.W.shape)
        self.innovation_N = 0.0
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
            nf, _ = self.nn_term(self.force_N, self.spool_A, u_held_V)
            self.disturbance_N_s = -(c.n1 * self.spool_A - c.n2 * dxc_m_s - c.n3 * self.force_N + c.n4 + nf)
            self.nn_rate = (nf + self.disturbance_N_s, self.nn_rate[1])

    def nn_term(self, force_N: float, spool_A: float, u_V: float) -> tuple[float, float]:
        """W_hat S_1(H z_bar_hat) of eq. (7)-(8) in physical units (N/s, A/s)."""
        s = self.basis(force_N, spool_A, u_V)
        g = np.dot(self.W, s, out=self._g)
        return float(g[0] * self._out[0]), float(g[1] * self._out[1])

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
        nf, nx = self.nn_term(self.force_N, self.spool_A, u_applied_V)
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
        self.W -= dw
        self.W *= 1.0 - T * self.op.damping * abs(yn)
        self.innovation_N, self.nn_rate = innov, (nf + self.disturbance_N_s, nx)
        return self.force_N, self.spool_A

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
