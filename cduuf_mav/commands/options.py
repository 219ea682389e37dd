"""The command line's vocabulary: one option name per concept, shared by every command.

Mission time is the mission clock (s from the mission's t = 0, as in the paper's figures); wall
time is the machine's clock; every rate is ``--<what>-hz``; every port option names the side
it belongs to. The README's *Command-line vocabulary* table lists the same (a test checks it).
Old spellings stay as hidden aliases that print a one-line deprecation note.
"""

from __future__ import annotations

import argparse
from typing import Any

from cduuf_mav.commands.skeleton import deprecated

PACKAGED_SCENARIOS = "paper-circles, paper-sinusoid, paper-sinusoid-nocbf"

VOCABULARY: tuple[tuple[str, str, str, str], ...] = (
    ("scenario", "--scenario SCENARIO", "a packaged scenario name or a scenario .toml file", "sim, gcs, up, sitl, usv, bridge"),
    ("mission length", "--mission-time S", "end the mission at this mission time (mission clock, s)", "sim, gcs, up"),
    ("run length", "--wall-time S", "stop after this many seconds of wall time", "sitl, usv"),
    ("control rate", "--tick-hz HZ", "controller ticks per second", "gcs, up, replay"),
    ("physics rate", "--physics-hz HZ", "emulator integration steps per second", "sitl"),
    ("MAVLink stream rate", "--stream-hz", "telemetry messages per second (sitl: MSG=HZ per message)", "sitl, bridge"),
    ("Zenoh publish rate", "--publish-hz HZ", "USV state samples per second (bridge: at most)", "usv, bridge"),
    ("ground-truth rate", "--truth-hz HZ", "truth rows per second of vehicle time", "sitl"),
    ("GCS port", "--gcs-port PORT", "where every vehicle's GCS link streams (QGroundControl, MAVProxy)", "up, sitl"),
    ("API ports", "--api-port-base PORT", "the ground station's UDP port of UAV 1 (UAV i: + i - 1)", "gcs, up, sitl, faults"),
    ("", "--api-local-base PORT", "the emulator's UDP port of UAV 1", "up, sitl, faults"),
    ("USV staleness", "--usv-stale S", "floor of a USV's stale limit", "gcs, fleet"),
    ("mission epoch", "--epoch UNIX_S", "Unix time of mission time 0", "usv, bridge"),
    ("run folder", "--out DIR", "where the results go", "sim, gcs, up, replay"),
    ("logging", "--log-level LEVEL", "DEBUG, INFO, WARNING or ERROR on stderr", "every command"),
)
"""(concept, option, meaning, commands): the README's vocabulary table."""


def positive(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0 < v < float("inf"):
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def port(text: str) -> int:
    """argparse type: a UDP/TCP port 1..65535."""
    return _port(text, 1)


def port_or_zero(text: str) -> int:
    """argparse type: a port 1..65535, or 0 (off / ephemeral, as the option says)."""
    return _port(text, 0)


def _port(text: str, low: int) -> int:
    try:
        p = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not low <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port out of range: {p}")
    return p


def add_scenario(ap: Any, required: bool = False, default: str | None = None, use: str = "") -> argparse.Action:
    """``--scenario SCENARIO``: a packaged scenario name or a scenario .toml file."""
    dflt = f"; default {default}" if default else ""
    return ap.add_argument("--scenario", required=required, default=default, metavar="SCENARIO",
                           help=f"a packaged scenario ({PACKAGED_SCENARIOS}) or a scenario .toml file{use}{dflt}")


def add_mission_time(ap: Any, old: str | None = None) -> argparse.Action:
    """``--mission-time S`` (dest ``mission_time_s``), with ``old`` as a deprecated spelling."""
    a = ap.add_argument("--mission-time", dest="mission_time_s", type=positive, default=None, metavar="S",
                        help="end the mission at this mission time (s on the mission clock, t = 0 at the mission's "
                             "start; default: the scenario's duration_s)")
    if old:
        deprecated(ap, old, a)
    return a


def add_wall_time(ap: Any, old: str | None = "--duration") -> argparse.Action:
    """``--wall-time S`` (dest ``wall_time_s``), with ``old`` as a deprecated spelling."""
    a = ap.add_argument("--wall-time", dest="wall_time_s", type=positive, default=None, metavar="S",
                        help="stop after this many seconds of wall time (default: run until stopped)")
    if old:
        deprecated(ap, old, a)
    return a


def add_tick_hz(ap: Any, default: float | None, help_: str, old: str | None = None) -> argparse.Action:
    """``--tick-hz HZ`` (dest ``tick_hz``): the controller's ticks per second."""
    a = ap.add_argument("--tick-hz", dest="tick_hz", type=positive, default=default, metavar="HZ", help=help_)
    if old:
        deprecated(ap, old, a)
    return a
