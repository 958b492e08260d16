"""MLflow as its users expect: experiments that open as model training, training runs that are live
while they train (seen from another process), that span the work, that end KILLED when interrupted,
and whose dataset inputs can be searched by digest. A real sqlite store and real `hil train`
processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.test_train import FAST_TRAIN

pytest.importorskip("mlflow")

HIL = Path(sys.executable).with_name("hil")


def _train_process(root: Path, datasets: Path, uri: str, epochs: int) -> subprocess.Popen[str]:
    """``hil train`` of D1 in a subprocess, in-process fits (one worker), logging to ``uri``."""
    root.mkdir(parents=True, exist_ok=True)
    params = {
        "train": {**FAST_TRAIN, "epochs": epochs, "gru_epochs": 20, "folds": 2},
        "runtime": {"workers": 1},
    }
    (root / "params.yaml").write_text(yaml.safe_dump(params))
    env = {
        **os.environ,
        "HIL_ROOT": str(root),
        "PREFECT_HOME": str(root / ".prefect"),
        "MLFLOW_TRACKING_URI": uri,
    }
    env.pop("PREFECT_API_URL", None)
    cmd = [str(HIL), "train", "--dataset", "D1", "--datasets", str(datasets), "--out", str(root / "models")]
    cmd += ["--metrics", str(root / "m.json"), "--plots", str(root / "p.csv"), "--lake", str(root / "lake")]
    return subprocess.Popen(
        cmd, cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def _runs(client: Any) -> tuple[list[Any], list[Any]]:
    """(top-level runs, nested runs) of the training experiment; empty while it does not exist."""
    exp = client.get_experiment_by_name("hil-train")
    if exp is None:
        return [], []
    runs = client.search_runs([exp.experiment_id])
    return (
        [r for r in runs if "mlflow.parentRunId" not in r.data.tags],
        [r for r in runs if "mlflow.parentRunId" in r.data.tags],
    )


def _watch(
    client: Any, proc: subprocess.Popen[str], until: Any, timeout: float = 300
) -> list[tuple[str, int]]:
    """Poll the store while ``proc`` runs: (parent status, most train_loss points of a nested run),
    until ``until(samples)`` holds or the process ends."""
    from mlflow.exceptions import MlflowException

    samples: list[tuple[str, int]] = []
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline and not until(samples):
        try:
            parents, kids = _runs(client)
            if parents and kids:
                n = max(len(client.get_metric_history(k.info.run_id, "train_loss")) for k in kids)
                samples.append((parents[0].info.status, n))
        except MlflowException:  # the store busy with the writer's transaction: look again
            pass
        time.sleep(0.2)
    return samples


def test_a_training_run_is_live_spans_the_work_and_has_its_dataset_as_input(
    datasets_dir: Path, tmp_path: Path
) -> None:
    from mlflow.tracking import MlflowClient

    from hil.tracking import DIGEST_CHARS, EXPERIMENT_KIND, EXPERIMENT_KIND_TAG, compare_runs

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(uri)
    proc = _train_process(tmp_path / "p", datasets_dir, uri, epochs=300)
    samples = _watch(client, proc, lambda s: False)
    out = proc.communicate(timeout=300)[0]
    assert proc.returncode == 0, out[-3000:]
    running = [n for status, n in samples if status == "RUNNING"]
    # Another process saw the run RUNNING while its metric history grew.
    assert len(set(running)) >= 2 and running == sorted(running), samples

    parents, kids = _runs(client)
    assert len(parents) == 1 and kids
    run = parents[0]
    assert run.info.status == "FINISHED" and all(k.info.status == "FINISHED" for k in kids)
    exp = client.get_experiment_by_name("hil-train")
    assert exp.tags[EXPERIMENT_KIND_TAG] == EXPERIMENT_KIND
    # The run spans the training: its duration is the training's wall time, within 10%.
    duration_s = (run.info.end_time - run.info.start_time) / 1e3
    wall = run.data.metrics["train_wall_s"]
    assert wall <= duration_s <= 1.1 * wall, (duration_s, wall)
    # Every epoch of every nested run's final fit was logged, at its epoch.
    loss = client.get_metric_history(kids[0].info.run_id, "train_loss")
    assert sorted(m.step for m in loss) == list(range(1, 301))

    # The dataset is the run's input: found by its digest (the content hash's head) and by name.
    manifest = json.loads((datasets_dir / "D1" / "manifest.json").read_text())
    digest = manifest["content_hash"][:DIGEST_CHARS]
    found = client.search_runs([exp.experiment_id], filter_string=f"datasets.digest = '{digest}'")
    assert [r.info.run_id for r in found] == [run.info.run_id]
    (ds,) = run.inputs.dataset_inputs
    assert (ds.dataset.name, ds.dataset.digest) == ("D1", digest)
    assert {t.key: t.value for t in ds.tags}["mlflow.data.context"] == "training"
    assert not client.search_runs([exp.experiment_id], filter_string="datasets.digest = 'feedfeedfeedfeed'")
    _, rows = compare_runs(uri=uri, dataset="D1")
    _, none = compare_runs(uri=uri, dataset="D9")
    assert [r["dataset"] for r in rows] == ["D1"] and none == []


def test_an_interrupted_training_run_ends_killed(datasets_dir: Path, tmp_path: Path) -> None:
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(uri)
    proc = _train_process(tmp_path / "p", datasets_dir, uri, epochs=5000)
    samples = _watch(client, proc, lambda s: any(n > 0 for _, n in s))
    assert proc.poll() is None and samples, "training ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    out = proc.communicate(timeout=120)[0]
    assert proc.returncode != 0, out[-2000:]
    parents, kids = _runs(client)
    assert [p.info.status for p in parents] == ["KILLED"], out[-2000:]
    assert kids and {k.info.status for k in kids} == {"KILLED"}


def test_existing_experiments_are_marked_as_model_training(tmp_path: Path) -> None:
    from mlflow.tracking import MlflowClient

    from hil.tracking import EXPERIMENT_KIND, EXPERIMENT_KIND_TAG, Tracker

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(uri)
    exp_id = client.create_experiment("hil-train")  # as a project made before the tag was set
    assert EXPERIMENT_KIND_TAG not in client.get_experiment(exp_id).tags
    Tracker(uri=uri).start("probe")
    assert client.get_experiment(exp_id).tags[EXPERIMENT_KIND_TAG] == EXPERIMENT_KIND


def test_each_trial_is_logged_to_the_execution_run_as_it_finishes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A trials task logs each trial's outcome when the trial ends, not its chunk's at the end."""
    from mlflow.tracking import MlflowClient

    import hil.robot.trials as trials
    from flows.execute import TrialChunk, trials_task
    from hil.config import Params
    from hil.robot.sources import replay_source
    from hil.task import ORIGINAL_LOCATION, Task
    from hil.tracking import EXECUTE_EXPERIMENT, Tracker

    ep, tp = Params().execute, Params().trajectory
    task = Task(location=ORIGINAL_LOCATION, tile=ep.tile)
    specs = trials.trial_specs(ep, tp, task, replay_source(ep, task, "sim:2"), 3, 0)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(uri)
    key = "execute.original.trial_success"
    seen: list[int] = []  # how many trials the store held as each trial started
    run_trial = trials.run_trial

    def watched(spec: Any) -> Any:
        seen.append(len(client.get_metric_history(xrun.run_id, key)))
        return run_trial(spec)

    monkeypatch.setattr(trials, "run_trial", watched)
    with Tracker(uri=uri, experiment=EXECUTE_EXPERIMENT).execution("D1", ep, tmp_path / "no-model") as xrun:
        records = trials_task.fn(TrialChunk(specs, xrun.live("original")))
    assert seen == [0, 1, 2]
    points = sorted(client.get_metric_history(xrun.run_id, key), key=lambda p: p.step)
    assert [(p.step, p.value) for p in points] == [(r.trial, float(r.success)) for r in records]
    errors = client.get_metric_history(xrun.run_id, "execute.original.placement_error_m")
    assert len(errors) == sum(r.placement_error_m is not None for r in records)
