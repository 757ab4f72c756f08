"""Tests for lepex_ros.core.params: the parameter schema, YAML loading and validation (no ROS)."""

import dataclasses
import math

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from lepex_ros.core.params import (
    GROUPS,
    SCHEMA,
    Config,
    ParameterError,
    check_constraints,
    config_from_flat,
    dump_config,
    iter_schema,
    load_config,
    validate_value,
    yaml_load,
)


@pytest.fixture(scope="module")
def paper_path(repo_root):
    return repo_root / "config" / "paper_rig.yaml"


@pytest.fixture(scope="module")
def paper_cfg(paper_path):
    return load_config(paper_path)


def _write(tmp_path, data, name="rig.yaml"):
    """Write ``data`` (a mapping, dumped as YAML, or raw text) to tmp_path/name; return the path."""
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data, sort_keys=False))
    return path


def _assert_names_all(msg, *parts):
    for part in parts:
        assert part in msg, f"{part!r} not in error message {msg!r}"


# ------------------------------------------------------------------ the reference file

# The paper rig, Tables 1 and 2, with the unit readings of docs/interpretation.md.
PAPER_REFERENCE = {
    "plant.bulk_modulus_Pa": 1.517e9,
    "plant.density_kg_m3": 830.4,
    "plant.supply_pressure_Pa": 5.5e6,
    "plant.area_A_m2": 3.25e-4,
    "plant.area_B_m2": 2.1e-4,
    "plant.flow_gain_m3_per_s_A": 18.2e-3,
    "plant.valve_gain_A_per_V": 1.54e-3,
    "plant.valve_time_constant_s": 3.5e-3,
    "plant.flow_pressure_coeff_m3_per_s_Pa": 2e-11,
    "plant.leakage_m3_per_s_Pa": 2e-14,
    "plant.viscous_friction_N_s_per_m": 1e4,
    "plant.coulomb_friction_N": 4.0,
    "plant.mass_kg": 40.0,
    "plant.dead_length_m": 0.23,
    "plant.stroke_m": 0.1016,
    "plant.neutral_length_m": 0.28,
    "plant.initial_volume_m3": 2e-5,
    "plant.mass_center_m": 0.1,
    "plant.moment_arm_m": 0.05,
    "plant.valve_voltage_limit_V": 10.0,
    "observer.neurons": 16,
    "observer.learning_rate": 45.0,
    "observer.damping": 1.5,
    "observer.weight_init_max": 0.3,
    "controller.neurons": 256,
    "controller.adaptation_gain": 100.0,
    "controller.sigma": 0.02,
    "controller.weight_init_max": 0.0,   # Table 1 prints 0.2: deviation, docs/results.md
    "controller.K1": 585.0,
    "controller.K2": 24.0,
    "controller.nn_enabled": True,
    "controller.feedforward": "flat",
    "controller.feedback_pole_fast_rad_s": 4000.0,
    "controller.feedback_pole_slow_rad_s": 600.0,
    "controller.residual_filter_rad_s": 1500.0,
    "observer.pole_fast_rad_s": 12000.0,
    "observer.pole_slow_rad_s": 4000.0,
    "observer.disturbance_pole_rad_s": 4000.0,
    "observer.disturbance_order": 1,
    "loop.sample_period_s": 1e-3,
    "loop.delay_samples": 1,
    "loop.plant_substeps": 3,
    "loop.plant_integrator": "etd4",
}


def test_paper_rig_loads_with_reference_values(paper_cfg, paper_path):
    flat = paper_cfg.flat()
    assert paper_cfg.source == str(paper_path)
    for key, expected in PAPER_REFERENCE.items():
        got = flat[key]
        assert type(got) is SCHEMA[key].type, (key, got)
        if isinstance(expected, str):
            assert got == expected, key
        else:
            assert got == pytest.approx(expected, rel=1e-12, abs=0.0), key


def test_paper_rig_every_value_is_typed_and_constraints_hold(paper_cfg):
    for key, value in paper_cfg.flat().items():
        assert type(value) is SCHEMA[key].type, (key, value)
    assert check_constraints(paper_cfg) == []


def test_paper_rig_roundtrips_through_dump_config(paper_cfg, tmp_path):
    cfg = load_config(_write(tmp_path, dump_config(paper_cfg)))
    assert cfg.flat() == paper_cfg.flat()


