"""Ground truth: the emulators' own record of where every vehicle really was, and what it says.

``cduuf sitl --truth FILE`` writes every UAV's true position (the integrator's state, not the
noisy, delayed telemetry) at its own rate (default 50 Hz) from its one physics clock, one row
for all UAVs; ``cduuf usv --truth FILE`` writes every USV's path position at its publishing rate,
silent ones included. Format (CSV, one header line)::

    t_unix_s,t_src_s,uav1_x,uav1_y,uav1_z,uav2_x,...     (usv<j>_... in the USV file)

``t_unix_s`` is the wall time of the state (Unix s; the UAV emulator maps its monotonic physics
time onto the wall clock once, at start), ``t_src_s`` the writer's own time (the UAV emulator's
vehicle time, the USVs' mission time), positions ENU m about the scenario's datum. The writer
flushes at least every second, so a process killed with SIGKILL loses at most the last second;
a truncated last line is skipped on reading, and a header repeated by a restarted writer
(files are opened for appending) is skipped too.

:func:`separation_report` computes, from the UAV file alone (one clock), the minimum
inter-UAV distance in a mission-time window, when and between which pair, and how many
samples (and how long) were below D_min: ``cduuf up`` judges the run's safety on it.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

log = logging.getLogger(__name__)

FLUSH_EVERY_S = 1.0


class TruthWriter:
    """Appends truth rows to ``path`` (see the module docstring); ``prefix`` ``uav`` or ``usv``,
    ``ids`` the 1-based vehicle ids in column order. Never raises after opening: a failed write
    is logged once and the writer stops."""

    def __init__(self, path: str | Path, ids: Sequence[int], prefix: str = "uav", flush_s: float = FLUSH_EVERY_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.path = Path(path)
        self.ids = tuple(int(i) for i in ids)
        self.n = len(self.ids)
        self.flush_s = flush_s
        self._clock = clock
        self.rows = 0
        self.failed = False
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[str] | None = open(self.path, "a", buffering=1 << 16)  # noqa: SIM115 - closed in close()
        if self._fh.tell() > 0 and not _ends_with_newline(self.path):
            self._fh.write("\n")  # a predecessor killed mid-line: keep its cut line apart (skipped on reading)
        if self._fh.tell() == 0:
            cols = ["t_unix_s", "t_src_s"] + [f"{prefix}{i}_{c}" for i in self.ids for c in "xyz"]
            self._fh.write(",".join(cols) + "\n")
        self._fh.flush()
        self._last_flush = clock()

    def write(self, t_unix_s: float, t_src_s: float, positions: Sequence[Sequence[float] | np.ndarray]) -> None:
        """One row: ``positions`` in ``ids`` order, ENU m."""
        fh = self._fh
        if fh is None:
            return
        try:
            fh.write(f"{t_unix_s:.6f},{t_src_s:.6f}," + ",".join(f"{p[0]:.4f},{p[1]:.4f},{p[2]:.4f}" for p in positions) + "\n")
            self.rows += 1
            now = self._clock()
            if now - self._last_flush >= self.flush_s:
                fh.flush()
                self._last_flush = now
        except (OSError, ValueError) as exc:
            log.error("truth file %s: write failed (%s); no more truth rows", self.path, exc)
            self.failed = True
            self.close()

    def flush(self) -> None:
        if self._fh is not None:
            try:
                self._fh.flush()
            except OSError:
                pass

    def close(self) -> None:
        fh, self._fh = self._fh, None
        if fh is not None:
            try:
                fh.close()
            except OSError:
                pass


def _ends_with_newline(path: Path) -> bool:
    with path.open("rb") as fh:
        fh.seek(-1, 2)
        return fh.read(1) == b"\n"


@dataclass
class Truth:
    """A truth file read back: ``t_unix_s`` (T,), ``t_src_s`` (T,), ``ids``, ``position_enu_m`` (T, n, 3)."""

    t_unix_s: np.ndarray
    t_src_s: np.ndarray
    ids: tuple[int, ...]
    position_enu_m: np.ndarray
    skipped_lines: int = 0

    def __len__(self) -> int:
        return len(self.t_unix_s)


def read_truth(path: str | Path) -> Truth:
    """Read a truth file (module docstring); raises ValueError if it has no header."""
    path = Path(path)
    with path.open(newline="") as fh:
        lines = fh.read().splitlines()
    if not lines or not lines[0].startswith("t_unix_s,t_src_s"):
        raise ValueError(f"{path}: not a truth file (no t_unix_s,t_src_s header)")
    header = lines[0].split(",")
    ids: list[int] = []
    for c in header[2::3]:
        name = c.rsplit("_", 1)[0]
        ids.append(int(name[3:]))
    width = len(header)
    rows = []
    skipped = 0
    for ln in lines[1:]:
        if ln == lines[0]:
            continue  # a restarted writer's header
        parts = ln.split(",")
        if len(parts) != width:
            skipped += 1
            continue
        try:
            rows.append([float(x) for x in parts])
        except ValueError:
            skipped += 1
    a = np.array(rows, dtype=float).reshape(-1, width)
    order = np.argsort(a[:, 0], kind="stable")
    a = a[order]
    n = len(ids)
    return Truth(a[:, 0], a[:, 1], tuple(ids), a[:, 2:].reshape(-1, n, 3), skipped)


def separation_report(truth: Truth, d_min_m: float, epoch_unix_s: float | None = None,
                      window_s: tuple[float, float] | None = None) -> dict[str, Any]:
    """The minimum inter-UAV distance on the truth. ``epoch_unix_s``: mission time 0 (times are
    reported in mission time when given, else in Unix time); ``window_s``: the mission-time
    window judged (both ends included; None: every sample). Keys: ``samples``,
    ``min_distance_m``, ``t_s``, ``pair``, ``samples_below_d_min``, ``time_below_d_min_s`` (the
    samples below, each counted for its interval to the next sample), ``first_below_d_min``
    ({t_s, pair, distance_m} or None), ``rate_hz`` (median sample rate), ``window_s``."""
    off = 0.0 if epoch_unix_s is None else float(epoch_unix_s)
    t = truth.t_unix_s - off
    q = truth.position_enu_m
    if window_s is not None:
        keep = (t >= window_s[0]) & (t <= window_s[1])
        t, q = t[keep], q[keep]
    out: dict[str, Any] = {"samples": int(len(t)), "d_min_m": d_min_m,
                           "window_s": None if window_s is None else [float(window_s[0]), float(window_s[1])],
                           "time_base": "mission" if epoch_unix_s is not None else "unix"}
    n = q.shape[1] if q.ndim == 3 else 0
    pairs = list(itertools.combinations(range(n), 2))
    if len(t) == 0 or not pairs:
        out.update(min_distance_m=None, t_s=None, pair=None, samples_below_d_min=0, time_below_d_min_s=0.0,
                   first_below_d_min=None, rate_hz=None)
        return out
    a = np.array([p[0] for p in pairs])
    b = np.array([p[1] for p in pairs])
    dist = np.linalg.norm(q[:, a] - q[:, b], axis=2)  # (T, n_pairs)
    k, m = (int(x) for x in np.unravel_index(int(np.argmin(dist)), dist.shape))
    ids = truth.ids
    below_rows = np.flatnonzero((dist < d_min_m).any(axis=1))
    dt = np.diff(t, append=t[-1])
    first = None
    if len(below_rows):
        k0 = int(below_rows[0])
        m0 = int(np.argmin(dist[k0]))
        first = {"t_s": float(t[k0]), "pair": [ids[a[m0]], ids[b[m0]]], "distance_m": float(dist[k0, m0])}
    out.update(
        min_distance_m=float(dist[k, m]), t_s=float(t[k]), pair=[ids[a[m]], ids[b[m]]],
        samples_below_d_min=int(len(below_rows)), time_below_d_min_s=float(dt[below_rows].sum()),
        first_below_d_min=first,
        rate_hz=float(1.0 / np.median(np.diff(t))) if len(t) > 1 and np.median(np.diff(t)) > 0 else None,
    )
    return out


def touchdown_errors(uav: Truth, usv: Truth, touchdowns: dict[int, tuple[int, float]],
                     epoch_unix_s: float) -> dict[str, float | None]:
    """Per touched-down UAV, its true 3D distance (m) to its USV at the touchdown's mission time
    (USV positions interpolated linearly onto that time; None when either file does not cover it)."""
    out: dict[str, float | None] = {}
    tu = uav.t_unix_s - epoch_unix_s
    tv = usv.t_unix_s - epoch_unix_s
    for u, (v, t) in sorted(touchdowns.items()):
        if u not in uav.ids or v not in usv.ids or not len(tu) or not len(tv) or not (tu[0] <= t <= tu[-1]) \
                or not (tv[0] <= t <= tv[-1]):
            out[str(u)] = None
            continue
        i, j = uav.ids.index(u), usv.ids.index(v)
        pu = [float(np.interp(t, tu, uav.position_enu_m[:, i, c])) for c in range(3)]
        pv = [float(np.interp(t, tv, usv.position_enu_m[:, j, c])) for c in range(3)]
        out[str(u)] = float(math.dist(pu, pv))
    return out


def sea_contacts(uav: Truth, usv: Truth, epoch_unix_s: float, window_s: tuple[float, float] | None = None,
                 contact_m: float = 0.02, deck_radius_m: float = 1.0) -> list[dict[str, Any]]:
    """Every time a UAV came down to the sea surface (ENU z <= ``contact_m`` after a sample above
    it) more than ``deck_radius_m`` horizontally from every USV (USV positions interpolated onto
    the UAV's samples), within the mission window (s) if given: ``{uav, t_s, distance_m}``
    (mission time, distance to the nearest USV, m), the form of cduuf_mav/altitude.py."""
    tu = uav.t_unix_s - epoch_unix_s
    tv = usv.t_unix_s - epoch_unix_s
    if not len(tu) or not len(tv):
        return []
    keep = np.ones(len(tu), dtype=bool) if window_s is None else (tu >= window_s[0]) & (tu <= window_s[1])
    t = tu[keep]
    q = uav.position_enu_m[keep]
    eta = np.stack([np.stack([np.interp(t, tv, usv.position_enu_m[:, j, c]) for c in range(3)], axis=-1)
                    for j in range(len(usv.ids))], axis=1)  # (T, n_s, 3)
    out: list[dict[str, Any]] = []
    for i, u in enumerate(uav.ids):
        dist = np.linalg.norm(q[:, i, None, :2] - eta[:, :, :2], axis=-1).min(axis=1)
        with np.errstate(invalid="ignore"):
            at_sea = (q[:, i, 2] <= contact_m) & (dist > deck_radius_m)
        onset = at_sea & ~np.concatenate([[True], at_sea[:-1]])
        out += [{"uav": int(u), "t_s": float(t[k]), "distance_m": float(dist[k])} for k in np.flatnonzero(onset)]
    return sorted(out, key=lambda c: c["t_s"])
