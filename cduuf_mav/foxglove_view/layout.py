"""The Foxglove layout shipped with the package (``layout.json`` beside this file), built with
the SDK's ``foxglove.layouts``: the 3D scene (``world`` frame, placed on the map by the datum's
LocationFix), a map of the vehicles' fixes, and plots of the landing errors, the closest pair's
separation against D_min, and the solver and tick times (the 3D panel reads the transforms
on ``/cduuf/tf`` by itself). Import it in Foxglove (Layouts >
Import from file). ``python -m cduuf_mav.foxglove_view.layout`` rewrites the file."""

from __future__ import annotations

import json
from pathlib import Path

from cduuf_mav.foxglove_view import (
    TOPIC_DATUM,
    TOPIC_METRICS,
    TOPIC_SCENE,
    WORLD_FRAME,
    topic_uav_fix,
    topic_usv_fix,
)

LAYOUT_PATH = Path(__file__).with_name("layout.json")
"""The packaged layout file."""


def build_layout(n_uav: int = 5, n_usv: int = 6) -> str:
    """The layout as indented JSON, plotting UAVs 1..``n_uav`` and mapping USVs 1..``n_usv``."""
    import foxglove.layouts as fl

    m = TOPIC_METRICS
    three_d = fl.ThreeDeePanel(title="fleet (ENU world frame)", config=fl.ThreeDeeConfig(
        follow_tf=WORLD_FRAME, fixed_frame=WORLD_FRAME, location_fix_topic=TOPIC_DATUM, enu_frame_id=WORLD_FRAME,
        topics={TOPIC_SCENE: fl.BaseRendererSceneUpdateTopicSettings(visible=True)},
        camera_state=fl.ThreeDeeCameraState(distance=70.0, perspective=True, phi=55.0, theta_offset=45.0,
                                            target=(0.0, 0.0, 5.0)),
    ))
    errors = fl.PlotPanel(title="landing error (m)", config=fl.PlotConfig(show_legend=True, paths=[
        fl.PlotSeries(value=f"{m}.landing_error_m.uav_{i}", label=f"UAV-{i}") for i in range(1, n_uav + 1)]))
    separation = fl.PlotPanel(title="closest UAV pair (m)", config=fl.PlotConfig(show_legend=True, paths=[
        fl.PlotSeries(value=f"{m}.min_separation_m", label="min separation"),
        fl.PlotSeries(value=f"{m}.d_min_m", label="D_min")]))
    timing = fl.PlotPanel(title="controller (ms) and fallbacks", config=fl.PlotConfig(show_legend=True, paths=[
        fl.PlotSeries(value=f"{m}.solver_time_ms", label="solver"),
        fl.PlotSeries(value=f"{m}.tick_time_ms", label="tick"),
        fl.PlotSeries(value=f"{m}.fallback_total", label="fallback ticks")]))
    fixes = [topic_uav_fix(i) for i in range(1, n_uav + 1)] + [topic_usv_fix(j) for j in range(1, n_usv + 1)]
    map_panel = fl.MapPanel(title="fleet on the map", config=fl.MapConfig(
        layer="map", zoom_level=19.0, follow_topic=topic_usv_fix(1),
        topic_config={t: fl.MapTopicSettings() for t in fixes}))
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three_d),
        fl.SplitItem(proportion=2, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(content=errors), fl.SplitItem(content=separation), fl.SplitItem(content=timing),
            fl.SplitItem(content=map_panel)])),
    ]))
    return json.dumps(json.loads(layout.to_json()), indent=2) + "\n"


if __name__ == "__main__":
    LAYOUT_PATH.write_text(build_layout())
    print(f"wrote {LAYOUT_PATH}")
