"""PNG figures of a run, like the paper's Figs. 3-7, plus what a reviewer asks for (matplotlib,
Agg backend, no display).

- ``trajectories_3d.png``: UAV and USV paths in 3D (ENU m), starts and ends keyed (Figs. 3a, 5).
- ``top_view.png``: the same seen from above (Fig. 3b).
- ``landing_errors.png``: |q_i - eta_j| to the assigned USV over time, log scale, with the
  events (USV feature changes, landings) marked (Figs. 4, 6 top).
- ``inter_uav_distances.png``: every |q_i - q_k| over time with D_min drawn; the closest pairs
  in colour, the others grey (Figs. 4, 6, 7).
- ``assignment_timeline.png``: which USV each UAV is assigned to over time, one colour per
  USV, with USV feature changes (the paper's charging failure) and touchdowns marked.
- ``accelerations.png``: each UAV's commanded acceleration (largest axis, m/s^2) against its
  per-axis limit xi (only when the commands are known: not for a ``trajectory.csv`` read back).
- ``solver_times.png``: per-tick solver and tick wall time (ms, log) against the control period
  (the tick's deadline), non-optimal ticks marked (only when the tick diagnostics are known).
- ``altitude.png``: each UAV's height with its matched deck's and the corridor floor
  (cduuf_mav/altitude_plot.py).
- ``summary_page.png``: one page of the above (top view, 3D, timeline, key numbers, errors,
  distances, accelerations, solver time, and a slot for an altitude figure), composed from their
  PNGs.

A figure whose data is absent is not written (:func:`figure_plan` says which and why), so no
file is an empty panel. Drawing is kept cheap: no ``loc="best"`` legends (each one searches
every data point), fixed margins instead of ``tight_layout`` (which draws twice), long series
thinned to at most :data:`MAX_POINTS` samples for lines (minima are found on the full data).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import NullLocator

from cduuf_mav.altitude_plot import plot_altitude
from cduuf_mav.results import DEFAULT_LANDING_THRESHOLD_M, Trajectory

DPI = 100
MAX_POINTS = 1200
"""Line plots thin a series to at most this many samples (every k-th tick, the last kept)."""
CLOSEST_PAIRS = 3
"""The distance plot colours this many closest pairs; the others are drawn thin and grey."""

_UAV_COLORS = plt.get_cmap("tab10")
# USVs: a palette distinct from the UAVs' (Okabe-Ito, readable by colour-blind readers), then tab20b
_USV_PALETTE = ("#E69F00", "#56B4E9", "#009E73", "#F0E442", "#0072B2", "#D55E00", "#CC79A7", "#000000")


def _uav_color(i: int) -> tuple[float, ...]:
    return _UAV_COLORS(i % 10)


def _usv_color(j: int) -> Any:
    return _USV_PALETTE[j] if j < len(_USV_PALETTE) else plt.get_cmap("tab20b")((j - len(_USV_PALETTE)) % 20)


def _assignment_text(traj: Trajectory) -> str:
    a = traj.assignment[-1]
    return "final {" + ",".join("-" if v == 0 else str(int(v)) for v in a) + "}"


def _thin(traj: Trajectory) -> np.ndarray:
    """Tick indices to draw lines with: every k-th tick so that at most MAX_POINTS, plus the last."""
    n = traj.n_ticks
    if n <= MAX_POINTS:
        return np.arange(n)
    idx = np.arange(0, n, int(math.ceil(n / MAX_POINTS)))
    return idx if idx[-1] == n - 1 else np.append(idx, n - 1)


# ---- events --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Event:
    """A moment worth marking: a USV's feature change (``kind`` "feature", the paper's charging
    failure), a UAV's touchdown ("touchdown", from the ground station) or landing ("landed": its
    error below the threshold from then on)."""

    t_s: float
    kind: str
    label: str
    uav: int | None = None
    usv: int | None = None


def run_events(traj: Trajectory, summary: dict[str, Any] | None = None) -> list[Event]:
    """The run's events in time order: USV feature changes (from the trajectory), touchdowns
    (``summary["gcs"]["touchdowns"]``) or else landing times (``summary["landing_time_s"]``)."""
    out: list[Event] = []
    f = traj.usv_features
    if traj.n_ticks > 1 and f.size:
        changed = np.argwhere(np.any(f[1:] != f[:-1], axis=2))
        for k, j in changed:
            cols = np.flatnonzero(f[k + 1, j] != f[k, j])
            what = ", ".join(f"{traj.feature_names[c]} {f[k, j, c]:g} -> {f[k + 1, j, c]:g}" for c in cols)
            out.append(Event(float(traj.t_s[k + 1]), "feature", f"USV{traj.usv_ids[j]} {what}", usv=traj.usv_ids[j]))
    s = summary or {}
    tds = (s.get("gcs") or {}).get("touchdowns") if isinstance(s.get("gcs"), dict) else None
    if tds:
        for u, td in tds.items():
            out.append(Event(float(td["t_s"]), "touchdown", f"UAV{u} down on USV{td['usv']}", uav=int(u), usv=int(td["usv"])))
    elif s.get("landing_time_s"):
        for uid, t in zip(traj.uav_ids, s["landing_time_s"]):
            if t is not None:
                out.append(Event(float(t), "landed", f"UAV{uid} landed", uav=uid))
    return sorted(out, key=lambda e: e.t_s)


def _landing_times(traj: Trajectory, threshold_m: float = DEFAULT_LANDING_THRESHOLD_M) -> list[float | None]:
    err = traj.landing_errors_m()
    out: list[float | None] = []
    for i in range(len(traj.uav_ids)):
        ok = np.isfinite(err[:, i]) & (err[:, i] < threshold_m)
        if not ok.size or not ok[-1]:
            out.append(None)
            continue
        bad = np.flatnonzero(~ok)
        out.append(float(traj.t_s[bad[-1] + 1]) if len(bad) else float(traj.t_s[0]))
    return out


def _events_or_landings(traj: Trajectory, summary: dict[str, Any] | None) -> list[Event]:
    ev = run_events(traj, summary)
    if not any(e.kind in ("touchdown", "landed") for e in ev):
        ev += [Event(t, "landed", f"UAV{uid} landed", uav=uid) for uid, t in zip(traj.uav_ids, _landing_times(traj))
               if t is not None]
    return sorted(ev, key=lambda e: e.t_s)


def _mark_feature_events(ax: Axes, events: Sequence[Event], t_s: np.ndarray | None = None) -> Line2D | None:
    """Vertical dotted lines at USV feature changes, labelled (to the left of the line in the
    last third of ``t_s``'s span, so the label stays inside); returns a legend handle (or None)."""
    h = None
    t0, t1 = (float(t_s[0]), float(t_s[-1])) if t_s is not None and len(t_s) else (0.0, 0.0)
    for e in events:
        if e.kind == "feature":
            h = ax.axvline(e.t_s, color="0.2", ls=":", lw=1.2)
            left = t1 > t0 and e.t_s > t0 + 0.66 * (t1 - t0)
            ax.annotate(e.label, (e.t_s, 1.0), xycoords=("data", "axes fraction"), xytext=(-3 if left else 3, -10),
                        textcoords="offset points", fontsize=7, color="0.2", ha="right" if left else "left")
    if h is not None:
        h.set_label("USV feature change")
    return h


# ---- panels: each draws onto one axis (used by its own figure and by the summary page) ------------
def draw_top_view(ax: Axes, traj: Trajectory, title: str = "") -> None:
    """Top view (x-y, ENU m); squares: USV starts, circles: UAV starts, crosses: UAV ends."""
    idx = _thin(traj)
    for j, sid in enumerate(traj.usv_ids):
        e = traj.usv_position_enu_m[idx, j]
        ax.plot(e[:, 0], e[:, 1], "--", color=_usv_color(j), lw=1, alpha=0.8)
        ax.plot(*e[0, :2], "s", color=_usv_color(j), ms=5)
        ax.annotate(f"USV{sid}", (e[-1, 0], e[-1, 1]), color="0.25", fontsize=8, xytext=(3, 3), textcoords="offset points")
    handles: list[Any] = []
    for i, uid in enumerate(traj.uav_ids):
        q = traj.uav_position_enu_m[idx, i]
        (h,) = ax.plot(q[:, 0], q[:, 1], color=_uav_color(i), lw=1.5, label=f"UAV{uid}")
        handles.append(h)
        ax.plot(*q[0, :2], "o", mfc="none", mec=_uav_color(i), ms=6)
        ax.plot(*q[-1, :2], "x", color=_uav_color(i), ms=7, mew=1.5)
    handles += [
        Line2D([], [], ls="none", marker="o", mfc="none", mec="k", label="UAV start"),
        Line2D([], [], ls="none", marker="x", color="k", mew=1.5, label="UAV end"),
        Line2D([], [], ls="--", marker="s", color="0.5", ms=5, label="USV path, start"),
    ]
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.grid(alpha=0.3)
    ax.legend(handles=handles, fontsize=7, loc="upper left", ncol=2, framealpha=0.8)
    ax.set_title(f"{title} top view, {_assignment_text(traj)}".strip(), fontsize=10)


def draw_landing_errors(ax: Axes, traj: Trajectory, title: str = "", threshold_m: float | None = 0.1,
                        events: Sequence[Event] = ()) -> None:
    """Landing error to the USV assigned at each tick (m, log); feature changes dotted, each
    UAV's landing (or touchdown) a dot on its line."""
    err = traj.landing_errors_m()
    idx = _thin(traj)
    t = traj.t_s
    for i, uid in enumerate(traj.uav_ids):
        ax.semilogy(t[idx], np.maximum(err[idx, i], 1e-4), color=_uav_color(i), lw=1.3, label=f"UAV{uid}")
    extra: list[Any] = []
    if threshold_m:
        extra.append(ax.axhline(threshold_m, color="k", ls="--", lw=0.8, label=f"{threshold_m} m"))
    col = {u: i for i, u in enumerate(traj.uav_ids)}
    landed = [e for e in events if e.kind in ("touchdown", "landed") and e.uav in col]
    for e in landed:
        i = col[e.uav]  # type: ignore[index]
        k = min(int(np.searchsorted(t, e.t_s)), traj.n_ticks - 1)
        v = err[k, i]
        ax.plot(e.t_s, max(v if np.isfinite(v) else threshold_m or 0.1, 1e-4), "o", color=_uav_color(i), ms=6, mec="k")
    if landed:
        extra.append(Line2D([], [], ls="none", marker="o", mfc="w", mec="k",
                            label="touchdown" if landed[0].kind == "touchdown" else "landed"))
    h = _mark_feature_events(ax, events, traj.t_s)
    if h is not None:
        extra.append(h)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("landing error |e_ij| (m)")
    ax.grid(alpha=0.3)
    ax.yaxis.set_minor_locator(NullLocator())  # many decades: minor ticks cost most of the drawing
    ax.legend(fontsize=7, ncol=3, loc="upper right", framealpha=0.8)
    ax.set_title(f"{title} landing errors".strip(), fontsize=10)


def draw_inter_uav_distances(ax: Axes, traj: Trajectory, d_min_m: float = 1.0, title: str = "") -> None:
    """Every inter-UAV distance over time (m, log); the CLOSEST_PAIRS closest pairs in colour
    (labelled with their minimum), the others thin grey; D_min red dashed; the minimum marked."""
    pairs, dist = traj.pair_distances_m()
    idx = _thin(traj)
    t = traj.t_s
    finite = np.where(np.isfinite(dist), dist, np.inf)
    mins = finite.min(axis=0) if dist.size else np.zeros(0)
    order = list(np.argsort(mins, kind="stable"))
    close = order[:CLOSEST_PAIRS]
    grey = None
    for m in order[CLOSEST_PAIRS:]:
        (grey,) = ax.semilogy(t[idx], dist[idx, m], color="0.7", lw=0.8)
    if grey is not None:
        grey.set_label(f"other {len(order) - len(close)} pairs")
    for r, m in enumerate(close):
        a, b = pairs[m]
        ax.semilogy(t[idx], dist[idx, m], color=("#D55E00", "#0072B2", "#009E73")[r % 3], lw=1.6,
                    label=f"UAV {a}-{b} (min {mins[m]:.2f} m)")
    ax.axhline(d_min_m, color="red", lw=1.5, ls="--", label=f"D_min = {d_min_m} m")
    if dist.size and np.isfinite(dist).any():
        k, m = (int(x) for x in np.unravel_index(int(np.argmin(finite)), dist.shape))
        ax.plot(t[k], dist[k, m], "v", color="red", ms=7)
        ax.annotate(f"min {dist[k, m]:.2f} m, UAV {pairs[m][0]}-{pairs[m][1]}, t = {t[k]:.2f} s",
                    (t[k], dist[k, m]), xytext=(8, 8), textcoords="offset points", fontsize=8, color="red")
        ax.set_ylim(bottom=0.5 * min(float(dist[k, m]), d_min_m))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("inter-UAV distance |q_ik| (m)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper right", framealpha=0.8)
    ax.set_title(f"{title} inter-UAV distances".strip(), fontsize=10)


def draw_assignment_timeline(ax: Axes, traj: Trajectory, title: str = "", events: Sequence[Event] = ()) -> None:
    """One row per UAV, a bar per stretch of time on one USV (coloured and labelled by USV);
    feature changes as dotted vertical lines, touchdowns (or landings) as black triangles."""
    t = traj.t_s
    A = traj.assignment
    n_a = len(traj.uav_ids)
    col = {sid: j for j, sid in enumerate(traj.usv_ids)}
    dt = float(np.median(np.diff(t))) if traj.n_ticks > 1 else 0.0
    used: set[int] = set()
    for i in range(n_a):
        a = A[:, i]
        cuts = np.flatnonzero(a[1:] != a[:-1]) + 1
        starts = np.concatenate(([0], cuts))
        ends = np.concatenate((cuts, [len(a)]))
        for s, e in zip(starts, ends):
            sid = int(a[s])
            if not sid:
                continue
            j = col.get(sid, len(col))
            used.add(sid)
            t0 = float(t[s])
            t1 = float(t[e]) if e < len(t) else float(t[-1]) + dt
            ax.broken_barh([(t0, max(t1 - t0, dt))], (i - 0.38, 0.76), facecolors=_usv_color(j), edgecolor="none")
            if t1 - t0 > 0.06 * max(float(t[-1] - t[0]), 1e-9):
                ax.text(t0 + 0.01 * max(float(t[-1] - t[0]), 1e-9), i, f"USV{sid}", ha="left", va="center", fontsize=7,
                        color="w" if j in (4, 5, 7) else "k")
    rows = {u: i for i, u in enumerate(traj.uav_ids)}
    handles: list[Any] = [Patch(color=_usv_color(col[s]), label=f"USV{s}") for s in sorted(used) if s in col]
    downs = [e for e in events if e.kind in ("touchdown", "landed") and e.uav in rows]
    for e in downs:
        ax.plot(e.t_s, rows[e.uav], "v", color="k", ms=7, mec="w")  # type: ignore[index]
    if downs:
        handles.append(Line2D([], [], ls="none", marker="v", color="k", label=downs[0].kind))
    h = _mark_feature_events(ax, events, traj.t_s)
    if h is not None:
        handles.append(h)
    switches = int(np.any(A[1:] != A[:-1], axis=1).sum()) if traj.n_ticks > 1 else 0
    ax.set_yticks(range(n_a), [f"UAV{u}" for u in traj.uav_ids])
    ax.set_ylim(n_a + 0.3, -0.5)  # a strip below the last UAV for the legend
    ax.set_xlim(float(t[0]), float(t[-1]) + (dt if dt > 0 else 1.0))  # one tick: a 1 s wide axis
    ax.set_xlabel("t (s)")
    ax.grid(alpha=0.3, axis="x")
    ax.legend(handles=handles, fontsize=7, loc="lower center", ncol=min(len(handles), 9), framealpha=0.85,
              handlelength=1.2, columnspacing=0.8)
    ax.set_title(f"{title} assignment over time ({switches} switches)".strip(), fontsize=10)


def draw_accelerations(ax: Axes, traj: Trajectory, title: str = "") -> None:
    """Each UAV's commanded acceleration, largest axis |u_i|_inf (m/s^2), against its per-axis
    limit xi (dashed); the share of ticks at the limit in the legend."""
    u = np.abs(np.nan_to_num(np.asarray(traj.uav_accel_enu_mps2, dtype=float))).max(axis=2)
    idx = _thin(traj)
    xi = traj.uav_accel_limit_mps2
    for i, uid in enumerate(traj.uav_ids):
        lab = f"UAV{uid}"
        if xi is not None:
            lab += f" ({100.0 * np.mean(u[:, i] >= 0.999 * xi[i]):.0f}% at xi)"
        ax.plot(traj.t_s[idx], u[idx, i], color=_uav_color(i), lw=1.1, label=lab)
    if xi is not None:
        for v in sorted({float(x) for x in xi}):
            ax.axhline(v, color="red", ls="--", lw=1.2, label=f"xi = {v:g} m/s^2")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("commanded |u_i| largest axis (m/s^2)")
    ax.grid(alpha=0.3)
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7, ncol=2, loc="center right", framealpha=0.8)
    ax.set_title(f"{title} commanded acceleration".strip(), fontsize=10)


