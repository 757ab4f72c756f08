"""ROS-free input checks shared by the loop's components: plausibility bounds, the stamp gate, the reject counters.

- :class:`BadMessage` and the reasons :data:`REASONS`: a rejected input and its category, the one
  class the nodes' parse functions (:mod:`lepex_ros.ros.conversions` re-exports it) and the
  components' stamp gate raise.
- :class:`InputBounds` and :func:`check_measurement` / :func:`check_estimate`: the plausibility
  checks of every value the loop reads (the nodes' ``parse_*`` apply the same functions to message
  fields; the loop manager and the offline re-run to the core objects).
- :class:`StampGate`: stamps from the past, from the future, jumps (:func:`stamp_gate` builds one
  from the ``input_check.*`` node parameters).
- :class:`RejectStats`: rejects per reason, the consecutive-reject streak, the last rejection.

Nothing here imports rclpy: a stamp is anything with integer ``sec`` and ``nanosec`` (a
``builtin_interfaces/Time``, the codecs' view), or an int in ns (:meth:`StampGate.check_ns`).
"""
from __future__ import annotations

import math
import sys
import time
from typing import Any, Mapping

from .model import coefficients
from .params import PlantParams, Spec
from ..interfaces import MEASUREMENT_NAMES

__all__ = ["LAYOUT", "NON_FINITE", "OUT_OF_RANGE", "STAMP_PAST", "STAMP_FUTURE", "OBSERVER_FAULT", "REASONS",
           "BadMessage", "StampGate", "stamp_gate", "RejectStats", "COMMON_SAFETY_KEYS", "check_safety_values",
           "is_number", "InputBounds", "FINITE", "check_measurement", "check_measurement_values", "check_estimate",
           "check_estimate_values"]

_BIG = sys.float_info.max
NAN = float("nan")
_MEASUREMENT_NAMES = MEASUREMENT_NAMES     # the names a rejection uses

# BadMessage.reason values, in the order diagnostics list them (= lepex_ros.ros.conversions.REASONS)
LAYOUT = "layout"                  # names, array sizes, a malformed stamp
NON_FINITE = "non_finite"          # NaN or +-inf where the contract has a value
OUT_OF_RANGE = "out_of_range"      # finite but beyond the plausibility bounds
STAMP_PAST = "stamp_past"          # older than the last accepted stamp
STAMP_FUTURE = "stamp_future"      # too far ahead of the wall clock or of the previous stamp
OBSERVER_FAULT = "observer_fault"  # the observer's fault flag (all-NaN estimate)
REASONS = (LAYOUT, NON_FINITE, OUT_OF_RANGE, STAMP_PAST, STAMP_FUTURE, OBSERVER_FAULT)


class BadMessage(ValueError):
    """A rejected input: the text names the problem, ``reason`` is its category (:data:`REASONS`)."""

    def __init__(self, message: str, reason: str = LAYOUT):
        super().__init__(message)
        self.reason = reason


