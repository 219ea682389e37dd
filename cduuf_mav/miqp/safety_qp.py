"""Second fallback tier: a convex safety QP that keeps the UAVs apart when the MIQP (17) fails.

    min_u  sum_i |u_i - u_ref_i|^2
    s.t.   g[p] @ (u_i - u_k) <= cbf_rhs[p]     (17c, the rows of the tick's TickProblem,
                                                  per-UAV margins already in them)
           lb <= u <= ub                         (17g box |u_i|_inf <= xi_i, the surface
                                                  barrier's lower bound on u_z if present)
           u_i = 0                               for an uncontrolled UAV

No CLF rows, no binaries, no slacks. ``u_ref`` is the caller's brake command (ENU m/s^2).
If that QP is infeasible, each CBF row gets one slack s_p >= 0 (row divided by max(|g[p]|, 1),
so s_p is in m/s^2 along g for |g| >= 1) priced ``W_LIN s + W_QUAD s^2``: the command then violates the barrier
as little as the box allows. Solver: Clarabel (interior point, licence-free), tight
tolerances; the answer is clipped to the box. Pure: no I/O, no state.
"""

from __future__ import annotations

import clarabel
import numpy as np

from cduuf_mav.miqp.problem import TickProblem

W_LIN = 1e4  # price per m/s^2 of CBF-row violation (linear part)
W_QUAD = 1e4  # and its quadratic part
TOL = 1e-9  # Clarabel's gap / feasibility tolerances
G_FLOOR = 1.0  # rows are divided by max(|g|, G_FLOOR) (|g| = 2 |p-bar|, m/s)
ROW_TOL = 1e-7  # a returned hard-QP point must meet the normalised rows within this (m/s^2)

_OK = ("Solved", "AlmostSolved")
_INFEASIBLE = ("PrimalInfeasible", "AlmostPrimalInfeasible")


