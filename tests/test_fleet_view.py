"""Fleet view: ingest rules (no sockets) and real Zenoh sessions on loopback (ports 21100-21199).

Every Zenoh test uses its own port and fleet name; waits are bounded.
"""

from __future__ import annotations

import json
import logging
import random
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import zenoh

from cduuf_mav import usv_schema as us
from cduuf_mav.fleet_view import FleetView
from cduuf_mav.scenario import load_scenario
from cduuf_mav.zenoh_config import ZenohOptions, open_session
from sitl.usv import UsvEmulator


def _state(uid: int = 1, t: float = 1.0, stamp: float | None = None, **kw) -> us.UsvState:
    base = dict(
        usv_id=uid,
        t_s=t,
        stamp_unix_s=time.time() if stamp is None else stamp,
        position_enu_m=(float(uid), t, 0.0),
        velocity_enu_mps=(1.0, 0.0, 0.0),
        features={"size_m": 1.0, "energy_wh": 200.0},
    )
    base.update(kw)
    return us.UsvState(**base)


def _wait(pred: Callable[[], bool], timeout_s: float, step_s: float = 0.01) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


# ---- ingest rules ----------------------------------------------------------------------------
def test_snapshot_rows_in_id_order_unheard_unavailable() -> None:
    v = FleetView(None, "t", usv_ids=[1, 2, 3])
    assert v.ingest(us.usv_state_key("t", 3), us.encode(_state(3, accel_enu_mps2=(0.1, 0.2, 0.0)))) is None
    assert v.ingest(us.usv_state_key("t", 1), us.encode(_state(1))) is None
    s = v.snapshot()
    assert s.usv_ids == (1, 2, 3)
    assert s.available.tolist() == [True, False, True]
    assert s.position_enu_m[2].tolist() == [3.0, 1.0, 0.0]
    assert s.accel_known.tolist() == [False, False, True]
    assert s.accel_enu_mps2[2].tolist() == [0.1, 0.2, 0.0]
    assert np.isinf(s.age_s[1]) and s.stale_ids == (2,)
    assert s.features[0].tolist() == [1.0, 200.0] and np.isnan(s.features[1]).all()


def test_out_of_order_rejected_until_stale_then_accepted() -> None:
    now = [1000.0]
    v = FleetView(None, "t", stale_after_s=0.5, clock=lambda: now[0])
    key = us.usv_state_key("t", 1)
    assert v.ingest(key, us.encode(_state(1, t=5.0, stamp=1000.0))) is None
    assert v.ingest(key, us.encode(_state(1, t=4.0, stamp=1000.0))) == "out_of_order"
    assert v.ingest(key, us.encode(_state(1, t=5.0, stamp=1000.0))) == "out_of_order"  # duplicate
    now[0] = 1001.0  # held sample is now 1 s old > 0.5 s: stale
    assert v.snapshot().stale.tolist() == [True]
    assert v.ingest(key, us.encode(_state(1, t=0.1, stamp=1001.0))) is None  # restarted publisher
    assert v.latest(1)[0].t_s == 0.1
    c = v.counters()
    assert c["accepted"] == 2 and c["rejected_out_of_order"] == 2 and c["received"] == 4


def test_unknown_id_missing_feature_unavailable_status_receipt_age() -> None:
    now = [50.0]
    v = FleetView(None, "t", usv_ids=[1], age_basis="receipt", clock=lambda: now[0])
    assert v.ingest(us.usv_state_key("t", 2), us.encode(_state(2))) == "unknown_id"
    assert v.ingest(us.usv_state_key("t", 1), us.encode(_state(1, features={"size_m": 1.0}))) == "features"
    assert v.ingest(us.usv_state_key("t", 1), us.encode(_state(1, stamp=0.0, status="unavailable"))) is None
    s = v.snapshot()
    assert s.age_s[0] == 0.0  # receipt basis ignores the (bad) stamp
    assert s.available.tolist() == [False] and s.stale.tolist() == [False]
    now[0] = 52.0
    assert v.snapshot().stale.tolist() == [True]


def test_listener_errors_do_not_escape_and_logs_are_rate_limited(caplog: pytest.LogCaptureFixture) -> None:
    v = FleetView(None, "t", log_interval_s=60.0)
    seen = []

    def bad_listener(key, raw, t, state, reason):
        seen.append(reason)
        raise RuntimeError("boom")

    v.add_listener(bad_listener)
    with caplog.at_level(logging.WARNING, logger="cduuf_mav.fleet_view"):
        for _ in range(100):
            assert v.ingest("cduuf/t/usv/1/state", b"{not json") == "json"
    assert seen == ["json"] * 100
    rejects = [r for r in caplog.records if "rejected" in r.getMessage()]
    assert len(rejects) == 1
    assert v.counters()["rejected_json"] == 100


