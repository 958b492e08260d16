"""Soak: many lake pushes through a fault-injecting proxy; nothing lost, nothing duplicated.

Run: ``.venv/bin/python bench/faults.py [--pushes 1000] [--rate 0.05] [--retries 3]``. Starts
``moto_server`` on a free loopback port, puts :class:`tests.faults.proxy.FaultProxy` in front of
it, and pushes ``--pushes`` distinct small demo bags through ``hil.lake.push_bag`` (the code
``hil lake push`` runs) while the proxy injects a fault into ``--rate`` of all requests: connections
cut before or after the server acted, stalls, 503 and 500 answers. Then it reads the bucket
directly (not through the proxy) and verifies every object (:func:`hil.lake.integrity.deep_check`).

Reported: pushes, requests, faults injected by kind, retries botocore made (from each call's
``RetryAttempts``), the most retries any one call needed (at most ``lake.retries`` for every call
to succeed), pushes that failed, demos lost (pushed but not in the lake, or damaged), demos
duplicated (more than one record, or objects no record lists), wall time. Prints a table and
writes ``bench/results/faults.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


from bench._common import local_s3_environment, start_moto, write_bag  # noqa: E402

local_s3_environment()
from hil.lake import push_bag  # noqa: E402
from hil.lake.integrity import deep_check  # noqa: E402
from hil.lake.s3 import S3Store  # noqa: E402
from hil.lake.store import LakeError  # noqa: E402
from tests.faults.proxy import FaultProxy  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "faults.json"


def soak(endpoint: str, pushes: int, rate: float, retries: int, work: Path, seed: int = 0) -> dict[str, Any]:
    """Push ``pushes`` bags through a proxy injecting faults at ``rate``; verify the lake after."""
    import boto3

    bucket = f"soak-{seed}-{int(time.time() * 1000) % 10**9}"
    boto3.client("s3", endpoint_url=endpoint).create_bucket(Bucket=bucket)
    bags = [write_bag(work / f"demo{i:05d}.bag", 2000, seed * 1_000_000 + i) for i in range(pushes)]
    proxy = FaultProxy(endpoint, rate=rate, seed=seed, stall_s=1.5).start()
    attempts: Counter[int] = Counter()
    try:
        store = S3Store(bucket, "hil", endpoint_url=proxy.url, retries=retries, timeout_s=1.0)

        def count(parsed: Any = None, **_: Any) -> None:
            meta = (parsed or {}).get("ResponseMetadata", {}) if isinstance(parsed, dict) else {}
            attempts[int(meta.get("RetryAttempts", 0))] += 1

        store.client.meta.events.register("after-call.s3", count)
        failed: list[str] = []
        t0 = time.perf_counter()
        for b in bags:
            try:
                push_bag(store, b)
            except (LakeError, OSError, ValueError) as e:
                failed.append(f"{b.name}: {e}")
        wall = time.perf_counter() - t0
    finally:
        proxy.stop()
    direct = S3Store(bucket, "hil", endpoint_url=endpoint)
    report = deep_check(direct)
    keys = direct.list("demos/")
    from hil.ingest import sha256_of_bag

    want = {sha256_of_bag(b) for b in bags}
    have = {k[len("demos/") : -len(".json")] for k in keys if k.endswith(".json")}
    damaged = {f.owner.split(":", 1)[1] for f in report.findings if f.owner.startswith("demo:")}
    orphans = [f.key for f in report.findings if f.problem == "orphan"]
    return {
        "pushes": pushes,
        "fault_rate": rate,
        "lake_retries": retries,
        "requests": proxy.requests,
        "faults_injected": sum(proxy.counts.values()),
        "faults_by_kind": dict(sorted(proxy.counts.items())),
        "calls": sum(attempts.values()),
        "retries_made": sum(k * v for k, v in attempts.items()),
        "max_retries_one_call": max(attempts, default=0),
        "pushes_failed": len(failed),
        "lost": len((want - have) | (want & damaged)),
        "duplicated": len(have - want) + len(orphans),
        "objects_verified": report.checked,
        "wall_s": round(wall, 2),
        "failures": failed[:10],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pushes", type=int, default=1000)
    ap.add_argument("--rate", type=float, default=0.05)
    ap.add_argument("--retries", type=int, default=3)
    args = ap.parse_args()
    proc, endpoint = start_moto()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            res = soak(endpoint, args.pushes, args.rate, args.retries, Path(tmp))
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    width = max(len(k) for k in res)
    print(f"{'soak':<{width}}  value")
    for k, v in res.items():
        print(f"{k:<{width}}  {v}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(
        json.dumps({"server": "moto_server (loopback) behind tests/faults/proxy.py", **res}, indent=1)
    )
    print(f"wrote {RESULTS}")
    if res["lost"] or res["duplicated"] or res["pushes_failed"]:
        sys.exit(1)


if __name__ == "__main__":
    main()
