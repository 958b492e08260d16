"""Execution benchmark: the Table-3 equivalent (dataset x location) over >= 50 simulated trials per cell.

Uses the trained policies in data/models/<name>/ (from `hil train`); a dataset without one is run
as a replay of a clean simulated demonstration at that location (marked ``replay``). Prints the
table with the paper's numbers (5 trials per cell) beside ours and writes bench/results/execute.json.
Usage: .venv/bin/python bench/execute.py [TRIALS]
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hil import paths  # noqa: E402
from hil.config import load_params  # noqa: E402


def _predicted(r: dict) -> str:
    """The cell's forecast made before its trials: P(success) (P(first sample accepted))."""
    if r.get("predicted_success") is None:
        return "-"
    return f"{100 * r['predicted_success']:.0f}% ({100 * r['predicted_first_sample']:.0f}%)"


def main() -> None:
    trials = int(sys.argv[1]) if len(sys.argv) > 1 else 50
    params = load_params(ROOT / "params.yaml", [f"execute.trials={trials}"])
    runs = ROOT / "bench" / "results" / "execute_runs"
    # The stage itself (the execute flow, its trials on the local task runner); its MLflow record
    # goes to a scratch store, not the project's.
    import tempfile

    os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{tempfile.mkdtemp()}/bench-mlflow.db"
    from flows.execute import execute_flow

    t0 = time.perf_counter()
    res = execute_flow(
        params=params, models=str(paths.models_dir()), out=str(runs), metrics=str(runs / "table3.json")
    )
    wall = time.perf_counter() - t0
    table = res["table3"]
    n_cells = sum(len(v) for v in table.values())
    per_trial = wall / max(1, trials * n_cells)
    print(
        f"Table 3 equivalent: {trials} trials per cell, {params.runtime.workers} workers, {wall:.1f} s total"
    )
    print(
        f"{'dataset':<8}{'location':<10}{'source':<8}{'success':>9}{'first sample':>13}{'ci95':>16}{'paper':>8}"
        "  failures (non-zero)  median err mm  redrawn  predicted (first)"
    )
    for name, locs in table.items():
        for loc, r in locs.items():
            fails = ", ".join(f"{k}={v}" for k, v in r["failures"].items() if v) or "-"
            med = r["placement_error_m"]["median"]
            paper = "-" if r["paper_success_rate"] is None else f"{100 * r['paper_success_rate']:.0f}%"
            ci = f"[{100 * r['ci95'][0]:.0f}, {100 * r['ci95'][1]:.0f}]%"
            first = r.get("first_sample_success_rate")
            first_s = "-" if first is None else f"{100 * first:.0f}%"
            print(
                f"{name:<8}{loc:<10}{r['source']:<8}{100 * r['success_rate']:>8.0f}%{first_s:>13}{ci:>16}{paper:>8}  {fails:<20} "
                f"{'-' if med is None else f'{1000 * med:.2f}':>13}  {r.get('redrawn', '-'):>7}  {_predicted(r)}"
            )
    print(
        f"wall time per trial (incl. process start-up, {params.runtime.workers} workers): {per_trial:.2f} s"
    )
    in_model = {
        f"{name}/{loc}": _policy_draws(params, runs / name / loc, name)
        for name, locs in table.items()
        for loc, r in locs.items()
        if r["source"] == "policy"
    }
    print(
        "the policy's own redraws of the trials' first samples (its grid limit, train.max_grid_penetration_m):"
    )
    for cell, d in in_model.items():
        print(
            f"  {cell:<14} first rollout within the limit in {d['first_within']} of {d['trials']} trials, "
            f"{d['rollouts']} rollouts drawn for them"
        )
    out = ROOT / "bench" / "results" / "execute.json"
    out.write_text(
        json.dumps(
            {
                "trials": trials,
                "wall_s": wall,
                "s_per_trial": per_trial,
                "table3": table,
                "policy_draws": in_model,
            },
            indent=2,
        )
    )


def _policy_draws(params: object, run_dir: Path, name: str) -> dict[str, int]:
    """For a cell's trials, how many rollouts the policy drew for each one's first sample: the
    rollout of draw 0 repeated from each record's seed and pick-up, as the stage rolls it out."""
    from hil.robot.sources import cached_policy, policy_rollout
    from hil.task import Task

    doc = json.loads((run_dir / "execution.json").read_text())
    task = Task.from_dict(doc["task"])
    policy = cached_policy(paths.models_dir() / name)
    strategy = int(doc["source"]["strategy"]["strategy"])
    attempts = [
        policy_rollout(policy, task, rec["pickup_pose"], rec["seed"], strategy, sample=True).attempts
        for rec in doc["records"]
    ]
    return {"trials": len(attempts), "first_within": sum(a == 1 for a in attempts), "rollouts": sum(attempts)}


if __name__ == "__main__":
    main()
