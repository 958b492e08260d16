"""``train`` flow: federated datasets -> hierarchical policies, lake knowledge, metrics, MLflow runs.

Per dataset the flow plans every fit (:func:`hil.train.plan_jobs`: the sequencers, the final model of
each primitive, each (fold, primitive) held-out fit) and runs them as Prefect tasks on the task runner
``runtime`` names (worker processes here, or a Dask cluster); the library combines their outputs in a
fixed order, so the policy and every metric are the same wherever they ran. Then it saves the policy,
pushes it to the lake and records the run in MLflow.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NONE

from flows._common import iter_tasks, mlflow_params, resolve_params, task_runner
from hil.config import LakeParams, Params, TrainParams
from hil.train.results import TrainResult


@task(cache_policy=NONE)
def fit_task(job: Any) -> Any:
    """One fit of training (compute: no retries, no cache)."""
    from hil.train import run_job

    return run_job(job)


@task(cache_policy=NONE)
def check_task(tp: TrainParams, names: list[str], declared: list[str], datasets_dir: str) -> None:
    """Every dataset to train and of the sequencer pool loads, before any training starts."""
    from hil.train.data import load_dataset, pool_dataset_dir

    unknown = [n for n in names if n not in declared]
    if unknown:
        raise ValueError(
            f"train: datasets {unknown} are not declared in assemble.datasets {sorted(declared)}"
        )
    for n in names:
        load_dataset(Path(datasets_dir) / n, n)
    for n in tp.sequencer_pool:
        if n not in names:
            load_dataset(pool_dataset_dir(datasets_dir, n), n)


@task(cache_policy=NONE)  # lake I/O: each request is retried by the store (lake.retries), not the task
def push_task(lake: LakeParams, policy_dir: str, model_id: str, lake_url: str | None) -> int:
    """Upload the policy to ``knowledge/<model_id>/``, manifest last; returns the key count."""
    from hil.train import push_policy

    return len(push_policy(lake, policy_dir, model_id, lake_url))


def train_datasets(
    tp: TrainParams,
    names: list[str],
    datasets_dir: str,
    out: str | None,
    runtime: Any,
    finish: Callable[[TrainResult, Any], Any] | None = None,
    tracker: Any | None = None,
    run_params: dict[str, Any] | None = None,
    source: str | None = None,
) -> list[tuple[TrainResult, Any]]:
    """Train each dataset, its fits on the task runner ``runtime`` names; ``finish(result, run)``
    follows each (push, record) while the dataset's run is still open. With a ``tracker`` each
    dataset's MLflow run spans its training: opened before the first fit, its nested runs logging
    while the fits train (from the workers too), closed KILLED or FAILED if training stops."""
    from hil.progress import Progress
    from hil.train import train_one

    done = []
    with task_runner(runtime) as runner:

        def fits(desc: str) -> Callable[[Any], list[Any]]:
            """Run a batch of fit jobs on the runner, counted on ``desc``'s progress."""

            def run(jobs: Any) -> list[Any]:
                outputs: list[Any] = []
                with Progress(len(jobs), desc, "fit") as bar:
                    for r in iter_tasks(runner, fit_task, jobs, [j.name for j in jobs]):
                        outputs.append(r)
                        bar.advance()
                return outputs

            return run

        for name in names:
            ddir = Path(datasets_dir) / name
            ctx = (
                tracker.training(name, run_params or {}, dataset_dir=ddir, source=source)
                if tracker is not None
                else contextlib.nullcontext(None)
            )
            with ctx as live_run:
                live = live_run.live if live_run is not None else None
                result = train_one(tp, name, datasets_dir, out, run=fits(f"train {name}"), live=live)
                done.append((result, finish(result, live_run) if finish is not None else None))
    return done


@flow(name="train")
def train_flow(
    params: Params | None = None,
    overrides: list[str] | None = None,
    datasets: list[str] | None = None,
    datasets_dir: str | None = None,
    out: str | None = None,
    metrics_path: str | None = None,
    plots_path: str | None = None,
    lake_url: str | None = None,
    push: bool = True,
    track: bool = True,
) -> dict[str, Any]:
    """Train ``datasets`` (default ``train.datasets``) from ``<datasets_dir>/<name>/`` into
    ``<out>/<name>/``; returns ``{name: summary}``."""
    from hil import paths
    from hil.train import write_train_outputs

    log = get_run_logger()
    params = resolve_params(params, overrides)
    names = list(datasets or params.train.datasets)
    ddir = datasets_dir or str(paths.datasets_dir())
    check_task(params.train, names, list(params.assemble.datasets), ddir)

    def finish(r: TrainResult, live_run: Any) -> dict[str, Any]:
        keys = push_task(params.lake, r.policy_dir, r.model_id, lake_url) if push else 0
        version = live_run.finish(r) if live_run is not None else None
        return {"lake_keys": keys, "registry_version": version}

    tracker = None
    if track:
        from hil.tracking import Tracker

        tracker = Tracker()
    done = train_datasets(
        params.train,
        names,
        ddir,
        out,
        params.runtime,
        finish,
        tracker,
        mlflow_params(params),
        lake_url or params.lake.url,
    )
    results = [r for r, _ in done]
    summary: dict[str, Any] = {}
    for r, extra in done:
        summary[r.dataset] = {**r.summary(), **extra}
        m = r.metrics
        log.info(
            "%s: train %.2f mm, held-out %.2f mm (nearest demo %.2f mm), GRU %.3f vs HMM %.3f, %s",
            r.dataset,
            1e3 * m.reactive.train_rmse_m,
            1e3 * m.reactive.heldout_rmse_m,
            1e3 * m.reactive.nearest_demo_rmse_m,
            m.sequential.accuracy,
            m.sequential.hmm_accuracy,
            r.model_id,
        )
    write_train_outputs(results, metrics_path, plots_path)
    return summary