def _rows(prob: TickProblem, ctl_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The CBF rows as (A, b) over the controlled UAVs' u (3 per UAV), divided by max(|g|, 1);
    rows with g = 0 are kept only if unmeetable (b < 0), as 0 @ u <= b."""
    n_a = prob.n_a
    if not prob.n_pairs:
        return np.zeros((0, 3 * len(ctl_idx))), np.zeros(0)
    col = np.full(n_a, -1)
    col[ctl_idx] = np.arange(len(ctl_idx))
    g = np.asarray(prob.cbf_g, dtype=float)
    rhs = np.asarray(prob.cbf_rhs, dtype=float)
    norm = np.linalg.norm(g, axis=1)
    keep = (norm > 1e-12) | (rhs < 0)
    norm = np.maximum(norm, G_FLOOR)
    a = np.zeros((int(keep.sum()), 3 * len(ctl_idx)))
    b = np.zeros(a.shape[0])
    for r, p in enumerate(np.flatnonzero(keep)):
        i, k = prob.cbf_pairs[p]
        s = norm[p]
        if col[i] >= 0:
            a[r, 3 * col[i]:3 * col[i] + 3] += g[p] / s
        if col[k] >= 0:
            a[r, 3 * col[k]:3 * col[k] + 3] -= g[p] / s
        b[r] = rhs[p] / s
    return a, b


def _solve(p_diag: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray):
    """min 1/2 x^T diag(p_diag) x + q^T x  s.t.  a x <= b, via Clarabel; (status, x)."""
    n = len(q)
    settings = clarabel.DefaultSettings()
    import scipy.sparse as sp  # here, not at import: 0.25 s of start-up for a rare path

    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = TOL
    settings.tol_infeas_abs = settings.tol_infeas_rel = 1e-10
    settings.max_iter = 200
    p_mat = sp.csc_matrix(sp.diags(p_diag, format="csc"))
    a_mat = sp.csc_matrix(a) if a.size else sp.csc_matrix((0, n))
    cones = [clarabel.NonnegativeConeT(a.shape[0])] if a.shape[0] else []
    sol = clarabel.DefaultSolver(p_mat, q, a_mat, b, cones, settings).solve()
    return str(sol.status), np.asarray(sol.x, dtype=float)


def safety_command(prob: TickProblem, u_ref: np.ndarray) -> np.ndarray | None:
    """(n_a, 3) ENU m/s^2: the command nearest ``u_ref`` that meets the CBF rows (17c) and the
    box (17g) of ``prob`` (surface bound included, u = 0 for uncontrolled UAVs); if no such
    command exists, the one violating the rows least (see module docstring). None only on a
    solver error."""
    try:
        lb, ub = prob.u_bounds()
        ref = np.nan_to_num(np.asarray(u_ref, dtype=float).reshape(prob.n_a, 3))
        ref = np.clip(ref, lb, ub)
        ctl_idx = np.flatnonzero(np.asarray(prob.controlled, dtype=bool))
        if ctl_idx.size == 0:
            return np.zeros((prob.n_a, 3))  # nobody to command
        a_cbf, b_cbf = _rows(prob, ctl_idx)
        if not (np.all(np.isfinite(a_cbf)) and np.all(np.isfinite(b_cbf))):
            return None
        x_ref = ref[ctl_idx].reshape(-1)
        if a_cbf.shape[0] == 0 or np.all(a_cbf @ x_ref <= b_cbf):
            return ref  # the (clipped) reference already meets every row
        n = len(x_ref)
        lo, hi = lb[ctl_idx].reshape(-1), ub[ctl_idx].reshape(-1)
        # each row's reach over the box: outside [lo_r - 1, hi_r + 1] the right side changes
        # nothing (a row above never binds; one below is violated at every u and, floored, still
        # drives its UAVs to the box vertex that violates it least) but ruins the scaling
        reach_lo = np.minimum(a_cbf * lo, a_cbf * hi).sum(axis=1)
        reach_hi = np.maximum(a_cbf * lo, a_cbf * hi).sum(axis=1)
        unmeetable = bool(np.any(b_cbf < reach_lo))  # a row alone is infeasible: skip the hard QP
        b_cbf = np.clip(b_cbf, reach_lo - 1.0, reach_hi + 1.0)
        eye = np.eye(n)
        # hard QP: P = 2 I, q = -2 u_ref; rows: A u <= b, u <= hi, -u <= -lo
        a = np.vstack([a_cbf, eye, -eye])
        b = np.concatenate([b_cbf, hi, -lo])
        status, x = ("PrimalInfeasible", x_ref) if unmeetable else _solve(np.full(n, 2.0), -2.0 * x_ref, a, b)
        u = None
        if status in _OK and np.all(np.isfinite(x)) and np.all(a_cbf @ x - b_cbf <= ROW_TOL):
            u = x
        elif status in _OK or status in _INFEASIBLE:
            # relaxed QP over [u, s]: A u - s <= b, -s <= 0, box on u; s priced W_LIN s + W_QUAD s^2
            m = a_cbf.shape[0]
            z_nm, eye_m = np.zeros((n, m)), np.eye(m)
            a2 = np.block([[a_cbf, -eye_m], [np.zeros((m, n)), -eye_m], [eye, z_nm], [-eye, z_nm]])
            b2 = np.concatenate([b_cbf, np.zeros(m), hi, -lo])
            p2 = np.concatenate([np.full(n, 2.0), np.full(m, 2.0 * W_QUAD)])
            q2 = np.concatenate([-2.0 * x_ref, np.full(m, W_LIN)])
            status, x2 = _solve(p2, q2, a2, b2)
            if status in _OK and np.all(np.isfinite(x2)):
                u = x2[:n]
        if u is None:
            return None
        out = np.zeros((prob.n_a, 3))
        out[ctl_idx] = u.reshape(-1, 3)
        return np.clip(out, lb, ub)
    except Exception:  # noqa: BLE001 - a fallback must never raise
        return None


def cbf_violation(prob: TickProblem, u: np.ndarray) -> float:
    """Largest violation (>= 0) of the CBF rows (17c) at ``u``, in the rows' own units."""
    if not prob.n_pairs:
        return 0.0
    i, k = prob.cbf_pairs[:, 0], prob.cbf_pairs[:, 1]
    lhs = np.einsum("pa,pa->p", prob.cbf_g, u[i] - u[k])
    return float(max(0.0, np.max(lhs - prob.cbf_rhs)))
