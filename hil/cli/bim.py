"""``hil bim``: the building model (IFC4) a task is read from."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from hil.cli._common import command

bim_app = typer.Typer(
    help="The building model (IFC4) of a ceiling: write one, list its cells.", no_args_is_help=True
)


def make(
    out: Path = typer.Option(Path("ceiling.ifc"), "--out", help="IFC file to write"),
    origin: tuple[float, float, float] | None = typer.Option(
        None, "--origin", help="upper-left corner of cell C-01, world m (default: the default tasks' room)"
    ),
    rows: int | None = typer.Option(None, "--rows", min=1, help="rows of cells (default 3)"),
    cols: int | None = typer.Option(None, "--cols", min=1, help="columns of cells (default 4)"),
    tile: str = typer.Option("2x2", "--tile", help="tile size: 2x2 or 1x1"),
    material: str | None = typer.Option(None, "--material", help="tile material (default mineral fibre)"),
    covered: str | None = typer.Option(
        None,
        "--covered",
        help="cells already covered, comma-separated (default: those of C-01..C-04 in the grid; '' for none)",
    ),
    first_tag: int = typer.Option(1, "--first-tag", min=0, help="AprilTag id of cell C-01"),
) -> None:
    """Write an IFC4 model of a suspended ceiling: storey, T-bars, a tile per cell with its material,
    dimensions and state, and the AprilTag beside each cell."""
    from hil.bim import CeilingDesign, write_ifc
    from hil.bim.design import (
        DEFAULT_COLS,
        DEFAULT_COVERED,
        DEFAULT_MATERIAL,
        DEFAULT_ORIGIN,
        DEFAULT_ROWS,
        cell_ids,
    )

    rows = rows if rows is not None else DEFAULT_ROWS
    cols = cols if cols is not None else DEFAULT_COLS
    if covered is None:  # the default room's covered row, as far as it lies in this grid
        done = tuple(c for c in DEFAULT_COVERED if c in cell_ids(rows, cols))
    else:
        done = tuple(c.strip() for c in covered.split(",") if c.strip())
    design = CeilingDesign(
        origin=origin if origin is not None else DEFAULT_ORIGIN,
        rows=rows,
        cols=cols,
        tile=tile,
        material=material if material is not None else DEFAULT_MATERIAL,
        covered=done,
        first_tag=first_tag,
    )
    write_ifc(design, out)
    n = design.rows * design.cols
    typer.echo(
        f"wrote {out}: {n} cells ({len(design.covered)} covered), tile {design.tile}, {design.material}"
    )


def cells(
    ifc: Path = typer.Argument(..., help="IFC file"),
    as_json: bool = typer.Option(False, "--json", help="print the cells as JSON"),
) -> None:
    """The ceiling cells of a building model: id, location, tile, material, tag and state."""
    from dataclasses import asdict

    from hil.bim import read_ifc

    model = read_ifc(ifc)
    if as_json:
        typer.echo(json.dumps([asdict(c) for c in model.cells], indent=1))
        return
    typer.echo(f"{'cell':<6} {'location (m)':<22} {'tile':<5} {'tag':>4}  {'state':<8} material")
    for c in model.cells:
        loc = "(" + ", ".join(f"{v:.4f}" for v in c.location) + ")"
        state = "covered" if c.covered else "open"
        typer.echo(f"{c.grid_id:<6} {loc:<22} {c.tile:<5} {c.tag_id:>4}  {state:<8} {c.material}")


def register(app: typer.Typer) -> None:
    """Add ``hil bim`` to the ``hil`` app."""
    command(bim_app, "make")(make)
    command(bim_app, "cells")(cells)
    app.add_typer(bim_app, name="bim")
