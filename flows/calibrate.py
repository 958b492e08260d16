"""``calibrate`` flow: calibration bags -> DTEC-to-world artifacts (files + lake copies), one per site.

A calibration belongs to the room it was recorded in, so the stage calibrates every site of
``demos.sets`` from its own recording (``incoming/calibration/<site>.bag``, written by ``hil demos``)
into ``data/calibration/<site>.json``, and writes the per-site summaries to
``data/metrics/calibration.json``. Given ``bags`` it calibrates that one recording instead.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NONE

from flows._common import params_for
from hil import paths
from hil.config import Params


@task(cache_policy=NONE)
def fit(
    params: Params,
    bags: list[str],
    location: list[float] | None,
    tile: str | None,
    out: str,
    site: str | None = None,
) -> dict[str, Any]:
    """Fit the transform and write the artifact (compute: no retries, no cache)."""
    from hil.calibration import run_calibrate

    loc = None if location is None else (float(location[0]), float(location[1]), float(location[2]))
    return run_calibrate(params, [Path(b) for b in bags], loc, Path(out), tile=tile, site=site)


@task(cache_policy=NONE)  # lake I/O: each request is retried by the store (lake.retries), not the task
def publish(params: Params, out: str, lake_url: str | None) -> dict[str, Any]:
    """Copy the artifact to the lake as ``calibrations/<id>.json`` (I/O: retried)."""
    from hil.calibration import publish_calibration
    from hil.lake import store_from_params

    return publish_calibration(Path(out), store_from_params(params.lake, lake_url))


def _log(log: Any, summary: dict[str, Any]) -> None:
    log.info(
        "calibration %s of %s (%s): mean error %s mm, held out %s mm (paper method %s mm, held out %s mm)",
        summary["id"],
        summary["site"],
        summary["method"],
        summary["mean_error_mm"],
        summary["heldout_mean_error_mm"],
        summary["paper_mean_error_mm"],
        summary["paper_heldout_mean_error_mm"],
    )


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
    site: str | None = None,
    sites: list[str] | None = None,
    incoming: str | None = None,
    metrics_path: str | None = None,
) -> dict[str, Any]:
    """With ``bags``: calibrate that recording (of ``site``, default: the bags' own) into the file ``out``
    (default ``data/calibration/<site>.json``); returns its summary.

    Without: calibrate every site in ``sites`` (default: the sites of ``demos.sets``) from
    ``<incoming>/<site>.bag`` (default ``data/incoming/calibration``) into the directory ``out``
    (default ``data/calibration``), at each site's calibration location; writes the summaries to
    ``metrics_path`` (default ``data/metrics/calibration.json``) and returns ``{site: summary}``.
    """
    from hil.calibration import CalibrationError, artifact_path, recorded_site

    log = get_run_logger()
    params = params_for(params_path, overrides)
    if bags:
        if out is None:
            named = site or recorded_site([Path(b) for b in bags])
            if named is None:
                raise CalibrationError(f"{bags[0]}: the bags name no site; pass --site or --out")
            out = str(artifact_path(paths.calibration_dir(), named))
        summary = fit(params, bags, location, tile, out, site)
        _log(log, summary)
        if publish_to_lake:
            summary["lake"] = publish(params, out, lake_url)
        return summary
    if location is not None or site is not None:
        raise CalibrationError("--location / --site apply to given calibration bags; none given")
    from hil.capture.record import calibration_bag_path

    todo = list(sites) if sites is not None else params.demos.sites()
    inc = Path(incoming) if incoming is not None else paths.incoming_dir() / "calibration"
    out_dir = Path(out) if out is not None else paths.calibration_dir()
    results: dict[str, Any] = {}
    for s in todo:
        bag = calibration_bag_path(params, inc, s)
        if not bag.exists():
            raise FileNotFoundError(f"{bag}: no calibration recording of site {s!r} (run `hil demos`)")
        target = str(artifact_path(out_dir, s))
        results[s] = fit(params, [str(bag)], None, tile, target, s)
        _log(log, results[s])
        if publish_to_lake:
            results[s]["lake"] = publish(params, target, lake_url)
    metrics = Path(metrics_path) if metrics_path is not None else paths.metrics_dir() / "calibration.json"
    metrics.parent.mkdir(parents=True, exist_ok=True)
    metrics.write_text(json.dumps(results, indent=1, sort_keys=True))
    return results
