"""Message <-> core conversions, all in one place (docs/ros_interfaces.md is the contract).

Messages are preallocated per publisher and refilled in place (``fill_*``); parsing validates
layout and finiteness and raises :class:`BadMessage` naming the problem, so a node can reject the
message and count it instead of feeding NaN or a wrong layout into the loop.
"""
from __future__ import annotations

import math

from builtin_interfaces.msg import Time
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from ..core.loop import Estimate, Measurement

from ..interfaces import COMMAND_NAMES, ESTIMATE_NAMES, MEASUREMENT_NAMES, REFERENCE_JOINT, TRUTH_NAMES

NAN = float("nan")


class BadMessage(ValueError):
    """A message with the wrong layout or non-finite values; the text names the field."""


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
    return msg


def fill_truth(msg: JointState, m: Measurement, stamp_ns: int) -> JointState:
    set_stamp_ns(msg.header.stamp, stamp_ns)
    msg.position = [m.true_force_N, m.true_spool_A]
    return msg


def fill_estimate(msg: JointState, e: Estimate, stamp_ns: int) -> JointState:
    set_stamp_ns(msg.header.stamp, stamp_ns)
    msg.position = [e.force_N, e.spool_A]
    msg.velocity = [e.residual_force_N_s, e.residual_spool_A_s]
    msg.effort = [e.innovation_N, e.residual_force_accel_N_s2]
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


def _check(msg: JointState, names: list[str], what: str, fields: tuple[str, ...] = ("position",)) -> None:
    if list(msg.name) != names:
        raise BadMessage(f"{what}: names {list(msg.name)} != expected {names}")
    for f in fields:
        values = getattr(msg, f)
        if len(values) != len(names):
            raise BadMessage(f"{what}: {f} has {len(values)} values, expected {len(names)}")


def _finite(values, what: str, names) -> None:
    for name, v in zip(names, values):
        if not math.isfinite(v):
            raise BadMessage(f"{what}: {name} is not finite ({v})")


def parse_measurement(msg: JointState, sample: int, time_s: float, out: Measurement) -> Measurement:
    """Fill ``out`` from a measurement message (the sample index and time come from the stamp)."""
    _check(msg, MEASUREMENT_NAMES, "measurement", ("position", "velocity"))
    pos, vel = msg.position, msg.velocity
    _finite(pos, "measurement position", MEASUREMENT_NAMES)
    _finite(vel[:2], "measurement velocity", MEASUREMENT_NAMES[:2])
    out.sample, out.time_s = sample, time_s
    out.joint_angle_rad, out.cylinder_position_m, out.force_N, out.pressure_A_Pa, out.pressure_B_Pa, out.valve_command_V = pos
    out.joint_velocity_rad_s, out.cylinder_velocity_m_s = vel[0], vel[1]
    return out


def parse_estimate(msg: JointState, out: Estimate) -> Estimate:
    _check(msg, ESTIMATE_NAMES, "estimate", ("position", "velocity", "effort"))
    _finite(msg.position, "estimate position", ESTIMATE_NAMES)
    _finite(msg.velocity, "estimate velocity", ESTIMATE_NAMES)
    out.force_N, out.spool_A = msg.position
    out.residual_force_N_s, out.residual_spool_A_s = msg.velocity
    out.innovation_N = msg.effort[0]
    out.residual_force_accel_N_s2 = msg.effort[1] if math.isfinite(msg.effort[1]) else 0.0
    return out


def parse_command(msg: JointState) -> float:
    _check(msg, COMMAND_NAMES, "valve command")
    _finite(msg.position, "valve command", COMMAND_NAMES)
    return float(msg.position[0])


def parse_reference(msg: JointTrajectory) -> tuple[float, float, float]:
    if list(msg.joint_names) != [REFERENCE_JOINT] or len(msg.points) != 1:
        raise BadMessage(f"reference: expected joint_names [{REFERENCE_JOINT!r}] and one point")
    p = msg.points[0]
    if not (len(p.positions) == len(p.velocities) == len(p.accelerations) == 1):
        raise BadMessage("reference: positions, velocities and accelerations need one value each")
    ref = (p.positions[0], p.velocities[0], p.accelerations[0])
    _finite(ref, "reference", ("r", "r'", "r''"))
    return ref
