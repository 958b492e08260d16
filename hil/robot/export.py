"""Executed motions out of the simulator: a trial's joint trajectory as a ROS bag or a CSV, in the
form a robot controller or ROS tool reads, and the replay of such a file in the pybullet scene.

A ``hil execute --out RUN_DIR`` run holds ``execution.json`` (every trial's record, the task and the
site offset) and ``trajectories.parquet`` (every planned trial's joints per waypoint,
:func:`hil.robot.execute.write_trajectories`). :func:`load_motion` reads one trial back;
:func:`write_bag` and :func:`write_csv` export it:

- a bag (ROS1 or ROS2, through rosbags) with ``/hil/joint_trajectory``
  (``trajectory_msgs/JointTrajectory``: the URDF's joint names, and per waypoint positions,
  velocities and ``time_from_start``), ``/hil/tool_path`` (``nav_msgs/Path``: the tool centre point
  per waypoint, world frame, from the forward kinematics) and ``/hil/trial`` (``std_msgs/String``
  JSON: trial, task, site offset, the tile's start pose, the waypoint indices of grasp, start of
  lowering and release, the simulated final tile pose and the outcome);
- a CSV, one row per waypoint: ``k``, ``t``, the joints (rad), their velocities, the tool centre
  point (``tcp_x .. tcp_qw``) and the ``phase`` (``approach``, ``transit``, ``lower``, ``retract``).

Velocities are the central differences of the positions over time, as the simulation's position
control uses them. :func:`read_bag` reads an exported bag back; :func:`replay` runs a motion in the
scene (the grid where the run had it) and returns the tile's final pose.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import numpy as np

from hil.geometry import Array, matrix_to_pose
from hil.robot.motion import ExecutedMotion as ExecutedMotion
from hil.robot.motion import ExportError as ExportError
from hil.robot.motion import load_motion as load_motion

ExportFormat = Literal["ros1", "ros2", "csv"]
EXPORT_FORMATS: tuple[str, ...] = ("ros1", "ros2", "csv")
TOPIC_TRAJECTORY = "/hil/joint_trajectory"
TOPIC_TOOL_PATH = "/hil/tool_path"
TOPIC_TRIAL = "/hil/trial"
FRAME_ID = "world"
_STRING_T = "std_msgs/msg/String"
_TRAJECTORY_T = "trajectory_msgs/msg/JointTrajectory"
_PATH_T = "nav_msgs/msg/Path"
START_NS = 1_000_000_000  # the bag's clock: the trial starts 1 s after the epoch (same bytes every export)


def tool_path(motion: ExecutedMotion, robot: Any) -> Array:
    """The tool centre point's world pose ``(m, 7)`` at each waypoint (``robot``: RobotParams)."""
    from hil.robot.planning import cached_kinematics

    kin = cached_kinematics(robot)
    return np.array([matrix_to_pose(kin.fk(q)) for q in motion.q])


def write_csv(motion: ExecutedMotion, path: Path, tcp: Array) -> Path:
    """``path``: one row per waypoint (module docstring), written atomically."""
    import pandas as pd

    from hil.io import atomic_write_text

    cols: dict[str, Any] = {"k": np.arange(len(motion.t)), "t": motion.t}
    for i, n in enumerate(motion.joint_names):
        cols[n] = motion.q[:, i]
    for i, n in enumerate(motion.joint_names):
        cols[f"{n}_velocity"] = motion.velocities[:, i]
    for i, a in enumerate(("x", "y", "z", "qx", "qy", "qz", "qw")):
        cols[f"tcp_{a}"] = tcp[:, i]
    cols["phase"] = motion.phases()
    return atomic_write_text(Path(path), pd.DataFrame(cols).to_csv(index=False, float_format="%.17g"))


