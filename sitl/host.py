"""Several emulated vehicles in one process: one selector loop, one fixed-rate physics clock.

``Host`` owns the nodes (``sitl.mavlink_node.MavlinkNode``), waits on all their sockets at once,
steps every vehicle at ``physics_hz`` (default 100 Hz, fixed steps ``dt = 1 / physics_hz``) and
sends telemetry when due: after the step nearest each stream's due time, stamped with that step's
time, on stream grids anchored at the host's start (every vehicle's 50 Hz position stream leaves on
the same step, every second step: one burst, exactly 20 ms apart whatever the loop's wake-up
jitter; status streams one step later, so they do not ride in that burst). Vehicle time is
``sim_t`` = wall time since ``t0``: a late loop catches up (``MAX_CATCHUP`` fixed steps, then
coarser exact steps), and only a stall longer than ``MAX_BACKLOG_S`` jumps the clock (counted in
``overruns``), so timeouts such as COM_OF_LOSS_T always run on the same clock as the setpoint
stamps. Run it in the foreground (``run()``) or in a thread (``start()`` / ``stop()``, or as a
context manager) from a test.

Convenience constructors: ``uav_config`` (PX4 port convention for instance i), ``start_uavs``,
and ``start_boat`` (a MAV_TYPE_SURFACE_BOAT following a ``cduuf_mav.paths`` path, for bridge tests).
"""

from __future__ import annotations

import logging
import math
import selectors
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from cduuf_mav.paths import UsvPath
from cduuf_mav.truth import TruthWriter
from sitl.boat import Boat
from sitl.mavlink_node import LinkSpec, MavlinkNode, NodeSecurity
from sitl.params import ParamStore
from sitl.telemetry import API_RATES_HZ, BOAT_RATES_HZ, GCS_RATES_HZ, rates_with
from sitl.vehicle import Disturbance, Vehicle

log = logging.getLogger("sitl")

MAX_CATCHUP = 20  # fixed steps done back to back when late ...
COARSE_STEPS = 5  # ... then steps of up to 5 dt for the rest of a backlog ...
MAX_BACKLOG_S = 2.0  # ... unless it exceeds 2 s: then the clock jumps (counted in ``overruns``)
RECV_BURST = 64

DEFAULT_API_REMOTE_BASE = 14540
DEFAULT_API_LOCAL_BASE = 14580
DEFAULT_GCS_LOCAL_BASE = 18570
DEFAULT_GCS_PORT = 14550
DEFAULT_DATUM = (30.5, 114.4, 0.0)


@dataclass
class UavConfig:
    """One emulated UAV. Ports follow PX4 SITL: API link local ``api_local_base + i`` -> remote
    ``api_remote_base + i``; GCS link local ``gcs_local_base + i`` (``gcs_local_base`` 0: an
    ephemeral port) -> ``gcs_port`` (0 = no GCS link). Positions ENU m, velocities m/s, about ``datum``."""

    instance: int = 0
    position_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_enu_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    features: Mapping[str, float] = field(default_factory=lambda: {"size_m": 0.3, "energy_wh": 70.0})
    accel_limit_mps2: float = 10.0
    sysid: int | None = None
    api_remote_base: int = DEFAULT_API_REMOTE_BASE
    api_local_base: int = DEFAULT_API_LOCAL_BASE
    gcs_local_base: int = DEFAULT_GCS_LOCAL_BASE
    gcs_port: int = DEFAULT_GCS_PORT
    bind_host: str = "127.0.0.1"
    remote_host: str = "127.0.0.1"
    api_rates_hz: Mapping[str, float] | None = None
    gcs_rates_hz: Mapping[str, float] | None = None
    params: Mapping[str, float] | None = None
    disturbance: Disturbance = field(default_factory=Disturbance)
    datum: tuple[float, float, float] = DEFAULT_DATUM
    signing_key: Any = None
    """A ``cduuf_mav.signing.SigningKey``: MAVLink 2 signing on (PX4's behaviour with signing
    enabled); None: off. Its repr shows only the key id."""
    gcs_sysid: int | None = None
    """Obey commands and setpoints only from this system id (None: any, as PX4)."""
    gcs_compid: int | None = None
    gcs_address: str = "any"
    """``any`` (PX4), ``remote`` (only from the address each link sends to) or a host."""

    def security(self) -> NodeSecurity:
        return NodeSecurity(self.signing_key, self.gcs_sysid, self.gcs_compid, self.gcs_address)

    def links(self) -> list[LinkSpec]:
        i = self.instance
        out = [LinkSpec("api", (self.bind_host, self.api_local_base + i),
                        (self.remote_host, self.api_remote_base + i), rates_with(API_RATES_HZ, self.api_rates_hz))]
        if self.gcs_port:
            local = self.gcs_local_base + i if self.gcs_local_base else 0  # 0: an ephemeral port
            out.append(LinkSpec("gcs", (self.bind_host, local), (self.remote_host, self.gcs_port),
                                rates_with(GCS_RATES_HZ, self.gcs_rates_hz)))
        return out


