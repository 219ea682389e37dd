"""Building the controller's :class:`~cduuf_mav.fleet.FleetSnapshot` from what the ground station
heard: the newest sample of every vehicle by measurement time, aligned to the tick's time, with
the stale rules applied. Pure (no I/O, no clocks): the loop passes ``now_unix_s``.

Rules (documented in docs/gcs.md):

- Alignment: every sample is propagated from its measurement time to the tick's time ``now``
  (at most ``max_propagation_s``): USVs with their published acceleration (zero when unknown),
  controlled UAVs with the acceleration last commanded to them.
- Stale USV: the fleet view marks a USV stale when its newest sample is older than its
  ``stale_after_s``, or it was never heard, or it says ``unavailable``; it then leaves the
  candidate set for the tick (``usv_available`` False; its last state stays in the arrays, and a
  never-heard USV gets zeros with features 0).
- A UAV heard but not in offboard (e.g. its own failsafe took over) is an obstacle at its measured
  state (``uav_controlled`` False): it does not follow our setpoints.
- Lost UAV: a UAV whose link is not alive (no heartbeat / sample within the link timeout) or
  whose newest sample is older than ``uav_lost_after_s`` is kept as an obstacle for the others
  (``uav_controlled`` False) at the state its autopilot's offboard-loss failsafe produces: from
  the last sample, brake at its acceleration limit to a stop, then hold (PX4: COM_OF_LOSS_T, then
  Hold). A UAV never heard at all cannot be placed: the ground station refuses to start without it.
- Growing margin of a lost UAV: the braking estimate is only as good as its inputs, so the lost
  UAV's separation is widened (``FleetSnapshot.uav_margin_m``; the CBF of pair (i, k) uses
  D_min + margin_i + margin_k) by a bound on the estimate's position error, which grows with the
  age a of its newest sample: margin = min(cap, v_err * a + 0.5 * a_err * a^2), v_err bounding the
  error of the sampled velocity, a_err the error of the assumed deceleration (the real failsafe
  starts only after COM_OF_LOSS_T and brakes jerk-limited, not at once at xi). Controlled UAVs,
  and UAVs heard but not in offboard (measured state), get 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cduuf_mav.fleet import FleetSnapshot
from cduuf_mav.vehicle_link.base import UavSample


@dataclass(frozen=True)
class StaleRules:
    """Thresholds (s). ``uav_lost_after_s``: sample age beyond which a UAV is lost;
    ``max_propagation_s``: cap on the propagation of a fresh sample to the tick time."""

    uav_lost_after_s: float = 0.5
    max_propagation_s: float = 0.25
    lost_margin_speed_mps: float = 0.3
    lost_margin_accel_mps2: float = 2.0
    lost_margin_cap_m: float = 1.0


def lost_margin_m(age_s: float, rules: StaleRules) -> float:
    """Separation margin (m, >= 0) of a lost UAV whose newest sample is ``age_s`` old:
    min(cap, v_err * age + 0.5 * a_err * age^2) (docs/gcs.md, *Lost UAV*)."""
    a = max(float(age_s), 0.0) if math.isfinite(age_s) else math.inf
    grow = rules.lost_margin_speed_mps * a + 0.5 * rules.lost_margin_accel_mps2 * a * a
    return float(min(rules.lost_margin_cap_m, grow))


@dataclass(frozen=True)
class UavInput:
    """What the loop knows of one UAV at a tick: its newest sample, whether the link is alive,
    the acceleration last commanded (ENU m/s^2) and its limit xi (m/s^2)."""

    sample: UavSample
    link_alive: bool
    last_accel_enu_mps2: np.ndarray
    accel_limit_mps2: float
    in_offboard: bool = True


def braking_state(pos: np.ndarray, vel: np.ndarray, limit_mps2: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """State ``dt_s`` after braking from (pos m, vel m/s) at ``limit_mps2`` along -vel, to rest."""
    speed = float(np.linalg.norm(vel))
    if speed <= 1e-9 or dt_s <= 0:
        return pos.copy(), vel.copy()
    t_stop = speed / limit_mps2
    t = min(dt_s, t_stop)
    u = vel / speed
    pos_t = pos + vel * t - 0.5 * limit_mps2 * t * t * u
    vel_t = vel - limit_mps2 * t * u if t < t_stop else np.zeros(3)
    return pos_t, vel_t


def uav_rows(
    inputs: Sequence[UavInput], now_unix_s: float, rules: StaleRules
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(positions (n,3) m, velocities (n,3) m/s, controlled (n,) bool, age (n,) s) at ``now``."""
    n = len(inputs)
    pos, vel = np.zeros((n, 3)), np.zeros((n, 3))
    controlled = np.zeros(n, dtype=bool)
    age = np.zeros(n)
    for k, u in enumerate(inputs):
        s = u.sample
        a = now_unix_s - s.t_meas_unix_s
        age[k] = a
        lost = (not u.link_alive) or a > rules.uav_lost_after_s
        if lost:
            pos[k], vel[k] = braking_state(s.position_enu_m, s.velocity_enu_mps, u.accel_limit_mps2, a)
            continue
        controlled[k] = u.in_offboard
        dt = min(max(a, 0.0), rules.max_propagation_s)
        acc = u.last_accel_enu_mps2 if u.in_offboard else np.zeros(3)
        pos[k] = s.position_enu_m + s.velocity_enu_mps * dt + 0.5 * acc * dt * dt
        vel[k] = s.velocity_enu_mps + acc * dt
        if pos[k, 2] < 0.0:  # the sea surface: the autopilot clamps there too
            pos[k, 2] = 0.0
            vel[k, 2] = max(vel[k, 2], 0.0)
    return pos, vel, controlled, age


