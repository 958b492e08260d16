"""Trials: per-trial variations, one trial planned and simulated, many trials in a process pool.

Frames and units: world frame (z up), metres, radians, seconds; poses ``(n, 7)`` scalar-last.
A trial takes an object path (:mod:`hil.robot.sources`), varies what varies on site (the tile's
pick-up pose, the policy's latent sample, a small calibration offset between the robot and the
grid), smooths and resamples it (:func:`hil.robot.object_path.control_path`), keeps it clear of the
grid (:func:`hil.robot.clearance.clear_grid`), aligns the final descent, solves IK along it with the
robot's approach and retract (:func:`hil.robot.planning.plan_path`), executes it in the pybullet
scene and scores it (:mod:`hil.robot.outcome`; failure reasons are its exact strings).

A :class:`TrialSpec` is plain data plus frozen params sections, so it pickles into spawned worker
processes; a trial is deterministic in its spec (the same spec gives the same :class:`TrialRecord`,
which is how failed trials are re-run for their key frames). :func:`summarize` adds the Wilson 95 %
interval of the success rate.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from hil.config import ExecuteParams, TrajectoryParams
from hil.geometry import Array, matrix_to_pose, pose_to_matrix
from hil.robot.clearance import clear_grid
from hil.robot.motion import site_task as site_task
from hil.robot.object_path import ObjectPath, final_approach, stand_pose
from hil.robot.outcome import FAILURE_REASONS, ROBOT_COLLISION, SimResult, failure_reason, score_placement
from hil.robot.planning import Plan, cached_kinematics, plan_path
from hil.robot.sim import CeilingScene
from hil.robot.sources import PolicyDraws, draw_path
from hil.task import Task


@dataclass
class TrialSpec:
    """Everything a worker needs for one trial (plain data and frozen params sections, so it crosses
    process boundaries): the first sample's control path ``path_t (n,)`` s, ``path_pose (n, 7)``,
    ``path_primitive (n,)`` (``None`` when the worker rolls it out itself, ``redraw``), the pick-up
    pose ``(7,)`` and the ``execute`` / ``trajectory`` params."""

    trial: int
    seed: int
    task: dict[str, Any]
    path_t: Array | None
    path_pose: Array | None
    path_primitive: list[str] | None
    pickup_pose: Array
    execute: ExecuteParams
    trajectory: TrajectoryParams  # how the worker smooths the samples it rolls out (redraw)
    render_dir: str | None = None
    q_start: list[float] | None = None  # IK start joints (from the strategy check's plan), or None
    key_frame: str | None = None  # PNG of the moment of failure (see key_frames)
    key_frame_t: float | None = None  # its simulation time (s); None = the final pose
    # Further latent samples of the same trial (t, pose, primitive), tried in order when the path
    # before them is rejected by the robot's checks (check_draw; see execute.draws).
    redraws: list[tuple[Array, Array, list[str]]] = field(default_factory=list)
    # With ``redraw``, the worker rolls out the trial's samples after those it carries (up to
    # execute.draws in all; a policy trial carries none) only when needed, with the trial's
    # calibration offset.
    redraw: PolicyDraws | None = None
    calibration_offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])

    def _given(self) -> list[tuple[Array, Array, list[str]]]:
        """The samples the spec carries: the first (unless the worker rolls it out), then ``redraws``."""
        first = [] if self.path_t is None else [(self.path_t, self.path_pose, self.path_primitive)]
        return [*first, *self.redraws]  # type: ignore[list-item]

    @property
    def more_draws(self) -> int:
        """Samples the worker may still roll out after those the spec carries."""
        if self.redraw is None:
            return 0
        return max(0, int(self.execute.draws) - len(self._given()))

    @property
    def n_draws(self) -> int:
        """Samples the trial may try in all: those it carries, then ``more_draws``."""
        return len(self._given()) + self.more_draws

    def draw(self, task: Task, k: int) -> ObjectPath:
        """The control path of sample ``k``: carried in the spec, or rolled out here (``redraw``)."""
        given = self._given()
        if k < len(given):
            t, pose, prim = given[k]
            return ObjectPath(np.asarray(t), np.asarray(pose), np.asarray(prim))
        assert self.redraw is not None  # more_draws > 0 only with a redraw
        calib = np.asarray(self.calibration_offset, dtype=float)
        pickup = np.asarray(self.pickup_pose)
        return self.redraw.path(task, pickup, self.seed, k, calib, self.execute, self.trajectory)


@dataclass
class TrialRecord:
    """The outcome of one trial (JSON-ready)."""

    trial: int
    seed: int
    success: bool
    reason: str | None
    detail: str = ""
    placement_error_m: float | None = None
    horizontal_error_m: float | None = None
    height_error_m: float | None = None
    tilt_deg: float | None = None
    robot_grid_contacts: int = 0
    robot_contact_links: list[str] = field(default_factory=list)
    robot_stand_contacts: int = 0
    robot_stand_links: list[str] = field(default_factory=list)
    tile_grid_transit_contacts: int = 0
    jerk_rms: float = 0.0
    jerk_max: float = 0.0
    duration_s: float = 0.0
    stretched_segments: int = 0
    wrist_singular_waypoints: int = 0
    limit_margin_waypoints: int = 0
    max_tracking_error_rad: float = 0.0
    wall_s: float = 0.0
    final_tile_pose: list[float] | None = None
    clearance_before_m: float | None = None  # tile-grid clearance of the path in tilt/insert/level
    clearance_after_m: float | None = None  # ... after clear_grid
    clearance_shift_m: float = 0.0  # the largest push clear_grid made
    first_contact_t: float | None = None  # simulation time (s) of the first robot-grid or -stand contact
    draws: int = 1  # latent samples drawn: the last one was executed (or failed to plan)
    rejected: list[str] = field(default_factory=list)  # why each earlier sample was not executed
    pickup_pose: list[float] | None = None  # the tile's pose on the stand (7,), where the trial began
    # The executed joint trajectory (not in execution.json; hil.robot.execute writes it beside):
    # ``t`` (m,) s, ``q`` (m, nq) rad, and the waypoint indices ``grasp``, ``transit_end``, ``release``.
    motion: dict[str, Any] | None = None


# ---------------------------------------------------------------------------------- one trial
def run_trial(spec: TrialSpec) -> TrialRecord:
    """Plan and simulate one trial; never raises for a failed execution (it is a record)."""
    from hil.robot.kinematics import joint_jerk

    wall0 = time.perf_counter()
    ep = spec.execute
    task = Task.from_dict(spec.task)
    site = site_task(task, ep.site_offset_m)
    # One scene per trial: the grid-clearance checks of the path use it before it runs the plan. A
    # grid installed off the task's location (execute.site_offset_m) is where the physics has it,
    # not where the robot's checks and plan think it is: the plan then runs in a scene of its own.
    with CeilingScene(task, ep.robot, spec.pickup_pose) as scene:
        path, plan, clear, rejected, _ = _first_executable(spec, task, scene)
        scene.place_tile(np.asarray(spec.pickup_pose, dtype=float))  # the clearance checks moved it
        rec = _plan_record(spec, plan, clear, rejected)
        rec.pickup_pose = [float(v) for v in spec.pickup_pose]
        if plan.reason is not None:
            if spec.key_frame:
                _plan_failure_frame(spec, task, ep, plan)
            rec.wall_s = time.perf_counter() - wall0
            return rec
        jerk = joint_jerk(plan.q, plan.t)
        rec.jerk_rms, rec.jerk_max, rec.stretched_segments = jerk["rms"], jerk["max"], plan.stretched
        rec.motion = {
            "t": np.asarray(plan.t, dtype=float).tolist(),
            "q": np.asarray(plan.q, dtype=float).tolist(),
            "grasp": int(plan.grasp),
            "transit_end": int(plan.transit_end),
            "release": int(plan.release),
        }
        rec.duration_s = float(plan.t[-1] - plan.t[0])
        if site is task:
            res = _simulate(scene, spec, path, plan)
    if site is not task:
        with CeilingScene(site, ep.robot, spec.pickup_pose) as real:
            res = _simulate(real, spec, path, plan)
    _score(rec, res, site, ep)
    rec.wall_s = time.perf_counter() - wall0
    return rec


def _first_executable(
    spec: TrialSpec, task: Task, scene: CeilingScene
) -> tuple[ObjectPath, Plan, dict[str, float], list[str], str | None]:
    """The first sample of the trial the robot accepts, as it executes it (cleared of the grid,
    final approach aligned), its plan and :func:`clear_grid` info, why each earlier sample was
    rejected, and why this one would have been (``None``: accepted). The last sample is taken
    whatever its checks say (its plan may be a failure)."""
    n = spec.n_draws
    rejected: list[str] = []
    for draw in range(n):
        path, plan, clear, why = check_draw(spec, task, scene, draw, plan_anyway=draw == n - 1)
        if why is None or draw == n - 1:
            break
        rejected.append(why)
    assert plan is not None  # the last draw is always planned
    return path, plan, clear, rejected, why


# The rejection of check_draw that a trial's outcome does not follow: a learned path a few cm into a
# T-bar in tilt/insert/level is pushed aside in the physics and still placed (bench/forecast_proxies.py).
# A path within execute.graze_tolerance_m is not rejected; a deeper one on a trial's last sample is
# still executed and counted by the forecast.
TILE_GRID_REJECTION = "tile_grid_clearance"


def check_draw(
    spec: TrialSpec,
    task: Task,
    scene: CeilingScene,
    draw: int,
    plan_anyway: bool = False,
    arm: bool = True,
) -> tuple[ObjectPath, Plan | None, dict[str, float], str | None]:
    """What the robot checks of sample ``draw`` before it moves: the tile's path ends at the cell
    (within ``execute.placement_check_m`` of its target placement), clears the grid (kinematic, see
    :func:`clear_grid`; or passes at most ``execute.graze_tolerance_m`` into a T-bar), the arm can
    plan it and (``arm``) the arm's links keep off the grid and the pick-up stand along the plan
    (:func:`arm_check`). Returns the path as it would be executed, its plan (``None`` when the path
    was rejected before its IK: a path that misses the cell or goes deeper into the grid is not
    planned, the costly part, unless ``plan_anyway``), the clearance info, and why it was rejected
    (``None``: accepted)."""
    ep = spec.execute
    path = spec.draw(task, draw)
    path, clear = clear_grid(path, task, ep.robot, ep.clearance_m, scene=scene)
    path = final_approach(path, ep.final_approach_m)
    off = float(np.linalg.norm(path.pose_world[-1, :3] - task.target_pose(0)[:3]))
    # What rules the path out before its IK; the plan's own failure, when it is planned, comes first.
    before = None
    if off > ep.placement_check_m:
        before = f"placement: the tile path ends {1000 * off:.0f} mm from the cell"
    elif clear["after_m"] < -ep.graze_tolerance_m:
        before = f"{TILE_GRID_REJECTION}: {1000 * clear['after_m']:.1f} mm"
    if before is not None and not plan_anyway:
        return path, None, clear, before
    rng = np.random.default_rng(spec.seed + draw)
    plan = plan_path(cached_kinematics(ep.robot), path, ep, rng, spec.q_start)
    if plan.reason is not None:
        return path, plan, clear, f"{plan.reason}: {plan.detail}"
    hit = arm_check(scene, plan) if arm else None
    return path, plan, clear, hit or before


ARM_CHECK_CONFIGS = 200  # joint configurations of a plan whose links' clearance the robot checks
ARM_INTO_GRID = "arm into the grid"
ARM_INTO_STAND = "arm into the pick-up stand"


def arm_check(scene: CeilingScene, plan: Plan, configs: int = ARM_CHECK_CONFIGS) -> str | None:
    """Why the arm cannot execute ``plan`` in ``scene``, or None: a link passes into the grid or the
    pick-up stand (kinematic, about ``configs`` configurations evenly along the plan). The scoring
    counts any such touch as a ``robot_collision``, so the robot does not execute a plan it can see
    will touch (``"arm into the pick-up stand: 87 mm (link_5, t=9.2 s)"``)."""
    step = max(1, len(plan.q) // configs)
    d, body, i, link = scene.arm_clearance(plan.q[::step])
    if d >= 0.0:
        return None
    what = ARM_INTO_GRID if body == "grid" else ARM_INTO_STAND
    return f"{what}: {-1000 * d:.0f} mm ({link}, t={plan.t[i * step] - plan.t[0]:.1f} s)"


class Outlook(NamedTuple):
    """What the robot's checks before it moves say of one trial (:func:`draws_accepted`)."""

    first_succeeds: bool  # its first sample is accepted and would succeed
    succeeds: bool  # the sample it would execute would succeed
    planned: bool  # one of its samples has a plan that ends at the cell (the cell is in reach)
    why: str | None = None  # why it would not succeed: the check's reason, or ARM_INTO_GRID/_STAND


