"""Helpers shared by the subcommands: ``--set key=value`` overrides (signals, exit codes and
logging are the skeleton's: :mod:`cduuf_mav.commands.skeleton`)."""

from __future__ import annotations

import tomllib
from typing import Any


def parse_set(items: list[str]) -> dict[str, Any]:
    """``["key=value", ...]`` -> configuration overrides; values are TOML (``kappa=1e7``,
    ``cbf_enabled=false``), a bare word is a string (``profile=literal``). Raises ValueError
    naming the item when it has no ``=`` or no key."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--set {item!r}: expected key=value")
        try:
            out[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = value
    return out
