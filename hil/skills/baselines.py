"""Non-neural baselines on the reactive skill's interface (fit / generate / sample / reconstruct / save / load).

All share :class:`hil.skills.reactive.TrajectoryCodec` (start-relative, per-step standardised
representation), so a comparison measures the model, not the preprocessing:

- :class:`MeanTrajectory`: the mean trajectory; with context, the mean of the ``k`` nearest
  training demos in standardised context space. Samples add per-step Gaussian spread.
- :class:`PPCATrajectory`: probabilistic PCA (Tipping & Bishop, closed form) on the flattened
  trajectory; conditional on context by ridge regression of the latent posterior mean on context
  (gated to the training contexts' reach like the VAE's trend).
- :class:`GMRTrajectory`: Gaussian mixture regression (``gmr`` package) of the per-step state on
  ``(phase, context)``: the classic LfD model (Calinon's GMM/GMR).

Arrays: ``trajs (n_demos, n_steps, dim)``, ``context (n_demos, n_ctx)`` or ``None``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.skills.reactive import (
    ReactiveSkill,
    TrajectoryCodec,
    check_context,
    check_trajs,
    context_batch,
    gated_trend,
    load_state,
    prefixed,
    ridge_fit,
    save_state,
    stored_gate,
    trend_gate,
    unprefixed,
)

Array = NDArray[np.float64]


class _CodecModel:
    """Common plumbing: a codec, a ``_predict(z_ctx)`` in standardised space, storage."""

    kind = ""

    def __init__(self, codec: TrajectoryCodec, arrays: dict[str, Array], config: dict[str, Any]) -> None:
        self.codec = codec
        # Own C-ordered copies: BLAS results depend on memory layout, and a loaded model must
        # reproduce the fitted one bit for bit.
        self.arrays = {k: np.ascontiguousarray(v, dtype=float).copy() for k, v in arrays.items()}
        self.config = config
        self.history: dict[str, list[float]] = {}

    @classmethod
    def _prepare(
        cls,
        trajs: ArrayLike,
        context: ArrayLike | None,
        start_cols: Sequence[int] | None,
        quat_slice: tuple[int, int] | None,
        context_stats: dict[str, ArrayLike] | None,
        mirror_dims: Sequence[int] | None = None,
    ) -> tuple[TrajectoryCodec, Array, Array]:
        x = check_trajs(trajs)
        codec = TrajectoryCodec.fit(
            x, context, start_cols, quat_slice, context_stats, mirror_dims=mirror_dims
        )
        y = codec.encode(x, context).reshape(x.shape[0], -1)
        c = codec.encode_context(context, x.shape[0])
        return codec, y, c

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

    def sample(self, context: ArrayLike | None = None, n: int = 16, seed: int | None = 0) -> Array:
        """``n`` draws ``(n, n_steps, dim)`` (``(m, n, n_steps, dim)`` for context ``(m, n_ctx)``)."""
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
            **self.config,
            "codec": codec_cfg,
        }

    @classmethod
    def from_state(cls, tensors: dict[str, np.ndarray], config: dict[str, Any]) -> Any:
        """Rebuild from what :meth:`state` returned (inverse of it)."""
        if config.get("kind") != cls.kind:
            raise ValueError(f"model config kind is {config.get('kind')!r}, expected {cls.kind!r}")
        codec = TrajectoryCodec.from_state(unprefixed(tensors, "codec"), config["codec"])
        return cls(codec, unprefixed(tensors, "model"), {k: v for k, v in config.items() if k != "codec"})

    def save(self, directory: str | Path) -> None:
        """Write ``model.safetensors`` + ``model.json``."""
        save_state(directory, *self.state())

    @classmethod
    def load(cls, directory: str | Path) -> Any:
        """Inverse of :meth:`save` (no pickle involved)."""
        return cls.from_state(*load_state(directory))


class MeanTrajectory(_CodecModel):
    """Mean of the training trajectories (context-free), or of the ``k`` nearest by context."""

    kind = "mean"

    @classmethod
    def fit(
        cls,
        trajs: ArrayLike,
        context: ArrayLike | None = None,
        epochs: int = 0,
        seed: int = 0,
        *,
        k: int = 3,
        start_cols: Sequence[int] | None = None,
        quat_slice: tuple[int, int] | None = None,
        context_stats: dict[str, ArrayLike] | None = None,
        mirror_dims: Sequence[int] | None = None,
        **_: Any,
    ) -> MeanTrajectory:
        """No training: stores the standardised demos (``epochs``/``seed`` accepted for parity)."""
        codec, y, c = cls._prepare(trajs, context, start_cols, quat_slice, context_stats, mirror_dims)
        cfg = {"kind": cls.kind, "k": int(min(k, len(y))), "n_train": len(y)}
        return cls(codec, {"y": y, "c": c, "spread": y.std(axis=0)}, cfg)

    def _mean_y(self, c: Array) -> Array:
        y, ct = self.arrays["y"], self.arrays["c"]
        if ct.shape[1] == 0:
            return np.repeat(y.mean(axis=0, keepdims=True), len(c), axis=0)
        d = np.linalg.norm(c[:, None, :] - ct[None, :, :], axis=-1)
        nearest = np.argsort(d, axis=1, kind="stable")[:, : self.config["k"]]
        return y[nearest].mean(axis=1)

    def _sample_y(self, c: Array, n: int, rng: np.random.Generator) -> Array:
        return self._mean_y(c) + rng.standard_normal((n, self.arrays["y"].shape[1])) * self.arrays["spread"]


class PPCATrajectory(_CodecModel):
    """Probabilistic PCA ``y = mu + W z + eps``, ``z ~ N(A c + b, S_res)``, ``eps ~ N(0, s2 I)``."""

    kind = "ppca"

    @classmethod
    def fit(
        cls,
        trajs: ArrayLike,
        context: ArrayLike | None = None,
        epochs: int = 0,
        seed: int = 0,
        *,
        latent_dim: int = 4,
        ridge: float | str = "auto",
        start_cols: Sequence[int] | None = None,
        quat_slice: tuple[int, int] | None = None,
        context_stats: dict[str, ArrayLike] | None = None,
        mirror_dims: Sequence[int] | None = None,
        free_cols: Sequence[int] = (),
        **_: Any,
    ) -> PPCATrajectory:
        """Closed-form ML fit; ``latent_dim`` clipped to ``n_demos - 1``; ridge ``ridge * n`` on A
        (``"auto"``: chosen by leave-one-out, :func:`hil.skills.reactive.ridge_fit`)."""
        codec, y, c = cls._prepare(trajs, context, start_cols, quat_slice, context_stats, mirror_dims)
        n, dflat = y.shape
        mu = y.mean(axis=0)
        q = int(max(1, min(latent_dim, n - 1, dflat - 1)))
        _, sv, vt = np.linalg.svd(y - mu, full_matrices=False)
        lam = sv**2 / n
        s2 = float(max(lam[q:].sum() / (dflat - q), 1e-8))
        W = vt[:q].T * np.sqrt(np.maximum(lam[:q] - s2, 1e-12))
        M = W.T @ W + s2 * np.eye(q)
        z = np.linalg.solve(M, W.T @ (y - mu).T).T  # posterior means (n, q)
        X = np.concatenate([c, np.ones((n, 1))], axis=1)
        A, ridge = ridge_fit(c, z, ridge, free=free_cols)  # (n_ctx + 1, q); leave-one-out lambda with "auto"
        res = z - X @ A
        S_res = res.T @ res / max(n - 1, 1) + s2 * np.linalg.inv(M)
        arrays = {"mu": mu, "W": W, "A": A, "S_res": S_res, "s2": np.array([s2]), "M": M}
        # The latent regression is gated like the VAE's trend (hil.skills.reactive.gated_trend).
        arrays.update(prefixed(trend_gate(c, float(ridge), free_cols), "gate"))
        return cls(codec, arrays, {"kind": cls.kind, "latent_dim": q, "ridge": float(ridge), "n_train": n})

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
        return self.arrays["mu"] + z @ self.arrays["W"].T + eps

    def reconstruct(self, trajs: ArrayLike, context: ArrayLike | None = None) -> Array:
        """Projection onto the principal subspace (posterior mean of z): the PPCA training fit."""
        x = check_trajs(trajs, self.codec.n_steps, self.codec.dim)
        rows = None if context is None else check_context(context, x.shape[0])
        y = self.codec.encode(x, rows).reshape(x.shape[0], -1)
        W, mu = self.arrays["W"], self.arrays["mu"]
        z = np.linalg.solve(self.arrays["M"], W.T @ (y - mu).T).T
        return self._out(mu + z @ W.T, rows)


class GMRTrajectory(_CodecModel):
    """GMM over ``(phase, context, state_t)`` per step; GMR predicts ``state_t`` given phase and context."""

    kind = "gmr"

    @classmethod
    def fit(
        cls,
        trajs: ArrayLike,
        context: ArrayLike | None = None,
        epochs: int = 100,
        seed: int = 0,
        *,
        n_components: int = 6,
        reg: float = 1e-4,
        start_cols: Sequence[int] | None = None,
        quat_slice: tuple[int, int] | None = None,
        context_stats: dict[str, ArrayLike] | None = None,
        mirror_dims: Sequence[int] | None = None,
        **_: Any,
    ) -> GMRTrajectory:
        """EM (``epochs`` iterations, k-means++ init) on ``gmr``'s GMM; ``reg`` is added to every
        covariance diagonal at each M step (``gmr``'s own EM has no such term and breaks down on
        primitives with a constant dimension, e.g. a tile at rest)."""
        codec, y, c = cls._prepare(trajs, context, start_cols, quat_slice, context_stats, mirror_dims)
        n = y.shape[0]
        s, d = codec.n_steps, codec.dim
        phase = np.linspace(0.0, 1.0, s)
        # Phase scaled to unit variance like the standardised features.
        ph = (phase - phase.mean()) / phase.std()
        X = np.concatenate(
            [np.repeat(ph[None, :, None], n, 0), np.repeat(c[:, None, :], s, 1), y.reshape(n, s, d)], axis=2
        ).reshape(n * s, -1)
        gmm = _fit_gmm(X, int(n_components), max(int(epochs), 1), float(reg), int(seed))
        cov = gmm.covariances
        arrays = {"priors": gmm.priors, "means": gmm.means, "covariances": cov, "phase": ph}
        return cls(
            codec,
            arrays,
            {
                "kind": cls.kind,
                "n_components": int(n_components),
                "reg": float(reg),
                "seed": int(seed),
                "n_train": n,
            },
        )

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
        from gmr import GMM

        idx = np.arange(1 + c.shape[1])
        base = self._gmm()
        out = []
        for row in self._inputs(c):
            cond = base.condition(idx, row)
            g = GMM(
                cond.n_components,
                priors=cond.priors,
                means=cond.means,
                covariances=cond.covariances,
                random_state=int(rng.integers(2**31 - 1)),
            )
            out.append(g.sample(n))
        return np.stack(out, axis=1).reshape(n, -1)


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


MODELS: dict[str, Any] = {
    "vae": ReactiveSkill,
    "mean": MeanTrajectory,
    "ppca": PPCATrajectory,
    "gmr": GMRTrajectory,
}


def model_class(kind: str) -> Any:
    """The registered model class for ``kind`` (as stored in a model's JSON config)."""
    try:
        return MODELS[kind]
    except KeyError:
        raise ValueError(f"unknown model kind {kind!r}; registered: {sorted(MODELS)}") from None
