"""Execution: trial variations, statistics, execution.json, replay admissibility, the flow."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from hil.config import Params, load_params
from hil.geometry import pose_to_matrix, quat_to_matrix
from hil.robot.clearance import clear_grid, transit_clearance
from hil.robot.execute import EXECUTION_FILE, execute_run, replay_admissible
from hil.robot.object_path import ObjectPath, final_approach, offset_after_pickup, retarget_start
from hil.robot.outcome import FAILURE_REASONS
from hil.robot.planning import _turned_starts, cached_kinematics, plan_path
from hil.robot.sources import replay_source
from hil.robot.trials import TrialRecord, summarize, trial_specs, wilson_interval
from hil.task import ORIGINAL_LOCATION, Task


def _path(n: int = 50) -> ObjectPath:
    t = np.linspace(0, 5, n)
    pose = np.zeros((n, 7))
    pose[:, 0] = np.linspace(2.6, 3.25, n)
    pose[:, 1] = 0.9
    pose[:, 2] = np.linspace(1.9, 2.1, n)
    pose[:, 6] = 1.0
    prim = np.array(["lift"] * 10 + ["transport"] * 15 + ["tilt"] * 10 + ["insert"] * 10 + ["lower"] * 5)
    return ObjectPath(t, pose, prim)


def test_wilson_interval_known_values() -> None:
    lo, hi = wilson_interval(4, 5)
    assert lo == pytest.approx(0.3755, abs=1e-3) and hi == pytest.approx(0.9638, abs=1e-3)
    assert wilson_interval(0, 5)[0] == 0.0 and wilson_interval(5, 5)[1] == 1.0


def test_retarget_start_moves_pickup_and_keeps_the_grid_part() -> None:
    path = _path()
    start = path.pose_world[0].copy()
    start[:2] += [0.01, -0.02]
    yaw = math.radians(2.0)
    start[3:7] = [0, 0, math.sin(yaw / 2), math.cos(yaw / 2)]
    out = retarget_start(path, start)
    assert np.allclose(out.pose_world[0], start, atol=1e-12)
    i = path.first("tilt")
    assert i is not None
    assert np.allclose(out.pose_world[i:], path.pose_world[i:], atol=1e-12)
    R = quat_to_matrix(out.pose_world[5, 3:7])
    assert 0 < math.atan2(R[1, 0], R[0, 0]) < yaw  # fading, not jumping


def test_calibration_offset_fades_in_after_pickup() -> None:
    path = _path()
    d = np.array([0.0005, -0.0003, 0.0002])
    out = offset_after_pickup(path, d)
    assert np.allclose(out.pose_world[0, :3], path.pose_world[0, :3])
    assert np.allclose(out.pose_world[-1, :3] - path.pose_world[-1, :3], d)


def test_final_approach_makes_the_last_of_the_descent_vertical_at_the_end_pose() -> None:
    n = 60
    t = np.linspace(0, 3, n)
    pose = np.zeros((n, 7))
    pose[:, 0] = np.linspace(3.2, 3.206, n)  # a learned lower drifting 6 mm sideways ...
    pose[:, 1] = 1.2
    pose[:40, 2] = np.linspace(2.16, 2.008, 40)  # ... on its way down from 160 mm to rest
    pose[40:, 2] = 2.008
    yaw = np.radians(np.linspace(0.3, 0.0, n))  # and turning 0.3 deg
    pose[:, 5], pose[:, 6] = np.sin(yaw / 2), np.cos(yaw / 2)
    path = ObjectPath(t, pose, np.array(["level"] * 10 + ["lower"] * 30 + ["release"] * 20))
    out = final_approach(path, 0.05)
    low = np.flatnonzero(out.pose_world[:, 2] - out.pose_world[-1, 2] <= 0.05)
    assert np.allclose(out.pose_world[low, :2], pose[-1, :2], atol=1e-12)  # vertical ...
    assert np.allclose(out.pose_world[low, 3:7], pose[-1, 3:7], atol=1e-9)  # ... at the end pose
    assert np.array_equal(out.pose_world[:, 2], pose[:, 2])  # heights untouched
    assert np.array_equal(out.pose_world[:10], pose[:10])  # level untouched
    high = np.flatnonzero(out.pose_world[:, 2] - out.pose_world[-1, 2] >= 0.1)
    assert np.array_equal(out.pose_world[high], pose[high])  # 2 h above the end: untouched
    assert np.all(np.abs(np.diff(out.pose_world[:, 0])) <= 0.006 / 4)  # the alignment is gradual
    assert final_approach(path, 0.0) is path


def test_object_path_validates_shapes() -> None:
    with pytest.raises(ValueError, match="do not agree"):
        ObjectPath(np.arange(3.0), np.zeros((4, 7)), np.array(["a"] * 3))
    with pytest.raises(ValueError, match="strictly increasing"):
        ObjectPath(np.zeros(3), np.zeros((3, 7)), np.array(["a"] * 3))


def test_summarize_counts_reasons() -> None:
    recs = [
        TrialRecord(trial=0, seed=1, success=True, reason=None, placement_error_m=0.001),
        TrialRecord(trial=1, seed=2, success=False, reason="misplaced", placement_error_m=0.008),
        TrialRecord(trial=2, seed=3, success=False, reason="unreachable"),
    ]
    s = summarize(recs)
    assert s.success_rate == pytest.approx(1 / 3)
    assert s.failures["misplaced"] == 1 and s.failures["unreachable"] == 1
    assert s.placement_error_m == {"median": pytest.approx(0.0045), "max": pytest.approx(0.008)}
    assert set(s.failures) == set(FAILURE_REASONS)
    assert "wall_s" not in s.to_json(run_facts=False) and "wall_s_per_trial" in s.to_json()


def test_execute_run_writes_execution_json(tmp_path: Path) -> None:
    params = load_params(None, ["runtime.workers=1"])
    task = Task(location=ORIGINAL_LOCATION)
    make = replay_source(params.execute, task, "sim:1")
    summary = execute_run(
        params.execute, params.trajectory, task, make, tmp_path, trials=2, seed=5, source={"kind": "replay"}
    )
    doc = json.loads((tmp_path / EXECUTION_FILE).read_text())
    assert doc["trials"] == 2 and len(doc["records"]) == 2
    assert summary.success_rate == doc["success_rate"]
    assert sum(doc["failures"].values()) + doc["successes"] == 2
    for r in doc["records"]:
        assert r["success"] == (r["reason"] is None)
        assert r["reason"] is None or r["reason"] in FAILURE_REASONS
    # Different trials draw different pick-up poses.
    specs = trial_specs(params.execute, params.trajectory, task, make, 2, 5)
    assert not np.allclose(specs[0].pickup_pose, specs[1].pickup_pose)


def test_replay_admissible_accepts_a_reachable_lowering(tmp_path: Path) -> None:
    task = Task(location=ORIGINAL_LOCATION)
    target = task.target_pose(0)
    poses = np.repeat(target[None], 10, axis=0)
    poses[:, 2] += np.linspace(0.06, 0.0, 10)
    assert replay_admissible(poses, task, Params().execute) is True
    with pytest.raises(ValueError, match=r"\(n >= 2, 7\)"):
        replay_admissible(np.zeros((3, 6)), task)


def _swing_path(kin: object, q_a: np.ndarray, dq: np.ndarray, n: int = 3) -> ObjectPath:
    """TCP poses along a joint-space motion from ``q_a`` by ``dq``, sampled at only ``n`` waypoints."""
    from hil.geometry import matrix_to_quat

    qs = np.linspace(q_a, q_a + dq, n)
    T = [kin.fk(q) for q in qs]  # type: ignore[attr-defined]
    poses = np.array([[*t[:3, 3], *matrix_to_quat(t[:3, :3])] for t in T])
    return ObjectPath(np.arange(n) * 0.05, poses, np.array(["level"] * n))


def test_a_fast_wrist_swing_near_the_singularity_is_planned_not_called_a_branch_jump() -> None:
    """Near A5 = 0, A4 and A6 turn 50 deg against each other while the tool moves 2 cm: sampled
    coarsely that is a 25 deg step per waypoint (more than max_jump_deg) but a continuous motion."""
    params = Params()
    kin = cached_kinematics(params.execute.robot)
    q_a = np.radians([-95.0, -10.0, -90.0, -60.0, -3.0, 20.0])
    path = _swing_path(kin, q_a, np.radians([0, 0, 0, 50.0, 0, -50.0]))
    raw = kin.ik_path(path.pose_world, q_a, max_jump_rad=math.radians(params.execute.robot.max_jump_deg))
    assert raw.jumps, "the coarse path should step further than max_jump_deg"
    plan = plan_path(kin, path, params.execute, np.random.default_rng(0))
    assert plan.reason is None, plan.detail
    assert plan.jumps == 0
    steps = np.abs(np.diff(plan.q, axis=0)).max(axis=1)
    assert steps.max() <= math.radians(params.execute.robot.max_jump_deg)
    assert np.all(np.diff(plan.t) > 0)
    # The inserted waypoints follow the tool path: the tile is released where the path ends.
    T_end = kin.fk(plan.q[plan.release])
    assert np.linalg.norm(T_end[:3, 3] - path.pose_world[-1, :3]) < 1e-4


def test_flipped_wrist_and_turned_starts_reach_the_same_pose() -> None:
    params = Params()
    kin = cached_kinematics(params.execute.robot)
    q0 = np.radians([-95.0, -10.0, -90.0, 100.0, -30.0, 20.0])
    alts = _turned_starts(kin, q0, params.execute.robot.wrist_joint)
    assert alts, "a KR120 start has other joint solutions of the same pose"
    flipped = [q for q in alts if np.sign(q[4]) != np.sign(q0[4])]
    assert flipped
    for q in alts:
        assert kin.within_limits(q)
        assert np.abs(kin.fk(q) - kin.fk(q0)).max() <= 1e-6


def test_clear_grid_pushes_a_touching_path_clear_and_leaves_the_rest() -> None:
    params = Params()
    task = Task(location=ORIGINAL_LOCATION)
    c = task.cell_center(0)
    n = 55
    pose = np.zeros((n, 7))
    pose[:, :3] = [c[0] + 0.25, c[1], c[2] - 0.04]  # under a T-bar, level
    pose[:, 6] = 1.0
    prim = np.array(["transport"] * 5 + ["insert"] * 30 + ["lower"] * 20)
    far = ObjectPath(np.arange(n) * 0.05, pose, prim)
    gap = transit_clearance(far, task, params.execute.robot, every=1)
    assert 0.01 < gap < 0.05
    pose_touch = pose.copy()
    pose_touch[5:35, 2] += gap + 0.001  # the insert part goes 1 mm into the flange
    path = ObjectPath(far.t, pose_touch, prim)
    assert transit_clearance(path, task, params.execute.robot, every=1) == pytest.approx(-0.001, abs=2e-4)
    out, info = clear_grid(path, task, params.execute.robot, margin_m=0.003)
    assert info["before_m"] == pytest.approx(-0.001, abs=2e-4)
    assert info["after_m"] >= 0.003 - 2e-4
    assert transit_clearance(out, task, params.execute.robot, every=1) >= 0.003 - 2e-4
    assert 0.003 < info["max_shift_m"] < 0.01
    # The push fades out within 3 sigma (0.45 s) into lower: its end, the placement, is untouched.
    assert np.array_equal(out.pose_world[45:], path.pose_world[45:])
    assert np.array_equal(out.pose_world[:, 3:], path.pose_world[:, 3:])  # translation only
    # Far from the grid nothing moves; margin 0 turns it off.
    same, info = clear_grid(far, task, params.execute.robot, margin_m=0.003)
    assert np.array_equal(same.pose_world, far.pose_world) and info["max_shift_m"] == 0.0
    off, _ = clear_grid(path, task, params.execute.robot, margin_m=0.0)
    assert np.array_equal(off.pose_world, path.pose_world)


def test_clear_grid_keeps_the_links_that_move_with_the_tool_off_the_grid() -> None:
    """A level tile 20 cm above the flanges is clear of the grid, but link_6 under it, at the
    tool, reaches into a flange: clear_grid pushes the path until that link is clear as well. The
    robot's own links, posed by IK along the path, confirm both (the probe is link_6 where the
    tile's pose puts it), and the probe is gone from the scene afterwards."""
    from hil.geometry import pose_to_matrix
    from hil.robot.sim import CeilingScene

    params = Params()
    ep = params.execute
    task = Task(location=ORIGINAL_LOCATION)
    kin = cached_kinematics(ep.robot)
    c = task.cell_center(0)
    n = 55
    pose = np.zeros((n, 7))
    pose[:, :3] = [c[0] + 0.24, c[1], c[2] + 0.2]  # the tile level, its tool under a flange's edge
    pose[:, 6] = 1.0
    prim = np.array(["transport"] * 5 + ["level"] * 30 + ["lower"] * 20)
    path = ObjectPath(np.arange(n) * 0.05, pose, prim)

    def arm_clearance(p: ObjectPath) -> tuple[float, str]:
        traj = kin.ik_path(pose_to_matrix(p.pose_world[5:35]), None, tol=ep.robot.ik_tolerance_m)
        assert not traj.failed
        with CeilingScene(task, ep.robot, None) as scene:
            d, _, _, link = scene.arm_clearance(traj.q)
        return d, link

    d, link = arm_clearance(path)
    assert d < -0.001 and link == "link_6"
    assert transit_clearance(path, task, ep.robot, every=1) > 0.02  # the tile itself is clear
    with CeilingScene(task, ep.robot, None) as scene:
        bodies = scene.p.getNumBodies(physicsClientId=scene.client)
        q = kin.ik(pose_to_matrix(pose[10]), tol=ep.robot.ik_tolerance_m).q
        scene.set_robot(q)
        link_box = scene.p.getAABB(scene.robot, scene.link_index["link_6"], physicsClientId=scene.client)
        with scene.held_links() as held:
            held.place(pose[10])
            probe_box = scene.p.getAABB(held.body, physicsClientId=scene.client)
        np.testing.assert_allclose(probe_box, link_box, atol=1e-6)
        assert scene.p.getNumBodies(physicsClientId=scene.client) == bodies
    out, info = clear_grid(path, task, ep.robot, margin_m=0.003)
    assert 0.003 < info["max_shift_m"] < 0.02
    assert np.array_equal(out.pose_world[:, 3:], path.pose_world[:, 3:])  # translation only
    d, _ = arm_clearance(out)
    assert d >= 0.003 - 5e-4


