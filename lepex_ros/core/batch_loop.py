"""B independent closed loops advanced together, one tick per sample (issue 15 item 1, no ROS).

:class:`BatchLoop` holds B loops of one plant kind, sample period, sub-steps, integrator and length,
each with its own :class:`~.params.Config`, :class:`~.scenarios.Scenario` (truth, model errors,
sensor seed) and reference, and steps them in :class:`~.closed_loop.ClosedLoop`'s per-sample order:

1. sample the :class:`~.batch_plant.BatchPlant` at t_k through the pressure sensors (one seeded
   generator per element drawing the blocks its scalar :class:`~.sensors.PressureSensors` draws);
   with ``joint_sensing`` 'kinematic' also through the angle and position channels and their
   :class:`~.sensors.KinematicFilter` (:class:`~.closed_loop.KinematicSimDriver`: state (B, 2 channels)
   per derivative, order 3 or 4 per element, the generators' draws the scalar's), whose x_c' and x_c''
   the observer and the law use (the measurement's ``cylinder_accel_m_s2``, :class:`~.loop._ModelAccel`) in place of the plant's x_c'
   and the joint model's x_c'';
   with ``controller.gain_adaptation`` (core.loop_gain, a mask per element) the loop-gain RLS fed the
   measurement at t_k before the observer propagates (:class:`~.loop.Estimator`'s order): theta (3 x
   (B,)), P (9 x (B,)), the model's valve, g, each written out elementwise as the scalar
   :class:`~.loop_gain.LoopGainEstimator` (no reduction: bit for bit), one state per element for the
   observer's and the law's maps (they are fed the same measurement); the observer and the law see g u;
2. the RBF observer, eq. (8) + (11), advanced from t_k-1 to t_k (arrays (B,), weights (B, 2, 16));
3. the references at t_k (each distinct reference sampled once per tick by its scalar ``sample``), with
   :class:`~.closed_loop.ClosedLoop`'s bumpless start (``loop.start_blend_s``): an element whose first
   measured force is off its profile's start gets the blend from it (its own row, the blend's ``sample``);
4. the adaptive law (:class:`~.controllers.AdaptiveBackstepping`, ``delay_samples`` 1): residual
   regression RLS with (B, n, n) covariances, residual filter, delay-compensated prediction, flat or
   exact feedforward, state feedback, NN term eq. (18) with update (20) (dead zone, projection),
   oscillation monitor (freeze, decay, robust fallback) and quiet hold, every branch a mask; with the
   loop-gain adaptation its voltage sent as v / g, saturated (:class:`~.loop_gain.LoopGainMap`);
5. integrate [t_k, t_k+1) with the committed voltages, then commit the new ones (ZOH, one sample).

Every constant is taken from the scalar objects built for each element (the same constructors, so
the same gains), and the arithmetic is the scalar code's in its order, over arrays (the RBF layers
factorised over their grid, a few ulp: see :class:`_Rbf`): each element equals its own
:func:`~.sim.run_closed_loop` to float rounding (test/test_batch_loop.py, <= 1e-9 N; measured
<= 2e-12 N). Why the scalar loop is not the batch of one: a batch of one costs ~10x the scalar loop
(numpy's per-call overhead on arrays of one; docs/BENCHMARKS.md), so ``lepex sim``, the ROS nodes
and small groups keep the scalar code, and the tests hold the two to each other.
Not batched (:func:`unsupported` names why; callers run those loops with the scalar path):
controllers other than ``adaptive``, ``loop.delay_samples`` > 1, the observer's residual learning,
the ``wearer`` plant (imposed motion) and ``model_valve_flow`` 'orifice', and a batch whose elements
differ in plant kind, period, sub-steps, integrator, length, neuron counts or ``joint_sensing``
(truth-sensed and kinematic elements go to separate batches: :func:`batch_key`).

Throughput against B: ``python -m lepex_ros.core.batch_loop`` (``lepex bench --offline`` too).
"""
from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .batch_plant import BatchPlant
from .controllers import AdaptiveBackstepping
from .loop import Estimator, ForceLoop, design_model
from .loop_gain import LoopGainEstimator, leakage_scaled
from .model import Geometry
from .params import Config
from .references import Reference
from .scenarios import Scenario
from .sensors import PressureSensors

__all__ = ["BatchElement", "BatchLoop", "run_batch_closed_loop", "unsupported", "batch_key", "min_batch"]

# Below this many loops the scalar loop is faster: measured on this 2-core machine (lepex bench
# --offline, `robust`, rk4 @10): scalar 7.5 plant-s/s, batch loop B=8 5.3, B=32 21.8 (crossover ~12).
MIN_BATCH = 16
MIN_BATCH_ENV = "LEPEX_BATCH_LOOP_MIN"


def min_batch() -> int:
    """The smallest group that callers (campaign, sweep) run in a :class:`BatchLoop`: ``$LEPEX_BATCH_LOOP_MIN``
    if set (read in each worker process: tests set 2; a faster or slower machine has another crossover),
    else :data:`MIN_BATCH`."""
    import os

    v = os.environ.get(MIN_BATCH_ENV, "")
    try:
        return max(1, int(v)) if v else MIN_BATCH
    except ValueError:
        raise ValueError(f"${MIN_BATCH_ENV}: got {v!r}; allowed: integer >= 1") from None

# the trace fields run_closed_loop records (core/sim.py TRACE_FIELDS); compute_s is the batch tick / B
TRACE_FIELDS = ("t_s", "ref_N", "force_N", "force_meas_N", "force_hat_N", "spool_A", "spool_hat_A",
                "u_V", "u_cmd_V", "joint_angle_rad", "cylinder_velocity_m_s", "compute_s")


@dataclass(frozen=True)
class BatchElement:
    """One loop of a batch: what :func:`~.sim.run_closed_loop` takes (``controller`` 'adaptive')."""

    cfg: Config
    scenario: Scenario
    reference: Reference | None = None
    duration_s: float | None = None
    controller: str = "adaptive"


JOINT_SENSING = ("truth", "kinematic")


def _n_samples(el: BatchElement) -> int:
    duration = el.scenario.duration_s if el.duration_s is None else el.duration_s
    return int(round(duration / el.cfg.loop.sample_period_s)) + 1


def unsupported(el: BatchElement) -> str:
    """Why ``el`` cannot run in a :class:`BatchLoop` (``''``: it can)."""
    cfg = el.cfg
    if el.controller != "adaptive":
        return f"controller {el.controller!r} (only 'adaptive' is batched)"
    if cfg.loop.delay_samples != 1:
        return f"loop.delay_samples {cfg.loop.delay_samples} (only 1 is batched)"
    if el.scenario.joint_sensing not in JOINT_SENSING:
        return f"joint_sensing {el.scenario.joint_sensing!r} (only {', '.join(JOINT_SENSING)} are batched)"
    if el.scenario.plant not in ("eq1", "two_chamber"):
        return f"plant {el.scenario.plant!r} (only eq1, two_chamber are batched: not the wearer's imposed motion)"
    if el.scenario.model_valve_flow != "linear":
        return f"model_valve_flow {el.scenario.model_valve_flow!r} (only 'linear' is batched)"
    op = cfg.observer
    if op.residual_learning_rate > 0.0 and op.nn_output_scale > 0.0 and op.disturbance_pole_rad_s > 0.0:
        return "observer residual learning (observer.residual_learning_rate > 0)"
    return ""


def batch_key(el: BatchElement) -> tuple:
    """Elements with equal keys (and :func:`unsupported` empty) can share one :class:`BatchLoop`.

    ``joint_sensing`` is in the key: a batch is all truth-sensed or all kinematic (bandwidth and filter
    order may differ per element)."""
    cfg = el.cfg
    return (el.scenario.plant, cfg.loop.sample_period_s, cfg.loop.plant_substeps, cfg.loop.plant_integrator,
            _n_samples(el), cfg.observer.neurons, cfg.controller.neurons, cfg.controller.residual_regression_order,
            el.scenario.joint_sensing)


def _arr(values) -> np.ndarray:
    return np.array(values, dtype=float)


# Why matmul and not einsum: the scalar code's products are BLAS ddot/dgemv calls (``W @ S``,
# ``np.dot(P, phi)``); stacked matmul gives each row the same kernel's result bit for bit (checked
# against the scalar calls, B = 1..384), einsum and (a * b).sum() sum in another order (~1 ulp apart
# for most rows), and a saturated oscillation amplifies one ulp to 1e-7 N within 100 samples.
def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of (B, n) arrays, as the scalar ``a[i] @ b[i]``."""
    return np.matmul(a[:, None, :], b[:, :, None])[:, 0, 0]


def _matvec(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(B, m, n) @ (B, n) -> (B, m), as the scalar ``np.dot(A[i], x[i])``."""
    return np.matmul(A, x[:, :, None])[:, :, 0]


