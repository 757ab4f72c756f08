"""Raw CDR codecs of the loop topics (:mod:`lepex_ros.ros.codecs`) against rclpy's own serialization.

No ROS graph: only message classes and ``rclpy.serialization`` (no ``rclpy.init``). Property
tests are derandomized (``derandomize=True``, as test_hypothesis.py).

- ``encode`` and every ``encode_*`` give the bytes of ``serialize_message`` of the equivalent
  message (``fill_*`` of ``new_*_msg``), byte for byte except the alignment padding, which Fast CDR
  leaves uninitialised (it is compared as zero on both sides; the test walks the layout itself);
- random values, NaN (any payload) and +-inf included, survive encode -> deserialize and
  serialize -> decode bit for bit, stamps included;
- ``decode`` + ``parse_*`` / ``StampGate.check`` give the same result or the same BadMessage as the
  message itself; a message with a frame_id goes through the fallback and parses;
- wrong names, wrong array sizes, extra or missing joints, truncated bytes, garbage and empty
  bytes end in BadMessage with reason ``layout`` (from decode or from parse_*), and a changed
  fixed byte never reaches the fast path while a changed padding/stamp/value byte does;
- the view is one reused object (documented).
Timings (printed, not asserted): ``pytest -s -k timings`` or ``python test/test_codecs.py``.
"""
from __future__ import annotations

import math
import struct
import subprocess
import sys
import time
import timeit

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState

from lepex_ros.core.loop import Estimate, Measurement
from lepex_ros.interfaces import COMMAND_NAMES, ESTIMATE_NAMES, ESTIMATE_NAMES_V1, MEASUREMENT_NAMES, TRUTH_NAMES
from lepex_ros.ros import codecs
from lepex_ros.ros import conversions as conv
from lepex_ros.ros.codecs import COMMAND, ESTIMATE, MEASUREMENT, TRUTH, JointStateCodec, JointStateView
from lepex_ros.ros.conversions import LAYOUT, BadMessage
from lepex_ros.ros.node_utils import StampGate

FAST = settings(deadline=None, max_examples=60, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow])
MEDIUM = settings(deadline=None, max_examples=150, derandomize=True, database=None,
                  suppress_health_check=[HealthCheck.too_slow])

CODECS = {"measurement": MEASUREMENT, "truth": TRUTH, "estimate": ESTIMATE, "command": COMMAND}
NEW = {"measurement": conv.new_measurement_msg, "truth": conv.new_truth_msg, "estimate": conv.new_estimate_msg,
       "command": conv.new_command_msg}
LAYOUTS = sorted(CODECS)

any_float = st.floats()                                   # NaN (several payloads) and +-inf included
finite = st.floats(allow_nan=False, allow_infinity=False)
stamps_ns = st.integers(min_value=0, max_value=(2**31 - 1) * 1_000_000_000 + 999_999_999)


def _parse(name: str, msg):
    """``parse_*`` of the layout ``name`` (truth has no parser: read back its two positions)."""
    if name == "measurement":
        return conv.parse_measurement(msg, 7, 0.007, Measurement())
    if name == "estimate":
        return conv.parse_estimate(msg, Estimate())
    if name == "command":
        return conv.parse_command(msg)
    if list(msg.name) != TRUTH_NAMES or len(msg.position) != 2:
        raise BadMessage("truth: layout", LAYOUT)
    return tuple(msg.position)


def _outcome(name: str, msg):
    """What the node would see: the parsed value, or the BadMessage's (reason, text)."""
    try:
        return ("ok", _parse(name, msg))
    except BadMessage as exc:
        return ("bad", exc.reason, str(exc))


def _same_outcome(a, b) -> bool:
    """Outcomes equal, NaN == NaN (a parsed Measurement keeps NaN truth fields)."""
    return repr(a) == repr(b)


def _bits(values) -> tuple[bytes, ...]:
    return tuple(struct.pack("<d", v) for v in values)


