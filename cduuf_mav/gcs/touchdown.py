"""Touchdown detection: when a UAV counts as landed on its USV. Pure; fed once per tick.

Rule: UAV i is *down* on USV j once, for ``hold_s`` seconds without interruption, it stayed
assigned to j with landing error |q_i - eta_j| <= ``error_m`` (3D, m) and relative speed
|p_i - nu_j| <= ``speed_mps`` (m/s). The deck is the sea surface z = 0 (paper), so a 3D error of
a few centimetres means the UAV sits on the deck: the emulator has reached z = 0 (its surface
touchdown) by then. Once down, a UAV stays down (latched) and keeps tracking its deck until the
mission ends; see docs/gcs.md for why.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from cduuf_mav.fleet import FleetSnapshot


@dataclass(frozen=True)
class TouchdownRules:
    """Thresholds: landing error (m, 3D), relative speed (m/s), hold time (s)."""

    error_m: float = 0.1
    speed_mps: float = 0.25
    hold_s: float = 0.5


@dataclass(frozen=True)
class Touchdown:
    """UAV ``uav_id`` declared down on USV ``usv_id`` at mission time ``t_s`` (s), with the
    landing error (m) and relative speed (m/s) of that tick."""

    uav_id: int
    usv_id: int
    t_s: float
    error_m: float
    speed_mps: float


@dataclass
class TouchdownDetector:
    """Feed :meth:`update` every tick; :attr:`down` holds the latched touchdowns by UAV id."""

    rules: TouchdownRules = field(default_factory=TouchdownRules)
    down: dict[int, Touchdown] = field(default_factory=dict)
    _since: dict[int, tuple[int, float]] = field(default_factory=dict)

    def update(self, snap: FleetSnapshot, assignment: Sequence[int | None]) -> list[Touchdown]:
        """Process one tick (the snapshot the controller saw and its assignment); returns the
        touchdowns declared at this tick."""
        col = {sid: k for k, sid in enumerate(snap.usv_ids)}
        new: list[Touchdown] = []
        r = self.rules
        for i, uid in enumerate(snap.uav_ids):
            if uid in self.down:
                continue
            j = assignment[i] if i < len(assignment) else None
            if j is None or j not in col or not snap.uav_controlled[i] or not snap.usv_available[col[j]]:
                self._since.pop(uid, None)
                continue
            k = col[j]
            err = float(np.linalg.norm(snap.uav_position_enu_m[i] - snap.usv_position_enu_m[k]))
            spd = float(np.linalg.norm(snap.uav_velocity_enu_mps[i] - snap.usv_velocity_enu_mps[k]))
            if err > r.error_m or spd > r.speed_mps:
                self._since.pop(uid, None)
                continue
            since = self._since.get(uid)
            if since is None or since[0] != j:
                self._since[uid] = (j, snap.t_s)
                since = self._since[uid]
            if snap.t_s - since[1] >= r.hold_s:
                td = Touchdown(uid, j, snap.t_s, err, spd)
                self.down[uid] = td
                new.append(td)
        return new

    def all_down(self, uav_ids: Sequence[int]) -> bool:
        return all(u in self.down for u in uav_ids)
