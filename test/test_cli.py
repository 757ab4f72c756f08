"""Tests for the ``lepex`` command line (lepex_ros.app.cli), run in-process and once as a subprocess.

The simulations are short (about 0.2 s of wall time per simulated second).
"""

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from lepex_ros.app.cli import _parse_set, build_parser, main
from lepex_ros.core.params import dump_config, load_config
from lepex_ros.core.references import REFERENCE_KINDS

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
REQUIRED_KEYS = ("max_abs_error_N", "rms_error_N", "max_abs_error_all_N", "peak_abs_u_V",
                 "observer_rms_error_FL_N", "observer_rms_error_xv_A", "controller", "scenario",
                 "duration_s", "wall_s")
NUMERIC_KEYS = ("max_abs_error_N", "rms_error_N", "max_abs_error_all_N", "peak_abs_u_V",
                "observer_rms_error_FL_N", "observer_rms_error_xv_A", "duration_s", "wall_s")
FIGURES = ("fig4_tracking.png", "fig5_zoom.png", "fig6_error.png", "fig7_control.png")


@pytest.fixture(scope="module")
def paper_path(repo_root):
    return repo_root / "config" / "paper_rig.yaml"


def _sim(config, *extra, scenario="paper"):
    return ["sim", "--config", str(config), "--scenario", scenario, *extra]


def _run_json(tmp_path, config, *extra, scenario="paper", name="m.json"):
    """Run ``lepex sim`` in-process with --json; assert exit code 0 and return the metrics dict."""
    out = tmp_path / name
    rc = main(_sim(config, *extra, "--json", str(out), scenario=scenario))
    assert rc == 0
    return json.loads(out.read_text())


def _check_metrics(m, controller, scenario, duration):
    missing = [k for k in REQUIRED_KEYS if k not in m]
    assert not missing, missing
    assert m["controller"] == controller
    assert m["scenario"] == scenario
    assert m["duration_s"] == pytest.approx(duration)
    for key in NUMERIC_KEYS:
        assert isinstance(m[key], float) and math.isfinite(m[key]), (key, m[key])
        assert m[key] >= 0.0, (key, m[key])
    assert m["max_abs_error_N"] <= m["max_abs_error_all_N"] + 1e-12
    assert m["rms_error_N"] <= m["max_abs_error_N"] + 1e-12


# ------------------------------------------------------------------ successful runs

@pytest.mark.parametrize("controller", ["adaptive", "pid", "literal"])
def test_sim_paper_each_controller_writes_json(tmp_path, paper_path, capsys, controller):
    m = _run_json(tmp_path, paper_path, "--controller", controller, "--duration", "1.5")
    _check_metrics(m, controller, "paper", 1.5)
    assert m["config"] == str(paper_path)
    assert m["reference"] == "scenario default"
    assert m["n_samples"] == 1501                       # 1.5 s at 1 kHz, both ends included
    out = capsys.readouterr().out
    assert f"lepex sim: scenario=paper controller={controller} duration=1.5 s" in out
    assert "max_abs_error_N" in out
    assert f"metrics written to {tmp_path / 'm.json'}" in out


def test_sim_paper_adaptive_tracks(tmp_path, paper_path, capsys):
    # docs: the sampled-data adaptive law tracks the paper's sine to a few hundredths of a newton.
    m = _run_json(tmp_path, paper_path, "--duration", "1.5")
    _check_metrics(m, "adaptive", "paper", 1.5)
    assert m["max_abs_error_N"] < 1.0
    assert m["peak_abs_u_V"] <= 10.0


def test_sim_robust_scenario_runs(tmp_path, paper_path, capsys):
    m = _run_json(tmp_path, paper_path, "--duration", "1.2", scenario="robust")
    _check_metrics(m, "adaptive", "robust", 1.2)
    assert "scenario=robust" in capsys.readouterr().out


def test_sim_json_parent_dirs_are_created(tmp_path, paper_path, capsys):
    out = tmp_path / "a" / "b" / "m.json"
    assert main(_sim(paper_path, "--duration", "0.5", "--json", str(out))) == 0
    _check_metrics(json.loads(out.read_text()), "adaptive", "paper", 0.5)


