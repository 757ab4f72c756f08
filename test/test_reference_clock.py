"""force_reference's "now": the wall clock after the first sample in realtime, the measurement stamps otherwise.

Why (lepex_ros/nodes/force_reference.py, module docstring): the measurement reader only told the
node "now", and every 1 kHz sample delivered to it costs the driver's publish and this process
CPU whether it is taken or not. Shown here, with the in-process harness of
test_reference_preview.py (real nodes over real topics, own ROS domain, localhost discovery):

- ``now_source: auto`` (default) with wall-clock stamps (realtime): the first measurement still
  gives the time base and the first preview (at its stamp, rate-limited from its force); right
  after it the reference has no measurement reader any more (the graph lists none, the harness's
  publisher has no matched reader, the poll counter stops); previews keep coming from the wall
  clock, never after their reception and covering the newest stamp sent, also once no sample
  comes at all; the profile keeps its time base.
- ``now_source: measurement``: the reader stays, every preview starts on a sent stamp, the polls go
  on, no stamp no preview; switching to ``auto`` at run time closes the reader, back to
  ``measurement`` re-opens it.
- wall-clock stamps 10 s off this machine's clock (a driver on another host): ``auto`` keeps the
  reader, ``wall_clock`` closes it;
- sim-time stamps (lockstep): the reader stays with ``auto`` and ``wall_clock`` (the latter WARNs).
- a bad ``now_source`` is refused naming the parameter, the value and the allowed values; the old
  value is kept (start-up: ParameterError).

No timing bound is asserted: the bounds are in samples, or orderings of the same clock (a
preview's start is read before the preview is received).
"""
from __future__ import annotations

import threading
import time

import pytest
from rclpy.parameter import Parameter

from lepex_ros.core.params import ParameterError
from lepex_ros.core.references import parse_reference_spec
from lepex_ros.interfaces import WALL_CLOCK_MIN_NS
from lepex_ros.nodes.force_reference import NOW_FROM_STAMPS, NOW_FROM_WALL_CLOCK, ForceReferenceNode
from test_reference_preview import SCHEMA, SINE, T_NS, _new, _reference_node, harness, ros_context  # noqa: F401

STREAM_SAMPLES = 300          # ~0.3 s of 1 kHz wall-clock stamps
HORIZON_SAMPLES = 100         # preview_horizon_s 0.1 s at T = 1 ms: what each preview covers


class Stream:
    """A driver stand-in: measurements stamped with the wall clock at ~1 kHz, from a thread."""

    def __init__(self, h, samples=STREAM_SAMPLES):
        self.h, self.samples = h, samples
        self.sent: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        next_t = time.monotonic()
        while not self._stop.is_set() and len(self.sent) < self.samples:
            ns = time.time_ns()
            self.h.measurement(ns)
            self.sent.append(ns)
            next_t += 1e-3
            time.sleep(max(0.0, next_t - time.monotonic()))

    def run(self, recv: list[int]) -> None:
        """Stream to the end, spinning the harness and noting when each preview was received."""
        self._thread.start()
        try:
            while self._thread.is_alive():
                spin_once(self.h, recv)
        finally:
            self._stop.set()
            self._thread.join()

    def before(self, t_ns: int) -> int:
        """The newest stamp sent at or before wall time t_ns (stamps are the wall clock)."""
        return max(s for s in self.sent if s <= t_ns)


def spin_once(h, recv: list[int]) -> None:
    """Spin once; previews received in it are noted as received before the wall clock read after it."""
    h.executor.spin_once(timeout_sec=0.005)
    now = time.time_ns()
    while len(recv) < len(h.previews):
        recv.append(now)


