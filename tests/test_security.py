"""Issue 13, parts 1 and 2: MAVLink 2 signing on every ground-station <-> vehicle link, and the
binding of each end to the other (docs/security.md).

- the signed decode path against pymavlink's own signing (the signed encoder and signing a frame
  byte for byte: tests/test_mavlink_wire.py);
- the receiving rules (signature, per-stream timestamps: a replayed frame, a stale new stream,
  a future frame; PX4's unsigned exceptions), the key files (mode, length, never shown);
- the emulator as PX4 with signing on, and its binding to one ground station; the ground
  station's link bound to its vehicle's address and system id; the keep-alive's signed
  setpoints (its key never on a command line); ``cduuf bridge``'s signing; ``replay --live``;
- start-up refusals: a wrong key, an unsigned vehicle, a key file others can read, MAVSDK;
- the issue's attack table replayed against one running ``cduuf up`` (signed by default): nothing
  changes the flight, every attempt is counted, all UAVs land.

Ports 27000-27999 only.
"""

from __future__ import annotations

import json
import os
import random
import socket
import stat
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as ml

from cduuf_mav.mavlink_wire.telemetry import LOCAL_POSITION_NED
from cduuf_mav.signing import (
    LINK_ID_GCS,
    LINK_ID_KEEPALIVE,
    LINK_ID_REPLAY,
    MAVLINK_EPOCH_UNIX_S,
    TICKS_PER_S,
    WINDOW_TICKS,
    SigningClock,
    SigningKey,
    SigningKeyError,
    Verifier,
    install_signing,
    load_key,
    new_key_file,
)
from cduuf_mav.vehicle_link.pymavlink_link import PymavlinkLink
from gcs_procs import PY, describe, reap, start_up, wait_gone

pytestmark = pytest.mark.timeout(240)


def _key(seed: int = 0) -> SigningKey:
    return SigningKey(random.Random(seed).randbytes(32))


def _mav(sysid: int, compid: int, key: SigningKey | None = None, link_id: int = 0, ts: int | None = None) -> ml.MAVLink:
    """A pymavlink packer; with ``key``, pymavlink's own signing at timestamp ``ts``."""
    m = ml.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        m.signing.secret_key = key.secret
        m.signing.sign_outgoing = True
        m.signing.link_id = link_id
        m.signing.timestamp = ts if ts is not None else int((time.time() - MAVLINK_EPOCH_UNIX_S) * TICKS_PER_S)
    return m


