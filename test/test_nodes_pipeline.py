"""Topic-level test of the node pipeline: rbf_observer, force_reference, force_controller.

The three nodes run as subprocesses (their installed executables, ``--ros-args --params-file``)
in a ROS domain of this test run, discovery restricted to localhost. This process plays the
``hydraulic_driver``: a :class:`SimDriver` for config/paper_rig.yaml and scenario ``paper`` is
stepped in lockstep (publish the measurement of sample k stamped k T, wait for the valve command
with that stamp, advance the plant with it), and the commands are compared with the same cores
wired in one process by :func:`lepex_ros.core.sim.run_closed_loop` (the ``lepex sim`` loop).
The reference arrives as previews (~50 Hz, 100 ms each, docs/ros_interfaces.md); the reference of
a stamp is read from them with the controller's rule (:class:`lepex_ros.interfaces.PreviewRing`).

Module-scoped: the nodes start once; :func:`lockstep` runs the whole exchange once (with a NaN
measurement and a refused parameter change on the way) and the tests check its record in
file order; the last test stops the nodes.
"""
from __future__ import annotations

import math
import os
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from lepex_ros.core.loop import SimDriver
from lepex_ros.interfaces import Preview, PreviewRing
from lepex_ros.core.params import dump_config, load_config
from lepex_ros.core.references import parse_reference_spec
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.core.sim import run_closed_loop
from lepex_ros.ros.conversions import fill_measurement, new_measurement_msg, parse_command, parse_preview, stamp_to_ns
from lepex_ros.ros.node_utils import (COMMAND_QOS, COMMAND_TOPIC, DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC,
                                      ESTIMATE_TOPIC, LOOP_QOS, MEASUREMENT_TOPIC, REFERENCE_TOPIC)

pytestmark = pytest.mark.timeout(120)

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG = REPO_ROOT / "config" / "paper_rig.yaml"
DOMAIN_ID = str(70 + os.getpid() % 20)
NODES = ("rbf_observer", "force_reference", "force_controller")
N_SAMPLES = 300              # 0.3 s of the paper scenario
BAD_SPEC_AT = 100            # sample before which a bad reference spec is sent
NAN_AT = 150                 # sample first sent with a NaN force, then valid with the same stamp
FIRST_TIMEOUT_S = 10.0       # first command (discovery just settled)
SAMPLE_TIMEOUT_S = 2.0
SILENCE_S = 0.3              # how long "no command for the NaN measurement" is watched
TOL = 1e-9
PERIOD_NS = 1_000_000


