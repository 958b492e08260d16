"""``demos`` flow: record the declared demonstration sets and push them to the lake."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NONE

from flows._common import resolve_params
from hil.config import DemoSet, DemosParams, LakeParams, Params


@task(cache_policy=NONE)
def record(demos: DemosParams, s: DemoSet, incoming: str) -> list[str]:
    """Simulate one set's demonstrations as bags under ``<incoming>/<set>/``."""
    from hil.capture.record import record_set

    return [str(p) for p in record_set(demos, s, Path(incoming) / s.name)]


@task(cache_policy=NONE)
def record_calibration(demos: DemosParams, site: str, incoming: str) -> str:
    """``site``'s calibration recording, in that site's room, at ``<incoming>/calibration/<site>.bag``."""
    from hil.capture.record import record_calibration as rec

    return str(rec(demos, Path(incoming) / "calibration", site))


@task(cache_policy=NONE)  # lake I/O: each request is retried by the store (lake.retries), not the task
def push(lake: LakeParams, bags: list[str], site: str, demonstrator: str, lake_url: str | None) -> int:
    from hil.lake import push_bag, store_from_params

    store = store_from_params(lake, lake_url)
    return sum(int(push_bag(store, b, site=site, demonstrator=demonstrator).created) for b in bags)


@flow(name="demos")
def demos_flow(
    params: Params | None = None,
    overrides: list[str] | None = None,
    incoming: str | None = None,
    lake_url: str | None = None,
) -> dict[str, Any]:
    """Simulate every set in ``demos.sets`` (the embedded training environment) and push it to the lake;
    record one calibration per site of the sets (``summary["calibrations"]``: ``{site: bag}``)."""
    from hil import paths

    log = get_run_logger()
    params = resolve_params(params, overrides)
    inc = incoming or str(paths.incoming_dir())
    summary: dict[str, Any] = {"sets": {}}
    for s in params.demos.sets:
        bags = record(params.demos, s, inc)
        created = push(params.lake, bags, s.site, s.demonstrator, lake_url)
        summary["sets"][s.name] = {"bags": len(bags), "new_in_lake": created}
        log.info("%s: %d demonstrations recorded, %d new in the lake", s.name, len(bags), created)
    summary["calibrations"] = {}
    for site in params.demos.sites():
        summary["calibrations"][site] = record_calibration(params.demos, site, inc)
        log.info("calibration recording of %s: %s", site, summary["calibrations"][site])
    return summary
