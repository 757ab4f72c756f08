"""Where offline runs execute (issue 15, item 2): local vs dask, workers, batch size, chunks, --resume.

The campaigns are 3 samples x 4 variants of 0.3 s runs (a fraction of a second each); the dask runs
start a LocalCluster of 2 worker processes inside the command. ``--batch B`` > 1 runs a task's runs in
the vectorised batch loop (core/batch_loop.py, issue 15 item 1), equal to the scalar runs to float
rounding: its figures are compared to 1e-9 (relative and absolute), everything else exactly.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from lepex_ros.app.cli import main
from lepex_ros.app.engine import ChunkStore, EngineSpec, run_tasks

META_KEYS = ("wall_s", "workers", "engine", "scheduler", "batch", "chunks", "resumed_runs")


@pytest.fixture(scope="module", autouse=True)
def _batch_loop_from_two():
    """Batches of 2 and 3 go through the batch loop here (its default minimum, 16, is for speed); the
    variable reaches the pool's and dask's worker processes, started after it is set."""
    import os

    from lepex_ros.core.batch_loop import MIN_BATCH_ENV

    old = os.environ.get(MIN_BATCH_ENV)
    os.environ[MIN_BATCH_ENV] = "2"
    yield
    if old is None:
        del os.environ[MIN_BATCH_ENV]
    else:
        os.environ[MIN_BATCH_ENV] = old


@pytest.fixture(scope="module")
def box(shipped_box):
    return shipped_box


def _argv(rig, box, out: Path, *extra, seed: int = 11) -> list[str]:
    return ["campaign", "--config", str(rig), "--box", str(box), "--samples", "3", "--seed", str(seed),
            "--duration", "0.3", "--threshold", "60", "--no-progress", "--json", str(out / "c.json"),
            "--markdown", str(out / "c.md"), *extra]


def _campaign(rig, box, out: Path, *extra) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    assert main(_argv(rig, box, out, *extra)) == 0
    return json.loads((out / "c.json").read_text())


def _numbers(doc: dict) -> dict:
    return {k: v for k, v in doc.items() if k not in META_KEYS}


def assert_close(a, b, path: str = "") -> None:
    """``a == b`` with floats to 1e-9 (relative or absolute): the batch loop's rounding, nothing more."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            assert_close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list) and isinstance(b, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert b == pytest.approx(a, rel=1e-9, abs=1e-9), path
    else:
        assert a == b, path


@pytest.fixture(scope="module")
def runs(rig, box, tmp_path_factory):
    base = tmp_path_factory.mktemp("engine")
    return {
        "local_w1_b1": _campaign(rig, box, base / "a", "--workers", "1"),
        "dask_w2_b2": _campaign(rig, box, base / "b", "--engine", "dask", "--workers", "2", "--batch", "2"),
        "local_w2_b3": _campaign(rig, box, base / "c", "--workers", "2", "--batch", "3"),
    }


def test_numbers_do_not_depend_on_engine_workers_or_batch(runs):
    a, b, c = runs["local_w1_b1"], runs["dask_w2_b2"], runs["local_w2_b3"]
    assert (a["engine"], b["engine"], c["engine"]) == ("local", "dask", "local")
    assert (a["batch"], b["batch"], c["batch"]) == (1, 2, 3)
    assert_close(_numbers(a), _numbers(b))
    assert_close(_numbers(a), _numbers(c))
    assert len(a["rows"]) == 3 and all(r["max_abs_error_N"] is not None for r in a["rows"])


