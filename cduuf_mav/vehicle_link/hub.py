"""One receiver for many pymavlink links: a selector over every link's UDP socket, plus the
links' timers (GCS heartbeat, setpoint keep-alive), run by one thread, or by the control loop.

Why: a Python thread per link (receiver, streamer) competes with the control loop for the GIL
at every datagram and every timer; under load each switch back can cost the loop a scheduler
slice. With a hub there is one such thread, and the loop can take it over:

- **thread mode** (default, during setup and teardown): the hub's thread pumps: ``select`` over
  the sockets and a wake-up pipe, each readable socket drained (non-blocking), due timers run.
- **loop mode** (:meth:`LinkHub.take`, while the ground station's loop runs): the loop itself
  pumps between ticks (:meth:`LinkHub.pump_until`, in place of sleeping until the next slot), so
  during a tick no other Python thread wakes: datagrams wait in the kernel's socket buffers and
  are read right after the tick. The hub's thread then only guards against a stalled loop: if the
  loop has not pumped for ``max_stall_s`` (a tick far longer than the period), the thread pumps
  once without waiting (the keep-alive keeps PX4's offboard stream alive and falls back to the
  hold setpoint after 0.3 s of silence, as in thread mode). It waits on an event the loop sets
  when a pump begins, so it wakes once per tick just after the tick, never inside it.

Only one pump runs at a time (a lock). A link registered with a hub gets callbacks:
``_drain(t_budget)`` (read and process every pending datagram of its socket) and
``_service(now)`` (timers; returns nothing). Never raises into the caller: a callback that raises
is logged and the pump goes on.
"""

from __future__ import annotations

import logging
import os
import selectors
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

log = logging.getLogger(__name__)

_FD_SETSIZE = 1024
SERVICE_PERIOD_S = 0.025
"""Timers run at least this often (half the 50 ms keep-alive period)."""
MAX_STALL_S = 0.1
"""Loop mode: if the loop has not pumped for this long, the hub's thread pumps once."""


class HubClient(Protocol):
    def _drain(self) -> None: ...

    def _service(self, now_mono_s: float) -> None: ...


