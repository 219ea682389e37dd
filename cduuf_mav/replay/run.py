"""One replay, end to end: pick the source (a recording folder, or a ``.tlog`` with a mapping),
build the configuration, replay, and write the same results as ``cduuf sim`` plus the
comparison (``replay_ticks.csv``, the ``replay`` block of ``summary.json``)."""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cduuf_mav.fleet import FeatureRule
from cduuf_mav.replay.engine import (
    DEFAULT_SETPOINT_TOL_MPS2,
    DEFAULT_WARMUP_TICKS,
    ReplayReport,
    load_recording,
    recorded_config,
    replay_inputs,
    replay_parallel,
)

REPLAY_TICKS_CSV = "replay_ticks.csv"

if TYPE_CHECKING:
    from cduuf_mav.figure_process import FigureProcess


@dataclass
class ReplayRun:
    """A finished replay and what it was run on."""

    report: ReplayReport
    source: str
    kind: str  # "recording" | "tlog"
    config: Any
    feature_rules: tuple[FeatureRule, ...]
    uav_features: np.ndarray | None
    issues: list[str] = field(default_factory=list)
    damaged: bool = False
    scenario: str = ""

    def summary(self) -> dict[str, Any]:
        return {"source": self.source, "kind": self.kind, "scenario": self.scenario, "damaged": self.damaged,
                **self.report.summary(), "issues": list(self.issues) + list(self.report.issues)}


def run_replay(
    recording: str | Path,
    *,
    config_path: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
    mapping_path: str | Path | None = None,
    tick_hz: float | None = None,
    speed: float | None = None,
    setpoint_tol_mps2: float = DEFAULT_SETPOINT_TOL_MPS2,
    stop: Callable[[], bool] | None = None,
    jobs: int = 1,
    warmup_ticks: int = DEFAULT_WARMUP_TICKS,
) -> ReplayRun:
    """Replay ``recording`` (a recording folder, or with ``mapping_path`` a ``.tlog`` file or a
    folder whose ``.tlog`` is used). Raises RecordingError / MappingError / ConfigError on input
    that cannot be replayed at all; damage that still leaves something to replay is reported in
    ``issues`` with ``damaged`` set. ``jobs`` > 1: :func:`replay_parallel` (no pacing)."""

    def replay(inputs: list[Any], cfg: Any, rules: Any, n_a: int, n_s: int) -> ReplayReport:
        if jobs > 1:
            if speed is not None:
                raise ValueError("--jobs > 1 replays as fast as possible: drop --speed")
            return replay_parallel(inputs, cfg, rules, n_a, n_s, jobs=jobs, warmup_ticks=warmup_ticks,
                                   setpoint_tol_mps2=setpoint_tol_mps2, stop=stop)
        return replay_inputs(inputs, cfg, rules, n_a, n_s, speed=speed, setpoint_tol_mps2=setpoint_tol_mps2, stop=stop)

    from cduuf_mav.config import load_config
    from cduuf_mav.recording.manifest import MANIFEST, TLOG, RecordingError

    p = Path(recording)
    if mapping_path is None:
        if p.is_file() and p.suffix == ".tlog":
            raise RecordingError(f"{p}: a bare .tlog needs --mapping FILE (system id -> fleet member, features)")
        rec = load_recording(p)
        cfg = recorded_config(rec.manifest, config_path, overrides)
        rep = replay(rec.inputs, cfg, rec.feature_rules, rec.n_uav, rec.n_usv)
        rep.frames = rec.tlog_frames
        damaged = any(("cut short" in i or "corrupt" in i or "no footer" in i or "truncated" in i or "bad_crc" in i)
                      for i in rec.issues)
        return ReplayRun(rep, str(p), "recording", cfg, rec.feature_rules, rec.inputs[0].snapshot.uav_features,
                         rec.issues, damaged, rec.manifest.scenario)
    from cduuf_mav.replay.tlog_source import inputs_from_tlog, load_mapping

    mapping = load_mapping(mapping_path)
    tlog = p
    if p.is_dir():
        tlog = p / TLOG
        if (p / MANIFEST).exists():
            from cduuf_mav.recording.manifest import read_manifest

            tlog = read_manifest(p).tlog_path
    if not tlog.is_file():
        raise RecordingError(f"{tlog}: no such .tlog")
    cfg = load_config(config_path, overrides or {})
    hz = tick_hz or mapping.tick_hz or (1.0 / cfg.dt_s)
    ti = inputs_from_tlog(tlog, mapping, tick_hz=hz)
    if not ti.inputs:
        raise RecordingError(f"{tlog}: nothing to replay: " + "; ".join(ti.issues))
    rep = replay(ti.inputs, cfg, ti.feature_rules, len(ti.uav_ids), len(ti.usv_ids))
    rep.frames = len(ti.tlog.frames)
    return ReplayRun(rep, str(tlog), "tlog", cfg, ti.feature_rules, ti.inputs[0].snapshot.uav_features, ti.issues,
                     ti.tlog.truncated or ti.tlog.corrupt, Path(mapping_path).stem)


