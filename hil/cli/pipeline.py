"""Pipeline-level commands: ``hil demos``, ``hil run``, ``hil serve``, ``hil task``, ``hil compare``, ``hil report``."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from hil.cli._common import ParamsOpt, SetOpt, get_params, user_errors


def demos(
    incoming: Path | None = typer.Option(
        None, "--incoming", help="where bags are recorded (default data/incoming)"
    ),
    lake: str | None = typer.Option(None, "--lake", help="lake URL (default $HIL_LAKE_URL or lake.url)"),
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Record the demonstration sets declared in params.yaml (demos.sets) and push them to the lake."""
    get_params(params_path, overrides)
    from flows.demos import demos_flow

    with user_errors():
        summary = demos_flow(
            params_path=str(params_path) if params_path else None,
            overrides=overrides,
            incoming=str(incoming) if incoming else None,
            lake_url=lake,
        )
    typer.echo(json.dumps(summary, indent=2))


def register(app: typer.Typer) -> None:
    """Add the pipeline-level commands to the ``hil`` app."""
    app.command("demos")(demos)
