"""The linear forms of (13) and (16) against finite differences of the true dynamics."""

import numpy as np
import pytest

from cduuf_mav.constraints import cbf_rows, clf_rows, clf_value, h_value, w3_value


def _p(rng):
    a = rng.normal(size=(6, 6))
    p = a @ a.T + 6 * np.eye(6)
    return p[:3, :3], p[:3, 3:], p[3:, 3:]


@pytest.mark.parametrize("seed", range(20))
def test_clf_row_matches_finite_difference(seed):
    rng = np.random.default_rng(seed)
    p1, p2, p3 = _p(rng)
    if seed % 2:  # the literal P too
        p1, p2, p3 = 0.5 * np.eye(3), np.eye(3), 3 * np.eye(3)
    n_a, n_s = 3, 4
    q, pv = rng.normal(scale=20, size=(n_a, 3)), rng.normal(scale=3, size=(n_a, 3))
    eta, nu, tau = rng.normal(scale=20, size=(n_s, 3)), rng.normal(scale=3, size=(n_s, 3)), rng.normal(size=(n_s, 3))
    u = rng.uniform(-10, 10, size=(n_a, 3))
    rows = clf_rows(q, pv, eta, nu, tau, p1, p2, p3, "linear", 0.5, 5.0)
    h = 1e-4
    for i in range(n_a):
        for j in range(n_s):
            def v_at(s):
                e = q[i] - eta[j] + (pv[i] - nu[j]) * s + 0.5 * (u[i] - tau[j]) * s * s
                ed = pv[i] - nu[j] + (u[i] - tau[j]) * s
                return clf_value(e, ed, p1, p2, p3)
            vdot_fd = (v_at(h) - v_at(-h)) / (2 * h)
            # row: b u - delta <= rhs = -(drift) - W3, so V-dot = b u + drift = b u - rhs - W3
            vdot_row = rows.b[i, j] @ u[i] - rows.rhs[i, j] - rows.w3[i, j]
            scale = 1.0 + abs(rows.b[i, j] @ u[i]) + abs(rows.rhs[i, j]) + rows.v[i, j]
            assert vdot_row == pytest.approx(vdot_fd, abs=1e-7 * scale)
            assert rows.v[i, j] == pytest.approx(v_at(0.0))


def test_w3_forms():
    v = np.array([0.0, 1e-3, 1.0, 1e4])
    np.testing.assert_allclose(w3_value(v, "linear", 0.5, 5.0), 0.5 * v)
    b = w3_value(v, "blended", 1.0, 5.0, 0.5)
    assert b[0] == 0 and b[1] == pytest.approx(1e-3, rel=1e-3)  # rate 1.0 near V = 0
    assert b[3] / v[3] == pytest.approx(0.5, rel=1e-3)  # rate 0.5 far away
    assert np.all(np.diff(b) > 0)


@pytest.mark.parametrize("seed", range(20))
def test_cbf_row_matches_finite_difference(seed):
    rng = np.random.default_rng(100 + seed)
    n_a = 4
    q = rng.normal(scale=5, size=(n_a, 3))
    pv = rng.normal(scale=3, size=(n_a, 3))
    u = rng.uniform(-10, 10, size=(n_a, 3))
    xi = rng.uniform(5, 10, size=n_a)
    eps, dmin = 0.5, 1.0
    rows = cbf_rows(q, pv, xi, dmin, eps, clip=False)
    assert len(rows.pairs) == n_a * (n_a - 1) // 2
    h = 1e-5
    for p, (i, k) in enumerate(rows.pairs):
        def h_at(s):
            qq = q[i] - q[k] + (pv[i] - pv[k]) * s + 0.5 * (u[i] - u[k]) * s * s
            pp = pv[i] - pv[k] + (u[i] - u[k]) * s
            return h_value(qq, pp, xi[i] + xi[k], dmin)
        hdot_fd = (h_at(h) - h_at(-h)) / (2 * h)
        # row: g du <= rhs = h-dot(u=0 part) + eps h^3, so h-dot = rhs - eps h^3 - g du
        hdot_row = rows.rhs[p] - eps * rows.h[p] ** 3 - rows.g[p] @ (u[i] - u[k])
        scale = 1.0 + abs(rows.g[p] @ (u[i] - u[k])) + abs(rows.h[p]) * (xi[i] + xi[k])
        assert hdot_row == pytest.approx(hdot_fd, abs=1e-6 * scale)
        assert rows.h[p] == pytest.approx(h_at(0.0))
        # the row holds exactly when (16) holds for this u
        margin = rows.rhs[p] - rows.g[p] @ (u[i] - u[k])
        if abs(margin) > 1e-3 * scale:
            assert (margin >= 0) == (hdot_fd + eps * h_at(0.0) ** 3 >= 0)