def draws_accepted(spec: TrialSpec) -> Outlook:
    """The spec's samples tried in order as a trial tries them, through the robot's checks
    (:func:`check_draw`), nothing simulated. The sample executed is the first one accepted or, as in
    a trial, the last one when none is. It "would succeed" when it has a plan, its tile path ends at
    the cell (a last sample rejected only for its tile's grid clearance still can, see
    ``TILE_GRID_REJECTION``), and its arm keeps off the grid and the pick-up stand
    (:func:`arm_check`, which a trial checks of every sample too). One observation of the forecast
    (:func:`hil.robot.forecast.forecast`)."""
    task = Task.from_dict(spec.task)
    with CeilingScene(task, spec.execute.robot, spec.pickup_pose) as scene:
        _, plan, _, rejected, why = _first_executable(spec, task, scene)
    kind = why.split(":")[0] if why else None
    arm = (ARM_INTO_GRID, ARM_INTO_STAND)
    if plan.reason is not None or kind not in (None, TILE_GRID_REJECTION, *arm):
        # An earlier sample rejected for its arm alone had a plan to the cell: the cell is in reach.
        in_reach = any(r.split(":")[0] in arm for r in rejected)
        return Outlook(False, False, in_reach, kind or plan.reason)
    if kind in arm:
        return Outlook(False, False, True, kind)
    return Outlook(not rejected and why is None, True, True)


