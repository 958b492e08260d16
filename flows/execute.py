"""``execute`` flow: policies (or demo replays) -> KR120 joint motions -> simulated trials -> Table 3."""

from __future__ import annotations

from typing import Any

from prefect import flow, task
from prefect.cache_policies import NONE

from flows._common import params_for
from hil.config import Params


@task(cache_policy=NONE)
def table_task(params: Params, models: str | None, out: str | None, metrics: str | None) -> dict[str, Any]:
    """The DVC stage: every dataset x location (compute: no retries, no cache)."""
    from pathlib import Path

    from hil import paths
    from hil.robot.execute import run_execute
    from hil.tracking import log_execution

    models_dir = Path(models) if models else paths.models_dir()
    result = run_execute(
        params,
        models_dir,
        Path(out) if out else paths.eval_dir(),
        metrics=Path(metrics) if metrics else None,
        replay_fallback=False,
    )
    log_execution(result["table3"], params, models_dir)
    return result


@task(cache_policy=NONE)
def single_task(
    params: Params,
    model: str | None,
    demo: str | None,
    location: list[float],
    tile: str,
    trials: int | None,
    seed: int | None,
    out: str,
    render: bool,
) -> dict[str, Any]:
    """One task's trials from one policy or one demonstration replay."""
    from pathlib import Path

    from hil.robot.execute import execute_run, policy_source, replay_source
    from hil.task import Task

    t = Task(location=(float(location[0]), float(location[1]), float(location[2])), tile=tile)
    if model:
        make = policy_source(Path(model), params)(t)
        source = {"kind": "policy", "model": model, "strategy": make.strategy}
    else:
        make, source = replay_source(params, t, demo or "sim"), {"kind": "replay", "demo": demo or "sim"}
    return execute_run(params, t, make, Path(out), trials=trials, seed=seed, render=render, source=source)


@flow(name="execute")
def execute_flow(
    params_path: str | None = None,
    overrides: list[str] | None = None,
    models: str | None = None,
    out: str | None = None,
    metrics: str | None = None,
    model: str | None = None,
    demo: str | None = None,
    location: list[float] | None = None,
    tile: str | None = None,
    trials: int | None = None,
    seed: int | None = None,
    render: bool = False,
) -> dict[str, Any]:
    """Without ``location``: the Table-3 stage (``run_execute``). With it: one task, one source."""
    params = params_for(params_path, overrides)
    if location is None:
        return table_task(params, models, out, metrics)
    if out is None:
        raise ValueError("execute: --out is required with --location")
    return single_task(
        params, model, demo, list(location), tile or params.execute.tile, trials, seed, out, render
    )
