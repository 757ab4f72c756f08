"""Plant models of the hydraulic ankle: eq. (1) exactly, and a two-chamber higher-fidelity plant.

Both integrate at ``substeps`` sub-steps of the sample with the valve voltage held (zero-order
hold), by one of two integrators (``plant.integrator``, ``loop.plant_integrator``):

- ``rk4``: classical RK4 on every state. Explicit Euler at 1 ms is unstable here (n3 T = 3.0 > 2);
  RK4 needs n3 h < 2.78.
- ``etd4``: Cox & Matthews' ETDRK4 with a diagonal linear part integrated exactly: the spool's
  1/tau (x_v is linear with u held, eq. (1) line 3: exact), eq. (1)'s leakage pole n3 on F_L, and
  on the two-chamber plant each chamber's local decay rate beta/V_i (C_i + |dq_i/dp_i|), taken
  once per sample (:meth:`TwoChamberPlant.chamber_rates_1_s`). The Jacobian's eigenvalues at rest
  (0, +-200 N): two-chamber -0.9, -105..-109, -286 (1/tau), -3140..-3860 (two, the chambers);
  eq1 -0.9, -110, -286, -3012. Both stiff modes are the diagonal ones; what limits the sub-step
  then is the hydraulic-mechanical coupling (w <-> F_L, ~575 rad/s) left in N: measured with the
  full Jacobian as L instead (a 5x5 matrix exponential per sample, too costly in scalar Python),
  eq1 at one sub-step is within 1.9e-5 N and two-chamber at two within 7.4e-5 N of RK4 at 200.
  No stability bound on the sub-step from the leakage pole.
  Measured deviations from RK4 at 200 sub-steps: ``python -m lepex_ros.app.bench.plant``,
  docs/BENCHMARKS.md ("Issue 15, item 1").

Cost: the sim driver steps the truth plant inside its 1 kHz sampling thread, so each plant builds,
once, a right-hand side over plain float arguments with every constant bound in a closure, and its
step unrolls RK4 over the state's scalars (no lists, no attribute lookups in the inner loop). The
joint terms are an inlined copy of :meth:`model.Geometry.kinematics` and
:func:`model.joint_acceleration` (test/test_model_plants.py checks them equal at random states).
Measured (``python -m lepex_ros.app.bench.plant``): the eq. (1) step at 20 sub-steps went from ~500 us
to ~130 us.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .discrete import etdrk4_coefficients
from .model import Geometry, coefficients, holding_spool_A
from .params import LoopParams, PlantParams

END_STOP_STIFFNESS_N_PER_M = 2.0e7   # why: keeps the stroke ends from being crossed in fault runs
END_STOP_DAMPING_N_S_PER_M = 2.0e4
INTEGRATORS = ("rk4", "etd4")
DEFAULT_INTEGRATOR = LoopParams().plant_integrator


@dataclass
class PlantOutput:
    """What the rig's sensors see (plus the unmeasured spool state, for observer evaluation only)."""

    pressure_A_Pa: float = 0.0
    pressure_B_Pa: float = 0.0
    force_N: float = 0.0
    joint_angle_rad: float = 0.0
    joint_velocity_rad_s: float = 0.0
    cylinder_position_m: float = 0.0
    cylinder_velocity_m_s: float = 0.0
    moment_arm_m: float = 0.0
    spool_A: float = 0.0  # truth only: x_v is not measured on the rig


def joint_terms(p: PlantParams, geom: Geometry):
    """``joint(phi, phi', force_N) -> (x_c m, x_c' m/s, phi'' rad/s^2)``: eq. (1) line 1 with the end stops.

    The same arithmetic as ``Geometry.kinematics`` + ``joint_acceleration`` (J = m r^2, tanh-smoothed
    Coulomb friction), plus a stiff spring-damper past either stroke end, with the constants bound.
    """
    ab, a2b2 = geom.a_m * geom.b_m, geom.a_m**2 + geom.b_m**2
    g0, l0 = geom.gamma0_rad, geom.l0_m
    fv, fc, inv_vs = p.viscous_friction_N_s_per_m, p.coulomb_friction_N, 1.0 / p.coulomb_smoothing_m_per_s
    inertia, mgr = p.mass_kg * p.mass_center_m**2, p.mass_kg * p.gravity_m_s2 * p.mass_center_m
    lo = p.dead_length_m - p.neutral_length_m   # x_c limits, m
    hi = lo + p.stroke_m
    k_es, d_es = END_STOP_STIFFNESS_N_PER_M, END_STOP_DAMPING_N_S_PER_M
    sin, cos, sqrt, tanh = math.sin, math.cos, math.sqrt, math.tanh

    def joint(phi, w, force):
        g = g0 + phi
        length = sqrt(a2b2 - 2.0 * ab * cos(g))
        arm = ab * sin(g) / length
        xc = length - l0
        dxc = arm * w
        if xc < lo:
            force += -k_es * (xc - lo) - d_es * min(dxc, 0.0)
        elif xc > hi:
            force += -k_es * (xc - hi) - d_es * max(dxc, 0.0)
        return xc, dxc, (arm * (force - fv * dxc - fc * tanh(dxc * inv_vs)) - mgr * sin(phi)) / inertia

    return joint


