"""The decoupled baseline controller (``controller = "baseline"``, cduuf_mav/baseline.py):
linear assignment, then per-UAV CLF-CBF QPs with the MIQP's rows."""

from __future__ import annotations

import numpy as np
import pytest

from cduuf_mav.baseline import BaselineController, assignment_cost, cbf_halves, linear_assignment
from cduuf_mav.commands.sweep import main as sweep_main
from cduuf_mav.config import load_config
from cduuf_mav.controller import Controller, make_controller
from cduuf_mav.fleet import PAPER_FEATURES, FleetSnapshot
from cduuf_mav.scenario import load_scenario
from cduuf_mav.sim import simulate


def _snap(q, v, usv_q, uav_f, usv_f, xi=1.0) -> FleetSnapshot:
    q, v, usv_q = (np.asarray(a, dtype=float) for a in (q, v, usv_q))
    n_a, n_s = len(q), len(usv_q)
    return FleetSnapshot(t_s=0.0, uav_ids=tuple(range(1, n_a + 1)), uav_position_enu_m=q, uav_velocity_enu_mps=v,
                         uav_features=np.asarray(uav_f, dtype=float), uav_accel_limit_mps2=np.full(n_a, xi),
                         usv_ids=tuple(range(1, n_s + 1)), usv_position_enu_m=usv_q,
                         usv_velocity_enu_mps=np.zeros((n_s, 3)), usv_accel_enu_mps2=np.zeros((n_s, 3)),
                         usv_features=np.asarray(usv_f, dtype=float))


def test_the_configuration_selects_the_controller():
    assert type(make_controller(load_config(), PAPER_FEATURES, 2, 2)) is Controller
    assert load_config(overrides={"profile": "literal"}).controller == "miqp"  # the literal profile is the paper's
    ctl = make_controller(load_config(overrides={"controller": "baseline"}), PAPER_FEATURES, 2, 2)
    assert isinstance(ctl, BaselineController) and ctl.backend_name == "baseline"
    with pytest.raises(ValueError, match="controller"):
        load_config(overrides={"controller": "greedy"})


def test_the_assignment_is_the_cheapest_compatible_one_not_the_nearest():
    # UAV 1 is next to USV 1, which is too small for it; UAV 2 fits both
    snap = _snap(q=[[0, 0, 2], [4, 0, 2]], v=np.zeros((2, 3)), usv_q=[[0.5, 0, 0], [3, 0, 0]],
                 uav_f=[[0.9, 100], [0.5, 100]], usv_f=[[0.6, 200], [1.0, 200]])
    ctl = BaselineController(load_config(overrides={"controller": "baseline"}), PAPER_FEATURES, 2, 2)
    prob = ctl.problem(snap)
    cost = assignment_cost(prob, snap.uav_position_enu_m, snap.usv_position_enu_m, hard=True)
    assert cost[0, 0] >= 1e12 and cost[1, 0] < 1e3  # forbidden: UAV 1 on USV 1
    assert linear_assignment(cost, prob.controlled).tolist() == [1, 0]
    res = ctl.tick(snap)
    assert res.assignment == (2, 1) and res.diagnostics.status == "optimal" and not res.diagnostics.fallback
    assert np.all(np.abs(res.accel_enu_mps2) <= 1.0 + 1e-9)
    assert Controller(load_config(), PAPER_FEATURES, 2, 2).tick(snap).assignment == (2, 1)  # the MIQP's too
    # nearest-first would have put UAV 1 on USV 1 (the C price is what keeps it off)
    plain = linear_assignment(np.linalg.norm(snap.uav_position_enu_m[:, None] - snap.usv_position_enu_m[None], axis=2),
                              prob.controlled)
    assert plain.tolist() == [0, 1]


def test_cbf_halves_add_up_to_the_pair_rows():
    rng = np.random.default_rng(3)
    q = rng.uniform(-3, 3, (4, 3))
    v = rng.uniform(-2, 2, (4, 3))
    snap = _snap(q, v, rng.uniform(-5, 5, (5, 3)), np.full((4, 2), 0.5), np.full((5, 2), 1.0))
    ctl = BaselineController(load_config(overrides={"controller": "baseline"}), PAPER_FEATURES, 4, 5)
    prob = ctl.problem(snap)
    halves = cbf_halves(prob)
    assert len(halves) == 2 * prob.n_pairs
    for p, (i, k) in enumerate(prob.cbf_pairs):
        (ai, ri), = [(a, r) for j, a, r in halves[2 * p:2 * p + 1] if j == i]
        (ak, rk), = [(a, r) for j, a, r in halves[2 * p + 1:2 * p + 2] if j == k]
        assert np.allclose(ai, prob.cbf_g[p]) and np.allclose(ak, -prob.cbf_g[p])
        assert ri + rk == pytest.approx(prob.cbf_rhs[p])
    # one UAV out of control: the other takes the whole row of their pair
    snap2 = FleetSnapshot(**{**snap.__dict__, "uav_controlled": np.array([True, False, True, True])})
    prob2 = ctl.problem(snap2)
    h2 = cbf_halves(prob2)
    p01 = next(p for p, (i, k) in enumerate(prob2.cbf_pairs) if (i, k) == (0, 1))
    assert [(j, r) for j, _a, r in h2 if j == 0][p01] == (0, pytest.approx(prob2.cbf_rhs[p01]))
    assert all(j != 1 for j, _a, _r in h2)