# ---------------------------------------------------------------- harness
class Rig:
    """The nodes' subprocesses plus this process's node (driver role, observers of every topic)."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self.codes: dict[str, int] = {}
        self.commands: dict[int, float] = {}
        self.estimates: dict[int, tuple[float, float]] = {}
        self.previews: list[Preview] = []       # every preview received, in arrival order
        self.preview_rx: list[float] = []       # perf_counter at each
        self.ahead_at_command: dict[int, int] = {}   # newest preview's end - stamp, when its command arrived
        self.rx: dict[str, dict[int, float]] = {"command": {}, "estimate": {}}  # perf_counter
        self.diagnostics: list = []
        self.sent = self.sent_invalid = 0       # measurements published (of them with a NaN)

    # -- processes
    def start(self, params_file: Path, env: dict) -> None:
        bindir = Path(sys.executable).parent
        for name in NODES:
            self.logs[name] = self.tmp / f"{name}.log"
            with open(self.logs[name], "w") as log:
                self.procs[name] = subprocess.Popen(
                    [str(bindir / name), "--ros-args", "--params-file", str(params_file)],
                    env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)

    def log_tails(self, lines: int = 30) -> str:
        out = []
        for name, path in self.logs.items():
            text = path.read_text(errors="replace").splitlines()[-lines:] if path.exists() else []
            out.append(f"--- {name} (rc={self.procs[name].poll()}) ---\n" + "\n".join(text))
        return "\n".join(out)

    def stop(self, name: str, sig: int = signal.SIGINT) -> int:
        """Signal one node by PID, wait, SIGKILL if needed; returns (and remembers) the exit code."""
        proc = self.procs[name]
        if proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
        self.codes.setdefault(name, proc.returncode)
        return self.codes[name]

    # -- this process's node
    def open(self) -> None:
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = node = Node("lepex_test_driver", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(node)
        self.measurement_pub = node.create_publisher(JointState, MEASUREMENT_TOPIC, LOOP_QOS)
        self.subs = [
            node.create_subscription(JointState, COMMAND_TOPIC, self._on_command, COMMAND_QOS),
            node.create_subscription(JointState, ESTIMATE_TOPIC, self._on_estimate, LOOP_QOS),
            node.create_subscription(JointTrajectory, REFERENCE_TOPIC, self._on_reference, LOOP_QOS, raw=True),
            node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self.diagnostics.append, DIAGNOSTICS_QOS),
        ]
        self.set_clients = {n: node.create_client(SetParameters, f"/{n}/set_parameters") for n in NODES}
        self.get_clients = {n: node.create_client(GetParameters, f"/{n}/get_parameters") for n in NODES}

    def close(self) -> None:
        if getattr(self, "context", None) is None:
            return
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self.context = None

    def publish(self, msg: JointState, valid: bool = True) -> float:
        """Publish a measurement; returns perf_counter just before."""
        self.sent += 1
        self.sent_invalid += not valid
        t = time.perf_counter()
        self.measurement_pub.publish(msg)
        return t

    def _on_command(self, msg: JointState) -> None:
        ns = stamp_to_ns(msg.header.stamp)
        self.rx["command"][ns] = time.perf_counter()
        self.commands[ns] = parse_command(msg)
        if self.previews:
            self.ahead_at_command.setdefault(ns, self.previews[-1].end_ns - ns)

    def _on_estimate(self, msg: JointState) -> None:
        ns = stamp_to_ns(msg.header.stamp)
        self.rx["estimate"][ns] = time.perf_counter()
        self.estimates[ns] = (msg.position[0], msg.position[1])

    def _on_reference(self, data: bytes) -> None:
        self.preview_rx.append(time.perf_counter())
        self.previews.append(parse_preview(data, Preview(), PERIOD_NS))

    def reference(self, ns: int) -> tuple[float, float, float] | None:
        """The reference at stamp ``ns`` by the controller's rule over every preview received."""
        ring = PreviewRing(size=len(self.previews) or 1)
        for p in self.previews:
            ring.spare().copy_from(p)
            ring.commit()
        status, ref = ring.sample(ns)
        return ref if status == ring.COVERED else None

    def covered(self, ns: int) -> bool:
        return any(p.start_ns <= ns <= p.end_ns for p in self.previews)

    def spin_until(self, done, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            self.executor.spin_once(timeout_sec=min(remaining, 0.05))
        return True

    def ready(self) -> bool:
        n = self.node
        return (self.measurement_pub.get_subscription_count() >= 3          # matched: all three nodes
                and self.subs[0].get_publisher_count() >= 1                 # controller -> us
                and self.subs[1].get_publisher_count() >= 1                 # observer -> us
                and self.subs[2].get_publisher_count() >= 1                 # reference -> us
                and n.count_subscribers(ESTIMATE_TOPIC) >= 2                # controller + us
                and n.count_subscribers(REFERENCE_TOPIC) >= 2
                and all(c.service_is_ready() for c in self.set_clients.values())
                and all(c.service_is_ready() for c in self.get_clients.values()))

    def _call(self, client, request):
        future = client.call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=5.0)
        assert future.done(), f"no answer from {client.srv_name}"
        return future.result()

    def set_string(self, node: str, name: str, value: str):
        value_msg = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
        request = SetParameters.Request(parameters=[ParameterMsg(name=name, value=value_msg)])
        [result] = self._call(self.set_clients[node], request).results
        return result

    def get_string(self, node: str, name: str) -> str:
        [value] = self._call(self.get_clients[node], GetParameters.Request(names=[name])).values
        return value.string_value


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("nodes_pipeline")
    params = {"/**": {"ros__parameters": {**dump_config(load_config(CONFIG)), "scenario": "paper",
                                          "controller_kind": "adaptive", "reference": "sine"}}}
    params_file = tmp / "params.yaml"
    params_file.write_text(yaml.safe_dump(params))
    ros_env = {"ROS_DOMAIN_ID": DOMAIN_ID, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    saved = {k: os.environ.get(k) for k in ros_env}
    os.environ.update(ros_env)     # for this process's rclpy.init
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "RCUTILS_COLORIZED_OUTPUT": "0"}

    r = Rig(tmp)
    try:
        r.start(params_file, env)
        r.open()
        t0 = time.monotonic()
        up = r.spin_until(lambda: r.ready() or any(p.poll() is not None for p in r.procs.values()), 30.0)
        if not (up and r.ready()):
            pytest.fail(f"nodes not up after {time.monotonic() - t0:.1f} s\n{r.log_tails()}")
        r.startup_s = time.monotonic() - t0
        # Graph and our own matches are visible; give the nodes' mutual matches (observer ->
        # controller, reference -> controller) a moment: volatile topics lose what is sent earlier.
        r.spin_until(lambda: False, 0.5)
        yield r
    finally:
        for name in r.procs:
            r.stop(name)
        r.close()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@dataclass
