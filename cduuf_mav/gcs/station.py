"""The ground station: every UAV over a vehicle link, every USV over the Zenoh fleet view, the
controller's tick at a fixed rate in between.

Sequence (:meth:`GroundStation.setup` then :meth:`GroundStation.run`):

1. open Zenoh, subscribe to the fleet view, declare the assignment / diagnostics publishers;
2. connect every UAV link (in parallel), read its landing features ``LF_<NAME>`` and limit
   ``CDUUF_ACC_MAX`` (scenario values where a vehicle does not answer; the source of every value
   is reported);
3. build the controller and warm it up once (first solves build the model);
4. per UAV: stream the hold setpoint for ``hold_stream_s``, arm, switch to offboard (PX4 order);
5. report ``ready``; wait until USVs are heard (mission clock = the USVs' ``t_s``);
6. loop at ``rate_hz``: snapshot (newest samples, aligned, stale rules) -> ``Controller.tick`` ->
   one acceleration setpoint per controlled UAV -> publish, record, touchdown detection;
7. the mission ends when every UAV is down (or lost) for ``linger_s``, at the time limit, or on
   stop; every UAV still linked is then commanded to land (and disarmed once on the surface).

Events go to ``on_event(dict)`` (the ``cduuf gcs`` command prints them; ``cduuf up`` reads them).
Frames: ENU everywhere here; NED only inside the vehicle links.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cduuf_mav.config import ControllerConfig
from cduuf_mav.cpu_layout import pin_current_thread, unpin_current_thread
from cduuf_mav.fleet import FleetSnapshot, TickDiagnostics, TickResult
from cduuf_mav.gcs.snapshot import StaleRules, UavInput, build_snapshot, lost_margins_m, mission_epoch_unix_s
from cduuf_mav.gcs.touchdown import Touchdown, TouchdownDetector, TouchdownRules
from cduuf_mav.results import TrajectoryRecorder
from cduuf_mav.scenario import Scenario
from cduuf_mav.usv_schema import DEFAULT_FLEET, usv_id_from_key
from cduuf_mav.vehicle_link.base import LinkError, VehicleLink, hold_accel_enu
from cduuf_mav.zenoh_config import ZenohOptions

log = logging.getLogger(__name__)

EventSink = Callable[[dict[str, Any]], None]
ALIGN_WINDOW = 15
"""Ticks over which the newest sample's age at tick start is measured (median) before a phase shift."""
ALIGN_TARGET_S = 0.003
"""Aimed-for age of the newest UAV sample when a tick starts (s): a margin for arrival jitter."""
ALIGN_TOLERANCE_S = 0.0025
"""No shift while the median age is within the target +- this (s)."""
LINKS = ("pymavlink", "mavsdk")
TICK_TRIGGERS = ("telemetry", "clock")
TRIGGER_ALIGN_TARGET_S = 0.001
"""Telemetry-triggered ticks: the bursts are aimed at this long before the scheduled time (s),
early in the slot (the prewarm ends just before the slot opens)."""
TRIGGER_ALIGN_TOLERANCE_S = 0.001
"""Telemetry-triggered ticks: no phase shift while the bursts' median phase is within this of
the target (s)."""
COMMAND_HISTORY = 16
"""Setpoints kept per UAV for the prediction to actuation (0.64 s at 25 Hz: past the lost threshold)."""
PREWARM_HISTORY = 16
"""Prewarms whose longest duration sets the next prewarm's start (``GcsSettings.prewarm_gap_s``)."""


class GcsError(RuntimeError):
    """The ground station cannot start (a vehicle not heard, a port busy, a bad option)."""