def _padding(names) -> list[int]:
    """The alignment padding bytes of a JointState of ``names`` with empty frame_id (XCDR1 LE),
    walked independently of the codec: strings and lengths align to 4, doubles to 8, relative to
    the end of the 4-byte encapsulation header."""
    pad: list[int] = []

    def align(off, n):
        end = off + (-(off - 4)) % n
        pad.extend(range(off, end))
        return end

    off = 12                                 # encapsulation + stamp
    off = align(off, 4) + 4 + 1              # frame_id ''
    off = align(off, 4) + 4                  # name count
    for s in names:
        off = align(off, 4) + 4 + len(s.encode()) + 1
    for _ in range(3):
        off = align(off, 4) + 4
        off = align(off, 8) + 8 * len(names)
    return pad


def _zero_padding(data: bytes, names) -> bytes:
    b = bytearray(data)
    for i in _padding(names):
        b[i] = 0
    return bytes(b)


def _msg(name, stamp_ns, position, velocity=None, effort=None) -> JointState:
    msg = NEW[name]()
    conv.set_stamp_ns(msg.header.stamp, stamp_ns)
    msg.position = list(position)
    if velocity is not None:
        msg.velocity = list(velocity)
    if effort is not None:
        msg.effort = list(effort)
    return msg


@st.composite
def layout_values(draw, values=any_float):
    """(layout, stamp_ns, position, velocity or None, effort or None)."""
    name = draw(st.sampled_from(LAYOUTS))
    n = len(CODECS[name].names)
    arr = st.lists(values, min_size=n, max_size=n)
    return (name, draw(stamps_ns), draw(arr), draw(st.none() | arr), draw(st.none() | arr))


