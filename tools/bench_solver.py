"""Per-tick wall time of the control tick on each MIQP backend (a benchmark, not a test).

Records the fleet snapshots of one closed-loop run of a paper scenario (5 UAVs x 6 USVs by
default; gurobi in the loop), then replays the same snapshots through a fresh Controller on each
backend and prints, per backend: tick wall time (median, p95, max), the solver's own reported
runtime, and the share of the tick spent outside the solver (problem set-up, model update,
switch checks' overhead, Python). SCIP and cvxpy are slower, so they replay every k-th snapshot
(``--max-ticks``).

    python tools/bench_solver.py [--scenario paper-sinusoid] [--seed 0] [--profile default]
                                 [--backends gurobi,scip,cvxpy] [--max-ticks 1501,40,150] [--time-limit 30]
                                 [--no-certify] [--mip-start]
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import msgspec
import numpy as np

from benchkit import spread
from cduuf_mav.config import ControllerConfig, load_config
from cduuf_mav.controller import Controller
from cduuf_mav.fleet import FleetSnapshot
from cduuf_mav.scenario import Scenario, load_scenario
from cduuf_mav.sim import simulate


def record(scenario: str, seed: int, profile: str, duration: float | None) -> tuple[list[FleetSnapshot], Scenario, ControllerConfig]:
    """Fly the scenario once (``sim.simulate``, gurobi) and return every tick's snapshot."""
    sc = load_scenario(scenario)
    if duration is not None:
        sc = msgspec.structs.replace(sc, duration_s=duration)
    cfg = load_config(overrides={**sc.controller, "profile": profile, "backend": "gurobi"})
    snaps: list[FleetSnapshot] = []
    simulate(sc, cfg, seed=seed, progress=False, on_tick=lambda snap, result: snaps.append(snap))
    return snaps, sc, cfg


def bench(backend: str, snaps: list[FleetSnapshot], sc, cfg, max_ticks: int, mip_start: bool = False,
          time_limit: float | None = None, certify: bool = True) -> dict:
    """Replay ``snaps`` (every k-th, at most ``max_ticks``) through a Controller on ``backend``."""
    over = {**{k: getattr(cfg, k) for k in cfg.__struct_fields__}, "backend": backend, "certify_assignment": certify}
    if time_limit is not None:
        over["time_limit_s"] = time_limit
    cfg_b = load_config(overrides=over)
    ctl = Controller(cfg_b, sc.feature_rules, snaps[0].n_uav, snaps[0].n_usv)
    stride = max(1, int(np.ceil(len(snaps) / max_ticks)))
    chosen = snaps[::stride][:max_ticks]
    solver_backend: Any = getattr(ctl._backend, "backend", ctl._backend)  # the backend under the strategy
    if hasattr(solver_backend, "mip_start"):
        solver_backend.mip_start = mip_start
    ctl.tick(chosen[0])  # the first tick builds the model: reported apart
    build = []
    t0 = time.perf_counter()
    ctl2 = Controller(cfg_b, sc.feature_rules, snaps[0].n_uav, snaps[0].n_usv)
    ctl2.tick(chosen[0])
    build.append(time.perf_counter() - t0)
    wall, solver, setup = [], [], []
    statuses: dict[str, int] = {}
    for snap in chosen[1:]:
        t1 = time.perf_counter()
        ctl.problem(snap)
        setup.append(time.perf_counter() - t1)
        r = ctl.tick(snap)
        wall.append(r.diagnostics.wall_time_s)
        solver.append(r.diagnostics.solver_time_s)
        statuses[r.diagnostics.status] = statuses.get(r.diagnostics.status, 0) + 1
    w, s = np.array(wall) * 1e3, np.array(solver) * 1e3
    ns = w - s  # everything but the solver's own runtime (set-up, model update, check, Python)
    sw, ss, sns = spread(w), spread(s), spread(ns)
    return dict(backend=ctl.backend_name, ticks=len(wall), stride=stride, first_tick_ms=build[0] * 1e3,
                median=sw["median"], p95=sw["p95"], max=sw["max"], solver_median=ss["median"],
                solver_p95=ss["p95"], outside_share=1.0 - s.sum() / w.sum(),
                setup_median=spread(setup, 1e3)["median"], ns_median=sns["median"], ns_p95=sns["p95"],
                ns_max=sns["max"], statuses=statuses, switches=ctl.counters.get("switches", 0),
                switch_checks=ctl.counters.get("switch_checks", 0), paths=dict(getattr(ctl._backend, "counts", {})))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-sinusoid")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile", default="default", choices=["default", "literal"])
    ap.add_argument("--duration", type=float, default=None, help="override the scenario's duration_s")
    ap.add_argument("--backends", default="gurobi,scip,cvxpy")
    ap.add_argument("--max-ticks", default="1501,40,150", help="per backend, same order as --backends")
    ap.add_argument("--mip-start", action="store_true", help="gurobi: MIP start from the previous tick (off by default)")
    ap.add_argument("--no-certify", action="store_true",
                    help="gurobi: branch and bound every tick (no certified shortcut; certify_assignment = false)")
    ap.add_argument("--time-limit", type=float, default=None,
                    help="override time_limit_s for the replay (SCIP needs more than the default 0.5 s)")
    args = ap.parse_args(argv)
    backends = args.backends.split(",")
    limits = [int(x) for x in args.max_ticks.split(",")]
    limits += [limits[-1]] * (len(backends) - len(limits))
    snaps, sc, cfg = record(args.scenario, args.seed, args.profile, args.duration)
    print(f"{args.scenario} seed {args.seed} profile {args.profile}: {snaps[0].n_uav} UAVs x {snaps[0].n_usv} USVs, "
          f"{len(snaps)} recorded ticks (dt {cfg.dt_s} s)")
    print(f"{'backend':8} {'ticks':>5} {'first':>8} {'median':>8} {'p95':>8} {'max':>8} {'solver med':>10} "
          f"{'solver p95':>10} {'outside':>8} {'setup':>6} {'non-solver med/p95/max':>22}  (ms; outside = share of "
          f"tick wall time not in the solver; non-solver = tick wall time minus the solver's runtime)")
    for b, lim in zip(backends, limits):
        r = bench(b, snaps, sc, cfg, lim, mip_start=args.mip_start, time_limit=args.time_limit, certify=not args.no_certify)
        print(f"{r['backend']:8} {r['ticks']:5d} {r['first_tick_ms']:8.1f} {r['median']:8.2f} {r['p95']:8.2f} "
              f"{r['max']:8.1f} {r['solver_median']:10.2f} {r['solver_p95']:10.2f} {r['outside_share']:8.1%} "
              f"{r['setup_median']:6.2f} {r['ns_median']:6.2f} /{r['ns_p95']:6.2f} /{r['ns_max']:6.1f}  every {r['stride']}th tick; {r['statuses']}; switches {r['switches']}, "
              f"switch checks {r['switch_checks']}" + (f"; paths {r['paths']}" if r['paths'] else ""))
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