def test_batch_runs_share_the_vectorised_loop_and_equal_the_scalar_runs(rig, box, tmp_path, runs, monkeypatch):
    """In this process (--workers 1), --batch 12: the 12 runs (3 samples x 4 variants, one scenario and
    length) go through one BatchLoop of 12; the figures equal B = 1's to 1e-9."""
    import lepex_ros.core.batch_loop as bl

    sizes = []
    real = bl.run_batch_closed_loop

    def spy(elements):
        sizes.append(len(elements))
        return real(elements)

    monkeypatch.setattr(bl, "run_batch_closed_loop", spy)
    doc = _campaign(rig, box, tmp_path / "b12", "--workers", "1", "--batch", "12")
    assert sizes == [12]
    assert_close(_numbers(runs["local_w1_b1"]), _numbers(doc))


def test_parts_are_written_per_batch_and_hold_every_run(runs):
    d = Path(runs["local_w2_b3"]["chunks"])
    parts = sorted(d.glob("part-*.json"))
    assert len(parts) == 4                                   # 12 runs in batches of 3
    assert len(sorted(d.glob("part-*.csv"))) == 4 and not list(d.glob("*.tmp"))
    tasks = sorted(i for p in parts for i, _ in json.loads(p.read_text())["results"])
    assert tasks == list(range(12))
    header = (d / "part-00000.csv").read_text().splitlines()[0].split(",")
    assert header[:3] == ["task", "sample", "variant"] and "max_abs_error_N" in header


def test_resume_reads_finished_parts_and_runs_only_the_rest(rig, box, tmp_path, runs):
    out = tmp_path / "r"
    full = _campaign(rig, box, out, "--workers", "1", "--batch", "2")
    d = Path(full["chunks"])
    parts = sorted(d.glob("part-*.json"))
    assert len(parts) == 6                                   # 12 runs in batches of 2
    for p in parts[3:]:                                      # as if stopped after three batches
        p.unlink()
        p.with_suffix(".csv").unlink()
    # mark one kept result: if --resume re-ran it, the mark would be gone
    doc = json.loads(parts[0].read_text())
    i, r = doc["results"][0]
    assert (r["sample"], r["variant"]) == (full["rows"][0]["sample"], "full")
    r["rms_error_N"] = 12345.0
    parts[0].write_text(json.dumps(doc))
    (out / "c.json").unlink()
    resumed = _campaign(rig, box, out, "--workers", "1", "--batch", "2", "--resume")
    assert resumed["resumed_runs"] == 6
    assert resumed["rows"][0]["rms_error_N"] == 12345.0      # read back, not recomputed
    assert [r for r in resumed["rows"][1:]] == [r for r in full["rows"][1:]]
    assert len(sorted(d.glob("part-*.json"))) == 6           # the 6 missing runs: 3 new parts


def test_existing_parts_need_resume_and_the_same_campaign(rig, box, tmp_path, capsys):
    out = tmp_path / "x"
    _campaign(rig, box, out, "--workers", "1")
    assert main(_argv(rig, box, out, "--workers", "1")) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(_argv(rig, box, out, "--workers", "1", "--resume", seed=12)) == 2
    err = capsys.readouterr().err
    assert "different campaign" in err and "seed" in err


def test_small_batches_stay_scalar_by_default(rig, box, tmp_path, runs, monkeypatch):
    """Without the variable, groups under MIN_BATCH (16) run the scalar loop: --batch 9 equals B = 1 exactly."""
    from lepex_ros.core.batch_loop import MIN_BATCH, MIN_BATCH_ENV, min_batch

    monkeypatch.delenv(MIN_BATCH_ENV)
    assert min_batch() == MIN_BATCH == 16
    doc = _campaign(rig, box, tmp_path / "s9", "--workers", "1", "--batch", "9")
    assert _numbers(doc) == _numbers(runs["local_w1_b1"])
    monkeypatch.setenv(MIN_BATCH_ENV, "x")
    with pytest.raises(ValueError, match=MIN_BATCH_ENV):
        min_batch()


def test_engine_options_are_checked(rig, box, tmp_path, capsys):
    assert main(_argv(rig, box, tmp_path, "--batch", "0")) == 2
    assert "--batch" in capsys.readouterr().err
    assert main(_argv(rig, box, tmp_path, "--scheduler", "tcp://127.0.0.1:1")) == 2
    assert "--engine dask" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--engine"):
        EngineSpec("spark")


