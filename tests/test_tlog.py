"""The .tlog writer and the tolerant reader: round trips, pymavlink's own tools, damage handling."""

from __future__ import annotations

import shutil
import struct
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as ml

from cduuf_mav.mavlink_wire.crc import crc_ok
from cduuf_mav.mavlink_wire.frame import parse_header, split_frames
from cduuf_mav.recording.tlog import TlogError, TlogWriter, decode_frame, read_tlog, write_tlog

T0_US = 1_797_000_000_000_000  # a plausible Unix time in microseconds


class _Sink:
    def __init__(self) -> None:
        self.last = b""

    def write(self, b: bytes) -> None:
        self.last = bytes(b)


def _frames(n: int, sysid: int = 1) -> list[bytes]:
    """n LOCAL_POSITION_NED frames from one vehicle (seq 0..n-1)."""
    mav = ml.MAVLink(_Sink(), srcSystem=sysid, srcComponent=1)
    out = []
    for k in range(n):
        mav.local_position_ned_send(k * 20, float(k), 2.0 * k, -25.0, 1.0, 0.0, 0.0)
        out.append(mav.file.last)
    return out


def _write_records(path: Path, records: list[tuple[int, bytes]]) -> None:
    with open(path, "wb") as fh:
        for t, b in records:
            fh.write(struct.pack(">Q", t) + b)


def test_round_trip_and_split_datagram(tmp_path: Path) -> None:
    fr = _frames(10)
    path = tmp_path / "a.tlog"
    with TlogWriter(path) as w:
        assert w.write(fr[0] + fr[1] + fr[2], T0_US) == 3  # one datagram, three frames
        assert w.write(b"\x00junk" + fr[3], T0_US + 1000) == 1
        for k in range(4, 10):
            w.write(fr[k], T0_US + k * 20_000)
        assert w.junk_bytes == 5
    res = read_tlog(path)
    assert [f.data for f in res.frames] == fr
    assert res.issues == []
    assert res.frames[0].t_us == T0_US and res.frames[3].t_us == T0_US + 1000
    assert all(f.crc_checked for f in res.frames)
    msg = decode_frame(res.frames[5].data)
    assert msg.get_type() == "LOCAL_POSITION_NED" and msg.x == 5.0
    hdr = parse_header(fr[7])
    assert (hdr.version, hdr.sysid, hdr.compid, hdr.msgid, hdr.seq) == (2, 1, 1, 32, 7)
    frames, junk = split_frames(fr[0][:-3])
    assert frames == [] and junk == len(fr[0]) - 3


def test_pymavlink_reads_our_tlog_and_we_read_pymavlinks(tmp_path: Path) -> None:
    fr = _frames(20, sysid=3)
    ours = tmp_path / "ours.tlog"
    write_tlog(ours, [(T0_US + k * 50_000, b) for k, b in enumerate(fr)])
    mlog = mavutil.mavlink_connection(str(ours))
    got = []
    while (m := mlog.recv_match()) is not None:
        got.append(m)
    assert len(got) == 20 and all(m.get_srcSystem() == 3 for m in got)
    assert abs(got[4]._timestamp - (T0_US + 4 * 50_000) / 1e6) < 1e-6
    # a .tlog written by pymavlink's own log writer (as MAVProxy does)
    theirs = tmp_path / "theirs.tlog"
    w = mavutil.mavlogfile(str(theirs), write=True)
    mav = ml.MAVLink(w, srcSystem=7, srcComponent=1)
    for k in range(5):
        w.write(struct.pack(">Q", T0_US + k * 100_000))
        mav.heartbeat_send(ml.MAV_TYPE_SURFACE_BOAT, ml.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 10, ml.MAV_STATE_ACTIVE)
    w.close()
    res = read_tlog(theirs)
    assert len(res.frames) == 5 and res.issues == []
    assert {f.header.sysid for f in res.frames} == {7}


