"""Telemetry messages of an emulated vehicle and their default rates (PX4 conventions, NED on
the wire). Each builder takes the node, the link (whose encoder and sequence it uses) and the
host's clock ``now`` (s) and returns a pymavlink message; ``SENDERS`` maps stream names to them.

Adding a telemetry message is one builder and its ``SENDERS`` entry here (and a default rate
in the tables below for it to stream unasked); tests/test_mavlink_wire.py then checks every
builder's frame through pymavlink's parser. The links read what they handle in
``cduuf_mav/vehicle_link/pymavlink_link.py`` (``PymavlinkLink.HANDLERS``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping
from typing import Any, Protocol

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as ml

from cduuf_mav.frames import LocalTangentPlane
from cduuf_mav.mavlink_wire.px4_modes import AUTO_MISSION_MODE
from cduuf_mav.mavlink_wire.units import cm_s_int16
from sitl.vehicle import GRAVITY, LANDED_ON_GROUND, VehicleLike

# PX4 "onboard" defaults on the API link and "normal" defaults on the GCS link (Hz; PX4
# mavlink_main.cpp). HEARTBEAT is 1 Hz everywhere.
API_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "LOCAL_POSITION_NED": 30.0,
    "GLOBAL_POSITION_INT": 50.0,
    "ATTITUDE": 100.0,
    "BATTERY_STATUS": 0.5,
    "HOME_POSITION": 0.5,
    "GPS_RAW_INT": 1.0,
}
GCS_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "LOCAL_POSITION_NED": 1.0,
    "GLOBAL_POSITION_INT": 5.0,
    "ATTITUDE": 15.0,
    "BATTERY_STATUS": 0.5,
    "HOME_POSITION": 0.5,
    "GPS_RAW_INT": 1.0,
}
BOAT_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "LOCAL_POSITION_NED": 10.0,
    "GLOBAL_POSITION_INT": 10.0,
    "BATTERY_STATUS": 1.0,
}

SENSORS = (
    ml.MAV_SYS_STATUS_SENSOR_3D_GYRO | ml.MAV_SYS_STATUS_SENSOR_3D_ACCEL | ml.MAV_SYS_STATUS_SENSOR_3D_MAG
    | ml.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | ml.MAV_SYS_STATUS_SENSOR_GPS
    | ml.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | ml.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | ml.MAV_SYS_STATUS_SENSOR_YAW_POSITION | ml.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | ml.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | ml.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | ml.MAV_SYS_STATUS_SENSOR_BATTERY | ml.MAV_SYS_STATUS_AHRS | ml.MAV_SYS_STATUS_PREARM_CHECK
)
CAPABILITIES = (
    ml.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | ml.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | ml.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | ml.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | ml.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)
PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 0xFF  # 1.15.0 release, as PX4 packs it
UID_PREFIX = 0x4344_5546_0000_0000  # "CDUF": uid = prefix | (instance << 16) | sysid


class TelemetryLink(Protocol):
    """What a builder needs of a link (``sitl.mavlink_node.Link``): its pymavlink encoder
    ``mav`` (sequence number, signing)."""

    mav: Any


class TelemetryNode(Protocol):
    """What a builder reads of a node (``sitl.mavlink_node.MavlinkNode``)."""

    vehicle: VehicleLike
    profile: str
    boat_autopilot: str
    noise: Callable[[], tuple[list[float], list[float]]] | None
    ltp: LocalTangentPlane
    t_boot: float
    uid: int

    @property
    def rejects(self) -> int: ...

    def time_boot_ms(self, now: float) -> int: ...


def heartbeat(node: TelemetryNode, link: TelemetryLink, now: float) -> Any:
    """HEARTBEAT: quadrotor/PX4 with PX4 custom_mode, or a surface boat (ArduPilot Rover AUTO or PX4)."""
    v = node.vehicle
    base = ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if v.armed:
        base |= ml.MAV_MODE_FLAG_SAFETY_ARMED
    if node.profile == "uav":
        base |= ml.MAV_MODE_FLAG_STABILIZE_ENABLED | ml.MAV_MODE_FLAG_GUIDED_ENABLED
        status = ml.MAV_STATE_CRITICAL if v.failsafe else (
            ml.MAV_STATE_ACTIVE if v.armed else ml.MAV_STATE_STANDBY)
        return link.mav.heartbeat_encode(ml.MAV_TYPE_QUADROTOR, ml.MAV_AUTOPILOT_PX4, base,
                                         v.mode.custom_mode, status)
    status = ml.MAV_STATE_ACTIVE
    if node.boat_autopilot == "px4":
        return link.mav.heartbeat_encode(ml.MAV_TYPE_SURFACE_BOAT, ml.MAV_AUTOPILOT_PX4,
                                         base | ml.MAV_MODE_FLAG_AUTO_ENABLED, AUTO_MISSION_MODE, status)
    # ArduPilot Rover: custom_mode is the mode number, AUTO = 10
    return link.mav.heartbeat_encode(ml.MAV_TYPE_SURFACE_BOAT, ml.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                     base | ml.MAV_MODE_FLAG_AUTO_ENABLED, 10, status)


def sys_status(node: TelemetryNode, link: TelemetryLink, now: float) -> Any:
    """SYS_STATUS: every sensor present/enabled/healthy, battery, rejects in errors_comm."""
    b = getattr(node.vehicle, "battery", None)
    volt = int(b.voltage_v * 1000) if b else 16000
    cur = int(b.power_w / b.voltage_v * 100) if b else -1
    rem = int(round(b.fraction * 100)) if b else -1
    return link.mav.sys_status_encode(SENSORS, SENSORS, SENSORS, 200, volt, cur, rem, 0,
                                      min(node.rejects, 65535), 0, 0, 0, 0)


def extended_sys_state(node: TelemetryNode, link: TelemetryLink, now: float) -> Any:
    """EXTENDED_SYS_STATE: the landed state (ON_GROUND at the sea surface z = 0)."""
    return link.mav.extended_sys_state_encode(ml.MAV_VTOL_STATE_UNDEFINED, node.vehicle.landed_state)


def measured(node: TelemetryNode) -> tuple[list[float], list[float]]:
    """(position ENU m, velocity ENU m/s) as the sensors report them (noise applied if enabled)."""
    v = node.vehicle
    if node.noise is None:
        return v.pos, v.vel
    return node.noise()


def local_position_ned(node: TelemetryNode, link: TelemetryLink, now: float) -> Any:
    """LOCAL_POSITION_NED: ENU state about the datum, sent as NED."""
    p, vel = measured(node)
    return link.mav.local_position_ned_encode(node.time_boot_ms(now), p[1], p[0], -p[2], vel[1], vel[0], -vel[2])


def global_position_int(node: TelemetryNode, link: TelemetryLink, now: float) -> Any:
    """GLOBAL_POSITION_INT: geodetic position (tangent plane about the datum), NED velocity cm/s."""
    p, vel = measured(node)
    lat, lon, alt = node.ltp.to_geodetic(p[0], p[1], p[2])
    hdg = int(round(math.degrees(math.pi / 2.0 - node.vehicle.yaw_enu_rad) * 100)) % 36000
    rel = p[2] - node.vehicle.home[2]
    return link.mav.global_position_int_encode(
        node.time_boot_ms(now), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
        int(round(rel * 1000)), cm_s_int16(vel[1]), cm_s_int16(vel[0]), cm_s_int16(-vel[2]), hdg)


def gps_raw_int(node: TelemetryNode, link: TelemetryLink, now: float) -> Any:
    """GPS_RAW_INT: a healthy 3D fix (12 satellites, eph/epv 0.8 m) at the reported position."""
    p, vel = measured(node)
    lat, lon, alt = node.ltp.to_geodetic(p[0], p[1], p[2])
    speed = int(round(math.hypot(vel[0], vel[1]) * 100))
    cog = int(round(math.degrees(math.atan2(vel[0], vel[1])) * 100)) % 36000 if speed else 65535
    return link.mav.gps_raw_int_encode(int((now - node.t_boot) * 1e6), ml.GPS_FIX_TYPE_3D_FIX,
                                       int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                       80, 80, min(speed, 65534), cog, 12)


def attitude(node: TelemetryNode, link: TelemetryLink, now: float) -> Any:
    """ATTITUDE: tilt along the commanded acceleration, heading from the vehicle yaw."""
    v = node.vehicle
    yaw_ned = math.pi / 2.0 - v.yaw_enu_rad
    yaw_ned = math.atan2(math.sin(yaw_ned), math.cos(yaw_ned))
    a = v.acc
    # a multirotor tilts its thrust along the commanded acceleration (body x forward, y right)
    c, s = math.cos(yaw_ned), math.sin(yaw_ned)
    an, ae = a[1], a[0]
    fwd, right = c * an + s * ae, -s * an + c * ae
    up = GRAVITY + a[2]
    up = up if up > 0.5 else 0.5
    pitch, roll = -math.atan2(fwd, up), math.atan2(right, up)
    if not v.armed or v.landed_state == LANDED_ON_GROUND:
        pitch = roll = 0.0
    return link.mav.attitude_encode(node.time_boot_ms(now), roll, pitch, yaw_ned, 0.0, 0.0, 0.0)


def battery_status(node: TelemetryNode, link: TelemetryLink, now: float) -> Any:
    """BATTERY_STATUS: cell voltages, current, consumed charge and energy, remaining %."""
    b = getattr(node.vehicle, "battery", None)
    cells = [65535] * 10
    if b is None:
        return link.mav.battery_status_encode(0, 0, ml.MAV_BATTERY_TYPE_LIPO, 32767, cells, -1, -1, -1, -1)
    cell_mv = int(b.voltage_v / b.cells * 1000)
    for k in range(b.cells):
        cells[k] = cell_mv
    used_wh = b.rated_wh - b.remaining_wh
    cur_ca = int(b.power_w / b.voltage_v * 100)
    mah = int(used_wh / (b.cells * 3.7) * 1000)
    return link.mav.battery_status_encode(0, ml.MAV_BATTERY_FUNCTION_ALL, ml.MAV_BATTERY_TYPE_LIPO, 32767, cells,
                                          cur_ca, mah, int(used_wh * 36.0), int(round(b.fraction * 100)))


def home_position(node: TelemetryNode, link: TelemetryLink, now: float) -> Any:
    """HOME_POSITION: where the vehicle started (geodetic and local NED)."""
    h = node.vehicle.home
    lat, lon, alt = node.ltp.to_geodetic(h[0], h[1], h[2])
    return link.mav.home_position_encode(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                         h[1], h[0], -h[2], [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)


def autopilot_version(node: TelemetryNode, link: TelemetryLink, now: float) -> Any:
    """AUTOPILOT_VERSION: capabilities, PX4 version number, the vehicle's own UID."""
    uid2 = list(node.uid.to_bytes(8, "little")) + [0] * 10
    return link.mav.autopilot_version_encode(CAPABILITIES, PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                             0x26AC, 0x11, node.uid, uid2)


SENDERS: dict[str, Callable[[TelemetryNode, TelemetryLink, float], Any]] = {
    "HEARTBEAT": heartbeat,
    "SYS_STATUS": sys_status,
    "EXTENDED_SYS_STATE": extended_sys_state,
    "LOCAL_POSITION_NED": local_position_ned,
    "GLOBAL_POSITION_INT": global_position_int,
    "ATTITUDE": attitude,
    "BATTERY_STATUS": battery_status,
    "HOME_POSITION": home_position,
    "GPS_RAW_INT": gps_raw_int,
}
MSG_NAMES: dict[int, str] = {getattr(ml, f"MAVLINK_MSG_ID_{n}"): n for n in SENDERS}


def rates_with(defaults: Mapping[str, float], overrides: Mapping[str, float] | None) -> dict[str, float]:
    """``defaults`` updated with ``overrides`` (message name -> Hz, 0 = off); unknown names raise."""
    out = dict(defaults)
    for name, hz in (overrides or {}).items():
        if name not in SENDERS:
            raise ValueError(f"unknown telemetry message {name!r}; known: {sorted(SENDERS)}")
        out[name] = float(hz)
    return out
