"""gurobipy backend: (17) as stated in cduuf_mav/miqp/rows.py, one model built per fleet shape
and updated in place every tick.

The translation: one gurobipy variable per column of x (alpha binary), one linear constraint per
row (entries in the rows' order), the objective sum p x^2 + c . x + const as one QuadExpr. Per
tick only what ``rows.TICK_ENTRIES`` / ``TICK_RHS`` name changes (``chgCoeff`` on the (17b),
(17c) entries, ``RHS``, ``LB``/``UB`` of u and alpha); the objective is re-set only when it
changes (the compatibility M, a feature event). Presolve, cuts and heuristics are off and one
thread is used: on a model this small they cost more than they save (docs/controller.md).
Tolerances come from the configuration.

Two kinds of model are kept: the MIQP (``solve_miqp``, branch and bound within the deadline) and
the convex QP of one assignment (``solve_qp``: ``Rows.fixed``, dual simplex), one per recent
assignment (``FIXED_MODELS_KEPT``). Certify / enumerate / branch and bound is the strategy's
(cduuf_mav/miqp/strategy.py). Every solve starts cold (``Model.reset``), so an answer depends on
its tick's numbers only, not on the ticks before: a replay in chunks equals a sequential one.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from typing import Any

import numpy as np

from cduuf_mav.config import ControllerConfig
from cduuf_mav.miqp.problem import BackendUnavailable, Solution, TickProblem, assignment_to_alpha
from cduuf_mav.miqp.rows import TICK_ENTRIES, Rows
from cduuf_mav.miqp.strategy import Capabilities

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
            prob.kappa, prob.delta_max, prob.has_soft_cap, prob.has_corridor)


class _Formulation:
    """One gurobipy model of ``rows`` (the MIQP, or with ``rows.assign`` set the QP of one
    assignment) for one fleet shape; later ticks' numbers arrive by ``update``."""

    def __init__(self, env, cfg: ControllerConfig, rows: Rows) -> None:
        self.assign = rows.assign
        binary = rows.assign is None
        m = gp.Model("cduuf_17" if binary else "cduuf_17_fixed", env=env)
        params = [("OutputFlag", 0), ("Threads", cfg.threads), ("Presolve", 0),
                  ("FeasibilityTol", max(cfg.feasibility_tol, 1e-9)), ("OptimalityTol", max(cfg.optimality_tol, 1e-9)),
                  ("TimeLimit", cfg.time_limit_s)]
        if binary:
            params += [("Cuts", 0), ("Heuristics", 0.0), ("IntFeasTol", max(cfg.integrality_tol, 1e-9)),
                       ("MIPGap", cfg.mip_gap), ("MIPGapAbs", 1e-10)]
        else:
            params += [("Method", 1)]  # dual simplex (barrier is ~20x slower here)
        for key, val in params:
            m.setParam(key, val)
        idx = rows.index
        is_bin = rows.binary
        self.x = [m.addVar(lb=float(rows.lb[k]), ub=float(rows.ub[k]), vtype=GRB.BINARY if is_bin[k] else GRB.CONTINUOUS)
                  for k in range(rows.n)]
        x = self.x
        self.u_flat = [x[k] for k in idx.u.ravel()]
        self.al_flat = [x[k] for k in idx.alpha.ravel()] if idx.alpha is not None else []  # (j, i) order
        self.constrs: dict[str, list[Any]] = {}
        self._tick_cv: dict[str, tuple[list[Any], list[Any]]] = {}  # block -> (constraints, variables) per entry
        for b in rows.blocks:
            vals = b.vals.copy()
            tick = TICK_ENTRIES.get(b.name)
            if tick is not None:
                vals[:, tick] = 0.0  # the tick's numbers come with update()
            sense = GRB.EQUAL if b.equal else GRB.LESS_EQUAL
            cs = [m.addLConstr(gp.LinExpr(vals[r].tolist(), [x[k] for k in b.cols[r]]), sense, float(b.rhs[r]))
                  for r in range(b.n_rows)]
            self.constrs[b.name] = cs
            if tick is not None:
                width = len(range(*tick.indices(b.cols.shape[1])))
                self._tick_cv[b.name] = ([c for c in cs for _ in range(width)], [x[k] for k in b.cols[:, tick].ravel()])
        m.update()
        self.model = m
        self._obj_key: bytes | None = None
        self._last_rhs: dict[str, np.ndarray] = {}
        self._last_alpha: np.ndarray | None = None
        self.last_rows: Rows | None = None  # the numbers the model holds
        self.rows_index = idx

    def update(self, rows: Rows) -> None:
        """Load the tick's numbers: u's bounds, the tick's entries and right sides, alpha's upper
        bounds and the objective (the last three only when they change)."""
        self.last_rows = rows
        m = self.model
        iu = rows.index.u.ravel()
        m.setAttr("LB", self.u_flat, rows.lb[iu].tolist())
        m.setAttr("UB", self.u_flat, rows.ub[iu].tolist())
        chg = m.chgCoeff  # gurobipy has no batched chgCoeff: one flat loop over (row, var) pairs
        for b in rows.blocks:
            tick = TICK_ENTRIES.get(b.name)
            if tick is not None and b.name in self._tick_cv:
                cs, vs = self._tick_cv[b.name]
                for c, v, val in zip(cs, vs, b.vals[:, tick].ravel().tolist()):
                    chg(c, v, val)
                m.setAttr("RHS", self.constrs[b.name], b.rhs.tolist())
            elif b.name == "17e":  # rarely changes: set only then
                last = self._last_rhs.get(b.name)
                if last is None or not np.array_equal(b.rhs, last):
                    m.setAttr("RHS", self.constrs[b.name], b.rhs.tolist())
                    self._last_rhs[b.name] = b.rhs
        if self.al_flat:
            hi = rows.ub[rows.index.alpha.ravel()] if rows.index.alpha is not None else None
            if hi is not None and (self._last_alpha is None or not np.array_equal(hi, self._last_alpha)):
                m.setAttr("LB", self.al_flat, np.zeros(len(self.al_flat)).tolist())
                m.setAttr("UB", self.al_flat, hi.tolist())
                self._last_alpha = hi
        key = rows.p.tobytes() + rows.c.tobytes() + np.float64(rows.const).tobytes()
        if key != self._obj_key:
            m.setObjective(self._objective(rows), GRB.MINIMIZE)
            self._obj_key = key

    def _objective(self, rows: Rows):
        """sum p x^2 + c . x + const, terms per UAV: its u, then per USV its slack's square or
        its alpha's price, then its s."""
        idx, x, p, c = rows.index, self.x, rows.p, rows.c
        obj = gp.QuadExpr()
        n_a, n_s = idx.delta.shape
        for i in range(n_a):
            ku = [x[k] for k in idx.u[i]]
            obj.addTerms(p[idx.u[i]].tolist(), ku, ku)
            for j in range(n_s):
                kd = int(idx.delta[i, j])
                if p[kd] > 0:
                    obj.addTerms(float(p[kd]), x[kd], x[kd])
                elif idx.alpha is not None and c[idx.alpha[j, i]] != 0:
                    obj.addTerms(float(c[idx.alpha[j, i]]), x[int(idx.alpha[j, i])])
            if idx.s.size:
                ks = int(idx.s[i])
                obj.addTerms(float(p[ks]), x[ks], x[ks])
        if rows.const:
            obj.addConstant(float(rows.const))
        return obj

    def optimize(self, rows: Rows, extra: dict) -> Solution:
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
            x = np.array(m.getAttr("X", self.x))  # one call: every variable
            u, d, al, _ = rows.split(x)
            n_s = rows.index.delta.shape[1]
            alpha = np.round(al) if al is not None else assignment_to_alpha(rows.assign, n_s)  # type: ignore[arg-type]
            return Solution(status="optimal", u=u, delta=d, alpha=alpha, objective=float(m.ObjVal),
                            solver_time_s=runtime, extra=extra)
        if st in (GRB.INFEASIBLE, GRB.INF_OR_UNBD):
            return Solution(status="infeasible", solver_time_s=runtime, message="gurobi: infeasible", extra=extra)
        if st == GRB.TIME_LIMIT:
            return Solution(status="timeout", solver_time_s=runtime, message="gurobi: time limit", extra=extra)
        return Solution(status="error", solver_time_s=runtime, message=f"gurobi status {st}", extra=extra)

    def dispose(self) -> None:
        self.model.dispose()


