"""Controller.tick: optimal ticks, fallbacks that never raise, partial fleets, the switch check,
and a closed loop that lands on both paper scenarios (default profile)."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from builders import gurobi_refuses_qp_of
from cduuf_mav.config import default_config, literal_config
from cduuf_mav.controller import Controller
from cduuf_mav.fleet import PAPER_FEATURES, FleetSnapshot
from cduuf_mav.miqp.problem import Solution
from cduuf_mav.scenario import load_scenario


@pytest.fixture(scope="module")
def sin():
    return load_scenario("paper-sinusoid")


def _ctl(sc, cfg=None):
    return Controller(cfg or default_config(), sc.feature_rules, len(sc.uavs), len(sc.usvs))


def test_optimal_tick(sin):
    ctl = _ctl(sin)
    q, p = sin.uav_initial_states(0)
    r = ctl.tick(sin.snapshot(0.0, q, p))
    d = r.diagnostics
    assert d.status == "optimal" and not d.fallback and d.backend == ctl.backend_name == "gurobi"
    assert r.accel_enu_mps2.shape == (5, 3) and np.all(np.abs(r.accel_enu_mps2) <= 10.0 + 1e-9)
    assigned = [a for a in r.assignment if a is not None]
    assert len(assigned) == 5 and len(set(assigned)) == 5
    m = sin.usv_feature_matrix(0.0)
    fa = sin.uav_feature_matrix()
    for i, j in enumerate(r.assignment):  # compatible
        assert np.all(m[j - 1] >= fa[i])
    assert d.counters["optimal"] == 1 and d.solver_time_s > 0


def test_nan_input_gives_invalid_input_and_a_bounded_brake(sin):
    ctl = _ctl(sin)
    q, p = sin.uav_initial_states(0)
    ctl.tick(sin.snapshot(0.0, q, p))
    q2 = q.copy()
    q2[2, 1] = np.nan
    p2 = np.full_like(p, 30.0)
    r = ctl.tick(sin.snapshot(0.02, q2, p2))
    assert r.diagnostics.status == "invalid_input" and r.diagnostics.fallback
    assert "uav_position_enu_m" in r.diagnostics.message
    np.testing.assert_allclose(r.accel_enu_mps2, -10.0)  # brake: -clip(2 * 30, 10)
    assert all(a is not None for a in r.assignment)  # last assignment kept (documented rule)
    snap = sin.snapshot(0.04, q, p)
    bad = dataclasses.replace(snap, usv_velocity_enu_mps=np.full((6, 3), np.inf))
    assert ctl.tick(bad).diagnostics.status == "invalid_input"
    wrong = dataclasses.replace(snap, uav_features=np.ones((5, 3)))
    r = ctl.tick(wrong)
    assert r.diagnostics.status == "invalid_input" and "uav_features" in r.diagnostics.message
    assert r.diagnostics.counters["invalid_input"] == 3 and r.diagnostics.counters["fallbacks"] == 3


def test_brake_is_proportional_below_saturation(sin):
    ctl = _ctl(sin, default_config(brake_gain_per_s=2.0))
    q, p = sin.uav_initial_states(0)
    p = np.tile([1.0, -2.0, 20.0], (5, 1))
    q[0, 0] = np.nan
    r = ctl.tick(sin.snapshot(0.0, q, p))
    np.testing.assert_allclose(r.accel_enu_mps2, np.tile([-2.0, 4.0, -10.0], (5, 1)))
    assert r.assignment == (None,) * 5  # nothing decided yet


def test_forced_infeasible_falls_back(sin):
    ctl = _ctl(sin)
    q, p = sin.uav_initial_states(0)
    snap = sin.snapshot(0.0, q, p)
    snap = dataclasses.replace(snap, usv_available=np.array([True, True, False, False, False, True]))
    r = ctl.tick(snap)  # 5 controlled UAVs, 3 USVs: (17e)-(17f) cannot hold
    assert r.diagnostics.status == "infeasible" and r.diagnostics.fallback
    assert np.all(np.abs(r.accel_enu_mps2) <= 10.0)
    assert r.diagnostics.counters["infeasible"] == 1


def test_solver_error_and_exception_fall_back(sin, caplog):
    ctl = _ctl(sin)
    q, p = sin.uav_initial_states(0)
    snap = sin.snapshot(0.0, q, p)
    good = ctl.tick(snap)
    real = ctl._backend.solve

    def broken(prob, fixed_assignment=None):
        raise RuntimeError("solver crashed")

    ctl._backend.solve = broken
    with caplog.at_level(logging.ERROR):
        r = ctl.tick(snap)
    assert r.diagnostics.status == "error" and "solver crashed" in r.diagnostics.message
    assert r.assignment == good.assignment  # keep rule
    ctl._backend.solve = lambda prob, fixed_assignment=None: Solution(status="timeout", message="time limit")
    assert ctl.tick(snap).diagnostics.status == "timeout"
    ctl._backend.solve = real
    r = ctl.tick(snap)
    assert r.diagnostics.status == "optimal"
    assert r.diagnostics.counters["error"] == 1 and r.diagnostics.counters["timeout"] == 1


def test_drop_rule_forgets_the_assignment(sin):
    ctl = _ctl(sin, default_config(fallback_assignment="drop", fallback="zero"))
    q, p = sin.uav_initial_states(0)
    ctl.tick(sin.snapshot(0.0, q, p))
    q[0] = np.inf
    r = ctl.tick(sin.snapshot(0.02, q, p))
    assert r.assignment == (None,) * 5 and np.all(r.accel_enu_mps2 == 0)


def test_time_limit_gives_timeout_not_exception(sin):
    """A 1 us limit on branch and bound (certificate off, so the tick goes there: the 5 x 6 MIQP
    cannot be solved in that time; gurobi stops before its root LP) gives a timeout tick with the
    fallback command, not an exception."""
    ctl = _ctl(sin, default_config(time_limit_s=1e-6, certify_assignment=False))
    q, p = sin.uav_initial_states(0)
    r = ctl.tick(sin.snapshot(0.0, q, p))
    d = r.diagnostics
    assert d.status == "timeout" and d.fallback and d.message.startswith("gurobi: time limit"), d.message
    assert d.counters["timeout"] == d.counters["fallbacks"] == 1
    assert np.all(np.abs(r.accel_enu_mps2) <= 10.0)


def test_uncontrolled_uav_and_unavailable_usv(sin):
    ctl = _ctl(sin)
    q, p = sin.uav_initial_states(0)
    snap = sin.snapshot(0.0, q, p)
    snap = dataclasses.replace(snap, uav_controlled=np.array([True, True, False, True, True]),
                               usv_available=np.array([True, True, True, True, False, True]))
    r = ctl.tick(snap)
    assert r.diagnostics.status == "optimal"
    assert r.assignment[2] is None and np.all(r.accel_enu_mps2[2] == 0)
    assert 5 not in r.assignment
    # UAV 5 fits only USV 5 (unavailable) and USV 6, and no assignment with UAV 5 on USV 6 is
    # feasible on this first tick: hard compatibility reports it unassigned rather than on an
    # incompatible USV (the priced form put it on USV 1); the other three are assigned
    assert len({a for a in r.assignment if a}) == 3 and r.assignment[4] is None
    assert r.diagnostics.counters["compat_relaxed"] == 1
    r2 = Controller(default_config(hard_compatibility=False), sin.feature_rules, 5, 6).tick(snap)
    assert len({a for a in r2.assignment if a}) == 4 and r2.assignment[4] == 1  # the old answer


def test_uncontrolled_uav_stays_an_obstacle():
    """UAV 2 is uncontrolled and flies at UAV 1; UAV 1's command keeps h >= 0."""
    cfg = default_config()
    ctl = Controller(cfg, PAPER_FEATURES, 2, 2)
    snap = FleetSnapshot(
        t_s=0.0, uav_ids=(1, 2), uav_position_enu_m=np.array([[0.0, 0, 20], [4.0, 0, 20]]),
        uav_velocity_enu_mps=np.array([[0.0, 0, 0], [-3.0, 0, 0]]), uav_features=np.array([[0.3, 70], [0.3, 70]]),
        uav_accel_limit_mps2=np.array([10.0, 10.0]), usv_ids=(1, 2),
        usv_position_enu_m=np.array([[30.0, 0, 0], [-30.0, 0, 0]]), usv_velocity_enu_mps=np.zeros((2, 3)),
        usv_accel_enu_mps2=np.zeros((2, 3)), usv_features=np.array([[1.0, 200], [1.0, 200]]),
        uav_controlled=np.array([True, False]),
    )
    prob = ctl.problem(snap)
    assert prob.cbf_g.shape == (1, 3) and np.any(prob.cbf_g[0] != 0)
    r = ctl.tick(snap)
    assert r.diagnostics.status == "optimal" and r.assignment[1] is None
    u1 = r.accel_enu_mps2[0]
    g, rhs = prob.cbf_g[0], prob.cbf_rhs[0]
    assert g @ (u1 - 0.0) <= rhs + 1e-6


