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

Where each part lives: the options and their checks in :mod:`cduuf_mav.gcs.settings`, the
vehicle links in :mod:`cduuf_mav.gcs.links`, when ticks start in :mod:`cduuf_mav.gcs.schedule`,
a tick's snapshot and setpoints in :mod:`cduuf_mav.gcs.fleet_io` (the stale rules in
:mod:`cduuf_mav.gcs.snapshot`), the mission's bookkeeping in :mod:`cduuf_mav.gcs.mission`, the
outcome and the run folder's files in :mod:`cduuf_mav.gcs.outputs`; this module runs the
sequence and the loop.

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
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from cduuf_mav.config import ControllerConfig
from cduuf_mav.cpu_layout import pin_current_thread, unpin_current_thread
from cduuf_mav.fleet import FleetSnapshot, TickDiagnostics, TickResult
from cduuf_mav.gcs.fleet_io import FleetIO, TickInput
from cduuf_mav.gcs.links import explicit_fleet, make_link, wait_sample
from cduuf_mav.gcs.mission import Mission, TickBook
from cduuf_mav.gcs.outputs import RunOutcome, TickTiming, summary_extras, write_vehicles_csv
from cduuf_mav.gcs.plausibility_report import plausibility_report, usv_plausibility
from cduuf_mav.gcs.schedule import TickSchedule, Waiter, make_waiter
from cduuf_mav.gcs.settings import MAVSDK_NO_SIGNING, GcsError, GcsSettings, check_settings
from cduuf_mav.gcs.snapshot import mission_epoch_unix_s
from cduuf_mav.results import TrajectoryRecorder
from cduuf_mav.scenario import Scenario
from cduuf_mav.usv_schema import usv_id_from_key
from cduuf_mav.vehicle_link.base import LinkError, VehicleLink, hold_accel_enu

__all__ = [  # what cduuf gcs, cduuf up and tools/bench_gcs.py import from here (each defined where its module says)
    "MAVSDK_NO_SIGNING", "GcsError", "GcsSettings", "GroundStation", "RunOutcome", "TickTiming",
    "explicit_fleet", "summary_extras", "write_vehicles_csv",
]

log = logging.getLogger(__name__)

EventSink = Callable[[dict[str, Any]], None]


