"""The ground station's mission bookkeeping (cduuf_mav/gcs/mission.py) on made-up ticks: fallback
counts, lost UAVs and stale USVs, the margins row, touchdowns, the re-take of a UAV out of
offboard, when the mission ends (linger, gone for good, time limit), the outcome. No sockets."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from cduuf_mav.fleet import FleetSnapshot, TickDiagnostics, TickResult
from cduuf_mav.gcs.fleet_io import TickInput
from cduuf_mav.gcs.mission import Mission, min_pair_distance
from cduuf_mav.gcs.settings import GcsSettings
from cduuf_mav.gcs.snapshot import StaleRules, lost_margin_m
from cduuf_mav.gcs.touchdown import TouchdownRules

PERIOD = 0.04


class FakeLink:
    def __init__(self, uav_id: int) -> None:
        self.uav_id = uav_id
        self.alive, self.armed, self.offboard = True, True, True
        self.offboard_requests = 0

    def link_alive(self) -> bool:
        return self.alive

    def status(self):
        return SimpleNamespace(armed=self.armed, offboard=self.offboard)

    def request_offboard(self) -> bool:
        self.offboard_requests += 1
        return True


def _tick(t: float, q: np.ndarray, controlled=(True, True), ages=(0.005, 0.005), alive=(True, True),
          available=(True, True)) -> TickInput:
    """Two UAVs at ``q`` (2, 3), two USVs at the origin and 10 m east, everyone at rest."""
    snap = FleetSnapshot(
        t_s=t, uav_ids=(1, 2), uav_position_enu_m=np.asarray(q, dtype=float), uav_velocity_enu_mps=np.zeros((2, 3)),
        uav_features=np.ones((2, 1)), uav_accel_limit_mps2=np.array([10.0, 10.0]), usv_ids=(1, 2),
        usv_position_enu_m=np.array([[0.0, 0, 0], [10.0, 0, 0]]), usv_velocity_enu_mps=np.zeros((2, 3)),
        usv_accel_enu_mps2=np.zeros((2, 3)), usv_features=np.ones((2, 1)), usv_available=np.array(available),
        uav_controlled=np.array(controlled), uav_margin_m=np.array([0.02, 0.02]))
    fleet = SimpleNamespace(usv_ids=(1, 2), available=np.array(available),
                            counters={"rejected_schema": 2, "rejected_stale": 0, "accepted": 9})
    inputs = [SimpleNamespace(link_alive=a) for a in alive]
    return TickInput(snap, np.array(ages), inputs, fleet, 1000.0 + t, t, 0.0, 0.002)


def _result(assignment=(1, 2), status="optimal", fallback=False) -> TickResult:
    return TickResult(np.zeros((2, 3)), assignment, TickDiagnostics(status, "test", 0.001, 0.0005, fallback=fallback))


def _mission(limit_s=100.0, retake_s=0.5, linger_s=1.0):
    links = [FakeLink(1), FakeLink(2)]
    events: list[tuple[str, dict]] = []
    settings = GcsSettings(linger_s=linger_s, retake_interval_s=retake_s, progress_period_s=0.5,
                           touchdown=TouchdownRules(error_m=0.1, speed_mps=0.25, hold_s=0.0),
                           stale=StaleRules(uav_lost_after_s=0.5))
    m = Mission((1, 2), links, settings, PERIOD, limit_s, lambda ev, **f: events.append((ev, f)))
    return m, links, events


ON_DECKS = np.array([[0.0, 0, 0], [10.0, 0, 0]])
APART = np.array([[0.0, 5, 5], [3.0, 5, 5]])


def test_account_counts_fallbacks_lost_uavs_stale_usvs_and_keeps_the_margins():
    m, _, _ = _mission()
    tick = _tick(0.0, APART, controlled=(True, False), ages=(0.005, 0.7), alive=(True, True), available=(True, False))
    book = m.account(tick, _result(status="infeasible", fallback=True))
    m.account(_tick(0.04, APART), _result(status="infeasible", fallback=True))
    assert m.fallback_counts == {"infeasible": 2}
    assert book.lost == [2] and book.stale == [2] and book.rejected == {"schema": 2}
    assert m.lost_ever == {2}
    t, ctl, margin, lost_margin = m.vehicle_rows[0]
    assert t == 0.0 and ctl.tolist() == [True, False] and margin.tolist() == [0.02, 0.02]
    # only the lost UAV has a lost margin: the one of its sample's age 0.7 s plus the 2 ms lead, one period ahead
    assert lost_margin[0] == 0.0 and lost_margin[1] == lost_margin_m(0.7 + 0.002 + PERIOD, StaleRules(uav_lost_after_s=0.5))
    assert 0.0 < lost_margin[1] < StaleRules().lost_margin_cap_m


def test_the_mission_ends_once_every_uav_is_down_for_the_linger():
    m, _, events = _mission(linger_s=1.0)
    ends = []
    for t in (0.0, 0.5, 0.9, 1.0):
        tick = _tick(t, ON_DECKS)
        ends.append(m.advance(10.0 + t, tick, _result(), m.account(tick, _result())))
    assert ends == [None, None, None, "all down"]
    assert [(f["uav"], f["usv"], f["t_s"]) for ev, f in events if ev == "touchdown"] == [(1, 1, 0.0), (2, 2, 0.0)]
    assert [f["t_s"] for ev, f in events if ev == "progress"] == [0.0, 0.5, 1.0]  # every progress_period_s of loop time
    assert m.min_distance_m == pytest.approx(10.0)


def test_a_uav_out_of_offboard_is_retaken_and_waited_for_one_gone_is_not():
    m, links, events = _mission(retake_s=0.5)
    links[1].offboard = False  # its failsafe put it in Hold
    for k, t in enumerate((0.0, 0.2, 0.6, 2.0)):
        tick = _tick(t, ON_DECKS if k else APART, controlled=(True, False))
        assert m.advance(10.0 + t, tick, _result(), m.account(tick, _result())) is None  # UAV 2 is still to be re-taken
    assert links[1].offboard_requests == 3  # at 10.0, 10.6 and 12.0 (10.2 is within the 0.5 s interval)
    links[1].offboard = True
    tick = _tick(2.04, ON_DECKS)
    m.advance(12.04, tick, _result(), m.account(tick, _result()))
    assert [f for ev, f in events if ev == "retake"] == [{"uav": 2, "count": 1}]
    # a UAV whose link died can no longer be re-taken: gone for good, the mission does not wait for it
    m, links, _ = _mission(linger_s=0.0)
    links[1].alive = False
    tick = _tick(0.0, ON_DECKS, controlled=(True, False), alive=(True, False))
    assert m.advance(10.0, tick, _result(), m.account(tick, _result())) == "all down"
    out = m.outcome("all down", None, [], {}, 0, 1.0, {})
    assert out.lost_uavs == [2] and sorted(out.touchdowns) == [1] and out.retakes == {}


def test_the_time_limit_ends_the_mission():
    m, _, _ = _mission(limit_s=1.0)
    tick = _tick(0.96, APART)
    assert m.advance(1.0, tick, _result(), m.account(tick, _result())) is None
    tick = _tick(1.0, APART)
    assert m.advance(1.04, tick, _result(), m.account(tick, _result())) == "time limit"
    assert m.end_fields("time limit", 2)["landed"] == 0


def test_min_pair_distance():
    assert min_pair_distance(np.zeros((1, 3))) == float("inf")
    assert min_pair_distance(np.array([[0.0, 0, 0], [3.0, 4, 0], [10.0, 0, 0]])) == pytest.approx(5.0)
