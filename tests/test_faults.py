"""Fault injection (``cduuf_mav/faults``, ``cduuf up --faults``) and ground truth (``cduuf_mav/truth.py``).

Counts are exact: each expectation is computed from the same seeded generator the proxy uses
(``stream_seed``, ``DRAWS_PER_DATAGRAM`` draws per datagram), never a loose bound. Timing is
checked as logic (no copy released before its release time, release = arrival + the drawn
delay), never against a wall-clock bound, so the tests pass beside CPU burners. Ports
25000-25999 only (unit tests 25100-25199, the end-to-end run 25000-25064)."""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cduuf_mav.faults.model import (
    DRAWS_PER_DATAGRAM,
    Blackouts,
    DatagramModel,
    StreamModel,
    jitter_s,
    stream_seed,
)
from cduuf_mav.faults.profile import Impairment, ProfileError, load_profile, profile_from_dict, profiles_dir
from cduuf_mav.faults.proxy import ProxyLoop
from cduuf_mav.truth import TruthWriter, read_truth, separation_report
from gcs_procs import PY, describe, run_up

HOST = "127.0.0.1"


# ---- profiles -----------------------------------------------------------------------------------
@pytest.mark.parametrize("doc, field", [
    ({"mavlink": {"loss": 1.5}}, "mavlink.loss"),
    ({"mavlink": {"to_gcs": {"delay_ms": -1}}}, "mavlink.to_gcs.delay_ms"),
    ({"mavlink": {"jitter": "pareto"}}, "mavlink.jitter"),
    ({"mavlink": {"blackouts": [[3.0, 2.0]]}}, "mavlink.blackouts[0]"),
    ({"mavlink": {"blackouts": [[1.0]]}}, "mavlink.blackouts[0]"),
    ({"mavlink": {"uav": {"3": {"from_gcs": {"duplicate": "x"}}}}}, "mavlink.uav.3.from_gcs.duplicate"),
    ({"mavlink": {"lost": 0.1}}, "mavlink.lost"),
    ({"zenoh": {"duplicate": 0.1}}, "zenoh.duplicate"),
    ({"zenoh": {"fifo": 1}}, "zenoh.fifo"),
    ({"zenoh": {"loss": 1.0}}, "zenoh.loss"),
    ({"zenoh": {"uav": {}}}, "zenoh.uav"),
    ({"seed": -1}, "seed"),
    ({"clock": "wall"}, "clock"),
    ({"process": [{"target": "gcs", "action": "stop", "at_s": 6}]}, "process[0].for_s"),
    ({"process": [{"target": "sitl", "action": "restart", "at_s": 6}]}, "process[0].action"),
    ({"process": [{"target": "boat", "action": "kill", "at_s": 6}]}, "process[0].target"),
    ({"process": [{"target": "usv", "action": "kill"}]}, "process[0].at_s"),
    ({"nonsense": 1}, "nonsense"),
])
def test_a_bad_profile_is_refused_naming_the_field(doc, field):
    with pytest.raises(ProfileError) as e:
        profile_from_dict(doc)
    assert str(e.value).startswith(field + ":"), str(e.value)


def test_profile_layers_and_the_packaged_profiles():
    p = profile_from_dict({"seed": 3, "mavlink": {"loss": 0.1, "delay_ms": 5, "to_gcs": {"loss": 0.2},
                                                  "uav": {"2": {"delay_ms": 7, "from_gcs": {"loss": 0.3}}}},
                           "zenoh": {"delay_ms": 9, "from_gcs": {"blackouts": [[1, 2]]}}})
    assert p.impairment("mavlink", "to_gcs") == Impairment(loss=0.2, delay_ms=5)
    assert p.impairment("mavlink", "from_gcs", 1) == Impairment(loss=0.1, delay_ms=5)
    assert p.impairment("mavlink", "to_gcs", 2) == Impairment(loss=0.2, delay_ms=7)
    assert p.impairment("mavlink", "from_gcs", 2) == Impairment(loss=0.3, delay_ms=7)
    assert p.impairment("zenoh", "from_gcs") == Impairment(delay_ms=9, blackouts=((1.0, 2.0),))
    # fifo on zenoh: the UDP path's datagrams keep their order (the TCP stream always does)
    z = profile_from_dict({"zenoh": {"delay_ms": 100, "jitter_ms": 25, "fifo": True}})
    assert z.impairment("zenoh", "to_gcs") == Impairment(delay_ms=100, jitter_ms=25, fifo=True)
    assert load_profile("delay100-fifo").impairment("zenoh", "to_gcs").fifo
    assert load_profile("delay100-fifo").impairment("mavlink", "from_gcs", 3).fifo
    names = sorted(q.stem for q in profiles_dir().glob("*.toml"))
    for n in ("none", "loss5", "loss20-delay50", "delay100", "loss40", "delay300", "gcs-stop", "usv-kill", "mild", "delay100-fifo", "gcs-kill"):
        assert n in names
        load_profile(n)
    assert load_profile("gcs-stop").process[0].for_s == 2.0


