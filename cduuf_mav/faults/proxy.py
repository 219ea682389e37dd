"""The proxies: UDP datagram proxies for the UAVs' MAVLink links and a TCP stream proxy for Zenoh,
all served by one selector loop in one thread (:class:`ProxyLoop`), impaired by the models of
``cduuf_mav.faults.model``.

MAVLink, UAV i (:class:`UdpLink`): the emulator sends to the proxy's *emulator side* socket (its
``--api-port-base`` is the proxy's port base); the proxy forwards from its *ground-station side*
socket (an ephemeral loopback port) to the ground station's port, so the ground station learns
the proxy's address as the vehicle's (pymavlink and MAVSDK links answer to the address the
heartbeat came from) and its replies come back to the proxy, which sends them on from the
emulator-side socket to the address the emulator was last heard from (so the emulator sees its
configured remote answering).

Zenoh (:class:`TcpProxy`): the USV emulator connects to the proxy's listening port; for each
accepted connection the proxy connects to the ground station's Zenoh endpoint and relays the
bytes both ways, per chunk (one ``recv``) through a :class:`~cduuf_mav.faults.model.StreamModel`.

Datagrams and chunks wait in a queue keyed by release time; the loop sleeps until the next
release or the next arrival. A release is never early; it is late by the loop's wake-up
latency (``late_ms_max`` in the counters).
"""

from __future__ import annotations

import errno
import heapq
import itertools
import logging
import selectors
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from cduuf_mav.faults.model import (
    Blackouts,
    DatagramCounters,
    DatagramModel,
    StreamCounters,
    StreamModel,
    stream_seed,
)
from cduuf_mav.faults.profile import Impairment

log = logging.getLogger("cduuf.faults")

RECV_BURST = 64
"""Datagrams (or chunks) read from one socket per wake-up."""
CHUNK_BYTES = 65536
STREAM_QUEUE_CAP = 4 << 20
"""A stream direction holding this many bytes stops reading its sender (TCP back-pressure)."""

Addr = tuple[str, int]


@dataclass
class TraceRow:
    """One released copy (``ProxyLoop(trace=True)``): proxy clock times (s)."""

    link: str
    direction: str
    t_arrival: float
    t_release: float
    t_sent: float
    nbytes: int


class UdpLink:
    """One UAV's MAVLink link through the proxy (module docstring)."""

    def __init__(self, name: str, listen: Addr, gcs: Addr, emulator: Addr | None,
                 to_gcs: DatagramModel, from_gcs: DatagramModel) -> None:
        self.name = name
        self.gcs_addr = gcs
        self.emu_addr = emulator
        self.models = {"to_gcs": to_gcs, "from_gcs": from_gcs}
        self.emu_sock = _udp(listen)
        try:
            self.gcs_sock = _udp((listen[0], 0))
        except OSError:
            self.emu_sock.close()
            raise
        self.listen_port = self.emu_sock.getsockname()[1]
        self.gcs_side_port = self.gcs_sock.getsockname()[1]

    def close(self) -> None:
        for s in (self.emu_sock, self.gcs_sock):
            try:
                s.close()
            except OSError:
                pass

    def counters(self) -> dict[str, Any]:
        return {d: m.counters.as_dict() for d, m in self.models.items()}


def _udp(addr: Addr) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(addr)
    except OSError as exc:
        s.close()
        raise OSError(f"fault proxy: cannot bind UDP {addr[0]}:{addr[1]}: {exc.strerror or exc}") from None
    s.setblocking(False)
    for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
        try:
            s.setsockopt(socket.SOL_SOCKET, opt, 1 << 20)
        except OSError:
            pass
    return s


@dataclass
class _Pipe:
    """One direction of one relayed TCP connection."""

    src: socket.socket
    dst: socket.socket
    model: StreamModel
    direction: str
    queue: deque[tuple[float, float, bytes]] = field(default_factory=deque)  # (release, arrival, data)
    queued: int = 0
    out: bytearray = field(default_factory=bytearray)
    eof: bool = False
    shut: bool = False
    nread: int = 0


class _Conn:
    def __init__(self, proxy: TcpProxy, a: socket.socket, b: socket.socket, index: int) -> None:
        self.proxy = proxy
        self.a, self.b = a, b
        self.index = index
        self.connected = False
        self.closed = False
        self.masks: dict[int, int] = {a.fileno(): selectors.EVENT_READ, b.fileno(): selectors.EVENT_WRITE}
        mk = proxy.make_model
        self.ab = _Pipe(a, b, mk("to_gcs", index), "to_gcs")
        self.ba = _Pipe(b, a, mk("from_gcs", index), "from_gcs")


