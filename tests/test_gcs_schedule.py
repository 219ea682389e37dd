"""The ground station's tick schedule (cduuf_mav/gcs/schedule.py) on a fake clock: slot times,
deadlines, skipped slots, the prewarm's timing, the burst rule, the phase alignment converging,
and stopping. No sockets, no sleeping: the fake waiter moves the fake clock to where a real
one would wake (the next telemetry arrival, the deadline, the time asked for)."""

from __future__ import annotations

import math
import threading
import time
from types import SimpleNamespace

import pytest

from cduuf_mav.gcs.schedule import (
    PREWARM_HISTORY,
    TRIGGER_ALIGN_TARGET_S,
    TRIGGER_ALIGN_TOLERANCE_S,
    EventWaiter,
    TickSchedule,
)

PERIOD = 0.04
EARLY = LATE = 0.003


class FakeClock:
    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class FakeLink:
    """Telemetry arriving at ``phase + m * interval`` (m >= 0) on the fake clock, reporting
    ``reported`` as its smoothed arrival interval (NaN: not known yet)."""

    def __init__(self, clock: FakeClock, phase: float, interval: float = 0.02, reported: float | None = None) -> None:
        self.clock, self.phase, self.interval = clock, phase, interval
        self.arrival_interval_s = interval if reported is None else reported

    def arrival_before(self, t: float) -> float | None:
        m = math.floor((t - self.phase) / self.interval + 1e-9)
        return None if m < 0 else self.phase + m * self.interval

    def next_arrival_after(self, t: float) -> float:
        m = max(0, math.floor((t - self.phase) / self.interval + 1e-9) + 1)
        return self.phase + m * self.interval

    def latest_sample(self):
        t = self.arrival_before(self.clock.t)
        return None if t is None else SimpleNamespace(t_recv_mono_s=t)

    def link_alive(self) -> bool:
        return True


class FakeWaiter:
    """A waiter that receives, on the fake clock: sleeping and spinning jump to the time asked
    for; waiting for the burst jumps from arrival to arrival up to the deadline."""

    receives = True
    stall_pumps = 0

    def __init__(self, clock: FakeClock, links: list[FakeLink], stop_after_sleeps: int | None = None) -> None:
        self.clock, self.links = clock, links
        self.stop_after_sleeps = stop_after_sleeps
        self.sleeps: list[float] = []
        self.polls = 0
        self.stop = False

    def begin(self) -> None:
        pass

    def end(self) -> None:
        pass

    def sleep_until(self, t: float) -> bool:
        self.sleeps.append(t)
        if self.stop_after_sleeps is not None and len(self.sleeps) > self.stop_after_sleeps:
            self.stop = True
            return True
        self.clock.t = max(self.clock.t, t)
        return self.stop

    def spin_until(self, t: float) -> None:
        self.clock.t = max(self.clock.t, t)

    def wait_ready(self, deadline: float, ready, spin: bool) -> bool:
        while True:
            if self.stop:
                return True
            if self.clock.t >= deadline:
                return False
            nxt = min((ln.next_arrival_after(self.clock.t) for ln in self.links), default=math.inf)
            self.clock.t = min(nxt, deadline)
            if ready():
                return False

    def poll(self) -> None:
        self.polls += 1

    def stopped(self) -> bool:
        return self.stop


def _fly(sched: TickSchedule, clock: FakeClock, links: list[FakeLink], ticks: int, cost=lambda k: 0.0015):
    """Run ``ticks`` ticks, each taking ``cost(k)`` s; returns (slot, start, newest arrival) per tick."""
    out = []
    for _ in range(ticks):
        slot = sched.next_slot()
        assert slot is not None
        start = clock.t
        arrivals = [ln.arrival_before(start) for ln in links]
        newest = max((a for a in arrivals if a is not None), default=-math.inf)
        clock.t += cost(slot.k)
        sched.tick_done(slot, start, newest)
        out.append((slot, start, newest))
    return out


def _schedule(clock, links, trigger=True, align=False, prewarm=None, waiter=None):
    waiter = waiter or FakeWaiter(clock, links)
    return TickSchedule(PERIOD, waiter, links, trigger=trigger, early_s=EARLY, late_s=LATE, align=align,
                        prewarm=prewarm, clock=clock), waiter