@dataclass(frozen=True)
class GcsSettings:
    """Options of a ground-station run. Rates in Hz, times in s (mission clock for
    ``time_limit_s``; None = the scenario's ``duration_s``, counted from the ground station's
    start when the USVs started more than 1 s before it). ``align_to_telemetry``: keep the
    rate fixed but shift the schedule's phase so ticks start just after UAV telemetry arrives.
    ``require_vehicle_features``: refuse to start when a UAV does not give its ``LF_*``
    parameters (explicit fleets, no scenario values to fall back on)."""

    link: str = "pymavlink"
    rate_hz: float = 25.0
    host: str = "127.0.0.1"
    api_port_base: int = 14540
    fleet: str = DEFAULT_FLEET
    zenoh: ZenohOptions | None = None
    time_limit_s: float | None = None
    linger_s: float = 1.0
    usv_stale_s: float = 0.5
    """Floor of a USV's stale limit, max(floor, ``usv_stale_k`` x its smoothed arrival interval)."""
    usv_stale_k: float = 5.0
    usv_accel_max_mps2: float = 1.0
    usv_error_bound_m: float = 0.5
    """A USV is used while 0.5 ``usv_accel_max_mps2`` a^2 <= this, a its newest sample's age (docs/zenoh.md)."""
    stale: StaleRules = field(default_factory=StaleRules)
    touchdown: TouchdownRules = field(default_factory=TouchdownRules)
    connect_timeout_s: float = 20.0
    usv_wait_s: float = 20.0
    hold_stream_s: float = 1.0
    progress_period_s: float = 0.5
    switch_interval_s: float = 0.0005
    prewarm: bool = True
    """Run the tick's side-effect-free parts once just before each tick (``_prewarm``)."""
    prewarm_gap_s: float = 0.0003
    """The prewarm starts this long plus its own recent duration (the longest of the last
    ``PREWARM_HISTORY`` prewarms) before the tick, so that it ends just before the tick."""
    loop_cpu: int | None = None
    """Pin the control loop's thread to this CPU while the mission runs (``cduuf_mav.cpu_layout``;
    ``cduuf up`` picks the last CPU and keeps the emulators off it). None: not pinned."""
    realtime_priority: int = 0
    """> 0: run the loop thread under SCHED_FIFO at this priority while the mission runs (needs
    CAP_SYS_NICE; silently not used otherwise). Off by default."""
    align_to_telemetry: bool = True
    tick_trigger: str = "telemetry"
    """``telemetry`` (default; pymavlink links): the slot of a tick opens ``trigger_early_s`` before its
    scheduled time; the tick starts as soon as every live UAV whose next sample is due within
    the slot (its last arrival plus its smoothed arrival interval) has one that arrived since the
    slot opened, at the latest ``trigger_late_s`` after the scheduled time; the slots follow the
    telemetry's phase (modulo its interval). ``clock``: ticks start at their scheduled time
    (phase aligned to the telemetry, ``align_to_telemetry``), ~3 ms after the burst. MAVSDK links
    always run on the clock (no kernel receive stamps there)."""
    trigger_early_s: float = 0.003
    trigger_late_s: float = 0.003
    trigger_spin: bool | None = None
    """Telemetry-triggered ticks: poll the sockets without sleeping while waiting for the burst
    (the slot is at most trigger_early_s + trigger_late_s) instead of sleeping in select. None
    (default): spin only when the loop has a CPU of its own (``loop_cpu`` set and the pin
    granted, as ``cduuf up`` does): on a CPU shared with the emulators, spinning delays their
    bursts past the slot (docs/gcs.md, *Measured*: ``python tools/bench_gcs.py --no-pin
    --trigger-spin on``)."""
    require_vehicle_features: bool = False
    recording_dir: Path | None = None
    predict_to_actuation: bool = True
    """Predict every vehicle to when this tick's setpoints will act (the tick's recent time to
    its sends plus the uplink delay, half the TIMESYNC round trip), UAVs through the setpoints
    recently sent (each from when it reached the vehicle), and widen the sampling margin over
    the sample's age plus that lead (docs/gcs.md, *Latency*). False: states at the tick's start,
    the last setpoint assumed throughout."""
    keepalive: bool = True
    """pymavlink links: run the setpoint keep-alive process (``cduuf_mav.gcs.keepalive``), which
    brakes every UAV to a stop and holds it there when this process goes silent (frozen, stalled
    or crashed) for ``keepalive_silence_periods`` tick periods."""
    keepalive_silence_periods: float = 3.0
    keepalive_give_up_s: float = 10.0
    """The keep-alive process stops after this long without a feed (the autopilots' failsafe then)."""
    retake_interval_s: float = 0.5
    """A UAV heard, armed and out of offboard (its own failsafe put it in Hold or Land: e.g. after
    a ground-station stall longer than COM_OF_LOSS_T) and not down on a deck is asked for offboard
    again every this many seconds, the setpoint stream kept going (PX4's rule). 0: never."""
    signing_key: Any = None
    """A :class:`cduuf_mav.signing.SigningKey`: MAVLink 2 signing on every vehicle link (and the
    keep-alive's setpoints); None: unsigned. The MAVSDK link cannot sign (refused)."""


@dataclass
class TickTiming:
    """perf_counter stamps (s) of one tick, for the benchmark: scheduled start, actual start,
    arrival of the newest UAV sample used, snapshot built, controller returned, last send."""

    scheduled: float
    start: float
    newest_arrival: float
    built: float
    solved: float
    sent: float
    solver_s: float
    cpu_s: float = 0.0
    """CPU time of the loop thread from tick start to the last send (s): wall time minus this
    is time the thread waited (for the GIL, or descheduled by the OS)."""
    prewarm_s: float = 0.0
    """Duration of the prewarm before this tick (s; 0: none ran)."""


@dataclass
class RunOutcome:
    """What a run did: why it ended, the touchdowns, the trajectory recorder, the timings."""

    reason: str
    touchdowns: dict[int, Touchdown]
    recorder: TrajectoryRecorder
    timings: list[TickTiming]
    min_distance_m: float
    param_sources: dict[int, dict[str, tuple[float, str]]]
    fallback_counts: dict[str, int]
    lost_uavs: list[int]
    ticks: int
    vehicle_rows: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    """per tick: mission time (s), uav_controlled (n_a,) bool, uav_margin_m (n_a,) m (the total the
    CBF used), lost margin (n_a,) m (its lost-UAV part: the widened separation itself)."""
    stall_pumps: int = 0
    """pymavlink: times the link hub's thread had to pump because a tick stalled the loop."""
    sampling_margin_scale: float = 0.0
    """the configuration's ``sampling_margin_scale`` the run used."""
    retakes: dict[int, int] = field(default_factory=dict)
    """per UAV id: times it came back into offboard after the ground station asked (re-taken)."""
    security: dict[int, dict[str, int]] = field(default_factory=dict)
    """per UAV id: frames its link refused (binding, signature; ``security_counters``) and
    accepted signed, up to the end of the mission (landing commands included)."""


@dataclass
class PhaseAligner:
    """Phase-locks a fixed-rate schedule to the telemetry: feed it, every tick, the age of the
    newest UAV sample at tick start; every ``window`` ticks, when the median age is off
    ``target_s`` by more than ``tolerance_s`` (and below a period), it returns the shift (s) to
    subtract from the schedule's origin (positive: earlier, when samples wait; negative: later,
    when they are about to come). The rate is unchanged."""

    window: int = ALIGN_WINDOW
    target_s: float = ALIGN_TARGET_S
    tolerance_s: float = ALIGN_TOLERANCE_S
    shifts: int = 0
    _ages: list[float] = field(default_factory=list)

    def update(self, age_s: float, period_s: float) -> float:
        self._ages.append(age_s)
        if len(self._ages) < self.window:
            return 0.0
        w = float(np.median(self._ages))
        self._ages.clear()
        if abs(w - self.target_s) > self.tolerance_s and w < period_s:
            self.shifts += 1
            return w - self.target_s
        return 0.0


def telemetry_phase_s(age_s: float, intervals_s: Sequence[float], period_s: float) -> float:
    """The newest sample's age at a tick's scheduled time (s), wrapped into +- half the UAVs'
    median arrival interval: a sample that came just after the slot and one a whole interval
    earlier are the same telemetry phase (unwrapped, their ages read -3 and +17 ms and the
    median hunts). Unchanged when no interval is known or it is not below the period."""
    known = [x for x in intervals_s if x == x]
    if not known:
        return age_s
    step = float(np.median(known))
    if not 0.0 < step < period_s:
        return age_s
    return (age_s + 0.5 * step) % step - 0.5 * step


