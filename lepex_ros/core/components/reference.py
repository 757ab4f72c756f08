"""The ROS-free policy of the ``force_reference`` node: which profiles and grids it accepts, and how
a published preview is shaped (rate limit, force clip, continuity with what was sent before).

The node (:mod:`lepex_ros.nodes.force_reference`, whose docstring is the specification) owns the
parameters, "now" (measurement stamps, wall clock or the loop manager's), the timer and the
publisher; it calls these functions with explicit stamps:

- :func:`profile_violation`: a profile whose peak |r| or steepest |r'| exceeds the limits is refused
  (:func:`profile_extremes`, exact or an upper bound), naming the profile and the limit;
- :func:`check_preview_limits`: a candidate horizon/period/limits set (a ``set_parameters`` or the
  start-up values), refused with a ValueError;
- :func:`continuity`: where the new preview starts from (the value the controller would use one
  period before its start, from the previews sent; the first one: the measured force);
- :func:`shape_preview`: the profile sampled on the preview's grid, rate-limited from that start
  and clipped to the force limit (the force limit wins), counting what was limited and clipped;
- :func:`start_blend` / :class:`StartBlend`: the bumpless start (``loop.start_blend_s``), the
  reference delivered over the first ``start_blend_s`` a blend from the first measured force into
  the profile; used by this node and by the offline loop (``core.closed_loop``) alike.
"""
from __future__ import annotations

import math
from typing import Mapping, Optional

import numpy as np

from ..params import LoopParams, PlantParams
from ..references import (ChirpReference, MultisineReference, Reference, SineReference, StepReference,
                          format_reference_spec)
from ...interfaces import PREVIEW_MAX_POINTS, PreviewRing, preview_index

__all__ = ["DERIVED_FORCE_LIMIT_FRACTION", "derived_force_limit_N", "force_limit_N", "preview_points",
           "profile_extremes", "profile_violation", "check_preview_limits", "continuity", "shape_preview",
           "StartBlend", "start_blend"]

DERIVED_FORCE_LIMIT_FRACTION = 0.9   # force_limit_N 0: this fraction of A1 p_s


def derived_force_limit_N(plant: PlantParams) -> float:
    return DERIVED_FORCE_LIMIT_FRACTION * plant.area_A_m2 * plant.supply_pressure_Pa


def force_limit_N(value: float, plant: PlantParams) -> float:
    """The ``force_limit_N`` parameter in force: ``value``, or derived from the plant when it is 0."""
    return value if value > 0.0 else derived_force_limit_N(plant)


def preview_points(horizon_s: float, period_s: float) -> int:
    """Points of a preview: the first at its start, the last ``horizon_s`` later."""
    return round(horizon_s / period_s) + 1


def profile_extremes(ref: Reference) -> tuple[float, float]:
    """``(peak |r| N, steepest |r'| N/s)`` of a profile (exact or an upper bound; see the node's docstring)."""
    if isinstance(ref, SineReference):
        return abs(ref.offset_N) + ref.amplitude_N, ref.amplitude_N * 2.0 * math.pi * ref.frequency_hz
    if isinstance(ref, ChirpReference):
        return (abs(ref.offset_N) + ref.amplitude_N,
                ref.amplitude_N * 2.0 * math.pi * max(ref.f0_hz, ref.f1_hz))
    if isinstance(ref, MultisineReference):
        return (abs(ref.offset_N) + sum(ref.amplitudes_N),
                sum(a * 2.0 * math.pi * f for a, f in zip(ref.amplitudes_N, ref.frequencies_hz)))
    if isinstance(ref, StepReference):
        peak = max(abs(ref.offset_N), abs(ref.offset_N + ref.amplitude_N))
        if ref.amplitude_N == 0.0:
            return peak, 0.0
        return peak, (1.875 * ref.amplitude_N / ref.rise_s if ref.rise_s > 0.0 else math.inf)
    # periodic profiles with a cadence (gait): one stride; anything else: the first 10 s
    cadence = getattr(ref, "cadence_hz", None)
    horizon = 1.0 / cadence if cadence else 10.0
    t = np.linspace(0.0, horizon, 20001)
    r, dr, _ = ref.sample_array(t)
    return float(np.max(np.abs(r))), float(np.max(np.abs(dr)))


