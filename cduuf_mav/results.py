"""Run results shared by the simulator, the ground station and replay: the trajectory and its
figures (pure: no files, no plots).

A :class:`TrajectoryRecorder` is filled one control tick at a time; it yields a
:class:`Trajectory` (arrays over ticks). :func:`summarize` computes every reported figure from
trajectory-level data only and :func:`format_summary` prints it. Storing a run (``trajectory.csv``,
``ticks.csv``, ``summary.json``, figures) is :mod:`cduuf_mav.run_folder`.

Frames and units: ENU metres (z up, sea surface z = 0), m/s, seconds. Vehicle ids are 1-based
(the paper's numbering, or the ground station's ids); an assignment of 0 / empty means "none".
This module does not depend on the simulator.
"""

from __future__ import annotations

import itertools
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cduuf_mav.fleet import FeatureRule, FleetSnapshot, TickDiagnostics, TickResult
from cduuf_mav.stats import median_p95_max

DEFAULT_D_MIN_M = 1.0
"""The paper's safe distance D_min (m)."""
DEFAULT_LANDING_THRESHOLD_M = 0.1
"""A UAV has landed at the first tick from which its landing error stays below this (m)."""
DEFAULT_FINAL_WINDOW_S = 2.0
"""The final landing error is the maximum over the last this-many seconds (docs/paper.md: the
error oscillates with the USV's sinusoid, so the last tick alone understates it)."""

@dataclass
class Trajectory:
    """A run over T ticks with n_a UAVs, n_s USVs and n_f features.

    ``assignment[k, i]`` is the USV id assigned to UAV ``uav_ids[i]`` at tick k (0: none).
    ``usv_features[k]`` are the USV feature values the controller saw at tick k. ``ticks`` holds
    one :class:`TickDiagnostics` per tick when known (None when read from a CSV without
    ``ticks.csv``). ``uav_features`` (n_a, n_f) and ``feature_rules`` let :func:`summarize` check
    compatibility; they are None when unknown. ``uav_accel_enu_mps2`` (T, n_a, 3) is the commanded
    acceleration of each tick (ENU m/s^2) and ``uav_accel_limit_mps2`` (n_a,) each UAV's per-axis
    limit xi, both None when unknown (not stored in ``trajectory.csv``).
    """

    t_s: np.ndarray
    uav_ids: tuple[int, ...]
    usv_ids: tuple[int, ...]
    feature_names: tuple[str, ...]
    uav_position_enu_m: np.ndarray
    uav_velocity_enu_mps: np.ndarray
    assignment: np.ndarray
    usv_position_enu_m: np.ndarray
    usv_features: np.ndarray
    ticks: list[TickDiagnostics] | None = None
    uav_features: np.ndarray | None = None
    feature_rules: tuple[FeatureRule, ...] | None = None
    uav_accel_enu_mps2: np.ndarray | None = None
    uav_accel_limit_mps2: np.ndarray | None = None

    @property
    def n_ticks(self) -> int:
        return len(self.t_s)

    def landing_errors_m(self) -> np.ndarray:
        """(T, n_a) distance |q_i - eta_j| (m, 3D) to the USV assigned at that tick; NaN if none."""
        col = {sid: k for k, sid in enumerate(self.usv_ids)}
        err = np.full(self.assignment.shape, np.nan)
        if self.n_ticks == 0 or not self.usv_ids:
            return err
        idx = np.vectorize(lambda a: col.get(int(a), -1), otypes=[int])(self.assignment)
        rows = np.arange(self.n_ticks)
        for i in range(len(self.uav_ids)):
            ok = idx[:, i] >= 0
            eta = self.usv_position_enu_m[rows[ok], idx[ok, i]]
            err[ok, i] = np.linalg.norm(self.uav_position_enu_m[ok, i] - eta, axis=1)
        return err

    def pair_distances_m(self) -> tuple[list[tuple[int, int]], np.ndarray]:
        """UAV id pairs (i < k in id order) and the (T, n_pairs) distances |q_i - q_k| (m)."""
        idx = list(itertools.combinations(range(len(self.uav_ids)), 2))
        pairs = [(self.uav_ids[a], self.uav_ids[b]) for a, b in idx]
        q = self.uav_position_enu_m
        d = np.stack([np.linalg.norm(q[:, a] - q[:, b], axis=1) for a, b in idx], axis=1) if idx else np.zeros((self.n_ticks, 0))
        return pairs, d

    def compatibility_at(self, k: int) -> np.ndarray | None:
        """(n_s, n_a) compatibility M (eq. 8) with the USV features of tick k, or None if the UAV
        features or rules are unknown."""
        if self.uav_features is None or self.feature_rules is None:
            return None
        from cduuf_mav.features import compatibility

        return np.asarray(compatibility(self.uav_features, self.usv_features[k], self.feature_rules), dtype=bool)


