"""The grid of a sweep: scenarios x seeds x configuration values, and one stable key per run.

``--seeds 0..99`` (inclusive range), ``0,3,7`` or a mix (``0..4,9``); ``--set key=v1,v2`` gives
one configuration key its values (TOML each, as ``cduuf sim --set``: ``1e5``, ``false``,
``literal``; commas inside ``[...]`` or quotes do not split). Every key is checked against the
controller configuration (:class:`cduuf_mav.config.ControllerConfig`) and every combination
loaded once, so a bad key or value fails before any run starts (:class:`GridError`).

A run's key is a digest of its scenario (the whole scenario data, ``duration_s`` included),
seed and settings: the run file ``runs/<key>.json`` of a finished run lets a rerun skip it.
Pure: no files, no processes.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re
import tomllib
from dataclasses import dataclass, field
from typing import Any

import msgspec

from cduuf_mav.scenario import Scenario


class GridError(ValueError):
    """A sweep option that cannot be used (the message names it)."""


Settings = tuple[tuple[str, Any], ...]
"""One combination of ``--set`` values, in the order the keys were given."""


@dataclass(frozen=True)
class RunSpec:
    """One run of the grid: the scenario (data, with any mission-time override applied), the
    seed of its UAV starts and its configuration settings (applied over the scenario's
    ``[controller]`` table)."""

    scenario: Scenario
    seed: int
    settings: Settings = ()
    key: str = field(default="", compare=False)

    @property
    def group(self) -> str:
        """The group the run belongs to: scenario and settings (``paper-sinusoid controller=baseline``)."""
        return group_label(self.scenario.name, self.settings)

    def overrides(self) -> dict[str, Any]:
        """The configuration overrides of the run: the scenario's ``[controller]``, then the settings."""
        return {**self.scenario.controller, **dict(self.settings)}


def group_label(scenario: str, settings: Settings) -> str:
    """``scenario key=value ...`` (the scenario alone without settings)."""
    return " ".join([scenario, *(f"{k}={format_value(v)}" for k, v in settings)])


def format_value(v: Any) -> str:
    """A setting's value as a table cell (TOML-like: true, 1e+05, literal)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return format(v, "g")
    if isinstance(v, list | tuple):
        return "[" + ",".join(format_value(x) for x in v) + "]"
    return str(v)


_RANGE = re.compile(r"^\s*(-?\d+)\s*\.\.\s*(-?\d+)\s*$")


def parse_seeds(text: str) -> tuple[int, ...]:
    """``0..99`` (inclusive), ``0,3,7`` or a mix such as ``0..4,9``; duplicates dropped, order
    kept. Raises GridError on anything else or on an empty or descending range."""
    out: list[int] = []
    for part in text.split(","):
        if not part.strip():
            raise GridError(f"--seeds {text!r}: empty item")
        m = _RANGE.match(part)
        if m:
            lo, hi = int(m.group(1)), int(m.group(2))
            if hi < lo:
                raise GridError(f"--seeds {text!r}: range {part.strip()} is descending")
            out.extend(range(lo, hi + 1))
            continue
        try:
            out.append(int(part))
        except ValueError:
            raise GridError(f"--seeds {text!r}: {part.strip()!r} is not a seed or a range A..B") from None
    return tuple(dict.fromkeys(out))


def split_values(text: str) -> list[str]:
    """``v1,v2`` split on the commas outside brackets and quotes."""
    parts: list[str] = []
    cur: list[str] = []
    depth, quote = 0, ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur))
    return [p.strip() for p in parts]


def _toml_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def config_keys() -> tuple[str, ...]:
    """The keys ``--set`` accepts: the controller configuration's fields."""
    from cduuf_mav.config import ControllerConfig

    return tuple(f.name for f in msgspec.structs.fields(ControllerConfig))


def parse_set_values(items: list[str]) -> list[tuple[str, list[Any]]]:
    """``["key=v1,v2", ...]`` -> ``[(key, [v1, v2]), ...]`` in the order given. Raises GridError
    for an item without ``=``, an unknown key (naming the known ones), a key given twice or an
    empty value."""
    known = config_keys()
    out: list[tuple[str, list[Any]]] = []
    for item in items:
        key, sep, values = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise GridError(f"--set {item!r}: expected key=value[,value...]")
        if key not in known:
            raise GridError(f"--set {item!r}: unknown configuration key {key!r}; known keys: {', '.join(known)}")
        if any(k == key for k, _ in out):
            raise GridError(f"--set {key}: given twice (list every value in one --set {key}=v1,v2)")
        vals = split_values(values)
        if any(not v for v in vals):
            raise GridError(f"--set {item!r}: empty value")
        parsed: dict[str, Any] = {}  # duplicates dropped (values may be lists: keyed by their JSON)
        for v in vals:
            x = _toml_value(v)
            parsed.setdefault(json.dumps(x, sort_keys=True, default=str), x)
        out.append((key, list(parsed.values())))
    return out


def combinations(sets: list[tuple[str, list[Any]]]) -> list[Settings]:
    """Every combination of the ``--set`` values (the first key varies slowest); ``[()]`` for none."""
    if not sets:
        return [()]
    keys = [k for k, _ in sets]
    return [tuple(zip(keys, combo)) for combo in itertools.product(*(v for _, v in sets))]


def scenario_digest(scenario: Scenario) -> str:
    """A digest of the scenario's data (any change to it makes new run keys)."""
    return hashlib.sha256(msgspec.json.encode(scenario)).hexdigest()[:16]


def run_key(scenario: Scenario, seed: int, settings: Settings) -> str:
    """The stable key of one run (hex): scenario name and data, seed, settings (in key order)."""
    doc = {"scenario": scenario.name, "data": scenario_digest(scenario), "seed": int(seed),
           "settings": sorted([k, v] for k, v in settings)}
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def build_grid(scenarios: list[Scenario], seeds: tuple[int, ...], sets: list[tuple[str, list[Any]]]) -> list[RunSpec]:
    """Every run, scenario-major then settings then seed; each combination's configuration is
    loaded once (GridError naming the scenario and settings when it is invalid)."""
    from cduuf_mav.config import ConfigError, load_config

    if not seeds:
        raise GridError("--seeds: no seed")
    runs: list[RunSpec] = []
    for sc in scenarios:
        for settings in combinations(sets):
            try:
                load_config(overrides={**sc.controller, **dict(settings)})
            except ConfigError as exc:
                raise GridError(f"{group_label(sc.name, settings)}: {exc}") from None
            for seed in seeds:
                runs.append(RunSpec(sc, int(seed), settings, run_key(sc, seed, settings)))
    return runs
