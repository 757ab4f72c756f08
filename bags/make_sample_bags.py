#!/usr/bin/env python3
"""Make the sample bags of bags/ (see bags/README.md), printing what it does.

    .venv/bin/python bags/make_sample_bags.py [--only NAME ...] [--domain-id N]

Run from anywhere; paths are relative to the repository root. For every bag NAME it writes

    bags/NAME/                 the rosbag2 directory (MCAP) the stack's bag_recorder wrote
    bags/NAME.metrics.json     the metrics JSON (``lepex run --json``; the fault run: the same keys + ``fault``)
    bags/NAME.params.yaml      the ROS parameter file every node was started with

replacing earlier outputs of the same NAME (the other node logs are deleted once the run succeeded).

``paper_lockstep``, ``paper_realtime`` and ``step_lockstep`` are plain ``lepex run`` invocations (the exact
command is printed). ``fault_estop`` cannot be one: it runs the stack with ``lepex run``'s own sequence
(``lepex_ros.app.run.run_stack``) and, through its ``during`` hook, calls ``/hydraulic_driver/estop`` (std_srvs/Trigger) from an rclpy client once the
driver's ``/clock`` reaches 1.0 s of sim time, lets the run end at 2.5 s and computes the metrics from the
bag exactly as ``lepex run`` does.

Lockstep bags are deterministic except for the log times (wall clock of the recorder) and, in the fault
run, the sample at which the e-stop lands (the service is served between two lockstep samples, a few
samples after the call); the realtime bag depends on the machine's load.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
BAGS = REPO / "bags"
CONFIG = "config/paper_rig.yaml"

RUNS = {
    "paper_lockstep": ["--scenario", "paper", "--mode", "lockstep", "--duration", "3"],
    "paper_realtime": ["--scenario", "paper", "--mode", "realtime", "--duration", "3"],
    "step_lockstep": ["--scenario", "paper", "--mode", "lockstep", "--duration", "2",
                      "--reference", "step:amplitude_N=150,time_s=0.5"],
    # a person moves the ankle; the measurement carries the kinematic filter's x_c'' (effort[1])
    "wearer_lockstep": ["--scenario", "wearer", "--mode", "lockstep", "--duration", "3"],
}
FAULT = "fault_estop"
FAULT_DURATION_S = 2.5
FAULT_ESTOP_AT_S = 1.0          # sim time at which the e-stop service is called
ALL = (*RUNS, FAULT)


def log(text: str) -> None:
    print(f"make_sample_bags: {text}", flush=True)


def clear(name: str) -> None:
    for path in (BAGS / name, BAGS / f"{name}_logs"):
        if path.exists():
            log(f"removing old {path.relative_to(REPO)}/")
            shutil.rmtree(path)
    for path in (BAGS / f"{name}.metrics.json", BAGS / f"{name}.params.yaml"):
        path.unlink(missing_ok=True)


def finish(name: str) -> None:
    """<name>_logs/params.yaml -> <name>.params.yaml; drop the other logs; print the size."""
    logs = BAGS / f"{name}_logs"
    shutil.move(logs / "params.yaml", BAGS / f"{name}.params.yaml")
    shutil.rmtree(logs)
    size = sum(p.stat().st_size for p in (BAGS / name).iterdir())
    log(f"{name}: bag {size / 1e6:.2f} MB ({', '.join(p.name for p in sorted((BAGS / name).iterdir()))}), "
        f"bags/{name}.metrics.json, bags/{name}.params.yaml")


def make_run(name: str, domain_id: int) -> None:
    cmd = [str(Path(sys.executable).parent / "lepex"), "run", "--config", CONFIG, *RUNS[name],
           "--record", f"bags/{name}", "--json", f"bags/{name}.metrics.json", "--domain-id", str(domain_id)]
    log(f"{name}: (cd {REPO} && {' '.join(cmd)})")
    subprocess.run(cmd, cwd=REPO, check=True)
    finish(name)


def make_fault(name: str, domain_id: int) -> None:
    """A lockstep paper run with the e-stop called at 1.0 s of sim time, ended at 2.5 s."""
    import numpy as np
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger

    from lepex_ros.analysis.bagdata import load_run
    from lepex_ros.analysis.run_metrics import metrics_for_config
    from lepex_ros.app.cli import RUN_SUMMARY_KEYS, _summary_rows
    from lepex_ros.core.params import load_config
    from lepex_ros.core.scenarios import get_scenario
    from lepex_ros.app.launch_spec import stack_spec
    from lepex_ros.ros.conversions import stamp_to_ns
    from lepex_ros.interfaces import MEASUREMENT_TOPIC
    from lepex_ros.ros.node_utils import CLOCK_QOS
    from lepex_ros.app.run import ros_env, run_stack

    cfg = load_config(REPO / CONFIG)
    scenario = get_scenario("paper")
    record = BAGS / name
    logs = BAGS / f"{name}_logs"
    logs.mkdir(parents=True)
    # extra_readers=1: the driver's first sample waits for the monitor's measurement reader below, so the
    # monitor sees sim time from the start (its /clock reader discovered late once saw no 1 s in 160 s)
    spec = stack_spec(cfg, scenario=scenario.name, controller="adaptive", mode="lockstep",
                      duration_s=FAULT_DURATION_S, record_dir=record, reference=scenario.reference, extra_readers=1)
    params = spec.write_params_file(logs / "params.yaml")
    env = ros_env(domain_id)
    timeout = 60.0 + FAULT_DURATION_S * 40.0
    log(f"{name}: stack of {len(spec.nodes)} nodes (lepex run's start order), ROS_DOMAIN_ID={domain_id}, lockstep, "
        f"{FAULT_DURATION_S:g} s; e-stop (/hydraulic_driver/estop) called at sim time {FAULT_ESTOP_AT_S:g} s")
    fault: dict = {"service": "/hydraulic_driver/estop", "service_type": "std_srvs/srv/Trigger",
                   "requested_at_sim_s": FAULT_ESTOP_AT_S}
    sim_ns = [-1]

    def estop_at_sim_time(monitor, procs) -> None:
        """Once sim time reaches FAULT_ESTOP_AT_S, call the driver's e-stop (from lepex run's monitor node)."""
        def on_clock(msg) -> None:
            sim_ns[0] = stamp_to_ns(msg.clock)

        monitor.node.create_subscription(Clock, "/clock", on_clock, CLOCK_QOS)
        monitor.node.create_subscription(JointState, MEASUREMENT_TOPIC, lambda _m: None,
                                         QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT), raw=True)
        client = monitor.node.create_client(Trigger, "/hydraulic_driver/estop")

        def spin_until(done, what: str) -> None:
            deadline = time.monotonic() + timeout
            while not done():
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{what} within {timeout:.0f} s")
                if dead := procs.dead():
                    raise RuntimeError(f"node(s) exited early: {dead}")
                monitor.executor.spin_once(timeout_sec=0.01)

        spin_until(lambda: client.service_is_ready() and sim_ns[0] >= FAULT_ESTOP_AT_S * 1e9,
                   "the driver's e-stop service and sim time 1 s")
        fault["called_at_sim_s"] = sim_ns[0] / 1e9
        future = client.call_async(Trigger.Request())
        spin_until(future.done, "the e-stop service did not answer")
        resp = future.result()
        fault["answered_at_sim_s"] = sim_ns[0] / 1e9
        fault["response"] = {"success": bool(resp.success), "message": resp.message}
        log(f"{name}: e-stop called at sim {fault['called_at_sim_s']:.3f} s, answered at sim "
            f"{fault['answered_at_sim_s']:.3f} s: success={resp.success} {resp.message!r}")

    driver_status, wall, exit_codes = run_stack(spec, params, env, logs, timeout, during=estop_at_sim_time)
    run = load_run(record)
    m = metrics_for_config(run, cfg, FAULT_DURATION_S)
    u = run.u_applied_V
    nonzero = np.flatnonzero(u != 0.0)
    safe_from = int(nonzero[-1]) + 1 if nonzero.size else 0     # u == 0 V on every sample from here on
    fault["valve_0V_from_sample"] = safe_from
    fault["valve_0V_from_t_s"] = float(run.t_s[safe_from]) if safe_from < run.n else None
    fault["samples_at_0V_after_estop"] = int(run.n - safe_from)
    m.update({"mode": "lockstep", "controller": "adaptive", "scenario": scenario.name,
              "duration_s": float(FAULT_DURATION_S), "wall_s": float(wall), "bag": str(record),
              "config": CONFIG, "exit_codes": exit_codes, "driver_diagnostics": driver_status,
              "warnings": list(run.warnings), "fault": fault})
    print(_summary_rows("fault run", m, RUN_SUMMARY_KEYS))
    log(f"{name}: valve at 0 V from sample {safe_from} (t = {fault['valve_0V_from_t_s']} s) to the end")
    (BAGS / f"{name}.metrics.json").write_text(json.dumps(m, indent=2, sort_keys=True, default=str) + "\n")
    bad = {n: c for n, c in exit_codes.items() if c not in (0, -2)}
    if bad:
        raise RuntimeError(f"nodes exited with {bad} (logs in {logs})")
    finish(name)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="+", choices=ALL, default=list(ALL), metavar="NAME",
                    help=f"make only these bags ({', '.join(ALL)})")
    ap.add_argument("--domain-id", type=int, default=160 + os.getpid() % 40,
                    help="ROS_DOMAIN_ID of the runs (default: 160 + pid % 40)")
    args = ap.parse_args(argv)
    for name in args.only:
        t0 = time.monotonic()
        clear(name)
        if name == FAULT:
            make_fault(name, args.domain_id)
        else:
            make_run(name, args.domain_id)
        log(f"{name}: done in {time.monotonic() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
