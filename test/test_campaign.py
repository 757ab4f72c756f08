"""`lepex campaign` (issue 13, item 2): the box file, sampling, reproducibility, the JSON and its figures.

A tiny campaign (3 samples, 0.5 s per run: the whole run is the evaluation window, start-up transient
included) runs three times: --workers 1, --workers 2 and --workers 2 again; the numbers must agree.
"""
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from lepex_ros.app.campaign import ABLATIONS, VARIANTS, draw_samples, load_box, quantiles
from lepex_ros.app.cli import main
from lepex_ros.core.mismatch import Mismatch, apply
from lepex_ros.core.params import ParameterError, load_config
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.core.sim import run_closed_loop

ISSUE_KEYS = ("samples", "seed", "threshold_N", "success_ratio", "max_abs_error_N", "rms_error_N", "worst", "ablations")
TIMING_KEYS = ("wall_s", "workers", "engine", "scheduler", "batch", "chunks", "resumed_runs")


def _campaign(rig, box, out: Path, workers: int, *extra) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    argv = ["campaign", "--config", str(rig), "--box", str(box), "--samples", "3", "--seed", "11",
            "--duration", "0.5", "--threshold", "2", "--workers", str(workers), "--no-progress",
            "--json", str(out / "c.json"), "--markdown", str(out / "c.md"), *extra]
    assert main(argv) == 0
    return json.loads((out / "c.json").read_text())


@pytest.fixture(scope="module")
def runs(rig, shipped_box, tmp_path_factory):
    base = tmp_path_factory.mktemp("campaign")
    return {name: _campaign(rig, shipped_box, base / name, w) for name, w in (("w1", 1), ("w2", 2), ("w2b", 2))}


def _numbers(doc: dict) -> dict:
    return {k: v for k, v in doc.items() if k not in TIMING_KEYS}


# --------------------------------------------------------------------------- the shipped box

def test_shipped_box_is_at_least_as_wide_as_the_issue(shipped_box):
    box = load_box(shipped_box)
    dims = {d.key: d for d in box.dims}
    need = {"model_scale.bulk_modulus_Pa": (0.5, 1.5), "model_scale.flow_gain_m3_per_s_A": (0.7, 1.5),
            "model_scale.flow_pressure_coeff_m3_per_s_Pa": (0.25, 4.0), "model_scale.leakage_m3_per_s_Pa": (0.25, 4.0),
            "model_scale.valve_time_constant_s": (0.7, 2.0), "model_scale.valve_gain_A_per_V": (0.7, 1.3),
            "truth_scale.mass_kg": (0.5, 3.0)}
    own = get_scenario(box.scenario).model_scale     # the factors compose with the scenario's own errors
    for key, (lo, hi) in need.items():
        section, name = key.split(".", 1)
        f = own.get(name, 1.0) if section == "model_scale" else 1.0
        # the model/truth ratios the samples get, and the factors on their own (the box before 2026-12-24)
        assert dims[key].lo * f <= lo * (1 + 1e-3) and dims[key].hi * f >= hi * (1 - 1e-3), (key, "composed")
        assert dims[key].lo <= lo and dims[key].hi >= hi, key
    f = dims["truth_set.coulomb_friction_N"]
    cfg_friction = load_config(shipped_box.parent / "paper_rig.yaml").plant.coulomb_friction_N
    assert f.hi - cfg_friction >= 300.0 and f.lo <= cfg_friction     # up to 300 N the model does not know
    assert box.scenario == "robust_kinematic" and len(box.references) >= 2 and box.noise_seeds is not None
    assert {d.dist for d in box.dims} == {"uniform", "log-uniform"}


def test_sampling_is_seeded_latin_hypercube_within_the_box(shipped_box):
    box = load_box(shipped_box)
    a, b, c = draw_samples(box, 16, 5), draw_samples(box, 16, 5), draw_samples(box, 16, 6)
    assert a == b and a != c
    for j, d in enumerate(box.dims):
        values = np.array([s.factors[d.key] for s in a])
        assert np.all(values >= d.lo) and np.all(values <= d.hi), d.key
        # Latin hypercube: one sample in each of the 16 strata of every dimension
        u = (np.log(values / d.lo) / np.log(d.hi / d.lo)) if d.dist == "log-uniform" else (values - d.lo) / (d.hi - d.lo)
        assert sorted(np.floor(u * 16).astype(int).tolist()) == list(range(16)), d.key
    assert {s.reference for s in a} <= set(box.references)
    assert all(box.noise_seeds[0] <= s.noise_seed <= box.noise_seeds[1] for s in a)


