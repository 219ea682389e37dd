"""``cduuf sim``: fly a scenario in-process (no sockets), print a short summary and write the run
folder (trajectory.csv, ticks.csv, summary.json, PNG figures). Exit status 1 when a UAV met the
sea away from every deck (cduuf_mav/altitude.py), 2 on bad input, 130 when stopped."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from cduuf_mav.commands.common import parse_set
from cduuf_mav.commands.options import add_mission_time, add_scenario
from cduuf_mav.commands.skeleton import StopRequest, add_log_level, make_parser, run_main

DESCRIPTION = """Fly a scenario through the controller in-process and write its results.

The controller configuration is the default profile, then --config FILE, then the scenario's
[controller] table, then every --set key=value (values are TOML: 1e-6, true, "gurobi",
[[1,0,0],[0,1,0],[0,0,1]]; a bare word is taken as a string)."""


class _Stopped(Exception):
    """Ctrl-C or SIGTERM arrived during the run."""


def _unwritable(out: Path) -> str | None:
    """Why the run folder ``out`` could not be created or written, or None (checked before the
    run, so a bad --out fails at once)."""
    p = out.absolute()
    while not p.exists():
        p = p.parent
    if not p.is_dir():
        return f"{p} is not a directory"
    if not os.access(p, os.W_OK | os.X_OK):
        return f"{p} is not writable"
    return None


def build_parser() -> argparse.ArgumentParser:
    ap = make_parser("cduuf sim", DESCRIPTION)
    add_scenario(ap, required=True)
    ap.add_argument("--seed", type=int, default=None, help="seed of the random UAV starts (default: the scenario's)")
    ap.add_argument("--out", type=Path, default=None, metavar="DIR",
                    help="run folder to write (default: runs/sim-<scenario>-seed<S>)")
    ap.add_argument("--config", type=Path, default=None, metavar="FILE", help="controller configuration TOML")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="override one controller configuration key (repeatable)")
    ap.add_argument("--sea-state", type=int, default=None, metavar="CODE",
                    help="WMO sea state 0..6 of the USVs' sea, replacing the scenario's [sea] state (0: calm)")
    add_mission_time(ap, old="--duration")
    ap.add_argument("--charge-decision-time", action="store_true",
                    help="each tick's command acts as late as the tick took (measured wall time); ticks the busy "
                         "controller cannot start are missed (see cduuf_mav/sim.py)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--no-figures", action="store_true", help="do not write the PNG figures")
    ap.add_argument("--record", type=Path, default=None, metavar="DIR",
                    help="also record the run (manifest.json, mavlink.tlog, fleet.mcap) into DIR, for cduuf replay")
    add_log_level(ap)
    return ap


def main(argv: list[str]) -> int:
    """Entry point of ``cduuf sim``; returns the exit status (1 on a sea contact, 2 on bad input, 130 when stopped
    by Ctrl-C or SIGTERM)."""
    return run_main("cduuf sim", build_parser(), _run, argv)


def _run(args: argparse.Namespace, stop: StopRequest) -> int:
    import msgspec

    from cduuf_mav.config import ConfigError, load_config
    from cduuf_mav.scenario import ScenarioError, load_scenario

    try:
        scenario = load_scenario(args.scenario)
        if args.mission_time_s is not None:
            scenario = msgspec.structs.replace(scenario, duration_s=args.mission_time_s)
        if args.sea_state is not None:
            scenario = msgspec.structs.replace(scenario, sea=msgspec.structs.replace(scenario.sea, state=args.sea_state,
                                                                                     hs_m=None))
            scenario.validate()
        overrides = {**scenario.controller, **parse_set(args.sets)}
        config = load_config(args.config, overrides)
    except (ScenarioError, ConfigError, ValueError) as exc:
        print(f"cduuf sim: {exc}", file=sys.stderr)
        return 2
    seed = scenario.uav_start.default_seed if args.seed is None else args.seed
    out = args.out if args.out is not None else Path("runs") / f"sim-{scenario.name}-seed{seed}"
    problem = _unwritable(out)
    if problem:
        print(f"cduuf sim: cannot write the run folder {out}: {problem}", file=sys.stderr)
        return 2

    figs = None
    if not args.no_figures:  # started now: it loads matplotlib while the simulation runs
        from cduuf_mav.figure_process import FigureProcess

        figs = FigureProcess()
    try:
        return _fly(args, stop, scenario, config, seed, out, figs)
    finally:
        if figs is not None:
            figs.close()


def _fly(args: argparse.Namespace, stop: StopRequest, scenario: Any, config: Any, seed: int, out: Path,
         figs: Any) -> int:
    """The run itself, after the inputs were checked; ``figs``: the figure process or None."""
    from cduuf_mav.altitude import format_altitude
    from cduuf_mav.results import format_summary
    from cduuf_mav.run_folder import write_run
    from cduuf_mav.sim import simulate
    from cduuf_mav.touchdown import format_touchdowns

    recording = None
    if args.record is not None:
        from cduuf_mav.recording import RecordingError
        from cduuf_mav.recording.sim_hook import open_sim_recording

        try:
            recording = open_sim_recording(scenario, args.record, config, seed)
        except RecordingError as exc:
            print(f"cduuf sim: {exc}", file=sys.stderr)
            return 2

    def check_stop(snap: object, result: object) -> None:
        if recording is not None:
            recording(snap, result)  # type: ignore[arg-type]
        if stop.is_set():
            raise _Stopped

    try:
        res = simulate(scenario, config, seed=seed, progress=False if args.no_progress else None,
                       on_tick=check_stop, charge_decision_time=args.charge_decision_time)
    except (_Stopped, KeyboardInterrupt):
        print("cduuf sim: interrupted, nothing written", file=sys.stderr)
        return 130
    finally:
        if recording is not None:
            recording.close()
    summary = res.summary()
    title = f"{scenario.name} seed {seed}"
    if figs is not None:
        figs.submit(out, res.trajectory, config.d_min_m, title, summary)
    try:
        paths = write_run(out, res.trajectory, summary, figures=False, d_min_m=config.d_min_m, title=title)
    except OSError as exc:
        print(f"cduuf sim: cannot write the run folder {out}: {exc}", file=sys.stderr)
        return 1
    print(f"scenario {scenario.name}  seed {seed}  profile {config.profile}  cbf {config.cbf_enabled}"
          f"  dt {config.dt_s} s  wall {res.wall_time_s:.1f} s")
    print(format_summary(summary))
    alt = summary["altitude"]
    print(format_altitude(alt, summary["uav_ids"]))
    print(f"touchdowns (the touchdown rule, as the ground station's): {summary['landed']} of {len(summary['uav_ids'])}")
    print(format_touchdowns(res.touchdowns, summary["uav_ids"]), flush=True)
    if figs is not None:
        done = figs.wait("cduuf sim", stop=stop.is_set)
        paths.update(done.paths)
        for note in done.notes():
            print(f"cduuf sim: {note}", file=sys.stderr)
    print(f"wrote {out}/: " + ", ".join(p.name for p in paths.values()))
    if stop.is_set():
        return 130
    if alt["sea_contacts_total"]:
        fc = alt["first_sea_contact"]
        print(f"cduuf sim: FAILED: {alt['sea_contacts_total']} sea contact(s) away from every deck (first UAV{fc['uav']} "
              f"at t = {fc['t_s']:.2f} s)", file=sys.stderr)
        return 1
    return 0
