"""The CLF (12)-(13) and CBF (14)-(16) constraints of one tick in linear form.

Frames and units: ENU, m, m/s, m/s^2. With z = [e; e-dot], e = q_i - eta_j and
e-ddot = u_i - tau_j (UAV double integrator eq. 5, USV eq. 6), V = 1/2 z^T P z and

    V-dot = e^T P1 e-dot + e-dot^T P2^T e-dot + b^T (u_i - tau_j),   b = P2^T e + P3 e-dot,

so (17b) reads  b^T u_i - delta_ij <= -(e^T P1 e-dot + e-dot^T P2^T e-dot - b^T tau_j) - W3(z).

With q = q_i - q_k, p = p_i - p_k, n = q/|q|, p-bar = n^T p (14), h from (15):

    h-dot = 2 (xi_i + xi_k) p-bar - 2 p-bar [ (|p|^2 - p-bar^2)/|q| + n^T (u_i - u_k) ]

so (17c) (h-dot + eps h^3 >= 0) reads  g^T (u_i - u_k) <= r  with g = 2 p-bar n and
r = 2 (xi_i + xi_k) p-bar - 2 p-bar (|p|^2 - p-bar^2)/|q| + eps h^3.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from cduuf_mav.config import W3Form


@dataclass(frozen=True)
class ClfRows:
    """(17b) for every (UAV i, USV j): ``b[i, j] @ u_i - delta[i, j] <= rhs[i, j]``.
    Also the CLF value V[i, j] and W3[i, j] at the current state."""

    b: np.ndarray  # (n_a, n_s, 3)
    rhs: np.ndarray  # (n_a, n_s)
    v: np.ndarray  # (n_a, n_s)
    w3: np.ndarray  # (n_a, n_s)


@dataclass(frozen=True)
class CbfRows:
    """(17c) for every unordered UAV pair (i, k), i < k: ``g[p] @ (u_i - u_k) <= rhs[p]``.
    Also h[p] of eq. (15) and the pair's distance |q| (m)."""

    pairs: np.ndarray  # (n_p, 2) int, 0-based UAV rows
    g: np.ndarray  # (n_p, 3)
    rhs: np.ndarray  # (n_p,)
    h: np.ndarray  # (n_p,)
    dist: np.ndarray  # (n_p,)


def clf_value(e: np.ndarray, edot: np.ndarray, p1: np.ndarray, p2: np.ndarray, p3: np.ndarray) -> np.ndarray:
    """V = 1/2 z^T P z (eq. 12) over the last axis of ``e``, ``edot`` (..., 3)."""
    return 0.5 * (
        np.einsum("...a,ab,...b->...", e, p1, e)
        + 2.0 * np.einsum("...a,ab,...b->...", e, p2, edot)
        + np.einsum("...a,ab,...b->...", edot, p3, edot)
    )


def w3_value(v: np.ndarray, form: W3Form, rate: float, sat_v: float, rate_far: float = 0.5) -> np.ndarray:
    """W3 as a function of V: ``linear`` rate*V; ``blended``
    rate_far*V + (rate - rate_far)*V/(1 + V/sat_v) (rate near V = 0, rate_far for V >> sat_v)."""
    v = np.asarray(v, dtype=float)
    if form == "linear":
        return rate * v
    if form == "blended":
        return rate_far * v + (rate - rate_far) * v / (1.0 + np.maximum(v, 0.0) / sat_v)
    raise ValueError(f"unknown W3 form {form!r}")


