"""``cduuf replay``: replay a recording through the controller (or re-emit its MAVLink live)."""

from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path
from typing import Any

from cduuf_mav.commands.common import parse_set
from cduuf_mav.commands.options import add_tick_hz
from cduuf_mav.commands.skeleton import StopRequest, add_log_level, make_parser, run_main

DESCRIPTION = """Replay a recording through a fresh controller and compare with what was commanded.

RECORDING is a recording folder (manifest.json, mavlink.tlog, fleet.mcap) written by the
ground station, `cduuf up` or `cduuf sim --record`: its recorded snapshots are fed to the
controller in recorded order, with the recording's own configuration unless --config is given
(a what-if); --set key=value overrides single keys (TOML values). With --mapping FILE, RECORDING
may be any .tlog (another ground station's, PX4 or ArduPilot vehicles): snapshots are rebuilt
from LOCAL_POSITION_NED / GLOBAL_POSITION_INT at --tick-hz. --live re-emits the recorded MAVLink
frames over UDP at recorded pace instead (for QGroundControl / MAVProxy on --udp).
--as-recorded runs no controller: it rebuilds the run folder (trajectory.csv, ticks.csv,
summary.json, figures) from the recorded decisions, e.g. of a ground station that was killed.

Exit status: 0 replayed; 1 with --check and decisions differ; 2 bad input; 3 the recording was
damaged (truncated / corrupt) and only the readable part was replayed; 130 stopped by Ctrl-C or
SIGTERM (the ticks replayed so far are written)."""


def build_parser() -> argparse.ArgumentParser:
    ap = make_parser("cduuf replay", DESCRIPTION)
    ap.add_argument("recording", metavar="RECORDING", help="recording folder, or a .tlog file with --mapping")
    ap.add_argument("--config", type=Path, default=None, metavar="FILE",
                    help="controller configuration TOML (default: the recording's own)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="override one controller configuration key (repeatable)")
    pace = ap.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=None, metavar="X",
                      help="pace at X times recorded time (default: as fast as possible; with --live: 1)")
    pace.add_argument("--as-fast-as-possible", action="store_true", help="no pacing (the default without --live)")
    ap.add_argument("--out", type=Path, default=None, metavar="DIR",
                    help="results folder (default: runs/replay-<recording name>)")
    ap.add_argument("--mapping", type=Path, default=None, metavar="FILE",
                    help="mapping TOML: system id -> UAV/USV member, features, datum (third-party .tlog)")
    ap.add_argument("--make-mapping", type=Path, default=None, metavar="FILE",
                    help="write a mapping template for RECORDING's .tlog (systems by HEARTBEAT type) and exit")
    add_tick_hz(ap, None, "with --mapping: controller ticks (rebuilt snapshots) per second (default: the mapping's "
                          "tick_hz, else 1/dt_s)")
    ap.add_argument("--jobs", type=int, default=1, metavar="N",
                    help="replay in N worker processes, one chunk each, as fast as possible (default 1)")
    ap.add_argument("--warmup", type=int, default=10, metavar="TICKS",
                    help="with --jobs: ticks replayed before each chunk to rebuild controller state (default 10)")
    ap.add_argument("--tol", type=float, default=1e-6, metavar="MPS2",
                    help="setpoints within this (m/s^2, max abs per axis) are equal (default 1e-6)")
    ap.add_argument("--check", action="store_true", help="exit 1 unless every decision is reproduced")
    ap.add_argument("--as-recorded", action="store_true",
                    help="run no controller: rebuild the run folder from the recorded decisions (a killed ground "
                         "station's recording loses at most its last half second)")
    ap.add_argument("--no-figures", action="store_true", help="do not write the PNG figures")
    ap.add_argument("--live", action="store_true", help="re-emit the recorded MAVLink frames over UDP instead")
    ap.add_argument("--udp", default="127.0.0.1:14550", metavar="HOST:PORT",
                    help="with --live: where to send (default 127.0.0.1:14550)")
    ap.add_argument("--exclude-sysid", type=int, action="append", default=[], metavar="N",
                    help="with --live: do not send frames from system N (repeatable; e.g. 245, the recording GCS)")
    ap.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                    help="with --live: sign every frame afresh with the fleet's key as it is sent (docs/security.md; "
                         "default: as recorded, which a signing receiver refuses as replayed)")
    from cduuf_mav.foxglove_view.options import add_foxglove_arguments

    add_foxglove_arguments(ap)  # with --live: the recorded ticks to Foxglove at the same pace
    add_log_level(ap)
    return ap


