"""Namespaces: two ankles side by side (issue 14, item 2; docs/ros_interfaces.md "Namespaces").

The name logic (interfaces, StackSpec -> argv, remaps, parameter sections, the launch file, the
bag loader) is tested on values; rcl's own rules on real nodes in this process; and at topic level
a `left` and a `right` lockstep stack run side by side in ONE domain, each started by `lepex run
--namespace`, each equal to `lepex sim`, each recorded to its own bag, its statuses named after it
on the one /diagnostics, its sim time on its own clock topic; `lepex analyze` picks each out of a
bag holding both. Every process started here is stopped by PID (StackProcesses.stop / Popen.kill).
"""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lepex_ros.core.params import load_config
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.interfaces import (CLOCK_TOPIC, COMMAND_TOPIC, DIAGNOSTICS_TOPIC, LOOP_TOPIC_TYPES,
                                  MEASUREMENT_TOPIC, RECORDED_TOPICS, contract_topic, namespace_of,
                                  namespace_remaps, normalize_namespace, qualify, qualified_topics,
                                  status_prefix)
from lepex_ros.app.launch_spec import stack_spec

DURATION_S = 1.5
N_SAMPLES = 1501
BIN = Path(sys.executable).parent


def _free_domain() -> int:
    """A ROS domain no other node uses now (Fast DDS refuses ids above 232: its port would overflow)."""
    from ros_test_utils import free_domain

    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return int(free_domain([60 + (os.getpid() + i) % 40 for i in range(8)]))


# --------------------------------------------------------------------------- the name rules (ROS-free)
@pytest.mark.parametrize("given, expect", [(None, "/"), ("", "/"), ("/", "/"), ("left", "/left"), ("/left", "/left"),
                                           ("left/", "/left"), ("exo/left", "/exo/left"), ("_a1", "/_a1")])
def test_normalize_namespace(given, expect):
    assert normalize_namespace(given) == expect


@pytest.mark.parametrize("bad", ["1left", "le ft", "a//b", "//", "left-ankle", "~/x", "a/2b"])
def test_a_bad_namespace_is_refused_naming_value_and_rule(bad):
    with pytest.raises(ValueError) as e:
        normalize_namespace(bad)
    assert repr(bad) in str(e.value) and "letters, digits and '_'" in str(e.value)


def test_topic_names_in_and_out_of_namespaces():
    # the default namespace keeps today's names bit for bit
    assert qualify(MEASUREMENT_TOPIC) == "/lepex/measurement" and qualify(COMMAND_TOPIC) == "/lepex/valve_command"
    assert qualified_topics(RECORDED_TOPICS) == {
        "/lepex/measurement": "sensor_msgs/msg/JointState", "/lepex/sim_truth": "sensor_msgs/msg/JointState",
        "/lepex/estimate": "sensor_msgs/msg/JointState", "/lepex/reference": "trajectory_msgs/msg/JointTrajectory",
        "/lepex/valve_command": "sensor_msgs/msg/JointState", "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray"}
    assert qualify(MEASUREMENT_TOPIC, "left") == "/left/lepex/measurement"
    assert qualify(DIAGNOSTICS_TOPIC, "left") == "/diagnostics" and qualify(CLOCK_TOPIC, "left") == "/clock"
    assert contract_topic("/exo/left/lepex/estimate") == "lepex/estimate" and contract_topic("/lepex/x") is None
    assert [namespace_of(t) for t in ("/lepex/measurement", "/left/lepex/reference", "/a/b/lepex/estimate",
                                      "/diagnostics", "/left/other")] == ["/", "/left", "/a/b", None, None]
    assert status_prefix("/") == "" and status_prefix("left") == "left/" and status_prefix("/exo/left") == "exo/left/"
    assert namespace_remaps("/") == [] and namespace_remaps("left") == [("__ns", "/left"), ("/clock", "/left/clock")]


