"""AprilTag localisation: tag pose error in rendered images, and the task location error after the
grid's offset is corrected by the tags.

1. **Tag pose**: the sample model's tag 6 (beside cell C-06) seen from 1.0, 1.5 and 2.0 m below, at
   three camera resolutions, from 8 camera positions on a 0.1 m ring around the point below the tag
   (the camera looking straight up). Each image goes through the detector (OpenCV's AprilTag 36h11)
   and a PnP solve (IPPE) of that tag alone; the error is the distance of the tag centre so found
   from its true centre (and its parts across the view, in plan, and along it, in height), and the
   angle between the found and true face normals. One 8 cm tag fixes its position across the view
   well and along the view poorly (from its apparent size alone), which is why the localisation of
   part 2 fits the corners of two tags a pitch apart with the camera's pose known instead.
2. **Location after correction**: the grid installed 0-5 cm off the model in four directions
   (along x, along y, diagonal in plan, and diagonal with a height error), for the open cells
   C-06, C-07, C-10 and C-11; the robot's camera (default 1280 x 960, 60 deg vertical field of
   view) below a point midway between the cell's tag and a neighbour's, at the first of 1.0, 0.8
   and 0.6 m below that the arm reaches (:func:`hil.bim.tags.survey`). The error is the distance
   of the corrected location from the cell's true location. Target: at most 2 mm.

3. **End to end** (``--e2e``): ``hil task --ifc <sample model> --cell C-07 --trials 20`` in a fresh
   project directory (an empty lake: the task requests its demonstrations, trains and executes),
   with the grid installed 3 cm off its model along x (``--set execute.site_offset_m=[0.03,0,0]``),
   with the tag correction and without it (``--no-tags``). Target: at least 95 % of the 20 trials
   with the correction.

The camera's intrinsics are pybullet's TinyRenderer's (hil.bim.tags.Camera.K): its principal
point was read off a render at zero offset of cell C-06 at 640 x 480 (a camera 1 m below, 50 deg
field of view), a view close to those of part 2.

Run: ``.venv/bin/python bench/tags.py [--e2e]``; prints the tables and writes
``bench/results/tags.json`` (``--e2e`` adds part 3, a few minutes).
"""

from __future__ import annotations

import json
import math
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "tags.json"
RESOLUTIONS = [(640, 480), (1280, 960), (1920, 1440)]
DISTANCES = [1.0, 1.5, 2.0]
RING = 8
OFFSETS_CM = [0, 1, 2, 3, 4, 5]
DIRECTIONS = {"x": (1, 0, 0), "y": (0, 1, 0), "plan diagonal": (1, -1, 0), "with height": (1, 1, 1)}
CELLS = ["C-06", "C-07", "C-10", "C-11"]
TARGET_MM = 2.0


def pose_part() -> list[dict[str, Any]]:
    from hil.bim import DEFAULT_DESIGN
    from hil.bim.tags import Camera, TagScene, camera_below, detect

    cell = next(c for c in DEFAULT_DESIGN.cells() if c.grid_id == "C-06")
    truth = np.asarray(cell.tag_position, dtype=float)
    rows = []
    with TagScene(DEFAULT_DESIGN.cells()) as scene:
        for w, h in RESOLUTIONS:
            cam = Camera(w, h)
            for dist in DISTANCES:
                pos_err, lat_err, dep_err, ang_err, missed = [], [], [], [], 0
                t0 = time.perf_counter()
                for k in range(RING):
                    a = 2 * math.pi * k / RING
                    T = camera_below(truth + 0.1 * np.array([math.cos(a), math.sin(a), 0.0]), dist)
                    hits = [d for d in detect(scene.image(cam, T), cam) if d.tag_id == cell.tag_id]
                    if not hits:
                        missed += 1
                        continue
                    T_world_tag = T @ hits[0].T_camera_tag
                    e = T_world_tag[:3, 3] - truth
                    pos_err.append(1e3 * float(np.linalg.norm(e)))
                    lat_err.append(1e3 * float(np.linalg.norm(e[:2])))
                    dep_err.append(1e3 * abs(float(e[2])))
                    normal = T_world_tag[:3, 2]  # out of the tag's face: down (-z) for a ceiling tag
                    ang_err.append(math.degrees(math.acos(max(-1.0, min(1.0, -float(normal[2]))))))
                rows.append(
                    {
                        "resolution": f"{w}x{h}",
                        "distance_m": dist,
                        "images": RING,
                        "detected": RING - missed,
                        "position_error_mm_mean": round(float(np.mean(pos_err)), 2) if pos_err else None,
                        "position_error_mm_max": round(float(np.max(pos_err)), 2) if pos_err else None,
                        "across_view_error_mm_max": round(float(np.max(lat_err)), 2) if lat_err else None,
                        "along_view_error_mm_max": round(float(np.max(dep_err)), 2) if dep_err else None,
                        "normal_error_deg_mean": round(float(np.mean(ang_err)), 2) if ang_err else None,
                        "normal_error_deg_max": round(float(np.max(ang_err)), 2) if ang_err else None,
                        "s_per_image": round((time.perf_counter() - t0) / RING, 3),
                    }
                )
                print(f"pose: {rows[-1]}", flush=True)
    return rows


