"""Demonstrated strategies: groups of demonstrations that solve the task the same way.

Workers do not all install a tile the same way: the 2x2 tile passes the opening yawed about +45 or
-45 degrees, from one corner of the cell or another (four ways in all). Demonstrations of one way
differ by centimetres; demonstrations of two ways by decimetres. A model of the mean of two ways is a
path that no worker took, and it runs through the T-bars. So the demonstrations are grouped first, by
how they move where the tile meets the grid (the ``primitives`` of :func:`find_strategies`, in the
target cell's frame), and every primitive model is conditioned on the group (a one-hot, appended to
its context): the policy then rolls out one demonstrated way, chosen at run time.

Grouping is complete-linkage agglomerative clustering (scipy) of the demonstrations' RMS position
distance over those primitives, cut at ``threshold_m``: every two demonstrations of a group are
closer than the threshold, so a group never chains two ways together through intermediate demos.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import cast

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

DEFAULT_PRIMITIVES = ("tilt", "insert")


def pairwise_rms(features: Array) -> Array:
    """RMS position distance ``(n, n)`` between demos; ``features (n, steps, 3)``."""
    from scipy.spatial.distance import squareform

    return cast(Array, squareform(condensed_rms(features)))


def condensed_rms(features: Array) -> Array:
    """:func:`pairwise_rms` in scipy's condensed form ``(n (n - 1) / 2,)``, what linkage takes: one
    distance per pair, in memory of that size (the pairs' differences are never all held at once)."""
    from scipy.spatial.distance import pdist

    f = np.asarray(features, dtype=float)
    n, steps = f.shape[:2]
    return cast(Array, np.sqrt(pdist(f.reshape(n, -1), "sqeuclidean") / steps))


def find_strategies(
    segments: Mapping[str, Mapping[str, Array]],
    primitives: Sequence[str] = DEFAULT_PRIMITIVES,
    threshold_m: float = 0.15,
) -> dict[str, int]:
    """Strategy label per demo: ``segments[demo_id][primitive] = traj (n_steps, >= 3)`` cell frame.

    Labels are ``0..k-1``, numbered by group size (0 = the most demonstrated way; ties by the first
    demo in ``segments`` order), so they are stable for the same data. Only the ``primitives`` that
    every demo has are compared (a demo's first segment of each); with none in common, or
    ``threshold_m <= 0``, every demo is strategy 0.
    """
    ids = list(segments)
    if not ids:
        return {}
    common = [p for p in primitives if all(p in segments[d] for d in ids)]
    if len(ids) == 1 or not common or threshold_m <= 0:
        return {d: 0 for d in ids}
    feats = np.stack(
        [np.concatenate([np.asarray(segments[d][p], dtype=float)[:, :3] for p in common]) for d in ids]
    )
    from scipy.cluster.hierarchy import fcluster, linkage

    z = linkage(condensed_rms(feats), method="complete")
    raw = fcluster(z, t=threshold_m, criterion="distance")
    first: dict[int, int] = {}
    for i, r in enumerate(raw):
        first.setdefault(int(r), i)
    sizes = {r: int(np.sum(raw == r)) for r in first}
    order = sorted(first, key=lambda r: (-sizes[r], first[r]))
    rank = {r: k for k, r in enumerate(order)}
    return {d: rank[int(r)] for d, r in zip(ids, raw, strict=True)}


def one_hot(label: int | None, n: int) -> Array:
    """The context columns of strategy ``label`` among ``n`` (none when ``n <= 1``)."""
    if n <= 1:
        return np.zeros(0)
    if label is None or not 0 <= int(label) < n:
        raise ValueError(f"strategy {label!r} is not one of 0..{n - 1}")
    v = np.zeros(n)
    v[int(label)] = 1.0
    return v
