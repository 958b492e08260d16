"""The pybullet ceiling scene: the arm, the T-bar grid, the pick-up stand, the tile, the grasp.

Frames and units: world frame (z up), metres, radians, seconds, kg; poses ``(7,)`` with scalar-last
quaternions (pybullet's own order). Joint trajectories are ``q (n, nq)`` at times ``t (n,)``.

The grid is one static body (a compound of the task's flange and web boxes, :meth:`Task.tbars`), so a
single contact query covers it. The tile is a rigid box (``TileSpec`` side, thickness, mass) with
friction; the grasp is a fixed constraint between the tool frame and the tile, made at the tile's
actual pose relative to the tool (an off-centre grasp stays off-centre, as on site). The arm runs in
position control with explicit motor forces (the URDF efforts are 0). pybullet runs DIRECT unless a
GUI is asked for; each :class:`CeilingScene` owns its own physics client.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.geometry import Array, matrix_to_pose, pose_to_matrix, quat_to_matrix
from hil.robot.outcome import Contact, SimResult
from hil.task import Task


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence pybullet's C-level URDF warnings (they go straight to fd 1)."""
    try:
        fd = os.dup(1)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(fd, 1)
        os.close(fd)


@dataclass(frozen=True)
class SceneConfig:
    """Physics settings of the scene (SI units)."""

    timestep: float = 1.0 / 120.0  # 240 Hz doubles the cost for no change in the seated pose (tests)
    joint_force_nm: float = 20000.0
    position_gain: float = 0.3
    velocity_gain: float = 1.0
    tile_friction: float = 0.5
    grid_friction: float = 0.5
    grasp_force_n: float = 20000.0
    settle_s: float = 0.6
    contact_every: int = 1  # contact queries every k physics steps (contacts last longer than that)
    penetration_m: float = 1e-4  # a contact this deep (or deeper) counts; grazing manifolds do not


GRID_RGBA = (0.85, 0.85, 0.85, 1.0)
STAND_RGBA = (0.3, 0.3, 0.6, 1.0)
TILE_RGBA = (0.95, 0.93, 0.85, 1.0)
# The renders' camera (:meth:`CeilingScene.image`): pybullet's yaw / pitch about its target, from below.
CAMERA_DISTANCE_M = 3.2
CAMERA_YAW_DEG = -60.0
CAMERA_PITCH_DEG = 12.0
CAMERA_FOV_DEG = 55.0


def stand_boxes(
    spec: Any, stand_pose: Array
) -> list[tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]]:
    """The pick-up stand under a tile at ``stand_pose (7,)`` (``spec``: its TileSpec): two rails under
    opposite tile edges, leaving the centre free for the tool from below; per rail its centre, half
    extents and quaternion (world frame, m, scalar-last)."""
    stand_pose = np.asarray(stand_pose, dtype=float)
    R = quat_to_matrix(stand_pose[3:7])
    top = float(stand_pose[2]) - spec.thickness / 2
    rail_h = 0.04
    half = (0.03, spec.side / 2 - 0.02, rail_h / 2)
    yaw = math.atan2(R[1, 0], R[0, 0])
    q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    offs = [R[:, 0] * s * (spec.side / 2 - 0.04) for s in (-1.0, 1.0)]
    return [
        ((float(stand_pose[0] + o[0]), float(stand_pose[1] + o[1]), top - rail_h / 2), half, q) for o in offs
    ]


@dataclass
class _Events:
    """What :meth:`CeilingScene.execute` does on reaching waypoints: snapshots (``{index: png}``),
    the grasp at ``grasp_index`` and, once grasped, the release at ``release_index``."""

    grasp_index: int
    release_index: int
    pending: dict[int, Path]
    grasped: bool = False
    released: bool = False

    def reach(self, scene: CeilingScene, k: int) -> None:
        """Act on everything due at or before waypoint ``k`` that has not happened yet."""
        for idx in [i for i in self.pending if i <= k]:
            scene.render(self.pending.pop(idx))
        if not self.grasped and k >= self.grasp_index:
            scene.attach()
            self.grasped = True
        if self.grasped and not self.released and k >= self.release_index:
            scene.release()
            self.released = True


