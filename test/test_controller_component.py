"""``ControllerComponent`` (lepex_ros.core.components.controller) stepped by hand, ros2_controllers style.

Built from config/paper_rig.yaml and scenario ``paper``; measurements from ``SimDriver.sample()``,
estimates from ``Estimator.update(m)``, previews as force_reference builds them
(``new_preview_encoder``) and parsed as force_controller parses them (``parse_preview`` into the
component's spare preview). Every stamp is explicit (lockstep k T unless said otherwise); no
assertion depends on the wall clock. The reference for the commands is ``ForceLoop.compute`` alone,
fed the same inputs (and restarted where the component must restart the law).

The last test runs the node adapter in-process (no topics: its raw callbacks are called directly).
"""
from __future__ import annotations

import dataclasses
import math
import os
import random
import time
from pathlib import Path

import numpy as np
import pytest

from ros_test_utils import free_domain
from lepex_ros.core.components.controller import (CONTROLLER_KINDS, ERROR, OK, PENDING_SAMPLES, WARN,
                                                  ControllerComponent)
from lepex_ros.core.controllers import PidFeedforward
from lepex_ros.core.loop import Estimate, Estimator, ForceLoop, Measurement, SimDriver
from lepex_ros.core.params import load_config
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.interfaces import WALL_CLOCK_MIN_NS
from lepex_ros.nodes.force_controller import SAFETY_SPECS
from lepex_ros.ros import codecs
from lepex_ros.ros import conversions as conv
from lepex_ros.ros.node_utils import input_bounds

REPO = Path(__file__).resolve().parent.parent
CFG = load_config(REPO / "config" / "paper_rig.yaml")
SCENARIO = get_scenario("paper")
MODEL = SCENARIO.model_params(CFG.plant)
T_NS = round(CFG.loop.sample_period_s * 1e9)
SAFETY = {spec.key: spec.default for spec in SAFETY_SPECS}       # the node's parameters at their defaults
BOUNDS = input_bounds(CFG.plant, SAFETY)


def _cmds(commands):
    """The reused Command objects as ``(stamp_ns, volts)`` (read before the next call)."""
    return [(c.stamp_ns, c.volts) for c in commands]


class Rig:
    """A component, the paper rig's driver and observer, and a bare ForceLoop as the reference."""

    def __init__(self, kind="adaptive", runout="wait", t0=0, **safety):
        self.logs: list[tuple[str, str]] = []
        self.c = ControllerComponent(log=lambda level, text: self.logs.append((level, text)))
        self.c.configure(CFG, SCENARIO, kind, {**SAFETY, **safety}, runout)
        self.kind = kind
        self.driver = SimDriver(CFG, SCENARIO)
        self.estimator = Estimator(MODEL, CFG, SCENARIO.initial_force_N)
        self.ref = ForceLoop(kind, MODEL, CFG)
        self.t0 = t0
        self.u = self.driver.hold_V

    def ns(self, k: int) -> int:
        return self.t0 + k * T_NS

    @staticmethod
    def reference(k: int):
        return SCENARIO.reference.sample(k * T_NS / 1e9)

    def preview(self, k: int, n: int = 101, start_ns: int | None = None):
        """A preview of ``n`` points from sample k (force_reference's encoder, force_controller's parse)."""
        rows = [self.reference(k + i) for i in range(n)]
        data = conv.new_preview_encoder(n, T_NS).encode(self.ns(k) if start_ns is None else start_ns, *zip(*rows))
        p = conv.parse_preview(data, self.c.preview_buffer(), self.c.period_ns, BOUNDS)
        return _cmds(self.c.on_preview(p))

    def inputs(self):
        """Copies of the driver's and the estimator's reused objects (a sample may wait)."""
        m = self.driver.sample()
        return dataclasses.replace(m), dataclasses.replace(self.estimator.update(m))

    def expected(self, k, m, e):
        return self.ref.compute(m, e, self.reference(k))

    def step(self, k, est_first=False):
        """Sample k: both inputs; returns (commands of the first call, of the second, m, e)."""
        m, e = self.inputs()
        ns = self.ns(k)
        if est_first:
            first, second = _cmds(self.c.on_estimate(ns, e)), _cmds(self.c.on_measurement(ns, m))
        else:
            first, second = _cmds(self.c.on_measurement(ns, m)), _cmds(self.c.on_estimate(ns, e))
        return first, second, m, e

    def advance(self, commands=()):
        for _, u in commands:
            self.u = u
        self.driver.advance(self.u)

    def run(self, k0, k1):
        """Samples k0..k1-1, each answered and equal to the reference loop; returns the commands."""
        out = []
        for k in range(k0, k1):
            first, second, m, e = self.step(k)
            want = self.expected(k, m, e)
            assert first == [] and second == [(self.ns(k), want)], (k, first, second, want)
            out += second
            self.advance(second)
        return out


