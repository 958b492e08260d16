"""MLflow for a team: with ``MLFLOW_TRACKING_URI=http://...`` the runs go to an ``mlflow server``
whose artifacts live on S3 (here a real server process on 127.0.0.1 with the moto server as its
artifact store)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.test_train import fast_params


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture()
def mlflow_server(s3_endpoint: str, s3_bucket: str, tmp_path: Path) -> Iterator[tuple[str, str]]:
    """``(tracking URI, bucket)`` of an ``mlflow server`` storing artifacts under ``s3://bucket/mlflow``."""
    port = _free_port()
    exe = shutil.which("mlflow") or str(Path(sys.executable).with_name("mlflow"))
    env = {**os.environ, "MLFLOW_S3_ENDPOINT_URL": s3_endpoint, "AWS_EC2_METADATA_DISABLED": "true"}
    log = open(tmp_path / "mlflow-server.log", "w")  # noqa: SIM115  (closed below)
    proc = subprocess.Popen(
        [
            exe,
            "server",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--workers",
            "1",
            "--backend-store-uri",
            f"sqlite:///{tmp_path / 'server.db'}",
            "--artifacts-destination",
            f"s3://{s3_bucket}/mlflow",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:  # bounded: the server is up within 90 s or the test fails
            try:
                urllib.request.urlopen(f"{url}/health", timeout=2)
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    log.flush()
                    raise RuntimeError((tmp_path / "mlflow-server.log").read_text()[-3000:]) from None
                time.sleep(0.5)
        yield url, s3_bucket
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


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
    local = client.download_artifacts(mv.run_id, "policy/MANIFEST.sha256", str(tmp_path / "dl"))
    assert Path(local).read_bytes() == (tmp_path / "models" / "D1" / "MANIFEST.sha256").read_bytes()
