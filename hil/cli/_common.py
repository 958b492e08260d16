"""Shared CLI plumbing: params loading, and the one error path every command goes through.

Every command is registered through :func:`command`, which runs it under :func:`user_errors`: an
expected failure (bad input, a lake or network error, a missing file) reaches the user as one line
on stderr, ``error: <what>: <why>``, naming the file, key, field or URL, with exit code 2 for
configuration and usage errors and 1 otherwise. Ctrl-C and SIGTERM give one line and exit code 130
or 143 (:mod:`hil.interrupt`). ``--debug`` (or ``HIL_DEBUG=1``) prints the traceback as well.
"""

from __future__ import annotations

import functools
import sys
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import typer

from hil import interrupt
from hil.config import ConfigError, Params, default_params_missing, load_params
from hil.env import debug, redact, setup_environment

__all__ = ["command", "fail", "get_params", "setup_environment", "user_errors"]

F = TypeVar("F", bound=Callable[..., Any])

ParamsOpt = typer.Option(None, "--params", help="params file (default: ./params.yaml)")
SetOpt = typer.Option(None, "--set", help="override a parameter, e.g. --set train.epochs=100 (repeatable)")


def get_params(params_path: Path | None, overrides: list[str] | None) -> Params:
    """Load and validate params; a bad file or override exits with status 2 and names the field.

    A named ``--params`` file must exist; without one, ``./params.yaml`` is read if present, else
    the built-in defaults are used and a note on stderr says so."""
    try:
        params = load_params(params_path, overrides)
    except ConfigError as e:
        fail(str(e), code=2)
        raise  # unreachable
    if default_params_missing(params_path):
        echo_err("note: no params.yaml here: using the built-in defaults (give one with --params FILE)")
    return params


def require_declared(params: Params, datasets: list[str] | None) -> None:
    """Exit 2 naming any ``--dataset`` that ``assemble.datasets`` does not declare."""
    unknown = [d for d in datasets or [] if d not in params.assemble.datasets]
    if unknown:
        fail(
            f"--dataset {unknown} not declared in assemble.datasets {sorted(params.assemble.datasets)}",
            code=2,
        )


def fail(message: str, code: int = 1) -> None:
    """Print ``error: message`` (one line) to stderr and exit with ``code``."""
    echo_err(f"error: {one_line(message)}")
    raise typer.Exit(code)


def echo_err(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def one_line(message: str) -> str:
    """``message`` on one line (line breaks become ``; ``, runs of blanks one space), with the
    passwords of URLs in it redacted (:func:`hil.env.redact`)."""
    parts = [" ".join(p.split()) for p in redact(str(message)).splitlines()]
    return "; ".join(p for p in parts if p)


def _expected() -> tuple[type[BaseException], ...]:
    """Failures a user can cause and fix, reported without a traceback."""
    import yaml

    from hil.lake.store import LakeError

    return (ConfigError, LakeError, ValueError, OSError, LookupError, yaml.YAMLError)


def describe(e: BaseException) -> str:
    """One line for an error: the message, which names the file, key, field or URL and the reason.

    ``OSError`` gets ``<file>: <reason>`` when it carries the file name, a lake error the store's own
    message; an error that is not an expected kind says so and how to see its traceback.
    """
    if isinstance(e, OSError) and e.filename is not None and e.strerror:
        where = f"{e.filename} -> {e.filename2}" if e.filename2 else str(e.filename)
        return one_line(f"{where}: {e.strerror}")
    text = one_line(str(e)) or type(e).__name__
    if isinstance(e, _expected()):
        return text
    return f"internal error ({type(e).__name__}: {text}); rerun with --debug for the traceback"


def exit_code(e: BaseException) -> int:
    """2 for configuration errors, 1 for every other failure."""
    return 2 if isinstance(e, ConfigError) else 1


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn any failure of the block into one line on stderr and a non-zero exit (module docstring)."""
    try:
        yield
    except (typer.Exit, typer.Abort, typer.TyperException, SystemExit):
        raise
    except interrupt.Interrupted as e:
        interrupt.run_cleanups()
        interrupt.report(e.signum)
        raise typer.Exit(e.exit_code) from None
    except KeyboardInterrupt:
        interrupt.run_cleanups()
        interrupt.report(2)
        raise typer.Exit(130) from None
    except BaseException as e:
        signum = interrupt.received()
        if signum is not None:  # e.g. a worker pool broken by the same signal: the interruption
            interrupt.run_cleanups()
            interrupt.report(signum)
            raise typer.Exit(128 + signum) from None
        if debug():
            traceback.print_exception(e, file=sys.stderr)
        echo_err(f"error: {describe(e)}")
        raise typer.Exit(exit_code(e)) from None


def command(app: typer.Typer, name: str | None = None, **kwargs: Any) -> Callable[[F], F]:
    """``app.command(name)`` for a function run under :func:`user_errors`."""

    def register(fn: F) -> F:
        @functools.wraps(fn)
        def run(*args: Any, **kw: Any) -> Any:
            with user_errors():
                return fn(*args, **kw)

        app.command(name, **kwargs)(run)
        return fn

    return register
