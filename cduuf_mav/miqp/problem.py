"""The backend-independent data of one tick's MIQP (17), and its solution.

Variables (0-based indices; UAV i, USV j):
  u      (n_a, 3)   acceleration, ENU m/s^2, |u_ik| <= xi_i          (17g)
  delta  (n_a, n_s) CLF slacks, 0 <= delta_ij <= delta_max           (17h)
  alpha  (n_s, n_a) binary assignment, alpha[j, i] = 1: UAV i -> USV j

The numbers: (17b) b[i, j] @ u_i - delta[i, j] <= clf_rhs[i, j]; (17c) g[p] @ (u_i - u_k) <=
cbf_rhs[p]; the paper's parameters C, l, kappa, delta_max; the refinements' cap (17d') and
price w_match (17d''); the approach corridor's rows (17i); the box xi (17g) and the surface bound on u_z; which UAVs are controlled
(17e), which USVs available (17f) and which pairs forbidden (hard compatibility). The rows,
bounds and objective of (17) built from them are stated once, as matrices, in
cduuf_mav/miqp/rows.py (``TickProblem.rows``); every backend and ``max_violation`` use them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cduuf_mav.miqp.rows import Rows, build_rows, pack


@dataclass
class TickProblem:
    """One tick's numbers. ``pi`` = diag(Pi_i) per UAV as (n_s, n_a) (= 1 - M), ``m`` = M."""

    m: np.ndarray  # (n_s, n_a) int, eq. (8)
    clf_b: np.ndarray  # (n_a, n_s, 3)
    clf_rhs: np.ndarray  # (n_a, n_s)
    cbf_pairs: np.ndarray  # (n_p, 2) int
    cbf_g: np.ndarray  # (n_p, 3)
    cbf_rhs: np.ndarray  # (n_p,)
    xi: np.ndarray  # (n_a,) per-axis acceleration limit, m/s^2
    controlled: np.ndarray  # (n_a,) bool; False: u_i = 0, no assignment
    available: np.ndarray  # (n_s,) bool; False: alpha[j, :] = 0
    c_assign: float = 1e5
    l_slack: float = 1e-5
    kappa: float = 1e5
    delta_max: float = 1e4
    matched_slack_cap: float = float("inf")
    scale_17d: bool = False
    cbf_enabled: bool = True
    w_match: float = 0.0
    u_lb_z: np.ndarray | None = None  # (n_a,) lower bound on u_z (surface barrier), None = -xi
    forbid: np.ndarray | None = None  # (n_s, n_a) bool: alpha[j, i] fixed to 0 (hard compatibility)
    corridor_g: np.ndarray | None = None  # (n_a, n_s, 3) approach corridor (17i): g @ u_i <= rhs when matched
    corridor_rhs: np.ndarray | None = None  # (n_a, n_s)
    _u_bounds: tuple[np.ndarray, np.ndarray] | None = field(default=None, init=False, repr=False, compare=False)
    _rows: dict[bool, Rows] = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def n_a(self) -> int:
        return int(self.m.shape[1])

    @property
    def n_s(self) -> int:
        return int(self.m.shape[0])

    @property
    def pi(self) -> np.ndarray:
        return 1 - np.asarray(self.m, dtype=int)

    @property
    def n_pairs(self) -> int:
        return int(self.cbf_pairs.shape[0]) if self.cbf_enabled else 0

    @property
    def has_cap(self) -> bool:
        return bool(np.isfinite(self.matched_slack_cap))

    @property
    def has_corridor(self) -> bool:
        return self.corridor_g is not None

    @property
    def has_soft_cap(self) -> bool:
        return self.w_match > 0

    def u_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lb, ub), each (n_a, 3): |u| <= xi (17g), 0 for uncontrolled UAVs, and the surface
        barrier's lower bound on u_z where given (always within [-xi, xi]). Computed once per
        problem (the arrays are shared: do not modify them)."""
        if self._u_bounds is None:
            lb, ub = self._compute_u_bounds()
            lb.flags.writeable = ub.flags.writeable = False
            self._u_bounds = (lb, ub)
        return self._u_bounds

    def _compute_u_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        xi = np.where(self.controlled, self.xi, 0.0)
        ub = np.repeat(xi[:, None], 3, axis=1)
        lb = -ub.copy()
        if self.u_lb_z is not None:
            lb[:, 2] = np.clip(np.where(self.controlled, self.u_lb_z, 0.0), -xi, xi)
        return lb, ub

    def n_variables(self) -> int:
        """3 n_a + 2 n_a n_s (+ n_a with the priced matched slack), as counted by the
        size-limited gurobipy licence."""
        return 3 * self.n_a + 2 * self.n_a * self.n_s + (self.n_a if self.has_soft_cap else 0)

    def admits_assignment(self, assign: np.ndarray | None) -> bool:
        """Is ``assign`` ((n_a,) 0-based USV per UAV, -1 none) feasible for (17e), (17f), the
        USVs' availability and ``forbid``?"""
        if assign is None or len(assign) != self.n_a:
            return False
        ctl = np.asarray(self.controlled, dtype=bool).tolist()
        avail = np.asarray(self.available, dtype=bool).tolist()
        forbid = None if self.forbid is None else np.asarray(self.forbid, dtype=bool)
        n_s, seen = self.n_s, set()
        for i, j in enumerate(np.asarray(assign, dtype=int).tolist()):  # a handful of UAVs: plain Python
            if (j >= 0) != ctl[i] or j >= n_s:
                return False
            if j >= 0:
                if j in seen or not avail[j] or (forbid is not None and forbid[j, i]):
                    return False
                seen.add(j)
        return True

    def matched_slack(self, delta: np.ndarray, alpha: np.ndarray) -> np.ndarray:
        """(n_a,) the matched slack s_i = max_j alpha[j, i] delta[i, j] (0 if unassigned)."""
        return np.max(np.where(alpha.T > 0.5, delta, 0.0), axis=1) if delta.size else np.zeros(self.n_a)

    # ---- pure evaluation of a candidate point ------------------------------------------
    def objective(self, u: np.ndarray, delta: np.ndarray, alpha: np.ndarray) -> float:
        """(17a) at (u, delta, alpha), s taken as the matched slack (the objective of :meth:`rows`)."""
        rows = self.rows()
        return rows.objective(pack(rows, u, delta, alpha))

    def rows(self, scaled: bool | None = None) -> Rows:
        """(17) as matrices (cduuf_mav/miqp/rows.py), (17d) scaled by 1/kappa when ``scaled``
        (default ``scale_17d``). Built once per problem and form (shared: do not modify)."""
        key = bool(self.scale_17d) if scaled is None else bool(scaled)
        if key not in self._rows:
            self._rows[key] = build_rows(self, scaled=key)
        return self._rows[key]

    def max_violation(self, u: np.ndarray, delta: np.ndarray, alpha: np.ndarray) -> float:
        """Largest violation of (17b)-(17h), the availability and ``forbid`` bounds at the point
        (the rows of :meth:`rows`, (17d) scaled by 1/kappa, i.e. in slack units; s taken as the
        matched slack); alpha must be 0/1 (rounded by the caller)."""
        rows = self.rows(scaled=True)
        return rows.max_violation(pack(rows, u, delta, alpha))


