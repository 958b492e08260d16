"""Non-neural baselines on the reactive model contract (:class:`hil.skills.base.ReactiveModel`).

All share :class:`hil.skills.codec.TrajectoryCodec` (start-relative, per-step standardised
representation), so a comparison measures the model, not the preprocessing:

- :class:`MeanTrajectory`: the mean trajectory; with context, the mean of the ``k`` nearest
  training demos in standardised context space. Samples add per-step Gaussian spread.
- :class:`PPCATrajectory`: probabilistic PCA (Tipping & Bishop, closed form) on the flattened
  trajectory; conditional on context by ridge regression of the latent posterior mean on context
  (gated to the training contexts' reach like the VAE's trend).
- :class:`GMRTrajectory`: Gaussian mixture regression (``gmr`` package) of the per-step state on
  ``(phase, context)``: the classic LfD model (Calinon's GMM/GMR).

Arrays: ``trajs (n_demos, n_steps, dim)``, ``context (n_demos, n_ctx)`` or ``None``. Each is
configured by its own :mod:`hil.components` class and registered by kind (``mean``, ``ppca``,
``gmr``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.components import CodecConfig, ComponentConfig, GMRConfig, MeanConfig, PPCAConfig
from hil.skills.base import Stored, fit_config, register, stored_config
from hil.skills.codec import TrajectoryCodec, check_context, check_trajs, context_batch
from hil.skills.storage import prefixed, unprefixed
from hil.skills.trend import gated_trend, ridge_fit, stored_gate, trend_gate

Array = NDArray[np.float64]


class _CodecModel(Stored):
    """Common plumbing: a codec, ``_mean_y`` / ``_sample_y`` in standardised space, storage.

    ``config``: the resolved component config (values the fit chose, as chosen); ``fitted``: what
    the fit found (``n_train``, ...). Stored as ``{**config.model_dump(), **fitted, "codec": ...}``.
    """

    kind: ClassVar[str] = ""
    config_class: ClassVar[type[ComponentConfig]]
    fitted_keys: ClassVar[tuple[str, ...]] = ("n_train",)

    def __init__(
        self, codec: TrajectoryCodec, arrays: dict[str, Array], config: Any, fitted: dict[str, Any]
    ) -> None:
        self.codec = codec
        # Own C-ordered copies: BLAS results depend on memory layout, and a loaded model must
        # reproduce the fitted one bit for bit.
        self.arrays: dict[str, Array] = {
            k: np.ascontiguousarray(v, dtype=float).copy() for k, v in arrays.items()
        }
        self.config = config
        self.fitted = fitted
        self.history: dict[str, list[float]] = {}

    @staticmethod
    def _prepare(
        trajs: ArrayLike,
        context: ArrayLike | None,
        codec: CodecConfig | None,
        context_stats: dict[str, ArrayLike] | None,
    ) -> tuple[TrajectoryCodec, Array, Array]:
        """The fitted codec, standardised targets ``(n, n_steps * dim)`` and contexts ``(n, n_ctx)``."""
        x = check_trajs(trajs)
        tc = TrajectoryCodec.fit_config(x, context, codec, context_stats)
        y = tc.encode(x, context).reshape(x.shape[0], -1)
        c = tc.encode_context(context, x.shape[0])
        return tc, y, c

    def _mean_y(self, c: Array) -> Array:
        raise NotImplementedError

    def _sample_y(self, c: Array, n: int, rng: np.random.Generator) -> Array:
        raise NotImplementedError

    def _out(self, y: Array, context: Array | None) -> Array:
        return self.codec.decode(y.reshape(-1, self.codec.n_steps, self.codec.dim), context)

    def generate(self, context: ArrayLike | None = None) -> Array:
        """Mean trajectory ``(n_steps, dim)`` (``(m, n_steps, dim)`` for context ``(m, n_ctx)``)."""
        rows, batched = context_batch(context)
        m = 1 if rows is None else rows.shape[0]
        c = self.codec.encode_context(rows, m)
        out = self._out(self._mean_y(c), rows)
        return out if batched else out[0]

    def sample(
        self, context: ArrayLike | None = None, n: int = 16, seed: int | None = 0, predictive: bool = False
    ) -> Array:
        """``n`` draws ``(n, n_steps, dim)`` (``(m, n, n_steps, dim)`` for context ``(m, n_ctx)``).
        ``predictive`` is accepted for the model contract: these draws are already what the model
        predicts for a new demonstration (it keeps no separate trend error)."""
        rng = np.random.default_rng(seed)
        rows, batched = context_batch(context)
        m = 1 if rows is None else rows.shape[0]
        c = self.codec.encode_context(rows, m)
        ys = np.stack([self._sample_y(c[i : i + 1], n, rng) for i in range(m)])
        ctx = None if rows is None else np.repeat(rows, n, axis=0)
        out = self._out(ys.reshape(m * n, -1), ctx).reshape(m, n, self.codec.n_steps, self.codec.dim)
        return out if batched else out[0]

    def reconstruct(self, trajs: ArrayLike, context: ArrayLike | None = None) -> Array:
        """Best reproduction of given demos ``(n, n_steps, dim)``; defaults to :meth:`generate`."""
        x = check_trajs(trajs, self.codec.n_steps, self.codec.dim)
        rows = None if context is None else check_context(context, x.shape[0])
        c = self.codec.encode_context(rows, x.shape[0])
        return self._out(self._mean_y(c), rows)

    def state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Arrays and JSON config to store the model (no pickle)."""
        tensors, codec_cfg = self.codec.state()
        return {**prefixed(tensors, "codec"), **prefixed(self.arrays, "model")}, {
            **self.config.model_dump(),
            **self.fitted,
            "codec": codec_cfg,
        }

    @classmethod
    def from_state(cls, tensors: dict[str, np.ndarray], config: dict[str, Any]) -> Any:
        """Rebuild from what :meth:`state` returned (inverse of it); the config part validated
        through ``config_class`` (a :class:`ValueError` naming a bad field)."""
        cfg, fitted = stored_config(cls, config, skip=("codec",), required=("codec",))
        codec = TrajectoryCodec.from_state(unprefixed(tensors, "codec"), config["codec"])
        return cls(codec, unprefixed(tensors, "model"), cfg, fitted)


