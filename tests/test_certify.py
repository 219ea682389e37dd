"""The gurobi backend's certified shortcut is exact: the assignment lower bounds are valid bounds,
and with certification on the backend returns the MIQP's own answer, tick after tick."""

from __future__ import annotations

import dataclasses

import msgspec
import numpy as np
import pytest

from builders import OBJ_REL, U_TOL, random_assignments, random_snapshot, with_silent_usv_and_lost_uav
from cduuf_mav.config import default_config, load_config
from cduuf_mav.controller import Controller
from cduuf_mav.fleet import PAPER_FEATURES, FleetSnapshot
from cduuf_mav.miqp import make_backend
from cduuf_mav.miqp.bounds import assignment_lower_bounds, refined_lower_bounds, second_best_bound
from cduuf_mav.scenario import load_scenario


@pytest.mark.parametrize("profile", ["default", "literal"])
def test_lower_bounds_never_exceed_the_qp_of_an_assignment(profile):
    cfg = load_config(overrides={"profile": profile, "backend": "gurobi", "certify_assignment": False})
    rng = np.random.default_rng(11)
    be = make_backend(cfg, "gurobi")
    checked = 0
    for n_a, n_s in [(2, 3), (3, 4), (5, 6)]:
        ctl = Controller(cfg, PAPER_FEATURES, n_a, n_s)
        for _ in range(15):
            snap = random_snapshot(rng, n_a, n_s, spread=float(rng.uniform(5, 60)))
            prob = ctl.problem(with_silent_usv_and_lost_uav(snap, rng))
            cheap, refined = assignment_lower_bounds(prob), refined_lower_bounds(prob)
            assert np.all(refined[np.isfinite(cheap)] >= cheap[np.isfinite(cheap)] - 1e-12)
            for a in random_assignments(prob, rng, 25):
                sol = be.solve(prob, fixed_assignment=a)
                if not sol.ok:
                    continue
                rows = np.flatnonzero(prob.controlled)
                tol = 1e-7 * (1 + abs(sol.objective))
                assert refined[rows, a[rows]].sum() <= sol.objective + tol
                assert cheap[rows, a[rows]].sum() <= sol.objective + tol
                checked += 1
    assert checked >= 100


def test_second_best_bound_is_the_best_other_assignment():
    low = np.array([[1.0, 5.0, 9.0], [2.0, 1.0, np.inf]])
    ctl = np.array([True, True])
    # assignments of 2 UAVs to 3 USVs: (0,1)=2 (0,2) inf (1,0)=7 (2,0)=11 (2,1)=10 ...
    assert second_best_bound(low, np.array([0, 1]), ctl) == pytest.approx(7.0)
    assert second_best_bound(low[:1], np.array([0]), ctl[:1]) == pytest.approx(5.0)
    assert second_best_bound(np.array([[3.0, np.inf]]), np.array([0]), np.array([True])) == np.inf


def _closed_loop_snapshots(name: str, profile: str, seconds: float) -> tuple[list[FleetSnapshot], object, object]:
    """A scenario flown in closed loop (``cduuf_mav.sim.simulate``, gurobi, certification off):
    every tick's snapshot."""
    from cduuf_mav.sim import simulate

    sc = msgspec.structs.replace(load_scenario(name), duration_s=seconds)
    cfg = load_config(overrides={**sc.controller, "profile": profile, "backend": "gurobi", "certify_assignment": False})
    snaps: list[FleetSnapshot] = []
    simulate(sc, cfg, seed=0, on_tick=lambda snap, result: snaps.append(snap))
    return snaps, sc, cfg


@pytest.mark.parametrize("name,profile,seconds", [("paper-sinusoid", "default", 8.0), ("paper-circles", "literal", 4.0)])
def test_certified_ticks_equal_branch_and_bound(name, profile, seconds):
    snaps, sc, cfg = _closed_loop_snapshots(name, profile, seconds)
    on = Controller(msgspec.structs.replace(cfg, certify_assignment=True), sc.feature_rules, snaps[0].n_uav, snaps[0].n_usv)
    off = Controller(cfg, sc.feature_rules, snaps[0].n_uav, snaps[0].n_usv)
    for snap in snaps:
        a, b = on.tick(snap), off.tick(snap)
        assert a.assignment == b.assignment, snap.t_s
        assert a.diagnostics.status == b.diagnostics.status
        np.testing.assert_allclose(a.accel_enu_mps2, b.accel_enu_mps2, atol=U_TOL)
        assert a.diagnostics.objective == pytest.approx(b.diagnostics.objective, rel=OBJ_REL)
    counts = on._backend.counts
    assert counts["certified"] >= 0.8 * len(snaps), counts  # the shortcut is what answers most ticks
    assert off._backend.counts["certified"] == 0


