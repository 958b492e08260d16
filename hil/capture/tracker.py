"""The tracking system of the simulated DTEC: what a VIVE-style tracker reports for true poses.

The tracker's readings differ from the truth by the room's smooth distortion (:class:`RoomDistortion`,
one field per room, seeded by :func:`room_seed_for` of the site), jitter, occasional glitches (jumps)
and dropouts in short bursts (:func:`track`). Demonstrations and calibration recordings draw motion,
tracker noise and the recording clock from independent seeded streams (:func:`_rngs`), so noise
settings never change the motion, and start at a reproducible time (:func:`_start_time`).

Frames and units: metres, radians, seconds; poses ``(n, 7)`` ``(x, y, z, qx, qy, qz, qw)``
(scalar-last); transforms ``(4, 4)``.
- ``world``: right-handed, z up (see :mod:`hil.task`).
- DTEC: the Unity frame of the training environment (left-handed, y up). :func:`track` expresses the
  true pose in Unity coordinates, perturbs it there and maps it to ROS as ROS# does
  (:func:`hil.geometry.unity_to_ros_pose`); the result is the "ROS-mapped DTEC frame", related to the
  world by :func:`T_world_dtec`. This is what bags hold and what calibration must recover.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np
from numpy.typing import NDArray

from hil.config import DtecFrame, TrackerNoise
from hil.geometry import (
    Array,
    axis_angle_to_quat,
    make_transform,
    normalize_quat,
    quat_mul,
    ros_to_unity_pose,
    rot_z,
    se3_inv,
    transform_poses,
    unity_to_ros_pose,
)

_START_EPOCH = datetime(2025, 1, 6, 8, 0, 0, tzinfo=UTC)


def T_world_dtec(dtec: DtecFrame) -> Array:
    """``(4, 4)`` world from the ROS-mapped DTEC frame: yaw ``dtec.yaw_deg`` about world z, then origin."""
    return make_transform(rot_z(np.deg2rad(dtec.yaw_deg)), dtec.origin)


def room_seed_for(site: str) -> int:
    """A stable room seed from a site name, so demos and calibrations of one site share a distortion."""
    return zlib.crc32(site.encode("utf-8"))


@dataclass(frozen=True)
class RoomDistortion:
    """A smooth systematic position error of the tracking system over the room (world frame).

    Random Fourier features of a Gaussian process with an RBF kernel: ``K`` cosines with wave vectors
    ``~ N(0, I / length^2)``, so the field varies over ~``length_m`` and each axis has std ~``amplitude_m``.
    """

    omega: Array  # (K, 3) rad/m
    phase: Array  # (K,)
    weight: Array  # (K, 3) m

    @classmethod
    def create(cls, room_seed: int, amplitude_m: float, length_m: float, k: int = 16) -> RoomDistortion:
        """The distortion field of room ``room_seed`` (deterministic in the seed)."""
        rng = np.random.default_rng([room_seed, 0xD157])
        omega = rng.normal(size=(k, 3)) / length_m
        phase = rng.uniform(0.0, 2 * np.pi, size=k)
        weight = rng.normal(size=(k, 3)) * amplitude_m * np.sqrt(2.0 / k)
        return cls(omega=omega, phase=phase, weight=weight)

    def __call__(self, p_world: Array) -> Array:
        """Displacement ``(n, 3)`` (m, world frame) at world positions ``(n, 3)``."""
        return np.cos(np.asarray(p_world) @ self.omega.T + self.phase) @ self.weight


def _small_rotations(rng: np.random.Generator, n: int, sigma_rad: float) -> Array:
    """``(n, 4)`` quaternions of random small rotations, rotation vector ~ N(0, sigma^2 I)."""
    rv = rng.normal(scale=sigma_rad, size=(n, 3))
    ang = np.linalg.norm(rv, axis=1)
    axis = np.where(ang[:, None] > 1e-15, rv / np.maximum(ang, 1e-15)[:, None], np.array([0.0, 0.0, 1.0]))
    return axis_angle_to_quat(axis, ang)


def _unit_vectors(rng: np.random.Generator, n: int) -> Array:
    v = rng.normal(size=(n, 3))
    norm: Array = np.linalg.norm(v, axis=1, keepdims=True)
    return v / norm


def track(
    pose_world: Array,
    rng: np.random.Generator,
    noise: TrackerNoise,
    dtec: DtecFrame,
    room_seed: int,
    glitch_rate: float | None = None,
    dropout_rate: float | None = None,
) -> tuple[Array, NDArray[np.bool_], NDArray[np.bool_]]:
    """What the tracker reports for true world poses ``(n, 7)``.

    Returns ``(pose_dtec (n, 7), recorded (n,) bool, glitch (n,) bool)``. The true pose is expressed in
    the DTEC's Unity frame, the room's distortion (a world-frame displacement) and jitter (position,
    per axis ``jitter_m``; orientation, rotation vector ``jitter_rad``) and glitches (jumps of
    ``glitch_m``) are applied there, and the result is mapped to ROS with ROS#'s rule.
    Dropouts come in short bursts (1-5 samples) so that about ``dropout_rate`` of samples are missing.
    """
    n = len(pose_world)
    glitch_rate = noise.glitch_rate if glitch_rate is None else glitch_rate
    dropout_rate = noise.dropout_rate if dropout_rate is None else dropout_rate
    T_dtec_world = se3_inv(T_world_dtec(dtec))
    distortion = RoomDistortion.create(room_seed, noise.distortion_m, noise.distortion_length_m)
    pose_ros = transform_poses(T_dtec_world, pose_world)
    pose_ros[:, :3] += distortion(pose_world[:, :3]) @ T_dtec_world[:3, :3].T
    pose_unity = ros_to_unity_pose(pose_ros)
    pose_unity[:, :3] += rng.normal(scale=noise.jitter_m, size=(n, 3))
    if noise.jitter_rad > 0:
        pose_unity[:, 3:] = quat_mul(pose_unity[:, 3:], _small_rotations(rng, n, noise.jitter_rad))
    glitch = rng.random(n) < glitch_rate
    k = int(glitch.sum())
    if k:
        pose_unity[glitch, :3] += _unit_vectors(rng, k) * noise.glitch_m * rng.uniform(0.5, 1.5, size=(k, 1))
    recorded = np.ones(n, dtype=bool)
    burst_starts = np.flatnonzero(rng.random(n) < dropout_rate / 3.0)
    for s in burst_starts:
        recorded[s : s + int(rng.integers(1, 6))] = False
    pose_dtec = unity_to_ros_pose(pose_unity)
    pose_dtec[:, 3:] = normalize_quat(pose_dtec[:, 3:])
    return pose_dtec, recorded, glitch & recorded


def _rngs(
    seed: int | np.random.Generator,
) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """Independent motion / tracker-noise / clock streams, so noise settings never change the motion."""
    base = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    a, b, c = base.spawn(3)
    return a, b, c


def _start_time(rng: np.random.Generator) -> datetime:
    """A reproducible recording start (within 2025), so the same seed gives the same bag bytes."""
    return datetime.fromtimestamp(_START_EPOCH.timestamp() + int(rng.integers(0, 300 * 86400)), tz=UTC)


def _clock_meta(started: datetime) -> dict[str, object]:
    """The recording start as metadata: ``recorded_at`` (ISO 8601, UTC, ``Z``) and ``start_ns`` (whole s, in ns)."""
    return {
        "recorded_at": started.isoformat().replace("+00:00", "Z"),
        "start_ns": int(started.timestamp()) * 1_000_000_000,
    }
