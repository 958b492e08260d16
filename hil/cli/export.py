"""``hil export``: executed motions out of the simulator, for a robot controller or a ROS tool, and
assembled datasets for robot-learning tools (LeRobot, robomimic)."""

from __future__ import annotations

from pathlib import Path

import typer

from hil.cli._common import ParamsOpt, SetOpt, command, get_params

export_app = typer.Typer(
    help="Hand executed motions to a robot or a ROS tool, datasets to robot-learning tools.",
    no_args_is_help=True,
)


def trajectory(
    run_dir: Path = typer.Argument(..., help="the --out directory of a `hil execute` run"),
    trial: int | None = typer.Option(
        None, "--trial", min=0, help="trial to export (default: the first successful)"
    ),
    fmt: str = typer.Option("ros2", "--format", help="ros1 (a .bag file), ros2 (a bag directory) or csv"),
    out: Path = typer.Option(..., "--out", help="file (ros1, csv) or directory (ros2) to write"),
    params_path: Path | None = ParamsOpt,
    overrides: list[str] | None = SetOpt,
) -> None:
    """Write a trial's executed joint trajectory: trajectory_msgs/JointTrajectory and the tool path
    as nav_msgs/Path in a bag, or one CSV row per waypoint (docs/usage.md, Hand it to a robot)."""
    from hil.robot.export import EXPORT_FORMATS, load_motion, tool_path, write_bag, write_csv

    if fmt not in EXPORT_FORMATS:
        raise typer.BadParameter(f"--format must be one of {list(EXPORT_FORMATS)}, got {fmt!r}")
    params = get_params(params_path, overrides)
    motion = load_motion(run_dir, trial)
    tcp = tool_path(motion, params.execute.robot)
    path = write_csv(motion, out, tcp) if fmt == "csv" else write_bag(motion, out, fmt, tcp)  # type: ignore[arg-type]
    state = "succeeded" if motion.success else "failed"
    typer.echo(
        f"wrote {path}: trial {motion.trial} ({state}), {len(motion.t)} waypoints over {motion.t[-1]:.2f} s"
    )


def dataset(
    name: str = typer.Argument(..., help="the dataset: a directory of --datasets, e.g. D3"),
    fmt: str = typer.Option(
        "lerobot", "--format", help="lerobot (a LeRobot v3.0 directory) or robomimic (one HDF5 file)"
    ),
    out: Path = typer.Option(
        ...,
        "--out",
        help="directory (lerobot) or file (robomimic; .hdf5 added unless it ends in .hdf5 or .h5) "
        "to write; must not exist or be empty",
    ),
    datasets: Path | None = typer.Option(
        None, "--datasets", help="where the assembled datasets are (default: data/datasets)"
    ),
) -> None:
    """Write an assembled dataset for robot-learning tools: one episode per demonstration, the tile's
    pose as observation and action, the motion primitive as each frame's task (docs/usage.md,
    Export datasets)."""
    from hil import paths
    from hil.federated.exports import DATASET_FORMATS, export_dataset

    if fmt not in DATASET_FORMATS:
        raise typer.BadParameter(f"--format must be one of {list(DATASET_FORMATS)}, got {fmt!r}")
    summary = export_dataset(datasets if datasets is not None else paths.datasets_dir(), name, fmt, out)
    typer.echo(summary.line())


def register(app: typer.Typer) -> None:
    """Add ``hil export`` to the ``hil`` app."""
    command(export_app, "trajectory")(trajectory)
    command(export_app, "dataset")(dataset)
    app.add_typer(export_app, name="export")