class LyingBackend:
    """A real gurobi backend whose answers on 'lie' ticks are a worse assignment reported as
    optimal (what gurobi can do at large kappa, docs/paper.md)."""

    def __init__(self, inner):
        self.inner = inner
        self.name = inner.name
        self.lie = False

    def solve(self, prob, fixed_assignment=None):
        if fixed_assignment is not None or not self.lie:
            return self.inner.solve(prob, fixed_assignment=fixed_assignment)
        best = self.inner.solve(prob).assignment()
        worse = best.copy()
        worse[[0, 1]] = worse[[1, 0]]  # swap two identical UAVs
        return self.inner.solve(prob, fixed_assignment=worse)


def test_switch_check_catches_a_non_optimal_answer(sin):
    ctl = _ctl(sin)
    liar = LyingBackend(ctl._backend)
    ctl._backend = liar
    q, p = sin.uav_initial_states(0)
    first = ctl.tick(sin.snapshot(0.0, q, p))
    liar.lie = True
    r = ctl.tick(sin.snapshot(0.02, q, p))
    assert r.assignment == first.assignment  # the worse switch was rejected
    assert r.diagnostics.counters["switch_rejected_not_optimal"] == 1
    assert "not optimal" in r.diagnostics.message and not r.diagnostics.switched


