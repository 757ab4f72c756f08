"""``ObserverComponent`` (lepex_ros.core.components.observer) stepped by hand, without ROS.

ros2_controllers-style: the component is built from config/paper_rig.yaml and scenario ``paper``
and stepped with explicit stamps (ints in ns, or sec/nanosec objects) and Measurements from
:class:`~lepex_ros.core.loop.SimDriver`. Checked (the rbf_observer node's docstring is the spec):

- estimates equal those of a bare ``Estimator`` fed the same samples, bit for bit;
- a repeated stamp is answered with ``REPEAT`` and not integrated twice;
- stamps from the past, the future (wall clock lead, jump) and malformed ones are rejected and
  counted by reason; so is a ``BadMessage`` handed in by the node's parse, and the valid message of
  the same stamp is answered afterwards;
- a short reject streak is bridged; after ``max_consecutive_rejects`` + 1 rejects in a row the
  status is ERROR (one error logged) and the next valid sample restarts the observer from it
  (force from the measurement, spool k_s u of the held voltage, weights kept);
- a divergence latches the fault flag for every later valid sample, through a reconfiguration,
  until ``reset``; ``reset(keep_weights)`` keeps or reseeds the weights as the node did;
- ``configure`` rebuilds on a changed config/scenario, applies safety values without a rebuild,
  and refuses unusable values with ValueError leaving everything as it was;
- ``status()``: today's keys, levels and texts.

The last tests check the ROS side of the split: the component and ``core.checks`` import without
rclpy, ``ros.node_utils`` still exports ``StampGate`` (raising ``ros.conversions.BadMessage``),
``RejectStats`` and ``stamp_gate``, the node's parameter defaults are the ones used here, and the
node (in process, no executor spinning, its publisher replaced) publishes what the component says.
"""
from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

from lepex_ros.core.checks import (LAYOUT, NON_FINITE, OUT_OF_RANGE, REASONS, STAMP_FUTURE, STAMP_PAST, BadMessage,
                                   RejectStats, StampGate)
from lepex_ros.core.components.observer import ERROR, FAULT_FLAG, OK, REPEAT, SAFETY_KEYS, WARN, ObserverComponent
from lepex_ros.core.loop import Estimate, Estimator, Measurement, SimDriver
from lepex_ros.core.params import load_config
from lepex_ros.core.scenarios import get_scenario

REPO = Path(__file__).resolve().parent.parent
CFG = load_config(REPO / "config" / "paper_rig.yaml")
PAPER = get_scenario("paper")
T_NS = round(CFG.loop.sample_period_s * 1e9)
# the rbf_observer node's defaults (test_node_defaults_are_the_ones_used_here checks them)
SAFETY = {
    "max_consecutive_rejects": 3,
    "keep_weights_on_reset": False,
    "input_check.max_stamp_jump_samples": 100,
    "input_check.max_clock_lead_s": 1.0,
    "input_check.range_factor": 3.0,
    "input_check.pressure_min_Pa": -1e6,
    "input_check.pressure_max_factor": 2.0,
    "input_check.angle_margin_rad": 0.2,
    "input_check.stroke_margin_m": 0.01,
    "input_check.max_joint_velocity_rad_s": 50.0,
    "input_check.max_cylinder_velocity_m_s": 5.0,
    "divergence.max_innovation_N": 2000.0,
    "divergence.max_residual_force_N_s": 1e8,
    "divergence.max_weight_norm": 1000.0,
}
STATUS_KEYS = [
    "scenario", "answered", "rejected", *(f"rejected_{r}" for r in REASONS), "last_rejection",
    "last_rejection_reason", "consecutive_rejects", "longest_reject_streak", "max_consecutive_rejects",
    "repeated_stamps", "divergence_fault", "divergence_faults", "flagged_estimates", "restarts_after_rejects",
    "resets", "last_sample", "force_hat_N", "spool_hat_A", "innovation_N", "residual_force_N_s",
    "residual_spool_A_s", "observer_weight_norm", "rebuilds",
]


class Stamp(NamedTuple):
    """Duck-types builtin_interfaces/Time for the stamp gate."""
    sec: int
    nanosec: int


