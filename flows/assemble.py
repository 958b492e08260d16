"""``assemble`` flow: lake records + ingested tables + per-site calibrations -> federated datasets."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NONE

from flows._common import params_for
from hil import paths
from hil.config import Params


@task(cache_policy=NONE)  # lake I/O: each request is retried by the store (lake.retries), not the task
def list_records(params: Params, lake_url: str | None) -> list[Any]:
    """Every demo record in the lake (I/O: retried)."""
    from hil.lake import all_demos, store_from_params

    return all_demos(store_from_params(params.lake, lake_url))


@task(cache_policy=NONE)
def assemble_one(
    params: Params, name: str, out: str, ingested: str, calibration: str, records: list[Any]
) -> dict[str, Any]:
    """Assemble one dataset into ``out`` (compute: no retries, no cache)."""
    from hil.federated import run_assemble

    return run_assemble(params, name, Path(out), Path(ingested), Path(calibration), records=records)


@flow(name="assemble")
def assemble_flow(
    params_path: str | None = None,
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
    log = get_run_logger()
    params = params_for(params_path, overrides)
    names = list(datasets or params.assemble.datasets)
    ing = ingested or str(paths.ingested_dir())
    cal = calibration or str(paths.calibration_dir())  # <site>.json per site
    records = list_records(params, lake_url)
    results: dict[str, Any] = {}
    for name in names:
        if out is not None and len(names) == 1:
            target = out
        else:
            target = str(Path(out or paths.datasets_dir()) / name)
        results[name] = assemble_one(params, name, target, ing, cal, records)
        r = results[name]
        log.info(
            "%s: %d admitted of %d considered (%d poor left out), hash %s",
            name,
            r["admitted"],
            r["considered"],
            r["poor_left_out"],
            r["content_hash"][:12],
        )
    return results
