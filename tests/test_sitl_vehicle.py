"""sitl.vehicle: the double integrator, saturation, the mode machine and setpoint validation
(pure, no sockets, simulated time)."""

import math

import pytest

from cduuf_mav.mavlink_wire.px4_modes import FlightMode, decode_custom_mode, mode_from_do_set_mode
from sitl.params import ParamError, ParamStore
from sitl.vehicle import (
    ACCEPTED,
    DENIED,
    LANDED_IN_AIR,
    LANDED_ON_GROUND,
    TEMPORARILY_REJECTED,
    Disturbance,
    Setpoint,
    SetpointError,
    Vehicle,
    setpoint_from_ned,
)

DT = 0.01


def make(pos=(0.0, 0.0, 10.0), vel=(0.0, 0.0, 0.0), acc_max=10.0, **params):
    ps = ParamStore(1, {"size_m": 0.3, "energy_wh": 70.0}, {"CDUUF_ACC_MAX": acc_max, **params})
    return Vehicle(ps, list(pos), list(vel))


def run(v, t0, seconds, sp=None):
    t = t0
    for _ in range(int(round(seconds / DT))):
        t += DT
        if sp is not None:
            v.on_setpoint(sp, t)
        v.step(DT, t)
    return t


def test_offboard_acceleration_is_exact_double_integrator():
    v = make(pos=(1.0, 2.0, 20.0), vel=(0.5, 0.0, 0.0))
    sp = Setpoint(acc=(1.0, -2.0, 0.5))
    v.on_setpoint(sp, 0.0)
    assert v.set_mode(FlightMode.OFFBOARD, 0.0) == ACCEPTED
    run(v, 0.0, 2.0, sp)
    t = 2.0
    exp_p = [1.0 + 0.5 * t + 0.5 * t * t, 2.0 - t * t, 20.0 + 0.25 * t * t]
    exp_v = [0.5 + t, -2.0 * t, 0.5 * t]
    assert v.pos == pytest.approx(exp_p, abs=1e-9)
    assert v.vel == pytest.approx(exp_v, abs=1e-9)


def test_acceleration_saturated_per_axis():
    v = make(acc_max=3.0)
    sp = Setpoint(acc=(100.0, -5.0, 1.0))
    v.on_setpoint(sp, 0.0)
    v.set_mode(FlightMode.OFFBOARD, 0.0)
    run(v, 0.0, 1.0, sp)
    assert v.acc == [3.0, -3.0, 1.0]
    assert v.vel == pytest.approx([3.0, -3.0, 1.0], abs=1e-9)


def test_offboard_needs_a_recent_setpoint():
    v = make()
    assert v.set_mode(FlightMode.OFFBOARD, 0.0) == TEMPORARILY_REJECTED
    v.on_setpoint(Setpoint(acc=(0.0, 0.0, 0.0)), 0.0)
    assert v.set_mode(FlightMode.OFFBOARD, 2.0) == TEMPORARILY_REJECTED  # stale
    assert v.set_mode(FlightMode.OFFBOARD, 0.1) == ACCEPTED
    assert v.mode is FlightMode.OFFBOARD


def test_offboard_loss_holds_then_lands():
    v = make(COM_OF_LOSS_T=0.5, CDUUF_FS_HOLD_T=1.0, MPC_LAND_SPEED=3.0)
    sp = Setpoint(acc=(1.0, 0.0, 0.0))
    v.on_setpoint(sp, 0.0)
    v.set_mode(FlightMode.OFFBOARD, 0.0)
    t = run(v, 0.0, 1.0, sp)  # streaming: stays in offboard
    assert v.mode is FlightMode.OFFBOARD
    t = run(v, t, 0.45)
    assert v.mode is FlightMode.OFFBOARD and not v.failsafe
    t = run(v, t, 0.1)
    assert v.mode is FlightMode.HOLD and v.failsafe
    assert any("Failsafe" in text for _, text in v.events)
    t = run(v, t, 1.1)
    assert v.mode is FlightMode.LAND
    run(v, t, 10.0)
    assert v.landed_state == LANDED_ON_GROUND and v.pos[2] == 0.0
    assert not v.armed  # COM_DISARM_LAND
    assert math.isfinite(sum(v.pos + v.vel))


