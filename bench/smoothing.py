"""Smoothing and segmentation against the demonstrator's ground truth.

Smoothing: simulated demonstrations at the default tracker noise (params ``demos.noise``), tracker
poses mapped to the world with the true DTEC frame, smoothed by ``none`` (despike only), the paper's
``adaptive`` window filter and Savitzky-Golay (both ``trajectory.window`` = 0.1 s). Two references:

- *noise-free*: what a jitter- and glitch-free tracker reports (same room distortion), i.e. the part
  smoothing can recover; RMSE / max position deviation and the share of high-frequency residual
  power (residual minus its 0.05 s Gaussian smooth) removed relative to the raw stream;
- *world truth*: the tile's true pose (includes the room distortion no filter can remove).

Segmentation: the supervised HMM (:class:`hil.trajectory.PrimitiveHMM`) trained on labelled demos,
scored on held-out demos (label accuracy, boundary error in seconds).

Run: ``.venv/bin/python bench/smoothing.py [--demos 6]``; prints tables and writes
``bench/results/smoothing.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent


def _hf(x: np.ndarray, dt: float) -> np.ndarray:
    from scipy.ndimage import gaussian_filter1d

    return x - gaussian_filter1d(x, 0.05 / dt, axis=0, mode="nearest")


def smoothing_rows(n_demos: int) -> list[dict[str, Any]]:
    from hil.capture.demonstrator import simulate_demo
    from hil.capture.tracker import T_world_dtec, room_seed_for, track
    from hil.config import Params
    from hil.geometry import quat_angle, transform_poses
    from hil.task import Task
    from hil.trajectory import smooth

    params = Params()
    noise, dtec = params.demos.noise, params.demos.dtec
    clean_noise = noise.model_copy(
        update={"jitter_m": 0.0, "jitter_rad": 0.0, "glitch_rate": 0.0, "dropout_rate": 0.0}
    )
    T = T_world_dtec(dtec)
    s0 = params.demos.sets[0]
    task = Task(s0.location, s0.tile)
    room = room_seed_for(s0.site)
    acc: dict[str, dict[str, list[float]]] = {}
    for k in range(n_demos):
        d = simulate_demo(task, 1000 + k, noise, dtec, room_seed=room)
        ref_dtec, _, _ = track(d.pose_world, np.random.default_rng(0), clean_noise, dtec, room)
        keep = d.recorded
        t = d.t[keep]
        dt = float(np.median(np.diff(t)))
        raw = transform_poses(T, d.pose_dtec[keep])
        ref = transform_poses(T, ref_dtec[keep])
        truth = d.pose_world[keep]
        hf_raw = np.mean(np.sum(_hf(raw[:, :3] - ref[:, :3], dt) ** 2, axis=1))
        for f in ("raw", "none", "adaptive", "savgol"):
            out = raw if f == "raw" else smooth(t, raw, params.trajectory.model_copy(update={"filter": f}))
            e_ref = np.linalg.norm(out[:, :3] - ref[:, :3], axis=1)
            e_true = np.linalg.norm(out[:, :3] - truth[:, :3], axis=1)
            hf = np.mean(np.sum(_hf(out[:, :3] - ref[:, :3], dt) ** 2, axis=1))
            a = acc.setdefault(f, {})
            for key, v in {
                "rmse_ref_mm": 1e3 * np.sqrt(np.mean(e_ref**2)),
                "max_ref_mm": 1e3 * e_ref.max(),
                "p99_ref_mm": 1e3 * np.percentile(e_ref, 99),
                "ang_ref_deg": np.degrees(np.mean(quat_angle(out[:, 3:], ref[:, 3:]))),
                "hf_removed_pct": 100 * (1 - hf / hf_raw),
                "rmse_true_mm": 1e3 * np.sqrt(np.mean(e_true**2)),
                "max_true_mm": 1e3 * e_true.max(),
            }.items():
                a.setdefault(key, []).append(float(v))
    return [
        {"filter": f, "demos": n_demos, **{k: float(np.mean(v)) for k, v in m.items()}}
        for f, m in acc.items()
    ]


def segmentation_row(n_train: int, n_test: int) -> dict[str, Any]:
    from hil.capture.demonstrator import simulate_demo
    from hil.capture.tracker import T_world_dtec, room_seed_for
    from hil.config import Params
    from hil.geometry import transform_poses
    from hil.task import Task
    from hil.trajectory import PrimitiveHMM, segmentation_scores, smooth

    params = Params()
    s0 = params.demos.sets[0]
    task = Task(s0.location, s0.tile)
    T = T_world_dtec(params.demos.dtec)
    data = []
    for k in range(n_train + n_test):
        d = simulate_demo(
            task, 5000 + k, params.demos.noise, params.demos.dtec, room_seed=room_seed_for(s0.site)
        )
        keep = d.recorded
        world = smooth(d.t[keep], transform_poses(T, d.pose_dtec[keep]), params.trajectory)
        data.append((d.t[keep], transform_poses(task.T_cell_world(0), world), d.primitive_labels()[keep]))
    hmm = PrimitiveHMM.fit(data[:n_train])
    scores = [segmentation_scores(t, lab, hmm.predict(t, pose)) for t, pose, lab in data[n_train:]]
    return {
        "train_demos": n_train,
        "test_demos": n_test,
        **{k: float(np.mean([s[k] for s in scores])) for k in scores[0]},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", type=int, default=6)
    args = ap.parse_args()
    from hil.config import Params

    t0 = time.perf_counter()
    p = Params()
    n = p.demos.noise
    print(
        f"noise: jitter {n.jitter_m * 1e3:.1f} mm / {n.jitter_rad} rad, distortion {n.distortion_m * 1e3:.1f} mm, "
        f"glitches {n.glitch_rate:.1%} of ~{n.glitch_m * 1e3:.0f} mm, dropouts {n.dropout_rate:.1%}; filters: "
        f"window {p.trajectory.window} s, threshold {p.trajectory.threshold_m * 1e3:.1f} mm, "
        f"despike {p.trajectory.spike_m * 1e3:.0f} mm; {args.demos} demos"
    )
    rows = smoothing_rows(args.demos)
    head = (
        f"{'filter':<9} | {'RMSE ref':>8} {'p99 ref':>8} {'max ref':>8} {'ang deg':>8} {'HF removed':>10} | "
        f"{'RMSE true':>9} {'max true':>8}"
    )
    print("vs noise-free reference (mm) | vs world truth (mm, includes room distortion)")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(
            f"{r['filter']:<9} | {r['rmse_ref_mm']:>8.3f} {r['p99_ref_mm']:>8.3f} {r['max_ref_mm']:>8.3f} "
            f"{r['ang_ref_deg']:>8.3f} {r['hf_removed_pct']:>9.1f}% | {r['rmse_true_mm']:>9.3f} {r['max_true_mm']:>8.3f}"
        )
    seg = segmentation_row(8, 4)
    print(
        f"HMM segmentation ({seg['train_demos']} train / {seg['test_demos']} held-out demos): label accuracy "
        f"{seg['label_accuracy']:.3f}, boundary error mean {seg['boundary_error_mean_s']:.3f} s / median "
        f"{seg['boundary_error_median_s']:.3f} s, boundaries {seg['n_pred_boundaries']:.1f} predicted vs "
        f"{seg['n_true_boundaries']:.1f} true"
    )
    out = HERE / "results" / "smoothing.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "noise": n.model_dump(mode="json"),
                "trajectory": p.trajectory.model_dump(mode="json"),
                "smoothing": rows,
                "segmentation": seg,
                "seconds": time.perf_counter() - t0,
                "python": platform.python_version(),
            },
            indent=2,
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
