"""``hil view``: an executed trial in 3-D, in the browser (one offline meshcat page, no server)."""

from __future__ import annotations

from pathlib import Path

import typer

from hil.cli._common import ParamsOpt, SetOpt, command, get_params


def view(
    run_dir: Path = typer.Argument(..., help="the --out directory of a `hil execute` run"),
    trial: int | None = typer.Option(
        None, "--trial", min=0, help="trial to show (default: the first successful)"
    ),
    out: Path | None = typer.Option(
        None, "--out", help="HTML file to write (default: a file under the system's temp dir, hil-view/)"
    ),
    open_page: bool = typer.Option(True, "--open/--no-open", help="open the page in the web browser"),
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Write a trial's 3-D replay (the KR120, the grid, the stand, the tile and the tool path, with
    play/scrub controls) as one self-contained HTML file and open it (docs/usage.md, See it)."""
    from hil.report.replay import write_replay

    params = get_params(params_path, overrides)
    replay = write_replay(
        run_dir, out if out is not None else default_page(run_dir), trial, params.execute.robot
    )
    state = "succeeded" if replay.success else "failed"
    typer.echo(
        f"wrote {replay.path}: trial {replay.trial} ({state}), {replay.keyframes} keyframes over "
        f"{replay.duration_s:.2f} s, {replay.bytes / 1e6:.1f} MB"
    )
    if open_page:
        import webbrowser

        webbrowser.open(replay.path.resolve().as_uri())


def default_page(run_dir: Path) -> Path:
    """Where ``hil view`` writes without ``--out``: ``<temp dir>/hil-view/<run>-<8 hex>.html``, one
    file per run directory. Never inside the run: a run under ``data/eval/`` is a DVC output, and a
    file added there would make the execute stage look changed."""
    import hashlib
    import tempfile

    key = hashlib.sha256(str(Path(run_dir).resolve()).encode()).hexdigest()[:8]
    return Path(tempfile.gettempdir()) / "hil-view" / f"{Path(run_dir).resolve().name}-{key}.html"


def register(app: typer.Typer) -> None:
    """Add ``hil view`` to the ``hil`` app."""
    command(app, "view")(view)
