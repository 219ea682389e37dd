"""Replay: a recorded in-process run reproduces its decisions exactly; a third-party .tlog (written
with pymavlink's own log writer, PX4-style system ids, UAVs and boats) replays through a mapping
file; damaged recordings give a clear error and the readable part; --live re-emits over UDP."""

from __future__ import annotations

import shutil
import socket
import struct
import threading
from pathlib import Path

import msgspec
import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as ml

from cduuf_mav.commands import replay as replay_cmd
from cduuf_mav.frames import LocalTangentPlane
from cduuf_mav.recording import RecordingError
from cduuf_mav.recording.tlog import read_tlog
from cduuf_mav.replay import run_replay
from cduuf_mav.replay.live import emit_live
from cduuf_mav.replay.tlog_source import MappingError, inputs_from_tlog, load_mapping

LIVE_PORT = 23010  # this module's UDP port (the recording helper's range is 23000-23999)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """paper-sinusoid for 3.6 s: the USV-6 failure at t = 3 s reassigns the fleet."""
    from cduuf_mav.recording.sim_hook import record_simulation
    from cduuf_mav.scenario import load_scenario

    sc = msgspec.structs.replace(load_scenario("paper-sinusoid"), duration_s=3.6)
    folder = tmp_path_factory.mktemp("rec") / "sinusoid"
    record_simulation(sc, folder, seed=0, start_unix_s=1_797_000_000.0)
    return folder


def test_replay_reproduces_recorded_decisions(recording: Path, tmp_path: Path) -> None:
    run = run_replay(recording)
    rep = run.report
    n = rep.n_ticks
    assert n == 181 and not run.damaged and run.issues == []
    assert rep.assignment_compared == n and rep.assignment_mismatches == 0
    assert rep.max_setpoint_diff_mps2 is not None and rep.max_setpoint_diff_mps2 <= 1e-6
    assert rep.identical
    assigned = {c.replayed_assignment for c in rep.comparisons}
    assert len(assigned) >= 2  # the run has a reassignment (USV-6 fails at t = 3 s), replayed too
    assert all(6 not in c.replayed_assignment for c in rep.comparisons if c.t_s > 3.1)
    # the command: --check passes, results written like `cduuf sim`
    out = tmp_path / "out"
    assert replay_cmd.main([str(recording), "--out", str(out), "--check", "--no-figures"]) == 0
    for name in ("trajectory.csv", "ticks.csv", "summary.json", "replay_ticks.csv"):
        assert (out / name).is_file(), name
    summary = msgspec.json.decode((out / "summary.json").read_bytes())
    assert summary["replay"]["identical"] is True and summary["replay"]["ticks"] == n
    assert summary["n_ticks"] == n and summary["final_assignment"] is not None


def test_cduuf_sim_record_option(tmp_path: Path) -> None:
    from cduuf_mav.commands import sim as sim_cmd

    rec = tmp_path / "rec"
    argv = ["--scenario", "paper-circles", "--duration", "1", "--no-figures", "--no-progress",
            "--out", str(tmp_path / "run"), "--record", str(rec)]
    assert sim_cmd.main(argv) == 0
    run = run_replay(rec)
    assert run.report.n_ticks == 51 and run.report.identical and run.issues == []
    assert sim_cmd.main(argv) == 2  # the folder holds a recording already: refused before the run


def test_parallel_replay_in_chunks_equals_sequential(recording: Path) -> None:
    seq = run_replay(recording).report
    par = run_replay(recording, jobs=3, warmup_ticks=5).report
    assert par.jobs == 3 and par.n_ticks == seq.n_ticks
    assert [c.replayed_assignment for c in par.comparisons] == [c.replayed_assignment for c in seq.comparisons]
    assert [c.t_s for c in par.comparisons] == [c.t_s for c in seq.comparisons]
    for a, b in zip(par.results, seq.results):
        assert np.array_equal(a.accel_enu_mps2, b.accel_enu_mps2)
    assert par.identical
    with pytest.raises(ValueError, match="drop --speed"):
        run_replay(recording, jobs=2, speed=2.0)


def test_live_stops_cleanly_on_sigterm(recording: Path) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    argv = [sys.executable, "-m", "cduuf_mav.cli", "replay", str(recording), "--live", "--speed", "0.05",
            "--udp", f"127.0.0.1:{LIVE_PORT + 1}"]
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert "re-emitting" in p.stdout.readline()  # started (bounded: the child prints it at once)
        time.sleep(0.5)
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=10)
        assert p.returncode == 130 and "interrupted" in out
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=5)


