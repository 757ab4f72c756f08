"""``lepex``: the project's command line (``lepex sim`` now; run, replay, analyze, bench follow)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import math
import signal


from ..core.metrics import format_metric_rows
from ..core.params import ParameterError, load_config, parse_set_overrides as _parse_set  # noqa: F401
from ..core.references import ReferenceSpecError, parse_reference_spec
from ..core.scenarios import SCENARIOS, check_overrides, get_scenario
from ..ros.scheduling import parse_sched  # noqa: F401 (the --sched option; lepex bench too)
from .launch_spec import EXTRA_READERS_MAX

CONTROLLERS = ("adaptive", "pid", "literal")
SUMMARY_KEYS = ("max_abs_error_N", "rms_error_N", "max_abs_error_all_N", "peak_abs_u_V", "observer_rms_error_FL_N",
                "observer_rms_error_xv_A", "compute_fraction_of_budget", "wall_s", "real_time_factor")


def _summary(m: dict) -> str:
    return _summary_rows("lepex sim", m, SUMMARY_KEYS)


def _mismatch(args: argparse.Namespace, cfg, scenario):
    """--model-scale / --truth-set applied (issue 13): the truth config and the model's scenario."""
    from ..core.mismatch import Mismatch, apply

    return apply(cfg, scenario, Mismatch.parse(args.model_scale, args.truth_set))


def _mismatch_record(mm) -> dict:
    """The JSON's record of the mismatch: the flags, and the model's and truth's values of each field."""
    keys = list(mm.node_overrides())
    return {**mm.mismatch.as_dict(),
            "mismatch_values": {"model": {k: getattr(mm.model, k) for k in keys},
                                "truth": {k: getattr(mm.cfg.plant, k) for k in keys}}}


def cmd_sim(args: argparse.Namespace) -> int:
    from ..core.sim import run_closed_loop

    overrides = _parse_set(args.set)
    cfg = load_config(args.config, overrides=overrides)
    scenario = get_scenario(args.scenario)
    check_overrides(scenario, overrides)
    mm = _mismatch(args, cfg, scenario)
    cfg, scenario = mm.cfg, mm.scenario      # the truth; the scenario whose model_params is the model
    reference = parse_reference_spec(args.reference) if args.reference else None
    result = run_closed_loop(cfg, scenario, args.controller, duration_s=args.duration, reference=reference)
    m = result.metrics
    m["config"] = str(args.config)
    m["reference"] = args.reference or "scenario default"
    m.update(_mismatch_record(mm))
    print(_summary(m))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(m, indent=2, sort_keys=True) + "\n")
        print(f"  metrics written to {args.json}")
    if args.plot:
        from .plots import plot_paper_figures

        tr = result.trace
        paths = plot_paper_figures(args.plot, tr["t_s"], tr["force_N"], tr["ref_N"], tr["u_V"], est_FL_N=tr["force_hat_N"],
                                   title=f"{scenario.name} / {args.controller}", eval_start_s=m["eval_start_s"],
                                   u_limit_V=cfg.plant.valve_voltage_limit_V)
        print(f"  figures: {', '.join(str(p) for p in paths)}")
    return 0


RUN_SUMMARY_KEYS = SUMMARY_KEYS[:6] + ("deadline_miss_ratio", "late_command_ratio", "sample_to_command_latency_ms",
                                      "emulator_true_max_abs_error_N", "wall_s")


def _int_in(what: str, lo: int, hi: int):
    """An argparse type: an integer in [lo, hi], else the message naming ``what``, the text and the range."""
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            n = None
        if n is None or not lo <= n <= hi:
            raise argparse.ArgumentTypeError(f"{what} {text!r}: allowed an integer in [{lo}, {hi}]")
        return n
    return parse


_readers = _int_in("extra readers", 0, EXTRA_READERS_MAX)      # --extra-readers N
_port = _int_in("port", 1, 65535)               # --foxglove PORT (a TCP port)