class InputBounds:
    """Closed plausibility intervals of every value the loop reads from a message.

    The default instance (``InputBounds()``) only requires finiteness (the bounds are the largest
    finite floats). :meth:`from_plant` derives physical bounds from the rig's parameters.
    Attributes (all floats): ``force_N`` (|F_L|, |F_L_hat|, |r|), ``pressure_min_Pa``,
    ``pressure_max_Pa``, ``angle_rad`` (|phi|), ``cylinder_min_m``/``cylinder_max_m`` (x_c),
    ``joint_velocity_rad_s``, ``cylinder_velocity_m_s``, ``cylinder_accel_m_s2`` (|x_c''| when a
    measurement carries it), ``valve_V`` (|u| of the measurement),
    ``spool_A`` (|x_v_hat|), ``force_rate_N_s`` (|residual of dF_L/dt|, |r'|), ``spool_rate_A_s``
    (|residual of dx_v/dt|), ``leakage_level_max`` (the highest leakage-rescheduling level an estimate
    may carry: the controller's grid, :func:`leakage_level_max`).
    """

    __slots__ = ("force_N", "pressure_min_Pa", "pressure_max_Pa", "angle_rad", "cylinder_min_m",
                 "cylinder_max_m", "joint_velocity_rad_s", "cylinder_velocity_m_s", "cylinder_accel_m_s2",
                 "valve_V", "spool_A",
                 "force_rate_N_s", "spool_rate_A_s", "leakage_level_max")

    def __init__(self, **bounds: float):
        for name in self.__slots__:
            default = -_BIG if name in ("pressure_min_Pa", "cylinder_min_m") else _BIG
            setattr(self, name, float(bounds.pop(name, default)))
        if bounds:
            raise TypeError(f"unknown bounds {sorted(bounds)}")

    @classmethod
    def from_plant(cls, plant: PlantParams, range_factor: float = 3.0, pressure_min_Pa: float = -1e6,
                   pressure_max_factor: float = 2.0, angle_margin_rad: float = 0.2, stroke_margin_m: float = 0.01,
                   max_joint_velocity_rad_s: float = 50.0, max_cylinder_velocity_m_s: float = 5.0,
                   max_cylinder_accel_m_s2: float = 500.0) -> "InputBounds":
        """Bounds for the rig ``plant`` (f = ``range_factor``):

        - |F_L|, |F_L_hat|, |r| <= f A1 p_s (the stall force at supply pressure, 1787.5 N on the
          paper rig: 5362.5 N with f = 3);
        - p_A, p_B in [pressure_min_Pa, pressure_max_factor p_s] ([-1, 11] MPa on the paper rig);
        - |phi| <= joint_angle_limit_rad + angle_margin_rad; x_c within the stroke
          [dead - l0, dead - l0 + stroke] widened by stroke_margin_m on each side;
        - |phi'| <= max_joint_velocity_rad_s, |x_c'| <= max_cylinder_velocity_m_s, |x_c''| <=
          max_cylinder_accel_m_s2 (a gait's is ~1 m/s^2; 500 m/s^2 is 5 m/s gained in 10 ms);
        - |u| <= valve_voltage_limit_V (the driver saturates there; relative tolerance 1e-9);
        - |x_v_hat| <= f k_s u_max; |residual of dx_v/dt| <= f 2 k_s u_max / tau (the spool's
          fastest slew);
        - |residual of dF_L/dt|, |r'| <= f (n1 k_s u_max + n3 A1 p_s) (eq. (1) at full opening and
          stall force: 1.69e7 N/s on the paper rig).
        """
        c = coefficients(plant)
        stall = plant.area_A_m2 * plant.supply_pressure_Pa
        spool = c.ks * plant.valve_voltage_limit_V
        lo = plant.dead_length_m - plant.neutral_length_m
        return cls(
            force_N=range_factor * stall,
            pressure_min_Pa=pressure_min_Pa,
            pressure_max_Pa=pressure_max_factor * plant.supply_pressure_Pa,
            angle_rad=plant.joint_angle_limit_rad + angle_margin_rad,
            cylinder_min_m=lo - stroke_margin_m,
            cylinder_max_m=lo + plant.stroke_m + stroke_margin_m,
            joint_velocity_rad_s=max_joint_velocity_rad_s,
            cylinder_velocity_m_s=max_cylinder_velocity_m_s,
            cylinder_accel_m_s2=max_cylinder_accel_m_s2,
            valve_V=plant.valve_voltage_limit_V * (1.0 + 1e-9),
            spool_A=range_factor * spool,
            force_rate_N_s=range_factor * (c.n1 * spool + c.n3 * stall),
            spool_rate_A_s=range_factor * 2.0 * spool / c.tau,
        )

    def as_dict(self) -> dict[str, float]:
        return {name: getattr(self, name) for name in self.__slots__}

    def __repr__(self) -> str:
        return "InputBounds(" + ", ".join(f"{k}={v:.6g}" for k, v in self.as_dict().items()) + ")"


FINITE = InputBounds()   # finiteness only: the default of every parse_*


def _fault(what: str, checks) -> None:
    """Raise the BadMessage of the first failing ``(name, value, lo, hi)`` (called once a check failed)."""
    for name, v, lo, hi in checks:
        if not math.isfinite(v):
            raise BadMessage(f"{what}: {name} is not finite ({v})", NON_FINITE)
        if not lo <= v <= hi:
            raise BadMessage(f"{what}: {name} = {v:.6g} is outside the plausible [{lo:.6g}, {hi:.6g}]", OUT_OF_RANGE)
    raise AssertionError("a failed check did not name its value")  # pragma: no cover


