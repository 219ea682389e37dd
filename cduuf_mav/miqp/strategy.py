"""One strategy for every backend: certify, enumerate, branch and bound; the fixed-assignment
guard, the deadline and the counters.

A backend (``MiqpBackend``) only translates (17) (cduuf_mav/miqp/rows.py) into its solver and
answers two questions: ``solve_qp(prob, assign)``, the convex QP of one assignment, and
``solve_miqp(prob, deadline, start)``, (17) itself by its own branch and bound before
``deadline`` (``time.perf_counter()`` seconds; ``start``: an assignment to warm-start from, or
None). Its ``capabilities`` say how the strategy uses it. :class:`Solver` does the rest, per
solve, in this order:

1. a fixed assignment (the controller's switch checks): refused as ``infeasible`` unless
   (17e), (17f), availability and ``forbid`` admit it, else its QP;
2. with ``certify_assignment`` (and a backend that is not ``independent``), the certified shortcut: the QP of the previous optimal
   assignment, then of the lower bounds' minimiser, proven optimal against valid lower bounds
   of every other assignment (cduuf_mav/miqp/bounds.py); an exact answer;
3. where the backend's branch and bound is slow (``enumerate_first``), bounded enumeration:
   assignments in increasing order of their lower bounds, their QPs until no bound is left
   below the best value (exact too);
4. the backend's ``solve_miqp`` with the time left; an answer that breaks (17e), (17f),
   availability or ``forbid`` is an ``error`` (hard compatibility holds whatever the backend).

Every QP is the dual active-set method's (cduuf_mav/miqp/dual_qp.py) where it applies and
``assignment_qp = "dual"``, the backend's ``solve_qp`` otherwise. Deadline: a caller may pass
one (``time.perf_counter()`` seconds) that bounds the whole solve (the enumeration stops at it,
branch and bound gets what is left, past it the answer is ``timeout``); without one,
``time_limit_s`` bounds the backend's branch and bound alone, from its start (the certificate
and the enumeration, at most 12 QPs, run before it).
``Solution.extra`` carries ``path`` (certified / enumerated / miqp / fixed) and ``qps`` (QPs
solved for this answer); ``Solver.counts`` counts the paths over the solver's life.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from cduuf_mav.miqp.bounds import assignment_lower_bounds, candidate_assignment, proves_optimal, refined_lower_bounds
from cduuf_mav.miqp.dual_qp import DualQPs
from cduuf_mav.miqp.problem import Solution, TickProblem

if TYPE_CHECKING:
    from cduuf_mav.config import ControllerConfig


@dataclass(frozen=True)
class Capabilities:
    """How the strategy uses a backend.

    ``certify_margin``: relative margin of the certificate on the backend's QP values (its QP's
    accuracy); ``enumerate_first``: try bounded enumeration before ``solve_miqp`` (its branch
    and bound is slow); ``miqp``: it has a ``solve_miqp`` (False: enumeration is its MIQP);
    ``independent``: a cross-check, every answer its own (no certificate, no enumeration, no
    dual-method QP: only the guard, the deadline and the counters); ``own_search``: the
    backend's ``solve_miqp`` is a complete, deadline-bounded search that proves its answers
    and its ``solve_qp`` exploits the structure (no certificate, no enumeration, no
    dual-method QP: the deadline passed covers the whole search)."""

    certify_margin: float = 1e-6
    enumerate_first: bool = False
    miqp: bool = True
    independent: bool = False
    own_search: bool = False


class MiqpBackend(Protocol):
    """What a backend implements (see the module docstring)."""

    name: str
    capabilities: Capabilities
    builds: int  # models built so far (one per fleet shape)

    def solve_qp(self, prob: TickProblem, assign: np.ndarray) -> Solution: ...

    def solve_miqp(self, prob: TickProblem, deadline: float, start: np.ndarray | None) -> Solution: ...

    def prewarm_qp(self, prob: TickProblem, assign: np.ndarray | None) -> float | None: ...

    def close(self) -> None: ...


class BackendBase:
    """Defaults for the optional parts of :class:`MiqpBackend`: no models, no prewarm, no
    branch and bound of its own, nothing to close."""

    name = "base"
    capabilities = Capabilities(miqp=False, enumerate_first=True)
    builds = 0

    def solve_miqp(self, prob: TickProblem, deadline: float, start: np.ndarray | None) -> Solution:
        return Solution(status="error", message=f"{self.name}: no branch and bound")

    def prewarm_qp(self, prob: TickProblem, assign: np.ndarray | None) -> float | None:
        """Warm the QP path on numbers already loaded (changing nothing); the QP's value or None."""
        return None

    def close(self) -> None:
        return None


