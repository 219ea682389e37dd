"""The approach corridor (17i): its linear form against finite differences of the true
dynamics, its big-M exactness (the matched pair's row binds, no other), every backend and the
dual QP on instances where it binds, and the closed loop on paper-sinusoid (no sea contact, no
time low and far from the matched boat; without the corridor there are)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from builders import OBJ_REL, U_TOL, random_assignments, random_snapshot, with_silent_usv_and_lost_uav
from cduuf_mav.altitude import AltitudeLimits, altitude_summary, corridor_floor_m
from cduuf_mav.config import ConfigError, default_config, literal_config
from cduuf_mav.constraints import CORRIDOR_CLIP_MARGIN, corridor_rows
from cduuf_mav.controller import Controller
from cduuf_mav.fleet import PAPER_FEATURES
from cduuf_mav.miqp import make_backend
from cduuf_mav.miqp.dual_qp import solve_assignment_qp
from cduuf_mav.miqp.problem import assignment_to_alpha
from cduuf_mav.miqp.rows import pack
from cduuf_mav.scenario import load_scenario
from cduuf_mav.sim import simulate

PARAMS = dict(h_safe=5.0, h0=-0.25, slope=1.0, smooth=0.5, brake_frac=0.5, gamma=1.0)


def low_snapshot(rng, n_a, n_s, spread=8.0):
    """random_snapshot with the UAVs low (0.3-6 m) and descending: the corridor binds."""
    snap = random_snapshot(rng, n_a, n_s, spread=spread)
    q = snap.uav_position_enu_m.copy()
    p = snap.uav_velocity_enu_mps.copy()
    q[:, 2] = rng.uniform(0.3, 6.0, n_a)
    p[:, 2] = -rng.uniform(0.0, 3.0, n_a)
    return dataclasses.replace(snap, uav_position_enu_m=q, uav_velocity_enu_mps=p)


def _y(q, p, eta, nu, t, u, tau):
    """The barrier y = z - z_deck - floor(d) at time t along the exact double-integrator motion."""
    qt, et = q + p * t + 0.5 * u * t * t, eta + nu * t + 0.5 * tau * t * t
    d = np.linalg.norm(qt[:2] - et[:2])
    return qt[2] - et[2] - float(corridor_floor_m(d, PARAMS["h_safe"], PARAMS["h0"], PARAMS["slope"], PARAMS["smooth"]))


def test_linear_form_matches_finite_differences():
    rng = np.random.default_rng(3)
    checked = {"cone": 0, "flat": 0}
    for _ in range(80):
        q = np.array([*rng.uniform(-8, 8, 2), rng.uniform(0.0, 8.0)])
        p, u = rng.normal(size=3), rng.uniform(-10, 10, 3)
        eta, nu, tau = np.array([*rng.uniform(-8, 8, 2), rng.normal(scale=0.3)]), rng.normal(size=3), rng.normal(size=3)
        d = np.linalg.norm(q[:2] - eta[:2])
        cone = PARAMS["h0"] + PARAMS["slope"] * (np.hypot(d, PARAMS["smooth"]) - PARAMS["smooth"])
        if abs(cone - PARAMS["h_safe"]) < 0.5:  # the kink of min(): no second derivative there
            continue
        rows = corridor_rows(q[None], p[None], eta[None], nu[None], tau[None], np.array([10.0]), **PARAMS)
        h = 1e-4
        y0, yp, ym = (_y(q, p, eta, nu, t, u, tau) for t in (0.0, h, -h))
        assert rows.y[0, 0] == pytest.approx(y0, abs=1e-12)
        assert rows.ydot[0, 0] == pytest.approx((yp - ym) / (2 * h), abs=1e-6)
        yddot = -rows.g[0, 0] @ u + rows.c0[0, 0]
        assert yddot == pytest.approx((yp - 2 * y0 + ym) / h**2, abs=1e-3)
        checked["cone" if cone < PARAMS["h_safe"] else "flat"] += 1
    assert min(checked.values()) >= 15, checked


def test_row_asks_the_braking_barrier_and_can_always_be_met():
    """Descending onto the floor the row asks y-ddot >= beta - gamma H / (2 |y-dot|); a row the
    box cannot meet is clipped to the strongest climb; a UAV high and rising gets no row."""
    xi = np.array([10.0, 10.0, 10.0])
    q = np.array([[3.0, 0.0, 2.0], [3.0, 0.0, 0.2], [0.0, 0.0, 20.0]])
    p = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -40.0], [0.0, 0.0, 1.0]])
    zero = np.zeros((1, 3))
    r = corridor_rows(q, p, zero, zero, zero, xi, **PARAMS)
    y, yd = r.y[0, 0], r.ydot[0, 0]
    beta = PARAMS["brake_frac"] * 10.0
    want = beta - PARAMS["gamma"] * (2 * beta * y - yd**2) / (2 * abs(yd))
    assert yd == pytest.approx(-1.0)
    assert r.c0[0, 0] - r.rhs[0, 0] == pytest.approx(want)  # y-ddot >= want
    g1 = r.g[1, 0]
    assert r.rhs[1, 0] == pytest.approx(-10.0 * np.abs(g1).sum() + CORRIDOR_CLIP_MARGIN)  # clipped: the vertex of the box meets it
    assert r.rhs[2, 0] == pytest.approx(10.0 * np.abs(r.g[2, 0]).sum() + 1.0)  # cannot bind


def test_big_m_row_binds_for_the_matched_pair_only():
    """Within the bounds, the rows' violation is the paper's (17) plus the matched pairs' corridor
    rows g . u <= rhs: the unmatched pairs' rows never bind, whatever the assignment."""
    cfg = default_config()
    rng = np.random.default_rng(11)
    bound = checked = 0
    for n_a, n_s in [(1, 2), (2, 3), (3, 4), (5, 6)]:
        ctl = Controller(cfg, PAPER_FEATURES, n_a, n_s)
        for _ in range(10):
            prob = ctl.problem(with_silent_usv_and_lost_uav(low_snapshot(rng, n_a, n_s), rng))
            assert prob.has_corridor
            lb, ub = prob.u_bounds()
            for a in random_assignments(prob, rng, 4):
                alpha = assignment_to_alpha(a, n_s)
                u = rng.uniform(lb, ub)
                delta = np.zeros((n_a, n_s))
                rows = prob.rows(scaled=True)
                x = pack(rows, u, delta, alpha)
                blk = rows.block("17i")
                assert blk is not None
                viol = blk.lhs(x) - blk.rhs
                want = np.full((n_a, n_s), -np.inf)
                for i, j in enumerate(a):
                    if j >= 0:
                        want[i, j] = prob.corridor_g[i, j] @ u[i] - prob.corridor_rhs[i, j]
                got = viol.reshape(n_a, n_s)
                matched = np.isfinite(want)
                np.testing.assert_allclose(got[matched], want[matched], atol=1e-9)
                assert np.all(got[~matched] <= 1e-9)
                bound += int(np.any(want[matched] > 1e-6))
                checked += 1
    assert checked >= 60 and bound >= 10, (checked, bound)