# ---- the datagram model -------------------------------------------------------------------------
def _draws(seed: int, link: str, direction: str, n: int) -> list[list[float]]:
    rng = random.Random(stream_seed(seed, link, direction))
    return [[rng.random() for _ in range(DRAWS_PER_DATAGRAM)] for _ in range(n)]


def test_datagram_model_drops_and_duplicates_exactly_what_the_generator_says():
    imp = Impairment(loss=0.2, duplicate=0.1)
    m = DatagramModel(imp, stream_seed(11, "uav1", "to_gcs"))
    out = [m.decide(0.001 * k) for k in range(1000)]
    u = _draws(11, "uav1", "to_gcs", 1000)
    lost = [d[0] < 0.2 for d in u]
    dup = [not lost_k and d[1] < 0.1 for lost_k, d in zip(lost, u)]
    assert [len(o) for o in out] == [0 if lk else (2 if dk else 1) for lk, dk in zip(lost, dup)]
    assert m.counters.dropped == sum(lost) and m.counters.duplicated == sum(dup)
    assert 150 < sum(lost) < 250  # the generator is not degenerate


def test_datagram_model_delay_is_the_drawn_delay_and_never_negative():
    imp = Impairment(delay_ms=20, jitter_ms=30, jitter="normal", reorder=0.2, reorder_ms=15)
    m = DatagramModel(imp, stream_seed(5, "uav2", "from_gcs"))
    u = _draws(5, "uav2", "from_gcs", 500)
    for k in range(500):
        t = 10.0 + 0.02 * k
        (r,) = m.decide(t)
        want = 0.020 + jitter_s(imp, u[k][3]) + (0.015 if u[k][2] < 0.2 else 0.0)
        assert r == pytest.approx(t + max(0.0, want), abs=1e-12)
        assert r >= t
    assert m.counters.reordered == sum(d[2] < 0.2 for d in u)
    # normal jitter: clipped at 3 sigma; uniform: within +-jitter_ms
    assert all(abs(jitter_s(imp, x)) <= 0.090 + 1e-12 for x in (0.0, 1e-9, 0.5, 1 - 1e-9))
    uni = Impairment(jitter_ms=10, jitter="uniform")
    assert jitter_s(uni, 0.0) == pytest.approx(-0.010) and jitter_s(uni, 0.75) == pytest.approx(0.005)


def test_fifo_keeps_the_order_whatever_the_jitter():
    m = DatagramModel(Impairment(delay_ms=50, jitter_ms=40, fifo=True), 3)
    rel = [m.decide(0.01 * k)[0] for k in range(300)]
    assert rel == sorted(rel)
    m2 = DatagramModel(Impairment(delay_ms=50, jitter_ms=40), 3)
    rel2 = [m2.decide(0.01 * k)[0] for k in range(300)]
    assert rel2 != sorted(rel2)  # jitter 40 ms >> 10 ms spacing: released by release time, reordered


