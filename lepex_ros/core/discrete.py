"""Exact discretisation of eq. (1)'s linear (F_L, x_v) part for the sampled-data loop.

Over one sample of length T with the valve voltage held (ZOH) and the remaining input of the
F_L equation, d(t) = -n2 x_c'(t) + n4 + (NN term), taken affine in time (d0 + d1 (t - t_k)),

    [F_L; x_v](t_k + T) = Phi [F_L; x_v](t_k) + G_u u + G_d0 d0 + G_d1 d1 + G_x e_x

with A = [[-n3, n1], [0, -1/tau]], computed once with one matrix exponential of an augmented
matrix (Van Loan). ``e_x`` is a constant rate added to dx_v/dt (the observer's NN term).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from .model import Coefficients


@dataclass(frozen=True)
class LinearStep:
    """Sampled (F_L, x_v) model: ``phi`` (2x2) and input columns ``gu, gd0, gd1, gx`` (each length 2)."""

    phi: np.ndarray
    gu: np.ndarray
    gd0: np.ndarray
    gd1: np.ndarray
    gx: np.ndarray
    period_s: float

    def propagate(self, f: float, xv: float, u: float, d0: float, d1: float = 0.0, ex: float = 0.0) -> tuple[float, float]:
        """One sample ahead, in plain floats (called every tick)."""
        (p11, p12), (p21, p22) = self._phi
        (u1, u2), (a1, a2), (b1, b2), (x1, x2) = self._g
        return (p11 * f + p12 * xv + u1 * u + a1 * d0 + b1 * d1 + x1 * ex,
                p21 * f + p22 * xv + u2 * u + a2 * d0 + b2 * d1 + x2 * ex)

    def __post_init__(self):
        # plain-float copies: numpy scalar indexing costs more than the arithmetic at 1 kHz
        object.__setattr__(self, "_phi", tuple(map(tuple, self.phi.tolist())))
        object.__setattr__(self, "_g", tuple(tuple(g.tolist()) for g in (self.gu, self.gd0, self.gd1, self.gx)))


def linear_step(c: Coefficients, period_s: float) -> LinearStep:
    """Exact ZOH / first-order-hold discretisation of the (F_L, x_v) part of eq. (1)."""
    # Van Loan: augmented state [F, x_v, u, d0, d1, e_x, s] where u, d0, d1, e_x are held constants
    # and s' = d1 (so s(t) = d1 t is the ramp part of d, fed into dF/dt).
    m = np.zeros((7, 7))
    m[:2, :2] = [[-c.n3, c.n1], [0.0, -1.0 / c.tau]]
    m[1, 2] = c.ks / c.tau      # u  -> dx_v/dt
    m[0, 3] = 1.0               # d0 -> dF/dt
    m[1, 5] = 1.0               # e_x -> dx_v/dt
    m[0, 6] = 1.0               # s  -> dF/dt
    m[6, 4] = 1.0               # s' = d1
    e = expm(m * period_s)
    phi, gu, gd0, gd1, gx = e[:2, :2], e[:2, 2], e[:2, 3], e[:2, 4], e[:2, 5]
    return LinearStep(phi, gu, gd0, gd1, gx, period_s)


def ackermann(phi: np.ndarray, b: np.ndarray, z_poles) -> np.ndarray:
    """Row gain K with eig(Phi - b K) = z_poles, single input (Ackermann's formula, any order)."""
    n = phi.shape[0]
    b = np.asarray(b, dtype=float).reshape(n)
    ctrb = np.column_stack([np.linalg.matrix_power(phi, i) @ b for i in range(n)])
    coeffs = np.real_if_close(np.poly(np.asarray(z_poles)), tol=1e6).real  # conjugate pairs give real coefficients
    char = sum(a * np.linalg.matrix_power(phi, n - i) for i, a in enumerate(coeffs))
    e_n = np.zeros(n)
    e_n[-1] = 1.0
    return np.linalg.solve(ctrb.T, e_n) @ char


PHI3_SERIES = tuple(1.0 / math.factorial(j + 3) for j in reversed(range(18)))   # highest power first


def phi_functions(z: float) -> tuple[float, float, float, float]:
    """(e^z, phi_1(z), phi_2(z), phi_3(z)) of a real z, phi_k(z) = sum_j z^j / (j + k)! (exponential
    integrators). Taylor series for |z| < 1 (the closed forms cancel there), else the recurrence
    phi_{k+1} = (phi_k - 1/k!) / z from phi_1 = expm1(z) / z (no cancellation for |z| >= 1)."""
    if abs(z) < 1.0:
        # phi_3 by 18 terms of its series (|z|^18 / 21! < 1e-19; Horner), then phi_2, phi_1 from it
        p3 = 0.0
        for c in PHI3_SERIES:
            p3 = p3 * z + c
        p2 = 0.5 + z * p3
        p1 = 1.0 + z * p2
        return math.exp(z), p1, p2, p3
    p1 = math.expm1(z) / z
    p2 = (p1 - 1.0) / z
    return math.exp(z), p1, p2, (p2 - 0.5) / z


def _doubled(e, p1, p2, p3):
    """(e^{2y}, phi_1..3(2y)) from (e^y, phi_1..3(y)) (floats or arrays)."""
    s = e + 1.0
    return e * e, 0.5 * s * p1, 0.25 * (p1 + s * p2), 0.125 * (0.5 * p1 + p2 + s * p3)


def etdrk4_coefficients(rate_1_s: float, h_s: float) -> tuple[float, float, float, float, float, float]:
    """Scalar coefficients of Cox & Matthews' ETDRK4 for x' = L x + N(x, t), L = -``rate_1_s``, step ``h_s``:
    (E, E2, Q, F1, F2, F3) = (e^{Lh}, e^{Lh/2}, h/2 phi_1(Lh/2), h (phi_1 - 3 phi_2 + 4 phi_3),
    2 h (phi_2 - 2 phi_3), h (4 phi_3 - phi_2)) at Lh. With L = 0 they give classical RK4's weights
    (1, 1, h/2, h/6, h/3, h/6). Cox & Matthews, J. Comput. Phys. 176 (2002), eq. (26)-(29).
    The phi's at Lh from those at Lh/2 by the doubling identities (one evaluation; all terms of one
    sign for L <= 0, so no cancellation): e^{2y} = (e^y)^2, phi_1(2y) = (e^y + 1) phi_1(y) / 2,
    phi_2(2y) = (phi_1 + (e^y + 1) phi_2)(y) / 4, phi_3(2y) = (phi_1 / 2 + phi_2 + (e^y + 1) phi_3)(y) / 8."""
    e2, q1, q2, q3 = phi_functions(-0.5 * rate_1_s * h_s)
    e, p1, p2, p3 = _doubled(e2, q1, q2, q3)
    return (e, e2, 0.5 * h_s * q1, h_s * (p1 - 3.0 * p2 + 4.0 * p3), 2.0 * h_s * (p2 - 2.0 * p3),
            h_s * (4.0 * p3 - p2))
