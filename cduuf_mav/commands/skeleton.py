"""One skeleton for every command: exit codes, logging, signals, a closed stdout, deprecated
option spellings and help text without reStructuredText markup.

Every ``cduuf`` command's ``main(argv)`` is ``run_main(prog, parser, body, argv)``:

- exit status: :data:`EXIT_OK` 0 (done; the mission succeeded), :data:`EXIT_FAILED` 1 (the
  mission failed, or the command could not do its job), :data:`EXIT_USAGE` 2 (bad options,
  configuration or input file: argparse's own code too), :data:`EXIT_INTERRUPTED` 130 (stopped
  by SIGINT or SIGTERM);
- logging: ``--log-level`` on every command (the command's default level), one format, stderr;
- signals: SIGINT and SIGTERM are blocked in every thread (the solvers' native threads
  included: they inherit the mask) and taken by one ``sigwait`` thread, so Gurobi's own SIGINT
  handler, installed while it optimizes, never swallows a Ctrl-C. The first signal sets the
  :class:`StopRequest` the body polls (and runs its callbacks); a second one raises
  KeyboardInterrupt in the main thread (a stuck body still ends, its ``finally`` blocks run).
  Child processes must not inherit the mask: start them with :func:`child_preexec`;
- a closed stdout (``cduuf up | head``, or ``| tee`` killed by the Ctrl-C meant for the
  command): writes to it are dropped, so the command still finishes, writes its run folder and
  exits with its own status (SIGPIPE is left ignored, as Python sets it).
"""

from __future__ import annotations

import argparse
import io
import logging
import os
import re
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Sequence
from typing import Any, TextIO

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_WAKE = signal.SIGUSR1
LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"


class UsageError(ValueError):
    """Bad options or input found by a command's body: ``PROG: message`` on stderr, exit 2."""


class StopRequest:
    """The stop request of a running command: set by the first SIGINT or SIGTERM.

    ``signals`` lists every stop signal received, in order. Callbacks given to :meth:`on_stop`
    run once, in the signal thread, when the first one arrives (keep them short: set a flag)."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self._lock = threading.Lock()
        self._callbacks: list[Callable[[], None]] = []
        self.signals: list[int] = []
        self.interrupt_on_repeat = True
        """A second signal raises KeyboardInterrupt in the main thread (False: the body counts
        ``signals`` itself)."""

    def is_set(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait up to ``timeout_s`` (s, wall time) for a stop request; True once requested."""
        return self._event.wait(timeout_s)

    @property
    def event(self) -> threading.Event:
        return self._event

    def on_stop(self, callback: Callable[[], None]) -> None:
        """Run ``callback`` at the first stop signal (at once if it already came)."""
        with self._lock:
            if not self._event.is_set():
                self._callbacks.append(callback)
                return
        callback()

    def request(self, signum: int) -> None:
        """Record one stop signal (what the signal thread calls)."""
        with self._lock:
            self.signals.append(signum)
            first = not self._event.is_set()
            self._event.set()
            callbacks, self._callbacks = (self._callbacks, []) if first else ([], self._callbacks)
        for cb in callbacks:
            try:
                cb()
            except Exception:  # a callback must not kill the signal thread
                logging.getLogger("cduuf").exception("stop callback failed")
        if not first and self.interrupt_on_repeat:
            import _thread

            _thread.interrupt_main()


def child_preexec() -> None:  # pragma: no cover - runs in the child between fork and exec
    """``preexec_fn`` for a child process of a command: the default signal mask and SIGINT /
    SIGTERM handling (the command's blocked mask is otherwise inherited across exec)."""
    signal.pthread_sigmask(signal.SIG_SETMASK, set())
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_DFL)


def block_stop_signals() -> None:
    """Block the stop signals in the calling thread (the dispatcher calls it before importing a
    command, so the native threads that numpy or a solver starts at import inherit the mask)."""
    signal.pthread_sigmask(signal.SIG_BLOCK, {*STOP_SIGNALS, _WAKE})


