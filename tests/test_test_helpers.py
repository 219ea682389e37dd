"""The suite's own helpers that other tests trust: the orphan check of tests/gcs_procs.py."""

from __future__ import annotations

import os
import subprocess
import sys

from gcs_procs import SESSION_ENV, processes_mentioning, wait_gone


def test_orphan_check_counts_this_sessions_processes_and_not_another_suites():
    token = f"orphan-probe-{os.getpid()}"
    code = "import sys, time; time.sleep(30)"
    ours = subprocess.Popen([sys.executable, "-c", code, token])
    other_env = {k: v for k, v in os.environ.items() if k != SESSION_ENV} | {SESSION_ENV: "another-suite"}
    theirs = subprocess.Popen([sys.executable, "-c", code, token], env=other_env)
    try:
        found = wait_gone("never-started-token", 0.1)
        assert found == []
        assert processes_mentioning(token) == [ours.pid]  # the other suite's twin is not ours
        ours.kill()
        ours.wait(timeout=10)
        assert wait_gone(token, 5.0) == []
    finally:
        for p in (ours, theirs):
            p.kill()
            p.wait(timeout=10)


def test_no_test_module_imports_another():
    """Shared helpers live in tests/builders.py, tests/sitl_client.py, tests/gcs_procs.py (and
    tests/foxglove_client.py), never in another test module."""
    import re
    from pathlib import Path

    pat = re.compile(r"^\s*(from\s+(tests\.)?test_\w+\s+import|import\s+(tests\.)?test_\w+)", re.M)
    offenders = [f.name for f in sorted(Path(__file__).parent.glob("test_*.py")) if pat.search(f.read_text())]
    assert offenders == []
