"""The scenario targets of issue [1/6], run through the real closed loop (10 s each, ~2 s wall).

Targets that the current design does not meet are strict xfails carrying the measured figure:
they turn into failures the day the design meets them, so they cannot be forgotten.
"""
import functools

import pytest

from lepex_ros.core.params import load_config
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.core.sim import run_closed_loop

PAPER_SIM_MAX_ERROR_N = 0.774   # Sec. 4.1, Fig. 6
PAPER_EXP_MAX_ERROR_N = 0.966   # Sec. 4.2, Fig. 11


@functools.lru_cache(maxsize=None)
def metrics(scenario: str, controller: str, **overrides) -> dict:
    cfg = load_config("config/paper_rig.yaml")
    if overrides:
        cfg = cfg.replace(**{k.replace("__", "."): v for k, v in overrides.items()})
    return run_closed_loop(cfg, get_scenario(scenario), controller, duration_s=10.0).metrics


@pytest.fixture(autouse=True)
def _repo_cwd(repo_root, monkeypatch):
    monkeypatch.chdir(repo_root)


def test_paper_adaptive_meets_the_papers_simulation_figure():
    """Sec. 4.1: 0.774 N; mode adaptive with config/paper_rig.yaml (NN term on)."""
    m = metrics("paper", "adaptive")
    assert m["max_abs_error_N"] <= PAPER_SIM_MAX_ERROR_N
    assert m["peak_abs_u_V"] <= 10.0
    assert m["observer_rms_error_FL_N"] < 0.01


def test_literal_law_misses_by_orders_of_magnitude():
    """The brief's measured fact: the continuous law sampled naively misses by ~100x."""
    literal, adaptive = metrics("paper", "literal"), metrics("paper", "adaptive")
    assert literal["max_abs_error_N"] > 50 * PAPER_SIM_MAX_ERROR_N
    assert literal["max_abs_error_N"] > 100 * adaptive["max_abs_error_N"]


def test_paper_error_poles_amplify_prediction_error():
    """Eq. (15)'s own poles (-24, -585 1/s) in the sampled loop: far worse than the default poles."""
    paper_poles = metrics("paper", "adaptive", controller__feedback_pole_fast_rad_s=0.0,
                          controller__feedback_pole_slow_rad_s=0.0)
    assert paper_poles["max_abs_error_N"] > 10 * metrics("paper", "adaptive")["max_abs_error_N"]


def test_paper_nn_term_is_on_by_default():
    """The target above is met with the eq. (18)/(20) NN term active, not by switching it off."""
    m = metrics("paper", "adaptive")
    assert m["controller_weight_norm"] > 0.0


def test_paper_with_table1_initial_weights_meets_the_papers_simulation_figure():
    """Was a strict xfail (25 N, a +-20 N oscillation from W0's random slopes). Met since the NN's weight
    projection (issue 13, safe adaptation): W0 is scaled onto norm(W) <= 0.1 V at the first update;
    measured 0.0320 N (without the projection 0.0679 N, the monitor freezing it; neither: 51.5 N)."""
    m = metrics("paper", "adaptive", controller__weight_init_max=0.2)
    assert m["max_abs_error_N"] <= PAPER_SIM_MAX_ERROR_N


def test_robust_meets_the_papers_experimental_figure():
    m = metrics("robust", "adaptive")
    assert m["max_abs_error_N"] <= PAPER_EXP_MAX_ERROR_N
    assert m["peak_abs_u_V"] <= 10.0


@pytest.mark.parametrize("seed", [1, 2])
def test_robust_target_holds_for_other_noise_seeds(seed):
    assert metrics("robust", "adaptive", sensors__seed=seed)["max_abs_error_N"] <= PAPER_EXP_MAX_ERROR_N


ISSUE13_ROBUST_MAX_ERROR_N = 0.6   # issue 13's target (goal 0.48 N)


@pytest.mark.parametrize("seed", [None, 1, 2])
def test_robust_meets_the_issue13_target(seed):
    """Issue 13: `robust` <= 0.6 N. Met since the residual anticipation (docs/results.md, "Quiet hold and
    residual anticipation"): measured 0.408 N (sensor seed 7), 0.378 N (1), 0.431 N (2); 0.7528 N before."""
    over = {} if seed is None else {"sensors__seed": seed}
    assert metrics("robust", "adaptive", **over)["max_abs_error_N"] <= ISSUE13_ROBUST_MAX_ERROR_N


def test_robust_is_five_times_better_than_pid():
    m, pid = metrics("robust", "adaptive"), metrics("robust", "pid")
    assert 5 * m["max_abs_error_N"] <= pid["max_abs_error_N"]
    assert m["peak_abs_u_V"] <= 10.0


def test_robust_needs_the_nn_term():
    """On `robust` the adaptive NN term carries the result: without it the error is several times larger
    (measured 10 s: 0.587 N with, 2.80 N without)."""
    with_nn, without = metrics("robust", "adaptive"), metrics("robust", "adaptive", controller__nn_enabled=False)
    assert without["max_abs_error_N"] > 3 * with_nn["max_abs_error_N"]


START_UP_MAX_ERROR_N = 5.0      # issue 13 item 5: the whole run, start-up included, on `robust`


def test_robust_start_up_is_bumpless():
    """Issue 13 item 5: max |F_L - r| over the whole run (the first second too: what the wearer feels
    first) <= 5 N on `robust`. Measured 4.53 N with the observer started from the rig at rest; the
    ablation (observer.start_at_rest false: the model's own holding opening, a zero residual) asks
    at once for the model's holding voltage, a 0.7 V step: 58.9 N (68.2 N before the two-chamber
    rig itself started at rest)."""
    m = metrics("robust", "adaptive")
    assert m["max_abs_error_all_N"] <= START_UP_MAX_ERROR_N
    off = metrics("robust", "adaptive", observer__start_at_rest=False)
    assert off["max_abs_error_all_N"] > 5 * m["max_abs_error_all_N"]
