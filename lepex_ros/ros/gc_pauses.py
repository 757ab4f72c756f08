"""The cyclic garbage collector in a 1 kHz process: freeze the start-up heap, count the pauses.

A node process holds ~83,000 GC-tracked objects once rclpy, numpy and scipy are imported and the
node is built; a full (generation 2) collection walks them all: measured 20-44 ms here, i.e. tens
of missed samples whenever Python decides to run one. Nothing built at start-up is garbage, so
every process calls :func:`freeze_heap` once its node is constructed (the "allocate before the
real-time phase" rule of ros2/demos pendulum_control): ``gc.freeze()`` moves those objects to a
permanent generation that no collection visits, and later full collections walk only what was
allocated since (measured: 0.003 ms). :class:`GcMonitor` times every collection (``gc.callbacks``,
no cost between collections) for the node's diagnostics: ``gc_pause_max_ms`` and the collection
counts show whether the collector still costs samples.

``gc.get_freeze_count()`` is not free: CPython 3.11 walks the permanent generation's list to count it
while holding the GIL (0.6 ms idle, 6-7 ms in a loaded loop process: measured), so the count is taken
once at :func:`freeze_heap` and the 1 Hz diagnostics report that (nothing freezes objects later).
"""
from __future__ import annotations

import gc
import time


class GcMonitor:
    """Counts collections per generation and keeps the longest pause (ms) since :meth:`window_max_ms`."""

    def __init__(self):
        self.collections = [0, 0, 0]
        self.pause_max_ms = 0.0          # over the process's life
        self._window_max_ms = 0.0        # since the last window_max_ms()
        self._t0 = 0.0
        self.frozen = 0                  # gc.get_freeze_count() at the last freeze_heap (module docstring)

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        ms = (time.perf_counter() - self._t0) * 1e3
        self.collections[min(int(info.get("generation", 0)), 2)] += 1
        if ms > self.pause_max_ms:
            self.pause_max_ms = ms
        if ms > self._window_max_ms:
            self._window_max_ms = ms

    def window_max_ms(self) -> float:
        """The longest pause since the previous call (the diagnostics period), then reset."""
        ms, self._window_max_ms = self._window_max_ms, 0.0
        return ms

    def values(self) -> dict[str, str]:
        """Diagnostics values: frozen objects, collections per generation, longest pauses."""
        return {"gc_frozen_objects": str(self.frozen),
                "gc_collections": "/".join(str(n) for n in self.collections),
                "gc_pause_max_ms": f"{self.pause_max_ms:.3f}",
                "gc_pause_window_max_ms": f"{self.window_max_ms():.3f}"}


_MONITOR: GcMonitor | None = None


def monitor() -> GcMonitor | None:
    """The process's monitor once :func:`freeze_heap` ran, else None."""
    return _MONITOR


def freeze_heap() -> int:
    """Collect once, freeze what survives, start the pause monitor (idempotent); return the frozen count."""
    global _MONITOR
    gc.collect()
    gc.freeze()
    if _MONITOR is None:
        _MONITOR = GcMonitor()
        gc.callbacks.append(_MONITOR)
    _MONITOR.frozen = gc.get_freeze_count()
    return _MONITOR.frozen
