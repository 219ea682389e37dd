"""The paper's scenarios in the in-process closed loop, checked against docs/paper.md's
invariants from trajectory.csv-level data (the CSV each run writes, read back), not from the
summary.

Each (scenario, seed) is flown once by a real ``cduuf sim`` process (two at a time) in a
module-scoped fixture; every assertion below reuses those runs. The CBF runs cover the seeds the
README states figures for (paper-circles 0..9, paper-sinusoid 0..23; ``tools/reproduce.py``
regenerates those figures): 35 runs, about 2 s each here.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cduuf_mav.features import compatibility
from cduuf_mav.run_folder import read_trajectory_csv
from cduuf_mav.scenario import load_scenario

pytestmark = pytest.mark.timeout(600)

SEEDS = (0, 1, 2, 3, 4)
LANDED = ("paper-circles", "paper-sinusoid")
# the README's sweeps: paper-circles seeds 0..9, paper-sinusoid 0..23 (SEEDS and these)
MORE_SEEDS = {"paper-circles": tuple(range(5, 10)), "paper-sinusoid": tuple(range(5, 24))}
PAPER_SEED = 19  # paper-sinusoid seed 19 flies the paper's assignments (README)
PAPER_SINUSOID = [((4, 2, 3, 6, 5), 0.0, 2.98), ((3, 1, 2, 4, 5), 3.0, 30.0)]  # (assignment, t from, t to) s
PAPER_CIRCLES_SEED = 5  # starts on the paper's {3,1,2,5,4}, settles on {1,2,3,5,4} (README)
NOCBF = "paper-sinusoid-nocbf"
NOCBF_SEED = 2  # a seed whose no-CBF run loses separation after the reassignment (like Fig. 7): 0.52 m at 8.28 s
# with the default profile's approach corridor (seed 20, the one before it, now keeps 1 m without the CBF)
FINAL_WINDOW_S = 2.0  # the landing error is the max over the final 2 s (NOTES: not the last tick)
LANDING_TOL_M = 0.1
FAILURE_T_S = 3.0  # USV-6's charging failure in paper-sinusoid
D_MIN_M = 1.0
RUN_TIMEOUT_S = 400.0  # one run; about 2 s here (10-30 s at older commits), bound for a loaded machine


def _cmd(name: str, seed: int, out: Path) -> list[str]:
    return [sys.executable, "-m", "cduuf_mav.cli", "sim", "--scenario", name, "--seed", str(seed),
            "--out", str(out), "--no-progress", "--no-figures"]


class _Runs(dict):
    """The runs by (scenario, seed), with a short repr (failure reports stay readable)."""

    def __repr__(self) -> str:
        return f"<{len(self)} paper-scenario runs>"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """{(scenario, seed): (Trajectory read back from the run's trajectory.csv, wall time s)}.

    Each run is a real ``cduuf sim`` process (two at a time), so the assertions read exactly
    what the command writes."""
    folder = tmp_path_factory.mktemp("paper_runs")
    jobs = list(dict.fromkeys(CASES + [(NOCBF, NOCBF_SEED)]))
    workers = max(1, min(2, os.cpu_count() or 1))
    pending = list(jobs)
    running: list[tuple[tuple[str, int], subprocess.Popen, float]] = []
    out = _Runs()
    try:
        while pending or running:
            while pending and len(running) < workers:
                name, seed = pending.pop(0)
                proc = subprocess.Popen(_cmd(name, seed, folder / f"{name}-seed{seed}"), stdout=subprocess.PIPE,
                                        stderr=subprocess.STDOUT, start_new_session=True)
                running.append(((name, seed), proc, time.monotonic()))
            key, proc, t0 = running.pop(0)
            text, _ = proc.communicate(timeout=RUN_TIMEOUT_S)
            assert proc.returncode == 0, text.decode()[-2000:]
            run_dir = folder / f"{key[0]}-seed{key[1]}"
            wall = json.loads((run_dir / "summary.json").read_text())["wall_time_s"]
            out[key] = (read_trajectory_csv(run_dir / "trajectory.csv"), wall)
    finally:
        for _, proc, _ in running:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)
    for (name, seed), (tr, wall) in sorted(out.items()):
        print(f"{name} seed {seed}: {tr.n_ticks} ticks, {wall:.1f} s wall")
    return out


CASES = sorted({(n, s) for n in LANDED for s in (*SEEDS, *MORE_SEEDS[n])} | {("paper-sinusoid", NOCBF_SEED)})
"""Every CBF run (default profile): paper-circles 0..9, paper-sinusoid 0..23."""
SINUSOID_SEEDS = tuple(s for n, s in CASES if n == "paper-sinusoid")


def _final_window_errors(tr) -> np.ndarray:
    """(n_a,) max over the final window of |q_i - eta_j| to the USV assigned at each tick."""
    win = tr.t_s >= tr.t_s[-1] - FINAL_WINDOW_S
    errs = []
    for i in range(len(tr.uav_ids)):
        js = tr.assignment[win, i]
        assert np.all(js > 0), f"UAV{tr.uav_ids[i]} unassigned in the final window"
        eta = tr.usv_position_enu_m[win][np.arange(win.sum()), js - 1]
        errs.append(np.linalg.norm(tr.uav_position_enu_m[win, i] - eta, axis=1).max())
    return np.array(errs)


def _min_pair_distance(tr) -> tuple[float, float, tuple[int, int]]:
    best = (np.inf, np.nan, (0, 0))
    for a, b in itertools.combinations(range(len(tr.uav_ids)), 2):
        d = np.linalg.norm(tr.uav_position_enu_m[:, a] - tr.uav_position_enu_m[:, b], axis=1)
        k = int(np.argmin(d))
        if d[k] < best[0]:
            best = (float(d[k]), float(tr.t_s[k]), (tr.uav_ids[a], tr.uav_ids[b]))
    return best


@pytest.mark.parametrize("name, seed", CASES)
def test_every_uav_ends_on_a_compatible_usv(runs, name, seed):
    tr, _ = runs[(name, seed)]
    sc = load_scenario(name)
    m = compatibility(sc.uav_feature_matrix(), tr.usv_features[-1], sc.feature_rules)
    final = tr.assignment[-1]
    assert np.all(final > 0), f"unassigned at the end: {final}"
    assert all(m[j - 1, i] for i, j in enumerate(final)), f"final {final.tolist()} incompatible, M =\n{m}"


@pytest.mark.parametrize("name, seed", CASES)
def test_at_most_one_uav_per_usv_at_every_tick(runs, name, seed):
    tr, _ = runs[(name, seed)]
    for k, row in enumerate(tr.assignment):
        used = row[row > 0]
        assert len(used) == len(set(used.tolist())), f"t = {tr.t_s[k]}: assignment {row.tolist()}"


@pytest.mark.parametrize("seed", SINUSOID_SEEDS)
def test_no_uav_on_usv6_after_its_failure(runs, seed):
    tr, _ = runs[("paper-sinusoid", seed)]
    after = tr.t_s >= FAILURE_T_S
    assert np.all(tr.usv_features[after, 5, 1] == 0.0)  # the event is in the data
    assert not np.any(tr.assignment[after] == 6)


@pytest.mark.parametrize("name, seed", CASES)
def test_final_window_landing_error_below_tolerance(runs, name, seed):
    tr, _ = runs[(name, seed)]
    err = _final_window_errors(tr)
    assert np.all(err < LANDING_TOL_M), f"final-window max landing errors (m): {np.round(err, 4).tolist()}"


@pytest.mark.parametrize("name, seed", CASES)
def test_no_inter_uav_distance_below_d_min(runs, name, seed):
    tr, _ = runs[(name, seed)]
    d, t, pair = _min_pair_distance(tr)
    assert d >= D_MIN_M, f"UAV {pair[0]}-{pair[1]} at {d:.3f} m, t = {t:.2f} s"


def _first_below_d_min(tr) -> tuple[float, tuple[int, int], float] | None:
    """(t, pair, distance) of the first tick at which some pair is closer than D_min, or None."""
    first = None
    for a, b in itertools.combinations(range(len(tr.uav_ids)), 2):
        dist = np.linalg.norm(tr.uav_position_enu_m[:, a] - tr.uav_position_enu_m[:, b], axis=1)
        below = np.flatnonzero(dist < D_MIN_M)
        if len(below) and (first is None or tr.t_s[below[0]] < first[0]):
            first = (float(tr.t_s[below[0]]), (tr.uav_ids[a], tr.uav_ids[b]), float(dist[below[0]]))
    return first


def test_without_the_cbf_a_pair_loses_separation_that_the_cbf_keeps(runs):
    """Paper Fig. 7: without (17c), UAV-4 and UAV-5 collide at t = 5.1 s after the USV-6
    reassignment. Of seeds 0..23 of our starts, only a few lose separation without the CBF (see
    docs/simulator.md); seed NOCBF_SEED is one where it happens after the t = 3 s reassignment.
    The same seed with the CBF keeps every pair at >= D_min."""
    off, _ = runs[(NOCBF, NOCBF_SEED)]
    on, _ = runs[("paper-sinusoid", NOCBF_SEED)]
    first = _first_below_d_min(off)
    d_off = _min_pair_distance(off)
    d_on = _min_pair_distance(on)
    print(f"nocbf seed {NOCBF_SEED}: first below D_min {first}; min {d_off}; with CBF: min {d_on}")
    assert first is not None, f"no pair below D_min without the CBF (min {d_off})"
    assert first[0] > FAILURE_T_S, first
    assert d_on[0] >= D_MIN_M, d_on


def _ticks(tr):
    assert tr.ticks is not None and len(tr.ticks) == tr.n_ticks, "ticks.csv missing or short"
    return tr.ticks


@pytest.mark.parametrize("name, seed", CASES + [(NOCBF, NOCBF_SEED)])
def test_no_fallback_tick(runs, name, seed):
    """README / docs/simulator.md: no fallback tick on the paper scenarios (default profile)."""
    tr, _ = runs[(name, seed)]
    fell = [(float(t), d.status, d.message) for t, d in zip(tr.t_s, _ticks(tr)) if d.fallback]
    assert len(fell) == 0, f"{len(fell)} fallback ticks, first {fell[:3]}"


@pytest.mark.parametrize("name, seed", CASES + [(NOCBF, NOCBF_SEED)])
def test_no_infeasible_tick(runs, name, seed):
    """Every tick of the default profile solved to optimality: no infeasible (or other) status."""
    tr, _ = runs[(name, seed)]
    statuses = [d.status for d in _ticks(tr)]
    assert statuses.count("infeasible") == 0
    assert statuses.count("optimal") == tr.n_ticks, {s: statuses.count(s) for s in set(statuses)}


def _segments(tr) -> list[tuple[tuple[int, ...], float, float]]:
    """The fleet assignment over time: (assignment, first t, last t) per constant stretch."""
    out = []
    start = 0
    for k in range(1, tr.n_ticks + 1):
        if k == tr.n_ticks or not np.array_equal(tr.assignment[k], tr.assignment[start]):
            out.append((tuple(int(v) for v in tr.assignment[start]), round(float(tr.t_s[start]), 2),
                        round(float(tr.t_s[k - 1]), 2)))
            start = k
    return out


def test_seed_19_flies_the_papers_assignments(runs):
    """README: paper-sinusoid seed 19 reproduces the paper's scenario 2 exactly: {4,2,3,6,5},
    then {3,1,2,4,5} from t = 3.00 s (one switch)."""
    tr, _ = runs[("paper-sinusoid", PAPER_SEED)]
    assert _segments(tr) == PAPER_SINUSOID


def test_circles_seed_5_starts_on_the_papers_assignment(runs):
    """README: paper-circles seed 5 starts on the paper's {3,1,2,5,4} and settles on {1,2,3,4,5}
    with the default profile's approach corridor ({1,2,3,5,4} before it; UAVs 1 and 2 have
    identical features, and USVs 4 and 5 too, which both UAVs 4 and 5 can take)."""
    segs = _segments(runs[("paper-circles", PAPER_CIRCLES_SEED)][0])
    assert segs[0][0] == (3, 1, 2, 5, 4) and segs[0][1] == 0.0
    assert segs[-1][0] == (1, 2, 3, 4, 5) and segs[-1][2] == 30.0
