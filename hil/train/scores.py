"""Held-out scores from a model's own predictive distribution, with no strategy given.

The held-out RMSE of :func:`hil.train.fits.heldout_reactive` hands each model the held-out
demonstration's strategy label (its context's one-hot), an oracle. Here the model is not told: it
mixes the strategies it was trained on, each weighted by how many of its training segments took it
(:func:`strategy_modes`), and is scored on samples of that mixture, the convention of trajectory
forecasting. Per held-out segment:

- ``nll``: negative log-likelihood of the demonstration's positions, in nats per position. Per step,
  each strategy's samples give a 3-D Gaussian (mean and covariance of its samples, plus
  :data:`VAR_FLOOR_M2` on the diagonal, so a model whose samples do not vary is not infinitely
  sure); the mixture of those, weighted as above, scores the demonstration's position at that step.
- ``min_ade_m`` / ``min_fde_m``: of ``K`` = :data:`K_BEST` samples of the mixture, the smallest mean
  (average) and final position error (each minimised on its own, as the convention has it).
- ``mode_rmse_m``: position RMSE of the mean of the most likely strategy (the model's best guess).
- ``coverage90``: share of the demonstration's position coordinates (step x axis) inside the central
  90 % interval of the mixture's samples (its ends at the unbiased ranks, :data:`QUANTILE_METHOD`);
  a calibrated model covers 90 %.

Every model kind is scored through the same calls (:meth:`ReactiveModel.sample` with
``predictive=True``, :meth:`ReactiveModel.generate`); the scores are sums (:class:`ScoreSums`) so
folds and primitives pool exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

K_BEST = 6  # samples of minADE@K / minFDE@K
N_SAMPLES = 64  # samples of the mixture per held-out segment (the first K_BEST are the best-of-K ones)
INTERVAL = 0.90  # the predictive interval whose coverage is reported
# The interval's ends are the samples' order statistics at ranks p (n + 1) (Hyndman and Fan's type 6):
# a new draw of the same continuous distribution falls between them with probability INTERVAL (exactly
# at whole ranks; with 64 samples, interpolated between ranks, 90.2 % of Gaussian draws). numpy's
# default (ranks 1 + p (n - 1)) gives a narrower interval, which with 64 samples covers 87.6 % of such
# draws: a calibrated model would score 2.4 points short.
QUANTILE_METHOD: Final = "weibull"
VAR_FLOOR_M2 = 1e-3**2  # 1 mm, added to every per-step variance of the NLL
METRICS = ("nll", "min_ade_m", "min_fde_m", "mode_rmse_m", "coverage90")


@dataclass(frozen=True)
class Modes:
    """The strategies a model mixes for held-out contexts: per held-out segment, one context per
    strategy ``(m, k, n_ctx)``, and the strategies' weights ``(k,)`` (summing to one)."""

    contexts: Array
    weights: Array


def strategy_modes(held: Array, train: Array, free_cols: Sequence[int]) -> Modes:
    """The held-out contexts ``held (m, n_ctx)`` with their strategy columns ``free_cols`` (a one-hot)
    replaced by each strategy seen among the training contexts ``train (n, n_ctx)``, weighted by how
    many training rows took it. Without strategy columns, one mode of weight one."""
    held = np.asarray(held, dtype=float)
    cols = list(free_cols)
    if not cols:
        return Modes(held[:, None, :], np.ones(1))
    ways, counts = np.unique(np.asarray(train, dtype=float)[:, cols], axis=0, return_counts=True)
    contexts = np.repeat(held[:, None, :], len(ways), axis=1)
    contexts[:, :, cols] = ways[None]
    return Modes(contexts, counts / counts.sum())


