"""Federated assembly cost for 15, 1,500 and 15,000 demonstrations in a lake.

The lake is built synthetically so the big sizes take seconds: 6 demonstrations per declared demo set
(5 good + 1 poor, simulated at half speed, ~450 samples each) are simulated once; the lake of size N
holds N metadata JSONs (``demos/<sha256>.json`` in a LocalStore) and an ingested table of N demos,
replicas of the simulated ones under new ids. Dataset ``D3`` (all three sets) is assembled with the
default params: lake listing + query, read, calibration, smoothing, clearance check, segmentation,
resampling, cell frame, stats, files. Time per demo should stay roughly flat (linear cost).

Run: ``.venv/bin/python bench/assembly.py [--sizes 15 1500 15000]``; prints a table and writes
``bench/results/assembly.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import resource
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
POSE = ["x", "y", "z", "qx", "qy", "qz", "qw"]


def base_demos() -> tuple[list[Any], list[dict[str, Any]]]:
    """Simulated demos (as ingested tables) and their lake records, 6 per demo set."""
    import pandas as pd

    from hil.capture.demonstrator import simulate_demo
    from hil.capture.tracker import room_seed_for
    from hil.config import Params
    from hil.task import Task

    p = Params()
    tables, records = [], []
    for s in p.demos.sets:
        task = Task(s.location, s.tile, s.n_cells)
        for k in range(s.count + 1):
            d = simulate_demo(
                task,
                10 * s.seed + k,
                p.demos.noise,
                p.demos.dtec,
                poor=k == s.count,
                demonstrator=s.demonstrator,
                site=s.site,
                room_seed=room_seed_for(s.site),
                time_scale=0.5,
            )
            keep = d.recorded
            df = pd.DataFrame(d.pose_dtec[keep], columns=POSE)
            df.insert(0, "t", d.t[keep])
            df["primitive"] = d.primitive_labels()[keep]
            df["collision"] = d.collision[keep]
            df["frame"] = "dtec"
            tables.append(df)
            records.append(
                {
                    "kind": "ros1",
                    "layout": "file",
                    "source": "bench",
                    "size": 1,
                    "site": s.site,
                    "demonstrator": s.demonstrator,
                    "tile": s.tile,
                    "location": list(s.location),
                    "n_cells": s.n_cells,
                    "recorded_at": d.meta["recorded_at"],
                    "task": task.as_dict(),
                }
            )
    return tables, records


def build_lake(root: Path, n: int, tables: list[Any], records: list[dict[str, Any]]) -> tuple[Any, Path]:
    """A LocalStore with ``n`` demo records (metadata JSON and the catalog index) and
    ``root/ingested`` with their tables (replicas), written 1,000 demos at a time."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    from hil.lake import DemoRecord, LocalStore, index, put_json

    store = LocalStore(root / "lake")
    ids = [hashlib.sha256(f"bench-{i}".encode()).hexdigest() for i in range(n)]
    which = np.arange(n) % len(tables)
    recs = []
    for did, w in zip(ids, which, strict=True):
        doc = {
            **records[w],
            "demo_id": did,
            "files": [{"key": f"demos/{did}.bag", "path": "", "size": 1, "sha256": did}],
        }
        put_json(store, f"demos/{did}.json", doc)
        recs.append(DemoRecord.from_json(doc))
    index.reindex(store, lambda: recs)
    ing = root / "ingested"
    ing.mkdir(parents=True, exist_ok=True)
    writer = None
    for a in range(0, n, 1000):
        part_ids, part_which = ids[a : a + 1000], which[a : a + 1000]
        lengths = np.array([len(tables[w]) for w in part_which])
        big = pd.concat([tables[w] for w in part_which], ignore_index=True)
        big.insert(0, "demo_id", np.repeat(np.array(part_ids, dtype=object), lengths))
        table = pa.Table.from_pandas(big, preserve_index=False)
        if writer is None:
            writer = pq.ParquetWriter(ing / "trajectories.parquet", table.schema)
        writer.write_table(table)
    if writer is not None:
        writer.close()
    pd.DataFrame({"demo_id": ids}).to_parquet(ing / "demos.parquet")
    return store, ing


