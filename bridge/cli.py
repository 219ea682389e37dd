"""``cduuf bridge``: a real USV's MAVLink telemetry onto the fleet's Zenoh key space."""

from __future__ import annotations

import argparse
import logging
import sys
import threading

from cduuf_mav.commands.options import add_scenario, positive
from cduuf_mav.commands.skeleton import StopRequest, add_log_level, deprecated, make_parser, run_main
from cduuf_mav.usv_schema import DEFAULT_FLEET, check_fleet, usv_state_key
from cduuf_mav.zenoh_config import ZenohConfigError, add_zenoh_arguments, open_session, options_from_args


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated numbers, got {text!r}")
    return vals


def parse_features(text: str) -> dict[str, float]:
    """``size_m=1,energy_wh=200`` -> ``{"size_m": 1.0, "energy_wh": 200.0}``."""
    out: dict[str, float] = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        name, sep, value = item.partition("=")
        try:
            if not sep or not name:
                raise ValueError
            out[name.strip()] = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"--features: expected NAME=VALUE[,NAME=VALUE...], got {item!r}") from None
    return out


def build_parser() -> argparse.ArgumentParser:
    p = make_parser(
        "cduuf bridge",
        "Publish a real USV's MAVLink telemetry (ArduPilot Rover / PX4 boat: GLOBAL_POSITION_INT,\n"
        "LOCAL_POSITION_NED, BATTERY_STATUS) as its USV state on cduuf/<fleet>/usv/<id>/state.",
    )
    p.add_argument("--mavlink", required=True, metavar="URL", help="pymavlink URL, e.g. udpin:0.0.0.0:14550, tcp:10.0.0.5:5760, /dev/ttyUSB0,57600")
    p.add_argument("--usv-id", type=int, required=True, help="the USV's fleet id (1-based)")
    p.add_argument("--fleet", default=DEFAULT_FLEET, help="fleet name (default: %(default)s)")
    p.add_argument("--features", type=parse_features, default={}, metavar="NAME=V,...", help="landing features, e.g. size_m=1,energy_wh=200 (default: the vehicle's LF_<NAME> parameters)")
    p.add_argument("--feature-names", default="size_m,energy_wh", metavar="A,B", help="the fleet's feature names (default: %(default)s)")
    p.add_argument("--datum", type=lambda t: _floats(t, 3, "--datum"), default=None, metavar="LAT,LON,ALT", help="fleet ENU origin (deg, deg, m); default: the scenario's")
    add_scenario(p, use=": take the datum and feature names from it")
    p.add_argument("--sysid", type=int, default=None, help="bridge only this MAVLink system id (default: the first boat heard)")
    p.add_argument("--energy-from-battery", action="store_true", help="scale energy_wh by BATTERY_STATUS battery_remaining")
    p.add_argument("--keep-altitude", action="store_true", help="publish the geodetic height as z (default: z = 0, the sea surface)")
    p.add_argument("--local-origin", type=lambda t: _floats(t, 3, "--local-origin"), default=None, metavar="E,N,U", help="ENU position (m) of the EKF origin, for LOCAL_POSITION_NED without a GNSS fix")
    a = p.add_argument("--publish-hz", dest="max_rate_hz", type=positive, default=50.0, metavar="HZ",
                       help="publish the USV state at most this many times per second (default: %(default)s)")
    deprecated(p, "--max-rate-hz", a)
    p.add_argument("--epoch", type=float, default=None, metavar="UNIX_S", help="Unix time of mission time 0 (default: now)")
    p.add_argument("--stream-hz", type=float, default=10.0, metavar="HZ",
                   help="MAVLink position messages per second asked of the vehicle (default: %(default)s)")
    p.add_argument("--no-request-streams", action="store_true", help="do not send SET_MESSAGE_INTERVAL requests")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing with the fleet's key (mode 0600; docs/security.md): everything sent to the boat "
                        "signed, unsigned or wrongly signed frames from it ignored (PX4's exceptions aside); default off")
    p.add_argument("-v", "--verbose", action="store_true", help="log the bridge's status every 5 s (--log-level INFO)")
    add_zenoh_arguments(p)
    add_log_level(p)
    return p