class _Rbf:
    """B Gaussian RBF layers on one grid (:class:`~.rbf.RbfLayer`'s centres and widths), each with its
    own input scales; activations (B, neurons).

    ``factorise`` False (``BatchLoop(rbf="exact")``, the default): the scalar layer's operations,
    (c - x s)^2 then ``np.dot`` with -1/(2 w^2) (the same BLAS kernel on (B N, dims) rows: bit for bit
    the scalar's, checked) and one exponential per neuron. True (``rbf="factorised"``): the centres
    are a product grid (itertools.product of the axes), so the Gaussian factorises: S_j = prod_i
    exp(-(c_ji - x_i s_i)^2 / (2 w_i^2)), one exponential per axis value ((B, 16) twice for the 16 x 16
    controller grid) and a product instead of B x 256 exponentials (measured at B = 384: 0.96 -> 0.11
    ms a call). exp(a + b) and exp(a) exp(b) differ by a few ulp (<= 8e-16 relative): 1e-12 N on a
    smooth run, but a saturated oscillation amplifies any ulp (model tau 2x / k_s 0.7x on a step, before
    its fallback: 2.9e-7 N from the scalar run), hence opt-in, for throughput."""

    def __init__(self, layers, factorise: bool = False):
        first = layers[0]
        c = first.centres                                               # (N, dims)
        self.axes = [np.unique(c[:, i]) for i in range(c.shape[1])]
        self.shape = tuple(len(a) for a in self.axes)
        grid = np.array(list(itertools.product(*self.axes)))
        self.product = factorise and grid.shape == c.shape and np.array_equal(grid, c)
        self.neg_w_arr = first._neg_inv_2w2.copy()
        self.centres_T = c.T.copy()                                     # (dims, N)
        self.neg_w = tuple(first._neg_inv_2w2.tolist())
        self.scale = np.array([lay._scale_f for lay in layers], dtype=float).T.copy()   # (dims, B)
        self.n = c.shape[0]
        self._buf = None

    def __call__(self, *x: np.ndarray) -> np.ndarray:
        B = x[0].shape[0]
        if self.product:
            dims = len(self.shape)
            out = None
            for i, (xi, w) in enumerate(zip(x, self.neg_w)):
                d = self.axes[i][None, :] - (xi * self.scale[i])[:, None]      # (B, n_i)
                d *= d
                d *= w
                np.exp(d, out=d)
                shape = [B] + [1] * dims
                shape[1 + i] = self.shape[i]
                d = d.reshape(shape)
                if out is None:
                    out = d
                elif i < dims - 1:
                    out = out * d
                else:       # the last factor into a buffer kept between calls (no 0.8 MB allocation a tick)
                    buf = self._buf
                    if buf is None or buf.shape[0] != B:
                        buf = self._buf = np.empty((B, *self.shape))
                    out = np.multiply(out, d, out=buf)
            return out.reshape(B, self.n)
        dims = len(x)
        D = self._buf
        if D is None or D.shape[0] != B:
            D = self._buf = np.empty((B, self.n, dims))
        for i, xi in enumerate(x):
            np.subtract(self.centres_T[i][None, :], (xi * self.scale[i])[:, None], out=D[:, :, i])
        np.square(D, out=D)
        acc = np.dot(D.reshape(B * self.n, dims), self.neg_w_arr).reshape(B, self.n)
        np.exp(acc, out=acc)
        return acc


def _ahead(r, dr, ddr, h: float):
    """(r, r') at t_k + h from the Taylor series (controllers._ref_ahead, same operation order)."""
    return r + h * dr + 0.5 * h * h * ddr, dr + h * ddr


