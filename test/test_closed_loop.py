"""core.closed_loop.ClosedLoop: the one per-sample order (issue 12), and its callers computing through it.

No ROS, no wall clock: the order is checked with recording fakes, the results bit for bit.
"""
import numpy as np
import pytest

from lepex_ros.app.bench.stall import stall_error_N
from lepex_ros.core.closed_loop import ClosedLoop
from lepex_ros.core.loop import Measurement, SimDriver
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.core.sim import TRACE_FIELDS, run_closed_loop

N = 400


def _by_hand(cl, n):
    """Trace columns from ClosedLoop.step / advance, named as run_closed_loop's."""
    cols = {k: [] for k in TRACE_FIELDS if k != "compute_s"}
    for k in range(n):
        m, e, r, u, _ = cl.step()
        for key, val in (("t_s", m.time_s), ("ref_N", r[0]), ("force_N", m.true_force_N),
                         ("force_meas_N", m.force_N), ("force_hat_N", e.force_N), ("spool_A", m.true_spool_A),
                         ("spool_hat_A", e.spool_A), ("u_V", m.valve_command_V), ("u_cmd_V", u),
                         ("joint_angle_rad", m.joint_angle_rad), ("cylinder_velocity_m_s", m.cylinder_velocity_m_s)):
            cols[key].append(val)
        if k < n - 1:
            cl.advance(u)
    return {k: np.array(v) for k, v in cols.items()}


@pytest.mark.parametrize("scenario,kind", [("paper", "adaptive"), ("robust", "adaptive"), ("robust", "pid"),
                                           ("paper", "literal")])
def test_stepped_by_hand_is_run_closed_loop_bit_for_bit(cfg, scenario, kind):
    sc = get_scenario(scenario)
    hand = _by_hand(ClosedLoop(cfg, sc, kind), N)
    trace = run_closed_loop(cfg, sc, kind, duration_s=(N - 1) * cfg.loop.sample_period_s).trace
    assert len(trace["t_s"]) == N
    for key, col in hand.items():
        assert np.array_equal(col, trace[key]), key


class _Log:
    """Fakes of the driver, estimator, reference, controller and clock, writing one shared log."""

    def __init__(self):
        self.log, self.k = [], 0
        self.meas, self.est = Measurement(), object()

    # driver
    def sample(self):
        self.meas.sample, self.meas.time_s = self.k, self.k * 1e-3
        self.log.append(("sample", self.k))
        return self.meas

    def advance(self, u):
        self.log.append(("advance", u))
        self.k += 1

    # estimator
    def update(self, m):
        assert m is self.meas
        self.log.append(("estimate", m.sample))
        return self.est

    # controller
    def compute(self, m, e, r):
        assert m is self.meas and e is self.est and r == ("r", m.time_s)
        self.log.append(("compute", m.sample))
        return 10.0 + m.sample

    def clock(self):
        self.log.append(("clock",))
        return len(self.log)


class _Ref:
    def __init__(self, log):
        self.log = log

    def sample(self, t):
        self.log.log.append(("reference", t))
        return ("r", t)


def test_order_is_the_docstrings_and_the_clock_brackets_each_stage(cfg):
    fake = _Log()
    # (no start blend: it would sample the profile at t = 0 once more before the first sample's call)
    cl = ClosedLoop(cfg.replace(**{"loop.start_blend_s": 0.0}), get_scenario("paper"), "adaptive", driver=fake,
                    clock=fake.clock)
    cl.estimator, cl.loop, cl.reference = fake, fake, _Ref(fake)
    ticks = [(t.command_V, t.stamps) for t in cl.run(3)]
    expected = []
    for k in range(3):
        expected += [("sample", k), ("clock",), ("estimate", k), ("clock",), ("reference", k * 1e-3), ("clock",),
                     ("compute", k), ("clock",)]
        if k < 2:
            expected.append(("advance", 10.0 + k))     # the command of sample k, handed over before sample k+1
    assert fake.log == expected                         # and no advance after the last sample
    # stamps: clock() just before the observer, the reference and the controller, and just after it
    assert ticks[0] == (10.0, (2, 4, 6, 8))
    assert [u for u, _ in ticks] == [10.0, 11.0, 12.0]


@pytest.mark.parametrize("delay", [1, 2])
def test_command_at_tk_is_on_the_valve_from_tk_plus_delay(cfg, delay):
    """Zero-order hold, computation delay: u computed at t_k is held over [t_k+d, t_k+d+1)."""
    c = cfg.replace(**{"loop.delay_samples": delay})
    sc = get_scenario("paper")
    tr = run_closed_loop(c, sc, "adaptive", duration_s=0.3).trace
    lim = c.plant.valve_voltage_limit_V
    assert np.array_equal(tr["u_V"][delay:], np.clip(tr["u_cmd_V"][:-delay], -lim, lim))
    assert np.all(tr["u_V"][:delay] == SimDriver(c, sc).hold_V)  # before the first command: the holding voltage


def test_stall_bench_without_a_stall_applies_the_closed_loops_commands(cfg):
    at_s, after_s = 0.1, 0.3
    err, applied = stall_error_N(cfg, "paper", at_s, 0, None, after_s=after_s)
    n = len(applied)
    tr = run_closed_loop(cfg, get_scenario("paper"), "adaptive", duration_s=(n - 1) * cfg.loop.sample_period_s).trace
    assert np.array_equal(applied, tr["u_cmd_V"])
    k0 = int(round(at_s / cfg.loop.sample_period_s))
    assert err == np.max(np.abs(tr["force_N"][k0:] - tr["ref_N"][k0:]))


def test_stalled_commands_never_reach_the_driver(cfg):
    """During the stall the driver gets the held voltage, not the controller's: the valve shows it."""
    k0, n_stall = 100, 10
    _, held = stall_error_N(cfg, "paper", k0 * cfg.loop.sample_period_s, n_stall, None, after_s=0.05)
    _, free = stall_error_N(cfg, "paper", k0 * cfg.loop.sample_period_s, 0, None, after_s=0.05 + n_stall * 1e-3)
    assert np.array_equal(held[:k0], free[:k0])
    assert np.all(held[k0:k0 + n_stall] == held[k0 - 1]) and held[k0] != free[k0]


@pytest.mark.parametrize("at_rest", [True, False])
def test_first_command_is_the_held_voltage_when_the_observer_starts_at_rest(cfg, at_rest):
    """Bumpless start on `robust` (model errors): the first command answering the rig at rest is the
    voltage holding it (observer.start_at_rest), not the model's own holding voltage (0.74 V off)."""
    c = cfg.replace(**{"observer.start_at_rest": at_rest})
    tr = run_closed_loop(c, get_scenario("robust"), "adaptive", duration_s=0.005).trace
    step = abs(tr["u_cmd_V"][0] - tr["u_V"][0])
    assert (step < 0.05) if at_rest else (step > 0.5), step
