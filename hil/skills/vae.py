"""Reactive skill: one conditional VAE per motion primitive (torch, CPU), registered as ``"vae"``.

A primitive's trajectory is a fixed-length array ``traj: (n_steps, dim)``; for the ceiling task
``dim = 7`` = position (m) + scalar-last quaternion ``(x, y, z, qx, qy, qz, qw)`` in the target cell
frame. The context ``(n_ctx,)`` holds the task parameters (tile side, m) and the object's state at the
primitive's start (its pose in the cell frame). The model is generic over ``dim`` and ``n_ctx`` (2-D
handwriting, 3-D positions, 7-D poses, with or without context).

Normalisation lives outside the network (:class:`hil.skills.codec.TrajectoryCodec`); the prior mean is
the closed-form context trend (:mod:`hil.skills.trend`) and the network (:class:`hil.skills.nets.CVAE`)
models the demos' variation about it. Generation decodes the prior mean ``z = 0``; sampling draws
``z`` from a seeded ``numpy.random.Generator``. Configured by :class:`hil.components.VAEConfig`.

Files: ``model.safetensors`` (float32/float64 arrays) + ``model.json`` (config); never pickle.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, ClassVar, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.components import CodecConfig, VAEConfig
from hil.skills.base import Stored, fit_config, register, stored_config
from hil.skills.codec import TrajectoryCodec, check_context, check_trajs, context_batch, position_rmse
from hil.skills.storage import prefixed, unprefixed
from hil.skills.trend import (
    POST_KEYS,
    aggregate_scale,
    gated_trend,
    group_scales,
    noise_scales,
    pool_groups,
    ridge_fit,
    stored_gate,
    stored_set,
    trend_draws,
    trend_gate,
    trend_posterior,
)

Array = NDArray[np.float64]
EpochHook = Callable[[int, dict[str, float]], None]


class ContextTrend(NamedTuple):
    """The closed-form context trend of a fit: slopes+intercept ``B (n_ctx + 1, n_steps * dim)`` in
    standardised space, the ridge lambda taken, its gate and posterior, the pooled group factors
    (all ``None`` / empty without a trend)."""

    B: Array | None
    lam: float | None
    gate: dict[str, Array] | None
    post: dict[str, Array] | None
    group_factors: list[float]


def fit_trend(
    codec: TrajectoryCodec,
    x: Array,
    context: ArrayLike | None,
    config: VAEConfig,
    free_cols: Sequence[int],
    pos_dims: int,
) -> ContextTrend:
    """The context trend of standardised ``x (n, n_steps, dim)`` (:func:`hil.skills.trend.ridge_fit`
    with ``config.ridge``, pooled, gated, with its posterior); the leave-one-out choices are made on
    the position error in metres (the per-step std undoes the scaling) and, for the pooling, on the
    orientation's too."""
    if config.ridge is None:
        return ContextTrend(None, None, None, None, [])
    n, s, d = x.shape
    w = np.zeros((s, d))
    w[:, :pos_dims] = codec.std[:, :pos_dims]
    c_std = codec.encode_context(context, n)
    y_std = codec.encode(x, context).reshape(n, s * d)
    trend, ridge = ridge_fit(c_std, y_std, config.ridge, w.reshape(-1), free_cols)
    group_factors: list[float] = []
    if config.pool:
        sets = [w.reshape(-1)]
        qs = codec.quat_slice
        if qs is not None:
            wq = np.zeros((s, d))
            wq[:, qs[0] : qs[1]] = codec.std[:, qs[0] : qs[1]]
            sets.append(wq.reshape(-1))
        trend, group_factors = pool_groups(c_std, y_std, trend, free_cols, sets)
    gate = trend_gate(c_std, float(ridge), free_cols)
    post = trend_posterior(c_std, y_std, trend, float(ridge), free_cols, w.reshape(-1))
    return ContextTrend(trend, float(ridge), gate, post, [float(f) for f in group_factors])


def _build_net(
    flat: int, n_ctx: int, latent: int, hidden: int, ctx_in_mlp: bool = False, centered: bool = True
) -> Any:
    from hil.skills.nets import CVAE

    return CVAE(flat, n_ctx, latent, hidden, ctx_in_mlp, centered)