@dataclass(frozen=True)
class GlideReference:
    """The CLF's vertical target on the glide slope: R(d) = clip(F, -margin, h_safe) + margin
    above the deck, F = h0 + k (s - c) the corridor's cone, s = sqrt(d^2 + c^2), d the horizontal
    distance (m) to the deck: ``margin`` (m) above the corridor's floor, and the deck itself
    (R = 0) once the floor is ``margin`` below it."""

    h_safe: float
    h0: float
    slope: float
    smooth: float
    margin: float

    def shift(self, e: np.ndarray, edot: np.ndarray, acc: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(e - R e_z, e-dot - R-dot e_z, tau', -R' r_h / s) for rows of e = q_i - eta_j (m),
        e-dot (m/s), tau (m/s^2): e-ddot = u + (-R' r_h / s) u_z-row - tau'."""
        rh, wh, th = e[:, :2], edot[:, :2], acc[:, :2]
        s = np.sqrt((rh * rh).sum(axis=1) + self.smooth**2)
        raw = self.h0 + self.slope * (s - self.smooth)  # the corridor's floor on the cone
        r = np.clip(raw, -self.margin, self.h_safe) + self.margin
        k = np.where((raw > -self.margin) & (raw < self.h_safe), self.slope, 0.0)
        sdot = (rh * wh).sum(axis=1) / s
        e2, ed2, acc2 = e.copy(), edot.copy(), acc.copy()
        e2[:, 2] -= r
        ed2[:, 2] -= k * sdot
        # R-ddot = k s-ddot, s-ddot = (|w_h|^2 + r_h.(u_h - tau_h)) / s - s-dot^2 / s
        acc2[:, 2] += k * (((wh * wh).sum(axis=1) - (rh * th).sum(axis=1)) / s - sdot**2 / s)
        return e2, ed2, acc2, -(k / s)[:, None] * rh


def clf_rows(
    uav_pos: np.ndarray,
    uav_vel: np.ndarray,
    usv_pos: np.ndarray,
    usv_vel: np.ndarray,
    usv_acc: np.ndarray,
    p1: np.ndarray,
    p2: np.ndarray,
    p3: np.ndarray,
    w3_form: W3Form,
    w3_rate: float,
    w3_sat_v: float,
    w3_rate_far: float = 0.5,
    glide: GlideReference | None = None,
) -> ClfRows:
    """(17b) in linear form for every UAV-USV pair (arrays (n_a, 3) and (n_s, 3), ENU).

    With ``glide`` (default profile with the approach corridor) the CLF's target is not the deck
    but the point R(d) above it on the glide slope (:class:`GlideReference`): e = q_i - eta_j -
    R e_z. Then e-ddot = A u_i - tau' with A = I but A[z, :2] = -R'(s) r_h / s, so V-dot is still
    affine in u_i: b is replaced by A^T b and tau by tau' (docs/corridor.md)."""
    e = (uav_pos[:, None, :] - usv_pos[None, :, :]).reshape(-1, 3)  # (n_a n_s, 3) rows (i, j)
    edot = (uav_vel[:, None, :] - usv_vel[None, :, :]).reshape(-1, 3)
    acc = np.broadcast_to(usv_acc[None, :, :], (uav_pos.shape[0], usv_pos.shape[0], 3)).reshape(-1, 3)
    lift_rh = None
    if glide is not None:
        e, edot, acc, lift_rh = glide.shift(e, edot, acc)
    e_p1, e_p2 = e @ p1, e @ p2
    b = e_p2 + edot @ p3.T  # rows of b^T = e^T P2 + e-dot^T P3^T
    if lift_rh is not None:  # b^T A u = (A^T b) . u, drift with tau' (computed with b before A^T)
        drift_b = b
        b = b.copy()
        b[:, :2] += lift_rh * b[:, 2:3]
    else:
        drift_b = b
    # e^T P1 e-dot + e-dot^T P2^T e-dot - b^T tau, and V = 1/2 (e^T P1 e + 2 e^T P2 e-dot + e-dot^T P3 e-dot)
    drift = (e_p1 * edot).sum(axis=1) + ((edot @ p2) * edot).sum(axis=1) - (drift_b * acc).sum(axis=1)
    v = 0.5 * ((e_p1 * e).sum(axis=1) + 2.0 * (e_p2 * edot).sum(axis=1) + ((edot @ p3) * edot).sum(axis=1))
    shape = (uav_pos.shape[0], usv_pos.shape[0])
    v = v.reshape(shape)
    w3 = w3_value(v, w3_form, w3_rate, w3_sat_v, w3_rate_far)
    return ClfRows(b=b.reshape(*shape, 3), rhs=-drift.reshape(shape) - w3, v=v, w3=w3)


def h_value(q: np.ndarray, p: np.ndarray, xi_sum: np.ndarray | float, d_min: np.ndarray | float) -> np.ndarray:
    """h of eq. (15) for relative positions ``q`` and velocities ``p`` (..., 3); ``d_min`` (m)
    a scalar or one separation per pair."""
    dist = np.linalg.norm(q, axis=-1)
    pbar = np.einsum("...a,...a->...", q, p) / np.maximum(dist, 1e-12)
    return 2.0 * np.asarray(xi_sum) * (dist - d_min) - pbar**2


@functools.lru_cache(maxsize=64)
def _pairs(n: int) -> np.ndarray:
    """(n (n - 1) / 2, 2) every unordered pair i < k, row-major; read-only (cached per n)."""
    out = np.array([(i, k) for i in range(n) for k in range(i + 1, n)], dtype=int).reshape(-1, 2)
    out.flags.writeable = False
    return out


def cbf_rows(
    uav_pos: np.ndarray,
    uav_vel: np.ndarray,
    xi: np.ndarray,
    d_min: float,
    eps: float,
    clip: bool = False,
    margin: np.ndarray | None = None,
) -> CbfRows:
    """(17c) in linear form for every unordered UAV pair. ``margin`` ((n_a,) m >= 0, default 0)
    widens pair (i, k)'s separation to d_min + margin_i + margin_k in h (15). With ``clip`` the right side is capped
    at |g|_1 (xi_i + xi_k) + 1: above that bound the row cannot bind for any |u| <= xi, so the
    feasible set is unchanged, but the row no longer carries coefficients near eps h^3 ~ 1e9."""
    n = uav_pos.shape[0]
    pairs = _pairs(n)
    if pairs.size == 0:
        z = np.zeros(0)
        return CbfRows(pairs=pairs, g=np.zeros((0, 3)), rhs=z, h=z, dist=z)
    q = uav_pos[pairs[:, 0]] - uav_pos[pairs[:, 1]]
    p = uav_vel[pairs[:, 0]] - uav_vel[pairs[:, 1]]
    dist = np.sqrt((q * q).sum(axis=1))
    safe = np.maximum(dist, 1e-9)
    nvec = np.where(dist[:, None] > 1e-9, q / safe[:, None], np.array([0.0, 0.0, 1.0]))
    pbar = np.einsum("pa,pa->p", nvec, p)
    xi_sum = xi[pairs[:, 0]] + xi[pairs[:, 1]]
    sep = d_min if margin is None else d_min + margin[pairs[:, 0]] + margin[pairs[:, 1]]
    h = 2.0 * xi_sum * (dist - sep) - pbar**2
    p2 = np.einsum("pa,pa->p", p, p)
    g = 2.0 * pbar[:, None] * nvec
    rhs = 2.0 * xi_sum * pbar - 2.0 * pbar * (p2 - pbar**2) / safe + eps * h**3
    if clip:
        rhs = np.minimum(rhs, np.abs(g).sum(axis=1) * xi_sum + 1.0)
    return CbfRows(pairs=pairs, g=g, rhs=rhs, h=h, dist=dist)


CORRIDOR_CLIP_MARGIN = 1e-3
"""How far (m/s^2) below the strongest climb the box allows a clipped corridor row asks for."""


@dataclass(frozen=True)
class CorridorRows:
    """The approach corridor's barrier row (17i) for every (UAV i, USV j), to hold when UAV i is
    matched to USV j: ``g[i, j] @ u_i <= rhs[i, j]``. Also the barrier y[i, j] (m): height above
    the corridor floor (negative below it)."""

    g: np.ndarray  # (n_a, n_s, 3)
    rhs: np.ndarray  # (n_a, n_s)
    y: np.ndarray  # (n_a, n_s)
    ydot: np.ndarray  # (n_a, n_s) y-dot, m/s
    c0: np.ndarray  # (n_a, n_s) the drift of y-ddot = -g . u_i + c0, m/s^2


def corridor_rows(
    uav_pos: np.ndarray,
    uav_vel: np.ndarray,
    usv_pos: np.ndarray,
    usv_vel: np.ndarray,
    usv_acc: np.ndarray,
    xi: np.ndarray,
    h_safe: float,
    h0: float,
    slope: float,
    smooth: float,
    brake_frac: float,
    gamma: float,
) -> CorridorRows:
    """(17i) in linear form (ENU; arrays (n_a, 3), (n_s, 3), xi (n_a,) m/s^2).

    With r = q_i - eta_j, w = p_i - nu_j, s = sqrt(|r_h|^2 + c^2) (c = ``smooth``) the floor is
    F = min(h_safe, h0 + k (s - c)) above the deck and the barrier y = r_z - F. On the cone
    (h0 + k (s - c) < h_safe) F-dot = k r_h.w_h / s and
    F-ddot = k [(|w_h|^2 + r_h.(u_h - tau_h)) / s - (r_h.w_h)^2 / s^3]; on the flat top F is
    constant. So y-ddot = a . u_i + c0, affine in u_i, and the row asks y-ddot >= L with

    - descending (y-dot < 0): the braking barrier of (15) against the floor,
      H = 2 beta y - y-dot^2 (beta = ``brake_frac`` xi_i), H-dot >= -gamma H, i.e.
      L = beta - gamma H / (2 |y-dot|);
    - not descending and below the floor (y < 0): L = -2 gamma y-dot - gamma^2 y (back up,
      critically damped);
    - otherwise no row (L = -inf).

    Stored as g = -a, rhs = c0 - L, clipped to at least min over the box |u| <= xi of g . u so
    that the row alone can always be met (it then asks for the strongest climb the box has, less
    ``CORRIDOR_CLIP_MARGIN``)."""
    r = uav_pos[:, None, :] - usv_pos[None, :, :]  # (n_a, n_s, 3)
    w = uav_vel[:, None, :] - usv_vel[None, :, :]
    tau = np.broadcast_to(usv_acc[None, :, :], r.shape)
    rh, wh, th = r[..., :2], w[..., :2], tau[..., :2]
    s = np.sqrt((rh * rh).sum(-1) + smooth * smooth)
    cone = h0 + slope * (s - smooth)
    on_cone = cone < h_safe
    k = np.where(on_cone, slope, 0.0)
    rw = (rh * wh).sum(-1)
    floor = np.minimum(cone, h_safe)
    fdot = k * rw / s
    y = r[..., 2] - floor
    ydot = w[..., 2] - fdot
    # y-ddot = u_z - tau_z - F-ddot = a . u + c0
    a = np.concatenate([-(k / s)[..., None] * rh, np.ones(r.shape[:2] + (1,))], axis=-1)
    c0 = -tau[..., 2] + (k / s) * (rh * th).sum(-1) - k * ((wh * wh).sum(-1) / s - rw**2 / s**3)
    beta = brake_frac * np.broadcast_to(np.asarray(xi, dtype=float)[:, None], y.shape)
    desc = ydot < 0.0
    h_brake = 2.0 * beta * y - ydot**2
    lo = np.where(desc, beta - gamma * h_brake / (2.0 * np.maximum(-ydot, 1e-9)),
                  np.where(y < 0.0, -2.0 * gamma * ydot - gamma * gamma * y, -np.inf))
    g = -a
    g_l1 = np.abs(g).sum(-1)
    xi_b = np.broadcast_to(np.asarray(xi, dtype=float)[:, None], y.shape)
    # min over the box of g . u, plus CORRIDOR_CLIP_MARGIN: a row clipped to the strongest climb
    # leaves a small face of the box feasible, not one vertex (a one-point set is numerically fragile)
    floor_rhs = -xi_b * g_l1 + CORRIDOR_CLIP_MARGIN
    rhs = np.maximum(c0 - lo, floor_rhs)
    rhs = np.minimum(rhs, xi_b * g_l1 + 1.0)  # above max over the box the row cannot bind
    return CorridorRows(g=g, rhs=rhs, y=y, ydot=ydot, c0=c0)
