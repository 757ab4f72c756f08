"""Timing of the realtime sampling thread (ROS-free): absolute deadlines and the thread's scheduling.

- :class:`AbsoluteSleeper`: sleep to absolute ``CLOCK_MONOTONIC`` deadlines with
  ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` through ctypes (Python has no binding; the
  call releases the GIL), or ``time.sleep`` of the remaining time to the same deadlines where
  libc's call is unavailable (``method`` says which).
- :class:`Ticker`: the period's deadlines on top of it; a wake-up later than a whole period skips
  the deadlines already passed (counted: the driver's ``overruns``) instead of running a burst.
- :func:`run_sampling`: the driver's sampling thread, tick by tick under the node's lock, the
  plant's integration after the lock is released.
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

__all__ = ["AbsoluteSleeper", "Ticker", "run_sampling", "realtime_setup"]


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


class Ticker:
    """Deadlines every ``period_ns`` from :meth:`start`; :meth:`wait` sleeps to the next one.

    After a wait, ``now_ns`` is the wake-up time and ``deadline_ns`` the deadline it answers (moved
    on past the deadlines that a late wake-up missed); :meth:`advance` moves to the next one.
    """

    def __init__(self, period_ns: int, sleeper: AbsoluteSleeper | None = None):
        self.period_ns = period_ns
        self.sleeper = sleeper if sleeper is not None else AbsoluteSleeper()
        self.deadline_ns = self.now_ns = 0

    def start(self) -> None:
        self.deadline_ns = time.monotonic_ns()

    def wait(self) -> int:
        """Sleep to the deadline; return how many whole periods the wake-up was late (deadlines skipped)."""
        self.sleeper.sleep_until(self.deadline_ns)
        self.now_ns = now = time.monotonic_ns()
        skipped = (now - self.deadline_ns) // self.period_ns
        if skipped > 0:
            self.deadline_ns += skipped * self.period_ns
            return skipped
        return 0

    def advance(self) -> None:
        self.deadline_ns += self.period_ns


def run_sampling(core, lock, ticker: Ticker, tick, stopping) -> None:
    """The driver's sampling thread: until ``core.sampling`` ends, at each deadline of ``ticker``,
    ``tick(now_ns, deadline_ns)`` under ``lock`` (commit, read, publish, answer), then the plant's
    integration over the interval outside it: the executor thread's services and diagnostics need
    not wait for it (0.1-0.3 ms), and it touches only the plant, which nothing else steps.

    ``core``: the :class:`~lepex_ros.core.components.driver.DriverComponent`; ``stopping()``: True
    after SIGINT/SIGTERM: the valve goes to 0 V from this thread (a rig's device belongs to it). An
    exception ends sampling with the valve safe (:meth:`DriverComponent.thread_failed`).
    """
    ticker.start()
    try:
        while core.sampling:
            core.overruns += ticker.wait()
            with lock:
                if not core.sampling or stopping():
                    if stopping() and core.hw is not None:
                        core.hw.force_valve(0.0)
                    break
                tick(ticker.now_ns, ticker.deadline_ns)
                integrate = core.sampling
                hw = core.hw
            if integrate:
                hw.integrate()
                core.integrated()
            ticker.advance()
    except Exception as exc:  # noqa: BLE001 - report, go safe, stop
        with lock:
            core.thread_failed(f"sampling thread failed: {exc!r}")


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

