"""The DTEC's collision signal: does the tile's collider touch the ceiling grid's T-bars?

The training environment surrounds the tile with a collider :data:`COLLIDER_INFLATE_M` larger than
the tile on every side and raises the collision signal while it overlaps a T-bar (exact
separating-axis test, :func:`hil.task.tile_hits_grid`). Resting on the flanges is intended during
``lower`` and ``release``, so these use the bare tile; during ``approach`` no tile is held.

Frames and units: metres; world frame (right-handed, z up); tile poses ``(n, 7)``
``(x, y, z, qx, qy, qz, qw)`` (scalar-last), primitive labels ``(n,)``, signal ``(n,)`` bool.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from hil.geometry import Array, quat_to_matrix, rot_z
from hil.task import FLANGE_THICKNESS, WEB_HEIGHT, Task, tile_hits_grid

COLLIDER_INFLATE_M = 0.01
"""The DTEC's collider around the tile is 1 cm larger than the tile (the contract's collision signal)."""

# Primitives during which the tile is in the hand (or resting in the grid): collision is checked
# only then; during ``approach`` the tracked pose is the empty palm.
_TILE_HELD = frozenset(
    {"grasp", "lift", "transport", "adjust", "tilt", "insert", "level", "lower", "release"}
)
# Resting on the flanges is intended in these, so they use the un-inflated tile.
_UNINFLATED = frozenset({"lower", "release"})


def collision_signal(pose_world: Array, labels: NDArray[np.str_], task: Task) -> NDArray[np.bool_]:
    """The DTEC collision signal ``(n,)`` for world tile poses ``(n, 7)`` and primitive labels ``(n,)``.

    True where the tile's collider, inflated by :data:`COLLIDER_INFLATE_M` (un-inflated during
    ``lower``/``release``, where resting on the flanges is intended), overlaps a T-bar. Samples where no
    tile is held (``approach``) are False.
    """
    boxes = task.tbars()
    spec = task.spec
    inflate = np.where(np.isin(labels, list(_UNINFLATED)), 0.0, COLLIDER_INFLATE_M)
    # Exact pre-filter: every T-bar lies in the band [-flange thickness, web height] about the flange
    # plane, so a tile whose (inflated) vertical extent misses that band cannot touch any of them.
    R = quat_to_matrix(pose_world[:, 3:])
    half = np.stack([spec.side / 2 + inflate, spec.side / 2 + inflate, spec.thickness / 2 + inflate], axis=1)
    z_half = np.sum(np.abs(R[:, 2, :]) * half, axis=1)
    dz = pose_world[:, 2] - task.location[2]
    near = (dz + z_half > -FLANGE_THICKNESS) & (dz - z_half < WEB_HEIGHT) & np.isin(labels, list(_TILE_HELD))
    # World AABBs: a box pair whose AABBs are apart cannot overlap, so only the rest go to the exact
    # separating-axis test; identical poses (dwells) are tested once.
    box_c = np.array([b.center for b in boxes])
    box_h = np.array([np.abs(rot_z(b.yaw)) @ np.asarray(b.half_extents) for b in boxes])
    out = np.zeros(len(pose_world), dtype=bool)
    seen: dict[bytes, bool] = {}
    for k in np.flatnonzero(near):
        key = pose_world[k].tobytes() + inflate[k].tobytes()
        if key not in seen:
            tile_h = np.abs(R[k]) @ half[k]
            apart = np.any(np.abs(box_c - pose_world[k, :3]) > box_h + tile_h, axis=1)
            cand = [b for b, a in zip(boxes, apart, strict=True) if not a]
            seen[key] = bool(cand) and tile_hits_grid(
                pose_world[k], task, inflate=float(inflate[k]), boxes=cand
            )
        out[k] = seen[key]
    return out