def test_clear_grid_keeps_the_tools_links_off_the_pick_up_stand_in_transport() -> None:
    """A tile carried off the stand 17 cm up and sideways sweeps link_6, hanging under the tool,
    19 mm through a rail of the stand: the push in transport moves the path until that link is
    clear, as the robot's own link_6, posed by IK along the path, confirms (links that do not move
    rigidly with the tool are the plan's arm check's). Without a stand in the scene nothing moves."""
    from hil.geometry import pose_to_matrix
    from hil.robot.object_path import stand_pose
    from hil.robot.sim import CeilingScene

    ep = Params().execute
    task = Task(location=ORIGINAL_LOCATION)
    kin = cached_kinematics(ep.robot)
    pickup = stand_pose(ep, task)
    n = 60
    pose = np.repeat(pickup[None], n, axis=0)
    pose[:, 0] += np.linspace(0.0, 0.5, n)
    pose[:, 2] += 0.17
    path = ObjectPath(np.arange(n) * 0.05, pose, np.array(["transport"] * n))

    def link6_clearance(p: ObjectPath) -> float:
        """link_6's smallest distance to the stand along ``p``, the arm posed by IK."""
        traj = kin.ik_path(pose_to_matrix(p.pose_world), None, tol=ep.robot.ik_tolerance_m)
        assert not traj.failed
        best = 0.1
        with CeilingScene(task, ep.robot, pickup) as scene:
            six = scene.link_index["link_6"]
            for q in traj.q:
                scene.set_robot(q)
                for cp in scene.p.getClosestPoints(
                    scene.robot, scene.stand, 0.1, linkIndexA=six, physicsClientId=scene.client
                ):
                    best = min(best, float(cp[8]))
        return best

    assert link6_clearance(path) < -0.015
    with CeilingScene(task, ep.robot, pickup) as scene:
        out, info = clear_grid(path, task, ep.robot, margin_m=0.003, scene=scene)
    assert 0.005 < info["max_shift_m"] < 0.06
    assert np.array_equal(out.pose_world[:, 3:], path.pose_world[:, 3:])  # translation only
    assert link6_clearance(out) >= 0.003 - 5e-4
    same, info = clear_grid(path, task, ep.robot, margin_m=0.003)  # a scene of its own: no stand
    assert np.array_equal(same.pose_world, path.pose_world) and info["max_shift_m"] == 0.0