class Record:
    driver: SimDriver
    period_ns: int
    stamps: list[int] = field(default_factory=list)
    sent_at: dict[int, float] = field(default_factory=dict)   # stamp -> perf_counter at publication
    wall_s: float = 0.0
    bad_spec_result: object = None
    bad_spec_value_after: str = ""
    nan_commanded: bool = True
    nan_estimated: bool = True


@pytest.fixture(scope="module")
def lockstep(rig) -> Record:
    cfg = load_config(CONFIG)
    driver = SimDriver(cfg, get_scenario("paper"))
    rec = Record(driver, round(cfg.loop.sample_period_s * 1e9))
    msg = new_measurement_msg()
    wall0 = time.perf_counter()
    for k in range(N_SAMPLES):
        stamp = k * rec.period_ns
        m = driver.sample()
        if k == BAD_SPEC_AT:
            rec.bad_spec_result = rig.set_string("force_reference", "reference", "sinus:amplitude_N=100")
            rec.bad_spec_value_after = rig.get_string("force_reference", "reference")
        if k == NAN_AT:
            fill_measurement(msg, m, stamp)
            msg.position[2] = math.nan            # load_force
            rig.publish(msg, valid=False)
            rec.nan_commanded = rig.spin_until(lambda: stamp in rig.commands, SILENCE_S)
            rec.nan_estimated = stamp in rig.estimates
        fill_measurement(msg, m, stamp)
        sent = rig.publish(msg)
        if not rig.spin_until(lambda: stamp in rig.commands, FIRST_TIMEOUT_S if k == 0 else SAMPLE_TIMEOUT_S):
            pytest.fail(f"no valve command for sample {k} (stamp {stamp} ns)\n{rig.log_tails()}")
        rec.sent_at[stamp] = sent
        rec.stamps.append(stamp)
        driver.advance(rig.commands[stamp])
    rec.wall_s = time.perf_counter() - wall0
    # the driver waits for commands only: let the estimates and previews of the last samples in
    rig.spin_until(lambda: all(s in rig.estimates for s in rec.stamps) and rig.covered(rec.stamps[-1]),
                   SAMPLE_TIMEOUT_S)
    return rec