class BatchLoop:
    """B closed loops (see the module docstring); ``run()`` advances them all to the end.

    ``elements``: :class:`BatchElement` each (all :func:`unsupported` empty and one :func:`batch_key`).
    """

    RBF = ("exact", "factorised")

    def __init__(self, elements: Sequence[BatchElement], rbf: str = "exact"):
        if rbf not in self.RBF:
            raise ValueError(f"batch loop: rbf {rbf!r}; allowed: {', '.join(self.RBF)}")
        factorise = rbf == "factorised"
        els = list(elements)
        if not els:
            raise ValueError("batch loop: no elements (B >= 1 loops)")
        for i, el in enumerate(els):
            why = unsupported(el)
            if why:
                raise ValueError(f"batch loop element {i}: {why}")
        keys = {batch_key(el) for el in els}
        if len(keys) > 1:
            raise ValueError(f"batch loop: elements differ in (plant, period, substeps, integrator, samples, "
                             f"neurons, regression order, joint sensing): {sorted(keys)}")
        self.elements, self.B = els, len(els)
        cfg0 = els[0].cfg
        self.T = cfg0.loop.sample_period_s
        self.substeps = cfg0.loop.plant_substeps
        self.n = _n_samples(els[0])
        models = [el.scenario.model_params(el.cfg.plant) for el in els]
        truths = [el.cfg.plant for el in els]
        # --- plant, sensors, valve hold (SimDriver) -------------------------------------------------
        self.plant = BatchPlant(els[0].scenario.plant, truths, force_N=[el.scenario.initial_force_N for el in els],
                                integrator=cfg0.loop.plant_integrator)
        self.u_limit = _arr([p.valve_voltage_limit_V for p in truths])
        self.u_now = self.plant.spool_A / _arr([p.valve_gain_A_per_V for p in truths])   # hold_V
        # PressureSensors' constants and generators per element, without its first block's tolist (half of
        # the build time): the same seeded Generator draws the same blocks (test_batch_loop compares)
        sps = [el.scenario.sensor_params(el.cfg) for el in els]
        self._rngs = [np.random.default_rng(sp.seed) for sp in sps]
        self._exact = np.array([sp.pressure_noise_std_Pa == 0.0 and sp.adc_bits == 0 for sp in sps])
        self._s_a1, self._s_a2 = _arr([p.area_A_m2 for p in truths]), _arr([p.area_B_m2 for p in truths])
        self._lsb = _arr([sp.pressure_range_Pa / (2**sp.adc_bits - 1) if sp.adc_bits else 0.0 for sp in sps])
        self._quant = self._lsb > 0.0
        self._lsb_safe = np.where(self._quant, self._lsb, 1.0)
        self._range = _arr([sp.pressure_range_Pa for sp in sps])
        self._noise_std = _arr([sp.pressure_noise_std_Pa for sp in sps])
        self._noise = self._draw_noise()                 # (B, BLOCK, 2): the first blocks
        self._ni = 0
        # --- joint channels and kinematic filters (KinematicSimDriver), joint_sensing 'kinematic' --------
        self.kinematic = els[0].scenario.joint_sensing == "kinematic"
        if self.kinematic:
            self._init_joint(els)
        # --- observer (Estimator + RbfObserver) ----------------------------------------------------
        ests = [Estimator(m, el.cfg, el.scenario.initial_force_N) for m, el in zip(models, els)]
        obs = [e.observer for e in ests]
        self._est_x0 = _arr([e.x0_A for e in ests])
        self._start_at_rest = np.array([e.start_at_rest for e in ests])
        oc = [o.c for o in obs]
        self.o_n1, self.o_n2, self.o_n3, self.o_n4 = (_arr([getattr(c, k) for c in oc]) for k in ("n1", "n2", "n3", "n4"))
        self.o_ks = _arr([c.ks for c in oc])
        self.o_lin = self._lin([o.lin for o in obs])
        self.o_ld = _arr([o.ld for o in obs]).T.copy()                     # (4, B)
        self.o_out = _arr([o._out for o in obs]).T.copy()                  # (2, B)
        self.o_dir = _arr([o._dir for o in obs])                            # (B, 2)
        self.o_by_vel = np.array([o._by_velocity for o in obs])
        self.o_dist = np.array([o.disturbance_order >= 1 for o in obs])
        self.o_force_range = _arr([o.op.force_range_N for o in obs])
        self.o_lr = _arr([o.op.learning_rate for o in obs])
        self.o_damp = _arr([o.op.damping for o in obs])
        self.o_basis = _Rbf([o.basis for o in obs], factorise)
        self.o_W0 = np.array([o.W for o in obs])                             # (B, 2, N): seeded W0
        # --- controller (ForceLoop + AdaptiveBackstepping) -----------------------------------------
        fls = [ForceLoop("adaptive", m, el.cfg) for m, el in zip(models, els)]
        ctrls: list[AdaptiveBackstepping] = [fl.ctrl for fl in fls]
        cc = [c.c for c in ctrls]
        self.c_n1, self.c_n2, self.c_n3, self.c_n4 = (_arr([getattr(c, k) for c in cc]) for k in ("n1", "n2", "n3", "n4"))
        self.c_ks, self.c_tau = _arr([c.ks for c in cc]), _arr([c.tau for c in cc])
        self.c_lin = self._lin([c.lin for c in ctrls])
        cps = [c.cp for c in ctrls]
        self.exact_ff = np.array([cp.feedforward == "exact" for cp in cps])
        self.K1 = _arr([cp.K1 for cp in cps])
        self.nn_clip_N = _arr([cp.nn_input_error_clip_N for cp in cps])
        self.k_nom = _arr([c._k_nominal for c in ctrls]).T.copy()
        self.k_fb = _arr([c._k_fallback for c in ctrls]).T.copy()
        self.k_hold = _arr([c._k_hold for c in ctrls]).T.copy()
        self.a_nom = _arr([c._a_res_nominal for c in ctrls])
        self.a_fb = _arr([c._a_res_fallback for c in ctrls])
        self.a_hold = _arr([c._a_res_hold for c in ctrls])
        self.hold_on = np.array([cp.hold_detect_s > 0.0 for cp in cps])
        self.hold_h = _arr([cp.hold_detect_s for cp in cps])
        self.hold_band = _arr([cp.hold_band_N for cp in cps])
        self.hold_vel = _arr([cp.hold_velocity_m_s for cp in cps])
        self.hold_ramp = _arr([c._hold_ramp for c in ctrls])
        self.gain = _arr([cp.adaptation_gain for cp in cps])
        self.nn_delay_comp = np.array([cp.nn_delay_compensation for cp in cps], dtype=bool)
        self.hold_gain = _arr([cp.hold_adaptation_gain for cp in cps])
        self.sigma = _arr([cp.sigma for cp in cps])
        self.volts_per_N = _arr([c._volts_per_N for c in ctrls])
        self.apf = _arr([c._accel_per_force for c in ctrls])
        self.apv = _arr([c._accel_per_vel for c in ctrls])
        self.c_ulim = _arr([c.u_limit_V for c in ctrls])
        nns = [c.nn for c in ctrls]
        self.nn_on = np.array([cp.nn_enabled for cp in cps])
        self.nn_basis = _Rbf([nn.basis for nn in nns], factorise)
        self.nn_W0 = np.array([nn.W for nn in nns])                           # (B, N)
        self.nn_dead = _arr([nn._dead_V for nn in nns])
        self.nn_a_err = _arr([nn._a_err for nn in nns])
        self.nn_r2 = _arr([nn._radius2 for nn in nns])
        self.nn_decay = _arr([nn._decay for nn in nns])
        self.nn_freeze_s = _arr([cp.nn_freeze_decay_s for cp in cps])
        self.robust_fallback = np.array([cp.robust_fallback for cp in cps])
        self.fb_relearn = np.array([cp.fallback_nn_relearn for cp in cps])
        mons = [c.monitor for c in ctrls]
        self.mon_step = _arr([m.step_N for m in mons])
        self.mon_swing = _arr([m.swing_N for m in mons])
        self.mon_a_mean = _arr([m._a_mean for m in mons])
        self.mon_a = _arr([m._a for m in mons])
        self.mon_max = _arr([m._rate_max for m in mons])
        regs = [c.regression for c in ctrls]
        self.reg_on = np.array([r is not None for r in regs])
        self.reg_gate = _arr([cp.residual_regression_gate_N for cp in cps])
        order = cps[0].residual_regression_order
        self.reg_nf = 3 if order == 1 else 6
        ref_reg = next((r for r in regs if r is not None), None)
        self.reg_sr = _arr([(r or ref_reg).scale_r if (r or ref_reg) else 1.0 for r in regs])
        self.reg_sdr = _arr([(r or ref_reg).scale_dr if (r or ref_reg) else 1.0 for r in regs])
        self.reg_lam = _arr([r.lam if r else 1.0 for r in regs])
        self.reg_p0 = _arr([r._p0 if r else 1.0 for r in regs])
        self.reg_trace_max = _arr([r._trace_max if r else 1.0 for r in regs])
        # --- loop-gain adaptation (loop_gain.LoopGainMap around the observer and the law) ------------
        # The estimator's and the controller's maps are fed the same measurement and compute the same g:
        # one state per element. Constants from the scalar estimator of each element (built for the
        # elements with the adaptation off too: their arrays are computed and never used).
        self.lg_on = np.array([fl.loop_gain.active for fl in fls])
        assert self.lg_on.tolist() == [e.loop_gain.active for e in ests]
        dmodels = [design_model(m, el.cfg) for m, el in zip(models, els)]   # what Estimator / ForceLoop design on
        lges = [LoopGainEstimator(m, el.cfg.controller, self.T) for m, el in zip(dmodels, els)]
        self.lg_G = _arr([e.G_N_per_A for e in lges])
        self.lg_kv = _arr([e.kv_N_s_per_m for e in lges])
        self.lg_scale = _arr([e.force_scale_N for e in lges])
        self.lg_a, self.lg_b = _arr([e.a for e in lges]), _arr([e.b for e in lges])
        self.lg_lam = _arr([e.lam for e in lges])
        self.lg_gmin, self.lg_gmax = _arr([e.g_min for e in lges]), _arr([e.g_max for e in lges])
        self.lg_g0 = _arr([e.g0 for e in lges])
        self.lg_beta = _arr([e.beta for e in lges])
        self.lg_p0 = _arr([e.p0 for e in lges])
        self.lg_af = _arr([e.af for e in lges])
        self.lg_rmin = _arr([e.r_min for e in lges])
        self.lg_tied = np.array([e.tied for e in lges])
        self.lg_ulim = _arr([fl.loop_gain.u_limit_V for fl in fls])
        # --- leakage rescheduling (loop_gain.LeakageSchedule; Estimator / ForceLoop switch their designs) --
        # the designs of a level are computed when an element first moves to it, by the scalar
        # objects' own design() (the same floats as the scalar cores' precomputed banks)
        scheds = [fl.loop_gain.schedule for fl in fls]
        self.lk_on = np.array([sc is not None for sc in scheds])
        ref_sched = next((sc for sc in scheds if sc is not None), None)
        sch = [sc or ref_sched for sc in scheds]
        self.lk_floor = _arr([sc.floor if sc else 1.0 for sc in sch])
        self.lk_log_step = _arr([sc.log_step if sc else 1.0 for sc in sch])
        self.lk_band = _arr([sc.band if sc else 0.0 for sc in sch])
        self.lk_start = np.array([sc.start_samples if sc else 0 for sc in sch])
        self.lk_top = np.array([len(sc.factors) - 1 if sc else 0 for sc in sch])
        self._lk_factors = [sc.factors if sc else (1.0,) for sc in sch]
        self._lk_objs = (dmodels, obs, ctrls)
        self._lk_cache: dict = {}
        # --- the joint model's x_c'' (loop._ModelAccel) per element ----------------------------------
        tg = [Geometry.from_params(p) for p in truths]        # the truth's, for x_c' = M phi'
        self.t_a, self.t_b, self.t_g0 = _arr([g.a_m for g in tg]), _arr([g.b_m for g in tg]), _arr([g.gamma0_rad for g in tg])
        geoms = [Geometry.from_params(m) for m in models]
        self.g_a, self.g_b = _arr([g.a_m for g in geoms]), _arr([g.b_m for g in geoms])
        self.g_g0 = _arr([g.gamma0_rad for g in geoms])
        self.m_fv = _arr([m.viscous_friction_N_s_per_m for m in models])
        self.m_fc = _arr([m.coulomb_friction_N for m in models])
        self.m_vs = _arr([m.coulomb_smoothing_m_per_s for m in models])
        self.m_inertia = _arr([m.mass_kg * m.mass_center_m**2 for m in models])
        self.m_mg = _arr([m.mass_kg * m.gravity_m_s2 for m in models])
        self.m_r = _arr([m.mass_center_m for m in models])
        # --- references: each distinct one sampled once per tick ------------------------------------
        refs = [el.reference or el.scenario.reference for el in els]
        self._ref_objs, self._ref_idx = [], np.zeros(self.B, dtype=int)
        index: dict = {}
        for i, r in enumerate(refs):
            try:
                key = ("eq", r)
                j = index.get(key)
            except TypeError:      # an unhashable reference: by identity
                key = ("id", id(r))
                j = index.get(key)
            if j is None:
                j = index[key] = len(self._ref_objs)
                self._ref_objs.append(r)
            self._ref_idx[i] = j
        self.reset_state()

    JOINT_BLOCK = 1024      # joint noise samples drawn per generator at a time (any size: the same stream)

    def _init_joint(self, els) -> None:
        """JointChannels' constants per element (closed_loop.joint_channels, the scalar constructor), its
        filters' gains (B, 4) (order 3: kj = 0 and the jerk state stays 0, which adds exact zeros to the
        order-3 sums) and its generators, one per distinct initial state (the scalar's are all seed 13)."""
        from ..daq.calibration import default_daq_config_path, load_daq_config
        from .closed_loop import joint_channels

        daq = load_daq_config(default_daq_config_path())
        # one JointChannels per distinct (period, bandwidth, order): its gains (two Ackermann designs) built
        # once; the elements sharing it share its generator, as a group of equal initial states would
        built: dict = {}
        chans = []
        for el in els:
            key = (el.cfg.loop.sample_period_s, el.scenario.kinematic_bandwidth_hz, el.scenario.kinematic_filter_order)
            if key not in built:
                built[key] = joint_channels(el.cfg, el.scenario, daq)
            chans.append(built[key])
        self._j_lsb = _arr([ch.lsb for ch in chans])                          # (B, 2): angle, position
        self._j_quant = self._j_lsb > 0.0
        self._j_lsb_safe = np.where(self._j_quant, self._j_lsb, 1.0)
        self._j_std = _arr([ch.noise for ch in chans])
        for ch in chans:
            assert ch.phi.gain == ch.xc.gain and ch.phi.T == self.T
        self._j_o4 = np.array([ch.phi.order == 4 for ch in chans])[:, None]
        k = _arr([ch.phi.gain + (0.0,) * (4 - ch.phi.order) for ch in chans])
        self._j_k = tuple(k[:, i:i + 1].copy() for i in range(4))             # each (B, 1)
        groups: dict = {}
        self._j_rngs, self._j_grp = [], np.zeros(self.B, dtype=int)
        for i, ch in enumerate(chans):
            key = repr(ch._rng.bit_generator.state)
            if key not in groups:
                groups[key] = len(self._j_rngs)
                self._j_rngs.append(ch._rng)
            self._j_grp[i] = groups[key]
        self._j_noise = self._draw_joint_noise()
        self._j_ni = 0

    def _draw_joint_noise(self) -> np.ndarray:
        """(G, JOINT_BLOCK, 2): each generator's next draws, as JointChannels' standard_normal(2) a sample."""
        return np.stack([rng.standard_normal((self.JOINT_BLOCK, 2)) for rng in self._j_rngs])

    def _joint_measure(self, phi_true, xc_true):
        """JointChannels.measure + the measured x_c'' per element: (phi rad, x_c' m/s, x_c'' m/s^2, M m), the
        angle as measured, x_c', x_c'' from the position's filter, M from the model at the measured angle."""
        if self._j_ni == self.JOINT_BLOCK:
            self._j_noise = self._draw_joint_noise()
            self._j_ni = 0
        z = self._j_noise[self._j_grp, self._j_ni]                              # (B, 2)
        self._j_ni += 1
        val = np.stack((phi_true, xc_true), axis=1) + self._j_std * z
        y = np.where(self._j_quant, np.round(val / self._j_lsb_safe) * self._j_lsb_safe, val)
        if self.k == 0:         # KinematicFilter's first update: x = y, the rest 0
            self.j_x, z0 = y, np.zeros_like(y)
            self.j_v, self.j_a, self.j_j = z0, z0.copy(), z0.copy()
        else:                   # KinematicFilter.update (order 4's sums; order 3 adds exact zeros)
            T = self.T
            h2, h3 = 0.5 * T * T, T * T * T / 6.0
            X, V, A, J = self.j_x, self.j_v, self.j_a, self.j_j
            x = X + T * V + h2 * A + h3 * J
            v = V + T * A + h2 * J
            a = A + T * J
            r = y - x
            kx, kv, ka, kj = self._j_k
            self.j_x, self.j_v, self.j_a = x + kx * r, v + kv * r, a + ka * r
            self.j_j = np.where(self._j_o4, J + kj * r, 0.0)
        phi = y[:, 0]
        # the measured x_c'' (loop._ModelAccel): model.Geometry.kinematics' moment arm at the measured angle
        a, b = self.g_a, self.g_b
        g = self.g_g0 + phi
        length = np.sqrt(a * a + b * b - 2.0 * a * b * np.cos(g))
        arm = a * b * np.sin(g) / length
        return phi, self.j_v[:, 1].copy(), self.j_a[:, 1].copy(), arm

    @staticmethod
    def _lin(lins):
        """LinearStep constants per element: (p11, p12, p21, p22, u1, u2, a1, a2, b1, b2, x1, x2), each (B,)."""
        rows = []
        for lin in lins:
            (p11, p12), (p21, p22) = lin._phi
            (u1, u2), (a1, a2), (b1, b2), (x1, x2) = lin._g
            rows.append((p11, p12, p21, p22, u1, u2, a1, a2, b1, b2, x1, x2))
        return tuple(np.array(col, dtype=float) for col in zip(*rows))

    @staticmethod
    def _propagate(lin, f, xv, u, d0, d1, ex):
        """LinearStep.propagate over arrays, the same sums in the same order."""
        p11, p12, p21, p22, u1, u2, a1, a2, b1, b2, x1, x2 = lin
        return (p11 * f + p12 * xv + u1 * u + a1 * d0 + b1 * d1 + x1 * ex,
                p21 * f + p22 * xv + u2 * u + a2 * d0 + b2 * d1 + x2 * ex)

    def reset_state(self) -> None:
        B = self.B
        z = np.zeros(B)
        self.k = 0
        # observer
        self.o_W = self.o_W0.copy()
        self.o_f, self.o_x = z.copy(), z.copy()
        self.o_d, self.o_dr = z.copy(), z.copy()
        self.o_innov = z.copy()
        self.o_rate = (z.copy(), z.copy())
        self._prev = None       # (u, x_c', x_c'') of the previous measurement
        # controller
        self.kf, self.kx = self.k_nom[0].copy(), self.k_nom[1].copy()
        self.a_res = self.a_nom.copy()
        self.fallback = np.zeros(B, dtype=bool)
        self.rearm = np.full(B, -math.inf)
        self.still_s = z.copy()
        self.hold_level = z.copy()
        self.xi, self.u_ff, self.nf, self.fit_k = z.copy(), z.copy(), z.copy(), z.copy()
        self.nn_W = self.nn_W0.copy()
        self.nn_ef = z.copy()
        self.nn_out = z.copy()
        self.nnm_f, self.nnm_x, self.nnm_u = z.copy(), z.copy(), z.copy()   # AdaptiveBackstepping._nn_delay_step
        self.frozen = np.zeros(B, dtype=bool)
        self.freeze_time_s = np.full(B, math.nan)      # when the NN froze (the monitor's first trip)
        self.fallback_time_s = np.full(B, math.nan)
        self.projections = np.zeros(B, dtype=int)
        self.mon_has = np.zeros(B, dtype=bool)
        self.mon_z, self.mon_dz, self.mon_rate = z.copy(), z.copy(), z.copy()
        self.mon_mean, self.mon_side = z.copy(), z.copy()
        nf = self.reg_nf
        self.reg_theta = np.zeros((B, nf))
        self.reg_P = np.eye(nf)[None, :, :] * self.reg_p0[:, None, None]
        self.reg_box = np.tile(np.array([math.inf, -math.inf, math.inf, -math.inf]), (B, 1))
        self.max_hold_level = z.copy()
        # loop-gain RLS (LoopGainEstimator.reset): theta, P (nine arrays, row-major), the model's valve
        self.lg_xvu = None
        self.lg_th = [self.lg_g0.copy(), np.ones(B), z.copy()]
        self.lg_P = [[self.lg_p0.copy() if i == j else z.copy() for j in range(3)] for i in range(3)]
        self.lg_gain = self.lg_g0.copy()
        self.lg_ratio = self.lg_g0.copy()
        self.lg_samples = 0
        if getattr(self, "lk_level", None) is not None:     # back to the configured models' designs
            for i in np.flatnonzero(self.lk_level).tolist():
                self._lk_set(i, 0)
        self.lk_level = np.zeros(B, dtype=int)
        self.lk_changes = np.zeros(B, dtype=int)
        self.lg_yf = self.lg_p1f = self.lg_p2f = None

    # ------------------------------------------------------------------ pieces
    def _measure(self):
        """PressureSensors.measure per element: (p_A, p_B, F_L) measured."""
        pl = self.plant
        pa, pb = pl.pressure_A_Pa, pl.pressure_B_Pa
        if self._exact.all():
            return pa, pb, self._s_a1 * pa - self._s_a2 * pb
        if self._ni == PressureSensors.BLOCK:
            self._noise = self._draw_noise()
            self._ni = 0
        noise = self._noise[:, self._ni, :]
        self._ni += 1
        out = []
        for p, nz in ((pa, noise[:, 0]), (pb, noise[:, 1])):
            q = np.minimum(np.maximum(p + nz, 0.0), self._range)
            q = np.where(self._quant, np.round(q / self._lsb_safe) * self._lsb_safe, q)
            out.append(np.where(self._exact, p, q))
        ma, mb = out
        return ma, mb, self._s_a1 * ma - self._s_a2 * mb

    def _draw_noise(self) -> np.ndarray:
        """Each element's next block of PressureSensors.BLOCK x 2 noise samples (Pa), from its own generator."""
        return np.array([rng.standard_normal((PressureSensors.BLOCK, 2)) * std
                         for rng, std in zip(self._rngs, self._noise_std.tolist())])

    def _accel(self, phi, dphi, force):
        """(x_c'' m/s^2, M m) from the joint model (loop._ModelAccel, model.Geometry.kinematics)."""
        a, b = self.g_a, self.g_b
        g = self.g_g0 + phi
        sg, cg = np.sin(g), np.cos(g)
        length = np.sqrt(a * a + b * b - 2.0 * a * b * cg)
        arm = a * b * sg / length
        darm = (a * b * cg - arm * arm) / length
        dxc = arm * dphi
        friction = -self.m_fv * dxc - self.m_fc * np.tanh(dxc / self.m_vs)
        ja = (arm * (force + friction) - self.m_mg * self.m_r * np.sin(phi)) / self.m_inertia
        return arm * ja + darm * dphi * dphi, arm

    def _nn_term(self, f, x, third):
        s = self.o_basis(f, x, third)
        g = _matvec(self.o_W, s)
        return g[:, 0] * self.o_out[0], g[:, 1] * self.o_out[1], s

    def _observe(self, y, u_meas, v, acc):
        """Estimator.update: reset + start at rest at the first sample, else eq. (8) + (11) one sample."""
        if self._prev is None:
            self.o_W = self.o_W0.copy()
            self.o_f, self.o_x = y.copy(), self._est_x0.copy()
            z = np.zeros(self.B)
            self.o_d, self.o_dr, self.o_innov = z.copy(), z.copy(), z.copy()
            self.o_rate = (z.copy(), z.copy())
            sar = self._start_at_rest
            if sar.any():
                x_rest = self.o_ks * u_meas
                self.o_x = np.where(sar, x_rest, self.o_x)
                third = np.where(self.o_by_vel, v, u_meas)
                nf, _, _ = self._nn_term(self.o_f, self.o_x, third)
                d = -(self.o_n1 * self.o_x - self.o_n2 * v - self.o_n3 * self.o_f + self.o_n4 + nf)
                dist = sar & self.o_dist
                self.o_d = np.where(dist, d, self.o_d)
                self.o_rate = (np.where(dist, nf + d, self.o_rate[0]), self.o_rate[1])
        else:
            u_p, v_p, acc_p = self._prev
            third = np.where(self.o_by_vel, v_p, u_p)
            nf, nx, s = self._nn_term(self.o_f, self.o_x, third)
            d0 = -self.o_n2 * v_p + self.o_n4 + nf + self.o_d
            d1 = -self.o_n2 * acc_p + self.o_dr
            fp, xp = self._propagate(self.o_lin, self.o_f, self.o_x, u_p, d0, d1, nx)
            innov = y - fp
            ld = self.o_ld
            self.o_f = fp + ld[0] * innov
            self.o_x = xp + ld[1] * innov
            self.o_d = self.o_d + (self.T * self.o_dr + ld[2] * innov)
            self.o_dr = self.o_dr + ld[3] * innov
            # eq. (11): W' = -eta (y~^T C A_c^-1)^T S^T - theta |y~| W (normalised y~), one Euler step
            yn = innov / self.o_force_range
            dw = self.o_dir[:, :, None] * s[:, None, :]
            dw *= (self.T * self.o_lr * yn)[:, None, None]
            W = self.o_W - dw
            W *= (1.0 - self.T * self.o_damp * np.abs(yn))[:, None, None]
            self.o_W = W
            self.o_innov, self.o_rate = innov, (nf + self.o_d, nx)
        self._prev = (u_meas, v, acc)

    def _loop_gain_update(self, force, u_sent, vel) -> None:
        """LoopGainEstimator.update over the batch, its float operations in its order (elementwise only:
        no reduction, so each element is its scalar estimator bit for bit). The RLS runs for every
        element; those with the adaptation off (:attr:`lg_on` False) keep g and never use it."""
        a, b, lam = self.lg_a, self.lg_b, self.lg_lam
        if self.lg_xvu is None:
            self.lg_xvu = u_sent * b / (1.0 - a)
        s = 1.0 / self.lg_scale
        p1, p2, p3 = self.lg_G * self.lg_xvu * s, -self.lg_kv * vel * s, 1.0
        tied = self.lg_tied
        if tied.any():
            p1, p2 = np.where(tied, p1 + p2, p1), np.where(tied, 0.0, p2)
        y = force * s
        if self.lg_yf is None:
            self.lg_yf, self.lg_p1f, self.lg_p2f = y, p1, p2
        else:
            af = self.lg_af
            self.lg_yf = self.lg_yf + af * (y - self.lg_yf)
            self.lg_p1f = self.lg_p1f + af * (p1 - self.lg_p1f)
            self.lg_p2f = self.lg_p2f + af * (p2 - self.lg_p2f)
        y, p1, p2 = self.lg_yf, self.lg_p1f, self.lg_p2f
        P, th = self.lg_P, self.lg_th
        q1 = P[0][0] * p1 + P[0][1] * p2 + P[0][2] * p3
        q2 = P[1][0] * p1 + P[1][1] * p2 + P[1][2] * p3
        q3 = P[2][0] * p1 + P[2][1] * p2 + P[2][2] * p3
        den = lam + p1 * q1 + p2 * q2 + p3 * q3
        k1, k2, k3 = q1 / den, q2 / den, q3 / den
        err = y - (th[0] * p1 + th[1] * p2 + th[2] * p3)
        th[0] = th[0] + k1 * err
        th[1] = th[1] + k2 * err
        th[2] = th[2] + k3 * err
        q = (q1, q2, q3)
        k = (k1, k2, k3)
        for i in range(3):
            Pi = P[i]
            for j in range(3):
                Pi[j] = Pi[j] - k[i] * q[j]
        shrink = P[0][0] + P[1][1] + P[2][2] < 3.0 * self.lg_p0
        if shrink.any():
            inv = 1.0 / lam
            for Pi in P:
                for j in range(3):
                    Pi[j] = np.where(shrink, Pi[j] * inv, Pi[j])
        self.lg_xvu = a * self.lg_xvu + b * u_sent
        th0 = th[0]
        fin = np.isfinite(th0)
        g = np.where(fin, np.minimum(np.maximum(th0, self.lg_gmin), self.lg_gmax), self.lg_gain)
        ra = np.where(fin, np.minimum(np.maximum(th0, self.lg_rmin), self.lg_gmax), self.lg_ratio)
        # (the elements off keep their initial g: the state is computed for all, never used for them)
        self.lg_gain = np.where(self.lg_on, self.lg_gain + self.lg_beta * (g - self.lg_gain), self.lg_gain)
        self.lg_ratio = np.where(self.lg_on, self.lg_ratio + self.lg_beta * (ra - self.lg_ratio), self.lg_ratio)
        self.lg_samples += 1

    def _leakage_update(self) -> np.ndarray:
        """LeakageSchedule.update over the batch (after the loop-gain update); the elements whose level
        moved, their observer switched to the new design (RbfObserver.use_design, bumpless)."""
        ratio, floor = self.lg_ratio, self.lk_floor
        with np.errstate(divide="ignore", invalid="ignore"):
            w = np.where(ratio < floor, np.log(floor / ratio) / self.lk_log_step, 0.0)
        move = (self.lk_on & (self.lg_samples >= self.lk_start) & np.isfinite(ratio)
                & ~(np.abs(w - self.lk_level) <= self.lk_band))
        if not move.any():
            return move
        new = np.minimum(np.maximum(np.floor(w + 0.5), 0), self.lk_top).astype(int)
        moved = move & (new != self.lk_level)
        for i in np.flatnonzero(moved).tolist():
            n3, n4 = self.o_n3[i], self.o_n4[i]
            self._lk_set(i, int(new[i]), observer=True, controller=False)
            if self.o_dist[i]:
                self.o_d[i] = self.o_d[i] + ((self.o_n3[i] - n3) * self.o_f[i] - (self.o_n4[i] - n4))
        self.lk_level = np.where(moved, new, self.lk_level)
        self.lk_changes = self.lk_changes + moved
        return moved

    def _leakage_controller(self, moved) -> None:
        """AdaptiveBackstepping.use_design for the elements whose level moved at this sample (after the
        observer's update: the residual steps at its estimate of F_L at t_k)."""
        for i in np.flatnonzero(moved).tolist():
            n3, n4 = self.c_n3[i], self.c_n4[i]
            self._lk_set(i, int(self.lk_level[i]), observer=False, controller=True)
            dn3, dn4 = self.c_n3[i] - n3, self.c_n4[i] - n4
            self.nf[i] = self.nf[i] + (dn3 * self.o_f[i] - dn4)
            if self.reg_on[i]:
                self.reg_theta[i, 0] = self.reg_theta[i, 0] - dn4
                self.reg_theta[i, 1] = self.reg_theta[i, 1] + dn3 / self.reg_sr[i]
            if self.fallback[i]:
                self.kf[i], self.kx[i] = self.k_fb[0, i], self.k_fb[1, i]
            else:
                kf, kx, level = self.k_nom[0, i], self.k_nom[1, i], self.hold_level[i]
                if level > 0.0:
                    hf, hx = self.k_hold[0, i], self.k_hold[1, i]
                    kf, kx = kf + level * (hf - kf), kx + level * (hx - kx)
                self.kf[i], self.kx[i] = kf, kx

    def _lk_set(self, i: int, j: int, observer: bool = True, controller: bool = True) -> None:
        """Element i's observer and/or controller constants to the designs of leakage level j."""
        key = (i, j)
        if key not in self._lk_cache:
            models, obs, ctrls = self._lk_objs
            m = leakage_scaled(models[i], self._lk_factors[i][j])
            self._lk_cache[key] = (obs[i].design(m), ctrls[i].design(m))
        od, cd = self._lk_cache[key]
        if observer:
            self.o_n3[i], self.o_n4[i] = od.c.n3, od.c.n4
            for col, v in zip(self.o_lin, self._lin([od.lin])):
                col[i] = v[0]
            self.o_ld[:, i] = od.ld
            self.o_dir[i] = od.dir
        if controller:
            self.c_n3[i], self.c_n4[i] = cd.c.n3, cd.c.n4
            for col, v in zip(self.c_lin, self._lin([cd.lin])):
                col[i] = v[0]
            self.k_nom[:, i], self.k_fb[:, i], self.k_hold[:, i] = cd.k_nominal, cd.k_fallback, cd.k_hold
            self.volts_per_N[i] = cd.volts_per_N
            self.nn_dead[i] = self._lk_objs[2][i].cp.nn_dead_zone_N * cd.volts_per_N

    def _loop_gain_command(self, v):
        """LoopGainMap.command where the adaptation is on: v / g, saturated (non-finite: 0 V)."""
        u = v / self.lg_gain
        sent = np.where(np.isfinite(u), np.minimum(np.maximum(u, -self.lg_ulim), self.lg_ulim), 0.0)
        return np.where(self.lg_on, sent, v)

    def _reg_features(self, x, v):
        cols = [np.ones_like(x), x, v]
        if self.reg_nf == 6:
            cols += [x * x, x * v, v * v]
        return np.stack(cols, axis=1)

    def _reg_eval(self, r, dr, copies: int = 1):
        """_ResidualRegression.__call__: the fit at (r, r') clipped into the learnt box (0 before any data);
        ``copies`` points per element stacked as [all elements' first, ..., all elements' last]."""
        b, sr, sdr, theta = self.reg_box, self.reg_sr, self.reg_sdr, self.reg_theta
        if copies > 1:
            b, sr, sdr, theta = np.tile(b, (copies, 1)), np.tile(sr, copies), np.tile(sdr, copies), np.tile(theta, (copies, 1))
        x, v = r * sr, dr * sdr
        x, v = np.minimum(np.maximum(x, b[:, 0]), b[:, 1]), np.minimum(np.maximum(v, b[:, 2]), b[:, 3])
        ph = self._reg_features((x / sr) * sr, (v / sdr) * sdr)
        with np.errstate(invalid="ignore"):
            val = _rowdot(ph, theta)
        return np.where(b[:, 0] > b[:, 1], 0.0, val)

    def _reg_update(self, mask, r, dr, d):
        """_ResidualRegression.update (one RLS step) where ``mask``."""
        b = self.reg_box
        x, v = r * self.reg_sr, dr * self.reg_sdr
        nb = np.stack((np.minimum(b[:, 0], x), np.maximum(b[:, 1], x), np.minimum(b[:, 2], v),
                       np.maximum(b[:, 3], v)), axis=1)
        self.reg_box = np.where(mask[:, None], nb, b)
        ph = self._reg_features(x, v)
        P, th = self.reg_P, self.reg_theta
        Pp = _matvec(P, ph)
        k = Pp / (self.reg_lam + _rowdot(ph, Pp))[:, None]
        th_new = th + k * (d - _rowdot(ph, th))[:, None]
        P_new = P - k[:, :, None] * Pp[:, None, :]
        shrink = np.trace(P_new, axis1=1, axis2=2) < self.reg_trace_max
        P_new = np.where(shrink[:, None, None], P_new / self.reg_lam[:, None, None], P_new)
        self.reg_theta = np.where(mask[:, None], th_new, th)
        self.reg_P = np.where(mask[:, None, None], P_new, P)

    def _update_hold(self, r_dr, r_ddr, v) -> None:
        """AdaptiveBackstepping._update_hold over the batch (quiet hold, issue 13 item 6)."""
        on = self.hold_on
        fb = on & self.fallback
        self.hold_level = np.where(fb, 0.0, self.hold_level)
        live = on & ~self.fallback
        h = self.hold_h
        still = ((np.abs(r_dr) * h + 0.5 * np.abs(r_ddr) * h * h <= self.hold_band)
                 & ((self.hold_vel <= 0.0) | (np.abs(v) <= self.hold_vel)))
        self.still_s = np.where(live, np.where(still, self.still_s + self.T, 0.0), self.still_s)
        level = np.where(self.still_s >= h, np.minimum(1.0, self.hold_level + self.hold_ramp), 0.0)
        changed = live & (level != self.hold_level)
        if not changed.any():
            return
        self.hold_level = np.where(changed, level, self.hold_level)
        kf, kx = self.k_nom
        hf, hx = self.k_hold
        a = self.a_nom
        pos = level > 0.0
        bkf = np.where(pos, kf + level * (hf - kf), kf)
        bkx = np.where(pos, kx + level * (hx - kx), kx)
        ba = np.where(pos, a + level * (self.a_hold - a), a)
        self.kf = np.where(changed, bkf, self.kf)
        self.kx = np.where(changed, bkx, self.kx)
        self.a_res = np.where(changed, ba, self.a_res)

    def _control(self, t, y, v, acc, arm, fh, xh, nfr, nx, nfa, r, dr, ddr, u_app):
        """AdaptiveBackstepping.compute (delay 1) over the batch: the voltage for [t_k+1, t_k+2)."""
        T = self.T
        first = self.k == 0
        if self.hold_on.any():          # 6. quiet hold
            self._update_hold(dr, ddr, v)
        n1, n2, n3, n4 = self.c_n1, self.c_n2, self.c_n3, self.c_n4
        lin = self.c_lin
        p11, p12, _, p22, gu0, gu1 = lin[:6]
        # the reference's Taylor series at t_k+1, mid-interval and t_k+2
        r1, dr1 = _ahead(r, dr, ddr, T)
        rm, drm = _ahead(r, dr, ddr, 1.5 * T)
        r2, _ = _ahead(r, dr, ddr, 2.0 * T)
        # 5. residual regression (not on the fallback)
        reg = self.reg_on & ~self.fallback
        use_reg = bool(reg.any())
        if use_reg:
            upd = reg & (np.abs(y - r) <= self.reg_gate)
            if upd.any():
                self._reg_update(upd, r, dr, nfr)
            # the fit at t_k, t_k+1 and mid-interval, in one evaluation (the same theta: after the update)
            fit = self._reg_eval(np.concatenate((r, r1, rm)), np.concatenate((dr, dr1, drm)), 3)
            fit0, reg1, regm = fit[:self.B], fit[self.B:2 * self.B], fit[2 * self.B:]
            self.fit_k = np.where(reg, fit0, self.fit_k)
        # residual filter (noise of the observer's residual vs the lag the NN learns)
        if first:
            self.nf = nfr.copy()
        else:
            self.nf = np.where(self.a_res >= 1.0, nfr, self.nf + self.a_res * (nfr - self.nf))
        nf = self.nf
        d0_k = -n2 * v + n4 + nf
        f1_free, _ = self._propagate(lin, fh, xh, u_app, d0_k, -n2 * acc, nx)
        arm2 = arm * arm
        acc1 = acc + self.apf * arm2 * (f1_free - fh) - self.apv * arm2 * T * acc
        d1 = -n2 * 0.5 * (acc + acc1)
        d0_1 = d0_k - n2 * T * 0.5 * (acc + acc1)
        d1_next = -n2 * acc1
        if use_reg:   # the fitted residual where the law uses it, not held from t_k
            d1 = np.where(reg, d1 + (reg1 - self.fit_k) / T, d1)
            d0_1 = np.where(reg, d0_1 + (reg1 - self.fit_k), d0_1)
        if first:
            self.xi = (dr + n3 * r - d0_k) / n1
            self.u_ff = u_app.copy()
        # 1. predicted state at t_k+1 under the committed voltage
        f1, x1 = self._propagate(lin, fh, xh, u_app, d0_k, d1, nx)
        # 2'. flat-output feedforward (eq. (1) inverted at mid-interval)
        xi1 = (dr1 + n3 * r1 - d0_1) / n1
        d0_m = d0_1 - n2 * 0.5 * T * acc1
        if use_reg:
            d0_m = np.where(reg, d0_m + (regm - reg1), d0_m)
        xim = (drm + n3 * rm - d0_m) / n1
        dxim = (ddr + n3 * drm + n2 * acc1 - nfa) / n1
        u_ff = (self.c_tau * (dxim - nx) + xim) / self.c_ks
        if self.exact_ff.any():
            # 2. exact: the one-step model inverse holding F = x_r at t_k+2
            z = np.zeros(self.B)
            _, w1 = self._propagate(lin, z, z, z, d0_k, d1, nx)
            xe = p22 * self.xi + gu1 * self.u_ff + w1
            w0, _ = self._propagate(lin, z, z, z, d0_1, d1_next, nx)
            ue = (r2 - p11 * r1 - p12 * xe - w0) / gu0
            xi1, u_ff = np.where(self.exact_ff, xe, xi1), np.where(self.exact_ff, ue, u_ff)
        self.xi, self.u_ff = xi1, u_ff
        # 3. feedback with the design's error poles (nominal, blended hold, or fallback gains)
        u_nom = u_ff - self.kf * (f1 - r1) - self.kx * (x1 - xi1)
        # 4. NN compensation, eq. (18) + (20), driven by the measured error now
        zh1 = y - r
        # the NN's input alpha_1 with its error part clipped (controller.nn_input_error_clip_N, as the
        # scalar law: the weights learnt at small errors stay in use during an excursion)
        zc = self.nn_clip_N
        z_nn = np.where((zc > 0.0) & (np.abs(zh1) > zc), np.copysign(zc, zh1), zh1)
        alpha0 = -self.K1 * z_nn + dr
        on = self.nn_on
        if on.any():
            self._finite_basis = bool(np.isfinite(xh).all() and np.isfinite(alpha0).all())
            S = self.nn_basis(xh, alpha0)
            out = _rowdot(self.nn_W, S)
            self.nn_out = np.where(on, out, self.nn_out)
            u = u_nom + np.where(on, out, 0.0)
        else:
            S = None
            u = u_nom + 0.0
        self._monitor(zh1, t)
        if on.any():
            e_adapt = zh1
            if self.nn_delay_comp.any():
                # AdaptiveBackstepping._nn_delay_step (delay 1): the NN's own contribution one sample on
                f1, x1 = self._propagate(lin, self.nnm_f, self.nnm_x, self.nnm_u, 0.0, 0.0, 0.0)
                e_adapt = np.where(self.nn_delay_comp, zh1 + (f1 - self.nnm_f), zh1)
                self.nnm_f, self.nnm_x = f1, x1
                self.nnm_u = np.where(on, self.nn_out, 0.0) - self.kf * f1 - self.kx * x1
            self._adapt(S, e_adapt * self.volts_per_N)
        return np.where(np.isfinite(u), np.minimum(np.maximum(u, -self.c_ulim), self.c_ulim), 0.0)

    def _monitor(self, e, t: float) -> None:
        """OscillationMonitor fed past the re-arm time (infinite once nothing more is left to do); a trip:
        AdaptiveBackstepping._tripped."""
        fed = (t >= self.rearm) & ((self.mon_step > 0.0) | (self.mon_swing > 0.0))
        if not fed.any():
            return
        step = self.mon_step
        was = fed & self.mon_has
        dz = e - self.mon_z
        dzp = self.mon_dz
        hit = (step > 0.0) & (dz * dzp < 0.0) & (np.abs(dz) > step) & (np.abs(dzp) > step)
        sw = self.mon_swing
        if (sw > 0.0).any():
            # the swing detector (OscillationMonitor): the error about its low-passed mean, Schmitt-triggered
            swing = was & (sw > 0.0)
            mean = np.where(swing, self.mon_mean + self.mon_a_mean * (e - self.mon_mean),
                            np.where(fed & ~self.mon_has, e, self.mon_mean))
            dev = e - mean
            side = np.where(dev > sw, 1.0, np.where(dev < -sw, -1.0, 0.0))
            new_side = swing & (side != 0.0) & (side != self.mon_side)
            hit = hit | (new_side & (self.mon_side != 0.0))
            self.mon_side = np.where(new_side, side, self.mon_side)
            self.mon_mean = mean
        hit = hit.astype(float)
        rate = np.where(was, self.mon_rate + self.mon_a * (hit - self.mon_rate), self.mon_rate)
        self.mon_dz = np.where(was, dz, self.mon_dz)
        self.mon_z = np.where(fed, e, self.mon_z)
        self.mon_has = self.mon_has | fed
        self.mon_rate = rate
        trip = was & (rate > self.mon_max)
        if not trip.any():
            return
        # a trip while the NN relearns on the fallback: freeze it for good, nothing more to do
        on_fb = trip & self.fallback
        # first trip with the NN on: freeze it (it decays to 0), watch again after 3 decay times
        freeze = trip & ~self.fallback & self.nn_on & ~self.frozen
        self.freeze_time_s = np.where(freeze | (on_fb & ~self.frozen), t, self.freeze_time_s)
        self.frozen = self.frozen | freeze | on_fb
        # a trip with the NN frozen or off: the robust fallback (latched); with fallback_nn_relearn
        # the NN adapts again on it, watched (controller.fallback_nn_relearn)
        fall = trip & ~freeze & ~on_fb
        to_fb = fall & self.robust_fallback
        relearn = to_fb & self.nn_on & self.fb_relearn
        self.fallback = self.fallback | to_fb
        self.fallback_time_s = np.where(to_fb, t, self.fallback_time_s)
        self.kf = np.where(to_fb, self.k_fb[0], self.kf)
        self.kx = np.where(to_fb, self.k_fb[1], self.kx)
        self.a_res = np.where(to_fb, self.a_fb, self.a_res)
        self.frozen = np.where(relearn, False, self.frozen)
        self.rearm = np.where(freeze | relearn, t + 3.0 * self.nn_freeze_s,
                              np.where(fall | on_fb, math.inf, self.rearm))
        self.mon_has = self.mon_has & ~trip
        self.mon_dz = np.where(trip, 0.0, self.mon_dz)
        self.mon_rate = np.where(trip, 0.0, self.mon_rate)
        self.mon_side = np.where(trip, 0.0, self.mon_side)

    def _adapt(self, S, error_V) -> None:
        """_NnCompensator.adapt: eq. (20) with filter, dead zone and projection; decay where frozen."""
        on, frozen = self.nn_on, self.frozen
        g = np.where(self.hold_level > 0.0, self.gain + self.hold_level * (self.hold_gain - self.gain), self.gain)
        act = on & ~frozen & (g > 0.0)
        dec = on & frozen
        T = self.T
        ef = np.where(act, self.nn_ef + self.nn_a_err * (error_V - self.nn_ef), self.nn_ef)
        self.nn_ef = ef
        dead = self.nn_dead
        e = np.where(ef > dead, ef - dead, np.where(ef < -dead, ef + dead, 0.0))
        step = act & (e != 0.0)
        W = self.nn_W
        if step.any():
            coef = np.where(step, g * T * e, 0.0)
            if self._finite_basis:      # S finite: S * 0 = 0 leaves the other rows exactly as they are
                tmp = self.__dict__.get("_dw")
                if tmp is None or tmp.shape != W.shape:
                    tmp = self._dw = np.empty_like(W)
                W -= np.multiply(S, coef[:, None], out=tmp)
            else:                       # a diverged element's NaN activations must not reach the others
                W = np.where(step[:, None], W - S * coef[:, None], W)
        # math.exp per element, as the scalar law (numpy's exp differs from it in the last bit for ~5 % of
        # arguments, and a saturated oscillation amplifies one ulp to 1e-7 N)
        leak = np.array([math.exp(v) for v in (-g * self.sigma * T).tolist()])
        W *= np.where(act, leak, np.where(dec, self.nn_decay, 1.0))[:, None]
        w2 = _rowdot(W, W)
        with np.errstate(invalid="ignore", divide="ignore"):
            proj = act & (w2 > self.nn_r2)     # projection onto the ball (NaN skips it, as the scalar's)
            if proj.any():
                W *= np.where(proj, np.sqrt(self.nn_r2 / w2), 1.0)[:, None]
        self.projections += proj
        self.nn_W = W

    # ------------------------------------------------------------------ the loop
    def run(self, record: bool = True, fields: Sequence[str] = TRACE_FIELDS):
        """All n samples (t_0 .. t_n-1); returns ({field: (n, B) array}, wall_s). No advance after the last."""
        n, B, T = self.n, self.B, self.T
        pl = self.plant
        names = [f for f in fields if f not in ("t_s", "compute_s")] if record else []
        trace = {f: np.empty((n, B)) for f in names}
        refs = [np.array([ref.sample(k * T) for k in range(n)], dtype=float) for ref in self._ref_objs]
        table = np.stack(refs)                                    # (G, n, 3)
        ref_idx = self._ref_idx
        gain_on = bool(self.lg_on.any())
        leak_on = bool(self.lk_on.any())
        clock = time.perf_counter
        wall0 = clock()
        with np.errstate(over="ignore", invalid="ignore", divide="ignore", under="ignore"):
            for k in range(n):
                self.k = k
                t = k * T
                # 1. sample the plant at t_k
                _, _, y = self._measure()
                u_meas = self.u_now
                if self.kinematic:      # KinematicSimDriver's channels, the measured x_c''
                    phi, v, acc, arm = self._joint_measure(pl.joint_angle_rad, pl.cylinder_position_m)
                else:
                    phi, dphi = pl.joint_angle_rad, pl.joint_velocity_rad_s
                    v = self._cyl_velocity(phi, dphi)
                    acc, arm = self._accel(phi, dphi, y)
                # the loop gain from the measurement at t_k (Estimator.update: before the observer
                # propagates), applied as the effective voltage g u to the observer and the law
                moved = None
                if gain_on:
                    self._loop_gain_update(y, u_meas, v)
                    if leak_on:
                        moved = self._leakage_update()
                    u_eff = np.where(self.lg_on, u_meas * self.lg_gain, u_meas)
                else:
                    u_eff = u_meas
                # 2. observer
                self._observe(y, u_eff, v, acc)
                if moved is not None and moved.any():
                    self._leakage_controller(moved)
                if k == 0:      # the bumpless start (ClosedLoop.answer): from the first measured force
                    table, ref_idx = self._start_blend(table, y)
                # 3. references at t_k
                rr = table[ref_idx, k]
                r, dr, ddr = rr[:, 0], rr[:, 1], rr[:, 2]
                # 4. controller
                u_cmd = self._control(t, y, v, acc, arm, self.o_f, self.o_x, self.o_rate[0], self.o_rate[1],
                                      self.o_dr, r, dr, ddr, u_eff)
                if gain_on:     # sent: v / g (ForceLoop.compute: loop_gain.command)
                    u_cmd = self._loop_gain_command(u_cmd)
                if record:
                    row = {"ref_N": r, "force_N": pl.force_N, "force_meas_N": y, "force_hat_N": self.o_f,
                           "spool_A": pl.spool_A, "spool_hat_A": self.o_x, "u_V": u_meas, "u_cmd_V": u_cmd,
                           "joint_angle_rad": phi, "cylinder_velocity_m_s": v}
                    for f in names:
                        trace[f][k] = row[f]
                # 5. integrate [t_k, t_k+1) with the committed voltage, then commit (saturated; non-finite -> 0 V)
                if k < n - 1:
                    pl.step(self.u_now, T, self.substeps)
                    self.u_now = np.where(np.isfinite(u_cmd), np.minimum(np.maximum(u_cmd, -self.u_limit),
                                                                         self.u_limit), 0.0)
        wall = clock() - wall0
        if record:
            if "t_s" in fields:
                trace["t_s"] = np.broadcast_to((np.arange(n) * T)[:, None], (n, B))
            if "compute_s" in fields:
                trace["compute_s"] = np.broadcast_to(wall / (n * B), (n, B))
        return trace, wall

    def _start_blend(self, table, y):
        """ClosedLoop's bumpless start per element: :func:`~.components.reference.start_blend` of its profile
        from its first measured force ``y``; an element it blends gets its own row of the reference table,
        the blend's own ``sample`` (the same floats) over the blend and the profile's row from then on
        (StartBlend.sample returns the profile's values from blend_s on). (table, index per element)."""
        from .components.reference import start_blend

        n, T = self.n, self.T
        rows, idx = [], self._ref_idx.copy()
        for i, (el, f0) in enumerate(zip(self.elements, y.tolist())):
            profile = self._ref_objs[self._ref_idx[i]]
            b = start_blend(profile, f0, el.cfg.loop)
            if b is profile:
                continue
            row = table[self._ref_idx[i]].copy()
            k = 0
            while k < n and k * T < b.blend_s:
                row[k] = b.sample(k * T)
                k += 1
            idx[i] = len(table) + len(rows)
            rows.append(row)
        if not rows:
            return table, idx
        return np.concatenate((table, np.stack(rows))), idx

    def _cyl_velocity(self, phi, dphi):
        """x_c' = M(phi) phi' of the truth plant (plants._Plant._fill_kinematics' expressions)."""
        a, b = self.t_a, self.t_b
        g = self.t_g0 + phi
        length = np.sqrt(a * a + b * b - 2.0 * a * b * np.cos(g))
        return a * b * np.sin(g) / length * dphi


