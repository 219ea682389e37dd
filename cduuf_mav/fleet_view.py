"""The consumer's view of the USV fleet on Zenoh: the latest valid state per USV, with its age.

A :class:`FleetView` subscribes to ``cduuf/<fleet>/usv/*/state`` and keeps, per USV id, the
newest valid :class:`~cduuf_mav.usv_schema.UsvState`. A sample is rejected (counted by reason,
logged at a bounded rate, never raised) when it is not JSON (``json``), has a missing or unknown
schema (``schema``), fails validation (``invalid``: wrong types, missing fields, NaN, out of
bounds), disagrees with its key (``key``), lacks a feature the view needs (``features``), comes
from a USV id the view was not told about (``unknown_id``), or is not newer than the state held
(``out_of_order``: ``t_s`` <= the held ``t_s``; a sample older than the held one is accepted
only once the held one is stale, so a restarted publisher is picked up again).

Ages: ``age_s`` = now - the sample's measurement time (``stamp_unix_s``, wall clock) by default;
with ``age_basis="receipt"`` it is the time since the sample arrived here (for hosts whose
clocks are not synchronised).

Staleness follows each USV's own rate (docs/zenoh.md, *Staleness and the error bound*): the view
smooths the interval between a USV's accepted samples' arrivals (EWMA, weight ``INTERVAL_ALPHA``
= 0.1, as the UAV links do; an interval longer than the USV's stale limit is an outage and is
not learned), and a USV is **stale** when its age exceeds ``max(stale_after_s, stale_k x
interval)`` (``stale_after_s`` alone before two samples). Being stale does not by itself take a
USV out: it stays **available** while the bound on the error of its state propagated from the
newest sample, ``e(a) = 0.5 accel_max_mps2 a^2`` for a sample of age a, is within
``error_bound_m`` (and it was heard and does not say ``unavailable``), i.e. for ages up to
``horizon_s = sqrt(2 error_bound_m / accel_max_mps2)``.
:meth:`FleetView.snapshot` is thread-safe and cheap; the ground station calls it every tick.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from cduuf_mav.plausibility import (
    ConflictTracker,
    PlausibilityLimits,
    clock_consistent,
    is_future,
    jump_reason,
)
from cduuf_mav.usv_schema import (
    DEFAULT_FLEET,
    SchemaError,
    UsvState,
    decode_usv_state,
    usv_state_selector,
)

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

INTERVAL_ALPHA = 0.1
"""Weight of a new arrival interval in the smoothed interval (as ``VehicleLink.arrival_interval_s``)."""
FIRST_INTERVAL_MAX_S = 10.0
"""Before an interval is known, a first interval up to this long is learned (a 0.1 Hz publisher)."""
STALE_K = 5.0
"""Default k: stale after 5 smoothed intervals (docs/zenoh.md)."""
USV_ACCEL_MAX_MPS2 = 1.0
"""Default a_max of the error bound: the paper scenarios' paths peak at 0.625 m/s^2 (docs/zenoh.md)."""
USV_ERROR_BOUND_M = 0.5
"""Default bound on e(a): a USV is available while its propagated state is within 0.5 m (1.0 s)."""

REJECT_REASONS = ("json", "schema", "invalid", "key", "features", "unknown_id", "future", "out_of_order", "clock",
                  "jump", "internal")
SampleListener = Callable[[str, bytes, float, "UsvState | None", "str | None"], None]
"""``listener(key, payload, receipt_unix_s, state_or_None, reject_reason_or_None)``, called for
every sample (accepted or not) from the Zenoh thread; exceptions it raises are logged and dropped."""


