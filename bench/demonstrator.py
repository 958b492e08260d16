"""Benchmark the simulated DTEC: speed, geometric correctness, tracker statistics, bag cost.

Run: ``.venv/bin/python bench/demonstrator.py [--demos N]``. Prints tables and writes the same
figures to ``bench/results/demonstrator.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.capture.bags import write_demo_bag
from hil.capture.calibration_sim import simulate_calibration
from hil.capture.demonstrator import simulate_demo
from hil.capture.motion import passing_tilt_range
from hil.capture.tracker import T_world_dtec
from hil.config import DtecFrame, TrackerNoise
from hil.geometry import quat_angle, se3_inv, tilt_angle, transform_poses
from hil.task import Task

RESULTS = Path(__file__).resolve().parent / "results" / "demonstrator.json"


def _dir_size(p: Path) -> int:
    return p.stat().st_size if p.is_file() else sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def bench_simulation(n: int) -> list[dict[str, object]]:
    """Per tile size: time per demo, correctness of good/poor demos, final pose error, tilts used."""
    rows = []
    for tile in ("2x2", "1x1"):
        task = Task((2.95, 1.5, 2.0), tile)
        times, samples, final_err, final_rot, tilts = [], [], [], [], []
        good_hit = poor_hit = adjusts = 0
        for seed in range(n):
            t0 = time.perf_counter()
            d = simulate_demo(task, seed)
            times.append(time.perf_counter() - t0)
            samples.append(len(d.t))
            tgt = task.target_pose()
            final_err.append(float(np.linalg.norm(d.pose_world[-1, :3] - tgt[:3])))
            final_rot.append(float(quat_angle(d.pose_world[-1, 3:], tgt[3:])))
            ins = d.primitive_labels() == "insert"
            tilts.append(float(np.rad2deg(tilt_angle(d.pose_world[ins, 3:])).mean()))
            good_hit += int(d.collision.any())
            adjusts += sum(name == "adjust" for _, name in d.primitives)
            poor_hit += int(simulate_demo(task, 1000 + seed, poor=True).collision.any())
        lo, hi = passing_tilt_range(task.spec)
        rows.append(
            {
                "tile": tile,
                "demos": n,
                "ms_per_demo": 1000 * float(np.mean(times)),
                "samples_mean": float(np.mean(samples)),
                "good_colliding": good_hit,
                "poor_colliding": poor_hit,
                "final_err_mm_max": 1000 * max(final_err),
                "final_rot_deg_max": float(np.rad2deg(max(final_rot))),
                "tilt_deg_range": f"{np.rad2deg(lo):.1f}-{np.rad2deg(hi):.1f}",
                "insert_tilt_deg_mean": float(np.mean(tilts)),
                "adjusts": adjusts,
            }
        )
    return rows


def bench_tracker(n: int) -> dict[str, float]:
    """Measured tracker noise against its configuration (defaults of TrackerNoise)."""
    noise, dtec = TrackerNoise(), DtecFrame()
    task = Task((2.95, 1.5, 2.0))
    rec = simulate_calibration(task, readings=728, seed=7, noise=noise, dtec=dtec, outlier_rate=0.01)
    T_dtec_world = se3_inv(T_world_dtec(dtec))
    stds, offsets = [], []
    for name, p in rec.reference.items():
        held = rec.pose_dtec[(rec.point_name == name) & ~rec.outlier, :3]
        stds.append(held.std(axis=0).mean())
        offsets.append(np.linalg.norm(held.mean(axis=0) - (T_dtec_world @ np.r_[p, 1.0])[:3]))
    dropped = glitched = total = 0
    for seed in range(n):
        d = simulate_demo(task, seed, noise=noise, dtec=dtec)
        dropped += int((~d.recorded).sum())
        glitched += int(d.glitch.sum())
        total += len(d.t)
        expected = transform_poses(T_dtec_world, d.pose_world)
    return {
        "jitter_mm_configured": 1000 * noise.jitter_m,
        "jitter_mm_measured": 1000 * float(np.mean(stds)),
        "distortion_mm_configured": 1000 * noise.distortion_m,
        "distortion_mm_at_points_mean": 1000 * float(np.mean(offsets)),
        "calibration_outliers": int(rec.outlier.sum()),
        "dropout_rate_configured": noise.dropout_rate,
        "dropout_rate_measured": dropped / total,
        "glitch_rate_configured": noise.glitch_rate,
        "glitch_rate_measured": glitched / total,
        "last_demo_err_mm_median": 1000
        * float(np.median(np.linalg.norm(d.pose_dtec[d.recorded, :3] - expected[d.recorded, :3], axis=1))),
    }


def bench_bags() -> list[dict[str, object]]:
    """Write and read back one default demo in each format."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    d = simulate_demo(Task((2.95, 1.5, 2.0)), 0)
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="hil-bench-"))
    try:
        for fmt in ("ros1", "ros2", "mcap"):
            t0 = time.perf_counter()
            path = write_demo_bag(d, tmp / f"demo_{fmt}", fmt)  # type: ignore[arg-type]
            t_write = time.perf_counter() - t0
            t0 = time.perf_counter()
            n = 0
            with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
                for conn, _, raw in r.messages():
                    r.deserialize(raw, conn.msgtype)
                    n += 1
            rows.append(
                {
                    "format": fmt,
                    "messages": n,
                    "write_ms": 1000 * t_write,
                    "read_ms": 1000 * (time.perf_counter() - t0),
                    "size_kB": _dir_size(path) / 1024,
                }
            )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows


def _table(rows: list[dict[str, object]]) -> str:
    keys = list(rows[0])
    cells = [[f"{r[k]:.3g}" if isinstance(r[k], float) else str(r[k]) for k in keys] for r in rows]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    line = "  ".join(k.ljust(w) for k, w in zip(keys, widths, strict=True))
    return "\n".join(
        [line, "-" * len(line)]
        + ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in cells]
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--demos", type=int, default=20, help="demos per tile size (and as many poor ones)")
    args = ap.parse_args()
    sim = bench_simulation(args.demos)
    tracker = bench_tracker(min(args.demos, 10))
    bag_rows = bench_bags()
    print("simulation (default TrackerNoise, 90 Hz, time_scale 1)")
    print(_table(sim))
    print("\ntracker model (configured vs measured)")
    print(_table([{"metric": k, "value": v} for k, v in tracker.items()]))
    print("\nbags (one default 2x2 demo)")
    print(_table(bag_rows))
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"simulation": sim, "tracker": tracker, "bags": bag_rows}, indent=2) + "\n")
    print(f"\nwrote {RESULTS}")


if __name__ == "__main__":
    main()
