"""``hil execute``: run learned policies (or demo replays) on the simulated KR120 and score them."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from hil.cli._common import ParamsOpt, SetOpt, command, fail, get_params, user_errors


def execute(
    model: Path | None = typer.Option(None, "--model", help="policy directory (from `hil train`)"),
    replay: str | None = typer.Option(
        None, "--replay", help="replay a demonstration instead of a policy: a bag file, 'sim' or 'sim:SEED'"
    ),
    location: tuple[float, float, float] | None = typer.Option(
        None, "--location", help="cell's upper-left corner X Y Z (m); omit for the Table-3 stage"
    ),
    tile: str | None = typer.Option(None, "--tile", help="tile size: 2x2 or 1x1 (default: execute.tile)"),
    trials: int | None = typer.Option(None, "--trials", min=1, help="trials (default: execute.trials)"),
    seed: int | None = typer.Option(None, "--seed", help="trial seed (default: execute.seed)"),
    out: Path | None = typer.Option(None, "--out", help="output directory (execution.json, frames/)"),
    models: Path | None = typer.Option(
        None, "--models", help="stage mode: models dir (default: data/models)"
    ),
    metrics: Path | None = typer.Option(None, "--metrics", help="stage mode: metrics JSON path"),
    render: bool = typer.Option(False, "--render", help="render key frames of every trial to <out>/frames/"),
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Execute tile installations in the pybullet scene and print success rate, CI and failures.

    With --location: one task from --model (or a demonstration --replay), results in
    <out>/execution.json. Without it: the Table-3 stage over execute.datasets x execute.locations
    (data/metrics/execution.json); a dataset without a trained model is an error naming its path.
    """
    params = get_params(params_path, overrides)
    if location is not None:
        if out is None:
            fail("--out is required with --location", code=2)
        if model is None and replay is None:
            fail("give --model DIR (or --replay BAG_OR_SIM) with --location", code=2)
        if model is not None and replay is not None:
            fail("--model and --replay are exclusive", code=2)
        if model is not None and not (model / "policy.json").is_file():
            fail(
                f"--model {model}: no trained model there (policy.json missing; train one with `hil train`)",
                code=2,
            )
    elif model is not None or replay is not None:
        fail("--model / --replay execute one task: give --location and --out too", code=2)
    if tile is not None and tile not in ("1x1", "2x2"):
        fail(f"--tile must be one of ['1x1', '2x2'], got {tile!r}", code=2)
    with user_errors():
        from flows.execute import execute_flow, execute_task_flow

        if location is not None:
            summary = execute_task_flow(
                location=list(location),
                out=str(out),
                tile=tile,
                model=str(model) if model else None,
                replay=replay,
                trials=trials,
                seed=seed,
                render=render,
                params=params,
            )
        else:
            summary = execute_flow(
                params=params,
                models=str(models) if models else None,
                out=str(out) if out else None,
                metrics=str(metrics) if metrics else None,
            )
    typer.echo(json.dumps(summary, indent=2))


def register(app: typer.Typer) -> None:
    command(app, "execute")(execute)