def test_replay_stops_cleanly_on_ctrl_c_and_keeps_what_it_replayed(recording: Path, tmp_path: Path) -> None:
    """SIGINT ends the replay between ticks (Gurobi never sees it, so no tick is spoilt), writes
    the results of the ticks replayed so far and exits 130."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "o"
    argv = [sys.executable, "-m", "cduuf_mav.cli", "replay", str(recording), "--out", str(out), "--no-figures",
            "--speed", "0.5"]
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert p.stderr is not None
        first = p.stderr.readline()  # said at the first tick (start-up takes seconds under load)
        assert first.startswith("cduuf replay: replaying"), first
        time.sleep(1.0)  # a few ticks at half speed
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=20)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=5)
    assert p.returncode == 130, stderr
    assert "INTERRUPTED" in stdout and "Interrupt request received" not in stdout + stderr
    r = msgspec.json.decode((out / "summary.json").read_bytes())["replay"]
    assert r["interrupted"] and 0 < r["ticks"] < 181 and r["identical"]


def test_what_if_with_another_configuration_differs(recording: Path, tmp_path: Path) -> None:
    run = run_replay(recording, overrides={"w3_rate": 0.5, "d_min_m": 3.0})
    assert run.report.setpoint_mismatches > 0 and not run.report.identical
    rc = replay_cmd.main([str(recording), "--out", str(tmp_path / "o"), "--no-figures", "--check", "--set", "w3_rate=0.5"])
    assert rc == 1
    assert replay_cmd.main([str(recording), "--out", str(tmp_path / "o2"), "--set", "no_such_key=1"]) == 2


def test_damaged_recording_gives_clear_error_and_partial_replay(recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "damaged"
    shutil.copytree(recording, bad)
    mc = bad / "fleet.mcap"
    data = mc.read_bytes()
    mc.write_bytes(data[: int(len(data) * 0.6)])
    tl = bad / "mavlink.tlog"
    tdata = bytearray(tl.read_bytes())
    tdata[len(tdata) // 4] ^= 0xFF
    tl.write_bytes(bytes(tdata[: len(tdata) // 2]))
    run = run_replay(bad)
    assert run.damaged
    text = " ".join(run.issues)
    assert "cut short" in text or "no footer" in text
    assert "truncated" in text and ("bad_crc" in text or "corrupt" in text)
    rep = run.report
    assert 0 < rep.n_ticks < 181 and rep.identical  # the readable part still reproduces
    capsys.readouterr()
    rc = replay_cmd.main([str(bad), "--out", str(tmp_path / "o"), "--no-figures"])
    err = capsys.readouterr().err
    assert rc == 3 and "error:" in err and str(mc) in err
    # nothing usable: a clear message, exit status 2
    (bad / "manifest.json").write_text("{not json")
    assert replay_cmd.main([str(bad), "--out", str(tmp_path / "o3")]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    assert replay_cmd.main([str(tl), "--out", str(tmp_path / "o4")]) == 2
    assert "needs --mapping" in capsys.readouterr().err
    with pytest.raises(RecordingError, match="not a recording folder"):
        run_replay(tmp_path / "nowhere")


KILLED_RUN = """
import sys, time, msgspec
from cduuf_mav.recording import Recorder
from cduuf_mav.recording.sim_hook import SimRecordingHook
from cduuf_mav.scenario import load_scenario
from cduuf_mav.config import load_config
from cduuf_mav.sim import simulate
sc = msgspec.structs.replace(load_scenario("paper-sinusoid"), duration_s=60.0)
cfg = load_config(overrides=sc.controller)
start = time.time()
rec = Recorder(sys.argv[1], sc.name, cfg, feature_rules=sc.feature_rules, source="sim", start_unix_s=start,
               clock=lambda: start, flush_interval_s=0.05, mcap_chunk_bytes=8192)
hook = SimRecordingHook(rec, sc, start)
def on_tick(snap, res):
    hook(snap, res)
    if hook.ticks == 60:
        print("ticking", flush=True)