def test_a_uav_whose_qp_is_infeasible_brakes_alone():
    # UAVs 1 and 2 inside D_min closing at 4 m/s: no command within |u| <= 1 meets their CBF half
    snap = _snap(q=[[0, 0, 5], [0.6, 0, 5], [20, 0, 5]], v=[[2, 0, 0], [-2, 0, 0], [0, 0, 0]],
                 usv_q=[[-10, 0, 0], [10, 0, 0], [20, 5, 0]], uav_f=np.full((3, 2), 0.5), usv_f=np.full((3, 2), 1.0))
    # corridor off: UAV 3, 5 m up and 5 m from its deck, is under the corridor's floor, which |u| <= 1
    # cannot climb to at once: its own QP would be infeasible too (the test is about the CBF halves)
    ctl = BaselineController(load_config(overrides={"controller": "baseline", "corridor": False}), PAPER_FEATURES, 3, 3)
    res = ctl.tick(snap)
    d = res.diagnostics
    assert d.status == "infeasible" and d.fallback and "UAV 1, 2" in d.message
    assert np.allclose(res.accel_enu_mps2[0], [-1, 0, 0]) and np.allclose(res.accel_enu_mps2[1], [1, 0, 0])  # brake
    assert res.assignment[2] is not None and np.any(res.accel_enu_mps2[2] != 0)  # UAV 3 flies its QP's command


@pytest.mark.parametrize("name,seed", [("paper-sinusoid", 19), ("paper-circles", 5)])
def test_the_baseline_lands_the_paper_scenarios(name, seed):
    sc = load_scenario(name)
    cfg = load_config(overrides={**sc.controller, "controller": "baseline"})
    res = simulate(sc, cfg, seed=seed, progress=False)
    s = res.summary()
    assert all(t is not None for t in s["landing_time_s"]), s["landing_time_s"]
    assert all(s["final_usv_compatible"]) and s["incompatible_assignment_ticks"] == 0
    assert s["one_uav_per_usv"] and s["ticks_below_d_min"] == 0
    assert s["fallback_ticks"] == 0 and s["backend"] == ["baseline"]
    tr = res.trajectory
    for ev in sc.events:  # the paper's USV-6 failure: nobody is on it from the tick that sees it
        if ev.kind == "set_features":
            assert not np.any(tr.assignment[tr.t_s >= ev.t_s - 1e-9] == ev.usv)


def test_a_sweep_compares_the_miqp_with_the_baseline(tmp_path):
    import csv

    out = tmp_path / "sw"
    rc = sweep_main(["--scenario", "paper-sinusoid", "--mission-time", "3.5", "--seeds", "0..1",
                     "--set", "controller=miqp,baseline", "--jobs", "2", "--no-progress", "--out", str(out)])
    assert rc == 0
    with (out / "groups.csv").open() as fh:
        groups = {g["group"]: g for g in csv.DictReader(fh)}
    assert set(groups) == {"paper-sinusoid controller=miqp", "paper-sinusoid controller=baseline"}
    with (out / "runs.csv").open() as fh:
        header = next(csv.reader(fh))
    assert header.count("controller") == 1
    with (out / "runs.csv").open() as fh:
        runs = list(csv.DictReader(fh))
    assert sorted((r["controller"], r["backend"] == "baseline") for r in runs) == [
        ("baseline", True), ("baseline", True), ("miqp", False), ("miqp", False)]
    assert all(int(r["failed_usv_ticks"]) == 0 for r in runs)  # both leave USV 6 at t = 3 s


def test_without_hard_compatibility_a_feature_event_still_reassigns():
    # the literal profile prices compatibility (no forbid): the kept assignment stays admissible
    # after USV 6's failure, and the baseline must still reassign when M changes
    import msgspec

    sc = msgspec.structs.replace(load_scenario("paper-sinusoid"), duration_s=3.4)
    cfg = load_config(overrides={**sc.controller, "profile": "literal", "controller": "baseline"})
    assert not cfg.hard_compatibility
    tr = simulate(sc, cfg, seed=0, progress=False).trajectory
    (ev,) = [e for e in sc.events if e.kind == "set_features"]
    assert np.any(tr.assignment[tr.t_s < ev.t_s] == ev.usv)  # someone was on USV 6 before
    assert not np.any(tr.assignment[tr.t_s >= ev.t_s - 1e-9] == ev.usv)


@pytest.mark.parametrize("rule,expected", [("on_change", 1), ("every_tick", 3)])
def test_the_reassignment_rule(rule, expected):
    snap = _snap(q=[[0, 0, 2], [4, 0, 2]], v=np.zeros((2, 3)), usv_q=[[0.5, 0, 0], [3, 0, 0]],
                 uav_f=[[0.9, 100], [0.5, 100]], usv_f=[[0.6, 200], [1.0, 200]])
    ctl = BaselineController(load_config(overrides={"controller": "baseline", "baseline_reassign": rule}),
                             PAPER_FEATURES, 2, 2)
    for _ in range(3):
        res = ctl.tick(snap)
    assert res.diagnostics.counters["assignments"] == expected and res.assignment == (2, 1)
    lost = FleetSnapshot(**{**snap.__dict__, "usv_available": np.array([True, False])})  # USV 2 silent
    res = ctl.tick(lost)
    # 2 UAVs, 1 USV available: no assignment; the whole fleet falls back, the last assignment reported
    assert res.diagnostics.status == "infeasible" and res.diagnostics.fallback and "more controlled UAVs" in res.diagnostics.message
