"""``force_reference``: publishes on /lepex/reference a *preview* of the coming force reference.

Off the per-sample path: this node does not answer measurements. It publishes, about every
``preview_period_s`` (50 Hz), a ``trajectory_msgs/JointTrajectory`` covering the next
``preview_horizon_s`` (100 ms) of the reference on the sample grid; the controller samples the
newest preview at each measurement's stamp (docs/ros_interfaces.md, the rule:
:meth:`lepex_ros.interfaces.PreviewRing.sample`). Which profiles and grids are accepted and how a
preview is shaped (rate limit, clip, continuity) is ROS-free, :mod:`lepex_ros.core.components.reference`.

The preview
-----------
``header.stamp`` = the stamp of the first point (a sample stamp), then ``n = round(horizon / T) +
1`` points every sample period T (``loop.sample_period_s``): ``positions [r]``, ``velocities
[r']``, ``accelerations [r'']``, ``time_from_start = i T``, ``joint_names [load_force]``. Point i
is the profile at ``t = (start + i T - t0)`` with t0 the stamp of the first measurement this node
saw, the time base of the previous one-point-per-sample design (a lockstep run, stamps k T, samples
it at k T exactly: the run equals ``lepex sim``). Published as raw CDR bytes from a preallocated
template (:func:`~lepex_ros.ros.conversions.new_preview_encoder`; deserializing a 101-point
JointTrajectory costs ~2 ms in rclpy, the controller reads the bytes with numpy in ~0.1 ms).

How the node knows "now" (``now_source``, below). The first measurement, always: a raw reader of
/lepex/measurement (best effort, keep last 10) on a private node that no executor spins (like
hydraulic_driver's command reader). The very first measurement is waited for by a short-lived
thread blocked in an rcl wait set on that reader (no executor involved), so the first preview goes
out right after the first sample instead of up to one poll period later (realtime: every sample
before it waits in the controller, which the driver counts as late). Its stamp (the oldest held
one, so the first preview covers from the first sample this node could see) passes the stamp
checks and becomes the time base t0; its measured force seeds the rate limiter.

After that, every ``preview_period_s`` (a steady-clock timer) "now" is read from one of two sources:

- **the wall clock** (realtime, the default there): the driver stamps each sample with
  ``time.time_ns()`` at its tick, on this machine, so this node's ``time.time_ns()`` *is* "now"
  on the stamps' clock, and the measurement reader is destroyed right after the first sample
  (``now_source`` diagnostics: ``wall clock (measurement reader closed after the first sample)``).
  Why: the reader was there only to learn "now", yet every 1 kHz sample the driver publishes is
  delivered to it whether it is taken or not: ~35 us in the driver's publish per matched reader
  and ~20-60 us in this process per delivery, on a 2-core machine that the 1 kHz stack keeps
  CPU-bound. Measured: this process ~10 % CPU with the reader, ~5 % without, and the driver's
  publish cheaper. What it means for safety: if the driver stops, this node keeps publishing
  previews that start at the wall clock; harmless, the controller has no samples to answer with
  them (and a new sample is covered as before). If this node dies, the controller's newest preview
  runs out exactly as before (below). A clock step back is not followed: "now" stays where it was
  until the wall clock passes it again (the previews stop meanwhile, as they did when the stamps,
  checked against the previous one, went back).
- **the measurement stamps** (lockstep: sim-time stamps k T, decades before the wall clock; or
  ``now_source: measurement``): the reader stays and is polled: the held messages are taken as
  bytes and only the newest stamp is read (a few struct reads, no per-sample callback) and checked.

At each poll, when "now" has moved since the last preview's start, a new preview starting at "now"
is published: the coverage left at the next poll would otherwise fall below ``horizon - period``.
So while this node runs, the controller's newest preview reaches 80-100 ms (horizon - period ..
horizon) past the newest sample, less the poll's lateness (with the wall clock a little more: the
sample newest at the controller was stamped before "now" was read); a dead node leaves it that much
to run before the controller's safe hold (docs/safety.md). A preview starting at the wall clock is
off the samples' grid by up to T/2, which the controller's second-order Taylor step absorbs (realtime
stamps are off the grid anyway: jitter of the tick).
Lockstep: the sim advances ~300 samples/s here, i.e. ~6 samples per 20 ms poll, far inside the
100-sample horizon; if a preview did run out (a lockstep loop faster than horizon / period =
5000 samples/s), the controller waits for the next one (sim-time stamps), so lockstep stays exact.

Parameters:
- ``reference`` (string, default ``sine``: the paper's 200 sin(3 pi t) N): the profile in the CLI
  form ``KIND:key=value,...`` (:func:`lepex_ros.core.references.parse_reference_spec`).
  ``set_parameters`` switches the profile on the same time base; a bad spec is refused with the
  parser's message (kinds and keys) and the old profile kept. The switch is published at once: a
  preview starting at the newest stamp known + 2 samples (what the previous previews cover before
  that stays, so the samples in flight keep the old profile; two samples leave the message time to
  reach the controller). A change of ``force_limit_N``, ``rate_limit_N_s``, ``preview_horizon_s``
  or a schema parameter is published the same way.
- ``preview_horizon_s`` (0.1 s, > 0) and ``preview_period_s`` (0.02 s, below the horizon): the span
  of a preview and the poll period. The horizon is at most (PREVIEW_MAX_POINTS - 1) T (10 s at 1 kHz).
- ``force_limit_N`` (default 0 = derived: 0.9 A1 p_s of the schema's plant, 1608.75 N on the
  paper rig, i.e. 90 % of the stall force at supply pressure, which leaves the controller some
  authority; > 0: that value) and ``rate_limit_N_s`` (default 2e5 N/s = 200 N per 1 ms sample:
  more than 10x the fastest shipped profile, the 150 N step in 20 ms at 1.4e4 N/s, so it acts on
  jumps only; 0 = no rate limit). **Refused at set time**: a profile whose peak |r| exceeds the
  force limit, or whose steepest |r'| exceeds the rate limit, is refused (start-up: the node
  exits with code 2; ``set_parameters``: refused, the old profile kept), the reason naming the
  profile's value and the limit; so is a limit change below the current profile's. Peak and
  rate come from the profile's parameters (sine, chirp: exact; multisine: the sum of the
  components' amplitudes and rates, an upper bound; step: 15/8 amplitude / rise_s, an ideal step
  (rise_s 0) being a jump, refused unless the rate limit is 0; gait and others: the maximum of the
  sampled profile over a stride / 10 s). **Clipped at run time**, over the preview's points: the
  change of r from the previous point to rate_limit_N_s times the stamp interval (r' =
  +-rate_limit_N_s, r'' = 0 while limited: ``rate_limited``), then r to +-force_limit_N (r' = r'' =
  0 while clipped: ``clipped_force``; applied last, so no published point is ever beyond the force
  limit, also while a lowered limit is being reached). The previous point of a preview's first one is the point the
  controller would use at the stamp one period earlier (the newest earlier preview, by the
  controller's rule), so the limits hold across previews; the first preview is rate-limited from
  the measured force of the first measurement when that is finite. What can still trigger it: a
  profile switch (the new profile starts where it is at that time), a jump of the time base, a
  plant change lowering the derived force limit. Unclipped points are published exactly as the
  profile gives them. Counters count each stamp once per profile (the points beyond the previous
  preview's end, or from the start of a preview published for a change).
- The bumpless start (schema ``loop.start_blend_s``, ``loop.start_blend_min_N``;
  :func:`~lepex_ros.core.components.reference.start_blend`): when the first measured force is off
  the profile's start by more than ``start_blend_min_N`` (a rig pressurised with the valve closed
  starts at (A1 - A2) p_s/2 = 316 N), the points of the first ``start_blend_s`` of the time base are
  a blend from that force into the profile (quintic smoothstep: r' = r'' = 0 at the start, the
  profile's own values from ``start_blend_s`` on), so the loop starts where the rig is. Decided
  once per time base, against the profile at the first preview; a profile switched during the blend
  is blended into from the same force (after it, the blend is the profile exactly). A start on the profile (the sim backend's,
  at rest at r(0)) is published exactly as before.
- ``now_source`` (string, default ``auto``): where "now" comes from once the time base is known.
  ``auto``: the wall clock when the first stamp is a wall-clock stamp (>= WALL_CLOCK_MIN_NS:
  realtime) of this machine's clock (at most SAME_CLOCK_TOLERANCE_S = 50 ms from it when polled;
  a driver on another host whose clock is off by more keeps the reader, logged once), the
  measurement reader being closed then; the measurement stamps otherwise (lockstep).
  ``measurement``: always the polled measurement stamps (the reader stays; the behaviour before
  ``now_source`` existed; the choice for a driver on another host). ``wall_clock``: the wall clock
  for any wall-clock stamps, without the 50 ms check (the driver's clock is this one, e.g. a first
  sample polled late); with sim-time stamps (lockstep) the wall clock would put every preview
  decades past the samples, so the measurement stamps are used and WARN says so.
  ``set_parameters`` may change it at any time: to ``measurement`` re-opens the reader (the
  previews then wait until the stamps pass the last preview's start), to ``auto`` /
  ``wall_clock`` closes it (realtime). Anything else is refused naming the parameter, the value
  and the allowed values (start-up: exit code 2), the old value kept.
- ``max_consecutive_rejects``, ``input_check.max_stamp_jump_samples``,
  ``input_check.max_clock_lead_s``: stamp checks (:class:`~lepex_ros.ros.node_utils.StampGate`) of
  the polled stamps: malformed, older than the last used (``stamp_past``) or too far ahead
  (``stamp_future``; the jump bound is max_stamp_jump_samples periods plus how far the stamps may
  have moved since the last accepted poll: up to the wall clock for wall-clock stamps, 2x the wall
  time elapsed for sim time; consecutive polls are ~20 samples apart) are not used, counted
  (``rejected_<reason>``, ``last_rejection``) and reported as WARN, ERROR while more than
  ``max_consecutive_rejects`` were in a row. Only the polled (newest) stamps are judged; with the
  wall clock as "now", only those of the first poll.
- the whole schema (``declare_schema``), of which ``loop.sample_period_s`` (the grid) and the
  ``plant`` (the derived force limit) are used.

Diagnostics (1 Hz) also name the source of "now": ``now_source`` (``measurement stamps`` or ``wall
clock (measurement reader closed after the first sample)``), ``now_source_param`` (the parameter),
``now_ns`` ("now" at the last poll) next to ``newest_stamp_ns`` (the newest measurement stamp used;
with the wall clock, the last one before the reader closed), ``first_stamp_age_ms`` (this machine's
wall clock minus the newest stamp at the poll that gave t0), ``polls`` (polls of the reader: they
stop when it is closed) and ``reader_closes``.
"""
from __future__ import annotations

