"""``assemble`` flow: lake records + ingested tables + per-site calibrations -> federated datasets."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NONE

from flows._common import resolve_params
from hil.config import AssembleConfig, DemoSets, LakeParams, Params


@task(cache_policy=NONE)  # lake I/O: each request is retried by the store (lake.retries), not the task
def list_records(lake: LakeParams, lake_url: str | None) -> list[Any]:
    """Every demo record in the lake."""
    from hil.lake import all_demos, store_from_params

    return all_demos(store_from_params(lake, lake_url))


@task(cache_policy=NONE)
def assemble_one(
    cfg: AssembleConfig, name: str, out: str, ingested: str, calibration: str, records: list[Any]
) -> dict[str, Any]:
    """Assemble one dataset into ``out`` (compute: no retries, no cache)."""
    from hil.federated import run_assemble

    return run_assemble(cfg, name, Path(out), Path(ingested), Path(calibration), records=records)


@flow(name="assemble")
def assemble_flow(
    params: Params | None = None,
    overrides: list[str] | None = None,
    datasets: list[str] | None = None,
    out: str | None = None,
    ingested: str | None = None,
    calibration: str | None = None,
    lake_url: str | None = None,
) -> dict[str, Any]:
    """Assemble ``datasets`` (default: all declared). With one dataset ``out`` is its directory,
    otherwise the parent of ``<out>/<name>`` (default ``data/datasets``). ``calibration``: the directory
    of per-site artifacts (default ``data/calibration``) or one artifact file."""
    from hil import paths

    log = get_run_logger()
    params = resolve_params(params, overrides)
    cfg = AssembleConfig(
        assemble=params.assemble, trajectory=params.trajectory, demos=DemoSets(sets=params.demos.sets)
    )
    names = list(datasets or params.assemble.datasets)
    unknown = [n for n in names if n not in params.assemble.datasets]
    if unknown:
        raise ValueError(f"assemble: datasets {unknown} are not declared in assemble.datasets")
    ing = ingested or str(paths.ingested_dir())
    cal = calibration or str(paths.calibration_dir())  # <site>.json per site
    records = list_records(params.lake, lake_url)
    results: dict[str, Any] = {}
    for name in names:
        target = out if out is not None and len(names) == 1 else str(Path(out or paths.datasets_dir()) / name)
        results[name] = r = assemble_one(cfg, name, target, ing, cal, records)
        log.info(
            "%s: %d admitted of %d considered (%d poor left out), hash %s",
            name,
            r["admitted"],
            r["considered"],
            r["poor_left_out"],
            r["content_hash"][:12],
        )
    return results
