"""The fault corpus (:mod:`tests.faults.cases`) as one parametrized test, and its tally.

Every case: the exit code it states; no traceback in stdout or stderr; for a failure, one
``error:`` line on stderr naming the culprit; the protected good outputs byte for byte unchanged;
and the case's own check of what "handled, nothing lost" means. The tally printed at the end of the
session counts cases, tracebacks, silent-wrong answers (a wrong exit code, a missing or vague
message, a wrong result) and data lost (a protected output changed).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import free_port, wait_http
from tests.faults.cases import CASES, SECRET, Case
from tests.faults.proxy import FaultProxy
from tests.faults.workspace import BIN, Servers, Workspace, build_golden, copy_golden, tree_hashes

TALLY: dict[str, list[str]] = {"cases": [], "tracebacks": [], "silent_wrong": [], "data_lost": []}


@pytest.fixture(scope="session")
def golden(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("golden") / "project"
    build_golden(root)
    return root


@pytest.fixture(scope="session")
def prefect_api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A real Prefect API server shared by the corpus's flow cases (a temporary one costs seconds)."""
    home = tmp_path_factory.mktemp("prefect")
    port = free_port()
    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    env.pop("PREFECT_API_URL", None)
    log = (home / "server.log").open("wb")
    proc = subprocess.Popen(
        [
            str(BIN / "prefect"),
            "server",
            "start",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--no-services",
        ],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    api = f"http://127.0.0.1:{port}/api"
    try:
        wait_http(f"{api}/health", timeout=120)
        yield api
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)


@pytest.fixture(scope="session")
def proxy(s3_endpoint: str) -> Iterator[FaultProxy]:
    p = FaultProxy(s3_endpoint, stall_s=3.0).start()
    try:
        yield p
    finally:
        p.stop()


def _tracebacks(text: str) -> bool:
    return "Traceback (most recent call last)" in text


def _run(c: Case, ws: Workspace, proxy: FaultProxy) -> None:
    if c.setup is not None:
        c.setup(ws)
    before = {rel: tree_hashes(ws.root, rel) for rel in c.protect}
    proxy.reset()
    proxy.force(*c.faults)
    r = c.run(ws) if c.run is not None else ws.run(list(c.argv), env=c.env)
    TALLY["cases"].append(c.id)
    problems = []
    if _tracebacks(r.text):
        TALLY["tracebacks"].append(c.id)
        problems.append("traceback printed")
    wrong = []
    if r.code != c.code:
        wrong.append(f"exit code {r.code}, expected {c.code}")
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
    if c.code not in (0, 130, 143) and c.culprit and not any(re.search(c.culprit, ln) for ln in errors):
        wrong.append(f"no error line matching {c.culprit!r}; error lines: {errors}")
    if c.code in (1, 2) and not errors:
        wrong.append("no error line on stderr")
    if SECRET in r.text:
        wrong.append("the secret key was printed")
    if c.check is not None and not wrong:
        try:
            c.check(ws, r)
        except AssertionError as e:
            wrong.append(f"check: {e}")
    if wrong:
        TALLY["silent_wrong"].append(c.id)
        problems += wrong
    lost = [rel for rel in c.protect if tree_hashes(ws.root, rel) != before[rel]]
    if lost:
        TALLY["data_lost"].append(c.id)
        problems.append(f"good outputs changed: {lost}")
    assert not problems, (
        f"{c.id}: "
        + "; ".join(problems)
        + f"\n--- stdout\n{r.stdout[-2000:]}\n--- stderr\n{r.stderr[-3000:]}"
    )


@pytest.mark.faults
@pytest.mark.parametrize("c", CASES, ids=[c.id for c in CASES])
def test_fault(
    c: Case,
    golden: Path,
    tmp_path: Path,
    s3_endpoint: str,
    proxy: FaultProxy,
    prefect_api: str,
) -> None:
    ws = Workspace(copy_golden(golden, tmp_path / "ws"), Servers(s3_endpoint, proxy, prefect_api))
    ws.env["HIL_GOLDEN"] = str(golden)
    ws.env["AWS_SECRET_ACCESS_KEY"] = SECRET
    if c.s3:
        ws.make_bucket()
        ws.env["HIL_LAKE_URL"] = ws.s3_url
    if c.proxy:
        ws.env["AWS_ENDPOINT_URL"] = proxy.url
    try:
        _run(c, ws, proxy)
    finally:
        shutil.rmtree(ws.root, ignore_errors=True)


def test_corpus_is_large_and_covers_every_category() -> None:
    cats = {c.category for c in CASES}
    assert len(CASES) >= 100, len(CASES)
    assert {"params", "lake-url", "s3", "lake", "ingest", "models", "interrupt", "secrets", "outputs"} <= cats
    assert len({c.id for c in CASES}) == len(CASES), "case ids must be unique"


def tally_line() -> str | None:
    """The corpus's tally for the terminal summary (None when no case ran)."""
    if not TALLY["cases"]:
        return None
    return (
        f"fault corpus: {len(TALLY['cases'])} cases, {len(TALLY['tracebacks'])} tracebacks, "
        f"{len(TALLY['silent_wrong'])} silent-wrong, {len(TALLY['data_lost'])} data lost"
        + (
            f" (failing: {sorted(set(TALLY['tracebacks'] + TALLY['silent_wrong'] + TALLY['data_lost']))})"
            if TALLY["tracebacks"] or TALLY["silent_wrong"] or TALLY["data_lost"]
            else ""
        )
    )


@pytest.mark.faults
@pytest.mark.slow
def test_soak_of_pushes_through_injected_faults_loses_and_duplicates_nothing(
    s3_endpoint: str, tmp_path: Path
) -> None:
    """1,000 pushes while 5 % of all requests meet a cut connection, a stall or a 5xx answer: every
    push succeeds within lake.retries per request, and the lake holds each demo exactly once."""
    from bench.faults import soak

    res = soak(s3_endpoint, pushes=1000, rate=0.05, retries=3, work=tmp_path)
    print(f"soak: {res}")
    assert res["faults_injected"] >= 100  # the faults really happened
    assert res["pushes_failed"] == 0, res["failures"]
    assert res["lost"] == 0 and res["duplicated"] == 0
    assert res["max_retries_one_call"] <= 3
    assert res["objects_verified"] == 2000
