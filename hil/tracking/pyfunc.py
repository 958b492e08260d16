"""A saved policy as an MLflow pyfunc model, from code: ``mlflow.pyfunc.load_model("models:/hil-ceiling/N")``.

The model is the Python file :mod:`hil.tracking.policy_model` (MLflow's "models from code": the file
is stored with the model and run at load time; nothing is pickled) plus the policy's own files
(safetensors + JSON) as the artifact ``policy``. It needs the ``hil`` package where it is loaded
(``mlflow models serve --env-manager local`` from this project's environment).

Input: a task table, one row per task (:data:`TASK_COLUMNS`; ``strategy`` and ``seed`` optional).
Output: the rollout table, one row per waypoint (:data:`ROLLOUT_COLUMNS`): the task row's index,
the step, ``t`` (s), the tile's world pose (scalar-last quaternion), the primitive and the cell.
A row without a seed is the policy's mean rollout (seed 0, no sampling), as the report draws it; a
row with one is one sample drawn with that seed. Every rollout starts from the pick-up stand the
skills were demonstrated at, level (:func:`start_pose`), which is what
:meth:`hil.skills.policy.HILPolicy.rollout` is given for the same result.
"""

from __future__ import annotations

import importlib.metadata
import math
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hil.geometry import Array
from hil.task import Task

if TYPE_CHECKING:
    import pandas as pd

    from hil.skills.policy import HILPolicy

MODEL_CODE = Path(__file__).with_name("policy_model.py")
ARTIFACT = "policy"  # the policy's files, as the model's artifact of that name
MODEL_PATH = "model"  # where the pyfunc model sits among a training run's artifacts
TASK_COLUMNS = ("location_x", "location_y", "location_z", "tile")
OPTIONAL_COLUMNS = ("strategy", "seed")
POSE_COLUMNS = ("x", "y", "z", "qx", "qy", "qz", "qw")
ROLLOUT_COLUMNS = ("task", "step", "t", *POSE_COLUMNS, "primitive", "cell")
# What loading the model needs, besides the hil package itself (the model's code imports it).
REQUIREMENTS = ("mlflow", "torch", "numpy", "pandas", "safetensors", "scipy", "hmmlearn", "pydantic")


class TaskTableError(ValueError):
    """A task table the model cannot roll out: names the column or row and the reason."""


def start_pose() -> Array:
    """The pick-up pose every pyfunc rollout starts from: the demonstration stand, level ``(7,)``."""
    from hil.capture.demonstrator import STAND_POSITION

    return np.array([*STAND_POSITION, 0.0, 0.0, 0.0, 1.0])


def signature() -> Any:
    """The model's :class:`mlflow.models.ModelSignature` (task table in, rollout table out)."""
    from mlflow.models import ModelSignature
    from mlflow.types import ColSpec, Schema

    inputs = Schema(
        [
            *(ColSpec("double", c) for c in TASK_COLUMNS[:3]),
            ColSpec("string", "tile"),
            # Integers per row, declared double so that a row may leave them out (NaN), as MLflow
            # advises for integer columns with missing values.
            *(ColSpec("double", c, required=False) for c in OPTIONAL_COLUMNS),
        ]
    )
    kinds = {"task": "long", "step": "long", "primitive": "string", "cell": "long"}
    outputs = Schema([ColSpec(kinds.get(c, "double"), c) for c in ROLLOUT_COLUMNS])
    return ModelSignature(inputs=inputs, outputs=outputs)


def _optional_int(row: Any, column: str) -> int | None:
    v = row.get(column)
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        f = math.nan
    if not math.isfinite(f) or f != int(f):
        raise TaskTableError(f"{column} must be a whole number, got {v!r}")
    return int(f)


