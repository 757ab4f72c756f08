"""Model quantities shared by plants, observer and controllers: eq. (1) coefficients and joint geometry.

Sign convention of n4 (decided here, see docs/interpretation.md): the paper prints
``n4 = beta (2Kc + Cin + Cec)(A2 - A1) p_s / (2 V0)``, so eq. (1) with the valve closed settles at
``F_L = n4/n3 = -(A1 - A2) p_s / 2``. A physical valve at null holds both chambers near p_s/2, i.e.
``F_L = +(A1 - A2) p_s / 2`` (= +316.25 N on the paper rig). We use the physical sign,
``n4 = +n3 (A1 - A2) p_s / 2``, so that eq. (1) and the two-chamber plant share the same null force.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .params import PlantParams


@dataclass(frozen=True)
class Coefficients:
    """Eq. (1) coefficients (physical n4 sign) and the derived constants used everywhere.

    Attributes
    ----------
    n1 : N/(s A)   valve-opening gain of dF_L/dt
    n2 : N/m       velocity gain of dF_L/dt (multiplies dx_c/dt)
    n3 : 1/s       leakage pole
    n4 : N/s       leakage offset; n4/n3 is the null force
    ks : A/V, tau : s   valve gain and time constant
    null_force_N : force the closed valve settles at, (A1 - A2) p_s / 2
    """

    n1: float
    n2: float
    n3: float
    n4: float
    ks: float
    tau: float
    null_force_N: float


def coefficients(p: PlantParams) -> Coefficients:
    """Eq. (1) coefficients from plant parameters (n4 with the physical sign, see module doc)."""
    beta, v0 = p.bulk_modulus_Pa, p.initial_volume_m3
    a_sum = p.area_A_m2 + p.area_B_m2
    n1 = beta * a_sum * p.flow_gain_m3_per_s_A / v0
    n2 = beta * a_sum**2 / (2.0 * v0)
    n3 = beta * (2.0 * p.flow_pressure_coeff_m3_per_s_Pa + p.leakage_m3_per_s_Pa) / v0
    null = (p.area_A_m2 - p.area_B_m2) * p.supply_pressure_Pa / 2.0
    return Coefficients(n1, n2, n3, n3 * null, p.valve_gain_A_per_V, p.valve_time_constant_s, null)


@dataclass(frozen=True)
class Geometry:
    """Ankle lever and cylinder: rod eye at radius ``b`` on the foot, barrel pin at distance ``a``.

    Interpretation (paper silent): the lever is perpendicular to the cylinder at the neutral angle
    phi = 0, so the moment arm there equals ``b = moment_arm_m`` and the pin-to-pin length is
    ``l0 = neutral_length_m``; hence ``a = sqrt(l0^2 + b^2)``. With gamma = gamma0 + phi the angle at
    the ankle between the two pins, L(phi) = sqrt(a^2 + b^2 - 2ab cos gamma), x_c = L - l0 (extension
    positive), M(phi) = dL/dphi = a b sin(gamma) / L.
    """

    a_m: float
    b_m: float
    gamma0_rad: float
    l0_m: float

    @classmethod
    def from_params(cls, p: PlantParams) -> "Geometry":
        b, l0 = p.moment_arm_m, p.neutral_length_m
        a = math.hypot(l0, b)
        return cls(a, b, math.acos(b / a), l0)

    def kinematics(self, phi: float, dphi: float) -> tuple[float, float, float, float]:
        """Return (x_c m, M m, dM/dphi m/rad, L m) at joint angle ``phi`` (rad); x_c' = M dphi."""
        a, b = self.a_m, self.b_m
        g = self.gamma0_rad + phi
        sg, cg = math.sin(g), math.cos(g)
        length = math.sqrt(a * a + b * b - 2.0 * a * b * cg)
        arm = a * b * sg / length
        darm = (a * b * cg - arm * arm) / length  # d/dphi of a b sin(g) / L, using dL/dphi = arm
        return length - self.l0_m, arm, darm, length


def joint_acceleration(p: PlantParams, arm_m: float, force_N: float, dxc_m_s: float, phi: float) -> float:
    """Eq. (1), first line: phi'' = [M (F_L + F_f) - m g r sin phi] / J, with J = m r^2 (assumed).

    F_f = -F_V x_c' - F_C tanh(x_c'/v_s): viscous plus smoothed Coulomb friction opposing the
    piston velocity (the paper writes F_L + F_f, so F_f carries its own sign).
    """
    friction = -p.viscous_friction_N_s_per_m * dxc_m_s - p.coulomb_friction_N * math.tanh(dxc_m_s / p.coulomb_smoothing_m_per_s)
    inertia = p.mass_kg * p.mass_center_m**2
    return (arm_m * (force_N + friction) - p.mass_kg * p.gravity_m_s2 * p.mass_center_m * math.sin(phi)) / inertia


def cylinder_acceleration(p: PlantParams, geom: Geometry, phi: float, dphi: float, force_N: float) -> float:
    """x_c'' = M phi'' + (dM/dphi) phi'^2 with phi'' from eq. (1) at the measured force (m/s^2).

    The controller's f (eq. (16)) needs x_c''; the rig measures no acceleration, so it comes from the
    joint model rather than from differentiating a noisy velocity twice.
    """
    _, arm, darm, _ = geom.kinematics(phi, dphi)
    return arm * joint_acceleration(p, arm, force_N, arm * dphi, phi) + darm * dphi * dphi


def holding_spool_A(c: Coefficients, force_N: float) -> float:
    """Spool opening that holds ``force_N`` at rest: eq. (1) with F_L' = 0, x_c' = 0."""
    return (c.n3 * force_N - c.n4) / c.n1


def orifice_flow_gains(p: PlantParams, pressure_A_Pa: float, pressure_B_Pa: float) -> tuple[float, float]:
    """(g+, g-): eq. (1)'s spool gain n1 times g is the square-root orifice law's at these chamber
    pressures, for x_v >= 0 (P -> A, B -> T) and x_v < 0 (P -> B, A -> T).

    Eq. (1) linearises the valve at the null, both drops p_s/2. A servo valve's port flow is
    Kq_i x_v sqrt(drop / (p_s/2)); with the port gains matched to the areas (Kq_i ~ A_i, the
    two-chamber plant's valve) the rate of F_L = A1 p_A - A2 p_B it gives is n1 x_v times the
    area-weighted root of the drops: g+ = (A1 sqrt((p_s - p_A)/h) + A2 sqrt(p_B/h)) / (A1 + A2),
    g- = (A1 sqrt(p_A/h) + A2 sqrt((p_s - p_B)/h)) / (A1 + A2), h = p_s/2 (1 at the null). At a
    load away from the null g+ != g-: the flow gain steps where the spool crosses zero.
    Pressures are clipped into [0, p_s] (the drops cannot be negative)."""
    ps, a1, a2 = p.supply_pressure_Pa, p.area_A_m2, p.area_B_m2
    inv_h = 2.0 / ps
    pa, pb = min(max(pressure_A_Pa, 0.0), ps), min(max(pressure_B_Pa, 0.0), ps)
    s = 1.0 / (a1 + a2)
    sq = math.sqrt
    return ((a1 * sq((ps - pa) * inv_h) + a2 * sq(pb * inv_h)) * s,
            (a1 * sq(pa * inv_h) + a2 * sq((ps - pb) * inv_h)) * s)