class LinkHub:
    """A receiver thread and timer service shared by links (see the module docstring)."""

    def __init__(self, name: str = "mavlink-hub", max_stall_s: float = MAX_STALL_S) -> None:
        self.name = name
        self.max_stall_s = float(max_stall_s)
        # select(2), not epoll: its timeout has microsecond resolution (epoll rounds up to
        # milliseconds, which would make the loop wake up to 1 ms late for its tick); a fleet's
        # handful of sockets is what select is good at
        self._sel: selectors.BaseSelector = selectors.SelectSelector()
        self._rfd, self._wfd = os.pipe()
        os.set_blocking(self._rfd, False)
        os.set_blocking(self._wfd, False)
        self._sel.register(self._rfd, selectors.EVENT_READ, None)
        self._clients: list[Any] = []
        self._reg_lock = threading.Lock()
        self._pump_lock = threading.Lock()
        self._stop = threading.Event()
        self._taken = False
        self._loop_pumping = threading.Event()
        self._last_loop_pump = time.perf_counter()
        self._next_service = 0.0
        self._thread: threading.Thread | None = None
        self._closed = False
        self.stall_pumps = 0
        """Loop mode: pumps the hub's thread did because the loop stalled."""

    # ---- registration ------------------------------------------------------------------------
    def add(self, client: Any, sock: Any) -> None:
        """Register ``client`` (its ``_drain`` / ``_service``) with its non-blocking ``sock``;
        starts the hub's thread on first use."""
        with self._reg_lock:
            if self._closed:
                raise RuntimeError("hub closed")
            if isinstance(self._sel, selectors.SelectSelector) and sock.fileno() >= _FD_SETSIZE:
                self._to_poll()  # select(2) cannot watch descriptors >= FD_SETSIZE
            self._sel.register(sock, selectors.EVENT_READ, client)
            self._clients = [*self._clients, client]
            if self._thread is None:
                self._thread = threading.Thread(target=self._thread_loop, name=self.name, daemon=True)
                self._thread.start()
        self._kick()

    def _to_poll(self) -> None:
        """Move every registration to a poll(2) selector (millisecond timeouts, no fd limit)."""
        new = selectors.PollSelector()
        for key in list(self._sel.get_map().values()):
            new.register(key.fileobj, key.events, key.data)
        old, self._sel = self._sel, new
        old.close()

    def remove(self, client: Any, sock: Any) -> None:
        """Unregister ``client``; never raises."""
        with self._reg_lock:
            try:
                self._sel.unregister(sock)
            except (KeyError, ValueError, OSError):
                pass
            self._clients = [c for c in self._clients if c is not client]
        self._kick()

    @property
    def clients(self) -> int:
        return len(self._clients)

    # ---- modes ---------------------------------------------------------------------------------
    def take(self) -> None:
        """Loop mode: from now on the caller pumps (:meth:`pump_until`); the thread only covers
        stalls."""
        self._taken = True
        self._last_loop_pump = time.perf_counter()
        self._kick()

    def give_back(self) -> None:
        """Thread mode again (after the loop)."""
        self._taken = False
        self._loop_pumping.set()
        self._kick()

    def pump_until(self, deadline_mono_s: float, stop: threading.Event | None = None,
                   ready: Callable[[], bool] | None = None, spin: bool = False) -> bool:
        """Loop mode: receive and run timers until ``deadline_mono_s`` (perf_counter s), until
        ``ready()`` (asked after each round of datagrams) is true, or until ``stop`` is set (then
        returns True). Waits in ``select`` (GIL released) between datagrams; with ``spin`` it
        polls without sleeping instead (no wake-up latency when a datagram comes; a core busy)."""
        self._loop_pumping.set()  # wakes the stall guard now, outside the tick
        with self._pump_lock:
            try:
                while True:
                    now = time.perf_counter()
                    self._last_loop_pump = now
                    if stop is not None and stop.is_set():
                        return True
                    left = deadline_mono_s - now
                    if left <= 0:
                        return False
                    self._pump_once(0.0 if spin else min(left, 0.02))
                    if ready is not None and ready():
                        return False
            finally:
                self._last_loop_pump = time.perf_counter()

    def poll(self) -> None:
        """Loop mode: receive what is pending now, without waiting (and run due timers)."""
        with self._pump_lock:
            self._last_loop_pump = time.perf_counter()
            self._pump_once(0.0)

    # ---- the pump ------------------------------------------------------------------------------
    def _pump_once(self, timeout_s: float) -> None:
        now = time.perf_counter()
        if now >= self._next_service:
            self._run_service(now)
            now = time.perf_counter()
        timeout_s = max(0.0, min(timeout_s, self._next_service - now))
        try:
            events = self._sel.select(timeout_s)
        except (OSError, ValueError):  # a socket closed under us: the next round has the new set
            time.sleep(0.001)
            return
        for key, _mask in events:
            client = key.data
            if client is None:
                try:
                    while os.read(self._rfd, 512):
                        pass
                except (BlockingIOError, OSError):
                    pass
                continue
            try:
                client._drain()
            except Exception:  # one bad client never stops the others
                log.exception("hub: drain of %r failed", client)

    def _run_service(self, now: float) -> None:
        self._next_service = now + SERVICE_PERIOD_S
        for client in self._clients:
            try:
                client._service(now)
            except Exception:
                log.exception("hub: service of %r failed", client)

    def _thread_loop(self) -> None:
        while not self._stop.is_set():
            if self._taken:
                # loop mode: sleep until the loop starts a pump (just after each tick) or a stall
                woke = self._loop_pumping.wait(self.max_stall_s)
                self._loop_pumping.clear()
                if woke or not self._taken or self._stop.is_set():
                    continue
                if time.perf_counter() - self._last_loop_pump >= self.max_stall_s and self._pump_lock.acquire(blocking=False):
                    try:
                        self.stall_pumps += 1
                        self._pump_once(0.0)
                    finally:
                        self._pump_lock.release()
                continue
            with self._pump_lock:
                self._pump_once(SERVICE_PERIOD_S)

    def _kick(self) -> None:
        try:
            os.write(self._wfd, b"x")
        except (BlockingIOError, OSError):
            pass

    # ---- lifetime ------------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the thread and release the pipe (the links close their own sockets). Idempotent."""
        with self._reg_lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        self._loop_pumping.set()
        self._kick()
        th = self._thread
        if th is not None and th is not threading.current_thread():
            th.join(timeout=1.0)
        try:
            self._sel.close()
        except Exception:  # noqa: BLE001
            pass
        for fd in (self._rfd, self._wfd):
            try:
                os.close(fd)
            except OSError:
                pass