def _bad_measurement(m, ns, **position):
    """The BadMessage parse_measurement raises for ``m`` at ``ns`` with ``position[i]`` replaced (``p2=nan``)."""
    msg = conv.fill_measurement(conv.new_measurement_msg(), m, ns)
    for i, v in position.items():
        msg.position[int(i[1:])] = v
    try:
        conv.parse_measurement(msg, 0, ns / 1e9, Measurement(), BOUNDS)
    except conv.BadMessage as exc:
        return exc
    raise AssertionError("the measurement was not rejected")


# ---------------------------------------------------------------- the command
@pytest.mark.parametrize("path", ["objects", "wire"])
@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
def test_command_is_forceloop_compute_exactly(kind, path):
    """Lockstep stamps k T, previews every 20 samples: each command is ForceLoop.compute of the same
    measurement, estimate and reference, bit for bit; ``wire``: through the node's codecs and parse
    (into the component's buffers, swapped in without a copy)."""
    rig = Rig(kind)
    c = rig.c
    for k in range(300):
        if k % 20 == 0:
            assert rig.preview(k) == []
        m, e = rig.inputs()
        ns = rig.ns(k)
        if path == "objects":
            assert _cmds(c.on_measurement(ns, m)) == []
            got = _cmds(c.on_estimate(ns, e))
        else:
            mm = codecs.MEASUREMENT.decode(codecs.encode_measurement(m, ns))
            pm = conv.parse_measurement(mm, k, ns / 1e9, c.measurement_in, BOUNDS)
            assert pm is c.measurement_in
            assert _cmds(c.on_measurement(mm.header.stamp, pm)) == []
            assert c.measurement_in is not pm                     # swapped into the slot
            em = codecs.ESTIMATE.decode(codecs.encode_estimate(e, ns))
            got = _cmds(c.on_estimate(em.header.stamp, conv.parse_estimate(em, c.estimate_in, BOUNDS)))
        want = rig.expected(k, m, e)
        assert got == [(ns, want)], (k, got, want)
        rig.advance(got)
    level, message, values = c.status()
    assert (level, message) == (OK, "ok")
    assert values["commands"] == 300 and values["safe_commands"] == 0 and values["pending"] == 0
    assert values["rejected"] == 0 and values["incomplete"] == 0 and values["previews_received"] == 15
    assert values["last_command_V"] == f"{want:.6g}" and values["controller_kind"] == kind


def test_measurement_and_estimate_in_either_order_give_the_same_command():
    rigs = [Rig(), Rig(), Rig()]
    rng = random.Random(4)
    for k in range(200):
        answers = []
        for i, rig in enumerate(rigs):
            if k % 25 == 0:
                rig.preview(k)
            est_first = (False, True, rng.random() < 0.5)[i]
            first, second, m, e = rig.step(k, est_first=est_first)
            assert first == []                                     # answered by the second input, never the first
            answers.append(second)
            rig.advance(second)
        want = rigs[0].expected(k, m, e)
        assert answers == [[(rigs[0].ns(k), want)]] * 3, (k, answers)


