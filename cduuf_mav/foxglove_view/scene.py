"""Foxglove messages of one control tick: the 3D scene, the frame transforms, geodetic fixes
and the plottable numbers. No I/O: :mod:`cduuf_mav.foxglove_view.live` sends them over the
WebSocket, :mod:`cduuf_mav.recording.recorder` writes them into ``fleet.mcap``.

Frames: every entity is in ``world`` (ENU, x east, y north, z up, m about the fleet datum, sea
surface z = 0); ``world -> uav_<i>`` and ``world -> usv_<j>`` transforms let a panel follow a
vehicle (a USV's frame is turned by its course over ground). Units SI, ids 1-based.

The scene (``foxglove.SceneUpdate``, entity ids stable, so each update replaces the last):

- ``uav_<i>``: a sphere of the UAV's diagonal (at least 0.3 m) in its assigned USV's colour
  (grey when not controlled), labelled ``UAV-i``;
- ``usv_<j>``: the hull (a box under the surface) and the deck (a square of the platform side,
  ``size_m``, in the USV's colour; dark red while the USV is unavailable), labelled ``USV-j``;
- ``assignments``: a line from every assigned UAV to its USV;
- ``dmin``: spheres of diameter D_min around the two UAVs of the closest pair (they touch at
  exactly D_min), green at 1.5 D_min or more, orange below, red under D_min, with the distance.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cduuf_mav.foxglove_view import WORLD_FRAME, topic_uav_fix, topic_usv_fix

PALETTE = ((0.12, 0.47, 0.71), (1.00, 0.50, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.40, 0.74),
           (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))
"""Colour of USV j (and of the UAVs assigned to it): ``PALETTE[(j - 1) % len]``, RGB 0..1."""
GREY = (0.6, 0.6, 0.6)
UNAVAILABLE = (0.45, 0.05, 0.05)

METRICS_SCHEMA: dict[str, Any] = {
    "title": "cduuf.LiveMetrics",
    "description": "Plottable numbers of one control tick. Lengths m, times ms; per-vehicle maps keyed uav_<id> "
    "(1-based); null: not defined this tick (no assigned USV, fewer than two UAVs, a non-finite value).",
    "type": "object",
    "properties": {
        "tick": {"type": "integer"},
        "t_s": {"type": "number", "description": "mission time of the tick's snapshot (s)"},
        "landing_error_m": {"type": "object", "additionalProperties": {"type": ["number", "null"]},
                            "description": "distance from each UAV to its assigned USV (m)"},
        "assignment": {"type": "object", "additionalProperties": {"type": ["integer", "null"]}},
        "min_separation_m": {"type": ["number", "null"], "description": "closest UAV pair's distance (m)"},
        "closest_pair": {"type": "array", "items": {"type": "integer"}},
        "d_min_m": {"type": "number"},
        "solver_time_ms": {"type": ["number", "null"]},
        "tick_time_ms": {"type": ["number", "null"], "description": "the controller's tick wall time (ms)"},
        "status": {"type": "string"},
        "fallback": {"type": "boolean"},
        "fallback_total": {"type": "integer", "description": "fallback ticks so far in this stream"},
        "uavs_controlled": {"type": "integer"},
        "usvs_available": {"type": "integer"},
    },
    "required": ["tick", "t_s", "landing_error_m", "min_separation_m", "solver_time_ms", "fallback", "fallback_total"],
}


@dataclass(frozen=True)
class FleetFrame:
    """What one tick shows: positions (n, 3) ENU m, velocities ENU m/s, feature columns as
    ``feature_names``, the assignment (USV id per UAV, None none) and the tick's diagnostics."""

    log_time_ns: int
    tick: int
    t_s: float
    uav_ids: tuple[int, ...]
    uav_position_enu_m: np.ndarray
    uav_velocity_enu_mps: np.ndarray
    uav_features: np.ndarray
    uav_controlled: np.ndarray
    usv_ids: tuple[int, ...]
    usv_position_enu_m: np.ndarray
    usv_velocity_enu_mps: np.ndarray
    usv_features: np.ndarray
    usv_available: np.ndarray
    assignment: tuple[int | None, ...]
    status: str
    solver_time_s: float
    wall_time_s: float
    fallback: bool


def _f2(x: Any, n: int, m: int) -> np.ndarray:
    a = np.array(x, dtype=float)  # copies; None (a recorded non-finite) becomes NaN
    return a.reshape(n, m) if a.size else np.zeros((n, m))


