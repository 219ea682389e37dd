"""One tick's input and output at the vehicles: the :class:`FleetSnapshot` read from the links and
the fleet view (predicted to when the setpoints act), and the acceleration setpoints sent.

:class:`FleetIO` keeps what the prediction to actuation needs between ticks: the setpoints
recently sent to each UAV (each from when it reached the vehicle), the recent tick-start ->
last-send spans and the last tick's lead (docs/gcs.md, *Measurement time and prediction to
actuation*). Frames ENU; times: ``perf_counter`` s for the loop's stamps, Unix s for samples.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cduuf_mav.fleet import FleetSnapshot, TickResult
from cduuf_mav.gcs.settings import GcsError
from cduuf_mav.gcs.snapshot import StaleRules, UavInput, build_snapshot
from cduuf_mav.vehicle_link.base import VehicleLink

log = logging.getLogger(__name__)

COMMAND_HISTORY = 16
"""Setpoints kept per UAV for the prediction to actuation (0.64 s at 25 Hz: past the lost threshold)."""
SEND_SPANS = 15
"""Recent ticks whose median tick-start -> last-send span is the lead's own-work part."""


def uplink_s(ln: VehicleLink) -> float:
    """One-way delay to the vehicle (s): half the link's shortest recent TIMESYNC round trip, 0
    when unknown."""
    rtt = getattr(ln, "round_trip_s", math.nan)
    return 0.5 * rtt if rtt == rtt and rtt < 1.0 else 0.0


@dataclass(slots=True)
class TickInput:
    """What a tick was given: its snapshot, each UAV's newest sample age at ``now_unix`` (s) and
    input, the fleet view's USV snapshot, the wall clock (Unix s) and mission time (s) at the
    read, the newest UAV sample's kernel arrival (perf_counter s) and the prediction lead (s)."""

    snap: FleetSnapshot
    ages: np.ndarray
    inputs: list[UavInput]
    fleet: Any
    now_unix: float
    t_mission: float
    newest_arrival: float
    lead_s: float


