"""``execute`` flows: policies (or, when asked for, demo replays) -> KR120 joint motions -> simulated
trials -> Table 3.

- :func:`execute_flow`: the DVC stage, every dataset of ``execute.datasets`` at every location of
  ``execute.locations``; a dataset without a trained, loadable model is an error naming its path.
- :func:`execute_task_flow`: one task, from one policy or one demonstration replay.

Trials run as Prefect tasks on the task runner ``runtime`` names, in chunks (a trial is a pure
function of its spec, so the records do not depend on where they ran). The process that runs a
chunk logs each trial's outcome to the dataset's MLflow run as the trial finishes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NONE

from flows._common import iter_tasks, resolve_params, task_runner
from hil.config import ExecuteParams, Params, RuntimeParams, TrajectoryParams
from hil.tracking import EXECUTE_EXPERIMENT, LiveRun, Tracker, trial_logs


@dataclass(frozen=True)
class TrialChunk:
    """A trials task's job: consecutive trial specs, and the run (if any) their outcomes go to."""

    specs: list[Any]
    live: LiveRun | None = None


@task(cache_policy=NONE)
def trials_task(job: TrialChunk) -> list[Any]:
    """A chunk of trials (compute: no retries, no cache); each trial is logged as it finishes."""
    from hil.robot.trials import run_trial

    logger = job.live.logger() if job.live is not None else None
    records = []
    for spec in job.specs:
        records.append(run_trial(spec))
        if logger is not None:
            logger(spec.trial, trial_logs(records[-1]))
    return records


@task(cache_policy=NONE)
def checks_task(job: list[Any]) -> list[Any]:
    """A chunk of the forecast's checks (:func:`hil.robot.trials.draws_accepted`)."""
    from hil.robot.trials import draws_accepted

    return [draws_accepted(spec) for spec in job]


