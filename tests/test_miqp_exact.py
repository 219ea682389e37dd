"""The ``exact`` backend (cduuf_mav/miqp/exact_backend.py) equals gurobipy's (17) (the project's
gurobi branch-and-bound model, certificate off) on the cross-check suite's instances, including
the ones hard compatibility makes infeasible; its pruning of CBF rows is an implication of the
box; at a deadline it answers with a valid proven gap."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from builders import (
    BB_SIZES,
    GUROBI_SIZES,
    REL,
    exhaustive_optimum,
    random_assignments,
    random_snapshot,
    same_or_tied,
    with_silent_usv_and_lost_uav,
)
from builders import gurobi_instances as instances
from cduuf_mav.config import default_config, literal_config
from cduuf_mav.controller import Controller
from cduuf_mav.fleet import PAPER_FEATURES, FleetSnapshot
from cduuf_mav.miqp import make_backend
from cduuf_mav.miqp.blocks import interaction_graph

pytest.importorskip("gurobipy")


def packed(snap: FleetSnapshot, rng: np.random.Generator) -> FleetSnapshot:
    """``snap`` with UAV pairs (0, 1), (2, 3), ... placed 1.05-1.3 m apart and closing at 2.5-5
    m/s: their CBF rows bind (random starts 25-30 m up rarely couple anyone)."""
    q, p = snap.uav_position_enu_m.copy(), snap.uav_velocity_enu_mps.copy()
    for a in range(0, snap.n_uav - 1, 2):
        ang = rng.uniform(0, 2 * np.pi)
        n = np.array([np.cos(ang), np.sin(ang), 0.0])
        q[a + 1] = q[a] + rng.uniform(1.05, 1.3) * n
        p[a + 1] = p[a] - rng.uniform(2.5, 5.0) * n  # q_a - q_b = -d n, p_a - p_b = v n: closing
    return dataclasses.replace(snap, uav_position_enu_m=q, uav_velocity_enu_mps=p)


def _agree(gb, ex, prob, g, e) -> None:
    assert e.status == g.status, (e.status, g.status, e.message)
    if g.ok:
        assert e.objective == pytest.approx(g.objective, rel=REL, abs=1e-7)
        assert prob.objective(e.u, e.delta, e.alpha) == pytest.approx(e.objective, rel=1e-9, abs=1e-9)
        assert prob.max_violation(e.u, e.delta, e.alpha) < 1e-6
        assert prob.admits_assignment(e.assignment())
        assert same_or_tied(gb, prob, g, e)
        assert e.extra["gap"] == 0.0


@pytest.mark.parametrize("profile", ["default", "literal"])
def test_exact_equals_gurobi_on_the_cross_check_instances(profile):
    """test_miqp_backends' 54 random feasible instances (2 x 2 .. 6 x 7, same seeds) of each
    profile: the same status and (17a) value (1e-6 relative) as gurobi's branch and bound, the
    same assignment or a tie, every row of (17) met."""
    mk = default_config if profile == "default" else literal_config
    cfg = mk(time_limit_s=30.0, certify_assignment=False)
    cases = instances(mk(time_limit_s=30.0), GUROBI_SIZES, per_size=6, seed=1 if profile == "default" else 2)
    gb, ex = make_backend(cfg, "gurobi"), make_backend(cfg, "exact")
    for prob, _ in cases:
        g, e = gb.solve(prob), ex.solve(prob)
        assert g.extra["path"] == "miqp"
        _agree(gb, ex, prob, g, e)


@pytest.mark.parametrize("profile", ["default", "literal"])
def test_exact_equals_gurobi_and_brute_force_with_binding_cbf_and_hard_compatibility(profile):
    """The brute-force suite of test_miqp_backends (2 x 2 .. 3 x 4, seeds 21/22, every other
    instance packed at 8 m so the CBF rows bind) plus lost UAVs and silent USVs: status and value
    equal to gurobi's branch and bound and to brute force; the instances hard compatibility makes
    infeasible are proven infeasible (5 in the default profile, as in that suite)."""
    mk = default_config if profile == "default" else literal_config
    cfg = mk(time_limit_s=30.0, certify_assignment=False)
    gb, ex = make_backend(cfg, "gurobi"), make_backend(cfg, "exact")
    rng = np.random.default_rng(21 if profile == "default" else 22)
    infeasible = coupled = 0
    for n_a, n_s in BB_SIZES:
        ctl = Controller(cfg, PAPER_FEATURES, n_a, n_s)
        for k in range(3):
            prob = ctl.problem(random_snapshot(rng, n_a, n_s, spread=8.0 if k == 1 else 30.0))
            best, g, e = exhaustive_optimum(gb, prob), gb.solve(prob), ex.solve(prob)
            _agree(gb, ex, prob, g, e)
            infeasible += best is None
            if best is not None:
                assert e.objective == pytest.approx(best.objective, rel=REL, abs=1e-7)
            coupled += interaction_graph(prob).coupled > 0
    assert infeasible == (5 if profile == "default" else 0)
    rng = np.random.default_rng(23)
    for n_a, n_s in [(3, 4), (4, 5), (5, 6)]:
        ctl = Controller(cfg, PAPER_FEATURES, n_a, n_s)
        for k in range(6):
            snap = random_snapshot(rng, n_a, n_s, spread=6.0 if k % 2 else 30.0)
            snap = with_silent_usv_and_lost_uav(packed(snap, rng) if k % 3 else snap, rng, 0.6)
            prob = ctl.problem(snap)
            g, e = gb.solve(prob), ex.solve(prob)
            _agree(gb, ex, prob, g, e)
            coupled += interaction_graph(prob).coupled > 0
    assert coupled >= 6  # the coupled-component QPs and the Lagrangian bounds were exercised


def test_the_fixed_assignment_qp_by_components_equals_gurobis():
    """``solve_qp`` (the QP of one assignment, per component) equals gurobi's QP model on random
    assignments of packed instances, infeasible ones included."""
    cfg = default_config(certify_assignment=False, assignment_qp="backend")
    gb, ex = make_backend(cfg, "gurobi"), make_backend(cfg, "exact")
    rng = np.random.default_rng(24)
    checked = infeasible = coupled = 0
    for n_a, n_s in [(3, 4), (5, 6)]:
        ctl = Controller(default_config(hard_compatibility=False), PAPER_FEATURES, n_a, n_s)
        for _ in range(6):
            prob = ctl.problem(packed(random_snapshot(rng, n_a, n_s, spread=5.0), rng))
            coupled += interaction_graph(prob).coupled
            for a in random_assignments(prob, rng, 6):
                g, e = gb.solve(prob, fixed_assignment=a), ex.solve(prob, fixed_assignment=a)
                assert e.status == g.status, (g.status, e.status, e.message)
                if g.ok:
                    assert e.objective == pytest.approx(g.objective, rel=REL, abs=1e-7)
                    assert prob.max_violation(e.u, e.delta, e.alpha) < 1e-6
                    np.testing.assert_allclose(e.u, g.u, atol=1e-4)
                    checked += 1
                else:
                    infeasible += 1
    assert checked >= 20 and coupled >= 6 and infeasible >= 1


def test_pruned_cbf_rows_hold_everywhere_in_the_box():
    """A CBF row the interaction graph drops is met at every point of the box (sampled at its
    corners and at random points); the kept ones are what couples UAVs."""
    cfg = default_config()
    rng = np.random.default_rng(25)
    pruned_total = 0
    for n_a, n_s in [(6, 7), (12, 13)]:
        ctl = Controller(cfg, PAPER_FEATURES, n_a, n_s)
        for spread in (4.0, 15.0, 40.0):
            prob = ctl.problem(packed(random_snapshot(rng, n_a, n_s, spread=spread), rng))
            graph = interaction_graph(prob)
            kept = np.zeros(prob.n_pairs, dtype=bool)
            for r in graph.rows:
                kept[r] = True
            lb, ub = prob.u_bounds()
            for _ in range(200):
                u = rng.uniform(lb, ub)
                corner = np.where(rng.random(lb.shape) < 0.5, lb, ub)
                for pt in (u, corner):
                    lhs = np.einsum("pa,pa->p", prob.cbf_g, pt[prob.cbf_pairs[:, 0]] - pt[prob.cbf_pairs[:, 1]])
                    assert np.all(lhs[~kept] <= prob.cbf_rhs[~kept] + 1e-9)
            pruned_total += graph.pruned
            for c, members in enumerate(graph.members):
                for r in graph.rows[c]:
                    assert {int(x) for x in prob.cbf_pairs[r]} <= set(members)
    assert pruned_total > 0


def test_a_deadline_gives_a_feasible_answer_with_a_valid_gap_on_50x51():
    """50 UAVs x 51 USVs packed on 30 m: with the previous assignment as the start and the
    deadline already reached, the answer is that assignment's QP, status feasible (or optimal
    when the gap closed) with gap = value - bound >= 0, and the bound is below the optimum the
    unbounded search proves; with no start, the same deadline gives a timeout."""
    cfg = default_config(certify_assignment=False)
    ex = make_backend(cfg, "exact")
    ctl = Controller(cfg, PAPER_FEATURES, 50, 51)
    prob = ctl.problem(random_snapshot(np.random.default_rng(26), 50, 51, spread=30.0))
    full = ex.backend.solve_miqp(prob, time.perf_counter() + 600.0, None)
    assert full.ok, full.message
    start = np.roll(full.assignment(), 1)  # some other admissible assignment
    if not prob.admits_assignment(start):
        start = full.assignment()
    late = ex.backend.solve_miqp(prob, time.perf_counter(), start)
    assert late.status in ("feasible", "optimal")
    assert late.extra["gap"] >= 0.0 and late.extra["bound"] <= full.objective + 1e-9 * (1 + abs(full.objective))
    assert late.objective >= full.objective - 1e-9 * (1 + abs(full.objective))
    assert prob.max_violation(late.u, late.delta, late.alpha) < 1e-6
    if late.status == "feasible":
        assert late.extra["gap_rel"] > 0
    none = make_backend(cfg, "exact").backend.solve_miqp(prob, time.perf_counter(), None)
    assert none.status == "timeout"
