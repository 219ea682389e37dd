"""The convex QP of one assignment, solved exactly by the Goldfarb-Idnani dual active-set method
(``quadprog``) on a reduced but equivalent form; no solver model to update, the rows' layout is
built once per assignment and compatibility pattern and only their numbers are filled per tick.

With alpha fixed to an assignment A (A[i] = USV of UAV i, -1 for an uncontrolled UAV), (17)
is a QP in u, delta (and s). It is reduced without changing its optimum in u or its value:

- the matched slack d_i = delta[i, A(i)] stays a variable; with the priced matched slack
  (17d'') s_i = d_i at the optimum, so s_i is replaced by the cost w d_i^2 (s_i <= delta_max
  becomes d_i <= delta_max);
- a slack of a compatible unmatched pair (M[j, i] = 1) stays a variable (cost l delta^2), with
  its (17b) row, its (17d) row delta_ij >= kappa d_i and 0 <= delta_ij <= delta_max;
- a slack of an incompatible unmatched pair (M = 0) costs nothing and is eliminated: its rows
  only ask that some delta_ij in [max(0, b @ u - rhs, kappa d_i), delta_max] exists, i.e.
  kappa d_i <= delta_max (a bound on d_i) and b_ij @ u_i <= rhs_ij + delta_max. That last row
  is left out of the solve and checked at its answer: if the answer meets it, it is the
  optimum of the full QP too (the optimum of a relaxation that is feasible); if not (never seen:
  delta_max = 1e4 is far above any b @ u here), None is returned. The reported slack is the
  least feasible value, max(0, b @ u - rhs, kappa d_i);
- an uncontrolled UAV has u = 0 and no rows of its own (its (17b) rows are off, its slacks 0);
  it stays in the (17c) rows as the constant u_k = 0.

The Hessian is then diagonal and positive (2 for u, 2 (l M + w) for d, 2 l for the other
slacks), as the method needs; where it is not (w = 0 and an incompatible matched pair: d would
have no cost) ``build`` returns None and the caller uses another QP solver. The dual method ends
on an exact KKT point of its active set: no tolerances, no warm start, so the answer is a
function of the tick's numbers only. The (17a) value is the method's own 1/2 x'Gx plus the
constant C sum(Pi alpha). Units as in :mod:`cduuf_mav.miqp.problem`.
"""

from __future__ import annotations

import time

import numpy as np

from cduuf_mav.miqp.problem import Solution, TickProblem, assignment_to_alpha

try:  # pragma: no cover - depends on the installation (a dependency; without it the backends' own QPs answer)
    import quadprog
except Exception:  # noqa: BLE001
    quadprog = None


def layout_key(prob: TickProblem, assign: np.ndarray) -> tuple:
    """What the reduced QP's layout depends on (the numbers aside)."""
    return (tuple(int(j) for j in assign), np.asarray(prob.m, dtype=np.int8).tobytes(), prob.n_pairs,
            prob.cbf_pairs[: prob.n_pairs].tobytes(), prob.kappa, prob.delta_max, prob.matched_slack_cap,
            prob.l_slack, prob.w_match, prob.c_assign, prob.has_corridor)