class TrajectoryRecorder:
    """Collects one row per control tick; call :meth:`record` (or :meth:`record_tick`) each tick,
    then :meth:`trajectory`."""

    def __init__(
        self,
        uav_ids: Sequence[int],
        usv_ids: Sequence[int],
        feature_names: Sequence[str],
        uav_features: np.ndarray | None = None,
        feature_rules: Sequence[FeatureRule] | None = None,
    ) -> None:
        self.uav_ids = tuple(int(i) for i in uav_ids)
        self.usv_ids = tuple(int(j) for j in usv_ids)
        self.feature_names = tuple(feature_names)
        self.uav_features = None if uav_features is None else np.array(uav_features, dtype=float)
        self.feature_rules = None if feature_rules is None else tuple(feature_rules)
        self._t: list[float] = []
        self._q: list[np.ndarray] = []
        self._p: list[np.ndarray] = []
        self._a: list[np.ndarray] = []
        self._eta: list[np.ndarray] = []
        self._f: list[np.ndarray] = []
        self._diag: list[TickDiagnostics | None] = []
        self._u: list[np.ndarray | None] = []
        self._xi: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self._t)

    def record(
        self,
        t_s: float,
        uav_position_enu_m: np.ndarray,
        uav_velocity_enu_mps: np.ndarray,
        assignment: Sequence[int | None],
        usv_position_enu_m: np.ndarray,
        usv_features: np.ndarray,
        diagnostics: TickDiagnostics | None = None,
        accel_enu_mps2: np.ndarray | None = None,
        accel_limit_mps2: np.ndarray | None = None,
    ) -> None:
        """One tick: UAV states (n_a, 3) ENU m and m/s, assigned USV id per UAV (None: none),
        USV positions (n_s, 3) ENU m and feature values (n_s, n_f) as the controller saw them;
        optionally the commanded accelerations (n_a, 3) ENU m/s^2 and the UAVs' limits xi (n_a,)
        m/s^2 (the last given is kept)."""
        n_a, n_s, n_f = len(self.uav_ids), len(self.usv_ids), len(self.feature_names)
        q = np.array(uav_position_enu_m, dtype=float).reshape(n_a, 3)
        p = np.array(uav_velocity_enu_mps, dtype=float).reshape(n_a, 3)
        eta = np.array(usv_position_enu_m, dtype=float).reshape(n_s, 3)
        f = np.array(usv_features, dtype=float).reshape(n_s, n_f)
        if len(assignment) != n_a:
            raise ValueError(f"assignment has {len(assignment)} entries, expected {n_a}")
        self._t.append(float(t_s))
        self._q.append(q)
        self._p.append(p)
        self._a.append(np.array([0 if a is None else int(a) for a in assignment], dtype=int))
        self._eta.append(eta)
        self._f.append(f)
        self._diag.append(diagnostics)
        self._u.append(None if accel_enu_mps2 is None else np.array(accel_enu_mps2, dtype=float).reshape(n_a, 3))
        if accel_limit_mps2 is not None:
            self._xi = np.array(accel_limit_mps2, dtype=float).reshape(n_a)

    def record_tick(self, snap: FleetSnapshot, result: TickResult) -> None:
        """One tick from the controller's input snapshot and its output."""
        if tuple(snap.uav_ids) != self.uav_ids or tuple(snap.usv_ids) != self.usv_ids:
            raise ValueError("snapshot ids differ from the recorder's uav_ids / usv_ids")
        self.record(
            snap.t_s,
            snap.uav_position_enu_m,
            snap.uav_velocity_enu_mps,
            result.assignment,
            snap.usv_position_enu_m,
            snap.usv_features,
            result.diagnostics,
            accel_enu_mps2=result.accel_enu_mps2,
            accel_limit_mps2=snap.uav_accel_limit_mps2,
        )

    def trajectory(self) -> Trajectory:
        """The ticks recorded so far as arrays."""
        n_a, n_s, n_f = len(self.uav_ids), len(self.usv_ids), len(self.feature_names)
        T = len(self._t)

        def stack(xs: list[np.ndarray], shape: tuple[int, ...], dtype: Any = float) -> np.ndarray:
            return np.stack(xs) if xs else np.zeros((0, *shape), dtype=dtype)

        ticks = None if T == 0 or any(d is None for d in self._diag) else [d for d in self._diag if d is not None]
        return Trajectory(
            t_s=np.array(self._t, dtype=float),
            uav_ids=self.uav_ids,
            usv_ids=self.usv_ids,
            feature_names=self.feature_names,
            uav_position_enu_m=stack(self._q, (n_a, 3)),
            uav_velocity_enu_mps=stack(self._p, (n_a, 3)),
            assignment=stack(self._a, (n_a,), int),
            usv_position_enu_m=stack(self._eta, (n_s, 3)),
            usv_features=stack(self._f, (n_s, n_f)),
            ticks=ticks,
            uav_features=self.uav_features,
            feature_rules=self.feature_rules,
            uav_accel_enu_mps2=None if T == 0 or any(u is None for u in self._u) else np.stack(self._u),  # type: ignore[arg-type]
            uav_accel_limit_mps2=self._xi,
        )