@register
class MeanTrajectory(_CodecModel):
    """Mean of the training trajectories (context-free), or of the ``k`` nearest by context."""

    kind: ClassVar[str] = "mean"
    config_class: ClassVar[type[MeanConfig]] = MeanConfig

    @classmethod
    def fit(
        cls,
        trajs: ArrayLike,
        context: ArrayLike | None = None,
        config: MeanConfig | None = None,
        *,
        codec: CodecConfig | None = None,
        seed: int = 0,
        free_cols: Sequence[int] = (),
        context_stats: dict[str, ArrayLike] | None = None,
    ) -> MeanTrajectory:
        """No training: stores the standardised demos (``seed`` and ``free_cols`` accepted for parity);
        ``k`` is clipped to the demos."""
        cfg = fit_config(cls, config)
        tc, y, c = cls._prepare(trajs, context, codec, context_stats)
        resolved = cfg.model_copy(update={"k": int(min(cfg.k, len(y)))})
        return cls(tc, {"y": y, "c": c, "spread": y.std(axis=0)}, resolved, {"n_train": len(y)})

    def _mean_y(self, c: Array) -> Array:
        y, ct = self.arrays["y"], self.arrays["c"]
        if ct.shape[1] == 0:
            return np.repeat(y.mean(axis=0, keepdims=True), len(c), axis=0)
        d = np.linalg.norm(c[:, None, :] - ct[None, :, :], axis=-1)
        nearest = np.argsort(d, axis=1, kind="stable")[:, : self.config.k]
        return cast(Array, y[nearest].mean(axis=1))

    def _sample_y(self, c: Array, n: int, rng: np.random.Generator) -> Array:
        return self._mean_y(c) + rng.standard_normal((n, self.arrays["y"].shape[1])) * self.arrays["spread"]