def check_measurement_values(a: float, xc: float, f: float, pa: float, pb: float, u: float, w: float, v: float,
                             b: InputBounds, acc: float = NAN) -> None:
    """Raise the BadMessage naming the first of a measurement's values outside ``b`` (NaN included):
    joint angle (rad), cylinder position (m), load force (N), p_A, p_B (Pa), valve (V), joint and
    cylinder velocity (rad/s, m/s), cylinder acceleration (m/s^2; NaN allowed: "not measured", the
    joint model's is used). One chained comparison on the good path."""
    if not (-b.angle_rad <= a <= b.angle_rad and b.cylinder_min_m <= xc <= b.cylinder_max_m
            and -b.force_N <= f <= b.force_N and b.pressure_min_Pa <= pa <= b.pressure_max_Pa
            and b.pressure_min_Pa <= pb <= b.pressure_max_Pa and -b.valve_V <= u <= b.valve_V
            and -b.joint_velocity_rad_s <= w <= b.joint_velocity_rad_s
            and -b.cylinder_velocity_m_s <= v <= b.cylinder_velocity_m_s
            and (-b.cylinder_accel_m_s2 <= acc <= b.cylinder_accel_m_s2 or acc != acc)):
        n = _MEASUREMENT_NAMES
        _fault("measurement", (
            (n[0], a, -b.angle_rad, b.angle_rad), (n[1], xc, b.cylinder_min_m, b.cylinder_max_m),
            (n[2], f, -b.force_N, b.force_N), (n[3], pa, b.pressure_min_Pa, b.pressure_max_Pa),
            (n[4], pb, b.pressure_min_Pa, b.pressure_max_Pa), (n[5], u, -b.valve_V, b.valve_V),
            (n[0] + " velocity", w, -b.joint_velocity_rad_s, b.joint_velocity_rad_s),
            (n[1] + " velocity", v, -b.cylinder_velocity_m_s, b.cylinder_velocity_m_s),
            (n[1] + " acceleration", 0.0 if acc != acc else acc, -b.cylinder_accel_m_s2, b.cylinder_accel_m_s2)))


def check_measurement(m, b: InputBounds) -> None:
    """:func:`check_measurement_values` of a :class:`~lepex_ros.core.loop.Measurement` (what a node's
    ``parse_measurement`` checks of the message, applied to the core object)."""
    check_measurement_values(m.joint_angle_rad, m.cylinder_position_m, m.force_N, m.pressure_A_Pa, m.pressure_B_Pa,
                             m.valve_command_V, m.joint_velocity_rad_s, m.cylinder_velocity_m_s, b,
                             m.cylinder_accel_m_s2)


def check_estimate_values(f: float, x: float, rf: float, rx: float, innov: float, accel: float,
                          b: InputBounds, level: float = -1.0) -> None:
    """Raise the BadMessage of an estimate's values: reason ``observer_fault`` when force and spool are
    both NaN (the observer's fault flag), else the first value outside ``b``: F_L_hat (N), x_v_hat,
    the force and spool residuals (N/s, A/s), the innovation (N), the rate of the force residual
    (N/s^2; NaN allowed: "not estimated")."""
    if not (-b.force_N <= f <= b.force_N and -b.spool_A <= x <= b.spool_A
            and -b.force_rate_N_s <= rf <= b.force_rate_N_s and -b.spool_rate_A_s <= rx <= b.spool_rate_A_s
            and -_BIG <= innov <= _BIG and (-_BIG <= accel <= _BIG or accel != accel)):
        if f != f and x != x:
            raise BadMessage("estimate: flagged invalid by the observer (all NaN: observer fault)", OBSERVER_FAULT)
        _fault("estimate", (
            ("load_force", f, -b.force_N, b.force_N), ("spool", x, -b.spool_A, b.spool_A),
            ("load_force residual", rf, -b.force_rate_N_s, b.force_rate_N_s),
            ("spool residual", rx, -b.spool_rate_A_s, b.spool_rate_A_s),
            ("innovation", innov, -_BIG, _BIG),
            ("load_force residual rate", 0.0 if accel != accel else accel, -_BIG, _BIG)))
    if level != -1.0 and not (0.0 <= level <= b.leakage_level_max and level == int(level)):
        if level != level or abs(level) == math.inf:
            raise BadMessage(f"estimate: leakage level is not finite ({level})", NON_FINITE)
        raise BadMessage(f"estimate: leakage level = {level:.6g} is not an integer in the controller's grid "
                         f"[0, {b.leakage_level_max:.6g}]", OUT_OF_RANGE)


