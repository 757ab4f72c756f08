"""The three steppable pieces of the loop, shared by ``lepex sim`` and the ROS nodes.

``SimDriver`` (plant + sensors + the valve hold), ``Estimator`` (observer) and ``ForceLoop``
(controller) each advance one sample per call with an explicit sample, in the manner of a
ros2_control ``update()``. ``core.closed_loop.ClosedLoop`` wires them in one process (``lepex
sim``); the nodes' components (``core.components``) wire the same objects over topics or, stepped
by the loop manager (``ros.loop_manager``), in one thread, so a lockstep ROS run and an
in-process realtime run compute exactly what ``lepex sim`` computes.

Timing of sample k (t_k = k T), with the one-sample computation delay:
- the driver samples at t_k; its measurement carries the voltage committed for [t_k, t_k+1);
- the estimator advances from t_k-1 to t_k with the voltage of the previous measurement;
- the controller computes the voltage for [t_k+1, t_k+2);
- the driver integrates [t_k, t_k+1) with the committed voltage and commits the new one.
"""
from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass

from .controllers import ControlInput, make_controller
from .loop_gain import DesignBank, LoopGainMap
from .model import Geometry, coefficients, holding_spool_A, joint_acceleration, orifice_flow_gains
from .observer import RbfObserver
from .params import Config, PlantParams
from .plants import make_plant
from .scenarios import Scenario
from .sensors import PressureSensors

NAN = float("nan")


@dataclass
class Measurement:
    """One sample as the driver publishes it (SI units). ``true_*`` are NaN on a rig."""

    sample: int = 0
    time_s: float = 0.0
    pressure_A_Pa: float = 0.0
    pressure_B_Pa: float = 0.0
    force_N: float = 0.0                  # A1 p_A - A2 p_B from the measured pressures
    joint_angle_rad: float = 0.0
    joint_velocity_rad_s: float = 0.0
    cylinder_position_m: float = 0.0
    cylinder_velocity_m_s: float = 0.0
    valve_command_V: float = 0.0          # held over [t_k, t_k+1)
    # x_c'' [m/s^2] as a driver measures it (the position channel's kinematic filter); NaN: the driver
    # has none and the observer and controller take the joint model's (eq. (1) line 1, _ModelAccel)
    cylinder_accel_m_s2: float = NAN
    true_force_N: float = NAN
    true_spool_A: float = NAN


@dataclass
class Estimate:
    """The observer's answer to one measurement."""

    sample: int = 0
    time_s: float = 0.0
    force_N: float = 0.0
    spool_A: float = 0.0
    residual_force_N_s: float = 0.0       # the observer's residual model (NN term + disturbance state)
    residual_spool_A_s: float = 0.0
    residual_force_accel_N_s2: float = 0.0  # rate of the force residual (disturbance_order 2)
    innovation_N: float = 0.0
    leakage_level: int = -1   # the leakage-rescheduling design the observer used (LeakageSchedule); -1: not carried


def design_model(model: PlantParams, cfg: Config) -> PlantParams:
    """The model the observer and the model-based laws are designed on: ``model`` with its valve time
    constant times ``controller.design_tau_factor`` (docs/interpretation.md, "Design valve time
    constant"); ``model`` itself at 1."""
    f = cfg.controller.design_tau_factor
    return model if f == 1.0 else dataclasses.replace(model, valve_time_constant_s=model.valve_time_constant_s * f)


def initial_spool_A(p: PlantParams, force_N: float) -> float:
    """Spool opening holding ``force_N`` at rest under parameters ``p``."""
    return holding_spool_A(coefficients(p), force_N)


