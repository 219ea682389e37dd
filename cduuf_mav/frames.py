"""Frame conversions at the MAVLink boundary, and geodetic <-> ENU about a fleet datum.

Everything inside the project is ENU (x east, y north, z up, metres about the datum). MAVLink's
LOCAL_NED is (x north, y east, z down). ``enu_to_ned`` and ``ned_to_enu`` swap x/y and negate z;
they are their own inverse and take (3,) or (n, 3) arrays (or any sequence of 3 numbers).
Geodetic conversions go through pymap3d (WGS84 ellipsoid); the datum is (lat_deg, lon_deg, alt_m).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pymap3d

Datum = tuple[float, float, float]
"""(latitude deg, longitude deg, altitude m above the WGS84 ellipsoid) of the ENU origin."""


def _swap(v: np.ndarray | Sequence[float]) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape[-1] != 3:
        raise ValueError(f"expected a (3,) or (n, 3) array, got shape {a.shape}")
    out = np.empty_like(a)
    out[..., 0] = a[..., 1]
    out[..., 1] = a[..., 0]
    out[..., 2] = -a[..., 2]
    return out


def enu_to_ned(v: np.ndarray | Sequence[float]) -> np.ndarray:
    """ENU (east, north, up) -> NED (north, east, down); (3,) or (n, 3)."""
    return _swap(v)


def ned_to_enu(v: np.ndarray | Sequence[float]) -> np.ndarray:
    """NED (north, east, down) -> ENU (east, north, up); (3,) or (n, 3)."""
    return _swap(v)


def enu_to_ned_scalar(x: float, y: float, z: float) -> tuple[float, float, float]:
    """Scalar ENU -> NED for hot paths (no array allocation)."""
    return y, x, -z


def ned_to_enu_scalar(n: float, e: float, d: float) -> tuple[float, float, float]:
    """Scalar NED -> ENU for hot paths (no array allocation)."""
    return e, n, -d


def enu_to_geodetic(enu_m: np.ndarray | Sequence[float], datum: Datum) -> tuple[float, float, float]:
    """ENU position (m) about ``datum`` -> (lat deg, lon deg, alt m), through pymap3d."""
    e, n, u = (float(c) for c in np.asarray(enu_m, dtype=float).reshape(3))
    lat, lon, alt = pymap3d.enu2geodetic(e, n, u, datum[0], datum[1], datum[2])
    return float(lat), float(lon), float(alt)


def geodetic_to_enu(lat_deg: float, lon_deg: float, alt_m: float, datum: Datum) -> np.ndarray:
    """(lat deg, lon deg, alt m) -> ENU position (m) about ``datum``, shape (3,), through pymap3d."""
    e, n, u = pymap3d.geodetic2enu(lat_deg, lon_deg, alt_m, datum[0], datum[1], datum[2])
    return np.array([float(e), float(n), float(u)])


class LocalTangentPlane:
    """A cached linearisation of geodetic <-> ENU about a datum for hot paths (telemetry at 50 Hz
    for dozens of vehicles). Exact at the datum; it is pymap3d's answer at the datum plus its
    Jacobian, so within 1 km of the datum the error is below about 0.1 m horizontally (tested).
    Use ``enu_to_geodetic`` where exactness far from the datum matters."""

    def __init__(self, datum: Datum) -> None:
        self.datum = (float(datum[0]), float(datum[1]), float(datum[2]))
        h = 1.0
        lat0, lon0, alt0 = enu_to_geodetic((0.0, 0.0, 0.0), self.datum)
        late, lone, _ = enu_to_geodetic((h, 0.0, 0.0), self.datum)
        latn, lonn, _ = enu_to_geodetic((0.0, h, 0.0), self.datum)
        self._lat0, self._lon0, self._alt0 = lat0, lon0, alt0
        self._dlat_de, self._dlon_de = (late - lat0) / h, (lone - lon0) / h
        self._dlat_dn, self._dlon_dn = (latn - lat0) / h, (lonn - lon0) / h

    def to_geodetic(self, e: float, n: float, u: float) -> tuple[float, float, float]:
        """ENU (m) -> (lat deg, lon deg, alt m), linearised about the datum."""
        return (
            self._lat0 + self._dlat_de * e + self._dlat_dn * n,
            self._lon0 + self._dlon_de * e + self._dlon_dn * n,
            self._alt0 + u,
        )
