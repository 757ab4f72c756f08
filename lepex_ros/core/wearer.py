"""The person wearing the exoskeleton: a gait-like ankle angle and its coupling to the joint (no ROS).

Issue 13, item 7. On the rig in ``robust`` the joint moves only because the cylinder pushes it; on a
wearer the person moves the ankle, and the flow that motion demands (eq. (1) line 2's n2 x_c') is the
disturbance the force loop must reject.

:class:`AnkleGait` is the person's ankle angle phi_h(t) (rad), a periodic profile at stride frequency
``cadence_hz``: a normative-like sagittal ankle angle through one stride (heel strike 0 deg, -5 deg
plantarflexion at 7 % of stride (loading response), +10 deg peak dorsiflexion at 35 %, push-off to
-20 deg at 65 % (toe-off is near 62 %), back to neutral in swing by 78-88 %), interpolated by a periodic
cubic spline, played back as its first 4 Fourier harmonics (like ``references.GaitReference``), and
shifted and scaled (numerically, once) so the series spans exactly -``amplitude_rad`` .. +``amplitude_rad``.
At 0.3 rad and 1 Hz its peak speed is 3.20 rad/s (at 50 % of stride: the push-off, where the `gait`
force reference peaks), its peak acceleration 48 rad/s^2. The person starts from standing: the
profile is multiplied by a quintic smoothstep over ``ramp_s`` (C2, so phi_h'' stays continuous).

:class:`Wearer` couples it to the joint (interpretation; docs/interpretation.md "The wearer"):

- ``imposed`` (default): phi = phi_h exactly, the stiff-cuff limit: the cylinder force does not move
  the joint, and the chambers see the whole of the person's x_c' (the flow disturbance n2 x_c' at its
  largest: peak x_c' 0.160 m/s, n2 x_c' 1.74e6 N/s with n2 = 1.09e7 N/m; 5.2e-5 m^3/s into chamber A,
  19 % of the valve's 2.8e-4 m^3/s at 10 V).
- ``cuff``: a spring-damper between the person's angle and the joint,
  tau_cuff = k_c (phi_h - phi) + d_c (phi_h' - phi'), added to eq. (1) line 1:
  J phi'' = M (F_L + F_f) - m g r sin(phi) + tau_cuff; the person is a motion source behind it.
  k_c default 405 N m/rad: a strap/shell on soft tissue measured 2.1-4.5 N/mm translational (Schiebl
  et al., Sensors 25(15):4605, 2025, upper-arm interface), 4.5 N/mm at a shank cuff 0.3 m from the
  ankle axis; d_c 7.6 N m s/rad: damping ratio 0.3 on J = m r^2 = 0.4 kg m^2.

Why imposed is the default (measured, docs/results.md "The wearer"): dragging the piston at 0.16 m/s
against Table 2's viscous friction F_V = 1e4 N s/m alone takes 1600 N, 80 N m at the ankle; with
inertia, gravity and the 12.5 N m assistance the linear 405 N m/rad cuff stretches up to 0.18 rad
(54 mm at the strap), far past the range where a linear strap model holds (tissue stiffens
exponentially), and the joint then moves less than the person, which flatters the loop (2.68 N against
4.60 N imposed). A shell-stiff cuff, 3000 N m/rad (~1 cm at 0.3 m), keeps the joint within 0.031 rad
of the person and gives 4.78 N: the imposed limit is within 4 % of it, the honest, conservative model.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .params import ParameterError

_SOURCE = "wearer"
_TWO_PI = 2.0 * math.pi
# (stride phase, ankle angle deg): the normative-like keypoints of the module docstring
_KEY_PHASE = (0.0, 0.07, 0.35, 0.65, 0.78, 0.88, 1.0)
_KEY_DEG = (0.0, -5.0, 10.0, -20.0, -2.0, 0.0, 0.0)
_HARMONICS = 4       # why: 4 give the push-off speed near 3 rad/s at +-0.3 rad, 1 Hz; more add little (3.28 at 5)
_GRID = 4096

COUPLINGS = ("cuff", "imposed")


def _check(key: str, value, lo: float, hi: float = math.inf, lo_open: bool = False) -> float:
    """``value`` as float, or ParameterError naming key, value and range."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        allowed = f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
        raise ParameterError(_SOURCE, key, value, allowed)
    return float(value)


