"""Tick time against fleet size, old default against the ``exact`` backend (a benchmark, not a test).

Generated fleets of N UAVs and N + 1 USVs (N = 5, 7, 10, 15, 20, 50, 100 by default): USVs on
sinusoid lanes 8 m apart (amplitude 10 m, 0.25 rad/s, 1 m/s, the paper's sinusoid), mixed
features (the paper's three UAV types and three USV types, in turn, so that Assumption 1 holds
before and after the failure), the last USV's charging failing at 3 s, short missions. Per
fleet: one closed-loop ``cduuf_mav.sim.simulate`` run on ``exact`` with the tick deadline
(``tick_deadline_s``), its snapshots recorded; then the same snapshots (every k-th, at most
``--old-ticks``, slow) replayed through a fresh Controller on the old default (``backend =
auto``, no tick deadline) and on ``exact``, so that the ratio new / old is on the same states in
the same run. Printed per fleet and method: tick median / p95 / max (ms), ticks over the 40 ms
period, ticks stopped at the deadline, statuses.

    python tools/bench_scale.py [--fleets 5,7,10,15,20,50,100] [--mission 4] [--deadline 0.035]
                                [--old-ticks 40,40,20,6,4,2,0] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from benchkit import spread
from cduuf_mav.config import load_config
from cduuf_mav.controller import Controller
from cduuf_mav.fleet import FleetSnapshot, TickResult
from cduuf_mav.paths import UsvPath
from cduuf_mav.scenario import Event, FeatureDecl, Scenario, UavDecl, UavStart, UsvDecl
from cduuf_mav.sim import simulate

UAV_TYPES = ((0.85, 175.0), (0.55, 100.0), (0.3, 70.0))  # (size m, energy Wh), the paper's Fig. 2
USV_TYPES = ((1.0, 200.0), (0.6, 180.0), (0.4, 85.0))
PERIOD_S = 0.04
LANE_M = 8.0


def fleet(n: int, mission_s: float) -> Scenario:
    """N UAVs, N + 1 USVs on lanes 8 m apart; the last USV's energy falls to 0 at 3 s."""
    m = n + 1
    usvs = [UsvDecl(path=_sinusoid((j - (m - 1) / 2.0) * LANE_M),
                    features={"size_m": USV_TYPES[j % 3][0], "energy_wh": USV_TYPES[j % 3][1]}) for j in range(m)]
    uavs = [UavDecl(features={"size_m": UAV_TYPES[i % 3][0], "energy_wh": UAV_TYPES[i % 3][1]}) for i in range(n)]
    half = m * LANE_M / 2.0
    return Scenario(name=f"lanes-{n}x{m}", duration_s=mission_s,
                    features=[FeatureDecl("size_m"), FeatureDecl("energy_wh")],
                    uav_start=UavStart(x_m=(-10.0, 10.0), y_m=(-half, half), z_m=(25.0, 30.0)),
                    uavs=uavs, usvs=usvs,
                    events=[Event(t_s=3.0, usv=m, kind="set_features", features={"energy_wh": 0.0})])


def _sinusoid(offset: float) -> UsvPath:
    import msgspec

    return msgspec.convert({"kind": "sinusoid", "offset_m": offset, "amplitude_m": 10.0, "omega_radps": 0.25,
                            "speed_mps": 1.0}, UsvPath)


def replay(sc: Scenario, cfg_over: dict, snaps: list[FleetSnapshot]) -> dict:
    cfg = load_config(overrides=cfg_over)
    ctl = Controller(cfg, sc.feature_rules, len(sc.uavs), len(sc.usvs))
    wall: list[float] = []
    cpu: list[float] = []
    statuses: dict[str, int] = {}
    for snap in snaps:
        c0 = time.thread_time()
        r = ctl.tick(snap)
        cpu.append(time.thread_time() - c0)
        wall.append(r.diagnostics.wall_time_s)
        statuses[r.diagnostics.status] = statuses.get(r.diagnostics.status, 0) + 1
    return dict(wall=np.array(wall), cpu=np.array(cpu), statuses=statuses, deadline=ctl.counters.get("deadline", 0),
                backend=ctl.backend_name)


