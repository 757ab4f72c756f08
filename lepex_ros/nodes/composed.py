"""``lepex_stack``: driver, observer, reference and controller in one process, one executor.

The same node classes as the separate executables (same names, so the same parameter-file sections
apply); only the process boundary goes. Why: on a 2-core machine four Python processes each pay an
executor, a GIL and context switches per message, and the realtime loop queues (docs/BENCHMARKS.md).
The recorder stays its own process so a crash of the loop cannot take the bag with it.
"""
from __future__ import annotations

import sys

import rclpy
from rclpy.signals import SignalHandlerOptions

from ..core.params import ParameterError
from .force_controller import ForceControllerNode
from .force_reference import ForceReferenceNode
from ..ros.spin import spin_with_driver
from .hydraulic_driver import GIL_SWITCH_INTERVAL_S, HydraulicDriver
from .rbf_observer import RbfObserverNode


def main(args=None) -> int:
    """Run the composed loop until SIGINT/SIGTERM (ros.spin.spin_with_driver)."""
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
    return spin_with_driver(driver, nodes, executor_kind="events")


if __name__ == "__main__":
    sys.exit(main())
