"""The ground station's loop timing, in-process against real emulators over loopback: ticks
triggered by the telemetry burst start right after the newest UAV sample arrives (kernel receive
stamps) while keeping the nominal rate, sleeping in the slot or, with the loop pinned to a CPU
of its own, polling; clock-scheduled ticks start on their schedule. Ports 22700-22849."""

from __future__ import annotations

import time

import numpy as np
import pytest

from cduuf_mav.config import load_config
from cduuf_mav.cpu_layout import cpus_except, default_loop_cpu
from cduuf_mav.gcs.station import GcsError, GcsSettings, GroundStation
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
    loop_cpu = default_loop_cpu() if pinned else None
    if pinned and loop_cpu is None:
        pytest.skip("needs >= 2 CPUs")
    settings, start, sched, wait, outcome, spun = _fly(tmp_path, 22800 if pinned else 22700, "telemetry",
                                                       loop_cpu=loop_cpu)
    assert spun is pinned  # auto: poll in the slot only on a CPU of its own
    assert outcome.fallback_counts == {}
    n = len(start)
    # no slot skipped over the loop's span (the mission clock starts with the USVs' emulator,
    # which under load comes up a second or so before the loop's first tick)
    assert n >= 50 and n >= 0.95 * (start[-1] - start[0]) * 25.0, (n, start[-1] - start[0])
    # the nominal rate holds on average (the phase follows the bursts, the period does not drift)
    mean_period = (start[-1] - start[10]) / (n - 11)
    assert mean_period == pytest.approx(0.04, rel=0.02)
    # no tick starts before its slot opens, and most start on the burst (before the deadline) ...
    late = start - sched
    assert np.all(late >= -settings.trigger_early_s - 1e-4)
    assert np.mean(late < settings.trigger_late_s - 2e-4) > 0.6, np.percentile(late, [5, 50, 95])
    # ... right after the newest sample's arrival (the kernel's stamp, not the read time): clock
    # ticks start 2-5 ms after it (median, aligned), triggered ones ~0.2 ms
    assert np.median(wait) < 0.0015, np.percentile(wait, [5, 50, 95])


def test_clock_ticks_start_on_schedule(tmp_path):
    settings, start, sched, wait, outcome, _ = _fly(tmp_path, 22750, "clock")
    assert outcome.fallback_counts == {}
    late = start - sched
    assert np.median(np.abs(late)) < 5e-4 and np.all(late > -1e-4), np.percentile(late, [5, 50, 95])
    assert 0.0 < np.median(wait) < 0.02  # samples are older at tick start than with the trigger


def test_bad_trigger_settings_are_refused():
    sc = load_scenario("paper-sinusoid")
    cfg = load_config(overrides=sc.controller)
    with pytest.raises(GcsError, match="tick trigger"):
        GroundStation(sc, cfg, GcsSettings(tick_trigger="sometimes"))
    with pytest.raises(GcsError, match="half the period"):
        GroundStation(sc, cfg, GcsSettings(trigger_early_s=0.01, trigger_late_s=0.02))
