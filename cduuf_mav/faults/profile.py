"""Fault profiles: what ``cduuf up --faults FILE`` does to the links and processes of a run (TOML).

A profile names, per link kind (``mavlink``: every UAV's UDP link; ``zenoh``: the USV emulator's
TCP connection to the ground station) and optionally per direction (``to_gcs``: from the
emulator to the ground station; ``from_gcs``: back) and per UAV (``[mavlink.uav.3]``), the
impairments of :class:`Impairment`, and a list of process faults (``[[process]]``). Every
error names the field (``mavlink.to_gcs.loss: must be a number in [0, 1], got 1.5``). The
schema, the model behind each field and what a userspace proxy can and cannot imitate are in
docs/faults.md.

Precedence for one link direction: ``[mavlink]`` < ``[mavlink.to_gcs]`` < ``[mavlink.uav.3]``
< ``[mavlink.uav.3.to_gcs]`` (a key set later wins; ``blackouts`` is replaced, not merged).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from cduuf_mav import tomlfile

Direction = Literal["to_gcs", "from_gcs"]
DIRECTIONS: tuple[Direction, ...] = ("to_gcs", "from_gcs")
LINK_KINDS = ("mavlink", "zenoh")
PROCESS_TARGETS = ("gcs", "sitl", "usv")
PROCESS_ACTIONS = ("stop", "kill", "restart")

_COMMON_KEYS = ("loss", "delay_ms", "jitter_ms", "jitter", "blackouts")
_MAVLINK_KEYS = (*_COMMON_KEYS, "duplicate", "reorder", "reorder_ms", "fifo")
_ZENOH_KEYS = (*_COMMON_KEYS, "rto_ms", "max_backoffs", "fifo")  # fifo: the UDP path (TCP is in order)


class ProfileError(ValueError):
    """A fault profile that cannot be used; the message names the field."""


@dataclass(frozen=True)
class Impairment:
    """What happens to the datagrams (MAVLink) or chunks (Zenoh) of one link direction.

    ``loss``: probability a datagram is dropped (MAVLink) or that a chunk's first transmission is
    lost, stalling the stream for a retransmission timeout (Zenoh, TCP). ``delay_ms`` + jitter:
    one-way delay added per datagram/chunk; ``jitter`` is ``"normal"`` (``jitter_ms`` = sigma,
    clipped at +-3 sigma) or ``"uniform"`` (+-``jitter_ms``); the total is clipped at 0.
    ``duplicate``: probability a second copy is sent (its own jitter draw). ``reorder``:
    probability a datagram is held ``reorder_ms`` longer than its delay, so later ones overtake
    it. ``fifo``: release datagrams in arrival order whatever their jitter (default: by release
    time, so jitter larger than the spacing reorders). ``blackouts``: [start, end) windows (s,
    the profile's clock) in which nothing gets through. ``rto_ms``: TCP's initial retransmission
    timeout (Linux: 200 ms), doubled on each consecutive loss of the same chunk, at most
    ``max_backoffs`` times.
    """

    loss: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    jitter: Literal["normal", "uniform"] = "normal"
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_ms: float = 10.0
    fifo: bool = False
    blackouts: tuple[tuple[float, float], ...] = ()
    rto_ms: float = 200.0
    max_backoffs: int = 6

    @property
    def active(self) -> bool:
        """Anything to do at all (a transparent link otherwise)."""
        return bool(self.loss or self.delay_ms or self.jitter_ms or self.duplicate or self.reorder or self.blackouts)

    def describe(self) -> str:
        """A short human line, e.g. ``loss 20%, delay 50+-12 ms (normal)``."""
        parts = []
        if self.loss:
            parts.append(f"loss {100 * self.loss:g}%")
        if self.delay_ms or self.jitter_ms:
            parts.append(f"delay {self.delay_ms:g}+-{self.jitter_ms:g} ms ({self.jitter})" if self.jitter_ms
                         else f"delay {self.delay_ms:g} ms")
        if self.duplicate:
            parts.append(f"duplicate {100 * self.duplicate:g}%")
        if self.reorder:
            parts.append(f"reorder {100 * self.reorder:g}% by {self.reorder_ms:g} ms")
        if self.blackouts:
            parts.append("blackouts " + ", ".join(f"[{a:g}, {b:g})" for a, b in self.blackouts))
        return ", ".join(parts) or "none"


@dataclass(frozen=True)
class ProcessFault:
    """``target`` (gcs, sitl, usv) gets ``action`` at ``at_s`` (the profile's clock): ``stop``
    (SIGSTOP to its process group, SIGCONT after ``for_s``), ``kill`` (SIGKILL), ``restart``
    (usv only: SIGKILL, then the same command again after ``for_s``, same mission epoch)."""

    target: Literal["gcs", "sitl", "usv"]
    action: Literal["stop", "kill", "restart"]
    at_s: float
    for_s: float = 0.0


@dataclass(frozen=True)
class FaultProfile:
    """A whole profile (see the module docstring). ``clock``: the time base of ``blackouts`` and
    ``at_s``: ``"mission"`` (mission time: 0 when the USV emulators start; before that nothing
    is time-triggered) or ``"start"`` (seconds since ``cduuf up`` started the proxies)."""

    name: str = "none"
    seed: int = 0
    clock: Literal["mission", "start"] = "mission"
    mavlink: Mapping[str, Any] = field(default_factory=dict)
    zenoh: Mapping[str, Any] = field(default_factory=dict)
    process: tuple[ProcessFault, ...] = ()
    description: str = ""

    def impairment(self, kind: str, direction: Direction, uav: int | None = None) -> Impairment:
        """The resolved impairment of one link direction (``uav``: 1-based id, MAVLink only)."""
        if kind not in LINK_KINDS or direction not in DIRECTIONS:
            raise ValueError(f"unknown link {kind}.{direction}")
        table = self.mavlink if kind == "mavlink" else self.zenoh
        layers = [table.get("base", {}), table.get(direction, {})]
        if uav is not None:
            per = table.get("uav", {}).get(int(uav), {})
            layers += [per.get("base", {}), per.get(direction, {})]
        merged: dict[str, Any] = {}
        for layer in layers:
            merged.update(layer)
        return replace(Impairment(), **merged)

    def with_seed(self, seed: int) -> FaultProfile:
        return replace(self, seed=int(seed))

    def describe(self) -> str:
        """One line per impaired link direction and process fault."""
        lines = []
        for kind in LINK_KINDS:
            for d in DIRECTIONS:
                imp = self.impairment(kind, d)
                if imp.active:
                    lines.append(f"{kind} {d}: {imp.describe()}")
            per = (self.mavlink.get("uav", {}) if kind == "mavlink" else {})
            for u in sorted(per):
                for d in DIRECTIONS:
                    lines.append(f"mavlink uav {u} {d}: {self.impairment('mavlink', d, u).describe()}")
        for p in self.process:
            lines.append(f"process {p.target}: {p.action} at {p.at_s:g} s" + (f" for {p.for_s:g} s" if p.for_s else ""))
        return "\n".join(lines) or "no faults"


# ---- validation --------------------------------------------------------------------------------
def _num(path: str, v: Any, lo: float = 0.0, hi: float = math.inf) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or not lo <= v <= hi:
        rng = f"in [{lo:g}, {hi:g}]" if math.isfinite(hi) else f">= {lo:g}"
        raise ProfileError(f"{path}: must be a finite number {rng}, got {v!r}")
    return float(v)


def _blackouts(path: str, v: Any) -> tuple[tuple[float, float], ...]:
    if not isinstance(v, list):
        raise ProfileError(f"{path}: must be a list of [t_start_s, t_end_s] pairs, got {v!r}")
    out = []
    for k, w in enumerate(v):
        if not isinstance(w, list) or len(w) != 2:
            raise ProfileError(f"{path}[{k}]: must be a pair [t_start_s, t_end_s], got {w!r}")
        a = _num(f"{path}[{k}][0]", w[0], -1e9, 1e9)
        b = _num(f"{path}[{k}][1]", w[1], -1e9, 1e9)
        if not b > a:
            raise ProfileError(f"{path}[{k}]: t_end_s must be > t_start_s, got {w!r}")
        out.append((a, b))
    return tuple(sorted(out))


def _impairment_fields(path: str, kind: str, t: Mapping[str, Any]) -> dict[str, Any]:
    allowed = _MAVLINK_KEYS if kind == "mavlink" else _ZENOH_KEYS
    out: dict[str, Any] = {}
    for key, v in t.items():
        p = f"{path}.{key}"
        if key not in allowed:
            if kind == "zenoh" and key in ("duplicate", "reorder", "reorder_ms"):
                raise ProfileError(f"{p}: not for zenoh: TCP delivers every byte once and in order "
                                   "(model loss as loss, a retransmission stall)")
            raise ProfileError(f"{p}: unknown key (allowed: {', '.join(allowed)})")
        if key in ("loss", "duplicate", "reorder"):
            out[key] = _num(p, v, 0.0, 1.0)
        elif key in ("delay_ms", "jitter_ms", "reorder_ms"):
            out[key] = _num(p, v, 0.0, 60_000.0)
        elif key == "rto_ms":
            out[key] = _num(p, v, 1.0, 60_000.0)
        elif key == "max_backoffs":
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 16:
                raise ProfileError(f"{p}: must be an integer in [0, 16], got {v!r}")
            out[key] = int(v)
        elif key == "jitter":
            if v not in ("normal", "uniform"):
                raise ProfileError(f"{p}: must be \"normal\" or \"uniform\", got {v!r}")
            out[key] = v
        elif key == "fifo":
            if not isinstance(v, bool):
                raise ProfileError(f"{p}: must be true or false, got {v!r}")
            out[key] = v
        elif key == "blackouts":
            out[key] = _blackouts(p, v)
    if out.get("loss", 0.0) >= 1.0 and kind == "zenoh":
        raise ProfileError(f"{path}.loss: must be < 1 for zenoh (a chunk lost forever is a blackout: use blackouts)")
    return out


def _link_table(kind: str, t: Any) -> dict[str, Any]:
    if not isinstance(t, dict):
        raise ProfileError(f"{kind}: must be a table, got {t!r}")
    flat = {k: v for k, v in t.items() if k not in (*DIRECTIONS, "uav")}
    out: dict[str, Any] = {"base": _impairment_fields(kind, kind, flat)}
    for d in DIRECTIONS:
        if d in t:
            if not isinstance(t[d], dict):
                raise ProfileError(f"{kind}.{d}: must be a table, got {t[d]!r}")
            out[d] = _impairment_fields(f"{kind}.{d}", kind, t[d])
    if "uav" in t:
        if kind != "mavlink":
            raise ProfileError(f"{kind}.uav: per-UAV tables are for mavlink only")
        if not isinstance(t["uav"], dict):
            raise ProfileError(f"{kind}.uav: must be a table of UAV ids, got {t['uav']!r}")
        per: dict[int, dict[str, Any]] = {}
        for uid, sub in t["uav"].items():
            p = f"{kind}.uav.{uid}"
            try:
                u = int(uid)
            except ValueError:
                raise ProfileError(f"{p}: the key must be a 1-based UAV id") from None
            if not 1 <= u <= 254 or not isinstance(sub, dict):
                raise ProfileError(f"{p}: must be a table under a UAV id in 1..254")
            entry = {"base": _impairment_fields(p, kind, {k: v for k, v in sub.items() if k not in DIRECTIONS})}
            for d in DIRECTIONS:
                if d in sub:
                    if not isinstance(sub[d], dict):
                        raise ProfileError(f"{p}.{d}: must be a table, got {sub[d]!r}")
                    entry[d] = _impairment_fields(f"{p}.{d}", kind, sub[d])
            per[u] = entry
        out["uav"] = per
    return out


def _process(k: int, t: Any) -> ProcessFault:
    p = f"process[{k}]"
    if not isinstance(t, dict):
        raise ProfileError(f"{p}: must be a table {{target, action, at_s[, for_s]}}, got {t!r}")
    for key in t:
        if key not in ("target", "action", "at_s", "for_s"):
            raise ProfileError(f"{p}.{key}: unknown key (allowed: target, action, at_s, for_s)")
    for key in ("target", "action", "at_s"):
        if key not in t:
            raise ProfileError(f"{p}.{key}: missing")
    if t["target"] not in PROCESS_TARGETS:
        raise ProfileError(f"{p}.target: must be one of {', '.join(PROCESS_TARGETS)}, got {t['target']!r}")
    if t["action"] not in PROCESS_ACTIONS:
        raise ProfileError(f"{p}.action: must be one of {', '.join(PROCESS_ACTIONS)}, got {t['action']!r}")
    at = _num(f"{p}.at_s", t["at_s"], 0.0, 1e6)
    for_s = _num(f"{p}.for_s", t.get("for_s", 0.0), 0.0, 1e6)
    if t["action"] == "stop" and not for_s > 0:
        raise ProfileError(f"{p}.for_s: a stop needs for_s > 0 (how long the process stays stopped)")
    if t["action"] == "kill" and "for_s" in t:
        raise ProfileError(f"{p}.for_s: not for kill (use action = \"restart\" to bring it back)")
    if t["action"] == "restart" and t["target"] != "usv":
        raise ProfileError(f"{p}.action: restart is for target = \"usv\" only (the UAV emulators would restart "
                           "from the scenario's starts; the ground station owns the run)")
    return ProcessFault(t["target"], t["action"], at, for_s)


def profile_from_dict(data: Mapping[str, Any], name: str = "profile") -> FaultProfile:
    """Validate a parsed TOML document; raises ProfileError naming the field."""
    for key in data:
        if key not in ("seed", "clock", "description", "mavlink", "zenoh", "process"):
            raise ProfileError(f"{key}: unknown key (allowed: seed, clock, description, mavlink, zenoh, process)")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise ProfileError(f"seed: must be an integer >= 0, got {seed!r}")
    clock = data.get("clock", "mission")
    if clock not in ("mission", "start"):
        raise ProfileError(f"clock: must be \"mission\" or \"start\", got {clock!r}")
    desc = data.get("description", "")
    if not isinstance(desc, str):
        raise ProfileError(f"description: must be a string, got {desc!r}")
    proc = data.get("process", [])
    if not isinstance(proc, list):
        raise ProfileError(f"process: must be an array of tables ([[process]]), got {proc!r}")
    return FaultProfile(
        name=name, seed=int(seed), clock=clock, description=desc,
        mavlink=_link_table("mavlink", data.get("mavlink", {})),
        zenoh=_link_table("zenoh", data.get("zenoh", {})),
        process=tuple(_process(k, t) for k, t in enumerate(proc)),
    )


def profiles_dir() -> Path:
    """The packaged profiles (``cduuf_mav/faults/profiles/*.toml``, the bench's conditions)."""
    return Path(__file__).with_name("profiles")


def load_profile(name_or_path: str | Path) -> FaultProfile:
    """A profile from a ``.toml`` file, or a packaged profile by name (``loss20-delay50``).
    Raises ProfileError (file missing, bad TOML, bad field)."""
    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        p = profiles_dir() / f"{name_or_path}.toml"
    try:
        text = p.read_text()
    except OSError as exc:
        packaged = ", ".join(sorted(q.stem for q in profiles_dir().glob("*.toml")))
        raise ProfileError(f"cannot read fault profile {name_or_path}: {exc.strerror or exc} "
                           f"(packaged profiles: {packaged})") from None
    data = tomlfile.parse_toml(text, p, ProfileError)
    try:
        return profile_from_dict(data, name=p.stem)
    except ProfileError as exc:
        raise ProfileError(f"{p}: {exc}") from None
