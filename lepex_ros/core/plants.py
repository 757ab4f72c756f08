"""Plant models of the hydraulic ankle: eq. (1) exactly, and a two-chamber higher-fidelity plant.

Both integrate with classical RK4 at ``substeps`` sub-steps of the sample with the valve voltage
held (zero-order hold). Explicit Euler at 1 ms is unstable here (n3 T = 3.0 > 2). State is kept in
plain floats: these models are stepped 20 times per millisecond in pure Python.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .model import Geometry, coefficients, joint_acceleration
from .params import PlantParams

END_STOP_STIFFNESS_N_PER_M = 2.0e7   # why: keeps the stroke ends from being crossed in fault runs
END_STOP_DAMPING_N_S_PER_M = 2.0e4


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


class _Plant:
    """Shared stepping code; subclasses give ``_rhs`` and ``_fill``."""

    def __init__(self, p: PlantParams):
        self.p = p
        self.c = coefficients(p)
        self.geom = Geometry.from_params(p)
        self.u_limit_V = p.valve_voltage_limit_V
        self.out = PlantOutput()
        self.time_s = 0.0
        lo = p.dead_length_m - p.neutral_length_m
        self._stroke = (lo, lo + p.stroke_m)  # x_c limits, m

    def _end_stop_N(self, xc: float, dxc: float) -> float:
        lo, hi = self._stroke
        if xc < lo:
            return -END_STOP_STIFFNESS_N_PER_M * (xc - lo) - END_STOP_DAMPING_N_S_PER_M * min(dxc, 0.0)
        if xc > hi:
            return -END_STOP_STIFFNESS_N_PER_M * (xc - hi) - END_STOP_DAMPING_N_S_PER_M * max(dxc, 0.0)
        return 0.0

    def step(self, u_V: float, dt_s: float, substeps: int) -> PlantOutput:
        """Advance ``dt_s`` with ``u_V`` held (saturated at the valve limit); return the new output."""
        u = min(max(u_V, -self.u_limit_V), self.u_limit_V)
        h = dt_s / substeps
        x = self.x
        rhs = self._rhs
        for _ in range(substeps):
            k1 = rhs(x, u)
            k2 = rhs([xi + 0.5 * h * ki for xi, ki in zip(x, k1)], u)
            k3 = rhs([xi + 0.5 * h * ki for xi, ki in zip(x, k2)], u)
            k4 = rhs([xi + h * ki for xi, ki in zip(x, k3)], u)
            x = [xi + h / 6.0 * (a + 2.0 * b + 2.0 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4)]
            self._project(x)
        self.x = x
        self.time_s += dt_s
        self._fill()
        return self.out

    def _project(self, x: list) -> None:
        """Clamp states that leave their physical domain (pressures below zero)."""

    def _fill_kinematics(self, phi: float, dphi: float) -> None:
        xc, arm, _, _ = self.geom.kinematics(phi, dphi)
        o = self.out
        o.joint_angle_rad, o.joint_velocity_rad_s = phi, dphi
        o.cylinder_position_m, o.cylinder_velocity_m_s, o.moment_arm_m = xc, arm * dphi, arm


class Eq1Plant(_Plant):
    """Eq. (1) exactly: state (phi rad, phi' rad/s, F_L N, x_v A).

    Chamber pressures are not states of eq. (1); for a uniform sensor interface they are reported
    as the split the two-chamber plant would have at the same F_L, p_s/2 +- (F_L - F_null)/(2 A_i).
    """

    def __init__(self, p: PlantParams, force_N: float = 0.0, phi_rad: float = 0.0, spool_A: float = 0.0):
        super().__init__(p)
        self.x = [phi_rad, 0.0, force_N, spool_A]
        self._fill()

    def _rhs(self, x, u):
        phi, w, f, xv = x
        c = self.c
        xc, arm, darm, _ = self.geom.kinematics(phi, w)
        dxc = arm * w
        dw = joint_acceleration(self.p, arm, f + self._end_stop_N(xc, dxc), dxc, phi)
        df = c.n1 * xv - c.n2 * dxc - c.n3 * f + c.n4           # eq. (1), line 2
        dxv = (c.ks * u - xv) / c.tau                            # eq. (1), line 3
        return [w, dw, df, dxv]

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
    With these choices its linearisation at (x_c = 0, p_A = p_B = p_s/2, x_v = 0) has exactly
    eq. (1)'s n1, n2, n3 (tested in test/test_model_plants.py).
    """

    def __init__(self, p: PlantParams, force_N: float = 0.0, phi_rad: float = 0.0, spool_A: float = 0.0):
        super().__init__(p)
        a1, a2 = p.area_A_m2, p.area_B_m2
        self.h0 = 2.0 * p.initial_volume_m3 / (a1 + a2)
        self.kq = (2 * p.flow_gain_m3_per_s_A * a1 / (a1 + a2), 2 * p.flow_gain_m3_per_s_A * a2 / (a1 + a2))
        ctot = 2 * p.flow_pressure_coeff_m3_per_s_Pa + p.leakage_m3_per_s_Pa
        self.cleak = (2 * a1 * ctot / (a1 + a2), 2 * a2 * ctot / (a1 + a2))
        self.x = [phi_rad, 0.0, *self.pressures_for_force(force_N), spool_A]
        self._fill()

    def pressures_for_force(self, force_N: float) -> tuple[float, float]:
        """Chamber pressures giving ``force_N``, split symmetrically about the null (as Eq1Plant reports)."""
        p = self.p
        d = force_N - self.c.null_force_N
        return p.supply_pressure_Pa / 2 + d / (2 * p.area_A_m2), p.supply_pressure_Pa / 2 - d / (2 * p.area_B_m2)

    def _rhs(self, x, u):
        phi, w, pa, pb, xv = x
        p = self.p
        ps, half = p.supply_pressure_Pa, 0.5 * p.supply_pressure_Pa
        a1, a2 = p.area_A_m2, p.area_B_m2
        xc, arm, darm, _ = self.geom.kinematics(phi, w)
        dxc = arm * w
        force = a1 * pa - a2 * pb
        dw = joint_acceleration(p, arm, force + self._end_stop_N(xc, dxc), dxc, phi)
        kqa, kqb = self.kq
        if xv >= 0.0:   # P -> A, B -> T
            qa = kqa * xv * math.sqrt(max(ps - pa, 0.0) / half)
            qb = kqb * xv * math.sqrt(max(pb, 0.0) / half)
        else:           # P -> B, A -> T (qa, qb negative: A empties, B fills)
            qa = kqa * xv * math.sqrt(max(pa, 0.0) / half)
            qb = kqb * xv * math.sqrt(max(ps - pb, 0.0) / half)
        beta = p.bulk_modulus_Pa
        va = a1 * (self.h0 + xc)
        vb = a2 * (self.h0 - xc)
        dpa = beta / va * (qa - self.cleak[0] * (pa - half) - a1 * dxc)
        dpb = beta / vb * (-qb - self.cleak[1] * (pb - half) + a2 * dxc)
        dxv = (self.c.ks * u - xv) / self.c.tau
        return [w, dw, dpa, dpb, dxv]

    def _project(self, x):
        if x[2] < 0.0:
            x[2] = 0.0
        if x[3] < 0.0:
            x[3] = 0.0

    def _fill(self):
        phi, w, pa, pb, xv = self.x
        o = self.out
        self._fill_kinematics(phi, w)
        o.pressure_A_Pa, o.pressure_B_Pa, o.spool_A = pa, pb, xv
        o.force_N = self.p.area_A_m2 * pa - self.p.area_B_m2 * pb


PLANTS = {"eq1": Eq1Plant, "two_chamber": TwoChamberPlant}


def make_plant(kind: str, p: PlantParams, **initial) -> _Plant:
    """Plant by name: ``eq1`` (paper eq. (1)) or ``two_chamber`` (higher fidelity)."""
    try:
        return PLANTS[kind](p, **initial)
    except KeyError:
        raise ValueError(f"unknown plant {kind!r}; allowed: {', '.join(PLANTS)}") from None
