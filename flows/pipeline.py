"""The whole pipeline as one flow of subflows: demos -> ingest -> calibrate -> assemble -> train ->
execute -> report. Parameters come from ``params.yaml``; ``overrides`` (``["train.epochs=100"]``)
change any of them for this run. Every stage writes the same files as its ``hil <stage>`` command
and DVC stage, so a run here and ``dvc repro`` produce the same layout."""

from __future__ import annotations

from typing import Any

from prefect import flow, get_run_logger

from flows._common import params_for
from flows.assemble import assemble_flow
from flows.calibrate import calibrate_flow
from flows.demos import demos_flow
from flows.execute import execute_flow
from flows.ingest import ingest_flow
from flows.report import report_flow
from flows.train import train_flow


@flow(name="pipeline")
def pipeline_flow(
    params_path: str | None = None, overrides: list[str] | None = None, lake_url: str | None = None
) -> dict[str, Any]:
    """Run every stage in order on the embedded defaults (local lake, local MLflow, no server)."""
    log = get_run_logger()
    params_for(params_path, overrides)  # fail on bad params before any stage runs
    common = {"params_path": params_path, "overrides": overrides}
    out: dict[str, Any] = {}
    out["demos"] = demos_flow(**common, lake_url=lake_url)
    out["ingest"] = ingest_flow(**common, lake_url=lake_url)
    out["calibrate"] = calibrate_flow(**common, bags=[out["demos"]["calibration"]], lake_url=lake_url)
    out["assemble"] = assemble_flow(**common, lake_url=lake_url)
    out["train"] = train_flow(**common, lake_url=lake_url)
    out["execute"] = execute_flow(**common)
    out["report"] = report_flow()
    log.info("pipeline done: report at %s", out["report"])
    return out
