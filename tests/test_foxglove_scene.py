"""The Foxglove messages of a tick (no sockets): scene entities, the closest pair and its D_min
spheres, the metrics' numbers, the channel schedule's rates, the recording's Foxglove channels
read back with the ``mcap`` package, and the packaged layout."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from cduuf_mav.config import load_config
from cduuf_mav.fleet import FleetSnapshot, TickDiagnostics, TickResult
from cduuf_mav.foxglove_view import TOPIC_DATUM, TOPIC_METRICS, TOPIC_SCENE, TOPIC_TF
from cduuf_mav.foxglove_view.decode import protobuf_decoder
from cduuf_mav.foxglove_view.layout import LAYOUT_PATH, build_layout
from cduuf_mav.foxglove_view.scene import (
    METRICS_SCHEMA,
    ChannelSchedule,
    SceneBuilder,
    closest_pair,
    frame_from_dicts,
    frame_from_tick,
)
from cduuf_mav.recording import Recorder
from cduuf_mav.recording.mcap_log import result_to_dict, snapshot_to_dict

DATUM = (30.5, 114.4, 0.0)


def _tick(t: float, uav_pos: list[list[float]], assignment: tuple[int | None, ...], fallback: bool = False,
          available: tuple[bool, ...] = (True, True, True)) -> tuple[FleetSnapshot, TickResult]:
    n = len(uav_pos)
    snap = FleetSnapshot(
        t_s=t, uav_ids=tuple(range(1, n + 1)), uav_position_enu_m=np.array(uav_pos, float),
        uav_velocity_enu_mps=np.zeros((n, 3)), uav_features=np.tile([0.3, 70.0], (n, 1)),
        uav_accel_limit_mps2=np.full(n, 10.0), usv_ids=(1, 2, 3),
        usv_position_enu_m=np.array([[0, 0, 0], [10, 0, 0], [20, 0, 0]], float),
        usv_velocity_enu_mps=np.array([[0, 1, 0], [1, 0, 0], [0, 0, 0]], float), usv_accel_enu_mps2=np.zeros((3, 3)),
        usv_features=np.array([[1.0, 200], [1.5, 200], [0.8, 200]]), usv_available=np.array(available),
    )
    res = TickResult(np.zeros((n, 3)), assignment,
                     TickDiagnostics("infeasible" if fallback else "optimal", "gurobi", 0.002, 0.0007, fallback=fallback))
    return snap, res


def test_metrics_landing_errors_closest_pair_and_fallback_count():
    b = SceneBuilder(["size_m", "energy_wh"], 1.0, DATUM)
    snap, res = _tick(1.0, [[3, 4, 0], [10, 0, 2], [10.5, 0, 2]], (1, 2, None))
    m = b.metrics(frame_from_tick(snap, res, 7, 1000.0))
    jsonschema.validate(m, METRICS_SCHEMA)
    assert m["tick"] == 7 and m["landing_error_m"] == {"uav_1": 5.0, "uav_2": 2.0, "uav_3": None}
    assert m["min_separation_m"] == 0.5 and m["closest_pair"] == [2, 3]
    assert m["solver_time_ms"] == 0.7 and m["tick_time_ms"] == 2.0 and m["fallback_total"] == 0
    snap, res = _tick(1.04, [[3, 4, 0], [10, 0, 2], [10.5, 0, 2]], (1, 2, None), fallback=True)
    m2 = b.metrics(frame_from_tick(snap, res, 8, 1000.04))
    assert m2["fallback"] is True and m2["fallback_total"] == 1 and m2["status"] == "infeasible"


def test_closest_pair_skips_non_finite_rows():
    pos = np.array([[0, 0, 0], [np.nan, 0, 0], [0, 3, 0], [0, 0, 2]], float)
    assert closest_pair(pos) == (0, 3, 2.0)
    assert closest_pair(np.array([[0, 0, 0], [np.nan, 1, 1]])) is None


def test_scene_entities_decks_lines_and_dmin_colour():
    b = SceneBuilder(["size_m", "energy_wh"], 1.0, DATUM)
    snap, res = _tick(1.0, [[0, 0, 5], [10, 0, 5], [10.8, 0, 5]], (1, 2, None), available=(True, True, False))
    fr = frame_from_tick(snap, res, 0, 1000.5)
    scene = b.scene(fr)
    dec = protobuf_decoder("foxglove.SceneUpdate", type(scene).get_schema().data)(scene.encode())
    ents = {e.id: e for e in dec.entities}
    assert set(ents) == {"uav_1", "uav_2", "uav_3", "usv_1", "usv_2", "usv_3", "assignments", "dmin"}
    assert all(e.frame_id == "world" for e in dec.entities)
    assert ents["uav_1"].timestamp.seconds == 1000 and ents["uav_1"].timestamp.nanos == 500_000_000
    hull, deck = ents["usv_2"].cubes
    assert deck.size.x == pytest.approx(1.5) and deck.size.y == pytest.approx(1.5)  # the platform side
    assert hull.pose.position.z < 0 < deck.pose.position.z + 1e-9
    deck3 = ents["usv_3"].cubes[1]
    assert deck3.color.r == pytest.approx(0.45) and deck3.color.g == pytest.approx(0.05)  # unavailable
    # USV-1 heads north (velocity +y): a quarter turn about z
    q = ents["usv_1"].cubes[0].pose.orientation
    assert q.z == pytest.approx(np.sin(np.pi / 4)) and q.w == pytest.approx(np.cos(np.pi / 4))
    pts = [(p.x, p.y, p.z) for p in ents["assignments"].lines[0].points]
    assert pts == [(0, 0, 5), (0, 0, 0), (10, 0, 5), (10, 0, 0)]  # UAV-1 -> USV-1, UAV-2 -> USV-2
    dmin = ents["dmin"]
    assert [s.pose.position.x for s in dmin.spheres] == [10.0, 10.8] and dmin.spheres[0].size.x == 1.0
    assert dmin.spheres[0].color.r > 0.8 and dmin.spheres[0].color.g < 0.2  # 0.8 m < D_min: red
    assert "0.80 m" in dmin.texts[0].text
    tf = b.transforms(fr)
    tfd = protobuf_decoder("foxglove.FrameTransforms", type(tf).get_schema().data)(tf.encode())
    assert sorted(t.child_frame_id for t in tfd.transforms) == ["uav_1", "uav_2", "uav_3", "usv_1", "usv_2", "usv_3"]
    fixes = {t: protobuf_decoder("foxglove.LocationFix", type(m).get_schema().data)(m.encode()) for t, m in b.fixes(fr)}
    assert fixes["/cduuf/usv/1/fix"].latitude == pytest.approx(DATUM[0], abs=1e-6)
    assert fixes["/cduuf/usv/2/fix"].longitude > DATUM[1]  # 10 m east


def test_schedule_scene_at_its_rate_metrics_every_tick():
    sched = ChannelSchedule(SceneBuilder(["size_m", "energy_wh"], 1.0, DATUM), 10.0)
    counts: dict[str, int] = {}
    t0 = 1_000.0
    for k in range(250):  # 10 s at 25 Hz
        snap, res = _tick(k * 0.04, [[0, 0, 5], [3, 0, 5]], (1, 2))
        for topic, _ in sched.step(frame_from_tick(snap, res, k, t0 + k * 0.04)):
            counts[topic] = counts.get(topic, 0) + 1
    assert counts[TOPIC_METRICS] == 250
    assert 99 <= counts[TOPIC_SCENE] <= 101 and counts[TOPIC_TF] == counts[TOPIC_SCENE]
    assert counts["/cduuf/uav/2/fix"] == counts[TOPIC_SCENE] and 10 <= counts[TOPIC_DATUM] <= 11
    with pytest.raises(ValueError, match="scene rate"):
        ChannelSchedule(sched.builder, 0.0)


def test_recorded_dicts_give_the_live_frame():
    snap, res = _tick(2.0, [[0, 0, 5], [3, 0, 5]], (1, 2))
    live = frame_from_tick(snap, res, 3, 1234.5)
    rec = frame_from_dicts(snapshot_to_dict(snap, 3), result_to_dict(res, 3, snap.t_s, snap.uav_ids), live.log_time_ns)
    b1, b2 = SceneBuilder(["size_m", "energy_wh"], 1.0, DATUM), SceneBuilder(["size_m", "energy_wh"], 1.0, DATUM)
    assert b1.scene(live).encode() == b2.scene(rec).encode()
    assert b1.metrics(live) == b2.metrics(rec)


def test_recording_carries_the_foxglove_channels(tmp_path):
    rec = Recorder(tmp_path / "rec", "paper-sinusoid", load_config(None), source="test", datum=DATUM)
    n = 60
    for k in range(n):
        snap, res = _tick(k * 0.04, [[0, 0, 5], [3, 0, 5]], (1, 2))
        rec.decision(snap, res, 1000.0 + k * 0.04)
    st = rec.close()
    assert st["errors"] == 0 and st["scene_frames"] == n
    seen: dict[str, tuple[str, str, str]] = {}
    counts: dict[str, int] = {}
    with open(tmp_path / "rec" / "fleet.mcap", "rb") as f:
        for schema, ch, msg in make_reader(f).iter_messages():
            seen[ch.topic] = (schema.name, schema.encoding, ch.message_encoding)
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
            if schema.encoding == "protobuf":
                m = protobuf_decoder(schema.name, schema.data)(msg.data)
                if ch.topic == TOPIC_SCENE:
                    assert {e.id for e in m.entities} >= {"uav_1", "usv_3", "assignments", "dmin"}
            elif ch.topic == TOPIC_METRICS:
                jsonschema.validate(json.loads(msg.data), METRICS_SCHEMA)
    assert seen[TOPIC_SCENE] == ("foxglove.SceneUpdate", "protobuf", "protobuf")
    assert seen[TOPIC_TF] == ("foxglove.FrameTransforms", "protobuf", "protobuf")
    assert seen[TOPIC_DATUM] == ("foxglove.LocationFix", "protobuf", "protobuf")
    assert seen["/cduuf/usv/3/fix"] == ("foxglove.LocationFix", "protobuf", "protobuf")
    assert seen[TOPIC_METRICS] == ("cduuf.LiveMetrics", "jsonschema", "json")
    assert seen["/cduuf/gcs/tick"] == ("cduuf.TickResult", "jsonschema", "json")  # the JSON channels stay
    assert counts[TOPIC_METRICS] == counts["/cduuf/gcs/tick"] == n
    assert 23 <= counts[TOPIC_SCENE] <= 25  # 2.4 s of log time at 10 Hz


def test_recorder_without_scene_channels(tmp_path):
    rec = Recorder(tmp_path / "rec", "paper-sinusoid", load_config(None), source="test", scene_hz=None)
    snap, res = _tick(0.0, [[0, 0, 5], [3, 0, 5]], (1, 2))
    rec.decision(snap, res, 1000.0)
    rec.close()
    with open(tmp_path / "rec" / "fleet.mcap", "rb") as f:
        topics = {ch.topic for _, ch, _ in make_reader(f).iter_messages()}
    assert TOPIC_SCENE not in topics and "/cduuf/gcs/tick" in topics


def test_packaged_layout_is_the_built_one():
    assert Path(LAYOUT_PATH).read_text() == build_layout()
    layout = json.loads(build_layout())
    text = json.dumps(layout)
    for path in ("/cduuf/scene", "/cduuf/datum", "/cduuf/metrics.landing_error_m.uav_5", "/cduuf/metrics.min_separation_m",
                 "/cduuf/metrics.solver_time_ms", "/cduuf/usv/6/fix"):
        assert path in text
