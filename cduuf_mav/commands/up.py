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

Safety is judged on the emulators' ground truth: the UAV emulators write every UAV's true
position (``truth_uav.csv``, 50 Hz), the USV emulators every USV's (``truth_usv.csv``); after the
run the minimum inter-UAV distance over the mission on that truth goes into summary.json
(``truth``) and the verdict (``verdict``, ``basis: truth``; the ground station's own, on what it
measured, is kept as ``verdict_gcs``) is the ground station's rules with that distance.

Security (docs/security.md): every run is MAVLink 2 signed by default with a key made for it
(``<run folder>/private/signing.key``, mode 0600, in a folder of mode 0700, never in the
recording; ``--signing-key FILE`` uses yours, ``--no-signing`` flies unsigned), and the UAV
emulators obey only the ground station (system 245, component 190, from its own ports). The
MAVSDK link cannot sign: ``--link mavsdk`` needs ``--no-signing``. The emulators' refused
frames (``sitl_stats.json``) and the ground station's go into summary.json (``security``).
Zenoh is authenticated by default too: per-run credentials in ``<run folder>/private/zenoh/``
(user/password; the ground station, the only listener, checks every link and applies the access
control: only the USV emulators' identity publishes USV states), ``--no-zenoh-auth`` to run it
open. The samples the ground station refused as implausible (cduuf_mav.plausibility) are
counted in summary.json (``security.plausibility``) and on the security line.

Every UAV's GCS link streams to UDP ``--gcs-port`` (14550, as PX4 SITL), where QGroundControl
or MAVProxy listen, from an ephemeral port (the emulators never bind the GCS port: two runs at
once do not clash); ``--no-gcs-link`` turns it off. Under signing a GCS needs the key to be
answered (docs/security.md).

``--faults PROFILE`` (docs/faults.md) puts the fault-injection proxies (``cduuf faults``) between
the processes (every UAV's MAVLink link, the USVs' Zenoh connection) and applies the profile's
process faults (stop, kill, restart at a mission time); their counters go to ``faults.json``.
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import os
import selectors
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from cduuf_mav.commands.options import add_scenario, port, port_or_zero
from cduuf_mav.commands.skeleton import StopRequest, add_log_level, child_preexec, deprecated, make_parser, run_main
from cduuf_mav.cpu_layout import cpus_except, default_loop_cpu, restrict_self
from cduuf_mav.zenoh_config import LOOPBACK_TRANSPORTS, loopback_endpoints

GRACE_S = 3.0
"""SIGTERM to SIGKILL grace period for a child process group (s)."""


def build_parser() -> argparse.ArgumentParser:
    from cduuf_mav.commands.gcs import add_link_arguments

    ap = make_parser("cduuf up", __doc__)
    add_scenario(ap, default="paper-sinusoid")
    ap.add_argument("--out", type=Path, default=None, metavar="DIR", help="run folder (default runs/up-<scenario>-<UTC time>)")
    ap.add_argument("--seed", type=int, default=None, help="seed of the UAV starts (default: the scenario's)")
    add_link_arguments(ap)
    p = ap.add_argument_group("ports (loopback)")
    p.add_argument("--api-port-base", type=port, default=14540, metavar="PORT",
                   help="the ground station's UDP port of UAV 1; UAV i uses base + i - 1 (default 14540)")
    p.add_argument("--api-local-base", type=port, default=14580, metavar="PORT",
                   help="the emulator's UDP port of UAV 1; UAV i uses base + i - 1 (default 14580)")
    gp = p.add_argument("--gcs-port", type=port_or_zero, default=DEFAULT_GCS_PORT, metavar="PORT",
                        help=f"every UAV's GCS link streams to this UDP port, as PX4 SITL does, for QGroundControl or "
                             f"MAVProxy (default {DEFAULT_GCS_PORT}; sent to, never bound, so two runs do not clash; "
                             f"0: off)")
    deprecated(p, "--qgc-port", gp)
    p.add_argument("--no-gcs-link", action="store_true", help="no GCS link (the same as --gcs-port 0)")
    p.add_argument("--zenoh-port", type=port, default=7447, metavar="PORT",
                   help="loopback port the ground station's Zenoh listens on, TCP and/or UDP (--zenoh-transport; default 7447)")
    # --- Zenoh transport (issue 12 part 3, docs/zenoh.md *Transport and QoS*) ---
    p.add_argument("--zenoh-transport", choices=LOOPBACK_TRANSPORTS, default="tcp+udp",
                   help="locators on --zenoh-port: tcp+udp (default: the USV state best effort over UDP, so it never "
                        "waits behind a TCP retransmission; declarations over TCP), udp (UDP only), tcp (TCP only)")
    # --- end Zenoh transport ---
    ap.add_argument("--touchdown-error", type=float, default=None, metavar="M",
                    help="passed to cduuf gcs: touchdown landing error under (default: cduuf gcs's)")
    ap.add_argument("--startup-timeout", type=float, default=60.0, metavar="S", help="ground station must be ready within this (default 60 s)")
    ap.add_argument("--failsafe-grace", type=float, default=3.0, metavar="S",
                    help="a ground station that dies mid-mission leaves its vehicles to their own failsafe (offboard "
                         "loss: Hold) for this long before they are stopped, and the run folder is rebuilt from its "
                         "recording (default 3 s)")
    ap.add_argument("--quiet", action="store_true", help="no live progress line")
    ap.add_argument("--no-pin", action="store_true",
                    help="do not give the ground station's control loop a CPU of its own (default on >= 2 CPUs: "
                         "the loop thread on the last CPU, the emulators on the others; docs/gcs.md)")
    sg = ap.add_argument_group("security (docs/security.md)")
    sg.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                    help="sign with this key file (mode 0600; cduuf keys new FILE) instead of a new key made for the run")
    sg.add_argument("--no-signing", action="store_true",
                    help="fly unsigned (default: MAVLink 2 signing with a per-run key); needed for --link mavsdk, "
                         "which cannot sign")
    sg.add_argument("--no-zenoh-auth", action="store_true",
                    help="run Zenoh without authentication and access control (default: per-run credentials, "
                         "the ground station accepting only the run's USV emulators' USV states)")
    f = ap.add_argument_group("fault injection (docs/faults.md)")
    f.add_argument("--faults", default=None, metavar="PROFILE",
                   help="fault profile (TOML file, or a packaged name such as loss20-delay50): proxies on every "
                        "MAVLink and Zenoh link, and process faults")
    f.add_argument("--fault-seed", type=int, default=None, metavar="N", help="override the profile's seed")
    f.add_argument("--fault-port-base", type=port, default=None, metavar="PORT",
                   help="UDP port of UAV 1's proxy, where its emulator sends (default: --api-port-base + 60)")
    from cduuf_mav.foxglove_view.options import add_foxglove_arguments

    add_foxglove_arguments(ap)  # --foxglove [PORT]: served by the ground station
    add_log_level(ap)
    return ap


