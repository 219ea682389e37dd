"""gurobipy backend: the MIQP (17) built once and updated in place every tick.

Per tick only coefficients, right-hand sides, bounds and objective coefficients change
(``chgCoeff``, ``RHS``, ``LB``/``UB``, ``Obj``); the quadratic objective is re-set only when the
compatibility M changes (a feature event). The model is rebuilt only when the fleet's shape
changes. Presolve, cuts and heuristics are off and one thread is used: on a model this small
they cost more than they save (paper/NOTES.md). Tolerances come from the configuration.
"""

from __future__ import annotations

import time

import numpy as np

from cduuf_mav.config import ControllerConfig
from cduuf_mav.miqp.problem import BackendUnavailable, Solution, TickProblem

try:  # pragma: no cover - depends on the installation
    import gurobipy as gp
    from gurobipy import GRB

    _IMPORT_ERROR: str | None = None
except Exception as exc:  # noqa: BLE001 - any import failure means "not available"
    gp = None  # type: ignore[assignment]
    GRB = None  # type: ignore[assignment]
    _IMPORT_ERROR = f"gurobipy not importable: {exc}"

_LICENCE_CODES = {10009, 10010}  # no licence / model too large for the size-limited licence


class GurobiBackend:
    """MIQP (17) on gurobipy; raises BackendUnavailable when gurobipy or its licence refuses."""

    name = "gurobi"

    def __init__(self, config: ControllerConfig) -> None:
        if gp is None:
            raise BackendUnavailable(_IMPORT_ERROR or "gurobipy missing")
        self.cfg = config
        self._shape: tuple | None = None
        self._m_key: bytes | None = None
        self._start: list[float] | None = None
        self.mip_start = True
        self.builds = 0
        try:
            self.env = gp.Env(empty=True)
            self.env.setParam("OutputFlag", 0)
            self.env.start()
        except gp.GurobiError as exc:  # pragma: no cover - licence problems
            raise BackendUnavailable(f"gurobipy environment refused: {exc}") from exc

    # ---- construction -------------------------------------------------------------------
    def _build(self, prob: TickProblem) -> None:
        cfg = self.cfg
        n_a, n_s, n_p = prob.n_a, prob.n_s, prob.n_pairs
        if getattr(self, "model", None) is not None:
            self.model.dispose()
        m = gp.Model("cduuf_17", env=self.env)
        for key, val in (
            ("OutputFlag", 0),
            ("Threads", cfg.threads),
            ("Presolve", 0),
            ("Cuts", 0),
            ("Heuristics", 0.0),
            ("FeasibilityTol", max(cfg.feasibility_tol, 1e-9)),
            ("IntFeasTol", max(cfg.integrality_tol, 1e-9)),
            ("OptimalityTol", max(cfg.optimality_tol, 1e-9)),
            ("MIPGap", cfg.mip_gap),
            ("MIPGapAbs", 1e-10),
            ("TimeLimit", cfg.time_limit_s),
        ):
            m.setParam(key, val)
        dm = prob.delta_max
        self.u = [[m.addVar(lb=-1.0, ub=1.0, name=f"u[{i},{a}]") for a in range(3)] for i in range(n_a)]
        self.d = [[m.addVar(lb=0.0, ub=dm, name=f"d[{i},{j}]") for j in range(n_s)] for i in range(n_a)]
        self.al = [[m.addVar(vtype=GRB.BINARY, name=f"a[{j},{i}]") for i in range(n_a)] for j in range(n_s)]
        self.u_flat = [v for row in self.u for v in row]
        self.al_flat = [v for row in self.al for v in row]  # (j, i) order
        self.d_flat = [v for row in self.d for v in row]
        self.x_flat = self.u_flat + self.d_flat + self.al_flat
        # (17b): b @ u_i - delta_ij <= rhs
        self.clf = [[m.addLConstr(gp.LinExpr([0.0] * 3, self.u[i]) - self.d[i][j], GRB.LESS_EQUAL, 0.0)
                     for j in range(n_s)] for i in range(n_a)]
        self.clf_flat = [c for row in self.clf for c in row]
        # (17c): g @ (u_i - u_k) <= rhs
        self.cbf = []
        for p in range(n_p):
            i, k = (int(x) for x in prob.cbf_pairs[p])
            expr = gp.LinExpr([0.0] * 6, self.u[i] + self.u[k])
            self.cbf.append(m.addLConstr(expr, GRB.LESS_EQUAL, 0.0))
        self.cbf_pairs = prob.cbf_pairs[:n_p].copy()
        # (17d)
        kap = prob.kappa
        for i in range(n_a):
            for j in range(n_s):
                for mm in range(n_s):
                    if mm == j:
                        continue
                    if prob.scale_17d:  # delta_ij - delta_im / kappa + dmax alpha_ji <= dmax
                        m.addLConstr(self.d[i][j] - self.d[i][mm] / kap + dm * self.al[j][i], GRB.LESS_EQUAL, dm)
                    else:  # kappa delta_ij - delta_im + kappa dmax alpha_ji <= kappa dmax
                        m.addLConstr(kap * self.d[i][j] - self.d[i][mm] + kap * dm * self.al[j][i],
                                     GRB.LESS_EQUAL, kap * dm)
        # (17d') matched-slack cap
        if prob.has_cap:
            for i in range(n_a):
                for j in range(n_s):
                    m.addLConstr(self.d[i][j] + dm * self.al[j][i], GRB.LESS_EQUAL, prob.matched_slack_cap + dm)
        # (17d'') priced matched slack s_i
        self.s = []
        if prob.has_soft_cap:
            self.s = [m.addVar(lb=0.0, ub=dm, name=f"s[{i}]") for i in range(n_a)]
            for i in range(n_a):
                for j in range(n_s):
                    m.addLConstr(self.d[i][j] - self.s[i] + dm * self.al[j][i], GRB.LESS_EQUAL, dm)
        # (17e), (17f)
        self.assign_rows = [m.addLConstr(gp.quicksum(self.al[j][i] for j in range(n_s)), GRB.EQUAL, 1.0)
                            for i in range(n_a)]
        for j in range(n_s):
            m.addLConstr(gp.quicksum(self.al[j][i] for i in range(n_a)), GRB.LESS_EQUAL, 1.0)
        # flat (row, var) lists for the per-tick coefficient updates, in clf_b / cbf_g order
        self._clf_cv_c = [self.clf[i][j] for i in range(n_a) for j in range(n_s) for _ in range(3)]
        self._clf_cv_v = [self.u[i][a] for i in range(n_a) for j in range(n_s) for a in range(3)]
        self._cbf_cv_c = [c for c in self.cbf for _ in range(6)]
        self._cbf_cv_v = [v for p in range(n_p) for v in self.u[int(prob.cbf_pairs[p, 0])] + self.u[int(prob.cbf_pairs[p, 1])]]
        m.update()
        self.model = m
        self._shape = self._shape_key(prob)
        self._m_key = None
        self._start = None
        self._last_ctl = None
        self._last_alpha_ub = None
        self._alpha_dirty = True
        self.builds += 1

    @staticmethod
    def _shape_key(prob: TickProblem) -> tuple:
        return (prob.n_a, prob.n_s, prob.n_pairs, prob.has_cap, prob.matched_slack_cap, prob.scale_17d,
                prob.kappa, prob.delta_max, prob.has_soft_cap)

    # ---- per-tick update -----------------------------------------------------------------
    def _update(self, prob: TickProblem) -> None:
        m = self.model
        n_a, n_s = prob.n_a, prob.n_s
        lb, ub = prob.u_bounds()
        m.setAttr("LB", self.u_flat, lb.ravel().tolist())
        m.setAttr("UB", self.u_flat, ub.ravel().tolist())
        # gurobipy has no batched chgCoeff: one flat loop over precomputed (row, var) pairs
        chg = m.chgCoeff
        for c, v, val in zip(self._clf_cv_c, self._clf_cv_v, prob.clf_b.ravel().tolist()):
            chg(c, v, val)
        m.setAttr("RHS", self.clf_flat, prob.clf_rhs.ravel().tolist())
        if self.cbf:
            g = prob.cbf_g[: len(self.cbf)]
            vals = np.concatenate([g, -g], axis=1).ravel().tolist()  # (p, [u_i; u_k]) order
            for c, v, val in zip(self._cbf_cv_c, self._cbf_cv_v, vals):
                chg(c, v, val)
        if self.cbf:
            m.setAttr("RHS", self.cbf, prob.cbf_rhs[: len(self.cbf)].tolist())
        # rarely changing attributes are set only when they change (or after a fixed-alpha solve)
        ctl = prob.controlled.astype(float)
        if self._last_ctl is None or not np.array_equal(ctl, self._last_ctl):
            m.setAttr("RHS", self.assign_rows, ctl.tolist())
            self._last_ctl = ctl
        alpha_ub = np.repeat(prob.available.astype(float), n_a)  # (j, i) order
        if prob.forbid is not None:
            alpha_ub = alpha_ub * ~np.asarray(prob.forbid, dtype=bool).ravel()
        if self._alpha_dirty or self._last_alpha_ub is None or not np.array_equal(alpha_ub, self._last_alpha_ub):
            m.setAttr("LB", self.al_flat, [0.0] * len(self.al_flat))
            m.setAttr("UB", self.al_flat, alpha_ub.tolist())
            self._last_alpha_ub = alpha_ub
            self._alpha_dirty = False
        key = np.asarray(prob.m, dtype=np.int8).tobytes() + np.float64([prob.c_assign, prob.l_slack, prob.w_match]).tobytes()
        if key != self._m_key:
            obj = gp.QuadExpr()
            for i in range(n_a):
                obj.addTerms([1.0] * 3, self.u[i], self.u[i])
                for j in range(n_s):
                    if prob.m[j, i]:
                        obj.addTerms(prob.l_slack, self.d[i][j], self.d[i][j])
                    else:
                        obj.addTerms(prob.c_assign, self.al[j][i])
                if self.s:
                    obj.addTerms(prob.w_match, self.s[i], self.s[i])
            m.setObjective(obj, GRB.MINIMIZE)
            self._m_key = key

    # ---- solve ------------------------------------------------------------------------------
    def solve(self, prob: TickProblem, fixed_assignment: np.ndarray | None = None) -> Solution:
        """Solve (17); with ``fixed_assignment`` ((n_a,) USV index per UAV, -1 none) alpha is
        fixed and the model is the convex QP of that assignment."""
        if self._shape != self._shape_key(prob):
            self._build(prob)
        t0 = time.perf_counter()
        self._update(prob)
        m = self.model
        if fixed_assignment is not None:
            fix = np.zeros((prob.n_s, prob.n_a))
            for i, j in enumerate(fixed_assignment):
                if j >= 0:
                    fix[j, i] = 1.0
            vals = fix.ravel().tolist()
            m.setAttr("LB", self.al_flat, vals)
            m.setAttr("UB", self.al_flat, vals)
            self._alpha_dirty = True  # the next tick restores the bounds
        elif self._start is not None:  # MIP start: the previous tick's assignment
            m.setAttr("Start", self.al_flat, self._start)
        t_upd = time.perf_counter() - t0
        try:
            m.optimize()
        except gp.GurobiError as exc:
            if exc.errno in _LICENCE_CODES:
                raise BackendUnavailable(f"gurobipy licence refuses the model: {exc}") from exc
            return Solution(status="error", message=f"gurobi: {exc}")
        runtime = float(m.Runtime)
        st = m.Status
        extra = {"update_s": t_upd}
        if st == GRB.OPTIMAL:
            x = np.array(m.getAttr("X", self.x_flat))  # one call: u, delta, alpha
            n_u, n_d = 3 * prob.n_a, prob.n_a * prob.n_s
            u = x[:n_u].reshape(prob.n_a, 3)
            d = x[n_u:n_u + n_d].reshape(prob.n_a, prob.n_s)
            al = x[n_u + n_d:].reshape(prob.n_s, prob.n_a)
            if fixed_assignment is None and self.mip_start:
                self._start = np.round(al).ravel().tolist()
            return Solution(status="optimal", u=u, delta=d, alpha=np.round(al), objective=float(m.ObjVal),
                            solver_time_s=runtime, extra=extra)
        if st in (GRB.INFEASIBLE, GRB.INF_OR_UNBD):
            return Solution(status="infeasible", solver_time_s=runtime, message="gurobi: infeasible", extra=extra)
        if st == GRB.TIME_LIMIT:
            return Solution(status="timeout", solver_time_s=runtime, message="gurobi: time limit", extra=extra)
        return Solution(status="error", solver_time_s=runtime, message=f"gurobi status {st}", extra=extra)

    def close(self) -> None:
        if getattr(self, "model", None) is not None:
            self.model.dispose()
            self.model = None
        self.env.dispose()
