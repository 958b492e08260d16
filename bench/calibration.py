"""Calibration accuracy: the paper's Table 1 method vs our robust least-squares fit, same readings.

For tracker jitter 0.2 / 0.5 / 1.0 mm, with the default room distortion (params ``demos.noise``) and
without, the simulated calibration recording (``hil.capture.demonstrator.simulate_calibration``:
728 readings, 5 locations, 1 % occlusion glitches, 0.15 deg jig orientation error per hold, jitter
``jitter_rad`` on orientation) is fitted by both methods. Reported (mm, mean over seeds): the mean
error at the reference points and the leave-one-location-out error, for the paper's method, ours,
and ours with the optional GP correction (``calibrate.correction``). Each seed uses its own room.

Targets: ours <= 1.0 mm mean error at 0.5 mm jitter with distortion (paper: 1.9 mm), and ours <= half
the paper method's error on the same readings.

Run: ``.venv/bin/python bench/calibration.py [--seeds 8]``; prints a table and writes
``bench/results/calibration.json``.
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
JITTERS_M = (0.0002, 0.0005, 1.0e-3)
TARGET_MEAN_M = 1.0e-3
PAPER_REPORTED_M = 1.9e-3


def run(seeds: int) -> dict[str, Any]:
    from hil.calibration import calibrate, readings_from_recording
    from hil.capture.demonstrator import room_seed_for, simulate_calibration
    from hil.config import Params
    from hil.task import Task

    params = Params()
    base = params.demos.noise
    cal = params.demos.calibration
    task = Task(cal.location, cal.tile)
    rows = []
    for distortion in (base.distortion_m, 0.0):
        for jitter in JITTERS_M:
            noise = base.model_copy(update={"jitter_m": jitter, "distortion_m": distortion})
            acc: dict[str, list[float]] = {}
            for seed in range(seeds):
                rec = simulate_calibration(
                    task,
                    cal.readings,
                    seed,
                    noise,
                    params.demos.dtec,
                    cal.outlier_rate,
                    room_seed_for(f"bench-{seed}"),
                )
                readings = readings_from_recording(rec, task)
                ours = calibrate(readings, params.calibrate.model_copy(update={"correction": False}))
                corr = calibrate(readings, params.calibrate.model_copy(update={"correction": True}))
                paper = ours["comparison"]["paper_table1"]
                for k, v in {
                    "paper_mean": paper["mean_error_m"],
                    "paper_loo": paper["heldout_mean_error_m"],
                    "ours_mean": ours["mean_error_m"],
                    "ours_loo": ours["heldout_mean_error_m"],
                    "corr_mean": corr["mean_error_m"],
                    "corr_loo": corr["heldout_mean_error_m"],
                    "rejected": ours["n_rejected"],
                }.items():
                    acc.setdefault(k, []).append(float(v))
            rows.append(
                {
                    "jitter_m": jitter,
                    "distortion_m": distortion,
                    "seeds": seeds,
                    **{k: float(np.mean(v)) for k, v in acc.items()},
                }
            )
    return {
        "noise": base.model_dump(mode="json"),
        "jig_rotation_deg": 0.15,
        "readings": cal.readings,
        "outlier_rate": cal.outlier_rate,
        "rows": rows,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    args = ap.parse_args()
    t0 = time.perf_counter()
    res = run(args.seeds)
    n = res["noise"]
    print(
        f"noise: jitter_rad {n['jitter_rad']} rad, distortion {n['distortion_m'] * 1e3:.1f} mm over "
        f"{n['distortion_length_m']} m, glitches {res['outlier_rate']:.0%} of {res['readings']} readings of "
        f"~{n['glitch_m'] * 1e3:.0f} mm, jig orientation error {res['jig_rotation_deg']} deg/axis, "
        f"{args.seeds} seeds (one room each)"
    )
    head = (
        f"{'jitter mm':>9} {'distort mm':>10} | {'paper mean':>10} {'paper LOO':>9} | {'ours mean':>9} "
        f"{'ours LOO':>8} | {'+corr mean':>10} {'+corr LOO':>9} | {'rejected':>8}"
    )
    print(head)
    print("-" * len(head))
    for r in res["rows"]:
        print(
            f"{r['jitter_m'] * 1e3:>9.1f} {r['distortion_m'] * 1e3:>10.1f} | {r['paper_mean'] * 1e3:>10.3f} "
            f"{r['paper_loo'] * 1e3:>9.3f} | {r['ours_mean'] * 1e3:>9.3f} {r['ours_loo'] * 1e3:>8.3f} | "
            f"{r['corr_mean'] * 1e3:>10.3f} {r['corr_loo'] * 1e3:>9.3f} | {r['rejected']:>8.1f}"
        )
    default = next(r for r in res["rows"] if r["jitter_m"] == 0.0005 and r["distortion_m"] > 0)
    met_abs = default["ours_mean"] <= TARGET_MEAN_M
    met_rel = all(r["ours_mean"] <= 0.5 * r["paper_mean"] for r in res["rows"])
    met_rel_default = default["ours_mean"] <= 0.5 * default["paper_mean"]
    print(
        f"target ours <= {TARGET_MEAN_M * 1e3:.1f} mm at 0.5 mm jitter with distortion (paper reports "
        f"{PAPER_REPORTED_M * 1e3:.1f} mm): {'met' if met_abs else 'NOT met'} ({default['ours_mean'] * 1e3:.3f} mm)"
    )
    print(
        f"target ours <= half the paper method: {'met' if met_rel_default else 'NOT met'} at the default noise "
        f"({default['ours_mean'] / default['paper_mean']:.2f}x); {'met' if met_rel else 'NOT met'} in every row"
    )
    res.update(
        {
            "met_absolute": met_abs,
            "met_half_default": met_rel_default,
            "met_half_all_rows": met_rel,
            "seconds": time.perf_counter() - t0,
            "python": platform.python_version(),
        }
    )
    out = HERE / "results" / "calibration.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
