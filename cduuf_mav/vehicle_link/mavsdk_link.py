"""The MAVSDK vehicle link: MAVSDK 4.x through its ``mavsdk.asyncio`` API.

Each link owns one MAVSDK instance (ground-station component type, sysid 245 / compid 190)
listening with ``udpin://<host>:<port>`` (the autopilot speaks first, PX4 style), and one asyncio
event loop in a background thread; the synchronous :class:`~cduuf_mav.vehicle_link.base.VehicleLink`
methods submit coroutines to it. Telemetry: ``position_velocity_ned`` (from LOCAL_POSITION_NED),
``armed`` / ``flight_mode`` (HEARTBEAT), ``landed_state`` (EXTENDED_SYS_STATE). Setpoints:
``Offboard.set_acceleration_ned`` (SET_POSITION_TARGET_LOCAL_NED, type_mask 3135), from one
sender task that always sends the newest setpoint (no queueing, no reordering), re-sends it
when the caller pauses and falls back to the hold setpoint after ``HOLD_AFTER_SILENCE_S``.

Measurement time: MAVSDK's PositionVelocityNed carries no timestamp, so a sample's measurement
time is its arrival in our callback (on loopback within a millisecond or so of the autopilot's
send; the pymavlink link uses the autopilot's time_boot_ms instead). MAVLink frames are inside
MAVSDK's native library: this link gives the recorder no raw frames.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Coroutine, Sequence
from typing import Any

import numpy as np

from cduuf_mav.frames import enu_to_ned_scalar, ned_to_enu_scalar
from cduuf_mav.vehicle_link.base import (
    DEFAULT_STREAM_PERIOD_S,
    CommandDenied,
    LinkError,
    LinkTimeout,
    UavSample,
    VehicleLink,
    VehicleStatus,
    hold_accel_enu,
)
from cduuf_mav.vehicle_link.pymavlink_link import HOLD_AFTER_SILENCE_S, check_udp_port_free


class MavsdkLink(VehicleLink):
    """One UAV over MAVSDK 4.x listening on ``host:listen_port``."""

    name = "mavsdk"

    def __init__(self, uav_id: int, listen_port: int, host: str = "127.0.0.1", accel_limit_mps2: float = 10.0,
                 telemetry_rate_hz: float = 50.0) -> None:
        super().__init__(uav_id, accel_limit_mps2)
        self.host, self.listen_port = host, int(listen_port)
        self.telemetry_rate_hz = float(telemetry_rate_hz)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name=f"uav{uav_id}-mavsdk", daemon=True)
        self._started = False
        self._closed = False
        self._mavsdk: Any = None
        self._system: Any = None
        self._plugins: dict[str, Any] = {}
        self._tasks: list[asyncio.Task[Any]] = []
        self._status = VehicleStatus()
        self._connected = False
        self._setpoint: np.ndarray | None = None
        self._setpoint_mono_s = -math.inf
        self._streaming = False
        self._wake: asyncio.Event | None = None
        self.sends = 0
        self.send_errors = 0

    # ---- plumbing ------------------------------------------------------------------------------
    def _run(self, coro: Coroutine[Any, Any, Any], timeout_s: float) -> Any:
        if not self._started:
            self._thread.start()
            self._started = True
        fut = asyncio.run_coroutine_threadsafe(coro, self._loop)
        try:
            return fut.result(timeout=timeout_s)
        except TimeoutError:
            fut.cancel()
            raise LinkTimeout(f"UAV {self.uav_id}: MAVSDK call timed out after {timeout_s:.1f} s") from None

    def _heard(self) -> None:
        s = self._status
        self._status = VehicleStatus(s.armed, s.offboard, s.mode, s.landed_state, time.perf_counter())

    # ---- lifecycle -----------------------------------------------------------------------------
    def connect(self, timeout_s: float = 10.0) -> None:
        self._run(self._aconnect(timeout_s), timeout_s + 5.0)

    async def _aconnect(self, timeout_s: float) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        check_udp_port_free(self.host, self.listen_port)
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            await self._mavsdk.add_any_connection(f"udpin://{self.host}:{self.listen_port}")
        except MavsdkConnectionError as exc:
            raise LinkError(f"UAV {self.uav_id}: MAVSDK cannot listen on udpin://{self.host}:{self.listen_port}: {exc}") from None
        system = await self._mavsdk.first_autopilot(timeout_s=timeout_s)
        if system is None:
            raise LinkTimeout(f"UAV {self.uav_id}: MAVSDK found no autopilot on udpin://{self.host}:{self.listen_port} within {timeout_s:.1f} s")
        self._system = system
        self._connected = True
        self._heard()
        self._plugins = {
            "telemetry": TelemetryAsync(system), "action": ActionAsync(system),
            "offboard": OffboardAsync(system), "param": ParamAsync(system),
        }
        self._wake = asyncio.Event()
        for coro in (self._watch_position(), self._watch_armed(), self._watch_mode(), self._watch_landed(),
                     self._watch_connection(), self._sender()):
            self._tasks.append(asyncio.get_running_loop().create_task(coro))
        if self.telemetry_rate_hz > 0:
            try:
                await asyncio.wait_for(self._plugins["telemetry"].set_rate_position_velocity_ned(self.telemetry_rate_hz), 2.0)
            except Exception:  # noqa: BLE001 - a vehicle that keeps its own rate is fine
                pass

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._started:
            try:
                self._run(self._aclose(), 5.0)
            except Exception:  # noqa: BLE001
                pass
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=2.0)

    async def _aclose(self) -> None:
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        for p in self._plugins.values():
            try:
                p.destroy()
            except Exception:  # noqa: BLE001
                pass
        self._plugins.clear()
        if self._mavsdk is not None:
            try:
                self._mavsdk.destroy()
            except Exception:  # noqa: BLE001
                pass

    # ---- telemetry watchers --------------------------------------------------------------------
    async def _watch_position(self) -> None:
        async for pv in self._plugins["telemetry"].subscribe_position_velocity_ned():
            t_mono, t_unix = time.perf_counter(), time.time()
            p, v = pv.position, pv.velocity
            x, y, z = ned_to_enu_scalar(p.north_m, p.east_m, p.down_m)
            vx, vy, vz = ned_to_enu_scalar(v.north_m_s, v.east_m_s, v.down_m_s)
            if not all(math.isfinite(c) for c in (x, y, z, vx, vy, vz)):
                continue
            self._offer_sample(UavSample(self.uav_id, t_unix, t_mono, np.array((x, y, z)), np.array((vx, vy, vz))))
            self._heard()

    async def _watch_armed(self) -> None:
        async for armed in self._plugins["telemetry"].subscribe_armed():
            s = self._status
            self._status = VehicleStatus(bool(armed), s.offboard, s.mode, s.landed_state, time.perf_counter())

    async def _watch_mode(self) -> None:
        from mavsdk.asyncio.plugins.telemetry import FlightMode

        async for mode in self._plugins["telemetry"].subscribe_flight_mode():
            s = self._status
            self._status = VehicleStatus(s.armed, mode == FlightMode.OFFBOARD, str(getattr(mode, "name", mode)).lower(),
                                         s.landed_state, time.perf_counter())

    async def _watch_landed(self) -> None:
        async for ls in self._plugins["telemetry"].subscribe_landed_state():
            s = self._status
            self._status = VehicleStatus(s.armed, s.offboard, s.mode, int(ls), time.perf_counter())

    async def _watch_connection(self) -> None:
        async for connected in self._system.is_connected_state():
            self._connected = bool(connected)
            if not connected:
                s = self._status
                self._status = VehicleStatus(s.armed, s.offboard, s.mode, s.landed_state, -math.inf)

    def status(self) -> VehicleStatus:
        return self._status

    def link_alive(self, lost_after_s: float = 1.5) -> bool:
        return self._connected and super().link_alive(lost_after_s)

    # ---- setpoints -----------------------------------------------------------------------------
    async def _sender(self) -> None:
        from mavsdk.asyncio.plugins.offboard import AccelerationNed

        assert self._wake is not None
        off = self._plugins["offboard"]
        while True:
            try:
                await asyncio.wait_for(self._wake.wait(), DEFAULT_STREAM_PERIOD_S)
            except TimeoutError:
                pass
            self._wake.clear()
            if not self._streaming:
                continue
            sp = self._setpoint
            if sp is None or time.perf_counter() - self._setpoint_mono_s > HOLD_AFTER_SILENCE_S:
                smp = self._sample
                sp = hold_accel_enu(None if smp is None else smp.velocity_enu_mps, self.accel_limit_mps2)
            n, e, d = enu_to_ned_scalar(float(sp[0]), float(sp[1]), float(sp[2]))
            try:
                await off.set_acceleration_ned(AccelerationNed(n, e, d))
                self.sends += 1
            except Exception:  # noqa: BLE001 - a failed send is retried on the next wake
                self.send_errors += 1

    def start_hold_stream(self) -> None:
        self._setpoint = None
        self._streaming = True
        if self._wake is not None:
            self._loop.call_soon_threadsafe(self._wake.set)

    def send_accel_enu(self, accel_enu_mps2: np.ndarray | tuple[float, ...]) -> float:
        self._setpoint = np.asarray(accel_enu_mps2, dtype=float).reshape(3).copy()
        self._setpoint_mono_s = t = time.perf_counter()
        self._streaming = True
        if self._wake is not None and not self._closed:
            self._loop.call_soon_threadsafe(self._wake.set)
        return t

    # ---- parameters and commands ---------------------------------------------------------------
    def read_params(self, names: Sequence[str], timeout_s: float = 5.0) -> dict[str, float]:
        return self._run(self._aread_params(list(dict.fromkeys(names)), timeout_s), timeout_s + 2.0)

    async def _aread_params(self, names: list[str], timeout_s: float) -> dict[str, float]:
        param = self._plugins["param"]

        async def one(n: str) -> tuple[str, float | None]:
            try:
                return n, float(await asyncio.wait_for(param.get_param_float(n), timeout_s))
            except Exception:  # noqa: BLE001 - unknown / unanswered parameter: absent
                return n, None

        out: dict[str, float] = {}
        for n, v in [await one(n) for n in names]:  # MAVSDK's param plugin serialises requests anyway
            if v is not None:
                out[n] = v
        return out

    def _action(self, what: str, coro_fn: Any, timeout_s: float) -> None:
        from mavsdk.asyncio import MavsdkError

        async def call() -> None:
            try:
                await coro_fn()
            except MavsdkError as exc:
                raise CommandDenied(f"UAV {self.uav_id}: {what} failed: {exc}") from None

        self._run(call(), timeout_s)

    def _wait(self, pred: Any, timeout_s: float, what: str) -> None:
        deadline = time.perf_counter() + timeout_s
        while not pred(self._status):
            if time.perf_counter() > deadline:
                raise LinkTimeout(f"UAV {self.uav_id}: no {what} within {timeout_s:.1f} s")
            time.sleep(0.02)

    def arm(self, timeout_s: float = 5.0) -> None:
        self._action("arm", self._plugins["action"].arm, timeout_s)
        self._wait(lambda s: s.armed, timeout_s, "armed state")

    def start_offboard(self, timeout_s: float = 5.0) -> None:
        if not self._streaming:
            self.start_hold_stream()
            time.sleep(0.2)
        deadline = time.perf_counter() + timeout_s
        while True:
            try:
                self._action("offboard start", self._plugins["offboard"].start, max(0.5, deadline - time.perf_counter()))
                break
            except CommandDenied:
                if time.perf_counter() + 0.5 > deadline:
                    raise
                time.sleep(0.3)  # e.g. no recent setpoint yet: keep streaming and retry
        self._wait(lambda s: s.offboard, max(0.5, deadline - time.perf_counter()), "offboard mode")

    def request_offboard(self) -> bool:
        if self._closed or not self._started or "offboard" not in self._plugins:
            return False
        if not self._streaming or time.perf_counter() - self._setpoint_mono_s > 0.1:
            self.start_hold_stream()  # an old setpoint is not repeated: the hold setpoint streams
        offboard = self._plugins["offboard"]

        async def call() -> None:
            try:
                await offboard.start()
            except Exception:  # noqa: BLE001 - denied or no answer: the ground station asks again later
                pass

        asyncio.run_coroutine_threadsafe(call(), self._loop)
        return True

    def land(self, timeout_s: float = 2.0) -> bool:
        self._streaming = False
        try:
            self._action("land", self._plugins["action"].land, timeout_s)
        except LinkError:
            return False
        return True

    def disarm(self, timeout_s: float = 2.0) -> bool:
        self._streaming = False
        try:
            self._action("disarm", self._plugins["action"].disarm, timeout_s)
        except LinkError:
            return False
        return True
