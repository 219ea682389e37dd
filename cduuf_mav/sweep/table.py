"""The sweep's tables: one row per run (``runs.csv``) and one per group (``groups.csv``), and both
as Markdown (``sweep.md``). Pure: rows in, text out (the command writes the files).

A group is one scenario with one combination of ``--set`` values, over its seeds. Per group:
runs, runs landed, landing time (s, of the landed runs) median / p95 / max, minimum inter-UAV
distance (m) min / median and the runs with a pair below D_min, switches median / max, ticks on a
failed USV median / max, fallback and infeasible ticks (total, and runs with any), the tick's
wall time (ms: median of the runs' medians, max of their p95).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from typing import Any

import numpy as np

from cduuf_mav.sweep.grid import format_value

RUN_COLUMNS = ("group", "scenario", "seed", "controller", "landed", "uavs_landed", "landing_time_s", "min_distance_m",
               "ticks_below_d_min", "switches", "failed_usv_ticks", "incompatible_ticks", "fallback_ticks",
               "infeasible_ticks", "tick_ms_median", "tick_ms_p95", "solver_ms_median", "min_altitude_m", "run_wall_s",
               "backend", "key")
"""``runs.csv``'s columns after one column per ``--set`` key (in the order given)."""

GROUP_COLUMNS = ("group", "runs", "landed", "landing_time_s_median", "landing_time_s_p95", "landing_time_s_max",
                 "min_distance_m_min", "min_distance_m_median", "runs_below_d_min", "switches_median", "switches_max",
                 "failed_usv_ticks_median", "failed_usv_ticks_max", "fallback_ticks", "runs_with_fallback",
                 "infeasible_ticks", "tick_ms_median", "tick_ms_p95_max")


def _num(values: Sequence[Any]) -> np.ndarray:
    return np.array([float(v) for v in values if v is not None], dtype=float)


def _stat(values: Sequence[Any], how: str) -> float | None:
    a = _num(values)
    if a.size == 0:
        return None
    if how == "median":
        return float(np.median(a))
    if how == "p95":
        return float(np.percentile(a, 95))
    if how == "max":
        return float(a.max())
    if how == "min":
        return float(a.min())
    raise ValueError(how)


def group_rows(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One statistics row per group, groups in their first run's order."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(r["group"], []).append(r)
    out = []
    for name, rs in groups.items():
        landed = [r for r in rs if r["landed"]]
        out.append({
            "group": name,
            "runs": len(rs),
            "landed": len(landed),
            "landing_time_s_median": _stat([r["landing_time_s"] for r in landed], "median"),
            "landing_time_s_p95": _stat([r["landing_time_s"] for r in landed], "p95"),
            "landing_time_s_max": _stat([r["landing_time_s"] for r in landed], "max"),
            "min_distance_m_min": _stat([r["min_distance_m"] for r in rs], "min"),
            "min_distance_m_median": _stat([r["min_distance_m"] for r in rs], "median"),
            "runs_below_d_min": sum(1 for r in rs if r["ticks_below_d_min"]),
            "switches_median": _stat([r["switches"] for r in rs], "median"),
            "switches_max": _stat([r["switches"] for r in rs], "max"),
            "failed_usv_ticks_median": _stat([r["failed_usv_ticks"] for r in rs], "median"),
            "failed_usv_ticks_max": _stat([r["failed_usv_ticks"] for r in rs], "max"),
            "fallback_ticks": sum(int(r["fallback_ticks"]) for r in rs),
            "runs_with_fallback": sum(1 for r in rs if r["fallback_ticks"]),
            "infeasible_ticks": sum(int(r["infeasible_ticks"]) for r in rs),
            "tick_ms_median": _stat([r["tick_ms_median"] for r in rs], "median"),
            "tick_ms_p95_max": _stat([r["tick_ms_p95"] for r in rs], "max"),
        })
    return out


def setting_keys(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The ``--set`` keys of the rows, in first-seen order."""
    keys: dict[str, None] = {}
    for r in rows:
        for k in r.get("settings", {}):
            keys.setdefault(k, None)
    return list(keys)


def _cell(v: Any, digits: int = 3) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return format_value(v)


def run_table(rows: Sequence[dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """(header, cells) of the per-run table, rows sorted by group order then seed."""
    keys = setting_keys(rows)
    rest = [c for c in RUN_COLUMNS[3:] if c not in keys]  # --set controller=...: one controller column
    header = [*RUN_COLUMNS[:3], *keys, *rest]
    order = {g: k for k, g in enumerate(dict.fromkeys(r["group"] for r in rows))}
    cells = []
    for r in sorted(rows, key=lambda r: (order[r["group"]], r["seed"])):
        vals = [r[c] for c in RUN_COLUMNS[:3]] + [r["settings"].get(k) for k in keys] + [r.get(c) for c in rest]
        cells.append([_cell(v) for v in vals])
    return header, cells


def group_table(rows: Sequence[dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """(header, cells) of the per-group table."""
    stats = group_rows(rows)
    return list(GROUP_COLUMNS), [[_cell(g[c], 2 if "ms" in c or "time" in c else 3) for c in GROUP_COLUMNS] for g in stats]


def to_csv(header: Sequence[str], cells: Sequence[Sequence[str]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(cells)
    return buf.getvalue()


def to_markdown(header: Sequence[str], cells: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(c if c else "-" for c in row) + " |" for row in cells]
    return "\n".join(lines) + "\n"


def group_summary_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The readable per-group table (the one docs quote): landed k/n, landing time median / p95 /
    max, min distance min / median, runs below D_min, switches, ticks on a failed USV, fallback
    and infeasible ticks, tick ms."""
    def f(v: float | None, spec: str = ".2f") -> str:
        return "-" if v is None else format(v, spec)

    lines = ["| group | landed | landing time (s) median / p95 / max | min distance (m) min / median | runs below D_min "
             "| switches median (max) | ticks on a failed USV median (max) | fallback ticks (runs) | infeasible ticks "
             "| tick ms median / worst p95 |", "|---|---|---|---|---|---|---|---|---|---|"]
    for g in group_rows(rows):
        lines.append(
            f"| {g['group']} | {g['landed']}/{g['runs']} | {f(g['landing_time_s_median'])} / {f(g['landing_time_s_p95'])} / "
            f"{f(g['landing_time_s_max'])} | {f(g['min_distance_m_min'], '.3f')} / {f(g['min_distance_m_median'], '.3f')} | "
            f"{g['runs_below_d_min']} | {f(g['switches_median'], 'g')} ({f(g['switches_max'], 'g')}) | "
            f"{f(g['failed_usv_ticks_median'], 'g')} ({f(g['failed_usv_ticks_max'], 'g')}) | "
            f"{g['fallback_ticks']} ({g['runs_with_fallback']}) | {g['infeasible_ticks']} | "
            f"{f(g['tick_ms_median'])} / {f(g['tick_ms_p95_max'])} |")
    return "\n".join(lines) + "\n"
