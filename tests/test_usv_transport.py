"""USV state transport and staleness: the rate-following stale rule and the error bound on made-up
arrival times (no sockets, no wall clock), the publishers' QoS, and USV state over a UDP
locator (and over the TCP + UDP pair ``cduuf up`` uses) between two real Zenoh sessions on
loopback, ports 26200-26209 (docs/zenoh.md, *Transport and QoS*, *Staleness and the error bound*).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import pytest

from cduuf_mav import usv_schema as us
from cduuf_mav.fleet_view import FIRST_INTERVAL_MAX_S, FleetView
from cduuf_mav.scenario import load_scenario
from cduuf_mav.zenoh_config import STATE_QOS, TRANSPORT_SETTINGS, ZenohOptions, build_config, open_session
from sitl.usv import UsvEmulator

T0 = 1_800_000_000.0
"""Arrival times below are T0 plus binary fractions of a second, exact in doubles (ulp of T0: 2^-22 s)."""


def _key(uid: int = 1) -> str:
    return us.usv_state_key("t12", uid)


def _raw(uid: int, t: float, stamp: float, status: str = "ok") -> bytes:
    return us.encode(us.UsvState(usv_id=uid, t_s=t, stamp_unix_s=stamp, position_enu_m=(0.0, 0.0, 0.0),
                                 velocity_enu_mps=(1.0, 0.0, 0.0), features={"size_m": 1.0, "energy_wh": 200.0},
                                 status=status))


def _view(now: list[float], **kw: float) -> FleetView:
    return FleetView(None, "t12", usv_ids=[1], clock=lambda: now[0], **kw)


def _feed(v: FleetView, arrivals: list[float]) -> None:
    """One sample per arrival time, measured (stamped) when it arrives, t_s = time since T0."""
    for r in arrivals:
        assert v.ingest(_key(), _raw(1, r - T0, r), receipt_unix_s=r) is None


# ---- the rate-following stale rule ----------------------------------------------------------
def test_interval_is_smoothed_like_the_uav_links() -> None:
    now = [T0]
    v = _view(now, stale_after_s=0.5, stale_k=5.0)
    _feed(v, [T0])
    assert math.isnan(v.snapshot().interval_s[0])  # one sample: no interval
    _feed(v, [T0 + 0.125])
    assert v.snapshot().interval_s[0] == 0.125  # the first interval as it is
    _feed(v, [T0 + 0.25, T0 + 0.5])  # 0.125 again, then 0.25: EWMA weight 0.1
    assert v.snapshot().interval_s[0] == pytest.approx(0.125 + 0.1 * (0.25 - 0.125), rel=1e-12)


def test_stale_after_k_intervals_over_the_floor() -> None:
    now = [T0]
    v = _view(now, stale_after_s=0.5, stale_k=5.0)
    arr = [T0 + 0.25 * i for i in range(5)]  # 4 Hz: interval 0.25 s, limit max(0.5, 5 x 0.25) = 1.25 s
    _feed(v, arr)
    last = arr[-1]
    now[0] = last + 1.25
    s = v.snapshot()
    assert s.stale_after_s[0] == 1.25 and s.stale.tolist() == [False]
    now[0] = last + 1.25 + 2.0**-20
    assert v.snapshot().stale.tolist() == [True]


def test_a_fast_publisher_gets_the_floor() -> None:
    now = [T0]
    v = _view(now, stale_after_s=0.5, stale_k=5.0)
    arr = [T0 + 0.015625 * i for i in range(10)]  # 64 Hz: 5 x 1/64 s = 0.078 s < the 0.5 s floor
    _feed(v, arr)
    now[0] = arr[-1] + 0.5
    s = v.snapshot()
    assert s.interval_s[0] == 0.015625 and s.stale_after_s[0] == 0.5 and s.stale.tolist() == [False]
    now[0] = arr[-1] + 0.5 + 2.0**-20
    assert v.snapshot().stale.tolist() == [True]


def test_an_outage_is_not_learned_as_an_interval() -> None:
    now = [T0]
    v = _view(now, stale_after_s=0.5, stale_k=5.0)
    _feed(v, [T0, T0 + 0.125, T0 + 0.25])  # interval 0.125 s, limit 0.625 s
    _feed(v, [T0 + 0.25 + 0.625])  # exactly at the limit: learned
    learned = 0.125 + 0.1 * (0.625 - 0.125)
    assert v.snapshot().interval_s[0] == pytest.approx(learned, rel=1e-12)
    _feed(v, [T0 + 0.875 + 3.0])  # 3 s of silence: an outage, the interval stays
    assert v.snapshot().interval_s[0] == pytest.approx(learned, rel=1e-12)


def test_a_slow_publisher_is_not_stale_between_its_samples() -> None:
    now = [T0]
    v = _view(now, stale_after_s=0.5, stale_k=5.0)
    _feed(v, [T0, T0 + 1.0, T0 + 2.0])  # 1 Hz (a bridge at --stream-hz 1): limit 5 s
    now[0] = T0 + 2.0 + 0.75
    s = v.snapshot()
    assert s.interval_s[0] == 1.0 and s.stale_after_s[0] == 5.0 and s.stale.tolist() == [False]
    # but its state is only usable for 1.0 s after each sample (the error bound)
    assert s.available.tolist() == [True]
    now[0] = T0 + 2.0 + 1.5
    s = v.snapshot()
    assert s.stale.tolist() == [False] and s.available.tolist() == [False]
    v2 = _view(now, stale_after_s=0.5, stale_k=5.0)
    _feed(v2, [T0, T0 + FIRST_INTERVAL_MAX_S + 1.0])  # a first "interval" longer than 10 s: not learned
    assert math.isnan(v2.snapshot().interval_s[0])


def test_rejected_samples_do_not_move_the_interval() -> None:
    now = [T0 + 0.25]
    v = _view(now, stale_after_s=0.5, stale_k=5.0)
    _feed(v, [T0, T0 + 0.125, T0 + 0.25])
    assert v.ingest(_key(), _raw(1, 0.0625, T0 + 0.0625), receipt_unix_s=T0 + 0.3) == "out_of_order"
    assert v.snapshot().interval_s[0] == 0.125


def test_restarted_publisher_is_taken_once_the_rate_rule_says_stale() -> None:
    now = [T0]
    v = _view(now, stale_after_s=0.5, stale_k=5.0)
    _feed(v, [T0 + 0.25 * i for i in range(5)])  # limit 1.25 s after T0 + 1.0
    now[0] = T0 + 1.0 + 1.25
    assert v.ingest(_key(), _raw(1, 0.001, now[0]), receipt_unix_s=now[0]) == "out_of_order"  # not stale yet
    now[0] = T0 + 1.0 + 1.25 + 2.0**-20
    assert v.ingest(_key(), _raw(1, 0.001, now[0]), receipt_unix_s=now[0]) is None


# ---- the error bound ----------------------------------------------------------------------
def test_available_while_the_error_bound_holds() -> None:
    now = [T0]
    v = _view(now, stale_after_s=0.5, stale_k=5.0, accel_max_mps2=2.0, error_bound_m=0.25)
    assert v.horizon_s == 0.5  # sqrt(2 x 0.25 / 2)
    _feed(v, [T0])
    now[0] = T0 + 0.5
    s = v.snapshot()
    assert s.error_m[0] == 0.25 and s.error_bound_m == 0.25 and s.available.tolist() == [True]
    now[0] = T0 + 0.5 + 2.0**-20
    assert v.snapshot().available.tolist() == [False]
    # defaults: a_max 1 m/s^2, bound 0.5 m, horizon 1 s; stale (0.8 s > the 0.5 s floor) but usable
    v = _view(now)
    _feed(v, [T0])
    now[0] = T0 + 0.75
    s = v.snapshot()
    assert s.horizon_s == 1.0 and s.error_m[0] == 0.28125 and s.available.tolist() == [True]
    assert FleetView(None, "t12", stale_after_s=0.5).horizon_s == 1.0


def test_unavailable_status_and_unheard_are_never_available() -> None:
    now = [T0]
    v = FleetView(None, "t12", usv_ids=[1, 2], clock=lambda: now[0])
    assert v.ingest(_key(1), _raw(1, 1.0, T0, status="unavailable"), receipt_unix_s=T0) is None
    s = v.snapshot()
    assert s.available.tolist() == [False, False] and math.isinf(s.error_m[1])


def test_bad_rule_parameters_are_refused() -> None:
    for kw in ({"stale_k": 0.0}, {"accel_max_mps2": -1.0}, {"error_bound_m": math.inf}):
        with pytest.raises(ValueError):
            FleetView(None, "t12", **kw)


# ---- QoS and settings --------------------------------------------------------------------
def test_state_qos_is_best_effort_drop_express() -> None:
    import zenoh

    kw = STATE_QOS.kwargs()
    assert kw == {"reliability": zenoh.Reliability.BEST_EFFORT, "congestion_control": zenoh.CongestionControl.DROP,
                  "express": True}
    conf = build_config(ZenohOptions.loopback(26209))
    for key, value in TRANSPORT_SETTINGS:
        assert conf.get_json(key) == value


# ---- real sessions over UDP ----------------------------------------------------------------
def _wait(pred: Callable[[], bool], timeout_s: float, step_s: float = 0.02) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


@pytest.mark.integration
@pytest.mark.parametrize(("port", "protos"), [(26200, ("udp",)), (26202, ("tcp", "udp"))])
def test_usv_state_over_udp_end_to_end(port: int, protos: tuple[str, ...]) -> None:
    """The emulator (best effort, drop, express) to a fleet view over UDP only (no TCP link at
    all: gossip off, no TCP endpoint), and over the TCP + UDP pair of ``cduuf up``."""
    eps = tuple(f"{p}/127.0.0.1:{port}" for p in protos)
    over = (("scouting/gossip/enabled", "false"),)
    sub_s = open_session(ZenohOptions(connect=(), listen=eps, overrides=over))
    pub_s = None
    fleet = f"t12udp{port}"
    view = FleetView(sub_s, fleet, usv_ids=range(1, 7), stale_after_s=2.0)
    try:
        pub_s = open_session(ZenohOptions(connect=eps, listen=(), overrides=over))
        emu = UsvEmulator(load_scenario("paper-sinusoid"), pub_s, fleet=fleet, rate_hz=20.0)
        try:
            emu.start()
            assert _wait(lambda: view.snapshot().available.all() and view.counters()["accepted"] >= 60, 10.0), \
                view.counters()
            st, _age = view.latest(3) or (None, 0.0)
            assert st is not None and st.source == "emulator" and st.accel_enu_mps2 is not None
        finally:
            emu.stop()
        c = view.counters()
        assert c["rejected"] == 0 and c["accepted"] >= 60
    finally:
        view.close()
        if pub_s is not None:
            pub_s.close()
        sub_s.close()