# ---------------------------------------------------------------- the preview
def test_a_sample_waits_without_a_covering_preview_and_is_answered_when_one_arrives():
    rig = Rig()
    c = rig.c
    first, second, m0, e0 = rig.step(0)                              # no preview yet
    assert first == second == [] and c.pending == 1 and c.waited_for_preview == 1
    rig.advance()
    first, second, m1, e1 = rig.step(1)                              # still none: two samples wait
    assert first == second == [] and c.pending == 2 and c.waited_for_preview == 2
    # a preview from stamp 0 answers both, in stamp order, with the law stepped in order
    u0, u1 = rig.expected(0, m0, e0), rig.expected(1, m1, e1)
    assert rig.preview(0) == [(rig.ns(0), u0), (rig.ns(1), u1)]
    assert c.pending == 0 and c.commands == 2 and c.incomplete == 0
    assert c.status()[2]["waited_for_preview"] == 2
    # a preview starting after the sample does not cover it (newest whose first stamp <= k)
    rig2 = Rig()
    first, second, _, _ = rig2.step(5)
    assert rig2.preview(6) == [] and rig2.c.pending == 1
    assert rig2.preview(5)[0][0] == rig2.ns(5)


def test_runout_hold_answers_0V_and_restarts_the_law_on_the_next_covered_sample():
    rig = Rig(runout="hold")
    c = rig.c
    rig.preview(0, n=10)                                            # covers samples 0..9
    rig.run(0, 10)
    for k in (10, 11):                                              # past its end: 0 V at once
        first, second, m, e = rig.step(k)
        assert first == [] and second == [(rig.ns(k), 0.0)]
        rig.advance(second)
    level, message, values = c.status()
    assert level == ERROR and "reference preview ran out" in message and "0 V" in message
    assert values["preview_runouts"] == 2 and values["preview_runout_episodes"] == 1 and values["safe_commands"] == 2
    assert [t for lv, t in rig.logs if lv == "error" and "ran out" in t] and len(rig.logs) == 1   # one per episode
    assert rig.preview(12) == []
    first, second, m, e = rig.step(12)
    rig.ref.ctrl.reset(keep_weights=True)          # what the restart must be: states afresh, weights kept
    assert second == [(rig.ns(12), rig.expected(12, m, e))] and second[0][1] != 0.0
    assert c.restarts == 1 and c.status()[0] != ERROR
    assert rig.logs[-1] == ("info", f"reference preview resumed at stamp {rig.ns(12)} ns: commanding again")
    # a second run-out is a second episode
    rig.advance(second)
    rig.run(13, 113)
    first, second, _, _ = rig.step(113)
    assert second == [(rig.ns(113), 0.0)] and c.runout_episodes == 2


@pytest.mark.parametrize("mode", ["wait", "auto"])
def test_runout_wait_answers_nothing_until_a_covering_preview(mode):
    """``wait``, and ``auto`` with lockstep (sim-time) stamps: the sample stays pending; the preview
    that covers it answers it, the law continuous (no restart)."""
    rig = Rig(runout=mode)
    c = rig.c
    rig.preview(0, n=10)
    rig.run(0, 10)
    first, second, m, e = rig.step(10)
    assert first == second == [] and c.pending == 1 and c.preview_runouts == 0 and c.safe_commands == 0
    assert c.status()[0] == OK
    want = rig.expected(10, m, e)
    assert rig.preview(10) == [(rig.ns(10), want)] and c.restarts == 0
    # changing the mode to hold answers a sample waiting past the end at once (configure returns it)
    rig.advance([(0, want)])
    rig.preview(11, n=1)
    first, second, _, _ = rig.step(12)
    assert second == [] and c.pending == 1
    assert _cmds(c.configure(CFG, SCENARIO, "adaptive", SAFETY, "hold")) == [(rig.ns(12), 0.0)]
    assert c.rebuilds == 0 and c.preview_runouts == 1


def test_runout_auto_holds_for_wall_clock_stamps():
    t0 = time.time_ns() - 10 * 10**9            # realtime stamps: epoch ns, behind the wall clock
    assert t0 >= WALL_CLOCK_MIN_NS
    rig = Rig(runout="auto", t0=t0)
    rig.preview(0, n=5)
    rig.run(0, 5)
    first, second, _, _ = rig.step(5)
    assert second == [(rig.ns(5), 0.0)] and rig.c.preview_runouts == 1


