"""Task-parameter transforms: map a demonstration recorded at a source task to a target task.

Frames: ``world`` (z up, metres) and the grid frame of a task (``Task.T_world_grid``: origin at the
upper-left corner of cell 0, rotated by the task's yaw). Transforms are ``(4, 4)`` homogeneous
matrices ``T_target_source`` acting on world coordinates; poses are ``(n, 7)``
``(x, y, z, qx, qy, qz, qw)``, quaternions scalar-last. ``eq1`` is the paper's Eq. 1 (translation by
new minus old location), ``se3`` the rigid map between the two grids (equal to Eq. 1 for equal yaw).
Also :class:`AssemblyError`, the package's error for datasets that cannot be assembled.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.config import DatasetSpec
from hil.geometry import Array, make_transform, matrix_to_quat, normalize_quat, quat_mul
from hil.task import Task


class AssemblyError(ValueError):
    """A dataset that cannot be assembled; the message names the dataset, file or demos and why."""


def eq1_transform(source_location: Sequence[float], target_location: Sequence[float]) -> Array:
    """The paper's Eq. 1 as a ``(4, 4)`` transform: translation by ``target - source`` (world, m)."""
    return make_transform(
        t=np.asarray(target_location, dtype=float) - np.asarray(source_location, dtype=float)
    )


def se3_transform(source: Task, target: Task) -> Array:
    """Rigid map ``(4, 4)`` of world coordinates from ``source``'s grid to ``target``'s grid."""
    from hil.geometry import se3_inv

    return target.T_world_grid @ se3_inv(source.T_world_grid)


def task_transform(kind: str, source: Task, target: Task) -> Array:
    """``T_target_source (4, 4)`` for ``kind`` ``"eq1"`` or ``"se3"`` (see module docstring)."""
    if kind == "eq1":
        return eq1_transform(source.location, target.location)
    if kind == "se3":
        return se3_transform(source, target)
    raise AssemblyError(f"assemble.transform must be 'eq1' or 'se3', got {kind!r}")


def transform_record(kind: str, source: Task, target: Task) -> dict[str, Any]:
    """JSON record of a demo's transform: kind, source/target task parameters, the 4x4 matrix."""
    return {
        "kind": kind,
        "source": source.as_dict(),
        "target": target.as_dict(),
        "matrix": np.round(task_transform(kind, source, target), 12).tolist(),
    }


def apply_transform(T: Array, pose: Array, index: NDArray[np.intp] | None = None) -> Array:
    """Poses ``(n, 7)`` mapped by one ``T (4, 4)``, or by ``T[index[i]]`` for ``T (k, 4, 4)``, ``index (n,)``.

    With ``index`` the rotation's quaternion is computed once per distinct transform, not per row.
    """
    T = np.asarray(T, dtype=float)
    pose = np.asarray(pose, dtype=float)
    if T.ndim == 2:
        T, index = T[None], np.zeros(len(pose), dtype=np.intp)
    elif index is None:
        index = np.arange(len(pose))
    qT = matrix_to_quat(T[:, :3, :3])
    p = np.einsum("nij,nj->ni", T[index, :3, :3], pose[:, :3]) + T[index, :3, 3]
    q = quat_mul(qT[index], pose[:, 3:7])
    return np.concatenate([p, normalize_quat(q)], axis=1)


def target_task_for(source: Task, spec: DatasetSpec) -> Task:
    """The target task of a demo: the dataset's location and yaw, the demo's tile size and cells."""
    return Task(
        location=tuple(float(v) for v in spec.target),  # type: ignore[arg-type]
        tile=source.tile,
        n_cells=source.n_cells,
        yaw=float(np.deg2rad(spec.target_yaw_deg)),
    )