def _shape_key(prob: TickProblem) -> tuple:
    """A fleet shape: a change forgets the incumbent (and a backend rebuilds its models)."""
    return (prob.n_a, prob.n_s, prob.n_pairs, prob.has_cap, prob.matched_slack_cap, prob.scale_17d,
            prob.kappa, prob.delta_max, prob.has_soft_cap, prob.has_corridor)


class Solver:
    """The strategy on one backend: ``solve(prob, fixed_assignment=None, deadline=None)``,
    ``prewarm(prob)``, ``name``, ``counts``, ``certify`` (``certify_assignment``)."""

    def __init__(self, backend: MiqpBackend, config: ControllerConfig) -> None:
        self.backend = backend
        self.name = backend.name
        self.capabilities = backend.capabilities
        self.time_limit_s = float(config.time_limit_s)
        caps = backend.capabilities
        self.certify = bool(config.certify_assignment) and not (caps.independent or caps.own_search)
        self._dual = None if (caps.independent or caps.own_search) else DualQPs.for_config(config)
        self.counts = {"certified": 0, "enumerated": 0, "miqp": 0, "fixed": 0}
        if caps.own_search:
            self.counts["feasible"] = 0  # answers at the deadline, with a proven gap
        self._incumbent: np.ndarray | None = None  # last optimal assignment of the free problem
        self._shape: tuple | None = None
        self._qps = 0

    @property
    def builds(self) -> int:
        return int(self.backend.builds)

    def _qp(self, prob: TickProblem, assign: np.ndarray) -> Solution:
        """The QP of one (admissible) assignment: the dual method where it applies, else the
        backend's."""
        self._qps += 1
        if self._dual is not None:
            sol = self._dual.solve(prob, assign)
            if sol is not None:
                sol.extra.pop("setup_s", None)
                return sol
        return self.backend.solve_qp(prob, assign)

    def solve(self, prob: TickProblem, fixed_assignment: np.ndarray | None = None,
              deadline: float | None = None) -> Solution:
        """(17), or with ``fixed_assignment`` ((n_a,) USV index per UAV, -1 none) the convex QP
        of that assignment; ``deadline`` in ``time.perf_counter()`` seconds bounds the whole
        solve (default: none; ``time_limit_s`` bounds the branch and bound)."""
        if self._shape != _shape_key(prob):
            self._shape = _shape_key(prob)
            self._incumbent = None
        self._qps = 0
        if fixed_assignment is not None:
            self.counts["fixed"] += 1
            fixed = np.asarray(fixed_assignment, dtype=int)
            if not prob.admits_assignment(fixed):
                return Solution(status="infeasible", message=f"{self.name}: assignment {fixed.tolist()} breaks "
                                "(17e)/(17f), availability or compatibility", extra={"path": "fixed", "qps": 0})
            sol = self._qp(prob, fixed)
            sol.extra.update(path="fixed", qps=self._qps)
            return sol
        margin, caps = self.capabilities.certify_margin, self.capabilities
        spent = 0.0
        known: dict[tuple[int, ...], Solution] = {}
        if self.certify:
            proven, spent, known = certify(prob, self._incumbent, lambda a: self._qp(prob, a), margin)
            if proven is not None:
                return self._answer(proven, "certified")
        if not caps.miqp or (self.certify and caps.enumerate_first):
            t0 = time.perf_counter()
            best = best_by_enumeration(prob, lambda a: self._qp(prob, a), margin, known=known, deadline=deadline,
                                       max_assignments=5000 if caps.miqp else None, max_qps=12 if caps.miqp else None)
            spent += time.perf_counter() - t0
            if best is not None:
                best.solver_time_s = spent
                return self._answer(best, "enumerated")
            if not caps.miqp:  # enumeration was exhaustive: nothing feasible (or out of time)
                status = "timeout" if deadline is not None and time.perf_counter() >= deadline else "infeasible"
                return Solution(status=status, solver_time_s=spent, message=f"{self.name}: enumeration: {status}",
                                extra={"path": "enumerated", "qps": self._qps})
        if deadline is not None and time.perf_counter() >= deadline:
            return Solution(status="timeout", solver_time_s=spent, message=f"{self.name}: time limit before branch and bound",
                            extra={"path": "miqp", "qps": self._qps})
        self.counts["miqp"] += 1
        bb_deadline = time.perf_counter() + self.time_limit_s if deadline is None else deadline
        sol = self.backend.solve_miqp(prob, bb_deadline, self._incumbent)
        sol.solver_time_s += spent
        sol.extra.update(path="miqp", qps=self._qps)
        if sol.usable and not prob.admits_assignment(sol.assignment()):
            return Solution(status="error", solver_time_s=sol.solver_time_s, extra=sol.extra,
                            message=f"{self.name}: branch and bound's assignment {sol.assignment().tolist()} breaks "
                            "(17e)/(17f), availability or compatibility")
        if sol.usable:
            self._incumbent = sol.assignment()
        if sol.status == "feasible" and "feasible" in self.counts:
            self.counts["feasible"] += 1
        return sol

    def _answer(self, sol: Solution, path: str) -> Solution:
        self.counts[path] += 1
        self._incumbent = sol.assignment()
        sol.extra.update(path=path, qps=self._qps)
        return sol

    def prewarm(self, prob: TickProblem) -> None:
        """Warm the CPU caches before a tick (``Controller.prewarm``) along the path a certified
        tick takes: the incumbent's QP on ``prob`` by the dual method (pure), or, where that does
        not apply, the backend's ``prewarm_qp`` (its QP re-solved on the numbers it already
        holds); then the optimality proof of that value on ``prob`` (pure). No counters, no
        incumbent change."""
        assign = self._incumbent
        if self._dual is not None and assign is not None and prob.admits_assignment(assign):
            sol = self._dual.solve(prob, assign)  # pure: the layout is kept, nothing else changes
            if sol is not None:
                if self.certify and sol.ok and sol.objective is not None:
                    proves_optimal(prob, assign, sol.objective, self.capabilities.certify_margin)
                return
        value = self.backend.prewarm_qp(prob, assign)
        if self.certify:
            if value is not None and assign is not None:
                proves_optimal(prob, assign, value, self.capabilities.certify_margin)
            else:
                assignment_lower_bounds(prob)

    def close(self) -> None:
        self.backend.close()


