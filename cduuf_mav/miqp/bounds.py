"""Valid lower bounds on (17a) per assignment, for certifying an assignment optimal without B&B.

The MIQP (17) is "choose an assignment, then solve a convex QP". Its objective is a sum of one
non-negative block per UAV i (C pi alpha_i + |u_i|^2 + l sum_j m_ji delta_ij^2 + w s_i^2); the
only rows that couple UAVs are the CBF rows (17c) and the one-UAV-per-USV rows (17f). Dropping
(17c) and most of each block leaves, for UAV i matched to USV j, a lower bound ``L[i, j]`` on
any solution's block i with alpha[j, i] = 1, so that for every assignment A

    value(A) >= sum_i L[i, A(i)]                      (every term below is a relaxation)

and if one assignment A* has value(A*) <= min_{A != A*} sum_i L[i, A(i)] - tol, A* is optimal
for (17): no branch-and-bound is needed. ``second_best_bound`` computes that minimum with one
linear assignment per UAV (scipy's ``linear_sum_assignment``).

L[i, j] is the larger of two bounds (theta = 0, 1), each a sum of minima taken separately
(a sum of separate minima is at most the minimum of the sum):

- the matched row (17b) with t = delta_ij, 0 <= t <= T (T = delta_max / kappa from (17d) when
  there is another USV, and the matched-slack cap (17d')), cost c t^2 with
  c = w (priced matched slack, s_i >= t) + l m_ji, and with theta = 1 also l kappa^2 per other
  compatible USV m (delta_im >= kappa t by (17d)):  min |u|^2 + c t^2  s.t.  b.u - t <= rhs,
  u in the box (17g) — bounded from below by its Lagrangian dual function at one multiplier
  (weak duality: any mu >= 0 gives a valid bound);
- with theta = 0, each other compatible USV m's slack cost l max(0, min_box b_im.u - rhs_im)^2.

``refined_lower_bounds`` tightens L where the cheap one is weak (far from every USV, box active)
with the dual function of UAV i's whole QP at fixed-point multipliers. On top of the bounds:
``proves_optimal`` (the test above) and ``candidate_assignment`` (the bounds' own minimiser).
The strategy that uses them (certify, enumerate, branch and bound) is
cduuf_mav/miqp/strategy.py.

Pure numpy and scipy, no solver; units are those of (17a).
"""

from __future__ import annotations

import numpy as np

from cduuf_mav.miqp.lsap import linear_sum_assignment
from cduuf_mav.miqp.problem import TickProblem


def _halfspace_box_dual(b: np.ndarray, rho: np.ndarray, lb: np.ndarray, ub: np.ndarray, c: np.ndarray,
                        t_max: float) -> np.ndarray:
    """Lower bound of ``min |u|^2 + c t^2 s.t. b.u - t <= rho, lb <= u <= ub, 0 <= t <= t_max``
    (elementwise over the leading axes; b, lb, ub (..., 3)): the dual function at the multiplier
    of the box-free problem. Valid for every mu >= 0; tight when the box is not active."""
    bb = np.einsum("...a,...a->...", b, b)
    t_free = np.where(rho < 0, np.clip(-rho / (c * bb + 1.0), 0.0, t_max), 0.0)
    mu = np.where(bb > 0, 2.0 * np.maximum(-(rho + t_free), 0.0) / np.where(bb > 0, bb, 1.0), 0.0)
    u = np.clip(-0.5 * mu[..., None] * b, lb, ub)
    t = np.clip(np.where(c > 0, mu / (2.0 * np.where(c > 0, c, 1.0)), t_max), 0.0, t_max)
    return np.einsum("...a,...a->...", u, u + mu[..., None] * b) + c * t * t - mu * t - mu * rho


