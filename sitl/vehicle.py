"""One emulated multirotor: the paper's double integrator (eq. 5) and a PX4-like mode machine.

Pure: no sockets, no clocks. The caller advances it with ``step(dt_s, t_s)`` at a fixed rate and
feeds it setpoints and commands stamped with the same clock ``t_s`` (s). All state is ENU about
the fleet datum (m, m/s, m/s^2), kept as Python floats (the hot path is scalar on purpose: per-call
numpy on 3-vectors is ~10x slower, see docs/sitl.md).

Dynamics: p' = v, v' = u + w, with u the commanded acceleration saturated per axis at
``CDUUF_ACC_MAX`` (xi) and w an optional seeded wind/gust disturbance (off by default). Between
steps u is constant, so the update is exact for piecewise-constant input.

Where u comes from, by mode:
- OFFBOARD: the latest accepted setpoint. Acceleration only (MAVSDK's mask 3135): u = a_sp.
  Position and/or velocity fields, if used, are tracked by a PD law (see ``_track``) with the
  acceleration field, if used, as feed-forward.
- HOLD / POSCTL: hold the position captured on entry (PD law, velocity limited).
- TAKEOFF: climb to MIS_TAKEOFF_ALT above the take-off point at MPC_TKO_SPEED, then HOLD.
- LAND: descend at MPC_LAND_SPEED, holding x/y; on touchdown disarm after COM_DISARM_LAND s.
- RTL: fly to above home at the current height (at most HOLD_VEL_MAX), then LAND.
The sea surface is z = 0: a vehicle at or below it is on the surface (landed state ON_GROUND,
z clamped to 0, no downward speed). Above the surface nothing is clamped, so a vehicle can
descend onto a moving deck anywhere; deciding that it landed on a boat is the ground station's job.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from typing import Any, Protocol

from cduuf_mav.mavlink_wire.px4_modes import FlightMode
from sitl.params import ParamStore

# MAV_LANDED_STATE
LANDED_UNDEFINED = 0
LANDED_ON_GROUND = 1
LANDED_IN_AIR = 2
LANDED_TAKEOFF = 3
LANDED_LANDING = 4

# MAV_RESULT
ACCEPTED = 0
TEMPORARILY_REJECTED = 1
DENIED = 2
UNSUPPORTED = 3
FAILED = 4

GRAVITY = 9.80665
KP_POS = 1.2  # 1/s^2 ... position gain of the tracking law
KD_VEL = 2.4  # 1/s     velocity gain (critically damped-ish with KP_POS)
HOLD_VEL_MAX = 5.0  # m/s, speed cap of the hold / takeoff / land controller
LIMIT_POS_M = 1.0e6  # setpoints beyond these magnitudes are rejected as absurd
LIMIT_VEL_MPS = 1.0e3
LIMIT_ACC_MPS2 = 1.0e4
SURFACE_EPS_M = 1e-3

# SET_POSITION_TARGET_LOCAL_NED type_mask bits
MASK_POS = 0b111
MASK_VEL = 0b111 << 3
MASK_ACC = 0b111 << 6
MASK_FORCE = 1 << 9
MASK_YAW = 1 << 10
MASK_YAW_RATE = 1 << 11


class SetpointError(ValueError):
    """A setpoint the vehicle refuses (the message names why); counted by the node."""


@dataclass(slots=True)
class Setpoint:
    """An offboard setpoint in ENU. ``None`` groups are not used (their type_mask bits were set)."""

    pos: tuple[float, float, float] | None = None
    vel: tuple[float, float, float] | None = None
    acc: tuple[float, float, float] | None = None
    yaw_enu_rad: float | None = None


def setpoint_from_ned(type_mask: int, pos_ned: tuple[float, float, float],
                      vel_ned: tuple[float, float, float], acc_ned: tuple[float, float, float],
                      yaw_ned_rad: float) -> Setpoint:
    """Build an ENU setpoint from SET_POSITION_TARGET_LOCAL_NED fields (MAV_FRAME_LOCAL_NED).

    Honoured: position (bits 0-2), velocity (3-5), acceleration (6-8) as whole groups: a group is
    used when all three of its bits are clear and ignored when all three are set; a half-masked
    group is rejected. Bit 9 (force) is rejected. Yaw (bit 10 clear) sets the reported heading;
    yaw rate (bit 11) is ignored. A setpoint using no group is rejected. Used fields must be
    finite and below 1e6 m, 1e3 m/s, 1e4 m/s^2 (accelerations beyond xi are saturated, not rejected).
    """
    if type_mask & MASK_FORCE:
        raise SetpointError("force setpoints (type_mask bit 9) are not supported")
    groups: list[tuple[float, float, float] | None] = []
    for mask, vals, lim in ((MASK_POS, pos_ned, LIMIT_POS_M), (MASK_VEL, vel_ned, LIMIT_VEL_MPS),
                            (MASK_ACC, acc_ned, LIMIT_ACC_MPS2)):
        bits = type_mask & mask
        if bits == mask:
            groups.append(None)
            continue
        if bits:
            raise SetpointError(f"type_mask {type_mask}: partially masked group")
        n, e, d = vals
        if not (abs(n) <= lim and abs(e) <= lim and abs(d) <= lim):  # False for NaN too
            raise SetpointError("non-finite or absurd setpoint value")
        groups.append((e, n, -d))
    if groups == [None, None, None]:
        raise SetpointError(f"type_mask {type_mask}: no position, velocity or acceleration used")
    yaw = None
    if not type_mask & MASK_YAW and math.isfinite(yaw_ned_rad):
        yaw = math.pi / 2.0 - yaw_ned_rad
    return Setpoint(groups[0], groups[1], groups[2], yaw)


class VehicleLike(Protocol):
    """What a MAVLink node and its telemetry need from a vehicle (:class:`Vehicle` or
    ``sitl.boat.Boat``)."""

    params: ParamStore
    pos: list[float]
    vel: list[float]
    acc: list[float]
    yaw_enu_rad: float
    armed: bool
    mode: Any
    landed_state: int
    failsafe: bool
    home: tuple[float, float, float]
    events: list[tuple[int, str]]

    def step(self, dt_s: float, t_s: float) -> None: ...


class UavLike(VehicleLike, Protocol):
    """What the ``uav`` profile needs on top (:class:`Vehicle`): setpoints and commands."""

    rejected_setpoints: int

    def on_setpoint(self, sp: Setpoint, t_s: float) -> None: ...
    def arm(self, arm: bool, force: bool, t_s: float) -> int: ...
    def set_mode(self, mode: FlightMode, t_s: float) -> int: ...
    def takeoff(self, alt_amsl_m: float, t_s: float) -> int: ...
    def land(self, t_s: float) -> int: ...
    def return_to_launch(self, t_s: float) -> int: ...


@dataclass
class Disturbance:
    """Seeded wind and gust acceleration (ENU m/s^2) and position noise (m, 1-sigma); zero = off."""

    wind_acc_mps2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_sigma_mps2: float = 0.0
    gust_tau_s: float = 2.0
    noise_pos_m: float = 0.0
    noise_vel_mps: float = 0.0
    seed: int = 0


@dataclass
class Battery:
    """A battery draining with flight and with acceleration effort (energy in Wh)."""

    rated_wh: float
    remaining_wh: float
    hover_endurance_s: float = 1200.0  # 20 min of hover on a full battery
    idle_w: float = 2.0
    cells: int = 4
    power_w: float = 0.0

    def drain(self, dt_s: float, armed: bool, in_air: bool, acc_norm: float) -> None:
        p_hover = self.rated_wh * 3600.0 / self.hover_endurance_s
        if not armed:
            p = 0.5
        elif not in_air:
            p = self.idle_w + 0.1 * p_hover
        else:
            p = p_hover * (1.0 + 0.5 * acc_norm / GRAVITY)
        self.power_w = p
        self.remaining_wh = max(0.0, self.remaining_wh - p * dt_s / 3600.0)

    @property
    def fraction(self) -> float:
        return self.remaining_wh / self.rated_wh if self.rated_wh > 0 else 0.0

    @property
    def voltage_v(self) -> float:
        return self.cells * (3.5 + 0.7 * self.fraction)


@dataclass
class Vehicle:
    """State and mode machine of one emulated UAV; see the module docstring."""

    params: ParamStore
    pos: list[float]
    vel: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    disturbance: Disturbance = field(default_factory=Disturbance)
    datum_alt_m: float = 0.0  # altitude (m) of the ENU origin, for takeoff altitudes given AMSL

    def __post_init__(self) -> None:
        self.pos = [float(c) for c in self.pos]
        self.vel = [float(c) for c in self.vel]
        if not all(math.isfinite(c) for c in self.pos + self.vel):
            raise ValueError("initial state must be finite")
        self.acc = [0.0, 0.0, 0.0]  # applied (saturated) acceleration of the last step
        self.yaw_enu_rad = math.pi / 2.0  # heading north
        in_air = self.pos[2] > SURFACE_EPS_M
        self.armed = in_air  # a scenario start in the air is armed and hovering
        self.mode = FlightMode.HOLD if in_air else FlightMode.POSCTL
        self.landed_state = LANDED_IN_AIR if in_air else LANDED_ON_GROUND
        self.target: tuple[float, float, float] = (self.pos[0], self.pos[1], max(self.pos[2], 0.0))
        self.setpoint: Setpoint | None = None
        self.setpoint_t: float = -math.inf
        self.mode_t: float = 0.0
        self.touchdown_t: float | None = None if in_air else 0.0
        self.failsafe = False
        self.home = (self.pos[0], self.pos[1], 0.0)
        self.events: list[tuple[int, str]] = []  # (MAV_SEVERITY, text) for STATUSTEXT
        self.rejected_setpoints = 0
        rated = float(self.params.get("LF_ENERGY_WH")) if "LF_ENERGY_WH" in self.params else 100.0
        self.battery = Battery(rated_wh=rated, remaining_wh=rated)
        d = self.disturbance
        self._rng = random.Random(d.seed)
        self._gust = [0.0, 0.0, 0.0]
        self._acc_max = self.params.get("CDUUF_ACC_MAX")

    # ---- inputs ---------------------------------------------------------------------------
    def refresh_params(self) -> None:
        """Re-read cached parameters after a PARAM_SET."""
        self._acc_max = self.params.get("CDUUF_ACC_MAX")

    def on_setpoint(self, sp: Setpoint, t_s: float) -> None:
        """Store the latest offboard setpoint (accepted in any mode, as PX4 does)."""
        self.setpoint = sp
        self.setpoint_t = t_s
        if sp.yaw_enu_rad is not None and self.mode is FlightMode.OFFBOARD:
            self.yaw_enu_rad = sp.yaw_enu_rad

    def arm(self, arm: bool, force: bool, t_s: float) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM; returns a MAV_RESULT. Disarm in the air needs force."""
        if arm:
            if self.armed:
                return ACCEPTED
            if self.battery.remaining_wh <= 0.0 and not force:
                self._say(3, "Arming denied: battery empty")
                return DENIED
            self.armed = True
            self.touchdown_t = t_s if self.landed_state == LANDED_ON_GROUND else None
            self._say(6, "Armed by external command")
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if self.landed_state != LANDED_ON_GROUND and not force:
            self._say(4, "Disarming denied: not landed")
            return DENIED
        self._disarm("Disarmed by external command")
        return ACCEPTED

    def set_mode(self, mode: FlightMode, t_s: float) -> int:
        """Mode change request (DO_SET_MODE); returns a MAV_RESULT."""
        if mode is self.mode:
            return ACCEPTED
        if mode is FlightMode.OFFBOARD:
            tmo = min(self.params.get("COM_OF_LOSS_T"), 0.5)
            if self.setpoint is None or t_s - self.setpoint_t > tmo:
                self._say(4, "Offboard denied: no recent setpoint stream")
                return TEMPORARILY_REJECTED
        if mode is FlightMode.TAKEOFF:
            return self.takeoff(math.nan, t_s)
        if mode is FlightMode.LAND:
            return self.land(t_s)
        if mode is FlightMode.RTL:
            return self.return_to_launch(t_s)
        self._enter(mode, t_s)
        return ACCEPTED

    def takeoff(self, alt_amsl_m: float, t_s: float) -> int:
        """MAV_CMD_NAV_TAKEOFF: climb to MIS_TAKEOFF_ALT (or ``alt_amsl_m`` above the datum
        altitude if finite, as PX4's param 7) above the current point; needs armed."""
        if not self.armed:
            self._say(4, "Takeoff denied: disarmed")
            return DENIED
        h = self.params.get("MIS_TAKEOFF_ALT")
        z = alt_amsl_m - self.datum_alt_m if math.isfinite(alt_amsl_m) else max(self.pos[2], 0.0) + h
        self._enter(FlightMode.TAKEOFF, t_s)
        self.target = (self.pos[0], self.pos[1], max(z, 0.5))
        return ACCEPTED

    def return_to_launch(self, t_s: float) -> int:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH: back above home at the current height, then land."""
        if not self.armed or self.landed_state == LANDED_ON_GROUND:
            self._say(4, "RTL denied: not flying")
            return DENIED
        self._enter(FlightMode.RTL, t_s)
        return ACCEPTED

    def land(self, t_s: float) -> int:
        """MAV_CMD_NAV_LAND at the current x/y."""
        self._enter(FlightMode.LAND, t_s)
        return ACCEPTED

    # ---- integration ----------------------------------------------------------------------
    def step(self, dt_s: float, t_s: float) -> None:
        """Advance by ``dt_s`` (s) to time ``t_s``: mode machine, control, exact integration."""
        self._supervise(t_s)
        ux, uy, uz = self._command()
        lim = self._acc_max
        ux = lim if ux > lim else (-lim if ux < -lim else ux)
        uy = lim if uy > lim else (-lim if uy < -lim else uy)
        uz = lim if uz > lim else (-lim if uz < -lim else uz)
        if not (ux == ux and uy == uy and uz == uz):  # never let a NaN in
            ux = uy = uz = 0.0
        d = self.disturbance
        wx, wy, wz = d.wind_acc_mps2
        if d.gust_sigma_mps2 > 0.0:
            a = math.exp(-dt_s / d.gust_tau_s)
            s = d.gust_sigma_mps2 * math.sqrt(1.0 - a * a)
            g = self._gust
            g[0] = a * g[0] + s * self._rng.gauss(0.0, 1.0)
            g[1] = a * g[1] + s * self._rng.gauss(0.0, 1.0)
            g[2] = a * g[2] + s * self._rng.gauss(0.0, 1.0)
            wx, wy, wz = wx + g[0], wy + g[1], wz + g[2]
        if not self.armed:
            ux, uy, uz = 0.0, 0.0, (-GRAVITY if self.pos[2] > SURFACE_EPS_M else 0.0)
            wx = wy = wz = 0.0
        elif self.landed_state == LANDED_ON_GROUND and uz <= 0.0:
            wz = 0.0
        ax, ay, az = ux + wx, uy + wy, uz + wz
        p, v = self.pos, self.vel
        h = 0.5 * dt_s * dt_s
        p[0] += v[0] * dt_s + ax * h
        p[1] += v[1] * dt_s + ay * h
        p[2] += v[2] * dt_s + az * h
        v[0] += ax * dt_s
        v[1] += ay * dt_s
        v[2] += az * dt_s
        if p[2] <= 0.0:  # the sea surface
            p[2] = 0.0
            if v[2] < 0.0:
                v[2] = 0.0
            if not self.armed:
                v[0] = v[1] = 0.0
        self.acc[0], self.acc[1], self.acc[2] = ux, uy, uz
        self._update_landed(t_s)
        self.battery.drain(dt_s, self.armed, self.landed_state != LANDED_ON_GROUND,
                           math.sqrt(ux * ux + uy * uy + uz * uz))

    # ---- internals ------------------------------------------------------------------------
    def _say(self, severity: int, text: str) -> None:
        if len(self.events) < 32:
            self.events.append((severity, text))

    def _enter(self, mode: FlightMode, t_s: float) -> None:
        if mode in (FlightMode.HOLD, FlightMode.POSCTL):
            self.target = (self.pos[0], self.pos[1], max(self.pos[2], 0.0))
        elif mode is FlightMode.LAND:
            self.target = (self.pos[0], self.pos[1], 0.0)
        elif mode is FlightMode.RTL:
            self.target = (self.home[0], self.home[1], max(self.pos[2], 0.0))
        if mode is not FlightMode.HOLD:
            self.failsafe = False
        self.mode = mode
        self.mode_t = t_s

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.failsafe = False
        self.touchdown_t = None
        self._say(6, why)

    def _supervise(self, t_s: float) -> None:
        mode = self.mode
        if mode is FlightMode.OFFBOARD:
            if t_s - self.setpoint_t > self.params.get("COM_OF_LOSS_T"):
                if self.params.get("COM_OBL_RC_ACT") == 4.0:  # PX4's "Land mode"
                    self._enter(FlightMode.LAND, t_s)
                    self.failsafe = True
                    self._say(2, "Failsafe: offboard setpoints lost, landing")
                else:
                    self._enter(FlightMode.HOLD, t_s)
                    self.failsafe = True
                    self._say(2, "Failsafe: offboard setpoints lost, holding position")
        elif mode is FlightMode.HOLD and self.failsafe:
            if t_s - self.mode_t > self.params.get("CDUUF_FS_HOLD_T"):
                self._enter(FlightMode.LAND, t_s)
                self.failsafe = True
                self._say(2, "Failsafe: offboard not regained, landing")
        elif mode is FlightMode.RTL:
            dx, dy = self.target[0] - self.pos[0], self.target[1] - self.pos[1]
            if dx * dx + dy * dy < 0.25 and self.vel[0] ** 2 + self.vel[1] ** 2 < 0.04:
                self._enter(FlightMode.LAND, t_s)
                self._say(6, "RTL: above home, landing")
        elif mode is FlightMode.TAKEOFF:
            if self.pos[2] >= self.target[2] - 0.1:
                self._enter(FlightMode.HOLD, t_s)
                self._say(6, "Takeoff complete, holding")
        # PX4's COM_DISARM_LAND: auto-disarm after a landing (LAND or HOLD on the surface;
        # OFFBOARD on the surface stays armed: the ground station decides what a deck landing is)
        if self.armed and self.landed_state == LANDED_ON_GROUND and self.touchdown_t is not None \
                and self.mode in (FlightMode.LAND, FlightMode.HOLD):
            if t_s - self.touchdown_t > self.params.get("COM_DISARM_LAND") > 0:
                self._disarm("Landing detected, auto-disarmed")

    def _update_landed(self, t_s: float) -> None:
        on_surface = self.pos[2] <= SURFACE_EPS_M
        if on_surface:
            if self.landed_state != LANDED_ON_GROUND:
                self.landed_state = LANDED_ON_GROUND
                self.touchdown_t = t_s
                self._say(6, "Touchdown on the surface (z = 0)")
        elif self.mode is FlightMode.TAKEOFF:
            self.landed_state = LANDED_TAKEOFF
        elif self.mode is FlightMode.LAND:
            self.landed_state = LANDED_LANDING
        else:
            self.landed_state = LANDED_IN_AIR

    def _track(self, pos: tuple[float, float, float] | None, vel: tuple[float, float, float] | None,
               ff: tuple[float, float, float] | None, vmax: float = HOLD_VEL_MAX) -> tuple[float, float, float]:
        p, v = self.pos, self.vel
        out = [0.0, 0.0, 0.0]
        for k in range(3):
            vd = vel[k] if vel is not None else 0.0
            if pos is not None:
                vd += KP_POS / KD_VEL * (pos[k] - p[k])
                if vel is None:
                    vd = vmax if vd > vmax else (-vmax if vd < -vmax else vd)
            a = KD_VEL * (vd - v[k]) if (pos is not None or vel is not None) else 0.0
            if ff is not None:
                a += ff[k]
            out[k] = a
        return out[0], out[1], out[2]

    def _command(self) -> tuple[float, float, float]:
        if not self.armed:
            return 0.0, 0.0, 0.0
        mode = self.mode
        if mode is FlightMode.OFFBOARD and self.setpoint is not None:
            sp = self.setpoint
            if sp.pos is None and sp.vel is None:
                return sp.acc  # type: ignore[return-value]
            return self._track(sp.pos, sp.vel, sp.acc)
        if self.landed_state == LANDED_ON_GROUND and mode is not FlightMode.TAKEOFF:
            return 0.0, 0.0, 0.0
        if mode is FlightMode.TAKEOFF:
            vz = self.params.get("MPC_TKO_SPEED")
            ax, ay, _ = self._track(self.target, None, None)
            return ax, ay, KD_VEL * (min(vz, KP_POS / KD_VEL * (self.target[2] - self.pos[2]) + 0.2) - self.vel[2])
        if mode is FlightMode.LAND:
            vz = self.params.get("MPC_LAND_SPEED")
            ax, ay, _ = self._track(self.target, None, None)
            return ax, ay, KD_VEL * (-vz - self.vel[2])
        return self._track(self.target, None, None)