# ------------------------------------------------------------------ YAML number parsing

@pytest.mark.parametrize("text, value", [
    ("1.517e9", 1.517e9),     # as written in paper_rig.yaml: no sign in the exponent
    ("18.2e-3", 18.2e-3),
    ("2.0e-11", 2.0e-11),
    ("1e-3", 1e-3),
    ("1E5", 1e5),
    ("-1e5", -1e5),
    ("+1.5e9", 1.5e9),
    ("1.0e+4", 1e4),          # YAML 1.1 form, already a float in PyYAML
    (".5", 0.5),
])
def test_yaml_load_reads_exponent_forms_as_float(text, value):
    got = yaml_load(f"x: {text}")["x"]
    assert type(got) is float
    assert got == value


def test_yaml_load_keeps_ints_bools_strings_and_nonfinite():
    data = yaml_load("i: 16\nb: true\ns: simc\nq: '1.5e9'\nn: .nan\nf: -.inf\n")
    assert data["i"] == 16 and type(data["i"]) is int
    assert data["b"] is True
    assert data["s"] == "simc"
    assert data["q"] == "1.5e9"            # quoted stays a string
    assert math.isnan(data["n"])
    assert data["f"] == -math.inf


def test_yaml_loader_does_not_patch_the_global_safe_loader():
    # PyYAML's own (YAML 1.1) SafeLoader reads 1.5e9 as a string; the project's loader must not
    # change that for other code in the process.
    assert yaml.safe_load("x: 1.5e9")["x"] == "1.5e9"
    assert yaml_load("x: 1.5e9")["x"] == 1.5e9


def test_bulk_modulus_as_written_in_file_is_float(tmp_path, paper_cfg):
    text = ("plant:\n"
            + "".join(f"  {k}: {v!r}\n" for k, v in dump_config(paper_cfg)["plant"].items()
                      if k != "bulk_modulus_Pa")
            + "  bulk_modulus_Pa: 1.517e9\n")
    cfg = load_config(_write(tmp_path, text))
    assert type(cfg.plant.bulk_modulus_Pa) is float
    assert cfg.plant.bulk_modulus_Pa == 1.517e9


# ------------------------------------------------------------------ bad files

def _paper_data(paper_cfg):
    return dump_config(paper_cfg)


def test_yaml_syntax_error_names_file_and_line(tmp_path):
    path = _write(tmp_path, "plant:\n  mass_kg: 40.0\n\tdensity_kg_m3: 830.4\n")
    with pytest.raises(ParameterError) as info:
        load_config(path)
    msg = str(info.value)
    _assert_names_all(msg, str(path), "YAML syntax error", "line 3", "valid YAML")
    assert info.value.source == str(path)


def test_yaml_syntax_error_unclosed_flow_sequence(tmp_path):
    path = _write(tmp_path, "plant:\n  mass_kg: 40.0\n  density_kg_m3: [830.4\nobserver:\n  neurons: 16\n")
    with pytest.raises(ParameterError) as info:
        load_config(path)
    _assert_names_all(str(info.value), str(path), "YAML syntax error", "line ")


def test_unknown_group_is_refused(tmp_path, paper_cfg):
    data = _paper_data(paper_cfg)
    data["actuator"] = {"gain": 1.0}
    path = _write(tmp_path, data)
    with pytest.raises(ParameterError) as info:
        load_config(path)
    msg = str(info.value)
    _assert_names_all(msg, str(path), "actuator", "unknown key", "gain", *GROUPS)
    assert info.value.key == "actuator"


def test_unknown_key_inside_group_is_refused(tmp_path, paper_cfg):
    data = _paper_data(paper_cfg)
    data["plant"]["bulk_modulus_bar"] = 15170.0
    path = _write(tmp_path, data)
    with pytest.raises(ParameterError) as info:
        load_config(path)
    msg = str(info.value)
    _assert_names_all(msg, str(path), "plant.bulk_modulus_bar", "unknown key", "15170.0", "schema keys")
    assert info.value.key == "plant.bulk_modulus_bar"


def test_group_that_is_not_a_mapping_is_refused(tmp_path, paper_cfg):
    data = _paper_data(paper_cfg)
    data["observer"] = [1, 2]
    path = _write(tmp_path, data)
    with pytest.raises(ParameterError) as info:
        load_config(path)
    _assert_names_all(str(info.value), str(path), "observer", "wrong type", "mapping")


