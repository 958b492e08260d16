"""``hil demo``: record simulated demonstrations and calibration recordings as ROS bags."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, cast

import typer

from hil.cli._common import ParamsOpt, SetOpt, command, fail, get_params, user_errors

if TYPE_CHECKING:
    from hil.capture.bags import BagFormat

demo_app = typer.Typer(
    help="Simulated digital training environment: demonstrations and calibrations as bags."
)

_FORMAT_HELP = "bag format: ros1 (.bag file), ros2 (sqlite3 directory) or mcap (directory)"


def _check_format(fmt: str) -> BagFormat:
    from hil.capture.bags import FORMATS

    if fmt not in FORMATS:
        raise ValueError(f"--format must be one of {list(FORMATS)}, got {fmt!r}")
    return cast("BagFormat", fmt)  # FORMATS lists exactly the BagFormat values


def _write(write: Callable[[], Path]) -> Path:
    """Run one bag write; a *different* bag already at the target is a user error (exit 1)."""
    try:
        return write()
    except FileExistsError as e:
        fail(f"{e}; pass --overwrite to replace it")
        raise  # unreachable: fail() exits


def _state(existed: bool, overwrite: bool) -> str:
    if not existed:
        return ""
    return "  (replaced)" if overwrite else "  (unchanged: identical bag already there)"


@command(demo_app, "simulate")
def simulate(
    location: tuple[float, float, float] = typer.Option(
        ..., "--location", help="upper-left corner X Y Z of the first cell, world frame (m)"
    ),
    tile: str = typer.Option("2x2", "--tile", help="tile size: 2x2 or 1x1"),
    count: int = typer.Option(
        5, "--count", help="good demonstrations to write (the bags written, unless --poor)"
    ),
    seed: int = typer.Option(0, "--seed", help="set seed (each demo derives its own)"),
    fmt: str | None = typer.Option(None, "--format", help=_FORMAT_HELP + " (default: demos.format)"),
    out: Path = typer.Option(..., "--out", help="directory to write the bags to"),
    cells: int = typer.Option(1, "--cells", help="cells in a row to fill (multi-tile task)"),
    poor: int | None = typer.Option(
        None, "--poor", min=0, help="poor demonstrations (touching the grid) to write as well (default none)"
    ),
    poor_share: float | None = typer.Option(
        None, "--poor-share", help="or: poor demonstrations as a share of --count, rounded"
    ),
    site: str = typer.Option(
        "site-a", "--site", help="site name (also selects the room's tracker distortion)"
    ),
    demonstrator: str = typer.Option("worker-1", "--demonstrator", help="demonstrator name"),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="replace bags that exist with different content"
    ),
    params: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Simulate demonstrations of one task and write one bag each (noise/dtec from params ``demos``)."""
    p = get_params(params, overrides)
    with user_errors():
        from hil.capture.bags import bag_path, write_demo_bag
        from hil.capture.demonstrator import simulate_set
        from hil.task import Task

        bag_fmt = _check_format(fmt or p.demos.format)
        if poor is not None and poor_share is not None:
            raise typer.BadParameter("give --poor N or --poor-share S, not both")
        asked = "--poor" if poor is not None else "--poor-share" if poor_share is not None else None
        task = Task(location=location, tile=tile, n_cells=cells)
        demos = simulate_set(
            task,
            count,
            seed,
            poor_share or 0.0,  # none unless asked for
            p.demos.noise,
            p.demos.dtec,
            demonstrator=demonstrator,
            site=site,
            poor=poor,
        )
        n_samples = 0
        for d in demos:
            index = cast(int, d.meta["index"])  # simulate_set numbers its demos (meta values are `object`)
            target = bag_path(out / f"{site}_{demonstrator}_{tile}_s{seed}_{int(index):03d}", bag_fmt)
            existed = target.exists()
            path = _write(lambda d=d, target=target: write_demo_bag(d, target, bag_fmt, overwrite=overwrite))  # type: ignore[misc]
            n_samples += int(d.recorded.sum())
            seq = " ".join(n for _, n in d.primitives)
            typer.echo(
                f"{path}  {d.duration:5.1f} s  {int(d.recorded.sum())} poses  "
                f"collision={'yes' if d.collision.any() else 'no'}  [{seq}]{_state(existed, overwrite)}"
            )
        n_poor = sum(d.poor for d in demos)
        poor_part = f"{n_poor} poor, asked for with {asked}" if asked else "no poor ones: ask with --poor N"
        typer.echo(
            f"wrote {len(demos)} {bag_fmt} bags ({len(demos) - n_poor} good, {poor_part}; "
            f"{n_samples} pose samples) to {out}"
        )


@command(demo_app, "calibration")
def calibration(
    location: tuple[float, float, float] | None = typer.Option(
        None,
        "--location",
        help="upper-left corner X Y Z of the calibration cell (default: the site's calibration location)",
    ),
    seed: int | None = typer.Option(None, "--seed", help="seed (default: demos.calibration.seed)"),
    out: Path = typer.Option(..., "--out", help="directory to write the bag to"),
    readings: int | None = typer.Option(None, "--readings", help="readings over the 5 holds"),
    fmt: str | None = typer.Option(None, "--format", help=_FORMAT_HELP + " (default: demos.format)"),
    tile: str | None = typer.Option(
        None, "--tile", help="grid of this tile size (default: demos.calibration)"
    ),
    site: str | None = typer.Option(
        None,
        "--site",
        help="site name, selects the room's tracker distortion (default: the first site of demos.sets)",
    ),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="replace a bag that exists with different content"
    ),
    params: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Simulate a calibration recording (tracker in a jig at 4 corners + centre) and write it as a bag."""
    p = get_params(params, overrides)
    c = p.demos.calibration
    with user_errors():
        from hil.capture.bags import bag_path, write_calibration_bag
        from hil.capture.calibration_sim import simulate_calibration
        from hil.task import Task

        bag_fmt = _check_format(fmt or p.demos.format)
        if site is None and not p.demos.sites():
            raise ValueError("demos.sets is empty: pass --site")
        where = site or p.demos.sites()[0]
        task = Task(location=location or p.demos.calibration_location(where), tile=tile or c.tile)
        s = c.seed if seed is None else seed
        rec = simulate_calibration(
            task,
            readings=c.readings if readings is None else readings,
            seed=s,
            noise=p.demos.noise,
            dtec=p.demos.dtec,
            outlier_rate=c.outlier_rate,
            hold_rotation_deg=c.hold_rotation_deg,
            site=where,
        )
        target = bag_path(out / f"calibration_{where}_{task.tile}_s{s}", bag_fmt)
        existed = target.exists()
        path = _write(lambda: write_calibration_bag(rec, target, bag_fmt, overwrite=overwrite))
        typer.echo(
            f"{path}  {len(rec.t)} readings over {len(rec.holds)} holds, {int(rec.outlier.sum())} outliers"
            f"{_state(existed, overwrite)}"
        )
        typer.echo(f"wrote 1 {bag_fmt} calibration bag to {out}")


def register(app: typer.Typer) -> None:
    """Add the ``demo`` command group to the ``hil`` app."""
    app.add_typer(demo_app, name="demo")