def certification_candidates(prob: TickProblem, previous: np.ndarray | None) -> Iterator[np.ndarray]:
    """Assignments to try to prove optimal, in order: the previous optimal one (if still
    feasible), then the minimiser of the refined lower bounds (if different; computed only
    when asked for)."""
    first = None
    if previous is not None and prob.admits_assignment(previous):
        first = np.asarray(previous, dtype=int)
        yield first
    cand = candidate_assignment(prob)
    if cand is not None and prob.admits_assignment(cand) and (first is None or not np.array_equal(cand, first)):
        yield cand


def best_by_enumeration(prob: TickProblem, solve_qp: Callable[[np.ndarray], Solution], margin_rel: float,
                        max_assignments: int | None = 5000, max_qps: int | None = 12,
                        known: dict[tuple[int, ...], Solution] | None = None,
                        deadline: float | None = None) -> Solution | None:
    """Exact (17) by bounded enumeration: every feasible assignment is listed with the sum of
    its refined lower bounds, and their QPs (``solve_qp(assign)``) are solved in increasing order
    of that bound until the next bound is >= the best QP value + margin_rel (1 + |value|): no
    assignment left can be better by more than the margin. None when there are more than
    ``max_assignments`` assignments or more than ``max_qps`` QPs would be needed (the caller's
    branch and bound decides then; None: no limit), when ``deadline`` (``time.perf_counter()``
    seconds) passes first, or when no assignment is feasible. ``known``: QPs already solved this
    tick, by assignment."""
    rows = np.flatnonzero(np.asarray(prob.controlled, dtype=bool))
    known = dict(known or {})
    n_c, n_s = rows.size, prob.n_s
    if n_c == 0 or n_c > n_s:
        return None
    count = 1
    for k in range(n_c):
        count *= n_s - k
    if max_assignments is not None and count > max_assignments:
        return None
    with np.errstate(all="ignore"):
        low = refined_lower_bounds(prob)[rows]
    if np.isnan(low).any():
        return None
    perms = np.array(list(itertools.permutations(range(n_s), n_c)), dtype=int).reshape(-1, n_c)
    sums = low[np.arange(n_c)[None, :], perms].sum(axis=1)
    order = np.argsort(sums[np.isfinite(sums)], kind="stable")
    perms, sums = perms[np.isfinite(sums)][order], sums[np.isfinite(sums)][order]
    best: Solution | None = None
    best_obj = np.inf  # best.objective once best is set
    solved = 0
    for perm, bound in zip(perms, sums):
        if best is not None and bound >= best_obj + margin_rel * (1.0 + abs(best_obj)):
            return best  # nothing left can beat it
        assign = -np.ones(prob.n_a, dtype=int)
        assign[rows] = perm
        key = tuple(int(j) for j in assign)
        sol = known.get(key)
        if sol is None:
            if (max_qps is not None and solved >= max_qps) or (deadline is not None and time.perf_counter() >= deadline):
                return None
            sol = solve_qp(assign)
            solved += 1
        if sol.ok and sol.objective is not None and (best is None or sol.objective < best_obj):
            best, best_obj = sol, sol.objective
    return best  # every assignment's QP is known (or infeasible): best is the optimum, None if none


def certify(prob: TickProblem, previous: np.ndarray | None, solve_qp: Callable[[np.ndarray], Solution],
            margin_rel: float) -> tuple[Solution | None, float, dict[tuple[int, ...], Solution]]:
    """Try to prove one of ``certification_candidates`` optimal: its QP (``solve_qp(assign)``,
    a Solution with (17a) ``objective`` at a feasible point) against every other assignment's
    lower bound. Returns (the proven solution, its ``extra["path"]`` = "certified", or None;
    seconds spent, the QPs' ``solver_time_s`` included; the QPs solved, by assignment)."""
    spent = 0.0
    tried: dict[tuple[int, ...], Solution] = {}
    for cand in certification_candidates(prob, previous):
        qp = solve_qp(cand)
        tried[tuple(int(j) for j in cand)] = qp
        t0 = time.perf_counter()
        proved, rest = (False, float("-inf"))
        if qp.ok and qp.objective is not None:
            proved, rest = proves_optimal(prob, cand, qp.objective, margin_rel)
        spent += qp.solver_time_s + time.perf_counter() - t0
        if proved:
            qp.solver_time_s = spent
            qp.extra.update(path="certified", second_bound=rest)
            return qp, spent, tried
    return None, spent, tried