class TcpProxy:
    """Zenoh's TCP connection through the proxy (module docstring)."""

    def __init__(self, name: str, listen: Addr, upstream: Addr, to_gcs: Impairment, from_gcs: Impairment,
                 seed: int, blackouts: dict[str, Blackouts] | None = None) -> None:
        self.name = name
        self.upstream = upstream
        self.imps = {"to_gcs": to_gcs, "from_gcs": from_gcs}
        self.seed = seed
        self.blackouts = blackouts or {d: Blackouts(i.blackouts) for d, i in self.imps.items()}
        self.stream_counters = {d: StreamCounters() for d in self.imps}
        self.lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.lsock.bind(listen)
        except OSError as exc:
            self.lsock.close()
            raise OSError(f"fault proxy: cannot listen on TCP {listen[0]}:{listen[1]}: {exc.strerror or exc}") from None
        self.lsock.listen(16)
        self.lsock.setblocking(False)
        self.port = self.lsock.getsockname()[1]
        self.conns: list[_Conn] = []
        self.n_accepted = 0
        self.connect_failures = 0

    def make_model(self, direction: str, index: int) -> StreamModel:
        return StreamModel(self.imps[direction], stream_seed(self.seed, self.name, f"{direction}#{index}"),
                           self.blackouts[direction], self.stream_counters[direction])

    def counters(self) -> dict[str, Any]:
        out: dict[str, Any] = {d: c.as_dict() for d, c in self.stream_counters.items()}
        out["accepted"] = self.n_accepted
        out["connect_failures"] = self.connect_failures
        return out


