"""The ground station's tick schedule, in-process against real emulators over loopback: what
holds on any machine under any load (ticks never start before their slot or scheduled time,
always on samples that arrived before them, slots in order, the trigger fires on bursts),
and the slot logic on made-up arrivals. How soon after the burst ticks start, and how often
they catch it, are wall-clock figures: ``tools/bench_gcs.py`` prints them. Ports 22700-22849."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
import pytest

from cduuf_mav.config import load_config
from cduuf_mav.cpu_layout import cpus_except, default_loop_cpu
from cduuf_mav.gcs.schedule import burst_complete
from cduuf_mav.gcs.settings import GcsError, GcsSettings
from cduuf_mav.gcs.station import GroundStation
from cduuf_mav.scenario import load_scenario
from cduuf_mav.zenoh_config import ZenohOptions
from gcs_procs import Proc

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def _fly(tmp_path, port: int, trigger: str, mission_s: float = 5.0, loop_cpu: int | None = None):
    sc = load_scenario("paper-sinusoid")
    cfg = load_config(overrides=sc.controller)
    zen = f"tcp/127.0.0.1:{port + 40}"
    fleet = f"tloop{port}"
    settings = GcsSettings(rate_hz=25.0, api_port_base=port, fleet=fleet, zenoh=ZenohOptions(connect=(zen,), listen=(zen,)),
                           time_limit_s=mission_s, linger_s=1e9, tick_trigger=trigger, loop_cpu=loop_cpu)
    others = cpus_except(loop_cpu)  # pinned: the emulators on the other CPUs, as cduuf up runs them
    sitl = Proc(["sitl", "--scenario", "paper-sinusoid", "--api-remote-base", str(port), "--api-local-base", str(port + 20),
                 "--gcs-port", "0", "--log-level", "WARNING"], tmp_path / "sitl.log", cpus=others)
    usv = None
    station = GroundStation(sc, cfg, settings)
    try:
        station.setup()
        usv = Proc(["usv", "--scenario", "paper-sinusoid", "--fleet", fleet, "--epoch", repr(time.time()),
                    "--zenoh-connect", zen, "--zenoh-listen", "tcp/127.0.0.1:0"], tmp_path / "usv.log", cpus=others)
        outcome = station.run()
    finally:
        station.close()
        for p in (usv, sitl):
            if p is not None:
                p.stop()
    tm = outcome.timings
    start = np.array([t.start for t in tm])
    sched = np.array([t.scheduled for t in tm])
    wait = start - np.array([t.newest_arrival for t in tm])
    return settings, start, sched, wait, outcome, station.slot_spin


@pytest.mark.parametrize("pinned", [False, True], ids=["sleeping", "pinned-polling"])
def test_telemetry_triggered_ticks_start_when_the_burst_is_in(tmp_path, pinned):
    """What holds under any load (how soon after the burst a tick starts, and how many ticks
    catch it, are wall-clock figures: ``tools/bench_gcs.py`` prints them)."""
    loop_cpu = default_loop_cpu() if pinned else None
    if pinned and loop_cpu is None:
        pytest.skip("needs >= 2 CPUs")
    settings, start, sched, wait, outcome, spun = _fly(tmp_path, 22800 if pinned else 22700, "telemetry",
                                                       loop_cpu=loop_cpu)
    assert spun is pinned  # auto: poll in the slot only on a CPU of its own
    # with the approach corridor (17) is infeasible on a few ticks under heavy load (2-9 of about
    # 125 beside a soak stream; docs/corridor.md): those fly the safety QP; no other fallback
    assert set(outcome.fallback_counts) <= {"infeasible"}, outcome.fallback_counts
    assert len(start) >= 10 and outcome.ticks == len(start)
    # slots in order (a phase shift moves the next one earlier by less than a period)
    assert np.all(np.diff(sched) > 0), np.diff(sched).min()
    # no tick starts before its slot opens (the loop spins up to it) ...
    opens = sched - settings.trigger_early_s
    assert np.all(start >= opens - 1e-6), (start - opens).min()
    # ... every tick used a sample that arrived before it started (kernel stamps on the loop's clock) ...
    assert np.all(np.isfinite(wait)) and np.all(wait > -1e-4), wait.min()
    # ... and the trigger fires on the bursts: ticks that started inside the slot, before the
    # deadline, on a sample that arrived since the slot opened
    deadline = sched + settings.trigger_late_s
    newest = start - wait
    on_burst = (start < deadline) & (newest >= opens)
    assert on_burst.any(), np.percentile(start - sched, [5, 50, 95])


def test_clock_ticks_start_on_schedule(tmp_path):
    """Clock ticks never start before their scheduled time, on samples that arrived before it."""
    settings, start, sched, wait, outcome, _ = _fly(tmp_path, 22750, "clock")
    # with the approach corridor (17) is infeasible on a few ticks under heavy load (2-9 of about
    # 125 beside a soak stream; docs/corridor.md): those fly the safety QP; no other fallback
    assert set(outcome.fallback_counts) <= {"infeasible"}, outcome.fallback_counts
    assert len(start) >= 10
    assert np.all(np.diff(sched) > 0), np.diff(sched).min()
    assert np.all(start >= sched - 1e-6), (start - sched).min()
    assert np.all(np.isfinite(wait)) and np.all(wait > -1e-4), wait.min()


class _Link:
    """A vehicle link as burst_complete sees it: newest arrival (perf_counter s), alive, interval."""

    def __init__(self, t_recv: float | None, alive: bool = True, interval: float = 0.02) -> None:
        self._smp = None if t_recv is None else SimpleNamespace(t_recv_mono_s=t_recv)
        self._alive = alive
        self.arrival_interval_s = interval

    def latest_sample(self):
        return self._smp

    def link_alive(self) -> bool:
        return self._alive


def test_burst_complete_waits_only_for_the_uavs_due_in_the_slot():
    opens, deadline = 10.0, 10.006
    assert burst_complete([_Link(10.001), _Link(10.002)], opens, deadline)  # both arrived in the slot
    assert not burst_complete([_Link(10.001), _Link(9.983)], opens, deadline)  # second due at 10.003, in the slot: wait
    assert not burst_complete([_Link(9.985)], opens, deadline)  # due at 10.005, before the deadline: wait
    assert burst_complete([_Link(9.9861)], opens, deadline)  # due just after the deadline: not this slot
    assert burst_complete([_Link(9.995, interval=0.02)], opens, deadline)  # due at 10.015: next slot
    assert not burst_complete([_Link(9.999, interval=float("nan"))], opens, deadline)  # unknown interval: wait
    assert burst_complete([_Link(9.99, alive=False)], opens, deadline)  # a dead link is not waited for
    assert burst_complete([_Link(None)], opens, deadline)  # nor one never heard
    assert burst_complete([], opens, deadline)


def test_bad_trigger_settings_are_refused():
    sc = load_scenario("paper-sinusoid")
    cfg = load_config(overrides=sc.controller)
    with pytest.raises(GcsError, match="tick trigger"):
        GroundStation(sc, cfg, GcsSettings(tick_trigger="sometimes"))
    with pytest.raises(GcsError, match="half the period"):
        GroundStation(sc, cfg, GcsSettings(trigger_early_s=0.01, trigger_late_s=0.02))
