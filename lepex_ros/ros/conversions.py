"""Message <-> core conversions, all in one place (docs/ros_interfaces.md is the contract).

Messages are preallocated per publisher and refilled in place (``fill_*``); parsing validates
layout, finiteness and (with :class:`InputBounds`) plausibility, and raises :class:`BadMessage`
naming the problem and its category (``BadMessage.reason``, one of :data:`REASONS`), so a node
can reject the message and count it per reason instead of feeding NaN, an absurd value or a wrong
layout into the loop.

Hot path: every value is checked with one chained comparison ``lo <= v <= hi``, which is also
false for NaN, and for +-inf because the default bounds are the largest finite floats; the
reason is worked out only once a check failed.

The reference *preview* (/lepex/reference, docs/ros_interfaces.md): :func:`new_preview_encoder`
(raw bytes from a template, for the publisher), :func:`parse_preview` (raw bytes or a message into
a preallocated :class:`~lepex_ros.interfaces.Preview`, checked: layout, spacing, finiteness, |r|
and |r'| against the bounds), :func:`preview_span_ns` (first and last stamp, a few struct reads),
:func:`raw_stamp_ns` (the header stamp of any serialized stamped message). The layout code and the
sampling rule are ROS-free, in :mod:`lepex_ros.interfaces`, shared with the offline analysis.

The estimate's *fault flag* (:func:`fill_estimate_invalid`): an estimate whose ``position`` values
are all NaN says "the observer has no valid estimate for this stamp" (its divergence fault);
:func:`parse_estimate` raises it as ``BadMessage`` with reason ``observer_fault``.
"""
from __future__ import annotations

import struct
import sys

from builtin_interfaces.msg import Time
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from ..core.loop import Estimate, Measurement

from ..interfaces import (COMMAND_NAMES, ESTIMATE_NAMES, ESTIMATE_NAMES_V1, MEASUREMENT_NAMES, REFERENCE_JOINT,
                          TRUTH_NAMES)
from ..interfaces import (PREVIEW_MAX_POINTS, Preview, PreviewEncoder, PreviewError, check_preview,  # noqa: F401
                          decode_preview, preview_from_msg, preview_span_ns)

NAN = float("nan")
_BIG = sys.float_info.max

# BadMessage and its reasons are ROS-free (core.checks, where the components raise and count them):
# one class for the nodes' parse functions and the components' stamp gate
from ..core.checks import (LAYOUT, NON_FINITE, OBSERVER_FAULT, OUT_OF_RANGE, REASONS, STAMP_FUTURE,  # noqa: F401,E402
                           STAMP_PAST, BadMessage)
# the plausibility bounds and the value checks are ROS-free too (the loop manager and the offline
# re-run apply them to core objects, the parse functions here to message fields)
from ..core.checks import (FINITE, InputBounds, _fault, check_estimate_values,  # noqa: F401,E402
                           check_measurement_values)




def stamp_to_ns(stamp: Time) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def set_stamp_ns(stamp: Time, ns: int) -> None:
    stamp.sec, stamp.nanosec = divmod(int(ns), 1_000_000_000)


def _joint_state(names: list[str]) -> JointState:
    msg = JointState()
    msg.name = list(names)
    msg.position = [0.0] * len(names)
    msg.velocity = [NAN] * len(names)
    msg.effort = [NAN] * len(names)
    return msg


def new_measurement_msg() -> JointState:
    return _joint_state(MEASUREMENT_NAMES)


def new_truth_msg() -> JointState:
    return _joint_state(TRUTH_NAMES)


def new_estimate_msg() -> JointState:
    return _joint_state(ESTIMATE_NAMES)


def new_command_msg() -> JointState:
    return _joint_state(COMMAND_NAMES)


def new_reference_msg() -> JointTrajectory:
    msg = JointTrajectory()
    msg.joint_names = [REFERENCE_JOINT]
    point = JointTrajectoryPoint()
    point.positions, point.velocities, point.accelerations = [0.0], [0.0], [0.0]
    msg.points = [point]
    return msg


