"""The Dask task runner (``runtime.task_runner: dask``): the stages' independent work on a Dask cluster.

``runtime.dask_address`` (or ``$HIL_DASK_ADDRESS``, which overrides it) names an existing scheduler,
``tcp://host:8786``: start one with ``dask scheduler`` and any number of ``dask worker tcp://host:8786``
on the machines that should do the work, or use any managed Dask. Without an address a local Dask
cluster of ``runtime.workers`` single-threaded worker processes is started for the run and stopped
after it.

Workers need the project installed (the same ``hil`` and ``flows`` packages, ``pip install -e .``)
and, for the MLflow runs they log to, the same ``MLFLOW_TRACKING_URI``. Results do not depend on the
cluster: every task is a pure function of its job, and outputs are combined in job order.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from typing import Any

from hil import interrupt
from hil.config import RuntimeParams

ADDRESS_ENV = "HIL_DASK_ADDRESS"


def dask_address(runtime: RuntimeParams) -> str | None:
    """``$HIL_DASK_ADDRESS`` if set, else ``runtime.dask_address`` (None: a local cluster)."""
    return os.environ.get(ADDRESS_ENV) or runtime.dask_address


@contextlib.contextmanager
def dask_task_runner(runtime: RuntimeParams) -> Iterator[Any]:
    """prefect-dask's ``DaskTaskRunner`` against the configured scheduler (or a local cluster),
    entered for the block."""
    from prefect_dask.task_runners import DaskTaskRunner

    from flows._common import _share_temporary_server

    address = dask_address(runtime)
    _share_temporary_server()  # local workers report to this process's temporary Prefect server
    if address:
        runner = DaskTaskRunner(address=address)
    else:
        runner = DaskTaskRunner(
            cluster_class="distributed.LocalCluster",
            cluster_kwargs={
                "n_workers": runtime.workers,
                "threads_per_worker": 1,
                "processes": True,
                "dashboard_address": None,
                "host": "127.0.0.1",
            },
        )
    with runner:
        forget = interrupt.on_interrupt(lambda: _kill_local_workers(runner)) if not address else None
        try:
            yield runner
        finally:
            if forget is not None:
                forget()


def _kill_local_workers(runner: Any) -> None:
    """On Ctrl-C / SIGTERM: end the worker processes of a local cluster this run started (an
    existing cluster's workers belong to it and are left alone)."""
    import signal

    client = getattr(runner, "_client", None)
    if client is None:
        return
    try:
        workers = client.scheduler_info(n_workers=-1).get("workers", {})
    except Exception:  # the scheduler may already be going down; nothing to kill then
        return
    for info in workers.values():
        pid = info.get("pid")
        if isinstance(pid, int) and pid != os.getpid():
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
