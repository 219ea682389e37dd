"""Ground-station rules, pure: snapshot building (alignment, stale USV, lost UAV), the mission
clock, touchdown detection. No sockets."""

from __future__ import annotations

import numpy as np
import pytest

from cduuf_mav.fleet_view import FleetView
from cduuf_mav.gcs.snapshot import (
    StaleRules,
    UavInput,
    braking_state,
    build_snapshot,
    lost_margin_m,
    mission_epoch_unix_s,
    sampling_margin_m,
)
from cduuf_mav.gcs.touchdown import TouchdownDetector, TouchdownRules
from cduuf_mav.usv_schema import UsvState, encode, usv_state_key
from cduuf_mav.vehicle_link.base import UavSample, hold_accel_enu

NOW = 1_800_000_000.0


def _sample(uid: int, t: float, pos, vel=(0.0, 0.0, 0.0)) -> UavSample:
    return UavSample(uid, t, 0.0, np.array(pos, dtype=float), np.array(vel, dtype=float))


def _view(stale_after_s: float = 0.5) -> FleetView:
    return FleetView(None, "t5rules", usv_ids=(1, 2), feature_names=("size_m", "energy_wh"),
                     stale_after_s=stale_after_s, clock=lambda: NOW)


def _usv(uid: int, stamp: float, t_s: float, pos, vel=(1.0, 0.0, 0.0), acc=None, energy=200.0) -> tuple[str, bytes]:
    st = UsvState(usv_id=uid, t_s=t_s, stamp_unix_s=stamp, position_enu_m=tuple(pos), velocity_enu_mps=tuple(vel),
                  features={"size_m": 1.0, "energy_wh": energy}, accel_enu_mps2=acc)
    return usv_state_key("t5rules", uid), encode(st)


def _build(inputs, fv, rules=StaleRules()):
    return build_snapshot(5.0, NOW, (1, 2), inputs, np.array([[0.3, 70.0], [0.3, 70.0]]), np.array([10.0, 10.0]),
                          fv.snapshot(NOW), rules)


def test_fresh_samples_are_propagated_to_the_tick_time():
    fv = _view()
    fv.ingest(*_usv(1, NOW - 0.1, 4.9, (0.0, 0.0, 0.0), vel=(2.0, 0.0, 0.0), acc=(0.0, 1.0, 0.0)))
    fv.ingest(*_usv(2, NOW - 0.05, 4.95, (10.0, 0.0, 0.0)))
    ins = [UavInput(_sample(1, NOW - 0.02, (0, 0, 20), (1, 0, 0)), True, np.array([0.0, 0.0, -5.0]), 10.0),
           UavInput(_sample(2, NOW - 0.0, (5, 5, 20)), True, np.zeros(3), 10.0)]
    snap, ages = _build(ins, fv)
    assert snap.uav_controlled.all() and snap.usv_available.all()
    np.testing.assert_allclose(ages, [0.02, 0.0], atol=1e-6)
    # UAV 1: q + v dt + a dt^2 / 2 with the commanded acceleration
    np.testing.assert_allclose(snap.uav_position_enu_m[0], [0.02, 0.0, 20.0 - 0.5 * 5.0 * 0.02**2], atol=1e-6)
    np.testing.assert_allclose(snap.uav_velocity_enu_mps[0], [1.0, 0.0, -0.1], atol=1e-6)
    # USV 1: published acceleration used, 0.1 s of propagation
    np.testing.assert_allclose(snap.usv_position_enu_m[0], [0.2, 0.005, 0.0], atol=1e-6)
    np.testing.assert_allclose(snap.usv_velocity_enu_mps[0], [2.0, 0.1, 0.0], atol=1e-6)
    np.testing.assert_allclose(snap.usv_accel_enu_mps2[1], [0.0, 0.0, 0.0])


