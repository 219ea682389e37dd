"""Plausibility rules (cduuf_mav.plausibility) on made-up samples: the pure rules, the fleet view's
future / clock / jump / conflict rejects with exact counts, and the UAV links' future and jump
rules. No sockets (the pymavlink link is built, never connected)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cduuf_mav.fleet_view import FleetView
from cduuf_mav.plausibility import (
    CLOCK_SKEW_S,
    ConflictTracker,
    PlausibilityLimits,
    clock_consistent,
    is_future,
    jump_reason,
)
from cduuf_mav.usv_schema import UsvState, encode, usv_state_key

EPOCH = 1_800_000_000.0
FEATS = {"size_m": 1.0, "energy_wh": 100.0}


class Clock:
    """A settable wall clock (Unix s) for the fleet view."""

    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def boat(t_s: float, *, usv: int = 2, dx: float = 0.0, v: tuple[float, float, float] = (1.0, 0.5, 0.0),
         epoch: float = EPOCH, stamp_shift: float = 0.0) -> bytes:
    """USV ``usv`` moving at ``v`` from (0, 10, 0) at mission time ``t_s``, ``dx`` m off east."""
    pos = (v[0] * t_s + dx, 10.0 + v[1] * t_s, 0.0)
    return encode(UsvState(usv_id=usv, t_s=t_s, stamp_unix_s=epoch + t_s + stamp_shift, position_enu_m=pos,
                           velocity_enu_mps=v, features=dict(FEATS), accel_enu_mps2=(0.0, 0.0, 0.0)))


def view(clock: Clock, **kw: object) -> FleetView:
    return FleetView(None, "t", usv_ids=[1, 2], clock=clock, stale_after_s=0.5, **kw)  # type: ignore[arg-type]


def feed(fv: FleetView, clock: Clock, t_s: float, **kw: object) -> str | None:
    """Ingest USV 2's sample at mission time ``t_s``, arriving at wall time EPOCH + t_s + 5 ms."""
    clock.t = EPOCH + t_s + 0.005
    return fv.ingest(usv_state_key("t", int(kw.get("usv", 2))), boat(t_s, **kw), clock.t)  # type: ignore[arg-type]


# ---- the pure rules ----------------------------------------------------------------------------
def test_pure_rules_on_exact_numbers():
    assert CLOCK_SKEW_S == 0.5
    assert not is_future(100.5, 100.0) and is_future(100.51, 100.0) and not is_future(99.0, 100.0)
    assert clock_consistent(10.0, EPOCH + 10.0, 9.9, EPOCH + 9.9)
    assert clock_consistent(10.0, EPOCH + 10.4, 9.9, EPOCH + 9.9)
    assert not clock_consistent(10.0, EPOCH + 10.6, 9.9, EPOCH + 9.9)
    lim = PlausibilityLimits(accel_max_mps2=1.0, speed_max_mps=2.0, margin=0.5, position_margin_m=0.5,
                             velocity_margin_mps=0.5)
    p0, v0 = (0.0, 0.0, 0.0), (1.0, 0.0, 0.0)
    # dt 1 s: a_lim 1.5 -> position tolerance 0.75 + 0.5 = 1.25 m off v0 dt, velocity 1.5 + 0.5 = 2 m/s
    assert jump_reason(1.0, p0, v0, (2.2, 0.0, 0.0), (1.0, 0.0, 0.0), lim) is None
    assert jump_reason(1.0, p0, v0, (2.3, 0.0, 0.0), (1.0, 0.0, 0.0), lim) == "position"
    assert jump_reason(1.0, p0, v0, (1.0, 0.0, 0.0), (2.9, 0.0, 0.0), lim) is None
    assert jump_reason(1.0, p0, v0, (1.0, 0.0, 0.0), (1.0, 2.1, 0.0), lim) == "velocity"
    assert jump_reason(1.0, p0, v0, (1.0, 0.0, 0.0), (3.6, 0.0, 0.0), lim) == "speed"  # > 2 x 1.5 + 0.5
    assert jump_reason(0.1, p0, v0, (0.1, 0.0, 0.0), (1.0, 0.0, 0.0), lim) is None
    assert jump_reason(0.1, np.zeros(3), np.array(v0), np.array((6.1, 0.0, 0.0)), np.zeros(3), lim) == "position"
    with pytest.raises(ValueError, match="clock_skew_s"):
        PlausibilityLimits(clock_skew_s=0.0)
    with pytest.raises(ValueError, match="conflict_count"):
        PlausibilityLimits(conflict_count=0)