def burst_complete(links: Sequence[VehicleLink], opens: float, deadline: float) -> bool:
    """Telemetry-triggered ticks: True when every live UAV whose next sample is due within the
    slot (its last arrival plus its smoothed arrival interval <= ``deadline``; perf_counter s)
    has a sample that arrived at or after ``opens``. UAVs with no sample yet, a dead link, or
    whose telemetry phase falls outside the slot are not waited for; a live UAV whose arrival
    interval is still unknown (NaN) is."""
    for ln in links:
        smp = ln.latest_sample()
        if smp is None or smp.t_recv_mono_s >= opens or not ln.link_alive():
            continue
        step = ln.arrival_interval_s
        if not step == step or smp.t_recv_mono_s + step <= deadline:  # unknown interval: wait
            return False
    return True


MAVSDK_NO_SIGNING = ("the MAVSDK link cannot sign: MAVSDK 4.x has no MAVLink 2 signing (no key, no signed sends), "
                     "so a signing vehicle would ignore every command and setpoint of it; fly the pymavlink link, "
                     "or fly unsigned (no --signing-key; cduuf up --no-signing)")


def make_link(kind: str, uav_id: int, port: int, host: str, accel_limit_mps2: float,
              frame_hook: Any = None, hub: Any = None, signing_key: Any = None) -> VehicleLink:
    """A vehicle link of ``kind`` (``pymavlink`` or ``mavsdk``) for UAV ``uav_id`` listening on
    ``host:port``; pymavlink links share ``hub`` (a :class:`~cduuf_mav.vehicle_link.hub.LinkHub`).
    ``signing_key``: MAVLink 2 signing (pymavlink only; GcsError for MAVSDK)."""
    if kind == "pymavlink":
        from cduuf_mav.vehicle_link.pymavlink_link import PymavlinkLink

        return PymavlinkLink(uav_id, port, host=host, accel_limit_mps2=accel_limit_mps2, frame_hook=frame_hook, hub=hub,
                             signing_key=signing_key)
    if kind == "mavsdk":
        if signing_key is not None:
            raise GcsError(MAVSDK_NO_SIGNING)
        from cduuf_mav.vehicle_link.mavsdk_link import MavsdkLink

        return MavsdkLink(uav_id, port, host=host, accel_limit_mps2=accel_limit_mps2)
    raise GcsError(f"unknown link {kind!r}: use one of {LINKS}")


def explicit_fleet(n_uav: int, n_usv: int, features: Sequence[tuple[str, str]], duration_s: float = 600.0) -> Scenario:
    """A stand-in Scenario for a fleet given by counts only (``cduuf gcs --uavs N --usvs M``):
    UAV features must then come from the vehicles' parameters (placeholders 0 here), limits from
    CDUUF_ACC_MAX / MPC_ACC_HOR_MAX (10 m/s^2 if neither answers), USVs only from Zenoh."""
    from cduuf_mav.paths import StationaryPath
    from cduuf_mav.scenario import FeatureDecl, UavDecl, UsvDecl

    if n_uav < 1 or n_usv < 1:
        raise GcsError("--uavs and --usvs must be >= 1")
    decls = [FeatureDecl(n, r) for n, r in features]  # type: ignore[arg-type]
    zero = {n: 0.0 for n, _ in features}
    return Scenario(name=f"explicit-{n_uav}x{n_usv}", duration_s=duration_s, features=decls,
                    uavs=[UavDecl(features=dict(zero)) for _ in range(n_uav)],
                    usvs=[UsvDecl(path=StationaryPath(), features=dict(zero)) for _ in range(n_usv)])


def _uplink_s(ln: VehicleLink) -> float:
    """One-way delay to the vehicle (s): half the link's shortest recent TIMESYNC round trip, 0
    when unknown."""
    rtt = getattr(ln, "round_trip_s", math.nan)
    return 0.5 * rtt if rtt == rtt and rtt < 1.0 else 0.0


def _min_pair_distance(q: np.ndarray) -> float:
    n = len(q)
    if n < 2:
        return math.inf
    d = q[:, None, :] - q[None, :, :]
    dist = np.sqrt((d * d).sum(-1))
    dist[np.diag_indices(n)] = np.inf
    return float(dist.min())


