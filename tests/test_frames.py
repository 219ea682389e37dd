"""cduuf_mav.frames: ENU <-> NED swaps and geodetic <-> ENU about a datum (pymap3d)."""

import numpy as np
import pytest

from cduuf_mav.frames import (
    LocalTangentPlane,
    enu_to_geodetic,
    enu_to_ned,
    enu_to_ned_scalar,
    geodetic_to_enu,
    ned_to_enu,
    ned_to_enu_scalar,
)

DATUM = (30.5, 114.4, 12.0)


def test_enu_ned_swap_known_values():
    assert enu_to_ned([1.0, 2.0, 3.0]).tolist() == [2.0, 1.0, -3.0]
    assert ned_to_enu([2.0, 1.0, -3.0]).tolist() == [1.0, 2.0, 3.0]
    assert enu_to_ned_scalar(1.0, 2.0, 3.0) == (2.0, 1.0, -3.0)
    assert ned_to_enu_scalar(2.0, 1.0, -3.0) == (1.0, 2.0, 3.0)


def test_enu_ned_round_trip_batch():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(50, 3))
    out = enu_to_ned(v)
    assert out.shape == (50, 3)
    np.testing.assert_array_equal(ned_to_enu(out), v)
    np.testing.assert_array_equal(out[:, 2], -v[:, 2])  # up is minus down


def test_bad_shape_rejected():
    with pytest.raises(ValueError):
        enu_to_ned([1.0, 2.0])


def test_geodetic_round_trip_and_direction():
    lat, lon, alt = enu_to_geodetic([100.0, 200.0, 30.0], DATUM)
    assert lat > DATUM[0] and lon > DATUM[1]  # north and east of the datum
    assert alt == pytest.approx(DATUM[2] + 30.0, abs=0.01)
    np.testing.assert_allclose(geodetic_to_enu(lat, lon, alt, DATUM), [100.0, 200.0, 30.0], atol=1e-6)
    # 1 deg of latitude is about 110.9 km at 30.5 deg N
    e = geodetic_to_enu(DATUM[0] + 0.01, DATUM[1], DATUM[2], DATUM)
    assert e[1] == pytest.approx(1108.6, rel=2e-3)


def test_tangent_plane_close_to_exact_within_1km():
    ltp = LocalTangentPlane(DATUM)
    assert ltp.to_geodetic(0.0, 0.0, 0.0) == pytest.approx(enu_to_geodetic([0, 0, 0], DATUM))
    for e, n in [(1000.0, 0.0), (0.0, -1000.0), (700.0, 700.0)]:
        lat, lon, _ = ltp.to_geodetic(e, n, 5.0)
        back = geodetic_to_enu(lat, lon, DATUM[2] + 5.0, DATUM)
        assert abs(back[0] - e) < 0.1 and abs(back[1] - n) < 0.1
