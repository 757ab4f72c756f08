"""``lepex bench --offline`` (issue 15, item 3): its figures are measured, its section is rewritten in place."""
from __future__ import annotations

import json

from lepex_ros.app.bench.offline import BEGIN, END, markdown_section, scalar_rtf, update_markdown
from lepex_ros.app.cli import main
from lepex_ros.core.params import load_config


def test_scalar_rtf_is_simulated_over_wall(repo_root):
    cfg = load_config(repo_root / "config" / "paper_rig.yaml")
    s = scalar_rtf(cfg, scenarios=("paper",), duration_s=0.2, repeats=3)["paper"]
    assert len(s["walls_s"]) == 3 and s["wall_s"] == sorted(s["walls_s"])[1]
    assert s["real_time_factor"] == 0.2 / s["wall_s"]


def test_markdown_section_is_replaced_and_the_rest_kept():
    r = {"when_utc": "t", "scalar": {"paper": {"duration_s": 10.0, "wall_s": 2.0, "real_time_factor": 5.0}},
         "engines": {"runs": 2, "run_duration_s": 1.0, "scenario": "robust", "dask_local_cluster_start_stop_s": 1.5,
                     "rows": [{"engine": "dask", "workers": 2, "batch": 1, "wall_s": 4.0, "plant_s_per_s": 0.5,
                               "same_numbers_as_first": True}]},
         "batch_loop": {"batch_sizes": [1, 8], "scenario": "robust", "duration_s": 0.2, "repeats": 2,
                        "rows": [{"integrator": "rk4", "substeps": 10, "plant_s_per_s": [0.81, 6.46]}]}}
    sec = markdown_section(r, "lepex bench --offline")
    assert "| `paper` | 10 | 2.000 | 5.00x |" in sec and "| dask | 2 | 1 | 4.00 | 0.50 | yes |" in sec
    assert "| integrator | sub-steps | B=1 | B=8 |" in sec and "| rk4 | 10 | 0.8 | 6.5 |" in sec
    text = update_markdown("# B\n\nhand-written\n", sec)
    assert text.startswith("# B\n\nhand-written\n") and BEGIN in text and END in text
    again = update_markdown(text.replace("5.00x", "OLD"), sec.replace("5.00x", "6.00x"))
    assert "hand-written" in again and "6.00x" in again and "OLD" not in again and again.count(BEGIN) == 1


def test_cli_quick_writes_json_and_section(repo_root, tmp_path):
    md = tmp_path / "B.md"
    md.write_text("# Benchmarks\n\nkept\n")
    js = tmp_path / "o.json"
    assert main(["bench", "--offline", "--quick", "--config", str(repo_root / "config" / "paper_rig.yaml"),
                 "--json", str(js), "--markdown", str(md)]) == 0
    doc = json.loads(js.read_text())
    assert set(doc["scalar"]) == {"paper", "robust"}
    b = doc["batch_loop"]
    assert b["batch_sizes"] == [1, 8] and [(r["integrator"], r["substeps"]) for r in b["rows"]] == [("rk4", 10), ("etd4", 3)]
    assert all(v > 0.0 for r in b["rows"] for v in r["plant_s_per_s"])
    rows = doc["engines"]["rows"]
    assert [(r["engine"], r["workers"], r["batch"]) for r in rows] == [("local", 1, 1), ("local", 2, 2), ("dask", 2, 2)]
    for r in rows:
        assert r["n_ok"] == 4 and r["same_numbers_as_first"] and r["plant_s_per_s"] == r["plant_s"] / r["wall_s"]
    assert rows[0]["distinct_errors"] == 4                   # the points differ (sensor-noise seeds)
    assert "kept" in md.read_text() and "lepex bench --offline --quick" in md.read_text()
