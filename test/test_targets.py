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
    """Eq. (15)'s own poles (-24, -585 1/s) in the sampled loop: worse than the default poles."""
    paper_poles = metrics("paper", "adaptive", controller__feedback_pole_fast_rad_s=0.0,
                          controller__feedback_pole_slow_rad_s=0.0)
    assert paper_poles["max_abs_error_N"] > 10 * metrics("paper", "adaptive")["max_abs_error_N"]


@pytest.mark.xfail(strict=True, reason="measured 27.5 N: the eq. (18)/(20) NN term with W0 ~ U[0, 0.2] "
                   "degrades the sampled loop (docs/results.md)")
def test_paper_with_nn_term_meets_the_papers_simulation_figure():
    assert metrics("paper", "adaptive", controller__nn_enabled=True)["max_abs_error_N"] <= PAPER_SIM_MAX_ERROR_N


@pytest.mark.xfail(strict=True, reason="measured 9.4 N with the disturbance state, 252 N without; "
                   "model static gain is 2.3x the truth (docs/results.md)")
def test_robust_meets_the_papers_experimental_figure():
    m = metrics("robust", "adaptive", observer__disturbance_pole_rad_s=300.0)
    assert m["max_abs_error_N"] <= PAPER_EXP_MAX_ERROR_N


@pytest.mark.xfail(strict=True, reason="measured 9.4 N vs PID 20.4 N: 2.2x, not 5x (docs/results.md)")
def test_robust_is_five_times_better_than_pid():
    m = metrics("robust", "adaptive", observer__disturbance_pole_rad_s=300.0)
    assert 5 * m["max_abs_error_N"] <= metrics("robust", "pid")["max_abs_error_N"]


def test_robust_disturbance_state_beats_pid():
    """What the design does achieve on `robust` today: better than the PID baseline, bounded u."""
    m = metrics("robust", "adaptive", observer__disturbance_pole_rad_s=300.0)
    assert m["max_abs_error_N"] < metrics("robust", "pid")["max_abs_error_N"]
    assert m["peak_abs_u_V"] <= 10.0
