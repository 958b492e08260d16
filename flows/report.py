"""``report`` flow: render ``reports/index.html`` from the stage outputs (files only: it runs no model)."""

from __future__ import annotations

from prefect import flow, get_run_logger

from hil.env import setup_environment


@flow(name="report")
def report_flow(out: str | None = None) -> str:
    """Write the HTML report (tables beside the paper's numbers, plots, failed trials)."""
    from pathlib import Path

    from hil.report import write_report

    setup_environment()
    page = write_report(Path(out) if out else None)
    get_run_logger().info("report written to %s", page)
    return str(page)
