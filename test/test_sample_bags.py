"""Every bag shipped in bags/ is analysed, from the bag alone, to the metrics recorded beside it."""
import json
import math

import pytest

from lepex_ros.analysis import load
from lepex_ros.analysis.run_metrics import run_metrics

BAGS = ["paper_lockstep", "paper_realtime", "step_lockstep", "fault_estop"]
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
    compared = 0
    for key, want in recorded.items():
        if key in NOT_FROM_BAG or key not in got:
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
    assert first == 1001   # e-stop called when /clock reached 1.0 s
    assert (run.u_applied_V[first:] == 0.0).all()
    assert (run.u_applied_V[:first] != 0.0).all()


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