class AssignmentQP:
    """The reduced QP of one assignment for one layout (see the module docstring): a template
    of the constraint matrix with its constants, and where each tick's numbers go. Use
    :func:`build`, then :meth:`solve` on every tick with the same :func:`layout_key`."""

    def __init__(self, prob: TickProblem, assign: np.ndarray) -> None:
        n_a, n_s = prob.n_a, prob.n_s
        self.assign = np.asarray(assign, dtype=int).copy()
        ctl = np.flatnonzero(self.assign >= 0)
        n_c = ctl.size
        m = np.asarray(prob.m).T.astype(bool)  # (n_a, n_s)
        dmax, kap = prob.delta_max, prob.kappa
        js = self.assign[ctl]
        cost_d = prob.l_slack * m[ctl, js] + prob.w_match
        other = m[ctl].copy()  # compatible unmatched pairs keep a slack variable
        other[np.arange(n_c), js] = False
        inc = ~m[ctl]  # incompatible unmatched pairs: eliminated
        inc[np.arange(n_c), js] = False
        oi, oj = np.nonzero(other)
        n_o, n_u = oi.size, 3 * n_c
        n_x = n_u + n_c + n_o
        iu = 3 * np.arange(n_c)
        i_d = n_u + np.arange(n_c)
        i_o = n_u + n_c + np.arange(n_o)
        self.ok = bool(np.all(cost_d > 0))
        self.ctl, self.js, self.oi, self.oj, self.inc = ctl, js, oi, oj, inc
        self.n_x, self.n_u, self.i_d, self.i_o = n_x, n_u, i_d, i_o
        self.g_diag = np.concatenate([np.full(n_u, 2.0), 2.0 * cost_d, np.full(n_o, 2.0 * prob.l_slack)])
        self.rinv = np.diag(1.0 / np.sqrt(self.g_diag)) if self.ok else None
        # rows (constraint k is column k of C: C[:, k] @ x >= b[k]), in this order:
        # matched (17b) [n_c], d >= 0 [n_c], -d >= -d_hi [n_c], other (17b) [n_o], other (17d) [n_o],
        # delta_o >= 0 [n_o], -delta_o >= -dmax [n_o], u >= lb [n_u], -u >= -ub [n_u], (17c) [n_p],
        # matched (17i) [n_c] (with the corridor: the row of the matched pair alone)
        n_p = prob.n_pairs
        n_cor = n_c if prob.has_corridor else 0
        n_k = 3 * n_c + 4 * n_o + 2 * n_u + n_p + n_cor
        c0 = np.zeros((n_x, n_k))
        ar = np.arange(n_c)
        c0[i_d, ar] = 1.0
        c0[i_d, n_c + ar] = 1.0
        c0[i_d, 2 * n_c + ar] = -1.0
        k0 = 3 * n_c
        ko = np.arange(n_o)
        c0[i_o, k0 + ko] = 1.0
        c0[i_o, k0 + n_o + ko] = 1.0
        c0[i_d[oi], k0 + n_o + ko] = -kap
        c0[i_o, k0 + 2 * n_o + ko] = 1.0
        c0[i_o, k0 + 3 * n_o + ko] = -1.0
        ku = k0 + 4 * n_o
        c0[np.arange(n_u), ku + np.arange(n_u)] = 1.0
        c0[np.arange(n_u), ku + n_u + np.arange(n_u)] = -1.0
        self.c0 = c0
        # where the tick's numbers go (flat indices into C), and which numbers
        ax = np.arange(3)
        self.idx_bm = ((iu[:, None] + ax) * n_k + ar[:, None]).ravel()  # -b[i, j*] (n_c, 3)
        self.idx_bo = ((iu[oi][:, None] + ax) * n_k + (k0 + ko)[:, None]).ravel()  # -b[i, j] (n_o, 3)
        col = -np.ones(n_a, dtype=int)
        col[ctl] = iu
        pairs = prob.cbf_pairs[:n_p]
        self.k_cbf = ku + 2 * n_u
        kp = self.k_cbf + np.arange(n_p)
        ci, ck = col[pairs[:, 0]], col[pairs[:, 1]]
        self.cbf_i = np.flatnonzero(ci >= 0)  # pairs whose first UAV is controlled: -g on its u
        self.cbf_k = np.flatnonzero(ck >= 0)  # second UAV controlled: +g on its u
        self.idx_gi = ((ci[self.cbf_i][:, None] + ax) * n_k + kp[self.cbf_i][:, None]).ravel()
        self.idx_gk = ((ck[self.cbf_k][:, None] + ax) * n_k + kp[self.cbf_k][:, None]).ravel()
        self.cbf_none = np.flatnonzero((ci < 0) & (ck < 0))  # rows with no variable: checked, not solved
        self.k_cor = self.k_cbf + n_p
        self.idx_cor = ((iu[:, None] + ax) * n_k + (self.k_cor + ar)[:, None]).ravel() if n_cor else None
        self.d_hi = np.full(n_c, min(prob.matched_slack_cap, dmax, dmax / kap if n_s > 1 else dmax))
        self.n_k = n_k
        self.const = float(prob.c_assign * np.sum(prob.pi * assignment_to_alpha(self.assign, n_s)))
        self.alpha = assignment_to_alpha(self.assign, n_s)

    def solve(self, prob: TickProblem) -> Solution | None:
        """This tick's QP (``prob`` has this layout). None: not solvable by this method here
        (see the module docstring); otherwise ``optimal`` or ``infeasible``."""
        if not self.ok or quadprog is None:
            return None
        t0 = time.perf_counter()
        ctl, js, oi, oj = self.ctl, self.js, self.oi, self.oj
        n_c, n_o, n_p = ctl.size, oi.size, prob.n_pairs
        b, rhs = prob.clf_b[ctl], prob.clf_rhs[ctl]
        lb, ub = prob.u_bounds()
        lbc, ubc = lb[ctl], ub[ctl]
        c = self.c0.copy()
        flat = c.reshape(-1)
        ar = np.arange(n_c)
        flat[self.idx_bm] = -b[ar, js].ravel()
        if n_o:
            flat[self.idx_bo] = -b[oi, oj].ravel()
        bvec = np.empty(self.n_k)
        bvec[:n_c] = -rhs[ar, js]
        bvec[n_c:2 * n_c] = 0.0
        bvec[2 * n_c:3 * n_c] = -self.d_hi
        k0 = 3 * n_c
        bvec[k0:k0 + n_o] = -rhs[oi, oj]
        bvec[k0 + n_o:k0 + 3 * n_o] = 0.0
        bvec[k0 + 3 * n_o:k0 + 4 * n_o] = -prob.delta_max
        ku = k0 + 4 * n_o
        n_u = self.n_u
        bvec[ku:ku + n_u] = lbc.ravel()
        bvec[ku + n_u:ku + 2 * n_u] = -ubc.ravel()
        if n_p:
            g, crhs = prob.cbf_g[:n_p], prob.cbf_rhs[:n_p]
            if self.cbf_none.size and np.any(crhs[self.cbf_none] < 0):
                return Solution(status="infeasible", message="dual QP: a (17c) row of two uncontrolled UAVs breaks",
                                solver_time_s=time.perf_counter() - t0, extra={"qp": "dual"})
            flat[self.idx_gi] = -g[self.cbf_i].ravel()
            flat[self.idx_gk] = g[self.cbf_k].ravel()
            bvec[self.k_cbf:self.k_cbf + n_p] = -crhs
        if self.idx_cor is not None:
            assert prob.corridor_g is not None and prob.corridor_rhs is not None
            flat[self.idx_cor] = -np.asarray(prob.corridor_g)[ctl, js].ravel()
            bvec[self.k_cor:] = -np.asarray(prob.corridor_rhs)[ctl, js]
        if not (np.isfinite(flat).all() and np.isfinite(bvec).all()):
            return None
        ts = time.perf_counter()
        try:
            x, half_xgx = quadprog.solve_qp(self.rinv, np.zeros(self.n_x), c, bvec, 0, True)[:2]
        except ValueError as exc:  # "constraints are inconsistent, no solution"
            if "inconsistent" in str(exc):
                return Solution(status="infeasible", message=f"dual QP: {exc}", solver_time_s=time.perf_counter() - ts,
                                extra={"qp": "dual", "setup_s": ts - t0})
            return None
        solve_s = time.perf_counter() - ts
        n_a, n_s = prob.n_a, prob.n_s
        u = np.zeros((n_a, 3))
        uc = np.clip(x[:n_u].reshape(n_c, 3), lbc, ubc)  # the box exactly (met to ~1e-16)
        u[ctl] = uc
        d = np.maximum(x[self.i_d], 0.0)
        reach = np.einsum("cja,ca->cj", b, uc) - rhs  # b @ u - rhs per pair
        if self.inc.any() and np.any(reach[self.inc] > prob.delta_max):
            return None  # a left-out row binds (see the module docstring)
        full = np.where(self.inc, np.maximum(np.maximum(reach, 0.0), prob.kappa * d[:, None]), 0.0)
        full[oi, oj] = np.clip(x[self.i_o], 0.0, prob.delta_max)
        full[ar, js] = d
        delta = np.zeros((n_a, n_s))
        delta[ctl] = np.minimum(full, prob.delta_max)
        return Solution(status="optimal", u=u, delta=delta, alpha=self.alpha.copy(), objective=float(half_xgx) + self.const,
                        solver_time_s=solve_s, extra={"qp": "dual", "setup_s": ts - t0})


