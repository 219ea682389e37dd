"""Wire schemas of every Zenoh payload of the fleet, and their keys.

Key space (``<fleet>`` matches ``[A-Za-z0-9_.-]+``; default ``default``):

- ``cduuf/<fleet>/usv/<id>/state``   :class:`UsvState`, one per USV, published by the USV
  (emulator or bridge) at its own rate. ``<id>`` is the 1-based USV id, in decimal.
- ``cduuf/<fleet>/gcs/assignment``   :class:`GcsAssignment`, the ground station's assignment,
  once per control tick.
- ``cduuf/<fleet>/gcs/diagnostics``  :class:`GcsDiagnostics`, the ground station's per-tick
  diagnostics.

Payloads are UTF-8 JSON objects (Zenoh encoding ``application/json``) carrying a ``schema``
string naming the payload type and its version (``cduuf.usv_state.v1``, ...; a USV state may
also come as ``cduuf.usv_state.v2``, which adds the deck's attitude, :class:`UsvStateV2`). A reader rejects
a sample whose ``schema`` it does not know. Frames and units: ENU metres about the fleet datum
(z up, sea surface z = 0), SI units, times in seconds. ``t_s`` is the fleet's mission clock (s)
at measurement; ``stamp_unix_s`` is the publisher's wall clock (Unix time, s) at measurement.
Every number must be finite (JSON has no NaN; a ``null`` where a number is required is
rejected) and within the bounds stated on the field.
"""

from __future__ import annotations

import re
from typing import Annotated, Literal, TypeVar, overload

import msgspec

USV_STATE_SCHEMA = "cduuf.usv_state.v1"
USV_STATE_SCHEMA_V2 = "cduuf.usv_state.v2"
GCS_ASSIGNMENT_SCHEMA = "cduuf.gcs_assignment.v1"
GCS_DIAGNOSTICS_SCHEMA = "cduuf.gcs_diagnostics.v1"
ENCODING = "application/json"
"""Zenoh encoding every publisher declares for these keys."""

KEY_ROOT = "cduuf"
DEFAULT_FLEET = "default"
_FLEET_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")

