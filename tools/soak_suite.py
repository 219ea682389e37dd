"""Run the test suite many times in a row, as a new user would (a fresh clone of HEAD and a
fresh venv made with the README's install command), optionally beside CPU burners, and print
per-test pass/fail counts and the suite's duration (median, p95, max).

    python tools/soak_suite.py --runs 10 --burners 1          # one core kept busy
    python tools/soak_suite.py --runs 10 --burners 2 --netns  # both cores; own loopback (root)

``--netns`` runs each suite inside a network namespace of its own (``ip netns``; root only), so
its loopback ports cannot clash with another run on this machine. ``--python`` reuses an
interpreter (a venv with ``.[test]`` installed) instead of making a fresh one. A burner is
``python -c "while 1: pass"``. Exit status: 0 when every run passed.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def fresh_clone(dest: Path) -> Path:
    """``git clone`` of this repository's HEAD into ``dest``/repo (uncommitted changes not included)."""
    repo = dest / "repo"
    subprocess.run(["git", "clone", "-q", str(REPO), str(repo)], check=True)
    return repo


def fresh_venv(dest: Path, repo: Path) -> Path:
    """A new venv in ``dest``/venv with the README's ``pip install '.[test]'``; returns its python."""
    venv = dest / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "-q", ".[test]"], cwd=repo, check=True)
    return py


def make_netns(name: str) -> None:
    """A network namespace ``name`` with its loopback up (root only)."""
    subprocess.run(["ip", "netns", "add", name], check=True)
    subprocess.run(["ip", "netns", "exec", name, "ip", "link", "set", "lo", "up"], check=True)


def run_suite(py: Path, repo: Path, junit: Path, netns: str | None) -> tuple[int, float]:
    """One ``python -m pytest -q`` in ``repo``; returns (exit code, wall s). Its temporary
    folders go under ``junit``'s folder (``--basetemp``): pytest's default, /tmp/pytest-of-<user>,
    keeps only the newest three sessions' folders, so another suite running beside this one (a
    second stream, another clone) would delete this one's ``tmp_path`` folders mid-run."""
    base = junit.with_suffix(".tmp")
    argv = [str(py), "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={junit}", f"--basetemp={base}"]
    if netns:
        argv = ["ip", "netns", "exec", netns, *argv]
    t0 = time.monotonic()
    proc = subprocess.Popen(argv, cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        out, _ = proc.communicate()
    except BaseException:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(10)
        raise
    wall = time.monotonic() - t0
    print(out.strip().splitlines()[-1] if out.strip() else "(no output)", flush=True)
    return proc.returncode, wall


def results(junit: Path) -> dict[str, tuple[str, str]]:
    """{test id: (passed | failed | error | skipped, failure message)} from a JUnit XML file."""
    got: dict[str, tuple[str, str]] = {}
    if not junit.exists():
        return got
    for case in ET.parse(junit).getroot().iter("testcase"):
        tid = f"{case.get('classname')}::{case.get('name')}"
        kinds = {child.tag: child for child in case}
        bad = kinds.get("failure", kinds.get("error"))
        msg = "" if bad is None else (bad.get("message") or "")[:300]
        got[tid] = ("failed" if "failure" in kinds else "error" if "error" in kinds
                    else "skipped" if "skipped" in kinds else "passed", msg)
    return got


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=10, help="suite runs in a row (default 10)")
    ap.add_argument("--burners", type=int, default=1, help="CPU burners beside the suite (default 1)")
    ap.add_argument("--netns", action="store_true", help="run in a network namespace of its own (root)")
    ap.add_argument("--python", type=Path, default=None, help="reuse this interpreter instead of a fresh venv")
    ap.add_argument("--keep", action="store_true", help="keep the clone and venv (printed)")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="cduuf-soak-"))
    ns = f"cduuf-soak-{os.getpid()}" if args.netns else None
    burners: list[subprocess.Popen] = []
    try:
        repo = fresh_clone(work)
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=repo, capture_output=True, text=True).stdout.strip()
        py = args.python or fresh_venv(work, repo)
        if ns:
            make_netns(ns)
        burners = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(args.burners)]
        per_test: dict[str, Counter[str]] = {}
        messages: dict[str, list[str]] = {}
        walls, codes = [], []
        for k in range(args.runs):
            junit = work / f"junit-{k}.xml"
            code, wall = run_suite(py, repo, junit, ns)
            codes.append(code)
            walls.append(wall)
            for tid, (res, msg) in results(junit).items():
                per_test.setdefault(tid, Counter())[res] += 1
                if msg:
                    print(f"  {res}: {tid}: {msg}", flush=True)
                    messages.setdefault(tid, []).append(msg)
            print(f"run {k + 1}/{args.runs}: exit {code}, {wall:.0f} s", flush=True)
    finally:
        for b in burners:
            b.kill()
            b.wait()
        if ns:
            subprocess.run(["ip", "netns", "delete", ns], check=False)
        if args.keep:
            print(f"kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)
    w = np.array(walls)
    print(f"\ncommit {commit}, {args.runs} runs, {args.burners} burner(s), {os.cpu_count()} CPUs"
          f"{', own network namespace' if ns else ''}")
    print(f"suite wall s: median {np.median(w):.0f}, p95 {np.percentile(w, 95):.0f}, max {w.max():.0f}")
    print(f"runs passed: {sum(c == 0 for c in codes)} of {len(codes)}")
    bad = {t: c for t, c in per_test.items() if c["failed"] or c["error"]}
    n_tests = len(per_test)
    print(f"tests: {n_tests}; every run of {n_tests - len(bad)} passed or skipped")
    for t, c in sorted(bad.items()):
        print(f"  {t}: passed {c['passed']}, failed {c['failed']}, error {c['error']}")
        for m in messages.get(t, []):
            print(f"    {m}")
    return 0 if all(c == 0 for c in codes) else 1


if __name__ == "__main__":
    sys.exit(main())
