"""Safety QP fallback (cduuf_mav/miqp/safety_qp.py): it meets the CBF rows where the MIQP (17)
is infeasible, keeps two head-on UAVs >= D_min in closed loop where the plain brake does not,
and on hand-built problems returns u_ref when it is already safe, respects the box, never
returns NaN, and violates an unmeetable CBF set minimally and boundedly."""

from __future__ import annotations

import itertools

import msgspec
import numpy as np
import pytest

from cduuf_mav.config import default_config
from cduuf_mav.controller import Controller
from cduuf_mav.fleet import PAPER_FEATURES, FleetSnapshot
from cduuf_mav.miqp import make_backend
from cduuf_mav.miqp.problem import TickProblem
from cduuf_mav.miqp.safety_qp import cbf_violation, safety_command

XI = 3.0  # m/s^2, per-axis limit of both UAVs
USV_X = 30.0  # m: USV 1 at +x beyond UAV 2, USV 2 at -x beyond UAV 1
ROW_TOL = 1e-6


def head_on(q: np.ndarray, p: np.ndarray, t: float = 0.0, xi: float = XI, usv_x: float = USV_X) -> FleetSnapshot:
    """Two UAVs, two stationary USVs at (+-usv_x, 0, 0); all compatible."""
    return FleetSnapshot(
        t_s=t, uav_ids=(1, 2), uav_position_enu_m=q, uav_velocity_enu_mps=p, uav_features=np.ones((2, 2)),
        uav_accel_limit_mps2=np.full(2, xi), usv_ids=(1, 2),
        usv_position_enu_m=np.array([[usv_x, 0.0, 0.0], [-usv_x, 0.0, 0.0]]),
        usv_velocity_enu_mps=np.zeros((2, 3)), usv_accel_enu_mps2=np.zeros((2, 3)), usv_features=np.full((2, 2), 2.0),
    )