# --------------------------------------------------------------------------- StackSpec -> processes
def _argv_of(spec, tmp_path, monkeypatch) -> dict[str, list[str]]:
    """The command line `lepex run` starts each process with (Popen intercepted, nothing started)."""
    from lepex_ros.app import run as run_mod

    seen = {}

    class FakePopen:
        def __init__(self, cmd, **kw):
            seen[Path(cmd[0]).name] = cmd[1:]

    monkeypatch.setattr(run_mod.subprocess, "Popen", FakePopen)
    monkeypatch.setattr(run_mod, "executable_path", lambda name: Path("/bin") / name)
    run_mod.StackProcesses(spec, {}, tmp_path / "logs").start(tmp_path / "p.yaml")
    return seen


def test_the_default_namespace_starts_the_stack_as_before(cfg, tmp_path, monkeypatch):
    spec = stack_spec(cfg, scenario="paper", record_dir=tmp_path / "bag")
    assert spec.namespace == "/" and spec.ros_args() == [] and spec.remappings() == []
    argv = _argv_of(spec, tmp_path, monkeypatch)
    assert all(a == ["--ros-args", "--params-file", str(tmp_path / "p.yaml")] for a in argv.values()), argv
    doc = spec.params_document()
    assert list(doc) == ["/**", "bag_recorder", "rbf_observer", "force_reference", "force_controller",
                         "hydraulic_driver"]
    assert set(spec.expected_graph()) == {"/lepex/measurement", "/lepex/estimate", "/lepex/reference",
                                          "/lepex/valve_command"}
    assert spec.status_name("hydraulic_driver") == "hydraulic_driver"


@pytest.mark.parametrize("kw", [{}, {"composed": True}, {"in_process": True, "mode": "realtime"},
                                {"foxglove_port": 0}], ids=["plain", "composed", "in_process", "foxglove"])
def test_a_namespaced_stack_moves_every_process_its_sections_and_its_clock(cfg, tmp_path, monkeypatch, kw):
    spec = stack_spec(cfg, scenario="paper", record_dir=tmp_path / "bag", namespace="left", **kw)
    assert spec.namespace == "/left"
    argv = _argv_of(spec, tmp_path, monkeypatch)
    want = ["--ros-args", "-r", "__ns:=/left", "-r", "/clock:=/left/clock", "--params-file", str(tmp_path / "p.yaml")]
    assert set(argv) == {n.executable for n in spec.nodes} and all(a == want for a in argv.values()), argv
    assert spec.remappings() == [("/clock", "/left/clock")]
    doc = spec.params_document()
    nodes = [n.name for n in (*spec.nodes, *spec.composed) if n.parameters]
    assert list(doc) == ["/**"] + [f"/left/{n}" for n in nodes]       # rcl matches fully qualified names only
    assert doc["/left/bag_recorder"]["ros__parameters"]["topics"] == list(RECORDED_TOPICS)   # relative: resolved
    assert set(spec.expected_graph()) == {"/left/lepex/measurement", "/left/lepex/estimate", "/left/lepex/reference",
                                          "/left/lepex/valve_command"}
    assert spec.status_name("bag_recorder") == "left/bag_recorder"
    with pytest.raises(ValueError, match="namespace 'le ft'"):
        stack_spec(cfg, scenario="paper", namespace="le ft", **kw)


def test_lepex_run_refuses_a_bad_namespace_before_starting_anything(repo_root, tmp_path, capsys):
    from lepex_ros.app.cli import main

    code = main(["run", "--config", str(repo_root / "config" / "paper_rig.yaml"), "--scenario", "paper",
                 "--duration", "0.1", "--record", str(tmp_path / "bag"), "--namespace", "2left"])
    err = capsys.readouterr().err
    assert code == 2 and "lepex run: error: namespace '2left'" in err, err


