"""``lepex sweep``: grid file validation, results equal to direct runs, --jobs independence, failed points.

The runs are 0.3 s of simulated time (about 0.06 s of wall time each); the --jobs 2 tests start two
spawned worker processes (about 1 s).
"""
import contextlib
import csv
import dataclasses
import io
import json
from pathlib import Path

import numpy as np
import pytest

from lepex_ros.app.cli import main
from lepex_ros.core import sim
from lepex_ros.core.params import ParameterError, load_config
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.app.sweep import PointTask, load_grid, run_sweep

pytestmark = pytest.mark.timeout(120)

GRID_KEYS = ("controller.adaptation_gain", "controller.feedback_pole_slow_rad_s")
GAINS, POLES = (30.0, 300.0), (300.0, 1200.0)
FIXED = {"loop.eval_start_s": 0.1}
COMPARED = ("max_abs_error_N", "rms_error_N", "peak_abs_u_V")


@pytest.fixture(scope="module")
def rig(repo_root) -> Path:
    return repo_root / "config" / "paper_rig.yaml"


def _grid_text(rig, *, grid=None, extra="") -> str:
    grid = grid if grid is not None else (f"  {GRID_KEYS[0]}: [{GAINS[0]}, {GAINS[1]}]\n"
                                          f"  {GRID_KEYS[1]}: [{POLES[0]}, {POLES[1]}]\n")
    return (f"config: {rig}\nscenario: paper\ncontroller: adaptive\nduration_s: 0.3\n"
            f"fixed:\n  loop.eval_start_s: 0.1\n{extra}grid:\n{grid}")


@pytest.fixture
def grid_file(tmp_path, rig) -> Path:
    p = tmp_path / "grid.yaml"
    p.write_text(_grid_text(rig))
    return p


def _read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _direct(cfg, values: dict) -> dict:
    return sim.run_closed_loop(cfg.replace(**FIXED, **values), get_scenario("paper"), "adaptive",
                               duration_s=0.3).metrics


# --------------------------------------------------------------------------- parsing

def test_example_grid_is_valid(repo_root):
    spec = load_grid(repo_root / "config" / "sweep_example.yaml")
    assert spec.config_path == repo_root / "config" / "paper_rig.yaml"   # relative to the grid file
    assert spec.scenario == "paper" and spec.duration_s == 3.0
    assert len(spec.points) == np.prod(spec.shape) >= 4


def test_points_are_the_cartesian_product_first_key_slowest(grid_file):
    spec = load_grid(grid_file)
    assert spec.keys == list(GRID_KEYS)
    assert [tuple(p.values.values()) for p in spec.points] == [(g, p) for g in GAINS for p in POLES]
    assert [p.index for p in spec.points] == [1, 2, 3, 4]
    p = spec.points[1]
    assert p.cfg.controller.adaptation_gain == GAINS[0] and p.cfg.controller.feedback_pole_slow_rad_s == POLES[1]
    assert p.cfg.loop.eval_start_s == 0.1                                  # fixed applies to every point
    assert p.cfg.controller.K1 == 585.0                                    # the rest from the rig file


def test_relative_config_is_relative_to_the_grid_file(tmp_path, rig, monkeypatch):
    sub = tmp_path / "studies"
    sub.mkdir()
    (sub / "rig.yaml").write_text(rig.read_text())
    (sub / "g.yaml").write_text(_grid_text("rig.yaml"))
    monkeypatch.chdir(tmp_path)                                            # cwd has no rig.yaml
    assert load_grid(Path("studies/g.yaml")).config_path == Path("studies/rig.yaml")


