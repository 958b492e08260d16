"""Component configs: one frozen, validated pydantic model per learnable component (pydantic only).

Each component owns its defaults and ranges here, once (minGPT's ``get_default_config``): the models'
``fit`` take these objects, store ``config.model_dump()`` in their JSON (see :mod:`hil.skills.base`)
and validate it back through the same class on load. ``params.yaml``'s flat ``train`` section maps
onto them in one place, :class:`hil.config.TrainParams` (``vae()``, ``ppca()``, ``gru()``, ...).

- Reactive models (one per primitive): :class:`VAEConfig`, :class:`PPCAConfig`, :class:`GMRConfig`,
  :class:`MeanConfig`; their shared trajectory representation :class:`CodecConfig`.
- Sequencers: :class:`GRUConfig`, :class:`HMMConfig`.

A stored config is the *resolved* one: a value the fit chose (``ridge="auto"`` -> the lambda taken,
``pos_dims=None`` -> the columns used, a latent size clipped to the demos) is stored as chosen, so the
stored config is itself valid and names what the model is. Fields marked ``exclude=True`` change only
how the fit runs and are not stored (the arrays they shape are; stored policies keep their bytes).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

NonNegFloat = Annotated[float, Field(ge=0)]
Ridge = NonNegFloat | Literal["auto"]


class ComponentConfig(BaseModel):
    """Base of every component config: unknown keys fail, instances are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True)


C = TypeVar("C", bound=ComponentConfig)


def validate_config(config_class: type[C], raw: dict[str, Any]) -> C:
    """``raw`` validated through ``config_class``; a :class:`ValueError` naming each bad field and value."""
    try:
        return config_class.model_validate(raw)
    except ValidationError as e:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc']) or 'config'}: {err['msg']} (got {err.get('input')!r})"
            for err in e.errors()
        )
        raise ValueError(f"{config_class.__name__}: {problems}") from None


class CodecConfig(ComponentConfig):
    """The trajectory representation shared by every reactive model (:class:`hil.skills.codec.TrajectoryCodec`).

    ``start_cols``: context columns holding the start values of trajectory dims ``0..k-1`` (the
    trajectory is represented relative to its start); ``quat_slice``: trajectory columns ``[a, b)``
    holding a scalar-last quaternion (renormalised on decode); ``mirror_dims``: trajectory dims along
    which the task is mirror-symmetric (candidates; the codec picks by leave-one-out). Without any:
    absolute, standardised trajectories.
    """

    start_cols: tuple[Annotated[int, Field(ge=0)], ...] = ()
    quat_slice: tuple[Annotated[int, Field(ge=0)], Annotated[int, Field(ge=0)]] | None = None
    mirror_dims: tuple[Annotated[int, Field(ge=0)], ...] = ()

    @model_validator(mode="after")
    def _consistent(self) -> CodecConfig:
        if self.quat_slice is not None and self.quat_slice[0] >= self.quat_slice[1]:
            raise ValueError(f"quat_slice {self.quat_slice} must be (first, end) with first < end")
        k = len(self.start_cols)
        if any(d >= k for d in self.mirror_dims):
            raise ValueError(f"mirror_dims {self.mirror_dims} must have a start column (dims 0..{k - 1})")
        return self


class VAEConfig(ComponentConfig):
    """The conditional VAE of one primitive (:class:`hil.skills.vae.ReactiveSkill`).

    ``epochs`` 0 trains no network (the prior mean is the closed-form trend whatever the weights).
    ``ridge``: penalty of the linear context trend (``"auto"``: leave-one-out; ``None``: no trend, a
    learned context path plus the ``mean_weight`` loss instead). ``pool``: partial pooling of the
    group offsets. ``sample_prior``: what samples draw ``z`` from. ``pos_dims``: position columns the
    reconstruction RMSE is taken over (``None``: 3 with a quaternion, else all).
    """

    kind: Literal["vae"] = "vae"
    latent_dim: int = Field(4, ge=1)
    hidden: int = Field(128, ge=1)
    epochs: int = Field(500, ge=0)
    lr: float = Field(3e-3, gt=0)
    beta: float = Field(1e-3, ge=0)
    batch_size: int = Field(64, ge=1)
    mean_weight: float = Field(1.0, ge=0)
    weight_decay: float = Field(0.0, ge=0)
    ridge: Ridge | None = "auto"
    ctx_in_mlp: bool = False
    pool: bool = Field(True, exclude=True)
    sample_prior: Literal["aggregate", "standard"] = "aggregate"
    pos_dims: int | None = Field(None, ge=1)


class PPCAConfig(ComponentConfig):
    """Probabilistic PCA baseline (:class:`hil.skills.baselines.PPCATrajectory`); ``latent_dim`` is
    clipped to ``n_demos - 1``, ``ridge`` is the latent regression's penalty (``"auto"``: leave-one-out)."""

    kind: Literal["ppca"] = "ppca"
    latent_dim: int = Field(4, ge=1)
    ridge: Ridge = "auto"


class GMRConfig(ComponentConfig):
    """Gaussian mixture regression baseline (:class:`hil.skills.baselines.GMRTrajectory`): ``epochs``
    EM iterations, ``reg`` added to every covariance diagonal at each M step."""

    kind: Literal["gmr"] = "gmr"
    n_components: int = Field(6, ge=1)
    reg: float = Field(1e-4, ge=0)
    epochs: int = Field(100, ge=1, exclude=True)


class MeanConfig(ComponentConfig):
    """Mean-trajectory baseline (:class:`hil.skills.baselines.MeanTrajectory`): the mean of the ``k``
    nearest training demos by context (clipped to the demos)."""

    kind: Literal["mean"] = "mean"
    k: int = Field(3, ge=1)


class GRUConfig(ComponentConfig):
    """The GRU sequencer ensemble (:class:`hil.skills.sequential.SequentialSkill`): ``members`` GRUs of
    ``hidden`` units, full-batch Adam for ``epochs`` steps at ``lr``, Gaussian ``feature_noise`` on the
    standardised features, next-token classes weighted ``"balanced"`` or not at all (``None``)."""

    kind: Literal["gru"] = "gru"
    hidden: int = Field(32, ge=1)
    epochs: int = Field(300, ge=0)
    lr: float = Field(1e-2, gt=0)
    feature_noise: float = Field(0.2, ge=0)
    members: int = Field(3, ge=1)
    class_weight: Literal["balanced"] | None = "balanced"


class HMMConfig(ComponentConfig):
    """The discrete HMM sequencer baseline (:class:`hil.skills.sequential.HMMSequencer`): ``epochs``
    EM iterations; ``n_states`` (``None``: the number of distinct tokens + 1)."""

    kind: Literal["hmm"] = "hmm"
    n_states: int | None = Field(None, ge=1)
    epochs: int = Field(100, ge=1)
