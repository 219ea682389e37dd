"""The touchdown rule: when a UAV counts as landed on its USV. Pure; fed once per tick. The one
definition of "landed" for the in-process simulator (``cduuf sim``), the ground station
(``cduuf gcs`` / ``up``) and their summaries.

Contact: UAV i *meets its deck* (the deck of the USV j it is assigned to) at the first tick at
which it is over the deck, horizontal distance to the deck's reference point <= ``deck_radius_m``,
and no higher than ``contact_height_m`` above it (ENU z of the USV state: the deck's height, 0 m
in a calm sea). Not z = 0 anywhere on the sea: a UAV at the surface away from every deck is a sea
contact (cduuf_mav/altitude.py), a failure. At contact the relative vertical speed
v_z,i - v_z,j (m/s, negative descending onto the deck) and the deck's roll and pitch (rad, where
the USV state gives them; 0 otherwise) are recorded.

Down: once, for ``hold_s`` seconds without interruption, UAV i stayed in contact with the deck of
USV j, assigned to j, with landing error |q_i - eta_j| <= ``error_m`` (3D, m) and relative speed
|p_i - nu_j| <= ``speed_mps`` (m/s). Once down, a UAV stays down (latched) and keeps tracking its
deck until the mission ends (docs/gcs.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from cduuf_mav.fleet import FleetSnapshot


@dataclass(frozen=True)
class TouchdownRules:
    """Thresholds: landing error (m, 3D), relative speed (m/s), hold time (s), the contact height
    above the deck (m) and the deck's radius around its reference point (m)."""

    error_m: float = 0.1
    speed_mps: float = 0.25
    hold_s: float = 0.5
    contact_height_m: float = 0.02
    deck_radius_m: float = 0.2


@dataclass(frozen=True)
class Contact:
    """UAV ``uav_id`` met the deck of USV ``usv_id`` at mission time ``t_s`` (s) with relative
    vertical speed ``vz_rel_mps`` (m/s) and the deck's roll and pitch (rad) of that tick."""

    uav_id: int
    usv_id: int
    t_s: float
    vz_rel_mps: float
    deck_roll_rad: float
    deck_pitch_rad: float


@dataclass(frozen=True)
class Touchdown:
    """UAV ``uav_id`` declared down on USV ``usv_id`` at mission time ``t_s`` (s), with the
    landing error (m) and relative speed (m/s) of that tick, and the contact that began it."""

    uav_id: int
    usv_id: int
    t_s: float
    error_m: float
    speed_mps: float
    contact: Contact | None = None

    def as_dict(self) -> dict[str, float | int | None]:
        """JSON-ready: usv, t_s, error_m, speed_mps and the contact's t, vz_rel, roll, pitch."""
        c = self.contact
        return {"usv": self.usv_id, "t_s": self.t_s, "error_m": self.error_m, "speed_mps": self.speed_mps,
                "contact_t_s": None if c is None else c.t_s,
                "contact_vz_rel_mps": None if c is None else c.vz_rel_mps,
                "deck_roll_rad": None if c is None else c.deck_roll_rad,
                "deck_pitch_rad": None if c is None else c.deck_pitch_rad}


def _deck_attitude(snap: FleetSnapshot) -> np.ndarray | None:
    """(n_s, 2) the decks' (roll, pitch) rad if the snapshot carries them."""
    att = snap.usv_deck_attitude_rad
    return None if att is None else np.asarray(att, dtype=float)


@dataclass
class TouchdownDetector:
    """Feed :meth:`update` every tick; :attr:`down` holds the latched touchdowns by UAV id,
    :attr:`contacts` the contact in progress (or the one that ended in a touchdown)."""

    rules: TouchdownRules = field(default_factory=TouchdownRules)
    down: dict[int, Touchdown] = field(default_factory=dict)
    contacts: dict[int, Contact] = field(default_factory=dict)
    _since: dict[int, tuple[int, float]] = field(default_factory=dict)

    def update(self, snap: FleetSnapshot, assignment: Sequence[int | None]) -> list[Touchdown]:
        """Process one tick (the snapshot the controller saw and its assignment); returns the
        touchdowns declared at this tick."""
        col = {sid: k for k, sid in enumerate(snap.usv_ids)}
        new: list[Touchdown] = []
        r = self.rules
        att = _deck_attitude(snap)
        for i, uid in enumerate(snap.uav_ids):
            if uid in self.down:
                continue
            j = assignment[i] if i < len(assignment) else None
            if j is None or j not in col or not snap.uav_controlled[i] or not snap.usv_available[col[j]]:
                self._since.pop(uid, None)
                self.contacts.pop(uid, None)
                continue
            k = col[j]
            rel = np.asarray(snap.uav_position_enu_m[i], dtype=float) - np.asarray(snap.usv_position_enu_m[k], dtype=float)
            vel = np.asarray(snap.uav_velocity_enu_mps[i], dtype=float) - np.asarray(snap.usv_velocity_enu_mps[k], dtype=float)
            in_contact = float(np.hypot(rel[0], rel[1])) <= r.deck_radius_m and rel[2] <= r.contact_height_m
            c = self.contacts.get(uid)
            if not in_contact or (c is not None and c.usv_id != j):
                self.contacts.pop(uid, None)
                c = None
            if in_contact and c is None:
                roll, pitch = (float(att[k, 0]), float(att[k, 1])) if att is not None else (0.0, 0.0)
                c = self.contacts[uid] = Contact(uid, j, snap.t_s, float(vel[2]), roll, pitch)
            err = float(np.linalg.norm(rel))
            spd = float(np.linalg.norm(vel))
            if c is None or err > r.error_m or spd > r.speed_mps:
                self._since.pop(uid, None)
                continue
            since = self._since.get(uid)
            if since is None or since[0] != j:
                self._since[uid] = (j, snap.t_s)
                since = self._since[uid]
            if snap.t_s - since[1] >= r.hold_s:
                td = Touchdown(uid, j, snap.t_s, err, spd, c)
                self.down[uid] = td
                new.append(td)
        return new

    def all_down(self, uav_ids: Sequence[int]) -> bool:
        return all(u in self.down for u in uav_ids)


def format_touchdowns(down: dict[int, Touchdown], uav_ids: Sequence[int]) -> str:
    """One line per UAV: down on which USV at what time, and its contact (relative vertical
    speed, deck roll and pitch in degrees); or not down."""
    lines = []
    for u in uav_ids:
        td = down.get(u)
        if td is None:
            lines.append(f"  UAV{u}: NOT DOWN")
            continue
        c = td.contact
        at = "" if c is None else (f"; contact t = {c.t_s:.2f} s, relative vertical speed {c.vz_rel_mps:+.2f} m/s, deck "
                                   f"roll {np.degrees(c.deck_roll_rad):+.1f} deg pitch {np.degrees(c.deck_pitch_rad):+.1f} deg")
        lines.append(f"  UAV{u}: down on USV{td.usv_id} at t = {td.t_s:.2f} s (error {td.error_m:.3f} m){at}")
    return "\n".join(lines)