def rollout_table(policy: HILPolicy, tasks: pd.DataFrame) -> pd.DataFrame:
    """Roll ``policy`` out on every row of ``tasks``; the rows of all rollouts, in task order."""
    import pandas as pd

    missing = [c for c in TASK_COLUMNS if c not in tasks.columns]
    if missing:
        raise TaskTableError(f"the task table has no column {missing}; it needs {list(TASK_COLUMNS)}")
    frames = []
    for index, row in tasks.reset_index(drop=True).iterrows():
        try:
            task = Task(
                location=(float(row["location_x"]), float(row["location_y"]), float(row["location_z"])),
                tile=str(row["tile"]),
            )
        except (TypeError, ValueError) as e:
            raise TaskTableError(f"task row {index}: {e}") from None
        seed = _optional_int(row, "seed")
        strategy = _optional_int(row, "strategy") or 0
        if not 0 <= strategy < len(policy.strategies):
            raise TaskTableError(
                f"task row {index}: strategy {strategy} is not one of the policy's "
                f"{len(policy.strategies)} demonstrated strategies"
            )
        ro = policy.rollout(
            task, start_pose(), seed=0 if seed is None else seed, sample=seed is not None, strategy=strategy
        )
        frame = pd.DataFrame(ro.pose_world, columns=list(POSE_COLUMNS))
        frame.insert(0, "t", ro.t.astype(float))
        frame.insert(0, "step", np.arange(len(ro.t), dtype=np.int64))
        frame.insert(0, "task", np.full(len(ro.t), int(str(index)), dtype=np.int64))
        frame["primitive"] = [str(p) for p in ro.primitive]
        frame["cell"] = ro.cell.astype(np.int64)
        frames.append(frame)
    if not frames:
        return pd.DataFrame({c: [] for c in ROLLOUT_COLUMNS})
    return pd.concat(frames, ignore_index=True)[list(ROLLOUT_COLUMNS)]


def requirements() -> list[str]:
    """The pinned distributions loading the model needs (as installed here), and this project."""
    pins = []
    for dist in (*REQUIREMENTS, "hil-cloud"):
        try:
            pins.append(f"{dist}=={importlib.metadata.version(dist)}")
        except importlib.metadata.PackageNotFoundError:  # e.g. the project run from a checkout
            pins.append(dist)
    return pins


def prepare_model_logging() -> None:
    """Pay, while a training run opens (:meth:`hil.tracking.Tracker.training`), the one-time costs
    of logging its policy as a pyfunc model at its end (:func:`save_policy_model`): MLflow's model
    code takes 1-2 s to import, and checking the model's requirements against this environment
    first maps every installed file to its distribution (about 2 s on a full environment, cached
    for the process). Left to the record, both made the run outlast the training it holds by
    seconds. The map is MLflow's own cache; an MLflow without it is skipped."""
    import mlflow.pyfunc  # noqa: F401

    try:
        from mlflow.utils.requirements_utils import _init_modules_to_packages_map
    except ImportError:  # another MLflow: its save_model pays the cost, nothing breaks
        return
    _init_modules_to_packages_map()  # type: ignore[no-untyped-call]


def save_policy_model(policy_dir: Path, out: Path) -> Path:
    """Write the pyfunc model of the policy saved at ``policy_dir`` to the new directory ``out``."""
    import mlflow

    with tempfile.TemporaryDirectory(prefix="hil-policy-") as tmp:
        staged = Path(tmp) / ARTIFACT  # named as the model holds it
        shutil.copytree(policy_dir, staged)
        mlflow.pyfunc.save_model(
            str(out),
            python_model=str(MODEL_CODE),
            artifacts={ARTIFACT: str(staged)},
            signature=signature(),
            pip_requirements=requirements(),
        )
    return out


def log_policy_model(client: Any, run_id: str, policy_dir: Path) -> None:
    """Log the pyfunc model of ``policy_dir`` among ``run_id``'s artifacts, at :data:`MODEL_PATH`."""
    with tempfile.TemporaryDirectory(prefix="hil-pyfunc-") as tmp:
        save_policy_model(Path(policy_dir), Path(tmp) / MODEL_PATH)
        client.log_artifacts(run_id, str(Path(tmp) / MODEL_PATH), MODEL_PATH)
