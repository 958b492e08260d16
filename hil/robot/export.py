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
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from hil.geometry import Array, matrix_to_pose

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


class ExportError(ValueError):
    """A run directory or trial that cannot be exported."""


@dataclass(frozen=True)
class ExecutedMotion:
    """One trial's executed motion: joints ``q (m, nq)`` rad at ``t (m,)`` s from its start, the
    waypoint indices of its events, and what the run says about it."""

    trial: int
    t: Array
    q: Array
    joint_names: tuple[str, ...]
    grasp: int
    transit_end: int
    release: int
    pickup_pose: Array
    task: dict[str, Any]
    site_offset_m: tuple[float, float, float]
    final_tile_pose: Array | None
    success: bool

    @property
    def velocities(self) -> Array:
        return np.gradient(self.q, self.t, axis=0) if len(self.t) > 1 else np.zeros_like(self.q)

    def phases(self) -> list[str]:
        from hil.robot.execute import phase_labels

        return [str(v) for v in phase_labels(len(self.t), self.grasp, self.transit_end, self.release)]

    def trial_doc(self) -> dict[str, Any]:
        """What ``/hil/trial`` says (JSON-ready)."""
        return {
            "trial": self.trial,
            "task": self.task,
            "site_offset_m": list(self.site_offset_m),
            "pickup_pose": [float(v) for v in self.pickup_pose],
            "grasp": self.grasp,
            "transit_end": self.transit_end,
            "release": self.release,
            "final_tile_pose": None
            if self.final_tile_pose is None
            else [float(v) for v in self.final_tile_pose],
            "success": self.success,
            "joint_names": list(self.joint_names),
        }


def load_motion(run_dir: Path, trial: int | None = None) -> ExecutedMotion:
    """Trial ``trial`` of the ``hil execute --out`` run in ``run_dir`` (default: its first successful
    trial); :class:`ExportError` names the file and what is missing."""
    import pandas as pd

    from hil.robot.execute import EXECUTION_FILE, PHASES, TRAJECTORIES_FILE

    run_dir = Path(run_dir)
    doc_p, traj_p = run_dir / EXECUTION_FILE, run_dir / TRAJECTORIES_FILE
    if not doc_p.is_file():
        raise ExportError(f"{doc_p}: no such file (give the --out directory of a `hil execute` run)")
    try:
        doc = json.loads(doc_p.read_text())
        records = {int(r["trial"]): r for r in doc["records"]}
    except (ValueError, KeyError, TypeError) as e:
        raise ExportError(f"{doc_p}: not an execution record ({type(e).__name__}: {e})") from None
    if trial is None:
        ok = sorted(k for k, r in records.items() if r.get("success"))
        if not ok:
            raise ExportError(f"{doc_p}: no trial succeeded (give --trial K to export a failed one)")
        trial = ok[0]
    if trial not in records:
        raise ExportError(
            f"{doc_p}: no trial {trial} (trials {min(records, default=0)}..{max(records, default=-1)})"
        )
    if not traj_p.is_file():
        raise ExportError(
            f"{traj_p}: no such file (runs before joint trajectories were kept cannot be exported)"
        )
    rows = pd.read_parquet(traj_p, filters=[("trial", "==", trial)]).sort_values("k")
    if rows.empty:
        raise ExportError(
            f"{traj_p}: trial {trial} has no joint trajectory (it had no plan: {records[trial].get('reason')})"
        )
    names = tuple(c for c in rows.columns if c not in ("trial", "k", "t", "phase"))
    phase = rows["phase"].to_numpy()
    n = len(phase)
    rec = records[trial]

    def first(where: Any, default: int) -> int:
        hits = np.flatnonzero(where)
        return int(hits[0]) if len(hits) else default

    if rec.get("pickup_pose") is None:
        raise ExportError(f"{doc_p}: trial {trial} has no pickup_pose (the tile's start pose)")
    grasp = first(phase != PHASES[0], n - 1)
    transit_end = first(np.isin(phase, PHASES[2:]), n - 1)
    lowered = np.flatnonzero(phase == PHASES[2])
    release = int(lowered[-1]) if len(lowered) else transit_end
    return ExecutedMotion(
        trial=trial,
        t=rows["t"].to_numpy(dtype=float),
        q=rows[list(names)].to_numpy(dtype=float),
        joint_names=names,
        grasp=grasp,
        transit_end=transit_end,
        release=release,
        pickup_pose=np.asarray(rec["pickup_pose"], dtype=float),
        task=dict(doc["task"]),
        site_offset_m=tuple(float(v) for v in doc.get("site_offset_m", (0.0, 0.0, 0.0))),  # type: ignore[arg-type]
        final_tile_pose=None
        if rec.get("final_tile_pose") is None
        else np.asarray(rec["final_tile_pose"], dtype=float),
        success=bool(rec.get("success")),
    )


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
    from hil.robot.trials import site_task
    from hil.task import Task

    site = site_task(Task.from_dict(motion.task), motion.site_offset_m)
    with CeilingScene(site, robot, motion.pickup_pose) as scene:
        res = scene.execute(
            motion.q,
            motion.t,
            grasp_index=motion.grasp,
            transit_end=motion.transit_end,
            release_index=motion.release,
        )
    return np.asarray(res.final_tile_pose, dtype=float)
