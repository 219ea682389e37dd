"""The default vehicle link: pymavlink's MAVLink 2 codec over one plain UDP socket per UAV.

The ground station listens on ``127.0.0.1:<listen_port>`` (14540 + instance, as MAVSDK does);
the autopilot speaks first (PX4 style) and we answer to the address it spoke from. The socket is
bound without SO_REUSEADDR, so a port already taken is an error rather than silently shared
(pymavlink's own ``udpin`` sets SO_REUSEADDR: a second process then binds the port silently).

Threads: none of its own. The link's socket is served by a :class:`~cduuf_mav.vehicle_link.hub.LinkHub`
(one selector and one thread shared by every link given the same hub; a link given none makes
its own): the hub reads the socket (parses, keeps the newest LOCAL_POSITION_NED by measurement
time, heartbeat, extended state, parameters, command acks) and runs the link's timers (GCS
heartbeat at 1 Hz, keep-alive of the setpoint at 20 Hz). The ground station's loop takes the hub
over while it runs, so no receiver thread competes with a tick for the GIL (hub.py).
Measurement time: LOCAL_POSITION_NED's ``time_boot_ms``
mapped onto the wall clock by the smallest (arrival - boot time) offset seen so far (a one-way
clock alignment: exact up to the smallest transport delay, < 1 ms on loopback); it is reset when
the boot clock goes backwards (autopilot reboot).

Telemetry asked for on connect (MAV_CMD_SET_MESSAGE_INTERVAL): LOCAL_POSITION_NED at
``telemetry_rate_hz`` (50), and the streams this link does not use that PX4 sends fast on its
API link, ATTITUDE (100 Hz) and GLOBAL_POSITION_INT (50 Hz), down to ``unused_rate_hz`` (1 Hz;
None leaves them as they are): less for the autopilot to send and for us to read.

Setpoints are encoded without building a pymavlink message, and the 50 Hz LOCAL_POSITION_NED
is decoded without pymavlink's parser (:mod:`cduuf_mav.mavlink_wire`: one struct pack or unpack
and a CRC computed in C, tested byte for byte against pymavlink). What the link reads is
``PymavlinkLink.HANDLERS`` (message id -> handler): adding a message is one entry and its
handler there; any other message is dropped unparsed.

Signing and binding (docs/security.md): given a :class:`~cduuf_mav.signing.SigningKey`, every
frame this link sends is signed (pymavlink's packer with its timestamp on the process's
:class:`~cduuf_mav.signing.SigningClock`; the setpoint encoder's signed variant
:func:`~cduuf_mav.mavlink_wire.setpoint.encode_accel_setpoint_signed`), and every frame received is checked
(:class:`~cduuf_mav.signing.Verifier`: signature, per-stream timestamps) before anything reads
it, the fast LOCAL_POSITION_NED decoder included. With or without a key, the link binds to the
vehicle on its first heartbeat from the vehicle's system id: from then on datagrams from any
other address, and frames from any other system id, are dropped and counted
(``security_counters``); before it, nothing but that heartbeat is read.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from pymavlink.dialects.v20 import common as ml

from cduuf_mav.frames import enu_to_ned_scalar, ned_to_enu_scalar
from cduuf_mav.mavlink_wire.frame import MAGIC_V2, frame_length, msgid, single_frame_msgid, split_frames
from cduuf_mav.mavlink_wire.px4_modes import MAIN_OFFBOARD, is_offboard, mode_name
from cduuf_mav.mavlink_wire.setpoint import encode_accel_setpoint, encode_accel_setpoint_signed
from cduuf_mav.mavlink_wire.telemetry import LOCAL_POSITION_NED
from cduuf_mav.signing import (
    LINK_ID_GCS,
    NOT_REFUSED,
    REORDER_WINDOW_S,
    SigningClock,
    SigningKey,
    Verifier,
    install_signing,
    process_clock,
)
from cduuf_mav.vehicle_link.base import (
    DEFAULT_STREAM_PERIOD_S,
    CommandDenied,
    FrameHook,
    LinkError,
    LinkTimeout,
    UavSample,
    VehicleLink,
    VehicleStatus,
    hold_accel_enu,
)
from cduuf_mav.vehicle_link.hub import LinkHub

if TYPE_CHECKING:
    from cduuf_mav.gcs.keepalive import Endpoint

log = logging.getLogger(__name__)

TIMESYNC_PERIOD_S = 1.0
"""A TIMESYNC request this often (5 Hz until three exchanges came back)."""
TIMESYNC_WINDOW = 8
"""The clock offset is the one of the shortest round trip among this many recent exchanges."""
TIMESYNC_MAX_RTT_S = 1.0
FUTURE_RESYNC_S = 1.0
"""A UAV stream whose every sample is future-stamped for this long (s) has a clock that stepped
ahead: its clock mapping is taken afresh (``PymavlinkLink._local_position``)."""
HOLD_AFTER_SILENCE_S = 0.3
"""The keep-alive repeats the caller's last acceleration for this long, then falls back to hold."""
_RX_BATCH = 256
"""At most this many datagrams are read per socket per hub round (the others on the next)."""
# Linux kernel receive timestamps (SO_TIMESTAMPNS: struct timespec on CLOCK_REALTIME in an
# SCM_TIMESTAMPNS control message); Python's socket module has no names for them
_SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@qq")
_CMSG_SPACE = socket.CMSG_SPACE(_TIMESPEC.size)


