"""The ``cduuf`` command: a thin dispatcher to one module per subcommand.

Each subcommand module exposes ``main(argv: list[str]) -> int``: its own parser, run by the one
skeleton (:mod:`cduuf_mav.commands.skeleton`: exit codes, logging, signals). Modules are
imported only when their command runs, so ``cduuf sim`` does not pay for Zenoh or MAVSDK
imports.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("cduuf_mav.commands.sim", "fly a scenario in-process (no sockets) and write its results"),
    "sweep": ("cduuf_mav.commands.sweep", "fly a grid of scenarios x seeds x configuration values and tabulate it"),
    "config": ("cduuf_mav.commands.config", "print or check the controller configuration"),
    "sitl": ("sitl.cli", "run emulated PX4-flavoured UAV autopilots (MAVLink over UDP)"),
    "usv": ("sitl.usv_cli", "run a scenario's emulated USVs, publishing over Zenoh"),
    "bridge": ("bridge.cli", "bridge a real USV's MAVLink telemetry onto the Zenoh fleet key space"),
    "fleet": ("cduuf_mav.commands.fleet", "watch the USV fleet view on Zenoh"),
    "gcs": ("cduuf_mav.commands.gcs", "run the ground station: MIQP in the loop over MAVLink and Zenoh"),
    "up": ("cduuf_mav.commands.up", "start the whole stack on loopback and fly a scenario end to end"),
    "faults": ("cduuf_mav.commands.faults", "fault-injection proxies (MAVLink UDP, Zenoh TCP) for cduuf up --faults"),
    "replay": ("cduuf_mav.commands.replay", "replay a recording through the controller"),
    "keys": ("cduuf_mav.commands.keys", "make or check the fleet's MAVLink 2 signing key"),
}


def _usage() -> str:
    lines = ["usage: cduuf COMMAND [options]   (cduuf COMMAND --help for a command's options)", "", "commands:"]
    lines += [f"  {name:<8} {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``cduuf`` console script."""
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if args[0] == "--version":
        from importlib.metadata import version

        print(version("cduuf-mav"))
        return 0
    name = args[0]
    if name not in COMMANDS:
        print(f"cduuf: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    from cduuf_mav.commands.skeleton import block_stop_signals

    block_stop_signals()  # before the command's imports start native threads (skeleton)
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.main(args[1:]) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
