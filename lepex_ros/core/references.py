"""Force reference profiles with analytic first and second time derivatives.

Each reference is a small frozen dataclass. ``sample(t_s)`` returns
``(r_N, dr_N_s, ddr_N_s2)`` as plain floats (cheap enough for a 1 kHz loop);
``sample_array(t_s)`` returns the same three quantities as numpy arrays.

References are built from a kind name and keyword parameters, either
directly (``make_reference``), from a command-line string
(``parse_reference_spec``, form ``KIND:key=value,key=value`` with ``|``
separating list items) or from a YAML-style mapping
(``reference_from_mapping``). ``REFERENCE_KINDS`` maps each kind to its
class and default parameters; ``describe_reference_kinds()`` renders that
table for help and error messages.
"""

from __future__ import annotations

import functools
import math
import numbers
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Mapping

import numpy as np

__all__ = [
    "ReferenceSpecError",
    "Reference",
    "SineReference",
    "StepReference",
    "ChirpReference",
    "MultisineReference",
    "GaitReference",
    "REFERENCE_KINDS",
    "make_reference",
    "parse_reference_spec",
    "format_reference_spec",
    "reference_from_mapping",
    "to_mapping",
    "describe_reference_kinds",
]

_TWO_PI = 2.0 * math.pi


class ReferenceSpecError(ValueError):
    """Invalid reference kind, key, value or spec string."""


# ---------------------------------------------------------------------------
# Validation helpers
# ---------------------------------------------------------------------------

def _is_real(value: Any) -> bool:
    # bool is an int subclass; True as a frequency is almost surely a mistake.
    return (isinstance(value, numbers.Real)
            and not isinstance(value, (bool, np.bool_)))


def _allowed_text(lower: float | None, strict: bool) -> str:
    if lower is None:
        return "finite number"
    return f"finite number {'>' if strict else '>='} {lower:g}"


def _check_number(kind: str, key: str, value: Any, *,
                  lower: float | None = None, strict: bool = False) -> float:
    """Return ``value`` as float or raise naming kind, key, value, range."""
    allowed = _allowed_text(lower, strict)
    ok = _is_real(value) and math.isfinite(float(value))
    if ok and lower is not None:
        v = float(value)
        ok = v > lower if strict else v >= lower
    if not ok:
        raise ReferenceSpecError(
            f"{kind}: invalid {key}={value!r}; allowed: {allowed}")
    return float(value)


def _check_sequence(kind: str, key: str, value: Any, *,
                    lower: float | None = None,
                    strict: bool = False) -> tuple[float, ...]:
    """Return a non-empty tuple of checked floats; a scalar is one item."""
    allowed = f"non-empty list of {_allowed_text(lower, strict)}"
    if _is_real(value):
        items = [value]
    elif isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        raise ReferenceSpecError(
            f"{kind}: invalid {key}={value!r}; allowed: {allowed}")
    else:
        items = (value.reshape(-1).tolist() if isinstance(value, np.ndarray)
                 else list(value))
    if not items:
        raise ReferenceSpecError(
            f"{kind}: invalid {key}={value!r}; allowed: {allowed}")
    out = []
    for item in items:
        try:
            out.append(_check_number(kind, key, item, lower=lower,
                                     strict=strict))
        except ReferenceSpecError:
            raise ReferenceSpecError(
                f"{kind}: invalid {key}={value!r} (item {item!r}); "
                f"allowed: {allowed}") from None
    return tuple(out)


def _set(obj: Any, name: str, value: Any) -> None:
    # Frozen dataclasses still need their inputs normalised once.
    object.__setattr__(obj, name, value)


# ---------------------------------------------------------------------------
# Base class
# ---------------------------------------------------------------------------