def profile_violation(ref: Reference, force_limit: float, rate_limit_N_s: float, plant: PlantParams) -> str:
    """Why ``ref`` is beyond the limits ('' if it is not); ``force_limit`` as the parameter (0: derived)."""
    peak, rate = profile_extremes(ref)
    spec = format_reference_spec(ref)
    limit = force_limit_N(force_limit, plant)
    if not peak <= limit:
        return (f"profile {spec} reaches |r| = {peak:.6g} N, beyond force_limit_N = {limit:.6g} N"
                + (" (derived: 0.9 A1 p_s)" if force_limit <= 0.0 else ""))
    if rate_limit_N_s > 0.0 and not rate <= rate_limit_N_s:
        return (f"profile {spec} changes at up to |r'| = {rate:.6g} N/s, beyond rate_limit_N_s = "
                f"{rate_limit_N_s:.6g} N/s" + (" (an ideal step: give it a rise_s)" if math.isinf(rate) else ""))
    return ""


def check_preview_limits(candidate: Mapping[str, float], period_s: float, ref: Optional[Reference],
                         plant: PlantParams) -> None:
    """ValueError if the ``candidate`` limits (``preview_horizon_s``, ``preview_period_s``,
    ``force_limit_N``, ``rate_limit_N_s``) cannot be used on a loop of ``period_s``, or refuse the
    current profile ``ref`` (None at start-up: the profile is declared, and checked, after them)."""
    horizon, period = candidate["preview_horizon_s"], candidate["preview_period_s"]
    if not period < horizon:
        raise ValueError(f"preview_period_s = {period:g} s must be below preview_horizon_s = {horizon:g} s "
                         "(each preview must outlast the poll period)")
    if preview_points(horizon, period_s) > PREVIEW_MAX_POINTS:
        raise ValueError(f"preview_horizon_s = {horizon:g} s is {preview_points(horizon, period_s)} points of "
                         f"loop.sample_period_s = {period_s:g} s, more than {PREVIEW_MAX_POINTS}")
    if ref is None:
        return
    problem = profile_violation(ref, candidate["force_limit_N"], candidate["rate_limit_N_s"], plant)
    if problem:
        raise ValueError(f"refused: the current {problem}")


def continuity(sent: PreviewRing, start_ns: int, period_ns: int, first_force_N: float,
               limit_N: float) -> tuple[float | None, float]:
    """``(r the controller would use one period before start_ns, seconds from that point to start_ns)``:
    from the previews ``sent``; none sent yet, the measured ``first_force_N`` if within the limit
    (else None: the first point is not rate-limited)."""
    T = period_ns
    p = sent.find(start_ns - T)
    if p is None:
        p = sent.find(start_ns - 1)
    if p is None:       # the first preview: from the measured force, if it has one
        f = first_force_N
        return (f if -limit_N <= f <= limit_N else None), T / 1e9
    i = min(max(preview_index(start_ns - T, p.start_ns, T), 0), p.n - 1)
    return float(p.r[i]), max(start_ns - (p.start_ns + i * T), 1) / 1e9


def shape_preview(ref: Reference, t0_ns: int, start_ns: int, period_ns: int, limit_N: float, rate_N_s: float,
                  last: float | None, dt_s: float, count_from_ns: int, r_out, dr_out, ddr_out) -> tuple[int, int]:
    """Fill ``r_out``, ``dr_out``, ``ddr_out`` (length n) with ``ref`` at ``start_ns + i T`` (time base
    ``t0_ns``), each point at most ``rate_N_s`` away from the one before (the first from ``last``,
    ``dt_s`` earlier; None: free), |r'| within the rate, |r| within ``limit_N``. Returns ``(clipped,
    limited)``: the points at or after ``count_from_ns`` that were clipped / rate-limited."""
    T = period_ns
    clipped = limited = 0
    ns = start_ns
    step_T = rate_N_s * (T / 1e9)
    for i in range(len(r_out)):
        r, dr, ddr = ref.sample((ns - t0_ns) / 1e9)
        counted = ns >= count_from_ns
        if last is not None:
            step = rate_N_s * dt_s if i == 0 else step_T
            if r - last > step:
                r, dr, ddr = last + step, rate_N_s, 0.0
                limited += counted
            elif last - r > step:
                r, dr, ddr = last - step, -rate_N_s, 0.0
                limited += counted
        if not -rate_N_s <= dr <= rate_N_s:
            dr, ddr = math.copysign(rate_N_s, dr), 0.0
            limited += counted
        if not -limit_N <= r <= limit_N:       # last: the force limit wins over the rate limit
            r, dr, ddr = math.copysign(limit_N, r), 0.0, 0.0
            clipped += counted
        r_out[i], dr_out[i], ddr_out[i] = r, dr, ddr
        last = r
        ns += T
    return clipped, limited