@pytest.mark.parametrize("group, field, value, value_text, problem", [
    ("plant", "mass_kg", "forty", "'forty'", "wrong type"),              # string for a float
    ("observer", "neurons", 1.5, "1.5", "wrong type"),                   # float for an int
    ("observer", "seed", True, "True", "wrong type"),                    # bool for an int
    ("controller", "nn_enabled", 1, "1", "wrong type"),                  # number for a bool
    ("controller", "nn_enabled", 0.0, "0.0", "wrong type"),
    ("plant", "mass_kg", False, "False", "wrong type"),                  # bool for a float
    ("plant", "bulk_modulus_Pa", -1, "-1", "out of range"),
    ("plant", "bulk_modulus_Pa", 1e7, "10000000.0", "out of range"),     # lo is exclusive
    ("plant", "density_kg_m3", 2000.5, "2000.5", "out of range"),
    ("observer", "neurons", 0, "0", "out of range"),
    ("loop", "delay_samples", 6, "6", "out of range"),
    ("plant", "density_kg_m3", math.nan, "nan", "not finite"),
    ("plant", "supply_pressure_Pa", math.inf, "inf", "not finite"),
    ("pid", "tuning", "auto", "'auto'", "not an allowed choice"),
])
def test_bad_value_message_names_file_key_value_and_range(tmp_path, paper_cfg, group, field, value, value_text,
                                                          problem):
    data = _paper_data(paper_cfg)
    data.setdefault(group, {})[field] = value
    path = _write(tmp_path, data)
    key = f"{group}.{field}"
    with pytest.raises(ParameterError) as info:
        load_config(path)
    exc = info.value
    msg = str(exc)
    _assert_names_all(msg, str(path), key, problem, f"got {value_text}", SCHEMA[key].allowed())
    assert (exc.source, exc.key, exc.problem) == (str(path), key, problem)


def test_out_of_range_message_spells_the_range(tmp_path, paper_cfg):
    data = _paper_data(paper_cfg)
    data["plant"]["bulk_modulus_Pa"] = -1
    path = _write(tmp_path, data)
    with pytest.raises(ParameterError) as info:
        load_config(path)
    assert str(info.value) == (f"{path}: plant.bulk_modulus_Pa: out of range: got -1.0; "
                               "allowed: finite number in (1e+07, 1e+11] Pa (Table 2 (unit '(s-1)' read as Pa))")


def test_quoted_number_is_a_string_and_refused(tmp_path, paper_cfg):
    path = _write(tmp_path, yaml.safe_dump(_paper_data(paper_cfg)).replace("mass_kg: 40.0", "mass_kg: '40.0'"))
    with pytest.raises(ParameterError) as info:
        load_config(path)
    _assert_names_all(str(info.value), str(path), "plant.mass_kg", "wrong type", "got '40.0'")


def test_nan_written_as_yaml_dot_nan_is_refused(tmp_path, paper_cfg):
    path = _write(tmp_path, yaml.safe_dump(_paper_data(paper_cfg)).replace("mass_kg: 40.0", "mass_kg: .nan"))
    assert "mass_kg: .nan" in path.read_text()
    with pytest.raises(ParameterError) as info:
        load_config(path)
    _assert_names_all(str(info.value), str(path), "plant.mass_kg", "not finite", "nan",
                      SCHEMA["plant.mass_kg"].allowed())


def test_missing_required_key_is_refused(tmp_path, paper_cfg):
    data = _paper_data(paper_cfg)
    del data["plant"]["mass_kg"]
    path = _write(tmp_path, data)
    with pytest.raises(ParameterError) as info:
        load_config(path)
    msg = str(info.value)
    _assert_names_all(msg, str(path), "plant.mass_kg", "missing required key", SCHEMA["plant.mass_kg"].allowed())
    assert info.value.key == "plant.mass_kg"


def test_missing_optional_keys_and_groups_take_defaults(tmp_path, paper_cfg):
    data = _paper_data(paper_cfg)
    del data["plant"]["gravity_m_s2"]
    del data["sensors"]
    del data["pid"]
    cfg = load_config(_write(tmp_path, data))
    assert cfg.plant.gravity_m_s2 == SCHEMA["plant.gravity_m_s2"].default
    assert cfg.sensors == Config().sensors
    assert cfg.pid == Config().pid


