"""A new backend is one class plus one registry entry: a trivial reference backend (every
assignment's QP on Clarabel, the best kept; tiny fleets only), written here against the
protocol of cduuf_mav/miqp/strategy.py and the rows of cduuf_mav/miqp/rows.py, registered for
the test, passes the agreement checks of tests/test_miqp_backends.py against gurobi and flies
closed-loop ticks through the Controller; the registry is what the configuration, make_backend
and docs/controller.md's backend list derive from."""

from __future__ import annotations

import itertools
from collections import Counter
from pathlib import Path

import clarabel
import numpy as np
import pytest
import scipy.sparse as sp

from builders import BB_SIZES, REL_SCIP, exhaustive_optimum, random_snapshot, same_or_tied
from cduuf_mav.config import ConfigError, default_config, literal_config
from cduuf_mav.controller import Controller
from cduuf_mav.fleet import PAPER_FEATURES
from cduuf_mav.miqp import Capabilities, Solution, TickProblem, make_backend, registry
from cduuf_mav.miqp.problem import assignment_to_alpha


class ReferenceBackend:
    """(17) by brute force: ``solve_qp`` translates ``Rows.fixed`` for Clarabel,
    ``solve_miqp`` tries every admissible assignment. The whole of a backend."""

    name = "reference"
    capabilities = Capabilities(certify_margin=1e-5)  # Clarabel's QP values: ~1e-7 relative
    builds = 0

    def __init__(self, config) -> None:
        self.qps = 0

    def solve_qp(self, prob: TickProblem, assign: np.ndarray) -> Solution:
        rows = prob.rows(scaled=True).fixed(assign)
        row, col, val, rhs, _ = rows.coo()  # a fixed-assignment form has no equality rows
        eye = sp.identity(rows.n, format="csc")
        a = sp.vstack([sp.csc_matrix((val, (row, col)), shape=(rhs.size, rows.n)), eye, -eye], format="csc")
        b = np.concatenate([rhs, rows.ub, -rows.lb])
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-10
        res = clarabel.DefaultSolver(sp.diags(2.0 * rows.p, format="csc"), rows.c, a, b,
                                     [clarabel.NonnegativeConeT(b.size)], settings).solve()
        self.qps += 1
        status = str(res.status)
        if status not in ("Solved", "AlmostSolved"):
            return Solution(status="infeasible" if "Infeasible" in status else "error", message=f"reference: {status}")
        x = np.clip(np.asarray(res.x), rows.lb, rows.ub)
        u, delta, _, _ = rows.split(x)
        alpha = assignment_to_alpha(np.asarray(assign), prob.n_s)
        return Solution(status="optimal", u=u, delta=delta, alpha=alpha, objective=rows.objective(x))

    def solve_miqp(self, prob: TickProblem, deadline: float, start: np.ndarray | None) -> Solution:
        best = Solution(status="infeasible", message="reference: no admissible assignment is feasible")
        ctl = np.flatnonzero(prob.controlled)
        for perm in itertools.permutations(range(prob.n_s), ctl.size):
            assign = -np.ones(prob.n_a, dtype=int)
            assign[ctl] = perm
            if prob.admits_assignment(assign):
                sol = self.solve_qp(prob, assign)
                if sol.ok and (not best.ok or sol.objective < best.objective):
                    best = sol
        return best

    def prewarm_qp(self, prob: TickProblem, assign: np.ndarray | None) -> float | None:
        return None

    def close(self) -> None:
        return None


@pytest.fixture
def reference():
    """The reference backend in the registry for one test: the one entry a backend needs."""
    registry.register(registry.BackendSpec("reference", ReferenceBackend, "brute force over assignments on Clarabel",
                                           module="tests/test_backend_protocol.py"))
    yield "reference"
    registry.unregister("reference")


@pytest.mark.parametrize("profile", ["default", "literal"])
def test_reference_backend_agrees_with_gurobi(reference, profile):
    """Random 2 x 2 .. 3 x 4 instances (CBF rows binding on a third, hard compatibility
    infeasible on some in the default profile): with the certificate off every answer is the
    reference's own brute force; both agree with gurobi's branch and bound (status, value within
    Clarabel's accuracy, same or tied assignment) and pass the feasibility check. With the
    certificate on, the strategy's shortcut answers most ticks on the reference's QPs."""
    mk = default_config if profile == "default" else literal_config
    cfg_off = mk(time_limit_s=30.0, certify_assignment=False, assignment_qp="backend")
    ref = make_backend(cfg_off, "gurobi")
    own = make_backend(cfg_off, reference)
    on = make_backend(mk(time_limit_s=30.0, assignment_qp="backend"), reference)
    rng = np.random.default_rng(31 if profile == "default" else 32)
    statuses: Counter[str] = Counter()
    for n_a, n_s in BB_SIZES:
        ctl = Controller(cfg_off, PAPER_FEATURES, n_a, n_s)
        for k in range(6):
            prob = ctl.problem(random_snapshot(rng, n_a, n_s, spread=8.0 if k % 3 == 1 else 30.0))
            g = ref.solve(prob)
            for solver in (own, on):
                sol = solver.solve(prob)
                assert sol.status == g.status, (n_a, n_s, k, sol.status, g.status, sol.message)
                if g.ok:
                    assert sol.objective == pytest.approx(g.objective, rel=REL_SCIP, abs=1e-6)
                    assert prob.max_violation(sol.u, sol.delta, sol.alpha) < 1e-5
                    assert same_or_tied(ref, prob, g, sol, rel=REL_SCIP)
            statuses[g.status] += 1
    assert own.counts["miqp"] == sum(statuses.values()) and own.counts["certified"] == 0
    assert on.counts["certified"] >= 0.5 * statuses["optimal"], on.counts
    assert statuses["optimal"] >= 12
    if profile == "default":
        assert statuses["infeasible"] >= 1  # hard compatibility leaves no feasible assignment on some