import math
import threading
import time

import numpy as np
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from lepex_ros.core.components.reference import (DERIVED_FORCE_LIMIT_FRACTION, check_preview_limits,  # noqa: F401
                                                 continuity, derived_force_limit_N, force_limit_N, preview_points,
                                                 profile_extremes, profile_violation, shape_preview,
                                                 StartBlend, start_blend)
from lepex_ros.core.references import Reference, describe_reference_kinds, format_reference_spec, parse_reference_spec
from lepex_ros.interfaces import PREVIEW_MAX_POINTS, WALL_CLOCK_MIN_NS, PreviewRing
from lepex_ros.ros.conversions import BadMessage, new_preview_encoder, raw_stamp_ns
from lepex_ros.ros.node_utils import (ERROR, MAX_REJECTS_SPEC, MEASUREMENT_TOPIC, OK, REFERENCE_TOPIC,
                                      STAMP_CHECK_SPECS, WARN, DiagnosticsPublisher, RejectStats,
                                      declare_checked_parameter, declare_node_parameters, node_spec, run_node,
                                      stamp_gate, take_all)
from lepex_ros.ros.params import declare_schema

NODE_NAME = "force_reference"
SWITCH_LEAD_SAMPLES = 2              # a change takes effect this many samples after the newest stamp known
FIRST_SAMPLE_WAIT_S = 0.5            # the first-sample thread re-checks its stop flag this often
NOW_SOURCES = ("auto", "measurement", "wall_clock")   # the now_source parameter (module docstring)
NOW_FROM_STAMPS = "measurement stamps"
NOW_FROM_WALL_CLOCK = "wall clock (measurement reader closed after the first sample)"
NOW_FROM_LOOP = "the loop manager's sample stamps (stepped)"
# now_source auto: the wall clock only if the first stamps were at most this far from this machine's
# wall clock when polled (a driver on another host, its clock off by more, keeps the reader). Below
# horizon - period (80 ms): an offset it lets through still leaves the controller preview to spare.
SAME_CLOCK_TOLERANCE_S = 0.05

