"""Both vehicle links against a real ``cduuf sitl`` process over loopback UDP: connect,
parameters, state samples (ENU, measurement time), hold stream, arm, offboard, acceleration
setpoints (frame checked by the motion they cause), land; and the error paths (busy port, no
vehicle). Ports 22200-22299."""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest

from cduuf_mav.scenario import load_scenario
from cduuf_mav.vehicle_link.base import LinkError, LinkTimeout, VehicleLink
from cduuf_mav.vehicle_link.mavsdk_link import MavsdkLink
from cduuf_mav.vehicle_link.pymavlink_link import PymavlinkLink, check_udp_port_free
from gcs_procs import Proc

pytestmark = pytest.mark.timeout(90)


@pytest.fixture
def sitl(tmp_path, request):
    """One emulated UAV (paper-sinusoid's UAV 1) sending its API link to ``port``."""
    procs = []

    def start(port: int) -> Proc:
        p = Proc(["sitl", "--scenario", "paper-sinusoid", "--count", "1", "--api-remote-base", str(port),
                  "--api-local-base", str(port + 50), "--gcs-port", "0"], tmp_path / f"sitl{port}.log")
        procs.append(p)
        return p

    try:
        yield start
    finally:
        for p in procs:
            p.stop()


def _wait(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def _fly(link: VehicleLink) -> None:
    sc = load_scenario("paper-sinusoid")
    start = sc.uav_initial_states()[0][0]
    link.connect(15.0)
    try:
        params = link.read_params(["LF_SIZE_M", "LF_ENERGY_WH", "CDUUF_ACC_MAX", "NO_SUCH_PARAM"], 3.0)
        assert params.keys() == {"LF_SIZE_M", "LF_ENERGY_WH", "CDUUF_ACC_MAX"}
        assert params["LF_SIZE_M"] == pytest.approx(0.3, abs=1e-6)
        assert params["LF_ENERGY_WH"] == pytest.approx(70.0)
        assert params["CDUUF_ACC_MAX"] == pytest.approx(10.0)
        smp = _wait(link.latest_sample, 5.0, "a state sample")
        # ENU at the boundary: the scenario start (25-30 m up) comes back as ENU, z positive
        np.testing.assert_allclose(smp.position_enu_m, start, atol=0.05)
        now = time.time()
        assert now - 1.0 < smp.t_meas_unix_s <= now + 1e-3
        assert link.link_alive()
        link.start_hold_stream()
        time.sleep(0.8)
        link.arm(5.0)
        link.start_offboard(5.0)
        assert link.status().offboard and link.status().armed
        # +2 m/s^2 east and +2 m/s^2 up (ENU) for ~0.6 s: the vehicle must move east and climb
        t_end = time.monotonic() + 0.6
        while time.monotonic() < t_end:
            link.send_accel_enu(np.array([2.0, 0.0, 2.0]))
            time.sleep(0.04)
        time.sleep(0.1)
        s2 = link.latest_sample()
        assert s2.velocity_enu_mps[0] > 0.6 and s2.velocity_enu_mps[2] > 0.6, s2
        assert abs(s2.velocity_enu_mps[1]) < 0.2
        assert s2.position_enu_m[2] > start[2]
        # the keep-alive falls back to hold (braking) when the caller goes quiet
        time.sleep(1.5)
        s3 = link.latest_sample()
        assert np.linalg.norm(s3.velocity_enu_mps) < 0.5 * np.linalg.norm(s2.velocity_enu_mps)
        assert link.status().offboard  # the stream kept offboard alive (COM_OF_LOSS_T = 1 s)
        assert link.land(3.0)
        _wait(lambda: link.status().mode == "land", 3.0, "land mode")
    finally:
        link.close()


def test_pymavlink_link_flies_the_emulator(sitl):
    sitl(22200)
    link = PymavlinkLink(1, 22200)
    _fly(link)
    assert link.frames_in > 50 and link.frames_out > 20
    assert math.isfinite(link.clock_offset_s)  # wall clock minus the boot clock, estimated
    assert math.isfinite(link.round_trip_s) and link.round_trip_s >= 0.0  # the emulator answers TIMESYNC
    check_udp_port_free("127.0.0.1", 22200)  # released by close()


def test_timesync_offset_is_the_shortest_round_trips():
    """TIMESYNC: offset = our time at the exchange's midpoint minus the vehicle's boot clock, from
    the exchange with the shortest round trip; replies to nothing we sent, a zero tc1 or a
    negative round trip are ignored; until one came back the telemetry's estimate stands."""
    link = PymavlinkLink(1, 22262)
    try:
        link._offset_s = 999.0  # the stream's estimate
        assert link.clock_offset_s == 999.0 and math.isnan(link.round_trip_s)
        for ts1, sent, back, tc1 in ((1, 100.0, 100.2, 50.05), (2, 101.0, 101.04, 51.0), (3, 102.0, 102.5, 52.1)):
            link._sync_sent[ts1] = sent
            link._timesync_reply(int(tc1 * 1e9), ts1, back)
        assert link.round_trip_s == pytest.approx(0.04)
        assert link.clock_offset_s == pytest.approx(101.02 - 51.0)  # the 40 ms exchange's
        n = len(link._sync)
        link._timesync_reply(int(1e9), 77, 103.0)  # not ours
        link._sync_sent[4] = 104.0
        link._timesync_reply(0, 4, 104.01)  # tc1 = 0 is a request, not an answer
        link._sync_sent[5] = 105.0
        link._timesync_reply(int(1e9), 5, 104.9)  # came back before it left
        assert len(link._sync) == n
    finally:
        link.close()


@pytest.mark.interop
def test_mavsdk_link_flies_the_emulator(sitl):
    sitl(22220)
    link = MavsdkLink(1, 22220)
    _fly(link)
    assert link.sends > 10 and link.send_errors == 0


def test_pymavlink_frame_hook_sees_raw_frames_both_ways(sitl):
    sitl(22240)
    seen = {"in": 0, "out": 0}
    first: dict[str, bytes] = {}

    def hook(direction, data, sysid, t):
        assert sysid == 1 and isinstance(data, bytes) and t > 1e9
        seen[direction] += 1
        first.setdefault(direction, data)

    link = PymavlinkLink(1, 22240, frame_hook=hook)
    try:
        link.connect(15.0)
        link.read_params(["LF_SIZE_M"], 2.0)
        assert seen["in"] > 0 and seen["out"] > 0
        assert first["in"][0] == 0xFD and first["out"][0] == 0xFD  # MAVLink 2 magic both ways
    finally:
        link.close()


def test_busy_port_is_refused():
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", 22260))
    try:
        with pytest.raises(LinkError, match="22260"):
            PymavlinkLink(1, 22260).connect(1.0)
        link = MavsdkLink(1, 22260)
        try:
            with pytest.raises(LinkError, match="22260"):
                link.connect(1.0)
        finally:
            link.close()
    finally:
        blocker.close()


def test_no_vehicle_times_out_quickly():
    link = PymavlinkLink(3, 22261)
    t0 = time.monotonic()
    try:
        with pytest.raises(LinkTimeout, match="UAV 3"):
            link.connect(0.5)
    finally:
        link.close()
    assert time.monotonic() - t0 < 3.0


def test_links_share_one_hub_and_the_loop_can_take_it_over(tmp_path):
    """Two links on one LinkHub: one receiver thread for both (none per link); in loop mode the
    caller's pump_until receives, and when the caller stops pumping the hub's thread keeps the
    links served (stall guard)."""
    import threading

    from cduuf_mav.vehicle_link.hub import LinkHub

    sitl_proc = Proc(["sitl", "--scenario", "paper-sinusoid", "--count", "2", "--api-remote-base", "22270",
                      "--api-local-base", "22290", "--gcs-port", "0"], tmp_path / "sitl2.log")
    hub = LinkHub(name="t-hub", max_stall_s=0.1)
    links = [PymavlinkLink(1, 22270, hub=hub), PymavlinkLink(2, 22271, hub=hub)]
    try:
        for ln in links:
            ln.connect(15.0)
        names = [t.name for t in threading.enumerate()]
        assert names.count("t-hub") == 1 and not any(n.endswith(("-rx", "-stream")) for n in names), names
        for ln in links:
            _wait(ln.latest_sample, 5.0, f"UAV {ln.uav_id} sample")
        hub.take()
        n0 = [ln.samples_received for ln in links]
        hub.pump_until(time.perf_counter() + 0.3)
        n1 = [ln.samples_received for ln in links]
        assert all(b - a >= 5 for a, b in zip(n0, n1)), (n0, n1)  # 50 Hz: ~15 each
        time.sleep(0.5)  # the loop "stalls": the hub's thread pumps instead
        assert hub.stall_pumps >= 2
        assert all(ln.samples_received > b for ln, b in zip(links, n1))
        hub.give_back()
        n2 = [ln.samples_received for ln in links]
        time.sleep(0.3)
        assert all(ln.samples_received - b >= 5 for ln, b in zip(links, n2))
    finally:
        for ln in links:
            ln.close()
        hub.close()
        sitl_proc.stop()
    assert not any(t.name == "t-hub" for t in threading.enumerate())


def test_sample_arrival_is_the_kernels_receive_time(tmp_path):
    """A datagram that waits in the socket buffer (the loop busy, nobody pumping) keeps the
    time it arrived: the sample's ``t_recv_mono_s`` is the kernel's receive stamp, not the time
    a later pump read it."""
    from cduuf_mav.vehicle_link.hub import LinkHub

    sitl_proc = Proc(["sitl", "--scenario", "paper-sinusoid", "--count", "1", "--api-remote-base", "22280",
                      "--api-local-base", "22296", "--gcs-port", "0"], tmp_path / "sitl1.log")
    hub = LinkHub(name="t-hub-stamp", max_stall_s=30.0)  # its thread never pumps for the loop here
    link = PymavlinkLink(1, 22280, hub=hub)
    try:
        link.connect(15.0)
        _wait(link.latest_sample, 5.0, "a sample")
        assert link._kernel_stamps  # Linux
        hub.take()
        hub.pump_until(time.perf_counter() + 0.05)  # drain what is there
        n0 = link.samples_received
        arrivals: list[float] = []
        offer = link._offer_sample
        link._offer_sample = lambda smp: (arrivals.append(smp.t_recv_mono_s), offer(smp))
        t_quiet = time.perf_counter()
        time.sleep(0.12)  # 50 Hz telemetry: ~6 samples wait in the kernel's buffer
        t_read = time.perf_counter()
        hub.poll()
        assert link.samples_received - n0 >= 3
        # every sample read by that one poll keeps its arrival time: after the quiet period began,
        # in order, and before the read (a read-time stamp would put all of them at or after
        # t_read; the newest may have come during the poll itself). How far apart they came is
        # the sender's schedule, which a loaded machine stretches or bunches: not asserted.
        assert len(arrivals) >= 3
        assert all(t_quiet < a for a in arrivals), (t_quiet, arrivals)
        assert all(a < t_read for a in arrivals[:-1]), (arrivals, t_read)
        assert all(a <= b for a, b in zip(arrivals, arrivals[1:])), np.diff(arrivals)
        assert link.latest_sample().t_recv_mono_s == arrivals[-1]
    finally:
        hub.give_back()
        link.close()
        hub.close()
        sitl_proc.stop()