@pytest.mark.parametrize("other", ["cvxpy", "scip"])
def test_backends_agree_where_the_corridor_binds(other):
    cfg = default_config(time_limit_s=30.0)
    rng = np.random.default_rng(21)
    grb, oth = make_backend(cfg, "gurobi"), make_backend(cfg, other)
    agreed = binding = 0
    for n_a, n_s in [(2, 2), (2, 3), (3, 4)]:
        ctl = Controller(cfg, PAPER_FEATURES, n_a, n_s)
        for _ in range(6):
            prob = ctl.problem(low_snapshot(rng, n_a, n_s))
            ref, sol = grb.solve(prob), oth.solve(prob)
            assert ref.ok == sol.ok, (ref.status, sol.status)
            if not ref.ok:
                continue
            assert sol.objective == pytest.approx(ref.objective, rel=1e-4, abs=1e-6)
            assert prob.max_violation(sol.u, sol.delta, sol.alpha) <= 1e-5
            free = dataclasses.replace(prob, corridor_g=None, corridor_rhs=None)
            binding += int(grb.solve(free).objective < ref.objective * (1 - 1e-6) - 1e-9)
            agreed += 1
    assert agreed >= 12 and binding >= 3, (agreed, binding)


def test_dual_qp_equals_gurobis_qp_with_the_corridor():
    cfg = default_config(backend="gurobi", assignment_qp="backend")
    rng = np.random.default_rng(8)
    grb = make_backend(cfg, "gurobi")
    checked = 0
    for n_a, n_s in [(1, 2), (2, 3), (3, 4)]:
        ctl = Controller(cfg, PAPER_FEATURES, n_a, n_s)
        for _ in range(8):
            prob = ctl.problem(with_silent_usv_and_lost_uav(low_snapshot(rng, n_a, n_s), rng))
            for a in random_assignments(prob, rng, 4):
                g, d = grb.solve(prob, fixed_assignment=a), solve_assignment_qp(prob, a)
                assert d is not None
                assert g.ok == d.ok, (g.status, d.status)
                if g.ok:
                    np.testing.assert_allclose(d.u, g.u, atol=U_TOL)
                    assert d.objective == pytest.approx(g.objective, rel=OBJ_REL, abs=1e-9)
                    assert prob.max_violation(d.u, d.delta, d.alpha) <= 1e-7
                    checked += 1
    assert checked >= 40


def test_profiles_and_validation():
    assert default_config().corridor and not literal_config().corridor
    with pytest.raises(ConfigError, match="corridor_brake_frac"):
        default_config(corridor_brake_frac=0.0)
    with pytest.raises(ConfigError, match="corridor_h_safe_m"):
        default_config(corridor_h_safe_m=-1.0)


