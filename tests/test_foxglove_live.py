"""The live view during a real ``cduuf up --foxglove`` run (emulators, ground station, Zenoh on
loopback): a Foxglove WebSocket protocol client subscribes, receives the scene and numeric
channels at their rates (judged on the messages' own log times: one metrics message per tick,
the scene at 10 Hz) and decodes them; the run's ``fleet.mcap``, read back with the ``mcap``
package, carries the same channels and schemas. And a taken port gives a clear error naming
``--foxglove``. Ports 30500-30599."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from cduuf_mav.foxglove_view import TOPIC_DATUM, TOPIC_METRICS, TOPIC_SCENE, TOPIC_TF
from cduuf_mav.foxglove_view.decode import protobuf_decoder
from cduuf_mav.foxglove_view.scene import METRICS_SCHEMA
from foxglove_client import collect
from gcs_procs import PY, describe, reap, wait_gone

pytestmark = [pytest.mark.integration, pytest.mark.timeout(200)]

API, LOCAL, ZENOH, FOXGLOVE = 30500, 30520, 30540, 30560
FOXGLOVE_CHANNELS = {TOPIC_SCENE: "foxglove.SceneUpdate", TOPIC_TF: "foxglove.FrameTransforms",
                     TOPIC_DATUM: "foxglove.LocationFix", TOPIC_METRICS: "cduuf.LiveMetrics"}


def _is_foxglove_topic(topic: str) -> bool:
    return topic in FOXGLOVE_CHANNELS or topic.endswith("/fix")


def test_live_view_during_cduuf_up_and_the_same_channels_in_the_recording(tmp_path):
    fleet = "tfoxup"
    out = tmp_path / "run"
    argv = PY + ["up", "--out", str(out), "--api-port-base", str(API), "--api-local-base", str(LOCAL),
                 "--zenoh-port", str(ZENOH), "--fleet", fleet, "--time-limit", "30", "--no-figures",
                 "--foxglove", str(FOXGLOVE)]
    with open(tmp_path / "up.out", "wb") as o, open(tmp_path / "up.err", "wb") as e:
        p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=o, stderr=e, start_new_session=True)
        try:
            got = collect(f"ws://127.0.0.1:{FOXGLOVE}", set(FOXGLOVE_CHANNELS), prefixes=("/cduuf/uav/", "/cduuf/usv/"),
                          connect_s=60.0, advertise_s=30.0, collect_s=8.0)
            code = p.wait(timeout=150)
        finally:
            reap(p)
    left = wait_gone(fleet, 10.0)
    err = (tmp_path / "up.err").read_text(errors="replace")
    assert not left, f"orphans: {describe(left)}"
    assert code == 0, err[-2000:]
    assert f"Foxglove live view on ws://127.0.0.1:{FOXGLOVE}" in err

    # ---- live: advertised with their schemas, received at their rates, decoded ----
    assert got.subprotocol in ("foxglove.sdk.v1", "foxglove.websocket.v1")
    for topic, schema in FOXGLOVE_CHANNELS.items():
        assert got.channels[topic]["schemaName"] == schema, got.channels[topic]
        assert len(got.messages.get(topic, [])) > 0, f"nothing received on {topic}"
    metrics = [json.loads(b) for _, b in got.messages[TOPIC_METRICS]]
    for m in metrics:
        jsonschema.validate(m, METRICS_SCHEMA)
    ticks = [m["tick"] for m in metrics]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks))), "a tick's metrics went missing"
    assert len(ticks) >= 25, len(ticks)  # 8 s of collection at 25 Hz, whatever the load
    assert set(metrics[-1]["landing_error_m"]) == {f"uav_{i}" for i in range(1, 6)}
    assert metrics[-1]["d_min_m"] == 1.0 and metrics[-1]["min_separation_m"] > 0
    # rates on the messages' log times (the ticks' times): metrics every tick, scene at 10 Hz
    mt = [t for t, _ in got.messages[TOPIC_METRICS]]
    st = [t for t, _ in got.messages[TOPIC_SCENE] if mt[0] <= t <= mt[-1]]
    span_s = (mt[-1] - mt[0]) / 1e9
    tick_hz = (len(mt) - 1) / span_s
    assert 20.0 <= tick_hz <= 26.0, tick_hz  # the ground station's 25 Hz, in its own clock
    assert abs(len(st) - 10.0 * span_s) <= 2 + 0.1 * 10.0 * span_s, (len(st), span_s)
    scene_dec = protobuf_decoder("foxglove.SceneUpdate", got.schema_bytes(TOPIC_SCENE))
    ids = {e.id for e in scene_dec(got.messages[TOPIC_SCENE][-1][1]).entities}
    assert ids >= {f"uav_{i}" for i in range(1, 6)} | {f"usv_{j}" for j in range(1, 7)} | {"assignments", "dmin"}, ids
    tf_dec = protobuf_decoder("foxglove.FrameTransforms", got.schema_bytes(TOPIC_TF))
    assert len(tf_dec(got.messages[TOPIC_TF][-1][1]).transforms) == 11
    fix_dec = protobuf_decoder("foxglove.LocationFix", got.schema_bytes(TOPIC_DATUM))
    datum = fix_dec(got.messages[TOPIC_DATUM][-1][1])
    assert (datum.latitude, datum.longitude) == (30.5, 114.4) and datum.frame_id == "world"
    assert len(got.messages.get("/cduuf/uav/1/fix", [])) > 0 and len(got.messages.get("/cduuf/usv/6/fix", [])) > 0

    # ---- the recording: the same channels and schemas, decodable ----
    rec_schema: dict[str, tuple[str, str]] = {}
    counts: dict[str, int] = {}
    with open(out / "recording" / "fleet.mcap", "rb") as f:
        for schema, ch, msg in make_reader(f).iter_messages():
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
            if not _is_foxglove_topic(ch.topic):
                continue
            rec_schema[ch.topic] = (schema.name, ch.message_encoding)
            if ch.message_encoding == "protobuf":
                protobuf_decoder(schema.name, schema.data)(msg.data)
            else:
                jsonschema.validate(json.loads(msg.data), METRICS_SCHEMA)
    live_schema = {t: (c["schemaName"], c["encoding"]) for t, c in got.channels.items() if _is_foxglove_topic(t)}
    assert rec_schema == live_schema
    assert counts[TOPIC_METRICS] == counts["/cduuf/gcs/tick"] == counts["/cduuf/gcs/snapshot"]
    s = json.loads((out / "summary.json").read_text())
    assert counts["/cduuf/gcs/tick"] == s["gcs"]["ticks"]


def _taken(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", port))
    s.listen(1)
    return s


def test_up_refuses_a_taken_foxglove_port(tmp_path):
    with _taken(30570):
        res = subprocess.run(PY + ["up", "--out", str(tmp_path / "run"), "--api-port-base", "30580",
                                   "--api-local-base", "30590", "--fleet", "tfoxtaken", "--foxglove", "30570"],
                             capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr
    assert "--foxglove 30570: TCP port 30570 on 127.0.0.1 is already in use" in res.stderr
    assert "pass --foxglove PORT" in res.stderr


def test_gcs_refuses_a_taken_foxglove_port(tmp_path):
    with _taken(30571):
        res = subprocess.run([sys.executable, "-m", "cduuf_mav.cli", "gcs", "--scenario", "paper-sinusoid", "--out",
                              str(tmp_path / "run"), "--no-record", "--api-port-base", "30580", "--foxglove", "30571"],
                             capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr
    assert "--foxglove 30571: TCP port 30571 on 127.0.0.1 is already in use" in res.stderr
    assert not Path(tmp_path / "run" / "summary.json").exists()


def test_replay_live_serves_the_recorded_ticks_to_foxglove(tmp_path):
    import numpy as np

    from cduuf_mav.config import load_config
    from cduuf_mav.fleet import FleetSnapshot, TickDiagnostics, TickResult
    from cduuf_mav.recording import Recorder

    rec = Recorder(tmp_path / "rec", "paper-sinusoid", load_config(None), source="test")
    n = 250  # 10 s at 25 Hz
    for k in range(n):
        snap = FleetSnapshot(
            t_s=k * 0.04, uav_ids=(1, 2), uav_position_enu_m=np.array([[k * 0.01, 0, 10], [0, 3, 10]]),
            uav_velocity_enu_mps=np.zeros((2, 3)), uav_features=np.tile([0.3, 70.0], (2, 1)),
            uav_accel_limit_mps2=np.full(2, 10.0), usv_ids=(1, 2), usv_position_enu_m=np.array([[0, 0, 0], [5, 0, 0]], float),
            usv_velocity_enu_mps=np.zeros((2, 3)), usv_accel_enu_mps2=np.zeros((2, 3)), usv_features=np.tile([1.0, 200.0], (2, 1)))
        rec.decision(snap, TickResult(np.zeros((2, 3)), (1, 2), TickDiagnostics("optimal", "gurobi", 0.001, 0.0005)),
                     1000.0 + k * 0.04)
    rec.close()
    p = subprocess.Popen(PY + ["replay", str(tmp_path / "rec"), "--live", "--udp", "127.0.0.1:30595", "--speed", "1",
                               "--foxglove", "30596"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        got = collect("ws://127.0.0.1:30596", {TOPIC_SCENE, TOPIC_METRICS}, connect_s=20.0, advertise_s=10.0, collect_s=3.0)
        out, err = p.communicate(timeout=60)
    finally:
        reap(p)
    assert p.returncode == 0, err
    assert "Foxglove live view on ws://127.0.0.1:30596" in out and f"served {n} ticks to Foxglove" in out, out
    ticks = [json.loads(b)["tick"] for _, b in got.messages[TOPIC_METRICS]]
    assert len(ticks) >= 10 and ticks == list(range(ticks[0], ticks[0] + len(ticks)))
    t_s = [json.loads(b)["t_s"] for _, b in got.messages[TOPIC_METRICS]]
    assert all(abs(b - a - 0.04) < 1e-6 for a, b in zip(t_s, t_s[1:]))  # the recorded ticks, in order
    assert got.messages[TOPIC_SCENE]


def test_replay_foxglove_needs_live(tmp_path):
    res = subprocess.run(PY + ["replay", str(tmp_path), "--foxglove", "30597"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "use it with --live" in res.stderr