def test_usv_available_while_its_error_bound_holds_then_out():
    """Defaults a_max = 1 m/s^2, bound 0.5 m: horizon sqrt(2 * 0.5 / 1) = 1.0 s. A sample 0.8 s
    old is stale (floor 0.5 s, one sample: no interval yet) but still used, propagated the whole
    0.8 s; one 1.25 s old leaves the candidate set, its row propagated to the horizon only."""
    fv = _view(stale_after_s=0.5)
    fv.ingest(*_usv(1, NOW - 0.8, 4.2, (0.0, 0.0, 0.0)))
    ins = [UavInput(_sample(k, NOW, (k, 0, 20)), True, np.zeros(3), 10.0) for k in (1, 2)]
    snap, _ = _build(ins, fv)
    f = fv.snapshot(NOW)
    assert f.stale.tolist() == [True, True] and f.horizon_s == 1.0
    assert f.age_s[0] == pytest.approx(0.8, abs=1e-6)  # (NOW - 0.8 is rounded to 2^-22 s)
    assert f.error_m[0] == pytest.approx(0.5 * 1.0 * f.age_s[0] ** 2, rel=1e-12)
    assert snap.usv_available.tolist() == [True, False]  # 1 within its bound, 2 never heard
    assert snap.usv_position_enu_m[0, 0] == pytest.approx(f.age_s[0], rel=1e-12)  # 1 m/s for the whole age
    assert np.isfinite(snap.usv_features).all()  # never-heard features are 0, not NaN
    fv2 = _view(stale_after_s=0.5)
    fv2.ingest(*_usv(1, NOW - 1.25, 3.75, (0.0, 0.0, 0.0)))
    snap, _ = _build(ins, fv2)
    assert snap.usv_available.tolist() == [False, False]  # e(1.25) = 0.78 m > 0.5 m
    # propagation stops at the horizon, so a silent USV's row does not run away
    assert snap.usv_position_enu_m[0, 0] == pytest.approx(1.0, abs=1e-9)


def test_lost_uav_is_an_obstacle_braking_to_a_stop():
    fv = _view()
    fv.ingest(*_usv(1, NOW, 5.0, (0.0, 0.0, 0.0)))
    fv.ingest(*_usv(2, NOW, 5.0, (9.0, 0.0, 0.0)))
    ins = [UavInput(_sample(1, NOW - 2.0, (0, 0, 20), (4.0, 0.0, 0.0)), True, np.array([9.0, 0, 0]), 10.0),
           UavInput(_sample(2, NOW, (5, 5, 20)), False, np.zeros(3), 10.0)]
    snap, _ = _build(ins, fv)
    assert snap.uav_controlled.tolist() == [False, False]  # stale sample; dead link
    # UAV 1 brakes at 10 m/s^2 from 4 m/s: stops after 0.4 s and 0.8 m, then holds
    np.testing.assert_allclose(snap.uav_position_enu_m[0], [0.8, 0.0, 20.0], atol=1e-9)
    np.testing.assert_allclose(snap.uav_velocity_enu_mps[0], 0.0, atol=1e-12)


def test_lost_uav_margin_grows_with_sample_age_up_to_the_cap():
    r = StaleRules(uav_lost_after_s=0.5, lost_margin_speed_mps=0.3, lost_margin_accel_mps2=2.0, lost_margin_cap_m=1.0)
    ages = np.linspace(0.0, 3.0, 61)
    m = np.array([lost_margin_m(a, r) for a in ages])
    np.testing.assert_allclose(m[ages <= 0.5], 0.3 * ages[ages <= 0.5] + ages[ages <= 0.5] ** 2)
    assert (np.diff(m) >= 0).all() and m[-1] == 1.0 and m.max() == 1.0
    assert lost_margin_m(0.6, r) == pytest.approx(0.3 * 0.6 + 0.36)
    assert lost_margin_m(float("inf"), r) == 1.0 and lost_margin_m(-1.0, r) == 0.0
    assert lost_margin_m(5.0, StaleRules(lost_margin_cap_m=0.0)) == 0.0
    # in the snapshot: only the lost UAVs get it (stale sample 0.6 s, dead link with a fresh one)
    fv = _view()
    ins = [UavInput(_sample(1, NOW - 0.6, (0, 0, 20)), True, np.zeros(3), 10.0),
           UavInput(_sample(2, NOW - 0.02, (5, 5, 20)), True, np.zeros(3), 10.0)]
    snap, _ = _build(ins, fv, r)
    np.testing.assert_allclose(snap.uav_margin_m, [0.3 * 0.6 + 0.36, 0.0], atol=1e-6)
    ins[1] = UavInput(_sample(2, NOW - 0.1, (5, 5, 20)), False, np.zeros(3), 10.0)
    snap, _ = _build(ins, fv, r)
    np.testing.assert_allclose(snap.uav_margin_m, [0.3 * 0.6 + 0.36, 0.3 * 0.1 + 0.01], atol=1e-6)
    ins = [UavInput(_sample(1, NOW, (1, 2, 3)), True, np.zeros(3), 10.0, in_offboard=False), ins[0]]
    snap, _ = _build(ins, fv, r)
    assert snap.uav_margin_m[0] == 0.0  # heard, not in offboard: measured state, no margin


