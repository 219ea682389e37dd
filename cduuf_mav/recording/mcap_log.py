"""The ground station's inputs and decisions as MCAP with JSON-schema channels.

Channels (message encoding ``json``, schema encoding ``jsonschema``; see ``docs/recording.md``):

- ``/cduuf/gcs/snapshot``: the :class:`~cduuf_mav.fleet.FleetSnapshot` given to each tick,
  lossless (floats written shortest-round-trip; non-finite values as ``null``).
- ``/cduuf/gcs/tick``: the :class:`~cduuf_mav.fleet.TickResult` of that tick (assignment,
  accelerations ENU m/s^2, diagnostics); ``tick`` pairs it with its snapshot.
- ``/cduuf/uav/<id>/setpoint``: the acceleration commanded to each controlled UAV (ENU and NED).
- ``/cduuf/usv/<id>/state``: each USV sample received (the Zenoh payload, as received).
- ``/cduuf/note``: free text (recorder warnings, operator notes).

MCAP Metadata ``cduuf.recording`` / ``cduuf.config`` / ``cduuf.versions`` hold the manifest
fields, the controller configuration and package versions; the configuration is also attached as
``config.toml`` (exact, infinities included). Log times are nanoseconds since the Unix epoch.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import msgspec
import numpy as np
from mcap.writer import CompressionType, Writer

from cduuf_mav.fleet import FleetSnapshot, TickDiagnostics, TickResult
from cduuf_mav.foxglove_view.scene import METRICS_SCHEMA

TOPIC_SNAPSHOT = "/cduuf/gcs/snapshot"
TOPIC_TICK = "/cduuf/gcs/tick"
TOPIC_NOTE = "/cduuf/note"
SCHEMA_VERSION = 1


def topic_setpoint(uav_id: int) -> str:
    return f"/cduuf/uav/{int(uav_id)}/setpoint"


def topic_usv(usv_id: int) -> str:
    return f"/cduuf/usv/{int(usv_id)}/state"


_NUM = {"type": ["number", "null"]}
_VEC3 = {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}
_MAT3 = {"type": "array", "items": _VEC3}
_MATF = {"type": "array", "items": {"type": "array", "items": _NUM}}
_XYZ = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}, "required": ["x", "y", "z"]}
_IDS = {"type": "array", "items": {"type": "integer"}}
_BOOLS = {"type": "array", "items": {"type": "boolean"}}

SCHEMAS: dict[str, dict[str, Any]] = {
    "cduuf.FleetSnapshot": {
        "title": "cduuf.FleetSnapshot",
        "description": "Input of one control tick. ENU world frame (m, m/s, m/s^2), ids 1-based; "
        "row k of a UAV array belongs to uav_ids[k]; feature columns in the recording's feature order. "
        "null stands for a non-finite number.",
        "type": "object",
        "properties": {
            "v": {"type": "integer", "const": SCHEMA_VERSION},
            "tick": {"type": "integer", "description": "tick index from 0, pairs with /cduuf/gcs/tick"},
            "t_s": {"type": "number", "description": "measurement time of the snapshot (s, ground-station clock)"},
            "uav_ids": _IDS,
            "uav_position_enu_m": _MAT3,
            "uav_velocity_enu_mps": _MAT3,
            "uav_features": _MATF,
            "uav_accel_limit_mps2": {"type": "array", "items": _NUM},
            "usv_ids": _IDS,
            "usv_position_enu_m": _MAT3,
            "usv_velocity_enu_mps": _MAT3,
            "usv_accel_enu_mps2": _MAT3,
            "usv_features": _MATF,
            "usv_available": _BOOLS,
            "uav_controlled": _BOOLS,
            "uav_margin_m": {"type": "array", "items": _NUM,
                             "description": "per-UAV widening of the CBF separation (m, >= 0: sampling margin, "
                             "lost-UAV margin); absent in older recordings: 0"},
        },
        "required": ["tick", "t_s", "uav_ids", "uav_position_enu_m", "uav_velocity_enu_mps", "uav_features",
                     "uav_accel_limit_mps2", "usv_ids", "usv_position_enu_m", "usv_velocity_enu_mps",
                     "usv_accel_enu_mps2", "usv_features", "usv_available", "uav_controlled"],
    },
    "cduuf.TickResult": {
        "title": "cduuf.TickResult",
        "description": "Output of one control tick: acceleration per UAV (ENU m/s^2, rows as uav_ids), "
        "assigned USV id per UAV (null: none) and solver diagnostics.",
        "type": "object",
        "properties": {
            "v": {"type": "integer", "const": SCHEMA_VERSION},
            "tick": {"type": "integer"},
            "t_s": {"type": "number"},
            "uav_ids": _IDS,
            "assignment": {"type": "array", "items": {"type": ["integer", "null"]}},
            "accel_enu_mps2": _MAT3,
            "diagnostics": {
                "type": "object",
                "properties": {
                    "status": {"type": "string", "enum": ["optimal", "feasible", "infeasible", "timeout", "error", "invalid_input"]},
                    "backend": {"type": "string"},
                    "wall_time_s": _NUM,
                    "solver_time_s": _NUM,
                    "objective": _NUM,
                    "fallback": {"type": "boolean"},
                    "switched": {"type": "boolean"},
                    "message": {"type": "string"},
                    "counters": {"type": "object", "additionalProperties": {"type": "integer"},
                                 "description": "controller running totals since start (ticks, switches, ...)"},
                },
            },
        },
        "required": ["tick", "t_s", "assignment", "accel_enu_mps2", "diagnostics"],
    },
    "cduuf.Setpoint": {
        "title": "cduuf.Setpoint",
        "description": "Acceleration commanded to one UAV at one tick (m/s^2): ENU x east y north z up, and "
        "NED as sent in SET_POSITION_TARGET_LOCAL_NED.",
        "type": "object",
        "properties": {
            "tick": {"type": "integer"},
            "t_s": {"type": "number"},
            "uav_id": {"type": "integer"},
            "assigned_usv": {"type": ["integer", "null"]},
            "accel_enu_mps2": _XYZ,
            "accel_ned_mps2": _XYZ,
        },
        "required": ["tick", "t_s", "uav_id", "accel_enu_mps2"],
    },
    "cduuf.UsvSample": {
        "title": "cduuf.UsvSample",
        "description": "One USV state sample as the ground station received it (payload: the decoded JSON "
        "of cduuf/<fleet>/usv/<id>/state; raw: the payload text when it was not valid JSON).",
        "type": "object",
        "properties": {
            "usv_id": {"type": "integer"},
            "t_rx_unix_s": {"type": "number"},
            "valid": {"type": "boolean"},
            "payload": {},
            "raw": {"type": ["string", "null"]},
        },
        "required": ["usv_id", "t_rx_unix_s", "valid"],
    },
    "cduuf.LiveMetrics": METRICS_SCHEMA,
    "cduuf.Note": {
        "title": "cduuf.Note",
        "type": "object",
        "properties": {"level": {"type": "string"}, "text": {"type": "string"}},
        "required": ["text"],
    },
}

_enc = msgspec.json.Encoder()


def _f(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _mat(a: np.ndarray) -> list[Any]:
    """Nested lists of an array (non-finite entries become None via msgspec)."""
    return np.asarray(a, dtype=float).tolist()


def snapshot_to_dict(snap: FleetSnapshot, tick: int) -> dict[str, Any]:
    """JSON-ready dict of a snapshot (lossless for finite floats)."""
    return {
        "v": SCHEMA_VERSION,
        "tick": int(tick),
        "t_s": float(snap.t_s),
        "uav_ids": [int(i) for i in snap.uav_ids],
        "uav_position_enu_m": _mat(snap.uav_position_enu_m),
        "uav_velocity_enu_mps": _mat(snap.uav_velocity_enu_mps),
        "uav_features": _mat(snap.uav_features),
        "uav_accel_limit_mps2": _mat(snap.uav_accel_limit_mps2),
        "usv_ids": [int(j) for j in snap.usv_ids],
        "usv_position_enu_m": _mat(snap.usv_position_enu_m),
        "usv_velocity_enu_mps": _mat(snap.usv_velocity_enu_mps),
        "usv_accel_enu_mps2": _mat(snap.usv_accel_enu_mps2),
        "usv_features": _mat(snap.usv_features),
        "usv_available": [bool(b) for b in np.asarray(snap.usv_available)],
        "uav_controlled": [bool(b) for b in np.asarray(snap.uav_controlled)],
        "uav_margin_m": _mat(snap.uav_margin_m),
    }


def _arr(x: Any, shape: tuple[int, ...]) -> np.ndarray:
    """Nested lists -> float array of ``shape``; ``None`` (a recorded non-finite) becomes NaN."""
    return np.array(x, dtype=float).reshape(shape)


def snapshot_from_dict(d: Mapping[str, Any]) -> FleetSnapshot:
    """Inverse of :func:`snapshot_to_dict` (``null`` read back as NaN)."""
    uav_ids = tuple(int(i) for i in d["uav_ids"])
    usv_ids = tuple(int(j) for j in d["usv_ids"])
    n_a, n_s = len(uav_ids), len(usv_ids)
    n_f = len(d["uav_features"][0]) if n_a else (len(d["usv_features"][0]) if n_s else 0)
    return FleetSnapshot(
        t_s=float(d["t_s"]),
        uav_ids=uav_ids,
        uav_position_enu_m=_arr(d["uav_position_enu_m"], (n_a, 3)),
        uav_velocity_enu_mps=_arr(d["uav_velocity_enu_mps"], (n_a, 3)),
        uav_features=_arr(d["uav_features"], (n_a, n_f)),
        uav_accel_limit_mps2=_arr(d["uav_accel_limit_mps2"], (n_a,)),
        usv_ids=usv_ids,
        usv_position_enu_m=_arr(d["usv_position_enu_m"], (n_s, 3)),
        usv_velocity_enu_mps=_arr(d["usv_velocity_enu_mps"], (n_s, 3)),
        usv_accel_enu_mps2=_arr(d["usv_accel_enu_mps2"], (n_s, 3)),
        usv_features=_arr(d["usv_features"], (n_s, n_f)),
        usv_available=np.array(d["usv_available"], dtype=bool),
        uav_controlled=np.array(d["uav_controlled"], dtype=bool),
        uav_margin_m=_arr(d["uav_margin_m"], (n_a,)) if d.get("uav_margin_m") is not None else np.zeros(n_a),
    )


def result_to_dict(result: TickResult, tick: int, t_s: float, uav_ids: Sequence[int]) -> dict[str, Any]:
    dg = result.diagnostics
    n_a = len(uav_ids)
    return {
        "v": SCHEMA_VERSION,
        "tick": int(tick),
        "t_s": float(t_s),
        "uav_ids": [int(i) for i in uav_ids],
        "assignment": [None if a is None else int(a) for a in result.assignment],
        "accel_enu_mps2": np.asarray(result.accel_enu_mps2, dtype=float).reshape(n_a, 3).tolist(),
        "diagnostics": {
            "status": str(dg.status),
            "backend": str(dg.backend),
            "wall_time_s": _f(dg.wall_time_s),
            "solver_time_s": _f(dg.solver_time_s),
            "objective": None if dg.objective is None else _f(dg.objective),
            "fallback": bool(dg.fallback),
            "switched": bool(dg.switched),
            "message": str(dg.message),
            "counters": {str(k): int(v) for k, v in (getattr(dg, "counters", None) or {}).items()},
        },
    }


def result_from_dict(d: Mapping[str, Any]) -> TickResult:
    dg = d.get("diagnostics") or {}
    nan = float("nan")
    diag = TickDiagnostics(
        status=dg.get("status", "error"),
        backend=dg.get("backend", "?"),
        wall_time_s=nan if dg.get("wall_time_s") is None else float(dg["wall_time_s"]),
        solver_time_s=nan if dg.get("solver_time_s") is None else float(dg["solver_time_s"]),
        objective=None if dg.get("objective") is None else float(dg["objective"]),
        fallback=bool(dg.get("fallback", False)),
        switched=bool(dg.get("switched", False)),
        message=str(dg.get("message", "")),
        **({"counters": {str(k): int(v) for k, v in dg["counters"].items()}}
           if isinstance(dg.get("counters"), dict) and "counters" in TickDiagnostics.__dataclass_fields__ else {}),
    )
    acc = d["accel_enu_mps2"]
    return TickResult(
        accel_enu_mps2=_arr(acc, (len(acc), 3)),
        assignment=tuple(None if a is None else int(a) for a in d["assignment"]),
        diagnostics=diag,
    )


def setpoint_dicts(snap: FleetSnapshot, result: TickResult, tick: int) -> list[tuple[int, dict[str, Any]]]:
    """One ``cduuf.Setpoint`` per controlled UAV: (uav_id, message)."""
    acc = np.asarray(result.accel_enu_mps2, dtype=float).reshape(snap.n_uav, 3)
    out = []
    for k, uid in enumerate(snap.uav_ids):
        if not bool(np.asarray(snap.uav_controlled)[k]):
            continue
        e, n, u = (_f(v) for v in acc[k])
        out.append((int(uid), {
            "tick": int(tick),
            "t_s": float(snap.t_s),
            "uav_id": int(uid),
            "assigned_usv": result.assignment[k] if k < len(result.assignment) else None,
            "accel_enu_mps2": {"x": e, "y": n, "z": u},
            "accel_ned_mps2": {"x": n, "y": e, "z": None if u is None else -u},
        }))
    return out


# ---- writer ------------------------------------------------------------------------------


class McapLogWriter:
    """Writes the channels above. Not thread-safe on its own (the Recorder serialises calls)."""

    def __init__(self, path: str | Path, chunk_size: int = 1 << 18, compression: str = "zstd") -> None:
        self.path = Path(path)
        self._f: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - the writer owns it; closed in close()
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._w = Writer(self._f, chunk_size=chunk_size, compression=comp)
        self._w.start(profile="", library="cduuf-mav recording")
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self.messages_written = 0
        self._closed = False

    def _channel(self, topic: str, schema_name: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schema_ids.get(schema_name)
            if sid is None:
                sid = self._w.register_schema(schema_name, "jsonschema", _enc.encode(SCHEMAS[schema_name]))
                self._schema_ids[schema_name] = sid
            cid = self._w.register_channel(topic, "json", sid)
            self._channels[topic] = cid
        return cid

    def write(self, topic: str, schema_name: str, data: bytes | Mapping[str, Any], log_time_ns: int) -> None:
        """One message; ``data`` is JSON bytes or a dict to encode."""
        cid = self._channel(topic, schema_name)
        payload = data if isinstance(data, (bytes, bytearray)) else _enc.encode(data)
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._w.add_message(cid, log_time=int(log_time_ns), data=bytes(payload), publish_time=int(log_time_ns), sequence=seq)
        self.messages_written += 1

    def write_foxglove(self, topic: str, message: Any, log_time_ns: int) -> None:
        """One message of a Foxglove well-known schema (a ``foxglove.messages`` object), protobuf
        encoded with the SDK's own schema (``foxglove.SceneUpdate``, ...)."""
        cid = self._channels.get(topic)
        if cid is None:
            schema = type(message).get_schema()
            sid = self._schema_ids.get(schema.name)
            if sid is None:
                sid = self._w.register_schema(schema.name, schema.encoding, bytes(schema.data))
                self._schema_ids[schema.name] = sid
            cid = self._w.register_channel(topic, "protobuf", sid)
            self._channels[topic] = cid
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._w.add_message(cid, log_time=int(log_time_ns), data=message.encode(), publish_time=int(log_time_ns), sequence=seq)
        self.messages_written += 1

    def metadata(self, name: str, values: Mapping[str, Any]) -> None:
        """MCAP Metadata record (values stringified; dicts/lists as JSON)."""
        md = {str(k): (v if isinstance(v, str) else _enc.encode(v).decode()) for k, v in values.items()}
        self._w.add_metadata(name, md)

    def attach(self, name: str, data: bytes, media_type: str, log_time_ns: int) -> None:
        self._w.add_attachment(int(log_time_ns), int(log_time_ns), name, media_type, bytes(data))

    def flush(self) -> None:
        """End the chunk in progress and flush the file: what was logged so far survives the
        writer's death (a SIGKILL then loses at most what came after the last flush)."""
        if not self._closed:
            self._w.flush()  # mcap >= 1.6: finishes the chunk, writes it out, flushes the stream
        self._f.flush()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self._w.finish()
            finally:
                self._f.close()


