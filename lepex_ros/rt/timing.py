"""Timing of the realtime sampling thread (ROS-free): absolute deadlines and the thread's scheduling.

- :class:`AbsoluteSleeper`: sleep to absolute ``CLOCK_MONOTONIC`` deadlines with
  ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` through ctypes (Python has no binding; the
  call releases the GIL), or ``time.sleep`` of the remaining time to the same deadlines where
  libc's call is unavailable (``method`` says which).
- :func:`realtime_setup`: SCHED_FIFO priority, CPU affinity and ``mlockall`` for the calling
  thread, each refusal named in the returned text (diagnostics ``timing``) and logged.

Used by ``hydraulic_driver``'s sampling thread and the bench's floor (``bench.floor``).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
import time

__all__ = ["AbsoluteSleeper", "realtime_setup"]


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class AbsoluteSleeper:
    """Sleep to absolute ``time.monotonic_ns()`` deadlines (Linux CLOCK_MONOTONIC)."""

    CLOCK_MONOTONIC = 1
    TIMER_ABSTIME = 1
    EINTR = 4

    def __init__(self):
        self._fn = None
        if sys.platform.startswith("linux"):
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
                fn = libc.clock_nanosleep
                fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.POINTER(_Timespec)]
                fn.restype = ctypes.c_int
                self._fn, self._ts = fn, _Timespec()
            except (OSError, AttributeError):
                self._fn = None
        self.method = ("clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)" if self._fn is not None
                       else "time.sleep to absolute monotonic deadlines")

    def sleep_until(self, deadline_ns: int) -> None:
        if self._fn is None:
            remaining = deadline_ns - time.monotonic_ns()
            if remaining > 0:
                time.sleep(remaining * 1e-9)
            return
        ts = self._ts
        ts.tv_sec, ts.tv_nsec = divmod(deadline_ns, 1_000_000_000)
        while self._fn(self.CLOCK_MONOTONIC, self.TIMER_ABSTIME, ctypes.byref(ts), None) == self.EINTR:
            pass


def realtime_setup(priority: int, cpu: int, lock_memory: bool, log) -> str:
    """SCHED_FIFO ``priority`` and affinity ``cpu`` for the calling thread, mlockall if asked.

    Returns the description for diagnostics ``timing``; what the system refuses is named there and
    logged as a warning, and the thread runs on (normal scheduling, any CPU, pageable memory).
    """
    parts = []
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(int(priority), 99)))  # this thread only
            parts.append(f"SCHED_FIFO {priority}")
        except (OSError, AttributeError) as exc:
            parts.append(f"normal (SCHED_FIFO {priority} refused: {exc}; see docs/rig.md, rtprio)")
    else:
        parts.append("normal")
    if cpu >= 0:
        try:
            os.sched_setaffinity(0, {int(cpu)})          # on Linux pid 0 is the calling thread
            parts.append(f"CPU {cpu}")
        except (OSError, AttributeError, ValueError) as exc:
            parts.append(f"any CPU (affinity {cpu} refused: {exc})")
    if lock_memory:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.mlockall(3) != 0:                    # MCL_CURRENT | MCL_FUTURE
                raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
            parts.append("memory locked")
        except (OSError, AttributeError) as exc:
            parts.append(f"memory not locked (mlockall refused: {exc}; see docs/rig.md, memlock)")
    text = ", ".join(parts)
    if "refused" in text:
        log.warning(f"sampling thread: {text}")
    return text

