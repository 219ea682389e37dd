"""The convex QP of (17) for one fixed assignment, on Clarabel (licence-free interior point).

With alpha fixed to an assignment A the MIQP (17) is a convex QP: of the big-M families only the
matched pairs' rows remain ((17d) delta_ij - delta_im / kappa <= 0, (17d') delta_ij <= cap,
(17d'') delta_ij <= s_i for j = A(i)); the others read "<= delta_max", implied by the bounds.
Variables are the controlled UAVs' u (entries with lb = ub are substituted), their slacks
delta and, with the priced matched slack, s; an uncontrolled UAV has u = 0 and delta = 0
(its rows are off: -delta <= 0 at no cost). The reported objective is (17a) evaluated at the
answer (``TickProblem.objective``), so it is comparable with any backend's.

Used by the SCIP backend for its certified shortcut and its switch checks (SCIP itself needs
seconds to prove these QPs optimal on 5 x 6). Pure: no I/O, no state.
"""

from __future__ import annotations

import time

import clarabel
import numpy as np
import scipy.sparse as sp

from cduuf_mav.miqp.problem import Solution, TickProblem, assignment_to_alpha

TOL = 1e-10  # Clarabel's gap and feasibility tolerances
_OK = ("Solved", "AlmostSolved")
_INFEASIBLE = ("PrimalInfeasible", "AlmostPrimalInfeasible")


def solve_fixed_qp(prob: TickProblem, assign: np.ndarray) -> Solution:
    """(17) with alpha fixed to ``assign`` ((n_a,) 0-based USV per UAV, -1 = none); the caller
    checks that ``assign`` is feasible for (17e)/(17f). Status optimal / infeasible / error."""
    t0 = time.perf_counter()
    try:
        return _solve(prob, np.asarray(assign, dtype=int), t0)
    except Exception as exc:  # noqa: BLE001 - a solver problem is an answer, not a crash
        return Solution(status="error", message=f"fixed QP (clarabel): {type(exc).__name__}: {exc}",
                        solver_time_s=time.perf_counter() - t0)


