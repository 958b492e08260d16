"""Serve every stage flow and the pipeline as Prefect deployments, so a person can start any of
them, with parameters, from the Prefect UI (``prefect server start``, then ``hil serve``)."""

from __future__ import annotations

from prefect import serve

from flows.assemble import assemble_flow
from flows.calibrate import calibrate_flow
from flows.demos import demos_flow
from flows.execute import execute_flow
from flows.ingest import ingest_flow
from flows.pipeline import pipeline_flow
from flows.report import report_flow
from flows.train import train_flow

FLOWS = {
    "pipeline": pipeline_flow,
    "demos": demos_flow,
    "ingest": ingest_flow,
    "calibrate": calibrate_flow,
    "assemble": assemble_flow,
    "train": train_flow,
    "execute": execute_flow,
    "report": report_flow,
}


def serve_all(limit: int | None = None) -> None:
    """Block serving one deployment per flow, named ``<flow>/hil``; Ctrl-C (or SIGTERM) stops it."""
    deployments = [f.to_deployment(name="hil", tags=["hil"], description=f.__doc__) for f in FLOWS.values()]
    serve(*deployments, limit=limit, print_starting_message=True)
