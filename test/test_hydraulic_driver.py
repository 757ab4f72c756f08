"""Topic-level tests of the ``hydraulic_driver`` lifecycle node (real ROS 2, driver in a subprocess).

The driver runs as its installed executable with a parameter file built from
``config/paper_rig.yaml``; the test process is the lifecycle manager (``~/change_state``) and,
where needed, the controller (it answers each measurement with a valve command at the same stamp).

No test bounds wall-clock time (the machine stalls for milliseconds now and then; ``lepex bench``
measures time): realtime behaviour is judged on the driver's ticks and stamps (the watchdog's
hold and ramp in ticks, which a stall can only make fewer). Tests that are not about the watchdog
use a 50 ms command timeout so that a scheduling hiccup does not trip it.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from lepex_ros.core.loop import SimDriver
from lepex_ros.core.params import dump_config, load_config, yaml_load
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.ros import conversions as conv

REPO = Path(__file__).resolve().parent.parent
EXE = Path(sys.executable).parent / "hydraulic_driver"
CONFIG = REPO / "config" / "paper_rig.yaml"
# A domain of our own in 90..101 (test_ros_params uses 40..89), discovery on this host only. Other
# sessions on the same host may run ROS tests at the same time, so each test probes its candidate
# domain (first 90 + pid % 12, then the next ones) and takes the first one where no other node shows up.
DOMAINS = [90 + (os.getpid() + i) % 12 for i in range(12)]
PROBE_S = 0.4
T_NS = 1_000_000
VALVE = conv.MEASUREMENT_NAMES.index("valve")

pytestmark = pytest.mark.skipif(not EXE.exists(), reason=f"{EXE} not installed (pip install -e .)")


@pytest.fixture(scope="module")
def cfg():
    return load_config(CONFIG)


@pytest.fixture
def harness(monkeypatch, tmp_path):
    """The test's node in a domain no other node is using (the driver is started in the same one)."""
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_LOG_DIR", str(tmp_path / "ros_log"))
    busy = {}
    for domain in DOMAINS:
        monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
        h = Harness(domain)
        time.sleep(PROBE_S)
        others = h.foreign_nodes()
        if not others:
            break
        busy[domain] = others
        h.close()
    else:
        pytest.skip(f"every ROS domain in {DOMAINS[0]}..{DOMAINS[-1]} is in use: {busy}")
    yield h
    h.close()


# ----------------------------------------------------------------------------- the driver process
from lepex_ros.nodes.hydraulic_driver import REJECT_LIMIT  # noqa: E402

STALE_ANSWER_NS = 5_000_000   # a backlog this old is not worth answering (its answers are late)