@register
class ReactiveSkill(Stored):
    """Conditional VAE over one primitive's trajectories ``(n_steps, dim)`` given a context.

    Use :meth:`fit`, then :meth:`generate` (prior mean), :meth:`sample` (K draws), :meth:`reconstruct`
    (posterior mean, the paper's training error), :meth:`save` / :meth:`load`. ``config`` is the
    resolved :class:`VAEConfig` (``ridge`` the lambda taken, ``pos_dims`` the columns used);
    ``fitted`` what the fit found (shapes, seed, ``centered``, group factors, ``free_cols``).
    """

    kind: ClassVar[str] = "vae"
    config_class: ClassVar[type[VAEConfig]] = VAEConfig
    fitted_keys: ClassVar[tuple[str, ...]] = (
        "n_steps",
        "dim",
        "n_ctx",
        "seed",
        "n_train",
        "centered",
        "group_factors",
        "free_cols",
    )

    def __init__(
        self,
        codec: TrajectoryCodec,
        net: Any,
        config: VAEConfig,
        fitted: dict[str, Any],
        trend: Array | None = None,
        gate: dict[str, Array] | None = None,
        z_scale: Array | None = None,
        z_groups: tuple[Array, Array] | None = None,
        post: dict[str, Array] | None = None,
    ) -> None:
        self.codec = codec
        self.net = net
        self.config = config
        self.fitted = fitted
        self.trend = None if trend is None else np.array(trend, dtype=float)
        self.gate = None if gate is None else {k: np.array(v, dtype=float) for k, v in gate.items()}
        # Sampling draws z = z_scale @ eps, eps ~ N(0, I); None: the standard prior (z_scale = I).
        self.z_scale = None if z_scale is None else np.array(z_scale, dtype=float)
        # ... or, for a context whose group columns equal keys[g], z = scales[g] @ eps (group_scales).
        self.z_groups = None if z_groups is None else tuple(np.array(a, dtype=float) for a in z_groups)
        # The trend's posterior (trend_posterior) for predictive samples; None: models saved without it.
        self.post = None if post is None else {k: np.array(v, dtype=float) for k, v in post.items()}
        self.history: dict[str, list[float]] = {}
        self.train_time_s = 0.0  # wall time of the last fit (s); not saved

    def _trend(self, c_std: Array) -> Array:
        """Linear context trend ``(m, n_steps * dim)`` in standardised space (0 without one), gated
        to the training contexts' reach (:func:`gated_trend`)."""
        if self.trend is None:
            return np.zeros((c_std.shape[0], self.codec.n_steps * self.codec.dim))
        return gated_trend(c_std, self.trend, self.gate)

    def _targets(self, x: Array, context: ArrayLike | None) -> tuple[Any, Any]:
        """Network targets ``(n, n_steps * dim)`` (standardised, trend removed) and context ``(n, n_ctx)``."""
        import torch

        n = x.shape[0]
        c = self.codec.encode_context(context, n)
        y = self.codec.encode(x, context).reshape(n, -1) - self._trend(c)
        return torch.as_tensor(y, dtype=torch.float32), torch.as_tensor(c, dtype=torch.float32)

    # -- training ---------------------------------------------------------------------------
    @classmethod
    def fit(
        cls,
        trajs: ArrayLike,
        context: ArrayLike | None = None,
        config: VAEConfig | None = None,
        *,
        codec: CodecConfig | None = None,
        seed: int = 0,
        free_cols: Sequence[int] = (),
        context_stats: dict[str, ArrayLike] | None = None,
        val: tuple[ArrayLike, ArrayLike | None] | None = None,
        eval_epochs: Sequence[int] = (),
        on_epoch: EpochHook | None = None,
    ) -> ReactiveSkill:
        """Train on ``trajs (n_demos, n_steps, dim)`` and ``context (n_demos, n_ctx)`` or ``None``.

        ``config`` (:class:`VAEConfig`, default its defaults) sets the model; ``codec`` the
        representation (:class:`CodecConfig`); ``context_stats`` may come from the dataset's
        ``stats.json``. Full-batch AdamW when ``n_demos <= batch_size`` (minibatches otherwise),
        cosine-decayed learning rate, KL weight ``beta``. ``val`` (trajs, context) adds a per-epoch
        validation loss; ``eval_epochs`` records the reconstruction RMSE over ``pos_dims`` columns in
        ``history["train_rmse"]`` at those epochs; ``on_epoch(epoch, logs)`` is called after each.
        The ridge trend (:func:`fit_trend`) centres the decoder: the prior mean is that trend and the
        latent models the demos' variation around it; ``free_cols`` (group indicators, e.g. the
        demonstrated strategy) are not shrunk by the ridge but partially pooled (``pool``:
        groups that do not differ share the mean of all demos). ``ridge=None`` instead learns the
        context path and adds a ``mean_weight`` loss pulling the decoded prior mean to the data.
        ``sample_prior`` sets what :meth:`sample` draws ``z`` from: ``"aggregate"`` a Gaussian about
        the prior mean ``z = 0`` with the second moment of the training demos' posteriors
        (:func:`aggregate_scale`), per group of ``free_cols`` values where the group has two or more
        demos (:func:`group_scales`); ``"standard"`` ``N(0, I)``.
        Same ``seed`` -> identical weights and outputs (torch RNG forked, nothing global touched).
        """
        import torch

        cfg = fit_config(cls, config)
        x = check_trajs(trajs)
        n, s, d = x.shape
        rep = codec if codec is not None else CodecConfig()
        tc = TrajectoryCodec.fit_config(x, context, rep, context_stats)
        pos_dims = cfg.pos_dims if cfg.pos_dims is not None else (3 if rep.quat_slice is not None else d)
        trend = fit_trend(tc, x, context, cfg, free_cols, pos_dims)
        resolved = cfg.model_copy(update={"ridge": trend.lam, "pos_dims": int(pos_dims)})
        fitted = {
            "n_steps": s,
            "dim": d,
            "n_ctx": tc.n_ctx,
            "seed": int(seed),
            "group_factors": trend.group_factors,
            "centered": trend.B is not None,
            "n_train": int(n),
        }
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = _build_net(s * d, tc.n_ctx, cfg.latent_dim, cfg.hidden, cfg.ctx_in_mlp, trend.B is not None)
        skill = cls(tc, net, resolved, fitted, trend.B, trend.gate, post=trend.post)
        y, c = skill._train(x, context, seed, val, {int(e) for e in eval_epochs}, on_epoch)
        if cfg.sample_prior == "aggregate":
            skill._fit_sample_spread(y, c, context, free_cols)
        return skill

    def _fit_sample_spread(self, y: Any, c: Any, context: ArrayLike | None, free_cols: Sequence[int]) -> None:
        """The ``"aggregate"`` sample prior: the training demos' posterior spread, pooled and per group."""
        import torch

        with torch.no_grad():
            mu_t, logvar_t = self.net.encode(y, c)
        mu, logvar = mu_t.double().numpy(), logvar_t.double().numpy()
        self.z_scale = aggregate_scale(mu, logvar)
        if free_cols:
            self.z_groups = group_scales(check_context(context, y.shape[0]), free_cols, mu, logvar)
            self.fitted["free_cols"] = [int(f) for f in free_cols]

    def _loss(self, y: Any, c: Any, gen: Any | None) -> Any:
        import torch

        mu, logvar = self.net.encode(y, c)
        z = mu if gen is None else mu + torch.exp(0.5 * logvar) * torch.randn(mu.shape, generator=gen)
        recon = ((self.net.decode(z, c) - y) ** 2).sum(dim=1).mean()
        kl = (-0.5 * (1 + logvar - mu**2 - logvar.exp()).sum(dim=1)).mean()
        loss = recon + self.config.beta * kl
        if self.config.mean_weight > 0 and not self.fitted["centered"]:
            # The prior mean (z = 0) must decode to the conditional mean E[y | c]: generation uses it.
            prior = self.net.decode(torch.zeros_like(mu), c)
            loss = loss + self.config.mean_weight * ((prior - y) ** 2).sum(dim=1).mean()
        # Scaled per element so the learning rate does not depend on the trajectory size.
        return loss / y.shape[1]

    def _epoch(self, y: Any, c: Any, gen: Any, opt: Any) -> float:
        """One pass over the demos (shuffled minibatches when they exceed ``batch_size``); mean loss."""
        import torch

        n: int = y.shape[0]
        bs = self.config.batch_size
        self.net.train()
        order = torch.randperm(n, generator=gen) if n > bs else torch.arange(n)
        total = 0.0
        for i in range(0, n, bs):
            idx = order[i : i + bs]
            loss = self._loss(y[idx], c[idx], gen)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        return total / n

    def _train(
        self,
        x: Array,
        context: ArrayLike | None,
        seed: int,
        val: tuple[ArrayLike, ArrayLike | None] | None,
        eval_epochs: set[int],
        on_epoch: EpochHook | None,
    ) -> tuple[Any, Any]:
        """Train the network on ``x (n, n_steps, dim)`` for ``config.epochs`` (minibatch order and the
        reparametrisation noise drawn from a generator seeded with ``seed + 1``); returns the
        network's targets and contexts (:meth:`_targets`)."""
        import torch

        cfg = self.config
        y, c = self._targets(x, context)
        gen = torch.Generator().manual_seed(seed + 1)
        val_t = self._targets(check_trajs(val[0], *x.shape[1:]), val[1]) if val is not None else None
        opt = torch.optim.AdamW(self.net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, foreach=True)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(
            opt, T_max=max(cfg.epochs, 1), eta_min=0.05 * cfg.lr
        )
        hist: dict[str, list[float]] = {"loss": [], "val_loss": [], "train_rmse": [], "rmse_epoch": []}
        t0 = time.perf_counter()
        for epoch in range(1, cfg.epochs + 1):
            logs = {"loss": self._epoch(y, c, gen, opt)}
            sched.step()
            hist["loss"].append(logs["loss"])
            if val_t is not None:
                with torch.no_grad():
                    logs["val_loss"] = float(self._loss(val_t[0], val_t[1], None))
                hist["val_loss"].append(logs["val_loss"])
            if epoch in eval_epochs:
                logs["train_rmse"] = position_rmse(self.reconstruct(x, context), x, int(cfg.pos_dims or 0))
                hist["train_rmse"].append(logs["train_rmse"])
                hist["rmse_epoch"].append(float(epoch))
            if on_epoch is not None:
                on_epoch(epoch, logs)
        self.net.eval()
        # A run fact, not part of the model: kept off the config, which is saved (policy bytes must
        # not depend on how fast the machine was).
        self.train_time_s = time.perf_counter() - t0
        self.history = hist
        return y, c

    # -- inference --------------------------------------------------------------------------
    def _decode(self, z: Array, context: Array | None, rng: np.random.Generator | None = None) -> Array:
        """Decode latents ``z (m, latent)``; with ``rng``, each row's trend is one draw of the trend's
        posterior (:func:`trend_draws`), not its estimate, and the row's deviation from the trend
        estimate is scaled by one draw of the noise's (:func:`noise_scales`)."""
        import torch

        m = z.shape[0]
        c_std = self.codec.encode_context(context, m)
        c = torch.as_tensor(c_std, dtype=torch.float32)
        with torch.no_grad():
            y = self.net.decode(torch.as_tensor(z, dtype=torch.float32), c).double().numpy()
        if rng is not None and self.post is not None:
            y = noise_scales(self.post, m, rng)[:, None] * (y + trend_draws(c_std, self.post, rng, self.gate))
        y = y + self._trend(c_std)
        return self.codec.decode(y.reshape(m, self.codec.n_steps, self.codec.dim), context)

    def generate(self, context: ArrayLike | None = None) -> Array:
        """Prior-mean trajectory: ``(n_steps, dim)``, or ``(m, n_steps, dim)`` for context ``(m, n_ctx)``."""
        rows, batched = context_batch(context)
        m = 1 if rows is None else rows.shape[0]
        out = self._decode(np.zeros((m, self.config.latent_dim)), rows)
        return out if batched else out[0]

    @property
    def predictive(self) -> bool:
        """Whether :meth:`sample` can draw the trend's own error too (``predictive=True``)."""
        return self.post is not None

    def sample(
        self, context: ArrayLike | None = None, n: int = 16, seed: int | None = 0, predictive: bool = False
    ) -> Array:
        """``n`` draws of ``z`` (see ``sample_prior`` in :meth:`fit`) decoded: ``(n, n_steps, dim)``;
        ``(m, n, n_steps, dim)`` for context ``(m, n_ctx)``. They vary about the trend as the demos
        did. ``predictive``: each on a draw of the trend's own error too (:func:`trend_posterior`),
        so they vary as a new demonstration at that context may (more, away from the demonstrated
        contexts); the same ``z`` as without. A model without a trend posterior ignores it."""
        rng = np.random.default_rng(seed)
        rows, batched = context_batch(context)
        m = 1 if rows is None else rows.shape[0]
        z = rng.standard_normal((m * n, self.config.latent_dim))
        z = np.einsum("mij,mnj->mni", self._z_scales(rows, m), z.reshape(m, n, -1)).reshape(m * n, -1)
        ctx = None if rows is None else np.repeat(rows, n, axis=0)
        out = self._decode(z, ctx, rng if predictive else None)
        out = out.reshape(m, n, self.codec.n_steps, self.codec.dim)
        return out if batched else out[0]

    def _z_scales(self, rows: Array | None, m: int) -> Array:
        """Per context row, the ``(latent, latent)`` factor its samples' ``z`` is drawn with."""
        latent = self.config.latent_dim
        pooled = np.eye(latent) if self.z_scale is None else self.z_scale
        out = np.repeat(pooled[None], m, axis=0)
        if self.z_groups is not None and rows is not None and len(self.z_groups[0]):
            keys, scales = self.z_groups
            vals = check_context(rows, m, self.codec.n_ctx)[:, self.fitted["free_cols"]]
            for i, v in enumerate(vals):
                hit = np.flatnonzero(np.all(np.isclose(keys, v), axis=1))
                if hit.size:
                    out[i] = scales[hit[0]]
        return out

    def reconstruct(self, trajs: ArrayLike, context: ArrayLike | None = None) -> Array:
        """Posterior-mean reconstruction ``(n, n_steps, dim)`` of ``trajs (n, n_steps, dim)``."""
        import torch

        x = check_trajs(trajs, self.codec.n_steps, self.codec.dim)
        n = x.shape[0]
        y, c = self._targets(x, context)
        with torch.no_grad():
            mu, _ = self.net.encode(y, c)
        return self._decode(mu.double().numpy(), None if context is None else check_context(context, n))

    # -- storage ----------------------------------------------------------------------------
    def state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """All arrays (network weights as float32, codec stats) and the JSON config:
        ``{**config.model_dump(), **fitted, "codec": codec config}``."""
        tensors, codec_cfg = self.codec.state()
        out = prefixed(tensors, "codec")
        for k, v in self.net.state_dict().items():
            out[f"net.{k}"] = v.detach().cpu().numpy().copy()
        if self.trend is not None:
            out["trend"] = self.trend
        if self.gate is not None:
            out.update(prefixed(self.gate, "gate"))
        if self.z_scale is not None:
            out["z_scale"] = self.z_scale
        if self.z_groups is not None:
            out["z_group_keys"], out["z_group_scales"] = self.z_groups
        if self.post is not None:
            out.update(prefixed(self.post, "post"))
        return out, {**self.config.model_dump(), **self.fitted, "codec": codec_cfg}

    @classmethod
    def from_state(cls, tensors: dict[str, np.ndarray], config: dict[str, Any]) -> ReactiveSkill:
        """Rebuild from what :meth:`state` returned (inverse of it); the config part validated
        through :class:`VAEConfig` (a :class:`ValueError` naming a bad field)."""
        import torch

        cfg, fitted = stored_config(
            cls, config, skip=("codec",), required=("n_steps", "dim", "n_ctx", "centered", "codec")
        )
        codec = TrajectoryCodec.from_state(unprefixed(tensors, "codec"), config["codec"])
        net = _build_net(
            fitted["n_steps"] * fitted["dim"],
            fitted["n_ctx"],
            cfg.latent_dim,
            cfg.hidden,
            cfg.ctx_in_mlp,
            fitted["centered"],
        )
        weights = {k: torch.from_numpy(np.array(v)) for k, v in unprefixed(tensors, "net").items()}
        net.load_state_dict(weights, strict=True)
        net.eval()
        groups = (tensors["z_group_keys"], tensors["z_group_scales"]) if "z_group_scales" in tensors else None
        keys = POST_KEYS if "post.dof" in tensors else tuple(k for k in POST_KEYS if k != "dof")
        post = stored_set(tensors, "post", keys, "trend posterior")
        return cls(
            codec,
            net,
            cfg,
            fitted,
            tensors.get("trend"),
            stored_gate(tensors),
            tensors.get("z_scale"),
            groups,
            post,
        )
