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
    touchdown: TouchdownRules | None = None,
) -> SimResult:
    """Fly ``scenario`` in-process for its ``duration_s``.

    ``config`` defaults to ``load_config(overrides=scenario.controller)`` (the default profile
    with the scenario's ``[controller]`` table applied). ``seed`` draws the UAV starts (None: the
    scenario's ``uav_start.default_seed``). ``progress``: a tqdm bar on stderr (None: only when
    stderr is a terminal; it appears after 2 s, so short runs stay quiet). ``on_tick(snapshot,
    result)`` is called after every tick (for live views or recording). ``touchdown``: the
    touchdown rule's thresholds (default: the ground station's, :class:`TouchdownRules`), applied
    to every tick's true state and assignment (:attr:`SimResult.touchdowns`).
    """
    from cduuf_mav.controller import Controller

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

    controller = Controller(cfg, scenario.feature_rules, n_a, n_s)
    recorder = TrajectoryRecorder(uav_ids, usv_ids, scenario.feature_names, uav_features, scenario.feature_rules)
    snap: FleetSnapshot | None = None  # the previous tick's (a silent USV keeps what it last published)
    detector = TouchdownDetector(touchdown or TouchdownRules())

    t0 = time.perf_counter()
    bar = tqdm(
        total=n_steps + 1, desc=scenario.name, unit="tick", delay=2.0, file=sys.stderr,
        disable=not _progress_enabled(progress), leave=False,
    )
    try:
        for k in range(n_steps + 1):
            t = k * dt
            snap = scenario.snapshot(t, q, p, previous=snap)
            result = controller.tick(snap)
            eta, _, _ = scenario.usv_states(t)  # recorded: where the USVs truly are
            recorder.record(t, q, p, result.assignment, eta, scenario.usv_feature_matrix(t), result.diagnostics)
            detector.update(snap, result.assignment)
            if on_tick is not None:
                on_tick(snap, result)
            u = np.nan_to_num(np.asarray(result.accel_enu_mps2, dtype=float).reshape(n_a, 3))
            u = np.clip(u, -xi[:, None], xi[:, None])
            q += p * dt + 0.5 * u * dt * dt
            p += u * dt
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
        touchdowns=dict(detector.down),
    )