def draw_solver_times(ax: Axes, traj: Trajectory, title: str = "") -> None:
    """Per-tick solver time and tick wall time (ms, log) against the control period (the tick's
    deadline, from the tick spacing); ticks not solved optimally marked red."""
    ticks = traj.ticks or []
    t = traj.t_s
    wall = np.array([d.wall_time_s for d in ticks]) * 1e3
    solver = np.array([d.solver_time_s for d in ticks]) * 1e3
    ax.semilogy(t, np.maximum(wall, 1e-3), ".", color="0.55", ms=2, label="tick wall time")
    ax.semilogy(t, np.maximum(solver, 1e-3), ".", color="#0072B2", ms=2, label="solver time")
    bad = np.array([d.status != "optimal" or d.fallback for d in ticks], dtype=bool)
    if bad.any():
        ax.semilogy(t[bad], np.maximum(wall[bad], 1e-3), "x", color="red", ms=5, label=f"not optimal ({int(bad.sum())})")
    if traj.n_ticks > 1:
        period_ms = float(np.median(np.diff(t))) * 1e3
        ax.axhline(period_ms, color="red", ls="--", lw=1.2, label=f"period = deadline {period_ms:g} ms")
    med = float(np.median(wall)) if wall.size else float("nan")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("time per tick (ms)")
    ax.grid(alpha=0.3)
    ax.yaxis.set_minor_locator(NullLocator())  # many decades: minor ticks cost most of the drawing
    ax.legend(fontsize=7, loc="upper right", framealpha=0.8, markerscale=3)
    ax.set_title(f"{title} solver time per tick (wall median {med:.2f} ms)".strip(), fontsize=10)


