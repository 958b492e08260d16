"""MLflow, and only here: runs, params, per-epoch metrics, tags, dataset inputs, plain-file
artifacts, the registry.

Runs span the work they record (:meth:`Tracker.training`, :meth:`Tracker.execution`): opened
before it, written to while it runs (fits in worker processes log through a :class:`LiveRun`
they are handed), closed FINISHED, KILLED (Ctrl-C / SIGTERM) or FAILED. Experiments are tagged
``mlflow.experimentKind=custom_model_development``, so MLflow 3 opens them on their runs.

MLflow is imported lazily (never at ``hil`` import time). Tracking URI: ``$MLFLOW_TRACKING_URI`` or
``sqlite:///<project root>/mlflow.db`` (:func:`hil.paths.mlflow_uri`; MLflow 3.18 refuses a plain file
store). With the embedded sqlite store, artifacts go to ``mlartifacts/`` beside the database, at
``hil-project:`` URIs that resolve relative to the project (:mod:`hil.tracking.artifacts`), so a moved
or copied project keeps them. Policies are logged as pyfunc models from code
(:mod:`hil.tracking.pyfunc`: a Python file plus the policy's safetensors + JSON), never through
``mlflow.pytorch`` or a pickled Python object; the registry's ``champion`` alias follows the best
Table-3 policy (:func:`hil.tracking.runs.crown_champion`).

Modules: :mod:`hil.tracking.client` (the :class:`Tracker`, the run table of ``hil compare``),
:mod:`hil.tracking.runs` (runs open for the length of the work: training and execution),
:mod:`hil.tracking.live` (what a fit in any process logs through, the tags that tie a run to its
code, DVC experiment and dataset), :mod:`hil.tracking.artifacts` (the ``hil-project:`` artifact store),
:mod:`hil.tracking.pyfunc` / :mod:`hil.tracking.policy_model` (the MLflow model of a policy).
"""

from hil.tracking.client import (
    EXECUTE_EXPERIMENT,
    EXPERIMENT,
    EXPERIMENT_KIND,
    EXPERIMENT_KIND_TAG,
    REGISTERED_MODEL,
    Tracker,
    champion,
    compare_runs,
    git_commit,
)
from hil.tracking.live import DIGEST_CHARS, EpochLogger, LiveRun, dvc_tags, log_dataset_input, run_facts
from hil.tracking.runs import ExecutionRun, OpenRun, TrainingRun, log_execution, model_id_of, trial_logs

__all__ = [
    "DIGEST_CHARS",
    "EXECUTE_EXPERIMENT",
    "EXPERIMENT",
    "EXPERIMENT_KIND",
    "EXPERIMENT_KIND_TAG",
    "REGISTERED_MODEL",
    "EpochLogger",
    "ExecutionRun",
    "LiveRun",
    "OpenRun",
    "Tracker",
    "TrainingRun",
    "champion",
    "compare_runs",
    "dvc_tags",
    "git_commit",
    "log_dataset_input",
    "log_execution",
    "model_id_of",
    "run_facts",
    "trial_logs",
]
