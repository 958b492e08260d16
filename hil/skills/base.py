"""The model contract and the registries: what every reactive model and every sequencer implements.

A reactive model (:class:`ReactiveModel`) learns one primitive's trajectories ``trajs (n_demos,
n_steps, dim)`` given a context ``(n_demos, n_ctx)`` or ``None``; a sequencer (:class:`Sequencer`)
learns which primitive comes next. Each is configured by one component config
(:mod:`hil.components`) and stored pickle-free as ``state() -> (arrays, json_config)``, the JSON
being ``{**config.model_dump(), **fitted}`` (``fitted``: what the fit found, e.g. the data's shape,
the seed, chosen group factors). ``from_state`` validates the config part back through the config
class, so a stored config that does not validate is a :class:`ValueError` naming the field.

Classes register themselves by kind (``@register`` / ``@register_sequencer``), the kind that their
stored JSON carries: :func:`model_class` / :func:`sequencer_class` find them again on load, and
:data:`MODELS` / :data:`SEQUENCERS` (read-only mappings, in registration order) list them, so a
comparison over every model is one loop.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, Protocol, Self, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.components import CodecConfig, ComponentConfig, validate_config
from hil.skills.storage import load_state, save_state

Array = NDArray[np.float64]
T = TypeVar("T", bound=type)


class ReactiveModel(Protocol):
    """A generative model of one primitive's trajectories (the VAE and the baselines).

    ``generate`` gives the prior mean ``(n_steps, dim)`` (``(m, n_steps, dim)`` for a context batch
    ``(m, n_ctx)``); ``sample`` ``n`` seeded draws ``(n, n_steps, dim)`` (``(m, n, ...)``), with
    ``predictive`` as a new demonstration may vary (the held-out scores, :mod:`hil.train.scores`);
    ``reconstruct`` the model's best reproduction of given demos ``(n, n_steps, dim)``.
    """

    kind: ClassVar[str]
    config_class: ClassVar[type[ComponentConfig]]
    fitted_keys: ClassVar[tuple[str, ...]]
    history: dict[str, list[float]]

    @property
    def config(self) -> ComponentConfig: ...

    @classmethod
    def fit(
        cls,
        trajs: ArrayLike,
        context: ArrayLike | None = None,
        config: Any = None,
        *,
        codec: CodecConfig | None = None,
        seed: int = 0,
        free_cols: Sequence[int] = (),
        context_stats: dict[str, ArrayLike] | None = None,
    ) -> Self: ...

    def generate(self, context: ArrayLike | None = None) -> Array: ...

    def sample(
        self, context: ArrayLike | None = None, n: int = 16, seed: int | None = 0, predictive: bool = False
    ) -> Array: ...

    def reconstruct(self, trajs: ArrayLike, context: ArrayLike | None = None) -> Array: ...

    def state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]: ...

    @classmethod
    def from_state(cls, tensors: dict[str, np.ndarray], config: dict[str, Any]) -> Self: ...


class Sequencer(Protocol):
    """Which primitive comes next: token sequences (primitive names, then :data:`hil.skills.sequential.END`)
    with optional observation features per position (see :mod:`hil.skills.sequential`)."""

    kind: ClassVar[str]
    config_class: ClassVar[type[ComponentConfig]]
    fitted_keys: ClassVar[tuple[str, ...]]

    @property
    def config(self) -> ComponentConfig: ...

    @classmethod
    def fit(
        cls,
        sequences: Sequence[Sequence[str]],
        features: Sequence[ArrayLike] | None = None,
        config: Any = None,
        *,
        seed: int = 0,
    ) -> Self: ...

    def predict_proba(
        self, history: Sequence[str], features: ArrayLike | None = None
    ) -> dict[str, float]: ...

    def predict_next(self, history: Sequence[str], features: ArrayLike | None = None) -> str: ...

    def accuracy(
        self, sequences: Sequence[Sequence[str]], features: Sequence[ArrayLike] | None = None
    ) -> float: ...

    def state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]: ...

    @classmethod
    def from_state(cls, tensors: dict[str, np.ndarray], config: dict[str, Any]) -> Self: ...


class Registry(Mapping[str, type]):
    """Registered classes by kind (registration order); ``what`` names them in errors."""

    def __init__(self, what: str, methods: tuple[str, ...]) -> None:
        self.what = what
        self.methods = methods
        self._classes: dict[str, type] = {}

    def add(self, cls: T) -> T:
        """Register ``cls`` under its ``kind``; a :class:`TypeError` if it does not keep the contract."""
        kind = getattr(cls, "kind", "")
        if not isinstance(kind, str) or not kind:
            raise TypeError(f"{cls.__name__}: a {self.what} needs a non-empty str `kind`")
        missing = [m for m in (*self.methods, "config_class", "fitted_keys") if not hasattr(cls, m)]
        if missing:
            raise TypeError(f"{cls.__name__}: a {self.what} must define {missing}")
        cfg = cls.config_class  # type: ignore[attr-defined]
        own = cfg.model_fields.get("kind")
        if own is None or own.default != kind:
            raise TypeError(f"{cls.__name__}: {cfg.__name__}.kind must default to {kind!r}")
        clash = set(cls.fitted_keys) & set(cfg.model_fields)  # type: ignore[attr-defined]
        if clash:
            raise TypeError(f"{cls.__name__}: fitted keys {sorted(clash)} are also config fields")
        old = self._classes.get(kind)
        if old is not None and (old.__module__, old.__qualname__) != (cls.__module__, cls.__qualname__):
            raise ValueError(f"{self.what} kind {kind!r} is already registered by {old.__qualname__}")
        self._classes[kind] = cls
        return cls

    def get_class(self, kind: str) -> type:
        """The class registered for ``kind``; a :class:`ValueError` naming the registered kinds."""
        try:
            return self._classes[kind]
        except KeyError:
            raise ValueError(
                f"unknown {self.what} kind {kind!r}; registered: {sorted(self._classes)}"
            ) from None

    def __getitem__(self, kind: str) -> type:
        return self._classes[kind]

    def __iter__(self) -> Iterator[str]:
        return iter(self._classes)

    def __len__(self) -> int:
        return len(self._classes)


MODELS = Registry("model", ("fit", "generate", "sample", "reconstruct", "state", "from_state"))
SEQUENCERS = Registry(
    "sequencer", ("fit", "predict_proba", "predict_next", "accuracy", "state", "from_state")
)


def register(cls: T) -> T:
    """Class decorator: register a :class:`ReactiveModel` under its ``kind``."""
    return MODELS.add(cls)


def register_sequencer(cls: T) -> T:
    """Class decorator: register a :class:`Sequencer` under its ``kind``."""
    return SEQUENCERS.add(cls)


def model_class(kind: str) -> Any:
    """The registered reactive model class for ``kind`` (as stored in a model's JSON config)."""
    return MODELS.get_class(kind)


def sequencer_class(kind: str) -> Any:
    """The registered sequencer class for ``kind`` (as stored in a sequencer's JSON config)."""
    return SEQUENCERS.get_class(kind)


def model_kinds() -> tuple[str, ...]:
    """The registered reactive model kinds, in registration order (the VAE first)."""
    return tuple(MODELS)


def sequencer_kinds() -> tuple[str, ...]:
    """The registered sequencer kinds, in registration order."""
    return tuple(SEQUENCERS)


# ----------------------------------------------------------------------------------------------
# Helpers the models share.
# ----------------------------------------------------------------------------------------------


def fit_config(cls: Any, config: Any) -> Any:
    """The config a ``cls.fit`` runs with: ``config``, or ``cls.config_class()`` (its defaults) for
    ``None``; a config of another class (another kind) is a :class:`TypeError`."""
    if config is None:
        return cls.config_class()
    if not isinstance(config, cls.config_class):
        raise TypeError(
            f"{cls.__name__}.fit takes a {cls.config_class.__name__}, got {type(config).__name__}"
            f" (kind {getattr(config, 'kind', None)!r})"
        )
    return config


def check_kind(cls: Any, stored: Mapping[str, Any]) -> None:
    """A :class:`ValueError` unless the stored config is of ``cls.kind``."""
    if stored.get("kind") != cls.kind:
        raise ValueError(f"model config kind is {stored.get('kind')!r}, expected {cls.kind!r}")


def stored_config(
    cls: Any, stored: Mapping[str, Any], skip: Sequence[str] = (), required: Sequence[str] = ()
) -> tuple[Any, dict[str, Any]]:
    """Split a stored JSON config into ``(config, fitted)``: the ``cls.fitted_keys`` present (those
    in ``required`` must be), and the rest but ``skip`` validated through ``cls.config_class``."""
    check_kind(cls, stored)
    missing = [k for k in required if k not in stored]
    if missing:
        raise ValueError(f"{cls.kind} model config lacks {missing}")
    fitted = {k: stored[k] for k in cls.fitted_keys if k in stored}
    raw = {k: v for k, v in stored.items() if k not in fitted and k not in skip}
    return validate_config(cls.config_class, raw), fitted


class Stored:
    """``save(dir)`` / ``load(dir)`` (``model.safetensors`` + ``model.json``) from ``state`` / ``from_state``."""

    def state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        raise NotImplementedError

    @classmethod
    def from_state(cls, tensors: dict[str, np.ndarray], config: dict[str, Any]) -> Self:
        raise NotImplementedError

    def save(self, directory: str | Path) -> None:
        """Write ``model.safetensors`` + ``model.json`` to ``directory``."""
        save_state(directory, *self.state())

    @classmethod
    def load(cls, directory: str | Path) -> Self:
        """Inverse of :meth:`save` (no pickle involved)."""
        return cls.from_state(*load_state(directory))
