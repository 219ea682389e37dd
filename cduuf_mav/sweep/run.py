"""One run of a sweep: fly a :class:`~cduuf_mav.sweep.grid.RunSpec` in-process
(:func:`cduuf_mav.sim.simulate`, what ``cduuf sim`` runs) and reduce it to its row of figures.

The row (JSON-ready; units in the names: s of mission time, m, ms of wall time):

- ``landed``: every UAV landed (landing error below 0.1 m from some tick to the end) on a USV
  compatible with it at the end; ``uavs_landed``: how many UAVs landed;
- ``landing_time_s``: the fleet's landing time (the last UAV's), None unless ``landed``;
- ``min_distance_m``: the smallest inter-UAV distance over the run, ``ticks_below_d_min``;
- ``switches``: ticks at which the fleet assignment changed; ``failed_usv_ticks``: ticks at
  which a UAV is still assigned a USV at or after a ``set_features`` event on that USV (the
  paper's USV-6 failure: how long the controller takes to reassign);
- ``incompatible_ticks``, ``fallback_ticks``, ``infeasible_ticks``;
- ``tick_ms_median`` / ``tick_ms_p95`` / ``tick_ms_max``: the controller tick's wall time,
  ``solver_ms_median`` / ``solver_ms_p95``: the solver's share (this machine's figures, not
  deterministic); ``min_altitude_m``; ``run_wall_s``; ``backend``; ``controller``.

Runs in a worker process (local pool or a Dask worker): no output, no files.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from cduuf_mav.sweep.grid import RunSpec

TIMING_FIELDS = ("tick_ms_median", "tick_ms_p95", "tick_ms_max", "solver_ms_median", "solver_ms_p95", "run_wall_s")
"""Row fields measured on the machine (they differ between two runs of the same key)."""


def failed_usv_ticks(spec: RunSpec, assignment: np.ndarray, t_s: np.ndarray) -> int:
    """Ticks at which some UAV is assigned a USV at or after a ``set_features`` event on it."""
    n = 0
    for ev in spec.scenario.events:
        if ev.kind == "set_features":
            n += int(np.sum(np.any(assignment[t_s >= ev.t_s - 1e-9] == ev.usv, axis=1)))
    return n


def row_from_summary(spec: RunSpec, s: dict[str, Any], failed: int, wall_s: float, controller: str) -> dict[str, Any]:
    """The sweep row of one run from its :func:`cduuf_mav.results.summarize` dict."""
    lt = s.get("landing_time_s") or []
    compat = s.get("final_usv_compatible")
    landed_each = [v is not None for v in lt]
    if compat is not None:
        landed_each = [a and bool(b) for a, b in zip(landed_each, compat)]
    landed = bool(landed_each) and all(landed_each)
    md = s.get("min_distance") or {}
    tick = s.get("solve_wall_ms") or {}
    solver = s.get("solver_ms") or {}
    alts = [v for v in (s.get("min_altitude_m") or []) if v is not None]
    return {
        "key": spec.key,
        "group": spec.group,
        "scenario": spec.scenario.name,
        "seed": spec.seed,
        "settings": {k: v for k, v in spec.settings},
        "controller": controller,
        "backend": ",".join(s.get("backend") or []),
        "landed": landed,
        "uavs_landed": int(sum(landed_each)),
        "uavs": len(lt),
        "landing_time_s": max(v for v in lt if v is not None) if landed else None,
        "min_distance_m": md.get("distance_m"),
        "ticks_below_d_min": int(s.get("ticks_below_d_min") or 0),
        "switches": int(s.get("switches") or 0),
        "failed_usv_ticks": int(failed),
        "incompatible_ticks": s.get("incompatible_assignment_ticks"),
        "fallback_ticks": int(s.get("fallback_ticks") or 0),
        "infeasible_ticks": int(s.get("infeasible_ticks") or 0),
        "tick_ms_median": tick.get("median"),
        "tick_ms_p95": tick.get("p95"),
        "tick_ms_max": tick.get("max"),
        "solver_ms_median": solver.get("median"),
        "solver_ms_p95": solver.get("p95"),
        "min_altitude_m": min(alts) if alts else None,
        "duration_s": s.get("duration_s"),
        "run_wall_s": wall_s,
    }


class RunStopped(Exception):
    """``should_stop`` turned true during a run (nothing of it is kept)."""


def run_one(spec: RunSpec, should_stop: Callable[[], bool] | None = None) -> dict[str, Any]:
    """Fly ``spec`` (no progress bar, no figures) and return its row; ``should_stop`` is polled
    every tick (RunStopped once it returns True)."""
    from cduuf_mav.config import load_config
    from cduuf_mav.sim import simulate

    def check(_snap: object, _result: object) -> None:
        if should_stop is not None and should_stop():
            raise RunStopped

    t0 = time.perf_counter()
    config = load_config(overrides=spec.overrides())
    res = simulate(spec.scenario, config, seed=spec.seed, progress=False, on_tick=check if should_stop else None)
    s = res.summary()
    tr = res.trajectory
    return row_from_summary(spec, s, failed_usv_ticks(spec, tr.assignment, tr.t_s), time.perf_counter() - t0,
                            str(getattr(config, "controller", "miqp")))