def assignment_lower_bounds(prob: TickProblem) -> np.ndarray:
    """(n_a, n_s): L[i, j] <= block i of (17a) at any feasible point with alpha[j, i] = 1
    (+inf where alpha[j, i] is fixed to 0: unavailable USV or a forbidden pair). Rows of
    uncontrolled UAVs are meaningless (they take no USV)."""
    n_a, n_s = prob.n_a, prob.n_s
    lb, ub = prob.u_bounds()
    lb3, ub3 = lb[:, None, :], ub[:, None, :]
    b, rhs = prob.clf_b, prob.clf_rhs  # (n_a, n_s, 3), (n_a, n_s)
    mt = np.asarray(prob.m, dtype=float).T  # (n_a, n_s) 1 = compatible (priced slack)
    t_max = min(prob.delta_max / prob.kappa if n_s > 1 else prob.delta_max, prob.matched_slack_cap, prob.delta_max)
    c = prob.w_match + prob.l_slack * mt
    # theta = 0: the other compatible USVs' rows, each minimised over the box on its own
    box_min = np.minimum(b * lb3, b * ub3).sum(axis=-1)
    other = prob.l_slack * mt * np.maximum(0.0, box_min - rhs) ** 2
    others = other.sum(axis=1, keepdims=True) - other
    # theta = 1: delta_im >= kappa t for every other compatible USV m (both thetas in one call)
    n_other = mt.sum(axis=1, keepdims=True) - mt if n_s > 1 else np.zeros_like(mt)
    both = _halfspace_box_dual(b, rhs, lb3, ub3, np.stack([c, c + prob.l_slack * prob.kappa**2 * n_other]), t_max)
    low = prob.c_assign * (1.0 - mt) + np.maximum(both[0] + others, both[1])
    fixed_zero = ~np.asarray(prob.available, dtype=bool)[None, :].repeat(n_a, axis=0)
    if prob.forbid is not None:
        fixed_zero |= np.asarray(prob.forbid, dtype=bool).T
    return np.where(fixed_zero, np.inf, low)


def second_best_bound(low: np.ndarray, assign: np.ndarray, controlled: np.ndarray, at_least: float | None = None) -> float:
    """min over assignments A != ``assign`` (controlled UAVs take one USV each, at most one UAV
    per USV) of sum_i low[i, A(i)]; +inf when ``assign`` is the only feasible assignment.

    With ``at_least``, a lower bound of that minimum is returned instead wherever it already
    reaches ``at_least`` (so the answer is >= at_least exactly when the minimum is): for each
    UAV r the assignments with A(r) != assign(r) are first bounded without the one-UAV-per-USV
    rows (row minima), and the linear assignment is solved only where that does not suffice."""
    rows = np.flatnonzero(np.asarray(controlled, dtype=bool))
    if rows.size == 0:
        return float("inf")
    cost = low[rows]
    if np.isnan(cost).any():  # no bound where a number is missing: nothing can be proven
        return float("-inf")
    own = assign[rows]
    quick = np.full(rows.size, -np.inf)
    if at_least is not None:
        row_min = cost.min(axis=1)
        other = cost.copy()
        other[np.arange(rows.size), own] = np.inf
        if np.all(np.isfinite(row_min)):
            quick = row_min.sum() - row_min + other.min(axis=1)  # inf where r has no other USV
    best = float("inf")
    for r in range(rows.size):
        if at_least is not None and quick[r] >= at_least:
            best = min(best, float(quick[r]))
            continue
        alt = cost.copy()
        alt[r, own[r]] = np.inf
        try:
            ri, ci = linear_sum_assignment(alt)
        except ValueError:  # no assignment avoids that pair
            continue
        best = min(best, float(alt[ri, ci].sum()))
    return best


