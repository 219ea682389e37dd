"""``cduuf gcs``: the ground station, flying a scenario's fleet over MAVLink and Zenoh.

UAV i (1-based) is reached on UDP ``--host``:``--api-port-base`` + i - 1 (14540 + i - 1, where a
PX4 SITL instance or ``cduuf sitl`` sends its API link); the USVs are read from Zenoh fleet
``--fleet``. The controller configuration is the default profile, then ``--config FILE``, then
the scenario's [controller] table, then every ``--set key=value``. Events (connecting, ready,
started, progress, touchdown, end) are printed as text on stderr, or as JSON lines on stdout with
``--events json`` (what ``cduuf up`` reads). With ``--out DIR`` the run folder gets
trajectory.csv / ticks.csv / summary.json / figures from what was measured over the wire, and
the recording (manifest.json, mavlink.tlog, fleet.mcap) unless ``--no-record``.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

from cduuf_mav.commands.common import parse_set
from cduuf_mav.commands.options import add_mission_time, add_scenario, add_tick_hz, port, positive
from cduuf_mav.commands.skeleton import StopRequest, add_log_level, make_parser, run_main

DEFAULT_RATE_HZ = 25.0


def add_link_arguments(ap: argparse.ArgumentParser) -> None:
    """Options shared by ``cduuf gcs`` and ``cduuf up``."""
    ap.add_argument("--link", choices=("pymavlink", "mavsdk"), default="pymavlink",
                    help="vehicle-link implementation (default pymavlink)")
    add_tick_hz(ap, DEFAULT_RATE_HZ, f"controller ticks per second (default {DEFAULT_RATE_HZ:g})", old="--rate-hz")
    ap.add_argument("--config", type=Path, default=None, metavar="FILE", help="controller configuration TOML")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="override one controller configuration key (repeatable)")
    add_mission_time(ap, old="--time-limit")
    ap.add_argument("--fleet", default="default", help="Zenoh fleet name (default: default)")
    ap.add_argument("--no-align", action="store_true",
                    help="do not shift the ticks' phase to just after the UAV telemetry arrives (docs/gcs.md)")
    ap.add_argument("--tick-trigger", choices=("telemetry", "clock"), default="telemetry",
                    help="telemetry (default, pymavlink link): start each tick as soon as the UAV samples due in its "
                         "slot are in, within 3 ms of its scheduled time; clock: at its scheduled time, ~3 ms after "
                         "the telemetry burst (docs/gcs.md)")
    ap.add_argument("--no-record", action="store_true", help="do not write the recording (tlog + MCAP)")
    ap.add_argument("--rt-priority", type=int, default=0, metavar="N",
                    help="run the control loop thread under SCHED_FIFO at priority N (1-99; needs root or "
                         "CAP_SYS_NICE; best effort, logged if refused; default 0: off). Cuts the tick's tail "
                         "under CPU load (docs/gcs.md)")
    ap.add_argument("--no-figures", action="store_true", help="do not write the PNG figures")


def _cpu(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a CPU number: {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"CPU numbers are >= 0, got {v}")
    return v


def build_parser() -> argparse.ArgumentParser:
    from cduuf_mav.zenoh_config import add_zenoh_arguments

    ap = make_parser("cduuf gcs", __doc__)
    add_scenario(ap)
    f = ap.add_argument_group("explicit fleet (instead of --scenario)")
    f.add_argument("--uavs", type=int, default=None, metavar="N", help="number of UAVs (features from their LF_* parameters)")
    f.add_argument("--usvs", type=int, default=None, metavar="M", help="number of USVs (ids 1..M on Zenoh)")
    f.add_argument("--features", default="size_m:ge,energy_wh:ge", metavar="NAME:RULE,...",
                   help="landing features and rules (ge / le), default the paper's size_m:ge,energy_wh:ge")
    ap.add_argument("--out", type=Path, default=None, metavar="DIR",
                    help="run folder (default: runs/gcs-<scenario>-<UTC time>)")
    add_link_arguments(ap)
    g = ap.add_argument_group("vehicles")
    g.add_argument("--host", default="127.0.0.1", help="local address to listen on for the UAVs (default 127.0.0.1)")
    g.add_argument("--api-port-base", type=port, default=14540, metavar="PORT",
                   help="this ground station's UDP port of UAV 1; UAV i uses base + i - 1 (default 14540)")
    g.add_argument("--connect-timeout", type=positive, default=20.0, metavar="S", help="wait for every UAV this long (default 20 s)")
    g.add_argument("--usv-wait", type=positive, default=20.0, metavar="S", help="wait for every USV this long (default 20 s)")
    r = ap.add_argument_group("rules (docs/gcs.md)")
    r.add_argument("--usv-stale", type=positive, default=0.5, metavar="S",
                   help="floor of a USV's stale limit: stale when its newest sample is older than max(this, "
                        "--usv-stale-k x its smoothed arrival interval) (default 0.5 s; docs/zenoh.md)")
    r.add_argument("--usv-stale-k", type=positive, default=5.0, metavar="K",
                   help="a USV is stale after K of its smoothed arrival intervals (default 5)")
    r.add_argument("--usv-accel-max", type=positive, default=1.0, metavar="MPS2",
                   help="a_max of a USV's error bound 0.5 a_max a^2 at sample age a (default 1 m/s^2)")
    r.add_argument("--usv-error-bound", type=positive, default=0.5, metavar="M",
                   help="a USV is used while its error bound is within this (default 0.5 m: 1.0 s of silence)")
    r.add_argument("--clock-skew", type=positive, default=0.5, metavar="S",
                   help="plausibility: a USV or UAV sample measured more than this ahead of our clock is refused "
                        "(default 0.5 s; docs/security.md)")
    r.add_argument("--usv-speed-max", type=positive, default=float("inf"), metavar="MPS",
                   help="plausibility: a USV sample faster than 1.5 x this + 0.5 m/s is refused (default: no bound)")
    r.add_argument("--uav-lost", type=positive, default=0.5, metavar="S", help="a UAV sample older than this means lost (default 0.5 s)")
    r.add_argument("--lost-margin-cap", type=float, default=1.0, metavar="M",
                   help="a lost UAV's growing separation margin stops at this (default 1 m; 0 disables)")
    r.add_argument("--touchdown-error", type=positive, default=0.1, metavar="M", help="touchdown: landing error under (default 0.1 m)")
    r.add_argument("--touchdown-speed", type=positive, default=0.25, metavar="MPS", help="touchdown: relative speed under (default 0.25 m/s)")
    r.add_argument("--touchdown-hold", type=float, default=0.5, metavar="S", help="touchdown: for this long (default 0.5 s)")
    r.add_argument("--linger", type=float, default=1.0, metavar="S", help="keep tracking this long once all are down (default 1 s)")
    k = ap.add_argument_group("when this process goes silent (docs/gcs.md, Keep-alive and re-take)")
    k.add_argument("--no-keepalive", action="store_true",
                   help="no keep-alive process (default on with the pymavlink link: it brakes the UAVs to a stop and "
                        "holds them when this process stalls, freezes or crashes)")
    k.add_argument("--keepalive-give-up", type=positive, default=10.0, metavar="S",
                   help="the keep-alive leaves the UAVs to their own failsafe after this long without us (default 10 s)")
    k.add_argument("--retake-interval", type=float, default=0.5, metavar="S",
                   help="ask a UAV out of offboard (its failsafe's Hold or Land) for offboard again this often (default 0.5 s; 0: never)")
    sg = ap.add_argument_group("security (docs/security.md)")
    sg.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                    help="MAVLink 2 signing with the fleet's key (cduuf keys new FILE; mode 0600): every frame to the "
                         "vehicles signed, only correctly signed frames from them accepted (default: unsigned). "
                         "pymavlink link only: MAVSDK cannot sign")
    ap.add_argument("--events", choices=("text", "json"), default="text",
                    help="text lines on stderr (default) or JSON lines on stdout")
    add_zenoh_arguments(ap)
    ap.add_argument("--loop-cpu", type=_cpu, default=None, metavar="N",
                    help="pin the control loop's thread to CPU N while the mission runs (default: not pinned; "
                         "cduuf up pins it to the last CPU and keeps the emulators off it)")
    from cduuf_mav.foxglove_view.options import add_foxglove_arguments

    add_foxglove_arguments(ap)
    add_log_level(ap)
    return ap


class _Printer:
    """Prints station events as text (stderr) or JSON lines (stdout)."""

    def __init__(self, mode: str) -> None:
        self.mode = mode
        self.lock = threading.Lock()

    def __call__(self, ev: dict[str, Any]) -> None:
        with self.lock:
            if self.mode == "json":
                sys.stdout.write(json.dumps(ev, default=str) + "\n")
                sys.stdout.flush()
                return
            kind = ev.get("event")
            if kind == "progress":
                a = ",".join("-" if x is None else str(x) for x in ev["assignment"])
                line = (f"t {ev['t_s']:6.2f} s  assignment {{{a}}}  landed {ev['landed']}  "
                        f"min dist {ev['min_distance_m']:.2f} m")
                if ev.get("lost"):
                    line += f"  lost UAVs {ev['lost']}"
                if ev.get("stale"):
                    line += f"  stale USVs {ev['stale']}"
                print(line, file=sys.stderr, flush=True)
            elif kind == "ready":
                print(f"gcs: ready (backend {ev.get('backend')})", file=sys.stderr)
                for uav, params in ev.get("params", {}).items():
                    txt = ", ".join(f"{k}={v[0]:g} ({v[1]})" for k, v in params.items())
                    print(f"gcs: UAV {uav}: {txt}", file=sys.stderr)
            else:
                rest = {k: v for k, v in ev.items() if k != "event"}
                print(f"gcs: {kind} {json.dumps(rest, default=str)}", file=sys.stderr, flush=True)


def security_line(security: dict[int, dict[str, int]], key: Any) -> str:
    """One line: signing on or off, and the frames the vehicle links refused, by reason."""
    from cduuf_mav.signing import NOT_REFUSED

    total: dict[str, int] = {}
    for c in security.values():
        for k, v in c.items():
            if k not in NOT_REFUSED:  # accepted, or start-up telemetry
                total[k] = total.get(k, 0) + v
    refused = ", ".join(f"{k} {v}" for k, v in sorted(total.items()) if v) or "none"
    mode = "unsigned" if key is None else f"MAVLink 2 signing on (key id {key.key_id})"
    return f"security: {mode}; frames refused by the vehicle links: {refused}"


def main(argv: list[str]) -> int:
    """Entry point of ``cduuf gcs``; returns the exit status (2 on bad input, 1 on a failure
    or a failed mission (:mod:`cduuf_mav.gcs.verdict`), 130 when stopped)."""
    return run_main("cduuf gcs", build_parser(), _main, argv)


def _main(args: argparse.Namespace, stop: StopRequest) -> int:
    from cduuf_mav.altitude import altitude_limits, altitude_summary
    from cduuf_mav.config import ConfigError, load_config
    from cduuf_mav.gcs.snapshot import StaleRules
    from cduuf_mav.gcs.station import (
        GcsError,
        GcsSettings,
        GroundStation,
        explicit_fleet,
        summary_extras,
        write_vehicles_csv,
    )
    from cduuf_mav.gcs.touchdown import TouchdownRules
    from cduuf_mav.gcs.verdict import mission_verdict
    from cduuf_mav.results import format_summary, summarize
    from cduuf_mav.run_folder import write_run
    from cduuf_mav.scenario import ScenarioError, load_scenario
    from cduuf_mav.signing import SigningKeyError, load_key
    from cduuf_mav.usv_schema import check_fleet
    from cduuf_mav.zenoh_config import ZenohConfigError, options_from_args

    signing_key = None
    try:
        if args.signing_key is not None:
            if args.link != "pymavlink":
                from cduuf_mav.gcs.station import MAVSDK_NO_SIGNING

                raise ValueError(f"--signing-key with --link {args.link}: {MAVSDK_NO_SIGNING}")
            signing_key = load_key(args.signing_key)
    except (SigningKeyError, ValueError) as exc:
        print(f"cduuf gcs: {exc}", file=sys.stderr)
        return 2
    try:
        if (args.scenario is None) == (args.uavs is None or args.usvs is None):
            raise ValueError("give either --scenario NAME, or --uavs N and --usvs M")
        if args.scenario is not None:
            scenario = load_scenario(args.scenario)
        else:
            feats = [tuple(x.split(":", 1)) if ":" in x else (x, "ge") for x in args.features.split(",") if x]
            if not feats or any(r not in ("ge", "le") or not n for n, r in feats):
                raise ValueError(f"--features {args.features!r}: expected NAME:ge|le,...")
            scenario = explicit_fleet(args.uavs, args.usvs, feats, args.mission_time_s or 600.0)
        config = load_config(args.config, {**scenario.controller, **parse_set(args.sets)})
        check_fleet(args.fleet)
        zopts = options_from_args(args)
        if args.touchdown_hold < 0 or args.linger < 0 or not args.lost_margin_cap >= 0:
            raise ValueError("--touchdown-hold, --linger and --lost-margin-cap must be >= 0")
        if args.api_port_base + len(scenario.uavs) - 1 > 65535:
            raise ValueError("--api-port-base too high for the fleet")
    except (ScenarioError, ConfigError, ZenohConfigError, GcsError, ValueError) as exc:
        print(f"cduuf gcs: {exc}", file=sys.stderr)
        return 2
    out = args.out if args.out is not None else Path("runs") / f"gcs-{scenario.name}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"
    settings = GcsSettings(
        link=args.link, rate_hz=args.tick_hz, host=args.host, api_port_base=args.api_port_base, fleet=args.fleet,
        zenoh=zopts, time_limit_s=args.mission_time_s, linger_s=args.linger, usv_stale_s=args.usv_stale,
        usv_stale_k=args.usv_stale_k, usv_accel_max_mps2=args.usv_accel_max, usv_error_bound_m=args.usv_error_bound,
        clock_skew_s=args.clock_skew, usv_speed_max_mps=args.usv_speed_max,
        stale=StaleRules(uav_lost_after_s=args.uav_lost, lost_margin_cap_m=args.lost_margin_cap),
        touchdown=TouchdownRules(args.touchdown_error, args.touchdown_speed, args.touchdown_hold),
        connect_timeout_s=args.connect_timeout, usv_wait_s=args.usv_wait,
        require_vehicle_features=args.scenario is None, align_to_telemetry=not args.no_align,
        tick_trigger=args.tick_trigger,
        realtime_priority=max(0, min(99, args.rt_priority)), loop_cpu=args.loop_cpu,
        keepalive=not args.no_keepalive, keepalive_give_up_s=args.keepalive_give_up,
        retake_interval_s=max(0.0, args.retake_interval),
        signing_key=signing_key,
    )
    printer = _Printer(args.events)
    recorder = None
    if not args.no_record:
        from cduuf_mav.recording import Recorder, RecordingError

        try:
            recorder = Recorder(out / "recording", scenario.name, config, feature_rules=scenario.feature_rules,
                                source="gcs", datum=scenario.datum, extra={"link": args.link, "rate_hz": args.tick_hz,
                                                     "api_port_base": args.api_port_base, "fleet": args.fleet, "datum": list(scenario.datum),
                                                     "signing": None if signing_key is None else {"key_id": signing_key.key_id}})
        except RecordingError as exc:
            print(f"cduuf gcs: {exc}", file=sys.stderr)
            return 2
    from cduuf_mav.foxglove_view.live import LiveViewError
    from cduuf_mav.foxglove_view.options import live_view_from_args

    try:  # --foxglove: the live view, fed by the station after each tick's sends
        live = live_view_from_args(args, scenario, config, avoid_cpu=args.loop_cpu)
    except LiveViewError as exc:
        print(f"cduuf gcs: {exc}", file=sys.stderr)
        if recorder is not None:
            recorder.close()
        return 2
    if live is not None:
        print(f"gcs: Foxglove live view on {live.url}", file=sys.stderr, flush=True)
    try:
        station = GroundStation(scenario, config, settings, on_event=printer, recorder=recorder, live=live)
    except GcsError as exc:
        print(f"cduuf gcs: {exc}", file=sys.stderr)
        return 2

    stop.on_stop(station.stop_event.set)  # a second signal: KeyboardInterrupt (stop waiting)
    outcome = None
    status = 0
    try:
        station.setup()
        outcome = station.run()
    except GcsError as exc:
        print(f"cduuf gcs: {exc}", file=sys.stderr)
        status = 1
    except KeyboardInterrupt:
        print("cduuf gcs: interrupted", file=sys.stderr)
        status = 130
    finally:
        station.close()
        if recorder is not None:
            recorder.close()
        if live is not None:
            live.close()
    if outcome is None:
        return status or 1
    if outcome.ticks == 0:
        print(f"cduuf gcs: stopped before the mission started ({outcome.reason}); UAVs commanded to land", file=sys.stderr)
        return 130
    traj = outcome.recorder.trajectory()
    altitude = altitude_summary(traj, altitude_limits(config))
    verdict = mission_verdict(traj, {u: (td.usv_id, td.t_s) for u, td in outcome.touchdowns.items()}, outcome.reason,
                              config.d_min_m, outcome.lost_uavs, lost_at_end=outcome.lost_at_end,
                              sea_contacts=altitude["contacts"])
    summary = {"scenario": scenario.name, "profile": config.profile, "cbf_enabled": config.cbf_enabled,
               **summarize(traj, d_min_m=config.d_min_m), "altitude": altitude,
               **summary_extras(outcome, settings, station.uav_ids),
               "verdict": {"ok": verdict.ok, "reasons": list(verdict.reasons)}}
    paths = write_run(out, traj, summary, figures=not args.no_figures, d_min_m=config.d_min_m,
                      title=f"{scenario.name} over {args.link}")
    write_vehicles_csv(Path(out) / "vehicles.csv", station.uav_ids, outcome.vehicle_rows)
    text = format_summary(summary) + "\n" + verdict.line + "\n" + security_line(outcome.security, signing_key)
    tds = outcome.touchdowns
    td_line = "touchdowns: " + ("  ".join(f"UAV{u}->USV{tds[u].usv_id} at {tds[u].t_s:.2f} s" for u in sorted(tds)) or "none")
    if args.events == "json":
        printer({"event": "summary", "out": str(out), "summary_json": str(paths["summary"]), "text": text + "\n" + td_line,
                 "ok": verdict.ok, "verdict": verdict.line})
    else:
        print(f"scenario {scenario.name}  link {args.link}  rate {args.tick_hz:g} Hz  end: {outcome.reason}")
        print(text)
        print(td_line)
        print(f"wrote {out}/: " + ", ".join(p.name for p in paths.values()))
    if not verdict.ok:
        print(f"cduuf gcs: {verdict.line}", file=sys.stderr)
        if status == 0:
            status = 130 if outcome.reason == "stopped" else 1
    return status
