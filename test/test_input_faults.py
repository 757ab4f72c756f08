"""Topic-level: bad input on every input topic of rbf_observer, force_controller, force_reference.

The three node executables run as subprocesses (``--ros-args --params-file``, config/paper_rig.yaml,
``max_consecutive_rejects: 3``) in a ROS domain of their own (the first of 200..209 where no other
node shows up), discovery restricted to localhost; every process is stopped by PID. The
controller's estimate and reference topics are remapped to ``/fault_test/*`` so that this process
feeds it its inputs (valid or broken, message by message; the reference as one long preview
covering every stamp used here, docs/ros_interfaces.md), while the observer answers this
process's measurements and the reference node previews from their stamps on the normal topics.

Checked: every kind of bad input (layout, NaN/inf, implausible values, stamps from the past /
the future / malformed) is rejected (no output for it), counted per reason and per topic on
/diagnostics, and the valid message of the same stamp sent afterwards is answered; a lockstep
re-send is answered again; a bad reference preview is rejected and counted, the stored preview
kept (its samples are answered from it); more than ``max_consecutive_rejects`` consecutive rejects make the
controller answer with 0 V (ERROR) until a valid sample, which is answered normally; the
observer's fault flag gives 0 V at once; the parameters are validated; the reference's force and
rate limits refuse profiles at set time and clip / rate-limit at run time.
"""
from __future__ import annotations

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
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from ros_test_utils import free_domain
from lepex_ros.core.loop import Estimator, SimDriver
from lepex_ros.core.params import dump_config, load_config
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.interfaces import Preview, PreviewRing
from lepex_ros.ros import conversions as conv
from lepex_ros.ros.node_utils import (COMMAND_QOS, COMMAND_TOPIC, DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, ESTIMATE_TOPIC,
                                      LOOP_QOS, MEASUREMENT_TOPIC, REFERENCE_TOPIC)

pytestmark = pytest.mark.timeout(120)

REPO_ROOT = Path(__file__).resolve().parent.parent
CFG = load_config(REPO_ROOT / "config" / "paper_rig.yaml")
DOMAINS = [200 + (os.getpid() + i) % 10 for i in range(10)]   # the first free one is used
NODES = ("rbf_observer", "force_reference", "force_controller")
CTRL_ESTIMATE, CTRL_REFERENCE = "/fault_test/estimate", "/fault_test/reference"
T_NS = 1_000_000
SILENCE_S = 0.15         # how long "no answer" is watched (the counters check it again at the end)
TIMEOUT_S = 3.0
PS, A1 = CFG.plant.supply_pressure_Pa, CFG.plant.area_A_m2
ERROR_LEVEL, WARN_LEVEL = 2, 1
LONG_PREVIEW = 4000      # points of the preview this process gives the controller: 4 s of stamps


