"""The pybullet scene: FK cross-check, a clean replay seats the tile, collisions and reach are scored."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hil.config import Params
from hil.geometry import make_transform, matrix_to_pose, pose_to_matrix
from hil.robot.execute import replay_admissible
from hil.robot.kinematics import Kinematics
from hil.robot.object_path import ObjectPath
from hil.robot.outcome import (
    MISPLACED,
    ROBOT_COLLISION,
    TILE_JAMMED,
    UNREACHABLE,
    failure_reason,
    score_placement,
)
from hil.robot.planning import plan_path
from hil.robot.sim import CeilingScene
from hil.robot.sources import replay_source
from hil.robot.trials import run_trial, trial_specs
from hil.task import NEW_LOCATION, ORIGINAL_LOCATION, Task

pytestmark = pytest.mark.filterwarnings("ignore")


@pytest.fixture(scope="module")
def params() -> Params:
    return Params()


@pytest.fixture(scope="module")
def kin(params: Params) -> Kinematics:
    return Kinematics.from_params(params.execute.robot)


@pytest.fixture(scope="module")
def task() -> Task:
    return Task(location=ORIGINAL_LOCATION)


def test_pinocchio_fk_matches_pybullet(params: Params, kin: Kinematics, task: Task) -> None:
    rng = np.random.default_rng(3)
    with CeilingScene(task, params.execute.robot, None) as scene:
        for _ in range(10):
            q = rng.uniform(kin.lower, kin.upper)
            scene.set_robot(q)
            for frame in ("tool0", "link_4", "flange"):
                T_pin = kin.fk(q, frame)
                T_pb = pose_to_matrix(scene.link_pose(frame))
                assert np.linalg.norm(T_pin[:3, 3] - T_pb[:3, 3]) < 1e-6
                assert np.abs(T_pin[:3, :3] - T_pb[:3, :3]).max() < 1e-6


@pytest.mark.parametrize("location", [ORIGINAL_LOCATION, NEW_LOCATION])
def test_clean_demonstration_replay_succeeds(params: Params, location: tuple[float, float, float]) -> None:
    """A whole clean simulated demo (pick-up to release), replayed with the trial variations, succeeds.

    The robot picks the tile off its stand, follows the demonstrated tilt, in-plane insert and level
    through the opening with no link touching the T-bar grid (target cell + neighbouring ring), and
    leaves the tile seated, level and within 5 mm.
    """
    task = Task(location=location)
    make = replay_source(params.execute, task, "sim:0")
    spec = trial_specs(params.execute, params.trajectory, task, make, 1, 0)[0]
    assert spec.path_primitive[0] == "grasp" and spec.path_primitive[-1] in ("lower", "release")
    rec = run_trial(spec)
    assert rec.success, (rec.reason, rec.detail)
    assert rec.robot_grid_contacts == 0 and rec.robot_stand_contacts == 0
    assert rec.tile_grid_transit_contacts == 0
    assert rec.placement_error_m is not None and rec.placement_error_m < 0.005
    assert rec.tilt_deg is not None and rec.tilt_deg < 1.0
    assert rec.height_error_m is not None and abs(rec.height_error_m) <= 0.002


def test_released_above_the_webs_is_jammed_and_offset_is_misplaced(params: Params, task: Task) -> None:
    target = task.target_pose(0)
    with CeilingScene(task, params.execute.robot, None) as scene:
        # Yawed 45 deg, the tile lands on the web tops: not seated.
        T = pose_to_matrix(target) @ make_transform(
            R=[[np.cos(0.785), -np.sin(0.785), 0], [np.sin(0.785), np.cos(0.785), 0], [0, 0, 1]]
        )
        T[2, 3] += 0.05
        scene.place_tile(matrix_to_pose(T))
        res = scene.execute(
            np.zeros((2, 6)), np.array([0.0, 0.5]), grasp_index=99, transit_end=0, release_index=0
        )
    assert failure_reason(res, score_placement(res.final_tile_pose, task)) == TILE_JAMMED
    res.final_tile_pose = target + np.array([0.006, 0, 0, 0, 0, 0, 0])
    assert failure_reason(res, score_placement(res.final_tile_pose, task)) == MISPLACED


def test_driving_the_arm_into_the_grid_is_robot_collision(
    params: Params, kin: Kinematics, task: Task
) -> None:
    # Tool up through a flange next to the cell: a straight path from below driving the tool flange
    # (tool0, tcp_offset_m under the TCP) up to the flange plane of the T-bar.
    c = task.cell_center(0) + np.array([task.spec.pitch / 2, 0.0, 0.0])
    n = 30
    T = np.repeat(make_transform(t=c)[None], n, axis=0)
    tcp = params.execute.robot.tcp_offset_m
    T[:, 2, 3] = np.linspace(c[2] + tcp - 0.3, c[2] + tcp, n)
    traj = kin.ik_path(T)
    assert traj.ok
    t, _ = kin.time_parameterize(traj.q, np.linspace(0, 1.5, n))
    with CeilingScene(task, params.execute.robot, None) as scene:
        scene.place_tile(np.array([0.0, 0.0, 0.5, 0, 0, 0, 1]))  # out of the way, on the floor
        res = scene.execute(traj.q, t, grasp_index=10**6, transit_end=0, release_index=10**6)
        assert scene.robot_grid_clearance(traj.q[-3:])[0] < 0
    assert res.robot_grid_contacts
    assert failure_reason(res, score_placement(task.target_pose(0), task)) == ROBOT_COLLISION


def test_out_of_reach_path_is_unreachable_not_a_crash(params: Params, kin: Kinematics) -> None:
    far = np.array([9.0, 9.0, 2.0, 0, 0, 0, 1])
    poses = np.repeat(far[None], 5, axis=0)
    poses[:, 0] += np.linspace(0, 0.1, 5)
    path = ObjectPath(np.linspace(0, 1, 5), poses, np.full(5, "transport"))
    plan = plan_path(kin, path, params.execute)
    assert plan.reason == UNREACHABLE
    assert "without IK solution" in plan.detail
    task = Task(location=(8.7, 9.3, 2.0))
    assert replay_admissible(poses, task, params.execute) is False


def test_an_unplannable_sample_is_replaced_by_the_next_before_anything_moves(params: Params) -> None:
    """A trial whose first latent sample the arm cannot plan executes its next sample instead, and
    says so (draws, rejected); with no further sample the trial stays unreachable."""
    task = Task(location=ORIGINAL_LOCATION)
    good = trial_specs(
        params.execute, params.trajectory, task, replay_source(params.execute, task, "sim:0"), 1, 0
    )[0]
    far = good.path_pose.copy()
    n = len(far)
    far[n // 3 : 2 * n // 3, :2] += 5.0  # the middle third 5 m out of reach; it ends at the cell
    bad = (good.path_t, far, good.path_primitive)
    spec = replace(good, path_pose=far, redraws=[(good.path_t, good.path_pose, good.path_primitive)])
    rec = run_trial(spec)
    assert rec.success, (rec.reason, rec.detail)
    assert rec.draws == 2 and len(rec.rejected) == 1 and rec.rejected[0].startswith(UNREACHABLE)
    alone = run_trial(replace(good, path_pose=bad[1]))
    assert alone.reason == UNREACHABLE and alone.draws == 1 and alone.rejected == []
