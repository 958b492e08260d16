"""``hil calibrate [BAG...] [--site S] [--location X Y Z] [--out FILE.json | DIR]``: fit DTEC -> world.

With bags: one recording -> one artifact. Without: the pipeline stage, one artifact per site of
``demos.sets`` from ``data/incoming/calibration/<site>.bag`` into ``data/calibration/<site>.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from hil.cli._common import ParamsOpt, SetOpt, command, get_params, user_errors


def calibrate(
    bags: list[Path] | None = typer.Argument(
        None,
        help="calibration bags of one site (tracker held at the cell's corners + centre); "
        "none: every site's recording under --incoming",
    ),
    site: str | None = typer.Option(
        None, "--site", help="site (room) the bags were recorded at (default: what the bags say)"
    ),
    location: tuple[float, float, float] | None = typer.Option(
        None,
        "--location",
        help="upper-left corner of the calibrated cell, world m (default: the site's first demo set "
        "location, or demos.calibration.locations)",
    ),
    tile: str | None = typer.Option(
        None, "--tile", help="tile size of the calibrated cell (default: demos.calibration.tile)"
    ),
    out: Path | None = typer.Option(
        None,
        "--out",
        help="with bags: the artifact JSON (default: data/calibration/<site>.json); "
        "without: the directory of <site>.json (default: data/calibration)",
    ),
    incoming: Path | None = typer.Option(
        None, "--incoming", help="without bags: where <site>.bag are (default: data/incoming/calibration)"
    ),
    metrics: Path | None = typer.Option(
        None, "--metrics", help="without bags: per-site summaries (default: data/metrics/calibration.json)"
    ),
    lake: str | None = typer.Option(None, "--lake", help="lake URL (default: $HIL_LAKE_URL or lake.url)"),
    no_lake: bool = typer.Option(False, "--no-lake", help="do not copy the artifacts to the lake"),
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Fit T_world_dtec (calibrate.method) and report both methods' errors; exit 1 on a bad fit."""
    params = get_params(params_path, overrides)  # validated once, before the (slow) flow starts
    with user_errors():
        for b in bags or []:
            if not b.exists():
                raise FileNotFoundError(f"{b}: no such calibration bag")
        if not bags and (site is not None or location is not None):
            raise ValueError("--site / --location describe given calibration bags; none given")
        from flows.calibrate import calibrate_bags_flow, calibrate_flow

        if bags:
            summary = calibrate_bags_flow(
                bags=[str(b) for b in bags],
                site=site,
                location=list(location) if location is not None else None,
                tile=tile,
                out=str(out) if out is not None else None,
                lake_url=lake,
                publish_to_lake=not no_lake,
                params=params,
            )
        else:
            summary = calibrate_flow(
                params=params,
                incoming=str(incoming) if incoming is not None else None,
                out=str(out) if out is not None else None,
                metrics_path=str(metrics) if metrics is not None else None,
                lake_url=lake,
                publish_to_lake=not no_lake,
            )
    typer.echo(json.dumps(summary, indent=2))


def register(app: typer.Typer) -> None:
    command(app, "calibrate")(calibrate)