def _assign_text(a: tuple[int | None, ...] | None) -> str:
    if a is None:
        return ""
    return " ".join("-" if x is None else str(x) for x in a)


def write_replay_ticks_csv(path: str | Path, report: ReplayReport) -> Path:
    """Per tick: t_s, recorded/replayed assignment (space-separated USV ids by UAV, ``-`` none),
    same_assignment (1/0, empty when unknown), setpoint_diff_mps2, statuses, replayed solver ms."""
    path = Path(path)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["tick", "t_s", "recorded_assignment", "replayed_assignment", "same_assignment",
                    "setpoint_diff_mps2", "recorded_status", "replayed_status", "replayed_solver_ms"])
        for c in report.comparisons:
            w.writerow([c.tick, repr(c.t_s), _assign_text(c.recorded_assignment), _assign_text(c.replayed_assignment),
                        "" if c.same_assignment is None else int(c.same_assignment),
                        "" if not math.isfinite(c.setpoint_diff_mps2) else repr(c.setpoint_diff_mps2),
                        c.recorded_status or "", c.replayed_status, f"{c.replayed_solver_time_s * 1e3:.3f}"])
    return path


REPLAY_PNG = "replay_diff.png"


def replay_diff_data(report: ReplayReport) -> dict[str, Any]:
    """What ``replay_diff.png`` shows, as plain arrays (picklable for the figure process): per
    compared tick ``t_s``, the max setpoint difference ``diff_mps2`` (m/s^2, NaN when nothing was
    recorded) and ``n_differ`` (UAVs assigned differently, NaN when unknown), and ``tol_mps2``."""
    c = report.comparisons
    return {
        "t_s": np.array([x.t_s for x in c], dtype=float),
        "diff_mps2": np.array([x.setpoint_diff_mps2 for x in c], dtype=float),
        "n_differ": np.array([np.nan if x.recorded_assignment is None else
                              sum(1 for a, b in zip(x.recorded_assignment, x.replayed_assignment) if a != b)
                              for x in c], dtype=float),
        "tol_mps2": float(report.setpoint_tol_mps2),
    }