def test_auto_backend_falls_back_to_scip_on_licence_refusal(caplog):
    """The size-limited (pip) gurobipy licence refuses a 10 x 10 fleet's MIQP (3*10 + 2*100 + 10
    variables, over its 200 for a quadratic model): the controller switches to scip once, logs
    it once, and the tick is still answered, optimally. The gurobi backend's certificate is
    turned off so that the first tick goes to branch and bound, as on a tick where the
    certificate does not hold (with it, its QPs by the dual method answer without any gurobi
    model and nothing is refused); the scip backend opened by the switch has its own, per the
    configuration. Skipped only when a bare gurobipy QP of that size is accepted."""
    cfg = default_config(time_limit_s=2.0)
    n = 10
    rng = np.random.default_rng(0)
    ctl = Controller(cfg, PAPER_FEATURES, n, n)
    snap = FleetSnapshot(
        t_s=0.0, uav_ids=tuple(range(1, n + 1)),
        uav_position_enu_m=np.column_stack([rng.uniform(-30, 30, (n, 2)), np.full(n, 25.0)]),
        uav_velocity_enu_mps=np.zeros((n, 3)), uav_features=np.tile([0.3, 70.0], (n, 1)),
        uav_accel_limit_mps2=np.full(n, 10.0), usv_ids=tuple(range(1, n + 1)),
        usv_position_enu_m=np.column_stack([rng.uniform(-30, 30, (n, 2)), np.zeros(n)]),
        usv_velocity_enu_mps=np.zeros((n, 3)), usv_accel_enu_mps2=np.zeros((n, 3)),
        usv_features=np.tile([1.0, 200.0], (n, 1)),
    )
    assert ctl.backend_name == "gurobi"
    ctl._backend.certify = False
    prob = ctl.problem(snap)
    assert prob.n_variables() == 240
    if not gurobi_refuses_qp_of(prob.n_variables()):
        pytest.skip("this gurobipy licence accepts a 240-variable QP: nothing refuses the model")
    from cduuf_mav.miqp import make_backend

    ref = make_backend(cfg, "gurobi").solve(prob)  # the certified optimum (no gurobi model needed)
    assert ref.ok and ref.extra["path"] == "certified"
    with caplog.at_level(logging.WARNING):
        r = ctl.tick(snap)
    assert ctl.backend_name == "scip" and r.diagnostics.backend == "scip"
    d = r.diagnostics
    assert d.status == "optimal" and not d.fallback, d.message
    assert d.objective == pytest.approx(ref.objective, rel=1e-6)
    assert r.assignment == tuple(j + 1 for j in ref.assignment())
    assert d.counters["backend_switches"] == 1
    switch = [rec.getMessage() for rec in caplog.records if "switching to scip" in rec.getMessage()]
    assert len(switch) == 1 and "Model too large for size-limited license" in switch[0], switch
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        r2 = ctl.tick(snap)
    assert ctl.counters["backend_switches"] == 1  # logged and switched once
    assert not any("switching" in rec.getMessage() for rec in caplog.records)
    assert r2.diagnostics.status == "optimal" and r2.assignment == r.assignment


