"""``cduuf usv``: run a scenario's emulated USVs, publishing their state over Zenoh."""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time

from cduuf_mav.commands.options import add_scenario, add_wall_time, positive
from cduuf_mav.commands.skeleton import StopRequest, add_log_level, deprecated, make_parser, run_main
from cduuf_mav.scenario import ScenarioError, load_scenario
from cduuf_mav.usv_schema import DEFAULT_FLEET, check_fleet, usv_state_selector
from cduuf_mav.zenoh_config import ZenohConfigError, add_zenoh_arguments, open_session, options_from_args


def build_parser() -> argparse.ArgumentParser:
    p = make_parser(
        "cduuf usv",
        "Run a scenario's USVs: each follows its path and publishes its state and landing\n"
        "features on cduuf/<fleet>/usv/<id>/state (JSON, schema cduuf.usv_state.v1); scripted\n"
        "events (feature changes, silent, resume) apply at their time.",
    )
    add_scenario(p, required=True)
    p.add_argument("--fleet", default=DEFAULT_FLEET, help="fleet name in the key space (default: %(default)s)")
    a = p.add_argument("--publish-hz", dest="publish_hz", type=positive, default=10.0, metavar="HZ",
                       help="state samples published per second per USV (default: %(default)s)")
    deprecated(p, "--rate-hz", a)
    p.add_argument("--usv", type=int, action="append", metavar="ID", help="run only this USV id (repeatable)")
    p.add_argument(
        "--epoch",
        type=float,
        default=None,
        metavar="UNIX_S",
        help="Unix time of mission time 0, shared by every process of a run (default: now)",
    )
    add_wall_time(p)
    p.add_argument("--truth", default=None, metavar="FILE",
                   help="write every USV's true position at each period to FILE (CSV, cduuf_mav/truth.py; flushed every second)")
    p.add_argument("-v", "--verbose", action="store_true", help="log every second what is published (--log-level INFO)")
    add_zenoh_arguments(p)
    add_log_level(p)
    return p


def main(argv: list[str]) -> int:
    """Entry point; returns the exit status (2 on bad options, 130 when stopped by a signal,
    0 at the end of --wall-time)."""
    return run_main("cduuf usv", build_parser(), _main, argv)


def _main(args: argparse.Namespace, stop_request: StopRequest) -> int:
    if args.verbose:
        logging.getLogger().setLevel(logging.INFO)
    try:
        check_fleet(args.fleet)
        scenario = load_scenario(args.scenario)
        opts = options_from_args(args)
    except (ScenarioError, ZenohConfigError, ValueError) as exc:
        print(f"cduuf usv: {exc}", file=sys.stderr)
        return 2

    from sitl.usv import UsvEmulator

    stop = stop_request.event
    try:
        session = open_session(opts)
    except ZenohConfigError as exc:
        print(f"cduuf usv: {exc}", file=sys.stderr)
        return 2
    try:
        emu = UsvEmulator(
            scenario, session, fleet=args.fleet, rate_hz=args.publish_hz, epoch_unix_s=args.epoch, usv_ids=args.usv
        )
        if args.truth is not None:
            emu.record_truth(args.truth)
    except (ValueError, OSError) as exc:
        print(f"cduuf usv: {exc}", file=sys.stderr)
        session.close()
        return 2
    print(
        f"cduuf usv: {len(emu.usv_ids)} USVs of {scenario.name} at {args.publish_hz:g} Hz on "
        f"{usv_state_selector(args.fleet)} (epoch {emu.epoch_unix_s:.3f})",
        flush=True,
    )
    thread = threading.Thread(target=emu.run, args=(args.wall_time_s, stop), daemon=True)
    thread.start()
    try:
        last = emu.published
        while thread.is_alive():
            thread.join(1.0)
            if args.verbose:
                logging.info("t=%.1f s published %d samples/s", emu.mission_time(), emu.published - last)
                last = emu.published
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        thread.join(2.0)
        emu.stop()
        t0 = time.monotonic()
        session.close()
        logging.debug("session closed in %.2f s", time.monotonic() - t0)
    return 0
