"""The MAVLink 2 signature on the wire (mavlink.io, *Message Signing*): after the CRC of a frame
whose incompatibility flags carry 0x01, the link id (1 byte), a 48-bit little-endian timestamp
(10 us units since 2015-01-01 00:00 GMT) and the first 6 bytes of
``sha256(secret + header + payload + crc + link_id + timestamp)``.

The keys, the clocks and the receiving rules are :mod:`cduuf_mav.signing`'s; here is only the
byte layout, for any ``key`` with a ``mac(data) -> 6 bytes`` method (``SigningKey``).
"""

from __future__ import annotations

import struct
from typing import Protocol

from cduuf_mav.mavlink_wire.crc import crc_extra, mavlink_crc
from cduuf_mav.mavlink_wire.frame import IFLAG_SIGNED, MAGIC_V2, V2_HEADER, V2_OVERHEAD, Buffer

SIG_HEAD = struct.Struct("<BIH")
"""Link id, timestamp low 32 bits, high 16 bits."""


class Mac(Protocol):
    """What signs: the 6-byte signature of a frame up to and including its timestamp."""

    def mac(self, data: Buffer) -> bytes: ...


def signature_head(link_id: int, timestamp: int) -> bytes:
    """The 7 bytes between a signed frame's CRC and its signature."""
    return SIG_HEAD.pack(link_id & 0xFF, timestamp & 0xFFFFFFFF, (timestamp >> 32) & 0xFFFF)


def sign_frame(frame: bytes, key: Mac, link_id: int, timestamp: int, extra: int | None = None) -> bytes:
    """``frame`` (one MAVLink 2 frame, signed or not) signed with ``key``: the flag set, the CRC
    recomputed (``extra``: the message's CRC_EXTRA; default the common dialect's), any old
    signature replaced. Raises ValueError for MAVLink 1 or a message id not in the dialect."""
    if len(frame) < V2_OVERHEAD or frame[0] != MAGIC_V2:
        raise ValueError("only MAVLink 2 frames can be signed")
    n = frame[1]
    mid = frame[7] | frame[8] << 8 | frame[9] << 16
    if extra is None:
        extra = crc_extra(mid)
        if extra is None:
            raise ValueError(f"message id {mid} is not in the dialect: its CRC cannot be recomputed")
    body = bytes((MAGIC_V2, n, frame[2] | IFLAG_SIGNED)) + frame[3:V2_HEADER] + frame[V2_HEADER:V2_HEADER + n]
    crc = mavlink_crc(body[1:], extra)
    body += bytes((crc & 0xFF, crc >> 8)) + signature_head(link_id, timestamp)
    return body + key.mac(body)


def signature_timestamp(frame: Buffer) -> int:
    """The 48-bit timestamp of a signed frame."""
    return int.from_bytes(frame[-12:-6], "little")
