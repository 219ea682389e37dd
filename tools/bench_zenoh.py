"""Benchmark: USV-state latency and sustained rate over Zenoh on this machine.

For each fleet size N (default 6 and 50) it starts ``cduuf usv`` in its own process with N
USVs on circles publishing at R Hz (default 50), and a fleet view in this process connected to
it over loopback TCP. After a warm-up it measures for D seconds:

- latency: receipt wall time - the sample's ``stamp_unix_s`` (same host clock), per sample:
  median, p95, max;
- sustained rate: accepted samples per second, against the N x R offered, and the loss;
- the fleet view's ``snapshot()`` time (what the ground station pays every tick);
- CPU use (% of one core) of the publisher process and of this (subscriber) process.

    python tools/bench_zenoh.py [--sizes 6,50] [--rate-hz 50] [--duration 10] [--port 21900]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from benchkit import process_cpu_s, spread, stop_group
from cduuf_mav.fleet_view import FleetView
from cduuf_mav.zenoh_config import ZenohOptions, open_session


def scenario_toml(n: int) -> str:
    """A scenario with ``n`` USVs on concentric circles (and one UAV, which the USVs ignore)."""
    lines = [f'name = "bench-{n}"', "duration_s = 600.0", "[[uavs]]", "features = { size_m = 0.3, energy_wh = 70 }"]
    for k in range(n):
        lines += [
            "[[usvs]]",
            f'path = {{ kind = "circle", radius_m = {5 + 2 * k}, omega_radps = 0.1, phase_rad = {0.1 * k} }}',
            "features = { size_m = 1.0, energy_wh = 200 }",
        ]
    return "\n".join(lines) + "\n"


def run_one(n: int, rate_hz: float, duration_s: float, warmup_s: float, port: int, tmp: Path) -> dict:
    """Measure one fleet size; returns the figures."""
    path = tmp / f"bench-{n}.toml"
    path.write_text(scenario_toml(n))
    fleet = f"bench-{n}-{os.getpid()}"
    cmd = [sys.executable, "-m", "cduuf_mav.cli", "usv", "--scenario", str(path), "--fleet", fleet,
           "--rate-hz", str(rate_hz), "--zenoh-listen", f"tcp/127.0.0.1:{port}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    session = open_session(ZenohOptions.loopback(port, listen=False))
    view = FleetView(session, fleet, usv_ids=range(1, n + 1), stale_after_s=1.0)
    lat: list[float] = []
    lock = threading.Lock()
    recording = threading.Event()

    def listener(key, raw, t_rx, st, reason) -> None:
        if st is not None and recording.is_set():
            with lock:
                lat.append(t_rx - st.stamp_unix_s)

    view.add_listener(listener)
    try:
        end = time.monotonic() + 15.0
        while not view.snapshot().available.all():
            if time.monotonic() > end or proc.poll() is not None:
                assert proc.stderr is not None  # stderr=PIPE
                raise RuntimeError(f"no samples from the emulator: {proc.stderr.read().decode() if proc.poll() is not None else 'timeout'}")
            time.sleep(0.05)
        time.sleep(warmup_s)
        c0 = view.counters()
        cpu0_pub, cpu0_self = process_cpu_s(proc.pid), time.process_time()
        recording.set()
        t0 = time.monotonic()
        snap_t: list[float] = []
        while time.monotonic() - t0 < duration_s:  # a 50 Hz "ground station" taking snapshots
            a = time.perf_counter()
            view.snapshot()
            snap_t.append(time.perf_counter() - a)
            time.sleep(0.02)
        recording.clear()
        elapsed = time.monotonic() - t0
        c1 = view.counters()
        cpu_pub = (process_cpu_s(proc.pid) - cpu0_pub) / elapsed
        cpu_self = (time.process_time() - cpu0_self) / elapsed
    finally:
        view.close()
        session.close()
        stop_group(proc)
    accepted = c1["accepted"] - c0["accepted"]
    la = spread(lat, 1e3)
    st = spread(snap_t, 1e6)
    return {
        "n": n,
        "offered_hz": n * rate_hz,
        "rate_hz": accepted / elapsed,
        "loss_pct": max(0.0, 100.0 * (1.0 - accepted / (n * rate_hz * elapsed))),
        "rejected": c1["rejected"] - c0["rejected"],
        "lat_med_ms": la["median"],
        "lat_p95_ms": la["p95"],
        "lat_max_ms": la["max"],
        "snap_med_us": st["median"],
        "snap_p95_us": st["p95"],
        "cpu_pub_pct": 100.0 * cpu_pub,
        "cpu_sub_pct": 100.0 * cpu_self,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="6,50", help="fleet sizes (default: %(default)s)")
    ap.add_argument("--rate-hz", type=float, default=50.0, help="per-USV publish rate (default: %(default)s)")
    ap.add_argument("--duration", type=float, default=10.0, help="measured seconds per size (default: %(default)s)")
    ap.add_argument("--warmup", type=float, default=1.0, help="seconds before measuring (default: %(default)s)")
    ap.add_argument("--port", type=int, default=21900, help="loopback TCP port (default: %(default)s)")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    print(f"Zenoh USV-state benchmark: {args.rate_hz:g} Hz per USV, {args.duration:g} s per size, "
          f"publisher in its own process, loopback TCP, {os.cpu_count()} CPUs")
    print(f"{'USVs':>5} {'offered/s':>10} {'received/s':>11} {'loss%':>6} {'lat med ms':>11} {'p95 ms':>8} "
          f"{'max ms':>8} {'snapshot med us':>16} {'p95 us':>8} {'CPU pub%':>9} {'CPU sub%':>9}")
    with tempfile.TemporaryDirectory() as tmp:
        for k, n in enumerate(sizes):
            r = run_one(n, args.rate_hz, args.duration, args.warmup, args.port + k, Path(tmp))
            print(f"{r['n']:>5} {r['offered_hz']:>10.0f} {r['rate_hz']:>11.1f} {r['loss_pct']:>6.2f} "
                  f"{r['lat_med_ms']:>11.3f} {r['lat_p95_ms']:>8.3f} {r['lat_max_ms']:>8.2f} "
                  f"{r['snap_med_us']:>16.1f} {r['snap_p95_us']:>8.1f} {r['cpu_pub_pct']:>9.1f} {r['cpu_sub_pct']:>9.1f}", flush=True)
            if r["rejected"]:
                print(f"      ({r['rejected']} samples rejected)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
