"""gurobipy backend: the MIQP (17) built once and updated in place every tick.

Per tick only coefficients, right-hand sides, bounds and objective coefficients change
(``chgCoeff``, ``RHS``, ``LB``/``UB``, ``Obj``); the quadratic objective is re-set only when the
compatibility M changes (a feature event). A model is rebuilt only when the fleet's shape
changes. Presolve, cuts and heuristics are off and one thread is used: on a model this small
they cost more than they save (docs/controller.md). Tolerances come from the configuration.

Two kinds of model of the same rows are kept:

- the MIQP (alpha binary), solved by branch and bound;
- the convex QP of one assignment (alpha the constants of that assignment, so only the matched
  pairs' (17d), (17d'), (17d'') rows remain: the others are implied by the bounds), solved by
  dual simplex; one per recent assignment (``FIXED_MODELS_KEPT``). It answers
  ``fixed_assignment`` solves (the controller's switch checks) and, with ``certify_assignment``
  on, every tick first: the QP of the previous optimal assignment A is solved and A is
  returned without branch and bound when its value is below the lower bound of every other
  assignment (cduuf_mav/miqp/bounds.py) by the relative margin ``CERTIFY_MARGIN``. That is a
  proof of optimality, so the answer is the MIQP's own (same assignment; same u to the solver's
  accuracy, u being unique as |u|^2 is strictly convex); otherwise the MIQP is solved as before.
  ``Solution.extra["path"]`` says which ("certified" / "miqp" / "fixed"); ``solver_time_s``
  of a tick counts the bounds, the QP and (if needed) the MIQP.

Every solve starts cold (``Model.reset``), so an answer depends on its tick's numbers only, not
on the ticks before: a replay in chunks equals a sequential one.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from typing import Any

import numpy as np

from cduuf_mav.config import ControllerConfig
from cduuf_mav.miqp.bounds import assignment_lower_bounds, certify, proves_optimal
from cduuf_mav.miqp.dual_qp import DualQPs
from cduuf_mav.miqp.problem import BackendUnavailable, Solution, TickProblem, assignment_to_alpha

try:  # pragma: no cover - depends on the installation
    import gurobipy as gp
    from gurobipy import GRB

    _IMPORT_ERROR: str | None = None
except Exception as exc:  # noqa: BLE001 - any import failure means "not available"
    gp = None  # type: ignore[assignment]
    GRB = None  # type: ignore[assignment, misc]
    _IMPORT_ERROR = f"gurobipy not importable: {exc}"

_LICENCE_CODES = {10009, 10010}  # no licence / model too large for the size-limited licence
# an assignment is certified when its QP value <= (every other assignment's lower bound) minus
# this share of (1 + |value|): far above the solvers' 1e-9 tolerances, so that the MIQP (MIPGap
# 1e-9) could not have returned another assignment either
CERTIFY_MARGIN = 1e-6
FIXED_MODELS_KEPT = 4  # QP models of recent assignments (incumbent, switch checks) kept built


def _shape_key(prob: TickProblem) -> tuple:
    return (prob.n_a, prob.n_s, prob.n_pairs, prob.has_cap, prob.matched_slack_cap, prob.scale_17d,
            prob.kappa, prob.delta_max, prob.has_soft_cap)


class _Formulation:
    """One gurobipy model of (17) for one fleet shape; ``binary`` False: alpha continuous."""

    def __init__(self, env, cfg: ControllerConfig, prob: TickProblem, assign: np.ndarray | None = None) -> None:
        n_a, n_s, n_p = prob.n_a, prob.n_s, prob.n_pairs
        binary = assign is None
        self.assign = None if binary else np.asarray(assign, dtype=int).copy()
        m = gp.Model("cduuf_17" if binary else "cduuf_17_fixed", env=env)
        params = [("OutputFlag", 0), ("Threads", cfg.threads), ("Presolve", 0),
                  ("FeasibilityTol", max(cfg.feasibility_tol, 1e-9)), ("OptimalityTol", max(cfg.optimality_tol, 1e-9)),
                  ("TimeLimit", cfg.time_limit_s)]
        if binary:
            params += [("Cuts", 0), ("Heuristics", 0.0), ("IntFeasTol", max(cfg.integrality_tol, 1e-9)),
                       ("MIPGap", cfg.mip_gap), ("MIPGapAbs", 1e-10)]
        else:
            params += [("Method", 1)]  # dual simplex: warm from the last basis (barrier is ~20x slower here)
        for key, val in params:
            m.setParam(key, val)
        dm = prob.delta_max
        self.u = [[m.addVar(lb=-1.0, ub=1.0, name=f"u[{i},{a}]") for a in range(3)] for i in range(n_a)]
        self.d = [[m.addVar(lb=0.0, ub=dm, name=f"d[{i},{j}]") for j in range(n_s)] for i in range(n_a)]
        # alpha: binary variables, or (fixed assignment) the constants 0/1 of ``assign``
        self.al: list[list[Any]]  # gp.Var (binary), or the constants 0.0 / 1.0 (fixed assignment)
        if binary:
            self.al = [[m.addVar(vtype=GRB.BINARY, name=f"a[{j},{i}]") for i in range(n_a)] for j in range(n_s)]
        else:
            assert self.assign is not None
            fixed = assignment_to_alpha(self.assign, n_s)
            self.al = [[float(fixed[j, i]) for i in range(n_a)] for j in range(n_s)]
        self.u_flat = [v for row in self.u for v in row]
        self.al_flat = [v for row in self.al for v in row] if binary else []  # (j, i) order
        self.d_flat = [v for row in self.d for v in row]
        self.x_flat = self.u_flat + self.d_flat + self.al_flat

        def matched(i: int, j: int) -> bool:  # does the (17d) family of (i, j) bind here?
            return self.assign is None or self.assign[i] == j  # None: binary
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
        # (17d)
        kap = prob.kappa
        # with a fixed assignment only the matched pairs' rows are kept: the others read
        # "<= delta_max", implied by the bounds (0 <= delta <= delta_max)
        for i in range(n_a):
            for j in range(n_s):
                for mm in range(n_s):
                    if mm == j or not matched(i, j):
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
                    if matched(i, j):
                        m.addLConstr(self.d[i][j] + dm * self.al[j][i], GRB.LESS_EQUAL, prob.matched_slack_cap + dm)
        # (17d'') priced matched slack s_i
        self.s = []
        if prob.has_soft_cap:
            self.s = [m.addVar(lb=0.0, ub=dm, name=f"s[{i}]") for i in range(n_a)]
            for i in range(n_a):
                for j in range(n_s):
                    if matched(i, j):
                        m.addLConstr(self.d[i][j] - self.s[i] + dm * self.al[j][i], GRB.LESS_EQUAL, dm)
        # (17e), (17f): only with alpha variables
        self.assign_rows = []
        if binary:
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
        self._m_key: bytes | None = None
        self._last_ctl: np.ndarray | None = None
        self._last_alpha: tuple[np.ndarray, np.ndarray] | None = None
        self.last_prob: TickProblem | None = None  # the numbers the model holds

    def update(self, prob: TickProblem) -> None:
        """Load the tick's numbers (everything but alpha's bounds, see ``set_alpha_bounds``)."""
        self.last_prob = prob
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
            m.setAttr("RHS", self.cbf, prob.cbf_rhs[: len(self.cbf)].tolist())
        # rarely changing attributes are set only when they change
        ctl = prob.controlled.astype(float)
        if self.assign_rows and (self._last_ctl is None or not np.array_equal(ctl, self._last_ctl)):
            m.setAttr("RHS", self.assign_rows, ctl.tolist())
            self._last_ctl = ctl
        key = np.asarray(prob.m, dtype=np.int8).tobytes() + np.array([prob.c_assign, prob.l_slack, prob.w_match], dtype=np.float64).tobytes()
        if key != self._m_key:
            obj = gp.QuadExpr()
            for i in range(n_a):
                obj.addTerms([1.0] * 3, self.u[i], self.u[i])
                for j in range(n_s):
                    if prob.m[j, i]:
                        obj.addTerms(prob.l_slack, self.d[i][j], self.d[i][j])
                    elif self.al_flat:
                        obj.addTerms(prob.c_assign, self.al[j][i])
                    else:  # fixed alpha: C pi alpha is a constant
                        obj.addConstant(prob.c_assign * self.al[j][i])
                if self.s:
                    obj.addTerms(prob.w_match, self.s[i], self.s[i])
            m.setObjective(obj, GRB.MINIMIZE)
            self._m_key = key

    def set_alpha_bounds(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """alpha's bounds, (n_s * n_a,) in (j, i) order; set only when they change."""
        if self._last_alpha is not None and np.array_equal(lo, self._last_alpha[0]) and np.array_equal(hi, self._last_alpha[1]):
            return
        self.model.setAttr("LB", self.al_flat, lo.tolist())
        self.model.setAttr("UB", self.al_flat, hi.tolist())
        self._last_alpha = (lo, hi)

    def optimize(self, prob: TickProblem, extra: dict) -> Solution:
        m = self.model
        try:
            m.optimize()
        except gp.GurobiError as exc:
            if exc.errno in _LICENCE_CODES:
                raise BackendUnavailable(f"gurobipy licence refuses the model: {exc}") from exc
            return Solution(status="error", message=f"gurobi: {exc}", extra=extra)
        runtime = float(m.Runtime)
        st = m.Status
        if st == GRB.OPTIMAL:
            x = np.array(m.getAttr("X", self.x_flat))  # one call: u, delta, alpha
            n_u, n_d = 3 * prob.n_a, prob.n_a * prob.n_s
            u = x[:n_u].reshape(prob.n_a, 3)
            d = x[n_u:n_u + n_d].reshape(prob.n_a, prob.n_s)
            al = x[n_u + n_d:].reshape(prob.n_s, prob.n_a) if self.assign is None else assignment_to_alpha(self.assign, prob.n_s)
            return Solution(status="optimal", u=u, delta=d, alpha=np.round(al), objective=float(m.ObjVal),
                            solver_time_s=runtime, extra=extra)
        if st in (GRB.INFEASIBLE, GRB.INF_OR_UNBD):
            return Solution(status="infeasible", solver_time_s=runtime, message="gurobi: infeasible", extra=extra)
        if st == GRB.TIME_LIMIT:
            return Solution(status="timeout", solver_time_s=runtime, message="gurobi: time limit", extra=extra)
        return Solution(status="error", solver_time_s=runtime, message=f"gurobi status {st}", extra=extra)

    def dispose(self) -> None:
        self.model.dispose()


