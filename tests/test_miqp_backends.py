"""The MIQP (17) on every backend: random feasible instances agree; reformulations equal the
literal model; the backends update in place and report licence refusals."""

from __future__ import annotations

import numpy as np
import pytest

from cduuf_mav.config import default_config, literal_config
from cduuf_mav.controller import Controller
from cduuf_mav.fleet import PAPER_FEATURES, FleetSnapshot
from cduuf_mav.miqp import BackendUnavailable, make_backend

REL = 1e-6  # gurobi and cvxpy objectives agree to this relative tolerance
REL_SCIP = 1e-4  # SCIP stops at a 1e-5 gap (see scip_backend.py)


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


def instances(cfg, sizes, per_size, seed):
    """Random instances that gurobi finds feasible, as TickProblems."""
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


def _same_or_tied(backend, prob, sol_ref, sol, rel=REL):
    """Assignments agree, or the optimum is not unique: both assignments cost the same."""
    a_ref, a = sol_ref.assignment(), sol.assignment()
    if np.array_equal(a_ref, a):
        return True
    alt = backend.solve(prob, fixed_assignment=a_ref)
    return alt.ok and alt.objective == pytest.approx(sol.objective, rel=rel, abs=1e-7)


GUROBI_SIZES = [(2, 2), (2, 3), (3, 3), (3, 4), (4, 4), (4, 5), (5, 5), (5, 6), (6, 7)]


@pytest.mark.parametrize("profile", ["default", "literal"])
def test_cvxpy_agrees_with_gurobi_on_random_instances(profile):
    # generous time limit: this checks agreement, not speed (the machine may be loaded)
    cfg = default_config(time_limit_s=30.0) if profile == "default" else literal_config(time_limit_s=30.0)
    cases = instances(cfg, GUROBI_SIZES, per_size=6, seed=1 if profile == "default" else 2)
    assert len(cases) >= 50
    cv = make_backend(cfg, "cvxpy")
    for prob, ref in cases:
        sol = cv.solve(prob)
        assert sol.ok, sol.message
        assert sol.objective == pytest.approx(ref.objective, rel=REL, abs=1e-7)
        assert prob.objective(sol.u, sol.delta, sol.alpha) == pytest.approx(ref.objective, rel=REL, abs=1e-7)
        assert prob.max_violation(sol.u, sol.delta, sol.alpha) < 1e-5
        assert _same_or_tied(cv, prob, ref, sol)


def test_scip_agrees_with_gurobi_on_random_instances():
    """SCIP proves most small instances optimal in well under a second; a few may take longer
    than the 10 s limit here (counted: at most 10 % of the pool), every solved one must agree."""
    cfg = default_config(time_limit_s=10.0)
    cases = instances(cfg, [(2, 2), (2, 3), (3, 3), (3, 4)], per_size=15, seed=3)
    sc = make_backend(cfg, "scip")
    solved = timeouts = 0
    for prob, ref in cases:
        sol = sc.solve(prob)
        if sol.status == "timeout":
            timeouts += 1
            continue
        assert sol.ok, sol.message
        solved += 1
        assert sol.objective == pytest.approx(ref.objective, rel=REL_SCIP, abs=1e-6)
        assert prob.max_violation(sol.u, sol.delta, sol.alpha) < 1e-5
        assert _same_or_tied(sc, prob, ref, sol, rel=REL_SCIP)
    assert solved >= 50 and timeouts <= len(cases) // 10, (solved, timeouts)
    assert sc.builds <= 4  # one model per fleet shape, updated in place in between


def test_scip_on_the_paper_fleet_size():
    cfg = default_config(time_limit_s=60.0)
    (prob, ref), = instances(cfg, [(5, 6)], per_size=1, seed=4)
    sol = make_backend(cfg, "scip").solve(prob)
    assert sol.ok, sol.message
    assert sol.objective == pytest.approx(ref.objective, rel=REL_SCIP)


def test_reformulations_equal_the_literal_model():
    """(17d) scaled by 1/kappa and the clipped CBF right side give the same optimum."""
    lit = literal_config()
    ref_b = make_backend(lit, "gurobi")
    ref_s = make_backend(literal_config(scale_17d=True, cbf_rhs_clip=True), "gurobi")
    rng = np.random.default_rng(5)
    n = 0
    for n_a, n_s in [(3, 3), (4, 5), (5, 6)] * 10:
        ctl = Controller(lit, PAPER_FEATURES, n_a, n_s)
        ctl_s = Controller(literal_config(scale_17d=True, cbf_rhs_clip=True), PAPER_FEATURES, n_a, n_s)
        snap = random_snapshot(rng, n_a, n_s, spread=8.0)  # close: the CBF rows matter
        a = ref_b.solve(ctl.problem(snap))
        b = ref_s.solve(ctl_s.problem(snap))
        assert a.status == b.status
        if a.ok:
            n += 1
            assert b.objective == pytest.approx(a.objective, rel=REL, abs=1e-7)
            assert _same_or_tied(ref_b, ctl.problem(snap), b, a)
    assert n >= 20


def test_gurobi_updates_in_place():
    cfg = default_config()
    g = make_backend(cfg, "gurobi")
    cases = instances(cfg, [(5, 6)], per_size=5, seed=6)
    for prob, ref in cases:
        sol = g.solve(prob)
        assert sol.objective == pytest.approx(ref.objective, rel=1e-9)
    assert g.builds == 1


def test_fixed_assignment_is_the_convex_qp_of_that_assignment():
    cfg = default_config()
    g = make_backend(cfg, "gurobi")
    (prob, ref), = instances(cfg, [(4, 5)], per_size=1, seed=7)
    best = ref.assignment()
    other = best.copy()
    other[[0, 1]] = other[[1, 0]]
    same = g.solve(prob, fixed_assignment=best)
    worse = g.solve(prob, fixed_assignment=other)
    assert same.objective == pytest.approx(ref.objective, rel=1e-9)
    assert not worse.ok or worse.objective >= ref.objective - 1e-9
    np.testing.assert_array_equal(worse.assignment() if worse.ok else other, other)
    free = g.solve(prob)  # bounds restored after a fixed solve
    assert free.objective == pytest.approx(ref.objective, rel=1e-9)


def test_gurobi_licence_refusal_is_reported():
    cfg = default_config()
    g = make_backend(cfg, "gurobi")
    ctl = Controller(cfg, PAPER_FEATURES, 10, 10)
    prob = ctl.problem(random_snapshot(np.random.default_rng(8), 10, 10))
    assert prob.n_variables() > 200
    try:
        sol = g.solve(prob)
    except BackendUnavailable as exc:
        assert "licence" in str(exc)
    else:  # a full licence: then it must simply solve
        assert sol.status in ("optimal", "infeasible", "timeout")
