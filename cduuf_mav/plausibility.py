"""Plausibility of vehicle state samples, authenticated or not (docs/security.md, *Plausibility*).

Pure functions and one small tracker, no I/O and no clocks of their own (callers pass times):

- **future** (:func:`is_future`): a sample measured more than ``clock_skew_s`` after the
  receiver's clock now is rejected. Never accepted, it cannot hold back newer real samples
  (a held sample with a future stamp made every real one "out of order") nor escape ageing.
- **clock** (:func:`clock_consistent`): a publisher's mission clock and wall clock advance
  together (``t_s - stamp_unix_s`` is its epoch, constant); a sample whose epoch differs from the
  held sample's by more than ``clock_skew_s`` comes from another clock, i.e. another source.
- **jump** (:func:`jump_reason`): since the last accepted sample (measurement times ``dt`` apart),
  a vehicle whose acceleration is at most ``a_max`` cannot have moved more than
  ``0.5 a_lim dt^2 + position_margin_m`` off the constant-velocity prediction, nor changed its
  velocity by more than ``a_lim dt + velocity_margin_mps``, nor exceed ``v_lim`` in speed, where
  ``a_lim = a_max (1 + margin)`` and ``v_lim = speed_max (1 + margin) + velocity_margin_mps``.
- **conflict** (:class:`ConflictTracker`): samples that fail the clock or jump rule while others
  pass mean two sources disagree about one vehicle; ``conflict_count`` of them within
  ``conflict_window_s`` make it *conflicting* until ``conflict_hold_s`` after the last one
  (the fleet view then takes the USV out of the assignment).

Frames and units: ENU metres, m/s, m/s^2; times in seconds.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

Vec3 = Sequence[float] | np.ndarray
"""Three ENU components (a tuple, list or numpy array)."""

CLOCK_SKEW_S = 0.5
"""Default largest clock difference accepted between a publisher and the receiver (s): hosts on
NTP agree within milliseconds; on one machine they share the clock."""


@dataclass(frozen=True)
class PlausibilityLimits:
    """The bounds a sample is checked against (see the module docstring).

    ``accel_max_mps2``: the vehicle's acceleration limit; ``speed_max_mps``: its speed limit
    (inf: none); ``margin``: relative margin on both (0.5: 50 %); ``position_margin_m`` and
    ``velocity_margin_mps``: absolute margins for measurement noise; ``clock_skew_s``: see
    :data:`CLOCK_SKEW_S`; ``conflict_count`` / ``conflict_window_s`` / ``conflict_hold_s``: the
    conflict rule.
    """

    accel_max_mps2: float = 1.0
    speed_max_mps: float = math.inf
    margin: float = 0.5
    position_margin_m: float = 0.5
    velocity_margin_mps: float = 0.5
    clock_skew_s: float = CLOCK_SKEW_S
    conflict_count: int = 3
    conflict_window_s: float = 2.0
    conflict_hold_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("accel_max_mps2", "clock_skew_s", "conflict_window_s"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        for name in ("margin", "position_margin_m", "velocity_margin_mps", "conflict_hold_s"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        if not self.speed_max_mps > 0:
            raise ValueError(f"speed_max_mps must be > 0, got {self.speed_max_mps}")
        if self.conflict_count < 1:
            raise ValueError(f"conflict_count must be >= 1, got {self.conflict_count}")


def is_future(stamp_unix_s: float, now_unix_s: float, clock_skew_s: float = CLOCK_SKEW_S) -> bool:
    """True when a sample measured at ``stamp_unix_s`` is more than ``clock_skew_s`` ahead of now."""
    return stamp_unix_s - now_unix_s > clock_skew_s


def clock_consistent(t_s: float, stamp_unix_s: float, held_t_s: float, held_stamp_unix_s: float,
                     clock_skew_s: float = CLOCK_SKEW_S) -> bool:
    """True when two samples' mission-clock epochs (``stamp_unix_s - t_s``) agree within the skew."""
    return abs((stamp_unix_s - t_s) - (held_stamp_unix_s - held_t_s)) <= clock_skew_s


def _norm3(x: float, y: float, z: float) -> float:
    return math.sqrt(x * x + y * y + z * z)


def jump_reason(dt_s: float, p0: Vec3, v0: Vec3, p1: Vec3, v1: Vec3,
                limits: PlausibilityLimits) -> str | None:
    """Why a sample (``p1``, ``v1``) measured ``dt_s`` after the accepted (``p0``, ``v0``) is not
    reachable within ``limits``: ``"position"``, ``"velocity"`` or ``"speed"``; None when it is."""
    dt = max(0.0, float(dt_s))
    p0, v0, p1, v1 = (x.tolist() if isinstance(x, np.ndarray) else x for x in (p0, v0, p1, v1))  # floats index faster
    a_lim = limits.accel_max_mps2 * (1.0 + limits.margin)
    v_lim = limits.speed_max_mps * (1.0 + limits.margin) + limits.velocity_margin_mps
    if _norm3(v1[0], v1[1], v1[2]) > v_lim:
        return "speed"
    dev = _norm3(p1[0] - p0[0] - v0[0] * dt, p1[1] - p0[1] - v0[1] * dt, p1[2] - p0[2] - v0[2] * dt)
    if dev > 0.5 * a_lim * dt * dt + limits.position_margin_m:
        return "position"
    if _norm3(v1[0] - v0[0], v1[1] - v0[1], v1[2] - v0[2]) > a_lim * dt + limits.velocity_margin_mps:
        return "velocity"
    return None


class ConflictTracker:
    """The conflict rule for one vehicle: :meth:`record` each clock/jump reject at time ``t``;
    :meth:`conflicting` says whether ``conflict_count`` of them fell within ``conflict_window_s``
    and the last is at most ``conflict_hold_s`` old. Not thread-safe (the caller locks)."""

    def __init__(self, limits: PlausibilityLimits) -> None:
        self.limits = limits
        self._times: deque[float] = deque(maxlen=max(1, limits.conflict_count))
        self._until = -math.inf
        self.episodes = 0
        """How many times the vehicle became conflicting."""

    def record(self, t: float) -> None:
        """One reject that points at a second source, at time ``t`` (s, any monotonic clock)."""
        self._times.append(t)
        if len(self._times) == self.limits.conflict_count and t - self._times[0] <= self.limits.conflict_window_s:
            if t > self._until:
                self.episodes += 1
            self._until = t + self.limits.conflict_hold_s

    def conflicting(self, t: float) -> bool:
        """Whether the vehicle is conflicting at time ``t``."""
        return t <= self._until
