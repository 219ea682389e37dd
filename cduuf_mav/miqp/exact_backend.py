"""``exact``: (17) solved exactly by a branch and bound over assignments that exploits its
structure; licence-free (numpy, scipy, quadprog), deadline-bounded, every answer with its proof.

For a fixed assignment the QP of (17) splits into the connected components of the CBF
interaction graph (cduuf_mav/miqp/blocks.py: rows that cannot bind inside the box are dropped,
a proven implication), each solved exactly by the dual active-set method. The assignment is
searched over with valid lower bounds per UAV-USV pair, ``L[i, j]`` <= UAV i's block of (17a)
in any feasible point with UAV i on USV j:

- initially the bounds of cduuf_mav/miqp/bounds.py (``assignment_lower_bounds``, the
  Lagrangian dual at one multiplier: cheap, vectorised);
- raised, pair by pair, to the exact value of UAV i's own QP with USV j and no CBF row
  (``solve_block`` of the singleton, CBF-free: a relaxation of block i, hence a valid bound,
  and the exact block value of a UAV that no CBF row couples) for every pair the search meets.

For every assignment A the sum of L over A's pairs is at most the QP of A (the objective is
separable, and each block's minimum over a relaxation is below its value at the optimum), so
a linear assignment on L bounds every assignment from below. The search (cduuf_mav/miqp/
kbest.py) lists assignments in increasing order of that bound, Murty's k-best partition,
starting from the previous tick's assignment as the incumbent; each popped assignment first
has its pairs' bounds raised to the exact values, then (if it is still the least bound) its QP
is solved (component QPs are cached per tick). It stops when the least bound left is >= the
incumbent's value - ``gap_tol`` (1 + |value|): the incumbent is optimal within gap_tol
(1e-9 relative), a tie closer than that is not resolved. At the deadline it stops with the
incumbent, status ``feasible``, and the gap value - least bound (``extra["gap"]``, absolute,
``extra["gap_rel"]`` = gap / (1 + |value|), ``extra["bound"]``); with no incumbent ``timeout``.
``infeasible`` is proven: no assignment that (17e), (17f), availability and ``forbid`` admit has
a feasible QP. Hard compatibility: forbidden pairs have L = inf and are never assigned.
"""

from __future__ import annotations

import time

import numpy as np

from cduuf_mav.miqp.blocks import (
    INFEASIBLE,
    BlockAnswer,
    Graph,
    cbf_linear_terms,
    interaction_graph,
    solve_block,
    solve_single,
)
from cduuf_mav.miqp.bounds import assignment_lower_bounds
from cduuf_mav.miqp.kbest import KBest
from cduuf_mav.miqp.problem import Solution, TickProblem, assignment_to_alpha
from cduuf_mav.miqp.strategy import BackendBase, Capabilities

GAP_TOL = 1e-9
_EMPTY = np.zeros(0, dtype=int)