def _etd4_two_chamber(f, x, u, h, n, ra, rb, rv, ca, cb, cv, t0=None):
    """``n`` ETDRK4 sub-steps of length ``h`` of the two-chamber state ``x`` (list, updated in place).

    Linear part L = diag(0, 0, -ra, -rb, -rv) (1/s), coefficients ``ca, cb, cv`` from
    :func:`~.discrete.etdrk4_coefficients`; N(x) = f(x) - L x. The joint (L = 0) gets classical RK4's
    stages. ``t0`` not None: ``f`` takes the time first (the worn plant)."""
    ea, ea2, qa, f1a, f2a, f3a = ca
    eb, eb2, qb, f1b, f2b, f3b = cb
    ev, ev2, qv, f1v, f2v, f3v = cv
    hh, h6 = 0.5 * h, h / 6.0
    x0, x1, x2, x3, x4 = x
    for i in range(n):
        if t0 is None:
            k0, k1, k2, k3, k4 = f(x0, x1, x2, x3, x4, u)
        else:
            t = t0 + i * h
            k0, k1, k2, k3, k4 = f(t, x0, x1, x2, x3, x4, u)
        na2, nb2, nv2 = k2 + ra * x2, k3 + rb * x3, k4 + rv * x4      # N at the start
        s0, s1 = k0, k1
        a0, a1 = x0 + hh * k0, x1 + hh * k1
        a2, a3, a4 = ea2 * x2 + qa * na2, eb2 * x3 + qb * nb2, ev2 * x4 + qv * nv2
        if t0 is None:
            k0, k1, k2, k3, k4 = f(a0, a1, a2, a3, a4, u)
        else:
            k0, k1, k2, k3, k4 = f(t + hh, a0, a1, a2, a3, a4, u)
        ma2, mb2, mv2 = k2 + ra * a2, k3 + rb * a3, k4 + rv * a4      # N at a
        s0, s1 = s0 + 2.0 * k0, s1 + 2.0 * k1
        b0, b1 = x0 + hh * k0, x1 + hh * k1
        b2, b3, b4 = ea2 * x2 + qa * ma2, eb2 * x3 + qb * mb2, ev2 * x4 + qv * mv2
        if t0 is None:
            k0, k1, k2, k3, k4 = f(b0, b1, b2, b3, b4, u)
        else:
            k0, k1, k2, k3, k4 = f(t + hh, b0, b1, b2, b3, b4, u)
        la2, lb2, lv2 = k2 + ra * b2, k3 + rb * b3, k4 + rv * b4      # N at b
        s0, s1 = s0 + 2.0 * k0, s1 + 2.0 * k1
        c0, c1 = x0 + h * k0, x1 + h * k1
        c2 = ea2 * a2 + qa * (2.0 * la2 - na2)
        c3 = eb2 * a3 + qb * (2.0 * lb2 - nb2)
        c4 = ev2 * a4 + qv * (2.0 * lv2 - nv2)
        if t0 is None:
            k0, k1, k2, k3, k4 = f(c0, c1, c2, c3, c4, u)
        else:
            k0, k1, k2, k3, k4 = f(t + h, c0, c1, c2, c3, c4, u)
        x0 += h6 * (s0 + k0)
        x1 += h6 * (s1 + k1)
        x2 = max(ea * x2 + f1a * na2 + f2a * (ma2 + la2) + f3a * (k2 + ra * c2), 0.0)
        x3 = max(eb * x3 + f1b * nb2 + f2b * (mb2 + lb2) + f3b * (k3 + rb * c3), 0.0)
        x4 = ev * x4 + f1v * nv2 + f2v * (mv2 + lv2) + f3v * (k4 + rv * c4)
    x[:] = (x0, x1, x2, x3, x4)