# ---- bounded numbers: reject NaN (fails every comparison), inf and absurd magnitudes --------
PositionM = Annotated[float, msgspec.Meta(ge=-1.0e7, le=1.0e7)]
"""ENU coordinate, m (|x| <= 10,000 km)."""
VelocityMps = Annotated[float, msgspec.Meta(ge=-1.0e3, le=1.0e3)]
"""ENU velocity component, m/s."""
AccelMps2 = Annotated[float, msgspec.Meta(ge=-1.0e3, le=1.0e3)]
"""ENU acceleration component, m/s^2."""
TimeS = Annotated[float, msgspec.Meta(ge=-1.0e10, le=1.0e10)]
"""A time in seconds (mission clock or Unix)."""
FeatureValue = Annotated[float, msgspec.Meta(ge=-1.0e9, le=1.0e9)]
"""A landing-feature value in the feature's unit (``size_m`` m, ``energy_wh`` Wh)."""
HeadingRad = Annotated[float, msgspec.Meta(ge=-7.0, le=7.0)]
"""ENU yaw, rad, counter-clockwise from east (x), nominally in (-pi, pi]."""
VehicleId = Annotated[int, msgspec.Meta(ge=1, le=65535)]
FeatureName = Annotated[str, msgspec.Meta(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_]+$")]
Vec3Position = tuple[PositionM, PositionM, PositionM]
Vec3Velocity = tuple[VelocityMps, VelocityMps, VelocityMps]
Vec3Accel = tuple[AccelMps2, AccelMps2, AccelMps2]

UsvStatus = Literal["ok", "degraded", "unavailable"]
"""``ok``: normal; ``degraded``: usable but reporting a fault; ``unavailable``: the USV asks not to
be assigned (the fleet view marks it not available)."""


class SchemaError(ValueError):
    """A payload that is not a valid message. ``reason`` is one of ``json`` (not a JSON object),
    ``schema`` (missing or unknown ``schema`` string), ``invalid`` (wrong type, missing field,
    out of bounds or non-finite value) or ``key`` (payload disagrees with its key)."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason


class _Msg(msgspec.Struct, frozen=True, forbid_unknown_fields=False, tag_field="schema"):
    """Base of the wire messages; the ``schema`` field is the msgspec tag (required on the wire).
    Unknown fields are ignored so that a newer publisher adding an optional field stays
    readable (a change that breaks readers bumps the schema version)."""


class UsvState(_Msg, frozen=True, tag=USV_STATE_SCHEMA):
    """One USV's measured state and landing features (``cduuf/<fleet>/usv/<id>/state``).

    ``position_enu_m`` (m), ``velocity_enu_mps`` (m/s) and ``accel_enu_mps2`` (m/s^2, ``null``
    when the USV does not know it) are ENU about the fleet datum. ``heading_enu_rad`` is the ENU
    yaw (rad, counter-clockwise from east; ``null`` when unknown). ``features`` maps feature
    names to values in the feature's unit (at least the scenario's features, e.g. ``size_m``
    platform side m and ``energy_wh`` available charging energy Wh). ``seq`` counts samples of
    this publisher (optional, informational). ``source`` names the publisher (``emulator``,
    ``bridge``, ...).
    """

    usv_id: VehicleId
    t_s: TimeS
    stamp_unix_s: TimeS
    position_enu_m: Vec3Position
    velocity_enu_mps: Vec3Velocity
    features: dict[FeatureName, FeatureValue]
    accel_enu_mps2: Vec3Accel | None = None
    heading_enu_rad: HeadingRad | None = None
    status: UsvStatus = "ok"
    seq: Annotated[int, msgspec.Meta(ge=0)] = 0
    source: Annotated[str, msgspec.Meta(max_length=128)] = ""


AngleRad = Annotated[float, msgspec.Meta(ge=-1.6, le=1.6)]
"""A deck's roll or pitch, rad (|angle| < pi / 2)."""
AngleRateRadps = Annotated[float, msgspec.Meta(ge=-100.0, le=100.0)]
"""A deck's roll or pitch rate, rad/s."""


class DeckState(msgspec.Struct, frozen=True, forbid_unknown_fields=False):
    """A deck's motion in the waves (cduuf_mav/sea_state.py): height ``z_m`` (m, ENU z) and its
    rate (m/s), ``roll_rad`` (positive starboard down) and ``pitch_rad`` (positive bow up) in the
    hull frame and their rates (rad/s)."""

    z_m: PositionM
    roll_rad: AngleRad
    pitch_rad: AngleRad
    z_rate_mps: VelocityMps
    roll_rate_radps: AngleRateRadps = 0.0
    pitch_rate_radps: AngleRateRadps = 0.0


class UsvStateV2(UsvState, frozen=True, tag=USV_STATE_SCHEMA_V2):
    """``cduuf.usv_state.v2``: :class:`UsvState` (v1, still accepted) plus the deck. In v2
    ``position_enu_m``, ``velocity_enu_mps`` and ``accel_enu_mps2`` are those of the deck's
    reference point, the landing point (their z: the deck's height, heave rate and heave
    acceleration; 0 in a calm sea, as in v1); ``deck`` repeats the height and rate and adds the
    deck's roll and pitch and their rates (``null``: not known, a v1 reader's view)."""

    deck: DeckState | None = None


