"""MAVLink 2 message signing for the fleet's links (docs/security.md).

The wire format is the MAVLink 2 signing specification's (mavlink.io, *Message Signing*): a
signed frame has bit 0x01 of its incompatibility flags set (the header, and so the CRC, carry
it) and 13 more bytes after the CRC: the link id (1 byte), a 48-bit little-endian timestamp in
10 microsecond units since 2015-01-01 00:00 GMT, and the first 6 bytes of
``sha256(secret_key + header + payload + crc + link_id + timestamp)``. The same bytes
pymavlink's ``MAVLink.signing`` gives (tested byte for byte).

What is here, used by the emulator (``sitl/``), the ground station's pymavlink link and its
keep-alive, ``cduuf bridge`` and ``cduuf replay --live``:

- :class:`SigningKey`: the fleet's 32-byte secret, read from a key file that only its owner may
  read (:func:`load_key`; :func:`new_key_file` writes one, mode 0600). Its ``repr`` and
  ``key_id`` never show the secret.
- :class:`SigningClock`: a process's sending timestamp, from the wall clock, strictly
  increasing (``next``), and raised to the newest timestamp accepted from a peer (``observe``,
  the specification's rule), so frames sent later always carry a later timestamp.
- :class:`Verifier`: the receiving side's rules, per logical stream (system id, component id,
  link id), counted by kind:

  * a signed frame whose signature does not match: ``bad_signature``;
  * not newer than the last accepted frame of its stream (the same bytes sent again, or any
    older frame): ``replayed``;
  * the first frame of a stream more than 1 minute behind our timestamp (the specification's
    rule), or older than this receiver's start minus ``NEW_STREAM_GRACE_S`` (our addition: frames
    recorded before a restart cannot be replayed into the restarted process): ``old_stream``;
  * more than 1 minute ahead of our timestamp (our addition, not in the specification, which
    bounds only the past: a peer with a wrong clock cannot drag every receiver's timestamp
    ahead; the peers' clocks must agree within a minute): ``future``;
  * unsigned (MAVLink 1, or MAVLink 2 without the flag): ``unsigned``, except the messages PX4
    accepts unsigned with signing on (``mavlink_sign_control.cpp``: RADIO_STATUS, ADSB_VEHICLE,
    COLLISION), counted as ``unsigned_allowed``.

  The signature is checked before the stream's timestamp is updated (pymavlink updates it
  first, so a forged frame with a high timestamp would block the real stream). With a
  ``reorder_window_s`` (the ground station's links: ``REORDER_WINDOW_S``; the emulator keeps
  PX4's strict rule) a frame up to that much older than its stream's newest is accepted once
  (each timestamp at most once: the same frame twice is still ``replayed``), so a transport
  that reorders datagrams does not cost the older of two back-to-back frames. Failed frames of
  PX4's unsigned exceptions are accepted as PX4's C library does.
- :class:`ClockSigning`: pymavlink's signing state with its timestamp on a :class:`SigningClock`,
  so frames pymavlink packs and frames the hand-written encoders sign share one timestamp.

The signature's byte layout, and signing one encoded frame (``sign_frame``), are
:mod:`cduuf_mav.mavlink_wire.signature`'s.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as ml

from cduuf_mav.mavlink_wire.frame import IFLAG_SIGNED, MAGIC_V1, MAGIC_V2

MAVLINK_EPOCH_UNIX_S = 1420070400
"""2015-01-01 00:00:00 GMT, the signing timestamps' origin, as Unix time."""
TICKS_PER_S = 100_000
"""Signing timestamps count 10 microsecond units."""
WINDOW_TICKS = 60 * TICKS_PER_S
"""One minute (the specification's 6,000,000): how far behind our timestamp a new stream may be
(and, our addition, how far ahead of it any frame may be)."""
NEW_STREAM_GRACE_S = 5.0
"""A stream first seen may be at most this much older than this receiver's start (s)."""
KEY_BYTES = 32
PX4_UNSIGNED_OK = frozenset({ml.MAVLINK_MSG_ID_RADIO_STATUS, ml.MAVLINK_MSG_ID_ADSB_VEHICLE,
                             ml.MAVLINK_MSG_ID_COLLISION})