class _Plant:
    """Shared state and output code; subclasses give ``_rhs``, ``step`` and ``_fill``."""

    def __init__(self, p: PlantParams):
        self.p = p
        self.c = coefficients(p)
        self.geom = Geometry.from_params(p)
        self.u_limit_V = p.valve_voltage_limit_V
        self.out = PlantOutput()
        self.time_s = 0.0
        self._joint = joint_terms(p, self.geom)
        self.integrator = DEFAULT_INTEGRATOR
        self._etd = {}      # ETDRK4 coefficients of the constant rates, per sub-step length

    @property
    def integrator(self) -> str:
        """``rk4`` (classical RK4 on everything) or ``etd4`` (the stiff linear rates exact, ETDRK4)."""
        return self._integrator

    @integrator.setter
    def integrator(self, name: str) -> None:
        if name not in INTEGRATORS:
            raise ValueError(f"plant integrator {name!r}; allowed: {', '.join(INTEGRATORS)}")
        self._integrator = name

    def _coefficients(self, rate_1_s: float, h_s: float):
        key = (rate_1_s, h_s)
        co = self._etd.get(key)
        if co is None:
            if len(self._etd) >= 64:        # a caller varying the step (the rig emulator's catch-up) must not grow it
                self._etd.clear()
            co = self._etd[key] = etdrk4_coefficients(rate_1_s, h_s)
        return co

    def _rhs(self, x, u):
        """State derivative at ``x`` (sequence) and held voltage ``u`` (list; for tests and analysis)."""
        return list(self._f(*x, u))

    def _saturate(self, u_V: float) -> float:
        return min(max(u_V, -self.u_limit_V), self.u_limit_V)

    def _fill_kinematics(self, phi: float, dphi: float) -> None:
        # Geometry.kinematics' expressions in its order (the same floats), without its call and dM/dphi
        a, b, g = self.geom.a_m, self.geom.b_m, self.geom.gamma0_rad + phi
        length = math.sqrt(a * a + b * b - 2.0 * a * b * math.cos(g))
        xc, arm = length - self.geom.l0_m, a * b * math.sin(g) / length
        o = self.out
        o.joint_angle_rad, o.joint_velocity_rad_s = phi, dphi
        o.cylinder_position_m, o.cylinder_velocity_m_s, o.moment_arm_m = xc, arm * dphi, arm


