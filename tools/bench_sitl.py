"""Benchmark of the UAV emulator: CPU use and setpoint-to-telemetry latency for 5, 20, 50 UAVs.

For each fleet size it starts ``cduuf sitl --count N`` as a separate process (default PX4-like
telemetry rates on the API link and on the GCS link, physics at 100 Hz, UAVs hovering at 20 m),
puts every UAV in offboard and streams acceleration setpoints to each at 20 Hz (as MAVSDK does).
Every ~0.5 s (staggered per UAV) the x acceleration flips between +1 and -1 m/s^2.

- CPU: the emulator process's user+system time over the measuring window / wall time
  (1.0 = one core), from /proc/<pid>/stat.
- Latency: from sending the first setpoint of a flip to receiving the first LOCAL_POSITION_NED
  whose north velocity departs (> 5 mm/s) from the extrapolation of the previous acceleration.
  It includes the physics step (10 ms), the telemetry period (33 ms at PX4's 30 Hz) and both
  processes' scheduling on this (shared) machine.

Usage: python tools/bench_sitl.py [--sizes 5,20,50] [--seconds 10] [--port-base 24000]
"""

from __future__ import annotations

import argparse
import math
import os
import random
import selectors
import socket
import subprocess
import sys
import time
from typing import cast

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as ml

from benchkit import process_cpu_s, spread, stop_group
from cduuf_mav.mavlink_wire.frame import msgid


def run_size(n: int, seconds: float, base: int) -> dict[str, float]:
    api_remote, api_local, gcs_local, gcs_port = base + 0, base + 100, base + 200, base + 399
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the GCS port: bound, never read
    sink.bind(("127.0.0.1", gcs_port))
    socks = []
    for i in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", api_remote + i))
        s.setblocking(False)
        socks.append(s)
    proc = subprocess.Popen([sys.executable, "-m", "cduuf_mav.cli", "sitl", "--count", str(n), "--altitude", "20",
                             "--api-remote-base", str(api_remote), "--api-local-base", str(api_local),
                             "--gcs-local-base", str(gcs_local), "--gcs-port", str(gcs_port), "--log-level", "WARNING"],
                            start_new_session=True)
    mav = ml.MAVLink(None, srcSystem=245, srcComponent=190)
    sel = selectors.DefaultSelector()
    for i, s in enumerate(socks):
        sel.register(s, selectors.EVENT_READ, i)
    vehicle_addr = [("127.0.0.1", api_local + i) for i in range(n)]
    nan = math.nan
    acc = [0.0] * n
    last_sp = [0.0] * n
    flip_at = [math.inf] * n
    flip_sent: list[float | None] = [None] * n
    prev: list[tuple[float, float] | None] = [None] * n  # (t_boot s, vx) of the last LPN
    acc_before = [0.0] * n
    lat: list[float] = []
    rx = 0

    def send_sp(i: int, now: float) -> None:
        msg = mav.set_position_target_local_ned_encode(0, 1 + i, 1, ml.MAV_FRAME_LOCAL_NED, 3135, nan, nan, nan,
                                                       nan, nan, nan, acc[i], 0.0, 0.0, nan, nan)
        socks[i].sendto(msg.pack(mav), vehicle_addr[i])
        last_sp[i] = now

    rng = random.Random(1)
    try:
        t_start = time.monotonic()
        # warm-up: stream zeros, then ask for offboard
        while time.monotonic() - t_start < 2.0:
            now = time.monotonic()
            for i in range(n):
                if now - last_sp[i] >= 0.05:
                    send_sp(i, now)
            for key, _ in sel.select(0.005):
                try:
                    while True:
                        cast(socket.socket, key.fileobj).recvfrom(4096)
                except BlockingIOError:
                    pass
        for i in range(n):
            cmd = mav.command_long_encode(1 + i, 1, 176, 0, 129, 6, nan, nan, nan, nan, nan)
            socks[i].sendto(cmd.pack(mav), vehicle_addr[i])
        now = time.monotonic()
        for i in range(n):
            flip_at[i] = now + 0.5 + rng.random() * 0.5
        cpu0, wall0 = process_cpu_s(proc.pid), time.monotonic()
        t_end = wall0 + seconds
        while True:
            now = time.monotonic()
            if now >= t_end:
                break
            for i in range(n):
                if now >= flip_at[i]:
                    acc_before[i] = acc[i]
                    acc[i] = 1.0 if acc[i] <= 0.0 else -1.0
                    flip_at[i] = now + 0.45 + rng.random() * 0.1
                    send_sp(i, now)
                    flip_sent[i] = now
                elif now - last_sp[i] >= 0.05:
                    send_sp(i, now)
            for key, _ in sel.select(0.002):
                i = key.data
                s = cast(socket.socket, key.fileobj)
                while True:
                    try:
                        data = s.recv(4096)
                    except BlockingIOError:
                        break
                    rx += 1
                    # LOCAL_POSITION_NED only, found in the header without decoding the rest
                    if msgid(data) != ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                        continue
                    m = mav.decode(bytearray(data))
                    t_boot, vx = m.time_boot_ms / 1000.0, m.vx
                    p = prev[i]
                    prev[i] = (t_boot, vx)
                    if flip_sent[i] is not None and p is not None:
                        expected = p[1] + acc_before[i] * (t_boot - p[0])
                        if abs(vx - expected) > 0.005:
                            lat.append(time.monotonic() - flip_sent[i])
                            flip_sent[i] = None
        cpu = (process_cpu_s(proc.pid) - cpu0) / (time.monotonic() - wall0)
    finally:
        stop_group(proc)
        for s in socks:
            s.close()
        sink.close()
    st = spread(lat, 1e3)
    return {"n": n, "cpu_cores": cpu, "lat_median_ms": st["median"], "lat_p95_ms": st["p95"], "lat_max_ms": st["max"],
            "flips": len(lat), "rx_per_s": rx / seconds}