DEFAULT_GCS_PORT = 14550
"""Where every UAV's GCS link streams (QGroundControl's and MAVProxy's port, as PX4 SITL)."""


def _check_free(kind: int, port_: int, what: str, option: str) -> None:
    """Raise ValueError naming the port, what needs it and the ``option`` that moves it."""
    s = socket.socket(socket.AF_INET, kind)
    if kind == socket.SOCK_STREAM:  # ignore TIME_WAIT leftovers; a live listener still fails
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        s.bind(("127.0.0.1", port_))
    except OSError:
        raise ValueError(f"{what}: port {port_} on 127.0.0.1 is already in use (another cduuf up, PX4 SITL or "
                         f"ground station?): move the ports with {option}") from None
    finally:
        s.close()


def _check_port_layout(args: argparse.Namespace, n_uav: int, gcs_port: int) -> None:
    """The GCS port must not be one of the fleet's API ports (PX4 instance 10 and up collide
    with 14550); raises ValueError naming the options that move them."""
    if not gcs_port:
        return
    for opt, base in (("--api-port-base", args.api_port_base), ("--api-local-base", args.api_local_base)):
        if base <= gcs_port < base + n_uav:
            raise ValueError(f"--gcs-port {gcs_port} is UAV {gcs_port - base + 1}'s port under {opt} {base}: move the "
                             f"ports with {opt} or --gcs-port, or turn the GCS link off (--no-gcs-link)")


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
                 cpus: set[int] | None = None, stdin_pipe: bool = False) -> None:
        """``cpus``: the CPUs the child may run on (None: all)."""
        self.name = name
        self.argv = argv
        self.cpus = cpus
        self.injected = False  # killed on purpose by a process fault: its exit is not a failure
        self.log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()

        def before_exec() -> None:  # pragma: no cover - runs in the child between fork and exec
            child_preexec()  # not the blocked signal mask of cduuf up (skeleton)
            _die_with_parent()
            restrict_self(cpus)

        self.proc = subprocess.Popen(
            argv, stdin=subprocess.PIPE if stdin_pipe else subprocess.DEVNULL, stdout=subprocess.PIPE if stdout_pipe else self.log,
            stderr=self.log, start_new_session=True, preexec_fn=before_exec if sys.platform == "linux" else None,
        )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def send_signal(self, sig: int) -> None:
        """``sig`` to the child's process group; a SIGTERM or SIGINT is followed by SIGCONT, so a
        group stopped by a process fault handles it."""
        try:
            os.killpg(self.proc.pid, sig)
            if sig in (signal.SIGTERM, signal.SIGINT):
                os.killpg(self.proc.pid, signal.SIGCONT)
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
        for fh in (self.log, self.proc.stdin):
            try:
                if fh is not None:
                    fh.close()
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


class _StartFailed(Exception):
    pass


TRUTH_UAV = "truth_uav.csv"
TRUTH_USV = "truth_usv.csv"
FAULTS_JSON = "faults.json"
SITL_STATS = "sitl_stats.json"
PRIVATE_DIR = "private"
KEY_FILE = "signing.key"
ZENOH_DIR = "zenoh"
"""``<run folder>/private/zenoh/``: the run's Zenoh credentials (``gcs.json``, ``usvs.json``,
``viewer.json``, ``dictionary.txt``; cduuf_mav.zenoh_auth)."""
GCS_SYSID, GCS_COMPID = 245, 190
"""The ground station's MAVLink identity (``PymavlinkLink``'s source), which the emulators obey."""


