"""Raw CDR codecs of the 1 kHz loop topics (``sensor_msgs/msg/JointState``, docs/ros_interfaces.md).

Why: per message, rclpy's message objects cost more CPU than the loop can spare at 1 kHz on two
cores. Measured (/work/shared/rt_probe/README.md, rclpy 7.1.6, Fast DDS): a take costs 38 µs as a
message and 4.7 µs as raw bytes; EventsExecutor take + callback 100 µs vs 43 µs; building a
JointState in Python 13.6 µs vs 1.5-3.4 µs for patching floats into a byte template. So the loop
topics travel as bytes: publishers call ``Publisher.publish(data)`` with ``data`` a ``bytes``
(rclpy routes ``bytes``, not ``bytearray``, to ``publish_raw``), subscriptions use ``raw=True``
(the callback gets ``bytes``). The type on the wire is unchanged, so bags and external tools see
ordinary JointState messages.

How: a :class:`JointStateCodec` serializes, once, a template message of its layout (``names``,
empty ``frame_id``, the arrays as long as ``names``) filled with sentinel values, and finds the
byte offsets of the stamp and of the position/velocity/effort doubles by searching for the packed
sentinels. It cross-checks them with its own walk of the CDR layout (XCDR1 little endian, the
encoding rclpy serializes), which also locates the alignment padding: Fast CDR leaves padding
uninitialised (its bytes differ between processes), so the template's padding is zeroed and
padding is never compared.

- :meth:`~JointStateCodec.encode` packs the stamp and the values into the template at the fixed
  offsets with precompiled ``struct.Struct``s and returns ``bytes(template)``: the bytes of
  ``serialize_message`` of the equivalent message, padding aside (zero here).
- :meth:`~JointStateCodec.decode`, fast path: when the length and every fixed byte (encapsulation
  header, frame_id, names, sequence lengths; neither the stamp, the values nor the padding) equal
  the template's, one ``unpack_from`` fills a preallocated *view* that duck-types JointState for
  :func:`~lepex_ros.ros.conversions.parse_measurement`, ``parse_estimate``, ``parse_command`` and
  :meth:`~lepex_ros.ros.node_utils.StampGate.check` (``.name``, ``.position``, ``.velocity``,
  ``.effort``, ``.header.stamp.sec/.nanosec``). No value is checked here: that stays in the parse
  functions. Fallback: anything else (another layout, a frame_id, other padding-independent
  differences) is deserialized by rclpy into a real JointState, so a valid message of another
  shape still parses and a wrong layout gets the parse functions' own error; bytes that cannot be
  deserialized at all raise :class:`~lepex_ros.ros.conversions.BadMessage` (reason ``layout``).

The module-level codecs :data:`MEASUREMENT`, :data:`TRUTH`, :data:`ESTIMATE` and :data:`COMMAND`
are built at import (no ``rclpy.init`` needed). A codec owns one template and one view: it is not
thread-safe. Code that encodes or decodes one layout from several threads gives each thread its
own ``JointStateCodec(names)`` (the ``encode_*`` functions take it as ``codec``).
"""
from __future__ import annotations

import struct
import time
from typing import Optional, Sequence

from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState

from ..core.loop import Estimate, Measurement
from ..interfaces import COMMAND_NAMES, ESTIMATE_NAMES, MEASUREMENT_NAMES, TRUTH_NAMES
from .conversions import LAYOUT, NAN, BadMessage, parse_command, stamp_to_ns
from .node_utils import take_all

__all__ = ["JointStateCodec", "JointStateView", "MEASUREMENT", "TRUTH", "ESTIMATE", "COMMAND",
           "encode_measurement", "encode_truth", "encode_estimate", "encode_estimate_invalid",
           "encode_command", "stamp_ns", "deserialize_joint_state", "decode_command", "take_commands"]

CDR_LE = b"\x00\x01\x00\x00"   # encapsulation header of XCDR1 little endian (what rclpy writes)
_STAMP_OFFSET = 4              # header.stamp is the first field of a JointState
_STAMP = struct.Struct("<iI")  # builtin_interfaces/Time: int32 sec, uint32 nanosec
_NS_PER_S = 1_000_000_000
_SENTINEL_SEC, _SENTINEL_NSEC = 0x11223344, 0x55667788


class _Stamp:
    __slots__ = ("sec", "nanosec")

    def __init__(self):
        self.sec = 0
        self.nanosec = 0


class _Header:
    __slots__ = ("stamp", "frame_id")

    def __init__(self):
        self.stamp = _Stamp()
        self.frame_id = ""


