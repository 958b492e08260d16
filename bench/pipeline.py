"""End-to-end pipeline timing: `hil run` on the default params (D1-D3, 8 primitives, 500 epochs,
50 trials per location), per stage, then a second `dvc repro` (after `dvc commit` records the run).

Runs in a temporary copy of the project, so the working tree's data/ is untouched.
Target: `hil run` <= 5 minutes on this 2-core machine; the second `dvc repro` < 10 s.
"""

from __future__ import annotations

import json
import os
import re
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

        sh(["git", "init", "-q"])
        sh([str(BIN / "dvc"), "init", "-q"])
        total, out = sh([str(BIN / "hil"), "run"])
        stages = {m.group(1): float(m.group(2)) for m in re.finditer(r"^(\w+)\s+([\d.]+) s$", out, re.M)}
        sh([str(BIN / "dvc"), "commit", "-f", "-q"])
        second, rep = sh([str(BIN / "dvc"), "repro"])
        ran = re.findall(r"Running stage '([^']+)'", rep)
        table3 = json.loads((root / "data" / "metrics" / "execution.json").read_text())["table3"]
        trials = {f"{d}/{loc}": r["trials"] for d, by in table3.items() for loc, r in by.items()}
    finally:
        shutil.rmtree(root, ignore_errors=True)

    print(f"{'stage':<12}{'seconds':>10}")
    for name, secs in stages.items():
        print(f"{name:<12}{secs:>10.1f}")
    print(f"{'hil run':<12}{total:>10.1f}   (target <= 300 s: {'met' if total <= 300 else 'NOT met'})")
    print(
        f"{'dvc repro #2':<12}{second:>10.1f}   stages re-run: {ran or 'none'} (target < 10 s: {'met' if second < 10 and not ran else 'NOT met'})"
    )
    print(f"trials per cell: {trials}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(
        json.dumps(
            {
                "hil_run_s": total,
                "stages_s": stages,
                "second_dvc_repro_s": second,
                "second_repro_stages_run": ran,
                "trials": trials,
            },
            indent=1,
        )
    )
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