# ---------------------------------------------------------------- repeats and bad input
def test_repeated_measurement_is_answered_again_and_a_repeated_estimate_ignored():
    rig = Rig()
    c = rig.c
    rig.preview(0)
    answered = rig.run(0, 6)
    m, e = rig.driver.meas, rig.estimator.est
    again = c.on_measurement(rig.ns(5), m)
    assert [(x.stamp_ns, x.volts, x.resend) for x in again] == [(rig.ns(5), answered[-1][1], True)]
    assert _cmds(c.on_estimate(rig.ns(5), e)) == []
    assert c.repeated == 2 and c.commands == 6
    rig.run(6, 10)                               # the law was not stepped by the repeats
    assert c.status()[2]["repeated_stamps"] == 2


def test_bad_stamps_and_bad_messages_are_counted_by_reason_and_never_answered():
    rig = Rig(max_consecutive_rejects=100)
    c = rig.c
    rig.preview(0)
    rig.run(0, 5)
    m, e = rig.inputs()
    ns5 = rig.ns(5)
    assert _cmds(c.on_measurement(rig.ns(3), m)) == []                          # stamp_past
    assert _cmds(c.on_estimate(time.time_ns() + 100 * 10**9, e)) == []         # stamp_future (wall clock + 100 s)
    assert _cmds(c.on_measurement(ns5 + 101 * T_NS, m)) == []                   # a jump of 101 periods
    assert _cmds(c.on_measurement(-1, m)) == []                                 # malformed stamp
    assert _cmds(c.on_measurement(None, conv.BadMessage("measurement: 3 bytes", conv.LAYOUT))) == []  # undecodable
    bad_m = _bad_measurement(m, ns5, p2=math.nan)
    assert bad_m.reason == conv.NON_FINITE
    assert _cmds(c.on_measurement(ns5, bad_m)) == []
    big = conv.fill_estimate(conv.new_estimate_msg(), e, ns5)
    big.position[0] = 1e9
    with pytest.raises(conv.BadMessage) as bad_e:
        conv.parse_estimate(big, Estimate(), BOUNDS)
    assert bad_e.value.reason == conv.OUT_OF_RANGE
    assert _cmds(c.on_estimate(ns5, bad_e.value)) == []
    with pytest.raises(conv.BadMessage) as cut:
        conv.parse_preview(conv.new_preview_encoder(5, T_NS).encode(ns5, [1.0] * 5, [0.0] * 5, [0.0] * 5)[:40],
                           c.preview_buffer(), T_NS, BOUNDS)
    assert _cmds(c.on_preview(cut.value)) == []
    assert rig.preview(0, n=5, start_ns=time.time_ns() + 100 * 10**9) == []   # checked by the component
    assert _cmds(c.on_estimate(ns5, "not an estimate")) == []                   # any other input: layout
    level, message, values = c.status()
    assert values["rejected"] == 10 and values["rejected_stamp_past"] == 1 and values["rejected_stamp_future"] == 3
    assert values["rejected_layout"] == 4 and values["rejected_non_finite"] == 1
    assert values["rejected_out_of_range"] == 1
    assert (values["rejected_measurement"], values["rejected_estimate"], values["rejected_reference"]) == (5, 3, 2)
    assert values["last_rejection_reason"] == "layout" and values["consecutive_rejects"] == 10
    assert values["commands"] == 5 and values["safe_commands"] == 0 and values["previews_received"] == 1
    assert level == WARN and message.startswith("last period: 10 rejected, 0 repeated")
    # sample 5, valid now, is answered as usual: the rejected messages left nothing pending, no restart
    assert _cmds(c.on_measurement(ns5, m)) == []
    assert _cmds(c.on_estimate(ns5, e)) == [(ns5, rig.expected(5, m, e))]
    assert c.restarts == 0 and c.rejects.streak == 0 and c.pending == 0 and c.status()[0] == OK