def samples(n: int, scenario=PAPER, cfg=CFG) -> list[Measurement]:
    """``n`` open-loop samples of the sim driver (valve: the holding voltage plus a 5 Hz, 1 V sine), copied."""
    drv = SimDriver(cfg, scenario)
    out = []
    for k in range(n):
        out.append(dataclasses.replace(drv.sample()))
        drv.advance(drv.hold_V + math.sin(2 * math.pi * 5.0 * k * cfg.loop.sample_period_s))
    return out


SAMPLES = samples(400)


def bare(cfg=CFG, scenario=PAPER) -> Estimator:
    return Estimator(scenario.model_params(cfg.plant), cfg, scenario.initial_force_N)


def component(**safety) -> ObserverComponent:
    core = ObserverComponent()
    core.configure(CFG, PAPER, {**SAFETY, **safety})
    return core


def fields(e: Estimate) -> tuple:
    return dataclasses.astuple(e)


def run(core: ObserverComponent, ks, ref: Estimator | None = None):
    """Step ``core`` with SAMPLES[k] at stamp k T for k in ``ks``; with ``ref``, check each estimate against it."""
    out = None
    for k in ks:
        out = core.step(k * T_NS, SAMPLES[k])
        assert isinstance(out, Estimate), (k, out)
        if ref is not None:
            assert fields(out) == fields(ref.update(SAMPLES[k])), k
    return out


# ---------------------------------------------------------------- the estimates
def test_estimates_equal_a_bare_estimator_exactly():
    core, ref = component(), bare()
    for k, m in enumerate(SAMPLES):
        stamp = k * T_NS if k % 2 else Stamp(*divmod(k * T_NS, 1_000_000_000))   # both stamp forms
        out = core.step(stamp, m)
        e = ref.update(m)
        assert out is core.estimator.est and fields(out) == fields(e), k
    assert np.array_equal(core.estimator.observer.W, ref.observer.W)
    assert core.answered == len(SAMPLES) and core.rejects.total == 0 and core.repeated == 0
    level, message, values = core.status()
    assert (level, message) == (OK, "ok") and values["answered"] == len(SAMPLES)
    assert values["last_sample"] == len(SAMPLES) - 1
    assert values["force_hat_N"] == f"{ref.est.force_N:.6g}" and values["rebuilds"] == 0
    assert abs(ref.est.force_N - SAMPLES[-1].force_N) < 50.0    # it is a working observer, not zeros


def test_repeated_stamp_answered_again_and_not_integrated_twice():
    core, ref = component(), bare()
    run(core, range(10), ref)
    before = fields(core.estimator.est)
    W = core.estimator.observer.W.copy()
    other = dataclasses.replace(SAMPLES[9], force_N=SAMPLES[9].force_N + 500.0)
    assert core.step(9 * T_NS, other) is REPEAT                  # same stamp, even with other values
    assert core.step(Stamp(0, 9 * T_NS), SAMPLES[9]) is REPEAT
    assert core.step(9 * T_NS, BadMessage("measurement: nan", NON_FINITE)) is REPEAT   # today: not parsed
    assert fields(core.estimator.est) == before and np.array_equal(core.estimator.observer.W, W)
    assert core.repeated == 3 and core.answered == 10 and core.rejects.total == 0
    run(core, range(10, 30), ref)                                 # continues as if sent once
    assert core.status()[2]["repeated_stamps"] == 3