def refined_lower_bounds(prob: TickProblem, iters: int = 4) -> np.ndarray:
    """(n_a, n_s) bounds as ``assignment_lower_bounds`` but tighter where the UAV's rows compete
    for one u (far from every USV, box active): the Lagrangian dual function of UAV i's QP with
    alpha[j, i] = 1 and (17c), (17d) dropped,

        q(mu) = min_box |u|^2 + (sum_m mu_m b_im).u + min_[0,T] (c t^2 - mu_j t)
                + sum_{m != j} min_[0,dmax] (l m_mi d^2 - mu_m d) - sum_m mu_m rhs_im,

    at multipliers from a few fixed-point steps (mu_m = 2 l m_mi delta_im at the current u;
    mu_j maximising the box-free dual given the others). Every mu >= 0 gives a valid bound, so
    the steps need not converge; the best of the iterates (and of the cheap bounds) is kept."""
    n_s = prob.n_s
    lb, ub = prob.u_bounds()
    b, rhs = prob.clf_b, prob.clf_rhs  # (n_a, n_s, 3), (n_a, n_s)
    mt = np.asarray(prob.m, dtype=float).T  # (n_a, m)
    l, dmax = prob.l_slack, prob.delta_max  # noqa: E741 - the paper's slack weight l, as in the docstring
    t_max = min(dmax / prob.kappa if n_s > 1 else dmax, prob.matched_slack_cap, dmax)
    eye = np.eye(n_s, dtype=bool)
    priced = (mt[:, None, :] > 0) & ~eye[None, :, :]  # (i, j, m): other compatible USVs
    c = prob.w_match + l * mt  # (i, j)
    bj = b  # (i, j, 3): matched row
    rj = rhs
    rm = rhs[:, None, :]
    bb = np.einsum("ija,ija->ij", bj, bj)
    inv_c = np.where(c > 0, 1.0 / np.where(c > 0, c, 1.0), np.inf)

    def dual(mu_o: np.ndarray, mu_j: np.ndarray) -> np.ndarray:
        v = np.einsum("ijm,ima->ija", mu_o, b) + mu_j[..., None] * bj
        u = np.clip(-0.5 * v, lb[:, None, :], ub[:, None, :])
        val = np.einsum("ija,ija->ij", u, u + v)
        t = np.clip(np.where(c > 0, mu_j * 0.5 * np.where(c > 0, inv_c, 0.0), t_max), 0.0, t_max)
        val += c * t * t - mu_j * t - mu_j * rj
        d = np.clip(mu_o / (2.0 * l), 0.0, dmax)
        val += np.sum(np.where(priced, l * d * d - mu_o * d, 0.0), axis=2)
        return val - np.einsum("ijm,im->ij", mu_o, rhs)

    best = assignment_lower_bounds(prob)
    finite = np.isfinite(best)
    u = np.clip(-0.5 * np.where(rj < 0, 2.0 * -rj / np.where(bb > 0, bb, 1.0), 0.0)[..., None] * bj,
                lb[:, None, :], ub[:, None, :])  # (i, j, 3): the matched row alone
    low = np.full_like(best, -np.inf)
    for _ in range(iters):
        d = np.maximum(0.0, np.einsum("ija,ima->ijm", u, b) - rm)  # (i, j, m)
        mu_o = np.where(priced, np.minimum(2.0 * l * d, 2.0 * l * dmax), 0.0)
        v_o = np.einsum("ijm,ima->ija", mu_o, b)
        bv = np.einsum("ija,ija->ij", bj, v_o)
        cands = [np.maximum(0.0, -(2.0 * rj + bv) / (bb + inv_c)),  # t below its cap
                 np.maximum(0.0, -(2.0 * (rj + t_max) + bv) / np.where(bb > 0, bb, np.inf))]  # t at its cap
        vals = [dual(mu_o, mj) for mj in cands]
        k = vals[1] > vals[0]
        mu_j = np.where(k, cands[1], cands[0])
        low = np.maximum(low, np.where(k, vals[1], vals[0]))
        u = np.clip(-0.5 * (v_o + mu_j[..., None] * bj), lb[:, None, :], ub[:, None, :])
    low = prob.c_assign * (1.0 - mt) + low
    return np.where(finite, np.maximum(best, low), np.inf)


def proves_optimal(prob: TickProblem, assign: np.ndarray, value: float, margin_rel: float) -> tuple[bool, float]:
    """Is ``assign``, whose QP has a feasible point of (17a) value ``value``, optimal for (17)?
    True when every other assignment's lower bound is >= value + margin_rel (1 + |value|): cheap
    bounds first, the refined ones only if those do not suffice. Returns (proved, the bound
    reached; -inf when nothing could be computed). Never raises on odd numbers (NaN, inf)."""
    need = value + margin_rel * (1.0 + abs(value))
    if not np.isfinite(need):
        return False, float("-inf")
    with np.errstate(all="ignore"):
        try:
            rest = second_best_bound(assignment_lower_bounds(prob), assign, prob.controlled, at_least=need)
            if not rest >= need:
                rest = second_best_bound(refined_lower_bounds(prob), assign, prob.controlled, at_least=need)
        except (ValueError, FloatingPointError):
            return False, float("-inf")
    return bool(rest >= need), float(rest)


def candidate_assignment(prob: TickProblem) -> np.ndarray | None:
    """The assignment minimising the refined lower bounds (one linear assignment): the natural
    candidate to prove optimal when there is no previous assignment, or the previous one no
    longer is. (n_a,) 0-based USV per UAV (-1 for uncontrolled UAVs); None if none is feasible."""
    rows = np.flatnonzero(np.asarray(prob.controlled, dtype=bool))
    out = -np.ones(prob.n_a, dtype=int)
    if rows.size == 0:
        return out
    with np.errstate(all="ignore"):
        low = refined_lower_bounds(prob)[rows]
    if np.isnan(low).any():
        return None
    try:
        ri, ci = linear_sum_assignment(low)
    except ValueError:
        return None
    if ri.size != rows.size or not np.all(np.isfinite(low[ri, ci])):
        return None
    out[rows[ri]] = ci
    return out