def test_beyond_the_streak_limit_0V_until_a_valid_sample_restarts_the_law():
    rig = Rig()                                       # max_consecutive_rejects 3
    c = rig.c
    rig.preview(0)
    rig.run(0, 5)
    for k in range(5, 10):
        m, e = rig.inputs()
        assert _cmds(c.on_estimate(rig.ns(k), e)) == []
        got = _cmds(c.on_measurement(rig.ns(k), _bad_measurement(m, rig.ns(k), p2=math.nan)))
        assert got == ([] if k < 8 else [(rig.ns(k), 0.0)]), (k, got)    # the 4th rejected in a row: 0 V
        rig.advance(got)
    assert [t for lv, t in rig.logs if lv == "error"][0].startswith("4 input messages rejected in a row (last: ")
    level, message, values = c.status()
    assert level == ERROR and message.startswith("inputs rejected (5 in a row") and values["safe_commands"] == 2
    first, second, m, e = rig.step(10)
    rig.ref.ctrl.reset(keep_weights=True)
    assert second == [(rig.ns(10), rig.expected(10, m, e))] and c.restarts == 1
    assert c.status()[0] != ERROR and c.rejects.streak == 0
    rig.advance(second)
    rig.run(11, 20)                                   # and continuous from there
    # limit 0: the first rejected message with a usable stamp is answered 0 V
    rig0 = Rig(max_consecutive_rejects=0)
    rig0.preview(0)
    m, e = rig0.inputs()
    assert _cmds(rig0.c.on_measurement(0, _bad_measurement(m, 0, p2=math.inf))) == [(0, 0.0)]


def test_the_observer_fault_flag_is_answered_0V_at_once():
    rig = Rig(max_consecutive_rejects=50)
    c = rig.c
    rig.preview(0)
    rig.run(0, 5)
    m, e = rig.inputs()
    ns = rig.ns(5)
    flag = codecs.ESTIMATE.decode(codecs.encode_estimate_invalid(ns))
    with pytest.raises(conv.BadMessage) as exc:
        conv.parse_estimate(flag, c.estimate_in, BOUNDS)
    assert exc.value.reason == conv.OBSERVER_FAULT
    assert _cmds(c.on_estimate(ns, exc.value)) == [(ns, 0.0)]     # streak 1 of 50: at once all the same
    level, message, _ = c.status()
    assert level == ERROR and "observer" in message
    assert [(x.volts, x.resend) for x in c.on_measurement(ns, m)] == [(0.0, True)]   # its measurement: a repeat
    rig.advance([(ns, 0.0)])
    first, second, m, e = rig.step(6)
    rig.ref.ctrl.reset(keep_weights=True)
    assert second == [(rig.ns(6), rig.expected(6, m, e))] and c.restarts == 1


# ---------------------------------------------------------------- latched fault, reset
def test_divergence_latches_0V_until_reset():
    rig = Rig(**{"divergence.max_weight_norm": 1e-9})
    c = rig.c
    rig.preview(0)
    k = 0
    while not c.fault:
        first, second, m, e = rig.step(k)
        want = rig.expected(k, m, e)
        assert second[0][1] == (0.0 if c.fault else want)
        rig.advance(second)
        k += 1
        assert k < 50, "no divergence with a 1e-9 weight bound"
    assert second == [(rig.ns(k - 1), 0.0)] and c.faults == 1 and "weight norm" in c.fault
    assert rig.logs[-1][0] == "error" and rig.logs[-1][1].startswith(f"controller diverged at stamp {rig.ns(k - 1)} ns")
    W = c.loop.ctrl.nn.W.copy()
    for j in range(k, k + 5):                                   # every later measurement: 0 V, law not stepped
        m, e = rig.inputs()
        assert _cmds(c.on_estimate(rig.ns(j), e)) == []
        assert _cmds(c.on_measurement(rig.ns(j), m)) == [(rig.ns(j), 0.0)]
        rig.advance([(0, 0.0)])
    assert np.array_equal(c.loop.ctrl.nn.W, W) and c.commands == k
    level, message, values = c.status()
    assert level == ERROR and message.startswith("controller diverged: controller NN weight norm")
    assert values["divergence_fault"] == c.fault and values["safe_commands"] == 5
    fault = c.fault
    c.configure(CFG, SCENARIO, "adaptive", SAFETY, "wait")      # a bound change alone keeps the latch
    assert c.fault == fault and c.rebuilds == 0
    message = c.reset(keep_weights=False)
    assert message == f"controller reset (fault cleared: {fault}); states afresh, seeded initial weights"
    assert rig.logs[-1] == ("info", message) and c.fault == "" and c.status()[0] != ERROR
    rig.ref = ForceLoop("adaptive", MODEL, CFG)                  # afresh, as the reset
    j = k + 5
    rig.run(j, j + 20)


