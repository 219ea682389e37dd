"""One recording = one folder: ``manifest.json``, ``mavlink.tlog`` and ``fleet.mcap``.

``manifest.json`` (UTF-8 JSON, documented in ``docs/recording.md``) names the scenario, the
controller configuration, the feature rules, package versions, start/end time and the files.
It is written when the recording starts (``status`` ``recording``) and rewritten on close
(``status`` ``closed``, with counts), so a recording whose writer died shows ``recording``.
Non-finite configuration numbers are stored as the strings ``"inf"``, ``"-inf"``, ``"nan"``.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata as _md
from pathlib import Path
from typing import Any

from cduuf_mav.fleet import FeatureRule

FORMAT = "cduuf-recording"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
TLOG = "mavlink.tlog"
MCAP = "fleet.mcap"

_PACKAGES = ("cduuf-mav", "numpy", "scipy", "pymavlink", "mcap", "msgspec", "gurobipy", "pyscipopt", "cvxpy",
             "eclipse-zenoh", "mavsdk")


class RecordingError(ValueError):
    """A recording folder that cannot be used; the message names the file and what is wrong."""


def jsonable(o: Any) -> Any:
    """``o`` with tuples as lists and non-finite floats as the strings inf/-inf/nan."""
    if isinstance(o, float) and not math.isfinite(o):
        return "nan" if math.isnan(o) else ("inf" if o > 0 else "-inf")
    if isinstance(o, Mapping):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if hasattr(o, "item") and callable(o.item):  # numpy scalar
        return jsonable(o.item())
    return o


def unjsonable(o: Any) -> Any:
    """Inverse of :func:`jsonable` for numbers (tuples stay lists)."""
    if isinstance(o, str) and o in ("inf", "-inf", "nan"):
        return float(o)
    if isinstance(o, dict):
        return {k: unjsonable(v) for k, v in o.items()}
    if isinstance(o, list):
        return [unjsonable(v) for v in o]
    return o


def config_dict(config: Any) -> dict[str, Any]:
    """A controller configuration (msgspec Struct, dataclass or mapping) as a plain dict."""
    if config is None:
        return {}
    if isinstance(config, Mapping):
        return dict(config)
    try:
        import msgspec

        return dict(msgspec.to_builtins(config))
    except Exception:  # noqa: BLE001
        return dict(getattr(config, "__dict__", {}))


def versions() -> dict[str, str]:
    """Versions of python, the platform, the relevant packages and (when available) the git commit."""
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in _PACKAGES:
        try:
            out[name] = _md.version(name)
        except _md.PackageNotFoundError:
            pass
    try:
        here = Path(__file__).resolve().parent
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=2)
        if commit.returncode == 0:
            out["git_commit"] = commit.stdout.strip()
            dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                                   capture_output=True, text=True, timeout=2)
            out["git_dirty"] = "yes" if dirty.stdout.strip() else "no"
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def utc_iso(t_unix_s: float) -> str:
    return datetime.fromtimestamp(t_unix_s, tz=UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


@dataclass
class Manifest:
    """The parsed ``manifest.json`` of a recording."""

    folder: Path
    scenario: str
    start_unix_s: float
    config: dict[str, Any]
    feature_rules: tuple[FeatureRule, ...]
    versions: dict[str, str] = field(default_factory=dict)
    status: str = "closed"
    source: str = ""
    tlog: str = TLOG
    mcap: str = MCAP
    end_unix_s: float | None = None
    stats: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def tlog_path(self) -> Path:
        return self.folder / self.tlog

    @property
    def mcap_path(self) -> Path:
        return self.folder / self.mcap

    def to_json(self) -> dict[str, Any]:
        return jsonable({
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "scenario": self.scenario,
            "source": self.source,
            "status": self.status,
            "start_time_utc": utc_iso(self.start_unix_s),
            "start_unix_s": self.start_unix_s,
            "end_time_utc": None if self.end_unix_s is None else utc_iso(self.end_unix_s),
            "end_unix_s": self.end_unix_s,
            "files": {"tlog": self.tlog, "mcap": self.mcap},
            "feature_rules": [{"name": r.name, "rule": r.rule} for r in self.feature_rules],
            "config": self.config,
            "versions": self.versions,
            "stats": self.stats,
            "extra": self.extra,
        })


def write_manifest(m: Manifest) -> Path:
    """Write ``manifest.json`` atomically (temp file + rename)."""
    path = m.folder / MANIFEST
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(m.to_json(), indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)
    return path


def read_manifest(folder: str | Path) -> Manifest:
    """Parse a recording folder's ``manifest.json`` (``folder`` may also be the manifest path)."""
    f = Path(folder)
    if f.name == MANIFEST:
        f = f.parent
    path = f / MANIFEST
    if not f.is_dir():
        raise RecordingError(f"{f}: not a recording folder (no such directory)")
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise RecordingError(f"{f}: not a recording folder ({MANIFEST} missing)") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise RecordingError(f"{path}: not a {FORMAT} manifest (format = {raw.get('format') if isinstance(raw, dict) else None!r})")
    if int(raw.get("format_version", 0)) > FORMAT_VERSION:
        raise RecordingError(f"{path}: format_version {raw['format_version']} is newer than this reader ({FORMAT_VERSION})")
    try:
        rules = tuple(FeatureRule(r["name"], r.get("rule", "ge")) for r in raw.get("feature_rules", []))
        files = raw.get("files", {})
        return Manifest(
            folder=f,
            scenario=str(raw.get("scenario", "")),
            start_unix_s=float(raw["start_unix_s"]),
            config=unjsonable(raw.get("config", {})),
            feature_rules=rules,
            versions=dict(raw.get("versions", {})),
            status=str(raw.get("status", "")),
            source=str(raw.get("source", "")),
            tlog=str(files.get("tlog", TLOG)),
            mcap=str(files.get("mcap", MCAP)),
            end_unix_s=None if raw.get("end_unix_s") is None else float(raw["end_unix_s"]),
            stats=dict(raw.get("stats", {})),
            extra=dict(raw.get("extra", {})),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordingError(f"{path}: malformed field: {exc}") from exc