@dataclass(frozen=True)
class FleetViewSnapshot:
    """The fleet at one instant, rows in ``usv_ids`` order (ENU, SI).

    Rows of USVs never heard from are zeros with ``available`` False and ``age_s`` inf.
    ``accel_enu_mps2`` is zero where the USV does not publish it (``accel_known`` False).
    ``features`` is (n, n_f) in ``feature_names`` order. ``available`` = heard, status not
    ``unavailable`` and ``error_m`` <= ``error_bound_m``. ``stale``: age over the USV's
    ``stale_after_s`` = max(floor, k x ``interval_s``) (never heard: stale). ``interval_s``: the
    smoothed arrival interval (nan before two samples). ``error_m``: 0.5 a_max age^2 (inf if never
    heard). ``horizon_s``: the age up to which ``error_m`` <= ``error_bound_m``. ``t_s`` is each
    state's mission-clock measurement time (nan if never heard).
    """

    now_unix_s: float
    usv_ids: tuple[int, ...]
    feature_names: tuple[str, ...]
    position_enu_m: np.ndarray
    velocity_enu_mps: np.ndarray
    accel_enu_mps2: np.ndarray
    accel_known: np.ndarray
    features: np.ndarray
    available: np.ndarray
    stale: np.ndarray
    age_s: np.ndarray
    t_s: np.ndarray
    status: tuple[str, ...]
    counters: dict[str, int] = field(default_factory=dict)
    interval_s: np.ndarray | None = None
    stale_after_s: np.ndarray | None = None
    error_m: np.ndarray | None = None
    error_bound_m: float = math.inf
    horizon_s: float = math.inf
    # (n, 2) each deck's (roll, pitch), rad, from cduuf.usv_state.v2 samples (0 where a USV sends
    # none); None when no held sample carries a deck (v1 publishers, a calm sea's view)
    deck_attitude_rad: np.ndarray | None = None
    conflict: np.ndarray | None = None
    """Per USV: its samples conflict (two sources; cduuf_mav.plausibility): not available."""

    @property
    def n_usv(self) -> int:
        return len(self.usv_ids)

    @property
    def conflict_ids(self) -> tuple[int, ...]:
        """Ids of USVs whose samples conflict (taken out of the assignment)."""
        if self.conflict is None:
            return ()
        return tuple(i for i, c in zip(self.usv_ids, self.conflict) if c)

    @property
    def stale_ids(self) -> tuple[int, ...]:
        """Ids of USVs that are stale or never heard from."""
        return tuple(i for i, s in zip(self.usv_ids, self.stale) if s)


@dataclass
class _Held:
    state: UsvState
    receipt_unix_s: float
    receipt_mono_s: float
    interval_s: float = math.nan


class _RateLimitedLog:
    """At most one log line per reason every ``interval_s``, saying how many were suppressed."""

    def __init__(self, interval_s: float) -> None:
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warn(self, reason: str, message: str) -> None:
        now = time.monotonic()
        last = self._last.get(reason)
        if last is not None and now - last < self.interval_s:
            self._suppressed[reason] = self._suppressed.get(reason, 0) + 1
            return
        n = self._suppressed.pop(reason, 0)
        self._last[reason] = now
        extra = f" ({n} more {reason} rejects since the last line)" if n else ""
        log.warning("USV sample rejected (%s): %s%s", reason, message, extra)


