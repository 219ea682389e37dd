"""Where the loopback stack's processes run: the ground station's control-loop thread on a CPU
of its own, the emulators on the others (Linux; best effort everywhere else).

Why: a telemetry-triggered tick starts the moment the emulator's burst arrives, and the kernel
wakes the loop thread on the sender's CPU (wake-affine), where the emulator is still sending;
each setpoint ``sendto`` in turn wakes the emulator on the loop's CPU. Measured on the 2-core
VM (``python tools/bench_gcs.py [--no-pin]``): the loop thread descheduled 0.25 ms per tick
(median) and the five sends 0.39 ms, against 0.002 ms and 0.16 ms with this layout.
"""

from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger(__name__)


def available_cpus() -> set[int]:
    """The CPUs this process may run on (all of them where affinity is not supported)."""
    try:
        return set(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return set(range(os.cpu_count() or 1))


def default_loop_cpu() -> int | None:
    """The CPU for the control loop: the highest available one, or None on a single CPU."""
    cpus = available_cpus()
    return max(cpus) if len(cpus) >= 2 else None


def cpus_except(cpu: int | None) -> set[int] | None:
    """The available CPUs other than ``cpu`` (for the emulators); None when ``cpu`` is None or
    nothing would be left."""
    if cpu is None:
        return None
    rest = available_cpus() - {cpu}
    return rest or None


def pin_current_thread(cpu: int | None) -> set[int] | None:
    """Pin the calling thread to ``cpu``; returns its previous CPU set to restore, None if not
    asked for or not possible (logged)."""
    if cpu is None or not hasattr(os, "sched_setaffinity"):
        return None
    tid = threading.get_native_id()
    try:
        old = set(os.sched_getaffinity(tid))
        os.sched_setaffinity(tid, {int(cpu)})
        return old
    except (OSError, ValueError) as exc:
        log.info("cannot pin the control loop to CPU %s: %s", cpu, exc)
        return None


def unpin_current_thread(old: set[int] | None) -> None:
    """Undo :func:`pin_current_thread`."""
    if old is not None:
        try:
            os.sched_setaffinity(threading.get_native_id(), old)
        except OSError:
            pass


def restrict_self(cpus: set[int] | None) -> None:
    """Restrict the calling process (e.g. a child between fork and exec) to ``cpus``; best effort."""
    if cpus and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, cpus)
        except OSError:
            pass
