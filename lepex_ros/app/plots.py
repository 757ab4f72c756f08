"""Offline figures modelled on Song et al. (Figs. 4-7) and timing histograms.

Matplotlib is imported lazily and switched to the non-interactive 'Agg'
backend inside the plotting functions, so importing this module (or the
control core) never touches a display.
"""

from pathlib import Path

import numpy as np

__all__ = ["plot_paper_figures", "plot_histograms", "default_zoom_window_s", "error_axis_limits_N"]

_FIGSIZE_IN = (8, 4)
LATENCY_LABELS = {"stamp": "sample stamp -> command received by the recorder",
                  "log": "measurement -> command, both as received by the recorder"}
_DPI = 120


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _legend_outside(ax):
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8,
              borderaxespad=0.0)


def _save(plt, fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)
    return path


def default_zoom_window_s(t_s, reference_N, eval_start_s=1.0, width_s=0.2):
    """Window of ``width_s`` centred on the first reference peak after
    ``eval_start_s``.

    Parameters
    ----------
    t_s, reference_N : array_like
        Time [s] and reference force [N].
    eval_start_s : float
        Only peaks at ``t_s >= eval_start_s`` are considered (falls back to
        the whole run if the window is empty).
    width_s : float
        Width of the zoom window [s].

    Returns
    -------
    tuple of float
        ``(t0_s, t1_s)``, clipped to the recorded time range.
    """
    t = np.asarray(t_s, dtype=float)
    r = np.asarray(reference_N, dtype=float)
    idx = np.flatnonzero(t >= eval_start_s)
    if idx.size == 0:
        idx = np.arange(t.size)
    rw = r[idx]
    # first interior local maximum of the reference; else the global maximum
    peaks = np.flatnonzero((rw[1:-1] >= rw[:-2]) & (rw[1:-1] > rw[2:])) + 1
    k = idx[peaks[0]] if peaks.size else idx[int(np.argmax(rw))]
    half_s = 0.5 * width_s
    t0_s = max(float(t[k]) - half_s, float(t[0]))
    t1_s = min(t0_s + width_s, float(t[-1]))
    return t0_s, t1_s


def error_axis_limits_N(error_N, pad=0.15):
    """y-limits (N) that show ``error_N`` (the evaluation window's errors) with ``pad`` margin."""
    e = np.asarray(error_N, dtype=float)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return -1.0, 1.0
    lo, hi = float(e.min()), float(e.max())
    span = max(hi - lo, 1e-6)
    return lo - pad * span, hi + pad * span