"""What PX4 accepts unsigned when signing is on (``mavlink_sign_control.cpp``)."""
REORDER_WINDOW_S = 0.5
"""The ground station's reorder window (s): jitter of up to this reorders no frame away."""
MAX_STREAMS = 1024
"""Streams remembered per receiver (only correctly signed frames create one)."""

# link ids, one per kind of sender, so that no two senders of one system/component share a
# stream (the timestamp rule is per (system, component, link id))
LINK_ID_VEHICLE_API = 0
LINK_ID_VEHICLE_GCS = 1
LINK_ID_GCS = 1
LINK_ID_KEEPALIVE = 2
LINK_ID_REPLAY = 3
LINK_ID_BRIDGE = 4

REJECT_KINDS = ("unsigned", "bad_signature", "replayed", "old_stream", "future")
"""Why a verifier refused a frame (:meth:`Verifier.check`)."""
NOT_REFUSED = ("signed_ok", "unsigned_allowed", "reordered_ok", "before_bind")
"""Counters of the security reports that count frames accepted (or, ``before_bind``, the
vehicle's own telemetry before its first heartbeat), not refused ones."""

_TS = struct.Struct("<IH")
_compare = hmac.compare_digest
_KEY_ID_DOMAIN = b"cduuf-mav signing key id\x00"


class SigningKeyError(ValueError):
    """A key file that cannot be used (missing, readable by others, wrong length); the message
    says which and what to do."""


class SigningKey:
    """The fleet's 32-byte secret. ``repr``/``str`` show only ``key_id`` (a hash of the secret
    in its own domain, safe to log and to record); the secret is ``secret``."""

    __slots__ = ("secret", "path", "_h0", "key_id")

    def __init__(self, secret: bytes, path: str | None = None) -> None:
        if len(secret) != KEY_BYTES:
            raise SigningKeyError(f"a signing key has {KEY_BYTES} bytes, got {len(secret)}")
        if not any(secret):
            raise SigningKeyError("an all-zero signing key means 'signing off' to PX4: make a new key (cduuf keys new FILE)")
        self.secret = bytes(secret)
        self.path = path
        self._h0 = hashlib.sha256(self.secret)
        self.key_id = hashlib.sha256(_KEY_ID_DOMAIN + self.secret).hexdigest()[:12]

    def mac(self, data: bytes | bytearray | memoryview) -> bytes:
        """The 6-byte signature of ``data`` (a frame up to and including its timestamp)."""
        h = self._h0.copy()
        h.update(data)
        return h.digest()[:6]

    def __repr__(self) -> str:
        return f"SigningKey(key_id={self.key_id})"

    __str__ = __repr__

    def __reduce__(self) -> Any:  # never pickled (a spec dump, a multiprocessing argument)
        raise TypeError("a SigningKey is not picklable: pass the key file's path")


def new_key_file(path: str | Path, fmt: str = "hex", force: bool = False) -> SigningKey:
    """Write a new random key (``secrets.token_bytes``) to ``path``, mode 0600: 64 hex digits and
    a newline (``fmt="hex"``) or the 32 raw bytes (``"raw"``). Refuses an existing file unless
    ``force``. Returns the key."""
    if fmt not in ("hex", "raw"):
        raise SigningKeyError(f"unknown key format {fmt!r}: hex or raw")
    p = Path(path)
    secret = secrets.token_bytes(KEY_BYTES)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL) | getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError:
        raise SigningKeyError(f"{p} exists: not overwritten (--force replaces it)") from None
    except OSError as exc:
        raise SigningKeyError(f"cannot create {p}: {exc.strerror}") from None
    try:
        os.fchmod(fd, 0o600)  # a replaced file keeps its old mode otherwise
        data = secret if fmt == "raw" else (secret.hex() + "\n").encode()
        os.write(fd, data)
    finally:
        os.close(fd)
    return SigningKey(secret, str(p))


