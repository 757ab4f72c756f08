"""Velocity from a position channel: a model-aided alpha-beta filter (ROS-free).

A plain filtered difference lags and lets the quantisation noise through: measured on the emulator (``robust`` plant, 150 Hz first-order
difference filter, no noise) the lag of x_c' (~1.6 ms) alone cost 51 N of tracking error against
0.12 N with the true velocity, because eq. (1)'s n2 x_c' term (up to 2.3e5 N/s here) enters the
observer and the controller. So the velocity is predicted with the joint model instead and only
corrected by the position:

    predict (model acceleration a_k-1 from eq. (1), line 1, at the previous estimate and the
    measured F_L; cylinder: x_c'' = M phi'' + M' phi'^2):
        x-  = x + T v + T^2/2 a,      v- = v + T a
    correct with the measured position y_k:
        x = x- + alpha (y_k - x-),    v = v- + (beta / T) (y_k - x-)

with a double error pole at p = exp(-2 pi f_b T) (``filter.velocity_bandwidth_hz`` = f_b):
alpha = 1 - p^2, beta = (1 - p)^2. Model errors in the acceleration give a velocity error of about
their integral over 1/(2 pi f_b), not a lag of the whole velocity.
"""
from __future__ import annotations

import math

from ..core.model import Geometry, joint_acceleration
from ..core.params import PlantParams
from ..core.sensors import KinematicFilter

NAN = float("nan")


class AlphaBeta:
    """One channel: position and velocity estimate, predicted with a given acceleration."""

    def __init__(self, period_s: float, bandwidth_hz: float):
        p = math.exp(-2.0 * math.pi * bandwidth_hz * period_s)
        self.T, self.alpha, self.beta = period_s, 1.0 - p * p, (1.0 - p) ** 2
        self.x = self.v = 0.0
        self.started = False

    def update(self, y: float, accel: float) -> float:
        """Advance one sample with ``accel`` (over the past interval), correct with ``y``; return v."""
        if not self.started:
            self.x, self.v, self.started = y, 0.0, True
            return 0.0
        T = self.T
        x = self.x + T * self.v + 0.5 * T * T * accel
        v = self.v + T * accel
        r = y - x
        self.x, self.v = x + self.alpha * r, v + self.beta / T * r
        return self.v


class JointVelocity:
    """phi' and x_c' from the angle and position channels with eq. (1)'s joint model
    (``filter.velocity_method: model``). ``cylinder_accel_m_s2`` is NaN: the nodes evaluate the same
    joint model themselves."""

    cylinder_accel_m_s2 = NAN

    def __init__(self, plant: PlantParams, period_s: float, bandwidth_hz: float):
        self.p, self.geom = plant, Geometry.from_params(plant)
        self.phi = AlphaBeta(period_s, bandwidth_hz)
        self.xc = AlphaBeta(period_s, bandwidth_hz)
        self._acc = (0.0, 0.0)

    def update(self, phi_rad: float, xc_m: float, force_N: float) -> tuple[float, float]:
        """(phi' rad/s, x_c' m/s) at this sample; ``force_N`` is this sample's measured F_L."""
        dphi = self.phi.update(phi_rad, self._acc[0])
        dxc = self.xc.update(xc_m, self._acc[1])
        # the acceleration over the next interval, from this sample's estimate (eq. 1, line 1)
        _, arm, darm, _ = self.geom.kinematics(self.phi.x, dphi)
        ddphi = joint_acceleration(self.p, arm, force_N, arm * dphi, self.phi.x)
        self._acc = (ddphi, arm * ddphi + darm * dphi * dphi)
        return dphi, dxc


class KinematicVelocity:
    """phi', x_c' and x_c'' from the angle and position channels by the model-free
    :class:`~lepex_ros.core.sensors.KinematicFilter` (``filter.velocity_method: kinematic``): for a
    joint a person moves, whose acceleration the joint model gets wrong (the cuff torque is not in
    eq. (1) line 1; docs/results.md "A wearer"). The same filter as the sim's kinematic scenarios
    (core.closed_loop.KinematicSimDriver)."""

    def __init__(self, period_s: float, bandwidth_hz: float, order: int = 4):
        self.phi = KinematicFilter(period_s, bandwidth_hz, order)
        self.xc = KinematicFilter(period_s, bandwidth_hz, order)
        self.cylinder_accel_m_s2 = NAN      # until the first sample

    def update(self, phi_rad: float, xc_m: float, force_N: float) -> tuple[float, float]:
        """(phi' rad/s, x_c' m/s) at this sample (``force_N`` unused: no model); x_c'' in
        ``cylinder_accel_m_s2``."""
        dphi, _ = self.phi.update(phi_rad)
        dxc, self.cylinder_accel_m_s2 = self.xc.update(xc_m)
        return dphi, dxc


def joint_velocity(plant: PlantParams, period_s: float, section) -> JointVelocity | KinematicVelocity:
    """The velocity filter a ``daq.calibration.FilterSection`` asks for."""
    if section.velocity_method == "kinematic":
        return KinematicVelocity(period_s, section.velocity_bandwidth_hz, section.kinematic_order)
    return JointVelocity(plant, period_s, section.velocity_bandwidth_hz)
