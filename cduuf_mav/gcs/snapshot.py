"""Building the controller's :class:`~cduuf_mav.fleet.FleetSnapshot` from what the ground station
heard: the newest sample of every vehicle by measurement time, aligned to the tick's time, with
the stale rules applied. Pure (no I/O, no clocks): the loop passes ``now_unix_s``.

Rules (documented in docs/gcs.md):

- Alignment: every sample is propagated from its measurement time to the tick's time ``now``:
  USVs with their published acceleration (zero when unknown) for up to the fleet view's
  ``horizon_s``, controlled UAVs with the acceleration last commanded to them (at most
  ``max_propagation_s``).
- Unavailable USV: the fleet view keeps a USV available while the bound on its propagated
  state's error, e(a) = 0.5 a_max a^2 for a newest sample of age a, is within its error bound
  (``horizon_s`` = sqrt(2 bound / a_max), 1.0 s by default), whatever its rate-based ``stale``
  flag says (docs/zenoh.md, *Staleness and the error bound*); a USV past that, never heard, or
  saying ``unavailable`` leaves the candidate set for the tick (``usv_available`` False; its last
  state, propagated to the horizon, stays in the arrays, and a never-heard USV gets zeros with
  features 0).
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
  and UAVs heard but not in offboard (measured state), get 0. With a tick period T > 0 the
  margin used is the one the UAV will have at the next tick, margin(a + T): the CBF of this tick
  then already keeps the separation the next tick asks for (the margin grows up to 8 cm per
  25 Hz tick; without the look-ahead the others slipped up to 3.6 cm inside it).
- Sampling margin of every UAV (:func:`sampling_margin_m`): the CBF is imposed once per tick,
  on samples already ``a`` old, and the command is then held for the period T, so a pair can
  come closer across a tick than the row's first-order account of it. Over tau = T + a the
  acceleration of UAV i can differ from that account by at most its box's diagonal,
  sqrt(3) xi_i, which displaces it by 0.5 sqrt(3) xi_i tau^2; every UAV's margin gets that
  (times ``scale``, the configuration's ``sampling_margin_scale``, 0 = none), so the pair's
  separation covers both UAVs' share. At 25 Hz and a 5 ms old sample, xi = 10 m/s^2: 1.75 cm
  per UAV, 3.5 cm per pair.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from cduuf_mav.fleet import FleetSnapshot
from cduuf_mav.vehicle_link.base import UavSample

if TYPE_CHECKING:
    from cduuf_mav.fleet_view import FleetViewSnapshot


@dataclass(frozen=True)
class StaleRules:
    """Thresholds (s). ``uav_lost_after_s``: sample age beyond which a UAV is lost;
    ``max_propagation_s``: cap on the propagation of a UAV's fresh sample to the tick time (a
    USV's is capped by the fleet view's ``horizon_s``, the age up to which it is available)."""

    uav_lost_after_s: float = 0.5
    max_propagation_s: float = 0.25
    lost_margin_speed_mps: float = 0.3
    lost_margin_accel_mps2: float = 2.0
    lost_margin_cap_m: float = 1.0
    sampling_max_age_s: float = 0.12
    """The sampling margin covers a sample's age plus the prediction lead up to this (s; 3 periods
    at 25 Hz): the full acceleration box over that time. Past it a controlled UAV is predicted
    through the setpoints it was sent, with no further margin, until it counts as lost."""


def sampling_margin_m(accel_limit_mps2: np.ndarray | float, age_s: np.ndarray | float, period_s: float,
                      scale: float = 1.0, max_age_s: float | None = None) -> np.ndarray:
    """Sampling margin (m, >= 0) per UAV: scale * 0.5 * sqrt(3) * xi * (T + a)^2, the displacement
    its acceleration (per-axis box |u| <= xi) can add within a period T plus the time a (s) from
    its newest sample's measurement to when this tick's setpoint acts (the sample's age plus the
    lead), clipped to [0, ``max_age_s``] (default T; beyond the lost threshold a UAV is a lost
    one, covered by its own margin)."""
    a = np.asarray(age_s, dtype=float)
    cap = period_s if max_age_s is None else max_age_s
    a = np.clip(np.where(np.isfinite(a), a, period_s), 0.0, cap)  # (nan_to_num is 10x slower)
    tau = period_s + a
    return float(scale) * 0.5 * math.sqrt(3.0) * np.asarray(accel_limit_mps2, dtype=float) * tau * tau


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
    commands: Sequence[tuple[float, Sequence[float]]] = ()
    """The setpoints sent recently, oldest first: (wall-clock s at which each took effect at the
    vehicle, i.e. sent + uplink delay; its ENU acceleration). Given, a controlled UAV is
    propagated through them (the acceleration in force at each instant); empty: with
    ``last_accel_enu_mps2`` throughout."""


def propagate_commands(pos: np.ndarray, vel: np.ndarray, t0: float, t1: float,
                       commands: Sequence[tuple[float, Sequence[float]]], before: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Double-integrator state at ``t1`` from (``pos`` m, ``vel`` m/s) at ``t0`` (s, one clock)
    under piecewise-constant accelerations: ``commands`` (t_effect, a ENU) oldest first, each in
    force from its t_effect to the next one's; ``before`` (ENU m/s^2) before the first. Exact.
    Scalar arithmetic (a handful of segments: cheaper than numpy's per-call cost)."""
    px, py, pz = (float(x) for x in pos)
    vx, vy, vz = (float(x) for x in vel)
    ax, ay, az = (float(x) for x in before)
    t = t0
    for te, acc in commands:
        if te > t:
            if te >= t1:
                break
            dt = te - t
            h = 0.5 * dt * dt
            px += vx * dt + ax * h
            py += vy * dt + ay * h
            pz += vz * dt + az * h
            vx += ax * dt
            vy += ay * dt
            vz += az * dt
            t = te
        ax, ay, az = float(acc[0]), float(acc[1]), float(acc[2])
    dt = t1 - t if t1 > t else 0.0
    h = 0.5 * dt * dt
    return (np.array((px + vx * dt + ax * h, py + vy * dt + ay * h, pz + vz * dt + az * h)),
            np.array((vx + ax * dt, vy + ay * dt, vz + az * dt)))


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
    inputs: Sequence[UavInput], now_unix_s: float, rules: StaleRules, lead_s: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(positions (n,3) m, velocities (n,3) m/s, controlled (n,) bool, age (n,) s, lost (n,) bool)
    at ``now + lead_s`` (ages counted at ``now``). Vectorised over the UAVs; a lost UAV takes the
    per-UAV braking model, a controlled one with a command history the exact propagation through it."""
    n = len(inputs)
    smp = [u.sample for u in inputs]
    pos0 = np.array([s.position_enu_m for s in smp], dtype=float).reshape(n, 3)
    vel0 = np.array([s.velocity_enu_mps for s in smp], dtype=float).reshape(n, 3)
    age = now_unix_s - np.array([s.t_meas_unix_s for s in smp], dtype=float)
    alive = np.array([u.link_alive for u in inputs], dtype=bool)
    offboard = np.array([u.in_offboard for u in inputs], dtype=bool)
    lost = ~alive | (age > rules.uav_lost_after_s)
    controlled = ~lost & offboard
    acc = np.array([u.last_accel_enu_mps2 for u in inputs], dtype=float).reshape(n, 3)
    acc[~offboard] = 0.0
    dt = np.clip(age + lead_s, 0.0, rules.max_propagation_s + lead_s)[:, None]
    pos = pos0 + vel0 * dt + 0.5 * acc * dt * dt
    vel = vel0 + acc * dt
    for k in np.flatnonzero(controlled):
        u = inputs[int(k)]
        if u.commands:
            t0 = float(smp[int(k)].t_meas_unix_s)
            t0 = max(t0, now_unix_s - rules.max_propagation_s)  # a future stamp (clock error): from now
            t0 = min(t0, now_unix_s)
            pos[k], vel[k] = propagate_commands(pos0[k], vel0[k], t0, now_unix_s + lead_s, u.commands, acc[k])
    below = pos[:, 2] < 0.0  # the sea surface: the autopilot clamps there too
    if below.any():
        pos[below, 2] = 0.0
        vel[below, 2] = np.maximum(vel[below, 2], 0.0)
    for k in np.flatnonzero(lost):
        u = inputs[int(k)]
        pos[k], vel[k] = braking_state(pos0[k], vel0[k], u.accel_limit_mps2, float(age[k]) + lead_s)
    return pos, vel, controlled, age, lost


def build_snapshot(
    t_s: float,
    now_unix_s: float,
    uav_ids: Sequence[int],
    uavs: Sequence[UavInput],
    uav_features: np.ndarray,
    uav_accel_limit_mps2: np.ndarray,
    fleet: FleetViewSnapshot,
    rules: StaleRules = StaleRules(),
    period_s: float = 0.0,
    sampling_margin_scale: float = 0.0,
    lead_s: float = 0.0,
    hold_s: float | None = None,
) -> tuple[FleetSnapshot, np.ndarray]:
    """The tick's FleetSnapshot at mission time ``t_s`` (wall clock ``now_unix_s``), and the UAV
    sample ages (s). ``fleet`` is a :class:`cduuf_mav.fleet_view.FleetViewSnapshot` taken at
    ``now_unix_s`` (rows = USV ids, features in the controller's feature order). ``period_s``:
    the tick period T (s; 0: no look-ahead, no sampling margin); ``sampling_margin_scale``: the
    factor of :func:`sampling_margin_m` (0: none). ``uav_margin_m`` = the lost margin at a + T
    (lost UAVs) + the sampling margin (every UAV). ``lead_s``: every vehicle is predicted to
    ``now + lead_s``, when this tick's setpoints will act (the tick's own time to the sends plus
    the uplink delay), and the sampling margin covers the sample's age plus the lead. ``hold_s``:
    the longest this tick's setpoints can stay in force before the next tick's (or the
    keep-alive's) replace them (s; default and floor ``period_s``; the ground station passes its
    keep-alive silence, docs/gcs.md, *Stalls*): the sampling margin and the lost margin's
    look-ahead cover that long, not only one period."""
    hold = period_s if hold_s is None else max(float(hold_s), period_s)
    q, p, controlled, age, lost = uav_rows(uavs, now_unix_s, rules, lead_s)
    margin = lost_margins_m(age + lead_s, lost, rules, hold)
    if sampling_margin_scale > 0 and period_s > 0:
        margin = margin + sampling_margin_m(uav_accel_limit_mps2, np.where(lost, period_s, age + lead_s), hold,
                                            sampling_margin_scale, max_age_s=min(rules.sampling_max_age_s, rules.uav_lost_after_s))
    f = fleet
    usv_age = np.where(np.isfinite(f.age_s), f.age_s, 0.0)
    usv_cap = f.horizon_s if math.isfinite(f.horizon_s) else rules.max_propagation_s  # a view's, or a hand-made one's
    dt = np.clip(usv_age + lead_s, 0.0, usv_cap + lead_s)[:, None]
    acc = np.where(f.accel_known[:, None], f.accel_enu_mps2, 0.0)
    eta = f.position_enu_m + f.velocity_enu_mps * dt + 0.5 * acc * dt * dt
    nu = f.velocity_enu_mps + acc * dt
    feats = np.asarray(f.features, dtype=float)
    feats = np.where(np.isnan(feats), 0.0, feats)  # a never-heard USV: features 0
    snap = FleetSnapshot(
        t_s=float(t_s),
        uav_ids=tuple(int(i) for i in uav_ids),
        uav_position_enu_m=q,
        uav_velocity_enu_mps=p,
        uav_features=np.asarray(uav_features, dtype=float),
        uav_accel_limit_mps2=np.asarray(uav_accel_limit_mps2, dtype=float),
        usv_ids=tuple(int(j) for j in f.usv_ids),
        usv_position_enu_m=eta,
        usv_velocity_enu_mps=nu,
        usv_accel_enu_mps2=acc,
        usv_features=feats,
        usv_available=np.asarray(f.available, dtype=bool).copy(),
        uav_controlled=controlled,
        uav_margin_m=margin,
        usv_deck_attitude_rad=getattr(f, "deck_attitude_rad", None),
    )
    return snap, age


def lost_margins_m(age_s: np.ndarray, lost: np.ndarray, rules: StaleRules, period_s: float = 0.0) -> np.ndarray:
    """Per UAV: :func:`lost_margin_m` at ``age + period_s`` for a lost UAV (the margin it will
    have at the next tick), 0 for the others (m)."""
    out = np.zeros(len(age_s))
    for k in np.flatnonzero(lost):
        out[k] = lost_margin_m(float(age_s[k]) + period_s, rules)
    return out


def mission_epoch_unix_s(stamp_unix_s: Sequence[float], t_s: Sequence[float]) -> float | None:
    """The wall-clock time (s) of mission time 0, from USV samples' (stamp_unix_s, t_s) pairs:
    the median of stamp - t_s over the USVs heard (None if none). Every USV emulator of a fleet
    counts t_s from its own start; the median ignores one that started late."""
    d = [s - t for s, t in zip(stamp_unix_s, t_s) if math.isfinite(s) and math.isfinite(t)]
    if not d:
        return None
    return float(np.median(d))
