"""``train`` flow: federated datasets -> hierarchical policies, lake knowledge, metrics, MLflow runs."""

from __future__ import annotations

from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NONE

from flows._common import params_for
from hil.config import Params
from hil.parallel import shutdown as shutdown_workers


@task(cache_policy=NONE)
def train_dataset_task(
    params: Params, name: str, datasets_dir: str | None, out: str | None
) -> dict[str, Any]:
    """Train one dataset and save its policy (compute: no retries, no cache)."""
    from hil.train import train_one

    return train_one(params, name, datasets_dir, out)


@task(cache_policy=NONE)  # lake I/O: each request is retried by the store (lake.retries), not the task
def push_task(params: Params, policy_dir: str, model_id: str, lake_url: str | None) -> int:
    """Upload the policy to ``knowledge/<model_id>/`` (lake I/O: retried); returns the key count."""
    from hil.train import push_policy

    return len(push_policy(params, policy_dir, model_id, lake_url))


@task(cache_policy=NONE)
def track_task(params: Params, result: dict[str, Any]) -> int | None:
    """One MLflow run (nested per primitive) and a registry version for the policy."""
    from hil.train import track_training

    return track_training(params, result)


@task(cache_policy=NONE)
def write_outputs_task(
    results: list[dict[str, Any]], metrics_path: str | None, plots_path: str | None
) -> dict[str, str]:
    """Write the DVC metrics JSON and the epochs plot CSV."""
    from hil.train import write_train_outputs

    return write_train_outputs(results, metrics_path, plots_path)


@flow(name="train")
def train_flow(
    params_path: str | None = None,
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
    log = get_run_logger()
    params = params_for(params_path, overrides)
    names = list(datasets or params.train.datasets)
    try:
        summary, results = _train_all(params, names, datasets_dir, out, lake_url, push, track, log)
    finally:
        shutdown_workers()  # the held-out workers are kept from one dataset to the next, not longer
    write_outputs_task(results, metrics_path, plots_path)
    return summary


def _train_all(
    params: Params,
    names: list[str],
    datasets_dir: str | None,
    out: str | None,
    lake_url: str | None,
    push: bool,
    track: bool,
    log: Any,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    from hil.train import summarize

    results, summary = [], {}
    for name in names:
        r = train_dataset_task(params, name, datasets_dir, out)
        keys = push_task(params, r["policy_dir"], r["model_id"], lake_url) if push else 0
        version = track_task(params, r) if track else None
        summary[name] = {**summarize(r), "lake_keys": keys, "registry_version": version}
        results.append(r)
        s = summary[name]
        log.info(
            "%s: train %.2f mm, held-out %.2f mm (nearest demo %.2f mm), GRU %.3f vs HMM %.3f, %s",
            name,
            1e3 * s["train_rmse_m"],
            1e3 * s["heldout_rmse_m"],
            1e3 * s["nearest_demo_rmse_m"],
            s["gru_accuracy"],
            s["hmm_accuracy"],
            s["model_id"],
        )
    return summary, results
