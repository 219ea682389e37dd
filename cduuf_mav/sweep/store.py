"""A sweep's output folder and its resume rule.

    DIR/runs/<key>.json   one per finished run: {"key", "spec", "row"} (written atomically)
    DIR/runs.csv          per-run table (one column per --set key)
    DIR/groups.csv        per-group statistics
    DIR/sweep.md          both tables in Markdown, with the command line
    DIR/figures/          <scenario>-cdf.png, <scenario>-box.png

A run whose ``runs/<key>.json`` exists (same key: same scenario data, seed and settings) is
finished: a rerun of the same or a larger grid skips it. The tables cover the current grid only.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cduuf_mav.sweep.grid import RunSpec

RUNS_DIR = "runs"


def run_path(out: Path, key: str) -> Path:
    return out / RUNS_DIR / f"{key}.json"


def finished_rows(out: Path, specs: Sequence[RunSpec]) -> dict[str, dict[str, Any]]:
    """The rows of the runs of ``specs`` already finished in ``out`` (by key); an unreadable or
    foreign file counts as not finished."""
    rows = {}
    for spec in specs:
        p = run_path(out, spec.key)
        try:
            doc = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(doc, dict) and doc.get("key") == spec.key and isinstance(doc.get("row"), dict):
            rows[spec.key] = doc["row"]
    return rows


def save_row(out: Path, spec: RunSpec, row: dict[str, Any]) -> Path:
    """Write ``runs/<key>.json`` atomically (a temporary file renamed over it)."""
    p = run_path(out, spec.key)
    p.parent.mkdir(parents=True, exist_ok=True)
    doc = {"key": spec.key, "spec": {"scenario": spec.scenario.name, "seed": spec.seed,
                                     "settings": [[k, v] for k, v in spec.settings]}, "row": row}
    tmp = p.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1, default=str) + "\n")
    os.replace(tmp, p)
    return p


def write_text(path: Path, text: str) -> Path:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path