def _fly(sc, cfg, seed, duration=None):
    ctl = _ctl(sc, cfg)
    q, p = sc.uav_initial_states(seed)
    dt = cfg.dt_s
    steps = int(round((duration or sc.duration_s) / dt))
    errs, statuses, mind, minz = [], set(), np.inf, np.inf
    for k in range(steps + 1):
        t = k * dt
        snap = sc.snapshot(t, q, p)
        r = ctl.tick(snap)
        statuses.add(r.diagnostics.status)
        assigned = [a for a in r.assignment if a is not None]
        assert len(assigned) == len(set(assigned))  # at most one UAV per USV
        if sc.name == "paper-sinusoid" and t > 3.0:
            assert 6 not in r.assignment
        errs.append([np.linalg.norm(q[i] - snap.usv_position_enu_m[a - 1]) for i, a in enumerate(r.assignment)])
        d = np.linalg.norm(q[:, None] - q[None], axis=2)
        mind = min(mind, np.min(d[np.triu_indices(len(q), 1)]))
        minz = min(minz, float(np.min(q[:, 2])))
        u = r.accel_enu_mps2
        q, p = q + p * dt + 0.5 * u * dt * dt, p + u * dt
    final = np.max(np.array(errs)[-int(2.0 / dt):], axis=0)  # max over the final 2 s
    _fly.minz = minz
    return final, mind, statuses, ctl.counters


@pytest.mark.parametrize("name", ["paper-circles", "paper-sinusoid"])
def test_default_profile_lands(name):
    sc = load_scenario(name)
    cfg = default_config(**sc.controller)
    final, mind, statuses, counters = _fly(sc, cfg, seed=0)
    assert statuses == {"optimal"}
    assert np.max(final) < 0.05, final
    assert mind > cfg.d_min_m
    assert counters["switches"] <= 6
    assert _fly.minz >= cfg.surface_z_m - 1e-3  # the surface barrier: nobody dives under the sea


def test_literal_profile_shows_the_papers_plateau(sin):
    """docs/paper.md: the literal model leaves UAV-5 (one compatible USV after t = 3 s) trailing by up
    to 0.87 m (an envelope: the error swings with the USV's sinusoid; at 23-25 s it is near it)."""
    final, mind, statuses, _ = _fly(sin, literal_config(), seed=0, duration=25.0)
    assert statuses == {"optimal"} and mind > 1.0
    # the envelope, measured 0.860 m for seed 0 (docs/reproduce.md; 0.872-0.875 m for seeds 1-4),
    # just below its analytic bound sqrt(2 delta_max / (kappa lambda k1)) = 0.894 m (docs/paper.md)
    assert final[4] == pytest.approx(0.860, abs=0.005)
    assert final[4] < np.sqrt(2 * 1e4 / (1e5 * 0.5 * 0.5))
    assert np.argmax(final) == 4  # UAV-5 is the one trailing


