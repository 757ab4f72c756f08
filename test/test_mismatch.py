"""--model-scale / --truth-set (issue 13, item 1): parsing, what the observer, controller and plant get,
the ROS parameter file, and `lepex run --mode lockstep` equal to `lepex sim` with the same flags.

ROS tests: the node-construction tests run with ROS_AUTOMATIC_DISCOVERY_RANGE=OFF (no participant is
ever matched); the `lepex run` test uses its own free ROS_DOMAIN_ID (20-39) with localhost discovery.
"""
import json
import math
import os

import numpy as np
import pytest
import yaml

from lepex_ros.app.cli import main
from lepex_ros.core.closed_loop import ClosedLoop
from lepex_ros.core.mismatch import Mismatch, apply, parse_model_scale, parse_truth_set
from lepex_ros.core.params import ParameterError, load_config
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.core.sim import run_closed_loop
from lepex_ros.app.launch_spec import MISMATCH_SECTION, stack_spec, with_plant_overrides

MODEL = "bulk_modulus_Pa=0.5,flow_gain_m3_per_s_A=1.5,valve_time_constant_s=1.5"
TRUTH = "coulomb_friction_N=300,mass_kg=120"


@pytest.fixture(scope="module")
def rig(repo_root):
    return repo_root / "config" / "paper_rig.yaml"


@pytest.fixture(scope="module")
def base(rig):
    return load_config(rig)


# --------------------------------------------------------------------------- parsing and errors

def test_parse_model_scale_and_truth_set():
    assert parse_model_scale(MODEL) == {"bulk_modulus_Pa": 0.5, "flow_gain_m3_per_s_A": 1.5,
                                        "valve_time_constant_s": 1.5}
    # repeated flags merge; the plant. prefix is accepted; blanks around entries are ignored
    assert parse_model_scale(["plant.bulk_modulus_Pa=2", " mass_kg = 3 "]) == {"bulk_modulus_Pa": 2.0, "mass_kg": 3.0}
    assert parse_truth_set(TRUTH) == {"coulomb_friction_N": 300.0, "mass_kg": 120.0}
    assert parse_model_scale([]) == {} and parse_truth_set(None) == {}
    assert all(type(v) is float for v in parse_model_scale("mass_kg=2").values())


@pytest.mark.parametrize("entry, problem, words", [
    ("bulk=2", "unknown field", ["bulk", "bulk_modulus_Pa", "valve_time_constant_s"]),
    ("bulk_modulus_Pa", "malformed entry", ["FIELD=FACTOR"]),
    ("bulk_modulus_Pa=", "malformed entry", ["FIELD=FACTOR"]),
    ("bulk_modulus_Pa=0", "out of range", ["> 0"]),
    ("bulk_modulus_Pa=-1.5", "out of range", ["-1.5", "> 0"]),
    ("bulk_modulus_Pa=nan", "not finite", ["nan"]),
    ("bulk_modulus_Pa=.inf", "not finite", ["inf"]),
    ("bulk_modulus_Pa=abc", "not a number", ["abc"]),
    ("bulk_modulus_Pa=true", "not a number", ["True"]),
    ("mass_kg=2,mass_kg=3", "repeated field", ["mass_kg"]),
])
def test_model_scale_errors_name_field_value_and_allowed(entry, problem, words):
    with pytest.raises(ParameterError) as ei:
        parse_model_scale(entry)
    msg = str(ei.value)
    assert msg.startswith("--model-scale: ") and problem in msg, msg
    for w in words:
        assert w in msg, (w, msg)


@pytest.mark.parametrize("entry, problem, words", [
    ("mass_kg=1e6", "out of range", ["plant.mass_kg", "1000000.0", "(0.01, 1000] kg"]),
    ("coulomb_friction_N=-1", "out of range", ["-1", "[0, 100000] N"]),
    ("friction=3", "unknown field", ["friction", "coulomb_friction_N"]),
    ("mass_kg=heavy", "wrong type", ["heavy"]),
])
def test_truth_set_errors_name_field_value_and_allowed(entry, problem, words):
    with pytest.raises(ParameterError) as ei:
        parse_truth_set(entry)
    msg = str(ei.value)
    assert msg.startswith("--truth-set: ") and problem in msg, msg
    for w in words:
        assert w in msg, (w, msg)


def test_scaled_value_out_of_range_names_factor_value_and_range(base):
    with pytest.raises(ParameterError) as ei:
        apply(base, get_scenario("paper"), Mismatch.parse("bulk_modulus_Pa=1e5"))
    msg = str(ei.value)
    assert "--model-scale: bulk_modulus_Pa" in msg and "factor 100000" in msg and "1.517e+14" in msg
    assert "(1e+07, 1e+11] Pa" in msg


