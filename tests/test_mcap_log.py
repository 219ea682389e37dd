"""The MCAP log and the Recorder: lossless round trips, standard readers, thread safety, never raising."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader

from cduuf_mav.fleet import FleetSnapshot, TickDiagnostics, TickResult
from cduuf_mav.recording import Recorder, RecordingError, read_manifest
from cduuf_mav.recording.mcap_log import (
    SCHEMAS,
    TOPIC_SNAPSHOT,
    TOPIC_TICK,
    read_mcap,
    result_from_dict,
    result_to_dict,
    snapshot_from_dict,
    snapshot_to_dict,
)
from cduuf_mav.recording.tlog import read_tlog

T0 = 1_797_000_000.0


def _snap(rng: np.random.Generator, t: float, n_a: int = 3, n_s: int = 4) -> FleetSnapshot:
    return FleetSnapshot(
        t_s=t, uav_ids=tuple(range(1, n_a + 1)),
        uav_position_enu_m=rng.normal(size=(n_a, 3)) * 30, uav_velocity_enu_mps=rng.normal(size=(n_a, 3)),
        uav_features=rng.uniform(0, 200, size=(n_a, 2)), uav_accel_limit_mps2=np.full(n_a, 10.0),
        usv_ids=tuple(range(1, n_s + 1)), usv_position_enu_m=rng.normal(size=(n_s, 3)) * 40,
        usv_velocity_enu_mps=rng.normal(size=(n_s, 3)), usv_accel_enu_mps2=rng.normal(size=(n_s, 3)) * 0.1,
        usv_features=rng.uniform(0, 200, size=(n_s, 2)), usv_available=rng.uniform(size=n_s) > 0.3,
        uav_controlled=np.array([True] * (n_a - 1) + [False]),
        uav_margin_m=rng.uniform(0.0, 0.1, size=n_a),
    )


def _result(rng: np.random.Generator, n_a: int = 3) -> TickResult:
    return TickResult(rng.uniform(-10, 10, size=(n_a, 3)), tuple([2, None, 1][:n_a]),
                      TickDiagnostics("optimal", "gurobi", 0.004, 0.003, objective=12.5, switched=True, message="m",
                                      counters={"ticks": 3, "switches": 1}))


def test_snapshot_and_result_round_trip_exactly() -> None:
    rng = np.random.default_rng(1)
    s = _snap(rng, 1.23456789012345)
    s.uav_position_enu_m[1, 2] = np.nan  # non-finite input is kept as NaN (recorded as null)
    back = snapshot_from_dict(msgspec.json.decode(msgspec.json.encode(snapshot_to_dict(s, 7))))
    for name in ("uav_velocity_enu_mps", "uav_features", "usv_position_enu_m", "usv_accel_enu_mps2", "usv_features",
                 "uav_margin_m"):  # the margin widens the CBF rows: replay needs it bit-exact too
        assert np.array_equal(getattr(back, name), getattr(s, name)), name  # bit-exact
    assert np.array_equal(back.uav_position_enu_m, s.uav_position_enu_m, equal_nan=True)
    assert back.t_s == s.t_s and back.uav_ids == s.uav_ids and back.usv_ids == s.usv_ids
    assert np.array_equal(back.usv_available, s.usv_available) and np.array_equal(back.uav_controlled, s.uav_controlled)
    r = _result(rng)
    rb = result_from_dict(msgspec.json.decode(msgspec.json.encode(result_to_dict(r, 7, s.t_s, s.uav_ids))))
    assert np.array_equal(rb.accel_enu_mps2, r.accel_enu_mps2) and rb.assignment == r.assignment
    assert rb.diagnostics == r.diagnostics


def test_recorder_writes_standard_files(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    folder = tmp_path / "rec"
    rec = Recorder(folder, "paper-circles", {"dt_s": 0.02, "matched_slack_cap": float("inf")}, source="test",
                   extra={"seed": 3}, start_unix_s=T0)
    assert read_manifest(folder).status == "recording"
    snaps = [_snap(rng, 0.02 * k) for k in range(20)]
    for s in snaps:
        rec.decision(s, _result(rng), t_unix_s=T0 + s.t_s)
        rec.usv_sample(1, b'{"schema": "cduuf.usv_state.v1", "usv_id": 1}', t_unix_s=T0 + s.t_s)
    rec.usv_sample(2, b"\xffnot json", t_unix_s=T0 + 1)
    rec.note("hello")
    stats = rec.close(t_unix_s=T0 + 1)
    assert stats["decisions"] == 20 and stats["usv_samples"] == 21 and stats["errors"] == 0
    man = read_manifest(folder)
    assert man.status == "closed" and man.source == "test" and man.extra == {"seed": 3}
    assert man.config["matched_slack_cap"] == float("inf")  # stored as "inf", read back as a float
    assert [r.name for r in man.feature_rules] == ["size_m", "energy_wh"]
    assert "cduuf-mav" in man.versions and "python" in man.versions
    raw = json.loads((folder / "manifest.json").read_text())
    assert raw["format"] == "cduuf-recording" and raw["start_time_utc"].endswith("Z")
    # the standard MCAP reader (indexed, seeking) opens it; the project's channels are JSON with
    # JSON-schema schemas, the Foxglove ones protobuf with Foxglove's well-known schemas
    with open(folder / "fleet.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert {c.message_encoding for c in summary.channels.values()} == {"json", "protobuf"}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema", "protobuf"}
        for c in summary.channels.values():
            sch = summary.schemas[c.schema_id]
            assert (c.message_encoding, sch.encoding) in (("json", "jsonschema"), ("protobuf", "protobuf"))
            assert sch.name.startswith("foxglove.") == (c.message_encoding == "protobuf"), (c.topic, sch.name)
        topics = {c.topic for c in summary.channels.values()}
        assert {TOPIC_SNAPSHOT, TOPIC_TICK, "/cduuf/uav/1/setpoint", "/cduuf/usv/1/state", "/cduuf/note"} <= topics
        assert "/cduuf/uav/3/setpoint" not in topics  # UAV 3 is not controlled: no setpoint sent
        md = {m.name: m.metadata for m in reader.iter_metadata()}
        assert json.loads(md["cduuf.recording"]["extra"]) == {"seed": 3}
        att = {a.name: a.data for a in reader.iter_attachments()}
        import tomllib

        assert tomllib.loads(att["config.toml"].decode())["matched_slack_cap"] == float("inf")
        jsonschema = pytest.importorskip("jsonschema")
        fh.seek(0)
        n = 0
        for schema, channel, message in make_reader(fh).iter_messages():
            if channel.message_encoding == "json":
                jsonschema.validate(json.loads(message.data), json.loads(schema.data))
                n += 1
        assert n == 20 * 2 + 20 * 2 + 21 + 1 + 20  # snapshot + tick, 2 setpoints, USV samples, note, metrics
    res = read_mcap(folder / "fleet.mcap")
    assert res.error is None and len(res.ticks) == 20
    assert all(np.array_equal(t.snapshot.usv_position_enu_m, s.usv_position_enu_m) for t, s in zip(res.ticks, snaps))
    assert res.ticks[5].log_time_ns == int((T0 + 0.1) * 1e9)
    bad = [m for _, m in res.usv_samples if not m["valid"]]
    assert len(bad) == 1 and bad[0]["raw"].endswith("not json")
    assert set(SCHEMAS) >= {"cduuf.FleetSnapshot", "cduuf.TickResult", "cduuf.Setpoint", "cduuf.UsvSample"}


def test_recorder_is_thread_safe_and_never_raises(tmp_path: Path) -> None:
    from pymavlink.dialects.v20 import common as ml

    class Sink:
        last = b""

        def write(self, b: bytes) -> None:
            self.last = bytes(b)

    rec = Recorder(tmp_path / "r", "no-such-scenario", None, flush_interval_s=0.01)
    n_threads, n_each = 4, 500

    def pump(sysid: int) -> None:
        mav = ml.MAVLink(Sink(), srcSystem=sysid, srcComponent=1)
        for k in range(n_each):
            mav.heartbeat_send(2, 12, 0, 0, 4)
            (rec.mavlink_in if k % 2 else rec.mavlink_out)(mav.file.last, sysid)

    threads = [threading.Thread(target=pump, args=(i + 1,)) for i in range(n_threads)]
    for th in threads:
        th.start()
    # bad input from the caller: counted, never raised
    rec.decision(None, None)  # type: ignore[arg-type]
    rec.mavlink_in(None, 1)  # type: ignore[arg-type]
    rec.usv_sample("x", object())  # type: ignore[arg-type]
    for th in threads:
        th.join(timeout=30)
    stats = rec.close()
    assert stats["frames_in"] + stats["frames_out"] == n_threads * n_each
    assert stats["errors"] == 3 and "first_error" in stats
    assert rec.close() == stats or rec.close()["frames_in"] == stats["frames_in"]  # idempotent
    rec.mavlink_in(b"\xfd", 1)  # after close: ignored, counted
    assert rec.stats["after_close"] == 1
    res = read_tlog(tmp_path / "r" / "mavlink.tlog")
    assert len(res.frames) == n_threads * n_each and not res.corrupt
    per_sys = {s: sum(1 for f in res.frames if f.header.sysid == s) for s in range(1, n_threads + 1)}
    assert set(per_sys.values()) == {n_each}
    assert res.counts().get("lost", 0) == 0  # per-vehicle frame order kept
    with pytest.raises(RecordingError, match="already holds a recording"):
        Recorder(tmp_path / "r", "x", None)


def test_truncated_mcap_gives_the_ticks_before_the_damage(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    rec = Recorder(tmp_path / "r", "paper-circles", {}, start_unix_s=T0, mcap_chunk_bytes=4096)
    for k in range(300):
        rec.decision(_snap(rng, 0.02 * k), _result(rng), t_unix_s=T0 + 0.02 * k)
    rec.close()
    data = (tmp_path / "r" / "fleet.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    res = read_mcap(cut)
    assert res.error is not None and ("cut short" in res.error or "no footer" in res.error)
    assert 0 < len(res.ticks) < 300
    assert [t.tick for t in res.ticks] == list(range(len(res.ticks)))
    flipped = bytearray(data)
    flipped[len(data) // 3] ^= 0x55
    (tmp_path / "flip.mcap").write_bytes(bytes(flipped))
    res2 = read_mcap(tmp_path / "flip.mcap")
    assert res2.error is not None and len(res2.ticks) < 300


def test_a_frame_sent_to_several_links_is_logged_once(tmp_path: Path) -> None:
    from pymavlink.dialects.v20 import common as ml

    class Sink:
        last = b""

        def write(self, b: bytes) -> None:
            self.last = bytes(b)

    mav = ml.MAVLink(Sink(), srcSystem=245, srcComponent=190)
    rec = Recorder(tmp_path / "r", "x", None)
    mav.heartbeat_send(6, 8, 0, 0, 4)
    for sysid in (1, 2, 3):  # one GCS heartbeat, sent on three vehicle links
        rec.mavlink_out(mav.file.last, sysid)
    mav.heartbeat_send(6, 8, 0, 0, 4)  # the next one (new sequence number) is logged again
    rec.mavlink_out(mav.file.last, 1)
    stats = rec.close()
    assert stats["frames_out"] == 2 and stats["frames_out_repeated"] == 2
    res = read_tlog(tmp_path / "r" / "mavlink.tlog")
    assert len(res.frames) == 2 and res.issues == []


def test_a_recording_without_margins_reads_as_zero_margins() -> None:
    d = snapshot_to_dict(_snap(np.random.default_rng(2), 0.5), 0)
    del d["uav_margin_m"]  # written before the field existed
    assert np.array_equal(snapshot_from_dict(d).uav_margin_m, np.zeros(3))


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_read_mcap_sees_what_the_mcap_library_sees(tmp_path: Path, compression: str) -> None:
    """read_mcap scans chunks itself (struct, not one object per record): every message the mcap
    library's own reader yields is counted under the same topic, at the same log time."""
    from cduuf_mav.recording.mcap_log import TOPIC_NOTE, McapLogWriter

    rng = np.random.default_rng(5)
    path = tmp_path / f"{compression}.mcap"
    log = McapLogWriter(path, chunk_size=4096, compression=compression)
    snaps = [_snap(rng, 0.02 * k) for k in range(60)]
    for k, s in enumerate(snaps):
        t_ns = int((T0 + s.t_s) * 1e9)
        log.write(TOPIC_SNAPSHOT, "cduuf.FleetSnapshot", snapshot_to_dict(s, k), t_ns)
        log.write(TOPIC_TICK, "cduuf.TickResult", result_to_dict(_result(rng), k, s.t_s, s.uav_ids), t_ns)
        if k % 10 == 0:
            log.write(TOPIC_NOTE, "cduuf.Note", {"text": f"note {k}"}, t_ns)
    log.metadata("cduuf.test", {"a": "1", "b": "two"})
    log.attach("config.toml", b"dt_s = 0.02\n", "application/toml", int(T0 * 1e9))
    log.close()
    res = read_mcap(path)
    with open(path, "rb") as fh:
        want: dict[str, int] = {}
        for _, channel, _message in make_reader(fh).iter_messages():
            want[channel.topic] = want.get(channel.topic, 0) + 1
    assert res.error is None and res.bad_messages == 0
    assert res.topics == want and res.messages == sum(want.values())
    assert [t.tick for t in res.ticks] == list(range(60))
    assert all(np.array_equal(t.snapshot.uav_position_enu_m, s.uav_position_enu_m) for t, s in zip(res.ticks, snaps))
    assert res.ticks[7].log_time_ns == int((T0 + 0.14) * 1e9)
    assert res.metadata["cduuf.test"] == {"a": "1", "b": "two"}
    assert res.attachments["config.toml"] == b"dt_s = 0.02\n"
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    part = read_mcap(cut)
    assert part.error is not None and "cut short" in part.error and 0 < len(part.ticks) < 60