class Rig:
    def __init__(self, tmp: Path, params_file: Path, env: dict):
        bindir = Path(sys.executable).parent
        self.procs, self.logs = {}, {}
        remap = {"force_controller": ["-r", f"{ESTIMATE_TOPIC}:={CTRL_ESTIMATE}",
                                      "-r", f"{REFERENCE_TOPIC}:={CTRL_REFERENCE}"]}
        for name in NODES:
            self.logs[name] = tmp / f"{name}.log"
            with open(self.logs[name], "w") as log:
                self.procs[name] = subprocess.Popen(
                    [str(bindir / name), "--ros-args", "--params-file", str(params_file), *remap.get(name, [])],
                    env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = node = Node("lepex_input_fault_test", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(node)
        self.commands: dict[int, float] = {}
        self.command_log: list[tuple[int, float]] = []
        self.estimates: dict[int, tuple] = {}
        self.previews: list[Preview] = []     # the reference node's, in arrival order
        self.diagnostics: list = []
        self.meas_pub = node.create_publisher(JointState, MEASUREMENT_TOPIC, LOOP_QOS)
        self.est_pub = node.create_publisher(JointState, CTRL_ESTIMATE, LOOP_QOS)
        self.ref_pub = node.create_publisher(JointTrajectory, CTRL_REFERENCE, LOOP_QOS)
        self.subs = [
            node.create_subscription(JointState, COMMAND_TOPIC, self._on_command, COMMAND_QOS),
            node.create_subscription(JointState, ESTIMATE_TOPIC, self._on_estimate, LOOP_QOS),
            node.create_subscription(JointTrajectory, REFERENCE_TOPIC, self._on_reference, LOOP_QOS, raw=True),
            node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self.diagnostics.append, DIAGNOSTICS_QOS),
        ]
        self.set_clients = {n: node.create_client(SetParameters, f"/{n}/set_parameters") for n in NODES}
        self.get_clients = {n: node.create_client(GetParameters, f"/{n}/get_parameters") for n in NODES}
        # valid content: the paper rig at rest, the observer's answer to it, a small reference
        sc = get_scenario("paper")
        self.meas = SimDriver(CFG, sc).sample()
        self.est = Estimator(sc.model_params(CFG.plant), CFG, sc.initial_force_N).update(self.meas)
        self.ref = (10.0, 0.0, 0.0)
        self.k = 0
        self.long_preview = conv.new_preview_encoder(LONG_PREVIEW, T_NS)

    def _on_command(self, msg):
        ns = conv.stamp_to_ns(msg.header.stamp)
        self.commands[ns] = msg.position[0]
        self.command_log.append((ns, msg.position[0]))

    def _on_estimate(self, msg):
        self.estimates[conv.stamp_to_ns(msg.header.stamp)] = tuple(msg.position)

    def _on_reference(self, data):
        self.previews.append(conv.parse_preview(data, Preview(), T_NS))

    def covered(self, ns: int) -> bool:
        """A preview of the reference node covers stamp ``ns``."""
        return any(p.start_ns <= ns <= p.end_ns for p in self.previews)

    def reference(self, ns: int):
        """The reference node's reference at ``ns`` by the controller's rule (None: not covered)."""
        ring = PreviewRing(size=max(len(self.previews), 1))
        for p in self.previews:
            ring.spare().copy_from(p)
            ring.commit()
        status, ref = ring.sample(ns)
        return ref if status == ring.COVERED else None

    def log_tails(self) -> str:
        return "\n".join(f"--- {n} (rc={p.poll()}) ---\n" + "\n".join(self.logs[n].read_text(errors="replace")
                                                                     .splitlines()[-20:])
                         for n, p in self.procs.items())

    def spin_until(self, done, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.01)
        return True

    def spin(self, seconds: float) -> None:
        self.spin_until(lambda: False, seconds)

    def ready(self) -> bool:
        n = self.node
        return (self.meas_pub.get_subscription_count() >= 3 and self.est_pub.get_subscription_count() >= 1
                and self.ref_pub.get_subscription_count() >= 1
                and all(s.get_publisher_count() >= 1 for s in self.subs[:3])
                and n.count_subscribers(ESTIMATE_TOPIC) >= 1
                and all(c.service_is_ready() for c in (*self.set_clients.values(), *self.get_clients.values())))

    # -- messages
    def meas_msg(self, ns: int) -> JointState:
        return conv.fill_measurement(conv.new_measurement_msg(), self.meas, ns)

    def est_msg(self, ns: int) -> JointState:
        return conv.fill_estimate(conv.new_estimate_msg(), self.est, ns)

    def ref_msg(self, ns: int, points: int = 20) -> JointTrajectory:
        """A valid preview starting at ``ns`` (a message object, to be broken by the mutations)."""
        return conv.fill_preview(JointTrajectory(), ns, T_NS, *([v] * points for v in self.ref))

    def ref_bytes(self, ns: int) -> bytes:
        """The long valid preview starting at ``ns``: covers every stamp this module uses after it."""
        return self.long_preview.encode(ns, *([v] * LONG_PREVIEW for v in self.ref))

    def next_stamp(self) -> int:
        self.k += 1
        return self.k * T_NS

    def send(self, ns: int, meas=True, est=True, ref=None) -> None:
        """Publish the valid message of each input given True, the given message otherwise, none for None.
        The reference: the long preview sent at start covers every stamp; ``ref`` a message to send too."""
        for value, make, pub in ((est, self.est_msg, self.est_pub), (ref, self.ref_bytes, self.ref_pub),
                                 (meas, self.meas_msg, self.meas_pub)):
            if value is None:
                continue
            pub.publish(make(ns) if value is True else value)

    def answered(self, ns: int, timeout_s: float = TIMEOUT_S) -> float:
        if not self.spin_until(lambda: ns in self.commands, timeout_s):
            pytest.fail(f"no valve command for stamp {ns}\n{self.log_tails()}")
        return self.commands[ns]

    def silent(self, ns: int) -> bool:
        self.spin(SILENCE_S)
        return ns not in self.commands

    # -- parameters and diagnostics
    def _call(self, client, request):
        future = client.call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=5.0)
        assert future.done(), f"no answer from {client.srv_name}"
        return future.result()

    def set_param(self, node: str, name: str, value):
        if isinstance(value, bool):
            pv = ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
        elif isinstance(value, int):
            pv = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
        elif isinstance(value, float):
            pv = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
        else:
            pv = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
        [result] = self._call(self.set_clients[node], SetParameters.Request(
            parameters=[ParameterMsg(name=name, value=pv)])).results
        return result

    def get_string(self, node: str, name: str) -> str:
        [value] = self._call(self.get_clients[node], GetParameters.Request(names=[name])).values
        return value.string_value

    def status(self, name: str, after_ns: int | None = None, timeout_s: float = 3.0):
        """``(level, message, values)`` of the first status of ``name`` stamped after ``after_ns`` (default: now)."""
        after_ns = time.time_ns() if after_ns is None else after_ns
        found = []

        def look():
            for array in self.diagnostics:
                if conv.stamp_to_ns(array.header.stamp) > after_ns:
                    found.extend((s.level[0], s.message, {kv.key: kv.value for kv in s.values})
                                 for s in array.status if s.name == name)
            self.diagnostics.clear()
            return bool(found)

        assert self.spin_until(look, timeout_s), f"no diagnostics from {name}"
        return found[-1]

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in self.procs.values():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("input_faults")
    # the reference as the profile from the first sample (the start blend off): these tests publish the
    # profile's own values (its limits, its switches) from the first samples on
    cfg = CFG.replace(**{"loop.start_blend_s": 0.0})
    params = {"/**": {"ros__parameters": {**dump_config(cfg), "scenario": "paper", "controller_kind": "adaptive",
                                          "reference": "sine", "max_consecutive_rejects": 3}}}
    params_file = tmp / "params.yaml"
    params_file.write_text(yaml.safe_dump(params))
    saved = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ["ROS_DOMAIN_ID"] = free_domain(DOMAINS)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "RCUTILS_COLORIZED_OUTPUT": "0"}
    r = None
    try:
        r = Rig(tmp, params_file, env)
        if not r.spin_until(lambda: r.ready() or any(p.poll() is not None for p in r.procs.values()), 40.0) \
                or not r.ready():
            pytest.fail(f"nodes not up\n{r.log_tails()}")
        r.spin(0.5)
        r.ref_pub.publish(r.ref_bytes(T_NS))      # the controller's reference for stamps T .. 4000 T
        r.spin(0.5)
        yield r
    finally:
        if r is not None:
            r.close()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# expected counts, accumulated by the tests in file order and checked in test_counters_on_diagnostics