def test_offboard_loss_with_land_action_lands_at_once():
    v = make(COM_OF_LOSS_T=0.3, COM_OBL_RC_ACT=4.0)
    sp = Setpoint(acc=(0.0, 0.0, 0.0))
    v.on_setpoint(sp, 0.0)
    v.set_mode(FlightMode.OFFBOARD, 0.0)
    run(v, 0.0, 0.5)
    assert v.mode is FlightMode.LAND and v.failsafe


def test_return_to_launch_flies_home_then_lands():
    v = make(pos=(0.0, 0.0, 0.0), MPC_LAND_SPEED=3.0)
    v.arm(True, False, 0.0)
    assert v.return_to_launch(0.0) == DENIED  # on the ground
    sp = Setpoint(pos=(8.0, -6.0, 5.0))
    v.on_setpoint(sp, 0.0)
    v.set_mode(FlightMode.OFFBOARD, 0.0)
    t = run(v, 0.0, 10.0, sp)
    assert v.set_mode(FlightMode.RTL, t) == ACCEPTED
    t = run(v, t, 15.0)
    assert v.landed_state == LANDED_ON_GROUND and abs(v.pos[0]) < 0.6 and abs(v.pos[1]) < 0.6


def test_hold_brakes_and_keeps_position():
    v = make(pos=(0.0, 0.0, 10.0), vel=(3.0, 0.0, 0.0))
    run(v, 0.0, 15.0)
    assert v.mode is FlightMode.HOLD
    assert abs(v.vel[0]) < 0.05 and abs(v.pos[2] - 10.0) < 0.05


def test_takeoff_land_and_disarm_on_ground():
    v = make(pos=(0.0, 0.0, 0.0), MIS_TAKEOFF_ALT=3.0, MPC_LAND_SPEED=2.0, COM_DISARM_LAND=-1.0)
    assert not v.armed and v.landed_state == LANDED_ON_GROUND
    assert v.takeoff(math.nan, 0.0) == DENIED
    assert v.arm(True, False, 0.0) == ACCEPTED
    assert v.arm(True, False, 0.0) == ACCEPTED  # idempotent
    assert v.takeoff(math.nan, 0.0) == ACCEPTED
    t = run(v, 0.0, 6.0)
    assert v.mode is FlightMode.HOLD and v.landed_state == LANDED_IN_AIR
    assert v.pos[2] == pytest.approx(3.0, abs=0.15)
    assert v.arm(False, False, t) == DENIED  # PX4 denies disarm in the air
    v.land(t)
    t = run(v, t, 4.0)
    assert v.landed_state == LANDED_ON_GROUND and v.armed  # auto-disarm off
    assert v.arm(False, False, t) == ACCEPTED and not v.armed


def test_no_clamping_above_surface_but_touchdown_at_zero():
    v = make(pos=(0.0, 0.0, 1.0))
    sp = Setpoint(acc=(0.0, 0.0, -2.0))
    v.on_setpoint(sp, 0.0)
    v.set_mode(FlightMode.OFFBOARD, 0.0)
    run(v, 0.0, 0.5, sp)
    assert v.pos[2] == pytest.approx(1.0 - 0.25, abs=1e-9)  # free descent above the surface
    run(v, 0.5, 1.0, sp)
    assert v.pos[2] == 0.0 and v.vel[2] == 0.0 and v.landed_state == LANDED_ON_GROUND
    assert v.armed and v.mode is FlightMode.OFFBOARD  # the ground station decides what a deck landing is


