"""What the truth plant costs per sample, and how many sub-steps each integrator needs.

``python -m lepex_ros.app.bench.plant [--config FILE] [--json PATH]``

The sim driver steps the truth plant in its 1 kHz sampling thread, so its cost per sample is CPU
the separate-process stack does not have for the loop (docs/BENCHMARKS.md, issue 11). Reported per
plant, integrator (``rk4``, ``etd4``: core/plants.py) and sub-step count: the best-of-5 mean cost of
``step`` (us), and the largest force deviation (N) over 2 s of a random-walk valve voltage against
the same plant by RK4 at 200 sub-steps (:func:`substep_error_N`; the loop's accuracy is 0.031 N max
error on ``paper``).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from ...core.model import coefficients, holding_spool_A
from ...core.params import PlantParams, load_config
from ...core.plants import PLANTS, make_plant

SUBSTEPS = {"rk4": (2, 3, 5, 10, 20, 40), "etd4": (1, 2, 3, 5, 10)}
REFERENCE_SUBSTEPS = 200          # by RK4


def random_walk_voltage_V(n: int, seed: int = 0, step_V: float = 0.05) -> np.ndarray:
    """A valve voltage held for each of ``n`` samples: a random walk from the voltage that holds 0 N."""
    rng = np.random.default_rng(seed)
    return -0.844 + np.cumsum(rng.normal(0.0, step_V, n))


def _plant(kind: str, p: PlantParams, integrator: str):
    plant = make_plant(kind, p, force_N=0.0, spool_A=holding_spool_A(coefficients(p), 0.0))
    plant.integrator = integrator
    return plant


def plant_force_N(kind: str, p: PlantParams, u_V: np.ndarray, substeps: int, period_s: float = 1e-3,
                  integrator: str = "rk4") -> np.ndarray:
    """Force after each sample of ``u_V`` (held), from rest at 0 N with the holding spool."""
    plant = _plant(kind, p, integrator)
    return np.array([plant.step(u, period_s, substeps).force_N for u in u_V])


def substep_error_N(kind: str, p: PlantParams, substeps: int, duration_s: float = 2.0, period_s: float = 1e-3,
                    seed: int = 0, integrator: str = "rk4") -> float:
    """Max |F(``integrator``, substeps) - F(RK4, 200 sub-steps)| (N) over ``duration_s`` of
    :func:`random_walk_voltage_V`."""
    u = random_walk_voltage_V(int(round(duration_s / period_s)), seed)
    ref = plant_force_N(kind, p, u, REFERENCE_SUBSTEPS, period_s)
    return float(np.max(np.abs(plant_force_N(kind, p, u, substeps, period_s, integrator) - ref)))


def step_cost_us(kind: str, p: PlantParams, substeps: int, calls: int = 500, repeats: int = 5,
                 integrator: str = "rk4") -> float:
    """Best of ``repeats`` of the mean cost of one ``step`` over ``calls`` samples (us)."""
    plant = _plant(kind, p, integrator)
    u = random_walk_voltage_V(calls)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for v in u:
            plant.step(v, 1e-3, substeps)
        best = min(best, (time.perf_counter() - t0) / calls)
    return best * 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lepex_ros.app.bench.plant", description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="config/paper_rig.yaml", help="rig YAML (its plant section)")
    ap.add_argument("--json", help="write the table as JSON here")
    a = ap.parse_args(argv)
    cfg = load_config(a.config)
    rows = []
    print(f"{'plant':<12} {'integrator':<10} {'substeps':>8} {'step us':>9} {'max dev N':>11}"
          f"  (vs RK4 at {REFERENCE_SUBSTEPS} sub-steps)")
    for kind in PLANTS:
        for integ, counts in SUBSTEPS.items():
            for n in counts:
                row = {"plant": kind, "integrator": integ, "substeps": n,
                       "step_us": step_cost_us(kind, cfg.plant, n, integrator=integ),
                       "max_force_deviation_N": substep_error_N(kind, cfg.plant, n, integrator=integ)}
                rows.append(row)
                mine = n == cfg.loop.plant_substeps and integ == cfg.loop.plant_integrator
                print(f"{kind:<12} {integ:<10} {n:>8} {row['step_us']:>9.1f} {row['max_force_deviation_N']:>11.2e}"
                      + ("  <- config" if mine else ""))
    if a.json:
        Path(a.json).write_text(json.dumps({"config": a.config, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
