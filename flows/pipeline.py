"""The whole pipeline as one flow of subflows: demos -> ingest -> calibrate -> assemble -> train ->
execute -> report. Params are parsed once (``params.yaml`` with ``overrides`` such as
``["train.epochs=100"]``) and handed to every stage typed. Every stage writes the same files as its
``hil <stage>`` command and DVC stage, so a run here and ``dvc repro`` produce the same layout."""

from __future__ import annotations

import time
from typing import Any

from prefect import flow, get_run_logger

from flows._common import resolve_params
from flows.assemble import assemble_flow
from flows.calibrate import calibrate_flow
from flows.demos import demos_flow
from flows.execute import execute_flow
from flows.ingest import ingest_flow
from flows.report import report_flow
from flows.train import train_flow
from hil.config import Params


@flow(name="pipeline")
def pipeline_flow(
    params: Params | None = None, overrides: list[str] | None = None, lake_url: str | None = None
) -> dict[str, Any]:
    """Run every stage in order on the embedded defaults (local lake, local MLflow, no server)."""
    log = get_run_logger()
    params = resolve_params(params, overrides)
    out: dict[str, Any] = {}
    timings: dict[str, float] = {}

    def stage(name: str, fn: Any, **kw: Any) -> Any:
        t0 = time.perf_counter()
        out[name] = fn(**kw)
        timings[name] = time.perf_counter() - t0
        log.info("stage %s done in %.1f s", name, timings[name])
        return out[name]

    demos = stage("demos", demos_flow, params=params, lake_url=lake_url)
    stage("ingest", ingest_flow, params=params, lake_url=lake_url)
    stage("calibrate", calibrate_flow, params=params, sites=list(demos["calibrations"]), lake_url=lake_url)
    stage("assemble", assemble_flow, params=params, lake_url=lake_url)
    stage("train", train_flow, params=params, lake_url=lake_url)
    stage("execute", execute_flow, params=params)
    stage("report", report_flow, params=params)
    out["timings_s"] = timings
    log.info("pipeline done: report at %s", out["report"])
    return out