def spin_until(h, recv, done, timeout_s=3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() > deadline:
            return False
        spin_once(h, recv)
    return True


def poll_readers(h) -> list[str]:
    """Nodes the graph lists as subscribed to the harness's measurement topic."""
    return [info.node_name for info in h.node.get_subscriptions_info_by_topic(h.topics["measurement"])]


def reader_gone(h) -> bool:
    return h.meas_pub.get_subscription_count() == 0 and poll_readers(h) == []


def reader_there(h) -> bool:
    return h.meas_pub.get_subscription_count() == 1 and poll_readers(h) == ["_force_reference_poll"]


class LockWatchingLogger:
    """The node's logger, noting for each info whether the node's lock was held (a log call costs ~1 ms,
    the first of a process up to ~130 ms: inside the lock it holds up the next preview by as much)."""

    def __init__(self, node):
        self.node, self.logger, self.infos = node, node._logger, []

    def info(self, text, *args, **kwargs):
        self.infos.append((text, self.node._lock._is_owned()))
        return self.logger.info(text, *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.logger, name)


def test_realtime_closes_the_measurement_reader_and_takes_now_from_the_wall_clock(harness):
    h = harness
    recv: list[int] = []
    # the bumpless start's blend off: this test checks the rate limiter's start (the blend: test_reference_preview)
    node = _reference_node(h, rate_limit_N_s=1e4, **{"loop.start_blend_s": 0.0})
    node._logger = log = LockWatchingLogger(node)
    assert node.now_mode == "auto" and reader_there(h)
    _, message, values = node._diagnostics()
    assert message == "waiting for the first measurement" and values["now_source"] == NOW_FROM_STAMPS
    # the first measurement, as before: its stamp is the time base and the first preview's start,
    # its force the rate limiter's start (150 N down to the profile at 10 N per sample)
    s0 = time.time_ns()
    assert s0 >= WALL_CLOCK_MIN_NS
    h.measurement(s0, force_N=150.0)
    first = _new(h, 0)
    assert first.start_ns == s0 and node.t0_ns == s0
    assert list(first.r[:3]) == pytest.approx([140.0, 130.0, 120.0], abs=1e-9) and first.dr[0] == -1e4
    # right after it: no measurement reader any more (graph and DDS match), the polls stop
    assert h.spin_until(lambda: reader_gone(h)), (h.meas_pub.get_subscription_count(), poll_readers(h))
    assert node.reader_closes == 1 and node._meas_sub is None
    assert h.spin_until(lambda: log.infos) and len(log.infos) == 1
    [(text, locked)] = log.infos
    assert "measurement reader is closed" in text and str(s0) in text and not locked
    polls = node.polls
    recv.extend([0] * len(h.previews))          # received before the stream: not judged below
    n0 = len(h.previews)
    # the "driver" goes on stamping with the wall clock: the node sees none of it, previews keep coming
    stream = Stream(h)
    stream.run(recv)
    assert len(stream.sent) == STREAM_SAMPLES
    during = h.previews[n0:]
    assert len(during) >= 3, len(during)        # ~15 in 0.3 s at 50 Hz
    assert node.polls == polls and reader_gone(h)
    starts = [p.start_ns for p in h.previews]
    assert starts == sorted(starts) and len(set(starts)) == len(starts)
    for p, t_recv in zip(during, recv[n0:]):
        assert p.start_ns <= t_recv             # "now" was read before the preview was received
        if t_recv >= stream.sent[0]:
            # it covers the newest sample sent before it was received (generous: the whole horizon)
            assert p.start_ns + HORIZON_SAMPLES * T_NS >= stream.before(t_recv), (p.start_ns, stream.before(t_recv))
    # no samples at all: previews still come, starting past the last stamp sent (the wall clock)
    last_sent = stream.sent[-1]
    n1 = len(h.previews)
    assert spin_until(h, recv, lambda: any(p.start_ns > last_sent for p in h.previews[n1:]))
    assert node.polls == polls
    # same time base, same profile: a refresh's points are the profile at (stamp - t0), bit for bit
    p = h.previews[-1]
    assert p.start_ns >= last_sent - HORIZON_SAMPLES * T_NS >= s0 + 100 * T_NS      # well past the first ramp
    assert [float(x) for x in p.r[:5]] == [SINE.sample((p.start_ns + i * T_NS - s0) / 1e9)[0] for i in range(5)]
    # a switch is still published at once, 2 samples after "now"
    n2 = len(h.previews)
    before = time.time_ns()
    [ok] = node.set_parameters([Parameter("reference", value="sine:amplitude_N=100")])
    assert ok.successful, ok.reason
    after = time.time_ns()
    sw = _new(h, n2)
    assert node.change_previews == 1 and before + 2 * T_NS <= sw.start_ns <= after + 2 * T_NS
    new = parse_reference_spec("sine:amplitude_N=100")
    assert sw.r[50] == new.sample((sw.start_ns + 50 * T_NS - s0) / 1e9)[0]
    level, message, values = node._diagnostics()
    assert values["now_source"] == NOW_FROM_WALL_CLOCK and values["now_source_param"] == "auto"
    assert values["polls"] == polls and values["reader_closes"] == 1 and values["newest_stamp_ns"] == s0
    assert values["now_ns"] >= sw.start_ns - 2 * T_NS and values["previews"] == len(h.previews)
    assert values["rejected"] == 0 and 0.0 <= float(values["first_stamp_age_ms"])   # polled after it was sent


def test_now_source_measurement_keeps_polling_the_reader_and_can_switch_at_run_time(harness):
    h = harness
    recv: list[int] = []
    node = _reference_node(h, now_source="measurement")
    s0 = time.time_ns()
    h.measurement(s0)
    assert _new(h, 0).start_ns == s0
    h.spin(0.1)
    assert reader_there(h) and node.reader_closes == 0
    polls = node.polls
    stream = Stream(h)
    recv.extend([0] * len(h.previews))
    stream.run(recv)
    h.spin(0.1)
    starts = [p.start_ns for p in h.previews]
    assert set(starts) <= set(stream.sent) | {s0} and len(starts) >= 3     # every one on a sent stamp
    assert node.polls > polls + 3 and reader_there(h)
    # no new stamp, no new preview
    n = len(h.previews)
    h.spin(0.2)
    assert len(h.previews) == n and node.polls > polls
    _, _, values = node._diagnostics()
    assert values["now_source"] == NOW_FROM_STAMPS and values["now_source_param"] == "measurement"
    assert values["newest_stamp_ns"] == values["now_ns"] == stream.sent[-1]
    # to auto at run time: the stamps are wall-clock stamps, so the reader closes at once
    [ok] = node.set_parameters([Parameter("now_source", value="auto")])
    assert ok.successful, ok.reason
    assert h.spin_until(lambda: reader_gone(h)) and node.reader_closes == 1
    assert spin_until(h, recv, lambda: any(p.start_ns > stream.sent[-1] for p in h.previews[n:]))
    assert node._diagnostics()[2]["now_source"] == NOW_FROM_WALL_CLOCK
    # back to measurement: the reader again; no stamp, no preview; the next stamp past the last
    # preview's start is the next preview's start
    [ok] = node.set_parameters([Parameter("now_source", value="measurement")])
    assert ok.successful, ok.reason
    assert h.spin_until(lambda: reader_there(h))
    polls = node.polls
    h.spin(0.1)                          # a preview already being published may still arrive
    n = len(h.previews)
    h.spin(0.2)
    assert len(h.previews) == n and node.polls > polls
    s1 = time.time_ns()
    assert s1 > h.previews[-1].start_ns
    h.measurement(s1)
    assert _new(h, n).start_ns == s1
    _, _, values = node._diagnostics()
    assert values["now_source"] == NOW_FROM_STAMPS and values["newest_stamp_ns"] == s1


@pytest.mark.parametrize("now_source", ["auto", "wall_clock"])
def test_wall_clock_stamps_of_another_clock_keep_the_reader_unless_wall_clock(harness, now_source):
    """A driver on another host whose clock is 10 s behind this one: ``auto`` keeps the measurement
    stamps (the first stamp is more than 50 ms from this machine's wall clock; logged once),
    ``wall_clock`` trusts this machine's clock anyway."""
    h = harness
    node = _reference_node(h, now_source=now_source)
    node._logger = log = LockWatchingLogger(node)
    s0 = time.time_ns() - 10 * 10**9
    h.measurement(s0)
    assert _new(h, 0).start_ns == s0
    assert h.spin_until(lambda: log.infos)
    _, _, values = node._diagnostics()
    assert float(values["first_stamp_age_ms"]) >= 10_000.0        # polled after it was sent, 10 s behind
    if now_source == "wall_clock":
        assert h.spin_until(lambda: reader_gone(h)) and node.reader_closes == 1
        assert spin_until(h, [], lambda: h.previews[-1].start_ns > s0 + 10 * 10**9)    # this machine's clock
        return
    [(text, locked)] = log.infos
    assert "now_source auto" in text and "another host" in text and not locked
    for k in range(1, 6):
        h.measurement(s0 + k * T_NS)
    assert h.spin_until(lambda: h.previews[-1].start_ns == s0 + 5 * T_NS)
    h.spin(0.1)
    assert reader_there(h) and node.reader_closes == 0
    assert {p.start_ns for p in h.previews} <= {s0 + k * T_NS for k in range(6)}
    assert node._diagnostics()[2]["now_source"] == NOW_FROM_STAMPS


@pytest.mark.parametrize("now_source", ["auto", "wall_clock"])
def test_lockstep_sim_time_stamps_keep_the_measurement_reader(harness, now_source):
    h = harness
    node = _reference_node(h, now_source=now_source)
    h.measurement(0)
    assert _new(h, 0).start_ns == 0
    for k in range(1, 6):
        h.measurement(k * T_NS)
    assert h.spin_until(lambda: h.previews[-1].start_ns == 5 * T_NS)
    h.spin(0.1)
    assert reader_there(h) and node.reader_closes == 0
    assert {p.start_ns for p in h.previews} <= {k * T_NS for k in range(6)}
    level, message, values = node._diagnostics()
    assert values["now_source"] == NOW_FROM_STAMPS and values["now_ns"] == values["newest_stamp_ns"] == 5 * T_NS
    if now_source == "wall_clock":
        assert level == 1 and "now_source wall_clock" in message and "sim time" in message
    else:
        assert level == 0, message


def test_bad_now_source_refused_naming_parameter_value_and_allowed(harness):
    h = harness
    node = _reference_node(h, now_source="measurement")
    [refused] = node.set_parameters([Parameter("now_source", value="sometimes")])
    assert not refused.successful
    for words in ("now_source", "'sometimes'", "auto, measurement, wall_clock"):
        assert words in refused.reason, refused.reason
    assert node.get_parameter("now_source").value == "measurement" and node.now_mode == "measurement"
    # the old value still rules: wall-clock stamps, and the reader stays
    h.measurement(time.time_ns())
    _new(h, 0)
    h.spin(0.1)
    assert reader_there(h) and node.reader_closes == 0
    # start-up: refused (run_node: exit code 2), the message naming the same
    with pytest.raises(ParameterError) as info:
        ForceReferenceNode(context=h.ctx, cli_args=h.cli,
                           parameter_overrides=SCHEMA + [Parameter("now_source", value="wallclock")])
    for words in ("now_source", "'wallclock'", "auto, measurement, wall_clock"):
        assert words in str(info.value), str(info.value)
