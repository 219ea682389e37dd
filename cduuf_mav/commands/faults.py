"""``cduuf faults``: the fault-injection proxies of a run, in a process of their own.

``cduuf up --faults PROFILE`` starts it before the emulators. One selector loop (one thread) serves:

- per UAV i (1-based) a UDP proxy: the emulator sends to ``--listen-base`` + i - 1 (its
  ``--api-port-base``), the proxy forwards from an ephemeral loopback port to the ground
  station's ``--api-port-base`` + i - 1 and relays the answers back;
- with ``--zenoh-upstream PORT``, a TCP proxy listening on ``--zenoh-listen`` (0: ephemeral) and
  relaying each connection to the ground station's Zenoh TCP listener on PORT;
- with ``--zenoh-udp-upstream PORT``, a UDP proxy listening on ``--zenoh-udp-listen`` (0:
  ephemeral) and relaying datagrams to the ground station's Zenoh UDP listener on PORT (Zenoh's
  best-effort link: the profile's ``zenoh`` loss drops datagrams here, where on TCP it stalls the
  stream until a retransmission).

It prints one JSON line on stdout when its sockets are bound (``{"event": "ready",
"mavlink_ports": [...], "zenoh_port": P, "zenoh_udp_port": Q}``, null where not proxied), reads JSON lines on stdin (``{"epoch_unix_s": E}``:
mission time 0, for profiles on the mission clock), writes its counters to ``--out``
(``faults.json``) every second and at the end, and stops on SIGTERM/SIGINT. docs/faults.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

from cduuf_mav.commands.options import port, port_or_zero
from cduuf_mav.commands.skeleton import StopRequest, add_log_level, deprecated, make_parser, run_main

log = logging.getLogger("cduuf.faults")


def build_parser() -> argparse.ArgumentParser:
    ap = make_parser("cduuf faults", __doc__)
    ap.add_argument("--profile", required=True, metavar="PROFILE", help="fault profile (.toml, or a packaged name)")
    ap.add_argument("--seed", type=int, default=None, help="override the profile's seed")
    ap.add_argument("--uavs", type=int, default=0, metavar="N", help="number of UAV links to proxy (default 0)")
    ap.add_argument("--host", default="127.0.0.1", help="loopback address of every socket (default 127.0.0.1)")
    ap.add_argument("--listen-base", type=port, default=14600, metavar="PORT",
                    help="UDP port the emulator of UAV 1 sends to (default 14600)")
    a = ap.add_argument("--api-port-base", dest="gcs_base", type=port, default=14540, metavar="PORT",
                        help="the ground station's UDP port of UAV 1 (default 14540)")
    deprecated(ap, "--gcs-base", a)
    a = ap.add_argument("--api-local-base", dest="emulator_base", type=port, default=None, metavar="PORT",
                        help="the emulator's UDP port of UAV 1, where to send before the emulator is heard (default: learn it)")
    deprecated(ap, "--emulator-base", a)
    ap.add_argument("--zenoh-upstream", type=port, default=None, metavar="PORT",
                    help="TCP port of the ground station's Zenoh listener")
    ap.add_argument("--zenoh-listen", type=port_or_zero, default=0, metavar="PORT",
                    help="TCP port to listen on for the USV emulators (0: ephemeral)")
    ap.add_argument("--zenoh-udp-upstream", type=port, default=None, metavar="PORT",
                    help="UDP port of the ground station's Zenoh listener")
    ap.add_argument("--zenoh-udp-listen", type=port_or_zero, default=0, metavar="PORT",
                    help="UDP port to listen on for the USV emulators (0: ephemeral)")
    ap.add_argument("--start-unix", type=float, default=None, metavar="UNIX_S",
                    help="Unix time of t = 0 for profiles on the start clock (default now)")
    ap.add_argument("--out", type=Path, default=None, metavar="FILE", help="counters (JSON), rewritten every second")
    add_log_level(ap, "INFO")
    return ap


def _mono_of_unix(t_unix: float) -> float:
    return t_unix - (time.time() - time.monotonic())


def report(loop: Any, profile: Any, epoch: float | None) -> dict[str, Any]:
    """The faults.json document."""
    from cduuf_mav.faults.profile import DIRECTIONS, LINK_KINDS

    return {
        "schema": "cduuf.faults.v1",
        "profile": profile.name,
        "description": profile.description,
        "seed": profile.seed,
        "clock": profile.clock,
        "time_base_unix_s": epoch,
        "impairments": {k: {d: profile.impairment(k, d).describe() for d in DIRECTIONS} for k in LINK_KINDS},
        "links": loop.counters(),
        "written_unix_s": time.time(),
    }


_WRITE_LOCK = threading.Lock()


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with _WRITE_LOCK:
        _write_json_locked(path, tmp, doc)


def _write_json_locked(path: Path, tmp: Path, doc: dict[str, Any]) -> None:
    try:
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
        os.replace(tmp, path)
    except OSError as exc:
        log.warning("cannot write %s: %s", path, exc)


def main(argv: list[str]) -> int:
    """Entry point of ``cduuf faults``; 2 on bad input, 130 when stopped by a signal."""
    return run_main("cduuf faults", build_parser(), _main, argv)


def _main(args: argparse.Namespace, stop: StopRequest) -> int:
    from cduuf_mav.faults.profile import ProfileError, load_profile
    from cduuf_mav.faults.proxy import ProxyLoop

    try:
        profile = load_profile(args.profile)
        if args.seed is not None:
            profile = profile.with_seed(args.seed)
        if not 0 <= args.uavs <= 254:
            raise ValueError("--uavs must be in 0..254")
    except (ProfileError, ValueError) as exc:
        print(f"cduuf faults: {exc}", file=sys.stderr)
        return 2
    loop = ProxyLoop()
    h = args.host
    try:
        ports = []
        for i in range(args.uavs):
            emu = None if args.emulator_base is None else (h, args.emulator_base + i)
            ln = loop.add_udp_link(f"uav{i + 1}", (h, args.listen_base + i), (h, args.gcs_base + i),
                                   profile.impairment("mavlink", "to_gcs", i + 1),
                                   profile.impairment("mavlink", "from_gcs", i + 1), profile.seed, emulator=emu)
            ports.append(ln.listen_port)
        zport = None
        if args.zenoh_upstream is not None:
            px = loop.add_tcp_proxy("zenoh", (h, args.zenoh_listen), (h, args.zenoh_upstream),
                                    profile.impairment("zenoh", "to_gcs"), profile.impairment("zenoh", "from_gcs"),
                                    profile.seed)
            zport = px.port
        zuport = None
        if args.zenoh_udp_upstream is not None:
            zl = loop.add_udp_link("zenoh-udp", (h, args.zenoh_udp_listen), (h, args.zenoh_udp_upstream),
                                   profile.impairment("zenoh", "to_gcs"), profile.impairment("zenoh", "from_gcs"),
                                   profile.seed)
            zuport = zl.listen_port
    except OSError as exc:
        print(f"cduuf faults: {exc}", file=sys.stderr)
        loop.close()
        return 2
    epoch: list[float | None] = [None]
    if profile.clock == "start":
        t0 = args.start_unix if args.start_unix is not None else time.time()
        epoch[0] = t0
        loop.set_time_base(_mono_of_unix(t0))
    for line in profile.describe().splitlines():
        log.info("profile %s (seed %d): %s", profile.name, profile.seed, line)

    def read_stdin() -> None:
        for raw in sys.stdin:
            try:
                msg = json.loads(raw)
                e = float(msg["epoch_unix_s"])
            except (ValueError, KeyError, TypeError):
                log.warning("ignored control line %r", raw[:80])
                continue
            if profile.clock == "mission":
                epoch[0] = e
                loop.set_time_base(_mono_of_unix(e))
                log.info("mission epoch %.3f: blackouts on the mission clock armed", e)

    threading.Thread(target=read_stdin, name="faults-stdin", daemon=True).start()
    stop.on_stop(loop.request_stop)
    print(json.dumps({"event": "ready", "mavlink_ports": ports, "zenoh_port": zport, "zenoh_udp_port": zuport,
                      "pid": os.getpid()}), flush=True)

    def writer() -> None:
        while not loop.wait(1.0):
            if args.out is not None:
                _write_json(args.out, report(loop, profile, epoch[0]))

    threading.Thread(target=writer, name="faults-writer", daemon=True).start()
    try:
        loop.run()
    except KeyboardInterrupt:
        pass
    finally:
        loop.request_stop()
        if args.out is not None:
            _write_json(args.out, report(loop, profile, epoch[0]))
        loop.close()
    return 0
