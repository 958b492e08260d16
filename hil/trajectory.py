"""Trajectory processing: spike removal, smoothing, primitive segmentation, resampling.

Poses are ``(n, 7)`` rows ``(x, y, z, qx, qy, qz, qw)`` (metres, scalar-last quaternions) at stamps
``t (n,)`` seconds, strictly increasing. Every function is frame-agnostic (it is applied to world-
frame poses in dataset assembly) unless its docstring says otherwise.

The paper's adaptive window filter, as we read it (paper, "window size of 0.1 ... will keep
smoothing the trajectory until the difference between the current or the averaged coordinate and
the next waypoint exceeds the given threshold"): waypoints are merged into a window while the next
waypoint stays within ``threshold_m`` of both the current (last merged) waypoint and the window's
running average, and while the window spans at most ``window`` seconds (0.1 s = 9 samples at 90 Hz;
we read the paper's unit-less 0.1 as seconds, since a window of 0.1 samples or metres means nothing
for a 90 Hz stream). Each window becomes one keyframe: the mean time and the mean pose (positions
averaged, quaternions by the normalised sign-aligned mean). The smoothed trajectory is the keyframes
linearly interpolated back at the original stamps (slerp for orientations), so sample count and
timing are kept. Effect: tiny increments (jitter of a slow or still tile) are averaged away, while a
fast motion (increments > threshold) breaks windows at every sample and is passed through unchanged.

Savitzky-Golay (scipy) is the comparison: a polynomial fit over a fixed ``window`` (same seconds).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from hil.config import TrajectoryParams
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
    flips = np.concatenate([[1.0], np.cumprod(np.where(d < 0, -1.0, 1.0))])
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


# ------------------------------------------------------------------------------------ spikes


def despike(pose: Array, spike_m: float, half_window: int = 3) -> tuple[Array, NDArray[np.bool_]]:
    """Replace tracker glitches in ``pose (n, 7)``: samples farther than ``spike_m`` from the running median.

    The median over ``2 * half_window + 1`` samples ignores isolated jumps (a glitch is one or a
    few samples); at the ends the window slides inward rather than repeating the end sample, so a
    glitch on the first or last sample is caught too. Flagged samples are re-interpolated from their
    good neighbours. Returns ``(clean (n, 7), spike (n,) bool)``. Smoothing needs this first: a 5 cm
    glitch would otherwise become its own keyframe / bend a polynomial fit.
    """
    pose = np.asarray(pose, dtype=float)
    return despike_table(pose, np.array([0]), np.array([len(pose)]), spike_m, half_window)


def despike_table(
    pose: Array, starts: NDArray[np.intp], ends: NDArray[np.intp], spike_m: float, half_window: int = 3
) -> tuple[Array, NDArray[np.bool_]]:
    """:func:`despike` for many demos back to back (rows ``[starts[i], ends[i])``), all at once.

    The running median's window stays inside each demo's rows (sliding inward at the ends), so
    demos never see each other; flagged samples are re-interpolated from the
    good samples of their own demo. Returns ``(clean (n, 7), spike (n,))``.
    """
    pose = np.asarray(pose, dtype=float)
    n = len(pose)
    if n == 0:
        return pose.copy(), np.zeros(0, dtype=bool)
    lengths = ends - starts
    demo = np.repeat(np.arange(len(starts)), lengths)
    lo, hi = starts[demo], ends[demo] - 1
    first = np.clip(np.arange(n) - half_window, lo, np.maximum(hi - 2 * half_window, lo))
    idx = np.minimum(first[:, None] + np.arange(2 * half_window + 1)[None, :], hi[:, None])
    med = np.median(pose[idx, :3], axis=1)
    spike = np.linalg.norm(pose[:, :3] - med, axis=1) > spike_m
    spike &= lengths[demo] >= 3
    out = pose.copy()
    if not spike.any():
        return out, spike
    # Per-demo good-sample search on a demo-major key, as in resample_table.
    good = np.flatnonzero(~spike)
    key = demo * (2.0 * (lengths.max() + 1)) + (np.arange(n) - starts[demo])
    bad = np.flatnonzero(spike)
    j = np.searchsorted(key[good], key[bad]) - 1  # last good at or before (within the demo or before it)
    prev_ok = (j >= 0) & (demo[good[np.clip(j, 0, None)]] == demo[bad])
    nxt = np.clip(j + 1, 0, len(good) - 1)
    next_ok = (j + 1 < len(good)) & (demo[good[nxt]] == demo[bad])
    gp, gn = good[np.clip(j, 0, None)], good[nxt]
    gp = np.where(prev_ok, gp, np.where(next_ok, gn, bad))
    gn = np.where(next_ok, gn, gp)
    s = np.where(gn > gp, (bad - gp) / np.maximum(gn - gp, 1), 0.0)
    out[bad, :3] = pose[gp, :3] + s[:, None] * (pose[gn, :3] - pose[gp, :3])
    out[bad, 3:7] = slerp_pairs(pose[gp, 3:7], pose[gn, 3:7], s)
    # A demo that is all spikes keeps its samples (nothing to interpolate from), like despike().
    return out, spike


# ------------------------------------------------------------------------------------ smoothing


def adaptive_window_labels(t: Array, pos: Array, window_s: float, threshold_m: float) -> NDArray[np.intp]:
    """Window index ``(n,)`` of every sample under the adaptive window rule (module docstring).

    ``t (n,)`` s, ``pos (n, 3)`` m. Inherently sequential (the next decision depends on the running
    mean); see :func:`adaptive_window_labels_batch` for many trajectories in lockstep.
    """
    lab = adaptive_window_labels_batch(t[None], pos[None], np.array([len(t)]), window_s, threshold_m)
    return lab[0, : len(t)]


def adaptive_window_labels_batch(
    t: Array, pos: Array, lengths: NDArray[np.intp], window_s: float, threshold_m: float
) -> NDArray[np.intp]:
    """Adaptive window indices for ``B`` padded trajectories: ``t (B, N)``, ``pos (B, N, 3)`` -> ``(B, N)``.

    One Python step per sample index, vectorised over the ``B`` trajectories, so the cost is
    ``N`` numpy steps however many demonstrations there are. Padding (beyond ``lengths``) is
    ignored and labelled -1.
    """
    B, N = t.shape
    labels = np.full((B, N), -1, dtype=np.intp)
    if N == 0:
        return labels
    labels[:, 0] = 0
    cur = np.zeros(B, dtype=np.intp)
    s = pos[:, 0].copy()  # running sum of the open window
    cnt = np.ones(B)
    t0 = t[:, 0].copy()
    thr2 = threshold_m**2
    for j in range(1, N):
        p = pos[:, j]
        mean = s / cnt[:, None]
        d_last = np.sum((p - pos[:, j - 1]) ** 2, axis=1)
        d_mean = np.sum((p - mean) ** 2, axis=1)
        brk = (d_last > thr2) | (d_mean > thr2) | (t[:, j] - t0 > window_s + 1e-9)
        cur = cur + brk
        s = np.where(brk[:, None], p, s + p)
        cnt = np.where(brk, 1.0, cnt + 1.0)
        t0 = np.where(brk, t[:, j], t0)
        labels[:, j] = cur
    labels[np.arange(N)[None, :] >= lengths[:, None]] = -1
    return labels


def window_keyframes(t: Array, pose: Array, labels: NDArray[np.intp]) -> tuple[Array, Array]:
    """Keyframes of windows: mean time ``(k,)`` and mean pose ``(k, 7)`` per label (labels 0..k-1, sorted)."""
    k = int(labels[-1]) + 1
    cnt = np.bincount(labels, minlength=k).astype(float)
    tk = np.bincount(labels, weights=t, minlength=k) / cnt
    q = quat_continuous(pose[:, 3:7])
    cols = [np.bincount(labels, weights=pose[:, c], minlength=k) / cnt for c in range(3)]
    cols += [np.bincount(labels, weights=q[:, c], minlength=k) for c in range(4)]
    kp = np.stack(cols, axis=1)
    kp[:, 3:7] = normalize_quat(kp[:, 3:7])
    return tk, kp


def adaptive_window_filter(t: Array, pose: Array, window_s: float = 0.1, threshold_m: float = 0.002) -> Array:
    """The paper's adaptive window filter on ``pose (n, 7)`` at ``t (n,)`` -> smoothed ``(n, 7)``."""
    t = np.asarray(t, dtype=float)
    pose = np.asarray(pose, dtype=float)
    if len(t) < 3:
        return pose.copy()
    labels = adaptive_window_labels(t, pose[:, :3], window_s, threshold_m)
    tk, kp = window_keyframes(t, pose, labels)
    return interpolate_poses(tk, kp, t)


