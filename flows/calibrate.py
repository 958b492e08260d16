"""``calibrate`` flows: calibration recordings -> DTEC-to-world artifacts (files + lake copies).

A calibration belongs to the room it was recorded in, so the stage (:func:`calibrate_flow`)
calibrates every site of ``demos.sets`` from its own recording (``incoming/calibration/<site>.bag``,
written by ``hil demos``) into ``data/calibration/<site>.json`` and writes the per-site summaries to
``data/metrics/calibration.json``. :func:`calibrate_bags_flow` calibrates one given recording.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NONE

from flows._common import resolve_params
from hil.config import CalibrateParams, CalibrationRecording, LakeParams, Params
from hil.task import Task


@task(cache_policy=NONE)
def fit(cfg: CalibrateParams, bags: list[str], cell: Task, out: str, site: str | None) -> dict[str, Any]:
    """Fit the transform and write the artifact (compute: no retries, no cache)."""
    from hil.calibration import run_calibrate

    return run_calibrate(cfg, [Path(b) for b in bags], cell, Path(out), site=site)


@task(cache_policy=NONE)  # lake I/O: each request is retried by the store (lake.retries), not the task
def publish(lake: LakeParams, out: str, lake_url: str | None) -> dict[str, Any]:
    """Copy the artifact to the lake as ``calibrations/<id>.json``."""
    from hil.calibration import publish_calibration
    from hil.lake import store_from_params

    return publish_calibration(Path(out), store_from_params(lake, lake_url))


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


def _where(locations: dict[str, Any], tile: str) -> CalibrationRecording:
    """Where each site's calibration cell is (``demos.calibration.locations``, ``.tile``)."""
    return CalibrationRecording(locations=locations, tile=tile)


@flow(name="calibrate")
def calibrate_flow(
    params: Params | None = None,
    overrides: list[str] | None = None,
    sites: list[str] | None = None,
    incoming: str | None = None,
    out: str | None = None,
    metrics_path: str | None = None,
    lake_url: str | None = None,
    publish_to_lake: bool = True,
) -> dict[str, Any]:
    """Calibrate every site in ``sites`` (default: the sites of ``demos.sets``) from
    ``<incoming>/<site>.bag`` (default ``data/incoming/calibration``) into the directory ``out``
    (default ``data/calibration``), at each site's calibration location; writes the summaries to
    ``metrics_path`` (default ``data/metrics/calibration.json``) and returns ``{site: summary}``."""
    from hil import paths
    from hil.calibration import artifact_path, calibration_task
    from hil.capture.record import calibration_bag_path
    from hil.headline import calibration_headline, headline_path, write_headline
    from hil.io import atomic_write_text

    log = get_run_logger()
    params = resolve_params(params, overrides)
    sets = params.demos.sets
    todo = list(sites) if sites is not None else list(dict.fromkeys(s.site for s in sets))
    inc = Path(incoming) if incoming is not None else paths.incoming_dir() / "calibration"
    out_dir = Path(out) if out is not None else paths.calibration_dir()
    results: dict[str, Any] = {}
    for s in todo:
        bag = calibration_bag_path(params.demos.format, inc, s)
        if not bag.exists():
            raise FileNotFoundError(f"{bag}: no calibration recording of site {s!r} (run `hil demos`)")
        target = str(artifact_path(out_dir, s))
        results[s] = fit(
            params.calibrate,
            [str(bag)],
            calibration_task(
                _where(params.demos.calibration.locations, params.demos.calibration.tile), sets, s
            ),
            target,
            s,
        )
        _log(log, results[s])
        if publish_to_lake:
            results[s]["lake"] = publish(params.lake, target, lake_url)
    metrics = Path(metrics_path) if metrics_path is not None else paths.metrics_dir() / "calibration.json"
    metrics.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(metrics, json.dumps(results, indent=1, sort_keys=True))
    write_headline(headline_path("calibration", metrics.parent), calibration_headline(results))
    return results


@flow(name="calibrate-bags")
def calibrate_bags_flow(
    bags: list[str],
    site: str | None = None,
    location: list[float] | None = None,
    tile: str | None = None,
    out: str | None = None,
    lake_url: str | None = None,
    publish_to_lake: bool = True,
    params: Params | None = None,
    overrides: list[str] | None = None,
) -> dict[str, Any]:
    """Calibrate one recording (of ``site``, default: the bags' own) of the cell at ``location``
    (default: the site's calibration location) into the file ``out`` (default
    ``data/calibration/<site>.json``); returns its summary."""
    from hil import paths
    from hil.calibration import CalibrationError, artifact_path, bags_site, calibration_task

    log = get_run_logger()
    params = resolve_params(params, overrides)
    named = bags_site([Path(b) for b in bags], site)
    if out is None:
        if named is None:
            raise CalibrationError(f"{bags[0]}: the bags name no site; pass --site or --out")
        out = str(artifact_path(paths.calibration_dir(), named))
    where = _where(params.demos.calibration.locations, params.demos.calibration.tile)
    cell = calibration_task(where, params.demos.sets, named, location, tile)
    summary = fit(params.calibrate, bags, cell, out, site)
    _log(log, summary)
    if publish_to_lake:
        summary["lake"] = publish(params.lake, out, lake_url)
    return summary
