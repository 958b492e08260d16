"""The trajectory representation every reactive model shares: normalisation outside the networks.

A primitive's trajectory is a fixed-length array ``traj: (n_steps, dim)``; for the ceiling task
``dim = 7`` = position (m) + scalar-last quaternion ``(x, y, z, qx, qy, qz, qw)`` in the target cell
frame. The context ``(n_ctx,)`` holds the task parameters (tile side, m) and the object's state at the
primitive's start (its pose in the cell frame). Batches: ``trajs (n, n_steps, dim)``, ``context
(n, n_ctx)`` or ``None``.

:class:`TrajectoryCodec` maps trajectories to standardised targets and back: optionally relative to
their start state (taken from context columns ``start_cols``, through a start-state anchor chosen by
leave-one-out, :func:`anchor_weights`), mirrored into a canonical frame (:func:`mirror_signs`), then
standardised per (step, dim) with stats stored with the model. Also the array checks the models
share (:func:`check_trajs`, :func:`check_context`, :func:`context_batch`) and :func:`position_rmse`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.components import CodecConfig
from hil.geometry import normalize_quat

Array = NDArray[np.float64]


def position_rmse(pred: ArrayLike, true: ArrayLike, dims: int = 3) -> float:
    """RMSE (m) of the Euclidean position error over all steps: arrays ``(..., n_steps, dim)``.

    ``sqrt(mean ||p_pred - p_true||^2)`` over the first ``dims`` columns.
    """
    a = np.asarray(pred, dtype=float)[..., :dims]
    b = np.asarray(true, dtype=float)[..., :dims]
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1))))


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
        self.mean: Array = np.array(mean, dtype=float)
        self.std: Array = np.array(std, dtype=float)
        self.ctx_mean: Array = np.array(ctx_mean, dtype=float)
        self.ctx_std: Array = np.array(ctx_std, dtype=float)
        self.start_cols = [int(c) for c in start_cols]
        self.quat_slice = None if quat_slice is None else (int(quat_slice[0]), int(quat_slice[1]))
        k, s = len(self.start_cols), self.mean.shape[0]
        a = np.ones(s) if anchor is None else np.array(anchor, dtype=float)
        # A per-step anchor (n_steps,) (models saved before per-dim anchors) applies to every dim.
        self.anchor: Array = np.repeat(a[:, None], k, axis=1) if a.ndim == 1 else a
        if self.anchor.shape != (s, k):
            raise ValueError(f"anchor shape {self.anchor.shape} != (n_steps={s}, len(start_cols)={k})")
        n_ctx = self.ctx_mean.shape[0]
        self.ctx_lo: Array = np.full(n_ctx, -np.inf) if ctx_lo is None else np.array(ctx_lo, dtype=float)
        self.ctx_hi: Array = np.full(n_ctx, np.inf) if ctx_hi is None else np.array(ctx_hi, dtype=float)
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
        _check_fit_args(x, c, start_cols, anchor)
        k = len(start_cols)
        cand = sorted({int(i) for i in (mirror_dims or [])})
        if any(not 0 <= i < k for i in cand):
            raise ValueError(f"mirror_dims {cand} must have a start column (dims 0..{k - 1})")
        A, mirror = _choose_frame(x, c, start_cols, quat_slice, anchor, cand)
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
        mean, std = _step_stats(probe._relative(x, c))
        cm = probe._mirror_context(c)  # the context in the canonical (mirrored) frame
        ctx_mean, ctx_std = _context_stats(cm, context_stats)
        lo, hi = (cm.min(axis=0), cm.max(axis=0)) if c.shape[0] else (None, None)
        return cls(mean, std, ctx_mean, ctx_std, start_cols, quat_slice, A, lo, hi, mirror)

    @classmethod
    def fit_config(
        cls,
        trajs: ArrayLike,
        context: ArrayLike | None,
        config: CodecConfig | None = None,
        context_stats: dict[str, ArrayLike] | None = None,
    ) -> TrajectoryCodec:
        """:meth:`fit` with the representation of ``config`` (default: none, absolute trajectories)."""
        rep = config if config is not None else CodecConfig()
        return cls.fit(
            trajs, context, rep.start_cols, rep.quat_slice, context_stats, mirror_dims=rep.mirror_dims
        )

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


def _check_fit_args(x: Array, c: Array, start_cols: list[int], anchor: str) -> None:
    """Errors for start columns that do not fit the data and for an unknown anchor."""
    if start_cols and c.shape[1] == 0:
        raise ValueError("start_cols given but there is no context to take the start state from")
    if len(start_cols) > x.shape[2] or any(not 0 <= i < c.shape[1] for i in start_cols):
        raise ValueError(f"start_cols {start_cols} do not fit dim={x.shape[2]}, n_ctx={c.shape[1]}")
    if anchor != "auto" and anchor not in ANCHORS:
        raise ValueError(f"anchor must be 'auto' or one of {ANCHORS}, got {anchor!r}")


def _choose_frame(
    x: Array,
    c: Array,
    start_cols: list[int],
    quat_slice: tuple[int, int] | None,
    anchor: str,
    cand: list[int],
) -> tuple[Array, list[int]]:
    """The anchor ``(n_steps, k)`` and the mirrored dims (among ``cand``) of :meth:`TrajectoryCodec.fit`,
    for trajectories ``x (n, n_steps, dim)`` with contexts ``c (n, n_ctx)``."""
    n, s, _ = x.shape
    k = len(start_cols)
    A = np.ones((s, k))
    mirror: list[int] = []
    if not k:
        return A, mirror
    if n >= 2:
        A, err = _anchor_choice(x, c, start_cols, quat_slice, anchor, [])
        if cand:
            _, err_m = _anchor_choice(x, c, start_cols, quat_slice, anchor, cand)
            mirror = _mirror_choice(c[:, start_cols], cand, err, err_m)
            if mirror:
                A, _ = _anchor_choice(x, c, start_cols, quat_slice, anchor, mirror)
    elif anchor != "auto":
        A = anchor_weights(anchor, x[..., :k], c[:, start_cols])
    return A, mirror


def _anchor_choice(
    x: Array,
    c: Array,
    start_cols: list[int],
    quat_slice: tuple[int, int] | None,
    anchor: str,
    mir: list[int],
) -> tuple[Array, Array]:
    """Anchor ``(n_steps, k)`` and its per-demo leave-one-out error ``(n, k)`` with dims ``mir`` mirrored."""
    n, _, d = x.shape
    k = len(start_cols)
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


def _mirror_choice(x0c: Array, cand: list[int], err: Array, err_m: Array) -> list[int]:
    """The dims of ``cand`` to mirror, from the starts ``x0c (n, k)`` and the per-demo leave-one-out
    errors ``(n, k)`` without (``err``) and with (``err_m``) the candidates mirrored."""
    n, k = err.shape
    # A dim's own error does not depend on the other dims' mirroring. Mirror only where it helps by
    # more than a standard error of the paired per-demo gains (the one-standard-error rule: a
    # handful of demos cannot justify less).
    gain = err - err_m
    se = gain.std(axis=0, ddof=1) / np.sqrt(n) if n > 1 else np.zeros(k)
    mirror = [i for i in cand if gain[:, i].mean() > se[i]]
    # Where every training start is on one side, mirroring leaves the training data as it is (one
    # global reflection: no gain to measure) and decides only how a start on the other side is
    # read; the task's symmetry then decides it. (A start that is always exactly on the plane says
    # nothing of a side.)
    one_side = (np.all(x0c >= 0, axis=0) | np.all(x0c < 0, axis=0)) & np.any(x0c != 0, axis=0)
    return sorted({*mirror, *(i for i in cand if one_side[i])})


def _step_stats(rel: Array) -> tuple[Array, Array]:
    """Per (step, dim) mean and std ``(n_steps, dim)`` of ``rel (n, n_steps, dim)``; the std floored at
    a tenth of the dim's typical spread (and 1e-9)."""
    mean = rel.mean(axis=0)
    std = rel.std(axis=0)
    typical = np.sqrt(np.mean(std**2, axis=0, keepdims=True))
    return mean, np.maximum(std, np.maximum(0.1 * typical, 1e-9))


