"""Typed fleet values shared by the controller, the simulator, the ground station and replay.

Frames and units: positions in the fleet's ENU world frame (m, z up, sea surface z = 0),
velocities in m/s and accelerations in m/s^2 in the same frame. Vehicle ids are 1-based as in
the paper. Arrays are float64; row k of a UAV array belongs to ``uav_ids[k]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

FeatureRuleKind = Literal["ge", "le"]
"""``ge``: compatible when the USV's value >= the UAV's (the paper's two features); ``le``: <=."""


@dataclass(frozen=True)
class FeatureRule:
    """One landing feature: its name (also its column name, e.g. ``size_m``) and its rule."""

    name: str
    rule: FeatureRuleKind = "ge"


PAPER_FEATURES: tuple[FeatureRule, ...] = (
    FeatureRule("size_m", "ge"),  # UAV diagonal length <= USV platform side
    FeatureRule("energy_wh", "ge"),  # UAV rated battery energy <= USV available charging energy
)


@dataclass(frozen=True)
class FleetSnapshot:
    """Everything one control tick needs, at measurement time ``t_s``.

    ``uav_features`` is (n_a, n_f) and ``usv_features`` is (n_s, n_f), columns in the order of
    the controller's feature rules. ``usv_available[j]`` False removes USV j from the candidate
    set for this tick (stale, silent); ``uav_controlled[i]`` False keeps UAV i as an obstacle the
    others avoid but gives it no command (link lost). ``usv_accel_enu_mps2`` is zero where a USV
    does not publish its acceleration (tau_j = 0, see docs/paper.md). ``uav_margin_m[i]`` (m,
    >= 0, default 0) widens every separation involving UAV i: the CBF (15) of pair (i, k) uses
    D_min + margin_i + margin_k (the ground station grows it for a UAV whose link is lost).
    The USV position's z is its deck's height (0 m in a calm sea); ``usv_deck_attitude_rad``
    its deck's roll and pitch where known (recorded by the touchdown rule, not used by the
    controller).
    """

    t_s: float
    uav_ids: tuple[int, ...]
    uav_position_enu_m: np.ndarray
    uav_velocity_enu_mps: np.ndarray
    uav_features: np.ndarray
    uav_accel_limit_mps2: np.ndarray
    usv_ids: tuple[int, ...]
    usv_position_enu_m: np.ndarray
    usv_velocity_enu_mps: np.ndarray
    usv_accel_enu_mps2: np.ndarray
    usv_features: np.ndarray
    usv_available: np.ndarray = None  # type: ignore[assignment]  # None: filled in __post_init__
    uav_controlled: np.ndarray = None  # type: ignore[assignment]  # None: filled in __post_init__
    uav_margin_m: np.ndarray = None  # type: ignore[assignment]  # None: filled in __post_init__
    # (n_s, 2) each deck's (roll, pitch), rad (hull frame: roll positive starboard down, pitch
    # bow up; cduuf_mav/sea_state.py), None where the USV states carry no attitude (a calm deck)
    usv_deck_attitude_rad: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.uav_margin_m is None:
            object.__setattr__(self, "uav_margin_m", np.zeros(len(self.uav_ids)))
        if self.usv_available is None:
            object.__setattr__(self, "usv_available", np.ones(len(self.usv_ids), dtype=bool))
        if self.uav_controlled is None:
            object.__setattr__(self, "uav_controlled", np.ones(len(self.uav_ids), dtype=bool))

    @property
    def n_uav(self) -> int:
        return len(self.uav_ids)

    @property
    def n_usv(self) -> int:
        return len(self.usv_ids)


TickStatus = Literal["optimal", "feasible", "infeasible", "timeout", "error", "invalid_input"]


@dataclass(frozen=True)
class TickDiagnostics:
    """What one tick did. ``status`` other than ``optimal`` or ``feasible`` (the tick deadline
    stopped the search at a feasible point with a proven gap, stated in ``message``) means the
    safe fallback was sent."""

    status: TickStatus
    backend: str
    wall_time_s: float
    solver_time_s: float
    objective: float | None = None
    fallback: bool = False
    switched: bool = False
    message: str = ""
    counters: dict[str, int] = field(default_factory=dict)  # running totals since the controller started


@dataclass(frozen=True)
class TickResult:
    """One tick's output: an acceleration per UAV (ENU, m/s^2, |a_k| <= xi per axis) and the
    assigned USV id per UAV (None when the UAV has no assignment this tick)."""

    accel_enu_mps2: np.ndarray
    assignment: tuple[int | None, ...]
    diagnostics: TickDiagnostics