class _Tick:
    """What the search learns about one TickProblem: its graph, the pair bounds, the QPs."""

    def __init__(self, prob: TickProblem) -> None:
        self.prob = prob
        self.graph: Graph = interaction_graph(prob)
        self.rows = np.flatnonzero(np.asarray(prob.controlled, dtype=bool))
        with np.errstate(all="ignore"):
            low = assignment_lower_bounds(prob)[self.rows]
        self.low = np.where(np.isnan(low), -np.inf, low)  # NaN: no bound (never prunes)
        self.exact = np.zeros(self.low.shape, dtype=bool)  # low[r, j] is its pair's exact relaxed value
        self.row_of = {int(i): r for r, i in enumerate(self.rows.tolist())}
        self.blocks: dict[tuple[int, tuple[int, ...]], BlockAnswer] = {}
        self.singles: dict[tuple[int, int], BlockAnswer] = {}
        # coupled components whose members' bounds are Lagrangian (CBF rows priced by mu):
        # UAV -> (linear term (3,), constant share); see _Tick.price
        self.lagrange: dict[int, tuple[np.ndarray, float]] = {}
        self.priced: set[int] = set()
        self.qps = 0

    def single(self, i: int, j: int) -> float:
        """The exact relaxed value of pair (i, j) in its bound family: UAV i's QP on USV j without
        CBF rows, plus its Lagrangian term and minus its constant share when its component is
        priced (cached)."""
        key = (i, j)
        lag = self.lagrange.get(i)
        ans = self.singles.get(key)
        if ans is None:
            ans = self.singles[key] = solve_single(self.prob, i, j, None if lag is None else lag[0])
            self.qps += 1
        return ans.value - (0.0 if lag is None else lag[1])

    def price(self, c: int, mu: np.ndarray) -> None:
        """Switch component c's members to the Lagrangian bound family of multipliers ``mu`` >= 0
        on its CBF rows: for every assignment a of its members, value(a) >= sum_i min over UAV i's
        own rows of (block i + lambda_i . u_i) - mu . rhs (weak duality), lambda_i = the rows'
        coefficients on u_i weighted by mu; the constant goes to the first member. Every member's
        row of bounds is replaced at once (the family is per component), first by the box-only
        minimum of the Lagrangian block (cheap), then pair by pair by the exact one."""
        members, rows_c = self.graph.members[c], self.graph.rows[c]
        self.priced.add(c)
        if not rows_c.size or not np.any(mu > 0):
            return  # the CBF-free family already is this one
        lin = cbf_linear_terms(self.prob, rows_c, mu)
        const = float(np.dot(mu, self.prob.cbf_rhs[rows_c]))
        lb, ub = self.prob.u_bounds()
        mt = np.asarray(self.prob.m).T
        for n, i in enumerate(members):
            lam = lin.get(i, np.zeros(3))
            share = const if n == 0 else 0.0
            self.lagrange[i] = (lam, share)
            for j in range(self.prob.n_s):
                self.singles.pop((i, j), None)
            r = self.row_of[i]
            ustar = np.clip(-0.5 * lam, lb[i], ub[i])
            box = float(np.dot(ustar, ustar) + np.dot(lam, ustar))
            base = self.prob.c_assign * (1.0 - (mt[i] > 0)) + box - share
            self.low[r] = np.where(np.isinf(self.low[r]) & (self.low[r] > 0), np.inf, base)
            self.exact[r] = False

    def tighten(self, assign_rows: np.ndarray) -> bool:
        """Raise the bounds of the pairs (rows[r], assign_rows[r]) to their exact relaxed values
        (``single``); True if any bound grew."""
        grew = False
        for r, j in enumerate(assign_rows.tolist()):
            if self.exact[r, j]:
                continue
            v = self.single(int(self.rows[r]), int(j))
            self.exact[r, j] = True
            if v > self.low[r, j]:
                self.low[r, j] = v
                grew = True
        return grew

    def qp(self, assign: np.ndarray, deadline: float | None = None) -> Solution:
        """The QP of ``assign`` ((n_a,) USV per UAV, -1 none; admissible) by components."""
        prob, graph = self.prob, self.graph
        if graph.infeasible:
            return Solution(status="infeasible", message="exact: a CBF row of two uncontrolled UAVs is broken")
        u = np.zeros((prob.n_a, 3))
        delta = np.zeros((prob.n_a, prob.n_s))
        value = 0.0
        for c, members in enumerate(graph.members):
            usvs = tuple(int(assign[i]) for i in members)
            if len(members) == 1 and not graph.rows[c].size:
                self.single(members[0], usvs[0])
                ans = self.singles[(members[0], usvs[0])]
            else:
                key = (c, usvs)
                got = self.blocks.get(key)
                if got is None:
                    got = self.blocks[key] = solve_block(prob, members, usvs, graph.rows[c])
                    self.qps += 1
                ans = got
            if ans is INFEASIBLE or ans.u is None or ans.delta is None:
                return Solution(status="infeasible", message=f"exact: component {list(members)} infeasible on {list(usvs)}")
            if graph.rows[c].size and c not in self.priced and ans.mu is not None:
                self.price(c, ans.mu)  # its multipliers give the component's bounds from now on
            idx = list(members)
            u[idx] = ans.u
            delta[idx] = ans.delta
            value += ans.value
        return Solution(status="optimal", u=u, delta=delta, alpha=assignment_to_alpha(assign, prob.n_s),
                        objective=value)


