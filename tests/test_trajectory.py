"""Trajectory processing: filters, despiking, resampling, segmentation (labels, HMM, real bags)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from hil.capture.demonstrator import simulate_demo
from hil.capture.tracker import T_world_dtec, room_seed_for
from hil.config import DtecFrame, TrajectoryParams
from hil.geometry import axis_angle_to_quat, quat_angle, slerp, transform_poses
from hil.task import ORIGINAL_LOCATION, Task
from hil.trajectory import (
    POSE_COLUMNS,
    PrimitiveHMM,
    adaptive_window_filter,
    adaptive_window_labels,
    corner_boundaries,
    despike,
    interpolate_poses,
    resample_segment,
    resample_table,
    savgol_smooth,
    segmentation_scores,
    segments_from_labels,
    slerp_pairs,
    smooth,
    smooth_table,
)

RATE = 90.0


def _still(n: int = 300, jitter: float = 0.0005, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    truth = np.tile([1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0], (n, 1))
    noisy = truth.copy()
    noisy[:, :3] += rng.normal(scale=jitter, size=(n, 3))
    return t, truth, noisy


def test_adaptive_filter_averages_jitter_of_a_still_tile() -> None:
    t, truth, noisy = _still()
    out = adaptive_window_filter(t, noisy, window_s=0.1, threshold_m=0.002)
    before = np.sqrt(np.mean(np.sum((noisy[:, :3] - truth[:, :3]) ** 2, axis=1)))
    after = np.sqrt(np.mean(np.sum((out[:, :3] - truth[:, :3]) ** 2, axis=1)))
    assert after < 0.6 * before
    assert out.shape == noisy.shape


def test_adaptive_filter_passes_fast_motion_unchanged() -> None:
    # 5 mm per sample > 2 mm threshold: every sample is its own window, the output is the input.
    t = np.arange(50) / RATE
    pose = np.zeros((50, 7))
    pose[:, 0] = 0.005 * np.arange(50)
    pose[:, 6] = 1.0
    np.testing.assert_allclose(adaptive_window_filter(t, pose), pose, atol=1e-12)


def test_adaptive_windows_respect_duration_and_threshold() -> None:
    t, _, noisy = _still(jitter=0.0005)
    lab = adaptive_window_labels(t, noisy[:, :3], 0.1, 0.002)
    assert lab[0] == 0 and np.all(np.diff(lab) >= 0)
    for k in np.unique(lab):
        sel = lab == k
        assert t[sel].max() - t[sel].min() <= 0.1 + 1e-9
        p = noisy[sel, :3]
        assert np.all(np.linalg.norm(np.diff(p, axis=0), axis=1) <= 0.002)
    assert len(np.unique(lab)) < len(t) / 2  # 0.5 mm jitter gets merged into multi-sample windows


def test_table_smoothing_in_lockstep_equals_one_demo_at_a_time() -> None:
    frames = []
    singles = []
    for k, n in enumerate([200, 137, 251]):
        t, _, noisy = _still(n, seed=k)
        noisy[:, 1] += np.linspace(0, 0.3 * (k + 1), n)  # different speeds per demo
        df = pd.DataFrame(noisy, columns=POSE_COLUMNS)
        df.insert(0, "t", t)
        df.insert(0, "demo_id", f"d{k}")
        frames.append(df)
        singles.append(smooth(t, noisy, TrajectoryParams()))
    table = smooth_table(pd.concat(frames, ignore_index=True), TrajectoryParams(), chunk=2)
    np.testing.assert_allclose(table[POSE_COLUMNS].to_numpy(), np.concatenate(singles), atol=1e-12)


def test_despike_removes_glitches_and_keeps_the_rest() -> None:
    _, truth, noisy = _still()
    noisy[[40, 41, 150]] += [0.05, 0.0, 0.0, 0, 0, 0, 0]
    clean, spike = despike(noisy, spike_m=0.01)
    assert set(np.flatnonzero(spike)) == {40, 41, 150}
    assert np.abs(clean[:, :3] - truth[:, :3]).max() < 0.003
    np.testing.assert_array_equal(clean[~spike], noisy[~spike])


def test_savgol_is_exact_on_a_quadratic() -> None:
    t = np.arange(100) / RATE
    pose = np.zeros((100, 7))
    pose[:, 0] = 0.3 * t**2 - t
    pose[:, 6] = 1.0
    np.testing.assert_allclose(savgol_smooth(t, pose, 0.1, polyorder=2), pose, atol=1e-10)


def test_slerp_pairs_matches_geometry_slerp() -> None:
    a = axis_angle_to_quat([0.0, 1.0, 0.0], 0.2)
    b = axis_angle_to_quat([1.0, 0.0, 1.0], 1.3)
    s = np.linspace(0, 1, 7)
    got = slerp_pairs(np.tile(a, (7, 1)), np.tile(b, (7, 1)), s)
    assert np.max(quat_angle(got, slerp(a, b, s))) < 1e-6
    # Opposite-sign inputs take the short way too.
    got2 = slerp_pairs(np.tile(a, (7, 1)), np.tile(-b, (7, 1)), s)
    assert np.max(quat_angle(got2, got)) < 1e-6


def test_resampling_hits_the_ends_and_matches_the_table_version() -> None:
    t = np.arange(0, 2, 1 / RATE)
    pose = np.zeros((len(t), 7))
    pose[:, 0] = np.sin(t)
    pose[:, 3:7] = slerp([0, 0, 0, 1], axis_angle_to_quat([0, 0, 1], 1.0), t / t[-1])
    seg = resample_segment(t, pose, 0.5, 1.5, 16)
    assert seg.shape == (16, 7)
    np.testing.assert_allclose(seg[[0, -1], 0], np.sin([0.5, 1.5]), atol=1e-4)
    assert quat_angle(seg[8], interpolate_poses(t, pose, np.array([0.5 + 8 / 15]))[0]) < 1e-6
    cubic = resample_segment(t, pose, 0.5, 1.5, 16, method="cubic")
    np.testing.assert_allclose(cubic[:, 0], np.sin(np.linspace(0.5, 1.5, 16)), atol=1e-7)
    # Two demos back to back: the table resampler never reads the neighbour's rows.
    tt = np.r_[t, t]
    pp = np.r_[pose, pose + np.array([1.0, 0, 0, 0, 0, 0, 0])]
    res = resample_table(
        tt, pp, np.array([0, len(t)]), np.array([0, 1]), np.array([0.5, 0.5]), np.array([1.5, 1.5]), 16
    )
    np.testing.assert_allclose(res[:16], seg, atol=1e-12)
    np.testing.assert_allclose(res[16:, 0], seg[:, 0] + 1, atol=1e-12)


def test_segments_from_labels_keeps_repeats_and_joins_segments() -> None:
    t = np.arange(8) * 0.5
    lab = ["approach", "approach", "grasp", "adjust", "adjust", "grasp", "grasp", "lift"]
    segs = segments_from_labels(t, lab)
    assert [s.primitive for s in segs] == ["approach", "grasp", "adjust", "grasp", "lift"]
    assert [(s.start, s.stop) for s in segs] == [(0, 2), (2, 3), (3, 5), (5, 7), (7, 8)]
    assert all(a.t1 == b.t0 for a, b in itertools.pairwise(segs))
    assert segs[-1].t1 == t[-1]


def _measured(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A simulated demo as assembly sees it: tracker poses mapped to the world by the true frame,
    smoothed, in the cell frame; plus its noise-free truth (cell frame)."""
    task = Task(ORIGINAL_LOCATION)
    d = simulate_demo(task, seed, time_scale=0.5, room_seed=room_seed_for("site-a"))
    k = d.recorded
    world = transform_poses(T_world_dtec(DtecFrame()), d.pose_dtec[k])
    sm = smooth(d.t[k], world, TrajectoryParams())
    T_cell_world = task.T_cell_world(0)
    return (
        d.t[k],
        transform_poses(T_cell_world, sm),
        d.primitive_labels()[k],
        transform_poses(T_cell_world, d.pose_world[k]),
    )