def _udp(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.settimeout(0.2)
    return s


# ---- wire format: byte for byte against pymavlink ------------------------------------------------

def test_signed_local_position_decode_equals_pymavlinks_parse():
    key = _key(3)
    rng = random.Random(5)
    clock = SigningClock()
    for _ in range(100):
        vals = [rng.uniform(-100, 100) for _ in range(6)]
        if rng.random() < 0.3:
            vals[5] = 0.0  # MAVLink 2 trims trailing zero bytes
        boot = rng.randrange(1 << 32)
        m = _mav(3, 1)
        install_signing(m, key, clock, 0)
        frame = ml.MAVLink_local_position_ned_message(boot, *vals).pack(m)
        assert Verifier(key, SigningClock()).check(frame) is None
        assert LOCAL_POSITION_NED.decode(frame) is None  # the unsigned fast path refuses it
        got = LOCAL_POSITION_NED.decode(frame, True)
        ref = ml.MAVLink(None).decode(bytearray(frame))
        assert got is not None and got == (3, 1, (ref.time_boot_ms, ref.x, ref.y, ref.z, ref.vx, ref.vy, ref.vz))


def test_frames_signed_here_pass_pymavlinks_check_and_back():
    key = _key(4)
    ours = _mav(1, 1)
    install_signing(ours, key, SigningClock(), 0)
    theirs = ml.MAVLink(None)
    theirs.signing.secret_key = key.secret  # pymavlink verifies what it decodes
    for k in range(5):
        frame = ml.MAVLink_heartbeat_message(2, 12, 0, k, 4, 3).pack(ours)
        assert theirs.decode(bytearray(frame)).custom_mode == k
    assert theirs.signing.goodsig_count == 5 and theirs.signing.badsig_count == 0
    ver = Verifier(key, SigningClock())
    m = _mav(245, 190, key, 1)  # mavutil.setup_signing's way: a timestamp from the clock
    for k in range(5):
        assert ver.check(ml.MAVLink_heartbeat_message(6, 8, 0, k, 4, 3).pack(m)) is None
    assert ver.counts["signed_ok"] == 5


# ---- the receiving rules -------------------------------------------------------------------------

def test_verifier_timestamp_rules():
    key = _key(5)
    now = [1.7e9]
    clock = SigningClock(lambda: now[0])
    ver = Verifier(key, clock)
    t_now = int((now[0] - MAVLINK_EPOCH_UNIX_S) * TICKS_PER_S)
    hb = ml.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)

    def frame(ts: int, sysid: int = 245, link_id: int = 1, k: SigningKey = key) -> bytes:
        return hb.pack(_mav(sysid, 190, k, link_id, ts))

    f1 = frame(t_now)
    assert ver.check(f1) is None
    assert ver.check(f1) == "replayed"  # the same bytes again
    assert ver.check(frame(t_now - 1)) == "replayed"  # anything not newer on that stream
    assert ver.check(frame(t_now + 5)) is None
    # another link id is another stream, with its own timestamps
    assert ver.check(frame(t_now, link_id=2)) is None
    # a new stream more than a minute behind: refused; within the minute but before our start
    # minus the grace: refused too (a recording cannot be replayed into a restarted receiver)
    assert ver.check(frame(t_now - WINDOW_TICKS - 1, sysid=7)) == "old_stream"
    assert ver.check(frame(t_now - 6 * TICKS_PER_S, sysid=8)) == "old_stream"
    assert ver.check(frame(t_now - 2 * TICKS_PER_S, sysid=9)) is None  # in flight across our start
    # more than a minute ahead: refused (and it does not move our clock)
    assert ver.check(frame(t_now + WINDOW_TICKS + 10 * TICKS_PER_S, sysid=10)) == "future"
    # a forged frame (another key) with a high timestamp does not poison the stream
    assert ver.check(frame(t_now + 1000, k=_key(99))) == "bad_signature"
    assert ver.check(frame(t_now + 6)) is None
    # a flipped bit anywhere: refused
    bad = bytearray(frame(t_now + 7))
    bad[12] ^= 0x04
    assert ver.check(bytes(bad)) == "bad_signature"
    # our sending clock went past the newest accepted timestamp (the specification's rule)
    assert clock.next() > t_now + 6
    assert ver.counts == {"signed_ok": 5, "unsigned_allowed": 0, "reordered_ok": 0, "unsigned": 0, "bad_signature": 2,
                          "replayed": 2, "old_stream": 2, "future": 1}


def test_verifier_reorder_window_accepts_each_timestamp_once():
    """The ground station's links: a frame overtaken by a newer one (jitter) is still read,
    once; the same bytes again, or anything older than the window, are refused."""
    key = _key(8)
    now = [1.7e9]
    ver = Verifier(key, SigningClock(lambda: now[0]), reorder_window_s=0.5)
    t = int((now[0] - MAVLINK_EPOCH_UNIX_S) * TICKS_PER_S)
    hb = ml.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    f = {d: hb.pack(_mav(1, 1, key, 0, t + d)) for d in (0, 10, 20, -60000)}
    assert ver.check(f[20]) is None
    assert ver.check(f[0]) is None and ver.check(f[10]) is None  # overtaken, then arrived
    assert ver.check(f[0]) == ver.check(f[10]) == ver.check(f[20]) == "replayed"
    assert ver.check(f[-60000]) == "replayed"  # 0.6 s behind the newest: outside the window
    assert ver.counts["reordered_ok"] == 2 and ver.counts["signed_ok"] == 3
    strict = Verifier(key, SigningClock(lambda: now[0]))  # the emulator: PX4's rule
    assert strict.check(f[20]) is None and strict.check(f[10]) == "replayed"