def test_reset_keeps_the_weights_or_reseeds_them():
    rig = Rig()
    c = rig.c
    rig.preview(0)
    for start in range(0, 200, 50):
        rig.preview(start)
        rig.run(start, start + 50)
    W = c.loop.ctrl.nn.W.copy()
    norm = float(np.linalg.norm(W))
    W0 = ForceLoop("adaptive", MODEL, CFG).ctrl.nn.W.copy()
    assert norm > 0 and not np.array_equal(W, W0)
    loop = c.loop
    message = c.reset(keep_weights=True)
    assert message == f"controller reset (no fault latched); states afresh, weights kept (norm {norm:.6g})"
    assert c.loop is not loop and np.array_equal(c.loop.ctrl.nn.W, W) and c.resets == 1
    # the stamps are forgotten: an older stamp is a new sample
    first, second, m, e = rig.step(100)
    assert second and second[0][0] == rig.ns(100) and c.rejects.total == 0
    assert c.reset() .endswith("seeded initial weights")           # default: keep_weights_on_reset false
    assert np.array_equal(c.loop.ctrl.nn.W, W0)
    c.loop.ctrl.nn.W[:] = W
    c.configure(CFG, SCENARIO, "adaptive", {**SAFETY, "divergence.max_weight_norm": norm / 2,
                                            "keep_weights_on_reset": True}, "wait")
    assert c.reset() == ("controller reset (no fault latched); states afresh, seeded initial weights "
                         f"(the current ones, norm {norm:.6g}, are beyond divergence.max_weight_norm)")
    assert np.array_equal(c.loop.ctrl.nn.W, W0)
    pid = Rig("pid")
    assert pid.c.reset(keep_weights=True).endswith("states afresh, no NN weights")


def test_pending_samples_limit_drops_the_oldest():
    rig = Rig()
    c = rig.c
    rig.preview(0)
    inputs = []
    for k in range(PENDING_SAMPLES + 1):                          # measurements only: 9 incomplete samples
        m, e = rig.inputs()
        inputs.append((m, e))
        assert _cmds(c.on_measurement(rig.ns(k), m)) == []
        rig.advance()
    assert c.pending == PENDING_SAMPLES and c.incomplete == 1
    # sample 1 is still held (its estimate answers it), sample 0 was dropped: its estimate is now past
    assert _cmds(c.on_estimate(rig.ns(1), inputs[1][1])) == [(rig.ns(1), rig.ref.compute(*inputs[1],
                                                                                         rig.reference(1)))]
    assert c.incomplete == 1 and c.pending == PENDING_SAMPLES - 1      # nothing older than 1 was left
    assert _cmds(c.on_estimate(rig.ns(0), inputs[0][1])) == [] and c.rejects.by_reason["stamp_past"] == 1
    # answering sample 8 releases the older pending ones (2..7) as incomplete
    assert _cmds(c.on_estimate(rig.ns(8), inputs[8][1]))[0][0] == rig.ns(8)
    assert c.pending == 0 and c.incomplete == 1 + 6
    level, message, values = c.status()
    assert level == WARN and "7 incomplete sample(s)" in message and values["incomplete"] == 7


