"""MAVLink telemetry logs in the ``.tlog`` format of MAVProxy and QGroundControl.

A ``.tlog`` is a flat sequence of records, each an 8-byte big-endian unsigned integer (the
wall-clock time the frame was seen, microseconds since the Unix epoch) followed by one raw
MAVLink 1 (``0xFE``) or MAVLink 2 (``0xFD``) frame, nothing else: no file header. pymavlink's
``mavutil.mavlink_connection("x.tlog")`` and ``mavlogdump.py`` read it.

:class:`TlogWriter` writes one record per frame (a datagram holding several frames is split).
:func:`read_tlog` is a tolerant reader: it checks every frame's CRC, re-synchronises after
corrupt bytes, and reports what it found (gaps, clock jumps, duplicated, out-of-order, lost,
truncated and corrupt frames) alongside every frame it could read.
"""

from __future__ import annotations

import struct
from collections import Counter, deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Literal

from pymavlink.dialects.v20 import ardupilotmega as _dialect

from cduuf_mav.mavlink_wire.crc import crc_ok
from cduuf_mav.mavlink_wire.frame import (
    MAGIC_V1,
    MAGIC_V2,
    V1_OVERHEAD,
    FrameHeader,
    frame_length,
    parse_header,
    split_frames,
)

_TS = struct.Struct(">Q")

IssueKind = Literal[
    "truncated", "corrupt", "bad_crc", "unknown_message", "duplicate", "out_of_order",
    "clock_jump", "gap", "lost",
]


class TlogError(ValueError):
    """A ``.tlog`` that cannot be read as asked. ``result`` holds what could be read."""

    def __init__(self, message: str, result: TlogReadResult | None = None) -> None:
        super().__init__(message)
        self.result = result


# ---- writing -----------------------------------------------------------------------------


class TlogWriter:
    """Appends ``(timestamp, frame)`` records to a ``.tlog``. Not thread-safe on its own (the
    :class:`~cduuf_mav.recording.recorder.Recorder` serialises calls)."""

    def __init__(self, path: str | Path, buffer_bytes: int = 1 << 16) -> None:
        self.path = Path(path)
        self._f: BinaryIO = open(self.path, "ab", buffering=buffer_bytes)  # noqa: SIM115 - the writer owns it; closed in close()
        self.frames_written = 0
        self.junk_bytes = 0

    def write(self, data: bytes | bytearray | memoryview, time_us: int) -> int:
        """Write every MAVLink frame in ``data`` (one datagram) stamped ``time_us`` (microseconds
        since the Unix epoch). Bytes that are not part of a frame are dropped and counted in
        ``junk_bytes``. Returns the number of frames written."""
        frames, junk = split_frames(data)
        self.junk_bytes += junk
        ts = _TS.pack(max(0, int(time_us)))
        for fr in frames:
            self._f.write(ts)
            self._f.write(fr)
        self.frames_written += len(frames)
        return len(frames)

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---- reading -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class TlogFrame:
    """One frame read from a ``.tlog``.

    ``t_us`` is the timestamp as written; ``t_mono_us`` is the same on a repaired, monotone
    time base (clock jumps removed, see :func:`read_tlog`), the one replay uses."""

    t_us: int
    t_mono_us: int
    offset: int
    data: bytes
    header: FrameHeader
    crc_checked: bool

    @property
    def t_s(self) -> float:
        """Monotone time base in seconds (Unix epoch of the first frame's clock)."""
        return self.t_mono_us * 1e-6


@dataclass(frozen=True, slots=True)
class TlogIssue:
    """Something the reader found and handled. ``offset`` is a byte offset in the file."""

    kind: IssueKind
    offset: int
    t_us: int | None
    message: str


@dataclass
class TlogReadResult:
    """Every frame that could be read (in time order of the repaired time base) and every issue."""

    path: str
    frames: list[TlogFrame] = field(default_factory=list)
    issues: list[TlogIssue] = field(default_factory=list)
    size_bytes: int = 0
    bytes_used: int = 0

    def counts(self) -> dict[str, int]:
        """Issue counts by kind (``lost`` counts frames missing by sequence number)."""
        c: Counter[str] = Counter()
        for i in self.issues:
            if i.kind == "lost":
                c["lost"] += int(i.message.split(" ", 1)[0])
            else:
                c[i.kind] += 1
        return dict(c)

    @property
    def truncated(self) -> bool:
        return any(i.kind == "truncated" for i in self.issues)

    @property
    def corrupt(self) -> bool:
        return any(i.kind in ("corrupt", "bad_crc") for i in self.issues)

    @property
    def duration_s(self) -> float:
        if not self.frames:
            return 0.0
        return (self.frames[-1].t_mono_us - self.frames[0].t_mono_us) * 1e-6

    def summary(self) -> str:
        """One line: frames read, bytes, and issue counts."""
        c = self.counts()
        parts = ", ".join(f"{k} {v}" for k, v in sorted(c.items())) or "no issues"
        return (
            f"{self.path}: {len(self.frames)} frames, {self.duration_s:.1f} s, "
            f"{self.bytes_used}/{self.size_bytes} bytes used; {parts}"
        )

    def decode(self, frame: TlogFrame) -> _dialect.MAVLink_message | None:
        """The frame as a pymavlink message (``ardupilotmega`` dialect), or None if it cannot be
        decoded (unknown message id)."""
        return decode_frame(frame.data)