# --------------------------------------------------------------------------- run_tasks itself

def _square_or_stop(x: int) -> dict:
    if x == 5:
        raise KeyboardInterrupt
    return {"x": x, "y": x * x}


def _square(x: int) -> dict:
    return {"x": x, "y": x * x}


def test_an_interrupt_keeps_the_finished_batches_and_resume_completes(tmp_path):
    tasks = list(range(8))
    store = ChunkStore(tmp_path / "parts", {"what": "squares"}, ["x", "y"])
    got, interrupted = run_tasks(_square_or_stop, tasks, EngineSpec("local", 1, batch=2), store=store,
                                 done=store.open(resume=False), on_error=lambda t, e: {"x": t, "error": str(e)},
                                 progress=False)
    assert interrupted
    assert got[:4] == [{"x": i, "y": i * i} for i in range(4)] and got[4:] == [None] * 4
    store2 = ChunkStore(tmp_path / "parts", {"what": "squares"}, ["x", "y"])
    done = store2.open(resume=True)
    assert sorted(done) == [0, 1, 2, 3]
    got, interrupted = run_tasks(_square, tasks, EngineSpec("local", 1, batch=2), store=store2, done=done,
                                 on_error=lambda t, e: {"x": t, "error": str(e)}, progress=False)
    assert not interrupted and got == [{"x": i, "y": i * i} for i in range(8)]


def test_a_dying_worker_becomes_error_results_for_its_batch():
    got, interrupted = run_tasks(_exit_on_3, list(range(6)), EngineSpec("local", 2, batch=2),
                                 on_error=lambda t, e: {"x": t, "error": type(e).__name__}, progress=False)
    assert not interrupted
    assert got[2]["error"] == got[3]["error"] == "BrokenProcessPool"   # the batch (2, 3) lost its process
    # a broken pool fails the batches still pending too; none is lost or left without a result
    assert all(g == {"x": i, "y": i * i} or g == {"x": i, "error": "BrokenProcessPool"} for i, g in enumerate(got))


def _exit_on_3(x: int) -> dict:
    if x == 3:
        import os

        os._exit(3)
    return {"x": x, "y": x * x}


def test_sweep_on_dask_equals_local(repo_root, tmp_path):
    grid = tmp_path / "g.yaml"
    grid.write_text(f"config: {repo_root / 'config' / 'paper_rig.yaml'}\nscenario: paper\nduration_s: 0.3\n"
                    "grid:\n  controller.adaptation_gain: [30.0, 100.0]\n  controller.K2: [12.0, 24.0]\n")
    docs = {}
    for name, extra in (("local", ["--jobs", "1"]), ("dask", ["--engine", "dask", "--workers", "2", "--batch", "3"])):
        js = tmp_path / f"{name}.json"
        assert main(["sweep", "--grid", str(grid), "--no-progress", "--json", str(js), *extra]) == 0
        docs[name] = json.loads(js.read_text())
    skip = {"wall_s", "real_time_factor", "compute_per_tick_median_s", "compute_per_tick_p99_s",
            "compute_fraction_of_budget"}
    assert docs["dask"]["engine"] == "dask" and docs["dask"]["batch"] == 3
    # 4 points in batches of 3: the first three ran in one batch loop, the fourth alone (scalar)
    assert [p["metrics"].get("batch_size") for p in docs["dask"]["points"]] == [3, 3, 3, None]
    for a, b in zip(docs["local"]["points"], docs["dask"]["points"]):
        assert a["values"] == b["values"] and a["status"] == b["status"] == "ok"
        assert_close({k: v for k, v in a["metrics"].items() if k not in skip},
                     {k: v for k, v in b["metrics"].items() if k not in skip | {"batch_size"}})
