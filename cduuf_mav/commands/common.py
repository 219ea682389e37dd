"""Helpers shared by the subcommands: ``--set key=value`` overrides and signal handling."""

from __future__ import annotations

import contextlib
import signal
import threading
import tomllib
from collections.abc import Iterator
from typing import Any


def parse_set(items: list[str]) -> dict[str, Any]:
    """``["key=value", ...]`` -> configuration overrides; values are TOML (``kappa=1e7``,
    ``cbf_enabled=false``), a bare word is a string (``profile=literal``). Raises ValueError
    naming the item when it has no ``=`` or no key."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--set {item!r}: expected key=value")
        try:
            out[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = value
    return out


@contextlib.contextmanager
def stop_on_signals(name: str = "cduuf-signals") -> Iterator[threading.Event]:
    """Turn SIGINT / SIGTERM into a stop flag for a loop to check between ticks.

    The signals are blocked in this thread (and so in every thread started meanwhile, the
    solver's included) and taken by a ``sigwait`` thread named ``name``: Gurobi installs its own
    SIGINT handler while it optimizes and would otherwise swallow Ctrl-C (the solve stops early,
    that tick falls back, and the run goes on). Off the main thread it only yields a flag."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    wake = signal.SIGUSR1
    sigs = {signal.SIGINT, signal.SIGTERM, wake}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)

    def waiter() -> None:
        if signal.sigwait(sigs) != wake:
            stop.set()

    th = threading.Thread(target=waiter, name=name, daemon=True)
    th.start()
    try:
        yield stop
    finally:
        if th.is_alive() and th.ident is not None:
            signal.pthread_kill(th.ident, wake)
            th.join(1.0)
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
