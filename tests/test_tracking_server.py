"""MLflow for a team: with ``MLFLOW_TRACKING_URI=http://...`` the runs go to an ``mlflow server``
whose artifacts live on S3 (here a real server process on 127.0.0.1 with the moto server as its
artifact store)."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import free_port
from tests.test_train import fast_params


@contextlib.contextmanager
def server_process(
    cmd: list[str],
    url: str,
    health: str,
    log_path: Path,
    cwd: Path | None = None,
    env: dict[str, str] | None = None,
) -> Iterator[str]:
    """Run ``cmd`` (a server on ``url``) until the block ends; yields ``url`` once ``url + health``
    answers (within 120 s, or the test fails with the server's log)."""
    log = open(log_path, "w")  # noqa: SIM115  (closed below)
    proc = subprocess.Popen(
        cmd,
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=cwd,
        env={**os.environ, "AWS_EC2_METADATA_DISABLED": "true", **(env or {})},
    )
    try:
        deadline = time.monotonic() + 120
        while True:  # bounded: the server is up within 120 s or the test fails
            try:
                urllib.request.urlopen(f"{url}{health}", timeout=2)
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    log.flush()
                    raise RuntimeError(log_path.read_text()[-3000:]) from None
                time.sleep(0.5)
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


def mlflow_exe() -> str:
    return shutil.which("mlflow") or str(Path(sys.executable).with_name("mlflow"))


@contextlib.contextmanager
def serving(
    args: list[str], log_path: Path, cwd: Path | None = None, env: dict[str, str] | None = None
) -> Iterator[str]:
    """Run ``mlflow server ARGS`` on a free 127.0.0.1 port until the block ends; yields its URL."""
    port = free_port()
    cmd = [mlflow_exe(), "server", "--host", "127.0.0.1", "--port", str(port), "--workers", "1", *args]
    with server_process(cmd, f"http://127.0.0.1:{port}", "/health", log_path, cwd, env) as url:
        yield url


@pytest.fixture()
def mlflow_server(s3_endpoint: str, s3_bucket: str, tmp_path: Path) -> Iterator[tuple[str, str]]:
    """``(tracking URI, bucket)`` of an ``mlflow server`` storing artifacts under ``s3://bucket/mlflow``."""
    args = ["--backend-store-uri", f"sqlite:///{tmp_path / 'server.db'}"]
    args += ["--artifacts-destination", f"s3://{s3_bucket}/mlflow"]
    with serving(args, tmp_path / "mlflow-server.log", env={"MLFLOW_S3_ENDPOINT_URL": s3_endpoint}) as url:
        yield url, s3_bucket


def test_training_runs_and_policies_reach_a_shared_server_with_s3_artifacts(
    mlflow_server: tuple[str, str], s3_endpoint: str, datasets_dir: Path, tmp_path: Path
) -> None:
    import boto3
    from mlflow.tracking import MlflowClient

    from hil.config import flatten
    from hil.tracking import REGISTERED_MODEL, Tracker
    from hil.train import train_one

    uri, bucket = mlflow_server
    params = fast_params(epochs=10, folds=2, gru_epochs=10)
    result = train_one(params.train, "D1", datasets_dir, tmp_path / "models")
    version = Tracker(uri=uri).log_training(result, flatten(params))
    client = MlflowClient(uri)
    mv = client.get_model_version(REGISTERED_MODEL, str(version))
    run = client.get_run(mv.run_id)
    assert run.data.tags["dataset_hash"] == result.tags["dataset_hash"]
    assert run.info.artifact_uri.startswith("mlflow-artifacts:")  # served by the tracking server
    keys = [
        o["Key"]
        for page in boto3.client("s3", endpoint_url=s3_endpoint)
        .get_paginator("list_objects_v2")
        .paginate(Bucket=bucket, Prefix="mlflow/")
        for o in page.get("Contents", [])
    ]
    assert any(k.endswith("policy/MANIFEST.sha256") and mv.run_id in k for k in keys), keys[:10]
    local = client.download_artifacts(
        mv.run_id, "model/artifacts/policy/MANIFEST.sha256", str(tmp_path / "dl")
    )
    assert Path(local).read_bytes() == (tmp_path / "models" / "D1" / "MANIFEST.sha256").read_bytes()


def test_a_copied_project_still_opens_its_artifacts(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The embedded store's artifacts are addressed relative to the project, so a copy of the
    project (the original deleted) opens them: through the client, the registry, and the UI's
    server started in the copy."""
    import mlflow
    from mlflow.tracking import MlflowClient

    from hil.tracking import Tracker

    original, copy = tmp_path / "original", tmp_path / "copy"
    (original / "src").mkdir(parents=True)
    (original / "src" / "policy.json").write_text('{"kind": "probe"}')
    monkeypatch.setenv("HIL_ROOT", str(original))
    monkeypatch.chdir(original)
    tracker = Tracker(uri=f"sqlite:///{original / 'mlflow.db'}")
    run_id = tracker.start("train-D1")
    tracker.log_artifacts(run_id, original / "src", "policy")
    version = tracker.register(run_id, "policy")
    tracker.end(run_id)
    assert version == 1
    assert str(original) not in MlflowClient(tracker.uri).get_run(run_id).info.artifact_uri

    shutil.copytree(original, copy, ignore=shutil.ignore_patterns("src"))
    shutil.rmtree(original)
    monkeypatch.setenv("HIL_ROOT", str(copy))
    monkeypatch.chdir(copy)
    uri = f"sqlite:///{copy / 'mlflow.db'}"
    got = Path(MlflowClient(uri).download_artifacts(run_id, "policy", str(tmp_path / "dl")))
    assert json.loads((got / "policy.json").read_text()) == {"kind": "probe"}
    mlflow.set_tracking_uri(uri)
    model = Path(
        mlflow.artifacts.download_artifacts("models:/hil-ceiling/1", dst_path=str(tmp_path / "model"))
    )
    assert json.loads((model / "policy.json").read_text()) == {"kind": "probe"}

    monkeypatch.delenv("HIL_ROOT")  # the UI's server finds the project as `mlflow ui` would: started in it
    with serving(["--backend-store-uri", "sqlite:///mlflow.db"], tmp_path / "ui.log", cwd=copy) as url:
        q = f"{url}/get-artifact?path=policy/policy.json&run_uuid={run_id}"
        with urllib.request.urlopen(q, timeout=30) as resp:
            assert json.loads(resp.read()) == {"kind": "probe"}