def test_mavlogdump_reads_a_recorded_sim_run(tmp_path: Path) -> None:
    """pymavlink's mavlogdump.py (run as a subprocess) reads the .tlog of an in-process recording."""
    from cduuf_mav.recording.sim_hook import record_simulation
    from cduuf_mav.scenario import load_scenario

    sc = msgspec.structs.replace(load_scenario("paper-circles"), duration_s=0.5)
    _, stats = record_simulation(sc, tmp_path / "rec", seed=0)
    tlog = tmp_path / "rec" / "mavlink.tlog"
    tool = shutil.which("mavlogdump.py")
    cmd = [tool] if tool else [sys.executable, "-m", "pymavlink.tools.mavlogdump"]
    out = subprocess.run([*cmd, "--format", "json", str(tlog)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    types = {}
    for ln in lines:
        t = msgspec.json.decode(ln)["meta"]["type"]
        types[t] = types.get(t, 0) + 1
    n_ticks = stats["decisions"]
    assert types["LOCAL_POSITION_NED"] == 5 * n_ticks
    assert types["GLOBAL_POSITION_INT"] == 5 * n_ticks
    assert types["SET_POSITION_TARGET_LOCAL_NED"] == 5 * n_ticks
    assert types["HEARTBEAT"] == 5
    assert len(lines) == stats["frames_in"] + stats["frames_out"]
    sp = [msgspec.json.decode(ln)["data"] for ln in lines if '"SET_POSITION_TARGET_LOCAL_NED"' in ln]
    assert all(d["type_mask"] == 3135 and d["coordinate_frame"] == 1 for d in sp)


def test_duplicates_out_of_order_clock_jump_gap_and_loss(tmp_path: Path) -> None:
    fr = _frames(12)
    t = [T0_US + k * 100_000 for k in range(12)]
    recs = [(t[0], fr[0]), (t[1], fr[1]), (t[1], fr[1]),  # duplicate
            (t[3], fr[3]), (t[2], fr[2]),  # out of order by 0.1 s
            (t[4] - 3_600_000_000, fr[4]), (t[5] - 3_600_000_000, fr[5]),  # clock steps back 1 h
            (t[5] - 3_600_000_000 + 5_000_000, fr[6]),  # 5 s of silence (a gap)
            (t[8] - 3_600_000_000 + 5_000_000, fr[9])]  # seq 7 and 8 lost
    path = tmp_path / "messy.tlog"
    _write_records(path, recs)
    res = read_tlog(path)
    c = res.counts()
    assert c == {"duplicate": 1, "out_of_order": 1, "clock_jump": 1, "gap": 1, "lost": 2}, c
    assert len(res.frames) == 8
    mono = [f.t_mono_us for f in res.frames]
    assert mono == sorted(mono)
    assert [parse_header(f.data).seq for f in res.frames][:5] == [0, 1, 2, 3, 4]
    assert res.duration_s < 10  # the 1 h jump is repaired, the 5 s gap kept
    assert not res.truncated and not res.corrupt


def test_truncated_and_corrupt_files_give_partial_results(tmp_path: Path) -> None:
    fr = _frames(40)
    good = tmp_path / "good.tlog"
    write_tlog(good, [(T0_US + k * 20_000, b) for k, b in enumerate(fr)])
    data = good.read_bytes()
    rec_len = 8 + len(fr[0])
    # truncated in the middle of record 30
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[: 30 * rec_len + 13])
    res = read_tlog(cut)
    assert res.truncated and len(res.frames) == 30
    assert "cut short" in res.summary() or res.counts() == {"truncated": 1}
    with pytest.raises(TlogError, match="cut short") as ei:
        read_tlog(cut, strict=True)
    assert ei.value.result is not None and len(ei.value.result.frames) == 30
    # corrupt: a flipped payload byte in record 10 (CRC mismatch), garbage inserted before record 20
    bad = bytearray(data)
    bad[10 * rec_len + 8 + 12] ^= 0xFF
    bad = bytes(bad[: 20 * rec_len]) + b"\xfd\x01garbage-bytes\xfe" + bytes(bad[20 * rec_len :])
    cor = tmp_path / "corrupt.tlog"
    cor.write_bytes(bad)
    res = read_tlog(cor)
    assert res.corrupt and not res.truncated
    kinds = [i.kind for i in res.issues]
    assert "bad_crc" in kinds and "corrupt" in kinds
    assert len(res.frames) == 39  # everything but the corrupted frame
    assert all(crc_ok(f.data) for f in res.frames)
    with pytest.raises(TlogError, match="skipped"):
        read_tlog(cor, strict=True)
    # not a tlog at all / no such file
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(b"hello world, this is not a tlog" * 10)
    res = read_tlog(junk)
    assert res.frames == [] and res.corrupt
    with pytest.raises(TlogError, match="cannot read"):
        read_tlog(tmp_path / "missing.tlog")


def test_a_clock_step_of_days_is_a_jump_and_a_bad_length_near_the_end_is_corruption(tmp_path: Path) -> None:
    fr = _frames(30)
    recs = [(T0_US + k * 20_000 + (3 * 86_400_000_000 if k >= 10 else 0), b) for k, b in enumerate(fr)]
    path = tmp_path / "days.tlog"
    _write_records(path, recs)
    res = read_tlog(path)
    assert len(res.frames) == 30 and res.counts() == {"clock_jump": 1}
    # a corrupted length byte in the second-to-last record points past the end of the file
    data = bytearray(path.read_bytes())
    rec_len = 8 + len(fr[0])
    data[28 * rec_len + 8 + 1] = 255
    path.write_bytes(bytes(data))
    res = read_tlog(path)
    assert not res.truncated and res.corrupt
    assert len(res.frames) == 29 and res.frames[-1].data == fr[29]


def test_reader_never_raises_on_damaged_bytes(tmp_path_factory: pytest.TempPathFactory) -> None:
    """Random flips, cuts and insertions: the reader returns, and every frame it returns is whole
    and CRC-valid (fuzzed with hypothesis)."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    fr = _frames(25, sysid=2) + _frames(25, sysid=3)
    good = b"".join(struct.pack(">Q", T0_US + k * 10_000) + b for k, b in enumerate(fr))
    folder = tmp_path_factory.mktemp("fuzz")

    edit = st.tuples(st.sampled_from(["flip", "cut", "insert", "delete"]), st.integers(0, len(good) - 1),
                     st.binary(min_size=1, max_size=40))

    @settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(st.lists(edit, min_size=1, max_size=6))
    def check(edits: list[tuple[str, int, bytes]]) -> None:
        data = bytearray(good)
        for kind, at, blob in edits:
            at = min(at, max(0, len(data) - 1))
            if kind == "flip" and data:
                data[at] ^= blob[0] or 1
            elif kind == "cut":
                data = data[:at]
            elif kind == "insert":
                data[at:at] = blob
            elif kind == "delete":
                del data[at : at + len(blob)]
        path = folder / "f.tlog"
        path.write_bytes(bytes(data))
        res = read_tlog(path)
        assert res.bytes_used <= len(data)
        for f in res.frames:
            assert crc_ok(f.data) in (True, None)
            assert f.data in bytes(data)
        assert len(res.frames) <= len(fr)

    check()
