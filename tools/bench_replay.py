"""Replay throughput: ticks/s and MAVLink frames/s on a recording of the 5 x 6 fleet.

    python tools/bench_replay.py                       # record 60 s of paper-sinusoid, replay it
    python tools/bench_replay.py --recording DIR       # replay an existing recording
    python tools/bench_replay.py --keep runs/bench-rec # keep the recording it makes
    python tools/bench_replay.py --rate-hz 25          # record at the ground station's default rate

Phases, each timed: reading the MCAP into snapshots (ticks/s), reading and CRC-checking the
.tlog (frames/s), rebuilding snapshots from the .tlog through a mapping (frames/s), and the
replay through a fresh Controller as fast as possible (ticks/s, x real time, per-tick wall time
median / p95 / max). Prints figures; asserts nothing (timings on a shared machine are noisy).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchkit import spread


def _stats_ms(x: list[float]) -> str:
    s = spread(x, 1e3)
    return f"median {s['median']:.2f} ms, p95 {s['p95']:.2f} ms, max {s['max']:.2f} ms"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recording", type=Path, default=None, help="an existing recording folder to replay")
    ap.add_argument("--duration", type=float, default=60.0, help="seconds to record when making one (default 60)")
    ap.add_argument("--scenario", default="paper-sinusoid", help="scenario to record (default: the 5 x 6 fleet)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rate-hz", type=float, default=None,
                    help="control rate of the recording made (default: the scenario's dt_s, 50 Hz; the ground "
                         "station's default is 25 Hz)")
    ap.add_argument("--backend", default="gurobi", help="controller backend for the replay (default gurobi)")
    ap.add_argument("--jobs", type=int, default=2, help="also replay in this many parallel chunks (1: skip)")
    ap.add_argument("--keep", type=Path, default=None, help="where to keep the recording made")
    args = ap.parse_args(argv)

    import msgspec

    from cduuf_mav.recording.tlog import read_tlog
    from cduuf_mav.replay.engine import load_recording, recorded_config, replay_inputs, replay_parallel
    from cduuf_mav.replay.tlog_source import Mapping, MemberDecl, inputs_from_tlog

    tmp = None
    folder = args.recording
    if folder is None:
        from cduuf_mav.recording.sim_hook import record_simulation
        from cduuf_mav.scenario import load_scenario

        sc = msgspec.structs.replace(load_scenario(args.scenario), duration_s=args.duration)
        if args.keep is not None:
            folder = args.keep
        else:
            tmp = tempfile.TemporaryDirectory(prefix="bench-replay-")
            folder = Path(tmp.name) / "rec"
        print(f"recording {sc.name} ({len(sc.uavs)} UAVs x {len(sc.usvs)} USVs) for {sc.duration_s:g} s "
              f"in-process into {folder} ...", flush=True)
        t = time.perf_counter()
        cfg_rec = None
        if args.rate_hz is not None:
            from cduuf_mav.config import load_config

            cfg_rec = load_config(overrides={**sc.controller, "dt_s": 1.0 / args.rate_hz})
        res, st = record_simulation(sc, folder, config=cfg_rec, seed=args.seed)
        wall = time.perf_counter() - t
        print(f"  recorded {st['decisions']} ticks at {1.0 / res.config.dt_s:g} Hz, {st['frames_in'] + st['frames_out']} MAVLink frames, "
              f"{st['usv_samples']} USV samples in {wall:.1f} s (sim on {res.backend})")
    sizes = {p.name: p.stat().st_size for p in Path(folder).iterdir()}
    print(f"recording {folder}: " + ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in sorted(sizes.items())))

    t = time.perf_counter()
    rec = load_recording(folder, read_tlog_too=False)
    t_load = time.perf_counter() - t
    n = len(rec.inputs)
    dur = rec.inputs[-1].snapshot.t_s - rec.inputs[0].snapshot.t_s
    print(f"MCAP -> snapshots: {n} ticks in {t_load:.3f} s = {n / t_load:,.0f} ticks/s")

    t = time.perf_counter()
    tl = read_tlog(Path(folder) / "mavlink.tlog")
    t_tlog = time.perf_counter() - t
    nf = len(tl.frames)
    print(f".tlog read + CRC check: {nf} frames in {t_tlog:.3f} s = {nf / t_tlog:,.0f} frames/s ({tl.summary().split(': ', 1)[1]})")

    uav_sysids = sorted({f.header.sysid for f in tl.frames if f.header.msgid == 32})
    names = [r.name for r in rec.feature_rules]
    feats = rec.inputs[0].snapshot.uav_features
    mapping = Mapping(uav=[MemberDecl(sysid=s, features={nm: float(feats[k, c]) for c, nm in enumerate(names)})
                           for k, s in enumerate(uav_sysids)], position_source="local")
    t = time.perf_counter()
    ti = inputs_from_tlog(Path(folder) / "mavlink.tlog", mapping, tick_hz=1.0 / float(rec.manifest.config.get("dt_s", 0.02)), read=tl)
    t_map = time.perf_counter() - t
    print(f".tlog -> snapshots via mapping (decode LOCAL_POSITION_NED / GLOBAL_POSITION_INT / setpoints): "
          f"{len(ti.inputs)} ticks, {nf} frames in {t_map:.3f} s = {nf / t_map:,.0f} frames/s")

    cfg = recorded_config(rec.manifest, overrides={"backend": args.backend})
    cpu0 = time.process_time()
    rep = replay_inputs(rec.inputs, cfg, rec.feature_rules, rec.n_uav, rec.n_usv)
    cpu = time.process_time() - cpu0
    walls = [r.diagnostics.wall_time_s for r in rep.results]
    solver = [r.diagnostics.solver_time_s for r in rep.results]
    print(f"replay through Controller ({rep.backend}): {n} ticks in {rep.wall_time_s:.2f} s = "
          f"{n / rep.wall_time_s:,.1f} ticks/s = {dur / rep.wall_time_s:.1f}x real time ({dur:.1f} s recorded)")
    print(f"  per tick wall: {_stats_ms(walls)}; solver: {_stats_ms(solver)}")
    print(f"  CPU time of this process: {cpu:.2f} s = {cpu / n * 1e3:.2f} ms/tick -> {dur / cpu:.1f}x real time per "
          f"CPU second (less sensitive to other jobs on the machine than the wall-clock figure)")
    overhead = rep.wall_time_s - float(np.sum(walls))
    print(f"  replay overhead outside Controller.tick: {overhead / n * 1e3:.3f} ms/tick")
    total = t_load + t_tlog + rep.wall_time_s
    print(f"end to end (MCAP + .tlog read + replay): {total:.2f} s = {n / total:,.1f} ticks/s, {nf / total:,.0f} MAVLink "
          f"frames/s, {dur / total:.1f}x real time")
    print(f"decisions identical to the recording: {rep.identical} (assignment mismatches {rep.assignment_mismatches}, "
          f"max setpoint diff {rep.max_setpoint_diff_mps2})")
    if args.jobs > 1:
        par = replay_parallel(rec.inputs, cfg, rec.feature_rules, rec.n_uav, rec.n_usv, jobs=args.jobs)
        print(f"parallel replay, {args.jobs} worker processes ({par.warmup_ticks} warm-up ticks per chunk): {n} ticks in "
              f"{par.wall_time_s:.2f} s = {n / par.wall_time_s:,.1f} ticks/s = {dur / par.wall_time_s:.1f}x real time; "
              f"identical {par.identical}")
    import os

    print(f"(machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at the end)")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
