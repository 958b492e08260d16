"""``demos`` flow: record the declared demonstration sets and push them to the lake."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NONE

from flows._common import params_for
from hil import paths
from hil.config import Params


@task(cache_policy=NONE)
def record(params: Params, set_name: str, incoming: str) -> list[str]:
    from hil.capture.record import record_set

    s = next(s for s in params.demos.sets if s.name == set_name)
    return [str(p) for p in record_set(params, s, Path(incoming) / s.name)]


@task(cache_policy=NONE)
def record_calibration(params: Params, site: str, incoming: str) -> str:
    """``site``'s calibration recording, in that site's room, at ``<incoming>/calibration/<site>.bag``."""
    from hil.capture.record import record_calibration as rec

    return str(rec(params, Path(incoming) / "calibration", site))


@task(cache_policy=NONE)  # lake I/O: each request is retried by the store (lake.retries), not the task
def push(params: Params, bags: list[str], site: str, demonstrator: str, lake_url: str | None) -> int:
    from hil.lake import push_bag, store_from_params

    store = store_from_params(params.lake, lake_url)
    return sum(int(push_bag(store, b, site=site, demonstrator=demonstrator).created) for b in bags)


@flow(name="demos")
def demos_flow(
    params_path: str | None = None,
    overrides: list[str] | None = None,
    incoming: str | None = None,
    lake_url: str | None = None,
) -> dict[str, Any]:
    """Simulate every set in ``demos.sets`` (the embedded training environment) and push it to the lake;
    record one calibration per site of the sets (``summary["calibrations"]``: ``{site: bag}``)."""
    log = get_run_logger()
    params = params_for(params_path, overrides)
    inc = incoming or str(paths.incoming_dir())
    summary: dict[str, Any] = {"sets": {}}
    for s in params.demos.sets:
        bags = record(params, s.name, inc)
        created = push(params, bags, s.site, s.demonstrator, lake_url)
        summary["sets"][s.name] = {"bags": len(bags), "new_in_lake": created}
        log.info("%s: %d demonstrations recorded, %d new in the lake", s.name, len(bags), created)
    summary["calibrations"] = {}
    for site in params.demos.sites():
        summary["calibrations"][site] = record_calibration(params, site, inc)
        log.info("calibration recording of %s: %s", site, summary["calibrations"][site])
    return summary
