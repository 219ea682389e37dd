"""The setpoint keep-alive that outlives a frozen or crashed ground station.

Without it, a ground station that stops (SIGSTOP, a stall of its whole process, a crash) leaves
each UAV applying its last acceleration setpoint until the autopilot's own offboard-loss timeout
(PX4's ``COM_OF_LOSS_T``, 1 s here): up to 0.5 xi (1 s)^2 = 5 m off course at xi = 10 m/s^2,
with no barrier function looking. The keep-alive is a separate process (``python -m
cduuf_mav.gcs.keepalive``) that the ground station feeds, after every tick, each UAV's velocity
and the acceleration it was just sent (ENU, CLOCK_MONOTONIC stamp). While the feed keeps coming
it sends nothing. When the feed has been silent for ``silence_s`` (default 3 tick periods) it
takes over, from the ground station's own UDP sockets (inherited: the vehicles see the same
source address and port), at ``rate_hz``:

- it propagates each controlled UAV's velocity over the silence with the acceleration last sent
  (the autopilot applied it meanwhile), then brakes it per axis at the UAV's limit xi, deadbeat:
  a = -clip(v / T_send, -xi, xi) (the velocity reaches 0 within one send interval at the end,
  no overshoot), integrating its own commands; then commands a = 0 (hover);
- it gives up after ``give_up_s`` of silence (the autopilot's failsafe takes over: Hold, then
  Land), at once if the feed says goodbye (a clean shutdown), and as soon as every UAV is
  stopped if the feed closed without goodbye (the ground station crashed: its sockets, which
  this process holds, are released for a new ground station, and the stopped vehicles are left
  to their own failsafe);
- the feed coming back ends the take-over at once (the ground station re-plans from telemetry).

This is open loop (no telemetry is read here): the braking plan is the one the controller's own
last-resort fallback uses, started from the state the ground station last knew. Feed messages
are fixed-size structs over a Unix datagram socketpair; a malformed one is ignored.

With MAVLink signing on (docs/security.md) its setpoints are signed with the ground station's
key, on a link id of its own (``LINK_ID_KEEPALIVE``: a stream of its own at the vehicle, so its
timestamps, from this process's clock, never have to interleave with the ground station's).
The key reaches it as the first datagram on the feed socketpair, never on its command line
(which every local user can read in /proc).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from cduuf_mav.signing import SigningKey

DEFAULT_RATE_HZ = 50.0
DEFAULT_GIVE_UP_S = 10.0
_HEAD = struct.Struct("<4sdI")  # magic, CLOCK_MONOTONIC stamp (s), number of UAVs
_UAV = struct.Struct("<B6dd")  # controlled, v ENU (m/s), a ENU (m/s^2), xi (m/s^2)
_MAGIC_FEED, _MAGIC_BYE, _MAGIC_KEY = b"KAF1", b"KAB1", b"KAK1"


@dataclass(frozen=True)
class Endpoint:
    """Where one UAV's setpoints go: the ground station's socket (fd), the vehicle's address,
    its system/component id, and our own system/component id."""

    fd: int
    addr: tuple[str, int]
    sysid: int
    compid: int
    src: tuple[int, int]


def encode_feed(t_mono_s: float, controlled: np.ndarray, v_enu: np.ndarray, a_enu: np.ndarray, xi: np.ndarray) -> bytes:
    """One feed message: per UAV controlled flag, velocity and last acceleration (ENU), xi."""
    parts = [_HEAD.pack(_MAGIC_FEED, t_mono_s, len(controlled))]
    for k in range(len(controlled)):
        v, a = v_enu[k], a_enu[k]
        parts.append(_UAV.pack(bool(controlled[k]), float(v[0]), float(v[1]), float(v[2]),
                               float(a[0]), float(a[1]), float(a[2]), float(xi[k])))
    return b"".join(parts)


def decode_feed(data: bytes) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """(stamp, controlled (n,), v (n, 3), a (n, 3), xi (n,)) or None if not a well-formed feed."""
    if len(data) < _HEAD.size:
        return None
    magic, t, n = _HEAD.unpack_from(data)
    if magic != _MAGIC_FEED or len(data) != _HEAD.size + n * _UAV.size or not 0 < n <= 255:
        return None
    rows = np.array([_UAV.unpack_from(data, _HEAD.size + k * _UAV.size) for k in range(n)], dtype=float)
    if not np.isfinite(rows).all() or not np.isfinite(t):
        return None
    return float(t), rows[:, 0] > 0.5, rows[:, 1:4].copy(), rows[:, 4:7].copy(), np.maximum(rows[:, 7], 0.0)


class BrakePlan:
    """The take-over commands of one silence: velocities propagated to the take-over, then a
    deadbeat per-axis brake at xi, then hover. Pure: ``step(now)`` returns the accelerations to
    send (ENU, (n, 3)); uncontrolled UAVs get none (NaN rows)."""

    def __init__(self, t_feed_s: float, controlled: np.ndarray, v_enu: np.ndarray, a_enu: np.ndarray,
                 xi: np.ndarray, send_period_s: float) -> None:
        self.controlled = np.asarray(controlled, dtype=bool)
        self.v = np.asarray(v_enu, dtype=float).copy()
        self.a = np.asarray(a_enu, dtype=float).copy()  # what the autopilot is applying now
        self.xi = np.asarray(xi, dtype=float)[:, None]
        self.t = float(t_feed_s)
        self.period = float(send_period_s)

    def stopped(self, tol_mps: float = 0.05) -> bool:
        """Every controlled UAV's propagated velocity is within ``tol_mps`` of 0 on every axis."""
        v = self.v[self.controlled]
        return bool(np.all(np.abs(v + self.a[self.controlled] * self.period) <= tol_mps))

    def step(self, now_s: float) -> np.ndarray:
        dt = max(0.0, now_s - self.t)
        self.v += self.a * dt  # the command in force since the last step
        self.t = now_s
        self.a = -np.clip(self.v / self.period, -self.xi, self.xi)
        out = self.a.copy()
        out[~self.controlled] = np.nan
        return out


