"""MLflow, and only here: runs, params, per-epoch metrics, tags, plain-file artifacts, the registry.

MLflow is imported lazily (never at ``hil`` import time). Tracking URI: ``$MLFLOW_TRACKING_URI`` or
``sqlite:///<project root>/mlflow.db`` (:func:`hil.paths.mlflow_uri`; MLflow 3.18 refuses a plain file
store). With a sqlite store, artifacts go to ``mlartifacts/`` beside the database. Models are logged
as plain files (safetensors + JSON), never through ``mlflow.pytorch`` (which pickles).
"""

from __future__ import annotations

import subprocess
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil import paths
from hil.config import ExecuteParams, flatten

if TYPE_CHECKING:
    from hil.train.results import TrainResult

REGISTERED_MODEL = "hil-ceiling"
EXPERIMENT = "hil-train"
MAX_PARAM_CHARS = 500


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


def _artifact_root(uri: str) -> str | None:
    if uri.startswith("sqlite:///"):
        db = Path(uri[len("sqlite:///") :])
        return (db.parent / "mlartifacts").resolve().as_uri()
    return None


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

            mlflow.set_tracking_uri(self.uri)
            client = MlflowClient(self.uri)
            exp = client.get_experiment_by_name(self.experiment)
            if exp is None:
                self._exp_id = client.create_experiment(
                    self.experiment, artifact_location=_artifact_root(self.uri)
                )
            else:
                self._exp_id = exp.experiment_id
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

    def end(self, run_id: str | None, failed: bool = False) -> None:
        """Close a run (FINISHED, or FAILED)."""
        if run_id is not None:
            self._setup().set_terminated(run_id, status="FAILED" if failed else "FINISHED")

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

    def log_series(self, run_id: str | None, series: dict[str, list[float]], first_step: int = 1) -> None:
        """Log per-step values (e.g. per-epoch losses) in batches: ``{key: [v_step1, v_step2, ...]}``."""
        if run_id is None:
            return
        import time

        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        items = [
            Metric(k, float(v), now, first_step + i) for k, vs in series.items() for i, v in enumerate(vs)
        ]
        for i in range(0, len(items), 1000):
            self._setup().log_batch(run_id, metrics=items[i : i + 1000])

    def log_artifacts(self, run_id: str | None, local_dir: Path, artifact_path: str | None = None) -> None:
        """Copy a directory's files into the run's artifacts (plain files)."""
        if run_id is not None:
            self._setup().log_artifacts(run_id, str(local_dir), artifact_path)

    def log_artifact(self, run_id: str | None, local_file: Path, artifact_path: str | None = None) -> None:
        """Copy one file into the run's artifacts."""
        if run_id is not None:
            self._setup().log_artifact(run_id, str(local_file), artifact_path)

    def register(self, run_id: str | None, artifact_path: str, name: str = REGISTERED_MODEL) -> int | None:
        """Register the run's ``artifact_path`` (plain files) as a new version of ``name``; returns it.

        Through the client API (``create_model_version`` with the artifact URI as source): MLflow 3's
        ``register_model("runs:/...")`` wants a logged-model flavour, which would pickle.
        """
        if run_id is None:
            return None
        from mlflow.exceptions import MlflowException

        client = self._setup()
        try:
            client.get_registered_model(name)
        except MlflowException:
            client.create_registered_model(name, description="HIL ceiling-tile policies (safetensors + JSON)")
        source = f"{client.get_run(run_id).info.artifact_uri.rstrip('/')}/{artifact_path}"
        mv = client.create_model_version(name, source, run_id=run_id)
        return int(mv.version)

    def log_training(self, result: TrainResult, run_params: dict[str, Any]) -> int | None:
        """The ``train`` stage's MLflow record for one dataset; returns the registry version.

        One run per dataset (``run_params``: the flattened config; tags incl. git commit; overall
        metrics; the policy directory and params.yaml as artifacts; the registry version) with a
        nested run per primitive (per-epoch train loss, the first fold's per-epoch validation loss,
        train/held-out RMSE, train time).
        """
        if not self.enabled:
            return None
        m = result.metrics
        tags = result.tags
        run = self.start(f"train-{result.dataset}", {**tags, "git_commit": git_commit(), "stage": "train"})
        try:
            self.log_params(run, run_params)
            doc = m.to_json()
            flat = {
                k: v
                for k, v in flatten({k: doc[k] for k in ("reactive", "sequential", "baselines")}).items()
                if isinstance(v, (int, float))
            }
            self.log_metrics(run, flat)
            self.log_series(run, {"train_rmse_m_vs_epoch": result.train_rmse_vs_epoch_m})
            for name, curves in result.primitives.items():
                child = self.start(f"{result.dataset}-{name}", {**tags, "primitive": name}, parent=run)
                self.log_series(child, {"train_loss": curves.loss, "val_loss": curves.val_loss})
                per = m.reactive.per_primitive[name]
                self.log_metrics(
                    child,
                    {
                        "train_rmse_m": per.train_rmse_m,
                        "heldout_rmse_m": per.heldout_rmse_m,
                        "nearest_demo_rmse_m": per.nearest_demo_rmse_m,
                        "sample_spread_m": per.sample_spread_m,
                        "demo_spread_m": per.demo_spread_m,
                        "train_time_s": curves.train_time_s,
                    },
                )
                self.end(child)
            self.log_artifacts(run, Path(result.policy_dir), "policy")
            for pfile in (paths.params_file(), paths.root() / "dvc.lock"):
                if pfile.is_file():
                    self.log_artifact(run, pfile)
            version = self.register(run, "policy")
            self._setup().set_tag(run, "registry_version", str(version))
        except Exception:
            self.end(run, failed=True)
            raise
        self.end(run)
        return version


