"""The ``hil`` command line: one typer app; each command group lives in its own module here.

Heavy libraries (torch, pybullet, pinocchio, Prefect, MLflow) are imported inside the commands, so
``hil --help`` and light commands stay fast.
"""

from __future__ import annotations

import importlib
import os
import sys

import typer

from hil import interrupt
from hil.cli._common import one_line
from hil.env import setup_environment
from hil.progress import claim_terminal

app = typer.Typer(
    name="hil",
    help="Teach construction robots by demonstration: simulate, ingest, learn, execute, evaluate.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# Each module exposes ``register(app)``; the order is the order of ``hil --help``.
_COMMAND_MODULES = [
    "demo",
    "ingest",
    "lake",
    "calibrate",
    "assemble",
    "train",
    "execute",
    "pipeline",
    "bim",
    "export",
    "view",
]

for _name in _COMMAND_MODULES:
    try:
        _mod = importlib.import_module(f"hil.cli.{_name}")
    except ModuleNotFoundError as _e:  # a command group not built yet
        if _e.name != f"hil.cli.{_name}":
            raise
        continue
    _mod.register(app)


@app.callback()
def _root(
    debug: bool = typer.Option(
        False, "--debug", help="show the traceback of a failure too (also HIL_DEBUG=1; any position)"
    ),
) -> None:
    """Teach construction robots by demonstration: simulate, ingest, learn, execute, evaluate."""
    if debug:
        os.environ["HIL_DEBUG"] = "1"


def main() -> None:
    """The ``hil`` entry point: environment, Ctrl-C / SIGTERM handling, then the typer app.

    ``--debug`` may be given anywhere on the command line (it is taken out before parsing)."""
    setup_environment()
    claim_terminal()  # progress bars are drawn from this process only (hil.progress)
    if "--debug" in sys.argv[1:]:
        os.environ["HIL_DEBUG"] = "1"
        sys.argv = [sys.argv[0], *(a for a in sys.argv[1:] if a != "--debug")]
    interrupt.install()
    try:
        code = app(standalone_mode=False)
    except typer.TyperException as e:  # a usage error: one line, like every other error
        ctx = getattr(e, "ctx", None)  # click's usage errors carry the command's context, others do not
        where = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
        print(f"error: {one_line(e.format_message())}{where}", file=sys.stderr)
        sys.exit(e.exit_code)
    except typer.Abort:  # end of input at a prompt
        print("error: aborted", file=sys.stderr)
        sys.exit(1)
    except interrupt.Interrupted as e:  # outside any command (while parsing or importing)
        _end_interrupted(e.exit_code, e.signum)
    except SystemExit as e:
        signum = interrupt.received()
        if signum is None:
            raise
        _end_interrupted(e.code if isinstance(e.code, int) else 128 + signum, signum)
    else:
        signum = interrupt.received()
        if signum is not None:
            _end_interrupted(code if isinstance(code, int) and code else 128 + signum, signum)
        sys.exit(code if isinstance(code, int) else 0)


def _end_interrupted(code: int, signum: int) -> None:
    """End an interrupted run now. Every ``finally`` has run by here; what is left is the exit
    handlers of libraries (Prefect drains its pending log and event uploads), which could hold the
    process past the deadline, so the remaining cleanups (the temporary Prefect server) run here and
    the process ends."""
    interrupt.run_cleanups()
    interrupt.report(signum)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