def test_sampling_margin_on_every_uav_and_lost_margin_looked_ahead_one_tick():
    """With the tick period T: every UAV gets s * 0.5 sqrt(3) xi (T + a)^2 (a clipped to [0, T];
    a lost UAV uses T), and a lost UAV's margin is the one it will have at the next tick."""
    r = StaleRules(uav_lost_after_s=0.5, lost_margin_speed_mps=0.3, lost_margin_accel_mps2=2.0, lost_margin_cap_m=1.0)
    T, k = 0.04, 0.5 * np.sqrt(3.0) * 10.0
    fv = _view()
    ins = [UavInput(_sample(1, NOW - 0.6, (0, 0, 20)), True, np.zeros(3), 10.0),      # lost (0.6 s old)
           UavInput(_sample(2, NOW - 0.005, (5, 5, 20)), True, np.zeros(3), 10.0)]   # fresh, 5 ms old
    snap, _ = build_snapshot(5.0, NOW, (1, 2), ins, np.array([[0.3, 70.0], [0.3, 70.0]]), np.array([10.0, 10.0]),
                             fv.snapshot(NOW), r, T, 1.0)
    lost_next = 0.3 * (0.6 + T) + (0.6 + T) ** 2
    np.testing.assert_allclose(snap.uav_margin_m, [lost_next + k * (2 * T) ** 2, k * (T + 0.005) ** 2], atol=1e-6)
    assert 0.017 < snap.uav_margin_m[1] < 0.018  # 1.75 cm at 25 Hz
    np.testing.assert_allclose(sampling_margin_m(np.array([10.0, 5.0]), np.array([-1.0, 1.0]), T, 2.0),
                               [2 * k * T**2, 2 * 0.5 * k * (2 * T) ** 2])  # age clipped to [0, T]; scale 2
    # scale 0: no sampling margin; the look-ahead stays
    snap0, _ = build_snapshot(5.0, NOW, (1, 2), ins, np.array([[0.3, 70.0], [0.3, 70.0]]), np.array([10.0, 10.0]),
                              fv.snapshot(NOW), r, T, 0.0)
    np.testing.assert_allclose(snap0.uav_margin_m, [lost_next, 0.0], atol=1e-6)


