"""``hil ingest BAG... --out DIR``: bags -> canonical trajectory table, demo metadata, quality report."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, cast

import typer

from hil.cli._common import ParamsOpt, SetOpt, command, echo_err, fail, get_params, user_errors
from hil.config import Params

if TYPE_CHECKING:
    from hil.ingest import IngestSummary


def ingest(
    bags: list[Path] | None = typer.Argument(
        None, help="ROS1 .bag files, ROS2 bag directories, .db3 or .mcap files"
    ),
    from_lake: bool = typer.Option(
        False, "--from-lake", help="pull the demos the declared datasets need from the lake, then ingest them"
    ),
    dataset: list[str] | None = typer.Option(None, "--dataset", help="with --from-lake: only these datasets"),
    lake: str | None = typer.Option(None, "--lake", help="with --from-lake: lake URL (default lake.url)"),
    out: Path | None = typer.Option(None, "--out", help="output directory (default: data/ingested)"),
    topic: str | None = typer.Option(
        None, "--topic", help="pose topic (default: /dtec/tile/pose, else the busiest)"
    ),
    field: str | None = typer.Option(None, "--field", help="dotted path to the pose in a custom message"),
    child_frame: str | None = typer.Option(
        None, "--child-frame", help="TF child frame (default: the most frequent)"
    ),
    as_json: bool = typer.Option(False, "--json", help="print the quality report as JSON on stdout"),
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Ingest pose bags; one line per file; exit 1 if any file failed (the good ones are still written)."""
    from hil import paths
    from hil.ingest import quality_dict

    params = get_params(params_path, overrides)
    out_dir = out if out is not None else paths.ingested_dir()
    if from_lake:
        _ingest_from_lake(params, dataset, out_dir, lake)
        return
    if not bags:
        fail("give BAG paths, or --from-lake", code=2)
    with user_errors():
        from flows.ingest import ingest_bags_flow

        # The flow returns ingest_many's summary; it is declared `-> Any` (a flow's return annotation
        # must resolve at runtime, and hil.ingest is imported lazily), which Prefect's overloads type as None.
        summary = cast(
            "IngestSummary",
            ingest_bags_flow(
                bags=[str(b) for b in bags or []],
                out=str(out_dir),
                topic=topic,
                field=field,
                child_frame=child_frame,
                params=params,
            ),
        )
    # Results go to stdout (with --json: only the JSON document), errors always to stderr.
    say = echo_err if as_json else typer.echo
    for rep in summary.reports:
        if rep["ok"]:
            rate = f"{rep['rate_hz']:.1f} Hz" if rep["rate_hz"] else "unknown rate"
            extra = f", child frame {rep['child_frame']}" if rep.get("child_frame") else ""
            extra += ", position only" if rep["position_only"] else ""
            say(
                f"ok: {rep['source']}: {rep['n_samples']} samples from {rep['topic']} at {rate} "
                f"({rep['time_source']} time{extra}){_dropped(rep)}"
            )
        else:
            echo_err(f"error: {rep['error']}")
    if summary.outputs:
        say(f"wrote {', '.join(str(p) for p in summary.outputs.values())}")
    else:
        echo_err(f"error: nothing written to {out_dir}: no file ingested")
    if as_json:
        typer.echo(json.dumps(quality_dict(summary), indent=2))
    if not summary.ok:
        raise typer.Exit(1)


def _dropped(rep: dict[str, object]) -> str:
    """``"; dropped 3 (2 NaN/inf, 1 duplicated stamps)"`` for a report that dropped samples, else ``""``."""
    kinds = {
        "nan_rows": "NaN/inf",
        "zero_poses": "all-zero",
        "zero_quaternions": "zero quaternion",
        "duplicated": "duplicated stamp",
    }
    parts = [f"{int(rep[k])} {name}" for k, name in kinds.items() if int(rep.get(k) or 0)]  # type: ignore[call-overload]
    if not parts:
        return ""
    total = sum(int(rep.get(k) or 0) for k in kinds)  # type: ignore[call-overload]
    return f"; dropped {total} ({', '.join(parts)})"


def _ingest_from_lake(params: Params, datasets: list[str] | None, out_dir: Path, lake: str | None) -> None:
    """The DVC/pipeline ``ingest`` stage: the Prefect flow pulls (verified) and ingests."""
    from flows.ingest import ingest_flow

    with user_errors():
        summary = ingest_flow(params=params, datasets=datasets, out=str(out_dir), lake_url=lake)
    typer.echo(json.dumps(summary, indent=2))


def register(app: typer.Typer) -> None:
    """Add the ``ingest`` command to the ``hil`` app."""
    command(app, "ingest")(ingest)