def test_surface_barrier_bound():
    from cduuf_mav.controller import surface_lower_bound

    xi = np.full(4, 10.0)
    q = np.array([[0, 0, 25.0], [0, 0, 1.0], [0, 0, 1.0], [0, 0, 0.2]])
    p = np.array([[0, 0, -5.0], [0, 0, -4.0], [0, 0, 2.0], [0, 0, -0.1]])
    lb = surface_lower_bound(q, p, xi, 0.0, 1.0)
    assert lb[0] == -10.0  # far up: no bound
    # h = 2*10*1 - 16 = 4; u_z >= 10 - 4/8 = 9.5: brake almost fully
    assert lb[1] == pytest.approx(9.5)
    assert lb[2] == -10.0  # climbing: no bound
    assert lb[3] == pytest.approx(10 - (4 - 0.01) / 0.2)  # gentle: -9.95 (h-dot >= -h allows it)
    # the controller applies it: a UAV falling fast just above the surface must brake
    ctl = Controller(default_config(), PAPER_FEATURES, 1, 1)
    snap = FleetSnapshot(
        t_s=0.0, uav_ids=(1,), uav_position_enu_m=np.array([[3.0, 0, 1.0]]),
        uav_velocity_enu_mps=np.array([[0.0, 0, -4.0]]), uav_features=np.array([[0.3, 70]]),
        uav_accel_limit_mps2=np.array([10.0]), usv_ids=(1,), usv_position_enu_m=np.zeros((1, 3)),
        usv_velocity_enu_mps=np.zeros((1, 3)), usv_accel_enu_mps2=np.zeros((1, 3)),
        usv_features=np.array([[1.0, 200]]),
    )
    r = ctl.tick(snap)
    h = 2 * 10 * (1.0 + 0.05) - 16
    assert r.diagnostics.status == "optimal"
    assert r.accel_enu_mps2[0, 2] >= 10 - h / 8 - 1e-6
    lit = Controller(literal_config(), PAPER_FEATURES, 1, 1).problem(snap)
    assert lit.u_lb_z is None  # not in the literal profile


def _closed_loop_min_separation(sc, margin, duration_s=10.0, seed=0):
    """Fly ``sc`` with per-UAV margins; return each pair's minimum distance (n_a, n_a) and the statuses."""
    cfg = default_config()
    n_a = len(sc.uavs)
    ctl = _ctl(sc, cfg)
    q, p = sc.uav_initial_states(seed)
    dmin = np.full((n_a, n_a), np.inf)
    statuses = set()
    for k in range(int(round(duration_s / cfg.dt_s))):
        snap = dataclasses.replace(sc.snapshot(k * cfg.dt_s, q, p), uav_margin_m=np.asarray(margin, float))
        r = ctl.tick(snap)
        statuses.add(r.diagnostics.status)
        u = r.accel_enu_mps2
        q, p = q + p * cfg.dt_s + 0.5 * u * cfg.dt_s**2, p + u * cfg.dt_s
        dmin = np.minimum(dmin, np.linalg.norm(q[:, None] - q[None], axis=2))
    return dmin, statuses


def test_uav_margin_widens_the_separation_in_closed_loop(sin):
    """paper-sinusoid seed 0 comes to 1.32 m with no margin; margins of 0.4 m each (1.8 m per
    pair), or 1 m on UAV 5 alone (2 m for its pairs, 1 m for the others), are kept."""
    iu = np.triu_indices(5, 1)
    plain, _ = _closed_loop_min_separation(sin, np.zeros(5))
    assert plain[iu].min() < 1.5  # the margins below bind
    for margin in (np.full(5, 0.4), np.array([0.0, 0, 0, 0, 1.0])):
        dmin, statuses = _closed_loop_min_separation(sin, margin)
        assert statuses == {"optimal"}
        need = 1.0 + margin[:, None] + margin[None, :]
        assert np.all(dmin[iu] >= need[iu] - 1e-3), (dmin[iu], need[iu])


@pytest.mark.parametrize("bad", [np.array([0.0, np.nan]), np.array([0.0, -0.1]), np.array([np.inf, 0.0]),
                                 np.zeros(3)])
def test_bad_uav_margin_is_invalid_input(bad):
    ctl = Controller(default_config(), PAPER_FEATURES, 2, 2)
    snap = _obstacle_snapshot(margin=bad)
    r = ctl.tick(snap)
    assert r.diagnostics.status == "invalid_input" and "uav_margin_m" in r.diagnostics.message
    assert np.all(np.isfinite(r.accel_enu_mps2))


