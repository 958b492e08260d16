"""``report`` flow: render ``reports/index.html`` from the stage outputs (files only: it runs no model)."""

from __future__ import annotations

from prefect import flow, get_run_logger

from flows._common import resolve_params
from hil.config import Params


@flow(name="report")
def report_flow(
    out: str | None = None, params: Params | None = None, overrides: list[str] | None = None
) -> str:
    """Write the HTML report (tables beside the paper's numbers, plots, every task's trial in 3-D and
    on video, failed trials). ``params``: the run's; the replays and videos read the arm the trials
    ran on, these fields of ``execute.robot`` only (its IK settings change no picture)."""
    from pathlib import Path

    from hil.config import RobotParams
    from hil.report import write_report

    params = resolve_params(params, overrides)
    robot = RobotParams(
        urdf=params.execute.robot.urdf,
        base=params.execute.robot.base,
        base_yaw_deg=params.execute.robot.base_yaw_deg,
        tool_frame=params.execute.robot.tool_frame,
        tcp_offset_m=params.execute.robot.tcp_offset_m,
        joint_force_nm=params.execute.robot.joint_force_nm,
    )
    page = write_report(Path(out) if out else None, robot=robot)
    get_run_logger().info("report written to %s", page)
    return str(page)
