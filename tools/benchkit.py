"""What the benchmarks in tools/ share: their statistics (median, p95, max) and the handling of
the processes they start (CPU time, teardown). Imported by bare name (``python tools/bench_x.py``
puts this folder first on the path)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
from pathlib import Path

from numpy.typing import ArrayLike

from cduuf_mav.stats import median_p95_max


def spread(values: ArrayLike, scale: float = 1.0) -> dict[str, float]:
    """``{"median", "p95", "max"}`` of ``values`` times ``scale`` (1e3: s to ms; the percentile
    is numpy's linear interpolation); NaN each when there are no values."""
    s = median_p95_max(values, scale)
    return {"median": math.nan, "p95": math.nan, "max": math.nan} if s is None else dict(s)


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (Linux /proc; NaN where unreadable)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return math.nan


def stop_group(proc: subprocess.Popen, term_wait_s: float = 10.0, kill_wait_s: float = 5.0) -> None:
    """Stop a child started with ``start_new_session=True`` and everything in its process group:
    SIGTERM, up to ``term_wait_s`` for it to exit, then SIGKILL and up to ``kill_wait_s``."""
    for sig, wait_s in ((signal.SIGTERM, term_wait_s), (signal.SIGKILL, kill_wait_s)):
        if proc.poll() is not None:
            return
        try:
            os.killpg(proc.pid, sig)
            proc.wait(timeout=wait_s)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            pass