class Host:
    """One loop for many vehicles (see the module docstring). ``clock`` is monotonic seconds."""

    def __init__(self, physics_hz: float = 100.0, clock: Callable[[], float] = time.monotonic) -> None:
        if not (math.isfinite(physics_hz) and 1.0 <= physics_hz <= 2000.0):
            raise ValueError("physics_hz must be in [1, 2000]")
        self.dt = 1.0 / physics_hz
        self.clock = clock
        self.t0 = clock()
        self.nodes: list[MavlinkNode] = []
        self.sel = selectors.DefaultSelector()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.steps = 0
        self.overruns = 0
        self.sim_t = 0.0  # s since t0, advanced in fixed steps
        self.truth: TruthWriter | None = None
        self.truth_period_s = 0.02
        self._truth_next = 0.0
        self._unix_at_t0 = time.time() - (clock() - self.t0)  # wall time of sim_t = 0 (truth rows)

    # ---- building ---------------------------------------------------------------------------
    def _register(self, node: MavlinkNode) -> MavlinkNode:
        node.t_boot = self.t0
        for lk in node.links:
            lk.epoch_s = self.t0  # one stream grid for every vehicle of the host: one burst per step
            lk.stagger_s = self.dt  # status streams one step after the position burst
            self.sel.register(lk.sock, selectors.EVENT_READ, (node, lk))
        with self._lock:
            self.nodes.append(node)
        return node

    def add_uav(self, cfg: UavConfig) -> MavlinkNode:
        """Create, bind and register one UAV; raises OSError if a port is taken."""
        sysid = cfg.sysid if cfg.sysid is not None else 1 + cfg.instance
        overrides = {"CDUUF_ACC_MAX": float(cfg.accel_limit_mps2)}
        overrides.update(cfg.params or {})
        params = ParamStore(sysid, cfg.features, overrides)
        vehicle = Vehicle(params, list(cfg.position_enu_m), list(cfg.velocity_enu_mps), cfg.disturbance,
                          datum_alt_m=cfg.datum[2])
        noise = _noise_fn(vehicle) if (cfg.disturbance.noise_pos_m > 0 or cfg.disturbance.noise_vel_mps > 0) else None
        node = MavlinkNode(vehicle, sysid, cfg.links(), cfg.datum, self.clock, cfg.instance, noise=noise,
                           security=cfg.security())
        return self._register(node)

    def add_boat(self, path: UsvPath, sysid: int, local_port: int, remote_port: int,
                 datum: tuple[float, float, float] = DEFAULT_DATUM, features: Mapping[str, float] | None = None,
                 autopilot: str = "ardupilot", bind_host: str = "127.0.0.1", remote_host: str = "127.0.0.1",
                 rates_hz: Mapping[str, float] | None = None, energy_wh: float = 200.0,
                 signing_key: Any = None) -> MavlinkNode:
        """Create and register a surface boat following ``path`` (time 0 = now); ``signing_key``:
        MAVLink 2 signing as a PX4 vehicle with signing on."""
        if autopilot not in ("ardupilot", "px4"):
            raise ValueError("autopilot must be 'ardupilot' or 'px4'")
        params = ParamStore(sysid, features or {}, None)
        boat = Boat(path, params, energy_wh=energy_wh, t0_s=self.clock() - self.t0)
        spec = LinkSpec("boat", (bind_host, local_port), (remote_host, remote_port), rates_with(BOAT_RATES_HZ, rates_hz))
        node = MavlinkNode(boat, sysid, [spec], datum, self.clock, 0, profile="boat", boat_autopilot=autopilot,
                           security=NodeSecurity(signing_key))
        return self._register(node)

    # ---- running ----------------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> None:
        """Serve until ``stop()`` (or for ``duration_s``). Never raises on vehicle input."""
        start = self.clock()
        self.sim_t = max(self.sim_t, start - self.t0)  # vehicle time = wall time since t0
        next_step = self.t0 + self.sim_t + self.dt
        end = math.inf if duration_s is None else start + duration_s
        sel, dt = self.sel, self.dt
        while not self._stop.is_set():
            now = self.clock()
            if now >= end:
                break
            timeout = max(0.0, min(next_step, end) - now)
            for key, _ in sel.select(timeout):
                node, link = key.data
                sock = link.sock
                for _ in range(RECV_BURST):
                    try:
                        data, addr = sock.recvfrom(4096)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        break  # e.g. ICMP port unreachable reported on the socket
                    node.on_datagram(link, data, addr, self.clock())
            now = self.clock()
            if now >= next_step:
                n = 0
                while now >= next_step and n < MAX_CATCHUP:
                    self._step_all(dt)
                    next_step += dt
                    n += 1
                    if now >= next_step:  # catching up: each step's due streams leave with its state
                        self._send_telemetry(dt)
                if now >= next_step:
                    backlog = now - next_step + dt
                    if backlog <= MAX_BACKLOG_S:
                        # late (a loaded machine): integrate the rest in coarser steps, still exact
                        # for constant acceleration and stable for the PD law, so the vehicles'
                        # time stays on the wall clock
                        while next_step <= now:
                            h = min(COARSE_STEPS * dt, now - next_step + dt)
                            self._step_all(h)
                            next_step += h
                    else:  # stalled (suspended?): jump the clock, the vehicles stand still
                        self.overruns += 1
                        log.warning("sitl host stalled %.1f s: time jumped, vehicles frozen meanwhile", backlog)
                        self.sim_t = now - self.t0
                        next_step = now + dt
                self._send_telemetry(dt)

    def _send_telemetry(self, dt: float) -> None:
        """Telemetry on the physics clock: stamped with the state's time, sent on the step nearest
        each stream's due time (a 50 Hz stream leaves every second 100 Hz step), also for each
        step of a late loop's catch-up."""
        t_state, half_step = self.t0 + self.sim_t, 0.5 * dt
        for node in self.nodes:
            try:
                node.send_due(t_state, half_step)
            except Exception:  # noqa: BLE001
                self._fault(node, "telemetry")

    def _step_all(self, h: float) -> None:
        self.sim_t += h
        t = self.sim_t
        for node in self.nodes:
            try:
                node.vehicle.step(h, t)
            except Exception:  # noqa: BLE001 - one vehicle's bug must not stop the others
                self._fault(node, "physics step")
        self.steps += 1
        if self.truth is not None and t >= self._truth_next:
            self._write_truth(t)

    # ---- ground truth -----------------------------------------------------------------------
    def record_truth(self, path: str, rate_hz: float = 50.0) -> None:
        """From now on write every vehicle's true position (``cduuf_mav.truth`` format, columns
        by system id in the order added) to ``path`` at ``rate_hz`` of vehicle time, on the
        physics steps (the first step at or after each due time)."""
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 1000):
            raise ValueError("truth rate must be in (0, 1000] Hz")
        self.truth = TruthWriter(path, [n.sysid for n in self.nodes], prefix="uav")
        self.truth_period_s = 1.0 / rate_hz
        self._truth_next = self.sim_t

    def _write_truth(self, t: float) -> None:
        assert self.truth is not None
        self.truth.write(self._unix_at_t0 + t, t, [n.vehicle.pos for n in self.nodes])
        period = self.truth_period_s
        self._truth_next = (math.floor(t / period + 1e-9) + 1) * period
        if self.truth.failed:
            self.truth = None

    def _fault(self, node: MavlinkNode, where: str) -> None:
        node.counters["faults"] = node.counters.get("faults", 0) + 1
        if node.counters["faults"] <= 3 or node.counters["faults"] % 1000 == 0:
            log.exception("sysid %d: %s failed (%d faults so far)", node.sysid, where, node.counters["faults"])

    def start(self) -> Host:
        """Run in a daemon thread; returns self."""
        if self._thread is not None:
            raise RuntimeError("host already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run_logged, name="sitl-host", daemon=True)
        self._thread.start()
        return self

    def _run_logged(self) -> None:
        try:
            self.run()
        except Exception:
            log.exception("sitl host loop crashed")
            raise

    def request_stop(self) -> None:
        """Ask the loop to end (safe from a signal handler or another thread)."""
        self._stop.set()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the loop (and its thread), close every socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        for node in self.nodes:
            for lk in node.links:
                try:
                    self.sel.unregister(lk.sock)
                except (KeyError, ValueError):
                    pass
            node.close()
        self.nodes.clear()
        if self.truth is not None:
            self.truth.close()
            self.truth = None

    def __enter__(self) -> Host:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def node(self, sysid: int) -> MavlinkNode:
        for n in self.nodes:
            if n.sysid == sysid:
                return n
        raise KeyError(sysid)


def _noise_fn(vehicle: Vehicle) -> Callable[[], tuple[list[float], list[float]]]:
    import random

    d = vehicle.disturbance
    rng = random.Random(d.seed + 7919)

    def measured() -> tuple[list[float], list[float]]:
        p, v = vehicle.pos, vehicle.vel
        sp, sv = d.noise_pos_m, d.noise_vel_mps
        return ([p[k] + rng.gauss(0.0, sp) for k in range(3)] if sp > 0 else p,
                [v[k] + rng.gauss(0.0, sv) for k in range(3)] if sv > 0 else v)

    return measured


def uav_config(instance: int, **kw: Any) -> UavConfig:
    """A ``UavConfig`` for ``instance`` with keyword overrides."""
    return UavConfig(instance=instance, **kw)


def start_uavs(configs: Sequence[UavConfig], physics_hz: float = 100.0) -> Host:
    """Start a host with ``configs`` in a background thread (stop it with ``host.stop()``)."""
    host = Host(physics_hz)
    try:
        for cfg in configs:
            host.add_uav(cfg)
    except Exception:
        host.stop()
        raise
    return host.start()


def start_boat(path: UsvPath, sysid: int, local_port: int, remote_port: int,
               datum: tuple[float, float, float] = DEFAULT_DATUM, features: Mapping[str, float] | None = None,
               autopilot: str = "ardupilot", remote_host: str = "127.0.0.1", bind_host: str = "127.0.0.1",
               rates_hz: Mapping[str, float] | None = None, signing_key: Any = None) -> Host:
    """Start an emulated surface boat in a background thread: MAV_TYPE_SURFACE_BOAT with an
    ArduPilot-Rover (``autopilot="ardupilot"``, AUTO mode 10) or PX4 heartbeat, moving along
    ``path`` (``path.state(t)``, t = 0 at start, ENU about ``datum``), sending HEARTBEAT,
    SYS_STATUS, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, BATTERY_STATUS from ``local_port`` to
    ``remote_host:remote_port``, and answering the parameter protocol (``LF_<FEATURE>`` params).
    Returns the running ``Host``; call ``.stop()`` when done."""
    host = Host(physics_hz=50.0)
    try:
        host.add_boat(path, sysid, local_port, remote_port, datum, features, autopilot, bind_host, remote_host, rates_hz,
                      signing_key=signing_key)
    except Exception:
        host.stop()
        raise
    return host.start()