def test_position_and_velocity_setpoints_are_tracked():
    v = make(pos=(0.0, 0.0, 10.0))
    sp = Setpoint(pos=(5.0, -3.0, 12.0))
    v.on_setpoint(sp, 0.0)
    v.set_mode(FlightMode.OFFBOARD, 0.0)
    run(v, 0.0, 12.0, sp)
    assert v.pos == pytest.approx([5.0, -3.0, 12.0], abs=0.05)
    sp = Setpoint(vel=(1.0, 0.0, 0.0))
    run(v, 12.0, 5.0, sp)
    assert v.vel[0] == pytest.approx(1.0, abs=0.02)


@pytest.mark.parametrize(
    "mask,pos,vel,acc",
    [
        (3135, (0, 0, 0), (0, 0, 0), (math.nan, 0.0, 0.0)),
        (3135, (0, 0, 0), (0, 0, 0), (math.inf, 0.0, 0.0)),
        (3135, (0, 0, 0), (0, 0, 0), (1e9, 0.0, 0.0)),
        (2552, (1e12, 0.0, 0.0), (0, 0, 0), (0, 0, 0)),
        (0b111111111, (0, 0, 0), (0, 0, 0), (0, 0, 0)),  # nothing used
        (3135 | 512, (0, 0, 0), (0, 0, 0), (1.0, 0.0, 0.0)),  # force
        (0b110111000 | 3072, (0, 0, 0), (0, 0, 0), (1.0, 0.0, 0.0)),  # half-masked acc group
    ],
)
def test_bad_setpoints_rejected(mask, pos, vel, acc):
    with pytest.raises(SetpointError):
        setpoint_from_ned(mask, pos, vel, acc, math.nan)


def test_setpoint_ned_to_enu_and_masks():
    sp = setpoint_from_ned(3135, (math.nan,) * 3, (math.nan,) * 3, (1.0, 2.0, -3.0), math.nan)
    assert sp.pos is None and sp.vel is None and sp.acc == (2.0, 1.0, 3.0) and sp.yaw_enu_rad is None
    sp = setpoint_from_ned(2552, (1.0, 2.0, -3.0), (0, 0, 0), (0, 0, 0), 0.0)
    assert sp.pos == (2.0, 1.0, 3.0) and sp.acc is None and sp.yaw_enu_rad == pytest.approx(math.pi / 2)


def test_disturbance_is_seeded_and_off_by_default():
    def fly(dist):
        ps = ParamStore(1, {"energy_wh": 70.0})
        v = Vehicle(ps, [0.0, 0.0, 10.0], [0.0, 0.0, 0.0], dist)
        sp = Setpoint(acc=(0.0, 0.0, 0.0))
        v.on_setpoint(sp, 0.0)
        v.set_mode(FlightMode.OFFBOARD, 0.0)
        run(v, 0.0, 2.0, sp)
        return list(v.pos)

    assert fly(Disturbance()) == [0.0, 0.0, 10.0]
    a = fly(Disturbance(gust_sigma_mps2=1.0, seed=3))
    assert a == fly(Disturbance(gust_sigma_mps2=1.0, seed=3)) and a != fly(Disturbance(gust_sigma_mps2=1.0, seed=4))
    assert fly(Disturbance(wind_acc_mps2=(0.5, 0.0, 0.0)))[0] == pytest.approx(1.0, abs=1e-9)


def test_battery_drains_more_with_effort():
    idle, busy = make(), make()
    sp0, sp1 = Setpoint(acc=(0.0, 0.0, 0.0)), Setpoint(acc=(8.0, 8.0, 0.0))
    for v, sp in ((idle, sp0), (busy, sp1)):
        v.on_setpoint(sp, 0.0)
        v.set_mode(FlightMode.OFFBOARD, 0.0)
        run(v, 0.0, 5.0, sp)
    assert busy.battery.remaining_wh < idle.battery.remaining_wh < 70.0