def draw_key_numbers(ax: Axes, traj: Trajectory, summary: dict[str, Any] | None, d_min_m: float) -> None:
    """The run's key numbers as text (from ``summary`` when given)."""
    s = summary or {}
    lines = [f"{len(traj.uav_ids)} UAVs x {len(traj.usv_ids)} USVs, {traj.n_ticks} ticks, "
             f"{float(traj.t_s[-1] - traj.t_s[0]):.1f} s", _assignment_text(traj)]
    if s.get("switches") is not None:
        lines.append(f"assignment switches {s['switches']}")
    md = s.get("min_distance")
    if md:
        lines.append(f"min distance {md['distance_m']:.3f} m (UAV {md['pair'][0]}-{md['pair'][1]}, "
                     f"t = {md['t_s']:.2f} s), D_min {d_min_m:g} m")
    lt = s.get("landing_time_s")
    if lt:
        done = [v for v in lt if v is not None]
        lines.append(f"landed {len(done)} of {len(lt)}" + (f", last at {max(done):.2f} s" if done else ""))
    fw = s.get("final_window_max_error_m")
    if fw and all(v is not None for v in fw):
        lines.append(f"final-window max error {max(fw):.3f} m")
    if s.get("solve_wall_ms"):
        w = s["solve_wall_ms"]
        lines.append(f"tick wall ms median {w['median']:.2f}, p95 {w['p95']:.2f}, max {w['max']:.2f}")
        lines.append(f"infeasible {s.get('infeasible_ticks', 0)}, fallback {s.get('fallback_ticks', 0)}")
    v = s.get("verdict")
    if isinstance(v, dict):
        lines.append("verdict: " + ("mission succeeded" if v.get("ok") else "FAILED: " + "; ".join(v.get("reasons", []))))
    ax.axis("off")
    ax.text(0.02, 0.98, "\n".join(lines), va="top", ha="left", fontsize=9, family="monospace", transform=ax.transAxes)
    ax.set_title("key numbers", fontsize=10)


