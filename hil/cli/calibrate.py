"""``hil calibrate BAG... --location X Y Z --out FILE.json``: fit the DTEC -> world transform."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from hil.cli._common import ParamsOpt, SetOpt, get_params, user_errors


def calibrate(
    bags: list[Path] = typer.Argument(
        ..., help="calibration bags (tracker held at the cell's corners + centre)"
    ),
    location: tuple[float, float, float] | None = typer.Option(
        None,
        "--location",
        help="upper-left corner of the calibrated cell, world m (default: demos.calibration.location)",
    ),
    tile: str | None = typer.Option(
        None, "--tile", help="tile size of the calibrated cell (default: demos.calibration.tile)"
    ),
    out: Path | None = typer.Option(
        None, "--out", help="artifact JSON (default: data/calibration/calibration.json)"
    ),
    lake: str | None = typer.Option(None, "--lake", help="lake URL (default: $HIL_LAKE_URL or lake.url)"),
    no_lake: bool = typer.Option(False, "--no-lake", help="do not copy the artifact to the lake"),
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Fit T_world_dtec (calibrate.method) and report both methods' errors; exit 1 on a bad fit."""
    from hil import paths

    get_params(params_path, overrides)  # validate before the (slow) flow starts
    out_path = out if out is not None else paths.calibration_dir() / "calibration.json"
    with user_errors():
        for b in bags:
            if not b.exists():
                raise FileNotFoundError(f"{b}: no such calibration bag")
        from flows.calibrate import calibrate_flow

        summary = calibrate_flow(
            params_path=str(params_path) if params_path else None,
            overrides=list(overrides or []),
            bags=[str(b) for b in bags],
            location=list(location) if location is not None else None,
            tile=tile,
            out=str(out_path),
            lake_url=lake,
            publish_to_lake=not no_lake,
        )
    typer.echo(json.dumps(summary, indent=2))


def register(app: typer.Typer) -> None:
    app.command("calibrate")(calibrate)
