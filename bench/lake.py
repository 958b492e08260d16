"""Lake push/pull throughput through S3Store vs bare boto3, on a local moto server; listing speed.

Run: ``.venv/bin/python bench/lake.py [--repeats N] [--list-n N]``. Starts ``moto_server`` from the
venv on a free loopback port and stops it (by PID) at the end. Prints a table and writes the same
figures to ``bench/results/lake.json``.

What is compared, for the same bag bytes on the same server:
- push: ``push_bag`` (content hash, bag read for task/provenance, conditional PUTs of bag and
  metadata) vs one ``put_object`` of the bag bytes.
- pull: ``pull`` (list + metadata read + download + sha256 verify + atomic file write) vs one
  ``get_object`` written to a file.
MB/s are payload megabytes (1e6 bytes) per wall-clock second, median over repeats.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


from bench._common import local_s3_environment, start_moto, write_bag  # noqa: E402

local_s3_environment()
from hil.lake import DemoQuery, S3Store, list_demos, pull, push_bag  # noqa: E402
from hil.lake.records import DemoFile, DemoRecord  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "lake.json"


def timed(fn: Callable[[], Any]) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def bench_case(
    name: str, bags: list[Path], endpoint: str, bucket: str, repeats: int, work: Path
) -> dict[str, Any]:
    """Median push/pull seconds for ``bags`` through the lake and through bare boto3."""
    import boto3

    client = boto3.client("s3", endpoint_url=endpoint)
    total = sum(p.stat().st_size for p in bags)
    data = [p.read_bytes() for p in bags]
    lake_push, lake_pull, raw_push, raw_pull = [], [], [], []
    # One warmed client for both sides, so neither pays client construction or model loading.
    lake_client = S3Store(bucket, "warmup", endpoint_url=endpoint).client
    lake_client.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix="warmup/").build_full_result()
    client.head_bucket(Bucket=bucket)
    for r in range(repeats):
        prefix = f"{name}-{r}-{uuid.uuid4().hex[:6]}"
        store = S3Store(bucket, f"lake/{prefix}", client=lake_client)
        lake_push.append(timed(lambda store=store: [push_bag(store, p) for p in bags]))
        out = work / f"pull-{prefix}"
        lake_pull.append(timed(lambda store=store, out=out: pull(store, out, DemoQuery())))
        shutil.rmtree(out)

        def raw_put(prefix: str = prefix) -> None:
            for i, b in enumerate(data):
                client.put_object(Bucket=bucket, Key=f"raw/{prefix}/{i}.bag", Body=b)

        def raw_get(prefix: str = prefix) -> None:
            d = work / f"raw-{prefix}"
            d.mkdir()
            for i in range(len(data)):
                body = client.get_object(Bucket=bucket, Key=f"raw/{prefix}/{i}.bag")["Body"].read()
                (d / f"{i}.bag").write_bytes(body)
            shutil.rmtree(d)

        raw_push.append(timed(raw_put))
        raw_pull.append(timed(raw_get))
    med = statistics.median
    mb = total / 1e6
    row = {
        "case": name,
        "bags": len(bags),
        "total_mb": round(mb, 3),
        "lake_push_mb_s": round(mb / med(lake_push), 2),
        "boto3_put_mb_s": round(mb / med(raw_push), 2),
        "lake_pull_mb_s": round(mb / med(lake_pull), 2),
        "boto3_get_mb_s": round(mb / med(raw_pull), 2),
        "lake_push_s": round(med(lake_push), 4),
        "lake_pull_s": round(med(lake_pull), 4),
    }
    row["push_ratio"] = round(row["lake_push_mb_s"] / row["boto3_put_mb_s"], 3)
    row["pull_ratio"] = round(row["lake_pull_mb_s"] / row["boto3_get_mb_s"], 3)
    return row


def bench_listing(endpoint: str, bucket: str, n: int, repeats: int, work: Path) -> dict[str, Any]:
    """Seconds for ``list_demos`` over ``n`` metadata objects: cold (8 threads, 1 thread) and warm cache."""
    prefix = f"listing-{uuid.uuid4().hex[:6]}"
    store = S3Store(bucket, prefix, endpoint_url=endpoint)
    # Drawn up front: a Generator must not be shared between the writer threads.
    xs = np.random.default_rng(0).uniform(2.0, 5.0, size=n)

    def put_one(i: int) -> None:
        demo_id = f"{i:064x}"
        rec = DemoRecord(
            demo_id=demo_id,
            kind="ros1",
            layout="file",
            source=f"demo-{i}.bag",
            files=(DemoFile(key=f"demos/{demo_id}.bag", path="", size=1000, sha256=demo_id),),
            size=1000,
            site=f"site-{i % 7}",
            demonstrator=f"worker-{i % 13}",
            tile="2x2" if i % 3 else "1x1",
            location=(float(xs[i]), 1.5, 2.0),
            n_cells=1,
            recorded_at="2026-01-01T00:00:00+00:00",
            pushed_at="2026-01-01T00:00:01+00:00",
        )
        store.put_bytes(rec.meta_key, json.dumps(rec.to_json()).encode())

    with ThreadPoolExecutor(8) as pool:
        list(pool.map(put_one, range(n)))
    cold8 = [timed(lambda: list_demos(store, workers=8)) for _ in range(repeats)]
    cold1 = timed(lambda: list_demos(store, workers=1))
    cached = S3Store(bucket, prefix, endpoint_url=endpoint, cache_dir=work / "meta-cache")
    fill = timed(lambda: list_demos(cached, workers=8))
    warm = [timed(lambda: list_demos(cached, workers=8)) for _ in range(repeats)]
    tq = timed(lambda: list_demos(cached, tile="2x2", near=(2.95, 1.5, 2.0), radius=0.8, workers=8))
    got = len(list_demos(cached, workers=8))
    if got != n:
        raise RuntimeError(f"listing returned {got} records, expected {n}")
    med = statistics.median
    return {
        "metadata_objects": n,
        "cold_s_8_threads": round(med(cold8), 3),
        "cold_s_1_thread": round(cold1, 3),
        "cache_fill_s": round(fill, 3),
        "warm_cache_s": round(med(warm), 3),
        "warm_filtered_query_s": round(tq, 3),
        "cold_records_per_s_8_threads": round(n / med(cold8), 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--list-n", type=int, default=1500)
    args = ap.parse_args()
    import boto3

    import hil.ingest  # noqa: F401 - imported once up front so no timed push pays for pandas' import

    proc, endpoint = start_moto()
    work = Path(tempfile.mkdtemp(prefix="hil-bench-lake-"))
    try:
        bucket = "hil-bench"
        boto3.client("s3", endpoint_url=endpoint).create_bucket(Bucket=bucket)
        cases = {
            "1 MB bag": [write_bag(work / "one-mb.bag", 1_000_000, seed=1)],
            "20 MB bag": [write_bag(work / "twenty-mb.bag", 20_000_000, seed=2)],
            "100 small bags": [
                write_bag(work / f"small-{i:03d}.bag", 20_000, seed=100 + i) for i in range(100)
            ],
        }
        rows = [bench_case(name, bags, endpoint, bucket, args.repeats, work) for name, bags in cases.items()]
        listing = bench_listing(endpoint, bucket, args.list_n, args.repeats, work)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        shutil.rmtree(work, ignore_errors=True)

    cols = [
        "case",
        "bags",
        "total_mb",
        "lake_push_mb_s",
        "boto3_put_mb_s",
        "push_ratio",
        "lake_pull_mb_s",
        "boto3_get_mb_s",
        "pull_ratio",
    ]
    widths = [16, 5, 9, 15, 15, 11, 15, 15, 11]
    print(f"S3Store (push_bag/pull) vs bare boto3 put_object/get_object on moto, median of {args.repeats}")
    print(
        "".join(f"{c:>{w}}" if i else f"{c:<{w}}" for i, (c, w) in enumerate(zip(cols, widths, strict=True)))
    )
    for row in rows:
        print(
            "".join(
                f"{row[c]!s:>{w}}" if i else f"{row[c]!s:<{w}}"
                for i, (c, w) in enumerate(zip(cols, widths, strict=True))
            )
        )
    print()
    print(f"list_demos over {listing['metadata_objects']} metadata objects (S3Store on moto):")
    print(
        f"  cold, 8 threads : {listing['cold_s_8_threads']:.3f} s ({listing['cold_records_per_s_8_threads']:.0f} records/s)"
    )
    print(f"  cold, 1 thread  : {listing['cold_s_1_thread']:.3f} s")
    print(f"  cache fill      : {listing['cache_fill_s']:.3f} s")
    print(
        f"  warm ETag cache : {listing['warm_cache_s']:.3f} s (filtered tile=2x2 near (2.95, 1.5, 2.0) r=0.8 m: "
        f"{listing['warm_filtered_query_s']:.3f} s)"
    )
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(
        json.dumps(
            {
                "server": "moto_server (loopback)",
                "repeats": args.repeats,
                "throughput": rows,
                "listing": listing,
            },
            indent=1,
        )
        + "\n"
    )
    print(f"\nwrote {RESULTS.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
