"""Cost of recording on the ground station's hot path.

    python tools/bench_recorder.py

Prints the per-call time of ``Recorder.mavlink_in``, ``usv_sample`` and ``decision`` (5 x 6
fleet snapshot), and the wake-up lateness of a 50 Hz control loop while a second thread records
``--frames-per-s`` MAVLink frames per second (the recorder's writer thread shares the GIL).
Figures: median, p95, max. Asserts nothing.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchkit import spread


def _fmt(x: list[float], unit: float, name: str) -> str:
    s = spread(x, unit)
    return f"median {s['median']:.2f}, p95 {s['p95']:.2f}, max {s['max']:.2f} {name}"


class _Sink:
    last = b""

    def write(self, b: bytes) -> None:
        self.last = bytes(b)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames-per-s", type=float, default=4000.0, help="telemetry rate recorded meanwhile")
    ap.add_argument("--seconds", type=float, default=6.0, help="length of the control-loop test")
    args = ap.parse_args()
    from pymavlink.dialects.v20 import common as ml

    from cduuf_mav.fleet import TickDiagnostics, TickResult
    from cduuf_mav.recording import Recorder
    from cduuf_mav.scenario import load_scenario

    mav = ml.MAVLink(_Sink(), srcSystem=1, srcComponent=1)
    mav.local_position_ned_send(0, 1.0, 2.0, -25.0, 1.0, 0.0, 0.0)
    frame = mav.file.last
    sc = load_scenario("paper-sinusoid")
    q, p = sc.uav_initial_states(0)
    snap = sc.snapshot(1.0, q, p)
    result = TickResult(np.zeros((5, 3)), (1, 2, 3, 4, 5), TickDiagnostics("optimal", "gurobi", 0.005, 0.004, 1.0))
    payload = (b'{"schema":"cduuf.usv_state.v1","usv_id":1,"t_s":1.0,"stamp_unix_s":1.0,"position_enu_m":[1,2,0],'
               b'"velocity_enu_mps":[1,0,0],"features":{"size_m":1,"energy_wh":200}}')
    with tempfile.TemporaryDirectory() as d:
        rec = Recorder(Path(d) / "r", sc.name, {})
        for name, call, n in (("mavlink_in", lambda: rec.mavlink_in(frame, 1), 20000),
                              ("usv_sample", lambda: rec.usv_sample(1, payload), 5000),
                              ("decision", lambda: rec.decision(snap, result), 2000)):
            ts = []
            for _ in range(n):
                t = time.perf_counter()
                call()
                ts.append(time.perf_counter() - t)
            print(f"{name:>10}: {_fmt(ts, 1e6, 'us')} per call ({n} calls)")
        stop = threading.Event()
        batch = max(1, int(args.frames_per_s / 100))

        def pump() -> None:
            while not stop.is_set():
                for _ in range(batch):
                    rec.mavlink_in(frame, 1)
                time.sleep(0.01)

        th = threading.Thread(target=pump)
        th.start()
        late = []
        t_next = time.perf_counter()
        for _ in range(int(args.seconds * 50)):
            t_next += 0.02
            time.sleep(max(0.0, t_next - time.perf_counter()))
            late.append(time.perf_counter() - t_next)
            rec.decision(snap, result)
        stop.set()
        th.join()
        st = rec.close()
        print(f"50 Hz loop recording its decisions while {args.frames_per_s:.0f} frames/s are recorded: wake-up "
              f"lateness {_fmt(late, 1e3, 'ms')}; {st['frames_in']} frames, {st['decisions']} decisions, "
              f"dropped {st['dropped']}, errors {st['errors']}")
    import os

    print(f"(machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
