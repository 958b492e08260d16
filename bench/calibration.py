"""Calibration accuracy: the paper's Table 1 method vs ours (the shipped default), same readings.

For tracker jitter 0.2 / 0.5 / 1.0 mm, with the default room distortion (params ``demos.noise``) and
without, the simulated calibration recording (``hil.capture.calibration_sim.simulate_calibration``:
728 readings, 5 locations, 1 % occlusion glitches, ``demos.calibration.hold_rotation_deg`` jig
orientation error per hold, jitter ``jitter_rad`` on orientation) is fitted by the paper's method,
by ours as shipped (``params.yaml`` ``calibrate``: the robust rigid fit plus the GP correction,
method ``robust+gp``) and by the rigid fit alone (``calibrate.correction: false``). Each seed uses
its own room. Reported (mm, mean over seeds):

1. at the reference points, as the paper measures: the mean error and the leave-one-location-out
   error (fit on four locations, measure on the fifth), and the ratio ours / paper of each;
2. on demonstration poses against the demonstrator's noise-free ground truth (what the pipeline
   actually transforms): one demonstration of each default demo set's task per seed, tracked with
   the same noise in the calibrated room and, separately, in another room (a site whose
   distortion the calibration never saw); mean position error over all recorded, glitch-free
   samples and over those near the grid (within 0.3 m below the grid plane, where the insert is).

Targets: ours <= 1.0 mm mean error at 0.5 mm jitter with distortion (paper: 1.9 mm), and ours <= half
the paper method's error on the same readings.

Run: ``.venv/bin/python bench/calibration.py [--seeds 8]``; prints the tables and writes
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
NEAR_GRID_M = 0.3


def _demo_errors(art: dict[str, Any], demos: list[tuple[Any, Any, np.ndarray]]) -> tuple[float, float]:
    """Mean position error (m) of ``art`` applied to tracked demos: all samples, near-grid samples."""
    from hil.calibration import apply_calibration

    all_e, near_e = [], []
    for pose_world, pose_dtec, near in demos:
        e = np.linalg.norm(apply_calibration(art, pose_dtec)[:, :3] - pose_world[:, :3], axis=1)
        all_e.append(e)
        near_e.append(e[near])
    return float(np.mean(np.concatenate(all_e))), float(np.mean(np.concatenate(near_e)))


def run(seeds: int) -> dict[str, Any]:
    from hil.calibration import calibrate, method_name, readings_from_recording
    from hil.capture.calibration_sim import simulate_calibration
    from hil.capture.demonstrator import simulate_demo
    from hil.capture.tracker import room_seed_for, track
    from hil.config import load_params
    from hil.task import Task

    params = load_params(HERE.parent / "params.yaml")
    base = params.demos.noise
    cal = params.demos.calibration
    shipped = params.calibrate
    rigid_cfg = shipped.model_copy(update={"correction": False})
    task = Task(params.demos.calibration_location(params.demos.sites()[0]), cal.tile)  # site-a's cell
    # The demonstrations' motion (noise-free world poses) depends on the seed only; each row tracks it
    # with that row's noise.
    motion = {
        seed: [
            (
                simulate_demo(Task(s.location, s.tile), 1000 * seed + k, base, params.demos.dtec).pose_world,
                s.location[2],
            )
            for k, s in enumerate(params.demos.sets)
        ]
        for seed in range(seeds)
    }
    rows = []
    for distortion in (base.distortion_m, 0.0):
        for jitter in JITTERS_M:
            noise = base.model_copy(update={"jitter_m": jitter, "distortion_m": distortion})
            acc: dict[str, list[float]] = {}
            for seed in range(seeds):
                room = room_seed_for(f"bench-{seed}")
                rec = simulate_calibration(
                    task,
                    cal.readings,
                    seed,
                    noise,
                    params.demos.dtec,
                    cal.outlier_rate,
                    room,
                    cal.hold_rotation_deg,
                )
                readings = readings_from_recording(rec, task)
                ours = calibrate(readings, shipped)
                rigid = calibrate(readings, rigid_cfg)
                paper = ours["comparison"]["paper_table1"]
                vals = {
                    "paper_mean": paper["mean_error_m"],
                    "paper_loo": paper["heldout_mean_error_m"],
                    "ours_mean": ours["mean_error_m"],
                    "ours_loo": ours["heldout_mean_error_m"],
                    "rigid_mean": rigid["mean_error_m"],
                    "rigid_loo": rigid["heldout_mean_error_m"],
                    "rejected": ours["n_rejected"],
                }
                for where, rs in (("same", room), ("other", room_seed_for(f"bench-other-{seed}"))):
                    rng = np.random.default_rng([seed, rs, 0xBE4C])
                    demos = []
                    for pose_world, z_grid in motion[seed]:
                        pose_dtec, recorded, glitch = track(pose_world, rng, noise, params.demos.dtec, rs)
                        ok = recorded & ~glitch
                        near = pose_world[ok, 2] > z_grid - NEAR_GRID_M
                        demos.append((pose_world[ok], pose_dtec[ok], near))
                    for name, art in (("ours", ours), ("rigid", rigid)):
                        m_all, m_near = _demo_errors(art, demos)
                        vals[f"demo_{where}_{name}"] = m_all
                        vals[f"demo_{where}_{name}_near"] = m_near
                for k, v in vals.items():
                    acc.setdefault(k, []).append(float(v))
            row = {
                "jitter_m": jitter,
                "distortion_m": distortion,
                "seeds": seeds,
                **{k: float(np.mean(v)) for k, v in acc.items()},
                # Per seed, is the shipped method closer to the truth on the demos than the rigid one?
                "demo_same_ours_better_seeds": int(
                    np.sum(np.array(acc["demo_same_ours"]) < np.array(acc["demo_same_rigid"]))
                ),
            }
            row["ratio_mean"] = row["ours_mean"] / row["paper_mean"]
            row["ratio_loo"] = row["ours_loo"] / row["paper_loo"]
            rows.append(row)
    return {
        "method": method_name(shipped),
        "calibrate": shipped.model_dump(mode="json"),
        "noise": base.model_dump(mode="json"),
        "jig_rotation_deg": cal.hold_rotation_deg,
        "readings": cal.readings,
        "outlier_rate": cal.outlier_rate,
        "demo_tasks": [{"location": list(s.location), "tile": s.tile} for s in params.demos.sets],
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
        f"demonstrator noise (params.yaml demos.noise, only jitter_m and distortion_m varied below): "
        f"jitter {n['jitter_m'] * 1e3:.1f} mm + {n['jitter_rad']} rad, distortion {n['distortion_m'] * 1e3:.1f} mm "
        f"over {n['distortion_length_m']} m, dropouts {n['dropout_rate']}, glitches {n['glitch_rate']} of "
        f"~{n['glitch_m'] * 1e3:.0f} mm; calibration: {res['readings']} readings, {res['outlier_rate']:.0%} "
        f"occlusion glitches, jig orientation error {res['jig_rotation_deg']} deg/axis; "
        f"{args.seeds} seeds (one room each)"
    )
    print(f"ours = the shipped method: {res['method']} (params.yaml calibrate: {res['calibrate']})")
    print("\n1. error at the reference points (mm); LOO = leave one location out")
    head = (
        f"{'jitter mm':>9} {'distort mm':>10} | {'paper mean':>10} {'paper LOO':>9} | {'ours mean':>9} "
        f"{'ours LOO':>8} | {'ratio mean':>10} {'ratio LOO':>9} | {'rigid mean':>10} {'rigid LOO':>9} | "
        f"{'rejected':>8}"
    )
    print(head)
    print("-" * len(head))
    for r in res["rows"]:
        print(
            f"{r['jitter_m'] * 1e3:>9.1f} {r['distortion_m'] * 1e3:>10.1f} | {r['paper_mean'] * 1e3:>10.3f} "
            f"{r['paper_loo'] * 1e3:>9.3f} | {r['ours_mean'] * 1e3:>9.3f} {r['ours_loo'] * 1e3:>8.3f} | "
            f"{r['ratio_mean']:>10.2f} {r['ratio_loo']:>9.2f} | {r['rigid_mean'] * 1e3:>10.3f} "
            f"{r['rigid_loo'] * 1e3:>9.3f} | {r['rejected']:>8.1f}"
        )
    print(
        "\n2. demonstration poses vs the demonstrator's noise-free truth (mm, mean over samples; near = "
        f"within {NEAR_GRID_M} m below the grid)"
    )
    head2 = (
        f"{'jitter mm':>9} {'distort mm':>10} | {'same room: ours':>15} {'rigid':>6} {'ours near':>9} "
        f"{'rigid near':>10} {'ours better':>11} | {'other room: ours':>16} {'rigid':>6} {'ours near':>9} "
        f"{'rigid near':>10}"
    )
    print(head2)
    print("-" * len(head2))
    for r in res["rows"]:
        print(
            f"{r['jitter_m'] * 1e3:>9.1f} {r['distortion_m'] * 1e3:>10.1f} | "
            f"{r['demo_same_ours'] * 1e3:>15.3f} {r['demo_same_rigid'] * 1e3:>6.3f} "
            f"{r['demo_same_ours_near'] * 1e3:>9.3f} {r['demo_same_rigid_near'] * 1e3:>10.3f} "
            f"{r['demo_same_ours_better_seeds']:>6d}/{r['seeds']:<4d} | "
            f"{r['demo_other_ours'] * 1e3:>16.3f} {r['demo_other_rigid'] * 1e3:>6.3f} "
            f"{r['demo_other_ours_near'] * 1e3:>9.3f} {r['demo_other_rigid_near'] * 1e3:>10.3f}"
        )
    default = next(r for r in res["rows"] if r["jitter_m"] == 0.0005 and r["distortion_m"] > 0)
    met_abs = default["ours_mean"] <= TARGET_MEAN_M
    met_abs_loo = default["ours_loo"] <= TARGET_MEAN_M
    met_rel = all(r["ours_mean"] <= 0.5 * r["paper_mean"] for r in res["rows"])
    met_rel_loo = all(r["ours_loo"] <= 0.5 * r["paper_loo"] for r in res["rows"])
    met_rel_default = default["ours_mean"] <= 0.5 * default["paper_mean"]
    met_rel_default_loo = default["ours_loo"] <= 0.5 * default["paper_loo"]
    print()
    print(
        f"target ours <= {TARGET_MEAN_M * 1e3:.1f} mm at 0.5 mm jitter with distortion (paper reports "
        f"{PAPER_REPORTED_M * 1e3:.1f} mm): mean {'met' if met_abs else 'NOT met'} "
        f"({default['ours_mean'] * 1e3:.3f} mm), LOO {'met' if met_abs_loo else 'NOT met'} "
        f"({default['ours_loo'] * 1e3:.3f} mm)"
    )
    print(
        f"target ours <= half the paper method at the default noise: mean {'met' if met_rel_default else 'NOT met'} "
        f"({default['ratio_mean']:.2f}x), LOO {'met' if met_rel_default_loo else 'NOT met'} "
        f"({default['ratio_loo']:.2f}x); in every row: mean {'met' if met_rel else 'NOT met'}, "
        f"LOO {'met' if met_rel_loo else 'NOT met'}"
    )
    res.update(
        {
            "met_absolute": met_abs,
            "met_absolute_loo": met_abs_loo,
            "met_half_default": met_rel_default,
            "met_half_default_loo": met_rel_default_loo,
            "met_half_all_rows": met_rel,
            "met_half_all_rows_loo": met_rel_loo,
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
