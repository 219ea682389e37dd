"""cvxpy backend: a readable statement of the MIQP (17), kept as the cross-check.

The problem is written once with cvxpy Parameters (DPP), so each tick only sets parameter
values. cvxpy needs a MIQP-capable solver: GUROBI is tried first, SCIP (through cvxpy's own
interface) when gurobipy is missing or its size-limited licence refuses the canonicalised
model (cvxpy adds variables of its own).
"""

from __future__ import annotations

import logging

import numpy as np

from cduuf_mav.config import ControllerConfig
from cduuf_mav.miqp.problem import BackendUnavailable, Solution, TickProblem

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

    def _build(self, prob: TickProblem) -> None:
        n_a, n_s, n_p = prob.n_a, prob.n_s, prob.n_pairs
        dm, kap = prob.delta_max, prob.kappa
        u = cp.Variable((n_a, 3), name="u")
        delta = cp.Variable((n_a, n_s), nonneg=True, name="delta")
        alpha = cp.Variable((n_s, n_a), boolean=True, name="alpha")
        self.B = [cp.Parameter((n_s, 3), name=f"b{i}") for i in range(n_a)]
        self.clf_rhs = cp.Parameter((n_a, n_s), name="clf_rhs")
        self.ub = cp.Parameter((n_a, 3), name="u_ub")
        self.lb = cp.Parameter((n_a, 3), name="u_lb")
        self.ctl = cp.Parameter(n_a, name="controlled")
        self.avail = cp.Parameter((n_s, n_a), nonneg=True, name="available")
        self.pi = cp.Parameter((n_s, n_a), nonneg=True, name="pi")
        self.sqrt_m = cp.Parameter((n_a, n_s), nonneg=True, name="sqrt_lM")
        cons = [
            u <= self.ub,  # (17g), and the surface barrier's bound on u_z
            u >= self.lb,
            delta <= dm,  # (17h)
            cp.sum(alpha, axis=0) == self.ctl,  # (17e)
            cp.sum(alpha, axis=1) <= 1,  # (17f)
            alpha <= self.avail,
        ]
        for i in range(n_a):  # (17b)
            cons.append(self.B[i] @ u[i] - delta[i] <= self.clf_rhs[i])
        if n_p:  # (17c)
            dmat = np.zeros((n_p, n_a))
            dmat[np.arange(n_p), prob.cbf_pairs[:n_p, 0]] = 1.0
            dmat[np.arange(n_p), prob.cbf_pairs[:n_p, 1]] = -1.0
            self.G = cp.Parameter((n_p, 3), name="g")
            self.cbf_rhs = cp.Parameter(n_p, name="cbf_rhs")
            cons.append(cp.sum(cp.multiply(self.G, dmat @ u), axis=1) <= self.cbf_rhs)
        # (17d); scaled by 1/kappa (the same feasible set) also without ``scale_17d`` when SCIP
        # solves it: unscaled (coefficients kappa delta_max ~ 1e9), SCIP returned a worse
        # assignment as optimal with zero gap (2e-4 above the optimum on a literal 3 x 3)
        scaled = prob.scale_17d or self.solvers[0] == "SCIP"
        for j in range(n_s):
            for m in range(n_s):
                if m == j:
                    continue
                if scaled:
                    cons.append(delta[:, m] / kap >= delta[:, j] - dm * (1 - alpha[j, :]))
                else:
                    cons.append(delta[:, m] >= kap * (delta[:, j] - dm * (1 - alpha[j, :])))
        if prob.has_cap:  # (17d')
            cons.append(delta <= prob.matched_slack_cap + dm * (1 - alpha.T))
        objective = prob.c_assign * cp.sum(cp.multiply(self.pi, alpha)) + cp.sum_squares(u) \
            + cp.sum_squares(cp.multiply(self.sqrt_m, delta))  # (17a)
        if prob.has_soft_cap:  # (17d'')
            s = cp.Variable(n_a, nonneg=True, name="s")
            cons += [s <= dm] + [delta[:, j] <= s + dm * (1 - alpha[j, :]) for j in range(n_s)]
            objective = objective + prob.w_match * cp.sum_squares(s)
        self.main = cp.Problem(cp.Minimize(objective), cons)
        self.fix = cp.Parameter((n_s, n_a), name="fixed_alpha")
        self.fixed = cp.Problem(cp.Minimize(objective), cons + [alpha == self.fix])
        self.vars = (u, delta, alpha)
        self._shape = self._shape_key(prob) + (self.solvers[0],)

    @staticmethod
    def _shape_key(prob: TickProblem) -> tuple:
        return (prob.n_a, prob.n_s, prob.n_pairs, prob.has_cap, prob.matched_slack_cap, prob.scale_17d,
                prob.kappa, prob.delta_max, prob.has_soft_cap, prob.c_assign, prob.w_match)

    def _options(self, solver: str) -> dict:
        cfg = self.cfg
        if solver == "GUROBI":
            return dict(FeasibilityTol=max(cfg.feasibility_tol, 1e-9), IntFeasTol=max(cfg.integrality_tol, 1e-9),
                        OptimalityTol=max(cfg.optimality_tol, 1e-9), MIPGap=cfg.mip_gap, MIPGapAbs=1e-10,
                        TimeLimit=cfg.time_limit_s, Threads=cfg.threads, Presolve=0, OutputFlag=0)
        return dict(scip_params={"numerics/feastol": max(cfg.feasibility_tol, 1e-8),
                                 "numerics/dualfeastol": max(cfg.optimality_tol, 1e-8),
                                 "limits/gap": max(cfg.mip_gap, 1e-5), "limits/absgap": 1e-7,
                                 "limits/time": cfg.time_limit_s})

    def solve(self, prob: TickProblem, fixed_assignment: np.ndarray | None = None) -> Solution:
        """Solve (17), or the fixed-assignment QP when ``fixed_assignment`` is given."""
        if self._shape != self._shape_key(prob) + (self.solvers[0],):  # rebuilt too when GUROBI gave way to SCIP
            self._build(prob)
        for i in range(prob.n_a):
            self.B[i].value = prob.clf_b[i]
        self.clf_rhs.value = prob.clf_rhs
        self.lb.value, self.ub.value = prob.u_bounds()
        self.ctl.value = prob.controlled.astype(float)
        avail = np.repeat(prob.available.astype(float)[:, None], prob.n_a, axis=1)
        if prob.forbid is not None:
            avail = avail * ~np.asarray(prob.forbid, dtype=bool)
        self.avail.value = avail
        self.pi.value = prob.pi.astype(float)
        self.sqrt_m.value = np.sqrt(prob.l_slack * prob.m.T.astype(float))
        if prob.n_pairs:
            self.G.value = prob.cbf_g[: prob.n_pairs]
            self.cbf_rhs.value = prob.cbf_rhs[: prob.n_pairs]
        problem = self.main
        if fixed_assignment is not None:
            fix = np.zeros((prob.n_s, prob.n_a))
            for i, j in enumerate(fixed_assignment):
                if j >= 0:
                    fix[j, i] = 1.0
            self.fix.value = fix
            problem = self.fixed
        last = ""
        for solver in list(self.solvers):
            try:
                problem.solve(solver=solver, **self._options(solver))
            except cp.error.SolverError as exc:
                last = f"cvxpy/{solver}: {exc}"
                if solver == "GUROBI" and len(self.solvers) > 1:
                    log.warning("cvxpy: GUROBI refused the model (%s); using SCIP from now on", exc)
                    self.solvers.remove("GUROBI")
                    return self.solve(prob, fixed_assignment)  # restated for SCIP (scaled (17d))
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
            if st in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and self.vars[0].value is not None:
                u, d, al = (np.asarray(v.value, dtype=float) for v in self.vars)
                return Solution(status="optimal", u=u, delta=np.maximum(d, 0.0), alpha=np.round(al),
                                objective=float(problem.value), solver_time_s=t, extra={"solver": solver})
            if st in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
                return Solution(status="infeasible", solver_time_s=t, message=f"cvxpy/{solver}: {st}")
            if st == cp.USER_LIMIT:
                return Solution(status="timeout", solver_time_s=t, message=f"cvxpy/{solver}: {st}")
            return Solution(status="error", solver_time_s=t, message=f"cvxpy/{solver}: {st}")
        return Solution(status="error", message=last or "cvxpy: no solver left")