def test_a_path_through_the_wrist_singularity_is_planned_from_the_flipped_wrist() -> None:
    """At A5 = 0 the IK may split the turn between A4 and A6 anyhow and jump between branches at
    waypoints no refinement makes continuous. This 'level' part of a sampled D3 policy path did so
    (the robot rejected the sample): from the flipped wrist the same start pose plans without a jump."""
    ep = Params().execute
    doc = json.loads((Path(__file__).parent / "data" / "wrist_singularity_path.json").read_text())
    pose = np.asarray(doc["pose"], dtype=float)
    n = len(pose)
    path = ObjectPath(np.arange(n) / ep.control_rate_hz, pose, np.array(["level"] * n))
    kin = cached_kinematics(ep.robot)
    raw = kin.ik_path(
        pose_to_matrix(pose),
        None,
        tol=ep.robot.ik_tolerance_m,
        max_jump_rad=math.radians(ep.robot.max_jump_deg),
    )
    assert raw.jumps and not raw.failed, "the path should jump between branches from the nominal wrist"
    plan = plan_path(kin, path, ep, np.random.default_rng(0))
    assert plan.reason is None, plan.detail
    assert plan.jumps == 0
    assert np.abs(np.diff(plan.q, axis=0)).max() <= math.radians(ep.robot.max_jump_deg)
    T_end = kin.fk(plan.q[plan.release])
    assert np.linalg.norm(T_end[:3, 3] - pose[-1, :3]) < 1e-4