# ---- reader ------------------------------------------------------------------------------


@dataclass
class RecordedTick:
    """One recorded tick: what the controller was given and what it answered."""

    tick: int
    log_time_ns: int
    snapshot: FleetSnapshot
    result: TickResult | None


@dataclass
class McapReadResult:
    """What :func:`read_mcap` could read, in file order, and what went wrong."""

    path: str
    ticks: list[RecordedTick] = field(default_factory=list)
    usv_samples: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    notes: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    topics: dict[str, int] = field(default_factory=dict)
    messages: int = 0
    bad_messages: int = 0
    error: str | None = None

    @property
    def truncated(self) -> bool:
        return self.error is not None


_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER = 0x02
_OP_CHANNEL = 0x04
_OP_MESSAGE = 0x05
_OP_CHUNK = 0x06
_OP_ATTACHMENT = 0x09
_OP_METADATA = 0x0C
_OP_DATA_END = 0x0F
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time (then the data)


def _chunk_data(compression: str, payload: bytes, uncompressed_size: int, uncompressed_crc: int,
                validate_crc: bool) -> bytes:
    """A chunk's records, decompressed and CRC-checked as the mcap library does."""
    if compression == "zstd":
        import zstandard

        data: bytes = zstandard.decompress(payload, uncompressed_size)
    elif compression == "lz4":
        import lz4.frame  # type: ignore[import-untyped]

        data = lz4.frame.decompress(payload)
    elif compression == "":
        data = bytes(payload)
    else:
        raise ValueError(f"unsupported MCAP chunk compression {compression!r}")
    if validate_crc and uncompressed_crc != 0 and zlib.crc32(data) != uncompressed_crc:
        raise ValueError(f"chunk CRC mismatch: expected {uncompressed_crc}, calculated {zlib.crc32(data)}")
    return data


