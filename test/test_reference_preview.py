"""The reference preview (issue 11, item 2): /lepex/reference off the per-sample path.

- codec (ROS-free, lepex_ros.interfaces): the byte template and the numpy decoder against rclpy's
  own serialize/deserialize (random values, NaN and inf included, frame_ids of every length, the
  point-by-point path), every malformed layout rejected naming the problem;
- the sampling rule (PreviewRing): newest preview starting at or before the stamp, point
  round((k - start)/T), second-order Taylor: on a sine at jittered realtime stamps to ~1e-6 N, at
  lockstep stamps exactly the points;
- force_reference in-process: points, spacing, horizon, refresh only when the stamps moved, the
  first preview at once after the first measurement (its own thread, not the poll timer), a switch
  2 samples after the newest stamp, rate limiting across previews and from the first measured
  force, clipping, parameter checks; a 1 kHz wall-clock stream with "now" from the measurement
  stamps and from the wall clock (``now_source``; the rest of that in test_reference_clock.py);
- force_controller in-process: the reference it computes with (recorded from ``ForceLoop.compute``)
  is the rule's value; a sample before any preview waits; a sample past the newest preview's end is
  answered 0 V with ERROR ``reference preview ran out`` (realtime, wall-clock stamps) and recovers
  at once when a covering preview arrives; in lockstep (sim-time stamps) it waits instead; bad
  previews are rejected by reason and the stored one is kept.

The nodes run in this process on one executor (their topics remapped per test, own ROS domain,
localhost discovery); no subprocess.
"""
from __future__ import annotations

import itertools
import math
import os
import threading
import time

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from ros_test_utils import free_domain
from lepex_ros.core.loop import Estimator, SimDriver
from lepex_ros.core.params import dump_config, load_config
from lepex_ros.core.references import parse_reference_spec
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.interfaces import (PREVIEW_MAX_POINTS, Preview, PreviewEncoder, PreviewError, PreviewRing,
                                  WALL_CLOCK_MIN_NS, check_preview, decode_preview, preview_span_ns)
from lepex_ros.ros import conversions as conv
from lepex_ros.ros.node_utils import COMMAND_QOS, LOOP_QOS

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CFG = load_config(os.path.join(REPO_ROOT, "config", "paper_rig.yaml"))
T_NS = 1_000_000
SINE = parse_reference_spec("sine")          # 200 sin(3 pi t) N, r''' up to 1.67e5 N/s^3
DOMAINS = [220 + (os.getpid() + i) % 10 for i in range(10)]
TIMEOUT_S = 3.0


def _rand_preview(rng, n, specials=False):
    r, dr, ddr = rng.normal(0, 300, n), rng.normal(0, 1e4, n), rng.normal(0, 1e6, n)
    if specials and n >= 3:
        r[1], dr[2], ddr[0] = math.nan, math.inf, -math.inf
    return r, dr, ddr


def _msg(start_ns, r, dr, ddr, frame_id="", period_ns=T_NS, effort=False):
    msg = conv.fill_preview(JointTrajectory(), start_ns, period_ns, r, dr, ddr)
    msg.header.frame_id = frame_id
    if effort:
        for p in msg.points:
            p.effort = [1.5, 2.5]
    return msg


