"""The core of ``lepex bench``: observer + controller compute per tick, no ROS.

:func:`bench_core` runs the offline closed loop of ``lepex sim`` (``core.closed_loop.ClosedLoop``:
``SimDriver`` -> ``Estimator.update`` -> reference -> ``ForceLoop.compute`` -> ``SimDriver.advance``)
and times the two calls the observer and controller nodes make per sample with ``perf_counter_ns``:
p50 / p99 / max per tick and as a fraction of the sample period (the 1 ms budget). ``compute_fraction_of_budget`` is the
median over the period, the definition ``lepex sim`` uses for its key of that name; the reference
(its own node in the stack) is timed apart and not included.

:func:`numpy_vs_floats` measures the lever of the neural parts: each RBF layer's per-tick work
(activations, output, weight update) through the objects' own numpy code against a plain-float
implementation of the same arithmetic (checked to agree), per layer.
"""
from __future__ import annotations

import math
import random
import time
from operator import mul

import numpy as np

from ...core.closed_loop import ClosedLoop
from ...core.loop import Estimator, ForceLoop
from ...core.metrics import latency_stats_ms

__all__ = ["bench_core", "numpy_vs_floats"]


def _stats_us(ns: np.ndarray) -> dict:
    """p50 / p99 / max / mean in microseconds (``latency_stats_ms`` of the same values, scaled)."""
    s = latency_stats_ms(ns / 1e9)
    return {k: (v * 1e3 if k != "n" and v is not None else v) for k, v in s.items()}


def bench_core(cfg, scenario, controller: str = "adaptive", duration_s: float = 10.0, reference=None) -> dict:
    """Per-tick compute of ``Estimator.update`` + ``ForceLoop.compute`` over a simulated run."""
    T = cfg.loop.sample_period_s
    n = int(round(duration_s / T)) + 1
    cl = ClosedLoop(cfg, scenario, controller, reference, clock=time.perf_counter_ns)
    obs_ns = np.empty(n, dtype=np.int64)
    ctl_ns = np.empty(n, dtype=np.int64)
    ref_ns = np.empty(n, dtype=np.int64)
    wall0 = time.perf_counter()
    for k, tick in enumerate(cl.run(n)):
        t0, t1, t2, t3 = tick.stamps          # around Estimator.update, reference.sample, ForceLoop.compute
        obs_ns[k], ref_ns[k], ctl_ns[k] = t1 - t0, t2 - t1, t3 - t2
    wall = time.perf_counter() - wall0
    total = obs_ns + ctl_ns
    budget_ns = T * 1e9
    return {
        "scenario": scenario.name, "controller": controller, "ticks": int(n), "duration_s": float(duration_s),
        "sample_period_s": float(T), "wall_s": float(wall),
        "observer_us": _stats_us(obs_ns), "controller_us": _stats_us(ctl_ns), "reference_us": _stats_us(ref_ns),
        "compute_us": _stats_us(total),
        "compute_fraction_of_budget": float(np.median(total) / budget_ns),
        "compute_fraction_of_budget_p99": float(np.percentile(total, 99) / budget_ns),
        "compute_fraction_of_budget_max": float(total.max() / budget_ns),
        "definition": "Estimator.update + ForceLoop.compute per tick (perf_counter_ns), over the sample period; "
                      "compute_fraction_of_budget = median / T (as lepex sim)",
    }


# ----------------------------------------------------------------------------- numpy vs plain floats
def _float_layer(layer):
    """A plain-float twin of an :class:`~lepex_ros.core.rbf.RbfLayer`: f(*x) -> list of activations."""
    centres = [tuple(float(c) for c in row) for row in layer.centres]
    inv_scale = [float(s) for s in layer.inv_scale]
    w = [float(x) for x in layer._inv_2w2]
    exp = math.exp
    if len(w) == 2:
        (s0, s1), (w0, w1) = inv_scale, w

        def f(x0, x1):
            v0, v1 = x0 * s0, x1 * s1
            return [exp(-((c0 - v0) ** 2 * w0 + (c1 - v1) ** 2 * w1)) for c0, c1 in centres]
    elif len(w) == 3:
        (s0, s1, s2), (w0, w1, w2) = inv_scale, w

        def f(x0, x1, x2):
            v0, v1, v2 = x0 * s0, x1 * s1, x2 * s2
            return [exp(-((c0 - v0) ** 2 * w0 + (c1 - v1) ** 2 * w1 + (c2 - v2) ** 2 * w2))
                    for c0, c1, c2 in centres]
    else:
        def f(*x):
            v = [xi * si for xi, si in zip(x, inv_scale)]
            return [exp(-sum((ci - vi) ** 2 * wi for ci, vi, wi in zip(c, v, w))) for c in centres]
    return f