class Reference(ABC):
    """Base of all force references.

    Subclasses are frozen dataclasses whose init fields are exactly the
    user-facing parameter keys, and set the class attribute ``kind``.
    """

    kind: ClassVar[str] = ""

    @abstractmethod
    def sample(self, t_s: float) -> tuple[float, float, float]:
        """Reference and its derivatives at one time.

        Parameters
        ----------
        t_s : float
            Time in s.

        Returns
        -------
        tuple of float
            ``(r_N, dr_N_s, ddr_N_s2)``.
        """

    @abstractmethod
    def sample_array(self, t_s: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised :meth:`sample`.

        Parameters
        ----------
        t_s : array_like
            Times in s, any shape.

        Returns
        -------
        tuple of ndarray
            ``(r_N, dr_N_s, ddr_N_s2)``, each shaped like ``t_s``.
        """

    def params(self) -> dict[str, Any]:
        """Parameter keys and values (tuples for list parameters)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.init}


# ---------------------------------------------------------------------------
# Kinds
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class SineReference(Reference):
    """``r = offset_N + amplitude_N sin(2 pi frequency_hz t + phase_rad)``.

    The defaults give the paper's reference ``200 sin(3 pi t)`` N.
    """

    amplitude_N: float = 200.0
    frequency_hz: float = 1.5
    phase_rad: float = 0.0
    offset_N: float = 0.0

    kind: ClassVar[str] = "sine"

    def __post_init__(self) -> None:
        k = self.kind
        _set(self, "amplitude_N",
             _check_number(k, "amplitude_N", self.amplitude_N, lower=0.0))
        _set(self, "frequency_hz",
             _check_number(k, "frequency_hz", self.frequency_hz,
                           lower=0.0, strict=True))
        _set(self, "phase_rad", _check_number(k, "phase_rad", self.phase_rad))
        _set(self, "offset_N", _check_number(k, "offset_N", self.offset_N))

    def sample(self, t_s: float) -> tuple[float, float, float]:
        w = _TWO_PI * self.frequency_hz
        arg = w * t_s + self.phase_rad
        s = self.amplitude_N * math.sin(arg)
        return (self.offset_N + s,
                self.amplitude_N * w * math.cos(arg),
                -w * w * s)

    def sample_array(self, t_s):
        t = np.asarray(t_s, dtype=float)
        w = _TWO_PI * self.frequency_hz
        arg = w * t + self.phase_rad
        s = self.amplitude_N * np.sin(arg)
        return (self.offset_N + s,
                self.amplitude_N * w * np.cos(arg),
                -w * w * s)


@dataclass(frozen=True)
class StepReference(Reference):
    """Smooth step from ``offset_N`` to ``offset_N + amplitude_N``.

    The blend starts at ``time_s`` and ends at ``time_s + rise_s`` using the
    quintic ``s(u) = 10u^3 - 15u^4 + 6u^5`` (zero slope and curvature at both
    ends, so the signal is C2 and ``ddr`` stays finite). ``rise_s = 0`` gives
    an ideal step, reaching the final value at ``t >= time_s``, with zero
    derivatives everywhere.
    """

    amplitude_N: float = 150.0
    time_s: float = 0.5
    rise_s: float = 0.02
    offset_N: float = 0.0

    kind: ClassVar[str] = "step"
    _end_s: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        k = self.kind
        _set(self, "amplitude_N",
             _check_number(k, "amplitude_N", self.amplitude_N, lower=0.0))
        _set(self, "time_s", _check_number(k, "time_s", self.time_s))
        _set(self, "rise_s",
             _check_number(k, "rise_s", self.rise_s, lower=0.0))
        _set(self, "offset_N", _check_number(k, "offset_N", self.offset_N))
        _set(self, "_end_s", self.time_s + self.rise_s)

    def sample(self, t_s: float) -> tuple[float, float, float]:
        # Endpoint tests come first so both plateaus are exact, not ~1-1e-16.
        if t_s >= self._end_s:
            return (self.offset_N + self.amplitude_N, 0.0, 0.0)
        if t_s <= self.time_s:
            return (self.offset_N, 0.0, 0.0)
        rise = self.rise_s
        u = (t_s - self.time_s) / rise
        um = 1.0 - u
        a = self.amplitude_N
        s = u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
        ds = 30.0 * u * u * um * um
        dds = 60.0 * u * um * (1.0 - 2.0 * u)
        return (self.offset_N + a * s, a * ds / rise, a * dds / (rise * rise))

    def sample_array(self, t_s):
        t = np.asarray(t_s, dtype=float)
        a = self.amplitude_N
        if self.rise_s == 0.0:
            r = self.offset_N + a * (t >= self.time_s)
            z = np.zeros_like(t)
            return r, z, z.copy()
        rise = self.rise_s
        inside = (t > self.time_s) & (t < self._end_s)
        u = np.where(inside, (t - self.time_s) / rise, 0.0)
        um = 1.0 - u
        s = u ** 3 * (10.0 + u * (-15.0 + 6.0 * u))
        s = np.where(t >= self._end_s, 1.0, s)
        ds = np.where(inside, 30.0 * u * u * um * um, 0.0)
        dds = np.where(inside, 60.0 * u * um * (1.0 - 2.0 * u), 0.0)
        return self.offset_N + a * s, a * ds / rise, a * dds / (rise * rise)


