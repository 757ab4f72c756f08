"""Observer and controller divergence: core-level checks (no ROS) and one topic-level run.

Core level: ``RbfObserver.divergence`` and the controllers' ``divergence`` find a non-finite
state, an innovation / residual / weight norm beyond its bound, and calling them changes nothing
(the closed loop with the checks every sample is bit-identical to ``run_closed_loop``, and the
shipped scenarios never trip the nodes' default bounds). ``reset(keep_weights=...)``.

Topic level (own ROS domain: the first of 210..219 where no other node shows up; localhost
discovery; processes stopped by PID): rbf_observer,
force_reference and force_controller as subprocesses, this process the lockstep driver. A force
jump beyond the observer's innovation bound latches the observer's fault: it flags its estimates
(all NaN), the controller answers that very sample and every later one with 0 V, both report
ERROR naming the fault; ``/rbf_observer/reset`` clears it and the loop commands again. Then a
controller weight-norm bound below the weights learnt trips the controller: 0 V from that sample
on, ERROR; ``/force_controller/reset`` (with ``keep_weights_on_reset``) clears it.
"""
from __future__ import annotations

import dataclasses
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from ros_test_utils import free_domain
from lepex_ros.core.components.reference import start_blend
from lepex_ros.core.controllers import AdaptiveBackstepping, ControlInput, PidFeedforward
from lepex_ros.core.loop import Estimator, ForceLoop, SimDriver
from lepex_ros.core.observer import RbfObserver
from lepex_ros.core.params import dump_config, load_config
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.core.sim import run_closed_loop
from lepex_ros.ros.conversions import fill_measurement, new_measurement_msg, stamp_to_ns

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG = REPO_ROOT / "config" / "paper_rig.yaml"
CFG = load_config(CONFIG)
OBSERVER_BOUNDS = (2000.0, 1e8, 1000.0)    # the rbf_observer defaults: innovation, residual, weight norm
CONTROLLER_BOUND = 1000.0


# ================================================================= core level
def _loop(scenario: str, kind: str, n: int, check: bool):
    sc = get_scenario(scenario)
    model = sc.model_params(CFG.plant)
    driver, est, loop = SimDriver(CFG, sc), Estimator(model, CFG, sc.initial_force_N), ForceLoop(kind, model, CFG)
    ref = sc.reference
    us, faults = [], set()
    for k in range(n):
        m = driver.sample()
        if k == 0:      # the bumpless start, as ClosedLoop delivers the reference
            ref = start_blend(sc.reference, m.force_N, CFG.loop)
        e = est.update(m)
        if check:
            faults.add(est.observer.divergence(*OBSERVER_BOUNDS))
        u = loop.compute(m, e, ref.sample(m.time_s))
        if check:
            faults.add(loop.ctrl.divergence(CONTROLLER_BOUND))
        us.append(u)
        if k < n - 1:
            driver.advance(u)
    return us, faults


@pytest.mark.parametrize("scenario,kind", [("paper", "adaptive"), ("robust", "adaptive"), ("robust", "pid"),
                                           ("paper", "literal")])
def test_checks_change_nothing_and_shipped_scenarios_never_trip(scenario, kind):
    n = 1500
    checked, faults = _loop(scenario, kind, n, check=True)
    assert faults == {""}, faults
    plain, _ = _loop(scenario, kind, n, check=False)
    assert checked == plain                     # bit for bit
    if scenario == "paper" and kind == "adaptive":
        offline = run_closed_loop(CFG, get_scenario("paper"), "adaptive", duration_s=(n - 1) * 1e-3)
        assert checked == offline.trace["u_cmd_V"].tolist()


def _observer() -> RbfObserver:
    obs = RbfObserver(CFG.plant, CFG.observer, CFG.loop.sample_period_s)
    obs.reset(force_N=0.0, spool_A=-1.3e-3)
    obs.update(0.0, -0.84, 0.0, 0.0)
    return obs


