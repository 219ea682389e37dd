"""sitl.host: fixed-step physics in one loop, seeded sensor noise, fault isolation between
vehicles, clean failure on a taken port."""

import socket
import statistics
import time

import pytest

from sitl.host import Host, UavConfig, start_uavs
from sitl.telemetry import measured
from sitl.vehicle import Disturbance

pytestmark = pytest.mark.integration

BASE = 20700  # this file's ports: 20700-20799


def _cfg(i: int, **kw) -> UavConfig:
    return UavConfig(instance=i, api_remote_base=BASE + 40, api_local_base=BASE + 80, gcs_port=0,
                     position_enu_m=(0.0, 0.0, 10.0), **kw)


def wait_steps(host: Host, n: int, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    start = host.steps
    while host.steps - start < n and time.monotonic() < deadline:
        time.sleep(0.01)
    assert host.steps - start >= n, "physics did not advance"


def test_fixed_steps_and_seeded_noise():
    host = start_uavs([_cfg(0, disturbance=Disturbance(noise_pos_m=0.5, seed=1)), _cfg(1)])
    try:
        wait_steps(host, 20)
        assert host.sim_t == pytest.approx(time.monotonic() - host.t0, abs=0.5)  # vehicle time = wall time
        noisy, clean = host.nodes
        zs = [measured(noisy)[0][2] for _ in range(2000)]
        assert statistics.mean(zs) == pytest.approx(10.0, abs=0.05)
        assert statistics.stdev(zs) == pytest.approx(0.5, rel=0.1)
        assert noisy.vehicle.pos[2] == 10.0  # the truth is untouched
        assert measured(clean)[0] is clean.vehicle.pos  # noise off by default
    finally:
        host.stop()


def test_one_faulty_vehicle_does_not_stop_the_others():
    host = start_uavs([_cfg(0), _cfg(1)])
    try:
        bad = host.nodes[0].vehicle

        def broken(dt, t):
            raise RuntimeError("injected fault")

        bad.step = broken
        wait_steps(host, 30)
        assert host.nodes[0].counters["faults"] >= 30
        good = host.nodes[1]
        t_before = host.sim_t
        wait_steps(host, 10)
        assert host.sim_t > t_before and good.counters.get("faults", 0) == 0
    finally:
        host.stop()


def test_taken_port_raises_and_releases_the_others():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", BASE + 81))
    try:
        with pytest.raises(OSError, match="cannot bind"):
            start_uavs([_cfg(0), _cfg(1)])
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", BASE + 80))  # instance 0's port was closed again
        probe.close()
    finally:
        s.close()


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _wait(cond, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.005)
    assert cond()


def test_late_loop_catches_up_exactly_and_a_stall_jumps_the_clock():
    from cduuf_mav.mavlink_wire.px4_modes import FlightMode
    from sitl.vehicle import Setpoint

    clock = FakeClock()
    host = Host(100.0, clock=clock)
    node = host.add_uav(_cfg(0, params={"COM_OF_LOSS_T": 60.0}))
    v = node.vehicle
    v.on_setpoint(Setpoint(acc=(1.0, 0.0, 0.0)), 0.0)
    assert v.set_mode(FlightMode.OFFBOARD, 0.0) == 0
    host.start()
    try:
        clock.t += 0.5  # the loop wakes up 0.5 s late: 20 fixed steps, then coarse ones
        _wait(lambda: host.sim_t >= 0.5 - 1e-9)
        assert v.pos[0] == pytest.approx(0.5 * 0.5**2, abs=1e-9) and v.vel[0] == pytest.approx(0.5, abs=1e-9)
        assert host.overruns == 0
        clock.t += 10.0  # a stall beyond MAX_BACKLOG_S: the clock jumps, the vehicle stands still
        _wait(lambda: host.overruns == 1 and host.sim_t >= clock.t - host.t0 - 0.02)  # the jump lands after the count
        assert host.sim_t == pytest.approx(clock.t - host.t0, abs=0.02)
        # only the MAX_CATCHUP (20) fixed steps ran before the jump: t = 0.7 s of motion in all
        assert v.pos[0] == pytest.approx(0.5 * 0.7**2, abs=1e-9)
    finally:
        host.stop()


def test_telemetry_leaves_on_the_physics_grid_in_one_burst():
    """Streams are stamped with the state's step time and anchored at the host's start: a 50 Hz
    stream of every vehicle leaves on the same 100 Hz step, exactly 20 ms apart, also for a
    stream whose rate was set later by MAV_CMD_SET_MESSAGE_INTERVAL at an arbitrary moment."""
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import common as ml

    remote, local = BASE + 50, BASE + 60
    socks = []
    for i in range(3):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", remote + i))
        s.settimeout(0.5)
        socks.append(s)
    cfgs = [UavConfig(instance=i, api_remote_base=remote, api_local_base=local, gcs_port=0,
                      api_rates_hz={"LOCAL_POSITION_NED": 50.0 if i < 2 else 30.0}) for i in range(3)]
    host = start_uavs(cfgs)
    try:
        time.sleep(0.137)  # an arbitrary phase: UAV 2 goes from 30 to 50 Hz now
        mav = ml.MAVLink(None, 255, 190)
        cmd = mav.command_long_encode(3, 1, ml.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                      ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20000, 0, 0, 0, 0, 0)
        socks[2].sendto(cmd.pack(mav), ("127.0.0.1", local + 2))
        time.sleep(0.1)
        for s in socks:  # drop what came before the change
            s.setblocking(False)
            try:
                while s.recv(4096):
                    pass
            except BlockingIOError:
                pass
            s.settimeout(0.5)
        stamps: list[list[int]] = [[] for _ in socks]
        deadline = time.monotonic() + 5.0
        while min(len(x) for x in stamps) < 40 and time.monotonic() < deadline:
            for i, s in enumerate(socks):
                try:
                    data = s.recv(4096)
                except (TimeoutError, BlockingIOError):
                    continue
                for m in ml.MAVLink(None).parse_buffer(data) or []:
                    if m.get_type() == "LOCAL_POSITION_NED":
                        stamps[i].append(m.time_boot_ms)
        for i, st in enumerate(stamps):
            assert len(st) >= 40, f"UAV {i}: {len(st)} samples"
            diffs = {b - a for a, b in zip(st[1:], st[2:])}
            assert diffs == {20}, f"UAV {i}: intervals {sorted(diffs)} ms"
        assert len({st[-1] % 20 for st in stamps}) == 1, [st[-1] for st in stamps]  # one burst
    finally:
        host.stop()
        for s in socks:
            s.close()
