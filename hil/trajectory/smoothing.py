"""Smoothing of tracker trajectories: spike removal, the paper's adaptive window filter, Savitzky-Golay.

Poses are ``(n, 7)`` rows ``(x, y, z, qx, qy, qz, qw)`` (metres, scalar-last quaternions) at stamps
``t (n,)`` seconds, strictly increasing; every function is frame-agnostic (dataset assembly applies
them to world-frame poses). Tables are canonical trajectory tables (``demo_id``, ``t``, the pose
columns, sorted by ``demo_id, t``); the ``*_table`` / ``*_batch`` variants process many demos at once
without letting them see each other. The adaptive window rule is described in :mod:`hil.trajectory`.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from hil.config import TrajectoryParams
from hil.geometry import Array, normalize_quat
from hil.trajectory.segments import POSE_COLUMNS, interpolate_poses, quat_continuous, slerp_pairs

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