def test_observer_divergence_names_the_fault():
    obs = _observer()
    assert obs.divergence(*OBSERVER_BOUNDS) == ""
    for name in ("force_N", "spool_A", "disturbance_N_s", "disturbance_rate_N_s2"):
        o = _observer()
        setattr(o, name, math.nan)
        assert "not finite" in o.divergence(*OBSERVER_BOUNDS), name
    o = _observer()
    o.W[0, 3] = math.inf
    assert "weights is not finite" in o.divergence(*OBSERVER_BOUNDS)
    o = _observer()
    o.W *= 2000.0
    assert o.divergence(*OBSERVER_BOUNDS).startswith("observer weight norm")
    o = _observer()
    o.update(3000.0, -0.84, 0.0, 0.0)          # measured force 3000 N off the prediction
    assert o.divergence(*OBSERVER_BOUNDS).startswith("innovation |")
    assert "2000 N" in o.divergence(*OBSERVER_BOUNDS)
    assert o.divergence(max_innovation_N=1e9, max_residual_N_s=1.0, max_weight_norm=1e9).startswith("force residual")
    assert obs.divergence() == ""              # no bounds: finiteness only


def _adaptive() -> tuple[AdaptiveBackstepping, ControlInput]:
    ctrl = AdaptiveBackstepping(CFG.plant, CFG.controller, CFG.loop.sample_period_s)
    inp = ControlInput(force_N=10.0, force_hat_N=10.0, spool_hat_A=-1.3e-3, ref_N=20.0, u_applied_V=-0.84)
    ctrl.compute(inp)
    return ctrl, inp


def test_controller_divergence_names_the_fault():
    ctrl, inp = _adaptive()
    assert ctrl.divergence(CONTROLLER_BOUND) == "" and ctrl.nn.weight_norm() > 0.0
    assert ctrl.divergence(1e-12).startswith("controller NN weight norm")
    inp.force_hat_N = math.nan                  # a NaN slipping into the law
    assert ctrl.compute(inp) == 0.0             # saturate: the valve's safe state
    assert "not finite" in ctrl.divergence(CONTROLLER_BOUND)
    ctrl, _ = _adaptive()
    ctrl.nn.W[5] = math.nan
    assert ctrl.divergence(CONTROLLER_BOUND) == "controller state nn_weights is not finite (nan)"
    pid = PidFeedforward(CFG.plant, CFG.pid, CFG.loop.sample_period_s)
    pid.compute(ControlInput(ref_N=5.0))
    assert pid.divergence() == ""
    pid.integral_V = math.inf
    assert pid.divergence() == "controller state integral_V is not finite (inf)"


def test_controller_reset_with_and_without_weights():
    cp = dataclasses.replace(CFG.controller, weight_init_max=0.2)
    ctrl = AdaptiveBackstepping(CFG.plant, cp, CFG.loop.sample_period_s)
    w0 = ctrl.nn.W.copy()
    assert w0.any()
    for _ in range(5):
        ctrl.compute(ControlInput(force_N=10.0, force_hat_N=10.0, spool_hat_A=-1.3e-3, ref_N=30.0, u_applied_V=-0.84))
    learnt = ctrl.nn.W.copy()
    assert not np.array_equal(learnt, w0)
    ctrl.reset(keep_weights=True)
    assert np.array_equal(ctrl.nn.W, learnt) and ctrl._xi is None and ctrl.z1_N == 0.0
    ctrl.reset()
    assert np.array_equal(ctrl.nn.W, w0)        # the seeded W0 again


# ================================================================= topic level
DOMAINS = [210 + (os.getpid() + i) % 10 for i in range(10)]   # the first free one is used
NODES = ("rbf_observer", "force_reference", "force_controller")
SAMPLE_TIMEOUT_S = 3.0
pytest_timeout = pytest.mark.timeout(150)


