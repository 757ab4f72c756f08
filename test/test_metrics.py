"""Tests for lepex_ros.core.metrics and lepex_ros.app.plots."""

import json

import numpy as np
import pytest

from lepex_ros.core.metrics import (latency_stats_ms, observer_metrics,
                                    period_stats, tracking_metrics)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _assert_plain(d):
    """All values are plain float/int/None (JSON-serialisable)."""
    for key, val in d.items():
        assert val is None or type(val) in (float, int), (key, type(val))
    json.dumps(d)


# --------------------------------------------------------------- tracking
def test_tracking_hand_computed():
    t_s = np.array([0.0, 0.5, 1.0, 1.5, 2.0])
    ref_N = np.zeros(5)
    force_N = np.array([10.0, -5.0, 3.0, -4.0, 0.0])  # error = force
    u_V = np.array([10.0, -10.0, 2.0, 0.0, 9.0])
    m = tracking_metrics(t_s, force_N, ref_N, u_V, eval_start_s=1.0)
    _assert_plain(m)
    assert m["max_abs_error_N"] == pytest.approx(4.0)
    assert m["rms_error_N"] == pytest.approx(np.sqrt((9 + 16 + 0) / 3))
    assert m["max_abs_error_all_N"] == pytest.approx(10.0)
    assert m["peak_abs_u_V"] == pytest.approx(10.0)
    assert m["rms_u_V"] == pytest.approx(np.sqrt((100 + 100 + 4 + 0 + 81) / 5))
    assert m["saturation_fraction"] == pytest.approx(2 / 5)
    assert m["eval_start_s"] == 1.0
    assert m["n_samples"] == 5


def test_tracking_error_sign_is_force_minus_reference():
    t_s = np.array([1.0, 2.0])
    m = tracking_metrics(t_s, [1.0, 1.0], [3.0, 1.0], [0.0, 0.0])
    assert m["max_abs_error_N"] == pytest.approx(2.0)
    assert m["rms_error_N"] == pytest.approx(np.sqrt(2.0))


def test_tracking_window_edge_inclusive_and_single_sample():
    t_s = np.array([0.0, 0.999, 1.0])
    force_N = np.array([50.0, 40.0, 7.0])
    m = tracking_metrics(t_s, force_N, np.zeros(3), np.zeros(3),
                         eval_start_s=1.0)
    # only t = 1.0 (the boundary sample) is in the window
    assert m["max_abs_error_N"] == pytest.approx(7.0)
    assert m["rms_error_N"] == pytest.approx(7.0)
    assert m["max_abs_error_all_N"] == pytest.approx(50.0)


def test_tracking_window_from_start():
    t_s = np.linspace(0.0, 1.0, 5)
    e_N = np.array([1.0, -1.0, 1.0, -1.0, 1.0])
    m = tracking_metrics(t_s, e_N, np.zeros(5), np.zeros(5), eval_start_s=0.0)
    assert m["rms_error_N"] == pytest.approx(1.0)
    assert m["max_abs_error_N"] == m["max_abs_error_all_N"] == 1.0


def test_tracking_saturation_tolerance_and_custom_limit():
    lim_V = 10.0
    u_V = np.array([lim_V * (1 - 1e-12), -lim_V, 9.99, 0.0])
    m = tracking_metrics(np.arange(4.0), np.zeros(4), np.zeros(4), u_V,
                         eval_start_s=0.0, u_limit_V=lim_V)
    assert m["saturation_fraction"] == pytest.approx(0.5)
    m5 = tracking_metrics(np.arange(4.0), np.zeros(4), np.zeros(4), u_V,
                          eval_start_s=0.0, u_limit_V=5.0)
    assert m5["saturation_fraction"] == pytest.approx(0.75)


def test_tracking_length_mismatch():
    with pytest.raises(ValueError, match="lengths differ.*reference_N=2"):
        tracking_metrics([0, 1, 2], [0, 1, 2], [0, 1], [0, 1, 2])


def test_tracking_empty():
    with pytest.raises(ValueError, match="t_s is empty"):
        tracking_metrics([], [], [], [])


