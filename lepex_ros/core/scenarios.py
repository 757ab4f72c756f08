"""Shipped scenarios: which plant is the truth, what model the observer/controller get, sensors, reference.

- ``paper``: eq. (1) plant, controller and observer on the same nominal model, exact F_L, 10 s of
  200 sin(3 pi t) N (Sec. 4.1).
- ``robust``: the two-chamber plant as truth; the observer and controller use eq. (1) with beta 20 %
  lower, Kq 15 % higher, tau 20 % higher and leakage (Kc, Cin + Cec) half the plant's; F_L from two
  16-bit 0-21 MPa pressure sensors with 420 Pa white noise each; 10 s (stands in for Sec. 4.2).
- ``wearer`` (issue 13, item 7): ``robust``'s model errors and sensors on the two-chamber plant worn by a
  person (core/wearer.py: a gait-like ankle angle, +-0.3 rad, 1 Hz, 3.2 rad/s at push-off, imposed on
  the joint); x_c', phi', x_c'' from the angle/position channels as the rig's A/D gives them
  (``joint_sensing='kinematic'``, core.closed_loop.KinematicSimDriver); the controller tracks the `gait` assistive force (250 N peak) phase-locked to the motion: the
  same 1 Hz cadence, stride phase 0 = heel strike in both, so the force peaks at push-off (50 % of
  stride), where the ankle plantarflexes fastest; the observer and controller see the valve through
  the square-root orifice law at the measured chamber pressures (``model_valve_flow='orifice'``,
  core.loop.ValveFlowMap); 10 s.
- ``robust_kinematic`` (issue 13, the campaign's scenario): ``robust`` with the joint sensed as on the
  rig and as ``wearer`` senses it: the angle and position at the rig's A/D resolution and noise,
  x_c', phi' and x_c'' from the model-free constant-jerk filter (20 Hz), whose x_c'' replaces the joint
  model's in the observer and the controller. ``robust`` keeps the plant's own velocity and the joint
  model's x_c'', which is exact there (its model errors are hydraulic); the uncertainty box also draws
  the limb's mass and up to 300 N of Coulomb friction the model does not know, and there the joint
  model's x_c'' is wrong (docs/results.md, "Uncertainty campaign: the measured x_c''").
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from .params import Config, ParameterError, PlantParams, SensorParams
from .references import GaitReference, Reference, SineReference
from .wearer import Wearer


@dataclass(frozen=True)
class Scenario:
    name: str
    plant: str                              # 'eq1' or 'two_chamber'
    duration_s: float = 10.0
    model_scale: dict = field(default_factory=dict)   # PlantParams field -> factor, for the controller's model
    sensors: dict = field(default_factory=dict)       # SensorParams overrides
    reference: Reference = field(default_factory=SineReference)
    initial_force_N: float = 0.0
    description: str = ""
    # PlantParams field -> value the model starts from instead of the truth's (before model_scale);
    # empty for the shipped scenarios; set by core.mismatch.apply for --model-scale / --truth-set
    model_values: dict = field(default_factory=dict)
    # x_c', phi' (and x_c'') the observer/controller get in the sim: 'truth' (the plant's velocity, the
    # joint model's x_c''); 'kinematic' (the angle/position channels at the rig's A/D resolution and
    # noise, differentiated by the model-free filter of core.sensors.KinematicFilter at
    # kinematic_bandwidth_hz, whose x_c'' replaces the joint model's; core.closed_loop.sim_driver)
    joint_sensing: str = "truth"
    kinematic_bandwidth_hz: float = 20.0
    kinematic_filter_order: int = 3       # the kinematic filter's model: 3 constant acceleration, 4 constant jerk
    # the observer's and controller's valve flow model: 'linear' (eq. (1)'s constant n1) or 'orifice'
    # (n1 times the square-root law's gain at the measured chamber pressures, by the spool's sign;
    # core.model.orifice_flow_gains); core.closed_loop.ClosedLoop passes it to both
    model_valve_flow: str = "linear"

    def model_params(self, truth: PlantParams) -> PlantParams:
        """The observer's and controller's model: the truth (with ``model_values`` in place of its own
        values, if any) with this scenario's errors applied."""
        base = dataclasses.replace(truth, **self.model_values) if self.model_values else truth
        return dataclasses.replace(base, **{k: getattr(base, k) * f for k, f in self.model_scale.items()})

    def sensor_params(self, cfg: Config) -> SensorParams:
        return dataclasses.replace(cfg.sensors, **self.sensors)


SCENARIOS: dict[str, Scenario] = {
    "paper": Scenario("paper", "eq1", description="Sec. 4.1: eq. (1) plant, nominal model, exact F_L"),
    "robust": Scenario(
        "robust", "two_chamber",
        model_scale={"bulk_modulus_Pa": 0.8, "flow_gain_m3_per_s_A": 1.15, "valve_time_constant_s": 1.2,
                     "flow_pressure_coeff_m3_per_s_Pa": 0.5, "leakage_m3_per_s_Pa": 0.5},
        sensors={"pressure_noise_std_Pa": 420.0, "pressure_range_Pa": 21e6, "adc_bits": 16},
        description="two-chamber plant, model errors, 16-bit noisy pressure sensors"),
}
# a person drives the ankle; the assistive force is phase-locked to their stride (module docstring)
SCENARIOS["wearer"] = dataclasses.replace(
    SCENARIOS["robust"], name="wearer", plant="wearer",
    reference=GaitReference(peak_N=250.0, cadence_hz=Wearer().motion.cadence_hz),
    # a constant-jerk filter at 20 Hz: the gait's x_c', x_c'' lag a constant-acceleration one by its jerk
    # (40 Hz, the best of 10-80 Hz for that filter: 2.41 N; this one 1.87 N; docs/results.md)
    joint_sensing="kinematic", kinematic_bandwidth_hz=20.0, kinematic_filter_order=4,
    # the valve's square-root law at the measured pressures around eq. (1): its gain step where the
    # spool crosses zero at a load away from the null was the largest part of the error (docs/results.md)
    model_valve_flow="orifice",
    description="robust's model errors and sensors; the ankle driven by a walking person (imposed gait)")


# the rig's joint sensing on robust's plant, model errors and pressure sensors: the x_c'' the loop uses does
# not come from a joint model that the box's mass and friction make wrong (config/uncertainty_box.yaml)
SCENARIOS["robust_kinematic"] = dataclasses.replace(
    SCENARIOS["robust"], name="robust_kinematic",
    joint_sensing="kinematic", kinematic_bandwidth_hz=20.0, kinematic_filter_order=4,
    description="robust with the joint sensed as on the rig: x_c', x_c'' from the angle/position channels")


def get_scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; allowed: {', '.join(SCENARIOS)}") from None


def check_overrides(scenario: Scenario, overrides, source: str = "--set") -> None:
    """Refuse a ``sensors.*`` override the scenario sets itself: its own sensor model wins
    (:meth:`Scenario.sensor_params`), so the value would be ignored without a word (found
    2026-12-18: ``--set sensors.pressure_noise_std_Pa=0 --scenario robust`` changed nothing).
    ParameterError names the key, the scenario's value and what to do instead."""
    for key, value in dict(overrides).items():
        group, _, name = str(key).partition(".")
        if group == "sensors" and name in scenario.sensors:
            raise ParameterError(source, key, value, f"a sensors key scenario {scenario.name!r} does not set "
                                 f"(it sets {', '.join(sorted(scenario.sensors))} itself)",
                                 f"ignored by scenario {scenario.name!r}, which sets {name} = "
                                 f"{scenario.sensors[name]!r}; use --scenario paper or a scenario of your own")
