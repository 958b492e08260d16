"""Glue shared by the flows: params loading, the project's environment, and Prefect's behaviour on
failure and interruption.

Importing :mod:`flows` (any flow module) sets up, once per process:

- **One line per failure on the console.** Prefect logs a failing task or flow with its traceback,
  then once more for every enclosing flow. The console keeps the first failure line only (shortened
  to one line) and drops the tracebacks; the command's own ``error:`` line names the cause. The
  Prefect UI still receives every record in full (the API log handler is not filtered).
  ``--debug`` / ``HIL_DEBUG=1`` turns the filter off.
- **A temporary API server that outlives a Ctrl-C.** With no ``PREFECT_API_URL``, Prefect starts a
  temporary server as a child process. Here it starts in its own session, so a Ctrl-C in the
  terminal (SIGINT to the whole process group) reaches this process only: the runs are reported as
  crashed to a server that is still up, then the server is stopped (within a second, see
  :func:`stop_temporary_server`), instead of every state report waiting on a server that died first.
- **SIGTERM during a flow run counts as an interruption.** While a flow runs, Prefect swaps in its
  own SIGTERM handler, which raises its ``TerminationSignal``; that exception can reach the command
  wrapped in another one (a serialization error, when the signal lands inside pydantic). Prefect's
  handler is wrapped so that :mod:`hil.interrupt` records the signal first and starts its deadline:
  the command then ends with 143 and the interruption line, never with an ``error:`` line.
"""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import sys
from collections import deque
from collections.abc import Iterator, Sequence
from typing import Any

from hil import interrupt
from hil.config import Params, RuntimeParams, load_params
from hil.env import debug, redact, setup_environment


class OneLineFailures(logging.Filter):
    """Console filter for Prefect's records (see the module docstring)."""

    def __init__(self) -> None:
        super().__init__("hil-one-line-failures")
        self.shown = False

    def filter(self, record: logging.LogRecord) -> bool:
        if debug() or not record.name.startswith("prefect"):
            return True
        if record.levelno < logging.ERROR:
            # After the first failure line, the enclosing flows' "Finished in state Failed(...)" (INFO)
            # repeat it.
            return not (self.shown and record.getMessage().startswith("Finished in state Failed("))
        if interrupt.received() is not None or record.exc_info:
            return False  # an interruption has its own line; tracebacks belong to --debug
        if record.getMessage().startswith("Crash detected!"):
            return False  # Prefect's word for an interruption (e.g. its own SIGTERM handler's)
        if self.shown:
            return False  # the same failure again, one enclosing flow up
        self.shown = True
        text = redact(record.getMessage()).splitlines()
        record.msg, record.args = (text[0] if text else ""), None
        return True


def install_console_filter() -> None:
    """Add :class:`OneLineFailures` to the console handlers of the root logger (once)."""
    for handler in logging.getLogger().handlers:
        if not any(isinstance(f, OneLineFailures) for f in handler.filters):
            handler.addFilter(OneLineFailures())


def _detach_temporary_server() -> None:
    """Make Prefect's temporary server start in its own session (see the module docstring).

    Prefect creates it as ``SubprocessASGIServer()`` (one instance per port, ``None`` = any port);
    registering the subclass below under that key first makes Prefect use it. Its command line is
    Prefect 3.9's own, plus ``start_new_session``, run under :mod:`hil.childguard` so that a server
    whose parent was killed outright stops by itself.
    """
    import prefect
    from prefect.server.api import server as prefect_server
    from prefect.settings import get_current_settings

    base = prefect_server.SubprocessASGIServer

    class DetachedServer(base):  # type: ignore[misc, valid-type]
        def _run_uvicorn_command(self) -> subprocess.Popen[Any]:
            proc = subprocess.Popen(
                args=[
                    sys.executable,
                    "-m",
                    "hil.childguard",  # ends the server if this process is killed (SIGKILL)
                    "uvicorn",
                    "--app-dir",
                    str(prefect.__module_path__.parent),
                    "--factory",
                    "prefect.server.api.server:create_app",
                    "--host",
                    "127.0.0.1",
                    "--port",
                    str(self.port),
                    "--log-level",
                    "error",
                    "--lifespan",
                    "on",
                ],
                env={
                    **os.environ,
                    "PREFECT_UI_ENABLED": "0",
                    "PREFECT__SERVER_EPHEMERAL": "1",
                    "PREFECT__SERVER_FINAL": "1",
                    **get_current_settings().to_environment_variables(exclude_unset=True),
                },
                start_new_session=True,
            )
            interrupt.on_interrupt(lambda: stop_temporary_server(), final=True)
            return proc

    if None not in base._instances:
        DetachedServer()  # registers itself as the instance for "any port"


def stop_temporary_server(wait_s: float = 1.0) -> None:
    """Stop Prefect's temporary server if this process started one: SIGTERM, then SIGKILL after
    ``wait_s`` seconds (Prefect's own exit handler waits up to 5 s)."""
    from prefect.server.api.server import SubprocessASGIServer

    server = SubprocessASGIServer._instances.get(None)
    proc = getattr(server, "server_process", None)
    if server is None or proc is None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=wait_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    server.server_process = None
    server.running = False


