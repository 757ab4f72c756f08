"""Launch the ankle stack on a full ROS 2 install: ``ros2 launch lepex_ros ankle.launch.py``.

Built from ``lepex_ros.app.launch_spec.stack_spec``, the same list of nodes and parameters that
``lepex run`` starts, so the two cannot drift apart (test/test_launch_spec.py checks it).

Arguments: ``config`` (rig YAML, default the installed paper_rig.yaml), ``scenario`` (paper),
``controller`` (adaptive), ``mode`` (lockstep|realtime), ``duration`` (s, 0 = for ever),
``record`` (bag directory; empty = no recorder), ``reference`` (KIND:key=value,...),
``backend`` (sim|daq), ``device`` (daq: comedi|emulated; empty = rig_daq.yaml's), ``daq_config``
(daq: channel map; empty = the installed rig_daq.yaml), ``emulator_socket`` (daq, emulated), ``foxglove`` (port of the live view for the Foxglove app,
``foxglove_bridge``; empty = off; docs/foxglove.md), ``in_process`` (true: the loop manager,
``lepex_loop``, runs the four loop nodes in one process, observer, reference and controller stepped
in the driver's sampling thread; realtime only; as ``lepex run --in-process``), ``composed`` (true:
the four in one process on one executor, ``lepex_stack``), ``namespace`` (empty = the default
namespace; ``left``: every node under ``/left``, its topics ``/left/lepex/...``, its clock
``/left/clock``, its statuses ``left/...`` on the one /diagnostics; as ``lepex run --namespace``;
docs/ros_interfaces.md "Namespaces"). Two ankles side by side:
``ros2 launch lepex_ros ankle.launch.py namespace:=left`` and another with ``namespace:=right``.
``extra_readers`` (0): the driver's first sample also waits for this many measurement readers outside
the stack (a monitor or plotter; as ``lepex run --extra-readers``).
On the rig: ``ros2 launch lepex_ros ankle.launch.py backend:=daq mode:=realtime duration:=0``; with
the emulator, start ``lepex rig-emulator --clock wall`` first (docs/rig.md).

When ``hydraulic_driver`` (or the process holding it) exits (its ``duration`` reached, a refused start, a crash) the launch shuts
down, so no node is left running without the driver (the valve is safe: the driver puts it at 0 V
before it exits). The parameters file written for the nodes is removed at shutdown.
"""
from pathlib import Path
import tempfile

from lepex_ros.core.params import load_config
from lepex_ros.core.references import parse_reference_spec
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.app.launch_spec import stack_spec

ARGUMENTS = {"config": "", "scenario": "paper", "controller": "adaptive", "mode": "lockstep", "duration": "10.0",
             "record": "", "reference": "", "backend": "sim", "device": "", "daq_config": "", "emulator_socket": "",
             "rt_chain": "false", "foxglove": "", "in_process": "false", "composed": "false", "namespace": "",
             "extra_readers": "0"}


def nodes_for(values: dict):
    """(StackSpec, params file path) for launch-argument ``values`` (strings, as launch gives them)."""
    config = values.get("config") or str(_share() / "config" / "paper_rig.yaml")
    scenario = get_scenario(values.get("scenario") or "paper")
    ref = parse_reference_spec(values["reference"]) if values.get("reference") else scenario.reference
    spec = stack_spec(load_config(config), scenario=scenario.name, controller=values.get("controller") or "adaptive",
                      mode=values.get("mode") or "lockstep", duration_s=float(values.get("duration") or 0.0),
                      record_dir=values.get("record") or None, reference=ref, backend=values.get("backend") or "sim",
                      daq=({k: values.get(k) or "" for k in ("device", "daq_config", "emulator_socket")}
                           if values.get("backend") == "daq" else None),
                      rt_chain=(values.get("rt_chain") or "false").lower() in ("true", "1", "yes"),
                      foxglove_port=_foxglove_port(values.get("foxglove") or ""),
                      in_process=_flag(values, "in_process"), composed=_flag(values, "composed"),
                      namespace=_namespace(values.get("namespace") or ""),
                      extra_readers=_extra_readers(values.get("extra_readers") or "0"))
    params = spec.write_params_file(Path(tempfile.mkdtemp(prefix="lepex_launch_")) / "params.yaml")
    return spec, params


