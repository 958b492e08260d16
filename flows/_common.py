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
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from typing import Any

from hil import interrupt
from hil.config import Params, load_params
from hil.env import debug, redact, setup_environment


def params_for(params_path: str | None, overrides: list[str] | None) -> Params:
    """Validated params for a flow run (a flow takes primitive parameters only, so the UI can set them)."""
    setup_environment()
    return load_params(params_path, overrides)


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
                    str(prefect_server.prefect.__module_path__.parent),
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


def prepare_process() -> None:
    """What importing :mod:`flows` sets up (module docstring); safe to call more than once."""
    setup_environment()
    from prefect.logging.configuration import ensure_logging_setup

    ensure_logging_setup()  # Prefect configures its console handler lazily; the filter goes on it
    install_console_filter()
    if not os.environ.get("PREFECT_API_URL"):
        _detach_temporary_server()
