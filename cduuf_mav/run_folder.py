"""The run folder: ``trajectory.csv``, ``ticks.csv``, ``summary.json`` and the PNG figures.

:func:`write_trajectory_csv` / :func:`read_trajectory_csv` store and load the issue's
``trajectory.csv`` (exactly: ``t``; per UAV i ``uav{i}_x, _y, _z, _vx, _vy, _vz, _usv``; per USV j
``usv{j}_x, _y, _z`` and ``usv{j}_<feature name>``). Per-tick solver diagnostics go beside it in
``ticks.csv``. :func:`write_run` writes a whole run folder (CSV files, ``summary.json`` from
:func:`cduuf_mav.results.summarize`, figures from :mod:`cduuf_mav.plots`).

Frames and units: ENU metres (z up, sea surface z = 0), m/s, seconds; vehicle ids 1-based; an
empty ``_usv`` cell means "none".
"""

from __future__ import annotations

import csv
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cduuf_mav.fleet import FeatureRule, TickDiagnostics
from cduuf_mav.results import DEFAULT_D_MIN_M, Trajectory, summarize

TRAJECTORY_CSV = "trajectory.csv"
TICKS_CSV = "ticks.csv"
SUMMARY_JSON = "summary.json"
_TICK_FIELDS = ("status", "backend", "wall_time_s", "solver_time_s", "objective", "fallback", "switched", "message")


# ---- CSV ---------------------------------------------------------------------------------------
def trajectory_columns(uav_ids: Sequence[int], usv_ids: Sequence[int], feature_names: Sequence[str]) -> list[str]:
    """The ``trajectory.csv`` header, in order."""
    cols = ["t"]
    for i in uav_ids:
        cols += [f"uav{i}_{s}" for s in ("x", "y", "z", "vx", "vy", "vz", "usv")]
    for j in usv_ids:
        cols += [f"usv{j}_{s}" for s in ("x", "y", "z")]
        cols += [f"usv{j}_{name}" for name in feature_names]
    return cols


def write_trajectory_csv(path: str | Path, traj: Trajectory) -> Path:
    """Write ``trajectory.csv`` (one row per tick; an unassigned UAV has an empty ``_usv``).

    Built as one float matrix in column order and written row by row by ``csv`` (which writes a
    float as its ``repr``, the shortest text that reads back to the same value)."""
    path = Path(path)
    n_a, n_s, T = len(traj.uav_ids), len(traj.usv_ids), traj.n_ticks
    blocks: list[np.ndarray] = [np.asarray(traj.t_s, dtype=float).reshape(T, 1)]
    for i in range(n_a):
        blocks += [traj.uav_position_enu_m[:, i], traj.uav_velocity_enu_mps[:, i],
                   traj.assignment[:, i].reshape(T, 1).astype(float)]
    for j in range(n_s):
        blocks += [traj.usv_position_enu_m[:, j], traj.usv_features[:, j]]
    data = np.concatenate([np.asarray(b, dtype=float).reshape(T, -1) for b in blocks], axis=1) if T else None
    assign_cols = [1 + 7 * i + 6 for i in range(n_a)]
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(trajectory_columns(traj.uav_ids, traj.usv_ids, traj.feature_names))
        if data is None:
            return path
        rows: list[list[Any]] = data.tolist()
        assign = traj.assignment.tolist()
        for row, a in zip(rows, assign):
            for c, v in zip(assign_cols, a):
                row[c] = str(v) if v else ""
        w.writerows(rows)
    return path


def write_ticks_csv(path: str | Path, ticks: Sequence[TickDiagnostics], t_s: np.ndarray) -> Path:
    """Write per-tick diagnostics (``t`` and the TickDiagnostics fields) to ``ticks.csv``."""
    path = Path(path)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("t",) + _TICK_FIELDS)
        w.writerows(
            [float(t), d.status, d.backend, float(d.wall_time_s), float(d.solver_time_s),
             "" if d.objective is None else float(d.objective), int(d.fallback), int(d.switched), d.message]
            for t, d in zip(np.asarray(t_s, dtype=float).tolist(), ticks)
        )
    return path


def read_ticks_csv(path: str | Path) -> list[TickDiagnostics]:
    """Read ``ticks.csv`` back into TickDiagnostics (one per tick)."""
    out = []
    with Path(path).open(newline="") as fh:
        for r in csv.DictReader(fh):
            out.append(
                TickDiagnostics(
                    status=r["status"],  # type: ignore[arg-type]
                    backend=r["backend"],
                    wall_time_s=float(r["wall_time_s"]),
                    solver_time_s=float(r["solver_time_s"]),
                    objective=float(r["objective"]) if r["objective"] else None,
                    fallback=r["fallback"] == "1",
                    switched=r["switched"] == "1",
                    message=r["message"],
                )
            )
    return out


