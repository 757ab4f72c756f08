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
- Input fault handling shared by the loop nodes (docs: the node docstrings):
  :func:`declare_node_parameters` (numeric/bool node parameters described by a
  :class:`~lepex_ros.core.params.Spec`, validated like the schema), :data:`INPUT_CHECK_SPECS` and
  :func:`input_bounds` (plausibility bounds of the inputs), :class:`StampGate` (stamps from the
  past or the future), :class:`RejectStats` (per-reason counters, the consecutive-reject streak).
"""
from __future__ import annotations

import importlib
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy_impl
RCLError = _rclpy_impl.RCLError

from lepex_ros.core import checks as _checks
from lepex_ros.core.params import ParameterError, Spec, check_spec_value
from lepex_ros.core.scenarios import SCENARIOS, Scenario, get_scenario

from .conversions import BadMessage, InputBounds, stamp_to_ns  # noqa: F401 (BadMessage, InputBounds re-exported)
from .params import descriptor
from .gc_pauses import freeze_heap, monitor as gc_monitor
from .scheduling import declare_scheduling

__all__ = [
    "MEASUREMENT_TOPIC", "SIM_TRUTH_TOPIC", "ESTIMATE_TOPIC", "REFERENCE_TOPIC", "COMMAND_TOPIC",
    "CLOCK_TOPIC", "DIAGNOSTICS_TOPIC", "LOOP_QOS", "COMMAND_QOS", "CLOCK_QOS", "DIAGNOSTICS_QOS",
    "TOPIC_QOS", "OK", "WARN", "ERROR", "STALE", "run_node", "declare_checked_parameter",
    "declare_scenario", "stamp_sample", "DiagnosticsPublisher", "TimingStats",
    "node_spec", "declare_node_parameters", "INPUT_CHECK_SPECS", "MAX_REJECTS_SPEC", "KEEP_WEIGHTS_SPEC",
    "STAMP_CHECK_SPECS", "PLAUSIBILITY_SPECS", "input_bounds", "stamp_gate", "StampGate", "RejectStats",
]

# ------------------------------------------------------------------ topics and QoS (the contract)
from ..interfaces import (CLOCK_TOPIC, COMMAND_TOPIC, DIAGNOSTICS_TOPIC, ESTIMATE_TOPIC,  # noqa: F401 (re-exported)
                          MEASUREMENT_TOPIC, REFERENCE_TOPIC, SIM_TRUTH_TOPIC, contract_topic, status_prefix)


def _reliable(depth: int) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


# Readers (and the contract of docs/ros_interfaces.md): shallow, so a lagging loop node is handed
# the newest samples, never a backlog of stale ones.
LOOP_QOS = _reliable(10)          # readers of measurement, sim_truth, estimate, reference
COMMAND_QOS = _reliable(1)        # the command reader: an old command is never worth applying
CLOCK_QOS = _reliable(1)
DIAGNOSTICS_QOS = _reliable(10)   # 1 Hz: 10 s of history, readers and writers alike

# Writers of the 1 kHz topics: deep. Fast DDS (2.14, DataWriterHistory::prepare_change) makes room
# in a full KEEP_LAST writer history by dropping its *oldest* sample whether or not every reliable
# reader has acknowledged it, so a writer's depth, not the reader's, is what bounds the stall a
# reliable reader (the recorder at nice 19) can lag and still get every sample repaired: depth 10
# bridges 10 ms at 1 kHz, depth 1000 bridges 1 s (the VM stalls seen here last 3-33 ms). The
# history does not slow a reader down (each reader keeps its own shallow depth above); it costs
# memory, filled once in the first second (about 1000 x the message size per writer), and repair
# traffic only when a reader has really lost samples.
WRITER_BRIDGE_S = 1.0                  # the stall a writer history bridges
WRITER_HISTORY_DEPTH = 1000            # = 1 kHz x WRITER_BRIDGE_S
LOOP_WRITER_QOS = _reliable(WRITER_HISTORY_DEPTH)      # measurement, sim_truth, estimate, reference
COMMAND_WRITER_QOS = _reliable(WRITER_HISTORY_DEPTH)   # valve_command (its reader keeps last 1)

TOPIC_QOS: dict[str, QoSProfile] = {        # reader profiles (the contract's table)
    MEASUREMENT_TOPIC: LOOP_QOS,
    SIM_TRUTH_TOPIC: LOOP_QOS,
    ESTIMATE_TOPIC: LOOP_QOS,
    REFERENCE_TOPIC: LOOP_QOS,
    COMMAND_TOPIC: COMMAND_QOS,
    CLOCK_TOPIC: CLOCK_QOS,
    DIAGNOSTICS_TOPIC: DIAGNOSTICS_QOS,
}

TOPIC_WRITER_QOS: dict[str, QoSProfile] = {  # what every publisher of the topic uses
    MEASUREMENT_TOPIC: LOOP_WRITER_QOS,
    SIM_TRUTH_TOPIC: LOOP_WRITER_QOS,
    ESTIMATE_TOPIC: LOOP_WRITER_QOS,
    REFERENCE_TOPIC: LOOP_WRITER_QOS,
    COMMAND_TOPIC: COMMAND_WRITER_QOS,
    CLOCK_TOPIC: CLOCK_QOS,                  # lockstep: the driver waits for each answer anyway
    DIAGNOSTICS_TOPIC: DIAGNOSTICS_QOS,
}


def writer_qos(topic: str, rate_hz: float | None = None) -> QoSProfile:
    """The publisher profile of a contract topic (:data:`TOPIC_WRITER_QOS`); KeyError names the topic.

    ``rate_hz``: for a loop topic published at another rate than 1 kHz (the 50 Hz reference
    preview), a history of :data:`WRITER_BRIDGE_S` at that rate (``ceil(rate_hz * 1 s)``)."""
    try:      # a contract name, relative or qualified in any namespace (interfaces.contract_topic)
        profile = TOPIC_WRITER_QOS[contract_topic(topic) or topic]
    except KeyError:
        raise KeyError(f"{topic!r} is not a lepex topic (known: {', '.join(TOPIC_WRITER_QOS)})") from None
    if rate_hz is None or profile.depth != WRITER_HISTORY_DEPTH:
        return profile
    import math
    return _reliable(max(1, math.ceil(float(rate_hz) * WRITER_BRIDGE_S)))


def reader_qos(topic: str) -> QoSProfile:
    """The subscription profile of a contract topic (:data:`TOPIC_QOS`); KeyError names the topic."""
    try:
        return TOPIC_QOS[contract_topic(topic) or topic]
    except KeyError:
        raise KeyError(f"{topic!r} is not a lepex topic (known: {', '.join(TOPIC_QOS)})") from None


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


def take_all(sub):
    """Every message ``sub`` holds now, as ``(message or bytes, info)``, oldest first: for readers that no
    executor spins and that are taken when asked (the driver's input monitors, the reference's poll)."""
    with sub.handle:
        while True:
            taken = sub.handle.take_message(sub.msg_type, sub.raw)
            if taken is None:
                return
            yield taken


SPIN_WINDOW_S = 5.0     # the longest single spin call (each call leaks a little, see spin_until_stopped)


def spin_until_stopped(executor, node: Node, stop: threading.Event, poll_s: float = 0.1) -> None:
    """Spin ``executor`` until ``stop`` is set (seen within ``poll_s``) or rclpy shuts down.

    A ``poll_s`` timer on ``node`` completes a future once ``stop`` is set; the executor spins until
    that future is done, in windows of :data:`SPIN_WINDOW_S`. Why not ``spin_once`` or short
    windows in a loop: ``spin_once`` returns after each event (~100 us per message on the
    EventsExecutor), and each ``spin_until_future_complete`` call of rclpy 7.1.6's EventsExecutor
    leaks ~24 B of Python and ~170-300 B of native memory (measured: 0.1 s windows grow an idle
    node's RSS by 107 KiB/min, 5 s windows by 8). Why a timer: a Python signal handler runs only
    when the main thread runs Python, i.e. in some callback; the timer is that callback. Spinning
    in a second thread is no way out: this EventsExecutor fires no timer there and its shutdown hangs.
    """
    from rclpy.task import Future

    done = Future()

    def check() -> None:
        if stop.is_set() and not done.done():
            done.set_result(True)

    timer = node.create_timer(poll_s, check)
    try:
        while not done.done() and not stop.is_set() and rclpy.ok():
            executor.spin_until_future_complete(done, timeout_sec=SPIN_WINDOW_S)
    finally:
        node.destroy_timer(timer)


def component_log(node: Node) -> Callable[[str, str], None]:
    """The ``log(level, text)`` a ROS-free component reports its events to, on ``node``'s logger
    (``level``: ``"error"``, ``"warning"``, else info). One call site per severity: rclpy refuses a
    second severity from one line."""
    def log(level: str, text: str) -> None:
        logger = node.get_logger()
        if level == "error":
            logger.error(text)
        elif level == "warning":
            logger.warning(text)
        else:
            logger.info(text)
    return log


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
    name = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "lepex_node"
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except RCLError as exc:                 # e.g. a params file rcl cannot parse (names file and line)
        print(f"{name}: refusing to start: {exc}", file=sys.stderr)
        for s, h in previous.items():
            signal.signal(s, h)
        return 2
    node = executor = None
    code = 0
    try:
        node = node_factory()
        declare_scheduling(node)
        freeze_heap()                    # ros.gc_pauses: no full collection walks the start-up heap
        executor = make_executor()
        executor.add_node(node)
        spin_until_stopped(executor, node, stop)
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
    named after the node (``name``) unless given; name and ``hardware_id`` start with the node's
    namespace outside the default one (``left/rbf_observer``, :func:`~lepex_ros.interfaces.status_prefix`).
    ``clock``: the timer's (default the node's ROS clock; the driver's: steady).
    """

    def __init__(self, node: Node, update: Callable[[], tuple[int | bytes, str, Mapping[str, Any]]] | None = None,
                 period_s: float = 1.0, name: str | None = None, hardware_id: str = "lepex", clock=None):
        self._node = node
        self._update = update
        self._state: tuple[int | bytes, str, Mapping[str, Any]] = (STALE, "no status yet", {})
        self._pub = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        self._prefix = prefix = status_prefix(node.get_namespace())     # one /diagnostics for every stack: name the joint
        self._status = DiagnosticStatus(name=prefix + (name or node.get_name()), hardware_id=prefix + hardware_id)
        self._msg = DiagnosticArray()
        self._timer = node.create_timer(period_s, self.publish, clock=clock)

    @property
    def topic_name(self) -> str:
        return self._pub.topic_name

    def set_hardware_id(self, hardware_id: str) -> None:
        """The status's ``hardware_id`` from the next publish on (namespace prefix added)."""
        self._status.hardware_id = self._prefix + hardware_id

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
        sched = getattr(self._node, "scheduling_text", None)     # ros.scheduling: what the process got
        if sched is not None and "scheduling" not in values:
            status.values.append(KeyValue(key="scheduling", value=sched))
        gcm = gc_monitor()                                        # ros.gc_pauses: collector pauses
        if gcm is not None and "gc_pause_max_ms" not in values:
            status.values.extend(KeyValue(key=k, value=v) for k, v in gcm.values().items())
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


# ------------------------------------------------------------------ node parameters with a schema Spec
def declare_node_parameters(node: Node, specs: Sequence[Spec],
                            on_change: Callable[[dict[str, Any]], None] | None = None,
                            check: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Declare the node parameters ``specs``; returns ``{key: start-up value}``.

    Each is declared with the schema's descriptor (:func:`lepex_ros.ros.params.descriptor`: type,
    unit, closed range, constraints) and validated with :func:`check_spec_value`, so the rules are
    those of the schema keys: rclpy refuses a wrong type or a value outside the closed range,
    our on-set callback an excluded open bound and whatever ``check`` (called with the candidate
    ``{key: value}`` of all ``specs``) refuses with a ``ValueError``. An invalid start-up value
    raises :class:`ParameterError` (``run_node``: exit code 2). Accepted ``set_parameters`` call
    ``on_change({changed key: value})`` once rclpy has stored them.
    """
    source = f"{node.get_fully_qualified_name()} (start-up parameters)"
    by_key = {spec.key: spec for spec in specs}
    values: dict[str, Any] = {}
    for spec in specs:
        try:
            value = node.declare_parameter(spec.key, spec.default, descriptor(spec)).value
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            problem = "wrong type" if isinstance(exc, InvalidParameterTypeException) else "refused"
            raise ParameterError(source, spec.key, "<parameter override>", spec.allowed(),
                                 f"{problem} ({exc})") from None
        values[spec.key] = check_spec_value(spec, value, source)
    if check is not None:
        try:
            check(dict(values))
        except ValueError as exc:
            raise ParameterError(source, "/".join(by_key), values, "consistent values", str(exc)) from None

    def on_set(params) -> SetParametersResult:
        mine = {p.name: p.value for p in params if p.name in by_key}
        if not mine:
            return SetParametersResult(successful=True)
        src = f"{node.get_fully_qualified_name()} (set_parameters)"
        try:
            candidate = dict(values)
            for k, v in mine.items():
                candidate[k] = check_spec_value(by_key[k], v, src)
            if check is not None:
                check(candidate)
        except ValueError as exc:   # ParameterError is a ValueError
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def post_set(params) -> None:
        mine = {p.name: check_spec_value(by_key[p.name], p.value) for p in params if p.name in by_key}
        if not mine:
            return
        values.update(mine)
        if on_change is not None:
            on_change(dict(mine))

    node.add_on_set_parameters_callback(on_set)
    node.add_post_set_parameters_callback(post_set)
    return dict(values)


# the input-check parameters (specs), node_spec and input_bounds are ROS-free (core.checks: the offline
# re-run applies them too); re-exported here for the nodes
from lepex_ros.core.checks import (INPUT_CHECK_SPECS, KEEP_WEIGHTS_SPEC, MAX_REJECTS_SPEC,  # noqa: E402,F401
                                   PLAUSIBILITY_SPECS, STAMP_CHECK_SPECS, input_bounds, node_spec)


# StampGate, stamp_gate, RejectStats and BadMessage are ROS-free: lepex_ros.core.checks, re-exported
# here (the nodes import them from this module; ros.conversions raises the same BadMessage).
RejectStats = _checks.RejectStats
StampGate = _checks.StampGate


def stamp_gate(values: Mapping[str, Any], period_s: float, keep: "StampGate | None" = None) -> StampGate:
    """A :class:`StampGate` from the ``input_check.*`` values of :data:`STAMP_CHECK_SPECS`; with
    ``keep``, the new bounds carry that gate's stamp history (a parameter change is no restart)."""
    return _checks.stamp_gate(values, period_s, keep, cls=StampGate)