class GurobiBackend:
    """(17) on gurobipy; raises BackendUnavailable when gurobipy or its licence refuses."""

    name = "gurobi"
    capabilities = Capabilities(certify_margin=CERTIFY_MARGIN, enumerate_first=False)

    def __init__(self, config: ControllerConfig) -> None:
        if gp is None:
            raise BackendUnavailable(_IMPORT_ERROR or "gurobipy missing")
        self.cfg = config
        self._shape: tuple | None = None
        self._miqp: _Formulation | None = None
        self._fixed: OrderedDict[tuple[int, ...], _Formulation] = OrderedDict()  # QP per assignment
        # MIP start from the strategy's incumbent: off by default (measured on paper-sinusoid
        # 5 x 6: the same node counts and +0.7 ms per solve); kept for benchmarks
        self.mip_start = False
        self.builds = 0
        try:
            self.env = gp.Env(empty=True)
            self.env.setParam("OutputFlag", 0)
            self.env.start()
        except gp.GurobiError as exc:  # pragma: no cover - licence problems
            raise BackendUnavailable(f"gurobipy environment refused: {exc}") from exc

    @property
    def model(self):
        """The MIQP's gurobipy model (None before the first branch and bound)."""
        return self._miqp.model if self._miqp is not None else None

    def _models(self, prob: TickProblem) -> None:
        if self._shape == _shape_key(prob):
            return
        self._dispose_models()
        self._shape = _shape_key(prob)
        self.builds += 1

    def _dispose_models(self) -> None:
        for f in [self._miqp, *self._fixed.values()]:
            if f is not None:
                f.dispose()
        self._miqp = None
        self._fixed.clear()

    def _fixed_model(self, rows: Rows) -> _Formulation:
        assert rows.assign is not None
        key = tuple(int(j) for j in rows.assign)
        f = self._fixed.pop(key, None)
        if f is None:
            f = _Formulation(self.env, self.cfg, rows)
            if len(self._fixed) >= FIXED_MODELS_KEPT:  # least recently used out
                self._fixed.pop(next(iter(self._fixed))).dispose()
        self._fixed[key] = f  # most recently used last
        return f

    def solve_qp(self, prob: TickProblem, assign: np.ndarray) -> Solution:
        """The QP of ``assign`` on its gurobi model, cold: warm from the previous basis the dual
        simplex differs by up to ~6e-6 m/s^2 on ill-conditioned ticks and once in ~500 ticks
        misreports infeasible, and replays in chunks would no longer equal sequential ones."""
        self._models(prob)
        t0 = time.perf_counter()
        rows = prob.rows().fixed(assign)
        f = self._fixed_model(rows)
        f.update(rows)
        f.model.reset()
        return f.optimize(rows, {"update_s": time.perf_counter() - t0})

    def solve_miqp(self, prob: TickProblem, deadline: float, start: np.ndarray | None) -> Solution:
        """Branch and bound on (17) until ``deadline`` (``time.perf_counter()`` seconds; the time
        left is taken before the model is built or updated)."""
        limit = max(deadline - time.perf_counter(), 0.0)
        self._models(prob)
        t0 = time.perf_counter()
        rows = prob.rows()
        if self._miqp is None:
            self._miqp = _Formulation(self.env, self.cfg, rows)
        f = self._miqp
        f.update(rows)
        f.model.reset()  # no basis from an earlier tick: the answer is a function of this tick alone
        if self.mip_start and start is not None:
            f.model.setAttr("Start", f.al_flat, assignment_to_alpha(start, prob.n_s).ravel().tolist())
        f.model.setParam("TimeLimit", limit)
        return f.optimize(rows, {"update_s": time.perf_counter() - t0})

    def prewarm_qp(self, prob: TickProblem, assign: np.ndarray | None) -> float | None:
        """The incumbent's QP model (or the most recent one) re-loaded with the numbers it
        already holds, solved cold and reset: its data unchanged, the next solve (cold too) as
        without prewarm. No LRU reordering. Its value, or None."""
        f = self._fixed.get(tuple(int(j) for j in assign)) if assign is not None else None
        if f is None and self._fixed:
            f = next(reversed(self._fixed.values()))
        if f is None or f.last_rows is None:
            return None
        f.update(f.last_rows)
        f.model.reset()
        sol = f.optimize(f.last_rows, {})
        f.model.reset()
        return sol.objective if sol.ok else None

    def close(self) -> None:
        self._dispose_models()
        self.env.dispose()