def checked(check, item, b: InputBounds):
    """``item`` if ``check(item, b)`` passes, else the BadMessage it raised (what a component's step takes)."""
    try:
        check(item, b)
    except BadMessage as exc:
        return exc
    return item


def check_estimate(e, b: InputBounds) -> None:
    """:func:`check_estimate_values` of a :class:`~lepex_ros.core.loop.Estimate`."""
    check_estimate_values(e.force_N, e.spool_A, e.residual_force_N_s, e.residual_spool_A_s, e.innovation_N,
                          e.residual_force_accel_N_s2, b, e.leakage_level)


class StampGate:
    """Judges the stamps of one node's per-sample inputs; a few integer comparisons per message.

    :meth:`check` raises :attr:`error` (:class:`BadMessage`) for

    - a malformed stamp (negative ``sec``, ``nanosec`` >= 1e9): reason ``layout``;
    - a stamp older than the last *accepted* one (:meth:`accept`; equal is let through: the caller
      treats it as a repeat of an answered sample): ``stamp_past``;
    - a stamp more than ``max_lead_ns`` ahead of this host's wall clock (``time.time_ns``):
      ``stamp_future``. Lockstep stamps k*T are decades behind it, realtime stamps (the driver's
      wall clock) behind it by the transport latency, so neither mode is refused by it;
    - a stamp more than ``max_jump_ns`` after the newest stamp that passed this gate:
      ``stamp_future``, unless it continues the stream of the last stamp rejected for that reason
      (later than it by at most ``max_jump_ns``). So one corrupted far-future stamp is rejected
      without locking the stream out (the next good stamp is judged against the good ones), and a
      genuine jump (a realtime driver paused and resumed) costs one sample: every message of the
      jumped sample (all topics, re-sends) is rejected, the next sample is followed.

    :meth:`check_ns` does the same for a stamp already in ns (everything but the malformed check).
    """

    __slots__ = ("last_ns", "newest_ns", "jump_ns", "max_jump_ns", "max_lead_ns")

    error = BadMessage    # the class raised (ros.node_utils.StampGate: ros.conversions.BadMessage)

    def __init__(self, max_jump_ns: int, max_lead_ns: int):
        self.max_jump_ns, self.max_lead_ns = int(max_jump_ns), int(max_lead_ns)
        self.last_ns: int | None = None     # last accepted (answered)
        self.newest_ns: int | None = None   # newest that passed the gate
        self.jump_ns: int | None = None     # the stamp just rejected for jumping ahead

    def reset(self) -> None:
        self.last_ns = self.newest_ns = self.jump_ns = None

    def check(self, stamp) -> int:
        """The stamp (``.sec``, ``.nanosec``) in ns, or :attr:`error` (see the class docstring)."""
        sec, nsec = stamp.sec, stamp.nanosec
        if sec < 0 or nsec >= 1_000_000_000:
            raise self.error(f"stamp: malformed ({sec} s, {nsec} ns)", LAYOUT)
        return self.check_ns(sec * 1_000_000_000 + nsec)

    def check_ns(self, ns: int) -> int:
        """``ns`` if it passes the past / future / jump checks, else :attr:`error`."""
        last = self.last_ns
        if last is not None and ns < last:
            raise self.error(f"stamp {ns} ns is older than the last accepted {last} ns", STAMP_PAST)
        newest = self.newest_ns
        if newest is None or ns > newest:
            if ns - time.time_ns() > self.max_lead_ns:
                raise self.error(f"stamp {ns} ns is more than {self.max_lead_ns / 1e9:g} s ahead of the wall clock",
                                 STAMP_FUTURE)
            if newest is not None and ns - newest > self.max_jump_ns:
                jumped = self.jump_ns
                if jumped is None or not 0 < ns - jumped <= self.max_jump_ns:
                    self.jump_ns = ns
                    raise self.error(f"stamp {ns} ns jumps {(ns - newest) / 1e9:.6g} s past the previous {newest} ns "
                                     f"(more than {self.max_jump_ns / 1e9:g} s)", STAMP_FUTURE)
            self.newest_ns = ns
            self.jump_ns = None
        return ns

    def accept(self, ns: int) -> None:
        self.last_ns = ns