def build(prob: TickProblem, assign: np.ndarray) -> AssignmentQP | None:
    """The reduced QP layout of ``assign`` on ``prob``'s layout, or None where the method does
    not apply (quadprog missing, or a matched slack without cost)."""
    if quadprog is None:
        return None
    qp = AssignmentQP(prob, assign)
    return qp if qp.ok else None


def solve_assignment_qp(prob: TickProblem, assign: np.ndarray) -> Solution | None:
    """One-off: :func:`build` then :meth:`AssignmentQP.solve` (None where it does not apply)."""
    qp = build(prob, assign)
    return qp.solve(prob) if qp is not None else None


class DualQPs:
    """Reduced QP layouts kept by :func:`layout_key` (the ``kept`` most recently used; an
    assignment the method does not apply to is remembered as such). ``solve(prob, assign)``:
    a Solution, or None where the caller's own QP solver must answer."""

    @classmethod
    def for_config(cls, config: object) -> DualQPs | None:
        """The cache a backend uses with ``assignment_qp = "dual"`` (the default), None with
        ``"backend"`` (the backend's own QP answers every assignment)."""
        return cls() if getattr(config, "assignment_qp", "dual") == "dual" else None

    def __init__(self, kept: int = 8) -> None:
        self.kept = int(kept)
        self._layouts: dict[tuple, AssignmentQP | None] = {}
        self.builds = 0

    def solve(self, prob: TickProblem, assign: np.ndarray) -> Solution | None:
        if quadprog is None:
            return None
        key = layout_key(prob, assign)
        if key in self._layouts:
            qp = self._layouts.pop(key)
        else:
            qp = build(prob, assign)
            self.builds += 1
            if len(self._layouts) >= self.kept:
                self._layouts.pop(next(iter(self._layouts)))
        self._layouts[key] = qp  # most recently used last
        return qp.solve(prob) if qp is not None else None