class JointStateView:
    """What :meth:`JointStateCodec.decode` returns on its fast path: JointState's fields, read only.

    ``name`` is the codec's names list (do not modify it), ``position``/``velocity``/``effort`` are
    tuples of floats, ``header.stamp.sec``/``.nanosec`` ints, ``header.frame_id`` ``''``. The same
    object is refilled by every decode of its codec: use it before the next decode, never keep it.
    """

    __slots__ = ("header", "name", "position", "velocity", "effort")

    def __init__(self, names: list[str]):
        self.header = _Header()
        self.name = names
        self.position = self.velocity = self.effort = ()

    def __repr__(self) -> str:
        st = self.header.stamp
        return (f"JointStateView(stamp={st.sec}.{st.nanosec:09d}, name={self.name}, position={self.position}, "
                f"velocity={self.velocity}, effort={self.effort})")


def _cdr_layout(names: Sequence[str], n_values: int) -> tuple[int, list[tuple[int, int]], list[int]]:
    """Walk JointState's XCDR1 layout (empty frame_id): ``(size, fixed, value_offsets)``.

    ``fixed`` are the ``[start, end)`` byte ranges that are neither padding, the stamp nor values;
    ``value_offsets`` the offsets of the position, velocity and effort doubles. Alignment is relative
    to the end of the 4-byte encapsulation header, doubles align to 8.
    """
    fixed: list[tuple[int, int]] = [(0, 4)]
    off = _STAMP_OFFSET + _STAMP.size

    def align(off: int, n: int) -> int:
        return off + (-(off - 4)) % n

    def string(off: int, s: str) -> int:
        off = align(off, 4)
        end = off + 4 + len(s.encode()) + 1
        fixed.append((off, end))
        return end

    off = string(off, "")                # header.frame_id
    off = align(off, 4)
    fixed.append((off, off + 4))         # name: sequence length
    off += 4
    for s in names:
        off = string(off, s)
    values = []
    for _ in range(3):                   # position, velocity, effort
        off = align(off, 4)
        fixed.append((off, off + 4))
        off = align(off + 4, 8)
        values.append(off)
        off += 8 * n_values
    return off, fixed, values