class GcsAssignment(_Msg, frozen=True, tag=GCS_ASSIGNMENT_SCHEMA):
    """The ground station's assignment at one tick (``cduuf/<fleet>/gcs/assignment``).

    ``assignment`` maps every UAV id to its assigned USV id, or ``null`` when the UAV has none
    this tick (JSON object keys are the UAV ids in decimal). ``status`` is the tick's status
    (``optimal``, ``infeasible``, ``timeout``, ``error``, ``invalid_input``), ``backend`` the
    solver backend, ``solve_time_s`` the solver's time for the tick (s).
    """

    t_s: TimeS
    stamp_unix_s: TimeS
    tick: Annotated[int, msgspec.Meta(ge=0)]
    assignment: dict[VehicleId, VehicleId | None]
    status: str
    backend: str
    solve_time_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e6)]


class GcsDiagnostics(_Msg, frozen=True, tag=GCS_DIAGNOSTICS_SCHEMA):
    """The ground station's diagnostics at one tick (``cduuf/<fleet>/gcs/diagnostics``).

    ``wall_time_s`` is the whole tick's wall time and ``solver_time_s`` the solver's (s);
    ``fallback`` says this tick sent the safe fallback command; ``fallback_total`` and
    ``fallback_counts`` (by tick status) count fallbacks since start; ``stale_usvs`` lists USV
    ids left out of this tick (never heard, ``unavailable``, or the error bound of their
    propagated state exceeded), ``lost_uavs`` UAV ids whose link is lost;
    ``rejected_samples`` is the fleet view's reject counters by reason. Optional (added without
    a version change; readers ignore what they do not know): ``overdue_usvs``, USV ids whose
    newest sample is older than their rate-following stale limit (still used while within the
    bound); ``usv_error_m``, per heard USV (decimal id) the bound 0.5 a_max a^2 (m) on the error
    of its propagated state; ``usv_error_bound_m``, the bound a USV is used within;
    ``conflict_usvs``, USV ids whose samples conflict (two sources; left out, so also in
    ``stale_usvs``).
    """

    t_s: TimeS
    stamp_unix_s: TimeS
    tick: Annotated[int, msgspec.Meta(ge=0)]
    status: str
    backend: str
    wall_time_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e6)]
    solver_time_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e6)]
    fallback: bool = False
    fallback_total: Annotated[int, msgspec.Meta(ge=0)] = 0
    fallback_counts: dict[str, int] = {}
    objective: float | None = None
    stale_usvs: list[VehicleId] = []
    lost_uavs: list[VehicleId] = []
    rejected_samples: dict[str, int] = {}
    message: Annotated[str, msgspec.Meta(max_length=1024)] = ""
    overdue_usvs: list[VehicleId] = []
    usv_error_m: dict[str, Annotated[float, msgspec.Meta(ge=0.0, le=1.0e9)]] = {}
    usv_error_bound_m: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e9)] | None = None
    conflict_usvs: list[VehicleId] = []


Message = UsvState | UsvStateV2 | GcsAssignment | GcsDiagnostics
_M = TypeVar("_M", UsvState, GcsAssignment, GcsDiagnostics)
SCHEMAS: dict[str, type[Message]] = {
    USV_STATE_SCHEMA: UsvState,
    USV_STATE_SCHEMA_V2: UsvStateV2,
    GCS_ASSIGNMENT_SCHEMA: GcsAssignment,
    GCS_DIAGNOSTICS_SCHEMA: GcsDiagnostics,
}
"""Known ``schema`` strings and their message types."""


class _Header(msgspec.Struct):
    schema: object = None


_ENCODER = msgspec.json.Encoder()
_DECODER = msgspec.json.Decoder(Message)
_HEADER_DECODER = msgspec.json.Decoder(_Header)


# ---- keys ------------------------------------------------------------------------------------
def check_fleet(fleet: str) -> str:
    """Return ``fleet`` if it is a valid fleet name (``[A-Za-z0-9_.-]+``), else raise ValueError."""
    if not isinstance(fleet, str) or not _FLEET_RE.match(fleet):
        raise ValueError(f"invalid fleet name {fleet!r}: use letters, digits, '_', '.', '-'")
    return fleet


