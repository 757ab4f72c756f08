"""``foxglove_bridge``: the loop topics, live, in the Foxglove app (issue 14, item 4).

Serves the chosen topics over the Foxglove WebSocket protocol with the ``foxglove-sdk`` server
(0.30: WebSocket subprotocol ``foxglove.sdk.v1``, the successor of ``foxglove.websocket.v1``, which
this server no longer accepts on its own: "Missing expected sec-websocket-protocol header"; the
frames are the same, e.g. MessageData = opcode 1, subscription id u32, log time u64, payload): one channel per topic, message encoding ``cdr``, schema encoding
``ros2msg`` with the full concatenated .msg definition (:func:`lepex_ros.bag.writer.message_definition`,
the text the bag writer puts into the MCAP schemas, so a live view and a recorded bag look the same
to Foxglove). Every subscription is ``raw=True``: the CDR bytes from the middleware are forwarded
unchanged, never deserialised. How to connect, the layout (``config/foxglove_layout.json``):
docs/foxglove.md.

Parameters:

* ``port`` (8765; 0: any free port, the one taken is logged and in diagnostics ``url``), ``host``
  (``127.0.0.1``; ``0.0.0.0`` serves every interface): where the server listens. Read at start-up.
* ``display_rate_hz`` (100, 0..1000; 0 = every message): the per-sample topics (measurement,
  sim_truth, estimate, valve_command, /clock) are decimated in **message time**: a message is
  forwarded when its header stamp is at least ``1 / display_rate_hz`` after the last one forwarded
  on that topic (a stamp that goes back, e.g. a restarted driver, is forwarded and restarts the
  count), so a 1 kHz topic gives 100 messages per second of stamps whatever the wall-clock timing.
  /diagnostics and the reference previews are always forwarded. Changeable at run time.
* ``topics`` (default: the recorded topics, ``lepex_ros.interfaces.RECORDED_TOPICS``): any of
  :data:`BRIDGE_TOPIC_TYPES` (those and /clock). Read at start-up. Names resolve as the node's
  (relative ones in its namespace, remaps applied): in a namespaced stack (``lepex run --namespace
  left``) the bridge serves ``/left/lepex/...`` and ``/left/clock``, and the Foxglove channels carry
  those fully qualified names. A contract topic of another namespace (``/right/lepex/measurement``)
  may be named too: one bridge can serve both ankles.
* ``log_time`` (``stamp`` | ``receive``, default ``stamp``): the Foxglove log time of a message is
  its header stamp (/clock: its time; a zero stamp: the receive time), or always the wall-clock
  receive time. Lockstep stamps are sim time (k T from 0) while /diagnostics carries wall-clock
  stamps; ``receive`` puts both on one time line there.
* ``rt_priority``, ``cpu_affinity``, ``nice`` (:mod:`lepex_ros.ros.scheduling`): normal
  scheduling at **nice 19** by default, whatever the stack's mode: a display may lag, the loop must
  not feel it.

QoS: the decimated topics are read best effort, keep last 10 (``display_rate_hz`` 0 at start-up:
reliable, keep last 100): a viewer at nice 19 that falls behind is never
repaired from the loop writers' histories (what a reliable reader costs the publishing loop node),
it simply sees the next samples, as force_reference's stamp reader. The previews and /diagnostics
use the contract's reader profiles (reliable).

/diagnostics (1 Hz): ``url``, ``client_subscriptions``, ``display_rate_hz``, and per topic
``received_<topic>`` / ``forwarded_<topic>`` (forwarded: logged to a subscribed client).

The module also has :class:`FoxgloveViewer`, a small WebSocket client (``websockets``) that
subscribes to every advertised channel and counts what it receives: what ``lepex bench --foxglove``
runs beside the stack so the bridge really serves.
"""
from __future__ import annotations

import json
import struct
import threading
import time
from dataclasses import dataclass

import foxglove
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..core.params import ParameterError, Spec
from ..interfaces import (CLOCK_TOPIC, COMMAND_TOPIC, ESTIMATE_TOPIC, LOOP_TOPIC_TYPES, MEASUREMENT_TOPIC,
                          RECORDED_TOPICS, SIM_TRUTH_TOPIC, contract_topic, qualify)
from ..bag.writer import message_definition
from ..ros.node_utils import (OK, DiagnosticsPublisher, declare_checked_parameter, declare_node_parameters,
                              message_class, node_spec, reader_qos, run_node)

