"""In-process closed-loop simulator: the scenario's fleet flown through the same
``Controller.tick(FleetSnapshot)`` the ground station calls, with no sockets and no I/O in the loop.

Model (paper eq. 5): every UAV is a double integrator q' = p, p' = u. The command u of a tick is
held constant over the step (zero-order hold) and saturated per axis at the UAV's xi, and the
state is advanced exactly over the step: q += p dt + u dt^2 / 2, p += u dt. The step is the
controller's period ``dt_s``; ticks are at t_k = k dt_s for k = 0..round(duration_s / dt_s).
USVs follow their scripted paths exactly (``Scenario.usv_states``), with scripted feature events
(``Scenario.usv_feature_matrix``). A USV that is silent (a ``silent`` event) is passed as
``usv_available`` False, with its last published state frozen, as a ground station would see it.
Frames: ENU metres, z up, sea surface z = 0.

With ``charge_decision_time`` the simulated clock pays for the controller's real speed: the
command of the tick at t acts from t + w (w = the tick's measured wall time,
``TickDiagnostics.wall_time_s``); until then the previous command is held (the autopilot keeps
its last setpoint), and the state is advanced exactly over each piece of the step. A ground
station busy with a tick starts no other: the ticks whose time falls before t + w are missed
(no controller call; the row of the trajectory repeats the last assignment and diagnostics) and
counted in ``SimResult.missed_ticks``. Off (the default), a tick's command acts at once.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from cduuf_mav.altitude import altitude_limits, altitude_summary
from cduuf_mav.config import ControllerConfig, load_config
from cduuf_mav.fleet import FleetSnapshot, TickResult
from cduuf_mav.results import Trajectory, TrajectoryRecorder, summarize
from cduuf_mav.scenario import Scenario
from cduuf_mav.touchdown import Touchdown, TouchdownDetector, TouchdownRules

OnTick = Callable[[FleetSnapshot, TickResult], None]


@dataclass
class SimResult:
    """One simulated run: its inputs, the recorded trajectory (true states, ENU) and timing."""

    scenario: Scenario
    config: ControllerConfig
    seed: int
    trajectory: Trajectory
    wall_time_s: float
    backend: str
    missed_ticks: int = 0  # with charge_decision_time: grid ticks the busy controller did not run
    touchdowns: dict[int, Touchdown] = field(default_factory=dict)

    def summary(self, **kwargs: Any) -> dict[str, Any]:
        """:func:`cduuf_mav.results.summarize` of the trajectory (D_min from the config), its
        ``altitude`` (:func:`cduuf_mav.altitude.altitude_summary`, the corridor of the config),
        ``touchdowns`` (by UAV id, :meth:`cduuf_mav.touchdown.Touchdown.as_dict`), ``landed`` and
        ``all_landed`` (the touchdown rule's), plus the run's scenario, seed, profile, step and
        wall time."""
        kwargs.setdefault("d_min_m", self.config.d_min_m)
        s = summarize(self.trajectory, **kwargs)
        s["altitude"] = altitude_summary(self.trajectory, altitude_limits(self.config))
        tds = self.touchdowns
        s["touchdowns"] = {str(u): tds[u].as_dict() for u in sorted(tds)}
        s["landed"] = len(tds)
        s["all_landed"] = all(u in tds for u in s["uav_ids"])
        run = {
            "scenario": self.scenario.name,
            "seed": self.seed,
            "profile": self.config.profile,
            "cbf_enabled": self.config.cbf_enabled,
            "dt_s": self.config.dt_s,
            "wall_time_s": self.wall_time_s,
            "controller_backend": self.backend,
        }
        if self.missed_ticks:
            run["missed_ticks"] = self.missed_ticks
        return {**run, **s}


def _progress_enabled(progress: bool | None) -> bool:
    if progress is None:
        return bool(getattr(sys.stderr, "isatty", lambda: False)())
    return bool(progress)


def simulate(
    scenario: Scenario,
    config: ControllerConfig | None = None,
    seed: int | None = None,
    progress: bool | None = None,
    on_tick: OnTick | None = None,
    charge_decision_time: bool = False,
    touchdown: TouchdownRules | None = None,
) -> SimResult:
    """Fly ``scenario`` in-process for its ``duration_s``.

    ``config`` defaults to ``load_config(overrides=scenario.controller)`` (the default profile
    with the scenario's ``[controller]`` table applied). ``seed`` draws the UAV starts (None: the
    scenario's ``uav_start.default_seed``). ``progress``: a tqdm bar on stderr (None: only when
    stderr is a terminal; it appears after 2 s, so short runs stay quiet). ``on_tick(snapshot,
    result)`` is called after every tick (for live views or recording). ``charge_decision_time``:
    each command acts as late as its tick took (module docstring). ``touchdown``: the touchdown
    rule's thresholds (default: the ground station's, :class:`TouchdownRules`), applied to every
    decided tick's true state and assignment (:attr:`SimResult.touchdowns`).
    """
    from cduuf_mav.controller import make_controller

    cfg = config if config is not None else load_config(overrides=scenario.controller)
    seed_used = scenario.uav_start.default_seed if seed is None else int(seed)
    n_a, n_s = len(scenario.uavs), len(scenario.usvs)
    dt = float(cfg.dt_s)
    n_steps = int(round(scenario.duration_s / dt))

    q, p = scenario.uav_initial_states(seed_used)
    q = q.astype(float).copy()
    p = p.astype(float).copy()
    xi = scenario.uav_accel_limits()
    uav_features = scenario.uav_feature_matrix()
    uav_ids = tuple(range(1, n_a + 1))
    usv_ids = tuple(range(1, n_s + 1))

    controller = make_controller(cfg, scenario.feature_rules, n_a, n_s)
    recorder = TrajectoryRecorder(uav_ids, usv_ids, scenario.feature_names, uav_features, scenario.feature_rules)
    snap: FleetSnapshot | None = None  # the previous tick's (a silent USV keeps what it last published)
    detector = TouchdownDetector(touchdown or TouchdownRules())

    t0 = time.perf_counter()
    bar = tqdm(
        total=n_steps + 1, desc=scenario.name, unit="tick", delay=2.0, file=sys.stderr,
        disable=not _progress_enabled(progress), leave=False,
    )
    u_held = np.zeros((n_a, 3))  # charge_decision_time: the command in effect
    pending: list[tuple[float, np.ndarray]] = []  # (time it acts from, command)
    busy_until = -np.inf
    missed = 0
    result: TickResult | None = None
    try:
        for k in range(n_steps + 1):
            t = k * dt
            if charge_decision_time and t < busy_until and result is not None:
                missed += 1  # the controller is still deciding an earlier tick
                eta, feats = scenario.usv_states(t)[0], scenario.usv_feature_matrix(t)  # where the USVs truly are
                recorder.record(t, q, p, result.assignment, eta, feats, result.diagnostics,
                                accel_enu_mps2=u_held, accel_limit_mps2=xi)
            else:
                snap = scenario.snapshot(t, q, p, previous=snap, uav_features=uav_features, uav_accel_limit_mps2=xi)
                result = controller.tick(snap)
                if snap.usv_available.all():  # recorded: where the USVs truly are (the snapshot's, unless one is silent)
                    eta, feats = snap.usv_position_enu_m, snap.usv_features
                else:
                    eta, feats = scenario.usv_states(t)[0], scenario.usv_feature_matrix(t)
                recorder.record(t, q, p, result.assignment, eta, feats, result.diagnostics,
                                accel_enu_mps2=result.accel_enu_mps2, accel_limit_mps2=xi)
                detector.update(snap, result.assignment)
                if on_tick is not None:
                    on_tick(snap, result)
                u = np.nan_to_num(np.asarray(result.accel_enu_mps2, dtype=float).reshape(n_a, 3))
                u = np.clip(u, -xi[:, None], xi[:, None])
                if not charge_decision_time:
                    q += p * dt + 0.5 * u * dt * dt
                    p += u * dt
                    bar.update(1)
                    continue
                late = max(float(result.diagnostics.wall_time_s), 0.0)
                busy_until = t + late
                pending.append((t + late, u))
            t_in, t_end = t, t + dt  # the step in pieces, each under the command then in effect
            while pending and pending[0][0] < t_end:
                t_act, u_new = pending.pop(0)
                h = max(t_act - t_in, 0.0)
                q += p * h + 0.5 * u_held * h * h
                p += u_held * h
                t_in, u_held = max(t_act, t_in), u_new
            h = t_end - t_in
            q += p * h + 0.5 * u_held * h * h
            p += u_held * h
            bar.update(1)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    return SimResult(
        scenario=scenario,
        config=cfg,
        seed=seed_used,
        trajectory=recorder.trajectory(),
        wall_time_s=wall,
        backend=str(getattr(controller, "backend_name", "?")),
        missed_ticks=missed,
        touchdowns=dict(detector.down),
    )