# ---------------------------------------------------------------- bad input
def test_bad_stamps_rejected_by_reason_and_not_integrated():
    core, ref = component(max_consecutive_rejects=100), bare()
    run(core, range(20), ref)
    est = fields(core.estimator.est)
    cases = [
        (5 * T_NS, STAMP_PAST, "older than the last accepted"),
        (19 * T_NS - 1, STAMP_PAST, "older than the last accepted"),
        ((19 + 101) * T_NS, STAMP_FUTURE, "jumps"),                      # > 100 periods after 19
        (time.time_ns() + 10**11, STAMP_FUTURE, "ahead of the wall clock"),   # 100 s ahead, bound 1 s
        (Stamp(-1, 0), LAYOUT, "malformed"),
        (Stamp(0, 1_000_000_000), LAYOUT, "malformed"),
    ]
    for i, (stamp, reason, text) in enumerate(cases):
        m = SAMPLES[20] if reason != STAMP_PAST else SAMPLES[5]
        assert core.step(stamp, m) is None, (stamp, reason)
        assert core.rejects.last_reason == reason and text in core.rejects.last, core.rejects.last
        assert core.rejects.streak == i + 1
    assert fields(core.estimator.est) == est and core.answered == 20
    counts = core.rejects.by_reason
    assert (counts[STAMP_PAST], counts[STAMP_FUTURE], counts[LAYOUT]) == (2, 2, 2) and core.rejects.total == 6
    run(core, range(20, 40), ref)                   # nothing of it reached the observer
    level, message, values = core.status()
    assert level == WARN and message == "6 measurement(s) rejected in the last period"
    assert values["rejected_stamp_past"] == 2 and values["rejected_stamp_future"] == 2
    assert values["rejected_layout"] == 2 and values["rejected"] == 6 and values["consecutive_rejects"] == 0
    assert values["longest_reject_streak"] == 6 and values["restarts_after_rejects"] == 0
    assert core.status()[:2] == (OK, "ok")         # a new window


def test_a_genuine_stamp_jump_costs_one_sample():
    core = component()
    run(core, range(10))
    jump = (9 + 500) * T_NS
    assert core.step(jump, SAMPLES[10]) is None and core.rejects.last_reason == STAMP_FUTURE
    assert core.step(jump, SAMPLES[10]) is None                  # a re-send of the jumped sample too
    assert isinstance(core.step(jump + T_NS, SAMPLES[10]), Estimate)   # the next one is followed
    assert core.rejects.by_reason[STAMP_FUTURE] == 2


def test_bad_message_counted_by_reason_then_same_stamp_answered():
    core, ref = component(), bare()
    run(core, range(10), ref)
    assert core.step(10 * T_NS, BadMessage("measurement: load_force = nan", NON_FINITE)) is None
    assert core.step(None, BadMessage("12 bytes are not a serialized JointState", LAYOUT)) is None   # undecodable
    assert core.step(10 * T_NS, BadMessage("measurement: load_force = 1e6 beyond 5361 N", OUT_OF_RANGE)) is None
    assert core.rejects.by_reason == {**dict.fromkeys(REASONS, 0), NON_FINITE: 1, LAYOUT: 1, OUT_OF_RANGE: 1}
    assert core.rejects.last == "measurement: load_force = 1e6 beyond 5361 N"
    assert core.rejects.last_reason == OUT_OF_RANGE and core.rejects.streak == 3 and not core.rejects.persistent
    run(core, range(10, 20), ref)               # the valid message of stamp 10 is answered; the gap is bridged
    assert core.restarts == 0 and not core.events
    _, _, values = core.status()
    assert values["last_rejection_reason"] == OUT_OF_RANGE and values["rejected"] == 3


def test_short_streak_bridged_without_restart():
    core, ref = component(), bare()
    run(core, range(10), ref)
    estimator = core.estimator
    for k in range(10, 13):                                     # max_consecutive_rejects = 3: still bridged
        assert core.step(k * T_NS, BadMessage("nan", NON_FINITE)) is None
    assert core.status()[0] == WARN
    for k in range(13, 30):                                      # integrates across the gap, like a bare one
        out = core.step(k * T_NS, SAMPLES[k])
        assert fields(out) == fields(ref.update(SAMPLES[k])), k
    assert core.estimator is estimator and core.restarts == 0


