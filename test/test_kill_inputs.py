"""`kill -9` of the controller, the observer or the reference in a running realtime stack.

Outcome asserted for each, on the driver's ticks (no wall-clock bound: a stall of the machine makes
ticks fewer, never more): after the kill the valve holds, ramps monotonically to 0 V and stays at
0 V to the end of the run, reaching it within a bounded number of ticks (the command timeout plus
the ramp, plus what the victim leaves in flight: for the reference, the rest of its preview); the
driver names the input that went missing; the bag stays readable with every sample. Own
ROS_DOMAIN_ID per test, localhost discovery, every process stopped by PID.
"""
import os
import signal
import time

import numpy as np
import pytest

from lepex_ros.analysis.bagdata import MEASUREMENT_TOPIC, load_run
from lepex_ros.core.params import load_config
from lepex_ros.app.launch_spec import stack_spec
from lepex_ros.app.run import ros_env, run_stack

pytestmark = pytest.mark.timeout(240)
TIMEOUT_S = 0.05          # the watchdog hold of this test (longer than the default: no spontaneous trips here)
RAMP_S = 0.03
IN_FLIGHT_TICKS = 20      # commands the victim's last inputs still produce, the DDS queue, the tick that sees it
PREVIEW_S = 0.1           # force_reference's preview_horizon_s default: what the controller has when it dies
KILL_AFTER_SAMPLE = 800


@pytest.mark.parametrize("victim, missing", [
    ("force_controller", "/lepex/valve_command (force_controller): estimate and reference are current"),
    ("rbf_observer", "/lepex/estimate (rbf_observer)"),
    ("force_reference", "/lepex/reference (force_reference)"),
])
def test_kill_9_of_a_loop_node(repo_root, tmp_path, victim, missing):
    cfg = load_config(repo_root / "config" / "paper_rig.yaml")
    spec = stack_spec(cfg, scenario="paper", mode="realtime", duration_s=3.0, record_dir=tmp_path / "bag",
                      command_timeout_s=TIMEOUT_S)
    spec.node("hydraulic_driver").parameters["safe_ramp_s"] = RAMP_S
    params = spec.write_params_file(tmp_path / "params.yaml")
    env = ros_env(180 + (os.getpid() + ["force_controller", "rbf_observer", "force_reference"].index(victim)) % 5)
    killed = {}

    def kill(monitor, procs):
        # kill once the loop has run a while (the driver's 1 Hz diagnostics count its samples)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and int(monitor.driver_status.get("sample") or 0) < KILL_AFTER_SAMPLE:
            monitor.executor.spin_once(timeout_sec=0.05)
        procs.procs[victim].send_signal(signal.SIGKILL)
        killed["t"] = time.time_ns()

    status, _, codes = run_stack(spec, params, env, tmp_path / "logs", timeout_s=60.0, during=kill,
                                allow_exit={victim})
    assert codes[victim] == -signal.SIGKILL
    assert codes["hydraulic_driver"] == 0 and codes["bag_recorder"] == 0, codes
    named = status["missing_input"]
    if victim == "force_controller" and "/lepex/estimate (rbf_observer): newest" in named:
        # the overloaded separate-process loop (docs/BENCHMARKS.md, issue 11: ~183 % of 200 % CPU) can
        # leave the observer seconds behind; the driver then rightly names the estimate as behind too
        pass
    else:
        assert missing in named, named
    assert status["watchdog"] == "tripped" or status["finished"] == "true"

    run = load_run(tmp_path / "bag", required=[MEASUREMENT_TOPIC])   # readable, every sample recorded
    d = run.as_dict()
    assert len(run) == 3001 and run.complete
    stamps = run.samples                              # the driver's tick times (wall clock, ns)
    u = d["u_applied_V"]
    assert int(status["watchdog_trips"]) >= 1
    assert status["applied_voltage_V"] == "0" and status["finished"] == "true"
    first_after = int(np.searchsorted(stamps, killed["t"]))
    nonzero = np.flatnonzero(u != 0.0)
    safe_from = int(nonzero[-1]) + 1 if len(nonzero) else 0
    assert safe_from < len(u) - 500, "0 V to the end of the run, for hundreds of samples"
    bound = round((TIMEOUT_S + RAMP_S + (PREVIEW_S if victim == "force_reference" else 0.0)) * 1e3) + IN_FLIGHT_TICKS
    print(f"\n{victim}: 0 V {safe_from - first_after} ticks after the kill (bound {bound}); driver reaction "
          f"{status['watchdog_last_reaction_s']} s after the last command's arrival")
    assert safe_from - first_after <= bound, (safe_from - first_after, bound)
    # the way down: the last commands, then the held voltage, then a monotone ramp to 0 V
    tail = np.abs(u[first_after:safe_from])
    held_to = len(tail) - int(round(RAMP_S * 1e3)) - 1
    assert np.all(np.diff(tail[max(held_to, 0):]) <= 0.0), "a monotone ramp to 0 V"
