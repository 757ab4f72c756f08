"""The one list of nodes and their parameters, used by ``lepex run`` and ``launch/ankle.launch.py``.

Parameters go to the nodes as a ROS parameter file: the schema (``core.params``) for every node
under ``/**``, plus each node's own keys under its name (its fully qualified name, ``/left/rbf_observer``,
in a namespace: rcl matches a section to a node's fully qualified name, a bare ``rbf_observer`` is
``/rbf_observer`` to it; measured with rclpy 7.1.6).

Namespaces (docs/ros_interfaces.md, "Namespaces"): ``StackSpec.namespace`` (``/`` by default) is where
every node of the stack runs; :meth:`StackSpec.ros_args` are the remap arguments each process gets for
it (``lepex run``), :meth:`StackSpec.remappings` the same for ``launch_ros`` (with ``Node(namespace=...)``).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import yaml

from ..core.mismatch import MISMATCH_SECTION
from ..core.params import Config, dump_config
from ..core.watchdog import DEFAULT_HOLD_S
from ..ros.scheduling import CHAIN_NICE, CHAIN_PRIORITY
from ..core.references import Reference, format_reference_spec
from ..interfaces import (COMMAND_TOPIC, DEFAULT_NAMESPACE, ESTIMATE_TOPIC, MEASUREMENT_TOPIC, RECORDED_TOPICS,
                          REFERENCE_TOPIC, namespace_remaps, normalize_namespace, qualify, status_prefix)



@dataclass(frozen=True)
class NodeSpec:
    """One process of the stack: ROS node name, executable (``lib/lepex_ros/<executable>``), own params."""

    name: str
    executable: str
    parameters: dict = field(default_factory=dict)


@dataclass(frozen=True)
class StackSpec:
    nodes: tuple[NodeSpec, ...]   # processes, in start order
    schema: dict                  # nested schema parameters shared by every node
    composed: tuple[NodeSpec, ...] = ()   # ROS nodes inside the lepex_stack / lepex_loop process, if any
    in_process: bool = False              # the loop manager (lepex_loop) steps the four nodes in one thread
    extra_sections: dict = field(default_factory=dict)   # name -> ros__parameters no node reads (a record, e.g. lepex_mismatch)
    namespace: str = DEFAULT_NAMESPACE    # where every node of the stack runs (absolute; normalize_namespace)

    def node(self, name: str) -> NodeSpec:
        return next(n for n in self.nodes if n.name == name)

    def topic(self, name: str) -> str:
        """A contract topic's fully qualified name in this stack (``/left/lepex/measurement``)."""
        return qualify(name, self.namespace)

    def node_key(self, name: str) -> str:
        """A node's section name in the parameter file: its name in the default namespace (as
        before), else its fully qualified name (the only form rcl matches there)."""
        return name if self.namespace == DEFAULT_NAMESPACE else f"{self.namespace}/{name}"

    def status_name(self, name: str) -> str:
        """The DiagnosticStatus name of a node of this stack (``left/hydraulic_driver``; the driver
        adds ``: loop``)."""
        return status_prefix(self.namespace) + name

    def remappings(self) -> list[tuple[str, str]]:
        """Remaps every process of the stack gets beyond its namespace (launch_ros ``remappings``):
        ``/clock`` to the stack's own clock topic outside the default namespace."""
        return [(a, b) for a, b in namespace_remaps(self.namespace) if a != "__ns"]

    def ros_args(self) -> list[str]:
        """The ``--ros-args`` remap arguments of every process (``-r __ns:=/left -r /clock:=/left/clock``;
        none in the default namespace): ``__ns`` is global to a process, so the four nodes of
        lepex_stack / lepex_loop move together."""
        return [arg for a, b in namespace_remaps(self.namespace) for arg in ("-r", f"{a}:={b}")]

    @property
    def loop_process(self) -> str:
        """The process started last, once everything else is connected: the driver (or lepex_stack, lepex_loop)."""
        return "lepex_loop" if self.in_process else "lepex_stack" if self.composed else "hydraulic_driver"

    def expected_graph(self) -> dict[str, tuple[int, int]]:
        """(publishers, subscribers) each loop topic has once every node but the driver is up."""
        recorder = 1 if any(n.executable == "bag_recorder" for n in self.nodes) else 0
        t = self.topic
        if self.composed or self.in_process:   # only the recorder is up before the loop process starts
            return {t(x): (0, recorder) for x in (MEASUREMENT_TOPIC, ESTIMATE_TOPIC, REFERENCE_TOPIC, COMMAND_TOPIC)}
        return {
            t(MEASUREMENT_TOPIC): (0, 3 + recorder),       # observer, reference, controller
            t(ESTIMATE_TOPIC): (1, 1 + recorder),
            t(REFERENCE_TOPIC): (1, 1 + recorder),
            t(COMMAND_TOPIC): (1, recorder),
        }

    def params_document(self) -> dict:
        """The ROS parameter file as a dict (``/**`` plus one section per node)."""
        doc = {"/**": {"ros__parameters": self.schema}}
        for n in (*self.nodes, *self.composed):
            if n.parameters:
                doc[self.node_key(n.name)] = {"ros__parameters": dict(n.parameters)}
        for name, params in self.extra_sections.items():
            doc[name] = {"ros__parameters": dict(params)}
        return doc

    def write_params_file(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(yaml.safe_dump(self.params_document(), sort_keys=False))
        return path


EXTRA_READERS_MAX = 64     # stack_spec(extra_readers=): lepex run --extra-readers, the launch argument


def stack_spec(cfg: Config, *, scenario: str, controller: str = "adaptive", mode: str = "lockstep",
               duration_s: float = 10.0, record_dir: str | Path | None = None,
               reference: Reference | None = None, backend: str = "sim",
               command_timeout_s: float = DEFAULT_HOLD_S, composed: bool = False, daq: dict | None = None,
               in_process: bool = False, scheduling: dict | None = None, rt_chain: bool = False,
               foxglove_port: int | None = None, namespace: str | None = None, extra_readers: int = 0) -> StackSpec:
    """Nodes and parameters of one run. Start order is the tuple order (the recorder first).

    ``composed``: the four loop nodes run in one process (executable ``lepex_stack``, same node
    names and parameter sections); the recorder stays a process of its own.
    ``daq``: the driver's daq parameters (``device``, ``daq_config``, ``emulator_socket``) with ``backend='daq'``.
    ``in_process``: realtime only; the four loop nodes run in one process, ``lepex_loop`` (the loop
    manager, ``ros.loop_manager``: same node names and parameter sections, observer, reference and
    controller stepped in the driver's sampling thread); the recorder stays its own process.
    ``scheduling``: ``{node name: {rt_priority, cpu_affinity, nice}}`` over the nodes' defaults
    (normal scheduling); ``rt_chain``: realtime at the design's ``ros.scheduling.CHAIN_PRIORITY``
    (SCHED_FIFO driver 80 > observer 79 > controller 78 > reference 70, recorder nice 19). Lockstep runs every node at ``rt_priority`` 0 and nice 0 unless given here: sim time
    waits for the loop, so priorities buy nothing there, and a loop stepping as fast as it can
    outruns a nice-19 recorder (measured: it lost the end of a composed run 2 times in 3).
    ``foxglove_port``: also the live view, ``foxglove_bridge`` on that port (:func:`with_foxglove_bridge`).
    ``namespace``: the stack's namespace (None or ``/``: the default; ``left`` -> ``/left``; ValueError
    names a bad one): its loop topics, the recorder's, the bridge's and its clock move there.
    ``extra_readers``: the driver's first sample also waits for this many measurement readers outside
    the stack (a monitor or plotter; an integer in [0, EXTRA_READERS_MAX], ValueError names another).
    """
    if isinstance(extra_readers, bool) or not isinstance(extra_readers, int) or not 0 <= extra_readers <= EXTRA_READERS_MAX:
        raise ValueError(f"extra readers {extra_readers!r}: allowed an integer in [0, {EXTRA_READERS_MAX}]")
    if foxglove_port is not None:      # the same stack, plus the bridge process (issue 14, live view)
        same = {k: v for k, v in locals().items() if k not in ("cfg", "foxglove_port")}
        return with_foxglove_bridge(stack_spec(cfg, **same), foxglove_port, scheduling)
    namespace = normalize_namespace(namespace)
    nodes = []
    if record_dir is not None:
        nodes.append(NodeSpec("bag_recorder", "bag_recorder", {
            "output_dir": str(record_dir),
            "topics": list(RECORDED_TOPICS),
            "topic_types": [f"{t}:{ty}" for t, ty in RECORDED_TOPICS.items()],
        }))
    ref_params = {"reference": format_reference_spec(reference)} if reference is not None else {}
    nodes += [
        NodeSpec("rbf_observer", "rbf_observer", {"scenario": scenario}),
        NodeSpec("force_reference", "force_reference", ref_params),
        NodeSpec("force_controller", "force_controller", {"scenario": scenario, "controller_kind": controller}),
        NodeSpec("hydraulic_driver", "hydraulic_driver", {
            "backend": backend, "scenario": scenario, "mode": mode, "duration_s": float(duration_s),
            "command_timeout_s": float(command_timeout_s), "autostart": True,
            "min_measurement_readers": 3 + (record_dir is not None), **(daq or {})}),
    ]
    for n in nodes:
        if mode == "lockstep":
            n.parameters.update(rt_priority=0, nice=0)
        elif rt_chain:          # the design (ros.scheduling.CHAIN_PRIORITY; not the default yet, see there)
            n.parameters.update(rt_priority=CHAIN_PRIORITY.get(n.name, 0), nice=CHAIN_NICE.get(n.name, 0))
        n.parameters.update((scheduling or {}).get(n.name, {}))
    if in_process and (composed or mode != "realtime"):
        raise ValueError("in_process: realtime only, and not together with composed")
    driver = next(n for n in nodes if n.executable == "hydraulic_driver").parameters
    if in_process:               # only the recorder reads the measurement over DDS
        driver["min_measurement_readers"] = int(record_dir is not None)
    driver["min_measurement_readers"] += extra_readers
    if composed or in_process:
        loop = [n for n in nodes if n.executable != "bag_recorder"]
        merged = NodeSpec("lepex_loop", "lepex_loop", {}) if in_process else NodeSpec("lepex_stack", "lepex_stack", {})
        nodes = [n for n in nodes if n.executable == "bag_recorder"] + [merged]
        return StackSpec(tuple(nodes), dump_config(cfg), tuple(loop), in_process=in_process, namespace=namespace)
    return StackSpec(tuple(nodes), dump_config(cfg), namespace=namespace)



def with_foxglove_bridge(spec: StackSpec, port: int, scheduling: dict | None = None,
                         display_rate_hz: float | None = None) -> StackSpec:
    """``spec`` plus ``foxglove_bridge`` (``lepex_ros.nodes.foxglove_bridge``) serving on ``port``: a process
    of its own in every variant (plain, composed, in-process), started after the recorder and before the
    loop processes (so stopped before the recorder, after the loop), at normal priority and nice 19
    whatever the mode (a display may lag; the loop never waits for it), ``scheduling["foxglove_bridge"]``
    over that. ValueError names a port outside 0..65535."""
    if not isinstance(port, int) or isinstance(port, bool) or not 0 <= port <= 65535:
        raise ValueError(f"foxglove port {port!r}: allowed an integer in [0, 65535] (0: any free port)")
    params = {"port": int(port), "rt_priority": 0, "nice": 19}
    if display_rate_hz is not None:
        params["display_rate_hz"] = float(display_rate_hz)
    params.update((scheduling or {}).get("foxglove_bridge", {}))
    bridge = NodeSpec("foxglove_bridge", "foxglove_bridge", params)
    for n in (*spec.nodes, *spec.composed):     # the driver's start gate counts the bridge's measurement reader too
        if n.name == "hydraulic_driver" and "min_measurement_readers" in n.parameters:
            n.parameters["min_measurement_readers"] += 1
    nodes = list(spec.nodes)
    at = sum(1 for n in nodes if n.executable == "bag_recorder")     # the recorder comes first, if any
    return replace(spec, nodes=tuple(nodes[:at] + [bridge] + nodes[at:]))

MODEL_NODES = ("rbf_observer", "force_controller")   # the nodes that run the model of the plant


def with_plant_overrides(spec: StackSpec, model: dict, truth: dict, record: dict | None = None) -> StackSpec:
    """Per-node ``plant.*`` overrides (issue 13): the observer and controller get ``model`` (field ->
    value of the plant they model), the driver ``truth`` (the same fields at the truth's values; ``/**``
    holds the truth already, this makes it explicit and the driver's section is the file's last).

    A node's own section overrides ``/**`` in rclpy (test/test_mismatch.py checks it on a real node).
    ``record`` (e.g. ``{"model_scale": {...}, "truth_set": {...}}``) goes into a section no node reads,
    ``lepex_mismatch``, so the flags are in the recorded parameter file too. The same with
    ``in_process`` (``lepex_loop``'s nodes keep their names and sections).
    """
    import dataclasses

    if not model and not truth and not record:
        return spec
    # in_process: the loop manager's four nodes read their own sections as the separate processes do
    loop = {n.name: n for n in (*spec.nodes, *spec.composed)}
    for name in MODEL_NODES:
        if model:
            loop[name].parameters["plant"] = {**loop[name].parameters.get("plant", {}), **model}
    if truth:
        drv = loop["hydraulic_driver"]
        drv.parameters["plant"] = {**drv.parameters.get("plant", {}), **truth}
    record = {k: dict(v) for k, v in (record or {}).items() if v}     # rcl refuses an empty mapping
    if not record:
        return spec
    return dataclasses.replace(spec, extra_sections={**spec.extra_sections, MISMATCH_SECTION: record})
