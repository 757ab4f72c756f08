"""What a stall of the valve commands costs in force error: the driver's reaction policies compared.

``python -m lepex_ros.app.bench.stall [--config FILE] [--scenario paper] [--at 1.6667] [--json PATH]``

The offline loop of ``lepex sim`` (``core.closed_loop.ClosedLoop``, no ROS), in which the commands
of ``n`` consecutive samples starting at ``at_s`` do not reach the driver; the driver applies its
reaction (``core.watchdog.StallPolicy``, or 0 V after a timeout as before issue 11) and the
controller's later commands arrive again. Reported: max |F_L - r| from the stall to 0.3 s after
it. ``at_s`` 1.6667 s is a zero crossing of the paper's 200 sin(3 pi t) N (r' largest): the worst
place for a held voltage.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ...core.closed_loop import ClosedLoop
from ...core.params import Config, load_config
from ...core.scenarios import get_scenario
from ...core.watchdog import StallPolicy

STALLS = (1, 5, 10, 20, 33, 50, 100)


def stall_error_N(cfg: Config, scenario: str, at_s: float, n_stall: int, policy: StallPolicy | None,
                  after_s: float = 0.3) -> tuple[float, np.ndarray]:
    """Max |true F_L - r| (N) from the stall's first sample to ``after_s`` after it, and the applied voltages.

    ``policy`` None: the voltage is simply held through the stall.
    """
    sc = get_scenario(scenario)
    T = cfg.loop.sample_period_s
    k0 = int(round(at_s / T))
    n = k0 + n_stall + int(round(after_s / T)) + 1
    cl = ClosedLoop(cfg, sc, "adaptive")
    held = cl.driver.u_now_V
    err, applied = np.zeros(n), np.zeros(n)
    if policy is not None:
        policy.reset()
    for k in range(n):
        tick = cl.step()
        err[k] = tick.measurement.true_force_N - tick.reference[0]
        u = tick.command_V
        if k0 <= k < k0 + n_stall:                       # the command answering sample k is missing
            age_ns = (k - k0 + 1) * int(round(T * 1e9))   # since the last fresh command
            u = held if policy is None else policy.voltage(age_ns, held)
        elif policy is not None:
            policy.fresh()
        applied[k] = held = u
        cl.advance(u)                                    # what reaches the driver, not what was computed
    return float(np.max(np.abs(err[k0:]))), applied


def compare(cfg: Config, scenario: str = "paper", at_s: float = 1.6667, stalls=STALLS,
            hold_s: float | None = None, ramp_s: float | None = None) -> list[dict]:
    """One row per stall length: hold for ever, 0 V after 5 ms (the old watchdog), hold + ramp (default)."""
    kw = {} if hold_s is None else {"hold_s": hold_s}
    if ramp_s is not None:
        kw["ramp_s"] = ramp_s
    rows = []
    for n in stalls:
        rows.append({
            "stall_samples": n,
            "hold_N": stall_error_N(cfg, scenario, at_s, n, None)[0],
            "zero_after_5ms_N": stall_error_N(cfg, scenario, at_s, n, StallPolicy(0.005, 0.0))[0],
            "hold_then_ramp_N": stall_error_N(cfg, scenario, at_s, n, StallPolicy(**kw))[0],
        })
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lepex_ros.app.bench.stall", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", type=Path, default=Path("config/paper_rig.yaml"))
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--at", type=float, default=1.6667, help="stall start, s")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    rows = compare(load_config(a.config), a.scenario, a.at)
    print("| stall (samples) | hold N | 0 V after 5 ms N | hold 20 ms + ramp 30 ms N |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['stall_samples']} | {r['hold_N']:.2f} | {r['zero_after_5ms_N']:.2f} | {r['hold_then_ramp_N']:.2f} |")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