def test_cbf_clip_keeps_the_feasible_set():
    rng = np.random.default_rng(7)
    q = rng.normal(scale=40, size=(5, 3))
    pv = rng.normal(scale=2, size=(5, 3))
    xi = np.full(5, 10.0)
    raw = cbf_rows(q, pv, xi, 1.0, 0.5, clip=False)
    clipped = cbf_rows(q, pv, xi, 1.0, 0.5, clip=True)
    assert np.max(raw.rhs) > 1e6 and np.max(clipped.rhs) < 1e4  # eps h^3 is huge far apart
    for _ in range(200):
        u = rng.uniform(-10, 10, size=(5, 3))
        du = u[raw.pairs[:, 0]] - u[raw.pairs[:, 1]]
        lhs = np.einsum("pa,pa->p", raw.g, du)
        np.testing.assert_array_equal(lhs <= raw.rhs, lhs <= clipped.rhs)


@pytest.mark.parametrize("seed", range(10))
def test_cbf_row_with_per_uav_margin_matches_finite_difference(seed):
    """uav_margin_m: pair (i, k)'s h uses D_min + margin_i + margin_k; the row is still h-dot."""
    rng = np.random.default_rng(300 + seed)
    n_a = 4
    q = rng.normal(scale=5, size=(n_a, 3))
    pv = rng.normal(scale=3, size=(n_a, 3))
    u = rng.uniform(-10, 10, size=(n_a, 3))
    xi = rng.uniform(5, 10, size=n_a)
    margin = rng.uniform(0, 3, size=n_a)
    eps, dmin = 0.5, 1.0
    rows = cbf_rows(q, pv, xi, dmin, eps, clip=False, margin=margin)
    plain = cbf_rows(q, pv, xi, dmin, eps, clip=False)
    h = 1e-5
    for p, (i, k) in enumerate(rows.pairs):
        sep = dmin + margin[i] + margin[k]

        def h_at(s):
            qq = q[i] - q[k] + (pv[i] - pv[k]) * s + 0.5 * (u[i] - u[k]) * s * s
            pp = pv[i] - pv[k] + (u[i] - u[k]) * s
            return h_value(qq, pp, xi[i] + xi[k], sep)
        assert rows.h[p] == pytest.approx(h_at(0.0))
        assert rows.h[p] == pytest.approx(plain.h[p] - 2 * (xi[i] + xi[k]) * (margin[i] + margin[k]))
        hdot_fd = (h_at(h) - h_at(-h)) / (2 * h)
        hdot_row = rows.rhs[p] - eps * rows.h[p] ** 3 - rows.g[p] @ (u[i] - u[k])
        scale = 1.0 + abs(rows.g[p] @ (u[i] - u[k])) + abs(rows.h[p]) * (xi[i] + xi[k])
        assert hdot_row == pytest.approx(hdot_fd, abs=1e-6 * scale)
    np.testing.assert_array_equal(cbf_rows(q, pv, xi, dmin, eps, margin=np.zeros(n_a)).rhs, plain.rhs)