class Eq1Plant(_Plant):
    """Eq. (1) exactly: state (phi rad, phi' rad/s, F_L N, x_v A).

    Chamber pressures are not states of eq. (1); for a uniform sensor interface they are reported
    as the split the two-chamber plant would have at the same F_L, p_s/2 +- (F_L - F_null)/(2 A_i).
    """

    def __init__(self, p: PlantParams, force_N: float = 0.0, phi_rad: float = 0.0, spool_A: float | None = None):
        """``spool_A`` None: the opening that holds ``force_N`` at rest (eq. (1) with F_L' = 0, x_c' = 0)."""
        super().__init__(p)
        if spool_A is None:
            spool_A = holding_spool_A(self.c, force_N)
        self.x = [phi_rad, 0.0, force_N, spool_A]
        c, joint = self.c, self._joint
        n1, n2, n3, n4, ks, tau = c.n1, c.n2, c.n3, c.n4, c.ks, c.tau

        def f(phi, w, force, xv, u):
            _, dxc, dw = joint(phi, w, force)
            return (w, dw,
                    n1 * xv - n2 * dxc - n3 * force + n4,     # eq. (1), line 2
                    (ks * u - xv) / tau)                       # eq. (1), line 3
        self._f = f
        self._fill()

    def step(self, u_V: float, dt_s: float, substeps: int) -> PlantOutput:
        """Advance ``dt_s`` with ``u_V`` held (saturated at the valve limit); return the new output."""
        u, f = self._saturate(u_V), self._f
        h = dt_s / substeps
        if self._integrator == "etd4":
            self._step_etd4(u, h, substeps)
            self.time_s += dt_s
            self._fill()
            return self.out
        hh, h6 = 0.5 * h, h / 6.0
        x0, x1, x2, x3 = self.x
        for _ in range(substeps):
            a0, a1, a2, a3 = f(x0, x1, x2, x3, u)
            b0, b1, b2, b3 = f(x0 + hh * a0, x1 + hh * a1, x2 + hh * a2, x3 + hh * a3, u)
            c0, c1, c2, c3 = f(x0 + hh * b0, x1 + hh * b1, x2 + hh * b2, x3 + hh * b3, u)
            d0, d1, d2, d3 = f(x0 + h * c0, x1 + h * c1, x2 + h * c2, x3 + h * c3, u)
            x0 += h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
            x1 += h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
            x2 += h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
            x3 += h6 * (a3 + 2.0 * b3 + 2.0 * c3 + d3)
        self.x = [x0, x1, x2, x3]
        self.time_s += dt_s
        self._fill()
        return self.out

    def _step_etd4(self, u: float, h: float, n: int) -> None:
        """ETDRK4 with eq. (1)'s constant diagonal rates exact: F_L's leakage pole n3 and the spool's 1/tau.

        What is left in N (n1 x_v, -n2 x_c', n4, k_s u / tau) is non-stiff, so one sub-step per sample
        keeps the force within ~1e-6 N of RK4 at 200 sub-steps (``python -m lepex_ros.app.bench.plant``)."""
        c = self.c
        rf, rv = c.n3, 1.0 / c.tau
        ef, ef2, qf, f1f, f2f, f3f = self._coefficients(rf, h)
        ev, ev2, qv, f1v, f2v, f3v = self._coefficients(rv, h)
        f = self._f
        hh, h6 = 0.5 * h, h / 6.0
        x0, x1, x2, x3 = self.x
        for _ in range(n):
            k0, k1, k2, k3 = f(x0, x1, x2, x3, u)
            nf, nv = k2 + rf * x2, k3 + rv * x3
            s0, s1 = k0, k1
            a0, a1, a2, a3 = x0 + hh * k0, x1 + hh * k1, ef2 * x2 + qf * nf, ev2 * x3 + qv * nv
            k0, k1, k2, k3 = f(a0, a1, a2, a3, u)
            mf, mv = k2 + rf * a2, k3 + rv * a3
            s0, s1 = s0 + 2.0 * k0, s1 + 2.0 * k1
            b0, b1, b2, b3 = x0 + hh * k0, x1 + hh * k1, ef2 * x2 + qf * mf, ev2 * x3 + qv * mv
            k0, k1, k2, k3 = f(b0, b1, b2, b3, u)
            lf, lv = k2 + rf * b2, k3 + rv * b3
            s0, s1 = s0 + 2.0 * k0, s1 + 2.0 * k1
            c0, c1 = x0 + h * k0, x1 + h * k1
            c2, c3 = ef2 * a2 + qf * (2.0 * lf - nf), ev2 * a3 + qv * (2.0 * lv - nv)
            k0, k1, k2, k3 = f(c0, c1, c2, c3, u)
            x0 += h6 * (s0 + k0)
            x1 += h6 * (s1 + k1)
            x2 = ef * x2 + f1f * nf + f2f * (mf + lf) + f3f * (k2 + rf * c2)
            x3 = ev * x3 + f1v * nv + f2v * (mv + lv) + f3v * (k3 + rv * c3)
        self.x = [x0, x1, x2, x3]

    def _fill(self):
        phi, w, f, xv = self.x
        p, o = self.p, self.out
        self._fill_kinematics(phi, w)
        o.force_N, o.spool_A = f, xv
        d = f - self.c.null_force_N
        o.pressure_A_Pa = p.supply_pressure_Pa / 2 + d / (2 * p.area_A_m2)
        o.pressure_B_Pa = p.supply_pressure_Pa / 2 - d / (2 * p.area_B_m2)