class SimDriver:
    """The ``sim`` backend of ``hydraulic_driver``: truth plant, sensors and the valve hold.

    The rig starts at rest holding ``scenario.initial_force_N`` (the valve open against the leakage,
    at the truth plant's own rest state), with ``hold_V`` the voltage holding it.
    """

    def __init__(self, cfg: Config, scenario: Scenario):
        truth = cfg.plant
        self.T = cfg.loop.sample_period_s
        self.substeps = cfg.loop.plant_substeps
        # at rest holding the initial force (the plant's own rest state: the two-chamber plant's is not eq. (1)'s)
        self.plant = make_plant(scenario.plant, truth, force_N=scenario.initial_force_N)
        self.plant.integrator = cfg.loop.plant_integrator
        x0 = self.plant.out.spool_A
        self.sensors = PressureSensors(scenario.sensor_params(cfg), truth)
        self.u_limit_V = truth.valve_voltage_limit_V
        self.hold_V = x0 / truth.valve_gain_A_per_V
        self.u_now_V = self.hold_V
        self.pending = deque([self.hold_V] * (cfg.loop.delay_samples - 1))
        self.k = 0
        self.meas = Measurement()

    def enable(self) -> None:
        """Valve and pump enables (a DAQ backend's digital outputs): nothing to switch in the sim."""

    def sample(self) -> Measurement:
        """Sample the plant at t_k into the (reused) measurement."""
        o, m = self.plant.out, self.meas
        m.pressure_A_Pa, m.pressure_B_Pa, m.force_N = self.sensors.measure(o.pressure_A_Pa, o.pressure_B_Pa)
        m.sample, m.time_s = self.k, self.k * self.T
        m.joint_angle_rad, m.joint_velocity_rad_s = o.joint_angle_rad, o.joint_velocity_rad_s
        m.cylinder_position_m, m.cylinder_velocity_m_s = o.cylinder_position_m, o.cylinder_velocity_m_s
        m.valve_command_V = self.u_now_V
        m.true_force_N, m.true_spool_A = o.force_N, o.spool_A
        return m

    def advance(self, u_cmd_V: float) -> None:
        """Integrate [t_k, t_k+1) with the committed voltage; commit ``u_cmd_V`` (computed at t_k)."""
        self.integrate()
        self.commit(u_cmd_V)

    def integrate(self) -> None:
        """First half of :meth:`advance` (a realtime driver runs it while the controller computes)."""
        self.plant.step(self.u_now_V, self.T, self.substeps)

    def commit(self, u_cmd_V: float) -> None:
        """Second half of :meth:`advance`: commit the command computed at t_k and move to k+1.

        Saturated at the valve limit; a non-finite command becomes 0 V (the safe state).
        """
        self.pending.append(min(max(u_cmd_V, -self.u_limit_V), self.u_limit_V) if math.isfinite(u_cmd_V) else 0.0)
        self.u_now_V = self.pending.popleft()
        self.k += 1

    def force_valve(self, u_V: float) -> None:
        """Put ``u_V`` on the valve now and flush the commands in flight (0 V: the safe state)."""
        self.u_now_V = u_V
        for i in range(len(self.pending)):
            self.pending[i] = u_V


VALVE_FLOW = ("linear", "orifice")


class ValveFlowMap:
    """The valve's square-root orifice law as an input map around eq. (1) (``valve_flow='orifice'``).

    Eq. (1) is linear in the spool, F_L' = n1 x_v + ...: the valve linearised at the null, both
    drops p_s/2. At the measured chamber pressures the orifice law gives n1 g x_v instead, with g
    = g+ or g- by the spool's direction (core.model.orifice_flow_gains); away from the null force
    g+ != g- and the gain steps where the spool crosses zero. With x_v = k_s u at rest, eq. (1) holds
    exactly for the *effective* voltage u_e = g(sign u) u: so the observer is fed u_e for the
    voltage that was applied, and the controller's voltage (computed for eq. (1), i.e. an effective
    one) is sent as u = u_e / g(sign u_e). Nothing inside the observer or the law changes; only the
    gain step at the spool's zero crossing and the load-dependent gain leave eq. (1)'s residual.
    The gains are taken at the pressures measured at t_k, for the voltage held over [t_k, t_k+1) and
    the one computed at t_k alike. ``linear``: the identity (eq. (1) as it stands, bit for bit).

    Why a map on the voltage and not a term in the observer and the law (tried first, measured): the
    extra flow n1 (g - 1) x_v_hat as a known input of their one-step predictions, with the spool
    reference divided by g, gave `wearer` 2.74 N but made `robust` diverge (797 N; even with an exact
    model, and with a constant g = 0.83): the observer's and the law's gains are designed for n1, and
    a known term proportional to their own spool estimate moves their poles. The map keeps both
    loops as designed."""

    def __init__(self, model: PlantParams, valve_flow: str = "linear"):
        if valve_flow not in VALVE_FLOW:
            raise ValueError(f"unknown valve flow model {valve_flow!r}; allowed: {', '.join(VALVE_FLOW)}")
        self.model = model if valve_flow == "orifice" else None
        self.u_limit_V = model.valve_voltage_limit_V

    @property
    def active(self) -> bool:
        return self.model is not None

    def gains(self, m: "Measurement") -> tuple[float, float]:
        return orifice_flow_gains(self.model, m.pressure_A_Pa, m.pressure_B_Pa)

    @staticmethod
    def effective(u_V: float, gains: tuple[float, float]) -> float:
        """The effective (eq. (1)) voltage of the applied ``u_V``."""
        return u_V * (gains[0] if u_V >= 0.0 else gains[1])

    def command(self, u_eff_V: float, gains: tuple[float, float]) -> float:
        """The voltage to send for the effective ``u_eff_V`` (saturated at the valve limit)."""
        u = u_eff_V / (gains[0] if u_eff_V >= 0.0 else gains[1])
        return min(max(u, -self.u_limit_V), self.u_limit_V) if math.isfinite(u) else 0.0