# ---- summary -----------------------------------------------------------------------------------
def _stats_ms(x: Sequence[float]) -> dict[str, float | None]:
    s = median_p95_max(x, scale=1e3)
    return {"median": None, "p95": None, "max": None} if s is None else dict(s)


def _assign_list(row: np.ndarray) -> list[int | None]:
    return [int(v) if v else None for v in row]


def summarize(
    traj: Trajectory,
    d_min_m: float = DEFAULT_D_MIN_M,
    landing_threshold_m: float = DEFAULT_LANDING_THRESHOLD_M,
    final_window_s: float = DEFAULT_FINAL_WINDOW_S,
) -> dict[str, Any]:
    """Every reported figure of a run, computed from the trajectory (JSON-ready dict).

    Keys: ``n_ticks``, ``duration_s``, ``assignment_segments`` (fleet assignment over time, a
    list of ``{t_start_s, t_end_s, assignment}``, assignment by UAV in ``uav_ids`` order),
    ``final_assignment``, ``switches`` (ticks at which the fleet assignment changed) and
    ``switches_per_uav``, ``landing_time_s`` (per UAV: first tick from which its error stays below
    ``landing_threshold_m`` to the end; None if never), ``final_window_max_error_m`` (per UAV: max
    landing error over the last ``final_window_s``; None if unassigned there),
    ``min_distance`` (``{distance_m, t_s, pair}``), ``first_below_d_min`` (``{t_s, pair,
    distance_m}`` or None), ``ticks_below_d_min``, ``max_uavs_per_usv`` and ``one_uav_per_usv``,
    ``final_usv_compatible`` (per UAV, None when features are unknown),
    ``incompatible_assignment_ticks`` and ``first_incompatible_assignment``, ``min_altitude_m``
    and ``min_altitude_t_s`` (per UAV, ENU z) and ``first_below_surface`` (first tick a UAV is
    lower than ``-landing_threshold_m``: the double integrator has no floor), and from the tick
    diagnostics: ``backend``, ``status_counts``, ``infeasible_ticks``, ``fallback_ticks``,
    ``solve_wall_ms`` and ``solver_ms`` (median, p95, max).
    """
    T, n_a = traj.assignment.shape if traj.n_ticks else (0, len(traj.uav_ids))
    out: dict[str, Any] = {
        "uav_ids": list(traj.uav_ids),
        "usv_ids": list(traj.usv_ids),
        "n_ticks": int(T),
        "duration_s": float(traj.t_s[-1] - traj.t_s[0]) if T else 0.0,
        "d_min_m": d_min_m,
        "landing_threshold_m": landing_threshold_m,
        "final_window_s": final_window_s,
    }
    if T == 0:
        return out
    t = traj.t_s
    A = traj.assignment
    # assignment over time
    segments: list[dict[str, Any]] = []
    start = 0
    for k in range(1, T + 1):
        if k == T or not np.array_equal(A[k], A[start]):
            segments.append({"t_start_s": float(t[start]), "t_end_s": float(t[k - 1]), "assignment": _assign_list(A[start])})
            start = k
    out["assignment_segments"] = segments
    out["final_assignment"] = _assign_list(A[-1])
    changed = np.any(A[1:] != A[:-1], axis=1)
    out["switches"] = int(changed.sum())
    out["switches_per_uav"] = [int(v) for v in (A[1:] != A[:-1]).sum(axis=0)]
    # landing
    err = traj.landing_errors_m()
    landing_time: list[float | None] = []
    for i in range(n_a):
        ok = np.isfinite(err[:, i]) & (err[:, i] < landing_threshold_m)
        if not ok[-1]:
            landing_time.append(None)
            continue
        bad = np.flatnonzero(~ok)
        landing_time.append(float(t[bad[-1] + 1]) if len(bad) else float(t[0]))
    out["landing_time_s"] = landing_time
    win = t >= t[-1] - final_window_s
    fw: list[float | None] = []
    for i in range(n_a):
        e = err[win, i]
        fw.append(None if np.any(~np.isfinite(e)) else float(e.max()))
    out["final_window_max_error_m"] = fw
    out["final_error_m"] = [None if not np.isfinite(e) else float(e) for e in err[-1]]
    # inter-UAV distances
    pairs, dist = traj.pair_distances_m()
    if pairs and np.isfinite(dist).any():  # NaN (a UAV with no known position) is ignored
        k, m = (int(x) for x in np.unravel_index(int(np.argmin(np.where(np.isfinite(dist), dist, np.inf))), dist.shape))
        out["min_distance"] = {"distance_m": float(dist[k, m]), "t_s": float(t[k]), "pair": list(pairs[m])}
        below = dist < d_min_m
        rows = np.flatnonzero(below.any(axis=1))
        if len(rows):
            k0 = int(rows[0])
            m0 = int(np.argmin(np.where(below[k0], dist[k0], np.inf)))
            out["first_below_d_min"] = {"t_s": float(t[k0]), "pair": list(pairs[m0]), "distance_m": float(dist[k0, m0])}
        else:
            out["first_below_d_min"] = None
        out["ticks_below_d_min"] = int(len(rows))
    else:
        out["min_distance"] = None
        out["first_below_d_min"] = None
        out["ticks_below_d_min"] = 0
    # altitude: the double integrator has no floor, so a UAV can pass below the sea surface
    z = traj.uav_position_enu_m[:, :, 2]
    zf = np.where(np.isfinite(z), z, np.inf)
    out["min_altitude_m"] = [float(v) if np.isfinite(v) else None for v in zf.min(axis=0)]
    out["min_altitude_t_s"] = [float(t[k]) for k in zf.argmin(axis=0)]
    under = np.flatnonzero((zf < -landing_threshold_m).any(axis=1))
    if len(under):
        k0 = int(under[0])
        i0 = int(np.argmin(zf[k0]))
        out["first_below_surface"] = {"t_s": float(t[k0]), "uav": traj.uav_ids[i0], "z_m": float(zf[k0, i0])}
    else:
        out["first_below_surface"] = None
    # one UAV per USV
    most = 0
    for k in range(T):
        c = Counter(int(v) for v in A[k] if v)
        most = max(most, max(c.values(), default=0))
    out["max_uavs_per_usv"] = most
    out["one_uav_per_usv"] = most <= 1
    # compatibility of the assignment
    col = {sid: j for j, sid in enumerate(traj.usv_ids)}
    if traj.uav_features is not None and traj.feature_rules is not None:
        bad_ticks = 0
        first_bad = None
        cache: dict[bytes, np.ndarray] = {}
        for k in range(T):
            key = traj.usv_features[k].tobytes()
            if key not in cache:
                cache[key] = traj.compatibility_at(k)  # type: ignore[assignment]
            M = cache[key]
            bad_uavs = [i for i in range(n_a) if A[k, i] and not M[col[int(A[k, i])], i]]
            if bad_uavs:
                bad_ticks += 1
                if first_bad is None:
                    first_bad = {"t_s": float(t[k]), "uav": traj.uav_ids[bad_uavs[0]], "usv": int(A[k, bad_uavs[0]])}
        Mf = cache[traj.usv_features[-1].tobytes()]
        out["final_usv_compatible"] = [bool(A[-1, i]) and bool(Mf[col[int(A[-1, i])], i]) for i in range(n_a)]
        out["incompatible_assignment_ticks"] = bad_ticks
        out["first_incompatible_assignment"] = first_bad
    else:
        out["final_usv_compatible"] = None
        out["incompatible_assignment_ticks"] = None
        out["first_incompatible_assignment"] = None
    # solver diagnostics
    if traj.ticks is not None:
        st = Counter(d.status for d in traj.ticks)
        out["backend"] = sorted({d.backend for d in traj.ticks})
        out["status_counts"] = dict(st)
        out["infeasible_ticks"] = int(st.get("infeasible", 0))
        out["fallback_ticks"] = int(sum(d.fallback for d in traj.ticks))
        out["solve_wall_ms"] = _stats_ms([d.wall_time_s for d in traj.ticks])
        out["solver_ms"] = _stats_ms([d.solver_time_s for d in traj.ticks])
    else:
        out["backend"] = None
    return out