def load_key(path: str | Path) -> SigningKey:
    """The key in ``path``: 32 raw bytes, or 64 hex digits (surrounding whitespace allowed).
    Refused with a :class:`SigningKeyError` naming the file when it is not a regular file, when
    its group or others may read or write it, or when it does not hold exactly one key."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY)
    except OSError as exc:
        raise SigningKeyError(f"signing key {p}: {exc.strerror} (make one: cduuf keys new {p})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise SigningKeyError(f"signing key {p}: not a regular file")
        mode = stat.S_IMODE(st.st_mode)
        if mode & 0o077:
            raise SigningKeyError(f"signing key {p}: mode {mode:04o} lets group or others read or write it; "
                                  f"chmod 600 {p} (and make a new key if others may have read it)")
        data = os.read(fd, 4097)
    finally:
        os.close(fd)
    if len(data) == KEY_BYTES:
        return SigningKey(data, str(p))
    text = data.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            secret = bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            secret = b""
        if secret:
            return SigningKey(secret, str(p))
    raise SigningKeyError(f"signing key {p}: expected {KEY_BYTES} raw bytes or {2 * KEY_BYTES} hex digits, "
                          f"got {len(data)} bytes that are neither")


def ticks_now(clock: Callable[[], float] = time.time) -> int:
    """The current signing timestamp of the wall clock (10 us units since 2015-01-01)."""
    return int((clock() - MAVLINK_EPOCH_UNIX_S) * TICKS_PER_S)


class SigningClock:
    """A sender's timestamp: ``next()`` is the wall clock in 10 us units, but always at least one
    more than the timestamp it gave before and not below any timestamp ``observe``d (accepted
    from a peer). One per process (:func:`process_clock`): the frames a process sends are then in
    one increasing order whatever link they leave on."""

    def __init__(self, clock: Callable[[], float] = time.time) -> None:
        self._clock = clock
        self._next = 0
        self._lock = threading.Lock()

    def next(self) -> int:
        with self._lock:
            t = ticks_now(self._clock)
            if t < self._next:
                t = self._next
            self._next = t + 1
            return t

    def current(self) -> int:
        """The timestamp ``next`` would give now (not used up)."""
        return max(self._next, ticks_now(self._clock))

    def observe(self, timestamp: int) -> None:
        """A correctly signed frame with ``timestamp`` was accepted: ours goes past it."""
        self.raise_next(timestamp + 1)

    def raise_next(self, timestamp: int) -> None:
        """The next timestamp given is at least ``timestamp``."""
        with self._lock:
            if timestamp > self._next:
                self._next = int(timestamp)

    def now(self) -> int:
        return ticks_now(self._clock)


_PROCESS_CLOCK: SigningClock | None = None


def process_clock() -> SigningClock:
    """This process's :class:`SigningClock`."""
    global _PROCESS_CLOCK
    if _PROCESS_CLOCK is None:
        _PROCESS_CLOCK = SigningClock()
    return _PROCESS_CLOCK


class ClockSigning(ml.MAVLinkSigning):
    """pymavlink's signing state (``MAVLink.signing``) signing every frame it packs with ``key``
    on ``link_id``, its timestamp read from and written to a :class:`SigningClock`. Receiving is
    not pymavlink's job here (a :class:`Verifier` checks frames before they are parsed), so give
    a parser its own ``MAVLink`` object without signing."""

    def __init__(self, key: SigningKey, clock: SigningClock, link_id: int) -> None:
        self._sclock = clock
        super().__init__()
        self.secret_key = key.secret
        self.sign_outgoing = True
        self.link_id = int(link_id) & 0xFF

    @property
    def timestamp(self) -> int:
        return self._sclock.current()

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        # pymavlink's sign_packet does timestamp += 1 after using it: the next one is past it
        self._sclock.raise_next(value)


def install_signing(mav: Any, key: SigningKey | None, clock: SigningClock | None = None,
                    link_id: int = LINK_ID_GCS, verify_incoming: bool = False) -> None:
    """Make a pymavlink ``MAVLink`` object sign what it sends (``key`` None: leave it unsigned).
    ``verify_incoming``: let pymavlink also check what it parses (unsigned frames refused but
    PX4's exceptions; a refused frame parses as BAD_DATA with robust parsing, and is counted in
    ``mav.signing``'s ``badsig_count`` / ``reject_count``). Its rules are the specification's
    (new streams up to 1 minute old; no future bound), its order not ours: it records a
    stream's timestamp before checking the signature. The ground station and the emulator
    check frames with a :class:`Verifier` instead; ``cduuf bridge`` uses this."""
    if key is not None:
        mav.signing = ClockSigning(key, clock or process_clock(), link_id)
        if verify_incoming:
            mav.signing.allow_unsigned_callback = lambda _mav, msgid: msgid in PX4_UNSIGNED_OK


