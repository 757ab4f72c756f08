"""The per-sample order of the sampled-data force loop, written once (no ROS).

Sample k (t_k = k T):

1. ``driver.sample()``: the plant at t_k; the measurement carries the voltage held over [t_k, t_k+1);
2. ``Estimator.update(m)``: the observer advanced from t_k-1 to t_k;
3. ``reference.sample(m.time_s)``: (r N, r' N/s, r'' N/s^2) at t_k;
4. ``ForceLoop.compute(m, e, r)``: the voltage (V) for [t_k+1, t_k+2);
5. ``driver.advance(u)``: integrate [t_k, t_k+1) with the voltage committed one sample earlier, then
   commit ``u`` (zero-order hold, one-sample computation delay; ``loop.delay_samples`` d puts it on
   the valve over [t_k+d, t_k+d+1)).

:meth:`ClosedLoop.answer` is 2-4 (the loop manager, ``ros.loop_manager``, runs the same order
through the nodes' components, with their input checks), :meth:`ClosedLoop.step` 1-4 and :meth:`ClosedLoop.advance` 5, apart so
that a caller can change the command on its way to the driver (``bench.stall`` drops it during a
stall); :meth:`ClosedLoop.run` strings n samples together (``core.sim``, ``bench.core``).
"""
from __future__ import annotations

from typing import Callable, Iterator, NamedTuple

from .components.reference import start_blend
from .loop import Estimate, Estimator, ForceLoop, Measurement, SimDriver
from .params import Config, ParameterError
from .references import Reference
from .scenarios import Scenario
from .sensors import JointChannels

__all__ = ["ClosedLoop", "Tick", "KinematicSimDriver", "joint_channels", "sim_driver"]

JOINT_SENSING = ("truth", "kinematic")


def joint_channels(cfg: Config, scenario: Scenario, daq=None) -> JointChannels:
    """The angle and position channels of ``scenario``'s kinematic sensing: the rig's A/D quanta and
    transducer noise (``daq``: a ``daq.calibration`` config, default config/rig_daq.yaml) and its
    :class:`~.sensors.KinematicFilter` (bandwidth, order) at the loop's period. One constructor for
    :class:`KinematicSimDriver` and the batch loop (core.batch_loop), so both get the same numbers."""
    if daq is None:
        from ..daq.calibration import default_daq_config_path, load_daq_config

        daq = load_daq_config(default_daq_config_path())
    cal = (daq.inputs["joint_angle"], daq.inputs["cylinder_position"])
    lsb = tuple(abs(c.gain) * (c.range_max_V - c.range_min_V) / (2**c.bits - 1) for c in cal)
    return JointChannels(cfg.loop.sample_period_s, scenario.kinematic_bandwidth_hz, lsb,
                         tuple(c.noise_std for c in cal), order=scenario.kinematic_filter_order)


class KinematicSimDriver(SimDriver):
    """A :class:`SimDriver` whose measurement carries the angle and position as the rig's A/D gives them
    (config/rig_daq.yaml: 16-bit converters, the transducers' noise) and phi', x_c' from them by the
    model-free :class:`~.sensors.KinematicFilter` (``scenario.joint_sensing == 'kinematic'``).

    Why not ``daq.velocity.JointVelocity``: it predicts with the joint model, which has no wearer in it
    (docs/results.md, "The wearer": what that costs)."""

    def __init__(self, cfg: Config, scenario: Scenario):
        super().__init__(cfg, scenario)
        self.joint = joint_channels(cfg, scenario)
        self._sampled = -1

    def sample(self) -> Measurement:
        m = super().sample()
        if self._sampled != self.k:         # the filters advance once per sample
            self._sampled = self.k
            self._joint = self.joint.measure(m.joint_angle_rad, m.cylinder_position_m)
        m.joint_angle_rad, m.cylinder_position_m, m.joint_velocity_rad_s, m.cylinder_velocity_m_s = self._joint
        m.cylinder_accel_m_s2 = self.joint.cylinder_accel_m_s2    # the filter's x_c'', what the loop uses
        return m