def test_clock_ticks_start_at_their_scheduled_times():
    clock = FakeClock(100.0)
    sched, waiter = _schedule(clock, [], trigger=False)
    run = _fly(sched, clock, [], 10)
    assert [s.k for s, _, _ in run] == list(range(10))
    for s, start, _ in run:
        assert s.scheduled == pytest.approx(100.0 + s.k * PERIOD, abs=1e-12)
        assert start == s.scheduled and s.opens == s.scheduled  # the clock trigger has no early slot
    assert waiter.polls == 10  # what arrived while spinning is read before every tick
    # it slept until 0.5 ms before each tick (and spun the rest); the first tick is due at once
    assert waiter.sleeps == pytest.approx([100.0 + k * PERIOD - 0.0005 for k in range(1, 10)])


def test_a_tick_that_overran_skips_the_missed_slots():
    clock = FakeClock(0.0)
    sched, _ = _schedule(clock, [], trigger=False)
    # tick 2 takes 2.5 periods (ends at 0.18): slots 3 and 4 are gone, the next tick is slot 5 at 0.2;
    # tick 6 overruns by a quarter period: tick 7 starts late, at once, not skipped
    run = _fly(sched, clock, [], 6, cost=lambda k: {2: 0.1, 6: 0.05}.get(k, 0.001))
    assert [s.k for s, _, _ in run] == [0, 1, 2, 5, 6, 7]
    assert run[3][1] == pytest.approx(0.2)
    assert run[5][1] == pytest.approx(0.29) and run[5][0].scheduled == pytest.approx(0.28)
    assert all(start >= s.scheduled for s, start, _ in run)  # never before its time


def test_telemetry_ticks_start_on_the_burst_never_before_the_slot_opens():
    clock = FakeClock(0.0)
    # two UAVs whose 50 Hz bursts arrive 1.5 ms and 0.5 ms before each scheduled time (inside the slot)
    links = [FakeLink(clock, 0.0185), FakeLink(clock, 0.0195)]
    sched, _ = _schedule(clock, links)
    run = _fly(sched, clock, links, 8)
    for s, start, newest in run[1:]:
        assert s.opens == pytest.approx(s.scheduled - EARLY) and s.deadline == pytest.approx(s.scheduled + LATE)
        assert start == pytest.approx(s.scheduled - 0.0005)  # the later of the two arrivals
        assert newest == start and s.opens <= start < s.deadline


def test_telemetry_ticks_wait_to_the_deadline_only_for_uavs_due_in_the_slot():
    clock = FakeClock(0.0)
    # this UAV's samples fall 10 ms before each slot: not due in it, not waited for -> start when the slot opens
    early = [FakeLink(clock, 0.01)]
    sched, _ = _schedule(clock, early)
    for s, start, _ in _fly(sched, clock, early, 4)[1:]:
        assert start == pytest.approx(s.opens)
    # an interval not known yet: waited for, up to the deadline
    clock = FakeClock(0.0)
    unknown = [FakeLink(clock, 0.01, reported=math.nan)]
    sched, _ = _schedule(clock, unknown)
    for s, start, _ in _fly(sched, clock, unknown, 4)[1:]:
        assert start == pytest.approx(s.deadline)
    # due in the slot by its smoothed interval (20 ms) but slower (21.5 ms): slot 1 gets its
    # sample at 41.5 ms, slot 2 waits for one due at 83 ms that comes at 84.5 ms, to the deadline
    clock = FakeClock(0.0)
    late = [FakeLink(clock, 0.0185), FakeLink(clock, 0.02, interval=0.0215, reported=0.02)]
    sched, _ = _schedule(clock, late)
    run = _fly(sched, clock, late, 3)
    assert run[1][1] == pytest.approx(0.0415) and run[2][1] == pytest.approx(run[2][0].deadline)
    assert all(s.opens <= start <= s.deadline + 1e-12 for s, start, _ in run)


def test_the_prewarm_ends_before_the_slot_opens():
    clock = FakeClock(0.0)
    links = [FakeLink(clock, 0.0195)]
    warm_at: list[float] = []

    def prewarm() -> None:  # takes 2 ms
        warm_at.append(clock.t)
        clock.t += 0.002

    sched, _ = _schedule(clock, links, prewarm=prewarm)
    run = _fly(sched, clock, links, 6)
    # the first prewarm had only the 1 ms default as its lead; from then on its own 2 ms count
    assert warm_at[0] == pytest.approx(run[1][0].opens - (sched.prewarm_gap_s + 0.001))
    for (s, start, _), w in zip(run[2:], warm_at[1:]):
        assert w == pytest.approx(s.opens - sched.prewarm_gap_s - 0.002)
        assert w + 0.002 < s.opens <= start
        assert s.prewarm_s == pytest.approx(0.002)
    assert run[0][0].prewarm_s == 0.0  # due at once: no time to warm