def micro() -> dict[str, float]:
    """Per-call costs (us) of the hot path: one physics step (scalar, as shipped, and the same
    double integrator written with per-vehicle numpy 3-vectors for comparison) and one
    LOCAL_POSITION_NED encode."""
    import timeit

    import numpy as np

    from cduuf_mav.mavlink_wire.px4_modes import FlightMode
    from sitl.params import ParamStore
    from sitl.vehicle import Setpoint, Vehicle

    v = Vehicle(ParamStore(1, {"energy_wh": 70.0}), [0.0, 0.0, 20.0])
    sp = Setpoint(acc=(0.1, 0.2, 0.0))
    v.on_setpoint(sp, 0.0)
    v.set_mode(FlightMode.OFFBOARD, 0.0)
    n = 20000

    def scalar_tick() -> None:
        v.on_setpoint(sp, 0.0)
        v.step(0.01, 0.0)

    t_scalar = timeit.timeit(scalar_tick, number=n) / n
    p, vel, a = np.zeros(3), np.zeros(3), np.array([0.1, 0.2, 0.0])

    def np_step() -> None:
        u = np.clip(a, -10.0, 10.0)
        p[:] = p + vel * 0.01 + 0.5 * u * 1e-4
        vel[:] = vel + u * 0.01
        np.linalg.norm(u)

    t_numpy = timeit.timeit(np_step, number=n) / n
    mav = ml.MAVLink(None, srcSystem=1, srcComponent=1)
    t_enc = timeit.timeit(lambda: mav.local_position_ned_encode(1, 1.0, 2.0, 3.0, 0.1, 0.2, 0.3).pack(mav),
                          number=n) / n
    return {"step_us": 1e6 * t_scalar, "numpy_integrator_us": 1e6 * t_numpy, "encode_us": 1e6 * t_enc}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="5,20,50")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--port-base", type=int, default=24000)
    args = ap.parse_args()
    m = micro()
    print(f"hot path: Vehicle.step {m['step_us']:.1f} us (mode machine + control + battery, scalar); "
          f"bare numpy integrator {m['numpy_integrator_us']:.1f} us; LOCAL_POSITION_NED encode {m['encode_us']:.1f} us")
    print(f"{'UAVs':>5} {'CPU (cores)':>12} {'lat median ms':>14} {'lat p95 ms':>11} {'lat max ms':>11} "
          f"{'samples':>8} {'API msgs/s rx':>14}")
    for n in (int(x) for x in args.sizes.split(",")):
        r = run_size(n, args.seconds, args.port_base)
        print(f"{r['n']:>5} {r['cpu_cores']:>12.2f} {r['lat_median_ms']:>14.1f} {r['lat_p95_ms']:>11.1f} "
              f"{r['lat_max_ms']:>11.1f} {r['flips']:>8d} {r['rx_per_s']:>14.0f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