def test_sample_mismatch_maps_the_sections(shipped_box, rig):
    cfg = load_config(rig)
    s = draw_samples(load_box(shipped_box), 1, 3)[0]
    mm = s.mismatch(cfg)
    assert mm.model_scale["bulk_modulus_Pa"] == s.factors["model_scale.bulk_modulus_Pa"]
    assert mm.truth_set["mass_kg"] == cfg.plant.mass_kg * s.factors["truth_scale.mass_kg"]
    assert mm.truth_set["coulomb_friction_N"] == s.factors["truth_set.coulomb_friction_N"]
    assert "mass_kg" not in mm.model_scale


@pytest.mark.parametrize("body, key, problem", [
    ({"model_scale": {"nope": {"range": [1, 2]}}}, "model_scale.nope", "unknown field"),
    ({"model_scale": {"mass_kg": {"range": [0, 2]}}}, "model_scale.mass_kg.range", "out of range"),
    ({"model_scale": {"mass_kg": {"range": [2, 1]}}}, "model_scale.mass_kg.range", "invalid value"),
    ({"model_scale": {"mass_kg": {"range": [1, 2], "dist": "normal"}}}, "model_scale.mass_kg.dist", "not an allowed"),
    ({"model_scale": {"mass_kg": [1, 2]}}, "model_scale.mass_kg", "wrong type"),
    ({"truth_set": {"mass_kg": {"range": [1, 2000]}}}, "truth_set.mass_kg.range", "out of range"),
    ({"truth_set": {"mass_kg": {"range": [1, 2]}}, "truth_scale": {"mass_kg": {"range": [1, 2]}}},
     "truth_set.mass_kg", "repeated field"),
    ({"model_scale": {"mass_kg": {"range": [1, 2]}}, "references": ["bogus"]}, "references", "unknown reference kind"),
    ({"model_scale": {"mass_kg": {"range": [1, 2]}}, "noise_seeds": [5, 1]}, "noise_seeds", "wrong type"),
    ({"model_scale": {"mass_kg": {"range": [1, 2]}}, "extra": 1}, "extra", "unknown key"),
    ({}, "model_scale", "missing required key"),
])
def test_bad_box_is_refused_naming_key(tmp_path, body, key, problem):
    path = tmp_path / "box.yaml"
    path.write_text(yaml.safe_dump(body))
    with pytest.raises(ParameterError) as ei:
        load_box(path)
    msg = str(ei.value)
    assert msg.startswith(str(path)) and f": {key}: " in msg and problem in msg, msg


def test_box_corner_refused_on_the_config_exits_2(tmp_path, rig, capsys):
    path = tmp_path / "box.yaml"       # a valid factor, but 1.517e9 x 100 Pa is beyond the schema's 1e11
    path.write_text(yaml.safe_dump({"model_scale": {"bulk_modulus_Pa": {"range": [1.0, 100.0]}}}))
    assert main(["campaign", "--config", str(rig), "--box", str(path), "--samples", "2", "--seed", "1",
                 "--json", str(tmp_path / "c.json"), "--markdown", str(tmp_path / "c.md")]) == 2
    err = capsys.readouterr().err
    assert "model_scale.bulk_modulus_Pa = 100" in err and "bulk_modulus_Pa" in err
    assert not (tmp_path / "c.json").exists()


def test_quantiles_with_unstable_runs():
    assert quantiles([1.0, 2.0, 3.0, 4.0, 5.0]) == {"p50": 3.0, "p95": float(np.percentile([1, 2, 3, 4, 5], 95)),
                                                    "max": 5.0}
    q = quantiles([1.0, 2.0, None])         # an unstable run counts as +inf, written as null
    assert q["p50"] == 2.0 and q["p95"] is None and q["max"] is None


# --------------------------------------------------------------------------- a tiny campaign

def test_keys_and_rows(runs):
    doc = runs["w1"]
    for key in ISSUE_KEYS:
        assert key in doc, key
    assert doc["samples"] == 3 and doc["seed"] == 11 and doc["threshold_N"] == 2.0
    assert set(doc["max_abs_error_N"]) == {"p50", "p95", "max"} == set(doc["rms_error_N"])
    assert set(doc["worst"]) >= {"factors", "max_abs_error_N", "command"}
    assert set(doc["ablations"]) == set(ABLATIONS)
    for name, ab in doc["ablations"].items():
        for key in ("success_ratio", "max_abs_error_N", "rms_error_N", "worst"):
            assert key in ab, (name, key)
    assert len(doc["rows"]) == 3
    for row in doc["rows"]:
        assert set(row) >= {"factors", "max_abs_error_N", "rms_error_N", "stable", "saturated", "success",
                            "model_scale", "truth_set", "reference", "noise_seed", "ablations"}
        assert len(row["factors"]) == 8