class JointStateCodec:
    """Raw CDR bytes <-> values of one JointState layout: ``names`` joints, empty ``frame_id``.

    Attributes: ``names``, ``size_bytes`` (of an encoded message), ``stamp_offset``,
    ``position_offset``, ``velocity_offset``, ``effort_offset`` (byte offsets in the message),
    ``what`` (how errors name the topic). Not thread-safe (one template, one view).
    """

    def __init__(self, names: Sequence[str], what: str = "joint state"):
        self.names = list(names)
        self.what = what
        n = self.n_values = len(self.names)
        if n == 0:
            raise ValueError("a JointStateCodec needs at least one name")
        self._array = struct.Struct(f"<{n}d")

        # the template, with sentinel values to find the offsets
        msg = JointState()
        msg.name = list(self.names)
        sentinels = [1000.5 + i for i in range(3 * n)]
        msg.position, msg.velocity, msg.effort = sentinels[:n], sentinels[n:2 * n], sentinels[2 * n:]
        msg.header.stamp.sec, msg.header.stamp.nanosec = _SENTINEL_SEC, _SENTINEL_NSEC
        data = serialize_message(msg)

        def find(packed: bytes) -> int:
            off = data.find(packed)
            if off < 0 or data.find(packed, off + 1) >= 0:
                raise RuntimeError(f"{what}: sentinel not found exactly once in the serialized template")
            return off

        self.stamp_offset = find(_STAMP.pack(_SENTINEL_SEC, _SENTINEL_NSEC))
        self.position_offset = find(self._array.pack(*sentinels[:n]))
        self.velocity_offset = find(self._array.pack(*sentinels[n:2 * n]))
        self.effort_offset = find(self._array.pack(*sentinels[2 * n:]))
        size, fixed, values = _cdr_layout(self.names, n)
        if (data[:4] != CDR_LE or size != len(data) or self.stamp_offset != _STAMP_OFFSET
                or values != [self.position_offset, self.velocity_offset, self.effort_offset]):
            raise RuntimeError(f"{what}: the serialized JointState is not the XCDR1 little-endian layout "
                               f"this codec knows ({len(data)} bytes, header {data[:4].hex()})")
        self.size_bytes = size

        # the template: padding zeroed, stamp 0, position 0, velocity and effort NaN (as _joint_state)
        template = bytearray(size)
        for start, end in fixed:
            template[start:end] = data[start:end]
        self._nan_bytes = self._array.pack(*[NAN] * n)
        self._array.pack_into(template, self.position_offset, *[0.0] * n)
        template[self.velocity_offset:self.velocity_offset + 8 * n] = self._nan_bytes
        template[self.effort_offset:self.effort_offset + 8 * n] = self._nan_bytes
        self._template = template
        self._velocity_set = self._effort_set = False

        # fast-path check: the fixed bytes as one masked integer
        mask = bytearray(size)
        for start, end in fixed:
            mask[start:end] = b"\xff" * (end - start)
        self._mask = int.from_bytes(mask, "little")
        self._expected = int.from_bytes(template, "little") & self._mask

        # one unpack for the stamp and the three arrays ('x' skips fixed bytes and padding)
        fmt, off = "<", 0
        for start, count, code in ((_STAMP_OFFSET, 1, "iI"), (self.position_offset, n, "d"),
                                   (self.velocity_offset, n, "d"), (self.effort_offset, n, "d")):
            fmt += f"{start - off}x{count if code == 'd' else ''}{code}"
            off = start + (8 * n if code == "d" else _STAMP.size)
        self._values = struct.Struct(fmt)
        self._position = slice(2, 2 + n)
        self._velocity = slice(2 + n, 2 + 2 * n)
        self._effort = slice(2 + 2 * n, 2 + 3 * n)
        self._view = JointStateView(self.names)
        self._view_stamp = self._view.header.stamp

    def __repr__(self) -> str:
        return f"JointStateCodec({self.names!r}, what={self.what!r}, size_bytes={self.size_bytes})"

    # ------------------------------------------------------------------ encode
    def encode(self, stamp_ns: int, position: Sequence[float], velocity: Optional[Sequence[float]] = None,
               effort: Optional[Sequence[float]] = None) -> bytes:
        """The message at ``stamp_ns`` with these values; ``None`` is all NaN (JointState's default here).

        Each sequence needs exactly ``len(names)`` floats; a wrong count or a stamp beyond int32
        seconds raises ``struct.error``.
        """
        t = self._template
        _STAMP.pack_into(t, _STAMP_OFFSET, *divmod(int(stamp_ns), _NS_PER_S))
        self._array.pack_into(t, self.position_offset, *position)
        if velocity is not None:
            self._array.pack_into(t, self.velocity_offset, *velocity)
            self._velocity_set = True
        elif self._velocity_set:
            t[self.velocity_offset:self.velocity_offset + 8 * self.n_values] = self._nan_bytes
            self._velocity_set = False
        if effort is not None:
            self._array.pack_into(t, self.effort_offset, *effort)
            self._effort_set = True
        elif self._effort_set:
            t[self.effort_offset:self.effort_offset + 8 * self.n_values] = self._nan_bytes
            self._effort_set = False
        return bytes(t)

    # ------------------------------------------------------------------ decode
    def decode(self, data: bytes):
        """A JointState-like object of ``data`` for the ``parse_*`` functions and ``StampGate.check``.

        Fast path (this layout, empty frame_id): the codec's :class:`JointStateView`, the *same
        object every call*, valid until the next decode; a caller must not keep it. Otherwise the
        JointState rclpy deserializes (which the parse functions judge: wrong names, sizes, ...).
        Raises BadMessage (reason ``layout``) when ``data`` is not a serialized JointState at all.
        """
        if len(data) == self.size_bytes and int.from_bytes(data, "little") & self._mask == self._expected:
            v = self._values.unpack_from(data)
            view, st = self._view, self._view_stamp
            st.sec, st.nanosec = v[0], v[1]
            view.position, view.velocity, view.effort = v[self._position], v[self._velocity], v[self._effort]
            return view
        return deserialize_joint_state(data, self.what, self.size_bytes)


def deserialize_joint_state(data: bytes, what: str = "joint state", expected_bytes: Optional[int] = None) -> JointState:
    """``deserialize_message(data, JointState)``, failures raised as BadMessage (reason ``layout``)."""
    try:
        return deserialize_message(data, JointState)
    except Exception as exc:  # noqa: BLE001 - rclpy raises RMWError/RuntimeError/TypeError for bad bytes
        expected = f", expected {expected_bytes}" if expected_bytes is not None else ""
        detail = str(exc).splitlines()[0] if str(exc) else ""
        raise BadMessage(f"{what}: {len(data)} bytes{expected} are not a serialized JointState "
                         f"({type(exc).__name__}: {detail})", LAYOUT) from None


