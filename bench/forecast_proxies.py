"""The forecast's proxies against the physics: what a sample's checks before moving say about how
its execution ends.

On calibration cells that the coverage map (``bench/coverage.py``) does not use (x 2.2-3.4 m,
y 1.35 and 1.65 m, ceiling 2.1 m, both tile sizes), every trial executes its first D3 policy sample
whatever its checks say (``execute.draws=1``). Per trial it records, before simulating:

- whether :func:`hil.robot.trials.check_draw` accepts the sample, and if not why (the tile path
  misses the cell, grazes a T-bar in tilt/insert/level, or cannot be planned);
- the arm's kinematic clearance to the grid and to the pick-up stand along the plan;
- the forecast's verdict (:func:`hil.robot.trials.draws_accepted` of the one-sample trial);

and then the simulated outcome. It prints, per proxy, how many trials it flags and how many of those
the physics still places, and the verdict's confusion table against the outcome. This is what the
forecast's rules rest on: the arm touching the grid or the stand predicts failure; a tile path a few
millimetres into a T-bar does not.

Usage: ``HIL_ROOT=<project with data/models/D3> .venv/bin/python bench/forecast_proxies.py [TRIALS]``
(default 6 per cell). It writes ``bench/results/forecast_proxies.json``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import flows  # noqa: E402,F401  (sets the process environment, telemetry off, before Prefect starts)

XS = (2.2, 2.5, 2.8, 3.1, 3.4)  # between and beside the coverage map's columns (2.35-3.55 m)
YS = (1.35, 1.65)
HEIGHT = 2.1  # the coverage map uses 2.0 and 2.2 m
GRAZE_BINS_MM = ((0, 5), (5, 10), (10, 20), (20, 40), (40, 1000))
SEED_OFFSET = 31_337  # added to execute.seed: neither the trials' nor the forecast's draws


def observe(spec: Any) -> dict[str, Any]:
    """One trial's proxies before it moves, then its simulated outcome."""
    from hil.robot.sim import CeilingScene
    from hil.robot.trials import ARM_CHECK_CONFIGS, check_draw, draws_accepted, run_trial
    from hil.task import Task

    task = Task.from_dict(spec.task)
    # The proxies as measured: any tile-grid touch flagged, the arm's clearance apart.
    strict = replace(spec, execute=spec.execute.model_copy(update={"graze_tolerance_m": 0.0}))
    with CeilingScene(task, spec.execute.robot, spec.pickup_pose) as scene:
        _, plan, clear, why = check_draw(strict, task, scene, 0, plan_anyway=True, arm=False)
        arm_grid = arm_stand = None
        if plan is not None and plan.reason is None:
            q = plan.q[:: max(1, len(plan.q) // ARM_CHECK_CONFIGS)]
            arm_grid = scene.robot_clearance(q, scene.grid)[0]
            arm_stand = scene.robot_clearance(q, scene.stand)[0]
    verdict = draws_accepted(spec)[1]
    rec = run_trial(spec)
    return {
        "planned": plan is not None and plan.reason is None,
        "rejected": None if why is None else why.split(":")[0],
        "tile_grid_m": clear["after_m"],  # the tile path's grid clearance after clear_grid
        "arm_grid_m": arm_grid,
        "arm_stand_m": arm_stand,
        "verdict": verdict,
        "success": rec.success,
        "reason": rec.reason,
    }


def run(trials: int) -> list[dict[str, Any]]:
    from flows.execute import model_source
    from hil import paths
    from hil.config import load_params
    from hil.robot.trials import trial_specs
    from hil.task import Task

    params = load_params(paths.params_file())
    ep = params.execute.model_copy(update={"draws": 1})
    tp = params.trajectory
    make_for = model_source(paths.models_dir() / "D3", ep, tp)
    rows: list[dict[str, Any]] = []
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max(1, params.runtime.workers), mp_context=ctx) as pool:
        for tile in ("2x2", "1x1"):
            for y in YS:
                for x in XS:
                    task = Task(location=(x, y, HEIGHT), tile=tile)  # type: ignore[arg-type]
                    specs = trial_specs(ep, tp, task, make_for(task), trials, ep.seed + SEED_OFFSET)
                    for r in pool.map(observe, specs):
                        rows.append({"tile": tile, "location": [x, y, HEIGHT], **r})
                    done = rows[-trials:]
                    print(
                        f"{tile} ({x:.2f}, {y:.2f}, {HEIGHT:.2f}): {sum(r['success'] for r in done)}/{trials} placed",
                        file=sys.stderr,
                        flush=True,
                    )
    return rows


def proxies(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per proxy: trials it flags, and the share of those the physics places."""
    tests = {
        "accepted by check_draw (its arm check aside)": lambda r: r["rejected"] is None,
        "rejected: tile path grazes a T-bar": lambda r: r["rejected"] == "tile_grid_clearance",
        "rejected: tile path misses the cell": lambda r: r["rejected"] == "placement",
        "no plan (IK)": lambda r: not r["planned"],
        "planned, arm into the grid": lambda r: r["planned"] and r["arm_grid_m"] < 0,
        "planned, arm into the grid by up to 1 cm": lambda r: r["planned"] and -0.01 <= r["arm_grid_m"] < 0,
        "planned, arm into the grid by more than 1 cm": lambda r: r["planned"] and r["arm_grid_m"] < -0.01,
        "planned, arm into the stand": lambda r: r["planned"] and r["arm_stand_m"] < 0,
        "planned, arm into the stand by up to 1 cm": lambda r: r["planned"] and -0.01 <= r["arm_stand_m"] < 0,
        "planned, arm clear of grid and stand": lambda r: (
            r["planned"] and r["arm_grid_m"] >= 0 and r["arm_stand_m"] >= 0
        ),
    }
    # How deep a grazing tile path goes, against what the physics does with it (the arm clear).
    for lo, hi in GRAZE_BINS_MM:
        tests[f"arm clear, tile path {lo}-{hi} mm into a T-bar"] = lambda r, lo=lo, hi=hi: (
            r["rejected"] == "tile_grid_clearance"
            and r["planned"]
            and r["arm_grid_m"] >= 0
            and r["arm_stand_m"] >= 0
            and lo <= -1000 * r["tile_grid_m"] < hi
        )
    out = []
    for name, test in tests.items():
        hit = [r for r in rows if test(r)]
        out.append(
            {
                "proxy": name,
                "trials": len(hit),
                "placed": sum(r["success"] for r in hit),
                "placed_share": sum(r["success"] for r in hit) / len(hit) if hit else None,
            }
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trials", nargs="?", type=int, default=6)
    args = ap.parse_args()
    t0 = time.perf_counter()
    rows = run(args.trials)
    table = proxies(rows)
    conf = {
        f"{'predicted' if v else 'not predicted'} / {'placed' if s else 'failed'}": sum(
            (r["verdict"] is v) and (r["success"] is s) for r in rows
        )
        for v in (True, False)
        for s in (True, False)
    }
    accuracy = sum(r["verdict"] == r["success"] for r in rows) / len(rows)
    wall = time.perf_counter() - t0
    print(f"\nForecast proxies against the physics: {len(rows)} one-sample D3 trials, {wall:.0f} s")
    print(f"{'proxy':46}{'trials':>8}{'placed':>8}{'share':>8}")
    for t in table:
        share = "-" if t["placed_share"] is None else f"{100 * t['placed_share']:.0f}%"
        print(f"{t['proxy']:46}{t['trials']:>8}{t['placed']:>8}{share:>8}")
    print("\nThe forecast's verdict on each trial's sample against its outcome:")
    for k, v in conf.items():
        print(f"  {k:28}{v:>5}")
    print(f"  agreement {100 * accuracy:.1f}%")
    results = ROOT / "bench" / "results"
    results.mkdir(exist_ok=True)
    doc = {"trials_per_cell": args.trials, "proxies": table, "verdict": conf, "agreement": accuracy}
    (results / "forecast_proxies.json").write_text(
        json.dumps({**doc, "wall_s": wall, "rows": rows}, indent=1)
    )
    print(f"wrote {results / 'forecast_proxies.json'}")


if __name__ == "__main__":
    main()