# The preview writer: reliable, 50 previews (1 s at 50 Hz) of history for a reader that stalls (the
# recorder at nice 19); a preview is ~5.7 kB, so the loop topics' 1000-deep writer history would
# hold 5.7 MB for nothing.
PREVIEW_WRITER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.VOLATILE)

# The measurement reader (the first sample; "now" unless the wall clock is): best effort, keep last
# 10. Only the newest stamp matters: a reliable reader that falls behind (this node is not in the
# loop's priority chain) is repaired in order, i.e. it would get the backlog first and the newest
# sample last; best effort gets what is sent now and costs the driver's writer no acknowledgements.
# A lost sample only means the next one is "now".
NOW_READER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.BEST_EFFORT,
                            durability=DurabilityPolicy.VOLATILE)

LIMIT_SPECS = (
    node_spec("force_limit_N", 0.0, "N", 0.0, 1e7,
              "largest |r| published; 0: derived, 0.9 plant.area_A_m2 plant.supply_pressure_Pa. Profiles whose "
              "peak exceeds it are refused, published values clipped to it"),
    node_spec("rate_limit_N_s", 2e5, "N/s", 0.0, 1e12,
              "largest |r'| and change of r per second published; 0: none. Profiles steeper than it are "
              "refused, published values rate-limited"),
)
PREVIEW_SPECS = (
    node_spec("preview_horizon_s", 0.1, "s", 0.0, 10.0,
              "span of each /lepex/reference preview (points every loop.sample_period_s from the newest "
              "sample); what the controller has left when this node stops", lo_open=True),
    node_spec("preview_period_s", 0.02, "s", 0.0, 10.0,
              "poll and re-publish period of the preview (steady clock); below preview_horizon_s", lo_open=True),
)
SPECS = LIMIT_SPECS + PREVIEW_SPECS + (MAX_REJECTS_SPEC,) + STAMP_CHECK_SPECS