def test_unreadable_file_names_the_path(tmp_path):
    path = tmp_path / "does_not_exist.yaml"
    with pytest.raises(ParameterError) as info:
        load_config(path)
    _assert_names_all(str(info.value), str(path), "cannot read")


@pytest.mark.parametrize("text", ["", "- plant\n- observer\n", "just a string\n"])
def test_non_mapping_top_level_is_refused(tmp_path, text):
    path = _write(tmp_path, text)
    with pytest.raises(ParameterError) as info:
        load_config(path)
    _assert_names_all(str(info.value), str(path), "top-level")


def test_k2_of_one_is_refused_naming_key_and_range(tmp_path, paper_cfg):
    data = _paper_data(paper_cfg)
    data["controller"]["K2"] = 1.0
    path = _write(tmp_path, data)
    with pytest.raises(ParameterError) as info:
        load_config(path)
    _assert_names_all(str(info.value), str(path), "controller.K2", "got 1.0", "(1, ")
    assert info.value.key == "controller.K2"


@pytest.mark.parametrize("k2", [1.0, 0.5])
def test_k2_refusal_cites_theorem_2(tmp_path, paper_cfg, k2):
    data = _paper_data(paper_cfg)
    data["controller"]["K2"] = k2
    path = _write(tmp_path, data)
    with pytest.raises(ParameterError) as info:
        load_config(path)
    _assert_names_all(str(info.value), str(path), "controller.K2", "Theorem 2")


def test_check_constraints_reports_theorem_2_directly(paper_cfg):
    bad = dataclasses.replace(paper_cfg, controller=dataclasses.replace(paper_cfg.controller, K2=1.0))
    assert ("controller.K2", 1.0, "> 1 (Theorem 2)") in check_constraints(bad)


@pytest.mark.parametrize("changes, key", [
    ({"plant.neutral_length_m": 0.35}, "plant.neutral_length_m"),      # beyond dead + stroke = 0.3316
    ({"plant.neutral_length_m": 0.2}, "plant.neutral_length_m"),       # below the dead length
    ({"plant.area_B_m2": 4e-4}, "plant.area_B_m2"),                    # annulus larger than piston
    ({"controller.feedback_pole_slow_rad_s": 0.0}, "controller.feedback_pole_slow_rad_s"),
    ({"controller.feedback_pole_slow_rad_s": 5000.0}, "controller.feedback_pole_slow_rad_s"),
    ({"observer.pole_slow_rad_s": 13000.0}, "observer.pole_slow_rad_s"),
])
def test_cross_parameter_constraints(paper_cfg, changes, key):
    with pytest.raises(ParameterError) as info:
        paper_cfg.replace(**changes)
    assert info.value.key == key
    _assert_names_all(str(info.value), key, "violates a constraint", paper_cfg.source)


def test_paper_poles_mode_both_zero_is_allowed(paper_cfg):
    cfg = paper_cfg.replace(**{"controller.feedback_pole_fast_rad_s": 0.0,
                               "controller.feedback_pole_slow_rad_s": 0.0})
    assert cfg.controller.feedback_pole_fast_rad_s == 0.0


# ------------------------------------------------------------------ ROS parameter files

def test_ros_params_file_gives_the_same_config(tmp_path, paper_cfg):
    path = _write(tmp_path, {"hydraulic_driver": {"ros__parameters": dump_config(paper_cfg)}})
    cfg = load_config(path)
    assert cfg.flat() == paper_cfg.flat()
    assert cfg.source == str(path)


def test_ros_params_file_with_override_and_extra_node_keys(tmp_path, paper_cfg):
    params = dump_config(paper_cfg)
    params["plant"]["mass_kg"] = 41.0
    params["use_sim_time"] = False            # a node parameter outside the schema is skipped
    path = _write(tmp_path, {"hydraulic_driver": {"ros__parameters": params}})
    cfg = load_config(path)
    assert cfg.plant.mass_kg == 41.0
    assert cfg.replace(**{"plant.mass_kg": 40.0}).flat() == paper_cfg.flat()