def _string(data: bytes, at: int) -> tuple[str, int]:
    """An MCAP string (uint32 length, UTF-8) at ``at``; returns it and the offset after it."""
    n = _U32.unpack_from(data, at)[0]
    end = at + 4 + n
    if end > len(data):
        raise ValueError(f"string cut short at byte {at}")
    return data[at + 4:end].decode(), end


def _scan_records(data: bytes, start: int, stop: int) -> Iterator[tuple[int, int, int]]:
    """(opcode, body start, body end) of each record between ``start`` and ``stop``."""
    pos = start
    while pos < stop:
        if pos + 9 > stop:
            raise ValueError(f"record header cut short at byte {pos} of {stop}")
        end = pos + 9 + _U64.unpack_from(data, pos + 1)[0]
        if end > stop:
            raise ValueError(f"record cut short at byte {pos}: {end - stop} bytes missing")
        yield data[pos], pos + 9, end
        pos = end


def _chunk_records(data: bytes, body: int, end: int, validate_crc: bool = True) -> Iterator[tuple[int, int, Any, bytes]]:
    """The channels ``(_OP_CHANNEL, id, topic, b"")`` and messages ``(_OP_MESSAGE, channel id,
    log time ns, data)`` of the chunk record whose body is ``data[body:end]``, read with
    ``struct`` (the mcap library builds an object per record)."""
    size, crc = _U64.unpack_from(data, body + 16)[0], _U32.unpack_from(data, body + 24)[0]
    compression, at = _string(data, body + 28)
    n_records = _U64.unpack_from(data, at)[0]
    if at + 8 + n_records > end:
        raise ValueError("chunk records cut short")
    inner = _chunk_data(compression, data[at + 8:at + 8 + n_records], size, crc, validate_crc)
    for op, b, e in _scan_records(inner, 0, len(inner)):
        if op == _OP_MESSAGE:
            cid, _seq, log_time, _pub = _MESSAGE_HEAD.unpack_from(inner, b)
            yield _OP_MESSAGE, cid, log_time, inner[b + _MESSAGE_HEAD.size:e]
        elif op == _OP_CHANNEL:
            yield _OP_CHANNEL, _U16.unpack_from(inner, b)[0], _string(inner, b + 4)[0], b""