def test_persistent_streak_is_error_and_restarts_from_the_next_valid_sample():
    core = component()
    run(core, range(50))
    W = core.estimator.observer.W.copy()
    assert not np.array_equal(W, bare().observer.W)             # learnt something: "kept" is visible
    for i, k in enumerate(range(50, 55)):                        # 5 rejects, limit 3
        assert core.step(k * T_NS, BadMessage(f"bad {k}", NON_FINITE)) is None
        assert core.rejects.persistent == (i >= 3)
    level, message, values = core.status()
    assert level == ERROR and message == "5 measurements rejected in a row (last: bad 54); no estimates"
    assert values["consecutive_rejects"] == 5
    assert list(core.events) == [("error", "4 measurements rejected in a row (last: bad 53); "
                                           "no estimates until valid ones resume")]    # once, at limit + 1
    m = SAMPLES[55]
    out = core.step(55 * T_NS, m)
    assert isinstance(out, Estimate) and core.restarts == 1 and core.rejects.streak == 0
    obs = core.estimator.observer
    ks = obs.c.ks
    assert out.force_N == m.force_N == obs.force_N                            # re-initialised from it
    assert out.spool_A == obs.spool_A == ks * m.valve_command_V != core.estimator.x0_A
    assert np.array_equal(obs.W, W)                                           # weights kept
    assert out.innovation_N == 0.0
    # the restarted observer goes on as a fresh one started at that sample with those two changes
    ref = bare()
    ref.update(m)
    ref.observer.spool_A, ref.observer.W[:] = ks * m.valve_command_V, W
    for k in range(56, 80):
        assert fields(core.step(k * T_NS, SAMPLES[k])) == fields(ref.update(SAMPLES[k])), k
    level, message, values = core.status()
    assert (level, message) == (OK, "ok") and values["restarts_after_rejects"] == 1
    assert values["longest_reject_streak"] == 5


def test_max_consecutive_rejects_zero_restarts_after_one_reject():
    core = component(max_consecutive_rejects=0)
    run(core, range(5))
    assert core.step(5 * T_NS, BadMessage("x", LAYOUT)) is None
    assert core.status()[0] == ERROR and len(core.events) == 1
    assert isinstance(core.step(6 * T_NS, SAMPLES[6]), Estimate) and core.restarts == 1


# ---------------------------------------------------------------- divergence
def test_divergence_latches_the_fault_flag_until_reset():
    # the observer NN on (off by default): its small bias makes the second sample's innovation nonzero
    core = ObserverComponent()
    core.configure(CFG.replace(**{"observer.nn_output_scale": 1e-3}), PAPER, {**SAFETY, "divergence.max_innovation_N": 1e-6})
    assert isinstance(core.step(0, SAMPLES[0]), Estimate)        # the first sample: innovation 0
    assert core.step(T_NS, SAMPLES[1]) is FAULT_FLAG
    fault = core.fault
    assert fault.startswith("innovation |") and fault.endswith("| N > 1e-06 N"), fault
    assert list(core.events) == [("error", f"observer diverged at stamp {T_NS} ns: {fault}; estimates flagged "
                                           "invalid until ~/reset")]
    est = fields(core.estimator.est)
    # every later valid sample: the flag; repeats are repeats; rejects are rejects; nothing integrated
    assert core.step(T_NS, SAMPLES[1]) is REPEAT
    assert core.step(2 * T_NS, BadMessage("nan", NON_FINITE)) is None
    for k in range(2, 20):
        assert core.step(k * T_NS, SAMPLES[k]) is FAULT_FLAG, k
    assert fields(core.estimator.est) == est and core.faults == 1 and core.flagged == 19 and core.answered == 1
    # a safety change (no rebuild) and a rebuild keep the latch
    core.configure(CFG, PAPER, SAFETY)
    assert core.step(20 * T_NS, SAMPLES[20]) is FAULT_FLAG
    core.configure(CFG, PAPER, SAFETY, rebuild=True)
    assert core.step(0, SAMPLES[0]) is FAULT_FLAG and core.fault == fault
    level, message, values = core.status()
    assert level == ERROR and message == f"observer diverged: {fault}; estimates flagged invalid until ~/reset"
    assert values["divergence_fault"] == fault and values["divergence_faults"] == 1
    assert values["flagged_estimates"] == 21 and values["answered"] == 1
    # ~/reset clears it: the next measurement re-initialises the observer (spool k_s u of the held voltage)
    reply = core.reset(keep_weights=False)
    assert reply == (f"observer reset (fault cleared: {fault}); re-initialised at the next measurement with "
                     "seeded initial weights")
    assert core.events[-1] == ("info", reply) and core.fault == "" and core.resets == 1
    assert core.status()[:2] == (OK, "ok")
    m = SAMPLES[30]
    out = core.step(0, m)                                        # the stamps were forgotten: 0 is fine
    assert isinstance(out, Estimate) and out.force_N == m.force_N
    assert out.spool_A == core.estimator.observer.c.ks * m.valve_command_V
    assert np.array_equal(core.estimator.observer.W, seeded_W())
    for k in range(31, 60):
        assert isinstance(core.step((k - 30) * T_NS, SAMPLES[k]), Estimate), k