def _live(args: argparse.Namespace, stop: StopRequest) -> int:
    from cduuf_mav.recording.manifest import MANIFEST, TLOG, read_manifest
    from cduuf_mav.recording.tlog import read_tlog
    from cduuf_mav.replay.live import emit_live, parse_hostport
    from cduuf_mav.signing import SigningKeyError, load_key

    try:
        host, port = parse_hostport(args.udp)
        key = None if args.signing_key is None else load_key(args.signing_key)
    except (ValueError, SigningKeyError) as exc:
        print(f"cduuf replay: {exc}", file=sys.stderr)
        return 2
    p = Path(args.recording)
    tlog = p
    if p.is_dir():
        tlog = read_manifest(p).tlog_path if (p / MANIFEST).exists() else p / TLOG
    if not tlog.is_file():
        print(f"cduuf replay: {tlog}: no such .tlog", file=sys.stderr)
        return 2
    tl = read_tlog(tlog)
    if not tl.frames and tl.size_bytes > 0:
        print(f"cduuf replay: {tlog}: not a MAVLink recording: no MAVLink frame in its {tl.size_bytes} bytes",
              file=sys.stderr)
        return 2
    if not tl.frames and args.foxglove is None:  # an empty .tlog (e.g. the MAVSDK link's): nothing to re-emit
        print(f"cduuf replay: {tlog}: no MAVLink frames recorded: nothing to re-emit (--foxglove serves the ticks)",
              file=sys.stderr)
        return 2
    damaged = tl.truncated or tl.corrupt
    if tl.issues:
        print(f"cduuf replay: {'warning: ' if not damaged else ''}{tl.summary()}", file=sys.stderr)
    speed = 0.0 if args.as_fast_as_possible else (1.0 if args.speed is None else args.speed)
    print(f"re-emitting {len(tl.frames)} frames ({tl.duration_s:.1f} s) to udp {host}:{port} "
          f"at {'max' if speed <= 0 else f'{speed:g}x'} pace"
          f"{'' if key is None else f', signed afresh (key id {key.key_id})'}", flush=True)
    fox = _start_foxglove(args, p, speed, stop.event, tl.frames[0].t_us * 1e-6 if tl.frames else None)
    if fox is not None and fox[0] is None:
        return 2
    st = emit_live(tl, host, port, speed=speed, stop=stop.event, exclude_sysids=set(args.exclude_sysid), signing_key=key)
    if fox is not None:
        fox[1].join()
        print(f"served {fox[2][0] if fox[2] else 0} ticks to Foxglove; {fox[0].close()}")
    print(f"sent {st.frames_sent} frames ({st.bytes_sent} bytes) in {st.wall_time_s:.1f} s"
          f"{', interrupted' if st.interrupted else ''}; send errors {st.send_errors}, max lag {st.max_lag_s * 1e3:.1f} ms"
          + ("" if key is None else f"; signed {st.signed}, not signable (MAVLink 1 / unknown message) {st.unsignable}"))
    if st.interrupted:
        return 130
    return 3 if damaged else 0


def _start_foxglove(args: argparse.Namespace, folder: Path, speed: float, stop: threading.Event,
                    t0_unix_s: float | None) -> tuple[Any, Any, list[int]] | None:
    """``--foxglove``: the live view and a thread feeding it the recording's ticks; None when not
    asked for, (None, None, []) after printing why it cannot start."""
    if args.foxglove is None:
        return None
    from cduuf_mav.foxglove_view.live import LiveView, LiveViewError
    from cduuf_mav.foxglove_view.replay import builder_for_recording, serve_ticks
    from cduuf_mav.recording.manifest import MANIFEST, RecordingError

    if not (folder.is_dir() and (folder / MANIFEST).exists()):
        print(f"cduuf replay: --foxglove needs a recording folder (its fleet.mcap), not {folder}", file=sys.stderr)
        return None, None, []
    try:
        live = LiveView(builder_for_recording(folder), port=args.foxglove, host=args.foxglove_host)
    except (LiveViewError, RecordingError, OSError) as exc:
        print(f"cduuf replay: {exc}", file=sys.stderr)
        return None, None, []
    print(f"Foxglove live view on {live.url}", flush=True)
    count: list[int] = []
    th = threading.Thread(target=lambda: count.append(serve_ticks(folder, live, speed=speed, stop=stop,
                                                                   t0_recorded_unix_s=t0_unix_s)),
                          name="cduuf-replay-foxglove", daemon=True)
    th.start()
    return live, th, count


