"""The approach seen as a pilot would, over seed sweeps of the paper scenarios: sea contacts,
time low and far from the matched boat, landing times, separation, fallbacks.

    python tools/measure_altitude.py                                # default profile, seeds 0-23
    python tools/measure_altitude.py --set corridor=false           # the profile without the corridor
    python tools/measure_altitude.py --scenario paper-sinusoid --seeds 4 --set profile=literal

Every run goes through ``cduuf_mav.sim.simulate`` (what ``cduuf sim`` runs). Figures:
``cduuf_mav/altitude.py`` (low = below 1 m above the matched deck, far = more than 2 m from
it horizontally; a sea contact = at the surface more than 1 m from every deck) and
``cduuf_mav/results.py`` (landing time: first tick from which the error stays below 0.1 m).
Prints one line per run and one summary line per scenario. Units: m, s (mission time).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cduuf_mav.altitude import AltitudeLimits, altitude_summary
from cduuf_mav.commands.common import parse_set
from cduuf_mav.config import load_config
from cduuf_mav.scenario import load_scenario
from cduuf_mav.sim import simulate


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", action="append", default=None, help="scenario (repeatable; default both paper ones)")
    ap.add_argument("--seeds", type=int, default=24, help="seeds 0..N-1 (default 24)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    overrides = parse_set(args.sets)
    for name in args.scenario or ["paper-sinusoid", "paper-circles"]:
        sc = load_scenario(name)
        cfg = load_config(overrides={**sc.controller, **overrides})
        lim = AltitudeLimits(corridor_h_safe_m=cfg.corridor_h_safe_m, corridor_h0_m=cfg.corridor_h0_m,
                             corridor_slope=cfg.corridor_slope, corridor_smooth_m=cfg.corridor_smooth_m)
        last, every, contacts, low, fallbacks, landed, dmin = [], [], 0, 0.0, 0, 0, float("inf")
        for seed in range(args.seeds):
            res = simulate(sc, cfg, seed=seed, progress=False)
            s = res.summary()
            a = altitude_summary(res.trajectory, lim)
            lt = s["landing_time_s"]
            ok = [v for v, c in zip(lt, s["final_usv_compatible"] or [True] * len(lt)) if v is not None and c]
            landed += len(ok)
            every += ok
            last.append(max(ok) if len(ok) == len(lt) else float("nan"))
            contacts += a["sea_contacts_total"]
            low += a["low_far_total_s"]
            fallbacks += s.get("fallback_ticks", 0)
            md = s["min_distance"]["distance_m"] if s.get("min_distance") else float("inf")
            dmin = min(dmin, md)
            print(f"{name} seed {seed}: landed {len(ok)}/{len(lt)} last {last[-1]:.2f} s  sea contacts "
                  f"{a['sea_contacts_total']}  low&far {a['low_far_total_s']:.2f} s  below corridor "
                  f"{max(a['below_corridor_s']):.2f} s  min dist {md:.3f} m  fallback {s.get('fallback_ticks', 0)}",
                  flush=True)
        fin = [v for v in last if v == v]
        print(f"== {name} {' '.join(args.sets) or '(defaults)'} seeds 0-{args.seeds - 1}: UAVs landed {landed}/"
              f"{args.seeds * len(sc.uavs)}; last landing min/median/max {min(fin):.2f}/{statistics.median(fin):.2f}/"
              f"{max(fin):.2f} s; mean UAV landing {statistics.mean(every):.2f} s; sea contacts {contacts}; "
              f"low&far total {low:.2f} s; min distance {dmin:.3f} m; fallback ticks {fallbacks}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
