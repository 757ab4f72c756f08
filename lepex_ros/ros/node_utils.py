"""Shared helpers of the lepex nodes: the contract's topics and QoS, the main loop, diagnostics.

- Topic names and QoS profiles exactly as docs/ros_interfaces.md states them (:data:`TOPIC_QOS`).
- :func:`run_node`: ``rclpy.init``, build the node, spin it on a ``SingleThreadedExecutor`` (so
  subscription, timer and parameter-service callbacks never run concurrently and a callback may
  swap the core objects), stop cleanly on SIGINT/SIGTERM.
- :func:`declare_checked_parameter`: a node-specific string parameter whose value is parsed by a
  function that raises ``ValueError``; invalid start-up values raise :class:`ParameterError`,
  invalid ``set_parameters`` values are refused with the parser's message.
- :class:`DiagnosticsPublisher`: one ``DiagnosticStatus`` per node on /diagnostics at 1 Hz from a
  callback returning ``(level, message, {key: value})``.
- :class:`TimingStats`: per-sample compute time, overall and per diagnostics window.
"""
from __future__ import annotations

import importlib
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any, Callable, Mapping

import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from lepex_ros.core.params import ParameterError
from lepex_ros.core.scenarios import SCENARIOS, Scenario, get_scenario

from .conversions import stamp_to_ns

__all__ = [
    "MEASUREMENT_TOPIC", "SIM_TRUTH_TOPIC", "ESTIMATE_TOPIC", "REFERENCE_TOPIC", "COMMAND_TOPIC",
    "CLOCK_TOPIC", "DIAGNOSTICS_TOPIC", "LOOP_QOS", "COMMAND_QOS", "CLOCK_QOS", "DIAGNOSTICS_QOS",
    "TOPIC_QOS", "OK", "WARN", "ERROR", "STALE", "run_node", "declare_checked_parameter",
    "declare_scenario", "stamp_sample", "DiagnosticsPublisher", "TimingStats",
]

# ------------------------------------------------------------------ topics and QoS (the contract)
from ..interfaces import (CLOCK_TOPIC, COMMAND_TOPIC, DIAGNOSTICS_TOPIC, ESTIMATE_TOPIC,  # noqa: F401 (re-exported)
                          MEASUREMENT_TOPIC, REFERENCE_TOPIC, SIM_TRUTH_TOPIC)


def _reliable(depth: int) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


LOOP_QOS = _reliable(10)          # measurement, sim_truth, estimate, reference: every sample counts
COMMAND_QOS = _reliable(1)        # an old command is never worth applying
CLOCK_QOS = _reliable(1)
DIAGNOSTICS_QOS = _reliable(10)

TOPIC_QOS: dict[str, QoSProfile] = {
    MEASUREMENT_TOPIC: LOOP_QOS,
    SIM_TRUTH_TOPIC: LOOP_QOS,
    ESTIMATE_TOPIC: LOOP_QOS,
    REFERENCE_TOPIC: LOOP_QOS,
    COMMAND_TOPIC: COMMAND_QOS,
    CLOCK_TOPIC: CLOCK_QOS,
    DIAGNOSTICS_TOPIC: DIAGNOSTICS_QOS,
}

# DiagnosticStatus levels (the message constants are 1-byte ``bytes``; these are ints)
OK, WARN, ERROR, STALE = 0, 1, 2, 3


def stamp_sample(stamp: Time, period_s: float) -> tuple[int, int, float]:
    """``(stamp ns, sample index, time s)`` of a per-sample message: time = stamp seconds, k = round(t / T)."""
    ns = stamp_to_ns(stamp)
    time_s = ns / 1e9
    return ns, round(time_s / period_s), time_s


