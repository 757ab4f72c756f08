"""Every bag shipped in bags/ is analysed, from the bag alone, to the metrics recorded beside it."""
import json
import math

import pytest

from lepex_ros.analysis import load
from lepex_ros.analysis.run_metrics import run_metrics
from ros_test_utils import diagnostics_keys

BAGS = ["paper_lockstep", "paper_realtime", "step_lockstep", "fault_estop", "wearer_lockstep"]
# what only the live run knew (wall time, process exit codes, the driver's last diagnostics, paths);
# duration_s: lepex run writes the requested duration, a realtime bag's stamps span more (missed deadlines)
NOT_FROM_BAG = {"wall_s", "exit_codes", "driver_diagnostics", "config", "bag", "controller", "scenario",
                "duration_s", "mode", "fault", "warnings"}


@pytest.mark.parametrize("name", BAGS)
def test_shipped_bag_reproduces_its_recorded_metrics(repo_root, name):
    recorded = json.loads((repo_root / "bags" / f"{name}.metrics.json").read_text())
    run = load(repo_root / "bags" / name)
    eval_start = recorded["eval_start_s"]
    got = run_metrics(run, eval_start_s=eval_start)
    # a realtime run's JSON gives the driver's own late ratio and latency (what the bag cannot know)
    # and the bag's, which must reproduce, under recorder_view
    recorded = {**recorded, **recorded.get("recorder_view", {})}
    skip = NOT_FROM_BAG | ({"latency_source"} if "recorder_view" in recorded else set())
    compared = 0
    for key, want in recorded.items():
        if key in skip or key not in got:
            continue
        have = got[key]
        if isinstance(want, float) and isinstance(have, float):
            assert have == pytest.approx(want, rel=1e-12, abs=1e-12) or (math.isnan(want) and math.isnan(have)), key
        else:
            assert have == want, key
        compared += 1
    assert compared >= 20
    assert run.complete


def test_fault_bag_holds_the_safe_state_after_the_estop(repo_root):
    recorded = json.loads((repo_root / "bags" / "fault_estop.metrics.json").read_text())
    run = load(repo_root / "bags" / "fault_estop")
    first = int(recorded["fault"]["valve_0V_from_sample"])
    # e-stop called when /clock reached 1.0 s; served between two lockstep samples, so it lands a few
    # samples later, which differs from one making to the next (bags/make_sample_bags.py, bags/README.md)
    assert 1001 <= first <= 1005, first
    assert (run.u_applied_V[first:] == 0.0).all()
    assert (run.u_applied_V[:first] != 0.0).all()


def test_the_wearer_bag_carries_the_measured_acceleration_the_nodes_used(repo_root):
    """wearer_lockstep: every measurement carries the kinematic filter's x_c'' (effort[1]); the node
    re-runs reproduce the recorded estimate and command from the bag with it, not without it."""
    import numpy as np

    from lepex_ros.analysis.rerun import rerun
    from lepex_ros.core.params import load_config

    run = load(repo_root / "bags" / "wearer_lockstep")
    cfg = load_config(repo_root / "config" / "paper_rig.yaml")
    acc = run.fields["cylinder_accel_m_s2"]
    assert np.isfinite(acc).all() and np.ptp(acc) > 0.5, (np.ptp(acc), acc[:5])
    assert all(rerun(run, c, cfg, "wearer").reproduced for c in ("observer", "controller"))
    assert np.isnan(load(repo_root / "bags" / "paper_lockstep").fields["cylinder_accel_m_s2"]).all()


def test_readme_spans_match_the_bags_metadata(repo_root):
    # bags/README.md's "bag log span" column is each bag's metadata.yaml duration (to 0.05 s)
    import re

    import yaml
    text = (repo_root / "bags" / "README.md").read_text()
    rows = re.findall(r"^\| `([a-z_]+)/` \| \w+ \| [^|]+ \| ([0-9.]+) s \|", text, flags=re.M)
    assert len(rows) >= 4
    for name, span in rows:
        meta = yaml.safe_load((repo_root / "bags" / name / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        assert abs(meta["duration"]["nanoseconds"] / 1e9 - float(span)) <= 0.05, (name, span)


def test_shipped_bags_carry_the_diagnostics_keys_the_nodes_publish_now(repo_root, tmp_path):
    # a fresh lockstep run of today's nodes against the shipped paper_lockstep bag (same command,
    # shorter): every node's status carries the same keys, so the bags are not older than the code
    import os

    from lepex_ros.app.cli import main
    argv = ["run", "--config", str(repo_root / "config" / "paper_rig.yaml"), "--scenario", "paper", "--duration", "0.3",
            "--mode", "lockstep", "--record", str(tmp_path / "bag"), "--domain-id", str(150 + os.getpid() % 10)]
    assert main(argv) == 0
    now = diagnostics_keys(tmp_path / "bag")
    assert {"rbf_observer", "force_controller", "force_reference"} <= set(now) and len(now) >= 5, sorted(now)
    for name in BAGS:
        shipped = diagnostics_keys(repo_root / "bags" / name)
        for status, keys in now.items():
            assert status in shipped, f"bags/{name}: no /diagnostics status {status!r} (re-record: bags/make_sample_bags.py)"
            assert shipped[status] >= keys, \
                f"bags/{name}: {status} lacks {sorted(keys - shipped[status])} (re-record: bags/make_sample_bags.py)"
