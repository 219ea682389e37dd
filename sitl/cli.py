"""``cduuf sitl``: run N emulated PX4-flavoured UAV autopilots in one process.

Instance i (0-based, from ``--instance``) has system id 1+i and PX4 SITL's ports: API link
from ``--api-local-base``+i (14580) to ``--api-port-base``+i (14540), GCS link from
``--gcs-local-base``+i (18570; 0: an ephemeral port) to ``--gcs-port`` (14550; 0: off). With a
``--scenario`` the UAVs take its landing features, acceleration limits and (seeded) start states; a UAV starting
above the surface is armed and holding position.

``--signing-key FILE``: MAVLink 2 signing as PX4 with signing on (docs/security.md);
``--gcs-sysid`` / ``--gcs-compid`` / ``--gcs-address``: obey only that ground station.
``--stats FILE``: every UAV's input counters (rejects by kind, security) as JSON at exit.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys

from cduuf_mav.commands.options import add_scenario, add_wall_time, port_or_zero, positive
from cduuf_mav.commands.skeleton import StopRequest, add_log_level, deprecated, make_parser, run_main
from sitl.host import (
    DEFAULT_API_LOCAL_BASE,
    DEFAULT_API_REMOTE_BASE,
    DEFAULT_DATUM,
    DEFAULT_GCS_LOCAL_BASE,
    DEFAULT_GCS_PORT,
    Host,
    UavConfig,
)
from sitl.vehicle import Disturbance

log = logging.getLogger("sitl")


def _kv(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    try:
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name}: {value!r} is not a number") from None


def _vec3(text: str) -> tuple[float, float, float]:
    try:
        parts = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z numbers, got {text!r}") from None
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}")
    return parts


def build_parser() -> argparse.ArgumentParser:
    ap = make_parser("cduuf sitl", __doc__)
    ap.add_argument("--count", type=int, default=None, metavar="N",
                    help="number of UAVs (default: all of the scenario's from --instance on, else 1)")
    ap.add_argument("--instance", type=int, default=0, metavar="I",
                    help="first instance index i, 0-based as PX4's (system id 1+i; default 0)")
    add_scenario(ap, use=": the UAVs' features, limits and starts")
    ap.add_argument("--seed", type=int, default=None, help="seed of the scenario's random starts (default: the scenario's)")
    ap.add_argument("--start-on-ground", action="store_true", help="put every UAV on the surface (z = 0), disarmed")
    ap.add_argument("--altitude", type=float, default=0.0, metavar="M",
                    help="without a scenario: start height (m); above 0 the UAVs start armed and holding (default 0)")
    p = ap.add_argument_group("ports")
    a = p.add_argument("--api-port-base", dest="api_remote_base", type=port_or_zero, default=DEFAULT_API_REMOTE_BASE,
                       metavar="PORT", help=f"the ground station's UDP port of instance 0, where its API link sends; "
                                            f"instance i: + i (default {DEFAULT_API_REMOTE_BASE})")
    deprecated(p, "--api-remote-base", a)
    p.add_argument("--api-local-base", type=port_or_zero, default=DEFAULT_API_LOCAL_BASE, metavar="PORT",
                   help=f"this emulator's UDP port of instance 0's API link; instance i: + i (default {DEFAULT_API_LOCAL_BASE})")
    p.add_argument("--gcs-local-base", type=port_or_zero, default=DEFAULT_GCS_LOCAL_BASE, metavar="PORT",
                   help=f"this emulator's UDP port of instance 0's GCS link; instance i: + i (default "
                        f"{DEFAULT_GCS_LOCAL_BASE}; 0: an ephemeral port per UAV, as cduuf up does)")
    p.add_argument("--gcs-port", type=port_or_zero, default=None, metavar="PORT",
                   help=f"where every UAV's GCS link streams, QGroundControl's or MAVProxy's UDP port (default "
                        f"{DEFAULT_GCS_PORT}; 0: no GCS link)")
    p.add_argument("--bind", default="127.0.0.1", metavar="HOST", help="local address to bind (default 127.0.0.1)")
    p.add_argument("--remote-host", default="127.0.0.1", metavar="HOST",
                   help="address of the API and GCS peers (default 127.0.0.1)")
    r = ap.add_argument_group("rates")
    r.add_argument("--physics-hz", type=float, default=100.0, metavar="HZ", help="integration steps per second (default 100)")
    a = r.add_argument("--stream-hz", dest="rate", type=_kv, action="append", default=[], metavar="MSG=HZ",
                       help="API-link telemetry rate of one message, e.g. ATTITUDE=50 (0 = off; repeatable)")
    deprecated(r, "--rate", a)
    a = r.add_argument("--gcs-stream-hz", dest="gcs_rate", type=_kv, action="append", default=[], metavar="MSG=HZ",
                       help="GCS-link telemetry rate of one message, e.g. GLOBAL_POSITION_INT=10 (0 = off; repeatable)")
    deprecated(r, "--gcs-rate", a)
    v = ap.add_argument_group("vehicles")
    v.add_argument("--param", type=_kv, action="append", default=[], metavar="NAME=VALUE",
                   help="parameter override for every UAV, e.g. COM_OF_LOSS_T=0.5 (repeatable)")
    v.add_argument("--accel-limit", type=float, default=None, metavar="MPS2",
                   help="override xi, the acceleration limit (m/s^2), for every UAV")
    v.add_argument("--wind", type=_vec3, default=(0.0, 0.0, 0.0), metavar="E,N,U",
                   help="constant wind disturbance acceleration (m/s^2, ENU; default 0,0,0)")
    v.add_argument("--gust", type=float, default=0.0, metavar="MPS2", help="gust (Gauss-Markov) sigma, m/s^2 (default 0)")
    v.add_argument("--noise-pos", type=float, default=0.0, metavar="M", help="position sensor noise sigma, m (default 0)")
    v.add_argument("--noise-vel", type=float, default=0.0, metavar="MPS", help="velocity sensor noise sigma, m/s (default 0)")
    v.add_argument("--disturbance-seed", type=int, default=0, metavar="N",
                   help="seed of the gusts and sensor noise; UAV i uses N + i (default 0)")
    add_wall_time(ap)
    ap.add_argument("--truth", default=None, metavar="FILE",
                    help="write every UAV's true position to FILE (CSV, cduuf_mav/truth.py; flushed every second)")
    a = ap.add_argument("--truth-hz", dest="truth_rate_hz", type=positive, default=50.0, metavar="HZ",
                        help="truth rows per second of vehicle time (default 50)")
    deprecated(ap, "--truth-rate-hz", a)
    sg = ap.add_argument_group("security (docs/security.md)")
    sg.add_argument("--signing-key", default=None, metavar="FILE",
                    help="MAVLink 2 signing with the fleet's key (mode 0600): every frame sent is signed, only correctly "
                         "signed frames are read (PX4's exceptions: RADIO_STATUS, ADSB_VEHICLE, COLLISION); default off")
    sg.add_argument("--gcs-sysid", type=int, default=None, metavar="N",
                    help="obey commands, setpoints and parameter/mission writes only from system id N (default: any, as PX4)")
    sg.add_argument("--gcs-compid", type=int, default=None, metavar="N", help="... and only from component id N (default: any)")
    sg.add_argument("--gcs-address", default="any", metavar="any|remote|HOST",
                    help="... and only from: any address (default, PX4), the address each link sends to (remote: the "
                         "ground station's own port, PX4 SITL's convention), or HOST (any port of it)")
    ap.add_argument("--stats", default=None, metavar="FILE",
                    help="at exit, write every UAV's input counters (rejects by kind, security) to FILE as JSON")
    add_log_level(ap, "INFO")
    return ap


def configs_from_args(args: argparse.Namespace) -> list[UavConfig]:
    """The UavConfigs the options describe; raises ValueError with a clear message."""
    features: list[dict[str, float]] = []
    limits: list[float] = []
    starts: list[tuple[tuple[float, ...], tuple[float, ...]]] = []
    datum = DEFAULT_DATUM
    if args.scenario is not None:
        from cduuf_mav.scenario import load_scenario

        sc = load_scenario(args.scenario)
        datum = sc.datum
        pos, vel = sc.uav_initial_states(args.seed)
        for k, u in enumerate(sc.uavs):
            features.append(dict(u.features))
            limits.append(u.accel_limit_mps2)
            starts.append((tuple(pos[k]), tuple(vel[k])))
        count = args.count if args.count is not None else len(sc.uavs) - args.instance
        if args.instance < 0 or args.instance + count > len(sc.uavs):
            raise ValueError(f"scenario {sc.name} has {len(sc.uavs)} UAVs; instances "
                             f"{args.instance}..{args.instance + count - 1} do not exist")
    else:
        count = args.count if args.count is not None else 1
    if count < 1 or args.instance < 0 or args.instance + count > 254:
        raise ValueError("need count >= 1 and instances within 0..253 (system ids 1..254)")
    if args.noise_pos < 0 or args.noise_vel < 0 or args.gust < 0:
        raise ValueError("noise and gust sigmas must be >= 0")
    gcs_port = DEFAULT_GCS_PORT if args.gcs_port is None else args.gcs_port
    api_ports = {args.api_remote_base + i for i in range(args.instance, args.instance + count)}
    if gcs_port and gcs_port in api_ports:
        if args.gcs_port is None:
            log.warning("instance %d's API port %d is the GCS port: GCS link disabled (pass --gcs-port)",
                        gcs_port - args.api_remote_base, gcs_port)
            gcs_port = 0
        else:
            raise ValueError(f"--gcs-port {gcs_port} is instance {gcs_port - args.api_remote_base}'s --api-port-base "
                             f"port: move it with --gcs-port or --api-port-base")
    for opt, val in (("--gcs-sysid", args.gcs_sysid), ("--gcs-compid", args.gcs_compid)):
        if val is not None and not 0 <= val <= 255:
            raise ValueError(f"{opt} must be in 0..255, got {val}")
    if not args.gcs_address:
        raise ValueError("--gcs-address: any, remote or a host")
    key = None
    if args.signing_key is not None:
        from cduuf_mav.signing import load_key

        key = load_key(args.signing_key)  # SigningKeyError is a ValueError with a clear message
    params = dict(args.param)
    out = []
    for i in range(args.instance, args.instance + count):
        if features:
            f, lim = features[i], limits[i]
            p0, v0 = starts[i]
        else:
            f, lim = {"size_m": 0.3, "energy_wh": 70.0}, 10.0
            p0, v0 = (5.0 * i, 0.0, max(args.altitude, 0.0)), (0.0, 0.0, 0.0)
        if args.start_on_ground:
            p0, v0 = (p0[0], p0[1], 0.0), (0.0, 0.0, 0.0)
        if args.accel_limit is not None:
            lim = args.accel_limit
        out.append(UavConfig(
            instance=i, position_enu_m=p0, velocity_enu_mps=v0, features=f, accel_limit_mps2=lim,  # type: ignore[arg-type]
            api_remote_base=args.api_remote_base, api_local_base=args.api_local_base,
            gcs_local_base=args.gcs_local_base, gcs_port=gcs_port, bind_host=args.bind,
            remote_host=args.remote_host, api_rates_hz=dict(args.rate), gcs_rates_hz=dict(args.gcs_rate),
            params=params, datum=datum, signing_key=key, gcs_sysid=args.gcs_sysid, gcs_compid=args.gcs_compid,
            gcs_address=args.gcs_address,
            disturbance=Disturbance(wind_acc_mps2=args.wind, gust_sigma_mps2=args.gust, noise_pos_m=args.noise_pos,
                                    noise_vel_mps=args.noise_vel, seed=args.disturbance_seed + i)))
    return out


def main(argv: list[str]) -> int:
    """Entry point of ``cduuf sitl``; returns the exit status (2 on bad options, 130 when
    stopped by a signal, 0 at the end of --wall-time)."""
    return run_main("cduuf sitl", build_parser(), _main, argv)


def _main(args: argparse.Namespace, stop: StopRequest) -> int:
    try:
        configs = configs_from_args(args)
        host = Host(args.physics_hz)
    except (ValueError, OSError) as exc:
        print(f"cduuf sitl: {exc}", file=sys.stderr)
        return 2
    try:
        for cfg in configs:
            host.add_uav(cfg)
    except (ValueError, OSError) as exc:
        print(f"cduuf sitl: {exc}", file=sys.stderr)
        host.stop()
        return 2
    if args.truth is not None:
        try:
            host.record_truth(args.truth, args.truth_rate_hz)
        except (ValueError, OSError) as exc:
            print(f"cduuf sitl: --truth: {exc}", file=sys.stderr)
            host.stop()
            return 2
    if configs[0].signing_key is not None or configs[0].security().binds:
        c0 = configs[0]
        log.info("security: signing %s; obeying %s", f"on (key id {c0.signing_key.key_id})" if c0.signing_key else "off",
                 "any ground station" if not c0.security().binds else
                 f"only sysid {c0.gcs_sysid if c0.gcs_sysid is not None else 'any'} compid "
                 f"{c0.gcs_compid if c0.gcs_compid is not None else 'any'} from {c0.gcs_address} addresses")
    for cfg in configs:
        lk = cfg.links()
        log.info("UAV instance %d sysid %d: api %s:%d -> %s:%d%s", cfg.instance, 1 + cfg.instance,
                 *lk[0].local, *lk[0].remote,
                 f", gcs {lk[1].local[1]} -> {lk[1].remote[0]}:{lk[1].remote[1]}" if len(lk) > 1 else "")
    stop.on_stop(host.request_stop)
    try:
        host.run(args.wall_time_s)
    except KeyboardInterrupt:
        pass
    finally:
        for n in host.nodes:
            if n.rejects:
                log.info("sysid %d rejected %d inputs: %s", n.sysid, n.rejects, n.counters)
        if args.stats is not None:
            write_stats(args.stats, host)
        host.stop()
    return 0


def write_stats(path: str, host: Host) -> None:
    """``{"uavs": {sysid: {"counters": {...}, "security": {...}}}}`` to ``path`` (atomically)."""
    doc = {"uavs": {str(n.sysid): {"counters": dict(n.counters), "security": n.security_counters} for n in host.nodes}}
    tmp = f"{path}.tmp"
    try:
        with open(tmp, "w") as fh:
            json.dump(doc, fh, indent=1)
        os.replace(tmp, path)
    except OSError as exc:
        log.warning("--stats %s: %s", path, exc)
