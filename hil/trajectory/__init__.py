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

Modules: :mod:`~hil.trajectory.smoothing` (despiking, the adaptive window filter, Savitzky-Golay,
:func:`smooth`, :func:`smooth_table`), :mod:`~hil.trajectory.segments` (pose interpolation, primitive
segments and boundaries, resampling), :mod:`~hil.trajectory.hmm` (motion features, the supervised
:class:`PrimitiveHMM`, segmentation scores). Everything public is re-exported here.
"""

from hil.trajectory.hmm import (
    ALL_PRIMITIVES,
    HMM_FEATURES,
    PrimitiveHMM,
    boundary_times,
    motion_features,
    segmentation_scores,
)
from hil.trajectory.segments import (
    OPTIONAL_PRIMITIVES,
    POSE_COLUMNS,
    PRIMITIVES,
    Segment,
    corner_boundaries,
    interpolate_poses,
    quat_continuous,
    resample_segment,
    resample_table,
    segments_from_labels,
    slerp_pairs,
    velocity_boundaries,
)
from hil.trajectory.smoothing import (
    adaptive_window_filter,
    adaptive_window_labels,
    adaptive_window_labels_batch,
    despike,
    despike_table,
    savgol_smooth,
    smooth,
    smooth_table,
    window_keyframes,
)

__all__ = [
    "ALL_PRIMITIVES",
    "HMM_FEATURES",
    "OPTIONAL_PRIMITIVES",
    "POSE_COLUMNS",
    "PRIMITIVES",
    "PrimitiveHMM",
    "Segment",
    "adaptive_window_filter",
    "adaptive_window_labels",
    "adaptive_window_labels_batch",
    "boundary_times",
    "corner_boundaries",
    "despike",
    "despike_table",
    "interpolate_poses",
    "motion_features",
    "quat_continuous",
    "resample_segment",
    "resample_table",
    "savgol_smooth",
    "segmentation_scores",
    "segments_from_labels",
    "slerp_pairs",
    "smooth",
    "smooth_table",
    "velocity_boundaries",
    "window_keyframes",
]