@pytest.mark.parametrize("extra", [None, "0", "2"])
def test_lepex_run_extra_readers_raise_the_drivers_start_gate(repo_root, tmp_path, monkeypatch, extra):
    """`--extra-readers N`: the driver's first sample waits for N measurement readers beyond the stack's
    own (the probe of the two-ankle test below is one); the rest of the parameter file is unchanged."""
    import yaml

    import lepex_ros.app.run as run_mod
    from lepex_ros.app.cli import main

    seen = []

    def fake_run_stack(spec, params, env, logs, timeout, during=None):
        seen.append(yaml.safe_load(params.read_text()))
        raise RuntimeError("stop here")

    monkeypatch.setattr(run_mod, "run_stack", fake_run_stack)
    argv = ["run", "--config", str(repo_root / "config" / "paper_rig.yaml"), "--scenario", "paper", "--duration",
            "0.1", "--record", str(tmp_path / "bag"), "--namespace", "left"]
    assert main(argv + (["--extra-readers", extra] if extra else [])) != 0      # stopped before starting anything
    drv = seen[0]["/left/hydraulic_driver"]["ros__parameters"]
    assert drv["min_measurement_readers"] == 3 + 1 + int(extra or 0)     # observer, reference, controller, recorder

    # the same through stack_spec (what the launch file calls) in every variant, and its refusal
    cfg = load_config(repo_root / "config" / "paper_rig.yaml")
    for kw in ({}, {"composed": True}, {"in_process": True, "mode": "realtime"}, {"foxglove_port": 0}):
        plain = stack_spec(cfg, scenario="paper", record_dir=tmp_path / "b", **kw)
        more = stack_spec(cfg, scenario="paper", record_dir=tmp_path / "b", extra_readers=int(extra or 0), **kw)

        def gate(sp):
            return next(n for n in (*sp.nodes, *sp.composed) if n.name == "hydraulic_driver").parameters[
                "min_measurement_readers"]
        assert gate(more) == gate(plain) + int(extra or 0), kw
    with pytest.raises(ValueError, match=r"extra readers -1: allowed an integer in \[0, 64\]"):
        stack_spec(cfg, scenario="paper", extra_readers=-1)


@pytest.mark.parametrize("bad", ["-1", "65", "one", "1.5"])
def test_lepex_run_refuses_a_bad_extra_readers_count(repo_root, tmp_path, capsys, bad):
    from lepex_ros.app.cli import main

    with pytest.raises(SystemExit) as e:
        main(["run", "--config", str(repo_root / "config" / "paper_rig.yaml"), "--scenario", "paper",
              "--record", str(tmp_path / "bag"), "--extra-readers", bad])
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"extra readers {bad!r}: allowed an integer in [0, 64]" in err, err
    assert not (tmp_path / "bag").exists()


@pytest.fixture()
def launch_module(repo_root):
    import importlib.util

    spec = importlib.util.spec_from_file_location("ankle_launch", repo_root / "launch" / "ankle.launch.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_launch_argument_namespace_gives_launch_ros_the_namespace_and_the_clock_remap(launch_module, repo_root,
                                                                                     tmp_path, monkeypatch):
    from test_launch_spec import _fake_launch

    _fake_launch(monkeypatch)
    base = {**launch_module.ARGUMENTS, "config": str(repo_root / "config" / "paper_rig.yaml"),
            "record": str(tmp_path / "bag")}
    cfg = load_config(repo_root / "config" / "paper_rig.yaml")
    spec, params = launch_module.nodes_for({**base, "namespace": "right"})
    assert spec == stack_spec(cfg, scenario="paper", record_dir=str(tmp_path / "bag"),
                              reference=get_scenario("paper").reference, namespace="right")
    launch_module.remove_params(params)
    for ns, want in (("", {}), ("right", {"namespace": "/right", "remappings": [("/clock", "/right/clock")]})):
        actions = launch_module._launch_setup({**base, "namespace": ns})
        nodes = [a for a in actions if type(a).__name__ == "Node"]
        assert len(nodes) == 5
        for n in nodes:
            assert {k: n.kwargs[k] for k in ("namespace", "remappings") if k in n.kwargs} == want
        doc = __import__("yaml").safe_load(open(nodes[0].kwargs["parameters"][0]).read())
        assert ("/right/hydraulic_driver" if ns else "hydraulic_driver") in doc
        launch_module.remove_params(Path(nodes[0].kwargs["parameters"][0]))
    with pytest.raises(ValueError, match="namespace:='x y'"):
        launch_module.nodes_for({**base, "namespace": "x y"})
    spec, params = launch_module.nodes_for({**base, "extra_readers": "2"})     # as lepex run --extra-readers 2
    launch_module.remove_params(params)
    assert spec == stack_spec(cfg, scenario="paper", record_dir=str(tmp_path / "bag"),
                              reference=get_scenario("paper").reference, extra_readers=2)
    with pytest.raises(ValueError, match=r"extra_readers:='-1': allowed an integer in \[0, 64\]"):
        launch_module.nodes_for({**base, "extra_readers": "-1"})