# ---- figures -------------------------------------------------------------------------------------
def _save(fig: Any, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _one(size: tuple[float, float] = (8, 4.5)) -> tuple[Any, Axes]:
    fig, ax = plt.subplots(figsize=size)
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.12, top=0.92)
    return fig, ax


def plot_trajectories_3d(traj: Trajectory, path: Path, title: str = "") -> Path:
    """3D UAV (solid, coloured) and USV (dashed, coloured) paths; hollow circles mark the UAV
    starts, crosses their ends, squares the USV starts (all keyed)."""
    idx = _thin(traj)
    fig = plt.figure(figsize=(8, 6.5))
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.02, top=0.94)
    ax = fig.add_subplot(projection="3d")
    for j, sid in enumerate(traj.usv_ids):
        e = traj.usv_position_enu_m[idx, j]
        ax.plot(e[:, 0], e[:, 1], e[:, 2], "--", color=_usv_color(j), lw=1)
        ax.plot(*([v] for v in e[0]), "s", color=_usv_color(j), ms=4)
        ax.text(*e[-1], f"USV{sid}", color="0.3", fontsize=8)
    handles: list[Any] = []
    for i, uid in enumerate(traj.uav_ids):
        q = traj.uav_position_enu_m[idx, i]
        (h,) = ax.plot(q[:, 0], q[:, 1], q[:, 2], color=_uav_color(i), lw=1.5, label=f"UAV{uid}")
        handles.append(h)
        ax.plot(*([v] for v in q[0]), "o", mfc="none", mec=_uav_color(i), ms=5)
        ax.plot(*([v] for v in q[-1]), "x", color=_uav_color(i), ms=6)
    handles += [Line2D([], [], ls="none", marker="o", mfc="none", mec="k", label="UAV start"),
                Line2D([], [], ls="none", marker="x", color="k", label="UAV end"),
                Line2D([], [], ls="--", marker="s", color="0.5", ms=4, label="USV path, start")]
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_zlabel("z up (m)")
    ax.legend(handles=handles, loc="upper left", fontsize=8)
    ax.set_title(f"{title} trajectories, {_assignment_text(traj)}".strip())
    return _save(fig, path)


