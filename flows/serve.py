"""Serve every stage flow and the pipeline as Prefect deployments, so a person can start any of
them, with parameters, from the Prefect UI (``prefect server start``, then ``hil serve``)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, cast

from prefect import Flow, serve

from flows.assemble import assemble_flow
from flows.calibrate import calibrate_bags_flow, calibrate_flow
from flows.demos import demos_flow
from flows.execute import execute_flow, execute_task_flow
from flows.ingest import ingest_bags_flow, ingest_flow
from flows.pipeline import pipeline_flow
from flows.report import report_flow
from flows.task import task_flow
from flows.train import train_flow

if TYPE_CHECKING:
    from prefect.deployments.runner import RunnerDeployment

FLOWS: dict[str, Flow[..., Any]] = {
    "pipeline": pipeline_flow,
    "demos": demos_flow,
    "ingest": ingest_flow,
    "calibrate": calibrate_flow,
    "assemble": assemble_flow,
    "train": train_flow,
    "execute": execute_flow,
    "report": report_flow,
    "task": task_flow,
    "ingest-bags": ingest_bags_flow,
    "calibrate-bags": calibrate_bags_flow,
    "execute-task": execute_task_flow,
}


def serve_all(limit: int | None = None) -> None:
    """Block serving one deployment per flow, named ``<flow>/hil``; Ctrl-C (or SIGTERM) stops it."""
    # Called outside an event loop, to_deployment returns the deployment itself; Prefect's async_dispatch
    # types every such method as "the result or a coroutine of it".
    deployments = [
        cast("RunnerDeployment", f.to_deployment(name="hil", tags=["hil"], description=f.__doc__))
        for f in FLOWS.values()
    ]
    serve(*deployments, limit=limit, print_starting_message=True)
