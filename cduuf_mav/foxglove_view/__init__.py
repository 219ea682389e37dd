"""The fleet in Foxglove: a live view over the Foxglove WebSocket protocol (``cduuf gcs
--foxglove``, ``cduuf up --foxglove``) and the same channels in a recording's ``fleet.mcap``.

- :mod:`.scene`: builds the messages (Foxglove's well-known schemas and a JSON metrics
  message) from one control tick; no I/O.
- :mod:`.live`: the WebSocket server (``foxglove-sdk``) and its publisher thread.
- :mod:`.layout`: the Foxglove layout shipped with the package (``layout.json``).

Channels (docs/recording.md, *Foxglove channels*):

| topic | schema | rate |
|---|---|---|
| ``/cduuf/scene`` | ``foxglove.SceneUpdate`` | scene rate (10 Hz) |
| ``/cduuf/tf`` | ``foxglove.FrameTransforms`` | scene rate |
| ``/cduuf/datum`` | ``foxglove.LocationFix`` | 1 Hz |
| ``/cduuf/uav/<id>/fix``, ``/cduuf/usv/<id>/fix`` | ``foxglove.LocationFix`` | scene rate |
| ``/cduuf/metrics`` | ``cduuf.LiveMetrics`` (JSON) | every control tick |
"""

from __future__ import annotations

DEFAULT_PORT = 8765
"""The Foxglove app's default WebSocket port (``ws://localhost:8765``)."""
DEFAULT_SCENE_HZ = 10.0
"""Rate of the scene, transform and vehicle-fix channels (Hz); the metrics go out every tick."""
DATUM_HZ = 1.0
"""Rate of the datum's LocationFix (Hz)."""

TOPIC_SCENE = "/cduuf/scene"
TOPIC_TF = "/cduuf/tf"
TOPIC_DATUM = "/cduuf/datum"
TOPIC_METRICS = "/cduuf/metrics"
WORLD_FRAME = "world"
"""The fleet's ENU frame (x east, y north, z up, m about the datum)."""


def topic_uav_fix(uav_id: int) -> str:
    """LocationFix topic of UAV ``uav_id`` (1-based)."""
    return f"/cduuf/uav/{int(uav_id)}/fix"


def topic_usv_fix(usv_id: int) -> str:
    """LocationFix topic of USV ``usv_id`` (1-based)."""
    return f"/cduuf/usv/{int(usv_id)}/fix"