def correction_part() -> list[dict[str, Any]]:
    from hil.bim import DEFAULT_DESIGN
    from hil.bim.tags import survey

    cells = {c.grid_id: c for c in DEFAULT_DESIGN.cells()}
    rows = []
    for cm in OFFSETS_CM:
        errs, before, tags, dist = [], [], set(), set()
        for d in DIRECTIONS.values():
            u = np.asarray(d, dtype=float)
            off = 0.01 * cm * u / np.linalg.norm(u)
            for gid in CELLS:
                c = cells[gid]
                loc = survey(DEFAULT_DESIGN.cells(), c, off)
                true = np.asarray(c.location) + off
                errs.append(1e3 * float(np.linalg.norm(np.asarray(loc.location) - true)))
                before.append(1e3 * float(np.linalg.norm(off)))
                tags.add(len(loc.tags))
                dist.add(loc.camera_distance_m)
        rows.append(
            {
                "site_offset_cm": cm,
                "cases": len(errs),
                "uncorrected_error_mm": round(float(np.mean(before)), 2),
                "corrected_error_mm_mean": round(float(np.mean(errs)), 3),
                "corrected_error_mm_max": round(float(np.max(errs)), 3),
                "tags_per_fit": sorted(tags),
                "camera_distances_m": sorted(dist),
            }
        )
        print(f"correction: {rows[-1]}", flush=True)
    return rows


def e2e_part(offset: tuple[float, float, float] = (0.03, 0.0, 0.0), trials: int = 20) -> list[dict[str, Any]]:
    import os
    import shutil
    import subprocess
    import sys
    import tempfile

    from hil.bim import sample_model

    exe = str(Path(sys.executable).with_name("hil"))
    rows = []
    with tempfile.TemporaryDirectory(prefix="hil-bench-tags-") as tmp:
        shutil.copy(HERE.parent / "params.yaml", Path(tmp) / "params.yaml")
        env = {**os.environ, "AWS_EC2_METADATA_DISABLED": "true", "HIL_ROOT": tmp}
        for mode in ("--tags", "--no-tags"):
            t0 = time.perf_counter()
            cmd = [exe, "task", "--ifc", str(sample_model()), "--cell", "C-07", "--trials", str(trials), mode]
            cmd += ["--set", f"execute.site_offset_m=[{offset[0]},{offset[1]},{offset[2]}]"]
            proc = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True, timeout=3600)
            if proc.returncode != 0:
                rows.append({"mode": mode, "error": (proc.stderr.strip().splitlines() or ["?"])[-1][:300]})
                print(f"e2e: {rows[-1]}", flush=True)
                continue
            doc = json.loads(proc.stdout[proc.stdout.index("{") :])
            ex = doc["execute"]
            rows.append(
                {
                    "mode": mode,
                    "site_offset_m": list(offset),
                    "measured_offset_m": (doc["bim"]["tag_correction"] or {}).get("offset_m"),
                    "task_location": doc["bim"]["location"],
                    "trials": ex["trials"],
                    "success_rate": ex["success_rate"],
                    "first_sample_success_rate": ex["first_sample_successes"] / ex["trials"]
                    if ex["trials"]
                    else None,
                    "failures": {k: v for k, v in ex["failures"].items() if v},
                    "placement_error_mm_median": round(1e3 * ex["placement_error_m"]["median"], 2),
                    "wall_s": round(time.perf_counter() - t0, 1),
                }
            )
            print(f"e2e: {rows[-1]}", flush=True)
    return rows


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--e2e", action="store_true", help="also run hil task end to end (part 3)")
    args = ap.parse_args()
    previous = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    out: dict[str, Any] = {"pose": pose_part(), "correction": correction_part()}
    if args.e2e:
        out["e2e"] = e2e_part()
    elif "e2e" in previous:
        out["e2e"] = previous["e2e"]
    worst = max(r["corrected_error_mm_max"] for r in out["correction"])
    out["target_mm"] = TARGET_MM
    out["corrected_error_mm_worst"] = worst
    out["target_met"] = worst <= TARGET_MM
    out["machine"] = {"python": platform.python_version()}
    print(
        f"\n{'resolution':>10} {'dist m':>6} | {'found':>5} | {'pos err mm mean':>15} {'max':>6} | "
        f"{'across max':>10} {'along max':>9} | {'normal deg mean':>15} {'max':>5}"
    )
    for r in out["pose"]:
        f = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
        print(
            f"{r['resolution']:>10} {r['distance_m']:>6.1f} | {r['detected']:>2}/{r['images']:<2} | "
            f"{f(r['position_error_mm_mean']):>15} {f(r['position_error_mm_max']):>6} | "
            f"{f(r['across_view_error_mm_max']):>10} {f(r['along_view_error_mm_max']):>9} | "
            f"{f(r['normal_error_deg_mean']):>15} {f(r['normal_error_deg_max']):>5}"
        )
    print(
        f"\n{'offset cm':>9} {'cases':>5} | {'uncorrected mm':>14} | {'corrected mm mean':>17} {'max':>6} | tags per fit | camera m"
    )
    for r in out["correction"]:
        print(
            f"{r['site_offset_cm']:>9} {r['cases']:>5} | {r['uncorrected_error_mm']:>14.1f} | "
            f"{r['corrected_error_mm_mean']:>17.3f} {r['corrected_error_mm_max']:>6.3f} | {r['tags_per_fit']} | {r['camera_distances_m']}"
        )
    if "e2e" in out:
        print(f"\n{'hil task':>9} | {'success':>7} {'first':>6} | {'placement mm':>12} | failures")
        for r in out["e2e"]:
            if "error" in r:
                print(f"{r['mode']:>9} | failed: {r['error']}")
                continue
            print(
                f"{r['mode']:>9} | {r['success_rate']:>7.0%} {r['first_sample_success_rate']:>6.0%} | "
                f"{r['placement_error_mm_median']:>12.2f} | {r['failures'] or '-'}"
            )
    print(
        f"\nworst corrected location error {worst:.3f} mm (target <= {TARGET_MM} mm): {'met' if out['target_met'] else 'MISSED'}"
    )
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=2))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
