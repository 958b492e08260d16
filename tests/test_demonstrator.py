"""The simulated DTEC demonstrator: geometry, primitives, collisions, noise, determinism."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from hil.capture import collision, motion, tracker
from hil.capture import demonstrator as dm
from hil.capture.calibration_sim import simulate_calibration
from hil.capture.demonstrator import ALL_PRIMITIVES, PRIMITIVES, Demonstration, simulate_demo, simulate_set
from hil.capture.motion import insert_margin, passing_tilt_range, plan_insert
from hil.capture.tracker import RoomDistortion, T_world_dtec
from hil.config import DtecFrame, TrackerNoise
from hil.geometry import matrix_to_quat, quat_angle, se3_inv, tilt_angle, transform_poses
from hil.task import FLANGE_THICKNESS, TILES, WEB_HEIGHT, Task, tile_corners, tile_hits_grid

LOC = (2.95, 1.5, 2.0)
QUIET = TrackerNoise(jitter_m=0, jitter_rad=0, distortion_m=0, dropout_rate=0, glitch_rate=0)
FAST = 0.6  # time_scale for tests: fewer samples, same geometry


def _demo(tile: str = "2x2", seed: int = 0, **kw: object) -> Demonstration:
    return simulate_demo(Task(LOC, tile, n_cells=int(kw.pop("n_cells", 1))), seed, time_scale=FAST, **kw)  # type: ignore[arg-type]


def _slide(plan: motion.InsertPlan, T_world_cell: np.ndarray, n: int) -> np.ndarray:
    """World poses ``(n, 7)`` along the plan's in-plane insert."""
    c = plan.c_start + np.linspace(0, 1, n)[:, None] * (plan.c_end - plan.c_start)
    q = np.broadcast_to(matrix_to_quat(plan.R_tilt), (n, 4))
    return transform_poses(T_world_cell, np.hstack([c, q]))


def _cells_sequences(d: Demonstration) -> list[list[str]]:
    """Primitive names per cell (a new cell starts at every ``approach``)."""
    out: list[list[str]] = []
    for _, name in d.primitives:
        if name == "approach":
            out.append([])
        out[-1].append(name)
    return out


