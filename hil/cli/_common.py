"""Shared CLI plumbing: environment defaults, params loading, errors that exit non-zero."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import typer

from hil.config import ConfigError, Params, load_params

# Telemetry off and no cloud metadata probes, for every entry point (CLI, DVC, Prefect).
ENV_DEFAULTS = {
    "DVC_NO_ANALYTICS": "1",
    "DO_NOT_TRACK": "true",
    "MLFLOW_DISABLE_TELEMETRY": "true",
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "AWS_EC2_METADATA_DISABLED": "true",
    # The temporary Prefect server can take longer than Prefect's 20 s default on a busy 2-core machine.
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "90",
}


def setup_environment() -> None:
    for k, v in ENV_DEFAULTS.items():
        os.environ.setdefault(k, v)
    # Prefect state stays with the project unless the user points it elsewhere.
    os.environ.setdefault("PREFECT_HOME", str(Path.cwd() / ".prefect"))


ParamsOpt = typer.Option(None, "--params", help="params file (default: ./params.yaml)")
SetOpt = typer.Option(None, "--set", help="override a parameter, e.g. --set train.epochs=100 (repeatable)")


def get_params(params_path: Path | None, overrides: list[str] | None) -> Params:
    """Load and validate params; a bad file or override exits with status 2 and names the field."""
    try:
        return load_params(params_path, overrides)
    except ConfigError as e:
        fail(str(e), code=2)
        raise  # unreachable


def require_declared(params: Params, datasets: list[str] | None) -> None:
    """Exit 2 naming any ``--dataset`` that ``assemble.datasets`` does not declare."""
    unknown = [d for d in datasets or [] if d not in params.assemble.datasets]
    if unknown:
        fail(
            f"--dataset {unknown} not declared in assemble.datasets {sorted(params.assemble.datasets)}",
            code=2,
        )


def fail(message: str, code: int = 1) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn expected user-facing errors into a one-line message and a non-zero exit."""
    try:
        yield
    except (ConfigError, ValueError, FileNotFoundError, PermissionError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1) from None


def echo_err(message: str) -> None:
    print(message, file=sys.stderr)