BAD_GRIDS = {
    # name: (grid section or None, extra top-level text, replace (old, new) in the text, expected key, value text, words)
    "unknown key": ("  controller.K9: [1.0, 2.0]\n", "", None, "controller.K9", "1.0", ("unknown key", "schema key")),
    "nested group": ("  controller:\n    K1: [1.0]\n", "", None, "controller", "K1", ("unknown key", "group.key")),
    "out of range": ("  controller.K2: [24.0, -3.0]\n", "", None, "controller.K2", "-3.0",
                     ("out of range", "(1, 1e+06]")),
    "wrong type": ("  controller.neurons: [16, 2.5]\n", "", None, "controller.neurons", "2.5", ("wrong type", "integer")),
    "not a list": ("  controller.K1: 585.0\n", "", None, "controller.K1", "585.0", ("wrong type", "non-empty list")),
    "empty list": ("  controller.K1: []\n", "", None, "controller.K1", "[]", ("wrong type", "non-empty list")),
    "repeated value": ("  controller.K1: [500, 500.0]\n", "", None, "controller.K1", "500", ("repeated value",)),
    "empty grid": ("  {}\n", "", None, "grid", "{}", ("wrong type", "non-empty mapping")),
    "constraint": ("  controller.feedback_pole_slow_rad_s: [600.0, 5000.0]\n", "", None,
                   "controller.feedback_pole_slow_rad_s", "5000.0",
                   ("grid point 2 (controller.feedback_pole_slow_rad_s=5000)", "violates a constraint",
                    "<= controller.feedback_pole_fast_rad_s = 4000")),
    "constraint of a combination": (
        "  controller.feedback_pole_fast_rad_s: [4000.0, 1000.0]\n  controller.feedback_pole_slow_rad_s: [600.0, 2000.0]\n",
        "", None, "controller.feedback_pole_slow_rad_s", "2000.0",
        ("grid point 4 (controller.feedback_pole_fast_rad_s=1000, controller.feedback_pole_slow_rad_s=2000)",
         "violates a constraint")),
    "several invalid points": ("  controller.feedback_pole_slow_rad_s: [5000.0, 6000.0, 600.0]\n", "", None,
                               "controller.feedback_pole_slow_rad_s", "5000.0", ("2 of 3 points are invalid",)),
    "fixed unknown key": (None, "", ("loop.eval_start_s: 0.1", "loop.eval_begin_s: 0.1"), "loop.eval_begin_s", "0.1",
                          ("(fixed)", "unknown key")),
    "fixed out of range": (None, "", ("loop.eval_start_s: 0.1", "loop.eval_start_s: -1"), "loop.eval_start_s", "-1",
                           ("(fixed)", "out of range")),
    "fixed constraint": (None, "", ("loop.eval_start_s: 0.1", "controller.K2: 24\n  loop.delay_samples: 2\n"
                                    "  controller.feedforward: exact"),
                         "controller.feedforward", "'exact'", ("(fixed", "violates a constraint")),
    "key in fixed and grid": (None, "", ("loop.eval_start_s: 0.1", "controller.adaptation_gain: 1.0"),
                              "controller.adaptation_gain", "30.0", ("fixed and grid",)),
    "unknown top-level key": (None, "repeats: 3\n", None, "repeats", "3", ("unknown key", "top-level")),
    "bad scenario": (None, "", ("scenario: paper", "scenario: lab"), "scenario", "'lab'", ("'paper'", "'robust'")),
    "bad controller": (None, "", ("controller: adaptive", "controller: lqr"), "controller", "'lqr'", ("'pid'",)),
    "bad duration": (None, "", ("duration_s: 0.3", "duration_s: -2"), "duration_s", "-2", ("> 0",)),
    "bad reference": (None, "reference: 'sine:amplitude_N=abc'\n", None, "reference", "sine:amplitude_N=abc",
                      ("bad reference spec",)),
    "missing config file": (None, "", ("config: ", "config: nowhere/"), "config", "nowhere/", ("no such file",)),
}


@pytest.mark.parametrize("case", sorted(BAD_GRIDS))
def test_invalid_grid_is_refused_naming_file_key_and_value(tmp_path, rig, case):
    grid, extra, repl, key, value, words = BAD_GRIDS[case]
    text = _grid_text(rig, grid=grid, extra=extra)
    if repl:
        assert repl[0] in text
        text = text.replace(repl[0], repl[1], 1)
    path = tmp_path / "bad_grid.yaml"
    path.write_text(text)
    with pytest.raises(ParameterError) as err:
        load_grid(path)
    msg = str(err.value)
    assert str(path) in msg, msg
    assert err.value.key == key, msg
    assert f": {key}: " in msg and value in msg, msg
    assert "allowed: " in msg, msg
    for w in words:
        assert w in msg, (w, msg)


