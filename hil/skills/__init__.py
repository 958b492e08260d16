"""The hierarchical skill model: a sequencer over primitives + one generative model per primitive.

- The model contract and the registries (``base.py``): :class:`ReactiveModel`, :class:`Sequencer`,
  :data:`MODELS`, :data:`SEQUENCERS`, :func:`model_class`, :func:`sequencer_class`.
- Component configs (``configs.py``): :class:`VAEConfig`, :class:`PPCAConfig`, ... and
  :class:`CodecConfig` for the shared trajectory representation (``codec.py``).
- :class:`ReactiveSkill` (conditional VAE, ``vae.py``; its context trend in ``trend.py``) and the
  baselines on the same contract (``baselines.py``), registered in :data:`MODELS`.
- :class:`SequentialSkill` (GRU) and :class:`HMMSequencer` (``sequential.py``), in :data:`SEQUENCERS`.
- :class:`HILPolicy` and :class:`Rollout` (``policy.py``): composition, rollout, dual storage.

Importing this package does not import torch; the models import it (``nets.py``) when they train
or run.
"""

# isort: off
# The VAE registers first: the registries' order is the comparisons' (the VAE, then the baselines).
from hil.skills.vae import ReactiveSkill
from hil.skills.baselines import GMRTrajectory, MeanTrajectory, PPCATrajectory

# isort: on
from hil.components import (
    CodecConfig,
    GMRConfig,
    GRUConfig,
    HMMConfig,
    MeanConfig,
    PPCAConfig,
    VAEConfig,
)
from hil.skills.base import (
    MODELS,
    SEQUENCERS,
    ReactiveModel,
    Sequencer,
    model_class,
    model_kinds,
    register,
    register_sequencer,
    sequencer_class,
    sequencer_kinds,
)
from hil.skills.codec import TrajectoryCodec, position_rmse
from hil.skills.policy import HILPolicy, ManifestError, Rollout
from hil.skills.sequential import END, PRIMITIVES, HMMSequencer, SequentialSkill

__all__ = [
    "END",
    "MODELS",
    "PRIMITIVES",
    "SEQUENCERS",
    "CodecConfig",
    "GMRConfig",
    "GMRTrajectory",
    "GRUConfig",
    "HILPolicy",
    "HMMConfig",
    "HMMSequencer",
    "ManifestError",
    "MeanConfig",
    "MeanTrajectory",
    "PPCAConfig",
    "PPCATrajectory",
    "ReactiveModel",
    "ReactiveSkill",
    "Rollout",
    "Sequencer",
    "SequentialSkill",
    "TrajectoryCodec",
    "VAEConfig",
    "model_class",
    "model_kinds",
    "position_rmse",
    "register",
    "register_sequencer",
    "sequencer_class",
    "sequencer_kinds",
]
