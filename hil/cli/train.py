"""``hil train --dataset NAME --out DIR``: learn the hierarchical policy per dataset."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from hil.cli._common import ParamsOpt, SetOpt, command, get_params, require_declared, user_errors


def train(
    dataset: list[str] | None = typer.Option(
        None, "--dataset", help="dataset name (repeatable; default: train.datasets)"
    ),
    out: Path | None = typer.Option(
        None, "--out", help="models directory: policies go to <out>/<name>/ (default: data/models)"
    ),
    datasets_dir: Path | None = typer.Option(
        None, "--datasets", help="datasets directory (default: data/datasets)"
    ),
    metrics: Path | None = typer.Option(
        None, "--metrics", help="metrics JSON (default: data/metrics/train.json)"
    ),
    plots: Path | None = typer.Option(
        None, "--plots", help="epochs plot CSV (default: data/plots/train_error_vs_epochs.csv)"
    ),
    lake: str | None = typer.Option(None, "--lake", help="lake URL (default: $HIL_LAKE_URL or lake.url)"),
    no_push: bool = typer.Option(False, "--no-push", help="do not upload the policy to the lake"),
    no_track: bool = typer.Option(False, "--no-track", help="do not log to MLflow"),
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Train the sequencer and per-primitive VAEs (with baselines and held-out errors); print the summary."""
    params = get_params(params_path, overrides)
    require_declared(params, dataset)
    with user_errors():
        from flows.train import train_flow

        summary = train_flow(
            params=params,
            datasets=list(dataset) if dataset else None,
            datasets_dir=str(datasets_dir) if datasets_dir else None,
            out=str(out) if out else None,
            metrics_path=str(metrics) if metrics else None,
            plots_path=str(plots) if plots else None,
            lake_url=lake,
            push=not no_push,
            track=not no_track,
        )
    typer.echo(json.dumps(summary, indent=2))


def register(app: typer.Typer) -> None:
    """Add ``hil train`` to the app."""
    command(app, "train")(train)