def _note_prefect_sigterm() -> None:
    """Wrap Prefect's flow-run SIGTERM handler so that :mod:`hil.interrupt` sees the signal (module
    docstring). Prefect installs the handler it finds under this module attribute at each flow run
    and compares against the same attribute, so the wrapper is used consistently."""
    from prefect.utilities import engine

    original = getattr(engine, "_prefect_sigterm_handler", None)
    if original is None or getattr(original, "__hil_noted__", False):
        return

    def handler(signum: int, *args: object) -> Any:
        interrupt.note(signum)
        return original(signum, *args)

    handler.__hil_noted__ = True  # type: ignore[attr-defined]
    engine._prefect_sigterm_handler = handler  # type: ignore[assignment]


def prepare_process() -> None:
    """What importing :mod:`flows` sets up (module docstring); safe to call more than once."""
    setup_environment()
    _note_prefect_sigterm()
    from prefect.logging.configuration import ensure_logging_setup

    ensure_logging_setup()  # Prefect configures its console handler lazily; the filter goes on it
    install_console_filter()
    if not os.environ.get("PREFECT_API_URL"):
        _detach_temporary_server()


# ------------------------------------------------------------------------------------ typed params


def resolve_params(
    params: Params | None, overrides: list[str] | None = None, params_path: str | None = None
) -> Params:
    """The run's params, parsed once: ``params`` as given (flows composing flows pass typed
    params), else ``params_path`` (default ``./params.yaml``) with ``overrides`` (the CLI and the
    Prefect UI)."""
    setup_environment()
    if params is not None:
        if overrides:
            raise ValueError("give typed params or override strings, not both")
        return params
    return load_params(params_path, overrides)


def mlflow_params(params: Params) -> dict[str, Any]:
    """The whole config, flattened, for a run record: it describes the run and changes no output
    (tests/test_dvc_deps.py does not count it as a stage reading every section)."""
    from hil.config import flatten

    return flatten(params)


# ------------------------------------------------------------------------------------ task runners


def _init_worker() -> None:
    """A worker process of the local task runner: Ctrl-C is the parent's to handle, and one thread
    per math library (the matrices are small; workers run side by side)."""
    from hil.threads import worker_start

    worker_start()


def _share_temporary_server() -> None:
    """Point worker processes at this process's temporary Prefect server (else each would start
    its own): they inherit ``PREFECT_API_URL`` from the environment when they are spawned."""
    from prefect.server.api.server import SubprocessASGIServer

    server = SubprocessASGIServer._instances.get(None)
    if server is not None and server.running and not os.environ.get("PREFECT_API_URL"):
        os.environ["PREFECT_API_URL"] = server.api_url


@contextlib.contextmanager
def task_runner(runtime: RuntimeParams) -> Iterator[Any]:
    """The task runner ``runtime`` asks for, entered: ``None`` for one local worker (tasks run in
    this process), Prefect's process pool for several, a Dask cluster for ``dask``. Its workers are
    stopped at once on Ctrl-C / SIGTERM (:mod:`hil.interrupt`)."""
    if runtime.task_runner == "dask":
        from flows._dask import dask_task_runner

        with dask_task_runner(runtime) as runner:
            yield runner
        return
    if runtime.workers <= 1:
        yield None
        return
    from prefect.task_runners import ProcessPoolTaskRunner

    _share_temporary_server()
    runner = ProcessPoolTaskRunner(max_workers=runtime.workers, initializer=_init_worker)
    with runner, interrupt.stopping(lambda: _terminate_pool(runner)):
        yield runner


def _terminate_pool(runner: Any) -> None:
    """Stop a process pool now: queued tasks dropped, running workers terminated."""
    executor = getattr(runner, "_executor", None)
    if executor is None:
        return
    procs = list((getattr(executor, "_processes", None) or {}).values())
    executor.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        if proc.is_alive():
            proc.terminate()


def run_tasks(runner: Any, task: Any, items: Sequence[Any], names: Sequence[str] | None = None) -> list[Any]:
    """Run ``task(item)`` for every item on ``runner`` (``None``: here, one after the other) and
    return the results in the items' order; the first failure cancels what has not started and is
    raised."""
    return list(iter_tasks(runner, task, items, names))


def iter_tasks(
    runner: Any, task: Any, items: Sequence[Any], names: Sequence[str] | None = None
) -> Iterator[Any]:
    """:func:`run_tasks` as a generator: each result in the items' order as soon as it and those
    before it are done, and let go of once yielded, so a caller that writes results as they come
    holds only the ones not yet written. With ``runner=None`` each task runs when its result is asked
    for."""
    if runner is None:
        for item, n in _named(items, names):
            yield task.with_options(task_run_name=n)(item) if n else task(item)
        return
    with interrupt.deferred():  # workers spawned here must not see a Ctrl-C before they ignore it
        futures = deque(
            runner.submit(task.with_options(task_run_name=n) if n else task, {"job": item})
            for item, n in _named(items, names)
        )
    try:
        while futures:
            result = futures[0].result()
            futures.popleft()
            yield result
    except BaseException:  # a failure, an interrupt, or the caller closing the generator early
        for f in futures:
            with contextlib.suppress(Exception):
                f.cancel()
        raise


def _named(items: Sequence[Any], names: Sequence[str] | None) -> list[tuple[Any, str | None]]:
    if names is None:
        return list(zip(items, [None] * len(items), strict=True))
    return list(zip(items, names, strict=True))