@dataclass
class ScoreSums:
    """Sums of the scores over held-out segments (pooled by adding)."""

    nll: float = 0.0
    points: int = 0  # held-out positions (segments x steps)
    ade: float = 0.0
    fde: float = 0.0
    segments: int = 0
    mode_sq: float = 0.0
    covered: int = 0
    coords: int = 0  # positions x 3

    def add(self, other: ScoreSums) -> None:
        for f in self.__dataclass_fields__:
            setattr(self, f, getattr(self, f) + getattr(other, f))

    def means(self) -> dict[str, float]:
        """The :data:`METRICS` (``nll`` per position, errors in metres, coverage as a share)."""
        return {
            "nll": self.nll / self.points,
            "min_ade_m": self.ade / self.segments,
            "min_fde_m": self.fde / self.segments,
            "mode_rmse_m": float(np.sqrt(self.mode_sq / self.points)),
            "coverage90": self.covered / self.coords,
        }

    def as_tuple(self) -> tuple[float, ...]:
        """Plain numbers (a job's output crosses processes as plain data); :meth:`of` reads them back."""
        return tuple(float(getattr(self, f)) for f in self.__dataclass_fields__)

    @classmethod
    def of(cls, values: Sequence[float]) -> ScoreSums:
        a = [float(v) for v in values]
        return cls(a[0], int(a[1]), a[2], a[3], int(a[4]), a[5], int(a[6]), int(a[7]))


def score(model: Any, truth: Array, modes: Modes, seed: int, n_samples: int = N_SAMPLES) -> ScoreSums:
    """Score ``model`` on held-out trajectories ``truth (m, n_steps, >= 3)`` at ``modes``."""
    truth = np.asarray(truth, dtype=float)[..., :3]
    m, k = modes.contexts.shape[:2]
    flat = modes.contexts.reshape(m * k, -1)
    per_mode = np.asarray(model.sample(flat, n=n_samples, seed=seed, predictive=True), dtype=float)
    per_mode = per_mode[..., :3].reshape(m, k, n_samples, *truth.shape[1:])
    means = np.asarray(model.generate(flat), dtype=float)[..., :3].reshape(m, k, *truth.shape[1:])

    nll = -mixture_logpdf(per_mode, modes.weights, truth)  # (m, n_steps)
    # The mixture's samples: sample j of strategy pick[j] (distinct j, so distinct draws).
    rng = np.random.default_rng([seed, 1])
    pick = rng.choice(k, size=n_samples, p=modes.weights)
    mix = per_mode[:, pick, np.arange(n_samples)]  # (m, n_samples, n_steps, 3)
    dist = np.linalg.norm(mix[:, :K_BEST] - truth[:, None], axis=-1)  # (m, K, n_steps)
    lo, hi = np.quantile(mix, [(1 - INTERVAL) / 2, (1 + INTERVAL) / 2], axis=1, method=QUANTILE_METHOD)
    best = int(np.argmax(modes.weights))
    return ScoreSums(
        nll=float(nll.sum()),
        points=int(nll.size),
        ade=float(dist.mean(axis=-1).min(axis=1).sum()),
        fde=float(dist[..., -1].min(axis=1).sum()),
        segments=m,
        mode_sq=float(np.sum((means[:, best] - truth) ** 2)),
        covered=int(np.sum((truth >= lo) & (truth <= hi))),
        coords=int(truth.size),
    )


def mixture_logpdf(samples: Array, weights: Array, truth: Array) -> Array:
    """Log density ``(m, n_steps)`` of ``truth (m, n_steps, 3)`` under, per step, the mixture over
    strategies of Gaussians fitted to ``samples (m, k, n, n_steps, 3)`` (plus the variance floor)."""
    mu = samples.mean(axis=2)  # (m, k, n_steps, 3)
    d = samples - mu[:, :, None]
    cov = np.einsum("mknsi,mknsj->mksij", d, d) / max(samples.shape[2] - 1, 1)
    cov = cov + VAR_FLOOR_M2 * np.eye(3)
    r = truth[:, None] - mu  # (m, k, n_steps, 3)
    sol = np.linalg.solve(cov, r[..., None])[..., 0]
    _, logdet = np.linalg.slogdet(cov)
    log_n = -0.5 * (np.sum(r * sol, axis=-1) + logdet + 3 * np.log(2 * np.pi))  # (m, k, n_steps)
    a = log_n + np.log(np.asarray(weights, dtype=float))[None, :, None]
    top = a.max(axis=1)
    return np.asarray(top + np.log(np.exp(a - top[:, None]).sum(axis=1)))