def cmd_run(args: argparse.Namespace) -> int:
    """Start every node as its own process, run, stop them cleanly, and measure from the bag."""
    from ..analysis.bagdata import load_run
    from ..analysis.run_metrics import metrics_for_config
    from .launch_spec import stack_spec
    from .run import ros_env, run_stack

    overrides = _parse_set(args.set)
    cfg = load_config(args.config, overrides=overrides)
    scenario = get_scenario(args.scenario)
    check_overrides(scenario, overrides)
    mm = _mismatch(args, cfg, scenario)
    if mm.mismatch.truth_set and args.backend == "daq":
        raise ValueError("--truth-set: only with --backend sim (the rig, or its emulator, is its own truth)")
    cfg = mm.cfg                             # the truth (/** of the params file, the driver's plant)
    reference = parse_reference_spec(args.reference) if args.reference else scenario.reference
    duration = scenario.duration_s if args.duration is None else args.duration
    record = args.record.resolve()
    if record.exists() and any(record.iterdir()):
        raise ValueError(f"--record {record}: directory exists and is not empty; choose a new one")
    logs = record.parent / f"{record.name}_logs"
    logs.mkdir(parents=True, exist_ok=True)
    daq_params, emulator = None, None
    if args.backend == "daq":
        import tempfile

        from .run import EmulatorProcess

        daq_params = {"device": args.device or "", "daq_config": str(args.daq_config.resolve()) if args.daq_config else ""}
        if args.device == "emulated":
            # AF_UNIX paths are limited to 107 bytes: a short private directory, not the logs folder
            sock = Path(tempfile.mkdtemp(prefix="lepex_emu_")) / "rig.sock"
            daq_params["emulator_socket"] = str(sock)
            clock = args.emulator_clock or ("scan" if args.mode == "lockstep" else "wall")
            emulator = EmulatorProcess(sock, logs, config=args.config.resolve(), daq_config=args.daq_config,
                                       scenario=scenario.name, clock=clock, faults=args.fault)
        elif args.fault:
            raise ValueError("--fault: only with --backend daq --device emulated (the rig emulator injects it)")
    elif args.device or args.fault or args.daq_config:
        raise ValueError("--device, --daq-config, --fault: only with --backend daq")
    spec = stack_spec(cfg, scenario=scenario.name, controller=args.controller, mode=args.mode, duration_s=duration,
                      record_dir=record, reference=reference, backend=args.backend, composed=args.composed,
                      daq=daq_params, in_process=args.in_process, scheduling=parse_sched(args.sched),
                      rt_chain=args.rt_chain, foxglove_port=getattr(args, "foxglove", None),
                      namespace=getattr(args, "namespace", None), extra_readers=getattr(args, "extra_readers", 0))
    from .launch_spec import with_plant_overrides

    # issue 13: observer and controller get the model's plant.* values in their own sections
    spec = with_plant_overrides(spec, mm.node_overrides(), mm.truth_overrides(), record=mm.mismatch.as_dict())
    drv = spec.node("hydraulic_driver") if any(n.name == "hydraulic_driver" for n in spec.nodes) else \
        next(n for n in spec.composed if n.name == "hydraulic_driver")
    drv.parameters.update({"sampling_priority": args.sampling_priority, "sampling_cpu": args.sampling_cpu,
                           "lock_memory": bool(args.lock_memory)})
    params = spec.write_params_file(logs / "params.yaml")
    env = ros_env(args.domain_id, localhost_only=not args.network_discovery)
    timeout = args.timeout or (60.0 + duration * (40.0 if args.mode == "lockstep" else 2.0))
    print(f"lepex run: {len(spec.nodes)} nodes, ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}, mode={args.mode}, "
          f"backend {args.backend}{f' ({args.device})' if args.device else ''}, {duration:g} s, bag {record}, logs {logs}")
    if getattr(args, "foxglove", None) is not None:     # docs/foxglove.md
        layout = ("config/foxglove_layout.json" if spec.namespace == "/" else
                  f"lepex foxglove-layout --namespace {spec.namespace} --output LAYOUT.json")
        print(f"lepex run: live view for the Foxglove app: ws://127.0.0.1:{args.foxglove} "
              f"(Open connection -> Foxglove WebSocket; layout {layout})")
    if emulator is not None:
        emulator.start()
    try:
        driver_status, wall, exit_codes = run_stack(spec, params, env, logs, timeout)
    finally:
        if emulator is not None:
            exit_codes_emulator = emulator.stop()
    run = load_run(record, namespace=spec.namespace)
    m = metrics_for_config(run, cfg, duration)
    if emulator is not None:
        from ..daq.emulator import load_log, truth_metrics

        exit_codes["rig_emulator"] = exit_codes_emulator
        log = load_log(emulator.log_path)
        m["emulator_log"] = str(emulator.log_path)
        m["emulator_scans"] = int(len(log["scan"]))
        if clock == "scan":
            d = run.as_dict()
            m.update(truth_metrics(log, d["t_s"], d["ref_N"], cfg.loop.eval_start_s if duration > cfg.loop.eval_start_s else 0.0,
                                   cfg.plant.valve_voltage_limit_V))
    if args.mode == "realtime":
        from .bench.run import apply_driver_view, driver_view

        apply_driver_view(m, driver_view(driver_status), args.in_process)
    m.update({"mode": args.mode, "composed": bool(args.composed), "in_process": bool(args.in_process), "controller": args.controller, "scenario": scenario.name, "duration_s": float(duration),
              "wall_s": float(wall), "bag": str(record), "config": str(args.config), "exit_codes": exit_codes,
              "driver_diagnostics": driver_status, "warnings": list(run.warnings), **_mismatch_record(mm)})
    print(_summary_rows("lepex run", m, [k for k in RUN_SUMMARY_KEYS if k in m]))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(m, indent=2, sort_keys=True, default=str) + "\n")
        print(f"  metrics written to {args.json}")
    if args.plot:
        from .plots import plot_histograms, plot_paper_figures

        d = run.as_dict()
        force = d["force_true_N"] if m.get("error_source") == "sim_truth" else d["force_meas_N"]
        paths = plot_paper_figures(args.plot, d["t_s"], force, d["ref_N"], d["u_applied_V"], est_FL_N=d["force_hat_N"],
                                   title=f"{scenario.name} / {args.controller} / {args.mode}",
                                   u_limit_V=cfg.plant.valve_voltage_limit_V)
        import numpy as np

        from .plots import LATENCY_LABELS

        lat = d["latency_stamp_s"] if args.mode == "realtime" else d["latency_log_s"]
        per = d["period_s"]
        paths += plot_histograms(args.plot, latency_ms=1e3 * lat[np.isfinite(lat)], period_ms=1e3 * per[np.isfinite(per)],
                                 nominal_period_ms=1e3 * cfg.loop.sample_period_s,
                                 latency_label=LATENCY_LABELS["stamp" if args.mode == "realtime" else "log"])
        print(f"  figures: {', '.join(str(p) for p in paths)}")
    bad = {n: c for n, c in exit_codes.items() if c not in (0, -signal.SIGINT)}
    if bad:
        print(f"lepex run: warning: nodes exited with {bad} (logs in {logs})", file=sys.stderr)
    return 0