def _time_per_call_us(fn, inputs) -> float:
    clock = time.perf_counter_ns
    out = np.empty(len(inputs), dtype=np.int64)
    for i, x in enumerate(inputs):
        t0 = clock()
        fn(x)
        out[i] = clock() - t0
    return float(np.median(out) / 1e3)


def numpy_vs_floats(cfg, scenario, controller: str = "adaptive", calls: int = 2000, seed: int = 0) -> dict:
    """Median us per tick of each NN layer's work, numpy (the code as it is) vs plain floats."""
    T = cfg.loop.sample_period_s
    model = scenario.model_params(cfg.plant)
    obs = Estimator(model, cfg, scenario.initial_force_N).observer
    loop = ForceLoop(controller, model, cfg)
    rng = random.Random(seed)
    out: dict = {"calls": calls, "layers": {}}

    def inputs(layer):
        scales = [1.0 / float(s) for s in layer.inv_scale]
        return [tuple(rng.uniform(-1.2, 1.2) * s for s in scales) for _ in range(calls)]

    # observer: S_1(F, x_v, u), W (2 x n) . S, outer-product update and damping (RbfObserver.update)
    op = obs.op
    a_obs, b_obs = T * op.learning_rate * 0.01, 1.0 - T * op.damping * 0.01
    dir0, dir1 = float(obs._dir[0]), float(obs._dir[1])
    W = obs.W

    def obs_numpy(x):
        obs.nn_term(*x)
        dw = np.multiply.outer(obs._dir, obs.basis.out, out=obs._dW)
        dw *= a_obs
        W.__isub__(dw)
        W.__imul__(b_obs)

    fl_obs = _float_layer(obs.basis)
    Wf = [list(map(float, W[0])), list(map(float, W[1]))]

    def obs_floats(x):
        s = fl_obs(*x)
        g0, g1 = sum(map(mul, Wf[0], s)), sum(map(mul, Wf[1], s))
        k0, k1 = a_obs * dir0, a_obs * dir1
        Wf[0] = [(w - k0 * si) * b_obs for w, si in zip(Wf[0], s)]
        Wf[1] = [(w - k1 * si) * b_obs for w, si in zip(Wf[1], s)]
        return g0, g1

    layers = [("observer", obs.basis, obs_numpy, obs_floats)]
    nn = getattr(loop.ctrl, "nn", None)
    if nn is not None and nn.cp.nn_enabled:
        Wc = [float(w) for w in nn.W]
        g, sg = nn.cp.adaptation_gain, nn.cp.sigma
        decay = math.exp(-g * sg * T)
        fl_ctl = _float_layer(nn.basis)

        def ctl_numpy(x):
            nn.output(*x)
            nn.adapt(0.01)

        def ctl_floats(x):
            nonlocal Wc
            s = fl_ctl(*x)
            y = sum(map(mul, Wc, s))
            k = g * T * 0.01
            Wc = [(w - k * si) * decay for w, si in zip(Wc, s)]
            return y

        layers.append(("controller", nn.basis, ctl_numpy, ctl_floats))

    total_np = total_fl = best = 0.0
    for name, layer, f_np, f_fl in layers:
        xs = inputs(layer)
        diff = max(abs(a - b) for a, b in zip(layer(*xs[0]).tolist(), _float_layer(layer)(*xs[0])))
        for f in (f_np, f_fl):                       # warm-up
            for x in xs[:50]:
                f(x)
        t_np, t_fl = _time_per_call_us(f_np, xs), _time_per_call_us(f_fl, xs)
        out["layers"][name] = {"neurons": int(layer.neurons), "dims": int(layer.centres.shape[1]),
                               "numpy_us": t_np, "floats_us": t_fl, "faster": "floats" if t_fl < t_np else "numpy",
                               "max_abs_activation_diff": float(diff)}
        total_np += t_np
        total_fl += t_fl
        best += min(t_np, t_fl)
    out.update(numpy_us=total_np, floats_us=total_fl, best_mix_us=best,
               saving_us_per_tick=total_np - best,
               definition="median us per tick of an RBF layer's activations + output + weight update; "
                          "numpy = the objects' own code, floats = the same arithmetic on Python floats")
    return out
