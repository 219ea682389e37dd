"""Scripted USV motion: closed-form position, velocity and acceleration at time t.

All outputs are ENU (m, m/s, m/s^2) about the fleet datum; z is 0 (sea surface) unless a path
says otherwise. Each path is a msgspec Struct tagged by ``kind`` so scenario files select one with
``path = { kind = "circle", ... }``.
"""

from __future__ import annotations

import math

import msgspec
import numpy as np


class _Path(msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag_field="kind"):
    def state(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position m, velocity m/s, acceleration m/s^2), each shape (3,), ENU."""
        raise NotImplementedError


class CirclePath(_Path, tag="circle", frozen=True):
    """x = cx + r cos(omega t + phase), y = cy + r sin(omega t + phase) (the paper's scenario 1)."""

    radius_m: float
    omega_radps: float
    phase_rad: float = 0.0
    center_m: tuple[float, float] = (0.0, 0.0)
    z_m: float = 0.0

    def state(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        th = self.omega_radps * t_s + self.phase_rad
        r, w = self.radius_m, self.omega_radps
        c, s = math.cos(th), math.sin(th)
        pos = np.array([self.center_m[0] + r * c, self.center_m[1] + r * s, self.z_m])
        vel = np.array([-r * w * s, r * w * c, 0.0])
        acc = np.array([-r * w * w * c, -r * w * w * s, 0.0])
        return pos, vel, acc


class SinusoidPath(_Path, tag="sinusoid", frozen=True):
    """x = x0 + speed t, y = offset + A sin(omega t + phase) (the paper's scenario 2: speed 1,
    A = 10 m, omega = 0.25 rad/s)."""

    offset_m: float
    amplitude_m: float = 10.0
    omega_radps: float = 0.25
    speed_mps: float = 1.0
    x0_m: float = 0.0
    phase_rad: float = 0.0
    z_m: float = 0.0

    def state(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        th = self.omega_radps * t_s + self.phase_rad
        a, w = self.amplitude_m, self.omega_radps
        pos = np.array([self.x0_m + self.speed_mps * t_s, self.offset_m + a * math.sin(th), self.z_m])
        vel = np.array([self.speed_mps, a * w * math.cos(th), 0.0])
        acc = np.array([0.0, -a * w * w * math.sin(th), 0.0])
        return pos, vel, acc


class WaypointPath(_Path, tag="waypoints", frozen=True):
    """Piecewise-linear through timed waypoints ``[[t_s, x_m, y_m], ...]``; holds the last one.
    Acceleration is reported as 0 (it is impulsive at the corners)."""

    points: list[tuple[float, float, float]]
    z_m: float = 0.0

    def __post_init__(self) -> None:
        if len(self.points) < 1:
            raise msgspec.ValidationError("waypoints: `points` needs at least one [t_s, x_m, y_m]")
        ts = [p[0] for p in self.points]
        if any(b <= a for a, b in zip(ts, ts[1:])):
            raise msgspec.ValidationError("waypoints: `points` times must increase strictly")

    def state(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pts = self.points
        if t_s <= pts[0][0] or len(pts) == 1:
            p = pts[0] if t_s <= pts[0][0] else pts[-1]
            return np.array([p[1], p[2], self.z_m]), np.zeros(3), np.zeros(3)
        for (t0, x0, y0), (t1, x1, y1) in zip(pts, pts[1:]):
            if t_s <= t1:
                f = (t_s - t0) / (t1 - t0)
                vel = np.array([(x1 - x0) / (t1 - t0), (y1 - y0) / (t1 - t0), 0.0])
                return np.array([x0 + f * (x1 - x0), y0 + f * (y1 - y0), self.z_m]), vel, np.zeros(3)
        p = pts[-1]
        return np.array([p[1], p[2], self.z_m]), np.zeros(3), np.zeros(3)


class StationaryPath(_Path, tag="stationary", frozen=True):
    """A USV holding position."""

    position_m: tuple[float, float] = (0.0, 0.0)
    z_m: float = 0.0

    def state(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array([self.position_m[0], self.position_m[1], self.z_m]), np.zeros(3), np.zeros(3)


UsvPath = CirclePath | SinusoidPath | WaypointPath | StationaryPath