class Verifier:
    """The receiving side of signing (see the module docstring): ``check(frame)`` returns None
    for a frame to accept, else the reason it is refused (one of ``REJECT_KINDS``); ``counts``
    has every outcome. ``allow_unsigned``: message ids accepted without a signature."""

    def __init__(self, key: SigningKey, clock: SigningClock | None = None,
                 allow_unsigned: frozenset[int] = PX4_UNSIGNED_OK, reorder_window_s: float = 0.0) -> None:
        self.key = key
        self.clock = clock or process_clock()
        self.allow_unsigned = allow_unsigned
        self.streams: dict[tuple[int, int, int], int] = {}
        self.reorder_window = int(max(0.0, reorder_window_s) * TICKS_PER_S)
        """0: the specification's rule (and PX4's), a frame not newer than its stream's newest is
        refused. > 0 (ticks): a frame up to this much older than the newest is still accepted
        once (the anti-replay window of IPsec / DTLS): each timestamp of a stream is accepted at
        most once, so the same frame twice is still refused, but a transport that reorders
        (independent jitter on back-to-back datagrams) does not lose the older of two frames."""
        self._seen: dict[tuple[int, int, int], set[int]] = {}
        self.t_start = self.clock.now()
        self._oldest_new = self.t_start - int(NEW_STREAM_GRACE_S * TICKS_PER_S)
        self._h0 = key._h0
        self.counts: dict[str, int] = {"signed_ok": 0, "unsigned_allowed": 0, "reordered_ok": 0,
                                       **{k: 0 for k in REJECT_KINDS}}

    def check(self, frame: bytes | bytearray | memoryview) -> str | None:
        c = self.counts
        if frame[0] == MAGIC_V2:
            n = frame[1]
            if frame[2] & IFLAG_SIGNED:
                why = self._check_signed(frame, n)
                if why is None:
                    c["signed_ok"] += 1
                    return None
                # PX4 (the C library): a frame failing the checks is still accepted when its
                # message is one accepted unsigned
                if (frame[7] | frame[8] << 8 | frame[9] << 16) in self.allow_unsigned:
                    c["unsigned_allowed"] += 1
                    return None
                c[why] += 1
                return why
            msgid = frame[7] | frame[8] << 8 | frame[9] << 16
        elif frame[0] == MAGIC_V1:
            msgid = frame[5]
        else:
            c["bad_signature"] += 1
            return "bad_signature"
        if msgid in self.allow_unsigned:
            c["unsigned_allowed"] += 1
            return None
        c["unsigned"] += 1
        return "unsigned"

    def _check_signed(self, frame: bytes | bytearray | memoryview, n: int) -> str | None:
        if len(frame) != 25 + n:
            return "bad_signature"
        h = self._h0.copy()
        h.update(frame[:-6])
        if not _compare(h.digest()[:6], frame[-6:]):
            return "bad_signature"
        lo, hi = _TS.unpack_from(frame, len(frame) - 12)
        ts = lo | hi << 32
        clock = self.clock
        ours = max(clock._next, int((clock._clock() - MAVLINK_EPOCH_UNIX_S) * TICKS_PER_S))
        if ts > ours + WINDOW_TICKS:
            return "future"
        stream = (frame[5], frame[6], frame[-13])
        last = self.streams.get(stream)
        win = self.reorder_window
        if last is not None:
            if ts <= last:
                if not win or ts <= last - win:
                    return "replayed"
                seen = self._seen[stream]
                if ts in seen:
                    return "replayed"
                seen.add(ts)  # late, but never seen: accepted once
                self.counts["reordered_ok"] += 1
                return None
        elif ts < ours - WINDOW_TICKS or ts < self._oldest_new:
            return "old_stream"
        elif len(self.streams) >= MAX_STREAMS:
            old = next(iter(self.streams))
            self.streams.pop(old)
            self._seen.pop(old, None)
        self.streams[stream] = ts
        if win:
            seen = self._seen.setdefault(stream, set())
            seen.add(ts)
            if len(seen) > 512:
                floor = ts - win
                self._seen[stream] = {t for t in seen if t > floor}
        if ts >= clock._next:
            clock.observe(ts)
        return None