def seeded_W() -> np.ndarray:
    e = bare()
    e.update(SAMPLES[0])                  # the first update re-initialises: the seeded W0
    return e.observer.W.copy()


def test_reset_with_keep_weights():
    core = component()
    run(core, range(60))
    W = core.estimator.observer.W.copy()
    norm = float(np.linalg.norm(W))
    assert not np.array_equal(W, seeded_W())
    reply = core.reset(keep_weights=True)
    assert reply == f"observer reset (no fault latched); re-initialised at the next measurement with weights kept (norm {norm:.6g})"
    assert isinstance(core.step(60 * T_NS, SAMPLES[60]), Estimate)
    assert np.array_equal(core.estimator.observer.W, W)
    # the configured keep_weights_on_reset is the default of reset()
    core.configure(CFG, PAPER, {**SAFETY, "keep_weights_on_reset": True})
    assert "weights kept" in core.reset()
    core.configure(CFG, PAPER, SAFETY)
    assert core.reset().endswith("with seeded initial weights")
    assert isinstance(core.step(61 * T_NS, SAMPLES[61]), Estimate)
    assert np.array_equal(core.estimator.observer.W, seeded_W())


def test_reset_keep_weights_beyond_the_norm_bound_reseeds():
    core = component()
    run(core, range(30))
    norm = core.estimator.observer.weight_norm()
    core.configure(CFG, PAPER, {**SAFETY, "divergence.max_weight_norm": norm / 2})
    reply = core.reset(keep_weights=True)
    assert reply.endswith(f"with seeded initial weights (the current ones, norm {norm:.6g}, are beyond "
                          "divergence.max_weight_norm)")
    core.configure(CFG, PAPER, SAFETY)
    assert isinstance(core.step(30 * T_NS, SAMPLES[30]), Estimate)
    assert np.array_equal(core.estimator.observer.W, seeded_W())
    # non-finite weights are never kept either
    core.estimator.observer.W[0, 0] = math.nan
    assert core.reset(keep_weights=True).endswith("norm nan, are beyond divergence.max_weight_norm)")


def test_divergence_on_weight_norm_and_status_after_reset():
    core = component(**{"divergence.max_weight_norm": 1e-3})     # the seeded weights are already beyond it
    assert core.step(0, SAMPLES[0]) is FAULT_FLAG
    assert core.fault.startswith("observer weight norm ") and core.fault.endswith(" > 0.001")
    assert core.status()[0] == ERROR


# ---------------------------------------------------------------- configure
def test_configure_with_a_changed_parameter_rebuilds():
    core = component()
    run(core, range(30))
    estimator, gate = core.estimator, core.gate
    cfg2 = dataclasses.replace(CFG, observer=dataclasses.replace(CFG.observer, learning_rate=10.0))
    core.configure(cfg2, PAPER, SAFETY)
    assert core.rebuilds == 1 and core.estimator is not estimator and core.cfg is cfg2
    assert core.estimator.observer.op.learning_rate == 10.0
    assert core.gate.last_ns is None                              # stamps forgotten: an older one is fine
    ref = bare(cfg2)
    for k in range(5, 40):                                        # re-initialised at the next measurement
        assert fields(core.step(k * T_NS, SAMPLES[k])) == fields(ref.update(SAMPLES[k])), k
    # a scenario change rebuilds from its model
    robust = get_scenario("robust")
    core.configure(cfg2, robust, SAFETY)
    assert core.rebuilds == 2 and core.estimator.accel.model == robust.model_params(cfg2.plant)
    assert core.status()[2]["scenario"] == "robust" and core.status()[2]["rebuilds"] == 2
    # rebuild=True forces one (the node: any accepted change of the schema or the scenario)
    estimator = core.estimator
    core.configure(cfg2, robust, SAFETY, rebuild=True)
    assert core.rebuilds == 3 and core.estimator is not estimator


