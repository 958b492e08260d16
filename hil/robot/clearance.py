"""The tile's clearance to the T-bar grid along an object path, and the push that restores it (and
keeps the tool's links off the pick-up stand).

Frames and units: world frame (z up), metres, seconds; poses ``(n, 7)`` scalar-last. Kinematic
checks only (no physics): the tile box is placed at each waypoint in a
:class:`hil.robot.sim.CeilingScene` and measured against the task's T-bar boxes with pybullet's
closest points (distance ``d`` m, negative = penetration; the contact normal points from the grid
to the tile). A given scene's tile is moved by the checks: put it back before simulating.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from hil.config import RobotParams
from hil.geometry import Array
from hil.robot.object_path import ObjectPath
from hil.robot.sim import CeilingScene, HeldLinks
from hil.skills.feasibility import GRID_PRIMITIVES
from hil.task import Task

STAND_PRIMITIVE = "transport"  # where the tool passes over the pick-up stand (clear_grid)
_SMOOTH_S = 0.15  # standard deviation (s) of the Gaussian that spreads a push along the path


def transit_clearance(
    path: ObjectPath, task: Task, robot: RobotParams, every: int = 2, scene: CeilingScene | None = None
) -> float:
    """Smallest tile-to-grid distance (m, negative = penetration) over ``path`` before ``lower``
    (kinematic: the tile box against the T-bar boxes, pybullet closest points; in ``scene`` if
    given, whose tile it moves, else in a scene of its own for ``robot``)."""
    if scene is None:
        with CeilingScene(task, robot, None) as own:
            return transit_clearance(path, task, robot, every, own)
    end = path.first("lower")
    poses = path.pose_world[: end if end is not None else len(path.t)][::every]
    p, c = scene.p, scene.client
    best = math.inf
    for pose in poses:
        scene.place_tile(pose)
        for cp in p.getClosestPoints(scene.tile, scene.grid, 0.05, physicsClientId=c):
            best = min(best, float(cp[8]))
    return best if math.isfinite(best) else 0.05


def clear_grid(
    path: ObjectPath,
    task: Task,
    robot: RobotParams,
    margin_m: float,
    rounds: int = 6,
    max_shift_m: float = 0.03,
    scene: CeilingScene | None = None,
    stand_max_shift_m: float = 0.06,
) -> tuple[ObjectPath, dict[str, float]]:
    """Move the tile's path out of the T-bars where it passes closer than ``margin_m`` (m), and out
    of the pick-up stand where the tool passes over it.

    A learned path is a few millimetres off a demonstrated one; where the grid leaves 1-3 cm of
    room that can be a touch that jams the tile or pulls the wrist into a bar. The robot knows the
    grid of its task, so during ``tilt``/``insert``/``level`` each waypoint where the tile, or the
    links that move rigidly with the tool under it (:meth:`CeilingScene.held_links`: the tile's pose
    fixes theirs, no IK needed), pass closer than the margin is pushed along the contact normals by
    the missing distance (translation only; a tile and a link push add up), the push is
    smoothed along the path (Gaussian, 0.15 s) so the motion stays smooth, and that is repeated
    ``rounds`` times. ``lower``/``release`` (resting on the flanges is intended) are not checked;
    a push next to them fades out within 0.45 s into them. In ``transport`` the same links are
    pushed off the pick-up stand (of ``scene``; a scene of its own has none): the tool hangs 20 cm
    under the tile, so a tile carried off the stand low and sideways sweeps link_6 through a rail.
    A path that would need a push of more than ``max_shift_m`` near the grid or
    ``stand_max_shift_m`` over the stand (where the transport has room), or whose tile ends no
    clearer of the grid, is returned unchanged. Returns the path and ``{before_m, after_m,
    max_shift_m}`` (the tile's smallest clearance to the grid, the largest push). The checks move
    the tile of ``scene`` if given (else of a scene of their own, for ``robot``): put it back
    before simulating.
    """
    unchanged = {"before_m": math.nan, "after_m": math.nan, "max_shift_m": 0.0}
    idx = np.flatnonzero(np.isin(path.primitive, GRID_PRIMITIVES))
    if margin_m <= 0:
        return path, unchanged
    if scene is None:  # a scene of its own has no stand: only the grid part can need a push
        if len(idx) == 0:
            return path, unchanged
        with CeilingScene(task, robot, None) as own:
            return clear_grid(path, task, robot, margin_m, rounds, max_shift_m, own, stand_max_shift_m)
    stand_idx = (
        np.flatnonzero(path.primitive == STAND_PRIMITIVE) if scene.stand >= 0 else np.zeros(0, np.intp)
    )
    if len(idx) == 0 and len(stand_idx) == 0:
        return path, unchanged
    offsets, kernel = _push_kernel(path.t)
    grid_shift = np.zeros((len(path.t), 3))
    stand_shift = np.zeros((len(path.t), 3))
    before = after = math.inf
    wedged = False
    with scene.held_links() as held:
        for r in range(rounds + 1):
            shift = grid_shift + stand_shift
            need, worst = _grid_pushes(scene, path.pose_world, shift, idx, margin_m, held)
            need_stand = _stand_pushes(scene, path.pose_world, shift, stand_idx, margin_m, held)
            if r == 0:
                before = worst
            after = worst
            if r == rounds or not (np.any(need) or np.any(need_stand)):
                break
            grid_shift += _spread(need, offsets, kernel)
            stand_shift += _spread(need_stand, offsets, kernel)
            # Wedged: more than a small correction would be a different path.
            wedged = _largest(grid_shift) > max_shift_m or _largest(stand_shift) > stand_max_shift_m
            if wedged:
                break
    shift = grid_shift + stand_shift
    if wedged or not after >= min(before, 0.0):
        # Never hand on a path made worse, or moved further than a small correction.
        return path, {"before_m": before, "after_m": before, "max_shift_m": 0.0}
    out = path.pose_world.copy()
    out[:, :3] += shift
    info = {
        "before_m": before if math.isfinite(before) else margin_m,
        "after_m": after if math.isfinite(after) else margin_m,
        "max_shift_m": _largest(shift),
    }
    return ObjectPath(path.t, out, path.primitive), info


def _largest(shift: Array) -> float:
    """The largest push (m) of a shift ``(n, 3)``."""
    return float(np.max(np.linalg.norm(shift, axis=1))) if len(shift) else 0.0


def _push_kernel(t: Array) -> tuple[NDArray[np.intp], Array]:
    """Sample offsets ``(k,)`` and weights ``(k,)`` of the Gaussian (``_SMOOTH_S``, to 3 sigma) that
    spreads a push along a path sampled at ``t (n,)`` s; peak-preserving (weight 1 at offset 0)."""
    dt = float(np.median(np.diff(t)))
    sigma = max(1.0, _SMOOTH_S / dt)
    offsets = np.arange(-math.ceil(3 * sigma), math.ceil(3 * sigma) + 1)
    kernel = np.exp(-0.5 * (offsets / sigma) ** 2)
    kernel /= kernel.max()  # peak-preserving: a lone waypoint's push is kept in full
    return offsets, kernel


def _grid_pushes(
    scene: CeilingScene,
    pose: Array,
    shift: Array,
    idx: NDArray[np.intp],
    margin_m: float,
    held: HeldLinks | None = None,
) -> tuple[Array, float]:
    """Per waypoint ``i`` in ``idx``, with the tile at ``pose[i] (7,)`` moved by ``shift[i] (3,)``: the
    push ``(n, 3)`` m along the contact normals that would restore ``margin_m`` to the tile and to
    the tool's rigid links (``held``), and the tile's smallest clearance found (m; inf when nothing
    is within the margin)."""
    need = np.zeros((len(pose), 3))
    worst = math.inf
    links = held if held is not None and held.body >= 0 else None
    bodies = [scene.tile] + ([links.body] if links is not None else [])
    for i in idx:
        at = pose[i] + np.r_[shift[i], 0, 0, 0, 0]
        scene.place_tile(at)
        if links is not None:
            links.place(at)
        for body in bodies:
            hit = _deepest(scene, body, scene.grid, margin_m)
            if hit is None:
                continue
            if body == scene.tile:
                worst = min(worst, hit[0])
            need[i] += hit[1]
    return need, worst


def _stand_pushes(
    scene: CeilingScene, pose: Array, shift: Array, idx: NDArray[np.intp], margin_m: float, held: HeldLinks
) -> Array:
    """Per waypoint ``i`` in ``idx``: the push ``(n, 3)`` m along the contact normal that would
    restore ``margin_m`` between the pick-up stand and the tool's rigid links (``held``) as the tile
    at ``pose[i] (7,)`` moved by ``shift[i] (3,)`` puts them."""
    need = np.zeros((len(pose), 3))
    if held.body < 0 or scene.stand < 0:
        return need
    for i in idx:
        held.place(pose[i] + np.r_[shift[i], 0, 0, 0, 0])
        hit = _deepest(scene, held.body, scene.stand, margin_m)
        if hit is not None:
            need[i] = hit[1]
    return need


def _deepest(scene: CeilingScene, body: int, other: int, margin_m: float) -> tuple[float, Array] | None:
    """Where ``body`` comes closer than ``margin_m`` to ``other`` in ``scene``: the distance (m) of its
    deepest point (box-box pairs report several points of one touch) and the push ``(3,)`` m along
    that point's contact normal (from ``other`` to ``body``) that restores the margin; else None."""
    cps = scene.p.getClosestPoints(body, other, margin_m, physicsClientId=scene.client)
    if not cps:
        return None
    cp = min(cps, key=lambda q: q[8])
    return float(cp[8]), (margin_m - float(cp[8])) * np.asarray(cp[7], dtype=float)


def _spread(need: Array, offsets: NDArray[np.intp], kernel: Array) -> Array:
    """Each push of ``need (n, 3)`` spread over its neighbours: per waypoint the largest of the
    weighted pushes around it (max over the kernel, so pushes never shrink); no wrap-around."""
    spread = np.zeros_like(need)
    for j, w in zip(offsets, kernel, strict=True):
        rolled = np.roll(need, j, axis=0)
        if j > 0:
            rolled[:j] = 0
        elif j < 0:
            rolled[j:] = 0
        bigger = np.linalg.norm(w * rolled, axis=1) > np.linalg.norm(spread, axis=1)
        spread[bigger] = w * rolled[bigger]
    return spread
