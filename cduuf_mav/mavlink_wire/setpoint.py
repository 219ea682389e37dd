"""The ground station's setpoint, encoded without a pymavlink message object: one
SET_POSITION_TARGET_LOCAL_NED frame, MAV_FRAME_LOCAL_NED, type_mask 3135 (acceleration only,
MAVSDK's mask for PX4 offboard), acceleration NED m/s^2. The same bytes as pymavlink's encoder,
unsigned and signed (tested byte for byte; its payload truncation never applies: the last
payload byte, the frame, is 1)."""

from __future__ import annotations

import os
import struct
from binascii import crc_hqx

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as _ml

from cduuf_mav.mavlink_wire.crc import REV8
from cduuf_mav.mavlink_wire.frame import IFLAG_SIGNED, MAGIC_V2
from cduuf_mav.mavlink_wire.signature import SIG_HEAD, Mac

ACCEL_TYPE_MASK = 3135
"""SET_POSITION_TARGET_LOCAL_NED type_mask: ignore position, velocity, yaw, yaw rate (MAVSDK's)."""
ACCEL_IGNORE_BITS = 0b111 << 6
"""type_mask bits 6..8: ignore afx, afy, afz (set: the setpoint carries no acceleration)."""
MAV_FRAME_LOCAL_NED = _ml.MAV_FRAME_LOCAL_NED
_SPT_ID = _ml.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
_SPT_CRC_EXTRA = _ml.MAVLink_set_position_target_local_ned_message.crc_extra
_SPT_PAYLOAD_EXTRA = struct.Struct("<I11fHBBBB")
"""time_boot_ms, x y z vx vy vz afx afy afz yaw yaw_rate, mask, sys, comp, frame; then CRC_EXTRA."""
_SPT_LEN = _SPT_PAYLOAD_EXTRA.size - 1
assert _SPT_ID < 256


def encode_accel_setpoint(seq: int, src_system: int, src_component: int, target_system: int, target_component: int,
                          time_boot_ms: int, n: float, e: float, d: float, incompat: int = 0) -> bytes:
    """One MAVLink 2 acceleration setpoint frame (n, e, d m/s^2 NED; ``time_boot_ms`` ms).
    ``incompat`` IFLAG_SIGNED: the frame a signature is then appended to (its CRC covers the flag;
    :func:`encode_accel_setpoint_signed`)."""
    # the payload packed with the CRC_EXTRA byte after it: what the CRC runs over, after the header
    tail = _SPT_PAYLOAD_EXTRA.pack(time_boot_ms & 0xFFFFFFFF, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, n, e, d, 0.0, 0.0,
                                   ACCEL_TYPE_MASK, target_system, target_component, MAV_FRAME_LOCAL_NED, _SPT_CRC_EXTRA)
    head = bytes((MAGIC_V2, _SPT_LEN, incompat, 0, seq & 0xFF, src_system, src_component, _SPT_ID, 0, 0))
    crc = crc_hqx((head[1:] + tail).translate(REV8), 0xFFFF)
    return head + tail[:-1] + bytes((REV8[crc >> 8], REV8[crc & 0xFF]))


def encode_accel_setpoint_signed(seq: int, src_system: int, src_component: int, target_system: int, target_component: int,
                                 time_boot_ms: int, n: float, e: float, d: float, key: Mac, link_id: int,
                                 timestamp: int) -> bytes:
    """:func:`encode_accel_setpoint`'s frame, MAVLink 2 signed with ``key`` on ``link_id`` at
    ``timestamp`` (10 us units since 2015-01-01): the same bytes pymavlink gives with
    ``MAVLink.signing`` set so."""
    body = encode_accel_setpoint(seq, src_system, src_component, target_system, target_component, time_boot_ms,
                                 n, e, d, IFLAG_SIGNED)
    body += SIG_HEAD.pack(link_id & 0xFF, timestamp & 0xFFFFFFFF, (timestamp >> 32) & 0xFFFF)
    return body + key.mac(body)
