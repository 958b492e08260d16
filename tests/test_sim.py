"""The pybullet scene: FK cross-check, a clean replay seats the tile, collisions and reach are scored."""

from __future__ import annotations

import numpy as np
import pytest

from hil.config import Params
from hil.geometry import make_transform, matrix_to_pose, pose_to_matrix
from hil.robot import execute as ex
from hil.robot.kinematics import Kinematics
from hil.robot.sim import (
    MISPLACED,
    ROBOT_COLLISION,
    TILE_JAMMED,
    UNREACHABLE,
    CeilingScene,
    failure_reason,
    score_placement,
)
from hil.task import ORIGINAL_LOCATION, Task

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


def _lowering_path(task: Task, n: int = 40) -> ex.ObjectPath:
    """The end of a clean installation: tile level 6 cm above its seat, lowered straight down."""
    target = task.target_pose(0)
    z = np.linspace(target[2] + 0.06, target[2], n)
    poses = np.repeat(target[None], n, axis=0)
    poses[:, 2] = z
    return ex.ObjectPath(np.linspace(0.0, 2.0, n), poses, np.full(n, "lower"))


def test_clean_lowering_replay_seats_the_tile(params: Params, kin: Kinematics, task: Task) -> None:
    path = _lowering_path(task)
    traj = kin.ik_path(path.pose_world)
    assert traj.ok and not traj.singular
    t, _ = kin.time_parameterize(traj.q, path.t)
    with CeilingScene(task, params.execute.robot, None) as scene:
        scene.place_tile(path.pose_world[0])
        res = scene.execute(traj.q, t, grasp_index=0, transit_end=0, release_index=len(t) - 1)
    pl = score_placement(res.final_tile_pose, task)
    assert failure_reason(res, pl) is None, (pl, res.robot_grid_contacts[:3])
    assert pl.position_error_m < 0.005 and pl.tilt_deg < 1.0 and pl.seated
    assert res.max_tracking_error_rad < 0.01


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
    # Tool up through a flange next to the cell: a straight TCP path from below into the T-bar.
    c = task.cell_center(0) + np.array([task.spec.pitch / 2, 0.0, 0.0])
    n = 30
    T = np.repeat(make_transform(t=c)[None], n, axis=0)
    T[:, 2, 3] = np.linspace(c[2] - 0.25, c[2] + 0.05, n)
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
    path = ex.ObjectPath(np.linspace(0, 1, 5), poses, np.full(5, "transport"))
    plan = ex.plan_path(kin, path, params.execute)
    assert plan.reason == UNREACHABLE
    assert "without IK solution" in plan.detail
    task = Task(location=(8.7, 9.3, 2.0))
    assert ex.replay_admissible(poses, task, params) is False