def test_sim_without_json_prints_summary_only(tmp_path, paper_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(_sim(paper_path, "--duration", "0.3")) == 0
    out = capsys.readouterr().out
    assert "lepex sim: scenario=paper controller=adaptive duration=0.3 s" in out
    assert "metrics written" not in out
    assert list(tmp_path.iterdir()) == []


def test_sim_plot_writes_four_pngs(tmp_path, paper_path, capsys):
    figs = tmp_path / "figs"
    assert main(_sim(paper_path, "--duration", "1.2", "--plot", str(figs))) == 0
    for name in FIGURES:
        data = (figs / name).read_bytes()
        assert len(data) > 1000, name
        assert data.startswith(PNG_SIGNATURE), name
    out = capsys.readouterr().out
    assert "figures:" in out
    for name in FIGURES:
        assert name in out


def test_reference_step_changes_the_result(tmp_path, paper_path, capsys):
    default = _run_json(tmp_path, paper_path, "--duration", "1.5", name="sine.json")
    spec = "step:amplitude_N=150,time_s=0.5"
    step = _run_json(tmp_path, paper_path, "--duration", "1.5", "--reference", spec, name="step.json")
    _check_metrics(step, "adaptive", "paper", 1.5)
    assert step["reference"] == spec
    assert default["reference"] == "scenario default"
    assert step["max_abs_error_all_N"] != default["max_abs_error_all_N"]


def test_set_override_reaches_the_run(tmp_path, paper_path, capsys):
    m = _run_json(tmp_path, paper_path, "--duration", "1.0", "--set", "loop.eval_start_s=0.5",
                  "--set", "plant.bulk_modulus_Pa=1.5e9")
    assert m["eval_start_s"] == 0.5


def test_parse_set_reads_yaml_scalars():
    assert _parse_set(["plant.bulk_modulus_Pa=1.5e9", "controller.nn_enabled=true", "observer.neurons=16",
                       "pid.tuning=manual"]) == {
        "plant.bulk_modulus_Pa": 1.5e9, "controller.nn_enabled": True, "observer.neurons": 16,
        "pid.tuning": "manual"}
    assert type(_parse_set(["plant.bulk_modulus_Pa=1.5e9"])["plant.bulk_modulus_Pa"]) is float


# ------------------------------------------------------------------ errors: exit code 2

def test_bogus_reference_kind_exits_2_listing_kinds(tmp_path, paper_path, capsys):
    out = tmp_path / "m.json"
    rc = main(_sim(paper_path, "--duration", "0.5", "--reference", "bogus:x=1", "--json", str(out)))
    assert rc == 2
    err = capsys.readouterr().err
    assert "bogus" in err
    for kind in {"sine", "step", "chirp", "multisine", "gait"} | set(REFERENCE_KINDS):
        assert f"{kind}:" in err, kind
    assert not out.exists()


def test_bad_reference_key_exits_2(paper_path, capsys):
    assert main(_sim(paper_path, "--duration", "0.5", "--reference", "step:height_N=3")) == 2
    assert "height_N" in capsys.readouterr().err


@pytest.mark.parametrize("group, key, value", [
    ("plant", "mass_kg", -3.0),
    ("controller", "K2", 0.5),
    ("observer", "neurons", 1.5),
])
def test_bad_config_file_exits_2_naming_file_and_key(tmp_path, paper_path, capsys, group, key, value):
    data = dump_config(load_config(paper_path))
    data[group][key] = value
    bad = tmp_path / "bad_rig.yaml"
    bad.write_text(yaml.safe_dump(data))
    out = tmp_path / "m.json"
    assert main(_sim(bad, "--duration", "0.5", "--json", str(out))) == 2
    err = capsys.readouterr().err
    assert err.startswith("lepex sim: error: ")     # the subcommand named, as argparse's own errors do
    assert str(bad) in err
    assert f"{group}.{key}" in err
    assert str(value) in err
    assert not out.exists()


def test_config_with_unknown_key_exits_2(tmp_path, paper_path, capsys):
    bad = tmp_path / "bad_rig.yaml"
    bad.write_text(paper_path.read_text() + "  valve_bandwidth_hz: 100.0\n")   # appended to loop:
    assert main(_sim(bad, "--duration", "0.5")) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "loop.valve_bandwidth_hz" in err and "unknown key" in err


def test_config_yaml_syntax_error_exits_2(tmp_path, paper_path, capsys):
    bad = tmp_path / "broken.yaml"
    bad.write_text("plant:\n  mass_kg: [40.0\n")
    assert main(_sim(bad, "--duration", "0.5")) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "YAML syntax error" in err and "line" in err


def test_missing_config_file_exits_2(tmp_path, capsys):
    missing = tmp_path / "nope.yaml"
    assert main(_sim(missing, "--duration", "0.5")) == 2
    assert str(missing) in capsys.readouterr().err


def test_set_k2_below_theorem_2_bound_exits_2(paper_path, capsys):
    assert main(_sim(paper_path, "--duration", "0.5", "--set", "controller.K2=0.5")) == 2
    err = capsys.readouterr().err
    assert "controller.K2" in err and "0.5" in err


@pytest.mark.parametrize("item, fragment", [
    ("controller.K3=2", "controller.K3"),
    ("plant.mass=40", "plant.mass"),
    ("mass_kg=40", "mass_kg"),
    ("plant.mass_kg", "plant.mass_kg"),            # no '=': malformed
])
def test_unknown_or_malformed_set_exits_2(paper_path, capsys, item, fragment):
    assert main(_sim(paper_path, "--duration", "0.5", "--set", item)) == 2
    err = capsys.readouterr().err
    assert "--set" in err and fragment in err


def test_set_wrong_type_exits_2(paper_path, capsys):
    assert main(_sim(paper_path, "--duration", "0.5", "--set", "controller.nn_enabled=1")) == 2
    err = capsys.readouterr().err
    assert "controller.nn_enabled" in err and "wrong type" in err


def test_set_value_with_yaml_syntax_error_exits_2(paper_path, capsys):
    assert main(_sim(paper_path, "--duration", "0.5", "--set", "plant.mass_kg=[1")) == 2
    assert "plant.mass_kg" in capsys.readouterr().err


@pytest.mark.parametrize("duration", ["0", "-1", "nan"])
def test_nonpositive_duration_exits_2(paper_path, capsys, duration):
    assert main(_sim(paper_path, "--duration", duration)) == 2
    assert "--duration" in capsys.readouterr().err


@pytest.mark.timeout(30)
def test_infinite_duration_exits_2(paper_path, capsys):
    assert main(_sim(paper_path, "--duration", "inf")) == 2
    assert "--duration" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [
    ["sim", "--scenario", "paper"],                                          # --config missing
    ["sim", "--config", "x.yaml", "--scenario", "lab"],                      # unknown scenario
    ["sim", "--config", "x.yaml", "--scenario", "paper", "--controller", "lqr"],
    [],                                                                       # no command
])
def test_argparse_errors_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert "usage: lepex" in capsys.readouterr().err