# ------------------------------------------------------------------ main loop
def message_class(type_name: str):
    """The installed Python class of ``pkg/msg/Type`` (``pkg/Type`` also accepted).

    Raises ImportError saying why when the name is malformed or the type is not installed.
    """
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ImportError(f"{type_name!r} is not a ROS message type name (pkg/msg/Type)")
    pkg, ns, name = parts
    try:
        module = importlib.import_module(f"{pkg}.{ns}")
    except Exception as exc:   # noqa: BLE001 - ImportError, or a broken package's own error
        raise ImportError(f"message type {type_name} is not installed: cannot import {pkg}.{ns} "
                          f"({type(exc).__name__}: {exc})") from None
    cls = getattr(module, name, None)
    if cls is None or not hasattr(cls, "_TYPE_SUPPORT"):
        raise ImportError(f"message type {type_name} is not installed: {pkg}.{ns} has no message class {name}")
    return cls


def make_executor(context=None, prefer: str = "events"):
    """The executor every lepex process spins: rclpy's EventsExecutor unless ``LEPEX_EXECUTOR=single``.

    Measured here (docs/BENCHMARKS.md): lockstep sample-to-command latency p50 0.51 ms with it,
    1.78 ms with the SingleThreadedExecutor. It does not stop on signals by itself, so every main
    loop spins with a timeout and watches its own stop flag.
    """
    kw = {} if context is None else {"context": context}
    if os.environ.get("LEPEX_EXECUTOR", prefer) == "events":
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(**kw)
    return SingleThreadedExecutor(**kw)


def run_node(node_factory: Callable[[], Node], args: list[str] | None = None) -> int:
    """Run one node until SIGINT/SIGTERM; the body of every node's ``main()``.

    ``rclpy.init(args)`` (``None``: ``sys.argv``, so ``--ros-args`` work) without rclpy's signal
    handlers, ``node_factory()``, then spin (:func:`make_executor`) with a 0.1 s timeout until a
    signal sets the stop flag; the node is destroyed and rclpy shut down in every case.

    Returns the process exit code: 0 after a signal, 2 when the node refused its start-up
    parameters (the :class:`ParameterError` message is logged, no traceback).
    """
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda signum, frame: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    name = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "lepex_node"
    node = executor = None
    code = 0
    try:
        node = node_factory()
        executor = make_executor()
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except ParameterError as exc:
        rclpy.logging.get_logger(name).fatal(f"refusing to start: {exc}")
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for s, h in previous.items():
            signal.signal(s, h)
    return code


# ------------------------------------------------------------------ node-specific parameters
def declare_checked_parameter(node: Node, name: str, default: str, description: str,
                              parse: Callable[[str], Any], on_change: Callable[[Any], None] | None = None,
                              allowed: str = "") -> Any:
    """Declare string parameter ``name``, validated by ``parse`` (raises ValueError); returns ``parse(value)``.

    The start-up value (default or ``--ros-args`` override) is parsed here; a bad one raises
    :class:`ParameterError`. Later ``set_parameters`` calls are refused with the parser's
    message as the reason (rclpy keeps the old value); accepted ones call
    ``on_change(parse(new_value))`` once rclpy has stored the value.
    """
    source = f"{node.get_fully_qualified_name()} (start-up parameters)"
    descriptor = ParameterDescriptor(name=name, type=ParameterType.PARAMETER_STRING, description=description,
                                     additional_constraints=allowed)
    try:
        value = node.declare_parameter(name, default, descriptor).value
    except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
        raise ParameterError(source, name, "<parameter override>", allowed or "a string", f"refused ({exc})") from None
    try:
        parsed = parse(value)
    except (ValueError, TypeError) as exc:
        problem = str(exc)
        raise ParameterError(source, name, value, "as listed above" if allowed and allowed in problem
                             else allowed or description, problem) from None

    def on_set(params) -> SetParametersResult:
        for p in params:
            if p.name == name:
                try:
                    parse(p.value)
                except (ValueError, TypeError) as exc:
                    return SetParametersResult(successful=False, reason=f"{name}: {exc}")
        return SetParametersResult(successful=True)

    def post_set(params) -> None:
        if on_change is None:
            return
        for p in params:
            if p.name == name:
                on_change(parse(p.value))

    node.add_on_set_parameters_callback(on_set)
    node.add_post_set_parameters_callback(post_set)
    return parsed