def test_snapshot_thread_safe_under_concurrent_ingest() -> None:
    v = FleetView(None, "t", usv_ids=range(1, 7))
    stop = threading.Event()
    errors: list[BaseException] = []

    def writer(uid: int) -> None:
        t = 0.0
        while not stop.is_set():
            t += 0.001
            v.ingest(us.usv_state_key("t", uid), us.encode_unchecked(_state(uid, t=t)))

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(1, 7)]
    for th in threads:
        th.start()
    try:
        for _ in range(300):
            s = v.snapshot()
            assert s.position_enu_m.shape == (6, 3) and s.features.shape == (6, 2)
    except BaseException as exc:  # noqa: BLE001  # pragma: no cover - kept for the assert below
        errors.append(exc)
    finally:
        stop.set()
        for th in threads:
            th.join(5)
    assert not errors and v.counters()["rejected"] == 0


# ---- real Zenoh sessions ---------------------------------------------------------------------
@pytest.fixture
def zpair(request: pytest.FixtureRequest) -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two sessions: publisher side listens on the test's port, consumer side connects to it."""
    port = request.param
    pub = open_session(ZenohOptions.loopback(port))
    sub = None
    try:
        sub = open_session(ZenohOptions.loopback(port, listen=False))
        yield pub, sub
    finally:
        if sub is not None:
            sub.close()
        pub.close()


def _wait_matching(pub: zenoh.Publisher, timeout_s: float = 5.0) -> None:
    assert _wait(lambda: pub.matching_status.matching, timeout_s), "subscriber never matched"


@pytest.mark.integration
@pytest.mark.parametrize("zpair", [21101], indirect=True)
def test_emulator_to_view_states_match_paths(zpair) -> None:
    pub_s, sub_s = zpair
    sc = load_scenario("paper-sinusoid")
    fleet = "fv-states"
    view = FleetView(sub_s, fleet, usv_ids=range(1, 7), stale_after_s=2.0)
    emu = UsvEmulator(sc, pub_s, fleet=fleet, rate_hz=20.0)
    try:
        _wait_matching(emu._pubs[1])
        emu.start()
        assert _wait(lambda: view.snapshot().available.all(), 5.0)
        time.sleep(0.3)
        s = view.snapshot()
        for k, uid in enumerate(s.usv_ids):
            pos, vel, acc = sc.usvs[uid - 1].path.state(s.t_s[k])
            np.testing.assert_allclose(s.position_enu_m[k], pos, atol=1e-9)
            np.testing.assert_allclose(s.velocity_enu_mps[k], vel, atol=1e-9)
            np.testing.assert_allclose(s.accel_enu_mps2[k], acc, atol=1e-9)
        np.testing.assert_allclose(s.features, sc.usv_feature_matrix(float(np.min(s.t_s))))
        assert (s.age_s < 1.0).all()
        assert view.counters()["rejected"] == 0
    finally:
        emu.stop()
        view.close()


@pytest.mark.integration
@pytest.mark.parametrize("zpair", [21102], indirect=True)
def test_feature_change_arrives_with_the_first_sample_after_the_event(zpair) -> None:
    """The paper's USV-6 charging failure (scripted at t = 3 s): emulated at a mission-time
    offset so the event falls 0.5 s into the test."""
    pub_s, sub_s = zpair
    sc = load_scenario("paper-sinusoid")
    ev = [e for e in sc.events if e.kind == "set_features" and e.usv == 6][0]
    fleet, rate = "fv-event", 10.0
    view = FleetView(sub_s, fleet, usv_ids=range(1, 7), stale_after_s=2.0)
    old_e, new_e = sc.usvs[5].features["energy_wh"], ev.features["energy_wh"]
    seen: list[tuple[float, float, float]] = []  # USV 6: (t_s, energy_wh, arrival - stamp)

    def watch(key, raw, t_rx, state, reason):
        if state is not None and state.usv_id == 6:
            seen.append((state.t_s, state.features["energy_wh"], t_rx - state.stamp_unix_s))

    view.add_listener(watch)
    epoch = time.time() - (ev.t_s - 0.5)  # mission time starts at 2.5 s: the event is 0.5 s away
    emu = UsvEmulator(sc, pub_s, fleet=fleet, rate_hz=rate, epoch_unix_s=epoch)
    try:
        _wait_matching(emu._pubs[6])
        emu.start()
        assert _wait(lambda: any(e == new_e for _, e, _ in seen), 5.0), "feature change never arrived"
        before = [t for t, e, _ in seen if e == old_e]
        after = [(t, lag) for t, e, lag in seen if e == new_e]
        assert before and max(before) < ev.t_s, "old features published after the event"
        assert all(t >= ev.t_s for t, _ in after), "new features published before the event"
        # the first sample stamped at or after the event carries the change (the two asserts
        # above), it is the very next sample after the last old one (none lost or reordered in
        # between), and it arrived after its stamp (how long after, and how long after the event
        # it was stamped, are wall-clock figures: tools/bench_zenoh.py prints the latency)
        t_first, lag = after[0]
        stamps = sorted(t for t, _, _ in seen)
        assert stamps.index(t_first) == stamps.index(max(before)) + 1
        assert lag >= 0.0, f"arrived {lag:.3f} s before its stamp"
        s = view.snapshot()
        assert s.features[5, 1] == new_e
        assert s.features[4, 1] == sc.usvs[4].features["energy_wh"]
    finally:
        emu.stop()
        view.close()


