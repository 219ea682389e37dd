"""The mission's bookkeeping over the ticks, after each tick's sends (never on the latency path):
fallback counts, lost UAVs, stale USVs, each UAV's margins per tick, the minimum inter-UAV
distance, touchdowns, the re-take of UAVs their failsafe (or a pilot) took out of offboard,
progress events, and when the mission ends. What it gathers is what the verdict and the run
folder read (:meth:`Mission.outcome`).

Times: mission time (s, the USVs' clock) for touchdowns and the end rules; the loop's
``perf_counter`` (s) for the re-take and progress intervals. Positions ENU, m.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cduuf_mav.fleet import TickResult
from cduuf_mav.gcs.fleet_io import TickInput
from cduuf_mav.gcs.outputs import RunOutcome, TickTiming
from cduuf_mav.gcs.settings import GcsSettings
from cduuf_mav.gcs.snapshot import UavInput, lost_margins_m
from cduuf_mav.gcs.touchdown import Touchdown, TouchdownDetector
from cduuf_mav.results import TrajectoryRecorder
from cduuf_mav.vehicle_link.base import VehicleLink

Emit = Callable[..., None]
"""``emit(event, **fields)``: report an event (the station's event sink)."""


def min_pair_distance(q: np.ndarray) -> float:
    """Smallest distance between two rows of ``q`` (n, 3) (m; inf for fewer than two)."""
    n = len(q)
    if n < 2:
        return math.inf
    d = q[:, None, :] - q[None, :, :]
    dist = np.sqrt((d * d).sum(-1))
    dist[np.diag_indices(n)] = np.inf
    return float(dist.min())


def lost_mask(inputs: Sequence[UavInput], ages: np.ndarray, lost_after_s: float) -> np.ndarray:
    """Per UAV: lost (link dead or newest sample older than ``lost_after_s`` s), as in snapshot.py."""
    return np.array([not u.link_alive for u in inputs], dtype=bool) | (ages > lost_after_s)


class Retaker:
    """Asks the UAVs that are heard, armed, out of offboard and not down on a deck for offboard
    again, ``interval_s`` apart (their failsafe's Hold or Land, or a pilot's mode change), and
    counts and reports (``retake`` event) those that came back."""

    def __init__(self, links: Sequence[VehicleLink], interval_s: float, emit: Emit) -> None:
        self.links = links
        self.interval_s = interval_s
        self.emit = emit
        self.retakes: dict[int, int] = {}
        """per UAV id: times it came back into offboard after being asked."""
        self._asked: dict[int, float] = {}  # UAV index -> perf_counter s of the last offboard request

    def step(self, now: float, controlled: np.ndarray, down: Mapping[int, Touchdown]) -> None:
        """One tick's re-take at loop time ``now`` (perf_counter s)."""
        asked, retakes = self._asked, self.retakes
        for i, ln in enumerate(self.links):
            uid = ln.uav_id
            if controlled[i]:
                if i in asked:  # it was out and is ours again
                    del asked[i]
                    retakes[uid] = retakes.get(uid, 0) + 1
                    self.emit("retake", uav=uid, count=retakes[uid])
                continue
            if uid in down or not ln.link_alive():
                continue
            st = ln.status()
            if not st.armed or st.offboard or now - asked.get(i, -math.inf) < self.interval_s:
                continue
            if ln.request_offboard():
                asked[i] = now

    def gone(self, i: int) -> bool:
        """UAV index ``i`` cannot be re-taken: its link is dead or it is disarmed."""
        ln = self.links[i]
        return not ln.link_alive() or not ln.status().armed


@dataclass(frozen=True, slots=True)
class TickBook:
    """One tick as the outputs report it: UAV ids not controlled (lost or out of offboard), USV
    ids not available, rejected fleet-view samples by reason."""

    lost: list[int]
    stale: list[int]
    rejected: dict[str, int]


class Mission:
    """The bookkeeping of one mission (see the module docstring). Per tick: :meth:`account`
    (before the tick is reported), then :meth:`advance` (returns the end reason, or None)."""

    def __init__(self, uav_ids: Sequence[int], links: Sequence[VehicleLink], settings: GcsSettings,
                 period_s: float, limit_s: float, emit: Emit) -> None:
        """``limit_s``: the mission's time limit (mission time, s)."""
        self.uav_ids = tuple(uav_ids)
        self.settings = settings
        self.period_s = period_s
        self.limit_s = limit_s
        self.emit = emit
        self.detector = TouchdownDetector(settings.touchdown)
        self.retaker = Retaker(links, settings.retake_interval_s, emit)
        self.fallback_counts: dict[str, int] = {}
        self.lost_ever: set[int] = set()
        self.lost_now: list[int] = []
        """UAV ids not under control at the last tick (lost, or out of offboard and not re-taken)."""
        self.min_distance_m = math.inf
        self.vehicle_rows: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []
        """per tick: mission time (s), uav_controlled (n_a,) bool, uav_margin_m (n_a,) m (the total
        the CBF used), lost margin (n_a,) m (its lost-UAV part)."""
        self._all_down_since: float | None = None
        self._next_progress = 0.0

    def account(self, tick: TickInput, result: TickResult) -> TickBook:
        """Count the tick's fallback, its lost UAVs and stale USVs, and keep its margins row."""
        d = result.diagnostics
        if d.fallback:
            self.fallback_counts[d.status] = self.fallback_counts.get(d.status, 0) + 1
        snap, fv = tick.snap, tick.fleet
        lost = [u for u, c in zip(self.uav_ids, snap.uav_controlled) if not c]
        self.lost_ever.update(lost)
        self.lost_now = lost
        stale = [j for j, a in zip(fv.usv_ids, fv.available) if not a]
        rejected = {kk[9:]: v for kk, v in fv.counters.items() if kk.startswith("rejected_") and v}
        rules = self.settings.stale
        self.vehicle_rows.append((snap.t_s, snap.uav_controlled.copy(), np.asarray(snap.uav_margin_m, dtype=float).copy(),
                                  lost_margins_m(tick.ages + tick.lead_s, lost_mask(tick.inputs, tick.ages, rules.uav_lost_after_s),
                                                 rules, self.period_s)))
        return TickBook(lost, stale, rejected)

    def advance(self, start: float, tick: TickInput, result: TickResult, book: TickBook) -> str | None:
        """Minimum distance, touchdowns, re-take, progress, and the end rules after the tick that
        started at loop time ``start`` (perf_counter s): ``all down`` (every UAV down on a deck, or
        gone for good, for ``linger_s``), ``time limit``, or None (go on)."""
        s = self.settings
        snap, t_mission, lost = tick.snap, tick.t_mission, book.lost
        detector = self.detector
        self.min_distance_m = min(self.min_distance_m, min_pair_distance(snap.uav_position_enu_m))
        for td in detector.update(snap, result.assignment):
            self.emit("touchdown", uav=td.uav_id, usv=td.usv_id, t_s=td.t_s, error_m=td.error_m, speed_mps=td.speed_mps)
        retake = s.retake_interval_s > 0
        if retake:
            self.retaker.step(start, snap.uav_controlled, detector.down)
        # done: every UAV down on a deck, or gone for good (link dead or disarmed; one that is
        # heard, armed and out of offboard is still to be re-taken, unless re-taking is off)
        done = all(u in detector.down or (u in lost and (not retake or self.retaker.gone(i)))
                   for i, u in enumerate(self.uav_ids))
        if done:
            self._all_down_since = t_mission if self._all_down_since is None else self._all_down_since
        else:
            self._all_down_since = None
        if start >= self._next_progress:
            self._next_progress = start + s.progress_period_s
            self.emit("progress", t_s=round(t_mission, 3), assignment=[None if a is None else int(a) for a in result.assignment],
                      landed=len(detector.down), min_distance_m=round(self.min_distance_m, 4), lost=lost, stale=book.stale,
                      status=result.diagnostics.status, fallbacks=int(sum(self.fallback_counts.values())))
        if self._all_down_since is not None and t_mission - self._all_down_since >= s.linger_s:
            return "all down"
        if t_mission >= self.limit_s:
            return "time limit"
        return None

    def end_fields(self, reason: str, ticks: int) -> dict[str, Any]:
        """The ``end`` event's fields."""
        down = self.detector.down
        return {"reason": reason, "landed": len(down), "ticks": ticks, "min_distance_m": self.min_distance_m,
                "touchdowns": {str(u): {"usv": t.usv_id, "t_s": t.t_s} for u, t in down.items()}}

    def outcome(self, reason: str, recorder: TrajectoryRecorder, timings: list[TickTiming],
                param_sources: dict[int, dict[str, tuple[float, str]]], stall_pumps: int, margin_scale: float,
                security: dict[int, dict[str, int]], plausibility: dict[str, Any] | None = None) -> RunOutcome:
        """The run's outcome (what the verdict, summary.json and vehicles.csv read)."""
        return RunOutcome(reason, dict(self.detector.down), recorder, timings, self.min_distance_m, param_sources,
                          self.fallback_counts, sorted(self.lost_ever), len(timings), self.vehicle_rows,
                          stall_pumps, margin_scale, dict(self.retaker.retakes), security, plausibility or {},
                          sorted(self.lost_now))