def usv_state_key(fleet: str, usv_id: int) -> str:
    """``cduuf/<fleet>/usv/<id>/state``."""
    if not 1 <= int(usv_id) <= 65535:
        raise ValueError(f"USV id must be 1..65535, got {usv_id}")
    return f"{KEY_ROOT}/{check_fleet(fleet)}/usv/{int(usv_id)}/state"


def usv_state_selector(fleet: str) -> str:
    """Key expression matching every USV state of ``fleet``: ``cduuf/<fleet>/usv/*/state``."""
    return f"{KEY_ROOT}/{check_fleet(fleet)}/usv/*/state"


def gcs_assignment_key(fleet: str) -> str:
    """``cduuf/<fleet>/gcs/assignment``."""
    return f"{KEY_ROOT}/{check_fleet(fleet)}/gcs/assignment"


def gcs_diagnostics_key(fleet: str) -> str:
    """``cduuf/<fleet>/gcs/diagnostics``."""
    return f"{KEY_ROOT}/{check_fleet(fleet)}/gcs/diagnostics"


def usv_id_from_key(key: str) -> int | None:
    """The USV id in a ``cduuf/<fleet>/usv/<id>/state`` key, or None if the key is not one."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != KEY_ROOT or parts[2] != "usv" or parts[4] != "state":
        return None
    if not parts[3].isdigit():
        return None
    return int(parts[3])


# ---- encode / decode -------------------------------------------------------------------------
def encode(msg: Message) -> bytes:
    """JSON bytes of a wire message, validated on the way out: raises SchemaError if a field is
    out of bounds or non-finite, so a publisher never sends what readers reject."""
    raw = _ENCODER.encode(msg)
    decode(raw, type(msg))
    return raw


def encode_unchecked(msg: Message) -> bytes:
    """JSON bytes of a wire message without re-validation (for hot paths, and for tests that
    need to send what readers must reject)."""
    return _ENCODER.encode(msg)


@overload
def decode(raw: bytes | bytearray | memoryview | str, expected: type[_M]) -> _M: ...
@overload
def decode(raw: bytes | bytearray | memoryview | str, expected: None = None) -> Message: ...
def decode(raw: bytes | bytearray | memoryview | str, expected: type[_M] | None = None) -> Message:
    """Decode and validate one payload (its ``schema`` selects the type). With ``expected``, the
    payload must be of that type. Raises :class:`SchemaError`, never anything else."""
    try:
        if isinstance(raw, str):
            raw = raw.encode("utf-8", "surrogatepass")
        msg = _DECODER.decode(raw)
    except msgspec.ValidationError as exc:
        schema = _schema_of(raw)
        if schema not in SCHEMAS:
            raise SchemaError("schema", f"unknown or missing schema {_short(schema)}") from None
        raise SchemaError("invalid", str(exc)) from None
    except Exception as exc:  # noqa: BLE001 - anything a hostile payload triggers is a reject
        raise SchemaError("json", str(exc) or type(exc).__name__) from None
    if expected is not None and not isinstance(msg, expected):
        raise SchemaError("schema", f"expected schema {expected.__struct_config__.tag!r}, got {type(msg).__struct_config__.tag!r}")
    return msg


def decode_usv_state(raw: bytes | bytearray | memoryview | str, key: str | None = None) -> UsvState:
    """Decode a :class:`UsvState`; with ``key``, its id must match the key's. Raises SchemaError."""
    msg = decode(raw, UsvState)
    assert isinstance(msg, UsvState)
    if key is not None:
        kid = usv_id_from_key(key)
        if kid is None:
            raise SchemaError("key", f"not a USV state key: {_short(key)}")
        if kid != msg.usv_id:
            raise SchemaError("key", f"key {_short(key)} carries usv_id {msg.usv_id}")
    return msg


def _schema_of(raw: bytes | bytearray | memoryview | str) -> object:
    try:
        return _HEADER_DECODER.decode(raw).schema
    except Exception:  # noqa: BLE001
        return None


def _short(value: object, n: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."
