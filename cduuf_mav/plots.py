"""PNG figures of a run, like the paper's Figs. 3-7 (matplotlib, Agg backend, no display).

- ``trajectories_3d.png``: UAV and USV paths in 3D (ENU m), starts marked (Figs. 3a, 5).
- ``top_view.png``: the same seen from above (Fig. 3b).
- ``landing_errors.png``: |q_i - eta_j| to the assigned USV over time, log scale (Figs. 4, 6 top).
- ``inter_uav_distances.png``: every |q_i - q_k| over time with D_min drawn (Figs. 4, 6, 7).
- ``altitude.png``: each UAV's height with its matched deck's (cduuf_mav/altitude_plot.py).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from cduuf_mav.altitude_plot import plot_altitude
from cduuf_mav.results import Trajectory

_UAV_COLORS = plt.get_cmap("tab10")


def _uav_color(i: int) -> tuple[float, ...]:
    return _UAV_COLORS(i % 10)


def _assignment_text(traj: Trajectory) -> str:
    a = traj.assignment[-1]
    return "final {" + ",".join("-" if v == 0 else str(int(v)) for v in a) + "}"


def plot_trajectories_3d(traj: Trajectory, path: Path, title: str = "") -> Path:
    """3D UAV (solid, coloured) and USV (grey, dashed) paths; circles mark the starts."""
    fig = plt.figure(figsize=(8, 6.5))
    ax = fig.add_subplot(projection="3d")
    for j, sid in enumerate(traj.usv_ids):
        e = traj.usv_position_enu_m[:, j]
        ax.plot(e[:, 0], e[:, 1], e[:, 2], "--", color="0.5", lw=1)
        ax.scatter(*e[0], color="0.7", marker="s", s=20)
        ax.text(*e[-1], f"USV{sid}", color="0.35", fontsize=8)
    for i, uid in enumerate(traj.uav_ids):
        q = traj.uav_position_enu_m[:, i]
        ax.plot(q[:, 0], q[:, 1], q[:, 2], color=_uav_color(i), lw=1.5, label=f"UAV{uid}")
        ax.scatter(*q[0], color=_uav_color(i), marker="o", s=25, alpha=0.5)
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_zlabel("z up (m)")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"{title} trajectories, {_assignment_text(traj)}".strip())
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_top_view(traj: Trajectory, path: Path, title: str = "") -> Path:
    """Top view (x-y, ENU m); squares: USV starts, circles: UAV starts, crosses: ends."""
    fig, ax = plt.subplots(figsize=(7.5, 6.5))
    for j, sid in enumerate(traj.usv_ids):
        e = traj.usv_position_enu_m[:, j]
        ax.plot(e[:, 0], e[:, 1], "--", color="0.55", lw=1)
        ax.plot(*e[0, :2], "s", color="0.7", ms=5)
        ax.annotate(f"USV{sid}", (e[-1, 0], e[-1, 1]), color="0.35", fontsize=8, xytext=(3, 3), textcoords="offset points")
    for i, uid in enumerate(traj.uav_ids):
        q = traj.uav_position_enu_m[:, i]
        ax.plot(q[:, 0], q[:, 1], color=_uav_color(i), lw=1.5, label=f"UAV{uid}")
        ax.plot(*q[0, :2], "o", color=_uav_color(i), ms=5, alpha=0.5)
        ax.plot(*q[-1, :2], "x", color=_uav_color(i), ms=7)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{title} top view, {_assignment_text(traj)}".strip())
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_landing_errors(traj: Trajectory, path: Path, title: str = "", threshold_m: float | None = 0.1) -> Path:
    """Landing error to the USV assigned at each tick (m, log scale); assignment changes show as
    jumps."""
    err = traj.landing_errors_m()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for i, uid in enumerate(traj.uav_ids):
        ax.semilogy(traj.t_s, np.maximum(err[:, i], 1e-4), color=_uav_color(i), lw=1.3, label=f"UAV{uid}")
    if threshold_m:
        ax.axhline(threshold_m, color="k", ls=":", lw=1, label=f"{threshold_m} m")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("landing error |e_ij| (m)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, ncol=2)
    ax.set_title(f"{title} landing errors".strip())
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_inter_uav_distances(traj: Trajectory, path: Path, d_min_m: float = 1.0, title: str = "") -> Path:
    """Every inter-UAV distance over time (m, log scale) with D_min drawn in red."""
    pairs, dist = traj.pair_distances_m()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    cmap = plt.get_cmap("tab20")
    for m, (a, b) in enumerate(pairs):
        ax.semilogy(traj.t_s, dist[:, m], color=cmap(m % 20), lw=1.1, label=f"{a}-{b}")
    ax.axhline(d_min_m, color="red", lw=1.5, ls="--", label=f"D_min = {d_min_m} m")
    if dist.size and np.isfinite(dist).any():
        k, m = (int(x) for x in np.unravel_index(int(np.argmin(np.where(np.isfinite(dist), dist, np.inf))), dist.shape))
        ax.plot(traj.t_s[k], dist[k, m], "v", color="red", ms=7)
        ax.annotate(
            f"min {dist[k, m]:.2f} m, UAV {pairs[m][0]}-{pairs[m][1]}, t = {traj.t_s[k]:.2f} s",
            (traj.t_s[k], dist[k, m]), xytext=(10, 4), textcoords="offset points", fontsize=8, color="red",
        )
        ax.set_ylim(bottom=0.5 * min(float(dist[k, m]), d_min_m))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("inter-UAV distance |q_ik| (m)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=4)
    ax.set_title(f"{title} inter-UAV distances".strip())
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_figures(folder: str | Path, traj: Trajectory, d_min_m: float = 1.0, title: str = "") -> dict[str, Path]:
    """Write the PNG figures into ``folder``; returns their paths by name."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return {
        "trajectories_3d": plot_trajectories_3d(traj, folder / "trajectories_3d.png", title),
        "top_view": plot_top_view(traj, folder / "top_view.png", title),
        "landing_errors": plot_landing_errors(traj, folder / "landing_errors.png", title),
        "inter_uav_distances": plot_inter_uav_distances(traj, folder / "inter_uav_distances.png", d_min_m, title),
        "altitude": plot_altitude(traj, folder / "altitude.png", title),
    }