def test_ros_params_dotted_names_and_several_nodes_merge(tmp_path, paper_cfg):
    flat = paper_cfg.flat()
    plant = {k: v for k, v in flat.items() if k.startswith("plant.")}
    rest = {k: v for k, v in flat.items() if not k.startswith("plant.")}
    rest["controller.K1"] = 600.0
    path = _write(tmp_path, {"hydraulic_driver": {"ros__parameters": plant},
                             "/**": {"ros__parameters": rest}})
    cfg = load_config(path)
    assert cfg.controller.K1 == 600.0
    assert cfg.replace(**{"controller.K1": 585.0}).flat() == flat


def test_ros_params_bad_value_names_file_and_key(tmp_path, paper_cfg):
    params = dump_config(paper_cfg)
    params["plant"]["mass_kg"] = -41.0
    path = _write(tmp_path, {"hydraulic_driver": {"ros__parameters": params}})
    with pytest.raises(ParameterError) as info:
        load_config(path)
    _assert_names_all(str(info.value), str(path), "plant.mass_kg", "-41.0", SCHEMA["plant.mass_kg"].allowed())


def test_ros_params_missing_required_key(tmp_path, paper_cfg):
    params = dump_config(paper_cfg)
    del params["plant"]["mass_kg"]
    path = _write(tmp_path, {"hydraulic_driver": {"ros__parameters": params}})
    with pytest.raises(ParameterError) as info:
        load_config(path)
    _assert_names_all(str(info.value), str(path), "plant.mass_kg", "missing required key")


def test_load_config_overrides_are_validated(paper_path):
    cfg = load_config(paper_path, overrides={"plant.mass_kg": 41.0})
    assert cfg.plant.mass_kg == 41.0
    with pytest.raises(ParameterError) as info:
        load_config(paper_path, overrides={"plant.mass_kg": 0.0})
    assert info.value.key == "plant.mass_kg"


# ------------------------------------------------------------------ Config.replace

def test_replace_returns_new_config_and_keeps_original(paper_cfg):
    before = paper_cfg.flat()
    new = paper_cfg.replace(**{"plant.mass_kg": 41.0, "controller.K2": 30})
    assert new.plant.mass_kg == 41.0
    assert new.controller.K2 == 30.0 and type(new.controller.K2) is float
    assert new.source == paper_cfg.source
    assert paper_cfg.flat() == before


@pytest.mark.parametrize("changes", [
    {"plant.mass_kg": -1.0},
    {"plant.mass_kg": "heavy"},
    {"controller.K2": 1.0},
    {"plant.area_B_m2": 1e-3},                           # violates area_B <= area_A
    {"plant.mass_kg": 41.0, "observer.neurons": 2.5},    # one good, one bad: nothing applied
    {"plant.no_such_key": 1.0},
])
def test_replace_with_bad_value_raises_and_leaves_original(paper_cfg, changes):
    before = paper_cfg.flat()
    with pytest.raises(ParameterError):
        paper_cfg.replace(**changes)
    assert paper_cfg.flat() == before
    assert paper_cfg.plant.mass_kg == 40.0


def test_config_groups_are_frozen(paper_cfg):
    with pytest.raises(dataclasses.FrozenInstanceError):
        paper_cfg.plant.mass_kg = 41.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        paper_cfg.plant = None


def test_config_from_flat_without_defaults_needs_every_key(paper_cfg):
    flat = paper_cfg.flat()
    del flat["sensors.seed"]                             # not required, but fill_defaults=False
    with pytest.raises(ParameterError) as info:
        config_from_flat(flat, source="x", fill_defaults=False)
    assert info.value.key == "sensors.seed"
    assert config_from_flat(flat, source="x").sensors.seed == SCHEMA["sensors.seed"].default


# ------------------------------------------------------------------ the schema itself

def test_schema_covers_every_config_field():
    assert list(SCHEMA) == list(Config().flat())
    assert [s.key for s in iter_schema()] == list(SCHEMA)
    assert {k.split(".")[0] for k in SCHEMA} == set(GROUPS)


@pytest.mark.parametrize("key", list(SCHEMA))
def test_every_spec_has_unit_doc_and_a_valid_default(key):
    spec = SCHEMA[key]
    assert spec.key == key
    assert isinstance(spec.unit, str)                    # may be empty for dimensionless values
    assert isinstance(spec.doc, str) and spec.doc.strip(), key
    assert spec.type in (float, int, bool, str)
    assert type(spec.default) is spec.type
    got = validate_value(key, spec.default)
    assert got == spec.default and type(got) is spec.type
    assert isinstance(spec.allowed(), str) and spec.allowed()
    if spec.type in (float, int):
        assert spec.lo is not None and spec.hi is not None and spec.lo <= spec.hi, key


