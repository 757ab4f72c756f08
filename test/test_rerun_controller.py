"""`lepex analyze --rerun controller` steps the controller node's own component (issue 12): the recorded
measurements, estimates and reference previews go in, in the recorder's log order, and what comes out
is what the node would have published."""
from __future__ import annotations

import numpy as np
import pytest

from lepex_ros import analysis
from lepex_ros.analysis.rerun import rerun_controller
from lepex_ros.core.params import load_config


@pytest.fixture(scope="module")
def cfg(repo_root):
    return load_config(repo_root / "config" / "paper_rig.yaml")


@pytest.fixture()
def run(repo_root):
    return analysis.load(repo_root / "bags" / "paper_lockstep")


def test_the_plain_rerun_reproduces_the_recorded_commands(run, cfg):
    s = rerun_controller(run, cfg, "paper").summary
    assert s["reproduced"] and s["n_rerun"] == len(run) and s["max_abs_diff_u_V"] <= 1e-12
    assert s["n_previews"] == run.topic_counts["/lepex/reference"] > 0
    assert s["n_safe_commands"] == 0 and s["controller_fault"] is None and s["n_commands_for_unrecorded_samples"] == 0


def test_a_reject_streak_is_answered_with_0_V_as_in_the_node(run, cfg):
    """5 implausible measurements in a row, max_consecutive_rejects 3 (default): the first three are
    not answered, the 4th and 5th get the safe 0 V, then the law goes on (restarted from the hold)."""
    run.fields["force_meas_N"][1200:1205] = 1e5
    res = rerun_controller(run, cfg, "paper")
    s = res.summary
    assert s["rejected_by_reason"] == {"out_of_range": 5} and s["n_safe_commands"] == 2
    u = res.fields["u_cmd_V"]
    assert not res.computed[1200:1203].any() and np.isnan(u[1200:1203]).all()
    assert res.computed[1203:1205].all() and (u[1203:1205] == 0.0).all()
    assert res.computed[1205] and u[1205] != 0.0


def test_a_recorded_leakage_level_is_judged_as_the_node_judges_it(run, cfg):
    """The bag's estimates carry the observer's leakage level (position[2]); a non-integer one and one
    beyond the controller's grid are rejected (out_of_range) as the node's parse rejects them, not
    truncated; a NaN (a bag from before the level) is no level."""
    assert np.all(run.fields["leakage_level"] == 0.0)
    run.fields["leakage_level"][1200] = 0.5
    run.fields["leakage_level"][1300] = 99.0
    run.fields["leakage_level"][1400:1410] = np.nan
    s = rerun_controller(run, cfg, "paper").summary
    assert s["rejected_by_reason"] == {"out_of_range": 2} and s["rejected_by_topic"] == {"estimate": 2}


def test_a_lost_preview_stretch_holds_or_waits_per_runout_mode(run, cfg, monkeypatch):
    """Without the recorded previews after t = 1 s the controller has no reference past the last
    one's end: `hold` answers those samples 0 V (counted as run-outs); `wait` leaves them unanswered."""
    import sys

    rr = sys.modules["lepex_ros.analysis.rerun"]        # (lepex_ros.analysis.rerun is also a function)

    logs, datas = rr._previews(run)
    cut = int(np.searchsorted(np.asarray(logs), int(run.fields["measurement_log_ns"][1000])))
    monkeypatch.setattr(rr, "_previews", lambda r: (logs[:cut], datas[:cut]))
    hold = rerun_controller(run, cfg, "paper", runout_mode="hold").summary
    wait = rerun_controller(run, cfg, "paper", runout_mode="wait").summary
    assert hold["n_preview_runouts"] > 1000 and hold["n_safe_commands"] >= hold["n_preview_runouts"]
    assert wait["n_preview_runouts"] == 0 and wait["n_rerun"] < 1300