def write_bag(motion: ExecutedMotion, path: Path, fmt: Literal["ros1", "ros2"], tcp: Array) -> Path:
    """``path`` (a ``.bag`` file for ros1, a directory for ros2): the three topics of the module
    docstring, written to a temporary sibling and renamed into place (an existing one is replaced;
    :func:`hil.capture.bags.write_staged`)."""
    from hil.capture.bags import bag_path, write_staged

    ros1 = fmt == "ros1"
    final = bag_path(path, "ros1") if ros1 else Path(path)
    ns = [START_NS + round(float(v) * 1e9) for v in motion.t]
    vel = motion.velocities
    info = json.dumps(motion.trial_doc(), sort_keys=True)

    def fill(sink: Any) -> None:
        T = sink.ts.types
        points = [
            T["trajectory_msgs/msg/JointTrajectoryPoint"](
                positions=np.ascontiguousarray(motion.q[i], dtype=np.float64),
                velocities=np.ascontiguousarray(vel[i], dtype=np.float64),
                accelerations=np.zeros(0, dtype=np.float64),
                effort=np.zeros(0, dtype=np.float64),
                time_from_start=T["builtin_interfaces/msg/Duration"](
                    sec=(ns[i] - START_NS) // 1_000_000_000, nanosec=(ns[i] - START_NS) % 1_000_000_000
                ),
            )
            for i in range(len(motion.t))
        ]
        traj = T[_TRAJECTORY_T](
            header=sink.header(START_NS, frame_id=FRAME_ID),
            joint_names=list(motion.joint_names),
            points=points,
        )
        poses = [
            T["geometry_msgs/msg/PoseStamped"](header=sink.header(ns[i], i, FRAME_ID), pose=sink.pose(p))
            for i, p in enumerate(tcp)
        ]
        tool = T[_PATH_T](header=sink.header(START_NS, frame_id=FRAME_ID), poses=poses)
        sink.put(TOPIC_TRIAL, START_NS, T[_STRING_T](data=info), _STRING_T)
        sink.put(TOPIC_TRAJECTORY, START_NS, traj, _TRAJECTORY_T)
        sink.put(TOPIC_TOOL_PATH, START_NS, tool, _PATH_T)

    topics = [
        (TOPIC_TRIAL, _STRING_T, False),
        (TOPIC_TRAJECTORY, _TRAJECTORY_T, False),
        (TOPIC_TOOL_PATH, _PATH_T, False),
    ]
    return write_staged(final, fmt, topics, fill, overwrite=True)


def read_bag(path: Path) -> ExecutedMotion:
    """An exported bag (ROS1 file or ROS2 directory) read back into an :class:`ExecutedMotion`."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    ts = get_typestore(Stores.ROS2_HUMBLE)
    got: dict[str, Any] = {}
    with AnyReader([path], default_typestore=ts) as reader:
        for conn, _, raw in reader.messages():
            got[conn.topic] = reader.deserialize(raw, conn.msgtype)
    for topic in (TOPIC_TRIAL, TOPIC_TRAJECTORY):
        if topic not in got:
            raise ExportError(f"{path}: no {topic} topic (not a trajectory exported by hil)")
    info = json.loads(got[TOPIC_TRIAL].data)
    traj = got[TOPIC_TRAJECTORY]
    t = np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in traj.points])
    q = np.array([np.asarray(p.positions, dtype=float) for p in traj.points])
    return ExecutedMotion(
        trial=int(info["trial"]),
        t=t,
        q=q,
        joint_names=tuple(traj.joint_names),
        grasp=int(info["grasp"]),
        transit_end=int(info["transit_end"]),
        release=int(info["release"]),
        pickup_pose=np.asarray(info["pickup_pose"], dtype=float),
        task=dict(info["task"]),
        site_offset_m=tuple(float(v) for v in info["site_offset_m"]),  # type: ignore[arg-type]
        final_tile_pose=None if info["final_tile_pose"] is None else np.asarray(info["final_tile_pose"]),
        success=bool(info["success"]),
    )


def replay(motion: ExecutedMotion, robot: Any) -> Array:
    """Run ``motion`` in the pybullet scene (the grid where its run had it, the tile on the stand at
    its start pose) and return the tile's final pose ``(7,)``."""
    from hil.robot.sim import CeilingScene

    with CeilingScene(motion.site(), robot, motion.pickup_pose) as scene:
        res = motion.execute_in(scene)
    return np.asarray(res.final_tile_pose, dtype=float)