def build_snapshot(
    t_s: float,
    now_unix_s: float,
    uav_ids: Sequence[int],
    uavs: Sequence[UavInput],
    uav_features: np.ndarray,
    uav_accel_limit_mps2: np.ndarray,
    fleet: object,
    rules: StaleRules = StaleRules(),
) -> tuple[FleetSnapshot, np.ndarray]:
    """The tick's FleetSnapshot at mission time ``t_s`` (wall clock ``now_unix_s``), and the UAV
    sample ages (s). ``fleet`` is a :class:`cduuf_mav.fleet_view.FleetViewSnapshot` taken at
    ``now_unix_s`` (rows = USV ids, features in the controller's feature order)."""
    q, p, controlled, age = uav_rows(uavs, now_unix_s, rules)
    margin = np.array([lost_margin_m(a, rules) if (not u.link_alive or a > rules.uav_lost_after_s) else 0.0
                       for u, a in zip(uavs, age)])
    f = fleet
    usv_age = np.where(np.isfinite(f.age_s), f.age_s, 0.0)  # type: ignore[attr-defined]
    dt = np.clip(usv_age, 0.0, rules.max_propagation_s)[:, None]
    acc = np.where(f.accel_known[:, None], f.accel_enu_mps2, 0.0)  # type: ignore[attr-defined]
    eta = f.position_enu_m + f.velocity_enu_mps * dt + 0.5 * acc * dt * dt  # type: ignore[attr-defined]
    nu = f.velocity_enu_mps + acc * dt  # type: ignore[attr-defined]
    feats = np.nan_to_num(np.asarray(f.features, dtype=float), nan=0.0)  # type: ignore[attr-defined]
    snap = FleetSnapshot(
        t_s=float(t_s),
        uav_ids=tuple(int(i) for i in uav_ids),
        uav_position_enu_m=q,
        uav_velocity_enu_mps=p,
        uav_features=np.asarray(uav_features, dtype=float),
        uav_accel_limit_mps2=np.asarray(uav_accel_limit_mps2, dtype=float),
        usv_ids=tuple(int(j) for j in f.usv_ids),  # type: ignore[attr-defined]
        usv_position_enu_m=eta,
        usv_velocity_enu_mps=nu,
        usv_accel_enu_mps2=acc,
        usv_features=feats,
        usv_available=np.asarray(f.available, dtype=bool).copy(),  # type: ignore[attr-defined]
        uav_controlled=controlled,
        uav_margin_m=margin,
    )
    return snap, age


def mission_epoch_unix_s(stamp_unix_s: Sequence[float], t_s: Sequence[float]) -> float | None:
    """The wall-clock time (s) of mission time 0, from USV samples' (stamp_unix_s, t_s) pairs:
    the median of stamp - t_s over the USVs heard (None if none). Every USV emulator of a fleet
    counts t_s from its own start; the median ignores one that started late."""
    d = [s - t for s, t in zip(stamp_unix_s, t_s) if math.isfinite(s) and math.isfinite(t)]
    if not d:
        return None
    return float(np.median(d))
