"""The fault models, pure: given the arrival time of a datagram (MAVLink, UDP) or a chunk of a
byte stream (Zenoh, TCP) at the proxy, when is it released, if at all. No sockets, no clock of
their own: the proxies (``cduuf_mav.faults.proxy``) call them with their clock's time, tests with
made-up times.

Every random decision comes from one ``random.Random`` per link direction, seeded with
:func:`stream_seed` (the profile's seed, the link's name, the direction), so a run's decisions
depend only on the seed and on the order of the datagrams, not on timing.

**Datagrams** (:class:`DatagramModel`): each datagram takes exactly :data:`DRAWS_PER_DATAGRAM`
draws, in this order, whatever is decided: loss, duplicate, reorder, the jitter of the first
copy, the jitter of the duplicate. It is dropped if its loss draw is below ``loss`` or the link
is in a blackout when it arrives (checked before the draws are used; the draws are still taken)
or when it would be released. Otherwise it is released at ``arrival + max(0, delay + jitter)``
(plus ``reorder_ms`` if its reorder draw is below ``reorder``), and a duplicate (duplicate draw
below ``duplicate``) at ``arrival + max(0, delay + its own jitter)``. The proxy sends datagrams
in release-time order, so jitter larger than the spacing between datagrams reorders them (as
netem does); ``fifo = true`` releases each at ``max(release, previous release)`` instead.

**Streams** (:class:`StreamModel`): TCP cannot lose or reorder bytes, so a chunk (one ``recv``)
is never dropped: it is released at ``max(arrival + max(0, delay + jitter), previous release)``
(order kept). A chunk that would be released after the previous one is a transmission of its
own, lost with probability ``loss``: the first loss holds the stream for ``rto_ms``, the next
for twice that, ... (TCP's exponential backoff of the retransmission timeout, at most
``max_backoffs`` doublings; the chunk goes through after the last). A chunk that arrives while
the stream is held (its release would be at or before the previous one's) waits in the send
buffer and goes out with the held data when it is through, as TCP coalesces a backlog: it takes
no loss draw of its own (otherwise every chunk queued behind a stall would add a stall, and a
stream of many small writes would fall further behind without end). A transmission that starts,
or would arrive, in a blackout arrives at the first retransmission instant outside every
blackout (``rto`` after its release, then ``2 rto`` later, ``4 rto`` later, ...), as TCP's
backed-off retransmissions would find the link back; what is written meanwhile goes with it.
"""

from __future__ import annotations

import hashlib
import math
import random
from collections.abc import Sequence
from dataclasses import dataclass, field
from statistics import NormalDist

from cduuf_mav.faults.profile import Impairment

DRAWS_PER_DATAGRAM = 5
"""Uniform draws taken per datagram: loss, duplicate, reorder, jitter (first copy), jitter (duplicate)."""

_STD_NORMAL = NormalDist()