def test_defaults_form_a_valid_config():
    cfg = Config()
    assert check_constraints(cfg) == []
    assert config_from_flat(cfg.flat()).flat() == cfg.flat()


def test_unknown_key_in_validate_value():
    with pytest.raises(ParameterError) as info:
        validate_value("plant.nope", 1.0, source="src")
    _assert_names_all(str(info.value), "src", "plant.nope", "unknown key")


def test_integral_float_for_int_is_converted():
    got = validate_value("observer.neurons", 16.0)
    assert got == 16 and type(got) is int


def test_int_for_float_is_converted():
    got = validate_value("plant.mass_kg", 40)
    assert got == 40.0 and type(got) is float


def test_huge_int_for_float_is_a_parameter_error():
    with pytest.raises(ParameterError) as info:
        validate_value("plant.mass_kg", 10 ** 400, source="src")
    assert info.value.key == "plant.mass_kg"


# ------------------------------------------------------------------ properties

FLOAT_KEYS = [k for k, s in SCHEMA.items()
              if s.type is float and s.lo is not None and s.hi is not None
              and math.isfinite(s.lo) and math.isfinite(s.hi)]
INT_KEYS = [k for k, s in SCHEMA.items() if s.type is int]


def test_property_key_lists_are_not_empty():
    assert len(FLOAT_KEYS) == sum(1 for s in SCHEMA.values() if s.type is float)
    assert len(INT_KEYS) > 0


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_floats_inside_range_validate_unchanged(data):
    key = data.draw(st.sampled_from(FLOAT_KEYS), label="key")
    spec = SCHEMA[key]
    x = data.draw(st.floats(min_value=spec.lo, max_value=spec.hi, exclude_min=spec.lo_open,
                            allow_nan=False, allow_infinity=False), label="x")
    got = validate_value(key, x)
    assert type(got) is float
    assert got == x


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_floats_outside_range_are_refused_naming_the_key(data):
    key = data.draw(st.sampled_from(FLOAT_KEYS), label="key")
    spec = SCHEMA[key]
    below = st.floats(max_value=spec.lo, allow_nan=False).filter(
        lambda v: v < spec.lo or (spec.lo_open and v == spec.lo))
    above = st.floats(min_value=spec.hi, exclude_min=True, allow_nan=False)
    x = data.draw(st.one_of(below, above, st.just(math.nan)), label="x")
    with pytest.raises(ParameterError) as info:
        validate_value(key, x, source="prop")
    assert info.value.key == key
    assert key in str(info.value)
    assert spec.allowed() in str(info.value)


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_ints_inside_range_validate_and_outside_are_refused(data):
    key = data.draw(st.sampled_from(INT_KEYS), label="key")
    spec = SCHEMA[key]
    lo, hi = int(spec.lo), int(spec.hi)
    inside = data.draw(st.integers(lo + 1 if spec.lo_open else lo, hi), label="inside")
    assert validate_value(key, inside) == inside
    outside = data.draw(st.one_of(st.integers(max_value=lo if spec.lo_open else lo - 1),
                                  st.integers(min_value=hi + 1)), label="outside")
    with pytest.raises(ParameterError) as info:
        validate_value(key, outside)
    assert info.value.key == key and key in str(info.value)


def test_plant_substeps_below_rk4_stability_refused(paper_cfg):
    # n3 T = 3.04 on the paper rig: one RK4 step per sample is unstable (amplification 1.45)
    with pytest.raises(ParameterError) as info:
        paper_cfg.replace(**{"loop.plant_integrator": "rk4", "loop.plant_substeps": 1})
    assert "loop.plant_substeps" in str(info.value) and "RK4" in str(info.value)
    assert paper_cfg.replace(**{"loop.plant_integrator": "rk4", "loop.plant_substeps": 2}).loop.plant_substeps == 2
    assert paper_cfg.replace(**{"loop.plant_substeps": 1}).loop.plant_substeps == 1    # etd4: no such bound
