"""Shared fixtures: a real moto S3 server on 127.0.0.1, the shared real-bag set, env hygiene."""

from __future__ import annotations

import logging
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

# Never probe cloud metadata; never phone home; dummy credentials for the local server only.
for _k, _v in {
    "AWS_EC2_METADATA_DISABLED": "true",
    "AWS_ACCESS_KEY_ID": "testing",
    "AWS_SECRET_ACCESS_KEY": "testing",
    "AWS_DEFAULT_REGION": "us-east-1",
    "DVC_NO_ANALYTICS": "1",
    "DO_NOT_TRACK": "true",
    "MLFLOW_DISABLE_TELEMETRY": "true",
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "90",
}.items():
    os.environ[_k] = _v
os.environ.pop("HIL_LAKE_URL", None)

PROJECT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HIL_SHARED_DIR", PROJECT.parent / "shared"))


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (for a server a test starts)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_http(url: str, timeout: float = 20.0) -> None:
    """Return once ``url`` answers an HTTP request; raise if it does not within ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            urllib.request.urlopen(url, timeout=1)
            return
        except Exception:
            time.sleep(0.1)
    raise RuntimeError(f"server at {url} did not answer within {timeout} s")


@pytest.fixture(scope="session")
def s3_endpoint() -> Iterator[str]:
    """URL of a real S3-compatible server: ``$HIL_TEST_S3_ENDPOINT`` (started by .ci/run) or our own."""
    given = os.environ.get("HIL_TEST_S3_ENDPOINT")
    if given:
        yield given
        return
    exe = shutil.which("moto_server") or str(Path(sys.executable).with_name("moto_server"))
    port = free_port()
    proc = subprocess.Popen(
        [exe, "-H", "127.0.0.1", "-p", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_http(url)
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.fixture()
def s3_bucket(s3_endpoint: str) -> str:
    """A fresh, empty bucket on the test server; returns its name."""
    import boto3

    name = f"hil-test-{uuid.uuid4().hex[:12]}"
    boto3.client("s3", endpoint_url=s3_endpoint).create_bucket(Bucket=name)
    return name


@pytest.fixture(scope="module")
def datasets_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny synthetic dataset D1 (tests/test_train.py's writer), once per test module."""
    from tests.test_train import small_tasks, write_dataset

    root = tmp_path_factory.mktemp("datasets")
    write_dataset(root / "D1", small_tasks(), seed=0, n_steps=12)
    return root


@pytest.fixture(scope="session")
def replay_evals(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The eval tree of a tiny real `hil execute` run, made once per session: ``D1/original`` with
    two trials of a simulated demonstration's replay (execution.json, trajectories.parquet), and
    ``table3.json`` with its Table-3 cell. Tests that change it work on a copy."""
    import json

    from hil.config import load_params
    from hil.robot.execute import execute_run
    from hil.robot.sources import replay_source
    from hil.task import ORIGINAL_LOCATION, Task

    params = load_params(None, ["runtime.workers=1"])
    task = Task(location=ORIGINAL_LOCATION)
    root = tmp_path_factory.mktemp("eval")
    summary = execute_run(
        params.execute,
        params.trajectory,
        task,
        replay_source(params.execute, task, "sim:1"),
        root / "D1" / "original",
        trials=2,
        seed=3,
    )
    (root / "table3.json").write_text(
        json.dumps({"table3": {"D1": {"original": {**summary.to_json(), "source": "replay"}}}})
    )
    return root


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"no shared material at {SHARED}")
    return SHARED


@pytest.fixture(scope="session")
def real_bags(shared_dir: Path) -> Path:
    d = shared_dir / "real-bags"
    if not d.is_dir():
        pytest.skip(f"no real bags at {d}")
    return d


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    """Print the fault corpus's tally (tests/faults) when it ran."""
    corpus = sys.modules.get("tests.faults.test_corpus")
    line = corpus.tally_line() if corpus is not None else None
    if line:
        terminalreporter.write_line(line)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    # Prefect's temporary API server logs its shutdown at interpreter exit, after pytest has closed
    # the captured streams; without this, logging prints a "Logging error" traceback for it.
    logging.raiseExceptions = False
