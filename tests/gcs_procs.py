"""Process helpers for the ground-station tests: start ``cduuf`` commands in their own process
groups, stop them for sure, and find orphans. Ports: the ground-station helper's range
22000-22999 only."""

from __future__ import annotations

import csv
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

PY = [sys.executable, "-m", "cduuf_mav.cli"]

SESSION_ENV = "CDUUF_TEST_SESSION"
"""Set once per test process (inherited by every child it starts): orphan checks count only
processes that carry this process's value, so a suite running beside another (a soak, a second
clone) never counts the other's processes as its own orphans."""
os.environ.setdefault(SESSION_ENV, f"{os.getpid()}-{time.time_ns()}")
_MARK = f"{SESSION_ENV}={os.environ[SESSION_ENV]}".encode()


class Proc:
    """A ``cduuf`` child in its own process group, output to ``log``."""

    def __init__(self, args: list[str], log: Path, stdout_pipe: bool = False, cpus: set[int] | None = None) -> None:
        """``cpus``: the CPUs the child may run on (None: all), as ``cduuf up`` lays out the stack."""
        from cduuf_mav.cpu_layout import restrict_self

        self.args = args
        self.log_path = log
        self._log = open(log, "wb")  # noqa: SIM115
        self.p = subprocess.Popen(PY + args, stdin=subprocess.DEVNULL,
                                  stdout=subprocess.PIPE if stdout_pipe else self._log, stderr=self._log,
                                  start_new_session=True, preexec_fn=(lambda: restrict_self(cpus)) if cpus else None)

    @property
    def pid(self) -> int:
        return self.p.pid

    def kill(self, sig: int = signal.SIGKILL) -> None:
        try:
            os.killpg(self.p.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def stop(self, grace_s: float = 5.0) -> None:
        if self.p.poll() is None:
            self.kill(signal.SIGTERM)
            try:
                self.p.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                pass
        self.kill(signal.SIGKILL)
        try:
            self.p.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            pass
        self._log.close()

    def text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""


def processes_mentioning(token: str) -> list[int]:
    """PIDs of live processes (other than this one) started from this test process (their
    environment carries :data:`SESSION_ENV`) whose command line contains ``token``."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            if token not in cmd:
                continue
            state = (d / "stat").read_text().split()[2]
            ours = _MARK in (d / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if ours and state != "Z":
            out.append(int(d.name))
    return out


def describe(pids: list[int]) -> str:
    """``pid: command line`` of each live pid (for assertion messages)."""
    out = []
    for pid in pids:
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            stat = Path(f"/proc/{pid}/stat").read_text().split()
            out.append(f"{pid} (state {stat[2]}, ppid {stat[3]}, pgid {stat[4]}): {cmd[:160]}")
        except OSError:
            out.append(f"{pid}: gone")
    return "; ".join(out)


def wait_gone(token: str, timeout_s: float = 5.0) -> list[int]:
    """Wait until no process mentions ``token``; returns those left after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    left = processes_mentioning(token)
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = processes_mentioning(token)
    return left


def run_up(out: Path, port: int, fleet: str, *extra: str, timeout_s: float = 120.0) -> tuple[subprocess.CompletedProcess, float, list[int]]:
    """Run ``cduuf up`` on ports ``port`` (ground station), ``port + 20`` (emulators) and
    ``port + 40`` (Zenoh) with fleet ``fleet``; returns the result, the wall time (s) and the
    PIDs of processes still mentioning ``fleet`` 10 s after it exited (orphans)."""
    argv = PY + ["up", "--out", str(out), "--api-port-base", str(port), "--api-local-base", str(port + 20),
                 "--zenoh-port", str(port + 40), "--fleet", fleet, *extra]
    t0 = time.monotonic()
    try:
        res = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, start_new_session=True)
    finally:
        left = wait_gone(fleet, 10.0)
    return res, time.monotonic() - t0, left


def read_assignments(out: Path) -> tuple[np.ndarray, np.ndarray]:
    """(t (T,), assigned USV id (T, n_a), 0 = none) from a run folder's trajectory.csv."""
    with open(out / "trajectory.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    n_a = sum(1 for k in rows[0] if k.startswith("uav") and k.endswith("_usv"))
    t = np.array([float(r["t"]) for r in rows])
    a = np.array([[int(float(r[f"uav{i}_usv"] or 0)) for i in range(1, n_a + 1)] for r in rows])  # empty: none
    return t, a


def start_up(argv: list[str], timeout_s: float = 60.0) -> tuple[subprocess.Popen, str]:
    """Start ``cduuf up`` (``argv`` in full, its own session) and read its stderr until it says
    the USV emulators started (bounded by ``timeout_s``); returns the process and what it said
    (which names the USV emulators' pid). The caller communicates with it and reaps it."""
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    return p, read_until(p, lambda text: "USV emulators started" in text, timeout_s)


def read_until(p: subprocess.Popen, done: Callable[[str], bool], timeout_s: float = 60.0) -> str:
    """Read ``p``'s stderr line by line until ``done(everything read)`` (or EOF, or ``timeout_s``
    after the start: checked between lines); returns what was read."""
    deadline = time.monotonic() + timeout_s
    seen = ""
    assert p.stderr is not None
    while time.monotonic() < deadline and not done(seen):
        line = p.stderr.readline()
        if not line:
            break
        seen += line
    return seen


def mission_time_s(progress: str) -> float:
    """The newest mission time in ``cduuf up``'s progress lines (``t   2.04 s | ...``), -1 if none."""
    times = re.findall(r"^t +(\d+\.\d+) s \|", progress, flags=re.M)
    return float(times[-1]) if times else -1.0


def reap(p: subprocess.Popen) -> None:
    """Kill ``p`` if it still runs and wait for it (at most 5 s): a test's cleanup."""
    if p.poll() is None:
        p.kill()
        p.wait(5)