@pytest.fixture(scope="module")
def offline():
    """The same cores without ROS: ``lepex sim``'s loop for the same samples and reference."""
    cfg = load_config(CONFIG)
    duration_s = (N_SAMPLES - 1) * cfg.loop.sample_period_s
    result = run_closed_loop(cfg, get_scenario("paper"), "adaptive", duration_s=duration_s,
                             reference=parse_reference_spec("sine"))
    assert len(result.trace["u_cmd_V"]) == N_SAMPLES
    return result.trace


def _max_diff(a, b) -> float:
    return max(abs(x - y) for x, y in zip(a, b, strict=True))


# ---------------------------------------------------------------- tests
def test_lockstep_commands_match_in_process_run(rig, lockstep, offline):
    ros_u = [rig.commands[s] for s in lockstep.stamps]
    assert _max_diff(ros_u, offline["u_cmd_V"]) <= TOL
    # the rest of the exchange agrees too
    assert _max_diff([rig.estimates[s][0] for s in lockstep.stamps], offline["force_hat_N"]) <= TOL
    assert _max_diff([rig.estimates[s][1] for s in lockstep.stamps], offline["spool_hat_A"]) <= TOL
    refs = [rig.reference(s) for s in lockstep.stamps]
    assert None not in refs
    assert _max_diff([r[0] for r in refs], offline["ref_N"]) <= TOL
    # a real loop, not zeros: it follows 200 sin(3 pi t) N closely after the start
    assert max(abs(u) for u in ros_u) > 0.1
    assert _max_diff(offline["force_N"][50:], offline["ref_N"][50:]) < 5.0
    lines = [f"nodes up in {rig.startup_s:.2f} s; {N_SAMPLES} lockstep samples in {lockstep.wall_s:.3f} s "
             f"({N_SAMPLES / lockstep.wall_s:.0f} samples/s, incl. {SILENCE_S} s NaN wait and 2 service calls); "
             f"max |u_ros - u_sim| = {_max_diff(ros_u, offline['u_cmd_V']):.3g} V"]
    for topic, rx in rig.rx.items():
        dt = sorted(rx[s] - lockstep.sent_at[s] for s in lockstep.stamps)
        lines.append(f"  measurement -> {topic} received here: median {statistics.median(dt) * 1e3:.2f} ms, "
                     f"p99 {dt[int(0.99 * len(dt))] * 1e3:.2f} ms, max {dt[-1] * 1e3:.2f} ms")
    gaps = sorted(b - a for a, b in zip(rig.preview_rx, rig.preview_rx[1:]))
    ahead = sorted(rig.ahead_at_command[s] for s in lockstep.stamps if s in rig.ahead_at_command)
    lines.append(f"  previews: {len(rig.previews)} received, {rig.previews[-1].n} points, period median "
                 f"{statistics.median(gaps) * 1e3:.1f} ms, max {gaps[-1] * 1e3:.1f} ms; newest preview's end - stamp "
                 f"at each command: min {ahead[0] / 1e6:.0f} ms, median {statistics.median(ahead) / 1e6:.0f} ms")
    print("\n" + "\n".join(lines))


def test_lockstep_previews_stay_ahead_of_the_loop(rig, lockstep):
    """Polled at 50 Hz wall, the 100 ms preview stays ahead of lockstep's few hundred samples/s: every
    command was answered while a received preview still covered its sample. (How far ahead is timing:
    printed by the first test; measured 90-99 ms at ~200 samples/s, 44 ms once when the loaded machine
    stalled the reference process; the logic is that the loop never outran it.)"""
    previews = rig.previews
    assert all(p.n == 101 and p.period_ns == PERIOD_NS for p in previews)
    assert previews[0].start_ns == 0                       # the first measurement: the time base
    starts = [p.start_ns for p in previews]
    assert starts == sorted(starts)
    ahead = [rig.ahead_at_command[s] for s in lockstep.stamps if s in rig.ahead_at_command]
    assert len(ahead) >= len(lockstep.stamps) - 1
    assert min(ahead) >= 0, min(ahead)


