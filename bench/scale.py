"""Scale: catalog queries at 1,500 / 15,000 / 150,000 demos, push throughput, assembly memory, and
training on the Dask runner at 1 and 2 workers.

Run: ``.venv/bin/python bench/scale.py`` (all parts; ``--parts catalog push assembly train`` picks
some). Starts ``moto_server`` on a free loopback port and stops it at the end. Prints a table per
part and writes the same figures to ``bench/results/scale.json``.

- **catalog**: a lake on the moto server holding N demos. Up to ``--real-max`` (default 15,000)
  they are pushed for real (tiny bags at locations spread over a building: 10 floors of 40 x 40 m,
  through ``push_bags``); above it the benchmark writes the index itself from synthetic records
  (``index.reindex``), since pushing 150,000 bags to one moto process would take an hour. Query:
  ``list_demos(near=..., radius=0.8, tile=2x2)``; cold = a new store with an empty metadata cache,
  warm = the same store again. ``hil lake ls --near`` is also timed as a whole command (process
  start and imports included). The same query over the metadata JSON (the pre-index path) is timed
  at the sizes that were pushed, as the reference.
- **push**: 1,000 small bags through ``push_bags`` (8 threads) against plain boto3 ``put_object``
  of the same bytes, one at a time and from 8 threads, in the same run; and against boto3 putting
  the objects a push writes (each bag and its metadata JSON: two requests per bag).
- **assembly**: dataset D3 assembled from a lake of N demos (``bench/assembly.py``'s synthetic lake),
  each size in a fresh process so its peak RSS is its own; up to ``--load-max`` (15,000) the
  assembled dataset is then read as training reads it (``hil.train.data.load_dataset``, in a fresh
  process too: time per admitted demo and peak RSS).
- **train**: D1-D3 (built by the pipeline's stages, ``bench/train.py``) trained with
  ``runtime.task_runner=dask`` on a local Dask cluster of 1 and 2 single-threaded workers; wall
  time, ratio, and the share of training that runs in parallel tasks (from the ratio, by Amdahl).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._common import T0_NS, local_s3_environment, start_moto, write_bag  # noqa: E402

local_s3_environment()

RESULTS = ROOT / "bench" / "results" / "scale.json"
QUERY = {"near": (20.0, 20.0, 2.0), "radius": 0.8, "tile": "2x2"}


def _location(i: int) -> tuple[float, float, float]:
    rng = random.Random(i)
    if i % 50 == 0:  # a share of demos at the queried task, so every size has hits
        return (20.0 + rng.uniform(-0.3, 0.3), 20.0 + rng.uniform(-0.3, 0.3), 2.0)
    return (rng.uniform(0, 40), rng.uniform(0, 40), 2.0 + 3.0 * rng.randrange(10))


def tiny_bag(path: Path, i: int) -> Path:
    """A 12-message ROS1 demo bag whose task is at :func:`_location` ``(i)``."""
    loc = _location(i)
    task = {"location": list(loc), "tile": "2x2" if i % 3 else "1x1", "n_cells": 1, "site": f"site-{i % 97}"}
    return write_bag(path, 12 * 128, seed=i, task=task, origin=loc, t0=T0_NS + i)


def synthetic_record(i: int) -> Any:
    from hil.lake.records import DemoFile, DemoRecord

    did = uuid.UUID(int=random.Random(i).getrandbits(128)).hex * 2
    loc = _location(i)
    return DemoRecord(
        demo_id=did,
        kind="ros1",
        layout="file",
        source=f"bench-{i}.bag",
        files=(DemoFile(key=f"demos/{did}.bag", path="", size=2000, sha256=did),),
        size=2000,
        site=f"site-{i % 97}",
        tile="2x2" if i % 3 else "1x1",
        location=loc,
        n_cells=1,
        recorded_at="2026-12-01T00:00:00+00:00",
        software_version="bench",
        pushed_at="2026-12-01T00:00:00.000+00:00",
        task={
            "location": list(loc),
            "tile": "2x2" if i % 3 else "1x1",
            "n_cells": 1,
            "site": f"site-{i % 97}",
        },
        purpose="demonstration",
    )


def _new_store(endpoint: str, url: str, cache: Path) -> Any:
    from hil.lake import open_store

    return open_store(url, endpoint, cache_dir=cache)


def _timed(fn: Any) -> tuple[float, Any]:
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def catalog_part(endpoint: str, sizes: list[int], real_max: int, work: Path) -> list[dict[str, Any]]:
    import boto3

    from hil.lake import index, json_records, list_demos, push_bags, query_demos
    from hil.lake.records import DemoQuery

    rows = []
    bucket = f"scale-{uuid.uuid4().hex[:8]}"
    boto3.client("s3", endpoint_url=endpoint).create_bucket(Bucket=bucket)
    bags_dir = work / "bags"
    bags_dir.mkdir()
    pushed = 0
    for n in sorted(sizes):
        url = f"s3://{bucket}/n{n}"
        real = n <= real_max
        t_build = time.perf_counter()
        if real:
            # Bags are pushed for real; each size is its own lake of the first n bags.
            for i in range(pushed, n):
                tiny_bag(bags_dir / f"b{i}.bag", i)
            pushed = max(pushed, n)
            store = _new_store(endpoint, url, work / f"cache-build-{n}")
            done, errors = push_bags(store, [bags_dir / f"b{i}.bag" for i in range(n)], workers=8)
            assert not errors and len(done) == n, errors[:3]
        else:
            store = _new_store(endpoint, url, work / f"cache-build-{n}")
            recs = [synthetic_record(i) for i in range(n)]
            index.reindex(store, lambda recs=recs: recs)
        build_s = time.perf_counter() - t_build
        cold_store = _new_store(endpoint, url, work / f"cache-cold-{n}")
        cold_s, hits = _timed(lambda s=cold_store: list_demos(s, **QUERY))
        warm_s, again = _timed(lambda s=cold_store: list_demos(s, **QUERY))
        assert again == hits
        cli_s = _cli_ls(endpoint, url, work / f"cache-cli-{n}")
        row: dict[str, Any] = {
            "demos": n,
            "pushed_for_real": real,
            "build_s": round(build_s, 2),
            "hits": len(hits),
            "index_cold_s": round(cold_s, 3),
            "index_warm_s": round(warm_s, 3),
            "cli_ls_near_cold_s": round(cli_s, 3),
        }
        if real:
            js = _new_store(endpoint, url, work / f"cache-json-{n}")
            q = DemoQuery(near=QUERY["near"], radius=QUERY["radius"], tile=QUERY["tile"])
            json_s, from_json = _timed(lambda s=js, q=q: query_demos(json_records(s), q))
            assert from_json == hits, "index and JSON disagree"
            row["json_cold_s"] = round(json_s, 3)
        rows.append(row)
        print(f"catalog n={n}: {row}", flush=True)
    return rows


def _cli_ls(endpoint: str, url: str, cache: Path) -> float:
    env = {
        **os.environ,
        "AWS_ENDPOINT_URL": endpoint,
        "HIL_LAKE_URL": url,
    }
    hil = str(Path(sys.executable).with_name("hil"))
    near = [str(v) for v in QUERY["near"]]
    cmd = [
        hil,
        "lake",
        "ls",
        "--near",
        *near,
        "--radius",
        "0.8",
        "--tile",
        "2x2",
        "--set",
        f"lake.cache_dir={cache}",
    ]
    t = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"hil lake ls failed: {proc.stderr[-2000:]}")
    return wall


def push_part(endpoint: str, n: int, work: Path) -> dict[str, Any]:
    """``push_bags`` of ``n`` small bags (8 threads) against plain boto3 puts in the same run: of
    the bags alone, and of the same objects a push writes (each bag and its metadata JSON)."""
    import boto3

    from hil.lake import open_store, push_bags

    d = work / "push"
    d.mkdir()
    bags = [tiny_bag(d / f"p{i}.bag", 10_000_000 + i) for i in range(n)]
    data = [(p.name, p.read_bytes()) for p in bags]
    total = sum(len(b) for _, b in data)
    client = boto3.client("s3", endpoint_url=endpoint)
    bucket = f"push-{uuid.uuid4().hex[:8]}"
    client.create_bucket(Bucket=bucket)

    def put_all(prefix: str, objects: list[tuple[str, bytes]], threads: int) -> float:
        def put(kb: tuple[str, bytes]) -> Any:
            return client.put_object(Bucket=bucket, Key=f"{prefix}/{kb[0]}", Body=kb[1])

        if threads == 1:
            return _timed(lambda: [put(kb) for kb in objects])[0]
        with ThreadPoolExecutor(threads) as pool:
            return _timed(lambda: list(pool.map(put, objects)))[0]

    seq_s, par_s = put_all("seq", data, 1), put_all("par", data, 8)
    store = open_store(f"s3://{bucket}/lake", endpoint, cache_dir=work / "push-cache")
    lake_s, (done, errors) = _timed(lambda: push_bags(store, bags, workers=8))
    assert not errors and sum(r.created for _, r in done) == n
    # The push's own objects: each bag and its metadata as stored.
    metas = [(f"{p.name}.json", store.get_bytes(r.record.meta_key)) for p, r in done if r.record]
    pairs = [x for pair in zip(data, metas, strict=True) for x in pair]
    same_seq_s, same_par_s = put_all("same-seq", pairs, 1), put_all("same-par", pairs, 8)
    out = {
        "bags": n,
        "bytes_per_bag": total // n,
        "push_bags_s": round(lake_s, 2),
        "boto3_sequential_s": round(seq_s, 2),
        "boto3_8_threads_s": round(par_s, 2),
        "boto3_same_objects_sequential_s": round(same_seq_s, 2),
        "boto3_same_objects_8_threads_s": round(same_par_s, 2),
        "bags_per_s": round(n / lake_s, 1),
        "vs_boto3_sequential": round(seq_s / lake_s, 2),
        "vs_boto3_8_threads": round(par_s / lake_s, 2),
        "vs_boto3_same_objects_sequential": round(same_seq_s / lake_s, 2),
        "vs_boto3_same_objects_8_threads": round(same_par_s / lake_s, 2),
    }
    print(f"push: {out}", flush=True)
    return out


def assembly_point(n: int, phase: str, where: Path) -> dict[str, Any]:
    """One assembly size, in this process: ``build`` the synthetic lake under ``where`` or
    ``assemble`` D3 from it (each in a fresh process, run by :func:`assembly_part`, so the peak RSS
    is the assembly's own)."""
    import resource

    from bench.assembly import base_demos, build_lake, calibration
    from hil.config import Params
    from hil.federated import run_assemble
    from hil.lake import LocalStore, all_demos

    if phase == "build":
        tables, records = base_demos()
        t = time.perf_counter()
        build_lake(where, n, tables, records)
        calibration(where)
        return {"build_s": round(time.perf_counter() - t, 1)}
    if phase == "load":
        from hil.train.data import load_dataset

        t = time.perf_counter()
        ds = load_dataset(where / "D3")
        wall = time.perf_counter() - t
        return {
            "train_load_s": round(wall, 2),
            "train_load_ms_per_demo": round(1e3 * wall / max(1, len(ds.demo_ids)), 3),
            "train_load_peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
        }
    t = time.perf_counter()
    recs = all_demos(LocalStore(where / "lake"))
    s = run_assemble(Params(), "D3", where / "D3", where / "ingested", where / "calibration", records=recs)
    wall = time.perf_counter() - t
    return {
        "demos": n,
        "assemble_s": round(wall, 2),
        "ms_per_demo": round(1e3 * wall / n, 3),
        "admitted": s["admitted"],
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
    }


def assembly_part(sizes: list[int], work: Path, load_max: int) -> dict[str, Any]:
    rows = []
    for n in sizes:
        where = work / f"asm-{n}"
        where.mkdir()
        row: dict[str, Any] = {"demos": n}
        for phase in ("build", "assemble", "load")[: 3 if n <= load_max else 2]:
            proc = subprocess.run(
                [sys.executable, __file__, "--assembly-point", str(n), phase, str(where)],
                capture_output=True,
                text=True,
                timeout=7200,
            )
            if proc.returncode != 0:
                row["error"] = f"{phase}: " + (proc.stderr.strip().splitlines() or ["?"])[-1][:300]
                break
            row.update(json.loads(proc.stdout.strip().splitlines()[-1]))
        shutil.rmtree(where, ignore_errors=True)
        rows.append(row)
        print(f"assembly: {row}", flush=True)
    ok = [r for r in rows if "ms_per_demo" in r]
    ratio = ok[-1]["ms_per_demo"] / ok[-2]["ms_per_demo"] if len(ok) >= 2 else None
    return {"rows": rows, "per_demo_ratio_largest_middle": None if ratio is None else round(ratio, 2)}


def train_part(datasets: Path | None, work: Path) -> dict[str, Any]:
    from bench.train import build_datasets
    from flows.train import train_flow
    from hil.config import load_params

    if datasets is None:
        (work / "proj").mkdir()
        datasets = build_datasets(work / "proj")
    rows = {}
    os.environ["PREFECT_HOME"] = str(work / "prefect")
    for workers in (1, 2):
        params = load_params(ROOT / "params.yaml", ["runtime.task_runner=dask", f"runtime.workers={workers}"])
        out = work / f"models-{workers}"
        t = time.perf_counter()
        train_flow(
            params=params,
            datasets_dir=str(datasets),
            out=str(out),
            metrics_path=str(work / f"m{workers}.json"),
            plots_path=str(work / f"p{workers}.csv"),
            lake_url=str(work / f"lake-{workers}"),
            track=False,
        )
        wall = time.perf_counter() - t
        m = json.loads((work / f"m{workers}.json").read_text())
        rows[workers] = {"wall_s": round(wall, 1), "datasets": sorted(m)}
        print(f"train on dask, {workers} worker(s): {rows[workers]}", flush=True)
    same = (work / "models-1" / "D3" / "MANIFEST.sha256").read_text() == (
        work / "models-2" / "D3" / "MANIFEST.sha256"
    ).read_text()
    speedup = rows[1]["wall_s"] / rows[2]["wall_s"]
    return {
        "workers_1": rows[1],
        "workers_2": rows[2],
        "speedup_2_over_1": round(speedup, 2),
        # Amdahl: a share p of the 1-worker time runs in parallel tasks if 2 workers give
        # 1 / ((1 - p) + p / 2) = speedup, so p = 2 (1 - 1 / speedup).
        "parallel_share": round(2 * (1 - 1 / speedup), 2),
        "same_models": same,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", nargs="+", default=["catalog", "push", "assembly", "train"])
    ap.add_argument("--catalog-sizes", type=int, nargs="+", default=[1500, 15000, 150000])
    ap.add_argument("--real-max", type=int, default=15000, help="largest catalog size pushed for real")
    ap.add_argument("--push-n", type=int, default=1000)
    ap.add_argument("--assembly-sizes", type=int, nargs="+", default=[1500, 15000, 150000])
    ap.add_argument(
        "--load-max", type=int, default=15000, help="largest assembled dataset read back for training"
    )
    ap.add_argument("--datasets", type=Path, default=None, help="D1-D3 to train (default: built here)")
    ap.add_argument("--assembly-point", nargs=3, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.assembly_point is not None:
        n, phase, where = args.assembly_point
        print(json.dumps(assembly_point(int(n), phase, Path(where))))
        return
    out: dict[str, Any] = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    proc, endpoint = start_moto()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(tmp)
            if "catalog" in args.parts:
                out["catalog"] = catalog_part(endpoint, args.catalog_sizes, args.real_max, work)
            if "push" in args.parts:
                out["push"] = push_part(endpoint, args.push_n, work)
            if "assembly" in args.parts:
                out["assembly"] = assembly_part(args.assembly_sizes, work, args.load_max)
            if "train" in args.parts:
                out["train"] = train_part(args.datasets, work)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    out["machine"] = {"cpus": os.cpu_count(), "python": platform.python_version()}
    _print(out)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=2))
    print(f"wrote {RESULTS}")


def _print(out: dict[str, Any]) -> None:
    if "catalog" in out:
        print(
            f"\n{'demos':>7} {'real':>5} {'hits':>5} | {'index cold s':>12} {'warm s':>7} {'CLI ls s':>8} | {'JSON cold s':>11}"
        )
        for r in out["catalog"]:
            js = f"{r['json_cold_s']:>11.2f}" if "json_cold_s" in r else f"{'-':>11}"
            print(
                f"{r['demos']:>7} {'yes' if r['pushed_for_real'] else 'no':>5} {r['hits']:>5} | "
                f"{r['index_cold_s']:>12.3f} {r['index_warm_s']:>7.3f} {r['cli_ls_near_cold_s']:>8.2f} | {js}"
            )
    if "push" in out:
        p = out["push"]
        print(
            f"\npush {p['bags']} bags ({p['bytes_per_bag']} B): push_bags {p['push_bags_s']} s "
            f"({p['bags_per_s']} bags/s) | boto3 one at a time {p['boto3_sequential_s']} s -> "
            f"{p['vs_boto3_sequential']}x | boto3 8 threads {p['boto3_8_threads_s']} s -> {p['vs_boto3_8_threads']}x"
        )
        print(
            f"  the push's own objects (bag + metadata JSON) by boto3: one at a time "
            f"{p['boto3_same_objects_sequential_s']} s -> {p['vs_boto3_same_objects_sequential']}x | "
            f"8 threads {p['boto3_same_objects_8_threads_s']} s -> {p['vs_boto3_same_objects_8_threads']}x"
        )
    if "assembly" in out:
        print(
            f"\n{'demos':>7} | {'assemble s':>10} {'ms/demo':>8} {'peak RSS MB':>11} | "
            f"{'train load s':>12} {'ms/demo':>8} {'peak RSS MB':>11}"
        )
        for r in out["assembly"]["rows"]:
            if "error" in r:
                print(f"{r['demos']:>7} | failed: {r['error']}")
                continue
            load = (
                f"{r['train_load_s']:>12.2f} {r['train_load_ms_per_demo']:>8.2f} {r['train_load_peak_rss_mb']:>11}"
                if "train_load_s" in r
                else f"{'-':>12} {'-':>8} {'-':>11}"
            )
            print(
                f"{r['demos']:>7} | {r['assemble_s']:>10.2f} {r['ms_per_demo']:>8.2f} {r['peak_rss_mb']:>11} | {load}"
            )
    if "train" in out:
        t = out["train"]
        print(
            f"\ntrain D1-D3 on dask: 1 worker {t['workers_1']['wall_s']} s, 2 workers {t['workers_2']['wall_s']} s, "
            f"speed-up {t['speedup_2_over_1']}x; share in parallel tasks (Amdahl) {t['parallel_share']}; "
            f"same models: {t['same_models']}"
        )


if __name__ == "__main__":
    main()