def stamp_ns(data: bytes, what: str = "joint state") -> int:
    """``header.stamp`` in ns of serialized JointState bytes of any layout, without decoding the rest.

    Reads the two stamp integers of a little-endian message (the header is the first field, so
    the offset is the same for every JointState); other bytes go through rclpy's deserialization.
    Raises BadMessage (reason ``layout``) for bytes that are not a JointState or a malformed stamp
    (negative ``sec``, ``nanosec`` >= 1e9, as :class:`~lepex_ros.ros.node_utils.StampGate`).
    """
    if len(data) >= 12 and data.startswith(CDR_LE):
        sec, nsec = _STAMP.unpack_from(data, _STAMP_OFFSET)
    else:
        st = deserialize_joint_state(data, what).header.stamp
        sec, nsec = st.sec, st.nanosec
    if sec < 0 or nsec >= _NS_PER_S:
        raise BadMessage(f"{what}: stamp malformed ({sec} s, {nsec} ns)", LAYOUT)
    return sec * _NS_PER_S + nsec


# ---------------------------------------------------------------------- the loop topics
MEASUREMENT = JointStateCodec(MEASUREMENT_NAMES, "measurement")
TRUTH = JointStateCodec(TRUTH_NAMES, "sim truth")
ESTIMATE = JointStateCodec(ESTIMATE_NAMES, "estimate")
COMMAND = JointStateCodec(COMMAND_NAMES, "valve command")


def encode_measurement(m: Measurement, stamp_ns: int, codec: JointStateCodec = MEASUREMENT) -> bytes:
    """The bytes of ``fill_measurement(new_measurement_msg(), m, stamp_ns)``."""
    return codec.encode(stamp_ns, (m.joint_angle_rad, m.cylinder_position_m, m.force_N, m.pressure_A_Pa,
                                   m.pressure_B_Pa, m.valve_command_V),
                        (m.joint_velocity_rad_s, m.cylinder_velocity_m_s, NAN, NAN, NAN, NAN),
                        None if m.cylinder_accel_m_s2 != m.cylinder_accel_m_s2 else    # NaN: the template's
                        (NAN, m.cylinder_accel_m_s2, NAN, NAN, NAN, NAN))


def encode_truth(m: Measurement, stamp_ns: int, codec: JointStateCodec = TRUTH) -> bytes:
    """The bytes of ``fill_truth(new_truth_msg(), m, stamp_ns)``."""
    return codec.encode(stamp_ns, (m.true_force_N, m.true_spool_A))


def encode_estimate(e: Estimate, stamp_ns: int, codec: JointStateCodec = ESTIMATE) -> bytes:
    """The bytes of ``fill_estimate(new_estimate_msg(), e, stamp_ns)``."""
    return codec.encode(stamp_ns, (e.force_N, e.spool_A, float(e.leakage_level)),
                        (e.residual_force_N_s, e.residual_spool_A_s, NAN),
                        (e.innovation_N, e.residual_force_accel_N_s2, NAN))


def encode_estimate_invalid(stamp_ns: int, codec: JointStateCodec = ESTIMATE) -> bytes:
    """The bytes of ``fill_estimate_invalid(new_estimate_msg(), stamp_ns)`` (the observer's fault flag)."""
    return codec.encode(stamp_ns, (NAN, NAN, NAN), (NAN, NAN, NAN), (NAN, NAN, NAN))


def encode_command(u_V: float, stamp_ns: int, codec: JointStateCodec = COMMAND) -> bytes:
    """The bytes of ``fill_command(new_command_msg(), u_V, stamp_ns)``."""
    return codec.encode(stamp_ns, (u_V,))


def decode_command(data: bytes, codec: JointStateCodec = COMMAND) -> tuple[object, int]:
    """``(volts or the BadMessage, stamp ns or -1)`` of a raw valve command (nothing logged here)."""
    try:
        msg = codec.decode(data)
        return parse_command(msg), stamp_to_ns(msg.header.stamp)
    except BadMessage as exc:
        return exc, -1


def take_commands(sub, codec: JointStateCodec, now_ns: int):
    """Every raw valve command a polled ``sub`` holds now, oldest first, as ``(stamp ns, volts or
    BadMessage, arrival ns, latency ns)``: arrival on the monotonic clock of ``now_ns`` (from the DDS
    reception time, system clock), latency stamp -> reception (-1 without a stamp)."""
    wall = time.time_ns()
    for data, info in take_all(sub):
        item, stamp = decode_command(data, codec)
        received = info.get("received_timestamp", 0) or wall
        yield stamp, item, now_ns - max(0, wall - received), (received - stamp if stamp >= 0 else -1)