@dataclass(frozen=True)
class ChirpReference(Reference):
    """Linear chirp ``r = offset_N + amplitude_N sin(phase)``.

    For ``0 <= t <= duration_s`` the phase is
    ``2 pi (f0 t + (f1 - f0) t^2 / (2 duration_s))``; after ``duration_s`` the
    frequency is held at ``f1_hz`` and before 0 at ``f0_hz``, with continuous
    phase, so ``r`` and ``dr`` are continuous everywhere and ``ddr`` jumps at
    the sweep ends.
    """

    amplitude_N: float = 150.0
    f0_hz: float = 0.5
    f1_hz: float = 5.0
    duration_s: float = 10.0
    offset_N: float = 0.0

    kind: ClassVar[str] = "chirp"
    _rate_hz_s: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        k = self.kind
        _set(self, "amplitude_N",
             _check_number(k, "amplitude_N", self.amplitude_N, lower=0.0))
        _set(self, "f0_hz",
             _check_number(k, "f0_hz", self.f0_hz, lower=0.0, strict=True))
        _set(self, "f1_hz",
             _check_number(k, "f1_hz", self.f1_hz, lower=0.0, strict=True))
        _set(self, "duration_s",
             _check_number(k, "duration_s", self.duration_s,
                           lower=0.0, strict=True))
        _set(self, "offset_N", _check_number(k, "offset_N", self.offset_N))
        _set(self, "_rate_hz_s", (self.f1_hz - self.f0_hz) / self.duration_s)

    def sample(self, t_s: float) -> tuple[float, float, float]:
        f0, k, dur = self.f0_hz, self._rate_hz_s, self.duration_s
        if t_s < 0.0:
            cycles, freq, dfreq = f0 * t_s, f0, 0.0
        elif t_s < dur:
            cycles, freq, dfreq = t_s * (f0 + 0.5 * k * t_s), f0 + k * t_s, k
        else:
            cycles = dur * (f0 + 0.5 * k * dur) + self.f1_hz * (t_s - dur)
            freq, dfreq = self.f1_hz, 0.0
        ph = _TWO_PI * cycles
        w = _TWO_PI * freq
        a = self.amplitude_N
        s, c = math.sin(ph), math.cos(ph)
        return (self.offset_N + a * s,
                a * w * c,
                a * (_TWO_PI * dfreq * c - w * w * s))

    def sample_array(self, t_s):
        t = np.asarray(t_s, dtype=float)
        f0, k, dur = self.f0_hz, self._rate_hz_s, self.duration_s
        tc = np.clip(t, 0.0, dur)
        cycles = (tc * (f0 + 0.5 * k * tc) + f0 * np.minimum(t, 0.0)
                  + self.f1_hz * np.maximum(t - dur, 0.0))
        freq = f0 + k * tc
        dfreq = np.where((t >= 0.0) & (t < dur), k, 0.0)
        ph = _TWO_PI * cycles
        w = _TWO_PI * freq
        a = self.amplitude_N
        s, c = np.sin(ph), np.cos(ph)
        return (self.offset_N + a * s,
                a * w * c,
                a * (_TWO_PI * dfreq * c - w * w * s))


