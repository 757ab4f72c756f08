"""``lepex``: the project's command line (``lepex sim`` now; run, replay, analyze, bench follow)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import math

import yaml

from .core.params import ParameterError, SCHEMA, load_config, validate_value, yaml_load
from .core.references import ReferenceSpecError, parse_reference_spec
from .core.scenarios import SCENARIOS, get_scenario

CONTROLLERS = ("adaptive", "pid", "literal")
SUMMARY_KEYS = ("max_abs_error_N", "rms_error_N", "max_abs_error_all_N", "peak_abs_u_V", "observer_rms_error_FL_N",
                "observer_rms_error_xv_A", "compute_fraction_of_budget", "wall_s", "real_time_factor")


def _parse_set(items: list[str]) -> dict:
    """``group.key=value`` overrides; values are parsed as YAML scalars (``true``, ``1.5e9``)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in SCHEMA:
            raise ParameterError("--set", key, item, "KEY=VALUE with KEY a schema key (e.g. controller.K2=24)",
                                 "unknown key" if sep else "malformed override")
        try:
            out[key] = validate_value(key, yaml_load(value), source="--set")
        except yaml.YAMLError:
            raise ParameterError("--set", key, value, SCHEMA[key].allowed(), "not a YAML scalar") from None
    return out


def _summary(m: dict) -> str:
    rows = [f"  {k:<28} {m[k]:.6g}" if isinstance(m.get(k), float) else f"  {k:<28} {m.get(k)}" for k in SUMMARY_KEYS]
    return "\n".join([f"lepex sim: scenario={m['scenario']} controller={m['controller']} duration={m['duration_s']:g} s"] + rows)


def cmd_sim(args: argparse.Namespace) -> int:
    from .core.sim import run_closed_loop

    cfg = load_config(args.config, overrides=_parse_set(args.set))
    scenario = get_scenario(args.scenario)
    reference = parse_reference_spec(args.reference) if args.reference else None
    result = run_closed_loop(cfg, scenario, args.controller, duration_s=args.duration, reference=reference)
    m = result.metrics
    m["config"] = str(args.config)
    m["reference"] = args.reference or "scenario default"
    print(_summary(m))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(m, indent=2, sort_keys=True) + "\n")
        print(f"  metrics written to {args.json}")
    if args.plot:
        from .plots import plot_paper_figures

        tr = result.trace
        paths = plot_paper_figures(args.plot, tr["t_s"], tr["force_N"], tr["ref_N"], tr["u_V"], est_FL_N=tr["force_hat_N"],
                                   title=f"{scenario.name} / {args.controller}", eval_start_s=m["eval_start_s"],
                                   u_limit_V=cfg.plant.valve_voltage_limit_V)
        print(f"  figures: {', '.join(str(p) for p in paths)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lepex", description="lepex_ros: hydraulic ankle force control (Song et al.)")
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("sim", help="run the closed loop offline (no ROS)")
    sim.add_argument("--config", required=True, type=Path, help="rig YAML, e.g. config/paper_rig.yaml")
    sim.add_argument("--scenario", required=True, choices=sorted(SCENARIOS), help="scenario name")
    sim.add_argument("--controller", default="adaptive", choices=CONTROLLERS,
                     help="adaptive (sampled-data design, default), pid (baseline) or literal (paper's law as printed)")
    sim.add_argument("--duration", type=float, default=None, help="seconds (default: the scenario's)")
    sim.add_argument("--json", type=Path, help="write the metrics JSON here")
    sim.add_argument("--plot", type=Path, help="write figures like the paper's Figs. 4-7 into this folder")
    sim.add_argument("--reference", help="override the reference: KIND:key=value,... e.g. sine:amplitude_N=200,frequency_hz=1.5")
    sim.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override one parameter (repeatable)")
    sim.set_defaults(func=cmd_sim)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "duration", None) is not None and not (math.isfinite(args.duration) and args.duration > 0):
        print(f"lepex: error: --duration: got {args.duration}; allowed: finite number > 0 s", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except (ParameterError, ReferenceSpecError, ValueError) as exc:
        print(f"lepex: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
