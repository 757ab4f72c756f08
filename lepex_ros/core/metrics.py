"""Performance metrics for force tracking, observer accuracy and loop timing.

All functions return plain Python ``float``/``int``/``None`` values so the
results can be written straight to JSON.
"""

import numpy as np

__all__ = [
    "tracking_metrics",
    "observer_metrics",
    "latency_stats_ms",
    "period_stats",
]


def _as_1d(name, x):
    """Flatten ``x`` to a float array; ``ValueError`` if empty/non-finite."""
    arr = np.asarray(x, dtype=float)
    if arr.ndim != 1:
        arr = arr.reshape(-1)
    if arr.size == 0:
        raise ValueError(f"{name} is empty")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{name} contains non-finite values (first at index "
                         f"{i}: {float(arr[i])})")
    return arr


def _check_arrays(**arrays):
    """Validate named arrays (non-empty, finite, equal length); return them."""
    out = {name: _as_1d(name, x) for name, x in arrays.items()}
    lengths = {name: a.size for name, a in out.items()}
    if len(set(lengths.values())) > 1:
        desc = ", ".join(f"{n}={m}" for n, m in lengths.items())
        raise ValueError(f"array lengths differ: {desc}")
    return out


def _window_mask(t_s, eval_start_s):
    """Boolean mask of samples with ``t_s >= eval_start_s``; error if none."""
    mask = t_s >= eval_start_s
    if not mask.any():
        raise ValueError(
            f"no sample in evaluation window t >= {eval_start_s} s "
            f"(last sample at t = {float(t_s[-1])} s)")
    return mask


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def tracking_metrics(t_s, force_N, reference_N, u_V, *, eval_start_s=1.0,
                     u_limit_V=10.0):
    """Force-tracking and control-effort metrics.

    Parameters
    ----------
    t_s, force_N, reference_N, u_V : array_like
        Equal-length 1-D samples of time [s], measured force [N], reference
        force [N] and control voltage [V].
    eval_start_s : float
        Start of the evaluation window (``t_s >= eval_start_s``), excluding
        the initial transient.
    u_limit_V : float
        Actuator voltage limit; a sample counts as saturated when
        ``|u| >= u_limit_V * (1 - 1e-9)``.

    Returns
    -------
    dict
        ``max_abs_error_N``, ``rms_error_N`` (evaluation window),
        ``max_abs_error_all_N`` (whole run), ``peak_abs_u_V``, ``rms_u_V``,
        ``saturation_fraction`` (whole run), ``eval_start_s``, ``n_samples``.
        The error is ``force_N - reference_N``.

    Raises
    ------
    ValueError
        On length mismatch, empty or non-finite input, or an empty window.
    """
    a = _check_arrays(t_s=t_s, force_N=force_N, reference_N=reference_N,
                      u_V=u_V)
    t, u = a["t_s"], a["u_V"]
    err_N = a["force_N"] - a["reference_N"]
    mask = _window_mask(t, eval_start_s)
    abs_u = np.abs(u)
    return {
        "max_abs_error_N": float(np.max(np.abs(err_N[mask]))),
        "rms_error_N": _rms(err_N[mask]),
        "max_abs_error_all_N": float(np.max(np.abs(err_N))),
        "peak_abs_u_V": float(np.max(abs_u)),
        "rms_u_V": _rms(u),
        "saturation_fraction": float(
            np.mean(abs_u >= u_limit_V * (1.0 - 1e-9))),
        "eval_start_s": float(eval_start_s),
        "n_samples": int(t.size),
    }