NODE_NAME = "foxglove_bridge"
DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
DEFAULT_DISPLAY_RATE_HZ = 100.0
MAX_DISPLAY_RATE_HZ = 1000.0
SUBPROTOCOL = "foxglove.sdk.v1"          # what foxglove-sdk 0.30 negotiates (not foxglove.websocket.v1)
BRIDGE_TOPIC_TYPES = {**RECORDED_TOPICS, CLOCK_TOPIC: "rosgraph_msgs/msg/Clock"}
DEFAULT_TOPICS = list(RECORDED_TOPICS)
# one message per driver sample: decimated to display_rate_hz (the previews and diagnostics are not)
PER_SAMPLE_TOPICS = frozenset({MEASUREMENT_TOPIC, SIM_TRUTH_TOPIC, ESTIMATE_TOPIC, COMMAND_TOPIC, CLOCK_TOPIC})
LOG_TIMES = ("stamp", "receive")
# every type above starts with a builtin_interfaces/Time (header.stamp; Clock.clock) right after
# the 4-byte CDR encapsulation header
_STAMP = struct.Struct("<iI")
DISPLAY_READER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.BEST_EFFORT,
                                durability=DurabilityPolicy.VOLATILE)
# display_rate_hz 0 (every message): reliable and deep enough for a 100 ms backlog at 1 kHz (the
# contract's command reader keeps only the last 1)
EVERY_READER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)

PORT_SPEC = Spec("port", int, DEFAULT_PORT, "", 0, 65535, False, None,
                 "TCP port of the Foxglove WebSocket server (0: any free port, see diagnostics url)", "", False, False)
RATE_SPEC = node_spec("display_rate_hz", DEFAULT_DISPLAY_RATE_HZ, "Hz", 0.0, MAX_DISPLAY_RATE_HZ,
                      "the per-sample topics are forwarded at most this often in message time (header stamps); "
                      "0: every message. Diagnostics and reference previews are always forwarded")


def stamp_ns(data) -> int:
    """The stamp (ns) at the head of a serialized message of :data:`BRIDGE_TOPIC_TYPES`; 0 if too short."""
    if len(data) < 12:
        return 0
    sec, nsec = _STAMP.unpack_from(data, 4)
    return sec * 1_000_000_000 + nsec


class Decimator:
    """Forward a message when its stamp is >= ``period_ns`` after the last forwarded one (0: all).

    A stamp earlier than the last forwarded one (a new run, a replay started over) is forwarded and
    becomes the new reference. ROS-free, stepped by hand in the tests."""

    __slots__ = ("period_ns", "last_ns")

    def __init__(self, rate_hz: float):
        self.last_ns: int | None = None
        self.period_ns = 0
        self.set_rate(rate_hz)

    def set_rate(self, rate_hz: float) -> None:
        self.period_ns = int(round(1e9 / rate_hz)) if rate_hz > 0 else 0

    def __call__(self, ns: int) -> bool:
        last = self.last_ns
        if self.period_ns and last is not None and 0 <= ns - last < self.period_ns:
            return False
        self.last_ns = ns
        return True


def served_contract(name: str, resolve=qualify) -> str | None:
    """The :data:`BRIDGE_TOPIC_TYPES` key of a resolved topic name: the node's own names (its clock is
    ``/left/clock`` under the stack's remap), or a loop topic of any namespace; None otherwise."""
    own = {resolve(c): c for c in BRIDGE_TOPIC_TYPES}
    return own.get(name) or (contract_topic(name) if contract_topic(name) in LOOP_TOPIC_TYPES else None)


def parse_topics(topics, resolve=qualify) -> list[str]:
    """The ``topics`` parameter, each resolved (``resolve``: the node's ``resolve_topic_name``; default:
    the default namespace): contract topics, no duplicates, at least one (ValueError names the bad one
    and the allowed names as resolved)."""
    given = [t.strip() for t in topics if t.strip()]
    if not given:
        raise ValueError("topics is empty: nothing to serve")
    out, unknown = [], []
    for t in given:
        try:
            name = resolve(t)
        except Exception:   # noqa: BLE001 - rclpy's RCLError / ValueError for an invalid name
            name = None
        if name is None or served_contract(name, resolve) is None:
            unknown.append(t)
        elif name not in out:
            out.append(name)
    if unknown:
        raise ValueError(f"topics {unknown}: not served by foxglove_bridge (allowed: "
                         f"{', '.join(resolve(t) for t in BRIDGE_TOPIC_TYPES)})")
    return out