class GroundStation:
    """One ground-station run of ``scenario`` (see the module docstring)."""

    def __init__(self, scenario: Scenario, config: ControllerConfig, settings: GcsSettings,
                 on_event: EventSink | None = None, recorder: Any = None) -> None:
        if settings.link not in LINKS:
            raise GcsError(f"unknown link {settings.link!r}: use one of {LINKS}")
        if not 1.0 <= settings.rate_hz <= 500.0:
            raise GcsError(f"rate must be within 1..500 Hz, got {settings.rate_hz}")
        if settings.signing_key is not None and settings.link != "pymavlink":
            raise GcsError(MAVSDK_NO_SIGNING)
        if settings.tick_trigger not in TICK_TRIGGERS:
            raise GcsError(f"unknown tick trigger {settings.tick_trigger!r}: use one of {TICK_TRIGGERS}")
        slot = settings.trigger_early_s + settings.trigger_late_s
        if not (settings.trigger_early_s >= 0 and settings.trigger_late_s >= 0 and slot < 0.5 / settings.rate_hz):
            raise GcsError(f"trigger slot {settings.trigger_early_s} + {settings.trigger_late_s} s must be >= 0 and under "
                           f"half the period ({0.5 / settings.rate_hz:g} s)")
        self.scenario = scenario
        self.config = config
        self.settings = settings
        self.on_event = on_event or (lambda e: None)
        self.recorder = recorder  # cduuf_mav.recording Recorder (frames, USV samples, ticks) or None
        self.slot_spin = False  # the last run polled without sleeping in the trigger's slots
        self.n_uav, self.n_usv = len(scenario.uavs), len(scenario.usvs)
        self.uav_ids = tuple(range(1, self.n_uav + 1))
        self.usv_ids = tuple(range(1, self.n_usv + 1))
        self.links: list[VehicleLink] = []
        self.hub: Any = None  # the pymavlink links' LinkHub (one receiver for all)
        self.session: Any = None
        self.fleet_view: Any = None
        self.publisher: Any = None
        self.controller: Any = None
        self.uav_features = scenario.uav_feature_matrix()
        self.uav_limits = np.array([u.accel_limit_mps2 for u in scenario.uavs], dtype=float)
        self.param_sources: dict[int, dict[str, tuple[float, str]]] = {}
        self.stop_event = threading.Event()
        self.keepalive: Any = None  # cduuf_mav.gcs.keepalive.KeepAlive while it runs
        self._lead_s = 0.0  # s, the last tick's prediction lead
        self._closed = False

    # ---- events -------------------------------------------------------------------------------
    def _emit(self, event: str, **fields: Any) -> None:
        try:
            self.on_event({"event": event, **fields})
        except Exception:  # noqa: BLE001 - a broken sink never stops the station
            pass

    # ---- setup --------------------------------------------------------------------------------
    def setup(self) -> None:
        """Steps 1-4 of the module docstring. Raises GcsError (the caller then calls close)."""
        from cduuf_mav.controller import Controller
        from cduuf_mav.fleet_view import FleetView
        from cduuf_mav.gcs.publish import GcsPublisher
        from cduuf_mav.zenoh_config import ZenohConfigError, open_session

        s = self.settings
        try:
            self.session = open_session(s.zenoh)
        except ZenohConfigError as exc:
            raise GcsError(str(exc)) from exc
        self.fleet_view = FleetView(
            self.session, s.fleet, usv_ids=self.usv_ids, feature_names=self.scenario.feature_names,
            stale_after_s=s.usv_stale_s, stale_k=s.usv_stale_k, accel_max_mps2=s.usv_accel_max_mps2,
            error_bound_m=s.usv_error_bound_m,
        )
        hook = None
        if self.recorder is not None:
            rec = self.recorder
            self.fleet_view.add_listener(
                lambda key, payload, t, _state, _reason: rec.usv_sample(usv_id_from_key(key) or 0, payload, t))

            def hook(direction: str, data: bytes, sysid: int, t: float) -> None:
                (rec.mavlink_in if direction == "in" else rec.mavlink_out)(data, sysid, t)
        self.publisher = GcsPublisher(self.session, s.fleet)
        if s.link == "pymavlink":
            from cduuf_mav.vehicle_link.hub import LinkHub

            self.hub = LinkHub()
        self.links = [
            make_link(s.link, uid, s.api_port_base + uid - 1, s.host, float(self.uav_limits[uid - 1]), hook, self.hub,
                      s.signing_key)
            for uid in self.uav_ids
        ]
        self._emit("connecting", link=s.link, ports=[s.api_port_base + k for k in range(self.n_uav)])
        self._parallel("connect", lambda ln: ln.connect(s.connect_timeout_s))
        self._parallel("first state sample", lambda ln: _wait_sample(ln, 5.0))
        self._read_params()
        self.controller = Controller(self.config, self.scenario.feature_rules, self.n_uav, self.n_usv)
        self._warm_up()
        for ln in self.links:
            ln.start_hold_stream()
        time.sleep(s.hold_stream_s)
        self._parallel("arm", lambda ln: ln.arm(5.0))
        self._parallel("offboard", lambda ln: ln.start_offboard(5.0))
        self._start_keepalive()
        self._emit("ready", backend=str(getattr(self.controller, "backend_name", "?")), params=self._param_report())

    def _start_keepalive(self) -> None:
        """The keep-alive process over the pymavlink links' sockets (``GcsSettings.keepalive``)."""
        s = self.settings
        if not s.keepalive or s.link != "pymavlink":
            return
        from cduuf_mav.gcs.keepalive import KeepAlive

        eps = [getattr(ln, "keepalive_endpoint", lambda: None)() for ln in self.links]
        known = [ep for ep in eps if ep is not None]
        if len(known) != len(eps):
            log.warning("keep-alive not started: a vehicle address is unknown")
            return
        silence = s.keepalive_silence_periods / s.rate_hz
        self.keepalive = KeepAlive(known, silence_s=silence, give_up_s=s.keepalive_give_up_s, signing_key=s.signing_key)
        for ln in self.links:
            ln.keepalive_yield_after_s = silence  # type: ignore[attr-defined]

    def _stop_keepalive(self) -> None:
        ka, self.keepalive = self.keepalive, None
        if ka is None:
            return
        for ln in self.links:
            if hasattr(ln, "keepalive_yield_after_s"):
                ln.keepalive_yield_after_s = None
        _quiet(ka.close)

    def _parallel(self, what: str, fn: Callable[[VehicleLink], None]) -> None:
        with ThreadPoolExecutor(max_workers=max(1, len(self.links))) as ex:
            futs = [(ln, ex.submit(fn, ln)) for ln in self.links]
            errors = []
            for ln, f in futs:
                try:
                    f.result()
                except LinkError as exc:
                    errors.append(str(exc))
                except Exception as exc:  # noqa: BLE001
                    errors.append(f"UAV {ln.uav_id}: {what}: {type(exc).__name__}: {exc}")
        if errors:
            raise GcsError(f"{what} failed: " + "; ".join(errors))

    def _read_params(self) -> None:
        names = {f"LF_{n.upper()}": k for k, n in enumerate(self.scenario.feature_names)}
        wanted = list(names) + ["CDUUF_ACC_MAX", "MPC_ACC_HOR_MAX"]
        got: dict[int, dict[str, float]] = {}

        def read(ln: VehicleLink) -> None:
            got[ln.uav_id] = ln.read_params(wanted, 3.0)

        self._parallel("read parameters", read)
        missing = []
        for ln in self.links:
            i = ln.uav_id - 1
            vals = got.get(ln.uav_id, {})
            src: dict[str, tuple[float, str]] = {}
            for pname, k in names.items():
                if pname in vals and math.isfinite(vals[pname]):
                    self.uav_features[i, k] = vals[pname]
                    src[pname] = (vals[pname], "vehicle")
                else:
                    src[pname] = (float(self.uav_features[i, k]), "scenario")
                    missing.append(f"UAV {ln.uav_id} {pname}")
            for pname in ("CDUUF_ACC_MAX", "MPC_ACC_HOR_MAX"):  # PX4 proper has only the second
                acc = vals.get(pname)
                if acc is not None and math.isfinite(acc) and acc > 0:
                    self.uav_limits[i] = acc
                    src["CDUUF_ACC_MAX"] = (acc, "vehicle" if pname == "CDUUF_ACC_MAX" else "vehicle MPC_ACC_HOR_MAX")
                    break
            else:
                src["CDUUF_ACC_MAX"] = (float(self.uav_limits[i]), "scenario")
            ln.accel_limit_mps2 = float(self.uav_limits[i])
            self.param_sources[ln.uav_id] = src
        if missing and self.settings.require_vehicle_features:
            raise GcsError("landing features not readable from the vehicles (no scenario to fall back on): " + ", ".join(missing))

    def _param_report(self) -> dict[str, dict[str, list[Any]]]:
        return {str(u): {k: [v, w] for k, (v, w) in d.items()} for u, d in self.param_sources.items()}

    def _warm_up(self) -> None:
        """One tick on the scenario's USV states at t = 0 and the UAVs' current states, so the
        first real tick does not pay for building the model. Its result is discarded."""
        q = np.zeros((self.n_uav, 3))
        for k, ln in enumerate(self.links):
            smp = ln.latest_sample()
            if smp is not None:
                q[k] = smp.position_enu_m
        eta, nu, tau = self.scenario.usv_states(0.0)
        snap = FleetSnapshot(
            t_s=0.0, uav_ids=self.uav_ids, uav_position_enu_m=q, uav_velocity_enu_mps=np.zeros((self.n_uav, 3)),
            uav_features=self.uav_features, uav_accel_limit_mps2=self.uav_limits, usv_ids=self.usv_ids,
            usv_position_enu_m=eta, usv_velocity_enu_mps=nu, usv_accel_enu_mps2=tau,
            usv_features=self.scenario.usv_feature_matrix(0.0),
        )
        self.controller.tick(snap)

    # ---- the loop -----------------------------------------------------------------------------
    def _wait_usvs(self) -> float | None:
        """Wait until every USV is heard (or ``usv_wait_s``, then at least one); returns the
        mission epoch (wall-clock s of mission time 0), None if stopped first."""
        deadline = time.monotonic() + self.settings.usv_wait_s
        while not self.stop_event.is_set():
            heard = [self.fleet_view.latest(j) for j in self.usv_ids]
            got = [h[0] for h in heard if h is not None]
            if len(got) == self.n_usv or (got and time.monotonic() > deadline):
                epoch = mission_epoch_unix_s([g.stamp_unix_s for g in got], [g.t_s for g in got])
                assert epoch is not None
                return epoch
            if time.monotonic() > deadline + 10.0:
                raise GcsError(f"no USV heard on Zenoh fleet {self.settings.fleet!r} within {self.settings.usv_wait_s:.0f} s")
            time.sleep(0.02)
        return None

    def run(self) -> RunOutcome:
        """Steps 5-7 of the module docstring; returns the outcome (also when stopped).

        While it runs, the interpreter's thread switch interval is lowered to
        ``switch_interval_s`` so the loop thread waits less for the GIL held by other threads
        (Zenoh's callbacks; the MAVSDK links' threads), and the pymavlink links' hub is taken over
        by the loop (it receives between ticks, no receiver thread runs during a tick)."""
        previous = sys.getswitchinterval()
        sys.setswitchinterval(self.settings.switch_interval_s)
        sched = _enter_realtime(self.settings.realtime_priority)
        pinned = pin_current_thread(self.settings.loop_cpu)
        spin = self.settings.trigger_spin
        self.slot_spin = spin if spin is not None else pinned is not None  # auto: on a CPU of its own
        try:
            return self._run()
        finally:
            sys.setswitchinterval(previous)
            unpin_current_thread(pinned)
            _leave_realtime(sched)
            if self.hub is not None:
                self.hub.give_back()

    def _run(self) -> RunOutcome:
        s = self.settings
        recorder = TrajectoryRecorder(self.uav_ids, self.usv_ids, self.scenario.feature_names,
                                      self.uav_features.copy(), self.scenario.feature_rules)
        try:
            epoch = self._wait_usvs()
        except GcsError:
            self._end_mission()
            raise
        if epoch is None:
            self._end_mission()
            self._emit("end", reason="stopped", landed=0, ticks=0, min_distance_m=math.inf, touchdowns={})
            return RunOutcome("stopped", {}, recorder, [], math.inf, self.param_sources, {}, [], 0)
        period = 1.0 / s.rate_hz
        limit = s.time_limit_s
        if limit is None:  # the scenario's duration, counted from our start if the USVs began earlier
            t_now = time.time() - epoch
            limit = self.scenario.duration_s + (t_now if t_now > 1.0 else 0.0)
        detector = TouchdownDetector(s.touchdown)
        timings: list[TickTiming] = []
        fallback_counts: dict[str, int] = {}
        last_accel = np.zeros((self.n_uav, 3))
        min_dist = math.inf
        lost_ever: set[int] = set()
        vehicle_rows: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []
        all_down_since: float | None = None
        next_progress = 0.0
        reason = "time limit"
        self._emit("started", epoch_unix_s=epoch, rate_hz=s.rate_hz, time_limit_s=limit)
        t_start = time.perf_counter()
        k = 0
        self.phase_shifts = 0
        hub = self.hub
        trigger = s.tick_trigger == "telemetry" and hub is not None
        if trigger:  # aim the slots at the telemetry: the newest arrival just before the scheduled time
            aligner = (PhaseAligner(target_s=TRIGGER_ALIGN_TARGET_S, tolerance_s=TRIGGER_ALIGN_TOLERANCE_S)
                       if s.align_to_telemetry else None)
        else:
            aligner = PhaseAligner() if s.align_to_telemetry else None
        if hub is not None:
            hub.take()  # the loop receives from now on, between ticks
        links = self.links
        limits = self.uav_limits
        limits_col = limits[:, None]
        margin_scale = float(getattr(self.config, "sampling_margin_scale", 0.0))
        gc_was_enabled = gc.isenabled()
        warm_durations: deque[float] = deque([0.001], maxlen=PREWARM_HISTORY)  # s, the recent prewarms'
        opens = deadline = 0.0
        spin = self.slot_spin
        retake_asked: dict[int, float] = {}  # UAV index -> perf_counter of the last offboard request
        history: list[deque[tuple[float, list[float]]]] = [deque(maxlen=COMMAND_HISTORY) for _ in self.links]
        send_spans: deque[float] = deque([0.002], maxlen=15)  # s, tick start -> last send, recent ticks
        predict = s.predict_to_actuation
        self._lead_s = 0.0
        retakes: dict[int, int] = {}

        def burst_in() -> bool:
            return burst_complete(links, opens, deadline)

        while True:
            scheduled = t_start + k * period
            opens = scheduled - s.trigger_early_s if trigger else scheduled
            delay = opens - time.perf_counter()
            if delay < -period:  # overran by more than a period: skip the missed slots
                k = int((time.perf_counter() - t_start) / period) + 1
                continue
            warm_s = 0.0
            if delay > 0.001:
                lead = s.prewarm_gap_s + max(warm_durations) if s.prewarm else 0.0
                warm_at = opens - lead if s.prewarm and delay > lead + 0.001 else None
                until = warm_at if warm_at is not None else opens - 0.0005
                stopped = (hub.pump_until(until, self.stop_event) if hub is not None
                           else self.stop_event.wait(until - time.perf_counter()))
                if warm_at is not None and not stopped:
                    w0 = time.perf_counter()
                    self._prewarm(period, margin_scale, last_accel)
                    warm_s = time.perf_counter() - w0
                    warm_durations.append(min(warm_s, 0.25 * period))
                    stopped = (hub.pump_until(opens - 0.0005, self.stop_event) if hub is not None
                               else self.stop_event.wait(max(0.0, opens - 0.0005 - time.perf_counter())))
                if stopped:
                    reason = "stopped"
                    break
            if trigger:  # start when the slot's samples are in (kernel arrival stamps), at the latest at the deadline
                deadline = scheduled + s.trigger_late_s
                while time.perf_counter() < opens:
                    pass
                if not burst_in() and hub.pump_until(deadline, self.stop_event, ready=burst_in, spin=spin):
                    reason = "stopped"
                    break
            else:
                while time.perf_counter() < scheduled:  # spin the last half millisecond
                    pass
                if hub is not None:
                    hub.poll()  # what arrived while spinning (or while the prewarm ran)
            if self.stop_event.is_set():
                reason = "stopped"
                break
            t0 = time.perf_counter()
            c0 = time.thread_time()
            if gc_was_enabled:
                gc.disable()  # no collection inside the tick; it runs after the sends
            now_unix = time.time()
            t_mission = now_unix - epoch
            # ---- snapshot ----
            inputs = []
            newest = -math.inf
            if predict:  # the setpoints act after our own work and the uplink delay
                uplink = [_uplink_s(ln) for ln in links]
                lead = float(np.median(send_spans)) + float(np.median(uplink))
            else:
                uplink, lead = [0.0] * len(links), 0.0
            self._lead_s = lead
            for i, ln in enumerate(links):
                smp = ln.latest_sample()
                if smp is None:
                    raise GcsError(f"UAV {ln.uav_id}: no state sample ever received")
                if smp.t_recv_mono_s > newest:
                    newest = smp.t_recv_mono_s
                cmds = [(t + uplink[i], a) for t, a in history[i]] if predict else ()
                inputs.append(UavInput(smp, ln.link_alive(), last_accel[i], limits[i], ln.status().offboard, cmds))
            fv = self.fleet_view.snapshot(now_unix)
            snap, ages = build_snapshot(t_mission + lead, now_unix, self.uav_ids, inputs, self.uav_features,
                                        limits, fv, s.stale, period, margin_scale, lead)
            t1 = time.perf_counter()
            # ---- solve ----
            try:
                result = self.controller.tick(snap)
            except Exception as exc:  # noqa: BLE001 - the contract says never; brake if it does
                result = self._brake(snap, exc)
            t2 = time.perf_counter()
            # ---- send ----
            acc = np.asarray(result.accel_enu_mps2, dtype=float).reshape(self.n_uav, 3)
            acc = np.clip(acc, -limits_col, limits_col)  # +-inf -> the limit
            acc[np.isnan(acc)] = 0.0
            acc[~snap.uav_controlled] = 0.0
            rows = acc.tolist()
            t3 = t2
            sent_at = [math.nan] * len(links)
            for i, ln in enumerate(links):
                if snap.uav_controlled[i]:
                    t3 = sent_at[i] = ln.send_accel_enu(tuple(rows[i]))
            last_accel = acc
            c3 = time.thread_time()
            send_spans.append(t3 - t0)
            for i, ts in enumerate(sent_at):
                if ts == ts:
                    history[i].append((now_unix + (ts - t0), rows[i]))
            if self.keepalive is not None:  # after the sends: what to brake from if we go silent
                self.keepalive.feed(snap.uav_controlled, snap.uav_velocity_enu_mps, acc, limits)
            if gc_was_enabled:
                gc.enable()
            d = result.diagnostics
            timings.append(TickTiming(scheduled, t0, newest, t1, t2, t3, float(d.solver_time_s), c3 - c0, warm_s))
            if aligner is not None:
                if trigger:
                    age = telemetry_phase_s(scheduled - newest, [ln.arrival_interval_s for ln in links], period)
                    t_start -= aligner.update(age, period)
                else:
                    t_start -= aligner.update(t0 - newest, period)
            # ---- bookkeeping (after the sends: not on the latency path) ----
            if d.fallback:
                fallback_counts[d.status] = fallback_counts.get(d.status, 0) + 1
            lost = [u for u, c in zip(self.uav_ids, snap.uav_controlled) if not c]
            lost_ever.update(lost)
            stale = [j for j, a in zip(fv.usv_ids, fv.available) if not a]
            self.publisher.publish(k, t_mission, now_unix, self.uav_ids, result, fallback_counts, stale, lost,
                                   {kk[9:]: v for kk, v in fv.counters.items() if kk.startswith("rejected_") and v},
                                   t3 - t0, fleet=fv)
            recorder.record_tick(snap, result)
            vehicle_rows.append((snap.t_s, snap.uav_controlled.copy(), np.asarray(snap.uav_margin_m, dtype=float).copy(),
                                 lost_margins_m(ages + self._lead_s, self._lost_mask(inputs, ages), s.stale, period)))
            if self.recorder is not None:
                self.recorder.decision(snap, result, now_unix)
            min_dist = min(min_dist, _min_pair_distance(snap.uav_position_enu_m))
            for td in detector.update(snap, result.assignment):
                self._emit("touchdown", uav=td.uav_id, usv=td.usv_id, t_s=td.t_s, error_m=td.error_m, speed_mps=td.speed_mps)
            if s.retake_interval_s > 0:
                self._retake(t0, snap.uav_controlled, detector.down, retake_asked, retakes)
            # done: every UAV down on a deck, or gone for good (link dead or disarmed; one that is
            # heard, armed and out of offboard is still to be re-taken, unless re-taking is off)
            done = all(u in detector.down or (u in lost and (s.retake_interval_s <= 0 or self._gone(i)))
                       for i, u in enumerate(self.uav_ids))
            if done:
                all_down_since = t_mission if all_down_since is None else all_down_since
            else:
                all_down_since = None
            if t0 >= next_progress:
                next_progress = t0 + s.progress_period_s
                self._emit("progress", t_s=round(t_mission, 3), assignment=[None if a is None else int(a) for a in result.assignment],
                           landed=len(detector.down), min_distance_m=round(min_dist, 4), lost=lost, stale=stale,
                           status=d.status, fallbacks=int(sum(fallback_counts.values())))
            k += 1
            if all_down_since is not None and t_mission - all_down_since >= s.linger_s:
                reason = "all down"
                break
            if t_mission >= limit:
                reason = "time limit"
                break
        self.phase_shifts = 0 if aligner is None else aligner.shifts
        if gc_was_enabled:
            gc.enable()
        self._stop_keepalive()  # the mission is over: no take-over of our own silence from here
        if hub is not None:
            hub.give_back()
        self._end_mission()
        self._emit("end", reason=reason, landed=len(detector.down), ticks=len(timings), min_distance_m=min_dist,
                   touchdowns={str(u): {"usv": t.usv_id, "t_s": t.t_s} for u, t in detector.down.items()})
        return RunOutcome(reason, dict(detector.down), recorder, timings, min_dist, self.param_sources,
                          fallback_counts, sorted(lost_ever), len(timings), vehicle_rows,
                          0 if hub is None else hub.stall_pumps, margin_scale, retakes, self.security_report())

    def security_report(self) -> dict[int, dict[str, int]]:
        """Per UAV id: its link's refused and accepted frames (pymavlink links; {} otherwise)."""
        out = {}
        for ln in self.links:
            fn = getattr(ln, "security_counters", None)
            if fn is not None:
                out[ln.uav_id] = dict(fn())
        return out

    def _gone(self, i: int) -> bool:
        """UAV index ``i`` cannot be re-taken: its link is dead or it is disarmed."""
        ln = self.links[i]
        return not ln.link_alive() or not ln.status().armed

    def _retake(self, now: float, controlled: np.ndarray, down: Mapping[int, Touchdown],
                asked: dict[int, float], retakes: dict[int, int]) -> None:
        """Ask the UAVs that are heard, armed, out of offboard and not down on a deck for offboard
        again (``GcsSettings.retake_interval_s`` apart); count and report those that came back."""
        for i, ln in enumerate(self.links):
            uid = ln.uav_id
            if controlled[i]:
                if i in asked:  # it was out and is ours again
                    del asked[i]
                    retakes[uid] = retakes.get(uid, 0) + 1
                    self._emit("retake", uav=uid, count=retakes[uid])
                continue
            if uid in down or not ln.link_alive():
                continue
            st = ln.status()
            if not st.armed or st.offboard or now - asked.get(i, -math.inf) < self.settings.retake_interval_s:
                continue
            if ln.request_offboard():
                asked[i] = now

    def _lost_mask(self, inputs: Sequence[UavInput], ages: np.ndarray) -> np.ndarray:
        """Per UAV: lost (link dead or newest sample older than the lost threshold), as in snapshot.py."""
        return np.array([not u.link_alive for u in inputs], dtype=bool) | (ages > self.settings.stale.uav_lost_after_s)

    def _prewarm(self, period: float, margin_scale: float, last_accel: np.ndarray) -> None:
        """Shortly before a tick, run its side-effect-free parts once on the current data and
        discard the result: the snapshot (links, fleet view, build_snapshot), the controller's
        pure parts (``Controller.prewarm``: input check, rows, bounds, the QP model re-loaded
        with the numbers it holds, solution check) and one setpoint encoding. On this shared VM
        the code and data of a tick are evicted from the CPU caches during the 30+ ms between
        ticks, which makes the same work 2-5x slower than back to back; this brings them back.
        The tick itself then does all of its work again, on the newest data."""
        try:
            now_unix = time.time()
            inputs = []
            for i, ln in enumerate(self.links):
                smp = ln.latest_sample()
                if smp is None:
                    return
                inputs.append(UavInput(smp, ln.link_alive(), last_accel[i], self.uav_limits[i], ln.status().offboard))
            fv = self.fleet_view.snapshot(now_unix)
            snap, _ = build_snapshot(0.0, now_unix, self.uav_ids, inputs, self.uav_features, self.uav_limits, fv,
                                     self.settings.stale, period, margin_scale, self._lead_s)
            self.controller.prewarm(snap)
            from cduuf_mav.mavlink_wire.setpoint import encode_accel_setpoint, encode_accel_setpoint_signed

            key = self.settings.signing_key
            if key is None:
                encode_accel_setpoint(0, 245, 190, 1, 1, 0, 0.0, 0.0, 0.0)
            else:  # the signed encoder (its hash) warmed too; timestamp 0: nothing is sent, no timestamp used up
                encode_accel_setpoint_signed(0, 245, 190, 1, 1, 0, 0.0, 0.0, 0.0, key, 1, 0)
        except Exception as exc:  # noqa: BLE001 - warming is optional, never fatal
            log.debug("prewarm skipped: %s", exc)

    def _brake(self, snap: FleetSnapshot, exc: Exception) -> TickResult:
        """The safe command if ``Controller.tick`` ever raised: brake every UAV within its limit."""
        acc = np.stack([hold_accel_enu(v, float(x)) for v, x in zip(snap.uav_velocity_enu_mps, self.uav_limits)])
        log.error("controller.tick raised %s: %s (braking)", type(exc).__name__, exc)
        return TickResult(acc, (None,) * self.n_uav,
                          TickDiagnostics("error", "gcs-brake", 0.0, 0.0, fallback=True, message=f"{type(exc).__name__}: {exc}"[:200]))

    def _end_mission(self) -> None:
        """Land every UAV still linked; disarm those already on the surface."""
        def finish(ln: VehicleLink) -> None:
            if not ln.link_alive():
                return
            ln.land(1.5)
            if ln.status().landed_state == 1:
                ln.disarm(1.0)

        with ThreadPoolExecutor(max_workers=max(1, len(self.links))) as ex:
            list(ex.map(lambda ln: _quiet(finish, ln), self.links))

    # ---- teardown -----------------------------------------------------------------------------
    def close(self) -> None:
        """Close links, publishers, the fleet view and the session. Idempotent, never raises."""
        if self._closed:
            return
        self._closed = True
        self._stop_keepalive()
        for ln in self.links:
            _quiet(ln.close)
        if self.hub is not None:
            _quiet(self.hub.close)
        for obj in (self.publisher, self.fleet_view):
            if obj is not None:
                _quiet(obj.close)
        if self.session is not None:
            _quiet(self.session.close)


