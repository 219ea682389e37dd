"""Wall time of the safety QP fallback (cduuf_mav/miqp/safety_qp.py) on 5-UAV x 6-USV ticks
(a benchmark, not a test). Two sets of snapshots:

- ``paper``: every tick of one closed-loop paper-sinusoid run (gurobi in the loop), u_ref = brake;
- ``packed``: random 5-UAV fleets packed in a cube of ``--box`` m with speeds up to ``--speed``
  m/s (many binding or unmeetable CBF rows), u_ref = brake.

Prints per path (u_ref already safe / hard QP / relaxed QP / None = solver error): count, and
median, p95, max of the wall time and of this thread's CPU time (ms; CPU time is the cost
without the shared machine's scheduling delays).

    python tools/bench_safety_qp.py [--seed 0] [--packed 2000] [--box 6] [--speed 5]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from benchkit import spread
from cduuf_mav.config import load_config
from cduuf_mav.controller import Controller
from cduuf_mav.fleet import FleetSnapshot
from cduuf_mav.miqp.safety_qp import cbf_violation, safety_command
from cduuf_mav.scenario import load_scenario
from cduuf_mav.sim import simulate


def paper_snapshots(seed: int) -> tuple[list[FleetSnapshot], Controller]:
    """Every tick's snapshot of one closed-loop paper-sinusoid run (``sim.simulate``, gurobi), and
    a Controller of the same configuration for building their problems."""
    sc = load_scenario("paper-sinusoid")
    cfg = load_config(overrides={**sc.controller, "backend": "gurobi"})
    snaps: list[FleetSnapshot] = []
    simulate(sc, cfg, seed=seed, progress=False, on_tick=lambda snap, result: snaps.append(snap))
    return snaps, Controller(cfg, sc.feature_rules, len(sc.uavs), len(sc.usvs))


def packed_snapshots(base: FleetSnapshot, n: int, box: float, speed: float, seed: int) -> list[FleetSnapshot]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = rng.uniform(0.0, box, (base.n_uav, 3)) + np.array([0.0, 0.0, 10.0])
        p = rng.uniform(-speed, speed, (base.n_uav, 3))
        out.append(FleetSnapshot(**{**base.__dict__, "uav_position_enu_m": q, "uav_velocity_enu_mps": p}))
    return out


def bench(snaps: list[FleetSnapshot], ctl: Controller) -> dict[str, list[tuple[float, float]]]:
    """Per path, (wall ms, CPU ms of this thread) of each call."""
    paths: dict[str, list[tuple[float, float]]] = {"u_ref safe": [], "hard QP": [], "relaxed QP": [], "None": []}
    k = ctl.config.brake_gain_per_s
    for snap in snaps:
        prob = ctl.problem(snap)
        xi = np.asarray(snap.uav_accel_limit_mps2)[:, None]
        u_ref = -np.clip(k * snap.uav_velocity_enu_mps, -xi, xi)
        lb, ub = prob.u_bounds()
        safe = cbf_violation(prob, np.clip(u_ref, lb, ub)) == 0.0
        t0, c0 = time.perf_counter(), time.thread_time()
        u = safety_command(prob, u_ref)
        dt = ((time.perf_counter() - t0) * 1e3, (time.thread_time() - c0) * 1e3)
        if u is None:
            paths["None"].append(dt)
        elif safe:
            paths["u_ref safe"].append(dt)
        else:
            paths["hard QP" if cbf_violation(prob, u) <= 1e-6 else "relaxed QP"].append(dt)
    return paths


def report(name: str, paths: dict[str, list[tuple[float, float]]]) -> None:
    for path, t in paths.items():
        if t:
            w, c = np.array(t).T
            sw, sc = spread(w), spread(c)
            print(f"{name:7s} {path:11s} n={len(w):5d}  wall median {sw['median']:.3f} p95 {sw['p95']:.3f} "
                  f"max {sw['max']:.3f} ms | CPU median {sc['median']:.3f} p95 {sc['p95']:.3f} "
                  f"max {sc['max']:.3f} ms")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_safety_qp")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--packed", type=int, default=2000)
    ap.add_argument("--box", type=float, default=6.0)
    ap.add_argument("--speed", type=float, default=5.0)
    a = ap.parse_args(argv)
    snaps, ctl = paper_snapshots(a.seed)
    report("paper", bench(snaps, ctl))
    report("packed", bench(packed_snapshots(snaps[0], a.packed, a.box, a.speed, a.seed), ctl))
    return 0


if __name__ == "__main__":
    sys.exit(main())