def parse_host(text: str) -> str:
    text = str(text).strip()
    if not text or any(c.isspace() for c in text):
        raise ValueError(f"host {text!r}: an interface address or name, e.g. 127.0.0.1 or 0.0.0.0")
    return text


def parse_log_time(text: str) -> str:
    if text not in LOG_TIMES:
        raise ValueError(f"log_time {text!r}: one of {', '.join(LOG_TIMES)}")
    return text


@dataclass
class _Served:
    topic: str
    type_name: str
    channel: foxglove.Channel
    decimator: Decimator | None       # None: every message (previews, diagnostics)
    received: int = 0
    forwarded: int = 0


class _Listener:
    """foxglove ServerListener: counts the client subscriptions (called from the server's thread)."""

    def __init__(self):
        self._lock = threading.Lock()
        self.subscriptions = 0

    def on_subscribe(self, client, channel) -> None:
        with self._lock:
            self.subscriptions += 1

    def on_unsubscribe(self, client, channel) -> None:
        with self._lock:
            self.subscriptions -= 1


class FoxgloveBridge(Node):
    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self._server = None
        source = f"{self.get_fully_qualified_name()} (start-up parameters)"
        values = declare_node_parameters(self, (PORT_SPEC, RATE_SPEC), on_change=self._on_change)
        self.port = int(values["port"])
        self.display_rate_hz = float(values["display_rate_hz"])
        self.host = declare_checked_parameter(self, "host", DEFAULT_HOST, "interface the server listens on "
                                              "(127.0.0.1: this machine only; 0.0.0.0: every interface)", parse_host)
        self.log_time = declare_checked_parameter(self, "log_time", "stamp", "Foxglove log time: the header stamp "
                                                  "or the receive time", parse_log_time,
                                                  on_change=lambda v: setattr(self, "log_time", v),
                                                  allowed="one of " + ", ".join(LOG_TIMES))
        try:
            topics = self.declare_parameter("topics", DEFAULT_TOPICS, ParameterDescriptor(
                type=ParameterType.PARAMETER_STRING_ARRAY, read_only=True,
                description="topics to serve, of: " + ", ".join(BRIDGE_TOPIC_TYPES))).value
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            raise ParameterError(source, "topics", "<parameter override>", "a list of topic names", str(exc)) from None
        try:
            self.topics = parse_topics(topics, self.resolve_topic_name)
        except ValueError as exc:
            raise ParameterError(source, "topics", list(topics), ", ".join(map(self.resolve_topic_name,
                                                                               BRIDGE_TOPIC_TYPES)), str(exc)) from None

        self._ctx = foxglove.Context()
        self._listener = _Listener()
        self._served: dict[str, _Served] = {}
        every_message = self.display_rate_hz == 0
        for topic in self.topics:          # fully qualified (the channel's name too)
            contract = served_contract(topic, self.resolve_topic_name)
            type_name = BRIDGE_TOPIC_TYPES[contract]
            schema = foxglove.Schema(name=type_name, encoding="ros2msg", data=message_definition(type_name).encode())
            channel = foxglove.Channel(topic, schema=schema, message_encoding="cdr", context=self._ctx)
            per_sample = contract in PER_SAMPLE_TOPICS
            entry = _Served(topic, type_name, channel, Decimator(self.display_rate_hz) if per_sample else None)
            self._served[topic] = entry
            qos = (EVERY_READER_QOS if every_message else DISPLAY_READER_QOS) if per_sample else reader_qos(contract)
            self.create_subscription(message_class(type_name), topic, self._callback(entry), qos, raw=True)
        try:
            self._server = foxglove.start_server(name="lepex foxglove_bridge", host=self.host, port=self.port,
                                                 context=self._ctx, server_listener=self._listener)
        except Exception as exc:   # noqa: BLE001 - the SDK's own error type (address in use, bad host)
            raise ParameterError(source, "port", f"{self.host}:{self.port}", "a free TCP port on an address of "
                                 "this machine", f"the server cannot listen there ({exc})") from None
        self.url = f"ws://{self.host}:{self._server.port}"
        self.diagnostics = DiagnosticsPublisher(self, self._status)
        self.get_logger().info(f"serving {len(self.topics)} topic(s) on {self.url} ({SUBPROTOCOL}), per-sample topics "
                               + (f"at {self.display_rate_hz:g} Hz of message time" if self.display_rate_hz
                                  else "every message") + f": {', '.join(self.topics)}")

    def _on_change(self, changed: dict) -> None:
        if "display_rate_hz" in changed:
            self.display_rate_hz = float(changed["display_rate_hz"])
            for entry in self._served.values():
                if entry.decimator is not None:
                    entry.decimator.set_rate(self.display_rate_hz)

    def _callback(self, entry: _Served):
        channel, decimate = entry.channel, entry.decimator

        def forward(data: bytes) -> None:
            entry.received += 1
            ns = stamp_ns(data)
            if decimate is not None and not decimate(ns):
                return
            if not channel.has_sinks():
                return
            channel.log(data, log_time=ns if ns > 0 and self.log_time == "stamp" else time.time_ns())
            entry.forwarded += 1
        return forward

    def _status(self):
        values = {"url": self.url, "client_subscriptions": self._listener.subscriptions,
                  "display_rate_hz": f"{self.display_rate_hz:g}", "log_time": self.log_time}
        for e in self._served.values():
            values[f"received_{e.topic}"] = e.received
            values[f"forwarded_{e.topic}"] = e.forwarded
        if self._listener.subscriptions:
            return OK, f"serving {self.url}, {self._listener.subscriptions} client subscription(s)", values
        return OK, f"serving {self.url}, no client subscribed", values

    def destroy_node(self):
        if self._server is not None:
            self._server.stop()
            self._server = None
        return super().destroy_node()


