"""Replay: recorded controller inputs fed back through a fresh :class:`Controller`, tick by tick in
recorded time order, compared with what was commanded.

The inputs are :class:`ReplayInput` items (a snapshot, and what was recorded for it: assignment
and/or accelerations). They come from a recording's MCAP (:func:`inputs_from_recording`, exact
snapshots: the boundary where replay starts) or from a third-party ``.tlog`` rebuilt through a
mapping file (:mod:`cduuf_mav.replay.tlog_source`). Frames: ENU, m/s^2.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cduuf_mav.fleet import FeatureRule, FleetSnapshot, TickResult
from cduuf_mav.stats import median_p95_max

DEFAULT_SETPOINT_TOL_MPS2 = 1e-6
"""Setpoints within this (max abs per axis, m/s^2) count as equal: solver tolerance."""


@dataclass(frozen=True)
class ReplayInput:
    """One tick to replay. ``recorded_accel_enu_mps2`` (n_a, 3) is NaN where nothing was
    recorded; ``recorded_assignment`` is None when the recording has no assignment (a
    third-party log)."""

    snapshot: FleetSnapshot
    recorded_accel_enu_mps2: np.ndarray | None = None
    recorded_assignment: tuple[int | None, ...] | None = None
    recorded_status: str | None = None
    n_frames: int = 0  # MAVLink frames behind this tick (third-party source), for throughput


@dataclass(frozen=True)
class TickComparison:
    """Replayed against recorded at one tick. ``setpoint_diff_mps2``: max abs difference over
    controlled UAVs and axes where both are known (NaN when none is)."""

    tick: int
    t_s: float
    recorded_assignment: tuple[int | None, ...] | None
    replayed_assignment: tuple[int | None, ...]
    same_assignment: bool | None
    setpoint_diff_mps2: float
    recorded_status: str | None
    replayed_status: str
    replayed_solver_time_s: float


@dataclass
class ReplayReport:
    """The outcome of a replay: per-tick comparisons, counts and throughput."""

    comparisons: list[TickComparison] = field(default_factory=list)
    results: list[TickResult] = field(default_factory=list)
    snapshots: list[FleetSnapshot] = field(default_factory=list)
    wall_time_s: float = 0.0
    frames: int = 0
    backend: str = ""
    setpoint_tol_mps2: float = DEFAULT_SETPOINT_TOL_MPS2
    issues: list[str] = field(default_factory=list)
    interrupted: bool = False
    jobs: int = 1
    warmup_ticks: int = 0

    @property
    def n_ticks(self) -> int:
        return len(self.comparisons)

    @property
    def assignment_mismatches(self) -> int:
        return sum(1 for c in self.comparisons if c.same_assignment is False)

    @property
    def assignment_compared(self) -> int:
        return sum(1 for c in self.comparisons if c.same_assignment is not None)

    @property
    def max_setpoint_diff_mps2(self) -> float | None:
        d = [c.setpoint_diff_mps2 for c in self.comparisons if math.isfinite(c.setpoint_diff_mps2)]
        return max(d) if d else None

    @property
    def setpoint_mismatches(self) -> int:
        return sum(1 for c in self.comparisons if math.isfinite(c.setpoint_diff_mps2) and c.setpoint_diff_mps2 > self.setpoint_tol_mps2)

    @property
    def identical(self) -> bool:
        """Every compared tick: same assignment and setpoints within tolerance."""
        return self.n_ticks > 0 and self.assignment_mismatches == 0 and self.setpoint_mismatches == 0

    @property
    def recorded_duration_s(self) -> float:
        if len(self.comparisons) < 2:
            return 0.0
        return self.comparisons[-1].t_s - self.comparisons[0].t_s

    def summary(self) -> dict[str, Any]:
        """JSON-ready comparison figures (the ``replay`` block of ``summary.json``)."""
        first = next((c for c in self.comparisons if c.same_assignment is False), None)
        first_sp = next((c for c in self.comparisons if math.isfinite(c.setpoint_diff_mps2)
                         and c.setpoint_diff_mps2 > self.setpoint_tol_mps2), None)
        diffs = np.array([c.setpoint_diff_mps2 for c in self.comparisons if math.isfinite(c.setpoint_diff_mps2)])
        wall = self.wall_time_s
        dur = self.recorded_duration_s
        return {
            "ticks": self.n_ticks,
            "backend": self.backend,
            "assignment_compared_ticks": self.assignment_compared,
            "assignment_mismatch_ticks": self.assignment_mismatches,
            "first_assignment_mismatch": None if first is None else {
                "tick": first.tick, "t_s": first.t_s, "recorded": first.recorded_assignment,
                "replayed": first.replayed_assignment},
            "setpoint_compared_ticks": int(diffs.size),
            "setpoint_tol_mps2": self.setpoint_tol_mps2,
            "setpoint_mismatch_ticks": self.setpoint_mismatches,
            "first_setpoint_mismatch": None if first_sp is None else {"tick": first_sp.tick, "t_s": first_sp.t_s,
                                                                       "diff_mps2": first_sp.setpoint_diff_mps2},
            "setpoint_diff_mps2": median_p95_max(diffs),
            "identical": self.identical,
            "recorded_duration_s": dur,
            "wall_time_s": wall,
            "ticks_per_s": self.n_ticks / wall if wall > 0 else None,
            "frames": self.frames,
            "frames_per_s": self.frames / wall if wall > 0 and self.frames else None,
            "real_time_factor": dur / wall if wall > 0 and dur > 0 else None,
            "interrupted": self.interrupted,
            "jobs": self.jobs,
            "warmup_ticks": self.warmup_ticks,
            "issues": list(self.issues),
        }


def _setpoint_diff(snap: FleetSnapshot, rec: np.ndarray | None, rep: np.ndarray) -> float:
    if rec is None:
        return math.nan
    rec = np.asarray(rec, dtype=float).reshape(-1, 3)
    rep = np.asarray(rep, dtype=float).reshape(-1, 3)
    ctl = np.asarray(snap.uav_controlled, dtype=bool)
    both = np.isfinite(rec) & np.isfinite(rep) & ctl[:, None]
    if not both.any():
        return math.nan
    return float(np.max(np.abs(rec[both] - rep[both])))


def replay_inputs(
    inputs: Iterable[ReplayInput],
    config: Any,
    feature_rules: Sequence[FeatureRule],
    n_uav: int,
    n_usv: int,
    *,
    speed: float | None = None,
    setpoint_tol_mps2: float = DEFAULT_SETPOINT_TOL_MPS2,
    on_tick: Callable[[FleetSnapshot, TickResult], None] | None = None,
    keep: bool = True,
    stop: Callable[[], bool] | None = None,
) -> ReplayReport:
    """Run every input through a fresh ``Controller(config, feature_rules, n_uav, n_usv)``.

    ``speed``: None replays as fast as possible; X > 0 paces ticks at X times recorded time.
    ``keep``: keep snapshots and results in the report (for writing results). ``stop()`` is
    polled each tick (Ctrl-C handling is the caller's; a KeyboardInterrupt ends the replay with
    ``interrupted`` set and what was replayed so far)."""
    from cduuf_mav.controller import make_controller

    ctl = make_controller(config, feature_rules, n_uav, n_usv)
    rep = ReplayReport(backend=str(getattr(ctl, "backend_name", "?")), setpoint_tol_mps2=setpoint_tol_mps2)
    t_wall0 = time.perf_counter()
    t_rec0: float | None = None
    k = 0
    try:
        for item in inputs:
            if stop is not None and stop():
                rep.interrupted = True
                break
            snap = item.snapshot
            if speed is not None and speed > 0:
                if t_rec0 is None:
                    t_rec0 = snap.t_s
                due = t_wall0 + (snap.t_s - t_rec0) / speed
                while (lag := due - time.perf_counter()) > 0 and not (stop is not None and stop()):
                    time.sleep(min(lag, 0.1))
                if stop is not None and stop():
                    rep.interrupted = True
                    break
            res = ctl.tick(snap)
            ra = item.recorded_assignment
            rep.comparisons.append(TickComparison(
                tick=k, t_s=float(snap.t_s), recorded_assignment=ra, replayed_assignment=tuple(res.assignment),
                same_assignment=None if ra is None else tuple(ra) == tuple(res.assignment),
                setpoint_diff_mps2=_setpoint_diff(snap, item.recorded_accel_enu_mps2, res.accel_enu_mps2),
                recorded_status=item.recorded_status, replayed_status=str(res.diagnostics.status),
                replayed_solver_time_s=float(res.diagnostics.solver_time_s),
            ))
            rep.frames += item.n_frames
            if keep:
                rep.snapshots.append(snap)
                rep.results.append(res)
            if on_tick is not None:
                on_tick(snap, res)
            k += 1
    except KeyboardInterrupt:
        rep.interrupted = True
    rep.wall_time_s = time.perf_counter() - t_wall0
    return rep


# ---- parallel replay ----------------------------------------------------------------------

DEFAULT_WARMUP_TICKS = 10
"""Ticks replayed (and discarded) before each parallel chunk, to rebuild the controller's state."""


