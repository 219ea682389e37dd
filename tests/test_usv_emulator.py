"""USV emulator and `cduuf usv`, and the one-machine rendezvous convention (ports 21200-21299)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from cduuf_mav.fleet_view import FleetView
from cduuf_mav.scenario import load_scenario
from cduuf_mav.zenoh_config import ZenohConfigError, ZenohOptions, build_config, open_session, options_to_argv
from sitl.usv import UsvEmulator

SCENARIO_EVENTS = """
name = "usv-events"
duration_s = 10.0
[[uavs]]
features = { size_m = 0.3, energy_wh = 70 }
[[usvs]]
path = { kind = "waypoints", points = [[0, 0, 0], [10, 10, 0]] }
features = { size_m = 1.0, energy_wh = 200 }
[[usvs]]
path = { kind = "stationary", position_m = [3, 4] }
features = { size_m = 0.5, energy_wh = 100 }
[[events]]
t_s = 2.0
usv = 2
kind = "silent"
[[events]]
t_s = 4.0
usv = 2
kind = "resume"
[[events]]
t_s = 3.0
usv = 1
kind = "set_features"
features = { energy_wh = 0.0 }
"""


def _wait(pred: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_states_follow_paths_and_events(tmp_path: Path) -> None:
    p = tmp_path / "ev.toml"
    p.write_text(SCENARIO_EVENTS)
    sc = load_scenario(p)
    emu = UsvEmulator(sc, None, epoch_unix_s=1000.0)
    s = emu.states(1.0)
    assert [x.usv_id for x in s] == [1, 2]
    assert s[0].position_enu_m == pytest.approx((1.0, 0.0, 0.0))
    assert s[0].velocity_enu_mps == pytest.approx((1.0, 0.0, 0.0))
    assert s[0].heading_enu_rad == pytest.approx(0.0)
    assert s[0].stamp_unix_s == 1001.0 and s[0].t_s == 1.0
    assert s[1].position_enu_m == (3.0, 4.0, 0.0) and s[1].heading_enu_rad is None
    assert [x.usv_id for x in emu.states(2.5)] == [1]  # USV 2 silent from t = 2 s
    s = emu.states(3.5)
    assert s[0].features == {"size_m": 1.0, "energy_wh": 0.0}  # feature change at t = 3 s
    assert [x.usv_id for x in emu.states(4.0)] == [1, 2]  # resumed
    emu.set_silent(1, True)
    emu.set_features(2, {"energy_wh": 42.0})
    s = emu.states(5.0)
    assert [x.usv_id for x in s] == [2] and s[0].features["energy_wh"] == 42.0
    emu.set_silent(1, None)
    assert len(emu.states(5.0)) == 2
    seqs = [emu.states(6.0)[0].seq for _ in range(3)]
    assert seqs == sorted(seqs) and len(set(seqs)) == 3


def test_paper_charging_failure_and_bad_options() -> None:
    sc = load_scenario("paper-sinusoid")
    emu = UsvEmulator(sc, None)
    assert emu.states(2.9)[5].features["energy_wh"] == sc.usvs[5].features["energy_wh"]
    assert emu.states(3.0)[5].features["energy_wh"] == sc.usv_feature_matrix(3.0)[5, 1]
    with pytest.raises(ValueError):
        UsvEmulator(sc, None, rate_hz=0)
    with pytest.raises(ValueError):
        UsvEmulator(sc, None, usv_ids=[7])


def test_zenoh_options() -> None:
    with pytest.raises(ZenohConfigError):
        build_config(ZenohOptions(connect=("nonsense",)))
    with pytest.raises(ZenohConfigError):
        build_config(ZenohOptions(overrides=(("mode", "not json5 {"),)))
    conf = build_config()
    text = str(conf)
    assert "127.0.0.1:7447" in text
    o = ZenohOptions(mode="client", connect=("tcp/10.0.0.2:7447",), overrides=(("transport/shared_memory/enabled", "false"),))
    import argparse

    from cduuf_mav.zenoh_config import add_zenoh_arguments, options_from_args

    ap = argparse.ArgumentParser()
    add_zenoh_arguments(ap)
    assert options_from_args(ap.parse_args(options_to_argv(o))) == o


@pytest.mark.integration
def test_rate_over_zenoh() -> None:
    port, fleet, rate = 21201, "emu-rate", 25.0
    a = open_session(ZenohOptions.loopback(port))
    b = open_session(ZenohOptions.loopback(port, listen=False))
    sc = load_scenario("paper-circles")
    view = FleetView(b, fleet, usv_ids=range(1, 6))
    t_seen: list[float] = []
    view.add_listener(lambda k, raw, t, st, r: t_seen.append(st.t_s) if st is not None and st.usv_id == 1 else None)
    emu = UsvEmulator(sc, a, fleet=fleet, rate_hz=rate)
    try:
        assert _wait(lambda: emu._pubs[1].matching_status.matching, 5.0)
        emu.start(duration_s=1.0)
        assert _wait(lambda: len(t_seen) >= 10, 5.0)
        emu._thread.join(5.0)
        dt = np.diff(t_seen)
        assert (dt > 0).all()
        assert 0.5 / rate <= float(np.median(dt)) <= 2.0 / rate
    finally:
        emu.stop()
        view.close()
        b.close()
        a.close()


@pytest.mark.integration
def test_rendezvous_convention_any_start_order_and_holder_exit() -> None:
    """The default convention (on a test port): whoever starts first holds the port; the
    others mesh through gossip, and keep talking after the holder exits."""
    port, fleet = 21211, "emu-rv"
    sc = load_scenario("paper-circles")
    holder = open_session(ZenohOptions.rendezvous(port))  # a consumer started first
    pub = open_session(ZenohOptions.rendezvous(port))  # its listen on `port` fails quietly
    late = None
    emu = None
    views: list[FleetView] = []
    try:
        v_holder = FleetView(holder, fleet, usv_ids=range(1, 6))
        views.append(v_holder)
        emu = UsvEmulator(sc, pub, fleet=fleet, rate_hz=20.0)
        emu.start()
        assert _wait(lambda: v_holder.snapshot().available.all(), 8.0)
        late = open_session(ZenohOptions.rendezvous(port))
        v_late = FleetView(late, fleet, usv_ids=range(1, 6), stale_after_s=0.5)
        views.append(v_late)
        assert _wait(lambda: v_late.snapshot().available.all(), 8.0)
        v_holder.close()
        holder.close()
        holder = None
        n = v_late.counters()["accepted"]
        assert _wait(lambda: v_late.counters()["accepted"] >= n + 50, 8.0)
        assert v_late.snapshot().available.all()
    finally:
        if emu is not None:
            emu.stop()
        for v in views:
            v.close()
        for s in (late, pub, holder):
            if s is not None:
                s.close()


def _port_open(port: int) -> bool:
    import socket

    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.mark.integration
def test_usv_command_publishes_and_stops_on_sigterm() -> None:
    port, fleet = 21221, "emu-cli"
    cmd = [sys.executable, "-m", "cduuf_mav.cli", "usv", "--scenario", "paper-sinusoid", "--fleet", fleet,
           "--rate-hz", "20"] + options_to_argv(ZenohOptions.rendezvous(port))
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    # the publisher first, holding the port (the rendezvous test above covers consumer-first)
    assert _wait(lambda: _port_open(port), 15.0), "cduuf usv never listened"
    view_s = open_session(ZenohOptions.rendezvous(port))
    view = FleetView(view_s, fleet, usv_ids=range(1, 7))
    try:
        assert _wait(lambda: view.snapshot().available.all(), 15.0), view.counters()
        s = view.snapshot()
        sc = load_scenario("paper-sinusoid")
        for k in range(6):
            pos, _, _ = sc.usvs[k].path.state(s.t_s[k])
            np.testing.assert_allclose(s.position_enu_m[k], pos, atol=1e-9)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 130  # stopped by a signal (the CLI skeleton's exit codes)
        assert "6 USVs of paper-sinusoid" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
        view.close()
        view_s.close()


def test_usv_command_bad_options() -> None:
    from sitl.usv_cli import main

    assert main(["--scenario", "no-such-scenario"]) == 2
    assert main(["--scenario", "paper-circles", "--fleet", "a*b"]) == 2
    assert main(["--scenario", "paper-circles", "--zenoh-cfg", "novalue"]) == 2
    assert main(["--scenario", "paper-circles", "--usv", "9", "--zenoh-listen", "tcp/127.0.0.1:21231"]) == 2


@pytest.mark.integration
def test_consumer_connecting_before_the_publisher_listens() -> None:
    """Explicit endpoints (as `cduuf up` uses them): the consumer's connect is retried until
    the publisher's listener appears."""
    port, fleet = 21241, "emu-order"
    sub = open_session(ZenohOptions.loopback(port, listen=False))  # nobody listens yet
    pub = emu = None
    view = FleetView(sub, fleet, usv_ids=range(1, 6))
    try:
        time.sleep(1.5)
        assert view.counters()["received"] == 0
        pub = open_session(ZenohOptions.loopback(port))
        emu = UsvEmulator(load_scenario("paper-circles"), pub, fleet=fleet, rate_hz=20.0)
        emu.start()
        assert _wait(lambda: view.snapshot().available.all(), 10.0)
    finally:
        if emu is not None:
            emu.stop()
        view.close()
        if pub is not None:
            pub.close()
        sub.close()
