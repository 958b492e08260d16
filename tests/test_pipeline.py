"""End to end: the whole pipeline on tiny settings, through `hil run` and through `dvc repro`.

These are the slowest tests (real Prefect runs, real training, real pybullet trials), kept small:
2 demos per set, few epochs, 2 trials per location.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

PROJECT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent

TINY = {
    "demos": {
        "sets": [
            {
                "name": "d1",
                "location": [2.95, 1.5, 2.0],
                "tile": "2x2",
                "count": 3,
                "seed": 1,
                "site": "site-a",
                "demonstrator": "worker-1",
            },
            {
                "name": "d2",
                "location": [2.95, 1.5, 2.0],
                "tile": "1x1",
                "count": 2,
                "seed": 2,
                "site": "site-a",
                "demonstrator": "worker-2",
            },
            {
                "name": "d3",
                "location": [3.5, 1.5, 2.0],
                "tile": "2x2",
                "count": 2,
                "seed": 3,
                "site": "site-b",
                "demonstrator": "worker-3",
            },
        ],
        "calibration": {"readings": 200},
    },
    "train": {"epochs": 30, "gru_epochs": 30, "folds": 2, "datasets": ["D1", "D3"]},
    "execute": {"trials": 2, "datasets": ["D3"]},
    "runtime": {"workers": 1},
}


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def make_project(root: Path) -> dict[str, str]:
    """A copy of the project with tiny params; returns the environment to run `hil` / `dvc` in it."""
    for name in ("hil", "flows"):
        shutil.copytree(PROJECT / name, root / name, ignore=shutil.ignore_patterns("__pycache__", "robots"))
    (root / "hil" / "robots").symlink_to(PROJECT / "hil" / "robots")
    shutil.copy(PROJECT / "dvc.yaml", root / "dvc.yaml")
    params = _merge(yaml.safe_load((PROJECT / "params.yaml").read_text()), TINY)
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    env = dict(os.environ)
    env.update(
        {
            "PATH": f"{BIN}{os.pathsep}{env.get('PATH', '')}",
            "HIL_ROOT": str(root),
            "PREFECT_HOME": str(root / ".prefect"),
            "MLFLOW_TRACKING_URI": f"sqlite:///{root / 'mlflow.db'}",
        }
    )
    env.pop("PREFECT_API_URL", None)
    return env


def run(
    cmd: list[str], cwd: Path, env: dict[str, str], timeout: float = 900
) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


@pytest.mark.slow
@pytest.mark.flow
def test_hil_run_produces_the_report_with_measured_numbers(tmp_path: Path) -> None:
    env = make_project(tmp_path)
    run([str(BIN / "hil"), "run"], tmp_path, env)
    page = (tmp_path / "reports" / "index.html").read_text()
    train = json.loads((tmp_path / "data" / "metrics" / "train.json").read_text())
    execution = json.loads((tmp_path / "data" / "metrics" / "execution.json").read_text())["table3"]
    # One calibration per site, each from its own room; D3 used both (d3 is site-b's).
    cal = {
        s: json.loads((tmp_path / "data" / "calibration" / f"{s}.json").read_text())
        for s in ("site-a", "site-b")
    }
    d3 = json.loads((tmp_path / "data" / "datasets" / "D3" / "manifest.json").read_text())
    assert d3["calibration_ids"] == {s: c["id"] for s, c in cal.items()}
    assert set(train) == {"D1", "D3"}
    # The report's tables carry the measured numbers, formatted as the report formats them.
    assert f"{1000 * train['D3']['reactive']['train_rmse_m']:.3f}" in page
    transport = train["D3"]["reactive"]["per_primitive"]["transport"]
    assert f"<td>transport</td><td>{1000 * transport['train_rmse_m']:.3f}</td>" in page
    assert all(f"{1000 * c['mean_error_m']:.3f}" in page for c in cal.values())
    rate = execution["D3"]["original"]["success_rate"]
    assert f"{100 * rate:.0f}%" in page
    # The DVC metrics are the headline figures, numbers only, taken from the full records.
    head = {
        s: json.loads((tmp_path / "data" / "metrics" / "headline" / f"{s}.json").read_text())
        for s in ("calibration", "train", "execution")
    }
    assert all(isinstance(v, float) for doc in head.values() for _, v in _leaves(doc))
    assert head["execution"]["D3"]["original"]["success"] == rate
    first = execution["D3"]["original"]["first_sample_success_rate"]
    assert head["execution"]["D3"]["original"]["first_sample_success"] == first <= rate
    assert head["train"]["D3"]["heldout_error_mm"] == pytest.approx(
        1e3 * train["D3"]["reactive"]["heldout_rmse_m"]
    )
    assert execution["D3"]["original"]["trials"] == 2
    # A policy trial may draw further latent samples (execute.draws); each record says how many it drew.
    records = json.loads((tmp_path / "data" / "eval" / "D3" / "original" / "execution.json").read_text())
    draws = yaml.safe_load((tmp_path / "params.yaml").read_text())["execute"]["draws"]
    assert all(1 <= r["draws"] <= draws and len(r["rejected"]) == r["draws"] - 1 for r in records["records"])
    # Knowledge went back to the lake, as safetensors + JSON with a manifest.
    knowledge = list((tmp_path / "data" / "lake" / "knowledge").glob("*/MANIFEST.sha256"))
    assert len(knowledge) == 2
    # MLflow lines the runs up: training errors and execution success of the same policy in one row.
    rows = json.loads(run([str(BIN / "hil"), "compare", "--json"], tmp_path, env).stdout)
    by_dataset = {r["dataset"]: r for r in rows}
    assert set(by_dataset) == {"D1", "D3"}
    assert by_dataset["D3"]["reactive.heldout_rmse_m"] == pytest.approx(
        train["D3"]["reactive"]["heldout_rmse_m"]
    )
    assert by_dataset["D3"]["execute.original.success_rate"] == pytest.approx(rate)

    # Each row names its registered version; the champion alias is on the best Table-3 policy.
    def score(r: dict[str, Any]) -> tuple[float, float, int]:
        cells = [k for k in r if k.startswith("execute.") and k.endswith(".success_rate")]
        firsts = [r.get(k.replace(".success_rate", ".first_sample_success_rate")) or 0.0 for k in cells]
        return (
            sum(r[k] for k in cells) / len(cells),
            sum(firsts) / len(firsts),
            int(r["version"].split()[0]),
        )

    crowned = [r for r in rows if r["version"].endswith("(champion)")]
    assert len(crowned) == 1 and crowned[0] == max(rows, key=score)
    text = run([str(BIN / "hil"), "compare"], tmp_path, env).stdout
    assert f"models:/hil-ceiling@champion = version {crowned[0]['version'].split()[0]} " in text
    # The registered policy loads through MLflow as a pyfunc model and rolls out a task table.
    probe = (
        "import mlflow, pandas as pd; mlflow.set_tracking_uri('sqlite:///mlflow.db');"
        "m = mlflow.pyfunc.load_model('models:/hil-ceiling@champion');"
        "print(m.predict(pd.DataFrame({'location_x': [2.95], 'location_y': [1.5],"
        " 'location_z': [2.0], 'tile': ['2x2']})).primitive.iloc[0])"
    )
    assert run([str(BIN / "python"), "-c", probe], tmp_path, env).stdout.split()[-1] == "approach"


@pytest.mark.slow
@pytest.mark.s3
def test_dvc_repro_then_nothing_to_do_then_an_experiment(
    tmp_path: Path, s3_endpoint: str, s3_bucket: str
) -> None:
    env = make_project(tmp_path)
    run(["git", "init", "-q"], tmp_path, env)
    run([str(BIN / "dvc"), "init", "-q"], tmp_path, env)
    run([str(BIN / "dvc"), "repro"], tmp_path, env)
    assert (tmp_path / "dvc.lock").is_file()
    assert (tmp_path / "reports" / "index.html").is_file()
    again = run([str(BIN / "dvc"), "repro"], tmp_path, env)
    assert "Running stage" not in again.stdout, again.stdout
    status = run([str(BIN / "dvc"), "status"], tmp_path, env)
    assert "up to date" in status.stdout.lower(), status.stdout
    # Every stage re-run with the same inputs writes the same bytes (timings live in the metrics
    # files and MLflow; the report shows them, so it differs).
    outs = _lock_outs(tmp_path)
    run([str(BIN / "dvc"), "repro", "--force"], tmp_path, env)
    assert _lock_outs(tmp_path) == outs
    # A change names exactly the stages that must re-run: the model code reruns train and execute,
    # a robot param execute alone (the project copy's code is ours to edit).
    for edit, expected in (
        (("hil/skills/strategies.py", "\n# a one-line change\n"), {"train", "execute"}),
        (("hil/skills/baselines.py", "\n# a one-line change\n"), {"train", "execute"}),
        (("params.yaml", None), {"execute"}),
    ):
        target = tmp_path / edit[0]
        before = target.read_text()
        if edit[1] is None:
            doc = yaml.safe_load(before)
            doc["execute"]["robot"]["max_jump_deg"] = 14.0
            target.write_text(yaml.safe_dump(doc, sort_keys=False))
        else:
            target.write_text(before + edit[1])
        assert _stale_stages(tmp_path, env) == expected, edit
        target.write_text(before)
    assert _stale_stages(tmp_path, env) == set()

    # The lake snapshot goes to an S3 remote and comes back, byte for byte.
    dvc = str(BIN / "dvc")
    run([dvc, "remote", "add", "-d", "lake", f"s3://{s3_bucket}/dvc"], tmp_path, env)
    run([dvc, "remote", "modify", "lake", "endpointurl", s3_endpoint], tmp_path, env)
    run([dvc, "push"], tmp_path, env)
    lake = tmp_path / "data" / "lake" / "demos"
    before = {p.relative_to(lake): p.read_bytes() for p in lake.rglob("*") if p.is_file()}
    assert len(before) >= 2 * 7
    shutil.rmtree(lake)
    shutil.rmtree(tmp_path / ".dvc" / "cache")
    run([dvc, "pull", "demos"], tmp_path, env)
    after = {p.relative_to(lake): p.read_bytes() for p in lake.rglob("*") if p.is_file()}
    assert after == before

    # An experiment changes one param, reruns what depends on it and lines up in `dvc exp show`.
    run(["git", "add", "-A"], tmp_path, env)
    run(
        ["git", "-c", "user.name=ci", "-c", "user.email=ci@localhost", "commit", "-qm", "baseline"],
        tmp_path,
        env,
    )
    exp = run([dvc, "exp", "run", "-S", "train.epochs=10"], tmp_path, env)
    assert "Running stage 'train'" in exp.stdout and "Running stage 'demos'" not in exp.stdout, exp.stdout
    show = run([dvc, "exp", "show", "--json"], tmp_path, env)
    assert '"epochs": 10' in show.stdout.replace(" ", "").replace('"epochs":10', '"epochs": 10')
    # Its MLflow runs carry the experiment's name, which `dvc exp show` lists too.
    from mlflow.tracking import MlflowClient

    client = MlflowClient(env["MLFLOW_TRACKING_URI"])
    trained = client.search_runs(
        [client.get_experiment_by_name("hil-train").experiment_id],
        filter_string="params.`train.epochs` = '10' and tags.stage = 'train'",
    )
    names = {r.data.tags.get("dvc.exp_name") for r in trained if "mlflow.parentRunId" not in r.data.tags}
    assert len(names) == 1 and None not in names, names
    assert f'"{names.pop()}"' in show.stdout
    # Every metric `dvc exp show` lists is a number: the headline figures, led by calibration.
    leaves = []
    for row in json.loads(show.stdout):
        for exp in [row, *[e for ex in (row.get("experiments") or []) for e in ex.get("revs", [])]]:
            for path, doc in ((exp.get("data") or {}).get("metrics") or {}).items():
                leaves += [(path, k, v) for k, v in _leaves(doc.get("data", {}))]
    assert leaves and all(isinstance(v, (int, float)) and not isinstance(v, bool) for _, _, v in leaves), [
        x for x in leaves if not isinstance(x[2], (int, float))
    ][:5]
    assert {p for p, _, _ in leaves} == {
        f"data/metrics/headline/{s}.json" for s in ("calibration", "train", "execution")
    }


def _leaves(d: object, prefix: str = "") -> list[tuple[str, object]]:
    if isinstance(d, dict):
        return [x for k, v in d.items() for x in _leaves(v, f"{prefix}.{k}" if prefix else str(k))]
    return [(prefix, d)]


@pytest.mark.slow
@pytest.mark.flow
def test_task_workflow_requests_demos_then_reuses_the_lake(tmp_path: Path) -> None:
    env = make_project(tmp_path)
    run([str(BIN / "hil"), "demos"], tmp_path, env)
    tiny = [
        "--trials",
        "1",
        "--set",
        "train.epochs=10",
        "--set",
        "train.folds=2",
        "--set",
        "train.gru_epochs=10",
        "--set",
        "task.min_success_probability=0",  # (what a 10-epoch model predicts is not what this checks)
    ]
    cmd = [
        str(BIN / "hil"),
        "task",
        "--location",
        "3.5",
        "1.5",
        "2.0",
        "--tile",
        "2x2",
        "--min-demos",
        "8",
        *tiny,
    ]
    first = _last_json(run(cmd, tmp_path, env).stdout)
    assert first["lookup"]["enough"] is False
    requests = list((tmp_path / "data" / "lake" / "requests").glob("*.json"))
    assert len(requests) == 1
    assert json.loads(requests[0].read_text())["answered_by"]["site"] == "dtec-sim"
    second = _last_json(run(cmd, tmp_path, env).stdout)
    assert second["lookup"]["enough"] is True and "request" not in second
    assert second["knowledge"]["reused"] is True
    # Other training params: the same dataset's knowledge is not what they would learn.
    third = _last_json(run([*cmd, "--set", "train.epochs=11"], tmp_path, env).stdout)
    assert third["knowledge"]["reused"] is False
    report = tmp_path / "data" / "tasks" / "task-2x2-3500-1500-2000" / "report" / "index.html"
    # The task's report and summary say how unsure the policy is at this task, per primitive.
    unc = third["uncertainty_m"]
    assert {"transport", "insert", "lower"} <= set(unc) and all(v >= 0 for v in unc.values())
    assert "Rollout of the task-2x2-3500-1500-2000 policy at task" in report.read_text()
    # A cell beyond the arm: the task is learned, then abstains before anything moves and says why
    # (no demonstration would help there, so none is requested).
    far = [*cmd[: cmd.index("--location") + 1], "5.0", "1.5", "2.0", *cmd[cmd.index("--tile") :]]
    n_requests = len(list((tmp_path / "data" / "lake" / "requests").glob("*.json")))
    fourth = _last_json(run(far, tmp_path, env).stdout)
    assert fourth["execute"]["trials"] == 0 and fourth["execute"]["forecast"]["reachable"] is False
    assert fourth["abstained"]["reason"].startswith("out of reach: no arm configuration puts the tile")
    assert "request" not in fourth["abstained"]
    after = len(list((tmp_path / "data" / "lake" / "requests").glob("*.json")))
    assert after - n_requests == (0 if fourth["lookup"]["enough"] else 1)  # the lookup's, none for abstaining


def _stale_stages(root: Path, env: dict[str, str]) -> set[str]:
    """The stages ``dvc status`` names (each listed as ``<stage>:`` at the start of a line)."""
    out = run([str(BIN / "dvc"), "status"], root, env).stdout
    return {ln[:-1] for ln in out.splitlines() if ln.endswith(":") and not ln.startswith((" ", "\t"))}


def _lock_outs(root: Path) -> dict[str, str]:
    """``{out path: md5}`` of every stage output in dvc.lock but the metrics files and the report."""
    lock = yaml.safe_load((root / "dvc.lock").read_text())["stages"]
    return {
        o["path"]: o["md5"]
        for stage in lock.values()
        for o in stage.get("outs", [])
        if not o["path"].startswith(("data/metrics/", "reports"))
    }


def _last_json(stdout: str) -> dict:
    """The JSON document a command printed last (Prefect logs may precede it)."""
    start = stdout.rindex("\n{\n") + 1 if "\n{\n" in stdout else stdout.index("{")
    return json.loads(stdout[start:])