# ------------------------------------------------------------------ a client (bench, checks)
class FoxgloveViewer:
    """A Foxglove WebSocket client in a thread: subscribes to every channel the server advertises
    (also ones advertised later) and counts the MessageData frames (opcode 1) per topic.

    ``stop()`` closes it. Used by ``lepex bench --foxglove`` so the bridge really serves."""

    def __init__(self, url: str, connect_timeout_s: float = 20.0):
        self.url = url
        self.counts: dict[str, int] = {}
        self.bytes = 0
        self.channels: dict[int, dict] = {}
        self.error: str | None = None
        self._sub_topic: dict[int, str] = {}
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(connect_timeout_s,), name="lepex_foxglove_viewer",
                                        daemon=True)
        self._thread.start()
        self._connected.wait(connect_timeout_s + 10.0)
        if self.error is not None:
            self.stop()
            raise RuntimeError(self.error)

    def _run(self, timeout_s: float) -> None:
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect

        deadline = time.monotonic() + timeout_s
        while True:
            try:
                cm = connect(self.url, subprotocols=[SUBPROTOCOL], proxy=None, compression=None, open_timeout=5,
                             max_size=None, max_queue=None, ping_interval=None)
                break
            except OSError as exc:
                if time.monotonic() > deadline or self._stop.is_set():
                    self.error = f"no Foxglove server at {self.url} within {timeout_s:g} s ({exc})"
                    self._connected.set()
                    return
                time.sleep(0.2)
        next_id = 1
        try:
            with cm as ws:
                self._connected.set()
                while not self._stop.is_set():
                    try:
                        frame = ws.recv(timeout=0.5)
                    except TimeoutError:
                        continue
                    if isinstance(frame, bytes):
                        if frame[:1] == b"\x01" and len(frame) >= 13:
                            sub_id = int.from_bytes(frame[1:5], "little")
                            topic = self._sub_topic.get(sub_id, str(sub_id))
                            self.counts[topic] = self.counts.get(topic, 0) + 1
                            self.bytes += len(frame) - 13
                        continue
                    msg = json.loads(frame)
                    if msg.get("op") == "advertise":
                        subs = []
                        for ch in msg["channels"]:
                            self.channels[ch["id"]] = ch
                            self._sub_topic[next_id] = ch["topic"]
                            subs.append({"id": next_id, "channelId": ch["id"]})
                            next_id += 1
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        except ConnectionClosed as exc:
            if not self._stop.is_set():
                self.error = f"connection closed: {exc}"
        except Exception as exc:   # noqa: BLE001 - reported, never raised from the thread
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self._connected.set()

    def stop(self) -> dict:
        """Close; returns ``{"url", "channels", "messages", "bytes", "error"}``."""
        self._stop.set()
        self._thread.join(5.0)
        return {"url": self.url, "channels": sorted(ch["topic"] for ch in self.channels.values()),
                "messages": dict(sorted(self.counts.items())), "bytes": self.bytes, "error": self.error}


def main(args=None) -> int:
    return run_node(FoxgloveBridge, args)


if __name__ == "__main__":
    raise SystemExit(main())
