"""The one list of nodes and their parameters, used by ``lepex run`` and ``launch/ankle.launch.py``.

Parameters go to the nodes as a ROS parameter file: the schema (``core.params``) for every node
under ``/**``, plus each node's own keys under its name.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .core.params import Config, dump_config
from .core.watchdog import DEFAULT_HOLD_S
from .ros.scheduling import CHAIN_NICE, CHAIN_PRIORITY
from .core.references import Reference, format_reference_spec
from .interfaces import RECORDED_TOPICS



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
    composed: tuple[NodeSpec, ...] = ()   # ROS nodes inside the lepex_stack process, if any
    in_process: bool = False              # the driver runs observer, reference, controller itself

    def node(self, name: str) -> NodeSpec:
        return next(n for n in self.nodes if n.name == name)

    @property
    def loop_process(self) -> str:
        """The process started last, once everything else is connected: the driver (or lepex_stack)."""
        return "lepex_stack" if self.composed else "hydraulic_driver"

    def expected_graph(self) -> dict[str, tuple[int, int]]:
        """(publishers, subscribers) each loop topic has once every node but the driver is up."""
        recorder = 1 if any(n.executable == "bag_recorder" for n in self.nodes) else 0
        if self.composed or self.in_process:   # only the recorder is up before the loop process starts
            return {t: (0, recorder) for t in ("/lepex/measurement", "/lepex/estimate", "/lepex/reference",
                                               "/lepex/valve_command")}
        return {
            "/lepex/measurement": (0, 3 + recorder),       # observer, reference, controller
            "/lepex/estimate": (1, 1 + recorder),
            "/lepex/reference": (1, 1 + recorder),
            "/lepex/valve_command": (1, recorder),
        }

    def params_document(self) -> dict:
        """The ROS parameter file as a dict (``/**`` plus one section per node)."""
        doc = {"/**": {"ros__parameters": self.schema}}
        for n in (*self.nodes, *self.composed):
            if n.parameters:
                doc[n.name] = {"ros__parameters": dict(n.parameters)}
        return doc

    def write_params_file(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(yaml.safe_dump(self.params_document(), sort_keys=False))
        return path


def stack_spec(cfg: Config, *, scenario: str, controller: str = "adaptive", mode: str = "lockstep",
               duration_s: float = 10.0, record_dir: str | Path | None = None,
               reference: Reference | None = None, backend: str = "sim",
               command_timeout_s: float = DEFAULT_HOLD_S, composed: bool = False, daq: dict | None = None,
               in_process: bool = False, scheduling: dict | None = None, rt_chain: bool = False) -> StackSpec:
    """Nodes and parameters of one run. Start order is the tuple order (the recorder first).

    ``composed``: the four loop nodes run in one process (executable ``lepex_stack``, same node
    names and parameter sections); the recorder stays a process of its own.
    ``daq``: the driver's daq parameters (``device``, ``daq_config``, ``emulator_socket``) with ``backend='daq'``.
    ``in_process``: realtime only; the driver steps observer, reference and controller in its sampling
    thread (``in_process_loop``) and the three nodes are not started; the recorder stays.
    ``scheduling``: ``{node name: {rt_priority, cpu_affinity, nice}}`` over the nodes' defaults
    (normal scheduling); ``rt_chain``: realtime at the design's ``ros.scheduling.CHAIN_PRIORITY``
    (SCHED_FIFO driver 80 > observer 79 > controller 78 > reference 70, recorder nice 19). Lockstep runs every node at ``rt_priority`` 0 and nice 0 unless given here: sim time
    waits for the loop, so priorities buy nothing there, and a loop stepping as fast as it can
    outruns a nice-19 recorder (measured: it lost the end of a composed run 2 times in 3).
    """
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
    if in_process:
        if composed or mode != "realtime":
            raise ValueError("in_process: realtime only, and not together with composed")
        drv = next(n for n in nodes if n.executable == "hydraulic_driver")
        drv.parameters.update({"in_process_loop": True, "controller_kind": controller,
                               "min_measurement_readers": int(record_dir is not None), **ref_params})
        nodes = [n for n in nodes if n.executable in ("bag_recorder", "hydraulic_driver")]
        return StackSpec(tuple(nodes), dump_config(cfg), in_process=True)
    if composed:
        loop = [n for n in nodes if n.executable != "bag_recorder"]
        merged = NodeSpec("lepex_stack", "lepex_stack", {})
        nodes = [n for n in nodes if n.executable == "bag_recorder"] + [merged]
        return StackSpec(tuple(nodes), dump_config(cfg), tuple(loop))
    return StackSpec(tuple(nodes), dump_config(cfg))
