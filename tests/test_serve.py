"""A real Prefect server on 127.0.0.1, `hil serve`, and a deployment run started through the API."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import free_port, wait_http
from tests.test_pipeline import BIN, make_project


def _stop(proc: subprocess.Popen[bytes]) -> None:
    # Prefect's background servers ignore SIGINT: stop the whole process group with SIGTERM.
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=20)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        os.killpg(proc.pid, signal.SIGKILL)


@pytest.mark.flow
@pytest.mark.slow
def test_served_deployment_run_started_through_the_api_completes(tmp_path: Path) -> None:
    env = make_project(tmp_path)
    port = free_port()
    api = f"http://127.0.0.1:{port}/api"
    env.update({"PREFECT_API_URL": api, "PREFECT_RUNNER_POLL_FREQUENCY": "1"})
    logs = tmp_path / "logs"
    logs.mkdir()
    server = subprocess.Popen(
        [str(BIN / "prefect"), "server", "start", "--host", "127.0.0.1", "--port", str(port)],
        cwd=tmp_path,
        env=env,
        stdout=(logs / "server.log").open("wb"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    served = None
    try:
        wait_http(f"{api}/health", 90)
        served = subprocess.Popen(
            [str(BIN / "hil"), "serve"],
            cwd=tmp_path,
            env=env,
            stdout=(logs / "serve.log").open("wb"),
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        trigger = (
            "import time\n"
            "from prefect.deployments import run_deployment\n"
            "from prefect.exceptions import ObjectNotFound\n"
            "for _ in range(120):\n"
            "    try:\n"
            "        run = run_deployment('report/hil', timeout=180, poll_interval=1)\n"
            "        break\n"
            "    except ObjectNotFound:\n"
            "        time.sleep(1)\n"
            "print(run.state.type.value)\n"
        )
        out = subprocess.run(
            [sys.executable, "-c", trigger],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert out.returncode == 0, out.stderr[-3000:]
        assert out.stdout.strip().splitlines()[-1] == "COMPLETED", (
            out.stdout,
            (logs / "serve.log").read_text()[-3000:],
        )
        assert (tmp_path / "reports" / "index.html").is_file()
    finally:
        if served is not None:
            _stop(served)
        _stop(server)