def test_blackout_drops_everything_within_it_and_only_once_armed():
    b = Blackouts([(1.0, 2.0)])
    m = DatagramModel(Impairment(blackouts=((1.0, 2.0),)), 1, b)
    assert all(m.decide(1.0 + 0.01 * k) for k in range(100))  # offset unknown: mission not started
    b.set_offset(100.0)  # profile time 0 = proxy time 100
    arrivals = [100.0 + 0.005 * k for k in range(600)]  # profile time 0 .. 3 s
    kept = [bool(m.decide(t)) for t in arrivals]
    assert kept == [not (1.0 <= t - 100.0 < 2.0) for t in arrivals]
    assert m.counters.dropped_blackout == sum(not k for k in kept) == 200
    # a copy released inside the window is lost too (it is on the wire while the link is down)
    b2 = Blackouts([(1.0, 2.0)], offset_s=0.0)
    m2 = DatagramModel(Impairment(delay_ms=500), 1, b2)
    assert m2.decide(0.4) == [pytest.approx(0.9)] and m2.decide(0.6) == [] and m2.decide(1.6) == []


# ---- the stream model ---------------------------------------------------------------------------
def test_stream_model_keeps_order_and_stalls_as_tcp_backs_off():
    imp = Impairment(loss=0.3, delay_ms=10, jitter_ms=8, rto_ms=200, max_backoffs=4)
    seed = stream_seed(9, "zenoh", "to_gcs#0")
    m = StreamModel(imp, seed)
    rng = random.Random(seed)
    last = -1.0
    for k in range(400):
        t = 0.01 * k
        r = m.decide(t, 100)
        want = t + max(0.0, 0.010 + jitter_s(imp, rng.random()))
        if want <= last:  # queued behind held data: goes out with it, no loss draw
            want = last
        else:
            n = 0
            while n < 4 and rng.random() < 0.3:
                want += 0.2 * 2**n
                n += 1
        assert r == pytest.approx(want, abs=1e-9) and r >= last and r >= t
        last = r
    c = m.counters
    assert c.stalls > 5 and c.coalesced > 100 and c.chunks == 400 and c.bytes == 40_000
    assert last < 4.0 + 0.2 * 2**4  # coalescing: the stream does not fall behind without end
    # a blackout holds the stream until the first backed-off retransmission after it
    b = StreamModel(Impairment(rto_ms=200, blackouts=((1.0, 2.0),)), 1, Blackouts([(1.0, 2.0)], offset_s=0.0))
    assert b.decide(0.5, 10) == 0.5
    assert b.decide(1.1, 10) == pytest.approx(1.1 + 0.2 + 0.4 + 0.8)  # 1.3, 1.7 still dark; 2.5
    assert b.decide(1.2, 10) == pytest.approx(2.5)  # written while held: goes out with it
    assert b.decide(2.6, 10) == 2.6
    assert b.decide(3.0, 10) == 3.0


