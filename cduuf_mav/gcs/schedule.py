"""When the ground station's ticks start: fixed-rate slots, their deadline, the prewarm before
each, the burst rule of telemetry-triggered ticks, and the phase alignment to the telemetry.

Times are on the loop's monotonic clock (``time.perf_counter``, s; the links' kernel receive
stamps ``t_recv_mono_s`` are on it too). Tick k is scheduled at ``t_k = t_0 + k / rate``
(docs/gcs.md, step 7):

- ``telemetry`` trigger: slot k opens ``early_s`` before ``t_k``; the tick starts as soon as the
  burst is in (:func:`burst_complete`), at the latest at the deadline ``t_k + late_s``;
- ``clock`` trigger: the tick starts at ``t_k`` (after a short spin), with what arrived by then;
- a tick that overran by more than a period skips the missed slots;
- before a slot opens, the ``prewarm`` callable runs so that it ends just before the slot
  (its start: the gap plus the longest of the recent prewarms);
- after each tick, :class:`PhaseAligner` moves ``t_0`` so that ticks follow the telemetry's phase.

The waiting itself is one interface, :class:`Waiter`: :class:`HubWaiter` receives the pymavlink
links' datagrams while it waits (the loop pumps their :class:`~cduuf_mav.vehicle_link.hub.LinkHub`),
:class:`EventWaiter` only sleeps (MAVSDK links receive on their own threads). Everything here
takes its clock and its waiter as arguments, so it runs on a fake clock in the tests.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

ALIGN_WINDOW = 15
"""Ticks over which the newest sample's age at tick start is measured (median) before a phase shift."""
ALIGN_TARGET_S = 0.003
"""Aimed-for age of the newest UAV sample when a tick starts (s): a margin for arrival jitter."""
ALIGN_TOLERANCE_S = 0.0025
"""No shift while the median age is within the target +- this (s)."""
TRIGGER_ALIGN_TARGET_S = 0.001
"""Telemetry-triggered ticks: the bursts are aimed at this long before the scheduled time (s),
early in the slot (the prewarm ends just before the slot opens)."""
TRIGGER_ALIGN_TOLERANCE_S = 0.001
"""Telemetry-triggered ticks: no phase shift while the bursts' median phase is within this of
the target (s)."""
PREWARM_HISTORY = 16
"""Prewarms whose longest duration sets the next prewarm's start (``GcsSettings.prewarm_gap_s``)."""
WAKE_EARLY_S = 0.0005
"""The sleep before a slot ends this long before it opens; the rest is spun (s)."""
MIN_SLEEP_S = 0.001
"""No sleep (and no prewarm) when the slot opens sooner than this (s)."""


class Telemetry(Protocol):
    """What the schedule reads of a vehicle link: its newest sample's kernel arrival stamp
    (``latest_sample().t_recv_mono_s``, perf_counter s), whether it is alive, and its smoothed
    arrival interval (s; NaN while unknown)."""

    @property
    def arrival_interval_s(self) -> float: ...

    def latest_sample(self) -> Any: ...

    def link_alive(self) -> bool: ...


class Waiter(Protocol):
    """How the loop waits between ticks; every method returns True when stopped.

    ``receives``: the waiter receives the links' datagrams while it waits, so a tick can start
    on their arrival (the telemetry trigger needs it)."""

    @property
    def receives(self) -> bool: ...

    @property
    def stall_pumps(self) -> int:
        """Times the link hub's thread had to pump because a tick stalled the loop."""

    def begin(self) -> None:
        """The loop takes over receiving (from now on it waits only through this waiter)."""

    def end(self) -> None:
        """Receiving goes back to its own thread (idempotent)."""

    def sleep_until(self, t: float) -> bool:
        """Wait (receiving, if it does) until clock time ``t``, or until stopped."""

    def wait_ready(self, deadline: float, ready: Callable[[], bool], spin: bool) -> bool:
        """Receive until ``ready()`` or ``deadline``, polling without sleeping when ``spin``."""

    def spin_until(self, t: float) -> None:
        """Busy-wait until clock time ``t`` (sub-millisecond precision, nothing received)."""

    def poll(self) -> None:
        """Receive what is pending now, without waiting."""

    def stopped(self) -> bool: ...


class HubWaiter:
    """Waits by pumping the pymavlink links' :class:`~cduuf_mav.vehicle_link.hub.LinkHub`
    (loop mode: no receiver thread runs during a tick)."""

    receives = True

    def __init__(self, hub: Any, stop: threading.Event) -> None:
        self.hub = hub
        self.stop = stop

    @property
    def stall_pumps(self) -> int:
        """Times the hub's thread pumped because a tick stalled the loop."""
        return int(self.hub.stall_pumps)

    def begin(self) -> None:
        self.hub.take()

    def end(self) -> None:
        self.hub.give_back()

    def sleep_until(self, t: float) -> bool:
        return bool(self.hub.pump_until(t, self.stop))

    def wait_ready(self, deadline: float, ready: Callable[[], bool], spin: bool) -> bool:
        return bool(self.hub.pump_until(deadline, self.stop, ready=ready, spin=spin))

    def spin_until(self, t: float) -> None:
        while time.perf_counter() < t:
            pass

    def poll(self) -> None:
        self.hub.poll()

    def stopped(self) -> bool:
        return self.stop.is_set()


class EventWaiter:
    """Waits by sleeping on the stop event (links that receive on their own threads)."""

    receives = False
    stall_pumps = 0

    def __init__(self, stop: threading.Event) -> None:
        self.stop = stop

    def begin(self) -> None:
        pass

    def end(self) -> None:
        pass

    def sleep_until(self, t: float) -> bool:
        return self.stop.wait(max(0.0, t - time.perf_counter()))

    def wait_ready(self, deadline: float, ready: Callable[[], bool], spin: bool) -> bool:
        while not ready() and time.perf_counter() < deadline:
            if self.stop.wait(0.0005):
                return True
        return self.stop.is_set()

    def spin_until(self, t: float) -> None:
        while time.perf_counter() < t:
            pass

    def poll(self) -> None:
        pass

    def stopped(self) -> bool:
        return self.stop.is_set()


