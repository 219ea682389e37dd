"""The sea state wired into the scenarios and the in-process simulator: calm by default (the
paper's flat decks, nothing changes), a seeded wave field moving every deck in heave, roll and
pitch otherwise; the controller tracks the deck; sea state 3 on paper-sinusoid lands every UAV
gently by the touchdown rule, with the deck's attitude at contact reported."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from cduuf_mav.config import default_config
from cduuf_mav.controller import surface_floor_m
from cduuf_mav.scenario import ScenarioError, SeaDecl, load_scenario
from cduuf_mav.sim import simulate


def _rough(name="paper-sinusoid", state=3):
    sc = load_scenario(name)
    return msgspec.structs.replace(sc, sea=SeaDecl(state=state, seed=1))


def test_calm_by_default():
    sc = load_scenario("paper-sinusoid")
    assert sc.sea.calm
    eta, nu, tau = sc.usv_states(7.3)
    assert np.all(eta[:, 2] == 0.0) and np.all(nu[:, 2] == 0.0) and np.all(tau[:, 2] == 0.0)
    assert sc.usv_deck_attitude(7.3) is None
    assert sc.snapshot(7.3, np.zeros((5, 3)), np.zeros((5, 3))).usv_deck_attitude_rad is None


def test_decks_heave_roll_and_pitch_consistently():
    sc = _rough()
    h = 1e-4
    t = 5.0
    eta, nu, tau = sc.usv_states(t)
    (em, nm, _), (ep, np_, _) = sc.usv_states(t - h), sc.usv_states(t + h)
    np.testing.assert_allclose(nu[:, 2], (ep[:, 2] - em[:, 2]) / (2 * h), atol=1e-5)
    np.testing.assert_allclose(tau[:, 2], (np_[:, 2] - nm[:, 2]) / (2 * h), atol=1e-3)
    np.testing.assert_allclose(eta[:, :2], load_scenario("paper-sinusoid").usv_states(t)[0][:, :2])  # the paths
    zs = np.array([sc.usv_states(k * 0.5)[0][:, 2] for k in range(60)])
    assert 0.15 < zs.std() < 0.5  # Hs = 0.875 m: heave std about Hs / 4
    att = sc.snapshot(t, np.zeros((5, 3)), np.zeros((5, 3))).usv_deck_attitude_rad
    assert att is not None and att.shape == (6, 2) and np.all(np.abs(att) < 0.5) and np.any(att != 0.0)
    with pytest.raises(ScenarioError, match="sea.state"):
        msgspec.structs.replace(sc, sea=SeaDecl(state=9)).validate()


def test_surface_floor_is_unchanged_in_a_calm_sea_and_below_the_decks_in_waves():
    calm = surface_floor_m(-0.05, 1.0, np.zeros((3, 3)), np.zeros((3, 3)), np.ones(3, dtype=bool))
    assert calm == -0.05
    pos = np.array([[0.0, 0, 0.3], [0.0, 0, -0.4], [0.0, 0, -0.9]])
    vel = np.array([[0.0, 0, 0.2], [0.0, 0, -0.6], [0.0, 0, 0.1]])
    avail = np.array([True, True, False])
    assert surface_floor_m(-0.05, 1.0, pos, vel, avail) == pytest.approx(-0.05 - 0.4 - 0.6)


def test_sea_state_3_every_uav_lands_gently():
    sc = msgspec.structs.replace(load_scenario("paper-sinusoid"), sea=SeaDecl(state=3))
    res = simulate(sc, default_config(**sc.controller), seed=0, progress=False)
    s = res.summary()
    assert s["all_landed"], s["touchdowns"]
    rolls = []
    for u, td in s["touchdowns"].items():
        assert td["usv"] == s["final_assignment"][int(u) - 1] and s["final_usv_compatible"][int(u) - 1]
        assert abs(td["contact_vz_rel_mps"]) <= 0.5, (u, td)
        rolls.append(abs(td["deck_roll_rad"]) + abs(td["deck_pitch_rad"]))
    assert max(rolls) > 0.01  # the decks do move: their attitude at contact is reported
    assert s["altitude"]["sea_contacts_total"] == 0 and s["altitude"]["low_far_total_s"] == 0.0
    assert s["first_below_d_min"] is None and s["fallback_ticks"] == 0
    z = res.trajectory.usv_position_enu_m[:, :, 2]
    assert z.min() < -0.2 and z.max() > 0.2  # the recorded decks heave