def start(d: float, v: float, y: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    q = np.array([[-d / 2, 0.0, 10.0], [d / 2, y, 10.0]])
    p = np.array([[v, 0.0, 0.0], [-v, 0.0, 0.0]])
    return q, p


def brake(cfg, p: np.ndarray, xi: np.ndarray | float = XI) -> np.ndarray:
    xi = np.broadcast_to(np.asarray(xi, dtype=float), (len(p),))[:, None]
    return -np.clip(cfg.brake_gain_per_s * p, -xi, xi)


@pytest.fixture(scope="module")
def cfg():
    return default_config()


def test_meets_every_cbf_row_where_the_miqp_is_infeasible(cfg):
    ctl = Controller(cfg, PAPER_FEATURES, 2, 2)
    backend = make_backend(cfg, "gurobi")
    found = 0
    for d, v in itertools.product([2.0, 3.0, 4.0, 6.0], [1.0, 2.0, 3.0, 4.0]):
        q, p = start(d, v)
        prob = ctl.problem(head_on(q, p))
        if backend.solve(prob).status != "infeasible":
            continue
        u = safety_command(prob, brake(cfg, p))
        assert u is not None and np.all(np.isfinite(u))
        lb, ub = prob.u_bounds()
        assert np.all(u >= lb - 1e-12) and np.all(u <= ub + 1e-12)
        viol = cbf_violation(prob, u)
        h_ok = 2 * 2 * XI * (d - cfg.d_min_m) - (2 * v) ** 2 > 0  # barrier positive: the CBF set is meetable
        if h_ok:
            assert viol <= ROW_TOL, (d, v, viol)
            found += 1
    assert found >= 1, "no MIQP-infeasible snapshot with a meetable CBF set in the grid"


def closed_loop(cfg, use_safety: bool, d0: float = 20.0, v: float = 4.0, t_end: float = 6.0, xi: float = XI,
                usv_x: float = USV_X):
    """Exact ZOH double integrator; the controller's own command, except on fallback ticks
    where ``use_safety`` replaces the brake with the safety QP. Returns (min distance, fallbacks)."""
    ctl = Controller(msgspec.structs.replace(cfg, fallback="brake"), PAPER_FEATURES, 2, 2)
    q, p = start(d0, v)
    dt = cfg.dt_s
    acc = np.full(2, xi)
    d_min, n_fb = np.inf, 0
    for k in range(int(round(t_end / dt))):
        snap = head_on(q.copy(), p.copy(), k * dt, xi=xi, usv_x=usv_x)
        r = ctl.tick(snap)
        u = r.accel_enu_mps2
        if r.diagnostics.fallback:
            n_fb += 1
            np.testing.assert_allclose(u, brake(cfg, p, acc))  # the controller's fallback is the brake
            if use_safety:
                prob = ctl.problem(snap)
                u = safety_command(prob, u)
                assert u is not None and cbf_violation(prob, u) <= ROW_TOL
        q = q + p * dt + 0.5 * u * dt**2
        p = p + u * dt
        d_min = min(d_min, float(np.linalg.norm(q[0] - q[1])))
    return d_min, n_fb


def test_closed_loop_safety_qp_keeps_d_min_where_brake_does_not(cfg):
    d_brake, fb_brake = closed_loop(cfg, use_safety=False)
    d_safe, fb_safe = closed_loop(cfg, use_safety=True)
    assert fb_brake > 10 and fb_safe > 10  # the MIQP is infeasible on many ticks of this pass
    assert d_brake < cfg.d_min_m  # plain brake: too close (measured 0.70 m)
    assert d_safe >= cfg.d_min_m  # safety QP: kept apart (measured 1.07 m)


def test_controller_safety_qp_fallback_is_the_safety_command(cfg):
    """The controller's own ``fallback = "safety_qp"`` (the default profile) sends exactly what
    substituting the safety command into the brake fallback sends."""
    assert cfg.fallback == "safety_qp"
    ctl = Controller(cfg, PAPER_FEATURES, 2, 2)
    ref = Controller(msgspec.structs.replace(cfg, fallback="brake"), PAPER_FEATURES, 2, 2)
    checked = 0
    for d, v in itertools.product([2.0, 3.0, 4.0, 6.0], [1.0, 2.0, 3.0, 4.0]):
        q, p = start(d, v)
        snap = head_on(q, p)
        r, r_ref = ctl.tick(snap), ref.tick(snap)
        if not r_ref.diagnostics.fallback:
            continue
        expected = safety_command(ref.problem(snap), r_ref.accel_enu_mps2)
        np.testing.assert_allclose(r.accel_enu_mps2, expected, atol=1e-9)
        assert "safety QP" in r.diagnostics.message
        checked += 1
    assert checked >= 1 and ctl.counters["safety_qp"] == checked


def test_closed_loop_paper_limit_safety_qp_no_worse_than_brake(cfg):
    """xi = 10 m/s^2, 10 m/s each, USVs at +-40 m: 12 MIQP-infeasible ticks on the approach
    (d = 10.5 -> 6.7 m, h < 0 before the first). Both
    fallbacks end slightly below D_min (measured brake 0.985 m, safety QP 0.9999 m) because h (15)
    is already < 0 (-1.7) on the first failing tick: the sampled (20 ms, zero-order hold) loop has
    let the continuous-time barrier slip, so no command in the box can restore it in time. The
    safety QP meets every CBF row on each failing tick (checked in closed_loop), does no worse
    than the brake and stays within 1 cm."""
    kw = dict(d0=24.0, v=10.0, t_end=5.0, xi=10.0, usv_x=40.0)
    d_brake, fb_brake = closed_loop(cfg, use_safety=False, **kw)
    d_safe, fb_safe = closed_loop(cfg, use_safety=True, **kw)
    assert fb_brake >= 5 and fb_safe >= 5
    assert d_brake < cfg.d_min_m
    assert d_safe > d_brake and d_safe >= cfg.d_min_m - 0.01


# ---- unit tests on hand-built problems ----------------------------------------------------------
def make_prob(n_a: int, g: np.ndarray, rhs: np.ndarray, pairs: np.ndarray, xi: float = 2.0,
              controlled: np.ndarray | None = None, u_lb_z: np.ndarray | None = None) -> TickProblem:
    n_s = 1
    return TickProblem(
        m=np.ones((n_s, n_a), dtype=int), clf_b=np.zeros((n_a, n_s, 3)), clf_rhs=np.zeros((n_a, n_s)),
        cbf_pairs=np.asarray(pairs, dtype=int).reshape(-1, 2), cbf_g=np.asarray(g, float).reshape(-1, 3),
        cbf_rhs=np.asarray(rhs, float), xi=np.full(n_a, xi),
        controlled=np.ones(n_a, bool) if controlled is None else controlled, available=np.ones(n_s, bool),
        u_lb_z=u_lb_z,
    )


def test_returns_u_ref_when_it_already_meets_the_rows():
    prob = make_prob(2, g=[[1.0, 0, 0]], rhs=[1.0], pairs=[[0, 1]])
    u_ref = np.array([[0.3, -0.2, 0.1], [0.1, 0.5, -1.0]])
    np.testing.assert_array_equal(safety_command(prob, u_ref), u_ref)


def test_projects_onto_a_binding_row():
    # g @ (u_0 - u_1) <= -1 with g = e_x: the nearest point to u_ref = 0 splits the push evenly
    prob = make_prob(2, g=[[1.0, 0, 0]], rhs=[-1.0], pairs=[[0, 1]])
    u = safety_command(prob, np.zeros((2, 3)))
    np.testing.assert_allclose(u, [[-0.5, 0, 0], [0.5, 0, 0]], atol=1e-6)


@pytest.mark.parametrize("seed", range(20))
def test_box_respected_and_nan_free_on_random_problems(seed):
    rng = np.random.default_rng(seed)
    n_a = int(rng.integers(2, 6))
    pairs = np.array([(i, k) for i in range(n_a) for k in range(i + 1, n_a)])
    g = rng.normal(size=(len(pairs), 3)) * rng.uniform(0.1, 40.0)
    rhs = rng.normal(size=len(pairs)) * 20.0
    ctl = rng.random(n_a) > 0.2
    lbz = rng.uniform(-3.0, 3.0, n_a)
    prob = make_prob(n_a, g, rhs, pairs, xi=2.0, controlled=ctl, u_lb_z=lbz)
    u_ref = rng.normal(size=(n_a, 3)) * 5.0
    u_ref[0, 0] = np.nan  # a NaN in the reference is treated as 0
    u = safety_command(prob, u_ref)
    assert u is not None and u.shape == (n_a, 3) and np.all(np.isfinite(u))
    lb, ub = prob.u_bounds()
    assert np.all(u >= lb - 1e-12) and np.all(u <= ub + 1e-12)
    assert np.all(u[~ctl] == 0.0)


def test_unmeetable_rows_give_the_least_violation_bounded():
    # rows 1 and 2 ask g (u_0 - u_1) <= -10 along x; the box (xi = 2) allows at best -4: the
    # least violation is 6 (units of the normalised row), reached by u_0 = -2, u_1 = +2 in x;
    # row 3 (along y) is meetable and must stay met
    prob = make_prob(2, g=[[1.0, 0, 0], [3.0, 0, 0], [0, 1.0, 0]], rhs=[-10.0, -30.0, 0.5],
                     pairs=[[0, 1], [0, 1], [0, 1]])
    u = safety_command(prob, np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 0.0]]))
    assert u is not None and np.all(np.isfinite(u)) and np.all(np.abs(u) <= 2.0 + 1e-12)
    np.testing.assert_allclose(u[:, 0], [-2.0, 2.0], atol=1e-5)
    assert u[0, 1] - u[1, 1] <= 0.5 + 1e-6
    assert cbf_violation(prob, u) == pytest.approx(3 * 6.0, abs=1e-4)  # row 2's own units: 3 x 6


def test_uncontrolled_uav_is_an_obstacle_with_zero_command():
    # UAV 1 uncontrolled (u = 0): UAV 0 alone must meet g @ u_0 <= -1
    prob = make_prob(2, g=[[2.0, 0, 0]], rhs=[-2.0], pairs=[[0, 1]], controlled=np.array([True, False]))
    u = safety_command(prob, np.ones((2, 3)))
    np.testing.assert_allclose(u, [[-1.0, 1.0, 1.0], [0, 0, 0]], atol=1e-6)
