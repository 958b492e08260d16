"""The stages on a real Dask cluster: a ``distributed`` scheduler and two workers on 127.0.0.1, with
training and execution run through them, give the same results as the local runner."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import free_port
from tests.test_train import fast_params

pytestmark = pytest.mark.flow


def _dask_exe() -> str:
    return shutil.which("dask") or str(Path(sys.executable).with_name("dask"))


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """``tcp://127.0.0.1:<port>``: a scheduler and two single-threaded workers, as a team would
    start them (``dask scheduler`` / ``dask worker``), stopped after the module."""
    pytest.importorskip("distributed")
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    logs = tmp_path_factory.mktemp("dask")
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    procs = [
        subprocess.Popen(
            [_dask_exe(), "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            stdout=subprocess.DEVNULL,
            stderr=open(logs / "scheduler.log", "w"),  # noqa: SIM115  (closed with the process)
            env=env,
        )
    ]
    try:
        from distributed import Client

        for i in range(2):
            procs.append(
                subprocess.Popen(
                    [
                        _dask_exe(),
                        "worker",
                        address,
                        "--host",
                        "127.0.0.1",
                        "--nthreads",
                        "1",
                        "--no-dashboard",
                        "--name",
                        f"w{i}",
                    ],
                    stdout=subprocess.DEVNULL,
                    stderr=open(logs / f"worker{i}.log", "w"),  # noqa: SIM115
                    env=env,
                )
            )
        deadline = time.monotonic() + 60
        while True:  # bounded: the cluster comes up within a minute or the test fails
            try:
                with Client(address, timeout=5) as c:
                    c.wait_for_workers(2, timeout=max(1.0, deadline - time.monotonic()))
                break
            except (OSError, TimeoutError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def _train(tmp: Path, datasets: Path, overrides: list[str], track: bool = False) -> object:
    from flows.train import train_flow
    from hil.config import params_from_dict, parse_overrides

    params = fast_params(epochs=20, gru_epochs=20, folds=2)
    params = params_from_dict({**params.model_dump(mode="json"), **parse_overrides(overrides)})
    train_flow(
        params=params,
        datasets=["D1"],
        datasets_dir=str(datasets),
        out=str(tmp / "models"),
        metrics_path=str(tmp / "m.json"),
        plots_path=str(tmp / "p.csv"),
        lake_url=str(tmp / "lake"),
        track=track,
    )
    return _without_clock(json.loads((tmp / "m.json").read_text())["D1"])


def _without_clock(d: object) -> object:
    """The record less its wall-clock figures (how long a fit took is the only thing a runner may change)."""
    if isinstance(d, dict):
        return {k: _without_clock(v) for k, v in d.items() if k not in ("train_time_s", "wall_s")}
    return d


def test_training_on_a_dask_cluster_gives_the_local_metrics(
    dask_cluster: str, datasets_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "prefect"))
    local = _train(tmp_path / "local", datasets_dir, ["runtime.task_runner=local", "runtime.workers=1"])
    monkeypatch.setenv("HIL_DASK_ADDRESS", dask_cluster)  # overrides runtime.dask_address
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    on_dask = _train(
        tmp_path / "dask",
        datasets_dir,
        ["runtime.task_runner=dask", "runtime.workers=2", "runtime.dask_address=tcp://nowhere:1"],
        track=True,
    )
    assert on_dask == local
    a = (tmp_path / "local" / "models" / "D1" / "MANIFEST.sha256").read_text()
    b = (tmp_path / "dask" / "models" / "D1" / "MANIFEST.sha256").read_text()
    assert a == b  # the same model, byte for byte
    # The fits on the workers logged to the run they were handed: every epoch of every final fit.
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("hil-train").experiment_id])
    (top,) = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    kids = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    assert kids and all(r.info.status == "FINISHED" for r in runs)
    trained_until_ms = top.info.start_time + 1e3 * top.data.metrics["train_wall_s"]
    for k in kids:
        points = client.get_metric_history(k.info.run_id, "train_loss")
        assert sorted(p.step for p in points) == list(range(1, 21)), k.data.tags["primitive"]
        assert max(p.timestamp for p in points) <= trained_until_ms  # written while training, not after


def test_execution_on_a_dask_cluster_gives_the_local_trials(
    dask_cluster: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from flows.execute import execute_task_flow
    from hil.robot.execute import EXECUTION_FILE
    from hil.task import ORIGINAL_LOCATION

    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "prefect"))
    runs = {}
    for name, runtime in (
        ("local", ["runtime.workers=1"]),
        ("dask", ["runtime.task_runner=dask", "runtime.workers=2", f"runtime.dask_address={dask_cluster}"]),
    ):
        execute_task_flow(
            location=list(ORIGINAL_LOCATION),
            out=str(tmp_path / name),
            replay="sim:2",
            trials=3,
            overrides=runtime,
        )
        doc = json.loads((tmp_path / name / EXECUTION_FILE).read_text())
        runs[name] = [{k: v for k, v in r.items() if k != "wall_s"} for r in doc["records"]]
    assert len(runs["local"]) == 3
    assert runs["dask"] == runs["local"]