def test_a_plan_whose_start_hint_fails_is_planned_afresh_with_its_events_where_the_path_has_them() -> None:
    """A trial starts its IK from its strategy's start joints. When that start cannot follow the
    path, the plan is made afresh; its grasp, lower and release waypoints must still be the path's.
    They were read off the failed attempt's refined waypoints: the tile was let go up to 0.39 m
    early (D3 at (3.55, 1.20, 2.20): 9 cm above the flanges, then it fell back through the cell)."""
    ep = Params().execute
    doc = json.loads((Path(__file__).parent / "data" / "wrist_singularity_path.json").read_text())
    pose = np.asarray(doc["pose"], dtype=float)
    n = len(pose)
    prim = np.array(["level"] * (n - 8) + ["lower"] * 8)
    path = ObjectPath(np.arange(n) / ep.control_rate_hz, pose, prim)
    kin = cached_kinematics(ep.robot)
    nominal = plan_path(kin, path, ep, np.random.default_rng(0))
    # The same start pose with A4 near 0 and A6 a full turn down: the wrist swing runs it into its
    # limit after the first jump is refined.
    hint = next(
        q
        for q in [nominal.q[0], *_turned_starts(kin, nominal.q[0], ep.robot.wrist_joint)]
        if abs(q[3]) < math.pi / 2 and q[5] < -math.pi
    )
    plan = plan_path(kin, path, ep, np.random.default_rng(0), hint)
    assert plan.reason is None, plan.detail
    T_obj = pose_to_matrix(pose)
    for index, k in ((plan.grasp, 0), (plan.transit_end, n - 8), (plan.release, n - 1)):
        assert np.linalg.norm(kin.fk(plan.q[index])[:3, 3] - T_obj[k][:3, 3]) < 1e-4