@dataclass
class Solution:
    """A backend's answer. ``status``: optimal, feasible (a feasible point with a proven gap,
    ``extra["gap"]``, when the deadline stopped the search), infeasible, timeout, error."""

    status: str
    u: np.ndarray | None = None
    delta: np.ndarray | None = None
    alpha: np.ndarray | None = None  # (n_s, n_a), rounded to 0/1
    objective: float | None = None
    solver_time_s: float = 0.0
    message: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "optimal" and self.u is not None

    @property
    def usable(self) -> bool:
        """Optimal, or feasible with a proven gap: a point that meets every row of (17)."""
        return self.status in ("optimal", "feasible") and self.u is not None

    def assignment(self) -> np.ndarray:
        """(n_a,) 0-based USV index per UAV, -1 where a UAV has none."""
        assert self.alpha is not None
        on = self.alpha > 0.5
        return np.where(on.any(axis=0), on.argmax(axis=0), -1).astype(int)  # first USV with alpha = 1


class BackendUnavailable(RuntimeError):
    """The backend cannot be used here (not installed, licence refuses the model size)."""


def assignment_to_alpha(assign: np.ndarray, n_s: int) -> np.ndarray:
    """(n_s, n_a) 0/1 alpha from a 0-based USV index per UAV (-1: none)."""
    alpha = np.zeros((n_s, len(assign)))
    for i, j in enumerate(assign):
        if j >= 0:
            alpha[j, i] = 1.0
    return alpha