def sim_driver(cfg: Config, scenario: Scenario) -> SimDriver:
    """The sim backend of ``scenario``: :class:`SimDriver`, or :class:`KinematicSimDriver` for
    ``joint_sensing == 'kinematic'``."""
    if scenario.joint_sensing not in JOINT_SENSING:
        raise ParameterError(f"scenario {scenario.name!r}", "joint_sensing", scenario.joint_sensing,
                             " | ".join(JOINT_SENSING))
    return KinematicSimDriver(cfg, scenario) if scenario.joint_sensing == "kinematic" else SimDriver(cfg, scenario)


def _no_clock() -> int:
    """The clock of an untimed loop: one code path for timed and untimed, at ~0.1 us a sample."""
    return 0


class Tick(NamedTuple):
    """What one sample produced. ``measurement`` and ``estimate`` are the driver's and the estimator's
    reused objects: valid until the next sample."""

    measurement: Measurement
    estimate: Estimate
    reference: tuple[float, float, float]   # (r N, r' N/s, r'' N/s^2) at t_k
    command_V: float                          # for [t_k+1, t_k+2), as the controller returned it (the driver saturates)
    stamps: tuple                             # clock() before the observer, the reference, the controller, and after it


class ClosedLoop:
    """Driver, estimator, reference and controller stepped in the order of the module docstring.

    ``driver``: any backend with ``sample()`` / ``advance(u_V)`` (default :func:`sim_driver` of
    ``scenario``, e.g. a ``daq.driver.DaqDriver``). ``clock``: called around each of the three compute
    stages (``time.perf_counter_ns`` to time them; default none, the stamps are 0). The pieces are
    public: ``driver``, ``estimator``, ``loop`` (the :class:`ForceLoop`), ``profile`` (the reference
    profile) and ``reference``: what is delivered, set at the first sample to
    :func:`~.components.reference.start_blend` of the profile from the measured force (the bumpless
    start, ``loop.start_blend_s``; the profile itself when the start is on it, as the sim backend's).
    """

    def __init__(self, cfg: Config, scenario: Scenario, controller: str = "adaptive",
                 reference: Reference | None = None, driver=None, clock: Callable[[], float] | None = None):
        model = scenario.model_params(cfg.plant)
        self.driver = driver if driver is not None else sim_driver(cfg, scenario)
        flow = scenario.model_valve_flow
        self.estimator = Estimator(model, cfg, scenario.initial_force_N, valve_flow=flow)
        self.loop = ForceLoop(controller, model, cfg, valve_flow=flow)
        # one x_c'' per sample for both (the same measurement, the same model): the measurement's own
        # when the driver carries one (KinematicSimDriver), else the joint model's
        self.loop.accel = self.estimator.accel
        self.reference = self.profile = reference or scenario.reference
        self._loop_params = cfg.loop
        self._started = False
        self._clock = clock or _no_clock

    def reset(self) -> None:
        """Observer and controller afresh (the driver and the reference keep their state)."""
        self.estimator.reset()
        self.loop.reset()

    def answer(self, m: Measurement) -> Tick:
        """Steps 2-4: the estimate, reference and command answering the sample ``m`` (taken at t_k)."""
        clock = self._clock
        t0 = clock()
        e = self.estimator.update(m)
        t1 = clock()
        if not self._started:       # the bumpless start: from the first measured force into the profile
            self._started = True
            self.profile = self.reference       # (a caller may have set another before the first sample)
            self.reference = start_blend(self.profile, m.force_N, self._loop_params)
        r = self.reference.sample(m.time_s)
        t2 = clock()
        u = self.loop.compute(m, e, r)
        return Tick(m, e, r, u, (t0, t1, t2, clock()))

    def step(self) -> Tick:
        """Steps 1-4: sample the driver at t_k and answer it; :meth:`advance` with the command follows."""
        return self.answer(self.driver.sample())

    def advance(self, u_V: float) -> None:
        """Step 5: the driver integrates [t_k, t_k+1) and commits ``u_V`` (V)."""
        self.driver.advance(u_V)

    def run(self, n: int) -> Iterator[Tick]:
        """``n`` samples (t_0 .. t_n-1), each yielded before the driver advances with its command.

        No advance after the last: the plant is integrated over [t_0, t_n-1] only, and a rig is sent
        no command past the end of the run.
        """
        for k in range(n):
            tick = self.step()
            yield tick
            if k < n - 1:
                self.advance(tick.command_V)