def test_success_ratio_and_figures_from_rows(runs):
    doc = runs["w1"]
    for variant in VARIANTS:
        rows = doc["rows"] if variant == "full" else [r["ablations"][variant] for r in doc["rows"]]
        fig = doc if variant == "full" else doc["ablations"][variant]
        success = [r["stable"] and not r["saturated"] and r["max_abs_error_N"] is not None
                   and r["max_abs_error_N"] <= doc["threshold_N"] for r in rows]
        assert [r["success"] for r in rows] == success
        assert fig["success_ratio"] == sum(success) / len(rows)
        errs = [math.inf if r["max_abs_error_N"] is None else r["max_abs_error_N"] for r in rows]
        if all(map(math.isfinite, errs)):
            assert fig["max_abs_error_N"]["p50"] == pytest.approx(float(np.percentile(errs, 50)), rel=1e-12)
            assert fig["max_abs_error_N"]["p95"] == pytest.approx(float(np.percentile(errs, 95)), rel=1e-12)
            assert fig["max_abs_error_N"]["max"] == max(errs)
            rms = [r["rms_error_N"] for r in rows]
            assert fig["rms_error_N"]["p50"] == pytest.approx(float(np.percentile(rms, 50)), rel=1e-12)
        worst = int(np.argmax(errs))
        assert fig["worst"]["sample"] == doc["rows"][worst]["sample"]
        assert fig["worst"]["factors"] == doc["rows"][worst]["factors"]
    # the threshold (2 N on 0.5 s runs; measured 2.95, 0.46, 3.43 N since the rate start) splits these 3
    # samples: both outcomes occur
    assert 0.0 < doc["success_ratio"] < 1.0, [r["max_abs_error_N"] for r in doc["rows"]]


def test_full_against_each_ablation_counts_from_the_rows(runs):
    """`full_against_it`: on how many samples the full design's max |error| is worse than the ablation's
    (at all, by more than 10 %, by more than 0.1 N) and the worst ratio, recomputed from the rows."""
    doc = runs["w1"]
    for name in ABLATIONS:
        p = doc["ablations"][name]["full_against_it"]
        a = np.array([r["max_abs_error_N"] for r in doc["rows"]])
        b = np.array([r["ablations"][name]["max_abs_error_N"] for r in doc["rows"]])
        assert p["worse"] == int((a > b).sum()) and p["worse_by_10_percent"] == int((a > 1.1 * b).sum())
        assert p["worse_by_0.1_N"] == int((a > b + 0.1).sum())
        j = int(np.argmax(a / b))
        assert p["worst_ratio"] == pytest.approx(float(a[j] / b[j]), rel=1e-12)
        assert p["worst_ratio_sample"] == doc["rows"][j]["sample"]
        a_rms = np.array([r["rms_error_N"] for r in doc["rows"]])
        b_rms = np.array([r["ablations"][name]["rms_error_N"] for r in doc["rows"]])
        assert p["worse_in_max_and_rms"] == int(((a > b) & (a_rms > b_rms)).sum())
        want = float(b_rms[a > b].max()) if (a > b).any() else None
        assert p["worse_where_ablation_rms_below_N"] == (pytest.approx(want, rel=1e-12) if want is not None else None)
    # observer_nn_off is the default (the observer NN is off): identical, never worse
    same = doc["ablations"]["observer_nn_off"]["full_against_it"]
    assert same["worse"] == 0 and same["worst_ratio"] == 1.0
    assert same["worse_in_max_and_rms"] == 0 and same["worse_where_ablation_rms_below_N"] is None


def test_noise_seed_offset_moves_only_the_noise(runs, rig, shipped_box, tmp_path, capsys):
    """--noise-seed-offset K: the same draws (factors, references), every noise seed + K, other figures;
    refused when negative."""
    doc = _campaign(rig, shipped_box, tmp_path / "k", 1, "--noise-seed-offset", "1000")
    base = runs["w1"]
    assert doc["noise_seed_offset"] == 1000 and base["noise_seed_offset"] == 0
    for r, r0 in zip(doc["rows"], base["rows"]):
        assert r["factors"] == r0["factors"] and r["reference"] == r0["reference"]
        assert r["noise_seed"] == r0["noise_seed"] + 1000
    assert [r["max_abs_error_N"] for r in doc["rows"]] != [r["max_abs_error_N"] for r in base["rows"]]
    assert "Noise seeds: the box's + 1000" in (tmp_path / "k" / "c.md").read_text()
    argv = ["campaign", "--config", str(rig), "--box", str(shipped_box), "--samples", "2", "--seed", "1",
            "--noise-seed-offset", "-1", "--json", str(tmp_path / "x.json"), "--markdown", str(tmp_path / "x.md")]
    assert main(argv) == 2
    assert "--noise-seed-offset: got -1" in capsys.readouterr().err