def _send_all(endpoints: Sequence[Endpoint], socks: dict[int, socket.socket], accel: np.ndarray, seq: int,
              key: SigningKey | None = None, link_id: int = 2) -> int:
    from cduuf_mav.frames import enu_to_ned_scalar  # imported before serving (main): no import delay here
    from cduuf_mav.mavlink_wire.setpoint import encode_accel_setpoint, encode_accel_setpoint_signed
    from cduuf_mav.signing import process_clock

    boot_ms = int(time.monotonic() * 1000.0)
    clock = process_clock()
    for ep, a in zip(endpoints, accel):
        if not np.isfinite(a).all():
            continue
        n, e, d = enu_to_ned_scalar(float(a[0]), float(a[1]), float(a[2]))
        if key is None:
            frame = encode_accel_setpoint(seq, ep.src[0], ep.src[1], ep.sysid, ep.compid, boot_ms, n, e, d)
        else:
            frame = encode_accel_setpoint_signed(seq, ep.src[0], ep.src[1], ep.sysid, ep.compid, boot_ms, n, e, d,
                                                 key, link_id, clock.next())
        seq = (seq + 1) & 0xFF
        try:
            socks[ep.fd].sendto(frame, ep.addr)
        except OSError:
            pass
    return seq


def serve(feed: socket.socket, endpoints: Sequence[Endpoint], silence_s: float, rate_hz: float = DEFAULT_RATE_HZ,
          give_up_s: float = DEFAULT_GIVE_UP_S, key: SigningKey | None = None, link_id: int = 2) -> dict[str, int]:
    """The keep-alive loop (see the module docstring) until goodbye, or the feed closed and the
    take-over given up. Returns counters: feeds, takeovers, setpoints sent, bad messages.
    ``key``: sign the setpoints with it, on ``link_id``."""
    socks = {fd: socket.socket(fileno=fd) for fd in {e.fd for e in endpoints}}
    counts = {"feeds": 0, "takeovers": 0, "setpoints": 0, "bad": 0}
    last: tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
    last_rx = -float("inf")
    plan: BrakePlan | None = None
    closed = False
    period = 1.0 / rate_hz
    seq = 0
    next_send = 0.0
    try:
        while True:
            now = time.monotonic()
            if last is None and closed:
                break
            if last is not None and now - last_rx >= give_up_s:
                break  # the autopilot's own failsafe from here on
            if plan is not None:
                timeout: float | None = next_send - now
            elif last is not None:
                timeout = last_rx + silence_s - now
            else:
                timeout = None  # nothing fed yet: nothing to keep alive
            if not closed:
                ready = select.select([feed], [], [], None if timeout is None else max(0.0, timeout))[0]
                if ready:
                    try:
                        data = feed.recv(65536)
                    except OSError:
                        data = b""
                    if not data:
                        closed = True  # the ground station is gone: brake and hover, then give up
                    elif data[:4] == _MAGIC_BYE:
                        break
                    elif (msg := decode_feed(data)) is None:
                        counts["bad"] += 1
                    else:
                        counts["feeds"] += 1
                        last, last_rx, plan = msg, time.monotonic(), None
                    continue
            elif timeout is not None and timeout > 0:
                time.sleep(timeout)
            now = time.monotonic()
            if last is None:
                continue
            if plan is None and now - last_rx >= silence_s:
                plan = BrakePlan(last[0], last[1], last[2], last[3], last[4], period)
                counts["takeovers"] += 1
                next_send = now
            if plan is not None and now >= next_send:
                seq = _send_all(endpoints, socks, plan.step(now), seq, key, link_id)
                counts["setpoints"] += int(plan.controlled.sum())
                next_send = now + period
                if closed and plan.stopped():
                    break  # crashed ground station: stopped, the autopilot's failsafe holds from here
    finally:
        for s in socks.values():
            s.detach()  # the ground station's sockets: not ours to close
    return counts