def check_udp_port_free(host: str, port: int) -> None:
    """Raise LinkError if ``host:port`` (UDP) is already bound by anyone."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((host, port))
    except OSError as exc:
        raise LinkError(f"UDP {host}:{port} is already in use ({exc.strerror})") from None
    finally:
        probe.close()


class _Writer:
    """File-like sink for pymavlink's MAVLink.send: one datagram per frame to the vehicle."""

    def __init__(self, sock: socket.socket, sysid: int, hook: FrameHook | None) -> None:
        self.sock = sock
        self.sysid = sysid
        self.hook = hook
        self.addr: tuple[str, int] | None = None

    def write(self, buf: bytes) -> None:
        if self.addr is None:
            return
        try:
            self.sock.sendto(buf, self.addr)
        except OSError:
            return
        if self.hook is not None:
            try:
                self.hook("out", buf, self.sysid, time.time())
            except Exception:  # noqa: BLE001
                pass


def _enable_kernel_stamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp each received datagram (Linux SO_TIMESTAMPNS); False elsewhere."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def _kernel_stamp(ancdata: Sequence[tuple[int, int, bytes]]) -> float | None:
    """The SCM_TIMESTAMPNS receive time in ``recvmsg``'s control data (Unix s), or None."""
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(data)
            return sec + nsec * 1e-9
    return None