class ProxyLoop:
    """Serves every link of a run in one thread (``run`` in the foreground, or ``start``/``stop``).
    ``clock``: monotonic seconds (the models' time base)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic, trace: bool = False) -> None:
        self.clock = clock
        self.sel = selectors.DefaultSelector()
        self.heap: list[tuple[float, int, socket.socket, bytes, Addr | None, UdpLink, str, float]] = []
        self._seq = itertools.count()
        self.udp: list[UdpLink] = []
        self.tcp: list[TcpProxy] = []
        self._blackouts: list[Blackouts] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.trace: list[TraceRow] | None = [] if trace else None
        self.t_start = clock()

    # ---- building ---------------------------------------------------------------------------
    def add_udp_link(self, name: str, listen: Addr, gcs: Addr, to_gcs: Impairment, from_gcs: Impairment,
                     seed: int, emulator: Addr | None = None) -> UdpLink:
        """A MAVLink link named ``name`` (``uav1``...): emulator side bound at ``listen``, forwarding
        to the ground station at ``gcs``; ``emulator``: where to send before the emulator is heard."""
        mods = {}
        for d, imp in (("to_gcs", to_gcs), ("from_gcs", from_gcs)):
            b = Blackouts(imp.blackouts)
            self._blackouts.append(b)
            mods[d] = DatagramModel(imp, stream_seed(seed, name, d), b)
        link = UdpLink(name, listen, gcs, emulator, mods["to_gcs"], mods["from_gcs"])
        self.sel.register(link.emu_sock, selectors.EVENT_READ, ("emu", link))
        self.sel.register(link.gcs_sock, selectors.EVENT_READ, ("gcs", link))
        self.udp.append(link)
        return link

    def add_tcp_proxy(self, name: str, listen: Addr, upstream: Addr, to_gcs: Impairment, from_gcs: Impairment,
                      seed: int) -> TcpProxy:
        """A TCP relay listening at ``listen`` (port 0: ephemeral, see ``.port``) to ``upstream``."""
        bl = {"to_gcs": Blackouts(to_gcs.blackouts), "from_gcs": Blackouts(from_gcs.blackouts)}
        self._blackouts += list(bl.values())
        px = TcpProxy(name, listen, upstream, to_gcs, from_gcs, seed, bl)
        self.sel.register(px.lsock, selectors.EVENT_READ, ("accept", px))
        self.tcp.append(px)
        return px

    def set_time_base(self, offset_s: float | None) -> None:
        """Profile time 0 is proxy-clock time ``offset_s`` (None: not yet known, no blackout);
        safe from another thread."""
        for b in self._blackouts:
            b.set_offset(offset_s)

    def counters(self) -> dict[str, Any]:
        out: dict[str, Any] = {ln.name: ln.counters() for ln in self.udp}
        for px in self.tcp:
            out[px.name] = px.counters()
        return out

    # ---- running ----------------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> None:
        end = None if duration_s is None else self.clock() + duration_s
        while not self._stop.is_set():
            now = self.clock()
            if end is not None and now >= end:
                break
            wake = self._next_release()
            timeout = 0.05 if wake is None else min(0.05, max(0.0, wake - now))
            if end is not None:
                timeout = min(timeout, max(0.0, end - now))
            for key, mask in self.sel.select(timeout):
                kind, obj = key.data
                try:
                    if kind == "emu":
                        self._read_udp(obj, obj.emu_sock, "to_gcs")
                    elif kind == "gcs":
                        self._read_udp(obj, obj.gcs_sock, "from_gcs")
                    elif kind == "accept":
                        self._accept(obj)
                    else:
                        self._tcp_event(obj, key.fileobj, mask)  # type: ignore[arg-type]
                except Exception:  # one link's surprise must not stop the others
                    log.exception("fault proxy: %s event failed", kind)
            self._release(self.clock())

    def start(self) -> ProxyLoop:
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, name="fault-proxy", daemon=True)
        self._thread.start()
        return self

    def request_stop(self) -> None:
        self._stop.set()

    def wait(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for a stop request; True once requested."""
        return self._stop.wait(timeout_s)

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        self.close()

    def close(self) -> None:
        for ln in self.udp:
            ln.close()
        for px in self.tcp:
            for c in list(px.conns):
                self._close_conn(c)
            try:
                px.lsock.close()
            except OSError:
                pass
        try:
            self.sel.close()
        except (OSError, RuntimeError):
            pass

    def __enter__(self) -> ProxyLoop:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---- UDP --------------------------------------------------------------------------------
    def _read_udp(self, link: UdpLink, sock: socket.socket, direction: str) -> None:
        model = link.models[direction]
        for _ in range(RECV_BURST):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable from an earlier send
                continue
            now = self.clock()
            dst: Addr | None
            if direction == "to_gcs":
                link.emu_addr = addr
                out_sock, dst = link.gcs_sock, link.gcs_addr
            else:
                out_sock, dst = link.emu_sock, link.emu_addr
            releases = model.decide(now)
            if dst is None:
                model.counters.no_peer += 1
                continue
            for r in releases:
                heapq.heappush(self.heap, (r, next(self._seq), out_sock, data, dst, link, direction, now))

    def _next_release(self) -> float | None:
        t = self.heap[0][0] if self.heap else None
        for px in self.tcp:
            for c in px.conns:
                for p in (c.ab, c.ba):
                    if p.queue and (t is None or p.queue[0][0] < t):
                        t = p.queue[0][0]
        return t

    def _release(self, now: float) -> None:
        heap = self.heap
        while heap and heap[0][0] <= now:
            r, _, sock, data, dst, link, direction, t_arr = heapq.heappop(heap)
            c: DatagramCounters = link.models[direction].counters
            t_sent = self.clock()
            try:
                sock.sendto(data, dst)  # type: ignore[arg-type]
                c.forwarded += 1
            except OSError:
                c.send_errors += 1
            d_ms = 1000.0 * (t_sent - t_arr)
            c.delay_ms_sum += d_ms
            c.delay_ms_max = max(c.delay_ms_max, d_ms)
            c.late_ms_max = max(c.late_ms_max, 1000.0 * (t_sent - r))
            if self.trace is not None:
                self.trace.append(TraceRow(link.name, direction, t_arr, r, t_sent, len(data)))
        for px in self.tcp:
            for conn in list(px.conns):
                if not conn.closed:
                    self._flush(conn, now)

    # ---- TCP --------------------------------------------------------------------------------
    def _accept(self, px: TcpProxy) -> None:
        for _ in range(16):
            try:
                a, _addr = px.lsock.accept()
            except (BlockingIOError, InterruptedError):
                return
            a.setblocking(False)
            b = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            b.setblocking(False)
            for s in (a, b):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            err = b.connect_ex(px.upstream)
            conn = _Conn(px, a, b, px.n_accepted)
            px.n_accepted += 1
            for d in ("to_gcs", "from_gcs"):
                px.stream_counters[d].connections += 1
            px.conns.append(conn)
            if err not in (0, errno.EINPROGRESS, errno.EAGAIN):
                px.connect_failures += 1
                log.warning("fault proxy: %s connection %d from %s: connecting to %s:%d failed: %s", px.name,
                            conn.index, _addr, *px.upstream, errno.errorcode.get(err, err))
                self._close_conn(conn, "upstream connect failed")
                continue
            self.sel.register(a, selectors.EVENT_READ, ("tcp", conn))
            self.sel.register(b, selectors.EVENT_WRITE, ("tcp", conn))
            log.info("fault proxy: %s connection %d accepted from %s:%d", px.name, conn.index, *_addr)

    def _tcp_event(self, conn: _Conn, sock: socket.socket, mask: int) -> None:
        if conn.closed:
            return
        if sock is conn.b and not conn.connected:
            if mask & selectors.EVENT_WRITE:
                err = conn.b.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
                if err:
                    conn.proxy.connect_failures += 1
                    self._close_conn(conn, f"connecting to {conn.proxy.upstream[0]}:{conn.proxy.upstream[1]} failed: "
                                           f"{errno.errorcode.get(err, err)}")
                    return
                conn.connected = True
            else:
                return
        now = self.clock()
        pipe_in = conn.ab if sock is conn.a else conn.ba
        if mask & selectors.EVENT_READ:
            for _ in range(RECV_BURST):
                if pipe_in.eof or pipe_in.queued >= STREAM_QUEUE_CAP:
                    break
                try:
                    data = sock.recv(CHUNK_BYTES)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as exc:
                    self._close_conn(conn, f"receive failed: {exc}")
                    return
                if not data:
                    pipe_in.eof = True
                    break
                r = pipe_in.model.decide(now, len(data))
                pipe_in.queue.append((r, now, data))
                pipe_in.queued += len(data)
                pipe_in.nread += len(data)
        self._flush(conn, self.clock())

    def _flush(self, conn: _Conn, now: float) -> None:
        for p in (conn.ab, conn.ba):
            while p.queue and p.queue[0][0] <= now:
                r, t_arr, data = p.queue.popleft()
                p.queued -= len(data)
                p.out += data
                if self.trace is not None:
                    self.trace.append(TraceRow(conn.proxy.name, p.direction, t_arr, r, self.clock(), len(data)))
            if p.out and (conn.connected or p.dst is conn.a):
                try:
                    n = p.dst.send(p.out)
                except (BlockingIOError, InterruptedError):
                    n = 0
                except OSError as exc:
                    self._close_conn(conn, f"send failed: {exc}")
                    return
                del p.out[:n]
                p.model.counters.forwarded_bytes += n
            if p.eof and not p.queue and not p.out and not p.shut and (conn.connected or p.dst is conn.a):
                try:
                    p.dst.shutdown(socket.SHUT_WR)
                except OSError:
                    pass
                p.shut = True
        if conn.ab.shut and conn.ba.shut:
            self._close_conn(conn, "closed by both ends")
            return
        self._update_mask(conn)

    def _update_mask(self, conn: _Conn) -> None:
        for sock, rd, wr in ((conn.a, conn.ab, conn.ba), (conn.b, conn.ba, conn.ab)):
            m = 0
            if (sock is conn.a or conn.connected) and not rd.eof and rd.queued < STREAM_QUEUE_CAP:
                m |= selectors.EVENT_READ
            if wr.out or (sock is conn.b and not conn.connected):
                m |= selectors.EVENT_WRITE
            fd = sock.fileno()
            if conn.masks.get(fd) == m:
                continue
            conn.masks[fd] = m
            try:
                if m:
                    self.sel.modify(sock, m, ("tcp", conn))
                else:
                    self.sel.unregister(sock)
            except KeyError:
                if m:
                    self.sel.register(sock, m, ("tcp", conn))
            except (ValueError, OSError):
                pass

    def _close_conn(self, conn: _Conn, why: str = "proxy stopped") -> None:
        if conn.closed:
            return
        conn.closed = True
        log.info("fault proxy: %s connection %d closed (%s; %d bytes to_gcs, %d from_gcs read)", conn.proxy.name,
                 conn.index, why, conn.ab.nread, conn.ba.nread)
        for s in (conn.a, conn.b):
            try:
                self.sel.unregister(s)
            except (KeyError, ValueError, OSError):
                pass
            try:
                s.close()
            except OSError:
                pass
        try:
            conn.proxy.conns.remove(conn)
        except ValueError:
            pass