class FleetView:
    """Latest valid USV states from Zenoh (or from :meth:`ingest`), with ages and counters.

    ``session``: an open ``zenoh.Session`` (None: no subscription; feed :meth:`ingest`).
    ``usv_ids``: the USV ids expected (rows of the snapshot; samples of other ids are rejected
    as ``unknown_id``); None accepts any id and lists those heard, sorted. ``feature_names``:
    features each state must carry (columns of ``features``). ``stale_after_s``: the floor of the
    stale limit (s); ``stale_k``: a USV is stale once its age exceeds max(``stale_after_s``,
    ``stale_k`` x its smoothed arrival interval). ``accel_max_mps2`` and ``error_bound_m``: a USV
    is available while 0.5 ``accel_max_mps2`` age^2 <= ``error_bound_m`` (module docstring).
    ``log_interval_s``: at most one reject log line per reason per interval. Keep the view (it
    holds the subscriber) and :meth:`close` it when done.
    """

    def __init__(
        self,
        session: zenoh.Session | None,
        fleet: str = DEFAULT_FLEET,
        *,
        usv_ids: Sequence[int] | None = None,
        feature_names: Sequence[str] = ("size_m", "energy_wh"),
        stale_after_s: float = 1.0,
        stale_k: float = STALE_K,
        accel_max_mps2: float = USV_ACCEL_MAX_MPS2,
        error_bound_m: float = USV_ERROR_BOUND_M,
        age_basis: Literal["stamp", "receipt"] = "stamp",
        log_interval_s: float = 5.0,
        clock: Callable[[], float] = time.time,
        plausibility: PlausibilityLimits | None = None,
    ) -> None:
        if not stale_after_s > 0:
            raise ValueError(f"stale_after_s must be > 0, got {stale_after_s}")
        for name, v in (("stale_k", stale_k), ("accel_max_mps2", accel_max_mps2), ("error_bound_m", error_bound_m)):
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if age_basis not in ("stamp", "receipt"):
            raise ValueError(f"age_basis must be 'stamp' or 'receipt', got {age_basis!r}")
        self.fleet = fleet
        self.selector = usv_state_selector(fleet)
        self.usv_ids = None if usv_ids is None else tuple(int(i) for i in usv_ids)
        self._expected = None if self.usv_ids is None else frozenset(self.usv_ids)
        self.feature_names = tuple(feature_names)
        self.stale_after_s = float(stale_after_s)
        self.stale_k = float(stale_k)
        self.accel_max_mps2 = float(accel_max_mps2)
        self.error_bound_m = float(error_bound_m)
        self.horizon_s = math.sqrt(2.0 * self.error_bound_m / self.accel_max_mps2)
        self.age_basis = age_basis
        self._clock = clock
        self.plausibility = plausibility if plausibility is not None else PlausibilityLimits(accel_max_mps2=self.accel_max_mps2)
        self._conflicts: dict[int, ConflictTracker] = {}
        self._lock = threading.Lock()
        self._held: dict[int, _Held] = {}
        self._counters: dict[str, int] = {"received": 0, "accepted": 0, "rejected": 0}
        self._counters.update({f"rejected_{r}": 0 for r in REJECT_REASONS})
        self._log = _RateLimitedLog(log_interval_s)
        self._listeners: list[SampleListener] = []
        self._subscriber: zenoh.Subscriber[None] | None = None
        if session is not None:
            # Keep the subscriber referenced: dropping it undeclares it.
            self._subscriber = session.declare_subscriber(self.selector, self._on_sample)

    # ---- input ---------------------------------------------------------------------------
    def add_listener(self, listener: SampleListener) -> None:
        """Call ``listener`` for every sample received (e.g. a recorder)."""
        self._listeners.append(listener)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            key = str(sample.key_expr)
            payload = sample.payload.to_bytes()
        except Exception as exc:  # noqa: BLE001 - never raise into Zenoh's thread
            with self._lock:
                self._counters["received"] += 1
            self._reject("internal", f"unreadable sample: {exc}")
            return
        self.ingest(key, payload)

    def ingest(self, key: str, payload: bytes, receipt_unix_s: float | None = None) -> str | None:
        """Process one sample; returns None when accepted, else the reject reason. Never raises."""
        t_rx = self._clock() if receipt_unix_s is None else receipt_unix_s
        with self._lock:
            self._counters["received"] += 1
        state: UsvState | None = None
        reason: str | None = None
        try:
            try:
                state = decode_usv_state(payload, key)
            except SchemaError as exc:
                reason, detail = exc.reason, str(exc)
            else:
                reason, detail = self._store(state, t_rx)
            if reason is not None:
                state = None
                self._reject(reason, f"{key}: {detail}")
        except Exception as exc:  # noqa: BLE001
            state, reason = None, "internal"
            self._reject(reason, f"{key}: {type(exc).__name__}: {exc}")
        for fn in self._listeners:
            try:
                fn(key, bytes(payload), t_rx, state, reason)
            except Exception as exc:  # noqa: BLE001
                log.warning("fleet view listener %r raised %s: %s", fn, type(exc).__name__, exc)
        return reason

    def _store(self, state: UsvState, t_rx: float) -> tuple[str | None, str]:
        uid = state.usv_id
        if self._expected is not None and uid not in self._expected:
            return "unknown_id", f"usv_id {uid} not among {sorted(self._expected)}"
        missing = [n for n in self.feature_names if n not in state.features]
        if missing:
            return "features", f"usv {uid} lacks features {missing}"
        lim = self.plausibility
        if is_future(state.stamp_unix_s, t_rx, lim.clock_skew_s):
            return "future", f"usv {uid} stamp {state.stamp_unix_s:.3f} is {state.stamp_unix_s - t_rx:.3f} s ahead"
        with self._lock:
            held = self._held.get(uid)
            if held is not None and not self._is_stale(held, self._clock()):
                hs = held.state
                if state.t_s <= hs.t_s:
                    return "out_of_order", f"usv {uid} t_s {state.t_s} <= held {hs.t_s}"
                bad = None
                if not clock_consistent(state.t_s, state.stamp_unix_s, hs.t_s, hs.stamp_unix_s, lim.clock_skew_s):
                    bad = "clock", f"usv {uid}: its mission clock's epoch moved by more than {lim.clock_skew_s} s"
                else:
                    why = jump_reason(state.t_s - hs.t_s, hs.position_enu_m, hs.velocity_enu_mps,
                                      state.position_enu_m, state.velocity_enu_mps, lim)
                    if why is not None:
                        bad = "jump", f"usv {uid}: {why} beyond its limits {state.t_s - hs.t_s:.3f} s after the held sample"
                if bad is not None:
                    self._conflicts.setdefault(uid, ConflictTracker(lim)).record(t_rx)
                    return bad
            interval = math.nan
            if held is not None:
                interval = self._learn_interval(held, t_rx - held.receipt_unix_s)
            self._held[uid] = _Held(state, t_rx, time.monotonic(), interval)
            self._counters["accepted"] += 1
        return None, ""

    def _reject(self, reason: str, message: str) -> None:
        with self._lock:
            self._counters["rejected"] += 1
            self._counters[f"rejected_{reason}"] = self._counters.get(f"rejected_{reason}", 0) + 1
        self._log.warn(reason, message)

    # ---- output --------------------------------------------------------------------------
    def _age(self, held: _Held, now_unix_s: float) -> float:
        if self.age_basis == "stamp":
            return max(0.0, now_unix_s - held.state.stamp_unix_s)
        return max(0.0, now_unix_s - held.receipt_unix_s)

    def _learn_interval(self, held: _Held, dt: float) -> float:
        """The smoothed arrival interval after an arrival ``dt`` after the held one's: learned
        when 0 < dt <= the held sample's stale limit (before any interval, dt <=
        FIRST_INTERVAL_MAX_S); a longer one was an outage and leaves the interval as it was."""
        prev = held.interval_s
        if not dt > 0:
            return prev
        if prev != prev:  # nan: no interval yet
            return dt if dt <= FIRST_INTERVAL_MAX_S else prev
        if dt > self.stale_limit_s(prev):
            return prev
        return prev + INTERVAL_ALPHA * (dt - prev)

    def stale_limit_s(self, interval_s: float) -> float:
        """The stale limit for a smoothed interval: max(floor, k x interval) (floor if nan)."""
        return self.stale_after_s if interval_s != interval_s else max(self.stale_after_s, self.stale_k * interval_s)

    def error_m(self, age_s: float) -> float:
        """The bound on the propagated state's position error at sample age ``age_s``: 0.5 a_max a^2."""
        return 0.5 * self.accel_max_mps2 * age_s * age_s

    def _is_stale(self, held: _Held, now_unix_s: float) -> bool:
        return self._age(held, now_unix_s) > self.stale_limit_s(held.interval_s)

    def latest(self, usv_id: int) -> tuple[UsvState, float] | None:
        """The latest valid state of ``usv_id`` and its age (s), or None if never heard."""
        with self._lock:
            held = self._held.get(int(usv_id))
            return None if held is None else (held.state, self._age(held, self._clock()))

    def counters(self) -> dict[str, int]:
        """Copy of the counters: ``received``, ``accepted``, ``rejected``, ``rejected_<reason>``."""
        with self._lock:
            return dict(self._counters)

    def conflict_episodes(self) -> dict[int, int]:
        """Per USV id: how many times its samples conflicted (cduuf_mav.plausibility), those > 0."""
        with self._lock:
            return {i: c.episodes for i, c in sorted(self._conflicts.items()) if c.episodes}

    def snapshot(self, now_unix_s: float | None = None) -> FleetViewSnapshot:
        """The fleet now (``now_unix_s`` defaults to the clock), rows in USV-id order. Thread-safe."""
        with self._lock:
            now = self._clock() if now_unix_s is None else now_unix_s
            held = dict(self._held)
            counters = dict(self._counters)
            conflicts = {i: c.conflicting(now) for i, c in self._conflicts.items()}
        ids = self.usv_ids if self.usv_ids is not None else tuple(sorted(held))
        n, nf = len(ids), len(self.feature_names)
        names = self.feature_names
        zero3, nan_f = (0.0, 0.0, 0.0), (math.nan,) * nf
        cols: tuple[list[Any], ...] = ([], [], [], [], [], [], [], [], [])
        pos_l, vel_l, acc_l, feat_l, known_l, age_l, t_l, status, ival_l = cols
        att_l: list[tuple[float, float]] = []
        any_deck = False
        for uid in ids:  # plain lists, one array per field after the loop
            h = held.get(uid)
            row: tuple[Any, ...]
            if h is None:
                row = (zero3, zero3, zero3, nan_f, False, math.inf, math.nan, "unheard", math.nan)
            else:
                st = h.state
                known = st.accel_enu_mps2 is not None
                row = (st.position_enu_m, st.velocity_enu_mps, st.accel_enu_mps2 if known else zero3,
                       tuple(st.features[name] for name in names), known, self._age(h, now), st.t_s, st.status,
                       h.interval_s)
            deck = getattr(st, "deck", None) if h is not None else None
            if deck is not None:
                any_deck = True
                att_l.append((deck.roll_rad, deck.pitch_rad))
            else:
                att_l.append((0.0, 0.0))
            for out, value in zip(cols, row):
                out.append(value)
        pos = np.array(pos_l, dtype=float).reshape(n, 3)
        vel = np.array(vel_l, dtype=float).reshape(n, 3)
        acc = np.array(acc_l, dtype=float).reshape(n, 3)
        acc_known = np.array(known_l, dtype=bool)
        feats = np.array(feat_l, dtype=float).reshape(n, nf)
        age, t_s = np.array(age_l, dtype=float), np.array(t_l, dtype=float)
        interval = np.array(ival_l, dtype=float)
        limit = np.where(np.isnan(interval), self.stale_after_s, np.maximum(self.stale_after_s, self.stale_k * interval))
        stale = age > limit  # never heard: age inf, stale
        error = 0.5 * self.accel_max_mps2 * age * age  # never heard: inf
        conflict = np.array([conflicts.get(i, False) for i in ids], dtype=bool)
        available = (error <= self.error_bound_m) & ~conflict & np.array(
            [st != "unavailable" and st != "unheard" for st in status], dtype=bool)
        return FleetViewSnapshot(
            deck_attitude_rad=np.array(att_l, dtype=float).reshape(n, 2) if any_deck else None,
            now_unix_s=now,
            usv_ids=tuple(ids),
            feature_names=self.feature_names,
            position_enu_m=pos,
            velocity_enu_mps=vel,
            accel_enu_mps2=acc,
            accel_known=acc_known,
            features=feats,
            available=available,
            stale=stale,
            age_s=age,
            t_s=t_s,
            status=tuple(status),
            counters=counters,
            interval_s=interval,
            stale_after_s=limit,
            error_m=error,
            error_bound_m=self.error_bound_m,
            horizon_s=self.horizon_s,
            conflict=conflict,
        )

    # ---- lifetime ------------------------------------------------------------------------
    def close(self) -> None:
        """Undeclare the subscriber (the session stays open: it is the caller's)."""
        sub, self._subscriber = self._subscriber, None
        if sub is not None:
            try:
                sub.undeclare()
            except Exception as exc:  # noqa: BLE001 - session may already be closed
                log.debug("undeclare failed: %s", exc)

    def __enter__(self) -> FleetView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
