"""PySCIPOpt backend: (17) as stated in cduuf_mav/miqp/rows.py, licence-free. Its branch and
bound is slow, so the strategy (cduuf_mav/miqp/strategy.py) tries the certified shortcut and
bounded enumeration first (``enumerate_first``); its QPs (``solve_qp``) are Clarabel's
(cduuf_mav/miqp/fixed_qp.py) where the dual active-set method does not apply.

The translation (``solve_miqp``): one SCIP variable per column of x, one linear constraint per
row. Each tick the transformed problem is freed and the tick's entries, right-hand sides and
bounds are changed in place (``chgCoefLinear``, ``chgRhs``, ``chgVarLb``/``chgVarUb``). SCIP
takes a linear objective, so each variable with a square in (17a) gets an epigraph variable
t >= (c x)^2 in objective units (c = 1, sqrt(l), sqrt(w_match): ``Rows.quad_unit``) and the
objective is linear in t and alpha; a change of M changes objective coefficients only. s_i is bounded by dmax / kappa (exact: (17d) bounds the
matched slack by that). Per tick, when the strategy passes a start assignment, its convex QP is solved
first (a quarter of the time limit, presolve off: on some ticks presolve alone ran past the
limit) and SCIP keeps that point across ``freeTransform()`` as the incumbent. The MIQP is
always solved with presolve on and heuristics and separators off, with or without that
incumbent: with presolve off (as it was without a previous assignment) SCIP stopped at wrong
"optimal" values, 0.1-5 % above the optimum with its dual bound equal to them, on about one
random instance in 40 of the default profile and more of the literal one, and was 3-25x slower
(tests/test_miqp_backends.py::test_scip_branch_and_bound_equals_brute_force). The rows are
taken in equivalent well-scaled forms: (17d) scaled by 1/kappa (``TickProblem.rows(scaled=True)``)
and (17c)'s right side capped where it cannot bind, whatever ``scale_17d`` and ``cbf_rhs_clip``
say; hard compatibility is alpha's upper bounds, as in the rows.
Feasibility and integrality tolerances are the configuration's (tight by default, so SCIP and
gurobi agree; at SCIP's defaults its answers can break the big-M rows (17d) by up to 1e-2,
docs/controller.md)."""

from __future__ import annotations

import time

import numpy as np

from cduuf_mav.config import ControllerConfig
from cduuf_mav.miqp.fixed_qp import solve_fixed_qp
from cduuf_mav.miqp.problem import BackendUnavailable, Solution, TickProblem
from cduuf_mav.miqp.rows import TICK_ENTRIES, Rows
from cduuf_mav.miqp.strategy import BackendBase, Capabilities

# the certified shortcut's margin on Clarabel's QP value (relative): its (17a) value at the
# polished point matches gurobi's to ~4e-7 (measured), so 1e-5 leaves a factor 25
CLARABEL_CERTIFY_MARGIN = 1e-5

try:  # pragma: no cover - depends on the installation
    import pyscipopt as scip

    _IMPORT_ERROR: str | None = None
except Exception as exc:  # noqa: BLE001
    scip = None  # type: ignore[assignment]
    _IMPORT_ERROR = f"pyscipopt not importable: {exc}"