class _SignalThread:
    """Blocks the stop signals in this (the main) thread and takes them in a ``sigwait`` thread."""

    def __init__(self, stop: StopRequest, name: str) -> None:
        self.stop = stop
        self.sigs = {*STOP_SIGNALS, _WAKE}
        self.old = signal.pthread_sigmask(signal.SIG_BLOCK, self.sigs)
        self.done = False
        self.thread = threading.Thread(target=self._wait, name=name, daemon=True)
        self.thread.start()

    def _wait(self) -> None:
        while True:
            sig = signal.sigwait(self.sigs)
            if sig == _WAKE and self.done:
                return
            if sig != _WAKE:
                self.stop.request(sig)

    def close(self) -> None:
        self.done = True
        if self.thread.is_alive() and self.thread.ident is not None:
            signal.pthread_kill(self.thread.ident, _WAKE)
            self.thread.join(1.0)
        signal.pthread_sigmask(signal.SIG_SETMASK, self.old)


class _GuardedStream(io.TextIOBase):
    """A text stream that drops its writes once the underlying stream's reader is gone (EPIPE)."""

    def __init__(self, inner: TextIO, note: str | None = None) -> None:
        self.inner = inner
        self.note = note
        self.closed_pipe = False

    def write(self, s: str) -> int:
        if not self.closed_pipe:
            try:
                self.inner.write(s)
            except (BrokenPipeError, ValueError):
                self._closed()
        return len(s)

    def flush(self) -> None:
        if not self.closed_pipe:
            try:
                self.inner.flush()
            except (BrokenPipeError, ValueError):
                self._closed()

    def _closed(self) -> None:
        self.closed_pipe = True
        if self.note and isinstance(sys.stderr, _GuardedStream) and sys.stderr is not self:
            sys.stderr.write(self.note + "\n")
        try:  # the interpreter's own flush at exit must not fail either
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self.inner.fileno())
            os.close(devnull)
        except (OSError, ValueError):
            pass

    def isatty(self) -> bool:
        try:
            return self.inner.isatty()
        except ValueError:
            return False

    def fileno(self) -> int:
        return self.inner.fileno()

    @property
    def encoding(self) -> str:  # type: ignore[override]
        return getattr(self.inner, "encoding", "utf-8")


def guard_stdio(prog: str = "cduuf") -> tuple[Any, Any]:
    """Replace sys.stdout and sys.stderr by streams that survive their reader going away (a
    closed stdout says so once on stderr); returns the previous (stdout, stderr)."""
    prev = (sys.stdout, sys.stderr)
    if sys.stderr is not None and not isinstance(sys.stderr, _GuardedStream):
        sys.stderr = _GuardedStream(sys.stderr)
    if sys.stdout is not None and not isinstance(sys.stdout, _GuardedStream):
        sys.stdout = _GuardedStream(sys.stdout, f"{prog}: stdout is closed: the rest of its output is dropped")
    return prev


# ---- argparse: help text and deprecated spellings ------------------------------------------------

_RST = re.compile(r"``([^`]+)``")


def plain(text: str | None) -> str:
    """``text`` without reStructuredText double backticks (for --help)."""
    return _RST.sub(r"\1", text or "")


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the description's line breaks; no RST markup in the description or the options."""

    def _format_text(self, text: str) -> str:
        return super()._format_text(plain(text))

    def _expand_help(self, action: argparse.Action) -> str:
        return plain(super()._expand_help(action))


def make_parser(prog: str, description: str | None = None, **kw: Any) -> argparse.ArgumentParser:
    """The argparse parser of one command (``prog``: ``cduuf NAME``)."""
    return argparse.ArgumentParser(prog=prog, description=plain(description), formatter_class=HelpFormatter, **kw)


