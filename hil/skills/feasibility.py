"""How far a tile's path passes into the T-bars of its cell, in the cell frame, for many paths at once.

The policy's own check of its samples (:class:`hil.skills.policy.HILPolicy`): a primitive that
takes the tile through the grid (``tilt``, ``insert``, ``level``) must stay as clear of the T-bars as
the demonstrations of it did. This needs no robot and no task: in the cell frame
(:meth:`hil.task.Task.T_world_cell`, origin at the cell centre on the flange plane, axes along the
grid) every cell of a tile size has the same four T-bars around it (flange and web boxes,
:mod:`hil.task`), and the tile is a box of the size's side and thickness.

Penetration is the separating-axis overlap of two boxes (the 15 axes of a box pair): the smallest
overlap over the axes, which for convex boxes is the depth one must move them apart (m, positive =
overlapping). A negative value is a separation (a lower bound of the distance).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.geometry import quat_to_matrix
from hil.task import FLANGE_THICKNESS, FLANGE_WIDTH, TILES, WEB_HEIGHT, WEB_THICKNESS, TileSpec

Array = NDArray[np.float64]

# Primitives in which the tile passes through the grid: the policy's check here, and the robot's
# clear_grid (hil.robot.clearance), keep it off the T-bars; in lower/release the tile rests on the
# flanges by design.
GRID_PRIMITIVES = ("tilt", "insert", "level")


def spec_for_side(side_m: float) -> TileSpec:
    """The tile size whose side is nearest ``side_m`` (a primitive context's first column)."""
    return min(TILES.values(), key=lambda s: abs(s.side - float(side_m)))


def cell_bars(spec: TileSpec) -> tuple[Array, Array]:
    """Centres ``(8, 3)`` and half extents ``(8, 3)`` of the flange and web boxes on the four edges of
    a cell of ``spec``, cell frame; each bar runs a pitch beyond the cell on both sides."""
    p = spec.pitch
    fw, ft, wt, wh = FLANGE_WIDTH / 2, FLANGE_THICKNESS / 2, WEB_THICKNESS / 2, WEB_HEIGHT / 2
    length = 1.5 * p
    centres, halves = [], []
    for s in (-0.5 * p, 0.5 * p):
        centres += [(s, 0.0, -ft), (0.0, s, -ft), (s, 0.0, wh), (0.0, s, wh)]
        halves += [(fw, length, ft), (length, fw, ft), (wt, length, wh), (length, wt, wh)]
    return np.array(centres), np.array(halves)


def grid_penetration(poses_cell: ArrayLike, spec: TileSpec) -> Array:
    """Deepest penetration (m) of a ``spec`` tile into its cell's T-bars along each path:
    ``poses_cell (..., n, 7)`` (cell frame, scalar-last quaternions) -> ``(...)``. Positive: the tile
    passes that deep into a bar; negative: it stays at least that clear of all of them."""
    pose = np.asarray(poses_cell, dtype=float)
    lead, n = pose.shape[:-2], pose.shape[-2]
    pose = pose.reshape(-1, 7)
    c1, R1 = pose[:, :3], quat_to_matrix(pose[:, 3:7])  # (N, 3), (N, 3, 3): columns are the tile axes
    h1 = np.array([spec.side / 2, spec.side / 2, spec.thickness / 2])
    c2, h2 = cell_bars(spec)
    tile_axes = np.moveaxis(R1, -1, -2)  # (N, 3 axes, 3)
    world = np.broadcast_to(np.eye(3), (len(pose), 3, 3))
    cross = np.cross(tile_axes[:, :, None, :], np.eye(3)[None, None, :, :]).reshape(len(pose), 9, 3)
    norm = np.linalg.norm(cross, axis=-1, keepdims=True)
    valid = np.concatenate([np.ones((len(pose), 6), bool), norm[..., 0] > 1e-9], axis=1)  # (N, 15)
    axes = np.concatenate([tile_axes, world, cross / np.maximum(norm, 1e-12)], axis=1)  # (N, 15, 3)
    r1 = np.abs(axes @ R1) @ h1  # (N, 15): the tile's half width along each axis
    r2 = np.abs(axes) @ h2.T  # (N, 15, 8): each bar's (the bars are axis-aligned)
    d = np.abs(np.einsum("nak,nbk->nab", axes, c2[None, :, :] - c1[:, None, :]))  # (N, 15, 8)
    overlap = np.where(valid[..., None], r1[..., None] + r2 - d, np.inf)
    depth = overlap.min(axis=1).max(axis=1)  # smallest overlap over the axes, deepest over the bars
    out: Array = depth.reshape(*lead, n).max(axis=-1)
    return out