def _alpha_upper(prob: TickProblem) -> np.ndarray:
    """alpha's upper bounds in (j, i) order: 0 for unavailable USVs and forbidden pairs."""
    hi = np.repeat(prob.available.astype(float), prob.n_a)
    if prob.forbid is not None:
        hi = hi * ~np.asarray(prob.forbid, dtype=bool).ravel()
    return hi


class GurobiBackend:
    """MIQP (17) on gurobipy; raises BackendUnavailable when gurobipy or its licence refuses."""

    name = "gurobi"

    def __init__(self, config: ControllerConfig) -> None:
        if gp is None:
            raise BackendUnavailable(_IMPORT_ERROR or "gurobipy missing")
        self.cfg = config
        self._shape: tuple | None = None
        self._miqp: _Formulation | None = None
        self._fixed: OrderedDict[tuple[int, ...], _Formulation] = OrderedDict()  # QP per assignment
        self._incumbent: np.ndarray | None = None  # last optimal assignment of the free problem
        # MIP start from the previous tick's assignment: off by default (measured on
        # paper-sinusoid 5 x 6: the same node counts and +0.7 ms per solve); kept for benchmarks
        self.mip_start = False
        self.certify = bool(getattr(config, "certify_assignment", True))
        # the QP of one assignment on the dual active-set method where it applies (exact, no
        # model update), on this backend's QP model otherwise
        self._dual = DualQPs.for_config(config)
        self.builds = 0
        self.counts = {"certified": 0, "miqp": 0, "fixed": 0}
        try:
            self.env = gp.Env(empty=True)
            self.env.setParam("OutputFlag", 0)
            self.env.start()
        except gp.GurobiError as exc:  # pragma: no cover - licence problems
            raise BackendUnavailable(f"gurobipy environment refused: {exc}") from exc

    @property
    def model(self):
        """The MIQP's gurobipy model (None before the first solve)."""
        return self._miqp.model if self._miqp is not None else None

    def _models(self, prob: TickProblem) -> None:
        if self._shape == _shape_key(prob):
            return
        self._dispose_models()
        self._incumbent = None
        self._shape = _shape_key(prob)
        self.builds += 1

    def _dispose_models(self) -> None:
        for f in [self._miqp, *self._fixed.values()]:
            if f is not None:
                f.dispose()
        self._miqp = None
        self._fixed.clear()

    def _miqp_model(self, prob: TickProblem) -> _Formulation:
        if self._miqp is None:
            self._miqp = _Formulation(self.env, self.cfg, prob)
        return self._miqp

    def _fixed_model(self, prob: TickProblem, assign: np.ndarray) -> _Formulation:
        key = tuple(int(j) for j in assign)
        f = self._fixed.pop(key, None)
        if f is None:
            f = _Formulation(self.env, self.cfg, prob, assign=assign)
            if len(self._fixed) >= FIXED_MODELS_KEPT:  # least recently used out
                self._fixed.pop(next(iter(self._fixed))).dispose()
        self._fixed[key] = f  # most recently used last
        return f

    def _solve_fixed(self, prob: TickProblem, assign: np.ndarray, extra: dict) -> Solution:
        if self._dual is not None:
            sol = self._dual.solve(prob, assign)
            if sol is not None:
                extra["update_s"] = extra.get("update_s", 0.0) + sol.extra.pop("setup_s", 0.0)
                extra.update(sol.extra)
                sol.extra = extra
                return sol
        f = self._fixed_model(prob, assign)
        t0 = time.perf_counter()
        f.update(prob)
        # cold start every time: the answer then depends on this tick's numbers only (warm from
        # the previous basis it differs by up to ~6e-6 m/s^2 on ill-conditioned ticks, and once
        # in ~500 ticks misreports infeasible), so replays in chunks equal sequential ones
        f.model.reset()
        extra["update_s"] = extra.get("update_s", 0.0) + time.perf_counter() - t0
        return f.optimize(prob, extra)

    def prewarm(self, prob: TickProblem) -> None:
        """Warm the CPU caches before a tick (``Controller.prewarm``) along the path a certified
        tick takes: the incumbent assignment's QP on ``prob`` by the dual method (pure), or, where
        that does not apply, its QP model re-loaded with the numbers it already holds, solved
        cold and reset (so its data are unchanged and the next solve, which starts cold too, is
        as without prewarm); then the optimality proof of that value on ``prob`` (pure). No
        LRU reordering of the QP models, no counters, no incumbent change."""
        assign = self._incumbent
        if self._dual is not None and assign is not None and prob.admits_assignment(assign):
            sol = self._dual.solve(prob, assign)  # pure: the layout is kept, nothing else changes
            if sol is not None:
                if self.certify and sol.ok and sol.objective is not None:
                    proves_optimal(prob, assign, sol.objective, CERTIFY_MARGIN)
                return
        f = self._fixed.get(tuple(int(j) for j in assign)) if assign is not None else None
        if f is None and self._fixed:
            f = next(reversed(self._fixed.values()))
        if f is None or f.last_prob is None:
            if self.certify:
                assignment_lower_bounds(prob)
            return
        f.update(f.last_prob)
        f.model.reset()
        sol = f.optimize(f.last_prob, {})
        f.model.reset()
        if self.certify and sol.ok and sol.objective is not None and assign is not None:
            proves_optimal(prob, assign, sol.objective, CERTIFY_MARGIN)
        elif self.certify:
            assignment_lower_bounds(prob)

    # ---- solve ------------------------------------------------------------------------------
    def solve(self, prob: TickProblem, fixed_assignment: np.ndarray | None = None) -> Solution:
        """Solve (17); with ``fixed_assignment`` ((n_a,) USV index per UAV, -1 none) alpha is
        fixed and the model is the convex QP of that assignment."""
        self._models(prob)
        if fixed_assignment is not None:
            self.counts["fixed"] += 1
            fixed = np.asarray(fixed_assignment, dtype=int)
            if not prob.admits_assignment(fixed):
                return Solution(status="infeasible", message=f"gurobi: assignment {fixed.tolist()} breaks (17e)/(17f), "
                                "availability or compatibility", extra={"path": "fixed"})
            return self._solve_fixed(prob, fixed, {"path": "fixed"})
        extra: dict = {}
        spent = 0.0
        if self.certify:
            proven, spent, _ = certify(prob, self._incumbent, lambda a: self._solve_fixed(prob, a, extra), CERTIFY_MARGIN)
            if proven is not None:
                self.counts["certified"] += 1
                self._incumbent = proven.assignment()
                return proven
        f = self._miqp_model(prob)
        t0 = time.perf_counter()
        f.update(prob)
        f.set_alpha_bounds(np.zeros(len(f.al_flat)), _alpha_upper(prob))
        f.model.reset()  # no basis from an earlier tick: the answer is a function of this tick alone
        if self.mip_start and self._incumbent is not None:
            f.model.setAttr("Start", f.al_flat, assignment_to_alpha(self._incumbent, prob.n_s).ravel().tolist())
        extra["update_s"] = extra.get("update_s", 0.0) + time.perf_counter() - t0
        extra["path"] = "miqp"
        self.counts["miqp"] += 1
        sol = f.optimize(prob, extra)
        sol.solver_time_s += spent
        self._incumbent = sol.assignment() if sol.ok else None
        return sol

    def close(self) -> None:
        self._dispose_models()
        self.env.dispose()