def make_run_key(out: Path) -> Any:
    """A new signing key for this run: ``out/private/signing.key`` (folder 0700, file 0600;
    a previous run's key in the same folder is replaced). Returns the SigningKey."""
    from cduuf_mav.signing import new_key_file

    priv = out / PRIVATE_DIR
    priv.mkdir(mode=0o700, exist_ok=True)
    os.chmod(priv, 0o700)
    return new_key_file(priv / KEY_FILE, force=True)


def make_run_zenoh_auth(out: Path, fleet: str, usv_ids: list[int]) -> dict[str, Path]:
    """New Zenoh credentials for this run in ``out/private/zenoh/`` (folder 0700, files 0600):
    ``gcs`` (the dictionary and the ACL), ``usvs`` (may publish the states of ``usv_ids``) and
    ``viewer`` (may read, for ``cduuf fleet --zenoh-auth``). Returns {user: path}."""
    from cduuf_mav.zenoh_auth import write_credentials

    priv = out / PRIVATE_DIR
    priv.mkdir(mode=0o700, exist_ok=True)
    os.chmod(priv, 0o700)
    return write_credentials(priv / ZENOH_DIR, fleet, gcs=("gcs",), usv={"usvs": usv_ids}, viewer=("viewer",))


def add_security(out: Path, key: Any, signing_requested: bool, zenoh_auth: bool = False) -> str:
    """summary.json's ``security``: signing, binding, the frames refused by the emulators
    (``sitl_stats.json``) and by the ground station's links, by reason. Returns one line."""
    from cduuf_mav.run_folder import write_summary_json
    from cduuf_mav.signing import NOT_REFUSED

    summ = json.loads((out / "summary.json").read_text())
    try:
        emus = json.loads((out / SITL_STATS).read_text()).get("uavs", {})
    except (OSError, ValueError):
        emus = None
    emu = {u: d.get("security", {}) for u, d in (emus or {}).items()}
    gcs = (summ.get("gcs") or {}).get("security") or {}

    def refused(per: dict[str, dict[str, int]]) -> dict[str, int]:
        tot: dict[str, int] = {}
        for c in per.values():
            for k, v in c.items():
                if k not in NOT_REFUSED:  # accepted, or start-up telemetry
                    tot[k] = tot.get(k, 0) + int(v)
        return {k: v for k, v in sorted(tot.items())}

    emu_refused = refused(emu) if emus is not None else None
    gcs_refused = refused(gcs)
    sec: dict[str, Any] = {"signing": None if key is None else {"key_id": key.key_id, "key_file": f"{PRIVATE_DIR}/{KEY_FILE}"},
           "requested": signing_requested,
           "binding": {"gcs_sysid": GCS_SYSID, "gcs_compid": GCS_COMPID, "gcs_address": "remote"},
           "emulators": emu if emus is not None else None, "emulators_refused": emu_refused,
           "gcs": gcs, "gcs_refused": gcs_refused,
           "zenoh": {"auth": "usrpwd+acl", "credentials": f"{PRIVATE_DIR}/{ZENOH_DIR}"} if zenoh_auth else None}
    sec["plausibility"] = (summ.get("gcs") or {}).get("plausibility")
    plaus = sec["plausibility"] or {}
    implausible = {**{f"USV {k}": int(v) for k, v in (plaus.get("usv") or {}).items()},
                   **{f"UAV {k}": sum(int(d.get(k, 0)) for d in (plaus.get("uav") or {}).values()) for k in ("future", "jump")}}
    conflicts = ", ".join(f"USV {k} {v} time(s)" for k, v in (plaus.get("usv_conflicts") or {}).items())
    summ["security"] = sec
    write_summary_json(out / "summary.json", summ)

    def fmt(d: dict[str, int] | None) -> str:
        if d is None:
            return "unknown (no sitl_stats.json)"
        return ", ".join(f"{k} {v}" for k, v in d.items() if v) or "none"

    mode = "unsigned" if key is None else f"MAVLink 2 signing on (key id {key.key_id})"
    mode += "; Zenoh user/password authentication and access control on" if zenoh_auth else "; Zenoh unauthenticated"
    return (f"security: {mode}; frames refused by the emulators: {fmt(emu_refused)}; "
            f"by the ground station: {fmt(gcs_refused)}; implausible samples refused: {fmt(implausible)}"
            + (f"; conflicting USV samples: {conflicts}" if conflicts else ""))


def _read_ready(child: Child, timeout_s: float) -> dict[str, Any] | None:
    """The ``cduuf faults`` child's ready line (None if it exits or stays silent)."""
    assert child.proc.stdout is not None
    fd = child.proc.stdout.fileno()
    deadline = time.monotonic() + timeout_s
    buf = b""
    with selectors.DefaultSelector() as sel:
        sel.register(fd, selectors.EVENT_READ)
        while time.monotonic() < deadline:
            if not sel.select(timeout=0.2):
                if not child.alive():
                    return None
                continue
            chunk = os.read(fd, 4096)
            if not chunk:
                return None
            buf += chunk
            if b"\n" in buf:
                try:
                    ev = json.loads(buf.split(b"\n", 1)[0])
                except ValueError:
                    return None
                return ev if isinstance(ev, dict) and ev.get("event") == "ready" else None
    return None


