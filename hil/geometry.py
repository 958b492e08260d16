"""Poses, quaternions and SE(3) helpers: the one place that owns the conventions.

Conventions (see ARCHITECTURE.md):
- Quaternions are scalar-last ``(x, y, z, w)`` everywhere, unit norm, as in ROS, pybullet and
  ``pin.Quaternion(x, y, z, w)``.
- A pose is ``(x, y, z, qx, qy, qz, qw)``: array shape ``(..., 7)``.
- A homogeneous transform ``T_a_b`` is a ``(4, 4)`` (or ``(..., 4, 4)``) array that maps coordinates
  in frame ``b`` to frame ``a``: ``p_a = T_a_b @ p_b``.
- The training environment (Unity) frame is left-handed, y up. It maps to ROS as
  ``p_ros = (z, -x, y)`` of the Unity coordinates; quaternions as ``(-qz, qx, -qy, qw)`` (ROS#).

Every function is vectorised over leading dimensions.
"""

from __future__ import annotations

from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

# p_ros = UNITY_TO_ROS @ p_unity. det = -1: the Unity frame is left-handed.
UNITY_TO_ROS: Array = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def normalize_quat(q: ArrayLike) -> Array:
    """Unit quaternion(s) ``(..., 4)`` with ``w >= 0`` (one canonical sign)."""
    q = np.asarray(q, dtype=float)
    n: Array = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0):
        raise ValueError("zero-norm quaternion")
    q = q / n
    return np.where(q[..., 3:4] < 0, -q, q)


def quat_mul(a: ArrayLike, b: ArrayLike) -> Array:
    """Hamilton product ``a * b`` of scalar-last quaternions ``(..., 4)``."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_conj(q: ArrayLike) -> Array:
    """Conjugate (the inverse of a unit quaternion), ``(..., 4)``."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def quat_to_matrix(q: ArrayLike) -> Array:
    """Rotation matrices ``(..., 3, 3)`` from unit quaternions ``(..., 4)``."""
    q = np.asarray(q, dtype=float)
    x, y, z, w = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def matrix_to_quat(R: ArrayLike) -> Array:
    """Unit quaternions ``(..., 4)`` (w >= 0) from rotation matrices ``(..., 3, 3)``.

    Shepperd's method: picks the numerically largest of w, x, y, z per matrix.
    """
    R = np.asarray(R, dtype=float)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    tr = np.trace(R, axis1=1, axis2=2)
    diag = np.stack([R[:, 0, 0], R[:, 1, 1], R[:, 2, 2], tr], axis=1)
    k = np.argmax(diag, axis=1)
    q = np.empty((R.shape[0], 4))
    for i, Ri in enumerate(R):
        if k[i] == 3:
            s = 2.0 * np.sqrt(max(1.0 + tr[i], 1e-300))
            q[i] = [(Ri[2, 1] - Ri[1, 2]) / s, (Ri[0, 2] - Ri[2, 0]) / s, (Ri[1, 0] - Ri[0, 1]) / s, 0.25 * s]
        elif k[i] == 0:
            s = 2.0 * np.sqrt(max(1.0 + Ri[0, 0] - Ri[1, 1] - Ri[2, 2], 1e-300))
            q[i] = [0.25 * s, (Ri[0, 1] + Ri[1, 0]) / s, (Ri[0, 2] + Ri[2, 0]) / s, (Ri[2, 1] - Ri[1, 2]) / s]
        elif k[i] == 1:
            s = 2.0 * np.sqrt(max(1.0 + Ri[1, 1] - Ri[0, 0] - Ri[2, 2], 1e-300))
            q[i] = [(Ri[0, 1] + Ri[1, 0]) / s, 0.25 * s, (Ri[1, 2] + Ri[2, 1]) / s, (Ri[0, 2] - Ri[2, 0]) / s]
        else:
            s = 2.0 * np.sqrt(max(1.0 + Ri[2, 2] - Ri[0, 0] - Ri[1, 1], 1e-300))
            q[i] = [(Ri[0, 2] + Ri[2, 0]) / s, (Ri[1, 2] + Ri[2, 1]) / s, 0.25 * s, (Ri[1, 0] - Ri[0, 1]) / s]
    return normalize_quat(q).reshape(*shape, 4)


def axis_angle_to_quat(axis: ArrayLike, angle: ArrayLike) -> Array:
    """Quaternion(s) rotating by ``angle`` (rad) about unit ``axis`` ``(..., 3)``."""
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    half = 0.5 * np.asarray(angle, dtype=float)[..., None]
    return np.concatenate([axis * np.sin(half), np.cos(half)], axis=-1)


def quat_angle(a: ArrayLike, b: ArrayLike) -> Array:
    """Rotation angle (rad, in [0, pi]) between orientations ``a`` and ``b`` ``(..., 4)``."""
    d: Array = np.abs(np.sum(normalize_quat(a) * normalize_quat(b), axis=-1))
    return 2.0 * np.arccos(np.clip(d, -1.0, 1.0))


def tilt_angle(q: ArrayLike) -> Array:
    """Angle (rad) between the body z axis of orientation ``q`` and world z: 0 means level."""
    R = quat_to_matrix(q)
    return np.arccos(np.clip(R[..., 2, 2], -1.0, 1.0))


