"""``task`` flow: the paper's Fig. 2 workflow for one task (see hil/workflow.py), composed from the
stage flows with typed params: lake lookup -> request demonstrations if too few -> ingest ->
calibrate the sites that have none -> assemble -> train (or reuse the lake's knowledge) -> execute
-> report -> knowledge back to the lake. Everything lives under ``data/tasks/<task>/``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NONE

from flows._common import resolve_params
from flows.assemble import assemble_flow
from flows.calibrate import calibrate_bags_flow
from flows.execute import execute_task_flow
from flows.ingest import ingest_flow
from flows.train import train_flow
from hil.config import AssembleConfig, DemoSets, DemosParams, LakeParams, Params, RobotParams, TrainParams

Vec3 = tuple[float, float, float]


@task(cache_policy=NONE)  # lake I/O: each request is retried by the store (lake.retries), not the task
def lookup(
    lake: LakeParams, location: Vec3, tile: str, min_demos: int, lake_url: str | None
) -> dict[str, Any]:
    from hil.lake import check_sufficiency, store_from_params

    s = check_sufficiency(
        store_from_params(lake, lake_url), location, tile, min_demos, radius=lake.near_radius_m
    )
    return {"enough": s.enough, "have": s.have, "need_more": s.need_more}


@task(cache_policy=NONE)
def request_demos(
    demos: DemosParams, location: Vec3, tile: str, count: int, have: int, out: str
) -> dict[str, Any]:
    """Record the missing demonstrations (the simulated training environment answers the request)."""
    from hil.workflow import record_request

    return record_request(demos, location, tile, count, have, Path(out)).to_json()


@task(cache_policy=NONE)  # lake I/O: each request is retried by the store (lake.retries), not the task
def push_request(lake: LakeParams, request: dict[str, Any], lake_url: str | None) -> int:
    from hil.lake import push_bag, put_json, store_from_params

    store = store_from_params(lake, lake_url)
    created = sum(int(push_bag(store, b).created) for b in request["bags"])
    put_json(store, f"requests/{request['request_id']}.json", request)
    return created


@task(cache_policy=NONE)  # lake I/O
def dataset_sites(selection: AssembleConfig, lake: LakeParams, name: str, lake_url: str | None) -> list[str]:
    """The sites of the lake's demonstrations in dataset ``name`` (each needs its own calibration)."""
    from hil.federated import select_demos
    from hil.lake import all_demos, store_from_params

    records = select_demos(selection, name, all_demos(store_from_params(lake, lake_url)))
    return sorted({str(r.site) for r in records if getattr(r, "site", None)})


@task(cache_policy=NONE)
def record_site_calibration(demos: DemosParams, site: str, where: Vec3) -> str:
    """A calibration recording of ``site``'s room (simulated training environment) at ``where``."""
    from hil import paths
    from hil.capture.record import record_calibration

    return str(record_calibration(demos, paths.incoming_dir() / "calibration", site, where))


@task(cache_policy=NONE)  # lake I/O
def reuse(
    lake: LakeParams, tp: TrainParams, content_hash: str, model_dir: str, lake_url: str | None
) -> str | None:
    """The lake's knowledge learned from exactly this dataset with these params and this code, pulled."""
    from hil.lake import store_from_params
    from hil.train import model_code_hash, train_params_hash
    from hil.workflow import find_knowledge, reuse_knowledge

    store = store_from_params(lake, lake_url)
    model_id = find_knowledge(store, content_hash, train_params_hash(tp), model_code_hash())
    if model_id is not None:
        reuse_knowledge(store, model_id, Path(model_dir))
    return model_id


def _calibrate_missing(params: Params, sites: list[str], location: Vec3, lake_url: str | None) -> list[str]:
    """Record and calibrate every site without a ``data/calibration/<site>.json``, at the site's
    calibration location (a site with no demo set, such as the one answering requests: the task's
    cell). Returns the sites calibrated."""
    from hil import paths
    from hil.calibration import artifact_path
    from hil.config import calibration_location

    done = []
    for site in sites:
        out = artifact_path(paths.calibration_dir(), site)
        if out.is_file():
            continue
        where = calibration_location(params.demos.calibration, params.demos.sets, site, default=location)
        bag = record_site_calibration(params.demos, site, where)
        calibrate_bags_flow(
            bags=[bag], site=site, location=list(where), out=str(out), lake_url=lake_url, params=params
        )
        done.append(site)
    return done


def _learn(params: Params, name: str, root: Path, content_hash: str, lake_url: str | None) -> dict[str, Any]:
    """Reuse the lake's knowledge for this dataset, else train (and push) it."""
    model_dir = root / "models" / name
    model_id = reuse(params.lake, params.train, content_hash, str(model_dir), lake_url)
    if model_id is not None:
        (root / "metrics").mkdir(parents=True, exist_ok=True)
        stored = json.loads((model_dir / "metrics.json").read_text())
        (root / "metrics" / "train.json").write_text(json.dumps({name: stored}, indent=1))
        return {"model_id": model_id, "reused": True}
    trained = train_flow(
        params=params,
        datasets=[name],
        datasets_dir=str(root / "datasets"),
        out=str(root / "models"),
        metrics_path=str(root / "metrics" / "train.json"),
        plots_path=str(root / "plots" / "train_error_vs_epochs.csv"),
        lake_url=lake_url,
    )
    return {"model_id": trained[name]["model_id"], "reused": False}