@register
class PPCATrajectory(_CodecModel):
    """Probabilistic PCA ``y = mu + W z + eps``, ``z ~ N(A c + b, S_res)``, ``eps ~ N(0, s2 I)``."""

    kind: ClassVar[str] = "ppca"
    config_class: ClassVar[type[PPCAConfig]] = PPCAConfig

    @classmethod
    def fit(
        cls,
        trajs: ArrayLike,
        context: ArrayLike | None = None,
        config: PPCAConfig | None = None,
        *,
        codec: CodecConfig | None = None,
        seed: int = 0,
        free_cols: Sequence[int] = (),
        context_stats: dict[str, ArrayLike] | None = None,
    ) -> PPCATrajectory:
        """Closed-form ML fit (:func:`ppca_fit`); ``latent_dim`` clipped to ``n_demos - 1``; the
        latent posterior means regressed on the context (:func:`latent_regression`). No randomness:
        ``seed`` is accepted for parity."""
        cfg = fit_config(cls, config)
        tc, y, c = cls._prepare(trajs, context, codec, context_stats)
        mu, W, s2, M = ppca_fit(y, cfg.latent_dim)
        # solve/inv of float64 arrays are float64; numpy's stubs only promise a float dtype.
        z = cast(Array, np.linalg.solve(M, W.T @ (y - mu).T).T)  # posterior means (n, q)
        A, S_res, lam = latent_regression(c, z, cfg.ridge, free_cols, cast(Array, s2 * np.linalg.inv(M)))
        arrays = {"mu": mu, "W": W, "A": A, "S_res": S_res, "s2": np.array([s2]), "M": M}
        # The latent regression is gated like the VAE's trend (hil.skills.trend.gated_trend).
        arrays.update(prefixed(trend_gate(c, lam, free_cols), "gate"))
        resolved = cfg.model_copy(update={"latent_dim": W.shape[1], "ridge": lam})
        return cls(tc, arrays, resolved, {"n_train": y.shape[0]})

    def _latent_mean(self, c: Array) -> Array:
        """Latent mean ``(m, q)`` for standardised contexts ``c (m, n_ctx)``."""
        return gated_trend(c, self.arrays["A"], stored_gate(self.arrays))

    def _mean_y(self, c: Array) -> Array:
        return self.arrays["mu"] + self._latent_mean(c) @ self.arrays["W"].T

    def _sample_y(self, c: Array, n: int, rng: np.random.Generator) -> Array:
        zm = self._latent_mean(c)[0]
        L = np.linalg.cholesky(self.arrays["S_res"] + 1e-12 * np.eye(len(zm)))
        z = zm + rng.standard_normal((n, len(zm))) @ L.T
        eps = rng.standard_normal((n, self.arrays["W"].shape[0])) * np.sqrt(self.arrays["s2"][0])
        return cast(Array, self.arrays["mu"] + z @ self.arrays["W"].T + eps)

    def reconstruct(self, trajs: ArrayLike, context: ArrayLike | None = None) -> Array:
        """Projection onto the principal subspace (posterior mean of z): the PPCA training fit."""
        x = check_trajs(trajs, self.codec.n_steps, self.codec.dim)
        rows = None if context is None else check_context(context, x.shape[0])
        y = self.codec.encode(x, rows).reshape(x.shape[0], -1)
        W, mu = self.arrays["W"], self.arrays["mu"]
        z = np.linalg.solve(self.arrays["M"], W.T @ (y - mu).T).T
        return self._out(mu + z @ W.T, rows)