# ---------------------------------------------------------------- configure, status
def test_configure_refuses_what_it_cannot_use_and_changes_nothing():
    rig = Rig()
    c = rig.c
    loop, gate = c.loop, c.gate
    for args, words in (((CFG, SCENARIO, "fuzzy", SAFETY, "wait"), "adaptive, pid, literal"),
                        ((CFG, SCENARIO, "pid", SAFETY, "sometimes"), "auto, hold, wait"),
                        ((CFG, SCENARIO, "pid", {**SAFETY, "max_consecutive_rejects": -1}, "wait"), "max_consecutive"),
                        ((CFG, SCENARIO, "pid", {**SAFETY, "input_check.max_clock_lead_s": 0.0}, "wait"), "lead"),
                        ((CFG, SCENARIO, "pid", {**SAFETY, "divergence.max_weight_norm": math.nan}, "wait"), "norm"),
                        ((CFG, SCENARIO, "pid", {"max_consecutive_rejects": 3}, "wait"), "missing")):
        with pytest.raises(ValueError, match=words):
            c.configure(*args)
        assert c.loop is loop and c.gate is gate and c.kind == "adaptive" and c.runout_mode == "wait"
        assert c.rebuilds == 0 and c.rejects.limit == 3
    # safety and mode alone: no rebuild, at once; the stamp history is kept
    rig.preview(0)
    rig.run(0, 3)
    c.configure(CFG, SCENARIO, "adaptive", {**SAFETY, "max_consecutive_rejects": 7}, "hold")
    assert c.loop is loop and c.rebuilds == 0 and c.rejects.limit == 7 and c.runout_mode == "hold"
    assert c.last_ns == rig.ns(2)
    # another law: rebuilt (states and weights afresh), stamps kept
    c.configure(CFG, SCENARIO, "pid", SAFETY, "wait")
    assert isinstance(c.loop.ctrl, PidFeedforward) and c.rebuilds == 1 and c.last_ns == rig.ns(2)
    c.configure(CFG, SCENARIO, "pid", SAFETY, "wait", rebuild=True)   # the node: every set_parameters of them
    assert c.rebuilds == 2


STATUS_KEYS = [
    "controller_kind", "scenario", "commands", "safe_commands", "last_command_V", "rejected",
    "rejected_layout", "rejected_non_finite", "rejected_out_of_range", "rejected_stamp_past",
    "rejected_stamp_future", "rejected_observer_fault", "last_rejection", "last_rejection_reason",
    "consecutive_rejects", "longest_reject_streak", "max_consecutive_rejects", "rejected_measurement",
    "rejected_estimate", "rejected_reference", "repeated_stamps", "incomplete", "pending", "divergence_fault",
    "divergence_faults", "restarts_after_safe_hold", "resets", "nn_weight_norm", "adaptation_frozen",
    "adaptation_freeze_reason", "robust_fallback", "quiet_hold_level", "rebuilds", "preview_runout",
    "previews_received", "preview_start_ns", "preview_points", "preview_age_ms", "preview_ahead_ms",
    "preview_ahead_min_ms", "preview_received_age_ms", "preview_runouts", "preview_runout_episodes",
    "waited_for_preview",
]


def test_status_keys_levels_and_texts():
    rig = Rig()
    c = rig.c
    level, message, values = c.status()
    assert (level, message) == (OK, "ok") and list(values) == STATUS_KEYS
    assert values["preview_start_ns"] == "none" and values["preview_points"] == 0 and values["rebuilds"] == 0
    rig.preview(0)
    rig.run(0, 10)
    _, _, values = c.status()
    assert values["preview_start_ns"] == 0 and values["preview_points"] == 101
    assert values["preview_age_ms"] == "9.000" and values["preview_ahead_ms"] == "91.000"
    assert values["preview_ahead_min_ms"] == "91.000" and values["nn_weight_norm"] != "n/a"
    assert c.status()[2]["preview_ahead_min_ms"] == "none"            # a new window
    c.on_measurement(rig.ns(3), rig.driver.meas)                      # one rejected (past)
    assert c.status()[:2] == (WARN, "last period: 1 rejected, 0 repeated, 0 incomplete sample(s), "
                                    "0 answered 0 V for a reference preview that ran out")
    assert c.status()[:2] == (OK, "ok")
    assert Rig("pid").c.status()[2]["nn_weight_norm"] == "n/a"