def plot_paper_figures(out_dir, t_s, force_N, reference_N, u_V, *,
                       est_FL_N=None, title="", zoom=None, eval_start_s=1.0,
                       u_limit_V=10.0):
    """Write tracking, zoom, error and control-voltage figures as PNG.

    Parameters
    ----------
    out_dir : str or Path
        Output directory (created if needed).
    t_s, force_N, reference_N, u_V : array_like
        Equal-length time [s], measured force [N], reference force [N] and
        control voltage [V].
    est_FL_N : array_like, optional
        Observer estimate of the load force [N], drawn in the zoom figure.
    title : str
        Prefix for the figure titles.
    zoom : tuple of float, optional
        ``(t0_s, t1_s)`` zoom window; default
        :func:`default_zoom_window_s` (0.2 s around the first reference peak
        after ``eval_start_s``).
    eval_start_s : float
        Start of the evaluation window for the annotated max ``|error|``.
    u_limit_V : float, optional
        Voltage limit drawn as +-lines in the control figure; ``None`` to
        omit.

    Returns
    -------
    list of Path
        ``fig4_tracking.png``, ``fig5_zoom.png``, ``fig6_error.png``,
        ``fig7_control.png``.
    """
    plt = _pyplot()
    from matplotlib.patches import Rectangle

    t = np.asarray(t_s, dtype=float)
    f = np.asarray(force_N, dtype=float)
    r = np.asarray(reference_N, dtype=float)
    u = np.asarray(u_V, dtype=float)
    est = None if est_FL_N is None else np.asarray(est_FL_N, dtype=float)
    lengths = {len(x) for x in (t, f, r, u) + (() if est is None else (est,))}
    if len(lengths) != 1 or t.size == 0:
        raise ValueError("t_s, force_N, reference_N, u_V (and est_FL_N) must "
                         "be non-empty and of equal length")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prefix = f"{title}: " if title else ""
    if zoom is None:
        zoom = default_zoom_window_s(t, r, eval_start_s)
    z0_s, z1_s = float(zoom[0]), float(zoom[1])
    zmask = (t >= z0_s) & (t <= z1_s)
    if not zmask.any():
        raise ValueError(f"zoom window {zoom} contains no samples")
    paths = []

    # Fig. 4: reference and actual force, zoom window marked
    fig, ax = plt.subplots(figsize=_FIGSIZE_IN)
    # the measurement first, the reference dashed over it: at 0.03 N error the two coincide, and
    # the reference drawn first would be hidden under the force
    ax.plot(t, f, color="tab:blue", lw=1.4, label="actual $F$ [N]", zorder=2)
    ax.plot(t, r, "--", color="tab:red", lw=1.0, label="reference $F_d$ [N]", zorder=3)
    zvals = np.concatenate([f[zmask], r[zmask]])
    zpad_N = 0.08 * max(np.ptp(zvals), 1e-9)
    y0_N, y1_N = zvals.min() - zpad_N, zvals.max() + zpad_N
    ax.add_patch(Rectangle((z0_s, y0_N), z1_s - z0_s, y1_N - y0_N, fill=False,
                           ec="black", lw=1.2, zorder=5, label="zoom window"))
    ax.set_xlabel("time $t$ [s]")
    ax.set_ylabel("force [N]")
    ax.set_title(f"{prefix}force tracking")
    ax.grid(True, alpha=0.4)
    _legend_outside(ax)
    ax.margins(x=0)
    paths.append(_save(plt, fig, out / "fig4_tracking.png"))

    # Fig. 5: zoom window (with observer estimate if given)
    fig, ax = plt.subplots(figsize=_FIGSIZE_IN)
    ax.plot(t[zmask], f[zmask], color="tab:blue", lw=1.8, label="actual $F$ [N]", zorder=2)
    if est is not None:
        ax.plot(t[zmask], est[zmask], ":", color="tab:green", lw=1.5,
                label=r"observer estimate $\hat{F}_L$ [N]", zorder=3)
    ax.plot(t[zmask], r[zmask], "--", color="tab:red", lw=1.2,
            label="reference $F_d$ [N]", zorder=4)
    ax.set_xlim(z0_s, z1_s)
    ax.set_xlabel("time $t$ [s]")
    ax.set_ylabel("force [N]")
    ax.set_title(f"{prefix}zoom {z0_s:.3f}-{z1_s:.3f} s")
    ax.grid(True, alpha=0.4)
    _legend_outside(ax)
    paths.append(_save(plt, fig, out / "fig5_zoom.png"))

    # Fig. 6: tracking error, max |e| over the evaluation window annotated
    e_N = f - r
    fig, ax = plt.subplots(figsize=_FIGSIZE_IN)
    ax.plot(t, e_N, color="tab:blue", lw=1.0, label="error $F - F_d$ [N]")
    wmask = t >= eval_start_s
    if wmask.any() and not wmask.all():
        # the y-axis is the evaluation window's: a start-up transient of several N would
        # otherwise flatten the +-0.03 N that the window holds into a line
        lo_N, hi_N = error_axis_limits_N(e_N[wmask])
        ax.set_ylim(lo_N, hi_N)
        start = ~wmask
        peak_N = float(np.max(np.abs(e_N[start]))) if start.any() else 0.0
        clipped = " (clipped)" if np.any((e_N[start] < lo_N) | (e_N[start] > hi_N)) else ""
        ax.axvspan(t[0], eval_start_s, color="0.85", alpha=0.6,
                   label=f"start-up, not evaluated\n(|e| up to {peak_N:.3g} N){clipped}")
    if wmask.any():
        ax.axvspan(eval_start_s, t[-1], color="tab:orange", alpha=0.12,
                   label=f"evaluation window ($t \\geq {eval_start_s:g}$ s)")
        k = np.flatnonzero(wmask)[np.argmax(np.abs(e_N[wmask]))]
        emax_N = abs(e_N[k])
        for sign in (1.0, -1.0):
            ax.hlines(sign * emax_N, eval_start_s, t[-1], colors="tab:red",
                      linestyles=":", lw=1.0)
        ax.plot(t[k], e_N[k], "o", color="tab:red", ms=5, zorder=5,
                label=f"max |e| = {emax_N:.2f} N\n(t = {t[k]:.3f} s)")
    ax.set_xlabel("time $t$ [s]")
    ax.set_ylabel("force error [N]")
    ax.set_title(f"{prefix}tracking error")
    ax.grid(True, alpha=0.4)
    _legend_outside(ax)
    ax.margins(x=0)
    paths.append(_save(plt, fig, out / "fig6_error.png"))

    # Fig. 7: control voltage
    fig, ax = plt.subplots(figsize=_FIGSIZE_IN)
    ax.plot(t, u, color="tab:purple", lw=1.0, label="control $u$")
    if u_limit_V is not None:
        for sign in (1.0, -1.0):
            ax.axhline(sign * u_limit_V, color="black", ls="--", lw=1.0,
                       label=f"$\\pm${u_limit_V:g} V limit" if sign > 0
                       else None)
    ax.set_xlabel("time $t$ [s]")
    ax.set_ylabel("control voltage $u$ [V]")
    ax.set_title(f"{prefix}control input")
    ax.grid(True, alpha=0.4)
    _legend_outside(ax)
    ax.margins(x=0)
    paths.append(_save(plt, fig, out / "fig7_control.png"))
    return paths