# --------------------------------------------------------------------------- rcl's rules on real nodes
def test_loop_nodes_under_a_global_ns_remap_publish_and_report_in_their_namespace(cfg, tmp_path):
    """What lepex_loop / lepex_stack get from `-r __ns:=/left -r /clock:=/left/clock`: every node of the
    process in /left (publishers, the driver's private command node, the TimeSource), its own
    parameter section applied, its diagnostics named left/..."""
    import rclpy
    from rclpy.context import Context

    from lepex_ros.ros.loop_manager import build_loop_nodes

    spec = stack_spec(cfg, scenario="robust", mode="realtime", in_process=True, namespace="left")
    params = spec.write_params_file(tmp_path / "params.yaml")
    ctx = Context()
    rclpy.init(context=ctx, domain_id=_free_domain(),
               args=["lepex_loop", "--ros-args", *spec.ros_args(), "--params-file", str(params)])
    try:
        driver, manager = build_loop_nodes(context=ctx)
        try:
            nodes = (driver, *manager.nodes)
            assert sorted(n.get_fully_qualified_name() for n in nodes) == [
                "/left/force_controller", "/left/force_reference", "/left/hydraulic_driver", "/left/rbf_observer"]
            assert driver.get_parameter("scenario").value == "robust"        # from the /left/hydraulic_driver section
            assert {p.topic_name for p in manager.publishers} == {"/left/lepex/estimate", "/left/lepex/reference",
                                                                   "/left/lepex/valve_command"}
            driver.trigger_configure()                  # the lifecycle step that builds its publishers
            try:
                assert driver._pubs["measurement"].topic_name == "/left/lepex/measurement"
                assert driver._pubs["truth"].topic_name == "/left/lepex/sim_truth"
                assert driver.diagnostics.topic_name == "/diagnostics"     # the one global topic
                assert driver._peers_view.reader_node.get_namespace() == "/left"
            finally:
                driver.trigger_cleanup()               # its command node, publishers, device: released
            assert driver.resolve_topic_name(CLOCK_TOPIC) == "/left/clock"      # what TimeSource subscribes to
            assert manager.nodes[0].diagnostics._status.name == "left/rbf_observer"
            assert manager.nodes[0].diagnostics._status.hardware_id == "left/lepex"
        finally:
            manager.outbox.close()
            for n in manager.nodes:
                n.destroy_node()
            driver.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


# --------------------------------------------------------------------------- the bag loader
def _status_names(bag) -> dict[str, set[str]]:
    """Status name -> hardware_ids on /diagnostics in ``bag``."""
    from diagnostic_msgs.msg import DiagnosticArray
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message

    out: dict[str, set[str]] = {}
    for path in sorted(Path(bag).glob("*.mcap")):
        with open(path, "rb") as f:
            for _s, _c, message in make_reader(f).iter_messages(topics=[DIAGNOSTICS_TOPIC]):
                for st in deserialize_message(message.data, DiagnosticArray).status:
                    out.setdefault(st.name, set()).add(st.hardware_id)
    return out


def merge_bags(out: Path, bags) -> Path:
    """One rosbag2 folder holding every message of ``bags`` (what one recorder of both stacks writes)."""
    from rosbags.rosbag2 import Reader

    from lepex_ros.bag.writer import BagWriter

    msgs, types = [], {}
    for bag in bags:
        with Reader(bag) as reader:
            for c in reader.connections:
                types[c.topic] = c.msgtype
            msgs += [(log, c.topic, bytes(d)) for c, log, d in reader.messages()]
    msgs.sort(key=lambda m: m[0])
    with BagWriter(out, types, flush_interval_s=None) as w:
        for log, topic, data in msgs:
            w.write(topic, log, data)
    return out