def _plan_record(spec: TrialSpec, plan: Plan, clear: dict[str, float], rejected: list[str]) -> TrialRecord:
    """The trial's record as far as planning goes (not yet a success: that is for the scoring)."""
    rec = TrialRecord(trial=spec.trial, seed=spec.seed, success=False, reason=plan.reason, detail=plan.detail)
    rec.draws, rec.rejected = len(rejected) + 1, rejected
    rec.wrist_singular_waypoints, rec.limit_margin_waypoints = plan.singular, plan.limit_hits
    rec.clearance_before_m, rec.clearance_after_m = clear["before_m"], clear["after_m"]
    rec.clearance_shift_m = clear["max_shift_m"]
    return rec


def _simulate(scene: CeilingScene, spec: TrialSpec, path: ObjectPath, plan: Plan) -> SimResult:
    """Execute ``plan`` in ``scene``, with the trial's snapshots and final renders."""
    res = scene.execute(
        plan.q,
        plan.t,
        grasp_index=plan.grasp,
        transit_end=plan.transit_end,
        release_index=plan.release,
        snapshots=_snapshots(spec, path, plan),
    )
    if spec.render_dir:
        scene.render(Path(spec.render_dir) / f"trial{spec.trial:03d}_4_final.png")
    if spec.key_frame and spec.key_frame_t is None:
        scene.render(spec.key_frame)
    return res


