"""The USV state's version 2 (the deck's attitude) beside version 1, still accepted: the USV
emulator publishes v2 with its deck heaving in the scenario's sea (calm by default: as before),
the fleet view reads both, and the ground station's snapshot carries the decks' attitude. In
process: no sockets."""

from __future__ import annotations

import time

import msgspec
import numpy as np

from cduuf_mav import usv_schema as us
from cduuf_mav.fleet_view import FleetView
from cduuf_mav.scenario import SeaDecl, load_scenario
from sitl.usv import UsvEmulator


def _v1(uid: int) -> us.UsvState:
    return us.UsvState(usv_id=uid, t_s=1.0, stamp_unix_s=time.time(), position_enu_m=(float(uid), 0.0, 0.0),
                       velocity_enu_mps=(1.0, 0.0, 0.0), features={"size_m": 1.0, "energy_wh": 200.0})


def test_emulator_publishes_v2_calm_as_before():
    sc = load_scenario("paper-sinusoid")
    emu = UsvEmulator(sc, None, epoch_unix_s=1000.0)
    states = emu.states(4.0)
    eta, nu, tau = sc.usv_states(4.0)
    for st in states:
        assert isinstance(st, us.UsvStateV2) and st.deck is not None
        raw = us.encode(st)
        assert b'"schema":"cduuf.usv_state.v2"' in raw
        back = us.decode_usv_state(raw, us.usv_state_key("default", st.usv_id))
        assert back == st
        j = st.usv_id - 1
        np.testing.assert_allclose(st.position_enu_m, eta[j])
        assert st.deck.z_m == 0.0 and st.deck.roll_rad == 0.0 and st.deck.pitch_rad == 0.0
        np.testing.assert_allclose(st.velocity_enu_mps, nu[j])
        np.testing.assert_allclose(st.accel_enu_mps2, tau[j])


def test_emulator_deck_moves_in_a_sea_like_the_simulators():
    sc = msgspec.structs.replace(load_scenario("paper-sinusoid"), sea=SeaDecl(state=3))
    emu = UsvEmulator(sc, None, epoch_unix_s=1000.0)
    eta, nu, tau = sc.usv_states(6.5)
    att = sc.usv_deck_attitude(6.5)
    for st in emu.states(6.5):
        j = st.usv_id - 1
        np.testing.assert_allclose(st.position_enu_m, eta[j], atol=1e-12)  # the same deck as cduuf sim's
        np.testing.assert_allclose(st.velocity_enu_mps, nu[j], atol=1e-12)
        np.testing.assert_allclose(st.accel_enu_mps2, tau[j], atol=1e-9)
        assert st.deck is not None and st.deck.z_m == st.position_enu_m[2] and st.deck.z_rate_mps == st.velocity_enu_mps[2]
        np.testing.assert_allclose((st.deck.roll_rad, st.deck.pitch_rad), att[j], atol=1e-12)
    assert any(abs(st.position_enu_m[2]) > 0.01 for st in emu.states(6.5))


def test_fleet_view_reads_v1_and_v2_and_passes_the_attitude_on():
    v = FleetView(None, "t", usv_ids=[1, 2])
    assert v.ingest(us.usv_state_key("t", 1), us.encode(_v1(1))) is None
    assert v.snapshot().deck_attitude_rad is None  # v1 only: no attitude, as before
    deck = us.DeckState(z_m=-0.3, roll_rad=0.04, pitch_rad=-0.02, z_rate_mps=0.5)
    st2 = us.UsvStateV2(usv_id=2, t_s=1.0, stamp_unix_s=time.time(), position_enu_m=(2.0, 0.0, -0.3),
                        velocity_enu_mps=(1.0, 0.0, 0.5), features={"size_m": 1.0, "energy_wh": 200.0}, deck=deck)
    assert v.ingest(us.usv_state_key("t", 2), us.encode(st2)) is None
    s = v.snapshot()
    assert s.available.tolist() == [True, True]
    assert s.position_enu_m[1].tolist() == [2.0, 0.0, -0.3] and s.velocity_enu_mps[1, 2] == 0.5
    np.testing.assert_allclose(s.deck_attitude_rad, [[0.0, 0.0], [0.04, -0.02]])


def test_v2_bounds_are_checked():
    bad = b'{"schema":"cduuf.usv_state.v2","usv_id":1,"t_s":0,"stamp_unix_s":0,"position_enu_m":[0,0,0],' \
          b'"velocity_enu_mps":[0,0,0],"features":{},"deck":{"z_m":0,"roll_rad":3.0,"pitch_rad":0,"z_rate_mps":0}}'
    try:
        us.decode_usv_state(bad)
    except us.SchemaError as exc:
        assert exc.reason == "invalid"
    else:
        raise AssertionError("a deck rolled 3 rad was accepted")