def test_load_run_picks_a_namespace_and_names_them_when_it_must(tmp_path):
    from test_bagdata import ALL, run_messages, synthetic, write_bag
    from lepex_ros.analysis.bagdata import NamespaceError, load_run
    from lepex_ros.bag.writer import BagWriter

    s = synthetic(lockstep=True)
    plain = write_bag(tmp_path / "plain", run_messages(s, ALL), ALL)
    one = load_run(plain)
    with BagWriter(tmp_path / "two", {**qualified_topics(LOOP_TOPIC_TYPES, "left"),
                                      **qualified_topics(LOOP_TOPIC_TYPES, "right")}, flush_interval_s=None) as w:
        for log, topic, data in run_messages(s, ALL):
            for ns in ("left", "right"):
                w.write(qualify(contract_topic(topic), ns), log, data)
    with pytest.raises(NamespaceError) as e:
        load_run(tmp_path / "two")
    assert e.value.namespaces == ("/left", "/right") and "--namespace" in str(e.value), str(e.value)
    for ns in ("left", "/right"):
        run = load_run(tmp_path / "two", namespace=ns)
        assert run.namespace == normalize_namespace(ns) and len(run) == len(one)
        for key in ("force_meas_N", "force_hat_N", "ref_N", "u_cmd_V", "has_command"):
            np.testing.assert_array_equal(run.fields[key], one.fields[key], err_msg=key)
        full = qualify(COMMAND_TOPIC, ns)
        assert run.topic_counts[COMMAND_TOPIC] == run.topic_counts["/lepex/valve_command"] == run.topic_counts[full] \
            == one.topic_counts["/lepex/valve_command"]
    with pytest.raises(NamespaceError, match="no loop topic in namespace /middle; namespaces in the bag: /left, /right"):
        load_run(tmp_path / "two", namespace="middle")
    with pytest.raises(ValueError, match="namespace 'a b'"):
        load_run(tmp_path / "two", namespace="a b")
    assert load_run(plain, namespace="/").namespace == "/"


# --------------------------------------------------------------------------- two stacks, one domain


