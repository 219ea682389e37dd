"""Render a recording's Foxglove scene to a PNG with matplotlib (where the Foxglove app is not at
hand): the ``/cduuf/scene`` SceneUpdate nearest a mission time, decoded from the protobuf schema
the MCAP carries, drawn in 3D (the ENU world frame), with each vehicle's track so far from the
``/cduuf/tf`` transforms.

    python tools/render_scene.py runs/up-.../recording --t-s 4 --out docs/figures/foxglove-scene.png

Axes are scaled to the data each (not to one scale). Drawn: USV hulls (grey) and decks (the USV's
colour, true size, and a square marker), UAVs (their colour), the assignment lines,
the D_min spheres of the closest pair, labels; tracks thin. Needs ``protobuf`` (a test extra).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cduuf_mav.foxglove_view import TOPIC_METRICS, TOPIC_SCENE, TOPIC_TF
from cduuf_mav.foxglove_view.decode import protobuf_decoder


def read(mcap_path: Path) -> tuple[list[tuple[int, Any]], list[tuple[int, Any]], list[tuple[int, float]]]:
    """(log ns, SceneUpdate) list, (log ns, FrameTransforms) list, (log ns, mission t_s) list."""
    from mcap.reader import make_reader

    scenes: list[tuple[int, Any]] = []
    tfs: list[tuple[int, Any]] = []
    times: list[tuple[int, float]] = []
    decoders: dict[str, Any] = {}
    with open(mcap_path, "rb") as f:
        for schema, ch, msg in make_reader(f).iter_messages(topics=[TOPIC_SCENE, TOPIC_TF, TOPIC_METRICS]):
            if ch.topic == TOPIC_METRICS:
                times.append((msg.log_time, float(json.loads(msg.data)["t_s"])))
                continue
            if schema is None:
                continue
            dec = decoders.get(schema.name)
            if dec is None:
                dec = decoders[schema.name] = protobuf_decoder(schema.name, schema.data)
            (scenes if ch.topic == TOPIC_SCENE else tfs).append((msg.log_time, dec(msg.data)))
    return scenes, tfs, times


def _box(ax: Any, pose: Any, size: Any, color: Any, alpha: float) -> None:
    """The top face of a cube primitive, as a filled polygon (decks and hulls seen from above)."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # type: ignore[import-untyped]

    q = pose.orientation
    yaw = 2 * np.arctan2(q.z, q.w)
    c, s = np.cos(yaw), np.sin(yaw)
    hx, hy = size.x / 2, size.y / 2
    z = pose.position.z + size.z / 2
    pts = [(pose.position.x + c * dx - s * dy, pose.position.y + s * dx + c * dy, z)
           for dx, dy in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]
    ax.add_collection3d(Poly3DCollection([pts], facecolors=[(color.r, color.g, color.b, alpha)], edgecolors="k",
                                         linewidths=0.3))


def render(scene: Any, tracks: dict[str, np.ndarray], title: str, out: Path, elev: float, azim: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(9, 7), dpi=110)
    ax = fig.add_subplot(projection="3d")
    for name, xyz in sorted(tracks.items()):
        ax.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], lw=0.6, color="0.55" if name.startswith("usv") else "0.35", alpha=0.8)
    for e in scene.entities:
        for cube in e.cubes:
            deck = cube.size.z < 0.1
            _box(ax, cube.pose, cube.size, cube.color, 0.9 if deck else 0.35)
            if deck:  # a marker too: a 1 m deck is a speck at this scale
                p = cube.pose.position
                ax.scatter([p.x], [p.y], [p.z], s=30, marker="s", color=[(cube.color.r, cube.color.g, cube.color.b)],
                           edgecolors="k", linewidths=0.4, depthshade=False)
        for sp in e.spheres:
            p, col = sp.pose.position, (sp.color.r, sp.color.g, sp.color.b)
            if e.id == "dmin":  # a wireframe sphere of diameter D_min
                u, v = np.mgrid[0:2 * np.pi:16j, 0:np.pi:9j]
                r = sp.size.x / 2
                ax.plot_wireframe(p.x + r * np.cos(u) * np.sin(v), p.y + r * np.sin(u) * np.sin(v), p.z + r * np.cos(v),
                                  color=col, lw=0.5, alpha=0.8)
            else:
                ax.scatter([p.x], [p.y], [p.z], s=40, color=[col], edgecolors="k", linewidths=0.4, depthshade=False)
        for ln in e.lines:
            pts = np.array([(p.x, p.y, p.z) for p in ln.points])
            col = (ln.color.r, ln.color.g, ln.color.b)
            if e.id == "assignments":
                for a, b in zip(pts[0::2], pts[1::2]):
                    ax.plot(*zip(a, b), ls="--", lw=0.9, color="0.2")
            elif len(pts):
                ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], lw=1.2, color=col)
        for tx in e.texts:
            p = tx.pose.position
            ax.text(p.x, p.y, p.z, tx.text, fontsize=7 if e.id != "dmin" else 6.5)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_zlabel("up (m)")
    ax.view_init(elev=elev, azim=azim)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording", type=Path, help="a recording folder or its fleet.mcap")
    ap.add_argument("--t-s", type=float, default=4.0, help="mission time to show (s; default 4)")
    ap.add_argument("--out", type=Path, default=Path("foxglove-scene.png"), help="PNG to write")
    ap.add_argument("--elev", type=float, default=28.0, help="view elevation (deg)")
    ap.add_argument("--azim", type=float, default=-60.0, help="view azimuth (deg)")
    args = ap.parse_args(argv)
    path = args.recording / "fleet.mcap" if args.recording.is_dir() else args.recording
    try:
        scenes, tfs, times = read(path)
    except (OSError, ValueError) as exc:
        print(f"render_scene: {path}: {exc}", file=sys.stderr)
        return 2
    if not scenes or not times:
        print(f"render_scene: {path}: no {TOPIC_SCENE} / {TOPIC_METRICS} messages (recorded before the Foxglove "
              "channels, or with scene_hz None)", file=sys.stderr)
        return 2
    t_log = np.array([t for t, _ in times], dtype=np.int64)
    t_mis = np.array([m for _, m in times])
    target = int(t_log[int(np.argmin(np.abs(t_mis - args.t_s)))])
    k = int(np.argmin([abs(t - target) for t, _ in scenes]))
    when, scene = scenes[k]
    tracks: dict[str, list[tuple[float, float, float]]] = {}
    for t, msg in tfs:
        if t > when:
            break
        for tr in msg.transforms:
            tracks.setdefault(tr.child_frame_id, []).append((tr.translation.x, tr.translation.y, tr.translation.z))
    t_shown = float(t_mis[int(np.argmin(np.abs(t_log - when)))])
    run = path.resolve().parent
    run = run.parent if run.name == "recording" else run
    render(scene, {n: np.array(v) for n, v in tracks.items()}, f"{TOPIC_SCENE} at mission time {t_shown:.2f} s "
           f"({run.name})", args.out, args.elev, args.azim)
    print(f"wrote {args.out} (scene {k + 1} of {len(scenes)}, t = {t_shown:.2f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