def read_trajectory_csv(
    path: str | Path,
    uav_features: np.ndarray | None = None,
    feature_rules: Sequence[FeatureRule] | None = None,
) -> Trajectory:
    """Read a ``trajectory.csv`` (ids and feature names come from the header). A ``ticks.csv``
    beside it, if present, fills ``Trajectory.ticks``."""
    path = Path(path)
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows or rows[0][:1] != ["t"]:
        raise ValueError(f"{path}: not a trajectory.csv (first column must be `t`)")
    header = rows[0]
    uav_ids = tuple(int(m.group(1)) for c in header if (m := re.fullmatch(r"uav(\d+)_x", c)))
    usv_ids = tuple(int(m.group(1)) for c in header if (m := re.fullmatch(r"usv(\d+)_x", c)))
    feature_names: tuple[str, ...] = ()
    if usv_ids:
        pre = f"usv{usv_ids[0]}_"
        feature_names = tuple(c[len(pre):] for c in header if c.startswith(pre) and c[len(pre):] not in ("x", "y", "z"))
    expected = trajectory_columns(uav_ids, usv_ids, feature_names)
    if header != expected:
        raise ValueError(f"{path}: unexpected columns; expected {len(expected)} columns starting {expected[:8]}")
    col = {c: k for k, c in enumerate(header)}
    body = rows[1:]
    n_a, n_s, n_f, T = len(uav_ids), len(usv_ids), len(feature_names), len(body)

    def num(name: str) -> np.ndarray:
        c = col[name]
        return np.array([float(r[c]) for r in body], dtype=float)

    q = np.zeros((T, n_a, 3))
    p = np.zeros((T, n_a, 3))
    a = np.zeros((T, n_a), dtype=int)
    for i, uid in enumerate(uav_ids):
        for d, s in enumerate("xyz"):
            q[:, i, d] = num(f"uav{uid}_{s}")
            p[:, i, d] = num(f"uav{uid}_v{s}")
        c = col[f"uav{uid}_usv"]
        a[:, i] = [int(r[c]) if r[c] else 0 for r in body]
    eta = np.zeros((T, n_s, 3))
    f = np.zeros((T, n_s, n_f))
    for j, sid in enumerate(usv_ids):
        for d, s in enumerate("xyz"):
            eta[:, j, d] = num(f"usv{sid}_{s}")
        for kf, name in enumerate(feature_names):
            f[:, j, kf] = num(f"usv{sid}_{name}")
    ticks_path = path.with_name(TICKS_CSV)
    ticks = read_ticks_csv(ticks_path) if ticks_path.exists() else None
    if ticks is not None and len(ticks) != T:
        ticks = None
    return Trajectory(
        t_s=num("t"),
        uav_ids=uav_ids,
        usv_ids=usv_ids,
        feature_names=feature_names,
        uav_position_enu_m=q,
        uav_velocity_enu_mps=p,
        assignment=a,
        usv_position_enu_m=eta,
        usv_features=f,
        ticks=ticks,
        uav_features=None if uav_features is None else np.asarray(uav_features, dtype=float),
        feature_rules=None if feature_rules is None else tuple(feature_rules),
    )


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_summary_json(path: str | Path, summary: dict[str, Any]) -> Path:
    """Write a :func:`summarize` dict (plus any extra keys) as JSON; non-finite floats as null."""

    def clean(o: Any) -> Any:
        if isinstance(o, float) and not math.isfinite(o):
            return None
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        return o

    path = Path(path)
    path.write_text(json.dumps(clean(summary), indent=2, default=_json_default) + "\n")
    return path


def write_run(
    folder: str | Path,
    traj: Trajectory,
    summary: dict[str, Any] | None = None,
    figures: bool = True,
    d_min_m: float = DEFAULT_D_MIN_M,
    title: str = "",
) -> dict[str, Path]:
    """Write a run folder: ``trajectory.csv``, ``ticks.csv`` (when diagnostics are known),
    ``summary.json`` and, with ``figures``, the PNG figures of :mod:`cduuf_mav.plots` (drawn in
    this process; ``cduuf sim`` and ``cduuf replay`` draw them in a
    :class:`~cduuf_mav.figure_process.FigureProcess` instead). Returns the written paths by
    name."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = {"trajectory": write_trajectory_csv(folder / TRAJECTORY_CSV, traj)}
    if traj.ticks is not None:
        out["ticks"] = write_ticks_csv(folder / TICKS_CSV, traj.ticks, traj.t_s)
    if summary is None:
        summary = summarize(traj, d_min_m=d_min_m)
    out["summary"] = write_summary_json(folder / SUMMARY_JSON, summary)
    if figures and traj.n_ticks:
        from cduuf_mav.plots import write_figures

        out.update(write_figures(folder, traj, d_min_m=d_min_m, title=title, summary=summary))
    return out