def plot_top_view(traj: Trajectory, path: Path, title: str = "") -> Path:
    """Top view (x-y, ENU m): :func:`draw_top_view` as its own figure."""
    fig, ax = _one((7.5, 6.5))
    fig.subplots_adjust(left=0.11, bottom=0.09, top=0.94)
    draw_top_view(ax, traj, title)
    return _save(fig, path)


def plot_landing_errors(traj: Trajectory, path: Path, title: str = "", threshold_m: float | None = 0.1,
                        events: Sequence[Event] | None = None) -> Path:
    """Landing error to the USV assigned at each tick (m, log scale); assignment changes show as
    jumps, feature changes and landings are marked."""
    fig, ax = _one()
    draw_landing_errors(ax, traj, title, threshold_m, _events_or_landings(traj, None) if events is None else events)
    return _save(fig, path)


def plot_inter_uav_distances(traj: Trajectory, path: Path, d_min_m: float = 1.0, title: str = "") -> Path:
    """Every inter-UAV distance over time (m, log scale) with D_min drawn in red."""
    fig, ax = _one()
    draw_inter_uav_distances(ax, traj, d_min_m, title)
    return _save(fig, path)


def plot_assignment_timeline(traj: Trajectory, path: Path, title: str = "", events: Sequence[Event] | None = None) -> Path:
    """Who is on which USV over time, events marked: :func:`draw_assignment_timeline`."""
    fig, ax = _one((8, 1.5 + 0.45 * len(traj.uav_ids)))
    fig.subplots_adjust(left=0.09, bottom=0.16, top=0.88)
    draw_assignment_timeline(ax, traj, title, _events_or_landings(traj, None) if events is None else events)
    return _save(fig, path)


