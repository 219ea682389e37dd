"""The ground station's plausibility wiring: the fleet view's limits from its settings, and the
run's report of inputs refused as implausible (summary.json ``gcs.plausibility``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from cduuf_mav.plausibility import PlausibilityLimits
from cduuf_mav.vehicle_link.base import VehicleLink

USV_REASONS = ("future", "clock", "jump")
"""The fleet view's reject reasons that cduuf_mav.plausibility adds."""


def usv_plausibility(accel_max_mps2: float, speed_max_mps: float, clock_skew_s: float) -> PlausibilityLimits:
    """The fleet view's limits: ``--usv-accel-max`` (m/s^2), ``--usv-speed-max`` (m/s) and
    ``--clock-skew`` (s), the other margins at their defaults (cduuf_mav.plausibility)."""
    return PlausibilityLimits(accel_max_mps2=accel_max_mps2, speed_max_mps=speed_max_mps, clock_skew_s=clock_skew_s)


def plausibility_report(fleet_view: Any, links: Sequence[VehicleLink]) -> dict[str, Any]:
    """``usv``: the fleet view's ``future`` / ``clock`` / ``jump`` rejects; ``usv_conflicts``:
    {usv id: times its samples conflicted}; ``uav``: {uav id: {future, jump}} of each link;
    ``total``: all of them. Never raises (a view or link that cannot say gives nothing)."""
    usv: dict[str, int] = {}
    conflicts: dict[str, int] = {}
    try:
        if fleet_view is not None:
            c = fleet_view.counters()
            usv = {r: int(c.get(f"rejected_{r}", 0)) for r in USV_REASONS}
            conflicts = {str(k): int(v) for k, v in fleet_view.conflict_episodes().items()}
    except Exception:  # noqa: BLE001 - a report never fails the run
        pass
    uav: dict[str, dict[str, int]] = {}
    for ln in links:
        try:
            uav[str(ln.uav_id)] = ln.implausible_counters()
        except Exception:  # noqa: BLE001
            continue
    total = sum(usv.values()) + sum(v for d in uav.values() for v in d.values())
    return {"usv": usv, "usv_conflicts": conflicts, "uav": uav, "total": total}