def _fmt(x: float | None, spec: str = ".3f") -> str:
    return "-" if x is None else format(x, spec)


def format_summary(s: dict[str, Any]) -> str:
    """The short human-readable printout of a :func:`summarize` dict."""
    lines = []
    ids = s["uav_ids"]
    if s.get("n_ticks", 0) == 0:
        return "no ticks recorded"
    lines.append(f"ticks {s['n_ticks']}  duration {s['duration_s']:.2f} s  backend {', '.join(s.get('backend') or ['-'])}")
    lines.append("assignment over time (UAV " + ",".join(str(i) for i in ids) + " -> USV):")
    segs = s["assignment_segments"]
    shown = segs if len(segs) <= 12 else segs[:6] + [None] + segs[-5:]
    for seg in shown:
        if seg is None:
            lines.append(f"  ... {len(segs) - 11} more segments ...")
            continue
        a = ",".join("-" if v is None else str(v) for v in seg["assignment"])
        lines.append(f"  {seg['t_start_s']:7.2f} - {seg['t_end_s']:7.2f} s  {{{a}}}")
    lines.append(f"assignment switches: {s['switches']} (per UAV {s['switches_per_uav']})")
    lt = "  ".join(f"UAV{i} {_fmt(v, '.2f')}" for i, v in zip(ids, s["landing_time_s"]))
    lines.append(f"landing time s (error < {s['landing_threshold_m']} m from then on): {lt}")
    fw = "  ".join(f"UAV{i} {_fmt(v, '.4f')}" for i, v in zip(ids, s["final_window_max_error_m"]))
    lines.append(f"final-window ({s['final_window_s']} s) max landing error m: {fw}")
    md = s.get("min_distance")
    if md:
        lines.append(f"min inter-UAV distance {md['distance_m']:.3f} m at t = {md['t_s']:.2f} s (UAV {md['pair'][0]}-{md['pair'][1]}); D_min {s['d_min_m']} m")
    fb = s.get("first_below_d_min")
    lines.append(
        "no pair closer than D_min" if not fb
        else f"first pair closer than D_min: UAV {fb['pair'][0]}-{fb['pair'][1]} at t = {fb['t_s']:.2f} s ({fb['distance_m']:.3f} m); {s['ticks_below_d_min']} ticks below"
    )
    if s.get("min_altitude_m"):
        alts = [(v, i, tt) for v, i, tt in zip(s["min_altitude_m"], ids, s["min_altitude_t_s"]) if v is not None]
        if alts:
            v, i, tt = min(alts)
            fb_s = s.get("first_below_surface")
            note = (f"; below the sea surface (z < -{s['landing_threshold_m']} m) first at t = {fb_s['t_s']:.2f} s (UAV{fb_s['uav']})"
                    if fb_s else "")
            lines.append(f"lowest UAV altitude {v:.3f} m (UAV{i} at t = {tt:.2f} s){note}")
    lines.append(f"at most one UAV per USV: {s['one_uav_per_usv']}")
    if s.get("final_usv_compatible") is not None:
        lines.append(
            f"final USV compatible: {s['final_usv_compatible']}; ticks with an incompatible assignment: {s['incompatible_assignment_ticks']}"
        )
    if s.get("solve_wall_ms"):
        w, v = s["solve_wall_ms"], s["solver_ms"]
        lines.append(
            f"tick wall ms: median {_fmt(w['median'], '.2f')} p95 {_fmt(w['p95'], '.2f')} max {_fmt(w['max'], '.2f')};"
            f" solver ms: median {_fmt(v['median'], '.2f')} p95 {_fmt(v['p95'], '.2f')} max {_fmt(v['max'], '.2f')}"
        )
        lines.append(f"infeasible ticks {s['infeasible_ticks']}, fallback ticks {s['fallback_ticks']}, status {s['status_counts']}")
    return "\n".join(lines)
