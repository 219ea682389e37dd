"""The recorder the ground station (and the in-process simulator hook) calls.

``Recorder(folder, scenario_name, config)`` creates a recording folder (``manifest.json``,
``mavlink.tlog``, ``fleet.mcap``; see :mod:`cduuf_mav.recording.manifest`). Its methods are
called from the ground station's threads, each at most a few tens of microseconds: they put the
item on an in-memory queue that a background thread writes out, flushing files every
``flush_interval_s``. They never raise: a failure is counted in :attr:`Recorder.stats` and logged
once. If the queue holds ``max_pending`` items the newest are dropped (counted) rather than
blocking the control loop. :meth:`close` drains the queue, finishes the MCAP and rewrites the
manifest with counts.

Times: ``t_unix_s`` arguments are seconds since the Unix epoch (default: the recorder's clock,
``time.time``); the ``.tlog`` stores them in microseconds, the MCAP in nanoseconds.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import msgspec

from cduuf_mav.fleet import PAPER_FEATURES, FeatureRule, FleetSnapshot, TickResult
from cduuf_mav.foxglove_view import DEFAULT_SCENE_HZ
from cduuf_mav.foxglove_view.scene import ChannelSchedule, SceneBuilder, frame_from_dicts
from cduuf_mav.recording import mcap_log
from cduuf_mav.recording.manifest import (
    MANIFEST,
    MCAP,
    TLOG,
    Manifest,
    RecordingError,
    config_dict,
    jsonable,
    versions,
    write_manifest,
)
from cduuf_mav.recording.tlog import TlogWriter

log = logging.getLogger(__name__)
_enc = msgspec.json.Encoder()

_MAV, _MSG, _SCENE = 0, 1, 2


def default_folder(root: str | Path, scenario_name: str, t_unix_s: float | None = None) -> Path:
    """``root/<scenario>-YYYYmmddTHHMMSSZ`` (a suffix ``-2``, ``-3`` ... if it exists)."""
    stamp = datetime.fromtimestamp(time.time() if t_unix_s is None else t_unix_s, tz=UTC).strftime("%Y%m%dT%H%M%SZ")
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in (Path(scenario_name).stem or "run"))
    base = Path(root) / f"{safe}-{stamp}"
    cand, k = base, 2
    while cand.exists():
        cand, k = base.with_name(f"{base.name}-{k}"), k + 1
    return cand


def _resolve_datum(scenario_name: str) -> tuple[float, float, float] | None:
    try:
        from cduuf_mav.scenario import load_scenario

        return tuple(load_scenario(scenario_name).datum)  # type: ignore[return-value]
    except Exception:  # noqa: BLE001 - unknown scenario: no geodetic fixes
        return None


def _resolve_rules(scenario_name: str, feature_rules: Sequence[FeatureRule] | None) -> tuple[FeatureRule, ...]:
    if feature_rules is not None:
        return tuple(feature_rules)
    try:
        from cduuf_mav.scenario import load_scenario

        return load_scenario(scenario_name).feature_rules
    except Exception:  # noqa: BLE001 - unknown scenario: fall back to the paper's features
        return PAPER_FEATURES


class Recorder:
    """Records one run into ``folder``. Thread-safe; hot-path methods never raise.

    ``mcap_chunk_bytes``: MCAP chunk size (what a crash can lose at most, compressed).
    ``attachments``: more MCAP attachments, name -> (media type, bytes).
    ``config``: the controller configuration (a ``ControllerConfig`` or a mapping), stored in
    the manifest, as MCAP metadata and as a ``config.toml`` attachment. ``feature_rules``:
    the controller's feature rules (default: the scenario's, else the paper's). ``source``: who
    recorded (``gcs``, ``sim``, ...). ``extra``: more JSON-able manifest fields (seed, ports).
    Raises :class:`RecordingError` only here, when the folder cannot be used.
    """

    def __init__(
        self,
        folder: str | Path,
        scenario_name: str,
        config: Any,
        *,
        feature_rules: Sequence[FeatureRule] | None = None,
        source: str = "gcs",
        extra: Mapping[str, Any] | None = None,
        clock: Any = time.time,
        start_unix_s: float | None = None,
        flush_interval_s: float = 0.5,
        max_pending: int = 500_000,
        mcap_chunk_bytes: int = 1 << 18,
        attachments: Mapping[str, tuple[str, bytes]] | None = None,
        datum: Sequence[float] | None = None,
        scene_hz: float | None = DEFAULT_SCENE_HZ,
    ) -> None:
        self.folder = Path(folder)
        if (self.folder / MANIFEST).exists():
            raise RecordingError(f"{self.folder}: already holds a recording ({MANIFEST} exists); choose a new folder")
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecordingError(f"{self.folder}: cannot create the recording folder: {exc.strerror or exc}") from exc
        self._clock = clock
        start = float(clock() if start_unix_s is None else start_unix_s)
        self._cfg = config_dict(config)
        self.manifest = Manifest(
            folder=self.folder, scenario=str(scenario_name), start_unix_s=start, config=self._cfg,
            feature_rules=_resolve_rules(str(scenario_name), feature_rules), versions=versions(),
            status="recording", source=source, tlog=TLOG, mcap=MCAP, extra=dict(jsonable(dict(extra or {}))),
        )
        try:
            write_manifest(self.manifest)
            self._tlog = TlogWriter(self.folder / TLOG)
            self._mcap = mcap_log.McapLogWriter(self.folder / MCAP, chunk_size=int(mcap_chunk_bytes))
            self._write_header(start, attachments or {})
            self._mcap.flush()
        except OSError as exc:
            raise RecordingError(f"{self.folder}: cannot write the recording: {exc.strerror or exc}") from exc
        self._q: deque[tuple[Any, ...]] = deque()
        self._max_pending = int(max_pending)
        self._lock = threading.Lock()  # serialises tick numbering and close
        self._wake = threading.Event()
        self._closed = False
        self._tick = 0
        self._counts: Counter[str] = Counter()
        self._by_sysid: Counter[str] = Counter()
        self._first_error: str | None = None
        self._flush_interval = float(flush_interval_s)
        self._recent_out: deque[bytes] = deque(maxlen=32)
        self._recent_out_set: set[bytes] = set()
        self._scene = None if scene_hz is None else ChannelSchedule(
            SceneBuilder([r.name for r in self.manifest.feature_rules], float(self._cfg.get("d_min_m") or 1.0),
                         datum if datum is not None else _resolve_datum(str(scenario_name))), float(scene_hz))
        self._thread = threading.Thread(target=self._run, name="cduuf-recorder", daemon=True)
        self._thread.start()

    # ---- hot path ------------------------------------------------------------------------
    def mavlink_in(self, frame_bytes: bytes | bytearray | memoryview, sysid: int, t_unix_s: float | None = None) -> None:
        """A datagram (one or more MAVLink frames) received from system ``sysid``."""
        self._mav(frame_bytes, sysid, t_unix_s, "in")

    def mavlink_out(self, frame_bytes: bytes | bytearray | memoryview, sysid: int, t_unix_s: float | None = None) -> None:
        """A datagram (one or more MAVLink frames) sent to system ``sysid``."""
        self._mav(frame_bytes, sysid, t_unix_s, "out")

    def _mav(self, data: Any, sysid: int, t_unix_s: float | None, direction: str) -> None:
        try:
            t = self._clock() if t_unix_s is None else t_unix_s
            self._put((_MAV, int(t * 1e6), bytes(data), int(sysid), direction))
        except Exception as exc:  # noqa: BLE001 - never raise into the caller
            self._fail("mavlink", exc)

    def usv_sample(self, usv_id: int, sample: Any, t_unix_s: float | None = None) -> None:
        """A USV state sample received (the Zenoh payload: bytes/str JSON, a mapping or a msgspec
        Struct). Stored as received; bytes that are not JSON are kept as text with ``valid`` False."""
        try:
            t = self._clock() if t_unix_s is None else t_unix_s
            payload: Any
            raw: str | None = None
            valid = True
            if isinstance(sample, (bytes, bytearray, memoryview, str)):
                text = bytes(sample).decode("utf-8", "replace") if not isinstance(sample, str) else sample
                try:
                    payload = msgspec.json.decode(text)
                except msgspec.DecodeError:
                    payload, raw, valid = None, text, False
            elif isinstance(sample, Mapping):
                payload = jsonable(dict(sample))
            else:
                payload = msgspec.to_builtins(sample)
            msg = {"usv_id": int(usv_id), "t_rx_unix_s": float(t), "valid": valid, "payload": payload, "raw": raw}
            self._put((_MSG, mcap_log.topic_usv(usv_id), "cduuf.UsvSample", _enc.encode(msg), int(t * 1e9), "usv"))
        except Exception as exc:  # noqa: BLE001
            self._fail("usv_sample", exc)

    def decision(self, snapshot: FleetSnapshot, result: TickResult, t_unix_s: float | None = None) -> None:
        """One tick: the snapshot the controller was given and its result (also written as one
        setpoint message per controlled UAV). Encoded here, so later changes to the arrays
        cannot alter the record."""
        try:
            t = self._clock() if t_unix_s is None else t_unix_s
            ns = int(t * 1e9)
            with self._lock:
                k = self._tick
                self._tick += 1
            snap_d = mcap_log.snapshot_to_dict(snapshot, k)
            res_d = mcap_log.result_to_dict(result, k, snapshot.t_s, snapshot.uav_ids)
            items: list[tuple[Any, ...]] = [(_MSG, mcap_log.TOPIC_SNAPSHOT, "cduuf.FleetSnapshot", _enc.encode(snap_d), ns, "decision"),
                     (_MSG, mcap_log.TOPIC_TICK, "cduuf.TickResult", _enc.encode(res_d), ns, None)]
            if self._scene is not None:  # the Foxglove channels, built on the writer thread
                items.append((_SCENE, snap_d, res_d, ns))
            for uid, sp in mcap_log.setpoint_dicts(snapshot, result, k):
                items.append((_MSG, mcap_log.topic_setpoint(uid), "cduuf.Setpoint", _enc.encode(sp), ns, None))
            self._put_many(items)
        except Exception as exc:  # noqa: BLE001
            self._fail("decision", exc)

    def note(self, text: str, level: str = "info", t_unix_s: float | None = None) -> None:
        """A free-text note on ``/cduuf/note``."""
        try:
            t = self._clock() if t_unix_s is None else t_unix_s
            self._put((_MSG, mcap_log.TOPIC_NOTE, "cduuf.Note", _enc.encode({"level": level, "text": str(text)}), int(t * 1e9), "note"))
        except Exception as exc:  # noqa: BLE001
            self._fail("note", exc)

    # ---- queue ---------------------------------------------------------------------------
    def _put(self, item: tuple[Any, ...]) -> None:
        if self._closed:
            self._counts["after_close"] += 1
            return
        if len(self._q) >= self._max_pending:
            self._counts["dropped"] += 1
            return
        self._q.append(item)  # deque.append is atomic

    def _put_many(self, items: list[tuple[Any, ...]]) -> None:
        if self._closed:
            self._counts["after_close"] += 1
            return
        if len(self._q) + len(items) > self._max_pending:
            self._counts["dropped"] += len(items)
            return
        self._q.extend(items)

    def _fail(self, where: str, exc: BaseException) -> None:
        self._counts["errors"] += 1
        if self._first_error is None:
            self._first_error = f"{where}: {type(exc).__name__}: {exc}"
            log.warning("recorder %s: %s (further errors only counted)", self.folder, self._first_error)

    # ---- writer thread -------------------------------------------------------------------
    def _run(self) -> None:
        while not self._closed:
            self._wake.wait(self._flush_interval)
            self._wake.clear()
            self._drain()
            try:
                self._tlog.flush()
                self._mcap.flush()
            except Exception as exc:  # noqa: BLE001
                self._fail("flush", exc)
        self._drain()

    def _drain(self) -> None:
        q = self._q
        k = 0
        while q:
            k += 1
            if k % 64 == 0:
                time.sleep(0)  # hand the GIL to the control loop between small batches
            item = q.popleft()
            try:
                if item[0] == _MAV:
                    _, t_us, data, sysid, direction = item
                    if direction == "out":
                        # one frame sent to several links (a broadcast HEARTBEAT) is logged once,
                        # as MAVProxy does; the tlog reader would call the copies duplicates
                        if data in self._recent_out_set:
                            self._counts["frames_out_repeated"] += 1
                            continue
                        if len(self._recent_out) == self._recent_out.maxlen:
                            self._recent_out_set.discard(self._recent_out[0])
                        self._recent_out.append(data)
                        self._recent_out_set.add(data)
                    n = self._tlog.write(data, t_us)
                    self._counts[f"frames_{direction}"] += n
                    self._by_sysid[f"{direction}:{sysid}"] += n
                elif item[0] == _SCENE:
                    self._write_scene(*item[1:])
                else:
                    _, topic, schema, data, ns, kind = item
                    self._mcap.write(topic, schema, data, ns)
                    if kind == "usv":
                        self._counts["usv_samples"] += 1
                    elif kind == "decision":
                        self._counts["decisions"] += 1
                    elif kind == "note":
                        self._counts["notes"] += 1
            except Exception as exc:  # noqa: BLE001
                self._fail("write", exc)

    def _write_scene(self, snap_d: dict[str, Any], res_d: dict[str, Any], ns: int) -> None:
        assert self._scene is not None
        for topic, msg in self._scene.step(frame_from_dicts(snap_d, res_d, ns)):
            if isinstance(msg, dict):
                self._mcap.write(topic, "cduuf.LiveMetrics", msg, ns)
            else:
                self._mcap.write_foxglove(topic, msg, ns)
        self._counts["scene_frames"] += 1

    def _write_header(self, start: float, attachments: Mapping[str, tuple[str, bytes]]) -> None:
        import tomli_w

        ns = int(start * 1e9)
        man = self.manifest.to_json()
        self._mcap.metadata("cduuf.recording", {k: man[k] for k in ("format", "format_version", "scenario", "source",
                                                                   "start_time_utc", "start_unix_s", "feature_rules", "extra")})
        self._mcap.metadata("cduuf.config", jsonable(self._cfg))
        self._mcap.metadata("cduuf.versions", self.manifest.versions)
        try:
            toml_cfg = {k: v for k, v in self._cfg.items() if v is not None}
            self._mcap.attach("config.toml", tomli_w.dumps(toml_cfg).encode(), "application/toml", ns)
        except Exception as exc:  # noqa: BLE001 - a config tomli_w cannot write is still in the manifest
            self._fail("config.toml", exc)
        for name, (media_type, data) in attachments.items():
            self._mcap.attach(name, data, media_type, ns)

    # ---- end -----------------------------------------------------------------------------
    @property
    def stats(self) -> dict[str, Any]:
        """Counts so far: frames_in, frames_out, usv_samples, decisions, dropped, errors, ..."""
        s: dict[str, Any] = {k: 0 for k in ("frames_in", "frames_out", "usv_samples", "decisions", "dropped", "errors")}
        s.update(self._counts)
        s["pending"] = len(self._q)
        s["junk_bytes"] = getattr(self._tlog, "junk_bytes", 0)
        s["frames_by_link"] = dict(self._by_sysid)
        if self._first_error:
            s["first_error"] = self._first_error
        return s

    def close(self, t_unix_s: float | None = None) -> dict[str, Any]:
        """Drain, finish the files and rewrite the manifest. Idempotent; never raises.
        Returns :attr:`stats`."""
        with self._lock:
            if self._closed:
                return self.stats
            self._closed = True
        self._wake.set()
        self._thread.join(timeout=30.0)
        self._drain()
        for closer, what in ((self._tlog.close, "tlog"), (self._mcap.close, "mcap")):
            try:
                closer()
            except Exception as exc:  # noqa: BLE001
                self._fail(f"close {what}", exc)
        try:
            self.manifest.status = "closed"
            self.manifest.end_unix_s = float(self._clock() if t_unix_s is None else t_unix_s)
            st = self.stats
            st.pop("pending", None)
            self.manifest.stats = st
            write_manifest(self.manifest)
        except Exception as exc:  # noqa: BLE001
            self._fail("manifest", exc)
        return self.stats

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
