"""On-site localisation: tags rendered in the pybullet scene are found by a real detector, their
poses are close to the truth, a grid installed off its model is located, and a tag that is not seen
(or seen twice) is one clear error."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cv2")

from hil.bim import DEFAULT_DESIGN, Cell
from hil.bim.tags import (
    Camera,
    TagError,
    TagScene,
    _corners_world,
    _project,
    camera_below,
    detect,
    localise,
    survey,
)

CELLS = {c.grid_id: c for c in DEFAULT_DESIGN.cells()}


def test_a_rendered_tag_is_detected_with_its_pose() -> None:
    cell = CELLS["C-06"]
    truth = np.asarray(cell.tag_position)
    cam = Camera(1280, 960)
    T = camera_below(truth + np.array([0.05, -0.03, 0.0]), 1.0)
    with TagScene(DEFAULT_DESIGN.cells()) as scene:
        image = scene.image(cam, T)
    found = {d.tag_id: d for d in detect(image, cam)}
    assert cell.tag_id in found
    d = found[cell.tag_id]
    p = (T @ d.T_camera_tag)[:3, 3]
    assert np.linalg.norm(p[:2] - truth[:2]) < 2e-3  # across the view: within 2 mm
    assert abs(p[2] - truth[2]) < 0.03  # along it, from one tag's apparent size: within 3 cm
    # the camera's intrinsics reproduce the rendering: the true corners project onto the detected ones
    assert np.abs(_project(_corners_world(truth), cam, T) - d.corners).max() < 1.0


def test_a_grid_off_its_model_is_located_within_2_mm() -> None:
    off = np.array([0.03, -0.02, 0.01])
    for gid in ("C-06", "C-12"):  # a cell with a neighbour to its right, and one at the row's end
        loc = survey(DEFAULT_DESIGN.cells(), CELLS[gid], off)
        assert len(loc.tags) >= 2  # its own and at least one more, a pitch away
        assert np.linalg.norm(np.asarray(loc.location) - (np.asarray(CELLS[gid].location) + off)) < 2e-3


def test_a_tag_not_in_view_or_seen_twice_is_an_error() -> None:
    cell = CELLS["C-06"]
    cam = Camera(640, 480)
    away = camera_below(np.asarray(cell.tag_position) + np.array([3.0, 3.0, 0.0]), 1.0)
    with TagScene(DEFAULT_DESIGN.cells()) as scene:
        with pytest.raises(TagError, match=r"tag 6 is not visible in the camera image \(tags seen: none\)"):
            localise(cell, scene.image(cam, away), cam, away)
        # a second tag 6 hung beside the first: which one is the cell's cannot be told
        twin = Cell(**{**cell.__dict__, "tag_position": (cell.tag_position[0] + 0.2, *cell.tag_position[1:])})
        scene._build_tag(twin)
        T = camera_below(np.asarray(cell.tag_position) + np.array([0.1, 0.0, 0.0]), 1.0)
        with pytest.raises(TagError, match="tag 6 is seen 2 times in the camera image"):
            localise(cell, scene.image(cam, T), cam, T)


def test_the_camera_pose_is_the_robots_and_a_survey_out_of_its_reach_is_an_error() -> None:
    from hil.bim.tags import camera_on_robot
    from hil.config import RobotParams
    from hil.robot.kinematics import Kinematics

    robot = RobotParams()
    target = np.asarray(CELLS["C-07"].tag_position)
    kin = Kinematics.from_params(robot)
    T, distance = camera_on_robot(kin, target)
    assert distance in (1.0, 0.8, 0.6)
    assert np.allclose(T[:3, 2], [0.0, 0.0, 1.0], atol=1e-4)  # looking up
    assert np.linalg.norm(T[:3, 3] - (target - [0.0, 0.0, distance])) < 1e-4
    q = kin.ik_global(T).q  # the pose is one the arm's joints give
    assert np.allclose(kin.fk(q), T, atol=1e-4)
    with pytest.raises(TagError, match=r"the robot cannot bring its camera below \(9\.0, 9\.0, 2\.0\)"):
        camera_on_robot(kin, np.array([9.0, 9.0, 2.0]))
