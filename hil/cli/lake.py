"""``hil lake push|ls|pull|check|repair|reindex``: the demonstration lake from the command line.

Every command takes ``--lake URL`` (default ``$HIL_LAKE_URL``, else params ``lake.url``), ``--params``
and ``--set``. The S3 endpoint comes from ``$AWS_ENDPOINT_URL`` or ``lake.endpoint_url``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from hil.cli._common import ParamsOpt, SetOpt, command, echo_err, fail, get_params, user_errors

if TYPE_CHECKING:
    from hil.config import LakeParams
    from hil.lake.records import DemoRecord
    from hil.lake.store import ObjectStore

lake_app = typer.Typer(
    help="The demonstration lake: push bags, list, pull, check data sufficiency.", no_args_is_help=True
)

LakeOpt = typer.Option(
    None,
    "--lake",
    help="lake URL: s3://bucket/prefix, file:///dir or a path (default: $HIL_LAKE_URL or lake.url)",
)
TileOpt = typer.Option(None, "--tile", help="only demos of this tile size (1x1, 2x2)")
NearOpt = typer.Option(None, "--near", help="only demos whose task location is near X Y Z (world, m)")
RadiusOpt = typer.Option(None, "--radius", help="radius for --near in metres (default: lake.near_radius_m)")
SiteOpt = typer.Option(None, "--site", help="only demos from this site")
DemonstratorOpt = typer.Option(None, "--demonstrator", help="only demos by this demonstrator")


@contextmanager
def _errors() -> Iterator[None]:
    """``user_errors`` plus lake/storage failures: one line naming the cause, exit 1."""
    from hil.lake.store import LakeError

    with user_errors():
        try:
            yield
        except LakeError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(1) from None


def _open(
    params_path: Path | None, overrides: list[str] | None, lake: str | None
) -> tuple[LakeParams, ObjectStore]:
    from hil.lake.store import store_from_params

    params = get_params(params_path, overrides).lake
    with _errors():
        store = store_from_params(params, lake)
    return params, store


def _near(near: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
    return None if near is None else (float(near[0]), float(near[1]), float(near[2]))


def _fmt_loc(rec: DemoRecord) -> str:
    return "-" if rec.location is None else "({:.3f}, {:.3f}, {:.3f})".format(*rec.location)


def _print_table(records: list[DemoRecord]) -> None:
    header = f"{'demo_id':<14}{'kind':<6}{'tile':<6}{'location (m)':<26}{'site':<12}{'demonstrator':<14}{'MB':>8}  source"
    typer.echo(header)
    for r in records:
        typer.echo(
            f"{r.demo_id[:12]:<14}{r.kind:<6}{r.tile or '-':<6}{_fmt_loc(r):<26}{r.site or '-':<12}"
            f"{r.demonstrator or '-':<14}{r.size / 1e6:>8.2f}  {r.source}"
        )


@command(lake_app, "push")
def push(
    bags: list[Path] = typer.Argument(..., help="ROS1 .bag files, ROS2 bag directories, .db3 or .mcap files"),
    site: str | None = typer.Option(None, "--site", help="site name (default: from the bag's /dtec/task)"),
    demonstrator: str | None = typer.Option(
        None, "--demonstrator", help="demonstrator (default: from the bag)"
    ),
    lake: str | None = LakeOpt,
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Upload bags (write-once, by content hash; lake.workers at once); exit 1 if any bag failed (the
    others are still pushed)."""
    from hil.lake.push import INDEX_CHUNK, push_bags

    params, store = _open(params_path, overrides, lake)

    def progress(n: int, total: int) -> None:
        if total > INDEX_CHUNK:
            echo_err(f"pushed {n}/{total}")

    with _errors():
        done, errors = push_bags(
            store, bags, site=site, demonstrator=demonstrator, workers=params.workers, progress=progress
        )
    for path, res in done:
        state = "pushed" if res.created else "already in lake"
        typer.echo(f"{state}: {path} -> {res.demo_id[:12]}")
        for key in res.repaired:
            typer.echo(f"repaired: {key} (was damaged or missing; uploaded again from {path})")
    for path, msg in errors:
        echo_err(f"error: {path}: {msg}" if str(path) not in msg else f"error: {msg}")
    typer.echo(
        f"{sum(r.created for _, r in done)} pushed, {sum(not r.created for _, r in done)} already in lake, "
        f"{sum(bool(r.repaired) for _, r in done)} repaired, {len(errors)} failed -> {store.url}"
    )
    if errors:
        raise typer.Exit(1)


