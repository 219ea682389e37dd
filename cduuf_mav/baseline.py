"""The decoupled baseline (``controller = "baseline"``): assign first, then one small QP per UAV.
Pure: no I/O. The same interface as :class:`~cduuf_mav.controller.Controller` (it is one).

1. **Assignment** by linear assignment (``scipy.optimize.linear_sum_assignment``) on the cost
   ``c_assign (1 - M[j, i]) + |q_i - eta_j|`` (the paper's compatibility price C per incompatible
   pair, plus the 3D distance in m), unavailable USVs and, with ``hard_compatibility``, forbidden
   pairs excluded (priced by C instead when no compatible assignment exists, as the MIQP does). The
   assignment is kept until M (with the USVs' availability) or the set of controlled UAVs changes
   (a feature event such as the paper's USV-6 failure, a silent USV, a UAV lost or back) or it is
   no longer admissible, and recomputed then (``baseline_reassign = "on_change"``);
   ``"every_tick"`` recomputes it every tick.
2. **Per-UAV CLF-CBF QPs** with the assignment fixed: UAV i's rows of (17) exactly as the MIQP
   states them (cduuf_mav/miqp/rows.py, ``Rows.fixed``: (17b) for every USV, (17d), (17d'),
   (17d''), the box and the surface bound, the same objective), and each CBF row (17c) of pair
   (i, k), ``g . (u_i - u_k) <= r``, split between the two UAVs: ``g . u_i <= r / 2`` and
   ``-g . u_k <= r / 2`` (the whole ``r`` for the one UAV of a pair whose other is not
   controlled, u_k = 0). The halves add up to the pair's row, so a tick whose QPs all solve meets
   every row of (17) for its assignment (checked, as the MIQP's answer is). Each QP (3 + n_s
   (+ 1) variables) is solved by quadprog's dual active-set method (licence-free).

A UAV whose QP is infeasible (its half of a CBF row cannot be met within its box, or its matched
CLF row, whose slack (17d) caps at delta_max / kappa) is given the configured fallback command
alone (the brake; others keep their QP's command) and the tick reports status ``infeasible``
with ``fallback`` set. Invalid input, an exception, or more controlled UAVs than available USVs
fall back for the whole fleet, as the MIQP controller does.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from scipy.optimize import linear_sum_assignment

from cduuf_mav.controller import Controller, InvalidInput
from cduuf_mav.fleet import FleetSnapshot, TickDiagnostics, TickResult
from cduuf_mav.miqp.fixed_qp import polish_slacks
from cduuf_mav.miqp.problem import TickProblem, assignment_to_alpha
from cduuf_mav.miqp.rows import Rows

BACKEND_NAME = "baseline"
_EXCLUDED = 1e12  # cost of a pair the assignment may not use (unavailable USV, forbidden pair)


def assignment_cost(prob: TickProblem, uav_position_enu_m: np.ndarray, usv_position_enu_m: np.ndarray,
                    hard: bool) -> np.ndarray:
    """(n_a, n_s) cost of UAV i on USV j: C (1 - M[j, i]) + |q_i - eta_j| (m), ``_EXCLUDED`` for
    an unavailable USV and, when ``hard``, a pair in ``prob.forbid``."""
    q = np.asarray(uav_position_enu_m, dtype=float)
    eta = np.asarray(usv_position_enu_m, dtype=float)
    dist = np.linalg.norm(np.nan_to_num(q)[:, None, :] - np.nan_to_num(eta)[None, :, :], axis=2)
    cost = prob.c_assign * (1 - np.asarray(prob.m, dtype=float).T) + dist
    cost[:, ~np.asarray(prob.available, dtype=bool)] = _EXCLUDED
    if hard and prob.forbid is not None:
        cost[np.asarray(prob.forbid, dtype=bool).T] = _EXCLUDED
    return cost


def linear_assignment(cost: np.ndarray, controlled: np.ndarray) -> np.ndarray | None:
    """(n_a,) 0-based USV per UAV (-1 for an uncontrolled UAV) minimising the summed ``cost``
    over the controlled UAVs, one UAV per USV; None when some controlled UAV can only get an
    excluded pair."""
    rows = np.flatnonzero(np.asarray(controlled, dtype=bool))
    assign = -np.ones(cost.shape[0], dtype=int)
    if rows.size == 0:
        return assign
    if rows.size > cost.shape[1]:
        return None
    r, c = linear_sum_assignment(cost[rows])
    if np.any(cost[rows[r], c] >= _EXCLUDED):
        return None
    assign[rows[r]] = c
    return assign


def cbf_halves(prob: TickProblem) -> list[tuple[int, np.ndarray, float]]:
    """Each CBF row (17c) of ``prob`` as per-UAV rows ``(i, a, b)``: ``a . u_i <= b``. A pair of
    two controlled UAVs gives each half the right side; a pair with one controlled UAV gives it
    the whole; dropped pairs (g = 0) give nothing."""
    out: list[tuple[int, np.ndarray, float]] = []
    if not prob.cbf_enabled or prob.n_pairs == 0:
        return out
    ctl = np.asarray(prob.controlled, dtype=bool)
    for (i, k), g, r in zip(np.asarray(prob.cbf_pairs, dtype=int), np.asarray(prob.cbf_g, dtype=float),
                            np.asarray(prob.cbf_rhs, dtype=float)):
        if not np.any(g):
            continue
        both = ctl[i] and ctl[k]
        share = 0.5 * r if both else float(r)
        if ctl[i]:
            out.append((int(i), g, share))
        if ctl[k]:
            out.append((int(k), -g, share))
    return out


def uav_qp(rows: Rows, i: int, halves: list[tuple[int, np.ndarray, float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                                np.ndarray, np.ndarray]:
    """UAV i's QP from a fixed-assignment ``rows`` (no CBF rows), dense over its own columns
    (u_i, delta_i, s_i): (cols, p, c, A, b) for minimise sum p x^2 + c . x subject to A x <= b,
    its rows of (17), its bounds (as rows) and its CBF halves."""
    idx = rows.index
    cols = np.concatenate([idx.u[i], idx.delta[i], idx.s[i:i + 1] if idx.s.size else np.zeros(0, dtype=int)])
    loc = -np.ones(rows.n, dtype=int)
    loc[cols] = np.arange(cols.size)
    a_rows, b_rows = [], []
    for blk in rows.blocks:
        if not blk.cols.size:
            continue
        keep = np.all(loc[blk.cols] >= 0, axis=1)
        if not keep.any():
            continue
        a = np.zeros((int(keep.sum()), cols.size))
        np.add.at(a, (np.repeat(np.arange(a.shape[0]), blk.cols.shape[1]), loc[blk.cols[keep]].ravel()),
                  blk.vals[keep].ravel())
        a_rows.append(a)
        b_rows.append(blk.rhs[keep])
    own = [(g, r) for k, g, r in halves if k == i]
    if own:
        a = np.zeros((len(own), cols.size))
        a[:, :3] = np.array([g for g, _ in own])
        a_rows.append(a)
        b_rows.append(np.array([r for _, r in own]))
    lb, ub = rows.lb[cols], rows.ub[cols]
    eye = np.eye(cols.size)
    fin_u, fin_l = np.isfinite(ub), np.isfinite(lb)
    a_rows += [eye[fin_u], -eye[fin_l]]
    b_rows += [ub[fin_u], -lb[fin_l]]
    return cols, rows.p[cols], rows.c[cols], np.vstack(a_rows), np.concatenate(b_rows)


def solve_dense_qp(p: np.ndarray, c: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """argmin sum p x^2 + c . x subject to a x <= b (quadprog, Goldfarb-Idnani), or None when
    infeasible. Columns with p = 0 (an unpriced slack) get a 1e-9 weight so the Hessian is
    positive definite: it picks the smallest of equally good slacks (the slacks are recomputed
    exactly from u afterwards, ``polish_slacks``)."""
    import quadprog

    g = np.diag(2.0 * np.where(p > 0, p, 1e-9))
    try:
        x, *_ = quadprog.solve_qp(g, -np.asarray(c, dtype=float), -a.T.copy(), -b, 0)
    except ValueError:  # "constraints are inconsistent, no solution" (or a singular reduced problem)
        return None
    return np.asarray(x, dtype=float)


class BaselineController(Controller):
    """Linear assignment, then per-UAV CLF-CBF QPs (module docstring). Opens no MIQP backend."""

    _event_key: bytes = b""  # M (with availability) and the controlled UAVs of the last assignment

    def _open_backend(self, name: str) -> None:
        self._backend = None
        self._backend_error = ""

    @property
    def backend_name(self) -> str:
        return BACKEND_NAME

    def _assign(self, prob: TickProblem, snap: FleetSnapshot) -> tuple[np.ndarray | None, TickProblem]:
        """The tick's assignment and the problem it is admissible in (``forbid`` dropped when no
        compatible assignment exists: the priced form)."""
        prev = self._prev
        key = np.asarray(prob.m).tobytes() + np.asarray(prob.controlled).tobytes()  # M with availability
        if (self.config.baseline_reassign == "on_change" and prev is not None and key == self._event_key
                and prob.admits_assignment(prev)):
            return prev, prob
        self._event_key = key
        hard = prob.forbid is not None
        q, eta = snap.uav_position_enu_m, snap.usv_position_enu_m
        assign = linear_assignment(assignment_cost(prob, q, eta, hard), prob.controlled)
        if assign is None and hard:
            self.counters["compat_relaxed"] += 1
            prob = dataclasses.replace(prob, forbid=None)
            assign = linear_assignment(assignment_cost(prob, q, eta, False), prob.controlled)
        if assign is not None:
            self.counters["assignments"] += 1
        return assign, prob

    def tick(self, snap: FleetSnapshot) -> TickResult:
        """One control tick. Never raises; see the module docstring for the fallback rules."""
        t0 = time.perf_counter()
        self.counters["ticks"] += 1
        solver_time = 0.0
        try:
            try:
                self._check(snap)
            except InvalidInput as exc:
                return self._fallback(snap, "invalid_input", str(exc), t0, 0.0)
            prob = self.problem(snap)
            assign, prob = self._assign(prob, snap)
            if assign is None:
                return self._fallback(snap, "infeasible", "baseline: more controlled UAVs than available USVs", t0,
                                      0.0, prob)
            rows = dataclasses.replace(prob, cbf_enabled=False).rows(scaled=True).fixed(assign)
            halves = cbf_halves(prob)
            n_a = prob.n_a
            u = np.zeros((n_a, 3))
            failed: list[int] = []
            ctl = np.asarray(prob.controlled, dtype=bool)
            for i in np.flatnonzero(ctl):
                _cols, p, c, a, b = uav_qp(rows, int(i), halves)
                t1 = time.perf_counter()
                x = solve_dense_qp(p, c, a, b)
                solver_time += time.perf_counter() - t1
                if x is None:
                    failed.append(int(i))
                else:
                    u[i] = x[:3]
            lo, hi = prob.u_bounds()
            u = np.clip(u, lo, hi)
            message = ""
            if failed:
                self.counters["infeasible"] += 1
                self.counters["fallbacks"] += 1
                self.counters["uav_fallbacks"] += len(failed)
                v = np.nan_to_num(np.asarray(snap.uav_velocity_enu_mps, dtype=float))
                xi = prob.xi
                for k in failed:
                    u[k] = (-np.clip(self.config.brake_gain_per_s * v[k], -xi[k], xi[k])
                            if self.config.fallback in ("brake", "safety_qp") else 0.0)
                cmd = "zero" if self.config.fallback == "zero" else "brake"
                message = f"baseline: QP infeasible for UAV {', '.join(str(snap.uav_ids[k]) for k in failed)}: {cmd} command"
            else:
                delta = polish_slacks(prob, u, assign)
                viol = prob.max_violation(u, delta, assignment_to_alpha(assign, prob.n_s))
                if not viol <= self.config.solution_check_tol:
                    self.counters["check_failed"] += 1
                    return self._fallback(snap, "error", f"baseline: solution check failed: violation {viol:.3g}", t0,
                                          solver_time, prob)
                self.counters["optimal"] += 1
            prev = self._prev
            switched = prev is not None and not np.array_equal(prev, assign)
            if switched:
                self.counters["switches"] += 1
            self._prev = assign
            return TickResult(
                accel_enu_mps2=u, assignment=self._ids(snap, assign),
                diagnostics=TickDiagnostics(
                    status="infeasible" if failed else "optimal", backend=BACKEND_NAME,
                    wall_time_s=time.perf_counter() - t0, solver_time_s=solver_time, objective=None,
                    fallback=bool(failed), switched=switched, message=message, counters=dict(self.counters)))
        except Exception as exc:  # noqa: BLE001 - the control loop must never see an exception
            return self._fallback(snap, "error", f"{type(exc).__name__}: {exc}", t0, solver_time)