def _now_source(value: str) -> str:
    if value not in NOW_SOURCES:
        raise ValueError(f"unknown now_source {value!r}; allowed: {', '.join(NOW_SOURCES)}")
    return value


class _Stamp:
    """What StampGate.check reads of a stamp."""

    __slots__ = ("sec", "nanosec")

    def __init__(self):
        self.sec = self.nanosec = 0


class ForceReferenceNode(Node):
    """``stepped``: built for the loop manager (``ros.loop_manager``): no measurement reader, no poll
    timer, no first-sample thread; :meth:`step` with each sample's stamp is "now" (the first is the
    time base) and publishes a preview every ``preview_period_s`` of stamps; ``lock``: the lock the
    manager's tick holds; ``outbox``: where the previews go to be published."""

    def __init__(self, stepped: bool = False, lock=None, outbox=None, **node_kwargs):
        super().__init__(NODE_NAME, **node_kwargs)
        # timer, parameter callbacks (executor) and the first-sample thread; stepped: the tick too
        self._lock = lock if lock is not None else threading.RLock()
        self.stepped = stepped
        self._outbox = outbox
        self._fresh = False             # stepped: a preview was published since the last step
        # All groups, although only loop.sample_period_s and the plant are read: cross-group
        # constraints (e.g. loop.plant_substeps against the plant's leakage pole) are then checked
        # against the rig's own plant, not the schema defaults, exactly as in the other nodes.
        self.params = declare_schema(self)
        self.limits = declare_node_parameters(self, SPECS, self._set_limits, check=self._check_limits)
        self.reference: Reference = declare_checked_parameter(
            self, "reference", "sine",
            "force reference profile KIND:key=value,... (list items separated by '|'); a change is published at "
            "once and takes effect 2 samples after the newest one, keeping the time base; refused when its peak "
            "or steepest rate exceeds force_limit_N / rate_limit_N_s", self._parse_reference,
            self._set_reference, allowed=describe_reference_kinds())
        self.now_mode: str = declare_checked_parameter(
            self, "now_source", "auto",
            "where \"now\" (the start of each preview) comes from once the first measurement gave the time base: "
            "auto (the wall clock when the stamps are wall-clock stamps, i.e. realtime: the measurement reader "
            "is then closed, saving its per-sample delivery cost; the measurement stamps otherwise, i.e. "
            "lockstep; and the first stamp within 50 ms of this machine's wall clock), measurement (always poll "
            "the measurement reader: a driver on another host), wall_clock (as auto without the 50 ms check; "
            "WARN when the stamps are sim time)", _now_source, self._set_now_source,
            allowed="one of " + ", ".join(NOW_SOURCES))
        self.params.on_change.append(lambda cfg, changes: self._on_schema_change())
        self.rejects = RejectStats(self.limits["max_consecutive_rejects"])
        self.switches = 0
        self.previews = 0               # previews published
        self.change_previews = 0        # of them published at once for a change
        self.polls = 0                  # polls of the measurement reader
        self.reader_closes = 0          # times the reader was closed for the wall clock
        self.clipped_force = 0
        self.rate_limited = 0
        self.t0_ns: int | None = None   # the time base: stamp of the first measurement seen
        self.newest_ns: int | None = None          # "now": the newest stamp, or the wall clock (now_source)
        self.newest_stamp_ns: int | None = None    # the newest measurement stamp used
        self.first_stamp_age_ns: int | None = None  # wall clock - newest stamp at the poll that gave t0
        self._first_force: float = math.nan
        self._blend: StartBlend | None = None       # the bumpless start of this time base, if any
        self._blend_t0: int | None = None           # the time base it was decided for
        self._accepted_mono = 0         # monotonic ns of the last accepted poll
        self._counted_to_ns = -1        # limit counters: stamps up to here are counted
        self._ahead_min_ns: int | None = None   # least coverage left seen at a poll (diagnostics window)
        self._sent = PreviewRing(size=4)        # what was published (the controller's rule, for rate continuity)
        self._stamp = _Stamp()
        self._window_limited = 0
        self._timer = None
        self._apply_limits()
        self._build_preview()
        self._pub = self.create_publisher(JointTrajectory, REFERENCE_TOPIC, PREVIEW_WRITER_QOS)
        # a private node of the same context that no executor spins: the measurement reader
        # (best effort, keep last 10, raw: only the stamp of the newest is read, when polled); it
        # stays for the first sample whatever now_source says, and may be closed after it
        self._meas_sub = None
        self._note = ""                 # what the reader's opening or closing has to log (outside the lock)
        self._stop_waiting = threading.Event()
        self._wake = _rclpy.GuardCondition(self.context.handle)
        self._waiter = threading.Thread(target=self._wait_first_sample, name="force_reference_first_sample",
                                        daemon=True)
        if stepped:                     # the tick gives "now": no reader, timer or waiting thread
            self._poll_node = None
        else:
            self._poll_node = rclpy.create_node(f"_{self.get_name()}_poll", context=self.context,
                                                namespace=self.get_namespace(), use_global_arguments=False,
                                                enable_rosout=False, start_parameter_services=False)
            self._open_reader()
            self._waiter.start()
        self._make_timer()
        self.diagnostics = DiagnosticsPublisher(self, self._diagnostics)

    # ------------------------------------------------------------ limits and the profile
    def _violation(self, ref: Reference, force_limit: float, rate_limit_N_s: float) -> str:
        return profile_violation(ref, force_limit, rate_limit_N_s, self.params.config.plant)

    def _parse_reference(self, spec: str) -> Reference:
        ref = parse_reference_spec(spec)
        limits = getattr(self, "limits", None)
        if limits is not None:
            problem = self._violation(ref, limits["force_limit_N"], limits["rate_limit_N_s"])
            if problem:
                raise ValueError(problem)
        return ref

    def _check_limits(self, candidate) -> None:
        check_preview_limits(candidate, self.params.config.loop.sample_period_s, getattr(self, "reference", None),
                             self.params.config.plant)

    def _set_limits(self, changes) -> None:
        with self._lock:
            self.limits.update(changes)
            self.rejects.limit = self.limits["max_consecutive_rejects"]
            self._apply_limits()
            if "preview_horizon_s" in changes:
                self._build_preview()
            if "preview_period_s" in changes:
                self._make_timer()
            if set(changes) & {"force_limit_N", "rate_limit_N_s", "preview_horizon_s"}:
                self._publish_change()

    def _on_schema_change(self) -> None:
        with self._lock:
            self._apply_limits()
            self._build_preview()
            self._publish_change()

    def _apply_limits(self) -> None:
        cfg = self.params.config
        self.force_limit_N = force_limit_N(self.limits["force_limit_N"], cfg.plant)
        self.rate_limit_N_s = self.limits["rate_limit_N_s"] or math.inf
        self.gate = stamp_gate(self.limits, cfg.loop.sample_period_s, keep=getattr(self, "gate", None))
        self._base_jump_ns = self.gate.max_jump_ns

    def _build_preview(self) -> None:
        T = self.params.config.loop.sample_period_s
        self.period_ns = round(T * 1e9)
        n = min(preview_points(self.limits["preview_horizon_s"], T), PREVIEW_MAX_POINTS)
        if getattr(self, "_encoder", None) is None or self._encoder.n != n or self._encoder.period_ns != self.period_ns:
            self._encoder = new_preview_encoder(n, self.period_ns)
            self._r, self._dr, self._ddr = np.zeros(n), np.zeros(n), np.zeros(n)

    def _make_timer(self) -> None:
        self._step_period_ns = round(self.limits["preview_period_s"] * 1e9)
        if self.stepped:
            return
        if self._timer is not None:
            self.destroy_timer(self._timer)
        self._timer = self.create_timer(self.limits["preview_period_s"], self._on_timer,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _set_reference(self, reference: Reference) -> None:
        with self._lock:
            self.reference = reference
            self.switches += 1
            self._publish_change()

    def _set_now_source(self, mode: str) -> None:
        with self._lock:
            self.now_mode = mode
            self._apply_now_source()
        self._log_note()

    # ------------------------------------------------------------ where "now" comes from
    def _wall_clock_now(self) -> bool:
        """True once "now" is to be the wall clock: the time base is known, it is a wall-clock stamp
        (realtime: the driver stamps with time.time_ns()) and now_source allows it; ``auto`` also wants
        the first stamps within SAME_CLOCK_TOLERANCE_S of this machine's wall clock (the driver on
        this machine: their age when polled is the delivery's and the wake-up's, a few ms)."""
        if self.t0_ns is None or self.t0_ns < WALL_CLOCK_MIN_NS or self.now_mode == "measurement":
            return False
        return self.now_mode == "wall_clock" or self._same_clock()

    def _same_clock(self) -> bool:
        age = self.first_stamp_age_ns
        return age is not None and abs(age) <= SAME_CLOCK_TOLERANCE_S * 1e9

    def _apply_now_source(self) -> None:
        """Close the measurement reader when the wall clock is "now", (re-)open it when it is not
        (caller holds the lock). Before the first sample nothing changes: the reader gives t0."""
        if self._poll_node is None or self.t0_ns is None:
            return
        if self._wall_clock_now():
            if self._meas_sub is not None:
                self._close_reader()
        elif self._meas_sub is None:
            self._open_reader()

    def _open_reader(self) -> None:
        self._meas_sub = self._poll_node.create_subscription(
            JointState, self.resolve_topic_name(MEASUREMENT_TOPIC), lambda msg: None, NOW_READER_QOS, raw=True)
        if self.reader_closes:
            self._note = "now_source measurement: the measurement reader is open again, \"now\" is its newest stamp"

    def _close_reader(self) -> None:
        """Destroy the measurement reader: the driver's writer unmatches it, so no sample is delivered here
        any more (~35 us per sample in the driver's publish, ~20-60 us per delivery in this process)."""
        sub, self._meas_sub = self._meas_sub, None
        self._poll_node.destroy_subscription(sub)      # ~0.5 ms
        self.reader_closes += 1
        self._note = (f"time base t0 = {self.t0_ns} ns, a wall-clock stamp: \"now\" is the wall clock from here "
                      "on, the measurement reader is closed")

    def _log_note(self) -> None:
        """Log what :meth:`_open_reader` / :meth:`_close_reader` did, outside the lock: an rclpy log call
        costs ~1 ms, the first one of a process 30-130 ms, which inside the lock would hold up the
        next preview (the first: right after the first sample) by as much."""
        note, self._note = self._note, ""
        if note:
            self.get_logger().info(note)

    def _update_now(self) -> bool:
        """Move "now" on (caller holds the lock): the wall clock once the reader is closed, else a poll
        of the measurement reader. True if "now" moved on. Stepped: "now" is the last stamp :meth:`step` got."""
        if self.stepped:
            return False
        if self._meas_sub is None:
            if self.t0_ns is None:
                return False
            ns = time.time_ns()
            if self.newest_ns is not None and ns <= self.newest_ns:
                return False        # the clock stood still or stepped back: "now" stays until it passes
            self.newest_ns = ns
            return True
        return self._poll()

    # ------------------------------------------------------------ "now": the newest measurement stamp
    def _wait_first_sample(self) -> None:
        """Thread: block on the measurement reader until the first usable stamp, publish the first preview."""
        try:
            ws = _rclpy.WaitSet(1, 1, 0, 0, 0, 0, self.context.handle)
            while not self._stop_waiting.is_set():
                ws.clear_entities()
                with self._lock:
                    sub = self._meas_sub
                    if sub is None or self.t0_ns is not None:
                        return
                    ws.add_subscription(sub.handle)
                ws.add_guard_condition(self._wake)
                ws.wait(int(FIRST_SAMPLE_WAIT_S * 1e9))
                ws.clear_entities()     # the reader may be destroyed below (the wall clock is "now")
                if self._stop_waiting.is_set():
                    return
                with self._lock:
                    if self.t0_ns is None:
                        self._poll_and_publish()
                    done = self.t0_ns is not None
                if done:
                    self._log_note()
                    return
        except Exception as exc:   # noqa: BLE001 - shutdown while waiting; the timer polls instead
            if not self._stop_waiting.is_set():
                self.get_logger().warning(f"first-sample wait ended ({type(exc).__name__}: {exc}); "
                                          "the poll timer takes over")

    def _on_timer(self) -> None:
        with self._lock:
            if self.t0_ns is None and self._waiter.is_alive():
                return          # the first-sample thread waits on the reader until the first sample
            self._poll_and_publish()
        if self._note:
            self._log_note()

    def _poll(self) -> bool:
        """Take what the measurement reader holds (caller holds the lock); True if "now" moved on.

        The newest stamp is "now"; before the first one the oldest held (up to 10 samples back)
        becomes the time base t0 and "now", so the first preview covers from the first sample
        this node could see."""
        if self._poll_node is None or self._meas_sub is None:      # destroyed, closed
            return False
        sub = self._meas_sub
        first = data = None
        for data, _info in take_all(sub):
            if first is None:
                first = data
        self.polls += 1
        if data is None:
            return False
        if self.t0_ns is None:
            if self._use(first, first=True) and first is not data:
                self._use(data)
            if self.t0_ns is not None:     # how far the first stamps are from this machine's wall clock
                self.first_stamp_age_ns = time.time_ns() - self.newest_stamp_ns
            return self.t0_ns is not None
        return self._use(data)

    def _use(self, data: bytes, first: bool = False) -> bool:
        """Judge one polled measurement's stamp; make it "now" (and the time base, ``first``)."""
        gate = self.gate
        now = time.monotonic_ns()
        try:
            self._stamp.sec, self._stamp.nanosec = raw_stamp_ns(data)
            gate.max_jump_ns = self._base_jump_ns + self._allowed_advance_ns(now)
            ns = gate.check(self._stamp)
        except BadMessage as exc:
            if self.rejects.reject(exc) and self.rejects.streak == self.rejects.limit + 1:
                self.get_logger().error(f"{self.rejects.streak} measurement stamps rejected in a row (last: {exc})")
            return False
        self.rejects.accepted()
        self._accepted_mono = now
        if ns == gate.last_ns:       # the same sample (a lockstep re-send, or no new sample)
            return False
        gate.accept(ns)
        if first:
            self.t0_ns = ns
            try:
                msg = deserialize_message(data, JointState)
                self._first_force = float(msg.position[2]) if len(msg.position) > 2 else math.nan
            except Exception:   # noqa: BLE001 - the force only seeds the rate limiter
                self._first_force = math.nan
        self.newest_ns = self.newest_stamp_ns = ns
        return True

    def _allowed_advance_ns(self, now_mono: int) -> int:
        """How far the stamps may have moved since the last accepted poll, beyond the jump bound.

        Polls are ~20 samples apart, and this node may lag (it is not in the loop's priority
        chain): wall-clock stamps (realtime) may catch up with the wall clock (their lead over it
        is checked on its own); sim-time stamps (lockstep) may move 2x the wall time elapsed."""
        newest = self.gate.newest_ns
        elapsed = now_mono - self._accepted_mono if self._accepted_mono else 0
        if newest is not None and newest >= WALL_CLOCK_MIN_NS:
            return max(elapsed, time.time_ns() - newest)
        return 2 * elapsed

    def _poll_and_publish(self) -> None:
        """Move "now" on; publish a preview from it when it moved past the last preview's start. Then,
        once the time base is known (the first time: right after the first preview went out), close
        the measurement reader if the wall clock is to be "now" (:meth:`_apply_now_source`)."""
        self._update_now()
        newest = self.newest_ns
        if newest is None:
            return
        last = self._sent.newest
        if last is not None:
            ahead = last.end_ns - newest
            if self._ahead_min_ns is None or ahead < self._ahead_min_ns:
                self._ahead_min_ns = ahead
        first = last is None
        if first or newest > last.start_ns:
            self._publish(newest, change=False)
        self._apply_now_source()
        if (first and self.now_mode == "auto" and self._meas_sub is not None
                and self.t0_ns >= WALL_CLOCK_MIN_NS and not self._same_clock()):
            self._note = (f"now_source auto: the first measurement stamp was {self.first_stamp_age_ns / 1e6:.1f} ms "
                          f"from this machine's wall clock (more than {SAME_CLOCK_TOLERANCE_S * 1e3:g} ms: a driver "
                          "on another host?), so \"now\" stays the measurement stamps (now_source wall_clock "
                          "would use this machine's clock anyway)")

    def _publish_change(self) -> None:
        """A profile, limit or grid change: published at once, from the newest stamp + 2 samples."""
        if self.t0_ns is None:
            return            # nothing published yet: the first preview uses the new settings
        self._update_now()
        last = self._sent.newest
        start = self.newest_ns + SWITCH_LEAD_SAMPLES * self.period_ns
        if last is not None and last.start_ns > start:
            start = last.start_ns
        self._publish(start, change=True)
        self.change_previews += 1

    # ------------------------------------------------------------ the preview
    def _publish(self, start_ns: int, change: bool) -> None:
        T = self.period_ns
        n = self._encoder.n
        last, dt = continuity(self._sent, start_ns, T, self._first_force, self.force_limit_N)
        # the bumpless start (loop.start_blend_s): over the first start_blend_s of the time base the
        # delivered reference blends from the first measured force into the (current) profile; whether
        # to blend is decided once per time base, against the profile at its start (a switch to a
        # profile starting elsewhere is no start off the profile: the rate limit handles it)
        if self._blend_t0 != self.t0_ns:
            self._blend_t0 = self.t0_ns
            b = start_blend(self.reference, self._first_force, self.params.config.loop)
            self._blend = b if isinstance(b, StartBlend) else None
        ref = self.reference if self._blend is None else self._blend.over(self.reference)
        clipped, limited = shape_preview(ref, self.t0_ns, start_ns, T, self.force_limit_N,
                                         self.rate_limit_N_s, last, dt,
                                         start_ns if change else self._counted_to_ns + 1, self._r, self._dr, self._ddr)
        self.clipped_force += clipped
        self.rate_limited += limited
        data = self._encoder.encode(start_ns, self._r, self._dr, self._ddr)
        if self._outbox is not None:
            self._outbox.put(self._pub, data)
        else:
            self._pub.publish(data)
        self._fresh = True
        self._sent.spare().set_points(start_ns, T, self._r, self._dr, self._ddr)
        self._sent.commit()
        self._counted_to_ns = max(self._counted_to_ns, start_ns + (n - 1) * T)
        self.previews += 1

    # ------------------------------------------------------------ stepped by the loop manager
    @property
    def loop_publisher(self):
        return self._pub

    def step(self, stamp_ns: int, force_N: float):
        """The loop manager's call (its tick, the lock held), once per sample: the sample's stamp is
        "now" (the first one the time base t0, its force the rate limiter's start); a preview from it
        is published when ``preview_period_s`` of stamps have passed since the last preview's start
        (the timer's role in the separate process). Returns the newest published preview if one was
        published since the last call (this one or a change from ``set_parameters``), else None."""
        if self.t0_ns is None:
            self.t0_ns = stamp_ns
            self._first_force = force_N
            self.first_stamp_age_ns = 0
        self.newest_ns = self.newest_stamp_ns = stamp_ns
        last = self._sent.newest
        if last is None or stamp_ns - last.start_ns >= self._step_period_ns:
            if last is not None:
                ahead = last.end_ns - stamp_ns
                if self._ahead_min_ns is None or ahead < self._ahead_min_ns:
                    self._ahead_min_ns = ahead
            self._publish(stamp_ns, change=False)
        if self._fresh:
            self._fresh = False
            return self._sent.newest
        return None

    def restart_stepped(self) -> None:
        """A new activation of the manager's driver: the next stamp is the new time base."""
        self.t0_ns = self.newest_ns = self.newest_stamp_ns = None
        self._blend = self._blend_t0 = None         # the new first sample decides the start blend afresh
        self._sent = PreviewRing(size=4)
        self._counted_to_ns = -1
        self._fresh = False

    # ------------------------------------------------------------ shutdown
    def destroy_node(self):
        self._stop_waiting.set()
        try:
            self._wake.trigger_guard_condition()
        except Exception:   # noqa: BLE001 - context already shut down
            pass
        if self._waiter.is_alive() and self._waiter is not threading.current_thread():
            self._waiter.join(timeout=2.0)
        with self._lock:
            if self._poll_node is not None:
                self._poll_node.destroy_node()
                self._poll_node = None
        return super().destroy_node()

    # ------------------------------------------------------------ 1 Hz
    def _streak_text(self) -> str:
        return f"{self.rejects.streak} measurement stamps rejected in a row ({self.rejects.last})"

    def _diagnostics(self):
        with self._lock:
            last = self._sent.newest
            ahead_min, self._ahead_min_ns = self._ahead_min_ns, None
            values = {"reference": format_reference_spec(self.reference), "previews": self.previews,
                      **({"stepped_by": "lepex_loop (loop manager: \"now\" is each sample's stamp)"} if self.stepped else {}),
                      "change_previews": self.change_previews, "switches": self.switches, "polls": self.polls,
                      "preview_points": self._encoder.n,
                      "preview_horizon_s": f"{self.limits['preview_horizon_s']:.6g}",
                      "preview_period_s": f"{self.limits['preview_period_s']:.6g}",
                      "force_limit_N": f"{self.force_limit_N:.6g}", "rate_limit_N_s": f"{self.rate_limit_N_s:.6g}",
                      "clipped_force": self.clipped_force, "rate_limited": self.rate_limited,
                      "now_source": (NOW_FROM_LOOP if self.stepped else NOW_FROM_STAMPS if self._meas_sub is not None
                                     else NOW_FROM_WALL_CLOCK),
                      "now_source_param": self.now_mode, "reader_closes": self.reader_closes,
                      "first_stamp_age_ms": (f"{self.first_stamp_age_ns / 1e6:.3f}"
                                             if self.first_stamp_age_ns is not None else "none"),
                      **self.rejects.values()}
            new_rejections = self.rejects.new_in_window()
            new_limited = self.clipped_force + self.rate_limited - self._window_limited
            self._window_limited = self.clipped_force + self.rate_limited
            if self.t0_ns is None:
                if self.rejects.persistent:
                    return ERROR, self._streak_text(), values
                return OK, "waiting for the first measurement", values
            values.update(profile_time_s=f"{(self.newest_ns - self.t0_ns) / 1e9:.6f}",
                          newest_stamp_ns=self.newest_stamp_ns, now_ns=self.newest_ns,
                          preview_start_ns=last.start_ns if last else "none",
                          preview_ahead_ms=f"{(last.end_ns - self.newest_ns) / 1e6:.3f}" if last else "none",
                          preview_ahead_min_ms=f"{ahead_min / 1e6:.3f}" if ahead_min is not None else "none")
            if self.rejects.persistent:
                return ERROR, self._streak_text(), values
            if new_rejections:
                return WARN, f"{new_rejections} measurement stamp(s) rejected in the last period", values
            if new_limited > 0:
                return WARN, f"{new_limited} reference point(s) clipped or rate-limited in the last period", values
            if self.now_mode == "wall_clock" and self._meas_sub is not None:
                return WARN, ("now_source wall_clock, but the stamps are sim time (lockstep), not this machine's "
                              "wall clock: \"now\" is the measurement stamps"), values
            return OK, "ok", values


def main(args=None) -> int:
    return run_node(ForceReferenceNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