def main(argv: list[str]) -> int:
    """Entry point; returns the exit status (2 on bad options, 130 when stopped by a signal)."""
    return run_main("cduuf bridge", build_parser(), _main, argv)


def _main(args: argparse.Namespace, stop_request: StopRequest) -> int:
    if args.verbose:
        logging.getLogger().setLevel(logging.INFO)
    try:
        check_fleet(args.fleet)
        usv_state_key(args.fleet, args.usv_id)
        names = tuple(n.strip() for n in args.feature_names.split(",") if n.strip())
        datum = args.datum
        if args.scenario is not None:
            from cduuf_mav.scenario import load_scenario

            sc = load_scenario(args.scenario)
            datum = datum or sc.datum
            names = sc.feature_names
        if datum is None:
            from cduuf_mav.scenario import Scenario

            datum = Scenario(name="default").datum
            logging.warning("no --datum or --scenario: using the default datum %s", datum)
        if not 0 < args.stream_hz <= 1000:
            raise ValueError("--stream-hz must be in (0, 1000]")
        opts = options_from_args(args)
        key = None
        if args.signing_key is not None:
            from cduuf_mav.signing import load_key

            key = load_key(args.signing_key)  # SigningKeyError (a ValueError) says what is wrong
    except (ValueError, ZenohConfigError) as exc:
        print(f"cduuf bridge: {exc}", file=sys.stderr)
        return 2

    from bridge.usv_bridge import UsvBridge, open_mavlink

    stop = stop_request.event
    try:
        conn = open_mavlink(args.mavlink)
    except Exception as exc:  # noqa: BLE001 - bad URL, busy port, missing device
        hint = " (serial links need pyserial: pip install pyserial)" if "serial" in str(exc) else ""
        print(f"cduuf bridge: cannot open {args.mavlink!r}: {exc}{hint}", file=sys.stderr)
        return 2
    if key is not None:
        from cduuf_mav.signing import LINK_ID_BRIDGE, install_signing

        install_signing(conn.mav, key, link_id=LINK_ID_BRIDGE, verify_incoming=True)
    try:
        session = open_session(opts)
    except ZenohConfigError as exc:
        print(f"cduuf bridge: {exc}", file=sys.stderr)
        conn.close()
        return 2
    bridge = None
    try:
        bridge = UsvBridge(
            conn,
            args.usv_id,
            session,
            datum=datum,
            fleet=args.fleet,
            feature_names=names,
            feature_overrides=args.features,
            energy_from_battery=args.energy_from_battery,
            keep_altitude=args.keep_altitude,
            local_origin_enu_m=args.local_origin,
            sysid=args.sysid,
            max_rate_hz=args.max_rate_hz,
            epoch_unix_s=args.epoch,
            request_streams=not args.no_request_streams,
            stream_hz=args.stream_hz,
        )
        print(f"cduuf bridge: {args.mavlink} -> {bridge.key} (datum {datum})", flush=True)
        th = threading.Thread(target=bridge.run, args=(stop,), kwargs={"status_every_s": 5.0 if args.verbose else 0.0}, daemon=True)
        th.start()
        while th.is_alive():
            th.join(0.5)
    except KeyboardInterrupt:
        pass
    except ValueError as exc:
        print(f"cduuf bridge: {exc}", file=sys.stderr)
        return 2
    finally:
        stop.set()
        if bridge is not None:
            bridge.close()
        session.close()
        if key is not None:
            sg = conn.mav.signing
            print(f"cduuf bridge: signing (key id {key.key_id}): {sg.goodsig_count} frames correctly signed, "
                  f"{sg.badsig_count} badly signed, {sg.reject_count} refused unsigned, {sg.unsigned_count} accepted "
                  f"unsigned (RADIO_STATUS, ADSB_VEHICLE, COLLISION)", file=sys.stderr)
        conn.close()
    return 0