def test_paper_sinusoid_approach_with_and_without_the_corridor():
    """Seed 0, default profile: no sea contact and no time below 1 m more than 2 m from the
    matched boat, every UAV lands, no fallback; the same run without the corridor skims the sea."""
    sc = load_scenario("paper-sinusoid")
    cfg = default_config(**sc.controller)
    with_c = simulate(sc, cfg, seed=0, progress=False)
    s, a = with_c.summary(), altitude_summary(with_c.trajectory)
    assert a["sea_contacts_total"] == 0 and a["low_far_total_s"] == 0.0, a
    assert all(v is not None for v in s["landing_time_s"]) and all(s["final_usv_compatible"])
    assert s["fallback_ticks"] == 0 and s["first_below_d_min"] is None
    without = simulate(sc, default_config(**{**sc.controller, "corridor": False}), seed=0, progress=False)
    b = altitude_summary(without.trajectory)
    assert b["sea_contacts_total"] > 0 and b["low_far_total_s"] > 1.0, b


def test_altitude_summary_counts_contacts_and_low_far_time():
    from builders import hand_made_trajectory

    traj = hand_made_trajectory()
    lim = AltitudeLimits(deck_radius_m=0.0)
    a = altitude_summary(traj, lim)
    assert len(a["sea_contacts"]) == len(traj.uav_ids) and a["low_far_total_s"] >= 0.0
    # UAV 1 comes down to the surface far from every boat at t = 1 s and stays there
    q = traj.uav_position_enu_m.copy()
    q[1:, 0, :] = [500.0, 500.0, 0.0]
    b = altitude_summary(dataclasses.replace(traj, uav_position_enu_m=q), lim)
    assert b["sea_contacts"][0] == 1 and b["first_sea_contact"]["uav"] == traj.uav_ids[0]
    assert b["first_sea_contact"]["t_s"] == traj.t_s[1]
    assert b["low_far_s"][0] == pytest.approx(traj.t_s[-1] - traj.t_s[1] + (traj.t_s[-1] - traj.t_s[-2]))
    q[0, 0, :] = [500.0, 500.0, 0.0]  # on the water from the start: not a contact until it comes back down
    c = altitude_summary(dataclasses.replace(traj, uav_position_enu_m=q), lim)
    assert c["sea_contacts"][0] == 0


def test_glide_clf_matches_finite_differences():
    """With the glide reference, V of the shifted error and its V-dot = b . u - rhs - W3 (the
    row's) against central differences of the true dynamics (UAV with u, USV with tau)."""
    from cduuf_mav.constraints import GlideReference, clf_rows, clf_value

    glide = GlideReference(h_safe=5.0, h0=-0.25, slope=1.0, smooth=0.5, margin=0.25)
    cfg = default_config()
    p1, p2, p3 = (np.asarray(m, dtype=float) for m in (cfg.p1, cfg.p2, cfg.p3))
    rng = np.random.default_rng(4)

    def target(d):
        raw = glide.h0 + glide.slope * (np.hypot(d, glide.smooth) - glide.smooth)
        return np.clip(raw, -glide.margin, glide.h_safe) + glide.margin, raw

    def err(q, p, eta, nu, u, tau, t):
        qt, et = q + p * t + 0.5 * u * t * t, eta + nu * t + 0.5 * tau * t * t
        e = qt - et
        return e - np.array([0.0, 0.0, target(np.linalg.norm(e[:2]))[0]])

    checked = 0
    for _ in range(60):
        q = np.array([*rng.uniform(-8, 8, 2), rng.uniform(0.0, 8.0)])
        p, u = rng.normal(size=3), rng.uniform(-10, 10, 3)
        eta, nu, tau = np.array([*rng.uniform(-8, 8, 2), 0.0]), rng.normal(size=3), rng.normal(size=3)
        raw = target(np.linalg.norm(q[:2] - eta[:2]))[1]
        if min(abs(raw + glide.margin), abs(raw - glide.h_safe)) < 0.3:  # the kinks of clip()
            continue
        rows = clf_rows(q[None], p[None], eta[None], nu[None], tau[None], p1, p2, p3, "linear", 0.5, 5.0, glide=glide)
        h, h1 = 1e-5, 1e-3

        def v_at(t):
            e = err(q, p, eta, nu, u, tau, t)
            edot = (err(q, p, eta, nu, u, tau, t + h) - err(q, p, eta, nu, u, tau, t - h)) / (2 * h)
            return float(clf_value(e, edot, p1, p2, p3))

        assert rows.v[0, 0] == pytest.approx(v_at(0.0), rel=1e-6, abs=1e-8)
        vdot = rows.b[0, 0] @ u - rows.rhs[0, 0] - rows.w3[0, 0]
        assert vdot == pytest.approx((v_at(h1) - v_at(-h1)) / (2 * h1), rel=1e-4, abs=1e-4)
        checked += 1
    assert checked >= 30
