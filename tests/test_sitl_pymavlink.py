"""Plain pymavlink flies the UAV emulator over loopback UDP: params, arm, offboard acceleration
matching the double integrator, commands (idempotent duplicates, REQUEST_MESSAGE,
SET_MESSAGE_INTERVAL, PING), the offboard-loss failsafe, land and disarm.

Tolerance of the motion check: between two LOCAL_POSITION_NED samples (vehicle timestamps
t1 < t2, both after the step in acceleration took effect) the telemetry must satisfy
v2 - v1 = a (t2 - t1) within 0.05 m/s and p2 = p1 + v1 dt + a dt^2 / 2 within 0.1 m per axis
(the physics runs at 100 Hz, so a sample may lag its timestamp by up to one 10 ms step).
"""

import math
import statistics

import pytest

from cduuf_mav.mavlink_wire.px4_modes import FlightMode
from sitl.host import UavConfig, start_uavs
from sitl.mavlink_node import UID_PREFIX
from sitl_client import Client, check_double_integrator

pytestmark = [pytest.mark.integration, pytest.mark.interop]

BASE = 20200  # this file's ports: 20200-20299


@pytest.fixture
def ground_vehicle():
    cfg = UavConfig(instance=0, api_remote_base=BASE + 40, api_local_base=BASE + 80, gcs_port=0,
                    position_enu_m=(0.0, 0.0, 0.0), params={"COM_DISARM_LAND": -1.0})
    host = start_uavs([cfg])
    client = Client(BASE + 40, sysid=1)
    try:
        client.expect("HEARTBEAT", 5.0)
        yield host, client
    finally:
        client.close()
        host.stop()


def test_pymavlink_flies_offboard_acceleration(ground_vehicle):
    host, c = ground_vehicle
    node = host.nodes[0]
    # parameters: landing features, limits, what MAVSDK expects
    assert c.param("LF_SIZE_M") == pytest.approx(0.3)
    assert c.param("LF_ENERGY_WH") == pytest.approx(70.0)
    assert c.param("CDUUF_ACC_MAX") == pytest.approx(10.0)
    assert c.set_param("MPC_LAND_SPEED", 3.0) == pytest.approx(3.0)
    assert c.set_param("CDUUF_ACC_MAX", math.nan) == pytest.approx(10.0)  # rejected: old value echoed
    # autopilot version with this vehicle's UID
    assert c.command(512, 148) == 0
    av = c.expect("AUTOPILOT_VERSION", 2.0)
    assert av.uid == UID_PREFIX | 1 and av.capabilities & 8192  # MAVLink 2
    # arm (twice: a duplicate gets the same answer) and wait for the heartbeat
    assert c.command(400, 1) == 0
    assert c.command(400, 1) == 0
    c.expect("HEARTBEAT", 3.0, lambda m: m.base_mode & 128, "armed")
    # offboard is refused without a setpoint stream, accepted with one
    assert c.command(176, 129, 6) == 1  # TEMPORARILY_REJECTED
    c.setpoint = (0.0, 0.0, 0.0)
    c.pump(0.3)
    assert c.command(176, 129, 6) == 0
    c.heartbeat_mode(FlightMode.OFFBOARD.custom_mode)
    # climb: NED acceleration (north 0.5, east -1.0, up 2.0)
    a_ned = (0.5, -1.0, -2.0)
    c.setpoint = a_ned
    first = c.expect("LOCAL_POSITION_NED", 2.0)
    t_from = first.time_boot_ms + 200  # the step has surely taken effect
    samples = c.pump(2.5)
    assert check_double_integrator(samples, a_ned, t_from) >= 20
    lp = [m for m in samples if m.get_type() == "LOCAL_POSITION_NED"][-1]
    assert lp.z < -3.0  # it climbed
    # telemetry and the emulator's own state agree; GLOBAL_POSITION_INT and EXTENDED_SYS_STATE follow
    gp = [m for m in samples if m.get_type() == "GLOBAL_POSITION_INT"][-1]
    assert gp.relative_alt / 1000.0 == pytest.approx(-lp.z, abs=1.0)
    assert [m for m in samples if m.get_type() == "EXTENDED_SYS_STATE"][-1].landed_state == 2  # in air
    assert node.rejects == node.counters["bad_param"] == 1 and node.counters["setpoints"] > 40
    # brake and hold, then land and disarm
    c.setpoint = (-0.5 * 2.5, 1.0 * 2.5, 2.0 * 2.5)
    c.pump(0.3)
    c.setpoint = None
    assert c.command(176, 129, 4, 3) == 0
    c.heartbeat_mode(FlightMode.HOLD.custom_mode)
    assert c.command(400, 0) == 2  # DENIED: not landed
    assert c.command(21) == 0
    c.heartbeat_mode(FlightMode.LAND.custom_mode)
    c.expect("EXTENDED_SYS_STATE", 15.0, lambda m: m.landed_state == 1, "on ground")
    assert c.command(400, 0) == 0
    c.expect("HEARTBEAT", 3.0, lambda m: not m.base_mode & 128, "disarmed")
    assert all(math.isfinite(x) for x in node.vehicle.pos + node.vehicle.vel)


