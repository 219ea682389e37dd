"""Builders the tests share (not a test module): random fleet snapshots, their variations and
feasible assignments, a hand-made trajectory whose every figure is known by construction, and
the probe of what the installed gurobipy licence refuses.

Frames and units as everywhere: ENU metres, m/s, m/s^2, seconds; ids 1-based.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterator

import numpy as np
import pytest

from cduuf_mav.fleet import FeatureRule, FleetSnapshot, TickDiagnostics
from cduuf_mav.miqp.bounds import assignment_lower_bounds
from cduuf_mav.miqp.problem import TickProblem
from cduuf_mav.results import Trajectory, TrajectoryRecorder

# gurobi's own accuracy on (17) (objective terms from 1e-5 to 1e6): two exact solves of the same
# tick (MIQP vs the QP of its assignment, cold vs warm simplex) differ by up to ~7e-6 m/s^2 in u
# and ~5e-7 in (17a) relative (measured on paper-sinusoid); the tests allow 10x that
U_TOL = 1e-4
OBJ_REL = 5e-6


def random_snapshot(rng: np.random.Generator, n_a: int, n_s: int, spread: float = 30.0) -> FleetSnapshot:
    """Random states like the paper's (UAVs 25-30 m up, USVs on the surface) and random
    features satisfying Assumption 1 (every UAV has a compatible USV)."""
    fa = np.column_stack([rng.uniform(0.2, 0.9, n_a), rng.uniform(50, 180, n_a)])
    fs = np.column_stack([rng.uniform(0.2, 1.1, n_s), rng.uniform(40, 210, n_s)])
    for i in range(n_a):  # Assumption 1: give each UAV one compatible USV at least
        j = rng.integers(n_s)
        fs[j] = np.maximum(fs[j], fa[i])
    q = np.column_stack([rng.uniform(-spread, spread, (n_a, 2)), rng.uniform(25, 30, n_a)])
    p = rng.normal(scale=1.0, size=(n_a, 3))
    eta = np.column_stack([rng.uniform(-spread, spread, (n_s, 2)), np.zeros(n_s)])
    nu = np.column_stack([rng.normal(scale=1.0, size=(n_s, 2)), np.zeros(n_s)])
    tau = np.column_stack([rng.normal(scale=0.3, size=(n_s, 2)), np.zeros(n_s)])
    return FleetSnapshot(
        t_s=0.0, uav_ids=tuple(range(1, n_a + 1)), uav_position_enu_m=q, uav_velocity_enu_mps=p, uav_features=fa,
        uav_accel_limit_mps2=np.full(n_a, 10.0), usv_ids=tuple(range(1, n_s + 1)), usv_position_enu_m=eta,
        usv_velocity_enu_mps=nu, usv_accel_enu_mps2=tau, usv_features=fs,
    )


def with_silent_usv_and_lost_uav(snap: FleetSnapshot, rng: np.random.Generator, p: float = 0.4) -> FleetSnapshot:
    """``snap``, or with probability ``p`` one USV silent and one UAV lost (its rows off, no
    assignment; kept controlled when it is the only UAV)."""
    if rng.random() >= p:
        return snap
    n_a, n_s = snap.n_uav, snap.n_usv
    avail, ctl_mask = np.ones(n_s, dtype=bool), np.ones(n_a, dtype=bool)
    avail[rng.integers(n_s)] = False
    ctl_mask[rng.integers(n_a)] = n_a == 1
    return dataclasses.replace(snap, usv_available=avail, uav_controlled=ctl_mask)


def random_assignments(prob: TickProblem, rng: np.random.Generator, n: int) -> Iterator[np.ndarray]:
    """Up to n distinct feasible assignments (controlled UAVs to distinct allowed USVs; -1: none)."""
    allowed = np.isfinite(assignment_lower_bounds(prob))
    rows = np.flatnonzero(prob.controlled)
    seen = set()
    for _ in range(20 * n):
        a = -np.ones(prob.n_a, dtype=int)
        free = list(range(prob.n_s))
        ok = True
        for i in rng.permutation(rows):
            choices = [j for j in free if allowed[i, j]]
            if not choices:
                ok = False
                break
            a[i] = rng.choice(choices)
            free.remove(a[i])
        if ok and tuple(a) not in seen:
            seen.add(tuple(a))
            yield a
            if len(seen) == n:
                return


def gurobi_refuses_qp_of(n_vars: int) -> bool:
    """Does this gurobipy licence refuse a QP of ``n_vars`` variables (the size-limited pip
    licence refuses more than 200 once the objective is quadratic: error 10010)? Asked of a bare
    model, not through a backend, so that a test can tell "the licence allows this size" from
    "the backend never built its model". Skips the test when gurobipy is missing."""
    gp = pytest.importorskip("gurobipy")
    with gp.Env(empty=True) as env:
        env.setParam("OutputFlag", 0)
        env.start()
        with gp.Model(env=env) as m:
            x = m.addVars(n_vars, lb=-1.0, ub=1.0)
            m.setObjective(gp.quicksum(x[k] * x[k] for k in range(n_vars)))
            try:
                m.optimize()
            except gp.GurobiError as exc:
                if exc.errno == 10010:  # SIZE_LIMIT_EXCEEDED
                    return True
                raise
    return False


SIZE_RULES = (FeatureRule("size_m", "ge"),)
"""The one feature of :func:`hand_made_trajectory`."""


def tick_diagnostics(ms: float, status: str = "optimal") -> TickDiagnostics:
    """Diagnostics of a tick that took ``ms`` (solver: half of it); a non-optimal one is a
    fallback whose message holds a comma."""
    return TickDiagnostics(status=status, backend="test", wall_time_s=ms / 1e3, solver_time_s=ms / 2e3,
                           objective=None if status != "optimal" else 1.5, fallback=status != "optimal",
                           switched=False, message="m,with comma" if status != "optimal" else "")


def hand_made_trajectory() -> Trajectory:
    """2 UAVs, 2 stationary USVs at (0,0,0) and (10,0,0); ticks t = 0..4 s.

    UAV1 (0.3 m) at (0,0,z1), z1 = 4, 2, 0.05, 0.2, 0.05, assigned USV 2 then USV 1 from t = 1.
    UAV2 (0.8 m) at (10,0,z2) except at t = 2 where it is at (0.5,0,0.05); assigned USV 1 then
    USV 2. USV1 is 0.5 m; USV2's platform shrinks from 1.0 to 0.1 m at t = 3 (UAV2 becomes
    incompatible with it). Tick k took k + 1 ms; tick 2 was infeasible.
    """
    rec = TrajectoryRecorder((1, 2), (1, 2), ("size_m",), np.array([[0.3], [0.8]]), SIZE_RULES)
    z1 = [4.0, 2.0, 0.05, 0.2, 0.05]
    z2 = [3.0, 0.05, 0.05, 0.05, 0.05]
    x2 = [10.0, 10.0, 0.5, 10.0, 10.0]
    assign = [(2, 1), (1, 2), (1, 2), (1, 2), (1, 2)]
    eta = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    for k in range(5):
        q = np.array([[0.0, 0.0, z1[k]], [x2[k], 0.0, z2[k]]])
        v = np.array([[0.1 * k, 0, -1.0], [0, 0.2, -0.5]])
        f = np.array([[0.5], [1.0 if k < 3 else 0.1]])
        rec.record(float(k), q, v, assign[k], eta, f, tick_diagnostics(k + 1.0, "infeasible" if k == 2 else "optimal"))
    return rec.trajectory()


REL = 1e-6  # gurobi and cvxpy objectives agree to this relative tolerance
REL_SCIP = 1e-4  # SCIP stops at a 1e-5 gap (see scip_backend.py)
BB_SIZES = [(2, 2), (2, 3), (3, 3), (3, 4)]  # where SCIP's own branch and bound takes well under 1 s


def same_or_tied(backend, prob, sol_ref, sol, rel=REL):
    """Assignments agree, or the optimum is not unique: both assignments cost the same."""
    a_ref, a = sol_ref.assignment(), sol.assignment()
    if np.array_equal(a_ref, a):
        return True
    alt = backend.solve(prob, fixed_assignment=a_ref)
    return alt.ok and alt.objective == pytest.approx(sol.objective, rel=rel, abs=1e-7)


def exhaustive_optimum(qp_backend, prob):
    """(17) by brute force: the QP of every assignment that (17e), (17f), availability and
    ``forbid`` admit (``qp_backend``'s fixed-assignment solve), the best kept; None when none is
    feasible. Independent of the lower bounds, the certificate and any branch and bound."""
    rows = np.flatnonzero(prob.controlled)
    best = None
    for perm in itertools.permutations(range(prob.n_s), rows.size):
        assign = -np.ones(prob.n_a, dtype=int)
        assign[rows] = perm
        if not prob.admits_assignment(assign):
            continue
        sol = qp_backend.solve(prob, fixed_assignment=assign)
        if sol.ok and (best is None or sol.objective < best.objective):
            best = sol
    return best


def gurobi_instances(cfg, sizes, per_size, seed):
    """Random instances that gurobi finds feasible, as (TickProblem, gurobi's Solution) pairs."""
    from cduuf_mav.controller import Controller
    from cduuf_mav.fleet import PAPER_FEATURES
    from cduuf_mav.miqp import make_backend

    rng = np.random.default_rng(seed)
    out = []
    ref = make_backend(cfg, "gurobi")
    for n_a, n_s in sizes:
        ctl = Controller(cfg, PAPER_FEATURES, n_a, n_s)
        got = 0
        for _ in range(20 * per_size):
            prob = ctl.problem(random_snapshot(rng, n_a, n_s))
            sol = ref.solve(prob)
            if sol.ok:
                out.append((prob, sol))
                got += 1
                if got == per_size:
                    break
        assert got == per_size, f"could not draw {per_size} feasible instances of {n_a}x{n_s}"
    return out


GUROBI_SIZES = [(2, 2), (2, 3), (3, 3), (3, 4), (4, 4), (4, 5), (5, 5), (5, 6), (6, 7)]
"""Fleet sizes of the gurobi cross-check suite (within the pip licence)."""
