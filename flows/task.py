"""``task`` flow: the paper's Fig. 2 workflow for one task (see hil/workflow.py)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NONE

from flows._common import params_for
from flows.assemble import assemble_flow
from flows.calibrate import calibrate_flow
from flows.execute import execute_flow
from flows.ingest import ingest_flow
from flows.train import train_flow
from hil import paths
from hil.config import Params


@task(cache_policy=NONE)  # lake I/O: each request is retried by the store (lake.retries), not the task
def lookup(
    params: Params, location: list[float], tile: str, min_demos: int, lake_url: str | None
) -> dict[str, Any]:
    from hil.lake import check_sufficiency, store_from_params

    s = check_sufficiency(
        store_from_params(params.lake, lake_url), location, tile, min_demos, radius=params.lake.near_radius_m
    )
    return {"enough": s.enough, "have": s.have, "need_more": s.need_more}


@task(cache_policy=NONE)
def request_demos(
    params: Params, location: list[float], tile: str, count: int, have: int, out: str
) -> dict[str, Any]:
    from hil.workflow import record_request

    return record_request(params, tuple(location), tile, count, have, Path(out)).to_json()  # type: ignore[arg-type]


@task(cache_policy=NONE)  # lake I/O: each request is retried by the store (lake.retries), not the task
def push_request(params: Params, request: dict[str, Any], lake_url: str | None) -> int:
    from hil.lake import push_bag, put_json, store_from_params

    store = store_from_params(params.lake, lake_url)
    created = sum(int(push_bag(store, b).created) for b in request["bags"])
    put_json(store, f"requests/{request['request_id']}.json", request)
    return created


@task(cache_policy=NONE)  # lake I/O: each request is retried by the store (lake.retries), not the task
def dataset_sites(params: Params, name: str, lake_url: str | None) -> list[str]:
    """The sites of the lake's demonstrations in dataset ``name`` (each needs its own calibration)."""
    from hil.federated import select_demos
    from hil.lake import all_demos, store_from_params

    records = select_demos(params, name, all_demos(store_from_params(params.lake, lake_url)))
    return sorted({str(r.site) for r in records if getattr(r, "site", None)})


def calibrate_missing_sites(
    params: Params, sites: list[str], location: tuple[float, float, float], common: dict[str, Any]
) -> list[str]:
    """Record (simulated training environment) and calibrate every site in ``sites`` that has no
    ``data/calibration/<site>.json`` yet, at the site's calibration location (a site with no demo
    set, such as the one answering requests: the task's cell). Returns the sites calibrated."""
    from hil.calibration import artifact_path
    from hil.capture.record import record_calibration

    done = []
    for site in sites:
        out = artifact_path(paths.calibration_dir(), site)
        if out.is_file():
            continue
        where = params.demos.calibration_location(site, default=location)
        bag = record_calibration(params, paths.incoming_dir() / "calibration", site, where)
        calibrate_flow(**common, bags=[str(bag)], site=site, location=list(where), out=str(out))
        done.append(site)
    return done


@task(cache_policy=NONE)  # lake I/O: each request is retried by the store (lake.retries), not the task
def reuse(params: Params, content_hash: str, model_dir: str, lake_url: str | None) -> str | None:
    from hil.lake import store_from_params
    from hil.train import model_code_hash, train_params_hash
    from hil.workflow import find_knowledge, reuse_knowledge

    store = store_from_params(params.lake, lake_url)
    model_id = find_knowledge(store, content_hash, train_params_hash(params.train), model_code_hash())
    if model_id is not None:
        reuse_knowledge(store, model_id, Path(model_dir))
    return model_id