def test_configure_safety_only_keeps_the_observer_and_the_stamps():
    core = component()
    run(core, range(30))
    estimator = core.estimator
    core.configure(CFG, PAPER, {**SAFETY, "max_consecutive_rejects": 7, "input_check.max_stamp_jump_samples": 2})
    assert core.rebuilds == 0 and core.estimator is estimator and core.rejects.limit == 7
    assert core.step(10 * T_NS, SAMPLES[10]) is None and core.rejects.last_reason == STAMP_PAST   # history kept
    assert core.step(29 * T_NS, SAMPLES[29]) is REPEAT
    assert core.step((29 + 3) * T_NS, SAMPLES[30]) is None and core.rejects.last_reason == STAMP_FUTURE
    assert isinstance(core.step(30 * T_NS, SAMPLES[30]), Estimate)
    assert core.status()[2]["max_consecutive_rejects"] == 7


@pytest.mark.parametrize("key, value", [
    ("max_consecutive_rejects", -1), ("max_consecutive_rejects", 2.5), ("max_consecutive_rejects", True),
    ("keep_weights_on_reset", 1), ("input_check.max_stamp_jump_samples", 0),
    ("input_check.max_clock_lead_s", 0.0), ("input_check.max_clock_lead_s", math.inf),
    ("divergence.max_innovation_N", -3.0), ("divergence.max_innovation_N", math.nan),
    ("divergence.max_residual_force_N_s", 0.0), ("divergence.max_weight_norm", "1000"),
])
def test_configure_refuses_unusable_values_and_keeps_the_old_ones(key, value):
    core = component()
    run(core, range(10))
    before = (core.estimator, core.gate, dict(core.safety), core._limits, core.rejects.limit, core.rebuilds)
    cfg2 = dataclasses.replace(CFG, observer=dataclasses.replace(CFG.observer, learning_rate=10.0))
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        core.configure(cfg2, PAPER, {**SAFETY, key: value})
    assert (core.estimator, core.gate, core.safety, core._limits, core.rejects.limit, core.rebuilds) == before
    assert core.cfg is CFG
    assert isinstance(core.step(10 * T_NS, SAMPLES[10]), Estimate)


def test_configure_refuses_a_missing_key_and_an_unbuildable_config():
    core = component()
    with pytest.raises(ValueError, match="divergence.max_weight_norm"):
        core.configure(CFG, PAPER, {k: v for k, v in SAFETY.items() if k != "divergence.max_weight_norm"})
    bad = dataclasses.replace(CFG, loop=dataclasses.replace(CFG.loop, sample_period_s=0.0))
    with pytest.raises(ValueError, match="sample_period_s"):
        core.configure(bad, PAPER, SAFETY)
    bad = dataclasses.replace(CFG, observer=dataclasses.replace(CFG.observer, pole_fast_rad_s=math.nan))
    with pytest.raises(ValueError, match="cannot build the observer"):
        core.configure(bad, PAPER, SAFETY)
    assert core.cfg is CFG and core.rebuilds == 0


def test_step_never_raises_for_odd_input():
    core = component(max_consecutive_rejects=100)
    run(core, range(3))
    assert core.step(3 * T_NS, None) is None and core.rejects.last_reason == LAYOUT
    assert core.step(None, None) is None and core.rejects.last_reason == LAYOUT
    assert core.step(4 * T_NS, ValueError("no reason attribute")) is None
    assert core.rejects.total == 3 and core.answered == 3


# ---------------------------------------------------------------- status
def test_status_keys_levels_and_texts():
    core = component()
    level, message, values = core.status()
    assert (level, message) == (OK, "ok") and list(values) == STATUS_KEYS
    assert values["divergence_fault"] == "none" and values["scenario"] == "paper"
    assert values["max_consecutive_rejects"] == 3 and values["last_rejection"] == ""
    run(core, range(5))
    core.step(2 * T_NS, SAMPLES[2])
    level, message, values = core.status()
    assert (level, message) == (WARN, "1 measurement(s) rejected in the last period") and list(values) == STATUS_KEYS
    assert values["last_rejection"] == f"stamp {2 * T_NS} ns is older than the last accepted {4 * T_NS} ns"
    assert values["last_rejection_reason"] == STAMP_PAST and values["consecutive_rejects"] == 1
    assert (OK, WARN, ERROR) == (0, 1, 2)
    for name in ("force_hat_N", "spool_hat_A", "innovation_N", "residual_force_N_s", "residual_spool_A_s",
                 "observer_weight_norm"):
        assert isinstance(values[name], str) and math.isfinite(float(values[name])), name