class TwoChamberPlant(_Plant):
    """Higher-fidelity plant: state (phi, phi', p_A Pa, p_B Pa, x_v A).

    - Orifice flow by the square-root law, sign-correct for both spool directions (P->A, B->T for
      x_v > 0; P->B, A->T for x_v < 0), normalised so each port's flow gain at the null
      (drops p_s/2) is its nominal gain.
    - A valve matched to the area ratio: port gains 2 Kq A_i / (A1 + A2) (their mean is Kq).
    - Chamber volumes V_A = A1 (h0 + x_c), V_B = A2 (h0 - x_c) with h0 = 2 V0 / (A1 + A2), i.e.
      V0 is the mean chamber volume at the neutral position (interpretation: the paper has no V0).
    - Leakage: each chamber relaxes toward p_s/2 through C_i = 2 A_i (2 Kc + Cin + Cec)/(A1 + A2)
      (valve null leakage dominates Cin + Cec by 1000x on this rig, so the paths are lumped).
    - Saturated valve input, Coulomb + viscous friction, the lever geometry, stroke end stops.
    - Pressures are clamped at zero after each sub-step (no cavitation model).
    With these choices its linearisation at (x_c = 0, p_A = p_B = p_s/2, x_v = 0) has exactly
    eq. (1)'s n1, n2, n3 (tested in test/test_model_plants.py).
    """

    def __init__(self, p: PlantParams, force_N: float = 0.0, phi_rad: float = 0.0, spool_A: float | None = None):
        """``spool_A`` None: at rest holding ``force_N`` (:meth:`rest_state`: both chambers in flow
        balance); given: that opening with the pressures split symmetrically (not at rest)."""
        super().__init__(p)
        a1, a2 = p.area_A_m2, p.area_B_m2
        self.h0 = 2.0 * p.initial_volume_m3 / (a1 + a2)
        self.kq = (2 * p.flow_gain_m3_per_s_A * a1 / (a1 + a2), 2 * p.flow_gain_m3_per_s_A * a2 / (a1 + a2))
        ctot = 2 * p.flow_pressure_coeff_m3_per_s_Pa + p.leakage_m3_per_s_Pa
        self.cleak = (2 * a1 * ctot / (a1 + a2), 2 * a2 * ctot / (a1 + a2))
        if spool_A is None:
            pa, pb, spool_A = self.rest_state(force_N)
        else:
            pa, pb = self.pressures_for_force(force_N)
        self.x = [phi_rad, 0.0, pa, pb, spool_A]
        self._f = self._make_rhs()
        self._fill()

    def _make_rhs(self):
        p, joint = self.p, self._joint
        ps, half, beta = p.supply_pressure_Pa, 0.5 * p.supply_pressure_Pa, p.bulk_modulus_Pa
        a1, a2 = p.area_A_m2, p.area_B_m2
        kqa, kqb = self.kq[0] / math.sqrt(half), self.kq[1] / math.sqrt(half)
        ca, cb = self.cleak
        va0, vb0 = a1 * self.h0, a2 * self.h0
        ks, tau = self.c.ks, self.c.tau
        sqrt = math.sqrt

        def f(phi, w, pa, pb, xv, u):
            xc, dxc, dw = joint(phi, w, a1 * pa - a2 * pb)
            if xv >= 0.0:   # P -> A, B -> T
                qa = kqa * xv * sqrt(max(ps - pa, 0.0))
                qb = kqb * xv * sqrt(max(pb, 0.0))
            else:           # P -> B, A -> T (qa, qb negative: A empties, B fills)
                qa = kqa * xv * sqrt(max(pa, 0.0))
                qb = kqb * xv * sqrt(max(ps - pb, 0.0))
            return (w, dw,
                    beta / (va0 + a1 * xc) * (qa - ca * (pa - half) - a1 * dxc),
                    beta / (vb0 - a2 * xc) * (-qb - cb * (pb - half) + a2 * dxc),
                    (ks * u - xv) / tau)
        return f

    def rest_state(self, force_N: float) -> tuple[float, float, float]:
        """(p_A Pa, p_B Pa, x_v A) at rest (x_c' = 0) holding ``force_N``: each chamber's orifice flow
        balances its leakage toward p_s/2 and A1 p_A - A2 p_B = ``force_N``. Eq. (1)'s holding opening
        is this model's only to first order: starting from it with the symmetric split of
        :meth:`pressures_for_force` kicked the `robust` rig by 31 N in the first millisecond, before
        any command (the start-up the wearer feels first). Solved by nested bisection (scipy's brentq:
        each chamber's balance is monotone in its pressure, the force monotone in the opening)."""
        from scipy.optimize import brentq

        p = self.p
        a1, a2 = p.area_A_m2, p.area_B_m2
        lim = abs(self.c.ks) * p.valve_voltage_limit_V
        try:
            xv = brentq(lambda xv: (lambda pa, pb: a1 * pa - a2 * pb)(*self.chamber_rest_pressures(xv)) - force_N,
                        -lim, lim, xtol=1e-15)
        except ValueError:
            raise ValueError(f"two-chamber plant: no rest state holds {force_N:g} N within the valve's range "
                             f"+-{p.valve_voltage_limit_V:g} V") from None
        return (*self.chamber_rest_pressures(xv), xv)

    def chamber_rest_pressures(self, spool_A: float) -> tuple[float, float]:
        """(p_A Pa, p_B Pa) at rest (x_c' = 0) with the spool held at ``spool_A``: each chamber's orifice
        flow balances its leakage toward p_s/2 (:meth:`rest_state` searches the opening holding a force
        with it; 0: the closed valve, both chambers at p_s/2)."""
        from scipy.optimize import brentq

        p = self.p
        ps, half = p.supply_pressure_Pa, 0.5 * p.supply_pressure_Pa
        kqa, kqb = self.kq[0] / math.sqrt(half), self.kq[1] / math.sqrt(half)
        ca, cb = self.cleak
        xv = spool_A
        # chamber A: inflow kqa xv sqrt(drop) = leakage ca (pa - ps/2); chamber B: the mirror image
        drop_a = (lambda pa: ps - pa) if xv >= 0.0 else (lambda pa: pa)
        drop_b = (lambda pb: pb) if xv >= 0.0 else (lambda pb: ps - pb)
        pa = brentq(lambda pa: kqa * xv * math.sqrt(max(drop_a(pa), 0.0)) - ca * (pa - half), 0.0, ps, xtol=1e-9)
        pb = brentq(lambda pb: -kqb * xv * math.sqrt(max(drop_b(pb), 0.0)) - cb * (pb - half), 0.0, ps, xtol=1e-9)
        return pa, pb

    def pressures_for_force(self, force_N: float) -> tuple[float, float]:
        """Chamber pressures giving ``force_N``, split symmetrically about the null (as Eq1Plant reports)."""
        p = self.p
        d = force_N - self.c.null_force_N
        return p.supply_pressure_Pa / 2 + d / (2 * p.area_A_m2), p.supply_pressure_Pa / 2 - d / (2 * p.area_B_m2)

    def chamber_rates_1_s(self) -> tuple[float, float]:
        """The chambers' local decay rates (1/s) at the current state: -d p_i'/d p_i, each chamber's
        leakage and orifice flow over its current volume, beta / V_i (C_i + |d q_i / d p_i|). The
        linear part the ``etd4`` step integrates exactly over a sample (any rate keeps the scheme
        consistent; this one leaves N non-stiff). The orifice slope is capped where its pressure
        drop falls below 1 % of p_s / 2 (it is infinite at a zero drop)."""
        p = self.p
        ps, half = p.supply_pressure_Pa, 0.5 * p.supply_pressure_Pa
        a1, a2 = p.area_A_m2, p.area_B_m2
        kqa, kqb = self.kq[0] / math.sqrt(half), self.kq[1] / math.sqrt(half)
        _, _, pa, pb, xv = self.x
        xc, floor = self.out.cylinder_position_m, 0.01 * half
        if xv >= 0.0:
            da, db = ps - pa, pb
        else:
            da, db = pa, ps - pb
        ga = 0.5 * kqa * abs(xv) / math.sqrt(max(da, floor))
        gb = 0.5 * kqb * abs(xv) / math.sqrt(max(db, floor))
        beta = p.bulk_modulus_Pa
        return (beta / (a1 * (self.h0 + xc)) * (self.cleak[0] + ga),
                beta / (a2 * (self.h0 - xc)) * (self.cleak[1] + gb))

    def _step_etd4(self, u: float, h: float, n: int, t0=None) -> None:
        """ETDRK4 (:func:`_etd4_two_chamber`) with the chambers' local rates taken once per sample
        and the spool's 1/tau (exact: x_v is linear with u held, eq. (1) line 3)."""
        ra, rb = self.chamber_rates_1_s()
        rv = 1.0 / self.c.tau
        _etd4_two_chamber(self._f, self.x, u, h, n, ra, rb, rv, etdrk4_coefficients(ra, h),
                          etdrk4_coefficients(rb, h), self._coefficients(rv, h), t0)

    def step(self, u_V: float, dt_s: float, substeps: int) -> PlantOutput:
        """Advance ``dt_s`` with ``u_V`` held (saturated at the valve limit); return the new output."""
        u, f = self._saturate(u_V), self._f
        h = dt_s / substeps
        if self._integrator == "etd4":
            self._step_etd4(u, h, substeps)
            self.time_s += dt_s
            self._fill()
            return self.out
        hh, h6 = 0.5 * h, h / 6.0
        x0, x1, x2, x3, x4 = self.x
        for _ in range(substeps):
            a0, a1, a2, a3, a4 = f(x0, x1, x2, x3, x4, u)
            b0, b1, b2, b3, b4 = f(x0 + hh * a0, x1 + hh * a1, x2 + hh * a2, x3 + hh * a3, x4 + hh * a4, u)
            c0, c1, c2, c3, c4 = f(x0 + hh * b0, x1 + hh * b1, x2 + hh * b2, x3 + hh * b3, x4 + hh * b4, u)
            d0, d1, d2, d3, d4 = f(x0 + h * c0, x1 + h * c1, x2 + h * c2, x3 + h * c3, x4 + h * c4, u)
            x0 += h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
            x1 += h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
            x2 = max(x2 + h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2), 0.0)
            x3 = max(x3 + h6 * (a3 + 2.0 * b3 + 2.0 * c3 + d3), 0.0)
            x4 += h6 * (a4 + 2.0 * b4 + 2.0 * c4 + d4)
        self.x = [x0, x1, x2, x3, x4]
        self.time_s += dt_s
        self._fill()
        return self.out

    def _fill(self):
        phi, w, pa, pb, xv = self.x
        o = self.out
        self._fill_kinematics(phi, w)
        o.pressure_A_Pa, o.pressure_B_Pa, o.spool_A = pa, pb, xv
        o.force_N = self.p.area_A_m2 * pa - self.p.area_B_m2 * pb


