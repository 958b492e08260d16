"""The model contract (hil.skills.base), run over every registered reactive model and sequencer.

For each kind: a fit on tiny synthetic data, then ``state() -> JSON -> from_state()`` reproduces every
output exactly and stores the same state again; the stored config is the component config's
``model_dump()`` plus what the fit found, and validates back through the config class; a stored
field that does not validate is named; a config of another kind is refused. Seconds in all.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

from hil.components import CodecConfig  # noqa: E402
from hil.config import TrainParams  # noqa: E402
from hil.skills import END  # noqa: E402
from hil.skills.base import (  # noqa: E402
    MODELS,
    SEQUENCERS,
    Registry,
    model_class,
    model_kinds,
    sequencer_class,
    sequencer_kinds,
)
from hil.skills.policy import MIRROR_DIMS, QUAT_SLICE, START_COLS, primitive_context  # noqa: E402
from hil.skills.strategies import one_hot  # noqa: E402

N_DEMOS, N_STEPS = 6, 8
CODEC = CodecConfig(start_cols=START_COLS, quat_slice=QUAT_SLICE, mirror_dims=MIRROR_DIMS)
FREE = (8, 9)  # the strategy one-hot after the tile side and the start pose
# Few epochs / iterations / units: the contract, not the fit quality, is under test.
TINY: dict[str, dict[str, Any]] = {
    "vae": {"epochs": 3, "hidden": 8, "latent_dim": 2},
    "gmr": {"epochs": 5, "n_components": 2},
    "ppca": {"latent_dim": 2},
    "gru": {"epochs": 3, "hidden": 4, "members": 2},
    "hmm": {"epochs": 5},
}


def tiny_demos() -> tuple[np.ndarray, np.ndarray]:
    """Pose moves ``(N_DEMOS, N_STEPS, 7)`` from varying starts to the cell, two strategies, and their
    contexts ``(N_DEMOS, 10)`` (tile side, start pose, strategy one-hot)."""
    rng = np.random.default_rng(0)
    s = np.linspace(0.0, 1.0, N_STEPS)[:, None]
    x = np.zeros((N_DEMOS, N_STEPS, 7))
    ctx = []
    for i in range(N_DEMOS):
        start = np.array([0.2, -0.1, -0.3]) * np.sign(rng.standard_normal(3)) + 0.02 * rng.standard_normal(3)
        x[i, :, :3] = start * (1.0 - s) + 0.01 * np.sin(np.pi * s) * rng.standard_normal(3)
        yaw = 0.3 * (i % 2) * s[:, 0] + 0.01 * rng.standard_normal()
        x[i, :, 5], x[i, :, 6] = np.sin(yaw / 2), np.cos(yaw / 2)
        ctx.append(primitive_context(0.603, x[i, 0], one_hot(i % 2, 2)))
    return x, np.stack(ctx)


def tiny_sequences() -> tuple[list[list[str]], list[np.ndarray]]:
    """A few primitive sequences (one with an ``adjust``) and their observation rows ``(len + 1, 2)``."""
    base = ["approach", "grasp", "lift", "lower"]
    seqs = [base, [*base[:3], "adjust", "lower"], base, [*base, "release", *base]]
    rng = np.random.default_rng(1)
    return seqs, [np.c_[np.ones(len(q) + 1), rng.normal(-3.0, 0.3, len(q) + 1)] for q in seqs]


def config_of(kind: str, registry: Registry) -> Any:
    return registry[kind].config_class(**TINY.get(kind, {}))


@pytest.fixture(scope="module")
def demos() -> tuple[np.ndarray, np.ndarray]:
    return tiny_demos()


@pytest.fixture(scope="module")
def fitted(demos: tuple[np.ndarray, np.ndarray]) -> dict[str, Any]:
    x, c = demos
    return {
        k: model_class(k).fit(x, c, config_of(k, MODELS), codec=CODEC, seed=3, free_cols=FREE) for k in MODELS
    }


@pytest.fixture(scope="module")
def fitted_sequencers() -> dict[str, Any]:
    seqs, feats = tiny_sequences()
    return {k: sequencer_class(k).fit(seqs, feats, config_of(k, SEQUENCERS), seed=3) for k in SEQUENCERS}


def through_json(model: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """``model.state()`` with its config as read back from JSON (as a saved policy is)."""
    arrays, config = model.state()
    return arrays, json.loads(json.dumps(config, sort_keys=True))


def assert_same_state(a: Any, b: Any) -> None:
    (ta, ca), (tb, cb) = a.state(), b.state()
    assert json.dumps(ca, sort_keys=True) == json.dumps(cb, sort_keys=True)
    assert sorted(ta) == sorted(tb)
    for k in ta:
        np.testing.assert_array_equal(ta[k], tb[k], err_msg=k)
        assert ta[k].dtype == tb[k].dtype, k


def test_the_registries_hold_every_model_and_sequencer() -> None:
    assert model_kinds() == ("vae", "mean", "ppca", "gmr")  # the VAE first: the comparisons' order
    assert sequencer_kinds() == ("gru", "hmm")
    with pytest.raises(ValueError, match=r"unknown model kind 'nope'.*'gmr'"):
        model_class("nope")
    with pytest.raises(ValueError, match=r"unknown sequencer kind 'nope'.*'hmm'"):
        sequencer_class("nope")


def test_registering_a_class_that_breaks_the_contract_fails() -> None:
    reg = Registry("model", ("fit", "generate"))

    class NoKind:
        pass

    class Other:
        kind = "vae"
        config_class = MODELS["vae"].config_class
        fitted_keys: tuple[str, ...] = ()

        def fit(self) -> None: ...

        def generate(self) -> None: ...

    class Clash(Other):
        fitted_keys = ("latent_dim",)  # a config field

    class WrongConfig(Other):
        kind = "mean"  # with the VAE's config class

    with pytest.raises(TypeError, match="kind"):
        reg.add(NoKind)
    with pytest.raises(TypeError, match="latent_dim"):
        reg.add(Clash)
    with pytest.raises(TypeError, match="must default to 'mean'"):
        reg.add(WrongConfig)
    reg.add(MODELS["vae"])
    with pytest.raises(ValueError, match="already registered by ReactiveSkill"):
        reg.add(Other)
    assert list(reg) == ["vae"] and reg.get_class("vae") is MODELS["vae"]


@pytest.mark.parametrize("kind", model_kinds())
def test_reactive_state_round_trip_is_exact(kind: str, fitted: dict[str, Any], demos: tuple) -> None:
    x, c = demos
    m = fitted[kind]
    back = model_class(kind).from_state(*through_json(m))
    for ctx in (c[0], c[:3]):
        np.testing.assert_array_equal(back.generate(ctx), m.generate(ctx))
    np.testing.assert_array_equal(back.sample(c[:2], n=3, seed=4), m.sample(c[:2], n=3, seed=4))
    np.testing.assert_array_equal(back.sample(c[0], n=5, seed=7), m.sample(c[0], n=5, seed=7))
    np.testing.assert_array_equal(back.reconstruct(x, c), m.reconstruct(x, c))
    if getattr(m, "predictive", False):
        np.testing.assert_array_equal(
            back.sample(c[:2], n=3, seed=4, predictive=True), m.sample(c[:2], n=3, seed=4, predictive=True)
        )
    assert_same_state(back, m)
    assert m.generate(c[:3]).shape == (3, N_STEPS, 7)
    assert m.sample(c[:2], n=3, seed=4).shape == (2, 3, N_STEPS, 7)


@pytest.mark.parametrize("kind", model_kinds())
def test_reactive_stored_config_validates(kind: str, fitted: dict[str, Any]) -> None:
    cls, m = model_class(kind), fitted[kind]
    _, stored = through_json(m)
    assert stored["kind"] == kind == m.config.kind
    assert set(stored) == set(m.config.model_dump()) | set(m.fitted) | {"codec"}
    part = {k: v for k, v in stored.items() if k not in cls.fitted_keys and k != "codec"}
    # Equal in every stored field (fit-only fields, exclude=True, are not stored: the arrays are).
    assert cls.config_class.model_validate(part).model_dump() == m.config.model_dump()
    assert isinstance(TrainParams().reactive(kind), cls.config_class)  # the params configure every kind


@pytest.mark.parametrize("kind", model_kinds())
def test_reactive_bad_stored_config_names_the_field(kind: str, fitted: dict[str, Any]) -> None:
    cls = model_class(kind)
    arrays, stored = through_json(fitted[kind])
    field = next(f for f in cls.config_class.model_fields if f not in ("kind", "pool", "epochs"))
    with pytest.raises(ValueError, match=field):
        cls.from_state(arrays, {**stored, field: {"not": "valid"}})
    with pytest.raises(ValueError, match="bogus"):
        cls.from_state(arrays, {**stored, "bogus": 1})


@pytest.mark.parametrize("kind", model_kinds())
def test_reactive_config_of_another_kind_is_refused(kind: str, fitted: dict[str, Any], demos: tuple) -> None:
    x, c = demos
    cls = model_class(kind)
    other = next(k for k in model_kinds() if k != kind)
    with pytest.raises(TypeError, match=cls.config_class.__name__):
        cls.fit(x, c, config_of(other, MODELS), codec=CODEC)
    with pytest.raises(ValueError, match="kind"):
        cls.from_state(*through_json(fitted[other]))


@pytest.mark.parametrize("kind", sequencer_kinds())
def test_sequencer_state_round_trip_is_exact(kind: str, fitted_sequencers: dict[str, Any]) -> None:
    seqs, feats = tiny_sequences()
    m = fitted_sequencers[kind]
    back = sequencer_class(kind).from_state(*through_json(m))
    for s, f in zip(seqs, feats, strict=True):
        for k in range(len(s) + 1):
            assert back.predict_proba(s[:k], f[: k + 1]) == m.predict_proba(s[:k], f[: k + 1])
    assert back.accuracy(seqs, feats) == m.accuracy(seqs, feats)
    assert set(m.predict_proba([], feats[0][:1])) >= {"approach", END}
    assert_same_state(back, m)


@pytest.mark.parametrize("kind", sequencer_kinds())
def test_sequencer_stored_config_validates_and_other_kinds_are_refused(
    kind: str, fitted_sequencers: dict[str, Any]
) -> None:
    seqs, feats = tiny_sequences()
    cls, m = sequencer_class(kind), fitted_sequencers[kind]
    arrays, stored = through_json(m)
    assert set(stored) == set(m.config.model_dump()) | set(m.fitted) | {"vocab"}
    part = {k: v for k, v in stored.items() if k not in cls.fitted_keys and k != "vocab"}
    assert cls.config_class.model_validate(part) == m.config  # every field is stored
    assert isinstance(TrainParams().sequencer(kind), cls.config_class)
    with pytest.raises(ValueError, match="epochs"):
        cls.from_state(arrays, {**stored, "epochs": -1})
    other = next(k for k in sequencer_kinds() if k != kind)
    with pytest.raises(TypeError, match=cls.config_class.__name__):
        cls.fit(seqs, feats, config_of(other, SEQUENCERS))
    with pytest.raises(ValueError, match="kind"):
        cls.from_state(*through_json(fitted_sequencers[other]))


def test_train_params_build_the_component_configs() -> None:
    """The flat ``train`` section maps onto the component configs in one place."""
    tp = TrainParams(epochs=7, latent_dim=3, hidden=5, ridge=0.5, gmr_components=2, gru_epochs=9)
    assert (tp.vae().epochs, tp.vae().latent_dim, tp.vae().hidden, tp.vae().ridge) == (7, 3, 5, 0.5)
    assert (tp.ppca().latent_dim, tp.ppca().ridge, tp.gmr().n_components) == (3, 0.5, 2)
    assert (tp.gru().epochs, tp.gru().class_weight) == (9, "balanced")
    assert TrainParams(gru_class_weight="none").gru().class_weight is None
    with pytest.raises(ValueError, match="no component 'gru'"):
        tp.reactive("gru")


def test_gmr_samples_follow_the_gmr_librarys_conditional_distribution() -> None:
    """The GMR baseline conditions its GMM itself when it samples; per step its samples must have
    the mean and variance of ``gmr``'s own ``GMM.condition`` at that step."""
    from gmr import GMM

    trajs, ctx = tiny_demos()
    model = model_class("gmr").fit(trajs, ctx, model_class("gmr").config_class(**TINY["gmr"]), codec=CODEC)
    a = model.arrays
    c = model.codec.encode_context(ctx[:1], 1)
    draws = model._sample_y(c, 20000, np.random.default_rng(0)).reshape(20000, N_STEPS, -1)
    base = GMM(len(a["priors"]), priors=a["priors"], means=a["means"], covariances=a["covariances"])
    idx = np.arange(1 + c.shape[1])
    for t, row in enumerate(model._inputs(c)):
        cond = base.condition(idx, row)
        mean = cond.priors @ cond.means
        second = sum(
            p * (cv + np.outer(m, m))
            for p, m, cv in zip(cond.priors, cond.means, cond.covariances, strict=True)
        )
        var = np.diag(second) - mean**2
        scale = np.sqrt(np.maximum(var, 1e-12))
        assert np.all(np.abs(draws[:, t].mean(axis=0) - mean) <= 0.05 * scale + 1e-9), t
        assert np.allclose(draws[:, t].var(axis=0), var, rtol=0.1, atol=1e-9), t