EXPECTED = {"controller": {}, "observer": {}, "controller_topic": {}}


def _expect(who: str, key: str, n: int = 1) -> None:
    EXPECTED[who][key] = EXPECTED[who].get(key, 0) + n


# ---------------------------------------------------------------- mutations of a valid message
def _set(field: str, i: int, value):
    def mutate(msg):
        values = list(getattr(msg, field))
        values[i] = value
        setattr(msg, field, values)
        return msg
    return mutate


def _resize(field: str, n: int):
    def mutate(msg):
        setattr(msg, field, list(getattr(msg, field))[:n] if n <= len(getattr(msg, field)) else [0.0] * n)
        return msg
    return mutate


def _names(names):
    def mutate(msg):
        msg.name = list(names)
        return msg
    return mutate


def _ref_point(pos=None, vel=None, acc=None, points=1, joint="load_force"):
    def mutate(msg):
        p = msg.points[0]
        if pos is not None:
            p.positions = [pos]
        if vel is not None:
            p.velocities = [vel]
        if acc is not None:
            p.accelerations = [acc]
        msg.points = [p] * points
        msg.joint_names = [joint]
        return msg
    return mutate


BAD_INPUTS = [
    # (topic, mutation, reason)
    ("measurement", _set("position", 2, math.nan), "non_finite"),
    ("measurement", _set("position", 3, math.inf), "non_finite"),
    ("measurement", _set("velocity", 0, -math.inf), "non_finite"),
    ("measurement", _set("position", 2, 1e6), "out_of_range"),          # |F_L| > 3 A1 p_s = 5362.5 N
    ("measurement", _set("position", 3, -5e6), "out_of_range"),         # p_A < -1 MPa
    ("measurement", _set("position", 4, 3 * PS), "out_of_range"),       # p_B > 2 p_s
    ("measurement", _set("position", 0, 1.0), "out_of_range"),          # |phi| > 0.6 + 0.2 rad
    ("measurement", _set("position", 1, 0.5), "out_of_range"),          # x_c beyond the stroke
    ("measurement", _set("position", 5, 20.0), "out_of_range"),         # |u| > 10 V
    ("measurement", _set("velocity", 1, 50.0), "out_of_range"),         # |x_c'| > 5 m/s
    ("measurement", _names(["ankle", "cylinder", "load_force", "pressure_A", "pressure_B", "valves"]), "layout"),
    ("measurement", _resize("position", 5), "layout"),
    ("measurement", _resize("velocity", 0), "layout"),
    ("estimate", _set("position", 1, math.nan), "non_finite"),
    ("estimate", _set("velocity", 0, math.inf), "non_finite"),
    ("estimate", _set("position", 0, 1e5), "out_of_range"),
    ("estimate", _set("position", 1, 1.0), "out_of_range"),             # |x_v_hat| > 3 k_s u_max
    ("estimate", _resize("effort", 1), "layout"),
    ("estimate", _names(["load_force"]), "layout"),
    ("reference", _ref_point(pos=math.nan), "non_finite"),
    ("reference", _ref_point(acc=-math.inf), "non_finite"),
    ("reference", _ref_point(pos=1e5), "out_of_range"),
    ("reference", _ref_point(vel=1e9), "out_of_range"),
    ("reference", _ref_point(points=2), "layout"),
    ("reference", _ref_point(joint="ankle"), "layout"),
]