EXECUTE_EXPERIMENT = "hil-execute"


def model_id_of(dataset: str, model_dir: Path) -> str | None:
    """The lake/registry id of a saved policy (as ``hil train`` names it), or None if absent."""
    from hil.skills.policy import model_id

    return model_id(dataset, model_dir) if (Path(model_dir) / "policy.safetensors").is_file() else None


def log_execution(
    table3: dict[str, Any], ep: ExecuteParams, models: Path, uri: str | None = None
) -> list[str]:
    """The ``execute`` stage's MLflow record: one run per dataset (experiment ``hil-execute``) with
    ``execute.<location>.success_rate`` etc.; the same metrics are added to the training run of the
    executed policy (tag ``model_id``), so one row of the UI / ``hil compare`` holds both."""
    tracker = Tracker(uri=uri, experiment=EXECUTE_EXPERIMENT)
    client = tracker._setup()
    runs = []
    for dataset, by_loc in table3.items():
        mid = model_id_of(dataset, Path(models) / dataset) or "none"
        metrics: dict[str, float] = {}
        for loc, r in by_loc.items():
            metrics[f"execute.{loc}.success_rate"] = float(r["success_rate"])
            metrics[f"execute.{loc}.trials"] = float(r["trials"])
            pe = r.get("placement_error_m") or {}
            if pe.get("median") is not None:
                metrics[f"execute.{loc}.placement_median_m"] = float(pe["median"])
        run = tracker.start(
            f"execute-{dataset}",
            {"dataset": dataset, "model_id": mid, "stage": "execute", "git_commit": git_commit()},
        )
        tracker.log_params(run, flatten(ep, "execute."))
        tracker.log_metrics(run, metrics)
        tracker.end(run)
        runs.append(str(run))
        train_exp = client.get_experiment_by_name(EXPERIMENT)
        if train_exp is not None and mid != "none":
            found = client.search_runs(
                [train_exp.experiment_id],
                filter_string=f"tags.model_id = '{mid}' and tags.stage = 'train'",
                max_results=1,
            )
            for tr in found:
                for k, v in metrics.items():
                    client.log_metric(tr.info.run_id, k, v)
    return runs


def compare_runs(
    experiment: str | None = None, uri: str | None = None, max_runs: int = 50
) -> tuple[list[str], list[dict[str, Any]]]:
    """Top-level runs of ``experiment`` (default the training experiment) via MLflow's search API.

    Returns ``(columns, rows)``: run, dataset, the params that differ between the runs, the held-out
    and training errors and the execution success rates.
    """
    import mlflow

    mlflow.set_tracking_uri(uri or paths.mlflow_uri())
    df = mlflow.search_runs(
        experiment_names=[experiment or EXPERIMENT],
        filter_string="attributes.status = 'FINISHED'",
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
    columns = [
        "run",
        "started",
        "dataset",
        *[c[len("params.") :] for c in differing],
        *[c[len("metrics.") :] for c in mcols],
    ]
    rows = []
    for _, r in df.iterrows():
        row: dict[str, Any] = {
            "run": r.get("tags.mlflow.runName", r["run_id"][:8]),
            "started": str(r["start_time"])[:19],
            "dataset": r.get("tags.dataset", ""),
        }
        for c in differing:
            row[c[len("params.") :]] = r[c]
        for c in mcols:
            row[c[len("metrics.") :]] = r[c]
        rows.append(row)
    return columns, rows