class Driver:
    def __init__(self, cfg, tmp_path: Path, env: dict, name: str, **params):
        doc = {"/**": {"ros__parameters": {**dump_config(cfg), **params}}}
        self.params_file = tmp_path / f"{name}.yaml"
        self.params_file.write_text(yaml.safe_dump(doc))
        self.log_file = tmp_path / f"{name}.log"
        self._log = open(self.log_file, "wb")
        self.proc = subprocess.Popen([str(EXE), "--ros-args", "--params-file", str(self.params_file)],
                                     stdout=self._log, stderr=subprocess.STDOUT, env=env)

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_file.read_text(errors="replace")

    def stop(self, sig=signal.SIGINT, timeout=5.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        self._log.close()
        return self.proc.returncode


@pytest.fixture
def start_driver(cfg, tmp_path, harness):
    started = []

    def start(**params) -> Driver:
        # these tests drive the plant open loop (constant volts): the force and the joint run to
        # where the safety limits would stop them, so the limits are wide unless a test sets them
        wide = {"force_limit_N": 1e9, "relief_pressure_Pa": 1e12,
                "plant": {**dump_config(cfg)["plant"], "joint_angle_limit_rad": 3.0}}
        d = Driver(cfg, tmp_path, dict(os.environ), f"driver{len(started)}", **{**wide, **params})
        started.append(d)
        harness._warmed.clear()          # a new server: warm its services again
        return d

    yield start
    hung = []
    for d in started:                      # SIGINT, wait, SIGKILL: every process, even if the test failed
        running = d.proc.poll() is None
        rc = d.stop()
        if running and rc != 0:
            hung.append((d.log_file.name, rc))
    assert not hung, f"driver did not exit cleanly on SIGINT: {hung}"


# ----------------------------------------------------------------------------- the test's own node
class Harness:
    """Lifecycle manager + controller + recorder, spun in a background thread."""

    def __init__(self, domain: int):
        self.domain = domain
        self.truth_sub = None
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node("driver_test", context=self.ctx)
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.lock = threading.Lock()
        self.meas: list[tuple[float, int, list[float], list[float]]] = []  # (recv wall s, stamp ns, position, velocity)
        self.truth: list[tuple[int, list[float]]] = []
        self.clock: list[int] = []
        self.diags: list[tuple[float, int, str, dict]] = []               # (recv monotonic, level, message, values)
        self.answer = None     # callable(stamp_ns, position) -> u (float) or None for no answer
        self.answered: list[int] = []
        self.valve_counts: dict[float, int] = {}
        self.cmd_pub = self.node.create_publisher(JointState, "/lepex/valve_command",
                                                  QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
        self.node.create_subscription(JointState, "/lepex/measurement", self._on_meas, qos)
        self.node.create_subscription(ClockMsg, "/clock", lambda m: self.clock.append(conv.stamp_to_ns(m.clock)), qos)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, qos)
        self._warmed: set = set()      # clients whose server has answered once (Harness._warm)
        self.change = self.node.create_client(ChangeState, "/hydraulic_driver/change_state")
        self.get = self.node.create_client(GetState, "/hydraulic_driver/get_state")
        self.estop = self.node.create_client(Trigger, "/hydraulic_driver/estop")
        self.reset = self.node.create_client(Trigger, "/hydraulic_driver/reset_estop")
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        try:
            self.executor.spin()
        except Exception:  # noqa: BLE001 - context shut down during close()
            pass

    def record_truth(self):
        """Also record /lepex/sim_truth (off by default: one 1 kHz stream less to process in Python)."""
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.truth_sub = self.node.create_subscription(
            JointState, "/lepex/sim_truth",
            lambda m: self.truth.append((conv.stamp_to_ns(m.header.stamp), list(m.position))), qos)

    def _on_meas(self, m: JointState):
        stamp = conv.stamp_to_ns(m.header.stamp)
        answer = self.answer
        # a realtime sample (wall-clock stamp) this process is too far behind to answer in time is not
        # answered: on a loaded machine the test's own backlog would otherwise make every answer late
        stale = stamp > 10**17 and time.time_ns() - stamp > STALE_ANSWER_NS
        if answer is not None and not stale:   # answer first: the realtime driver waits for it
            u = answer(stamp, m.position)
            if u is not None:
                self.send(u, stamp)
                self.answered.append(stamp)
        with self.lock:
            self.meas.append((time.time(), stamp, list(m.position), list(m.velocity)))
            self.valve_counts[m.position[VALVE]] = self.valve_counts.get(m.position[VALVE], 0) + 1

    def n(self) -> int:
        return len(self.meas)

    def count(self, valve: float) -> int:
        return self.valve_counts.get(valve, 0)

    def _on_diag(self, msg: DiagnosticArray):
        for s in msg.status:
            if s.name.startswith("hydraulic_driver"):
                with self.lock:
                    self.diags.append((time.monotonic(), s.level[0] if isinstance(s.level, bytes) else int(s.level),
                                       s.message, {kv.key: kv.value for kv in s.values}))

    def send(self, u: float, stamp_ns: int, names=("valve",)):
        msg = JointState(name=list(names), position=[u])
        conv.set_stamp_ns(msg.header.stamp, stamp_ns)
        self.cmd_pub.publish(msg)

    # ---- helpers
    def foreign_nodes(self) -> list[str]:
        return [f"{ns.rstrip('/')}/{n}" for n, ns in self.node.get_node_names_and_namespaces()
                if n != self.node.get_name()]

    def call(self, client, request, timeout=30.0):
        # the timeouts guard against a hang, never a pass criterion: an answer takes ~0.1 s here, and the
        # one CI failure of 5 s (2026-12-24, a configure) came from the machine or DDS, not the node
        assert client.wait_for_service(timeout_sec=10.0), f"{client.srv_name} not available"
        fut = client.call_async(request)
        end = time.monotonic() + timeout
        while not fut.done() and time.monotonic() < end:
            time.sleep(0.005)
        assert fut.done(), f"{client.srv_name}: no answer in {timeout} s"
        return fut.result()

    def _warm(self, client, request, tries: int = 20, timeout: float = 1.5) -> None:
        """Until ``client``'s server answers ``request`` (one that changes nothing). A server that has just
        come up can drop a response to a client whose response reader it has not matched yet (seen twice
        in CI: no answer to a configure in 5 and 30 s; ros2/rmw_fastrtps#390)."""
        if client in self._warmed:
            return
        assert client.wait_for_service(timeout_sec=10.0), f"{client.srv_name} not available"
        for _ in range(tries):
            fut = client.call_async(request)
            end = time.monotonic() + timeout
            while not fut.done() and time.monotonic() < end:
                time.sleep(0.005)
            if fut.done():
                self._warmed.add(client)
                return
        raise AssertionError(f"{client.srv_name}: no answer to {tries} harmless requests")

    def transition(self, tid: int) -> bool:
        # an invalid transition (create: never valid once the node exists) is refused and changes nothing
        self._warm(self.change, ChangeState.Request(transition=Transition(id=Transition.TRANSITION_CREATE)))
        return self.call(self.change, ChangeState.Request(transition=Transition(id=tid))).success

    def state(self) -> str:
        self._warm(self.get, GetState.Request())
        return self.call(self.get, GetState.Request()).current_state.label

    def trigger(self, client) -> Trigger.Response:
        return self.call(client, Trigger.Request())

    def wait_matched(self, timeout=10.0):
        """Until the driver's publishers and command subscription (created at configure) are discovered."""
        ok = wait_for(lambda: self.node.count_publishers("/lepex/measurement") >= 1
                      and self.cmd_pub.get_subscription_count() >= 1, timeout)
        assert ok, "driver endpoints not discovered"
        time.sleep(0.2)   # graph discovery can precede the DDS endpoint match by a little
        assert self.node.count_publishers("/lepex/measurement") == 1, (
            f"another session publishes /lepex/measurement on domain {self.domain}: {self.foreign_nodes()}")

    def measurements(self):
        with self.lock:
            return list(self.meas)

    def diag(self, after: float, pred=lambda lvl, msg, v: True, timeout=3.0):
        """The first diagnostics status received after monotonic time ``after`` satisfying ``pred``."""
        found = []

        def check():
            with self.lock:
                for t, lvl, msg, v in self.diags:
                    if t > after and pred(lvl, msg, v):
                        found.append((lvl, msg, v))
                        return True
            return False

        assert wait_for(check, timeout), f"no matching diagnostics in {timeout} s; last: {self.diags[-1:]}"
        return found[0]

    def close(self):
        self.answer = None
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)
        self.thread.join(timeout=2.0)


