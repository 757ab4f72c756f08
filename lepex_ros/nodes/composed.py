"""``lepex_stack``: driver, observer, reference and controller in one process, one executor.

The same node classes as the separate executables (same names, so the same parameter-file sections
apply); only the process boundary goes. Why: on a 2-core machine four Python processes each pay an
executor, a GIL and context switches per message, and the realtime loop queues (docs/BENCHMARKS.md).
The recorder stays its own process so a crash of the loop cannot take the bag with it.
"""
from __future__ import annotations

import signal
import sys
import threading

import rclpy
from rclpy.signals import SignalHandlerOptions

from ..core.params import ParameterError
from ..ros.node_utils import make_executor
from .force_controller import ForceControllerNode
from .force_reference import ForceReferenceNode
from .hydraulic_driver import GIL_SWITCH_INTERVAL_S, HydraulicDriver
from .rbf_observer import RbfObserverNode


def main(args=None) -> int:
    """Run the composed loop until SIGINT/SIGTERM; the valve goes safe before anything is torn down."""
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    nodes = []
    try:
        nodes = [RbfObserverNode(), ForceReferenceNode(), ForceControllerNode()]
        driver = HydraulicDriver()
    except ParameterError as exc:
        rclpy.logging.get_logger("lepex_stack").fatal(f"refusing to start: {exc}")
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown()
        return 2
    executor = make_executor()
    for n in (*nodes, driver):
        executor.add_node(n)
    stop = threading.Event()

    def on_signal(signum, frame):
        driver.request_stop()   # valve safe first
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    rc = 0
    try:
        if driver.get_parameter("autostart").value and not driver.autostart():
            rc = 1
            stop.set()
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    finally:
        driver.make_safe()
        if driver.lifecycle_state in ("unconfigured", "inactive", "active"):
            try:
                driver.trigger_shutdown()
            except Exception as exc:  # noqa: BLE001 - best effort; the valve is already safe
                driver.get_logger().warning(f"lifecycle shutdown transition failed: {exc!r}")
        executor.shutdown(timeout_sec=1.0)
        for n in (*nodes, driver):
            n.destroy_node()
        rclpy.try_shutdown()
        for s, h in previous.items():
            signal.signal(s, h)
    return rc


if __name__ == "__main__":
    sys.exit(main())