def _worker_init() -> None:
    """Workers die on SIGTERM (Pool.terminate) and leave Ctrl-C to the parent."""
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})  # the parent may block it (sigwait)


def _replay_chunk(args: tuple[Any, ...]) -> tuple[list[TickComparison], list[TickResult], float]:
    inputs, warm, config, rules, n_uav, n_usv, tol = args
    rep = replay_inputs(inputs, config, rules, n_uav, n_usv, setpoint_tol_mps2=tol, keep=True)
    return rep.comparisons[warm:], rep.results[warm:], rep.wall_time_s


def replay_parallel(
    inputs: Sequence[ReplayInput],
    config: Any,
    feature_rules: Sequence[FeatureRule],
    n_uav: int,
    n_usv: int,
    *,
    jobs: int = 2,
    warmup_ticks: int = DEFAULT_WARMUP_TICKS,
    setpoint_tol_mps2: float = DEFAULT_SETPOINT_TOL_MPS2,
    stop: Callable[[], bool] | None = None,
) -> ReplayReport:
    """:func:`replay_inputs` as fast as possible in ``jobs`` worker processes, one contiguous
    chunk each. Each chunk starts with a fresh Controller that first replays the
    ``warmup_ticks`` ticks before the chunk (results discarded): the controller's only memory
    is its previous assignment (and the solver's model), so once the warm-up has re-created it
    the chunk's decisions equal a sequential replay's. That is a property of the recording, not
    a guarantee (ties between assignments could keep chains apart longer), so the comparison
    with the recording, reported as usual, is the check. ``stop()`` is polled; on stop the
    workers are terminated and the report is ``interrupted`` with no ticks."""
    import multiprocessing as mp

    items = list(inputs)
    n = len(items)
    jobs = max(1, min(int(jobs), n))
    if jobs == 1:
        return replay_inputs(items, config, feature_rules, n_uav, n_usv, setpoint_tol_mps2=setpoint_tol_mps2, stop=stop)
    bounds = [n * c // jobs for c in range(jobs + 1)]
    tasks = []
    for c in range(jobs):
        a, b = bounds[c], bounds[c + 1]
        w = min(warmup_ticks, a)
        tasks.append((items[a - w : b], w, config, tuple(feature_rules), n_uav, n_usv, setpoint_tol_mps2))
    rep = ReplayReport(setpoint_tol_mps2=setpoint_tol_mps2)
    t0 = time.perf_counter()
    ctx = mp.get_context("fork")
    pool = ctx.Pool(jobs, initializer=_worker_init)
    rep.jobs, rep.warmup_ticks = jobs, warmup_ticks
    try:
        pending = [pool.apply_async(_replay_chunk, (t,)) for t in tasks]
        while not all(p.ready() for p in pending):
            if stop is not None and stop():
                rep.interrupted = True
                pool.terminate()
                return rep
            time.sleep(0.05)
        k = 0
        for c, p in enumerate(pending):
            comps, results, _ = p.get()
            a = bounds[c]
            for off, (cmp_, res) in enumerate(zip(comps, results)):
                rep.comparisons.append(TickComparison(
                    tick=k, t_s=cmp_.t_s, recorded_assignment=cmp_.recorded_assignment,
                    replayed_assignment=cmp_.replayed_assignment, same_assignment=cmp_.same_assignment,
                    setpoint_diff_mps2=cmp_.setpoint_diff_mps2, recorded_status=cmp_.recorded_status,
                    replayed_status=cmp_.replayed_status, replayed_solver_time_s=cmp_.replayed_solver_time_s))
                rep.results.append(res)
                rep.snapshots.append(items[a + off].snapshot)
                rep.frames += items[a + off].n_frames
                if not rep.backend:
                    rep.backend = str(res.diagnostics.backend)
                k += 1
    except KeyboardInterrupt:
        rep.interrupted = True
        pool.terminate()
        return rep
    finally:
        pool.close()
        pool.join()
        rep.wall_time_s = time.perf_counter() - t0
    return rep


# ---- own recordings ----------------------------------------------------------------------


@dataclass
class LoadedRecording:
    """A recording folder read for replay."""

    manifest: Any
    inputs: list[ReplayInput]
    feature_rules: tuple[FeatureRule, ...]
    n_uav: int
    n_usv: int
    issues: list[str]
    tlog_frames: int


def load_recording(folder: str | Path, *, read_tlog_too: bool = True) -> LoadedRecording:
    """Read a recording folder's manifest and MCAP into replay inputs (recorded order).

    A cut-short or corrupt MCAP gives the ticks before the damage and an issue naming it; a
    folder with no readable tick raises :class:`~cduuf_mav.recording.RecordingError`."""
    from cduuf_mav.fleet import PAPER_FEATURES
    from cduuf_mav.recording.manifest import RecordingError, read_manifest
    from cduuf_mav.recording.mcap_log import read_mcap

    man = read_manifest(folder)
    issues: list[str] = []
    if man.status != "closed":
        issues.append(f"{man.folder}: recording was not closed cleanly (manifest status {man.status!r})")
    if not man.mcap_path.exists():
        raise RecordingError(f"{man.mcap_path}: missing (the recording's MCAP)")
    mc = read_mcap(man.mcap_path, with_usv=False)
    if mc.error:
        issues.append(mc.error)
    if mc.bad_messages:
        issues.append(f"{man.mcap_path}: {mc.bad_messages} messages could not be decoded (skipped)")
    inputs: list[ReplayInput] = []
    ids: tuple[tuple[int, ...], tuple[int, ...]] | None = None
    ticks = sorted(mc.ticks, key=lambda r: (r.log_time_ns, r.tick))
    for rt in ticks:
        s = rt.snapshot
        key = (tuple(s.uav_ids), tuple(s.usv_ids))
        if ids is None:
            ids = key
        elif key != ids:
            issues.append(f"tick {rt.tick}: fleet changed ({key} vs {ids}); skipped")
            continue
        r = rt.result
        if r is None:
            issues.append(f"tick {rt.tick}: snapshot without recorded result (compared on nothing)")
        inputs.append(ReplayInput(
            snapshot=s,
            recorded_accel_enu_mps2=None if r is None else np.asarray(r.accel_enu_mps2, dtype=float),
            recorded_assignment=None if r is None else tuple(r.assignment),
            recorded_status=None if r is None else str(r.diagnostics.status),
        ))
    if not inputs:
        raise RecordingError(f"{man.folder}: no readable tick in {man.mcap_path.name}" + (f" ({mc.error})" if mc.error else ""))
    frames = 0
    if read_tlog_too and man.tlog_path.exists():
        from cduuf_mav.recording.tlog import read_tlog

        tl = read_tlog(man.tlog_path)
        frames = len(tl.frames)
        bad = {k: v for k, v in tl.counts().items() if k in ("truncated", "corrupt", "bad_crc")}
        if bad:
            issues.append(tl.summary())
    rules = man.feature_rules or PAPER_FEATURES
    assert ids is not None
    return LoadedRecording(man, inputs, tuple(rules), len(ids[0]), len(ids[1]), issues, frames)


def recorded_config(man: Any, config_path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Any:
    """The configuration to replay with: the recording's own, or ``config_path`` (a what-if),
    then ``overrides``."""
    from cduuf_mav.config import load_config

    if config_path is not None:
        return load_config(config_path, overrides or {})
    return load_config(None, {**dict(man.config), **(overrides or {})})