@dataclass(frozen=True)
class MultisineReference(Reference):
    """Sum of sines ``offset_N + sum_i A_i sin(2 pi f_i t + phi_i)``.

    ``phases_rad`` defaults to zeros, one per component; all lists must have
    the same length.
    """

    amplitudes_N: tuple[float, ...] = (120.0, 60.0)
    frequencies_hz: tuple[float, ...] = (1.2, 3.1)
    phases_rad: tuple[float, ...] | None = None
    offset_N: float = 0.0

    kind: ClassVar[str] = "multisine"
    _w_rad_s: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        k = self.kind
        amps = _check_sequence(k, "amplitudes_N", self.amplitudes_N,
                               lower=0.0)
        freqs = _check_sequence(k, "frequencies_hz", self.frequencies_hz,
                                lower=0.0, strict=True)
        if self.phases_rad is None:
            phases = (0.0,) * len(amps)
        else:
            phases = _check_sequence(k, "phases_rad", self.phases_rad)
        for key, seq in (("frequencies_hz", freqs), ("phases_rad", phases)):
            if len(seq) != len(amps):
                raise ReferenceSpecError(
                    f"{k}: invalid {key}={list(seq)!r}; allowed: same length "
                    f"as amplitudes_N ({len(amps)}), got {len(seq)}")
        _set(self, "amplitudes_N", amps)
        _set(self, "frequencies_hz", freqs)
        _set(self, "phases_rad", phases)
        _set(self, "offset_N", _check_number(k, "offset_N", self.offset_N))
        _set(self, "_w_rad_s", tuple(_TWO_PI * f for f in freqs))

    def sample(self, t_s: float) -> tuple[float, float, float]:
        r, dr, ddr = self.offset_N, 0.0, 0.0
        for a, w, p in zip(self.amplitudes_N, self._w_rad_s, self.phases_rad):
            arg = w * t_s + p
            s = a * math.sin(arg)
            r += s
            dr += a * w * math.cos(arg)
            ddr -= w * w * s
        return r, dr, ddr

    def sample_array(self, t_s):
        t = np.asarray(t_s, dtype=float)
        a = np.asarray(self.amplitudes_N)
        w = np.asarray(self._w_rad_s)
        arg = t[..., None] * w + np.asarray(self.phases_rad)
        s = a * np.sin(arg)
        return (self.offset_N + s.sum(axis=-1),
                (a * w * np.cos(arg)).sum(axis=-1),
                -(w * w * s).sum(axis=-1))


# Gait shape: split Gaussian in stride phase (0 = heel strike), peak at 50 %,
# slow rise (sigma 12 % of stride) through stance, fast fall (sigma 6 %)
# towards toe-off near 62 %. Truncating to 8 harmonics keeps swing ripple
# below ~0.6 % of peak while leaving the series smooth.
_GAIT_HARMONICS = 8
_GAIT_PEAK_PHASE = 0.5
_GAIT_SIGMA_RISE = 0.12
_GAIT_SIGMA_FALL = 0.06
_GAIT_GRID = 4096


def _series_eval(a0, a, b, theta, order):
    """Derivative ``order`` (0..2) w.r.t. theta of a cosine/sine series."""
    n = np.arange(1, len(a) + 1)
    nt = theta[..., None] * n
    c, s = np.cos(nt), np.sin(nt)
    if order == 0:
        return a0 + (a * c + b * s).sum(axis=-1)
    if order == 1:
        return (n * (b * c - a * s)).sum(axis=-1)
    return -(n * n * (a * c + b * s)).sum(axis=-1)


