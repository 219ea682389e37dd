"""Regenerate every figure the README and docs state about the paper scenarios, in one command.

    python tools/reproduce.py                  # the README's sweeps, all CPUs, writes docs/reproduce.md
    python tools/reproduce.py --seeds 50       # seeds 0..49 in every sweep
    python tools/reproduce.py --workers 1 --out /tmp/rep.md

Runs (through ``cduuf_mav.sim.simulate``, the function ``cduuf sim`` calls; no figures drawn):

- the seed sweeps: paper-circles (default profile, seeds 0..9), paper-sinusoid (default, 0..23),
  paper-sinusoid-nocbf (default, 0..23), paper-circles and paper-sinusoid (literal, 0..4);
  ``--seeds N`` makes every sweep seeds 0..N-1;
- always also: paper-sinusoid and paper-sinusoid-nocbf seeds 0, 19 and 20 and paper-circles
  seed 5 (the seeds the docs name), with and without the CBF.

Writes a Markdown file (``--out``, default docs/reproduce.md) and prints the same: the commit it
ran at, date, machine, command; per scenario x profile the landed count, landing times, minimum
inter-UAV distance, final-window error, switches, lowest altitude, infeasible and fallback
ticks; the no-CBF separation losses; the paper's assignments (sinusoid seed 19, circles seed 5);
the literal profile's plateau; per seed, the rows of docs/simulator.md's tables. Then checks the invariants the README and docs claim (every UAV
landed on a compatible USV, no pair below D_min with the CBF, no infeasible or fallback tick in
the default profile, seed 19's assignments, ...) and exits 1 naming each that fails.

Units: metres (ENU, z up), seconds (mission time; wall times are this machine's).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import datetime as dt
import multiprocessing as mp
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
D_MIN_M = 1.0  # the paper's D_min (m); also read from each run's configuration
LANDING_TOL_M = 0.1  # landed: error below this (m) from some tick to the end (results.summarize)
SURFACE_FLOOR_M = -0.05  # README: the default profile's surface barrier keeps UAVs above this z (m)
PLATEAU_WINDOW_S = (23.0, 25.0)  # docs/paper.md's plateau: the final 2 s of a 25 s run (s)
PLATEAU_RANGE_M = (0.5, 1.2)  # tests/test_controller.py::test_literal_profile_shows_the_papers_plateau (m)
PAPER_SINUSOID = ((4, 2, 3, 6, 5), (3, 1, 2, 4, 5))  # the paper's scenario-2 assignments, switch at 3 s
PAPER_SINUSOID_SWITCH_S = 3.0
PAPER_CIRCLES_FIRST = (3, 1, 2, 5, 4)  # the paper's scenario-1 assignment
PAPER_CIRCLES_SEED = 5  # docs: seed 5 starts on the paper's {3,1,2,5,4} and settles on {1,2,3,5,4}
PAPER_SEED = 19  # docs: paper-sinusoid seed 19 reproduces the paper's assignments
FIG7_SEED = 19  # docs: the no-CBF analogue of Fig. 7 (separation lost after the reassignment; the paper's seed)
NAMED_SINUSOID_SEEDS = tuple(dict.fromkeys((0, PAPER_SEED, FIG7_SEED)))


@dataclass(frozen=True)
class Sweep:
    """One scenario x profile flown over seeds 0..n_seeds-1 (README's count by default)."""

    scenario: str
    profile: str
    n_seeds: int

    @property
    def label(self) -> str:
        return f"{self.scenario}, {self.profile}"


SWEEPS = (
    Sweep("paper-circles", "default", 10),
    Sweep("paper-sinusoid", "default", 24),
    Sweep("paper-sinusoid-nocbf", "default", 24),
    Sweep("paper-circles", "literal", 5),
    Sweep("paper-sinusoid", "literal", 5),
)

Job = tuple[str, str, int]  # (scenario, profile, seed)


# ---- one run (in a worker process) ---------------------------------------------------------------
def run_one(job: Job) -> dict[str, Any]:
    """Fly one (scenario, profile, seed) through ``simulate`` and return its summary (the content
    of ``cduuf sim``'s summary.json) plus a few trajectory-level figures: ``failed_usv_ticks``
    (ticks at which a UAV is assigned a USV at or after a ``set_features`` event on it),
    ``window_max_error_m`` (per UAV, max landing error over PLATEAU_WINDOW_S, m),
    ``error_at_window_end_m`` (per UAV, the landing error at its end, m) and ``run_wall_s``."""
    import numpy as np

    from cduuf_mav.config import load_config
    from cduuf_mav.scenario import load_scenario
    from cduuf_mav.sim import simulate

    name, profile, seed = job
    sc = load_scenario(name)
    cfg = load_config(overrides={**sc.controller, "profile": profile})
    t0 = time.perf_counter()
    res = simulate(sc, cfg, seed=seed, progress=False)
    s = res.summary()
    tr = res.trajectory
    failed = 0
    for ev in sc.events:
        if ev.kind == "set_features":
            failed += int(np.sum(np.any(tr.assignment[tr.t_s >= ev.t_s - 1e-9] == ev.usv, axis=1)))
    err = tr.landing_errors_m()
    lo, hi = PLATEAU_WINDOW_S
    win = (tr.t_s >= lo - 1e-9) & (tr.t_s <= hi + 1e-9)
    s["failed_usv_ticks"] = failed
    s["window_max_error_m"] = [float(np.nanmax(err[win, i])) if win.any() else None for i in range(err.shape[1])]
    k_hi = int(np.argmin(np.abs(tr.t_s - hi)))
    s["error_at_window_end_m"] = [None if not np.isfinite(v) else float(v) for v in err[k_hi]]
    s["run_wall_s"] = time.perf_counter() - t0
    s.pop("switches_per_uav", None)
    return s


# ---- helpers ------------------------------------------------------------------------------------
def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=30,
                              check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def commit_label() -> str:
    """Short HEAD, plus "+dirty" and the files when tracked files that decide the figures
    (cduuf_mav/, tools/reproduce.py, pyproject.toml) differ from it (Markdown)."""
    head = _git("rev-parse", "--short", "HEAD") or "unknown"
    dirty = _git("diff", "--name-only", "HEAD", "--", "cduuf_mav", "tools/reproduce.py", "pyproject.toml")
    if not dirty:
        return f"`{head}`"
    files = sorted(dirty.splitlines())
    shown = ", ".join(files[:4]) + (f" and {len(files) - 4} more" if len(files) > 4 else "")
    return f"`{head}+dirty` (uncommitted changes to {len(files)} file(s): {shown})"


def _a(x: Any) -> str:
    """An assignment as the docs write it: {4,2,3,6,5}."""
    return "{" + ",".join("-" if v is None else str(v) for v in x) + "}"


def _seeds(seeds: list[int], count: bool = True) -> str:
    """Seeds as a range ("0-23 (24)"), or a list when they are not consecutive."""
    s = sorted(seeds)
    n = f" ({len(s)})" if count and len(s) > 1 else ""
    if s and s == list(range(s[0], s[-1] + 1)):
        return (f"{s[0]}-{s[-1]}" if len(s) > 1 else str(s[0])) + n
    return ",".join(map(str, s)) + n


def _last_landing(s: dict[str, Any]) -> float | None:
    lt = s["landing_time_s"]
    return None if any(v is None for v in lt) else max(lt)


def _fw_max(s: dict[str, Any]) -> float:
    return max(float("inf") if v is None else v for v in s["final_window_max_error_m"])


def _all_landed(s: dict[str, Any]) -> bool:
    """Every UAV landed (error < 0.1 m to the end) on a compatible USV."""
    return _last_landing(s) is not None and bool(s["final_usv_compatible"]) and all(s["final_usv_compatible"])


def _lowest_z(s: dict[str, Any]) -> float:
    """The lowest UAV altitude of a run (ENU z, m)."""
    return min(v for v in s["min_altitude_m"] if v is not None)


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _segments(s: dict[str, Any], most: int = 6) -> str:
    segs = s["assignment_segments"]
    parts = [f"{_a(g['assignment'])} {g['t_start_s']:.2f}-{g['t_end_s']:.2f} s" for g in segs[:most]]
    if len(segs) > most:
        parts.append(f"... ({len(segs) - most} more)")
    return "; ".join(parts)


def _md(s: dict[str, Any]) -> str:
    m = s["min_distance"]
    return f"{m['distance_m']:.3f} (UAV {m['pair'][0]}-{m['pair'][1]}, t = {m['t_s']:.2f})"


# ---- report ---------------------------------------------------------------------------------------
def sweep_rows(sweeps: list[tuple[Sweep, list[int]]], runs: dict[Job, dict[str, Any]]) -> list[list[str]]:
    """One row per scenario x profile (see the header in :func:`report`)."""
    rows = []
    for sw, seeds in sweeps:
        rs = [runs[(sw.scenario, sw.profile, k)] for k in seeds]
        landed = sum(_all_landed(s) for s in rs)
        uavs_landed = sum(v is not None for s in rs for v in s["landing_time_s"])
        uavs = sum(len(s["landing_time_s"]) for s in rs)
        lasts = [x for s in rs if (x := _last_landing(s)) is not None]
        land = (f"{min(lasts):.2f} / {statistics.median(lasts):.2f} / {max(lasts):.2f}" if lasts else "-")
        fw = [_fw_max(s) for s in rs]
        k_min = min(range(len(rs)), key=lambda k: rs[k]["min_distance"]["distance_m"])
        below = [seeds[k] for k, s in enumerate(rs) if s["first_below_d_min"] is not None]
        sw_n = [s["switches"] for s in rs]
        zs = [_lowest_z(s) for s in rs]
        k_z = min(range(len(rs)), key=lambda k: zs[k])
        rows.append([
            sw.scenario, sw.profile, _seeds(seeds), f"{landed}/{len(rs)}", f"{uavs_landed}/{uavs}", land,
            f"{min(fw):.4f} - {max(fw):.4f}", f"{_md(rs[k_min])}, seed {seeds[k_min]}",
            f"{len(below)}" + (f" ({','.join(map(str, below))})" if below else ""),
            f"{min(sw_n)} - {max(sw_n)} ({statistics.median(sw_n):g})", f"{zs[k_z]:.3f}, seed {seeds[k_z]}",
            str(sum(s["infeasible_ticks"] for s in rs)), str(sum(s["fallback_ticks"] for s in rs)),
        ])
    return rows


SWEEP_HEADER = [
    "scenario", "profile", "seeds", "runs: all UAVs landed on compatible USVs", "UAVs landed",
    "last landing (s) min / median / max", "final-window max error (m) min - max",
    "min inter-UAV distance (m)", "runs below D_min (seeds)", "switches per run (median)",
    "lowest UAV z (m)", "infeasible ticks", "fallback ticks",
]


def report(sweeps: list[tuple[Sweep, list[int]]], runs: dict[Job, dict[str, Any]], checks: list[tuple[str, bool, str]],
           meta: dict[str, str]) -> str:
    """The Markdown text of docs/reproduce.md."""
    L: list[str] = [
        "# Paper scenarios: the figures, regenerated",
        "",
        "Written by `tools/reproduce.py`; do not edit by hand, rerun it. Every run goes through",
        "`cduuf_mav.sim.simulate` (what `cduuf sim --scenario NAME --seed S [--set profile=literal]`",
        "runs), 30 s per run at dt 0.02 s; summary figures as `cduuf sim` prints them",
        "(`cduuf_mav/results.py`, `summarize`).",
        "",
        f"- commit: {meta['commit']}",
        f"- date: {meta['date']}",
        f"- machine: {meta['machine']}",
        f"- command: `{meta['command']}`",
        f"- runs: {meta['runs']}",
        "",
        "## Seed sweeps",
        "",
        "Landed: the landing error (3D distance to the assigned USV) stays below 0.1 m from some tick",
        "to the end; last landing: the latest such tick over the five UAVs of a run. Final-window",
        "error: max over the last 2 s and the UAVs of a run. Distances over every pair and tick.",
        "",
    ]
    L += _md_table(SWEEP_HEADER, sweep_rows(sweeps, runs))

    # no-CBF separation losses
    nocbf = [(sw, seeds) for sw, seeds in sweeps if sw.scenario == "paper-sinusoid-nocbf" and sw.profile == "default"]
    L += ["", "## Without the CBF (`paper-sinusoid-nocbf`) against with it (`paper-sinusoid`)", ""]
    for sw, seeds in nocbf:
        lost = [k for k in seeds if runs[(sw.scenario, "default", k)]["first_below_d_min"] is not None]
        L.append(f"Separation lost (a pair below D_min = {D_MIN_M:g} m) on {len(lost)} of {len(seeds)} seeds"
                 f" ({_seeds(seeds, count=False)}): {lost}. Rows: those seeds and the seeds the docs name.")
        L.append("")
        rows = []
        for k in sorted(set(lost) | set(NAMED_SINUSOID_SEEDS)):
            off = runs[("paper-sinusoid-nocbf", "default", k)]
            on = runs[("paper-sinusoid", "default", k)]
            fb = off["first_below_d_min"]
            rows.append([
                str(k),
                "-" if fb is None else f"t = {fb['t_s']:.2f}, UAV {fb['pair'][0]}-{fb['pair'][1]}",
                _md(off), str(off["ticks_below_d_min"]), _md(on), str(on["switches"]),
            ])
        L += _md_table(["seed", "without CBF: first below D_min (s)", "without CBF: min distance (m)",
                        "ticks below D_min", "with CBF: min distance (m)", "with CBF: switches"], rows)

    # the paper's assignments
    L += ["", "## The paper's assignments", "",
          f"The paper: scenario 2 {_a(PAPER_SINUSOID[0])}, then {_a(PAPER_SINUSOID[1])} from t = 3 s;"
          f" scenario 1 {_a(PAPER_CIRCLES_FIRST)}.", ""]
    rows = []
    for name, k in (("paper-sinusoid", PAPER_SEED), ("paper-sinusoid-nocbf", PAPER_SEED), ("paper-sinusoid", 0),
                    ("paper-circles", PAPER_CIRCLES_SEED)):
        s = runs[(name, "default", k)]
        rows.append([name, str(k), _segments(s), str(s["switches"]), _md(s)])
    L += _md_table(["scenario (default profile)", "seed", "assignment (UAV 1..5 -> USV) over mission time",
                    "switches", "min distance (m)"], rows)

    # literal plateau
    lo, hi = PLATEAU_WINDOW_S
    L += ["", "## The literal profile's plateau (`paper-sinusoid`, `--set profile=literal`)", "",
          "Trailing UAV: the one with the largest final-window error. Its error swings with the USV's",
          f"sinusoid (docs/paper.md, *The literal model's plateau*): the envelope is measured at t = {hi:g} s and",
          f"as the max over t = {lo:g}-{hi:g} s (the final window of a 25 s run, which tests/test_controller.py checks).",
          ""]
    rows = []
    for sw, seeds in sweeps:
        if sw.scenario != "paper-sinusoid" or sw.profile != "literal":
            continue
        for k in seeds:
            s = runs[(sw.scenario, sw.profile, k)]
            fw = s["final_window_max_error_m"]
            i = max(range(len(fw)), key=lambda j: -1 if fw[j] is None else fw[j])
            others = [v for j, v in enumerate(fw) if j != i and v is not None]
            rows.append([
                str(k), f"UAV {s['uav_ids'][i]}", f"{fw[i]:.3f}", f"{s['error_at_window_end_m'][i]:.3f}",
                f"{s['window_max_error_m'][i]:.3f}",
                f"{min(others):.3f} - {max(others):.3f}" if others else "-", _segments(s, 2),
                str(s["switches"]), f"{s['min_distance']['distance_m']:.3f}", f"{_lowest_z(s):.2f}",
                str(s["fallback_ticks"]),
            ])
    L += _md_table(["seed", "trailing UAV", "its final-window (28-30 s) max error (m)",
                    f"its error at t = {hi:g} s (m)", f"its max error over {lo:g}-{hi:g} s (m)", "the other UAVs' final-window error (m)",
                    "assignment", "switches", "min distance (m)", "lowest UAV z (m)", "fallback ticks"], rows)

    # per seed (docs/simulator.md's tables)
    L += ["", "## Per seed", "",
          "Each row is what `cduuf sim --scenario NAME --seed S [--set profile=literal]` prints and stores in",
          "summary.json. Run wall: this machine, with the other runs beside it.", ""]
    for sw, seeds in sweeps:
        L += [f"`{sw.scenario}`, {sw.profile} profile:", ""]
        rows = []
        for k in seeds:
            s = runs[(sw.scenario, sw.profile, k)]
            segs = s["assignment_segments"]
            fb = s["first_below_d_min"]
            m = s["min_distance"]
            last = _last_landing(s)
            rows.append([
                str(k), f"{_a(segs[0]['assignment'])} -> {_a(s['final_assignment'])}", str(s["switches"]),
                f"{_fw_max(s):.4f}", "-" if last is None else f"{last:.2f}",
                f"{m['distance_m']:.3f}, {m['pair'][0]}-{m['pair'][1]}, {m['t_s']:.2f}",
                "-" if fb is None else f"{fb['t_s']:.2f} s, UAV {fb['pair'][0]}-{fb['pair'][1]}",
                f"{_lowest_z(s):.2f}", f"{s['infeasible_ticks']} / {s['fallback_ticks']}", f"{s['run_wall_s']:.1f}",
            ])
        L += _md_table(["seed", "first -> final assignment", "switches", "max final-window error (m)",
                        "last landing (s)", "min distance (m), pair, t (s)", "first < D_min", "lowest z (m)",
                        "infeasible / fallback ticks", "run wall (s)"], rows)
        L.append("")

    # checks
    failed = [c for c in checks if not c[1]]
    L += ["", f"## Checks: {len(checks) - len(failed)} of {len(checks)} hold", "",
          "Invariants the README and docs claim, checked on every run above:", ""]
    L += [f"- {'ok' if ok else '**FAILS**'}: {name}" + ("" if ok else f" ({why})") for name, ok, why in checks]
    return "\n".join(L) + "\n"


# ---- checks -------------------------------------------------------------------------------------
def run_checks(sweeps: list[tuple[Sweep, list[int]]], runs: dict[Job, dict[str, Any]]) -> list[tuple[str, bool, str]]:
    """(statement, holds, why not) for each invariant the README / docs claim."""
    out: list[tuple[str, bool, str]] = []

    def check(name: str, bad: list[str]) -> None:
        out.append((name, not bad, "; ".join(bad[:8]) + (f"; ... ({len(bad)} in all)" if len(bad) > 8 else "")))

    for sw, seeds in sweeps:
        rs = {k: runs[(sw.scenario, sw.profile, k)] for k in seeds}
        tag = f"{sw.scenario} ({sw.profile}, seeds {_seeds(seeds, count=False)})"
        if sw.profile == "default":
            check(f"{tag}: every UAV landed (< {LANDING_TOL_M} m to the end) on a compatible USV",
                  [f"seed {k}: landing {s['landing_time_s']}, compatible {s['final_usv_compatible']}"
                   for k, s in rs.items() if not _all_landed(s)])
            check(f"{tag}: no infeasible tick",
                  [f"seed {k}: {s['infeasible_ticks']}" for k, s in rs.items() if s["infeasible_ticks"]])
            check(f"{tag}: no fallback tick",
                  [f"seed {k}: {s['fallback_ticks']}" for k, s in rs.items() if s["fallback_ticks"]])
            check(f"{tag}: at most one UAV per USV and no incompatible assignment at any tick",
                  [f"seed {k}: max {s['max_uavs_per_usv']} per USV, {s['incompatible_assignment_ticks']} incompatible ticks"
                   for k, s in rs.items() if not s["one_uav_per_usv"] or s["incompatible_assignment_ticks"]])
            check(f"{tag}: lowest UAV altitude >= {SURFACE_FLOOR_M} m (the surface barrier)",
                  [f"seed {k}: {_lowest_z(s):.4f} m" for k, s in rs.items() if _lowest_z(s) < SURFACE_FLOOR_M])
            if sw.scenario != "paper-circles":
                check(f"{tag}: nobody on USV 6 from its failure at t = 3 s",
                      [f"seed {k}: {s['failed_usv_ticks']} ticks" for k, s in rs.items() if s["failed_usv_ticks"]])
            if sw.scenario != "paper-sinusoid-nocbf":
                check(f"{tag}: with the CBF no pair below D_min",
                      [f"seed {k}: first at t = {fb['t_s']:.2f} s, UAV {fb['pair'][0]}-{fb['pair'][1]}; min {_md(s)}"
                       for k, s in rs.items() if (fb := s["first_below_d_min"]) is not None])
        else:
            if sw.scenario == "paper-sinusoid":
                bad = []
                for k, s in rs.items():
                    w = s["window_max_error_m"]
                    i = max(range(len(w)), key=lambda j: -1 if w[j] is None else w[j])
                    if s["uav_ids"][i] != 5 or not PLATEAU_RANGE_M[0] < w[i] < PLATEAU_RANGE_M[1]:
                        bad.append(f"seed {k}: trailing UAV {s['uav_ids'][i]} at {w[i]:.3f} m")
                lo, hi = PLATEAU_WINDOW_S
                check(f"{tag}: the plateau: UAV 5 trails, its max error over {lo:g}-{hi:g} s in "
                      f"({PLATEAU_RANGE_M[0]}, {PLATEAU_RANGE_M[1]}) m", bad)
            check(f"{tag}: no fallback tick (docs/controller.md's table)",
                  [f"seed {k}: {s['fallback_ticks']}" for k, s in rs.items() if s["fallback_ticks"]])

    s19 = runs[("paper-sinusoid", "default", PAPER_SEED)]
    segs = s19["assignment_segments"]
    got = [(tuple(g["assignment"]), g["t_start_s"]) for g in segs]
    want_ok = (len(got) == 2 and got[0][0] == PAPER_SINUSOID[0] and got[1][0] == PAPER_SINUSOID[1]
               and abs(got[1][1] - PAPER_SINUSOID_SWITCH_S) < 1e-6)
    check(f"paper-sinusoid seed {PAPER_SEED}: exactly the paper's {_a(PAPER_SINUSOID[0])}, then "
          f"{_a(PAPER_SINUSOID[1])} from t = 3.00 s", [] if want_ok else [_segments(s19)])
    s5 = runs[("paper-circles", "default", PAPER_CIRCLES_SEED)]
    first = tuple(s5["assignment_segments"][0]["assignment"])
    check(f"paper-circles seed {PAPER_CIRCLES_SEED}: starts on the paper's {_a(PAPER_CIRCLES_FIRST)}",
          [] if first == PAPER_CIRCLES_FIRST else [_segments(s5)])
    off = runs[("paper-sinusoid-nocbf", "default", FIG7_SEED)]
    on = runs[("paper-sinusoid", "default", FIG7_SEED)]
    fb = off["first_below_d_min"]
    check(f"paper-sinusoid-nocbf seed {FIG7_SEED} (Fig. 7): a pair below D_min after the t = 3 s reassignment,"
          " kept >= D_min by the CBF",
          ([] if fb is not None and fb["t_s"] > PAPER_SINUSOID_SWITCH_S else [f"without: first below {fb}"])
          + ([] if on["first_below_d_min"] is None else [f"with the CBF: {_md(on)}"]))
    return out


# ---- main ---------------------------------------------------------------------------------------
def plan(n_seeds: int | None) -> tuple[list[tuple[Sweep, list[int]]], list[Job]]:
    """The sweeps with their seeds (``n_seeds`` overrides each sweep's count) and every job
    needed, each once."""
    sweeps = [(sw, list(range(n_seeds if n_seeds is not None else sw.n_seeds))) for sw in SWEEPS]
    jobs: list[Job] = [(sw.scenario, sw.profile, k) for sw, seeds in sweeps for k in seeds]
    jobs += [(n, "default", k) for n in ("paper-sinusoid", "paper-sinusoid-nocbf") for k in NAMED_SINUSOID_SEEDS]
    jobs.append(("paper-circles", "default", PAPER_CIRCLES_SEED))
    jobs = list(dict.fromkeys(jobs))
    jobs.sort(key=lambda j: j[1] != "literal")  # the slowest runs first, so the workers end together
    return sweeps, jobs


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=None, metavar="N",
                    help="seeds 0..N-1 in every sweep (default: the README's: circles 10, sinusoid and "
                         "nocbf 24, literal 5)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                    help=f"worker processes (default os.cpu_count() = {os.cpu_count()})")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "reproduce.md", metavar="FILE",
                    help="Markdown file to write (default docs/reproduce.md)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.seeds is not None and args.seeds < 1:
        ap.error("--seeds must be >= 1")
    if args.workers < 1:
        ap.error("--workers must be >= 1")

    from tqdm import tqdm

    sweeps, jobs = plan(args.seeds)
    # one solver / BLAS thread per worker (cfg.threads is 1; keep numpy's pools from oversubscribing)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    runs: dict[Job, dict[str, Any]] = {}
    errors: list[str] = []
    t0 = time.perf_counter()
    with cf.ProcessPoolExecutor(max_workers=args.workers, mp_context=mp.get_context("spawn")) as pool:
        futs = {pool.submit(run_one, j): j for j in jobs}
        bar = tqdm(cf.as_completed(futs), total=len(futs), desc="paper runs", unit="run", file=sys.stderr,
                   disable=args.no_progress)
        for f in bar:
            j = futs[f]
            try:
                runs[j] = f.result()
            except Exception as exc:  # noqa: BLE001 - report which run broke, keep the others
                errors.append(f"{j}: {type(exc).__name__}: {exc}")
    wall = time.perf_counter() - t0
    if errors:
        print("runs that raised:\n  " + "\n  ".join(errors), file=sys.stderr)
        return 1

    backends = sorted({b for s in runs.values() for b in (s.get("backend") or [])})
    import importlib.metadata as md

    try:
        gv = md.version("gurobipy")
    except md.PackageNotFoundError:
        gv = "absent"
    meta = {
        "commit": commit_label(),
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": f"{os.cpu_count()} CPUs ({platform.machine()}, {platform.system()}), Python "
                   f"{platform.python_version()}, gurobipy {gv}; backend {', '.join(backends)}",
        "command": "python tools/reproduce.py" + (" " + shlex.join(argv) if argv else ""),
        "runs": f"{len(jobs)} of 30 s each, {args.workers} worker processes, {wall:.0f} s wall "
                f"({sum(s['run_wall_s'] for s in runs.values()):.0f} s summed over runs)",
    }
    checks = run_checks(sweeps, runs)
    text = report(sweeps, runs, checks, meta)
    print(text, end="")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out}", file=sys.stderr)
    failed = [name for name, ok, _ in checks if not ok]
    if failed:
        print(f"{len(failed)} invariant(s) fail:\n  " + "\n  ".join(failed), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
