"""A run's figures drawn in a separate Python process, while the command finishes its other work.

A command that writes figures starts a :class:`FigureProcess` before its run: the child imports
matplotlib and draws a throwaway figure (fonts, the mathtext parser) while the simulation or
replay runs. When the run is over the command :meth:`~FigureProcess.submit`\\ s the trajectory
(pickled over the child's stdin), writes its CSV files and summary meanwhile, then
:meth:`~FigureProcess.wait`\\ s with a progress line on stderr. The child writes the PNGs
(:func:`cduuf_mav.plots.figure_plan`, plus any extra figure named as ``"module:function"``) and
reports each one on its stdout: ``plan N``, ``fig NAME PATH``, ``skip NAME REASON``, ``error
NAME MESSAGE``, ``warn MESSAGE``, ``done``. If the child cannot start or dies, the figures are
drawn in this process instead (with a note on stderr).

The child runs in its own session (a terminal's Ctrl-C reaches only the command, which then
stops the child) and exits at the end of its one job, or when its stdin closes.
"""

from __future__ import annotations

import importlib
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import IO, Any

from cduuf_mav.results import Trajectory

WAIT_LIMIT_S = 300.0
"""Longest wait for the child's figures before it is stopped (s)."""


@dataclass
class FigureOutcome:
    """What :meth:`FigureProcess.wait` (or an in-process draw) produced."""

    paths: dict[str, Path] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    where: str = "figure process"
    stopped: str = ""

    def notes(self) -> list[str]:
        """One line per figure not written (skipped: why; failed: the error) and per warning."""
        out = [f"{name}.png not drawn: {why}" for name, why in self.skipped.items()]
        out += [f"{name}.png failed: {msg}" for name, msg in self.errors.items()]
        out += [f"figure warning: {w}" for w in self.warnings]
        if self.stopped:
            out.append(f"figures stopped ({self.stopped}): {len(self.paths)} drawn")
        return out


@dataclass(frozen=True)
class ExtraFigure:
    """One more figure for the job: ``function`` (``"module:function"``, importable in the child)
    is called as ``function(path, **kwargs)`` with ``path`` = FOLDER/NAME.png and returns the path
    it wrote (None: it wrote nothing, and the figure is reported skipped)."""

    name: str
    function: str
    kwargs: dict[str, Any]


def _job(folder: Path, traj: Trajectory, d_min_m: float, title: str, summary: dict[str, Any] | None,
         extras: list[ExtraFigure]) -> dict[str, Any]:
    return {"folder": str(folder), "traj": traj, "d_min_m": d_min_m, "title": title, "summary": summary,
            "extras": extras}


def _extra_call(func: Callable[..., Path | None], path: Path, kwargs: dict[str, Any]) -> Callable[[], Path | None]:
    return lambda: func(path, **kwargs)


def draw_job(job: dict[str, Any], report: Callable[[str], None]) -> None:
    """Draw one job's figures, reporting each as a protocol line (see the module docstring)."""
    from cduuf_mav.plots import figure_plan

    folder = Path(job["folder"])
    folder.mkdir(parents=True, exist_ok=True)
    jobs, skipped = figure_plan(folder, job["traj"], job["d_min_m"], job["title"], job["summary"])
    extras: list[ExtraFigure] = job["extras"]
    report(f"plan {len(jobs) + len(extras)}")
    for name, why in skipped.items():
        report(f"skip {name} {why}")
    todo: list[tuple[str, Callable[[], Path | None]]] = list(jobs)
    for ex in extras:
        mod, fn = ex.function.split(":")
        todo.append((ex.name, _extra_call(getattr(importlib.import_module(mod), fn), folder / f"{ex.name}.png",
                                          ex.kwargs)))
    for name, draw in todo:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                path = draw()
            except Exception as exc:  # noqa: BLE001 - one figure failing must not lose the others
                report(f"error {name} {type(exc).__name__}: {exc}".replace("\n", " "))
                continue
        for w in caught:
            report(f"warn {name}: {w.category.__name__}: {w.message}".replace("\n", " "))
        if path is None:
            report(f"skip {name} nothing to draw")
        else:
            report(f"fig {name} {path}")
    report("done")


