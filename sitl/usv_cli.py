"""``cduuf usv``: run a scenario's emulated USVs, publishing their state over Zenoh."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time

from cduuf_mav.scenario import ScenarioError, load_scenario
from cduuf_mav.usv_schema import DEFAULT_FLEET, check_fleet, usv_state_selector
from cduuf_mav.zenoh_config import ZenohConfigError, add_zenoh_arguments, open_session, options_from_args


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cduuf usv",
        description="Run a scenario's USVs: each follows its path and publishes its state and landing "
        "features on cduuf/<fleet>/usv/<id>/state (JSON, schema cduuf.usv_state.v1); scripted events "
        "(feature changes, silent, resume) apply at their time.",
    )
    p.add_argument("--scenario", required=True, help="packaged scenario name or path to a .toml file")
    p.add_argument("--fleet", default=DEFAULT_FLEET, help="fleet name in the key space (default: %(default)s)")
    p.add_argument("--rate-hz", type=float, default=10.0, help="samples per second per USV (default: %(default)s)")
    p.add_argument("--usv", type=int, action="append", metavar="ID", help="run only this USV id (repeatable)")
    p.add_argument(
        "--epoch",
        type=float,
        default=None,
        metavar="UNIX_S",
        help="Unix time of mission time 0, shared by every process of a run (default: now)",
    )
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: run until stopped)")
    p.add_argument("--truth", default=None, metavar="FILE",
                   help="write every USV's true position at each period to FILE (CSV, cduuf_mav/truth.py; flushed every second)")
    p.add_argument("-v", "--verbose", action="store_true", help="log every second what is published")
    add_zenoh_arguments(p)
    return p


def main(argv: list[str]) -> int:
    """Entry point; returns the exit status (2 on bad options)."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        check_fleet(args.fleet)
        scenario = load_scenario(args.scenario)
        opts = options_from_args(args)
        if args.duration is not None and not args.duration > 0:
            raise ValueError("--duration must be > 0")
    except (ScenarioError, ZenohConfigError, ValueError) as exc:
        print(f"cduuf usv: {exc}", file=sys.stderr)
        return 2

    from sitl.usv import UsvEmulator

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        session = open_session(opts)
    except ZenohConfigError as exc:
        print(f"cduuf usv: {exc}", file=sys.stderr)
        return 2
    try:
        emu = UsvEmulator(
            scenario, session, fleet=args.fleet, rate_hz=args.rate_hz, epoch_unix_s=args.epoch, usv_ids=args.usv
        )
        if args.truth is not None:
            emu.record_truth(args.truth)
    except (ValueError, OSError) as exc:
        print(f"cduuf usv: {exc}", file=sys.stderr)
        session.close()
        return 2
    print(
        f"cduuf usv: {len(emu.usv_ids)} USVs of {scenario.name} at {args.rate_hz:g} Hz on "
        f"{usv_state_selector(args.fleet)} (epoch {emu.epoch_unix_s:.3f})",
        flush=True,
    )
    thread = threading.Thread(target=emu.run, args=(args.duration, stop), daemon=True)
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
