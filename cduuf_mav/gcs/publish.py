"""Publishing the ground station's assignment and per-tick diagnostics on Zenoh
(``cduuf/<fleet>/gcs/assignment`` and ``cduuf/<fleet>/gcs/diagnostics``, schemas in
:mod:`cduuf_mav.usv_schema`). Publishing never raises into the control loop. Both are per-tick
state, newest wins: published best effort, drop, express (``STATE_QOS``), so on the TCP + UDP
session of ``cduuf up`` they go over UDP and a TCP retransmission never holds the loop's ``put``."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import TYPE_CHECKING

from cduuf_mav.fleet import TickResult
from cduuf_mav.usv_schema import (
    ENCODING,
    GcsAssignment,
    GcsDiagnostics,
    encode_unchecked,
    gcs_assignment_key,
    gcs_diagnostics_key,
)

if TYPE_CHECKING:
    import zenoh

    from cduuf_mav.fleet_view import FleetViewSnapshot

log = logging.getLogger(__name__)


def _finite(x: float) -> float:
    return x if x == x and abs(x) < 1e6 else 0.0


class GcsPublisher:
    """Two Zenoh publishers on an open session (kept referenced: dropping them undeclares them)."""

    def __init__(self, session: zenoh.Session, fleet: str) -> None:
        import zenoh

        from cduuf_mav.zenoh_config import STATE_QOS

        enc = zenoh.Encoding(ENCODING)
        self._assign = session.declare_publisher(gcs_assignment_key(fleet), encoding=enc, **STATE_QOS.kwargs())
        self._diag = session.declare_publisher(gcs_diagnostics_key(fleet), encoding=enc, **STATE_QOS.kwargs())
        self.failures = 0

    def publish(
        self,
        tick: int,
        t_s: float,
        stamp_unix_s: float,
        uav_ids: Sequence[int],
        result: TickResult,
        fallback_counts: dict[str, int],
        stale_usvs: Sequence[int],
        lost_uavs: Sequence[int],
        rejected: dict[str, int],
        wall_time_s: float,
        fleet: FleetViewSnapshot | None = None,
    ) -> None:
        """``fleet``: the tick's fleet view, for the USVs' stale flags and error bounds."""
        d = result.diagnostics
        try:
            overdue: list[int] = []
            errors: dict[str, float] = {}
            bound = None
            conflict = [] if fleet is None else [int(j) for j in fleet.conflict_ids]
            if fleet is not None and fleet.error_m is not None:
                overdue = [int(j) for j, st, heard in zip(fleet.usv_ids, fleet.stale, fleet.status) if st and heard != "unheard"]
                errors = {str(j): round(min(float(e), 1.0e9), 4) for j, e in zip(fleet.usv_ids, fleet.error_m)
                          if e == e and e < float("inf")}
                bound = float(fleet.error_bound_m) if abs(fleet.error_bound_m) < 1.0e9 else None
            a = GcsAssignment(
                t_s=t_s, stamp_unix_s=stamp_unix_s, tick=tick,
                assignment={int(u): (None if j is None else int(j)) for u, j in zip(uav_ids, result.assignment)},
                status=str(d.status), backend=str(d.backend), solve_time_s=max(0.0, _finite(d.solver_time_s)),
            )
            g = GcsDiagnostics(
                t_s=t_s, stamp_unix_s=stamp_unix_s, tick=tick, status=str(d.status), backend=str(d.backend),
                wall_time_s=max(0.0, _finite(wall_time_s)), solver_time_s=max(0.0, _finite(d.solver_time_s)),
                fallback=bool(d.fallback), fallback_total=int(sum(fallback_counts.values())),
                fallback_counts=dict(fallback_counts),
                objective=None if d.objective is None or not abs(d.objective) < 1e300 else float(d.objective),
                stale_usvs=[int(j) for j in stale_usvs], lost_uavs=[int(i) for i in lost_uavs],
                rejected_samples=dict(rejected), message=str(d.message)[:1024],
                overdue_usvs=overdue, usv_error_m=errors, usv_error_bound_m=bound, conflict_usvs=conflict,
            )
            self._assign.put(encode_unchecked(a))
            self._diag.put(encode_unchecked(g))
        except Exception as exc:  # noqa: BLE001 - diagnostics must never stop the loop
            self.failures += 1
            if self.failures <= 3:
                log.warning("GCS publish failed: %s: %s", type(exc).__name__, exc)

    def close(self) -> None:
        for p in (self._assign, self._diag):
            try:
                p.undeclare()
            except Exception:  # noqa: BLE001
                pass
