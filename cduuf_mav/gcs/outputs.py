"""What a ground-station run hands out: its :class:`RunOutcome` (and per-tick :class:`TickTiming`),
and the run folder's ground-station files beside what :mod:`cduuf_mav.results` writes:
``vehicles.csv`` (:func:`write_vehicles_csv`) and summary.json's ``gcs`` block
(:func:`summary_extras`).
"""

from __future__ import annotations

import csv
import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cduuf_mav.gcs.settings import GcsSettings
from cduuf_mav.gcs.touchdown import Touchdown
from cduuf_mav.results import TrajectoryRecorder


@dataclass
class TickTiming:
    """perf_counter stamps (s) of one tick, for the benchmark: scheduled start, actual start,
    arrival of the newest UAV sample used, snapshot built, controller returned, last send."""

    scheduled: float
    start: float
    newest_arrival: float
    built: float
    solved: float
    sent: float
    solver_s: float
    cpu_s: float = 0.0
    """CPU time of the loop thread from tick start to the last send (s): wall time minus this
    is time the thread waited (for the GIL, or descheduled by the OS)."""
    prewarm_s: float = 0.0
    """Duration of the prewarm before this tick (s; 0: none ran)."""


@dataclass
class RunOutcome:
    """What a run did: why it ended, the touchdowns, the trajectory recorder, the timings."""

    reason: str
    touchdowns: dict[int, Touchdown]
    recorder: TrajectoryRecorder
    timings: list[TickTiming]
    min_distance_m: float
    param_sources: dict[int, dict[str, tuple[float, str]]]
    fallback_counts: dict[str, int]
    lost_uavs: list[int]
    ticks: int
    vehicle_rows: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    """per tick: mission time (s), uav_controlled (n_a,) bool, uav_margin_m (n_a,) m (the total the
    CBF used), lost margin (n_a,) m (its lost-UAV part: the widened separation itself)."""
    stall_pumps: int = 0
    """pymavlink: times the link hub's thread had to pump because a tick stalled the loop."""
    sampling_margin_scale: float = 0.0
    """the configuration's ``sampling_margin_scale`` the run used."""
    retakes: dict[int, int] = field(default_factory=dict)
    """per UAV id: times it came back into offboard after the ground station asked (re-taken)."""
    security: dict[int, dict[str, int]] = field(default_factory=dict)
    """per UAV id: frames its link refused (binding, signature; ``security_counters``) and
    accepted signed, up to the end of the mission (landing commands included)."""
    plausibility: dict[str, Any] = field(default_factory=dict)
    """the inputs refused as implausible (cduuf_mav.plausibility): ``usv`` the fleet view's
    ``rejected_<reason>`` counts, ``usv_conflicts`` {usv id: episodes}, ``uav`` {uav id: counts}."""
    lost_at_end: list[int] | None = None
    """UAV ids not under control at the last tick (``lost_uavs`` is every UAV ever lost); None: unknown."""


def write_vehicles_csv(path: Path, uav_ids: Sequence[int],
                       rows: Sequence[tuple[float, np.ndarray, np.ndarray, np.ndarray]]) -> Path:
    """``vehicles.csv``: per tick (rows as in trajectory.csv), mission time ``t`` (s) and per UAV
    ``uav<i>_controlled`` (0/1), ``uav<i>_margin_m`` (the separation margin the CBF used, m:
    lost-UAV margin + sampling margin) and ``uav<i>_lost_margin_m`` (its lost-UAV part, m)."""
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t"] + [f"uav{i}_{c}" for i in uav_ids for c in ("controlled", "margin_m", "lost_margin_m")])
        for t, ctl, m, lm in rows:
            w.writerow([repr(float(t))] + [v for c, x, y in zip(ctl, m, lm) for v in (int(bool(c)), repr(float(x)), repr(float(y)))])
    return Path(path)


def summary_extras(outcome: RunOutcome, settings: GcsSettings, uav_ids: Sequence[int]) -> dict[str, Any]:
    """The ground-station facts added to summary.json beside :func:`cduuf_mav.results.summarize`."""
    tds = outcome.touchdowns
    return {
        "gcs": {
            "link": settings.link,
            "rate_hz": settings.rate_hz,
            "end_reason": outcome.reason,
            "ticks": outcome.ticks,
            "touchdowns": {str(u): tds[u].as_dict() for u in sorted(tds)},
            "landed": len(tds),
            "all_landed": all(u in tds for u in uav_ids),
            "lost_uavs": outcome.lost_uavs,
            "lost_at_end_uavs": outcome.lost_at_end,
            "retakes": {str(u): n for u, n in sorted(outcome.retakes.items())},
            "fallback_counts": outcome.fallback_counts,
            "param_sources": {str(u): {k: [v, w] for k, (v, w) in d.items()} for u, d in outcome.param_sources.items()},
            "usv_rule": {"stale_floor_s": settings.usv_stale_s, "stale_k": settings.usv_stale_k,
                         "accel_max_mps2": settings.usv_accel_max_mps2, "error_bound_m": settings.usv_error_bound_m},
            "lost_margin_rule": {"speed_mps": settings.stale.lost_margin_speed_mps,
                                 "accel_mps2": settings.stale.lost_margin_accel_mps2,
                                 "cap_m": settings.stale.lost_margin_cap_m},
            "sampling_margin_rule": ("scale * 0.5 * sqrt(3) * xi * (H + a)^2, H = the longest a setpoint stays in force (the keep-alive "
                                     "silence, 3 T, with the keep-alive; T without), a = sample age + lead clipped to [0, 0.12 s]"),
            "sampling_margin_scale": outcome.sampling_margin_scale,
            "max_margin_m": {str(u): float(max((r[2][k] for r in outcome.vehicle_rows), default=0.0))
                             for k, u in enumerate(uav_ids)},
            "max_lost_margin_m": {str(u): float(max((r[3][k] for r in outcome.vehicle_rows), default=0.0))
                                  for k, u in enumerate(uav_ids)},
            "stall_pumps": outcome.stall_pumps,
            "signing": None if settings.signing_key is None else {"key_id": settings.signing_key.key_id},
            "security": {str(u): c for u, c in sorted(outcome.security.items())},
            "plausibility": outcome.plausibility,
            "touchdown_rules": dataclasses.asdict(settings.touchdown),
        }
    }
