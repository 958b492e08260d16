"""Runs open for the length of the work they record: a dataset's training run (with a nested run
per primitive) and its execution run, closed FINISHED, KILLED or FAILED as the work ended."""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil import paths
from hil.config import ExecuteParams, flatten
from hil.tracking.client import EXECUTE_EXPERIMENT, EXPERIMENT, Tracker

if TYPE_CHECKING:
    from hil.tracking.live import LiveRun
    from hil.train.results import TrainResult

log = logging.getLogger(__name__)


class OpenRun:
    """A run opened for the length of some work, with its nested runs; as a context manager it
    closes them all: FINISHED once :attr:`finished`, KILLED on Ctrl-C / SIGTERM, FAILED otherwise."""

    def __init__(self, tracker: Tracker, dataset: str, run_id: str | None, tags: dict[str, str]) -> None:
        self.tracker, self.dataset, self.run_id, self.tags = tracker, dataset, run_id, tags
        self.children: dict[str, str | None] = {}
        self.finished = False
        self.opened = time.monotonic()

    def __enter__(self) -> OpenRun:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: Any) -> None:
        from hil.interrupt import Interrupted

        if kind is None:
            status = "FINISHED" if self.finished else "FAILED"  # left without a result: a failure
        elif issubclass(kind, (KeyboardInterrupt, Interrupted)):
            status = "KILLED"
        else:
            status = "FAILED"
        for child in self.children.values():
            _quietly(lambda c=child: self.tracker.end(c, status=status))
        _quietly(lambda: self.tracker.end(self.run_id, status=status))


class TrainingRun(OpenRun):
    """An open training run (see :meth:`Tracker.training`): the parent run and its nested runs."""

    def __enter__(self) -> TrainingRun:
        return self

    def _fill(self, run_id: str | None, key: str, values: list[float]) -> None:
        """Log the per-epoch ``values`` of ``key`` (steps 1, 2, ...) that the run lacks."""
        if run_id is None or not values:
            return
        have = {m.step for m in self.tracker._setup().get_metric_history(run_id, key)}
        missing = [(i + 1, v) for i, v in enumerate(values) if i + 1 not in have]
        if missing:
            self.tracker.log_series(run_id, {key: [v for _, v in missing]}, steps=[i for i, _ in missing])

    def child(self, primitive: str) -> str | None:
        """The nested run of ``primitive`` (opened on first use)."""
        if primitive not in self.children:
            self.children[primitive] = self.tracker.start(
                f"{self.dataset}-{primitive}", {**self.tags, "primitive": primitive}, parent=self.run_id
            )
        return self.children[primitive]

    def live(self, primitive: str) -> LiveRun | None:
        """Where a fit of ``primitive`` logs while it trains (handed to the worker that runs it)."""
        from hil.tracking.live import LiveRun

        run_id = self.child(primitive)
        return None if run_id is None else LiveRun(self.tracker.uri, run_id)

    def finish(self, result: TrainResult) -> int | None:
        """Log what training measured (per-epoch curves the fits did not log live included), the
        params as artifacts and the policy as an MLflow model, registered; returns its version."""
        t = self.tracker
        if self.run_id is None:
            return None
        m = result.metrics
        # How long the run trained (from its opening to now): the run's duration adds the record.
        t.log_metrics(self.run_id, {"train_wall_s": time.monotonic() - self.opened})
        t._setup().log_batch(self.run_id, tags=_tag_list(result.tags))
        doc = m.to_json()
        flat = {
            k: v
            for k, v in flatten({k: doc[k] for k in ("reactive", "sequential", "baselines")}).items()
            if isinstance(v, (int, float))
        }
        t.log_metrics(self.run_id, flat)
        t.log_series(
            self.run_id,
            {"train_rmse_m_vs_epoch": result.train_rmse_vs_epoch_m},
            steps=list(result.epochs),
        )
        for name, c in result.primitives.items():
            child = self.child(name)
            # What the fits logged live, completed from the result (all of it for a run that was
            # not live, the steps a failed live write missed otherwise).
            for key, values in (("train_loss", c.loss), ("val_loss", c.val_loss)):
                self._fill(child, key, values)
            per = m.reactive.per_primitive[name]
            t.log_metrics(
                child,
                {
                    "train_rmse_m": per.train_rmse_m,
                    "heldout_rmse_m": per.heldout_rmse_m,
                    "nearest_demo_rmse_m": per.nearest_demo_rmse_m,
                    "sample_spread_m": per.sample_spread_m,
                    "demo_spread_m": per.demo_spread_m,
                    "train_time_s": c.train_time_s,
                },
                step=_after(c.loss),
            )
        for pfile in (paths.params_file(), paths.root() / "dvc.lock"):
            if pfile.is_file():
                t.log_artifact(self.run_id, pfile)
        version = t.register_policy(self.run_id, Path(result.policy_dir))
        t._setup().set_tag(self.run_id, "registry_version", str(version))
        self.finished = True
        return version


def _after(series: list[float]) -> int:
    """The step after a per-epoch series (so a summary metric is the run's latest value)."""
    return len(series)


def _quietly(fn: Any) -> None:
    """Run ``fn``; a tracking failure while closing runs is logged, never raised over the real error."""
    try:
        fn()
    except Exception as e:  # the store may be what failed
        log.warning("could not close an MLflow run: %s", e)


def _tag_list(tags: Mapping[str, str]) -> list[Any]:
    from mlflow.entities import RunTag

    return [RunTag(k, str(v)) for k, v in tags.items()]


