"""Ctrl-C and SIGTERM: every command stops within seconds, with one line, no traceback, no debris.

:func:`install` (called by the ``hil`` entry point, in the main thread) replaces Python's SIGINT
behaviour and SIGTERM's default with one handler that raises :class:`Interrupted` in the main
thread. It is a ``BaseException``, so no ``except Exception`` on the way up swallows it, while every
``finally`` and context manager still runs: temporary files and directories are removed, atomic
writes leave the previous file, MLflow runs are ended as ``KILLED``.

Worker processes are told apart: :func:`worker_init` makes a worker ignore SIGINT (a Ctrl-C in a
terminal reaches the whole process group; the parent decides) and :func:`on_interrupt` registers
what stops them (a pool's ``terminate``). A watchdog started by the first signal guarantees the
deadline: if unwinding has not finished after :data:`GRACE_S`, it stops the registered children,
prints the line and ends the process. A second signal ends it at once.

Exit codes follow the shell's convention: ``128 + signal`` (130 for SIGINT, 143 for SIGTERM).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

GRACE_S = 4.0  # the watchdog ends the process this long after the first signal (the target is 5 s)

_NAMES: dict[int, str] = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}
_lock = threading.RLock()  # re-entrant: the signal handler may run while the main thread holds it
_cleanups: dict[int, tuple[Callable[[], None], bool]] = {}  # id -> (cleanup, final)
_next_id = 0
_received: int | None = None
_reported = False
_installed = False


class Interrupted(BaseException):
    """Raised in the main thread when the process receives SIGINT or SIGTERM."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"interrupted by {_NAMES.get(signum, signum)}")
        self.signum = signum

    @property
    def exit_code(self) -> int:
        """``128 + signal number``: 130 for SIGINT, 143 for SIGTERM."""
        return 128 + int(self.signum)


def received() -> int | None:
    """The signal this process was interrupted by, if any (so a failure that follows it, such as a
    worker pool broken by the same signal, is reported as the interruption, not as an error)."""
    return _received


def message(signum: int) -> str:
    """The one line printed for an interruption."""
    return f"interrupted ({_NAMES.get(signum, str(signum))}): stopped; earlier outputs are unchanged"


def report(signum: int) -> None:
    """Print :func:`message` to stderr once per process."""
    global _reported
    with _lock:
        if _reported:
            return
        _reported = True
    print(message(signum), file=sys.stderr, flush=True)


def on_interrupt(fn: Callable[[], None], final: bool = False) -> Callable[[], None]:
    """Register ``fn`` (stop a pool, kill a child) to run when the process is interrupted; returns a
    function that unregisters it (call it when ``fn``'s resource is gone). Cleanups run once, right
    after the signal, or with ``final`` only when the process ends (a server the unwinding still
    reports to). They must be quick and must not raise."""
    global _next_id
    with _lock:
        key = _next_id
        _next_id += 1
        _cleanups[key] = (fn, final)

    def forget() -> None:
        with _lock:
            _cleanups.pop(key, None)

    return forget


@contextmanager
def stopping(fn: Callable[[], None]) -> Iterator[None]:
    """Run ``fn`` on interruption while the block runs (``on_interrupt`` for a block)."""
    forget = on_interrupt(fn)
    try:
        yield
    finally:
        forget()


def run_cleanups(final: bool = True) -> None:
    """Run the registered cleanups (newest first; with ``final`` also the final ones), ignoring
    their errors; each runs once."""
    with _lock:
        keys = [k for k, (_, last) in _cleanups.items() if final or not last][::-1]
        fns = [_cleanups.pop(k)[0] for k in keys]
    for fn in fns:
        with contextlib.suppress(Exception):  # a cleanup that fails must not stop the others
            fn()


def _watchdog(signum: int, grace_s: float) -> None:
    # Workers first, off the main thread (which may hold a lock a cleanup needs), then the deadline.
    run_cleanups(final=False)
    threading.Event().wait(grace_s)
    if os.environ.get("HIL_DEBUG", "").strip().lower() in ("1", "true", "yes", "on"):
        import faulthandler

        print(f"hil: still stopping after {grace_s:.0f} s; where each thread is:", file=sys.stderr)
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
    run_cleanups(final=True)
    report(signum)
    os._exit(128 + signum)


def note(signum: int) -> None:
    """Record that the process was interrupted by ``signum`` and start the deadline, for a handler
    that is not ours (a library's own SIGTERM handler, installed while it runs, that raises its own
    exception). A second signal while stopping ends the process at once. Only in a process that
    called :func:`install` (the ``hil`` command): elsewhere the library's own handling stands."""
    global _received
    if not _installed:
        return
    if _received is not None:
        run_cleanups()
        report(_received)
        os._exit(128 + _received)
    _received = signum
    threading.Thread(target=_watchdog, args=(signum, GRACE_S), name="hil-interrupt", daemon=True).start()


def _handler(signum: int, frame: object) -> None:
    note(signum)
    raise Interrupted(signum)


@contextmanager
def deferred() -> Iterator[None]:
    """Hold SIGINT back while the block runs (it is delivered right after it).

    Worker processes started inside the block inherit the blocked mask, so a Ctrl-C that reaches
    the whole process group while a worker is still importing cannot print a traceback from it;
    :func:`worker_init` ignores SIGINT and then unblocks."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def install() -> None:
    """Handle SIGINT and SIGTERM in this (main) thread as described in the module docstring."""
    global _installed
    _installed = True
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _handler)


def worker_init() -> None:
    """In a worker process: ignore SIGINT (the parent stops its workers); keep SIGTERM's default."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # see deferred()
