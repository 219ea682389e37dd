"""The controller's configuration: every parameter of the MIQP (17) and every open choice the
paper leaves (P, W3, control period, solver limits, fallback), in one typed, validated place.

Two profiles:

- ``literal``: the paper exactly as written (C = 1e5, l = 1e-5, eps = 0.5, kappa = 1e5,
  delta_max = 1e4, D_min = 1 m), with the open choices of the literal reproduction in
  ``docs/paper.md`` (P = [[0.5 I, I], [I, 3 I]], W3 = 0.5 V, 0.02 s period), no matched-slack
  cap and no hysteresis.
- ``default`` (the project default): the same paper parameters and rows plus the documented
  refinements that make the fleet land (see ``docs/controller.md``): a priced matched slack
  (``matched_slack_weight``, (17d'')), a W3 with rate 1.0 near the USV and the literal 0.5 far
  away (``w3_form = "blended"``) with P = [[0.6 I, I], [I, 1.8 I]] so that rate is reachable,
  and the equivalent reformulations ``scale_17d`` and ``cbf_rhs_clip``.

``load_config(path, overrides)`` starts from the chosen profile's values, then applies the
file's keys, then the overrides; unknown keys, wrong shapes, negative limits and a P that is
not positive definite are rejected with a :class:`ConfigError` naming the field.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import msgspec
import numpy as np

from cduuf_mav import tomlfile

Profile = Literal["literal", "default"]
W3Form = Literal["linear", "blended"]
FallbackRule = Literal["brake", "zero", "safety_qp"]
FallbackAssignment = Literal["keep", "drop"]
ControllerKind = Literal["miqp", "baseline"]
BaselineReassign = Literal["on_change", "every_tick"]

Matrix3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]

_I = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def _diag(v: float) -> Matrix3:
    return ((v, 0.0, 0.0), (0.0, v, 0.0), (0.0, 0.0, v))


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the field."""


class ControllerConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Parameters of the MIQP (17) and of the control tick. Units: SI (m, s, m/s^2).

    Paper parameters: ``c_assign`` = C, ``l_slack`` = l, ``eps`` = epsilon in gamma(h) = eps h^3,
    ``kappa``, ``delta_max``, ``d_min_m`` = D_min. CLF matrix P = [[p1, p2], [p2^T, p3]]
    (3x3 blocks, ENU). W3(z) = ``w3_rate`` * V (``linear``) or, ``blended``,
    W3 = r_far V + (``w3_rate`` - r_far) V / (1 + V / ``w3_sat_v``) with r_far = ``w3_rate_far``:
    rate ``w3_rate`` near the USV (V << w3_sat_v, fast final convergence) and the literal rate
    ``w3_rate_far`` far away (same feasibility and same assignment metric as the paper there).
    """

    profile: Profile = "default"
    # "miqp": the paper's joint MIQP (17) (cduuf_mav/controller.py); "baseline": the decoupled
    # alternative to compare it with, linear assignment on C (1 - M) + distance then per-UAV
    # CLF-CBF QPs with the same rows (cduuf_mav/baseline.py; no MIQP backend is opened)
    controller: ControllerKind = "miqp"
    # baseline only: keep the assignment until M (with availability) or the controlled UAVs change
    # (a feature event, a silent USV, a UAV lost) or it is inadmissible ("on_change"), or reassign
    # every tick ("every_tick")
    baseline_reassign: BaselineReassign = "on_change"
    # --- the paper's parameters ---------------------------------------------------------
    c_assign: float = 1e5
    l_slack: float = 1e-5
    eps: float = 0.5
    kappa: float = 1e5
    delta_max: float = 1e4
    d_min_m: float = 1.0
    # --- open choices of the CLF ---------------------------------------------------------
    p1: Matrix3 = _diag(0.6)
    p2: Matrix3 = _I
    p3: Matrix3 = _diag(1.8)
    w3_form: W3Form = "blended"
    w3_rate: float = 1.0
    w3_rate_far: float = 0.5
    w3_sat_v: float = 5.0
    # --- refinements beside the literal model (inf / 0 / False = literal) ----------------
    matched_slack_cap: float = float("inf")
    matched_slack_weight: float = 1e6
    scale_17d: bool = True
    cbf_rhs_clip: bool = True
    hysteresis_rel: float = 0.05
    # alpha[j, i] fixed to 0 where M[j, i] = 0 and UAV i has a compatible available USV (the
    # priced C form otherwise); when no such assignment is feasible the priced model's command
    # is sent and the previous assignment is kept (see docs/controller.md)
    hard_compatibility: bool = True
    verify_switches: bool = True
    cbf_enabled: bool = True
    surface_barrier: bool = True
    surface_z_m: float = -0.05
    surface_gamma_per_s: float = 1.0
    # approach corridor (docs/corridor.md): each UAV stays at or above its matched deck's height
    # plus min(h_safe, h0 + k (sqrt(d^2 + c^2) - c)), d its horizontal distance to that deck (m),
    # c = corridor_smooth_m rounding the cone's apex; a barrier row per (UAV, USV) pair, on for
    # the matched pair only (big-M in alpha, (17i)). Braking budget corridor_brake_frac * xi,
    # class-K rate corridor_gamma_per_s. Off in the literal profile.
    corridor: bool = True
    corridor_h_safe_m: float = 5.0
    corridor_h0_m: float = -0.25
    corridor_slope: float = 1.0
    corridor_smooth_m: float = 0.5
    corridor_brake_frac: float = 0.5
    corridor_gamma_per_s: float = 1.0
    # with the corridor, the CLF (12)-(13) tracks a target on the glide slope, corridor_glide_margin_m
    # above the corridor's floor (the deck itself once the floor is that far below it), not the
    # deck: without it the CLF, asking V to fall while the corridor holds z, fights the barrier
    corridor_clf_glide: bool = True
    corridor_glide_margin_m: float = 0.25
    # --- control tick ----------------------------------------------------------------------
    dt_s: float = 0.02
    # one of cduuf_mav/miqp/registry.py's choices(): "auto" or a registered backend's name
    backend: str = "auto"
    time_limit_s: float = 0.5
    # a hard deadline per tick (s) covering all of its work (rows, bounds, QPs, search, checks):
    # past it the solve stops with the best feasible answer and its proven gap (backend
    # "exact"; status "feasible") or the safe fallback, and the switch check is skipped
    # (counters "deadline", "switch_check_skipped"); 0 = none (time_limit_s bounds the branch
    # and bound alone, as before)
    tick_deadline_s: float = 0.0
    threads: int = 1
    # gurobi: before branch and bound, try to prove the previous optimal assignment still optimal
    # (its convex QP against lower bounds of every other assignment, cduuf_mav/miqp/bounds.py);
    # an exact shortcut: same answer as the MIQP, about 5x faster per tick when it holds
    certify_assignment: bool = True
    # the convex QP of one assignment (certificate, switch checks, enumeration): "dual" = the
    # Goldfarb-Idnani dual active-set method (quadprog) on an equivalent reduced form, exact,
    # no model update (cduuf_mav/miqp/dual_qp.py), the backend's own QP where it does not apply;
    # "backend" = always the backend's own (gurobi's QP model, Clarabel on the scip backend)
    assignment_qp: Literal["dual", "backend"] = "dual"
    feasibility_tol: float = 1e-9
    integrality_tol: float = 1e-9
    optimality_tol: float = 1e-9
    mip_gap: float = 1e-9
    solution_check_tol: float = 1e-4
    # brake: u = -clip(k v, xi) per axis; zero: u = 0; safety_qp: the command nearest the brake
    # that meets the CBF rows (17c) and the box (least CBF violation if none does), brake if that
    # QP fails (cduuf_mav/miqp/safety_qp.py). The literal profile brakes.
    fallback: FallbackRule = "safety_qp"
    brake_gain_per_s: float = 2.0
    fallback_assignment: FallbackAssignment = "keep"
    # ground station (cduuf gcs / up): factor of the per-UAV sampling margin added to every UAV's
    # separation margin, 0.5 sqrt(3) xi (T + a)^2 for tick period T and sample age a (the
    # displacement the CBF, imposed once per tick on samples a old, cannot see; docs/gcs.md,
    # *Sampling margin*); 0 = none (literal). Not used in-process (cduuf sim has no sample age).
    sampling_margin_scale: float = 1.0

    # ---- derived ----------------------------------------------------------------------
    def p_matrix(self) -> np.ndarray:
        """The 6x6 CLF matrix P = [[P1, P2], [P2^T, P3]]."""
        p1, p2, p3 = (np.asarray(m, dtype=float) for m in (self.p1, self.p2, self.p3))
        return np.block([[p1, p2], [p2.T, p3]])

    def validate(self) -> ControllerConfig:
        """Cross-field checks; raises ConfigError naming the field. Returns self."""
        positive = ("c_assign", "l_slack", "eps", "kappa", "delta_max", "d_min_m", "dt_s",
                    "time_limit_s", "w3_rate", "w3_rate_far", "w3_sat_v", "feasibility_tol", "integrality_tol",
                    "optimality_tol", "solution_check_tol")
        for name in positive:
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a finite number > 0, got {v!r}")
        for name in ("mip_gap", "hysteresis_rel", "brake_gain_per_s", "matched_slack_weight", "surface_gamma_per_s",
                     "sampling_margin_scale", "tick_deadline_s", "corridor_slope", "corridor_smooth_m",
                     "corridor_glide_margin_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {v!r}")
        for name in ("corridor_h_safe_m", "corridor_h0_m"):
            if not np.isfinite(getattr(self, name)):
                raise ConfigError(f"{name} must be finite, got {getattr(self, name)!r}")
        if self.corridor_h_safe_m < self.corridor_h0_m:
            raise ConfigError(f"corridor_h_safe_m must be >= corridor_h0_m, got {self.corridor_h_safe_m!r} < "
                              f"{self.corridor_h0_m!r}")
        if not (0.0 < self.corridor_brake_frac <= 1.0):
            raise ConfigError(f"corridor_brake_frac must be in (0, 1], got {self.corridor_brake_frac!r}")
        if not (np.isfinite(self.corridor_gamma_per_s) and self.corridor_gamma_per_s > 0):
            raise ConfigError(f"corridor_gamma_per_s must be a finite number > 0, got {self.corridor_gamma_per_s!r}")
        if self.hysteresis_rel >= 1:
            raise ConfigError(f"hysteresis_rel must be < 1, got {self.hysteresis_rel!r}")
        if self.kappa <= 1:
            raise ConfigError(f"kappa must be > 1 (paper: kappa > 1), got {self.kappa!r}")
        if self.threads < 1:
            raise ConfigError(f"threads must be >= 1, got {self.threads!r}")
        from cduuf_mav.miqp.registry import choices  # the registry imports no solver

        if self.backend not in choices():
            raise ConfigError(f"backend must be one of {', '.join(choices())}, got {self.backend!r}")
        # the matched slack is at most delta_max / kappa ((17d)); its price must stay below C so
        # that it never competes with the compatibility term (17a)
        if self.matched_slack_weight * (self.delta_max / self.kappa) ** 2 >= self.c_assign:
            raise ConfigError("matched_slack_weight * (delta_max / kappa)^2 must be < c_assign (the matched-slack "
                              f"price could exceed C): {self.matched_slack_weight!r} * "
                              f"({self.delta_max!r} / {self.kappa!r})^2 >= {self.c_assign!r}")
        if not self.matched_slack_cap >= 0:  # inf = no cap (literal); NaN fails too
            raise ConfigError(f"matched_slack_cap must be >= 0 (inf = no cap), got {self.matched_slack_cap!r}")
        for name in ("p1", "p2", "p3"):
            m = np.asarray(getattr(self, name), dtype=float)
            if not np.all(np.isfinite(m)):
                raise ConfigError(f"{name} must be finite")
        for name in ("p1", "p3"):
            m = np.asarray(getattr(self, name), dtype=float)
            if not np.allclose(m, m.T):
                raise ConfigError(f"{name} must be symmetric")
        for name in ("p1", "p3"):
            if np.min(np.linalg.eigvalsh(np.asarray(getattr(self, name), dtype=float))) <= 0:
                raise ConfigError(f"{name} must be positive definite")
        p2 = np.asarray(self.p2, dtype=float)
        if np.min(np.linalg.eigvalsh(0.5 * (p2 + p2.T))) <= 0:
            raise ConfigError("p2 must be positive definite (paper, eq. 12)")
        p = self.p_matrix()
        if np.min(np.linalg.eigvalsh(p)) <= 0:
            raise ConfigError("P = [[p1, p2], [p2^T, p3]] is not positive definite (p1, p2, p3)")
        return self


_LITERAL: dict[str, Any] = {
    "p1": _diag(0.5),
    "p3": _diag(3.0),
    "w3_form": "linear",
    "w3_rate": 0.5,
    "matched_slack_cap": float("inf"),
    "matched_slack_weight": 0.0,
    "scale_17d": False,
    "cbf_rhs_clip": False,
    "hysteresis_rel": 0.0,
    "hard_compatibility": False,
    "surface_barrier": False,
    "corridor": False,
    "fallback": "brake",
    "sampling_margin_scale": 0.0,
}


def profile_values(profile: Profile) -> dict[str, Any]:
    """The field values a profile sets (on top of the struct defaults)."""
    if profile == "literal":
        return {"profile": "literal", **_LITERAL}
    if profile == "default":
        return {"profile": "default"}
    raise ConfigError(f"profile must be 'literal' or 'default', got {profile!r}")


def _convert(raw: Mapping[str, Any], label: str) -> ControllerConfig:
    cfg = tomlfile.convert(dict(raw), ControllerConfig, label, ConfigError)
    try:
        return cfg.validate()
    except ConfigError as exc:
        raise ConfigError(f"{label}: {exc}") from exc


def load_config(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> ControllerConfig:
    """Build a ControllerConfig: profile values, then the TOML file at ``path`` (top-level keys
    or a ``[controller]`` table), then ``overrides`` (e.g. a scenario's ``[controller]``)."""
    file_raw: dict[str, Any] = {}
    label = "controller config"
    if path is not None:
        p = Path(path)
        label = str(p)
        file_raw = tomlfile.read_toml(p, ConfigError, "configuration file")
        if set(file_raw) == {"controller"} and isinstance(file_raw["controller"], dict):
            file_raw = file_raw["controller"]
    over = dict(overrides or {})
    profile = over.get("profile", file_raw.get("profile", "default"))
    base = profile_values(profile)
    return _convert({**base, **file_raw, **over}, label)


def literal_config(**overrides: Any) -> ControllerConfig:
    """The paper exactly as written (profile ``literal``), with optional overrides."""
    return load_config(overrides={"profile": "literal", **overrides})


def default_config(**overrides: Any) -> ControllerConfig:
    """The project default profile, with optional overrides."""
    return load_config(overrides={"profile": "default", **overrides})


def to_toml_dict(cfg: ControllerConfig) -> dict[str, Any]:
    """Plain dict of every field, ready for a TOML writer."""
    d = msgspec.to_builtins(cfg)
    return {k: ([list(r) for r in v] if k in ("p1", "p2", "p3") else v) for k, v in d.items()}