def savgol_smooth(t: Array, pose: Array, window_s: float = 0.1, polyorder: int = 2) -> Array:
    """Savitzky-Golay smoothing of ``pose (n, 7)`` over ``window_s`` seconds (odd sample count).

    Quaternions are made sign-continuous, filtered component-wise and renormalised.
    """
    from scipy.signal import savgol_filter

    t = np.asarray(t, dtype=float)
    pose = np.asarray(pose, dtype=float)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    win = max(round(window_s / dt) | 1, (polyorder + 2) | 1)
    if len(t) < win:
        return pose.copy()
    out = np.empty_like(pose)
    out[:, :3] = savgol_filter(pose[:, :3], win, polyorder, axis=0, mode="interp")
    out[:, 3:7] = normalize_quat(
        savgol_filter(quat_continuous(pose[:, 3:7]), win, polyorder, axis=0, mode="interp")
    )
    return out


def smooth(t: Array, pose: Array, cfg: TrajectoryParams) -> Array:
    """Despike, then smooth by ``cfg.filter`` (``adaptive`` | ``savgol`` | ``none``): ``(n, 7)`` -> ``(n, 7)``."""
    clean, _ = despike(pose, cfg.spike_m)
    if cfg.filter == "adaptive":
        return adaptive_window_filter(t, clean, cfg.window, cfg.threshold_m)
    if cfg.filter == "savgol":
        return savgol_smooth(t, clean, cfg.window)
    return clean


