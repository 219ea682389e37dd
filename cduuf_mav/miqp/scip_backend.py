"""PySCIPOpt backend: the MIQP (17) licence-free: SCIP for branch and bound; the QPs of single
assignments by the dual active-set method (cduuf_mav/miqp/dual_qp.py), on Clarabel
(cduuf_mav/miqp/fixed_qp.py) where that does not apply or ``assignment_qp = "backend"``.

Per tick, in order: (1) the certified shortcut of cduuf_mav/miqp/bounds.py (the previous
assignment's QP, then the lower bounds' minimiser's, proven optimal against lower bounds of
every other assignment); (2) bounded enumeration (assignments in increasing order of their
lower bounds, their QPs until no bound is left below the best value); (3) SCIP's MIQP, as below.
Fixed-assignment solves (the controller's switch checks) are the same QPs.
``Solution.extra["path"]`` says which.

The SCIP model:

Each tick the transformed problem is freed and coefficients, right-hand sides and bounds are
changed in place (``chgCoefLinear``, ``chgRhs``, ``chgVarLb``/``chgVarUb``). SCIP takes a
linear objective, so each square in (17a) gets an epigraph variable t >= (c x)^2 in objective
units (c = 1, sqrt(l), sqrt(w_match)) and the objective is linear in t and alpha; a change of M
changes objective coefficients only. s_i is bounded by dmax / kappa (exact: (17d) bounds the
matched slack by that). Per tick, when a previous assignment exists, its convex QP is solved
first (a quarter of the time limit, presolve off: on some ticks presolve alone ran past the
limit) and SCIP keeps that point across ``freeTransform()`` as the incumbent. The MIQP is
always solved with presolve on and heuristics and separators off, with or without that
incumbent: with presolve off (as it was without a previous assignment) SCIP stopped at wrong
"optimal" values, 0.1-5 % above the optimum with its dual bound equal to them, on about one
random instance in 40 of the default profile and more of the literal one, and was 3-25x slower
(tests/test_miqp_backends.py::test_scip_branch_and_bound_equals_brute_force). The rows are
stored in equivalent well-scaled forms: (17d) scaled by 1/kappa and (17c)'s right side capped
where it cannot bind, whatever ``scale_17d`` and ``cbf_rhs_clip`` say, and hard compatibility
by alpha's upper bounds.
Feasibility and integrality tolerances are the configuration's (tight by default, so SCIP and
gurobi agree; at SCIP's defaults its answers can break the big-M rows (17d) by up to 1e-2,
docs/controller.md)."""

from __future__ import annotations

import time

import numpy as np

from cduuf_mav.config import ControllerConfig
from cduuf_mav.miqp.bounds import best_by_enumeration, certify
from cduuf_mav.miqp.dual_qp import DualQPs
from cduuf_mav.miqp.fixed_qp import solve_fixed_qp
from cduuf_mav.miqp.problem import BackendUnavailable, Solution, TickProblem

# the certified shortcut's margin on Clarabel's QP value (relative): its (17a) value at the
# polished point matches gurobi's to ~4e-7 (measured), so 1e-5 leaves a factor 25
CLARABEL_CERTIFY_MARGIN = 1e-5

try:  # pragma: no cover - depends on the installation
    import pyscipopt as scip

    _IMPORT_ERROR: str | None = None
except Exception as exc:  # noqa: BLE001
    scip = None  # type: ignore[assignment]
    _IMPORT_ERROR = f"pyscipopt not importable: {exc}"