PLANTS = {"eq1": Eq1Plant, "two_chamber": TwoChamberPlant}


def make_plant(kind: str, p: PlantParams, **initial) -> _Plant:
    """Plant by name: ``eq1`` (paper eq. (1)), ``two_chamber`` (higher fidelity) or ``wearer`` (it, worn)."""
    try:
        return PLANTS[kind](p, **initial)
    except KeyError:
        raise ValueError(f"unknown plant {kind!r}; allowed: {', '.join(PLANTS)}") from None


def closed_valve_rest(kind: str, p: PlantParams) -> dict:
    """The initial state (``make_plant`` keywords ``force_N``, ``phi_rad``, ``spool_A``) of the plant at
    rest with 0 V on the valve: what a rig pressurised with the valve closed settles to.

    The spool is closed (x_v = k_s 0 V = 0); the chambers at their leakage equilibrium, which with a
    closed spool is p_s/2 in both (two-chamber: :meth:`TwoChamberPlant.chamber_rest_pressures` at
    x_v = 0; eq. (1): F_L' = 0 at x_v = 0, the null force n4 / n3); the load force is then
    (A1 - A2) p_s / 2 (316 N on the paper rig); and the joint where that force balances gravity
    (phi'' = 0 at phi' = 0, end stops included; 0.385 rad on the paper rig). With these keywords both
    plants' constructors put the pressures at p_s/2 (the symmetric split of the null force)."""
    c = coefficients(p)
    if kind == "eq1":
        force = c.null_force_N
    else:
        pa, pb = TwoChamberPlant(p, spool_A=0.0).chamber_rest_pressures(0.0)
        force = p.area_A_m2 * pa - p.area_B_m2 * pb
    from scipy.optimize import brentq

    joint = joint_terms(p, Geometry.from_params(p))
    accel = lambda phi: joint(phi, 0.0, force)[2]       # noqa: E731
    lo, hi = -0.5 * math.pi, 0.5 * math.pi
    if accel(lo) * accel(hi) > 0.0:
        raise ValueError(f"{kind} plant: no joint angle in [-pi/2, pi/2] rad balances the closed valve's "
                         f"{force:g} N against gravity")
    phi = brentq(accel, lo, hi, xtol=1e-12)
    return {"force_N": force, "phi_rad": phi, "spool_A": 0.0}