@register
class GMRTrajectory(_CodecModel):
    """GMM over ``(phase, context, state_t)`` per step; GMR predicts ``state_t`` given phase and context."""

    kind: ClassVar[str] = "gmr"
    config_class: ClassVar[type[GMRConfig]] = GMRConfig
    fitted_keys: ClassVar[tuple[str, ...]] = ("seed", "n_train")

    @classmethod
    def fit(
        cls,
        trajs: ArrayLike,
        context: ArrayLike | None = None,
        config: GMRConfig | None = None,
        *,
        codec: CodecConfig | None = None,
        seed: int = 0,
        free_cols: Sequence[int] = (),
        context_stats: dict[str, ArrayLike] | None = None,
    ) -> GMRTrajectory:
        """EM (``epochs`` iterations, k-means++ init, seeded) on ``gmr``'s GMM over the rows of
        :func:`gmr_design`; ``reg`` is added to every covariance diagonal at each M step (``gmr``'s
        own EM has no such term and breaks down on primitives with a constant dimension, e.g. a tile
        at rest). ``free_cols`` is accepted for parity (the indicators are inputs like the rest)."""
        cfg = fit_config(cls, config)
        tc, y, c = cls._prepare(trajs, context, codec, context_stats)
        ph, X = gmr_design(y, c, tc.n_steps, tc.dim)
        gmm = _fit_gmm(X, int(cfg.n_components), max(int(cfg.epochs), 1), float(cfg.reg), int(seed))
        arrays = {"priors": gmm.priors, "means": gmm.means, "covariances": gmm.covariances, "phase": ph}
        return cls(tc, arrays, cfg, {"seed": int(seed), "n_train": y.shape[0]})

    def _gmm(self) -> Any:
        from gmr import GMM

        a = self.arrays
        return GMM(
            len(a["priors"]),
            priors=a["priors"],
            means=a["means"],
            covariances=a["covariances"],
            random_state=0,
        )

    def _inputs(self, c: Array) -> Array:
        ph = self.arrays["phase"]
        return np.concatenate([ph[:, None], np.repeat(c, len(ph), axis=0)], axis=1)

    def _mean_y(self, c: Array) -> Array:
        gmm = self._gmm()
        idx = np.arange(1 + c.shape[1])
        return np.stack([gmm.predict(idx, self._inputs(c[i : i + 1])).reshape(-1) for i in range(len(c))])

    def _sample_y(self, c: Array, n: int, rng: np.random.Generator) -> Array:
        """Per step, ``n`` draws of the GMM conditioned on (phase, context): a component by its
        conditional weight, then its conditional Gaussian. The conditioning is GMR's (as ``gmr``'s
        ``GMM.condition``), with each component's regression on the inputs computed once per call
        instead of once per step (the samples are the same distribution; the draws are numpy's)."""
        a = self.arrays
        d_in = 1 + c.shape[1]
        X = self._inputs(c)  # (n_steps, d_in)
        mu, S, priors = a["means"], a["covariances"], a["priors"]
        mi, mo = mu[:, :d_in], mu[:, d_in:]
        from scipy.linalg import pinvh

        inv = np.stack([pinvh(s) for s in S[:, :d_in, :d_in]])  # (k, d_in, d_in)
        coef = S[:, d_in:, :d_in] @ inv  # (k, d_out, d_in)
        cov = S[:, d_in:, d_in:] - coef @ S[:, :d_in, d_in:]  # (k, d_out, d_out)
        diff = X[None] - mi[:, None]  # (k, n_steps, d_in)
        maha = np.einsum("kti,kij,ktj->kt", diff, inv, diff)
        logdet = np.array(
            [np.sum(np.log(np.maximum(np.linalg.eigvalsh(s), 1e-300))) for s in S[:, :d_in, :d_in]]
        )
        logw = np.log(np.maximum(priors, 1e-300))[:, None] - 0.5 * (maha + logdet[:, None])
        w = np.exp(logw - logw.max(axis=0))
        w /= w.sum(axis=0)  # (k, n_steps): each component's weight at each step
        means = mo[:, None] + np.einsum("koi,kti->kto", coef, diff)  # (k, n_steps, d_out)
        vals, vecs = np.linalg.eigh(cov)
        root = vecs * np.sqrt(np.maximum(vals, 0.0))[:, None, :]  # cov = root @ root.T
        n_steps, d_out = X.shape[0], mo.shape[1]
        u = rng.random((n, n_steps))
        comp = np.minimum((u[..., None] > np.cumsum(w.T, axis=1)[None]).sum(axis=-1), len(priors) - 1)
        z = rng.standard_normal((n, n_steps, d_out))
        steps = np.arange(n_steps)[None]
        out = means[comp, steps] + np.einsum("ntod,ntd->nto", root[comp], z)
        return cast(Array, out.reshape(n, -1))