def test_nan_measurement_rejected_and_later_one_answered(rig, lockstep):
    stamp = NAN_AT * lockstep.period_ns
    assert not lockstep.nan_commanded, "a command was published for the NaN measurement"
    assert not lockstep.nan_estimated, "the observer answered the NaN measurement"
    assert rig.covered(stamp)            # force_reference previews from the stamps alone
    # the valid measurement with the same stamp, sent afterwards, was answered (and the loop
    # stayed on the in-process trajectory: test_lockstep_commands_match_in_process_run)
    assert stamp in rig.commands and stamp in rig.estimates
    assert (NAN_AT + 1) * lockstep.period_ns in rig.commands


def test_bad_reference_spec_refused_old_profile_kept(rig, lockstep, offline):
    result = lockstep.bad_spec_result
    assert not result.successful
    for text in ("unknown reference kind 'sinus'", "sine:", "step:", "chirp:", "multisine:", "gait:",
                 "amplitude_N", "cadence_hz"):
        assert text in result.reason, (text, result.reason)
    assert lockstep.bad_spec_value_after == "sine"
    after = lockstep.stamps[BAD_SPEC_AT:]
    assert _max_diff([rig.reference(s)[0] for s in after], offline["ref_N"][BAD_SPEC_AT:]) <= TOL


def test_valid_reference_spec_switches_profile(rig, lockstep):
    """A switch is published at once, starting 2 samples after the newest stamp (N - 1): sample N
    keeps the old profile, N + 1 on have the new one, on the same time base."""
    spec = "sine:amplitude_N=100,frequency_hz=2"
    n_before = len(rig.previews)
    result = rig.set_string("force_reference", "reference", spec)
    assert result.successful, result.reason
    assert rig.get_string("force_reference", "reference") == spec
    start = (N_SAMPLES + 1) * lockstep.period_ns
    assert rig.spin_until(lambda: any(p.start_ns == start for p in rig.previews[n_before:]), SAMPLE_TIMEOUT_S), \
        [p.start_ns for p in rig.previews[n_before:]]
    assert all(p.start_ns <= start for p in rig.previews[n_before:])   # nothing newer before sample N
    driver = lockstep.driver
    for k in (N_SAMPLES, N_SAMPLES + 1, N_SAMPLES + 2):
        stamp = k * lockstep.period_ns
        rig.publish(fill_measurement(new_measurement_msg(), driver.sample(), stamp))
        assert rig.spin_until(lambda: stamp in rig.commands, SAMPLE_TIMEOUT_S)
        driver.advance(rig.commands[stamp])
        profile = "sine" if k == N_SAMPLES else spec
        expected = parse_reference_spec(profile).sample(stamp / 1e9)        # first stamp was 0
        assert max(abs(a - b) for a, b in zip(rig.reference(stamp), expected)) <= TOL, (k, profile)
    stamp = (N_SAMPLES + 1) * lockstep.period_ns
    assert abs(parse_reference_spec(spec).sample(stamp / 1e9)[0]
               - parse_reference_spec("sine").sample(stamp / 1e9)[0]) > 50.0  # really another profile


