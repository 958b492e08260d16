"""The policy's own feasibility check: how deep a tile's path passes into its cell's T-bars (cell
frame, no robot), against the physics engine's own distances, and the truncation of the policy's
sampled rollouts to what the grid lets through."""

from __future__ import annotations

import numpy as np
import pytest

from hil.geometry import transform_poses
from hil.skills.feasibility import grid_penetration, spec_for_side
from hil.task import WEB_HEIGHT, Task, tile_spec

LEVEL = [0.0, 0.0, 0.0, 1.0]


@pytest.mark.parametrize("tile", ["2x2", "1x1"])
def test_known_depths_of_a_level_tile(tile: str) -> None:
    spec = tile_spec(tile)
    # Centred on the flange plane: the flanges (2 mm thick, their top on the plane) sit inside the
    # tile's thickness, so the shallowest way out is up by the flanges' bottom to the tile's bottom.
    on_plane = grid_penetration([[0.0, 0.0, 0.0, *LEVEL]], spec)
    assert on_plane == pytest.approx(spec.thickness / 2, abs=1e-9)
    # Well above the webs: clear by the gap between the tile's bottom and the webs' top.
    z = 0.2
    above = grid_penetration([[0.0, 0.0, z, *LEVEL]], spec)
    assert above == pytest.approx(-(z - spec.thickness / 2 - WEB_HEIGHT), abs=1e-9)
    # Resting on the flanges (as placed): touching, not in.
    rest = grid_penetration([[0.0, 0.0, spec.thickness / 2, *LEVEL]], spec)
    assert rest == pytest.approx(0.0, abs=1e-9)
    # A path's depth is its deepest waypoint; batches keep their leading shape.
    path = np.array([[0.0, 0.0, z, *LEVEL], [0.0, 0.0, 0.0, *LEVEL]])
    assert grid_penetration(np.stack([path, path[:1].repeat(2, 0)]), spec) == pytest.approx(
        [spec.thickness / 2, above], abs=1e-9
    )


def test_the_tile_size_of_a_context() -> None:
    assert spec_for_side(0.603).name == "2x2" and spec_for_side(0.299).name == "1x1"


@pytest.mark.parametrize("tile", ["2x2", "1x1"])
def test_depths_match_the_physics_engines_distances(tile: str) -> None:
    """Tilted tiles passing the grid: the separating-axis depth equals pybullet's closest-point
    penetration of the same boxes (within its 1 mm contact margin, or 5% of a deep one)."""
    from scipy.spatial.transform import Rotation

    from hil.config import Params
    from hil.robot.sim import CeilingScene

    task = Task(location=(2.95, 1.5, 2.0), tile=tile)
    rng = np.random.default_rng(0)
    n = 60
    pos = np.c_[rng.uniform(-0.05, 0.05, (n, 2)), rng.uniform(-0.03, 0.06, n)]
    rot = rng.normal(0.0, 0.3, (n, 3)) * [1.0, 1.0, 0.2]
    poses = np.c_[pos, Rotation.from_rotvec(rot).as_quat()]
    ours = grid_penetration(poses[:, None, :], task.spec)
    theirs = []
    with CeilingScene(task, Params().execute.robot, None) as scene:
        for pose in transform_poses(task.T_world_cell(0), poses):
            scene.place_tile(pose)
            cps = scene.p.getClosestPoints(scene.tile, scene.grid, 0.2, physicsClientId=scene.client)
            theirs.append(-min(c[8] for c in cps))
    theirs_a = np.asarray(theirs)
    deep = theirs_a > 0.002
    assert deep.sum() > n // 2
    np.testing.assert_allclose(ours[deep], theirs_a[deep], rtol=0.05, atol=1e-3)