class Driver:
    """This process: the lockstep driver (SimDriver), and a client of the nodes' services."""

    def __init__(self, tmp: Path, params_file: Path, env: dict):
        bindir = Path(sys.executable).parent
        self.procs, self.logs = {}, {}
        for name in NODES:
            self.logs[name] = tmp / f"{name}.log"
            with open(self.logs[name], "w") as log:
                self.procs[name] = subprocess.Popen(
                    [str(bindir / name), "--ros-args", "--params-file", str(params_file)],
                    env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = node = Node("lepex_divergence_test", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(node)
        from lepex_ros.ros.node_utils import (COMMAND_QOS, COMMAND_TOPIC, DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC,
                                              ESTIMATE_TOPIC, LOOP_QOS, MEASUREMENT_TOPIC)
        self.commands, self.estimates, self.diagnostics = {}, {}, []
        self.pub = node.create_publisher(JointState, MEASUREMENT_TOPIC, LOOP_QOS)
        self.subs = [
            node.create_subscription(JointState, COMMAND_TOPIC,
                                     lambda m: self.commands.__setitem__(stamp_to_ns(m.header.stamp), m.position[0]),
                                     COMMAND_QOS),
            node.create_subscription(JointState, ESTIMATE_TOPIC,
                                     lambda m: self.estimates.__setitem__(stamp_to_ns(m.header.stamp),
                                                                          tuple(m.position)), LOOP_QOS),
            node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self.diagnostics.append, DIAGNOSTICS_QOS),
        ]
        self.set_clients = {n: node.create_client(SetParameters, f"/{n}/set_parameters") for n in NODES}
        self.reset_clients = {n: node.create_client(Trigger, f"/{n}/reset")
                              for n in ("rbf_observer", "force_controller")}
        self.sim = SimDriver(CFG, get_scenario("paper"))
        self.msg = new_measurement_msg()
        self.k = 0

    def log_tails(self) -> str:
        return "\n".join(f"--- {n} (rc={p.poll()}) ---\n" + "\n".join(self.logs[n].read_text(errors="replace")
                                                                     .splitlines()[-20:])
                         for n, p in self.procs.items())

    def spin_until(self, done, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.02)
        return True

    def ready(self) -> bool:
        return (self.pub.get_subscription_count() >= 3 and self.subs[0].get_publisher_count() >= 1
                and self.subs[1].get_publisher_count() >= 1 and self.node.count_subscribers("/lepex/estimate") >= 2
                and self.node.count_subscribers("/lepex/reference") >= 1
                and all(c.service_is_ready() for c in (*self.set_clients.values(), *self.reset_clients.values())))

    def step(self, force_offset_N: float = 0.0) -> tuple[int, float]:
        """Publish sample k (its force offset by ``force_offset_N``), wait for its command, advance."""
        stamp = self.k * 1_000_000
        m = self.sim.sample()
        fill_measurement(self.msg, m, stamp)
        if force_offset_N:
            self.msg.position[2] = m.force_N + force_offset_N
        self.pub.publish(self.msg)
        if not self.spin_until(lambda: stamp in self.commands, SAMPLE_TIMEOUT_S):
            pytest.fail(f"no valve command for sample {self.k}\n{self.log_tails()}")
        self.sim.advance(self.commands[stamp])
        self.k += 1
        return stamp, self.commands[stamp]

    def call(self, client, request):
        future = client.call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=5.0)
        assert future.done(), f"no answer from {client.srv_name}"
        return future.result()

    def set_param(self, node: str, name: str, value):
        if isinstance(value, bool):
            pv = ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
        else:
            pv = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(value))
        [result] = self.call(self.set_clients[node], SetParameters.Request(
            parameters=[ParameterMsg(name=name, value=pv)])).results
        return result

    def status(self, name: str, after_ns: int, timeout_s: float = 3.0):
        """The first status of node ``name`` stamped after ``after_ns`` (wall clock)."""
        found = []

        def look():
            for array in self.diagnostics:
                if stamp_to_ns(array.header.stamp) > after_ns:
                    found.extend((s.level[0], s.message, {kv.key: kv.value for kv in s.values})
                                 for s in array.status if s.name == name)
            self.diagnostics.clear()
            return bool(found)

        assert self.spin_until(look, timeout_s), f"no diagnostics from {name}"
        return found[-1]

    def close(self):
        for name, proc in self.procs.items():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=10)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture(scope="module")
def driver(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("divergence")
    params = {"/**": {"ros__parameters": {
        **dump_config(CFG), "scenario": "paper", "controller_kind": "adaptive", "reference": "sine",
        "divergence": {"max_innovation_N": 60.0}}}}   # the observer's (the restart from a 0 V hold steps the valve: the
    # design valve time constant, 0.52x, leaves more than 20 N of innovation there); the controller keeps its weight bound
    params_file = tmp / "params.yaml"
    params_file.write_text(yaml.safe_dump(params))
    saved = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ["ROS_DOMAIN_ID"] = free_domain(DOMAINS)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "RCUTILS_COLORIZED_OUTPUT": "0"}
    d = None
    try:
        d = Driver(tmp, params_file, env)
        if not d.spin_until(lambda: d.ready() or any(p.poll() is not None for p in d.procs.values()), 40.0) \
                or not d.ready():
            pytest.fail(f"nodes not up\n{d.log_tails()}")
        d.spin_until(lambda: False, 0.5)      # the nodes' mutual matches
        yield d
    finally:
        if d is not None:
            d.close()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest_timeout
