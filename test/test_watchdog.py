"""core.watchdog.StallPolicy: hold, then ramp to the safe state (issue 11, item 6). No ROS, no wall clock."""
import pytest

from lepex_ros.app.bench.stall import stall_error_N
from lepex_ros.core.watchdog import HOLD, OK, RAMP, SAFE, StallPolicy

MS = 1_000_000


def test_hold_then_linear_ramp_then_safe():
    p = StallPolicy(hold_s=0.02, ramp_s=0.03)
    assert p.time_to_safe_s == pytest.approx(0.05)
    held = -0.8
    seen = []
    for age_ms in range(1, 61):
        held = p.voltage(age_ms * MS, held)
        seen.append((age_ms, p.state, held))
    for age_ms, state, u in seen:
        if age_ms <= 20:
            assert (state, u) == (HOLD, -0.8)                          # a short stall: the voltage held
        elif age_ms < 50:
            assert state == RAMP
            assert u == pytest.approx(-0.8 * (1 - (age_ms - 20) / 30))  # linear from the held value
        else:
            assert (state, u) == (SAFE, 0.0)                            # bounded: safe at hold + ramp
    assert p.tripped


def test_fresh_command_ends_hold_and_ramp():
    p = StallPolicy(0.02, 0.03)
    p.voltage(30 * MS, 1.0)
    assert p.state == RAMP and p.tripped
    p.fresh()
    assert p.state == OK and not p.tripped
    assert p.voltage(25 * MS, 2.0) == pytest.approx(2.0 * (1 - 5 / 30))   # a new ramp starts from the new hold


def test_zero_ramp_is_a_step_and_bad_values_refused():
    p = StallPolicy(0.005, 0.0)
    assert p.voltage(5 * MS, 1.0) == 1.0
    assert p.voltage(6 * MS, 1.0) == 0.0 and p.state == SAFE
    for hold, ramp in ((0.0, 0.01), (-1.0, 0.01), (0.01, -0.1), (float("nan"), 0.01)):
        with pytest.raises(ValueError):
            StallPolicy(hold, ramp)


def test_a_short_stall_costs_less_held_than_switched_to_zero(cfg):
    """10 missing commands at the zero crossing of 200 sin(3 pi t) N: held ~16 N, 0 V after 5 ms ~250 N."""
    held, _ = stall_error_N(cfg, "paper", 1.6667, 10, StallPolicy())
    zeroed, _ = stall_error_N(cfg, "paper", 1.6667, 10, StallPolicy(0.005, 0.0))
    assert held < 25.0
    assert zeroed > 5 * held


def test_a_dead_controller_reaches_the_safe_state_in_bounded_samples(cfg):
    p = StallPolicy(0.02, 0.03)
    _, applied = stall_error_N(cfg, "paper", 1.6667, 200, p, after_s=0.0)
    k0 = 1667
    stall = applied[k0:k0 + 200]
    assert (stall[:20] == applied[k0 - 1]).all()          # held for 20 samples
    assert abs(stall[20]) < abs(applied[k0 - 1])           # then ramping
    assert (stall[49:] == 0.0).all()                       # 0 V from 50 ms on, for as long as it lasts
