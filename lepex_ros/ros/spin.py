"""Spinning the driver (and the nodes sharing its process) with the valve made safe before anything goes.

Used by ``hydraulic_driver``, ``lepex_stack`` (composed) and ``lepex_loop`` (the loop manager).
"""
from __future__ import annotations

import signal
import threading

import rclpy

from .gc_pauses import freeze_heap
from .node_utils import make_executor, spin_until_stopped

__all__ = ["spin_with_driver"]


def spin_with_driver(driver, others=(), executor_kind: str = "events",
                     before_destroy=None) -> int:
    """Spin ``driver`` (and ``others``, the composed loop) until SIGINT/SIGTERM; return the exit code.

    ``executor_kind``: rclpy's EventsExecutor (~100 us per message against the SingleThreadedExecutor's
    ~400 us, ../shared/rt_probe; ``LEPEX_EXECUTOR=single`` forces the latter).
    The valve goes safe before anything is torn down: the signal handler only asks the driver to
    stop (no lock taken in the handler), the loop ends within one 0.1 s spin, then make_safe,
    the lifecycle shutdown transition, and the nodes are destroyed. Autostart failure exits 1.
    (Not ``node_utils.run_node``: that one builds and spins a single plain node; this one owns a
    lifecycle node's autostart and its safe shutdown order.)
    """
    freeze_heap()                    # ros.gc_pauses: no full collection walks the start-up heap
    executor = make_executor(prefer=executor_kind)
    for n in (*others, driver):
        executor.add_node(n)
    stop = threading.Event()

    def on_signal(signum, frame):
        driver.request_stop()
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    rc = 0
    try:
        if driver.get_parameter("autostart").value and not driver.autostart():
            rc = 1
            stop.set()
        spin_until_stopped(executor, driver, stop)   # returns within 0.1 s of a signal
    finally:
        driver.make_safe()
        driver.get_logger().info("shutting down: valve 0 V")
        if driver.lifecycle_state in ("unconfigured", "inactive", "active"):
            try:
                driver.trigger_shutdown()
            except Exception as exc:  # noqa: BLE001 - best effort; the valve is already safe
                driver.get_logger().warning(f"lifecycle shutdown transition failed: {exc!r}")
        executor.shutdown(timeout_sec=1.0)
        if before_destroy is not None:       # e.g. the loop manager's outbox: publish what is queued first
            before_destroy()
        for n in (*others, driver):
            n.destroy_node()
        rclpy.try_shutdown()
        for s, h in previous.items():
            signal.signal(s, h)
    return rc