def frame_from_tick(snapshot: Any, result: Any, tick: int, t_unix_s: float) -> FleetFrame:
    """A frame of a live tick (a ``FleetSnapshot`` and its ``TickResult``); arrays copied, so
    later changes to the snapshot cannot alter it."""
    d = result.diagnostics
    na, ns = len(snapshot.uav_ids), len(snapshot.usv_ids)
    return FleetFrame(
        log_time_ns=int(t_unix_s * 1e9), tick=int(tick), t_s=float(snapshot.t_s),
        uav_ids=tuple(int(i) for i in snapshot.uav_ids),
        uav_position_enu_m=_f2(snapshot.uav_position_enu_m, na, 3),
        uav_velocity_enu_mps=_f2(snapshot.uav_velocity_enu_mps, na, 3),
        uav_features=np.array(snapshot.uav_features, dtype=float),
        uav_controlled=np.array(snapshot.uav_controlled, dtype=bool),
        usv_ids=tuple(int(j) for j in snapshot.usv_ids),
        usv_position_enu_m=_f2(snapshot.usv_position_enu_m, ns, 3),
        usv_velocity_enu_mps=_f2(snapshot.usv_velocity_enu_mps, ns, 3),
        usv_features=np.array(snapshot.usv_features, dtype=float),
        usv_available=np.array(snapshot.usv_available, dtype=bool),
        assignment=tuple(None if a is None else int(a) for a in result.assignment),
        status=str(d.status), solver_time_s=float(d.solver_time_s), wall_time_s=float(d.wall_time_s),
        fallback=bool(d.fallback),
    )


def frame_from_dicts(snap: Mapping[str, Any], res: Mapping[str, Any], log_time_ns: int) -> FleetFrame:
    """A frame of a recorded tick (``mcap_log.snapshot_to_dict`` / ``result_to_dict`` output)."""
    na, ns = len(snap["uav_ids"]), len(snap["usv_ids"])
    dg = res.get("diagnostics") or {}
    nan = float("nan")
    return FleetFrame(
        log_time_ns=int(log_time_ns), tick=int(snap["tick"]), t_s=float(snap["t_s"]),
        uav_ids=tuple(int(i) for i in snap["uav_ids"]),
        uav_position_enu_m=_f2(snap["uav_position_enu_m"], na, 3),
        uav_velocity_enu_mps=_f2(snap["uav_velocity_enu_mps"], na, 3),
        uav_features=np.array(snap["uav_features"], dtype=float),
        uav_controlled=np.array(snap["uav_controlled"], dtype=bool),
        usv_ids=tuple(int(j) for j in snap["usv_ids"]),
        usv_position_enu_m=_f2(snap["usv_position_enu_m"], ns, 3),
        usv_velocity_enu_mps=_f2(snap["usv_velocity_enu_mps"], ns, 3),
        usv_features=np.array(snap["usv_features"], dtype=float),
        usv_available=np.array(snap["usv_available"], dtype=bool),
        assignment=tuple(None if a is None else int(a) for a in res["assignment"]),
        status=str(dg.get("status", "?")),
        solver_time_s=nan if dg.get("solver_time_s") is None else float(dg["solver_time_s"]),
        wall_time_s=nan if dg.get("wall_time_s") is None else float(dg["wall_time_s"]),
        fallback=bool(dg.get("fallback", False)),
    )


def _num(x: float, scale: float = 1.0, digits: int = 6) -> float | None:
    return round(float(x) * scale, digits) if math.isfinite(x) else None


def closest_pair(pos: np.ndarray) -> tuple[int, int, float] | None:
    """Row indices (k, l) of the closest pair of finite positions and their distance (m)."""
    ok = np.flatnonzero(np.isfinite(pos).all(axis=1))
    if len(ok) < 2:
        return None
    p = pos[ok]
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    d[np.diag_indices(len(ok))] = np.inf
    a, b = np.unravel_index(int(np.argmin(d)), d.shape)
    return int(ok[a]), int(ok[b]), float(d[a, b])


def course_rad(vel: np.ndarray) -> float:
    """Course over ground of an ENU velocity (rad from east, counter-clockwise); 0 when slower
    than 0.05 m/s."""
    vx, vy = float(vel[0]), float(vel[1])
    return math.atan2(vy, vx) if math.isfinite(vx + vy) and math.hypot(vx, vy) > 0.05 else 0.0