def test_conflict_tracker_counts_within_the_window_and_holds():
    c = ConflictTracker(PlausibilityLimits(conflict_count=3, conflict_window_s=2.0, conflict_hold_s=2.0))
    c.record(0.0)
    c.record(1.0)
    assert not c.conflicting(1.0)
    c.record(2.5)  # 3 within 2.5 s: not within the window
    assert not c.conflicting(2.5) and c.episodes == 0
    c.record(3.0)  # 1.0, 2.5, 3.0: within 2 s
    assert c.conflicting(3.0) and c.conflicting(5.0) and not c.conflicting(5.01) and c.episodes == 1
    c.record(4.0)  # the same episode, held longer
    assert c.conflicting(6.0) and c.episodes == 1
    for t in (10.0, 10.1, 10.2):
        c.record(t)
    assert c.episodes == 2


# ---- the fleet view ----------------------------------------------------------------------------
def test_the_issue_row_one_future_sample_neither_accepted_nor_blocking():
    """ONE USV-2 sample with a future stamp, 6 m off, not moving, in a real 10 Hz stream: refused
    as ``future``; every real sample before and after it accepted, none ``out_of_order``."""
    clock = Clock(EPOCH)
    v = view(clock)
    for k in range(10):
        assert feed(v, clock, 0.1 * k) is None
    clock.t = EPOCH + 0.95
    fake = encode(UsvState(usv_id=2, t_s=100.0, stamp_unix_s=EPOCH + 100.0, position_enu_m=(6.9, 10.45, 0.0),
                           velocity_enu_mps=(0.0, 0.0, 0.0), features=dict(FEATS)))
    assert v.ingest(usv_state_key("t", 2), fake, clock.t) == "future"
    for k in range(10, 140):
        assert feed(v, clock, 0.1 * k) is None
    c = v.counters()
    assert c["accepted"] == 140 and c["rejected_future"] == 1 and c["rejected_out_of_order"] == 0, c
    assert c["rejected"] == 1
    snap = v.snapshot()
    assert snap.available[1] and not snap.conflict[1] and snap.age_s[1] == pytest.approx(0.005, abs=1e-6)
    assert snap.position_enu_m[1] == pytest.approx([13.9, 10.0 + 0.5 * 13.9, 0.0])


def test_future_within_the_skew_is_accepted_beyond_it_refused():
    clock = Clock(EPOCH + 1.0)
    v = view(clock)
    assert v.ingest(usv_state_key("t", 2), boat(1.0, stamp_shift=0.49), clock.t - 0.005) is None  # 0.495 s ahead
    clock.t = EPOCH + 1.1
    assert v.ingest(usv_state_key("t", 2), boat(1.1, stamp_shift=0.52), clock.t) == "future"
    v2 = view(clock, plausibility=PlausibilityLimits(clock_skew_s=1.0))
    assert v2.ingest(usv_state_key("t", 2), boat(1.1, stamp_shift=0.9), clock.t) is None
    assert v.counters()["rejected_future"] == 1 and v2.counters()["rejected_future"] == 0


def test_a_position_jump_a_velocity_jump_and_a_clock_jump_are_refused_and_counted():
    clock = Clock(EPOCH)
    v = view(clock, plausibility=PlausibilityLimits(accel_max_mps2=1.0, speed_max_mps=3.0))
    for k in range(5):
        assert feed(v, clock, 0.1 * k) is None
    assert feed(v, clock, 0.5, dx=6.0) == "jump"  # 6 m east of the real boat
    assert feed(v, clock, 0.5, dx=0.4) is None  # noise within the 0.5 m margin
    assert feed(v, clock, 0.6, v=(1.0, 2.5, 0.0)) == "jump"  # dv 2 m/s in 0.1 s (and 1.0 m off)
    assert feed(v, clock, 0.7, v=(5.0, 0.0, 0.0), dx=-4.0 * 0.7 + 0.0) == "jump"  # speed 5 > 1.5 x 3 + 0.5
    assert feed(v, clock, 0.8, epoch=EPOCH - 3.0) == "clock"  # another mission clock
    assert feed(v, clock, 0.9) is None
    c = v.counters()
    assert (c["accepted"], c["rejected_jump"], c["rejected_clock"], c["rejected"]) == (7, 3, 1, 4), c
    # four in 0.4 s: the samples conflict (3 within 2 s), the USV is out until 2 s after the last
    snap = v.snapshot(EPOCH + 0.95)
    assert snap.conflict_ids == (2,) and not snap.available[1]
    assert v.conflict_episodes() == {2: 1}


