"""The :class:`Tracker`: MLflow's client for the project's experiments, and the run table of
``hil compare`` (:func:`compare_runs`)."""

from __future__ import annotations

import logging
import subprocess
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil import paths
from hil.config import ExecuteParams, flatten

if TYPE_CHECKING:
    from hil.tracking.runs import ExecutionRun, TrainingRun
    from hil.train.results import TrainResult

log = logging.getLogger(__name__)

REGISTERED_MODEL = "hil-ceiling"
EXPERIMENT = "hil-train"
EXECUTE_EXPERIMENT = "hil-execute"
MAX_PARAM_CHARS = 500
# MLflow 3 opens an experiment on the view its kind names: runs and charts, not GenAI traces.
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_KIND = "custom_model_development"


def git_commit(cwd: Path | None = None) -> str:
    """``git rev-parse HEAD`` of the project, or ``"unknown"`` (no git, not a repository)."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=cwd or paths.root(),
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


def log_metric_batches(client: Any, run_id: str, metrics: list[Any]) -> None:
    """Log MLflow ``Metric`` entities through ``client``, 1000 a request (MLflow's batch limit)."""
    for i in range(0, len(metrics), 1000):
        client.log_batch(run_id, metrics=metrics[i : i + 1000])


class Tracker:
    """A thin MLflow wrapper; with ``enabled=False`` every call is a no-op (returns ``None``)."""

    def __init__(self, enabled: bool = True, uri: str | None = None, experiment: str = EXPERIMENT) -> None:
        self.enabled = enabled
        self.uri = uri or paths.mlflow_uri()
        self.experiment = experiment
        self._client: Any = None
        self._exp_id: str | None = None

    def _setup(self) -> Any:
        if self._client is None:
            import mlflow
            from mlflow.tracking import MlflowClient

            from hil.tracking.artifacts import artifact_location

            mlflow.set_tracking_uri(self.uri)
            client = MlflowClient(self.uri)
            exp = client.get_experiment_by_name(self.experiment)
            if exp is None:
                self._exp_id = client.create_experiment(
                    self.experiment,
                    artifact_location=artifact_location(self.uri),
                    tags={EXPERIMENT_KIND_TAG: EXPERIMENT_KIND},
                )
            else:
                self._exp_id = exp.experiment_id
                if exp.tags.get(EXPERIMENT_KIND_TAG) != EXPERIMENT_KIND:  # made before the tag was set
                    client.set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND)
            self._client = client
        return self._client

    def start(self, name: str, tags: dict[str, str] | None = None, parent: str | None = None) -> str | None:
        """Open a run (nested under ``parent`` run id if given); returns its id."""
        if not self.enabled:
            return None
        client = self._setup()
        t = {k: str(v) for k, v in (tags or {}).items()}
        if parent is not None:
            t["mlflow.parentRunId"] = parent
        t["mlflow.runName"] = name
        return str(client.create_run(self._exp_id, tags=t, run_name=name).info.run_id)

    def end(self, run_id: str | None, failed: bool = False, status: str | None = None) -> None:
        """Close a run: FINISHED, FAILED (``failed``), or the ``status`` given (e.g. KILLED)."""
        if run_id is not None:
            self._setup().set_terminated(run_id, status=status or ("FAILED" if failed else "FINISHED"))

    def log_params(self, run_id: str | None, params: dict[str, Any]) -> None:
        """Log flat params; long values are cut (MLflow rejects long param strings)."""
        if run_id is None:
            return
        from mlflow.entities import Param

        items = [Param(k, str(v)[:MAX_PARAM_CHARS]) for k, v in params.items()]
        for i in range(0, len(items), 100):
            self._setup().log_batch(run_id, params=items[i : i + 100])

    def log_metrics(self, run_id: str | None, metrics: Mapping[str, float | None], step: int = 0) -> None:
        """Log scalar metrics at ``step`` (``None`` values skipped)."""
        if run_id is None:
            return
        self.log_series(run_id, {k: [float(v)] for k, v in metrics.items() if v is not None}, first_step=step)

    def log_series(
        self,
        run_id: str | None,
        series: dict[str, list[float]],
        first_step: int = 1,
        steps: list[int] | None = None,
    ) -> None:
        """Log per-step values (e.g. per-epoch losses) in batches: ``{key: [v_step1, v_step2, ...]}``
        at steps ``first_step, first_step + 1, ...`` or at ``steps``."""
        if run_id is None:
            return
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        items = [
            Metric(k, float(v), now, steps[i] if steps is not None else first_step + i)
            for k, vs in series.items()
            for i, v in enumerate(vs)
        ]
        log_metric_batches(self._setup(), run_id, items)

    def log_artifacts(self, run_id: str | None, local_dir: Path, artifact_path: str | None = None) -> None:
        """Copy a directory's files into the run's artifacts (plain files)."""
        if run_id is not None:
            self._setup().log_artifacts(run_id, str(local_dir), artifact_path)

    def log_artifact(self, run_id: str | None, local_file: Path, artifact_path: str | None = None) -> None:
        """Copy one file into the run's artifacts."""
        if run_id is not None:
            self._setup().log_artifact(run_id, str(local_file), artifact_path)

    def register(self, run_id: str | None, artifact_path: str, name: str = REGISTERED_MODEL) -> int | None:
        """Register the run's ``artifact_path`` as a new version of ``name``; returns it.

        Through the client API (``create_model_version`` with the artifact URI as source), so it
        needs no active run: the version's source is the directory, and an MLflow model there (an
        ``MLmodel`` file, as :meth:`register_policy` logs) is what ``models:/`` URIs load.
        """
        if run_id is None:
            return None
        from mlflow.exceptions import MlflowException

        client = self._setup()
        try:
            client.get_registered_model(name)
        except MlflowException:
            client.create_registered_model(
                name, description="HIL ceiling-tile policies: pyfunc models from code over safetensors + JSON"
            )
        source = f"{client.get_run(run_id).info.artifact_uri.rstrip('/')}/{artifact_path}"
        mv = client.create_model_version(name, source, run_id=run_id)
        return int(mv.version)

    def register_policy(
        self, run_id: str | None, policy_dir: Path, name: str = REGISTERED_MODEL
    ) -> int | None:
        """Log the policy saved at ``policy_dir`` as the run's pyfunc model (artifact ``model``,
        :mod:`hil.tracking.pyfunc`) and register it as a new version of ``name``; returns it.
        ``mlflow.pyfunc.load_model("models:/<name>/<version>")`` then loads the policy."""
        if run_id is None:
            return None
        from hil.tracking.pyfunc import MODEL_PATH, log_policy_model

        log_policy_model(self._setup(), run_id, policy_dir)
        return self.register(run_id, MODEL_PATH, name)

    def log_training(self, result: TrainResult, run_params: dict[str, Any]) -> int | None:
        """The ``train`` stage's MLflow record for one dataset trained without a live run (the
        per-epoch curves are logged from the result); returns the registry version. See
        :meth:`training` for the live record ``hil train`` writes."""
        if not self.enabled:
            return None
        with self.training(result.dataset, run_params, result.tags) as run:
            return run.finish(result)

    def training(
        self,
        dataset: str,
        run_params: dict[str, Any],
        tags: Mapping[str, str] | None = None,
        dataset_dir: Path | None = None,
        source: str | None = None,
    ) -> TrainingRun:
        """A dataset's training run, opened now (RUNNING) and closed when the ``with`` block ends:
        FINISHED after :meth:`TrainingRun.finish`, KILLED on Ctrl-C / SIGTERM, FAILED on an error.

        Tags: ``tags``, ``stage=train``, the git commit, dvc.lock's sha256 and, under ``dvc exp
        run``, the DVC experiment (:func:`dvc_tags`). ``dataset_dir``: the dataset is logged as the
        run's input (name, content hash as digest, ``source``: where it came from). Nested runs per
        primitive are opened on demand (:meth:`TrainingRun.live`) and log while their fits train.
        """
        from hil.tracking.live import log_dataset_input, run_facts
        from hil.tracking.runs import TrainingRun

        base = {**(tags or {}), "dataset": dataset, "stage": "train", **run_facts()}
        run = TrainingRun(self, dataset, self.start(f"train-{dataset}", base), dict(base))
        if run.run_id is not None:
            from hil.tracking.pyfunc import prepare_model_logging

            prepare_model_logging()
        self.log_params(run.run_id, run_params)
        if dataset_dir is not None and run.run_id is not None:
            log_dataset_input(self._setup(), run.run_id, dataset, Path(dataset_dir), source, "training")
        return run

    def execution(
        self, dataset: str, ep: ExecuteParams, model_dir: Path, dataset_dir: Path | None = None
    ) -> ExecutionRun:
        """A dataset's execution run (experiment ``hil-execute`` for a :class:`Tracker` made with
        it), opened now: trials are logged as they finish (:meth:`ExecutionRun.live`), the cells
        at the end (:meth:`ExecutionRun.finish`); closed as :class:`OpenRun` says."""
        from hil.tracking.live import log_dataset_input, run_facts
        from hil.tracking.runs import ExecutionRun, model_id_of

        mid = model_id_of(dataset, Path(model_dir)) or "none"
        tags = {"dataset": dataset, "model_id": mid, "stage": "execute", **run_facts()}
        run = ExecutionRun(self, dataset, self.start(f"execute-{dataset}", tags), tags)
        self.log_params(run.run_id, flatten(ep, "execute."))
        if dataset_dir is not None and run.run_id is not None:
            log_dataset_input(self._setup(), run.run_id, dataset, Path(dataset_dir), None, "evaluation")
        return run