def smooth_table(df: pd.DataFrame, cfg: TrajectoryParams, chunk: int = 512) -> pd.DataFrame:
    """Smooth every demonstration of a canonical table (sorted by ``demo_id, t``); returns a copy.

    The adaptive filter runs in lockstep over chunks of ``chunk`` demos
    (:func:`adaptive_window_labels_batch`); keyframes and re-interpolation are vectorised over
    the whole chunk, so cost grows linearly with the number of samples.
    """
    out = df.copy()
    if len(df) == 0:
        return out
    demo = df["demo_id"].to_numpy()
    starts = np.flatnonzero(np.r_[True, demo[1:] != demo[:-1]])
    ends = np.r_[starts[1:], len(df)]
    t_all = df["t"].to_numpy(dtype=float)
    pose_all = df[POSE_COLUMNS].to_numpy(dtype=float)
    res, _ = despike_table(pose_all, starts, ends, cfg.spike_m)
    if cfg.filter == "savgol":
        for a, b in zip(starts, ends, strict=True):
            res[a:b] = savgol_smooth(t_all[a:b], res[a:b], cfg.window)
    elif cfg.filter == "adaptive":
        for c in range(0, len(starts), chunk):
            _adaptive_chunk(t_all, res, starts[c : c + chunk], ends[c : c + chunk], cfg)
    out[POSE_COLUMNS] = res
    return out


