"""Controller inputs rebuilt from a third-party ``.tlog`` through a mapping file.

The mapping (TOML, see ``docs/recording.md``) says which MAVLink system is which fleet member::

    datum = [47.397742, 8.545594, 488.0]   # lat deg, lon deg, alt m (AMSL) of the ENU origin
    tick_hz = 10.0                          # rebuild a snapshot this often (default: 1 / dt_s)
    stale_s = 1.0                           # older samples: USV unavailable / UAV not controlled
    position_source = "auto"                # auto | global | local
    features = [{ name = "size_m", rule = "ge" }, { name = "energy_wh", rule = "ge" }]

    [[uav]]
    sysid = 1
    features = { size_m = 0.3, energy_wh = 70 }
    accel_limit_mps2 = 10.0                 # optional, default 10
    local_origin_enu_m = [0, 0, 0]          # optional: LOCAL_POSITION_NED origin in the fleet frame

    [[usv]]
    sysid = 101
    features = { size_m = 1.0, energy_wh = 200 }

Ids are 1-based in file order unless ``id`` is given. Positions come from GLOBAL_POSITION_INT
converted about ``datum`` (``global``; ``auto`` when a datum is given and the system sends it) or
from LOCAL_POSITION_NED plus ``local_origin_enu_m`` (``local``; ``auto`` otherwise); velocities
from LOCAL_POSITION_NED when fresh (m/s floats), else GLOBAL_POSITION_INT (cm/s). NED -> ENU
through :mod:`cduuf_mav.frames`. USV acceleration is taken as 0 (MAVLink does not carry it).
Recorded commands: SET_POSITION_TARGET_LOCAL_NED to a mapped UAV with acceleration fields in use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import msgspec
import numpy as np

from cduuf_mav import tomlfile
from cduuf_mav.fleet import PAPER_FEATURES, FeatureRule, FleetSnapshot
from cduuf_mav.frames import geodetic_to_enu, ned_to_enu_scalar
from cduuf_mav.mavlink_wire.setpoint import ACCEL_IGNORE_BITS
from cduuf_mav.recording.tlog import TlogFrame, TlogReadResult, decode_frame, read_tlog
from cduuf_mav.replay.engine import ReplayInput

MSG_HEARTBEAT = 0
MSG_LOCAL_POSITION_NED = 32
MSG_GLOBAL_POSITION_INT = 33
MSG_SET_POSITION_TARGET_LOCAL_NED = 84


class MappingError(ValueError):
    """A mapping file that cannot be used; the message names the file and the field."""


class _S(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    pass


class FeatureDecl(_S, frozen=True):
    name: str
    rule: Literal["ge", "le"] = "ge"


class MemberDecl(_S, frozen=True):
    sysid: int
    features: dict[str, float]
    id: int | None = None
    accel_limit_mps2: float = 10.0
    local_origin_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str = ""


class Mapping(_S, frozen=True):
    uav: list[MemberDecl] = []
    usv: list[MemberDecl] = []
    datum: tuple[float, float, float] | None = None
    tick_hz: float | None = None
    stale_s: float = 1.0
    position_source: Literal["auto", "global", "local"] = "auto"
    features: list[FeatureDecl] = msgspec.field(default_factory=lambda: [FeatureDecl("size_m"), FeatureDecl("energy_wh")])

    @property
    def feature_rules(self) -> tuple[FeatureRule, ...]:
        return tuple(FeatureRule(f.name, f.rule) for f in self.features) or PAPER_FEATURES


def load_mapping(path: str | Path) -> Mapping:
    """Read and check a mapping file."""
    p = Path(path)
    m = tomlfile.load(p, Mapping, MappingError, "mapping file")
    names = [f.name for f in m.features]
    if not m.uav:
        raise MappingError(f"{p}: needs at least one [[uav]]")
    sysids = [d.sysid for d in (*m.uav, *m.usv)]
    dup = {s for s in sysids if sysids.count(s) > 1}
    if dup:
        raise MappingError(f"{p}: sysid {sorted(dup)} mapped more than once")
    for kind, decls in (("uav", m.uav), ("usv", m.usv)):
        ids = [d.id if d.id is not None else k for k, d in enumerate(decls, start=1)]
        if len(set(ids)) != len(ids):
            raise MappingError(f"{p}: [[{kind}]] ids are not unique: {ids}")
        for k, d in enumerate(decls, start=1):
            if not 1 <= d.sysid <= 255:
                raise MappingError(f"{p}: {kind}[{k}].sysid = {d.sysid} is not a MAVLink system id 1..255")
            missing, extra = set(names) - set(d.features), set(d.features) - set(names)
            if missing or extra:
                raise MappingError(f"{p}: {kind}[{k}].features: missing {sorted(missing)} unknown {sorted(extra)}")
            if kind == "uav" and not (math.isfinite(d.accel_limit_mps2) and d.accel_limit_mps2 > 0):
                raise MappingError(f"{p}: uav[{k}].accel_limit_mps2 must be > 0")
    if m.tick_hz is not None and not (m.tick_hz > 0 and math.isfinite(m.tick_hz)):
        raise MappingError(f"{p}: tick_hz must be > 0")
    if not m.stale_s > 0:
        raise MappingError(f"{p}: stale_s must be > 0")
    if m.position_source == "global" and m.datum is None:
        raise MappingError(f"{p}: position_source = 'global' needs a datum = [lat, lon, alt]")
    return m


@dataclass
class _Member:
    kind: str
    id: int
    decl: MemberDecl
    pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    t_pos: float = -math.inf
    t_lpn: float = -math.inf
    lpn_vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    lpn_pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    t_gpi: float = -math.inf
    gpi_pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gpi_vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    frames: int = 0
    setpoint: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    t_setpoint: float = -math.inf

    @property
    def seen(self) -> bool:
        return self.t_lpn > -math.inf or self.t_gpi > -math.inf


@dataclass
class TlogInputs:
    """Replay inputs rebuilt from a ``.tlog``, and what the reconstruction found."""

    inputs: list[ReplayInput]
    feature_rules: tuple[FeatureRule, ...]
    uav_ids: tuple[int, ...]
    usv_ids: tuple[int, ...]
    issues: list[str]
    tlog: TlogReadResult
    tick_hz: float


def inputs_from_tlog(tlog_path: str | Path, mapping: Mapping, *, tick_hz: float | None = None,
                     read: TlogReadResult | None = None) -> TlogInputs:
    """Rebuild one snapshot per tick (``tick_hz``; mapping's, else 10 Hz) from a ``.tlog``.

    Ticks run from the first time every present UAV has been seen to the last frame, on the
    reader's monotone time base (clock jumps repaired). A mapped member never seen is left out
    (reported); a member silent longer than ``stale_s`` is unavailable / not controlled for
    those ticks. The tlog reader's findings (gaps, duplicates, truncation, ...) are in ``issues``.
    """
    tl = read if read is not None else read_tlog(tlog_path)
    issues: list[str] = []
    counts = tl.counts()
    if counts:
        issues.append(tl.summary())
    hz = float(tick_hz or mapping.tick_hz or 10.0)
    by_sys: dict[int, _Member] = {}
    for kind, decls in (("uav", mapping.uav), ("usv", mapping.usv)):
        for k, d in enumerate(decls, start=1):
            by_sys[d.sysid] = _Member(kind, d.id if d.id is not None else k, d)
    datum = mapping.datum
    src = mapping.position_source
    stale = float(mapping.stale_s)
    wanted = (MSG_LOCAL_POSITION_NED, MSG_GLOBAL_POSITION_INT, MSG_SET_POSITION_TARGET_LOCAL_NED)
    # first pass: which members appear at all
    present = {f.header.sysid for f in tl.frames if f.header.msgid in (MSG_LOCAL_POSITION_NED, MSG_GLOBAL_POSITION_INT)}
    gpi_senders = {f.header.sysid for f in tl.frames if f.header.msgid == MSG_GLOBAL_POSITION_INT}
    for sysid, m in sorted(by_sys.items()):
        if sysid not in present:
            issues.append(f"missing: {m.kind} id {m.id} (sysid {sysid}) sent no LOCAL_POSITION_NED / GLOBAL_POSITION_INT; left out")
    unmapped = sorted({f.header.sysid for f in tl.frames} - set(by_sys) - {255, 245, 250})
    if unmapped:
        issues.append(f"unmapped system ids in the log (ignored): {unmapped}")
    uavs = sorted((m for m in by_sys.values() if m.kind == "uav" and m.decl.sysid in present), key=lambda m: m.id)
    usvs = sorted((m for m in by_sys.values() if m.kind == "usv" and m.decl.sysid in present), key=lambda m: m.id)
    rules = mapping.feature_rules
    names = [r.name for r in rules]
    if not uavs:
        return TlogInputs([], rules, (), (), issues + ["no mapped UAV sent a position: nothing to replay"], tl, hz)
    use_global = {m.decl.sysid: (src == "global" or (src == "auto" and datum is not None and m.decl.sysid in gpi_senders))
                  for m in (*uavs, *usvs)}
    uav_by_sys = {m.decl.sysid: m for m in uavs}
    frames = [f for f in tl.frames if f.header.msgid in wanted]
    inputs: list[ReplayInput] = []
    dt = 1.0 / hz
    uav_feat = np.array([[m.decl.features[n] for n in names] for m in uavs], dtype=float).reshape(len(uavs), len(names))
    usv_feat = np.array([[m.decl.features[n] for n in names] for m in usvs], dtype=float).reshape(len(usvs), len(names))
    xi = np.array([m.decl.accel_limit_mps2 for m in uavs], dtype=float)
    undecodable = 0

    def apply(f: TlogFrame) -> None:
        nonlocal undecodable
        h = f.header
        if h.msgid == MSG_SET_POSITION_TARGET_LOCAL_NED:
            msg = decode_frame(f.data)
            if msg is None:
                undecodable += 1
                return
            tgt = uav_by_sys.get(int(msg.target_system))
            if tgt is not None and not (int(msg.type_mask) & ACCEL_IGNORE_BITS) and int(msg.coordinate_frame) == 1:
                tgt.setpoint = np.array(ned_to_enu_scalar(msg.afx, msg.afy, msg.afz), dtype=float)
                tgt.t_setpoint = f.t_s
            return
        m = used.get(h.sysid)
        if m is None:
            return
        msg = decode_frame(f.data)
        if msg is None:
            undecodable += 1
            return
        m.frames += 1
        if h.msgid == MSG_LOCAL_POSITION_NED:
            m.lpn_pos = np.array(ned_to_enu_scalar(msg.x, msg.y, msg.z), dtype=float) + np.asarray(m.decl.local_origin_enu_m)
            m.lpn_vel = np.array(ned_to_enu_scalar(msg.vx, msg.vy, msg.vz), dtype=float)
            m.t_lpn = f.t_s
        else:
            if datum is not None:
                m.gpi_pos = geodetic_to_enu(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, datum)
            m.gpi_vel = np.array(ned_to_enu_scalar(msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01), dtype=float)
            m.t_gpi = f.t_s

    used = {m.decl.sysid: m for m in (*uavs, *usvs)}
    n = len(frames)
    i = 0
    frames_since = 0
    # phase 1: until every present UAV has been seen
    while i < n and not all(m.seen for m in uavs):
        apply(frames[i])
        i += 1
        frames_since += 1
    if not all(m.seen for m in uavs):
        return TlogInputs([], rules, (), (), issues + ["the UAVs were never all seen: nothing to replay"], tl, hz)
    t_start = frames[i - 1].t_s
    t_last = tl.frames[-1].t_s
    k = 0
    while True:
        t = t_start + k * dt
        if t > t_last + 1e-9:
            break
        while i < n and frames[i].t_s <= t + 0.5e-6:  # timestamps are whole microseconds
            apply(frames[i])
            i += 1
            frames_since += 1
        snap = _snapshot(t, t_start, uavs, usvs, use_global, stale, uav_feat, usv_feat, xi)
        rec_acc = np.array([m.setpoint if t - m.t_setpoint <= stale else np.full(3, np.nan) for m in uavs], dtype=float)
        inputs.append(ReplayInput(snapshot=snap, recorded_accel_enu_mps2=rec_acc, n_frames=frames_since))
        frames_since = 0
        k += 1
    if undecodable:
        issues.append(f"{undecodable} frames of a used message could not be decoded (skipped)")
    for k, m in enumerate(uavs):
        bad = [inp.snapshot.t_s for inp in inputs if not inp.snapshot.uav_controlled[k]]
        if bad:
            issues.append(f"stale: uav id {m.id} (sysid {m.decl.sysid}) older than {stale:g} s in {len(bad)} ticks "
                          f"(t = {bad[0]:.2f} .. {bad[-1]:.2f} s): kept as an obstacle, not commanded")
    for k, m in enumerate(usvs):
        bad = [inp.snapshot.t_s for inp in inputs if not inp.snapshot.usv_available[k]]
        if bad:
            issues.append(f"stale: usv id {m.id} (sysid {m.decl.sysid}) older than {stale:g} s in {len(bad)} ticks "
                          f"(t = {bad[0]:.2f} .. {bad[-1]:.2f} s): not available")
    for m in (*uavs, *usvs):
        if m.kind == "uav" and not use_global[m.decl.sysid] and m.t_lpn == -math.inf:
            issues.append(f"uav id {m.id} (sysid {m.decl.sysid}) has no LOCAL_POSITION_NED and no datum for GLOBAL_POSITION_INT")
    return TlogInputs(inputs, rules, tuple(m.id for m in uavs), tuple(m.id for m in usvs), issues, tl, hz)


def _state(m: _Member, t: float, use_global: bool, stale: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Position ENU m, velocity ENU m/s and the sample time used."""
    if use_global and m.t_gpi > -math.inf:
        pos, t_pos = m.gpi_pos, m.t_gpi
    else:
        pos, t_pos = m.lpn_pos, m.t_lpn
    vel = m.lpn_vel if t - m.t_lpn <= stale else m.gpi_vel
    return pos, vel, t_pos


def _snapshot(t: float, t0: float, uavs: list[_Member], usvs: list[_Member], use_global: dict[int, bool], stale: float,
              uav_feat: np.ndarray, usv_feat: np.ndarray, xi: np.ndarray) -> FleetSnapshot:
    qa, pa, ok_a = [], [], []
    for m in uavs:
        pos, vel, tp = _state(m, t, use_global[m.decl.sysid], stale)
        qa.append(pos)
        pa.append(vel)
        ok_a.append(t - tp <= stale)
    qs, ps, ok_s = [], [], []
    for m in usvs:
        pos, vel, tp = _state(m, t, use_global[m.decl.sysid], stale)
        qs.append(pos)
        ps.append(vel)
        ok_s.append(m.seen and t - tp <= stale)
    n_s = len(usvs)
    return FleetSnapshot(
        t_s=float(t - t0),
        uav_ids=tuple(m.id for m in uavs),
        uav_position_enu_m=np.array(qa, dtype=float).reshape(len(uavs), 3),
        uav_velocity_enu_mps=np.array(pa, dtype=float).reshape(len(uavs), 3),
        uav_features=uav_feat,
        uav_accel_limit_mps2=xi,
        usv_ids=tuple(m.id for m in usvs),
        usv_position_enu_m=np.array(qs, dtype=float).reshape(n_s, 3),
        usv_velocity_enu_mps=np.array(ps, dtype=float).reshape(n_s, 3),
        usv_accel_enu_mps2=np.zeros((n_s, 3)),
        usv_features=usv_feat,
        usv_available=np.array(ok_s, dtype=bool),
        uav_controlled=np.array(ok_a, dtype=bool),
    )


_UAV_TYPES = {1, 2, 3, 4, 7, 8, 13, 14, 15, 19, 20, 21, 22, 23, 24, 25, 29, 35}  # fixed wing, multirotors, VTOLs, ...
_USV_TYPES = {10, 11, 12}  # ground rover, surface boat, submarine
_GCS_TYPES = {6, 18, 26, 27, 30, 31, 32, 33, 34, 36}  # GCS, onboard controller, gimbal, ADSB, ... (not vehicles)


def mapping_template(tl: TlogReadResult) -> str:
    """A mapping-file template for the systems of a ``.tlog``: each system's HEARTBEAT type picks
    ``[[uav]]`` or ``[[usv]]`` (boats and rovers), the datum is the first GLOBAL_POSITION_INT seen;
    the feature values are placeholders (0) to fill in."""
    kinds: dict[int, tuple[int, int]] = {}
    first_gpi: tuple[float, float, float] | None = None
    has_pos: set[int] = set()
    for f in tl.frames:
        h = f.header
        if h.msgid == MSG_HEARTBEAT and h.sysid not in kinds:
            msg = decode_frame(f.data)
            if msg is not None:
                kinds[h.sysid] = (int(msg.type), int(msg.autopilot))
        elif h.msgid in (MSG_LOCAL_POSITION_NED, MSG_GLOBAL_POSITION_INT):
            has_pos.add(h.sysid)
            if h.msgid == MSG_GLOBAL_POSITION_INT and first_gpi is None:
                msg = decode_frame(f.data)
                if msg is not None:
                    first_gpi = (msg.lat * 1e-7, msg.lon * 1e-7, round(msg.alt * 1e-3 - msg.relative_alt * 1e-3, 3))
    lines = [f"# mapping for {tl.path} (template: fill in the feature values)"]
    if first_gpi is not None:
        lines.append(f"datum = [{first_gpi[0]:.7f}, {first_gpi[1]:.7f}, {first_gpi[2]}]   # first GLOBAL_POSITION_INT (alt: its home)")
    lines += ["tick_hz = 10.0", "stale_s = 1.0", 'position_source = "auto"',
              'features = [{ name = "size_m", rule = "ge" }, { name = "energy_wh", rule = "ge" }]', ""]
    for sysid in sorted(has_pos | set(kinds)):
        typ, ap = kinds.get(sysid, (-1, -1))
        if typ in _GCS_TYPES or sysid not in has_pos:
            lines.append(f"# sysid {sysid}: MAV_TYPE {typ}, no position: not a fleet member")
            continue
        kind = "usv" if typ in _USV_TYPES else "uav"
        lines += [f"[[{kind}]]   # MAV_TYPE {typ}, MAV_AUTOPILOT {ap}", f"sysid = {sysid}",
                  "features = { size_m = 0.0, energy_wh = 0.0 }", ""]
    return "\n".join(lines) + "\n"
