"""Independent fits of the train stage spread over ``workers`` cores, with results that do not
depend on how many.

:class:`Jobs` runs calls in ``workers - 1`` spawned processes *and* the calling process: the caller
keeps doing its own work (e.g. the final fits) and, when it asks for a result, runs still-queued
calls itself instead of waiting idle. So at most ``workers`` processes compute at once. Every call is
a pure function of its arguments (the models seed themselves), results are returned per call and
combined by the caller in submission order, so the outcome is identical for any ``workers``.

Each process computes single-threaded (torch and BLAS): the matrices are small, threads only
contend with the other processes. Spawn, not fork: the parent may hold torch or Prefect threads.
"""

from __future__ import annotations

import atexit
import multiprocessing as mp
import os
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import contextmanager
from typing import Any

_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
_POOL: tuple[int, ProcessPoolExecutor, Callable[[], None]] | None = None


def _init_worker() -> None:
    """Worker start-up: Ctrl-C is the parent's to handle (it stops the workers), and one thread for
    every math library, loaded now so the limit applies."""
    from hil.interrupt import worker_init

    worker_init()
    for k in _THREAD_ENV:
        os.environ[k] = "1"
    import scipy.linalg  # noqa: F401  (loads scipy's BLAS before the limit below)
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(1)
    threadpool_limits(limits=1)


def _pool(processes: int) -> ProcessPoolExecutor:
    """The shared pool of ``processes`` workers (re-created if the size changes)."""
    global _POOL
    if _POOL is not None and _POOL[0] != processes:
        shutdown()
    if _POOL is None:
        from hil.interrupt import on_interrupt

        ex = ProcessPoolExecutor(processes, mp_context=mp.get_context("spawn"), initializer=_init_worker)
        _POOL = (processes, ex, on_interrupt(lambda: terminate(ex)))
    return _POOL[1]


def terminate(ex: ProcessPoolExecutor) -> None:
    """Stop a pool now: queued calls dropped, running workers terminated (on Ctrl-C / SIGTERM)."""
    procs = list((getattr(ex, "_processes", None) or {}).values())
    ex.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        if proc.is_alive():
            proc.terminate()


def shutdown() -> None:
    """Stop the worker processes (they are kept between datasets of one stage run)."""
    global _POOL
    if _POOL is not None:
        _POOL[2]()  # no longer an interruption's to stop
        _POOL[1].shutdown(wait=True, cancel_futures=True)
        _POOL = None


atexit.register(shutdown)


@contextmanager
def single_threaded() -> Iterator[None]:
    """Limit torch and BLAS in this process to one thread for the block (restored after)."""
    import torch
    from threadpoolctl import threadpool_limits

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1):
            yield
    finally:
        torch.set_num_threads(n)


class Jobs:
    """Calls run on ``workers`` cores: ``workers - 1`` pool processes plus the caller (see module doc).

    ``submit`` returns an index; ``result(i)`` returns call ``i``'s value (or raises its exception).
    With ``workers == 1`` calls run in the caller, in order, when their result is asked for.
    """

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.pool = _pool(workers - 1) if workers > 1 else None
        self.calls: list[tuple[Callable[..., Any], tuple[Any, ...]]] = []
        self.futures: list[Future[Any] | None] = []
        self.local: dict[int, Future[Any]] = {}

    def submit(self, fn: Callable[..., Any], *args: Any) -> int:
        """Queue ``fn(*args)`` (``fn`` importable by name, args picklable); returns its index."""
        self.calls.append((fn, args))
        self.futures.append(self.pool.submit(fn, *args) if self.pool is not None else None)
        return len(self.calls) - 1

    def _run_here(self, i: int) -> None:
        fut: Future[Any] = Future()
        fn, args = self.calls[i]
        try:
            fut.set_result(fn(*args))
        except Exception as e:  # re-raised by result(i), like a pool future's
            fut.set_exception(e)
        self.local[i] = fut

    def _steal(self, i: int) -> bool:
        """Run call ``i`` here if no process has started it; True if it ran."""
        f = self.futures[i]
        if i in self.local or (f is not None and not f.cancel()):
            return False
        self._run_here(i)
        return True

    def result(self, i: int) -> Any:
        """Call ``i``'s value; while it is computing elsewhere, queued calls (last first) run here."""
        if i in self.local:
            return self.local[i].result()
        if self._steal(i):
            return self.local[i].result()
        f = self.futures[i]
        assert f is not None
        while not f.done():
            if not any(self._steal(j) for j in range(len(self.calls) - 1, i, -1)):
                break  # nothing left to take: wait for the pool
        return f.result()

    def cancel(self) -> None:
        """Drop every call no process has started (after an error)."""
        for f in self.futures:
            if f is not None:
                f.cancel()
