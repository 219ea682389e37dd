"""The setpoint keep-alive (cduuf_mav.gcs.keepalive): its feed format, its braking plan, and
the real process over real sockets: silent while fed, braking to a stop from the ground
station's own socket when the feed stops, gone at goodbye, and gone (port released) once the
UAVs are stopped when the ground station crashes. Only ephemeral loopback ports."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as ml

from cduuf_mav.gcs.keepalive import BrakePlan, Endpoint, KeepAlive, decode_feed, encode_feed, serve


def _udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def _setpoints(sock: socket.socket, timeout_s: float, max_s: float = 5.0) -> list[tuple[tuple[str, int], ml.MAVLink_message]]:
    """(source address, SET_POSITION_TARGET_LOCAL_NED) received until ``timeout_s`` of quiet,
    for at most ``max_s``."""
    parser = ml.MAVLink(None)
    got = []
    sock.settimeout(timeout_s)
    end = time.monotonic() + max_s
    while time.monotonic() < end:
        try:
            data, addr = sock.recvfrom(4096)
        except TimeoutError:
            return got
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                got.append((addr, m))
    return got


def test_feed_round_trip_and_malformed_feeds():
    ctl = np.array([True, False])
    v = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    a = -v
    xi = np.array([10.0, 8.0])
    t, c, v2, a2, xi2 = decode_feed(encode_feed(12.5, ctl, v, a, xi))
    assert t == 12.5 and c.tolist() == [True, False]
    assert np.array_equal(v2, v) and np.array_equal(a2, a) and np.array_equal(xi2, xi)
    good = encode_feed(1.0, ctl, v, a, xi)
    assert decode_feed(good[:-1]) is None and decode_feed(good + b"x") is None and decode_feed(b"") is None
    assert decode_feed(b"XXXX" + good[4:]) is None
    assert decode_feed(encode_feed(1.0, ctl, v * np.nan, a, xi)) is None  # NaN state: ignored, not acted on


def test_brake_plan_propagates_then_stops_without_overshoot():
    """v = (2, 0, -1) m/s at the last feed with a = (5, 0, 0) being applied: at the take-over
    0.1 s later v = (2.5, 0, -1); the brake is xi on each moving axis until the last interval,
    which lands each axis on 0; then hover (a = 0)."""
    plan = BrakePlan(0.0, np.array([True, False]), np.array([[2.0, 0.0, -1.0], [1.0, 1.0, 1.0]]),
                     np.array([[5.0, 0.0, 0.0], [0.0, 0.0, 0.0]]), np.array([10.0, 10.0]), 0.02)
    a0 = plan.step(0.1)
    assert np.allclose(plan.v[0], [2.5, 0.0, -1.0])
    assert np.allclose(a0[0], [-10.0, 0.0, 10.0]) and np.isnan(a0[1]).all()  # an uncontrolled UAV gets nothing
    vx = [plan.v[0, 0]]
    t = 0.1
    while not plan.stopped(1e-9):
        t += 0.02
        plan.step(t)
        vx.append(plan.v[0, 0])
        assert t < 1.0, "never stopped"
    assert min(vx) >= -1e-9  # no reversal
    t += 0.02
    assert np.allclose(plan.step(t)[0], 0.0) and np.allclose(plan.v[0], 0.0)  # hover


def test_serve_is_silent_while_fed_then_brakes_from_the_ground_stations_socket():
    vehicle, gcs = _udp(), _udp()
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    ep = Endpoint(gcs.fileno(), vehicle.getsockname(), 1, 1, (245, 190))
    out: dict = {}
    th = threading.Thread(target=lambda: out.update(serve(theirs, [ep], silence_s=1.0, rate_hz=50.0, give_up_s=30.0)))
    th.start()
    try:
        v, a, xi = np.array([[3.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 0.0]]), np.array([10.0])
        for _ in range(15):  # fed every 20 ms: 1 s of silence never passes
            ours.send(encode_feed(time.monotonic(), np.array([True]), v, a, xi))
            time.sleep(0.02)
        assert _setpoints(vehicle, 0.3) == []
        got = _setpoints(vehicle, 2.0, max_s=2.5)  # silent now: the take-over after 1 s, then 50 Hz
        assert len(got) >= 5
        assert {addr for addr, _ in got} == {gcs.getsockname()}  # from the ground station's own port
        m = got[0][1]
        assert (m.target_system, m.target_component, m.type_mask, m.coordinate_frame) == (1, 1, 3135, ml.MAV_FRAME_LOCAL_NED)
        # ENU east 3 m/s is NED y: braked at xi first, zero (hover) at the end
        assert m.afy == pytest.approx(-10.0) and m.afx == 0.0 and m.afz == 0.0
        # (whether a later one reverses slightly depends on the send intervals the machine gives: the
        # plan integrates its own commands over the true intervals, BrakePlan's test has exact ones)
        assert abs(got[-1][1].afy) < 0.5 and got[-1][1].afx == 0.0 and got[-1][1].afz == 0.0
        ours.send(b"KAB1")  # goodbye
        th.join(5.0)
        assert not th.is_alive()
        assert out["takeovers"] == 1 and out["feeds"] == 15 and out["bad"] == 0 and out["setpoints"] == len(got)
    finally:
        ours.close()
        th.join(5.0)
        theirs.close()
        vehicle.close()
        gcs.close()


def test_the_process_stops_on_goodbye_and_after_a_crash_releases_the_port():
    vehicle = _udp()
    gcs = _udp()
    port = gcs.getsockname()[1]
    try:
        ka = KeepAlive([Endpoint(gcs.fileno(), vehicle.getsockname(), 1, 1, (245, 190))], silence_s=0.2)
        ka.feed(np.array([True]), np.zeros((1, 3)), np.zeros((1, 3)), np.array([10.0]))
        ka.close(timeout_s=10.0)  # goodbye: it exits at once, nothing sent
        assert ka.proc.returncode == 0 and _setpoints(vehicle, 0.5) == []
        ka = KeepAlive([Endpoint(gcs.fileno(), vehicle.getsockname(), 1, 1, (245, 190))], silence_s=0.2)
        ka.feed(np.array([True]), np.array([[0.0, 2.0, 0.0]]), np.zeros((1, 3)), np.array([10.0]))
        gcs.close()  # the ground station "crashes": its socket and feed close without goodbye
        ka._sock.close()
        ka.proc.wait(timeout=20.0)  # stopped: it leaves the vehicle to its failsafe and exits
        got = _setpoints(vehicle, 0.2)  # all it sent, queued at the vehicle's socket (however slow its start)
        assert got and got[0][1].afx == pytest.approx(-10.0)  # ENU north 2 m/s = NED x
        again = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        again.bind(("127.0.0.1", port))  # the port is free for a new ground station
        again.close()
    finally:
        vehicle.close()
        gcs.close()