# ---------------------------------------------------------------- layout and template
def test_import_needs_no_rclpy_init():
    code = ("import rclpy; import lepex_ros.ros.codecs as c; assert not rclpy.ok(); "
            "print(c.MEASUREMENT.size_bytes, c.COMMAND.size_bytes)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["276", "84"]


@pytest.mark.parametrize("name", LAYOUTS)
def test_offsets_and_size_match_rclpy(name):
    codec = CODECS[name]
    data = serialize_message(NEW[name]())
    n = len(codec.names)
    assert codec.size_bytes == len(data) and codec.stamp_offset == 4
    assert codec.names == {"measurement": MEASUREMENT_NAMES, "truth": TRUTH_NAMES, "estimate": ESTIMATE_NAMES,
                           "command": COMMAND_NAMES}[name]
    assert codec.position_offset < codec.velocity_offset < codec.effort_offset == len(data) - 8 * n
    assert all(off % 8 == 4 for off in (codec.position_offset, codec.velocity_offset, codec.effort_offset))
    # a fresh template is the default message (position 0, velocity/effort NaN) with zero padding
    assert bytes(JointStateCodec(codec.names)._template) == _zero_padding(data, codec.names)


def test_codec_for_any_names():
    names = ["a", "bb", "ccc", "dddd", "é"]
    codec = JointStateCodec(names)
    msg = _msg("command", 5, [1.0] * 5)  # any layout works for _msg's fields
    msg.name = names
    msg.velocity, msg.effort = [2.0] * 5, [3.0] * 5
    data = codec.encode(5, [1.0] * 5, [2.0] * 5, [3.0] * 5)
    assert data == _zero_padding(serialize_message(msg), names)
    assert deserialize_message(data, JointState) == msg
    with pytest.raises(ValueError):
        JointStateCodec([])


# ---------------------------------------------------------------- encode
@MEDIUM
@given(layout_values())
def test_encode_is_serialize_message(case):
    name, ns, pos, vel, eff = case
    codec = CODECS[name]
    msg = _msg(name, ns, pos, vel, eff)
    data = codec.encode(ns, pos, vel, eff)
    assert type(data) is bytes                # Publisher.publish routes bytes (not bytearray) to publish_raw
    assert data == _zero_padding(serialize_message(msg), codec.names)
    back = deserialize_message(data, JointState)
    assert conv.stamp_to_ns(back.header.stamp) == ns and back.name == codec.names
    assert _bits(back.position) == _bits(pos)
    assert _bits(back.velocity) == _bits(msg.velocity) and _bits(back.effort) == _bits(msg.effort)


def test_encode_none_restores_nan_after_values():
    ESTIMATE.encode(1, (1.0, 2.0, 0.0), (3.0, 4.0, 0.5), (5.0, 6.0, 0.5))
    data = ESTIMATE.encode(2, (7.0, 8.0, 1.0))
    back = deserialize_message(data, JointState)
    assert list(back.position) == [7.0, 8.0, 1.0]
    assert all(math.isnan(v) for v in list(back.velocity) + list(back.effort))
    assert data == _zero_padding(serialize_message(_msg("estimate", 2, (7.0, 8.0, 1.0))), ESTIMATE_NAMES)


def test_encode_rejects_wrong_count_and_stamp():
    with pytest.raises(struct.error):
        MEASUREMENT.encode(0, [1.0] * 5)
    with pytest.raises(struct.error):
        COMMAND.encode(0, [1.0], [1.0, 2.0])
    with pytest.raises(struct.error):
        COMMAND.encode(2**31 * 1_000_000_000, [1.0])


measurements = st.builds(Measurement, **{f: any_float for f in (
    "pressure_A_Pa", "pressure_B_Pa", "force_N", "joint_angle_rad", "joint_velocity_rad_s", "cylinder_position_m",
    "cylinder_velocity_m_s", "cylinder_accel_m_s2", "valve_command_V", "true_force_N", "true_spool_A")})
estimates = st.builds(Estimate, **{f: any_float for f in (
    "force_N", "spool_A", "residual_force_N_s", "residual_spool_A_s", "residual_force_accel_N_s2", "innovation_N")})


@MEDIUM
@given(m=measurements, e=estimates, u=any_float, ns=stamps_ns, order=st.permutations(range(5)))
def test_encoders_mirror_fill(m, e, u, ns, order):
    """Each encode_* gives the bytes of fill_* on a fresh message, whatever was encoded before."""
    cases = [
        (lambda: codecs.encode_measurement(m, ns), conv.fill_measurement(conv.new_measurement_msg(), m, ns)),
        (lambda: codecs.encode_truth(m, ns), conv.fill_truth(conv.new_truth_msg(), m, ns)),
        (lambda: codecs.encode_estimate(e, ns), conv.fill_estimate(conv.new_estimate_msg(), e, ns)),
        (lambda: codecs.encode_estimate_invalid(ns), conv.fill_estimate_invalid(conv.new_estimate_msg(), ns)),
        (lambda: codecs.encode_command(u, ns), conv.fill_command(conv.new_command_msg(), u, ns)),
    ]
    for i in order:
        encode, msg = cases[i]
        assert encode() == _zero_padding(serialize_message(msg), msg.name)


def test_encoders_take_an_own_codec():
    mine = JointStateCodec(COMMAND_NAMES, "valve command")
    assert codecs.encode_command(1.5, 3, codec=mine) == codecs.encode_command(1.5, 3)
    assert mine._template == COMMAND._template and mine._template is not COMMAND._template


# ---------------------------------------------------------------- decode
@MEDIUM
@given(layout_values())
def test_decode_of_serialize_message_is_the_message(case):
    name, ns, pos, vel, eff = case
    codec = CODECS[name]
    msg = _msg(name, ns, pos, vel, eff)
    view = codec.decode(serialize_message(msg))      # rclpy's padding is garbage: still the fast path
    assert isinstance(view, JointStateView)
    assert view.name == msg.name and view.header.stamp.sec == msg.header.stamp.sec
    assert view.header.stamp.nanosec == msg.header.stamp.nanosec and view.header.frame_id == ""
    assert all(type(v) is tuple for v in (view.position, view.velocity, view.effort))
    for f in ("position", "velocity", "effort"):
        assert _bits(getattr(view, f)) == _bits(getattr(msg, f))
    assert codecs.stamp_ns(serialize_message(msg)) == ns


@MEDIUM
@given(case=layout_values(values=st.one_of(finite, st.sampled_from([math.nan, math.inf, -math.inf]))),
       sec=st.sampled_from([None, -1, -2**31]), nsec=st.sampled_from([None, 1_000_000_000, 2**32 - 1]))
def test_decode_then_parse_equals_parse(case, sec, nsec):
    """parse_* and StampGate.check see the same through decode as on the message, errors included."""
    name, ns, pos, vel, eff = case
    msg = _msg(name, ns, pos, vel, eff)
    if sec is not None:
        msg.header.stamp.sec = sec
    if nsec is not None:
        msg.header.stamp.nanosec = nsec
    view = CODECS[name].decode(serialize_message(msg))
    assert isinstance(view, JointStateView)
    assert _same_outcome(_outcome(name, view), _outcome(name, msg))

    def gate(m):
        try:
            return StampGate(max_jump_ns=10**9, max_lead_ns=10**9).check(m.header.stamp)
        except BadMessage as exc:
            return (exc.reason, str(exc))
    assert gate(view) == gate(msg)


@MEDIUM
@given(layout_values(values=finite))
def test_encode_decode_parse_round_trip(case):
    name, ns, pos, vel, eff = case
    codec = CODECS[name]
    view = codec.decode(codec.encode(ns, pos, vel, eff))
    assert _same_outcome(_outcome(name, view), _outcome(name, _msg(name, ns, pos, vel, eff)))
    assert view.header.stamp.sec * 1_000_000_000 + view.header.stamp.nanosec == ns


@FAST
@given(m=measurements, e=estimates, u=finite, ns=stamps_ns)
def test_encoders_decode_to_what_was_filled(m, e, u, ns):
    assert _same_outcome(_outcome("measurement", MEASUREMENT.decode(codecs.encode_measurement(m, ns))),
                         _outcome("measurement", conv.fill_measurement(conv.new_measurement_msg(), m, ns)))
    assert _same_outcome(_outcome("estimate", ESTIMATE.decode(codecs.encode_estimate(e, ns))),
                         _outcome("estimate", conv.fill_estimate(conv.new_estimate_msg(), e, ns)))
    bad = _outcome("estimate", ESTIMATE.decode(codecs.encode_estimate_invalid(ns)))
    assert bad[:2] == ("bad", conv.OBSERVER_FAULT)
    assert COMMAND.decode(codecs.encode_command(u, ns)) is COMMAND._view
    assert conv.parse_command(COMMAND.decode(codecs.encode_command(u, ns))) == u
    truth = TRUTH.decode(codecs.encode_truth(m, ns))
    assert _bits(truth.position) == _bits((m.true_force_N, m.true_spool_A))
    assert all(math.isnan(v) for v in truth.velocity + truth.effort)


def test_view_is_reused():
    """Documented: decode refills one view per codec; a caller must not keep it."""
    first = ESTIMATE.decode(ESTIMATE.encode(1, (1.0, 2.0, 0.0), (3.0, 4.0, 0.0), (5.0, 6.0, 0.0)))
    assert first.position == (1.0, 2.0, 0.0)
    second = ESTIMATE.decode(ESTIMATE.encode(2, (7.0, 8.0, 3.0), (3.0, 4.0, 0.0), (5.0, 6.0, 0.0)))
    assert second is first and first.position == (7.0, 8.0, 3.0) and first.header.stamp.nanosec == 2
    assert TRUTH.decode(TRUTH.encode(1, (1.0, 2.0))) is not first   # one view per codec
    assert first.name is ESTIMATE.names


def test_frame_id_goes_through_the_fallback():
    for name in LAYOUTS:
        values = [0.5] * len(CODECS[name].names)
        pos = values[:2] + [1.0] if name == "estimate" else values     # the level is an integer
        msg = _msg(name, 123_456_789_012, pos, values, values)
        msg.header.frame_id = "rig"
        out = CODECS[name].decode(serialize_message(msg))
        assert isinstance(out, JointState) and out == msg
        assert _outcome(name, out)[0] == "ok"
        assert codecs.stamp_ns(serialize_message(msg)) == 123_456_789_012
    est = _msg("estimate", 1, (1.0, 2.0, 0.0), (3.0, 4.0, 0.0), (5.0, 6.0, 0.0))
    est.header.frame_id = "rig"
    assert conv.parse_estimate(ESTIMATE.decode(serialize_message(est)), Estimate()).innovation_N == 5.0


# ---------------------------------------------------------------- malformed
def _layout_rejected(name: str, data: bytes) -> str:
    """Decode + parse must end in BadMessage(layout): return its text."""
    try:
        out = CODECS[name].decode(data)
    except BadMessage as exc:
        assert exc.reason == LAYOUT, exc
        return str(exc)
    assert not isinstance(out, JointStateView)
    result = _outcome(name, out)
    assert result[:2] == ("bad", LAYOUT), result
    return result[2]


def _names_for(name):
    return list(CODECS[name].names)


@pytest.mark.parametrize("name", LAYOUTS)
def test_wrong_layouts_rejected(name):
    names = _names_for(name)
    n = len(names)
    typo = names[:-1] + [names[-1][:-1] + "X"]                 # same length: same byte size
    variants = {
        "typo": (typo, n, n, n),
        "extra joint": (names + ["extra"], n + 1, n + 1, n + 1),
        "missing joint": (names[:-1], n - 1, n - 1, n - 1),
        "short position": (names, n - 1, n, n),
        "long position": (names, n + 1, n, n),
        "no names": ([], n, n, n),
    }
    if name in ("measurement", "estimate"):
        variants["short velocity"] = (names, n, n - 1, n)
    if name == "estimate":
        variants["long effort"] = (names, n, n, n + 1)
        # the two-joint layout without the level is the one of older bags (it parses: test below)
        variants["missing joint"] = (names[:1], 1, 1, 1)
        variants["old names, new sizes"] = (ESTIMATE_NAMES_V1, n, n, n)
    for what, (nm, n_pos, n_vel, n_eff) in variants.items():
        msg = JointState()
        msg.name, msg.position = nm, [0.5] * n_pos
        msg.velocity, msg.effort = [0.5] * n_vel, [0.5] * n_eff
        text = _layout_rejected(name, serialize_message(msg))
        assert name[:4] in text or "valve" in text, (what, text)


def test_estimate_carries_the_leakage_level_and_the_old_layout_still_parses():
    """position[2] is the observer's leakage-rescheduling level: an integer within the reader's grid
    (``InputBounds.leakage_level_max``); the two-joint layout of older bags parses with level -1."""
    from lepex_ros.core.checks import InputBounds, OUT_OF_RANGE, NON_FINITE

    e = Estimate(force_N=100.0, spool_A=1e-3, leakage_level=3)
    out = conv.parse_estimate(ESTIMATE.decode(codecs.encode_estimate(e, 10**9)), Estimate())
    assert out.leakage_level == 3 and out.force_N == 100.0
    grid = InputBounds(leakage_level_max=2.0)
    for level, reason in ((3.0, OUT_OF_RANGE), (1.5, OUT_OF_RANGE), (-2.0, OUT_OF_RANGE), (math.nan, NON_FINITE)):
        msg = _msg("estimate", 1, (100.0, 1e-3, level), (0.0, 0.0, math.nan), (0.0, 0.0, math.nan))
        with pytest.raises(BadMessage, match="leakage level") as exc:
            conv.parse_estimate(ESTIMATE.decode(serialize_message(msg)), Estimate(), grid)
        assert exc.value.reason == reason
    assert conv.parse_estimate(ESTIMATE.decode(codecs.encode_estimate(Estimate(leakage_level=2), 1)), Estimate(),
                               grid).leakage_level == 2
    old = JointState()
    old.name, old.position, old.velocity, old.effort = ESTIMATE_NAMES_V1, [5.0, 2e-3], [1.0, 2.0], [0.5, math.nan]
    got = conv.parse_estimate(ESTIMATE.decode(serialize_message(old)), Estimate(leakage_level=4), grid)
    assert (got.leakage_level, got.force_N, got.residual_spool_A_s, got.innovation_N) == (-1, 5.0, 2.0, 0.5)
    old.position = [5.0]
    with pytest.raises(BadMessage, match="position has 1 values, expected 2"):
        conv.parse_estimate(ESTIMATE.decode(serialize_message(old)), Estimate())


def test_measurement_carries_the_measured_cylinder_acceleration_or_nan():
    """effort[1] is x_c'' as the driver measured it (a kinematic filter's), NaN when it has none (the
    nodes then take the joint model's); an empty effort (a message built without it) parses as NaN; a
    wrong count, a non-finite or implausible value is rejected naming it."""
    from lepex_ros.core.checks import InputBounds, LAYOUT, NON_FINITE, OUT_OF_RANGE
    from lepex_ros.core.params import PlantParams

    m = Measurement(pressure_A_Pa=2e6, pressure_B_Pa=1e6, force_N=500.0, cylinder_position_m=0.0,
                    cylinder_accel_m_s2=1.25)
    out = conv.parse_measurement(MEASUREMENT.decode(codecs.encode_measurement(m, 10**9)), 1000, 1.0, Measurement())
    assert out.cylinder_accel_m_s2 == 1.25 and out.force_N == 500.0
    m.cylinder_accel_m_s2 = math.nan
    data = codecs.encode_measurement(m, 10**9)
    assert len(MEASUREMENT.decode(data).effort) == 6 and all(map(math.isnan, MEASUREMENT.decode(data).effort))
    assert math.isnan(conv.parse_measurement(MEASUREMENT.decode(data), 1000, 1.0,
                                             Measurement(cylinder_accel_m_s2=3.0)).cylinder_accel_m_s2)
    pos, vel = (0.0, 0.0, 500.0, 2e6, 1e6, 0.0), (0.0, 0.0) + (math.nan,) * 4
    bare = _msg("measurement", 1, pos, vel)
    bare.effort = []
    assert math.isnan(conv.parse_measurement(bare, 1, 0.001, Measurement(cylinder_accel_m_s2=3.0)).cylinder_accel_m_s2)
    bounds = InputBounds.from_plant(PlantParams())
    for effort, reason, text in (([math.nan, 1.0], LAYOUT, "effort has 2 values, expected 6"),
                                 ([math.nan, math.inf] + [math.nan] * 4, NON_FINITE, "cylinder acceleration"),
                                 ([math.nan, -1e4] + [math.nan] * 4, OUT_OF_RANGE, "cylinder acceleration")):
        msg = _msg("measurement", 1, pos, vel)
        msg.effort = effort
        with pytest.raises(BadMessage, match=text) as exc:
            conv.parse_measurement(MEASUREMENT.decode(serialize_message(msg)), 1, 0.001, Measurement(), bounds)
        assert exc.value.reason == reason
    assert bounds.cylinder_accel_m_s2 == 500.0


@pytest.mark.parametrize("name", LAYOUTS)
def test_truncated_empty_and_extended_bytes(name):
    codec = CODECS[name]
    data = codec.encode(10**9, [0.25] * len(codec.names))
    for k in range(len(data)):
        _layout_rejected(name, data[:k])
    with pytest.raises(BadMessage, match=r"0 bytes, expected \d+ are not a serialized JointState") as exc:
        codec.decode(b"")
    assert exc.value.reason == LAYOUT
    # trailing bytes: not the fast path, but rclpy reads the message and ignores them
    assert _outcome(name, codec.decode(data + b"\x00" * 8)) == _outcome(name, codec.decode(data))


@FAST
@given(name=st.sampled_from(LAYOUTS), data=st.binary(max_size=400))
def test_garbage_rejected(name, data):
    _layout_rejected(name, data)


@MEDIUM
@given(name=st.sampled_from(LAYOUTS), data=st.data())
def test_changed_byte_fast_path_only_outside_fixed_bytes(name, data):
    """A changed stamp, value or padding byte keeps the fast path; a changed fixed byte leaves it."""
    codec = CODECS[name]
    good = codec.encode(10**9 + 5, [0.5] * len(codec.names))
    i = data.draw(st.integers(0, len(good) - 1))
    b = bytearray(good)
    b[i] ^= data.draw(st.integers(1, 255))
    n8 = 8 * len(codec.names)
    free = set(range(4, 12)) | set(_padding(codec.names))
    for off in (codec.position_offset, codec.velocity_offset, codec.effort_offset):
        free |= set(range(off, off + n8))
    try:
        out = codec.decode(bytes(b))
    except BadMessage as exc:
        assert i not in free and exc.reason == LAYOUT
        return
    assert isinstance(out, JointStateView) == (i in free)
    if i not in free:
        _outcome(name, out)          # whatever rclpy made of it, parse raises nothing but BadMessage


def test_stamp_ns():
    assert codecs.stamp_ns(codecs.encode_command(0.0, 1_234_567_890_123)) == 1_234_567_890_123
    for bad in (b"", b"\x00\x01\x00\x00" + b"\x00" * 7, b"\x01\x02"):
        with pytest.raises(BadMessage) as exc:
            codecs.stamp_ns(bad)
        assert exc.value.reason == LAYOUT
    for sec, nsec in ((-1, 0), (0, 1_000_000_000)):
        msg = conv.new_command_msg()
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
        with pytest.raises(BadMessage, match="malformed"):
            codecs.stamp_ns(serialize_message(msg))


# ---------------------------------------------------------------- timings (printed only)
def timings(number: int = 2000, repeat: int = 5) -> dict[str, float]:
    """Per-call µs of thread CPU time (best of ``repeat``) of the codec paths against the message paths."""
    m = Measurement(pressure_A_Pa=5e6, pressure_B_Pa=2e6, force_N=300.0, joint_angle_rad=0.1,
                    joint_velocity_rad_s=0.2, cylinder_position_m=0.05, cylinder_velocity_m_s=0.01,
                    valve_command_V=1.0)
    e = Estimate(force_N=300.0, spool_A=1e-6, residual_force_N_s=1.0, residual_spool_A_s=1e-7,
                 residual_force_accel_N_s2=0.0, innovation_N=0.5)
    meas_msg, est_msg, cmd_msg = conv.new_measurement_msg(), conv.new_estimate_msg(), conv.new_command_msg()
    meas_b, est_b, cmd_b = codecs.encode_measurement(m, 10**9), codecs.encode_estimate(e, 10**9), \
        codecs.encode_command(1.0, 10**9)
    out_m, out_e = Measurement(), Estimate()
    cases = {
        "measurement encode": lambda: codecs.encode_measurement(m, 10**9),
        "measurement fill+serialize": lambda: serialize_message(conv.fill_measurement(meas_msg, m, 10**9)),
        "measurement decode+parse": lambda: conv.parse_measurement(MEASUREMENT.decode(meas_b), 1, 1.0, out_m),
        "measurement deserialize+parse": lambda: conv.parse_measurement(
            deserialize_message(meas_b, JointState), 1, 1.0, out_m),
        "estimate encode": lambda: codecs.encode_estimate(e, 10**9),
        "estimate fill+serialize": lambda: serialize_message(conv.fill_estimate(est_msg, e, 10**9)),
        "estimate decode+parse": lambda: conv.parse_estimate(ESTIMATE.decode(est_b), out_e),
        "estimate deserialize+parse": lambda: conv.parse_estimate(deserialize_message(est_b, JointState), out_e),
        "command encode": lambda: codecs.encode_command(1.0, 10**9),
        "command fill+serialize": lambda: serialize_message(conv.fill_command(cmd_msg, 1.0, 10**9)),
        "command decode+parse": lambda: conv.parse_command(COMMAND.decode(cmd_b)),
        "command deserialize+parse": lambda: conv.parse_command(deserialize_message(cmd_b, JointState)),
        "stamp_ns": lambda: codecs.stamp_ns(meas_b),
    }
    return {k: min(timeit.repeat(f, timer=time.thread_time, number=number, repeat=repeat)) / number * 1e6
            for k, f in cases.items()}


def test_timings_printed():
    for k, us in timings(number=200, repeat=3).items():
        print(f"{k:32s} {us:7.2f} µs")


if __name__ == "__main__":
    for k, us in timings(number=20000, repeat=7).items():
        print(f"{k:32s} {us:7.2f} µs")