def observer_metrics(t_s, true_FL_N, est_FL_N, true_xv_A, est_xv_A, *,
                     eval_start_s=1.0):
    """Observer estimation errors over the evaluation window.

    Parameters
    ----------
    t_s : array_like
        Time [s].
    true_FL_N, est_FL_N : array_like
        True and estimated load force [N].
    true_xv_A, est_xv_A : array_like or None
        True and estimated servo-valve spool state x_v, in the recorded
        units (A). If either is ``None`` (truth not recorded) the xv metric
        is ``None``.
    eval_start_s : float
        Start of the evaluation window (``t_s >= eval_start_s``).

    Returns
    -------
    dict
        ``observer_rms_error_FL_N``, ``observer_max_abs_error_FL_N``,
        ``observer_rms_error_xv_A`` (``None`` when xv is unavailable).
        Errors are estimate minus truth.

    Raises
    ------
    ValueError
        On length mismatch, empty or non-finite input, or an empty window.
    """
    arrays = {"t_s": t_s, "true_FL_N": true_FL_N, "est_FL_N": est_FL_N}
    have_xv = true_xv_A is not None and est_xv_A is not None
    if have_xv:
        arrays.update(true_xv_A=true_xv_A, est_xv_A=est_xv_A)
    a = _check_arrays(**arrays)
    mask = _window_mask(a["t_s"], eval_start_s)
    err_FL_N = (a["est_FL_N"] - a["true_FL_N"])[mask]
    rms_xv_A = None
    if have_xv:
        rms_xv_A = _rms((a["est_xv_A"] - a["true_xv_A"])[mask])
    return {
        "observer_rms_error_FL_N": _rms(err_FL_N),
        "observer_rms_error_xv_A": rms_xv_A,
        "observer_max_abs_error_FL_N": float(np.max(np.abs(err_FL_N))),
    }


def latency_stats_ms(latency_s):
    """Summary statistics of latencies, reported in milliseconds.

    Parameters
    ----------
    latency_s : array_like
        Latency samples [s]. Non-finite samples raise ``ValueError``.

    Returns
    -------
    dict
        ``p50``, ``p99`` (``np.percentile``, linear interpolation), ``max``,
        ``mean`` in ms and the sample count ``n``. For empty input all
        statistics are ``None`` and ``n`` is 0.
    """
    lat = np.asarray(latency_s if latency_s is not None else [],
                     dtype=float).reshape(-1)
    if lat.size == 0:
        return {"p50": None, "p99": None, "max": None, "mean": None, "n": 0}
    lat_ms = _as_1d("latency_s", lat) * 1e3
    p50, p99 = np.percentile(lat_ms, [50.0, 99.0], method="linear")
    return {
        "p50": float(p50),
        "p99": float(p99),
        "max": float(np.max(lat_ms)),
        "mean": float(np.mean(lat_ms)),
        "n": int(lat_ms.size),
    }


def period_stats(t_s, nominal_period_s, deadline_factor=1.5):
    """Loop-period statistics from sample timestamps.

    Parameters
    ----------
    t_s : array_like
        Timestamps of successive loop iterations [s] (at least two).
    nominal_period_s : float
        Nominal loop period [s], e.g. 1e-3 for a 1 kHz loop.
    deadline_factor : float
        A period longer than ``deadline_factor * nominal_period_s`` counts
        as a deadline miss.

    Returns
    -------
    dict
        ``period_mean_ms``, ``period_std_ms`` (population), ``period_min_ms``,
        ``period_max_ms``, ``jitter_p99_ms`` (99th percentile of
        ``|period - nominal|``), ``deadline_miss_ratio`` (fraction of
        periods), ``nominal_period_ms``, ``n_periods``.

    Raises
    ------
    ValueError
        If fewer than two finite timestamps are given or the nominal period
        is not positive.
    """
    t = _as_1d("t_s", t_s)
    if t.size < 2:
        raise ValueError("t_s needs at least two timestamps to form a period")
    if not nominal_period_s > 0:
        raise ValueError(
            f"nominal_period_s must be positive, got {nominal_period_s!r}")
    period_ms = np.diff(t) * 1e3
    nominal_ms = float(nominal_period_s) * 1e3
    jitter_ms = np.abs(period_ms - nominal_ms)
    return {
        "period_mean_ms": float(np.mean(period_ms)),
        "period_std_ms": float(np.std(period_ms)),
        "period_min_ms": float(np.min(period_ms)),
        "period_max_ms": float(np.max(period_ms)),
        "jitter_p99_ms": float(np.percentile(jitter_ms, 99.0,
                                             method="linear")),
        "deadline_miss_ratio": float(
            np.mean(period_ms > deadline_factor * nominal_ms)),
        "nominal_period_ms": nominal_ms,
        "n_periods": int(period_ms.size),
    }


def format_metric_rows(m: dict, keys) -> list[str]:
    """One aligned text row per key of a metrics dict (dicts inline, floats to 6 digits)."""
    rows = []
    for k in keys:
        v = m.get(k)
        if isinstance(v, dict):
            v = ", ".join(f"{a}={b:.4g}" if isinstance(b, float) else f"{a}={b}" for a, b in v.items())
        elif isinstance(v, float):
            v = f"{v:.6g}"
        rows.append(f"  {k:<30} {v}")
    return rows
