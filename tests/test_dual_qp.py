"""The dual active-set QP of one assignment (cduuf_mav/miqp/dual_qp.py) against gurobi's QP
model of the same assignment: same command, same (17a) value, feasible for every row of (17),
on random instances of both profiles, with silent USVs and lost UAVs; and where it does not
apply it says so (None) instead of answering."""

from __future__ import annotations

import numpy as np
import pytest

from builders import OBJ_REL, U_TOL, random_assignments, random_snapshot, with_silent_usv_and_lost_uav
from cduuf_mav.config import load_config
from cduuf_mav.controller import Controller
from cduuf_mav.fleet import PAPER_FEATURES
from cduuf_mav.miqp import make_backend
from cduuf_mav.miqp.dual_qp import DualQPs, build, solve_assignment_qp


@pytest.mark.parametrize("profile", ["default", "literal"])
def test_dual_qp_equals_gurobis_qp_of_the_assignment(profile):
    cfg = load_config(overrides={"profile": profile, "backend": "gurobi", "assignment_qp": "backend"})
    rng = np.random.default_rng(5)
    grb = make_backend(cfg, "gurobi")
    checked = none = infeasible = 0
    for n_a, n_s in [(1, 2), (2, 3), (3, 4), (5, 6)]:
        ctl = Controller(cfg, PAPER_FEATURES, n_a, n_s)
        for _ in range(12):
            snap = random_snapshot(rng, n_a, n_s, spread=float(rng.uniform(3, 60)))
            prob = ctl.problem(with_silent_usv_and_lost_uav(snap, rng))
            for a in random_assignments(prob, rng, 8):
                g, d = grb.solve(prob, fixed_assignment=a), solve_assignment_qp(prob, a)
                if d is None:
                    none += 1
                    assert build(prob, a) is None
                    continue
                if not g.ok:
                    assert not d.ok, (g.status, d.status)
                    infeasible += 1
                    continue
                assert d.ok, d.message
                np.testing.assert_allclose(d.u, g.u, atol=U_TOL)
                assert d.objective == pytest.approx(g.objective, rel=OBJ_REL, abs=1e-9)
                assert d.objective <= g.objective * (1 + 1e-9) + 1e-9  # exact: never above gurobi's
                assert d.objective == pytest.approx(prob.objective(d.u, d.delta, d.alpha), rel=1e-9, abs=1e-12)
                assert prob.max_violation(d.u, d.delta, d.alpha) <= 1e-7
                checked += 1
    if profile == "default":
        assert none == 0  # the priced matched slack always gives d a cost
        assert checked >= 100 and infeasible >= 1, (checked, none, infeasible)
    else:  # random assignments onto incompatible USVs (priced, allowed here) are left to gurobi
        assert checked >= 40, (checked, none, infeasible)


def test_layouts_are_kept_and_reused():
    cfg = load_config(overrides={"backend": "gurobi"})
    rng = np.random.default_rng(9)
    ctl = Controller(cfg, PAPER_FEATURES, 3, 4)
    qps = DualQPs(kept=2)
    for _ in range(50):
        prob = ctl.problem(random_snapshot(rng, 3, 4, spread=20.0))
        found = list(random_assignments(prob, rng, 4))
        if len(found) == 4:
            break
    a, others = found[0], found[1:]
    first = qps.solve(prob, a)
    for _ in range(3):
        again = qps.solve(prob, a)
        assert np.array_equal(again.u, first.u) and again.objective == first.objective  # a function of the tick
    assert qps.builds == 1
    for b in others:
        qps.solve(prob, b)
    assert len(qps._layouts) == 2


def test_incompatible_matched_pair_without_slack_price_is_left_to_the_backend():
    """Literal profile (no priced matched slack): an assignment onto an incompatible USV gives
    its matched slack no cost, so the method does not apply and says so."""
    cfg = load_config(overrides={"profile": "literal", "backend": "gurobi"})
    rng = np.random.default_rng(3)
    ctl = Controller(cfg, PAPER_FEATURES, 2, 3)
    for _ in range(30):
        prob = ctl.problem(random_snapshot(rng, 2, 3, spread=20.0))
        bad = np.flatnonzero(prob.m[:, 0] == 0)
        if bad.size and prob.controlled.all():
            a = np.array([bad[0], (bad[0] + 1) % 3])
            assert solve_assignment_qp(prob, a) is None
            return
    pytest.skip("no incompatible pair drawn")