@pytest.mark.flow
def test_execute_task_flow_replays_only_when_asked(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "prefect"))
    monkeypatch.setenv("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    from flows.execute import execute_flow, execute_task_flow

    out = tmp_path / "run"
    summary = execute_task_flow(
        location=list(ORIGINAL_LOCATION),
        out=str(out),
        replay="sim:2",
        trials=1,
        overrides=["runtime.workers=1"],
    )
    # The Table-3 stage never falls back to a replay: a dataset without a model is an error naming it.
    with pytest.raises(FileNotFoundError, match=r"nowhere/D1: no trained model"):
        execute_flow(
            models=str(tmp_path / "nowhere"), out=str(tmp_path / "eval"), overrides=["runtime.workers=1"]
        )
    assert not (tmp_path / "eval").exists()
    assert summary["trials"] == 1
    assert (out / EXECUTION_FILE).exists()
    assert os.path.getsize(out / EXECUTION_FILE) > 100


def test_the_forecast_is_the_posterior_mean_share_of_trials_the_checks_accept() -> None:
    from hil.robot.forecast import Forecast

    f = Forecast(True, "", samples=8, accepted=6, draws=8, first=3)
    assert f.p_success == pytest.approx(7 / 10) and f.p_first == pytest.approx(4 / 10)
    assert Forecast(True, "", 8, 8, 8, 8).p_success == pytest.approx(0.9)  # never certain from 8
    assert Forecast(True, "", 8, 0, 8).p_success == pytest.approx(0.1)
    assert Forecast(False, "far", 0, 0, 8).p_success == 0.0


@pytest.mark.parametrize(
    ("location", "why"),
    [
        ((5.0, 1.5, 2.0), "no arm configuration puts the tile at the cell"),  # beyond the arm
        ((2.95, 1.5, 2.6), "a clean demonstration of the cell"),  # placement in reach, the motion not
        # Right above the pick-up stand: the wrist under the tile would be in the stand.
        ((2.35, 1.5, 2.0), "link_5 is 90 mm into the pick-up stand (execute.stand)"),
    ],
)
def test_a_cell_out_of_reach_runs_no_trial(tmp_path: Path, location: tuple[float, ...], why: str) -> None:
    params = Params()
    ep = params.execute.model_copy(update={"forecast_samples": 2})
    task = Task(location=location, tile="2x2")  # type: ignore[arg-type]
    summary = execute_run(ep, params.trajectory, task, replay_source(ep, task, "sim:2"), tmp_path, trials=3)
    assert (
        summary.trials == 0 and summary.abstained is not None and summary.abstained.startswith("out of reach")
    )
    assert why in summary.abstained
    doc = json.loads((tmp_path / EXECUTION_FILE).read_text())
    assert doc["forecast"]["reachable"] is False and doc["records"] == []


def test_a_task_the_samples_fail_is_predicted_to_fail_and_abstains_when_asked(tmp_path: Path) -> None:
    params = Params()
    ep = params.execute.model_copy(update={"forecast_samples": 3})
    high = Task(
        location=(2.95, 1.5, 2.3), tile="2x2"
    )  # reached by a clean demo; noisy replays fail the checks
    make = replay_source(ep, high, "sim:2")
    abstained = execute_run(ep, params.trajectory, high, make, tmp_path / "a", trials=2, min_success=0.5)
    assert abstained.trials == 0 and abstained.forecast is not None
    assert abstained.forecast["reachable"] is True and abstained.forecast["accepted"] == 0
    assert abstained.abstained is not None and "P(success) 0.20 is below 0.50" in abstained.abstained
    ran = execute_run(ep, params.trajectory, high, make, tmp_path / "b", trials=2)
    assert ran.trials == 2 and ran.abstained is None and ran.successes == 0  # as predicted
    home = Task(location=ORIGINAL_LOCATION, tile="2x2")
    ok = execute_run(ep, params.trajectory, home, replay_source(ep, home, "sim:2"), tmp_path / "c", trials=2)
    assert (
        ok.forecast is not None and ok.forecast["first"] == ok.forecast["accepted"] == 3 and ok.successes == 2
    )


def test_a_sample_whose_path_ends_away_from_the_cell_is_rejected_before_anything_moves() -> None:
    from dataclasses import replace

    from hil.robot.sim import CeilingScene
    from hil.robot.trials import check_draw

    params = Params()
    ep = params.execute
    task = Task(location=ORIGINAL_LOCATION, tile="2x2")
    spec = trial_specs(ep, params.trajectory, task, replay_source(ep, task, "sim:2"), 1, 0)[0]
    moved = np.asarray(spec.path_pose).copy()
    moved[:, 0] += np.linspace(0.0, 0.1, len(moved))  # drifts 10 cm off by the end
    with CeilingScene(task, ep.robot, spec.pickup_pose) as scene:
        assert check_draw(spec, task, scene, 0)[3] is None
        _, plan, _, why = check_draw(replace(spec, path_pose=moved), task, scene, 0)
    assert plan is None and why is not None and why.startswith("placement: the tile path ends")
    assert 90 <= float(why.split("ends ")[1].split(" mm")[0]) <= 110


def test_the_arm_sweeping_through_its_pick_up_stand_fails_the_trial_and_is_foreseen(tmp_path: Path) -> None:
    from hil.robot.sim import CeilingScene
    from hil.robot.trials import ARM_INTO_STAND, check_draw

    # At x = 2.65 m the placement is clear of the stand, but the demonstrated way through the
    # opening, back over the stand above the ceiling, brings the wrist down into it.
    params = Params()
    ep = params.execute.model_copy(update={"forecast_samples": 2})
    task = Task(location=(2.65, 1.5, 2.0), tile="2x2")
    spec = trial_specs(ep, params.trajectory, task, replay_source(ep, task, "sim"), 1, 0)[0]
    with CeilingScene(task, ep.robot, spec.pickup_pose) as scene:
        _, plan, _, why = check_draw(spec, task, scene, 0)
        assert plan is not None and plan.reason is None  # it can be planned ...
        assert why is not None and why.startswith(ARM_INTO_STAND + ": ")  # ... but is not accepted
        assert "mm (link_" in why and check_draw(spec, task, scene, 0, arm=False)[3] is None
    s = execute_run(ep, params.trajectory, task, replay_source(ep, task, "sim"), tmp_path, trials=1)
    assert s.forecast is not None and s.forecast["reachable"] and s.forecast["accepted"] == 0
    assert s.forecast["failures"] == {"arm into the pick-up stand": 2}
    rec = json.loads((tmp_path / EXECUTION_FILE).read_text())["records"][0]
    assert rec["reason"] == "robot_collision" and rec["robot_grid_contacts"] == 0
    assert rec["robot_stand_contacts"] > 0 and "pick-up stand" in rec["detail"]
    # Asked for at least some P(success), the task abstains and says what the checks found.
    make = replay_source(ep, task, "sim")
    asked = execute_run(ep, params.trajectory, task, make, tmp_path / "asked", trials=1, min_success=0.5)
    assert asked.trials == 0 and asked.abstained is not None
    assert asked.abstained.endswith("(against the others: arm into the pick-up stand: 2)")


def test_a_last_sample_that_grazes_a_t_bar_is_still_executed_and_counted_by_the_forecast() -> None:
    from dataclasses import replace

    from hil.robot.sim import CeilingScene
    from hil.robot.trials import TILE_GRID_REJECTION, check_draw, draws_accepted, run_trial

    params = Params()
    ep = params.execute.model_copy(update={"draws": 1})
    task = Task(location=ORIGINAL_LOCATION, tile="2x2")
    spec = trial_specs(ep, params.trajectory, task, replay_source(ep, task, "sim:2"), 1, 0)[0]
    pose = np.asarray(spec.path_pose).copy()
    insert = np.flatnonzero(np.asarray(spec.path_primitive) == "insert")
    k = np.arange(len(pose))
    pose[:, 2] += 0.06 * np.exp(-0.5 * ((k - insert[len(insert) // 2]) / (len(insert) / 4)) ** 2)
    grazing = replace(spec, path_pose=pose)  # lifted 6 cm into the grid half-way through the insert
    with CeilingScene(task, ep.robot, grazing.pickup_pose) as scene:
        why = check_draw(grazing, task, scene, 0)[3]
        # 25 mm into the T-bar after clear_grid: deeper than execute.graze_tolerance_m (20 mm) ...
        assert why == f"{TILE_GRID_REJECTION}: -25.5 mm"
        # ... and accepted by a robot told to execute grazes up to 30 mm.
        wider = replace(grazing, execute=ep.model_copy(update={"graze_tolerance_m": 0.03}))
        assert check_draw(wider, task, scene, 0)[3] is None
    # Not a first-sample success, but the forecast expects the executed sample to place the tile ...
    assert draws_accepted(grazing)[:3] == (False, True, True)
    # ... and the physics does (the tile is pushed along the T-bar, bench/forecast_proxies.py).
    assert run_trial(grazing).success


def test_a_grid_installed_off_its_design_jams_the_tile_unless_the_task_is_corrected() -> None:
    """execute.site_offset_m moves the grid in the physics only: the robot, planning for the design
    location, jams the tile into a T-bar 3 cm away; planning for the corrected location (the
    offset now in the task, none left in the site) places it in the real cell."""
    from hil.robot.trials import run_trial, site_task

    params = Params()
    off = (0.03, 0.0, 0.0)
    task = Task(location=ORIGINAL_LOCATION, tile="2x2")
    ep = params.execute.model_copy(update={"site_offset_m": off})
    spec = trial_specs(ep, params.trajectory, task, replay_source(ep, task, "sim:1"), 1, 0)[0]
    missed = run_trial(spec)
    assert not missed.success and missed.reason == "tile_jammed"
    real = site_task(task, ep.site_offset_m)
    assert real.location == pytest.approx(np.asarray(ORIGINAL_LOCATION) + off)
    assert missed.placement_error_m is not None and missed.placement_error_m > 0.02  # from the real cell
    ep0 = params.execute  # the task now at the real cell: nothing left to correct
    fixed = trial_specs(ep0, params.trajectory, real, replay_source(ep0, real, "sim:1"), 1, 0)[0]
    placed = run_trial(fixed)
    assert placed.success, placed.detail
    assert site_task(task, ep0.site_offset_m) is task