@pytest.mark.integration
@pytest.mark.parametrize("zpair", [21103], indirect=True)
def test_silent_usv_goes_stale_and_comes_back(zpair) -> None:
    pub_s, sub_s = zpair
    sc = load_scenario("paper-circles")
    fleet = "fv-silent"
    view = FleetView(sub_s, fleet, usv_ids=range(1, 6), stale_after_s=0.3)
    emu = UsvEmulator(sc, pub_s, fleet=fleet, rate_hz=20.0)
    try:
        _wait_matching(emu._pubs[2])
        emu.start()
        assert _wait(lambda: view.snapshot().available.all(), 5.0)
        emu.set_silent(2, True)
        assert _wait(lambda: view.snapshot().stale.tolist() == [False, True, False, False, False], 3.0)
        s = view.snapshot()  # stale: older than max(0.3 s, 5 x 0.05 s); available while e(age) <= 0.5 m
        assert s.age_s[1] > 0.3 and bool(s.available[1]) == (s.error_m[1] <= s.error_bound_m)
        assert _wait(lambda: not view.snapshot().available[1], 3.0)  # past the 1.0 s horizon
        s = view.snapshot()
        assert s.age_s[1] > s.horizon_s == 1.0 and s.available.tolist() == [True, False, True, True, True]
        emu.set_silent(2, None)
        assert _wait(lambda: view.snapshot().available.all(), 3.0)
        assert view.counters()["rejected"] == 0
    finally:
        emu.stop()
        view.close()


def _malformed(rng: random.Random, fleet: str, good_t: dict[int, float]) -> tuple[str, bytes]:
    """One malformed sample for USV 1..3 (key, payload), of a random kind."""
    uid = rng.randint(1, 3)
    key = us.usv_state_key(fleet, uid)
    obj = json.loads(us.encode(_state(uid, t=good_t[uid] + 0.5)))
    kind = rng.randrange(14)
    if kind == 10 and good_t[uid] == 0.0:  # nothing held yet: an "old" sample would be the first
        kind = 13
    if kind == 0:
        return key, us.encode(_state(uid))[: rng.randint(0, 40)]  # truncated JSON
    if kind == 1:
        return key, bytes(rng.randrange(256) for _ in range(rng.randint(1, 64)))  # garbage
    if kind == 2:
        obj[rng.choice(["usv_id", "t_s", "position_enu_m", "features", "status"])] = rng.choice(["x", [], {}, True])
    elif kind == 3:
        del obj[rng.choice(["usv_id", "t_s", "stamp_unix_s", "position_enu_m", "velocity_enu_mps", "features"])]
    elif kind == 4:
        return key, json.dumps(obj).replace('"t_s": ', '"t_s": NaN, "x": ').encode()  # NaN token
    elif kind == 5:
        obj["position_enu_m"][rng.randrange(3)] = None  # NaN as msgspec/JSON writes it
    elif kind == 6:
        obj["velocity_enu_mps"][rng.randrange(3)] = rng.choice([1e308, -1e30, 1e5])
    elif kind == 7:
        return key, json.dumps(obj).replace('"t_s": ', '"t_s": 1e999, "y": ').encode()  # inf
    elif kind == 8:
        obj["schema"] = rng.choice(["cduuf.usv_state.v3", "cduuf.usv_state.v0", "", 1, None])
    elif kind == 9:
        del obj["schema"]
    elif kind == 10:
        obj["t_s"] = good_t[uid] - rng.uniform(0.0, 5.0)  # out of order
    elif kind == 11:
        return us.usv_state_key(fleet, uid % 3 + 1), json.dumps(obj).encode()  # key/id mismatch
    elif kind == 12:
        obj["features"] = {"size_m": 1.0}  # lacks energy_wh
    else:
        return key, rng.choice([b"[]", b"null", b"42", b'"s"', b"{}"])
    return key, json.dumps(obj).encode()