def _make_mapping(args: argparse.Namespace) -> int:
    from cduuf_mav.recording.manifest import MANIFEST, TLOG, read_manifest
    from cduuf_mav.recording.tlog import read_tlog
    from cduuf_mav.replay.tlog_source import mapping_template

    p = Path(args.recording)
    tlog = (read_manifest(p).tlog_path if (p / MANIFEST).exists() else p / TLOG) if p.is_dir() else p
    if not tlog.is_file():
        print(f"cduuf replay: {tlog}: no such .tlog", file=sys.stderr)
        return 2
    if args.make_mapping.exists():
        print(f"cduuf replay: {args.make_mapping} exists; not overwritten", file=sys.stderr)
        return 2
    tl = read_tlog(tlog)
    if not tl.frames:
        print(f"cduuf replay: {tlog}: not a MAVLink recording: no MAVLink frame in its {tl.size_bytes} bytes; "
              "nothing written", file=sys.stderr)
        return 2
    text = mapping_template(tl)
    if "[[uav]]" not in text and "[[usv]]" not in text:
        print(f"cduuf replay: {tlog}: no vehicle with a position (LOCAL_POSITION_NED or GLOBAL_POSITION_INT) in its "
              f"{len(tl.frames)} MAVLink frames: nothing to map; nothing written", file=sys.stderr)
        return 2
    args.make_mapping.write_text(text)
    print(f"wrote {args.make_mapping}: fill in the feature values, then cduuf replay {tlog} --mapping {args.make_mapping}")
    return 0


def _as_recorded(args: argparse.Namespace) -> int:
    """``--as-recorded``: the run folder of the recorded decisions (no controller)."""
    from cduuf_mav.recording.manifest import RecordingError
    from cduuf_mav.recording.rebuild import rebuild_run_folder

    if args.mapping is not None or args.check or args.config is not None or args.sets or args.jobs != 1:
        print("cduuf replay: --as-recorded runs no controller: --mapping, --check, --config, --set and --jobs do not "
              "apply", file=sys.stderr)
        return 2
    src = Path(args.recording).resolve()
    name = src.parent.name if src.name == "recording" else src.stem
    out = args.out if args.out is not None else Path("runs") / f"rebuilt-{name}"
    try:
        rb, paths = rebuild_run_folder(args.recording, out, figures=not args.no_figures)
    except (RecordingError, ValueError, OSError) as exc:
        print(f"cduuf replay: {exc}", file=sys.stderr)
        return 2
    for issue in rb.issues:
        print(f"cduuf replay: {'error' if rb.damaged else 'warning'}: {issue}", file=sys.stderr)
    t = rb.trajectory
    print(f"rebuilt {t.n_ticks} recorded ticks (t = {t.t_s[0]:.2f}-{t.t_s[-1]:.2f} s) of {args.recording} as recorded; "
          f"wrote {out}/: " + ", ".join(sorted(p.name for p in paths.values())))
    return 3 if rb.damaged else 0


def main(argv: list[str]) -> int:
    """Entry point of ``cduuf replay``; returns the exit status."""
    return run_main("cduuf replay", build_parser(), _main, argv)


def _main(args: argparse.Namespace, interrupted: StopRequest) -> int:
    if args.speed is not None and not args.speed > 0:
        print(f"cduuf replay: --speed must be > 0, got {args.speed}", file=sys.stderr)
        return 2
    if args.jobs < 1 or args.warmup < 0:
        print("cduuf replay: --jobs must be >= 1 and --warmup >= 0", file=sys.stderr)
        return 2
    if args.foxglove is not None and not args.live:
        print("cduuf replay: --foxglove serves a replay live: use it with --live", file=sys.stderr)
        return 2
    if args.live:
        return _live(args, interrupted)
    if args.make_mapping is not None:
        return _make_mapping(args)
    if args.as_recorded:
        return _as_recorded(args)
    speed = None if args.as_fast_as_possible else args.speed
    started: list[bool] = []
    figs = None
    if not args.no_figures:  # started now: it loads matplotlib while the replay runs
        from cduuf_mav.figure_process import FigureProcess

        figs = FigureProcess()
    try:
        return _replay(args, interrupted, speed, started, figs)
    finally:
        if figs is not None:
            figs.close()