def test_two_sources_alternating_make_the_usv_conflicting_then_it_recovers():
    """A real USV 2 and a second source 6 m off alternating at 10 Hz each for 1 s: the second
    source is refused every time, the USV leaves the assignment (conflict), and comes back 2 s
    after the second source stopped. USV 1 is untouched."""
    clock = Clock(EPOCH)
    v = view(clock)
    for k in range(10):
        assert feed(v, clock, 0.1 * k) is None
        assert feed(v, clock, 0.1 * k, usv=1) is None
    for k in range(10, 20):
        assert feed(v, clock, 0.1 * k) is None
        assert feed(v, clock, 0.1 * k, usv=1) is None
        assert feed(v, clock, 0.1 * k + 0.05, dx=6.0) == "jump"
    snap = v.snapshot()
    assert snap.conflict_ids == (2,) and not snap.available[1] and snap.available[0]
    assert 2 in snap.stale_ids or not snap.available[1]
    for k in range(20, 41):
        assert feed(v, clock, 0.1 * k) is None
        assert feed(v, clock, 0.1 * k, usv=1) is None
        at = EPOCH + 0.1 * k + 0.005
        # the last refusal arrived at 1.955 s: conflicting up to 3.955 s, then available
        assert v.snapshot(at).conflict_ids == ((2,) if at <= EPOCH + 1.955 + 2.0 else ()), k
    assert v.snapshot().available.all()
    c = v.counters()
    assert (c["accepted"], c["rejected_jump"], c["rejected"]) == (82, 10, 10), c
    assert v.conflict_episodes() == {2: 1}


def test_a_restarted_publisher_elsewhere_is_taken_once_the_held_sample_is_stale():
    clock = Clock(EPOCH)
    v = view(clock)
    for k in range(5):
        assert feed(v, clock, 0.1 * k) is None
    # within the stale limit (0.5 s floor, 5 x 0.1 s): 6 m off is a jump
    assert feed(v, clock, 0.6, dx=6.0) == "jump"
    # 1 s of silence: the held sample is stale; the restarted publisher, moved, is taken
    assert feed(v, clock, 1.5, dx=6.0) is None
    assert feed(v, clock, 1.6, dx=6.0) is None
    c = v.counters()
    assert (c["accepted"], c["rejected_jump"]) == (7, 1)


