"""The hardware interface of the driver: what a backend offers, declared once (ROS-free).

ros2_control's ``hardware_interface`` in this stack's terms: the driver component
(:mod:`lepex_ros.core.components.driver`) reads a sample and writes a command through this
interface only, so the sim (:class:`lepex_ros.core.loop.SimDriver`: truth plant, sensors, valve
hold) and the rig (:class:`lepex_ros.daq.driver.DaqDriver`: A/D, D/A, enables, sensor faults) are
interchangeable. ``test/test_driver_component.py`` checks that both implement it.

Timing of one sample (the zero-order hold with the one-sample computation delay, core.loop):
``sample()`` at t_k returns the measurement, carrying the voltage held over [t_k, t_k+1);
``integrate()`` moves the plant over [t_k, t_k+1) (a rig: nothing, it moves on its own);
``commit(u)`` puts ``u`` (V, saturated at the plant's limit, non-finite -> 0 V) in line for the
next interval and moves to k+1; ``advance(u)`` is both.
"""
from __future__ import annotations

from typing import Optional, Protocol, runtime_checkable

from .loop import Measurement

__all__ = ["Hardware", "HARDWARE_METHODS"]

HARDWARE_METHODS = ("enable", "sample", "integrate", "commit", "advance", "force_valve")


@runtime_checkable
class Hardware(Protocol):
    """A driver backend. Attributes: ``k`` (index of the next sample), ``meas`` (the last sample,
    reused), ``u_now_V`` (V held over the current interval), ``hold_V`` (V holding the initial
    force at rest: the voltage before the first command). ``fault`` (optional): a latched sensor
    fault (a rig), None otherwise; ``close()`` (optional): the safe state, then release."""

    k: int
    meas: Measurement
    u_now_V: float
    hold_V: float

    def enable(self) -> None:
        """Valve and pump enables high (a rig's digital outputs; the sim has none)."""

    def sample(self) -> Measurement:
        """The sample at t_k."""

    def integrate(self) -> None:
        """Move the plant over [t_k, t_k+1) with the held voltage."""

    def commit(self, u_cmd_V: float) -> None:
        """The command for the next interval; move to sample k+1."""

    def advance(self, u_cmd_V: float) -> None:
        """:meth:`integrate` then :meth:`commit`."""

    def force_valve(self, u_V: float) -> None:
        """Put ``u_V`` on the valve now, flushing commands in flight (0 V: the safe state)."""


def sensor_fault(hw: Hardware) -> Optional[object]:
    """The backend's latched sensor fault, or None (the sim has none)."""
    return getattr(hw, "fault", None)
