"""Benchmark the ground station's loop: tick-period jitter and latency from the newest telemetry
sample's arrival to the setpoint send, split into solver and everything else.

Runs the real stack on loopback: ``cduuf sitl`` (the scenario's UAVs) and ``cduuf usv`` as child
processes, the ground station in this process (so its per-tick perf_counter stamps are at hand).
Prints median / p95 / max in ms of:

- ``jitter``: actual tick start minus its scheduled time (fixed-rate schedule);
- ``period error``: interval between consecutive tick starts minus the nominal period;
- ``latency``: newest UAV sample's arrival (receiver thread stamp) -> last setpoint of the tick
  handed to the socket, and its parts: ``wait`` (arrival -> tick start: the sample's age when the
  tick fires, set by the telemetry phase, not by code), ``snapshot`` (reading links and fleet view,
  alignment, stale rules), ``controller`` (``Controller.tick``), of which ``solver`` (the backend's
  own solve time) and ``model`` (the rest of the tick: model update, checks), and ``send``
  (encoding and sending every UAV's setpoint);
- ``gcs processing``: snapshot + model + send, i.e. everything but the solver from tick start to
  the last send, and its ground-station-side part (snapshot + send, without the controller's
  model update); and ``arrival -> send minus solver`` (the same plus the wait).
- ``load``: the machine's 1-minute load average at the end (the figures are wall-clock
  times on a shared machine: read them with it).
- ``tick start -> last send``, the loop thread's CPU time in it (``time.thread_time``) and the
  difference (time the thread waited: for the GIL, or descheduled);
- with ``--replay-ticks``: the same ticks' snapshots re-run afterwards through a fresh
  controller in this process, no sockets, back to back (or ``--replay-gap S`` apart): the
  controller's own cost on those very ticks, to set against its cost inside the loop.

Before each tick the loop runs the tick's side-effect-free parts once on the current data
(snapshot, ``Controller.prewarm``, one setpoint encoding) to bring their code and data back into
the CPU caches, timed to end ``--prewarm-gap S`` before the tick (default: the ground station's,
``GcsSettings.prewarm_gap_s``); ``--no-prewarm`` turns it off. The tick itself is measured from
its start as always and does all of its work again; ``prewarm`` is its duration.
The stack is laid out as ``cduuf up`` lays it out (``cduuf_mav.cpu_layout``): the loop thread
pinned to the last CPU, the emulators on the others; ``--no-pin`` leaves all on every CPU.
``--rt-priority N``: the loop thread under SCHED_FIFO priority N (``GcsSettings.realtime_priority``,
off by default; needs root or CAP_SYS_NICE).

    python tools/bench_gcs.py                       # paper-sinusoid 5 x 6 at the default rate
    python tools/bench_gcs.py --rate-hz 50 --json   # machine-readable
    python tools/bench_gcs.py --replay-ticks        # plus the controller re-timed in-process on the same ticks
    python tools/bench_gcs.py --signing both        # unsigned, then MAVLink 2 signed, in one run: the difference
    python tools/bench_gcs.py --foxglove 8765       # with the Foxglove live view served from this process

``--signing on`` flies with MAVLink 2 signing and Zenoh authentication (``--no-zenoh-auth``:
signing only) (a fresh key and fresh Zenoh credentials; the emulators sign and check as
PX4 with signing on and obey only the ground station, as ``cduuf up`` runs them); ``both``
runs unsigned first and signed second, prints each, then the difference of every figure, and
the per-call costs of the hot path's encoder and decoder with and without signing
(docs/security.md); ``--pairs N`` repeats the pair N times, the order alternating, and adds
the median difference over the pairs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchkit import spread, stop_group
from cduuf_mav.commands.gcs import DEFAULT_RATE_HZ
from cduuf_mav.cpu_layout import cpus_except, default_loop_cpu, restrict_self


def stats_ms(x: np.ndarray) -> dict[str, float]:
    """Median, p95, max of ``x`` (s) in ms."""
    return spread(x, 1e3)


def _child(argv: list[str], log: Path, cpus: set[int] | None = None) -> subprocess.Popen:
    fh = open(log, "wb")  # noqa: SIM115 - lives as long as the child
    return subprocess.Popen([sys.executable, "-m", "cduuf_mav.cli", *argv], stdout=fh, stderr=fh,
                            stdin=subprocess.DEVNULL, start_new_session=True,
                            preexec_fn=(lambda: restrict_self(cpus)) if cpus else None)


def run(scenario_name: str, rate_hz: float, link: str, port: int, duration_s: float | None, record: bool = False,
        align: bool = True, switch_interval_s: float = 0.0005, replay_ticks: bool = False,
        prewarm_gap_s: float | None = None, prewarm: bool = True, tick_trigger: str = "telemetry", replay_gap_s: float = 0.0, rt_priority: int = 0,
        pin: bool = True, spin: bool | None = None, signing: bool = False, foxglove_port: int | None = None,
        zenoh_auth: bool = False) -> dict:
    from cduuf_mav.config import load_config
    from cduuf_mav.gcs.station import GcsSettings, GroundStation
    from cduuf_mav.scenario import load_scenario
    from cduuf_mav.zenoh_config import ZenohOptions

    sc = load_scenario(scenario_name)
    cfg = load_config(overrides=sc.controller)
    fleet = f"bench{port}"
    zen = f"tcp/127.0.0.1:{port + 40}"
    logs = Path(tempfile.mkdtemp(prefix="bench_gcs_"))
    loop_cpu = default_loop_cpu() if pin else None  # as cduuf up lays the stack out
    emulator_cpus = cpus_except(loop_cpu)
    if emulator_cpus is None:
        loop_cpu = None
    key = None
    sec_args: list[str] = []
    if signing:  # as cduuf up runs the stack: a key of the run's own, emulators bound to the ground station
        from cduuf_mav.signing import new_key_file

        key = new_key_file(logs / "signing.key")
        sec_args = ["--signing-key", str(key.path), "--gcs-sysid", "245", "--gcs-compid", "190", "--gcs-address", "remote"]
    zen_auth = None
    usv_auth: list[str] = ["--zenoh-listen", "tcp/127.0.0.1:0"]
    if zenoh_auth:  # as cduuf up: per-run credentials, the ground station checking (user/password + ACL)
        from cduuf_mav.zenoh_auth import write_credentials

        made = write_credentials(logs / "zenoh", fleet, gcs=("gcs",), usv={"usvs": list(range(1, len(sc.usvs) + 1))})
        zen_auth = str(made["gcs"])
        usv_auth = ["--zenoh-cfg", "listen/endpoints:[]", "--zenoh-auth", str(made["usvs"])]
    sitl = _child(["sitl", "--scenario", scenario_name, "--api-remote-base", str(port), "--api-local-base", str(port + 20),
                   "--gcs-port", "0", "--log-level", "WARNING", *sec_args], logs / "sitl.log", emulator_cpus)
    usv = None
    settings = GcsSettings(link=link, rate_hz=rate_hz, api_port_base=port, fleet=fleet,
                           zenoh=ZenohOptions(connect=(zen,), listen=(zen,), auth_file=zen_auth), time_limit_s=duration_s,
                           linger_s=1e9, align_to_telemetry=align,
                           switch_interval_s=switch_interval_s,
                           prewarm=prewarm, tick_trigger=tick_trigger,
                           prewarm_gap_s=GcsSettings.prewarm_gap_s if prewarm_gap_s is None else prewarm_gap_s,
                           realtime_priority=rt_priority, loop_cpu=loop_cpu,
                           trigger_spin=spin, signing_key=key)  # fly the whole time limit
    recorder = None
    if record:
        from cduuf_mav.recording import Recorder

        recorder = Recorder(logs / "recording", sc.name, cfg, feature_rules=sc.feature_rules, source="bench")
    live = None
    if foxglove_port is not None:  # the live view as cduuf gcs --foxglove runs it
        from cduuf_mav.foxglove_view.live import LiveView
        from cduuf_mav.foxglove_view.scene import SceneBuilder

        live = LiveView(SceneBuilder(sc.feature_names, cfg.d_min_m, sc.datum), port=foxglove_port, avoid_cpu=loop_cpu)
    station = GroundStation(sc, cfg, settings, recorder=recorder, live=live)
    try:
        station.setup()
        snaps: list = []
        if replay_ticks:  # keep every tick's snapshot, to re-time the controller on them in-process
            tick = station.controller.tick

            def keep(snap):
                snaps.append(snap)
                return tick(snap)

            station.controller.tick = keep
        usv = _child(["usv", "--scenario", scenario_name, "--fleet", fleet, "--epoch", repr(time.time()),
                      "--zenoh-connect", zen, *usv_auth], logs / "usv.log", emulator_cpus)
        outcome = station.run()
    finally:
        station.close()
        if recorder is not None:
            recorder.close()
        if live is not None:
            live.close()
        for p in (usv, sitl):
            if p is not None:
                stop_group(p, term_wait_s=3.0, kill_wait_s=2.0)
    tm = outcome.timings
    start = np.array([t.start for t in tm])
    sched = np.array([t.scheduled for t in tm])
    arrival = np.array([t.newest_arrival for t in tm])
    built = np.array([t.built for t in tm])
    solved = np.array([t.solved for t in tm])
    sent = np.array([t.sent for t in tm])
    solver = np.array([t.solver_s for t in tm])
    cpu = np.array([t.cpu_s for t in tm])
    controller = solved - built
    model = np.maximum(controller - solver, 0.0)
    period = 1.0 / rate_hz
    gcs_proc = (built - start) + model + (sent - solved)
    res: dict[str, Any] = {}
    if replay_ticks and snaps:
        from cduuf_mav.controller import Controller

        ctl = Controller(cfg, sc.feature_rules, len(sc.uavs), len(sc.usvs))
        ctl.tick(snaps[0])
        wall, sol = [], []
        for sn in snaps:
            if replay_gap_s > 0:  # idle between ticks as the loop does: the CPU caches go cold
                time.sleep(replay_gap_s)
            a = time.perf_counter()
            r = ctl.tick(sn)
            wall.append(time.perf_counter() - a)
            sol.append(float(r.diagnostics.solver_time_s))
        w, so = np.array(wall), np.array(sol)
        res["replay_controller"] = stats_ms(w)
        res["replay_solver"] = stats_ms(so)
        res["replay_model"] = stats_ms(np.maximum(w - so, 0.0))
    res.update({
        "signing": signing, "foxglove": foxglove_port, "zenoh_auth": zenoh_auth, "security": {str(u): c for u, c in outcome.security.items()},
        "scenario": scenario_name, "recording": record, "prewarm_on": settings.prewarm, "tick_trigger": tick_trigger if link == "pymavlink" else "clock", "prewarm_gap_s": settings.prewarm_gap_s, "rt_priority": rt_priority, "loop_cpu": loop_cpu, "spin": station.slot_spin, "align": align, "switch_interval_s": switch_interval_s, "n_uav": len(sc.uavs), "n_usv": len(sc.usvs), "link": link, "rate_hz": rate_hz,
        "ticks": len(tm), "backend": str(getattr(station.controller, "backend_name", "?")), "end": outcome.reason,
        "jitter": stats_ms(start - sched),
        "phase_shifts": int(getattr(station, "phase_shifts", 0)),
        "period_error": stats_ms(np.abs(np.diff(start) - period)) if len(tm) > 1 else None,
        "latency": stats_ms(sent - arrival),
        "wait": stats_ms(start - arrival),
        "snapshot": stats_ms(built - start),
        "controller": stats_ms(controller),
        "solver": stats_ms(solver),
        "model": stats_ms(model),
        "send": stats_ms(sent - solved),
        "gcs_processing_excl_solver": stats_ms(gcs_proc),
        "gcs_own": stats_ms((built - start) + (sent - solved)),
        "arrival_to_send_excl_solver": stats_ms(sent - arrival - solver),
        "tick_wall": stats_ms(sent - start),
        "tick_cpu": stats_ms(cpu),
        "prewarm": stats_ms(np.array([t.prewarm_s for t in tm if t.prewarm_s > 0])) if any(t.prewarm_s > 0 for t in tm) else None,
        "tick_waited": stats_ms((sent - start) - cpu),
        "overruns": int(np.sum(start - sched > period)),
        "mean_period_ms": float((start[-1] - start[0]) / (len(tm) - 1) * 1e3) if len(tm) > 1 else None,
        # telemetry trigger: ticks that started inside the slot, before the deadline, on a sample
        # that arrived since the slot opened (the burst caught), and ticks before the slot opened
        "in_slot_fraction": float(np.mean((start < sched + settings.trigger_late_s)
                                          & (arrival >= sched - settings.trigger_early_s))) if len(tm) else None,
        "before_slot": int(np.sum(start < sched - (settings.trigger_early_s if tick_trigger == "telemetry" and link == "pymavlink" else 0.0) - 1e-6)),
        "landed": len(outcome.touchdowns),
        "load": os.getloadavg()[0],
        "cpus": os.cpu_count(),
    })
    return res


def hot_path_costs(n: int = 20000) -> dict[str, float]:
    """Per-call cost (us, median of 5 batches of ``n``) of the setpoint encoder and the
    LOCAL_POSITION_NED decoder, unsigned and signed (signing: the encoder's hash, the verifier's
    hash and timestamp rules before the decode)."""
    import secrets
    import timeit

    from pymavlink.dialects.v20 import common as ml

    from cduuf_mav.mavlink_wire.setpoint import encode_accel_setpoint, encode_accel_setpoint_signed
    from cduuf_mav.mavlink_wire.telemetry import LOCAL_POSITION_NED
    from cduuf_mav.signing import SigningClock, SigningKey, Verifier, install_signing

    key = SigningKey(secrets.token_bytes(32))
    clock = SigningClock()
    mav = ml.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = ml.MAVLink_local_position_ned_message(123456, 1.5, -2.5, -20.0, 0.1, 0.2, -0.3)
    plain = msg.pack(mav)
    install_signing(mav, key, SigningClock(), 0)
    signed = [msg.pack(mav) for _ in range(5 * n + 10)]
    it = iter(signed)
    ver = Verifier(key, clock)

    def verify_decode() -> object:
        fr = next(it)
        return ver.check(fr) or LOCAL_POSITION_NED.decode(fr, True)

    cases = {
        "encode setpoint, unsigned": lambda: encode_accel_setpoint(1, 245, 190, 1, 1, 1000, 0.5, -0.5, 1.0),
        "encode setpoint, signed": lambda: encode_accel_setpoint_signed(1, 245, 190, 1, 1, 1000, 0.5, -0.5, 1.0, key, 1,
                                                                      clock.next()),
        "decode LOCAL_POSITION_NED, unsigned": lambda: LOCAL_POSITION_NED.decode(plain),
        "verify + decode LOCAL_POSITION_NED, signed": verify_decode,
    }
    out = {}
    for name, fn in cases.items():
        out[name] = float(np.median([timeit.timeit(fn, number=n) / n * 1e6 for _ in range(5)]))
    return out


FIGURES = [("everything but the solver", "gcs_processing_excl_solver"), ("  of which snapshot + send", "gcs_own"),
           ("arrival -> send excl. solver", "arrival_to_send_excl_solver"), ("  snapshot", "snapshot"),
           ("  send setpoints", "send"), ("  wait (arrival -> tick start)", "wait"), ("    solver", "solver")]


def print_pairs(offs: list[dict], ons: list[dict]) -> None:
    """Over the pairs: the median of each figure's signed-minus-unsigned difference."""
    print(f"\nover {len(ons)} pairs: median (min .. max) of signed minus unsigned, ms")
    for label, key in FIGURES:
        for stat in ("median", "p95"):
            d = [on[key][stat] - off[key][stat] for off, on in zip(offs, ons) if off.get(key) and on.get(key)]
            if d:
                print(f"{label:<34}{stat:>7}{float(np.median(d)):>+9.3f}  ({min(d):+.3f} .. {max(d):+.3f})")


