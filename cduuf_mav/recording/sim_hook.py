"""Record an in-process :func:`cduuf_mav.sim.simulate` run as a real recording.

The hook is ``simulate``'s ``on_tick``: at every tick it writes what a ground station flying the
same fleet over MAVLink and Zenoh would have recorded, on the simulated clock (recording start +
``t_s``):

- into the ``.tlog``, per UAV i (PX4 conventions: system id 1 + i, component 1) a HEARTBEAT at
  1 Hz (quadrotor, PX4, offboard, armed), LOCAL_POSITION_NED (the fleet frame, NED) and
  GLOBAL_POSITION_INT (about the scenario's datum) every tick, and the ground station's
  SET_POSITION_TARGET_LOCAL_NED (system 255, component 190, MAV_FRAME_LOCAL_NED, type_mask 3135,
  acceleration NED) to each controlled UAV;
- into the MCAP, each USV's state as its ``cduuf.usv_state.v1`` Zenoh payload, and the tick's
  snapshot, result and setpoints (:meth:`Recorder.decision`).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from pymavlink.dialects.v20 import common as ml

from cduuf_mav.fleet import FleetSnapshot, TickResult
from cduuf_mav.frames import LocalTangentPlane, enu_to_ned_scalar
from cduuf_mav.mavlink_wire.px4_modes import FlightMode
from cduuf_mav.mavlink_wire.setpoint import encode_accel_setpoint
from cduuf_mav.mavlink_wire.units import cm_s_int16
from cduuf_mav.recording.recorder import Recorder
from cduuf_mav.scenario import Scenario
from cduuf_mav.usv_schema import UsvState

GCS_SYSID = 255
GCS_COMPID = 190  # MAV_COMP_ID_MISSIONPLANNER


class _Buf:
    """File-like sink that keeps the bytes of the last packed frame."""

    def __init__(self) -> None:
        self.last = b""

    def write(self, b: bytes) -> None:
        self.last = bytes(b)


class SimRecordingHook:
    """``on_tick(snapshot, result)`` for :func:`cduuf_mav.sim.simulate` that feeds a Recorder.

    ``start_unix_s`` is the wall-clock time of t_s = 0; ``heartbeat_period_s`` the HEARTBEAT period.
    """

    def __init__(self, recorder: Recorder, scenario: Scenario, start_unix_s: float, heartbeat_period_s: float = 1.0) -> None:
        self.recorder = recorder
        self.scenario = scenario
        self.start = float(start_unix_s)
        self.ltp = LocalTangentPlane(scenario.datum)
        self._hb_period = float(heartbeat_period_s)
        self._next_hb: dict[int, float] = {}
        self._uav: dict[int, ml.MAVLink] = {}
        self._gcs_seq = 0
        self._usv_seq: dict[int, int] = {}
        self.ticks = 0

    def _link(self, sysid: int) -> ml.MAVLink:
        m = self._uav.get(sysid)
        if m is None:
            m = self._uav[sysid] = ml.MAVLink(_Buf(), srcSystem=sysid, srcComponent=1)
        return m

    def __call__(self, snap: FleetSnapshot, result: TickResult) -> None:
        t = self.start + float(snap.t_s)
        rec = self.recorder
        boot_ms = int(round(snap.t_s * 1000)) & 0xFFFFFFFF
        q = np.asarray(snap.uav_position_enu_m, dtype=float)
        p = np.asarray(snap.uav_velocity_enu_mps, dtype=float)
        for k, uid in enumerate(snap.uav_ids):
            sysid = int(uid)  # 1-based id == PX4 instance i + 1
            mav = self._link(sysid)
            if t >= self._next_hb.get(sysid, -math.inf):
                self._next_hb[sysid] = t + self._hb_period
                mav.heartbeat_send(ml.MAV_TYPE_QUADROTOR, ml.MAV_AUTOPILOT_PX4,
                                   ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | ml.MAV_MODE_FLAG_SAFETY_ARMED,
                                   FlightMode.OFFBOARD.custom_mode, ml.MAV_STATE_ACTIVE)
                rec.mavlink_in(mav.file.last, sysid, t)
            e, n, u = (float(v) for v in q[k])
            ve, vn, vu = (float(v) for v in p[k])
            x, y, z = enu_to_ned_scalar(e, n, u)
            vx, vy, vz = enu_to_ned_scalar(ve, vn, vu)
            mav.local_position_ned_send(boot_ms, x, y, z, vx, vy, vz)
            rec.mavlink_in(mav.file.last, sysid, t)
            lat, lon, alt = self.ltp.to_geodetic(e, n, u)
            hdg = 65535
            mav.global_position_int_send(boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                         int(round(u * 1000)), cm_s_int16(vx), cm_s_int16(vy), cm_s_int16(vz), hdg)
            rec.mavlink_in(mav.file.last, sysid, t)
        # USV samples as their Zenoh payloads
        names = self.scenario.feature_names
        for k, sid in enumerate(snap.usv_ids):
            if not bool(snap.usv_available[k]):
                continue  # a silent USV publishes nothing
            seq = self._usv_seq.get(sid, 0)
            self._usv_seq[sid] = seq + 1
            st = UsvState(
                usv_id=int(sid), t_s=float(snap.t_s), stamp_unix_s=t,
                position_enu_m=_vec3(snap.usv_position_enu_m[k]),
                velocity_enu_mps=_vec3(snap.usv_velocity_enu_mps[k]),
                accel_enu_mps2=_vec3(snap.usv_accel_enu_mps2[k]),
                features={nm: float(snap.usv_features[k, c]) for c, nm in enumerate(names)},
                seq=seq, source="sim",
            )
            rec.usv_sample(int(sid), msgspec.json.encode(st), t)
        rec.decision(snap, result, t)
        # setpoints as the ground station would send them
        acc = np.asarray(result.accel_enu_mps2, dtype=float).reshape(snap.n_uav, 3)
        for k, uid in enumerate(snap.uav_ids):
            if not bool(snap.uav_controlled[k]):
                continue
            an, ae, ad = enu_to_ned_scalar(*(float(v) for v in acc[k]))
            frame = encode_accel_setpoint(self._gcs_seq, GCS_SYSID, GCS_COMPID, int(uid), 1, boot_ms, an, ae, ad)
            self._gcs_seq = (self._gcs_seq + 1) & 0xFF
            rec.mavlink_out(frame, int(uid), t)
        self.ticks += 1


def _vec3(row: np.ndarray) -> tuple[float, float, float]:
    return float(row[0]), float(row[1]), float(row[2])


class SimRecording:
    """A recording of one simulated run: call it as ``on_tick``, then :meth:`close`."""

    def __init__(self, recorder: Recorder, hook: SimRecordingHook, dt_s: float) -> None:
        self.recorder = recorder
        self.hook = hook
        self.dt_s = float(dt_s)

    def __call__(self, snap: FleetSnapshot, result: TickResult) -> None:
        self.hook(snap, result)

    def close(self) -> dict[str, Any]:
        """Finish the files; returns the recorder's stats."""
        return self.recorder.close(t_unix_s=self.hook.start + self.hook.ticks * self.dt_s)