class ExactBackend(BackendBase):
    """The ``exact`` backend (see the module docstring). ``solve_qp``: the QP of one assignment
    by components; ``solve_miqp``: the search, warm-started from ``start``."""

    name = "exact"
    capabilities = Capabilities(certify_margin=GAP_TOL, miqp=True, own_search=True)

    def __init__(self, config: object) -> None:
        self._tick: _Tick | None = None
        self.last: dict[str, float] = {}

    def _ctx(self, prob: TickProblem) -> _Tick:
        if self._tick is None or self._tick.prob is not prob:
            self._tick = _Tick(prob)
        return self._tick

    def solve_qp(self, prob: TickProblem, assign: np.ndarray) -> Solution:
        t0 = time.perf_counter()
        sol = self._ctx(prob).qp(np.asarray(assign, dtype=int))
        sol.solver_time_s = time.perf_counter() - t0
        return sol

    def solve_miqp(self, prob: TickProblem, deadline: float, start: np.ndarray | None) -> Solution:
        t0 = time.perf_counter()
        ctx = self._ctx(prob)
        sol = _search(ctx, deadline, start)
        sol.solver_time_s = time.perf_counter() - t0
        sol.extra.update(components=len(ctx.graph.members), coupled=ctx.graph.coupled, pruned_rows=ctx.graph.pruned,
                         block_qps=ctx.qps)
        return sol


def _search(ctx: _Tick, deadline: float, start: np.ndarray | None) -> Solution:
    prob, rows = ctx.prob, ctx.rows
    n_a = prob.n_a
    if rows.size == 0:
        return Solution(status="optimal", u=np.zeros((n_a, 3)), delta=np.zeros((n_a, prob.n_s)),
                        alpha=np.zeros((prob.n_s, n_a)), objective=0.0, extra={"gap": 0.0, "gap_rel": 0.0, "bound": 0.0})
    if ctx.graph.infeasible or rows.size > prob.n_s:
        return Solution(status="infeasible", message="exact: no assignment can be feasible")
    best: Solution | None = None
    best_obj = np.inf
    pops = 0

    def full(a_rows: np.ndarray) -> np.ndarray:
        a = -np.ones(n_a, dtype=int)
        a[rows] = a_rows
        return a

    def consider(a: np.ndarray) -> None:
        nonlocal best, best_obj
        sol = ctx.qp(a)
        if sol.ok and sol.objective is not None and sol.objective < best_obj:
            best, best_obj = sol, float(sol.objective)

    if start is not None and prob.admits_assignment(start):
        s = np.asarray(start, dtype=int)
        ctx.tighten(s[rows])
        consider(s)
    search = KBest(ctx.low)
    timed_out = False
    while True:
        if time.perf_counter() >= deadline:
            timed_out = True
            break
        prune = best_obj - GAP_TOL * (1.0 + abs(best_obj)) if best is not None else np.inf
        got = search.pop(prune_at=prune)
        if got is None:
            break
        pops += 1
        _, a_rows = got
        grew = ctx.tighten(a_rows)
        a = full(a_rows)
        if grew:
            if float(ctx.low[np.arange(rows.size), a_rows].sum()) >= prune:
                continue  # its exact relaxation already rules it out (its subspace stays open)
            # still a candidate: its exact QP decides (the subspace is already partitioned)
        if prob.admits_assignment(a):
            consider(a)
    bound = min(search.lower_bound(), best_obj)
    extra = {"pops": pops, "laps": search.laps}
    if best is None:
        if timed_out:
            return Solution(status="timeout", message="exact: deadline before a feasible assignment was found",
                            extra={**extra, "bound": bound})
        return Solution(status="infeasible", message="exact: no admissible assignment has a feasible QP", extra=extra)
    gap = max(0.0, best_obj - bound) if timed_out else 0.0
    best.extra.update(extra, gap=gap, gap_rel=gap / (1.0 + abs(best_obj)), bound=best_obj - gap)
    if timed_out and gap > GAP_TOL * (1.0 + abs(best_obj)):
        best.status = "feasible"
        best.message = f"exact: deadline; gap {gap:.3g} ({gap / (1.0 + abs(best_obj)):.2e} relative)"
    return best
