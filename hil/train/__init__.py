"""The ``train`` stage: learn the hierarchy per dataset, measure it, store it.

Per dataset (``data/datasets/<name>/``, docs/contracts.md) and per primitive:

- the reactive VAE on all demos; its training (reconstruction) position RMSE in metres, as the
  paper reports it, and the same RMSE against epochs (the paper's Fig. 9 / Table 2);
- held-out RMSE by k-fold over demos (a demo's segments never sit on both sides), for the VAE and
  every registered baseline (:mod:`hil.skills.base`), beside the nearest-demonstration reference;
- the GRU sequencer's next-primitive accuracy on held-out demos, beside the HMM's; both learn from
  the dataset's demos and those of the ``train.sequencer_pool`` datasets (:class:`SequencePool`).

Modules: :mod:`~hil.train.data` (datasets and sequence pools), :mod:`~hil.train.fits` (every fit as
an independent job), :mod:`~hil.train.stage` (combining the jobs into the policy and its
:class:`~hil.train.results.TrainMetrics`, the stage's outputs and cache keys),
:mod:`~hil.train.results` (the typed results). The ``train`` flow (``flows/train.py``) runs the
jobs on the configured task runner and pushes and tracks each policy.
"""

from hil.train.data import Dataset, PrimitiveData, SequencePool, load_dataset, load_sequence_pool
from hil.train.fits import (
    EPOCH_GRID,
    POSE_CODEC,
    SqErr,
    demo_folds,
    fit_model,
    fit_sequencer,
    fold_mask,
    heldout_sequential,
    plan_jobs,
    run_job,
)
from hil.train.results import HeldoutErrors, TrainMetrics, TrainResult, without_run_facts
from hil.train.stage import (
    MODEL_SOURCES,
    fit_policy,
    heldout_reactive,
    model_code_hash,
    push_policy,
    run_here,
    train_dataset,
    train_one,
    train_params_hash,
    write_train_outputs,
)

__all__ = [
    "EPOCH_GRID",
    "MODEL_SOURCES",
    "POSE_CODEC",
    "Dataset",
    "HeldoutErrors",
    "PrimitiveData",
    "SequencePool",
    "SqErr",
    "TrainMetrics",
    "TrainResult",
    "demo_folds",
    "fit_model",
    "fit_policy",
    "fit_sequencer",
    "fold_mask",
    "heldout_reactive",
    "heldout_sequential",
    "load_dataset",
    "load_sequence_pool",
    "model_code_hash",
    "plan_jobs",
    "push_policy",
    "run_here",
    "run_job",
    "train_dataset",
    "train_one",
    "train_params_hash",
    "without_run_facts",
    "write_train_outputs",
]