def _solve(prob: TickProblem, assign: np.ndarray, t0: float) -> Solution:
    n_a, n_s = prob.n_a, prob.n_s
    ctl = np.asarray(prob.controlled, dtype=bool)
    lb, ub = prob.u_bounds()
    free_u = (ub - lb > 1e-12) & ctl[:, None]  # (n_a, 3)
    u_fixed = np.where(free_u, 0.0, np.where(ctl[:, None], lb, 0.0))  # substituted entries
    iu = -np.ones((n_a, 3), dtype=int)
    iu[free_u] = np.arange(int(free_u.sum()))
    nu = int(free_u.sum())
    ctl_rows = np.flatnonzero(ctl)
    idl = -np.ones((n_a, n_s), dtype=int)
    idl[ctl_rows] = nu + np.arange(ctl_rows.size * n_s).reshape(ctl_rows.size, n_s)
    nd = ctl_rows.size * n_s
    soft = prob.has_soft_cap
    isv = -np.ones(n_a, dtype=int)
    if soft:
        isv[ctl_rows] = nu + nd + np.arange(ctl_rows.size)
    n = nu + nd + (ctl_rows.size if soft else 0)
    mt = np.asarray(prob.m, dtype=float).T
    p_diag = np.zeros(n)
    p_diag[:nu] = 2.0
    p_diag[idl[ctl_rows].ravel()] = 2.0 * prob.l_slack * mt[ctl_rows].ravel()
    if soft:
        p_diag[isv[ctl_rows]] = 2.0 * prob.w_match
    nc = ctl_rows.size
    blocks_r: list[np.ndarray] = []
    blocks_c: list[np.ndarray] = []
    blocks_v: list[np.ndarray] = []
    rhs_parts: list[np.ndarray] = []
    r0 = 0
    # (17b): b_ij . u_i - delta_ij <= rhs_ij - b_ij . u_fixed_i, one row per controlled (i, j)
    r: np.ndarray = r0 + np.arange(nc * n_s).reshape(nc, n_s)
    bb = prob.clf_b[ctl_rows]  # (nc, n_s, 3)
    cu = np.broadcast_to(iu[ctl_rows][:, None, :], bb.shape)
    blocks_r += [np.broadcast_to(r[..., None], bb.shape).ravel(), r.ravel()]
    blocks_c += [cu.ravel(), idl[ctl_rows].ravel()]
    blocks_v += [bb.ravel(), -np.ones(nc * n_s)]
    rhs_parts.append((prob.clf_rhs[ctl_rows] - np.einsum("ija,ia->ij", bb, u_fixed[ctl_rows])).ravel())
    r0 += nc * n_s
    if prob.n_pairs:  # (17c)
        i, k = prob.cbf_pairs[: prob.n_pairs, 0], prob.cbf_pairs[: prob.n_pairs, 1]
        g = prob.cbf_g[: prob.n_pairs]
        r = r0 + np.arange(prob.n_pairs)
        blocks_r += [np.repeat(r, 3), np.repeat(r, 3)]
        blocks_c += [iu[i].ravel(), iu[k].ravel()]
        blocks_v += [g.ravel(), -g.ravel()]
        rhs_parts.append(prob.cbf_rhs[: prob.n_pairs] - np.einsum("pa,pa->p", g, u_fixed[i] - u_fixed[k]))
        r0 += prob.n_pairs
    js = assign[ctl_rows]
    if n_s > 1:  # matched (17d): delta_ij - delta_im / kappa <= 0, m != j
        others = np.array([[m for m in range(n_s) if m != j] for j in js], dtype=int).reshape(nc, n_s - 1)
        r = r0 + np.arange(nc * (n_s - 1)).reshape(nc, n_s - 1)
        blocks_r += [r.ravel(), r.ravel()]
        blocks_c += [np.repeat(idl[ctl_rows, js], n_s - 1), idl[ctl_rows[:, None], others].ravel()]
        blocks_v += [np.ones(r.size), np.full(r.size, -1.0 / prob.kappa)]
        rhs_parts.append(np.zeros(r.size))
        r0 += r.size
    if prob.has_cap:  # (17d')
        r = r0 + np.arange(nc)
        blocks_r.append(r)
        blocks_c.append(idl[ctl_rows, js])
        blocks_v.append(np.ones(nc))
        rhs_parts.append(np.full(nc, float(prob.matched_slack_cap)))
        r0 += nc
    if soft:  # (17d'')
        r = r0 + np.arange(nc)
        blocks_r += [r, r]
        blocks_c += [idl[ctl_rows, js], isv[ctl_rows]]
        blocks_v += [np.ones(nc), -np.ones(nc)]
        rhs_parts.append(np.zeros(nc))
        r0 += nc
    rr, cc, vv = (np.concatenate(x) for x in (blocks_r, blocks_c, blocks_v))
    keep = (cc >= 0) & (vv != 0.0)
    rhs = np.concatenate(rhs_parts) if rhs_parts else np.zeros(0)
    lo = np.concatenate([lb[free_u], np.zeros(n - nu)])
    hi = np.concatenate([ub[free_u], np.full(n - nu, prob.delta_max)])
    a_lin = sp.csc_matrix((vv[keep], (rr[keep], cc[keep])), shape=(r0, n))
    eye = sp.identity(n, format="csc")
    a_mat = sp.vstack([a_lin, eye, -eye], format="csc")
    b_vec = np.concatenate([rhs, hi, -lo])
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = TOL
    settings.tol_infeas_abs = settings.tol_infeas_rel = 1e-12
    settings.max_iter = 200
    res = clarabel.DefaultSolver(sp.diags(p_diag, format="csc"), np.zeros(n), a_mat, b_vec,
                                 [clarabel.NonnegativeConeT(a_mat.shape[0])], settings).solve()
    status = str(res.status)
    elapsed = time.perf_counter() - t0
    if status in _INFEASIBLE:
        return Solution(status="infeasible", message=f"fixed QP (clarabel): {status}", solver_time_s=elapsed)
    if status not in _OK:
        return Solution(status="error", message=f"fixed QP (clarabel): {status}", solver_time_s=elapsed)
    x = np.clip(np.asarray(res.x, dtype=float), lo, hi)
    u = u_fixed.copy()
    u[free_u] = x[:nu]
    delta = polish_slacks(prob, u, assign)
    alpha = assignment_to_alpha(assign, n_s)
    return Solution(status="optimal", u=u, delta=delta, alpha=alpha, objective=prob.objective(u, delta, alpha),
                    solver_time_s=elapsed, extra={"path": "fixed", "clarabel_status": status})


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
