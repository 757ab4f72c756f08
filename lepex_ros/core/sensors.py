"""Pressure transducers and A/D: white noise and quantisation on p_A, p_B, then F_L = A1 p_A - A2 p_B.

Also the joint's angle and position channels and a model-free velocity/acceleration filter for them
(:class:`JointChannels`, :class:`KinematicFilter` of order 3 or 4; the ``wearer`` scenario, issue 13 item 7).
"""
from __future__ import annotations

import math

import numpy as np

from .params import PlantParams, SensorParams


class PressureSensors:
    """Two pressure channels over 0..range with ``adc_bits`` quantisation and Gaussian noise.

    Noise is drawn in blocks from a seeded generator so the per-sample cost is an index, not a call.
    """

    BLOCK = 4096

    def __init__(self, sp: SensorParams, plant: PlantParams):
        self.sp, self.a1, self.a2 = sp, plant.area_A_m2, plant.area_B_m2
        self.lsb_Pa = sp.pressure_range_Pa / (2**sp.adc_bits - 1) if sp.adc_bits else 0.0
        self._rng = np.random.default_rng(sp.seed)
        self._noise = (self._rng.standard_normal((self.BLOCK, 2)) * sp.pressure_noise_std_Pa).tolist()
        self._i = 0
        self.exact = sp.pressure_noise_std_Pa == 0.0 and sp.adc_bits == 0

    def _channel(self, p: float, noise: float) -> float:
        p = min(max(p + noise, 0.0), self.sp.pressure_range_Pa)
        if self.lsb_Pa:
            p = round(p / self.lsb_Pa) * self.lsb_Pa
        return p

    def measure(self, pa: float, pb: float) -> tuple[float, float, float]:
        """Return measured (p_A Pa, p_B Pa, F_L N)."""
        if self.exact:
            return pa, pb, self.a1 * pa - self.a2 * pb
        if self._i == self.BLOCK:
            # Python floats: indexing a numpy block costs more than the arithmetic (same values)
            self._noise = (self._rng.standard_normal((self.BLOCK, 2)) * self.sp.pressure_noise_std_Pa).tolist()
            self._i = 0
        na, nb = self._noise[self._i]
        self._i += 1
        ma, mb = self._channel(pa, na), self._channel(pb, nb)
        return ma, mb, self.a1 * ma - self.a2 * mb


class KinematicFilter:
    """Position, velocity and acceleration of one channel by a model-free alpha-beta-gamma filter.

    For a joint driven by a person (core/wearer.py) the joint model's acceleration is wrong (the cuff
    torque is not in eq. (1) line 1), so neither the prediction of ``daq.velocity.JointVelocity`` nor
    the model's x_c'' can be used. This filter predicts with constant acceleration only,
    x- = x + T v + T^2/2 a, v- = v + T a, a- = a, and corrects with the measured position y_k by the
    gains (numerically, Ackermann) that put the error poles (I - K C) Phi at a triple pole
    exp(-2 pi f_b T). Its errors come from jerk (lag ~ jerk / (2 pi f_b)^2 in velocity) and from the
    position noise (amplified ~ (2 pi f_b)^k in the k-th derivative).

    ``order`` 4: constant jerk instead (a fourth state j, x- adds T^3/6 j, v- T^2/2 j, a- T j; a
    quadruple pole): exact on a cubic, its lag comes from the snap. On the `wearer` gait (harmonics
    up to ~4 Hz) it lags less at a lower bandwidth, so it passes less position noise: measured x_c'
    error rms 5.9e-4 m/s at 20 Hz against 7.4e-4 m/s for order 3 at 40 Hz, x_c'' 0.12 against 0.20 m/s^2
    (docs/results.md, "The wearer").
    """

    def __init__(self, period_s: float, bandwidth_hz: float, order: int = 3):
        from .discrete import ackermann
        from .params import ParameterError

        if not (isinstance(bandwidth_hz, (int, float)) and 0.0 < bandwidth_hz < 0.5 / period_s):
            raise ParameterError("kinematic filter", "bandwidth_hz", bandwidth_hz,
                                 f"(0, {0.5 / period_s:g}) Hz (below the Nyquist frequency)")
        if order not in (3, 4):
            raise ParameterError("kinematic filter", "order", order, "3 (constant acceleration) or 4 (constant jerk)")
        T = period_s
        # the Taylor model of constant acceleration (order 3) or constant jerk (order 4)
        phi = np.array([[T ** (j - i) / math.factorial(j - i) if j >= i else 0.0 for j in range(order)]
                        for i in range(order)])
        c = np.zeros(order)
        c[0] = 1.0
        z = math.exp(-2.0 * math.pi * bandwidth_hz * T)
        # observer of the pair (Phi, C Phi): eig(Phi - K C Phi) = eig((I - K C) Phi)
        k = ackermann(phi.T, (c @ phi), [z] * order)
        self.T, self.gain, self.order = T, tuple(float(g) for g in k), order
        self._phi = phi
        self.x = self.v = self.a = self.j = 0.0
        self.started = False

    def update(self, y: float) -> tuple[float, float]:
        """Correct with the position ``y`` at this sample; return (velocity, acceleration)."""
        if not self.started:
            self.x, self.v, self.a, self.j, self.started = y, 0.0, 0.0, 0.0, True
            return 0.0, 0.0
        T = self.T
        if self.order == 4:
            h2, h3 = 0.5 * T * T, T * T * T / 6.0
            x = self.x + T * self.v + h2 * self.a + h3 * self.j
            v = self.v + T * self.a + h2 * self.j
            a = self.a + T * self.j
            r = y - x
            kx, kv, ka, kj = self.gain
            self.x, self.v, self.a, self.j = x + kx * r, v + kv * r, a + ka * r, self.j + kj * r
            return self.v, self.a
        x = self.x + T * self.v + 0.5 * T * T * self.a
        v = self.v + T * self.a
        r = y - x
        kx, kv, ka = self.gain
        self.x, self.v, self.a = x + kx * r, v + kv * r, self.a + ka * r
        return self.v, self.a


class JointChannels:
    """The angle and position channels as the rig's A/D delivers them, and their model-free derivatives.

    ``lsb``/``noise``: (angle rad, position m) quantum and white-noise std (from config/rig_daq.yaml's
    joint_angle and cylinder_position channels: the rig's converters and transducers); the velocity
    and x_c'' by :class:`KinematicFilter` at ``bandwidth_hz``.
    """

    def __init__(self, period_s: float, bandwidth_hz: float, lsb: tuple[float, float], noise: tuple[float, float],
                 seed: int = 13, order: int = 3):
        self.phi = KinematicFilter(period_s, bandwidth_hz, order)
        self.xc = KinematicFilter(period_s, bandwidth_hz, order)
        self.lsb, self.noise = lsb, noise
        self._rng = np.random.default_rng(seed)
        self.cylinder_accel_m_s2 = 0.0

    def measure(self, phi_rad: float, xc_m: float) -> tuple[float, float, float, float]:
        """(phi rad, x_c m) as measured, and (phi' rad/s, x_c' m/s) from them."""
        n = self._rng.standard_normal(2)
        out = []
        for val, q, s, z in ((phi_rad, self.lsb[0], self.noise[0], n[0]), (xc_m, self.lsb[1], self.noise[1], n[1])):
            val += s * float(z)
            out.append(round(val / q) * q if q else val)
        dphi, _ = self.phi.update(out[0])
        dxc, self.cylinder_accel_m_s2 = self.xc.update(out[1])
        return out[0], out[1], dphi, dxc
