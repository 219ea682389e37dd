"""A scripted surface boat for bridge tests: its state is ``path.state(t)`` (ENU about the datum).

Pure, like ``sitl.vehicle``: the host calls ``step(dt_s, t_s)``. It is always armed, in an AUTO
mode, on the surface; its battery drains slowly (``power_w``) so BATTERY_STATUS moves.
"""

from __future__ import annotations

import math

from cduuf_mav.paths import UsvPath
from sitl.params import ParamStore
from sitl.vehicle import LANDED_ON_GROUND, Battery


class Boat:
    """A USV moving along ``path``; ``t0_s`` is the host time at which the path's t = 0."""

    def __init__(self, path: UsvPath, params: ParamStore, energy_wh: float = 200.0, t0_s: float = 0.0,
                 power_w: float = 50.0) -> None:
        self.path = path
        self.params = params
        self.t0_s = t0_s
        self.armed = True
        self.mode = None
        self.failsafe = False
        self.landed_state = LANDED_ON_GROUND
        self.events: list[tuple[int, str]] = []
        self.battery = Battery(rated_wh=energy_wh, remaining_wh=energy_wh, hover_endurance_s=math.inf)
        self._power_w = power_w
        pos, vel, acc = path.state(0.0)
        self.pos = [float(c) for c in pos]
        self.vel = [float(c) for c in vel]
        self.acc = [float(c) for c in acc]
        self.home = (self.pos[0], self.pos[1], self.pos[2])
        self.yaw_enu_rad = self._yaw()

    def _yaw(self) -> float:
        vx, vy = self.vel[0], self.vel[1]
        return math.atan2(vy, vx) if vx * vx + vy * vy > 1e-6 else math.pi / 2.0

    def step(self, dt_s: float, t_s: float) -> None:
        """Move to the path's state at ``t_s - t0_s`` (s)."""
        pos, vel, acc = self.path.state(t_s - self.t0_s)
        if all(math.isfinite(float(c)) for c in (*pos, *vel, *acc)):
            self.pos = [float(c) for c in pos]
            self.vel = [float(c) for c in vel]
            self.acc = [float(c) for c in acc]
            self.yaw_enu_rad = self._yaw()
        b = self.battery
        b.power_w = self._power_w
        b.remaining_wh = max(0.0, b.remaining_wh - self._power_w * dt_s / 3600.0)