def _tell(child: Child, msg: dict[str, Any]) -> None:
    try:
        assert child.proc.stdin is not None
        child.proc.stdin.write((json.dumps(msg) + "\n").encode())
        child.proc.stdin.flush()
    except (OSError, ValueError):
        pass  # it died: reported as an early exit


def _schedule(profile: Any, t0_unix: float) -> list[tuple[float, int, str, Any]]:
    """The profile's process faults as a heap of (Unix time, seq, "act", fault)."""
    h = [(t0_unix + pf.at_s, k, "act", pf) for k, pf in enumerate(profile.process)]
    heapq.heapify(h)
    return h


def _fire(what: str, pf: Any, procs: dict[str, Child | None], children: list[Child], logs: Path,
          epoch: float | None, schedule: list[tuple[float, int, str, Any]]) -> dict[str, Any]:
    """Apply one process fault step (``act``: the action; ``cont``: the end of a stop;
    ``again``: a restart's new start); returns the event recorded in summary.json."""
    now = time.time()
    ev: dict[str, Any] = {"t_s": None if epoch is None else round(now - epoch, 3), "target": pf.target}
    c = procs.get(pf.target)
    if what == "again":
        assert c is not None
        k = sum(1 for x in children if x.name.startswith(pf.target))
        new = Child(f"{pf.target}-{k}", c.argv, logs / f"{pf.target}-{k}.log", cpus=c.cpus)
        children.append(new)
        procs[pf.target] = new
        ev.update(action="started again", pid=new.pid)
        return ev
    if c is None or not c.alive():
        ev.update(action=pf.action if what == "act" else "cont", note="not running: skipped")
        return ev
    ev["pid"] = c.pid
    if what == "cont":
        c.send_signal(signal.SIGCONT)
        ev["action"] = "SIGCONT"
    elif pf.action == "stop":
        c.send_signal(signal.SIGSTOP)
        heapq.heappush(schedule, (now + pf.for_s, 10_000 + len(schedule), "cont", pf))
        ev.update(action="SIGSTOP", for_s=pf.for_s)
    else:  # kill, restart
        c.injected = True
        c.send_signal(signal.SIGKILL)
        ev["action"] = "SIGKILL"
        if pf.action == "restart":
            heapq.heappush(schedule, (now + pf.for_s, 10_000 + len(schedule), "again", pf))
            ev["restart_after_s"] = pf.for_s
    return ev


def _heard_touchdown(ev: dict[str, Any], heard: dict[str, dict[str, Any]]) -> None:
    """Keep a ``touchdown`` event's UAV -> {usv, t_s} (a malformed one is skipped)."""
    try:
        heard[str(int(ev["uav"]))] = {"usv": int(ev["usv"]), "t_s": float(ev["t_s"])}
    except (KeyError, TypeError, ValueError):
        pass


def _rebuild_after_crash(out: Path, heard_tds: dict[str, dict[str, Any]], code: int | None, figures: bool,
                         no_record: bool) -> str | None:
    """A ground station that died wrote no run folder: rebuild it from its recording (every tick
    up to its last flush, half a second at most) with the touchdowns it had reported, and return
    the summary's text (None, saying why, when there is no recording to rebuild from)."""
    from cduuf_mav.recording.manifest import RecordingError
    from cduuf_mav.recording.rebuild import rebuild_run_folder
    from cduuf_mav.results import format_summary

    if no_record:
        print("cduuf up: --no-record: no recording to rebuild the dead ground station's run folder from", file=sys.stderr)
        return None
    gcs: dict[str, Any] = {"end_reason": "ground station died", "exit_code": code, "touchdowns": heard_tds, "landed": len(heard_tds),
           "lost_uavs": [], "lost_at_end_uavs": []}
    try:
        rb, _ = rebuild_run_folder(out / "recording", out, figures=figures, extra={"gcs": gcs})
    except (RecordingError, OSError, ValueError) as exc:
        print(f"cduuf up: cannot rebuild the run folder from the recording: {exc}", file=sys.stderr)
        return None
    t = rb.trajectory
    print(f"cduuf up: run folder rebuilt from the recording: {t.n_ticks} ticks, t = {t.t_s[0]:.2f}-{t.t_s[-1]:.2f} s "
          f"(again by hand: cduuf replay {out / 'recording'} --as-recorded --out DIR)", file=sys.stderr)
    return format_summary(json.loads((out / "summary.json").read_text()))


