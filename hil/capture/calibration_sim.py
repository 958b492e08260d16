"""Simulated calibration recordings: the tracker held still in a jig at known reference points.

A calibration recording holds the tracker at :func:`hil.task.calibration_points` (a cell's 4 corners,
the T-bar crossings, and its centre) one after the other; the tracker's readings there, against the
points' known world positions, are what :mod:`hil.calibration` fits the DTEC -> world transform (and
the room's distortion) from. The readings go through the same tracker model as the demonstrations
(:func:`hil.capture.tracker.track`), in the same room when the site is the same.

Frames and units: metres, radians, seconds; poses ``(m, 7)`` ``(x, y, z, qx, qy, qz, qw)``
(scalar-last); reference points ``(3,)`` in the world frame (right-handed, z up); readings in the
ROS-mapped DTEC frame (see :mod:`hil.capture.tracker`).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

import numpy as np
from numpy.typing import NDArray

import hil
from hil.capture.tracker import _clock_meta, _rngs, _small_rotations, _start_time, room_seed_for, track
from hil.config import DtecFrame, TrackerNoise
from hil.geometry import Array, matrix_to_quat, normalize_quat, quat_mul, rot_z
from hil.task import Task, calibration_points


@dataclass
class CalibrationRecording:
    """A calibration recording: the tracker held still in a jig at known reference points.

    Attributes:
        t: ``(m,)`` s since the recording start (holds are separated by gaps while the jig moves).
        pose_dtec: ``(m, 7)`` tracker readings, ROS-mapped DTEC frame (jitter, distortion, outliers).
        point_name: ``(m,)`` name of the reference point held at each reading.
        reference: name -> ``(3,)`` world position of each reference point (4 corners + centre).
        holds: ``[(t_start, name), ...]`` when each hold starts.
        pose_world: ``(m, 7)`` noise-free jig pose, world frame (ground truth).
        outlier: ``(m,)`` bool, readings replaced by an occlusion glitch (ground truth).
        task: the task whose grid was used.
        meta: site, seed, room seed, software version, recording start.
    """

    t: Array
    pose_dtec: Array
    point_name: NDArray[np.str_]
    reference: dict[str, Array]
    holds: list[tuple[float, str]]
    pose_world: Array
    outlier: NDArray[np.bool_]
    task: Task
    meta: dict[str, object]


def simulate_calibration(
    task: Task,
    readings: int = 728,
    seed: int | np.random.Generator = 7,
    noise: TrackerNoise = TrackerNoise(),
    dtec: DtecFrame = DtecFrame(),
    outlier_rate: float = 0.01,
    room_seed: int | None = None,
    hold_rotation_deg: float = 0.15,
    site: str = "site-a",
) -> CalibrationRecording:
    """Simulate a calibration recording at ``calibration_points(task)`` (4 corners + centre).

    The tracker sits in a jig at each point, level with its axes along the grid's up to a per-hold
    orientation error (rotation vector std ``hold_rotation_deg`` per axis). ``readings`` samples are
    split as evenly as possible over the 5 holds; holds are 4-8 s apart. Readings carry jitter, the
    room's distortion (same ``room_seed`` = same field as the demos) and ``outlier_rate`` occlusion
    glitches of ~``noise.glitch_m``; there are no dropouts (every reading is kept). ``room_seed`` None
    (default) means :func:`~hil.capture.tracker.room_seed_for` ``(site)``, the same room as that
    site's demos.
    """
    if readings < 5:
        raise ValueError(f"readings must be >= 5 (one per reference point), got {readings}")
    if not 0.0 <= outlier_rate <= 0.5:
        raise ValueError(f"outlier_rate must be in [0, 0.5], got {outlier_rate}")
    rng_motion, rng_noise, rng_clock = _rngs(seed)
    points = calibration_points(task)
    per_hold = _readings_per_hold(readings, len(points))
    t, pose_world, point_name, holds = _jig_holds(
        points, task.yaw, per_hold, 1.0 / noise.rate_hz, rng_motion, hold_rotation_deg
    )
    room = room_seed_for(site) if room_seed is None else int(room_seed)
    pose_dtec, _, outlier = track(
        pose_world, rng_noise, noise, dtec, room, glitch_rate=outlier_rate, dropout_rate=0.0
    )
    return CalibrationRecording(
        t=t,
        pose_dtec=pose_dtec,
        point_name=point_name,
        reference={k: np.asarray(v, dtype=float) for k, v in points.items()},
        holds=holds,
        pose_world=pose_world,
        outlier=outlier,
        task=task,
        meta=_calibration_meta(task, seed, site, room, noise, _start_time(rng_clock)),
    )


def _readings_per_hold(readings: int, n_holds: int) -> NDArray[np.int64]:
    """``(n_holds,)`` readings per hold: ``readings`` split as evenly as possible, the first ones longer."""
    per_hold = np.full(n_holds, readings // n_holds)
    per_hold[: readings % n_holds] += 1
    return per_hold


def _jig_holds(
    points: dict[str, Array],
    yaw: float,
    per_hold: NDArray[np.int64],
    dt: float,
    rng: np.random.Generator,
    hold_rotation_deg: float,
) -> tuple[Array, Array, NDArray[np.str_], list[tuple[float, str]]]:
    """The noise-free jig holds, in the order of ``points``: ``t (m,)`` s, world poses ``(m, 7)``,
    point name per reading ``(m,)`` and ``[(t_start, name), ...]``. Each hold is level with the grid
    (``yaw`` rad) up to its own small orientation error; readings are ``dt`` s apart, holds 4-8 s."""
    q_grid = matrix_to_quat(rot_z(yaw))
    t_parts, pose_parts, name_parts, holds = [], [], [], []
    t0 = 0.0
    for name, m in zip(points, per_hold, strict=True):
        q_err = _small_rotations(rng, 1, np.deg2rad(hold_rotation_deg))[0]
        q = normalize_quat(quat_mul(q_err, q_grid))
        holds.append((t0, name))
        t_parts.append(t0 + np.arange(m) * dt)
        pose_parts.append(np.tile(np.concatenate([points[name], q]), (m, 1)))
        name_parts.append(np.full(m, name))
        t0 = t0 + m * dt + float(rng.uniform(4.0, 8.0))
    return np.concatenate(t_parts), np.vstack(pose_parts), np.concatenate(name_parts), holds


def _calibration_meta(
    task: Task, seed: int | np.random.Generator, site: str, room: int, noise: TrackerNoise, started: datetime
) -> dict[str, object]:
    """The recording's metadata: site, seed (None for a Generator), room seed, tile, location, software
    version, tracker rate and the recording start."""
    return {
        "site": site,
        "seed": seed if isinstance(seed, int) else None,
        "room_seed": room,
        "tile": task.tile,
        "location": [float(v) for v in task.location],
        "software_version": hil.__version__,
        "rate_hz": float(noise.rate_hz),
        **_clock_meta(started),
    }
