"""One TOML loader and one error style for every input file (scenario, controller
configuration, replay mapping, fault profile).

An error names the file first, then the field, then what is wrong:
``my-scenario.toml: uavs[2].accel_limit_mps2: must be > 0``. Array entries are counted from
1, as the paper counts UAVs and USVs (``uavs[1]`` is UAV 1), in the loader's own checks and in
msgspec's messages alike (msgspec counts from 0; :func:`describe_validation` renumbers).
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any, TypeVar

import msgspec

T = TypeVar("T")
E = TypeVar("E", bound=Exception)

_AT = re.compile(r"^(?P<msg>.*?) - at `\$(?P<path>[^`]*)`$", re.S)
_INDEX = re.compile(r"\[(\d+)\]")


def field_path(msgspec_path: str) -> str:
    """msgspec's ``$.uavs[0].features`` -> ``uavs[1].features`` (entries counted from 1)."""
    p = msgspec_path[1:] if msgspec_path.startswith("$") else msgspec_path
    p = p.lstrip(".")
    return _INDEX.sub(lambda m: f"[{int(m.group(1)) + 1}]", p).replace("[...]", "")


def describe_validation(exc: msgspec.ValidationError) -> str:
    """``FIELD: problem`` (or the problem alone at the top level) from a msgspec error."""
    text = str(exc)
    m = _AT.match(text)
    if m is None:
        return text
    path = field_path(m.group("path"))
    return f"{path}: {m.group('msg')}" if path else m.group("msg")


def read_toml(path: str | Path, error: type[E], what: str = "file") -> dict[str, Any]:
    """The TOML table in ``path``; raises ``error("PATH: ...")`` when it is missing, unreadable
    or not TOML (``what`` names the kind of file in the missing-file message)."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise error(f"{p}: no such {what}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{p}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    return parse_toml(text, p, error)


def parse_toml(text: str, label: str | Path, error: type[E]) -> dict[str, Any]:
    """``text`` parsed as TOML; raises ``error("LABEL: not valid TOML: ...")``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{label}: not valid TOML: {exc}") from None


def convert(raw: Any, type_: type[T], label: str | Path, error: type[E]) -> T:
    """``raw`` as ``type_`` (msgspec); raises ``error("LABEL: FIELD: problem")``, entries from 1."""
    try:
        return msgspec.convert(raw, type_)
    except msgspec.ValidationError as exc:
        raise error(f"{label}: {describe_validation(exc)}") from None


def load(path: str | Path, type_: type[T], error: type[E], what: str = "file") -> T:
    """Read ``path`` and convert its table to ``type_`` (:func:`read_toml`, :func:`convert`)."""
    return convert(read_toml(path, error, what), type_, Path(path), error)