def judge_on_truth(out: Path, scenario: Any, epoch: float | None, profile: Any = None,
                   fault_events: list[dict[str, Any]] | None = None, through_truth_end: bool = False) -> tuple[str, Any]:
    """After the run: the minimum inter-UAV distance on the UAV emulators' truth over the
    mission (the ground station's first to last tick), the ground station's verdict rules
    with that distance, both written into ``out/summary.json`` (``truth``, ``verdict`` with
    ``basis: truth``, the ground station's own as ``verdict_gcs``; with a fault profile also
    ``faults``: profile, process events, the proxies' counters). Returns (one line for a
    person, the Verdict). ``through_truth_end``: the separation is judged from the first tick to
    the truth's last sample, not to the last tick (a ground station that died: its vehicles
    flew on under their own failsafe)."""
    from cduuf_mav.gcs.verdict import Verdict, mission_verdict
    from cduuf_mav.run_folder import read_trajectory_csv, write_summary_json
    from cduuf_mav.truth import read_truth, sea_contacts, separation_report, touchdown_errors

    summ = json.loads((out / "summary.json").read_text())
    d_min = float(summ.get("d_min_m", 1.0))
    traj = read_trajectory_csv(out / "trajectory.csv", scenario.uav_feature_matrix(), scenario.feature_rules)
    g = summ.get("gcs", {})
    tds = {int(u): (int(d["usv"]), float(d["t_s"])) for u, d in (g.get("touchdowns") or {}).items()}
    section: dict[str, Any] = {"uav_file": TRUTH_UAV, "usv_file": TRUTH_USV}
    missing: str | None = None
    min_d = math.inf
    line = "truth: none"
    try:
        uav = read_truth(out / TRUTH_UAV)
    except (OSError, ValueError) as exc:
        uav = None
        missing = f"no ground truth from the UAV emulators ({exc})"
    if uav is not None and (epoch is None or not traj.n_ticks):
        missing = "no mission to judge on the ground truth"
    elif uav is not None and epoch is not None:
        window = (float(traj.t_s[0]), float(traj.t_s[-1]))
        if through_truth_end and len(uav.t_unix_s):
            window = (window[0], max(window[1], float(uav.t_unix_s[-1] - epoch)))
        rep = separation_report(uav, d_min, epoch, window)
        section.update(rep)
        whole = separation_report(uav, d_min, epoch)
        section["whole_file"] = {k: whole[k] for k in ("samples", "min_distance_m", "t_s", "pair", "samples_below_d_min")}
        section["skipped_lines"] = uav.skipped_lines
        t_m = uav.t_unix_s - epoch
        covered = [float(t_m[0]), float(t_m[-1])] if len(t_m) else None
        section["covers_s"] = covered
        if rep["samples"] == 0:
            missing = "no ground-truth sample in the mission window"
        elif covered is not None and covered[1] < window[1] - 1.5:
            missing = f"the UAV emulators' truth ends at t = {covered[1]:.2f} s, before the mission's last tick ({window[1]:.2f} s)"
        if rep["min_distance_m"] is not None:
            min_d = rep["min_distance_m"]
            line = (f"truth: min inter-UAV distance {min_d:.3f} m at t = {rep['t_s']:.2f} s (UAV {rep['pair'][0]}-"
                    f"{rep['pair'][1]}) over {rep['samples']} samples of the mission ({window[0]:.2f}-{window[1]:.2f} s); "
                    f"{rep['samples_below_d_min']} below D_min {d_min:g} m")
        try:
            usv = read_truth(out / TRUTH_USV)
            section["touchdown_error_m"] = touchdown_errors(uav, usv, tds, epoch)
            section["sea_contacts"] = sea_contacts(uav, usv, epoch, window)
        except (OSError, ValueError) as exc:
            section["touchdown_error_m"] = None
            if tds:
                missing = f"no ground truth from the USV emulators to judge the touchdowns on ({exc})"
    if missing:
        line = f"truth: {missing}"
    v = mission_verdict(traj, tds, str(g.get("end_reason", "?")), d_min, g.get("lost_uavs") or (),
                        lost_at_end=g.get("lost_at_end_uavs"),
                        min_distance_m=min_d, distance_basis="the emulators' truth",
                        touchdown_truth_m=section.get("touchdown_error_m") if not missing else None,
                        sea_contacts=section.get("sea_contacts") or ())
    if missing:
        v = Verdict(False, (*v.reasons, missing))
    summ["truth"] = section
    summ["verdict_gcs"] = summ.get("verdict")
    summ["verdict"] = {"ok": v.ok, "reasons": list(v.reasons), "basis": "truth"}
    if profile is not None:
        try:
            counters = json.loads((out / FAULTS_JSON).read_text())
        except (OSError, ValueError):
            counters = None
        summ["faults"] = {"profile": profile.name, "seed": profile.seed, "description": profile.description,
                          "process": fault_events or [], "links": None if counters is None else counters.get("links"),
                          "totals": None if counters is None else fault_totals(counters.get("links") or {})}
    write_summary_json(out / "summary.json", summ)
    return line, v