def _replay(args: argparse.Namespace, interrupted: StopRequest, speed: float | None, started: list[bool],
            figs: Any) -> int:
    """The replay itself (``figs``: the figure process, or None without figures)."""
    from cduuf_mav.config import ConfigError
    from cduuf_mav.recording.manifest import RecordingError
    from cduuf_mav.replay.run import run_replay, write_outputs
    from cduuf_mav.replay.tlog_source import MappingError

    def stop_polled() -> bool:
        """The replay's stop poll (before every tick): says once on stderr that ticking began."""
        if not started:
            started.append(True)
            print("cduuf replay: replaying (Ctrl-C or SIGTERM stops and writes what was replayed)", file=sys.stderr,
                  flush=True)
        return interrupted.is_set()

    try:
        overrides = parse_set(args.sets)
        run = run_replay(args.recording, config_path=args.config, overrides=overrides, mapping_path=args.mapping,
                         tick_hz=args.tick_hz, speed=speed, setpoint_tol_mps2=args.tol, stop=stop_polled,
                         jobs=args.jobs, warmup_ticks=args.warmup)
    except ConfigError as exc:
        hint = "" if args.config else " (the recording's configuration does not load in this version: pass --config FILE)"
        print(f"cduuf replay: {exc}{hint}", file=sys.stderr)
        return 2
    except (RecordingError, MappingError, ValueError, OSError) as exc:
        print(f"cduuf replay: {exc}", file=sys.stderr)
        return 2
    for issue in run.issues:
        print(f"cduuf replay: {'error' if run.damaged else 'warning'}: {issue}", file=sys.stderr)
    s = run.summary()
    src = Path(args.recording).resolve()
    name = src.parent.name if src.name == "recording" else src.stem
    out = args.out if args.out is not None else Path("runs") / f"replay-{name}"
    paths = write_outputs(run, out, figures=not args.no_figures, figure_process=figs)
    sp = s["setpoint_diff_mps2"]
    print(f"replayed {s['ticks']} ticks ({s['recorded_duration_s']:.1f} s recorded) of {run.source} on {s['backend']}"
          f" in {s['wall_time_s']:.2f} s ({s['ticks_per_s'] or 0:.0f} ticks/s, {s['real_time_factor'] or 0:.1f}x real time)"
          f"{'  INTERRUPTED' if s['interrupted'] else ''}")
    if s["assignment_compared_ticks"]:
        print(f"assignment: {s['assignment_mismatch_ticks']} of {s['assignment_compared_ticks']} ticks differ"
              + (f" (first at t = {s['first_assignment_mismatch']['t_s']:.2f} s)" if s["first_assignment_mismatch"] else ""))
    else:
        print("assignment: nothing recorded to compare with")
    if sp:
        print(f"setpoints: {s['setpoint_mismatch_ticks']} of {s['setpoint_compared_ticks']} ticks differ by more than "
              f"{s['setpoint_tol_mps2']:g} m/s^2 (diff median {sp['median']:.3g}, p95 {sp['p95']:.3g}, max {sp['max']:.3g})")
    else:
        print("setpoints: nothing recorded to compare with")
    if figs is not None and figs.submitted:
        sys.stdout.flush()
        done = figs.wait("cduuf replay", stop=interrupted.is_set)
        paths.update(done.paths)
        for note in done.notes():
            print(f"cduuf replay: {note}", file=sys.stderr)
    print(f"decisions {'IDENTICAL' if s['identical'] else 'differ'}; wrote {out}/: "
          + ", ".join(sorted(p.name for p in paths.values())))
    if s["interrupted"] or interrupted.is_set():
        return 130
    if run.damaged:
        return 3
    if args.check and not s["identical"]:
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main(sys.argv[1:]))

