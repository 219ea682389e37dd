"""The tick deadline (``tick_deadline_s``) in the controller, and ``cduuf sim``'s option to charge
each tick's decision time to the simulated clock. Behaviour only: no wall-clock figures."""

from __future__ import annotations

import dataclasses

import msgspec
import numpy as np
import pytest

from cduuf_mav.config import default_config
from cduuf_mav.controller import Controller
from cduuf_mav.scenario import load_scenario
from cduuf_mav.sim import simulate


def _paper():
    sc = load_scenario("paper-sinusoid")
    q, p = sc.uav_initial_states(0)
    return sc, sc.snapshot(0.0, q, p), sc.snapshot(0.02, q + 0.02 * p, p)


def test_a_deadline_already_past_sends_the_safe_command_and_is_counted():
    sc, snap, _ = _paper()
    ctl = Controller(default_config(backend="exact", tick_deadline_s=1e-12), sc.feature_rules, 5, 6)
    r = ctl.tick(snap)
    assert r.diagnostics.status == "timeout" and r.diagnostics.fallback
    assert ctl.counters["deadline"] == 1 and ctl.counters["fallbacks"] == 1


def test_a_search_stopped_by_the_deadline_flies_its_feasible_answer_with_the_gap():
    """The exact backend's search stopped at once (its deadline in the past) on the second tick:
    the answer is the previous assignment's QP, flown (no fallback), status feasible with its
    relative gap in the message (or optimal when the bound already closed the gap)."""
    sc, snap0, snap1 = _paper()
    ctl = Controller(default_config(backend="exact", tick_deadline_s=10.0), sc.feature_rules, 5, 6)
    first = ctl.tick(snap0)
    assert first.diagnostics.status == "optimal"
    backend = ctl._backend.backend
    orig = backend.solve_miqp
    backend.solve_miqp = lambda prob, deadline, start: orig(prob, 0.0, start)
    r = ctl.tick(snap1)
    assert not r.diagnostics.fallback
    assert r.diagnostics.status in ("feasible", "optimal")
    assert r.assignment == first.assignment  # the incumbent: the previous tick's assignment
    if r.diagnostics.status == "feasible":
        assert "relative gap" in r.diagnostics.message and ctl.counters["feasible"] == 1
        assert ctl.counters["deadline"] == 1
    ref = Controller(default_config(backend="exact"), sc.feature_rules, 5, 6)
    ref.tick(snap0)
    best = ref.tick(snap1)
    assert r.diagnostics.objective >= best.diagnostics.objective - 1e-9 * (1 + abs(best.diagnostics.objective))


def test_without_a_deadline_nothing_changes():
    sc, snap0, snap1 = _paper()
    a = Controller(default_config(backend="exact"), sc.feature_rules, 5, 6)
    b = Controller(default_config(backend="exact", tick_deadline_s=30.0), sc.feature_rules, 5, 6)
    for snap in (snap0, snap1):
        ra, rb = a.tick(snap), b.tick(snap)
        assert ra.assignment == rb.assignment
        np.testing.assert_array_equal(ra.accel_enu_mps2, rb.accel_enu_mps2)
    assert b.counters["deadline"] == 0


def _fixed_wall(monkeypatch, seconds: float) -> None:
    orig = Controller.tick

    def tick(self, snap):
        r = orig(self, snap)
        return dataclasses.replace(r, diagnostics=dataclasses.replace(r.diagnostics, wall_time_s=seconds))

    monkeypatch.setattr(Controller, "tick", tick)


def test_charged_decision_time_delays_commands_and_misses_ticks(monkeypatch):
    """Every tick taking 50 ms on a 20 ms step: the busy controller runs every third tick (0.5 s:
    9 of 26), its commands act 50 ms late, so the flight differs from the uncharged one; with
    0 s decision time the charged run equals the uncharged one (to rounding: the step is
    integrated in pieces)."""
    sc = msgspec.structs.replace(load_scenario("paper-sinusoid"), duration_s=0.5)
    cfg = default_config(backend="exact")
    plain = simulate(sc, cfg, seed=0, progress=False)
    _fixed_wall(monkeypatch, 0.0)
    zero = simulate(sc, cfg, seed=0, progress=False, charge_decision_time=True)
    np.testing.assert_allclose(zero.trajectory.uav_position_enu_m, plain.trajectory.uav_position_enu_m, atol=1e-9)
    assert zero.missed_ticks == 0
    _fixed_wall(monkeypatch, 0.05)
    late = simulate(sc, cfg, seed=0, progress=False, charge_decision_time=True)
    assert late.missed_ticks == 26 - 9
    assert late.summary()["missed_ticks"] == 17
    d = np.abs(late.trajectory.uav_position_enu_m[-1] - plain.trajectory.uav_position_enu_m[-1]).max()
    assert d > 1e-3
    # until the first command acts (t = 50 ms) the UAVs coast on their start velocity (u = 0)
    q0, p0 = late.trajectory.uav_position_enu_m[0], late.trajectory.uav_velocity_enu_mps[0]
    np.testing.assert_allclose(late.trajectory.uav_position_enu_m[2], q0 + 0.04 * p0, atol=1e-12)
    assert late.trajectory.uav_position_enu_m.shape == plain.trajectory.uav_position_enu_m.shape


@pytest.mark.parametrize("bad", [-1.0, float("nan")])
def test_the_deadline_must_be_a_non_negative_number(bad):
    from cduuf_mav.config import ConfigError

    with pytest.raises(ConfigError, match="tick_deadline_s"):
        default_config(tick_deadline_s=bad)