def _context_stats(cm: Array, context_stats: dict[str, ArrayLike] | None) -> tuple[Array, Array]:
    """Context mean and std ``(n_ctx,)`` (std floored at 1e-6): from ``context_stats`` (the dataset's
    ``stats.json``) when given, else of the (canonical) training contexts ``cm (n, n_ctx)``."""
    n, m = cm.shape
    if context_stats is not None:
        ctx_mean = np.asarray(context_stats["mean"], dtype=float).reshape(-1)
        ctx_std = np.asarray(context_stats["std"], dtype=float).reshape(-1)
        if ctx_mean.shape != (m,) or ctx_std.shape != (m,):
            raise ValueError(f"context_stats shapes {ctx_mean.shape}/{ctx_std.shape} != ({m},)")
    else:
        ctx_mean = cm.mean(axis=0) if n else np.zeros(m)
        ctx_std = cm.std(axis=0) if n else np.ones(m)
    return ctx_mean, np.maximum(ctx_std, 1e-6)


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
    a: Array = (np.einsum("nk,ntk->tk", x0, x) + lam) / (sxx + lam)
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


def context_batch(context: ArrayLike | None) -> tuple[Array | None, bool]:
    """Split a generate/sample ``context`` into rows ``(m, n_ctx)`` and whether it was a batch."""
    if context is None:
        return None, False
    c = np.asarray(context, dtype=float)
    if c.ndim == 1:
        return c[None, :], False
    return c, True