def test_reproducible_for_a_seed_and_any_workers(runs):
    assert _numbers(runs["w1"]) == _numbers(runs["w2"]) == _numbers(runs["w2b"])
    assert runs["w2"]["workers"] == 2 and runs["w1"]["workers"] == 1


def test_a_row_equals_lepex_sim_of_its_command(runs, rig):
    """A row's figures are those of the `lepex sim` run its draws describe (the model really changes)."""
    doc = runs["w1"]
    cfg = load_config(rig)
    row = doc["rows"][0]
    mm = apply(cfg.replace(**{"sensors.seed": row["noise_seed"]}), get_scenario(doc["scenario"]),
               Mismatch(row["model_scale"], row["truth_set"]))
    from lepex_ros.core.references import parse_reference_spec

    ref = None if row["reference"] == "scenario" else parse_reference_spec(row["reference"])
    m = run_closed_loop(mm.cfg, mm.scenario, "adaptive", duration_s=0.5, reference=ref).metrics
    assert row["max_abs_error_N"] == m["max_abs_error_N"] and row["rms_error_N"] == m["rms_error_N"]
    off = run_closed_loop(mm.cfg.replace(**{"controller.nn_enabled": False}), mm.scenario, "adaptive",
                          duration_s=0.5, reference=ref).metrics
    assert row["ablations"]["controller_nn_off"]["max_abs_error_N"] == off["max_abs_error_N"]
    nominal = run_closed_loop(cfg.replace(**{"sensors.seed": row["noise_seed"]}), get_scenario(doc["scenario"]), "adaptive",
                              duration_s=0.5, reference=ref).metrics
    assert nominal["max_abs_error_N"] != m["max_abs_error_N"]


def test_markdown_has_the_summary_and_every_sample(runs, rig, shipped_box, tmp_path):
    doc = _campaign(rig, shipped_box, tmp_path, 1)
    md = (tmp_path / "c.md").read_text()
    for variant in VARIANTS:
        assert f"| {variant} | {doc['success_ratio'] if variant == 'full' else doc['ablations'][variant]['success_ratio']:.3f} |" in md
    table = [line for line in md.splitlines() if line.startswith("| ") and line.split("|")[1].strip().isdigit()]
    assert len(table) == 3
    header = next(line for line in md.splitlines() if line.startswith("| sample |"))
    sep = md.splitlines()[md.splitlines().index(header) + 1]
    assert header.count("|") == sep.count("|") == table[0].count("|")


def test_bad_arguments_exit_2(rig, shipped_box, tmp_path, capsys):
    base = ["campaign", "--config", str(rig), "--box", str(shipped_box), "--json", str(tmp_path / "c.json"),
            "--markdown", str(tmp_path / "c.md")]
    assert main(base + ["--samples", "0", "--seed", "1"]) == 2
    assert "--samples" in capsys.readouterr().err
    assert main(base + ["--samples", "2", "--seed", "1", "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err


def test_shipped_scenario_uses_the_measured_x_c_ddot(rig, shipped_box):
    """Campaign sample 10 of seed 1 (the sine; truth friction 285 N, the model's 4 N; limb 0.93x): the joint
    model's x_c'' (`robust`) is wrong by the friction the model does not know, 17.97 N (7.10 N since the
    leakage rescheduling and the design valve time constant); the box's scenario takes x_c', x_c'' from the
    angle/position channels (`robust_kinematic`): 0.82 N (0.59 N) (3 s, t >= 1 s)."""
    from lepex_ros.app.campaign import RunTask, run_one

    box = load_box(shipped_box)
    assert box.scenario == "robust_kinematic"
    sample = draw_samples(box, 32, 1)[9]
    assert sample.factors["truth_set.coulomb_friction_N"] > 280.0
    cfg = load_config(rig)
    kin = run_one(RunTask(sample, "full", cfg, "robust_kinematic", 3.0, 0.01))
    joint_model = run_one(RunTask(sample, "full", cfg, "robust", 3.0, 0.01))
    assert kin["stable"] and kin["max_abs_error_N"] <= 1.0, kin
    assert joint_model["max_abs_error_N"] > 5.0, joint_model