_decoder = _dialect.MAVLink(None)
_decoder.robust_parsing = True


def decode_frame(data: bytes) -> _dialect.MAVLink_message | None:
    """Decode one raw frame with pymavlink (``ardupilotmega`` dialect); None when undecodable."""
    try:
        return _decoder.decode(bytearray(data))
    except Exception:  # noqa: BLE001 - pymavlink raises bare MAVError/struct.error
        return None


def iter_records(data: bytes) -> Iterator[tuple[int, int, int]]:
    """Yield ``(offset, time_us, frame_len)`` of every well-formed record, trusting headers
    (no CRC check, no resync). Stops at the first malformed record. For fast tools."""
    pos, n = 0, len(data)
    while pos + 8 < n:
        length = frame_length(data, pos + 8)
        if length < 0 or pos + 8 + length > n:
            return
        yield pos, _TS.unpack_from(data, pos)[0], length
        pos += 8 + length


def read_tlog(
    path: str | Path,
    *,
    gap_s: float = 2.0,
    reorder_window_s: float = 1.0,
    forward_jump_s: float = 300.0,
    dedup_window: int = 64,
    strict: bool = False,
) -> TlogReadResult:
    """Read a ``.tlog`` tolerantly.

    - A frame whose CRC fails, or bytes that are not a record, are skipped: the reader scans
      forward for the next record whose header and CRC check out (``corrupt``/``bad_crc``).
    - A record cut short at the end of the file is ``truncated``; everything before it is kept.
    - The same frame seen again among the last ``dedup_window`` frames is a ``duplicate`` and
      dropped (e.g. a frame logged from two links).
    - A timestamp earlier than the previous one by at most ``reorder_window_s`` is
      ``out_of_order``; the frame is kept and the result is sorted by time.
    - A step back by more than ``reorder_window_s``, or forward by more than ``forward_jump_s``,
      is a ``clock_jump``: later timestamps are shifted so the step becomes zero on the monotone
      time base ``t_mono_us``.
    - A system silent for more than ``gap_s`` is a ``gap``; missing sequence numbers per
      (sysid, compid) are ``lost``. Frames of message ids outside the dialect are kept
      (``unknown_message``, reported once per id) with ``crc_checked`` False.

    With ``strict`` a truncated or corrupt file raises :class:`TlogError` (its ``result`` is
    the partial read). Times in microseconds since the Unix epoch unless named ``_s``.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise TlogError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    res = TlogReadResult(path=str(p), size_bytes=len(data))
    issues = res.issues
    n = len(data)
    pos = 0
    prev_t: int | None = None
    offset_us = 0  # added to raw timestamps to get the monotone base
    last_mono: int | None = None
    recent: deque[tuple[int, bytes]] = deque(maxlen=dedup_window)
    recent_set: Counter[tuple[int, bytes]] = Counter()
    last_seen: dict[int, int] = {}
    last_seq: dict[tuple[int, int], int] = {}
    lost: dict[tuple[int, int], int] = {}
    unknown_ids: set[int] = set()
    raw_frames: list[TlogFrame] = []
    reorder_us = int(reorder_window_s * 1e6)
    fwd_us = int(forward_jump_s * 1e6)
    gap_us = int(gap_s * 1e6)

    def plausible(t: int) -> bool:
        return prev_t is None or -86_400_000_000 < t - prev_t < 86_400_000_000

    def try_record(at: int) -> tuple[str, int]:
        """('ok'|'truncated'|'bad'|'bad_crc', frame_len) for a record at ``at``."""
        if at + 8 >= n:
            return "truncated", 0
        length = frame_length(data, at + 8)
        if length < 0:
            magic_ok = data[at + 8] in (MAGIC_V1, MAGIC_V2)
            return ("truncated", 0) if magic_ok else ("bad", 0)
        if at + 8 + length > n:
            return "truncated", length
        ok = crc_ok(memoryview(data)[at + 8 : at + 8 + length])
        if ok is False:
            return "bad_crc", length
        return "ok", length

    def synced(q: int) -> bool:
        """A record at ``q`` that checks out: known message, CRC ok, and a plausible time or a
        second valid record right after it (so that a real clock jump is not taken for noise)."""
        st, ln = try_record(q)
        if st != "ok" or not crc_ok(memoryview(data)[q + 8 : q + 8 + ln]):
            return False
        if plausible(_TS.unpack_from(data, q)[0]):
            return True
        nxt = q + 8 + ln
        return nxt >= n or try_record(nxt)[0] == "ok"

    def resync(start: int) -> int | None:
        q = start
        while q + 8 + V1_OVERHEAD <= n:  # room for the shortest frame
            if data[q + 8] in (MAGIC_V1, MAGIC_V2) and synced(q):
                return q
            q += 1
        return None

    while pos < n:
        status, length = try_record(pos)
        if status == "ok":
            pass
        elif status == "truncated" and resync(pos + 1) is None:
            issues.append(TlogIssue("truncated", pos, None, f"last record cut short: {n - pos} bytes at offset {pos} ignored"))
            break
        else:
            # skip to the next offset whose record checks out
            start = pos
            found = resync(pos + 1)
            kind: IssueKind = "bad_crc" if status == "bad_crc" else "corrupt"
            end = found if found is not None else n
            why = "CRC mismatch" if kind == "bad_crc" else "not a tlog record"
            issues.append(TlogIssue(kind, start, None, f"{end - start} bytes skipped at offset {start} ({why})"))
            if found is None:
                break
            pos = found
            continue
        t_raw = _TS.unpack_from(data, pos)[0]
        frame = data[pos + 8 : pos + 8 + length]
        hdr = parse_header(frame)
        checked = hdr.msgid in _dialect.mavlink_map
        if not checked and hdr.msgid not in unknown_ids:
            unknown_ids.add(hdr.msgid)
            issues.append(TlogIssue("unknown_message", pos, t_raw, f"message id {hdr.msgid} not in the dialect (kept, CRC unchecked)"))
        dup_key = (hdr.sysid, frame)
        res.bytes_used += 8 + length
        if recent_set[dup_key]:
            issues.append(TlogIssue("duplicate", pos, t_raw, f"sysid {hdr.sysid} msgid {hdr.msgid} seq {hdr.seq} repeated (dropped)"))
            pos += 8 + length
            continue
        if len(recent) == recent.maxlen:
            old = recent[0]
            recent_set[old] -= 1
            if recent_set[old] <= 0:
                del recent_set[old]
        recent.append(dup_key)
        recent_set[dup_key] += 1
        # clock handling
        if prev_t is not None:
            dt = t_raw - prev_t
            if dt < -reorder_us or dt > fwd_us:
                issues.append(TlogIssue("clock_jump", pos, t_raw, f"timestamp jumps {dt / 1e6:+.3f} s (repaired on the monotone time base)"))
                offset_us = (last_mono if last_mono is not None else 0) - t_raw
            elif dt < 0:
                issues.append(TlogIssue("out_of_order", pos, t_raw, f"timestamp {-dt / 1e6:.3f} s before the previous frame (kept, sorted)"))
        t_mono = t_raw + offset_us
        if prev_t is None or not (-reorder_us <= t_raw - prev_t < 0):
            prev_t = t_raw  # an out-of-order frame does not move the reference back
        last_mono = t_mono if last_mono is None else max(last_mono, t_mono)
        # per-system gap and sequence loss
        seen = last_seen.get(hdr.sysid)
        if seen is not None and t_mono - seen > gap_us:
            issues.append(TlogIssue("gap", pos, t_raw, f"sysid {hdr.sysid} silent for {(t_mono - seen) / 1e6:.2f} s"))
        last_seen[hdr.sysid] = max(t_mono, seen or t_mono)
        link = (hdr.sysid, hdr.compid)
        sq = last_seq.get(link)
        if sq is not None:
            step = (hdr.seq - sq) % 256
            if 0 < step < 128:
                lost[link] = lost.get(link, 0) + step - 1
                last_seq[link] = hdr.seq
            elif step >= 128:  # a late frame that was counted missing
                lost[link] = lost.get(link, 0) - 1
        else:
            last_seq[link] = hdr.seq
        raw_frames.append(TlogFrame(t_raw, t_mono, pos, bytes(frame), hdr, checked))
        pos += 8 + length
    for (sysid, compid), k in sorted(lost.items()):
        if k > 0:
            issues.append(TlogIssue("lost", 0, None, f"{k} frames missing by sequence number from sysid {sysid} compid {compid}"))
    raw_frames.sort(key=lambda f: f.t_mono_us)  # stable: equal stamps keep file order
    res.frames = raw_frames
    if strict and (res.truncated or res.corrupt):
        bad = [i for i in issues if i.kind in ("truncated", "corrupt", "bad_crc")]
        raise TlogError(f"{p}: {bad[0].message} ({len(res.frames)} frames readable)", res)
    return res


def write_tlog(path: str | Path, records: Iterable[tuple[int, bytes]]) -> int:
    """Write ``(time_us, datagram)`` pairs to a new ``.tlog``; returns frames written."""
    Path(path).unlink(missing_ok=True)
    with TlogWriter(path) as w:
        return sum(w.write(d, t) for t, d in records)
