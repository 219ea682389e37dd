"""The live view: a Foxglove WebSocket server (``foxglove-sdk``) in the ground-station process,
fed one frame per control tick.

The control loop calls :meth:`LiveView.decision` after its sends: it copies the tick's arrays
and appends them to a bounded queue (a few microseconds; never raises, never blocks). A
publisher thread drains the queue every ``1 / (2 scene_hz)`` s, builds the messages
(:class:`~cduuf_mav.foxglove_view.scene.ChannelSchedule`: metrics every tick, the scene at
``scene_hz``) and logs them on the SDK's channels; the SDK's own threads serve the clients.
With ``avoid_cpu`` (the loop's CPU) the publisher thread runs on the other CPUs.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from typing import Any

import msgspec

from cduuf_mav.foxglove_view import DEFAULT_SCENE_HZ, TOPIC_METRICS
from cduuf_mav.foxglove_view.scene import ChannelSchedule, FleetFrame, SceneBuilder, frame_from_tick

log = logging.getLogger(__name__)
MAX_PENDING = 256
"""Frames queued for the publisher at most (about 10 s at 25 Hz); older ones are dropped, counted."""


class LiveViewError(RuntimeError):
    """The live view cannot start (its port is taken, the SDK is missing)."""


def port_taken_message(host: str, port: int, option: str = "--foxglove") -> str:
    """The error for a port already in use, naming the option that moves it."""
    return (f"{option} {port}: TCP port {port} on {host} is already in use (another Foxglove server or "
            f"program); pass {option} PORT with a free port")


class LiveView:
    """A Foxglove WebSocket server on ``host:port`` showing the fleet (channels: see
    :mod:`cduuf_mav.foxglove_view`). Raises :class:`LiveViewError` only here."""

    def __init__(self, builder: SceneBuilder, *, port: int, host: str = "127.0.0.1",
                 scene_hz: float = DEFAULT_SCENE_HZ, avoid_cpu: int | None = None, name: str = "cduuf-mav") -> None:
        try:
            import foxglove
            from foxglove.channels import FrameTransformsChannel, LocationFixChannel, SceneUpdateChannel
        except ImportError as exc:  # pragma: no cover - a dependency of the package
            raise LiveViewError(f"the live view needs the foxglove-sdk package ({exc})") from exc
        from cduuf_mav.foxglove_view import TOPIC_DATUM, TOPIC_SCENE, TOPIC_TF
        from cduuf_mav.foxglove_view.scene import METRICS_SCHEMA

        self._schedule = ChannelSchedule(builder, scene_hz)
        self._period = 0.5 / float(scene_hz)
        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=int(port), context=self._ctx)
        except RuntimeError as exc:
            text = str(exc)
            if "in use" in text or "os error 98" in text:
                raise LiveViewError(port_taken_message(host, int(port))) from exc
            raise LiveViewError(f"--foxglove {port}: cannot start the Foxglove server on {host}: {text}") from exc
        self.host = host
        self._fix_cls = LocationFixChannel
        self._channels: dict[str, Any] = {
            TOPIC_SCENE: SceneUpdateChannel(TOPIC_SCENE, context=self._ctx),
            TOPIC_TF: FrameTransformsChannel(TOPIC_TF, context=self._ctx),
            TOPIC_DATUM: LocationFixChannel(TOPIC_DATUM, context=self._ctx),
            TOPIC_METRICS: foxglove.Channel(TOPIC_METRICS, schema=METRICS_SCHEMA, context=self._ctx),
        }
        self._enc = msgspec.json.Encoder()
        self._q: deque[FleetFrame] = deque()
        self._tick = 0
        self.counts = {"frames": 0, "dropped": 0, "errors": 0, "messages": 0}
        self._first_error: str | None = None
        self._avoid_cpu = avoid_cpu
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cduuf-foxglove", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        """The TCP port the server listens on."""
        return int(self._server.port)

    @property
    def url(self) -> str:
        """``ws://host:port``, what to open in Foxglove (Open connection > Foxglove WebSocket)."""
        return f"ws://{self.host}:{self.port}"

    # ---- hot path --------------------------------------------------------------------------
    def decision(self, snapshot: Any, result: Any, t_unix_s: float | None = None) -> None:
        """One control tick (``FleetSnapshot``, ``TickResult``, Unix time s). Never raises."""
        try:
            fr = frame_from_tick(snapshot, result, self._tick, time.time() if t_unix_s is None else t_unix_s)
            self._tick += 1
            if len(self._q) >= MAX_PENDING:
                self.counts["dropped"] += 1
                return
            self._q.append(fr)
        except Exception as exc:  # noqa: BLE001 - the view never stops the loop
            self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        self.counts["errors"] += 1
        if self._first_error is None:
            self._first_error = f"{type(exc).__name__}: {exc}"
            log.warning("foxglove live view: %s (further errors only counted)", self._first_error)

    # ---- publisher thread ------------------------------------------------------------------
    def _run(self) -> None:
        if self._avoid_cpu is not None and hasattr(os, "sched_setaffinity"):
            try:
                rest = set(os.sched_getaffinity(0)) - {int(self._avoid_cpu)}
                if rest:
                    os.sched_setaffinity(threading.get_native_id(), rest)
            except OSError:
                pass
        while not self._closed.wait(self._period):
            self._drain()
        self._drain()

    def _drain(self) -> None:
        while self._q:
            fr = self._q.popleft()
            try:
                for topic, msg in self._schedule.step(fr):
                    ch = self._channels.get(topic)
                    if ch is None:  # a vehicle's fix: one channel per vehicle, made on first use
                        ch = self._channels[topic] = self._fix_cls(topic, context=self._ctx)
                    data: Any = self._enc.encode(msg) if isinstance(msg, dict) else msg
                    ch.log(data, log_time=fr.log_time_ns)
                    self.counts["messages"] += 1
                self.counts["frames"] += 1
            except Exception as exc:  # noqa: BLE001
                self._fail(exc)

    def close(self) -> dict[str, int]:
        """Publish what is queued, stop the server. Idempotent; never raises. Returns the counts."""
        if not self._closed.is_set():
            self._closed.set()
            self._thread.join(timeout=5.0)
            try:
                self._server.stop()
            except Exception as exc:  # noqa: BLE001
                self._fail(exc)
        return dict(self.counts)