def _warm_up() -> None:
    """Draw a throwaway log-scale figure with a legend and text, so that fonts, the mathtext
    parser and the PNG writer are loaded before the real job arrives."""
    import io

    import matplotlib.pyplot as plt

    import cduuf_mav.plots  # noqa: F401

    fig, ax = plt.subplots(figsize=(2, 1.5))
    ax.semilogy([0, 1], [1, 10], label="x")
    ax.legend(loc="upper right")
    ax.set_title("warm-up")
    fig.savefig(io.BytesIO(), dpi=30)
    plt.close(fig)


def _child_main() -> int:
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    out = sys.stdout

    def report(line: str) -> None:
        out.write(line + "\n")
        out.flush()

    _warm_up()
    report("ready")
    try:
        job = pickle.load(sys.stdin.buffer)
    except EOFError:
        return 0
    draw_job(job, report)
    return 0


def _draw_here(job: dict[str, Any], outcome: FigureOutcome, progress: Callable[[int, int, str], None]) -> None:
    total = [0]
    done = [0]

    def report(line: str) -> None:
        _parse(line, outcome, total, done, progress)

    draw_job(job, report)
    outcome.where = "this process"


def _parse(line: str, outcome: FigureOutcome, total: list[int], done: list[int],
           progress: Callable[[int, int, str], None]) -> bool:
    """Apply one protocol line; True at ``done``."""
    kind, _, rest = line.rstrip("\n").partition(" ")
    if kind == "plan":
        total[0] = int(rest)
        progress(0, total[0], "")
    elif kind == "fig":
        name, _, path = rest.partition(" ")
        outcome.paths[name] = Path(path)
        done[0] += 1
        progress(done[0], total[0], Path(path).name)
    elif kind == "skip":
        name, _, why = rest.partition(" ")
        outcome.skipped[name] = why
    elif kind == "error":
        name, _, msg = rest.partition(" ")
        outcome.errors[name] = msg
        done[0] += 1
        progress(done[0], total[0], name)
    elif kind == "warn":
        outcome.warnings.append(rest)
    return kind == "done"


class Progress:
    """The progress line on ``stream``: redrawn in place on a terminal; elsewhere one line when
    drawing starts and one when it ends."""

    def __init__(self, label: str, stream: IO[str] | None = None) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._started = False

    def __call__(self, done: int, total: int, name: str) -> None:
        if self.tty:
            self.stream.write(f"\r{self.label}: drawing figures {done}/{total} {name:<28}")
            self.stream.flush()
        elif not self._started:
            self.stream.write(f"{self.label}: drawing {total} figures ...\n")
            self.stream.flush()
        self._started = True

    def finish(self, outcome: FigureOutcome) -> None:
        end = "\r" + " " * 72 + "\r" if self.tty else ""
        self.stream.write(f"{end}{self.label}: {len(outcome.paths)} figures drawn in {outcome.wall_s:.1f} s "
                          f"({outcome.where})\n")
        self.stream.flush()