def test_verifier_unsigned_and_px4_exceptions():
    key = _key(6)
    ver = Verifier(key, SigningClock())
    plain = _mav(255, 0)
    assert ver.check(ml.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(plain)) == "unsigned"
    assert ver.check(ml.MAVLink_command_long_message(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0).pack(plain)) == "unsigned"
    v1 = ml.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(plain, force_mavlink1=True)
    assert ver.check(v1) == "unsigned"
    # PX4 accepts these unsigned with signing on (mavlink_sign_control.cpp), also badly signed
    assert ver.check(ml.MAVLink_radio_status_message(200, 190, 80, 70, 60, 0, 0).pack(plain)) is None
    assert ver.check(ml.MAVLink_radio_status_message(200, 190, 80, 70, 60, 0, 0).pack(_mav(3, 68, _key(7), 0))) is None
    assert ver.counts["unsigned"] == 3 and ver.counts["unsigned_allowed"] == 2


def test_signing_clock_is_strictly_increasing_and_follows_the_wall_clock():
    now = [1.7e9]
    c = SigningClock(lambda: now[0])
    a = [c.next() for _ in range(1000)]
    assert all(y > x for x, y in zip(a, a[1:]))
    now[0] -= 3600  # the wall clock stepped back: still increasing
    assert c.next() > a[-1]
    now[0] += 7200
    assert c.next() == int((now[0] - MAVLINK_EPOCH_UNIX_S) * TICKS_PER_S)
    cur = c.current()
    c.observe(cur + 500)  # a peer's newer timestamp, accepted: ours goes past it
    assert c.next() == cur + 501


# ---- key files ------------------------------------------------------------------------------------

def test_key_files(tmp_path):
    p = tmp_path / "fleet.key"
    k = new_key_file(p)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600 and len(p.read_text().strip()) == 64
    assert load_key(p).secret == k.secret
    assert k.secret.hex() not in repr(k) and k.key_id in repr(k) and k.secret.hex() not in str(k)
    with pytest.raises(SigningKeyError, match="exists"):
        new_key_file(p)
    assert new_key_file(p, force=True).secret != k.secret
    raw = new_key_file(tmp_path / "raw.key", "raw")
    assert (tmp_path / "raw.key").stat().st_size == 32 and load_key(tmp_path / "raw.key").secret == raw.secret
    for mode in (0o644, 0o640, 0o604, 0o660):
        os.chmod(p, mode)
        with pytest.raises(SigningKeyError, match=r"group or others .*chmod 600"):
            load_key(p)
    os.chmod(p, 0o600)
    for content in (b"abc", b"00" * 31, b"zz" * 32, b"\x01" * 33):
        bad = tmp_path / "bad.key"
        bad.write_bytes(content)
        os.chmod(bad, 0o600)
        with pytest.raises(SigningKeyError, match="expected 32 raw bytes or 64 hex digits"):
            load_key(bad)
    zero = tmp_path / "zero.key"
    zero.write_text("00" * 32)
    os.chmod(zero, 0o600)
    with pytest.raises(SigningKeyError, match="all-zero"):
        load_key(zero)
    with pytest.raises(SigningKeyError, match="No such file"):
        load_key(tmp_path / "missing.key")
    with pytest.raises(SigningKeyError, match="not a regular file"):
        load_key(tmp_path)
    with pytest.raises(TypeError):  # never pickled (e.g. into a process spec)
        import pickle

        pickle.dumps(k)