def _summary_rows(title: str, m: dict, keys) -> str:
    return "\n".join([f"{title}: scenario={m['scenario']} controller={m['controller']} duration={m['duration_s']:g} s"]
                     + format_metric_rows(m, keys))


def schema_markdown() -> str:
    """The parameter schema as a Markdown table (docs/parameters.md is this output)."""
    from ..core.params import iter_schema

    lines = ["# Parameters", "", "Generated by `lepex params` from `lepex_ros/core/params.py`, the one schema used by",
             "YAML loading, ROS parameter declaration and runtime `set_parameters`.", "",
             "| key | default | unit | allowed | meaning | source |", "|---|---|---|---|---|---|"]
    for sp in iter_schema():
        lines.append(f"| `{sp.key}` | {sp.default!r} | {sp.unit} | {sp.allowed()} | {sp.doc} | {sp.paper} |")
    return "\n".join(lines) + "\n"


def cmd_params(args: argparse.Namespace) -> int:
    print(schema_markdown(), end="")
    return 0


def _add_run_options(p: argparse.ArgumentParser, *, duration_help: str, plot_help: str) -> None:
    """The options `lepex sim` and `lepex run` share (same names, same meaning)."""
    p.add_argument("--config", required=True, type=Path, help="rig YAML, e.g. config/paper_rig.yaml")
    p.add_argument("--scenario", required=True, choices=sorted(SCENARIOS), help="scenario name")
    p.add_argument("--controller", default="adaptive", choices=CONTROLLERS,
                   help="adaptive (sampled-data design, default), pid (baseline) or literal (paper's law as printed)")
    p.add_argument("--duration", type=float, default=None, help=duration_help)
    p.add_argument("--json", type=Path, help="write the metrics JSON here")
    p.add_argument("--plot", type=Path, help=plot_help)
    p.add_argument("--reference", help="override the reference: KIND:key=value,... e.g. sine:amplitude_N=200,frequency_hz=1.5")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override one parameter (repeatable)")
    add_mismatch_options(p)