# ---------------------------------------------------------------- tests
def test_valid_samples_are_answered(rig):
    for _ in range(5):
        ns = rig.next_stamp()
        rig.send(ns)
        u = rig.answered(ns)
        assert u != 0.0 and math.isfinite(u)
        assert rig.spin_until(lambda: ns in rig.estimates and rig.covered(ns), TIMEOUT_S)


@pytest.mark.parametrize("topic,mutate,reason", BAD_INPUTS,
                         ids=[f"{t}-{r}-{i}" for i, (t, _, r) in enumerate(BAD_INPUTS)])
def test_bad_input_rejected_then_valid_one_answered(rig, topic, mutate, reason):
    ns = rig.next_stamp()
    make = {"measurement": rig.meas_msg, "estimate": rig.est_msg, "reference": rig.ref_msg}[topic]
    arg = {"measurement": "meas", "estimate": "est", "reference": "ref"}[topic]
    _expect("controller", reason)
    _expect("controller_topic", topic)
    if topic == "reference":
        # a bad preview (starting at this stamp): rejected, the stored one kept, the sample answered from it
        rig.ref_pub.publish(mutate(make(ns)))
        rig.spin(0.05)
        rig.send(ns)
        u = rig.answered(ns)
        assert u != 0.0 and math.isfinite(u)
        return
    rig.send(ns, **{arg: mutate(make(ns))})
    assert rig.silent(ns), "a command answered a sample with a bad input"
    if topic == "measurement":
        assert ns not in rig.estimates, "the observer answered a bad measurement"
        assert rig.spin_until(lambda: rig.covered(ns), TIMEOUT_S)   # the reference previews from the stamp only
        _expect("observer", reason)
    # the valid message of that input, same stamp (the other is pending): answered normally
    rig.send(ns, **{k: True if k == arg else None for k in ("meas", "est")})
    u = rig.answered(ns)
    assert u != 0.0 and math.isfinite(u)


