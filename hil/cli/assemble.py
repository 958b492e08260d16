"""``hil assemble --dataset NAME --out DIR``: build federated datasets from the lake."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from hil.cli._common import ParamsOpt, SetOpt, command, get_params, require_declared, user_errors


def assemble(
    dataset: list[str] | None = typer.Option(
        None, "--dataset", help="dataset name from assemble.datasets (repeatable; default: all)"
    ),
    out: Path | None = typer.Option(
        None,
        "--out",
        help="with one --dataset: its directory; else the parent of <out>/<name> (default: data/datasets)",
    ),
    ingested: Path | None = typer.Option(
        None, "--ingested", help="ingested tables dir (default: data/ingested)"
    ),
    calibration: Path | None = typer.Option(
        None,
        "--calibration",
        help="directory of per-site calibrations <site>.json, or one artifact (default: data/calibration)",
    ),
    lake: str | None = typer.Option(None, "--lake", help="lake URL (default: $HIL_LAKE_URL or lake.url)"),
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Select, calibrate, smooth, segment, resample and transform demos into datasets; print the summary."""
    params = get_params(params_path, overrides)
    require_declared(params, dataset)
    with user_errors():
        from flows.assemble import assemble_flow

        summary = assemble_flow(
            params=params,
            datasets=list(dataset) if dataset else None,
            out=str(out) if out else None,
            ingested=str(ingested) if ingested else None,
            calibration=str(calibration) if calibration else None,
            lake_url=lake,
        )
    typer.echo(json.dumps(summary, indent=2))


def register(app: typer.Typer) -> None:
    command(app, "assemble")(assemble)
