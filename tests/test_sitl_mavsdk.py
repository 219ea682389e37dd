"""The real MAVSDK-Python client (4.x, ``mavsdk.asyncio``) flies the UAV emulator over loopback UDP.

It connects (udpin, the vehicle speaks first as PX4 does), waits for health_all_ok, reads
parameters, arms, starts offboard, streams acceleration setpoints and checks the telemetry
against the double integrator, stops offboard, lands and disarms.

Tolerance: MAVSDK gives no vehicle timestamps, so the test times the setpoint changes with its
own clock. After a (north, east, down) = (0.4, -0.6, -1.5) m/s^2 step held for T ~ 2 s and a
zero-acceleration coast, MAVSDK's velocity must equal a T within 0.1 m/s + 5 % per axis, and
its position 0.5 a T^2 + a T (t - t_end) within 0.3 m + 5 % (loopback and scheduling jitter of a
few tens of ms on a loaded machine, one 33 ms telemetry period).
"""

import asyncio
import math
import time

import pytest

from sitl.host import UavConfig, start_uavs
from sitl.mavlink_node import UID_PREFIX

pytestmark = [pytest.mark.integration, pytest.mark.interop]

BASE = 20100  # this file's ports: 20100-20199


async def until(fn, pred, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = await fn()
        if pred(last):
            return last
        await asyncio.sleep(0.1)
    raise AssertionError(f"{what}: not reached within {timeout_s} s (last value {last!r})")


async def identification(info):
    """MAVSDK's identification, or None while AUTOPILOT_VERSION has not arrived yet."""
    from mavsdk.asyncio.plugins.info import InfoError

    try:
        return await info.get_identification()
    except InfoError:
        return None


async def fly_with_mavsdk(host, port: int) -> None:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.info import InfoAsync
    from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    node = host.nodes[0]
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mav:
        await mav.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await asyncio.wait_for(mav.first_autopilot(timeout_s=10.0), 15.0)
        assert system is not None, "MAVSDK did not discover the emulated autopilot"
        tel, act, off, par = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system), ParamAsync(system)
        await until(tel.health_all_ok, bool, 10.0, "health_all_ok")
        # parameters over MAVSDK's param plugin (PX4 bytewise int encoding included)
        assert await par.get_param_float("LF_SIZE_M") == pytest.approx(0.55)
        assert await par.get_param_float("LF_ENERGY_WH") == pytest.approx(100.0)
        assert await par.get_param_float("MPC_ACC_HOR_MAX") == pytest.approx(6.0)
        assert await par.get_param_int("CAL_ACC0_ID") == 1310988
        await par.set_param_float("MPC_LAND_SPEED", 3.0)
        await par.set_param_float("COM_DISARM_LAND", -1.0)
        info = InfoAsync(system)
        ident = await until(lambda: identification(info), lambda i: i is not None, 5.0, "identification")
        assert str(UID_PREFIX | 1) in str(ident) or hex(UID_PREFIX | 1)[2:] in str(ident).lower()
        bat = await tel.battery()
        assert 99.0 <= bat.remaining_percent <= 100.0 or 0.99 <= bat.remaining_percent <= 1.0
        # arm, then offboard (MAVSDK needs a setpoint before start())
        await act.arm()
        await until(tel.armed, bool, 3.0, "armed")
        await off.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0))
        await off.start()
        await until(tel.flight_mode, lambda m: int(m) == 7, 3.0, "flight_mode OFFBOARD")
        p0 = (await tel.position_velocity_ned()).position
        a = (0.4, -0.6, -1.5)
        t_a = time.monotonic()
        await off.set_acceleration_ned(AccelerationNed(*a))
        await asyncio.sleep(2.0)
        await off.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0))
        t_b = time.monotonic()
        assert int(await tel.landed_state()) in (2, 3)  # IN_AIR (or TAKING_OFF)
        await asyncio.sleep(1.0)
        pv = await tel.position_velocity_ned()
        t_c = time.monotonic()
        T = t_b - t_a
        vel = (pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s)
        pos = (pv.position.north_m - p0.north_m, pv.position.east_m - p0.east_m, pv.position.down_m - p0.down_m)
        for k in range(3):
            assert vel[k] == pytest.approx(a[k] * T, abs=0.1 + 0.05 * abs(a[k] * T)), ("velocity", k, T)
            exp = 0.5 * a[k] * T * T + a[k] * T * (t_c - t_b)
            assert pos[k] == pytest.approx(exp, abs=0.3 + 0.05 * abs(exp)), ("position", k, T)
        gp = await tel.position()
        assert gp.relative_altitude_m == pytest.approx(-pv.position.down_m, abs=0.5)
        assert node.rejects == 0 and node.counters["setpoints"] > 40
        # brake to a stop, leave offboard (MAVSDK switches to Hold), land, disarm
        await off.set_acceleration_ned(AccelerationNed(*(-x for x in a)))
        await asyncio.sleep(T)
        await off.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0))
        await off.stop()
        await until(tel.flight_mode, lambda m: int(m) == 3, 3.0, "flight_mode HOLD")
        await act.land()
        await until(tel.landed_state, lambda s: int(s) == 1, 20.0, "landed_state ON_GROUND")
        await act.disarm()
        await until(tel.armed, lambda x: not x, 3.0, "disarmed")
    v = node.vehicle
    assert v.pos[2] == 0.0 and all(math.isfinite(x) for x in v.pos + v.vel)