def stream_seed(seed: int, link: str, direction: str) -> int:
    """The seed of one link direction's generator (``link``: ``uav1``..., ``zenoh``; ``direction``:
    ``to_gcs`` / ``from_gcs``; ``zenoh`` connections add ``#k`` for the k-th connection)."""
    digest = hashlib.sha256(f"{int(seed)}/{link}/{direction}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


def jitter_s(imp: Impairment, u: float) -> float:
    """The jitter (s) for a uniform draw ``u`` in [0, 1): normal with sigma ``jitter_ms`` by the
    inverse CDF, clipped to +-3 sigma, or uniform on +-``jitter_ms``."""
    j = imp.jitter_ms / 1000.0
    if j <= 0.0:
        return 0.0
    if imp.jitter == "uniform":
        return (2.0 * u - 1.0) * j
    z = _STD_NORMAL.inv_cdf(min(max(u, 1e-12), 1.0 - 1e-12))
    return max(-3.0, min(3.0, z)) * j


class Blackouts:
    """Blackout windows given on the profile's clock, checked on the proxy's clock:
    ``proxy_t = profile_t + offset``. Until the offset is known (the mission has not started)
    no window is active."""

    def __init__(self, windows: Sequence[tuple[float, float]], offset_s: float | None = None) -> None:
        self.windows = tuple(sorted((float(a), float(b)) for a, b in windows))
        self.offset_s = offset_s

    def set_offset(self, offset_s: float | None) -> None:
        self.offset_s = offset_s

    def contains(self, t: float) -> bool:
        """Is proxy time ``t`` inside a window?"""
        if self.offset_s is None or not self.windows:
            return False
        x = t - self.offset_s
        return any(a <= x < b for a, b in self.windows)


@dataclass
class DatagramCounters:
    """Per link direction. ``received``: datagrams the proxy read; ``dropped``: lost by the loss
    draw; ``dropped_blackout``: lost to a blackout (copies, so a duplicate counts too);
    ``duplicated``: duplicates made; ``reordered``: datagrams held ``reorder_ms`` longer;
    ``delayed``: copies released with a delay > 0; ``forwarded``: copies sent on (the proxy
    counts these, with ``send_errors``); ``no_peer``: datagrams from the ground station before the
    emulator was heard (nowhere to send them); ``delay_ms_*``: from arrival to the actual send of
    the released copies; ``late_ms_max``: the largest lag of an actual send behind its release time."""

    received: int = 0
    forwarded: int = 0
    dropped: int = 0
    dropped_blackout: int = 0
    duplicated: int = 0
    reordered: int = 0
    delayed: int = 0
    send_errors: int = 0
    no_peer: int = 0
    delay_ms_sum: float = 0.0
    delay_ms_max: float = 0.0
    late_ms_max: float = 0.0

    def as_dict(self) -> dict[str, float | int | None]:
        released = self.forwarded + self.send_errors
        return {"received": self.received, "forwarded": self.forwarded, "dropped": self.dropped,
                "dropped_blackout": self.dropped_blackout, "duplicated": self.duplicated,
                "reordered": self.reordered, "delayed": self.delayed, "send_errors": self.send_errors,
                "no_peer": self.no_peer,
                "delay_ms_mean": round(self.delay_ms_sum / released, 3) if released else None,
                "delay_ms_max": round(self.delay_ms_max, 3), "late_ms_max": round(self.late_ms_max, 3)}


class DatagramModel:
    """One UDP link direction (see the module docstring)."""

    def __init__(self, imp: Impairment, seed: int, blackouts: Blackouts | None = None) -> None:
        self.imp = imp
        self.rng = random.Random(seed)
        self.blackouts = blackouts if blackouts is not None else Blackouts(imp.blackouts)
        self.counters = DatagramCounters()
        self._last_release = -math.inf

    def decide(self, t: float) -> list[float]:
        """Release times (proxy clock, s) of the copies of a datagram that arrived at ``t``:
        ``[]`` dropped, one time normally, two with a duplicate (in the order made)."""
        imp, c = self.imp, self.counters
        u = [self.rng.random() for _ in range(DRAWS_PER_DATAGRAM)]
        c.received += 1
        if self.blackouts.contains(t):
            c.dropped_blackout += 1
            return []
        if u[0] < imp.loss:
            c.dropped += 1
            return []
        base = imp.delay_ms / 1000.0
        d = base + jitter_s(imp, u[3])
        if u[2] < imp.reorder:
            d += imp.reorder_ms / 1000.0
            c.reordered += 1
        copies = [t + max(0.0, d)]
        if u[1] < imp.duplicate:
            c.duplicated += 1
            copies.append(t + max(0.0, base + jitter_s(imp, u[4])))
        out = []
        for r in copies:
            if imp.fifo:
                r = max(r, self._last_release)
                self._last_release = r
            if self.blackouts.contains(r):
                c.dropped_blackout += 1
                continue
            if r > t:
                c.delayed += 1
            out.append(r)
        return out


@dataclass
class StreamCounters:
    """Per stream direction (all connections). ``chunks`` / ``bytes``: read from the sender;
    ``forwarded_bytes``: written to the receiver; ``stalls``: transmissions lost (each a
    retransmission timeout); ``stall_s``: the time those added; ``blackout_holds``: chunks held
    by a blackout, ``blackout_s`` the time that added; ``delayed``: chunks released later than
    they arrived; ``coalesced``: chunks that went out with held data (no loss draw of their own);
    ``connections``: accepted."""

    chunks: int = 0
    bytes: int = 0
    forwarded_bytes: int = 0
    stalls: int = 0
    stall_s: float = 0.0
    blackout_holds: int = 0
    blackout_s: float = 0.0
    delayed: int = 0
    coalesced: int = 0
    connections: int = 0
    delay_ms_sum: float = 0.0
    delay_ms_max: float = 0.0

    def as_dict(self) -> dict[str, float | int | None]:
        return {"chunks": self.chunks, "bytes": self.bytes, "forwarded_bytes": self.forwarded_bytes,
                "stalls": self.stalls, "stall_s": round(self.stall_s, 3), "coalesced": self.coalesced,
                "blackout_holds": self.blackout_holds,
                "blackout_s": round(self.blackout_s, 3), "delayed": self.delayed, "connections": self.connections,
                "delay_ms_mean": round(self.delay_ms_sum / self.chunks, 3) if self.chunks else None,
                "delay_ms_max": round(self.delay_ms_max, 3)}


@dataclass
class StreamModel:
    """One direction of one TCP connection (see the module docstring); ``counters`` may be shared
    by every connection of the direction."""

    imp: Impairment
    seed: int
    blackouts: Blackouts | None = None
    counters: StreamCounters = field(default_factory=StreamCounters)

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)
        if self.blackouts is None:
            self.blackouts = Blackouts(self.imp.blackouts)
        self._last_release = -math.inf

    def decide(self, t: float, nbytes: int) -> float:
        """Release time (proxy clock, s) of a chunk of ``nbytes`` that arrived at ``t``; never
        before the previous chunk's."""
        imp, c = self.imp, self.counters
        assert self.blackouts is not None
        c.chunks += 1
        c.bytes += nbytes
        r = t + max(0.0, imp.delay_ms / 1000.0 + jitter_s(imp, self.rng.random()))
        rto = imp.rto_ms / 1000.0
        coalesced = r <= self._last_release
        if coalesced:  # behind held data: goes out with it (already past any blackout), no draw of its own
            r = self._last_release
            c.coalesced += 1
        else:
            k = 0
            while k < imp.max_backoffs and self.rng.random() < imp.loss:
                r += rto * 2.0**k
                c.stall_s += rto * 2.0**k
                c.stalls += 1
                k += 1
        if not coalesced and (self.blackouts.contains(t) or self.blackouts.contains(r)):
            r0, step = r, rto
            if r < t:
                r = t
            r += step  # the first retransmission after the loss
            while self.blackouts.contains(r):
                step = min(2.0 * step, rto * 2.0**imp.max_backoffs)
                r += step
            c.blackout_holds += 1
            c.blackout_s += r - r0
        self._last_release = r
        if r > t:
            c.delayed += 1
        c.delay_ms_sum += 1000.0 * (r - t)
        c.delay_ms_max = max(c.delay_ms_max, 1000.0 * (r - t))
        return r