def _stamp(ns: int) -> Time:
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def test_bad_stamps_rejected_by_all_three(rig):
    """Measurement and estimate stamps: past, jump, clock lead. A preview is not a sample: its stamp is
    held only to the clock lead (it starts at the newest sample its publisher knew, which may be
    answered already; one far ahead only covers samples from there). The reference node judges the
    measurement stamps it polls (the newest at each poll: every bad one is left alone for a poll)."""
    ns = rig.next_stamp()
    rig.send(ns)
    rig.answered(ns)
    rig.spin(SILENCE_S)                                   # the reference node has polled ns
    cases = [("stamp_past", ns - T_NS // 2),                   # older than the last answered sample
             ("stamp_future", ns + 5000 * T_NS),               # a jump of 5000 periods (bound: 100; the reference: + 2x its poll gap)
             ("stamp_future", time.time_ns() + 100 * 10**9)]   # 100 s ahead of the wall clock (bound: 1 s)
    for reason, bad in cases:
        for msg in (rig.meas_msg(0), rig.est_msg(0)):
            msg.header.stamp = _stamp(bad)
            (rig.meas_pub if len(msg.name) == 6 else rig.est_pub).publish(msg)
        rig.ref_pub.publish(rig.ref_bytes(bad))           # a valid preview with that stamp
        clock_lead = bad > time.time_ns()
        _expect("controller", reason, 3 if clock_lead else 2)
        _expect("controller_topic", "measurement")
        _expect("controller_topic", "estimate")
        if clock_lead:
            _expect("controller_topic", "reference")
        _expect("observer", reason)
        rig.spin(SILENCE_S)
        assert bad not in rig.commands and bad not in rig.estimates
        assert not any(p.start_ns == bad for p in rig.previews)
    malformed = rig.meas_msg(0)
    malformed.header.stamp = Time(sec=1, nanosec=1_500_000_000)
    rig.meas_pub.publish(malformed)
    _expect("controller", "layout")
    _expect("controller_topic", "measurement")
    _expect("observer", "layout")
    rig.spin(SILENCE_S)
    # the stream goes on: the next sample (one period after the last good one) is answered
    ns = rig.next_stamp()
    rig.send(ns)
    assert rig.answered(ns) != 0.0


def test_resent_sample_answered_again_with_the_same_command(rig):
    ns = rig.next_stamp()
    rig.send(ns)
    u = rig.answered(ns)
    assert rig.spin_until(lambda: ns in rig.estimates, TIMEOUT_S)
    n_cmd, est = len(rig.command_log), rig.estimates.pop(ns)
    rig.meas_pub.publish(rig.meas_msg(ns))          # the lockstep driver's re-send
    assert rig.spin_until(lambda: len(rig.command_log) > n_cmd and ns in rig.estimates, TIMEOUT_S)
    assert rig.command_log[-1] == (ns, u) and rig.estimates[ns] == est


def test_persistent_bad_measurements_hold_zero_volt_until_valid(rig):
    nan_meas = _set("position", 2, math.nan)
    stamps = []
    for i in range(5):
        ns = rig.next_stamp()
        stamps.append(ns)
        rig.send(ns, meas=nan_meas(rig.meas_msg(ns)))
        _expect("controller", "non_finite")
        _expect("controller_topic", "measurement")
        _expect("observer", "non_finite")
        if i < 3:                           # up to max_consecutive_rejects: not answered
            assert rig.silent(ns)
        else:                               # beyond: 0 V at once
            assert rig.answered(ns, 1.0) == 0.0
    level, message, values = rig.status("force_controller")
    assert level == ERROR_LEVEL and "0 V" in message and values["consecutive_rejects"] == "5"
    level, message, values = rig.status("rbf_observer")
    assert level == ERROR_LEVEL and "rejected in a row" in message
    ns = rig.next_stamp()
    rig.send(ns)
    u = rig.answered(ns)
    assert u != 0.0 and math.isfinite(u)
    assert not any(s in rig.estimates for s in stamps), "the observer answered a NaN measurement"
    _, _, values = rig.status("force_controller")
    assert values["consecutive_rejects"] == "0" and values["restarts_after_safe_hold"] == "1"
    assert int(values["safe_commands"]) == 2
    _, _, values = rig.status("rbf_observer")
    # the second: the four bad stamps of test_bad_stamps_rejected_by_all_three were a streak too
    assert values["restarts_after_rejects"] == "2"


def test_persistent_bad_estimates_hold_zero_volt(rig):
    far = _set("position", 0, -1e5)
    for i in range(4):
        ns = rig.next_stamp()
        rig.send(ns, est=far(rig.est_msg(ns)))
        _expect("controller", "out_of_range")
        _expect("controller_topic", "estimate")
        if i < 3:
            assert rig.silent(ns)
        else:
            assert rig.answered(ns, 1.0) == 0.0
    ns = rig.next_stamp()
    rig.send(ns)
    assert rig.answered(ns) != 0.0


def test_observer_fault_flag_gives_zero_volt_at_once(rig):
    ns = rig.next_stamp()
    rig.send(ns, est=conv.fill_estimate_invalid(conv.new_estimate_msg(), ns))
    _expect("controller", "observer_fault")
    _expect("controller_topic", "estimate")
    assert rig.answered(ns, 1.0) == 0.0
    ns = rig.next_stamp()
    rig.send(ns)
    assert rig.answered(ns) != 0.0


def test_counters_on_diagnostics(rig):
    _, _, ctl = rig.status("force_controller")
    for reason, n in EXPECTED["controller"].items():
        assert ctl[f"rejected_{reason}"] == str(n), (reason, ctl)
    for topic, n in EXPECTED["controller_topic"].items():
        assert ctl[f"rejected_{topic}"] == str(n), (topic, ctl)
    assert ctl["rejected"] == str(sum(EXPECTED["controller"].values()))
    assert ctl["last_rejection_reason"] == "observer_fault" and "observer fault" in ctl["last_rejection"]
    assert int(ctl["repeated_stamps"]) >= 1 and ctl["divergence_fault"] == "none"
    _, _, obs = rig.status("rbf_observer")
    for reason, n in EXPECTED["observer"].items():
        assert obs[f"rejected_{reason}"] == str(n), (reason, obs)
    assert obs["rejected"] == str(sum(EXPECTED["observer"].values()))
    assert int(obs["repeated_stamps"]) >= 1
    # the bad previews were rejected, the stored ones kept: no sample ran out or waited
    assert ctl["preview_runouts"] == "0" and ctl["waited_for_preview"] == "0"
    assert int(ctl["previews_received"]) == 3        # the long one, then the past and the jumped stamps
    _, _, ref = rig.status("force_reference")
    assert ref["rejected_stamp_past"] == "1" and ref["rejected_stamp_future"] == "2" and ref["rejected_layout"] == "1"


def test_fault_parameters_validated(rig):
    for node, name, bad in (("force_controller", "max_consecutive_rejects", -1),
                            ("force_controller", "max_consecutive_rejects", 2.5),
                            ("rbf_observer", "input_check.range_factor", 0.5),
                            ("force_controller", "input_check.max_clock_lead_s", 0.0),
                            ("rbf_observer", "divergence.max_innovation_N", -3.0),
                            ("force_reference", "input_check.max_stamp_jump_samples", 0)):
        result = rig.set_param(node, name, bad)
        assert not result.successful and result.reason, (node, name, bad)
    # max_consecutive_rejects 0: the first rejected input already gives 0 V
    assert rig.set_param("force_controller", "max_consecutive_rejects", 0).successful
    ns = rig.next_stamp()
    rig.send(ns, meas=_set("position", 2, math.nan)(rig.meas_msg(ns)))
    assert rig.answered(ns, 1.0) == 0.0
    # a tighter plausibility bound: range_factor 1 puts |F_L| <= A1 p_s = 1787.5 N
    assert rig.set_param("force_controller", "max_consecutive_rejects", 3).successful
    assert rig.set_param("force_controller", "input_check.range_factor", 1.0).successful
    ns = rig.next_stamp()
    rig.send(ns, meas=_set("position", 2, 2000.0)(rig.meas_msg(ns)))
    assert rig.silent(ns)
    _, _, ctl = rig.status("force_controller")
    assert "1787.5" in ctl["last_rejection"] and ctl["last_rejection_reason"] == "out_of_range"
    assert rig.set_param("force_controller", "input_check.range_factor", 3.0).successful
    rig.send(ns, meas=_set("position", 2, 2000.0)(rig.meas_msg(ns)))
    assert rig.answered(ns) != 0.0


def _poll_stamp(rig, ns: int) -> None:
    """Publish measurement ``ns`` alone and wait until the reference node has polled it."""
    rig.send(ns, est=None)
    assert rig.spin_until(lambda: rig.covered(ns), TIMEOUT_S)
    rig.spin(0.06)                         # three poll periods: it is the newest stamp the node knows


def test_reference_limits_refuse_profiles_and_clip_at_run_time(rig):
    for spec, words in (("sine:amplitude_N=2000", ("2000", "force_limit_N = 1608.75")),
                        ("step:amplitude_N=150,rise_s=0", ("rate_limit_N_s", "rise_s")),
                        ("chirp:amplitude_N=100,f1_hz=500", ("rate_limit_N_s = 200000",))):
        result = rig.set_param("force_reference", "reference", spec)
        assert not result.successful and all(w in result.reason for w in words), result.reason
    assert rig.get_string("force_reference", "reference") == "sine"
    for name, value, word in (("force_limit_N", 100.0, "200"), ("rate_limit_N_s", 1000.0, "1884.9"),
                              ("force_limit_N", -5.0, "force_limit_N"),
                              ("preview_period_s", 0.2, "below preview_horizon_s"),
                              ("preview_horizon_s", 20.0, "preview_horizon_s")):
        result = rig.set_param("force_reference", name, value)
        assert not result.successful and word in result.reason, result.reason
    # rate limit 1e4 N/s (10 N per sample), then a profile switch that jumps by 100 N: published at
    # once from the newest stamp + 2 samples, starting 10 N from the point before it
    assert rig.set_param("force_reference", "rate_limit_N_s", 1e4).successful
    ns = rig.next_stamp()
    _poll_stamp(rig, ns)
    n_before = len(rig.previews)
    assert rig.set_param("force_reference", "reference", "sine:amplitude_N=200,offset_N=100").successful
    assert rig.spin_until(lambda: len(rig.previews) > n_before, TIMEOUT_S)
    switch = rig.previews[n_before]
    assert switch.start_ns == ns + 2 * T_NS and switch.n == 101
    rig.previews = rig.previews[:n_before]
    before = rig.reference(switch.start_ns - T_NS)[0]   # what the controller has one sample earlier
    rig.previews.append(switch)
    assert switch.r[0] == pytest.approx(before + 10.0, abs=1e-9) and (switch.dr[0], switch.ddr[0]) == (1e4, 0.0)
    assert np.all(np.abs(np.diff(switch.r[:switch.n])) <= 10.0 + 1e-9)
    # a plant change lowers the derived force limit below the running profile: clipped at run time,
    # never beyond it (the force limit wins over the rate limit)
    n_before = len(rig.previews)
    assert rig.set_param("force_reference", "plant.supply_pressure_Pa", 5e5).successful
    assert rig.spin_until(lambda: len(rig.previews) > n_before, TIMEOUT_S)
    change = rig.previews[n_before]
    assert change.start_ns == switch.start_ns            # no newer stamp known: from the same sample on
    limit = 0.9 * A1 * 5e5
    published = []
    for _ in range(40):
        ns = rig.next_stamp()
        rig.send(ns, est=None)
        assert rig.spin_until(lambda: rig.covered(ns), TIMEOUT_S)
        rig.spin(0.005)
        if ns >= change.start_ns:
            published.append(rig.reference(ns)[0])
    assert max(abs(r) for r in published) <= limit + 1e-9 and limit in published
    assert all(np.max(np.abs(p.r[:p.n])) <= limit + 1e-9 for p in rig.previews[n_before:])
    level, message, values = rig.status("force_reference")
    assert int(values["rate_limited"]) >= 1 and int(values["clipped_force"]) >= 1
    assert values["force_limit_N"] == f"{limit:.6g}" and level == WARN_LEVEL
    assert int(values["change_previews"]) >= 3       # rate limit, profile, plant


def test_nodes_stop_cleanly(rig):
    for proc in rig.procs.values():
        proc.send_signal(signal.SIGINT)
    for name, proc in rig.procs.items():
        assert proc.wait(timeout=10) == 0, rig.log_tails()
        assert "Traceback" not in rig.logs[name].read_text(errors="replace"), rig.log_tails()