def test_message_interval_ping_and_unknown_command(ground_vehicle):
    host, c = ground_vehicle
    assert c.command(511, 32, 100_000) == 0  # LOCAL_POSITION_NED at 10 Hz
    c.pump(0.3)
    got = [m.time_boot_ms for m in c.pump(2.0) if m.get_type() == "LOCAL_POSITION_NED"]
    gaps = [b - a for a, b in zip(got, got[1:])]
    assert 80 <= statistics.median(gaps) <= 150, gaps
    assert c.command(511, 32, -1) == 0  # off
    c.pump(0.3)
    assert not [m for m in c.pump(1.0) if m.get_type() == "LOCAL_POSITION_NED"]
    assert c.command(511, 32, 0) == 0  # back to the default
    c.expect("LOCAL_POSITION_NED", 2.0)
    assert c.command(512, 242) == 0
    c.expect("HOME_POSITION", 2.0)
    assert c.command(31337) == 3  # UNSUPPORTED
    # mission sync as QGC / MAVProxy do it on connect: an empty list, a refused upload
    for mission_type in (0, 1, 2):
        c.conn.mav.mission_request_list_send(1, 1, mission_type)
        assert c.expect("MISSION_COUNT", 2.0, lambda m: m.mission_type == mission_type).count == 0
    c.conn.mav.mission_count_send(1, 1, 3, 0)
    assert c.expect("MISSION_ACK", 2.0).type == 3  # MAV_MISSION_UNSUPPORTED
    gps = c.expect("GPS_RAW_INT", 3.0)
    assert gps.fix_type == 3 and gps.satellites_visible == 12
    c.conn.mav.ping_send(123456, 7, 0, 0)
    pong = c.expect("PING", 2.0, lambda m: m.seq == 7)
    assert pong.time_usec == 123456 and pong.target_system == 245


def test_offboard_loss_failsafe_hold_then_land():
    cfg = UavConfig(instance=1, api_remote_base=BASE + 40, api_local_base=BASE + 80, gcs_port=0,
                    position_enu_m=(0.0, 0.0, 6.0),
                    params={"COM_OF_LOSS_T": 0.5, "CDUUF_FS_HOLD_T": 1.0, "MPC_LAND_SPEED": 4.0})
    host = start_uavs([cfg])
    c = Client(BASE + 41, sysid=2)
    try:
        hb = c.expect("HEARTBEAT", 5.0)
        assert hb.base_mode & 128 and hb.custom_mode == FlightMode.HOLD.custom_mode  # starts armed, holding
        c.setpoint = (0.0, 0.0, 0.0)
        c.pump(0.3)
        assert c.command(176, 129, 6) == 0
        c.heartbeat_mode(FlightMode.OFFBOARD.custom_mode)
        c.pump(1.0)
        c.setpoint = None  # the stream stops
        hb = c.heartbeat_mode(FlightMode.HOLD.custom_mode, 3.0)
        assert hb.system_status == 5  # MAV_STATE_CRITICAL while in failsafe
        text = c.expect("STATUSTEXT", 2.0, lambda m: "Failsafe" in m.text)
        assert "offboard" in text.text.lower()
        c.heartbeat_mode(FlightMode.LAND.custom_mode, 4.0)
        c.expect("EXTENDED_SYS_STATE", 10.0, lambda m: m.landed_state == 1, "on ground")
        v = host.nodes[0].vehicle
        assert v.pos[2] == 0.0 and abs(v.pos[0]) < 0.1 and abs(v.pos[1]) < 0.1
    finally:
        c.close()
        host.stop()


def test_takeoff_land_command_int_and_extra_gcs_peer(ground_vehicle):
    host, c = ground_vehicle
    assert c.set_param("MIS_TAKEOFF_ALT", 2.0) == pytest.approx(2.0)
    assert c.set_param("MPC_TKO_SPEED", 3.0) == pytest.approx(3.0)
    assert c.command(22) == 2  # DENIED: disarmed
    assert c.command(400, 1) == 0
    assert c.command(22) == 0
    assert c.command(22) == 0  # MAVSDK-style retry: acknowledged, not re-run
    c.heartbeat_mode(FlightMode.TAKEOFF.custom_mode)
    c.heartbeat_mode(FlightMode.HOLD.custom_mode, 6.0)
    lp = c.expect("LOCAL_POSITION_NED", 1.0)
    assert lp.z == pytest.approx(-2.0, abs=0.2)
    # a second GCS (another address) announces itself with a heartbeat and gets telemetry too
    other = Client(BASE + 60, sysid=1)
    try:
        other.conn.mav.srcSystem = 246
        hb = other.conn.mav.heartbeat_encode(6, 8, 0, 0, 4).pack(other.conn.mav)  # MAV_TYPE_GCS
        other.conn.port.sendto(hb, ("127.0.0.1", BASE + 80))  # udpin sends only to peers it heard
        other.expect("LOCAL_POSITION_NED", 3.0)
    finally:
        other.close()
    # land through COMMAND_INT
    c.conn.mav.command_int_send(1, 1, 0, 21, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    c.expect("COMMAND_ACK", 2.0, lambda m: m.command == 21 and m.result == 0)
    c.heartbeat_mode(FlightMode.LAND.custom_mode)
    c.expect("EXTENDED_SYS_STATE", 10.0, lambda m: m.landed_state == 1, "on ground")
