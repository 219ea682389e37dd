"""The convex QP of (17) for one fixed assignment on Clarabel (licence-free interior point):
a translation of ``Rows.fixed`` (cduuf_mav/miqp/rows.py), (17d) in its 1/kappa-scaled form.

The translation: columns whose bounds coincide (an uncontrolled UAV's u, a u_z held at its
bound) are substituted by that value; every row is ``A x <= b`` and every finite bound a row
of its own, all in one nonnegative cone; the objective is 1/2 x' (2 diag p) x + c . x. The
interior-point answer meets its rows only to ~1e-9, so the slacks are then recomputed exactly
at its u (``polish_slacks``): the point meets every row but (17c) exactly and its (17a) value
(``TickProblem.objective``, comparable with any backend's) bounds the QP's optimum from above.

The scip backend's ``solve_qp`` (SCIP itself needs seconds to prove these QPs optimal on
5 x 6), and a reference for the tests. Pure: no I/O, no state.
"""

from __future__ import annotations

import time

import clarabel
import numpy as np

from cduuf_mav.miqp.problem import Solution, TickProblem, assignment_to_alpha
from cduuf_mav.miqp.rows import Rows

TOL = 1e-10  # Clarabel's gap and feasibility tolerances
_OK = ("Solved", "AlmostSolved")
_INFEASIBLE = ("PrimalInfeasible", "AlmostPrimalInfeasible")


def solve_fixed_qp(prob: TickProblem, assign: np.ndarray) -> Solution:
    """(17) with alpha fixed to ``assign`` ((n_a,) 0-based USV per UAV, -1 = none); the caller
    checks that ``assign`` is feasible for (17e)/(17f). Status optimal / infeasible / error."""
    t0 = time.perf_counter()
    try:
        assign = np.asarray(assign, dtype=int)
        x, status = solve_rows_qp(prob.rows(scaled=True).fixed(assign))
    except Exception as exc:  # noqa: BLE001 - a solver problem is an answer, not a crash
        return Solution(status="error", message=f"fixed QP (clarabel): {type(exc).__name__}: {exc}",
                        solver_time_s=time.perf_counter() - t0)
    elapsed = time.perf_counter() - t0
    if x is None:
        kind = "infeasible" if status in _INFEASIBLE else "error"
        return Solution(status=kind, message=f"fixed QP (clarabel): {status}", solver_time_s=elapsed)
    rows = prob.rows(scaled=True)
    u = x[rows.index.u]
    delta = polish_slacks(prob, u, assign)
    alpha = assignment_to_alpha(assign, prob.n_s)
    return Solution(status="optimal", u=u, delta=delta, alpha=alpha, objective=prob.objective(u, delta, alpha),
                    solver_time_s=elapsed, extra={"path": "fixed", "clarabel_status": status})


def solve_rows_qp(rows: Rows) -> tuple[np.ndarray | None, str]:
    """Clarabel on a continuous ``Rows`` (no alpha columns): (x clipped to the bounds, or None;
    Clarabel's status)."""
    assert rows.index.alpha is None, "a fixed-assignment form (Rows.fixed)"
    import scipy.sparse as sp  # here, not at import: 0.25 s of start-up for a rare path

    n = rows.n
    row, col, val, rhs, equal = rows.coo()
    fixed = rows.ub - rows.lb <= 1e-12
    x_fix = np.where(fixed, rows.lb, 0.0)
    free = np.flatnonzero(~fixed)
    new_col = -np.ones(n, dtype=int)
    new_col[free] = np.arange(free.size)
    n_rows = rhs.size
    # substitute the fixed columns: b - A[:, fixed] x_fixed
    shift = np.bincount(row, weights=val * x_fix[col], minlength=n_rows) if row.size else np.zeros(n_rows)
    keep = (new_col[col] >= 0) & (val != 0.0)
    a_lin = sp.csc_matrix((val[keep], (row[keep], new_col[col[keep]])), shape=(n_rows, free.size))
    lo, hi = rows.lb[free], rows.ub[free]
    eye = sp.identity(free.size, format="csc")
    eq = np.flatnonzero(equal)
    ineq = np.flatnonzero(~equal)
    a_mat = sp.vstack([a_lin[eq], a_lin[ineq], eye, -eye], format="csc")
    b_vec = np.concatenate([(rhs - shift)[eq], (rhs - shift)[ineq], hi, -lo])
    cones = ([clarabel.ZeroConeT(eq.size)] if eq.size else []) + [clarabel.NonnegativeConeT(ineq.size + 2 * free.size)]
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = TOL
    settings.tol_infeas_abs = settings.tol_infeas_rel = 1e-12
    settings.max_iter = 200
    res = clarabel.DefaultSolver(sp.diags(2.0 * rows.p[free], format="csc"), rows.c[free].astype(float), a_mat, b_vec,
                                 cones, settings).solve()
    status = str(res.status)
    if status not in _OK:
        return None, status
    x = x_fix.copy()
    x[free] = np.clip(np.asarray(res.x, dtype=float), lo, hi)
    return x, status


def polish_slacks(prob: TickProblem, u: np.ndarray, assign: np.ndarray) -> np.ndarray:
    """(n_a, n_s) the smallest slacks that meet (17b), (17d) (matched pairs) at ``u``: the
    optimal ones for that u, since (17a) grows with every priced slack. An interior-point answer
    meets its rows only to ~1e-9; with these the point meets all but (17c) exactly, and its (17a)
    value bounds the QP's optimum from above (up to (17c)'s ~1e-9)."""
    n_s = prob.n_s
    ctl = np.asarray(prob.controlled, dtype=bool)
    over = np.maximum(0.0, np.einsum("ija,ia->ij", prob.clf_b, u) - prob.clf_rhs)  # (n_a, n_s)
    delta = np.where(ctl[:, None], over, 0.0)
    rows = np.flatnonzero(ctl & (np.asarray(assign) >= 0))
    if rows.size and n_s > 1:
        js = np.asarray(assign)[rows]
        t = delta[rows, js]
        delta[rows] = np.maximum(delta[rows], prob.kappa * t[:, None])
        delta[rows, js] = t
    return np.minimum(delta, prob.delta_max)