def test_keys_command(tmp_path):
    p = tmp_path / "k"
    r = subprocess.run(PY + ["keys", "new", str(p)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "mode 0600" in r.stdout and stat.S_IMODE(p.stat().st_mode) == 0o600
    assert p.read_text().strip() not in r.stdout + r.stderr  # the key is never printed
    r = subprocess.run(PY + ["keys", "new", str(p)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not overwritten" in r.stderr
    os.chmod(p, 0o644)
    r = subprocess.run(PY + ["keys", "check", str(p)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "mode 0644" in r.stderr and "chmod 600" in r.stderr


# ---- the emulator: PX4 with signing on, bound to one ground station ------------------------------

def _host(key: SigningKey | None, port: int, **sec: object):
    from sitl.host import UavConfig, start_uavs

    return start_uavs([UavConfig(instance=0, api_remote_base=port, api_local_base=port + 20, gcs_port=0,
                                 position_enu_m=(0.0, 0.0, 20.0), signing_key=key, **sec)])  # type: ignore[arg-type]


def _setpoint(mav: ml.MAVLink, up_mps2: float, target: int = 1) -> bytes:
    return ml.MAVLink_set_position_target_local_ned_message(0, target, 1, ml.MAV_FRAME_LOCAL_NED, 3135, 0, 0, 0, 0, 0, 0,
                                                            0.0, 0.0, -up_mps2, 0, 0).pack(mav)


def _wait(pred, timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_emulator_with_signing_behaves_as_px4(tmp_path):
    key = _key(10)
    host = _host(key, 27200)
    gcs = _udp(27200)  # where the emulator sends (its API remote)
    try:
        node = host.nodes[0]
        data, addr = gcs.recvfrom(4096)
        assert data[0] == 0xFD and data[2] & 1, "the emulator signs what it sends"
        assert Verifier(key, SigningClock()).check(data) is None
        # unsigned: refused and counted, not answered
        plain = _mav(245, 190)
        arm = ml.MAVLink_command_long_message(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0)
        for _ in range(3):
            gcs.sendto(arm.pack(plain), addr)
        assert _wait(lambda: node.counters["unsigned"] == 3)
        assert node.vehicle.armed
        # signed with another key: refused
        gcs.sendto(arm.pack(_mav(245, 190, _key(11), 1)), addr)
        assert _wait(lambda: node.counters["bad_signature"] == 1) and node.vehicle.armed
        # RADIO_STATUS unsigned: accepted, as PX4 does
        gcs.sendto(ml.MAVLink_radio_status_message(200, 190, 80, 70, 60, 0, 0).pack(_mav(3, 68)), addr)
        assert _wait(lambda: node.verifier is not None and node.verifier.counts["unsigned_allowed"] == 1)
        # correctly signed: obeyed and answered (signed); the same bytes again: refused as replayed
        signer = _mav(245, 190)
        install_signing(signer, key, SigningClock(), LINK_ID_GCS)
        hold = ml.MAVLink_command_long_message(1, 1, 176, 0, 129, 4, 3, 0, 0, 0, 0).pack(signer)
        gcs.sendto(hold, addr)
        assert _wait(lambda: node.counters["commands"] == 1)
        up = _setpoint(signer, 10.0)
        gcs.sendto(up, addr)
        assert _wait(lambda: node.counters["setpoints"] == 1)
        for _ in range(5):
            gcs.sendto(up, addr)
        assert _wait(lambda: node.counters["replayed"] == 5)
        assert node.counters["setpoints"] == 1 and node.counters["commands"] == 1
        assert node.security_counters["signed_ok"] == 2
        assert node.rejects == node.counters["unsigned"] + node.counters["bad_signature"] + node.counters["replayed"] == 9
    finally:
        gcs.close()
        host.stop()


def test_emulator_binding_without_signing():
    """Unsigned, bound (cduuf up's settings): commands and setpoints only from system 245,
    component 190, on the address the link sends to; reads stay open."""
    host = _host(None, 27220, gcs_sysid=245, gcs_compid=190, gcs_address="remote")
    gcs, other = _udp(27220), _udp(27230)
    try:
        node = host.nodes[0]
        _, addr = gcs.recvfrom(4096)
        assert _wait(lambda: node.vehicle.armed)
        attacker = _mav(255, 190)
        for _ in range(4):  # another system id from the ground station's own address
            gcs.sendto(_setpoint(attacker, 10.0), addr)
        assert _wait(lambda: node.counters["foreign_source"] == 4)
        for _ in range(3):  # the ground station's ids from another address
            other.sendto(_setpoint(_mav(245, 190), 10.0), addr)
            other.sendto(ml.MAVLink_command_long_message(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0).pack(_mav(245, 190)), addr)
        assert _wait(lambda: node.counters["foreign_source"] == 10)
        assert node.counters["setpoints"] == 0 and node.counters["commands"] == 0 and node.vehicle.armed
        # a read from the other address is answered
        other.sendto(ml.MAVLink_param_request_read_message(1, 1, b"LF_SIZE_M", -1).pack(_mav(255, 0)), addr)
        got = b""
        deadline = time.monotonic() + 2
        while b"LF_SIZE_M" not in got and time.monotonic() < deadline:
            try:
                got, _ = other.recvfrom(4096)
            except TimeoutError:
                pass
        assert b"LF_SIZE_M" in got
        # the bound ground station is obeyed
        gcs.sendto(_setpoint(_mav(245, 190), 1.0), addr)
        assert _wait(lambda: node.counters["setpoints"] == 1)
    finally:
        gcs.close()
        other.close()
        host.stop()


# ---- the ground station's link: signed, bound to its vehicle ------------------------------------

def test_ground_station_link_binding_and_signing():
    key = _key(12)
    host = _host(key, 27240, gcs_sysid=245, gcs_compid=190, gcs_address="remote")
    ln = PymavlinkLink(1, 27240, signing_key=key)
    spoof = _udp(27250)
    try:
        ln.connect(5.0)
        assert _wait(lambda: ln.latest_sample() is not None)
        true_z = ln.latest_sample().position_enu_m[2]
        # LOCAL_POSITION_NED posing as UAV 1, 6 m higher, from another address: never read
        fake = _mav(1, 1)
        for k in range(50):
            spoof.sendto(ml.MAVLink_local_position_ned_message(10**9 + k, 0, 0, -(true_z + 6.0), 0, 0, 0).pack(fake),
                         ("127.0.0.1", 27240))
            time.sleep(0.004)
        assert _wait(lambda: ln.security_counters()["foreign_address"] == 50)
        assert abs(ln.latest_sample().position_enu_m[2] - true_z) < 0.5
        # fly: the setpoints are signed and obeyed
        ln.start_hold_stream()
        time.sleep(0.6)
        ln.arm()
        ln.start_offboard()
        for _ in range(10):
            ln.send_accel_enu((0.0, 0.0, 0.5))
            time.sleep(0.02)
        node = host.nodes[0]
        assert _wait(lambda: node.counters["setpoints"] > 10)
        c = ln.security_counters()
        assert c["signed_ok"] > 20 and c["unsigned"] == c["bad_signature"] == c["replayed"] == 0
        assert node.security_counters["signed_ok"] > 10 and node.rejects == 0
    finally:
        ln.close()
        spoof.close()
        host.stop()


def test_start_up_refusals_in_process():
    key = _key(13)
    host = _host(key, 27260)
    try:
        for other, match in ((_key(14), "failed the signature check.*another key"), (None, "signs its MAVLink frames.*--signing-key")):
            ln = PymavlinkLink(1, 27260, signing_key=other)
            t0 = time.monotonic()
            try:
                with pytest.raises(Exception, match=match):
                    ln.connect(10.0)
                assert time.monotonic() - t0 < 3.0, "refused at once, not after the timeout"
            finally:
                ln.close()
    finally:
        host.stop()
    host = _host(None, 27260)
    try:
        ln = PymavlinkLink(1, 27260, signing_key=key)
        try:
            with pytest.raises(Exception, match="does not sign"):
                ln.connect(10.0)
        finally:
            ln.close()
    finally:
        host.stop()


# ---- the keep-alive: signed with the same key, never on its command line -------------------------

def test_keepalive_signs_and_keeps_the_key_off_its_command_line():
    from cduuf_mav.gcs.keepalive import Endpoint, KeepAlive

    key = _key(15)
    gs, vehicle = _udp(27270), _udp(27271)
    ka = KeepAlive([Endpoint(gs.fileno(), ("127.0.0.1", 27271), 1, 1, (245, 190))], silence_s=0.1, give_up_s=2.0,
                   signing_key=key)
    try:
        cmd = Path(f"/proc/{ka.proc.pid}/cmdline").read_bytes()
        assert key.secret.hex().encode() not in cmd and key.secret not in cmd
        ka.feed(np.array([True]), np.array([[0.0, 0.0, -2.0]]), np.array([[0.0, 0.0, 0.0]]), np.array([10.0]))
        ver = Verifier(key, SigningClock())
        frames = []
        deadline = time.monotonic() + 5
        while len(frames) < 5 and time.monotonic() < deadline:
            try:
                frames.append(vehicle.recvfrom(4096)[0])
            except TimeoutError:
                pass
        assert len(frames) == 5
        assert [ver.check(f) for f in frames] == [None] * 5
        assert {f[-13] for f in frames} == {LINK_ID_KEEPALIVE}
        assert all(ml.MAVLink(None).decode(bytearray(f)).afz < 0 for f in frames)  # braking the descent (NED up)
    finally:
        ka.close()
        gs.close()
        vehicle.close()


# ---- cduuf bridge's signing (pymavlink's) against a signing boat --------------------------------

def test_bridge_signing_reads_a_signing_boat_only_with_its_key():
    from cduuf_mav.paths import CirclePath
    from cduuf_mav.signing import LINK_ID_BRIDGE
    from sitl.host import start_boat

    key = _key(16)
    boat = start_boat(CirclePath(radius_m=10, omega_radps=0.1), sysid=51, local_port=27280, remote_port=27281,
                      features={"size_m": 1.0, "energy_wh": 200.0}, signing_key=key)
    try:
        for k, ok in ((key, True), (_key(17), False)):
            conn = mavutil.mavlink_connection("udpin:127.0.0.1:27281", source_system=245, source_component=191)
            try:
                install_signing(conn.mav, k, link_id=LINK_ID_BRIDGE, verify_incoming=True)
                msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
                assert (msg is not None) == ok
                if not ok:
                    assert conn.mav.signing.badsig_count > 0
            finally:
                conn.close()
            time.sleep(0.2)
    finally:
        boat.stop()


# ---- command-line start-up refusals --------------------------------------------------------------

def test_cli_refusals(tmp_path):
    good = tmp_path / "good.key"
    new_key_file(good)
    loose = tmp_path / "loose.key"
    new_key_file(loose)
    os.chmod(loose, 0o644)
    cases = [
        (["sitl", "--count", "1", "--signing-key", str(loose), "--api-remote-base", "27300", "--api-local-base", "27320",
          "--gcs-port", "0"], "mode 0644"),
        (["gcs", "--uavs", "1", "--usvs", "1", "--signing-key", str(loose), "--api-port-base", "27300"], "mode 0644"),
        (["gcs", "--uavs", "1", "--usvs", "1", "--link", "mavsdk", "--signing-key", str(good)], "MAVSDK link cannot sign"),
        (["up", "--link", "mavsdk", "--out", str(tmp_path / "r1"), "--api-port-base", "27300", "--api-local-base", "27320",
          "--zenoh-port", "27340"], "pass --no-signing"),
        (["up", "--signing-key", str(loose), "--out", str(tmp_path / "r2"), "--api-port-base", "27300",
          "--api-local-base", "27320", "--zenoh-port", "27340"], "chmod 600"),
        (["replay", str(tmp_path), "--live", "--signing-key", str(loose)], "mode 0644"),
    ]
    for argv, msg in cases:
        r = subprocess.run(PY + argv, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and msg in r.stderr, (argv, r.returncode, r.stderr[-800:])
        assert good.read_text().strip() not in r.stderr + r.stdout


def test_wrong_key_refused_at_start_up_by_the_ground_station(tmp_path):
    a, b = tmp_path / "a.key", tmp_path / "b.key"
    new_key_file(a)
    new_key_file(b)
    fleet = "t13wrongkey"
    sitl = subprocess.Popen(PY + ["sitl", "--count", "1", "--altitude", "10", "--signing-key", str(a), "--api-remote-base",
                                  "27360", "--api-local-base", "27380", "--gcs-port", "0", "--log-level", "WARNING"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        t0 = time.monotonic()
        r = subprocess.run(PY + ["gcs", "--uavs", "1", "--usvs", "1", "--signing-key", str(b), "--api-port-base", "27360",
                                 "--fleet", fleet, "--zenoh-listen", "tcp/127.0.0.1:27390", "--zenoh-connect",
                                 "tcp/127.0.0.1:27390", "--no-record", "--no-figures", "--out", str(tmp_path / "run"),
                                 "--connect-timeout", "20"], capture_output=True, text=True, timeout=60)
        took = time.monotonic() - t0
    finally:
        sitl.terminate()
        sitl.wait(10)
    assert r.returncode == 1, r.stderr[-1500:]
    assert "failed the signature check" in r.stderr and "another key" in r.stderr, r.stderr[-1500:]
    assert took < 15.0, f"refused only after {took:.1f} s"
    assert a.read_text().strip() not in r.stderr and b.read_text().strip() not in r.stderr


# ---- the attack table against a running `cduuf up` ---------------------------------------

UP_PORT = 27500
RATE_HZ, ATTACK_S = 50.0, 3.0


def _attacks(run: Path, seen_text: str) -> dict[str, object]:
    """Every row of the issue's table, each from a socket of its own, all at once for 3 s; then
    the ground station's own signed setpoints to UAV 5, replayed from the recording (same bytes).
    Returns what was sent and whatever came back to the attackers."""
    emu = {i: ("127.0.0.1", UP_PORT + 20 + i - 1) for i in range(1, 6)}  # the emulators' API ports
    gcs_port_uav1 = ("127.0.0.1", UP_PORT)
    sent: dict[str, int] = {}
    replies: dict[str, int] = {}
    climb = 10.0

    def row(name: str, port: int, frames: list[bytes], dst: tuple[str, int], period_s: float) -> None:
        s = _udp(port)
        s.setblocking(False)
        n = 0
        try:
            for f in frames:
                s.sendto(f, dst)
                n += 1
                time.sleep(period_s)
            time.sleep(0.3)
            got = 0
            while True:
                try:
                    s.recvfrom(4096)
                    got += 1
                except BlockingIOError:
                    break
        finally:
            s.close()
        sent[name], replies[name] = n, got

    n = int(RATE_HZ * ATTACK_S)
    m255 = _mav(255, 190)
    row1 = [_setpoint(m255, climb, 1) for _ in range(n)]
    mgcs = _mav(245, 190)  # the ground station's own system and component id
    row2 = [_setpoint(mgcs, climb, 2) for _ in range(n)]
    row3 = [ml.MAVLink_command_long_message(3, 1, 176, k, 129, 4, 3, 0, 0, 0, 0).pack(mgcs) for k in range(6)]
    row4 = [ml.MAVLink_command_long_message(4, 1, 400, k, 0, 21196, 0, 0, 0, 0, 0).pack(mgcs) for k in range(6)]
    fake1 = _mav(1, 1)
    row5 = [ml.MAVLink_local_position_ned_message(10**9 + k, 0, 0, -36.0, 0, 0, 0).pack(fake1) for k in range(n)]
    threads = [threading.Thread(target=row, args=a) for a in (
        ("1 setpoint sysid 255 -> UAV 1", 27601, row1, emu[1], 1 / RATE_HZ),
        ("2 setpoint as the GCS -> UAV 2", 27602, row2, emu[2], 1 / RATE_HZ),
        ("3 DO_SET_MODE HOLD -> UAV 3", 27603, row3, emu[3], 0.5),
        ("4 force disarm -> UAV 4", 27604, row4, emu[4], 0.5),
        ("5 LOCAL_POSITION_NED as UAV 1 -> GCS", 27605, row5, gcs_port_uav1, 1 / RATE_HZ),
    )]
    for t in threads:
        t.start()
    # the replay: the ground station's signed setpoints to UAV 5 as recorded (a sniffer's copy)
    from cduuf_mav.recording.tlog import read_tlog

    time.sleep(1.5)  # the recorder flushes every 0.5 s
    frames = [f.data for f in read_tlog(run / "recording" / "mavlink.tlog").frames
              if f.header.msgid == ml.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED and f.header.sysid == 245
              and f.data[10 + 50] == 5 and f.data[2] & 1]
    assert len(frames) >= 30, f"only {len(frames)} signed setpoints to UAV 5 in the recording yet"
    row("6 replayed signed setpoints -> UAV 5", 27606, frames[:30], emu[5], 0.02)
    for t in threads:
        t.join(30)
    return {"sent": sent, "replies": replies}


@pytest.mark.integration
def test_attack_table_against_a_running_signed_stack(tmp_path):
    run = tmp_path / "run"
    fleet = "t13attack"
    argv = PY + ["up", "--out", str(run), "--api-port-base", str(UP_PORT), "--api-local-base", str(UP_PORT + 20),
                 "--zenoh-port", str(UP_PORT + 40), "--fleet", fleet, "--no-figures", "--quiet", "--time-limit", "25"]
    p, seen = start_up(argv, timeout_s=90.0)
    try:
        assert "USV emulators started" in seen, seen[-2000:]
        t_attack = time.time()
        result = _attacks(run, seen)
        stdout, stderr = p.communicate(timeout=120)
    finally:
        reap(p)
    left = wait_gone(fleet, 10.0)
    assert not left, f"orphans: {describe(left)}"
    sent, replies = result["sent"], result["replies"]  # type: ignore[index]
    # the flight did not change: the mission succeeded on the emulators' truth, every UAV down
    assert p.returncode == 0, (stderr[-2500:], stdout[-2000:])
    s = json.loads((run / "summary.json").read_text())
    assert s["verdict"]["ok"] and s["verdict"]["basis"] == "truth", s["verdict"]
    g = s["gcs"]
    assert g["all_landed"] and g["landed"] == 5 and g["lost_uavs"] == [] and g["retakes"] == {}, g
    # no UAV climbed (a 10 m/s^2 climb for 3 s would be +45 m): truth altitude never above its start
    from cduuf_mav.truth import read_truth

    tr = read_truth(run / "truth_uav.csv")
    z = tr.position_enu_m[:, :, 2]
    before = z[tr.t_unix_s <= t_attack]
    after = z[tr.t_unix_s > t_attack]
    assert len(before) and len(after)
    assert (after.max(axis=0) <= before[-1] + 2.0).all(), (after.max(axis=0), before[-1])
    # every attempt counted where it arrived, exactly; nothing answered
    assert sent == {"1 setpoint sysid 255 -> UAV 1": 150, "2 setpoint as the GCS -> UAV 2": 150,
                    "3 DO_SET_MODE HOLD -> UAV 3": 6, "4 force disarm -> UAV 4": 6,
                    "5 LOCAL_POSITION_NED as UAV 1 -> GCS": 150, "6 replayed signed setpoints -> UAV 5": 30}, sent
    assert not any(replies.values()), replies
    sec = s["security"]
    assert sec["signing"] and sec["binding"]["gcs_address"] == "remote"
    emu = sec["emulators"]
    expect = {"1": {"unsigned": 150}, "2": {"unsigned": 150}, "3": {"unsigned": 6}, "4": {"unsigned": 6},
              "5": {"replayed": 30}}
    for u, want in expect.items():
        got = {k: v for k, v in emu[u].items() if k not in ("signed_ok", "unsigned_allowed") and v}
        assert got == want, (u, emu[u])
    assert sec["emulators_refused"] == {"bad_signature": 0, "foreign_source": 0, "future": 0, "old_stream": 0,
                                        "replayed": 30, "unsigned": 312}, sec
    assert g["security"]["1"]["foreign_address"] == 150
    assert sec["gcs_refused"]["foreign_address"] == 150 and sec["gcs_refused"]["bad_signature"] == 0, sec
    # ... and said so in the printout and the emulators' log
    assert "frames refused by the emulators: replayed 30, unsigned 312" in stdout, stdout[-1500:]
    log = (run / "logs" / "sitl.log").read_text()
    assert "refused a frame from 127.0.0.1:27601 (unsigned" in log and "(replayed)" in log

    # replay --live of that recording: without the key a signing receiver takes none of it (old
    # frames), with the key it takes every frame, signed afresh on the replay's own link id
    from cduuf_mav.recording.tlog import read_tlog
    from cduuf_mav.replay.live import emit_live

    key = load_key(run / "private" / "signing.key")
    tlog = run / "recording" / "mavlink.tlog"
    tl = read_tlog(tlog)
    time.sleep(max(0.0, 6.0 - (time.time() - tlog.stat().st_mtime)))  # the recording ended > 5 s before the receivers start
    rx = _udp(27700)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    rx.settimeout(0.5)
    try:
        for k in (None, key):
            ver = Verifier(key, SigningClock())  # a receiver with the fleet's key, started now
            st = emit_live(tl, "127.0.0.1", 27700, speed=0, exclude_sysids={2, 3, 4, 5}, signing_key=k)
            got = []
            while len(got) < st.frames_sent:
                try:
                    got.append(rx.recvfrom(4096)[0])
                except TimeoutError:
                    break
            assert len(got) == st.frames_sent > 1000
            verdicts = [ver.check(f) for f in got]
            if k is None:
                assert None not in verdicts and set(verdicts) == {"old_stream"}, set(verdicts)
            else:
                assert verdicts == [None] * len(got) and {f[-13] for f in got} == {LINK_ID_REPLAY}
                assert st.signed == len(got) and st.unsignable == 0
    finally:
        rx.close()