class StartBlend:
    """The delivered reference of a bumpless start: ``r(t) = F0 + s(x) (p(t) - F0)``, x = t / T_b,
    s(x) = 10 x^3 - 15 x^4 + 6 x^5 (the quintic smoothstep: s(0) = 0, s(1) = 1, s' and s'' zero at
    both ends), ``p`` the profile, ``F0`` the first measured force, ``T_b`` = ``blend_s``.

    So r(0) = F0 with r'(0) = r''(0) = 0 (the loop starts where the rig is, at rest), and from t = T_b
    on r, r', r'' are the profile's, exactly (the profile's own ``sample``: the same floats). While
    blending r stays between F0 and p(t) (a convex combination), so within any force limit both are
    within. Has the :class:`~lepex_ros.core.references.Reference` sampling interface (``sample``,
    ``sample_array``); it is not a profile kind (no spec string: ``profile`` is the one to report)."""

    __slots__ = ("profile", "start_force_N", "blend_s")

    def __init__(self, profile: Reference, start_force_N: float, blend_s: float):
        if not (blend_s > 0.0 and math.isfinite(start_force_N)):
            raise ValueError(f"start blend: blend_s {blend_s!r} must be > 0 and the start force "
                             f"{start_force_N!r} finite")
        self.profile, self.start_force_N, self.blend_s = profile, float(start_force_N), float(blend_s)

    def over(self, profile: Reference) -> "StartBlend":
        """The same blend (start force, time) into another ``profile`` (a switch during the blend)."""
        return self if profile is self.profile else StartBlend(profile, self.start_force_N, self.blend_s)

    def sample(self, t_s: float) -> tuple[float, float, float]:
        r, dr, ddr = self.profile.sample(t_s)
        Tb = self.blend_s
        if t_s >= Tb:
            return r, dr, ddr
        x = max(t_s, 0.0) / Tb
        x2 = x * x
        s = x2 * x * (10.0 + x * (-15.0 + 6.0 * x))
        ds = 30.0 * x2 * (1.0 - x) * (1.0 - x) / Tb
        dds = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x) / (Tb * Tb)
        d = r - self.start_force_N
        return (self.start_force_N + s * d, ds * d + s * dr, dds * d + 2.0 * ds * dr + s * ddr)

    def sample_array(self, t_s):
        t = np.asarray(t_s, dtype=float)
        r, dr, ddr = (np.array(a, dtype=float) for a in self.profile.sample_array(t))
        Tb = self.blend_s
        x = np.clip(t, 0.0, Tb) / Tb
        s = x**3 * (10.0 + x * (-15.0 + 6.0 * x))
        ds = 30.0 * x**2 * (1.0 - x) ** 2 / Tb
        dds = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x) / (Tb * Tb)
        d = r - self.start_force_N
        on = t < Tb
        return (np.where(on, self.start_force_N + s * d, r), np.where(on, ds * d + s * dr, dr),
                np.where(on, dds * d + 2.0 * ds * dr + s * ddr, ddr))


def start_blend(profile: Reference, start_force_N: float, loop: LoopParams):
    """The reference to deliver from a start at the measured ``start_force_N`` (the first sample):
    a :class:`StartBlend` into ``profile`` over ``loop.start_blend_s``, or ``profile`` itself when
    the blend is off (0 s), the force is unknown (not finite) or within ``loop.start_blend_min_N``
    of the profile's start with the profile starting slower than ``loop.start_blend_min_rate_N_s``
    (a start at rest on a profile at rest: nothing to blend)."""
    blend_s = loop.start_blend_s
    if not (blend_s > 0.0 and math.isfinite(start_force_N)):
        return profile
    r0, dr0, _ = profile.sample(0.0)
    if abs(start_force_N - r0) <= loop.start_blend_min_N and abs(dr0) <= loop.start_blend_min_rate_N_s:
        return profile
    return StartBlend(profile, start_force_N, blend_s)
