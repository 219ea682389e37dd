"""Scenario files: the fleet (UAV features, limits and starts; USV paths and features), the
scripted events and the controller overrides, as TOML data.

A scenario is looked up by name among the packaged files (``cduuf_mav/scenarios/NAME.toml``) or
read from a path. Unknown keys are rejected with the field named. Frames: ENU metres about the
fleet datum ``datum = [lat_deg, lon_deg, alt_m]``; ids are 1-based in file order.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import msgspec
import numpy as np

from cduuf_mav import tomlfile
from cduuf_mav.fleet import FeatureRule, FleetSnapshot
from cduuf_mav.paths import UsvPath
from cduuf_mav.sea_state import SEA_STATE_HS_M, WaveField

DECK_ACCEL_STEP_S = 1e-3
"""Step (s) of the central difference that gives a deck's heave acceleration."""


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the file and the field."""


class _S(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    pass


class FeatureDecl(_S, frozen=True):
    name: str
    rule: Literal["ge", "le"] = "ge"


class UavDecl(_S, frozen=True):
    """One UAV: its landing feature values (by feature name), acceleration limit xi (m/s^2) and,
    optionally, a fixed start position (ENU m); without one it is drawn from ``uav_start``."""

    features: dict[str, float]
    accel_limit_mps2: float = 10.0
    position_m: tuple[float, float, float] | None = None
    velocity_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)


class UsvDecl(_S, frozen=True):
    """One USV: its path and its landing feature values at t = 0."""

    path: UsvPath
    features: dict[str, float]


class UavStart(_S, frozen=True):
    """Seeded random starts (the paper: heights 25-30 m, pairwise distance > D_min)."""

    x_m: tuple[float, float] = (-20.0, 20.0)
    y_m: tuple[float, float] = (-20.0, 20.0)
    z_m: tuple[float, float] = (25.0, 30.0)
    min_separation_m: float = 1.0
    default_seed: int = 0


class Event(_S, frozen=True):
    """A scripted event at ``t_s``: ``set_features`` (e.g. the paper's USV-6 charging failure,
    ``features = { energy_wh = 0.0 }``), ``silent`` (the USV stops publishing) or ``resume``."""

    t_s: float
    usv: int
    kind: Literal["set_features", "silent", "resume"]
    features: dict[str, float] = {}


class SeaDecl(_S, frozen=True):
    """The sea the USVs float on (cduuf_mav/sea_state.py): WMO sea state ``state`` 0..6 (0: calm,
    the paper's sea, every deck flat at z = 0), or a significant wave height ``hs_m`` (m) that
    overrides it; ``peak_period_s`` (s, default the fully developed sea's), the waves' mean
    direction ``heading_deg`` (ENU, counter-clockwise from east) and the wave field's ``seed``."""

    state: int = 0
    hs_m: float | None = None
    peak_period_s: float | None = None
    heading_deg: float = 0.0
    seed: int = 0

    @property
    def calm(self) -> bool:
        return (self.hs_m if self.hs_m is not None else SEA_STATE_HS_M[self.state]) == 0.0


@functools.lru_cache(maxsize=16)
def wave_field(sea: SeaDecl) -> WaveField:
    """The (cached, immutable) wave field of ``sea``."""
    hs = sea.hs_m if sea.hs_m is not None else SEA_STATE_HS_M[sea.state]
    return WaveField(hs, peak_period_s=sea.peak_period_s, heading_rad=math.radians(sea.heading_deg), seed=sea.seed)


class Scenario(_S, frozen=True):
    name: str
    description: str = ""
    duration_s: float = 20.0
    datum: tuple[float, float, float] = (30.5, 114.4, 0.0)
    features: list[FeatureDecl] = msgspec.field(
        default_factory=lambda: [FeatureDecl("size_m"), FeatureDecl("energy_wh")]
    )
    uav_start: UavStart = UavStart()
    uavs: list[UavDecl] = []
    usvs: list[UsvDecl] = []
    events: list[Event] = []
    controller: dict[str, Any] = {}
    sea: SeaDecl = SeaDecl()

    # ---- derived views -------------------------------------------------------------------
    @property
    def feature_rules(self) -> tuple[FeatureRule, ...]:
        return tuple(FeatureRule(f.name, f.rule) for f in self.features)

    @property
    def feature_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.features)

    def uav_feature_matrix(self) -> np.ndarray:
        """(n_a, n_f) UAV feature values in feature order."""
        names = self.feature_names
        return np.array([[u.features[n] for n in names] for u in self.uavs], dtype=float)

    def uav_accel_limits(self) -> np.ndarray:
        """(n_a,) per-axis acceleration limits xi (m/s^2)."""
        return np.array([u.accel_limit_mps2 for u in self.uavs], dtype=float)

    def usv_feature_matrix(self, t_s: float = 0.0) -> np.ndarray:
        """(n_s, n_f) USV feature values in force at ``t_s`` (events applied, in time order)."""
        names = self.feature_names
        f = np.array([[s.features[n] for n in names] for s in self.usvs], dtype=float)
        for ev in sorted(self.events, key=lambda e: e.t_s):
            if ev.kind == "set_features" and ev.t_s <= t_s:
                for n, v in ev.features.items():
                    f[ev.usv - 1, names.index(n)] = v
        return f

    def usv_silent(self, t_s: float) -> np.ndarray:
        """(n_s,) bool: USVs whose scripted state at ``t_s`` is silent."""
        silent = np.zeros(len(self.usvs), dtype=bool)
        for ev in sorted(self.events, key=lambda e: e.t_s):
            if ev.t_s <= t_s and ev.kind in ("silent", "resume"):
                silent[ev.usv - 1] = ev.kind == "silent"
        return silent

    def usv_states(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(n_s, 3) positions m, velocities m/s, accelerations m/s^2 (ENU) at ``t_s``: the path's,
        and in a sea that is not calm the deck's heave in z (height, rate and, by a central
        difference over +-``DECK_ACCEL_STEP_S``, acceleration)."""
        states = [s.path.state(t_s) for s in self.usvs]
        pos, vel, acc = (np.array([st[k] for st in states]) for k in range(3))
        if not self.sea.calm:
            wf = wave_field(self.sea)
            h = DECK_ACCEL_STEP_S
            for j, usv in enumerate(self.usvs):
                d = wf.deck(t_s, pos[j], vel[j], acc[j])
                rates = [wf.deck(t, *usv.path.state(t)).z_rate_mps for t in (t_s - h, t_s + h)]
                pos[j, 2] += d.z_m
                vel[j, 2] += d.z_rate_mps
                acc[j, 2] += (rates[1] - rates[0]) / (2.0 * h)
        return pos, vel, acc

    def usv_deck_attitude(self, t_s: float) -> np.ndarray | None:
        """(n_s, 2) each deck's (roll, pitch), rad, at ``t_s``; None in a calm sea."""
        if self.sea.calm:
            return None
        wf = wave_field(self.sea)
        out = np.zeros((len(self.usvs), 2))
        for j, usv in enumerate(self.usvs):
            d = wf.deck(t_s, *usv.path.state(t_s))
            out[j] = (d.roll_rad, d.pitch_rad)
        return out

    def snapshot(
        self,
        t_s: float,
        uav_position_enu_m: np.ndarray,
        uav_velocity_enu_mps: np.ndarray,
        previous: FleetSnapshot | None = None,
        *,
        uav_features: np.ndarray | None = None,
        uav_accel_limit_mps2: np.ndarray | None = None,
    ) -> FleetSnapshot:
        """The controller's input at ``t_s`` (s) for UAV states (n_a, 3) ENU m and m/s (copied)
        and the scripted USVs: paths, feature events, and ``silent`` USVs unavailable.

        A silent USV shows what it last published: its rows of ``previous`` (the snapshot of the
        tick before), or its scripted state at ``t_s`` when there is none. ``uav_features`` (n_a,
        n_f) and ``uav_accel_limit_mps2`` (n_a,) replace the scenario's (e.g. values read from the
        vehicles). Ids are 1-based in file order; every UAV is controlled.
        """
        eta, nu, tau = self.usv_states(t_s)
        att = self.usv_deck_attitude(t_s)
        feats = self.usv_feature_matrix(t_s)
        silent = self.usv_silent(t_s)
        if previous is not None and silent.any():
            eta[silent] = previous.usv_position_enu_m[silent]
            nu[silent] = previous.usv_velocity_enu_mps[silent]
            tau[silent] = previous.usv_accel_enu_mps2[silent]
            feats[silent] = previous.usv_features[silent]
            if att is not None and previous.usv_deck_attitude_rad is not None:
                att[silent] = previous.usv_deck_attitude_rad[silent]
        n_a = len(self.uavs)
        return FleetSnapshot(
            t_s=t_s,
            uav_ids=tuple(range(1, n_a + 1)),
            uav_position_enu_m=np.array(uav_position_enu_m, dtype=float).reshape(n_a, 3),
            uav_velocity_enu_mps=np.array(uav_velocity_enu_mps, dtype=float).reshape(n_a, 3),
            uav_features=self.uav_feature_matrix() if uav_features is None else np.asarray(uav_features, dtype=float),
            uav_accel_limit_mps2=self.uav_accel_limits() if uav_accel_limit_mps2 is None
            else np.asarray(uav_accel_limit_mps2, dtype=float),
            usv_ids=tuple(range(1, len(self.usvs) + 1)),
            usv_position_enu_m=eta,
            usv_velocity_enu_mps=nu,
            usv_accel_enu_mps2=tau,
            usv_features=feats,
            usv_available=~silent,
            uav_controlled=np.ones(n_a, dtype=bool),
            usv_deck_attitude_rad=att,
        )

    def uav_initial_states(self, seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(n_a, 3) start positions (m) and velocities (m/s), ENU. UAVs without a fixed
        ``position_m`` are drawn uniformly from ``uav_start`` with ``seed`` (rejection sampling
        keeps every pair farther apart than ``min_separation_m``)."""
        st = self.uav_start
        rng = np.random.default_rng(st.default_seed if seed is None else seed)
        pos = np.zeros((len(self.uavs), 3))
        fixed = [u.position_m is not None for u in self.uavs]
        for k, u in enumerate(self.uavs):
            if u.position_m is not None:
                pos[k] = u.position_m
        lo = np.array([st.x_m[0], st.y_m[0], st.z_m[0]])
        hi = np.array([st.x_m[1], st.y_m[1], st.z_m[1]])
        for k in range(len(self.uavs)):
            if fixed[k]:
                continue
            for _ in range(10_000):
                cand = rng.uniform(lo, hi)
                others = [pos[m] for m in range(len(self.uavs)) if fixed[m] or m < k]
                if all(np.linalg.norm(cand - o) > st.min_separation_m for o in others):
                    pos[k] = cand
                    break
            else:
                raise ScenarioError(f"{self.name}: uav_start box too small for {len(self.uavs)} UAVs")
        vel = np.array([u.velocity_mps for u in self.uavs], dtype=float).reshape(-1, 3)
        return pos, vel

    def validate(self, label: str | None = None) -> None:
        """Cross-field checks; raises ScenarioError naming ``label`` (the file; default
        ``scenario NAME``) and the field, entries counted from 1."""
        where = label if label is not None else f"scenario {self.name}"
        names = self.feature_names
        if len(set(names)) != len(names):
            raise ScenarioError(f"{where}: features: duplicate feature name")
        if not self.uavs or not self.usvs:
            raise ScenarioError(f"{where}: needs at least one entry in `uavs` and in `usvs`")
        groups: tuple[tuple[str, Sequence[UavDecl | UsvDecl]], ...] = (("uavs", self.uavs), ("usvs", self.usvs))
        for kind, decls in groups:
            for k, d in enumerate(decls, start=1):
                missing = set(names) - set(d.features)
                extra = set(d.features) - set(names)
                if missing or extra:
                    raise ScenarioError(
                        f"{where}: {kind}[{k}].features: missing {sorted(missing)} unknown {sorted(extra)}"
                    )
                if not all(np.isfinite(v) for v in d.features.values()):
                    raise ScenarioError(f"{where}: {kind}[{k}].features: values must be finite")
        for k, u in enumerate(self.uavs, start=1):
            if not (np.isfinite(u.accel_limit_mps2) and u.accel_limit_mps2 > 0):
                raise ScenarioError(f"{where}: uavs[{k}].accel_limit_mps2 must be > 0")
        for k, ev in enumerate(self.events, start=1):
            if not 1 <= ev.usv <= len(self.usvs):
                raise ScenarioError(f"{where}: events[{k}].usv = {ev.usv} is not a USV id 1..{len(self.usvs)}")
            unknown = set(ev.features) - set(names)
            if unknown:
                raise ScenarioError(f"{where}: events[{k}].features: unknown {sorted(unknown)}")
        sea = self.sea
        if not 0 <= sea.state < len(SEA_STATE_HS_M):
            raise ScenarioError(f"{where}: sea.state must be a WMO sea state 0..{len(SEA_STATE_HS_M) - 1}")
        if sea.hs_m is not None and not (math.isfinite(sea.hs_m) and sea.hs_m >= 0):
            raise ScenarioError(f"{where}: sea.hs_m must be >= 0 m")
        if sea.peak_period_s is not None and not (math.isfinite(sea.peak_period_s) and sea.peak_period_s > 0):
            raise ScenarioError(f"{where}: sea.peak_period_s must be > 0 s")
        if self.duration_s <= 0:
            raise ScenarioError(f"{where}: duration_s must be > 0")
        st = self.uav_start
        for fld in ("x_m", "y_m", "z_m"):
            a, b = getattr(st, fld)
            if not a <= b:
                raise ScenarioError(f"{where}: uav_start.{fld} must be [low, high]")
        self._check_assumption1(where)

    def _check_assumption1(self, where: str) -> None:
        """Assumption 1 of the paper: at t = 0 and after every ``set_features`` event, every
        UAV has at least one compatible USV (eq. 8)."""
        from cduuf_mav.features import compatibility

        fa = self.uav_feature_matrix()
        times = [0.0] + sorted({ev.t_s for ev in self.events if ev.kind == "set_features"})
        for t in times:
            m = compatibility(fa, self.usv_feature_matrix(t), self.feature_rules)
            bad = [int(k) + 1 for k in np.flatnonzero(np.asarray(m).sum(axis=0) < 1)]
            if bad:
                fields = ", ".join(f"uavs[{k}].features" for k in bad)
                when = "at t = 0" if t == 0.0 else f"from t = {t} s (after events)"
                raise ScenarioError(
                    f"{where}: Assumption 1 fails {when}: no USV's features (usvs[*].features) are"
                    f" compatible with {fields}"
                )


def packaged_scenarios() -> list[str]:
    """Names of the scenarios shipped with the package."""
    root = resources.files("cduuf_mav") / "scenarios"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def scenario_file(name_or_path: str | Path) -> Path:
    """The file of a scenario: ``name_or_path`` itself when it is an existing ``.toml`` file,
    else the packaged ``cduuf_mav/scenarios/NAME.toml``; raises ScenarioError naming both."""
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.exists():
        return p
    res = resources.files("cduuf_mav") / "scenarios" / f"{name_or_path}.toml"
    if not res.is_file():
        hint = "no such file" if p.suffix == ".toml" else f"not a .toml file, and not one of {packaged_scenarios()}"
        raise ScenarioError(f"{name_or_path}: unknown scenario: {hint}")
    return Path(str(res))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a packaged scenario by name or a scenario file by path; validated. Every error
    names the file (``FILE: FIELD: problem``, entries counted from 1)."""
    path = scenario_file(name_or_path)
    raw = tomlfile.read_toml(path, ScenarioError, "scenario file")
    sc = tomlfile.convert(raw, Scenario, path, ScenarioError)
    sc.validate(str(path))
    return sc
