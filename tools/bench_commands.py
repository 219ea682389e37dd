"""End-to-end wall time of the commands users type (a benchmark, not a test).

Each case is a whole fresh process, timed from start to exit, repeated ``--runs`` times; it
prints min / median / max per case (wall s), the median CPU time (user + system of the command
and the processes it waited for: less sensitive to other jobs than wall time) and the share of
real time the command achieved.

    python tools/bench_commands.py [--runs 5] [--cases sim,sim-figures,replay,replay-figures,import]
                                   [--recording DIR] [--importtime] [--checkout DIR --checkout DIR2]

Cases:

- ``import-python``: ``python -c pass`` (the interpreter's own floor).
- ``import-cli``: ``python -c "import cduuf_mav.cli"`` (the dispatcher).
- ``import-sim``: what ``cduuf sim`` imports before its first tick (the controller, every MIQP
  backend's registry, the simulator, the run folder).
- ``sim`` / ``sim-figures``: ``cduuf sim --scenario paper-sinusoid`` (30 s mission, 1,501 ticks)
  with ``--no-figures`` / with its figures.
- ``replay`` / ``replay-figures``: ``cduuf replay`` of a 20 s 5 x 6 recording at the ground
  station's rate (25 Hz, 501 ticks) with ``--no-figures`` / with its figures. The recording is
  made once by the benchmark itself in-process (``cduuf sim --mission-time 20 --set dt_s=0.04
  --record DIR``), unless ``--recording DIR`` names one (for example a ``cduuf up`` run's
  ``recording/``).

``--checkout DIR`` (repeatable) runs every case on each checkout in turn (``PYTHONPATH=DIR``),
alternating run by run, so that a before / after comparison sees the same machine load; the
recording is made by the first. ``--importtime`` also prints the ten slowest imports of ``cduuf sim`` (``python -X importtime``,
cumulative). Commands run as ``sys.executable -m cduuf_mav.cli`` with this process's
environment (so ``PYTHONPATH`` picks the checkout). Asserts nothing: timings on a shared
machine are noisy; compare ratios measured in the same run.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CLI = [sys.executable, "-m", "cduuf_mav.cli"]
SIM_IMPORTS = ("import cduuf_mav.commands.sim, cduuf_mav.sim, cduuf_mav.run_folder, cduuf_mav.controller, "
               "cduuf_mav.miqp.registry, cduuf_mav.scenario, cduuf_mav.config")
ALL_CASES = ("import-python", "import-cli", "import-sim", "sim", "sim-figures", "replay", "replay-figures")
REPLAY_MISSION_S = 20.0
SIM_MISSION_S = 30.0


def _env(checkout: Path | None) -> dict[str, str] | None:
    """This process's environment, with ``PYTHONPATH=checkout`` when one is given."""
    if checkout is None:
        return None
    return {**os.environ, "PYTHONPATH": str(checkout.resolve())}


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(cmd: list[str], cwd: Path, checkout: Path | None = None) -> tuple[float, float]:
    """Wall seconds and CPU seconds (user + system, the command and the processes it waited
    for, such as the figure process) of one run of ``cmd`` (raises when it exits non-zero)."""
    cpu0 = _children_cpu_s()
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=600,
                       env=_env(checkout))
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {p.returncode}:\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")
    return wall, _children_cpu_s() - cpu0


def _make_recording(folder: Path, cwd: Path, checkout: Path | None = None) -> Path:
    """A 20 s, 25 Hz recording of paper-sinusoid (5 UAVs x 6 USVs) made in-process."""
    _run(CLI + ["sim", "--scenario", "paper-sinusoid", "--mission-time", str(REPLAY_MISSION_S), "--set", "dt_s=0.04",
                "--record", str(folder), "--out", str(folder.parent / "recording-sim"), "--no-figures", "--no-progress"],
         cwd, checkout)
    return folder


def _commands(recording: Path | None, work: Path) -> dict[str, tuple[list[str], float | None]]:
    """Case name -> (command, mission seconds it covers or None)."""
    sim = CLI + ["sim", "--scenario", "paper-sinusoid", "--no-progress", "--out", str(work / "sim")]
    out: dict[str, tuple[list[str], float | None]] = {
        "import-python": ([sys.executable, "-c", "pass"], None),
        "import-cli": ([sys.executable, "-c", "import cduuf_mav.cli"], None),
        "import-sim": ([sys.executable, "-c", SIM_IMPORTS], None),
        "sim": (sim + ["--no-figures"], SIM_MISSION_S),
        "sim-figures": (sim, SIM_MISSION_S),
    }
    if recording is not None:
        rp = CLI + ["replay", str(recording), "--out", str(work / "replay")]
        out["replay"] = (rp + ["--no-figures"], REPLAY_MISSION_S)
        out["replay-figures"] = (rp, REPLAY_MISSION_S)
    return out