def slerp(a: ArrayLike, b: ArrayLike, s: ArrayLike) -> Array:
    """Spherical interpolation from ``a`` to ``b`` ``(4,)`` at fractions ``s`` ``(n,)`` -> ``(n, 4)``."""
    a = normalize_quat(a)
    b = normalize_quat(b)
    s = np.asarray(s, dtype=float)[..., None]
    dot = float(np.dot(a, b))
    if dot < 0:
        b, dot = -b, -dot
    if dot > 0.9995:
        return normalize_quat(a + s * (b - a))
    theta = np.arccos(dot)
    return cast(Array, (np.sin((1 - s) * theta) * a + np.sin(s * theta) * b) / np.sin(theta))


def pose_to_matrix(pose: ArrayLike) -> Array:
    """Transforms ``(..., 4, 4)`` from poses ``(..., 7)`` ``(x, y, z, qx, qy, qz, qw)``."""
    pose = np.asarray(pose, dtype=float)
    T = np.zeros((*pose.shape[:-1], 4, 4))
    T[..., :3, :3] = quat_to_matrix(pose[..., 3:7])
    T[..., :3, 3] = pose[..., :3]
    T[..., 3, 3] = 1.0
    return T


def matrix_to_pose(T: ArrayLike) -> Array:
    """Poses ``(..., 7)`` from transforms ``(..., 4, 4)``."""
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[..., :3, 3], matrix_to_quat(T[..., :3, :3])], axis=-1)


def make_transform(R: ArrayLike | None = None, t: ArrayLike | None = None) -> Array:
    """A ``(4, 4)`` transform from rotation ``(3, 3)`` and translation ``(3,)``."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = np.asarray(R, dtype=float)
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=float)
    return T


def rot_z(yaw: float) -> Array:
    """Rotation matrix ``(3, 3)`` about z by ``yaw`` rad."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def se3_inv(T: ArrayLike) -> Array:
    """Inverse of rigid transform(s) ``(..., 4, 4)``."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Ti = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    Ti[..., 3, 3] = 1.0
    return Ti


def transform_points(T_a_b: ArrayLike, p_b: ArrayLike) -> Array:
    """Points ``(..., 3)`` from frame b to frame a."""
    T = np.asarray(T_a_b, dtype=float)
    p = np.asarray(p_b, dtype=float)
    return cast(Array, p @ T[:3, :3].T + T[:3, 3])


def transform_poses(T_a_b: ArrayLike, poses_b: ArrayLike) -> Array:
    """Poses ``(n, 7)`` of objects in frame b, expressed in frame a: ``T_a_obj = T_a_b @ T_b_obj``."""
    T = np.asarray(T_a_b, dtype=float)
    poses = np.asarray(poses_b, dtype=float)
    p = transform_points(T, poses[..., :3])
    q = quat_mul(np.broadcast_to(matrix_to_quat(T[:3, :3]), poses[..., 3:7].shape), poses[..., 3:7])
    return np.concatenate([p, normalize_quat(q)], axis=-1)


def unity_to_ros_position(p_unity: ArrayLike) -> Array:
    """Unity (left-handed, y up) positions ``(..., 3)`` -> ROS (right-handed, z up): ``(z, -x, y)``."""
    p = np.asarray(p_unity, dtype=float)
    return np.stack([p[..., 2], -p[..., 0], p[..., 1]], axis=-1)


def ros_to_unity_position(p_ros: ArrayLike) -> Array:
    """Inverse of :func:`unity_to_ros_position`: ``(-y, z, x)``."""
    p = np.asarray(p_ros, dtype=float)
    return np.stack([-p[..., 1], p[..., 2], p[..., 0]], axis=-1)


def unity_to_ros_quat(q_unity: ArrayLike) -> Array:
    """Unity quaternions ``(..., 4)`` -> ROS: ``(-qz, qx, -qy, qw)`` (ROS#'s ``Unity2Ros``).

    The rotation matrix is conjugated by the (improper) axis map, so the vector part transforms as an
    axial vector: ``v_ros = -M v_unity``.
    """
    q = np.asarray(q_unity, dtype=float)
    return np.stack([-q[..., 2], q[..., 0], -q[..., 1], q[..., 3]], axis=-1)


def ros_to_unity_quat(q_ros: ArrayLike) -> Array:
    """Inverse of :func:`unity_to_ros_quat`: ``(qy, -qz, -qx, qw)``."""
    q = np.asarray(q_ros, dtype=float)
    return np.stack([q[..., 1], -q[..., 2], -q[..., 0], q[..., 3]], axis=-1)


def unity_to_ros_pose(pose_unity: ArrayLike) -> Array:
    """Unity poses ``(..., 7)`` -> ROS poses ``(..., 7)``."""
    pose = np.asarray(pose_unity, dtype=float)
    return np.concatenate([unity_to_ros_position(pose[..., :3]), unity_to_ros_quat(pose[..., 3:7])], axis=-1)


def ros_to_unity_pose(pose_ros: ArrayLike) -> Array:
    """ROS poses ``(..., 7)`` -> Unity poses ``(..., 7)``."""
    pose = np.asarray(pose_ros, dtype=float)
    return np.concatenate([ros_to_unity_position(pose[..., :3]), ros_to_unity_quat(pose[..., 3:7])], axis=-1)