def read_mcap(path: str | Path, *, with_usv: bool = True) -> McapReadResult:
    """Read a recording's MCAP sequentially (no index needed), tolerating a file cut short or
    corrupt: everything before the damage is returned and ``error`` says what happened. The
    records are scanned with ``struct`` (chunks decompressed, chunk and data-section CRCs checked,
    as the mcap library's stream reader does, at half its CPU time: it builds no object per
    record); a test holds it to the library's reader.
    Ticks come back in tick order; a snapshot without its tick result has ``result`` None."""
    p = Path(path)
    res = McapReadResult(path=str(p))
    try:
        raw = p.read_bytes()
    except OSError as exc:
        res.error = f"{p}: cannot read: {exc.strerror or exc}"
        return res
    channels: dict[int, str] = {}
    snaps: dict[int, tuple[int, FleetSnapshot]] = {}
    results: dict[int, TickResult] = {}
    dec = msgspec.json.Decoder()
    saw_footer = False

    def message(channel_id: int, log_time: int, data: bytes) -> None:
        topic = channels.get(channel_id, "?")
        res.messages += 1
        res.topics[topic] = res.topics.get(topic, 0) + 1
        try:
            if topic == TOPIC_SNAPSHOT:
                d = dec.decode(data)
                snaps[int(d["tick"])] = (log_time, snapshot_from_dict(d))
            elif topic == TOPIC_TICK:
                d = dec.decode(data)
                results[int(d["tick"])] = result_from_dict(d)
            elif with_usv and topic.startswith("/cduuf/usv/"):
                res.usv_samples.append((log_time, dec.decode(data)))
            elif topic == TOPIC_NOTE:
                res.notes.append((log_time, dec.decode(data)))
        except (msgspec.DecodeError, KeyError, TypeError, ValueError, IndexError):
            res.bad_messages += 1

    try:
        if raw[:8] != _MAGIC:
            raise ValueError("not an MCAP file (bad magic)")
        for op, body, end in _scan_records(raw, 8, len(raw)):
            if op == _OP_CHUNK:
                for kind, cid, value, data in _chunk_records(raw, body, end):
                    if kind == _OP_CHANNEL:
                        channels[cid] = value
                    else:
                        message(cid, value, data)
            elif op == _OP_MESSAGE:
                cid, _seq, log_time, _pub = _MESSAGE_HEAD.unpack_from(raw, body)
                message(cid, log_time, raw[body + _MESSAGE_HEAD.size:end])
            elif op == _OP_CHANNEL:
                channels[_U16.unpack_from(raw, body)[0]] = _string(raw, body + 4)[0]
            elif op == _OP_METADATA:
                name, at = _string(raw, body)
                stop = at + 4 + _U32.unpack_from(raw, at)[0]
                at += 4
                values: dict[str, str] = {}
                while at < stop:
                    key, at = _string(raw, at)
                    values[key], at = _string(raw, at)
                res.metadata[name] = values
            elif op == _OP_ATTACHMENT:
                name, at = _string(raw, body + 16)
                _media, at = _string(raw, at)
                n = _U64.unpack_from(raw, at)[0]
                res.attachments[name] = bytes(raw[at + 8:at + 8 + n])
            elif op == _OP_DATA_END:
                crc = _U32.unpack_from(raw, body)[0]
                if crc != 0 and zlib.crc32(memoryview(raw)[:body - 9]) != crc:
                    raise ValueError(f"data section CRC mismatch: expected {crc}")
            elif op == _OP_FOOTER:
                if raw[end:end + 8] != _MAGIC:
                    raise ValueError("no closing magic after the footer")
                saw_footer = True
                break
    except Exception as exc:  # noqa: BLE001 - damage of any kind (struct, zstd, lz4, UTF-8, ours)
        res.error = f"{p}: MCAP cut short or corrupt after {res.messages} messages ({type(exc).__name__}: {exc})"
    if res.error is None and not saw_footer:
        res.error = f"{p}: MCAP has no footer (recording not closed); {res.messages} messages read"
    for k in sorted(snaps):
        t, s = snaps[k]
        res.ticks.append(RecordedTick(k, t, s, results.get(k)))
    return res
