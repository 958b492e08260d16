"""The closed-form context trend of the reactive models, its gate, its posterior, and latent spreads.

With a handful of demos per primitive the conditional mean is a linear trend in the standardised
context (ridge regression, the penalty chosen by leave-one-out: :func:`ridge_fit`), with the group
indicator columns (``free``, e.g. the demonstrated strategy's one-hot) partially pooled
(:func:`pool_groups`), followed only as far as the training contexts reach (:func:`trend_gate`,
:func:`gated_trend`), and with its own uncertainty for predictive samples (:func:`trend_posterior`,
:func:`trend_draws`). Also the VAE's sampling spreads from the demos' posteriors
(:func:`aggregate_scale`, :func:`group_scales`).

Arrays: ``c (n, n_ctx)`` standardised contexts, ``y (n, k)`` targets (flattened standardised
trajectories or latents), ``B (n_ctx + 1, k)`` slopes then intercept.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import numpy as np
from numpy.typing import NDArray

from hil.skills.storage import unprefixed

Array = NDArray[np.float64]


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
        return cast(Array, np.linalg.solve(A, X.T @ y)), cast(Array, np.linalg.solve(A, X.T))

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
    - ``dof``: the noise estimate's degrees of freedom, ``n - 1``. The noise is estimated, not known:
      under its conjugate posterior a new demonstration is Student-t with ``dof`` degrees of
      freedom about the trend, not Gaussian (see :func:`noise_scales`).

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
        "dof": np.array([float(dof)]),
    }


def noise_scales(post: dict[str, Array], m: int, rng: np.random.Generator) -> Array:
    """``m`` draws of ``sigma / sigma_hat`` under the noise's conjugate posterior
    (``dof * sigma_hat^2 / sigma^2 ~ chi^2(dof)``): a sample's whole deviation from the trend
    estimate, the demos' spread and the trend's own error together, times one of these is a draw
    of the Student-t posterior predictive (few demos: heavier tails than a Gaussian, which with
    ``dof`` = 4 puts a 90 % interval at 1.30x the Gaussian's width). Ones for a model saved without
    ``dof``."""
    if "dof" not in post:
        return np.ones(m)
    dof = float(post["dof"][0])
    return np.sqrt(dof / rng.chisquare(dof, m))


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
    h: Array = np.maximum(np.einsum("ij,jk,ik->i", X, post["Ainv"], X), 0.0) + float(post["h_bar"][0])
    e = rng.standard_normal((c.shape[0], post["resid"].shape[0]))
    return np.sqrt(h)[:, None] * (e @ post["resid"])


POST_KEYS = ("Ainv", "resid", "h_bar", "dof")  # dof: absent in models saved before it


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
