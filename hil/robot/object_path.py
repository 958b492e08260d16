"""Object paths: the tile's pose over time, and what a trial does to one before the robot follows it.

Frames and units: world frame (z up), metres, radians, seconds; poses ``(n, 7)`` = position + unit
quaternion, scalar-last ``(x, y, z, qx, qy, qz, qw)``. An *object path* (:class:`ObjectPath`) is
robot independent (from a demonstration or a learned policy's rollout). The robot holds the tile at
its centre with tool z up (the TCP frame = the tile frame; :mod:`hil.robot.kinematics` adds the
TCP offset), so the path is the TCP path.

The trial variations (:func:`retarget_start`: the on-site pick-up pose; :func:`offset_after_pickup`:
a robot-to-grid calibration error), the paper's smoothing and resampling at the control rate
(:func:`control_path`) and the vertical final approach onto the flanges (:func:`final_approach`)
map an object path to another one on the same time grid (``t (n,)`` unchanged, except for
:meth:`ObjectPath.resample` and :meth:`ObjectPath.held`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.config import ExecuteParams, TrajectoryParams
from hil.geometry import Array, matrix_to_quat, quat_mul, quat_to_matrix, rot_z, slerp
from hil.task import Task

# Primitives during which the tracked pose is the empty hand, not the tile: the robot skips them.
_HAND_ONLY = frozenset({"approach"})
# Primitives where the tile comes down onto the flanges and is let go (final_approach).
_PLACE_PRIMITIVES = ("lower", "release")


@dataclass
class ObjectPath:
    """A tile trajectory: ``t (n,)`` s, ``pose_world (n, 7)``, ``primitive (n,)`` names."""

    t: Array
    pose_world: Array
    primitive: NDArray[np.str_]

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=float)
        self.pose_world = np.asarray(self.pose_world, dtype=float)
        self.primitive = np.asarray(self.primitive).astype(str)
        n = len(self.t)
        if self.pose_world.shape != (n, 7) or self.primitive.shape != (n,):
            raise ValueError(
                f"object path: t {self.t.shape}, pose_world {self.pose_world.shape}, primitive "
                f"{self.primitive.shape} do not agree (need (n,), (n, 7), (n,))"
            )
        if n < 2 or np.any(np.diff(self.t) <= 0):
            raise ValueError("object path: need >= 2 samples with strictly increasing t")

    def first(self, name: str) -> int | None:
        """Index of the first sample of primitive ``name`` (None if absent)."""
        idx = np.flatnonzero(self.primitive == name)
        return int(idx[0]) if len(idx) else None

    def held(self) -> ObjectPath:
        """The part where the tile is in the hand (drops the empty-hand ``approach``)."""
        keep = ~np.isin(self.primitive, list(_HAND_ONLY))
        if keep.sum() < 2:
            raise ValueError("object path has no tile-held samples (only 'approach')")
        return ObjectPath(self.t[keep] - self.t[keep][0], self.pose_world[keep], self.primitive[keep])

    def resample(self, rate_hz: float) -> ObjectPath:
        """Resample at ``rate_hz`` (linear positions, slerp orientations, labels by nearest-earlier)."""
        from hil.trajectory import interpolate_poses

        tn = np.arange(self.t[0], self.t[-1], 1.0 / rate_hz)
        if tn[-1] < self.t[-1] - 1e-9:
            tn = np.append(tn, self.t[-1])
        idx = np.clip(np.searchsorted(self.t, tn + 1e-9, side="right") - 1, 0, len(self.t) - 1)
        return ObjectPath(tn, interpolate_poses(self.t, self.pose_world, tn), self.primitive[idx])


def demo_path(demo: Any) -> ObjectPath:
    """The noise-free object path of a :class:`hil.capture.demonstrator.Demonstration`."""
    return ObjectPath(demo.t, demo.pose_world, demo.primitive_labels())


def rollout_path(rollout: Any) -> ObjectPath:
    """The object path of a policy :class:`hil.skills.policy.Rollout`."""
    return ObjectPath(rollout.t, rollout.pose_world, rollout.primitive)


def stand_pose(ep: ExecuteParams, task: Task, offset: Array | None = None, yaw: float = 0.0) -> Array:
    """The tile's pose ``(7,)`` on the robot's pick-up stand (``execute.stand``, level), world.

    ``offset`` ``(3,)`` m and ``yaw`` rad perturb it (the on-site pick-up variation).
    """
    p = np.asarray(ep.stand, dtype=float).copy()
    if offset is not None:
        p = p + np.asarray(offset, dtype=float)
    return np.concatenate([p, matrix_to_quat(rot_z(task.yaw + yaw))])


# ---------------------------------------------------------------------------------- trial variations
def _blend_weight(path: ObjectPath) -> Array:
    """1 at the pick-up, falling smoothly to 0 at the end of ``transport`` (before the grid)."""
    end = path.first("tilt")
    if end is None:
        end = path.first("insert")
    if end is None or end == 0:
        end = max(1, len(path.t) // 3)
    s = np.clip(np.arange(len(path.t)) / end, 0.0, 1.0)
    return 1.0 - (3 * s**2 - 2 * s**3)


def retarget_start(path: ObjectPath, start_pose: Array) -> ObjectPath:
    """Move a path's pick-up to ``start_pose (7,)``; the difference fades out before the grid.

    Position and yaw differences are blended with a smooth weight (1 at the pick-up, 0 from the start
    of ``tilt``), so the installation part of the path is untouched. Used for replays and for policy
    rollouts (rolled out from the worker's stand, where the skills were learned).
    """
    w = _blend_weight(path)
    start_pose = np.asarray(start_pose, dtype=float)
    dp = start_pose[:3] - path.pose_world[0, :3]
    R0, R1 = quat_to_matrix(path.pose_world[0, 3:7]), quat_to_matrix(start_pose[3:7])
    dyaw = math.atan2(R1[1, 0], R1[0, 0]) - math.atan2(R0[1, 0], R0[0, 0])
    dyaw = (dyaw + math.pi) % (2 * math.pi) - math.pi
    out = path.pose_world.copy()
    out[:, :3] += w[:, None] * dp
    qz = np.stack([np.zeros_like(w), np.zeros_like(w), np.sin(w * dyaw / 2), np.cos(w * dyaw / 2)], axis=1)
    out[:, 3:7] = quat_mul(qz, out[:, 3:7])
    return ObjectPath(path.t, out, path.primitive)


def offset_after_pickup(path: ObjectPath, delta: Array) -> ObjectPath:
    """Shift the grid-side part of a path by ``delta (3,)`` m: a robot-to-grid calibration error.

    The pick-up (seen by the robot directly) is not shifted; the shift fades in until ``tilt``.
    """
    w = 1.0 - _blend_weight(path)
    out = path.pose_world.copy()
    out[:, :3] += w[:, None] * np.asarray(delta, dtype=float)
    return ObjectPath(path.t, out, path.primitive)


# ---------------------------------------------------------------------------------- as executed
def smooth_path(path: ObjectPath, cfg: TrajectoryParams) -> ObjectPath:
    """The paper's adaptive smoothing before execution (:func:`hil.trajectory.smooth`)."""
    from hil.trajectory import smooth

    return ObjectPath(path.t, smooth(path.t, path.pose_world, cfg), path.primitive)


def control_path(path: ObjectPath, ep: ExecuteParams, tp: TrajectoryParams) -> ObjectPath:
    """``path`` as the robot executes it: smoothed (unless ``trajectory.filter: none``), then
    resampled at ``execute.control_rate_hz``."""
    if tp.filter != "none":
        path = smooth_path(path, tp)
    return path.resample(ep.control_rate_hz)


def final_approach(path: ObjectPath, height_m: float) -> ObjectPath:
    """Make the last ``height_m`` (m) of the descent onto the flanges a straight vertical move.

    Between the T-bar webs a 2x2 tile has ~2.3 mm of play per side, but a learned ``lower`` still
    drifts a few millimetres (and a fraction of a degree of yaw) on its way down to its own end pose,
    so a corner can meet a web's top edge and a stiff position-controlled arm then drives the tile
    down onto it (the tile tilts in the grasp, is forced through the web, and on release ends up
    wedged on it). As in any peg-in-hole insertion, the robot instead aligns first and then
    inserts: in ``lower``/``release``, where the tile is less than ``height_m`` above the path's
    final (release) pose, its horizontal position and orientation are those of that final pose;
    over the next ``height_m`` above it they blend in smoothly (smoothstep in height, held monotone
    in time), so the alignment happens above the webs. Only the path's own end pose is used (no
    target, no grid measurement); heights are unchanged. ``height_m`` <= 0 returns the path as is.
    """
    idx = np.flatnonzero(np.isin(path.primitive, _PLACE_PRIMITIVES))
    if height_m <= 0 or len(idx) == 0:
        return path
    pose = path.pose_world.copy()
    end = pose[-1]
    above = pose[idx, 2] - end[2]
    s = np.clip((2.0 * height_m - above) / height_m, 0.0, 1.0)
    w = np.maximum.accumulate(3 * s**2 - 2 * s**3)  # 0 at 2h above the end, 1 from h above it on
    pose[idx, :2] += w[:, None] * (end[:2] - pose[idx, :2])
    for j, wi in zip(idx, w, strict=True):
        if wi > 0:
            pose[j, 3:7] = slerp(pose[j, 3:7], end[3:7], np.array([wi]))[0]
    return ObjectPath(path.t, pose, path.primitive)