def _extra_readers(text: str) -> int:
    """Launch argument ``extra_readers`` (as ``lepex run --extra-readers``; ValueError names a bad one)."""
    from lepex_ros.app.launch_spec import EXTRA_READERS_MAX

    try:
        n = int(text)
    except ValueError:
        n = -1
    if not 0 <= n <= EXTRA_READERS_MAX:
        raise ValueError(f"launch argument extra_readers:={text!r}: allowed an integer in [0, {EXTRA_READERS_MAX}]")
    return n


def _flag(values: dict, key: str) -> bool:
    """A true/false launch argument (ValueError names it and the allowed values)."""
    text = (values.get(key) or "false").strip().lower()
    if text not in ("true", "false", "1", "0", "yes", "no"):
        raise ValueError(f"launch argument {key}:={text!r}: allowed true or false")
    return text in ("true", "1", "yes")


def _namespace(text: str) -> str:
    """Launch argument ``namespace``: '' = the default namespace (ValueError names a bad one)."""
    from lepex_ros.interfaces import normalize_namespace
    try:
        return normalize_namespace(text)
    except ValueError as exc:
        raise ValueError(f"launch argument namespace:={text!r}: {exc}") from None


def _foxglove_port(text: str):
    """Launch argument ``foxglove``: '' = no live view, else the port of foxglove_bridge (ValueError names it)."""
    text = text.strip()
    if not text:
        return None
    if not text.isdigit() or not 1 <= int(text) <= 65535:
        raise ValueError(f"launch argument foxglove:={text!r}: allowed '' (off) or a port in [1, 65535]")
    return int(text)


def remove_params(params: Path) -> None:
    """Delete the parameters file of :func:`nodes_for` and its folder (at launch shutdown)."""
    params.unlink(missing_ok=True)
    try:
        params.parent.rmdir()
    except OSError:
        pass


def _share() -> Path:
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory("lepex_ros"))
    except Exception:  # noqa: BLE001 - source tree fallback
        return Path(__file__).resolve().parents[1]


def _launch_setup(context, *args, **kwargs):
    from launch.actions import EmitEvent, OpaqueFunction, RegisterEventHandler
    from launch.event_handlers import OnProcessExit, OnShutdown
    from launch.events import Shutdown
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    values = {k: LaunchConfiguration(k).perform(context) for k in ARGUMENTS}
    spec, params = nodes_for(values)
    # a process holding several nodes (lepex_loop, lepex_stack) gets no name: a __node remap would rename them all
    single = lambda n: n.executable not in ("lepex_loop", "lepex_stack")   # noqa: E731
    # namespace: launch_ros passes -r __ns:=/NS (global to the process, so lepex_loop's four nodes move
    # too); remappings: /clock -> /NS/clock (rclpy's TimeSource subscribes to the absolute /clock)
    where = {"namespace": spec.namespace, "remappings": spec.remappings()} if spec.namespace != "/" else {}
    nodes = [Node(package="lepex_ros", executable=n.executable, output="screen", parameters=[str(params)],
                  **({"name": n.name} if single(n) else {}), **where) for n in spec.nodes]
    driver = next(node for node, n in zip(nodes, spec.nodes) if n.name == spec.loop_process)
    return nodes + [
        RegisterEventHandler(OnProcessExit(target_action=driver, on_exit=[
            EmitEvent(event=Shutdown(reason="hydraulic_driver exited"))])),
        RegisterEventHandler(OnShutdown(on_shutdown=[
            OpaqueFunction(function=lambda _context: remove_params(params))])),
    ]


def generate_launch_description():
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction

    return LaunchDescription([DeclareLaunchArgument(k, default_value=v) for k, v in ARGUMENTS.items()]
                             + [OpaqueFunction(function=_launch_setup)])
