"""Wire schemas: round trips, rejects by reason, keys (no sockets)."""

from __future__ import annotations

import json
import math

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cduuf_mav import usv_schema as us


def _state(**kw) -> us.UsvState:
    base = dict(
        usv_id=3,
        t_s=1.5,
        stamp_unix_s=1_700_000_000.25,
        position_enu_m=(1.0, -2.0, 0.0),
        velocity_enu_mps=(0.5, 0.25, 0.0),
        accel_enu_mps2=(0.0, -0.1, 0.0),
        heading_enu_rad=0.46,
        features={"size_m": 1.0, "energy_wh": 200.0, "deck_load_kg": 5.0},
    )
    base.update(kw)
    return us.UsvState(**base)


def test_round_trip_and_wire_fields() -> None:
    s = _state()
    raw = us.encode(s)
    obj = json.loads(raw)
    assert obj["schema"] == "cduuf.usv_state.v1"
    assert obj["position_enu_m"] == [1.0, -2.0, 0.0]
    assert obj["features"]["deck_load_kg"] == 5.0
    assert us.decode_usv_state(raw, us.usv_state_key("f1", 3)) == s
    assert us.decode(raw) == s


def test_optional_fields_default_and_unknown_fields_ignored() -> None:
    raw = json.dumps(
        {
            "schema": "cduuf.usv_state.v1",
            "usv_id": 1,
            "t_s": 0,
            "stamp_unix_s": 1.0,
            "position_enu_m": [0, 0, 0],
            "velocity_enu_mps": [0, 0, 0],
            "features": {"size_m": 1, "energy_wh": 2},
            "future_field": {"x": 1},
        }
    )
    s = us.decode_usv_state(raw)
    assert s.accel_enu_mps2 is None and s.heading_enu_rad is None and s.status == "ok"


@pytest.mark.parametrize(
    "raw,reason",
    [
        (b"", "json"),
        (b"{", "json"),
        (b"\xff\xfe\x00", "json"),
        (b'{"schema": "cduuf.usv_state.v1", "t_s": NaN}', "json"),
        (b"[]", "schema"),
        (b'{"usv_id": 1}', "schema"),
        (b'{"schema": "cduuf.usv_state.v3"}', "schema"),
        (b'{"schema": "cduuf.usv_state.v2"}', "invalid"),  # known since the deck's attitude: fields missing
        (b'{"schema": 1}', "schema"),
    ],
)
def test_bad_payloads_rejected_with_reason(raw: bytes, reason: str) -> None:
    with pytest.raises(us.SchemaError) as ei:
        us.decode_usv_state(raw)
    assert ei.value.reason == reason


@pytest.mark.parametrize(
    "field,value",
    [
        ("usv_id", "3"),
        ("usv_id", 0),
        ("t_s", None),  # what msgspec/json write for NaN
        ("t_s", 1e400),
        ("position_enu_m", [1.0, 2.0]),
        ("position_enu_m", [1e12, 0, 0]),
        ("velocity_enu_mps", [0, 0, "x"]),
        ("features", {"size_m": None}),
        ("features", {"": 1.0}),
        ("status", "sinking"),
        ("heading_enu_rad", 100.0),
    ],
)
def test_invalid_fields_rejected(field: str, value: object) -> None:
    obj = json.loads(us.encode(_state()))
    obj[field] = value
    raw = json.dumps(obj).replace("Infinity", "1e400").encode()
    with pytest.raises(us.SchemaError) as ei:
        us.decode_usv_state(raw)
    assert ei.value.reason == "invalid"


def test_missing_field_rejected() -> None:
    obj = json.loads(us.encode(_state()))
    del obj["position_enu_m"]
    with pytest.raises(us.SchemaError, match="position_enu_m"):
        us.decode_usv_state(json.dumps(obj))


def test_key_mismatch_and_wrong_type() -> None:
    raw = us.encode(_state(usv_id=3))
    with pytest.raises(us.SchemaError) as ei:
        us.decode_usv_state(raw, "cduuf/f/usv/4/state")
    assert ei.value.reason == "key"
    a = us.GcsAssignment(
        t_s=1.0, stamp_unix_s=2.0, tick=5, assignment={1: 2, 2: None}, status="optimal", backend="scip", solve_time_s=0.01
    )
    with pytest.raises(us.SchemaError) as ei:
        us.decode_usv_state(us.encode(a))
    assert ei.value.reason == "schema"


