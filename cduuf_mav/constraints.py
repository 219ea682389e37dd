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
) -> ClfRows:
    """(17b) in linear form for every UAV-USV pair (arrays (n_a, 3) and (n_s, 3), ENU)."""
    e = (uav_pos[:, None, :] - usv_pos[None, :, :]).reshape(-1, 3)  # (n_a n_s, 3) rows (i, j)
    edot = (uav_vel[:, None, :] - usv_vel[None, :, :]).reshape(-1, 3)
    e_p1, e_p2 = e @ p1, e @ p2
    b = e_p2 + edot @ p3.T  # rows of b^T = e^T P2 + e-dot^T P3^T
    acc = np.broadcast_to(usv_acc[None, :, :], (uav_pos.shape[0], usv_pos.shape[0], 3)).reshape(-1, 3)
    # e^T P1 e-dot + e-dot^T P2^T e-dot - b^T tau, and V = 1/2 (e^T P1 e + 2 e^T P2 e-dot + e-dot^T P3 e-dot)
    drift = (e_p1 * edot).sum(axis=1) + ((edot @ p2) * edot).sum(axis=1) - (b * acc).sum(axis=1)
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