def _refine_extremum(a0, a, b, theta0, step):
    """Newton on the series slope, kept within one grid cell of theta0."""
    th = theta0
    for _ in range(50):
        d1 = float(_series_eval(a0, a, b, np.array(th), 1))
        d2 = float(_series_eval(a0, a, b, np.array(th), 2))
        if d2 == 0.0:
            break
        new = th - d1 / d2
        if abs(new - theta0) > step:
            break
        if abs(new - th) < 1e-15:
            th = new
            break
        th = new
    return float(_series_eval(a0, a, b, np.array(th), 0))


@functools.lru_cache(maxsize=1)
def _gait_unit_series() -> tuple[float, tuple[float, ...], tuple[float, ...]]:
    """Fourier coefficients of the gait shape scaled to min 0, max 1.

    Returns ``(a0, a, b)`` for
    ``a0 + sum_n a_n cos(n theta) + b_n sin(n theta)`` with
    ``theta = 2 pi * stride phase``.
    """
    phase = np.arange(_GAIT_GRID) / _GAIT_GRID
    d = phase - _GAIT_PEAK_PHASE
    sigma = np.where(d < 0.0, _GAIT_SIGMA_RISE, _GAIT_SIGMA_FALL)
    shape = np.exp(-0.5 * (d / sigma) ** 2)
    c = np.fft.rfft(shape) / _GAIT_GRID
    h = _GAIT_HARMONICS
    a0 = float(c[0].real)
    a = 2.0 * c[1:h + 1].real
    b = -2.0 * c[1:h + 1].imag
    # The truncated series, not the raw shape, is what is played back, so its
    # own extrema set the normalisation; grid then Newton for full precision.
    theta = _TWO_PI * phase
    vals = _series_eval(a0, a, b, theta, 0)
    step = _TWO_PI / _GAIT_GRID
    vmax = _refine_extremum(a0, a, b, theta[np.argmax(vals)], step)
    vmin = _refine_extremum(a0, a, b, theta[np.argmin(vals)], step)
    vmax = max(vmax, float(vals.max()))
    vmin = min(vmin, float(vals.min()))
    span = vmax - vmin
    return ((a0 - vmin) / span,
            tuple(float(x) for x in a / span),
            tuple(float(x) for x in b / span))


@dataclass(frozen=True)
class GaitReference(Reference):
    """Periodic ankle-force-like profile at stride frequency ``cadence_hz``.

    Stride phase 0 is heel strike. The shape is a split Gaussian centred at
    50 % of stride (rise sigma 12 %, fall sigma 6 % of stride: slow loading
    through stance, fast push-off release towards toe-off near 62 %), so the
    swing phase is near zero. It is played back as its 8-harmonic Fourier
    series, shifted and scaled (numerically, once) so the series' minimum is
    exactly 0 and its maximum exactly ``peak_N``; derivatives are those of
    the series.
    """

    peak_N: float = 250.0
    cadence_hz: float = 0.9

    kind: ClassVar[str] = "gait"
    _a0_N: float = field(init=False, repr=False, compare=False)
    _a_N: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _b_N: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        k = self.kind
        _set(self, "peak_N", _check_number(k, "peak_N", self.peak_N,
                                           lower=0.0))
        _set(self, "cadence_hz",
             _check_number(k, "cadence_hz", self.cadence_hz,
                           lower=0.0, strict=True))
        a0, a, b = _gait_unit_series()
        p = self.peak_N
        _set(self, "_a0_N", p * a0)
        _set(self, "_a_N", tuple(p * x for x in a))
        _set(self, "_b_N", tuple(p * x for x in b))

    def sample(self, t_s: float) -> tuple[float, float, float]:
        # Reduce to one stride first: exact periodicity and no precision loss
        # in n*theta for long runs.
        theta = _TWO_PI * ((self.cadence_hz * t_s) % 1.0)
        w = _TWO_PI * self.cadence_hz
        r, dr, ddr = self._a0_N, 0.0, 0.0
        n = 0
        for a, b in zip(self._a_N, self._b_N):
            n += 1
            nt = n * theta
            c, s = math.cos(nt), math.sin(nt)
            v = a * c + b * s
            nw = n * w
            r += v
            dr += nw * (b * c - a * s)
            ddr -= nw * nw * v
        return r, dr, ddr

    def sample_array(self, t_s):
        t = np.asarray(t_s, dtype=float)
        theta = _TWO_PI * np.mod(self.cadence_hz * t, 1.0)
        w = _TWO_PI * self.cadence_hz
        a0 = self._a0_N
        a, b = np.asarray(self._a_N), np.asarray(self._b_N)
        return (_series_eval(a0, a, b, theta, 0),
                w * _series_eval(a0, a, b, theta, 1),
                w * w * _series_eval(a0, a, b, theta, 2))


