"""A run folder rebuilt from a recording, as flown: every recorded tick's snapshot and the
decision the ground station actually made, with no controller run again (``cduuf replay
RECORDING --as-recorded``; ``cduuf up`` does it for a ground station that died).

The recording's MCAP is flushed every half second while the run goes (docs/recording.md), so a
ground station killed with SIGKILL loses at most its last half second of ticks: the rebuilt
``trajectory.csv``, ``ticks.csv`` and ``summary.json`` hold every tick before that. A tick
whose snapshot was written but not its result (the writer died between the two) is left out
and counted.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cduuf_mav.results import Trajectory


@dataclass(frozen=True)
class RebuiltRun:
    """What :func:`rebuild_trajectory` read: the trajectory of the recorded decisions, the
    recording's D_min (m), its scenario, and what was wrong with the recording (cut short,
    unclosed, ticks without a result)."""

    trajectory: Trajectory
    d_min_m: float
    scenario: str
    issues: tuple[str, ...]
    damaged: bool
    ticks_without_result: int


def rebuild_trajectory(recording: str | Path) -> RebuiltRun:
    """The recorded ticks of ``recording`` (a recording folder) as a :class:`Trajectory`.
    Raises :class:`~cduuf_mav.recording.RecordingError` when there is no readable tick."""
    from cduuf_mav.fleet import PAPER_FEATURES
    from cduuf_mav.recording.manifest import RecordingError, read_manifest
    from cduuf_mav.recording.mcap_log import read_mcap
    from cduuf_mav.results import TrajectoryRecorder

    man = read_manifest(recording)
    issues: list[str] = []
    if man.status != "closed":
        issues.append(f"{man.folder}: recording was not closed cleanly (manifest status {man.status!r}): "
                      "its writer died; the ticks up to the last flush are rebuilt")
    if not man.mcap_path.exists():
        raise RecordingError(f"{man.mcap_path}: missing (the recording's MCAP)")
    mc = read_mcap(man.mcap_path, with_usv=False)
    if mc.error:
        issues.append(mc.error)
    ticks = sorted((t for t in mc.ticks), key=lambda r: (r.log_time_ns, r.tick))
    done = [t for t in ticks if t.result is not None]
    missing = len(ticks) - len(done)
    if missing:
        issues.append(f"{missing} recorded tick(s) without their result (left out)")
    if not done:
        raise RecordingError(f"{man.folder}: no recorded tick with its decision in {man.mcap_path.name}"
                             + (f" ({mc.error})" if mc.error else ""))
    rules = tuple(man.feature_rules or PAPER_FEATURES)
    s0 = done[0].snapshot
    tr = TrajectoryRecorder(s0.uav_ids, s0.usv_ids, [r.name for r in rules], np.asarray(s0.uav_features, dtype=float), rules)
    for t in done:
        if tuple(t.snapshot.uav_ids) != tuple(s0.uav_ids) or tuple(t.snapshot.usv_ids) != tuple(s0.usv_ids):
            issues.append(f"tick {t.tick}: fleet changed; skipped")
            continue
        assert t.result is not None
        tr.record_tick(t.snapshot, t.result)
    d = (man.config if isinstance(man.config, dict) else {}).get("d_min_m", 1.0)
    d_min = float(d) if isinstance(d, (int, float)) and not isinstance(d, bool) else 1.0
    damaged = bool(mc.error) or man.status != "closed"
    return RebuiltRun(tr.trajectory(), d_min, str(man.scenario), tuple(issues), damaged, missing)


def rebuild_run_folder(recording: str | Path, out: str | Path, figures: bool = True,
                       extra: dict[str, Any] | None = None) -> tuple[RebuiltRun, dict[str, Path]]:
    """Write the run folder of the recorded decisions into ``out`` (trajectory.csv, ticks.csv,
    summary.json with a ``rebuilt`` section, figures); ``extra`` keys are added to the summary
    (``cduuf up`` adds the ``gcs`` facts it heard while the run went)."""
    from cduuf_mav.results import summarize
    from cduuf_mav.run_folder import write_run

    rb = rebuild_trajectory(recording)
    traj = rb.trajectory
    summary = {"scenario": rb.scenario, **summarize(traj, d_min_m=rb.d_min_m),
               "rebuilt": {"from": str(Path(recording)), "ticks": traj.n_ticks, "damaged": rb.damaged,
                           "ticks_without_result": rb.ticks_without_result, "issues": list(rb.issues),
                           "last_tick_t_s": float(traj.t_s[-1]) if traj.n_ticks else None},
               **(extra or {})}
    paths = write_run(out, traj, summary, figures=figures, d_min_m=rb.d_min_m,
                      title=f"{rb.scenario} (rebuilt from the recording)")
    return rb, paths