simulate(sc, cfg, seed=0, progress=False, on_tick=on_tick)
"""


def test_recording_of_a_killed_process_replays_its_readable_part(tmp_path: Path) -> None:
    """A recorder whose process is SIGKILLed mid-run leaves a folder that replays up to the last flush."""
    import os
    import signal
    import subprocess
    import sys
    import time

    folder = tmp_path / "killed"
    p = subprocess.Popen([sys.executable, "-c", KILLED_RUN, str(folder)], stdout=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        assert p.stdout.readline().strip() == "ticking"
        time.sleep(1.0)
    finally:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(timeout=10)
    run = run_replay(folder)
    assert run.damaged
    text = " ".join(run.issues)
    assert "not closed cleanly" in text and ("no footer" in text or "cut short" in text)
    assert run.report.n_ticks >= 30 and run.report.identical
    assert read_tlog(folder / "mavlink.tlog").frames


# ---- a third-party .tlog ------------------------------------------------------------------

DATUM = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home
HOMES = {1: (0.0, 0.0, 0.0), 2: (5.0, 0.0, 0.0), 3: (10.0, 0.0, 0.0), 4: (0.0, 30.0, 0.0), 5: (10.0, 30.0, 0.0), 6: (0.0, 0.0, 0.0)}
T0_US = 1_797_100_000_000_000


def _truth(sysid: int, t: float) -> tuple[np.ndarray, np.ndarray]:
    """ENU position (m) and velocity (m/s) of each fixture vehicle about DATUM."""
    if sysid <= 3:  # UAVs descend toward the boats
        p0 = np.array([2.0 * sysid, 5.0 * sysid, 25.0])
        v = np.array([0.5, 1.0, -0.5])
    else:  # boats sail east on the water
        p0 = np.array([0.0, 30.0 + 8 * (sysid - 4), 0.0])
        v = np.array([1.0, 0.0, 0.0])
    return p0 + v * t, v


class _Sink:
    def __init__(self) -> None:
        self.last = b""

    def write(self, b: bytes) -> None:
        self.last = bytes(b)


def _third_party_tlog(path: Path) -> None:
    """A MAVProxy-style log written with pymavlink's mavlogfile writer: PX4 UAVs (sysid 1-3),
    PX4 boats (sysid 4, 5; boat 5 goes silent at t = 2 s), an ArduPilot boat on MAVLink 1 (sysid 6), a GCS (sysid 255) sending
    acceleration setpoints; a duplicated frame, one out of order, and a clock jump at t = 3 s."""
    ltp = LocalTangentPlane(DATUM)
    w = mavutil.mavlogfile(str(path), write=True)
    from pymavlink.dialects.v10 import ardupilotmega as ml1

    links = {s: ml.MAVLink(_Sink(), srcSystem=s, srcComponent=1) for s in range(1, 6)}
    links[6] = ml1.MAVLink(_Sink(), srcSystem=6, srcComponent=1)  # an ArduPilot Rover boat on MAVLink 1
    gcs = ml.MAVLink(_Sink(), srcSystem=255, srcComponent=190)
    jump = 0

    def put(t: float, buf: bytes) -> None:
        w.write(struct.pack(">Q", T0_US + int(round(t * 1e6)) + jump) + buf)

    late: tuple[float, bytes] | None = None
    for k in range(41):  # 4 s at 10 Hz
        t = k * 0.1
        if k == 30:
            jump = 3_600_000_000  # the logger's clock steps forward 1 h
        for s in range(1, 7):
            if s == 5 and t > 2.0:
                continue
            mav = links[s]
            if k % 10 == 0:
                mav.heartbeat_send(ml.MAV_TYPE_QUADROTOR if s <= 3 else ml.MAV_TYPE_SURFACE_BOAT,
                                   ml.MAV_AUTOPILOT_ARDUPILOTMEGA if s == 6 else ml.MAV_AUTOPILOT_PX4,
                                   129, 10 if s == 6 else 6 << 16, ml.MAV_STATE_ACTIVE)
                put(t, mav.file.last)
            pos, vel = _truth(s, t)
            e, n, u = pos - np.array(HOMES[s])  # PX4: LOCAL_POSITION_NED is about each vehicle's home
            mav.local_position_ned_send(int(t * 1000), n, e, -u, vel[1], vel[0], -vel[2])
            put(t, mav.file.last)
            lat, lon, alt = ltp.to_geodetic(*pos)
            mav.global_position_int_send(int(t * 1000), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                         int(round(pos[2] * 1000)), int(vel[1] * 100), int(vel[0] * 100), int(-vel[2] * 100), 65535)
            if s == 2 and k == 12:
                late = (t, mav.file.last)  # logged after the next round: out of order
                continue
            put(t, mav.file.last)
            if s == 1 and k == 5:
                put(t, mav.file.last)  # logged twice (two links)
        if late is not None and k == 13:
            put(*late)
            late = None
        if k % 10 == 0:
            gcs.heartbeat_send(ml.MAV_TYPE_GCS, ml.MAV_AUTOPILOT_INVALID, 0, 0, ml.MAV_STATE_ACTIVE)
            put(t, gcs.file.last)
        for s in range(1, 4):
            gcs.set_position_target_local_ned_send(int(t * 1000), s, 1, ml.MAV_FRAME_LOCAL_NED, 3135,
                                                   0, 0, 0, 0, 0, 0, 1.0, 2.0, -0.5, 0, 0)
            put(t, gcs.file.last)
    w.close()


MAPPING = """
datum = [47.397742, 8.545594, 488.0]
tick_hz = 10.0
stale_s = 0.5

