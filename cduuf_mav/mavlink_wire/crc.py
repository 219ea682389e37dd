"""MAVLink's checksum: CRC-16/MCRF4XX (pymavlink's ``x25crc``) over the frame after its magic
byte, then the message's CRC_EXTRA (a hash of its definition, from the dialect).

:func:`mavlink_crc` runs in C: the reflected CRC is the CCITT one (``binascii.crc_hqx``) on
bit-reversed bytes, bit-reversed (tested equal to ``x25crc``).
"""

from __future__ import annotations

import binascii
import functools
import os
from types import ModuleType

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as _common

from cduuf_mav.mavlink_wire.frame import MAGIC_V2, V2_HEADER, Buffer

REV8 = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))
"""Each byte with its bits reversed."""


def mavlink_crc(data: bytes, crc_extra: int | None = None) -> int:
    """CRC-16/MCRF4XX of ``data`` (then ``crc_extra`` as one more byte)."""
    if crc_extra is not None:
        data = data + bytes((crc_extra,))
    r = binascii.crc_hqx(data.translate(REV8), 0xFFFF)
    return REV8[r >> 8] | (REV8[r & 0xFF] << 8)


def crc_extra(msgid: int) -> int | None:
    """The CRC_EXTRA of a ``common``-dialect message id (None: not in the dialect)."""
    cls = _common.mavlink_map.get(msgid)
    return None if cls is None else int(cls.crc_extra)


@functools.cache
def _ardupilotmega() -> ModuleType:
    from pymavlink.dialects.v20 import ardupilotmega

    return ardupilotmega


def crc_extra_any(msgid: int) -> int | None:
    """The CRC_EXTRA of a message id of the ``ardupilotmega`` dialect (a superset of ``common``,
    loaded on first use), None when it is not there: what a log reader can check."""
    cls = _ardupilotmega().mavlink_map.get(msgid)
    return None if cls is None else int(cls.crc_extra)


def crc_ok(frame: Buffer) -> bool | None:
    """True/False: the CRC of a whole frame (MAVLink 1 or 2) matches; None: its message id is not
    in the ``ardupilotmega`` dialect, so it cannot be checked."""
    v2 = frame[0] == MAGIC_V2
    mid = frame[7] | frame[8] << 8 | frame[9] << 16 if v2 else frame[5]
    extra = crc_extra_any(mid)
    if extra is None:
        return None
    end = (V2_HEADER if v2 else 6) + frame[1]
    return mavlink_crc(bytes(frame[1:end]), extra) == (frame[end] | frame[end + 1] << 8)