class ScipBackend(BackendBase):
    """(17) on SCIP through PySCIPOpt; QPs on Clarabel."""

    name = "scip"
    capabilities = Capabilities(certify_margin=CLARABEL_CERTIFY_MARGIN, enumerate_first=True)

    def __init__(self, config: ControllerConfig) -> None:
        if scip is None:
            raise BackendUnavailable(_IMPORT_ERROR or "pyscipopt missing")
        self.cfg = config
        self._shape: tuple | None = None
        self._obj_key: bytes | None = None
        self.model: scip.Model = None  # type: ignore[assignment]  # built by _build() before any use
        self.builds = 0

    def _build(self, prob: TickProblem, rows: Rows) -> None:
        cfg = self.cfg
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
        idx = rows.index
        ub = rows.ub.copy()
        # s_i is only ever pushed up to the matched slack, which (17d) bounds by dmax / kappa when
        # there are two USVs or more: that bound is exact and keeps w s^2 O(1e4), not O(1e14)
        if prob.n_s >= 2:
            ub[idx.s] = prob.delta_max / prob.kappa
        is_bin = rows.binary
        self.x = [m.addVar(vtype="B") if is_bin[k] else m.addVar(lb=float(rows.lb[k]), ub=float(ub[k]))
                  for k in range(rows.n)]
        x = self.x
        # separable epigraphs t >= (c x)^2 (one per quadratic variable): SCIP's tangent cuts on
        # univariate squares close the gap far faster than one cut family on a sum of squares;
        # c = sqrt(quad_unit) so that t is in objective units (the feasibility tolerance of the
        # heavily priced matched slack's epigraph is then not multiplied by w = 1e6)
        self.t: dict[int, object] = {}
        for k in np.flatnonzero(rows.quad_unit > 0):
            t = m.addVar(lb=0.0, ub=None)
            unit = float(rows.quad_unit[k])
            v = x[k] if unit == 1.0 else float(np.sqrt(unit)) * x[k]
            m.addCons(v * v <= t)
            self.t[int(k)] = t
        self.constrs: dict[str, list] = {}
        for b in rows.blocks:
            vals = b.vals.copy()
            tick = TICK_ENTRIES.get(b.name)
            if tick is not None:
                vals[:, tick] = 0.0
            cs = []
            for r in range(b.n_rows):
                expr = scip.quicksum(float(a) * x[k] for a, k in zip(vals[r], b.cols[r]))
                cs.append(m.addCons(expr == float(b.rhs[r]) if b.equal else expr <= float(b.rhs[r])))
            self.constrs[b.name] = cs
        self.model = m
        self._obj_key = None
        self._shape = self._shape_key(prob)
        self.builds += 1

    @staticmethod
    def _shape_key(prob: TickProblem) -> tuple:
        return (prob.n_a, prob.n_s, prob.n_pairs, prob.has_cap, prob.matched_slack_cap, prob.scale_17d,
                prob.kappa, prob.delta_max, prob.has_soft_cap, prob.has_corridor, prob.w_match, prob.l_slack)

    def _update(self, rows: Rows, fixed: np.ndarray | None) -> None:
        m = self.model
        m.freeTransform()
        x, idx = self.x, rows.index
        for k in idx.u.ravel():
            m.chgVarLb(x[k], float(rows.lb[k]))
            m.chgVarUb(x[k], float(rows.ub[k]))
        for b in rows.blocks:
            tick = TICK_ENTRIES.get(b.name)
            cs = self.constrs[b.name]
            if tick is not None:
                for r, c in enumerate(cs):
                    for k, a in zip(b.cols[r, tick], b.vals[r, tick]):
                        m.chgCoefLinear(c, x[k], float(a))
            if b.name in ("17b", "17i"):
                for r, c in enumerate(cs):
                    m.chgRhs(c, float(b.rhs[r]))
            elif b.name == "17c":
                # (17c)'s right side capped at the row's maximum over the u box plus 1 (the row
                # cannot bind above it: the same feasible set, what ``cbf_rhs_clip`` does): right
                # sides ~1e9 (eps h^3, the literal profile) made SCIP's branch and bound, then
                # without presolve, stop at a wrong "optimal" value, 0.1 % above the optimum
                lo, hi = rows.lb[b.cols], rows.ub[b.cols]
                top = np.maximum(b.vals * lo, b.vals * hi).sum(axis=1)
                rhs = np.minimum(b.rhs, top + 1.0)
                for r, c in enumerate(cs):
                    m.chgRhs(c, float(rhs[r]))
            elif b.name == "17e":
                for r, c in enumerate(cs):
                    m.chgLhs(c, float(b.rhs[r]))
                    m.chgRhs(c, float(b.rhs[r]))
        # alpha's bounds: the rows' (0 for an unavailable USV and a forbidden pair: hard
        # compatibility), or the constants of ``fixed``
        assert idx.alpha is not None
        n_s, n_a = idx.alpha.shape
        for j in range(n_s):
            for i in range(n_a):
                k = idx.alpha[j, i]
                if fixed is not None:
                    v = 1.0 if fixed[i] == j else 0.0
                    m.chgVarLb(x[k], v)
                    m.chgVarUb(x[k], v)
                else:
                    m.chgVarLb(x[k], 0.0)
                    m.chgVarUb(x[k], float(rows.ub[k]))
        key = rows.p.tobytes() + rows.c.tobytes()
        if key != self._obj_key:
            obj = scip.quicksum(t for k, t in self.t.items() if rows.p[k] > 0)
            obj += scip.quicksum(float(rows.c[k]) * x[k] for k in idx.alpha.ravel() if rows.c[k] != 0)
            m.setObjective(obj, "minimize")
            self._obj_key = key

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

    def solve_qp(self, prob: TickProblem, assign: np.ndarray) -> Solution:
        """The QP of one assignment on Clarabel (SCIP needs seconds to prove these QPs optimal on
        5 x 6)."""
        return solve_fixed_qp(prob, assign)

    def solve_miqp(self, prob: TickProblem, deadline: float, start: np.ndarray | None) -> Solution:
        """SCIP's branch and bound on (17) until ``deadline``, warm-started from ``start``'s QP."""
        limit = max(deadline - time.perf_counter(), 0.0)  # taken before the model is built or updated
        rows = prob.rows(scaled=True)
        if self._shape != self._shape_key(prob):
            self._build(prob, rows)
        t_inc = 0.0
        try:
            if start is not None:
                # incumbent: the convex QP of the start assignment, on a quarter of the time
                # left; SCIP keeps its solution across freeTransform()
                self._settings("qp")
                self._update(rows, np.asarray(start, dtype=int))
                self.model.setParam("limits/time", 0.25 * limit)
                self.model.optimize()
                t_inc = float(self.model.getSolvingTime())
            self._settings("miqp")  # presolve on, also without an incumbent (see the module docstring)
            self._update(rows, None)
            self.model.setParam("limits/time", max(limit - t_inc, 0.05 * limit))
            self.model.optimize()
        except Exception as exc:  # noqa: BLE001 - SCIP errors surface as generic exceptions
            return Solution(status="error", message=f"scip: {exc}")
        sol = self._result(prob, rows)
        sol.solver_time_s += t_inc
        return sol

    def _result(self, prob: TickProblem, rows: Rows) -> Solution:
        m = self.model
        st = m.getStatus()
        t = float(m.getSolvingTime())
        if st in ("optimal", "gaplimit"):  # gaplimit: solved to the configured gap
            best = m.getBestSol()
            assert best is not None  # optimal / gaplimit: SCIP holds a solution
            x = np.array([best[v] for v in self.x])
            u, d, al, _ = rows.split(x)
            assert al is not None
            al = np.round(al)
            # report (17a) at SCIP's point (its own value is in the epigraph variables t)
            return Solution(status="optimal", u=u, delta=d, alpha=al, objective=prob.objective(u, d, al),
                            solver_time_s=t, extra={"scip_objective": float(m.getObjVal())})
        if st == "infeasible":
            return Solution(status="infeasible", solver_time_s=t, message="scip: infeasible")
        if st in ("timelimit", "userinterrupt", "nodelimit"):
            return Solution(status="timeout", solver_time_s=t, message=f"scip: {st}")
        return Solution(status="error", solver_time_s=t, message=f"scip status {st}")
