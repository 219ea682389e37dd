"""The MAVLink face of one emulated vehicle: its UDP links, telemetry scheduler, and the command,
parameter and offboard protocols (PX4 conventions, MAVLink 2).

A node owns one or more links (a non-blocking UDP socket bound to a local port that sends to a
fixed remote address, as PX4 SITL does) and the vehicle behind it. It never blocks and never
raises on input: the host calls ``on_datagram`` for each datagram received and ``send_due`` on
each scheduler pass. Frames are NED on the wire, ENU in the vehicle (``cduuf_mav.frames``).

Message builders and default stream rates live in ``sitl.telemetry``.

Every datagram is framed and decoded on its own (no parser state carries over between UDP
datagrams, so a truncated one cannot corrupt the next). Rejects are counted by kind in
``counters``, logged at most every ``LOG_EVERY_S``, reported in SYS_STATUS.errors_comm, and
announced in a STATUSTEXT (at most every 5 s) when they grow.

Security (``NodeSecurity``; docs/security.md): with a signing key the node behaves as PX4 with
MAVLink 2 signing on (``MAV_SIGN_CFG`` "always"): every frame it sends is signed, and a frame
received is read only if correctly signed and newer than the last of its stream (the
specification's timestamp rules, ``cduuf_mav.signing.Verifier``), except RADIO_STATUS,
ADSB_VEHICLE and COLLISION, which PX4 accepts unsigned; the others are dropped and counted
(``unsigned``, ``bad_signature``, ``replayed``, ``old_stream``, ``future``). Binding (our
addition; PX4 answers any ground station): commands, setpoints, parameter writes and mission
writes are obeyed only from the configured ground station's system id / component id and, with
``gcs_address`` ``remote``, only from the address the link sends to; others are dropped and
counted as ``foreign_source``.
"""

from __future__ import annotations

import logging
import math
import os
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as ml

from cduuf_mav.frames import LocalTangentPlane
from cduuf_mav.mavlink_wire.frame import MAGIC_V1, MAGIC_V2, frame_length
from cduuf_mav.mavlink_wire.px4_modes import FlightMode, mode_from_do_set_mode
from cduuf_mav.signing import REJECT_KINDS as SIGNING_REJECTS
from cduuf_mav.signing import SigningClock, SigningKey, Verifier, install_signing, process_clock
from sitl.params import INT32, ParamError
from sitl.telemetry import (  # the rates and UID_PREFIX are re-exported (__all__)
    API_RATES_HZ,
    BOAT_RATES_HZ,
    GCS_RATES_HZ,
    MSG_NAMES,
    SENDERS,
    UID_PREFIX,
    autopilot_version,
    rates_with,
)
from sitl.vehicle import ACCEPTED, DENIED, UNSUPPORTED, SetpointError, UavLike, VehicleLike, setpoint_from_ned

__all__ = ["API_RATES_HZ", "BOAT_RATES_HZ", "GCS_RATES_HZ", "UID_PREFIX", "REJECT_KINDS", "Link", "LinkSpec",
           "MavlinkNode", "rates_with"]

log = logging.getLogger("sitl")

LOG_EVERY_S = 10.0
STATUSTEXT_EVERY_S = 5.0  # reject summary period
STATUSTEXT_PER_S = 10  # at most this many event STATUSTEXTs (and log lines) a second
DUPLICATE_WINDOW_S = 2.5  # an accepted command repeated within this window is acknowledged, not re-run
MAX_PEERS = 4

REJECT_KINDS = ("garbage", "truncated", "bad_crc", "unknown_msg", "bad_setpoint", "bad_command",
                "bad_param", "unsupported_cmd", *SIGNING_REJECTS, "foreign_source")
SECURITY_KINDS = (*SIGNING_REJECTS, "foreign_source")
"""The reject kinds of the signature checks and of the binding to the ground station."""
GATED_IDS = frozenset({
    ml.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED, ml.MAVLINK_MSG_ID_COMMAND_LONG, ml.MAVLINK_MSG_ID_COMMAND_INT,
    ml.MAVLINK_MSG_ID_PARAM_SET, ml.MAVLINK_MSG_ID_MISSION_COUNT, ml.MAVLINK_MSG_ID_MISSION_CLEAR_ALL,
})
"""What only the bound ground station may send (commands, setpoints, parameter and mission writes)."""
GCS_ADDRESS_MODES = ("any", "remote")