def test_mavsdk_flies_offboard_acceleration():
    cfg = UavConfig(instance=0, api_remote_base=BASE + 40, api_local_base=BASE + 80, gcs_port=0,
                    position_enu_m=(3.0, 4.0, 0.0), features={"size_m": 0.55, "energy_wh": 100.0},
                    accel_limit_mps2=6.0)
    host = start_uavs([cfg])
    try:
        asyncio.run(asyncio.wait_for(fly_with_mavsdk(host, BASE + 40), 90.0))
    finally:
        host.stop()


async def three_vehicles(host, base_port: int) -> None:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.info import InfoAsync
    from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mav:
        for i in range(3):
            await mav.add_any_connection(f"udpin://127.0.0.1:{base_port + i}")
        systems = await until(mav.get_systems, lambda s: len(s) == 3, 15.0, "three systems discovered")
        by_id = {await s.get_system_id(): s for s in systems}
        assert set(by_id) == {1, 2, 3}
        uids = set()
        plugins = {}  # keep every plugin alive: a collected OffboardAsync stops re-sending setpoints
        for sid, system in sorted(by_id.items()):
            info = InfoAsync(system)
            ident = await until(lambda: identification(info), lambda i: i is not None, 5.0, "identification")
            uids.add(str(ident))
            tel, off = TelemetryAsync(system), OffboardAsync(system)
            plugins[sid] = (tel, off, info)
            await until(tel.health_all_ok, bool, 10.0, f"health of {sid}")
            await until(tel.armed, bool, 3.0, f"armed {sid}")  # started in the air: armed, holding
            await ActionAsync(system).arm()  # already armed: accepted
            await off.set_acceleration_ned(AccelerationNed(0.0, 0.0, -0.2 * sid))
            await off.start()
        assert len(uids) == 3  # a distinct UID per vehicle (MAVSDK #353 was about identical ones)
        await asyncio.sleep(1.5)
        for sid, (tel, off, _) in plugins.items():
            node = host.node(sid)
            assert int(await tel.flight_mode()) == 7
            assert node.vehicle.acc[2] == pytest.approx(0.2 * sid)  # each got its own setpoint (ENU up)
            assert node.rejects == 0
            await off.stop()


def test_mavsdk_three_vehicles_one_client():
    cfgs = [UavConfig(instance=i, api_remote_base=BASE + 50, api_local_base=BASE + 90, gcs_port=0,
                      position_enu_m=(5.0 * i, 0.0, 15.0)) for i in range(3)]
    host = start_uavs(cfgs)
    try:
        asyncio.run(asyncio.wait_for(three_vehicles(host, BASE + 50), 60.0))
    finally:
        host.stop()