def _checker(runner: Any, runtime: RuntimeParams) -> Any:
    """Run the forecast's checks on ``runner``, one task per worker (a few checks each, so a task's
    start-up would weigh more than it does for trials); the results in spec order."""

    def check(specs: Any) -> list[Any]:
        size = -(-len(specs) // max(1, runtime.workers))
        chunks = [list(specs[i : i + size]) for i in range(0, len(specs), size)]
        names = [f"checks-{i}" for i in range(len(chunks))]
        return [ok for part in iter_tasks(runner, checks_task, chunks, names) for ok in part]

    return check


def _runner(runner: Any, runtime: RuntimeParams, live: LiveRun | None = None, desc: str = "execute") -> Any:
    """Run trial specs as chunked tasks on ``runner``; returns the records in spec order. ``live``:
    the run each trial's outcome is logged to as it finishes (from the process that ran it).
    ``desc`` names the trials' progress (:class:`hil.progress.Progress`)."""
    from hil.progress import Progress
    from hil.robot.trials import trial_chunks

    def run(specs: Any) -> list[Any]:
        chunks = trial_chunks(specs, runtime.workers)
        names = [f"trials-{c[0].trial}-{c[-1].trial}" for c in chunks]
        jobs = [TrialChunk(c, live) for c in chunks]
        records: list[Any] = []
        with Progress(len(specs), desc, "trial") as bar:
            for part in iter_tasks(runner, trials_task, jobs, names):
                records.extend(part)
                bar.advance(len(part), f"{sum(r.success for r in records)} succeeded")
        return records

    return run


def model_source(model_dir: Path, ep: ExecuteParams, tp: TrajectoryParams) -> Any:
    """``make_for(task)`` of the saved policy in ``model_dir``; a missing or unloadable model is an
    error naming the path (never a silent replay)."""
    from hil.robot.sources import policy_source

    if not (Path(model_dir) / "policy.json").is_file():
        raise FileNotFoundError(f"{model_dir}: no trained model here (policy.json missing; run `hil train`)")
    return policy_source(Path(model_dir), ep, tp)


@flow(name="execute")
def execute_flow(
    params: Params | None = None,
    overrides: list[str] | None = None,
    models: str | None = None,
    out: str | None = None,
    metrics: str | None = None,
) -> dict[str, Any]:
    """The Table-3 stage: every dataset x location; writes ``<out>/<dataset>/<location>/`` and the
    metrics file (default ``data/metrics/execution.json``); returns ``{"table3", "metrics"}``."""
    from hil import paths
    from hil.headline import execution_headline, headline_path, write_headline
    from hil.robot.execute import execute_run, table3_cell, write_rollout, write_table3
    from hil.task import Task

    log = get_run_logger()
    params = resolve_params(params, overrides)
    ep, tp = params.execute, params.trajectory
    models_dir = Path(models) if models else paths.models_dir()
    out_dir = Path(out) if out else paths.eval_dir()
    sources = {name: model_source(models_dir / name, ep, tp) for name in ep.datasets}
    table: dict[str, Any] = {}
    tracker = Tracker(experiment=EXECUTE_EXPERIMENT)
    with task_runner(params.runtime) as runner:
        for name, make_for in sources.items():
            table[name] = {}
            # The dataset's run is open while its trials run; each trial is logged as it ends.
            with tracker.execution(name, ep, models_dir / name, paths.datasets_dir() / name) as xrun:
                for where, loc in ep.locations.items():
                    run = _runner(runner, params.runtime, xrun.live(where), f"execute {name} at {where}")
                    t = Task(location=tuple(loc), tile=ep.tile)  # type: ignore[arg-type]
                    make = make_for(t)
                    source = {"kind": "policy", "model": str(models_dir / name), "strategy": make.strategy}
                    cell_dir = out_dir / name / where
                    check = _checker(runner, params.runtime)
                    summary = execute_run(ep, tp, t, make, cell_dir, source=source, run=run, check=check)
                    write_rollout(make.policy, t, int(make.strategy["strategy"]), cell_dir)
                    table[name][where] = table3_cell(name, where, summary, source)
                    log.info(
                        "%s at %s: %d of %d trials succeeded", name, where, summary.successes, summary.trials
                    )
                xrun.finish(table[name])
    target = write_table3(table, Path(metrics) if metrics else paths.metrics_dir() / "execution.json")
    write_headline(headline_path("execution", target.parent), execution_headline(table))
    return {"table3": table, "metrics": str(target)}


@flow(name="execute-task")
def execute_task_flow(
    location: list[float],
    out: str,
    tile: str | None = None,
    model: str | None = None,
    replay: str | None = None,
    trials: int | None = None,
    seed: int | None = None,
    render: bool = False,
    params: Params | None = None,
    overrides: list[str] | None = None,
    min_success: float | None = None,
) -> dict[str, Any]:
    """One task's trials from the policy in ``model``, or from a demonstration replay when ``replay``
    (a bag, ``sim`` or ``sim:SEED``) is given instead; writes ``<out>/execution.json``. With
    ``min_success``, no trial runs when the forecast's P(success) is below it (``abstained``)."""
    from hil.robot.execute import execute_run, write_rollout
    from hil.robot.sources import replay_source
    from hil.task import Task

    params = resolve_params(params, overrides)
    ep, tp = params.execute, params.trajectory
    if (model is None) == (replay is None):
        raise ValueError("execute: give a model or a replay, not both and not neither")
    t = Task(location=(float(location[0]), float(location[1]), float(location[2])), tile=tile or ep.tile)
    with task_runner(params.runtime) as runner:
        run = _runner(runner, params.runtime)
        if model is not None:
            make = model_source(Path(model), ep, tp)(t)
            source = {"kind": "policy", "model": model, "strategy": make.strategy}
        else:
            make, source = replay_source(ep, t, replay), {"kind": "replay", "demo": replay}  # type: ignore[arg-type]
        summary = execute_run(
            ep, tp, t, make, Path(out), trials=trials, seed=seed, render=render, source=source, run=run,
            check=_checker(runner, params.runtime), min_success=min_success,
        )  # fmt: skip
    if model is not None and summary.abstained is None:
        write_rollout(make.policy, t, int(make.strategy["strategy"]), Path(out))
    return summary.to_json()