def fill_measurement(msg: JointState, m: Measurement, stamp_ns: int) -> JointState:
    set_stamp_ns(msg.header.stamp, stamp_ns)
    msg.position = [m.joint_angle_rad, m.cylinder_position_m, m.force_N, m.pressure_A_Pa, m.pressure_B_Pa,
                    m.valve_command_V]
    msg.velocity = [m.joint_velocity_rad_s, m.cylinder_velocity_m_s, NAN, NAN, NAN, NAN]
    acc = m.cylinder_accel_m_s2
    msg.effort = [NAN, NAN if acc != acc else acc, NAN, NAN, NAN, NAN]     # NaN: none measured
    return msg


def fill_truth(msg: JointState, m: Measurement, stamp_ns: int) -> JointState:
    set_stamp_ns(msg.header.stamp, stamp_ns)
    msg.position = [m.true_force_N, m.true_spool_A]
    return msg


def fill_estimate(msg: JointState, e: Estimate, stamp_ns: int) -> JointState:
    set_stamp_ns(msg.header.stamp, stamp_ns)
    msg.position = [e.force_N, e.spool_A, float(e.leakage_level)]
    msg.velocity = [e.residual_force_N_s, e.residual_spool_A_s, NAN]
    msg.effort = [e.innovation_N, e.residual_force_accel_N_s2, NAN]
    return msg


def fill_estimate_invalid(msg: JointState, stamp_ns: int) -> JointState:
    """The observer's fault flag: an estimate at ``stamp_ns`` whose every value is NaN."""
    set_stamp_ns(msg.header.stamp, stamp_ns)
    msg.position = [NAN, NAN, NAN]
    msg.velocity = [NAN, NAN, NAN]
    msg.effort = [NAN, NAN, NAN]
    return msg


def fill_command(msg: JointState, u_V: float, stamp_ns: int) -> JointState:
    set_stamp_ns(msg.header.stamp, stamp_ns)
    msg.position = [u_V]
    return msg


def fill_reference(msg: JointTrajectory, ref: tuple[float, float, float], stamp_ns: int) -> JointTrajectory:
    set_stamp_ns(msg.header.stamp, stamp_ns)
    p = msg.points[0]
    p.positions, p.velocities, p.accelerations = [ref[0]], [ref[1]], [ref[2]]
    return msg


# ------------------------------------------------------------------ parsing
def _layout(msg: JointState, names: list[str], what: str, fields: tuple[str, ...]) -> None:
    """Raise the BadMessage naming what is wrong with names or sizes (called once a check failed)."""
    if list(msg.name) != names:
        raise BadMessage(f"{what}: names {list(msg.name)} != expected {names}", LAYOUT)
    for f in fields:
        values = getattr(msg, f)
        if len(values) != len(names):
            raise BadMessage(f"{what}: {f} has {len(values)} values, expected {len(names)}", LAYOUT)


def parse_measurement(msg: JointState, sample: int, time_s: float, out: Measurement,
                      bounds: InputBounds = FINITE) -> Measurement:
    """Fill ``out`` from a measurement message (the sample index and time come from the stamp).

    Raises BadMessage for a wrong layout, a non-finite value (the ``velocity`` slots 2..5 are NaN by
    contract and not read) or a value outside ``bounds``. ``effort[1]`` is the measured x_c'' (m/s^2)
    or NaN (the joint model's is used); ``effort`` may be empty (none measured: the layout before it).
    """
    pos, vel, eff = msg.position, msg.velocity, msg.effort
    if msg.name != MEASUREMENT_NAMES or len(pos) != 6 or len(vel) != 6 or len(eff) not in (0, 6):
        if len(eff) not in (0, 6):
            raise BadMessage(f"measurement: effort has {len(eff)} values, expected 6 (or none)", LAYOUT)
        _layout(msg, MEASUREMENT_NAMES, "measurement", ("position", "velocity"))
    a, xc, f, pa, pb, u = pos
    w, v = vel[0], vel[1]
    acc = eff[1] if eff else NAN
    check_measurement_values(a, xc, f, pa, pb, u, w, v, bounds, acc)
    out.sample, out.time_s = sample, time_s
    out.joint_angle_rad, out.cylinder_position_m, out.force_N = a, xc, f
    out.pressure_A_Pa, out.pressure_B_Pa, out.valve_command_V = pa, pb, u
    out.joint_velocity_rad_s, out.cylinder_velocity_m_s, out.cylinder_accel_m_s2 = w, v, acc
    return out