def plot_histograms(out_dir, latency_ms=None, period_ms=None,
                    nominal_period_ms=1.0, latency_label="sample-to-command latency"):
    """Write latency and/or loop-period histograms as PNG.

    Parameters
    ----------
    out_dir : str or Path
        Output directory (created if needed).
    latency_ms : array_like, optional
        Latency samples [ms]; writes ``latency_hist.png`` if non-empty.
    period_ms : array_like, optional
        Loop periods [ms]; writes ``period_hist.png`` if non-empty and the
        periods vary (a lockstep run's are all the nominal one: one bar says
        nothing), with the nominal period marked.
    latency_label : str
        What the latency measures (axis and title), e.g. "sample stamp ->
        command received by the recorder".
    nominal_period_ms : float
        Nominal loop period [ms].

    Returns
    -------
    list of Path
        The files written (possibly empty).
    """
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    if latency_ms is not None and np.size(latency_ms) > 0:
        lat = np.asarray(latency_ms, dtype=float).reshape(-1)
        p50, p99 = np.percentile(lat, [50.0, 99.0])
        fig, ax = plt.subplots(figsize=_FIGSIZE_IN)
        ax.hist(lat, bins=min(100, max(10, lat.size // 20)),
                color="tab:blue", alpha=0.8)
        ax.axvline(p50, color="tab:green", ls="--", label=f"p50 {p50:.3f} ms")
        ax.axvline(p99, color="tab:red", ls="--", label=f"p99 {p99:.3f} ms")
        ax.set_xlabel(f"{latency_label} [ms]")
        ax.set_ylabel("samples")
        ax.set_title(f"{latency_label} (n = {lat.size})")
        ax.grid(True, alpha=0.4)
        ax.legend(fontsize=8)
        paths.append(_save(plt, fig, out / "latency_hist.png"))
    per = np.asarray(period_ms if period_ms is not None else [], dtype=float).reshape(-1)
    if per.size > 0 and np.ptp(per) > 1e-6 * max(nominal_period_ms, 1e-9):
        fig, ax = plt.subplots(figsize=_FIGSIZE_IN)
        ax.hist(per, bins=min(100, max(10, per.size // 20)),
                color="tab:blue", alpha=0.8)
        ax.axvline(nominal_period_ms, color="black", ls="--",
                   label=f"nominal {nominal_period_ms:g} ms")
        ax.set_yscale("log")
        ax.set_xlabel("loop period: stamp[k] - stamp[k-1] [ms]")
        ax.set_ylabel("samples (log)")
        ax.set_title(f"driver loop period (n = {per.size})")
        ax.grid(True, alpha=0.4)
        ax.legend(fontsize=8)
        paths.append(_save(plt, fig, out / "period_hist.png"))
    return paths


def plot_rerun(result, out_dir, *, title: str = "") -> list:
    """A :class:`~lepex_ros.analysis.rerun.RerunResult` drawn: ``rerun_observer.png`` (F_L_hat and x_v_hat, recorded vs re-run, and their differences) or
    ``rerun_controller.png`` (u recorded vs re-run, and the difference)."""
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    run, t = result.run, result.run.t_s
    prefix = f"{title}: " if title else ""
    if result.component == "observer":
        rows = [("force_hat_N", r"$\hat F_L$ [N]"), ("spool_hat_A", r"$\hat x_v$ [A]")]
    else:
        rows = [("u_cmd_V", "command $u$ [V]")]
    fig, axes = plt.subplots(2 * len(rows), 1, figsize=(8, 2.6 * 2 * len(rows)), sharex=True, squeeze=False)
    for i, (name, label) in enumerate(rows):
        ax = axes[2 * i, 0]
        ax.plot(t, run.fields[name], color="tab:blue", lw=1.0, label="recorded")
        ax.plot(t, result.fields[name], "--", color="tab:orange", lw=1.0, label="re-run")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.4)
        ax.legend(fontsize=8, loc="upper right")
        ax = axes[2 * i + 1, 0]
        ax.plot(t, result.diff[name], color="tab:red", lw=1.0)
        ax.set_ylabel(f"difference {label.split(' [')[0]}\n[{label.split('[')[-1]}")
        ax.grid(True, alpha=0.4)
    axes[0, 0].set_title(f"{prefix}{result.component} re-run vs recorded")
    axes[-1, 0].set_xlabel("time $t$ [s]")
    fig.tight_layout()
    path = out / f"rerun_{result.component}.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return [path]
