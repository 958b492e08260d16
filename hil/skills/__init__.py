"""The hierarchical skill model: a sequencer over primitives + one generative model per primitive.

- :class:`ReactiveSkill` (conditional VAE, ``reactive.py``) and the baselines on the same interface
  (``baselines.py``), registered in :data:`MODELS`.
- :class:`SequentialSkill` (GRU) and :class:`HMMSequencer` (``sequential.py``).
- :class:`HILPolicy` and :class:`Rollout` (``policy.py``): composition, rollout, dual storage.

Importing this package does not import torch; the models import it when they train or run.
"""

from hil.skills.baselines import MODELS, GMRTrajectory, MeanTrajectory, PPCATrajectory, model_class
from hil.skills.policy import HILPolicy, ManifestError, Rollout
from hil.skills.reactive import ReactiveSkill, TrajectoryCodec, position_rmse
from hil.skills.sequential import END, PRIMITIVES, HMMSequencer, SequentialSkill

__all__ = [
    "END",
    "MODELS",
    "PRIMITIVES",
    "GMRTrajectory",
    "HILPolicy",
    "HMMSequencer",
    "ManifestError",
    "MeanTrajectory",
    "PPCATrajectory",
    "ReactiveSkill",
    "Rollout",
    "SequentialSkill",
    "TrajectoryCodec",
    "model_class",
    "position_rmse",
]