def line(label: str, wall: np.ndarray, deadline: int, statuses: dict, cpu: np.ndarray | None = None) -> str:
    s = spread(wall, 1e3)
    over = int(np.sum(wall > PERIOD_S))
    c = "" if cpu is None else f"  CPU median/p95/max {spread(cpu, 1e3)['median']:.2f}/{spread(cpu, 1e3)['p95']:.2f}/" \
        f"{spread(cpu, 1e3)['max']:.1f}"
    return (f"  {label:34} {wall.size:5d} {s['median']:9.2f} {s['p95']:9.2f} {s['max']:9.1f} {over:6d} {deadline:6d}  "
            f"{statuses}{c}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fleets", default="5,7,10,15,20,50,100")
    ap.add_argument("--mission", type=float, default=4.0, help="mission length, s (the failure is at 3 s)")
    ap.add_argument("--deadline", type=float, default=0.035, help="exact's tick_deadline_s, s")
    ap.add_argument("--old-ticks", default="40,40,20,6,4,2,0", help="per fleet: snapshots replayed on the old default")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    sizes = [int(x) for x in args.fleets.split(",")]
    olds = [int(x) for x in args.old_ticks.split(",")]
    olds += [olds[-1]] * (len(sizes) - len(olds))
    print(f"generated fleets, lanes {LANE_M} m apart, last USV fails at 3 s, {args.mission} s missions, "
          f"exact's tick deadline {args.deadline * 1e3:.0f} ms, period {PERIOD_S * 1e3:.0f} ms")
    print(f"  {'method':34} {'ticks':>5} {'median':>9} {'p95':>9} {'max':>9} {'>40ms':>6} {'at dl':>6}  statuses (ms)")
    for n, n_old in zip(sizes, olds):
        sc = fleet(n, args.mission)
        new_over = {"backend": "exact", "tick_deadline_s": args.deadline}
        snaps: list[FleetSnapshot] = []

        def keep(snap: FleetSnapshot, result: TickResult, into: list[FleetSnapshot] = snaps) -> None:
            into.append(snap)

        t0 = time.perf_counter()
        res = simulate(sc, load_config(overrides=new_over), seed=args.seed, progress=False, on_tick=keep)
        ticks = res.trajectory.ticks or []
        wall = np.array([d.wall_time_s for d in ticks])
        statuses: dict[str, int] = {}
        for d in ticks:
            statuses[d.status] = statuses.get(d.status, 0) + 1
        summ = res.summary()
        md = summ.get("min_distance") or {}
        print(f"{n}x{n + 1}: closed loop on exact, {len(snaps)} ticks, {time.perf_counter() - t0:.1f} s wall; "
              f"min inter-UAV distance {md.get('distance_m', float('nan')):.3f} m")
        print(line("exact + deadline, closed loop", wall, int(ticks[-1].counters.get("deadline", 0)) if ticks else 0,
                   statuses))
        stride = max(1, int(np.ceil(len(snaps) / n_old))) if n_old else 0
        chosen = snaps[1::stride][:n_old] if n_old else []
        if chosen:
            old = replay(sc, {}, chosen)
            new = replay(sc, new_over, chosen)
            new_nodl = replay(sc, {"backend": "exact"}, chosen)
            print(line(f"old default ({old['backend']}), replay", old["wall"], old["deadline"], old["statuses"], old["cpu"]))
            print(line("exact + deadline, same replay", new["wall"], new["deadline"], new["statuses"], new["cpu"]))
            print(line("exact, no deadline, same replay", new_nodl["wall"], new_nodl["deadline"], new_nodl["statuses"],
                       new_nodl["cpu"]))
            print(f"  ratio new/old on the same {len(chosen)} snapshots (exact without deadline / old default): "
                  f"wall median {np.median(new_nodl['wall']) / np.median(old['wall']):.3g}, max "
                  f"{np.max(new_nodl['wall']) / np.max(old['wall']):.3g}; CPU median "
                  f"{np.median(new_nodl['cpu']) / np.median(old['cpu']):.3g}, max "
                  f"{np.max(new_nodl['cpu']) / np.max(old['cpu']):.3g}")
        else:
            new = replay(sc, new_over, snaps[1:])
            print(line("exact + deadline, replay of all", new["wall"], new["deadline"], new["statuses"], new["cpu"]))
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
