"""What happened to altitude in a run: the approach seen as a pilot would (pure, from a
:class:`~cduuf_mav.results.Trajectory`).

Per UAV, against the USV assigned at each tick (its *matched* boat, ENU):

- ``low_far_s``: time (s) spent lower than ``low_m`` above the matched deck while more than
  ``far_m`` horizontally from it (issue 16's "skimming the sea": 1 m and 2 m by default);
- ``below_corridor_s``: time (s) below the approach corridor
  z_deck + min(h_safe, h_0 + k d) (:func:`corridor_floor_m`, the controller's parameters),
  less ``corridor_tol_m``;
- ``sea_contacts``: how many times the UAV came down to the sea surface (height above the mean
  surface <= ``contact_m`` after a tick above it) while more than ``deck_radius_m``
  horizontally from every deck: a contact with the sea, not a landing; ``first_sea_contact`` its first (t, UAV, distance to the
  matched deck).

Heights are measured from the recorded USV z (the deck: 0 m in a calm sea) for the matched boat,
and from z = 0 (the mean sea surface) for the sea. Ticks are weighted by their step (the next
tick's time minus this one's).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from cduuf_mav.results import Trajectory


@dataclass(frozen=True)
class AltitudeLimits:
    """Thresholds of the altitude figures (m). The corridor's are the controller's
    (``corridor_h_safe_m``, ``corridor_h0_m``, ``corridor_slope``)."""

    low_m: float = 1.0
    far_m: float = 2.0
    contact_m: float = 0.02
    deck_radius_m: float = 1.0
    corridor_h_safe_m: float = 5.0
    corridor_h0_m: float = -0.25
    corridor_slope: float = 1.0
    corridor_smooth_m: float = 0.5
    corridor_tol_m: float = 0.05


def altitude_limits(config: Any) -> AltitudeLimits:
    """The thresholds with the corridor of a :class:`~cduuf_mav.config.ControllerConfig`."""
    return AltitudeLimits(corridor_h_safe_m=config.corridor_h_safe_m, corridor_h0_m=config.corridor_h0_m,
                          corridor_slope=config.corridor_slope, corridor_smooth_m=config.corridor_smooth_m)


def corridor_floor_m(d_m: np.ndarray | float, h_safe_m: float, h0_m: float, slope: float,
                     smooth_m: float) -> np.ndarray:
    """Height (m) above the deck below which the corridor forbids a UAV at horizontal distance
    ``d_m`` (m) from its deck: min(h_safe, h0 + k (sqrt(d^2 + c^2) - c)), a cone of slope k with
    its apex rounded over c = ``smooth_m`` (so that the floor has a rate everywhere)."""
    d = np.asarray(d_m, dtype=float)
    return np.minimum(h_safe_m, h0_m + slope * (np.sqrt(d * d + smooth_m * smooth_m) - smooth_m))


def matched_deck(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """(T, n_a) horizontal distance (m) to the matched deck and height (m) above it; NaN where
    a UAV has no assignment."""
    col = {sid: k for k, sid in enumerate(traj.usv_ids)}
    T, n_a = traj.assignment.shape
    d = np.full((T, n_a), np.nan)
    h = np.full((T, n_a), np.nan)
    rows = np.arange(T)
    for i in range(n_a):
        j = np.array([col.get(int(a), -1) for a in traj.assignment[:, i]], dtype=int)
        ok = j >= 0
        eta = traj.usv_position_enu_m[rows[ok], j[ok]]
        q = traj.uav_position_enu_m[ok, i]
        d[ok, i] = np.linalg.norm(q[:, :2] - eta[:, :2], axis=1)
        h[ok, i] = q[:, 2] - eta[:, 2]
    return d, h


def altitude_summary(traj: Trajectory, limits: AltitudeLimits | None = None) -> dict[str, Any]:
    """The altitude figures of the module docstring (JSON-ready): per UAV lists ``low_far_s``,
    ``below_corridor_s``, ``sea_contacts``, every contact's onset ``contacts`` (``{uav, t_s,
    distance_m}``, distance to the nearest deck, the form :func:`~cduuf_mav.gcs.verdict.mission_verdict`
    takes), and the totals ``low_far_total_s``, ``sea_contacts_total``, ``first_sea_contact`` (or
    None) and the thresholds used."""
    lim = limits or AltitudeLimits()
    T = traj.n_ticks
    n_a = len(traj.uav_ids)
    out: dict[str, Any] = {"low_m": lim.low_m, "far_m": lim.far_m, "contact_m": lim.contact_m,
                           "deck_radius_m": lim.deck_radius_m}
    if T == 0:
        out.update(low_far_s=[0.0] * n_a, below_corridor_s=[0.0] * n_a, sea_contacts=[0] * n_a, low_far_total_s=0.0,
                   sea_contacts_total=0, first_sea_contact=None, contacts=[])
        return out
    t = traj.t_s
    step = np.diff(t, append=t[-1] + (t[-1] - t[-2] if T > 1 else 0.0))
    d, h = matched_deck(traj)
    with np.errstate(invalid="ignore"):
        low_far = (h < lim.low_m) & (d > lim.far_m)
        floor = corridor_floor_m(np.nan_to_num(d, nan=np.inf), lim.corridor_h_safe_m, lim.corridor_h0_m,
                                 lim.corridor_slope, lim.corridor_smooth_m)
        below = h < floor - lim.corridor_tol_m
    # the sea: near the mean surface and away from every deck
    q = traj.uav_position_enu_m
    eta = traj.usv_position_enu_m
    dh_all = np.linalg.norm(q[:, :, None, :2] - eta[:, None, :, :2], axis=-1)  # (T, n_a, n_s)
    near_deck = (dh_all <= lim.deck_radius_m).any(axis=2) if eta.shape[1] else np.zeros((T, n_a), dtype=bool)
    with np.errstate(invalid="ignore"):
        at_sea = (q[:, :, 2] <= lim.contact_m) & ~near_deck
    # an onset is a tick at the surface after one above it (a UAV that starts on the water has
    # not met the sea yet: it meets it when it comes back down)
    onset = at_sea & ~np.vstack([np.ones((1, n_a), dtype=bool), at_sea[:-1]])
    out["low_far_s"] = [float((step * low_far[:, i]).sum()) for i in range(n_a)]
    out["below_corridor_s"] = [float((step * below[:, i]).sum()) for i in range(n_a)]
    out["sea_contacts"] = [int(onset[:, i].sum()) for i in range(n_a)]
    out["low_far_total_s"] = float(sum(out["low_far_s"]))
    out["sea_contacts_total"] = int(onset.sum())
    near = dh_all.min(axis=2) if eta.shape[1] else np.full((T, n_a), np.nan)
    out["contacts"] = [{"uav": traj.uav_ids[int(i)], "t_s": float(t[int(k)]),
                        "distance_m": None if not np.isfinite(near[k, i]) else float(near[k, i])}
                       for k, i in np.argwhere(onset)]
    ks = np.argwhere(onset)
    if ks.size:
        k, i = (int(v) for v in ks[0])
        out["first_sea_contact"] = {"t_s": float(t[k]), "uav": traj.uav_ids[i],
                                    "matched_deck_distance_m": None if not np.isfinite(d[k, i]) else float(d[k, i])}
    else:
        out["first_sea_contact"] = None
    return out


def format_altitude(a: dict[str, Any], uav_ids: list[int] | tuple[int, ...]) -> str:
    """The altitude lines of a run's printout (from :func:`altitude_summary`)."""
    lines = []
    low = "  ".join(f"UAV{i} {v:.2f}" for i, v in zip(uav_ids, a["low_far_s"]))
    lines.append(f"time below {a['low_m']:g} m more than {a['far_m']:g} m from the matched deck s: {low}")
    below = "  ".join(f"UAV{i} {v:.2f}" for i, v in zip(uav_ids, a["below_corridor_s"]))
    lines.append(f"time below the approach corridor s: {below}")
    fc = a.get("first_sea_contact")
    if fc:
        dist = fc["matched_deck_distance_m"]
        at = "" if dist is None else f", {dist:.2f} m from its deck"
        lines.append(f"SEA CONTACTS {a['sea_contacts_total']} (per UAV {a['sea_contacts']}); first UAV{fc['uav']} at "
                     f"t = {fc['t_s']:.2f} s{at}")
    else:
        lines.append("sea contacts: none")
    return "\n".join(lines)