class WornTwoChamberPlant(TwoChamberPlant):
    """:class:`TwoChamberPlant` on a person: the ankle driven by a :class:`~.wearer.Wearer` (issue 13, item 7).

    The hydraulics are the parent's right-hand side unchanged; only the joint differs:
    ``cuff``: the parent's phi'' plus tau_cuff / J, tau_cuff = k_c (phi_h - phi) + d_c (phi_h' - phi');
    ``imposed``: the chambers see x_c, x_c' of phi_h(t), phi_h'(t) and the joint state is phi_h, phi_h'
    (the cylinder force does not move the joint). Time-dependent, so it has its own RK4 step (the
    parent's and Eq1Plant's loops are untouched: their numbers stay bit-for-bit); ``etd4`` shares
    the parent's :func:`_etd4_two_chamber` with the time passed.
    """

    def __init__(self, p: PlantParams, force_N: float = 0.0, phi_rad: float = 0.0, spool_A: float | None = None,
                 wearer=None):
        """``wearer`` None: the default :class:`~.wearer.Wearer` (cuff, 0.3 rad, 1 Hz gait)."""
        from .wearer import Wearer

        self.wearer = Wearer() if wearer is None else wearer
        super().__init__(p, force_N=force_N, phi_rad=phi_rad, spool_A=spool_A)
        if self.wearer.imposed:
            self.x[0], self.x[1], _ = self.wearer.motion.sample(0.0)
            self._fill()

    def _make_rhs(self):
        base, sample = super()._make_rhs(), self.wearer.motion.sample
        last = [None, None]

        def person(t):
            # why: the gait's Fourier sum is most of this plant's cost, and RK4's two mid-point stages
            # (ETDRK4's too) ask for the same t in a row; the motion is a pure function of t
            if t != last[0]:
                last[0], last[1] = t, sample(t)
            return last[1]
        w = self.wearer
        if w.imposed:
            def f(t, phi, dphi, pa, pb, xv, u):
                ph, dph, ddph = person(t)
                _, _, dpa, dpb, dxv = base(ph, dph, pa, pb, xv, u)
                return dph, ddph, dpa, dpb, dxv
        else:
            inv_j = 1.0 / (self.p.mass_kg * self.p.mass_center_m**2)
            kc, dc = w.cuff_stiffness_Nm_per_rad * inv_j, w.cuff_damping_Nm_s_per_rad * inv_j

            def f(t, phi, dphi, pa, pb, xv, u):
                ph, dph, _ = person(t)
                _, ddphi, dpa, dpb, dxv = base(phi, dphi, pa, pb, xv, u)
                return dphi, ddphi + kc * (ph - phi) + dc * (dph - dphi), dpa, dpb, dxv
        return f

    def _rhs(self, x, u):
        """State derivative at ``x`` and held ``u`` at the plant's current time (tests, analysis)."""
        return list(self._f(self.time_s, *x, u))

    def step(self, u_V: float, dt_s: float, substeps: int) -> PlantOutput:
        """Advance ``dt_s`` with ``u_V`` held (saturated at the valve limit); return the new output."""
        u, f = self._saturate(u_V), self._f
        h = dt_s / substeps
        t0 = self.time_s
        if self._integrator == "etd4":
            self._step_etd4(u, h, substeps, t0)
            self.time_s = t0 + dt_s
            if self.wearer.imposed:
                self.x[0], self.x[1], _ = self.wearer.motion.sample(self.time_s)
            self._fill()
            return self.out
        hh, h6 = 0.5 * h, h / 6.0
        x0, x1, x2, x3, x4 = self.x
        for i in range(substeps):
            t = t0 + i * h
            a0, a1, a2, a3, a4 = f(t, x0, x1, x2, x3, x4, u)
            b0, b1, b2, b3, b4 = f(t + hh, x0 + hh * a0, x1 + hh * a1, x2 + hh * a2, x3 + hh * a3, x4 + hh * a4, u)
            c0, c1, c2, c3, c4 = f(t + hh, x0 + hh * b0, x1 + hh * b1, x2 + hh * b2, x3 + hh * b3, x4 + hh * b4, u)
            d0, d1, d2, d3, d4 = f(t + h, x0 + h * c0, x1 + h * c1, x2 + h * c2, x3 + h * c3, x4 + h * c4, u)
            x0 += h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
            x1 += h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
            x2 = max(x2 + h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2), 0.0)
            x3 = max(x3 + h6 * (a3 + 2.0 * b3 + 2.0 * c3 + d3), 0.0)
            x4 += h6 * (a4 + 2.0 * b4 + 2.0 * c4 + d4)
        self.time_s = t0 + dt_s
        if self.wearer.imposed:         # exact, not integrated: no drift of the imposed angle
            x0, x1, _ = self.wearer.motion.sample(self.time_s)
        self.x = [x0, x1, x2, x3, x4]
        self._fill()
        return self.out


PLANTS["wearer"] = WornTwoChamberPlant