class GroundStation:
    """One ground-station run of ``scenario`` (see the module docstring)."""

    def __init__(self, scenario: Scenario, config: ControllerConfig, settings: GcsSettings,
                 on_event: EventSink | None = None, recorder: Any = None, live: Any = None) -> None:
        check_settings(settings)
        self.scenario = scenario
        self.config = config
        self.settings = settings
        self.on_event = on_event or (lambda e: None)
        self.recorder = recorder  # cduuf_mav.recording Recorder (frames, USV samples, ticks) or None
        self.live = live  # cduuf_mav.foxglove_view.live.LiveView (ticks) or None
        self.slot_spin = False  # the last run polled without sleeping in the trigger's slots
        self.phase_shifts = 0  # the last run's phase shifts of the schedule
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
        from cduuf_mav.controller import make_controller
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
            plausibility=usv_plausibility(s.usv_accel_max_mps2, s.usv_speed_max_mps, s.clock_skew_s),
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
        self._parallel("first state sample", lambda ln: wait_sample(ln, 5.0))
        self._read_params()
        self.controller = make_controller(self.config, self.scenario.feature_rules, self.n_uav, self.n_usv)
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
            ln.clock_skew_s = self.settings.clock_skew_s
            self.param_sources[ln.uav_id] = src
        if missing and self.settings.require_vehicle_features:
            raise GcsError("landing features not readable from the vehicles (no scenario to fall back on): " + ", ".join(missing))

    def _param_report(self) -> dict[str, dict[str, list[Any]]]:
        return {str(u): {k: [v, w] for k, (v, w) in d.items()} for u, d in self.param_sources.items()}

    def _warm_up(self) -> None:
        """One tick on the scenario's USV states at t = 0 and the UAVs' current states, so the
        first real tick does not pay for building the model. Its result is discarded. Also
        imports what the fallback and switch-check QPs need (``scipy.sparse``, imported lazily by
        the solvers so that ``cduuf sim`` and ``cduuf replay`` start fast), so the first
        fallback tick does not pay for it either."""
        import scipy.sparse  # noqa: F401
        q = np.zeros((self.n_uav, 3))
        for k, ln in enumerate(self.links):
            smp = ln.latest_sample()
            if smp is not None:
                q[k] = smp.position_enu_m
        snap = self.scenario.snapshot(0.0, q, np.zeros((self.n_uav, 3)), uav_features=self.uav_features,
                                      uav_accel_limit_mps2=self.uav_limits)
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
        waiter = make_waiter(self.hub, self.stop_event)
        try:
            return self._run(waiter)
        finally:
            sys.setswitchinterval(previous)
            unpin_current_thread(pinned)
            _leave_realtime(sched)
            waiter.end()

    def _run(self, waiter: Waiter) -> RunOutcome:
        """The mission: wait for the USVs, then one tick per slot until the mission ends."""
        s = self.settings
        trajectory = TrajectoryRecorder(self.uav_ids, self.usv_ids, self.scenario.feature_names,
                                        self.uav_features.copy(), self.scenario.feature_rules)
        try:
            epoch = self._wait_usvs()
        except GcsError:
            self._end_mission()
            raise
        if epoch is None:
            self._end_mission()
            self._emit("end", reason="stopped", landed=0, ticks=0, min_distance_m=math.inf, touchdowns={})
            return RunOutcome("stopped", {}, trajectory, [], math.inf, self.param_sources, {}, [], 0)
        period = 1.0 / s.rate_hz
        limit = self._time_limit_s(epoch)
        margin_scale = float(getattr(self.config, "sampling_margin_scale", 0.0))
        mission = Mission(self.uav_ids, self.links, s, period, limit, self._emit)
        # A tick's setpoints stay in force until the next tick's, or the keep-alive's after its
        # silence: the CBF's sampling margin covers a stall up to that (docs/gcs.md, *Stalls*).
        hold = s.keepalive_silence_periods * period if self.keepalive is not None else None
        io = FleetIO(self.uav_ids, self.links, self.fleet_view, self.uav_features, self.uav_limits, s.stale, period,
                     margin_scale, s.predict_to_actuation, s.signing_key, hold_s=hold)
        timings: list[TickTiming] = []
        reason = "time limit"
        self._emit("started", epoch_unix_s=epoch, rate_hz=s.rate_hz, time_limit_s=limit)
        self.phase_shifts = 0
        schedule = TickSchedule(period, waiter, self.links, trigger=s.tick_trigger == "telemetry" and waiter.receives,
                                early_s=s.trigger_early_s, late_s=s.trigger_late_s, spin=self.slot_spin,
                                align=s.align_to_telemetry, prewarm_gap_s=s.prewarm_gap_s,
                                prewarm=(lambda: io.prewarm(self.controller.prewarm)) if s.prewarm else None)
        waiter.begin()  # the loop receives from now on, between ticks
        gc_was_enabled = gc.isenabled()
        while True:
            slot = schedule.next_slot()
            if slot is None:
                reason = "stopped"
                break
            t0 = time.perf_counter()
            c0 = time.thread_time()
            if gc_was_enabled:
                gc.disable()  # no collection inside the tick; it runs after the sends
            tick = io.read(epoch)
            t1 = time.perf_counter()
            result = self._solve(tick.snap)
            t2 = time.perf_counter()
            t3, c3 = io.send(tick, result, t0, t2)
            self._feed_keepalive(tick.snap, io.last_accel)
            if gc_was_enabled:
                gc.enable()
            timings.append(TickTiming(slot.scheduled, t0, tick.newest_arrival, t1, t2, t3,
                                      float(result.diagnostics.solver_time_s), c3 - c0, slot.prewarm_s))
            schedule.tick_done(slot, t0, tick.newest_arrival)
            # ---- bookkeeping (after the sends: not on the latency path) ----
            book = mission.account(tick, result)
            self._report(slot.k, tick, result, book, mission.fallback_counts, t3 - t0, trajectory)
            end = mission.advance(t0, tick, result, book)
            if end is not None:
                reason = end
                break
        self.phase_shifts = schedule.phase_shifts
        if gc_was_enabled:
            gc.enable()
        self._stop_keepalive()  # the mission is over: no take-over of our own silence from here
        waiter.end()
        self._end_mission()
        self._emit("end", **mission.end_fields(reason, len(timings)))
        return mission.outcome(reason, trajectory, timings, self.param_sources, waiter.stall_pumps, margin_scale,
                               self.security_report(), plausibility_report(self.fleet_view, self.links))

    def _time_limit_s(self, epoch: float) -> float:
        """The mission's time limit (mission time, s): ``time_limit_s``, else the scenario's
        duration, counted from now if the USVs began more than 1 s before (``epoch``: Unix s)."""
        limit = self.settings.time_limit_s
        if limit is None:
            t_now = time.time() - epoch
            limit = self.scenario.duration_s + (t_now if t_now > 1.0 else 0.0)
        return limit

    def _solve(self, snap: FleetSnapshot) -> TickResult:
        """``Controller.tick``; the brake of every UAV if it ever raised (its contract says never)."""
        try:
            return self.controller.tick(snap)
        except Exception as exc:  # noqa: BLE001 - the contract says never; brake if it does
            return self._brake(snap, exc)

    def _feed_keepalive(self, snap: FleetSnapshot, accel: np.ndarray) -> None:
        """After the sends: what the keep-alive process brakes from if this process goes silent."""
        if self.keepalive is not None:
            self.keepalive.feed(snap.uav_controlled, snap.uav_velocity_enu_mps, accel, self.uav_limits)

    def _report(self, k: int, tick: TickInput, result: TickResult, book: TickBook, fallback_counts: dict[str, int],
                wall_s: float, trajectory: TrajectoryRecorder) -> None:
        """Tick ``k`` out: assignment and diagnostics on Zenoh, the trajectory, the recording."""
        self.publisher.publish(k, tick.t_mission, tick.now_unix, self.uav_ids, result, fallback_counts, book.stale,
                               book.lost, book.rejected, wall_s, fleet=tick.fleet)
        trajectory.record_tick(tick.snap, result)
        if self.recorder is not None:
            self.recorder.decision(tick.snap, result, tick.now_unix)
        if self.live is not None:
            self.live.decision(tick.snap, result, tick.now_unix)

    def security_report(self) -> dict[int, dict[str, int]]:
        """Per UAV id: its link's refused and accepted frames (pymavlink links; {} otherwise)."""
        out = {}
        for ln in self.links:
            fn = getattr(ln, "security_counters", None)
            if fn is not None:
                out[ln.uav_id] = dict(fn())
        return out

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


def _quiet(fn: Callable[..., Any], *args: Any) -> None:
    try:
        fn(*args)
    except Exception as exc:  # noqa: BLE001
        log.debug("ignored during teardown: %s", exc)