def plot_replay_diff_data(path: str | Path, t_s: np.ndarray, diff_mps2: np.ndarray, n_differ: np.ndarray,
                          tol_mps2: float, title: str = "") -> Path:
    """``replay_diff.png`` from :func:`replay_diff_data`. When nothing differs (every setpoint
    within the tolerance, every assignment the same) it is one panel saying so with the counts,
    not an empty log plot; otherwise the max setpoint difference per tick (m/s^2, log; the
    tolerance dashed; ticks above it red) over the number of UAVs assigned differently."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    finite = np.isfinite(diff_mps2)
    above = finite & (diff_mps2 > tol_mps2)
    known = np.isfinite(n_differ)
    differ = known & (n_differ > 0)
    title = title or "replay against recording"
    path = Path(path)
    if not above.any() and not differ.any():
        fig, ax = plt.subplots(figsize=(8, 2.6))
        ax.axis("off")
        if finite.any() or known.any():
            head = "no differences: the replay reproduced every recorded decision"
            body = (f"{int(finite.sum())} setpoints compared, max difference "
                    f"{float(np.max(diff_mps2[finite])) if finite.any() else 0.0:.3g} m/s^2 (tolerance {tol_mps2:g}); "
                    f"{int(known.sum())} assignments compared, 0 differ")
        else:
            head = "nothing to compare: the recording holds no decisions"
            body = f"{len(t_s)} ticks replayed"
        ax.text(0.5, 0.62, head, ha="center", va="center", fontsize=13, color="#009E73", weight="bold")
        ax.text(0.5, 0.3, body, ha="center", va="center", fontsize=9)
        fig.suptitle(title, fontsize=10)
        fig.savefig(path, dpi=100)
        plt.close(fig)
        return path
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
    fig.subplots_adjust(left=0.11, right=0.97, bottom=0.1, top=0.9, hspace=0.12)
    pos = finite & (diff_mps2 > 0)
    if pos.any():
        ax1.semilogy(t_s[pos & ~above], diff_mps2[pos & ~above], ".", ms=2, color="0.5", label="within tolerance")
        ax1.semilogy(t_s[above], diff_mps2[above], ".", ms=4, color="red", label=f"above ({int(above.sum())} ticks)")
        ax1.axhline(tol_mps2, ls="--", c="k", lw=0.8, label=f"tolerance {tol_mps2:g}")
        ax1.legend(fontsize=7, loc="upper right")
    else:
        ax1.text(0.5, 0.5, "every setpoint identical", ha="center", va="center", transform=ax1.transAxes)
    ax1.set_ylabel("max |setpoint diff| m/s^2")
    ax2.step(t_s, np.where(known, n_differ, 0), where="post", color="#D55E00")
    ax2.set_ylabel("UAVs assigned differently")
    ax2.set_xlabel("t s")
    ax2.set_ylim(bottom=0)
    fig.suptitle(f"{title}: {int(differ.sum())} ticks assign differently, {int(above.sum())} setpoints differ", fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_replay_diff(report: ReplayReport, path: str | Path, title: str = "") -> Path:
    """Replayed against recorded over time (:func:`plot_replay_diff_data` of the report)."""
    return plot_replay_diff_data(path, **replay_diff_data(report), title=title)


def write_outputs(run: ReplayRun, out: str | Path, figures: bool = True,
                  figure_process: FigureProcess | None = None) -> dict[str, Path]:
    """The run folder of ``cduuf sim`` (trajectory.csv, ticks.csv, summary.json, figures) for the
    replayed decisions on the recorded states, plus ``replay_ticks.csv`` and ``replay_diff.png``.
    With ``figure_process`` the figures are handed to it (submitted before the CSV files are
    written; the caller waits for them) and not drawn here."""
    from cduuf_mav.figure_process import ExtraFigure
    from cduuf_mav.results import TrajectoryRecorder, summarize
    from cduuf_mav.run_folder import write_run

    rep = run.report
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    src = Path(run.source)
    extras = [ExtraFigure("replay_diff", "cduuf_mav.replay.run:plot_replay_diff_data",
                          {**replay_diff_data(rep), "title": f"replay of {src.parent.name}/{src.name}"})] \
        if figures and rep.comparisons else []
    if rep.snapshots:
        s0 = rep.snapshots[0]
        tr = TrajectoryRecorder(s0.uav_ids, s0.usv_ids, [r.name for r in run.feature_rules], run.uav_features,
                                run.feature_rules)
        for s, r in zip(rep.snapshots, rep.results):
            tr.record_tick(s, r)
        traj = tr.trajectory()
        d_min = float(getattr(run.config, "d_min_m", 1.0))
        summary = {**summarize(traj, d_min_m=d_min), "replay": run.summary()}
        title = f"replay {src.name}"
        if figure_process is not None and figures:
            figure_process.submit(out, traj, d_min, title, summary, extras)
            extras = []
        paths.update(write_run(out, traj, summary, figures=figures and figure_process is None, d_min_m=d_min,
                               title=title))
    paths["replay_ticks"] = write_replay_ticks_csv(out / REPLAY_TICKS_CSV, rep)
    for ex in extras:  # drawn here: no figure process, or no snapshots to hand it
        paths[ex.name] = plot_replay_diff_data(out / REPLAY_PNG, **ex.kwargs)
    return paths