# ---------------------------------------------------------------- the node adapter, in-process
def test_node_adapter_publishes_what_the_component_returns(monkeypatch):
    """ForceControllerNode without topics: raw bytes into its callbacks, what it publishes captured.
    The command bytes are encode_command of the component's answer; a re-send publishes the very
    same bytes; /diagnostics adds the compute times; a ValueError of configure refuses a change."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from std_srvs.srv import Trigger

    from lepex_ros.nodes.force_controller import ForceControllerNode

    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    domain = int(free_domain([200 + (os.getpid() + i) % 15 for i in range(15)]))   # Fast DDS: <= 232
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    try:
        node = ForceControllerNode(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in CFG.flat().items()])
        sent = []
        node._pub.publish = sent.append
        rig = Rig()
        rig.c = node.component                       # the rig's inputs and reference, the node's component
        data = conv.new_preview_encoder(101, T_NS).encode(0, *zip(*[rig.reference(i) for i in range(101)]))
        node._on_reference(data)
        for k in range(5):
            m, e = rig.inputs()
            node._on_estimate(codecs.encode_estimate(e, rig.ns(k)))
            assert len(sent) == k
            node._on_measurement(codecs.encode_measurement(m, rig.ns(k)))
            want = rig.expected(k, m, e)
            assert sent[-1] == codecs.encode_command(want, rig.ns(k))
            rig.advance([(0, want)])
        node._on_measurement(codecs.encode_measurement(m, rig.ns(4)))      # a lockstep re-send
        assert len(sent) == 6 and sent[-1] is sent[-2]
        node._on_measurement(b"\x00\x01\x00\x00garbage")
        assert len(sent) == 6 and node.rejected["measurement"] == 1
        level, message, values = node._diagnostics()
        assert list(values)[:len(STATUS_KEYS)] == STATUS_KEYS
        assert list(values)[len(STATUS_KEYS):] == ["compute_window_samples", "compute_window_mean_us",
                                                   "compute_window_max_us", "compute_mean_us", "compute_max_us"]
        assert values["compute_window_samples"] == "5" and values["commands"] == 5
        # parameters: the declared checks first, then configure with the candidate values
        [refused] = node.set_parameters([Parameter("controller_kind", value="fuzzy")])
        assert not refused.successful and "adaptive, pid, literal" in refused.reason
        [ok] = node.set_parameters([Parameter("controller_kind", value="pid")])
        assert ok.successful and isinstance(node.loop.ctrl, PidFeedforward) and node.rebuilds == 1
        [ok] = node.set_parameters([Parameter("controller.K2", value=30.0)])
        assert ok.successful and node.rebuilds == 2 and node.loop.ctrl is not None
        assert node.component.cfg.controller.K2 == 30.0 == node.params.config.controller.K2
        [ok] = node.set_parameters([Parameter("input_check.range_factor", value=1.5)])
        assert ok.successful and node.rebuilds == 2 and node.bounds.force_N == pytest.approx(
            1.5 * CFG.plant.area_A_m2 * CFG.plant.supply_pressure_Pa)

        def refuse(*args, **kwargs):
            raise ValueError("the component cannot use these")
        monkeypatch.setattr(node.component, "configure", refuse)
        [refused] = node.set_parameters([Parameter("preview_runout", value="hold")])
        assert not refused.successful and refused.reason == "the component cannot use these"
        assert node.get_parameter("preview_runout").value == "wait" and node.runout_mode == "wait"
        monkeypatch.undo()
        reply = node._on_reset(Trigger.Request(), Trigger.Response())
        assert reply.success and reply.message == ("controller reset (no fault latched); states afresh, "
                                                   "no NN weights")
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
