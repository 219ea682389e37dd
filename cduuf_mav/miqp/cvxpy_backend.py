"""cvxpy backend: (17) as stated in cduuf_mav/miqp/rows.py, written in cvxpy, kept as the
cross-check (cvxpy's own canonicalisation and solver interfaces between the rows and a solver).

The translation, with cvxpy Parameters (DPP) so that each tick only sets parameter values: x
is one continuous vector with the alpha columns taken from a boolean vector; each block's
rows are ``R @ (v * (S @ x)) <= rhs`` with S selecting every entry's column, v the entries'
values and R summing them per row; bounds lb <= x <= ub; the objective
``sum_squares(sqrt(p) * x) + c @ x`` (squares only on the columns that can carry one). The QP of one assignment adds alpha == its constants.
cvxpy needs a MIQP-capable solver: GUROBI is tried first, SCIP (through cvxpy's own interface)
when gurobipy is missing or its size-limited licence refuses the canonicalised model (cvxpy adds
variables of its own); on SCIP (17d) is taken in its 1/kappa-scaled form.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp

from cduuf_mav.config import ControllerConfig
from cduuf_mav.miqp.problem import BackendUnavailable, Solution, TickProblem, assignment_to_alpha
from cduuf_mav.miqp.rows import Rows
from cduuf_mav.miqp.strategy import Capabilities

try:  # pragma: no cover - depends on the installation
    import cvxpy as cp

    _IMPORT_ERROR: str | None = None
except Exception as exc:  # noqa: BLE001
    cp = None  # type: ignore[assignment]
    _IMPORT_ERROR = f"cvxpy not importable: {exc}"

log = logging.getLogger(__name__)


class CvxpyBackend:
    """MIQP (17) stated in cvxpy; ``solver_used`` tells which MIQP solver cvxpy called."""

    name = "cvxpy"
    capabilities = Capabilities(independent=True)  # the cross-check: every answer its own
    builds = 0

    def __init__(self, config: ControllerConfig) -> None:
        if cp is None:
            raise BackendUnavailable(_IMPORT_ERROR or "cvxpy missing")
        solvers = [s for s in ("GUROBI", "SCIP") if s in cp.installed_solvers()]
        if not solvers:
            raise BackendUnavailable("cvxpy has no MIQP-capable solver (GUROBI or SCIP)")
        self.cfg = config
        self.solvers = solvers
        self.solver_used: str | None = None
        self._shape: tuple | None = None
        self._time_limit = config.time_limit_s
        self.builds = 0

    def _scaled(self, prob: TickProblem) -> bool:
        # (17d) scaled by 1/kappa (the same feasible set) also without ``scale_17d`` when SCIP
        # solves it: unscaled (coefficients kappa delta_max ~ 1e9), SCIP returned a worse
        # assignment as optimal with zero gap (2e-4 above the optimum on a literal 3 x 3)
        return bool(prob.scale_17d) or self.solvers[0] == "SCIP"

    def _build(self, prob: TickProblem, rows: Rows) -> None:
        idx = rows.index
        assert idx.alpha is not None
        n = rows.n
        al_cols = idx.alpha.ravel()
        other = np.setdiff1d(np.arange(n), al_cols)
        y = cp.Variable(other.size, name="x")
        alpha = cp.Variable(al_cols.size, boolean=True, name="alpha")
        # x = P_y y + P_a alpha (constant 0/1 matrices placing each part at its columns)
        place_y = sp.csr_matrix((np.ones(other.size), (other, np.arange(other.size))), shape=(n, other.size))
        place_a = sp.csr_matrix((np.ones(al_cols.size), (al_cols, np.arange(al_cols.size))), shape=(n, al_cols.size))
        x = place_y @ y + place_a @ alpha
        self.lb, self.ub = cp.Parameter(n, name="lb"), cp.Parameter(n, name="ub")
        # the squares: only the columns that can carry one (u, delta, s; never alpha), so that
        # cvxpy adds no auxiliary variables for the others (the size-limited licence counts them)
        self.quad = np.flatnonzero(rows.quad_unit > 0)
        pos = -np.ones(n, dtype=int)
        pos[other] = np.arange(other.size)
        assert np.all(pos[self.quad] >= 0)
        self.sqrt_p = cp.Parameter(self.quad.size, nonneg=True, name="sqrt_p")
        self.c = cp.Parameter(n, name="c")
        cons = [x >= self.lb, x <= self.ub]
        self.vals: dict[str, cp.Parameter] = {}
        self.rhs: dict[str, cp.Parameter] = {}
        for b in rows.blocks:
            if not b.n_rows:
                continue
            nnz = b.cols.size
            sel = sp.csr_matrix((np.ones(nnz), (np.arange(nnz), b.cols.ravel())), shape=(nnz, n))
            per_row = sp.csr_matrix((np.ones(nnz), (np.repeat(np.arange(b.n_rows), b.cols.shape[1]), np.arange(nnz))),
                                    shape=(b.n_rows, nnz))
            v, r = cp.Parameter(nnz, name=f"v{b.name}"), cp.Parameter(b.n_rows, name=f"rhs{b.name}")
            lhs = per_row @ cp.multiply(v, sel @ x)
            cons.append(lhs == r if b.equal else lhs <= r)
            self.vals[b.name], self.rhs[b.name] = v, r
        objective = cp.sum_squares(cp.multiply(self.sqrt_p, y[pos[self.quad]])) + self.c @ x
        self.main = cp.Problem(cp.Minimize(objective), cons)
        self.fix = cp.Parameter(al_cols.size, name="fixed_alpha")
        self.fixed = cp.Problem(cp.Minimize(objective), cons + [alpha == self.fix])
        self.x = x
        self._shape = self._shape_key(prob) + (self.solvers[0],)

    @staticmethod
    def _shape_key(prob: TickProblem) -> tuple:
        return (prob.n_a, prob.n_s, prob.n_pairs, prob.has_cap, prob.matched_slack_cap, prob.scale_17d,
                prob.kappa, prob.delta_max, prob.has_soft_cap, prob.has_corridor)

    def _options(self, solver: str) -> dict:
        cfg = self.cfg
        if solver == "GUROBI":
            return dict(FeasibilityTol=max(cfg.feasibility_tol, 1e-9), IntFeasTol=max(cfg.integrality_tol, 1e-9),
                        OptimalityTol=max(cfg.optimality_tol, 1e-9), MIPGap=cfg.mip_gap, MIPGapAbs=1e-10,
                        TimeLimit=self._time_limit, Threads=cfg.threads, Presolve=0, OutputFlag=0)
        return dict(scip_params={"numerics/feastol": max(cfg.feasibility_tol, 1e-8),
                                 "numerics/dualfeastol": max(cfg.optimality_tol, 1e-8),
                                 "limits/gap": max(cfg.mip_gap, 1e-5), "limits/absgap": 1e-7,
                                 "limits/time": self._time_limit})

    def solve_qp(self, prob: TickProblem, assign: np.ndarray) -> Solution:
        """The QP of ``assign``: (17) with alpha == its constants."""
        return self._solve(prob, np.asarray(assign, dtype=int))

    def solve_miqp(self, prob: TickProblem, deadline: float, start: np.ndarray | None) -> Solution:
        """(17) on cvxpy's MIQP solver, with the time left until ``deadline``."""
        return self._solve(prob, None, max(deadline - time.perf_counter(), 0.0))

    def _solve(self, prob: TickProblem, fixed_assignment: np.ndarray | None, time_limit: float | None = None) -> Solution:
        rows = prob.rows(scaled=self._scaled(prob))
        if self._shape != self._shape_key(prob) + (self.solvers[0],):  # rebuilt too when GUROBI gave way to SCIP
            self._build(prob, rows)
            self.builds += 1
        self.lb.value, self.ub.value = rows.lb, rows.ub
        self.sqrt_p.value = np.sqrt(rows.p[self.quad])
        self.c.value = rows.c
        for b in rows.blocks:
            if b.name in self.vals:
                self.vals[b.name].value = b.vals.ravel()
                self.rhs[b.name].value = b.rhs
        problem = self.main
        if fixed_assignment is not None:
            self.fix.value = assignment_to_alpha(fixed_assignment, prob.n_s).ravel()
            problem = self.fixed
        self._time_limit = self.cfg.time_limit_s if time_limit is None else time_limit
        last = ""
        for solver in list(self.solvers):
            try:
                problem.solve(solver=solver, **self._options(solver))
            except cp.error.SolverError as exc:
                last = f"cvxpy/{solver}: {exc}"
                if solver == "GUROBI" and len(self.solvers) > 1:
                    log.warning("cvxpy: GUROBI refused the model (%s); using SCIP from now on", exc)
                    self.solvers.remove("GUROBI")
                    return self._solve(prob, fixed_assignment, time_limit)  # restated for SCIP (scaled (17d))
                return Solution(status="error", message=last)
            except Exception as exc:  # noqa: BLE001
                return Solution(status="error", message=f"cvxpy/{solver}: {exc}")
            self.solver_used = solver
            t = float(problem.solver_stats.solve_time or 0.0) if problem.solver_stats else 0.0
            st = problem.status
            stats = problem.solver_stats.extra_stats if problem.solver_stats else None
            scip_status = stats.get("scip_status") if isinstance(stats, dict) else None
            if st == cp.OPTIMAL_INACCURATE and scip_status not in (None, "optimal", "gaplimit"):
                # cvxpy maps SCIP's time and node limits to "optimal_inaccurate": the best point
                # found, not proven optimal (seen 2x above the optimum at the time limit)
                return Solution(status="timeout", solver_time_s=t, message=f"cvxpy/{solver}: {scip_status}")
            if st in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and self.x.value is not None:
                u, d, al, _ = rows.split(np.asarray(self.x.value, dtype=float))
                assert al is not None
                return Solution(status="optimal", u=u, delta=np.maximum(d, 0.0), alpha=np.round(al),
                                objective=float(problem.value), solver_time_s=t, extra={"solver": solver})
            if st in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
                return Solution(status="infeasible", solver_time_s=t, message=f"cvxpy/{solver}: {st}")
            if st == cp.USER_LIMIT:
                return Solution(status="timeout", solver_time_s=t, message=f"cvxpy/{solver}: {st}")
            return Solution(status="error", solver_time_s=t, message=f"cvxpy/{solver}: {st}")
        return Solution(status="error", message=last or "cvxpy: no solver left")