def declare_scenario(node: Node, on_change: Callable[[Scenario], None] | None = None) -> Scenario:
    """The ``scenario`` parameter (default ``paper``): whose MODEL the observer/controller use."""
    return declare_checked_parameter(
        node, "scenario", "paper",
        "scenario whose model (truth plant parameters with the scenario's model errors) the core uses; "
        "a change rebuilds the core", get_scenario, on_change, allowed="one of " + ", ".join(SCENARIOS))


# ------------------------------------------------------------------ diagnostics
def _level(level: int | bytes) -> bytes:
    return level if isinstance(level, bytes) else bytes((int(level),))


class DiagnosticsPublisher:
    """Publishes the node's status on /diagnostics every ``period_s`` (default 1 Hz).

    Pull: ``update()`` is called from the timer and returns ``(level, message, values)``. Push:
    without ``update``, the last :meth:`set` is published. ``level`` is one of :data:`OK`,
    :data:`WARN`, :data:`ERROR`, :data:`STALE` (or the message's byte constants), ``values`` a
    mapping whose keys and values are published as strings (``str()``), in order. The status is
    named after the node (``name``) unless given.
    """

    def __init__(self, node: Node, update: Callable[[], tuple[int | bytes, str, Mapping[str, Any]]] | None = None,
                 period_s: float = 1.0, name: str | None = None, hardware_id: str = "lepex"):
        self._node = node
        self._update = update
        self._state: tuple[int | bytes, str, Mapping[str, Any]] = (STALE, "no status yet", {})
        self._pub = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        self._status = DiagnosticStatus(name=name or node.get_name(), hardware_id=hardware_id)
        self._msg = DiagnosticArray()
        self._timer = node.create_timer(period_s, self.publish)

    def set(self, level: int | bytes, message: str, values: Mapping[str, Any]) -> None:
        """The status the next period publishes (push style, without ``update``)."""
        self._state = (level, message, values)

    def publish(self) -> None:
        """Publish now (the timer calls this every period)."""
        level, message, values = self._update() if self._update is not None else self._state
        status = self._status
        status.level = _level(level)
        status.message = message
        status.values = [KeyValue(key=str(k), value=str(v)) for k, v in values.items()]
        self._msg.header.stamp = self._node.get_clock().now().to_msg()
        self._msg.status = [status]
        self._pub.publish(self._msg)


class TimingStats:
    """Count, mean and max of a per-sample duration, overall and since the last :meth:`report`."""

    __slots__ = ("count", "max_s", "_sum_s", "_w_count", "_w_sum_s", "_w_max_s")

    def __init__(self) -> None:
        self.count, self.max_s, self._sum_s = 0, 0.0, 0.0
        self._w_count, self._w_sum_s, self._w_max_s = 0, 0.0, 0.0

    def add(self, dt_s: float) -> None:
        self.count += 1
        self._sum_s += dt_s
        self._w_count += 1
        self._w_sum_s += dt_s
        if dt_s > self._w_max_s:
            self._w_max_s = dt_s
            if dt_s > self.max_s:
                self.max_s = dt_s

    def report(self, prefix: str = "compute") -> dict[str, str]:
        """Values in microseconds (``<prefix>_mean_us`` etc.) and start a new window."""
        def us(x: float) -> str:
            return f"{x * 1e6:.1f}"
        out = {
            f"{prefix}_window_samples": str(self._w_count),
            f"{prefix}_window_mean_us": us(self._w_sum_s / self._w_count) if self._w_count else "nan",
            f"{prefix}_window_max_us": us(self._w_max_s),
            f"{prefix}_mean_us": us(self._sum_s / self.count) if self.count else "nan",
            f"{prefix}_max_us": us(self.max_s),
        }
        self._w_count, self._w_sum_s, self._w_max_s = 0, 0.0, 0.0
        return out