def parse_estimate(msg: JointState, out: Estimate, bounds: InputBounds = FINITE) -> Estimate:
    """Fill ``out`` from an estimate message.

    Raises BadMessage: reason ``observer_fault`` for the observer's fault flag (all ``position``
    values NaN), else for a wrong layout, a non-finite value or one outside ``bounds`` (the leakage
    level: an integer in [0, ``bounds.leakage_level_max``]). The effort slot 1 (rate of the force
    residual) may be NaN ("not estimated": read as 0). The two-joint layout of bags recorded before
    the level was carried (:data:`ESTIMATE_NAMES_V1`) parses with ``leakage_level`` -1.
    """
    pos, vel, eff = msg.position, msg.velocity, msg.effort
    if msg.name == ESTIMATE_NAMES and len(pos) == 3 and len(vel) == 3 and len(eff) == 3:
        f, x, level = pos
        rf, rx, _ = vel
        innov, accel, _ = eff
    elif msg.name == ESTIMATE_NAMES_V1 and len(pos) == 2 and len(vel) == 2 and len(eff) == 2:
        f, x = pos
        rf, rx = vel
        innov, accel = eff
        level = -1.0
    else:
        _layout(msg, ESTIMATE_NAMES_V1 if msg.name == ESTIMATE_NAMES_V1 else ESTIMATE_NAMES, "estimate",
                ("position", "velocity", "effort"))
    check_estimate_values(f, x, rf, rx, innov, accel, bounds, level)
    out.leakage_level = int(level)
    out.force_N, out.spool_A = f, x
    out.residual_force_N_s, out.residual_spool_A_s = rf, rx
    out.innovation_N = innov
    out.residual_force_accel_N_s2 = accel if accel == accel else 0.0
    return out


def parse_command(msg: JointState) -> float:
    """The voltage of a valve command (BadMessage for a wrong layout or a non-finite value)."""
    pos = msg.position
    if msg.name != COMMAND_NAMES or len(pos) != 1:
        _layout(msg, COMMAND_NAMES, "valve command", ("position",))
    u = pos[0]
    if not -_BIG <= u <= _BIG:
        raise BadMessage(f"valve command: valve is not finite ({u})", NON_FINITE)
    return float(u)


def parse_reference(msg: JointTrajectory, bounds: InputBounds = FINITE) -> tuple[float, float, float]:
    """``(r, r', r'')`` of a reference message (BadMessage: layout, non-finite, |r|, |r'| beyond ``bounds``)."""
    points = msg.points
    if len(points) != 1 or msg.joint_names != [REFERENCE_JOINT]:
        raise BadMessage(f"reference: expected joint_names [{REFERENCE_JOINT!r}] and one point, got "
                         f"{list(msg.joint_names)} and {len(points)} point(s)", LAYOUT)
    p = points[0]
    pos, vel, acc = p.positions, p.velocities, p.accelerations
    if not (len(pos) == len(vel) == len(acc) == 1):
        raise BadMessage("reference: positions, velocities and accelerations need one value each, got "
                         f"{len(pos)}, {len(vel)}, {len(acc)}", LAYOUT)
    r, dr, ddr = pos[0], vel[0], acc[0]
    b = bounds
    if not (-b.force_N <= r <= b.force_N and -b.force_rate_N_s <= dr <= b.force_rate_N_s and -_BIG <= ddr <= _BIG):
        _fault("reference", (("r", r, -b.force_N, b.force_N), ("r'", dr, -b.force_rate_N_s, b.force_rate_N_s),
                             ("r''", ddr, -_BIG, _BIG)))
    return (r, dr, ddr)


# ------------------------------------------------------------------ the reference preview
_STAMP = struct.Struct("<iI")