def test_constraint_violations_are_refused(base):
    # Kc x 400: with RK4 the model's leakage pole needs more sub-steps than configured (the nodes check
    # it too; etd4, the default, integrates that pole exactly and has no such bound)
    rk4 = base.replace(**{"loop.plant_integrator": "rk4", "loop.plant_substeps": 10})
    with pytest.raises(ParameterError, match=r"--model-scale .*loop.plant_substeps"):
        apply(rk4, get_scenario("paper"), Mismatch.parse("flow_pressure_coeff_m3_per_s_Pa=400"))
    with pytest.raises(ParameterError, match=r"--truth-set .*plant.area_B_m2"):
        apply(base, get_scenario("paper"), Mismatch.parse(truth_set="area_B_m2=4e-4"))


def test_cli_errors_exit_2(rig, capsys):
    assert main(["sim", "--config", str(rig), "--scenario", "paper", "--duration", "0.2",
                 "--model-scale", "bulk_modulus_Pa=-2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("lepex sim: error: --model-scale: bulk_modulus_Pa: out of range: got -2.0"), err
    assert main(["sim", "--config", str(rig), "--scenario", "paper", "--duration", "0.2",
                 "--truth-set", "nope=1"]) == 2
    assert "lepex sim: error: --truth-set: nope: unknown field" in capsys.readouterr().err


# --------------------------------------------------------------------------- what the cores get

def test_model_changes_the_truth_does_not(base):
    """--model-scale: observer and controller get config x factor x the scenario's own factor; the plant is the config's."""
    robust = get_scenario("robust")
    mm = apply(base, robust, Mismatch.parse(MODEL))
    cl = ClosedLoop(mm.cfg, mm.scenario)
    truth = cl.driver.plant.p
    assert truth == base.plant                                     # the plant integrates the configured truth
    for model in (cl.estimator.accel.model, cl.loop.accel.model):  # the observer's and the controller's model
        assert model.bulk_modulus_Pa == base.plant.bulk_modulus_Pa * 0.5 * 0.8          # x robust's 0.8
        assert model.flow_gain_m3_per_s_A == base.plant.flow_gain_m3_per_s_A * 1.5 * 1.15
        assert model.valve_time_constant_s == base.plant.valve_time_constant_s * 1.5 * 1.2
        assert model.flow_pressure_coeff_m3_per_s_Pa == base.plant.flow_pressure_coeff_m3_per_s_Pa * 0.5  # robust's only
        assert model.mass_kg == base.plant.mass_kg
    # the coefficients the observer and controller compute from: eq. (1)'s n1 = beta (A1 + A2) Kq / V0
    n1_model = cl.estimator.observer.c.n1
    assert cl.loop.ctrl.c.n1 == n1_model
    assert n1_model == pytest.approx(cl.driver.plant.c.n1 * 0.5 * 0.8 * 1.5 * 1.15, rel=1e-12)
    # without the flags: the scenario's model exactly as before
    plain = ClosedLoop(base, robust)
    assert plain.estimator.accel.model == robust.model_params(base.plant)
    assert apply(base, robust, Mismatch()).scenario is robust


def test_truth_changes_the_model_does_not(base):
    """--truth-set: the plant gets the values, the observer and controller keep the configured ones."""
    mm = apply(base, get_scenario("paper"), Mismatch.parse(truth_set=TRUTH))
    cl = ClosedLoop(mm.cfg, mm.scenario)
    assert cl.driver.plant.p.coulomb_friction_N == 300.0 and cl.driver.plant.p.mass_kg == 120.0
    for model in (cl.estimator.accel.model, cl.loop.accel.model):
        assert model == base.plant            # paper: no model errors; the truth-set fields stay 4 N, 40 kg
    assert mm.node_overrides() == {"coulomb_friction_N": 4.0, "mass_kg": 40.0}
    assert mm.truth_overrides() == {"coulomb_friction_N": 300.0, "mass_kg": 120.0}


def test_both_flags_on_one_field(base):
    mm = apply(base, get_scenario("paper"), Mismatch.parse("mass_kg=2", "mass_kg=100"))
    assert mm.cfg.plant.mass_kg == 100.0 and mm.model.mass_kg == 80.0      # truth 100 kg, model 2 x the configured 40


def test_sim_json_records_the_flags_and_the_run_changes(rig, tmp_path, base):
    args = ["sim", "--config", str(rig), "--scenario", "robust", "--duration", "1.5"]
    assert main(args + ["--json", str(tmp_path / "plain.json")]) == 0
    assert main(args + ["--json", str(tmp_path / "mm.json"), "--model-scale", "valve_time_constant_s=1.5",
                        "--model-scale", "bulk_modulus_Pa=0.7", "--truth-set", "coulomb_friction_N=200"]) == 0
    plain = json.loads((tmp_path / "plain.json").read_text())
    mm = json.loads((tmp_path / "mm.json").read_text())
    assert plain["model_scale"] == {} and plain["truth_set"] == {}
    assert mm["model_scale"] == {"valve_time_constant_s": 1.5, "bulk_modulus_Pa": 0.7}
    assert mm["truth_set"] == {"coulomb_friction_N": 200.0}
    assert mm["mismatch_values"]["truth"]["coulomb_friction_N"] == 200.0
    assert mm["mismatch_values"]["model"]["coulomb_friction_N"] == 4.0
    assert mm["mismatch_values"]["model"]["bulk_modulus_Pa"] == pytest.approx(1.517e9 * 0.7 * 0.8, rel=1e-15)
    assert mm["max_abs_error_N"] != plain["max_abs_error_N"]
    direct = apply(base, get_scenario("robust"), Mismatch.parse("valve_time_constant_s=1.5,bulk_modulus_Pa=0.7",
                                                                "coulomb_friction_N=200"))
    expect = run_closed_loop(direct.cfg, direct.scenario, "adaptive", duration_s=1.5).metrics
    assert mm["max_abs_error_N"] == expect["max_abs_error_N"] and mm["rms_error_N"] == expect["rms_error_N"]


def test_sweep_applies_the_flags_to_every_point(rig, tmp_path, base):
    grid = tmp_path / "grid.yaml"
    grid.write_text(yaml.safe_dump({"config": str(rig), "scenario": "robust", "duration_s": 1.2,
                                    "grid": {"sensors.seed": [3, 4]}}))
    out = tmp_path / "sweep.json"
    assert main(["sweep", "--grid", str(grid), "--jobs", "1", "--no-progress", "--json", str(out),
                 "--model-scale", "valve_gain_A_per_V=0.8", "--truth-set", "mass_kg=90"]) == 0
    doc = json.loads(out.read_text())
    assert doc["model_scale"] == {"valve_gain_A_per_V": 0.8} and doc["truth_set"] == {"mass_kg": 90.0}
    for point in doc["points"]:
        cfg = base.replace(**{"sensors.seed": point["values"]["sensors.seed"]})
        mm = apply(cfg, get_scenario("robust"), Mismatch.parse("valve_gain_A_per_V=0.8", "mass_kg=90"))
        with_flags = run_closed_loop(mm.cfg, mm.scenario, "adaptive", duration_s=1.2).metrics
        without = run_closed_loop(cfg, get_scenario("robust"), "adaptive", duration_s=1.2).metrics
        assert point["metrics"]["max_abs_error_N"] == with_flags["max_abs_error_N"]
        assert point["metrics"]["max_abs_error_N"] != without["max_abs_error_N"]
    # a value refused on the grid's config: exit 2 before any run
    assert main(["sweep", "--grid", str(grid), "--jobs", "1", "--no-progress",
                 "--model-scale", "mass_kg=1000"]) == 2


# --------------------------------------------------------------------------- the ROS parameter file

def _spec_with_mismatch(base, tmp_path, scenario="robust", variant="separate"):
    mm = apply(base, get_scenario(scenario), Mismatch.parse(MODEL, TRUTH))
    spec = stack_spec(mm.cfg, scenario=scenario, mode="realtime" if variant == "in_process" else "lockstep",
                      duration_s=1.0, composed=variant == "composed", in_process=variant == "in_process")
    spec = with_plant_overrides(spec, mm.node_overrides(), mm.truth_overrides(), record=mm.mismatch.as_dict())
    return mm, spec, spec.write_params_file(tmp_path / "params.yaml")


@pytest.mark.parametrize("variant", ["separate", "composed", "in_process"])
def test_params_file_sections(base, tmp_path, variant):
    mm, spec, path = _spec_with_mismatch(base, tmp_path, variant=variant)
    doc = yaml.safe_load(path.read_text())
    assert list(doc)[0] == "/**"          # rclpy: a later section wins, so /** must come first
    schema = doc["/**"]["ros__parameters"]["plant"]
    assert schema["coulomb_friction_N"] == 300.0 and schema["mass_kg"] == 120.0          # the truth
    assert schema["bulk_modulus_Pa"] == base.plant.bulk_modulus_Pa
    for node in ("rbf_observer", "force_controller"):
        plant = doc[node]["ros__parameters"]["plant"]
        assert plant == {"bulk_modulus_Pa": base.plant.bulk_modulus_Pa * 0.5,
                         "flow_gain_m3_per_s_A": base.plant.flow_gain_m3_per_s_A * 1.5,
                         "valve_time_constant_s": base.plant.valve_time_constant_s * 1.5,
                         "coulomb_friction_N": 4.0, "mass_kg": 40.0}
        assert doc[node]["ros__parameters"]["scenario"] == "robust"
    drv = doc["hydraulic_driver"]["ros__parameters"]["plant"]
    assert drv["coulomb_friction_N"] == 300.0 and drv["bulk_modulus_Pa"] == base.plant.bulk_modulus_Pa
    assert list(doc)[-1] == MISMATCH_SECTION
    assert doc[MISMATCH_SECTION]["ros__parameters"] == mm.mismatch.as_dict()
    # the analysis tools' merge of every section (core.params.load_config) still reads the truth
    assert load_config(path).plant == mm.cfg.plant


def test_no_flags_no_change(base, tmp_path):
    spec = stack_spec(base, scenario="paper")
    assert with_plant_overrides(spec, {}, {}, record={"model_scale": {}, "truth_set": {}}) is spec
    doc = yaml.safe_load(spec.write_params_file(tmp_path / "p.yaml").read_text())
    assert MISMATCH_SECTION not in doc and "plant" not in doc["rbf_observer"]["ros__parameters"]


@pytest.fixture
def no_discovery(monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", str(20 + os.getpid() % 20))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "OFF")      # no other participant is ever matched


def _ros_context(path):
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, args=["--ros-args", "--params-file", str(path)])
    return ctx


@pytest.mark.timeout(120)
def test_rclpy_node_section_overrides_wildcard_in_file_order(tmp_path, no_discovery):
    """rclpy (Jazzy) merges a params file's matching sections in FILE order: a node's own section after
    ``/**`` overrides it, before ``/**`` it is overridden. StackSpec writes ``/**`` first."""
    import rclpy
    from rclpy.node import Node

    after = tmp_path / "after.yaml"
    after.write_text("/**:\n  ros__parameters:\n    plant:\n      mass_kg: 40.0\n"
                     "rbf_observer:\n  ros__parameters:\n    plant:\n      mass_kg: 80.0\n")
    before = tmp_path / "before.yaml"
    before.write_text("rbf_observer:\n  ros__parameters:\n    plant:\n      mass_kg: 80.0\n"
                      "/**:\n  ros__parameters:\n    plant:\n      mass_kg: 40.0\n")
    got = {}
    for path in (after, before):
        ctx = _ros_context(path)
        try:
            for name in ("rbf_observer", "hydraulic_driver"):
                node = Node(name, context=ctx)
                got[(path.stem, name)] = node.declare_parameter("plant.mass_kg", 1.0).value
                node.destroy_node()
        finally:
            rclpy.shutdown(context=ctx)
    assert got == {("after", "rbf_observer"): 80.0, ("after", "hydraulic_driver"): 40.0,
                   ("before", "rbf_observer"): 40.0, ("before", "hydraulic_driver"): 40.0}


@pytest.mark.timeout(120)
def test_nodes_get_the_model_and_the_driver_the_truth(base, tmp_path, no_discovery):
    """The real nodes, started on the params file `lepex run` writes: the observer's and controller's cores
    run the model, the driver's sim plant the truth."""
    import rclpy

    from lepex_ros.nodes.force_controller import ForceControllerNode
    from lepex_ros.nodes.hydraulic_driver import HydraulicDriver
    from lepex_ros.nodes.rbf_observer import RbfObserverNode

    mm, _, path = _spec_with_mismatch(base, tmp_path)
    ctx = _ros_context(path)
    nodes = []
    try:
        obs = RbfObserverNode(context=ctx)
        nodes.append(obs)
        ctl = ForceControllerNode(context=ctx)
        nodes.append(ctl)
        drv = HydraulicDriver(context=ctx)
        nodes.append(drv)
        assert obs.estimator.accel.model == mm.model
        assert ctl.component.loop.accel.model == mm.model
        assert obs.estimator.observer.c.n1 == ctl.component.loop.ctrl.c.n1
        assert mm.model.bulk_modulus_Pa == base.plant.bulk_modulus_Pa * 0.5 * 0.8 and mm.model.coulomb_friction_N == 4.0
        assert drv.get_parameter("plant.coulomb_friction_N").value == 300.0
        drv.trigger_configure()
        assert drv._sim is not None, "the driver refused to configure"
        assert drv._sim.plant.p == mm.cfg.plant                      # the truth: 300 N, 120 kg, nominal beta
        assert drv._sim.plant.p.mass_kg == 120.0 and drv._sim.plant.p.bulk_modulus_Pa == base.plant.bulk_modulus_Pa
    finally:
        for n in reversed(nodes):
            n.destroy_node()
        rclpy.shutdown(context=ctx)


# --------------------------------------------------------------------------- lepex run == lepex sim

@pytest.mark.timeout(300)
def test_lockstep_run_with_mismatch_equals_sim(rig, tmp_path, base, monkeypatch):
    from ros_test_utils import free_domain

    from lepex_ros.analysis.bagdata import load_run

    flags = ["--model-scale", "bulk_modulus_Pa=0.6,valve_time_constant_s=1.4", "--model-scale",
             "flow_pressure_coeff_m3_per_s_Pa=2", "--truth-set", "coulomb_friction_N=150,mass_kg=70"]
    common = ["--config", str(rig), "--scenario", "robust", "--duration", "1", *flags]
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    domain = free_domain([20 + (os.getpid() + i) % 20 for i in range(20)])
    assert main(["run", *common, "--mode", "lockstep", "--record", str(tmp_path / "bag"),
                 "--json", str(tmp_path / "run.json"), "--domain-id", domain]) == 0
    assert main(["sim", *common, "--json", str(tmp_path / "sim.json")]) == 0
    run = json.loads((tmp_path / "run.json").read_text())
    sim = json.loads((tmp_path / "sim.json").read_text())
    assert all(code == 0 for code in run["exit_codes"].values()), run["exit_codes"]
    assert run["error_source"] == "sim_truth"
    for key in ("model_scale", "truth_set", "mismatch_values"):
        assert run[key] == sim[key], key
    assert run["model_scale"] == {"bulk_modulus_Pa": 0.6, "valve_time_constant_s": 1.4,
                                  "flow_pressure_coeff_m3_per_s_Pa": 2.0}
    # sample by sample first (a sample the recorder lost is named as such, not as a loop difference)
    mm = apply(base, get_scenario("robust"), Mismatch.parse(
        ["bulk_modulus_Pa=0.6,valve_time_constant_s=1.4", "flow_pressure_coeff_m3_per_s_Pa=2"],
        "coulomb_friction_N=150,mass_kg=70"))
    trace = run_closed_loop(mm.cfg, mm.scenario, "adaptive", duration_s=1.0).trace
    rec = load_run(tmp_path / "bag")
    bag = rec.as_dict()
    k = np.rint(bag["t_s"] / 1e-3).astype(int)
    assert len(trace["t_s"]) == 1001
    assert len(k) == 1001 and rec.complete, f"the recorder lost samples: {1001 - len(k)} missing, complete={rec.complete}"
    for field, column, tol in (("force_true_N", "force_N", 1e-9), ("force_hat_N", "force_hat_N", 1e-9),
                               ("u_cmd_V", "u_cmd_V", 1e-12), ("u_applied_V", "u_V", 1e-12)):
        np.testing.assert_allclose(bag[field], trace[column][k], rtol=0, atol=tol, err_msg=field)
    for key in ("max_abs_error_N", "rms_error_N", "max_abs_error_all_N", "observer_rms_error_FL_N", "peak_abs_u_V"):
        assert abs(run[key] - sim[key]) <= 1e-9, (key, run[key], sim[key])
    # the flags really changed the run
    plain = run_closed_loop(base, get_scenario("robust"), "adaptive", duration_s=1.0).trace
    assert np.max(np.abs(plain["force_hat_N"] - trace["force_hat_N"])) > 1e-3
    # the recorded parameter file carries the flags and the per-node values
    params = yaml.safe_load((tmp_path / "bag_logs" / "params.yaml").read_text())
    assert params[MISMATCH_SECTION]["ros__parameters"]["truth_set"] == {"coulomb_friction_N": 150.0, "mass_kg": 70.0}
    assert params["rbf_observer"]["ros__parameters"]["plant"]["coulomb_friction_N"] == 4.0
    assert math.isclose(params["force_controller"]["ros__parameters"]["plant"]["bulk_modulus_Pa"],
                        base.plant.bulk_modulus_Pa * 0.6, rel_tol=0, abs_tol=0)
    assert params["hydraulic_driver"]["ros__parameters"]["plant"]["coulomb_friction_N"] == 150.0
