"""The registry serves policies: each trained policy is an MLflow pyfunc model from code (a Python
file plus the policy's safetensors + JSON, nothing pickled) that ``mlflow.pyfunc.load_model`` and
``mlflow models serve`` roll out on a task table; the ``champion`` alias follows Table 3."""

from __future__ import annotations

import json
import os
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.conftest import free_port
from tests.test_tracking_server import mlflow_exe, server_process
from tests.test_train import fast_params

TASKS = pd.DataFrame(
    {
        "location_x": [2.95, 3.1],
        "location_y": [1.5, 1.2],
        "location_z": [2.0, 2.2],
        "tile": ["2x2", "2x2"],
        "seed": [np.nan, 7.0],  # row 0: the mean rollout; row 1: one sample, seed 7
    }
)


@pytest.fixture(scope="module")
def registered(datasets_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[str, int, Path]:
    """``(tracking URI, version, policy dir)`` of a policy trained on the tiny D1 and registered."""
    from hil.config import flatten
    from hil.tracking import Tracker
    from hil.train import train_one

    tmp = tmp_path_factory.mktemp("pyfunc")
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    params = fast_params(epochs=10, folds=2, gru_epochs=10)
    result = train_one(params.train, "D1", datasets_dir, tmp / "models")
    version = Tracker(uri=uri).log_training(result, flatten(params))
    assert version is not None
    return uri, version, Path(result.policy_dir)


def _direct(policy_dir: Path) -> pd.DataFrame:
    """The rollout table of TASKS straight from :meth:`HILPolicy.rollout`."""
    from hil.skills.policy import HILPolicy
    from hil.task import Task
    from hil.tracking.pyfunc import POSE_COLUMNS, start_pose

    policy = HILPolicy.load(policy_dir)
    frames = []
    for i, row in TASKS.iterrows():
        seed = row["seed"]
        ro = policy.rollout(
            Task((row["location_x"], row["location_y"], row["location_z"]), row["tile"]),
            start_pose(),
            seed=0 if np.isnan(seed) else int(seed),
            sample=not np.isnan(seed),
        )
        f = pd.DataFrame(ro.pose_world, columns=list(POSE_COLUMNS))
        f["t"], f["primitive"], f["task"] = ro.t, ro.primitive, i
        frames.append(f)
    return pd.concat(frames, ignore_index=True)


def test_a_registered_version_loads_as_pyfunc_and_rolls_out_as_the_policy_does(
    registered: tuple[str, int, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    import mlflow
    from mlflow.tracking import MlflowClient

    from hil.tracking import REGISTERED_MODEL
    from hil.tracking.pyfunc import POSE_COLUMNS, ROLLOUT_COLUMNS

    uri, version, policy_dir = registered
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    mlflow.set_tracking_uri(uri)
    model = mlflow.pyfunc.load_model(f"models:/{REGISTERED_MODEL}/{version}")
    got = model.predict(TASKS)
    want = _direct(policy_dir)
    assert list(got.columns) == list(ROLLOUT_COLUMNS)
    assert len(got) == len(want) and (got["task"].to_numpy() == want["task"].to_numpy()).all()
    assert (got["primitive"].to_numpy() == want["primitive"].to_numpy()).all()
    np.testing.assert_array_equal(got[list(POSE_COLUMNS)].to_numpy(), want[list(POSE_COLUMNS)].to_numpy())
    np.testing.assert_array_equal(got["t"].to_numpy(), want["t"].to_numpy())
    # A seed draws a sample: the two tasks' rollouts are not the same path moved.
    assert not np.allclose(got[got.task == 1][["z"]].to_numpy()[:5], got[got.task == 0][["z"]].to_numpy()[:5])

    # Models from code: the version holds the model's Python file and the policy's own files, no pickle.
    client = MlflowClient(uri)
    mv = client.get_model_version(REGISTERED_MODEL, str(version))
    local = Path(mlflow.artifacts.download_artifacts(mv.source))
    files = {str(p.relative_to(local)) for p in local.rglob("*") if p.is_file()}
    assert {"MLmodel", "policy_model.py", "artifacts/policy/policy.safetensors"} <= files
    assert not any(f.endswith((".pkl", ".pickle", ".pt", ".cloudpickle")) for f in files)
    assert (local / "artifacts" / "policy" / "MANIFEST.sha256").read_bytes() == (
        policy_dir / "MANIFEST.sha256"
    ).read_bytes()
    assert "model_code_path" in (local / "MLmodel").read_text()


def test_a_bad_task_table_names_the_column_or_row(registered: tuple[str, int, Path]) -> None:
    from hil.skills.policy import HILPolicy
    from hil.tracking.pyfunc import TaskTableError, rollout_table

    policy = HILPolicy.load(registered[2])
    with pytest.raises(TaskTableError, match=r"no column \['tile'\]"):
        rollout_table(policy, TASKS.drop(columns=["tile"]))
    with pytest.raises(TaskTableError, match="task row 1: tile must be one of"):
        rollout_table(policy, TASKS.assign(tile=["2x2", "3x3"]))
    with pytest.raises(TaskTableError, match=r"seed must be a whole number, got 1\.5"):
        rollout_table(policy, TASKS.assign(seed=[1.5, 2.0]))
    with pytest.raises(TaskTableError, match="strategy 9 is not one of"):
        rollout_table(policy, TASKS.assign(strategy=[9.0, 0.0]))


def test_mlflow_models_serve_answers_a_rest_request(
    registered: tuple[str, int, Path], tmp_path: Path
) -> None:
    from hil.tracking import REGISTERED_MODEL

    uri, version, policy_dir = registered
    port = free_port()
    cmd = [mlflow_exe(), "models", "serve", "-m", f"models:/{REGISTERED_MODEL}/{version}"]
    cmd += ["--env-manager", "local", "--host", "127.0.0.1", "--port", str(port), "--workers", "1"]
    env = {
        "MLFLOW_TRACKING_URI": uri,
        # The scoring server is the environment's uvicorn (on PATH in an activated venv).
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
    }
    with server_process(cmd, f"http://127.0.0.1:{port}", "/ping", tmp_path / "serve.log", env=env) as url:
        body = {"dataframe_split": json.loads(TASKS.to_json(orient="split", index=False))}
        req = urllib.request.Request(
            f"{url}/invocations", data=json.dumps(body).encode(), headers={"Content-Type": "application/json"}
        )
        with urllib.request.urlopen(req, timeout=60) as resp:
            got = pd.DataFrame(json.loads(resp.read())["predictions"])
    want = _direct(policy_dir)
    assert len(got) == len(want)
    assert (got["primitive"].to_numpy() == want["primitive"].to_numpy()).all()
    np.testing.assert_allclose(got[["x", "y", "z"]].to_numpy(), want[["x", "y", "z"]].to_numpy(), atol=1e-12)


def test_the_champion_alias_follows_the_best_table3_policy(tmp_path: Path) -> None:
    from mlflow.tracking import MlflowClient

    from hil.tracking import REGISTERED_MODEL, Tracker, champion
    from hil.tracking.runs import CHAMPION, crown_champion

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    (tmp_path / "p").mkdir()
    (tmp_path / "p" / "policy.json").write_text("{}")
    tracker = Tracker(uri=uri)
    versions = []
    for _ in range(4):
        run_id = tracker.start("train-D1", {"dataset": "D1"})
        tracker.log_artifacts(run_id, tmp_path / "p", "policy")
        versions.append(tracker.register(run_id, "policy"))
        tracker.end(run_id)
    client = MlflowClient(uri)

    def cells(success: float, first: float) -> dict[str, dict[str, float]]:
        return {
            "original": {"success_rate": success, "first_sample_success_rate": first},
            "new": {"success_rate": 1.0, "first_sample_success_rate": 1.0},
        }

    assert crown_champion(client, versions[0], cells(0.9, 0.8)) == versions[0]
    assert crown_champion(client, versions[1], cells(0.8, 0.8)) == versions[0]  # worse: not crowned
    assert crown_champion(client, versions[2], cells(1.0, 0.5)) == versions[2]  # more successes win
    assert crown_champion(client, versions[3], cells(1.0, 0.7)) == versions[3]  # ... then fewer redraws
    assert int(client.get_model_version_by_alias(REGISTERED_MODEL, CHAMPION).version) == versions[3]
    best = champion(uri)
    assert best is not None and best["version"] == versions[3] and best["dataset"] == "D1"
    assert best["table3"]["success_rate"] == "1" and best["table3"]["first_sample_success_rate"] == "0.85"
    # Re-executed and found worse, the champion gives the alias back to the best other version.
    assert crown_champion(client, versions[3], cells(0.5, 0.5)) == versions[2]