def _snapshots(spec: TrialSpec, path: ObjectPath, plan: Plan) -> dict[int, Path]:
    """PNGs to render during execution, by waypoint of ``plan``: grasp, insert, level and release
    with ``render_dir``; the key frame at ``key_frame_t`` (s into the motion) if asked for."""
    snapshots: dict[int, Path] = {}
    if spec.render_dir:
        d = Path(spec.render_dir)
        ins = path.first("insert")
        lvl = path.first("level")
        snapshots = {plan.grasp: d / f"trial{spec.trial:03d}_0_grasp.png"}
        if ins is not None:
            snapshots[plan.grasp + ins] = d / f"trial{spec.trial:03d}_1_insert.png"
        if lvl is not None:
            snapshots[plan.grasp + lvl] = d / f"trial{spec.trial:03d}_2_level.png"
        snapshots[plan.release] = d / f"trial{spec.trial:03d}_3_release.png"
    if spec.key_frame and spec.key_frame_t is not None:
        k = int(np.searchsorted(plan.t - plan.t[0], spec.key_frame_t, side="right")) - 1
        snapshots[max(k, 0)] = Path(spec.key_frame)
    return snapshots


def _score(rec: TrialRecord, res: SimResult, task: Task, ep: ExecuteParams) -> None:
    """Fill ``rec`` from the simulation: placement against the 5 mm / level criterion, contacts, the
    failure reason (None = success) and, for a failure, what happened."""
    pl = score_placement(res.final_tile_pose, task, 0, ep.success_tolerance_m, ep.level_tolerance_deg)
    rec.reason = failure_reason(res, pl)
    rec.success = rec.reason is None
    rec.placement_error_m = pl.position_error_m
    rec.horizontal_error_m = pl.horizontal_error_m
    rec.height_error_m = pl.height_error_m
    rec.tilt_deg = pl.tilt_deg
    rec.robot_grid_contacts = len(res.robot_grid_contacts)
    rec.robot_contact_links = sorted({c.link for c in res.robot_grid_contacts})
    rec.robot_stand_contacts = len(res.robot_stand_contacts)
    rec.robot_stand_links = sorted({c.link for c in res.robot_stand_contacts})
    rec.tile_grid_transit_contacts = len(res.tile_grid_transit_contacts)
    rec.max_tracking_error_rad = res.max_tracking_error_rad
    rec.final_tile_pose = [float(v) for v in res.final_tile_pose]
    touches = [c.t for c in (*res.robot_grid_contacts[:1], *res.robot_stand_contacts[:1])]
    rec.first_contact_t = min(touches) if touches else None
    if rec.reason is not None and not rec.detail:
        rec.detail = _describe(rec)


