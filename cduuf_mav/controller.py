"""The control tick: fleet snapshot in, accelerations and assignment out (pure, no I/O).

``Controller.tick(snap)`` computes M (eq. 8), the CLF/CBF rows (13), (16), solves the MIQP (17)
on the configured backend and returns a :class:`TickResult`. It never raises:

- invalid input (wrong shapes, NaN/inf in a used state, xi <= 0) -> status ``invalid_input``;
- infeasible, time limit, solver error, or a solver answer that fails the independent
  feasibility check -> status ``infeasible`` / ``timeout`` / ``error``.

In every non-optimal case the safe fallback is sent: ``brake`` (default) commands
u = -clip(k v, -xi, xi) per axis (k = ``brake_gain_per_s``, v the UAV's ENU velocity): maximum
braking within the box |u| <= xi once |v| >= xi / k, no commanded motion otherwise; ``zero``
commands u = 0 (hold velocity). The assignment reported on a fallback tick is the last optimal
one (``fallback_assignment = "keep"``, default; it is also what the next switch check compares
against) or none (``"drop"``, and the next optimal tick starts afresh).

Modelling choices for partial fleets: an unavailable USV (``usv_available`` False) is taken out
of the problem (alpha[j, :] = 0, its CLF rows and slack cost off); an uncontrolled UAV
(``uav_controlled`` False) gets u = 0 (its current velocity is held in the CBF prediction), no
assignment and no CLF rows, but stays in the CBF rows as an obstacle for the others (dropped
from them only if its own state is not finite).

Switch check: when the optimal assignment differs from the previous one and
``verify_switches`` is on, the fixed-assignment convex QP of the previous assignment is solved;
if it is cheaper (or within ``hysteresis_rel`` relative cost, 0 in the literal profile: an
exact tie keeps the previous assignment, which is also optimal), the previous assignment and
its QP solution are used. This catches solvers reporting OPTIMAL for a non-optimal assignment.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections import Counter
from collections.abc import Sequence

import numpy as np

from cduuf_mav.config import ControllerConfig
from cduuf_mav.constraints import GlideReference, cbf_rows, clf_rows, corridor_rows
from cduuf_mav.features import compatibility
from cduuf_mav.fleet import FeatureRule, FleetSnapshot, TickDiagnostics, TickResult, TickStatus
from cduuf_mav.miqp import BackendUnavailable, Solver, make_backend, registry
from cduuf_mav.miqp.problem import Solution, TickProblem
from cduuf_mav.miqp.safety_qp import safety_command

log = logging.getLogger(__name__)


def surface_lower_bound(q: np.ndarray, p: np.ndarray, xi: np.ndarray, z_floor: float, gamma: float) -> np.ndarray:
    """Lower bound on u_z (m/s^2) from the surface barrier h = 2 xi (z - z_floor) - v_z^2 (the
    paper's (15) with the sea surface as the obstacle, D_min = 0), h-dot >= -gamma h, applied
    while descending (v_z < 0): u_z >= xi - gamma h / (2 |v_z|), clipped to [-xi, xi] so the
    row can always be met. A linear gamma lets the UAV settle on the surface exponentially
    (|v_z| <= gamma (z - z_floor)); the paper's eps h^3 would stall it centimetres above."""
    vz = p[:, 2]
    h = 2.0 * xi * (q[:, 2] - z_floor) - vz**2
    lb = np.where(vz < -1e-9, xi - gamma * h / (2.0 * np.maximum(-vz, 1e-9)), -np.inf)
    return np.clip(lb, -xi, xi)


def surface_floor_m(surface_z_m: float, gamma: float, usv_pos: np.ndarray, usv_vel: np.ndarray,
                    available: np.ndarray) -> float:
    """The surface barrier's floor (m, ENU z): ``surface_z_m`` below the mean sea surface in a
    calm sea (every deck at z = 0, at rest: the floor unchanged); in waves below the lowest
    available deck too, by the decks' largest heave rate over ``gamma`` more, so that a UAV
    riding any deck down at that rate is not braked by the barrier (it needs |v_z| <= gamma
    (z - floor)). The approach corridor, not this floor, keeps UAVs off the waves away from their
    decks."""
    ok = np.asarray(available, dtype=bool) & np.all(np.isfinite(usv_pos), axis=1) & np.all(np.isfinite(usv_vel), axis=1)
    if not ok.any():
        return float(surface_z_m)
    low = min(0.0, float(np.min(np.asarray(usv_pos)[ok, 2])))
    rate = float(np.max(np.abs(np.asarray(usv_vel)[ok, 2])))
    return float(surface_z_m + low - rate / gamma)


def _finite(x: np.ndarray, *, nan: float = 0.0, posinf: float | None = None, neginf: float | None = None) -> np.ndarray:
    """``np.nan_to_num(x, nan=, posinf=, neginf=)``, without its cost when ``x`` is already finite."""
    return x if np.isfinite(x).all() else np.nan_to_num(x, nan=nan, posinf=posinf, neginf=neginf)


class InvalidInput(ValueError):
    """A snapshot the controller cannot use (shape or non-finite value)."""


class Controller:
    """The paper's landing controller for a fleet of ``n_uav`` UAVs and ``n_usv`` USVs."""

    def __init__(self, config: ControllerConfig, feature_rules: Sequence[FeatureRule], n_uav: int, n_usv: int) -> None:
        self.config = config.validate()
        self.rules = tuple(feature_rules)
        self.n_uav = int(n_uav)
        self.n_usv = int(n_usv)
        self.counters: Counter[str] = Counter()
        self._prev: np.ndarray | None = None  # (n_a,) 0-based USV per UAV, -1 none
        self._m_key: bytes | None = None  # features of the cached M
        self._m_cache: np.ndarray | None = None
        self._backend: Solver | None = None
        self._backend_error = ""
        self._open_backend(config.backend)
        cfg = self.config
        self._p1, self._p2, self._p3 = (np.asarray(m, dtype=float) for m in (cfg.p1, cfg.p2, cfg.p3))

    # ---- backend handling ------------------------------------------------------------------
    def _open_backend(self, name: str) -> None:
        try:
            self._backend = make_backend(self.config, name)
        except BackendUnavailable as exc:
            self._backend = None
            self._backend_error = str(exc)
            log.warning("MIQP backend %s unavailable: %s", name, exc)
        except Exception as exc:  # noqa: BLE001 - a tick must never raise
            self._backend = None
            self._backend_error = f"{type(exc).__name__}: {exc}"
            log.warning("MIQP backend %s failed to start: %s", name, exc)

    @property
    def backend_name(self) -> str:
        """Name of the backend solving the ticks (``none`` if no backend could start)."""
        return self._backend.name if self._backend is not None else "none"

    def _solve(self, prob: TickProblem, fixed: np.ndarray | None = None, deadline: float | None = None) -> Solution:
        if self._backend is None:
            return Solution(status="error", message=f"no MIQP backend: {self._backend_error}")
        if deadline is not None and time.perf_counter() >= deadline:
            return Solution(status="timeout", message="tick deadline passed before the solve")
        try:
            if deadline is None:  # no tick deadline: the solver's own limits (the call as before)
                return self._backend.solve(prob, fixed_assignment=fixed)
            return self._backend.solve(prob, fixed_assignment=fixed, deadline=deadline)
        except BackendUnavailable as exc:
            nxt = registry.next_in_auto(self._backend.name) if self.config.backend == registry.AUTO else None
            if nxt is not None:
                log.warning("MIQP backend %s refused the model (%s); switching to %s", self._backend.name, exc, nxt)
                self.counters["backend_switches"] += 1
                self._open_backend(nxt)
                return self._solve(prob, fixed, deadline)
            return Solution(status="error", message=str(exc))

    # ---- input ----------------------------------------------------------------------------------
    def _check(self, snap: FleetSnapshot) -> None:
        n_a, n_s, n_f = self.n_uav, self.n_usv, len(self.rules)
        shapes = (
            ("uav_position_enu_m", (n_a, 3)), ("uav_velocity_enu_mps", (n_a, 3)), ("uav_features", (n_a, n_f)),
            ("uav_accel_limit_mps2", (n_a,)), ("usv_position_enu_m", (n_s, 3)), ("usv_velocity_enu_mps", (n_s, 3)),
            ("usv_accel_enu_mps2", (n_s, 3)), ("usv_features", (n_s, n_f)), ("usv_available", (n_s,)),
            ("uav_controlled", (n_a,)), ("uav_margin_m", (n_a,)),
        )
        for name, shape in shapes:
            arr = getattr(snap, name)
            if getattr(arr, "shape", None) != shape and np.shape(arr) != shape:
                raise InvalidInput(f"{name}: shape {np.shape(arr)}, expected {shape}")
        if len(snap.uav_ids) != n_a or len(snap.usv_ids) != n_s:
            raise InvalidInput(f"ids: {len(snap.uav_ids)} UAVs / {len(snap.usv_ids)} USVs, expected {n_a} / {n_s}")
        if not np.isfinite(snap.t_s):
            raise InvalidInput("t_s is not finite")
        # every value finite (the usual case) is checked at once; the masks only when not
        ctl = np.asarray(snap.uav_controlled, dtype=bool)
        avail = np.asarray(snap.usv_available, dtype=bool)
        for name in ("uav_position_enu_m", "uav_velocity_enu_mps"):
            arr = np.asarray(getattr(snap, name), dtype=float)
            if not np.isfinite(arr).all() and not np.isfinite(arr[ctl]).all():
                raise InvalidInput(f"{name}: not finite for a controlled UAV")
        xi = np.asarray(snap.uav_accel_limit_mps2, dtype=float)
        if not (xi > 0).all() or not np.isfinite(xi).all():  # NaN > 0 is False
            if not np.all(np.isfinite(xi[ctl]) & (xi[ctl] > 0)):
                raise InvalidInput("uav_accel_limit_mps2: must be finite and > 0")
        margin = np.asarray(snap.uav_margin_m, dtype=float)
        if not (margin >= 0).all() or not np.isfinite(margin).all():
            raise InvalidInput("uav_margin_m: must be finite and >= 0 (m)")
        fa = np.asarray(snap.uav_features, dtype=float)
        if np.isnan(fa).any() and np.isnan(fa[ctl]).any():
            raise InvalidInput("uav_features: NaN for a controlled UAV")
        for name in ("usv_position_enu_m", "usv_velocity_enu_mps", "usv_accel_enu_mps2"):
            arr = np.asarray(getattr(snap, name), dtype=float)
            if not np.isfinite(arr).all() and not np.isfinite(arr[avail]).all():
                raise InvalidInput(f"{name}: not finite for an available USV")
        fs = np.asarray(snap.usv_features, dtype=float)
        if np.isnan(fs).any() and np.isnan(fs[avail]).any():
            raise InvalidInput("usv_features: NaN for an available USV")

    def problem(self, snap: FleetSnapshot) -> TickProblem:
        """The tick's MIQP data (after input checks); public for tests, replay and benchmarks."""
        cfg = self.config
        ctl = np.asarray(snap.uav_controlled, dtype=bool)
        avail = np.asarray(snap.usv_available, dtype=bool)
        qa = _finite(np.asarray(snap.uav_position_enu_m, dtype=float))
        pa = _finite(np.asarray(snap.uav_velocity_enu_mps, dtype=float))
        if avail.all():
            qs = np.asarray(snap.usv_position_enu_m, dtype=float)
            vs = np.asarray(snap.usv_velocity_enu_mps, dtype=float)
            ts = np.asarray(snap.usv_accel_enu_mps2, dtype=float)
        else:
            qs = np.where(avail[:, None], np.asarray(snap.usv_position_enu_m, dtype=float), 0.0)
            vs = np.where(avail[:, None], np.asarray(snap.usv_velocity_enu_mps, dtype=float), 0.0)
            ts = np.where(avail[:, None], np.asarray(snap.usv_accel_enu_mps2, dtype=float), 0.0)
        xi = _finite(np.asarray(snap.uav_accel_limit_mps2, dtype=float), nan=0.0, posinf=0.0)
        fa, fs = np.asarray(snap.uav_features, dtype=float), np.asarray(snap.usv_features, dtype=float)
        key = fa.tobytes() + fs.tobytes()
        if key != self._m_key:  # M only changes with a feature event: cached
            self._m_cache = compatibility(_finite(fa, nan=np.inf), _finite(fs, nan=-np.inf), self.rules)
            self._m_key = key
        m = self._m_cache * avail[:, None]  # an unavailable USV leaves the problem: no slack cost, alpha = 0
        glide = GlideReference(cfg.corridor_h_safe_m, cfg.corridor_h0_m, cfg.corridor_slope, cfg.corridor_smooth_m,
                               cfg.corridor_glide_margin_m) if cfg.corridor and cfg.corridor_clf_glide else None
        clf = clf_rows(qa, pa, qs, vs, ts, self._p1, self._p2, self._p3, cfg.w3_form, cfg.w3_rate, cfg.w3_sat_v,
                       cfg.w3_rate_far, glide=glide)
        b = clf.b.copy()
        rhs = clf.rhs.copy()
        off = ~ctl[:, None] | ~avail[None, :]  # rows switched off: -delta <= 0
        b[off] = 0.0
        rhs[off] = 0.0
        # an uncontrolled UAV cannot be made to brake: xi_k = 0 in its pairs' h (15)
        # a per-UAV margin widens pair (i, k)'s separation to D_min + margin_i + margin_k
        cbf = cbf_rows(qa, pa, np.where(ctl, xi, 0.0), cfg.d_min_m, cfg.eps, clip=cfg.cbf_rhs_clip,
                       margin=np.asarray(snap.uav_margin_m, dtype=float))
        g, crhs = cbf.g.copy(), cbf.rhs.copy()
        # rows to drop: a pair with a non-finite state, or with nobody to command (none when every
        # UAV is controlled and the states came in finite: _finite returned the snapshot's arrays)
        if cbf.pairs.size and not (ctl.all() and qa is snap.uav_position_enu_m and pa is snap.uav_velocity_enu_mps):
            raw_q = np.asarray(snap.uav_position_enu_m, dtype=float)
            raw_p = np.asarray(snap.uav_velocity_enu_mps, dtype=float)
            finite = np.all(np.isfinite(raw_q), axis=1) & np.all(np.isfinite(raw_p), axis=1)
            drop = ~(finite[cbf.pairs[:, 0]] & finite[cbf.pairs[:, 1]])
            drop |= ~(ctl[cbf.pairs[:, 0]] | ctl[cbf.pairs[:, 1]])  # nobody to command
            g[drop] = 0.0
            crhs[drop] = 1.0
        cor_g = cor_rhs = None
        if cfg.corridor:  # (17i): the matched pair's corridor barrier (docs/corridor.md)
            cor = corridor_rows(qa, pa, qs, vs, ts, xi, cfg.corridor_h_safe_m, cfg.corridor_h0_m, cfg.corridor_slope,
                                cfg.corridor_smooth_m, cfg.corridor_brake_frac, cfg.corridor_gamma_per_s)
            cor_g, cor_rhs = cor.g.copy(), cor.rhs.copy()
            cor_g[off] = 0.0  # the same pairs as the CLF rows switched off: 0 <= 0
            cor_rhs[off] = 0.0
        forbid = None
        if cfg.hard_compatibility:
            # alpha[j, i] = 0 where M[j, i] = 0, for a controlled UAV with a compatible available USV
            forbid = (m == 0) & (ctl & (m.sum(axis=0) > 0))[None, :]
        return TickProblem(
            forbid=forbid, m=m, clf_b=b, clf_rhs=rhs, cbf_pairs=cbf.pairs, cbf_g=g, cbf_rhs=crhs, xi=xi, controlled=ctl,
            available=avail, c_assign=cfg.c_assign, l_slack=cfg.l_slack, kappa=cfg.kappa, delta_max=cfg.delta_max,
            matched_slack_cap=cfg.matched_slack_cap, scale_17d=cfg.scale_17d, cbf_enabled=cfg.cbf_enabled,
            w_match=cfg.matched_slack_weight, corridor_g=cor_g, corridor_rhs=cor_rhs,
            u_lb_z=self._surface_bound(qa, pa, xi, qs, vs, avail) if cfg.surface_barrier else None,
        )

    def _surface_bound(self, qa: np.ndarray, pa: np.ndarray, xi: np.ndarray, qs: np.ndarray, vs: np.ndarray,
                       avail: np.ndarray) -> np.ndarray:
        cfg = self.config
        floor = surface_floor_m(cfg.surface_z_m, cfg.surface_gamma_per_s, qs, vs, avail)
        return surface_lower_bound(qa, pa, xi, floor, cfg.surface_gamma_per_s)

    def prewarm(self, snap: FleetSnapshot) -> None:
        """Run a tick's pure parts once on ``snap`` and discard the result (input check, the
        rows, the solver's ``prewarm``, the solution check), so that their code
        and data are in the CPU caches when the real tick comes. Changes nothing a tick depends
        on: a backend's prewarm may only re-apply the numbers its model already holds. Never
        raises."""
        try:
            self._check(snap)
            prob = self.problem(snap)
            if self._backend is not None:
                self._backend.prewarm(prob)
            zero_u = np.zeros((prob.n_a, 3))
            prob.max_violation(zero_u, np.zeros((prob.n_a, prob.n_s)), np.zeros((prob.n_s, prob.n_a)))
        except Exception:  # warming is optional
            log.debug("prewarm skipped", exc_info=True)

    # ---- the tick --------------------------------------------------------------------------------
    def tick(self, snap: FleetSnapshot) -> TickResult:
        """One control tick. Never raises; see the module docstring for the fallback rules."""
        t0 = time.perf_counter()
        self.counters["ticks"] += 1
        solver_time = 0.0
        # the tick deadline covers everything below (rows, bounds, QPs, search, checks)
        deadline = t0 + self.config.tick_deadline_s if self.config.tick_deadline_s > 0 else None
        try:
            try:
                self._check(snap)
            except InvalidInput as exc:
                return self._fallback(snap, "invalid_input", str(exc), t0, 0.0)
            if not np.any(snap.uav_controlled):
                # nothing to decide: no UAV follows our setpoints (all lost or out of offboard);
                # the empty problem is trivially optimal, the assignment is kept for when they return
                self.counters["no_uav_controlled"] += 1
                self.counters["optimal"] += 1
                return TickResult(
                    accel_enu_mps2=np.zeros((len(snap.uav_ids), 3)), assignment=(None,) * len(snap.uav_ids),
                    diagnostics=TickDiagnostics(
                        status="optimal", backend=self.backend_name, wall_time_s=time.perf_counter() - t0,
                        solver_time_s=0.0, objective=0.0, fallback=False, switched=False,
                        message="no UAV under control", counters=dict(self.counters)))
            prob = self.problem(snap)
            sol = self._solve(prob, deadline=deadline)
            solver_time += sol.solver_time_s
            compat_relaxed = False
            if prob.forbid is not None and np.any(prob.forbid) and (
                    sol.status == "infeasible" or (sol.ok and sol.alpha is not None and np.any(sol.alpha[prob.forbid] > 0.5))):
                # no compatible assignment is feasible (or the backend ignored forbid): solve the
                # priced form; its command meets every row, but its incompatible assignment is not
                # reported nor kept (the previous one is)
                forbid = prob.forbid
                prob = dataclasses.replace(prob, forbid=None)
                if sol.status == "infeasible":  # a backend that ignored forbid already answered the priced form
                    sol = self._solve(prob, deadline=deadline)
                    solver_time += sol.solver_time_s
                compat_relaxed = sol.usable
            if deadline is not None and sol.status in ("feasible", "timeout"):
                self.counters["deadline"] += 1  # the deadline stopped the search
            if not sol.usable:
                return self._fallback(snap, sol.status, sol.message, t0, solver_time, prob)
            status: TickStatus = "feasible" if sol.status == "feasible" else "optimal"
            assert sol.u is not None and sol.delta is not None and sol.alpha is not None  # every backend's optimum has them
            viol = prob.max_violation(sol.u, sol.delta, sol.alpha)
            if not viol <= self.config.solution_check_tol:
                self.counters["check_failed"] += 1
                return self._fallback(snap, "error", f"solution check failed: violation {viol:.3g}", t0, solver_time,
                                      prob)
            new = sol.assignment()
            prev = self._prev
            switched = False
            message = ""
            if compat_relaxed:
                self.counters["compat_relaxed"] += 1
                self.counters[status] += 1
                message = ("no compatible assignment feasible: command of the priced model, previous assignment kept "
                           f"(priced model chose {self._ids(snap, new)})")
                log.info(message)
                u = np.clip(np.where(prob.controlled[:, None], sol.u, 0.0), -prob.xi[:, None], prob.xi[:, None])
                if prev is None:  # nothing to keep: report the priced one without its incompatible pairs
                    shown = np.where(new >= 0, new, 0)
                    report = self._ids(snap, np.where((new >= 0) & ~forbid[shown, np.arange(len(new))], new, -1))
                else:
                    report = self._ids(snap, prev)
                return TickResult(
                    accel_enu_mps2=u, assignment=report,
                    diagnostics=TickDiagnostics(
                        status=status, backend=self.backend_name, wall_time_s=time.perf_counter() - t0,
                        solver_time_s=solver_time, objective=sol.objective, fallback=False, switched=False,
                        message=message, counters=dict(self.counters)))
            if prev is not None and not np.array_equal(new, prev):
                # the previous assignment must still be feasible (controlled UAVs, available
                # USVs, compatibility) for its QP to be a candidate to keep
                past = deadline is not None and time.perf_counter() >= deadline
                if past and self.config.verify_switches:
                    self.counters["switch_check_skipped"] += 1  # no time left: the solver's answer stands
                if prob.admits_assignment(prev) and self.config.verify_switches and not past:
                    alt = self._solve(prob, fixed=prev)
                    solver_time += alt.solver_time_s
                    self.counters["switch_checks"] += 1
                    alt_obj, sol_obj = alt.objective, sol.objective
                    if alt.usable and alt_obj is not None and sol_obj is not None:
                        scale = 1.0 + abs(sol_obj)
                        if alt_obj < sol_obj - 1e-7 * scale:
                            self.counters["switch_rejected_not_optimal"] += 1
                            message = f"solver's switch not optimal: kept previous ({alt_obj:.6g} < {sol_obj:.6g})"
                            log.info(message)
                            sol, new = alt, prev
                        elif alt_obj <= sol_obj + self.config.hysteresis_rel * abs(sol_obj) + 1e-9 * scale:
                            self.counters["switch_held"] += 1
                            sol, new = alt, prev
                        else:
                            message = f"switch: previous assignment costs {alt_obj:.6g} > {sol_obj:.6g}"
                    else:
                        message = f"switch: previous assignment's QP {alt.status}"
                switched = not np.array_equal(new, prev)
                if switched:
                    self.counters["switches"] += 1
            self._prev = new
            if status == "feasible" and sol.status == "optimal":  # the kept assignment's QP is exact
                status = "optimal"
            self.counters[status] += 1
            if status == "feasible":
                gap = sol.extra.get("gap_rel")
                message = f"{message}; deadline: feasible, relative gap {gap:.2e}" if message else \
                    f"deadline: feasible, relative gap {gap:.2e}"
            assert sol.u is not None  # the optimum, or the kept assignment's QP (alt.ok)
            u = np.where(prob.controlled[:, None], sol.u, 0.0)
            u = np.clip(u, -prob.xi[:, None], prob.xi[:, None])
            return TickResult(
                accel_enu_mps2=u,
                assignment=self._ids(snap, new),
                diagnostics=TickDiagnostics(
                    status=status, backend=self.backend_name, wall_time_s=time.perf_counter() - t0,
                    solver_time_s=solver_time, objective=sol.objective, fallback=False, switched=switched,
                    message=message, counters=dict(self.counters),
                ),
            )
        except Exception as exc:  # the control loop must never see an exception
            log.exception("control tick failed")
            return self._fallback(snap, "error", f"{type(exc).__name__}: {exc}", t0, solver_time)

    @staticmethod
    def _ids(snap: FleetSnapshot, assign: np.ndarray | None) -> tuple[int | None, ...]:
        if assign is None:
            return tuple(None for _ in snap.uav_ids)
        return tuple(snap.usv_ids[j] if 0 <= j < len(snap.usv_ids) else None for j in assign)

    def _fallback(self, snap: FleetSnapshot, status: str, message: str, t0: float, solver_time: float,
                  prob: TickProblem | None = None) -> TickResult:
        self.counters[status] += 1
        self.counters["fallbacks"] += 1
        n_a = len(snap.uav_ids)
        try:
            v = np.nan_to_num(np.asarray(snap.uav_velocity_enu_mps, dtype=float).reshape(n_a, 3))
            xi = np.nan_to_num(np.asarray(snap.uav_accel_limit_mps2, dtype=float).reshape(n_a), nan=0.0, posinf=0.0)
            xi = np.maximum(xi, 0.0)
            ctl = np.asarray(snap.uav_controlled, dtype=bool).reshape(n_a)
            if self.config.fallback in ("brake", "safety_qp"):
                u = -np.clip(self.config.brake_gain_per_s * v, -xi[:, None], xi[:, None])
            else:
                u = np.zeros((n_a, 3))
            u = np.where(ctl[:, None], u, 0.0)
            if self.config.fallback == "safety_qp" and prob is not None:
                # second tier (only solver failures pass ``prob``): the command nearest the brake
                # that meets the CBF rows and the box (least CBF violation if none does); the
                # brake if the QP solver fails or raises
                try:
                    safe = safety_command(prob, u)
                except Exception:  # keep the brake computed above
                    log.exception("safety QP failed")
                    safe = None
                if safe is not None:
                    u = safe
                    self.counters["safety_qp"] += 1
                    message = f"{message}; safety QP command"
                else:
                    self.counters["safety_qp_failed"] += 1
        except Exception:  # noqa: BLE001 - malformed snapshot: command nothing
            u = np.zeros((max(n_a, 0), 3))
        if self.config.fallback_assignment == "drop":
            self._prev = None
        assign = self._ids(snap, self._prev) if len(snap.uav_ids) == (len(self._prev) if self._prev is not None else -1) \
            else tuple(None for _ in snap.uav_ids)
        if self._prev is None:
            assign = tuple(None for _ in snap.uav_ids)
        return TickResult(
            accel_enu_mps2=u,
            assignment=assign,
            diagnostics=TickDiagnostics(
                status=status, backend=self.backend_name, wall_time_s=time.perf_counter() - t0,  # type: ignore[arg-type]
                solver_time_s=solver_time, objective=None, fallback=True, switched=False, message=message,
                counters=dict(self.counters),
            ),
        )

    def reset(self) -> None:
        """Forget the last assignment and the counters."""
        self._prev = None
        self.counters.clear()


def make_controller(config: ControllerConfig, feature_rules: Sequence[FeatureRule], n_uav: int,
                    n_usv: int) -> Controller:
    """The controller ``config.controller`` names: the joint MIQP (:class:`Controller`) or the
    decoupled baseline (:class:`cduuf_mav.baseline.BaselineController`)."""
    if config.controller == "baseline":
        from cduuf_mav.baseline import BaselineController

        return BaselineController(config, feature_rules, n_uav, n_usv)
    return Controller(config, feature_rules, n_uav, n_usv)
