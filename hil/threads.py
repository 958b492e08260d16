"""One thread per math library in a process that shares the machine with other workers.

The matrices of the fits and trials are small: torch and BLAS thread pools only contend with the
other worker processes (or Dask workers) running beside them. :func:`worker_start` is a task
runner's worker initializer, :func:`single_threaded` limits a block in any process.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def worker_start() -> None:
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