def _describe(rec: TrialRecord) -> str:
    if rec.robot_grid_contacts:
        return f"robot touched the grid ({', '.join(rec.robot_contact_links)})"
    if rec.robot_stand_contacts:
        return f"robot touched its pick-up stand ({', '.join(rec.robot_stand_links)})"
    return (
        f"tile at {1000 * (rec.placement_error_m or 0):.1f} mm, tilt {rec.tilt_deg or 0:.2f} deg, "
        f"height {1000 * (rec.height_error_m or 0):+.1f} mm"
    )


# ---------------------------------------------------------------------------------- key frames
def _plan_failure_frame(spec: TrialSpec, task: Task, ep: ExecuteParams, plan: Plan) -> None:
    """Key frame of a trial without an executable plan: the arm at the last waypoint it can reach
    (holding the tile as grasped on the stand once past the grasp), rendered to ``spec.key_frame``."""
    i = max((plan.failed_at if plan.failed_at is not None else len(plan.q)) - 1, 0)
    with CeilingScene(task, ep.robot, spec.pickup_pose) as scene:
        tool = scene.p.getJointInfo(scene.robot, scene.tool, physicsClientId=scene.client)[12].decode()
        if i > plan.grasp:
            scene.set_robot(plan.q[plan.grasp])
            grip = np.linalg.inv(pose_to_matrix(scene.link_pose(tool))) @ pose_to_matrix(scene.tile_pose())
            scene.set_robot(plan.q[i])
            scene.place_tile(matrix_to_pose(pose_to_matrix(scene.link_pose(tool)) @ grip))
        else:
            scene.set_robot(plan.q[i])
        scene.render(spec.key_frame)  # type: ignore[arg-type]


