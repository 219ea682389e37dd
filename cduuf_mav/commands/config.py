"""``cduuf config``: print the default controller configuration as an editable TOML file, or
check one.

    cduuf config defaults [--profile literal|default] [--out FILE]
    cduuf config check FILE
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import tomli_w

from cduuf_mav.commands.skeleton import StopRequest, add_log_level, make_parser, run_main
from cduuf_mav.config import ConfigError, ControllerConfig, load_config, to_toml_dict

_COMMENTS = {
    "profile": "literal = the paper exactly as written; default = the project's refinements",
    "c_assign": "C in (17a): cost of assigning a UAV to an incompatible USV",
    "l_slack": "l in (17a): weight of the compatible CLF slacks",
    "eps": "epsilon in gamma(h) = eps h^3 of the CBF (16)",
    "kappa": "kappa in (17d): priority ratio of unmatched to matched slack",
    "delta_max": "bound on every slack (17h)",
    "d_min_m": "D_min, minimum inter-UAV distance (m) in the CBF (15)",
    "p1": "CLF matrix P = [[p1, p2], [p2^T, p3]] (12), 3x3 blocks",
    "w3_form": "W3 in (13): linear = w3_rate * V; blended = rate w3_rate near, w3_rate_far far",
    "w3_sat_v": "blended W3: V at which the rate moves from w3_rate to w3_rate_far",
    "matched_slack_cap": "hard cap on the matched slack (17d'); inf = none (literal)",
    "matched_slack_weight": "price w s^2 on the matched slack s (17d''); 0 = none (literal)",
    "scale_17d": "store (17d) divided by kappa (same feasible set, better conditioned)",
    "cbf_rhs_clip": "cap the CBF right side where it cannot bind (same feasible set)",
    "hysteresis_rel": "keep the previous assignment unless the new one is this much cheaper (relative)",
    "verify_switches": "check every assignment switch against the previous assignment's QP",
    "cbf_enabled": "include the collision-avoidance rows (17c)",
    "surface_barrier": "keep UAVs above z = surface_z_m: u_z >= xi - gamma h / (2 |v_z|), h = 2 xi (z - floor) - v_z^2",
    "surface_z_m": "floor of the surface barrier (m, ENU z; decks are at 0)",
    "surface_gamma_per_s": "linear class-K gain of the surface barrier (1/s)",
    "dt_s": "control period (s)",
    "backend": "auto (gurobi, else scip), gurobi, scip or cvxpy",
    "time_limit_s": "solver time limit per tick (s); on timeout the fallback is sent",
    "fallback": "brake: u = -clip(k v, xi) per axis; zero: u = 0",
    "brake_gain_per_s": "k of the brake fallback (1/s)",
    "fallback_assignment": "keep (report the last optimal assignment) or drop it on a fallback tick",
}


def render_defaults(cfg: ControllerConfig) -> str:
    """The configuration as TOML with a comment above each documented key."""
    d = to_toml_dict(cfg)
    lines = ["# cduuf controller configuration (all SI units). Edit, then: cduuf config check FILE", ""]
    for key, val in d.items():
        if key in _COMMENTS:
            lines.append(f"# {_COMMENTS[key]}")
        if isinstance(val, float) and math.isinf(val):
            lines.append(f"{key} = inf")
        elif isinstance(val, list) and val and isinstance(val[0], list):
            rows = ", ".join("[" + ", ".join(repr(float(x)) for x in r) + "]" for r in val)
            lines.append(f"{key} = [{rows}]")
        else:
            lines.append(tomli_w.dumps({key: val}).strip())
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    ap = make_parser("cduuf config", "Controller configuration: print defaults or check a file.")
    add_log_level(ap)
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="{defaults,check}")
    d = sub.add_parser("defaults", help="print the default configuration as TOML")
    d.add_argument("--profile", choices=["default", "literal"], default="default",
                   help="default (the project's refinements) or literal (the paper as written); default: default")
    d.add_argument("--out", type=Path, metavar="FILE", help="write to this file instead of stdout")
    c = sub.add_parser("check", help="validate a configuration file")
    c.add_argument("file", type=Path, metavar="FILE", help="the configuration TOML to check")
    return ap


def main(argv: list[str]) -> int:
    """Entry point of ``cduuf config``; 0 done, 2 a configuration that does not load."""
    return run_main("cduuf config", build_parser(), _main, argv)


def _main(args: argparse.Namespace, stop: StopRequest) -> int:
    if args.cmd == "defaults":
        text = render_defaults(load_config(overrides={"profile": args.profile}))
        if args.out:
            args.out.write_text(text)
        else:
            sys.stdout.write(text)
        return 0
    try:
        cfg = load_config(args.file)
    except ConfigError as exc:
        print(f"cduuf config: {exc}", file=sys.stderr)
        return 2
    print(f"{args.file}: ok (profile {cfg.profile}, backend {cfg.backend})")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main(sys.argv[1:]))