@pytest.mark.integration
@pytest.mark.parametrize("zpair", [21104], indirect=True)
def test_fuzz_10000_malformed_no_good_sample_lost(zpair) -> None:
    pub_s, sub_s = zpair
    fleet = "fv-fuzz"
    n_bad, every = 10_000, 10
    view = FleetView(sub_s, fleet, usv_ids=[1, 2, 3], stale_after_s=1e6, log_interval_s=60.0)
    accepted: list[tuple[int, int]] = []
    view.add_listener(lambda k, raw, t, st, r: accepted.append((st.usv_id, st.seq)) if st is not None else None)
    # the same samples ingested in process, in publishing order: what the view must count
    ref = FleetView(None, fleet, usv_ids=[1, 2, 3], stale_after_s=1e6, log_interval_s=60.0)
    pubs = {
        uid: pub_s.declare_publisher(
            us.usv_state_key(fleet, uid),
            encoding=zenoh.Encoding(us.ENCODING),
            congestion_control=zenoh.CongestionControl.BLOCK,  # no drops: every sample must arrive
        )
        for uid in (1, 2, 3)
    }
    rng = random.Random(4)
    good_t = {1: 0.0, 2: 0.0, 3: 0.0}
    sent_good: list[tuple[int, int]] = []
    try:
        for p in pubs.values():
            _wait_matching(p)
        seq = 0
        for i in range(n_bad):
            if i % every == 0:
                uid = rng.randint(1, 3)
                seq += 1
                good_t[uid] += 0.01
                pubs[uid].put(us.encode(_state(uid, t=good_t[uid], seq=seq)))
                assert ref.ingest(us.usv_state_key(fleet, uid), us.encode(_state(uid, t=good_t[uid], seq=seq))) is None
                sent_good.append((uid, seq))
            key, raw = _malformed(rng, fleet, good_t)
            pub_s.put(key, raw, congestion_control=zenoh.CongestionControl.BLOCK)
            assert ref.ingest(key, raw) is not None
        total = n_bad + len(sent_good)
        assert _wait(lambda: view.counters()["received"] >= total, 30.0), view.counters()
        c = view.counters()
        assert c["received"] == total
        assert c["accepted"] == len(sent_good), c
        assert c["rejected"] == n_bad, c
        assert sum(v for k, v in c.items() if k.startswith("rejected_")) == n_bad
        # reason by reason as in process (seed 4: json 2139, schema 2231, invalid 3497, key 691,
        # features 754, out_of_order 688): Zenoh delivered, in order, exactly what was published
        assert c == ref.counters(), (c, ref.counters())
        for reason in ("json", "schema", "invalid", "key", "features", "out_of_order"):
            assert c[f"rejected_{reason}"] > 0, reason  # every rule exercised
        assert accepted == sent_good  # every good sample, in order
        s = view.snapshot()
        assert s.available.all()
        assert s.t_s.tolist() == [good_t[1], good_t[2], good_t[3]]
    finally:
        for p in pubs.values():
            p.undeclare()
        view.close()


@pytest.mark.integration
def test_fleet_command_prints_the_view(capsys: pytest.CaptureFixture[str]) -> None:
    from cduuf_mav.commands.fleet import format_table, main

    port, fleet = 21105, "fv-cmd"
    pub_s = open_session(ZenohOptions.loopback(port))
    emu = UsvEmulator(load_scenario("paper-circles"), pub_s, fleet=fleet, rate_hz=20.0)
    try:
        emu.start()
        assert main(["--fleet", fleet, "--count", "2", "--period", "0.7", "--json",
                     "--zenoh-connect", f"tcp/127.0.0.1:{port}", "--zenoh-listen", "tcp/127.0.0.1:0"]) == 0
        lines = capsys.readouterr().out.strip().splitlines()
        last = json.loads(lines[-1])
        assert [u["usv_id"] for u in last["usvs"]] == [1, 2, 3, 4, 5]
        assert all(u["available"] for u in last["usvs"])
    finally:
        emu.stop()
        pub_s.close()
    v = FleetView(None, "t", usv_ids=[1, 2])
    v.ingest(us.usv_state_key("t", 1), us.encode(_state(1)))
    text = format_table(v.snapshot())
    assert "available" in text and "stale" in text and "1 accepted" in text
    assert main(["--fleet", "bad/name"]) == 2