@dataclass
class NodeSecurity:
    """A node's signing and binding (see the module docstring). ``gcs_sysid`` / ``gcs_compid``:
    the only source system / component obeyed (None: any); ``gcs_address``: ``any``, ``remote``
    (only the address each link sends to: the PX4 SITL port convention) or a host (any port of
    it). ``key``: MAVLink 2 signing (None: off)."""

    key: SigningKey | None = None
    gcs_sysid: int | None = None
    gcs_compid: int | None = None
    gcs_address: str = "any"
    clock: SigningClock | None = None

    @property
    def binds(self) -> bool:
        return self.gcs_sysid is not None or self.gcs_compid is not None or self.gcs_address != "any"


def _f2i_bytes(v: float) -> int:
    return struct.unpack("<i", struct.pack("<f", v))[0]


def _i2f_bytes(v: int) -> float:
    return struct.unpack("<f", struct.pack("<i", int(v)))[0]


@dataclass
class LinkSpec:
    """One UDP link: bind ``local`` and send to ``remote`` (host, port); ``rates_hz`` per message."""

    name: str
    local: tuple[str, int]
    remote: tuple[str, int]
    rates_hz: dict[str, float] = field(default_factory=dict)


STATE_STREAMS = frozenset({"LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"})
"""Streams a ground station controls from: anchored at the link's epoch, not staggered."""


class Link:
    """A bound UDP socket with its remote, its own MAVLink sequence and stream schedule."""

    def __init__(self, spec: LinkSpec, sysid: int, compid: int, now: float, signing_key: SigningKey | None = None,
                 signing_clock: SigningClock | None = None, link_id: int = 0) -> None:
        self.spec = spec
        self.remote = spec.remote
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(spec.local)
        except OSError as exc:
            self.sock.close()
            raise OSError(f"{spec.name} link: cannot bind UDP {spec.local[0]}:{spec.local[1]}: {exc}") from exc
        self.sock.setblocking(False)
        try:  # room for bursts (the kernel caps it at net.core.rmem_max)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        except OSError:
            pass
        self.mav = ml.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        install_signing(self.mav, signing_key, signing_clock, link_id)  # PX4: link id = its MAVLink instance
        self.peers: dict[tuple[str, int], float] = {}  # extra GCS peers heard, -> last heartbeat t
        # [next_due_s, interval_s, message name]; interval 0 = off
        self.streams: dict[str, list[float]] = {}
        self.epoch_s = now
        """Stream schedules' anchor (s, the node's clock): a state stream (``STATE_STREAMS``) of
        interval T is due at epoch_s + k T, the others at epoch_s + stagger_s + k T (the host sets
        the epoch to its own start, so all its vehicles' streams share it, and the stagger to one
        physics step, so status messages do not ride in the position burst)."""
        self.stagger_s = 0.0
        for name, hz in spec.rates_hz.items():
            self.set_rate(name, hz, now)
        self.tx = 0
        self.tx_errors = 0

    def set_rate(self, name: str, hz: float, now: float) -> None:
        if hz > 0 and math.isfinite(hz):
            interval = 1.0 / hz
            old = self.streams.get(name)
            due = now if old is None or old[1] == 0 else min(old[0], now + interval)
            self.streams[name] = [due, interval]
        else:
            self.streams[name] = [math.inf, 0.0]

    def send(self, msg: Any, to: tuple[str, int] | None = None) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        targets = [to] if to is not None else [self.remote, *self.peers]
        for addr in targets:
            try:
                self.sock.sendto(buf, addr)
                self.tx += 1
            except OSError:
                self.tx_errors += 1

    def close(self) -> None:
        self.sock.close()