def model_id_of(dataset: str, model_dir: Path) -> str | None:
    """The lake/registry id of a saved policy (as ``hil train`` names it), or None if absent."""
    from hil.skills.policy import model_id

    return model_id(dataset, model_dir) if (Path(model_dir) / "policy.safetensors").is_file() else None


TRIAL_METRICS = ("trial_success", "placement_error_m")


def trial_logs(record: Any) -> dict[str, float]:
    """A finished trial's :data:`TRIAL_METRICS` (``placement_error_m`` only when it was measured)."""
    logs = {"trial_success": float(record.success)}
    if getattr(record, "placement_error_m", None) is not None:
        logs["placement_error_m"] = float(record.placement_error_m)
    return logs


def log_execution(
    table3: dict[str, Any], ep: ExecuteParams, models: Path, uri: str | None = None
) -> list[str]:
    """The ``execute`` stage's MLflow record after the fact: one run per dataset (experiment
    ``hil-execute``, see :class:`ExecutionRun`), for results computed without a live run."""
    tracker = Tracker(uri=uri, experiment=EXECUTE_EXPERIMENT)
    runs = []
    for dataset, by_loc in table3.items():
        with tracker.execution(dataset, ep, Path(models) / dataset) as run:
            run.finish(by_loc)
        runs.append(str(run.run_id))
    return runs


class ExecutionRun(OpenRun):
    """A dataset's execution run, open while its trials run (:meth:`Tracker.execution`)."""

    def __enter__(self) -> ExecutionRun:
        return self

    def live(self, where: str) -> LiveRun | None:
        """What the trials at ``where`` (a location) log through, from whichever process runs them:
        ``execute.<where>.trial_success`` (1 or 0) and ``execute.<where>.placement_error_m`` at the
        trial's number, written as each trial finishes (:func:`trial_logs`)."""
        from hil.tracking.live import LiveRun

        if self.run_id is None:
            return None
        names = tuple((k, f"execute.{where}.{k}") for k in TRIAL_METRICS)
        return LiveRun(self.tracker.uri, self.run_id, names, every_s=0.0)

    def finish(self, by_loc: Mapping[str, Any]) -> None:
        """Log the dataset's Table-3 cells (``execute.<location>.success_rate`` etc.); the same
        metrics go on the training run of the executed policy (tag ``model_id``), so one row of the
        UI / ``hil compare`` holds both."""
        if self.run_id is None:
            return
        metrics: dict[str, float] = {}
        for loc, r in by_loc.items():
            metrics[f"execute.{loc}.success_rate"] = float(r["success_rate"])
            for key in ("first_sample_success_rate", "predicted_success"):
                if r.get(key) is not None:
                    metrics[f"execute.{loc}.{key}"] = float(r[key])
            metrics[f"execute.{loc}.trials"] = float(r["trials"])
            pe = r.get("placement_error_m") or {}
            if pe.get("median") is not None:
                metrics[f"execute.{loc}.placement_median_m"] = float(pe["median"])
        self.tracker.log_metrics(self.run_id, metrics)
        client = self.tracker._setup()
        mid = self.tags.get("model_id", "none")
        train_exp = client.get_experiment_by_name(EXPERIMENT)
        if train_exp is not None and mid != "none":
            found = client.search_runs(
                [train_exp.experiment_id],
                filter_string=f"tags.model_id = '{mid}' and tags.stage = 'train'",
                max_results=1,
            )
            for tr in found:
                self.tracker.log_metrics(tr.info.run_id, metrics)
                version = tr.data.tags.get("registry_version", "")
                if version.isdigit():
                    crown_champion(client, int(version), by_loc)
        self.finished = True


CHAMPION = "champion"  # the registry alias of the best Table-3 policy
_SCORE_TAGS = ("table3.success_rate", "table3.first_sample_success_rate")


def table3_score(by_loc: Mapping[str, Any]) -> tuple[float, float]:
    """A policy's Table-3 score: mean success rate over the cells it was executed at, then the mean
    first-sample success rate (the tie-break: the same success with fewer redraws is better)."""
    rates = [float(r["success_rate"]) for r in by_loc.values()]
    first = [float(r.get("first_sample_success_rate") or 0.0) for r in by_loc.values()]
    return (sum(rates) / len(rates), sum(first) / len(first)) if rates else (0.0, 0.0)


def crown_champion(client: Any, version: int, by_loc: Mapping[str, Any], name: str | None = None) -> int:
    """Record ``version``'s Table-3 score on it (model version tags ``table3.*``) and point the
    registry's ``champion`` alias at the best-scored version of ``name`` (newest on a tie); returns
    the champion's version."""
    from hil.tracking.client import REGISTERED_MODEL

    name = name or REGISTERED_MODEL
    score = table3_score(by_loc)
    for tag, value in zip(_SCORE_TAGS, score, strict=True):
        client.set_model_version_tag(name, str(version), tag, f"{value:.6g}")
    client.set_model_version_tag(name, str(version), "table3.cells", ",".join(sorted(by_loc)))
    best: tuple[tuple[float, ...], int] | None = None
    for mv in client.search_model_versions(f"name = '{name}'"):
        try:
            key = tuple(float(mv.tags[t]) for t in _SCORE_TAGS)
        except (KeyError, ValueError):
            continue  # never executed: no Table-3 score
        cand = (key, int(mv.version))
        if best is None or cand > best:
            best = cand
    champion = version if best is None else best[1]
    client.set_registered_model_alias(name, CHAMPION, str(champion))
    return champion