class SceneBuilder:
    """Builds one tick's messages. ``feature_names``: the feature columns (``size_m`` sizes the
    UAVs and decks); ``d_min_m``: D_min (m); ``datum``: (lat deg, lon deg, alt m) of the world
    frame's origin, or None for no geodetic fixes. Keeps the running fallback count, so feed
    every tick in order to :meth:`metrics`."""

    def __init__(self, feature_names: Sequence[str], d_min_m: float, datum: Sequence[float] | None) -> None:
        import foxglove.messages  # noqa: F401 - imported here (~0.1 s), not on the first build mid-mission

        from cduuf_mav.frames import LocalTangentPlane

        names = list(feature_names)
        self._size_col = names.index("size_m") if "size_m" in names else None
        self.d_min_m = float(d_min_m)
        self.datum = None if datum is None else (float(datum[0]), float(datum[1]), float(datum[2]))
        self._ltp = None if self.datum is None else LocalTangentPlane(self.datum)
        self.fallback_total = 0

    # ---- numbers -------------------------------------------------------------------------
    def metrics(self, fr: FleetFrame) -> dict[str, Any]:
        """The ``cduuf.LiveMetrics`` message of a frame (counts this frame's fallback)."""
        self.fallback_total += int(fr.fallback)
        usv_row = {j: k for k, j in enumerate(fr.usv_ids)}
        errors: dict[str, float | None] = {}
        for k, uid in enumerate(fr.uav_ids):
            j = fr.assignment[k] if k < len(fr.assignment) else None
            e = None
            if j is not None and j in usv_row:
                e = _num(float(np.linalg.norm(fr.uav_position_enu_m[k] - fr.usv_position_enu_m[usv_row[j]])))
            errors[f"uav_{uid}"] = e
        pair = closest_pair(fr.uav_position_enu_m)
        return {
            "tick": fr.tick, "t_s": round(fr.t_s, 6),
            "landing_error_m": errors,
            "assignment": {f"uav_{u}": (fr.assignment[k] if k < len(fr.assignment) else None) for k, u in enumerate(fr.uav_ids)},
            "min_separation_m": None if pair is None else _num(pair[2]),
            "closest_pair": [] if pair is None else [fr.uav_ids[pair[0]], fr.uav_ids[pair[1]]],
            "d_min_m": self.d_min_m,
            "solver_time_ms": _num(fr.solver_time_s, 1e3, 4), "tick_time_ms": _num(fr.wall_time_s, 1e3, 4),
            "status": fr.status, "fallback": fr.fallback, "fallback_total": self.fallback_total,
            "uavs_controlled": int(np.count_nonzero(fr.uav_controlled)),
            "usvs_available": int(np.count_nonzero(fr.usv_available)),
        }

    # ---- scene ---------------------------------------------------------------------------
    def _size(self, feats: np.ndarray, k: int, default: float) -> float:
        if self._size_col is None or feats.ndim != 2 or k >= len(feats):
            return default
        s = float(feats[k, self._size_col])
        return s if math.isfinite(s) and s > 0 else default

    def scene(self, fr: FleetFrame) -> Any:
        """The ``foxglove.SceneUpdate`` of a frame."""
        from foxglove.messages import (
            Color,
            CubePrimitive,
            LinePrimitive,
            LinePrimitiveLineType,
            Point3,
            Pose,
            Quaternion,
            SceneEntity,
            SceneUpdate,
            SpherePrimitive,
            TextPrimitive,
            Timestamp,
            Vector3,
        )

        ts = Timestamp(fr.log_time_ns // 1_000_000_000, fr.log_time_ns % 1_000_000_000)

        def color(rgb: tuple[float, float, float], a: float = 1.0) -> Any:
            return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)

        def pose(p: Sequence[float], yaw: float = 0.0) -> Any:
            return Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                        orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))

        def label(p: Sequence[float], text: str, dz: float) -> Any:
            return TextPrimitive(pose=pose((p[0], p[1], p[2] + dz)), billboard=True, font_size=14.0,
                                 scale_invariant=True, color=Color(r=1.0, g=1.0, b=1.0, a=1.0), text=text)

        def entity(eid: str, **prims: Any) -> Any:
            return SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id=eid, **prims)

        entities = []
        usv_rgb = {j: PALETTE[(j - 1) % len(PALETTE)] for j in fr.usv_ids}
        usv_row = {j: k for k, j in enumerate(fr.usv_ids)}
        for k, j in enumerate(fr.usv_ids):
            p = fr.usv_position_enu_m[k]
            if not np.isfinite(p).all():
                continue
            side = self._size(fr.usv_features, k, 1.0)
            yaw = course_rad(fr.usv_velocity_enu_mps[k])
            hull = CubePrimitive(pose=pose((p[0], p[1], p[2] - 0.2), yaw), size=Vector3(x=2 * side + 1.0, y=side + 0.4, z=0.4),
                                 color=color((0.85, 0.85, 0.9)))
            deck_rgb = usv_rgb[j] if bool(fr.usv_available[k]) else UNAVAILABLE
            deck = CubePrimitive(pose=pose((p[0], p[1], p[2] + 0.025), yaw), size=Vector3(x=side, y=side, z=0.05),
                                 color=color(deck_rgb))
            entities.append(entity(f"usv_{j}", cubes=[hull, deck], texts=[label(p, f"USV-{j}", 1.0)]))
        line_pts = []
        for k, u in enumerate(fr.uav_ids):
            p = fr.uav_position_enu_m[k]
            if not np.isfinite(p).all():
                continue
            tgt = fr.assignment[k] if k < len(fr.assignment) else None
            rgb = usv_rgb.get(tgt, GREY) if tgt is not None and bool(fr.uav_controlled[k]) else GREY
            d = max(0.3, self._size(fr.uav_features, k, 0.3))
            body = SpherePrimitive(pose=pose(p), size=Vector3(x=d, y=d, z=d / 3), color=color(rgb))
            entities.append(entity(f"uav_{u}", spheres=[body], texts=[label(p, f"UAV-{u}", 0.8)]))
            if tgt is not None and tgt in usv_row and np.isfinite(fr.usv_position_enu_m[usv_row[tgt]]).all():
                q = fr.usv_position_enu_m[usv_row[tgt]]
                line_pts += [Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])), Point3(x=float(q[0]), y=float(q[1]), z=float(q[2]))]
        entities.append(entity("assignments", lines=[LinePrimitive(
            type=LinePrimitiveLineType.LineList, pose=pose((0.0, 0.0, 0.0)), thickness=2.0, scale_invariant=True,
            points=line_pts, color=Color(r=1.0, g=1.0, b=1.0, a=0.7))]))
        pair = closest_pair(fr.uav_position_enu_m)
        if pair is not None:
            a, b, dist = pair
            dm = self.d_min_m
            rgb = (0.85, 0.1, 0.1) if dist < dm else ((1.0, 0.6, 0.0) if dist < 1.5 * dm else (0.2, 0.8, 0.3))
            pa, pb = fr.uav_position_enu_m[a], fr.uav_position_enu_m[b]
            mid = (pa + pb) / 2
            entities.append(entity(
                "dmin",
                spheres=[SpherePrimitive(pose=pose(pp), size=Vector3(x=dm, y=dm, z=dm), color=color(rgb, 0.3)) for pp in (pa, pb)],
                lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=pose((0.0, 0.0, 0.0)), thickness=2.0,
                                     scale_invariant=True, color=color(rgb),
                                     points=[Point3(x=float(v[0]), y=float(v[1]), z=float(v[2])) for v in (pa, pb)])],
                texts=[label(mid, f"UAV-{fr.uav_ids[a]}/UAV-{fr.uav_ids[b]} {dist:.2f} m (D_min {dm:g})", 0.5)]))
        return SceneUpdate(entities=entities)

    def transforms(self, fr: FleetFrame) -> Any:
        """``foxglove.FrameTransforms``: world -> uav_<i>, world -> usv_<j> (turned by the course)."""
        from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Timestamp, Vector3

        ts = Timestamp(fr.log_time_ns // 1_000_000_000, fr.log_time_ns % 1_000_000_000)
        out = []
        for prefix, ids, pos, vel in (("uav", fr.uav_ids, fr.uav_position_enu_m, None),
                                      ("usv", fr.usv_ids, fr.usv_position_enu_m, fr.usv_velocity_enu_mps)):
            for k, i in enumerate(ids):
                p = pos[k]
                if not np.isfinite(p).all():
                    continue
                yaw = 0.0 if vel is None else course_rad(vel[k])
                out.append(FrameTransform(timestamp=ts, parent_frame_id=WORLD_FRAME, child_frame_id=f"{prefix}_{i}",
                                          translation=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                          rotation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))))
        return FrameTransforms(transforms=out)

    def datum_fix(self, log_time_ns: int) -> Any:
        """``foxglove.LocationFix`` of the world frame's origin (None without a datum). A 3D
        panel with this as its location-fix topic and ``world`` as its ENU frame shows the scene
        on a map."""
        if self.datum is None:
            return None
        from foxglove.messages import LocationFix, Timestamp

        return LocationFix(timestamp=Timestamp(log_time_ns // 1_000_000_000, log_time_ns % 1_000_000_000),
                           frame_id=WORLD_FRAME, latitude=self.datum[0], longitude=self.datum[1], altitude=self.datum[2])

    def fixes(self, fr: FleetFrame) -> list[tuple[str, Any]]:
        """(topic, ``foxglove.LocationFix``) of every vehicle with a finite position ([] without a
        datum): for the Map panel."""
        if self._ltp is None:
            return []
        from foxglove.messages import Color, LocationFix, Timestamp

        ts = Timestamp(fr.log_time_ns // 1_000_000_000, fr.log_time_ns % 1_000_000_000)
        out = []
        for prefix, topic, ids, pos, rgbs in (
            ("uav", topic_uav_fix, fr.uav_ids, fr.uav_position_enu_m, [GREY] * len(fr.uav_ids)),
            ("usv", topic_usv_fix, fr.usv_ids, fr.usv_position_enu_m, [PALETTE[(j - 1) % len(PALETTE)] for j in fr.usv_ids]),
        ):
            for k, i in enumerate(ids):
                p = pos[k]
                if not np.isfinite(p).all():
                    continue
                lat, lon, alt = self._ltp.to_geodetic(float(p[0]), float(p[1]), float(p[2]))
                r, g, b = rgbs[k]
                out.append((topic(i), LocationFix(timestamp=ts, frame_id=f"{prefix}_{i}", latitude=lat,
                                                  longitude=lon, altitude=alt, color=Color(r=r, g=g, b=b, a=1.0))))
        return out



def _next_due(due: int | None, t: int, period: int) -> int:
    """The next due time after emitting at ``t``: one period on (phase kept), or one period
    after ``t`` when the stream fell behind."""
    nxt = t + period if due is None else due + period
    return nxt if nxt > t else t + period


class ChannelSchedule:
    """Which messages each tick emits: the metrics every tick; the scene, transforms and vehicle
    fixes when ``1 / scene_hz`` of log time has passed since the last; the datum's fix at
    :data:`~cduuf_mav.foxglove_view.DATUM_HZ`. The same schedule feeds the live view and the
    recording, so both carry the same channels at the same rates."""

    def __init__(self, builder: SceneBuilder, scene_hz: float) -> None:
        from cduuf_mav.foxglove_view import DATUM_HZ

        if not scene_hz > 0:
            raise ValueError(f"scene rate must be > 0 Hz, got {scene_hz}")
        self.builder = builder
        self._scene_ns = int(1e9 / float(scene_hz))
        self._datum_ns = int(1e9 / DATUM_HZ)
        self._next_scene: int | None = None
        self._next_datum: int | None = None

    def step(self, fr: FleetFrame) -> list[tuple[str, Any]]:
        """(topic, message) pairs of one frame: a dict for ``/cduuf/metrics``, a foxglove message
        object (``.encode()``, ``.get_schema()``) for the others. Frames must come in order."""
        from cduuf_mav.foxglove_view import TOPIC_DATUM, TOPIC_METRICS, TOPIC_SCENE, TOPIC_TF

        t = fr.log_time_ns
        out: list[tuple[str, Any]] = [(TOPIC_METRICS, self.builder.metrics(fr))]
        if self._next_scene is None or t >= self._next_scene:
            self._next_scene = _next_due(self._next_scene, t, self._scene_ns)
            out.append((TOPIC_SCENE, self.builder.scene(fr)))
            out.append((TOPIC_TF, self.builder.transforms(fr)))
            out.extend(self.builder.fixes(fr))
        if self.builder.datum is not None and (self._next_datum is None or t >= self._next_datum):
            self._next_datum = _next_due(self._next_datum, t, self._datum_ns)
            out.append((TOPIC_DATUM, self.builder.datum_fix(t)))
        return out