def _obstacle_snapshot(margin=None, gap_m=4.0):
    """UAV 2 (uncontrolled) ``gap_m`` east of UAV 1, closing at 3 m/s; both USVs to the west."""
    return FleetSnapshot(
        t_s=0.0, uav_ids=(1, 2), uav_position_enu_m=np.array([[0.0, 0, 20], [gap_m, 0, 20]]),
        uav_velocity_enu_mps=np.array([[0.0, 0, 0], [-3.0, 0, 0]]), uav_features=np.array([[0.3, 70], [0.3, 70]]),
        uav_accel_limit_mps2=np.array([10.0, 10.0]), usv_ids=(1, 2),
        usv_position_enu_m=np.array([[-30.0, 0, 0], [-30.0, 10, 0]]), usv_velocity_enu_mps=np.zeros((2, 3)),
        usv_accel_enu_mps2=np.zeros((2, 3)), usv_features=np.array([[1.0, 200], [1.0, 200]]),
        uav_controlled=np.array([True, False]), uav_margin_m=margin,
    )


@pytest.mark.parametrize("backend", ["gurobi", "cvxpy", "scip"])
def test_uav_margin_reaches_every_backend(backend):
    """The uncontrolled UAV 2 closes on UAV 1 (1.6 m apart, 3 m/s); a 0.1 m margin on UAV 2
    tightens the CBF row (h 3 -> 1), and each backend's answer meets the widened row, which the
    answer without the margin breaks."""
    cfg = default_config(backend=backend, time_limit_s=20.0)
    ctl = Controller(cfg, PAPER_FEATURES, 2, 2)
    base = ctl.tick(_obstacle_snapshot(gap_m=1.6))
    snap = _obstacle_snapshot(margin=np.array([0.0, 0.1]), gap_m=1.6)
    prob = ctl.problem(snap)
    r = ctl.tick(snap)
    assert base.diagnostics.status == r.diagnostics.status == "optimal"
    assert ctl.backend_name == backend
    g, rhs = prob.cbf_g[0], prob.cbf_rhs[0]
    assert rhs < ctl.problem(_obstacle_snapshot(gap_m=1.6)).cbf_rhs[0] - 10
    u1 = r.accel_enu_mps2[0]
    assert g @ u1 <= rhs + 1e-5
    assert g @ base.accel_enu_mps2[0] > rhs + 1e-3  # the answer without the margin breaks the widened row


def _delayed_loop(sc, cfg, until_s, delay_ticks=3, seed=0, on_tick=None):
    """paper-sinusoid flown with the commands applied ``delay_ticks`` late (a slow link): the CBF
    pair UAV 4-5 enters h < 0 near 6.8 s and no compatible assignment is feasible for a tick."""
    ctl = _ctl(sc, cfg)
    q, p = sc.uav_initial_states(seed)
    pend = [np.zeros((5, 3))] * delay_ticks
    for k in range(int(round(until_s / cfg.dt_s))):
        snap = sc.snapshot(k * cfg.dt_s, q, p)
        snap = dataclasses.replace(snap, usv_available=~sc.usv_silent(snap.t_s))
        r = ctl.tick(snap)
        if on_tick is not None:
            on_tick(ctl, snap, r)
        pend.append(r.accel_enu_mps2)
        u = pend.pop(0)
        q, p = q + p * cfg.dt_s + 0.5 * u * cfg.dt_s**2, p + u * cfg.dt_s
    return ctl, q, p


def _incompatible_picks(ctl, snap, r, out):
    m = ctl.problem(snap).m
    for i, j in enumerate(r.assignment):
        if r.diagnostics.status == "optimal" and j is not None and m[j - 1, i] == 0 and m[:, i].any():
            out.append((snap.t_s, i + 1, j, r.diagnostics.message))


