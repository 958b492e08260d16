"""Reactive skill: one conditional VAE per motion primitive (torch, CPU).

A primitive's trajectory is a fixed-length array ``traj: (n_steps, dim)``; for the ceiling task
``dim = 7`` = position (m) + scalar-last quaternion ``(x, y, z, qx, qy, qz, qw)`` in the target cell
frame. The context ``(n_ctx,)`` holds the task parameters (tile side, m) and the object's state at the
primitive's start (its pose in the cell frame). The model is generic over ``dim`` and ``n_ctx`` (2-D
handwriting, 3-D positions, 7-D poses, with or without context).

Normalisation lives outside the network (:class:`TrajectoryCodec`): optionally the trajectory is
expressed relative to its start state (taken from context columns ``start_cols``), then standardised
per (step, dim) with stats stored with the model. Generation decodes the prior mean ``z = 0``;
sampling draws ``z ~ N(0, I)`` from a seeded ``numpy.random.Generator``.

Files: ``model.safetensors`` (float32/float64 arrays) + ``model.json`` (config); never pickle.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.geometry import normalize_quat

Array = NDArray[np.float64]

MODEL_FILE = "model.safetensors"
CONFIG_FILE = "model.json"


# ----------------------------------------------------------------------------------------------
# Storage helpers shared by every model: safetensors for arrays, JSON for config.
# ----------------------------------------------------------------------------------------------


def save_state(directory: str | Path, tensors: dict[str, np.ndarray], config: dict[str, Any]) -> None:
    """Write ``model.safetensors`` + ``model.json`` into ``directory`` (created if needed)."""
    from safetensors.numpy import save_file

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, str(d / MODEL_FILE))
    (d / CONFIG_FILE).write_text(json.dumps(config, indent=1, sort_keys=True))


def load_state(directory: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read what :func:`save_state` wrote; clear errors naming the missing or bad file."""
    from safetensors.numpy import load_file

    d = Path(directory)
    for name in (MODEL_FILE, CONFIG_FILE):
        if not (d / name).is_file():
            raise FileNotFoundError(f"{d / name}: missing model file")
    try:
        config = json.loads((d / CONFIG_FILE).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{d / CONFIG_FILE}: not valid JSON: {e}") from None
    return load_file(str(d / MODEL_FILE)), config


def prefixed(tensors: dict[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    """``{"w": a}`` -> ``{"<prefix>.w": a}`` (to pack several models into one safetensors file)."""
    return {f"{prefix}.{k}": v for k, v in tensors.items()}


def unprefixed(tensors: dict[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    """Inverse of :func:`prefixed`: the entries under ``prefix.``, prefix stripped."""
    p = prefix + "."
    return {k[len(p) :]: v for k, v in tensors.items() if k.startswith(p)}


def position_rmse(pred: ArrayLike, true: ArrayLike, dims: int = 3) -> float:
    """RMSE (m) of the Euclidean position error over all steps: arrays ``(..., n_steps, dim)``.

    ``sqrt(mean ||p_pred - p_true||^2)`` over the first ``dims`` columns.
    """
    a = np.asarray(pred, dtype=float)[..., :dims]
    b = np.asarray(true, dtype=float)[..., :dims]
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1))))


# ----------------------------------------------------------------------------------------------
# Normalisation outside the network.
# ----------------------------------------------------------------------------------------------


class TrajectoryCodec:
    """Maps trajectories ``(n, n_steps, dim)`` to standardised network targets and back.

    - ``start_cols``: context columns holding the start values of trajectory dims ``0..k-1``; the
      trajectory is represented relative to an anchor on that start, so a skill generalises to new
      start states: ``rel[t, d] = x[t, d] - anchor[t, d] * x0[d]`` with ``anchor (n_steps, k)``:

      - ``"start"``: all ones, the whole move relative to its start (e.g. a lift);
      - ``"blend"``: fades from 1 to 0, starts at the start and ends in absolute cell coordinates
        (e.g. a lower onto the flanges: every demo ends at the cell);
      - ``"goal"``: like blend with the demos' own progress profile: ``1 - phi[t, d]``, ``phi`` the
        fitted fraction of the way from the start to the end at step ``t`` (see
        :func:`anchor_weights`): the trajectory relative to the path from its start to a learned end,
        which it reaches whatever the start;
      - ``"scale"``: per step and dim the ratio of ``x[t, d]`` to ``x0[d]`` fitted over the demos (see
        :func:`anchor_weights`): goal-aware where the path is a scaled image of its start about the
        cell centre (an insert ends mirrored through the opening from where it starts, whichever
        corner the demonstrator chose), so extrapolation in the start state stays linear and bounded;
      - ``"auto"`` (default) picks, per dim, whichever of the three predicts held-out demos best by
        exact leave-one-out over the training demos (the frame in which demonstrations agree, as
        task-parameterised models pick it; decided on the training data only).
    - ``mirror`` (chosen in :meth:`fit` among ``mirror_dims``): dims along which the task is mirror
      symmetric (the cell's x and y: a square tile in a square opening) and each demo is mapped into
      the frame where its start is on the positive side, before anything else (the quaternion
      follows the reflection, see :func:`mirror_signs`); the demonstrator's choice of corner for an
      insert is then one mode, not four, and every demo informs it. Chosen per dim by leave-one-out;
      a dim along which every training start is on one side is mirrored (the training data are the
      same either way, and a start on the other side is then read by the task's symmetry).
    - Standardisation per (step, dim): ``y = (rel - mean[s, d]) / std[s, d]``; std is floored at a
      tenth of the dim's typical spread (and 1e-9) so steps with no variation (e.g. the start of a
      relative trajectory) do not blow up.
    - ``quat_slice``: columns holding a scalar-last quaternion, renormalised on decode.
    - Context is standardised per column (floored std), or left empty when there is no context.
      :meth:`encode_context` clamps it to the training range ``[ctx_lo, ctx_hi]`` first: what a model
      learns from the context is not extrapolated beyond the demonstrated contexts (the start-state
      anchor above still follows any start exactly).
    """

    def __init__(
        self,
        mean: Array,
        std: Array,
        ctx_mean: Array,
        ctx_std: Array,
        start_cols: Sequence[int] = (),
        quat_slice: tuple[int, int] | None = None,
        anchor: ArrayLike | None = None,
        ctx_lo: ArrayLike | None = None,
        ctx_hi: ArrayLike | None = None,
        mirror: Sequence[int] = (),
    ) -> None:
        self.mean = np.array(mean, dtype=float)
        self.std = np.array(std, dtype=float)
        self.ctx_mean = np.array(ctx_mean, dtype=float)
        self.ctx_std = np.array(ctx_std, dtype=float)
        self.start_cols = [int(c) for c in start_cols]
        self.quat_slice = None if quat_slice is None else (int(quat_slice[0]), int(quat_slice[1]))
        k, s = len(self.start_cols), self.mean.shape[0]
        a = np.ones(s) if anchor is None else np.array(anchor, dtype=float)
        # A per-step anchor (n_steps,) (models saved before per-dim anchors) applies to every dim.
        self.anchor = np.repeat(a[:, None], k, axis=1) if a.ndim == 1 else a
        if self.anchor.shape != (s, k):
            raise ValueError(f"anchor shape {self.anchor.shape} != (n_steps={s}, len(start_cols)={k})")
        n_ctx = self.ctx_mean.shape[0]
        self.ctx_lo = np.full(n_ctx, -np.inf) if ctx_lo is None else np.array(ctx_lo, dtype=float)
        self.ctx_hi = np.full(n_ctx, np.inf) if ctx_hi is None else np.array(ctx_hi, dtype=float)
        self.mirror = [int(d) for d in mirror]
        if any(not 0 <= d < k for d in self.mirror):
            raise ValueError(f"mirror dims {self.mirror} must have a start column (dims 0..{k - 1})")

    @property
    def n_steps(self) -> int:
        """Steps per trajectory."""
        return int(self.mean.shape[0])

    @property
    def dim(self) -> int:
        """Values per step (e.g. 7 for a pose)."""
        return int(self.mean.shape[1])

    @property
    def n_ctx(self) -> int:
        """Context columns (0 without context)."""
        return int(self.ctx_mean.shape[0])

    @classmethod
    def fit(
        cls,
        trajs: ArrayLike,
        context: ArrayLike | None = None,
        start_cols: Sequence[int] | None = None,
        quat_slice: tuple[int, int] | None = None,
        context_stats: dict[str, ArrayLike] | None = None,
        anchor: str = "auto",
        mirror_dims: Sequence[int] | None = None,
    ) -> TrajectoryCodec:
        """Stats from ``trajs (n, n_steps, dim)`` and ``context (n, n_ctx)``; context stats may come
        from the dataset's ``stats.json`` (``{"mean": (n_ctx,), "std": (n_ctx,)}``).

        ``mirror_dims``: trajectory dims along which the task is mirror-symmetric (the cell's x and
        y); each is canonicalised by the sign of its start where that predicts held-out demos better
        (leave-one-out), see the class docstring."""
        x = check_trajs(trajs)
        c = check_context(context, x.shape[0])
        start_cols = list(start_cols or [])
        if start_cols and c.shape[1] == 0:
            raise ValueError("start_cols given but there is no context to take the start state from")
        if len(start_cols) > x.shape[2] or any(not 0 <= i < c.shape[1] for i in start_cols):
            raise ValueError(f"start_cols {start_cols} do not fit dim={x.shape[2]}, n_ctx={c.shape[1]}")
        if anchor != "auto" and anchor not in ANCHORS:
            raise ValueError(f"anchor must be 'auto' or one of {ANCHORS}, got {anchor!r}")
        n, s, d = x.shape
        k = len(start_cols)
        cand = sorted({int(i) for i in (mirror_dims or [])})
        if any(not 0 <= i < k for i in cand):
            raise ValueError(f"mirror_dims {cand} must have a start column (dims 0..{k - 1})")
        A = np.ones((s, k))
        mirror: list[int] = []
        if k:

            def choose(mir: list[int]) -> tuple[Array, Array]:
                """Anchor (s, k) and its per-demo leave-one-out error (n, k) with dims ``mir`` mirrored."""
                sg = mirror_signs(c[:, start_cols], mir, d, quat_slice)
                xm, x0 = x[..., :k] * sg[:, None, :k], c[:, start_cols] * sg[:, :k]
                names = ANCHORS if anchor == "auto" else (anchor,)
                err = np.stack([loo_anchor_error(a, xm, x0) for a in names])  # (names, n, k)
                best = np.argmin(err.sum(axis=1), axis=0)  # per dim (k,)
                # One-standard-error rule: the simplest anchor within a standard error of the best.
                for j in range(k):
                    for b in range(best[j]):
                        diff = err[b, :, j] - err[best[j], :, j]
                        if n > 2 and diff.mean() <= diff.std(ddof=1) / np.sqrt(n):
                            best[j] = b
                            break
                full = [anchor_weights(a, xm, x0) for a in names]
                A = np.stack([full[b][:, j] for j, b in enumerate(best)], axis=1)
                return A, err[best, :, np.arange(k)].T

            if n >= 2:
                A, err = choose([])
                if cand:
                    _, err_m = choose(cand)
                    # A dim's own error does not depend on the other dims' mirroring. Mirror only
                    # where it helps by more than a standard error of the paired per-demo gains
                    # (the one-standard-error rule: a handful of demos cannot justify less).
                    gain = err - err_m
                    se = gain.std(axis=0, ddof=1) / np.sqrt(n) if n > 1 else np.zeros(k)
                    mirror = [i for i in cand if gain[:, i].mean() > se[i]]
                    # Where every training start is on one side, mirroring leaves the training
                    # data as it is (one global reflection: no gain to measure) and decides only
                    # how a start on the other side is read; the task's symmetry then decides it.
                    # (A start that is always exactly on the plane says nothing of a side.)
                    x0c = c[:, start_cols]
                    one_side = (np.all(x0c >= 0, axis=0) | np.all(x0c < 0, axis=0)) & np.any(x0c != 0, axis=0)
                    mirror = sorted({*mirror, *(i for i in cand if one_side[i])})
                    if mirror:
                        A, _ = choose(mirror)
            elif anchor != "auto":
                A = anchor_weights(anchor, x[..., :k], c[:, start_cols])
        probe = cls(
            np.zeros(x.shape[1:]),
            np.ones(x.shape[1:]),
            np.zeros(c.shape[1]),
            np.ones(c.shape[1]),
            start_cols,
            quat_slice,
            A,
            mirror=mirror,
        )
        rel = probe._relative(x, c)
        mean = rel.mean(axis=0)
        std = rel.std(axis=0)
        typical = np.sqrt(np.mean(std**2, axis=0, keepdims=True))
        std = np.maximum(std, np.maximum(0.1 * typical, 1e-9))
        if context_stats is not None:
            ctx_mean = np.asarray(context_stats["mean"], dtype=float).reshape(-1)
            ctx_std = np.asarray(context_stats["std"], dtype=float).reshape(-1)
            if ctx_mean.shape != (c.shape[1],) or ctx_std.shape != (c.shape[1],):
                raise ValueError(f"context_stats shapes {ctx_mean.shape}/{ctx_std.shape} != ({c.shape[1]},)")
        cm = probe._mirror_context(c)  # the context in the canonical (mirrored) frame
        if context_stats is None:
            ctx_mean = cm.mean(axis=0) if c.shape[0] else np.zeros(c.shape[1])
            ctx_std = cm.std(axis=0) if c.shape[0] else np.ones(c.shape[1])
        ctx_std = np.maximum(ctx_std, 1e-6)
        lo, hi = (cm.min(axis=0), cm.max(axis=0)) if c.shape[0] else (None, None)
        return cls(mean, std, ctx_mean, ctx_std, start_cols, quat_slice, A, lo, hi, mirror)

    def _start(self, c: Array) -> Array:
        return c[:, self.start_cols][:, None, :]

    def _signs(self, c: Array) -> Array:
        """Per-demo mirror signs ``(n, dim)`` of the trajectory dims (all ones without mirroring)."""
        if not self.mirror:
            return np.ones((c.shape[0], self.dim))
        return mirror_signs(c[:, self.start_cols], self.mirror, self.dim, self.quat_slice)

    def _mirror_context(self, c: Array) -> Array:
        """Context with its start columns in the canonical (mirrored) frame."""
        if not self.mirror:
            return c
        out = c.copy()
        k = len(self.start_cols)
        out[:, self.start_cols] *= self._signs(c)[:, :k]
        return out

    def _relative(self, x: Array, c: Array) -> Array:
        rel = x * self._signs(c)[:, None, :]
        if self.start_cols:
            k = len(self.start_cols)
            rel[..., :k] -= self.anchor[None] * self._start(self._mirror_context(c))
        return rel

    def encode(self, trajs: ArrayLike, context: ArrayLike | None) -> Array:
        """Standardised targets ``(n, n_steps, dim)``."""
        x = check_trajs(trajs, self.n_steps, self.dim)
        c = check_context(context, x.shape[0], self.n_ctx)
        return (self._relative(x, c) - self.mean) / self.std

    def decode(self, y: ArrayLike, context: ArrayLike | None) -> Array:
        """Trajectories ``(n, n_steps, dim)`` from standardised ``y (n, n_steps, dim)``."""
        y = np.asarray(y, dtype=float)
        c = check_context(context, y.shape[0], self.n_ctx)
        x = y * self.std + self.mean
        if self.start_cols:
            k = len(self.start_cols)
            x[..., :k] += self.anchor[None] * self._start(self._mirror_context(c))
        x = x * self._signs(c)[:, None, :]  # signs are their own inverse
        if self.quat_slice is not None:
            a, b = self.quat_slice
            x[..., a:b] = normalize_quat(x[..., a:b])
        return x

    def encode_context(self, context: ArrayLike | None, n: int) -> Array:
        """Standardised context ``(n, n_ctx)`` (``(n, 0)`` without context), clamped to the training
        range first (see the class docstring)."""
        c = self._mirror_context(check_context(context, n, self.n_ctx))
        return (np.clip(c, self.ctx_lo, self.ctx_hi) - self.ctx_mean) / self.ctx_std

    def state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Arrays and JSON config to store the model (no pickle)."""
        tensors = {
            "mean": self.mean,
            "std": self.std,
            "ctx_mean": self.ctx_mean,
            "ctx_std": self.ctx_std,
            "anchor": self.anchor,
            "ctx_lo": self.ctx_lo,
            "ctx_hi": self.ctx_hi,
        }
        config = {"start_cols": self.start_cols, "quat_slice": self.quat_slice, "mirror": self.mirror}
        return tensors, config

    @classmethod
    def from_state(cls, tensors: dict[str, np.ndarray], config: dict[str, Any]) -> TrajectoryCodec:
        """Rebuild from what :meth:`state` returned (inverse of it)."""
        qs = config.get("quat_slice")
        return cls(
            tensors["mean"],
            tensors["std"],
            tensors["ctx_mean"],
            tensors["ctx_std"],
            config.get("start_cols", []),
            None if qs is None else (int(qs[0]), int(qs[1])),
            tensors.get("anchor"),
            tensors.get("ctx_lo"),
            tensors.get("ctx_hi"),
            config.get("mirror", []),
        )


# ----------------------------------------------------------------------------------------------
# Start-state anchors (see TrajectoryCodec).
# ----------------------------------------------------------------------------------------------

ANCHORS = ("start", "blend", "goal", "scale")  # simplest first (see TrajectoryCodec.fit)
SLOPE_MAX = 3.0  # bound on a fitted anchor slope: extrapolation in the start state stays bounded


def anchor_weights(kind: str, x: Array, x0: Array) -> Array:
    """Anchor ``(n_steps, k)`` of ``kind`` for trajectory dims ``x (n, n_steps, k)`` with starts ``x0 (n, k)``.

    ``"scale"``: per (step, dim) the least-squares ratio of ``x[:, t, d]`` to ``x0[:, d]`` (a slope
    through the frame's origin, the cell centre: a move mirrored or shrunk through it, as an insert
    or a level is; a handful of starts on one side of the centre could not pin down a free slope and
    intercept), ridge-shrunk towards 1 by a millionth of the dims' mean ``sum(x0**2)`` (a dim whose
    start is always zero keeps moving with its start) and clipped to +-:data:`SLOPE_MAX`. The first
    step's ratio is 1 when the trajectory starts at its start state.
    """
    _, s, k = x.shape
    if kind == "start":
        return np.ones((s, k))
    if kind == "blend":
        return np.repeat(np.linspace(1.0, 0.0, s)[:, None], k, axis=1)
    if kind == "goal":
        # Progress phi_t of each demo from its start towards its own end, fitted over the demos
        # (least squares through the origin); the anchor 1 - phi_t ends at 0: the path from the start
        # to the learned (mean) end, whatever the start.
        d_end = x[:, -1:, :] - x0[:, None, :]
        num = np.sum((x - x0[:, None, :]) * d_end, axis=0)
        den = np.sum(d_end**2, axis=0)
        phi = np.where(den > 1e-18, num / np.maximum(den, 1e-18), np.linspace(0.0, 1.0, s)[:, None])
        return np.clip(1.0 - phi, -SLOPE_MAX, SLOPE_MAX)
    if kind != "scale":
        raise ValueError(f"unknown anchor {kind!r}; expected one of {ANCHORS}")
    sxx = np.sum(x0**2, axis=0)  # (k,)
    lam = 1e-6 * float(np.mean(sxx)) + 1e-12
    a = (np.einsum("nk,ntk->tk", x0, x) + lam) / (sxx + lam)
    return np.clip(a, -SLOPE_MAX, SLOPE_MAX)


def mirror_signs(
    x0: Array, mirror: Sequence[int], dim: int, quat_slice: tuple[int, int] | None = None
) -> Array:
    """Signs ``(n, dim)`` mapping each demo into the canonical frame where its start ``x0 (n, k)`` is
    non-negative along the ``mirror`` dims: ``x_canonical = signs * x`` (and back, signs being +-1).

    With a pose (position in dims 0..2, quaternion in ``quat_slice`` = (3, 7)) the reflection
    ``M = diag(m0, m1, m2)`` turns a rotation ``R`` into ``M R M``, whose quaternion vector part is
    ``det(M) * M * v`` (the scalar part unchanged), so the quaternion columns get those signs.
    """
    n = x0.shape[0]
    sg = np.ones((n, dim))
    for d in mirror:
        sg[:, d] = np.where(x0[:, d] < 0.0, -1.0, 1.0)
    if mirror and quat_slice is not None and tuple(quat_slice) == (3, 7) and dim >= 7:
        m = sg[:, :3]
        det = np.prod(m, axis=1, keepdims=True)
        sg[:, 3:6] = det * m
    return sg


def loo_anchor_error(kind: str, x: Array, x0: Array) -> Array:
    """Leave-one-out squared error ``(n, k)`` per demo and dim of predicting a demo ``x (n, n_steps, k)``
    from its start ``x0 (n, k)`` as ``anchor * x0 + mean offset``, both fitted on the other demos."""
    n = x.shape[0]
    err = np.zeros((n, x.shape[2]))
    for i in range(n):
        tr = np.arange(n) != i
        a = anchor_weights(kind, x[tr], x0[tr])
        off = (x[tr] - a[None] * x0[tr, None, :]).mean(axis=0)
        pred = a * x0[i][None, :] + off
        err[i] = np.sum((pred - x[i]) ** 2, axis=0)
    return err


def check_trajs(trajs: ArrayLike, n_steps: int | None = None, dim: int | None = None) -> Array:
    """``trajs`` as a finite float array ``(n, n_steps, dim)``; a clear error otherwise."""
    x = np.asarray(trajs, dtype=float)
    if x.ndim != 3:
        raise ValueError(f"trajs must have shape (n_demos, n_steps, dim), got {x.shape}")
    if n_steps is not None and x.shape[1:] != (n_steps, dim):
        raise ValueError(f"trajs must have shape (n, {n_steps}, {dim}), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("trajs contain NaN or inf")
    return x


def check_context(context: ArrayLike | None, n: int, n_ctx: int | None = None) -> Array:
    """``context`` as ``(n, n_ctx)``: ``None`` -> ``(n, 0)``; a single ``(n_ctx,)`` row is broadcast."""
    if context is None:
        if n_ctx:
            raise ValueError(f"this model needs a context of {n_ctx} values")
        return np.zeros((n, 0))
    c = np.asarray(context, dtype=float)
    if c.ndim == 1:
        c = np.broadcast_to(c, (n, c.shape[0])).copy()
    if c.ndim != 2 or c.shape[0] != n:
        raise ValueError(f"context must have shape ({n}, n_ctx), got {c.shape}")
    if n_ctx is not None and c.shape[1] != n_ctx:
        raise ValueError(f"context must have {n_ctx} columns, got {c.shape[1]}")
    if not np.all(np.isfinite(c)):
        raise ValueError("context contains NaN or inf")
    return c


# Up to 1e6: in effect the intercept alone (the mean), which leave-one-out picks when the context
# cannot be trusted (a handful of demos).
RIDGE_GRID = tuple(10.0**k for k in range(-5, 7))


def ridge_system(c: Array, lam: float, free: Sequence[int] = ()) -> tuple[Array, Array]:
    """The design ``X = [c, 1] (n, n_ctx + 1)`` and normal matrix ``A = X^T X + penalty`` of the ridge
    trend of :func:`ridge_fit` for ``lambda = lam``: ``lam * n`` on the slopes, none on the
    intercept, a fixed ``1e-6 * n`` on the ``free`` columns."""
    n = c.shape[0]
    X = np.concatenate([c, np.ones((n, 1))], axis=1)
    pen = np.eye(X.shape[1])
    pen[-1, -1] = 0.0
    fixed = np.zeros(X.shape[1])  # the free columns' own small penalty, whatever lambda
    for j in free:
        pen[int(j), int(j)] = 0.0
        fixed[int(j)] = 1e-6
    return X, X.T @ X + float(lam) * n * pen + n * np.diag(fixed) + 1e-12 * np.eye(X.shape[1])


def ridge_fit(
    c: Array, y: Array, ridge: float | str, weights: Array | None = None, free: Sequence[int] = ()
) -> tuple[Array, float]:
    """Ridge regression ``y ~ [c, 1] @ B``: ``c (n, n_ctx)``, ``y (n, k)`` -> ``(B (n_ctx + 1, k), lambda)``.

    Penalty ``lambda * n`` on the slopes (not the intercept): few demos, many context columns.
    ``ridge="auto"`` picks lambda from :data:`RIDGE_GRID` by exact leave-one-out error (closed form,
    residuals scaled by ``weights (k,)``, e.g. the per-step std so the choice is made in metres),
    with the one-standard-error rule: the largest lambda whose leave-one-out error exceeds the
    minimum by less than a standard error of the paired per-demo differences (a context trend that
    a handful of demos supports only by chance is not taken).
    ``free`` context columns are group indicators (e.g. the demonstrated strategy's one-hot): like
    the intercept they are (almost) not shrunk, whatever lambda (a fixed 1e-6 * n resolves their
    collinearity with the intercept).
    """
    n = c.shape[0]
    X = ridge_system(c, 0.0, free)[0]

    def solve(lam: float) -> tuple[Array, Array]:
        """Slopes+intercept ``(n_ctx + 1, k)`` and the hat-matrix factor for lambda."""
        A = ridge_system(c, lam, free)[1]
        return np.linalg.solve(A, X.T @ y), np.linalg.solve(A, X.T)

    if ridge != "auto":
        return solve(float(ridge))[0], float(ridge)
    w = np.ones(y.shape[1]) if weights is None else np.asarray(weights, dtype=float)
    errs = []  # per lambda: per-demo leave-one-out squared error (n,)
    for lam in RIDGE_GRID:
        B, P = solve(lam)
        h = np.einsum("ij,ji->i", X, P)  # leverages
        loo = (y - X @ B) / np.maximum(1.0 - h, 1e-9)[:, None]
        errs.append(np.sum((loo * w) ** 2, axis=1))
    e = np.array(errs)
    best = int(np.argmin(e.sum(axis=1)))
    if n >= 3:
        for j in range(len(RIDGE_GRID) - 1, best, -1):
            diff = e[j] - e[best]
            if diff.mean() <= diff.std(ddof=1) / np.sqrt(n):
                best = j
                break
    return solve(RIDGE_GRID[best])[0], RIDGE_GRID[best]


def group_members(c: Array, free: Sequence[int]) -> tuple[Array, Array, Array, Array]:
    """For the group indicator columns ``free`` of standardised contexts ``c (n, n_ctx)``: each
    column's low and high value (indicator off / on), its member count (rows on), and whether the
    group is seen (has members and the column varies)."""
    x = c[:, list(free)]
    lo, hi = x.min(axis=0), x.max(axis=0)
    counts = (x > lo + 1e-9 * np.maximum(hi - lo, 1.0)).sum(axis=0)
    return lo, hi, counts, (counts > 0) & (hi > lo)


def pool_groups(
    c: Array, y: Array, B: Array, free: Sequence[int], weights: Sequence[Array] | None = None
) -> tuple[Array, list[float]]:
    """Partial pooling of the group offsets of a ridge trend ``B`` (from :func:`ridge_fit` with
    group indicators ``free``): each group's offset is shrunk towards the demos' mean offset by
    ``n_g tau2 / (n_g tau2 + s2)``, a one-way random-effects estimate with ``s2`` the spread of the
    demos about the trend and ``tau2`` the spread of the group offsets beyond what ``s2 / n_g``
    explains (method of moments over the output columns, weighted by ``weights**2``: one ratio per
    primitive and weight set, e.g. the per-step std of the positions, so it is done in metres, and
    of the orientation; a group keeps the most that any set gives it: a tilt whose positions
    hardly differ between the ways of doing it still differs in how the tile turns).

    Why: a group of two or three demos has a noisy mean of its own. Where the groups really differ
    (the tile is tilted one way or the other) ``tau2`` dwarfs that noise and the offsets stay; where
    they do not (the hand lifts the tile the same way whichever way it will insert it) the groups
    share the mean of all their demos. The trend's mean over the training contexts is kept.
    ``c (n, n_ctx)`` standardised contexts, ``y (n, k)`` targets. Returns the pooled ``B`` and the
    per-group factors (1: kept, 0: pooled; 1 for a column no training demo is in).
    """
    free = [int(j) for j in free]
    n = c.shape[0]
    factors = [1.0] * len(free)
    if not free or n < 3:
        return B, factors
    lo, hi, counts, seen = group_members(c, free)
    if seen.sum() < 2:
        return B, factors
    X = np.concatenate([c, np.ones((n, 1))], axis=1)
    res = y - X @ B
    eff = (hi - lo)[:, None] * B[free]  # each group's offset (indicator 0 -> 1), (groups, k)
    m = (counts[seen, None] * eff[seen]).sum(axis=0) / counts[seen].sum()
    f = np.zeros(len(free))
    used = False
    sets = [np.ones(y.shape[1])] if weights is None else weights
    for wset in sets:  # a group keeps as much of its offset as the column set that tells it apart most
        ww = np.asarray(wset, dtype=float) ** 2
        total = float(ww.sum())
        if total <= 0:
            continue
        used = True
        s2 = float(np.sum(res**2 * ww)) / max(n - int(seen.sum()) - 1, 1) / total
        between = float(np.sum((eff[seen] - m) ** 2 * ww)) / (int(seen.sum()) - 1) / total
        tau2 = max(0.0, between - s2 * float(np.mean(1.0 / counts[seen])))
        den = counts * tau2 + s2
        f = np.maximum(f, np.where(den > 0, counts * tau2 / np.where(den > 0, den, 1.0), 1.0))
    if not used:  # no column to judge by: nothing is pooled
        return B, factors
    out = B.copy()
    for j, col in enumerate(free):
        if not seen[j]:
            continue
        factors[j] = float(f[j])
        out[col] = (m + f[j] * (eff[j] - m)) / (hi[j] - lo[j])
    out[-1] += (X @ B - X @ out).mean(axis=0)  # the same mean over the training contexts
    return out, factors


def trend_posterior(
    c: Array, y: Array, B: Array, lam: float, free: Sequence[int] = (), weights: Array | None = None
) -> dict[str, Array]:
    """What :func:`trend_draws` needs to draw the error of the trend ``B`` fitted on standardised
    contexts ``c (n, n_ctx)`` and targets ``y (n, k)`` (:func:`ridge_fit`, then :func:`pool_groups`):
    the posterior's inverse normal matrix ``Ainv``, and ``resid`` whose ``resid^T resid`` estimates
    the demos' covariance about the true trend.

    - The posterior is the ridge's (a Gaussian prior of precision ``lambda * n`` on the slopes, in
      units of the noise), with each group offset (``free`` columns) a random effect: a prior of
      precision ``s2 / tau2``, ``tau2`` the spread of the groups' (pooled) offsets, both taken over
      the columns weighted by ``weights (k,)`` (e.g. the per-step std of the positions: in metres,
      so columns where the groups do not differ do not dilute it). So a group of few demos, or a
      strategy no training demo took, is as uncertain as the groups differ, not without bound;
      groups the pooling merged are not uncertain apart.
    - The noise as the conjugate (normal-inverse-gamma) ridge estimates it: the residuals and the
      penalised coefficients over ``n - 1``. With few demos a trend may fit them all exactly,
      leaving no residual to tell the noise; then its slopes say how far it had to bend to do so.
    - ``h_bar``: the mean training leverage ``df / n`` (see :func:`trend_draws`).

    Why: with a handful of demos the trend itself is uncertain, the more so the further a context is
    from the demonstrated ones. The latent samples carry only the demos' spread about the trend; a
    new demonstration lands farther than that (the held-out error).
    """
    n, k = y.shape
    X, A = ridge_system(c, lam, free)
    dof = max(n - 1, 1)
    rows = [y - X @ B, np.sqrt(np.maximum(np.diag(A - X.T @ X), 0.0))[:, None] * B]
    free = [int(j) for j in free]
    if free:
        rows[1][free] = 0.0  # the group offsets' own penalty follows
        lo, hi, counts, is_seen = group_members(c, free)
        seen = np.flatnonzero(is_seen)
        if seen.size >= 2:
            cols = [free[j] for j in seen]
            eff = (hi - lo)[seen, None] * B[cols]  # each group's offset (indicator lo -> hi)
            dev = eff - (counts[seen, None] * eff).sum(axis=0) / counts[seen].sum()
            w2 = np.ones(k) if weights is None else np.asarray(weights, dtype=float) ** 2
            tau2 = float((counts[seen, None] * dev**2 * w2).sum()) / float(counts[seen].sum())
            s2 = float(sum((r**2 * w2).sum() for r in rows)) / dof
            kappa = s2 / tau2 if tau2 > 0 else 1e6 * n
            for i, col in enumerate(cols):
                A[col, col] += kappa * (hi[seen[i]] - lo[seen[i]]) ** 2
            rows.append(np.sqrt(kappa) * dev)
    Ainv = np.linalg.inv(A)
    df = float(np.einsum("ij,jk,ik->", X, Ainv, X))
    return {
        "Ainv": Ainv,
        "resid": np.concatenate(rows) / np.sqrt(dof),
        "h_bar": np.array([min(df / max(n, 1), 1.0)]),
    }


def trend_draws(
    c: Array, post: dict[str, Array], rng: np.random.Generator, gate: dict[str, Array] | None
) -> Array:
    """One draw per row of ``c (m, n_ctx)`` of the trend's error at that context, ``(m, k)``:
    ``sqrt(h(c)) e^T resid`` with ``h(c) = [c, 1]^T Ainv [c, 1]`` and
    ``e ~ N(0, I)`` over the rows of ``resid`` (see :func:`trend_posterior`): the matrix-normal
    posterior of the trend, its output covariance spanned by the demos' residuals and the penalised
    coefficients (correlated along the trajectory as the demos' own deviations are). Beyond the
    ``gate`` a context is taken back to it, as the trend is (:func:`gated_trend`).

    Plus the share of the demos' spread the latent samples lack: they vary as the demos' in-sample
    residuals, whose covariance is ``1 - h_i`` of the demos' own (``h_bar = df / n`` on average), so
    the draws' variance is ``(h(c) + h_bar)`` times it and a sample's, latent and trend together,
    ``(1 + h(c))``: that of a new demonstration about the trend's estimate."""
    X = np.concatenate([gated_context(c, gate), np.ones((c.shape[0], 1))], axis=1)
    h = np.maximum(np.einsum("ij,jk,ik->i", X, post["Ainv"], X), 0.0) + float(post["h_bar"][0])
    e = rng.standard_normal((c.shape[0], post["resid"].shape[0]))
    return np.sqrt(h)[:, None] * (e @ post["resid"])


POST_KEYS = ("Ainv", "resid", "h_bar")


def trend_gate(c: Array, lam: float, free: Sequence[int] = ()) -> dict[str, Array]:
    """Where a ridge trend fitted on standardised contexts ``c (n, n_ctx)`` is trusted: the training
    contexts' leverage envelope (for :func:`gated_trend`).

    Leverage ``h(c) = (c - mean)^T (C^T C + lambda * n * I)^-1 (c - mean)`` over the non-``free``
    columns (``C``: the training contexts centred on their mean), and its largest value over the
    training contexts. Arrays: ``cols`` (the columns, as floats), ``mean``, ``G`` (the inverse),
    ``h_max`` (one value).
    """
    n, m = c.shape
    skip = {int(j) for j in free}
    cols = np.array([j for j in range(m) if j not in skip], dtype=int)
    C = c[:, cols]
    mean = C.mean(axis=0) if n else np.zeros(len(cols))
    Cc = C - mean
    G = np.linalg.inv(Cc.T @ Cc + (float(lam) * n + 1e-12) * np.eye(len(cols)))
    h = np.einsum("ij,jk,ik->i", Cc, G, Cc)
    return {
        "cols": cols.astype(float),
        "mean": mean,
        "G": G,
        "h_max": np.array([float(h.max()) if n else 0.0]),
    }


def gated_trend(c: Array, B: Array, gate: dict[str, Array] | None) -> Array:
    """``[c, 1] @ B`` for standardised contexts ``c (m, n_ctx)``, with the part of each row's value
    owed to the non-free slopes shrunk by ``sqrt(h_max / h)`` where the row's leverage ``h`` (see
    :func:`trend_gate`) exceeds every training context's: off the demonstrated contexts a linear
    trend fitted on a handful of demos extrapolates without bound (a start-pose combination no demo
    had, each value within its own range), so it is followed only as far as the training contexts
    reach, in the metric it was fitted in. Group indicators (free columns) and the intercept are
    kept. ``gate=None`` (models saved without one): the plain trend.
    """
    return np.concatenate([gated_context(c, gate), np.ones((c.shape[0], 1))], axis=1) @ B


def gated_context(c: Array, gate: dict[str, Array] | None) -> Array:
    """``c (m, n_ctx)`` with each row whose leverage ``h`` exceeds the gate's (:func:`gated_trend`)
    taken back towards the training mean by ``sqrt(h_max / h)`` in the non-free columns."""
    if gate is None or gate["cols"].size == 0:
        return c
    cols = gate["cols"].astype(int)
    d = c[:, cols] - gate["mean"]
    h = np.einsum("ij,jk,ik->i", d, gate["G"], d)
    far = np.flatnonzero(h > float(gate["h_max"][0]))
    out = np.array(c, dtype=float)
    out[np.ix_(far, cols)] = gate["mean"] + np.sqrt(float(gate["h_max"][0]) / h[far])[:, None] * d[far]
    return out


GATE_KEYS = ("cols", "mean", "G", "h_max")


def stored_set(
    arrays: dict[str, Array], prefix: str, keys: Sequence[str], what: str
) -> dict[str, Array] | None:
    """The arrays stored under ``prefix.`` in a model's ``arrays``, or ``None`` for a model saved
    before they existed; a clear error naming ``what`` if the set is incomplete."""
    got = unprefixed(arrays, prefix)
    if not got:
        return None
    if set(got) != set(keys):
        raise ValueError(f"model {what} arrays {sorted(got)} != {sorted(keys)}")
    return got


def stored_gate(arrays: dict[str, Array]) -> dict[str, Array] | None:
    """The gate stored under ``gate.`` in a model's ``arrays`` (:func:`trend_gate`), or ``None`` for a
    model saved before the gate (its trend is then followed as is); a clear error if incomplete."""
    return stored_set(arrays, "gate", GATE_KEYS, "gate")


def context_batch(context: ArrayLike | None) -> tuple[Array | None, bool]:
    """Split a generate/sample ``context`` into rows ``(m, n_ctx)`` and whether it was a batch."""
    if context is None:
        return None, False
    c = np.asarray(context, dtype=float)
    if c.ndim == 1:
        return c[None, :], False
    return c, True


# ----------------------------------------------------------------------------------------------
# The conditional VAE.
# ----------------------------------------------------------------------------------------------


SAMPLE_PRIORS = ("aggregate", "standard")


def aggregate_scale(mu: Array, logvar: Array) -> Array:
    """Lower Cholesky factor ``(latent, latent)`` of the aggregate posterior's second moment about
    the prior mean, ``mean_i(mu_i mu_i^T + diag(exp(logvar_i)))``, from the training demos'
    posteriors ``mu, logvar (n, latent)``.

    Why: with the small KL weight that reconstruction needs, the demos' posteriors do not fill
    ``N(0, I)``; sampling from it gives trajectories that vary far less (about 3x in the datasets'
    transport and insert) than the demos vary around the prior mean. Drawing from the aggregate
    posterior instead (ex-post density estimation, as in Ghosh et al. 2020, "From variational to
    deterministic autoencoders") keeps the samples centred on the prior mean (the conditional mean
    that :meth:`ReactiveSkill.generate` gives) with the demos' own spread.
    """
    mu = np.asarray(mu, dtype=float)
    m2 = mu.T @ mu / mu.shape[0] + np.diag(np.exp(np.asarray(logvar, dtype=float)).mean(axis=0))
    # The posterior variances keep m2 positive definite; the jitter guards float round-off.
    return np.linalg.cholesky(m2 + 1e-12 * np.trace(m2) * np.eye(m2.shape[0]))


def group_scales(
    context: Array, free_cols: Sequence[int], mu: Array, logvar: Array, min_members: int = 2
) -> tuple[Array, Array]:
    """Per group of the ``free_cols`` context values (e.g. the demonstrated strategy) with at least
    ``min_members`` training segments: its values ``(G, len(free_cols))`` and the
    :func:`aggregate_scale` of its members' posteriors ``(G, latent, latent)``.

    Why: each strategy's demos vary about that strategy's mean in their own directions (how far the
    tile swings out before it tilts one way or the other); the spread pooled over strategies puts
    one strategy's swing on the other's path, and about half of D1's samples then pass through a
    T-bar. A group with fewer members samples with the pooled spread.
    """
    free = list(free_cols)
    latent = mu.shape[1]
    if not free:
        return np.zeros((0, 0)), np.zeros((0, latent, latent))
    keys, inverse = np.unique(np.asarray(context, dtype=float)[:, free], axis=0, return_inverse=True)
    inverse = np.asarray(inverse).reshape(-1)
    kept = [g for g in range(len(keys)) if np.sum(inverse == g) >= min_members]
    scales = [aggregate_scale(mu[inverse == g], logvar[inverse == g]) for g in kept]
    return keys[kept], np.array(scales).reshape(len(kept), latent, latent)


def _build_net(
    flat: int, n_ctx: int, latent: int, hidden: int, ctx_in_mlp: bool = False, centered: bool = True
) -> Any:
    import torch
    from torch import nn

    class CVAE(nn.Module):
        """Encoder q(z | y, c), decoder p(y | z, c).

        ``centered``: the decoder outputs ``dec(z, c) - dec(0, c)``, so the prior mean decodes exactly
        to the linear context trend fitted outside the network (the conditional mean; why: with a
        dozen demos per primitive a nonlinear context path memorises instead of generalising, and a
        small KL weight alone does not pin the prior mean). Without centering a learned linear
        context path (``skip``) is added instead.
        """

        def __init__(self) -> None:
            super().__init__()
            self.enc = nn.Sequential(
                nn.Linear(flat + n_ctx, hidden),
                nn.ELU(),
                nn.Linear(hidden, hidden),
                nn.ELU(),
                nn.Linear(hidden, 2 * latent),
            )
            self.dec_ctx = n_ctx if ctx_in_mlp else 0
            self.dec = nn.Sequential(
                nn.Linear(latent + self.dec_ctx, hidden),
                nn.ELU(),
                nn.Linear(hidden, hidden),
                nn.ELU(),
                nn.Linear(hidden, flat),
            )
            self.skip = nn.Linear(n_ctx, flat) if n_ctx > 0 and not centered else None
            self.centered = centered
            self.latent = latent

        def encode(self, y: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            """Posterior mean and log-variance ``(n, latent)`` of standardised ``y`` given ``c``."""
            h = self.enc(torch.cat([y, c], dim=1))
            return h[:, : self.latent], h[:, self.latent :].clamp(-12.0, 6.0)

        def decode(self, z: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
            """Standardised trajectories ``(n, n_steps * dim)`` from latents and context."""
            out = self.dec(torch.cat([z, c], dim=1) if self.dec_ctx else z)
            if self.centered:
                z0 = torch.zeros_like(z)
                out = out - self.dec(torch.cat([z0, c], dim=1) if self.dec_ctx else z0)
            if self.skip is not None:
                out = out + self.skip(c)
            return out

    return CVAE()


class ReactiveSkill:
    """Conditional VAE over one primitive's trajectories ``(n_steps, dim)`` given a context.

    Use :meth:`fit`, then :meth:`generate` (prior mean), :meth:`sample` (K draws), :meth:`reconstruct`
    (posterior mean, the paper's training error), :meth:`save` / :meth:`load`.
    """

    kind = "vae"

    def __init__(
        self,
        codec: TrajectoryCodec,
        net: Any,
        config: dict[str, Any],
        trend: Array | None = None,
        gate: dict[str, Array] | None = None,
        z_scale: Array | None = None,
        z_groups: tuple[Array, Array] | None = None,
        post: dict[str, Array] | None = None,
    ) -> None:
        self.codec = codec
        self.net = net
        self.config = config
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
        epochs: int = 500,
        seed: int = 0,
        *,
        latent_dim: int = 4,
        hidden: int = 128,
        lr: float = 3e-3,
        beta: float = 1e-3,
        batch_size: int = 64,
        mean_weight: float = 1.0,
        weight_decay: float = 0.0,
        ridge: float | str | None = "auto",
        ctx_in_mlp: bool = False,
        start_cols: Sequence[int] | None = None,
        quat_slice: tuple[int, int] | None = None,
        context_stats: dict[str, ArrayLike] | None = None,
        mirror_dims: Sequence[int] | None = None,
        free_cols: Sequence[int] = (),
        pool: bool = True,
        sample_prior: str = "aggregate",
        val: tuple[ArrayLike, ArrayLike | None] | None = None,
        eval_epochs: Sequence[int] = (),
        pos_dims: int | None = None,
        on_epoch: Callable[[int, dict[str, float]], None] | None = None,
    ) -> ReactiveSkill:
        """Train on ``trajs (n_demos, n_steps, dim)`` and ``context (n_demos, n_ctx)`` or ``None``.

        Full-batch Adam when ``n_demos <= batch_size`` (minibatches otherwise), cosine-decayed
        learning rate, KL weight ``beta``. ``val`` (trajs, context) adds a per-epoch validation loss;
        ``eval_epochs`` records the reconstruction RMSE over ``pos_dims`` columns (default: 3 when
        ``quat_slice`` is set, else all) in ``history["train_rmse"]`` at those epochs.
        ``ridge`` (default ``"auto"``: chosen by leave-one-out) fits the linear context trend in closed
        form (ridge regression on the standardised context) and centres the decoder on it: the prior mean is that trend and the
        latent models the demos' variation around it; ``free_cols`` (group indicators, e.g. the
        demonstrated strategy) are not shrunk by the ridge but partially pooled (``pool``, :func:`pool_groups`:
        groups that do not differ share the mean of all demos). ``ridge=None`` instead learns the context
        path and adds a ``mean_weight`` loss pulling the decoded prior mean to the data.
        ``sample_prior`` sets what :meth:`sample` draws ``z`` from: ``"aggregate"`` (default) a
        Gaussian about the prior mean ``z = 0`` with the second moment of the training demos'
        posteriors (:func:`aggregate_scale`), per group of ``free_cols`` values where the group has
        two or more demos (:func:`group_scales`); ``"standard"`` ``N(0, I)``.
        Same ``seed`` -> identical weights and outputs (torch RNG forked, nothing global touched).
        """
        import torch

        if sample_prior not in SAMPLE_PRIORS:
            raise ValueError(f"sample_prior must be one of {SAMPLE_PRIORS}, got {sample_prior!r}")
        x = check_trajs(trajs)
        n, s, d = x.shape
        codec = TrajectoryCodec.fit(
            x, context, start_cols, quat_slice, context_stats, mirror_dims=mirror_dims
        )
        pos_dims = pos_dims if pos_dims is not None else (3 if quat_slice is not None else d)
        trend, gate, post, group_factors = None, None, None, []
        if ridge is not None:
            # Leave-one-out choice made on the position error in metres (std undoes the scaling).
            w = np.zeros((s, d))
            w[:, :pos_dims] = codec.std[:, :pos_dims]
            c_std = codec.encode_context(context, n)
            y_std = codec.encode(x, context).reshape(n, s * d)
            trend, ridge = ridge_fit(c_std, y_std, ridge, w.reshape(-1), free_cols)
            if pool:
                sets = [w.reshape(-1)]
                if quat_slice is not None:
                    wq = np.zeros((s, d))
                    wq[:, quat_slice[0] : quat_slice[1]] = codec.std[:, quat_slice[0] : quat_slice[1]]
                    sets.append(wq.reshape(-1))
                trend, group_factors = pool_groups(c_std, y_std, trend, free_cols, sets)
            gate = trend_gate(c_std, float(ridge), free_cols)
            post = trend_posterior(c_std, y_std, trend, float(ridge), free_cols, w.reshape(-1))
        config = {
            "kind": cls.kind,
            "n_steps": s,
            "dim": d,
            "n_ctx": codec.n_ctx,
            "latent_dim": int(latent_dim),
            "hidden": int(hidden),
            "epochs": int(epochs),
            "seed": int(seed),
            "lr": float(lr),
            "beta": float(beta),
            "batch_size": int(batch_size),
            "mean_weight": float(mean_weight),
            "weight_decay": float(weight_decay),
            "ridge": None if trend is None else float(ridge),
            "group_factors": [float(f) for f in group_factors],
            "ctx_in_mlp": bool(ctx_in_mlp),
            "centered": trend is not None,
            "pos_dims": int(pos_dims),
            "n_train": int(n),
            "sample_prior": sample_prior,
        }
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = _build_net(s * d, codec.n_ctx, latent_dim, hidden, ctx_in_mlp, trend is not None)
        skill = cls(codec, net, config, trend, gate, post=post)
        y, c = skill._targets(x, context)
        gen = torch.Generator().manual_seed(seed + 1)
        val_t = skill._targets(check_trajs(val[0], s, d), val[1]) if val is not None else None
        skill._train(y, c, gen, val_t, set(int(e) for e in eval_epochs), x, context, on_epoch)
        if sample_prior == "aggregate":
            with torch.no_grad():
                mu_t, logvar_t = skill.net.encode(y, c)
            mu, logvar = mu_t.double().numpy(), logvar_t.double().numpy()
            skill.z_scale = aggregate_scale(mu, logvar)
            if free_cols:
                skill.z_groups = group_scales(check_context(context, n), free_cols, mu, logvar)
                skill.config["free_cols"] = [int(f) for f in free_cols]
        return skill

    def _loss(self, y: Any, c: Any, gen: Any | None) -> Any:
        import torch

        mu, logvar = self.net.encode(y, c)
        z = mu if gen is None else mu + torch.exp(0.5 * logvar) * torch.randn(mu.shape, generator=gen)
        recon = ((self.net.decode(z, c) - y) ** 2).sum(dim=1).mean()
        kl = (-0.5 * (1 + logvar - mu**2 - logvar.exp()).sum(dim=1)).mean()
        loss = recon + self.config["beta"] * kl
        if self.config["mean_weight"] > 0 and not self.config["centered"]:
            # The prior mean (z = 0) must decode to the conditional mean E[y | c]: generation uses it.
            prior = self.net.decode(torch.zeros_like(mu), c)
            loss = loss + self.config["mean_weight"] * ((prior - y) ** 2).sum(dim=1).mean()
        # Scaled per element so the learning rate does not depend on the trajectory size.
        return loss / y.shape[1]

    def _train(
        self,
        y: Any,
        c: Any,
        gen: Any,
        val: tuple[Any, Any] | None,
        eval_epochs: set[int],
        x: Array,
        context: ArrayLike | None,
        on_epoch: Callable[[int, dict[str, float]], None] | None,
    ) -> None:
        import torch

        cfg = self.config
        epochs, bs = cfg["epochs"], cfg["batch_size"]
        opt = torch.optim.AdamW(self.net.parameters(), lr=cfg["lr"], weight_decay=cfg["weight_decay"])
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(
            opt, T_max=max(epochs, 1), eta_min=0.05 * cfg["lr"]
        )
        n = y.shape[0]
        hist: dict[str, list[float]] = {"loss": [], "val_loss": [], "train_rmse": [], "rmse_epoch": []}
        t0 = time.perf_counter()
        for epoch in range(1, epochs + 1):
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
            sched.step()
            logs = {"loss": total / n}
            hist["loss"].append(logs["loss"])
            if val is not None:
                with torch.no_grad():
                    logs["val_loss"] = float(self._loss(val[0], val[1], None))
                hist["val_loss"].append(logs["val_loss"])
            if epoch in eval_epochs:
                logs["train_rmse"] = position_rmse(self.reconstruct(x, context), x, cfg["pos_dims"])
                hist["train_rmse"].append(logs["train_rmse"])
                hist["rmse_epoch"].append(float(epoch))
            if on_epoch is not None:
                on_epoch(epoch, logs)
        self.net.eval()
        # A run fact, not part of the model: kept off the config, which is saved (policy bytes must
        # not depend on how fast the machine was).
        self.train_time_s = time.perf_counter() - t0
        self.history = hist

    # -- inference --------------------------------------------------------------------------
    def _decode(self, z: Array, context: Array | None, rng: np.random.Generator | None = None) -> Array:
        """Decode latents ``z (m, latent)``; with ``rng``, each row's trend is one draw of the trend's
        posterior (:func:`trend_draws`), not its estimate."""
        import torch

        m = z.shape[0]
        c_std = self.codec.encode_context(context, m)
        c = torch.as_tensor(c_std, dtype=torch.float32)
        with torch.no_grad():
            y = self.net.decode(torch.as_tensor(z, dtype=torch.float32), c).double().numpy()
        y = y + self._trend(c_std)
        if rng is not None and self.post is not None:
            y = y + trend_draws(c_std, self.post, rng, self.gate)
        return self.codec.decode(y.reshape(m, self.codec.n_steps, self.codec.dim), context)

    def generate(self, context: ArrayLike | None = None) -> Array:
        """Prior-mean trajectory: ``(n_steps, dim)``, or ``(m, n_steps, dim)`` for context ``(m, n_ctx)``."""
        rows, batched = context_batch(context)
        m = 1 if rows is None else rows.shape[0]
        out = self._decode(np.zeros((m, self.config["latent_dim"])), rows)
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
        z = rng.standard_normal((m * n, self.config["latent_dim"]))
        z = np.einsum("mij,mnj->mni", self._z_scales(rows, m), z.reshape(m, n, -1)).reshape(m * n, -1)
        ctx = None if rows is None else np.repeat(rows, n, axis=0)
        out = self._decode(z, ctx, rng if predictive else None)
        out = out.reshape(m, n, self.codec.n_steps, self.codec.dim)
        return out if batched else out[0]

    def _z_scales(self, rows: Array | None, m: int) -> Array:
        """Per context row, the ``(latent, latent)`` factor its samples' ``z`` is drawn with."""
        latent = self.config["latent_dim"]
        pooled = np.eye(latent) if self.z_scale is None else self.z_scale
        out = np.repeat(pooled[None], m, axis=0)
        if self.z_groups is not None and rows is not None and len(self.z_groups[0]):
            keys, scales = self.z_groups
            vals = check_context(rows, m, self.codec.n_ctx)[:, self.config["free_cols"]]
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
        """All arrays (network weights as float32, codec stats) and the JSON config."""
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
        return out, {**self.config, "codec": codec_cfg}

    @classmethod
    def from_state(cls, tensors: dict[str, np.ndarray], config: dict[str, Any]) -> ReactiveSkill:
        """Rebuild from what :meth:`state` returned (inverse of it)."""
        import torch

        if config.get("kind") != cls.kind:
            raise ValueError(f"model config kind is {config.get('kind')!r}, expected {cls.kind!r}")
        codec = TrajectoryCodec.from_state(unprefixed(tensors, "codec"), config["codec"])
        net = _build_net(
            config["n_steps"] * config["dim"],
            config["n_ctx"],
            config["latent_dim"],
            config["hidden"],
            config["ctx_in_mlp"],
            config["centered"],
        )
        weights = {k: torch.from_numpy(np.array(v)) for k, v in unprefixed(tensors, "net").items()}
        trend = tensors.get("trend")
        gate = stored_gate(tensors)
        net.load_state_dict(weights, strict=True)
        net.eval()
        cfg = {k: v for k, v in config.items() if k != "codec"}
        groups = (tensors["z_group_keys"], tensors["z_group_scales"]) if "z_group_scales" in tensors else None
        post = stored_set(tensors, "post", POST_KEYS, "trend posterior")
        return cls(codec, net, cfg, trend, gate, tensors.get("z_scale"), groups, post)

    def save(self, directory: str | Path) -> None:
        """Write ``model.safetensors`` + ``model.json`` to ``directory``."""
        save_state(directory, *self.state())

    @classmethod
    def load(cls, directory: str | Path) -> ReactiveSkill:
        """Inverse of :meth:`save` (no pickle involved)."""
        return cls.from_state(*load_state(directory))