def make_waiter(hub: Any, stop: threading.Event) -> Waiter:
    """The waiter for a run: through ``hub`` when there is one (pymavlink links), else sleeping."""
    return HubWaiter(hub, stop) if hub is not None else EventWaiter(stop)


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


def burst_complete(links: Sequence[Telemetry], opens: float, deadline: float) -> bool:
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


@dataclass(frozen=True)
class Slot:
    """One tick's place in the schedule (clock s): index ``k``, scheduled time ``t_k``, when its
    slot opened (``t_k`` on the clock trigger), its deadline (telemetry trigger; else 0), and how
    long the prewarm before it ran (s; 0: none)."""

    k: int
    scheduled: float
    opens: float
    deadline: float
    prewarm_s: float


class TickSchedule:
    """The fixed-rate schedule of ticks (see the module docstring). :meth:`next_slot` waits for
    the next tick's start; :meth:`tick_done` feeds the phase aligner after the tick."""

    def __init__(self, period_s: float, waiter: Waiter, telemetry: Sequence[Telemetry], *,
                 trigger: bool, early_s: float = 0.003, late_s: float = 0.003, spin: bool = False,
                 align: bool = True, prewarm: Callable[[], None] | None = None, prewarm_gap_s: float = 0.0003,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        """``trigger``: telemetry-triggered ticks (needs ``waiter.receives``); ``spin``: poll
        without sleeping inside the slot; ``align``: phase-lock to the telemetry; ``prewarm``:
        called once before each slot (None: no prewarm). The schedule starts now (``t_0``)."""
        if trigger and not waiter.receives:
            raise ValueError("telemetry-triggered ticks need a waiter that receives (a link hub)")
        self.period_s = float(period_s)
        self.waiter = waiter
        self.telemetry = telemetry
        self.trigger = trigger
        self.early_s = float(early_s) if trigger else 0.0
        self.late_s = float(late_s)
        self.spin = spin
        self.prewarm = prewarm
        self.prewarm_gap_s = float(prewarm_gap_s)
        self.clock = clock
        if not align:
            self.aligner: PhaseAligner | None = None
        elif trigger:  # aim the slots at the telemetry: the newest arrival just before the scheduled time
            self.aligner = PhaseAligner(target_s=TRIGGER_ALIGN_TARGET_S, tolerance_s=TRIGGER_ALIGN_TOLERANCE_S)
        else:
            self.aligner = PhaseAligner()
        self.t0 = clock()
        self.k = 0
        self._warm: deque[float] = deque([0.001], maxlen=PREWARM_HISTORY)  # s, the recent prewarms'

    @property
    def phase_shifts(self) -> int:
        """Phase shifts the aligner made so far."""
        return 0 if self.aligner is None else self.aligner.shifts

    def prewarm_lead_s(self) -> float:
        """How long before a slot opens the prewarm starts (s): the gap plus the longest recent prewarm."""
        return self.prewarm_gap_s + max(self._warm)

    def next_slot(self) -> Slot | None:
        """Wait for the next tick's start and return its slot; None when stopped first."""
        clock, period, waiter = self.clock, self.period_s, self.waiter
        while True:
            scheduled = self.t0 + self.k * period
            opens = scheduled - self.early_s
            delay = opens - clock()
            if delay < -period:  # overran by more than a period: skip the missed slots
                self.k = int((clock() - self.t0) / period) + 1
                continue
            break
        warm_s = 0.0
        if delay > MIN_SLEEP_S:
            warm = self.prewarm
            lead = self.prewarm_lead_s() if warm is not None else 0.0
            warm_at = opens - lead if warm is not None and delay > lead + MIN_SLEEP_S else None
            stopped = waiter.sleep_until(warm_at if warm_at is not None else opens - WAKE_EARLY_S)
            if warm is not None and warm_at is not None and not stopped:
                w0 = clock()
                warm()
                warm_s = clock() - w0
                self._warm.append(min(warm_s, 0.25 * period))
                stopped = waiter.sleep_until(opens - WAKE_EARLY_S)
            if stopped:
                return None
        deadline = 0.0
        if self.trigger:  # start when the slot's samples are in (kernel arrival stamps), at the latest at the deadline
            deadline = scheduled + self.late_s
            waiter.spin_until(opens)
            links = self.telemetry

            def ready() -> bool:
                return burst_complete(links, opens, deadline)

            if not ready() and waiter.wait_ready(deadline, ready, self.spin):
                return None
        else:
            waiter.spin_until(scheduled)  # spin the last half millisecond
            waiter.poll()  # what arrived while spinning (or while the prewarm ran)
        if waiter.stopped():
            return None
        return Slot(self.k, scheduled, opens, deadline, warm_s)

    def tick_done(self, slot: Slot, start: float, newest_arrival: float) -> None:
        """After the tick of ``slot`` (started at clock time ``start``, on a newest sample that
        arrived at ``newest_arrival``): move the schedule's origin by the aligner's shift and go
        on to the next slot."""
        al = self.aligner
        if al is not None:
            if self.trigger:
                intervals = [ln.arrival_interval_s for ln in self.telemetry]
                age = telemetry_phase_s(slot.scheduled - newest_arrival, intervals, self.period_s)
                self.t0 -= al.update(age, self.period_s)
            else:
                self.t0 -= al.update(start - newest_arrival, self.period_s)
        self.k = slot.k + 1