def compare_runs(
    experiment: str | None = None, uri: str | None = None, max_runs: int = 50, dataset: str | None = None
) -> tuple[list[str], list[dict[str, Any]]]:
    """Top-level runs of ``experiment`` (default the training experiment) via MLflow's search API;
    ``dataset``: only those with that dataset as an input.

    Returns ``(columns, rows)``: run, dataset, DVC experiment, the registered version of the run's
    policy (``3 (champion)`` for the registry's champion, see :func:`champion`), the params that
    differ between the runs, the held-out and training errors and the execution success rates.
    """
    import mlflow

    mlflow.set_tracking_uri(uri or paths.mlflow_uri())
    where = "attributes.status = 'FINISHED'"
    if dataset is not None:
        where += " and datasets.name = '" + dataset.replace("'", "") + "'"
    df = mlflow.search_runs(
        experiment_names=[experiment or EXPERIMENT],
        filter_string=where,
        max_results=max_runs,
        order_by=["attributes.start_time DESC"],
        search_all_experiments=False,
    )
    if df.empty:
        return [], []
    if "tags.mlflow.parentRunId" in df.columns:
        df = df[df["tags.mlflow.parentRunId"].isna()]
    pcols = [c for c in df.columns if c.startswith("params.")]
    differing = [c for c in pcols if df[c].astype(str).nunique(dropna=False) > 1]
    wanted = [
        "metrics.reactive.heldout_rmse_m",
        "metrics.reactive.train_rmse_m",
        "metrics.reactive.nearest_demo_rmse_m",
        "metrics.sequential.accuracy",
        *sorted(c for c in df.columns if c.startswith("metrics.execute.") and c.endswith("success_rate")),
    ]
    mcols = [c for c in wanted if c in df.columns]
    crowned = champion(uri)
    columns = [
        "run",
        "started",
        "dataset",
        "dvc_exp",
        "version",
        *[c[len("params.") :] for c in differing],
        *[c[len("metrics.") :] for c in mcols],
    ]
    rows = []
    for _, r in df.iterrows():
        row: dict[str, Any] = {
            "run": r.get("tags.mlflow.runName", r["run_id"][:8]),
            "started": str(r["start_time"])[:19],
            "dataset": r.get("tags.dataset", ""),
            "dvc_exp": r.get("tags.dvc.exp_name") or "",
            "version": _registry_version(r, crowned),
        }
        for c in differing:
            row[c[len("params.") :]] = r[c]
        for c in mcols:
            row[c[len("metrics.") :]] = r[c]
        rows.append(row)
    return columns, rows


def _registry_version(r: Any, crowned: dict[str, Any] | None) -> str:
    version = r.get("tags.registry_version")
    if not isinstance(version, str) or not version.isdigit():
        return ""
    return f"{version} (champion)" if crowned and crowned["version"] == int(version) else version


def champion(uri: str | None = None, name: str = REGISTERED_MODEL) -> dict[str, Any] | None:
    """The registry's ``champion`` (the best Table-3 policy, :func:`hil.tracking.runs.crown_champion`):
    ``{"name", "version", "run_id", "dataset", "table3"}``, or None while no policy was executed."""
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri or paths.mlflow_uri())
    try:
        mv = client.get_model_version_by_alias(name, "champion")
    except MlflowException:
        return None
    table3 = {k[len("table3.") :]: v for k, v in mv.tags.items() if k.startswith("table3.")}
    dataset = ""
    if mv.run_id:
        try:
            dataset = client.get_run(mv.run_id).data.tags.get("dataset", "")
        except MlflowException:
            dataset = ""
    return {
        "name": name,
        "version": int(mv.version),
        "run_id": mv.run_id,
        "dataset": dataset,
        "table3": table3,
    }
