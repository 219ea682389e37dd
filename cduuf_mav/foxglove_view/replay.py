"""A recording's control ticks served to the Foxglove live view at recorded pace (``cduuf replay
RECORDING --live --foxglove [PORT]``, beside the MAVLink re-emission)."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any


def builder_for_recording(folder: str | Path) -> Any:
    """The :class:`~cduuf_mav.foxglove_view.scene.SceneBuilder` of a recording folder: its
    feature rules and D_min from the manifest, its datum from the manifest's ``extra`` or else
    from its scenario (None if neither). Raises ``RecordingError`` / ``OSError`` on a bad folder."""
    from cduuf_mav.foxglove_view.scene import SceneBuilder
    from cduuf_mav.recording.manifest import read_manifest

    man = read_manifest(folder)
    datum = man.extra.get("datum")
    if datum is None:
        try:
            from cduuf_mav.scenario import load_scenario

            datum = load_scenario(man.scenario).datum
        except Exception:  # noqa: BLE001 - an unknown scenario: no geodetic fixes
            datum = None
    d_min = man.config.get("d_min_m")
    return SceneBuilder([r.name for r in man.feature_rules], float(d_min) if isinstance(d_min, (int, float)) else 1.0,
                        None if datum is None else tuple(float(x) for x in datum))


def serve_ticks(folder: str | Path, live: Any, *, speed: float, stop: threading.Event,
                t0_recorded_unix_s: float | None = None) -> int:
    """Hand every recorded tick of ``folder``'s MCAP (snapshot and result) to ``live`` at
    ``speed`` x recorded pace from now (<= 0: as fast as possible), the recorded time
    ``t0_recorded_unix_s`` (default: the first tick's) being now. Ends early when ``stop`` is set.
    Returns the ticks handed over."""
    from cduuf_mav.recording.manifest import read_manifest
    from cduuf_mav.recording.mcap_log import read_mcap

    res = read_mcap(read_manifest(folder).mcap_path, with_usv=False)
    ticks = [t for t in res.ticks if t.result is not None]
    if not ticks:
        return 0
    t0_rec = ticks[0].log_time_ns * 1e-9 if t0_recorded_unix_s is None else float(t0_recorded_unix_s)
    paced = speed > 0 and speed != float("inf")
    start = time.monotonic()
    n = 0
    for t in ticks:
        if paced:
            wait = start + (t.log_time_ns * 1e-9 - t0_rec) / speed - time.monotonic()
            if wait > 0 and stop.wait(wait):
                break
        if stop.is_set():
            break
        live.decision(t.snapshot, t.result, t.log_time_ns * 1e-9)
        n += 1
    return n
