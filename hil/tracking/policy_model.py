"""The code of the ``hil-ceiling`` MLflow model (MLflow "models from code": this file is stored with
each model version and run when the model is loaded). It loads the policy from the model's
``policy`` artifact (safetensors + JSON) and rolls it out on a task table; see
:mod:`hil.tracking.pyfunc` for the input and output tables."""

from __future__ import annotations

from typing import Any

import mlflow
from mlflow.pyfunc.model import PythonModel


class HILPolicyModel(PythonModel):
    """A saved :class:`hil.skills.policy.HILPolicy` behind MLflow's pyfunc interface."""

    def load_context(self, context: Any) -> None:
        from hil.skills.policy import HILPolicy
        from hil.tracking.pyfunc import ARTIFACT

        self.policy = HILPolicy.load(context.artifacts[ARTIFACT])

    # No type hints: MLflow would take them for the input's schema, which the signature gives.
    def predict(self, context, model_input, params=None):  # type: ignore[no-untyped-def]
        from hil.tracking.pyfunc import rollout_table

        return rollout_table(self.policy, model_input)


mlflow.models.set_model(HILPolicyModel())