class FleetIO:
    """Reads each tick's snapshot and sends its setpoints (see the module docstring)."""

    def __init__(self, uav_ids: Sequence[int], links: Sequence[VehicleLink], fleet_view: Any, features: np.ndarray,
                 limits: np.ndarray, stale: StaleRules, period_s: float, margin_scale: float,
                 predict: bool = True, signing_key: Any = None, hold_s: float | None = None) -> None:
        """``features`` (n_a, n_f) and ``limits`` (n_a,) m/s^2 as read from the vehicles;
        ``predict``: predict every vehicle to when the setpoints act (``GcsSettings.predict_to_actuation``);
        ``hold_s``: the longest a tick's setpoints stay in force (s; :func:`build_snapshot`)."""
        self.uav_ids = tuple(uav_ids)
        self.links = list(links)
        self.fleet_view = fleet_view
        self.features = features
        self.limits = limits
        self._limits_col = limits[:, None]
        self.stale = stale
        self.period_s = period_s
        self.margin_scale = margin_scale
        self.hold_s = hold_s
        self.predict = predict
        self.signing_key = signing_key
        self.n_uav = len(self.links)
        self.last_accel = np.zeros((self.n_uav, 3))
        """m/s^2 ENU, the setpoints of the last tick (0 for a UAV not commanded)."""
        self.lead_s = 0.0
        """s, the last tick's prediction lead."""
        self._history: list[deque[tuple[float, list[float]]]] = [deque(maxlen=COMMAND_HISTORY) for _ in self.links]
        self._send_spans: deque[float] = deque([0.002], maxlen=SEND_SPANS)  # s, tick start -> last send

    def read(self, epoch_unix_s: float) -> TickInput:
        """The tick's snapshot now: every link's newest sample and status, the fleet view, the
        stale rules, predicted ``lead`` ahead (its ``t_s`` is mission time plus the lead)."""
        links = self.links
        now_unix = time.time()
        t_mission = now_unix - epoch_unix_s
        inputs = []
        newest = -math.inf
        if self.predict:  # the setpoints act after our own work and the uplink delay
            uplink = [uplink_s(ln) for ln in links]
            lead = float(np.median(self._send_spans)) + float(np.median(uplink))
        else:
            uplink, lead = [0.0] * len(links), 0.0
        self.lead_s = lead
        history, last_accel, limits = self._history, self.last_accel, self.limits
        for i, ln in enumerate(links):
            smp = ln.latest_sample()
            if smp is None:
                raise GcsError(f"UAV {ln.uav_id}: no state sample ever received")
            if smp.t_recv_mono_s > newest:
                newest = smp.t_recv_mono_s
            cmds = [(t + uplink[i], a) for t, a in history[i]] if self.predict else ()
            inputs.append(UavInput(smp, ln.link_alive(), last_accel[i], limits[i], ln.status().offboard, cmds))
        fv = self.fleet_view.snapshot(now_unix)
        snap, ages = build_snapshot(t_mission + lead, now_unix, self.uav_ids, inputs, self.features,
                                    limits, fv, self.stale, self.period_s, self.margin_scale, lead, self.hold_s)
        return TickInput(snap, ages, inputs, fv, now_unix, t_mission, newest, lead)

    def send(self, tick: TickInput, result: TickResult, start: float, solved: float) -> tuple[float, float]:
        """Send every controlled UAV its setpoint from ``result`` (clipped to its limit, NaN -> 0,
        0 for the others: ``last_accel``); returns (perf_counter s of the last send, ``solved``
        when none; the loop thread's CPU time then). ``start``: the tick's start (perf_counter s)."""
        snap = tick.snap
        acc = np.asarray(result.accel_enu_mps2, dtype=float).reshape(self.n_uav, 3)
        acc = np.clip(acc, -self._limits_col, self._limits_col)  # +-inf -> the limit
        acc[np.isnan(acc)] = 0.0
        acc[~snap.uav_controlled] = 0.0
        rows = acc.tolist()
        sent = solved
        sent_at = [math.nan] * self.n_uav
        for i, ln in enumerate(self.links):
            if snap.uav_controlled[i]:
                sent = sent_at[i] = ln.send_accel_enu(tuple(rows[i]))
        self.last_accel = acc
        cpu = time.thread_time()
        self._send_spans.append(sent - start)
        now_unix = tick.now_unix
        for i, ts in enumerate(sent_at):
            if ts == ts:
                self._history[i].append((now_unix + (ts - start), rows[i]))
        return sent, cpu

    def prewarm(self, warm_controller: Callable[[FleetSnapshot], Any]) -> None:
        """Shortly before a tick, run its side-effect-free parts once on the current data and
        discard the result: the snapshot (links, fleet view, build_snapshot), the controller's
        pure parts (``warm_controller``: ``Controller.prewarm``: input check, rows, bounds, the
        QP model re-loaded with the numbers it holds, solution check) and one setpoint encoding.
        On this shared VM the code and data of a tick are evicted from the CPU caches during the
        30+ ms between ticks, which makes the same work 2-5x slower than back to back; this
        brings them back. The tick itself then does all of its work again, on the newest data."""
        try:
            now_unix = time.time()
            inputs = []
            for i, ln in enumerate(self.links):
                smp = ln.latest_sample()
                if smp is None:
                    return
                inputs.append(UavInput(smp, ln.link_alive(), self.last_accel[i], self.limits[i], ln.status().offboard))
            fv = self.fleet_view.snapshot(now_unix)
            snap, _ = build_snapshot(0.0, now_unix, self.uav_ids, inputs, self.features, self.limits, fv,
                                     self.stale, self.period_s, self.margin_scale, self.lead_s, self.hold_s)
            warm_controller(snap)
            from cduuf_mav.mavlink_wire.setpoint import encode_accel_setpoint, encode_accel_setpoint_signed

            key = self.signing_key
            if key is None:
                encode_accel_setpoint(0, 245, 190, 1, 1, 0, 0.0, 0.0, 0.0)
            else:  # the signed encoder (its hash) warmed too; timestamp 0: nothing is sent, no timestamp used up
                encode_accel_setpoint_signed(0, 245, 190, 1, 1, 0, 0.0, 0.0, 0.0, key, 1, 0)
        except Exception as exc:  # noqa: BLE001 - warming is optional, never fatal
            log.debug("prewarm skipped: %s", exc)