def print_comparison(off: dict, on: dict, what: str = "") -> None:
    from cduuf_mav.signing import NOT_REFUSED

    print(f"\nsigned minus unsigned (ms; {what or 'one after the other'}; load {off['load']:.1f} / {on['load']:.1f})")
    print(f"{'ms':<34}{'unsigned med':>13}{'signed med':>11}{'diff':>8}{'unsigned p95':>14}{'signed p95':>11}{'diff':>8}")
    for label, key in FIGURES:
        a, b = off.get(key), on.get(key)
        if a and b:
            print(f"{label:<34}{a['median']:>13.3f}{b['median']:>11.3f}{b['median'] - a['median']:>+8.3f}"
                  f"{a['p95']:>14.3f}{b['p95']:>11.3f}{b['p95'] - a['p95']:>+8.3f}")
    refused = {u: {k: v for k, v in c.items() if v and k not in NOT_REFUSED}
               for u, c in on.get("security", {}).items()}
    print(f"signed run: frames accepted signed per UAV {[c.get('signed_ok', 0) for c in on.get('security', {}).values()]}, "
          f"refused {refused if any(refused.values()) else 'none'}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="paper-sinusoid", help="scenario (default paper-sinusoid: 5 UAVs x 6 USVs)")
    ap.add_argument("--rate-hz", type=float, default=DEFAULT_RATE_HZ, help=f"control rate (default {DEFAULT_RATE_HZ:g})")
    ap.add_argument("--link", choices=("pymavlink", "mavsdk"), default="pymavlink")
    ap.add_argument("--port-base", type=int, default=22800, help="UDP/TCP ports used: base .. base + 45")
    ap.add_argument("--duration", type=float, default=None, help="mission seconds (default: the scenario's duration)")
    ap.add_argument("--record", action="store_true", help="record (tlog + MCAP) as cduuf gcs does by default")
    ap.add_argument("--no-align", action="store_true", help="do not phase-align the ticks to the telemetry")
    ap.add_argument("--switch-interval", type=float, default=0.0005, metavar="S",
                    help="interpreter thread switch interval during the loop (default 0.0005; Python's is 0.005)")
    ap.add_argument("--replay-ticks", action="store_true",
                    help="afterwards, re-run the ticks' snapshots through a fresh controller in-process (no sockets) and time it")
    ap.add_argument("--replay-gap", type=float, default=0.0, metavar="S",
                    help="with --replay-ticks: sleep this long before each re-run tick (default 0: back to back)")
    ap.add_argument("--prewarm-gap", type=float, default=None, metavar="S",
                    help="end the prewarm this long before each tick (default: the ground station's, 0.0003)")
    ap.add_argument("--no-prewarm", action="store_true", help="no prewarm before the ticks")
    ap.add_argument("--tick-trigger", choices=("telemetry", "clock"), default="telemetry",
                    help="tick start: when the slot's telemetry is in (default, as the ground station) or at the scheduled time")
    ap.add_argument("--rt-priority", type=int, default=0, metavar="N",
                    help="run the loop thread under SCHED_FIFO priority N (needs root / CAP_SYS_NICE; default 0: off)")
    ap.add_argument("--no-pin", action="store_true",
                    help="no CPU layout (default, as cduuf up: the loop thread on the last CPU, the emulators on the others)")
    ap.add_argument("--trigger-spin", choices=("auto", "on", "off"), default="auto",
                    help="poll without sleeping in the trigger's slot (auto, as the ground station: when the loop is pinned)")
    ap.add_argument("--signing", choices=("off", "on", "both"), default="off",
                    help="MAVLink 2 signing: off (default), on, or both (unsigned then signed, and the difference)")
    ap.add_argument("--no-zenoh-auth", action="store_true",
                    help="the signed run without Zenoh authentication (default: signed runs also authenticate Zenoh "
                         "with user/password and the access control, as cduuf up does)")
    ap.add_argument("--pairs", type=int, default=1, metavar="N",
                    help="with --signing both: N pairs of runs, the order alternating (default 1)")
    ap.add_argument("--foxglove", type=int, default=None, metavar="PORT",
                    help="serve the Foxglove live view on PORT as cduuf gcs --foxglove does (default off)")
    ap.add_argument("--json", action="store_true", help="print JSON")
    args = ap.parse_args(argv)
    if args.pairs < 1:
        ap.error("--pairs must be >= 1")
    modes = {"off": [False], "on": [True], "both": [False, True]}[args.signing]
    if args.signing == "both":  # alternate the order, so a load that drifts over the runs does not favour one
        modes = [m for k in range(args.pairs) for m in ([False, True] if k % 2 == 0 else [True, False])]
    results = []
    for signing in modes:
        res = run(args.scenario, args.rate_hz, args.link, args.port_base, args.duration, args.record, not args.no_align,
                  args.switch_interval, args.replay_ticks, args.prewarm_gap, not args.no_prewarm, args.tick_trigger,
                  args.replay_gap, args.rt_priority, pin=not args.no_pin,
                  spin={"auto": None, "on": True, "off": False}[args.trigger_spin], signing=signing,
                  foxglove_port=args.foxglove, zenoh_auth=signing and not args.no_zenoh_auth)
        results.append(res)
        if not args.json:
            report(res)
    costs = hot_path_costs() if args.signing != "off" else None
    offs = [r for r in results if not r["signing"]]
    ons = [r for r in results if r["signing"]]
    if args.json:
        doc: dict[str, Any] = results[0] if len(results) == 1 else {"unsigned": offs, "signed": ons}
        if costs is not None:
            doc = {**doc, "hot_path_us": costs}
        print(json.dumps(doc, indent=2))
        return 0
    for k, (off, on) in enumerate(zip(offs, ons)):
        print_comparison(off, on, f"pair {k + 1} of {len(ons)}, {'unsigned' if k % 2 == 0 else 'signed'} first")
    if len(ons) > 1:
        print_pairs(offs, ons)
    if costs is not None:
        print("hot path per call (us, median of 5 x 20000): " + "; ".join(f"{k} {v:.2f}" for k, v in costs.items()))
    return 0


def report(res: dict) -> None:
    warm = f"gap {res['prewarm_gap_s'] * 1e3:g} ms" if res["prewarm_on"] else "off"
    print(f"{'SIGNED ' if res['signing'] else ''}{'ZENOH-AUTH ' if res.get('zenoh_auth') else ''}{res['scenario']}: {res['n_uav']} UAVs x {res['n_usv']} USVs, link {res['link']}, {res['rate_hz']:g} Hz, "
          f"backend {res['backend']}, recording {'on' if res['recording'] else 'off'}, Foxglove live view {res['foxglove'] or 'off'}, {res['ticks']} ticks, {res['overruns']} overruns, landed {res['landed']}, "
          f"load {res['load']:.1f} on {res['cpus']} CPUs, align {'on' if res['align'] else 'off'} ({res['phase_shifts']} phase shifts), switch interval {res['switch_interval_s'] * 1e3:g} ms, prewarm {warm}, tick trigger {res['tick_trigger']}, SCHED_FIFO {res['rt_priority'] or 'off'}, "
          f"loop CPU {'not pinned' if res['loop_cpu'] is None else str(res['loop_cpu']) + ' (emulators on the others)'}"
          + (f", slot {'spinning' if res['spin'] else 'sleeping'}" if res["tick_trigger"] == "telemetry" else ""))
    if res["mean_period_ms"] is not None:
        print(f"mean period {res['mean_period_ms']:.3f} ms (nominal {1e3 / res['rate_hz']:g}), "
              f"ticks before their slot opened {res['before_slot']}"
              + (f", ticks on the burst (in the slot, before its deadline) {100 * res['in_slot_fraction']:.1f} %"
                 if res["tick_trigger"] == "telemetry" else ""))
    print(f"{'ms':<34}{'median':>9}{'p95':>9}{'max':>9}")
    rows = [("tick start jitter", "jitter"), ("|period - nominal|", "period_error"),
            ("latency arrival -> send", "latency"), ("  wait (arrival -> tick start)", "wait"),
            ("  snapshot", "snapshot"), ("  controller.tick", "controller"), ("    solver", "solver"),
            ("    model update / checks", "model"), ("  send setpoints", "send"),
            ("everything but the solver", "gcs_processing_excl_solver"),
            ("  of which snapshot + send", "gcs_own"),
            ("arrival -> send excl. solver", "arrival_to_send_excl_solver"),
            ("tick start -> last send (wall)", "tick_wall"),
            ("  loop thread CPU in it", "tick_cpu"),
            ("  wall - CPU (waited)", "tick_waited"),
            ("prewarm before the tick", "prewarm"),
            ("in-process re-run: controller.tick", "replay_controller"),
            ("  solver", "replay_solver"), ("  model update / checks", "replay_model")]
    for label, key in rows:
        v = res.get(key)
        if v is not None:
            print(f"{label:<34}{v['median']:>9.3f}{v['p95']:>9.3f}{v['max']:>9.3f}")


if __name__ == "__main__":
    sys.exit(main())