@command(lake_app, "ls")
def ls(
    tile: str | None = TileOpt,
    near: tuple[float, float, float] | None = NearOpt,
    radius: float | None = RadiusOpt,
    site: str | None = SiteOpt,
    demonstrator: str | None = DemonstratorOpt,
    as_json: bool = typer.Option(False, "--json", help="print the metadata records as a JSON list"),
    lake: str | None = LakeOpt,
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """List demos (optionally only those similar to a task: same tile, location within a radius)."""
    from hil.lake.catalog import list_demos

    params, store = _open(params_path, overrides, lake)
    with _errors():
        recs = list_demos(
            store,
            tile=tile,
            near=_near(near),
            radius=radius if radius is not None else params.near_radius_m,
            site=site,
            demonstrator=demonstrator,
            workers=params.workers,
        )
    if as_json:
        typer.echo(json.dumps([r.to_json() for r in recs], indent=1))
        return
    _print_table(recs)
    typer.echo(f"{len(recs)} demos in {store.url}")


@command(lake_app, "pull")
def pull_cmd(
    out: Path = typer.Option(
        ..., "--out", help="directory to write <demo_id>.bag | <demo_id>/ and <demo_id>.json"
    ),
    tile: str | None = TileOpt,
    near: tuple[float, float, float] | None = NearOpt,
    radius: float | None = RadiusOpt,
    site: str | None = SiteOpt,
    demonstrator: str | None = DemonstratorOpt,
    ids: list[str] | None = typer.Option(None, "--id", help="only this demo id (or id prefix); repeatable"),
    lake: str | None = LakeOpt,
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Download matching demos, verifying every file's sha256; exit 1 if any object was corrupt or missing."""
    from hil.lake.pull import PullError, pull
    from hil.lake.records import DemoQuery

    params, store = _open(params_path, overrides, lake)
    with _errors():
        q = DemoQuery(
            tile=tile,
            near=_near(near),
            radius=radius if radius is not None else params.near_radius_m,
            site=site,
            demonstrator=demonstrator,
            demo_ids=tuple(ids or ()),
        )
        try:
            got = pull(store, out, q, workers=params.workers)
        except PullError as e:
            for p in e.pulled:
                typer.echo(f"pulled: {p}")
            for msg in e.errors:
                echo_err(f"error: {msg}")
            typer.echo(f"{len(e.pulled)} pulled, {len(e.errors)} refused -> {out}")
            raise typer.Exit(1) from None
    for p in got:
        typer.echo(f"pulled: {p}")
    typer.echo(f"{len(got)} demos pulled from {store.url} -> {out}")


@command(lake_app, "check")
def check(
    location: tuple[float, float, float] | None = typer.Option(
        None, "--location", help="task cell location X Y Z (world, m): is there enough data for it?"
    ),
    tile: str | None = typer.Option(None, "--tile", help="tile size of the task (1x1, 2x2)"),
    min_demos: int | None = typer.Option(None, "--min-demos", help="demos needed (default: lake.min_demos)"),
    radius: float | None = RadiusOpt,
    deep: bool = typer.Option(
        False, "--deep", help="read and verify every object of the lake instead (exit 1 if anything is wrong)"
    ),
    as_json: bool = typer.Option(False, "--json", help="print the answer as JSON"),
    lake: str | None = LakeOpt,
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Is there enough related data for a task (--location, --tile; exit 0 either way)? With --deep:
    is every object of the lake sound (metadata, bags and their sha256, knowledge, calibrations)?"""
    from hil.lake.catalog import check_sufficiency
    from hil.task import tile_spec

    params, store = _open(params_path, overrides, lake)
    if deep:
        if location is not None or tile is not None:
            fail("--deep checks the whole lake; it takes no --location or --tile", code=2)
        _deep(store, params.workers, as_json)
        return
    if location is None or tile is None:
        fail("give --location X Y Z and --tile (a task to check data for), or --deep", code=2)
        return
    with _errors():
        tile_spec(tile)
        need = min_demos if min_demos is not None else params.min_demos
        r = radius if radius is not None else params.near_radius_m
        s = check_sufficiency(store, [float(v) for v in location], tile, need, r, workers=params.workers)
    if as_json:
        typer.echo(
            json.dumps({"lake": store.url, "location": list(location), "tile": tile, **s.to_json()}, indent=1)
        )
        return
    where = "({:.3f}, {:.3f}, {:.3f})".format(*location)
    if s.enough:
        typer.echo(f"ENOUGH: {s.have} related demos ({tile} within {r} m of {where}), {need} needed")
    else:
        typer.echo(
            f"NOT ENOUGH: {s.have} related demos ({tile} within {r} m of {where}), {need} needed: "
            f"record {s.need_more} more"
        )


def _deep(store: ObjectStore, workers: int, as_json: bool) -> None:
    from hil.lake.integrity import deep_check

    report = deep_check(store, workers)
    summary = (
        f"{report.checked} objects verified ({report.demos} demos, {report.models} models, "
        f"{report.calibrations} calibrations), {len(report.findings)} problems in {store.url}"
    )
    if as_json:
        typer.echo(json.dumps(report.to_json(), indent=1))
    else:
        for f in report.findings:
            echo_err(f.line())
        if report.ok:
            typer.echo(f"OK: {summary}")
    if not report.ok:
        fail(f"lake damaged: {summary} (`hil lake repair` fixes what local copies can)")


@command(lake_app, "repair")
def repair_cmd(
    sources: list[Path] | None = typer.Argument(
        None,
        help="local copies to repair from: bags, policy directories, or directories holding them "
        "(default: data/incoming, data/ingested/bags, data/models)",
    ),
    as_json: bool = typer.Option(False, "--json", help="print the report as JSON"),
    lake: str | None = LakeOpt,
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Verify every object (as check --deep) and re-upload what local copies can fix: damaged or
    missing bags, unreadable metadata, damaged knowledge; exit 1 if anything is left unrepaired."""
    from hil import paths
    from hil.lake.integrity import repair

    params, store = _open(params_path, overrides, lake)
    given = list(sources or [paths.incoming_dir(), paths.ingested_dir() / "bags", paths.models_dir()])
    missing = [str(p) for p in sources or [] if not p.exists()]
    if missing:
        fail(f"no such local copies {missing}", code=2)
    with _errors():
        report = repair(store, given, params.workers)
    if as_json:
        typer.echo(json.dumps(report.to_json(), indent=1))
    else:
        for key, src in report.repaired.items():
            typer.echo(f"repaired: {key} from {src}")
        for f in report.unrepaired:
            echo_err(f"not repaired (no local copy): {f.line()}")
    summary = (
        f"{len(report.before.findings)} problems found, {len(report.repaired)} repaired, "
        f"{len(report.unrepaired)} left in {store.url}"
    )
    if report.ok:
        if not as_json:
            typer.echo(summary)
        return
    fail(f"lake not fully repaired: {summary}")


@command(lake_app, "reindex")
def reindex_cmd(
    lake: str | None = LakeOpt,
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Rebuild the catalog index (catalog/) from the demos' metadata JSON, the source of truth: after
    a warning that the index is missing or corrupt, or a `check --deep` finding about it."""
    from hil.lake import index
    from hil.lake.catalog import json_records

    params, store = _open(params_path, overrides, lake)
    with _errors():
        counted: list[int] = []

        def load() -> list[DemoRecord]:
            recs = json_records(store, workers=params.workers)
            counted.append(len(recs))
            return recs

        gen = index.reindex(store, load)
    typer.echo(f"reindexed {counted[-1]} demos -> {store.url} (index generation {gen})")


def register(app: typer.Typer) -> None:
    """Add the ``lake`` command group to the ``hil`` app."""
    app.add_typer(lake_app, name="lake")