def add_mismatch_options(p: argparse.ArgumentParser) -> None:
    """--model-scale and --truth-set (issue 13; lepex sim, run, sweep, campaign's docs: docs/campaign.md)."""
    p.add_argument("--model-scale", action="append", default=[], metavar="FIELD=FACTOR[,FIELD=FACTOR...]",
                   help="the observer's and controller's model = configured plant x FACTOR per PlantParams FIELD, "
                        "composed with the scenario's own model_scale; the truth is unchanged (repeatable)")
    p.add_argument("--truth-set", action="append", default=[], metavar="FIELD=VALUE[,FIELD=VALUE...]",
                   help="the plant truth only: FIELD = VALUE (e.g. coulomb_friction_N=300 unmodelled friction, "
                        "mass_kg=120 a heavier limb); the model keeps the configured value (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lepex", description="lepex_ros: hydraulic ankle force control (Song et al.)")
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("sim", help="run the closed loop offline (no ROS)",
                         description="The sampled-data closed loop in one process, no ROS: the plant of the scenario "
                                     "(eq. (1) or the two-chamber plant), the RBF-NN observer (eq. (8), (11)) and the "
                                     "controller at 1 kHz with a zero-order hold and one sample of computation delay. "
                                     "Prints the metrics (max/rms |F_L - r| over t >= 1 s, observer errors, compute); "
                                     "--json and --plot write them and Figs. 4-7.")
    _add_run_options(sim, duration_help="seconds (default: the scenario's)",
                     plot_help="write figures like the paper's Figs. 4-7 into this folder")
    sim.set_defaults(func=cmd_sim)
    run = sub.add_parser("run", help="run the ROS 2 node stack (each node its own process) and record it",
                         description="Start the node stack (hydraulic_driver, rbf_observer, force_reference, "
                                     "force_controller, bag_recorder; each its own process unless --composed or "
                                     "--in-process) on its own ROS_DOMAIN_ID with localhost discovery, record every "
                                     "topic into --record (rosbag2 layout, MCAP), stop every process by PID, and "
                                     "print the metrics from the bag. lockstep: sim time, deterministic, equals "
                                     "lepex sim; realtime: wall-clock 1 kHz.")
    _add_run_options(run, duration_help="seconds of (sim or wall) time (default: the scenario's)",
                     plot_help="write figures (Figs. 4-7, latency and period histograms)")
    run.add_argument("--mode", default="lockstep", choices=("lockstep", "realtime"),
                     help="lockstep: sim time, one sample per command (deterministic); realtime: wall-clock 1 kHz")
    run.add_argument("--record", required=True, type=Path, help="new rosbag2 directory (MCAP) to record into")
    run.add_argument("--backend", default="sim", choices=("sim", "daq"), help="driver backend")
    run.add_argument("--device", default=None, choices=("comedi", "emulated"),
                     help="daq: the device (default: config/rig_daq.yaml's); emulated starts lepex rig-emulator")
    run.add_argument("--daq-config", type=Path, default=None, help="daq: channel map and calibration (default config/rig_daq.yaml)")
    run.add_argument("--fault", action="append", default=[], metavar="KIND:CHANNEL@SCAN[+N][=VALUE]",
                     help="daq, emulated: inject a sensor fault in the emulator (stuck, open, spike, drop; repeatable)")
    run.add_argument("--emulator-clock", default=None, choices=("scan", "wall"),
                     help="daq, emulated: scan (default in lockstep) or wall (default in realtime)")
    run.add_argument("--composed", action="store_true",
                     help="run driver, observer, reference and controller in one process (lepex_stack)")
    run.add_argument("--in-process", action="store_true",
                     help="realtime: the driver runs observer, reference and controller in its sampling thread "
                          "(no topic hops in the loop; the recorder records the same topics)")
    run.add_argument("--sampling-priority", type=int, default=0, metavar="PRIO",
                     help="realtime: SCHED_FIFO priority of the driver's sampling thread (0: normal; docs/rig.md)")
    run.add_argument("--sampling-cpu", type=int, default=-1, metavar="CPU",
                     help="realtime: pin the sampling thread to this CPU (-1: no pinning)")
    run.add_argument("--lock-memory", action="store_true", help="realtime: mlockall in the driver")
    run.add_argument("--rt-chain", action="store_true",
                     help="realtime: SCHED_FIFO in chain order (driver 80 > observer 79 > controller 78 > reference "
                          "70, recorder nice 19; docs/rig.md); not the default yet (docs/BENCHMARKS.md)")
    run.add_argument("--sched", action="append", default=[], metavar="NODE.KEY=VALUE",
                     help="a node's scheduling (KEY rt_priority, cpu_affinity or nice), e.g. "
                          "hydraulic_driver.cpu_affinity=1, bag_recorder.nice=10 (repeatable, over --rt-chain); default: "
                          "normal scheduling")
    run.add_argument("--foxglove", nargs="?", const=8765, default=None, type=_port, metavar="PORT",
                     help="also serve the loop topics live to the Foxglove app (foxglove_bridge, WebSocket on "
                          "127.0.0.1:PORT, default 8765; per-sample topics at 100 Hz, nice 19; docs/foxglove.md)")
    run.add_argument("--namespace", default=None, metavar="NAME",
                     help="run the stack in namespace NAME (e.g. left: topics /left/lepex/..., clock /left/clock, "
                          "statuses left/... on /diagnostics), so several ankles share one domain; default: none "
                          "(/lepex/...); docs/ros_interfaces.md")
    run.add_argument("--extra-readers", type=_readers, default=0, metavar="N",
                     help="the driver's first sample also waits for N matched readers of the measurement topic "
                          "outside the stack (a monitor or plotter that must see the run from its first sample; "
                          "lockstep waits for them, realtime up to its reader timeout); default 0")
    run.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID or random)")
    run.add_argument("--network-discovery", action="store_true", help="allow discovery beyond localhost")
    run.add_argument("--timeout", type=float, default=None, help="give up after this many wall seconds")
    run.set_defaults(func=cmd_run)
    params = sub.add_parser("params", help="print the parameter schema (Markdown)",
                            description="Print every parameter of the schema (group.key, default, unit, allowed "
                                        "range, meaning, paper source) as the Markdown table of docs/parameters.md.")
    params.set_defaults(func=cmd_params)
    __import__("lepex_ros.app.replay", fromlist=["register"]).register(sub)   # lepex replay (rclpy imported lazily)
    __import__("lepex_ros.app.analyze", fromlist=["register"]).register(sub)   # lepex analyze, lepex export
    __import__("lepex_ros.daq.emulator", fromlist=["register"]).register(sub)   # lepex rig-emulator
    __import__("lepex_ros.app.foxglove_layout", fromlist=["register"]).register(sub)   # lepex foxglove-layout
    __import__("lepex_ros.app.bench.run", fromlist=["register"]).register(sub)
    __import__("lepex_ros.app.sweep", fromlist=["register"]).register(sub)   # lepex sweep
    __import__("lepex_ros.app.campaign", fromlist=["register"]).register(sub)   # lepex campaign (issue 13)
    __import__("lepex_ros.app.soak", fromlist=["register"]).register(sub)   # lepex soak (not in CI)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "duration", None) is not None and not (math.isfinite(args.duration) and args.duration > 0):
        print(f"lepex {args.command}: error: --duration: got {args.duration}; allowed: finite number > 0 s",
              file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except (ParameterError, ReferenceSpecError, ValueError) as exc:
        print(f"lepex {args.command}: error: {exc}", file=sys.stderr)     # argparse's prefix, too
        return 2
    except (RuntimeError, OSError) as exc:      # a run that could not start or finish (named in the message)
        print(f"lepex {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