@pytest.mark.parametrize("corridor", [False, True])
def test_certification_never_accepts_a_worse_assignment(corridor):
    """Random unrelated instances in a row: the incumbent of one is usually not optimal for the
    next; whatever the backend answers must be the MIQP's optimum. With the approach corridor on,
    these random states (UAVs low and far from the decks) leave the certificate nothing to prove
    (on the paper flights it still answers 1481 of 1501 ticks): agreement is asserted, not use."""
    cfg = default_config(corridor=corridor)
    rng = np.random.default_rng(5)
    on = make_backend(msgspec.structs.replace(cfg, certify_assignment=True), "gurobi")
    off = make_backend(msgspec.structs.replace(cfg, certify_assignment=False), "gurobi")
    ctl = Controller(cfg, PAPER_FEATURES, 4, 5)
    base = random_snapshot(rng, 4, 5)
    n_ok = 0
    answers = set()
    for k in range(60):  # slow drift with occasional jumps
        jump = k % 10 == 0
        q = base.uav_position_enu_m + (rng.normal(scale=20.0, size=(4, 3)) if jump else rng.normal(scale=0.05, size=(4, 3)))
        base = dataclasses.replace(base, uav_position_enu_m=q)
        prob = ctl.problem(base)
        a, b = on.solve(prob), off.solve(prob)
        assert a.status == b.status
        if b.ok:
            n_ok += 1
            answers.add(tuple(b.assignment()))
            assert a.objective == pytest.approx(b.objective, rel=OBJ_REL)
            if not np.array_equal(a.assignment(), b.assignment()):  # only a tie may differ
                alt = off.solve(prob, fixed_assignment=a.assignment())
                assert alt.objective == pytest.approx(b.objective, rel=OBJ_REL)
    # the jumps change the optimal assignment: the previous one is then not what gets proven
    assert n_ok >= 40 and len(answers) >= 2
    assert on.counts["certified"] > 0 or corridor, on.counts


def test_second_best_bound_with_threshold_decides_like_the_exact_one():
    rng = np.random.default_rng(3)
    decided = 0
    for _ in range(2000):
        n_a = int(rng.integers(1, 6))
        n_s = int(rng.integers(n_a, 8))
        low = rng.uniform(0, 10, (n_a, n_s))
        low[rng.random((n_a, n_s)) < 0.2] = np.inf
        a = rng.permutation(n_s)[:n_a]
        if np.isinf(low[np.arange(n_a), a]).any():
            continue
        ctl = np.ones(n_a, dtype=bool)
        exact = second_best_bound(low, a, ctl)
        thr = float(rng.uniform(0, 50))
        quick = second_best_bound(low, a, ctl, at_least=thr)
        assert (quick >= thr) == (exact >= thr)
        assert quick <= exact + 1e-12  # a lower bound of the exact minimum
        decided += 1
    assert decided > 1000


def test_a_nan_bound_certifies_nothing():
    low = np.array([[1.0, np.nan], [5.0, 1.0]])
    assert second_best_bound(low, np.array([0, 1]), np.array([True, True]), at_least=0.0) == -np.inf


def test_scip_backend_certified_ticks_equal_gurobi():
    """The licence-free backend's shortcut (QP on Clarabel, same bounds) gives gurobi's answers."""
    snaps, sc, cfg = _closed_loop_snapshots("paper-sinusoid", "default", 2.4)
    scip = make_backend(msgspec.structs.replace(cfg, certify_assignment=True), "scip")
    ref = make_backend(cfg, "gurobi")
    ctl = Controller(cfg, sc.feature_rules, snaps[0].n_uav, snaps[0].n_usv)
    compared = 0
    for snap in snaps:
        prob = ctl.problem(snap)
        a, b = scip.solve(prob), ref.solve(prob)
        if a.ok and b.ok:
            compared += 1
            np.testing.assert_array_equal(a.assignment(), b.assignment())
            np.testing.assert_allclose(a.u, b.u, atol=5e-4)  # Clarabel's u: ~1e-4 of gurobi's
            assert a.objective == pytest.approx(b.objective, rel=1e-5)
            assert prob.max_violation(a.u, a.delta, a.alpha) <= 1e-6
    assert compared >= 0.9 * len(snaps)
    assert scip.counts["certified"] >= 0.8 * len(snaps), scip.counts


