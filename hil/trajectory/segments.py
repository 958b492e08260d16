"""Pose interpolation, primitive segments and resampling of trajectories.

Poses are ``(n, 7)`` rows ``(x, y, z, qx, qy, qz, qw)`` (metres, scalar-last quaternions) at stamps
``t (n,)`` seconds, strictly increasing; every function is frame-agnostic. Interpolation is linear
for positions and slerp for orientations. Segments are runs of one primitive label (from the
demonstration's labels, or boundaries found from speed minima / path corners for unlabelled ones);
resampling puts each segment on ``steps`` uniform stamps, ``(steps, 7)`` per segment.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import NDArray

from hil.geometry import Array, normalize_quat

PRIMITIVES = ("approach", "grasp", "lift", "transport", "tilt", "insert", "level", "lower")
OPTIONAL_PRIMITIVES = ("adjust", "release")
POSE_COLUMNS = ["x", "y", "z", "qx", "qy", "qz", "qw"]


# ------------------------------------------------------------------------------------ quaternion helpers


def quat_continuous(q: Array) -> Array:
    """Flip signs along axis 0 of ``q (n, 4)`` so consecutive quaternions lie in one hemisphere."""
    q = np.asarray(q, dtype=float)
    if len(q) < 2:
        return q.copy()
    d = np.sum(q[1:] * q[:-1], axis=1)
    flips: Array = np.concatenate([[1.0], np.cumprod(np.where(d < 0, -1.0, 1.0))])
    return q * flips[:, None]


def slerp_pairs(a: Array, b: Array, s: Array) -> Array:
    """Row-wise slerp from ``a (n, 4)`` to ``b (n, 4)`` at fractions ``s (n,)`` -> ``(n, 4)``.

    :func:`hil.geometry.slerp` interpolates one pair at many fractions; assembly needs one fraction
    for each of millions of pairs, so this vectorises the same formula (shortest arc, nlerp when
    the two are within ~2 degrees, where slerp and nlerp agree to 1e-7 rad).
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    s = np.asarray(s, dtype=float)[:, None]
    dot = np.sum(a * b, axis=1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t < 1e-3
    safe = np.where(small, 1.0, sin_t)
    wa = np.where(small, 1 - s, np.sin((1 - s) * theta) / safe)
    wb = np.where(small, s, np.sin(s * theta) / safe)
    return normalize_quat(wa * a + wb * b)


def interpolate_poses(t: Array, pose: Array, t_new: Array) -> Array:
    """Poses ``(n, 7)`` at ``t (n,)`` sampled at ``t_new (k,)`` (clamped to the ends) -> ``(k, 7)``.

    Positions linearly, orientations by slerp between the bracketing samples.
    """
    t = np.asarray(t, dtype=float)
    pose = np.asarray(pose, dtype=float)
    if len(t) == 1:
        return np.repeat(pose, len(t_new), axis=0)
    t_new = np.clip(np.asarray(t_new, dtype=float), t[0], t[-1])
    i = np.clip(np.searchsorted(t, t_new, side="right") - 1, 0, len(t) - 2)
    s = (t_new - t[i]) / (t[i + 1] - t[i])
    p = pose[i, :3] + s[:, None] * (pose[i + 1, :3] - pose[i, :3])
    q = slerp_pairs(pose[i, 3:7], pose[i + 1, 3:7], s)
    return np.concatenate([p, q], axis=1)


# ------------------------------------------------------------------------------------ segmentation


@dataclass(frozen=True)
class Segment:
    """One primitive occurrence: rows ``[start, stop)`` of a trajectory, its name and its time span (s)."""

    start: int
    stop: int
    primitive: str
    t0: float
    t1: float


def segments_from_labels(t: Array, primitive: Sequence[str] | NDArray[np.str_]) -> list[Segment]:
    """Runs of equal primitive labels ``(n,)`` at ``t (n,)`` -> segments (repeats stay separate).

    A segment ends where the next begins (``t1`` = the next segment's first stamp), so resampled
    segments join without a gap; the last ends at the last stamp. Empty labels are not segments.
    """
    lab = np.asarray(primitive).astype(str)
    n = len(lab)
    if n == 0:
        return []
    starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    stops = np.r_[starts[1:], n]
    t = np.asarray(t, dtype=float)
    return [
        Segment(int(a), int(b), str(lab[a]), float(t[a]), float(t[b] if b < n else t[n - 1]))
        for a, b in zip(starts, stops, strict=True)
        if lab[a] not in ("", "None", "nan")
    ]


def velocity_boundaries(
    t: Array, pos: Array, smooth_s: float = 0.15, min_gap_s: float = 0.4, rel_prominence: float = 0.3
) -> Array:
    """Boundary times ``(k,)`` s at significant minima of the speed of ``pos (n, 3)`` (unlabelled demos).

    Why speed minima: a human moves one primitive (or one stroke of a drawn square) in one
    bell-shaped velocity profile and slows down where one ends and the next begins (minimum-jerk
    motion); this needs no labels and no training, so it works on foreign bags. Speed is
    smoothed over ``smooth_s`` (Gaussian) and a minimum counts if its prominence exceeds
    ``rel_prominence`` times the 90th-percentile speed and it lies ``min_gap_s`` from the previous.
    """
    from scipy.ndimage import gaussian_filter1d
    from scipy.signal import find_peaks

    t = np.asarray(t, dtype=float)
    pos = np.asarray(pos, dtype=float)
    if len(t) < 5:
        return np.zeros(0)
    dt = float(np.median(np.diff(t)))
    v = np.gradient(pos, t, axis=0)
    speed = gaussian_filter1d(np.linalg.norm(v, axis=1), sigma=max(smooth_s / dt, 1.0), mode="nearest")
    ref = float(np.percentile(speed, 90))
    if ref <= 0:
        return np.zeros(0)
    peaks, _ = find_peaks(-speed, prominence=rel_prominence * ref, distance=max(int(min_gap_s / dt), 1))
    return cast(Array, t[peaks])


def corner_boundaries(
    pos: Array, chord_m: float = 0.04, min_turn_deg: float = 50.0, min_gap_m: float = 0.06
) -> NDArray[np.intp]:
    """Sample indices ``(k,)`` where the path ``pos (n, 3)`` turns sharply (time-free segmentation).

    Why turning points: a stroke-like demonstration (a square drawn in the air, a tile moved up then
    across) changes direction where one motion ends and the next begins, and this needs neither
    labels nor trustworthy stamps (bags recorded in bursts only keep the sample order). The path is
    resampled by arc length every ``chord_m / 8``; the turning angle at each point is the angle
    between the chords of length ``chord_m`` before and after it; peaks above ``min_turn_deg`` at
    least ``min_gap_m`` of path apart are corners. Stationary samples (repeats) cost nothing.
    """
    from scipy.signal import find_peaks

    pos = np.asarray(pos, dtype=float)
    if len(pos) < 3:
        return np.zeros(0, dtype=np.intp)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))]
    if s[-1] < 2 * chord_m:
        return np.zeros(0, dtype=np.intp)
    ds = chord_m / 8
    grid = np.arange(0.0, s[-1], ds)
    # Arc length is non-decreasing; repeated points make plateaus, so interpolate on unique values.
    s_u, first = np.unique(s, return_index=True)
    path = np.stack([np.interp(grid, s_u, pos[first, k]) for k in range(3)], axis=1)
    w = 8
    a = path[w:-w] - path[: -2 * w]
    b = path[2 * w :] - path[w:-w]
    cos = np.sum(a * b, axis=1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    turn = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    peaks, _ = find_peaks(turn, height=min_turn_deg, distance=max(int(min_gap_m / ds), 1))
    s_peak = grid[peaks + w]
    return cast(NDArray[np.intp], np.clip(np.searchsorted(s, s_peak), 0, len(pos) - 1).astype(np.intp))


# ------------------------------------------------------------------------------------ resampling


def resample_segment(
    t: Array, pose: Array, t0: float, t1: float, steps: int, method: str = "linear"
) -> Array:
    """A trajectory ``pose (n, 7)`` at ``t (n,)`` resampled at ``steps`` uniform stamps over ``[t0, t1]``.

    Positions ``linear`` or ``cubic`` (scipy's not-a-knot cubic spline), orientations by slerp.
    Returns ``(steps, 7)``.
    """
    t_new = np.linspace(t0, t1, steps)
    out = interpolate_poses(t, pose, t_new)
    if method == "cubic" and len(t) >= 4:
        from scipy.interpolate import CubicSpline

        out[:, :3] = CubicSpline(t, pose[:, :3], axis=0)(np.clip(t_new, t[0], t[-1]))
    elif method not in ("linear", "cubic"):
        raise ValueError(f"trajectory.interp must be 'linear' or 'cubic', got {method!r}")
    return out


def resample_table(
    t: Array,
    pose: Array,
    demo_start: NDArray[np.intp],
    seg_demo: NDArray[np.intp],
    seg_t0: Array,
    seg_t1: Array,
    steps: int,
) -> Array:
    """Vectorised linear/slerp resampling of many segments at once -> ``(n_seg * steps, 7)``.

    ``t (n,)``, ``pose (n, 7)`` hold all demos back to back (sorted by time within a demo);
    ``demo_start (D,)`` is each demo's first row; segment ``k`` belongs to demo ``seg_demo[k]`` and
    spans ``[seg_t0[k], seg_t1[k]]`` s. Interpolation never crosses into a neighbouring demo: the
    search key is ``demo index * 2 * span + t``, monotone over the whole table.
    """
    n = len(t)
    demo_start = np.asarray(demo_start, dtype=np.intp)
    demo_stop = np.r_[demo_start[1:], n]
    if n == 0 or len(seg_t0) == 0:
        return np.zeros((0, 7))
    tmin = float(t.min())
    span = float(t.max() - tmin) + 1.0
    demo_of_row = np.repeat(np.arange(len(demo_start)), demo_stop - demo_start)
    u = demo_of_row * 2 * span + (t - tmin)
    frac = np.linspace(0.0, 1.0, steps)
    t_new = (seg_t0[:, None] + frac[None, :] * (seg_t1 - seg_t0)[:, None]).ravel()
    d_new = np.repeat(seg_demo, steps)
    lo = demo_start[d_new]
    hi = demo_stop[d_new]
    i = np.searchsorted(u, d_new * 2 * span + (t_new - tmin), side="right") - 1
    i = np.clip(i, lo, np.maximum(hi - 2, lo))
    i1 = np.minimum(i + 1, hi - 1)
    denom = np.where(i1 > i, t[i1] - t[i], 1.0)
    s = np.clip(np.where(i1 > i, (t_new - t[i]) / denom, 0.0), 0.0, 1.0)
    p = pose[i, :3] + s[:, None] * (pose[i1, :3] - pose[i, :3])
    q = slerp_pairs(pose[i, 3:7], pose[i1, 3:7], s)
    return np.concatenate([p, q], axis=1)