def _setpoint(q: Array, qd: Array, t: Array, k: int, now: float) -> tuple[Array, Array]:
    """Joint target and velocity ``(nq,)`` at time ``now`` s on ``q (n, nq)`` / ``qd (n, nq)`` at
    ``t (n,)``: linear between waypoint ``k`` and the next, the last waypoint at rest after the end."""
    if k + 1 < len(t):
        a = (now - t[k]) / max(t[k + 1] - t[k], 1e-12)
        return q[k] + a * (q[k + 1] - q[k]), qd[k] + a * (qd[k + 1] - qd[k])
    return q[-1], np.zeros(q.shape[1])


class HeldLinks:
    """The tool's rigid links as one probe body of a scene (:meth:`CeilingScene.held_links`):
    :meth:`place` poses it for the tile at a world pose, ``body`` is its pybullet id (-1: none)."""

    def __init__(self, scene: CeilingScene, body: int) -> None:
        self.scene, self.body = scene, body

    def place(self, tile_pose: Array) -> None:
        """Pose the links as they are when the tool holds the tile at world ``tile_pose (7,)``."""
        if self.body >= 0:
            pose = np.asarray(tile_pose, dtype=float)
            self.scene.p.resetBasePositionAndOrientation(
                self.body, pose[:3].tolist(), pose[3:7].tolist(), physicsClientId=self.scene.client
            )