def test_checks_stamp_gate_and_reject_stats_by_hand():
    gate = StampGate(10 * T_NS, 10**9)
    assert gate.check(Stamp(1, 5)) == 1_000_000_005 == gate.check_ns(1_000_000_005)
    with pytest.raises(BadMessage, match="malformed") as info:
        gate.check(Stamp(1, 1_000_000_000))
    assert info.value.reason == LAYOUT
    stats = RejectStats(1)
    assert not stats.reject(info.value) and stats.reject(BadMessage("b", STAMP_PAST)) and stats.persistent
    assert stats.values()["rejected_layout"] == 1 and stats.new_in_window() == 2 and stats.new_in_window() == 0


# ---------------------------------------------------------------- the ROS side of the split
def test_component_and_checks_import_without_rclpy():
    code = ("import sys; sys.modules['rclpy'] = None\n"
            "from lepex_ros.core.components.observer import ObserverComponent\n"
            "from lepex_ros.core.checks import StampGate, RejectStats, stamp_gate\n"
            "from lepex_ros.core.loop import SimDriver\n"
            "from lepex_ros.core.params import load_config\n"
            "from lepex_ros.core.scenarios import get_scenario\n"
            f"cfg = load_config({str(REPO / 'config' / 'paper_rig.yaml')!r})\n"
            "core = ObserverComponent()\n"
            f"core.configure(cfg, get_scenario('paper'), {SAFETY!r})\n"
            "assert core.step(0, SimDriver(cfg, get_scenario('paper')).sample()) is core.estimator.est\n"
            "loaded = [m for m, mod in sys.modules.items() if mod is not None\n"
            "          and m.startswith(('rclpy', 'lepex_ros.ros', 'lepex_ros.nodes'))]\n"
            "assert not loaded, loaded\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_node_utils_reexports_the_checks():
    from lepex_ros.core import checks
    from lepex_ros.ros import conversions, node_utils

    assert node_utils.RejectStats is checks.RejectStats
    assert issubclass(node_utils.StampGate, checks.StampGate)
    gate = node_utils.stamp_gate(SAFETY, CFG.loop.sample_period_s)
    assert type(gate) is node_utils.StampGate and gate.max_jump_ns == 100 * T_NS and gate.max_lead_ns == 10**9
    gate.accept(gate.check_ns(5 * T_NS))
    for stamp, reason in ((Stamp(0, 4 * T_NS), STAMP_PAST), (Stamp(-1, 0), LAYOUT), (Stamp(0, 500 * T_NS), STAMP_FUTURE)):
        with pytest.raises(conversions.BadMessage) as info:     # what the nodes catch
            gate.check(stamp)
        assert info.value.reason == reason
    kept = node_utils.stamp_gate({**SAFETY, "input_check.max_stamp_jump_samples": 2}, CFG.loop.sample_period_s, keep=gate)
    assert type(kept) is node_utils.StampGate and kept.last_ns == 5 * T_NS and kept.max_jump_ns == 2 * T_NS
    assert checks.REASONS == conversions.REASONS
    assert (node_utils.OK, node_utils.WARN, node_utils.ERROR) == (OK, WARN, ERROR)


def test_node_defaults_are_the_ones_used_here():
    from lepex_ros.nodes.rbf_observer import SAFETY_SPECS

    assert {s.key: s.default for s in SAFETY_SPECS} == SAFETY
    assert set(SAFETY_KEYS) <= set(SAFETY)


def test_node_publishes_what_the_component_says(monkeypatch):
    """In process: RbfObserverNode's callback fed raw CDR bytes, its publisher replaced (no executor spins,
    and discovery off): estimates of a bare Estimator, re-sends, rejects, the fault flag,
    ~/reset, parameters refused and applied, the diagnostics keys. Discovery is off."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from std_srvs.srv import Trigger

    from lepex_ros.interfaces import ESTIMATE_NAMES, MEASUREMENT_NAMES
    from lepex_ros.nodes.rbf_observer import RbfObserverNode
    from lepex_ros.ros import codecs, conversions

    monkeypatch.setenv("ROS_DOMAIN_ID", str(100 + os.getpid() % 10))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "OFF")      # no other participant is ever matched
    meas_codec, est_codec = codecs.JointStateCodec(MEASUREMENT_NAMES), codecs.JointStateCodec(ESTIMATE_NAMES)
    context = Context()
    rclpy.init(context=context)
    try:
        node = RbfObserverNode(context=context,
                               parameter_overrides=[Parameter(k, value=v) for k, v in CFG.flat().items()])
        sent = []
        monkeypatch.setattr(node, "_pub", type("Pub", (), {"publish": staticmethod(sent.append)})())
        assert node.core.cfg.flat() == CFG.flat() and node.estimator is node.core.estimator

        def feed(k: int, m: Measurement | None = None, ns: int | None = None) -> list[bytes]:
            n = len(sent)
            node._on_measurement(codecs.encode_measurement(SAMPLES[k] if m is None else m,
                                                           k * T_NS if ns is None else ns, meas_codec))
            return sent[n:]

        ref = bare()
        for k in range(20):
            ref.update(SAMPLES[k])
            # the node's time is the stamp's seconds: the same sample index, the stamp's time
            expected = dataclasses.replace(ref.est, time_s=k * T_NS / 1e9)
            assert feed(k) == [codecs.encode_estimate(expected, k * T_NS, est_codec)], k
        assert feed(19) == [sent[-1]]                                            # a re-send: the same bytes
        assert feed(20, dataclasses.replace(SAMPLES[20], force_N=math.nan)) == []   # rejected
        assert feed(18) == []                                                    # stamp_past
        n = len(sent)
        node._on_measurement(b"\x00\x01\x00\x00garbage")                        # undecodable: layout
        assert len(sent) == n
        _, _, values = node.core.status()
        assert values["rejected_non_finite"] == 1 and values["rejected_stamp_past"] == 1
        assert values["rejected_layout"] == 1 and values["repeated_stamps"] == 1 and values["answered"] == 20
        level, message, values = node._diagnostics()
        assert list(values)[:len(STATUS_KEYS)] == STATUS_KEYS and "compute_mean_us" in values

        # parameters: refused ones keep the old value, accepted safety values apply without a rebuild
        [refused] = node.set_parameters([Parameter("divergence.max_innovation_N", value=-3.0)])
        assert not refused.successful and node.core.safety["divergence.max_innovation_N"] == 2000.0
        estimator = node.estimator
        [ok] = node.set_parameters([Parameter("divergence.max_innovation_N", value=1e-6)])
        assert ok.successful and node.estimator is estimator and node.core.rebuilds == 0
        [flag] = feed(20)
        with pytest.raises(conversions.BadMessage) as info:
            conversions.parse_estimate(est_codec.decode(flag), Estimate())
        assert info.value.reason == conversions.OBSERVER_FAULT and node.core.fault.startswith("innovation")
        assert feed(20) == [flag] and feed(21) == [codecs.encode_estimate_invalid(21 * T_NS, est_codec)]
        assert node._diagnostics()[0] == ERROR

        # ~/reset clears the latch; the response is the component's message
        [ok] = node.set_parameters([Parameter("divergence.max_innovation_N", value=2000.0)])
        response = node._on_reset(Trigger.Request(), Trigger.Response())
        assert response.success and response.message.startswith("observer reset (fault cleared: innovation")
        assert response.message.endswith("with seeded initial weights")
        [est] = feed(22)
        assert not math.isnan(est_codec.decode(est).position[0]) and node.core.resets == 1
        # a schema change rebuilds
        [ok] = node.set_parameters([Parameter("observer.learning_rate", value=10.0)])
        assert ok.successful and node.core.rebuilds == 1 and node.estimator.observer.op.learning_rate == 10.0
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