def test_sampling_margin_covers_the_hold_time_of_a_stalled_loop():
    """With ``hold_s`` H (the keep-alive silence), the sampling margin is s * 0.5 sqrt(3) xi (H + a)^2
    and the lost margin is looked ahead H, not one period; H below T counts as T."""
    r = StaleRules(uav_lost_after_s=0.5, lost_margin_speed_mps=0.3, lost_margin_accel_mps2=2.0, lost_margin_cap_m=1.0)
    T, H, k = 0.04, 0.12, 0.5 * np.sqrt(3.0) * 10.0
    fv = _view()
    ins = [UavInput(_sample(1, NOW - 0.6, (0, 0, 20)), True, np.zeros(3), 10.0),      # lost (0.6 s old)
           UavInput(_sample(2, NOW - 0.005, (5, 5, 20)), True, np.zeros(3), 10.0)]   # fresh, 5 ms old
    feats, lim = np.array([[0.3, 70.0], [0.3, 70.0]]), np.array([10.0, 10.0])
    snap, _ = build_snapshot(5.0, NOW, (1, 2), ins, feats, lim, fv.snapshot(NOW), r, T, 1.0, hold_s=H)
    lost_next = 0.3 * (0.6 + H) + (0.6 + H) ** 2
    np.testing.assert_allclose(snap.uav_margin_m, [lost_next + k * (H + T) ** 2, k * (H + 0.005) ** 2], atol=1e-6)
    assert 0.135 < snap.uav_margin_m[1] < 0.136  # 13.5 cm per UAV at xi = 10 m/s^2
    short, _ = build_snapshot(5.0, NOW, (1, 2), ins, feats, lim, fv.snapshot(NOW), r, T, 1.0, hold_s=0.01)
    plain, _ = build_snapshot(5.0, NOW, (1, 2), ins, feats, lim, fv.snapshot(NOW), r, T, 1.0)
    np.testing.assert_allclose(short.uav_margin_m, plain.uav_margin_m)  # floor T: never less than one period


def test_uav_not_in_offboard_is_uncontrolled_at_its_measured_state():
    fv = _view()
    ins = [UavInput(_sample(1, NOW, (1, 2, 3)), True, np.array([5.0, 5, 5]), 10.0, in_offboard=False),
           UavInput(_sample(2, NOW, (5, 5, 20)), True, np.zeros(3), 10.0)]
    snap, _ = _build(ins, fv)
    assert snap.uav_controlled.tolist() == [False, True]
    np.testing.assert_allclose(snap.uav_position_enu_m[0], [1, 2, 3])


def test_braking_state_partial_and_zero_speed():
    p, v = braking_state(np.zeros(3), np.array([0.0, 3.0, 4.0]), 10.0, 0.1)
    np.testing.assert_allclose(v, [0.0, 2.4, 3.2])  # 5 m/s -> 4 m/s along the same direction
    np.testing.assert_allclose(np.linalg.norm(p), 5 * 0.1 - 0.5 * 10 * 0.01)
    p, v = braking_state(np.ones(3), np.zeros(3), 10.0, 1.0)
    np.testing.assert_allclose(p, 1.0)


def test_hold_setpoint_brakes_within_the_limit():
    np.testing.assert_allclose(hold_accel_enu(np.array([30.0, -0.5, 0.0]), 10.0), [-10.0, 0.5, 0.0])
    np.testing.assert_allclose(hold_accel_enu(None, 10.0), 0.0)


def test_mission_epoch_is_the_median_offset():
    assert mission_epoch_unix_s([100.0, 101.0, 150.0], [10.0, 11.0, 10.0]) == pytest.approx(90.0)
    assert mission_epoch_unix_s([], []) is None


def _td_snap(t, err, vel=0.0, controlled=True, available=True):
    from cduuf_mav.fleet import FleetSnapshot

    return FleetSnapshot(
        t_s=t, uav_ids=(1,), uav_position_enu_m=np.array([[err, 0.0, 0.0]]), uav_velocity_enu_mps=np.array([[1.0 + vel, 0, 0]]),
        uav_features=np.array([[0.3, 70.0]]), uav_accel_limit_mps2=np.array([10.0]), usv_ids=(1, 2),
        usv_position_enu_m=np.zeros((2, 3)), usv_velocity_enu_mps=np.array([[1.0, 0, 0], [1.0, 0, 0]]),
        usv_accel_enu_mps2=np.zeros((2, 3)), usv_features=np.ones((2, 2)),
        usv_available=np.array([available, True]), uav_controlled=np.array([controlled]))


