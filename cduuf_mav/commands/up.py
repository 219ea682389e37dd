"""``cduuf up``: the whole stack on loopback, as separate processes, flying a scenario end to end.

Starts the scenario's UAV emulators (``cduuf sitl``), the ground station (``cduuf gcs``) and, once
the ground station reports ready (every UAV armed and in offboard), the USV emulators
(``cduuf usv``, mission time 0 = their start), each in its own process group. Shows a live
progress line (mission time, assignment, landed count, minimum inter-UAV distance so far) and
prints the same summary as ``cduuf sim`` at the end. Everything is stopped cleanly at the end, on
Ctrl-C and on SIGTERM: the ground station first (it lands the UAVs and writes the run folder),
then the emulators (SIGTERM to their process groups, SIGKILL after a grace period).

With no options it flies ``paper-sinusoid`` (the USV-6 charging failure at t = 3 s included).
The run folder (``--out``, default ``runs/up-<scenario>-<UTC time>``) holds the ground station's
trajectory.csv / ticks.csv / summary.json / figures, its recording, and the children's logs.
"""

from __future__ import annotations

import argparse
import json
import os
import selectors
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from cduuf_mav.cpu_layout import cpus_except, default_loop_cpu, restrict_self

GRACE_S = 3.0
"""SIGTERM to SIGKILL grace period for a child process group (s)."""


def build_parser() -> argparse.ArgumentParser:
    from cduuf_mav.commands.gcs import _port, add_link_arguments

    ap = argparse.ArgumentParser(prog="cduuf up", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="paper-sinusoid", metavar="NAME|FILE",
                    help="packaged scenario name or .toml file (default paper-sinusoid)")
    ap.add_argument("--out", type=Path, default=None, metavar="DIR", help="run folder (default runs/up-<scenario>-<UTC time>)")
    ap.add_argument("--seed", type=int, default=None, help="seed of the UAV starts (default: the scenario's)")
    add_link_arguments(ap)
    p = ap.add_argument_group("ports (loopback)")
    p.add_argument("--api-port-base", type=_port, default=14540, help="ground-station UDP port of UAV 1 (default 14540)")
    p.add_argument("--api-local-base", type=_port, default=14580, help="emulator-side UDP port of UAV 1 (default 14580)")
    p.add_argument("--qgc-port", type=_port, default=None,
                   help="also stream each UAV's GCS link to this port (e.g. 14550 for QGroundControl; default off)")
    p.add_argument("--zenoh-port", type=_port, default=7447, help="loopback TCP port the ground station's Zenoh listens on (default 7447)")
    ap.add_argument("--touchdown-error", type=float, default=None, metavar="M",
                    help="passed to cduuf gcs: touchdown landing error under (default: cduuf gcs's)")
    ap.add_argument("--startup-timeout", type=float, default=60.0, metavar="S", help="ground station must be ready within this (default 60 s)")
    ap.add_argument("--quiet", action="store_true", help="no live progress line")
    ap.add_argument("--no-pin", action="store_true",
                    help="do not give the ground station's control loop a CPU of its own (default on >= 2 CPUs: "
                         "the loop thread on the last CPU, the emulators on the others; docs/gcs.md)")
    return ap


def _check_free(kind: int, port: int, what: str) -> None:
    s = socket.socket(socket.AF_INET, kind)
    if kind == socket.SOCK_STREAM:  # ignore TIME_WAIT leftovers; a live listener still fails
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        s.bind(("127.0.0.1", port))
    except OSError:
        raise ValueError(f"{what}: port {port} on 127.0.0.1 is already in use") from None
    finally:
        s.close()


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Linux: SIGTERM this child when ``cduuf up`` dies, even by SIGKILL (no orphans)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - not Linux: the normal stop path still applies
        pass


