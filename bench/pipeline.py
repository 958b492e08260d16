"""End-to-end pipeline timing: `hil run` on the default params (D1-D3, 8 primitives, 500 epochs,
50 trials per location), per stage, then a second `dvc repro` (after `dvc commit` records the run).

Runs in a temporary copy of the project (its own hil/ and flows/ on PYTHONPATH, fresh data/, the
default local lake, MLflow in a local sqlite file, Prefect without a server), so the working tree's
data/ is untouched. The load average before and after is recorded: the machine may be shared. So is
the CPU time of `hil run` (user + system, over every process of the run): on a machine whose speed
drifts, it tells a slower machine (more CPU seconds for the same work) from idle waits.
Target: `hil run` <= 5 minutes on this 2-core machine; the second `dvc repro` < 10 s.

Run: ``.venv/bin/python bench/pipeline.py [--keep]``; prints a table, writes ``bench/results/pipeline.json``
(``--keep`` leaves the run's project copy in place and prints where).
"""

from __future__ import annotations

import json
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PROJECT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
RESULTS = PROJECT / "bench" / "results" / "pipeline.json"


def main() -> None:
    root = Path(tempfile.mkdtemp(prefix="hil-bench-pipeline-"))
    try:
        for name in ("hil", "flows"):
            shutil.copytree(PROJECT / name, root / name, ignore=shutil.ignore_patterns("__pycache__"))
        for name in ("dvc.yaml", "params.yaml"):
            shutil.copy(PROJECT / name, root / name)
        env = dict(os.environ)
        env.update(
            {
                "PATH": f"{BIN}{os.pathsep}{env['PATH']}",
                "PYTHONPATH": str(root),  # the copied code, not the (editable) install's working tree
                "HIL_ROOT": str(root),
                "PREFECT_HOME": str(root / ".prefect"),
                "MLFLOW_TRACKING_URI": f"sqlite:///{root / 'mlflow.db'}",
                "DVC_NO_ANALYTICS": "1",
                "AWS_EC2_METADATA_DISABLED": "true",
            }
        )
        env.pop("PREFECT_API_URL", None)

        def sh(cmd: list[str]) -> tuple[float, str]:
            t0 = time.perf_counter()
            p = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
            dt = time.perf_counter() - t0
            if p.returncode != 0:
                raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stdout[-4000:]}\n{p.stderr[-4000:]}")
            return dt, p.stdout

        load_before = os.getloadavg()
        sh(["git", "init", "-q"])
        sh([str(BIN / "dvc"), "init", "-q"])
        cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        total, out = sh([str(BIN / "hil"), "run"])
        cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
        load_after = os.getloadavg()
        stages = {m.group(1): float(m.group(2)) for m in re.finditer(r"^(\w+)\s+([\d.]+) s$", out, re.M)}
        sh([str(BIN / "dvc"), "commit", "-f", "-q"])
        second, rep = sh([str(BIN / "dvc"), "repro"])
        ran = re.findall(r"Running stage '([^']+)'", rep)
        table3 = json.loads((root / "data" / "metrics" / "execution.json").read_text())["table3"]
        trials = {f"{d}/{loc}": r["trials"] for d, by in table3.items() for loc, r in by.items()}
        success = {f"{d}/{loc}": r["success_rate"] for d, by in table3.items() for loc, r in by.items()}
        failures = {
            f"{d}/{loc}": {k: v for k, v in r["failures"].items() if v}
            for d, by in table3.items()
            for loc, r in by.items()
        }
        train = json.loads((root / "data" / "metrics" / "train.json").read_text())
        calib = json.loads((root / "data" / "calibration" / "site-a.json").read_text())
    finally:
        if "--keep" in sys.argv:
            print(f"kept the run's project copy at {root} (HIL_ROOT={root} bench/execute.py uses its models)")
        else:
            shutil.rmtree(root, ignore_errors=True)

    print(
        f"machine: {os.cpu_count()} cpus; load average (1/5/15 min) before {_load(load_before)}, after hil run {_load(load_after)}"
    )
    print(f"{'stage':<12}{'seconds':>10}")
    for name, secs in stages.items():
        print(f"{name:<12}{secs:>10.1f}")
    print(f"{'hil run':<12}{total:>10.1f}   (target <= 300 s: {'met' if total <= 300 else 'NOT met'})")
    print(f"{'  CPU s':<12}{cpu:>10.1f}   (user + system, every process of the run)")
    print(
        f"{'dvc repro #2':<12}{second:>10.1f}   stages re-run: {ran or 'none'} (target < 10 s: {'met' if second < 10 and not ran else 'NOT met'})"
    )
    print(f"trials per cell: {trials}")
    print("Table 3 from the trained policies (success rate per dataset/location):")
    for k, v in success.items():
        print(f"  {k:<14} {100 * v:5.1f}%   failures: {failures[k] or 'none'}")
    print("Table 2 from the same run (mm):")
    print(
        f"  {'dataset':<8}{'train':>8}{'held-out':>10}{'nearest':>9}{'time s':>8}{'GRU':>7}{'HMM':>7}  baselines held-out"
    )
    for d, m in sorted(train.items()):
        r, s_ = m["reactive"], m["sequential"]
        base = ", ".join(f"{b} {1000 * v['heldout_rmse_m']:.1f}" for b, v in sorted(m["baselines"].items()))
        print(
            f"  {d:<8}{1000 * r['train_rmse_m']:>8.3f}{1000 * r['heldout_rmse_m']:>10.1f}{1000 * r['nearest_demo_rmse_m']:>9.1f}"
            f"{r['train_time_s']:>8.1f}{100 * s_['accuracy']:>6.1f}%{100 * s_['hmm_accuracy']:>6.1f}%  {base}"
        )
    print(
        f"calibration: ours {1000 * calib['mean_error_m']:.3f} mm (held-out {1000 * calib['heldout_mean_error_m']:.3f}); "
        f"paper method {1000 * calib['comparison']['paper_table1']['mean_error_m']:.3f} mm"
    )
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(
        json.dumps(
            {
                "hil_run_s": total,
                "hil_run_cpu_s": cpu,
                "stages_s": stages,
                "second_dvc_repro_s": second,
                "second_repro_stages_run": ran,
                "trials": trials,
                "success_rate": success,
                "cpus": os.cpu_count(),
                "load_before": list(load_before),
                "load_after_hil_run": list(load_after),
            },
            indent=1,
        )
    )
    print(f"wrote {RESULTS}")


def _load(avg: tuple[float, float, float]) -> str:
    return " / ".join(f"{v:.2f}" for v in avg)


if __name__ == "__main__":
    main()
