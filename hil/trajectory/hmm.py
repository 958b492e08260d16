"""Primitive labelling of unlabelled demonstrations: motion features, a supervised HMM, its scores.

Input trajectories are poses ``(n, 7)`` ``(x, y, z, qx, qy, qz, qw)`` at stamps ``t (n,)`` seconds in
the demonstration's own cell frame (``Task.T_world_cell``: origin at the cell centre on the flange
plane; metres, scalar-last quaternions). Features are ``(n, 6)`` (:data:`HMM_FEATURES`); labels are
primitive names ``(n,)``. Scores compare predicted with true labels per sample and their boundary
times (s).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from hil.geometry import Array
from hil.trajectory.segments import OPTIONAL_PRIMITIVES, PRIMITIVES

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
    def fit(
        cls, demos: Sequence[tuple[Array, Array, Sequence[str] | NDArray[np.str_]]], prior: float = 1.0
    ) -> PrimitiveHMM:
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
        return cast(NDArray[np.str_], np.asarray(self.labels)[states])  # hmmlearn is untyped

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
    return cast(Array, np.asarray(t, dtype=float)[1:][lab[1:] != lab[:-1]])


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