class PymavlinkLink(VehicleLink):
    """One UAV over pymavlink. ``listen_port``: the local UDP port the autopilot sends to;
    ``sysid`` defaults to ``uav_id``. ``frame_hook`` sees every frame in and out. ``hub``: the
    :class:`LinkHub` serving the socket (shared by a fleet's links; None: a private one).
    ``signing_key``: sign everything sent and accept only correctly signed frames (PX4's
    unsigned exceptions aside), on ``link_id``, timestamps from ``signing_clock`` (default the
    process's)."""

    name = "pymavlink"

    def __init__(
        self,
        uav_id: int,
        listen_port: int,
        host: str = "127.0.0.1",
        sysid: int | None = None,
        accel_limit_mps2: float = 10.0,
        frame_hook: FrameHook | None = None,
        source_system: int = 245,
        source_component: int = 190,
        telemetry_rate_hz: float = 50.0,
        hub: LinkHub | None = None,
        unused_rate_hz: float | None = 1.0,
        signing_key: SigningKey | None = None,
        signing_clock: SigningClock | None = None,
        link_id: int = LINK_ID_GCS,
    ) -> None:
        super().__init__(uav_id, accel_limit_mps2)
        self.host, self.listen_port = host, int(listen_port)
        self.sysid = int(sysid if sysid is not None else uav_id)
        self.compid = 1
        self.frame_hook = frame_hook
        self.telemetry_rate_hz = float(telemetry_rate_hz)
        self.unused_rate_hz = unused_rate_hz
        self._hub = hub
        self._own_hub = hub is None
        self._src = (source_system, source_component)
        self._sock: socket.socket | None = None
        self._writer: _Writer | None = None
        self._mav: ml.MAVLink | None = None
        self._send_lock = threading.Lock()
        self._cond = threading.Condition()
        self._closed = False
        self._next_hb = 0.0
        self._status = VehicleStatus()
        self._params: dict[str, float] = {}
        self._acks: dict[int, int] = {}
        self._offset_s = math.inf  # wall minus boot clock from the stream: the smallest seen (delay included)
        self._sync: deque[tuple[float, float]] = deque(maxlen=TIMESYNC_WINDOW)  # (round trip s, offset s)
        self._sync_sent: dict[int, float] = {}  # ts1 (ns) of requests in flight -> their send time (unix s)
        self._next_sync = 0.0
        self._kernel_stamps = False
        self._last_boot_ms = -1
        self._future_since: float | None = None  # arrival (Unix s) of the first of a run of future-stamped samples
        self.clock_resyncs = 0
        """times the stream's boot clock stepped ahead for FUTURE_RESYNC_S and the mapping was taken afresh."""
        self._setpoint: np.ndarray | tuple[float, ...] | None = None  # caller's last accel (ENU); None = hold
        self._setpoint_mono_s = -math.inf
        self._last_send_mono_s = -math.inf
        self._streaming = False
        self.frames_in = 0
        self.frames_out = 0
        self.signing_key = signing_key
        self.link_id = int(link_id) & 0xFF
        self._sclock = signing_clock or process_clock()
        self._verifier = (Verifier(signing_key, self._sclock, reorder_window_s=REORDER_WINDOW_S)
                          if signing_key is not None else None)
        self._rx: ml.MAVLink | None = None  # the parser (no signing state of its own: the verifier checks first)
        self.rx_rejects: dict[str, int] = {"foreign_address": 0, "other_system": 0, "before_bind": 0}
        """Frames dropped by the binding: from another address than the vehicle's once bound, of
        another system id, and (``before_bind``, no attack: the vehicle's own telemetry before its
        first heartbeat, left out of the refused totals) anything but that heartbeat before it."""
        self.rx_signed_seen = 0  # signed frames from the vehicle (a link without a key notices a signing vehicle)
        self._bad_addrs: dict[tuple[str, int], int] = {}
        self.keepalive_yield_after_s: float | None = None
        """While a keep-alive process serves this UAV: this link's own keep-alive stops repeating
        the caller's setpoint once it is this old (s), leaving the silence to that process."""

    # ---- lifecycle -------------------------------------------------------------------------
    def connect(self, timeout_s: float = 10.0) -> None:
        if self._sock is None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.bind((self.host, self.listen_port))
            except OSError as exc:
                sock.close()
                raise LinkError(f"UAV {self.uav_id}: cannot listen on UDP {self.host}:{self.listen_port} ({exc.strerror})") from None
            sock.setblocking(False)
            try:  # room for what arrives while a tick runs (the kernel caps it at net.core.rmem_max)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            except OSError:
                pass
            self._kernel_stamps = _enable_kernel_stamps(sock)
            self._sock = sock
            self._writer = _Writer(sock, self.sysid, self.frame_hook)
            self._mav = ml.MAVLink(self._writer, srcSystem=self._src[0], srcComponent=self._src[1])
            install_signing(self._mav, self.signing_key, self._sclock, self.link_id)
            self._rx = ml.MAVLink(None, srcSystem=self._src[0], srcComponent=self._src[1])
            self._rx.robust_parsing = True
            if self._hub is None:
                self._hub = LinkHub(name=f"uav{self.uav_id}-hub")
            self._hub.add(self, sock)
        deadline = time.perf_counter() + timeout_s
        assert self._writer is not None
        with self._cond:
            while self._writer.addr is None or not math.isfinite(self._status.last_heard_mono_s):
                left = deadline - time.perf_counter()
                why = self._signing_mismatch()
                if why is not None:
                    raise LinkError(why)
                if left <= 0:
                    raise LinkTimeout(
                        f"UAV {self.uav_id}: no heartbeat from system {self.sysid} on UDP {self.host}:{self.listen_port} "
                        f"within {timeout_s:.1f} s{self._reject_note()}"
                    )
                self._cond.wait(min(left, 0.1))
        why = self._signing_mismatch()
        if why is not None:
            raise LinkError(why)
        if self.telemetry_rate_hz > 0:
            self._command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e6 / self.telemetry_rate_hz)
        if self.unused_rate_hz is not None:  # streams we skip unparsed: ask for less of them
            us = 1e6 / self.unused_rate_hz if self.unused_rate_hz > 0 else -1.0
            for mid in (ml.MAVLINK_MSG_ID_ATTITUDE, ml.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
                self._command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, mid, us)

    # ---- security -----------------------------------------------------------------------------
    MISMATCH_FRAMES = 10
    """This many refused frames from one address and none accepted: the keys (or the signing
    settings) of the two ends differ; :meth:`connect` says so at once."""

    def security_counters(self) -> dict[str, int]:
        """Frames refused by the binding (``rx_rejects``) and by the signature checks (the
        verifier's counts: ``signed_ok``, ``unsigned_allowed`` and the rejects), one dict."""
        out = dict(self.rx_rejects)
        if self._verifier is not None:
            out.update(self._verifier.counts)
        return out

    def _signing_mismatch(self) -> str | None:
        """Why the two ends cannot talk (a clear start-up error), or None."""
        v = self._verifier
        where = f"UAV {self.uav_id} (UDP {self.host}:{self.listen_port})"
        if v is None:
            if self.rx_signed_seen and self._writer is not None and self._writer.addr is not None:
                return (f"{where}: the vehicle signs its MAVLink frames (signing on), so it ignores this unsigned "
                        f"ground station: give the ground station the fleet's key (--signing-key FILE)")
            return None
        c = v.counts
        if c["signed_ok"]:
            return None
        if c["bad_signature"] >= self.MISMATCH_FRAMES:
            return (f"{where}: {c['bad_signature']} frames failed the signature check and none passed: the vehicle "
                    f"signs with another key than ours (key id {self.signing_key.key_id if self.signing_key else '?'}; "
                    f"give both ends the same --signing-key FILE)")
        if c["unsigned"] >= self.MISMATCH_FRAMES:
            return (f"{where}: {c['unsigned']} unsigned frames and no signed one: the vehicle does not sign (start it "
                    f"with the same --signing-key FILE, or fly unsigned with --no-signing)")
        return None

    def _reject_note(self) -> str:
        c = {k: v for k, v in self.security_counters().items()
             if v and k not in NOT_REFUSED}
        return f" (refused frames: {c})" if c else ""

    def _refuse(self, kind: str, addr: tuple[str, int]) -> None:
        self.rx_rejects[kind] = self.rx_rejects.get(kind, 0) + 1
        if kind == "foreign_address":
            n = self._bad_addrs.get(addr, 0)
            if n == 0 and len(self._bad_addrs) < 16:
                log.warning("UAV %d: ignoring datagrams from %s:%d (the vehicle is %s)", self.uav_id, addr[0], addr[1],
                            self._writer.addr if self._writer is not None else None)
            if n or len(self._bad_addrs) < 16:
                self._bad_addrs[addr] = n + 1

    def _verified(self, data: bytes, addr: tuple[str, int]) -> bytes | None:
        """``data`` with only the frames the verifier accepts (None when none): one check for
        the usual datagram of one frame."""
        v = self._verifier
        assert v is not None
        flen = frame_length(data)
        if flen == len(data):
            kind = v.check(data)
            if kind is None:
                return data
            self._refuse_signature(kind, addr)
            return None
        ok = []
        for fr in split_frames(data)[0]:
            kind = v.check(fr)
            if kind is None:
                ok.append(fr)
            else:
                self._refuse_signature(kind, addr)
        return b"".join(ok) or None

    def _refuse_signature(self, kind: str, addr: tuple[str, int]) -> None:
        v = self._verifier
        total = 0 if v is None else sum(v.counts[k] for k in ("unsigned", "bad_signature", "replayed", "old_stream", "future"))
        if total == 1 or total % 1000 == 0:
            log.warning("UAV %d: refused a frame from %s:%d (%s; %d refused so far)", self.uav_id, addr[0], addr[1], kind, total)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._streaming = False
        hub, sock = self._hub, self._sock
        if hub is not None and sock is not None:
            hub.remove(self, sock)
        if hub is not None and self._own_hub:
            hub.close()
        if sock is not None:
            with self._send_lock:  # no send on a closed socket
                try:
                    sock.close()
                except OSError:
                    pass

    # ---- receiving ---------------------------------------------------------------------------
    def _drain(self) -> None:
        """Hub callback: read and process every datagram waiting on the socket (non-blocking)."""
        sock = self._sock
        if sock is None or self._closed:
            return
        # arrival = the kernel's receive time where it gives one, not when this drain ran (a
        # datagram can wait in the socket buffer while a tick or a prewarm runs); mapped to
        # perf_counter through one (time.time, perf_counter) pair per drain
        stamps = self._kernel_stamps
        mono_minus_unix = time.perf_counter() - time.time()
        anc: Sequence[tuple[int, int, bytes]]
        for _ in range(_RX_BATCH):
            try:
                if stamps:
                    data, anc, _flags, addr = sock.recvmsg(65535, _CMSG_SPACE)
                else:
                    data, addr = sock.recvfrom(65535)
                    anc = ()
            except OSError:  # nothing pending (BlockingIOError), or an ICMP error reported on the socket
                return
            t_unix = _kernel_stamp(anc) if anc else None
            if t_unix is None:
                t_mono = time.perf_counter()
                t_unix = t_mono - mono_minus_unix
            else:
                t_mono = t_unix + mono_minus_unix
            self._process(data, addr, t_mono, t_unix)

    def _process(self, data: bytes, addr: tuple[str, int], t_mono: float, t_unix: float) -> None:
        w = self._writer
        bound = None if w is None else w.addr
        if bound is not None and addr != bound:  # bound: nothing but the vehicle's address
            self._refuse("foreign_address", addr)
            return
        signed = self._verifier is not None
        if signed:
            checked = self._verified(data, addr)  # before anything reads it: signature and timestamps
            if checked is None:
                return
            data = checked
        elif len(data) > 2 and data[0] == 0xFD and data[2] & 0x01:
            self.rx_signed_seen += 1
        if self.frame_hook is not None and self._from_vehicle(addr):
            try:
                self.frame_hook("in", data, self.sysid, t_unix)
            except Exception:  # noqa: BLE001
                pass
        mid = single_frame_msgid(data)  # -1: not exactly one MAVLink 2 frame
        if bound is None:  # not bound yet: only the vehicle's heartbeat is read (it binds the link)
            if msgid(data) != ml.MAVLINK_MSG_ID_HEARTBEAT or data[0] != MAGIC_V2:
                self.rx_rejects["before_bind"] += 1
                return
        elif mid >= 0 and mid not in _HANDLED_IDS:  # a stream we do not read: not parsed at all
            if data[5] == self.sysid:
                self._touch(t_mono)
            else:
                self.rx_rejects["other_system"] += 1
            return
        if mid == _LPN_ID:  # the 50 Hz state stream, without pymavlink's parser
            lpn = _LPN_DECODE(data, signed)
            if lpn is not None:
                if lpn[0] == self.sysid:
                    self.frames_in += 1
                    self._local_position(lpn[2], t_mono, t_unix)
                else:
                    self.rx_rejects["other_system"] += 1
                return
        try:
            msgs = self._rx.parse_buffer(data) or []  # type: ignore[union-attr]
        except Exception:  # noqa: BLE001 - a malformed datagram is dropped, never fatal
            return
        for msg in msgs:
            try:
                self._handle(msg, addr, t_mono, t_unix)
            except Exception:  # noqa: BLE001
                continue

    def _local_position(self, fields: Sequence[Any], t_mono: float, t_unix: float) -> None:
        """A LOCAL_POSITION_NED of our vehicle (its fields: time_boot_ms, x, y, z, vx, vy, vz NED):
        the boot clock mapped to the wall clock, ENU sample. A sample whose boot stamp is ahead of
        the wall clock by more than the clock skew, against the stream's own mapping (its arrival
        minus its stamp below the smallest seen so far by more than the skew), is refused
        (``future``): it would move the clock mapping for every later sample. The mapping is the
        stream's smallest arrival-minus-stamp, so a sample that came late (a stalled sender) does
        not make the on-time ones after it look early. A stream that says so for
        :data:`FUTURE_RESYNC_S` without a break is a clock that stepped ahead, not one bad frame:
        the mapping is taken afresh from it (counted: ``clock_resyncs``)."""
        boot_ms = int(fields[0])
        if 0 <= self._last_boot_ms <= boot_ms and \
                t_unix - boot_ms / 1000.0 < self._offset_s - self.plausibility.clock_skew_s:
            if self._future_since is None:
                self._future_since = t_unix
            if t_unix - self._future_since < FUTURE_RESYNC_S:
                self._refuse_implausible("future")
                return
            log.warning("UAV %d: its boot clock has run %.2f s ahead of the wall clock for %.1f s: taking the clock "
                        "mapping afresh", self.uav_id, self._offset_s - (t_unix - boot_ms / 1000.0), FUTURE_RESYNC_S)
            self.clock_resyncs += 1
            self._offset_s = math.inf
            self._sync.clear()
        self._future_since = None
        if boot_ms < self._last_boot_ms:
            self._offset_s = math.inf  # autopilot rebooted
            self._sync.clear()
        self._last_boot_ms = boot_ms
        self._offset_s = min(self._offset_s, t_unix - boot_ms / 1000.0)
        offset = self._sync_offset_s
        if offset is None:
            offset = self._offset_s
        x, y, z = ned_to_enu_scalar(fields[1], fields[2], fields[3])
        vx, vy, vz = ned_to_enu_scalar(fields[4], fields[5], fields[6])
        self._offer_sample(UavSample(self.uav_id, boot_ms / 1000.0 + offset, t_mono, np.array((x, y, z)),
                                     np.array((vx, vy, vz))))
        self._touch(t_mono)

    def _from_vehicle(self, addr: tuple[str, int]) -> bool:
        w = self._writer
        return w is not None and (w.addr is None or w.addr == addr)

    HANDLERS: ClassVar[Mapping[int, tuple[str, bool]]] = MappingProxyType({
        ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED: ("_on_local_position", True),
        ml.MAVLINK_MSG_ID_HEARTBEAT: ("_on_heartbeat", False),
        ml.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: ("_on_extended_sys_state", False),
        ml.MAVLINK_MSG_ID_PARAM_VALUE: ("_on_param_value", False),
        ml.MAVLINK_MSG_ID_TIMESYNC: ("_on_timesync", False),
        ml.MAVLINK_MSG_ID_COMMAND_ACK: ("_on_command_ack", False),
    })
    """What the link reads: message id -> (handler method, True: from any component of the
    vehicle's system, not only the autopilot's). A handler takes the pymavlink message, the
    sender's address and the arrival time (perf_counter s, Unix s). Every other message is
    dropped (a datagram of one such frame unparsed). LOCAL_POSITION_NED also has a fast decoder
    (:data:`~cduuf_mav.mavlink_wire.telemetry.LOCAL_POSITION_NED`), tried before the parser."""

    def _handle(self, msg: ml.MAVLink_message, addr: tuple[str, int], t_mono: float, t_unix: float) -> None:
        if msg.get_srcSystem() != self.sysid:
            self.rx_rejects["other_system"] += 1
            return
        mid = msg.get_msgId()
        if self._writer is not None and self._writer.addr is None and (
                mid != ml.MAVLINK_MSG_ID_HEARTBEAT or msg.get_srcComponent() != self.compid):
            self.rx_rejects["before_bind"] += 1
            return
        self.frames_in += 1
        entry = self.HANDLERS.get(mid)
        if entry is None:
            return
        name, any_component = entry
        if any_component or msg.get_srcComponent() == self.compid:
            getattr(self, name)(msg, addr, t_mono, t_unix)

    def _on_local_position(self, msg: Any, addr: tuple[str, int], t_mono: float, t_unix: float) -> None:
        m = msg
        self._local_position((int(m.time_boot_ms), m.x, m.y, m.z, m.vx, m.vy, m.vz), t_mono, t_unix)

    def _on_heartbeat(self, msg: Any, addr: tuple[str, int], t_mono: float, t_unix: float) -> None:
        with self._cond:
            if self._writer is not None and self._writer.addr is None:
                self._writer.addr = addr
            s = self._status
            cm = int(msg.custom_mode)
            self._status = VehicleStatus(
                armed=bool(msg.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED),
                offboard=is_offboard(cm),
                mode=mode_name(cm),
                landed_state=s.landed_state,
                last_heard_mono_s=t_mono,
            )
            self._cond.notify_all()

    def _on_extended_sys_state(self, msg: Any, addr: tuple[str, int], t_mono: float, t_unix: float) -> None:
        s = self._status
        self._status = VehicleStatus(s.armed, s.offboard, s.mode, int(msg.landed_state), max(s.last_heard_mono_s, t_mono))

    def _on_param_value(self, msg: Any, addr: tuple[str, int], t_mono: float, t_unix: float) -> None:
        pid = msg.param_id
        if isinstance(pid, bytes):
            pid = pid.decode("ascii", "replace")
        with self._cond:
            self._params[pid.rstrip("\x00")] = float(msg.param_value)
            self._cond.notify_all()

    def _on_timesync(self, msg: Any, addr: tuple[str, int], t_mono: float, t_unix: float) -> None:
        self._timesync_reply(int(msg.tc1), int(msg.ts1), t_unix)

    def _on_command_ack(self, msg: Any, addr: tuple[str, int], t_mono: float, t_unix: float) -> None:
        with self._cond:
            self._acks[int(msg.command)] = int(msg.result)
            self._cond.notify_all()

    def _touch(self, t_mono: float) -> None:
        s = self._status
        if t_mono > s.last_heard_mono_s and math.isfinite(s.last_heard_mono_s):
            self._status = VehicleStatus(s.armed, s.offboard, s.mode, s.landed_state, t_mono)

    def status(self) -> VehicleStatus:
        return self._status

    @property
    def clock_offset_s(self) -> float:
        """Wall clock minus the autopilot's boot clock (s), as estimated so far: from TIMESYNC
        once an exchange came back (half the round trip taken as the one-way delay), else the
        smallest arrival-minus-stamp of the telemetry (which hides any constant delay)."""
        offset = self._sync_offset_s
        return self._offset_s if offset is None else offset

    @property
    def _sync_offset_s(self) -> float | None:
        sync = self._sync
        return min(sync)[1] if sync else None  # the exchange with the shortest round trip

    @property
    def round_trip_s(self) -> float:
        """Shortest TIMESYNC round trip of the recent exchanges (s; nan before one came back)."""
        return min(self._sync)[0] if self._sync else math.nan

    def _send_timesync(self, now_unix: float) -> None:
        ts1 = int(now_unix * 1e9)
        if len(self._sync_sent) > 16:  # replies that never came
            self._sync_sent.clear()
        self._sync_sent[ts1] = now_unix
        self._send(ml.MAVLink_timesync_message(0, ts1))

    def _timesync_reply(self, tc1: int, ts1: int, t_unix: float) -> None:
        """A TIMESYNC answer to one of ours: offset = our time at the midpoint minus theirs."""
        sent = self._sync_sent.pop(ts1, None)
        if tc1 <= 0 or sent is None:
            return
        rtt = t_unix - sent
        if not 0.0 <= rtt < TIMESYNC_MAX_RTT_S:
            return
        self._sync.append((rtt, sent + 0.5 * rtt - tc1 * 1e-9))

    # ---- sending -------------------------------------------------------------------------------
    def _send(self, msg: ml.MAVLink_message) -> None:
        if self._mav is None:
            return
        with self._send_lock:
            try:
                self._mav.send(msg)
            except Exception:  # noqa: BLE001 - a send failure is not fatal to the loop
                return
            self.frames_out += 1

    def _send_accel_frame(self, a_enu: np.ndarray | tuple[float, ...]) -> None:
        """Encode (``encode_accel_setpoint``) and send one acceleration setpoint (ENU m/s^2)."""
        n, e, d = enu_to_ned_scalar(float(a_enu[0]), float(a_enu[1]), float(a_enu[2]))
        mav, w = self._mav, self._writer
        if mav is None or w is None or w.addr is None or self._closed:
            self._last_send_mono_s = time.perf_counter()
            return
        boot_ms = int(time.monotonic() * 1000.0)
        key = self.signing_key
        with self._send_lock:
            if key is None:
                buf = encode_accel_setpoint(mav.seq, self._src[0], self._src[1], self.sysid, self.compid, boot_ms, n, e, d)
            else:
                buf = encode_accel_setpoint_signed(mav.seq, self._src[0], self._src[1], self.sysid, self.compid, boot_ms,
                                                   n, e, d, key, self.link_id, self._sclock.next())
            mav.seq = (mav.seq + 1) & 0xFF
            try:
                w.sock.sendto(buf, w.addr)
                self.frames_out += 1
            except OSError:
                pass
        self._last_send_mono_s = time.perf_counter()
        if w.hook is not None:
            try:
                w.hook("out", buf, self.sysid, time.time())
            except Exception:  # noqa: BLE001
                pass

    def _service(self, now: float) -> None:
        """Hub callback, at least every 25 ms: GCS heartbeat at 1 Hz; the setpoint keep-alive
        (the caller's last setpoint re-sent when none went out for 50 ms; the hold setpoint
        instead after ``HOLD_AFTER_SILENCE_S`` without a new one)."""
        if self._closed:
            return
        if now >= self._next_hb and self._writer is not None and self._writer.addr is not None:
            self._send(ml.MAVLink_heartbeat_message(ml.MAV_TYPE_GCS, ml.MAV_AUTOPILOT_INVALID, 0, 0, ml.MAV_STATE_ACTIVE, 3))
            self._next_hb = now + 1.0
        if now >= self._next_sync and self._writer is not None and self._writer.addr is not None:
            self._send_timesync(time.time())
            self._next_sync = now + (TIMESYNC_PERIOD_S if len(self._sync) >= 3 else 0.2)
        if not self._streaming or now - self._last_send_mono_s < DEFAULT_STREAM_PERIOD_S:
            return
        sp = self._setpoint
        yield_after = self.keepalive_yield_after_s
        if sp is not None and yield_after is not None and now - self._setpoint_mono_s > yield_after:
            return  # the keep-alive process owns the silence (cduuf_mav.gcs.keepalive)
        if sp is None or now - self._setpoint_mono_s > HOLD_AFTER_SILENCE_S:
            smp = self._sample
            sp = hold_accel_enu(None if smp is None else smp.velocity_enu_mps, self.accel_limit_mps2)
        self._send_accel_frame(sp)

    def _command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self._send(ml.MAVLink_command_long_message(self.sysid, self.compid, command, 0, *p[:7]))

    def _command_wait(self, command: int, params: Sequence[float], timeout_s: float, what: str) -> int:
        """Send COMMAND_LONG, re-sent every 0.5 s (confirmation counting up) until an ack or
        ``timeout_s``; returns MAV_RESULT. Raises LinkTimeout."""
        deadline = time.perf_counter() + timeout_s
        with self._cond:
            self._acks.pop(command, None)
        confirmation = 0
        while True:
            p = list(params) + [0.0] * (7 - len(params))
            self._send(ml.MAVLink_command_long_message(self.sysid, self.compid, command, confirmation, *p[:7]))
            resend_at = min(deadline, time.perf_counter() + 0.5)
            with self._cond:
                while command not in self._acks:
                    left = resend_at - time.perf_counter()
                    if left <= 0:
                        break
                    self._cond.wait(left)
                if command in self._acks:
                    result = self._acks.pop(command)
                    if result != ml.MAV_RESULT_IN_PROGRESS:
                        return result
            if time.perf_counter() >= deadline:
                raise LinkTimeout(f"UAV {self.uav_id}: no answer to {what} within {timeout_s:.1f} s")
            confirmation = min(confirmation + 1, 255)

    # ---- parameters ----------------------------------------------------------------------------
    def read_params(self, names: Sequence[str], timeout_s: float = 5.0) -> dict[str, float]:
        wanted = list(dict.fromkeys(names))
        deadline = time.perf_counter() + timeout_s
        with self._cond:
            for n in wanted:
                self._params.pop(n, None)
        while True:
            with self._cond:
                missing = [n for n in wanted if n not in self._params]
            if not missing:
                break
            for n in missing:
                self._send(ml.MAVLink_param_request_read_message(self.sysid, self.compid, n.encode("ascii"), -1))
            resend_at = min(deadline, time.perf_counter() + 0.5)
            with self._cond:
                while any(n not in self._params for n in missing):
                    left = resend_at - time.perf_counter()
                    if left <= 0:
                        break
                    self._cond.wait(left)
            if time.perf_counter() >= deadline:
                break
        with self._cond:
            return {n: self._params[n] for n in wanted if n in self._params}

    # ---- commands ----------------------------------------------------------------------------
    def start_hold_stream(self) -> None:
        self._setpoint = None
        self._streaming = True

    def arm(self, timeout_s: float = 5.0) -> None:
        r = self._command_wait(ml.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), timeout_s, "arm")
        if r != ml.MAV_RESULT_ACCEPTED:
            raise CommandDenied(f"UAV {self.uav_id}: arm denied (MAV_RESULT {r})")
        self._wait_status(lambda s: s.armed, timeout_s, "armed state in the heartbeat")

    def start_offboard(self, timeout_s: float = 5.0) -> None:
        if not self._streaming:
            self.start_hold_stream()
        deadline = time.perf_counter() + timeout_s
        while True:
            r = self._command_wait(
                ml.MAV_CMD_DO_SET_MODE,
                (float(ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | ml.MAV_MODE_FLAG_SAFETY_ARMED), float(MAIN_OFFBOARD)),
                max(0.5, deadline - time.perf_counter()), "offboard mode change",
            )
            if r == ml.MAV_RESULT_ACCEPTED:
                break
            if r == ml.MAV_RESULT_TEMPORARILY_REJECTED and time.perf_counter() + 0.3 < deadline:
                time.sleep(0.3)  # PX4 wants a setpoint stream first: keep streaming and retry
                continue
            raise CommandDenied(f"UAV {self.uav_id}: offboard denied (MAV_RESULT {r})")
        self._wait_status(lambda s: s.offboard, max(0.5, deadline - time.perf_counter()), "offboard mode in the heartbeat")

    def keepalive_endpoint(self) -> Endpoint | None:
        """Where the keep-alive process sends this UAV's setpoints from and to (this link's
        socket and the vehicle's address), None before the vehicle was heard."""
        from cduuf_mav.gcs.keepalive import Endpoint

        w = self._writer
        if w is None or w.addr is None or self._sock is None or self._closed:
            return None
        return Endpoint(self._sock.fileno(), (str(w.addr[0]), int(w.addr[1])), self.sysid, self.compid, self._src)

    def request_offboard(self) -> bool:
        if self._closed or self._mav is None:
            return False
        if not self._streaming or time.perf_counter() - self._setpoint_mono_s > 0.1:
            self.start_hold_stream()  # an old setpoint is not repeated: the hold setpoint streams
        self._command(ml.MAV_CMD_DO_SET_MODE, float(ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | ml.MAV_MODE_FLAG_SAFETY_ARMED),
                      float(MAIN_OFFBOARD))
        return True

    def _wait_status(self, pred: Callable[[VehicleStatus], bool], timeout_s: float, what: str) -> None:
        deadline = time.perf_counter() + timeout_s
        with self._cond:
            while not pred(self._status):
                left = deadline - time.perf_counter()
                if left <= 0:
                    raise LinkTimeout(f"UAV {self.uav_id}: no {what} within {timeout_s:.1f} s")
                self._cond.wait(min(left, 0.1))

    def send_accel_enu(self, accel_enu_mps2: np.ndarray | tuple[float, ...]) -> float:
        a = accel_enu_mps2 if type(accel_enu_mps2) is tuple else np.asarray(accel_enu_mps2, dtype=float).reshape(3)
        self._setpoint = a
        self._setpoint_mono_s = time.perf_counter()
        self._streaming = True
        self._send_accel_frame(a)
        return self._last_send_mono_s

    def land(self, timeout_s: float = 2.0) -> bool:
        self._streaming = False
        nan = math.nan
        try:
            r = self._command_wait(ml.MAV_CMD_NAV_LAND, (nan, nan, nan, nan, nan, nan, nan), timeout_s, "land")
        except LinkTimeout:
            return False
        return r == ml.MAV_RESULT_ACCEPTED

    def disarm(self, timeout_s: float = 2.0) -> bool:
        self._streaming = False
        try:
            r = self._command_wait(ml.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), timeout_s, "disarm")
        except LinkTimeout:
            return False
        return r == ml.MAV_RESULT_ACCEPTED


_HANDLED_IDS = frozenset(PymavlinkLink.HANDLERS)
_LPN_ID = LOCAL_POSITION_NED.msgid
_LPN_DECODE = LOCAL_POSITION_NED.decode
