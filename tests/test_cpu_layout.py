"""cduuf_mav.cpu_layout: the loop thread pinned to a CPU of its own and restored, the
emulators' CPU set without it, children restricted between fork and exec."""

import os
import subprocess
import sys
import threading

import pytest

from cduuf_mav.cpu_layout import (
    available_cpus,
    cpus_except,
    default_loop_cpu,
    pin_current_thread,
    unpin_current_thread,
)

needs_two = pytest.mark.skipif(len(available_cpus()) < 2 or not hasattr(os, "sched_setaffinity"),
                               reason="needs CPU affinity and >= 2 CPUs")


def test_layout_sets():
    cpus = available_cpus()
    loop = default_loop_cpu()
    if len(cpus) < 2:
        assert loop is None and cpus_except(loop) is None
        return
    assert loop == max(cpus)
    assert cpus_except(loop) == cpus - {loop}
    assert cpus_except(None) is None
    assert pin_current_thread(None) is None  # not asked for: nothing to restore


@needs_two
def test_pin_is_per_thread_and_restored():
    loop = default_loop_cpu()
    seen: dict[str, set[int]] = {}

    def body() -> None:
        old = pin_current_thread(loop)
        seen["pinned"] = set(os.sched_getaffinity(threading.get_native_id()))
        seen["process"] = set(os.sched_getaffinity(os.getpid()))  # the main thread is not pinned
        unpin_current_thread(old)
        seen["after"] = set(os.sched_getaffinity(threading.get_native_id()))

    t = threading.Thread(target=body)
    t.start()
    t.join(5.0)
    assert seen["pinned"] == {loop}
    assert seen["process"] == available_cpus()
    assert seen["after"] == available_cpus()


def test_a_refused_pin_is_reported_not_raised():
    assert pin_current_thread(10_000) is None  # no such CPU: logged, nothing pinned
    assert set(os.sched_getaffinity(0)) == available_cpus()


@needs_two
def test_child_restricted_before_exec():
    rest = cpus_except(default_loop_cpu())
    from cduuf_mav.cpu_layout import restrict_self

    out = subprocess.run([sys.executable, "-c", "import os; print(sorted(os.sched_getaffinity(0)))"],
                         capture_output=True, text=True, timeout=30, preexec_fn=lambda: restrict_self(rest), check=True)
    assert out.stdout.strip() == str(sorted(rest))