def test_reference_backend_equals_brute_force_on_gurobis_qps(reference):
    """The reference's brute force and test_miqp_backends' (on gurobi's QP models) agree."""
    cfg = default_config(certify_assignment=False, assignment_qp="backend")
    own, grb = make_backend(cfg, reference), make_backend(cfg, "gurobi")
    rng = np.random.default_rng(33)
    for n_a, n_s in [(2, 3), (3, 3)]:
        ctl = Controller(cfg, PAPER_FEATURES, n_a, n_s)
        for _ in range(3):
            prob = ctl.problem(random_snapshot(rng, n_a, n_s, spread=10.0))
            best, sol = exhaustive_optimum(grb, prob), own.solve(prob)
            assert (best is None) == (not sol.ok)
            if best is not None:
                assert sol.objective == pytest.approx(best.objective, rel=REL_SCIP, abs=1e-6)


def test_a_registered_backend_is_a_configuration_choice(reference):
    """Registered: the configuration accepts it, the Controller flies ticks on it (switch
    checks and fallback rules included); unregistered: the configuration refuses the name."""
    from cduuf_mav.scenario import load_scenario

    sc = load_scenario("paper-sinusoid")
    cfg = default_config(backend=reference)
    ctl = Controller(cfg, sc.feature_rules, 5, 6)
    assert ctl.backend_name == "reference"
    q, p = sc.uav_initial_states(0)
    r = ctl.tick(sc.snapshot(0.0, q, p))
    grb = Controller(default_config(backend="gurobi"), sc.feature_rules, 5, 6).tick(sc.snapshot(0.0, q, p))
    assert r.diagnostics.status == "optimal" and r.diagnostics.backend == "reference"
    assert r.assignment == grb.assignment
    assert r.diagnostics.objective == pytest.approx(grb.diagnostics.objective, rel=1e-6)
    registry.unregister(reference)
    with pytest.raises(ConfigError, match="backend must be one of auto, gurobi, scip, cvxpy, exact, got 'reference'"):
        default_config(backend=reference)


def test_docs_list_the_registry():
    """docs/controller.md's backend list is the registry's (``python -m cduuf_mav.miqp.registry``)."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "controller.md").read_text()
    start, end = "<!-- backends: python -m cduuf_mav.miqp.registry -->\n", "<!-- /backends -->"
    assert start in text and end in text
    assert text.split(start, 1)[1].split(end, 1)[0] == registry.markdown()
    assert registry.names() == ("gurobi", "scip", "cvxpy", "exact")


class IgnoresForbidReference(ReferenceBackend):
    """A backend whose branch and bound ignores hard compatibility (what SCIP's did)."""

    name = "ignores-forbid"

    def solve_miqp(self, prob, deadline, start):
        import dataclasses

        return super().solve_miqp(dataclasses.replace(prob, forbid=None), deadline, start)


def test_the_strategy_enforces_hard_compatibility_and_the_deadline():
    """Whatever the backend: a branch-and-bound answer on a forbidden pair is an error, not an
    optimum; a fixed assignment that breaks availability or compatibility is refused; a deadline
    already past gives a timeout before branch and bound runs."""
    import time

    from cduuf_mav.miqp import Solver

    cfg = default_config(certify_assignment=False, assignment_qp="backend")
    rng = np.random.default_rng(34)
    ctl = Controller(cfg, PAPER_FEATURES, 2, 3)
    honest, liar = Solver(ReferenceBackend(cfg), cfg), Solver(IgnoresForbidReference(cfg), cfg)
    caught = 0
    for _ in range(40):
        prob = ctl.problem(random_snapshot(rng, 2, 3, spread=8.0))
        if prob.forbid is None or not prob.forbid.any():
            continue
        h, lie = honest.solve(prob), liar.solve(prob)
        priced = liar.backend.solve_miqp(prob, time.perf_counter() + 10.0, None)
        if priced.ok and np.any(priced.alpha[prob.forbid] > 0.5):  # the priced optimum is incompatible
            caught += 1
            assert lie.status == "error" and "breaks" in lie.message, lie.status
            assert not h.ok or not np.any(h.alpha[prob.forbid] > 0.5)
            fixed = honest.solve(prob, fixed_assignment=priced.assignment())  # the guard refuses it too
            assert fixed.status == "infeasible" and "compatibility" in fixed.message
        elif priced.ok:
            assert lie.ok and lie.objective == pytest.approx(h.objective, rel=1e-9)
    assert caught >= 1
    before = dict(honest.counts)
    late = honest.solve(prob, deadline=time.perf_counter() - 1.0)
    assert late.status == "timeout" and late.message == "reference: time limit before branch and bound"
    assert honest.counts == before  # branch and bound never ran
