"""The vehicle links of a ground-station run: :func:`make_link` (one per UAV, of the chosen kind)
and :func:`explicit_fleet` (the stand-in scenario of a fleet given by counts only).

UAV i (1-based, MAVLink system id i) listens on ``host:api_port_base + i - 1`` (docs/gcs.md).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

from cduuf_mav.gcs.settings import LINKS, MAVSDK_NO_SIGNING, GcsError
from cduuf_mav.scenario import Scenario
from cduuf_mav.vehicle_link.base import LinkError, VehicleLink


def make_link(kind: str, uav_id: int, port: int, host: str, accel_limit_mps2: float,
              frame_hook: Any = None, hub: Any = None, signing_key: Any = None) -> VehicleLink:
    """A vehicle link of ``kind`` (``pymavlink`` or ``mavsdk``) for UAV ``uav_id`` listening on
    ``host:port``; pymavlink links share ``hub`` (a :class:`~cduuf_mav.vehicle_link.hub.LinkHub`).
    ``signing_key``: MAVLink 2 signing (pymavlink only; GcsError for MAVSDK)."""
    if kind == "pymavlink":
        from cduuf_mav.vehicle_link.pymavlink_link import PymavlinkLink

        return PymavlinkLink(uav_id, port, host=host, accel_limit_mps2=accel_limit_mps2, frame_hook=frame_hook, hub=hub,
                             signing_key=signing_key)
    if kind == "mavsdk":
        if signing_key is not None:
            raise GcsError(MAVSDK_NO_SIGNING)
        from cduuf_mav.vehicle_link.mavsdk_link import MavsdkLink

        return MavsdkLink(uav_id, port, host=host, accel_limit_mps2=accel_limit_mps2)
    raise GcsError(f"unknown link {kind!r}: use one of {LINKS}")


def explicit_fleet(n_uav: int, n_usv: int, features: Sequence[tuple[str, str]], duration_s: float = 600.0) -> Scenario:
    """A stand-in Scenario for a fleet given by counts only (``cduuf gcs --uavs N --usvs M``):
    UAV features must then come from the vehicles' parameters (placeholders 0 here), limits from
    CDUUF_ACC_MAX / MPC_ACC_HOR_MAX (10 m/s^2 if neither answers), USVs only from Zenoh."""
    from cduuf_mav.paths import StationaryPath
    from cduuf_mav.scenario import FeatureDecl, UavDecl, UsvDecl

    if n_uav < 1 or n_usv < 1:
        raise GcsError("--uavs and --usvs must be >= 1")
    decls = [FeatureDecl(n, r) for n, r in features]  # type: ignore[arg-type]
    zero = {n: 0.0 for n, _ in features}
    return Scenario(name=f"explicit-{n_uav}x{n_usv}", duration_s=duration_s, features=decls,
                    uavs=[UavDecl(features=dict(zero)) for _ in range(n_uav)],
                    usvs=[UsvDecl(path=StationaryPath(), features=dict(zero)) for _ in range(n_usv)])


def wait_sample(ln: VehicleLink, timeout_s: float) -> None:
    """Wait until ``ln`` has a first state sample; LinkError after ``timeout_s`` (s)."""
    deadline = time.monotonic() + timeout_s
    while ln.latest_sample() is None:
        if time.monotonic() > deadline:
            raise LinkError(f"UAV {ln.uav_id}: heard, but no LOCAL_POSITION_NED within {timeout_s:.0f} s")
        time.sleep(0.02)