def test_observer_divergence_flags_estimates_controller_holds_zero_until_reset(driver):
    d = driver
    for _ in range(30):
        _, u = d.step()
        assert u != 0.0 and math.isfinite(u)
    stamp, u = d.step(force_offset_N=200.0)       # plausible (< 5362 N) but 200 N off: innovation > 60 N
    assert u == 0.0, "the controller commanded from a diverged observer"
    assert d.spin_until(lambda: stamp in d.estimates, 1.0)
    assert all(math.isnan(x) for x in d.estimates[stamp]), "the fault sample's estimate is not flagged"
    for _ in range(30):                            # latched: valid measurements, still flagged, still 0 V
        s, u = d.step()
        assert u == 0.0
    assert d.spin_until(lambda: s in d.estimates, 1.0) and math.isnan(d.estimates[s][0])

    before = time.time_ns()        # the fault is latched: every status from now on shows it
    level, message, values = d.status("rbf_observer", before)
    assert level == 2 and "diverged" in message and "innovation" in values["divergence_fault"]
    assert values["divergence_faults"] == "1" and int(values["flagged_estimates"]) >= 31
    level, message, values = d.status("force_controller", before)
    assert level == 2 and "0 V" in message
    assert int(values["rejected_observer_fault"]) >= 31 and int(values["safe_commands"]) >= 31

    reply = d.call(d.reset_clients["rbf_observer"], Trigger.Request())
    assert reply.success and "fault cleared: innovation" in reply.message and "seeded initial weights" in reply.message
    for _ in range(20):                            # re-initialised from the measurement: no innovation beyond 60 N
        s, u = d.step()
        assert u != 0.0 and math.isfinite(u)
    assert d.spin_until(lambda: s in d.estimates, 1.0) and all(math.isfinite(x) for x in d.estimates[s])
    after_reset = time.time_ns()
    level, _, values = d.status("rbf_observer", after_reset)
    assert values["divergence_fault"] == "none" and values["resets"] == "1"
    _, _, values = d.status("force_controller", after_reset)
    assert values["restarts_after_safe_hold"] == "1"


@pytest_timeout
def test_controller_divergence_latches_zero_volt_until_reset(driver):
    d = driver
    # refused bounds: an open lower bound and a negative value
    for bad in (0.0, -1.0):
        result = d.set_param("force_controller", "divergence.max_weight_norm", bad)
        assert not result.successful and "divergence.max_weight_norm" in result.reason
    s, u = d.step()
    assert u != 0.0
    result = d.set_param("force_controller", "divergence.max_weight_norm", 1e-12)   # below the weights learnt
    assert result.successful, result.reason
    s, u = d.step()
    assert u == 0.0, "the sample that tripped the bound was still commanded"
    for _ in range(5):
        s, u = d.step()
        assert u == 0.0
    before = time.time_ns()
    level, message, values = d.status("force_controller", before)
    assert level == 2 and "diverged" in message and "weight norm" in values["divergence_fault"]
    assert values["divergence_faults"] == "1"

    assert d.set_param("force_controller", "divergence.max_weight_norm", 1000.0).successful
    s, u = d.step()
    assert u == 0.0, "a latched fault cleared itself"
    assert d.set_param("force_controller", "keep_weights_on_reset", True).successful
    reply = d.call(d.reset_clients["force_controller"], Trigger.Request())
    assert reply.success and "fault cleared: controller NN weight norm" in reply.message
    assert "weights kept" in reply.message
    for _ in range(10):
        s, u = d.step()
        assert u != 0.0 and math.isfinite(u)
    _, _, values = d.status("force_controller", time.time_ns())
    assert values["divergence_fault"] == "none" and values["resets"] == "1"


def test_nodes_stop_cleanly(driver):
    for name, proc in driver.procs.items():
        proc.send_signal(signal.SIGINT)
    for name, proc in driver.procs.items():
        assert proc.wait(timeout=10) == 0, driver.log_tails()
        assert "Traceback" not in driver.logs[name].read_text(errors="replace"), driver.log_tails()
