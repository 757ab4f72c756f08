"""Gaussian radial-basis layers S_1 (observer, eq. (7)) and S_2 (controller, eq. (18))."""
from __future__ import annotations

import itertools
import math

import numpy as np


def grid_shape(neurons: int, dims: int) -> tuple[int, ...]:
    """The most even factorisation of ``neurons`` into ``dims`` grid sizes, largest first (16, 3 -> 4, 2, 2)."""
    best = None
    for combo in itertools.product(range(1, neurons + 1), repeat=dims - 1):
        prod = math.prod(combo)
        if neurons % prod:
            continue
        shape = tuple(sorted((*combo, neurons // prod), reverse=True))
        if best is None or shape[0] - shape[-1] < best[0] - best[-1]:
            best = shape
    return best


class RbfLayer:
    """Gaussian RBFs on a regular grid over the normalised input box [-1, 1]^d.

    ``S_j(v) = exp(-sum_i (v_i - c_ji)^2 / (2 w_i^2))`` with ``v = H x`` (H = diag(1/scale)), the
    width ``w_i`` equal to the grid spacing of dimension i (1 for a single centre). The output vector
    is written into a preallocated array: :meth:`__call__` allocates nothing per call beyond numpy's
    temporaries of size ``neurons``.
    """

    def __init__(self, neurons: int, scales: tuple[float, ...]):
        dims = len(scales)
        shape = grid_shape(neurons, dims)
        axes = [np.linspace(-1.0, 1.0, n) if n > 1 else np.zeros(1) for n in shape]
        self.centres = np.array(list(itertools.product(*axes)))          # (neurons, dims)
        widths = np.array([2.0 / (n - 1) if n > 1 else 1.0 for n in shape])
        self.inv_scale = 1.0 / np.asarray(scales, dtype=float)
        self._inv_2w2 = 1.0 / (2.0 * widths**2)
        # why: per-call cost at 1 kHz is numpy's call overhead, not arithmetic. Python-float scales
        # (same IEEE products as the numpy ones), and the weights negated so that the dot gives the
        # exponent directly: d^2 . (-w) = -(d^2 . w) bit for bit (rounding is sign-symmetric)
        self._scale_f = tuple(self.inv_scale.tolist())
        self._neg_inv_2w2 = -self._inv_2w2
        self.out = np.zeros(neurons)
        self._v = np.zeros(dims)
        self._d = np.zeros_like(self.centres)

    @property
    def neurons(self) -> int:
        return self.out.size

    def __call__(self, *x: float) -> np.ndarray:
        """Activations for the physical input ``x`` (same order and units as ``scales``)."""
        v, d, out = self._v, self._d, self.out
        for i, si in enumerate(self._scale_f):
            v[i] = x[i] * si
        np.subtract(self.centres, v, out=d)
        np.square(d, out=d)
        np.dot(d, self._neg_inv_2w2, out=out)
        np.exp(out, out=out)
        return out