class CeilingScene:
    """A pybullet world with the arm at its base, the task's T-bar grid, a stand and a tile.

    ``stand_pose`` ``(7,)`` is the tile's nominal pose on the stand (the stand is built under it and
    the tile placed on it); None builds no stand and leaves the tile to :meth:`place_tile`;
    ``robot`` is a :class:`hil.config.RobotParams`. Use as a context manager or call :meth:`close`.
    """

    def __init__(
        self,
        task: Task,
        robot: Any,
        stand_pose: Array | None,
        *,
        config: SceneConfig | None = None,
        gui: bool = False,
    ) -> None:
        import pybullet as p

        self.p = p
        self.task = task
        self.cfg = config or SceneConfig(joint_force_nm=float(robot.joint_force_nm))
        self.client = p.connect(p.GUI if gui else p.DIRECT)
        if self.client < 0:
            raise RuntimeError("pybullet could not connect (GUI needs a display)")
        c = self.client
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(self.cfg.timestep, physicsClientId=c)
        urdf = robot.urdf_path
        yaw = math.radians(robot.base_yaw_deg)
        with _quiet_stdout():
            self.robot = p.loadURDF(
                str(urdf),
                basePosition=list(robot.base),
                baseOrientation=[0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)],
                useFixedBase=True,
                physicsClientId=c,
            )
        self.link_index = {
            p.getJointInfo(self.robot, i, physicsClientId=c)[12].decode(): i
            for i in range(p.getNumJoints(self.robot, physicsClientId=c))
        }
        self.link_name = {v: k for k, v in self.link_index.items()}
        self.link_name[-1] = "base_link"
        self.arm = [
            i
            for i in range(p.getNumJoints(self.robot, physicsClientId=c))
            if p.getJointInfo(self.robot, i, physicsClientId=c)[2] == p.JOINT_REVOLUTE
        ]
        if robot.tool_frame not in self.link_index:
            raise ValueError(f"robot.tool_frame: {robot.tool_frame!r} is not a link of {urdf.name}")
        self.tool = self.link_index[robot.tool_frame]
        self.tcp_offset = float(robot.tcp_offset_m)
        self.grid = self._build_grid()
        self.stand = self._build_stand(np.asarray(stand_pose, dtype=float)) if stand_pose is not None else -1
        self.tile = self._build_tile()
        self.grasp: int | None = None
        if stand_pose is not None:
            self.place_tile(np.asarray(stand_pose, dtype=float))

    # ------------------------------------------------------------------ building
    def _build_grid(self) -> int:
        p, c = self.p, self.client
        boxes = self.task.tbars()
        shape = p.createCollisionShapeArray(
            shapeTypes=[p.GEOM_BOX] * len(boxes),
            halfExtents=[list(b.half_extents) for b in boxes],
            collisionFramePositions=[list(b.center) for b in boxes],
            collisionFrameOrientations=[[0.0, 0.0, math.sin(b.yaw / 2), math.cos(b.yaw / 2)] for b in boxes],
            physicsClientId=c,
        )
        visual = p.createVisualShapeArray(
            shapeTypes=[p.GEOM_BOX] * len(boxes),
            halfExtents=[list(b.half_extents) for b in boxes],
            visualFramePositions=[list(b.center) for b in boxes],
            visualFrameOrientations=[[0.0, 0.0, math.sin(b.yaw / 2), math.cos(b.yaw / 2)] for b in boxes],
            rgbaColors=[list(GRID_RGBA)] * len(boxes),
            physicsClientId=c,
        )
        body = p.createMultiBody(0.0, shape, visual, physicsClientId=c)
        p.changeDynamics(body, -1, lateralFriction=self.cfg.grid_friction, physicsClientId=c)
        return int(body)

    def _build_stand(self, stand_pose: Array) -> int:
        """Two rails under opposite tile edges, leaving the centre free for the tool from below."""
        p, c = self.p, self.client
        rails = stand_boxes(self.task.spec, stand_pose)
        half = [list(r[1]) for r in rails]
        pos = [list(r[0]) for r in rails]
        q = [list(r[2]) for r in rails]
        shape = p.createCollisionShapeArray(
            shapeTypes=[p.GEOM_BOX] * len(rails),
            halfExtents=half,
            collisionFramePositions=pos,
            collisionFrameOrientations=q,
            physicsClientId=c,
        )
        visual = p.createVisualShapeArray(
            shapeTypes=[p.GEOM_BOX] * len(rails),
            halfExtents=half,
            visualFramePositions=pos,
            visualFrameOrientations=q,
            rgbaColors=[list(STAND_RGBA)] * len(rails),
            physicsClientId=c,
        )
        body = p.createMultiBody(0.0, shape, visual, physicsClientId=c)
        p.changeDynamics(body, -1, lateralFriction=self.cfg.grid_friction, physicsClientId=c)
        return int(body)

    def _build_tile(self) -> int:
        p, c = self.p, self.client
        spec = self.task.spec
        half = [spec.side / 2, spec.side / 2, spec.thickness / 2]
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
        visual = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half, rgbaColor=list(TILE_RGBA), physicsClientId=c
        )
        body = p.createMultiBody(spec.mass, shape, visual, physicsClientId=c)
        p.changeDynamics(body, -1, lateralFriction=self.cfg.tile_friction, physicsClientId=c)
        return int(body)

    # ------------------------------------------------------------------ state
    def place_tile(self, pose: Array) -> None:
        """Put the tile at world ``pose`` ``(7,)``, at rest."""
        pose = np.asarray(pose, dtype=float)
        self.p.resetBasePositionAndOrientation(
            self.tile, pose[:3].tolist(), pose[3:7].tolist(), physicsClientId=self.client
        )
        self.p.resetBaseVelocity(self.tile, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)

    def set_robot(self, q: Array) -> None:
        """Reset the arm's joints to ``q (nq,)`` (kinematic, zero velocity)."""
        for j, v in zip(self.arm, np.asarray(q, dtype=float), strict=True):
            self.p.resetJointState(self.robot, j, float(v), 0.0, physicsClientId=self.client)

    def joints(self) -> Array:
        """Current arm joints ``(nq,)``."""
        states = self.p.getJointStates(self.robot, self.arm, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def tile_pose(self) -> Array:
        """Current world tile pose ``(7,)``."""
        pos, orn = self.p.getBasePositionAndOrientation(self.tile, physicsClientId=self.client)
        return np.array([*pos, *orn], dtype=float)

    def link_pose(self, name: str) -> Array:
        """World pose ``(7,)`` of robot link ``name`` (pybullet FK of the current state)."""
        st = self.p.getLinkState(
            self.robot, self.link_index[name], computeForwardKinematics=True, physicsClientId=self.client
        )
        return np.array([*st[4], *st[5]], dtype=float)

    def attach(self) -> None:
        """Grasp: a fixed constraint tool -> tile at their current relative pose."""
        p, c = self.p, self.client
        tool = self.link_pose(self.p.getJointInfo(self.robot, self.tool, physicsClientId=c)[12].decode())
        tile = self.tile_pose()
        inv_pos, inv_orn = p.invertTransform(tool[:3].tolist(), tool[3:7].tolist())
        rel_pos, rel_orn = p.multiplyTransforms(inv_pos, inv_orn, tile[:3].tolist(), tile[3:7].tolist())
        self.grasp = p.createConstraint(
            self.robot, self.tool, self.tile, -1, p.JOINT_FIXED, [0, 0, 0],
            parentFramePosition=rel_pos, childFramePosition=[0, 0, 0],
            parentFrameOrientation=rel_orn, childFrameOrientation=[0, 0, 0, 1],
            physicsClientId=c,
        )  # fmt: skip
        p.changeConstraint(self.grasp, maxForce=self.cfg.grasp_force_n, physicsClientId=c)

    def release(self) -> None:
        """Let go of the tile (remove the grasp constraint)."""
        if self.grasp is not None:
            self.p.removeConstraint(self.grasp, physicsClientId=self.client)
            self.grasp = None

    # ------------------------------------------------------------------ running
    def _contacts(self, a: int, b: int, t: float, names: dict[int, str] | None) -> list[Contact]:
        out = []
        for cp in self.p.getContactPoints(bodyA=a, bodyB=b, physicsClientId=self.client):
            depth = -float(cp[8])
            if depth >= self.cfg.penetration_m:
                link = names.get(cp[3], str(cp[3])) if names else "tile"
                out.append(Contact(t=t, link=link, depth=depth))
        return out

    def execute(
        self,
        q: Array,
        t: Array,
        *,
        grasp_index: int,
        transit_end: int,
        release_index: int,
        max_contacts: int = 50,
        snapshots: dict[int, Path] | None = None,
    ) -> SimResult:
        """Run joint trajectory ``q (n, nq)`` at times ``t (n,)`` in position control, then settle.

        The robot starts at ``q[0]``. The grasp is made on reaching waypoint ``grasp_index``, tile-grid
        contacts count as *transit* contacts before ``transit_end`` (the start of ``lower``), and the
        tile is released on reaching ``release_index`` (the rest of ``q`` is the retract). Robot-grid
        contacts count everywhere. After the last waypoint, physics runs ``settle_s`` more.
        """
        cfg = self.cfg
        q = np.asarray(q, dtype=float)
        t = np.asarray(t, dtype=float) - float(t[0])
        wall0 = time.perf_counter()
        self.set_robot(q[0])
        qd = np.gradient(q, t, axis=0) if len(t) > 1 else np.zeros_like(q)
        res = SimResult(final_tile_pose=self.tile_pose())
        dt = cfg.timestep
        n_steps = math.ceil(t[-1] / dt) + 1
        settle_steps = math.ceil(cfg.settle_s / dt)
        k = 0  # index of the waypoint at or before the current time
        events = _Events(grasp_index, release_index, dict(snapshots or {}))
        for step in range(n_steps + settle_steps):
            now = step * dt
            while k + 1 < len(t) and t[k + 1] <= now:
                k += 1
            events.reach(self, k)
            target, vel = _setpoint(q, qd, t, k, now)
            self._drive(target, vel)
            self.p.stepSimulation(physicsClientId=self.client)
            if step % cfg.contact_every == 0:
                self._record_contacts(res, now, k < transit_end, max_contacts)
                if step < n_steps:
                    res.max_tracking_error_rad = max(
                        res.max_tracking_error_rad, float(np.max(np.abs(self.joints() - target)))
                    )
        if not events.released:
            self.release()
        res.final_tile_pose = self.tile_pose()
        res.sim_time_s = (n_steps + settle_steps) * dt
        res.steps = n_steps + settle_steps
        res.wall_s = time.perf_counter() - wall0
        return res

    def _drive(self, target: Array, vel: Array) -> None:
        """Command the arm to joints ``target (nq,)`` at velocities ``vel (nq,)``: position control
        with the scene's motor force and gains (``SceneConfig``)."""
        p, cfg, n = self.p, self.cfg, len(self.arm)
        p.setJointMotorControlArray(
            self.robot, self.arm, p.POSITION_CONTROL,
            targetPositions=target.tolist(), targetVelocities=vel.tolist(),
            forces=[cfg.joint_force_nm] * n, positionGains=[cfg.position_gain] * n,
            velocityGains=[cfg.velocity_gain] * n, physicsClientId=self.client,
        )  # fmt: skip

    def _record_contacts(self, res: SimResult, now: float, in_transit: bool, max_contacts: int) -> None:
        """Add this step's robot-grid, robot-stand and (``in_transit``) tile-grid contacts to ``res``,
        up to ``max_contacts`` of each kind."""
        if len(res.robot_grid_contacts) < max_contacts:
            res.robot_grid_contacts += self._contacts(self.robot, self.grid, now, self.link_name)
        if self.stand >= 0 and len(res.robot_stand_contacts) < max_contacts:
            res.robot_stand_contacts += self._contacts(self.robot, self.stand, now, self.link_name)
        if in_transit and len(res.tile_grid_transit_contacts) < max_contacts:
            res.tile_grid_transit_contacts += self._contacts(self.tile, self.grid, now, None)

    def robot_grid_clearance(self, q: Array, probe_m: float = 0.1) -> tuple[float, int]:
        """Kinematic check of a joint path ``q (n, nq)``: smallest robot-grid distance (m) and where.

        Distances beyond ``probe_m`` are reported as ``probe_m``; a negative value is penetration.
        No physics is stepped (the robot is reset to each configuration).
        """
        return self.robot_clearance(q, self.grid, probe_m)

    def robot_clearance(self, q: Array, body: int, probe_m: float = 0.1) -> tuple[float, int]:
        """As :meth:`robot_grid_clearance`, against ``body`` (``self.grid``, ``self.stand``); no
        body (``-1``: a scene without a stand) is ``(probe_m, -1)``."""
        best, _, where, _ = self._closest(q, [("", body)], probe_m)
        return best, where

    def arm_clearance(self, q: Array, probe_m: float = 0.1) -> tuple[float, str, int, str]:
        """Kinematic check of a joint path ``q (n, nq)`` against everything the arm must keep off:
        the smallest distance (m, negative = penetration; ``probe_m`` when nothing is nearer), the
        body (``"grid"`` / ``"stand"``), the index into ``q`` and the robot link ("" when clear)."""
        return self._closest(q, [("grid", self.grid), ("stand", self.stand)], probe_m)

    def _closest(
        self, q: Array, bodies: list[tuple[str, int]], probe_m: float
    ) -> tuple[float, str, int, str]:
        """The robot's smallest distance to the named ``bodies`` (those ``>= 0``) over the joint
        configurations ``q (n, nq)``: ``(distance or probe_m, body name, index into q, link)``."""
        best, body, where, link = probe_m, "", -1, ""
        bodies = [(name, b) for name, b in bodies if b >= 0]
        if not bodies:
            return best, body, where, link
        for i, qi in enumerate(np.asarray(q, dtype=float)):
            self.set_robot(qi)
            for name, b in bodies:
                for cp in self.p.getClosestPoints(self.robot, b, probe_m, physicsClientId=self.client):
                    if cp[8] < best:
                        best, body, where, link = float(cp[8]), name, i, self.link_name.get(cp[3], "")
        return best, body, where, link

    @contextlib.contextmanager
    def held_links(self) -> Iterator[HeldLinks]:
        """A probe of the robot links that move rigidly with the tool (the last moving link and what
        is fixed to it: link_6 of the KR120), posed by the tile they hold, for checks of an object
        path before its IK (:func:`hil.robot.clearance.clear_grid`). It is a body of the scene only
        inside the ``with``: the physics never sees it."""
        p, c = self.p, self.client
        shapes: dict[str, list[Any]] = {"types": [], "files": [], "scales": [], "pos": [], "orn": []}
        T_tcp = pose_to_matrix(self.link_pose(self.link_name[self.tool]))
        T_tcp[:3, 3] += T_tcp[:3, 2] * self.tcp_offset
        inv_tcp = np.linalg.inv(T_tcp)
        for link in self._tool_links():
            st = p.getLinkState(self.robot, link, computeForwardKinematics=True, physicsClientId=c)
            T_com = pose_to_matrix(np.array([*st[0], *st[1]], dtype=float))
            for shape in p.getCollisionShapeData(self.robot, link, physicsClientId=c):
                if shape[2] != p.GEOM_MESH:
                    raise ValueError(
                        f"held_links: link {self.link_name[link]} has a non-mesh collision shape"
                    )
                local = pose_to_matrix(np.array([*shape[5], *shape[6]], dtype=float))
                rel = matrix_to_pose(inv_tcp @ T_com @ local)
                shapes["types"].append(p.GEOM_MESH)
                shapes["files"].append(shape[4].decode())
                shapes["scales"].append(list(shape[3]))
                shapes["pos"].append(rel[:3].tolist())
                shapes["orn"].append(rel[3:].tolist())
        body = -1
        if shapes["types"]:
            shape_id = p.createCollisionShapeArray(
                shapeTypes=shapes["types"],
                fileNames=shapes["files"],
                meshScales=shapes["scales"],
                collisionFramePositions=shapes["pos"],
                collisionFrameOrientations=shapes["orn"],
                physicsClientId=c,
            )
            body = int(p.createMultiBody(0.0, shape_id, -1, physicsClientId=c))
        try:
            yield HeldLinks(self, body)
        finally:
            if body >= 0:
                p.removeBody(body, physicsClientId=c)

    def _tool_links(self) -> list[int]:
        """The links rigidly attached to the tool: up from the tool frame through fixed joints to
        the last moving joint's child, and that link's fixed descendants."""
        p, c = self.p, self.client
        parent = {i: p.getJointInfo(self.robot, i, physicsClientId=c)[16] for i in self.link_name if i >= 0}
        fixed = {i for i in parent if p.getJointInfo(self.robot, i, physicsClientId=c)[2] == p.JOINT_FIXED}
        root = self.tool
        while root in fixed and parent[root] >= 0:
            root = parent[root]
        links, todo = [root], [root]
        while todo:
            up = todo.pop()
            kids = [i for i in fixed if parent[i] == up]
            links += kids
            todo += kids
        return links

    # ------------------------------------------------------------------ rendering
    def image(
        self,
        *,
        width: int = 480,
        height: int = 360,
        target: Array | None = None,
        yaw_deg: float = CAMERA_YAW_DEG,
        distance_m: float = CAMERA_DISTANCE_M,
    ) -> NDArray[np.uint8]:
        """The scene through pybullet's TinyRenderer, looking up at the cell (or ``target (3,)``) from
        below, from ``yaw_deg`` about it, ``distance_m`` away: ``(height, width, 4)`` uint8 RGBA."""
        p, c = self.p, self.client
        look = np.asarray(target if target is not None else self.task.cell_center(0), dtype=float)
        view = p.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=look.tolist(), distance=distance_m, yaw=yaw_deg,
            pitch=CAMERA_PITCH_DEG, roll=0.0, upAxisIndex=2, physicsClientId=c,
        )  # fmt: skip
        proj = p.computeProjectionMatrixFOV(
            fov=CAMERA_FOV_DEG, aspect=width / height, nearVal=0.05, farVal=20.0, physicsClientId=c
        )
        _, _, rgba, _, _ = p.getCameraImage(
            width, height, view, proj, renderer=p.ER_TINY_RENDERER, physicsClientId=c
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)

    def render(
        self, path: str | Path, *, width: int = 480, height: int = 360, target: Array | None = None
    ) -> Path:
        """Render the scene (:meth:`image`) to a PNG."""
        import matplotlib.image as mpimg

        img = self.image(width=width, height=height, target=target)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        mpimg.imsave(path, img)
        return path

    def close(self) -> None:
        """Disconnect this scene's physics client."""
        with contextlib.suppress(Exception):
            self.p.disconnect(physicsClientId=self.client)

    def __enter__(self) -> CeilingScene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