# ---- the UAV links -----------------------------------------------------------------------------
def test_uav_link_refuses_future_and_jumping_samples():
    import time

    from cduuf_mav.vehicle_link.base import REANCHOR_AFTER_S, UavSample
    from cduuf_mav.vehicle_link.pymavlink_link import PymavlinkLink

    ln = PymavlinkLink(1, 28490, accel_limit_mps2=10.0)  # never connected: no socket
    try:
        now, mono = time.time(), time.perf_counter()

        def s(dt: float, pos: tuple[float, float, float], vel: tuple[float, float, float] = (0.0, 0.0, 0.0),
              recv: float | None = None) -> UavSample:
            return UavSample(1, now - 0.5 + dt, mono + (dt if recv is None else recv), np.array(pos), np.array(vel))

        ln._offer_sample(s(0.0, (0.0, 0.0, 20.0), (1.0, 0.0, 0.0)))
        ln._offer_sample(s(0.02, (0.02, 0.0, 20.0), (1.0, 0.0, 0.0)))
        ln._offer_sample(s(0.04, (0.04, 0.0, 26.0), (1.0, 0.0, 0.0)))  # +6 m: jump
        ln._offer_sample(s(0.06, (0.06, 0.0, 20.0), (1.0, 0.0, 0.0)))
        ln._offer_sample(s(5.0, (5.0, 0.0, 20.0), (1.0, 0.0, 0.0)))  # 4.5 s ahead of now: future
        assert ln.implausible_counters() == {"future": 1, "jump": 1}
        assert ln.samples_received == 5
        held = ln.latest_sample()
        assert held is not None and held.position_enu_m[0] == pytest.approx(0.06) and held.position_enu_m[2] == 20.0
        # an anchor older than REANCHOR_AFTER_S is replaced whatever the jump
        ln._offer_sample(s(0.3, (9.0, 0.0, 20.0), recv=0.06 + REANCHOR_AFTER_S + 0.01))
        assert ln.latest_sample().position_enu_m[0] == 9.0 and ln.implausible_counters()["jump"] == 1
        # the boot clock: one LOCAL_POSITION_NED whose time_boot_ms ran 100 s ahead is refused and
        # does not move the boot-to-wall mapping of the samples after it
        t_unix = time.time()
        ln._local_position((10_000, 0.0, 9.0, -20.0, 0.0, 0.0, 0.0), time.perf_counter(), t_unix)
        ln._local_position((110_000, 0.0, 9.0, -20.0, 0.0, 0.0, 0.0), time.perf_counter(), t_unix + 0.02)
        ln._local_position((10_040, 0.0, 9.0, -20.0, 0.0, 0.0, 0.0), time.perf_counter(), t_unix + 0.04)
        assert ln.implausible_counters()["future"] == 2
        got = ln.latest_sample()
        assert got is not None and got.t_meas_unix_s == pytest.approx(t_unix + 0.04, abs=1e-6)
        assert math.isfinite(got.t_meas_unix_s)
    finally:
        ln.close()


def test_uav_link_a_late_sample_after_a_stall_does_not_make_the_stream_future():
    """The emulator stalled 0.6 s after stamping a sample and sent it late, then the current one
    (stamped 0.62 s later) right after it: neither is refused, nor any on-time sample after them
    (the soak's failure: every later sample was refused as future against the late one's arrival,
    all five UAVs lost). A clock that really stepped 2 s ahead is refused for FUTURE_RESYNC_S,
    then its mapping is taken afresh."""
    import time

    from cduuf_mav.vehicle_link.pymavlink_link import FUTURE_RESYNC_S, PymavlinkLink

    ln = PymavlinkLink(1, 28492, accel_limit_mps2=10.0)  # never connected: no socket
    try:
        t0 = time.time() - 10.0  # arrivals in the past: the link's own check against now stays out of it
        row = (0.0, 9.0, -20.0, 0.0, 0.0, 0.0)
        for k in range(50):  # on time, 50 Hz, 3 ms in flight
            ln._local_position((10_000 + 20 * k, *row), time.perf_counter(), t0 + 0.02 * k + 0.003)
        ln._local_position((11_000, *row), time.perf_counter(), t0 + 1.0 + 0.6)  # stamped, then 0.6 s stalled
        for k in range(1, 50):  # the current ones from then on
            ln._local_position((11_600 + 20 * k, *row), time.perf_counter(), t0 + 1.6 + 0.02 * k + 0.003)
        assert ln.implausible_counters().get("future", 0) == 0
        got = ln.latest_sample()
        assert got is not None and got.t_meas_unix_s == pytest.approx(t0 + 1.6 + 0.98 + 0.003, abs=1e-6)  # its arrival: the mapping hides a constant delay
        # the boot clock steps 2 s ahead and stays there: refused for FUTURE_RESYNC_S, then re-mapped
        t1, n = t0 + 2.6, int(FUTURE_RESYNC_S / 0.02) + 10
        for k in range(n):
            ln._local_position((14_600 + 20 * k, *row), time.perf_counter(), t1 + 0.02 * k + 0.003)
        refused = ln.implausible_counters()["future"]
        assert refused == int(FUTURE_RESYNC_S / 0.02) or refused == int(FUTURE_RESYNC_S / 0.02) + 1, refused
        assert ln.clock_resyncs == 1
        got = ln.latest_sample()
        assert got is not None and got.t_meas_unix_s == pytest.approx(t1 + 0.02 * (n - 1) + 0.003, abs=1e-6)
    finally:
        ln.close()
