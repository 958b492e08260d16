"""The execute stage: object paths -> KR120 trials in the pybullet scene -> ``execution.json``, Table 3.

Frames and units: world frame (z up), metres, radians, seconds; poses ``(n, 7)`` scalar-last. The
pieces live in their own modules: object paths and trial variations in
:mod:`hil.robot.object_path`, IK planning in :mod:`hil.robot.planning`, the tile's grid clearance in
:mod:`hil.robot.clearance`, path sources (replays, policies, strategy choice) in
:mod:`hil.robot.sources`, trials and their statistics in :mod:`hil.robot.trials`. Here: one task's
trials written to ``execution.json`` (:func:`execute_run`), the policy's mean rollout at that task for
the report (:func:`write_rollout`), a Table-3 cell beside the paper's numbers (:func:`table3_cell`)
and the admissibility check of a demonstration replay (:func:`replay_admissible`). The ``execute``
flow (``flows/execute.py``) runs the trials on its task runner and loops over datasets x locations.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from hil.config import ExecuteParams, TrajectoryParams
from hil.geometry import Array
from hil.io import atomic_write_text
from hil.paper import PAPER_TABLE3, PAPER_TRIALS
from hil.robot.motion import EXECUTION_FILE as EXECUTION_FILE
from hil.robot.motion import PHASES as PHASES
from hil.robot.motion import TRAJECTORIES_FILE as TRAJECTORIES_FILE
from hil.robot.motion import phase_labels
from hil.robot.object_path import ObjectPath
from hil.robot.planning import cached_kinematics, plan_path
from hil.robot.sim import CeilingScene
from hil.robot.trials import (
    ExecutionSummary,
    Outlook,
    TrialRunner,
    key_frames,
    run_trials,
    summarize,
    trial_specs,
)
from hil.task import Task

RUN_FACTS = frozenset({"wall_s", "wall_s_per_trial"})  # timings: in the metrics file, not execution.json
NOT_IN_FILE = RUN_FACTS | {"motion"}  # the joint trajectories go to trajectories.parquet


def execute_run(
    ep: ExecuteParams,
    tp: TrajectoryParams,
    task: Task,
    make_path: Any,
    out: Path,
    *,
    trials: int | None = None,
    seed: int | None = None,
    render: bool = False,
    source: dict[str, Any] | None = None,
    run: TrialRunner = run_trials,
    check: Callable[[Sequence[Any]], list[Outlook]] | None = None,
    min_success: float | None = None,
) -> ExecutionSummary:
    """Run ``trials`` trials of one task and write ``out/execution.json``; returns the summary.

    ``make_path(pickup_pose, seed) -> ObjectPath`` supplies each trial's object path; ``run`` runs
    the trials (default: here, in order; a flow passes its task runner's). Before them, the task's
    forecast (:func:`hil.robot.forecast.forecast`, its checks run by ``check``): a cell out of reach
    runs no trial, nor does one whose predicted P(success) is below ``min_success`` (``abstained``
    says why). The file holds the summary (success_rate, ci95, failures by reason, placement error,
    the forecast), the task, the source and every per-trial record. It is written atomically (a
    failed run leaves the previous file).
    """
    from hil.robot.forecast import forecast

    n = trials if trials is not None else ep.trials
    s = seed if seed is not None else ep.seed
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    fc = forecast(ep, tp, task, make_path, run_checks=check)
    abstained = None
    if not fc.reachable:
        abstained = f"out of reach: {fc.detail}"
    elif min_success is not None and fc.samples and fc.p_success < min_success:
        abstained = (
            f"predicted P(success) {fc.p_success:.2f} is below {min_success:.2f}: the robot's checks "
            f"passed a sample of the policy in {fc.accepted} of {fc.samples} trials"
            + (f" (against the others: {fc.why_not()})" if fc.failures else "")
        )
    specs = (
        [] if abstained else trial_specs(ep, tp, task, make_path, n, s, out / "frames" if render else None)
    )
    records = run(specs) if specs else []
    if not render:  # (with render every trial has its frames already)
        key_frames(specs, records, out / "frames", ep.key_frames)
    summary = summarize(records, wall_s=time.perf_counter() - t0)
    summary = replace(summary, forecast=fc.to_json(), abstained=abstained)
    # The file holds what happened, not how long it took: the same inputs give the same bytes.
    # Wall times are run facts, returned in the summary for the metrics file and MLflow.
    doc = {
        **summary.to_json(run_facts=False),
        "task": task.as_dict(),
        "seed": s,
        "source": source or {},
        "site_offset_m": [float(v) for v in ep.site_offset_m],
        "records": [{k: v for k, v in asdict(r).items() if k not in NOT_IN_FILE} for r in records],
    }
    write_trajectories(records, out / TRAJECTORIES_FILE, cached_kinematics(ep.robot).joint_names)
    _write_json(out / EXECUTION_FILE, doc)
    return summary


def write_trajectories(records: Sequence[Any], path: Path, joint_names: Sequence[str]) -> Path | None:
    """Every planned trial's executed joint trajectory, one row per waypoint: ``trial``, ``k``,
    ``t`` (s from the trial's start), one column per joint (rad, named as in the URDF) and ``phase``
    (``approach`` up to the grasp, ``transit`` to the first ``lower`` waypoint, ``lower`` to the
    release, ``retract`` after it). Written atomically; None (and no file) when no trial had a plan."""
    import pandas as pd

    parts = []
    for r in records:
        m = r.motion
        if m is None:
            continue
        q = np.asarray(m["q"], dtype=float)
        df = pd.DataFrame(q, columns=list(joint_names))
        df.insert(0, "t", np.asarray(m["t"], dtype=float) - float(m["t"][0]))
        df.insert(0, "k", np.arange(len(q)))
        df.insert(0, "trial", int(r.trial))
        df["phase"] = phase_labels(len(q), m["grasp"], m["transit_end"], m["release"])
        parts.append(df)
    path = Path(path)
    if not parts:
        path.unlink(missing_ok=True)
        return None
    import io

    buf = io.BytesIO()
    pd.concat(parts, ignore_index=True).to_parquet(buf, index=False)
    from hil.io import atomic_write_bytes

    return atomic_write_bytes(path, buf.getvalue())


ROLLOUT_FILE = "rollout.json"


def write_rollout(policy: Any, task: Task, strategy: int, out: Path) -> Path:
    """The policy's mean rollout (seed 0) at ``task`` along demonstrated ``strategy``, from the pick-up
    stand the skills were demonstrated at, as the report draws it: ``out/rollout.json`` with ``t``
    (s), ``z`` (m), ``tilt_deg``, ``primitive`` per step and ``uncertainty_m`` per primitive (spread of
    predictive samples). The report reads this file; it does not run the policy itself."""
    from hil.capture.demonstrator import STAND_POSITION
    from hil.geometry import tilt_angle

    ro = policy.rollout(task, np.array([*STAND_POSITION, 0.0, 0.0, 0.0, 1.0]), seed=0, strategy=strategy)
    doc = {
        "task": task.as_dict(),
        "strategy": int(strategy),
        "t": ro.t,
        "z": ro.pose_world[:, 2],
        "tilt_deg": np.degrees(tilt_angle(ro.pose_world[:, 3:7])),
        "primitive": [str(p) for p in ro.primitive],
        "uncertainty_m": {k: float(v) for k, v in ro.uncertainty.items()},
    }
    Path(out).mkdir(parents=True, exist_ok=True)
    _write_json(Path(out) / ROLLOUT_FILE, doc)
    return Path(out) / ROLLOUT_FILE


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(doc, indent=2, default=_json_default))


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def table3_cell(
    name: str, location: str, summary: ExecutionSummary, source: dict[str, Any]
) -> dict[str, Any]:
    """One dataset x location cell of the Table-3 equivalent, with the paper's success rate beside."""
    paper = PAPER_TABLE3.get(name, {}).get(location)
    chosen = source.get("strategy") or {}
    return {
        "success_rate": summary.success_rate,
        "ci95": list(summary.ci95),
        "trials": summary.trials,
        "failures": summary.failures,
        "placement_error_m": summary.placement_error_m,
        "redrawn": summary.redrawn,
        "first_sample_success_rate": summary.first_sample_success_rate,
        "predicted_success": (summary.forecast or {}).get("p_success"),
        "predicted_first_sample": (summary.forecast or {}).get("p_first"),
        "wall_s_per_trial": summary.wall_s_per_trial,
        "source": source["kind"],
        "strategy": chosen.get("strategy"),
        "strategies": chosen.get("strategies"),
        "paper_success_rate": paper,
        "paper_trials": PAPER_TRIALS if paper is not None else None,
    }


def write_table3(table: dict[str, dict[str, Any]], metrics: Path) -> Path:
    """``{"table3": table}`` to the metrics file, atomically."""
    Path(metrics).parent.mkdir(parents=True, exist_ok=True)
    _write_json(Path(metrics), {"table3": table})
    return Path(metrics)


def replay_admissible(
    demo_world_poses: Array, task: Task, ep: ExecuteParams | None = None, check_collisions: bool = True
) -> bool:
    """Whether the robot can execute this (transformed) demonstration at ``task``.

    ``demo_world_poses (n, 7)`` is the tile path in the world (tile held: no ``approach`` samples).
    Admissible = every pose has an IK solution within the joint limits on one continuous branch
    (from the robot's approach from below to its retract) and, with ``check_collisions``, no robot
    link penetrates the task's T-bar grid at any waypoint (kinematic check, no physics). About
    0.05-0.2 s per resampled demonstration. ``ep`` defaults to the embedded defaults.
    """
    ep = ep if ep is not None else ExecuteParams()
    poses = np.asarray(demo_world_poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 7 or len(poses) < 2:
        raise ValueError(f"demo_world_poses must be (n >= 2, 7), got {poses.shape}")
    n = len(poses)
    path = ObjectPath(np.arange(n) / ep.control_rate_hz, poses, np.full(n, "transport"))
    plan = plan_path(cached_kinematics(ep.robot), path, ep)
    if plan.reason is not None:
        return False
    if not check_collisions:
        return True
    with CeilingScene(task, ep.robot, None) as scene:
        clearance, _ = scene.robot_grid_clearance(plan.q)
    return clearance >= 0.0