def test_tracking_non_finite_names_array_and_index():
    force_N = np.array([0.0, 1.0, np.nan, np.inf])
    with pytest.raises(ValueError, match=r"force_N .*non-finite.*index 2"):
        tracking_metrics(np.arange(4.0), force_N, np.zeros(4), np.zeros(4))
    u_V = np.array([0.0, -np.inf, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"u_V .*index 1"):
        tracking_metrics(np.arange(4.0), np.zeros(4), np.zeros(4), u_V)


def test_tracking_empty_window():
    with pytest.raises(ValueError, match="no sample in evaluation window"):
        tracking_metrics([0.0, 0.5], [0, 0], [0, 0], [0, 0], eval_start_s=1.0)


def test_tracking_sine_with_known_offset():
    t_s = np.arange(0.0, 3.0, 1e-3)
    ref_N = 200 * np.sin(3 * np.pi * t_s)
    force_N = ref_N + 2.0
    m = tracking_metrics(t_s, force_N, ref_N, np.zeros_like(t_s))
    assert m["max_abs_error_N"] == pytest.approx(2.0)
    assert m["rms_error_N"] == pytest.approx(2.0)
    assert m["n_samples"] == t_s.size


# --------------------------------------------------------------- observer
def test_observer_hand_computed():
    t_s = np.array([0.0, 1.0, 2.0, 3.0])
    true_FL_N = np.array([0.0, 10.0, 10.0, 10.0])
    est_FL_N = np.array([100.0, 13.0, 6.0, 10.0])  # errors 3, -4, 0 in window
    true_xv_A = np.zeros(4)
    est_xv_A = np.array([5.0, 0.1, -0.1, 0.1])
    m = observer_metrics(t_s, true_FL_N, est_FL_N, true_xv_A, est_xv_A,
                         eval_start_s=1.0)
    _assert_plain(m)
    assert m["observer_rms_error_FL_N"] == pytest.approx(np.sqrt(25 / 3))
    assert m["observer_max_abs_error_FL_N"] == pytest.approx(4.0)
    assert m["observer_rms_error_xv_A"] == pytest.approx(0.1)


@pytest.mark.parametrize("which", ["true", "est", "both"])
def test_observer_without_xv(which):
    xv = np.zeros(3)
    true_xv = None if which in ("true", "both") else xv
    est_xv = None if which in ("est", "both") else xv
    m = observer_metrics([1.0, 2.0, 3.0], [1, 2, 3], [1, 2, 4], true_xv,
                         est_xv)
    _assert_plain(m)
    assert m["observer_rms_error_xv_A"] is None
    assert m["observer_max_abs_error_FL_N"] == pytest.approx(1.0)


def test_observer_errors():
    with pytest.raises(ValueError, match="lengths differ"):
        observer_metrics([1, 2], [1, 2], [1, 2], [0, 0, 0], [0, 0])
    with pytest.raises(ValueError, match=r"est_FL_N .*index 0"):
        observer_metrics([1, 2], [1, 2], [np.nan, 2], None, None)
    with pytest.raises(ValueError, match="no sample in evaluation window"):
        observer_metrics([0.1, 0.2], [1, 2], [1, 2], None, None)


# ---------------------------------------------------------------- latency
def test_latency_hand_example():
    # 1..5 ms: p50 = 3, p99 = 4 + 0.96 * (5 - 4) = 4.96 (linear)
    s = latency_stats_ms(np.array([5.0, 1.0, 3.0, 2.0, 4.0]) * 1e-3)
    _assert_plain(s)
    assert s["p50"] == pytest.approx(3.0)
    assert s["p99"] == pytest.approx(4.96)
    assert s["max"] == pytest.approx(5.0)
    assert s["mean"] == pytest.approx(3.0)
    assert s["n"] == 5


def test_latency_two_samples_interpolates():
    s = latency_stats_ms([0.001, 0.002])
    assert s["p50"] == pytest.approx(1.5)
    assert s["p99"] == pytest.approx(1.99)


@pytest.mark.parametrize("empty", [[], np.array([]), None])
def test_latency_empty(empty):
    s = latency_stats_ms(empty)
    assert s == {"p50": None, "p99": None, "max": None, "mean": None, "n": 0}
    json.dumps(s)


def test_latency_non_finite():
    with pytest.raises(ValueError, match="latency_s .*index 1"):
        latency_stats_ms([0.001, np.nan])


# ----------------------------------------------------------------- period
def test_period_synthetic_jitter_and_one_overrun():
    nominal_s = 1e-3
    n = 1000
    # alternating +-0.05 ms jitter plus one 2.0 ms overrun at period 500
    period_s = nominal_s + 0.05e-3 * np.where(np.arange(n) % 2 == 0, 1, -1)
    period_s[500] = 2.0e-3
    t_s = np.concatenate([[0.0], np.cumsum(period_s)])
    s = period_stats(t_s, nominal_s)
    _assert_plain(s)
    p_ms = period_s * 1e3
    assert s["n_periods"] == n
    assert s["period_mean_ms"] == pytest.approx(p_ms.mean())
    assert s["period_std_ms"] == pytest.approx(p_ms.std())
    assert s["period_min_ms"] == pytest.approx(0.95)
    assert s["period_max_ms"] == pytest.approx(2.0)
    # 999 jitter samples of 0.05 ms and one of 1.0 ms: p99 at rank 989.01
    assert s["jitter_p99_ms"] == pytest.approx(0.05)
    assert s["deadline_miss_ratio"] == pytest.approx(1 / n)
    assert s["nominal_period_ms"] == pytest.approx(1.0)


def test_period_deadline_factor_boundary():
    # periods 1.0, 1.5, 1.6 ms: with factor 1.5 only 1.6 > 1.5 misses
    t_s = np.array([0.0, 1.0, 2.5, 4.1]) * 1e-3
    assert period_stats(t_s, 1e-3)["deadline_miss_ratio"] == \
        pytest.approx(1 / 3)
    assert period_stats(t_s, 1e-3, deadline_factor=1.05)[
        "deadline_miss_ratio"] == pytest.approx(2 / 3)


def test_period_p99_jitter_hand_example():
    # 101 timestamps -> 100 periods, jitter 0..0.99 ms in 0.01 steps
    period_ms = 1.0 + np.arange(100) * 0.01
    t_s = np.concatenate([[0.0], np.cumsum(period_ms)]) * 1e-3
    s = period_stats(t_s, 1e-3, deadline_factor=10.0)
    assert s["jitter_p99_ms"] == pytest.approx(0.99 * 0.99, abs=1e-9)
    assert s["deadline_miss_ratio"] == 0.0


def test_period_errors():
    with pytest.raises(ValueError, match="at least two"):
        period_stats([0.0], 1e-3)
    with pytest.raises(ValueError, match="positive"):
        period_stats([0.0, 1e-3], 0.0)
    with pytest.raises(ValueError, match="t_s .*index 1"):
        period_stats([0.0, np.nan, 2e-3], 1e-3)


# ------------------------------------------------------------------ plots
def _assert_pngs(paths, names):
    assert sorted(p.name for p in paths) == sorted(names)
    for p in paths:
        assert p.is_file() and p.stat().st_size > 0
        with open(p, "rb") as fh:
            assert fh.read(8) == PNG_SIGNATURE


def test_plot_paper_figures_smoke(tmp_path):
    import matplotlib.pyplot as plt

    from lepex_ros.app.plots import default_zoom_window_s, plot_paper_figures

    t_s = np.arange(0.0, 2.0, 1e-3)
    ref_N = 200 * np.sin(3 * np.pi * t_s)
    force_N = 200 * np.sin(3 * np.pi * (t_s - 0.003))
    u_V = np.clip(12 * np.cos(3 * np.pi * t_s), -10, 10)
    out = tmp_path / "figs" / "nested"
    n_open = len(plt.get_fignums())
    paths = plot_paper_figures(out, t_s, force_N, ref_N, u_V,
                               est_FL_N=force_N + 1.0, title="smoke")
    _assert_pngs(paths, ["fig4_tracking.png", "fig5_zoom.png",
                         "fig6_error.png", "fig7_control.png"])
    assert len(plt.get_fignums()) == n_open  # figures closed
    # default zoom: 0.2 s around the first reference peak after 1 s (1.5 s)
    t0_s, t1_s = default_zoom_window_s(t_s, ref_N, 1.0)
    assert t0_s == pytest.approx(1.4, abs=2e-3)
    assert t1_s - t0_s == pytest.approx(0.2)
    # explicit zoom, no estimate, no voltage limit lines
    paths = plot_paper_figures(tmp_path, t_s, force_N, ref_N, u_V,
                               zoom=(0.2, 0.4), u_limit_V=None)
    _assert_pngs(paths, ["fig4_tracking.png", "fig5_zoom.png",
                         "fig6_error.png", "fig7_control.png"])


def test_plot_histograms_smoke(tmp_path):
    from lepex_ros.app.plots import plot_histograms

    rng = np.random.default_rng(0)
    paths = plot_histograms(tmp_path / "h", latency_ms=rng.gamma(4, 0.02, 500),
                            period_ms=1.0 + rng.normal(0, 0.02, 500))
    _assert_pngs(paths, ["latency_hist.png", "period_hist.png"])
    only = plot_histograms(tmp_path / "p", period_ms=[1.0, 1.1, 0.9])
    _assert_pngs(only, ["period_hist.png"])
    assert plot_histograms(tmp_path / "none") == []
    # a lockstep run's periods are all T: no period histogram; the latency's axis names the measure
    assert plot_histograms(tmp_path / "lock", period_ms=[1.0] * 50) == []
    lab = plot_histograms(tmp_path / "l", latency_ms=[0.5, 0.6, 0.7], latency_label="sample stamp -> command")
    _assert_pngs(lab, ["latency_hist.png"])


def test_error_axis_is_the_evaluation_windows():
    from lepex_ros.app.plots import error_axis_limits_N

    lo, hi = error_axis_limits_N(np.array([-0.03, 0.01, 0.028, np.nan]))
    assert lo < -0.03 and hi > 0.028 and hi - lo < 0.1      # +-0.03 N visible, not a -2..0.5 N axis
    assert error_axis_limits_N(np.array([np.nan])) == (-1.0, 1.0)
