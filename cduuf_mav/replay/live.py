"""Re-emit a recorded ``.tlog`` over UDP at recorded pace, so a ground station (QGroundControl,
MAVProxy, another ``cduuf`` process) can watch a past run.

Every frame is sent as its own datagram to ``host:port`` (default 127.0.0.1:14550, where QGC and
MAVProxy listen), at ``speed`` times the recorded pace on the reader's monotone time base
(clock jumps removed, so a jump does not stall the replay).

With a signing key (docs/security.md) every MAVLink 2 frame is signed afresh as it is sent (its
recorded signature, if any, replaced; link id ``LINK_ID_REPLAY``, timestamps from this
process's clock), so a ground station with the fleet's key accepts the replay as a live stream;
without one, frames go out as recorded, and a signing receiver refuses the recorded signed ones
as replayed or too old (what the timestamp rules are for). MAVLink 1 frames and messages
outside the dialect cannot be re-signed: they are skipped and counted (``unsignable``).
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cduuf_mav.recording.tlog import TlogReadResult, read_tlog


@dataclass
class LiveStats:
    frames_sent: int = 0
    bytes_sent: int = 0
    send_errors: int = 0
    wall_time_s: float = 0.0
    recorded_s: float = 0.0
    max_lag_s: float = 0.0
    interrupted: bool = False
    signed: int = 0
    unsignable: int = 0


def parse_hostport(text: str, default_port: int = 14550) -> tuple[str, int]:
    """``HOST:PORT`` (or ``HOST``, or ``:PORT``) -> (host, port); ValueError on bad input."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = text, str(default_port)
    host = host or "127.0.0.1"
    try:
        p = int(port)
    except ValueError as exc:
        raise ValueError(f"--udp {text!r}: port must be a number") from exc
    if not 0 < p < 65536:
        raise ValueError(f"--udp {text!r}: port must be 1..65535")
    return host, p


def emit_live(
    source: str | Path | TlogReadResult,
    host: str = "127.0.0.1",
    port: int = 14550,
    *,
    speed: float = 1.0,
    stop: threading.Event | None = None,
    start_offset_s: float = 0.0,
    exclude_sysids: frozenset[int] | set[int] = frozenset(),
    signing_key: Any = None,
) -> LiveStats:
    """Send every frame of ``source`` (a ``.tlog`` path or a read result) to ``host:port``.

    ``speed``: multiple of recorded pace (<= 0 or inf: as fast as possible). ``stop``: set it to
    end early (the stats say ``interrupted``). A KeyboardInterrupt also ends it cleanly.
    ``exclude_sysids``: frames from these systems are not sent (e.g. the recording ground
    station's own, 245, when another ground station watches). ``signing_key``: a
    :class:`~cduuf_mav.signing.SigningKey` to sign every frame with as it is sent."""
    from cduuf_mav.mavlink_wire.crc import crc_extra
    from cduuf_mav.mavlink_wire.frame import MAGIC_V2
    from cduuf_mav.mavlink_wire.signature import sign_frame
    from cduuf_mav.signing import LINK_ID_REPLAY, process_clock

    tl = source if isinstance(source, TlogReadResult) else read_tlog(source)
    st = LiveStats()
    frames = [f for f in tl.frames if f.header.sysid not in exclude_sysids] if exclude_sysids else tl.frames
    if not frames:
        return st
    st.recorded_s = tl.duration_s
    paced = speed > 0 and speed != float("inf")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    clock = process_clock()
    t0_rec = frames[0].t_mono_us * 1e-6 + start_offset_s
    t0 = time.monotonic()
    try:
        for f in frames:
            t_rec = f.t_mono_us * 1e-6
            if t_rec < t0_rec:
                continue
            if paced:
                due = t0 + (t_rec - t0_rec) / speed
                while True:
                    lag = due - time.monotonic()
                    if lag <= 0:
                        st.max_lag_s = max(st.max_lag_s, -lag)
                        break
                    if stop is not None:
                        if stop.wait(min(lag, 0.2)):
                            st.interrupted = True
                            return st
                    else:
                        time.sleep(min(lag, 0.2))
            elif stop is not None and stop.is_set():
                st.interrupted = True
                return st
            data = f.data
            if signing_key is not None:
                extra = crc_extra(f.header.msgid) if data[0] == MAGIC_V2 else None
                if extra is None:
                    st.unsignable += 1
                    continue
                data = sign_frame(data, signing_key, LINK_ID_REPLAY, clock.next(), extra)
                st.signed += 1
            try:
                sock.sendto(data, (host, port))
                st.frames_sent += 1
                st.bytes_sent += len(data)
            except OSError:
                st.send_errors += 1
    except KeyboardInterrupt:
        st.interrupted = True
    finally:
        sock.close()
        st.wall_time_s = time.monotonic() - t0
    return st
