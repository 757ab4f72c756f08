"""The full stack on the rig emulator over real ROS 2 topics: ``lepex run --backend daq --device emulated``.

Every run is a `lepex run` (its own ROS_DOMAIN_ID, localhost-only discovery, every process, the
emulator included, stopped by PID). Outcomes are read from the bag, the driver's last
/diagnostics and the emulator's per-scan record (what the plant really got).
"""
import json
import os

import numpy as np
import pytest

from lepex_ros.analysis.bagdata import load_run
from lepex_ros.app.cli import main
from lepex_ros.core.params import load_config, yaml_load
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.core.sim import run_closed_loop
from lepex_ros.daq.calibration import INPUTS, default_daq_config_path, load_daq_config
from lepex_ros.daq.emulator import load_log
from lepex_ros.daq.faults import SensorFaultDetector

pytestmark = pytest.mark.timeout(300)
FAULT_AT = 1200


def _domain(offset: int) -> int:
    return 160 + (os.getpid() + offset) % 20


def daq_run(repo_root, out, *extra, scenario="robust", duration=3.0, mode="lockstep", offset=0):
    argv = ["run", "--config", str(repo_root / "config" / "paper_rig.yaml"), "--scenario", scenario,
            "--duration", str(duration), "--mode", mode, "--backend", "daq", "--device", "emulated",
            "--record", str(out / "bag"), "--json", str(out / "m.json"), "--domain-id", str(_domain(offset)), *extra]
    assert main(argv) == 0
    m = json.loads((out / "m.json").read_text())
    return m, load_log(m["emulator_log"])


def test_lockstep_tracking_within_1_5x_of_the_sim_backend(repo_root, tmp_path):
    m, log = daq_run(repo_root, tmp_path)
    cfg = load_config(repo_root / "config" / "paper_rig.yaml")
    sim = run_closed_loop(cfg, get_scenario("robust"), "adaptive", duration_s=3.0).metrics   # = lockstep sim backend
    assert m["emulator_true_max_abs_error_N"] <= 1.5 * sim["max_abs_error_N"], (m["emulator_true_max_abs_error_N"],
                                                                                 sim["max_abs_error_N"])
    assert m["error_source"] == "measurement", "a rig publishes no truth"
    # the bumpless start (the emulator at rest at 0 V, 316 N; the previews blend from the first measured
    # force into the profile over loop.start_blend_s): the whole run, t >= 0, against the reference
    # the controller was given (the recorded previews); 124.9 N before, 1.10 N measured after
    assert m["max_abs_error_all_N"] <= 5.0, m["max_abs_error_all_N"]
    assert m["emulator_true_max_abs_error_all_N"] <= 5.0, m["emulator_true_max_abs_error_all_N"]
    d = m["driver_diagnostics"]
    assert d["backend"] == "daq" and d["device"].startswith("emulated:") and d["sensor_fault"] == "none"
    assert m["emulator_scans"] == 3001 and m["late_command_ratio"] == 0.0
    assert all(c == 0 for c in m["exit_codes"].values()), m["exit_codes"]
    run = load_run(m["bag"])
    assert not run.has_truth and len(run) == 3001
    assert run.fields["ref_N"][0] == run.fields["force_meas_N"][0]       # the first preview starts there
    assert abs(run.fields["force_meas_N"][0] - 316.25) < 2.0


@pytest.mark.parametrize("spec, kind, channel, budget", [
    (f"open:pressure_B@{FAULT_AT}", "rail", "pressure_B", 2),
    (f"spike:pressure_A@{FAULT_AT}=8e6", "rate", "pressure_A", 2),
    (f"drop@{FAULT_AT}", "missed", "device", 2),
    (f"stuck:pressure_A@{FAULT_AT}", "frozen", "pressure_A", 26),     # seen after frozen_samples = 25
])
def test_injected_fault_through_the_stack(repo_root, tmp_path, spec, kind, channel, budget):
    m, log = daq_run(repo_root, tmp_path, "--fault", spec, duration=1.6, offset=1 + ["rail", "rate", "missed", "frozen"].index(kind))
    fault = m["driver_diagnostics"]["sensor_fault"]
    assert fault.startswith(f"sensor fault ({kind}): {channel} "), fault
    detected = int(fault.rsplit("at sample ", 1)[1])
    assert FAULT_AT <= detected < FAULT_AT + budget
    safe = (log["valve_applied_V"] == 0.0) & (log["valve_enable"] == 0) & (log["pump_enable"] == 0)
    first_safe = FAULT_AT + int(np.argmax(safe[FAULT_AT:]))
    assert first_safe - FAULT_AT <= budget and safe[first_safe:].all(), first_safe
    assert not safe[100:FAULT_AT].any()
    run = load_run(m["bag"]).as_dict()
    assert (run["u_applied_V"][detected + 1:] == 0.0).all(), "every later measurement reports 0 V"
    assert m["exit_codes"]["hydraulic_driver"] == 0