def test_a_long_prewarm_counts_at_most_a_quarter_period_and_is_skipped_without_time():
    clock = FakeClock(0.0)
    sched, _ = _schedule(clock, [], trigger=False, prewarm=lambda: setattr(clock, "t", clock.t + 0.02))
    _fly(sched, clock, [], 3)
    assert sched.prewarm_lead_s() == pytest.approx(sched.prewarm_gap_s + 0.25 * PERIOD)
    # a tick that leaves less than the lead plus 1 ms before the next slot gets no prewarm
    calls = []
    clock = FakeClock(0.0)
    sched, _ = _schedule(clock, [], trigger=False, prewarm=lambda: calls.append(clock.t))
    _fly(sched, clock, [], 4, cost=lambda k: PERIOD - 0.0015)
    assert calls == []
    assert len(sched._warm) == 1 and PREWARM_HISTORY > 1


def test_clock_alignment_converges_on_the_target_age():
    clock = FakeClock(0.0)
    links = [FakeLink(clock, 0.008)]  # samples 12 ms old at each scheduled time (t_k = 0.04 k)
    sched, _ = _schedule(clock, links, trigger=False, align=True)
    run = _fly(sched, clock, links, 60)
    ages = [start - newest for _, start, newest in run]
    assert ages[1] == pytest.approx(0.012)
    assert all(abs(a - 0.003) <= 0.0025 for a in ages[16:]), ages  # one window, then within the tolerance
    assert sched.phase_shifts == 1
    periods = [b[0].scheduled - a[0].scheduled for a, b in zip(run, run[1:])]
    assert sum(abs(p - PERIOD) > 1e-9 for p in periods) == 1  # the rate is unchanged but for the one shift


@pytest.mark.parametrize("phase", [0.0425, 0.025, 0.0339], ids=["burst-late-in-slot", "burst-15ms-early", "before-slot"])
def test_telemetry_alignment_locks_the_burst_just_before_the_scheduled_time(phase):
    clock = FakeClock(0.0)
    links = [FakeLink(clock, phase), FakeLink(clock, phase + 0.0002)]
    sched, _ = _schedule(clock, links, align=True)
    run = _fly(sched, clock, links, 120)
    tail = run[-30:]
    for s, start, newest in tail:
        assert abs((s.scheduled - newest) - TRIGGER_ALIGN_TARGET_S) <= TRIGGER_ALIGN_TOLERANCE_S + 1e-9
        assert s.opens <= newest == start < s.deadline  # every tick on its burst, in its slot
    assert 1 <= sched.phase_shifts <= 3
    mean = (tail[-1][0].scheduled - tail[0][0].scheduled) / (tail[-1][0].k - tail[0][0].k)
    assert mean == pytest.approx(PERIOD, rel=1e-9)


def test_a_stop_ends_the_wait():
    clock = FakeClock(0.0)
    links = [FakeLink(clock, 0.0395)]
    waiter = FakeWaiter(clock, links, stop_after_sleeps=1)
    sched, _ = _schedule(clock, links, waiter=waiter)
    assert sched.next_slot() is not None  # slot 0: due at once, no sleep
    sched.tick_done(SimpleNamespace(k=0, scheduled=0.0), clock.t, -math.inf)
    assert sched.next_slot() is not None
    sched.tick_done(SimpleNamespace(k=1, scheduled=0.04), clock.t, -math.inf)
    assert sched.next_slot() is None


def test_telemetry_trigger_needs_a_waiter_that_receives():
    with pytest.raises(ValueError, match="receives"):
        TickSchedule(PERIOD, EventWaiter(threading.Event()), [], trigger=True)


def test_event_waiter_sleeps_to_the_time_and_wakes_on_stop():
    stop = threading.Event()
    w = EventWaiter(stop)
    t = time.perf_counter() + 0.01
    assert w.sleep_until(t) is False and time.perf_counter() >= t
    assert w.sleep_until(t - 1.0) is False  # past: no wait
    threading.Timer(0.05, stop.set).start()
    a = time.perf_counter()
    assert w.sleep_until(a + 10.0) is True and time.perf_counter() - a < 5.0
    assert w.stopped()