def stamp_gate(values: Mapping[str, Any], period_s: float, keep: StampGate | None = None,
               cls: type[StampGate] = StampGate) -> StampGate:
    """A ``cls`` gate from the ``input_check.*`` values (``max_stamp_jump_samples``,
    ``max_clock_lead_s``); with ``keep``, the new bounds carry that gate's stamp history (a
    parameter change is no restart)."""
    gate = cls(round(values["input_check.max_stamp_jump_samples"] * period_s * 1e9),
               round(values["input_check.max_clock_lead_s"] * 1e9))
    if keep is not None:
        gate.last_ns, gate.newest_ns, gate.jump_ns = keep.last_ns, keep.newest_ns, keep.jump_ns
    return gate


class RejectStats:
    """Counts of rejected input messages per reason, the consecutive-reject streak and the last reason.

    :meth:`reject` counts one rejected message (anything with a ``reason``; its text is ``str()``)
    and returns True once more than ``limit`` (``max_consecutive_rejects``) were rejected in a
    row; :meth:`accepted` ends the streak.
    """

    __slots__ = ("limit", "total", "by_reason", "streak", "longest_streak", "last", "last_reason", "_window")

    def __init__(self, limit: int):
        self.limit = int(limit)
        self.total = 0
        self.by_reason = dict.fromkeys(REASONS, 0)
        self.streak = self.longest_streak = 0
        self.last = self.last_reason = ""
        self._window = 0

    def reject(self, exc: BadMessage) -> bool:
        self.total += 1
        self.by_reason[exc.reason] = self.by_reason.get(exc.reason, 0) + 1
        self.streak += 1
        if self.streak > self.longest_streak:
            self.longest_streak = self.streak
        self.last, self.last_reason = str(exc), exc.reason
        return self.streak > self.limit

    def accepted(self) -> None:
        self.streak = 0

    @property
    def persistent(self) -> bool:
        """More than ``limit`` consecutive rejects, not yet ended by a valid input."""
        return self.streak > self.limit

    def new_in_window(self) -> int:
        """Rejects since the previous call (one diagnostics period)."""
        n, self._window = self.total - self._window, self.total
        return n

    def values(self) -> dict[str, Any]:
        return {
            "rejected": self.total,
            **{f"rejected_{r}": n for r, n in self.by_reason.items()},
            "last_rejection": self.last,
            "last_rejection_reason": self.last_reason,
            "consecutive_rejects": self.streak,
            "longest_reject_streak": self.longest_streak,
            "max_consecutive_rejects": self.limit,
        }


# the fault-handling parameters every input-checking component reads (its divergence.* bounds follow)
COMMON_SAFETY_KEYS = ("max_consecutive_rejects", "keep_weights_on_reset", "input_check.max_stamp_jump_samples",
                      "input_check.max_clock_lead_s")


def is_number(x: Any) -> bool:
    """An int or float, not a bool."""
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def check_safety_values(safety: Mapping[str, Any], keys: tuple[str, ...], what: str) -> dict[str, Any]:
    """The values of ``keys`` (:data:`COMMON_SAFETY_KEYS` then ``divergence.*`` bounds) if usable, else
    ValueError naming the key and the value; ``what`` names the component in a missing-key error."""
    missing = [k for k in keys if k not in safety]
    if missing:
        raise ValueError(f"missing {what} parameter(s): {', '.join(missing)}")
    s = {k: safety[k] for k in keys}
    n = s["max_consecutive_rejects"]
    if not (isinstance(n, int) and not isinstance(n, bool) and n >= 0):
        raise ValueError(f"max_consecutive_rejects: {n!r} is not an integer >= 0")
    if not isinstance(s["keep_weights_on_reset"], bool):
        raise ValueError(f"keep_weights_on_reset: {s['keep_weights_on_reset']!r} is not a bool")
    k = "input_check.max_stamp_jump_samples"
    if not (is_number(s[k]) and math.isfinite(s[k]) and s[k] >= 1):
        raise ValueError(f"{k}: {s[k]!r} is not a finite number >= 1")
    k = "input_check.max_clock_lead_s"
    if not (is_number(s[k]) and math.isfinite(s[k]) and s[k] > 0):
        raise ValueError(f"{k}: {s[k]!r} is not a finite number > 0")
    for k in keys[len(COMMON_SAFETY_KEYS):]:
        if not (is_number(s[k]) and s[k] > 0):        # NaN fails too (every check would then fault)
            raise ValueError(f"{k}: {s[k]!r} is not a number > 0")
    return s