class ScipBackend:
    """MIQP (17) on SCIP through PySCIPOpt."""

    name = "scip"

    def __init__(self, config: ControllerConfig) -> None:
        if scip is None:
            raise BackendUnavailable(_IMPORT_ERROR or "pyscipopt missing")
        self.cfg = config
        self._shape: tuple | None = None
        self._m_key: bytes | None = None
        self.model: scip.Model = None  # type: ignore[assignment]  # built by _build() before any use
        self.builds = 0
        self._prev: np.ndarray | None = None
        self.certify = bool(getattr(config, "certify_assignment", True))
        self._dual = DualQPs.for_config(config)
        self.counts = {"certified": 0, "enumerated": 0, "miqp": 0, "fixed": 0}

    def _build(self, prob: TickProblem) -> None:
        cfg = self.cfg
        n_a, n_s, n_p = prob.n_a, prob.n_s, prob.n_pairs
        m = scip.Model("cduuf_17")
        m.hideOutput()
        # SoPlex without GMP cannot go below ~1e-8 on these rows: clamp there
        m.setParam("numerics/feastol", max(cfg.feasibility_tol, 1e-8))
        m.setParam("numerics/dualfeastol", max(cfg.optimality_tol, 1e-8))
        # SCIP's outer approximation of the quadratic epigraph closes the last ~1e-6 of the gap
        # very slowly (the optimum is found at once; proving it takes seconds): stop at 1e-5
        m.setParam("limits/gap", max(cfg.mip_gap, 1e-5))
        m.setParam("limits/absgap", 1e-7)
        m.setParam("limits/time", cfg.time_limit_s)
        m.setParam("parallel/maxnthreads", cfg.threads)
        m.setParam("randomization/randomseedshift", 0)
        dm = prob.delta_max
        self.u = [[m.addVar(lb=-1.0, ub=1.0, name=f"u_{i}_{a}") for a in range(3)] for i in range(n_a)]
        self.d = [[m.addVar(lb=0.0, ub=dm, name=f"d_{i}_{j}") for j in range(n_s)] for i in range(n_a)]
        self.al = [[m.addVar(vtype="B", name=f"a_{j}_{i}") for i in range(n_a)] for j in range(n_s)]
        # s_i is only ever pushed up to the matched slack, which (17d) bounds by dmax / kappa when
        # there are two USVs or more: that bound is exact and keeps w s^2 O(1e4), not O(1e14)
        s_ub = dm / prob.kappa if n_s >= 2 else dm
        self.s = [m.addVar(lb=0.0, ub=s_ub, name=f"s_{i}") for i in range(n_a)] if prob.has_soft_cap else []
        # separable epigraphs t >= x^2 (one per quadratic variable): SCIP's tangent cuts on
        # univariate squares close the gap far faster than one cut family on a sum of squares
        def epi(v, name):
            t = m.addVar(lb=0.0, ub=None, name=name)
            m.addCons(v * v <= t)
            return t
        self.tu = [[epi(v, f"tu_{i}_{a}") for a, v in enumerate(row)] for i, row in enumerate(self.u)]
        rl = float(np.sqrt(prob.l_slack))
        self.td = [[epi(rl * v, f"td_{i}_{j}") for j, v in enumerate(row)] for i, row in enumerate(self.d)]
        # the heavily priced matched slack: t >= (sqrt(w) s)^2 with cost 1, so that the epigraph's
        # feasibility tolerance is not multiplied by w = 1e6 in the objective
        rw = float(np.sqrt(prob.w_match))
        self.ts = [epi(rw * v, f"ts_{i}") for i, v in enumerate(self.s)]
        self.clf = [[m.addCons(scip.quicksum(0.0 * v for v in self.u[i]) - self.d[i][j] <= 0.0, name=f"clf_{i}_{j}")
                     for j in range(n_s)] for i in range(n_a)]
        self.cbf = []
        self.cbf_pairs = prob.cbf_pairs[:n_p].copy()
        for p in range(n_p):
            i, k = (int(x) for x in prob.cbf_pairs[p])
            expr = scip.quicksum(0.0 * v for v in self.u[i]) + scip.quicksum(0.0 * v for v in self.u[k])
            self.cbf.append(m.addCons(expr <= 0.0, name=f"cbf_{p}"))
        kap = prob.kappa
        for i in range(n_a):
            for j in range(n_s):
                for mm in range(n_s):
                    if mm == j:
                        continue
                    # (17d) always scaled by 1/kappa (the same feasible set; what ``scale_17d``
                    # does): unscaled, its coefficient kappa delta_max ~ 1e9 made SCIP's branch
                    # and bound on the literal profile run past 30 s on 3 x 4 fleets, or stop
                    # at a wrong "optimal" value
                    m.addCons(self.d[i][j] - self.d[i][mm] / kap + dm * self.al[j][i] <= dm)
                if prob.has_cap:
                    m.addCons(self.d[i][j] + dm * self.al[j][i] <= prob.matched_slack_cap + dm)
                if self.s:
                    m.addCons(self.d[i][j] - self.s[i] + dm * self.al[j][i] <= dm)
        self.assign_rows = [m.addCons(scip.quicksum(self.al[j][i] for j in range(n_s)) == 1.0) for i in range(n_a)]
        for j in range(n_s):
            m.addCons(scip.quicksum(self.al[j][i] for i in range(n_a)) <= 1.0)
        self.model = m
        self._m_key = None
        self._shape = self._shape_key(prob)
        self.builds += 1

    @staticmethod
    def _shape_key(prob: TickProblem) -> tuple:
        return (prob.n_a, prob.n_s, prob.n_pairs, prob.has_cap, prob.matched_slack_cap, prob.scale_17d,
                prob.kappa, prob.delta_max, prob.has_soft_cap, prob.w_match, prob.l_slack)

    def _update(self, prob: TickProblem, fixed: np.ndarray | None) -> None:
        m = self.model
        m.freeTransform()
        n_a, n_s = prob.n_a, prob.n_s
        lb, ub = prob.u_bounds()
        for i in range(n_a):
            for a in range(3):
                m.chgVarLb(self.u[i][a], float(lb[i, a]))
                m.chgVarUb(self.u[i][a], float(ub[i, a]))
            for j in range(n_s):
                c = self.clf[i][j]
                for a in range(3):
                    m.chgCoefLinear(c, self.u[i][a], float(prob.clf_b[i, j, a]))
                m.chgRhs(c, float(prob.clf_rhs[i, j]))
        if self.cbf:
            # (17c)'s right side capped at the row's maximum over the u box plus 1 (the row cannot
            # bind above it: the same feasible set, what ``cbf_rhs_clip`` does): right sides
            # ~1e9 (eps h^3, the literal profile) made SCIP's branch and bound, then without
            # presolve, stop at a wrong "optimal" value, 0.1 % above the optimum
            n_p = len(self.cbf)
            g = prob.cbf_g[:n_p]
            ii, kk = self.cbf_pairs[:, 0], self.cbf_pairs[:, 1]
            top = (np.maximum(g * lb[ii], g * ub[ii]) + np.maximum(-g * lb[kk], -g * ub[kk])).sum(axis=1)
            rhs = np.minimum(prob.cbf_rhs[:n_p], top + 1.0)
        for p, c in enumerate(self.cbf):
            i, k = self.cbf_pairs[p]
            for a in range(3):
                m.chgCoefLinear(c, self.u[i][a], float(prob.cbf_g[p, a]))
                m.chgCoefLinear(c, self.u[k][a], float(-prob.cbf_g[p, a]))
            m.chgRhs(c, float(rhs[p]))
        for i, c in enumerate(self.assign_rows):
            val = 1.0 if prob.controlled[i] else 0.0
            m.chgLhs(c, val)
            m.chgRhs(c, val)
        # alpha's upper bound: 0 for an unavailable USV and for a forbidden pair (hard
        # compatibility; without it branch and bound returned incompatible assignments as optimal
        # on ticks where no compatible assignment is feasible)
        hi = np.repeat(np.asarray(prob.available, dtype=bool)[:, None], n_a, axis=1)
        if prob.forbid is not None:
            hi &= ~np.asarray(prob.forbid, dtype=bool)
        for j in range(n_s):
            for i in range(n_a):
                if fixed is not None:
                    v = 1.0 if fixed[i] == j else 0.0
                    m.chgVarLb(self.al[j][i], v)
                    m.chgVarUb(self.al[j][i], v)
                else:
                    m.chgVarLb(self.al[j][i], 0.0)
                    m.chgVarUb(self.al[j][i], 1.0 if hi[j, i] else 0.0)
        key = np.asarray(prob.m, dtype=np.int8).tobytes() + np.array([prob.c_assign, prob.l_slack, prob.w_match], dtype=np.float64).tobytes()
        if key != self._m_key:
            obj = scip.quicksum(t for row in self.tu for t in row)
            obj += scip.quicksum(self.td[i][j] for i in range(n_a) for j in range(n_s) if prob.m[j, i])
            obj += scip.quicksum(self.ts)
            obj += scip.quicksum(prob.c_assign * self.al[j][i] for j in range(n_s) for i in range(n_a) if not prob.m[j, i])
            m.setObjective(obj, "minimize")
            self._m_key = key

    def _settings(self, mode: str) -> None:
        """``"miqp"``: presolve on, heuristics and separators off (the MIQP, always); ``"qp"``:
        presolve off, heuristics and separators at their defaults (the incumbent's QP)."""
        P = scip.SCIP_PARAMSETTING
        m = self.model
        if mode == "miqp":
            m.setPresolve(P.DEFAULT)
            m.setHeuristics(P.OFF)
            m.setSeparating(P.OFF)
        else:
            m.setPresolve(P.OFF)
            m.setHeuristics(P.DEFAULT)
            m.setSeparating(P.DEFAULT)

    def solve(self, prob: TickProblem, fixed_assignment: np.ndarray | None = None) -> Solution:
        """Solve (17), or the fixed-assignment QP when ``fixed_assignment`` is given (on
        Clarabel: SCIP needs seconds to prove these QPs optimal on 5 x 6). With
        ``certify_assignment`` the previous assignment is first proven optimal where possible
        (its QP on Clarabel against cduuf_mav/miqp/bounds.py): no branch and bound then."""
        if self._shape != self._shape_key(prob):
            self._build(prob)
            self._prev = None
        if fixed_assignment is not None:
            self.counts["fixed"] += 1
            fixed = np.asarray(fixed_assignment, dtype=int)
            if not prob.admits_assignment(fixed):
                return Solution(status="infeasible", message=f"scip: assignment {fixed.tolist()} breaks (17e)/(17f), "
                                "availability or compatibility", extra={"path": "fixed"})
            return self._qp(prob, fixed)
        spent = 0.0
        if self.certify:
            proven, spent, tried = certify(prob, self._prev, lambda a: self._qp(prob, a), CLARABEL_CERTIFY_MARGIN)
            if proven is not None:
                self.counts["certified"] += 1
                self._prev = proven.assignment()
                return proven
            # not proven: bounded enumeration (QPs in increasing order of their lower bounds)
            t0 = time.perf_counter()
            best = best_by_enumeration(prob, lambda a: self._qp(prob, a), CLARABEL_CERTIFY_MARGIN, known=tried)
            spent += time.perf_counter() - t0
            if best is not None:
                self.counts["enumerated"] += 1
                self._prev = best.assignment()
                best.solver_time_s = spent
                best.extra.update(path="enumerated")
                return best
        self.counts["miqp"] += 1
        sol = self._solve_miqp(prob)
        sol.solver_time_s += spent
        sol.extra["path"] = "miqp"
        return sol

    def _qp(self, prob: TickProblem, assign: np.ndarray) -> Solution:
        """The QP of one assignment: the dual active-set method where it applies, Clarabel
        otherwise (``assignment_qp``)."""
        if self._dual is not None:
            sol = self._dual.solve(prob, assign)
            if sol is not None:
                sol.extra.pop("setup_s", None)
                return sol
        return solve_fixed_qp(prob, assign)

    def _solve_miqp(self, prob: TickProblem) -> Solution:
        """SCIP's branch and bound on (17), warm-started from the previous assignment's QP."""
        t_inc = 0.0
        try:
            if self._prev is not None:
                # incumbent: the convex QP of the previous tick's assignment, on a quarter of the
                # time limit; SCIP keeps its solution across freeTransform()
                self._settings("qp")
                self._update(prob, self._prev)
                self.model.setParam("limits/time", 0.25 * self.cfg.time_limit_s)
                self.model.optimize()
                t_inc = float(self.model.getSolvingTime())
            self._settings("miqp")  # presolve on, also without an incumbent (see the module docstring)
            self._update(prob, None)
            self.model.setParam("limits/time", max(self.cfg.time_limit_s - t_inc, 0.05 * self.cfg.time_limit_s))
            self.model.optimize()
        except Exception as exc:  # noqa: BLE001 - SCIP errors surface as generic exceptions
            return Solution(status="error", message=f"scip: {exc}")
        sol = self._result(prob)
        sol.solver_time_s += t_inc
        if sol.ok:
            self._prev = sol.assignment()
        return sol

    def _result(self, prob: TickProblem) -> Solution:
        m = self.model
        st = m.getStatus()
        t = float(m.getSolvingTime())
        if st in ("optimal", "gaplimit"):  # gaplimit: solved to the configured gap
            sol = m.getBestSol()
            assert sol is not None  # optimal / gaplimit: SCIP holds a solution
            u = np.array([[sol[v] for v in row] for row in self.u])
            d = np.array([[sol[v] for v in row] for row in self.d])
            al = np.array([[sol[v] for v in row] for row in self.al])
            al = np.round(al)
            # report (17a) at SCIP's point (its own value is in the epigraph variables t)
            return Solution(status="optimal", u=u, delta=d, alpha=al, objective=prob.objective(u, d, al),
                            solver_time_s=t, extra={"scip_objective": float(m.getObjVal())})
        if st == "infeasible":
            return Solution(status="infeasible", solver_time_s=t, message="scip: infeasible")
        if st in ("timelimit", "userinterrupt", "nodelimit"):
            return Solution(status="timeout", solver_time_s=t, message=f"scip: {st}")
        return Solution(status="error", solver_time_s=t, message=f"scip status {st}")