# ---------------------------------------------------------------------------
# Registry, factory, parsing
# ---------------------------------------------------------------------------

REFERENCE_KINDS: dict[str, tuple[type, dict[str, Any]]] = {
    "sine": (SineReference, {"amplitude_N": 200.0, "frequency_hz": 1.5,
                             "phase_rad": 0.0, "offset_N": 0.0}),
    "step": (StepReference, {"amplitude_N": 150.0, "time_s": 0.5,
                             "rise_s": 0.02, "offset_N": 0.0}),
    "chirp": (ChirpReference, {"amplitude_N": 150.0, "f0_hz": 0.5,
                               "f1_hz": 5.0, "duration_s": 10.0,
                               "offset_N": 0.0}),
    "multisine": (MultisineReference, {"amplitudes_N": (120.0, 60.0),
                                       "frequencies_hz": (1.2, 3.1),
                                       "phases_rad": (0.0, 0.0),
                                       "offset_N": 0.0}),
    "gait": (GaitReference, {"peak_N": 250.0, "cadence_hz": 0.9}),
}


def _fmt_number(x: float) -> str:
    # repr is the shortest string that round-trips through float().
    s = repr(float(x))
    return s[:-2] if s.endswith(".0") else s


def _fmt_value(v: Any) -> str:
    if isinstance(v, (tuple, list)):
        return "|".join(_fmt_number(x) for x in v)
    return _fmt_number(v)


def describe_reference_kinds() -> str:
    """Human-readable listing of every kind with its keys and defaults.

    Returns
    -------
    str
        One line per kind, ``kind: key=default, ...``.
    """
    lines = ["reference kinds (spec form KIND:key=value,key=value; "
             "list values separated by '|'):"]
    for kind, (_, defaults) in REFERENCE_KINDS.items():
        keys = ", ".join(f"{k}={_fmt_value(v)}" for k, v in defaults.items())
        lines.append(f"  {kind}: {keys}")
    lines.append("  (multisine phases_rad defaults to zeros, one per "
                 "amplitude; list lengths must match)")
    return "\n".join(lines)


def make_reference(kind: str, **params: Any) -> Reference:
    """Build a reference of ``kind``; missing keys take their defaults.

    Parameters
    ----------
    kind : str
        One of ``REFERENCE_KINDS``.
    **params
        Parameter keys of that kind.

    Returns
    -------
    Reference

    Raises
    ------
    ReferenceSpecError
        Unknown kind or key, or an invalid value.
    """
    if not isinstance(kind, str) or kind not in REFERENCE_KINDS:
        raise ReferenceSpecError(
            f"unknown reference kind {kind!r}; allowed kinds: "
            f"{', '.join(REFERENCE_KINDS)}")
    cls, defaults = REFERENCE_KINDS[kind]
    for key, value in params.items():
        if key not in defaults:
            raise ReferenceSpecError(
                f"{kind}: unknown key {key!r} (value {value!r}); allowed "
                f"keys: {', '.join(defaults)}")
    return cls(**params)