def test_clarabel_fixed_qp_matches_gurobi_onrandom_assignments():
    from cduuf_mav.miqp.fixed_qp import solve_fixed_qp

    cfg = load_config(overrides={"backend": "gurobi", "certify_assignment": False})
    rng = np.random.default_rng(21)
    be = make_backend(cfg, "gurobi")
    ctl = Controller(cfg, PAPER_FEATURES, 4, 5)
    checked = 0
    for _ in range(12):
        prob = ctl.problem(random_snapshot(rng, 4, 5, spread=float(rng.uniform(5, 60))))
        for a in random_assignments(prob, rng, 6):
            g, c = be.solve(prob, fixed_assignment=a), solve_fixed_qp(prob, a)
            assert g.status == c.status or not (g.ok or c.ok)
            if g.ok and c.ok:
                assert c.objective == pytest.approx(g.objective, rel=1e-5, abs=1e-7)
                assert prob.max_violation(c.u, c.delta, c.alpha) <= 1e-6
                checked += 1
    assert checked >= 20


@pytest.mark.parametrize("profile", ["default", "literal"])
def test_bounded_enumeration_finds_the_miqp_optimum(profile):
    from cduuf_mav.miqp.fixed_qp import solve_fixed_qp
    from cduuf_mav.miqp.strategy import best_by_enumeration

    cfg = load_config(overrides={"profile": profile, "backend": "gurobi", "certify_assignment": False})
    rng = np.random.default_rng(17)
    ref = make_backend(cfg, "gurobi")
    found = 0
    for n_a, n_s in [(2, 3), (3, 4), (4, 5)]:
        ctl = Controller(cfg, PAPER_FEATURES, n_a, n_s)
        for _ in range(6):
            prob = ctl.problem(random_snapshot(rng, n_a, n_s, spread=float(rng.uniform(5, 40))))
            b = ref.solve(prob)
            e = best_by_enumeration(prob, lambda a: solve_fixed_qp(prob, a), 1e-5, max_qps=10_000)
            assert (e is not None) == b.ok
            if b.ok:
                found += 1
                # Clarabel's QP values: within 4e-7 of gurobi's on the default profile, but up
                # to 4e-5 above them on the literal one (unpriced matched slack, kappa^2 l = 1e5
                # coupling: its u is ~1e-4 off and the exact slacks at that u cost more)
                rel = 1e-5 if profile == "default" else 1e-4
                assert e.objective == pytest.approx(b.objective, rel=rel, abs=1e-7)
                if not np.array_equal(e.assignment(), b.assignment()):  # a tie only
                    alt = ref.solve(prob, fixed_assignment=e.assignment())
                    assert alt.objective == pytest.approx(b.objective, rel=rel)
    assert found >= 12


def test_scip_backend_flies_the_sinusoid_start_without_branch_and_bound():
    """Closed loop on the licence-free backend: the first 2 s (no previous assignment at t = 0,
    UAVs far from every USV) are answered by the certificate or the enumeration, none times out."""
    from cduuf_mav.sim import simulate

    sc = msgspec.structs.replace(load_scenario("paper-sinusoid"), duration_s=2.0)
    cfg = load_config(overrides={**sc.controller, "backend": "scip"})
    res = simulate(sc, cfg, seed=0)
    summary = res.summary()
    assert res.backend == "scip"
    assert summary["fallback_ticks"] == 0 and summary["status_counts"] == {"optimal": 101}, summary
    assert summary["assignment_segments"][0]["assignment"] == [2, 4, 3, 6, 5]  # gurobi's, seed 0


def test_prewarm_changes_no_decision():
    """Controller.prewarm before every tick (on the previous sample, as the ground station
    does): bitwise the same commands and assignments as without it."""
    snaps, sc, cfg = _closed_loop_snapshots("paper-sinusoid", "default", 4.0)
    cfg = msgspec.structs.replace(cfg, certify_assignment=True)
    warm = Controller(cfg, sc.feature_rules, snaps[0].n_uav, snaps[0].n_usv)
    cold = Controller(cfg, sc.feature_rules, snaps[0].n_uav, snaps[0].n_usv)
    for k, snap in enumerate(snaps):
        warm.prewarm(snaps[max(k - 1, 0)])
        a, b = warm.tick(snap), cold.tick(snap)
        assert a.assignment == b.assignment
        assert np.array_equal(a.accel_enu_mps2, b.accel_enu_mps2), snap.t_s
    warm.prewarm(dataclasses.replace(snaps[0], uav_position_enu_m=np.full((5, 3), np.nan)))  # bad input: no raise