def ppca_fit(y: Array, latent_dim: int) -> tuple[Array, Array, float, Array]:
    """Closed-form maximum-likelihood PPCA (Tipping & Bishop) of ``y (n, d)`` with
    ``q = clip(latent_dim, 1, min(n, d) - 1)`` latents: mean ``mu (d,)``, loadings ``W (d, q)``, noise
    variance ``s2`` and ``M = W^T W + s2 I (q, q)``."""
    n, dflat = y.shape
    mu = y.mean(axis=0)
    q = int(max(1, min(latent_dim, n - 1, dflat - 1)))
    _, sv, vt = np.linalg.svd(y - mu, full_matrices=False)
    lam = sv**2 / n
    s2 = float(max(lam[q:].sum() / (dflat - q), 1e-8))
    W = vt[:q].T * np.sqrt(np.maximum(lam[:q] - s2, 1e-12))
    M = W.T @ W + s2 * np.eye(q)
    return mu, W, s2, M


def latent_regression(
    c: Array, z: Array, ridge: float | str, free_cols: Sequence[int], posterior_cov: Array
) -> tuple[Array, Array, float]:
    """Ridge regression of latents ``z (n, q)`` on contexts ``c (n, n_ctx)``
    (:func:`hil.skills.trend.ridge_fit`; ``"auto"``: leave-one-out lambda): ``A (n_ctx + 1, q)``, the
    latent covariance about it ``S_res (q, q)`` (residuals plus ``posterior_cov``) and lambda."""
    n = c.shape[0]
    X = np.concatenate([c, np.ones((n, 1))], axis=1)
    A, lam = ridge_fit(c, z, ridge, free=free_cols)
    res = z - X @ A
    S_res = res.T @ res / max(n - 1, 1) + posterior_cov
    return A, S_res, float(lam)


def gmr_design(y: Array, c: Array, n_steps: int, dim: int) -> tuple[Array, Array]:
    """The phase ``(n_steps,)`` (scaled to unit variance like the standardised features) and the GMM
    rows ``(n * n_steps, 1 + n_ctx + dim)``: ``(phase_t, context, state_t)`` per demo and step, from
    standardised targets ``y (n, n_steps * dim)`` and contexts ``c (n, n_ctx)``."""
    n = y.shape[0]
    phase = np.linspace(0.0, 1.0, n_steps)
    ph = (phase - phase.mean()) / phase.std()
    X = np.concatenate(
        [
            np.repeat(ph[None, :, None], n, 0),
            np.repeat(c[:, None, :], n_steps, 1),
            y.reshape(n, n_steps, dim),
        ],
        axis=2,
    ).reshape(n * n_steps, -1)
    return ph, X


def _fit_gmm(X: Array, k: int, n_iter: int, reg: float, seed: int) -> Any:
    """Regularised EM for a full-covariance GMM: ``X (n, d)`` -> ``gmr.GMM`` (E step by ``gmr``)."""
    from gmr import GMM
    from gmr.gmm import kmeansplusplus_initialization

    rs = np.random.RandomState(seed)
    n, d = X.shape
    k = max(1, min(k, n))
    means = kmeansplusplus_initialization(X, k, rs)
    cov0 = np.cov(X, rowvar=False).reshape(d, d) + reg * np.eye(d)
    gmm = GMM(
        k, priors=np.full(k, 1.0 / k), means=means, covariances=np.repeat(cov0[None], k, 0), random_state=rs
    )
    R_prev = np.zeros((n, k))
    for _ in range(n_iter):
        R = gmm.to_responsibilities(X)
        w = R.sum(axis=0) + 10.0 * np.finfo(float).eps
        Rn = R / w
        gmm.priors = w / w.sum()
        gmm.means = Rn.T @ X
        for j in range(k):
            Xm = X - gmm.means[j]
            gmm.covariances[j] = (Rn[:, j, None] * Xm).T @ Xm + reg * np.eye(d)
        if np.linalg.norm(R - R_prev) < 1e-4:
            break
        R_prev = R
    return gmm
