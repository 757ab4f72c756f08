"""core.components.driver: the driver node's policy stepped by hand, with explicit stamps (no ROS, no clock).

Each test drives DriverComponent the way the node's realtime tick or lockstep callback does
(commit_tick / read / integrate / realtime_command, lockstep_command) on a SimDriver, and asserts on
the voltages committed, the counters and the latches: the command for sample k-d, saturation, the
watchdog's hold and ramp, rejects and their streak, the e-stop and its refused reset, the limits,
the duration. The node over topics: test_hydraulic_driver.py.
"""
import math

import pytest

from lepex_ros.core.checks import NON_FINITE, BadMessage
from lepex_ros.core.components.driver import (BACKENDS, DriverComponent, check_settings, limit_violation,
                                              open_hardware)
from lepex_ros.core.hardware import HARDWARE_METHODS, Hardware
from lepex_ros.core.loop import Measurement, SimDriver
from lepex_ros.core.params import Config
from lepex_ros.core.scenarios import get_scenario

T = 1_000_000                 # ns
WALL0 = 1_797_000_000_000_000_000


class Rig:
    """A realtime driver component on the paper sim, ticked by hand; ``now`` is the monotonic clock (ns)."""

    def __init__(self, cfg, **settings):
        self.s = check_settings({"scenario": "paper", "mode": "realtime", **settings}, cfg)
        self.hw, device = open_hardware(cfg, self.s)
        self.core = DriverComponent()
        self.core.configure(cfg, self.s, self.hw, device)
        self.now = 10 * T
        assert self.core.activate(self.now) == ""
        self.k = 0

    def stamp(self, k):
        return WALL0 + k * T

    def tick(self, answer=None, bad=None):
        """One realtime tick: commit, read sample k, then (optionally) the command answering it arrives."""
        c = self.core
        c.commit_tick(self.now)
        m = c.read(self.stamp(self.k), self.now, count_misses=True)
        self.hw.integrate()
        c.integrated()
        if bad is not None:
            c.realtime_command(self.stamp(self.k), bad, self.now, 0)
        elif answer is not None:
            c.realtime_command(self.stamp(self.k), answer, self.now + T // 2, T // 2)
        self.k += 1
        self.now += T
        return m


def test_both_backends_implement_the_hardware_interface(cfg):
    assert isinstance(SimDriver(cfg, get_scenario("paper")), Hardware)
    from lepex_ros.daq.driver import DaqDriver
    for name in HARDWARE_METHODS:
        assert callable(getattr(DaqDriver, name)), name
    assert set(BACKENDS) == {"sim", "daq"}


def test_settings_are_checked_naming_the_parameter(cfg):
    for values, text in (({"backend": "can"}, "backend 'can': unknown; allowed: sim, daq"),
                         ({"mode": "fast"}, "mode 'fast'"),
                         ({"command_timeout_s": 0.0}, "command_timeout_s 0.0: must be a finite number > 0"),
                         ({"valve_limit_V": 11.0}, "valve_limit_V 11.0: must be in (0, plant.valve_voltage_limit_V"),
                         ({"max_consecutive_rejects": -1}, "max_consecutive_rejects -1"),
                         ({"force_limit_N": math.nan}, "force_limit_N nan"),
                         ({"diag_late_warn_ratio": 0.9}, "diagnostics thresholds: late_warn_ratio")):
        with pytest.raises(ValueError, match=text.replace("(", r"\(").replace(")", r"\)")):
            check_settings(values, cfg)


def test_realtime_commits_the_command_answering_sample_k_minus_1_saturated(cfg):
    rig = Rig(cfg, valve_limit_V=2.0)
    hold = rig.hw.hold_V
    m0 = rig.tick(answer=1.5)
    assert m0.valve_command_V == hold                     # before any command: the holding voltage
    m1 = rig.tick(answer=-7.0)
    assert m1.valve_command_V == 1.5                      # the answer to sample 0, on [t1, t2)
    m2 = rig.tick(answer=0.25)
    assert m2.valve_command_V == -2.0 and rig.core.clamped == 1
    assert rig.core.applied == 2 and rig.core.late == 0


def test_missing_commands_hold_then_ramp_then_safe(cfg):
    """No answer from sample 5 on: held for command_timeout_s (20 samples), a linear ramp over
    safe_ramp_s (30 samples), then 0 V; counted late; the watchdog trips once; a fresh command ends it."""
    rig = Rig(cfg, command_timeout_s=0.02, safe_ramp_s=0.03)
    for _ in range(5):
        rig.tick(answer=2.0)
    volts = [rig.tick().valve_command_V for _ in range(70)]
    assert volts[0] == 2.0                                # the answer to sample 4
    held = [v for v in volts[1:] if v == 2.0]
    assert 19 <= len(held) <= 21
    ramp = volts[1 + len(held):]
    assert all(a > b for a, b in zip(ramp, ramp[1:29]))   # strictly down
    assert ramp[-1] == 0.0 and ramp.index(0.0) <= 31
    assert rig.core.wd_trips == 1 and rig.core.wd_tripped and rig.core.late == 69   # the first commits sample 4's
    assert "command watchdog tripped" in rig.core.faults()[0]
    rig.tick(answer=1.0)                                  # fresh command at sample 75
    assert rig.tick(answer=1.0).valve_command_V == 1.0 and not rig.core.wd_tripped


def test_rejected_commands_hold_then_beyond_the_streak_0V(cfg):
    rig = Rig(cfg, max_consecutive_rejects=2)
    rig.tick(answer=1.0)
    bad = BadMessage("valve command: valve is not finite (nan)", NON_FINITE)
    volts = [rig.tick(bad=bad).valve_command_V for _ in range(4)]
    assert volts[0] == 1.0 and volts[1] == 1.0            # held (the watchdog's hold)
    assert volts[3] == 0.0                                # 3 > 2 rejects in a row: 0 V at once
    assert rig.core.rejected == 4 and rig.core.reject_streak == 4 and "not finite" in rig.core.last_reject
    level, message = rig.core.summary("active", "")
    assert (level, message) == (1, "rejecting valve commands: valve 0 V")
    rig.tick(answer=0.5)
    assert rig.core.reject_streak == 0


def test_estop_latches_and_reset_is_refused_while_a_fault_persists(cfg):
    rig = Rig(cfg, command_timeout_s=0.002, safe_ramp_s=0.0)
    rig.tick(answer=1.0)
    assert rig.core.latch_estop() is False and rig.core.latch_estop() is True
    assert all(rig.tick(answer=1.0).valve_command_V == 0.0 for _ in range(3))   # from the next commit on
    for _ in range(5):
        rig.tick()                                        # commands stop: the watchdog trips (a fault)
    ok, text = rig.core.reset_estop()
    assert not ok and "command watchdog tripped" in text and rig.core.estop
    rig.tick(answer=1.0)
    rig.tick(answer=1.0)
    assert rig.core.reset_estop() == (True, "e-stop cleared: valve follows commands again")
    rig.tick(answer=0.7)
    assert rig.tick(answer=0.7).valve_command_V == 0.7


def test_a_limit_latches_a_safe_stop_until_back_in_range(cfg):
    m = Measurement(force_N=1300.0)
    assert limit_violation(m, 6e6, 1200.0, 0.5).startswith("force beyond limit: |F_L| 1300 N > force_limit_N 1200")
    assert limit_violation(Measurement(pressure_B_Pa=7e6), 6e6, 1200.0, 0.5).startswith("pressure above relief")
    assert limit_violation(Measurement(joint_angle_rad=-0.6), 6e6, 1200.0, 0.5).startswith("joint angle beyond")
    assert limit_violation(Measurement(), 6e6, 1200.0, 0.5) == ""
    rig = Rig(cfg, force_limit_N=1.0)                     # the paper rig starts at 0 N and moves off it
    rig.tick(answer=-3.0)
    for _ in range(40):
        rig.tick(answer=-3.0)
        if rig.core.limit_fault:
            break
    assert rig.core.limit_fault.startswith("limit at sample") and rig.core.estop
    assert rig.core.summary("active", "")[0] == 2
    ok, text = rig.core.reset_estop()
    assert not ok and "still beyond the limit" in text


def test_the_duration_ends_sampling_with_the_valve_at_0V(cfg):
    rig = Rig(cfg, duration_s=0.005)
    for _ in range(6):
        rig.tick(answer=1.0)
    assert rig.core.finished and not rig.core.sampling and rig.hw.u_now_V == 0.0 and rig.hw.k == 5
    assert rig.core.activate(rig.now).startswith("the configured duration has been run")
    assert rig.core.summary("active", "") == (0, "duration reached: sampling stopped, valve 0 V")


def test_lockstep_advances_one_sample_per_matching_command(cfg):
    s = check_settings({"scenario": "paper", "mode": "lockstep"}, cfg)
    hw, device = open_hardware(cfg, s)
    core = DriverComponent()
    core.configure(cfg, s, hw, device)
    core.activate(0)
    core.read(0, 0, count_misses=False)
    assert core.lockstep_command(5 * T, 1.0) is False and core.unmatched == 1      # not the current sample
    assert core.lockstep_command(0, BadMessage("bad", NON_FINITE)) is False and core.rejected == 1
    assert core.lockstep_command(0, 20.0) is True and hw.k == 1 and core.clamped == 1
    core.latch_estop()
    core.read(T, 1, count_misses=False)
    assert core.lockstep_command(T, 1.0) is True and core.u_committed == 0.0        # e-stop: 0 V


def test_inactive_commands_are_dropped_not_queued(cfg):
    rig = Rig(cfg)
    rig.core.make_safe()
    rig.core.realtime_command(rig.stamp(0), 1.0, 0, 0)
    assert rig.core.ignored_inactive == 1 and rig.core.cmds == {}
    assert rig.hw.u_now_V == 0.0


def test_status_values_name_every_counter(cfg):
    rig = Rig(cfg)
    rig.tick(answer=1.0)
    rig.tick(answer=1.0)
    values = rig.core.values(rig.core.take_window())
    for key in ("late_commands", "applied_commands", "deadline_misses", "watchdog", "estop", "limit_fault",
                "max_consecutive_rejects", "command_latency_run_p99_s", "sampling", "finished"):
        assert key in values, key
    assert values["applied_commands"] == "1" and values["watchdog"] == "ok" and values["sampling"] == "true"
    assert values["command_latency_p50_s"] != "nan"
    assert rig.core.take_window()["samples"] == 0           # the window starts afresh


@pytest.mark.parametrize("scenario", ["wearer", "robust_kinematic"])
def test_a_kinematic_scenario_gets_a_driver_whose_measurement_carries_the_filtered_acceleration(scenario):
    """`wearer` and `robust_kinematic` sense the joint through the position channel's kinematic filter:
    the sim backend is a KinematicSimDriver and its measurement carries x_c'' (what the observer and
    controller nodes use instead of the joint model's); a truth-sensed scenario's carries NaN."""
    from lepex_ros.core.closed_loop import KinematicSimDriver

    cfg = Config()
    hw, what = open_hardware(cfg, check_settings({"scenario": scenario, "mode": "lockstep"}, cfg))
    assert isinstance(hw, KinematicSimDriver) and what == f"sim:{scenario}"
    accel = []
    for _ in range(50):
        m = hw.sample()
        accel.append(m.cylinder_accel_m_s2)
        assert m.cylinder_accel_m_s2 == hw.joint.cylinder_accel_m_s2
        hw.advance(0.0)
    assert all(math.isfinite(a) for a in accel) and len(set(accel)) > 1
    plain, _ = open_hardware(cfg, check_settings({"scenario": "robust", "mode": "lockstep"}, cfg))
    assert not isinstance(plain, KinematicSimDriver) and math.isnan(plain.sample().cylinder_accel_m_s2)


def test_the_window_report_logs_a_trip_naming_the_missing_input_and_new_rejects_once(cfg):
    """The 1 Hz report (what the node logs): a watchdog trip names the input the node found missing,
    new rejects are logged once with their count, the recovery once; the missing input is kept while
    the trip lasts."""
    rig = Rig(cfg, command_timeout_s=0.005)
    c = rig.core
    rig.tick(answer=0.1)
    for _ in range(20):                               # no command for 20 ms > command_timeout_s (5 ms)
        rig.tick()
    w = c.take_window()
    assert w["trips"] == 1 and w["tripped"]
    c.events.clear()
    assert c.report_window(w, "/lepex/estimate (rbf_observer): none received") == \
        "/lepex/estimate (rbf_observer): none received"
    assert [lvl for lvl, _ in c.events] == ["warning"] and "missing: /lepex/estimate (rbf_observer)" in c.events[0][1]
    assert c.report_window(c.take_window(), "") == "/lepex/estimate (rbf_observer): none received"   # kept
    c.events.clear()
    rig.tick(bad=BadMessage("valve command: not finite", NON_FINITE))
    rig.tick(bad=BadMessage("valve command: not finite", NON_FINITE))
    c.report_window(c.take_window(), "")
    assert [t for _, t in c.events if "rejected" in t] == [
        "valve commands rejected: 2 in the last period, 2 so far (last: valve command: not finite)"]
    c.events.clear()
    c.report_window(c.take_window(), "")
    assert not [t for _, t in c.events if "rejected" in t]     # nothing new: nothing logged


def test_lockstep_polling_gates_the_first_sample_on_peers_and_resends_an_unanswered_one(cfg):
    s = check_settings({"scenario": "paper", "mode": "lockstep", "lockstep_resend_s": 0.5}, cfg)
    hw, device = open_hardware(cfg, s)
    core = DriverComponent()
    core.configure(cfg, s, hw, device)
    core.activate(0)
    core.awaiting_peers = True
    assert core.lockstep_due(1, lambda: False) is None and core.awaiting_peers     # nobody to receive it
    assert core.lockstep_due(2, lambda: True) == 0 and not core.awaiting_peers     # sample 0 (k T)
    core.read(0, 2, count_misses=False)
    assert core.lockstep_due(2 + 400_000_000, lambda: True) is None                # answered in time: nothing
    assert core.lockstep_due(3 + 500_000_000, lambda: True) == 0 and core.resends == 1
    assert core.lockstep_command(0, 1.0) and core.lockstep_stamp_ns == T           # the next sample's stamp
    w = core.take_window(3 + 500_000_000 + 600_000_000)
    assert w["stalled"] and core.inputs_in_question(w)                             # no answer for 0.6 s


def test_status_judges_the_loop_statistics_and_places_the_node_values(cfg):
    """The 1 Hz status: an OK policy state with late commands above the ERROR ratio is ERROR naming the
    statistics; the node's values follow the policy's, ``missing_input`` ends them."""
    rig = Rig(cfg)
    for k in range(50):
        rig.tick(answer=1.0 if k % 2 else None)     # every other sample unanswered: half the commits late
    c = rig.core
    w = c.take_window(rig.now)
    level, message, values = c.status("active", w, c.values(w), "", {"timing": "t"})
    assert level == 2 and message.startswith("loop statistics:") and "late" in message   # 50 % > the ERROR ratio
    keys = list(values)
    assert keys[0] == "lifecycle_state" and keys[-2:] == ["timing", "missing_input"]
    assert values["missing_input"] == "none"


def test_estop_and_reset_requests_answer_and_log_once(cfg):
    rig = Rig(cfg)
    c = rig.core
    assert c.estop_request() == (True, "e-stop latched: valve 0 V")
    assert c.estop_request() == (True, "e-stop latched: valve 0 V (already latched)")
    assert [lvl for lvl, t in c.events if "E-STOP" in t] == ["warning"]
    ok, message = c.reset_request()
    assert ok and message.startswith("e-stop cleared") and c.events[-1] == ("info", message)


def test_the_sampling_loop_ticks_under_the_lock_and_goes_safe_when_a_tick_raises(cfg):
    """rt.timing.run_sampling with a ticker that never sleeps: each tick under the lock, the plant
    integrated after it, deadlines skipped after a late wake-up counted as overruns; a raising tick
    latches the thread fault with the valve at 0 V."""
    import threading

    from lepex_ros.rt.timing import Ticker, run_sampling

    class Instant(Ticker):
        def __init__(self):
            super().__init__(T)
            self.waits = 0

        def start(self):
            self.deadline_ns = 0

        def wait(self):
            self.waits += 1
            self.now_ns = self.deadline_ns + (3 * T if self.waits == 2 else 0)   # the 2nd wake-up 3 T late
            skipped = (self.now_ns - self.deadline_ns) // T
            self.deadline_ns += skipped * T
            return skipped

    rig = Rig(cfg)
    lock = threading.RLock()
    seen = []

    def tick(now_ns, deadline_ns):
        assert lock._is_owned()
        seen.append(deadline_ns)
        rig.core.commit_tick(now_ns)
        rig.core.read(WALL0 + deadline_ns, now_ns, count_misses=True)
        if len(seen) == 5:
            rig.core.sampling = False               # as the duration's last sample does

    run_sampling(rig.core, lock, Instant(), tick, lambda: False)
    assert seen == [0, 4 * T, 5 * T, 6 * T, 7 * T] and rig.core.overruns == 3
    assert rig.hw.k == 4                            # integrated after each tick that left sampling on

    rig = Rig(cfg)

    def boom(now_ns, deadline_ns):
        raise RuntimeError("boom")

    run_sampling(rig.core, lock, Instant(), boom, lambda: False)
    assert "sampling thread failed: RuntimeError('boom')" in rig.core.thread_fault
    assert not rig.core.sampling and rig.hw.u_now_V == 0.0
