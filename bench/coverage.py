"""Coverage map: where the D3 policy works. It is executed over a grid of target cells around the
demonstrated ones, and each cell's forecast is set beside what its trials did.

The grid is 5 x 3 cells (x 2.35-3.55 m, y 1.2-1.8 m, 0.3 m apart) at ceiling heights 2.0 and 2.2 m,
for each tile size D3 has demonstrations of (2x2 and 1x1). Each cell runs ``execute_run`` as
``hil execute`` does: first the forecast (``hil/robot/forecast.py``: the reach check, then
``execute.forecast_samples`` policy samples through the robot's checks), then TRIALS trials. A cell
out of reach is reported so by the pre-check and runs no trial.

It reports per cell the predicted P(success) and the first-sample share, then success and
first-sample success over the trials. Over the reachable cells it gives the worst success, the
Brier score of the predicted P(success) against every trial's outcome, and a reliability table:
trials grouped by predicted P(success), against the share that succeeded.

Usage: ``HIL_ROOT=<project with data/models/D3> .venv/bin/python bench/coverage.py [TRIALS]
[--tiles 2x2 1x1] [--into-project]``. It writes ``bench/results/coverage.json`` and
``bench/results/coverage.png`` (a heat map per tile and height). With ``--into-project`` it also
writes ``data/metrics/coverage.json``, which ``hil report`` shows.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import flows  # noqa: E402,F401  (sets the process environment, telemetry off, before Prefect starts)
from hil import paths  # noqa: E402
from hil.config import load_params  # noqa: E402

XS = (2.35, 2.65, 2.95, 3.25, 3.55)  # the demonstrated cells are (2.95, 1.5) and (3.5, 1.5) at 2.0 m
YS = (1.2, 1.5, 1.8)
HEIGHTS = (2.0, 2.2)
BINS = (0.0, 0.2, 0.4, 0.6, 0.8, 0.95, 1.0001)  # reliability table: predicted P(success) groups


def run_cells(trials: int, tiles: list[str], dataset: str = "D3") -> dict[str, Any]:
    """Every cell of the map: its forecast and its trials' outcomes (a Prefect flow, as the
    execute stage is, so its tasks run and log within a flow run)."""
    from prefect import flow

    return dict(flow(name="coverage-map")(_cells)(trials, tiles, dataset))


def _cells(trials: int, tiles: list[str], dataset: str) -> dict[str, Any]:
    from flows._common import task_runner
    from flows.execute import _checker, _runner, model_source
    from hil.robot.execute import execute_run
    from hil.task import Task

    params = load_params(paths.params_file())
    ep, tp = params.execute, params.trajectory
    make_for = model_source(paths.models_dir() / dataset, ep, tp)
    cells = []
    with (
        tempfile.TemporaryDirectory(prefix="hil-bench-coverage-") as tmp,
        task_runner(params.runtime) as runner,
    ):
        run, check = _runner(runner, params.runtime), _checker(runner, params.runtime)
        for tile in tiles:
            for z in HEIGHTS:
                for y in YS:
                    for x in XS:
                        t0 = time.perf_counter()
                        task = Task(location=(x, y, z), tile=tile)  # type: ignore[arg-type]
                        out = Path(tmp) / f"{tile}-{x}-{y}-{z}"
                        s = execute_run(
                            ep, tp, task, make_for(task), out, trials=trials, run=run, check=check
                        )
                        doc = json.loads((out / "execution.json").read_text())
                        fc = s.forecast or {}
                        cells.append(
                            {
                                "tile": tile,
                                "location": [x, y, z],
                                "reachable": bool(fc.get("reachable")),
                                "out_of_reach": s.abstained if not fc.get("reachable") else None,
                                "predicted_success": fc.get("p_success"),
                                "predicted_first_sample": fc.get("p_first"),
                                "forecast_failures": fc.get("failures", {}),
                                "trials": s.trials,
                                "success_rate": s.success_rate if s.trials else None,
                                "first_sample_success_rate": s.first_sample_success_rate
                                if s.trials
                                else None,
                                "failures": {k: v for k, v in s.failures.items() if v},
                                "outcomes": [bool(r["success"]) for r in doc["records"]],
                                "wall_s": time.perf_counter() - t0,
                            }
                        )
                        c = cells[-1]
                        print(
                            f"{tile} ({x:.2f}, {y:.2f}, {z:.2f}): "
                            + (
                                f"success {100 * c['success_rate']:.0f}% predicted {100 * c['predicted_success']:.0f}%"
                                if c["reachable"]
                                else "out of reach"
                            )
                            + f" ({c['wall_s']:.1f} s)",
                            file=sys.stderr,
                            flush=True,
                        )
    return {"dataset": dataset, "trials_per_cell": trials, "cells": cells}


def scores(cells: list[dict[str, Any]]) -> dict[str, Any]:
    """Worst success over reachable cells, the Brier score over their trials, the reliability table."""
    reach = [c for c in cells if c["reachable"]]
    p = np.array([c["predicted_success"] for c in reach for _ in c["outcomes"]], dtype=float)
    y = np.array([o for c in reach for o in c["outcomes"]], dtype=float)
    table = []
    for lo, hi in itertools.pairwise(BINS):
        m = (p >= lo) & (p < hi)
        if m.any():
            table.append(
                {
                    "predicted": [lo, min(hi, 1.0)],
                    "trials": int(m.sum()),
                    "mean_predicted": float(p[m].mean()),
                    "observed": float(y[m].mean()),
                }
            )
    return {
        "cells": len(cells),
        "reachable_cells": len(reach),
        "out_of_reach_cells": len(cells) - len(reach),
        "min_success_reachable": min((c["success_rate"] for c in reach), default=None),
        "cells_at_least_95": sum(c["success_rate"] >= 0.95 for c in reach),
        "brier": float(np.mean((p - y) ** 2)) if len(y) else None,
        "brier_cells": float(np.mean([(c["predicted_success"] - c["success_rate"]) ** 2 for c in reach]))
        if reach
        else None,
        "reliability": table,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trials", nargs="?", type=int, default=20)
    ap.add_argument("--tiles", nargs="+", default=["2x2", "1x1"])
    ap.add_argument("--into-project", action="store_true", help="also write data/metrics/coverage.json")
    args = ap.parse_args()
    os.environ.setdefault("MLFLOW_TRACKING_URI", f"sqlite:///{tempfile.mkdtemp()}/bench-mlflow.db")
    t0 = time.perf_counter()
    doc = run_cells(args.trials, args.tiles)
    doc["summary"] = scores(doc["cells"])
    doc["wall_s"] = time.perf_counter() - t0
    s = doc["summary"]
    print(f"\nCoverage map of the D3 policy: {args.trials} trials per reachable cell, {doc['wall_s']:.0f} s")
    print(
        f"{'tile':5}{'x':>6}{'y':>6}{'z':>6}  {'predicted':>9}{'p first':>8}{'success':>9}{'first':>7}  failures"
    )
    for c in doc["cells"]:
        x, y, z = c["location"]
        if not c["reachable"]:
            print(f"{c['tile']:5}{x:>6.2f}{y:>6.2f}{z:>6.2f}  {c['out_of_reach']}")
            continue
        fails = ", ".join(f"{k}={v}" for k, v in c["failures"].items()) or "-"
        print(
            f"{c['tile']:5}{x:>6.2f}{y:>6.2f}{z:>6.2f}  {c['predicted_success']:>9.2f}{c['predicted_first_sample']:>8.2f}"
            f"{100 * c['success_rate']:>8.0f}%{100 * c['first_sample_success_rate']:>6.0f}%  {fails}"
        )
    print("\nReliability: trials grouped by predicted P(success)")
    for r in s["reliability"]:
        print(
            f"  predicted {r['predicted'][0]:.2f}-{r['predicted'][1]:.2f}: {r['trials']:>4} trials, "
            f"mean predicted {r['mean_predicted']:.3f}, observed {r['observed']:.3f}"
        )
    worst = s["min_success_reachable"]
    print(
        f"\nreachable cells {s['reachable_cells']} of {s['cells']} ({s['out_of_reach_cells']} out of reach by the pre-check); "
        f"worst success {'-' if worst is None else f'{100 * worst:.0f}%'}; "
        f"{s['cells_at_least_95']} cells at >= 95%; Brier score {s['brier']:.4f} over trials ({s['brier_cells']:.4f} over cells)"
    )
    ok95 = worst is not None and worst >= 0.95
    okb = s["brier"] is not None and s["brier"] <= 0.05
    print(
        f"targets: >= 95% on every reachable cell -> {'met' if ok95 else 'NOT met'}; Brier <= 0.05 -> {'met' if okb else 'NOT met'}"
    )
    results = ROOT / "bench" / "results"
    results.mkdir(exist_ok=True)
    (results / "coverage.json").write_text(json.dumps(doc, indent=1))
    from hil.report.plots import plot_coverage

    plot_coverage(doc, results / "coverage.png")
    if args.into_project:
        paths.metrics_dir().mkdir(parents=True, exist_ok=True)
        (paths.metrics_dir() / "coverage.json").write_text(json.dumps(doc, indent=1))
    print(f"wrote {results / 'coverage.json'} and {results / 'coverage.png'}")


if __name__ == "__main__":
    main()
