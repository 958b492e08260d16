"""What an execution did and how it is scored: the failure reasons, the simulation's record
(:class:`SimResult`) and the 5 mm placement criterion (:func:`score_placement`). No physics here:
reports, plans and metrics read these without the pybullet scene (:mod:`hil.robot.sim`).

Frames and units: world frame (z up), metres, degrees for tilt and yaw, seconds; poses ``(7,)``
with scalar-last quaternions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hil.geometry import Array, quat_to_matrix, tilt_angle
from hil.task import Task

# Failure reasons: exact strings, used in reports and metrics.
UNREACHABLE = "unreachable"
JOINT_LIMIT = "joint_limit"
ROBOT_COLLISION = "robot_collision"
TILE_JAMMED = "tile_jammed"
MISPLACED = "misplaced"
FAILURE_REASONS = (UNREACHABLE, JOINT_LIMIT, ROBOT_COLLISION, TILE_JAMMED, MISPLACED)


@dataclass
class Contact:
    """One recorded contact: simulation time (s), the robot (or tile) link name, depth (m, > 0)."""

    t: float
    link: str
    depth: float


@dataclass
class SimResult:
    """What happened in one execution: final tile pose ``(7,)``, contacts, tracking, timing."""

    final_tile_pose: Array
    robot_grid_contacts: list[Contact] = field(default_factory=list)
    robot_stand_contacts: list[Contact] = field(default_factory=list)
    tile_grid_transit_contacts: list[Contact] = field(default_factory=list)
    max_tracking_error_rad: float = 0.0
    sim_time_s: float = 0.0
    steps: int = 0
    wall_s: float = 0.0


@dataclass(frozen=True)
class Placement:
    """The 5 mm criterion applied to a final tile pose: errors (m, deg) and verdict."""

    position_error_m: float
    horizontal_error_m: float
    height_error_m: float
    tilt_deg: float
    yaw_error_deg: float
    seated: bool
    level: bool
    within_tolerance: bool


def score_placement(
    tile_pose: Array, task: Task, cell: int = 0, tolerance_m: float = 0.005, level_deg: float = 1.0
) -> Placement:
    """Compare a world tile pose ``(7,)`` with the cell's target pose (:meth:`Task.target_pose`).

    Seated means resting on the flanges: centre height within 2 mm of the target (a tile on the web
    tops sits 38 mm higher). Level means tilt <= ``level_deg``. Within tolerance means the centre is
    within ``tolerance_m`` of the target centre (3-D distance).
    """
    target = task.target_pose(cell)
    pose = np.asarray(tile_pose, dtype=float)
    d = pose[:3] - target[:3]
    tilt = math.degrees(float(tilt_angle(pose[3:7])))
    # A square tile is symmetric under 90 deg yaw: report the smallest equivalent yaw error.
    R = quat_to_matrix(pose[3:7])
    Rt = quat_to_matrix(target[3:7])
    yaw = math.degrees(math.atan2(R[1, 0], R[0, 0]) - math.atan2(Rt[1, 0], Rt[0, 0]))
    yaw = (yaw + 45.0) % 90.0 - 45.0
    seated = abs(float(d[2])) <= 0.002
    level = tilt <= level_deg
    return Placement(
        position_error_m=float(np.linalg.norm(d)),
        horizontal_error_m=float(np.linalg.norm(d[:2])),
        height_error_m=float(d[2]),
        tilt_deg=tilt,
        yaw_error_deg=float(yaw),
        seated=seated,
        level=level,
        within_tolerance=float(np.linalg.norm(d)) <= tolerance_m,
    )


def failure_reason(result: SimResult, placement: Placement) -> str | None:
    """The failure reason of a simulated execution (None = success), in report order. The robot
    touching the grid or its pick-up stand is a collision."""
    if result.robot_grid_contacts or result.robot_stand_contacts:
        return ROBOT_COLLISION
    if not (placement.level and placement.seated):
        return TILE_JAMMED
    if not placement.within_tolerance:
        return MISPLACED
    return None