def key_frames(
    specs: Sequence[TrialSpec], records: Sequence[TrialRecord], frames: Path, limit: int
) -> list[Path]:
    """Render the first ``limit`` failed trials at their moment of failure: ``frames/trialNNN_failure.png``.

    Each is re-run (same plan, same physics: a trial is deterministic in its spec) with a snapshot at
    the first robot-grid contact, at the final pose for a jammed or misplaced tile, or with the arm
    at its last reachable waypoint when there was no plan. Failure frames of earlier runs are removed.
    """
    for old in frames.glob("trial*_failure.png"):
        old.unlink()
    by_trial = {s.trial: s for s in specs}
    out = []
    for r in [r for r in records if not r.success][:limit]:
        png = frames / f"trial{r.trial:03d}_failure.png"
        t = r.first_contact_t if r.reason == ROBOT_COLLISION else None
        again = run_trial(replace(by_trial[r.trial], render_dir=None, key_frame=str(png), key_frame_t=t))
        if again.reason != r.reason:  # not the same trial after all: no frame rather than a wrong one
            png.unlink(missing_ok=True)
            warnings.warn(
                f"trial {r.trial}: its re-run for the key frame ended {again.reason}, not {r.reason}; no frame",
                stacklevel=2,
            )
            continue
        out.append(png)
    return out


# ---------------------------------------------------------------------------------- many trials
def trial_specs(
    ep: ExecuteParams,
    tp: TrajectoryParams,
    task: Task,
    make_path: Any,
    trials: int,
    seed: int,
    render_dir: Path | None = None,
) -> list[TrialSpec]:
    """Draw the per-trial variations and build the object path of each trial.

    ``make_path(pickup_pose (7,), trial_seed) -> ObjectPath`` gives the tile path for a pick-up pose
    (a policy rollout with ``sample=True``, or a retargeted replay); one that carries a ``redraw``
    (:class:`PolicyDraws`) leaves every sample to the trial's worker, which rolls it out there (the
    same path: :func:`draw_path`), so the trials' rollouts run in parallel. Per trial, from
    ``numpy.random.default_rng([seed, trial])``: the pick-up offset (``pickup_noise_m``, horizontal,
    plus up to 2 deg of yaw) and a calibration offset (``calibration_noise_m`` per axis).
    """
    specs = []
    for i in range(trials):
        rng = np.random.default_rng([seed, i])
        off = np.array([*rng.normal(0.0, ep.pickup_noise_m, 2), 0.0])
        pickup = stand_pose(ep, task, off, yaw=math.radians(float(rng.normal(0.0, 1.0))))
        trial_seed = int(rng.integers(0, 2**31 - 1))
        calib = rng.normal(0.0, ep.calibration_noise_m, 3)

        # Draw k of this trial: its own latent sample, the same pick-up and calibration error.
        # When the make_path says how (``redraw``), every draw is the worker's: the first always,
        # the others only if the draws before them are rejected. Else all of them here.
        n_draws = ep.draws if getattr(make_path, "samples", False) else 1
        redraw = getattr(make_path, "redraw", None)
        paths = (
            []
            if redraw is not None
            else [draw_path(make_path, pickup, trial_seed, k, calib, ep, tp) for k in range(n_draws)]
        )
        path, extra = (paths[0], paths[1:]) if paths else (None, [])
        specs.append(
            TrialSpec(
                trial=i,
                seed=trial_seed,
                task=task.as_dict(),
                path_t=path.t if path is not None else None,
                path_pose=path.pose_world if path is not None else None,
                path_primitive=[str(s) for s in path.primitive] if path is not None else None,
                pickup_pose=pickup,
                execute=ep,
                trajectory=tp,
                render_dir=str(render_dir) if render_dir is not None else None,
                q_start=(getattr(make_path, "strategy", None) or {}).get("q_start"),
                redraws=[(p.t, p.pose_world, [str(v) for v in p.primitive]) for p in extra],
                redraw=redraw,
                calibration_offset=[float(v) for v in calib],
            )
        )
    return specs