class Child:
    """A child process in its own process group (SIGTERMed by the kernel if ``cduuf up`` dies)."""

    def __init__(self, name: str, argv: list[str], log_path: Path, stdout_pipe: bool = False,
                 cpus: set[int] | None = None) -> None:
        """``cpus``: the CPUs the child may run on (None: all)."""
        self.name = name
        self.log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()

        def before_exec() -> None:  # pragma: no cover - runs in the child between fork and exec
            _die_with_parent()
            restrict_self(cpus)

        self.proc = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE if stdout_pipe else self.log,
            stderr=self.log, start_new_session=True, preexec_fn=before_exec if sys.platform == "linux" else None,
        )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def send_signal(self, sig: int) -> None:
        try:
            os.killpg(self.proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def stop(self, grace_s: float = GRACE_S, first: int = signal.SIGTERM) -> int | None:
        """SIGTERM (or ``first``) to the group, wait ``grace_s``, then SIGKILL; returns the exit code."""
        if self.alive():
            self.send_signal(first)
            try:
                self.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self.send_signal(signal.SIGKILL)
                try:
                    self.proc.wait(timeout=2.0)
                except subprocess.TimeoutExpired:
                    pass
        self.send_signal(signal.SIGKILL)  # anything left in the group
        try:
            self.log.close()
        except OSError:
            pass
        return self.proc.poll()


def _progress_line(ev: dict[str, Any], n_uav: int) -> str:
    a = ",".join("-" if x is None else str(x) for x in ev["assignment"])
    line = f"t {ev['t_s']:6.2f} s | assignment {{{a}}} | landed {ev['landed']}/{n_uav} | min dist {ev['min_distance_m']:.2f} m"
    if ev.get("lost"):
        line += f" | lost {ev['lost']}"
    if ev.get("stale"):
        line += f" | stale USVs {ev['stale']}"
    return line


class _Stop(Exception):
    pass


def main(argv: list[str]) -> int:
    """Entry point of ``cduuf up``; returns the exit status (2 on bad input, 1 on a failure,
    130 when interrupted)."""
    args = build_parser().parse_args(argv)
    from cduuf_mav.scenario import ScenarioError, load_scenario

    try:
        scenario = load_scenario(args.scenario)
        n_uav = len(scenario.uavs)
        for i in range(n_uav):
            _check_free(socket.SOCK_DGRAM, args.api_port_base + i, f"UAV {i + 1} ground-station port")
            _check_free(socket.SOCK_DGRAM, args.api_local_base + i, f"UAV {i + 1} emulator port")
        _check_free(socket.SOCK_STREAM, args.zenoh_port, "Zenoh")
    except (ScenarioError, ValueError) as exc:
        print(f"cduuf up: {exc}", file=sys.stderr)
        return 2
    out = args.out if args.out is not None else Path("runs") / f"up-{scenario.name}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"
    logs = out / "logs"
    try:
        logs.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"cduuf up: cannot create {out}: {exc.strerror}", file=sys.stderr)
        return 2
    py = [sys.executable, "-m", "cduuf_mav.cli"]
    zen = f"tcp/127.0.0.1:{args.zenoh_port}"
    sc_arg = ["--scenario", args.scenario]
    seed = [] if args.seed is None else ["--seed", str(args.seed)]
    sitl_argv = py + ["sitl", *sc_arg, *seed, "--api-remote-base", str(args.api_port_base),
                      "--api-local-base", str(args.api_local_base), "--gcs-port", str(args.qgc_port or 0)]
    gcs_argv = py + ["gcs", *sc_arg, "--out", str(out), "--events", "json", "--link", args.link,
                     "--rate-hz", str(args.rate_hz), "--api-port-base", str(args.api_port_base), "--fleet", args.fleet,
                     "--zenoh-listen", zen, "--zenoh-connect", zen]
    for opt, val in (("--config", args.config), ("--time-limit", args.time_limit), ("--touchdown-error", args.touchdown_error)):
        if val is not None:
            gcs_argv += [opt, str(val)]
    for item in args.sets:
        gcs_argv += ["--set", item]
    if args.no_record:
        gcs_argv.append("--no-record")
    if args.no_align:
        gcs_argv.append("--no-align")
    gcs_argv += ["--tick-trigger", args.tick_trigger]
    loop_cpu = None if args.no_pin else default_loop_cpu()
    emulator_cpus = cpus_except(loop_cpu)  # None: no layout (one CPU, or --no-pin)
    if emulator_cpus is not None:
        gcs_argv += ["--loop-cpu", str(loop_cpu)]
    if args.no_figures:
        gcs_argv.append("--no-figures")
    if args.rt_priority:
        gcs_argv += ["--rt-priority", str(args.rt_priority)]

    children: list[Child] = []
    stop_requested: list[int] = []

    def _on_signal(signum: int, frame: object) -> None:
        stop_requested.append(signum)

    prev = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    tty = sys.stderr.isatty() and not args.quiet
    status = 1
    summary_text: str | None = None
    verdict_line: str | None = None
    died: list[str] = []
    code: int | None = None
    try:
        sitl = Child("sitl", sitl_argv, logs / "sitl.log", cpus=emulator_cpus)
        children.append(sitl)
        gcs = Child("gcs", gcs_argv, logs / "gcs.log", stdout_pipe=True)
        children.append(gcs)
        print(f"cduuf up: {scenario.name}: {n_uav} UAV emulators (pid {sitl.pid}), ground station (pid {gcs.pid}, "
              f"link {args.link}, {args.rate_hz:g} Hz); run folder {out}", file=sys.stderr)
        assert gcs.proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(gcs.proc.stdout, selectors.EVENT_READ)
        buf = b""
        ready_deadline = time.monotonic() + args.startup_timeout
        usv: Child | None = None
        last_print = 0.0
        gcs_stopped = False
        while True:
            if stop_requested and not gcs_stopped:
                gcs_stopped = True
                print("\ncduuf up: stopping (the ground station lands the UAVs first)", file=sys.stderr)
                gcs.send_signal(signal.SIGTERM)
                ready_deadline = time.monotonic() + 15.0
            if len(stop_requested) > 1:
                raise _Stop
            for dead in (c for c in children if c is not gcs and not c.alive()):
                if not gcs_stopped:
                    died.append(f"{dead.name} exited early (code {dead.proc.poll()})")
                    print(f"\ncduuf up: {died[-1]}; see {logs / (dead.name + '.log')}", file=sys.stderr)
                    gcs.send_signal(signal.SIGTERM)
                    gcs_stopped = True
                    ready_deadline = time.monotonic() + 15.0
            if (usv is None or gcs_stopped) and time.monotonic() > ready_deadline:
                print(f"cduuf up: the ground station did not {'stop' if gcs_stopped else 'become ready'} in time; "
                      f"see {logs / 'gcs.log'}", file=sys.stderr)
                break
            events = sel.select(timeout=0.1)
            if events:
                chunk = os.read(gcs.proc.stdout.fileno(), 65536)
                if not chunk:
                    break  # the ground station closed stdout: it exited
                buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                try:
                    ev = json.loads(line)
                except ValueError:
                    continue
                kind = ev.get("event")
                if kind == "ready" and usv is None and not gcs_stopped:
                    usv_argv = py + ["usv", *sc_arg, "--fleet", args.fleet, "--epoch", repr(time.time()),
                                     "--zenoh-connect", zen, "--zenoh-listen", "tcp/127.0.0.1:0"]
                    usv = Child("usv", usv_argv, logs / "usv.log", cpus=emulator_cpus)
                    children.append(usv)
                    print(f"cduuf up: ground station ready (backend {ev.get('backend')}); USV emulators started (pid {usv.pid})",
                          file=sys.stderr)
                elif kind == "progress" and not args.quiet:
                    try:
                        text = _progress_line(ev, n_uav)
                    except (KeyError, TypeError, ValueError):
                        continue  # a progress line we cannot read is not worth stopping for
                    if tty:
                        sys.stderr.write("\r" + text + "\x1b[K")
                        sys.stderr.flush()
                    elif time.monotonic() - last_print >= 2.0:
                        print(text, file=sys.stderr, flush=True)
                        last_print = time.monotonic()
                elif kind == "touchdown" and not args.quiet:
                    msg = f"UAV {ev.get('uav')} down on USV {ev.get('usv')} at t = {float(ev.get('t_s', 0.0)):.2f} s"
                    print(("\r\x1b[K" if tty else "") + msg, file=sys.stderr, flush=True)
                elif kind == "end":
                    if tty:
                        sys.stderr.write("\n")
                    print(f"cduuf up: mission ended ({ev.get('reason')}); landing and stopping", file=sys.stderr)
                elif kind == "summary":
                    summary_text = ev.get("text")
                    verdict_line = ev.get("verdict")
            if not gcs.alive() and not events:
                break
        try:
            gcs.proc.wait(timeout=15.0)
        except subprocess.TimeoutExpired:
            pass
        code = gcs.proc.poll()
        status = 130 if stop_requested else (0 if code == 0 and summary_text is not None and not died else 1)
    except _Stop:
        status = 130
    except OSError as exc:
        print(f"cduuf up: {exc}", file=sys.stderr)
        status = 1
    finally:
        for c in reversed(children):
            try:
                c.stop()
            except BaseException as exc:  # noqa: BLE001 - never leave the other children behind
                print(f"cduuf up: stopping {c.name}: {type(exc).__name__}: {exc}", file=sys.stderr)
        for c in children:  # whatever happened above: nothing of ours survives
            c.send_signal(signal.SIGKILL)
        for s, h in prev.items():
            signal.signal(s, h)
    if summary_text is not None:
        print(f"scenario {scenario.name}  link {args.link}  rate {args.rate_hz:g} Hz  (cduuf up: separate processes over loopback)")
        print(summary_text)
        print(f"run folder: {out}")
        if status not in (0, 130):
            reasons = [*died, *([verdict_line] if verdict_line and not verdict_line.startswith("mission succeeded") else [])]
            print(f"cduuf up: FAILED: {'; '.join(reasons) or f'the ground station exited with code {code}'}", file=sys.stderr)
    elif status != 130:
        try:
            tail = [ln for ln in (logs / "gcs.log").read_text(errors="replace").splitlines() if ln.strip()][-5:]
        except OSError:
            tail = []
        for ln in tail:
            print(f"  gcs: {ln}", file=sys.stderr)
        print(f"cduuf up: no summary; see the logs in {logs}", file=sys.stderr)
    return status
