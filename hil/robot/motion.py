"""A run's executed motions: the files a ``hil execute --out RUN_DIR`` run keeps, and one trial's
motion read back from them.

``execution.json`` (:data:`EXECUTION_FILE`: every trial's record, the task, the site offset) and
``trajectories.parquet`` (:data:`TRAJECTORIES_FILE`: every planned trial's joints per waypoint and
its :data:`PHASES`, written by :func:`hil.robot.execute.write_trajectories`). :func:`load_motion`
reads one trial back as an :class:`ExecutedMotion`; :func:`site_task` is the task as its grid was
installed. Light on purpose (numpy; pandas inside :func:`load_motion`): the export, the report's
replays and videos and ``hil view`` read runs without the execute stage's trial and policy code.
Frames and units: world frame, metres, radians, seconds; poses ``(7,)`` scalar-last.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from hil.geometry import Array
from hil.task import Task

EXECUTION_FILE = "execution.json"
TRAJECTORIES_FILE = "trajectories.parquet"
PHASES = ("approach", "transit", "lower", "retract")


def phase_labels(n: int, grasp: int, transit_end: int, release: int) -> Any:
    """The phase of each of ``n`` waypoints (:data:`PHASES`): ``approach`` before ``grasp``,
    ``transit`` before ``transit_end``, ``lower`` up to ``release``, ``retract`` after it."""
    k = np.arange(n)
    return np.select([k < grasp, k < transit_end, k <= release], PHASES[:3], default=PHASES[3])


def site_task(task: Task, site_offset_m: Sequence[float]) -> Task:
    """The task as the grid is really installed: ``task`` moved by ``site_offset_m``
    (``execute.site_offset_m``; ``task`` itself when the offset is zero)."""
    off = np.asarray(site_offset_m, dtype=float)
    if not off.any():
        return task
    x, y, z = (float(v) for v in np.asarray(task.location, dtype=float) + off)
    return replace(task, location=(x, y, z))


class ExportError(ValueError):
    """A run directory or trial that cannot be read back (for an export, a replay or a video)."""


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
        return [str(v) for v in phase_labels(len(self.t), self.grasp, self.transit_end, self.release)]

    def site(self) -> Any:
        """The :class:`hil.task.Task` with the grid where the trial's physics had it."""
        from hil.task import Task

        return site_task(Task.from_dict(self.task), self.site_offset_m)

    def execute_in(self, scene: Any, snapshots: dict[int, Any] | None = None) -> Any:
        """Run the recorded joints in ``scene`` (a :class:`hil.robot.sim.CeilingScene`) with the
        trial's grasp, lowering and release; returns its :class:`hil.robot.outcome.SimResult`."""
        return scene.execute(
            self.q,
            self.t,
            grasp_index=self.grasp,
            transit_end=self.transit_end,
            release_index=self.release,
            **({"snapshots": snapshots} if snapshots is not None else {}),
        )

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
    try:
        rows = pd.read_parquet(traj_p, filters=[("trial", "==", trial)]).sort_values("k")
    except (OSError, ValueError, KeyError) as e:  # pyarrow's errors are OSError / ValueError kinds
        raise ExportError(f"{traj_p}: not a trajectories table ({type(e).__name__}: {e})") from None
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