def _enter_realtime(priority: int) -> tuple[int, int] | None:
    """SCHED_FIFO at ``priority`` for the calling thread; returns what to restore, None if not
    asked for or not permitted."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return None
    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        return old
    except (OSError, ValueError) as exc:
        log.info("real-time priority not available: %s", exc)
        return None


def _leave_realtime(old: tuple[int, int] | None) -> None:
    if old is not None:
        _quiet(lambda: os.sched_setscheduler(0, old[0], os.sched_param(old[1])))


def _wait_sample(ln: VehicleLink, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while ln.latest_sample() is None:
        if time.monotonic() > deadline:
            raise LinkError(f"UAV {ln.uav_id}: heard, but no LOCAL_POSITION_NED within {timeout_s:.0f} s")
        time.sleep(0.02)


def _quiet(fn: Callable[..., Any], *args: Any) -> None:
    try:
        fn(*args)
    except Exception as exc:  # noqa: BLE001
        log.debug("ignored during teardown: %s", exc)


def write_vehicles_csv(path: Path, uav_ids: Sequence[int],
                       rows: Sequence[tuple[float, np.ndarray, np.ndarray, np.ndarray]]) -> Path:
    """``vehicles.csv``: per tick (rows as in trajectory.csv), mission time ``t`` (s) and per UAV
    ``uav<i>_controlled`` (0/1), ``uav<i>_margin_m`` (the separation margin the CBF used, m:
    lost-UAV margin + sampling margin) and ``uav<i>_lost_margin_m`` (its lost-UAV part, m)."""
    import csv

    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t"] + [f"uav{i}_{c}" for i in uav_ids for c in ("controlled", "margin_m", "lost_margin_m")])
        for t, ctl, m, lm in rows:
            w.writerow([repr(float(t))] + [v for c, x, y in zip(ctl, m, lm) for v in (int(bool(c)), repr(float(x)), repr(float(y)))])
    return Path(path)


def summary_extras(outcome: RunOutcome, settings: GcsSettings, uav_ids: Sequence[int]) -> dict[str, Any]:
    """The ground-station facts added to summary.json beside :func:`cduuf_mav.results.summarize`."""
    tds = outcome.touchdowns
    return {
        "gcs": {
            "link": settings.link,
            "rate_hz": settings.rate_hz,
            "end_reason": outcome.reason,
            "ticks": outcome.ticks,
            "touchdowns": {str(u): {"usv": tds[u].usv_id, "t_s": tds[u].t_s, "error_m": tds[u].error_m} for u in sorted(tds)},
            "landed": len(tds),
            "all_landed": all(u in tds for u in uav_ids),
            "lost_uavs": outcome.lost_uavs,
            "retakes": {str(u): n for u, n in sorted(outcome.retakes.items())},
            "fallback_counts": outcome.fallback_counts,
            "param_sources": {str(u): {k: [v, w] for k, (v, w) in d.items()} for u, d in outcome.param_sources.items()},
            "usv_rule": {"stale_floor_s": settings.usv_stale_s, "stale_k": settings.usv_stale_k,
                         "accel_max_mps2": settings.usv_accel_max_mps2, "error_bound_m": settings.usv_error_bound_m},
            "lost_margin_rule": {"speed_mps": settings.stale.lost_margin_speed_mps,
                                 "accel_mps2": settings.stale.lost_margin_accel_mps2,
                                 "cap_m": settings.stale.lost_margin_cap_m},
            "sampling_margin_rule": "scale * 0.5 * sqrt(3) * xi * (T + a)^2, a = sample age clipped to [0, T]",
            "sampling_margin_scale": outcome.sampling_margin_scale,
            "max_margin_m": {str(u): float(max((r[2][k] for r in outcome.vehicle_rows), default=0.0))
                             for k, u in enumerate(uav_ids)},
            "max_lost_margin_m": {str(u): float(max((r[3][k] for r in outcome.vehicle_rows), default=0.0))
                                  for k, u in enumerate(uav_ids)},
            "stall_pumps": outcome.stall_pumps,
            "signing": None if settings.signing_key is None else {"key_id": settings.signing_key.key_id},
            "security": {str(u): c for u, c in sorted(outcome.security.items())},
            "touchdown_rules": {"error_m": settings.touchdown.error_m, "speed_mps": settings.touchdown.speed_mps,
                                "hold_s": settings.touchdown.hold_s},
        }
    }