def plot_accelerations(traj: Trajectory, path: Path, title: str = "") -> Path:
    """Commanded acceleration against xi: :func:`draw_accelerations` (needs the commands)."""
    fig, ax = _one()
    draw_accelerations(ax, traj, title)
    return _save(fig, path)


def plot_solver_times(traj: Trajectory, path: Path, title: str = "") -> Path:
    """Per-tick solver and wall time against the period: :func:`draw_solver_times` (needs ticks)."""
    fig, ax = _one()
    draw_solver_times(ax, traj, title)
    return _save(fig, path)


SUMMARY_LAYOUT: tuple[tuple[str | None, str | None], ...] = (
    ("top_view", "trajectories_3d"),
    ("assignment_timeline", "key_numbers"),
    ("landing_errors", "inter_uav_distances"),
    ("accelerations", "solver_times"),
    ("altitude", None),  # issue 16's altitude figure, when a run has one
)
"""The summary page's rows of figures by name; a missing figure leaves its cell blank and a row
with none of its figures is left out."""


def _key_numbers_png(traj: Trajectory, summary: dict[str, Any] | None, d_min_m: float) -> Any:
    import io

    fig = plt.figure(figsize=(8, 3.75))
    ax = fig.add_axes((0.02, 0.02, 0.96, 0.88))
    draw_key_numbers(ax, traj, summary, d_min_m)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=DPI)
    plt.close(fig)
    buf.seek(0)
    return buf