def test_encode_refuses_what_readers_reject() -> None:
    with pytest.raises(us.SchemaError):
        us.encode(_state(t_s=math.nan))
    assert b"null" in us.encode_unchecked(_state(t_s=math.nan))


def test_gcs_messages_round_trip() -> None:
    a = us.GcsAssignment(
        t_s=1.0, stamp_unix_s=2.0, tick=5, assignment={1: 2, 2: None}, status="optimal", backend="scip", solve_time_s=0.01
    )
    obj = json.loads(us.encode(a))
    assert obj["assignment"] == {"1": 2, "2": None} and obj["schema"] == "cduuf.gcs_assignment.v1"
    assert us.decode(us.encode(a), us.GcsAssignment) == a
    d = us.GcsDiagnostics(
        t_s=1.0,
        stamp_unix_s=2.0,
        tick=5,
        status="timeout",
        backend="gurobi",
        wall_time_s=0.02,
        solver_time_s=0.015,
        fallback=True,
        fallback_total=3,
        fallback_counts={"timeout": 3},
        stale_usvs=[6],
        lost_uavs=[],
        rejected_samples={"json": 2},
    )
    assert us.decode(us.encode(d)) == d


def test_keys() -> None:
    assert us.usv_state_key("default", 6) == "cduuf/default/usv/6/state"
    assert us.usv_state_selector("x") == "cduuf/x/usv/*/state"
    assert us.gcs_assignment_key("x") == "cduuf/x/gcs/assignment"
    assert us.gcs_diagnostics_key("x") == "cduuf/x/gcs/diagnostics"
    assert us.usv_id_from_key("cduuf/x/usv/12/state") == 12
    assert us.usv_id_from_key("cduuf/x/usv/a/state") is None
    assert us.usv_id_from_key("cduuf/x/gcs/assignment") is None
    for bad in ("a/b", "*", "", "x y", "$x"):
        with pytest.raises(ValueError):
            us.check_fleet(bad)
    with pytest.raises(ValueError):
        us.usv_state_key("x", 0)


finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(
    uid=st.integers(1, 65535),
    t=finite,
    pos=st.tuples(finite, finite, finite),
    feats=st.dictionaries(st.from_regex(r"[a-z_]{1,12}", fullmatch=True), finite, max_size=4),
)
def test_property_round_trip(uid: int, t: float, pos: tuple, feats: dict) -> None:
    s = _state(usv_id=uid, t_s=t, position_enu_m=pos, features=feats)
    assert us.decode_usv_state(us.encode(s)) == s


@settings(max_examples=300, deadline=None)
@given(raw=st.binary(max_size=200) | st.text(max_size=200).map(str.encode))
def test_property_arbitrary_bytes_never_raise_anything_else(raw: bytes) -> None:
    try:
        us.decode_usv_state(raw)
    except us.SchemaError:
        pass
    except msgspec.MsgspecError as exc:  # pragma: no cover - would be a bug
        pytest.fail(f"leaked {exc!r}")


def test_public_api_documented() -> None:
    """Every public function, class and method of the Zenoh-side modules has a docstring."""
    import importlib
    import inspect

    missing = []
    for modname in ("cduuf_mav.usv_schema", "cduuf_mav.zenoh_config", "cduuf_mav.fleet_view", "sitl.usv",
                    "bridge.usv_bridge"):
        mod = importlib.import_module(modname)
        assert mod.__doc__, modname
        for name, obj in vars(mod).items():
            if name.startswith("_") or getattr(obj, "__module__", None) != modname:
                continue
            if inspect.isfunction(obj) or inspect.isclass(obj):
                if not inspect.getdoc(obj):
                    missing.append(f"{modname}.{name}")
            if inspect.isclass(obj):
                for mname, m in vars(obj).items():
                    if not mname.startswith("_") and inspect.isfunction(m) and not inspect.getdoc(m):
                        missing.append(f"{modname}.{name}.{mname}")
    assert not missing, missing