def _report(
    root: Path, name: str, executed: dict[str, Any], robot: RobotParams
) -> tuple[str, dict[str, float]]:
    """The task's metrics files and report (``robot``: the arm its trials ran on); the rollout's
    per-primitive uncertainty (m)."""
    from hil import paths
    from hil.io import atomic_write_text
    from hil.report import ReportInputs, write_report

    metrics_dir = root / "metrics"
    metrics_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(
        metrics_dir / "execution.json", json.dumps({"table3": {name: {"task": executed}}}, indent=1)
    )
    rollout = root / "eval" / name / "task" / "rollout.json"
    uncertainty = json.loads(rollout.read_text())["uncertainty_m"] if rollout.is_file() else {}
    page = write_report(
        root / "report",
        ReportInputs(
            calibration=paths.calibration_dir(),
            train_metrics=metrics_dir / "train.json",
            train_curve=root / "plots" / "train_error_vs_epochs.csv",
            execution_metrics=metrics_dir / "execution.json",
            datasets=root / "datasets",
            models=root / "models",
            evals=root / "eval",
        ),
        robot=robot,
    )
    return str(page), {k: round(float(v), 6) for k, v in uncertainty.items()}


@flow(name="task")
def task_flow(
    location: list[float],
    tile: str = "2x2",
    min_demos: int | None = None,
    trials: int | None = None,
    params: Params | None = None,
    overrides: list[str] | None = None,
    lake_url: str | None = None,
) -> dict[str, Any]:
    """Look up, request if needed, assemble, train (or reuse), execute and report one task."""
    from hil.workflow import task_dir, task_name, task_params

    log = get_run_logger()
    loc: Vec3 = (float(location[0]), float(location[1]), float(location[2]))
    name = task_name(loc, tile)
    params = task_params(resolve_params(params, overrides), name, loc, tile)
    root = task_dir(name)
    need = min_demos if min_demos is not None else params.lake.min_demos
    found = lookup(params.lake, loc, tile, need, lake_url)
    log.info("lake holds %d related demonstrations of %s (need %d)", found["have"], name, need)
    result: dict[str, Any] = {"task": name, "lookup": found}
    if not found["enough"]:
        req = request_demos(
            params.demos, loc, tile, found["need_more"], found["have"], str(root / "incoming")
        )
        created = push_request(params.lake, req, lake_url)
        log.info(
            "requested %d demonstrations (request %s): %d new in the lake",
            req["count"],
            req["request_id"],
            created,
        )
        result["request"] = {k: req[k] for k in ("request_id", "count", "answered_by")}
    ingest_flow(params=params, datasets=[name], out=str(root / "ingested"), lake_url=lake_url)
    selection = AssembleConfig(assemble=params.assemble, demos=DemoSets(sets=params.demos.sets))
    new_sites = _calibrate_missing(
        params, dataset_sites(selection, params.lake, name, lake_url), loc, lake_url
    )
    if new_sites:
        log.info("calibrated sites %s (no calibration of their rooms yet)", new_sites)
    assembled = assemble_flow(
        params=params,
        datasets=[name],
        out=str(root / "datasets" / name),
        ingested=str(root / "ingested"),
        lake_url=lake_url,
    )
    result["knowledge"] = _learn(params, name, root, assembled[name]["content_hash"], lake_url)
    result["execute"] = execute_task_flow(
        location=list(loc), out=str(root / "eval" / name / "task"), tile=tile, model=str(root / "models" / name),
        trials=trials, params=params, min_success=params.task.min_success_probability,
    )  # fmt: skip
    why = result["execute"].get("abstained")
    if why:
        log.warning("task %s: abstained, nothing executed: %s", name, why)
        result["abstained"] = {"reason": why}
        if result["execute"]["forecast"]["reachable"]:
            # The skill does not expect to succeed here: ask for more demonstrations of this task.
            # (Out of reach, no demonstration would help: the cell needs another robot placement.)
            req = request_demos(
                params.demos, loc, tile, params.task.abstain_request, found["have"], str(root / "incoming")
            )
            created = push_request(params.lake, req, lake_url)
            log.warning(
                "requested %d demonstrations (request %s, %d new in the lake): "
                "run `hil task` again to learn from them",
                req["count"],
                req["request_id"],
                created,
            )
            result["abstained"]["request"] = {k: req[k] for k in ("request_id", "count", "answered_by")}
    result["report"], result["uncertainty_m"] = _report(root, name, result["execute"], params.execute.robot)
    log.info(
        "task %s: success rate %s; report %s", name, result["execute"].get("success_rate"), result["report"]
    )
    return result
