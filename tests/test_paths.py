"""Every USV path's reported velocity and acceleration are the time derivatives of its position
(central finite differences): the paper's circles and sinusoids as the packaged scenarios use
them and over random parameters, waypoints inside their segments and while holding, and a
stationary USV.

Tolerance: with step h = 1e-3 s the central differences of these paths (|x| <= ~100 m,
omega <= 1 rad/s) are exact to ~1e-7 (truncation r omega^3 h^2 / 6, rounding 1e-16 |x| / h^2);
the checks allow 1e-5 m/s and m/s^2, far below any real error (a wrong sign or a missing factor
of omega is of the order of the velocity itself).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cduuf_mav.paths import CirclePath, SinusoidPath, StationaryPath, UsvPath, WaypointPath
from cduuf_mav.scenario import load_scenario, packaged_scenarios

H_S = 1e-3
TOL = 1e-5


def check_derivatives(path: UsvPath, t_s: float) -> None:
    """Velocity = d position / dt and acceleration = d velocity / dt = d^2 position / dt^2 at
    ``t_s`` (central differences), and every output is a finite ENU 3-vector."""
    pos, vel, acc = path.state(t_s)
    for v in (pos, vel, acc):
        assert v.shape == (3,) and np.all(np.isfinite(v))
    (p_lo, v_lo, _), (p_hi, v_hi, _) = path.state(t_s - H_S), path.state(t_s + H_S)
    np.testing.assert_allclose(vel, (p_hi - p_lo) / (2 * H_S), atol=TOL, err_msg=f"velocity at t = {t_s}")
    np.testing.assert_allclose(acc, (v_hi - v_lo) / (2 * H_S), atol=TOL, err_msg=f"acceleration at t = {t_s}")
    np.testing.assert_allclose(acc, (p_hi - 2 * pos + p_lo) / H_S**2, atol=100 * TOL,
                               err_msg=f"acceleration (second difference) at t = {t_s}")


@pytest.mark.parametrize("name", packaged_scenarios())
def test_every_packaged_path_is_consistent(name):
    sc = load_scenario(name)
    kinds = {type(u.path) for u in sc.usvs}
    assert kinds & {CirclePath, SinusoidPath}  # the paper's paths are what these scenarios fly
    for u in sc.usvs:
        for t in np.linspace(0.0, sc.duration_s, 41):
            check_derivatives(u.path, float(t))


def test_the_paper_paths_move(paper_sinusoid):
    """The check above is not vacuous: the paper's paths have non-zero velocity and acceleration
    on both axes, and the stacked scenario states are the per-path states."""
    sc = paper_sinusoid
    pos, vel, acc = sc.usv_states(3.0)
    assert pos.shape == vel.shape == acc.shape == (len(sc.usvs), 3)
    for j, u in enumerate(sc.usvs):
        p, v, a = u.path.state(3.0)
        np.testing.assert_array_equal(pos[j], p)
        np.testing.assert_array_equal(vel[j], v)
        np.testing.assert_array_equal(acc[j], a)
    assert np.all(np.abs(vel[:, 0]) > 0.5) and np.any(np.abs(acc[:, 1]) > 0.1)
    circles = load_scenario("paper-circles").usv_states(3.0)
    assert np.all(np.linalg.norm(circles[1][:, :2], axis=1) > 0) and np.all(np.linalg.norm(circles[2][:, :2], axis=1) > 0)


@settings(max_examples=60, deadline=None)
@given(
    radius=st.floats(0.5, 50.0), omega=st.floats(-1.0, 1.0), phase=st.floats(-np.pi, np.pi),
    cx=st.floats(-50.0, 50.0), cy=st.floats(-50.0, 50.0), t=st.floats(0.0, 60.0),
)
def test_circle_derivatives(radius, omega, phase, cx, cy, t):
    path = CirclePath(radius_m=radius, omega_radps=omega, phase_rad=phase, center_m=(cx, cy))
    check_derivatives(path, t)
    pos, vel, acc = path.state(t)
    assert np.linalg.norm(pos[:2] - (cx, cy)) == pytest.approx(radius)  # on the circle
    assert np.linalg.norm(acc[:2]) == pytest.approx(radius * omega**2, abs=1e-12)  # centripetal


@settings(max_examples=60, deadline=None)
@given(
    offset=st.floats(-50.0, 50.0), amp=st.floats(0.0, 20.0), omega=st.floats(-1.0, 1.0),
    speed=st.floats(-3.0, 3.0), x0=st.floats(-50.0, 50.0), phase=st.floats(-np.pi, np.pi), t=st.floats(0.0, 60.0),
)
def test_sinusoid_derivatives(offset, amp, omega, speed, x0, phase, t):
    path = SinusoidPath(offset_m=offset, amplitude_m=amp, omega_radps=omega, speed_mps=speed, x0_m=x0, phase_rad=phase)
    check_derivatives(path, t)
    assert path.state(t)[1][0] == speed  # constant speed along x


def test_waypoints_inside_segments_and_holding():
    path = WaypointPath(points=[(1.0, 0.0, 0.0), (3.0, 4.0, 2.0), (4.0, 4.0, -1.0)], z_m=0.5)
    for t in (0.0, 0.5, 1.2, 2.0, 2.9, 3.1, 3.5, 3.9, 4.1, 10.0):  # away from the corners (t = 1, 3, 4)
        check_derivatives(path, t)
    np.testing.assert_allclose(path.state(2.0)[1], [2.0, 1.0, 0.0])
    np.testing.assert_allclose(path.state(3.5)[1], [0.0, -3.0, 0.0])
    np.testing.assert_allclose(path.state(0.0)[0], [0.0, 0.0, 0.5])  # before the first point: there
    np.testing.assert_allclose(path.state(10.0)[0], [4.0, -1.0, 0.5])  # after the last one: held
    check_derivatives(WaypointPath(points=[(0.0, 3.0, 4.0)]), 2.0)


def test_stationary():
    path = StationaryPath(position_m=(3.0, -2.0), z_m=0.1)
    check_derivatives(path, 5.0)
    np.testing.assert_array_equal(path.state(5.0)[0], [3.0, -2.0, 0.1])
