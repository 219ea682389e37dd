"""USV emulators: a scenario's USVs following their paths and publishing their state on Zenoh.

Each USV publishes a :class:`~cduuf_mav.usv_schema.UsvStateV2` (``cduuf.usv_state.v2``: the
deck's reference point, heaving in the scenario's sea, and the deck's roll and pitch; calm by
default, every deck flat at z = 0) on ``cduuf/<fleet>/usv/<id>/state``
at ``rate_hz``. Time is the fleet's mission clock ``t_s = clock() - epoch_unix_s`` (pass the same
epoch to every process of a run to share one clock). Scripted events of the scenario apply at
their ``t_s``: ``set_features`` changes the published features (the paper's USV-6 charging
failure), ``silent`` stops that USV's samples, ``resume`` starts them again. The same can be
done at run time with :meth:`UsvEmulator.set_features` / :meth:`UsvEmulator.set_silent`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING

from cduuf_mav.scenario import Scenario, wave_field
from cduuf_mav.sea_state import CALM_DECK
from cduuf_mav.truth import TruthWriter
from cduuf_mav.usv_schema import (
    DEFAULT_FLEET,
    ENCODING,
    DeckState,
    UsvStateV2,
    encode_unchecked,
    usv_state_key,
)
from cduuf_mav.zenoh_config import STATE_QOS, PublisherQos

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)


class UsvEmulator:
    """The USVs of ``scenario`` (or the subset ``usv_ids``, 1-based) publishing on ``session``.

    ``session`` may be None to use :meth:`states` only (no Zenoh). ``rate_hz``: samples per
    second per USV. ``epoch_unix_s``: Unix time of mission time 0 (default: now). ``qos``: the
    publishers' QoS (default :data:`~cduuf_mav.zenoh_config.STATE_QOS`: best effort, drop, express;
    None: Zenoh's defaults, reliable, drop, batched).
    """

    def __init__(
        self,
        scenario: Scenario,
        session: zenoh.Session | None,
        *,
        fleet: str = DEFAULT_FLEET,
        rate_hz: float = 10.0,
        epoch_unix_s: float | None = None,
        usv_ids: Sequence[int] | None = None,
        source: str = "emulator",
        clock: Callable[[], float] = time.time,
        qos: PublisherQos | None = STATE_QOS,
    ) -> None:
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 10_000):
            raise ValueError(f"rate_hz must be in (0, 10000], got {rate_hz}")
        n = len(scenario.usvs)
        ids = tuple(range(1, n + 1)) if usv_ids is None else tuple(int(i) for i in usv_ids)
        bad = [i for i in ids if not 1 <= i <= n]
        if bad:
            raise ValueError(f"USV ids {bad} not in the scenario's 1..{n}")
        self.scenario = scenario
        self.fleet = fleet
        self.rate_hz = float(rate_hz)
        self.usv_ids = ids
        self.source = source
        self._clock = clock
        self.epoch_unix_s = clock() if epoch_unix_s is None else float(epoch_unix_s)
        self._lock = threading.Lock()
        self._names = scenario.feature_names
        self._events = sorted(scenario.events, key=lambda e: e.t_s)
        self._overrides: dict[int, dict[str, float]] = {}
        self._silent_override: dict[int, bool] = {}
        self._seq = 0
        self._heading: dict[int, float | None] = {i: None for i in ids}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.published = 0
        self.truth: TruthWriter | None = None
        self._pubs: dict[int, zenoh.Publisher] = {}
        if session is not None:
            import zenoh

            enc = zenoh.Encoding(ENCODING)
            for i in ids:
                key = usv_state_key(fleet, i)
                if qos is None:
                    self._pubs[i] = session.declare_publisher(key, encoding=enc)
                else:
                    self._pubs[i] = session.declare_publisher(key, encoding=enc, **qos.kwargs())

    # ---- scripting -----------------------------------------------------------------------
    def set_features(self, usv_id: int, features: Mapping[str, float]) -> None:
        """From now on publish these feature values for ``usv_id`` (on top of the scenario's)."""
        with self._lock:
            self._overrides.setdefault(int(usv_id), {}).update({k: float(v) for k, v in features.items()})

    def set_silent(self, usv_id: int, silent: bool | None) -> None:
        """Force ``usv_id`` silent (True), publishing (False), or back to the script (None)."""
        with self._lock:
            if silent is None:
                self._silent_override.pop(int(usv_id), None)
            else:
                self._silent_override[int(usv_id)] = bool(silent)

    def record_truth(self, path: str) -> None:
        """From now on :meth:`run` writes every USV's true position (its deck's reference point: the
        path's, heaving in the scenario's sea), silent ones included,
        to ``path`` at each publishing period (``cduuf_mav.truth`` format: Unix time, mission time)."""
        self.truth = TruthWriter(path, self.usv_ids, prefix="usv")

    def write_truth(self, t_s: float) -> None:
        """One truth row at mission time ``t_s`` (no-op without :meth:`record_truth`)."""
        if self.truth is None:
            return
        pos = self.scenario.usv_states(t_s)[0]  # the deck's reference point (heave included)
        rows = [pos[uid - 1] for uid in self.usv_ids]
        self.truth.write(self.epoch_unix_s + t_s, t_s, rows)
        if self.truth.failed:
            self.truth = None

    def mission_time(self) -> float:
        """Mission clock now (s)."""
        return self._clock() - self.epoch_unix_s

    # ---- states --------------------------------------------------------------------------
    def _scripted(self, usv_id: int, t_s: float) -> tuple[dict[str, float], bool]:
        decl = self.scenario.usvs[usv_id - 1]
        feats = dict(decl.features)
        silent = False
        for ev in self._events:
            if ev.t_s > t_s:
                break
            if ev.usv != usv_id:
                continue
            if ev.kind == "set_features":
                feats.update(ev.features)
            else:
                silent = ev.kind == "silent"
        return feats, silent

    def states(self, t_s: float) -> list[UsvStateV2]:
        """The samples the publishing USVs send at mission time ``t_s`` (silent ones left out)."""
        stamp = self.epoch_unix_s + t_s
        out = []
        calm = self.scenario.sea.calm
        rows = self.scenario.usv_states(t_s)
        with self._lock:
            self._seq += 1
            seq = self._seq
            overrides = {k: dict(v) for k, v in self._overrides.items()}
            silent_ov = dict(self._silent_override)
        for uid in self.usv_ids:
            feats, silent = self._scripted(uid, t_s)
            silent = silent_ov.get(uid, silent)
            if silent:
                continue
            feats.update(overrides.get(uid, {}))
            # the deck's reference point, heaving in the scenario's sea (the path's own in a calm one)
            pos, vel, acc = (a[uid - 1] for a in rows)
            deck = CALM_DECK if calm else wave_field(self.scenario.sea).deck(t_s, *self.scenario.usvs[uid - 1].path.state(t_s))
            vx, vy = float(vel[0]), float(vel[1])
            if math.hypot(vx, vy) > 1e-6:
                self._heading[uid] = math.atan2(vy, vx)
            out.append(
                UsvStateV2(
                    deck=DeckState(z_m=float(pos[2]), roll_rad=deck.roll_rad, pitch_rad=deck.pitch_rad,
                                   z_rate_mps=float(vel[2]), roll_rate_radps=deck.roll_rate_radps,
                                   pitch_rate_radps=deck.pitch_rate_radps),
                    usv_id=uid,
                    t_s=float(t_s),
                    stamp_unix_s=float(stamp),
                    position_enu_m=(float(pos[0]), float(pos[1]), float(pos[2])),
                    velocity_enu_mps=(vx, vy, float(vel[2])),
                    accel_enu_mps2=(float(acc[0]), float(acc[1]), float(acc[2])),
                    heading_enu_rad=self._heading[uid],
                    features=feats,
                    status="ok",
                    seq=seq,
                    source=self.source,
                )
            )
        return out

    def publish_once(self, t_s: float | None = None) -> int:
        """Publish every non-silent USV's state at ``t_s`` (default: now); returns how many."""
        t = self.mission_time() if t_s is None else t_s
        n = 0
        for st in self.states(t):
            pub = self._pubs.get(st.usv_id)
            if pub is None:
                continue
            pub.put(encode_unchecked(st))
            n += 1
        self.published += n
        return n

    # ---- running -------------------------------------------------------------------------
    def run(self, duration_s: float | None = None, stop: threading.Event | None = None) -> None:
        """Publish at ``rate_hz`` until ``duration_s`` of mission time has passed since the call
        (None: forever) or ``stop``/:meth:`stop` is set. Never raises on a failed put (logged)."""
        stop = stop or self._stop
        period = 1.0 / self.rate_hz
        t_end = None if duration_s is None else self.mission_time() + duration_s
        next_t = time.monotonic()
        while not stop.is_set() and not self._stop.is_set():
            if t_end is not None and self.mission_time() >= t_end:
                break
            t_now = self.mission_time()
            try:
                self.publish_once(t_now)
            except Exception as exc:  # noqa: BLE001 - keep publishing
                log.warning("USV publish failed: %s: %s", type(exc).__name__, exc)
            self.write_truth(t_now)
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell behind by more than a period: do not burst to catch up
                next_t = time.monotonic()
                delay = 0.0
            if delay > 0:
                stop.wait(delay)

    def start(self, duration_s: float | None = None) -> threading.Thread:
        """Run in a daemon thread; :meth:`stop` ends it."""
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, args=(duration_s,), name="usv-emulator", daemon=True)
        self._thread.start()
        return self._thread

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the publishing loop and undeclare the publishers."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        for pub in self._pubs.values():
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._pubs.clear()
        if self.truth is not None:
            self.truth.close()
            self.truth = None

    def __enter__(self) -> UsvEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
