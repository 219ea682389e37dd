"""Fast decoders of the telemetry the ground station reads at rate: one CRC check (in C) and one
``struct`` unpack, no pymavlink parser and no message object.

A :class:`FastDecoder` is built from pymavlink's own definition of a message (its payload
layout, field order and CRC_EXTRA), so it cannot drift from the reference; it takes exactly one
MAVLink 2 frame and gives the fields in pymavlink's order, or None for anything it does not
accept (another message, a bad CRC, a frame cut short or followed by bytes, unexpected flags),
which then goes to pymavlink's parser. MAVLink 2 trims trailing zero bytes of a payload: they
are put back, as pymavlink does. Messages with arrays or strings are not supported (pymavlink
reads those).

``FAST_DECODERS`` lists them by message id; every decoder there is checked against pymavlink's
parser in tests/test_mavlink_wire.py (unsigned, signed, trimmed payloads, damaged frames).
"""

from __future__ import annotations

import os
import struct
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as _ml

from cduuf_mav.mavlink_wire.crc import mavlink_crc
from cduuf_mav.mavlink_wire.frame import MAGIC_V2, SIGNATURE_BYTES, V2_OVERHEAD

Fields = tuple[Any, ...]


class FastDecoder:
    """Decoder of one message type (a pymavlink ``MAVLink_*_message`` class; scalar fields only)."""

    __slots__ = ("msgid", "name", "fieldnames", "_extra", "_unpack", "_size", "_lo", "_hi", "_orders")

    def __init__(self, cls: Any) -> None:
        if sum(cls.array_lengths) or any(t == "char" for t in cls.fieldtypes):
            raise ValueError(f"{cls.msgname}: arrays and strings are left to pymavlink")
        self.msgid: int = int(cls.id)
        self.name: str = cls.msgname
        self.fieldnames: tuple[str, ...] = tuple(cls.fieldnames)
        self._extra = int(cls.crc_extra)
        self._unpack = struct.Struct(cls.unpacker.format).unpack
        self._size = cls.unpacker.size
        self._lo, self._hi = self.msgid & 0xFF, self.msgid >> 8
        orders = tuple(cls.orders)
        self._orders = None if orders == tuple(range(len(orders))) else orders

    def decode(self, data: bytes, signed: bool = False) -> tuple[int, int, Fields] | None:
        """(system id, component id, fields in pymavlink's order) when ``data`` is exactly one
        MAVLink 2 frame of this message with a valid CRC, unsigned (``signed`` False) or signed
        (``signed`` True: its signature must have been checked already, by a
        :class:`~cduuf_mav.signing.Verifier`; it is not looked at here); None otherwise."""
        if len(data) < V2_OVERHEAD or data[0] != MAGIC_V2 or data[2] != signed or data[7] != self._lo \
                or (data[8] | data[9] << 8) != self._hi:
            return None
        n = data[1]
        if len(data) != V2_OVERHEAD + n + (SIGNATURE_BYTES if signed else 0) or n > self._size:
            return None
        if mavlink_crc(data[1:10 + n], self._extra) != (data[10 + n] | data[11 + n] << 8):
            return None
        fields = self._unpack(data[10:10 + n] + bytes(self._size - n))
        orders = self._orders
        if orders is not None:
            fields = tuple(fields[k] for k in orders)
        return data[5], data[6], fields


LOCAL_POSITION_NED = FastDecoder(_ml.MAVLink_local_position_ned_message)
"""time_boot_ms, x, y, z (m), vx, vy, vz (m/s), NED about the autopilot's local origin."""

FAST_DECODERS: dict[int, FastDecoder] = {d.msgid: d for d in (LOCAL_POSITION_NED,)}
"""The messages the links decode without pymavlink, by message id."""