def run_batch_closed_loop(elements: Sequence[BatchElement]) -> list:
    """Each element's :class:`~.sim.SimResult` (trace and metrics as :func:`~.sim.run_closed_loop` gives
    them) from one :class:`BatchLoop`; an element whose metrics raise (a diverged loop: non-finite
    signals) gets the exception in its place. ``wall_s`` is the batch's wall time / B (its share),
    ``compute_s`` the batch tick / B; ``batch_size`` says B."""
    from .sim import SimResult, closed_loop_metrics

    bl = BatchLoop(elements)
    trace, wall = bl.run()
    out = []
    for i, el in enumerate(bl.elements):
        tr = {f: trace[f][:, i] for f in TRACE_FIELDS}     # views into the (n, B) arrays: no copy per element
        try:
            duration = el.scenario.duration_s if el.duration_s is None else el.duration_s
            m = closed_loop_metrics(el.cfg, el.scenario, el.controller, duration, tr, wall / bl.B,
                                    controller_weight_norm=float(np.linalg.norm(bl.nn_W[i])),
                                    observer_weight_norm=float(np.linalg.norm(bl.o_W[i])))
            m["batch_size"] = bl.B
            out.append(SimResult(tr, m))
        except Exception as exc:      # as run_closed_loop raises for this element alone
            out.append(exc)
    return out