def add_log_level(ap: argparse.ArgumentParser, default: str = "WARNING") -> None:
    """``--log-level LEVEL`` (every command has it)."""
    ap.add_argument("--log-level", default=default, metavar="LEVEL", type=str.upper,
                    choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                    help=f"logging threshold on stderr: DEBUG, INFO, WARNING or ERROR (default {default})")


class _DeprecatedAlias(argparse.Action):
    """An old spelling of an option: does what the new one does, after a one-line note."""

    def __init__(self, option_strings: Sequence[str], dest: str, new: str = "", inner: type[argparse.Action] | None = None,
                 **kw: Any) -> None:
        self.new = new
        self.inner = (inner or argparse._StoreAction)(option_strings, dest, **kw)
        super().__init__(option_strings, dest, nargs=self.inner.nargs, const=self.inner.const, default=kw.get("default"),
                         type=kw.get("type"), choices=kw.get("choices"), help=argparse.SUPPRESS,
                         metavar=kw.get("metavar"))

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        print(f"{parser.prog}: {option_string} is deprecated: use {self.new}", file=sys.stderr)
        self.inner(parser, namespace, values, option_string)


def deprecated(container: Any, old: str, new: argparse.Action) -> None:
    """Add ``old`` as a hidden spelling of the option ``new`` (the Action add_argument returned):
    same destination, type and choices; it prints ``PROG: OLD is deprecated: use NEW``."""
    inner: type[argparse.Action] = type(new)
    kw: dict[str, Any] = {"default": argparse.SUPPRESS}
    if isinstance(new, argparse._StoreAction | argparse._AppendAction):
        kw.update(type=new.type, choices=new.choices, metavar=new.metavar)
    elif isinstance(new, argparse._StoreConstAction):  # store_true / store_false
        kw.update(const=new.const, nargs=0)
    container.add_argument(old, dest=new.dest, action=_DeprecatedAlias, new=new.option_strings[0], inner=inner, **kw)


# ---- the skeleton --------------------------------------------------------------------------------

Body = Callable[[argparse.Namespace, StopRequest], int | None]


def run_main(prog: str, parser: argparse.ArgumentParser, body: Body, argv: Sequence[str] | None, *,
             usage_errors: Iterable[type[Exception]] = ()) -> int:
    """Parse ``argv`` with ``parser`` and run ``body(args, stop)``; returns the exit status.

    Before parsing: stdout and stderr guarded against a closed pipe, the stop signals blocked
    and taken by the signal thread (so every thread started later inherits the mask). Then the
    logging set from ``--log-level``. Exceptions of ``usage_errors`` (and :class:`UsageError`)
    from the body print ``PROG: message`` and give 2; KeyboardInterrupt (a second signal) gives
    130; a body that returns 0 after a stop signal gives 130."""
    prev_stdio = guard_stdio(prog)
    stop = StopRequest()
    in_main = threading.current_thread() is threading.main_thread()
    sig = _SignalThread(stop, f"{prog.replace(' ', '-')}-signals") if in_main else None
    errors: tuple[type[Exception], ...] = (UsageError, *usage_errors)
    try:
        try:
            args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
        except SystemExit as exc:  # --help (0) or a usage error (2)
            return int(exc.code or 0) if isinstance(exc.code, int | None) else EXIT_USAGE
        level = getattr(args, "log_level", None) or "WARNING"
        logging.basicConfig(level=getattr(logging, str(level).upper(), logging.WARNING), format=LOG_FORMAT,
                            stream=sys.stderr)
        try:
            rc = body(args, stop)
        except errors as exc:
            print(f"{prog}: {exc}", file=sys.stderr)
            return EXIT_USAGE
        except KeyboardInterrupt:
            print(f"{prog}: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        rc = EXIT_OK if rc is None else int(rc)
        if rc == EXIT_OK and stop.is_set():
            rc = EXIT_INTERRUPTED
        return rc
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        sys.stdout, sys.stderr = prev_stdio
        if sig is not None:
            sig.close()
