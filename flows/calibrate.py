"""``calibrate`` flow: calibration bags -> DTEC-to-world artifact (file + lake copy)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NONE

from flows._common import params_for
from hil import paths
from hil.config import Params


@task(cache_policy=NONE)
def fit(
    params: Params, bags: list[str], location: list[float] | None, tile: str | None, out: str
) -> dict[str, Any]:
    """Fit the transform and write the artifact (compute: no retries, no cache)."""
    from hil.calibration import run_calibrate

    loc = None if location is None else (float(location[0]), float(location[1]), float(location[2]))
    return run_calibrate(params, [Path(b) for b in bags], loc, Path(out), tile=tile)


@task(retries=3, retry_delay_seconds=1, cache_policy=NONE)
def publish(params: Params, out: str, lake_url: str | None) -> dict[str, Any]:
    """Copy the artifact to the lake as ``calibrations/<id>.json`` (I/O: retried)."""
    from hil.calibration import publish_calibration
    from hil.lake import store_from_params

    return publish_calibration(Path(out), store_from_params(params.lake, lake_url))


@flow(name="calibrate")
def calibrate_flow(
    params_path: str | None = None,
    overrides: list[str] | None = None,
    bags: list[str] | None = None,
    location: list[float] | None = None,
    tile: str | None = None,
    out: str | None = None,
    lake_url: str | None = None,
    publish_to_lake: bool = True,
) -> dict[str, Any]:
    """Calibrate from ``bags`` at ``location`` (default ``demos.calibration.location``) into ``out``."""
    log = get_run_logger()
    params = params_for(params_path, overrides)
    if not bags:
        raise ValueError("calibrate: no calibration bags given")
    out_path = out or str(paths.calibration_dir() / "calibration.json")
    summary = fit(params, bags, location, tile, out_path)
    log.info(
        "calibration %s (%s): mean error %s mm, held out %s mm (paper method %s mm, held out %s mm)",
        summary["id"],
        summary["method"],
        summary["mean_error_mm"],
        summary["heldout_mean_error_mm"],
        summary["paper_mean_error_mm"],
        summary["paper_heldout_mean_error_mm"],
    )
    if publish_to_lake:
        summary["lake"] = publish(params, out_path, lake_url)
    return summary