def test_hard_compatibility_never_reports_an_incompatible_usv(sin):
    """The priced form (hard_compatibility off) assigns UAV 4 to the failed USV 6 at 6.84 s
    ('previous assignment's QP infeasible'): the CBF of the UAV 4-5 pair (h < 0 after the late
    commands) leaves no compatible assignment whose matched CLF slack fits (17d)'s 0.1. With it
    on, the command is the priced model's (it meets every row) and the previous assignment is
    kept; random perturbations of that state never report an incompatible USV either.
    The approach corridor is off here: the state is that of the flight without it. With it the
    same delayed flight meets such a tick earlier (2.94 s, UAV 5 -> USV 3 in the priced form),
    and the hard rule again reports no incompatible USV."""
    priced, hard, hard_corridor = [], [], []
    cfg_priced = default_config(hard_compatibility=False, corridor=False)
    _delayed_loop(sin, cfg_priced, 7.0, on_tick=lambda c, s, r: _incompatible_picks(c, s, r, priced))
    assert priced and priced[0][1:3] == (4, 6) and "QP infeasible" in priced[0][3]
    ctl, q, p = _delayed_loop(sin, default_config(corridor=False), 6.84,
                              on_tick=lambda c, s, r: _incompatible_picks(c, s, r, hard))
    assert not hard
    _delayed_loop(sin, default_config(), 3.2, on_tick=lambda c, s, r: _incompatible_picks(c, s, r, hard_corridor))
    assert not hard_corridor
    rng = np.random.default_rng(5)
    relaxed = 0
    for _ in range(15):
        snap = sin.snapshot(6.84, q + rng.normal(scale=0.05, size=q.shape), p + rng.normal(scale=0.1, size=q.shape))
        snap = dataclasses.replace(snap, usv_available=~sin.usv_silent(6.84))
        before = ctl.counters["compat_relaxed"]
        r = ctl.tick(snap)
        _incompatible_picks(ctl, snap, r, hard)
        relaxed += ctl.counters["compat_relaxed"] - before
        if r.diagnostics.status == "optimal":
            lb, ub = ctl.problem(snap).u_bounds()
            assert np.all(r.accel_enu_mps2 <= ub + 1e-9) and np.all(r.accel_enu_mps2 >= lb - 1e-9)
    assert not hard
    assert relaxed > 0  # the perturbed states do reach the path


def test_literal_profile_keeps_the_priced_compatibility():
    cfg = literal_config()
    assert cfg.hard_compatibility is False
    ctl = Controller(cfg, PAPER_FEATURES, 2, 2)
    assert ctl.problem(_obstacle_snapshot()).forbid is None


def test_matched_slack_price_must_stay_below_c():
    from cduuf_mav.config import ConfigError
    with pytest.raises(ConfigError, match="matched_slack_weight"):
        default_config(matched_slack_weight=1e7)


class IgnoresForbid:
    """A real gurobi backend that does not honour TickProblem.forbid (as the scip backend)."""

    def __init__(self, inner):
        self.inner, self.name, self.calls = inner, inner.name, 0

    def solve(self, prob, fixed_assignment=None):
        self.calls += 1
        return self.inner.solve(dataclasses.replace(prob, forbid=None), fixed_assignment=fixed_assignment)


def test_backend_ignoring_forbid_is_caught_without_a_second_solve(sin):
    ctl = _ctl(sin)
    ctl._backend = wrapped = IgnoresForbid(ctl._backend)
    q, p = sin.uav_initial_states(0)
    snap = dataclasses.replace(sin.snapshot(0.0, q, p), uav_controlled=np.array([True, True, False, True, True]),
                               usv_available=np.array([True, True, True, True, False, True]))
    r = ctl.tick(snap)
    assert r.diagnostics.status == "optimal" and r.diagnostics.counters["compat_relaxed"] == 1
    assert r.assignment[4] is None and wrapped.calls == 1


@pytest.mark.parametrize("backend", ["gurobi", "scip", "cvxpy"])
def test_no_uav_under_control_is_a_clean_idle_tick(sin, backend):
    """Every UAV lost or out of offboard (e.g. all in their own Hold failsafe after a ground
    station stall): no solver runs, the command is 0, nothing raises; once UAVs are back the
    ticks are optimal again."""
    import msgspec

    ctl = _ctl(sin, msgspec.structs.replace(default_config(), backend=backend))
    q, p = sin.uav_initial_states(0)
    assert ctl.tick(sin.snapshot(0.0, q, p)).diagnostics.status == "optimal"
    idle = dataclasses.replace(sin.snapshot(0.04, q, p), uav_controlled=np.zeros(5, dtype=bool))
    r = ctl.tick(idle)
    assert r.diagnostics.status == "optimal" and not r.diagnostics.fallback, r.diagnostics.message
    assert r.diagnostics.message == "no UAV under control" and r.assignment == (None,) * 5
    assert np.array_equal(r.accel_enu_mps2, np.zeros((5, 3)))
    assert ctl.counters["no_uav_controlled"] == 1 and ctl.counters["fallbacks"] == 0 and ctl.counters["error"] == 0
    back = ctl.tick(sin.snapshot(0.08, q, p))
    assert back.diagnostics.status == "optimal" and all(a is not None for a in back.assignment)