class _ModelAccel:
    """x_c'' at a measurement (observer and controller both need it): the measured one when the
    measurement carries it (``Measurement.cylinder_accel_m_s2``, a kinematic filter's: a wearer's cuff
    torque is not in eq. (1) line 1, so the joint model is off by far, docs/results.md "A wearer"),
    else the joint model's.

    Remembers its last answer: :class:`~.closed_loop.ClosedLoop` gives the estimator and the
    controller one instance, so the model is evaluated once per sample (same inputs, same floats)."""

    def __init__(self, model: PlantParams):
        self.model, self.geom = model, Geometry.from_params(model)
        self._key = self._val = None

    def __call__(self, m: Measurement) -> tuple[float, float]:
        """(x_c'' m/s^2, M(phi) m) at the measured angle, velocity and force (or measured x_c'')."""
        acc = m.cylinder_accel_m_s2
        if acc == acc:         # measured; the moment arm at the measured angle
            key = (m.joint_angle_rad, m.joint_velocity_rad_s, acc, None)   # 4 long: never a model key
            if key != self._key:
                self._val = acc, self.geom.kinematics(key[0], key[1])[1]
                self._key = key
            return self._val
        key = (m.joint_angle_rad, m.joint_velocity_rad_s, m.force_N)
        if key != self._key:
            # model.cylinder_acceleration's body, with its kinematics evaluated once for the arm too
            phi, dphi = key[0], key[1]
            _, arm, darm, _ = self.geom.kinematics(phi, dphi)
            self._val = arm * joint_acceleration(self.model, arm, key[2], arm * dphi, phi) + darm * dphi * dphi, arm
            self._key = key
        return self._val


class Estimator:
    """The observer node's core: eq. (8) + (11) advanced once per measurement."""

    def __init__(self, model: PlantParams, cfg: Config, initial_force_N: float = 0.0, valve_flow: str = "linear",
                 precompute_designs: bool = False):
        """``precompute_designs``: compute every leakage-rescheduling design now (a node: before the
        real-time phase) rather than at the first switch to it (DesignBank)."""
        joint = model                       # the joint model (x_c''): the configured one
        model = design_model(model, cfg)
        self.observer = RbfObserver(model, cfg.observer, cfg.loop.sample_period_s)
        self.valve = ValveFlowMap(model, valve_flow)
        self.loop_gain = LoopGainMap(model, cfg.controller, cfg.loop.sample_period_s)
        sch = self.loop_gain.schedule
        self._designs = (DesignBank(self.observer.design, model, sch.factors, precompute_designs)
                         if sch is not None else None)
        self._level = 0
        self.accel = _ModelAccel(joint)
        self.x0_A = initial_spool_A(model, initial_force_N)
        self.start_at_rest = cfg.observer.start_at_rest
        self.est = Estimate()
        self._prev = None  # (u over the past sample, x_c', x_c'') of the previous measurement

    def reset(self) -> None:
        self._prev = None
        self.loop_gain.reset()
        if self._level:
            self.observer.use_design(self._designs[0])
            self._level = 0

    def update(self, m: Measurement) -> Estimate:
        acc, _ = self.accel(m)
        obs = self.observer
        u = m.valve_command_V
        if self.valve.active:       # the voltage eq. (1) sees (ValveFlowMap)
            u = self.valve.effective(u, self.valve.gains(m))
        if self.loop_gain.active:   # and with the truth's gain (LoopGainMap)
            u *= self.loop_gain.observe(m.sample, m.force_N, m.valve_command_V, m.cylinder_velocity_m_s)
            level = self.loop_gain.leakage_level
            if level != self._level:   # leakage rescheduling: the prediction to t_k uses the new design
                obs.use_design(self._designs[level])
                self._level = level
        if self._prev is None:
            obs.reset(force_N=m.force_N, spool_A=self.x0_A)
            if self.start_at_rest:
                obs.start_at_rest(u, m.cylinder_velocity_m_s)
        else:
            obs.update(m.force_N, *self._prev)
        self._prev = (u, m.cylinder_velocity_m_s, acc)
        e = self.est
        e.sample, e.time_s = m.sample, m.time_s
        e.force_N, e.spool_A = obs.force_N, obs.spool_A
        e.residual_force_N_s, e.residual_spool_A_s = obs.nn_rate
        e.residual_force_accel_N_s2 = obs.disturbance_rate_N_s2
        e.innovation_N = obs.innovation_N
        e.leakage_level = self._level
        return e