def test_realtime_wall_clock_fault_goes_safe_at_the_scan_that_shows_it(repo_root, tmp_path):
    """Wall-clock emulator, realtime driver: an open wire is named at the sample whose scan showed it,
    and the safe state (valve 0 V, valve and pump enables low) is written before the next scan.

    Judged in scans, from the emulator's record of what the plant got, never against the wall
    clock (the machine stalls for milliseconds now and then; how long the reaction took is printed,
    and measured by `lepex bench`). Row i of the record is the driver's i-th scan, i.e. sample i; a
    digital write is logged with the number the next scan will at least have. The scan timeout is
    widened to its maximum, and the run's give-up time too, so that a stall of this loaded 2-core
    machine is not taken for a missed scan (and a slow run for a hung one) first: neither is what
    this test is about."""
    daq = yaml_load((repo_root / "config" / "rig_daq.yaml").read_text())
    daq["device"]["read_timeout_s"] = 1.0
    daq_file = tmp_path / "rig_daq.yaml"
    daq_file.write_text(json.dumps(daq))
    m, log = daq_run(repo_root, tmp_path, "--daq-config", str(daq_file), "--fault", "open:pressure_B@1000",
                     "--set", "loop.eval_start_s=0.5", "--timeout", "240", duration=1.5, mode="realtime", offset=11)
    d = m["driver_diagnostics"]
    fault = d["sensor_fault"]
    assert fault.startswith("sensor fault (rail): pressure_B "), fault
    assert d["timing"].startswith("clock_nanosleep")
    seen = int(np.flatnonzero(log["scan"] >= 1000)[0])          # the first scan with the open wire (row = sample)
    detected = int(fault.rsplit("at sample ", 1)[1])
    assert detected == seen, (detected, seen, "the fault is named at the sample whose scan showed it")
    enabled = (log["valve_enable"] == 1) & (log["pump_enable"] == 1)
    assert enabled[:seen + 1].all(), ("something made the rig safe before the scan that showed the fault",
                                      int(np.argmin(enabled)), d.get("limit_fault"), d.get("estop"))
    # the safe state is written after that scan and before the next one: the enables drop ...
    drop = [(scan, t) for t, scan, e in zip(log["event_time_s"], log["event_scan"], log["event"])
            if e == "digital valve_enable=0 pump_enable=0"]
    assert drop, list(log["event"])
    drop_scan, drop_t = drop[0]
    assert log["scan"][seen] < drop_scan <= log["scan"][seen + 1], (drop_scan, log["scan"][seen:seen + 2])
    # ... and from the next scan on, for the rest of the run, the plant gets 0 V with both enables low
    # (the D/A at its 0 V code, within one count)
    later = slice(seen + 1, None)
    assert len(log["scan"][later]) > 100
    assert not enabled[later].any() and (log["valve_applied_V"][later] == 0.0).all()
    assert (np.abs(log["dac_V"][later]) <= 20.0 / 65535).all()
    print(f"\nopen wire seen at scan {int(log['scan'][seen])} (sample {seen}); enables low before scan "
          f"{int(drop_scan)}; wall clock from that scan to the write (diagnostic only): "
          f"{(drop_t - log['wall_time_s'][seen]) * 1e3:.2f} ms")


def test_a_late_scan_is_no_spike():
    """The rate check divides a change by the time that passed since the previous good scan: on a
    wall-clock device a realtime tick that comes late finds the plant further on (a stall of the
    machine is no sensor fault), while a change too fast for the periods that passed is still one.
    (Seen in the realtime test above before the fix: 'cylinder_position implausible rate of change
    (2.59 m/s > max_rate 2)' at sample 3, a startup stall of a few ms taken for a spike.)"""
    daq = load_daq_config(default_daq_config_path())
    T = 1e-3
    cal = [daq.inputs[n] for n in INPUTS]
    x0 = [0.5 * (c.physical_min + c.physical_max) for c in cal]
    i = list(INPUTS).index("cylinder_position")
    x1 = list(x0)
    x1[i] += 2.5 * cal[i].max_rate * T                 # 2.5x the plausible change in one period
    volts = [[c.to_volts(x) for c, x in zip(cal, xs)] for xs in (x0, x1)]

    def second_scan(elapsed_s):
        det = SensorFaultDetector(daq, T)
        assert det.check(0, volts[0], x0) is None
        return det.check(1, volts[1], x1, elapsed_s)

    assert second_scan(3 * T) is None                  # the scan came 3 periods after the previous one
    for elapsed_s in (None, T, 0.5 * T):               # one period (or no time known): a spike
        fault = second_scan(elapsed_s)
        assert fault is not None and (fault.kind, fault.channel, fault.sample) == ("rate", "cylinder_position", 1)
