"""The driver's reaction to missing valve commands: hold, then ramp to the safe state (ROS-free).

Why not 0 V at once (issue 11, item 6; measured on the core with the realtime driver's rule,
``paper``, 200 sin(3 pi t) N): the machine stalls for 3-33 ms now and then, and a stalled
controller is not a dead one. Holding the previous voltage through a 5-sample burst of late
commands costs 5.8 N; switching to 0 V after 5 ms cost 60-100 N, because 0 V is not neutral for
the force on this valve (the rig rests near -0.84 V: the opening that holds the force against the
leakage). So:

- **hold**: for ``hold_s`` after the last fresh command the previous voltage is kept;
- **ramp**: then the voltage goes linearly from the held value to the safe voltage in ``ramp_s``;
- **safe**: after ``hold_s + ramp_s`` the valve is at the safe voltage (0 V) until a fresh
  command arrives. A fresh command ends the hold or the ramp at once.

A dead controller therefore reaches the safe state ``hold_s + ramp_s`` after its last command
(50 ms with the defaults below), bounded, and a short stall costs what the hold costs.

The safe state of this valve and cylinder (docs/safety.md): spool centred, 0 V. No commanded flow;
the cylinder is held by the oil column (hydraulically locked, creeping with the valve's leakage
and null bias towards eq. (1)'s null force n4/n3); on the rig the valve and pump enables go low as
well, so supply pressure decays and the force with it. Other faults (e-stop, sensor fault, limit,
persistent bad commands) are no stall: they go to the safe state at once, not through this ramp.
"""
from __future__ import annotations

OK, HOLD, RAMP, SAFE = "ok", "holding", "ramping", "safe"

DEFAULT_HOLD_S = 0.02
DEFAULT_RAMP_S = 0.03


class StallPolicy:
    """Voltage while commands are missing: :meth:`voltage` per tick, with the tick's time.

    Parameters
    ----------
    hold_s : float
        Time after the last fresh command during which the previous voltage is held, s (> 0).
    ramp_s : float
        Duration of the linear ramp from the held voltage to ``safe_V``, s (>= 0; 0: a step).
    safe_V : float
        The safe voltage, V.
    """

    __slots__ = ("hold_ns", "ramp_ns", "safe_V", "state", "_from_V")

    def __init__(self, hold_s: float = DEFAULT_HOLD_S, ramp_s: float = DEFAULT_RAMP_S, safe_V: float = 0.0):
        if not hold_s > 0.0 or not ramp_s >= 0.0:
            raise ValueError(f"hold_s {hold_s!r} must be > 0 and ramp_s {ramp_s!r} >= 0")
        self.hold_ns = int(round(hold_s * 1e9))
        self.ramp_ns = int(round(ramp_s * 1e9))
        self.safe_V = float(safe_V)
        self.state = OK
        self._from_V = 0.0

    @property
    def time_to_safe_s(self) -> float:
        """Bound on the time from the last fresh command to the safe voltage, s."""
        return (self.hold_ns + self.ramp_ns) * 1e-9

    def reset(self) -> None:
        self.state = OK

    def voltage(self, age_ns: int, held_V: float) -> float:
        """The voltage for this tick, ``age_ns`` after the last fresh command (or the start of sampling),
        when no fresh command answers it; ``held_V`` is the voltage held so far. Updates :attr:`state`."""
        if age_ns <= self.hold_ns:
            self.state = HOLD
            return held_V
        if self.state not in (RAMP, SAFE):
            self._from_V = held_V          # the ramp starts from what was held when the hold ended
        into = age_ns - self.hold_ns
        if into >= self.ramp_ns:
            self.state = SAFE
            return self.safe_V
        self.state = RAMP
        return self._from_V + (self.safe_V - self._from_V) * (into / self.ramp_ns)

    def fresh(self) -> None:
        """A fresh command arrived: the hold or ramp ends."""
        self.state = OK

    @property
    def tripped(self) -> bool:
        """Past the hold: the controller is treated as missing (ramping or safe)."""
        return self.state in (RAMP, SAFE)