def fault_totals(links: dict[str, Any]) -> dict[str, dict[str, float]]:
    """faults.json's per-link counters summed per link kind and direction
    (``mavlink.to_gcs``: every UAV link; ``zenoh.to_gcs``)."""
    out: dict[str, dict[str, float]] = {}
    for name, dirs in links.items():
        kind = "mavlink" if name.startswith("uav") else name
        for d in ("to_gcs", "from_gcs"):
            c = (dirs or {}).get(d) or {}
            acc = out.setdefault(f"{kind}.{d}", {})
            for k, val in c.items():
                if isinstance(val, int | float) and not k.startswith("delay_ms") and not k.startswith("late_ms"):
                    acc[k] = acc.get(k, 0) + val
    return out


def main(argv: list[str]) -> int:
    """Entry point of ``cduuf up``; returns the exit status (2 on bad input, 1 on a failure,
    130 when interrupted)."""
    return run_main("cduuf up", build_parser(), _main, argv)


def _main(args: argparse.Namespace, stop: StopRequest) -> int:
    t_start_unix = time.time()
    from cduuf_mav.faults.profile import FaultProfile, load_profile
    from cduuf_mav.scenario import ScenarioError, load_scenario

    profile: FaultProfile | None = None
    fault_base = args.fault_port_base if args.fault_port_base is not None else args.api_port_base + 60
    try:
        scenario = load_scenario(args.scenario)
        n_uav = len(scenario.uavs)
        if args.faults is not None:
            profile = load_profile(args.faults)  # ProfileError is a ValueError naming the field
            if args.fault_seed is not None:
                profile = profile.with_seed(args.fault_seed)
            ranges = {"--api-port-base": args.api_port_base, "--api-local-base": args.api_local_base}
            for opt, base in ranges.items():
                if abs(base - fault_base) < n_uav:
                    raise ValueError(f"--fault-port-base {fault_base}: its {n_uav} ports overlap {opt} {base}")
        gcs_port = 0 if args.no_gcs_link else args.gcs_port
        _check_port_layout(args, n_uav, gcs_port)
        for i in range(n_uav):
            _check_free(socket.SOCK_DGRAM, args.api_port_base + i, f"UAV {i + 1} ground-station port", "--api-port-base")
            _check_free(socket.SOCK_DGRAM, args.api_local_base + i, f"UAV {i + 1} emulator port", "--api-local-base")
            if profile is not None:
                _check_free(socket.SOCK_DGRAM, fault_base + i, f"UAV {i + 1} fault-proxy port", "--fault-port-base")
        for proto in args.zenoh_transport.split("+"):  # --zenoh-transport
            _check_free(socket.SOCK_DGRAM if proto == "udp" else socket.SOCK_STREAM, args.zenoh_port, f"Zenoh ({proto})",
                        "--zenoh-port")
        if args.foxglove is not None:  # --foxglove: the ground station serves it
            from cduuf_mav.foxglove_view.options import check_port_free

            check_port_free(args.foxglove_host, args.foxglove)
        if args.link == "mavsdk" and not args.no_signing:
            from cduuf_mav.gcs.station import MAVSDK_NO_SIGNING

            raise ValueError(f"--link mavsdk: {MAVSDK_NO_SIGNING}. cduuf up signs by default: pass --no-signing "
                             "to fly MAVSDK unsigned")
        if args.no_signing and args.signing_key is not None:
            raise ValueError("--signing-key and --no-signing contradict each other")
        key = None
        if args.signing_key is not None:
            from cduuf_mav.signing import load_key

            key = load_key(args.signing_key)  # SigningKeyError: a ValueError saying what is wrong
    except (ScenarioError, ValueError) as exc:
        print(f"cduuf up: {exc}", file=sys.stderr)
        return 2
    out = args.out if args.out is not None else Path("runs") / f"up-{scenario.name}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"
    logs = out / "logs"
    try:
        logs.mkdir(parents=True, exist_ok=True)
        if key is None and not args.no_signing:
            key = make_run_key(out)
        zauth = None if args.no_zenoh_auth else make_run_zenoh_auth(out, args.fleet, list(range(1, len(scenario.usvs) + 1)))
    except (OSError, ValueError) as exc:
        print(f"cduuf up: cannot create {out}: {getattr(exc, 'strerror', None) or exc}", file=sys.stderr)
        return 2
    key_path = None if key is None else str(key.path)
    for name in (TRUTH_UAV, TRUTH_USV, FAULTS_JSON, SITL_STATS):  # the writers append: not onto a previous run's
        (out / name).unlink(missing_ok=True)
    py = [sys.executable, "-m", "cduuf_mav.cli"]
    zen_eps = loopback_endpoints(args.zenoh_transport, args.zenoh_port)  # --zenoh-transport
    sc_arg = ["--scenario", args.scenario]
    seed = [] if args.seed is None else ["--seed", str(args.seed)]
    sitl_argv = py + ["sitl", *sc_arg, *seed, "--api-port-base", str(fault_base if profile else args.api_port_base),
                      "--api-local-base", str(args.api_local_base), "--gcs-port", str(gcs_port), "--gcs-local-base", "0",
                      "--truth", str(out / TRUTH_UAV), "--stats", str(out / SITL_STATS),
                      "--gcs-sysid", str(GCS_SYSID), "--gcs-compid", str(GCS_COMPID), "--gcs-address", "remote"]
    faults_argv = py + ["faults", "--profile", str(args.faults), "--uavs", str(n_uav), "--listen-base", str(fault_base),
                        "--api-port-base", str(args.api_port_base), "--api-local-base", str(args.api_local_base),
                        *([] if "tcp" not in args.zenoh_transport else ["--zenoh-upstream", str(args.zenoh_port)]),
                        *([] if "udp" not in args.zenoh_transport else ["--zenoh-udp-upstream", str(args.zenoh_port)]),
                        "--out", str(out / FAULTS_JSON),
                        "--start-unix", repr(t_start_unix)]
    if profile is not None:
        faults_argv += ["--seed", str(profile.seed)]
    gcs_argv = py + ["gcs", *sc_arg, "--out", str(out), "--events", "json", "--link", args.link,
                     "--tick-hz", str(args.tick_hz), "--api-port-base", str(args.api_port_base), "--fleet", args.fleet,
                     *[x for ep in zen_eps for x in ("--zenoh-listen", ep, "--zenoh-connect", ep)]]
    if key_path is not None:  # the path, never the key: command lines are readable by every local user
        sitl_argv += ["--signing-key", key_path]
        gcs_argv += ["--signing-key", key_path]
    if zauth is not None:  # paths only, as for the key
        gcs_argv += ["--zenoh-auth", str(zauth["gcs"])]
    for opt, val in (("--config", args.config), ("--mission-time", args.mission_time_s), ("--touchdown-error", args.touchdown_error)):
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
    if args.foxglove is not None:
        gcs_argv += ["--foxglove", str(args.foxglove), "--foxglove-host", args.foxglove_host]

    children: list[Child] = []
    stop.interrupt_on_repeat = False  # the loop below counts the signals: a second one stops waiting
    stop_requested = stop.signals
    tty = sys.stderr.isatty() and not args.quiet
    status = 1
    summary_text: str | None = None
    verdict_line: str | None = None
    died: list[str] = []
    code: int | None = None
    heard_tds: dict[str, dict[str, Any]] = {}  # touchdowns the ground station reported (kept if it dies)
    last_t = math.nan  # mission time of its last progress line (s)
    crashed = False
    epoch: float | None = None
    fault_events: list[dict[str, Any]] = []
    schedule: list[tuple[float, int, str, Any]] = []  # (Unix time, seq, what, ProcessFault)
    usv_zen = list(zen_eps)  # where the USV emulators connect: the ground station, or the fault proxies
    faults: Child | None = None
    try:
        if profile is not None:
            faults = Child("faults", faults_argv, logs / "faults.log", stdout_pipe=True, stdin_pipe=True, cpus=emulator_cpus)
            children.append(faults)
            ready = _read_ready(faults, 20.0)
            if ready is None:
                died.append(f"the fault proxies did not start (code {faults.proc.poll()}); see {logs / 'faults.log'}")
                raise _StartFailed
            usv_zen = [f"{proto}/127.0.0.1:{ready[key]}" for proto, key in (("tcp", "zenoh_port"), ("udp", "zenoh_udp_port"))
                       if ready.get(key)]  # every transport through its proxy (tcp first: the session opens on it)
            print(f"cduuf up: fault profile {profile.name} (seed {profile.seed}): proxies up (pid {faults.pid}); "
                  + "; ".join(profile.describe().splitlines()), file=sys.stderr)
            if profile.clock == "start":
                schedule = _schedule(profile, t_start_unix)
        sitl = Child("sitl", sitl_argv, logs / "sitl.log", cpus=emulator_cpus)
        children.append(sitl)
        gcs = Child("gcs", gcs_argv, logs / "gcs.log", stdout_pipe=True)
        children.append(gcs)
        procs: dict[str, Child | None] = {"sitl": sitl, "gcs": gcs, "usv": None}
        print(f"cduuf up: {scenario.name}: {n_uav} UAV emulators (pid {sitl.pid}), ground station (pid {gcs.pid}, "
              f"link {args.link}, {args.tick_hz:g} Hz); run folder {out}", file=sys.stderr)
        if args.foxglove is not None:
            from cduuf_mav.foxglove_view.layout import LAYOUT_PATH

            print(f"cduuf up: Foxglove live view on ws://{args.foxglove_host}:{args.foxglove} (layout {LAYOUT_PATH})",
                  file=sys.stderr)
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
            while schedule and schedule[0][0] <= time.time():
                _, _, what, pf = heapq.heappop(schedule)
                ev = _fire(what, pf, procs, children, logs, epoch, schedule)
                fault_events.append(ev)
                print(("\r\x1b[K" if tty else "") + f"cduuf up: process fault: {ev['target']} {ev['action']}"
                      f"{' at t = ' + format(ev['t_s'], '.2f') + ' s' if ev['t_s'] is not None else ''}"
                      f"{' (' + ev['note'] + ')' if ev.get('note') else ''}", file=sys.stderr, flush=True)
            for dead in (c for c in children if c is not gcs and not c.alive() and not c.injected):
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
            wait = 0.1 if not schedule else max(0.0, min(0.1, schedule[0][0] - time.time()))
            events = sel.select(timeout=wait)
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
                    epoch = time.time()
                    usv_argv = py + ["usv", *sc_arg, "--fleet", args.fleet, "--epoch", repr(epoch),
                                     "--truth", str(out / TRUTH_USV), "--zenoh-connect", usv_zen[0]]
                    if faults is not None:  # through the proxy only: no listener, no gossip to find a way around it
                        usv_argv += ["--zenoh-cfg", "listen/endpoints:[]", "--zenoh-cfg", "scouting/gossip/enabled:false"]
                        usv_argv += [x for ep in usv_zen[1:] for x in ("--zenoh-connect", ep)]
                        _tell(faults, {"epoch_unix_s": epoch})
                        if profile is not None and profile.clock == "mission":
                            schedule = _schedule(profile, epoch)
                    elif zauth is not None:  # only the ground station accepts links (and checks them)
                        usv_argv += ["--zenoh-cfg", "listen/endpoints:[]"]
                        usv_argv += [x for ep in zen_eps[1:] for x in ("--zenoh-connect", ep)]  # --zenoh-transport
                    else:
                        usv_argv += ["--zenoh-listen", "tcp/127.0.0.1:0"]
                        usv_argv += [x for ep in zen_eps[1:] for x in ("--zenoh-connect", ep)]  # --zenoh-transport
                    if zauth is not None:
                        usv_argv += ["--zenoh-auth", str(zauth["usvs"])]
                    usv = Child("usv", usv_argv, logs / "usv.log", cpus=emulator_cpus)
                    children.append(usv)
                    procs["usv"] = usv
                    print(f"cduuf up: ground station ready (backend {ev.get('backend')}); USV emulators started (pid {usv.pid})",
                          file=sys.stderr)
                elif kind == "progress":
                    last_t = float(ev["t_s"]) if isinstance(ev.get("t_s"), (int, float)) else last_t
                    if args.quiet:
                        continue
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
                elif kind == "touchdown":
                    _heard_touchdown(ev, heard_tds)
                    if not args.quiet:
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
        # died mid-mission: killed by a signal, or gone without a summary once the mission ran (a
        # ground station that gives up before it, e.g. no USV heard, says why in its log instead)
        crashed = (not stop_requested and summary_text is None and usv is not None and code is not None and code != 0
                   and (code < 0 or math.isfinite(last_t)) and args.failsafe_grace >= 0)
        if crashed:
            died.append(f"the ground station died (code {code}) at mission t = {last_t:.2f} s")
            print(f"\ncduuf up: {died[-1]}; its vehicles are left to their own failsafe (offboard loss: Hold) for "
                  f"{args.failsafe_grace:g} s before they are stopped", file=sys.stderr, flush=True)
            until = time.monotonic() + args.failsafe_grace
            while time.monotonic() < until and not stop_requested:
                time.sleep(0.05)
        status = 130 if stop_requested else (0 if code == 0 and summary_text is not None and not died else 1)
    except _Stop:
        status = 130
    except _StartFailed:
        status = 1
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
    final = None
    truth_line = None
    security_text = None
    if crashed:
        summary_text = _rebuild_after_crash(out, heard_tds, code, not args.no_figures, args.no_record)
    if summary_text is not None:
        try:
            truth_line, final = judge_on_truth(out, scenario, epoch, profile, fault_events, through_truth_end=crashed)
        except (OSError, ValueError) as exc:  # an unreadable run folder: the run cannot be judged
            truth_line, final = f"truth: cannot judge the run ({exc})", None
        try:
            security_text = add_security(out, key, not args.no_signing, zauth is not None)
        except (OSError, ValueError) as exc:
            security_text = f"security: cannot report ({exc})"
        if status != 130:
            # the ground station's exit code says what it believed (1: a failed verdict on what it
            # measured); the run's verdict is its rules on the emulators' truth
            status = 0 if final is not None and final.ok and code in (0, 1) and not died else 1
    if summary_text is not None:
        print(f"scenario {scenario.name}  link {args.link}  rate {args.tick_hz:g} Hz  (cduuf up: separate processes over loopback)")
        print(summary_text)
        if truth_line:
            print(truth_line)
        if security_text:
            print(security_text)
        if final is not None:
            print(f"verdict on the emulators' truth: {final.line}")
        print(f"run folder: {out}")
        if status not in (0, 130):
            reasons = [*died, *([final.line] if final is not None and not final.ok else
                                ([verdict_line] if final is None and verdict_line and not verdict_line.startswith("mission succeeded") else []))]
            if code not in (0, 1) and not died:
                reasons.append(f"the ground station exited with code {code}")
            print(f"cduuf up: FAILED: {'; '.join(reasons) or f'the ground station exited with code {code}'}", file=sys.stderr)
    elif status != 130:
        try:
            tail = [ln for ln in (logs / "gcs.log").read_text(errors="replace").splitlines() if ln.strip()][-5:]
        except OSError:
            tail = []
        for ln in tail:
            print(f"  gcs: {ln}", file=sys.stderr)
        if died:
            print(f"cduuf up: FAILED: {'; '.join(died)}", file=sys.stderr)
        print(f"cduuf up: no summary; see the logs in {logs}", file=sys.stderr)
    return status
