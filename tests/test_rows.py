"""The one statement of (17) (cduuf_mav/miqp/rows.py) against the paper's rows written out here
independently: the same violation and the same (17a) at random points, both profiles, a hard
cap, silent USVs and lost UAVs; the fixed-assignment form is (17) with alpha fixed."""

from __future__ import annotations

import numpy as np
import pytest

from builders import random_assignments, random_snapshot, with_silent_usv_and_lost_uav
from cduuf_mav.config import default_config, literal_config
from cduuf_mav.controller import Controller
from cduuf_mav.fleet import PAPER_FEATURES
from cduuf_mav.miqp.problem import TickProblem, assignment_to_alpha
from cduuf_mav.miqp.rows import pack


def paper_violation(prob: TickProblem, u: np.ndarray, delta: np.ndarray, alpha: np.ndarray) -> float:
    """(17b)-(17h), availability and forbid at a point, (17d) in slack units, from the paper."""
    lb, ub = prob.u_bounds()
    dm, kap = prob.delta_max, prob.kappa
    v = [0.0, (u - ub).max(), (lb - u).max(), (-delta).max(), (delta - dm).max()]
    v.append((np.einsum("ija,ia->ij", prob.clf_b, u) - delta - prob.clf_rhs).max())  # (17b)
    if prob.n_pairs:  # (17c)
        i, k = prob.cbf_pairs[: prob.n_pairs].T
        v.append((np.einsum("pa,pa->p", prob.cbf_g[: prob.n_pairs], u[i] - u[k]) - prob.cbf_rhs[: prob.n_pairs]).max())
    for i in range(prob.n_a):  # (17d): delta_im >= kappa (delta_ij - dmax (1 - alpha_ji)), in slack units
        for j in range(prob.n_s):
            for m in range(prob.n_s):
                if m != j:
                    v.append(delta[i, j] - dm * (1 - alpha[j, i]) - delta[i, m] / kap)
            if prob.has_cap:  # (17d')
                v.append(delta[i, j] - prob.matched_slack_cap - dm * (1 - alpha[j, i]))
    v.append(np.abs(alpha.sum(axis=0) - prob.controlled).max())  # (17e)
    v.append((alpha.sum(axis=1) - 1).max())  # (17f)
    v.append((-alpha).max())
    if not prob.available.all():
        v.append(alpha[~prob.available].max())
    if prob.forbid is not None and prob.forbid.any():
        v.append(alpha[prob.forbid].max())
    return float(max(v))


def paper_objective(prob: TickProblem, u: np.ndarray, delta: np.ndarray, alpha: np.ndarray) -> float:
    """(17a) with the priced matched slack s_i = max_j alpha_ji delta_ij."""
    s = np.max(np.where(alpha.T > 0.5, delta, 0.0), axis=1)
    return float(prob.c_assign * np.sum(prob.pi * alpha) + np.sum(u**2) + prob.l_slack * np.sum(prob.m.T * delta**2)
                 + prob.w_match * np.sum(s**2))


CONFIGS = [default_config(), literal_config(), default_config(matched_slack_cap=0.05), default_config(scale_17d=False)]


@pytest.mark.parametrize("k", range(len(CONFIGS)))
def test_rows_are_the_papers_rows(k):
    cfg = CONFIGS[k]
    rng = np.random.default_rng(40 + k)
    checked = broken = 0
    for n_a, n_s in [(1, 1), (1, 2), (2, 3), (3, 4), (5, 6)]:
        ctl = Controller(cfg, PAPER_FEATURES, n_a, n_s)
        for _ in range(12):
            prob = ctl.problem(with_silent_usv_and_lost_uav(random_snapshot(rng, n_a, n_s, spread=12.0), rng))
            lb, ub = prob.u_bounds()
            opt = ctl._backend.solve(prob)  # a feasible point, where there is one
            points = [(opt.u, opt.delta, opt.alpha)] if opt.ok else []
            for scale in (1e-4, 1e-1, 1e5):
                u = rng.uniform(lb, ub) if rng.random() < 0.7 else rng.uniform(-12, 12, (n_a, 3))
                delta = np.abs(rng.normal(scale=scale, size=(n_a, n_s)))
                alpha = (rng.random((n_s, n_a)) < 0.3).astype(float)
                points.append((u, delta, alpha))
            for u, delta, alpha in points:
                want = paper_violation(prob, u, delta, alpha)
                assert prob.max_violation(u, delta, alpha) == pytest.approx(want, rel=1e-9, abs=1e-9)
                unscaled = prob.rows(scaled=False)  # as written: (17d) rows kappa times the scaled ones
                got = unscaled.block("17d")
                if got is not None:
                    x = pack(unscaled, u, delta, alpha)
                    ref = prob.rows(scaled=True).block("17d")
                    assert ref is not None
                    np.testing.assert_allclose(got.lhs(x) - got.rhs, prob.kappa * (ref.lhs(x) - ref.rhs), rtol=1e-9,
                                               atol=1e-9 * prob.kappa * prob.delta_max)
                assert prob.objective(u, delta, alpha) == pytest.approx(paper_objective(prob, u, delta, alpha), rel=1e-12)
                checked += 1
                broken += want > 1e-6
    assert checked > 180 and 0 < broken < checked  # the solver's optima are feasible, most random points not


def test_fixed_form_is_the_problem_with_alpha_fixed():
    """At any point, ``Rows.fixed(A)`` has (17)'s value and violation with alpha = A, (17e) and
    (17f) aside (they hold for an admissible A); the dropped big-M rows cannot bind within the
    bounds."""
    rng = np.random.default_rng(50)
    checked = 0
    for cfg in CONFIGS:
        for n_a, n_s in [(2, 3), (3, 4), (5, 6)]:
            ctl = Controller(cfg, PAPER_FEATURES, n_a, n_s)
            for _ in range(6):
                prob = ctl.problem(with_silent_usv_and_lost_uav(random_snapshot(rng, n_a, n_s, spread=12.0), rng))
                full = prob.rows()
                for a in random_assignments(prob, rng, 3):
                    lb, ub = prob.u_bounds()
                    u = rng.uniform(lb, ub)
                    delta = rng.uniform(0, prob.delta_max, (n_a, n_s)) * rng.choice([1e-8, 1e-4, 1.0])
                    alpha = assignment_to_alpha(a, n_s)
                    fixed = full.fixed(a)
                    row_scale = prob.delta_max * (1.0 if prob.scale_17d else prob.kappa)  # (17d) as written: ~1e9
                    x, xf = pack(full, u, delta, alpha), pack(fixed, u, delta, None)
                    assert fixed.objective(xf) == pytest.approx(full.objective(x), rel=1e-12)
                    assert fixed.max_violation(xf) == pytest.approx(full.max_violation(x), rel=1e-9, abs=1e-15 * row_scale)
                    assert fixed.index.alpha is None and fixed.n == full.n - n_a * n_s
                    checked += 1
    assert checked >= 150
