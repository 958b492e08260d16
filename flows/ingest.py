"""``ingest`` flow: pull the demonstrations the declared datasets need from the lake and ingest them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NONE

from flows._common import params_for
from hil import paths
from hil.config import Params


@task(cache_policy=NONE)  # lake I/O: each request is retried by the store (lake.retries), not the task
def pull_needed(params: Params, datasets: list[str] | None, bag_dir: str, lake_url: str | None) -> list[str]:
    """Download (verified by sha256) every demo that one of ``datasets`` may use."""
    from hil.federated import select_demos
    from hil.lake import store_from_params
    from hil.lake.catalog import all_demos, pull_demo

    store = store_from_params(params.lake, lake_url)
    everything = all_demos(store)
    needed = {
        r.demo_id: r
        for name in datasets or list(params.assemble.datasets)
        for r in select_demos(params, name, everything)
    }
    return [str(pull_demo(store, rec, Path(bag_dir))) for rec in needed.values()]


@task(cache_policy=NONE)
def ingest(bags: list[str], out: str, params: Params) -> dict[str, Any]:
    from hil.ingest import ingest_many

    p = params.ingest
    summary = ingest_many(
        [Path(b) for b in bags], Path(out), topic=p.topic, field=p.field, child_frame=p.child_frame
    )
    if not summary.ok:
        raise RuntimeError("ingest failed for: " + "; ".join(summary.errors.values()))
    return {"ingested": len(summary.results), "outputs": {k: str(v) for k, v in summary.outputs.items()}}


@flow(name="ingest")
def ingest_flow(
    params_path: str | None = None,
    overrides: list[str] | None = None,
    datasets: list[str] | None = None,
    out: str | None = None,
    lake_url: str | None = None,
) -> dict[str, Any]:
    """Pull the demos of ``datasets`` (default: every declared one) from the lake and ingest them to ``out``."""
    log = get_run_logger()
    params = params_for(params_path, overrides)
    out_dir = out or str(paths.ingested_dir())
    bags = pull_needed(params, datasets, str(Path(out_dir) / "bags"), lake_url)
    log.info("pulled %d demonstrations from the lake", len(bags))
    summary = ingest(bags, out_dir, params)
    log.info("ingested %d demonstrations into %s", summary["ingested"], out_dir)
    return summary
