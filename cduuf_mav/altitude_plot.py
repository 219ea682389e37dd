"""The altitude-over-time figure (``altitude.png``): each UAV's height (ENU z, m) with the height
of the deck it is matched to at each tick, and the approach corridor's floor above that deck
(matplotlib, Agg backend, no display)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from cduuf_mav.altitude import AltitudeLimits, corridor_floor_m, matched_deck
from cduuf_mav.results import Trajectory


def plot_altitude(traj: Trajectory, path: Path, title: str = "", limits: AltitudeLimits | None = None) -> Path:
    """One panel per UAV: its z (solid), its matched deck's z (dashed, grey) and the corridor
    floor above that deck (dotted); ticks low (< ``low_m`` above the deck) and far (> ``far_m``
    from it horizontally) marked in red."""
    lim = limits or AltitudeLimits()
    n_a = len(traj.uav_ids)
    d, h = matched_deck(traj)
    fig, axes = plt.subplots(n_a, 1, figsize=(8, 1.6 + 1.5 * n_a), sharex=True, squeeze=False)
    t = traj.t_s
    cmap = plt.get_cmap("tab10")
    for i, uid in enumerate(traj.uav_ids):
        ax = axes[i, 0]
        z = traj.uav_position_enu_m[:, i, 2]
        deck = z - h[:, i]
        floor = deck + corridor_floor_m(np.nan_to_num(d[:, i], nan=np.inf), lim.corridor_h_safe_m, lim.corridor_h0_m,
                                        lim.corridor_slope, lim.corridor_smooth_m)
        ax.plot(t, z, color=cmap(i % 10), lw=1.4, label=f"UAV{uid} z")
        ax.plot(t, deck, "--", color="0.45", lw=1.0, label="matched deck z")
        ax.plot(t, floor, ":", color="0.3", lw=1.0, label="corridor floor")
        with np.errstate(invalid="ignore"):
            bad = (h[:, i] < lim.low_m) & (d[:, i] > lim.far_m)
        if bad.any():
            ax.plot(t[bad], z[bad], ".", color="red", ms=3, label=f"< {lim.low_m:g} m and > {lim.far_m:g} m away")
        ax.axhline(0.0, color="tab:blue", lw=0.6, alpha=0.5)
        ax.set_ylabel("z (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right", ncol=2)
    axes[-1, 0].set_xlabel("t (s)")
    axes[0, 0].set_title(f"{title} altitude and matched deck".strip())
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
