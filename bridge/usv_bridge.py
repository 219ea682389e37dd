"""MAVLink boat telemetry -> the fleet's Zenoh USV state (``cduuf/<fleet>/usv/<id>/state``).

Reads an ArduPilot Rover or PX4 boat (HEARTBEAT type MAV_TYPE_SURFACE_BOAT; a ground rover is
accepted with a warning) and publishes a :class:`~cduuf_mav.usv_schema.UsvState` per new
position fix, at most ``max_rate_hz``:

- position: GLOBAL_POSITION_INT (lat, lon, alt) -> ENU about the fleet datum through
  :mod:`cduuf_mav.frames` (pymap3d, WGS84). z is the sea surface (0) unless ``keep_altitude``.
  Without a GNSS fix, LOCAL_POSITION_NED is used instead, offset by the EKF origin
  (GPS_GLOBAL_ORIGIN when the vehicle sends it, else ``local_origin_enu_m``, else the datum).
- velocity: LOCAL_POSITION_NED (m/s, NED -> ENU) when fresh (< 0.5 s), else GLOBAL_POSITION_INT
  (cm/s). Acceleration: not published (``null``; the controller then uses tau_j = 0).
- heading: GLOBAL_POSITION_INT ``hdg`` (compass cdeg) -> ENU yaw (rad, CCW from east).
- features: ``feature_overrides`` (options) win; the others are read from the vehicle's
  parameters ``LF_<NAME>`` (``LF_SIZE_M``, ``LF_ENERGY_WH``) with PARAM_REQUEST_READ, retried.
  Nothing is published until every feature is known. With ``energy_from_battery``,
  ``energy_wh`` = the feature value x BATTERY_STATUS ``battery_remaining`` / 100.
- status: ``degraded`` when the HEARTBEAT's system_status is CRITICAL or EMERGENCY, else ``ok``.
- time: ``t_s`` = mission clock (``clock() - epoch_unix_s``) and ``stamp_unix_s`` at receipt.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from cduuf_mav.frames import Datum, geodetic_to_enu, ned_to_enu_scalar
from cduuf_mav.usv_schema import DEFAULT_FLEET, ENCODING, UsvState, encode, usv_state_key
from cduuf_mav.zenoh_config import STATE_QOS

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

BOAT_TYPES = (mavlink.MAV_TYPE_SURFACE_BOAT,)
ACCEPTED_TYPES = (mavlink.MAV_TYPE_SURFACE_BOAT, mavlink.MAV_TYPE_GROUND_ROVER)
POSITION_STREAMS = (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
BATTERY_STREAM_HZ = 1.0


def feature_param_name(feature: str) -> str:
    """``size_m`` -> ``LF_SIZE_M`` (MAVLink param ids are <= 16 chars)."""
    name = f"LF_{feature.upper()}"
    if len(name) > 16:
        raise ValueError(f"feature {feature!r}: parameter name {name} is longer than 16 characters")
    return name


def compass_to_enu_yaw(hdg_cdeg: int) -> float | None:
    """GLOBAL_POSITION_INT ``hdg`` (cdeg clockwise from north, 65535 unknown) -> ENU yaw (rad,
    counter-clockwise from east, in (-pi, pi])."""
    if hdg_cdeg is None or hdg_cdeg == 65535:
        return None
    yaw = math.pi / 2 - math.radians(hdg_cdeg / 100.0)
    return math.atan2(math.sin(yaw), math.cos(yaw))


class UsvBridge:
    """One boat's MAVLink link -> its USV state on Zenoh.

    ``conn``: a pymavlink connection (see :func:`open_mavlink`); ``session``: an open Zenoh
    session (None: :meth:`handle` only returns states). ``datum``: the fleet's ENU origin
    (lat deg, lon deg, alt m). ``feature_names``: features to publish (the fleet's).
    ``sysid``: accept only this MAVLink system id (None: the first boat heard).
    ``request_streams``: ask the vehicle (MAV_CMD_SET_MESSAGE_INTERVAL) for the position
    messages at ``stream_hz`` and BATTERY_STATUS at 1 Hz, and for GPS_GLOBAL_ORIGIN once.
    """

    def __init__(
        self,
        conn: mavutil.mavfile,
        usv_id: int,
        session: zenoh.Session | None,
        *,
        datum: Datum,
        fleet: str = DEFAULT_FLEET,
        feature_names: Sequence[str] = ("size_m", "energy_wh"),
        feature_overrides: Mapping[str, float] | None = None,
        energy_from_battery: bool = False,
        keep_altitude: bool = False,
        local_origin_enu_m: tuple[float, float, float] | None = None,
        sysid: int | None = None,
        max_rate_hz: float = 50.0,
        epoch_unix_s: float | None = None,
        request_streams: bool = True,
        stream_hz: float = 10.0,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.conn = conn
        self.usv_id = int(usv_id)
        self.key = usv_state_key(fleet, self.usv_id)
        self.datum = (float(datum[0]), float(datum[1]), float(datum[2]))
        self.feature_names = tuple(feature_names)
        self.features: dict[str, float] = {k: float(v) for k, v in (feature_overrides or {}).items()}
        self._param_names = {feature_param_name(n): n for n in self.feature_names if n not in self.features}
        for n in self.feature_names:
            feature_param_name(n)
        self.energy_from_battery = energy_from_battery
        self.keep_altitude = keep_altitude
        self.local_origin_enu_m = local_origin_enu_m
        self.sysid = sysid
        self.min_period_s = 1.0 / max_rate_hz if max_rate_hz > 0 else 0.0
        self._clock = clock
        self.epoch_unix_s = clock() if epoch_unix_s is None else float(epoch_unix_s)
        self.request_streams = request_streams
        self.stream_hz = float(stream_hz)
        self._local_vel: tuple[float, float, float] | None = None
        self._local_t = -math.inf
        self._local_pos_ned: tuple[float, float, float] | None = None
        self._global_t = -math.inf
        self._battery_fraction: float | None = None
        self._status = "ok"
        self._heading: float | None = None
        self._last_pub = -math.inf
        self._seq = 0
        self._warned_type = False
        self._last_param_req = -math.inf
        self._streams_requested = False
        self.published = 0
        self.counts: dict[str, int] = {"messages": 0, "ignored_sysid": 0, "bad_fix": 0}
        self._pub = None
        if session is not None:
            import zenoh

            # best effort, drop, express: a lost fix is replaced by the next (docs/zenoh.md)
            self._pub = session.declare_publisher(self.key, encoding=zenoh.Encoding(ENCODING), **STATE_QOS.kwargs())

    # ---- what is still missing -----------------------------------------------------------
    @property
    def missing_features(self) -> list[str]:
        """Features not known yet (neither given as options nor read from parameters)."""
        return [n for n in self.feature_names if n not in self.features]

    def _mission_t(self, now: float) -> float:
        return now - self.epoch_unix_s

    # ---- requests to the vehicle ---------------------------------------------------------
    def _request(self, now: float) -> None:
        if self.sysid is None or self.conn is None:
            return
        mav = self.conn.mav
        if self.request_streams and not self._streams_requested:
            streams = {m: self.stream_hz for m in POSITION_STREAMS}
            streams[mavlink.MAVLINK_MSG_ID_BATTERY_STATUS] = BATTERY_STREAM_HZ
            for msg_id, hz in streams.items():
                mav.command_long_send(
                    self.sysid, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0
                )
            mav.command_long_send(
                self.sysid, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0
            )
            self._streams_requested = True
        if self._param_names and now - self._last_param_req >= 1.0:
            for pname in self._param_names:
                mav.param_request_read_send(self.sysid, 1, pname.encode(), -1)
            self._last_param_req = now

    def poll_requests(self) -> None:
        """Send what is due (stream intervals once, parameter reads every second until known)."""
        self._request(self._clock())

    # ---- telemetry -----------------------------------------------------------------------
    def handle(self, msg: mavlink.MAVLink_message, now: float | None = None) -> UsvState | None:
        """Process one MAVLink message; returns the state published for it, if any. Never raises
        on a message's content (bad values are counted and skipped)."""
        now = self._clock() if now is None else now
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return None
        src = msg.get_srcSystem()
        if mtype == "HEARTBEAT":
            if msg.type not in ACCEPTED_TYPES:
                return None  # a GCS, a companion computer, ...
            if self.sysid is None:
                self.sysid = src
                log.info("bridging MAVLink system %d (type %d) as USV %d", src, msg.type, self.usv_id)
            if src != self.sysid:
                return None
            if msg.type not in BOAT_TYPES and not self._warned_type:
                log.warning("system %d is a ground rover, not MAV_TYPE_SURFACE_BOAT; bridging anyway", src)
                self._warned_type = True
            crit = (mavlink.MAV_STATE_CRITICAL, mavlink.MAV_STATE_EMERGENCY)
            self._status = "degraded" if msg.system_status in crit else "ok"
            self._request(now)
            return None
        if self.sysid is None or src != self.sysid:
            self.counts["ignored_sysid"] += 1
            return None
        self.counts["messages"] += 1
        try:
            if mtype == "PARAM_VALUE":
                pid = msg.param_id
                pid = pid.decode() if isinstance(pid, bytes) else str(pid)
                pid = pid.rstrip("\x00")
                if pid in self._param_names and math.isfinite(msg.param_value):
                    self.features[self._param_names.pop(pid)] = float(msg.param_value)
                    if not self._param_names:
                        log.info("landing features from parameters: %s", self.features)
            elif mtype == "BATTERY_STATUS":
                rem = msg.battery_remaining
                self._battery_fraction = None if rem < 0 else min(100, rem) / 100.0
            elif mtype == "GPS_GLOBAL_ORIGIN":
                if self.local_origin_enu_m is None:
                    g = geodetic_to_enu(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3, self.datum)
                    self.local_origin_enu_m = (float(g[0]), float(g[1]), float(g[2]))
            elif mtype == "LOCAL_POSITION_NED":
                self._local_vel = ned_to_enu_scalar(msg.vx, msg.vy, msg.vz)
                self._local_pos_ned = (msg.x, msg.y, msg.z)
                self._local_t = now
                if now - self._global_t > 1.0:  # no GNSS fix stream: use the local position
                    e, n, u = ned_to_enu_scalar(msg.x, msg.y, msg.z)
                    o = self.local_origin_enu_m or (0.0, 0.0, 0.0)
                    return self._publish((e + o[0], n + o[1], u + o[2]), self._local_vel, now)
            elif mtype == "GLOBAL_POSITION_INT":
                lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
                if (lat == 0 and lon == 0) or not (-90 <= lat <= 90 and -180 <= lon <= 180):
                    self.counts["bad_fix"] += 1
                    return None
                self._global_t = now
                pos = geodetic_to_enu(lat, lon, msg.alt * 1e-3, self.datum)
                self._heading = compass_to_enu_yaw(msg.hdg)
                if self._local_vel is not None and now - self._local_t < 0.5:
                    vel = self._local_vel
                else:
                    vel = ned_to_enu_scalar(msg.vx / 100.0, msg.vy / 100.0, msg.vz / 100.0)
                return self._publish((float(pos[0]), float(pos[1]), float(pos[2])), vel, now)
        except Exception as exc:  # noqa: BLE001 - a bad message never stops the bridge
            self.counts["bad_fix"] += 1
            log.warning("skipped %s: %s: %s", mtype, type(exc).__name__, exc)
        return None

    def _publish(self, pos: tuple[float, float, float], vel: tuple[float, float, float], now: float) -> UsvState | None:
        if self.missing_features:
            return None
        if now - self._last_pub < self.min_period_s:
            return None
        feats = dict(self.features)
        if self.energy_from_battery and "energy_wh" in feats and self._battery_fraction is not None:
            feats["energy_wh"] = feats["energy_wh"] * self._battery_fraction
        if not self.keep_altitude:
            pos = (pos[0], pos[1], 0.0)
            vel = (vel[0], vel[1], 0.0)
        self._seq += 1
        try:
            state = UsvState(
                usv_id=self.usv_id,
                t_s=self._mission_t(now),
                stamp_unix_s=now,
                position_enu_m=pos,
                velocity_enu_mps=(float(vel[0]), float(vel[1]), float(vel[2])),
                accel_enu_mps2=None,
                heading_enu_rad=self._heading,
                features=feats,
                status=self._status,  # type: ignore[arg-type]
                seq=self._seq,
                source="bridge",
            )
            raw = encode(state)  # validated: never send what readers reject
        except Exception as exc:  # noqa: BLE001
            self.counts["bad_fix"] += 1
            log.warning("not published (out of bounds): %s", exc)
            return None
        if self._pub is not None:
            self._pub.put(raw)
        self._last_pub = now
        self.published += 1
        return state

    # ---- loop ----------------------------------------------------------------------------
    def run(self, stop: threading.Event, *, status_every_s: float = 0.0) -> None:
        """Read and publish until ``stop`` is set. Link errors are logged and retried."""
        last_status = time.monotonic()
        last_warn = last_hb = -math.inf
        while not stop.is_set():
            if time.monotonic() - last_hb >= 1.0:  # lets a udpout link be answered, as a GCS does
                last_hb = time.monotonic()
                try:
                    self.conn.mav.heartbeat_send(
                        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
                    )
                except Exception as exc:  # noqa: BLE001
                    log.debug("heartbeat send failed: %s", exc)
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.2)
            except Exception as exc:  # noqa: BLE001 - e.g. ECONNREFUSED on a udpout link
                if time.monotonic() - last_warn > 5.0:
                    log.warning("MAVLink read failed: %s: %s (retrying)", type(exc).__name__, exc)
                    last_warn = time.monotonic()
                stop.wait(0.2)
                continue
            if msg is not None:
                self.handle(msg)
            self.poll_requests()
            if status_every_s and time.monotonic() - last_status >= status_every_s:
                last_status = time.monotonic()
                wait = f", waiting for {self.missing_features}" if self.missing_features else ""
                log.info("system %s: %d published, counts %s%s", self.sysid, self.published, self.counts, wait)

    def close(self) -> None:
        """Undeclare the Zenoh publisher (the session and the MAVLink link are the caller's)."""
        if self._pub is not None:
            try:
                self._pub.undeclare()
            except Exception:  # noqa: BLE001
                pass
            self._pub = None


def open_mavlink(url: str, *, source_system: int = 245, source_component: int = 191) -> mavutil.mavfile:
    """A pymavlink connection for ``url`` (``udpin:0.0.0.0:14550``, ``udpout:HOST:PORT``,
    ``tcp:HOST:PORT``, ``/dev/ttyUSB0,57600``, ...), MAVLink 2, as a companion-computer
    component (MAV_COMP_ID_ONBOARD_COMPUTER) of its own system id."""
    device, _, baud = url.partition(",")
    kwargs = {"baud": int(baud)} if baud else {}
    return mavutil.mavlink_connection(
        device,
        source_system=source_system,
        source_component=source_component,
        autoreconnect=True,
        **kwargs,
    )