[[uav]]
sysid = 1
features = { size_m = 0.3, energy_wh = 70 }
[[uav]]
sysid = 2
features = { size_m = 0.3, energy_wh = 70 }
[[uav]]
sysid = 3
features = { size_m = 0.55, energy_wh = 100 }
[[uav]]
sysid = 9            # mapped but absent from the log
features = { size_m = 0.55, energy_wh = 100 }

[[usv]]
sysid = 4
features = { size_m = 1.0, energy_wh = 200 }
[[usv]]
sysid = 5
features = { size_m = 0.6, energy_wh = 180 }
[[usv]]
sysid = 6
features = { size_m = 0.6, energy_wh = 180 }
"""


def test_third_party_tlog_through_a_mapping(tmp_path: Path) -> None:
    tlog = tmp_path / "px4-fleet.tlog"
    _third_party_tlog(tlog)
    mp = tmp_path / "mapping.toml"
    mp.write_text(MAPPING)
    mapping = load_mapping(mp)
    ti = inputs_from_tlog(tlog, mapping)
    assert ti.uav_ids == (1, 2, 3) and ti.usv_ids == (1, 2, 3)
    text = " ".join(ti.issues)
    assert "missing: uav id 4 (sysid 9)" in text
    assert "stale: usv id 2 (sysid 5)" in text
    assert sum(1 for f in ti.tlog.frames if f.header.version == 1) > 40
    counts = ti.tlog.counts()
    assert counts.get("duplicate") == 1 and counts.get("clock_jump") == 1 and counts.get("out_of_order") == 1
    assert counts.get("gap", 0) == 0  # boat 5 stops for good: no gap, it just goes stale
    assert 38 <= len(ti.inputs) <= 41
    for inp in ti.inputs:
        s = inp.snapshot
        if s.t_s > 2.9:
            break
        for k, sysid in enumerate((1, 2, 3)):
            pos, vel = _truth(sysid, s.t_s)
            assert np.allclose(s.uav_position_enu_m[k], pos, atol=0.03), (s.t_s, sysid)
            assert np.allclose(s.uav_velocity_enu_mps[k], vel, atol=1e-5)
        pos, _ = _truth(4, s.t_s)
        assert np.allclose(s.usv_position_enu_m[0], pos, atol=0.03)
        assert bool(s.usv_available[1]) == (s.t_s <= 2.0 + 0.5 + 1e-9)  # boat 5 silent after 2 s, stale after 0.5 s
        assert np.allclose(inp.recorded_accel_enu_mps2, [[2.0, 1.0, 0.5]] * 3)  # NED (1, 2, -0.5) -> ENU
    # the whole replay through the command
    out = tmp_path / "out"
    rc = replay_cmd.main([str(tlog), "--mapping", str(mp), "--out", str(out), "--no-figures"])
    assert rc == 0
    summary = msgspec.json.decode((out / "summary.json").read_bytes())
    r = summary["replay"]
    assert r["kind"] == "tlog" and r["ticks"] == len(ti.inputs) and r["setpoint_compared_ticks"] == len(ti.inputs)
    assert r["assignment_compared_ticks"] == 0  # a third-party log has no assignment to compare with
    assert r["frames"] == len(ti.tlog.frames)
    assert summary["status_counts"].get("optimal", 0) >= 20  # 3 UAVs, 3 boats until boat 5 goes stale
    # a template from the log itself: HEARTBEAT types pick the roles, the GCS is left out
    tpl = tmp_path / "template.toml"
    assert replay_cmd.main([str(tlog), "--make-mapping", str(tpl)]) == 0
    m2 = load_mapping(tpl)
    assert [d.sysid for d in m2.uav] == [1, 2, 3] and [d.sysid for d in m2.usv] == [4, 5, 6]
    assert m2.datum is not None and abs(m2.datum[2] - DATUM[2]) < 0.01
    assert replay_cmd.main([str(tlog), "--make-mapping", str(tpl)]) == 2  # never overwrites
    # bad mapping files: clear errors
    mp.write_text(MAPPING.replace("sysid = 3", "sysid = 2"))
    with pytest.raises(MappingError, match="mapped more than once"):
        load_mapping(mp)
    mp.write_text(MAPPING.replace("energy_wh = 70 }", "energy = 70 }", 1))
    with pytest.raises(MappingError, match="missing"):
        load_mapping(mp)
    mp.write_text("[[uav]]\nsysid = 1\nfeatures = {size_m = 1, energy_wh = 1}\nbogus = 1\n")
    assert replay_cmd.main([str(tlog), "--mapping", str(mp)]) == 2


def test_live_reemits_recorded_frames_over_udp(recording: Path) -> None:
    tl = read_tlog(recording / "mavlink.tlog")
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)  # a busy machine must not drop the burst
    rx.bind(("127.0.0.1", LIVE_PORT))
    rx.settimeout(5.0)
    got: list[bytes] = []

    def recv() -> None:
        try:
            while len(got) < len(tl.frames):
                got.append(rx.recv(2048))
        except OSError:
            pass

    th = threading.Thread(target=recv, daemon=True)
    th.start()
    try:
        st = emit_live(tl, "127.0.0.1", LIVE_PORT, speed=20.0)
        th.join(timeout=10)
    finally:
        rx.close()
    assert st.frames_sent == len(tl.frames) and not st.interrupted
    assert st.wall_time_s >= tl.duration_s / 20.0 * 0.9  # paced, not dumped
    assert len(got) >= 0.99 * len(tl.frames)  # loopback UDP: at most a rare drop under load
    parser = ml.MAVLink(None)
    msgs = [parser.decode(bytearray(b)) for b in got[:50]]
    assert {m.get_type() for m in msgs} >= {"HEARTBEAT", "LOCAL_POSITION_NED"}
    st2 = emit_live(tl, "127.0.0.1", LIVE_PORT, speed=0.0, exclude_sysids={255})
    assert st2.frames_sent == sum(1 for f in tl.frames if f.header.sysid != 255) < len(tl.frames)
    stop = threading.Event()
    stop.set()
    assert emit_live(tl, "127.0.0.1", LIVE_PORT, speed=1.0, stop=stop).interrupted


UP_PORT = 23100  # cduuf up: ground station 23100+, emulators 23120+, Zenoh 23140


@pytest.mark.integration
def test_records_a_cduuf_up_run_and_replays_it_identically(tmp_path: Path) -> None:
    """The whole stack (emulated PX4 UAVs, USVs over Zenoh, ground station) flies 4 s; its
    recording replays to the same decisions, and its .tlog holds the real MAVLink traffic."""
    import os
    import signal
    import subprocess
    import sys

    out = tmp_path / "up"
    fleet = f"rec6up{os.getpid()}"
    argv = [sys.executable, "-m", "cduuf_mav.cli", "up", "--out", str(out), "--api-port-base", str(UP_PORT),
            "--api-local-base", str(UP_PORT + 20), "--zenoh-port", str(UP_PORT + 40), "--fleet", fleet,
            "--time-limit", "4", "--no-figures", "--quiet"]
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        text, _ = p.communicate(timeout=150)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=5)
    # a 4 s mission is too short to land: a failed mission (exit 1, the reason said), recorded all the same
    assert p.returncode == 1, text[-3000:]
    assert "cduuf up: FAILED: mission FAILED: UAV" in text and "not down within the time limit" in text, text[-3000:]
    rec = out / "recording"
    run = run_replay(rec)
    rep = run.report
    assert not run.damaged and rep.n_ticks >= 40
    # the ground station widens every UAV's separation (sampling margin): recorded, replayed
    from cduuf_mav.replay.engine import load_recording

    assert all(np.all(inp.snapshot.uav_margin_m[inp.snapshot.uav_controlled] > 0)
               for inp in load_recording(rec).inputs[5:])
    assert rep.assignment_mismatches == 0 and rep.assignment_compared == rep.n_ticks
    assert rep.max_setpoint_diff_mps2 is not None and rep.max_setpoint_diff_mps2 <= 1e-6
    tl = read_tlog(rec / "mavlink.tlog")
    assert not tl.truncated and not tl.corrupt
    kinds = {}
    for f in tl.frames:
        kinds[(f.header.sysid, f.header.msgid)] = kinds.get((f.header.sysid, f.header.msgid), 0) + 1
    for sysid in range(1, 6):  # PX4 system ids 1..5: telemetry in
        assert kinds.get((sysid, 32), 0) > 20 and kinds.get((sysid, 0), 0) >= 1
    assert sum(v for (s, m), v in kinds.items() if m == 84) >= 5 * rep.n_ticks * 0.9  # setpoints out