def throughput_plant_s_per_s(cfg: Config, scenario: Scenario, batch: int, duration_s: float = 0.2,
                             repeats: int = 2, integrator: str | None = None, substeps: int | None = None,
                             rbf: str = "exact") -> float:
    """Plant-seconds per wall-second of a :class:`BatchLoop` of ``batch`` copies of ``scenario`` (sensor
    seeds 1..B; best of ``repeats``), without trace recording."""
    sets = {}
    if integrator is not None:
        sets["loop.plant_integrator"] = integrator
    if substeps is not None:
        sets["loop.plant_substeps"] = substeps
    base = cfg.replace(**sets) if sets else cfg
    els = [BatchElement(base.replace(**{"sensors.seed": 1 + i}), scenario, duration_s=duration_s) for i in range(batch)]
    best = math.inf
    for _ in range(repeats):
        bl = BatchLoop(els, rbf)
        _, wall = bl.run(record=False)
        best = min(best, wall)
    return batch * (bl.n - 1) * bl.T / best


def main(argv=None) -> int:
    import argparse

    from .params import load_config
    from .scenarios import get_scenario

    ap = argparse.ArgumentParser(prog="python -m lepex_ros.core.batch_loop", description="batch loop throughput")
    ap.add_argument("--config", default="config/paper_rig.yaml")
    ap.add_argument("--scenario", default="robust")
    ap.add_argument("--batch", type=int, nargs="*", default=[1, 8, 32, 128, 512])
    ap.add_argument("--duration", type=float, default=0.2)
    ap.add_argument("--rbf", choices=BatchLoop.RBF, default="exact")
    ap.add_argument("--joint-sensing", choices=JOINT_SENSING, default=None,
                    help="the scenario with this joint_sensing (kinematic: the angle/position channels and "
                         "the kinematic filter; default the scenario's own)")
    ap.add_argument("--kinematic-bandwidth", type=float, default=None, help="kinematic_bandwidth_hz (Hz)")
    ap.add_argument("--kinematic-order", type=int, choices=(3, 4), default=None, help="kinematic_filter_order")
    ap.add_argument("--integrator", nargs="*", default=["rk4:10", "etd4:3"],
                    help="integrator:substeps pairs to measure (default rk4:10 etd4:3)")
    a = ap.parse_args(argv)
    cfg = load_config(a.config)
    sc = get_scenario(a.scenario)
    changes = {k: v for k, v in (("joint_sensing", a.joint_sensing), ("kinematic_bandwidth_hz", a.kinematic_bandwidth),
                                 ("kinematic_filter_order", a.kinematic_order)) if v is not None}
    if changes:
        import dataclasses

        sc = dataclasses.replace(sc, name=sc.name + ("_kinematic" if changes.get("joint_sensing") == "kinematic"
                                                      else "_mod"), **changes)
    why = unsupported(BatchElement(cfg, sc))
    if why:
        ap.error(f"scenario {sc.name!r} is not batched: {why}")
    w = max(10, len(sc.name))
    print(f"{'scenario':<{w}} {'integrator':<10} {'substeps':>8} " + " ".join(f"{'B=' + str(b):>9}" for b in a.batch)
          + "   (plant-s per wall-s)")
    for spec in a.integrator:
        integ, _, n = spec.partition(":")
        n = int(n) if n else cfg.loop.plant_substeps
        rates = [throughput_plant_s_per_s(cfg, sc, b, a.duration, integrator=integ, substeps=n, rbf=a.rbf)
                 for b in a.batch]
        print(f"{sc.name:<{w}} {integ:<10} {n:>8} " + " ".join(f"{r:>9.1f}" for r in rates), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