@functools.lru_cache(maxsize=1)
def _unit_series() -> tuple[float, np.ndarray, np.ndarray]:
    """(a0, a_n, b_n) of the keypoint spline's first harmonics, scaled to span -1 .. +1 exactly."""
    from scipy.interpolate import CubicSpline
    from scipy.optimize import minimize_scalar

    spline = CubicSpline(_KEY_PHASE, _KEY_DEG, bc_type="periodic")
    c = np.fft.rfft(spline(np.arange(_GRID) / _GRID)) / _GRID
    a0, a, b = float(c[0].real), 2.0 * c[1:_HARMONICS + 1].real, -2.0 * c[1:_HARMONICS + 1].imag
    n = np.arange(1, _HARMONICS + 1)

    def value(theta):
        return a0 + float(np.sum(a * np.cos(n * theta) + b * np.sin(n * theta)))

    theta = _TWO_PI * np.arange(_GRID) / _GRID
    vals = a0 + (a[:, None] * np.cos(n[:, None] * theta) + b[:, None] * np.sin(n[:, None] * theta)).sum(0)
    h = _TWO_PI / _GRID         # refine the grid's extrema (the series, not the spline, is played back)
    tmax, tmin = theta[np.argmax(vals)], theta[np.argmin(vals)]
    vmax = -minimize_scalar(lambda t: -value(t), bounds=(tmax - h, tmax + h), method="bounded",
                            options={"xatol": 1e-12}).fun
    vmin = minimize_scalar(value, bounds=(tmin - h, tmin + h), method="bounded", options={"xatol": 1e-12}).fun
    mid, half = 0.5 * (vmax + vmin), 0.5 * (vmax - vmin)
    return (a0 - mid) / half, a / half, b / half


@dataclass(frozen=True)
class AnkleGait:
    """The person's ankle angle phi_h(t) rad (module docstring); stride phase 0 at t = 0 is heel strike."""

    amplitude_rad: float = 0.3      # half the swing: the series spans -amplitude .. +amplitude
    cadence_hz: float = 1.0         # strides per second
    ramp_s: float = 0.5             # start from standing: amplitude faded in over this time (0: none)

    def __post_init__(self):
        object.__setattr__(self, "amplitude_rad", _check("amplitude_rad", self.amplitude_rad, 0.0, 1.0))
        object.__setattr__(self, "cadence_hz", _check("cadence_hz", self.cadence_hz, 0.0, 5.0, lo_open=True))
        object.__setattr__(self, "ramp_s", _check("ramp_s", self.ramp_s, 0.0, 60.0))
        a0, a, b = _unit_series()
        amp, w = self.amplitude_rad, _TWO_PI * self.cadence_hz
        n = np.arange(1, len(a) + 1)
        # plain-float tuples: sample() runs 40 times a sample inside the plant's RK4
        object.__setattr__(self, "_terms", tuple(zip((n * w).tolist(), (amp * a).tolist(), (amp * b).tolist())))
        object.__setattr__(self, "_a0", amp * a0)

    def _envelope(self, t: float) -> tuple[float, float, float]:
        """Quintic smoothstep s(t/ramp) and its first two time derivatives."""
        if self.ramp_s == 0.0 or t >= self.ramp_s:
            return 1.0, 0.0, 0.0
        if t <= 0.0:
            return 0.0, 0.0, 0.0
        R = self.ramp_s
        x = t / R
        return (x**3 * (10.0 - 15.0 * x + 6.0 * x * x),
                30.0 * x * x * (1.0 - x) ** 2 / R,
                60.0 * x * (1.0 - x) * (1.0 - 2.0 * x) / (R * R))

    def sample(self, t_s: float) -> tuple[float, float, float]:
        """(phi_h rad, phi_h' rad/s, phi_h'' rad/s^2) at ``t_s``."""
        # one stride first: exact periodicity and no precision loss in n w t for long runs
        t = (t_s * self.cadence_hz) % 1.0 / self.cadence_hz
        g, dg, ddg = self._a0, 0.0, 0.0
        cos, sin = math.cos, math.sin
        for nw, a, b in self._terms:
            c, s = cos(nw * t), sin(nw * t)
            v = a * c + b * s
            g += v
            dg += nw * (b * c - a * s)
            ddg -= nw * nw * v
        e, de, dde = self._envelope(t_s)
        return e * g, e * dg + de * g, e * ddg + 2.0 * de * dg + dde * g

    def sample_array(self, t_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`sample` over an array of times."""
        out = np.array([self.sample(float(t)) for t in np.ravel(t_s)])
        return out[:, 0], out[:, 1], out[:, 2]


@dataclass(frozen=True)
class Wearer:
    """The person (:class:`AnkleGait`) and how the joint is coupled to them (module docstring)."""

    motion: AnkleGait = AnkleGait()
    coupling: str = "imposed"
    cuff_stiffness_Nm_per_rad: float = 405.0      # 4.5 N/mm at 0.3 m (module docstring)
    cuff_damping_Nm_s_per_rad: float = 7.6        # damping ratio 0.3 on J = 0.4 kg m^2

    def __post_init__(self):
        if self.coupling not in COUPLINGS:
            raise ParameterError(_SOURCE, "coupling", self.coupling, " | ".join(COUPLINGS))
        if not isinstance(self.motion, AnkleGait):
            raise ParameterError(_SOURCE, "motion", self.motion, "an AnkleGait")
        object.__setattr__(self, "cuff_stiffness_Nm_per_rad",
                           _check("cuff_stiffness_Nm_per_rad", self.cuff_stiffness_Nm_per_rad, 0.0, 1e7, lo_open=True))
        object.__setattr__(self, "cuff_damping_Nm_s_per_rad",
                           _check("cuff_damping_Nm_s_per_rad", self.cuff_damping_Nm_s_per_rad, 0.0, 1e6))

    @property
    def imposed(self) -> bool:
        return self.coupling == "imposed"