class FigureProcess:
    """The child process that draws one run's figures (see the module docstring)."""

    def __init__(self) -> None:
        pkg_root = str(Path(__file__).resolve().parent.parent)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([pkg_root, *filter(None, [os.environ.get("PYTHONPATH")])]),
               "MPLBACKEND": "Agg"}
        self._job: dict[str, Any] | None = None
        self._lines: list[str] = []
        self._cond = threading.Condition()
        self._eof = False
        self.start_error: str | None = None
        self.proc: subprocess.Popen[str] | None = None
        try:
            self.proc = subprocess.Popen([sys.executable, "-m", "cduuf_mav.figure_process"], stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, text=True, env=env, start_new_session=True)
        except OSError as exc:
            self.start_error = str(exc)
            return
        self._reader = threading.Thread(target=self._read, name="cduuf-figure-reader", daemon=True)
        self._reader.start()

    def _has_news(self, seen: int) -> bool:
        return len(self._lines) > seen or self._eof

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cond:
                self._lines.append(line)
                self._cond.notify_all()
        with self._cond:
            self._eof = True
            self._cond.notify_all()

    @property
    def submitted(self) -> bool:
        """A job was handed over (so :meth:`wait` has something to wait for)."""
        return self._job is not None

    def submit(self, folder: str | Path, traj: Trajectory, d_min_m: float = 1.0, title: str = "",
               summary: dict[str, Any] | None = None, extras: list[ExtraFigure] | None = None) -> None:
        """Hand the child its job (returns at once; the child draws while the caller works)."""
        self._job = _job(Path(folder).absolute(), traj, d_min_m, title, summary, list(extras or []))
        if self.proc is None or self.proc.stdin is None:
            return
        try:
            pickle.dump(self._job, self.proc.stdin.buffer, protocol=pickle.HIGHEST_PROTOCOL)  # type: ignore[attr-defined]
            self.proc.stdin.close()
        except (OSError, ValueError) as exc:  # the child is gone: wait() draws here
            self.start_error = f"could not hand over the job: {exc}"

    def wait(self, label: str = "cduuf", stop: Callable[[], bool] | None = None,
             stream: IO[str] | None = None) -> FigureOutcome:
        """Wait for the submitted job's figures with a progress line; draws them in this process
        if the child failed. ``stop()`` true: the child is stopped and what was drawn returned."""
        if self._job is None:
            raise RuntimeError("FigureProcess.wait before submit")
        t0 = time.perf_counter()
        outcome = FigureOutcome()
        progress = Progress(label, stream)
        total, done = [0], [0]
        finished = False
        seen = 0
        deadline = time.monotonic() + WAIT_LIMIT_S
        while self.proc is not None and self.start_error is None:
            with self._cond:
                self._cond.wait_for(partial(self._has_news, seen), timeout=0.1)
                new = self._lines[seen:]
                seen = len(self._lines)
                eof = self._eof
            for line in new:
                if line.strip() != "ready":
                    finished = _parse(line, outcome, total, done, progress) or finished
            if finished or (eof and not new):
                break
            if (stop is not None and stop()) or time.monotonic() > deadline:
                self.close()
                outcome.stopped = "asked to stop" if stop is not None and stop() else f"longer than {WAIT_LIMIT_S:g} s"
                outcome.wall_s = time.perf_counter() - t0
                return outcome
        if not finished:
            why = self.start_error or f"exited with status {self.proc.poll() if self.proc else '?'}"
            print(f"{label}: the figure process failed ({why}); drawing the figures here", file=sys.stderr)
            self.close()
            outcome = FigureOutcome()
            _draw_here(self._job, outcome, progress)
        outcome.wall_s = time.perf_counter() - t0
        progress.finish(outcome)
        if finished and self.proc is not None:
            try:  # its job done, the child exits by itself
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                pass
        self.close()
        return outcome

    def close(self) -> None:
        """Stop the child if it still runs (bounded waits)."""
        p = self.proc
        if p is None:
            return
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5.0)
        if getattr(self, "_reader", None) is not None:
            self._reader.join(timeout=2.0)
        for f in (p.stdin, p.stdout):
            try:
                if f is not None:
                    f.close()
            except (OSError, ValueError):
                pass


def draw_in_process(folder: str | Path, traj: Trajectory, d_min_m: float = 1.0, title: str = "",
                    summary: dict[str, Any] | None = None, extras: list[ExtraFigure] | None = None) -> FigureOutcome:
    """The same job drawn in this process (no progress line)."""
    t0 = time.perf_counter()
    outcome = FigureOutcome()
    _draw_here(_job(Path(folder), traj, d_min_m, title, summary, list(extras or [])), outcome, lambda *_: None)
    outcome.wall_s = time.perf_counter() - t0
    return outcome


if __name__ == "__main__":  # pragma: no cover - the child
    sys.exit(_child_main())
