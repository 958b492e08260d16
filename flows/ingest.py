"""``ingest`` flows: bags -> the canonical trajectory table, demo metadata and quality report.

- :func:`ingest_flow`: the DVC stage, pulling (verified) every demonstration the declared datasets
  may use from the lake, then ingesting them.
- :func:`ingest_bags_flow`: given bags.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NONE

from flows._common import iter_tasks, resolve_params, task_runner
from hil.config import (
    AssembleConfig,
    AssembleParams,
    DemoSets,
    IngestParams,
    LakeParams,
    Params,
    RuntimeParams,
)

if TYPE_CHECKING:
    from hil.ingest import IngestSummary


@task(cache_policy=NONE)  # lake I/O: each request is retried by the store (lake.retries), not the task
def pull_needed(
    selection: AssembleConfig, lake: LakeParams, datasets: list[str], bag_dir: str, lake_url: str | None
) -> list[str]:
    """Download (verified by sha256) every demo that one of ``datasets`` may use."""
    from hil.federated import select_demos
    from hil.lake import store_from_params
    from hil.lake.catalog import all_demos
    from hil.lake.pull import pull_demo

    store = store_from_params(lake, lake_url)
    everything = all_demos(store)
    needed = {r.demo_id: r for name in datasets for r in select_demos(selection, name, everything)}
    return [str(pull_demo(store, rec, Path(bag_dir))) for rec in needed.values()]


@task(cache_policy=NONE)
def ingest_bag_task(job: tuple[str, IngestParams]) -> Any:
    """One bag: its ingested table and metadata, or the reason it could not be read."""
    from hil.ingest import ingest_one

    bag, cfg = job
    return ingest_one(Path(bag), topic=cfg.topic, field=cfg.field, child_frame=cfg.child_frame)


def ingest(bags: list[str], out: str, cfg: IngestParams, runtime: RuntimeParams) -> IngestSummary:
    """Ingest the bags into ``out``, one task per bag on the task runner ``runtime`` names (an error
    names every bad file; the good ones are still written)."""
    from hil.ingest import write_ingested

    if len(bags) < 2:  # one bag: here, not worth starting a worker
        runtime = runtime.model_copy(update={"task_runner": "local", "workers": 1})
    with task_runner(runtime) as runner:
        # Each table is written as it comes back, so memory holds a row group, not the whole ingest.
        outcomes = iter_tasks(runner, ingest_bag_task, [(b, cfg) for b in bags], [Path(b).name for b in bags])
        return write_ingested([Path(b) for b in bags], outcomes, Path(out))


@flow(name="ingest")
def ingest_flow(
    params: Params | None = None,
    overrides: list[str] | None = None,
    datasets: list[str] | None = None,
    out: str | None = None,
    lake_url: str | None = None,
) -> dict[str, Any]:
    """Pull the demos of ``datasets`` (default: every declared one) from the lake and ingest them to ``out``."""
    from hil import paths

    log = get_run_logger()
    params = resolve_params(params, overrides)
    out_dir = out or str(paths.ingested_dir())
    # Only what names a dataset's demos: its queries and named sets.
    selection = AssembleConfig(
        assemble=AssembleParams(datasets=params.assemble.datasets, set_radius_m=params.assemble.set_radius_m),
        demos=DemoSets(sets=params.demos.sets),
    )
    names = list(datasets or params.assemble.datasets)
    bags = pull_needed(selection, params.lake, names, str(Path(out_dir) / "bags"), lake_url)
    log.info("pulled %d demonstrations from the lake", len(bags))
    summary = ingest(bags, out_dir, params.ingest, params.runtime)
    if not summary.ok:
        raise ValueError("ingest failed for: " + "; ".join(summary.errors.values()))
    log.info("ingested %d demonstrations into %s", len(summary.demos), out_dir)
    return {"ingested": len(summary.demos), "outputs": {k: str(v) for k, v in summary.outputs.items()}}


@flow(name="ingest-bags")
def ingest_bags_flow(
    bags: list[str],
    out: str,
    topic: str | None = None,
    field: str | None = None,
    child_frame: str | None = None,
    params: Params | None = None,
    overrides: list[str] | None = None,
) -> Any:
    """Ingest the given bags into ``out`` (options override ``ingest``); returns the summary, bad
    files included (the good ones are written)."""
    params = resolve_params(params, overrides)
    cfg = params.ingest.model_copy(
        update={
            k: v
            for k, v in {"topic": topic, "field": field, "child_frame": child_frame}.items()
            if v is not None
        }
    )
    return ingest(bags, out, cfg, params.runtime)
