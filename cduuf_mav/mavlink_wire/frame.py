"""MAVLink framing: where a frame starts and ends, and its header fields (MAVLink 1 and 2).

A MAVLink 2 frame is ``0xFD len incompat compat seq sysid compid msgid(3, little-endian)``,
``len`` payload bytes, a 2-byte CRC and, when bit 0x01 of ``incompat`` is set, a 13-byte
signature. A MAVLink 1 frame is ``0xFE len seq sysid compid msgid``, the payload and the CRC.
Nothing here checks a CRC (``crc.py``) or a signature (``cduuf_mav.signing.Verifier``).
"""

from __future__ import annotations

from dataclasses import dataclass

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
IFLAG_SIGNED = 0x01
"""MAVLink 2 incompatibility flag: a 13-byte signature follows the CRC."""
SIGNATURE_BYTES = 13
V1_OVERHEAD = 8  # 6 header bytes + 2 CRC bytes: also the shortest MAVLink 1 frame
V2_HEADER = 10
V2_OVERHEAD = 12  # 10 header bytes + 2 CRC bytes: the shortest MAVLink 2 frame

Buffer = bytes | bytearray | memoryview


def frame_length(data: Buffer, pos: int = 0) -> int:
    """Length in bytes (signature included) of the frame whose header starts at ``data[pos]``,
    or -1 when no magic byte is there or fewer bytes than the shortest frame remain."""
    n = len(data) - pos
    b = data[pos] if n > 0 else -1
    if b == MAGIC_V2 and n >= V2_OVERHEAD:
        return V2_OVERHEAD + data[pos + 1] + (SIGNATURE_BYTES if data[pos + 2] & IFLAG_SIGNED else 0)
    if b == MAGIC_V1 and n >= V1_OVERHEAD:
        return V1_OVERHEAD + data[pos + 1]
    return -1


def next_magic(data: Buffer, start: int) -> int:
    """The index of the first MAVLink magic byte at or after ``start`` (``len(data)``: none)."""
    n = len(data)
    for p in range(start, n):
        if data[p] in (MAGIC_V1, MAGIC_V2):
            return p
    return n


def split_frames(data: Buffer) -> tuple[list[bytes], int]:
    """Split a datagram into whole frames by their headers (no CRC check). Returns the frames and
    the number of bytes that were not part of one (skipped up to the next magic byte)."""
    frames: list[bytes] = []
    pos, junk, n = 0, 0, len(data)
    while pos < n:
        length = frame_length(data, pos)
        if length < 0 or pos + length > n:
            nxt = next_magic(data, pos + 1)
            junk += nxt - pos
            pos = nxt
            continue
        frames.append(bytes(data[pos:pos + length]))
        pos += length
    return frames, junk


@dataclass(frozen=True, slots=True)
class FrameHeader:
    """The routing fields of one frame."""

    version: int
    seq: int
    sysid: int
    compid: int
    msgid: int
    payload_len: int


def parse_header(frame: Buffer) -> FrameHeader:
    """Header fields of a whole frame (MAVLink 2 if it starts with 0xFD, else MAVLink 1)."""
    if frame[0] == MAGIC_V2:
        return FrameHeader(2, frame[4], frame[5], frame[6], frame[7] | frame[8] << 8 | frame[9] << 16, frame[1])
    return FrameHeader(1, frame[2], frame[3], frame[4], frame[5], frame[1])


def msgid(frame: Buffer) -> int:
    """The message id of a frame that starts at ``frame[0]``, or -1 when no complete header is there."""
    n = len(frame)
    if n >= V2_OVERHEAD and frame[0] == MAGIC_V2:
        return frame[7] | frame[8] << 8 | frame[9] << 16
    if n >= V1_OVERHEAD and frame[0] == MAGIC_V1:
        return frame[5]
    return -1


def single_frame_msgid(data: Buffer) -> int:
    """The message id when ``data`` is exactly one MAVLink 2 frame (signed or not, CRC unchecked),
    else -1: a datagram's routing decision without a parser."""
    n = len(data)
    if n < V2_OVERHEAD or data[0] != MAGIC_V2:
        return -1
    if n != V2_OVERHEAD + data[1] + (SIGNATURE_BYTES if data[2] & IFLAG_SIGNED else 0):
        return -1
    return data[7] | data[8] << 8 | data[9] << 16