def test_smoothing_stays_close_to_ground_truth_and_removes_jitter() -> None:
    _, sm, _, truth = _measured(3)
    err = np.linalg.norm(sm[:, :3] - truth[:, :3], axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.005 and err.max() < 0.015


def test_hmm_labels_held_out_demos() -> None:
    train = [_measured(s)[:3] for s in range(10, 16)]
    hmm = PrimitiveHMM.fit(train)
    again = PrimitiveHMM.from_json(hmm.to_json())
    for s in (20, 21):
        t, pose, lab, _ = _measured(s)
        pred = again.predict(t, pose)
        sc = segmentation_scores(t, lab, pred)
        assert sc["label_accuracy"] > 0.8, sc
        assert sc["boundary_error_median_s"] < 0.25, sc
    # A shuffled model (wrong emissions) must do clearly worse: the score can fail.
    bad = PrimitiveHMM(hmm.labels, hmm.startprob, hmm.transmat, hmm.means[::-1].copy(), hmm.covars)
    assert segmentation_scores(t, lab, bad.predict(t, pose))["label_accuracy"] < 0.6


def test_corner_boundaries_on_real_drawn_squares(real_bags: Path) -> None:
    from hil.ingest import ingest_bag

    bags = sorted((real_bags / "operator40_hololens_hand").glob("*_square_*.bag"))
    bags = [b for b in bags if b.name != "abb_square_back_2.bag"]  # a 121-sample fragment, no square
    assert len(bags) >= 6
    for bag in bags:
        pos = ingest_bag(bag).table[["x", "y", "z"]].to_numpy()
        b = corner_boundaries(pos)
        assert len(b) >= 3, bag.name
        cuts = np.r_[0, b[:3], len(pos) - 1]
        for a, c in itertools.pairwise(cuts[:4]):  # the sides before the third corner
            seg = pos[a : c + 1]
            straight = np.linalg.norm(seg[-1] - seg[0]) / np.sum(np.linalg.norm(np.diff(seg, axis=0), axis=1))
            assert straight > 0.8, (bag.name, straight)
        for i in b[:3]:
            u = pos[i] - pos[max(i - 25, 0)]
            v = pos[min(i + 25, len(pos) - 1)] - pos[i]
            turn = np.degrees(np.arccos(u @ v / np.linalg.norm(u) / np.linalg.norm(v)))
            assert 55 < turn < 140, (bag.name, turn)


def test_corner_boundaries_on_a_synthetic_square() -> None:
    side = np.linspace(0, 1, 100, endpoint=False)
    square = np.concatenate(
        [
            np.c_[side, 0 * side],
            np.c_[1 + 0 * side, side],
            np.c_[1 - side, 1 + 0 * side],
            np.c_[0 * side, 1 - side],
        ]
    )
    pos = np.c_[square * 0.3, np.zeros(len(square))]
    b = corner_boundaries(pos)
    assert list(b) == pytest.approx([100, 200, 300], abs=3)


def test_table_despike_equals_per_demo_despike() -> None:
    from hil.trajectory import despike_table

    parts, singles = [], []
    for k, n in enumerate([120, 2, 90]):
        _, _, noisy = _still(n, seed=10 + k)
        if n > 10:
            noisy[[0, 5, n - 1]] += [0.04, 0.0, 0.0, 0, 0, 0, 0]
        parts.append(noisy)
        singles.append(despike(noisy, 0.01)[0])
    pose = np.concatenate(parts)
    starts = np.array([0, 120, 122])
    got, spike = despike_table(pose, starts, np.r_[starts[1:], len(pose)], 0.01)
    np.testing.assert_allclose(got, np.concatenate(singles), atol=1e-12)
    assert spike.sum() == 6