def test_diagnostics_report_counts(rig, lockstep):
    rig.diagnostics.clear()
    start_ns = time.time_ns()   # the nodes stamp their diagnostics with the system clock
    latest = {}

    def collect():
        for array in rig.diagnostics:
            if stamp_to_ns(array.header.stamp) < start_ns:
                continue   # published before this test: counts from before the last exchange
            for status in array.status:
                latest[status.name] = (status.level, status.message, {kv.key: kv.value for kv in status.values})
        rig.diagnostics.clear()
        return all(n in latest for n in NODES)

    assert rig.spin_until(collect, 3.0), f"diagnostics seen from {sorted(latest)}"
    valid, invalid = rig.sent - rig.sent_invalid, rig.sent_invalid
    _, _, obs = latest["rbf_observer"]
    assert obs["rejected"] == str(invalid) == "1" and "load_force is not finite" in obs["last_rejection"]
    assert obs["answered"] == str(valid)
    assert float(obs["compute_max_us"]) > 0.0 and math.isfinite(float(obs["observer_weight_norm"]))
    _, _, ctl = latest["force_controller"]
    assert ctl["rejected_measurement"] == ctl["rejected"] == str(invalid)
    assert ctl["rejected_estimate"] == ctl["rejected_reference"] == "0"
    assert "load_force is not finite" in ctl["last_rejection"]
    assert ctl["commands"] == str(valid)
    assert ctl["incomplete"] == "0" and ctl["controller_kind"] == "adaptive"
    assert float(ctl["compute_max_us"]) > 0.0 and math.isfinite(float(ctl["nn_weight_norm"]))
    # the reference: only sample 0 can have waited for a preview (lockstep: none ran out)
    assert ctl["preview_runouts"] == "0" and int(ctl["waited_for_preview"]) <= 1
    assert int(ctl["previews_received"]) == len(rig.previews) and ctl["preview_points"] == "101"
    assert ctl["preview_runout"] == "wait"
    _, _, ref = latest["force_reference"]
    assert ref["previews"] == str(len(rig.previews)) and int(ref["polls"]) >= int(ref["previews"])
    assert ref["rejected"] == "0" and ref["preview_points"] == "101"
    assert ref["newest_stamp_ns"] == str((N_SAMPLES + 2) * PERIOD_NS)
    assert ref["reference"].startswith(f"sine:amplitude_N={'100' if ref['switches'] == '1' else '200'}")


def test_nodes_stop_cleanly_on_sigint_and_sigterm(rig, lockstep):
    signals = {"rbf_observer": signal.SIGINT, "force_reference": signal.SIGTERM, "force_controller": signal.SIGINT}
    codes = {name: rig.stop(name, sig) for name, sig in signals.items()}
    assert codes == dict.fromkeys(signals, 0), rig.log_tails()
    for name, path in rig.logs.items():
        assert "Traceback" not in path.read_text(errors="replace"), rig.log_tails()


def test_parameter_changes_rebuild_cores_in_process(monkeypatch):
    """In-process (no topics): accepted changes rebuild the core, refused ones keep it."""
    from rclpy.parameter import Parameter

    from lepex_ros.core.controllers import PidFeedforward
    from lepex_ros.nodes.force_controller import ForceControllerNode
    from lepex_ros.nodes.rbf_observer import RbfObserverNode

    monkeypatch.setenv("ROS_DOMAIN_ID", DOMAIN_ID)
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    context = Context()
    rclpy.init(context=context)
    try:
        ctl = ForceControllerNode(context=context)
        loop = ctl.loop
        [refused] = ctl.set_parameters([Parameter("controller_kind", value="fuzzy")])
        assert not refused.successful and "adaptive, pid, literal" in refused.reason
        assert ctl.loop is loop and ctl.get_parameter("controller_kind").value == "adaptive"
        [ok] = ctl.set_parameters([Parameter("controller_kind", value="pid")])
        assert ok.successful, ok.reason
        assert isinstance(ctl.loop.ctrl, PidFeedforward) and ctl.rebuilds == 1
        [ok] = ctl.set_parameters([Parameter("controller.K2", value=30.0)])
        assert ok.successful and ctl.rebuilds == 2 and ctl.params.config.controller.K2 == 30.0

        obs = RbfObserverNode(context=context)
        estimator = obs.estimator
        [refused] = obs.set_parameters([Parameter("scenario", value="nope")])
        assert not refused.successful and "paper, robust" in refused.reason and obs.estimator is estimator
        [ok] = obs.set_parameters([Parameter("scenario", value="robust")])
        assert ok.successful and obs.scenario.name == "robust" and obs.estimator is not estimator
        robust_model = get_scenario("robust").model_params(obs.params.config.plant)
        assert obs.estimator.accel.model == robust_model
        for node in (ctl, obs):
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)