def _same(a, b) -> bool:
    """Equal as floats, NaN equal to NaN (bitwise for finite values)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


# ================================================================= codec
@pytest.mark.parametrize("n", [1, 2, 3, 101, 1000])
def test_encoder_bytes_deserialize_to_the_preview(n):
    rng = np.random.default_rng(n)
    r, dr, ddr = _rand_preview(rng, n, specials=True)
    start = 1_765_000_000_123_456_789
    data = PreviewEncoder(n, T_NS).encode(start, r, dr, ddr)
    msg = deserialize_message(data, JointTrajectory)
    assert conv.stamp_to_ns(msg.header.stamp) == start and msg.header.frame_id == ""
    assert list(msg.joint_names) == ["load_force"] and len(msg.points) == n
    assert _same([p.positions[0] for p in msg.points], r) and _same([p.velocities[0] for p in msg.points], dr)
    assert _same([p.accelerations[0] for p in msg.points], ddr)
    assert all(len(p.positions) == len(p.velocities) == len(p.accelerations) == 1 and len(p.effort) == 0
               for p in msg.points)
    assert [p.time_from_start.sec * 10**9 + p.time_from_start.nanosec for p in msg.points] == [i * T_NS for i in range(n)]
    # and rclpy's own serialization of that message decodes to the same (its buffer has other padding)
    p = decode_preview(serialize_message(msg))
    assert p.start_ns == start and p.n == n and p.joint_names == ["load_force"]
    assert _same(p.r[:n], r) and _same(p.dr[:n], dr) and _same(p.ddr[:n], ddr)
    assert np.array_equal(p.tfs_ns[:n], np.arange(n) * T_NS)
    assert preview_span_ns(data) == (start, start + (n - 1) * T_NS)
    assert conv.new_preview_encoder(n, T_NS).encode(start, r, dr, ddr) == data


@pytest.mark.parametrize("frame_id", ["", "a", "ab", "abc", "abcd", "rig/ankle_joint"])
@pytest.mark.parametrize("effort", [False, True])
def test_decoder_reads_any_rclpy_serialized_preview(frame_id, effort):
    """Every alignment of the points (frame_id length) and the point-by-point path (effort values)."""
    rng = np.random.default_rng(len(frame_id) + 7 * effort)
    for n in (1, 2, 5, 64):
        r, dr, ddr = _rand_preview(rng, n, specials=True)
        msg = _msg(42 * T_NS + 7, r, dr, ddr, frame_id, effort=effort)
        msg.points[-1].time_from_start.sec = 3          # decoded as given (checked by check_preview)
        p = decode_preview(serialize_message(msg))
        assert p.start_ns == 42 * T_NS + 7 and p.n == n and p.joint_names == ["load_force"]
        assert _same(p.r[:n], r) and _same(p.dr[:n], dr) and _same(p.ddr[:n], ddr)
        expect = np.arange(n) * T_NS
        expect[-1] = 3 * 10**9 + (n - 1) * T_NS % 10**9
        assert np.array_equal(p.tfs_ns[:n], expect)
        q = conv.preview_from_msg(msg, Preview())        # the message path agrees
        assert q.start_ns == p.start_ns and _same(q.r[:n], r) and np.array_equal(q.tfs_ns[:n], p.tfs_ns[:n])


def test_malformed_previews_rejected_naming_the_problem():
    good = PreviewEncoder(5, T_NS).encode(T_NS, [1.0] * 5, [0.0] * 5, [0.0] * 5)
    for cut in (0, 3, 10, 20, 39, 44, 60, len(good) - 1):
        if cut >= len(good) - 8 and cut > 44:
            continue          # the trailing padding may go
        with pytest.raises(PreviewError) as info:
            decode_preview(good[:cut])
        assert info.value.reason == "layout" and "reference preview" in str(info.value)

    def bad(mutate, reason, words):
        msg = _msg(T_NS, [1.0, 2.0, 3.0], [0.0] * 3, [0.0] * 3)
        mutate(msg)
        with pytest.raises(conv.BadMessage) as info:
            conv.parse_preview(serialize_message(msg), Preview(), T_NS, conv.InputBounds.from_plant(CFG.plant))
        assert info.value.reason == reason, str(info.value)
        assert all(w in str(info.value) for w in words), str(info.value)

    def two_positions(m):
        m.points[1].positions = [1.0, 2.0]

    def no_velocity(m):
        m.points[0].velocities = []

    def spacing(m):
        m.points[2].time_from_start.nanosec = 3 * T_NS

    def first_tfs(m):
        for p in m.points:
            p.time_from_start.nanosec += T_NS

    def not_increasing(m):
        m.points[2].time_from_start.nanosec = T_NS

    def joint(m):
        m.joint_names = ["ankle"]

    def empty(m):
        m.points = []

    def r_nan(m):
        m.points[1].positions = [math.nan]

    def ddr_inf(m):
        m.points[2].accelerations = [-math.inf]

    def r_far(m):
        m.points[2].positions = [1e5]

    def dr_far(m):
        m.points[0].velocities = [1e9]

    bad(two_positions, "layout", ["point 1", "positions"])
    bad(no_velocity, "layout", ["point 0", "velocities"])
    bad(spacing, "layout", ["point 2", "3000000 ns", "2000000 ns"])
    bad(first_tfs, "layout", ["first point", "not 0"])
    bad(not_increasing, "layout", ["point 2"])
    bad(joint, "layout", ["ankle"])
    bad(empty, "layout", ["no point"])
    bad(r_nan, "non_finite", ["point 1", "r is not finite"])
    bad(ddr_inf, "non_finite", ["point 2", "r''"])
    bad(r_far, "out_of_range", ["point 2", "r = 100000", "5362.5"])
    bad(dr_far, "out_of_range", ["point 0", "r' = 1e+09"])
    with pytest.raises(ValueError):
        PreviewEncoder(PREVIEW_MAX_POINTS + 1, T_NS)
    big = _msg(0, [0.0] * (PREVIEW_MAX_POINTS + 1), [0.0] * (PREVIEW_MAX_POINTS + 1), [0.0] * (PREVIEW_MAX_POINTS + 1))
    with pytest.raises(PreviewError, match="more than"):
        decode_preview(serialize_message(big))
    # a preview whose spacing is not the receiver's period
    with pytest.raises(PreviewError, match="points every T = 2000000 ns"):
        check_preview(decode_preview(good), 2 * T_NS)
    # not a CDR message at all
    with pytest.raises(conv.BadMessage):
        conv.parse_preview(b"\x00\x00\x00\x00" + bytes(40), Preview(), T_NS)


# ================================================================= the rule
def _sine_preview(start_ns, t0_ns, n=101, ref=SINE) -> Preview:
    rows = [ref.sample((start_ns + i * T_NS - t0_ns) / 1e9) for i in range(n)]
    return Preview().set_points(start_ns, T_NS, *zip(*rows))


@pytest.mark.parametrize("jitter_ns", [150_000, 300_000])
def test_taylor_on_a_sine_at_jittered_realtime_stamps(jitter_ns):
    """Realtime stamps are the wall clock at sampling, off the grid (and so is each preview's start):
    the Taylor step recovers the profile at the stamp within max|r'''| |dt|^3 / 6 per sample, i.e. to
    ~1e-6 N for stamps within +-0.15 ms of the grid (|dt| <= 0.3 ms), 3.5e-6 N at worst (|dt| = T/2)."""
    rng = np.random.default_rng(3)
    t0 = 1_765_432_100_000_000_000
    ring = PreviewRing()
    worst = [0.0, 0.0, 0.0]
    jerk = 200.0 * (3.0 * math.pi) ** 3                 # max |r'''| of 200 sin(3 pi t)
    stamps = t0 + np.arange(2000) * T_NS + rng.integers(-jitter_ns, jitter_ns + 1, 2000)
    stamps[0] = t0
    for start_k in range(0, 2000, 20):    # a preview every 20 samples from the newest stamp, as force_reference does
        p = _sine_preview(int(stamps[start_k]), t0)
        ring.spare().copy_from(p)
        ring.commit()
        for j in range(20):
            k = int(stamps[start_k + j])
            status, got = ring.sample(k)
            assert status == ring.COVERED
            dt = (k - p.start_ns - round((k - p.start_ns) / T_NS) * T_NS) / 1e9
            want = SINE.sample((k - t0) / 1e9)
            assert abs(got[0] - want[0]) <= jerk * abs(dt) ** 3 / 6 * 1.001 + 1e-9, (k, dt)
            worst = [max(w, abs(g - e)) for w, g, e in zip(worst, got, want)]
    if jitter_ns <= 150_000:
        assert worst[0] <= 1e-6, worst       # N
        assert worst[1] <= 1e-2, worst       # N/s: the error there is r''' dt^2 / 2
    print(f"\nTaylor at stamps within +-{jitter_ns / 1e6:g} ms of the grid: max |r error| {worst[0]:.2e} N, "
          f"|r' error| {worst[1]:.2e} N/s, |r'' error| {worst[2]:.3g} N/s^2")


def test_lockstep_stamps_give_the_points_exactly():
    ring = PreviewRing()
    ring.spare().copy_from(_sine_preview(0, 0))
    ring.commit()
    ring.spare().copy_from(_sine_preview(37 * T_NS, 0))
    ring.commit()
    for k in range(0, 138):
        status, got = ring.sample(k * T_NS)
        assert status == ring.COVERED and got == SINE.sample(k * T_NS / 1e9)     # bit for bit


def test_ring_rule_newest_starting_at_or_before_the_stamp():
    ring = PreviewRing(size=3)
    assert ring.sample(5)[0] == ring.BEFORE
    a = Preview().set_points(10 * T_NS, T_NS, [1.0] * 11, [0.0] * 11, [0.0] * 11)
    b = Preview().set_points(14 * T_NS, T_NS, [2.0] * 11, [0.0] * 11, [0.0] * 11)   # a switch
    for p in (a, b):
        ring.spare().copy_from(p)
        ring.commit()
    assert ring.sample(9 * T_NS)[0] == ring.BEFORE
    assert ring.sample(13 * T_NS) == (ring.COVERED, (1.0, 0.0, 0.0))      # before the switch: the older one
    assert ring.sample(14 * T_NS) == (ring.COVERED, (2.0, 0.0, 0.0))
    assert ring.sample(24 * T_NS)[0] == ring.COVERED
    assert ring.sample(24 * T_NS + T_NS // 2)[0] == ring.BEYOND            # rounds to point 11 of 11
    assert ring.sample(24 * T_NS + T_NS // 2 - 1)[0] == ring.COVERED
    # a preview that starts earlier but arrived later is the newest for its stamps
    c = Preview().set_points(12 * T_NS, T_NS, [3.0] * 3, [0.0] * 3, [0.0] * 3)
    ring.spare().copy_from(c)
    ring.commit()
    assert ring.sample(13 * T_NS)[1][0] == 3.0 and ring.sample(15 * T_NS)[0] == ring.BEYOND
    # the oldest is dropped: ring of 3
    ring.spare().copy_from(Preview().set_points(30 * T_NS, T_NS, [4.0], [0.0], [0.0]))
    ring.commit()
    assert ring.sample(11 * T_NS)[0] == ring.BEFORE and ring.count == 4


# ================================================================= nodes in this process
@pytest.fixture(scope="module")
def ros_context():
    saved = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ["ROS_DOMAIN_ID"] = free_domain(DOMAINS)
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


_PREFIX = itertools.count()
SCHEMA = [Parameter(f"{group}.{key}", value=value) for group, values in dump_config(CFG).items()
          for key, value in values.items()]


class Harness:
    """This process's side: publishes measurements, estimates, previews; records previews, commands."""

    def __init__(self, ctx, **params):
        p = f"/pv{next(_PREFIX)}"
        self.topics = {t: f"{p}/{t}" for t in ("measurement", "estimate", "reference", "valve_command")}
        self.cli = ["--ros-args"] + [a for t in self.topics for a in ("-r", f"/lepex/{t}:={self.topics[t]}")]
        self.ctx = ctx
        self.node = Node(f"preview_test{p.replace('/', '_')}", context=ctx)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self.nodes = []
        self.previews: list[Preview] = []
        self.commands: dict[int, float] = {}
        self.command_log: list[tuple[int, float]] = []
        self.meas_pub = self.node.create_publisher(JointState, self.topics["measurement"], LOOP_QOS)
        self.est_pub = self.node.create_publisher(JointState, self.topics["estimate"], LOOP_QOS)
        self.ref_pub = self.node.create_publisher(JointTrajectory, self.topics["reference"], LOOP_QOS)
        self.subs = [
            self.node.create_subscription(JointTrajectory, self.topics["reference"], self._on_preview, LOOP_QOS,
                                          raw=True),
            self.node.create_subscription(JointState, self.topics["valve_command"], self._on_command, COMMAND_QOS),
        ]
        sc = get_scenario("paper")
        self.meas = SimDriver(CFG, sc).sample()
        self.est = Estimator(sc.model_params(CFG.plant), CFG, sc.initial_force_N).update(self.meas)

    def add(self, cls, **params):
        overrides = SCHEMA + [Parameter(k, value=v) for k, v in params.items()]
        node = cls(context=self.ctx, cli_args=self.cli, parameter_overrides=overrides)
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def _on_preview(self, data):
        try:
            self.previews.append(conv.parse_preview(data, Preview(), T_NS))
        except conv.BadMessage:
            pass                  # the broken ones this process sends itself

    def _on_command(self, msg):
        ns = conv.stamp_to_ns(msg.header.stamp)
        self.commands.setdefault(ns, msg.position[0])
        self.command_log.append((ns, msg.position[0]))

    def spin_until(self, done, timeout_s=TIMEOUT_S) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.005)
        return True

    def spin(self, seconds):
        self.spin_until(lambda: False, seconds)

    def connected(self, *pubs_subs) -> bool:
        return all((x.get_subscription_count() if hasattr(x, "get_subscription_count") else x.get_publisher_count()) > 0
                   for x in pubs_subs)

    def measurement(self, ns, force_N=None):
        m = conv.fill_measurement(conv.new_measurement_msg(), self.meas, ns)
        if force_N is not None:
            m.position[2] = force_N
        self.meas_pub.publish(m)

    def sample(self, ns):
        """Estimate then measurement of stamp ns (the controller's two per-sample inputs)."""
        self.est_pub.publish(conv.fill_estimate(conv.new_estimate_msg(), self.est, ns))
        self.measurement(ns)

    def preview(self, start_ns, r, dr=None, ddr=None):
        n = len(r)
        dr = [0.0] * n if dr is None else dr
        ddr = [0.0] * n if ddr is None else ddr
        self.ref_pub.publish(PreviewEncoder(n, T_NS).encode(start_ns, r, dr, ddr))

    def close(self):
        for node in self.nodes:
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()
        self.node.destroy_node()


@pytest.fixture
def harness(ros_context):
    h = Harness(ros_context)
    yield h
    h.close()


def _reference_node(h, **params):
    from lepex_ros.nodes.force_reference import ForceReferenceNode
    node = h.add(ForceReferenceNode, **params)
    assert h.spin_until(lambda: h.meas_pub.get_subscription_count() > 0 and h.subs[0].get_publisher_count() > 0,
                        10.0), "force_reference not matched"
    return node


def _controller(h, record=None, **params):
    from lepex_ros.nodes.force_controller import ForceControllerNode
    node = h.add(ForceControllerNode, **params)
    assert h.spin_until(lambda: h.meas_pub.get_subscription_count() > 0 and h.est_pub.get_subscription_count() > 0
                        and h.ref_pub.get_subscription_count() > 0 and h.subs[1].get_publisher_count() > 0,
                        10.0), "force_controller not matched"
    if record is not None:
        compute = node.loop.compute

        def recording(meas, est, ref):          # keyed by the stamp of the sample being answered
            record[node._answering] = tuple(ref)
            return compute(meas, est, ref)
        answer = node._answer

        def answering(slot):
            node._answering = slot.ns
            return answer(slot)
        node._answer = answering
        node.loop.compute = recording
    return node


def _new(h, n_before, timeout_s=TIMEOUT_S):
    assert h.spin_until(lambda: len(h.previews) > n_before, timeout_s), "no new preview"
    return h.previews[n_before]


# ---------------------------------------------------------------- force_reference
def test_reference_node_points_spacing_horizon_and_refresh(harness):
    h = harness
    node = _reference_node(h, **{"loop.start_blend_s": 0.0})    # the profile as it is (no bumpless start)
    h.spin(0.1)
    assert h.previews == []                                    # nothing before the first measurement
    h.measurement(0)
    first = _new(h, 0)
    assert first.start_ns == 0 and first.n == 101 and first.period_ns == T_NS          # 100 ms of 1 ms points
    assert np.array_equal(first.tfs_ns[:101], np.arange(101) * T_NS)
    assert [tuple(x) for x in zip(first.r[:101], first.dr[:101], first.ddr[:101])] == \
        [SINE.sample(i * T_NS / 1e9) for i in range(101)]     # exactly the profile (lockstep: = lepex sim)
    # no new stamp: no new preview, whatever the timer does
    h.spin(0.1)
    assert len(h.previews) == 1
    # the stamps moved: the next poll publishes from the newest one
    for k in range(1, 6):
        h.measurement(k * T_NS)
    p = _new(h, 1)
    assert p.start_ns == 5 * T_NS and p.n == 101
    assert [float(x) for x in p.r[:3]] == [SINE.sample(k * T_NS / 1e9)[0] for k in (5, 6, 7)]
    h.spin(0.1)
    assert len(h.previews) == 2
    _, _, values = node._diagnostics()
    assert values["previews"] == 2 and values["preview_points"] == 101 and values["newest_stamp_ns"] == 5 * T_NS
    assert values["preview_ahead_ms"] == "100.000" and int(values["polls"]) >= 5
    # a shorter horizon: published at once, from the newest stamp + 2 samples
    [ok] = node.set_parameters([Parameter("preview_horizon_s", value=0.05)])
    assert ok.successful, ok.reason
    p = _new(h, 2)
    assert p.start_ns == 7 * T_NS and p.n == 51
    for name, value, words in (("preview_period_s", 0.05, "below preview_horizon_s"),
                               ("preview_horizon_s", 0.0, ""), ("preview_horizon_s", 11.0, "")):
        [refused] = node.set_parameters([Parameter(name, value=value)])
        assert not refused.successful and words in refused.reason, (name, refused.reason)


def test_first_preview_follows_the_first_measurement_without_the_poll_timer(harness):
    """A 5 s poll period: the first preview still comes at once (the first-sample thread), and with
    the measured force as the rate limiter's start (10 N per sample at 1e4 N/s). The bumpless start's
    blend is off here (it would start the preview at the measured force: the next test)."""
    h = harness
    _reference_node(h, preview_period_s=5.0, preview_horizon_s=6.0, rate_limit_N_s=1e4,
                    **{"loop.start_blend_s": 0.0})
    h.spin(0.2)
    start = 1_765_000_000_000_000_000 if time.time_ns() > 1_765_000_000_000_000_000 else time.time_ns()
    t = time.monotonic()
    h.measurement(start, force_N=150.0)
    p = _new(h, 0, timeout_s=2.0)
    assert time.monotonic() - t < 2.0                         # far less than the 5 s poll period
    assert p.start_ns == start and p.n == 6001
    # from the measured 150 N down to the profile (0 N at t = 0) at 10 N per sample, then the profile
    assert list(p.r[:3]) == pytest.approx([140.0, 130.0, 120.0], abs=1e-9) and p.dr[0] == -1e4
    k = int(np.argmax(p.dr[:200] != -1e4))                    # the first point off the ramp
    assert 5 < k < 20 and p.r[k + 5] == SINE.sample((k + 5) * T_NS / 1e9)[0]


def test_first_preview_blends_from_the_measured_force_into_the_profile(harness):
    """The bumpless start (loop.start_blend_s 0.2 s, the default): a first measurement at 316.25 N (a rig
    pressurised with the valve closed) starts the first preview there, at rest (r' = 0), blending into
    the profile, whose own values the points from 0.2 s on are; no point rate-limited or clipped."""
    from lepex_ros.core.components.reference import StartBlend

    h = harness
    node = _reference_node(h, preview_horizon_s=0.5)
    h.measurement(0, force_N=316.25)
    p = _new(h, 0)
    assert p.start_ns == 0 and p.n == 501
    assert (p.r[0], p.dr[0], p.ddr[0]) == (316.25, 0.0, 0.0)
    blend = StartBlend(SINE, 316.25, 0.2)
    assert np.array_equal(p.r[:p.n], [blend.sample(i * T_NS / 1e9)[0] for i in range(p.n)])
    assert np.array_equal(p.r[200:p.n], [SINE.sample(i * T_NS / 1e9)[0] for i in range(200, p.n)])
    assert node.rate_limited == 0 and node.clipped_force == 0


def test_switch_two_samples_ahead_rate_limited_from_the_previous_preview(harness):
    h = harness
    node = _reference_node(h, rate_limit_N_s=1e4, **{"loop.start_blend_s": 0.0})
    h.measurement(0)
    _new(h, 0)
    for k in range(1, 11):
        h.measurement(k * T_NS)
    assert h.spin_until(lambda: h.previews[-1].start_ns == 10 * T_NS)
    n = len(h.previews)
    [ok] = node.set_parameters([Parameter("reference", value="sine:amplitude_N=200,offset_N=100")])
    assert ok.successful, ok.reason
    sw = _new(h, n)
    assert sw.start_ns == 12 * T_NS and node.switches == 1
    before = h.previews[n - 1].r[1]                            # the old preview's point at stamp 11
    assert sw.r[0] == pytest.approx(before + 10.0, abs=1e-9) and (sw.dr[0], sw.ddr[0]) == (1e4, 0.0)
    assert np.all(np.diff(sw.r[:sw.n]) <= 10.0 + 1e-9)
    new = parse_reference_spec("sine:amplitude_N=200,offset_N=100")
    assert sw.r[50] == new.sample(62 * T_NS / 1e9)[0]       # past the ramp: the new profile, same time base
    # the next refresh continues the ramp from what the controller has one sample earlier
    for k in range(11, 16):
        h.measurement(k * T_NS)
    p = _new(h, n + 1)
    assert p.start_ns == 15 * T_NS and p.r[0] == pytest.approx(sw.r[2] + 10.0, abs=1e-9)
    _, _, values = node._diagnostics()
    assert values["switches"] == 1 and values["change_previews"] == 1 and values["rate_limited"] >= 10


def test_clipping_over_the_preview_never_beyond_the_force_limit(harness):
    h = harness
    node = _reference_node(h)
    h.measurement(0)
    _new(h, 0)
    h.measurement(30 * T_NS)                  # sine at 30 ms: 200 sin(0.09 pi) = 55 N, rising
    assert h.spin_until(lambda: h.previews[-1].start_ns == 30 * T_NS)
    n = len(h.previews)
    [ok] = node.set_parameters([Parameter("plant.supply_pressure_Pa", value=5e5)])   # derived limit ~80 N
    assert ok.successful, ok.reason
    p = _new(h, n)
    limit = 0.9 * CFG.plant.area_A_m2 * 5e5
    assert p.start_ns == 32 * T_NS and np.max(np.abs(p.r[:p.n])) <= limit
    clipped = np.abs(p.r[:p.n]) == limit
    assert clipped.any() and np.all(p.dr[:p.n][clipped] == 0.0) and np.all(p.ddr[:p.n][clipped] == 0.0)
    _, _, values = node._diagnostics()
    assert values["clipped_force"] == int(clipped.sum()) and values["force_limit_N"] == f"{limit:.6g}"


@pytest.mark.parametrize("now_source", ["measurement", "auto"])
def test_refresh_keeps_the_preview_ahead_of_a_1khz_stream(harness, now_source):
    """Realtime-like: measurements at ~1 kHz wall (stamps = wall clock) for 1 s. ``now_source:
    measurement``: every preview starts on a stamp that was sampled; ``auto`` (the default): the first
    one does, the others start at the wall clock read at the poll (the measurement reader is closed
    after the first sample; test_reference_clock.py). Either way in order, and the refresh follows the
    stream (~50 Hz); the coverage left at each poll, horizon - period (80 ms) less the poll's lateness,
    is printed (measured here 80-97 ms; a timing figure, not asserted)."""
    h = harness
    node = _reference_node(h, now_source=now_source)
    sent = []
    stop = threading.Event()

    def stream():
        next_t = time.monotonic()
        while not stop.is_set() and len(sent) < 1000:
            ns = time.time_ns()
            h.measurement(ns)
            sent.append(ns)
            next_t += 1e-3
            time.sleep(max(0.0, next_t - time.monotonic()))

    th = threading.Thread(target=stream)
    th.start()
    try:
        h.spin_until(lambda: not th.is_alive(), 5.0)
    finally:
        stop.set()
        th.join()
    h.spin(0.1)
    _, _, values = node._diagnostics()
    starts = [p.start_ns for p in h.previews]
    assert starts == sorted(starts) and starts[0] in sent[:10]
    if now_source == "measurement":
        assert set(starts) <= set(sent) and int(values["polls"]) >= len(starts) - 1
        assert values["now_source"] == "measurement stamps"
    else:       # the wall clock: read after the first sample, before the end of this test
        assert len(set(starts)) == len(starts) and starts[-1] <= time.time_ns() and node.t0_ns in sent[:10]
        # the last stamp used: the first preview's start (the newest held at the first poll)
        assert values["now_source"].startswith("wall clock") and values["newest_stamp_ns"] == starts[0]
    assert len(starts) >= 10                     # ~50 in 1 s (fewer only if this process is starved)
    ahead = float(values["preview_ahead_min_ms"])   # timing: printed, judged by the benchmarks
    gaps = np.diff(starts) / 1e6
    print(f"\n1 kHz stream, 1 s, now_source {now_source}: {len(starts)} previews, start-to-start median {np.median(gaps):.1f} ms, "
          f"max {np.max(gaps):.1f} ms; least coverage left at a poll {ahead:.1f} ms (horizon 100, period 20)")


# ---------------------------------------------------------------- force_controller
REALTIME0 = 1_765_000_000_000_000_000       # a wall-clock epoch stamp (2025-12), realtime mode


def _realtime_start() -> int:
    return min(REALTIME0, time.time_ns() - 10 * 10**9)


def test_controller_samples_the_preview_with_taylor_at_jittered_stamps(harness):
    h = harness
    refs = {}
    ctl = _controller(h, record=refs)
    rng = np.random.default_rng(5)
    t0 = _realtime_start()
    assert t0 >= WALL_CLOCK_MIN_NS
    expected = PreviewRing()
    stamps = []
    jittered = t0 + np.arange(60) * T_NS + rng.integers(-150_000, 150_001, 60)   # a realtime sampler: tens of us
    jittered[0] = t0
    for start_k in (0, 20, 40):
        start = int(jittered[start_k])                # previews start on a sample's stamp
        p = _sine_preview(start, t0)
        expected.spare().copy_from(p)
        expected.commit()
        h.preview(start, p.r[:p.n], p.dr[:p.n], p.ddr[:p.n])
        assert h.spin_until(lambda: ctl.previews_received == len(stamps) // 20 + 1)
        for j in range(20):
            k = int(jittered[start_k + j])
            stamps.append(k)
            h.sample(k)
            assert h.spin_until(lambda: k in h.commands), f"no command for {k}"
    worst = 0.0
    for k in stamps:
        status, want = expected.sample(k)
        assert refs[k] == want                                  # the rule, bit for bit
        worst = max(worst, abs(refs[k][0] - SINE.sample((k - t0) / 1e9)[0]))
    assert worst <= 1e-6, worst
    _, _, values = ctl._diagnostics()
    assert values["previews_received"] == 3 and values["preview_runouts"] == 0 and values["rejected"] == 0
    assert values["preview_points"] == 101 and float(values["preview_ahead_ms"]) > 80.0


def test_controller_lockstep_exact_and_waits_when_the_preview_runs_out(harness):
    h = harness
    refs = {}
    ctl = _controller(h, record=refs)
    h.sample(0)                                           # before any preview: pending
    h.spin(0.1)
    assert 0 not in h.commands
    h.preview(0, *zip(*[SINE.sample(i * T_NS / 1e9) for i in range(10)]))
    assert h.spin_until(lambda: 0 in h.commands)          # answered once the preview arrived
    for k in range(1, 10):
        h.sample(k * T_NS)
        assert h.spin_until(lambda: k * T_NS in h.commands)
    assert all(refs[k * T_NS] == SINE.sample(k * T_NS / 1e9) for k in range(10))      # dt = 0: the points
    h.sample(10 * T_NS)                                   # past the preview, sim-time stamps: waits
    h.spin(0.2)
    assert 10 * T_NS not in h.commands and ctl.preview_runouts == 0
    h.preview(10 * T_NS, *zip(*[SINE.sample(i * T_NS / 1e9) for i in range(10, 20)]))
    assert h.spin_until(lambda: 10 * T_NS in h.commands) and h.commands[10 * T_NS] != 0.0
    assert refs[10 * T_NS] == SINE.sample(10 * T_NS / 1e9)
    _, _, values = ctl._diagnostics()
    assert values["waited_for_preview"] == 2 and values["preview_runouts"] == 0 and values["safe_commands"] == 0


def test_stale_preview_by_default_withholds_the_command(harness):
    """Default ``preview_runout: wait``: past the end of the preview no command goes out, so the
    driver's watchdog holds the last voltage and ramps to 0 V (no step); a covering preview resumes."""
    h = harness
    ctl = _controller(h)
    assert ctl.runout_mode == "wait"
    t0 = _realtime_start()
    h.preview(t0, [20.0] * 10)
    assert h.spin_until(lambda: ctl.previews_received == 1)
    for k in range(12):
        h.sample(t0 + k * T_NS)
        if k < 10:
            assert h.spin_until(lambda: t0 + k * T_NS in h.commands)
    h.spin(0.1)
    assert t0 + 10 * T_NS not in h.commands and t0 + 11 * T_NS not in h.commands
    assert ctl.safe_commands == 0
    h.preview(t0 + 10 * T_NS, [20.0] * 10)                # the reference is back: the waiting samples answered
    assert h.spin_until(lambda: t0 + 11 * T_NS in h.commands)


def test_stale_preview_holds_the_valve_safe_until_a_covering_preview(harness):
    """``preview_runout: auto`` in realtime (wall-clock stamps): the reference node is gone, its last
    preview covers 10 more samples; past them every sample is answered 0 V, ERROR names the run-out,
    and the first sample a new preview covers is commanded again (the law's states restarted)."""
    h = harness
    ctl = _controller(h, preview_runout="auto")
    t0 = _realtime_start()
    h.preview(t0, [20.0] * 10)
    assert h.spin_until(lambda: ctl.previews_received == 1)
    for k in range(14):
        h.sample(t0 + k * T_NS)
        assert h.spin_until(lambda: t0 + k * T_NS in h.commands)
    u = [h.commands[t0 + k * T_NS] for k in range(14)]
    assert all(v != 0.0 for v in u[:10]) and u[10:] == [0.0] * 4
    level, message, values = ctl._diagnostics()
    assert level == 2 and "reference preview ran out" in message and "0 V" in message
    assert values["preview_runouts"] == 4 and values["preview_runout_episodes"] == 1 and values["safe_commands"] == 4
    h.preview(t0 + 14 * T_NS, [20.0] * 10)                # the reference is back
    assert h.spin_until(lambda: ctl.previews_received == 2)
    h.sample(t0 + 14 * T_NS)
    assert h.spin_until(lambda: t0 + 14 * T_NS in h.commands) and h.commands[t0 + 14 * T_NS] != 0.0
    level, message, values = ctl._diagnostics()
    assert level != 2 and values["restarts_after_safe_hold"] == 1
    # a second run-out is a second episode; "wait" keeps such a sample pending instead
    h.sample(t0 + 30 * T_NS)
    assert h.spin_until(lambda: t0 + 30 * T_NS in h.commands) and h.commands[t0 + 30 * T_NS] == 0.0
    assert ctl.runout_episodes == 2
    [ok] = ctl.set_parameters([Parameter("preview_runout", value="wait")])
    assert ok.successful
    h.sample(t0 + 31 * T_NS)
    h.spin(0.1)
    assert t0 + 31 * T_NS not in h.commands
    [refused] = ctl.set_parameters([Parameter("preview_runout", value="sometimes")])
    assert not refused.successful and "auto, hold, wait" in refused.reason


def test_bad_previews_rejected_by_reason_the_stored_one_kept(harness):
    h = harness
    refs = {}
    ctl = _controller(h, record=refs)
    t0 = _realtime_start()
    h.preview(t0, [30.0] * 50)
    assert h.spin_until(lambda: ctl.previews_received == 1)
    good = serialize_message(_msg(t0 + 5 * T_NS, [1.0, 2.0, 3.0], [0.0] * 3, [0.0] * 3))

    def broken(mutate):
        msg = _msg(t0 + 5 * T_NS, [99.0] * 60, [0.0] * 60, [0.0] * 60)
        mutate(msg)
        return serialize_message(msg)

    def nan(m):
        m.points[3].positions = [math.nan]

    def far(m):
        m.points[0].positions = [1e5]

    def spacing(m):
        m.points[7].time_from_start.nanosec += 50_000

    def name(m):
        m.joint_names = ["valve"]

    def future(m):                      # 100 s ahead of the wall clock (bound: 1 s)
        conv.set_stamp_ns(m.header.stamp, time.time_ns() + 100 * 10**9)

    cases = [(broken(nan), "non_finite"), (broken(far), "out_of_range"), (broken(spacing), "layout"),
             (broken(name), "layout"), (good[:30], "layout"), (broken(future), "stamp_future")]
    for data, _ in cases:
        h.ref_pub.publish(data)
    ok = h.spin_until(lambda: ctl.rejected["reference"] == len(cases))
    assert ok, (ctl.rejected, ctl.rejects.values())
    for k in range(10):
        h.sample(t0 + k * T_NS)
        assert h.spin_until(lambda: t0 + k * T_NS in h.commands)
    assert all(refs[t0 + k * T_NS] == (30.0, 0.0, 0.0) for k in range(10))   # the stored preview, not 99 N
    _, _, values = ctl._diagnostics()
    assert values["rejected_reference"] == len(cases) and values["previews_received"] == 1
    assert values["rejected_non_finite"] == 1 and values["rejected_out_of_range"] == 1
    assert values["rejected_layout"] == 3 and values["rejected_stamp_future"] == 1
    assert values["preview_runouts"] == 0 and values["safe_commands"] == 0