class KeepAlive:
    """The ground station's side: starts the keep-alive process over its links' sockets and
    feeds it after every tick. Never raises from :meth:`feed` or :meth:`close`."""

    def __init__(self, endpoints: Sequence[Endpoint], silence_s: float, rate_hz: float = DEFAULT_RATE_HZ,
                 give_up_s: float = DEFAULT_GIVE_UP_S, signing_key: SigningKey | None = None) -> None:
        from cduuf_mav.signing import LINK_ID_KEEPALIVE

        self.endpoints = list(endpoints)
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        fds = sorted({ep.fd for ep in self.endpoints})
        spec = {"feed": theirs.fileno(), "silence_s": silence_s, "rate_hz": rate_hz, "give_up_s": give_up_s,
                "signing": signing_key is not None, "link_id": LINK_ID_KEEPALIVE,
                "endpoints": [{"fd": ep.fd, "addr": list(ep.addr), "sysid": ep.sysid, "compid": ep.compid,
                               "src": list(ep.src)} for ep in self.endpoints]}
        if signing_key is not None:  # the first datagram the child reads: the key, never on its command line
            ours.send(_MAGIC_KEY + signing_key.secret)
        try:  # its report (one line, on a take-over) goes to our stderr
            self.proc = subprocess.Popen([sys.executable, "-m", "cduuf_mav.gcs.keepalive", json.dumps(spec)],
                                         pass_fds=[theirs.fileno(), *fds], stdin=subprocess.DEVNULL,
                                         stdout=subprocess.DEVNULL, preexec_fn=_ignore_interrupts)
        finally:
            theirs.close()
        ours.setblocking(False)
        self._sock = ours
        self.feeds = 0
        self.dropped = 0

    def feed(self, controlled: np.ndarray, v_enu: np.ndarray, a_enu: np.ndarray, xi: np.ndarray) -> None:
        """After a tick's sends: what the keep-alive brakes from if the feed goes silent."""
        try:
            self._sock.send(encode_feed(time.monotonic(), controlled, v_enu, a_enu, xi))
            self.feeds += 1
        except (OSError, struct.error, IndexError, ValueError):
            self.dropped += 1

    def close(self, timeout_s: float = 2.0) -> None:
        """Goodbye (the keep-alive stops at once), then wait for it."""
        try:
            self._sock.send(_MAGIC_BYE)
        except OSError:
            pass
        self._sock.close()
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=timeout_s)


def _ignore_interrupts() -> None:
    """In the child: Ctrl-C goes to the whole foreground group; the keep-alive stops on goodbye
    or when its feed closes, not on the ground station's SIGINT. The ground station's blocked
    signal mask (cduuf_mav/commands/skeleton.py) is not inherited: SIGTERM ends it as before."""
    signal.pthread_sigmask(signal.SIG_SETMASK, set())
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _read_key(feed: socket.socket, timeout_s: float = 5.0) -> SigningKey | None:
    """The signing key the ground station sent as the feed's first datagram (None if not)."""
    from cduuf_mav.signing import SigningKey, SigningKeyError

    feed.settimeout(timeout_s)
    try:
        data = feed.recv(256)
    except OSError:
        return None
    finally:
        feed.settimeout(None)
    if data[:4] != _MAGIC_KEY:
        return None
    try:
        return SigningKey(data[4:])
    except SigningKeyError:
        return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="setpoint keep-alive (started by cduuf gcs, not by hand)")
    ap.add_argument("spec", help="JSON: feed fd, silence_s, rate_hz, give_up_s, endpoints")
    args = ap.parse_args(argv)
    import cduuf_mav.frames  # loaded now, not at the first take-over
    import cduuf_mav.mavlink_wire.setpoint  # noqa: F401

    spec = json.loads(args.spec)
    eps = [Endpoint(int(e["fd"]), (str(e["addr"][0]), int(e["addr"][1])), int(e["sysid"]), int(e["compid"]),
                    (int(e["src"][0]), int(e["src"][1]))) for e in spec["endpoints"]]
    feed = socket.socket(fileno=int(spec["feed"]))
    key = None
    if spec.get("signing"):
        key = _read_key(feed)
        if key is None:
            print("keep-alive: signing on but no key on the feed: not started", file=sys.stderr, flush=True)
            os._exit(2)
    counts = serve(feed, eps, float(spec["silence_s"]), float(spec["rate_hz"]), float(spec["give_up_s"]), key,
                   int(spec.get("link_id", 2)))
    if counts["takeovers"]:
        print(f"keep-alive: took over {counts['takeovers']} time(s), sent {counts['setpoints']} setpoints "
              f"({counts['feeds']} feeds, {counts['bad']} malformed)", file=sys.stderr, flush=True)
    os._exit(0)


if __name__ == "__main__":
    sys.exit(main())