def parse_reference_spec(spec: str) -> Reference:
    """Parse ``KIND:key=value,key=value`` (list items separated by ``|``).

    ``KIND`` alone (or ``KIND:``) gives the defaults.

    Parameters
    ----------
    spec : str
        E.g. ``"multisine:amplitudes_N=120|60,frequencies_hz=1.2|3.1"``.

    Returns
    -------
    Reference

    Raises
    ------
    ReferenceSpecError
        Any problem; the message ends with :func:`describe_reference_kinds`.
    """
    try:
        kind, params = _split_spec(spec)
        return make_reference(kind, **params)
    except ReferenceSpecError as exc:
        raise ReferenceSpecError(
            f"bad reference spec {spec!r}: {exc}\n"
            f"{describe_reference_kinds()}") from None


def _split_spec(spec: Any) -> tuple[str, dict[str, Any]]:
    if not isinstance(spec, str):
        raise ReferenceSpecError(f"spec must be a string, got {spec!r}")
    kind, _, body = spec.strip().partition(":")
    kind = kind.strip()
    if not kind:
        raise ReferenceSpecError("missing kind before ':'")
    if kind not in REFERENCE_KINDS:
        raise ReferenceSpecError(f"unknown reference kind {kind!r}")
    defaults = REFERENCE_KINDS[kind][1]
    params: dict[str, Any] = {}
    body = body.strip()
    if not body:
        return kind, params
    for item in body.split(","):
        key, eq, text = (s.strip() for s in item.partition("="))
        if not eq or not key:
            raise ReferenceSpecError(
                f"{kind}: malformed item {item.strip()!r}; expected key=value")
        if key not in defaults:
            raise ReferenceSpecError(
                f"{kind}: unknown key {key!r} (value {text!r})")
        if key in params:
            raise ReferenceSpecError(f"{kind}: duplicate key {key!r}")
        is_list = isinstance(defaults[key], tuple)
        parts = text.split("|")
        if not is_list and len(parts) != 1:
            raise ReferenceSpecError(
                f"{kind}: invalid {key}={text!r}; allowed: a single number")
        values = []
        for part in parts:
            try:
                values.append(float(part))
            except ValueError:
                raise ReferenceSpecError(
                    f"{kind}: invalid {key}={text!r}; {part.strip()!r} is "
                    "not a number") from None
        params[key] = tuple(values) if is_list else values[0]
    return kind, params


def format_reference_spec(ref: Reference) -> str:
    """Inverse of :func:`parse_reference_spec`, listing every key.

    Parameters
    ----------
    ref : Reference

    Returns
    -------
    str
        ``KIND:key=value,...`` that parses back to an equal reference.
    """
    body = ",".join(f"{k}={_fmt_value(v)}" for k, v in ref.params().items())
    return f"{ref.kind}:{body}"


def reference_from_mapping(d: Mapping[str, Any]) -> Reference:
    """Build from a YAML-style mapping ``{'kind': 'sine', ...}``.

    Parameters
    ----------
    d : mapping
        ``kind`` plus any parameter keys of that kind; lists for list keys.

    Returns
    -------
    Reference

    Raises
    ------
    ReferenceSpecError
        Missing ``kind``, unknown kind or key, or an invalid value.
    """
    if not isinstance(d, Mapping):
        raise ReferenceSpecError(
            f"reference must be a mapping with a 'kind' key, got {d!r}")
    if "kind" not in d:
        raise ReferenceSpecError(
            f"reference mapping {dict(d)!r} has no 'kind' key; allowed "
            f"kinds: {', '.join(REFERENCE_KINDS)}")
    params = {}
    for key, value in d.items():
        if key == "kind":
            continue
        if not isinstance(key, str):
            raise ReferenceSpecError(
                f"{d['kind']}: unknown key {key!r} (value {value!r})")
        params[key] = value
    return make_reference(d["kind"], **params)


def to_mapping(ref: Reference) -> dict[str, Any]:
    """YAML-friendly mapping (lists, not tuples) that round-trips.

    Parameters
    ----------
    ref : Reference

    Returns
    -------
    dict
        ``{'kind': ..., key: value, ...}`` with every parameter key.
    """
    out: dict[str, Any] = {"kind": ref.kind}
    for key, value in ref.params().items():
        out[key] = list(value) if isinstance(value, tuple) else value
    return out
