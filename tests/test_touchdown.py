"""The one touchdown rule (cduuf_mav/touchdown.py): contact is meeting the deck, not z = 0
anywhere; the contact's relative vertical speed and deck attitude are recorded; the simulator
uses the rule; a sea contact fails the verdict (on a trajectory and on the emulators' truth)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from builders import hand_made_trajectory
from cduuf_mav.altitude import altitude_summary
from cduuf_mav.config import default_config
from cduuf_mav.fleet import FleetSnapshot
from cduuf_mav.gcs.touchdown import TouchdownDetector as GcsDetector
from cduuf_mav.gcs.verdict import mission_verdict
from cduuf_mav.scenario import load_scenario
from cduuf_mav.sim import simulate
from cduuf_mav.touchdown import TouchdownDetector, TouchdownRules
from cduuf_mav.truth import Truth, sea_contacts


def _snap(t, q, v=(0.0, 0.0, 0.0), deck_z=0.0, deck_vz=0.0):
    """One UAV at ``q`` with velocity ``v``; USV 1 at (0, 0, deck_z) rising at deck_vz."""
    return FleetSnapshot(
        t_s=t, uav_ids=(1,), uav_position_enu_m=np.array([q], dtype=float), uav_velocity_enu_mps=np.array([v], dtype=float),
        uav_features=np.array([[0.3, 70.0]]), uav_accel_limit_mps2=np.array([10.0]), usv_ids=(1,),
        usv_position_enu_m=np.array([[0.0, 0.0, deck_z]]), usv_velocity_enu_mps=np.array([[0.0, 0.0, deck_vz]]),
        usv_accel_enu_mps2=np.zeros((1, 3)), usv_features=np.ones((1, 2)))


def test_the_ground_station_uses_the_one_rule():
    assert GcsDetector is TouchdownDetector


def test_contact_is_the_deck_not_the_sea_level():
    rules = TouchdownRules(hold_s=0.2)
    det = TouchdownDetector(rules)
    # hovering 6 cm over the deck: within the 0.1 m landing error, but no contact, never down
    for k in range(10):
        assert det.update(_snap(0.1 * k, (0.0, 0.0, 0.06)), (1,)) == []
    assert 1 not in det.contacts
    # a raised deck (z = 0.5 m): at z = 0 the UAV would be under it; contact is at the deck
    det = TouchdownDetector(rules)
    det.update(_snap(0.0, (0.05, 0.0, 0.51), v=(0.0, 0.0, -0.2), deck_z=0.5, deck_vz=0.1), (1,))
    c = det.contacts[1]
    assert (c.usv_id, c.t_s) == (1, 0.0) and c.vz_rel_mps == pytest.approx(-0.3)
    assert det.update(_snap(0.1, (0.05, 0.0, 0.5), deck_z=0.5), (1,)) == []
    tds = det.update(_snap(0.35, (0.05, 0.0, 0.5), deck_z=0.5), (1,))
    assert [(t.uav_id, t.usv_id, t.t_s) for t in tds] == [(1, 1, 0.35)]
    assert tds[0].contact is c and tds[0].as_dict()["contact_vz_rel_mps"] == pytest.approx(-0.3)
    # at the surface off the deck (0.3 m > 0.2 m from its reference point): no contact
    det = TouchdownDetector(TouchdownRules(error_m=0.5, hold_s=0.0))
    assert det.update(_snap(0.0, (0.3, 0.0, 0.0)), (1,)) == [] and not det.contacts


def test_deck_attitude_is_recorded_when_the_state_carries_it():
    det = TouchdownDetector(TouchdownRules(hold_s=0.0))
    snap = dataclasses.replace(_snap(0.0, (0.0, 0.0, 0.0)), usv_deck_attitude_rad=np.array([[0.05, -0.02]]))
    td = det.update(snap, (1,))[0]
    assert td.contact is not None
    assert (td.contact.deck_roll_rad, td.contact.deck_pitch_rad) == (0.05, -0.02)


def test_the_simulator_lands_every_uav_by_the_rule():
    """paper-sinusoid seed 0, default profile: every UAV down by the touchdown rule on its final
    USV, gently (relative vertical speed at contact within 0.5 m/s), no sea contact."""
    sc = load_scenario("paper-sinusoid")
    res = simulate(sc, default_config(**sc.controller), seed=0, progress=False)
    s = res.summary()
    assert s["all_landed"] and s["landed"] == 5
    for u, td in s["touchdowns"].items():
        assert td["usv"] == s["final_assignment"][int(u) - 1]
        assert td["contact_t_s"] <= td["t_s"] and abs(td["contact_vz_rel_mps"]) <= 0.5, td
        assert td["deck_roll_rad"] == 0.0 and td["deck_pitch_rad"] == 0.0  # a calm sea
    assert s["altitude"]["sea_contacts_total"] == 0


def test_a_sea_contact_fails_the_verdict():
    traj = hand_made_trajectory()
    tds = {1: (1, 4.0), 2: (2, 2.5)}
    assert mission_verdict(traj, tds, "all down", 0.4, sea_contacts=[]).ok
    contacts = [{"uav": 2, "t_s": 1.0, "distance_m": 10.0}, {"uav": 2, "t_s": 3.0, "distance_m": 4.0}]
    v = mission_verdict(traj, tds, "all down", 0.4, sea_contacts=contacts)
    assert v.reasons == ("UAV 2 met the sea at t = 1.00 s, 10.00 m from the nearest deck (2 sea contacts)",)
    # from the trajectory: UAV 1 moved far from every deck at the surface
    q = traj.uav_position_enu_m.copy()
    q[2:, 0] = [50.0, 50.0, 0.0]
    a = altitude_summary(dataclasses.replace(traj, uav_position_enu_m=q))
    assert [c["uav"] for c in a["contacts"]] == [1] and a["contacts"][0]["t_s"] == 2.0
    assert not mission_verdict(traj, tds, "all down", 0.4, sea_contacts=a["contacts"]).ok


def test_sea_contacts_on_the_truth():
    t = np.arange(0.0, 3.0, 0.5) + 1000.0
    uav = np.zeros((len(t), 2, 3))
    uav[:, 0] = [[5.0, 0.0, z] for z in (0.0, 2.0, 1.0, 0.0, 0.0, 0.5)]  # starts at sea, meets it at t = 1.5 s
    uav[:, 1] = [[0.1, 0.0, z] for z in (2.0, 1.0, 0.5, 0.0, 0.0, 0.0)]  # comes down on the deck
    usv = np.zeros((2, 1, 3))
    got = sea_contacts(Truth(t, t, (1, 2), uav), Truth(t[[0, -1]], t[[0, -1]], (1,), usv), 1000.0)
    assert got == [{"uav": 1, "t_s": 1.5, "distance_m": 5.0}]
    assert sea_contacts(Truth(t, t, (1, 2), uav), Truth(t[[0, -1]], t[[0, -1]], (1,), usv), 1000.0, (0.0, 1.0)) == []