def raw_stamp_ns(data: bytes) -> tuple[int, int]:
    """``(sec, nanosec)`` of ``header.stamp`` of a serialized message that starts with a
    std_msgs/Header (XCDR1 little endian, as rclpy serializes); BadMessage (layout) otherwise."""
    if len(data) < 12 or data[1] != 1:
        raise BadMessage(f"stamp: not a little-endian CDR message with a header ({len(data)} bytes)", LAYOUT)
    return _STAMP.unpack_from(data, 4)


def parse_preview(msg, out: Preview, period_ns: int, bounds: InputBounds = FINITE) -> Preview:
    """Fill ``out`` from a preview (serialized ``bytes`` from a raw subscription, or a
    JointTrajectory) and check it (:func:`~lepex_ros.interfaces.check_preview`: joint name, at
    least one point, time_from_start = i ``period_ns``, r and r' within ``bounds.force_N`` and
    ``bounds.force_rate_N_s``, r'' finite). Raises :class:`BadMessage` naming the problem (reason
    ``layout``, ``non_finite`` or ``out_of_range``); ``out`` may then hold a partial decode.
    Bytes that are not little-endian CDR are deserialized by rclpy (then read as a message)."""
    try:
        if isinstance(msg, (bytes, bytearray, memoryview)):
            try:
                decode_preview(msg, out)
            except PreviewError:
                if len(msg) >= 4 and msg[1] == 1:
                    raise                   # little endian and still malformed: the decoder's reason
                try:
                    obj = deserialize_message(bytes(msg), JointTrajectory)
                except Exception as exc:   # noqa: BLE001 - any failure of the deserializer
                    raise PreviewError(f"reference preview: not deserializable ({type(exc).__name__}: {exc})") from None
                preview_from_msg(obj, out)
        else:
            preview_from_msg(msg, out)
        check_preview(out, period_ns, bounds.force_N, bounds.force_rate_N_s)
    except PreviewError as exc:
        raise BadMessage(str(exc), exc.reason) from None
    return out


def new_preview_encoder(n: int, period_ns: int) -> PreviewEncoder:
    """A :class:`~lepex_ros.interfaces.PreviewEncoder` of ``n`` points, checked once against rclpy:
    a preview it encodes must deserialize to the stamp, names, values and time_from_start written
    (RuntimeError otherwise)."""
    enc = PreviewEncoder(n, period_ns)
    probe = [float(i) + 0.25 for i in range(n)]
    start = 1_234_567_891_011
    msg = deserialize_message(enc.encode(start, probe, [-v for v in probe], [2.0 * v for v in probe]), JointTrajectory)
    ok = (stamp_to_ns(msg.header.stamp) == start and list(msg.joint_names) == [REFERENCE_JOINT]
          and len(msg.points) == n
          and all(list(p.positions) == [v] and list(p.velocities) == [-v] and list(p.accelerations) == [2.0 * v]
                  and len(p.effort) == 0
                  and p.time_from_start.sec * 1_000_000_000 + p.time_from_start.nanosec == i * period_ns
                  for i, (p, v) in enumerate(zip(msg.points, probe))))
    if not ok:
        raise RuntimeError("the preview byte template does not deserialize to what it was given "
                           "(CDR layout of trajectory_msgs/JointTrajectory changed?)")
    return enc


def fill_preview(msg: JointTrajectory, start_ns: int, period_ns: int, r, dr, ddr) -> JointTrajectory:
    """A preview as a message object (``len(r)`` points, time_from_start = i ``period_ns``); the
    nodes publish :func:`new_preview_encoder`'s bytes instead, this is for tools and tests."""
    set_stamp_ns(msg.header.stamp, start_ns)
    msg.joint_names = [REFERENCE_JOINT]
    points = []
    for i, values in enumerate(zip(r, dr, ddr)):
        p = JointTrajectoryPoint()
        p.positions, p.velocities, p.accelerations = [float(values[0])], [float(values[1])], [float(values[2])]
        p.time_from_start.sec, p.time_from_start.nanosec = divmod(i * int(period_ns), 1_000_000_000)
        points.append(p)
    msg.points = points
    return msg