def test_touchdown_needs_the_hold_time_and_latches():
    det = TouchdownDetector(TouchdownRules(error_m=0.2, speed_mps=0.5, hold_s=0.5))
    assert det.update(_td_snap(0.0, 0.1), (1,)) == []
    assert det.update(_td_snap(0.3, 0.1), (1,)) == []
    assert det.update(_td_snap(0.4, 0.5), (1,)) == []  # error too big: the clock restarts
    assert det.update(_td_snap(0.5, 0.1), (1,)) == []
    assert det.update(_td_snap(0.9, 0.1, vel=0.6), (1,)) == []  # relative speed too big
    assert det.update(_td_snap(1.0, 0.1), (1,)) == []
    assert det.update(_td_snap(1.2, 0.1), (2,)) == []  # reassigned: the clock restarts
    det.update(_td_snap(1.3, 0.1), (1,))
    tds = det.update(_td_snap(1.8, 0.1), (1,))
    assert [(t.uav_id, t.usv_id, t.t_s) for t in tds] == [(1, 1, 1.8)]
    assert det.update(_td_snap(2.0, 5.0), (None,)) == [] and det.all_down((1,))  # latched


def test_touchdown_not_on_an_unavailable_usv_or_when_uncontrolled():
    det = TouchdownDetector(TouchdownRules(hold_s=0.0))
    assert det.update(_td_snap(0.0, 0.0, available=False), (1,)) == []
    assert det.update(_td_snap(0.1, 0.0, controlled=False), (1,)) == []
    assert len(det.update(_td_snap(0.2, 0.0), (1,))) == 1


def test_phase_aligner_moves_the_schedule_towards_the_target_age():
    from cduuf_mav.gcs.schedule import PhaseAligner

    al = PhaseAligner(window=5, target_s=0.003, tolerance_s=0.0015)
    # samples 12 ms old at tick start: after a full window, shift 9 ms earlier
    assert [al.update(0.012, 0.04) for _ in range(4)] == [0.0] * 4
    assert al.update(0.012, 0.04) == pytest.approx(0.009)
    # within tolerance: no shift
    assert sum(al.update(0.0035, 0.04) for _ in range(5)) == 0.0
    # about to come (0.5 ms old): shift later (negative)
    assert sum(al.update(0.0005, 0.04) for _ in range(5)) == pytest.approx(-0.0025)
    # an age beyond a period means no telemetry at all: never chase it
    assert sum(al.update(0.5, 0.04) for _ in range(5)) == 0.0
    assert al.shifts == 2


def test_realtime_priority_is_best_effort_and_restored():
    """GcsSettings.realtime_priority: SCHED_FIFO for the loop thread when permitted, restored
    after; nothing (no error) when not asked for or not permitted."""
    import os

    from cduuf_mav.gcs.station import _enter_realtime, _leave_realtime

    assert _enter_realtime(0) is None
    before = os.sched_getscheduler(0)
    old = _enter_realtime(1)
    try:
        if old is not None:  # permitted here (root / CAP_SYS_NICE)
            assert os.sched_getscheduler(0) == os.SCHED_FIFO and old[0] == before
    finally:
        _leave_realtime(old)
    assert os.sched_getscheduler(0) == before


def test_telemetry_phase_wraps_on_the_arrival_interval():
    from cduuf_mav.gcs.schedule import telemetry_phase_s

    # 50 Hz telemetry (20 ms): 17 ms old at the scheduled time is the phase of one arriving 3 ms after it
    assert telemetry_phase_s(0.017, [0.02, 0.02, float("nan")], 0.04) == pytest.approx(-0.003)
    assert telemetry_phase_s(-0.003, [0.02], 0.04) == pytest.approx(-0.003)
    assert telemetry_phase_s(0.001, [0.02], 0.04) == pytest.approx(0.001)
    # nothing known, or telemetry slower than the ticks: unchanged
    assert telemetry_phase_s(0.017, [float("nan")], 0.04) == 0.017
    assert telemetry_phase_s(0.017, [0.05], 0.04) == 0.017


