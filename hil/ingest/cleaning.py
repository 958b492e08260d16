"""Time base, cleaning, labels and timing quality of one pose stream.

:func:`choose_time` takes the header stamps when they are valid, else the bag (log) time;
:func:`clean` drops unusable samples (NaN/inf, all-zero, zero quaternions), normalises non-unit
quaternions, sorts by time and drops duplicated stamps, counting each; :func:`label_latest` labels
samples with the latest event at or before them; :func:`timing_report` estimates the rate, gaps and
dropouts.

Times are int64 nanoseconds ``(n,)``; poses ``(n, 7)`` ``(x, y, z, qx, qy, qz, qw)`` (metres,
scalar-last); rates in Hz, periods and gaps in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

_QUAT_TOL = 1e-6  # |norm - 1| above this counts as non-unit (float32 sources sit near 1e-7)
_GAP_FACTOR = 3.0  # a gap is a period longer than this many median periods
_MAX_BACKWARDS_SHARE = 0.05  # header stamps may step back this often and still count as monotonic


def choose_time(
    header_ns: NDArray[np.int64] | None, bag_ns: NDArray[np.int64]
) -> tuple[NDArray[np.int64], str, str]:
    """``(stamps_ns (n,), "header" | "bag", why)``: header stamps when valid, else bag (log) time.

    Valid header stamps are all non-zero, mostly monotonic (at most 5 % steps back) and not mostly
    one value repeated (at most half of the steps are zero).
    """
    if header_ns is None:
        return bag_ns, "bag", "messages have no header"
    n = len(header_ns)
    if n == 0:
        return bag_ns, "bag", "no samples"
    if np.any(header_ns <= 0):
        return bag_ns, "bag", f"{int(np.sum(header_ns <= 0))} header stamps are zero or negative"
    back = int(np.sum(np.diff(header_ns) < 0))
    if n > 1 and back > _MAX_BACKWARDS_SHARE * (n - 1):
        return bag_ns, "bag", f"header stamps step back {back} times in {n} samples"
    if n > 1 and np.sum(np.diff(header_ns) == 0) > 0.5 * (n - 1):
        return bag_ns, "bag", "header stamps are mostly repeated values"
    return header_ns, "header", "header stamps valid"


@dataclass
class _Clean:
    """Samples kept after cleaning, sorted by time; counts of what was fixed or dropped."""

    time_ns: NDArray[np.int64]
    bag_ns: NDArray[np.int64]
    pose: NDArray[np.float64]
    frames: NDArray[np.object_]
    counts: dict[str, int]


def clean(
    time_ns: NDArray[np.int64],
    bag_ns: NDArray[np.int64],
    pose: NDArray[np.float64],
    frames: list[str],
    position_only: bool,
) -> _Clean:
    """Drop NaN/inf rows, all-zero poses and zero quaternions; normalise non-unit quaternions; sort; dedupe.

    ``pose`` is ``(n, 7)`` ``(x, y, z, qx, qy, qz, qw)``. All-zero means position and quaternion all
    zero (position only: the position is zero), what a tracker that is off reports. Sorting is stable and
    a duplicated stamp keeps its first sample.
    """
    counts: dict[str, int] = {}
    # (n, 7) -> (n,): an array, never the scalar np.bool_ the stubs also allow for .all(axis=...)
    finite = cast(NDArray[np.bool_], np.isfinite(pose).all(axis=1))
    counts["nan_rows"] = int(np.sum(~finite))
    zero_pos = np.all(pose[:, :3] == 0, axis=1)
    norm = np.linalg.norm(np.where(finite[:, None], pose[:, 3:], 1.0), axis=1)
    zero = finite & zero_pos & (position_only | (norm == 0))
    counts["zero_poses"] = int(np.sum(zero))
    bad_quat = finite & ~zero & (norm == 0)
    counts["zero_quaternions"] = int(np.sum(bad_quat))
    keep = finite & ~zero & ~bad_quat
    time_ns, bag_ns, pose, norm = time_ns[keep], bag_ns[keep], pose[keep].copy(), norm[keep]
    frames_a = np.asarray(frames, dtype=object)[keep]
    nonunit = np.abs(norm - 1.0) > _QUAT_TOL
    counts["nonunit_quaternions"] = int(np.sum(nonunit))
    pose[nonunit, 3:] /= norm[nonunit, None]
    counts["non_monotonic"] = int(np.sum(np.diff(time_ns) < 0))
    order = np.argsort(time_ns, kind="stable")
    time_ns, bag_ns, pose, frames_a = time_ns[order], bag_ns[order], pose[order], frames_a[order]
    first = np.ones(len(time_ns), dtype=bool)
    first[1:] = np.diff(time_ns) != 0
    counts["duplicated"] = int(np.sum(~first))
    return _Clean(time_ns[first], bag_ns[first], pose[first], frames_a[first], counts)


def label_latest(sample_ns: NDArray[np.int64], events: list[tuple[int, Any]], default: Any) -> NDArray[Any]:
    """Per sample, the value of the latest event at or before its time (``default`` before the first).

    ``sample_ns (n,)`` and event times are on the same clock (bag time); events need not be sorted.
    """
    if not events:
        return np.full(len(sample_ns), default, dtype=object)
    ev = sorted(events, key=lambda e: e[0])  # stable: same-stamp events keep bag order, the last wins
    ev_t = np.array([e[0] for e in ev], dtype=np.int64)
    ev_v = np.array([default] + [e[1] for e in ev], dtype=object)
    return ev_v[np.searchsorted(ev_t, sample_ns, side="right")]


def timing_report(time_ns: NDArray[np.int64]) -> dict[str, Any]:
    """Rate (median, Hz), gaps (> 3 median periods: count, max s), dropout estimate (missing samples).

    ``time_ns (n,)`` sorted sample times. The dropout estimate assumes a steady rate at the median
    period: an interval of k periods hides k - 1 samples.
    """
    if len(time_ns) < 2:
        return {
            "rate_hz": None,
            "median_period_s": None,
            "gaps": {"count": 0, "max_s": 0.0},
            "dropouts_estimate": 0,
        }
    dt = np.diff(time_ns).astype(np.float64) / 1e9
    med = float(np.median(dt))
    if med <= 0:
        return {
            "rate_hz": None,
            "median_period_s": med,
            "gaps": {"count": 0, "max_s": 0.0},
            "dropouts_estimate": 0,
        }
    gaps = dt[dt > _GAP_FACTOR * med]
    return {
        "rate_hz": 1.0 / med,
        "median_period_s": med,
        "gaps": {"count": len(gaps), "max_s": float(gaps.max()) if len(gaps) else 0.0},
        # samples a steady stream would have had between kept samples (single misses count too)
        "dropouts_estimate": int(np.sum(np.maximum(np.rint(dt / med) - 1, 0))),
    }
