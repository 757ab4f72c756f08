"""ROS-free input checks shared by the loop's components: the stamp gate and the reject counters.

- :class:`BadMessage` and the reasons :data:`REASONS`: a rejected input and its category, the one
  class the nodes' parse functions (:mod:`lepex_ros.ros.conversions` re-exports it) and the
  components' stamp gate raise.
- :class:`StampGate`: stamps from the past, from the future, jumps (:func:`stamp_gate` builds one
  from the ``input_check.*`` node parameters).
- :class:`RejectStats`: rejects per reason, the consecutive-reject streak, the last rejection.

Nothing here imports rclpy: a stamp is anything with integer ``sec`` and ``nanosec`` (a
``builtin_interfaces/Time``, the codecs' view), or an int in ns (:meth:`StampGate.check_ns`).
"""
from __future__ import annotations

import math
import time
from typing import Any, Mapping

__all__ = ["LAYOUT", "NON_FINITE", "OUT_OF_RANGE", "STAMP_PAST", "STAMP_FUTURE", "OBSERVER_FAULT", "REASONS",
           "BadMessage", "StampGate", "stamp_gate", "RejectStats", "COMMON_SAFETY_KEYS", "check_safety_values",
           "is_number"]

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
