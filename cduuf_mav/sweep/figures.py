"""The sweep's comparison figures, one pair per scenario, its groups side by side (matplotlib,
Agg backend, no display):

- ``<scenario>-cdf.png``: empirical CDFs over the runs of each group of the fleet landing time
  (s; runs that did not land never reach the curve, so a curve ending below 1 shows them) and of
  the minimum inter-UAV distance (m, with D_min drawn);
- ``<scenario>-box.png``: box plots per group of landing time (landed runs), minimum distance,
  assignment switches and the controller tick's median wall time (ms).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np


def _save(fig: Any, path: Path) -> Path:
    """Lay out, write (110 dpi) and close ``fig``; returns ``path``."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "scenario"


def _label(group: str, scenario: str) -> str:
    rest = group[len(scenario):].strip() if group.startswith(scenario) else group
    return rest or "(scenario's settings)"


def _values(rows: Sequence[dict[str, Any]], field: str) -> np.ndarray:
    return np.array([float(r[field]) for r in rows if r.get(field) is not None], dtype=float)


def _cdf(ax: Any, values: np.ndarray, n_total: int, label: str) -> None:
    """A step CDF over ``n_total`` runs (values missing from ``values``, e.g. runs not landed,
    keep the curve below 1); an empty one is a legend entry only."""
    if n_total == 0 or values.size == 0:
        ax.plot([], [], label=f"{label} (0/{n_total})")
        return
    x = np.sort(values)
    y = np.arange(1, x.size + 1) / n_total
    ax.step(np.concatenate([x[:1], x]), np.concatenate([[0.0], y]), where="post", label=f"{label} ({x.size}/{n_total})")


def plot_scenario(rows: Sequence[dict[str, Any]], scenario: str, out_dir: Path, d_min_m: float = 1.0) -> list[Path]:
    """Draw the two figures of ``scenario`` from its runs' rows (every group of it); returns
    the paths written."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        if r.get("scenario") == scenario and "error" not in r:
            groups.setdefault(r["group"], []).append(r)
    if not groups:
        return []
    out_dir.mkdir(parents=True, exist_ok=True)
    labels = [_label(g, scenario) for g in groups]
    paths = []

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for (_g, rs), lab in zip(groups.items(), labels):
        _cdf(a1, _values([r for r in rs if r["landed"]], "landing_time_s"), len(rs), lab)
        _cdf(a2, _values(rs, "min_distance_m"), len(rs), lab)
    if not any(r["landed"] for rs in groups.values() for r in rs):
        a1.text(0.5, 0.5, "no run landed", transform=a1.transAxes, ha="center", va="center", color="0.4")
    a1.set(xlabel="fleet landing time (s, mission clock)", ylabel="fraction of runs", ylim=(0, 1.02),
           title="landing time (runs not landed: curve ends below 1)")
    a2.axvline(d_min_m, color="red", ls="--", lw=1, label=f"D_min = {d_min_m:g} m")
    a2.set(xlabel="minimum inter-UAV distance (m)", ylabel="fraction of runs", ylim=(0, 1.02),
           title="minimum separation")
    for ax in (a1, a2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    fig.suptitle(f"{scenario}: {sum(len(r) for r in groups.values())} runs")
    paths.append(_save(fig, out_dir / f"{_safe(scenario)}-cdf.png"))

    fields = (("landing_time_s", "fleet landing time (s)", True), ("min_distance_m", "min inter-UAV distance (m)", False),
              ("switches", "assignment switches", False), ("tick_ms_median", "tick wall time, median (ms)", False))
    fig, axes = plt.subplots(1, len(fields), figsize=(3.2 * len(fields) + 1, 4.2))
    for ax, (field, title, landed_only) in zip(axes, fields):
        data = [_values([r for r in rs if r["landed"] or not landed_only], field) for rs in groups.values()]
        shown = [d if d.size else np.array([np.nan]) for d in data]
        ax.boxplot(shown, tick_labels=labels, showmeans=True)
        if not any(d.size for d in data):
            ax.text(0.5, 0.5, "no run landed" if landed_only else "no data", transform=ax.transAxes, ha="center",
                    va="center", color="0.4")
        ax.set_title(title, fontsize=9)
        ax.tick_params(axis="x", labelrotation=20, labelsize=8)
        ax.grid(alpha=0.3, axis="y")
        if field == "min_distance_m":
            ax.axhline(d_min_m, color="red", ls="--", lw=1)
    fig.suptitle(f"{scenario}: per group")
    paths.append(_save(fig, out_dir / f"{_safe(scenario)}-box.png"))
    return paths


def plot_sweep(rows: Sequence[dict[str, Any]], out_dir: Path, d_min_m: float = 1.0) -> list[Path]:
    """Every scenario's figures into ``out_dir``."""
    paths: list[Path] = []
    for sc in dict.fromkeys(r["scenario"] for r in rows if "scenario" in r):
        paths += plot_scenario(rows, sc, out_dir, d_min_m)
    return paths