def test_params_contract_and_validation():
    ps = ParamStore(3, {"size_m": 0.55, "energy_wh": 100.0}, {"CDUUF_ACC_MAX": 7.0})
    for name in ("LF_SIZE_M", "LF_ENERGY_WH", "CDUUF_ACC_MAX", "MPC_ACC_HOR_MAX", "COM_OF_LOSS_T",
                 "CAL_ACC0_ID", "CAL_GYRO0_ID", "CAL_MAG0_ID", "SYS_HITL", "MIS_TAKEOFF_ALT"):
        assert name in ps
    assert ps.get("MPC_ACC_HOR_MAX") == 7.0 and ps.get("COM_OF_LOSS_T") == 1.0 and ps.get("MAV_SYS_ID") == 3
    assert set(ps.set("MPC_ACC_HOR_MAX", 4.0)) >= {"CDUUF_ACC_MAX", "MPC_ACC_HOR_MAX"}
    assert ps.get("CDUUF_ACC_MAX") == 4.0
    for bad in (math.nan, math.inf, -1.0, 0.0):
        with pytest.raises(ParamError):
            ps.set("CDUUF_ACC_MAX", bad)
    with pytest.raises(ParamError):
        ps.set("NO_SUCH_PARAM", 1.0)
    with pytest.raises(ParamError):
        ParamStore(1, {"a_very_long_feature_name": 1.0})
    with pytest.raises(ParamError, match="unknown parameter"):
        ParamStore(1, {}, {"COM_OF_LOS_T": 0.5})  # a typo is not a new parameter
    n = len(ps)
    ps.set("MY_NEW", 2.0, create=True)
    assert len(ps) == n + 1 and ps.entry("MY_NEW") == (2.0, 9, n) and ps.name_at(n) == "MY_NEW"


def test_px4_custom_modes():
    assert FlightMode.OFFBOARD.custom_mode == 6 << 16
    assert decode_custom_mode(FlightMode.HOLD.custom_mode) == (4, 3)
    assert decode_custom_mode(FlightMode.LAND.custom_mode) == (4, 6)
    assert mode_from_do_set_mode(129, 6, math.nan) is FlightMode.OFFBOARD
    assert mode_from_do_set_mode(129, 4, 3) is FlightMode.HOLD
    assert mode_from_do_set_mode(0, 6, 0) is None
    assert mode_from_do_set_mode(math.nan, 6, 0) is None


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_any_float = st.floats(allow_nan=True, allow_infinity=True, width=32)
_action = st.one_of(
    st.tuples(st.just("sp"), st.integers(0, 4095), st.tuples(_any_float, _any_float, _any_float),
              st.tuples(_any_float, _any_float, _any_float), st.tuples(_any_float, _any_float, _any_float), _any_float),
    st.tuples(st.just("mode"), st.sampled_from(list(FlightMode))),
    st.tuples(st.just("arm"), st.booleans(), st.booleans()),
    st.tuples(st.just("takeoff"), _any_float),
    st.tuples(st.just("step"), st.integers(1, 50)),
)


@settings(max_examples=150, deadline=None)
@given(st.lists(_action, min_size=1, max_size=40))
def test_no_input_sequence_makes_the_state_non_finite_or_exceeds_xi(actions):
    v = make(pos=(0.0, 0.0, 5.0), acc_max=4.0)
    t = 0.0
    for act in actions:
        kind = act[0]
        if kind == "sp":
            try:
                v.on_setpoint(setpoint_from_ned(act[1], act[2], act[3], act[4], act[5]), t)
            except SetpointError:
                pass
        elif kind == "mode":
            v.set_mode(act[1], t)
        elif kind == "arm":
            v.arm(act[1], act[2], t)
        elif kind == "takeoff":
            v.takeoff(act[1], t)
        else:
            for _ in range(act[1]):
                t += DT
                v.step(DT, t)
                if v.armed:  # (a force-disarmed vehicle falls at g, which is not a command)
                    assert all(abs(a) <= 4.0 for a in v.acc)
        assert all(math.isfinite(x) for x in v.pos + v.vel + v.acc)
        assert v.pos[2] >= 0.0 and math.isfinite(v.battery.remaining_wh)