@pytest.mark.parametrize("text,words", [("scenario: paper\ngrid:\n\tcontroller.K1: [1.0]\n", ("YAML syntax error", "line 3")),
                                        ("- just\n- a list\n", ("wrong top-level type", "list")),
                                        ("scenario: paper\n", ("missing required key", "config"))])
def test_malformed_grid_file(tmp_path, text, words):
    path = tmp_path / "broken.yaml"
    path.write_text(text)
    with pytest.raises(ParameterError) as err:
        load_grid(path)
    msg = str(err.value)
    assert str(path) in msg
    for w in words:
        assert w in msg, (w, msg)


def test_refused_grid_runs_nothing_and_exits_2(tmp_path, rig, capsys, monkeypatch):
    path = tmp_path / "bad.yaml"
    path.write_text(_grid_text(rig, grid="  controller.K2: [24.0, 0.5]\n"))
    monkeypatch.setattr(sim, "run_closed_loop", lambda *a, **k: pytest.fail("a point ran"))
    out = tmp_path / "r.csv"
    assert main(["sweep", "--grid", str(path), "--jobs", "1", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "controller.K2" in err and "0.5" in err
    assert not out.exists()


def test_jobs_must_be_positive(grid_file, capsys):
    assert main(["sweep", "--grid", str(grid_file), "--jobs", "0", "--no-progress"]) == 2
    assert "--jobs" in capsys.readouterr().err


# --------------------------------------------------------------------------- running

@pytest.fixture(scope="module")
def direct(rig):
    """Metrics of the four points run directly with run_closed_loop."""
    cfg = load_config(rig)
    return {(g, p): _direct(cfg, {GRID_KEYS[0]: g, GRID_KEYS[1]: p}) for g in GAINS for p in POLES}


@pytest.fixture(scope="module")
def swept(tmp_path_factory, rig):
    """The CLI run with --jobs 1 and --jobs 2: {jobs: (csv rows, json doc, stdout, markdown)}."""
    d = tmp_path_factory.mktemp("sweep")
    grid = d / "grid.yaml"
    grid.write_text(_grid_text(rig))
    out = {}
    for jobs in (1, 2):
        csv_p, json_p, md_p = d / f"r{jobs}.csv", d / f"r{jobs}.json", d / f"r{jobs}.md"
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = main(["sweep", "--grid", str(grid), "--jobs", str(jobs), "--out", str(csv_p), "--json", str(json_p),
                       "--markdown", str(md_p), "--no-progress"])
        assert rc == 0
        out[jobs] = (_read_csv(csv_p), json.loads(json_p.read_text()), buf.getvalue(), md_p.read_text())
    return out


@pytest.mark.parametrize("jobs", [1, 2])
def test_csv_rows_equal_direct_runs(swept, direct, jobs):
    rows = swept[jobs][0]
    assert len(rows) == 4
    assert list(rows[0]) == ["point", *GRID_KEYS, "max_abs_error_N", "rms_error_N", "peak_abs_u_V", "wall_s",
                             "real_time_factor", "point_wall_s", "status", "error"]
    for i, row in enumerate(rows):
        assert int(row["point"]) == i + 1 and row["status"] == "ok" and row["error"] == ""
        m = direct[(float(row[GRID_KEYS[0]]), float(row[GRID_KEYS[1]]))]
        np.testing.assert_allclose([float(row[k]) for k in COMPARED], [m[k] for k in COMPARED], rtol=1e-12, atol=0)
        assert float(row["wall_s"]) > 0 and float(row["real_time_factor"]) > 0 and float(row["point_wall_s"]) > 0
    assert len({row["rms_error_N"] for row in rows}) == 4                   # the grid keys do change the runs


def test_jobs_1_and_2_give_identical_metrics(swept):
    (r1, j1, _, _), (r2, j2, _, _) = swept[1], swept[2]
    assert [{k: r[k] for k in ("point", *GRID_KEYS, *COMPARED)} for r in r1] == \
           [{k: r[k] for k in ("point", *GRID_KEYS, *COMPARED)} for r in r2]
    skip = {"wall_s", "real_time_factor", "compute_per_tick_median_s", "compute_per_tick_p99_s",
            "compute_fraction_of_budget"}
    for a, b in zip(j1["points"], j2["points"]):
        assert {k: v for k, v in a["metrics"].items() if k not in skip} == \
               {k: v for k, v in b["metrics"].items() if k not in skip}


def test_table_sorted_and_timing_reported(swept, direct):
    rows, doc, stdout, md = swept[2]
    assert md in stdout
    lines = [ln for ln in md.splitlines() if ln.startswith("| ") and not ln.startswith("| rank")]
    assert len(lines) == 4
    errors = [float(ln.split("|")[5]) for ln in lines]
    assert errors == sorted(errors)
    best = min(direct.values(), key=lambda m: m["max_abs_error_N"])
    assert doc["points"][doc["best_point"] - 1]["metrics"]["max_abs_error_N"] == best["max_abs_error_N"]
    assert "best: point" in stdout and "speed-up" in stdout and "total wall" in stdout
    assert doc["jobs"] == 2 and doc["n_points"] == 4 and doc["n_ok"] == 4 and doc["n_failed"] == 0
    assert doc["sum_point_wall_s"] == pytest.approx(sum(p["point_wall_s"] for p in doc["points"]))
    assert doc["speedup"] == pytest.approx(doc["sum_point_wall_s"] / doc["total_wall_s"])
    assert doc["grid"] == {GRID_KEYS[0]: list(GAINS), GRID_KEYS[1]: list(POLES)} and doc["fixed"] == FIXED


def test_failing_point_is_recorded_and_the_sweep_goes_on(grid_file, tmp_path, capsys, monkeypatch):
    real = sim.run_closed_loop

    def flaky(cfg, *a, **k):
        if cfg.controller.adaptation_gain == GAINS[1] and cfg.controller.feedback_pole_slow_rad_s == POLES[0]:
            raise FloatingPointError("diverged at t = 0.12 s")
        return real(cfg, *a, **k)

    monkeypatch.setattr(sim, "run_closed_loop", flaky)     # --jobs 1 runs the points in this process
    out = tmp_path / "r.csv"
    assert main(["sweep", "--grid", str(grid_file), "--jobs", "1", "--out", str(out), "--no-progress"]) == 0
    cap = capsys.readouterr()
    rows = _read_csv(out)
    assert [r["status"] for r in rows] == ["ok", "ok", "error", "ok"]
    assert rows[2]["error"] == "FloatingPointError: diverged at t = 0.12 s"
    assert rows[2]["max_abs_error_N"] == "" and float(rows[3]["max_abs_error_N"]) > 0
    assert "point 3" in cap.err and "diverged" in cap.err
    table = [ln for ln in cap.out.splitlines() if ln.startswith("| ") and not ln.startswith("| rank")]
    assert "error: FloatingPointError" in table[-1]                          # failed points sort last
    assert "3 ok, 1 failed" in cap.out


def test_failing_point_in_a_worker_process(grid_file):
    """A point whose run raises in a spawned worker (a config built past the validation) is recorded."""
    spec = load_grid(grid_file)
    good = spec.points[0]
    cfg = good.cfg
    bad_cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, delay_samples=2),
                                  controller=dataclasses.replace(cfg.controller, feedforward="exact"))
    bad = PointTask(2, {k: "x" for k in spec.keys}, bad_cfg, "paper", "adaptive", 0.3, None)
    spec = dataclasses.replace(spec, points=[good, bad, dataclasses.replace(spec.points[3], index=3)])
    rows, total, interrupted = run_sweep(spec, jobs=2, progress=False)
    assert not interrupted and total > 0
    assert [r["status"] for r in rows] == ["ok", "error", "ok"]
    assert rows[1]["error"].startswith("ValueError: controller.feedforward 'exact'")
    assert rows[1]["metrics"] == {} and rows[1]["point_wall_s"] > 0


def test_every_point_failing_exits_1(grid_file, capsys, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("boom")

    monkeypatch.setattr(sim, "run_closed_loop", boom)
    assert main(["sweep", "--grid", str(grid_file), "--jobs", "1", "--no-progress"]) == 1
    assert "0 ok, 4 failed" in capsys.readouterr().out
