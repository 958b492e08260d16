"""Pipeline-level commands: ``hil demos``, ``hil run``, ``hil serve``, ``hil task``, ``hil compare``, ``hil report``."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from hil.cli._common import ParamsOpt, SetOpt, command, get_params, user_errors
from hil.config import Params


def demos(
    incoming: Path | None = typer.Option(
        None, "--incoming", help="where bags are recorded (default data/incoming)"
    ),
    lake: str | None = typer.Option(None, "--lake", help="lake URL (default $HIL_LAKE_URL or lake.url)"),
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Record the demonstration sets declared in params.yaml (demos.sets) and push them to the lake."""
    params = get_params(params_path, overrides)
    from flows.demos import demos_flow

    with user_errors():
        summary = demos_flow(
            params=params,
            incoming=str(incoming) if incoming else None,
            lake_url=lake,
        )
    typer.echo(json.dumps(summary, indent=2))


def run(
    lake: str | None = typer.Option(None, "--lake", help="lake URL (default $HIL_LAKE_URL or lake.url)"),
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Run the whole pipeline (demos -> ingest -> calibrate -> assemble -> train -> execute -> report)."""
    params = get_params(params_path, overrides)
    from flows.pipeline import pipeline_flow

    with user_errors():
        result = pipeline_flow(params=params, lake_url=lake)
    for name, secs in result["timings_s"].items():
        typer.echo(f"{name:<10} {secs:7.1f} s")
    typer.echo(f"report: {result['report']}")


def serve(
    limit: int | None = typer.Option(None, "--limit", help="at most this many concurrent runs"),
) -> None:
    """Serve every flow as a Prefect deployment (start runs from the Prefect UI or API)."""
    from flows.serve import serve_all

    serve_all(limit=limit)


def report(
    out: Path | None = typer.Option(None, "--out", help="report directory (default reports/)"),
) -> None:
    """Write reports/index.html from the stage outputs (no server needed to read it)."""
    with user_errors():
        from flows.report import report_flow

        page = report_flow(out=str(out) if out else None)
    typer.echo(f"report: {page}")


def task(
    location: tuple[float, float, float] | None = typer.Option(
        None, "--location", help="upper-left corner of the cell, world m (or give --ifc and --cell/--tag)"
    ),
    tile: str | None = typer.Option(
        None, "--tile", help="tile size: 2x2 or 1x1 (default 2x2, or the model's)"
    ),
    ifc: Path | None = typer.Option(None, "--ifc", help="building model (IFC4) to read the task from"),
    cell: str | None = typer.Option(None, "--cell", help="the model's cell to fill, e.g. C-06"),
    tag: int | None = typer.Option(None, "--tag", help="the model's cell beside this AprilTag id"),
    tolerance: float = typer.Option(
        0.005, "--tolerance", min=0.0, help="--location must agree with the model's cell this closely (m)"
    ),
    tags: bool = typer.Option(
        True,
        "--tags/--no-tags",
        help="with --ifc: correct the cell's location by its AprilTag as seen on site",
    ),
    min_demos: int | None = typer.Option(
        None, "--min-demos", min=1, help="related demos needed (default lake.min_demos)"
    ),
    trials: int | None = typer.Option(
        None, "--trials", min=1, help="execution trials (default execute.trials)"
    ),
    lake: str | None = typer.Option(None, "--lake", help="lake URL (default $HIL_LAKE_URL or lake.url)"),
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """The paper's Fig. 2 for one task: lake lookup -> request demos if too few -> assemble -> train
    (or reuse the lake's knowledge) -> execute -> report -> knowledge back to the lake.

    The task is given by ``--location`` and ``--tile``, or read from a building model: ``--ifc
    ceiling.ifc --cell C-06`` (or ``--tag 6``) takes the cell's location, tile size and material
    from the model (``hil bim make`` writes one), then corrects the location by the AprilTags the
    robot's camera sees on site (``--no-tags``: the model's location as it is)."""
    from hil.task import tile_spec

    params = get_params(params_path, overrides)
    with user_errors():
        loc, size, bim, params = _task_target(params, location, tile, ifc, cell, tag, tolerance, tags)
        tile_spec(size)
        from flows.task import task_flow

        result = task_flow(
            location=list(loc),
            tile=size,
            min_demos=min_demos,
            trials=trials,
            params=params,
            lake_url=lake,
        )
        if bim is not None:
            result = {"bim": bim, **result}
    typer.echo(json.dumps(result, indent=2, default=str))


def _task_target(
    params: Params,
    location: tuple[float, float, float] | None,
    tile: str | None,
    ifc: Path | None,
    cell: str | None,
    tag: int | None,
    tolerance: float,
    tags: bool,
) -> tuple[tuple[float, float, float], str, dict[str, object] | None, Params]:
    """``(location, tile, what the model and the tags said, params)`` of ``hil task``'s options; a
    usage error when they do not name one task, or when a given ``--location`` / ``--tile``
    disagrees with the model.

    With the tag correction, the location is the model's moved by the grid's offset that the tags
    show (:func:`hil.bim.tags.survey`, the grid installed ``execute.site_offset_m`` off the model in
    the simulated site), and ``execute.site_offset_m`` becomes what is left of the offset after it:
    where the grid really is, from the corrected location."""
    if ifc is None:
        if cell is not None or tag is not None:
            raise typer.BadParameter("--cell and --tag need --ifc (the building model to look them up in)")
        if location is None:
            raise typer.BadParameter("give --location X Y Z, or --ifc FILE with --cell ID or --tag N")
        return location, tile or "2x2", None, params
    import math

    import numpy as np

    from hil.bim import BimError, read_ifc

    if (cell is None) == (tag is None):
        raise typer.BadParameter("with --ifc, give --cell ID or --tag N (one of them)")
    model = read_ifc(ifc)
    c = model.open_cell(cell, tag)
    if location is not None:
        off = math.dist(location, c.location)
        if off > tolerance:
            raise BimError(
                f"--location {tuple(location)} is {1e3 * off:.1f} mm from cell {c.grid_id} of {ifc} "
                f"at {tuple(round(v, 4) for v in c.location)} (tolerance {1e3 * tolerance:.1f} mm)"
            )
    if tile is not None and tile != c.tile:
        raise BimError(f"--tile {tile} differs from cell {c.grid_id}'s tile in {ifc} ({c.tile})")
    bim: dict[str, object] = {
        "ifc": str(ifc),
        "cell": c.grid_id,
        "tag": c.tag_id,
        "tile": c.tile,
        "material": c.material,
        "model_location": list(c.location),
    }
    if not tags:
        bim["tag_correction"] = None
        bim["location"] = list(c.location)
        return c.location, c.tile, bim, params
    from hil.bim.tags import survey

    site = np.asarray(params.execute.site_offset_m, dtype=float)
    seen = survey(model.cells, c, site, robot=params.execute.robot)
    left = site - np.asarray(seen.offset)
    bim["tag_correction"] = {
        "offset_m": [round(v, 6) for v in seen.offset],
        "tags_seen": list(seen.tags),
        "rms_px": round(seen.rms_px, 3),
        "camera_distance_m": seen.camera_distance_m,
    }
    x, y, z = (round(v, 6) for v in seen.location)
    bim["location"] = [x, y, z]
    execute = params.execute.model_copy(update={"site_offset_m": tuple(float(v) for v in left)})
    loc = (x, y, z)
    return loc, c.tile, bim, params.model_copy(update={"execute": execute})


def compare(
    experiment: str | None = typer.Option(None, "--experiment", help="MLflow experiment (default hil-train)"),
    dataset: str | None = typer.Option(
        None, "--dataset", help="only runs with this dataset as input (e.g. D3)"
    ),
    as_json: bool = typer.Option(False, "--json", help="print the rows as JSON"),
) -> None:
    """Table of MLflow runs: dataset, DVC experiment, registered version (the champion marked),
    params that differ, held-out error, success rates; first the registry's champion."""
    from hil.tracking import champion, compare_runs

    with user_errors():
        columns, rows = compare_runs(experiment, dataset=dataset)
        best = champion()
    if as_json:
        typer.echo(json.dumps(rows, indent=2, default=str))
        return
    if best is not None:
        score = ", ".join(f"{k} {v}" for k, v in sorted(best["table3"].items()))
        typer.echo(
            f"champion: models:/{best['name']}@champion = version {best['version']} ({best['dataset']}; {score})"
        )
    if not rows:
        typer.echo("no finished runs")
        return

    def fmt(v: object) -> str:
        return f"{v:.6g}" if isinstance(v, float) else str(v)

    widths = [max(len(c), *(len(fmt(r.get(c, ""))) for r in rows)) for c in columns]
    typer.echo("  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)))
    for r in rows:
        typer.echo("  ".join(fmt(r.get(c, "")).ljust(w) for c, w in zip(columns, widths, strict=True)))


def register(app: typer.Typer) -> None:
    """Add the pipeline-level commands to the ``hil`` app."""
    command(app, "demos")(demos)
    command(app, "run")(run)
    command(app, "serve")(serve)
    command(app, "report")(report)
    command(app, "task")(task)
    command(app, "compare")(compare)
