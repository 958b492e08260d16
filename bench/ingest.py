"""Ingest throughput: ``hil.ingest.ingest_bag`` vs a bare rosbags read-and-deserialize loop.

Bags: the shared ``ROS_example.bag`` (``groundtruth`` topic) when present, and a large generated
ROS1 bag and ROS2 (sqlite3) bag of PoseStamped messages in our ``/dtec/tile/pose`` layout. Each
timing is the best of 3. The ratio is ingest poses/s over bare messages/s; target >= 0.5.

Run: ``.venv/bin/python bench/ingest.py [--n 200000]``; prints a table and writes
``bench/results/ingest.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
SHARED_BAG = HERE.parent.parent / "shared" / "real-bags" / "evo_pose_bags" / "ROS_example.bag"
TARGET_RATIO = 0.5


def write_pose_bag(path: Path, fmt: str, n: int, seed: int = 0) -> Path:
    """``n`` PoseStamped on ``/dtec/tile/pose`` at 90 Hz plus a primitive every 500 samples.

    Serialised bytes are produced once per message from a template (only the stamp and pose change),
    so writing 200k messages takes seconds, not minutes.
    """
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    rng = np.random.default_rng(seed)
    ts = get_typestore(Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_HUMBLE)
    T = ts.types
    pose_t, str_t = "geometry_msgs/msg/PoseStamped", "std_msgs/msg/String"
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    p = rng.normal(size=(n, 3))
    t0, period = 1_700_000_000_000_000_000, 11_111_111
    ser = ts.serialize_ros1 if fmt == "ros1" else ts.serialize_cdr
    hdr_kw = {"seq": 0} if fmt == "ros1" else {}

    def pose_msg(i: int, ns: int) -> Any:
        return T[pose_t](
            header=T["std_msgs/msg/Header"](
                **hdr_kw,
                stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                frame_id="dtec",
            ),
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=p[i, 0], y=p[i, 1], z=p[i, 2]),
                orientation=T["geometry_msgs/msg/Quaternion"](x=q[i, 0], y=q[i, 1], z=q[i, 2], w=q[i, 3]),
            ),
        )

    names = ["approach", "grasp", "lift", "transport", "tilt", "insert", "level", "lower"]
    writer: Any = Writer1(path) if fmt == "ros1" else Writer2(path, version=9)
    with writer as w:
        cp = w.add_connection("/dtec/tile/pose", pose_t, typestore=ts)
        cs = w.add_connection("/dtec/primitive", str_t, typestore=ts)
        for i in range(n):
            ns = t0 + i * period
            if i % 500 == 0:
                w.write(cs, ns, ser(T[str_t](data=names[(i // 500) % 8]), str_t))
            w.write(cp, ns, ser(pose_msg(i, ns), pose_t))
    return path


def bare_loop(path: Path, topic: str) -> int:
    """The floor: open with AnyReader, deserialize every message of ``topic``, keep nothing."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    n = 0
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        for conn, _t, raw in reader.messages(connections=conns):
            reader.deserialize(raw, conn.msgtype)
            n += 1
    return n


def best_of(fns: list[Callable[[], int]], repeats: int = 3) -> list[tuple[float, int]]:
    """Best wall time (s) of each function over ``repeats`` rounds, and the count it returned.

    The functions run interleaved (a, b, a, b, ...) so that load from other processes on a shared
    machine hits both sides of a ratio alike.
    """
    best = [float("inf")] * len(fns)
    counts = [0] * len(fns)
    for _ in range(repeats):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            counts[k] = fn()
            best[k] = min(best[k], time.perf_counter() - t0)
    return list(zip(best, counts, strict=True))


def bench_one(name: str, path: Path, topic: str) -> dict[str, Any]:
    """Time ``ingest_bag`` and the bare loop on one bag; poses/s and their ratio."""
    from hil.ingest import ingest_bag

    (t_bare, n_bare), (t_ing, n_ing) = best_of(
        [lambda: bare_loop(path, topic), lambda: len(ingest_bag(path, topic=topic).table)]
    )
    return {
        "bag": name,
        "messages": n_bare,
        "samples": n_ing,
        "bare_s": t_bare,
        "ingest_s": t_ing,
        "bare_msgs_per_s": n_bare / t_bare,
        "ingest_poses_per_s": n_ing / t_ing,
        "ratio": (n_ing / t_ing) / (n_bare / t_bare),
    }


def main() -> None:
    """Run the ingest benchmark, print the table, write bench/results/ingest.json."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200_000, help="messages in each generated bag")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        if SHARED_BAG.is_file():
            rows.append(bench_one("ROS_example.bag groundtruth (ros1)", SHARED_BAG, "groundtruth"))
        for fmt, name in (("ros1", "gen.bag"), ("ros2", "gen_ros2")):
            t0 = time.perf_counter()
            bag = write_pose_bag(Path(tmp) / name, fmt, args.n)
            print(f"wrote {args.n} PoseStamped ({fmt}) in {time.perf_counter() - t0:.1f} s")
            rows.append(bench_one(f"generated {args.n // 1000}k PoseStamped ({fmt})", bag, "/dtec/tile/pose"))
    header = f"{'bag':<40} {'msgs':>8} {'bare msg/s':>12} {'ingest pose/s':>14} {'ratio':>6}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['bag']:<40} {r['messages']:>8} {r['bare_msgs_per_s']:>12,.0f} "
            f"{r['ingest_poses_per_s']:>14,.0f} {r['ratio']:>6.2f}"
        )
    ok = all(r["ratio"] >= TARGET_RATIO for r in rows)
    print(f"target ratio >= {TARGET_RATIO}: {'met' if ok else 'NOT met'} (best of 3 each)")
    out = HERE / "results" / "ingest.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {"target_ratio": TARGET_RATIO, "met": ok, "python": platform.python_version(), "rows": rows},
            indent=2,
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
