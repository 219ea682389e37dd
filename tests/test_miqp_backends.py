"""The MIQP (17) on every backend: random feasible instances agree; reformulations equal the
literal model; the backends update in place and report licence refusals."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from builders import (
    BB_SIZES,
    GUROBI_SIZES,
    REL,
    REL_SCIP,
    exhaustive_optimum,
    gurobi_refuses_qp_of,
    random_snapshot,
    same_or_tied,
)
from builders import gurobi_instances as instances
from cduuf_mav.config import default_config, literal_config
from cduuf_mav.controller import Controller
from cduuf_mav.fleet import PAPER_FEATURES
from cduuf_mav.miqp import BackendUnavailable, make_backend


@pytest.mark.parametrize("profile", ["default", "literal"])
def test_cvxpy_agrees_with_gurobi_on_random_instances(profile):
    """Three statements of (17) agree on 54 random instances: the gurobi backend as it runs
    (the certified shortcut where it proves the answer, its MIQP otherwise: ``ref``), the gurobi
    backend's own branch-and-bound model (certificate off: path "miqp" every time) and cvxpy's
    statement on Gurobi. cvxpy on another MIQP solver: test_cvxpy_on_scip_agrees_with_gurobi."""
    # generous time limit: this checks agreement, not speed (the machine may be loaded)
    mk = default_config if profile == "default" else literal_config
    cfg = mk(time_limit_s=30.0)
    cases = instances(cfg, GUROBI_SIZES, per_size=6, seed=1 if profile == "default" else 2)
    assert len(cases) == 6 * len(GUROBI_SIZES)
    paths = Counter(ref.extra["path"] for _, ref in cases)
    assert paths == {"certified": len(cases)}, paths  # every reference is the shortcut's: compared with B&B below
    cv = make_backend(cfg, "cvxpy")
    bb = make_backend(mk(time_limit_s=30.0, certify_assignment=False), "gurobi")
    for prob, ref in cases:
        own = bb.solve(prob)
        assert own.ok and own.extra["path"] == "miqp", own.message
        assert own.objective == pytest.approx(ref.objective, rel=REL, abs=1e-7)
        assert prob.max_violation(own.u, own.delta, own.alpha) < 1e-5
        assert same_or_tied(bb, prob, ref, own)
        sol = cv.solve(prob)
        assert sol.ok and cv.backend.solver_used == "GUROBI", sol.message
        assert sol.objective == pytest.approx(ref.objective, rel=REL, abs=1e-7)
        assert prob.objective(sol.u, sol.delta, sol.alpha) == pytest.approx(ref.objective, rel=REL, abs=1e-7)
        assert prob.max_violation(sol.u, sol.delta, sol.alpha) < 1e-5
        assert same_or_tied(cv, prob, ref, sol)
    assert bb.counts["miqp"] == len(cases)


@pytest.mark.parametrize("profile", ["default", "literal"])
def test_cvxpy_on_scip_agrees_with_gurobi(profile):
    """cvxpy's statement of (17) on SCIP (the one other MIQP-capable solver cvxpy has here:
    HIGHS, SCIPY, CLARABEL, OSQP and SCS refuse integer variables with a quadratic objective)
    agrees with the gurobi backend, within SCIP's stopping gap. Small fleets only: cvxpy's
    conic form takes SCIP 0.1-2 s on these, up to 30 s (its time limit) at 5 x 5."""
    pytest.importorskip("pyscipopt")
    mk = default_config if profile == "default" else literal_config
    cfg = mk(time_limit_s=30.0)
    cases = instances(cfg, BB_SIZES, per_size=1, seed=11 if profile == "default" else 12)
    cv = make_backend(cfg, "cvxpy")
    cv.backend.solvers = ["SCIP"]
    for prob, ref in cases:
        sol = cv.solve(prob)
        assert sol.ok and cv.backend.solver_used == "SCIP", sol.message
        assert sol.objective == pytest.approx(ref.objective, rel=REL_SCIP, abs=1e-6)
        assert prob.max_violation(sol.u, sol.delta, sol.alpha) < 1e-5
        assert same_or_tied(make_backend(cfg, "gurobi"), prob, ref, sol, rel=REL_SCIP)


def test_cvxpy_on_scip_reports_a_limit_as_timeout():
    """cvxpy maps SCIP's time and node limits to "optimal_inaccurate"; the backend must report
    them as a timeout, not as an optimum (before the fix: "optimal", at the best point found).
    A node limit of 1 stands in for the time limit, deterministically."""
    pytest.importorskip("pyscipopt")
    cfg = default_config(time_limit_s=30.0)
    (prob, ref), = instances(cfg, [(3, 4)], per_size=1, seed=1)
    cv = make_backend(cfg, "cvxpy")
    cv.backend.solvers = ["SCIP"]
    options = cv.backend._options

    def one_node(solver):
        out = options(solver)
        out["scip_params"]["limits/nodes"] = 1
        return out

    cv.backend._options = one_node
    with pytest.warns(UserWarning, match="inaccurate"):
        sol = cv.solve(prob)
    assert sol.status == "timeout" and sol.message == "cvxpy/SCIP: nodelimit", (sol.status, sol.message)
    cv.backend._options = options  # without the limit the same instance solves
    sol = cv.solve(prob)
    assert sol.ok and sol.objective == pytest.approx(ref.objective, rel=REL_SCIP, abs=1e-6)


def test_scip_agrees_with_gurobi_on_random_instances():
    """The scip backend as it runs: on these 60 instances its certified shortcut answers every
    one (its QPs by the dual method; its own branch and bound is tested on its own in
    test_scip_branch_and_bound_equals_brute_force), none times out, and every answer agrees."""
    cfg = default_config(time_limit_s=10.0)
    cases = instances(cfg, BB_SIZES, per_size=15, seed=3)
    sc = make_backend(cfg, "scip")
    for prob, ref in cases:
        sol = sc.solve(prob)
        assert sol.ok, sol.message
        assert sol.objective == pytest.approx(ref.objective, rel=REL_SCIP, abs=1e-6)
        assert prob.max_violation(sol.u, sol.delta, sol.alpha) < 1e-5
        assert same_or_tied(sc, prob, ref, sol, rel=REL_SCIP)
    assert sc.counts == {"certified": len(cases), "enumerated": 0, "miqp": 0, "fixed": 0}
    assert sc.builds == 0  # every answer certified: SCIP's model is built only for its branch and bound





@pytest.mark.parametrize("profile", ["default", "literal"])
def test_scip_branch_and_bound_equals_brute_force(profile):
    """SCIP's own branch and bound, which the certificate and the enumeration otherwise pre-empt
    on every instance of the agreement test: with ``certify_assignment`` off neither runs (every
    solve is path "miqp"). On random 2 x 2 .. 3 x 4 instances, the ones with no compatible
    feasible assignment included (hard compatibility, default profile), its status equals brute
    force's and gurobi's branch and bound's, and its value is brute force's optimum within
    SCIP's stopping gap (relative 1e-5: never below the optimum by more than the tolerances,
    never above by more than the gap). One backend per profile: each fleet shape's first solve
    is cold (no previous assignment), the later ones warm from the previous assignment's QP.
    Before the fix SCIP returned an incompatible assignment as "optimal" on every instance that
    hard compatibility makes infeasible, and on the literal profile (unscaled (17d), CBF right
    sides ~1e9) it stopped 0.1-5 % above the optimum as "optimal" or ran past 30 s."""
    mk = default_config if profile == "default" else literal_config
    cfg = mk(time_limit_s=30.0, certify_assignment=False)
    ref, gb, sc = make_backend(cfg, "gurobi"), make_backend(cfg, "gurobi"), make_backend(cfg, "scip")
    rng = np.random.default_rng(21 if profile == "default" else 22)
    infeasible = 0
    for n_a, n_s in BB_SIZES:
        ctl = Controller(cfg, PAPER_FEATURES, n_a, n_s)
        for k in range(3):
            prob = ctl.problem(random_snapshot(rng, n_a, n_s, spread=8.0 if k == 1 else 30.0))  # 8 m: CBF rows bind
            best = exhaustive_optimum(ref, prob)
            sol, g = sc.solve(prob), gb.solve(prob)
            assert sol.extra["path"] == "miqp" and g.extra["path"] == "miqp"
            if best is None:
                infeasible += 1
                assert sol.status == "infeasible" and g.status == "infeasible", (sol.status, sol.assignment() if sol.ok else None)
                continue
            assert sol.ok and g.ok, (sol.message, g.message)
            gap = (sol.objective - best.objective) / (1.0 + abs(best.objective))
            assert -1e-7 <= gap <= 1e-5, (n_a, n_s, k, sol.objective, best.objective)
            assert prob.max_violation(sol.u, sol.delta, sol.alpha) < 1e-6
            assert same_or_tied(ref, prob, best, sol, rel=1e-5)
            assert g.objective == pytest.approx(best.objective, rel=REL, abs=1e-7)
            assert same_or_tied(ref, prob, best, g)
    assert sc.counts == {"certified": 0, "enumerated": 0, "miqp": 3 * len(BB_SIZES), "fixed": 0}
    assert sc.builds == len(BB_SIZES)  # one model per fleet shape, updated in place in between
    assert infeasible == (5 if profile == "default" else 0)  # the literal profile has no hard compatibility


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
            assert same_or_tied(ref_b, ctl.problem(snap), b, a)
    assert n >= 20


def test_gurobi_updates_in_place():
    cfg = default_config(certify_assignment=False)  # branch and bound every time: its model is used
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
    """A 10 x 10 fleet's MIQP has 240 variables. Under a size-limited licence (the probe
    gurobi_refuses_qp_of says which) the first solve raises BackendUnavailable naming the licence; under a full one it
    solves to the optimum. certify_assignment off: with it the certified shortcut (its QPs by the
    dual method, no gurobi model) answers this instance and the MIQP is never built."""
    cfg = default_config(certify_assignment=False)
    ctl = Controller(cfg, PAPER_FEATURES, 10, 10)
    prob = ctl.problem(random_snapshot(np.random.default_rng(9), 10, 10))
    assert prob.n_variables() == 3 * 10 + 2 * 10 * 10 + 10  # u, delta, alpha, s
    ref = make_backend(default_config(), "gurobi").solve(prob)  # proven optimal without a gurobi model
    assert ref.ok and ref.extra["path"] == "certified"
    g = make_backend(cfg, "gurobi")
    if gurobi_refuses_qp_of(prob.n_variables()):
        with pytest.raises(BackendUnavailable, match="licence refuses the model: Model too large for size-limited"):
            g.solve(prob)
        assert g.counts == {"certified": 0, "enumerated": 0, "miqp": 1, "fixed": 0}  # refused by branch and bound's model
        assert not gurobi_refuses_qp_of(200)  # and the limit is the pip licence's 200 (not some other refusal)
    else:  # a full licence: branch and bound solves it to the certified optimum
        sol = g.solve(prob)
        assert sol.ok and sol.extra["path"] == "miqp", sol.message
        assert sol.objective == pytest.approx(ref.objective, rel=REL, abs=1e-7)
        assert same_or_tied(g, prob, ref, sol)