def _adaptive_chunk(
    t_all: Array, pose_all: Array, starts: NDArray[np.intp], ends: NDArray[np.intp], cfg: TrajectoryParams
) -> None:
    """Adaptive-window smoothing in place of the rows ``[starts[i], ends[i])`` of ``pose_all``."""
    lengths = ends - starts
    N = int(lengths.max())
    B = len(starts)
    idx = starts[:, None] + np.minimum(np.arange(N)[None, :], lengths[:, None] - 1)  # pad by repeating
    labels = adaptive_window_labels_batch(t_all[idx], pose_all[idx, :3], lengths, cfg.window, cfg.threshold_m)
    valid = labels >= 0
    # Globally unique keyframe ids: offset every demo's labels by the keyframes before it.
    n_key = labels.max(axis=1) + 1
    offset = np.r_[0, np.cumsum(n_key)[:-1]]
    gid = (labels + offset[:, None])[valid]
    rows = idx[valid]
    tk, kp = window_keyframes(t_all[rows], pose_all[rows], gid)
    # Re-interpolate each sample between its demo's keyframes; a demo-major key keeps demos apart.
    span = float(t_all[rows].max() - t_all[rows].min()) + 1.0
    demo_of_key = np.repeat(np.arange(B), n_key)
    u_key = demo_of_key * 2 * span + (tk - t_all[rows].min())
    demo_of_row = np.repeat(np.arange(B), lengths)
    u_row = demo_of_row * 2 * span + (t_all[rows] - t_all[rows].min())
    j = np.searchsorted(u_key, u_row, side="right") - 1
    first = offset[demo_of_row]
    last = first + n_key[demo_of_row] - 1
    j = np.clip(j, first, np.maximum(last - 1, first))
    j1 = np.minimum(j + 1, last)
    denom = np.where(j1 > j, tk[j1] - tk[j], 1.0)
    s = np.clip(np.where(j1 > j, (t_all[rows] - tk[j]) / denom, 0.0), 0.0, 1.0)
    p = kp[j, :3] + s[:, None] * (kp[j1, :3] - kp[j, :3])
    q = slerp_pairs(kp[j, 3:7], kp[j1, 3:7], s)
    pose_all[rows] = np.concatenate([p, q], axis=1)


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
    return t[peaks]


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
    return np.clip(np.searchsorted(s, s_peak), 0, len(pos) - 1).astype(np.intp)


# ------------------------------------------------------------------------------------ HMM labelling

ALL_PRIMITIVES = PRIMITIVES + OPTIONAL_PRIMITIVES
HMM_FEATURES = ["z", "r_xy", "log_speed", "vz", "tilt", "log_ang_speed"]


def motion_features(t: Array, pose_cell: Array, smooth_s: float = 0.1) -> Array:
    """Per-sample features ``(n, 6)`` of a trajectory in its cell frame (see :data:`HMM_FEATURES`).

    Height above the flange plane (m), plan distance to the cell centre (m), log speed (m/s),
    vertical velocity (m/s), tilt from level (rad), log angular speed (rad/s); velocities are
    Gaussian-smoothed over ``smooth_s`` seconds so jitter does not dominate them.
    """
    from scipy.ndimage import gaussian_filter1d

    from hil.geometry import quat_angle, tilt_angle

    t = np.asarray(t, dtype=float)
    pose_cell = np.asarray(pose_cell, dtype=float)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    sigma = max(smooth_s / dt, 1.0)
    v = gaussian_filter1d(np.gradient(pose_cell[:, :3], t, axis=0), sigma, axis=0, mode="nearest")
    q = pose_cell[:, 3:7]
    dang = np.r_[0.0, quat_angle(q[1:], q[:-1])] / np.r_[dt, np.diff(t)]
    w = gaussian_filter1d(dang, sigma, mode="nearest")
    return np.stack(
        [
            pose_cell[:, 2],
            np.linalg.norm(pose_cell[:, :2], axis=1),
            np.log(np.linalg.norm(v, axis=1) + 1e-3),
            v[:, 2],
            tilt_angle(q),
            np.log(w + 1e-3),
        ],
        axis=1,
    )


