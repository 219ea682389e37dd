"""(17) for a fixed assignment, split into independent blocks: the interaction graph of the CBF
rows, and the exact QP of one connected component of it (dual active-set method, quadprog).

Structure. With alpha fixed, (17a) is a sum of one block per UAV i (C pi alpha_i + |u_i|^2 +
l sum_j m_ji delta_ij^2 + w s_i^2) and every row but (17c) involves UAV i's variables alone.
A CBF row g . u_i - g . u_k <= rhs couples UAVs i and k only if it can bind inside the box
(17g): its left side is at most

    reach = sum_a max(g_a lb_ia, g_a ub_ia) + sum_a max(-g_a lb_ka, -g_a ub_ka)

over every admissible u, so a row with reach <= rhs is met by every point of the box and is
dropped without changing the feasible set (the proof: it is implied by the bounds). That is the
algebraic form of "the pair cannot come within reach of each other in one tick". The remaining
rows between two controlled UAVs are the edges of the interaction graph; a row with one
uncontrolled UAV (u = 0) is a row on the other UAV alone. For a fixed assignment the QP of (17)
is then the sum of the QPs of the graph's connected components, each solved on its own.

The QP of a component S with USV A(i) for each member (the reduced form of
cduuf_mav/miqp/dual_qp.py, stated per member; every elimination keeps the optimum and value):

- u_i (3), the matched slack d_i = delta_i,A(i) with cost l m + w (the priced s_i equals d_i at
  the optimum), 0 <= d_i <= T = min(delta_max / kappa (n_s > 1), cap, delta_max), and its
  (17b) row b . u_i - d_i <= rhs. Where d_i has no cost (w = 0 and an incompatible match,
  literal profile only) it is eliminated as d_i = max(0, b . u_i - rhs): the rows become
  b . u_i <= rhs + T and, for every other compatible USV m, delta_im >= kappa (b . u_i - rhs);
- each other compatible USV m: delta_im (cost l) with delta_im >= b_m . u_i - rhs_m and
  delta_im >= kappa d_i ((17d)); delta_im <= delta_max only where the box can push its least
  value above delta_max (otherwise implied);
- each incompatible unmatched USV m (zero cost): eliminated, leaving b_m . u_i <= rhs_m +
  delta_max where the box can break it (kappa d_i <= delta_max is in T);
- the box and surface bound of u_i, and the component's CBF rows.

The Hessian is diagonal and positive, so the dual method applies with no tolerances. Slacks
are reported at their least feasible values, so every row of (17) holds at the answer. Pure
numpy + quadprog; units as in cduuf_mav/miqp/problem.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import quadprog

from cduuf_mav.miqp.problem import TickProblem


@dataclass(frozen=True)
class Graph:
    """The interaction graph of one tick: ``comp`` ((n_a,) component id of each controlled
    UAV, -1 for an uncontrolled one), ``members`` (UAV indices per component), ``rows`` (the
    CBF rows kept per component, indices into ``prob.cbf_pairs``), ``pruned`` (rows dropped as
    implied by the box), ``infeasible`` (a kept row between two uncontrolled UAVs is broken:
    no assignment is feasible)."""

    comp: np.ndarray
    members: tuple[tuple[int, ...], ...]
    rows: tuple[np.ndarray, ...]
    pruned: int
    infeasible: bool

    @property
    def coupled(self) -> int:
        """Number of components with more than one UAV."""
        return sum(1 for m in self.members if len(m) > 1)


def interaction_graph(prob: TickProblem) -> Graph:
    """The components of the UAVs coupled by CBF rows that can bind (see the module docstring)."""
    n_a, n_p = prob.n_a, prob.n_pairs
    ctl = np.asarray(prob.controlled, dtype=bool)
    parent = list(range(n_a))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    kept = np.zeros(0, dtype=int)
    infeasible = False
    pruned = 0
    pi = pk = np.zeros(0, dtype=int)
    if n_p:
        pairs = np.asarray(prob.cbf_pairs[:n_p], dtype=int)
        g, rhs = np.asarray(prob.cbf_g[:n_p], dtype=float), np.asarray(prob.cbf_rhs[:n_p], dtype=float)
        lb, ub = prob.u_bounds()
        pi, pk = pairs[:, 0], pairs[:, 1]
        reach = (np.maximum(g * lb[pi], g * ub[pi]).sum(axis=1) + np.maximum(-g * lb[pk], -g * ub[pk]).sum(axis=1))
        bind = ~(reach <= rhs)  # NaN keeps the row
        pruned = int(n_p - bind.sum())
        kept = np.flatnonzero(bind)
        none = kept[~ctl[pi[kept]] & ~ctl[pk[kept]]]
        infeasible = bool(np.any(~(rhs[none] >= 0)))  # u = 0 on both sides: 0 <= rhs or nothing works
        for r in kept[ctl[pi[kept]] & ctl[pk[kept]]].tolist():
            a, b = find(int(pi[r])), find(int(pk[r]))
            if a != b:
                parent[a] = b
    comp = -np.ones(n_a, dtype=int)
    roots: dict[int, int] = {}
    members: list[list[int]] = []
    for i in np.flatnonzero(ctl).tolist():
        r = find(i)
        if r not in roots:
            roots[r] = len(members)
            members.append([])
        comp[i] = roots[r]
        members[roots[r]].append(i)
    rows: list[list[int]] = [[] for _ in members]
    for r in kept.tolist():
        i, k = int(pi[r]), int(pk[r])
        c = comp[i] if comp[i] >= 0 else comp[k]
        if c >= 0:
            rows[c].append(r)
    return Graph(comp=comp, members=tuple(tuple(m) for m in members),
                 rows=tuple(np.asarray(r, dtype=int) for r in rows), pruned=pruned, infeasible=infeasible)


@dataclass(frozen=True)
class BlockAnswer:
    """The QP of one component: ``value`` ((17a) of its members, plus the linear term if one
    was given; inf when infeasible), ``u`` ((k, 3)) and ``delta`` ((k, n_s)) per member in
    ``members`` order (None when infeasible), ``mu`` the multipliers (>= 0) of the CBF rows
    passed, in their order."""

    value: float
    u: np.ndarray | None
    delta: np.ndarray | None
    mu: np.ndarray | None = None


INFEASIBLE = BlockAnswer(float("inf"), None, None)


def cbf_linear_terms(prob: TickProblem, cbf: np.ndarray, mu: np.ndarray) -> dict[int, np.ndarray]:
    """UAV -> (3,) sum of mu_r times row r's coefficients on that UAV's u (rows ``cbf``,
    g . u_i - g . u_k <= rhs): the linear terms of the Lagrangian that moves those rows into the
    objective."""
    out: dict[int, np.ndarray] = {}
    for r, m in zip(cbf.tolist(), mu.tolist()):
        if m <= 0:
            continue
        g = prob.cbf_g[r]
        i, k = int(prob.cbf_pairs[r, 0]), int(prob.cbf_pairs[r, 1])
        out[i] = out.get(i, np.zeros(3)) + m * g
        out[k] = out.get(k, np.zeros(3)) - m * g
    return out


def solve_block(prob: TickProblem, members: tuple[int, ...], usvs: tuple[int, ...], cbf: np.ndarray,
                linear: np.ndarray | None = None) -> BlockAnswer:
    """The exact QP of component ``members`` (UAV indices, all controlled) matched to ``usvs``
    (0-based USV per member) with the CBF rows ``cbf`` (indices into ``prob.cbf_pairs``; pass an
    empty array for the CBF-free relaxation, a valid lower bound of the members' blocks).
    ``linear`` ((k, 3)): a term linear . u added to the objective (a Lagrangian's)."""
    n_s = prob.n_s
    dmax, kap, l_s, w = float(prob.delta_max), float(prob.kappa), float(prob.l_slack), float(prob.w_match)
    t_max = min(prob.matched_slack_cap, dmax, dmax / kap if n_s > 1 else dmax)
    lb_all, ub_all = prob.u_bounds()
    mt = np.asarray(prob.m).T  # (n_a, n_s)
    k = len(members)
    # columns: u of each member, then per member d (if priced) and its other compatible slacks
    col_u = {i: 3 * a for a, i in enumerate(members)}
    n_x = 3 * k
    g_diag: list[float] = [2.0] * (3 * k)
    entries: list[list[tuple[int, float]]] = []
    bvec: list[float] = []
    const = 0.0
    per: list[tuple[int, int, int | None, np.ndarray, np.ndarray]] = []
    for a, i in enumerate(members):
        j = int(usvs[a])
        b, rhs = prob.clf_b[i], prob.clf_rhs[i]
        lb, ub = lb_all[i], ub_all[i]
        box_max = np.maximum(b * lb, b * ub).sum(axis=1) - rhs  # (n_s,) most b . u - rhs can be
        compat = mt[i] > 0
        cost_d = l_s * float(compat[j]) + w
        const += float(prob.c_assign) * (0.0 if compat[j] else 1.0)
        cu = col_u[i]
        others = np.flatnonzero(compat)
        others = others[others != j]
        inc = np.flatnonzero(~compat)
        inc = inc[inc != j]
        bj = b[j]
        cd: int | None = None
        if cost_d > 0:
            c_d = n_x
            cd = c_d
            n_x += 1
            g_diag.append(2.0 * cost_d)
            # b_j . u - d <= rhs_j  ->  -b_j . u + d >= -rhs_j
            entries.append([(cu + x, -bj[x]) for x in range(3)] + [(c_d, 1.0)])
            bvec.append(-rhs[j])
            entries.append([(c_d, 1.0)])
            bvec.append(0.0)
            entries.append([(c_d, -1.0)])
            bvec.append(-t_max)
        else:
            entries.append([(cu + x, -bj[x]) for x in range(3)])
            bvec.append(-(rhs[j] + t_max))
        c_o = np.arange(n_x, n_x + others.size)
        n_x += others.size
        g_diag.extend([2.0 * l_s] * others.size)
        for m, cm in zip(others.tolist(), c_o.tolist()):
            if box_max[m] > 0:  # delta_m >= b_m . u - rhs_m
                entries.append([(cm, 1.0)] + [(cu + x, -b[m, x]) for x in range(3)])
                bvec.append(-rhs[m])
            if cd is not None:  # delta_m >= kappa d
                entries.append([(cm, 1.0), (cd, -kap)])
                bvec.append(0.0)
            else:  # delta_m >= kappa (b_j . u - rhs_j), delta_m >= 0
                entries.append([(cm, 1.0)] + [(cu + x, -kap * bj[x]) for x in range(3)])
                bvec.append(-kap * rhs[j])
                entries.append([(cm, 1.0)])
                bvec.append(0.0)
            if box_max[m] > dmax:
                entries.append([(cm, -1.0)])
                bvec.append(-dmax)
        for m in inc.tolist():  # zero-cost slack eliminated: b_m . u <= rhs_m + dmax where it can bind
            if box_max[m] > dmax:
                entries.append([(cu + x, -b[m, x]) for x in range(3)])
                bvec.append(-(rhs[m] + dmax))
        for x in range(3):
            entries.append([(cu + x, 1.0)])
            bvec.append(float(lb[x]))
            entries.append([(cu + x, -1.0)])
            bvec.append(-float(ub[x]))
        per.append((i, j, cd, others, c_o))
    if cbf.size:
        pairs = prob.cbf_pairs
        for r in cbf.tolist():
            g, rr = prob.cbf_g[r], float(prob.cbf_rhs[r])
            i, kk = int(pairs[r, 0]), int(pairs[r, 1])
            e: list[tuple[int, float]] = []
            if i in col_u:
                e += [(col_u[i] + x, -g[x]) for x in range(3)]
            if kk in col_u:
                e += [(col_u[kk] + x, g[x]) for x in range(3)]
            entries.append(e)
            bvec.append(-rr)
    n_k = len(entries)
    cmat = np.zeros((n_x, n_k))
    for c, e in enumerate(entries):
        for r, v in e:
            cmat[r, c] += v
    bv = np.asarray(bvec, dtype=float)
    if not (np.isfinite(cmat).all() and np.isfinite(bv).all()):
        return INFEASIBLE
    gd = np.asarray(g_diag)
    a_vec = np.zeros(n_x)
    if linear is not None:
        a_vec[:3 * k] = -np.asarray(linear, dtype=float).reshape(-1)  # quadprog: min 1/2 x'Gx - a'x
    try:
        out = quadprog.solve_qp(np.diag(1.0 / np.sqrt(gd)), a_vec, cmat, bv, 0, True)
    except ValueError as exc:
        if "inconsistent" in str(exc):
            return INFEASIBLE
        raise
    x, half, lagr = out[0], out[1], out[4]
    u = np.zeros((k, 3))
    delta = np.zeros((k, n_s))
    for a, (i, j, cd, others, c_o) in enumerate(per):
        ui = np.clip(x[3 * a:3 * a + 3], lb_all[i], ub_all[i])
        u[a] = ui
        reach = prob.clf_b[i] @ ui - prob.clf_rhs[i]
        d = max(float(x[cd]), 0.0) if cd is not None else max(float(reach[j]), 0.0)
        d = min(d, t_max)
        row = np.maximum(np.maximum(reach, 0.0), kap * d)  # least feasible slacks
        row[others] = np.maximum(row[others], x[c_o])
        row[j] = d
        delta[a] = np.minimum(row, dmax)
    mu = np.maximum(np.asarray(lagr[n_k - cbf.size:], dtype=float), 0.0) if cbf.size else np.zeros(0)
    return BlockAnswer(float(half) + const, u, delta, mu)


def solve_single(prob: TickProblem, i: int, j: int, linear: np.ndarray | None = None) -> BlockAnswer:
    """``solve_block(prob, (i,), (j,), no CBF rows, linear)`` built with whole-array operations
    (the search's hot path: one such QP per UAV-USV pair it meets). Same rows, same answer."""
    n_s = prob.n_s
    dmax, kap, l_s, w = float(prob.delta_max), float(prob.kappa), float(prob.l_slack), float(prob.w_match)
    t_max = min(prob.matched_slack_cap, dmax, dmax / kap if n_s > 1 else dmax)
    lb_all, ub_all = prob.u_bounds()
    lb, ub = lb_all[i], ub_all[i]
    b, rhs = np.asarray(prob.clf_b[i], dtype=float), np.asarray(prob.clf_rhs[i], dtype=float)
    compat = np.asarray(prob.m)[:, i] > 0
    box_max = np.maximum(b * lb, b * ub).sum(axis=1) - rhs
    cost_d = l_s * float(compat[j]) + w
    const = float(prob.c_assign) * (0.0 if compat[j] else 1.0)
    mask = np.ones(n_s, dtype=bool)
    mask[j] = False
    others = np.flatnonzero(compat & mask)
    inc = np.flatnonzero(~compat & mask)
    n_o = others.size
    priced = cost_d > 0
    cd = 3 if priced else -1
    c0 = 4 if priced else 3  # first slack column
    n_x = c0 + n_o
    bj = b[j]
    cols: list[np.ndarray] = []
    rhs_l: list[np.ndarray] = []

    def block(n: int) -> np.ndarray:
        m = np.zeros((n_x, n))
        cols.append(m)
        return m

    if priced:
        m = block(3)
        m[:3, 0] = -bj
        m[cd, 0] = 1.0
        m[cd, 1] = 1.0
        m[cd, 2] = -1.0
        rhs_l.append(np.array([-rhs[j], 0.0, -t_max]))
    else:
        m = block(1)
        m[:3, 0] = -bj
        rhs_l.append(np.array([-(rhs[j] + t_max)]))
    if n_o:
        ko = np.arange(n_o)
        sel = np.flatnonzero(box_max[others] > 0)
        if sel.size:  # delta_m >= b_m . u - rhs_m
            m = block(sel.size)
            m[:3, :] = -b[others[sel]].T
            m[c0 + sel, np.arange(sel.size)] = 1.0
            rhs_l.append(-rhs[others[sel]])
        m = block(n_o)
        m[c0 + ko, ko] = 1.0
        if priced:  # delta_m >= kappa d
            m[cd, :] = -kap
            rhs_l.append(np.zeros(n_o))
        else:  # delta_m >= kappa (b_j . u - rhs_j), delta_m >= 0
            m[:3, :] = -kap * bj[:, None]
            rhs_l.append(np.full(n_o, -kap * rhs[j]))
            m = block(n_o)
            m[c0 + ko, ko] = 1.0
            rhs_l.append(np.zeros(n_o))
        sel = np.flatnonzero(box_max[others] > dmax)
        if sel.size:
            m = block(sel.size)
            m[c0 + sel, np.arange(sel.size)] = -1.0
            rhs_l.append(np.full(sel.size, -dmax))
    sel = inc[box_max[inc] > dmax]
    if sel.size:
        m = block(sel.size)
        m[:3, :] = -b[sel].T
        rhs_l.append(-(rhs[sel] + dmax))
    m = block(6)
    m[[0, 1, 2], [0, 1, 2]] = 1.0
    m[[0, 1, 2], [3, 4, 5]] = -1.0
    rhs_l.append(np.concatenate([lb, -ub]))
    cmat = np.concatenate(cols, axis=1)
    bv = np.concatenate(rhs_l)
    if not (np.isfinite(cmat).all() and np.isfinite(bv).all()):
        return INFEASIBLE
    gd = np.empty(n_x)
    gd[:3] = 2.0
    if priced:
        gd[cd] = 2.0 * cost_d
    gd[c0:] = 2.0 * l_s
    a_vec = np.zeros(n_x)
    if linear is not None:
        a_vec[:3] = -np.asarray(linear, dtype=float).reshape(3)
    try:
        x, half = quadprog.solve_qp(np.diag(1.0 / np.sqrt(gd)), a_vec, cmat, bv, 0, True)[:2]
    except ValueError as exc:
        if "inconsistent" in str(exc):
            return INFEASIBLE
        raise
    ui = np.clip(x[:3], lb, ub)
    reach = b @ ui - rhs
    d = max(float(x[cd]), 0.0) if priced else max(float(reach[j]), 0.0)
    d = min(d, t_max)
    row = np.maximum(np.maximum(reach, 0.0), kap * d)
    row[others] = np.maximum(row[others], x[c0:])
    row[j] = d
    return BlockAnswer(float(half) + const, ui[None, :], np.minimum(row, dmax)[None, :], np.zeros(0))
