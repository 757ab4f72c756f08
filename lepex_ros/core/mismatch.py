"""Model/plant mismatch from the command line (issue 13): ``--model-scale`` and ``--truth-set``. No ROS.

``--model-scale FIELD=FACTOR[,FIELD=FACTOR...]``
    The observer's and controller's model of the plant is the configured plant (``plant.*`` of the
    config, after ``--set``) with each FIELD multiplied by FACTOR, then the scenario's own
    ``model_scale`` on top: ``model = scenario.model_scale x FACTOR x config`` per field. The truth
    plant is not changed.
``--truth-set FIELD=VALUE[,FIELD=VALUE...]``
    The plant truth (what the driver integrates, the sensors read) has FIELD = VALUE; the model keeps
    the configured value (times its factors). That is how an *unmodelled* effect is made: a heavier
    limb (``mass_kg=120``), friction the model does not know (``coulomb_friction_N=300``: the truth's
    tanh-smoothed Coulomb friction on the piston is 300 N while the model's x_c'' prediction,
    ``model.cylinder_acceleration``, keeps the configured 4 N).

FIELD is a :class:`~lepex_ros.core.params.PlantParams` field name (``plant.`` prefix optional).
Factors must be finite and > 0; the scaled value and the set value must lie in the field's schema
range, and both the truth and the model must satisfy the cross-parameter constraints (the nodes
validate them). Errors are :class:`~lepex_ros.core.params.ParameterError` naming the flag, the field,
the value and the allowed fields or range.

:func:`apply` gives the truth :class:`Config` and a :class:`Scenario` whose ``model_params`` returns
the model; ``lepex run`` gives the same values to the nodes as per-node ``plant.*`` overrides
(:func:`node_plant_overrides`), so a lockstep run computes what ``lepex sim`` computes.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import yaml

from .params import Config, ParameterError, PlantParams, SCHEMA, validate_value, yaml_load
from .scenarios import Scenario

MISMATCH_SECTION = "lepex_mismatch"    # the recorded params file's section holding --model-scale / --truth-set

__all__ = ["PLANT_FIELDS", "AppliedMismatch", "Mismatch", "apply", "node_plant_overrides", "parse_model_scale",
           "parse_truth_set"]

PLANT_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(PlantParams))
MODEL_SCALE_FLAG, TRUTH_SET_FLAG = "--model-scale", "--truth-set"


def _allowed_fields() -> str:
    return "a PlantParams field: " + ", ".join(PLANT_FIELDS)


def _items(entries: str | Iterable[str] | None) -> list[str]:
    """Split ``"a=1,b=2"`` (or a list of such strings, one per repeated flag) into ``["a=1", "b=2"]``."""
    if entries is None:
        return []
    if isinstance(entries, str):
        entries = [entries]
    out = []
    for entry in entries:
        out += [part.strip() for part in str(entry).split(",")]
    return out


def _parse_pairs(entries, source: str, what: str) -> dict[str, Any]:
    """``FIELD=VALUE`` items to ``{field: raw value}``; malformed, unknown and repeated fields refused."""
    out: dict[str, Any] = {}
    for item in _items(entries):
        name, sep, text = item.partition("=")
        name, text = name.strip(), text.strip()
        if name.startswith("plant."):
            name = name[len("plant."):]
        if not item or not sep or not name or not text:
            raise ParameterError(source, name or "<empty>", item, f"FIELD={what}[,FIELD={what}...] with FIELD "
                                 + _allowed_fields(), "malformed entry")
        if name not in PLANT_FIELDS:
            raise ParameterError(source, name, item, _allowed_fields(), "unknown field")
        if name in out:
            raise ParameterError(source, name, item, "each field once", "repeated field")
        try:
            value = yaml_load(text)
        except yaml.YAMLError:
            value = text
        if isinstance(value, str):     # 'nan', 'inf' (YAML spells them .nan, .inf): numbers, refused as not finite
            try:
                value = float(value)
            except ValueError:
                pass
        out[name] = value
    return out


def parse_model_scale(entries: str | Iterable[str] | None, source: str = MODEL_SCALE_FLAG) -> dict[str, float]:
    """``"bulk_modulus_Pa=0.5,valve_time_constant_s=1.5"`` -> ``{field: factor}`` (factors finite, > 0).

    ``entries``: one string or a list of them (a repeated flag). The resulting values are checked
    against the schema by :func:`apply` (they depend on the configured plant).
    """
    out = {}
    for name, value in _parse_pairs(entries, source, "FACTOR").items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(source, name, value, "a finite number > 0 (a factor)", "not a number")
        value = float(value)
        if not math.isfinite(value):
            raise ParameterError(source, name, value, "a finite number > 0 (a factor)", "not finite")
        if value <= 0.0:
            raise ParameterError(source, name, value, "a finite number > 0 (a factor)", "out of range")
        out[name] = value
    return out


def parse_truth_set(entries: str | Iterable[str] | None, source: str = TRUTH_SET_FLAG) -> dict[str, float]:
    """``"coulomb_friction_N=300,mass_kg=120"`` -> ``{field: value}``, each checked against the schema."""
    return {name: validate_value(f"plant.{name}", value, source)
            for name, value in _parse_pairs(entries, source, "VALUE").items()}


@dataclass(frozen=True)
class Mismatch:
    """What the user asked for: factors on the model, values of the truth (PlantParams field names)."""

    model_scale: dict = field(default_factory=dict)
    truth_set: dict = field(default_factory=dict)

    @classmethod
    def parse(cls, model_scale=None, truth_set=None) -> "Mismatch":
        return cls(parse_model_scale(model_scale), parse_truth_set(truth_set))

    @property
    def empty(self) -> bool:
        return not self.model_scale and not self.truth_set

    def as_dict(self) -> dict:
        """``{"model_scale": {...}, "truth_set": {...}}`` (for the JSON outputs)."""
        return {"model_scale": dict(self.model_scale), "truth_set": dict(self.truth_set)}


@dataclass(frozen=True)
class AppliedMismatch:
    """The result of :func:`apply`.

    ``cfg``: the configuration with the truth plant (what the driver runs); ``scenario``: the scenario
    whose ``model_params(cfg.plant)`` is the model; ``model_base``: the plant the observer and
    controller are given (config x factors, truth-set fields at their configured values), to which
    the scenario's own ``model_scale`` is then applied; ``model``: that result, the model they use.
    """

    cfg: Config
    scenario: Scenario
    model_base: PlantParams
    model: PlantParams
    mismatch: Mismatch

    def node_overrides(self) -> dict[str, float]:
        """The ``plant.*`` values the observer and controller nodes need (fields that differ from the truth's)."""
        return node_plant_overrides(self.mismatch, self.model_base)

    def truth_overrides(self) -> dict[str, float]:
        """The truth's values of the same fields (the driver's own section: explicit, and last)."""
        return {k: getattr(self.cfg.plant, k) for k in self.node_overrides()}


def node_plant_overrides(mismatch: Mismatch, model_base: PlantParams) -> dict[str, float]:
    """``{field: value}`` of the model's base plant for every field the mismatch touches."""
    keys = list(mismatch.model_scale) + [k for k in mismatch.truth_set if k not in mismatch.model_scale]
    return {k: getattr(model_base, k) for k in keys}


def _replace_checked(cfg: Config, values: Mapping[str, float], source: str) -> Config:
    """``cfg`` with ``plant.*`` values replaced, schema and constraints checked, errors naming ``source``."""
    if not values:
        return cfg
    try:
        return cfg.replace(**{f"plant.{k}": v for k, v in values.items()})
    except ParameterError as exc:
        raise ParameterError(f"{source} (on {cfg.source})", exc.key, exc.value, exc.allowed, exc.problem) from None


def apply(cfg: Config, scenario: Scenario, mismatch: Mismatch) -> AppliedMismatch:
    """Truth config and model scenario for ``mismatch`` on top of ``cfg`` (its plant: the configured one).

    Raises :class:`ParameterError` for a scaled value out of its field's range (naming the field, the
    factor and the value) or a truth / model violating a cross-parameter constraint.
    """
    base = cfg.plant
    scaled = {}
    for name, factor in mismatch.model_scale.items():
        value = getattr(base, name) * factor
        key = f"plant.{name}"
        try:
            validate_value(key, value, MODEL_SCALE_FLAG)
        except ParameterError as exc:
            raise ParameterError(MODEL_SCALE_FLAG, name, f"factor {factor:g} x {getattr(base, name):g} = {value:g}",
                                 SCHEMA[key].allowed(), "scaled value " + exc.problem) from None
        scaled[name] = value
    model_cfg = _replace_checked(cfg, scaled, f"{MODEL_SCALE_FLAG} (the observer's and controller's model)")
    truth_cfg = _replace_checked(cfg, mismatch.truth_set, f"{TRUTH_SET_FLAG} (the plant truth)")
    model_values = node_plant_overrides(mismatch, model_cfg.plant)
    model_scenario = scenario if not model_values else dataclasses.replace(
        scenario, model_values={**scenario.model_values, **model_values})
    model = model_scenario.model_params(truth_cfg.plant)
    return AppliedMismatch(truth_cfg, model_scenario, model_cfg.plant, model, mismatch)