class MavlinkNode:
    """One vehicle's MAVLink endpoint (see the module docstring).

    ``profile`` is ``"uav"`` (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4) or ``"boat"``
    (MAV_TYPE_SURFACE_BOAT; ``boat_autopilot`` ``"ardupilot"`` (Rover heartbeat, AUTO mode) or
    ``"px4"``). ``clock`` is the host's monotonic clock in s.
    """

    def __init__(self, vehicle: VehicleLike, sysid: int, links: list[LinkSpec], datum: tuple[float, float, float],
                 clock: Callable[[], float] = time.monotonic, instance: int = 0, profile: str = "uav",
                 boat_autopilot: str = "ardupilot",
                 noise: Callable[[], tuple[list[float], list[float]]] | None = None,
                 security: NodeSecurity | None = None) -> None:
        if not 1 <= sysid <= 254:
            raise ValueError(f"system id must be in 1..254, got {sysid}")
        self.vehicle = vehicle
        self.sysid = sysid
        self.compid = 1
        self.instance = instance
        self.profile = profile
        self.boat_autopilot = boat_autopilot
        self.clock = clock
        self.t_boot = clock()
        self.datum = datum
        self.ltp = LocalTangentPlane(datum)
        self.uid = UID_PREFIX | ((instance & 0xFFFF) << 16) | sysid
        self.security = security or NodeSecurity()
        sec = self.security
        sclock = sec.clock or process_clock()
        if sec.gcs_address not in GCS_ADDRESS_MODES and not sec.gcs_address:
            raise ValueError(f"gcs_address must be one of {GCS_ADDRESS_MODES} or a host, got {sec.gcs_address!r}")
        self.verifier = Verifier(sec.key, sclock) if sec.key is not None else None
        self.links: list[Link] = []
        try:
            for k, spec in enumerate(links):
                self.links.append(Link(spec, sysid, self.compid, self.t_boot, sec.key, sclock, k))
        except OSError:
            self.close()
            raise
        self.decoder = ml.MAVLink(None, srcSystem=sysid, srcComponent=self.compid)
        self.decoder.robust_parsing = True
        self.counters: dict[str, int] = {k: 0 for k in REJECT_KINDS}
        self.counters.update(rx_datagrams=0, rx_frames=0, other_target=0, setpoints=0, commands=0)
        self._cmd_cache: dict[tuple, tuple[int, float]] = {}
        self._last_log_t = -math.inf
        self._last_text_t = -math.inf
        self._rejects_announced = 0
        self.noise = noise  # () -> (position, velocity) as measured, or None: the truth
        self.last_setpoint_rx_t = -math.inf
        self._text_window_t = -math.inf
        self._texts_in_window = 0
        self._security_seen: dict[tuple[str, tuple[str, int]], int] = {}

    # ---- bookkeeping ----------------------------------------------------------------------
    @property
    def rejects(self) -> int:
        """Total rejected inputs (all kinds in REJECT_KINDS)."""
        c = self.counters
        return sum(c[k] for k in REJECT_KINDS)

    def sockets(self) -> list[socket.socket]:
        return [lk.sock for lk in self.links]

    def close(self) -> None:
        for lk in self.links:
            lk.close()

    def time_boot_ms(self, now: float) -> int:
        return int(round((now - self.t_boot) * 1000.0)) & 0xFFFFFFFF  # nearest ms: step times are sums of dt

    def _reject(self, kind: str, now: float, addr: tuple[str, int] | None = None) -> None:
        self.counters[kind] += 1
        if addr is not None:  # a security reject: the first of each kind from each address is logged
            seen = self._security_seen
            key = (kind, addr)
            if key not in seen and len(seen) < 64:
                seen[key] = 1
                log.warning("sysid %d: refused a frame from %s:%d (%s)%s", self.sysid, addr[0], addr[1], kind,
                            "" if kind == "foreign_source" else "; signing is on")
        if now - self._last_log_t >= LOG_EVERY_S:
            self._last_log_t = now
            log.warning("sysid %d: rejected input so far: %s", self.sysid,
                        {k: v for k, v in self.counters.items() if k in REJECT_KINDS and v})

    # ---- input ----------------------------------------------------------------------------
    def on_datagram(self, link: Link, data: bytes, addr: tuple[str, int], now: float) -> None:
        """Frame, decode and handle one UDP datagram. Never raises."""
        self.counters["rx_datagrams"] += 1
        n = len(data)
        if n == 0:
            self._reject("garbage", now)
            return
        i = 0
        skipped = False
        # bytes before frame_end belong to a frame already rejected (bad CRC, undecodable): the
        # resynchronisation skips them without counting them again as garbage (one reject per
        # hostile frame; they were counted twice, bad_crc and garbage)
        frame_end = 0
        while i < n:
            b = data[i]
            if b != MAGIC_V2 and b != MAGIC_V1:
                if not skipped and i >= frame_end:
                    skipped = True
                    self._reject("garbage", now)
                i += 1
                continue
            flen = frame_length(data, i)
            if flen < 0 or i + flen > n:  # a header or a frame cut short
                self._reject("truncated", now)
                return
            frame = data[i:i + flen]
            try:
                msg = self.decoder.decode(bytearray(frame))
            except ml.MAVError as exc:
                self._reject("unknown_msg" if "unknown MAVLink message" in str(exc) else "bad_crc", now)
                frame_end = i + flen
                i += 1  # resynchronise on the next magic byte
                continue
            except Exception:  # noqa: BLE001 - decoder failure on hostile input
                self._reject("bad_crc", now)
                frame_end = i + flen
                i += 1
                continue
            i += flen
            if isinstance(msg, ml.MAVLink_unknown):
                self._reject("unknown_msg", now)
                continue
            if isinstance(msg, ml.MAVLink_bad_data):
                self._reject("bad_crc", now)
                continue
            ver = self.verifier
            if ver is not None:
                why = ver.check(frame)
                if why is not None:
                    self._reject(why, now, addr)
                    continue
            self.counters["rx_frames"] += 1
            try:
                self._handle(link, msg, addr, now)
            except Exception:  # a handler bug must not stop the vehicle
                log.exception("sysid %d: error handling %s", self.sysid, msg.get_type())
                self._reject("bad_command", now)

    def _for_me(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts not in (0, self.sysid) or tc not in (0, self.compid):
            self.counters["other_target"] += 1
            return False
        return True

    def _handle(self, link: Link, msg: Any, addr: tuple[str, int], now: float) -> None:
        mid = msg.get_msgId()
        src = msg.get_srcSystem()
        if src == self.sysid and msg.get_srcComponent() == self.compid:
            return  # our own echo
        if mid in GATED_IDS and self.security.binds and not self._from_gcs(link, msg, addr, now):
            return
        if mid == ml.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            if msg.target_system != self.sysid:  # PX4 wants the exact system id here
                self.counters["other_target"] += 1
                return
            self._on_setpoint(msg, now)
        elif mid == ml.MAVLINK_MSG_ID_HEARTBEAT:
            if msg.type == ml.MAV_TYPE_GCS and addr != link.remote:
                if addr in link.peers or len(link.peers) < MAX_PEERS:
                    link.peers[addr] = now
        elif mid in (ml.MAVLINK_MSG_ID_COMMAND_LONG, ml.MAVLINK_MSG_ID_COMMAND_INT):
            if self._for_me(msg):
                self._on_command(link, msg, addr, now)
        elif mid == ml.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            if self._for_me(msg):
                self._send_all_params(link, addr)
        elif mid == ml.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            if self._for_me(msg):
                self._on_param_read(link, msg, addr, now)
        elif mid == ml.MAVLINK_MSG_ID_PARAM_SET:
            if self._for_me(msg):
                self._on_param_set(link, msg, addr, now)
        elif mid == ml.MAVLINK_MSG_ID_PING:
            if msg.target_system == 0 and msg.target_component == 0:
                link.send(link.mav.ping_encode(msg.time_usec, msg.seq, src, msg.get_srcComponent()), addr)
        elif mid == ml.MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
            # no mission storage: an empty mission / fence / rally list, so GCSs finish their sync
            if self._for_me(msg):
                link.send(link.mav.mission_count_encode(src, msg.get_srcComponent(), 0, msg.mission_type), addr)
        elif mid in (ml.MAVLINK_MSG_ID_MISSION_COUNT, ml.MAVLINK_MSG_ID_MISSION_CLEAR_ALL):
            if self._for_me(msg):
                result = ml.MAV_MISSION_ACCEPTED if mid == ml.MAVLINK_MSG_ID_MISSION_CLEAR_ALL or msg.count == 0 \
                    else ml.MAV_MISSION_UNSUPPORTED
                link.send(link.mav.mission_ack_encode(src, msg.get_srcComponent(), result, msg.mission_type), addr)
        elif mid == ml.MAVLINK_MSG_ID_TIMESYNC:
            if msg.tc1 == 0:  # a request: answer with our boot clock in ns, as PX4 does
                link.send(link.mav.timesync_encode(max(1, int((now - self.t_boot) * 1e9)), msg.ts1), addr)
        # everything else decoded fine but is not for us to act on (e.g. SYSTEM_TIME)

    def _from_gcs(self, link: Link, msg: Any, addr: tuple[str, int], now: float) -> bool:
        """A command/setpoint/write from the ground station this node is bound to (``NodeSecurity``);
        anything else is counted as ``foreign_source`` (after the target check: a message for
        another vehicle is ``other_target`` as always)."""
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts not in (0, self.sysid) or tc not in (0, self.compid):
            return True  # not for us: the handler counts it as other_target
        sec = self.security
        ok = (sec.gcs_sysid is None or msg.get_srcSystem() == sec.gcs_sysid) and \
             (sec.gcs_compid is None or msg.get_srcComponent() == sec.gcs_compid)
        if ok and sec.gcs_address != "any":
            ok = addr == link.remote if sec.gcs_address == "remote" else addr[0] == sec.gcs_address
        if not ok:
            self._reject("foreign_source", now, addr)
        return ok

    @property
    def security_counters(self) -> dict[str, int]:
        """The security rejects (``SECURITY_KINDS``) and, with signing, the frames accepted
        signed (``signed_ok``) and unsigned by PX4's exceptions (``unsigned_allowed``)."""
        out = {k: self.counters[k] for k in SECURITY_KINDS}
        if self.verifier is not None:
            out["signed_ok"] = self.verifier.counts["signed_ok"]
            out["unsigned_allowed"] = self.verifier.counts["unsigned_allowed"]
        return out

    # ---- offboard -------------------------------------------------------------------------
    def _on_setpoint(self, msg: Any, now: float) -> None:
        if self.profile != "uav":
            self._reject("bad_setpoint", now)
            return
        v = cast(UavLike, self.vehicle)
        frame = msg.coordinate_frame
        try:
            if frame == ml.MAV_FRAME_LOCAL_NED:
                sp = setpoint_from_ned(msg.type_mask, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
                                       (msg.afx, msg.afy, msg.afz), msg.yaw)
            elif frame == ml.MAV_FRAME_BODY_NED and msg.type_mask & 0b111 == 0b111:
                # body velocity/acceleration (MAVSDK set_velocity_body): rotate by the heading
                yaw_ned = math.pi / 2.0 - v.yaw_enu_rad
                c, s = math.cos(yaw_ned), math.sin(yaw_ned)
                sp = setpoint_from_ned(msg.type_mask, (0.0, 0.0, 0.0),
                                       (c * msg.vx - s * msg.vy, s * msg.vx + c * msg.vy, msg.vz),
                                       (c * msg.afx - s * msg.afy, s * msg.afx + c * msg.afy, msg.afz), math.nan)
            else:
                raise SetpointError(f"coordinate_frame {frame} not supported")
        except SetpointError:
            v.rejected_setpoints += 1
            self._reject("bad_setpoint", now)
            return
        self.counters["setpoints"] += 1
        v.on_setpoint(sp, now - self.t_boot)
        self.last_setpoint_rx_t = now

    # ---- commands -------------------------------------------------------------------------
    def _on_command(self, link: Link, msg: Any, addr: tuple[str, int], now: float) -> None:
        self.counters["commands"] += 1
        cmd = msg.command
        if msg.get_msgId() == ml.MAVLINK_MSG_ID_COMMAND_INT:
            p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        else:
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        key = (src, cmd, tuple(repr(x) for x in p))
        hit = self._cmd_cache.get(key)
        if hit is not None and now - hit[1] < DUPLICATE_WINDOW_S and cmd not in (511, 512, 520):
            result = hit[0]  # a retry of a command already executed: same answer, not re-executed
        else:
            result, after = self._execute(link, cmd, p, addr, now)
            while len(self._cmd_cache) >= 64:  # O(1) eviction of the oldest entry
                del self._cmd_cache[next(iter(self._cmd_cache))]
            if result == ACCEPTED:  # only a success is replayed; a refusal is re-evaluated
                self._cmd_cache[key] = (result, now)
            link.send(link.mav.command_ack_encode(cmd, result, 0, 0, src[0], src[1]), addr)
            if after is not None:
                after()
            return
        link.send(link.mav.command_ack_encode(cmd, result, 0, 0, src[0], src[1]), addr)

    def _execute(self, link: Link, cmd: int, p: tuple, addr: tuple[str, int],
                 now: float) -> tuple[int, Callable[[], None] | None]:
        """Run one command; returns (MAV_RESULT, what to send after the ACK or None)."""
        v = self.vehicle
        t = now - self.t_boot
        if cmd == ml.MAV_CMD_REQUEST_MESSAGE:
            mid = p[0]
            if not (mid == mid and 0 <= mid < 65536):
                self._reject("bad_command", now)
                return ml.MAV_RESULT_DENIED, None
            sender = self._sender(int(mid))
            if sender is None:
                return UNSUPPORTED, None
            return ACCEPTED, lambda: link.send(sender(link, now), addr)
        if cmd == ml.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return ACCEPTED, lambda: link.send(autopilot_version(self, link, now), addr)
        if cmd == ml.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, us = p[0], p[1]
            if not (mid == mid and us == us and 0 <= mid < 65536):
                self._reject("bad_command", now)
                return DENIED, None
            name = MSG_NAMES.get(int(mid))
            if name is None:
                return UNSUPPORTED, None
            if us < 0:
                link.set_rate(name, 0.0, now)
            elif us == 0:
                link.set_rate(name, link.spec.rates_hz.get(name, 0.0), now)
            else:
                link.set_rate(name, min(1e6 / us, 500.0), now)
            return ACCEPTED, None
        if self.profile != "uav":
            if cmd in (ml.MAV_CMD_COMPONENT_ARM_DISARM, ml.MAV_CMD_DO_SET_MODE):
                return ACCEPTED, None
            self._reject("unsupported_cmd", now)
            return UNSUPPORTED, None
        v = cast(UavLike, v)  # the uav profile's vehicle
        if cmd == ml.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                self._reject("bad_command", now)
                return DENIED, None
            return v.arm(p[0] == 1.0, p[1] == 21196.0, t), None
        if cmd == ml.MAV_CMD_DO_SET_MODE:
            mode = mode_from_do_set_mode(p[0], p[1], p[2])
            if mode is None:
                self._reject("bad_command", now)
                return DENIED, None
            return v.set_mode(mode, t), None
        if cmd == ml.MAV_CMD_NAV_TAKEOFF:
            if v.mode is FlightMode.TAKEOFF:
                return ACCEPTED, None
            return v.takeoff(p[6], t), None
        if cmd == ml.MAV_CMD_NAV_LAND:
            return v.land(t), None
        if cmd == ml.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return v.return_to_launch(t), None
        if cmd == ml.MAV_CMD_NAV_LOITER_UNLIM:
            return v.set_mode(FlightMode.HOLD, t), None
        self._reject("unsupported_cmd", now)
        return UNSUPPORTED, None

    # ---- parameters -----------------------------------------------------------------------
    def _param_msg(self, link: Link, name: str) -> Any:
        params = self.vehicle.params
        value, typ, idx = params.entry(name)
        wire = _i2f_bytes(int(value)) if typ == INT32 else value
        return link.mav.param_value_encode(name.encode(), wire, typ, len(params), idx)

    def _send_all_params(self, link: Link, addr: tuple[str, int]) -> None:
        for name in self.vehicle.params:
            link.send(self._param_msg(link, name), addr)

    def _on_param_read(self, link: Link, msg: Any, addr: tuple[str, int], now: float) -> None:
        params = self.vehicle.params
        name = params.name_at(msg.param_index) if msg.param_index >= 0 else msg.param_id
        if not isinstance(name, str) or name not in params:
            self._reject("bad_param", now)
            return
        link.send(self._param_msg(link, name), addr)

    def _on_param_set(self, link: Link, msg: Any, addr: tuple[str, int], now: float) -> None:
        params = self.vehicle.params
        name = msg.param_id
        if not isinstance(name, str) or name not in params:
            self._reject("bad_param", now)
            return
        _, typ, _ = params.entry(name)
        value = float(_f2i_bytes(msg.param_value)) if typ == INT32 else float(msg.param_value)
        try:
            changed = params.set(name, value)
        except ParamError as exc:
            self._reject("bad_param", now)
            if len(self.vehicle.events) < 8:
                self.vehicle.events.append((4, f"Param {name} rejected: {exc}"[:50]))
            changed = [name]
        refresh = getattr(self.vehicle, "refresh_params", None)
        if refresh is not None:
            refresh()
        for n in changed:
            link.send(self._param_msg(link, n), addr)

    # ---- telemetry ------------------------------------------------------------------------
    def send_due(self, now: float, tolerance_s: float = 0.0) -> None:
        """Send every stream due by ``now + tolerance_s``, and queued STATUSTEXTs. The host passes
        the time of the physics state just computed as ``now`` (so stamps are the state's time) and
        half a physics step as the tolerance: a stream then fires on the step nearest its due time,
        the same step every period, whatever the loop's wake-up jitter."""
        v = self.vehicle
        if v.events:
            events, v.events[:] = list(v.events), []
            if now - self._text_window_t >= 1.0:
                self._text_window_t, self._texts_in_window = now, 0
            for sev, text in events:
                self._texts_in_window += 1
                if self._texts_in_window > STATUSTEXT_PER_S:  # a flood of refused commands
                    self.counters["statustext_dropped"] = self.counters.get("statustext_dropped", 0) + 1
                    continue
                log.info("sysid %d: %s", self.sysid, text)
                for lk in self.links:
                    lk.send(lk.mav.statustext_encode(sev, text.encode()[:50]))
        rej = self.rejects
        if rej > self._rejects_announced and now - self._last_text_t >= STATUSTEXT_EVERY_S:
            self._last_text_t = now
            self._rejects_announced = rej
            c = self.counters
            text = f"rx rejects {rej}: crc {c['bad_crc']} trunc {c['truncated']} junk {c['garbage']}"
            for lk in self.links:
                lk.send(lk.mav.statustext_encode(ml.MAV_SEVERITY_NOTICE, text.encode()[:50]))
        for lk in self.links:
            if lk.peers:
                for addr in [a for a, t in lk.peers.items() if now - t > 5.0]:
                    del lk.peers[addr]
            limit = now + tolerance_s
            for name, st in lk.streams.items():
                if st[0] <= limit:
                    interval = st[1]
                    # next due: the stream's grid anchored at the link's epoch (state streams of one
                    # rate leave together, on the same physics step; the others one step later),
                    # never a burst to catch up a stall
                    epoch = lk.epoch_s if name in STATE_STREAMS else lk.epoch_s + lk.stagger_s
                    st[0] = epoch + (math.floor((limit - epoch) / interval) + 1) * interval
                    sender = SENDERS[name]
                    lk.send(sender(self, lk, now))

    def next_due(self) -> float:
        return min((st[0] for lk in self.links for st in lk.streams.values()), default=math.inf)

    def _sender(self, mid: int) -> Callable[[Link, float], Any] | None:
        if mid == ml.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return lambda link, now: autopilot_version(self, link, now)
        name = MSG_NAMES.get(mid)
        if name is None:
            return None
        fn = SENDERS[name]
        return lambda link, now: fn(self, link, now)
