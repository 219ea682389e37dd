"""``cduuf fleet``: print the live USV fleet view (and the ground station's assignment) from Zenoh."""

from __future__ import annotations

import argparse
import json
import sys
import time

from cduuf_mav.commands.skeleton import StopRequest, add_log_level, deprecated, make_parser, run_main
from cduuf_mav.fleet_view import FleetView, FleetViewSnapshot
from cduuf_mav.usv_schema import (
    DEFAULT_FLEET,
    GcsAssignment,
    SchemaError,
    check_fleet,
    decode,
    gcs_assignment_key,
    usv_state_selector,
)
from cduuf_mav.zenoh_config import ZenohConfigError, add_zenoh_arguments, open_session, options_from_args


def build_parser() -> argparse.ArgumentParser:
    p = make_parser("cduuf fleet", "Watch the USV fleet view on cduuf/<fleet>/usv/*/state.")
    p.add_argument("--fleet", default=DEFAULT_FLEET, help="fleet name (default: %(default)s)")
    p.add_argument("--period", type=float, default=1.0, metavar="S", help="print every S seconds (default: %(default)s)")
    a = p.add_argument("--usv-stale", dest="stale_after", type=float, default=1.0, metavar="S",
                       help="floor of the stale limit: a USV is stale after max(S, 5 x its arrival interval) (default: %(default)s)")
    deprecated(p, "--stale-after", a)
    p.add_argument("--features", default="size_m,energy_wh", metavar="A,B", help="feature columns (default: %(default)s)")
    p.add_argument("--age-basis", choices=("stamp", "receipt"), default="stamp", help="age from the sample's stamp or from its arrival")
    p.add_argument("--count", type=int, default=0, metavar="N", help="print N times, then exit (default: until stopped)")
    p.add_argument("--json", action="store_true", help="print one JSON object per line instead of a table")
    add_zenoh_arguments(p)
    add_log_level(p)
    return p


def format_table(s: FleetViewSnapshot, assignment: GcsAssignment | None = None) -> str:
    """A human-readable table of a fleet-view snapshot (ENU m, m/s)."""
    head = f"{'usv':>4} {'x_m':>9} {'y_m':>9} {'vx':>7} {'vy':>7} {'age_s':>7} {'state':<11} " + " ".join(
        f"{n:>10}" for n in s.feature_names
    )
    lines = [head]
    for k, uid in enumerate(s.usv_ids):
        state = "stale" if s.stale[k] else ("available" if s.available[k] else s.status[k])
        age = "-" if s.age_s[k] == float("inf") else f"{s.age_s[k]:.2f}"
        feats = " ".join(f"{v:>10.4g}" for v in s.features[k])
        lines.append(
            f"{uid:>4} {s.position_enu_m[k, 0]:>9.2f} {s.position_enu_m[k, 1]:>9.2f} {s.velocity_enu_mps[k, 0]:>7.2f} "
            f"{s.velocity_enu_mps[k, 1]:>7.2f} {age:>7} {state:<11} {feats}"
        )
    c = s.counters
    rej = {k[9:]: v for k, v in c.items() if k.startswith("rejected_") and v}
    lines.append(f"samples: {c.get('accepted', 0)} accepted, {c.get('rejected', 0)} rejected {rej or ''}".rstrip())
    if assignment is not None:
        pairs = ", ".join(f"uav{a}->{'-' if b is None else f'usv{b}'}" for a, b in sorted(assignment.assignment.items()))
        lines.append(f"gcs t={assignment.t_s:.2f} s {assignment.status} ({assignment.backend}): {pairs}")
    return "\n".join(lines)


def snapshot_json(s: FleetViewSnapshot) -> dict:
    """A JSON-ready dict of a snapshot."""
    return {
        "now_unix_s": s.now_unix_s,
        "usvs": [
            {
                "usv_id": uid,
                "available": bool(s.available[k]),
                "stale": bool(s.stale[k]),
                "age_s": None if s.age_s[k] == float("inf") else float(s.age_s[k]),
                "t_s": None if s.t_s[k] != s.t_s[k] else float(s.t_s[k]),
                "position_enu_m": s.position_enu_m[k].tolist(),
                "velocity_enu_mps": s.velocity_enu_mps[k].tolist(),
                "features": {n: (None if v != v else float(v)) for n, v in zip(s.feature_names, s.features[k])},
            }
            for k, uid in enumerate(s.usv_ids)
        ],
        "counters": s.counters,
    }


def main(argv: list[str]) -> int:
    """Entry point; returns the exit status (2 on bad options, 130 when stopped by a signal,
    0 after --count prints)."""
    return run_main("cduuf fleet", build_parser(), _main, argv)


def _main(args: argparse.Namespace, stop: StopRequest) -> int:
    try:
        check_fleet(args.fleet)
        if not args.period > 0 or not args.stale_after > 0:
            raise ValueError("--period and --usv-stale must be > 0")
        opts = options_from_args(args)
        session = open_session(opts)
    except (ValueError, ZenohConfigError) as exc:
        print(f"cduuf fleet: {exc}", file=sys.stderr)
        return 2
    names = tuple(n.strip() for n in args.features.split(",") if n.strip())
    view = FleetView(session, args.fleet, feature_names=names, stale_after_s=args.stale_after, age_basis=args.age_basis)
    latest: list[GcsAssignment] = []

    def on_assignment(sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), GcsAssignment)
            latest[:] = [msg]
        except SchemaError:
            pass

    asub = session.declare_subscriber(gcs_assignment_key(args.fleet), on_assignment)
    if not args.json:
        print(f"cduuf fleet: watching {usv_state_selector(args.fleet)} (Ctrl-C to stop)", flush=True)
    n = 0
    try:
        while not stop.wait(args.period):
            s = view.snapshot()
            if args.json:
                print(json.dumps(snapshot_json(s)), flush=True)
            else:
                print(time.strftime("%H:%M:%S ") + format_table(s, latest[0] if latest else None) + "\n", flush=True)
            n += 1
            if args.count and n >= args.count:
                break
    except KeyboardInterrupt:
        pass
    finally:
        asub.undeclare()
        view.close()
        session.close()
    return 0
