"""The fault matrix: ``cduuf up --faults PROFILE`` once (or ``--runs N`` times) per condition, and a
table of what happened, judged on the emulators' ground truth.

    python tools/bench_faults.py                          # every condition, one run each
    python tools/bench_faults.py --runs 3 --conditions none,loss5
    python tools/bench_faults.py --markdown               # the table as Markdown (docs/faults.md)

Conditions (``cduuf_mav/faults/profiles/<name>.toml``): none; 5 % loss; 20 % loss + 50 +- 12 ms
delay on every link; 100 +- 25 ms delay (reordering, as netem's jitter, and in order: fifo); 40 % loss; 300 ms delay; ground station SIGSTOP for
2 s at t = 6 s; USV emulators killed at t = 8 s. Each run goes into a network namespace of its
own when run as root (``ip netns``; its loopback cannot clash with anything), else onto loopback
ports from ``--port-base``. ``--burners K`` keeps K CPU burners running through the matrix
(K = 2: one on each core of this machine). Runs are sequential (each ``cduuf up`` lays the stack out over the
machine's CPUs). Columns: impairment | landed | min inter-UAV distance (on the emulators'
truth) | infeasible ticks | fallback ticks | exit; with several runs, median [min..max]
(landed and distance: the min is the worst; ticks: the max is). Run folders are kept under
``--out`` (default a temporary folder, printed). Exit status 0 (the table is the result).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]

CONDITIONS: dict[str, str] = {
    "none": "none",
    "loss5": "5 % loss",
    "loss20-delay50": "20 % loss + 50 +- 12 ms delay, every link",
    "delay100": "100 +- 25 ms delay",
    "delay100-fifo": "100 +- 25 ms delay, in order (fifo)",
    "loss40": "40 % loss",
    "delay300": "300 ms delay",
    "gcs-stop": "ground station SIGSTOP 2 s at t = 6 s",
    "usv-kill": "USV emulators killed at t = 8 s",
    "gcs-kill": "ground station killed -9 at t = 6 s (not restarted)",
}


def run_one(name: str, out: Path, port: int, netns: str | None, seed: int, extra: list[str],
            timeout_s: float) -> dict[str, Any]:
    """One ``cduuf up --faults name``; returns its figures."""
    argv = [sys.executable, "-m", "cduuf_mav.cli", "up", "--faults", name, "--fault-seed", str(seed), "--out", str(out),
            "--api-port-base", str(port), "--api-local-base", str(port + 20), "--zenoh-port", str(port + 40),
            "--fault-port-base", str(port + 60), "--fleet", f"bench{os.getpid()}{name.replace('-', '')}",
            "--no-figures", "--quiet", *extra]
    if netns:
        argv = ["ip", "netns", "exec", netns, *argv]
    t0 = time.monotonic()
    try:
        res = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, cwd=REPO)
        code: int | str = res.returncode
        stderr = res.stderr
    except subprocess.TimeoutExpired as exc:
        code, stderr = "timeout", (exc.stderr or b"").decode(errors="replace") if isinstance(exc.stderr, bytes) else str(exc.stderr or "")
    wall = time.monotonic() - t0
    row: dict[str, Any] = {"condition": name, "exit": code, "wall_s": wall, "landed": None, "n_uav": None,
                           "truth_min_m": None, "gcs_min_m": None, "infeasible": None, "fallback": None,
                           "reason": None, "out": str(out)}
    fail = [ln for ln in stderr.splitlines() if ln.startswith("cduuf up: FAILED:")]
    row["reason"] = fail[-1][len("cduuf up: FAILED: "):] if fail else None
    try:
        s = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        if row["reason"] is None:
            tail = [ln for ln in stderr.splitlines() if ln.strip()][-2:]
            row["reason"] = "no summary: " + " / ".join(tail)
        return row
    g = s.get("gcs", {})
    row["landed"] = g.get("landed")
    row["n_uav"] = len(s.get("uav_ids") or [])
    row["truth_min_m"] = (s.get("truth") or {}).get("min_distance_m")
    row["gcs_min_m"] = (s.get("min_distance") or {}).get("distance_m")
    row["infeasible"] = s.get("infeasible_ticks")
    row["fallback"] = s.get("fallback_ticks")
    row["ticks"] = s.get("n_ticks")
    row["truth_below"] = (s.get("truth") or {}).get("samples_below_d_min")
    return row


def _fmt(vals: list[Any], spec: str, worst: str) -> str:
    xs = [v for v in vals if isinstance(v, int | float)]
    if not xs:
        return "-"
    if len(vals) == 1:
        return format(xs[0], spec)
    lo, hi, med = min(xs), max(xs), float(np.median(xs))
    missing = len(vals) - len(xs)
    return f"{format(med, spec)} [{format(lo, spec)}..{format(hi, spec)}]" + (f" ({missing} none)" if missing else "")


def table(rows: list[dict[str, Any]], markdown: bool) -> str:
    head = ["impairment", "landed", "min inter-UAV distance, truth (m)", "infeasible ticks", "fallback ticks", "exit"]
    body = []
    for name in dict.fromkeys(r["condition"] for r in rows):
        rs = [r for r in rows if r["condition"] == name]
        n = next((r["n_uav"] for r in rs if r["n_uav"]), 5)
        landed = _fmt([r["landed"] for r in rs], "d" if len(rs) == 1 else ".0f", "min")
        label = CONDITIONS.get(name, name) + (f", {rs[0]['burners']} CPU burner(s)" if rs[0].get("burners") else "")
        body.append([label, f"{landed}/{n}", _fmt([r["truth_min_m"] for r in rs], ".3f", "min"),
                     _fmt([r["infeasible"] for r in rs], "d" if len(rs) == 1 else ".0f", "max"),
                     _fmt([r["fallback"] for r in rs], "d" if len(rs) == 1 else ".0f", "max"),
                     ", ".join(str(r["exit"]) for r in rs)])
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(b) + " |" for b in body]
        return "\n".join(lines)
    w = [max(len(h), *(len(b[k]) for b in body)) for k, h in enumerate(head)]
    out = [" | ".join(h.ljust(w[k]) for k, h in enumerate(head)), "-+-".join("-" * x for x in w)]
    out += [" | ".join(c.ljust(w[k]) for k, c in enumerate(b)) for b in body]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--conditions", default=",".join(CONDITIONS), help="comma-separated profile names (default: all)")
    ap.add_argument("--runs", type=int, default=1, help="runs per condition (default 1)")
    ap.add_argument("--seed", type=int, default=1, help="fault seed of the first run (run k: seed + k)")
    ap.add_argument("--port-base", type=int, default=25500, help="ports port..port+64 (default 25500)")
    ap.add_argument("--no-netns", action="store_true", help="do not use a network namespace even as root")
    ap.add_argument("--out", type=Path, default=None, help="keep the run folders here (default: a temporary folder)")
    ap.add_argument("--timeout", type=float, default=150.0, help="wall-time limit of one cduuf up (s)")
    ap.add_argument("--burners", type=int, default=0,
                    help="CPU burners (python -c 'while 1: pass') running through the whole matrix (default 0)")
    ap.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    ap.add_argument("--json", type=Path, default=None, help="also write every run's figures to this file")
    ap.add_argument("extra", nargs="*", help="after --: more cduuf up options, e.g. -- --link mavsdk")
    args = ap.parse_args(argv)
    names = [c.strip() for c in args.conditions.split(",") if c.strip()]
    from cduuf_mav.faults.profile import ProfileError, load_profile

    for n in names:
        try:
            load_profile(n)
        except ProfileError as exc:
            print(f"bench_faults: {exc}", file=sys.stderr)
            return 2
    root = args.out or Path(tempfile.mkdtemp(prefix="bench_faults-"))
    root.mkdir(parents=True, exist_ok=True)
    netns = None
    if os.geteuid() == 0 and not args.no_netns and shutil.which("ip"):
        netns = f"cduuf-bench-faults-{os.getpid()}"
        subprocess.run(["ip", "netns", "add", netns], check=True)
        subprocess.run(["ip", "netns", "exec", netns, "ip", "link", "set", "lo", "up"], check=True)
    git = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO)
    commit = git.stdout.strip() if git.returncode == 0 else f"unknown ({REPO} is not a git checkout)"
    dirty = git.returncode == 0 and subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                                   capture_output=True, text=True, cwd=REPO).stdout.strip()
    print(f"bench_faults: commit {commit}{' (+ uncommitted changes)' if dirty else ''}; {len(names)} conditions x "
          f"{args.runs} runs; {'network namespace ' + netns if netns else 'loopback ports'} from {args.port_base}; "
          f"run folders in {root}", file=sys.stderr)
    rows = []
    burners = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(max(0, args.burners))]
    try:
        for k in range(args.runs):
            for n in names:
                out = root / f"{n}-{k}"
                if out.exists():
                    shutil.rmtree(out)
                r = run_one(n, out, args.port_base, netns, args.seed + k, args.extra, args.timeout)
                r["burners"] = args.burners
                rows.append(r)
                print(f"  {n} run {k}: exit {r['exit']}, landed {r['landed']}, truth min {r['truth_min_m']}, "
                      f"belief min {r['gcs_min_m']}, infeasible {r['infeasible']}, fallback {r['fallback']}, "
                      f"{r['wall_s']:.0f} s{'; ' + r['reason'] if r['reason'] else ''}", file=sys.stderr, flush=True)
    finally:
        for b in burners:
            b.kill()
            b.wait()
        if netns:
            subprocess.run(["ip", "netns", "delete", netns], check=False)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    print(table(rows, args.markdown))
    print()
    for r in rows:
        if r["reason"]:
            print(f"{'- ' if args.markdown else ''}{r['condition']} (seed {args.seed + rows.index(r) // max(1, len(names))}, "
                  f"exit {r['exit']}): {r['reason']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