def wait_for(pred, timeout: float, step: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return pred()


CONFIGURE, ACTIVATE, DEACTIVATE, CLEANUP = (Transition.TRANSITION_CONFIGURE, Transition.TRANSITION_ACTIVATE,
                                            Transition.TRANSITION_DEACTIVATE, Transition.TRANSITION_CLEANUP)


def bring_up(h: Harness, activate=True):
    assert h.transition(CONFIGURE)
    h.wait_matched()
    if activate:
        assert h.transition(ACTIVATE)


def replay(cfg, commands: list[float], limit: float):
    """The offline SimDriver fed the same (saturated) commands: the samples the driver must publish."""
    sim = SimDriver(cfg, get_scenario("paper"))
    out = []
    for u in [None] + commands:
        if u is not None:
            sim.advance(min(max(u, -limit), limit))
        m = sim.sample()
        msg = conv.fill_measurement(conv.new_measurement_msg(), m, 0)
        out.append((list(msg.position), list(msg.velocity)[:2], [m.true_force_N, m.true_spool_A]))
    return out


# ----------------------------------------------------------------------------- (1) inactive = safe
def test_inactive_driver_publishes_nothing_and_applies_no_command(start_driver, harness, cfg):
    """Inactive: no sample, commands dropped (not queued). The first measurement after configure +
    activate holds the sim's rest voltage SimDriver.hold_V (as ``lepex sim``), after a later
    re-activation 0 V exactly."""
    start_driver(mode="lockstep", lockstep_resend_s=0.0)
    assert harness.state() == "unconfigured"
    bring_up(harness, activate=False)
    assert harness.state() == "inactive"
    for _ in range(50):                    # commands for sample 0 (and others) while inactive
        harness.send(5.0, 0)
        harness.send(5.0, time.time_ns())
        time.sleep(0.005)
    time.sleep(0.2)
    assert harness.measurements() == [] and harness.clock == []

    harness.node.destroy_publisher(harness.cmd_pub)      # lockstep waits for a controller before sample 0
    time.sleep(0.2)
    t = time.monotonic()
    assert harness.transition(ACTIVATE)
    _, msg, _ = harness.diag(t, lambda lvl, msg, v: v["lifecycle_state"] == "active")
    assert "waiting for a controller" in msg and harness.n() == 0
    harness.cmd_pub = harness.node.create_publisher(JointState, "/lepex/valve_command",
                                                    QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
    assert wait_for(lambda: harness.n() >= 1, 3.0)
    time.sleep(0.3)                        # a queued stale command would advance the plant now
    [(_, stamp, pos, vel)] = harness.measurements()
    expected = replay(cfg, [], 10.0)[0]
    assert stamp == 0 and harness.clock == [0]
    assert pos[VALVE] == SimDriver(cfg, get_scenario("paper")).hold_V == expected[0][VALVE]
    assert pos == expected[0]

    harness.send(3.0, 0)                   # the answer to sample 0 advances one sample
    assert wait_for(lambda: harness.n() >= 2, 3.0)
    assert harness.measurements()[1][1] == T_NS and harness.measurements()[1][2][VALVE] == 3.0

    assert harness.transition(DEACTIVATE)
    assert harness.state() == "inactive"
    for _ in range(40):
        harness.send(4.0, T_NS)
        time.sleep(0.005)
    time.sleep(0.2)
    assert harness.n() == 2
    assert harness.transition(ACTIVATE)    # re-activation re-publishes sample 1, now with the safe 0 V
    assert wait_for(lambda: harness.n() >= 3, 3.0)
    _, stamp, pos, _ = harness.measurements()[2]
    assert stamp == T_NS and pos[VALVE] == 0.0
    assert pos[:VALVE] == harness.measurements()[1][2][:VALVE]
    t = time.monotonic()
    _, _, v = harness.diag(t, lambda lvl, msg, v: v["lifecycle_state"] == "active")
    assert int(v["ignored_inactive_commands"]) >= 10 and v["applied_commands"] == "1"


# ----------------------------------------------------------------------------- (2) realtime rate
def test_realtime_rate_about_1kHz_and_clean_sigterm(start_driver, harness, cfg):
    drv = start_driver(mode="realtime", command_timeout_s=0.05)
    bring_up(harness, activate=False)
    harness.answer = lambda stamp, pos: 1.0
    assert harness.transition(ACTIVATE)
    time.sleep(0.5)
    n0, t0 = harness.n(), time.monotonic()
    time.sleep(2.0)
    n1, t1 = harness.n(), time.monotonic()
    rate = (n1 - n0) / (t1 - t0)
    stamps = [m[1] for m in harness.measurements()]
    periods = [b - a for a, b in zip(stamps, stamps[1:])]
    _, _, v = harness.diag(time.monotonic(), timeout=2.5)
    print(f"\nrealtime: {rate:.0f} measurements/s received; stamp period mean "
          f"{sum(periods) / len(periods) * 1e-6:.4f} ms, max {max(periods) * 1e-6:.2f} ms; "
          f"driver: period mean {v['loop_period_mean_s']} s std {v['loop_period_std_s']} "
          f"max {v['loop_period_max_s']}, deadline misses {v['deadline_misses']}, overruns {v['overruns']}, "
          f"late {v['late_commands']} / applied {v['applied_commands']}, watchdog trips {v['watchdog_trips']}, "
          f"command latency mean {v['command_latency_mean_s']} max {v['command_latency_max_s']} s, "
          f"timing {v['timing']}")
    # no wall-clock bound on the rate (a loaded machine delays ticks; lepex bench measures it): ticks on
    # absolute deadlines are never faster than 1 kHz on average, and late deadlines are skipped, not crowded
    assert sum(periods) / len(periods) >= 0.999e6
    assert harness.measurements()[0][2][VALVE] == SimDriver(cfg, get_scenario("paper")).hold_V, "rest voltage first"
    assert all(p > 0 for p in periods), "stamps must increase"
    assert float(v["loop_period_mean_s"]) >= 0.000999
    assert "clock_nanosleep" in v["timing"]
    assert any(m[2][VALVE] == 1.0 for m in harness.measurements()), "the answered voltage is applied"
    assert not harness.clock, "/clock is published in lockstep only"

    assert drv.stop(signal.SIGTERM) == 0
    assert "shutting down: valve 0 V" in drv.log()


# ----------------------------------------------------------------------------- (3) lockstep
def test_lockstep_one_sample_per_command_equals_offline_simdriver(start_driver, harness, cfg):
    n = 200                                 # duration_s = n T: samples 0..n, then nothing more
    start_driver(mode="lockstep", duration_s=n * 1e-3, valve_limit_V=5.0, lockstep_resend_s=0.0)
    harness.record_truth()
    bring_up(harness, activate=False)
    commands = [7.0 * math.sin(k / 15.0) for k in range(n)]     # exceeds the 5 V limit at the crests
    harness.answer = lambda stamp, pos: commands[stamp // T_NS] if stamp // T_NS < n else None
    t0 = time.monotonic()
    assert harness.transition(ACTIVATE)
    assert wait_for(lambda: harness.n() >= n + 1, 15.0, step=0.001), harness.n()
    print(f"\nlockstep: {n + 1} samples in {time.monotonic() - t0:.3f} s (incl. the activate call)")
    time.sleep(0.3)
    harness.send(1.0, n * T_NS)             # past the duration: ignored
    time.sleep(0.2)
    got = harness.measurements()
    assert [m[1] for m in got] == [k * T_NS for k in range(n + 1)], "one sample per command, stamped k T"
    assert harness.clock == [k * T_NS for k in range(n + 1)], "/clock carries each sample's k T"
    assert [t[0] for t in harness.truth] == [k * T_NS for k in range(n + 1)]
    expected = replay(cfg, commands, 5.0)
    for k, ((_, _, pos, vel), (epos, evel, etruth)) in enumerate(zip(got, expected)):
        assert pos == epos and vel[:2] == evel, f"sample {k} differs from the offline SimDriver"
        assert harness.truth[k][1] == etruth
    assert max(abs(m[2][VALVE]) for m in got) == 5.0
    _, _, v = harness.diag(time.monotonic(), timeout=2.5)
    assert v["finished"] == "true" and v["sample"] == str(n) and int(v["clamped_commands"]) > 0


# ----------------------------------------------------------------------------- (4) watchdog
def test_watchdog_holds_then_ramps_to_safe_when_commands_stop(start_driver, harness):
    """A silent controller: the last voltage held, then a linear ramp to 0 V, then 0 V until commands
    resume (core.watchdog.StallPolicy). Judged on the driver's ticks, not on wall-clock bounds: the
    number of ticks in the hold and the ramp can only be fewer than hold/T + 1 and ramp/T + 1 (a
    stalled tick is skipped, never added)."""
    hold, ramp = 0.005, 0.010
    drv = start_driver(mode="realtime", command_timeout_s=hold, safe_ramp_s=ramp)
    bring_up(harness, activate=False)
    harness.answer = lambda stamp, pos: 2.0
    assert harness.transition(ACTIVATE)
    assert wait_for(lambda: harness.count(2.0) > 200, 5.0)
    harness.answer = None                   # the controller goes silent
    time.sleep(0.05)
    last = harness.answered[-1]
    t_stop = time.monotonic()
    time.sleep(0.3)
    after = [m[2][VALVE] for m in harness.measurements() if m[1] > last]
    n_held = next(i for i, u in enumerate(after) if u != 2.0)
    n_zero = next(i for i, u in enumerate(after) if u == 0.0)
    ramp_part = after[n_held:n_zero]
    _, msg, v = harness.diag(t_stop, lambda lvl, msg, v: v["watchdog"] == "tripped")
    print(f"\nwatchdog: {n_held} ticks held, {len(ramp_part)} ramping, then 0 V; driver: reaction "
          f"{float(v['watchdog_last_reaction_s']) * 1e3:.2f} ms after the last command's arrival, "
          f"{v['watchdog_trips']} trips in the run")
    assert 1 <= n_held <= round(hold / 1e-3) + 2, "the last command is held until the timeout"
    assert len(ramp_part) <= round(ramp / 1e-3) + 1
    assert all(0.0 < b < a < 2.0 for a, b in zip(ramp_part, ramp_part[1:])), "a monotone ramp towards 0 V"
    assert len(after) - n_zero > 20 and all(u == 0.0 for u in after[n_zero:]), "0 V until commands resume"
    assert "watchdog tripped" in msg and int(v["watchdog_trips"]) >= 1
    assert v["watchdog_state"] == "safe" and float(v["watchdog_time_to_safe_s"]) == hold + ramp
    # logged once per diagnostics period at most (from the executor thread, never from the tick)
    assert 1 <= drv.log().count("command watchdog tripped") <= int(v["watchdog_trips"])

    harness.answer = lambda stamp, pos: 2.0  # commands resume -> the valve follows again
    n = harness.count(2.0)
    assert wait_for(lambda: harness.count(2.0) > n, 3.0)


# ----------------------------------------------------------------------------- (5) e-stop
def test_estop_latches_until_reset(start_driver, harness):
    start_driver(mode="realtime", command_timeout_s=0.05)
    bring_up(harness, activate=False)
    harness.answer = lambda stamp, pos: 2.0
    assert harness.transition(ACTIVATE)
    assert wait_for(lambda: harness.count(2.0) > 0, 5.0)

    r = harness.trigger(harness.estop)
    t_latched = time.time_ns()
    assert r.success and "latched" in r.message
    time.sleep(0.3)
    latched = [m for m in harness.measurements() if m[1] > t_latched]
    # judged on what the driver sampled, however many samples this (normal-priority) test process took in
    assert len(latched) > 10 and all(m[2][VALVE] == 0.0 for m in latched), "commands ignored while latched"
    lvl, msg, v = harness.diag(time.monotonic(), timeout=2.5)
    assert v["estop"] == "latched" and lvl == 2 and "e-stop" in msg

    assert harness.transition(DEACTIVATE) and harness.transition(ACTIVATE)   # the latch survives transitions
    time.sleep(0.2)
    assert all(m[2][VALVE] == 0.0 for m in harness.measurements() if m[1] > t_latched)

    harness.answer = None                   # a fault (watchdog tripped) refuses the reset
    time.sleep(0.2)
    r = harness.trigger(harness.reset)
    assert not r.success and "watchdog" in r.message
    harness.answer = lambda stamp, pos: 2.0
    time.sleep(0.2)
    assert all(m[2][VALVE] == 0.0 for m in harness.measurements() if m[1] > t_latched), "no self-reset"
    n = harness.count(2.0)
    for _ in range(20):                     # a scheduling hiccup may trip the 50 ms watchdog just now
        r = harness.trigger(harness.reset)
        if r.success or "watchdog" not in r.message:
            break
        time.sleep(0.1)
    assert r.success and "cleared" in r.message
    assert wait_for(lambda: harness.count(2.0) > n, 3.0)
    _, _, v = harness.diag(time.monotonic(), timeout=2.5)
    assert v["estop"] == "clear"


# ----------------------------------------------------------------------------- (6) bad commands
def test_nan_and_malformed_commands_rejected_and_counted(start_driver, harness):
    """Lockstep: a rejected command does not advance the sim (the unanswered sample is re-sent)."""
    start_driver(mode="lockstep", lockstep_resend_s=0.25)
    bring_up(harness)
    assert wait_for(lambda: harness.n() == 1, 3.0)
    for bad in ((math.nan, ("valve",)), (1.0, ("spool",)), (math.inf, ("valve",))):
        harness.send(bad[0], 0, names=bad[1])
        time.sleep(0.1)                     # the command topic keeps only the newest message
    time.sleep(0.2)
    resent = harness.measurements()
    assert len(resent) >= 2 and {m[1] for m in resent} == {0}, "no advance; sample 0 re-sent with its stamp"
    assert all(m[2] == resent[0][2] for m in resent)
    _, _, v = harness.diag(time.monotonic(), timeout=2.5)
    assert v["rejected_commands"] == "3" and "not finite" in v["last_reject_reason"]
    assert int(v["lockstep_resends"]) >= 1
    n = harness.n()
    harness.send(1.5, 0)
    assert wait_for(lambda: harness.n() > n, 3.0)
    _, stamp, pos, _ = harness.measurements()[n]
    assert stamp == T_NS and pos[VALVE] == 1.5 and all(math.isfinite(x) for x in pos)


def test_persistent_nan_commands_hold_valve_safe(start_driver, harness):
    start_driver(mode="realtime", command_timeout_s=0.05)
    bring_up(harness, activate=False)
    harness.answer = lambda stamp, pos: 2.0
    assert harness.transition(ACTIVATE)
    assert wait_for(lambda: harness.count(2.0) > 100, 5.0)
    nan_stamps = []

    def nan_answer(stamp, pos):
        nan_stamps.append(stamp)
        return math.nan

    harness.answer = nan_answer
    time.sleep(0.3)
    first_nan = nan_stamps[0]
    after = [m for m in harness.measurements() if m[1] > first_nan]
    assert all(math.isfinite(m[2][VALVE]) for m in after)
    zero = next(m for m in after if m[2][VALVE] == 0.0)
    # REJECT_LIMIT + 1 = 4 rejected commands, well before the 50 ms watchdog
    assert (zero[1] - first_nan) * 1e-9 < 0.04
    lvl, msg, v = harness.diag(time.monotonic(), timeout=2.5)
    assert int(v["rejected_commands"]) > REJECT_LIMIT + 1 and "rejecting" in msg and lvl == 1
    harness.answer = lambda stamp, pos: 2.0
    n = harness.count(2.0)
    assert wait_for(lambda: harness.count(2.0) > n, 3.0)


# ----------------------------------------------------------------------------- lifecycle edges
def test_missing_daq_device_refused_and_invalid_transition_survived(start_driver, harness, tmp_path):
    """backend daq on a Comedi device that is not there: configure fails naming the device, nothing driven."""
    daq = yaml_load((REPO / "config" / "rig_daq.yaml").read_text())
    daq["device"]["filename"] = "/dev/comedi_lepex_missing"
    daq_file = tmp_path / "rig_daq_missing.yaml"
    daq_file.write_text(yaml.safe_dump(daq))
    drv = start_driver(backend="daq", device="comedi", daq_config=str(daq_file))
    assert not harness.transition(CONFIGURE)
    assert harness.state() == "unconfigured"
    log = drv.log()
    assert "configure refused: device: comedi:/dev/comedi_lepex_missing" in log, log
    # either the library is missing (a machine without libcomedi0) or the device file is
    assert ("comedilib library missing" in log) or ("cannot open /dev/comedi_lepex_missing" in log), log
    assert "nothing was written to the device" in log
    assert not harness.transition(ACTIVATE)          # not a transition of 'unconfigured'
    assert harness.state() == "unconfigured", "the node survives an invalid transition request"
    assert drv.stop(signal.SIGINT) == 0
    auto = start_driver(backend="daq", device="emulated", emulator_socket=str(tmp_path / "none.sock"),
                        autostart=True)     # `lepex run` must see the failure
    assert auto.proc.wait(timeout=15.0) == 1
    assert "cannot connect" in auto.log() and "is the rig emulator running" in auto.log()
    assert "autostart: configure failed" in auto.log()


def test_realtime_priority_affinity_and_memory_lock_reported(start_driver, harness):
    """What the sampling thread asked for and got (or was refused) is in diagnostics ``timing``:
    a CPU that does not exist is refused by the kernel, priority and mlockall depend on the limits."""
    start_driver(mode="realtime", autostart=True, duration_s=0.3, command_timeout_s=0.05,
                 sampling_priority=80, sampling_cpu=4095, lock_memory=True)
    lvl, msg, v = harness.diag(0.0, lambda lvl, msg, v: v["finished"] == "true", timeout=10.0)
    timing = v["timing"]
    assert timing.startswith("clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME), sampling thread ")
    assert "SCHED_FIFO 80" in timing                       # granted, or 'SCHED_FIFO 80 refused: ...'
    assert "any CPU (affinity 4095 refused: " in timing
    assert ("memory locked" in timing) or ("mlockall refused" in timing)


def test_force_limit_latches_a_safe_stop(start_driver, harness):
    """Open loop at 5 V the force runs past force_limit_N: latched safe stop named in diagnostics,
    0 V from the next sample on; ~/reset_estop clears it once the force is back inside (refused while
    still beyond: ``_faults``), and the next violation latches again."""
    start_driver(mode="lockstep", lockstep_resend_s=0.0, force_limit_N=800.0)
    bring_up(harness, activate=False)
    harness.answer = lambda stamp, pos: 5.0
    assert harness.transition(ACTIVATE)
    lvl, msg, v = harness.diag(0.0, lambda lvl, msg, v: v["limit_fault"] != "none", timeout=15.0)
    assert lvl == 2 and "force beyond limit" in msg and "force_limit_N 800" in v["limit_fault"]
    k = int(v["limit_fault"].split("limit at sample ")[1].split(":")[0])
    got = {m[1] // T_NS: m[2] for m in harness.measurements()}
    assert abs(got[k][2]) > 800.0 and all(abs(got[j][2]) <= 800.0 for j in range(k))
    assert got[k][VALVE] == 5.0 and all(got[j][VALVE] == 0.0 for j in got if j > k), "0 V from the next sample"
    assert v["estop"] == "latched"
    time.sleep(0.2)                         # at 0 V the force falls back inside the limit (n3 = 3000 1/s)
    resp = harness.trigger(harness.reset)
    assert resp.success, resp.message
    # the valve follows the 5 V commands again, and the limit latches again at a later sample
    lvl, msg, v = harness.diag(time.monotonic(), lambda lvl, msg, v: v["limit_fault"] not in ("none", ""), timeout=15.0)
    k2 = int(v["limit_fault"].split("limit at sample ")[1].split(":")[0])
    assert k2 > k and lvl == 2


def test_autostart_and_duration(start_driver, harness):
    start_driver(mode="realtime", autostart=True, duration_s=0.3, command_timeout_s=0.05)
    lvl, msg, v = harness.diag(0.0, lambda lvl, msg, v: v["finished"] == "true", timeout=10.0)
    assert v["lifecycle_state"] == "active" and v["sample"] == "300" and "duration reached" in msg
    n = harness.n()
    time.sleep(0.3)
    assert harness.n() == n <= 301, "nothing is published after the duration"


# ----------------------------------------------------------------------------- offline (no ROS)
@pytest.mark.parametrize("scenario", ["paper", "robust"])
def test_realtime_split_advance_equals_simdriver_advance(cfg, scenario):
    """The realtime tick's integrate-then-commit is SimDriver.advance, bit for bit."""
    a, b = SimDriver(cfg, get_scenario(scenario)), SimDriver(cfg, get_scenario(scenario))
    for k, u in enumerate([1.0, -3.0, 12.0, math.nan, -15.0, 0.5] * 10):
        ma, mb = vars(a.sample()).copy(), vars(b.sample()).copy()
        assert ma == mb or all(x == y or (math.isnan(x) and math.isnan(y)) for x, y in zip(ma.values(), mb.values())), k
        a.advance(u)
        b.integrate()
        b.commit(u)
    assert a.k == b.k and a.u_now_V == b.u_now_V and a.plant.x == b.plant.x


# ----------------------------------------------------------------------------- lifecycle misuse
def test_lifecycle_misuse_is_refused_cleanly(start_driver, harness):
    """Double activate, configure while active, deactivate while inactive, cleanup while active:
    each refused (success=False), the state unchanged, the node alive and still sampling."""
    drv = start_driver(mode="realtime", command_timeout_s=0.05)
    bring_up(harness, activate=False)
    assert not harness.transition(CLEANUP) or harness.state() == "unconfigured"   # inactive -> cleanup is legal
    if harness.state() == "unconfigured":
        assert harness.transition(CONFIGURE)
    assert not harness.transition(DEACTIVATE), "deactivate is not a transition of 'inactive'"
    assert harness.transition(ACTIVATE)
    for tid in (ACTIVATE, CONFIGURE, CLEANUP):
        assert not harness.transition(tid), f"transition {tid} in 'active' must be refused"
        assert harness.state() == "active"
    n = harness.n()
    assert wait_for(lambda: harness.n() > n + 50, 5.0), "still sampling after the refused transitions"
    assert drv.proc.poll() is None
    assert drv.stop(signal.SIGINT) == 0


def test_transitions_during_a_sensor_fault(start_driver, harness, tmp_path):
    """daq on the emulator: an open wire latches a sensor fault; deactivate/activate keeps it (valve
    0 V), cleanup + configure with a healthy sensor clears it."""
    sock = tmp_path / "rig.sock"
    emu = subprocess.Popen([sys.executable, "-m", "lepex_ros.app.cli", "rig-emulator", "--config", str(CONFIG),
                            "--scenario", "robust", "--socket", str(sock), "--clock", "scan",
                            "--fault", "open:pressure_B@100+50"], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    try:
        assert wait_for(sock.exists, 20.0)
        drv = start_driver(mode="lockstep", backend="daq", device="emulated", emulator_socket=str(sock),
                           scenario="robust", lockstep_resend_s=0.0)
        bring_up(harness, activate=False)
        harness.answer = lambda stamp, pos: 0.5
        assert harness.transition(ACTIVATE)
        lvl, msg, v = harness.diag(0.0, lambda lvl, msg, v: v["sensor_fault"] != "none", timeout=15.0)
        assert lvl == 2 and v["sensor_fault"].startswith("sensor fault (rail): pressure_B") and "at sample 100" in v["sensor_fault"]
        assert harness.transition(DEACTIVATE) and harness.transition(ACTIVATE)
        time.sleep(0.3)
        _, _, v = harness.diag(time.monotonic(), timeout=3.0)
        assert v["sensor_fault"] != "none", "the latch survives deactivate/activate"
        assert all(m[2][VALVE] == 0.0 for m in harness.measurements() if m[1] > 100 * T_NS)
        ok = harness.trigger(harness.reset)
        assert harness.transition(DEACTIVATE) and harness.transition(CLEANUP)
        assert harness.state() == "unconfigured"
        n05 = harness.count(0.5)
        assert harness.transition(CONFIGURE) and harness.transition(ACTIVATE)   # a new device connection
        assert wait_for(lambda: harness.count(0.5) > n05 + 20, 15.0), "the valve follows commands again"
        _, _, v = harness.diag(time.monotonic(), timeout=3.0)
        assert v["sensor_fault"] == "none" and ok is not None
        assert drv.stop(signal.SIGINT) == 0
    finally:
        emu.send_signal(signal.SIGINT)
        emu.wait(timeout=10)