@pytest.fixture(scope="module")
def two_ankles(tmp_path_factory, repo_root):
    """`lepex run --namespace left` and `--namespace right`, lockstep, at the same time in one domain,
    while a probe in this process counts what each clock topic carries (each driver's first sample
    waits for the probe: `--extra-readers 1`)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from lepex_ros.app.run import ros_env, stop_process

    out = tmp_path_factory.mktemp("two_ankles")
    domain = _free_domain()
    env = ros_env(domain)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node("lepex_ns_probe", context=ctx)
    clocks = {t: [] for t in ("/clock", "/left/clock", "/right/clock")}
    for t in clocks:
        node.create_subscription(Clock, t, lambda m, t=t: clocks[t].append(m.clock.sec * 10**9 + m.clock.nanosec), 10)
    # a measurement reader per stack, which `--extra-readers 1` makes each driver's first sample wait
    # for: the probe has discovered that driver before its clock ticks (a late match saw no tick of a
    # whole 1.5 s run on a loaded machine). Best effort: a monitor must never hold a lockstep loop back.
    monitor_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
    for side in ("left", "right"):
        node.create_subscription(JointState, qualify(MEASUREMENT_TOPIC, side), lambda m: None, monitor_qos, raw=True)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    procs = {}
    try:
        for side in ("left", "right"):
            argv = [str(BIN / "lepex"), "run", "--config", str(repo_root / "config" / "paper_rig.yaml"),
                    "--scenario", "paper", "--duration", str(DURATION_S), "--mode", "lockstep", "--namespace", side,
                    "--record", str(out / side), "--json", str(out / f"{side}.json"), "--domain-id", str(domain),
                    "--extra-readers", "1"]
            log = open(out / f"{side}.log", "wb")
            procs[side] = subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
            log.close()
        deadline = time.monotonic() + 240.0        # a guard against a hang, never a pass criterion
        while any(p.poll() is None for p in procs.values()) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
    finally:
        codes = {side: stop_process(p) if p.poll() is None else p.returncode for side, p in procs.items()}
        rclpy.shutdown(context=ctx)
    logs = {side: (out / f"{side}.log").read_text(errors="replace")[-3000:] for side in procs}
    assert codes == {"left": 0, "right": 0}, (codes, logs)
    return out, clocks


@pytest.mark.timeout(300)
@pytest.mark.parametrize("side", ["left", "right"])
def test_each_ankle_equals_lepex_sim_and_is_recorded_under_its_namespace(two_ankles, repo_root, side):
    from rosbags.rosbag2 import Reader

    from lepex_ros.analysis.bagdata import load_run
    from lepex_ros.core.sim import run_closed_loop
    from test_stack import lockstep_record_problems

    out, _ = two_ankles
    run = json.loads((out / f"{side}.json").read_text())
    cfg = load_config(repo_root / "config" / "paper_rig.yaml")
    lost, differ = lockstep_record_problems(out / side, cfg, DURATION_S)
    assert not differ, f"{side}: the lockstep loop differs from lepex sim: {differ}"
    assert not lost, f"{side}: the recorder lost samples: {lost}"
    sim = run_closed_loop(cfg, get_scenario("paper"), "adaptive", duration_s=DURATION_S).metrics
    for key in ("max_abs_error_N", "rms_error_N", "max_abs_error_all_N", "observer_rms_error_FL_N"):
        assert abs(run[key] - sim[key]) <= 1e-6, (side, key, run[key], sim[key])
    assert abs(run["peak_abs_u_V"] - sim["peak_abs_u_V"]) <= 1e-9
    assert run["sample_to_command_latency_ms"]["n"] == N_SAMPLES and run["late_command_ratio"] == 0.0
    # its own bag: its namespace's loop topics only, plus the one global /diagnostics
    with Reader(out / side) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
    assert topics == qualified_topics(RECORDED_TOPICS, side), topics
    assert load_run(out / side).namespace == f"/{side}"
    # the driver the monitor of `lepex run` watched was this side's (its status, not the other's)
    assert run["driver_diagnostics"]["finished"] == "true" and int(run["driver_diagnostics"]["sample"]) == N_SAMPLES - 1
    # /diagnostics: every status of this stack named after its joint, with a hardware_id saying so too
    names = _status_names(out / side)
    mine = {n: h for n, h in names.items() if n.startswith(f"{side}/")}
    assert {f"{side}/{n}" for n in ("bag_recorder", "rbf_observer", "force_reference", "force_controller")} \
        | {f"{side}/hydraulic_driver: loop"} <= set(mine), sorted(names)
    assert all(all(h.startswith(f"{side}/") for h in hw) for hw in mine.values()), mine
    assert all(n.startswith(("left/", "right/")) for n in names), f"a status names no joint: {sorted(names)}"


def test_each_stack_ticks_its_own_clock_and_none_the_global_one(two_ankles):
    _, clocks = two_ankles
    assert clocks["/clock"] == [], "a stack published on the global /clock"
    for t in ("/left/clock", "/right/clock"):       # sim time k T, one tick per sample (the probe may miss a few)
        assert clocks[t] and max(clocks[t]) == (N_SAMPLES - 1) * 1_000_000, (t, clocks[t][-3:])


@pytest.mark.timeout(300)
def test_lepex_analyze_picks_each_ankle_from_a_bag_holding_both(two_ankles, tmp_path, capsys):
    from lepex_ros.app.cli import main

    out, _ = two_ankles
    both = merge_bags(tmp_path / "both", [out / "left", out / "right"])
    assert main(["analyze", str(both), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "namespaces /left, /right" in err and "--namespace" in err, err
    for side in ("left", "right"):
        assert main(["analyze", str(both), "--namespace", side, "--json", str(tmp_path / f"{side}_both.json"),
                     "--no-progress"]) == 0
        assert main(["analyze", str(out / side), "--json", str(tmp_path / f"{side}_own.json"), "--no-progress"]) == 0
        got = json.loads((tmp_path / f"{side}_both.json").read_text())
        own = json.loads((tmp_path / f"{side}_own.json").read_text())
        recorded = json.loads((out / f"{side}.json").read_text())
        for key in ("max_abs_error_N", "rms_error_N", "observer_rms_error_FL_N", "peak_abs_u_V"):
            assert got[key] == own[key] == recorded[key], (side, key, got[key], own[key], recorded[key])
    assert main(["analyze", str(both), "--namespace", "middle", "--no-progress"]) == 2
    assert "no loop topic in namespace /middle" in capsys.readouterr().err


def test_foxglove_layout_for_a_namespace_moves_every_topic_status_and_the_script(repo_root, tmp_path, capsys):
    """`lepex foxglove-layout --namespace NAME`: the shipped layout with every /lepex/ topic under the
    namespace (message paths and the script's source alike), the script's name and output topic its
    own, the diagnostics panels on that stack's statuses; the default namespace gives it unchanged;
    a bad namespace is refused naming it."""
    import re

    from lepex_ros.app.cli import main
    from lepex_ros.app.foxglove_layout import namespaced_layout, script_topic

    shipped = json.loads((repo_root / "config" / "foxglove_layout.json").read_text())
    assert namespaced_layout(shipped, "/") == shipped and namespaced_layout(shipped, "") == shipped
    for ns, tag in (("left", "left"), ("/exo/left", "exo_left")):
        got = namespaced_layout(shipped, ns)
        text = json.dumps(got)
        full = normalize_namespace(ns)
        assert text.count(f"{full}/lepex/") == json.dumps(shipped).count("/lepex/") > 10
        assert not re.search(r'(?<![A-Za-z0-9_])/lepex/', text.replace(f"{full}/lepex/", "")), "a topic left out"
        assert script_topic(ns) == f"/foxglove_script/lepex_tracking_error_{tag}"
        assert list(got["userNodes"]) == [f"lepex_tracking_error_{tag}"]
        src = got["userNodes"][f"lepex_tracking_error_{tag}"]["sourceCode"]
        assert f'export const output = "{script_topic(ns)}"' in src
        assert f'export const inputs = ["{full}/lepex/measurement", "{full}/lepex/reference"]' in src
        panels = got["configById"]
        status = panels["DiagnosticStatusPanel!lepex_driver"]
        prefix = full[1:] + "/"
        assert (status["selectedName"], status["selectedHardwareId"]) == (prefix + "hydraulic_driver: loop",
                                                                          prefix + "sim:paper")
        assert panels["DiagnosticSummary!lepex_diag"]["hardwareIdFilter"] == prefix
        assert all(p["foxglovePanelTitle"].endswith(f"[{full}]") for p in panels.values())
        assert got["layout"] == shipped["layout"]
    assert main(["foxglove-layout", "--namespace", "left", "--output", str(tmp_path / "l.json")]) == 0
    assert json.loads((tmp_path / "l.json").read_text()) == namespaced_layout(shipped, "left")
    assert main(["foxglove-layout", "--namespace", "2left", "--output", str(tmp_path / "x.json")]) == 2
    assert "namespace '2left'" in capsys.readouterr().err and not (tmp_path / "x.json").exists()


def test_the_namespaced_layout_resolves_on_that_ankles_bag(two_ankles):
    """Every plot path of `lepex foxglove-layout --namespace left` names a topic of the left ankle's bag
    and resolves to a finite number there (what the app will plot); the script reads topics it has."""
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message

    from lepex_ros.app.foxglove_layout import namespaced_layout, script_topic
    from lepex_ros.ros.node_utils import message_class
    from test_foxglove_bridge import _resolve

    out, _ = two_ankles
    layout = namespaced_layout(json.loads((Path(__file__).parents[1] / "config" / "foxglove_layout.json")
                                          .read_text()), "left")
    topics = qualified_topics(RECORDED_TOPICS, "left")
    wanted: dict[str, set[str]] = {}
    for pid, panel in layout["configById"].items():
        for s in panel.get("paths", ()):
            topic = next((t for t in (*topics, script_topic("left")) if s["value"].startswith(t + ".")), None)
            assert topic is not None, f"{pid}: {s['value']} names no topic of the left stack"
            wanted.setdefault(topic, set()).add(s["value"][len(topic):])
    wanted.pop(script_topic("left"))
    assert len(wanted) >= 4
    seen: dict[str, int] = {}
    with open(next((out / "left").glob("*.mcap")), "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(topics=list(wanted)):
            if seen.get(channel.topic, 0) >= 20:
                continue
            msg = deserialize_message(message.data, message_class(schema.name))
            for path in wanted[channel.topic]:
                v = _resolve(msg, path)
                assert isinstance(v, float) and np.isfinite(v), (channel.topic, path, v)
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
    assert set(seen) == set(wanted), seen


def test_the_foxglove_bridge_of_a_namespaced_stack_serves_that_stack(tmp_path):
    """A bridge started like the stack's other processes (`-r __ns:=/left -r /clock:=/left/clock`) serves
    /left/lepex/... and /left/clock under those names; other contract names are accepted as given (one
    bridge may serve both ankles); a non-contract topic is refused listing the names as resolved."""
    import rclpy
    from rclpy.context import Context

    from lepex_ros.core.params import ParameterError
    from lepex_ros.nodes.foxglove_bridge import FoxgloveBridge

    ctx = Context()
    rclpy.init(context=ctx, domain_id=_free_domain(),
               args=["foxglove_bridge", "--ros-args", *stack_spec(load_config(Path(__file__).parents[1] / "config" /
                                                                              "paper_rig.yaml"),
                                                                  scenario="paper", namespace="left").ros_args()])
    try:
        topics = [*RECORDED_TOPICS, CLOCK_TOPIC, "/right/lepex/measurement"]
        bridge = FoxgloveBridge(context=ctx, parameter_overrides=[
            rclpy.parameter.Parameter("port", value=0), rclpy.parameter.Parameter("topics", value=topics)])
        try:
            assert bridge.topics == [*qualified_topics(RECORDED_TOPICS, "left"), "/left/clock",
                                     "/right/lepex/measurement"]
            assert [e.channel.topic() for e in bridge._served.values()] == bridge.topics
            assert bridge._served["/left/lepex/measurement"].decimator is not None     # per-sample: decimated
            assert bridge._served["/left/lepex/reference"].decimator is None
            level, _msg, values = bridge._status()
            assert "received_/left/lepex/estimate" in values and bridge.diagnostics._status.name == "left/foxglove_bridge"
        finally:
            bridge.destroy_node()
        with pytest.raises(ParameterError) as e:
            FoxgloveBridge(context=ctx, parameter_overrides=[
                rclpy.parameter.Parameter("port", value=0), rclpy.parameter.Parameter("topics", value=["lepex/nope"])])
        assert "'lepex/nope'" in str(e.value) and "/left/lepex/measurement, /left/lepex/sim_truth" in str(e.value)
    finally:
        rclpy.shutdown(context=ctx)


def test_recorded_params_of_a_namespaced_stack_are_found_by_node_name(tmp_path):
    """A namespaced stack's params file keys its sections by full name (`/left/force_controller`):
    `lepex analyze` still reads the scenario and controller kind from it; two stacks' keys are not guessed."""
    from lepex_ros.analysis.summary import RecordedParams

    one = RecordedParams(tmp_path / "p.yaml", {"/left/force_controller": {"ros__parameters": {"controller_kind": "pid"}}})
    assert one.value("controller_kind", ("force_controller",))[0] == "pid"
    two = RecordedParams(tmp_path / "p.yaml", {"/left/force_controller": {"ros__parameters": {"controller_kind": "pid"}},
                                               "/right/force_controller": {"ros__parameters": {"controller_kind": "adaptive"}}})
    assert two.value("controller_kind", ("force_controller",)) == (None, None)
    bare = RecordedParams(tmp_path / "p.yaml", {"force_controller": {"ros__parameters": {"controller_kind": "literal"}},
                                                "/left/force_controller": {"ros__parameters": {"controller_kind": "pid"}}})
    assert bare.value("controller_kind", ("force_controller",))[0] == "literal"
