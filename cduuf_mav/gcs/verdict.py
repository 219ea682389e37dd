"""Did a mission succeed? One rule for ``cduuf gcs``, ``cduuf up`` and the tests.

A mission succeeded when every UAV is down (the touchdown rule) on a USV that was compatible
with it when it touched down, at most one UAV per USV, within the time limit, and no two UAVs
came closer than D_min at any tick, and no UAV met the sea away from a deck; judged on the
emulators' truth (``cduuf up``), also every touchdown within :data:`TOUCHDOWN_TRUTH_MAX_M` of its
USV. A UAV lost for a while (its link silent, or out of offboard) and re-taken before it touched
down is not a failure; one not down is, reported as lost when it was still lost at the end, else
as not down (lost for a while). Anything else is a failure with a one-line reason. Pure: no I/O;
reads the trajectory and the touchdowns.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cduuf_mav.features import compatibility
from cduuf_mav.results import Trajectory

TOUCHDOWN_TRUTH_MAX_M = 0.2
"""Largest true distance (m, 3D) between a UAV and its USV's deck reference point at the moment
the ground station declared it down: half the smallest platform side of the packaged scenarios
(0.4 m), i.e. the UAV's centre over the deck. Farther, the UAV came down off the deck (on the sea)
whatever the ground station believed."""


@dataclass(frozen=True)
class Verdict:
    """``ok``: the mission succeeded; ``reasons``: why not (empty when ok), one phrase each."""

    ok: bool
    reasons: tuple[str, ...]

    @property
    def line(self) -> str:
        """One line for a person: ``mission succeeded`` or ``mission FAILED: reason; reason``."""
        return "mission succeeded" if self.ok else "mission FAILED: " + "; ".join(self.reasons)


def mission_verdict(traj: Trajectory, touchdowns: Mapping[int, tuple[int, float]], end_reason: str,
                    d_min_m: float, lost_uavs: Sequence[int] = (), min_distance_m: float | None = None,
                    distance_basis: str | None = None,
                    touchdown_truth_m: Mapping[str, float | None] | None = None,
                    touchdown_truth_max_m: float = TOUCHDOWN_TRUTH_MAX_M,
                    lost_at_end: Sequence[int] | None = None,
                    sea_contacts: Sequence[Mapping[str, Any]] = ()) -> Verdict:
    """The verdict of a run. ``touchdowns``: UAV id -> (USV id, mission time s); ``end_reason``:
    the loop's (``all down``, ``time limit``, ``stopped``); ``min_distance_m``: the smallest
    inter-UAV distance (m) if measured elsewhere (e.g. on the emulators' truth), else the
    trajectory's; ``distance_basis``: where it was measured, named in the reason
    (``two UAVs 0.912 m apart on the emulators' truth``); ``touchdown_truth_m``: per UAV id (str)
    its true distance (m) to its USV at the declared touchdown (None: the truth does not cover that
    moment), checked against ``touchdown_truth_max_m``; ``lost_uavs``: every UAV ever lost;
    ``lost_at_end``: those still lost at the last tick (None: unknown, every lost one counts);
    ``sea_contacts``: each UAV's contacts with the sea away from every deck (``{uav, t_s,
    distance_m}``, distance to the nearest deck, m, or None; cduuf_mav/altitude.py), every one a
    failure."""
    reasons: list[str] = []
    ever = set(lost_uavs) - set(touchdowns)  # lost for a while and re-taken, then down: not a failure
    lost = sorted(ever if lost_at_end is None else ever & set(lost_at_end))
    missing = [u for u in traj.uav_ids if u not in touchdowns and u not in lost]
    if missing:
        why = {"time limit": "not down within the time limit", "stopped": "not down when the run was stopped"}
        was = sorted(ever & set(missing))
        note = f" (UAV {', '.join(map(str, was))} lost for a while, then re-taken)" if was else ""
        reasons.append(f"UAV {', '.join(map(str, missing))} {why.get(end_reason, 'not down (' + end_reason + ')')}{note}")
    if lost:
        reasons.append(f"UAV {', '.join(map(str, lost))} lost (no telemetry or out of offboard) during the mission")
    usvs = [v for v, _ in touchdowns.values()]
    shared = sorted({v for v in usvs if usvs.count(v) > 1})
    if shared:
        reasons.append(f"two UAVs down on USV {', '.join(map(str, shared))}")
    if traj.uav_features is not None and traj.feature_rules is not None and traj.n_ticks:
        col = {u: k for k, u in enumerate(traj.usv_ids)}
        for u, (v, t) in sorted(touchdowns.items()):
            if v not in col or u not in traj.uav_ids:
                reasons.append(f"UAV {u} down on unknown USV {v}")
                continue
            k = min(int(np.searchsorted(traj.t_s, t, side="right")) - 1, traj.n_ticks - 1)
            m = compatibility(traj.uav_features, traj.usv_features[max(k, 0)], traj.feature_rules)
            if not m[col[v], traj.uav_ids.index(u)]:
                reasons.append(f"UAV {u} down on incompatible USV {v} at t = {t:.2f} s")
    if touchdown_truth_m is not None:
        for u, (v, t) in sorted(touchdowns.items()):
            e = touchdown_truth_m.get(str(u))
            if e is None:
                reasons.append(f"UAV {u}'s touchdown on USV {v} at t = {t:.2f} s is not covered by the emulators' truth")
            elif not e <= touchdown_truth_max_m:  # NaN fails too
                reasons.append(f"UAV {u} declared down on USV {v} at t = {t:.2f} s but {e:.2f} m from it on the "
                               f"emulators' truth (> {touchdown_truth_max_m:g} m: off the deck)")
    seen: set[int] = set()
    for c in sea_contacts:
        u = int(c["uav"])
        if u in seen:
            continue
        seen.add(u)
        n = sum(1 for x in sea_contacts if int(x["uav"]) == u)
        dist = c.get("distance_m")
        away = "" if dist is None else f", {dist:.2f} m from the nearest deck"
        reasons.append(f"UAV {u} met the sea at t = {float(c['t_s']):.2f} s{away}"
                       + (f" ({n} sea contacts)" if n > 1 else ""))
    d = min_distance_m if min_distance_m is not None else _min_distance(traj)
    if d < d_min_m:
        on = f" on {distance_basis}" if distance_basis else ""
        reasons.append(f"two UAVs {d:.3f} m apart{on} (D_min = {d_min_m:g} m)")
    return Verdict(not reasons, tuple(reasons))


def _min_distance(traj: Trajectory) -> float:
    q = np.asarray(traj.uav_position_enu_m, dtype=float)
    if q.ndim != 3 or q.shape[1] < 2 or not len(q):
        return float("inf")
    diff = q[:, :, None, :] - q[:, None, :, :]
    dist = np.sqrt((diff * diff).sum(-1))
    n = q.shape[1]
    dist[:, np.arange(n), np.arange(n)] = np.inf
    return float(np.nanmin(dist))