# ------------------------------------------------------------------ the installed entry point

LEPEX = Path(sys.executable).parent / "lepex"


def test_installed_lepex_entry_point(tmp_path, paper_path):
    assert LEPEX.exists(), LEPEX
    out = tmp_path / "m.json"
    proc = subprocess.run([str(LEPEX), *_sim(paper_path, "--controller", "pid", "--duration", "1.0",
                                             "--json", str(out))],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "lepex sim: scenario=paper controller=pid duration=1 s" in proc.stdout
    _check_metrics(json.loads(out.read_text()), "pid", "paper", 1.0)


def test_installed_lepex_exit_code_2_on_bad_reference(paper_path):
    proc = subprocess.run([str(LEPEX), *_sim(paper_path, "--duration", "0.5", "--reference", "bogus:x=1")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    for kind in ("sine", "step", "chirp", "multisine", "gait"):
        assert kind in proc.stderr


def test_parameters_doc_is_generated_from_the_schema(repo_root):
    from lepex_ros.app.cli import schema_markdown
    assert (repo_root / "docs" / "parameters.md").read_text() == schema_markdown(), \
        "docs/parameters.md is stale: regenerate with `.venv/bin/lepex params > docs/parameters.md`"


def test_missing_config_file_is_named_without_a_bogus_value(tmp_path, capsys):
    missing = tmp_path / "nope.yaml"
    assert main(_sim(missing, "--duration", "0.5")) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"lepex sim: error: {missing}: cannot read (No such file or directory); expected: a readable YAML file"


def test_every_subcommand_has_a_description():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    missing = [name for name, p in sub.choices.items() if not (p.description or "").strip()]
    assert not missing, f"subcommands without a description (--help): {missing}"
    helps = {name: p.format_help() for name, p in sub.choices.items()}
    assert not [n for n, h in helps.items() if "[5/6]" in h]


def test_a_sensors_override_the_scenario_sets_itself_is_refused(repo_root, capsys):
    """`--set sensors.X` on a scenario with its own sensor model (robust) would be ignored (its
    sensors win): refused, exit 2, naming the key, the scenario's value and what to do; on paper
    (no own sensors) it applies."""
    cfg = str(repo_root / "config" / "paper_rig.yaml")
    rc = main(["sim", "--config", cfg, "--scenario", "robust", "--duration", "0.05",
               "--set", "sensors.pressure_noise_std_Pa=0"])
    err = capsys.readouterr().err
    assert rc == 2 and "sensors.pressure_noise_std_Pa" in err and "420.0" in err and "ignored by scenario 'robust'" in err
    assert main(["sim", "--config", cfg, "--scenario", "paper", "--duration", "0.05",
                 "--set", "sensors.pressure_noise_std_Pa=0"]) == 0
