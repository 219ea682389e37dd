"""The ground station's options (:class:`GcsSettings`), their checks, and its one error type.

Rates in Hz, times in s; frames ENU (docs/gcs.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cduuf_mav.gcs.snapshot import StaleRules
from cduuf_mav.gcs.touchdown import TouchdownRules
from cduuf_mav.usv_schema import DEFAULT_FLEET
from cduuf_mav.zenoh_config import ZenohOptions

LINKS = ("pymavlink", "mavsdk")
TICK_TRIGGERS = ("telemetry", "clock")
MAVSDK_NO_SIGNING = ("the MAVSDK link cannot sign: MAVSDK 4.x has no MAVLink 2 signing (no key, no signed sends), "
                     "so a signing vehicle would ignore every command and setpoint of it; fly the pymavlink link, "
                     "or fly unsigned (no --signing-key; cduuf up --no-signing)")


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
    clock_skew_s: float = 0.5
    """Plausibility: USV and UAV samples measured more than this ahead of our clock are refused."""
    usv_speed_max_mps: float = math.inf
    """Plausibility: a USV's speed bound (with ``usv_accel_max_mps2``, the jump rule's limits)."""
    stale: StaleRules = field(default_factory=StaleRules)
    touchdown: TouchdownRules = field(default_factory=TouchdownRules)
    connect_timeout_s: float = 20.0
    usv_wait_s: float = 20.0
    hold_stream_s: float = 1.0
    progress_period_s: float = 0.5
    switch_interval_s: float = 0.0005
    prewarm: bool = True
    """Run the tick's side-effect-free parts once just before each tick (``FleetIO.prewarm``)."""
    prewarm_gap_s: float = 0.0003
    """The prewarm starts this long plus its own recent duration (the longest of the last
    ``cduuf_mav.gcs.schedule.PREWARM_HISTORY`` prewarms) before the tick, so that it ends just before the tick."""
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


def check_settings(settings: GcsSettings) -> None:
    """Raise :class:`GcsError` (one clear sentence) for a setting the ground station cannot run with."""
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