# ---- the proxies on loopback --------------------------------------------------------------------
class _Sink:
    """A UDP socket read by a thread; ``got`` holds (monotonic time, payload)."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.sock.bind((HOST, port))
        self.sock.settimeout(0.2)
        self.got: list[tuple[float, bytes, tuple[str, int]]] = []
        self._stop = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
            except (TimeoutError, OSError):
                continue
            self.got.append((time.monotonic(), data, addr))

    def close(self) -> None:
        self._stop.set()
        self.t.join(2)
        self.sock.close()


def _wait(pred, timeout_s: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def test_udp_proxy_forwards_exactly_the_seeded_decisions_both_ways():
    seed = 424242
    n = 1000
    imp_up = Impairment(loss=0.2, duplicate=0.1, delay_ms=3, jitter_ms=1)
    imp_down = Impairment(loss=0.3)
    loop = ProxyLoop(trace=True)
    gcs, emu = _Sink(25100), _Sink(25101)
    try:
        link = loop.add_udp_link("uav1", (HOST, 25102), (HOST, 25100), imp_up, imp_down, seed)
        loop.start()
        sent_at: dict[int, float] = {}
        emu_sock = emu.sock
        for k in range(n):  # from the emulator's own socket, so the proxy learns its address
            while link.models["to_gcs"].counters.received < k - 100:  # pace: never overflow a buffer
                time.sleep(0.001)
            sent_at[k] = time.monotonic()
            emu_sock.sendto(b"%06d" % k, (HOST, 25102))
        u = _draws(seed, "uav1", "to_gcs", n)
        lost = [d[0] < 0.2 for d in u]
        dups = sum(1 for lk, d in zip(lost, u) if not lk and d[1] < 0.1)
        want = n - sum(lost) + dups
        assert _wait(lambda: len(gcs.got) >= want), (len(gcs.got), want)
        time.sleep(0.1)  # nothing more may come
        c = link.models["to_gcs"].counters
        assert len(gcs.got) == want and c.forwarded == want and c.dropped == sum(lost) and c.duplicated == dups
        assert c.received == n
        got_ids = sorted(int(d) for _, d, _ in gcs.got)
        expect_ids = sorted([k for k in range(n) if not lost[k]] + [k for k in range(n) if not lost[k] and u[k][1] < 0.1])
        assert got_ids == expect_ids
        # no copy was released before its release time, and none reached the sink before its drawn delay
        for row in loop.trace or ():
            assert row.t_sent >= row.t_release >= row.t_arrival
        for t_rx, d, addr in gcs.got:
            assert t_rx >= sent_at[int(d)]  # delay 3 ms - 3 sigma (1 ms) > 0: never before it was sent
            assert addr == (HOST, link.gcs_side_port)  # the ground station hears the proxy
        # the answers: the ground station replies to the proxy, which relays to the emulator's address
        for k in range(300):
            gcs.sock.sendto(b"r%05d" % k, (HOST, link.gcs_side_port))
            if k % 50 == 49:
                _wait(lambda: link.models["from_gcs"].counters.received >= k - 10)
        ud = _draws(seed, "uav1", "from_gcs", 300)
        want_down = sum(1 for d in ud if d[0] >= 0.3)
        assert _wait(lambda: len(emu.got) >= want_down)
        time.sleep(0.1)
        assert len(emu.got) == want_down and all(a == (HOST, 25102) for _, _, a in emu.got)
    finally:
        loop.stop()
        gcs.close()
        emu.close()


def test_udp_blackout_now_drops_everything():
    loop = ProxyLoop()
    gcs = _Sink(25110)
    try:
        link = loop.add_udp_link("uav1", (HOST, 25112), (HOST, 25110), Impairment(blackouts=((0.0, 1e6),)), Impairment(), 1)
        loop.set_time_base(time.monotonic() - 1.0)  # profile time 1 s now: inside the window
        loop.start()
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for k in range(200):
            s.sendto(b"x%d" % k, (HOST, 25112))
        s.close()
        assert _wait(lambda: link.models["to_gcs"].counters.received == 200)
        time.sleep(0.05)
        assert gcs.got == [] and link.models["to_gcs"].counters.dropped_blackout == 200
    finally:
        loop.stop()
        gcs.close()


def test_tcp_proxy_keeps_every_byte_in_order_under_stalls_and_jitter():
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind((HOST, 25120))
    srv.listen(1)
    loop = ProxyLoop(trace=True)
    imp = Impairment(loss=0.3, delay_ms=5, jitter_ms=5, rto_ms=10, max_backoffs=3)
    seed = 2
    for d in ("to_gcs#0", "from_gcs#0"):  # seed 2: each direction's first chunk (never coalesced) is lost once
        r = random.Random(stream_seed(seed, "zenoh", d))
        r.random()  # its jitter
        assert r.random() < 0.3
    px = loop.add_tcp_proxy("zenoh", (HOST, 0), (HOST, 25120), imp, imp, seed)
    loop.start()
    rng = random.Random(1)
    up = bytes(rng.getrandbits(8) for _ in range(150_000))
    down = bytes(rng.getrandbits(8) for _ in range(60_000))
    got: dict[str, bytes] = {}
    try:
        c = socket.create_connection((HOST, px.port), timeout=10)
        srv.settimeout(10)
        s, _ = srv.accept()

        def send(sock: socket.socket, data: bytes) -> None:
            r = random.Random(len(data))
            k = 0
            while k < len(data):
                n = r.randint(1, 4000)
                sock.sendall(data[k:k + n])
                k += n
                if r.random() < 0.2:
                    time.sleep(0.001)
            sock.shutdown(socket.SHUT_WR)

        def recv(sock: socket.socket, key: str) -> None:
            sock.settimeout(60)
            buf = bytearray()
            while True:
                d = sock.recv(65536)
                if not d:
                    break
                buf += d
            got[key] = bytes(buf)

        th = [threading.Thread(target=send, args=(c, up)), threading.Thread(target=send, args=(s, down)),
              threading.Thread(target=recv, args=(s, "up")), threading.Thread(target=recv, args=(c, "down"))]
        for t in th:
            t.start()
        for t in th:
            t.join(90)
        assert got.get("up") == up and got.get("down") == down
        cnt = px.counters()
        for d, data in (("to_gcs", up), ("from_gcs", down)):
            assert cnt[d]["stalls"] >= 1 and cnt[d]["bytes"] == len(data) == cnt[d]["forwarded_bytes"]
            rows = [r for r in loop.trace or () if r.direction == d]
            assert all(b.t_release >= a.t_release for a, b in zip(rows, rows[1:]))  # order kept
            assert all(r.t_sent >= r.t_release >= r.t_arrival for r in rows)
            # the proxy applied the model exactly: the same arrivals through a fresh model give the same releases
            m = StreamModel(imp, stream_seed(seed, "zenoh", d + "#0"))
            assert [m.decide(r.t_arrival, r.nbytes) for r in rows] == [r.t_release for r in rows]
        c.close()
        s.close()
    finally:
        loop.stop()
        srv.close()


# ---- ground truth -------------------------------------------------------------------------------
def test_truth_file_round_trip_and_separation(tmp_path):
    p = tmp_path / "truth.csv"
    w = TruthWriter(p, [1, 2, 3])
    t = np.arange(0.0, 2.0, 0.02)
    for k, tk in enumerate(t):  # UAV 2 passes UAV 1 at 0.6 m at t = 1.0 s; UAV 3 far away
        w.write(1000.0 + tk, tk, [(0.0, 0.0, 10.0), (tk - 1.0, 0.6, 10.0), (50.0, 0.0, 10.0)])
        if k == 10:
            w.flush()
    w.close()
    with p.open("a") as fh:
        fh.write("1002.000000,2.0,0.0,0.0")  # a line cut by kill -9
    tr = read_truth(p)
    assert tr.ids == (1, 2, 3) and len(tr) == len(t) and tr.skipped_lines == 1
    rep = separation_report(tr, 1.0, epoch_unix_s=1000.0)
    assert rep["min_distance_m"] == pytest.approx(0.6) and rep["pair"] == [1, 2] and rep["t_s"] == pytest.approx(1.0)
    below = int(np.sum(np.hypot(t - 1.0, 0.6) < 1.0))
    assert rep["samples_below_d_min"] == below and rep["first_below_d_min"]["pair"] == [1, 2]
    assert rep["time_below_d_min_s"] == pytest.approx(below * 0.02, abs=1e-6)
    early = separation_report(tr, 1.0, epoch_unix_s=1000.0, window_s=(0.0, 0.19))
    assert early["samples"] == 10 and early["samples_below_d_min"] == 0 and early["min_distance_m"] > 1.0
    # a restarted writer appends without a second header on reading
    w2 = TruthWriter(p, [1, 2, 3])
    w2.write(2000.0, 0.0, [(0, 0, 0)] * 3)
    w2.close()
    assert len(read_truth(p)) == len(t) + 1


def test_the_uav_emulator_writes_its_integrator_state(tmp_path):
    from sitl.host import Host, UavConfig

    host = Host(100.0)
    try:
        for i in range(2):
            host.add_uav(UavConfig(instance=i, api_remote_base=25150, api_local_base=25160, gcs_port=0,
                                   position_enu_m=(5.0 * i, 0.0, 20.0)))
        host.record_truth(str(tmp_path / "t.csv"), 50.0)
        host.start()
        assert _wait(lambda: host.truth is not None and host.truth.rows >= 20, 30.0)
    finally:
        host.stop()
    tr = read_truth(tmp_path / "t.csv")
    assert tr.ids == (1, 2) and len(tr) >= 20
    # one row at (or, on a late loop, after) each 20 ms due time of the vehicle clock, never two
    slots = np.floor(tr.t_src_s / 0.02 + 1e-9)
    assert np.all(np.diff(slots) >= 1)
    assert np.allclose(tr.t_unix_s - tr.t_src_s, tr.t_unix_s[0] - tr.t_src_s[0], atol=1e-5)  # one clock mapping
    assert np.allclose(tr.position_enu_m[-1, 1], (5.0, 0.0, 20.0), atol=0.05)  # holding at its start


# ---- process faults ------------------------------------------------------------------------------
def _state(pid: int) -> str:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


def test_process_faults_stop_continue_and_kill(tmp_path):
    from cduuf_mav.commands.up import Child, _fire
    from cduuf_mav.faults.profile import ProcessFault

    c = Child("usv", [sys.executable, "-c", "import time; time.sleep(60)"], tmp_path / "x.log")
    try:
        sched: list = []
        procs: dict[str, Child | None] = {"usv": c}
        ev = _fire("act", ProcessFault("usv", "stop", 0.0, 0.5), procs, [c], tmp_path, time.time() - 6.0, sched)
        assert ev["action"] == "SIGSTOP" and ev["t_s"] == pytest.approx(6.0, abs=0.5) and len(sched) == 1
        assert _wait(lambda: _state(c.pid) == "T", 5)
        _fire(sched[0][2], sched[0][3], procs, [c], tmp_path, None, [])
        assert _wait(lambda: _state(c.pid) in ("S", "R"), 5)
        ev = _fire("act", ProcessFault("usv", "kill", 1.0), procs, [c], tmp_path, None, [])
        assert ev["action"] == "SIGKILL" and c.injected
        assert c.proc.wait(5) == -signal.SIGKILL
        ev = _fire("act", ProcessFault("usv", "kill", 2.0), procs, [c], tmp_path, None, [])
        assert ev["note"] == "not running: skipped"
        # restart: killed, then the same command again after for_s
        c2 = Child("usv", [sys.executable, "-c", "import time; time.sleep(60)"], tmp_path / "y.log")
        children = [c, c2]
        procs["usv"] = c2
        sched = []
        ev = _fire("act", ProcessFault("usv", "restart", 3.0, 0.2), procs, children, tmp_path, None, sched)
        assert ev["action"] == "SIGKILL" and ev["restart_after_s"] == 0.2 and c2.injected and sched[0][2] == "again"
        ev = _fire("again", sched[0][3], procs, children, tmp_path, None, [])
        new = procs["usv"]
        assert new is not None and new is not c2 and new.alive() and new.argv == c2.argv and ev["pid"] == new.pid
        assert (tmp_path / f"{new.name}.log").exists() and len(children) == 3
    finally:
        for x in locals().get("children", [c]):
            x.stop(1.0)


def test_up_refuses_a_bad_profile_before_starting_anything(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[mavlink]\nloss = 2\n")
    res = subprocess.run([sys.executable, "-m", "cduuf_mav.cli", "up", "--faults", str(bad), "--out", str(tmp_path / "r"),
                          "--api-port-base", "25170", "--api-local-base", "25180", "--zenoh-port", "25190"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "mavlink.loss: must be a finite number in [0, 1], got 2" in res.stderr, res.stderr
    assert not (tmp_path / "r").exists()


# ---- end to end ----------------------------------------------------------------------------------
@pytest.mark.integration
@pytest.mark.timeout(180)
def test_up_with_a_mild_profile_judges_the_run_on_the_truth(tmp_path):
    out = tmp_path / "run"
    res, wall, left = run_up(out, 25000, "t12faultsmild", "--faults", "mild", "--fault-port-base", "25060",
                             "--no-figures", "--no-record", "--quiet", "--time-limit", "25", timeout_s=150)
    assert not left, f"orphans: {describe(left)}"
    s = json.loads((out / "summary.json").read_text())
    tr = s["truth"]
    assert (out / "truth_uav.csv").stat().st_size > 10_000 and (out / "truth_usv.csv").exists()
    assert tr["samples"] > 500 and tr["rate_hz"] == pytest.approx(50.0, rel=0.02)
    assert isinstance(tr["min_distance_m"], float) and tr["pair"] and "samples_below_d_min" in tr
    assert s["verdict"]["basis"] == "truth" and "verdict_gcs" in s
    assert res.returncode == (0 if s["verdict"]["ok"] else 1), res.stderr[-2000:]
    assert (tr["min_distance_m"] >= s["d_min_m"]) or not s["verdict"]["ok"]
    # every link went through the proxies: MAVLink both ways, the USVs' Zenoh samples
    tot = s["faults"]["totals"]
    assert tot["mavlink.to_gcs"]["forwarded"] > 1000 and tot["mavlink.from_gcs"]["forwarded"] > 100
    assert tot["mavlink.to_gcs"]["dropped"] > 0 and tot["zenoh.to_gcs"]["forwarded_bytes"] > 0  # the session and declarations
    # the default transport is tcp+udp: the USV states ride Zenoh's UDP link, through its own proxy
    udp = tot["zenoh-udp.to_gcs"]
    assert udp["forwarded"] > 500 and udp["dropped"] == 0 and udp["delayed"] > 500  # mild: 10 ms, no Zenoh loss
    faults = json.loads((out / "faults.json").read_text())
    assert faults["profile"] == "mild" and faults["seed"] == 7
    assert set(faults["links"]) >= {"uav1", "uav5", "zenoh", "zenoh-udp"}
    assert "truth: min inter-UAV distance" in res.stdout and "verdict on the emulators' truth" in res.stdout
    assert os.path.exists(out / "logs" / "faults.log")


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_up_leaves_a_dead_ground_stations_fleet_to_its_failsafe_and_rebuilds_the_run(tmp_path):
    """The ground station killed (SIGKILL, a process fault) at mission t = 6 s: ``cduuf up`` says
    so, leaves the vehicles to their own failsafe for --failsafe-grace before stopping them (the
    truth goes on past the last tick), rebuilds the run folder from the recording (at most the
    last flush, half a second, is lost), judges it on the truth and exits 1 naming the death."""
    prof = tmp_path / "kill.toml"
    prof.write_text('description = "gcs killed"\nseed = 1\n\n[[process]]\ntarget = "gcs"\naction = "kill"\nat_s = 6.0\n')
    out = tmp_path / "run"
    res, wall, left = run_up(out, 25200, "t12faultsgcskill", "--faults", str(prof), "--fault-port-base", "25260",
                             "--no-figures", "--quiet", "--failsafe-grace", "2", timeout_s=150)
    assert not left, f"orphans: {describe(left)}"
    assert res.returncode == 1, res.stderr[-2000:]
    assert "the ground station died (code -9)" in res.stderr and "left to their own failsafe" in res.stderr, res.stderr[-2000:]
    assert "run folder rebuilt from the recording" in res.stderr, res.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    rb = s["rebuilt"]
    assert rb["damaged"] is True and rb["ticks"] == s["n_ticks"] > 0  # how many: whatever the machine ticked
    # the kill came at t = 6 s (the profile's mission clock): the rebuilt ticks reach at least 1 s before it
    assert 5.0 <= rb["last_tick_t_s"] <= 6.6, rb
    assert s["gcs"]["end_reason"] == "ground station died" and s["gcs"]["exit_code"] == -9
    # judged on the truth through the grace: the vehicles' own failsafe flew on after the last tick
    assert s["truth"]["covers_s"][1] >= rb["last_tick_t_s"] + 1.0, (s["truth"]["covers_s"], rb)
    assert s["verdict"]["basis"] == "truth" and not s["verdict"]["ok"]
    assert any("not down (ground station died)" in r for r in s["verdict"]["reasons"]), s["verdict"]
    last = [ln for ln in res.stderr.splitlines() if ln.startswith("cduuf up: FAILED:")]
    assert last and "the ground station died (code -9)" in last[-1], res.stderr[-2000:]
    # the one command that rebuilds it by hand gives the same trajectory
    again = subprocess.run(PY + ["replay", str(out / "recording"), "--as-recorded", "--out", str(tmp_path / "again"),
                                 "--no-figures"], capture_output=True, text=True, timeout=120)
    assert again.returncode == 3, again.stderr  # damaged: the writer died
    assert (tmp_path / "again" / "trajectory.csv").read_bytes() == (out / "trajectory.csv").read_bytes()