# ------------------------------------------------------------------ the input-check parameters
def node_spec(key: str, default: Any, unit: str, lo: float | None = None, hi: float | None = None, doc: str = "",
              lo_open: bool = False) -> Spec:
    """A :class:`~lepex_ros.core.params.Spec` for a node's own parameter (not a schema key); the type is
    ``type(default)``. The nodes declare them (``ros.node_utils.declare_node_parameters``); the offline
    re-run reads their defaults (:func:`spec_defaults`)."""
    return Spec(key, type(default), default, unit, lo, hi, lo_open, None, doc, "", False, True)


def spec_defaults(specs) -> dict[str, Any]:
    """``{key: default}`` of ``specs``."""
    return {s.key: s.default for s in specs}


MAX_REJECTS_SPEC = node_spec(
    "max_consecutive_rejects", 3, "", 0, 1_000_000,
    "more consecutive rejected input messages than this: the controller publishes the safe 0 V for every "
    "further rejected sample until a sample is valid again (0: from the first); the observer and the "
    "reference report ERROR")
KEEP_WEIGHTS_SPEC = node_spec(
    "keep_weights_on_reset", False, "",
    doc="~/reset keeps the NN weights (if finite and within divergence.max_weight_norm) instead of "
        "restarting from the seeded initial weights")

STAMP_CHECK_SPECS = (
    node_spec("input_check.max_stamp_jump_samples", 100, "samples", 1, 1_000_000_000,
              "a stamp more than this many sample periods after the previous stamp received is rejected "
              "(stamp_future); the stamp after it is judged against it, so a genuine jump costs one sample"),
    node_spec("input_check.max_clock_lead_s", 1.0, "s", 0.0, 1e6,
              "a stamp more than this ahead of this host's wall clock is rejected (stamp_future); lockstep "
              "stamps k*T are far behind it", lo_open=True),
)
PLAUSIBILITY_SPECS = (
    node_spec("input_check.range_factor", 3.0, "", 1.0, 1000.0,
              "f: |F_L|, |F_L_hat|, |r| <= f A1 p_s; |x_v_hat| <= f k_s u_max; rates <= f x the model's fastest"),
    node_spec("input_check.pressure_min_Pa", -1e6, "Pa", -1e8, 0.0, "lowest plausible chamber pressure"),
    node_spec("input_check.pressure_max_factor", 2.0, "", 1.0, 1000.0,
              "highest plausible chamber pressure, times plant.supply_pressure_Pa"),
    node_spec("input_check.angle_margin_rad", 0.2, "rad", 0.0, 3.2,
              "|phi| <= plant.joint_angle_limit_rad + this"),
    node_spec("input_check.stroke_margin_m", 0.01, "m", 0.0, 1.0, "x_c within the stroke widened by this on each side"),
    node_spec("input_check.max_joint_velocity_rad_s", 50.0, "rad/s", 0.0, 1e4, "|phi'| bound", lo_open=True),
    node_spec("input_check.max_cylinder_velocity_m_s", 5.0, "m/s", 0.0, 1e3, "|x_c'| bound", lo_open=True),
)
INPUT_CHECK_SPECS = STAMP_CHECK_SPECS + PLAUSIBILITY_SPECS


def leakage_level_max(cp) -> int:
    """The highest leakage-rescheduling level of controller parameters ``cp`` (0: no schedule)."""
    from .loop_gain import LeakageSchedule

    if not (cp.leakage_schedule and cp.gain_adaptation):    # LoopGainMap's condition for a schedule
        return 0
    return len(LeakageSchedule(cp, 1e-3).factors) - 1


def input_bounds(plant: PlantParams, values: Mapping[str, Any], controller=None) -> InputBounds:
    """:meth:`InputBounds.from_plant` with the ``input_check.*`` values of :data:`PLAUSIBILITY_SPECS`;
    ``controller`` (ControllerParams): the leakage levels an estimate may carry are its grid's."""
    p = "input_check."
    b = InputBounds.from_plant(
        plant, range_factor=values[p + "range_factor"], pressure_min_Pa=values[p + "pressure_min_Pa"],
        pressure_max_factor=values[p + "pressure_max_factor"], angle_margin_rad=values[p + "angle_margin_rad"],
        stroke_margin_m=values[p + "stroke_margin_m"],
        max_joint_velocity_rad_s=values[p + "max_joint_velocity_rad_s"],
        max_cylinder_velocity_m_s=values[p + "max_cylinder_velocity_m_s"])
    if controller is not None:
        b.leakage_level_max = float(leakage_level_max(controller))
    return b