class ForceLoop:
    """The controller node's core: one voltage per (measurement, estimate, reference) triple."""

    def __init__(self, kind: str, model: PlantParams, cfg: Config, valve_flow: str = "linear",
                 precompute_designs: bool = False):
        """``precompute_designs``: as :class:`Estimator`'s."""
        joint = model                       # the joint model (x_c''): the configured one
        if kind != "pid":      # the baseline as tuned, on the model as configured
            model = design_model(model, cfg)
        self.ctrl = make_controller(kind, model, cfg.controller, cfg.pid, cfg.loop.sample_period_s,
                                    cfg.loop.delay_samples)
        # the orifice map for the model-based laws; PID keeps eq. (1) (the baseline as tuned)
        self.valve = ValveFlowMap(model, valve_flow if kind != "pid" else "linear")
        self.loop_gain = LoopGainMap(model, cfg.controller, cfg.loop.sample_period_s, enabled=kind != "pid")
        sch = self.loop_gain.schedule
        self._designs = (DesignBank(self.ctrl.design, model, sch.factors, precompute_designs)
                         if sch is not None else None)
        self._level = 0
        self.accel = _ModelAccel(joint)
        self.inp = ControlInput()

    def reset(self) -> None:
        self.ctrl.reset()
        self.loop_gain.reset()
        if self._level:
            self.ctrl.use_design(self._designs[0])
            self._level = 0

    def compute(self, m: Measurement, e: Estimate, ref: tuple[float, float, float]) -> float:
        """Voltage for [t_k+1, t_k+2) from the sample at t_k."""
        inp = self.inp
        acc, arm = self.accel(m)
        inp.time_s, inp.force_N = m.time_s, m.force_N
        inp.cylinder_velocity_m_s, inp.cylinder_accel_m_s2, inp.moment_arm_m = m.cylinder_velocity_m_s, acc, arm
        inp.force_hat_N, inp.spool_hat_A = e.force_N, e.spool_A
        inp.nn_force_rate_N_s, inp.nn_spool_rate_A_s = e.residual_force_N_s, e.residual_spool_A_s
        inp.nn_force_accel_N_s2 = e.residual_force_accel_N_s2
        inp.ref_N, inp.ref_rate_N_s, inp.ref_accel_N_s2 = ref
        # the voltage eq. (1) sees for the one applied (ValveFlowMap, then LoopGainMap), and back
        u = m.valve_command_V
        gains = self.valve.gains(m) if self.valve.active else None
        if gains is not None:
            u = self.valve.effective(u, gains)
        if self.loop_gain.active:
            u *= self.loop_gain.observe(m.sample, m.force_N, m.valve_command_V, m.cylinder_velocity_m_s)
            # leakage rescheduling at the sample the observer's core switches: the level its estimate
            # carries (its own schedule could lag by samples this core missed, and a switch at another
            # sample than the observer's leaves the residual states shifted twice or not at all)
            level = e.leakage_level if e.leakage_level >= 0 else self.loop_gain.leakage_level
            if level != self._level:
                if self._designs is None or level >= len(self._designs.factors):
                    raise ValueError(f"estimate leakage level {level}: this controller's leakage schedule has "
                                     f"{0 if self._designs is None else len(self._designs.factors)} levels")
                self.ctrl.use_design(self._designs[level], e.force_N)
                self._level = level
        inp.u_applied_V = u
        v = self.ctrl.compute(inp)
        if self.loop_gain.active:
            v = self.loop_gain.command(v)
        return v if gains is None else self.valve.command(v, gains)