def open_sim_recording(
    scenario: Scenario,
    folder: str | Path,
    config: Any,
    seed: int | None = None,
    *,
    start_unix_s: float | None = None,
) -> SimRecording:
    """Create the recording folder for a ``simulate(scenario, config, seed)`` run; pass the
    result as (or call it from) ``on_tick`` and close it after the run. Raises
    :class:`~cduuf_mav.recording.RecordingError` if the folder cannot be used."""
    start = time.time() if start_unix_s is None else float(start_unix_s)
    seed_used = scenario.uav_start.default_seed if seed is None else int(seed)
    try:
        attach = {"scenario.json": ("application/json", msgspec.json.encode(scenario))}
    except Exception:  # noqa: BLE001
        attach = {}
    rec = Recorder(folder, scenario.name, config, feature_rules=scenario.feature_rules, source="sim",
                   extra={"seed": seed_used, "datum": list(scenario.datum), "dt_s": float(config.dt_s)},
                   start_unix_s=start, clock=lambda: start, attachments=attach)
    return SimRecording(rec, SimRecordingHook(rec, scenario, start), float(config.dt_s))


def record_simulation(
    scenario: Scenario,
    folder: str | Path,
    config: Any = None,
    seed: int | None = None,
    *,
    start_unix_s: float | None = None,
    progress: bool | None = False,
) -> tuple[Any, dict[str, Any]]:
    """Run :func:`cduuf_mav.sim.simulate` with a recording into ``folder``.

    Returns ``(SimResult, recorder stats)``. ``config`` defaults as in ``simulate``."""
    from cduuf_mav.config import load_config
    from cduuf_mav.sim import simulate

    cfg = config if config is not None else load_config(overrides=scenario.controller)
    seed_used = scenario.uav_start.default_seed if seed is None else int(seed)
    recording = open_sim_recording(scenario, folder, cfg, seed_used, start_unix_s=start_unix_s)
    try:
        res = simulate(scenario, cfg, seed=seed_used, progress=progress, on_tick=recording)
    finally:
        stats = recording.close()
    return res, stats