def plot_summary(traj: Trajectory, path: Path, figures: dict[str, Path], d_min_m: float = 1.0, title: str = "",
                 summary: dict[str, Any] | None = None) -> Path:
    """One page of the run's figures, composed from their PNGs (``figures``: name -> path, as
    written by :func:`write_figures`) in :data:`SUMMARY_LAYOUT`, with the key numbers and a
    title; composing costs a small part of redrawing every panel."""
    from PIL import Image

    title_buf = _title_png(f"{title} run summary".strip())
    cells: dict[str, Any] = {"key_numbers": Image.open(_key_numbers_png(traj, summary, d_min_m)).convert("RGB")}
    for name, p in figures.items():
        if p is not None and Path(p).is_file():
            cells[name] = Image.open(p).convert("RGB")
    rows = [row for row in SUMMARY_LAYOUT if any(n in cells for n in row if n is not None and n != "key_numbers")]
    col_w = [max([cells[n].width for r in rows if (n := r[c]) is not None and n in cells] or [0]) for c in range(2)]
    heights = [max(cells[n].height for n in row if n is not None and n in cells) for row in rows]
    head = Image.open(title_buf).convert("RGB")
    page = Image.new("RGB", (max(sum(col_w), head.width), head.height + sum(heights)), "white")
    page.paste(head, ((page.width - head.width) // 2, 0))
    y = head.height
    for row, h in zip(rows, heights):
        x = 0
        for c, cell in enumerate(row):
            if cell is not None and cell in cells:
                im = cells[cell]
                page.paste(im, (x + (col_w[c] - im.width) // 2, y))
            x += col_w[c]
        y += h
    page.save(path, format="PNG", compress_level=1)  # a third faster than 6 on this 3 MP page, 7 % larger
    return path


def _title_png(text: str) -> Any:
    import io

    fig = plt.figure(figsize=(16, 0.5))
    fig.text(0.5, 0.5, text, ha="center", va="center", fontsize=15)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=DPI)
    plt.close(fig)
    buf.seek(0)
    return buf


# ---- the set of a run ---------------------------------------------------------------------------
FigureJob = Callable[[], Path]


def figure_plan(folder: str | Path, traj: Trajectory, d_min_m: float = 1.0, title: str = "",
                summary: dict[str, Any] | None = None) -> tuple[list[tuple[str, FigureJob]], dict[str, str]]:
    """The figures :func:`write_figures` draws, in order, as (name, draw-and-save) pairs, and the
    figures left out with why (their data is absent). Nothing is drawn until a job is called; the
    summary page comes last and composes the figures drawn before it (a figure added to this plan
    under a name in :data:`SUMMARY_LAYOUT`, such as ``altitude``, appears on it)."""
    folder = Path(folder)
    if traj.n_ticks == 0:
        return [], {"all": "no ticks recorded"}
    ev = _events_or_landings(traj, summary)
    drawn: dict[str, Path] = {}

    def keep(name: str, draw: Callable[[Path], Path]) -> tuple[str, FigureJob]:
        def job() -> Path:
            drawn[name] = draw(folder / f"{name}.png")
            return drawn[name]

        return name, job

    jobs: list[tuple[str, FigureJob]] = [
        keep("top_view", lambda p: plot_top_view(traj, p, title)),
        keep("assignment_timeline", lambda p: plot_assignment_timeline(traj, p, title, ev)),
        keep("landing_errors", lambda p: plot_landing_errors(traj, p, title, events=ev)),
        keep("inter_uav_distances", lambda p: plot_inter_uav_distances(traj, p, d_min_m, title)),
    ]
    skipped: dict[str, str] = {}
    if traj.uav_accel_enu_mps2 is not None:
        jobs.append(keep("accelerations", lambda p: plot_accelerations(traj, p, title)))
    else:
        skipped["accelerations"] = "commanded accelerations not known (a trajectory.csv read back)"
    if traj.ticks:
        jobs.append(keep("solver_times", lambda p: plot_solver_times(traj, p, title)))
    else:
        skipped["solver_times"] = "no tick diagnostics (no ticks.csv)"
    jobs.append(keep("trajectories_3d", lambda p: plot_trajectories_3d(traj, p, title)))
    jobs.append(keep("altitude", lambda p: plot_altitude(traj, p, title)))
    jobs.append(("summary_page", lambda: plot_summary(traj, folder / "summary_page.png", drawn, d_min_m, title, summary)))
    return jobs, skipped


def iter_figures(folder: str | Path, traj: Trajectory, d_min_m: float = 1.0, title: str = "",
                 summary: dict[str, Any] | None = None) -> Iterator[tuple[str, Path, int]]:
    """Draw the run's figures one by one, yielding (name, path, how many in all)."""
    Path(folder).mkdir(parents=True, exist_ok=True)
    jobs, _ = figure_plan(folder, traj, d_min_m, title, summary)
    for name, job in jobs:
        yield name, job(), len(jobs)


def write_figures(folder: str | Path, traj: Trajectory, d_min_m: float = 1.0, title: str = "",
                  summary: dict[str, Any] | None = None) -> dict[str, Path]:
    """Write the run's PNG figures into ``folder`` (in this process); returns their paths by
    name. ``summary`` (a :func:`cduuf_mav.results.summarize` dict, with the ground station's
    touchdowns when known) adds the events and the key numbers."""
    return {name: path for name, path, _ in iter_figures(folder, traj, d_min_m, title, summary)}
