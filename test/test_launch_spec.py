"""The launch file and `lepex run` start the same nodes with the same parameters."""
import importlib.util

import pytest
import yaml

from lepex_ros.core.params import dump_config, load_config
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.app.launch_spec import stack_spec


@pytest.fixture()
def launch_module(repo_root):
    spec = importlib.util.spec_from_file_location("ankle_launch", repo_root / "launch" / "ankle.launch.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_launch_file_builds_the_run_stack(launch_module, repo_root, tmp_path):
    values = {"config": str(repo_root / "config" / "paper_rig.yaml"), "scenario": "robust", "controller": "pid",
              "mode": "realtime", "duration": "3.0", "record": str(tmp_path / "bag"), "reference": ""}
    spec, params = launch_module.nodes_for(values)
    cfg = load_config(repo_root / "config" / "paper_rig.yaml")
    run = stack_spec(cfg, scenario="robust", controller="pid", mode="realtime", duration_s=3.0,
                     record_dir=str(tmp_path / "bag"), reference=get_scenario("robust").reference)
    assert spec == run
    assert [n.executable for n in spec.nodes] == ["bag_recorder", "rbf_observer", "force_reference",
                                                  "force_controller", "hydraulic_driver"]
    doc = yaml.safe_load(params.read_text())
    assert doc == run.params_document()
    assert doc["/**"]["ros__parameters"] == dump_config(cfg)


def test_launch_file_daq_backend(launch_module, repo_root):
    """backend:=daq device:=emulated gives the driver the daq parameters `lepex run --backend daq` gives it."""
    values = {"config": str(repo_root / "config" / "paper_rig.yaml"), "scenario": "robust", "mode": "realtime",
              "duration": "0", "backend": "daq", "device": "emulated", "emulator_socket": "/tmp/x.sock"}
    spec, _ = launch_module.nodes_for(values)
    drv = spec.node("hydraulic_driver").parameters
    assert (drv["backend"], drv["device"], drv["emulator_socket"], drv["daq_config"]) == ("daq", "emulated", "/tmp/x.sock", "")
    sim, _ = launch_module.nodes_for({**values, "backend": "sim"})
    assert "device" not in sim.node("hydraulic_driver").parameters


def test_installed_rig_daq_yaml_is_found():
    from lepex_ros.daq.calibration import default_daq_config_path, load_daq_config
    assert load_daq_config(default_daq_config_path()).device.driver == "comedi"


def test_launch_description_needs_launch(launch_module):
    pytest.importorskip("launch_ros", reason="launch/launch_ros are not installed here (full ROS 2 install only)")
    assert launch_module.generate_launch_description() is not None


def test_params_file_is_valid_for_rcl(tmp_path, repo_root):
    """Every value has the type the nodes declare (rcl refuses an int for a double)."""
    from lepex_ros.core.params import SCHEMA
    spec = stack_spec(load_config(repo_root / "config" / "paper_rig.yaml"), scenario="paper")
    doc = yaml.safe_load(spec.write_params_file(tmp_path / "p.yaml").read_text())
    for group, body in doc["/**"]["ros__parameters"].items():
        for key, value in body.items():
            assert type(value) is SCHEMA[f"{group}.{key}"].type, (group, key, value)
    drv = doc["hydraulic_driver"]["ros__parameters"]
    assert drv["autostart"] is True and isinstance(drv["duration_s"], float)


def _fake_launch(monkeypatch):
    """Minimal stand-ins for launch / launch_ros (not installed here) that record what is built."""
    import sys
    import types

    class Rec:
        def __init__(self, *args, **kwargs):
            self.args, self.kwargs = args, kwargs

    class LaunchConfiguration(Rec):
        def perform(self, context):
            return context[self.args[0]]

    mods = {}
    for name, attrs in {
            "launch": {"LaunchDescription": Rec},
            "launch.actions": {n: type(n, (Rec,), {}) for n in ("EmitEvent", "OpaqueFunction", "RegisterEventHandler",
                                                               "DeclareLaunchArgument")},
            "launch.event_handlers": {n: type(n, (Rec,), {}) for n in ("OnProcessExit", "OnShutdown")},
            "launch.events": {"Shutdown": type("Shutdown", (Rec,), {})},
            "launch.substitutions": {"LaunchConfiguration": LaunchConfiguration},
            "launch_ros": {}, "launch_ros.actions": {"Node": type("Node", (Rec,), {})}}.items():
        mod = types.ModuleType(name)
        for k, v in attrs.items():
            setattr(mod, k, v)
        mods[name] = mod
        monkeypatch.setitem(sys.modules, name, mod)
    return mods


def test_driver_exit_shuts_the_launch_down_and_the_params_file_is_removed(launch_module, repo_root, tmp_path,
                                                                          monkeypatch):
    _fake_launch(monkeypatch)
    context = {**launch_module.ARGUMENTS, "config": str(repo_root / "config" / "paper_rig.yaml"),
               "record": str(tmp_path / "bag")}
    actions = launch_module._launch_setup(context)
    nodes = [a for a in actions if type(a).__name__ == "Node"]
    handlers = [a.args[0] for a in actions if type(a).__name__ == "RegisterEventHandler"]
    assert [n.kwargs["executable"] for n in nodes] == ["bag_recorder", "rbf_observer", "force_reference",
                                                       "force_controller", "hydraulic_driver"]
    on_exit = next(h for h in handlers if type(h).__name__ == "OnProcessExit")
    assert on_exit.kwargs["target_action"] is nodes[-1]          # the driver's process
    (emit,) = on_exit.kwargs["on_exit"]
    assert type(emit.kwargs["event"]).__name__ == "Shutdown"
    on_shutdown = next(h for h in handlers if type(h).__name__ == "OnShutdown")
    params = nodes[0].kwargs["parameters"][0]
    from pathlib import Path
    assert Path(params).is_file()
    (cleanup,) = on_shutdown.kwargs["on_shutdown"]
    cleanup.kwargs["function"](None)
    assert not Path(params).exists() and not Path(params).parent.exists()


def test_in_process_launch_argument_starts_the_loop_manager(launch_module, repo_root, tmp_path, monkeypatch):
    """in_process:=true mode:=realtime: the recorder and one lepex_loop process holding the four loop
    nodes (no name given: a __node remap would rename all four), whose exit ends the launch; their
    parameter sections are in the file; a bad flag is refused naming it."""
    import yaml

    _fake_launch(monkeypatch)
    context = {**launch_module.ARGUMENTS, "config": str(repo_root / "config" / "paper_rig.yaml"),
               "record": str(tmp_path / "bag"), "mode": "realtime", "in_process": "true"}
    actions = launch_module._launch_setup(context)
    nodes = [a for a in actions if type(a).__name__ == "Node"]
    assert [n.kwargs["executable"] for n in nodes] == ["bag_recorder", "lepex_loop"]
    assert "name" not in nodes[1].kwargs and nodes[0].kwargs["name"] == "bag_recorder"
    on_exit = next(a.args[0] for a in actions if type(a).__name__ == "RegisterEventHandler"
                   and type(a.args[0]).__name__ == "OnProcessExit")
    assert on_exit.kwargs["target_action"] is nodes[1]
    doc = yaml.safe_load(open(nodes[0].kwargs["parameters"][0]).read())
    assert {"rbf_observer", "force_reference", "force_controller", "hydraulic_driver"} <= set(doc)
    assert doc["hydraulic_driver"]["ros__parameters"]["min_measurement_readers"] == 1
    with pytest.raises(ValueError, match="in_process:='maybe'"):
        launch_module._launch_setup({**context, "in_process": "maybe"})
    with pytest.raises(ValueError, match="realtime only"):
        launch_module._launch_setup({**context, "mode": "lockstep"})