def _importtime(work: Path, checkout: Path | None = None) -> list[tuple[float, str]]:
    """The ten slowest imports (cumulative s) of ``cduuf sim --mission-time 0.1``."""
    p = subprocess.run([sys.executable, "-X", "importtime", "-m", "cduuf_mav.cli", "sim", "--scenario", "paper-sinusoid",
                        "--mission-time", "0.1", "--no-figures", "--no-progress", "--out", str(work / "imp")],
                       cwd=work, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=600,
                       env=_env(checkout))
    rows = []
    for line in p.stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        _, cum, name = line.split("|", 2)
        if name.startswith("  ") or not cum.strip().isdigit():  # nested: counted in its parent
            continue
        rows.append((int(cum) * 1e-6, name.strip()))
    return sorted(rows, reverse=True)[:10]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5, help="runs per case (default 5)")
    ap.add_argument("--cases", default=",".join(ALL_CASES), help=f"comma-separated, from {','.join(ALL_CASES)}")
    ap.add_argument("--recording", type=Path, default=None, help="replay this recording folder instead of making one")
    ap.add_argument("--importtime", action="store_true", help="also print the slowest imports of cduuf sim")
    ap.add_argument("--checkout", type=Path, action="append", default=[], metavar="DIR",
                    help="run every case with PYTHONPATH=DIR (repeatable: alternated run by run)")
    args = ap.parse_args(argv)
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = set(cases) - set(ALL_CASES)
    if unknown:
        ap.error(f"unknown cases {sorted(unknown)}")
    with tempfile.TemporaryDirectory(prefix="bench-commands-") as tmp:
        work = Path(tmp)
        recording = args.recording
        checkouts: list[Path | None] = list(args.checkout) or [None]
        if recording is None and any(c.startswith("replay") for c in cases):
            t = time.perf_counter()
            recording = _make_recording(work / "recording", work, checkouts[0])
            print(f"made a {REPLAY_MISSION_S:g} s 25 Hz recording of paper-sinusoid in-process in "
                  f"{time.perf_counter() - t:.1f} s", flush=True)
        cmds = _commands(recording, work)
        for n, c in enumerate(checkouts):
            if c is not None:
                print(f"checkout {n + 1}: {c}")
        print(f"{'case':<16} {'co':>2} {'min s':>7} {'median s':>9} {'max s':>7} {'cpu s':>6}  {'x real time':>11}  "
              "command", flush=True)
        for case in cases:
            cmd, mission_s = cmds[case]
            walls: list[list[float]] = [[] for _ in checkouts]
            cpus: list[list[float]] = [[] for _ in checkouts]
            for _ in range(args.runs):
                for n, c in enumerate(checkouts):
                    wall, cpu = _run(cmd, work, c)
                    walls[n].append(wall)
                    cpus[n].append(cpu)
            shown = " ".join(Path(x).name if x == sys.executable else x for x in cmd).replace(str(work), "TMP")
            meds = [statistics.median(w) for w in walls]
            cpu_meds = [statistics.median(c) for c in cpus]
            for n, w in enumerate(walls):
                rt = f"{mission_s / meds[n]:.1f}x" if mission_s else "-"
                ratio = (f"  (checkout 1 / this: wall {meds[0] / meds[n]:.2f}x, cpu {cpu_meds[0] / cpu_meds[n]:.2f}x)"
                         if n else "")
                print(f"{case:<16} {n + 1:>2} {min(w):7.2f} {meds[n]:9.2f} {max(w):7.2f} {cpu_meds[n]:6.2f}  {rt:>11}  "
                      f"{shown[:90] if not n else ''}{ratio}", flush=True)
        if args.importtime:
            for n, c in enumerate(checkouts):
                print(f"slowest top-level imports of cduuf sim (cumulative s), checkout {n + 1}:")
                for s, name in _importtime(work, c):
                    print(f"  {s:7.3f}  {name}")
    load = os.getloadavg()[0]
    print(f"(machine: {os.cpu_count()} CPUs, load average {load:.1f} at the end; {args.runs} runs per case)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
