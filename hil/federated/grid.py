"""Grid clearance: which tile poses overlap a T-bar of a task's ceiling grid (vectorised).

Poses are world-frame ``(P, 7)`` ``(x, y, z, qx, qy, qz, qw)`` (metres, scalar-last quaternions) of
the tile's centre; the test runs in the task's grid frame (``Task.T_world_grid``), where every T-bar
is an axis-aligned box. Inflation and tolerance are metres, per pose ``(P,)`` or one for all.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from hil.geometry import Array, quat_to_matrix
from hil.task import FLANGE_THICKNESS, WEB_HEIGHT, Task


def _grid_boxes(task: Task) -> tuple[Array, Array]:
    """T-bar boxes in the grid frame: centres ``(B, 3)``, half extents ``(B, 3)`` (axis-aligned there)."""
    from hil.geometry import se3_inv, transform_points

    boxes = task.tbars()
    c = np.array([b.center for b in boxes], dtype=float)
    h = np.array([b.half_extents for b in boxes], dtype=float)
    return transform_points(se3_inv(task.T_world_grid), c), h


def tiles_hit_grid(
    pose_world: Array, inflate: Array | float, task: Task, tol: Array | float = 1e-6, chunk: int = 20000
) -> NDArray[np.bool_]:
    """Vectorised :func:`hil.task.tile_hits_grid`: which tile poses ``(P, 7)`` overlap a T-bar.

    ``inflate (P,)`` m per pose, ``tol (P,)`` m: penetration up to ``tol`` is touching, not a
    collision. Same separating-axis test (15 axes) done in the grid frame, where every T-bar is axis-aligned; poses whose tile cannot
    reach the grid's height band are skipped first. Cross-checked against the scalar version in
    tests. Returns ``(P,)`` bool.
    """
    from hil.geometry import se3_inv

    pose_world = np.asarray(pose_world, dtype=float)
    P = len(pose_world)
    hit = np.zeros(P, dtype=bool)
    if P == 0:
        return hit
    spec = task.spec
    T_grid_world = se3_inv(task.T_world_grid)
    c1 = pose_world[:, :3] @ T_grid_world[:3, :3].T + T_grid_world[:3, 3]
    R1 = np.einsum("ij,njk->nik", T_grid_world[:3, :3], quat_to_matrix(pose_world[:, 3:7]))
    inflate = np.broadcast_to(np.asarray(inflate, dtype=float), (P,))
    tol_all = np.broadcast_to(np.asarray(tol, dtype=float), (P,))
    h1 = np.stack([np.full(P, spec.side / 2), np.full(P, spec.side / 2), np.full(P, spec.thickness / 2)], 1)
    h1 = h1 + inflate[:, None]
    z_ext = np.sum(np.abs(R1[:, 2, :]) * h1, axis=1)
    reach = np.linalg.norm(h1, axis=1)
    bc, bh = _grid_boxes(task)
    lo, hi = (bc - bh).min(axis=0), (bc + bh).max(axis=0)
    near = (c1[:, 2] - z_ext < WEB_HEIGHT) & (c1[:, 2] + z_ext > -FLANGE_THICKNESS)
    near &= np.all((c1[:, :2] + reach[:, None] > lo[:2]) & (c1[:, :2] - reach[:, None] < hi[:2]), axis=1)
    idx = np.flatnonzero(near)
    eye = np.eye(3)
    for s in range(0, len(idx), chunk):
        sel = idx[s : s + chunk]
        c, R, h = c1[sel], R1[sel], h1[sel]
        # Candidate axes (n, 15, 3): box axes, tile axes, and their cross products.
        tile_axes = np.swapaxes(R, 1, 2)  # rows = tile axes in grid frame
        cross = np.cross(eye[None, :, None, :], tile_axes[:, None, :, :]).reshape(len(sel), 9, 3)
        axes = np.concatenate([np.broadcast_to(eye, (len(sel), 3, 3)), tile_axes, cross], axis=1)
        norm = np.linalg.norm(axes, axis=2, keepdims=True)
        valid = norm[..., 0] > 1e-9
        axes = axes / np.where(norm > 1e-9, norm, 1.0)
        r1 = np.sum(h[:, None, :] * np.abs(np.einsum("nak,nik->nai", axes, tile_axes)), axis=2)  # (n, 15)
        r2 = np.einsum("bk,nak->nba", bh, np.abs(axes))  # (n, B, 15)
        d = np.einsum("nbk,nak->nba", bc[None, :, :] - c[:, None, :], axes)  # (n, B, 15)
        separated = (np.abs(d) > r1[:, None, :] + r2 - tol_all[sel, None, None]) & valid[:, None, :]
        hit[sel] = np.any(~np.any(separated, axis=2), axis=1)
    return hit