def test_propagate_commands_integrates_the_setpoints_in_force():
    """Piecewise-constant accelerations, each from when it reached the vehicle: the exact double
    integrator (a = 2 m/s^2 east for 0.1 s, then -1 north), the command in force at t0 being the
    newest one that took effect before it, ``before`` when none did."""
    from cduuf_mav.gcs.snapshot import propagate_commands

    cmds = [(9.0, np.array([5.0, 0, 0])), (10.05, np.array([2.0, 0, 0])), (10.15, np.array([0.0, -1.0, 0]))]
    p, v = propagate_commands(np.zeros(3), np.array([1.0, 0, 0]), 10.0, 10.25, cmds, before=np.zeros(3))
    # 10.00-10.05 at 5 (the 9.0 one), 10.05-10.15 at 2, 10.15-10.25 at -1 north
    v1 = 1.0 + 5 * 0.05
    p1 = 1.0 * 0.05 + 0.5 * 5 * 0.05**2
    v2 = v1 + 2 * 0.1
    p2 = p1 + v1 * 0.1 + 0.5 * 2 * 0.01
    np.testing.assert_allclose(p, [p2 + v2 * 0.1, -0.5 * 0.01, 0.0], atol=1e-12)
    np.testing.assert_allclose(v, [v2, -0.1, 0.0], atol=1e-12)
    p, v = propagate_commands(np.zeros(3), np.zeros(3), 10.0, 10.02, [], before=np.array([0.0, 0.0, 3.0]))
    np.testing.assert_allclose(p, [0, 0, 0.5 * 3 * 0.02**2]) and np.testing.assert_allclose(v, [0, 0, 0.06])


def test_the_snapshot_is_predicted_to_actuation_with_a_margin_over_age_plus_lead():
    """With a lead L every vehicle is predicted to now + L, a controlled UAV through the setpoints
    it was sent, and the sampling margin covers age + L (beyond the period, up to
    ``sampling_max_age_s``)."""
    fv = _view()
    fv.ingest(*_usv(1, NOW - 0.1, 4.9, (0.0, 0.0, 0.0), vel=(2.0, 0.0, 0.0)))
    cmds = [(NOW - 0.04, np.array([0.0, 0.0, -5.0])), (NOW + 0.03, np.array([4.0, 0.0, 0.0]))]
    ins = [UavInput(_sample(1, NOW - 0.1, (0, 0, 20), (1, 0, 0)), True, np.array([4.0, 0.0, 0.0]), 10.0, True, cmds),
           UavInput(_sample(2, NOW, (5, 5, 20)), True, np.zeros(3), 10.0)]
    lead = 0.05
    snap, ages = build_snapshot(5.0, NOW, (1, 2), ins, np.array([[0.3, 70.0], [0.3, 70.0]]), np.array([10.0, 10.0]),
                                fv.snapshot(NOW), StaleRules(), 0.04, 1.0, lead)
    np.testing.assert_allclose(ages, [0.1, 0.0], atol=1e-6)
    from cduuf_mav.gcs.snapshot import propagate_commands

    want_p, want_v = propagate_commands(np.array([0.0, 0, 20]), np.array([1.0, 0, 0]), NOW - 0.1, NOW + lead, cmds,
                                        np.array([4.0, 0.0, 0.0]))
    np.testing.assert_allclose(snap.uav_position_enu_m[0], want_p, atol=1e-9)
    np.testing.assert_allclose(snap.uav_velocity_enu_mps[0], want_v, atol=1e-9)
    np.testing.assert_allclose(snap.uav_position_enu_m[1], [5, 5, 20])  # at rest, no command: unchanged
    np.testing.assert_allclose(snap.usv_position_enu_m[0], [2.0 * (0.1 + lead), 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(snap.uav_margin_m, sampling_margin_m(10.0, np.array([0.12, 0.05]), 0.04, 1.0, 0.5), rtol=1e-5)
    # a = 0.15 s > T: not clipped to T, but to StaleRules.sampling_max_age_s = 0.12 s
    assert snap.uav_margin_m[0] == pytest.approx(0.5 * np.sqrt(3) * 10 * 0.16**2, rel=1e-5)
