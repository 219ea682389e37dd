"""Cost of the Foxglove channels to a control loop in the same process (the GIL is shared).

    python tools/bench_foxglove.py [--seconds 20] [--pairs 3]

A 25 Hz loop thread (absolute schedule, as the ground station's) does about 1 ms of controller-
like work per tick (numpy on a 5 x 6 fleet) and hands the tick to a recorder and, in the
``live`` mode, to the live view, whose clients a second process subscribes to every channel
(the client counts what it gets). Modes, alternating ``--pairs`` times so a drifting machine
load favours none:

- ``base``: recorder without the Foxglove channels (``scene_hz=None``);
- ``rec``: recorder with them (the default: built on its writer thread);
- ``live``: ``rec`` plus ``LiveView`` on ``--port`` with one subscribed client.

Prints per mode median / p95 / max (ms) of the loop's wake-up lateness and of its tick's work
(wall), the ``decision`` calls' cost (us), the live client's message counts, and the per-call
costs of the loop's copy and of each message's build. Asserts nothing.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _client(url: str, seconds: float) -> None:
    """Subscribe to every advertised channel for ``seconds``; print the counts as JSON."""
    import websockets

    async def go() -> dict[str, int]:
        counts: dict[str, int] = {}
        for _ in range(100):
            try:
                ws = await websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None)  # type: ignore[list-item]
                break
            except OSError:
                await asyncio.sleep(0.1)
        else:
            return counts
        names: dict[int, str] = {}
        end = time.monotonic() + seconds
        async with ws:
            while time.monotonic() < end:
                try:
                    m = await asyncio.wait_for(ws.recv(), timeout=0.5)
                except TimeoutError:
                    continue
                except websockets.exceptions.ConnectionClosed:  # the run ended first
                    break
                if isinstance(m, str):
                    d = json.loads(m)
                    if d.get("op") == "advertise":
                        subs = []
                        for ch in d["channels"]:
                            sid = len(names) + 1
                            names[sid] = ch["topic"]
                            subs.append({"id": sid, "channelId": ch["id"]})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif m[:1] == b"\x01":
                    t = names.get(int.from_bytes(m[1:5], "little"), "?")
                    counts[t] = counts.get(t, 0) + 1
        return counts

    print(json.dumps(asyncio.run(go())))


def _fleet(k: int) -> tuple[Any, Any]:
    from cduuf_mav.fleet import FleetSnapshot, TickDiagnostics, TickResult

    t = k * 0.04
    rng = np.random.default_rng(k)
    snap = FleetSnapshot(
        t_s=t, uav_ids=(1, 2, 3, 4, 5), uav_position_enu_m=rng.normal(0, 10, (5, 3)) + [0, 0, 20],
        uav_velocity_enu_mps=rng.normal(0, 1, (5, 3)), uav_features=np.tile([0.3, 70.0], (5, 1)),
        uav_accel_limit_mps2=np.full(5, 10.0), usv_ids=(1, 2, 3, 4, 5, 6),
        usv_position_enu_m=np.c_[np.arange(6) * 8.0, np.sin(t + np.arange(6)), np.zeros(6)],
        usv_velocity_enu_mps=np.c_[np.ones(6), np.cos(t + np.arange(6)), np.zeros(6)], usv_accel_enu_mps2=np.zeros((6, 3)),
        usv_features=np.tile([1.0, 200.0], (6, 1)))
    return snap, TickResult(np.zeros((5, 3)), (1, 2, 3, 4, 5), TickDiagnostics("optimal", "gurobi", 0.001, 0.0005))


def _work() -> None:
    a = np.random.default_rng(0).normal(size=(60, 60))
    t = time.perf_counter()
    while time.perf_counter() - t < 0.001:  # about 1 ms of numpy, holding and releasing the GIL as the solver does
        a = a @ a.T
        a /= np.abs(a).max()


def run_mode(mode: str, seconds: float, port: int) -> dict[str, Any]:
    from cduuf_mav.config import load_config
    from cduuf_mav.foxglove_view.live import LiveView
    from cduuf_mav.foxglove_view.scene import SceneBuilder
    from cduuf_mav.recording import Recorder

    folder = Path(tempfile.mkdtemp(prefix="bench_foxglove_")) / "rec"
    rec = Recorder(folder, "paper-sinusoid", load_config(None), source="bench", scene_hz=None if mode == "base" else 10.0)
    live = client = None
    if mode == "live":
        live = LiveView(SceneBuilder(["size_m", "energy_wh"], 1.0, (30.5, 114.4, 0.0)), port=port)
        client = subprocess.Popen([sys.executable, __file__, "--client", live.url, str(seconds + 1.0)],
                                  stdout=subprocess.PIPE, text=True)
        time.sleep(1.0)
    late, work, calls = [], [], []
    period = 0.04
    t0 = time.perf_counter() + 0.1

    def loop() -> None:
        k = 0
        while True:
            due = t0 + k * period
            if due - t0 > seconds:
                return
            time.sleep(max(0.0, due - time.perf_counter()))
            a = time.perf_counter()
            late.append(a - due)
            snap, res = _fleet(k)
            _work()
            b = time.perf_counter()
            rec.decision(snap, res)
            if live is not None:
                live.decision(snap, res)
            calls.append(time.perf_counter() - b)
            work.append(b - a)
            k += 1

    th = threading.Thread(target=loop)
    th.start()
    th.join()
    st = rec.close()
    out: dict[str, Any] = {"mode": mode, "ticks": len(late), "late": late, "work": work, "calls": calls,
                           "scene_frames": st.get("scene_frames", 0)}
    if live is not None:
        out["live"] = live.close()
    if client is not None:
        try:
            text, _ = client.communicate(timeout=seconds + 30)
            out["client"] = json.loads(text or "{}")
        except (subprocess.TimeoutExpired, ValueError):
            client.kill()
            out["client"] = {}
    return out


def per_call_costs(n: int = 2000) -> dict[str, tuple[float, float]]:
    """Median and p95 (us) of the hot path's copy (``frame_from_tick``) and of building each
    message on the publisher thread (5 x 6 fleet)."""
    from cduuf_mav.foxglove_view.scene import SceneBuilder, frame_from_tick

    snap, res = _fleet(3)
    b = SceneBuilder(["size_m", "energy_wh"], 1.0, (30.5, 114.4, 0.0))
    fr = frame_from_tick(snap, res, 0, 1.0)
    out = {}
    for name, fn in (("loop: frame_from_tick", lambda: frame_from_tick(snap, res, 0, 1.0)),
                     ("metrics", lambda: b.metrics(fr)), ("scene + encode", lambda: b.scene(fr).encode()),
                     ("transforms + encode", lambda: b.transforms(fr).encode()),
                     ("11 fixes + encode", lambda: [m.encode() for _, m in b.fixes(fr)])):
        ts = []
        for _ in range(n):
            a = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - a)
        us = np.array(ts) * 1e6
        out[name] = (float(np.median(us)), float(np.percentile(us, 95)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each run (default 20 s)")
    ap.add_argument("--pairs", type=int, default=3, help="rounds of the three modes (default 3)")
    ap.add_argument("--port", type=int, default=8765, help="the live view's port (default 8765)")
    ap.add_argument("--client", nargs=2, metavar=("URL", "SECONDS"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.client:
        _client(args.client[0], float(args.client[1]))
        return 0
    order = ["base", "rec", "live"]
    by_mode: dict[str, list[dict[str, Any]]] = {m: [] for m in order}
    for k in range(args.pairs):
        for mode in (order if k % 2 == 0 else order[::-1]):
            by_mode[mode].append(run_mode(mode, args.seconds, args.port))
    print(f"{args.pairs} x {args.seconds:g} s per mode, 25 Hz loop, load {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print(f"{'mode':<6}{'wake-up late ms (median p95 max)':>36}{'tick work ms (median p95 max)':>34}{'decision calls us (median p95)':>34}")
    for mode in order:
        runs = by_mode[mode]
        late = np.concatenate([r["late"] for r in runs]) * 1e3
        work = np.concatenate([r["work"] for r in runs]) * 1e3
        calls = np.concatenate([r["calls"] for r in runs]) * 1e6

        def f(a: np.ndarray) -> str:
            return f"{np.median(a):8.3f}{np.percentile(a, 95):8.3f}{a.max():8.2f}"

        print(f"{mode:<6}{f(late):>36}{f(work):>34}{np.median(calls):>17.1f}{np.percentile(calls, 95):>9.1f}")
    for r in by_mode["live"]:
        print(f"live run: {r['ticks']} ticks, view {r['live']}, client received {r['client']}")
    print("per call, us (median / p95): " + "; ".join(f"{k} {m:.1f} / {p:.1f}" for k, (m, p) in per_call_costs().items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