@dataclass
class PrimitiveHMM:
    """Supervised HMM labelling samples with primitive names (when a demo carries no labels).

    Why an HMM: the primitives follow a grammar (approach -> grasp -> ... -> lower, with optional
    adjust/release and repeats per cell) that a left-to-right transition matrix captures, and each
    primitive has a distinctive kinematic signature (height, tilt, vertical speed) that a Gaussian
    emission captures; Viterbi decoding then gives labels *and* boundaries jointly, which per-sample
    classifiers and velocity minima do not. Parameters are estimated in closed form from labelled
    simulated demos (counts and moments, no EM), decoding uses hmmlearn's compiled Viterbi.
    """

    labels: list[str]
    startprob: Array
    transmat: Array
    means: Array
    covars: Array

    @classmethod
    def fit(cls, demos: Sequence[tuple[Array, Array, Sequence[str]]], prior: float = 1.0) -> PrimitiveHMM:
        """From labelled demos ``[(t (n,), pose_cell (n, 7), labels (n,)), ...]``."""
        names = sorted({str(x) for _, _, lab in demos for x in lab if str(x)})
        if not names:
            raise ValueError("PrimitiveHMM.fit: no labelled samples")
        idx = {n: i for i, n in enumerate(names)}
        K = len(names)
        X, Y = [], []
        start = np.full(K, prior)
        trans = np.full((K, K), prior * 1e-3)
        for t, pose, lab in demos:
            y = np.array([idx.get(str(x), -1) for x in lab])
            ok = y >= 0
            X.append(motion_features(t, pose)[ok])
            y = y[ok]
            Y.append(y)
            if len(y):
                start[y[0]] += 1
                np.add.at(trans, (y[:-1], y[1:]), 1.0)
        Xa, Ya = np.concatenate(X), np.concatenate(Y)
        means = np.stack([Xa[Ya == k].mean(axis=0) if np.any(Ya == k) else Xa.mean(axis=0) for k in range(K)])
        var = np.stack([Xa[Ya == k].var(axis=0) if np.sum(Ya == k) > 1 else Xa.var(axis=0) for k in range(K)])
        covars = var + 1e-4 * Xa.var(axis=0) + 1e-8
        return cls(names, start / start.sum(), trans / trans.sum(axis=1, keepdims=True), means, covars)

    def _model(self) -> Any:
        from hmmlearn.hmm import GaussianHMM

        m = GaussianHMM(n_components=len(self.labels), covariance_type="diag", init_params="", params="")
        m.n_features = self.means.shape[1]
        m.startprob_ = self.startprob
        m.transmat_ = self.transmat
        m.means_ = self.means
        m.covars_ = self.covars
        return m

    def predict(self, t: Array, pose_cell: Array) -> NDArray[np.str_]:
        """Primitive name per sample ``(n,)`` for a trajectory in its cell frame (Viterbi)."""
        states = self._model().predict(motion_features(t, pose_cell))
        return np.asarray(self.labels)[states]

    def to_json(self) -> dict[str, Any]:
        """JSON-able parameters (no pickle)."""
        return {
            "labels": self.labels,
            "features": HMM_FEATURES,
            "startprob": self.startprob.tolist(),
            "transmat": self.transmat.tolist(),
            "means": self.means.tolist(),
            "covars": self.covars.tolist(),
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> PrimitiveHMM:
        """Inverse of :meth:`to_json`."""
        return cls(
            list(d["labels"]),
            *(np.asarray(d[k], dtype=float) for k in ("startprob", "transmat", "means", "covars")),
        )


def boundary_times(t: Array, labels: Sequence[str] | NDArray[np.str_]) -> Array:
    """Stamps ``(k,)`` where the label changes (the first sample of each new segment)."""
    lab = np.asarray(labels).astype(str)
    return np.asarray(t, dtype=float)[1:][lab[1:] != lab[:-1]]


def segmentation_scores(t: Array, true: Sequence[str], pred: Sequence[str]) -> dict[str, float]:
    """Label accuracy (share of samples) and boundary error (s): mean and median, over true
    boundaries, of the distance to the nearest predicted boundary; plus the boundary counts."""
    true_a, pred_a = np.asarray(true).astype(str), np.asarray(pred).astype(str)
    bt, bp = boundary_times(t, true_a), boundary_times(t, pred_a)
    if len(bt) and len(bp):
        j = np.clip(np.searchsorted(bp, bt), 1, len(bp)) - 1
        d = np.minimum(np.abs(bt - bp[j]), np.abs(bt - bp[np.minimum(j + 1, len(bp) - 1)]))
    else:
        d = np.full(len(bt), np.inf)
    return {
        "label_accuracy": float(np.mean(true_a == pred_a)),
        "boundary_error_mean_s": float(np.mean(d)) if len(d) else 0.0,
        "boundary_error_median_s": float(np.median(d)) if len(d) else 0.0,
        "n_true_boundaries": len(bt),
        "n_pred_boundaries": len(bp),
    }
