"""B independent truth plants stepped together: arrays of shape (B,) per state, per-element parameters.

The first brick of issue 15's batch loop. :class:`BatchPlant` holds B plants of one kind (``eq1`` or
``two_chamber``, core/plants.py), each with its own :class:`~.params.PlantParams`, initial force and
angle, and advances all of them one sample with per-element held voltages (V, shape (B,)). The
arithmetic is the scalar plants', written once over numpy arrays (branches by ``np.where``), with
the same integrators (``rk4``, ``etd4``) and sub-steps: each element equals its own scalar plant
to float rounding (test/test_batch_plant.py: <= 1e-9 N for mixed parameters and voltages).

Initial states come from the scalar plants (the two-chamber rest state is a root search per element,
once). Throughput against B: ``python -m lepex_ros.core.batch_plant`` (docs/BENCHMARKS.md).
"""
from __future__ import annotations

import math
import time
from typing import Sequence

import numpy as np

from .discrete import PHI3_SERIES, _doubled
from .params import PlantParams
from .plants import (DEFAULT_INTEGRATOR, END_STOP_DAMPING_N_S_PER_M, END_STOP_STIFFNESS_N_PER_M, INTEGRATORS,
                     make_plant)

KINDS = ("eq1", "two_chamber")


def phi_functions(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised :func:`~.discrete.phi_functions`: (e^z, phi_1, phi_2, phi_3), series for |z| < 1."""
    z = np.asarray(z, dtype=float)
    small = np.abs(z) < 1.0
    p3 = np.zeros_like(z)
    for c in PHI3_SERIES:
        p3 *= z
        p3 += c
    s2 = 0.5 + z * p3
    s1 = 1.0 + z * s2
    zs = np.where(small, 1.0, z)            # the recurrence, where it is taken, never divides by a small z
    r1 = np.expm1(zs) / zs
    r2 = (r1 - 1.0) / zs
    r3 = (r2 - 0.5) / zs
    return np.exp(z), np.where(small, s1, r1), np.where(small, s2, r2), np.where(small, p3, r3)


def etdrk4_coefficients(rate_1_s: np.ndarray, h_s: float) -> tuple[np.ndarray, ...]:
    """Vectorised :func:`~.discrete.etdrk4_coefficients`: (E, E2, Q, F1, F2, F3) per element."""
    e2, q1, q2, q3 = phi_functions(-0.5 * np.asarray(rate_1_s, dtype=float) * h_s)
    e, p1, p2, p3 = _doubled(e2, q1, q2, q3)
    return (e, e2, 0.5 * h_s * q1, h_s * (p1 - 3.0 * p2 + 4.0 * p3), 2.0 * h_s * (p2 - 2.0 * p3),
            h_s * (4.0 * p3 - p2))


def _col(values) -> np.ndarray:
    return np.array(values, dtype=float)


class BatchPlant:
    """B plants of ``kind`` with per-element ``params``; state arrays of shape (B,).

    ``force_N``, ``phi_rad``: per element (or one for all), the scalar plants' initial conditions
    (``spool_A`` None: at rest holding the force). Outputs after each :meth:`step`: ``force_N``,
    ``pressure_A_Pa``, ``pressure_B_Pa``, ``spool_A``, ``joint_angle_rad``, ``joint_velocity_rad_s``
    (arrays (B,)).
    """

    def __init__(self, kind: str, params: Sequence[PlantParams], force_N=0.0, phi_rad=0.0, spool_A=None,
                 integrator: str = DEFAULT_INTEGRATOR):
        if kind not in KINDS:
            raise ValueError(f"batch plant kind {kind!r}; allowed: {', '.join(KINDS)}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"plant integrator {integrator!r}; allowed: {', '.join(INTEGRATORS)}")
        params = list(params)
        b = len(params)
        if b == 0:
            raise ValueError("batch plant: params is empty (B >= 1 plants)")
        force, phi = np.broadcast_to(np.asarray(force_N, float), (b,)), np.broadcast_to(np.asarray(phi_rad, float), (b,))
        spool = [None] * b if spool_A is None else list(np.broadcast_to(np.asarray(spool_A, float), (b,)))
        self.kind, self.integrator, self.B, self.params = kind, integrator, b, params
        scalars = [make_plant(kind, p, force_N=float(f), phi_rad=float(a), spool_A=s)
                   for p, f, a, s in zip(params, force, phi, spool)]
        self.x = np.array([pl.x for pl in scalars], dtype=float).T.copy()     # (n_states, B)
        self.time_s = 0.0
        self._constants(scalars)
        self._fill()

    def _constants(self, scalars) -> None:
        ps = self.params
        g = [pl.geom for pl in scalars]
        ab, a2b2 = _col([x.a_m * x.b_m for x in g]), _col([x.a_m**2 + x.b_m**2 for x in g])
        self.ab, self.a2b2, self.two_ab = ab, a2b2, 2.0 * ab
        self.g0, self.l0 = _col([x.gamma0_rad for x in g]), _col([x.l0_m for x in g])
        self.fv, self.fc = _col([p.viscous_friction_N_s_per_m for p in ps]), _col([p.coulomb_friction_N for p in ps])
        self.inv_vs = _col([1.0 / p.coulomb_smoothing_m_per_s for p in ps])
        self.inertia = _col([p.mass_kg * p.mass_center_m**2 for p in ps])
        self.mgr = _col([p.mass_kg * p.gravity_m_s2 * p.mass_center_m for p in ps])
        self.lo = _col([p.dead_length_m - p.neutral_length_m for p in ps])
        self.hi = self.lo + _col([p.stroke_m for p in ps])
        self.u_limit = _col([p.valve_voltage_limit_V for p in ps])
        c = [pl.c for pl in scalars]
        self.ks, self.tau = _col([x.ks for x in c]), _col([x.tau for x in c])
        self.rv = 1.0 / self.tau
        self.a1, self.a2 = _col([p.area_A_m2 for p in ps]), _col([p.area_B_m2 for p in ps])
        self.null = _col([x.null_force_N for x in c])
        self.ps = _col([p.supply_pressure_Pa for p in ps])
        if self.kind == "eq1":
            self.n1, self.n2, self.n3, self.n4 = (_col([getattr(x, k) for x in c]) for k in ("n1", "n2", "n3", "n4"))
        else:
            self.half = 0.5 * self.ps
            self.beta = _col([p.bulk_modulus_Pa for p in ps])
            self.h0 = _col([pl.h0 for pl in scalars])
            self.kqa = _col([pl.kq[0] / math.sqrt(0.5 * p.supply_pressure_Pa) for pl, p in zip(scalars, ps)])
            self.kqb = _col([pl.kq[1] / math.sqrt(0.5 * p.supply_pressure_Pa) for pl, p in zip(scalars, ps)])
            self.ca, self.cb = _col([pl.cleak[0] for pl in scalars]), _col([pl.cleak[1] for pl in scalars])
            self.va0, self.vb0 = self.a1 * self.h0, self.a2 * self.h0
        self._etd = {}

    # ------------------------------------------------------------------ right-hand sides
    def _joint(self, phi, w, force):
        """(x_c, x_c', phi'') per element: :func:`~.plants.joint_terms` over arrays."""
        g = self.g0 + phi
        length = np.sqrt(self.a2b2 - self.two_ab * np.cos(g))
        arm = self.ab * np.sin(g) / length
        xc = length - self.l0
        dxc = arm * w
        k_es, d_es = END_STOP_STIFFNESS_N_PER_M, END_STOP_DAMPING_N_S_PER_M
        below, above = xc < self.lo, xc > self.hi
        if below.any() or above.any():
            stop = np.where(below, -k_es * (xc - self.lo) - d_es * np.minimum(dxc, 0.0),
                            np.where(above, -k_es * (xc - self.hi) - d_es * np.maximum(dxc, 0.0), 0.0))
            force = force + stop
        dw = (arm * (force - self.fv * dxc - self.fc * np.tanh(dxc * self.inv_vs)) - self.mgr * np.sin(phi)) / self.inertia
        return xc, dxc, dw

    def _f(self, x, u):
        if self.kind == "eq1":
            phi, w, force, xv = x
            _, dxc, dw = self._joint(phi, w, force)
            return (w, dw, self.n1 * xv - self.n2 * dxc - self.n3 * force + self.n4, (self.ks * u - xv) / self.tau)
        phi, w, pa, pb, xv = x
        xc, dxc, dw = self._joint(phi, w, self.a1 * pa - self.a2 * pb)
        pos = xv >= 0.0
        qa = self.kqa * xv * np.sqrt(np.maximum(np.where(pos, self.ps - pa, pa), 0.0))
        qb = self.kqb * xv * np.sqrt(np.maximum(np.where(pos, pb, self.ps - pb), 0.0))
        return (w, dw,
                self.beta / (self.va0 + self.a1 * xc) * (qa - self.ca * (pa - self.half) - self.a1 * dxc),
                self.beta / (self.vb0 - self.a2 * xc) * (-qb - self.cb * (pb - self.half) + self.a2 * dxc),
                (self.ks * u - xv) / self.tau)

    def _f_stacked(self, x: np.ndarray, u: np.ndarray, ku: np.ndarray) -> np.ndarray:
        """:meth:`_f` on the state as one (n_states, B) array, returning one: the same expressions element
        by element, with the two chambers as (2, B) rows (signs +-1 folded into the constants: x - (-y)
        and (-1) y are exact, so every float is :meth:`_f`'s). ``ku`` = k_s u (constant over a sample)."""
        out = np.empty_like(x)
        if self.kind == "eq1":
            phi, w, force, xv = x
            _, dxc, dw = self._joint(phi, w, force)
            out[0], out[1] = w, dw
            out[2] = self.n1 * xv - self.n2 * dxc - self.n3 * force + self.n4
            out[3] = (ku - xv) / self.tau
            return out
        phi, w = x[0], x[1]
        p, xv = x[2:4], x[4]
        xc, dxc, dw = self._joint(phi, w, self.a1 * x[2] - self.a2 * x[3])
        pos = xv >= 0.0
        st = self._stacked
        d = np.where(np.stack((pos, ~pos)), st["ps"] - p, p)
        q = st["kq"] * xv * np.sqrt(np.maximum(d, 0.0))
        out[0], out[1] = w, dw
        out[2:4] = self.beta / (st["v0"] + st["sa"] * xc) * (st["sign"] * q - st["c"] * (p - self.half) - st["sa"] * dxc)
        out[4] = (ku - xv) / self.tau
        return out

    @property
    def _stacked(self) -> dict:
        st = self.__dict__.get("_stacked_c")
        if st is None:
            st = self.__dict__["_stacked_c"] = {
                "ps": self.ps, "kq": np.stack((self.kqa, self.kqb)), "v0": np.stack((self.va0, self.vb0)),
                "sa": np.stack((self.a1, -self.a2)), "sign": np.array([[1.0], [-1.0]]),
                "c": np.stack((self.ca, self.cb))}
        return st

    def chamber_rates_1_s(self) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`~.plants.TwoChamberPlant.chamber_rates_1_s` per element."""
        _, _, pa, pb, xv = self.x
        floor = 0.01 * self.half
        pos = xv >= 0.0
        da, db = np.where(pos, self.ps - pa, pa), np.where(pos, pb, self.ps - pb)
        ga = 0.5 * self.kqa * np.abs(xv) / np.sqrt(np.maximum(da, floor))
        gb = 0.5 * self.kqb * np.abs(xv) / np.sqrt(np.maximum(db, floor))
        xc = self.cylinder_position_m
        return (self.beta / (self.a1 * (self.h0 + xc)) * (self.ca + ga),
                self.beta / (self.a2 * (self.h0 - xc)) * (self.cb + gb))

    # ------------------------------------------------------------------ stepping
    def step(self, u_V, dt_s: float, substeps: int) -> np.ndarray:
        """Advance every element ``dt_s`` with its ``u_V`` held (saturated at its valve limit); return F_L (N)."""
        u = np.minimum(np.maximum(np.broadcast_to(np.asarray(u_V, float), (self.B,)), -self.u_limit), self.u_limit)
        h = dt_s / substeps
        if self.integrator == "rk4":
            self._rk4(u, h, substeps)
        else:
            self._etd4(u, h, substeps)
        self.time_s += dt_s
        self._fill()
        return self.force_N

    def _clamp(self, x):
        if self.kind == "two_chamber":          # pressures clamped at zero after each sub-step
            x[2] = np.maximum(x[2], 0.0)
            x[3] = np.maximum(x[3], 0.0)
        return x

    def _rk4(self, u, h, n):
        """Classical RK4 with the state stacked (n_states, B): each stage one array expression, the same
        floats per element as the scalar plant's (x + h/2 k, x + h/6 (k1 + 2 k2 + 2 k3 + k4))."""
        f, hh, h6 = self._f_stacked, 0.5 * h, h / 6.0
        ku = self.ks * u
        x = np.array(self.x, dtype=float)
        for _ in range(n):
            a = f(x, u, ku)
            b = f(x + hh * a, u, ku)
            c = f(x + hh * b, u, ku)
            d = f(x + h * c, u, ku)
            x = x + h6 * (a + 2.0 * b + 2.0 * c + d)
            if self.kind == "two_chamber":      # pressures clamped at zero after each sub-step
                np.maximum(x[2:4], 0.0, out=x[2:4])
        self.x = x

    def _etd_stack(self, h):
        """Rates (1/s) of the linear states as an (m, B) array (eq1: F_L, x_v; two-chamber: p_A, p_B, x_v)
        and their ETDRK4 coefficients (E, E2, Q, F1, F2, F3), each (m, B)."""
        if self.kind == "eq1":
            if h not in self._etd:
                if len(self._etd) >= 64:        # bounded for callers that vary the step
                    self._etd.clear()
                rates = np.stack((self.n3, self.rv))
                self._etd[h] = rates, etdrk4_coefficients(rates, h)
            return self._etd[h]
        ra, rb = self.chamber_rates_1_s()
        rates = np.stack((ra, rb, self.rv))     # one pass over (3, B): a third of the numpy calls
        return rates, etdrk4_coefficients(rates, h)

    def _etd4(self, u, h, n):
        """Cox & Matthews' ETDRK4 with diagonal L = -rates, as the scalar plants' ``etd4`` step, the linear
        states stacked (m, B). The joint states (rate 0) take classical RK4's stages, as in the scalar step."""
        f, hh, h6 = self._f, 0.5 * h, h / 6.0
        r, (e, e2, q, f1, f2, f3) = self._etd_stack(h)
        p0, p1, x = self.x[0], self.x[1], self.x[2:].copy()
        for _ in range(n):
            k = f((p0, p1, *x), u)
            nu = np.array(k[2:]) + r * x
            s0, s1 = k[0], k[1]
            a = e2 * x + q * nu
            k = f((p0 + hh * k[0], p1 + hh * k[1], *a), u)
            na = np.array(k[2:]) + r * a
            s0, s1 = s0 + 2.0 * k[0], s1 + 2.0 * k[1]
            b = e2 * x + q * na
            k = f((p0 + hh * k[0], p1 + hh * k[1], *b), u)
            nb = np.array(k[2:]) + r * b
            s0, s1 = s0 + 2.0 * k[0], s1 + 2.0 * k[1]
            c = e2 * a + q * (2.0 * nb - nu)
            k = f((p0 + h * k[0], p1 + h * k[1], *c), u)
            nc = np.array(k[2:]) + r * c
            p0, p1 = p0 + h6 * (s0 + k[0]), p1 + h6 * (s1 + k[1])
            x = e * x + f1 * nu + f2 * (na + nb) + f3 * nc
            if self.kind == "two_chamber":      # pressures clamped at zero after each sub-step
                np.maximum(x[:2], 0.0, out=x[:2])
        self.x = np.vstack((p0, p1, x))

    def _fill(self) -> None:
        phi, w = self.x[0], self.x[1]
        g = self.g0 + phi
        length = np.sqrt(self.a2b2 - 2.0 * self.ab * np.cos(g))
        self.cylinder_position_m = length - self.l0
        self.joint_angle_rad, self.joint_velocity_rad_s = phi, w
        self.spool_A = self.x[-1]
        if self.kind == "eq1":
            self.force_N = self.x[2]
            d = self.force_N - self.null
            self.pressure_A_Pa = self.ps / 2 + d / (2 * self.a1)
            self.pressure_B_Pa = self.ps / 2 - d / (2 * self.a2)
        else:
            self.pressure_A_Pa, self.pressure_B_Pa = self.x[2], self.x[3]
            self.force_N = self.a1 * self.x[2] - self.a2 * self.x[3]


def throughput_plant_s_per_s(kind: str, p: PlantParams, batch: int, substeps: int, integrator: str,
                             samples: int = 200, period_s: float = 1e-3, repeats: int = 3) -> float:
    """Plant-seconds per wall-second of a :class:`BatchPlant` of ``batch`` copies of ``p`` under a random-walk
    voltage per element (best of ``repeats`` runs of ``samples`` samples)."""
    rng = np.random.default_rng(0)
    u = -0.844 + np.cumsum(rng.normal(0.0, 0.05, (samples, batch)), axis=0)
    best = math.inf
    for _ in range(repeats):
        plant = BatchPlant(kind, [p] * batch, integrator=integrator)
        t0 = time.perf_counter()
        for row in u:
            plant.step(row, period_s, substeps)
        best = min(best, time.perf_counter() - t0)
    return batch * samples * period_s / best


def main(argv=None) -> int:
    import argparse

    from .params import load_config

    ap = argparse.ArgumentParser(prog="python -m lepex_ros.core.batch_plant", description="batch plant throughput")
    ap.add_argument("--config", default="config/paper_rig.yaml")
    ap.add_argument("--batch", type=int, nargs="*", default=[1, 8, 32, 128, 512])
    ap.add_argument("--samples", type=int, default=200)
    a = ap.parse_args(argv)
    p = load_config(a.config).plant
    print(f"{'plant':<12} {'integrator':<10} {'substeps':>8} " + " ".join(f"{'B=' + str(b):>9}" for b in a.batch)
          + "   (plant-s per wall-s)")
    for kind, integ, n in (("two_chamber", "rk4", 10), ("two_chamber", "etd4", 3), ("eq1", "rk4", 10),
                           ("eq1", "etd4", 3)):
        rates = [throughput_plant_s_per_s(kind, p, b, n, integ, samples=a.samples) for b in a.batch]
        print(f"{kind:<12} {integ:<10} {n:>8} " + " ".join(f"{r:>9.1f}" for r in rates))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
