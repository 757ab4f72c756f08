"""Pressure transducers and A/D: white noise and quantisation on p_A, p_B, then F_L = A1 p_A - A2 p_B."""
from __future__ import annotations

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
        self._noise = self._rng.standard_normal((self.BLOCK, 2)) * sp.pressure_noise_std_Pa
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
            self._noise = self._rng.standard_normal((self.BLOCK, 2)) * self.sp.pressure_noise_std_Pa
            self._i = 0
        na, nb = self._noise[self._i]
        self._i += 1
        ma, mb = self._channel(pa, float(na)), self._channel(pb, float(nb))
        return ma, mb, self.a1 * ma - self.a2 * mb