TrialRunner = Callable[[Sequence[TrialSpec]], list[TrialRecord]]


def run_trials(specs: Sequence[TrialSpec]) -> list[TrialRecord]:
    """Run trials in this process, in order (a flow runs them on its task runner instead; each
    trial is a pure function of its spec, so where it runs does not change its record)."""
    return [run_trial(s) for s in specs]


def trial_chunks(specs: Sequence[TrialSpec], workers: int) -> list[list[TrialSpec]]:
    """``specs`` in consecutive chunks, about four per worker: enough to balance the workers, few
    enough that each task's start-up is small beside its trials."""
    size = max(1, len(specs) // (4 * max(1, workers)))
    return [list(specs[i : i + size]) for i in range(0, len(specs), size)]


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a success proportion ``k / n`` (95 % for ``z = 1.96``)."""
    if n <= 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass(frozen=True)
class ExecutionSummary:
    """What a task's trials came to: success rate with its Wilson 95 % interval, failures by reason,
    placement error (m, median and max), trials whose first sample was redrawn, jerk, wall time."""

    trials: int
    successes: int
    success_rate: float
    ci95: tuple[float, float]
    failures: dict[str, int]
    placement_error_m: dict[str, float | None]
    redrawn: int
    jerk_rms: float
    wall_s_per_trial: float
    wall_s: float = 0.0
    first_sample_successes: int = 0  # successes on the first latent sample drawn (no redraw)
    forecast: dict[str, Any] | None = None  # what was predicted before anything moved (hil.robot.forecast)
    abstained: str | None = None  # why no trial ran (out of reach, P(success) too low), or None

    @property
    def first_sample_success_rate(self) -> float:
        """The success rate had no trial been allowed to redraw its sample (beside ``success_rate``)."""
        return self.first_sample_successes / self.trials if self.trials else 0.0

    def to_json(self, run_facts: bool = True) -> dict[str, Any]:
        """The JSON form; without ``run_facts``, no wall times (``execution.json`` holds none)."""
        doc = asdict(self)
        doc["ci95"] = list(self.ci95)
        if not run_facts:
            doc.pop("wall_s")
            doc.pop("wall_s_per_trial")
        return doc


def summarize(records: Sequence[TrialRecord], wall_s: float = 0.0) -> ExecutionSummary:
    """Success rate, Wilson 95 % CI, failures by reason, placement error (median, max), timing."""
    n = len(records)
    k = sum(r.success for r in records)
    errs = [r.placement_error_m for r in records if r.placement_error_m is not None]
    failures = {reason: sum(r.reason == reason for r in records) for reason in FAILURE_REASONS}
    return ExecutionSummary(
        trials=n,
        successes=k,
        success_rate=k / n if n else 0.0,
        ci95=wilson_interval(k, n),
        failures=failures,
        placement_error_m={
            "median": float(np.median(errs)) if errs else None,
            "max": float(np.max(errs)) if errs else None,
        },
        # Trials whose first latent sample the robot rejected before moving (see execute.draws).
        redrawn=sum(r.draws > 1 for r in records),
        jerk_rms=float(np.median([r.jerk_rms for r in records if r.duration_s > 0] or [0.0])),
        wall_s_per_trial=float(np.median([r.wall_s for r in records])) if records else 0.0,
        wall_s=wall_s,
        first_sample_successes=sum(r.success and r.draws == 1 for r in records),
    )
