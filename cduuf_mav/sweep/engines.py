"""Where a sweep's runs execute: in this process (``jobs = 1``), on local worker processes
(``multiprocessing`` pool, the default), or on an existing Dask distributed scheduler
(``--cluster tcp://HOST:8786``; the optional ``cluster`` extra).

Every engine calls ``on_result(row)`` in the calling thread, once per run, as runs finish (in
any order), and stops early when ``stop.is_set()``: the local pool is terminated (SIGTERM to
every worker: a run in flight is dropped, nothing of it is written), Dask futures not yet done are
cancelled. A run that raises gives a row ``{"key", "group", "seed", "error"}`` instead (it is
reported, and not kept as finished, so the next sweep retries it).

Worker processes are started by ``spawn`` (a fresh interpreter: no threads or locks of the
command inherited) with the default signal mask and SIGINT ignored: Ctrl-C in the terminal goes
to the whole process group, and only the command decides what stops (it terminates them).
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from cduuf_mav.sweep.grid import RunSpec

OnResult = Callable[[dict[str, Any]], None]
POLL_S = 0.25
"""How often (s, wall time) an engine waiting on its runs checks the stop request."""


class Stop(Protocol):
    def is_set(self) -> bool: ...


class ClusterError(RuntimeError):
    """The Dask scheduler cannot be used (extra not installed, address unreachable)."""


class _Stopped(Exception):
    pass


def run_safe(spec: RunSpec, stop: Stop | None = None) -> dict[str, Any]:
    """:func:`cduuf_mav.sweep.run.run_one`, with an exception turned into an error row."""
    from cduuf_mav.sweep.run import RunStopped, run_one

    try:
        return run_one(spec, should_stop=None if stop is None else stop.is_set)
    except RunStopped:
        raise
    except Exception:  # noqa: BLE001 - one failed run must not end the sweep; its traceback is the row
        return {"key": spec.key, "group": spec.group, "seed": spec.seed, "error": traceback.format_exc()}


def _worker_init() -> None:  # pragma: no cover - runs in the worker processes
    signal.pthread_sigmask(signal.SIG_SETMASK, set())
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _worker_run(spec: RunSpec) -> dict[str, Any]:  # pragma: no cover - runs in the worker processes
    return run_safe(spec)


def run_serial(specs: Sequence[RunSpec], stop: Stop, on_result: OnResult) -> bool:
    """Every run in this process, in order; a stop request ends the run in flight at its next
    tick. Returns True when every run finished."""
    from cduuf_mav.sweep.run import RunStopped

    for spec in specs:
        if stop.is_set():
            return False
        try:
            row = run_safe(spec, stop)
        except RunStopped:
            return False
        on_result(row)
    return True


def run_local(specs: Sequence[RunSpec], jobs: int, stop: Stop, on_result: OnResult) -> bool:
    """The runs on ``jobs`` worker processes (``jobs = 1``: :func:`run_serial`). Returns True when
    every run finished, False when stopped (the workers are terminated and joined first)."""
    if jobs <= 1 or len(specs) <= 1:
        return run_serial(specs, stop, on_result)
    ctx = mp.get_context("spawn")
    # multiprocessing's resource tracker, started with the first worker, unblocks SIGINT and
    # SIGTERM in the calling thread (resource_tracker.ensure_running): the command's stop signals
    # would then kill it outright, and the pool's threads started next would inherit that mask.
    # Start it first and put the mask back before the pool and its threads exist.
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, [])
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    signal.pthread_sigmask(signal.SIG_SETMASK, mask)
    try:
        pool = ctx.Pool(min(jobs, len(specs)), initializer=_worker_init)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
    finished = False
    try:
        it = pool.imap_unordered(_worker_run, specs)
        done = 0
        while done < len(specs):
            if stop.is_set():
                return False
            try:
                row = it.next(timeout=POLL_S)
            except mp.TimeoutError:
                continue
            done += 1
            on_result(row)
        finished = True
        return True
    finally:
        if finished:
            pool.close()
        else:
            pool.terminate()
        pool.join()


def run_dask(specs: Sequence[RunSpec], address: str, stop: Stop, on_result: OnResult,
             connect_timeout_s: float = 10.0) -> bool:
    """The runs as tasks on the Dask distributed scheduler at ``address`` (``tcp://host:8786``);
    every worker needs this package installed (same version). Returns True when every run
    finished, False when stopped (tasks not done are cancelled). Raises ClusterError when the
    extra is missing or the scheduler does not answer within ``connect_timeout_s`` (s)."""
    try:
        from distributed import Client, as_completed
    except ImportError as exc:
        raise ClusterError("--cluster needs Dask distributed: pip install 'cduuf-mav[cluster]'") from exc
    try:
        client = Client(address, timeout=f"{connect_timeout_s}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterError(f"cannot reach the Dask scheduler {address}: {exc}") from exc
    futs: list[Any] = []
    complete = False
    try:
        futs = client.map(run_safe, list(specs), key=[f"cduuf-run-{s.key}" for s in specs], pure=False)
        by_key = {f"cduuf-run-{s.key}": s for s in specs}
        ready = as_completed(futs, loop=client.loop)
        while not ready.is_empty():
            if stop.is_set():
                return False
            if not ready.has_ready():
                time.sleep(POLL_S)
                continue
            for fut in ready.next_batch(block=False):
                try:
                    row = fut.result()
                except Exception as exc:  # noqa: BLE001 - a lost worker or cancelled task: report, retry next sweep
                    spec = by_key.get(str(fut.key))
                    row = {"key": spec.key if spec else str(fut.key), "group": spec.group if spec else "?",
                           "seed": spec.seed if spec else -1, "error": f"{type(exc).__name__}: {exc}"}
                on_result(row)
        complete = True
        return True
    finally:
        if not complete and futs:
            client.cancel(futs)
        client.close()