def calibration(root: Path) -> Path:
    """One calibration per site of the default sets, in that site's room: ``root/calibration/<site>.json``."""
    from hil.calibration import artifact_path, calibrate, readings_from_recording, write_artifact
    from hil.capture.calibration_sim import simulate_calibration
    from hil.capture.record import calibration_seed
    from hil.config import Params
    from hil.task import Task

    p = Params()
    c = p.demos.calibration
    out = root / "calibration"
    for site in p.demos.sites():
        task = Task(p.demos.calibration_location(site), c.tile)
        rec = simulate_calibration(
            task,
            c.readings,
            calibration_seed(c.seed, site),
            p.demos.noise,
            p.demos.dtec,
            c.outlier_rate,
            hold_rotation_deg=c.hold_rotation_deg,
            site=site,
        )
        write_artifact(calibrate(readings_from_recording(rec, task), p.calibrate), artifact_path(out, site))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[15, 1500, 15000])
    args = ap.parse_args()
    from hil.config import Params
    from hil.federated import run_assemble
    from hil.lake import all_demos

    params = Params()
    t0 = time.perf_counter()
    tables, records = base_demos()
    print(
        f"simulated {len(tables)} base demos ({np.mean([len(t) for t in tables]):.0f} samples each) in "
        f"{time.perf_counter() - t0:.1f} s"
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cal = calibration(Path(tmp))
        for n in args.sizes:
            root = Path(tmp) / f"n{n}"
            tb = time.perf_counter()
            store, ing = build_lake(root, n, tables, records)
            build_s = time.perf_counter() - tb
            t1 = time.perf_counter()
            recs = all_demos(store)
            list_s = time.perf_counter() - t1
            t2 = time.perf_counter()
            s = run_assemble(params, "D3", root / "D3", ing, cal, records=recs)
            asm_s = time.perf_counter() - t2
            samples = int(sum(len(tables[i % len(tables)]) for i in range(n)))
            rows.append(
                {
                    "demos": n,
                    "samples": samples,
                    "build_s": build_s,
                    "list_s": list_s,
                    "assemble_s": asm_s,
                    "ms_per_demo": 1e3 * (list_s + asm_s) / n,
                    "us_per_sample": 1e6 * asm_s / samples,
                    "admitted": s["admitted"],
                    "poor_left_out": s["poor_left_out"],
                    "admission_rate": s["admission_rate"],
                    "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                }
            )
            r = rows[-1]
            print(f"n={n}: listed in {list_s:.2f} s, assembled in {asm_s:.2f} s", flush=True)
    head = (
        f"{'demos':>6} {'samples':>10} | {'list s':>7} {'assemble s':>10} | {'ms/demo':>8} {'us/sample':>9} | "
        f"{'admitted':>8} {'poor out':>8} {'adm rate':>8} | {'peak RSS MB':>11}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        print(
            f"{r['demos']:>6} {r['samples']:>10} | {r['list_s']:>7.2f} {r['assemble_s']:>10.2f} | "
            f"{r['ms_per_demo']:>8.2f} {r['us_per_sample']:>9.2f} | {r['admitted']:>8} {r['poor_left_out']:>8} "
            f"{r['admission_rate']:>8.2f} | {r['peak_rss_mb']:>11.0f}"
        )
    big = rows[-1]["ms_per_demo"] / rows[1]["ms_per_demo"] if len(rows) > 2 else float("nan")
    print(
        f"time per demo, largest / middle size: {big:.2f} (1.0 = linear; the smallest size is dominated by "
        "fixed costs)"
    )
    out = HERE / "results" / "assembly.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {"rows": rows, "per_demo_ratio_largest_middle": big, "python": platform.python_version()},
            indent=2,
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