@pytest.mark.parametrize("tile", ["2x2", "1x1"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noise_free_final_pose_rests_in_cell(tile: str, seed: int) -> None:
    d = _demo(tile, seed)
    target = d.task.target_pose(0)
    assert np.max(np.abs(d.pose_world[-1, :3] - target[:3])) < 1e-3
    assert quat_angle(d.pose_world[-1, 3:], target[3:]) < 1e-3
    # The tile really travelled: it started on the stand a metre below.
    assert target[2] - d.pose_world[0, 2] > 0.5


@pytest.mark.parametrize("tile", ["2x2", "1x1"])
@pytest.mark.parametrize("poor", [False, True])
def test_tile_is_tilted_whenever_it_crosses_the_flange_plane(tile: str, poor: bool) -> None:
    n_crossing = 0
    for seed in (3, 4):
        d = _demo(tile, seed, poor=poor)
        labels = d.primitive_labels()
        spec, zf = d.task.spec, d.task.location[2]
        centre = d.task.cell_center(0)
        for pose, name in zip(d.pose_world, labels, strict=True):
            if name == "approach":  # the empty palm, no tile
                continue
            z = tile_corners(pose, spec)[:, 2]
            near_cell = np.linalg.norm(pose[:2] - centre[:2]) < spec.pitch
            if z.min() < zf - 1e-4 and z.max() > zf + 1e-4 and near_cell:
                n_crossing += 1
                assert np.rad2deg(tilt_angle(pose[3:])) > 10.0, (seed, name)
    assert n_crossing > 10  # the check above ran on real crossings


@pytest.mark.parametrize("tile", ["2x2", "1x1"])
def test_primitives_follow_the_contract_order(tile: str) -> None:
    seen_optional: set[str] = set()
    for seed in range(6):
        d = _demo(tile, seed)
        (seq,) = _cells_sequences(d)
        assert [n for n in seq if n not in ("adjust", "release")] == list(PRIMITIVES)
        assert set(seq) <= set(ALL_PRIMITIVES)
        assert seq[-1] == "release" and seq.count("release") == 1  # the worker always lets go
        for k, name in enumerate(seq):
            if name == "adjust":  # a correction of the levelled tile, before lowering it
                assert seq[k - 1] == "level" and seq[k + 1] == "lower"
        seen_optional |= set(seq) & {"adjust", "release"}
        starts = [t for t, _ in d.primitives]
        assert starts[0] == 0.0 and np.all(np.diff(starts) > 0)
        # Labels agree with the primitive list and every primitive has samples.
        labels = d.primitive_labels()
        assert len(labels) == len(d.t)
        for t0, name in d.primitives:
            assert labels[np.searchsorted(d.t, t0)] == name
    assert seen_optional == {"adjust", "release"}  # both optional primitives do occur


@pytest.mark.parametrize("tile", ["2x2", "1x1"])
def test_good_demos_never_collide_poor_ones_do(tile: str) -> None:
    for seed in range(5):
        good = _demo(tile, seed)
        assert not good.poor and not good.collision.any()
        poor = _demo(tile, seed, poor=True)
        assert poor.poor and poor.collision.any()
        # The touch happens while passing the grid, not in the final resting pose.
        assert set(poor.primitive_labels()[poor.collision]) <= {"insert", "tilt", "level"}
        assert not poor.collision[-1]


def test_collision_signal_matches_the_grid_checker() -> None:
    d = _demo("2x2", 5, poor=True)
    labels = d.primitive_labels()
    for k in np.flatnonzero(labels == "insert"):
        assert d.collision[k] == tile_hits_grid(d.pose_world[k], d.task, inflate=collision.COLLIDER_INFLATE_M)


def test_seeded_determinism() -> None:
    noise = TrackerNoise(dropout_rate=0.02, glitch_rate=0.01)
    a = _demo("2x2", 11, noise=noise)
    b = _demo("2x2", 11, noise=noise)
    c = _demo("2x2", 12, noise=noise)
    for f in ("t", "pose_world", "pose_dtec", "recorded", "collision", "glitch"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert a.primitives == b.primitives and a.meta == b.meta
    assert len(a.t) != len(c.t) or not np.allclose(a.pose_world, c.pose_world)
    # Generators work too, and noise settings never change the motion itself.
    g = _demo("2x2", np.random.default_rng(11))  # type: ignore[arg-type]
    q = _demo("2x2", np.random.default_rng(11), noise=QUIET)  # type: ignore[arg-type]
    np.testing.assert_array_equal(g.pose_world, q.pose_world)
    assert not np.array_equal(g.pose_dtec, q.pose_dtec)


def test_multi_cell_task_repeats_the_sequence_per_cell() -> None:
    d = _demo("2x2", 7, n_cells=3)
    seqs = _cells_sequences(d)
    assert len(seqs) == 3
    for seq in seqs:
        assert [n for n in seq if n not in ("adjust", "release")] == list(PRIMITIVES)
    labels = d.primitive_labels()
    assert not d.collision.any()
    assert set(d.cell.tolist()) == {0, 1, 2} and np.all(np.diff(d.cell) >= 0)
    for i in range(3):
        # End of each cell's `lower`: the tile rests in *that* cell.
        idx = np.flatnonzero((labels == "lower") & (d.cell == i))
        end = d.pose_world[min(idx[-1] + 1, len(d.t) - 1)]
        assert np.max(np.abs(end[:3] - d.task.target_pose(i)[:3])) < 1e-3
    # The same observation (the tile on the stand) recurs at different steps.
    grasps = [d.pose_world[np.searchsorted(d.t, t0)] for t0, n in d.primitives if n == "grasp"]
    assert np.linalg.norm(grasps[0][:3] - grasps[2][:3]) < 0.15


def test_recorded_pose_is_the_ros_mapped_dtec_frame(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    real: Callable[..., np.ndarray] = tracker.unity_to_ros_pose

    def spy(pose: np.ndarray) -> np.ndarray:
        calls.append(len(pose))
        return real(pose)

    monkeypatch.setattr(tracker, "unity_to_ros_pose", spy)
    dtec = DtecFrame(origin=(1.2, -0.4, 0.1), yaw_deg=30.0)
    quiet = _demo("2x2", 2, noise=QUIET, dtec=dtec)
    assert calls == [len(quiet.t)]  # every sample went through ROS#'s Unity->ROS mapping
    expected = transform_poses(se3_inv(T_world_dtec(dtec)), quiet.pose_world)
    np.testing.assert_allclose(quiet.pose_dtec[:, :3], expected[:, :3], atol=1e-9)
    assert np.max(quat_angle(quiet.pose_dtec[:, 3:], expected[:, 3:])) < 1e-6
    # Right-handed, z up: the tile at the ceiling is ~2 m up in the recorded frame (not Unity's y).
    assert abs(quiet.pose_dtec[-1, 2] - (LOC[2] - 0.1)) < 0.02
    noisy = _demo("2x2", 2, dtec=dtec)
    ok = noisy.recorded & ~noisy.glitch
    err = np.linalg.norm(noisy.pose_dtec[ok, :3] - expected[ok, :3], axis=1)
    assert np.median(err) < 0.01 and np.max(err) < 0.03  # jitter + a few mm of room distortion
    jumps = np.linalg.norm(noisy.pose_dtec[noisy.glitch, :3] - expected[noisy.glitch, :3], axis=1)
    assert np.all(jumps > 0.015)


def test_T_world_dtec_is_yaw_then_origin() -> None:
    T = T_world_dtec(DtecFrame(origin=(1.0, 2.0, 0.5), yaw_deg=90.0))
    np.testing.assert_allclose(T @ [1.0, 0.0, 0.0, 1.0], [1.0, 3.0, 0.5, 1.0], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=1e-12)


def test_tracker_jitter_on_a_still_hold() -> None:
    noise = TrackerNoise(jitter_m=0.0005, distortion_m=0.003)
    rec = simulate_calibration(Task(LOC), readings=1000, seed=3, noise=noise, outlier_rate=0.0)
    for name in rec.reference:
        p = rec.pose_dtec[rec.point_name == name, :3]
        std = p.std(axis=0)
        assert np.all((std > 0.0004) & (std < 0.0006)), (name, std)
    # A demo's grasp dwell (sub-mm hand motion on top of the jitter) is still sub-mm.
    d = _demo("2x2", 1, noise=TrackerNoise(distortion_m=0.0, glitch_rate=0.0))
    grasp = (d.primitive_labels() == "grasp") & d.recorded
    assert np.all(d.pose_dtec[grasp, :3].std(axis=0) < 0.001)


def test_room_distortion_is_smooth_seeded_and_shared() -> None:
    f = RoomDistortion.create(5, amplitude_m=0.003, length_m=1.5)
    g = RoomDistortion.create(5, amplitude_m=0.003, length_m=1.5)
    h = RoomDistortion.create(6, amplitude_m=0.003, length_m=1.5)
    p = np.random.default_rng(0).uniform([0, 0, 0], [6, 5, 3], size=(2000, 3))
    np.testing.assert_array_equal(f(p), g(p))
    assert np.max(np.abs(f(p) - h(p))) > 0.001
    assert 0.0015 < f(p).std() < 0.006
    # Smooth: 1 cm apart, the field changes by far less than the jitter.
    assert np.max(np.linalg.norm(f(p + np.array([0.01, 0.0, 0.0])) - f(p), axis=1)) < 0.0001
    # Demo and calibration in the same room see the same offset at the same place.
    task = Task(LOC)
    noise = TrackerNoise(jitter_m=1e-6, jitter_rad=0, glitch_rate=0, dropout_rate=0)
    rec = simulate_calibration(task, readings=50, seed=1, noise=noise, outlier_rate=0.0, room_seed=5)
    T_dtec_world = se3_inv(T_world_dtec(DtecFrame()))
    for name, p_world in rec.reference.items():
        seen = rec.pose_dtec[rec.point_name == name, :3].mean(axis=0)
        expect = (T_dtec_world @ np.r_[p_world, 1.0])[:3] + T_dtec_world[:3, :3] @ f(p_world[None])[0]
        np.testing.assert_allclose(seen, expect, atol=1e-5)


def test_site_selects_the_room_by_default() -> None:
    task = Task(LOC)
    noise = TrackerNoise(jitter_m=0.0, jitter_rad=0.0, glitch_rate=0.0, dropout_rate=0.0)
    a = simulate_calibration(task, readings=10, seed=1, noise=noise, outlier_rate=0.0, site="site-q")
    b = simulate_calibration(
        task, readings=10, seed=1, noise=noise, outlier_rate=0.0, room_seed=tracker.room_seed_for("site-q")
    )
    c = simulate_calibration(task, readings=10, seed=1, noise=noise, outlier_rate=0.0, site="site-r")
    np.testing.assert_array_equal(a.pose_dtec, b.pose_dtec)
    assert np.max(np.abs(a.pose_dtec[:, :3] - c.pose_dtec[:, :3])) > 1e-4
    d = _demo("2x2", 0, site="site-q")
    assert d.meta["room_seed"] == a.meta["room_seed"] == tracker.room_seed_for("site-q")


def test_calibration_recording_layout() -> None:
    task = Task(LOC)
    rec = simulate_calibration(task, readings=728, seed=7, outlier_rate=0.02)
    assert len(rec.t) == len(rec.pose_dtec) == len(rec.point_name) == 728
    assert [n for _, n in rec.holds] == list(rec.reference) and len(rec.holds) == 5
    counts = [int(np.sum(rec.point_name == n)) for n in rec.reference]
    assert max(counts) - min(counts) <= 1 and sum(counts) == 728
    assert np.all(np.diff(rec.t) > 0)
    assert 3 <= rec.outlier.sum() <= 30
    # Jig: level, along the grid, within the per-hold orientation error.
    assert np.max(np.rad2deg(tilt_angle(rec.pose_world[:, 3:]))) < 1.0
    T_dtec_world = se3_inv(T_world_dtec(DtecFrame()))
    for name, p in rec.reference.items():
        held = rec.pose_dtec[(rec.point_name == name) & ~rec.outlier, :3]
        assert np.linalg.norm(np.median(held, axis=0) - (T_dtec_world @ np.r_[p, 1.0])[:3]) < 0.012
    with pytest.raises(ValueError, match="readings"):
        simulate_calibration(task, readings=3)


def test_insert_geometry_margin_agrees_with_the_collision_checker() -> None:
    for name, spec in TILES.items():
        task = Task(LOC, name)
        T = task.T_world_cell(0)
        lo, hi = passing_tilt_range(spec)
        assert insert_margin(spec, lo) > 0.01 and insert_margin(spec, np.deg2rad(10)) < 0
        # Either side of the analytic boundary (+-4 mm of margin) the exact SAT checker agrees.
        edge_ok, edge_bad = motion._solve_tilt(spec, 0.004), motion._solve_tilt(spec, -0.004)
        for tilt, should_hit in ((lo, False), (hi, False), (edge_ok, False), (edge_bad, True)):
            plan = plan_insert(spec, tilt, np.pi / 4)
            hits = collision.collision_signal(_slide(plan, T, 60), np.full(60, "insert"), task)
            assert hits.any() == should_hit, (name, np.rad2deg(tilt))
        # The slide starts below the flanges and ends with the lowest edge >= 2 cm over the web tops.
        plan = plan_insert(spec, lo, -np.pi / 4, lead=-1)
        zs = tile_corners(np.r_[plan.c_start, matrix_to_quat(plan.R_tilt)], spec)[:, 2]
        ze = tile_corners(np.r_[plan.c_end, matrix_to_quat(plan.R_tilt)], spec)[:, 2]
        assert zs.max() < -FLANGE_THICKNESS and ze.min() > WEB_HEIGHT + 0.02


def test_grid_aligned_tilt_cannot_pass_a_2x2_tile() -> None:
    """The geometry fact behind the 45 deg yaw: the untilted edge (0.603 m) spans the 0.586 m opening."""
    spec = TILES["2x2"]
    task = Task(LOC)
    for tilt in np.deg2rad([20.0, 35.0, 60.0]):
        plan = plan_insert(spec, tilt, 0.0)  # yaw 0: the edge axis is along the grid
        poses = _slide(plan, task.T_world_cell(0), 80)
        # Un-inflated tile ("lower" uses no inflation): even the bare tile cannot pass.
        assert collision.collision_signal(poses, np.full(80, "lower"), task).any()


def test_simulate_set_counts_seeds_and_flags() -> None:
    task = Task(LOC)
    demos = simulate_set(task, 3, seed=4, poor_share=0.34, noise=QUIET, time_scale=FAST)
    assert [d.poor for d in demos] == [False, False, False, True]
    assert [d.collision.any() for d in demos] == [False, False, False, True]
    seeds = [d.meta["seed"] for d in demos]
    assert len(set(seeds)) == 4
    again = simulate_demo(
        task, seeds[1], noise=QUIET, time_scale=FAST, room_seed=int(demos[1].meta["room_seed"])
    )  # type: ignore[arg-type, call-overload]
    np.testing.assert_array_equal(again.pose_world, demos[1].pose_world)
    assert demos[0].meta["software_version"] and demos[0].meta["tile"] == "2x2"
    with pytest.raises(ValueError, match="poor_share"):
        simulate_set(task, 2, seed=0, poor_share=1.5)


def test_dropouts_come_at_the_configured_rate() -> None:
    d = _demo("2x2", 0, noise=TrackerNoise(dropout_rate=0.05, glitch_rate=0.0))
    missing = 1.0 - d.recorded.mean()
    assert 0.02 < missing < 0.10


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ValueError, match="time_scale"):
        simulate_demo(Task(LOC), 0, time_scale=0.0)
    with pytest.raises(ValueError, match="location z"):
        simulate_demo(Task((2.95, 1.5, 1.2)), 0)
    with pytest.raises(ValueError, match="lead"):
        plan_insert(TILES["2x2"], 0.5, 0.0, lead=0)


def _level_end_offsets(d: Demonstration) -> list[tuple[float, str]]:
    """Per cell: the tile's horizontal offset (m) from the cell centre at the end of ``level``, and
    the primitive that follows."""
    names = [n for _, n in d.primitives]
    starts = [t for t, _ in d.primitives]
    out = []
    for k, name in enumerate(names):
        if name == "level":
            last = int(np.flatnonzero(d.t < starts[k + 1])[-1]) + 1  # the next primitive's first sample
            off = d.pose_world[last, :2] - d.task.cell_center(int(d.cell[last]))[:2]
            out.append((float(np.linalg.norm(off)), names[k + 1]))
    return out


@pytest.mark.parametrize("tile", ["2x2", "1x1"])
def test_adjust_happens_exactly_when_the_levelled_tile_is_visibly_off(tile: str) -> None:
    limit = dm.adjust_threshold(TILES[tile])
    assert 0.0015 < limit < 0.0025  # half the slack between the webs
    seen = set()
    for seed in range(8):
        d = _demo(tile, seed, n_cells=2)
        for off, nxt in _level_end_offsets(d):
            assert nxt == ("adjust" if off > limit else "lower"), (seed, off)
            seen.add(nxt)
        # After an adjust the tile is lowered from straight above the cell centre.
        names = [n for _, n in d.primitives]
        for k in np.flatnonzero(np.array(names) == "adjust"):
            first = int(np.searchsorted(d.t, d.primitives[k + 1][0]))
            centre = d.task.cell_center(int(d.cell[first]))
            assert np.linalg.norm(d.pose_world[first, :2] - centre[:2]) < 1e-3
    assert seen == {"adjust", "lower"}
    # A fussier worker (a lower threshold) also corrects some everyday sub-slack placements.
    strict = [_demo(tile, s, n_cells=2, adjust_threshold_m=0.001) for s in range(8)]
    loose = [_demo(tile, s, n_cells=2) for s in range(8)]
    n_adj = [sum(n == "adjust" for d in ds for _, n in d.primitives) for ds in (strict, loose)]
    assert n_adj[0] > n_adj[1]
    with pytest.raises(ValueError, match="adjust_threshold_m"):
        _demo(tile, 0, adjust_threshold_m=0.01)
    with pytest.raises(ValueError, match="adjust_threshold_m"):
        _demo(tile, 0, adjust_threshold_m=0.0)