@flow(name="task")
def task_flow(
    location: list[float],
    tile: str = "2x2",
    min_demos: int | None = None,
    trials: int | None = None,
    params_path: str | None = None,
    overrides: list[str] | None = None,
    lake_url: str | None = None,
) -> dict[str, Any]:
    """Look up, request if needed, assemble, train (or reuse), execute and report one task."""
    from hil.evaluate import ReportInputs, write_report
    from hil.workflow import dataset_override, task_dir, task_name

    log = get_run_logger()
    params = params_for(params_path, overrides)
    loc = (float(location[0]), float(location[1]), float(location[2]))
    name = task_name(loc, tile)
    root = task_dir(name)
    need = min_demos if min_demos is not None else params.lake.min_demos
    found = lookup(params, list(loc), tile, need, lake_url)
    log.info("lake holds %d related demonstrations of %s (need %d)", found["have"], name, need)
    result: dict[str, Any] = {"task": name, "lookup": found}
    if not found["enough"]:
        req = request_demos(
            params, list(loc), tile, found["need_more"], found["have"], str(root / "incoming")
        )
        created = push_request(params, req, lake_url)
        log.info(
            "requested %d demonstrations (request %s); answered by %s at site %s (%s): %d new in the lake",
            req["count"],
            req["request_id"],
            req["answered_by"]["environment"],
            req["answered_by"]["site"],
            req["answered_by"]["demonstrator"],
            created,
        )
        result["request"] = {k: req[k] for k in ("request_id", "count", "answered_by")}
    # The task's dataset gathers every demo of the lake near the task, of any tile: its sequencer
    # learns from those (train.sequencer_pool names the project's declared datasets, not assembled here).
    ov = [
        *(overrides or []),
        dataset_override(name, loc, tile, params.lake.near_radius_m),
        "train.sequencer_pool=[]",
    ]
    common = {"params_path": params_path, "overrides": ov, "lake_url": lake_url}
    ingested = str(root / "ingested")
    ingest_flow(**common, datasets=[name], out=ingested)
    calibration = paths.calibration_dir()  # <site>.json: each demo is calibrated with its own site's
    sites = dataset_sites(params_for(params_path, ov), name, lake_url)
    new_sites = calibrate_missing_sites(params, sites, loc, common)
    if new_sites:
        log.info("calibrated sites %s (no calibration of their rooms yet)", new_sites)
    assembled = assemble_flow(
        **common,
        datasets=[name],
        out=str(root / "datasets" / name),
        ingested=ingested,
        calibration=str(calibration),
    )
    content_hash = assembled[name]["content_hash"]
    model_dir = root / "models" / name
    model_id = reuse(params_for(params_path, ov), content_hash, str(model_dir), lake_url)
    if model_id is not None:
        log.info("reusing knowledge %s from the lake (same dataset %s)", model_id, content_hash[:12])
        result["knowledge"] = {"model_id": model_id, "reused": True}
        (root / "metrics").mkdir(parents=True, exist_ok=True)
        stored = json.loads((model_dir / "metrics.json").read_text())
        (root / "metrics" / "train.json").write_text(json.dumps({name: stored}, indent=1))
    else:
        trained = train_flow(
            **common,
            datasets=[name],
            datasets_dir=str(root / "datasets"),
            out=str(root / "models"),
            metrics_path=str(root / "metrics" / "train.json"),
            plots_path=str(root / "plots" / "train_error_vs_epochs.csv"),
        )
        result["knowledge"] = {"model_id": trained[name]["model_id"], "reused": False}
        log.info("trained and pushed knowledge %s to the lake", trained[name]["model_id"])
    result["execute"] = execute_flow(
        params_path=params_path,
        overrides=ov,
        model=str(model_dir),
        location=list(loc),
        tile=tile,
        trials=trials,
        out=str(root / "eval" / name / "task"),
    )
    # What the model is unsure of at this task along the strategy executed, per primitive (RMS
    # spread of predictive samples, m): where a new demonstration here could go.
    from hil.evaluate import rollout_task, task_rollout

    shown = rollout_task(root / "eval", name, {"task": result["execute"]})
    if shown is not None:
        ro = task_rollout(model_dir, shown[0], shown[1])
        result["uncertainty_m"] = {k: round(float(v), 6) for k, v in ro.uncertainty.items()}
    metrics_dir = root / "metrics"
    metrics_dir.mkdir(parents=True, exist_ok=True)
    ex = result["execute"]
    (metrics_dir / "execution.json").write_text(
        json.dumps({"table3": {name: {"task": ex}}}, indent=1, default=str)
    )
    page = write_report(
        root / "report",
        ReportInputs(
            calibration=calibration,
            train_metrics=metrics_dir / "train.json",
            train_curve=root / "plots" / "train_error_vs_epochs.csv",
            execution_metrics=metrics_dir / "execution.json",
            datasets=root / "datasets",
            models=root / "models",
            evals=root / "eval",
        ),
    )
    result["report"] = str(page)
    log.info("task %s: success rate %s; report %s", name, ex.get("success_rate"), page)
    return result
