"""Object trajectory -> tool poses -> joint trajectory -> simulated execution -> the 5 mm criterion.

Frames and units: world frame (z up), metres, radians, seconds; poses ``(n, 7)`` scalar-last. An
*object path* is the tile's pose over time (robot independent: from a demonstration or a learned
policy's rollout). The robot holds the tile at its centre with tool z up (the TCP frame = the tile
frame; :mod:`hil.robot.kinematics` adds the TCP offset), so the path is the TCP path.

A trial: take an object path, vary what varies on site (the tile's pick-up pose, the policy's latent
sample, a small calibration offset between the robot and the grid), smooth it (the paper's adaptive
window filter, :func:`hil.trajectory.smooth`), add the robot's own approach from below and retract,
solve IK along it (one branch, warm started), re-time within the joint velocity limits, execute in
the pybullet scene and score. Failure reasons are the exact strings of :mod:`hil.robot.sim`.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.config import ExecuteParams, Params, TrajectoryParams
from hil.geometry import (
    Array,
    matrix_to_pose,
    matrix_to_quat,
    pose_to_matrix,
    quat_mul,
    quat_to_matrix,
    rot_z,
    slerp,
)
from hil.io import atomic_write_text
from hil.robot.sim import (
    FAILURE_REASONS,
    JOINT_LIMIT,
    ROBOT_COLLISION,
    UNREACHABLE,
    CeilingScene,
    failure_reason,
    score_placement,
)
from hil.task import Task

EXECUTION_FILE = "execution.json"
# The paper's Table 3 (5 trials per cell): success rate at the original and the new location.
PAPER_TABLE3: dict[str, dict[str, float]] = {
    "D1": {"original": 0.8, "new": 0.0},
    "D3": {"original": 1.0, "new": 0.8},
}
PAPER_TRIALS = 5
# Primitives during which the tracked pose is the empty hand, not the tile: the robot skips them.
_HAND_ONLY = frozenset({"approach"})


@dataclass
class ObjectPath:
    """A tile trajectory: ``t (n,)`` s, ``pose_world (n, 7)``, ``primitive (n,)`` names."""

    t: Array
    pose_world: Array
    primitive: NDArray[np.str_]

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=float)
        self.pose_world = np.asarray(self.pose_world, dtype=float)
        self.primitive = np.asarray(self.primitive).astype(str)
        n = len(self.t)
        if self.pose_world.shape != (n, 7) or self.primitive.shape != (n,):
            raise ValueError(
                f"object path: t {self.t.shape}, pose_world {self.pose_world.shape}, primitive "
                f"{self.primitive.shape} do not agree (need (n,), (n, 7), (n,))"
            )
        if n < 2 or np.any(np.diff(self.t) <= 0):
            raise ValueError("object path: need >= 2 samples with strictly increasing t")

    def first(self, name: str) -> int | None:
        """Index of the first sample of primitive ``name`` (None if absent)."""
        idx = np.flatnonzero(self.primitive == name)
        return int(idx[0]) if len(idx) else None

    def held(self) -> ObjectPath:
        """The part where the tile is in the hand (drops the empty-hand ``approach``)."""
        keep = ~np.isin(self.primitive, list(_HAND_ONLY))
        if keep.sum() < 2:
            raise ValueError("object path has no tile-held samples (only 'approach')")
        return ObjectPath(self.t[keep] - self.t[keep][0], self.pose_world[keep], self.primitive[keep])

    def resample(self, rate_hz: float) -> ObjectPath:
        """Resample at ``rate_hz`` (linear positions, slerp orientations, labels by nearest-earlier)."""
        from hil.trajectory import interpolate_poses

        tn = np.arange(self.t[0], self.t[-1], 1.0 / rate_hz)
        if tn[-1] < self.t[-1] - 1e-9:
            tn = np.append(tn, self.t[-1])
        idx = np.clip(np.searchsorted(self.t, tn + 1e-9, side="right") - 1, 0, len(self.t) - 1)
        return ObjectPath(tn, interpolate_poses(self.t, self.pose_world, tn), self.primitive[idx])


def demo_path(demo: Any) -> ObjectPath:
    """The noise-free object path of a :class:`hil.capture.demonstrator.Demonstration`."""
    return ObjectPath(demo.t, demo.pose_world, demo.primitive_labels())


def rollout_path(rollout: Any) -> ObjectPath:
    """The object path of a policy :class:`hil.skills.policy.Rollout`."""
    return ObjectPath(rollout.t, rollout.pose_world, rollout.primitive)


def stand_pose(ep: ExecuteParams, task: Task, offset: Array | None = None, yaw: float = 0.0) -> Array:
    """The tile's pose ``(7,)`` on the robot's pick-up stand (``execute.stand``, level), world.

    ``offset`` ``(3,)`` m and ``yaw`` rad perturb it (the on-site pick-up variation).
    """
    p = np.asarray(ep.stand, dtype=float).copy()
    if offset is not None:
        p = p + np.asarray(offset, dtype=float)
    return np.concatenate([p, matrix_to_quat(rot_z(task.yaw + yaw))])


# ---------------------------------------------------------------------------------- trial variations
def _blend_weight(path: ObjectPath) -> Array:
    """1 at the pick-up, falling smoothly to 0 at the end of ``transport`` (before the grid)."""
    end = path.first("tilt")
    if end is None:
        end = path.first("insert")
    if end is None or end == 0:
        end = max(1, len(path.t) // 3)
    s = np.clip(np.arange(len(path.t)) / end, 0.0, 1.0)
    return 1.0 - (3 * s**2 - 2 * s**3)


def retarget_start(path: ObjectPath, start_pose: Array) -> ObjectPath:
    """Move a path's pick-up to ``start_pose (7,)``; the difference fades out before the grid.

    Position and yaw differences are blended with a smooth weight (1 at the pick-up, 0 from the start
    of ``tilt``), so the installation part of the path is untouched. Used for replays and for policy
    rollouts (rolled out from the worker's stand, where the skills were learned).
    """
    w = _blend_weight(path)
    start_pose = np.asarray(start_pose, dtype=float)
    dp = start_pose[:3] - path.pose_world[0, :3]
    R0, R1 = quat_to_matrix(path.pose_world[0, 3:7]), quat_to_matrix(start_pose[3:7])
    dyaw = math.atan2(R1[1, 0], R1[0, 0]) - math.atan2(R0[1, 0], R0[0, 0])
    dyaw = (dyaw + math.pi) % (2 * math.pi) - math.pi
    out = path.pose_world.copy()
    out[:, :3] += w[:, None] * dp
    qz = np.stack([np.zeros_like(w), np.zeros_like(w), np.sin(w * dyaw / 2), np.cos(w * dyaw / 2)], axis=1)
    out[:, 3:7] = quat_mul(qz, out[:, 3:7])
    return ObjectPath(path.t, out, path.primitive)


def offset_after_pickup(path: ObjectPath, delta: Array) -> ObjectPath:
    """Shift the grid-side part of a path by ``delta (3,)`` m: a robot-to-grid calibration error.

    The pick-up (seen by the robot directly) is not shifted; the shift fades in until ``tilt``.
    """
    w = 1.0 - _blend_weight(path)
    out = path.pose_world.copy()
    out[:, :3] += w[:, None] * np.asarray(delta, dtype=float)
    return ObjectPath(path.t, out, path.primitive)


def smooth_path(path: ObjectPath, cfg: TrajectoryParams) -> ObjectPath:
    """The paper's adaptive smoothing before execution (:func:`hil.trajectory.smooth`)."""
    from hil.trajectory import smooth

    return ObjectPath(path.t, smooth(path.t, path.pose_world, cfg), path.primitive)


def control_path(path: ObjectPath, params: Params) -> ObjectPath:
    """``path`` as the robot executes it: smoothed (unless ``trajectory.filter: none``), then
    resampled at ``execute.control_rate_hz``."""
    if params.trajectory.filter != "none":
        path = smooth_path(path, params.trajectory)
    return path.resample(params.execute.control_rate_hz)


# ---------------------------------------------------------------------------------- planning
@dataclass
class Plan:
    """A joint trajectory ready to execute: ``q (m, nq)`` rad at ``t (m,)`` s, plus diagnostics.

    Index ``grasp`` is where the tool reaches the tile on the stand, ``transit_end`` the first
    ``lower`` sample, ``release`` the last tile-held sample (then the retract). ``reason`` is a
    failure reason (``unreachable`` / ``joint_limit``) when no executable plan exists.
    """

    q: Array
    t: Array
    grasp: int
    transit_end: int
    release: int
    reason: str | None = None
    detail: str = ""
    jumps: int = 0
    limit_hits: int = 0
    singular: int = 0
    stretched: int = 0
    ik_residual_max: float = 0.0
    failed_at: int | None = None  # first waypoint of ``q`` without an executable solution


def _linear_tcp(T_from: Array, dz: float, n: int) -> Array:
    """``n`` TCP poses ``(n, 4, 4)`` moving ``dz`` m along world z from ``T_from``."""
    out = np.repeat(T_from[None], n, axis=0)
    out[:, 2, 3] += np.linspace(0.0, dz, n)
    return out


def plan_path(
    kin: Any,
    path: ObjectPath,
    ep: ExecuteParams,
    rng: np.random.Generator | None = None,
    q_start: Array | None = None,
) -> Plan:
    """IK along approach (from below) + object path + retract (down); time-parameterised.

    ``kin`` is a :class:`hil.robot.kinematics.Kinematics`. Failed waypoints are diagnosed: if the same
    pose is solvable with the joint limits lifted, the reason is ``joint_limit``, else ``unreachable``;
    a branch jump (no continuous motion on one branch) is ``unreachable`` too. ``q_start``: joints
    to start the IK from (e.g. those of a nearby path already planned), instead of the solution
    closest to the nominal seed; if the path fails from there it is planned afresh.
    """

    robot = ep.robot
    T_obj = pose_to_matrix(path.pose_world)
    rate = ep.control_rate_hz
    n_app = max(2, round(ep.approach_s * rate))
    approach = _linear_tcp(T_obj[0], -ep.approach_m, n_app)[::-1]
    retract = _linear_tcp(T_obj[-1], -ep.approach_m, n_app)
    T_all = np.concatenate([approach, T_obj[1:], retract[1:]])
    t_all = np.concatenate(
        [
            np.linspace(0.0, ep.approach_s, n_app),
            ep.approach_s + path.t[1:],
            ep.approach_s + path.t[-1] + np.linspace(0.0, ep.approach_s, n_app)[1:],
        ]
    )
    grasp = n_app - 1
    lower = path.first("lower")
    transit_end = grasp + (lower if lower is not None else len(path.t) - 1)
    release = grasp + len(path.t) - 1
    max_jump = math.radians(robot.max_jump_deg)

    def solve(q_start: Array | None) -> tuple[Any, Array, Array, NDArray[np.int64]]:
        T, t, key = T_all, t_all, np.arange(len(T_all))
        traj = kin.ik_path(
            T, q_start, tol=robot.ik_tolerance_m, max_jump_rad=max_jump, rng=rng, max_failures=_MAX_FAILURES
        )
        # A large joint step between two waypoints is either a fast swing (near the wrist
        # singularity A4 and A6 turn against each other while the tool barely moves) or a branch
        # switch. Put interpolated tool poses into the step and solve again: a swing becomes a
        # continuous motion (re-timed within the velocity limits below), a switch stays a jump.
        for _ in range(_REFINE_ROUNDS):
            if not traj.jumps or traj.failed:
                break
            # Waypoints before the first jump are unchanged by the refinement: reuse their solutions.
            same = traj.jumps[0]
            T, t, key = _refine_steps(T, t, key, traj, max_jump)
            traj = kin.ik_path(
                T,
                traj.q[0],
                tol=robot.ik_tolerance_m,
                max_jump_rad=max_jump,
                rng=rng,
                max_failures=_MAX_FAILURES,
                keep=traj,
                keep_n=same,
            )
        return traj, T, t, key

    traj, T_all, t_all, key = solve(None if q_start is None else np.asarray(q_start, dtype=float))
    if traj.failed and q_start is not None:
        traj, T_all, t_all, key = solve(None)  # the hint did not carry over: start afresh
    # Near the wrist singularity A4 and A6 may have to turn through most of a circle; from one start
    # configuration that runs into a limit, from another with the same start pose (the wrist
    # flipped, or a joint turned by 360 deg) it may not: try those, when a limit is what failed.
    blocked = bool(traj.failed) and _limit_blocks(kin, T_all, traj, robot, rng)
    if blocked:
        first = traj
        for q0 in _turned_starts(kin, traj.q[0], robot.wrist_joint)[:_MAX_STARTS]:
            alt = solve(q0)
            if len(alt[0].failed) < len(traj.failed):
                traj, T_all, t_all, key = alt
            if not traj.failed:
                break
        if traj.failed and traj is not first:
            blocked = _limit_blocks(kin, T_all, traj, robot, rng)
    grasp, transit_end, release = (int(np.flatnonzero(key == k)[0]) for k in (grasp, transit_end, release))
    plan = Plan(
        q=traj.q,
        t=t_all,
        grasp=grasp,
        transit_end=transit_end,
        release=release,
        jumps=len(traj.jumps),
        limit_hits=len(traj.limit_hits),
        singular=len(traj.singular),
        ik_residual_max=float(np.max(traj.residual)),
    )
    if traj.failed:
        i = traj.failed[0]
        plan.reason = JOINT_LIMIT if blocked else UNREACHABLE
        plan.failed_at = int(i)
        k = int(key[: i + 1][key[: i + 1] >= 0][-1]) - (n_app - 1)  # index into the object path
        where = "approach" if i < grasp else ("retract" if i > release else str(path.primitive[k]))
        count = f"{len(traj.failed)}" if len(traj.failed) < _MAX_FAILURES else f">= {_MAX_FAILURES}"
        plan.detail = f"{count} waypoints without IK solution, first at {where} (t={t_all[i]:.2f} s)"
        return plan
    if traj.jumps:
        plan.reason = UNREACHABLE
        plan.failed_at = int(traj.jumps[0])
        plan.detail = f"branch jump at {len(traj.jumps)} waypoints (first t={t_all[traj.jumps[0]]:.2f} s)"
        return plan
    plan.t, plan.stretched = kin.time_parameterize(traj.q, t_all, robot.velocity_scale)
    return plan


_REFINE_ROUNDS = 3
_MAX_FAILURES = 5  # a plan stops at this many failed waypoints (it fails either way)
_MAX_STARTS = 6  # other start configurations tried when a joint limit blocks the path


def _limit_blocks(kin: Any, T: Array, traj: Any, robot: Any, rng: np.random.Generator | None) -> bool:
    """Whether the first failed waypoint of ``traj`` (of the TCP path ``T``) is solvable with the joint
    limits lifted: a limit, not the reach, is what fails there."""
    i = traj.failed[0]
    seed = traj.q[i - 1] if i else kin.seed
    free = kin.ik(T[i], seed, tol=robot.ik_tolerance_m, respect_limits=False, restarts=6, rng=rng)
    return bool(free.success)


def _turned_starts(kin: Any, q0: Array, wrist: int | None) -> list[Array]:
    """Other joint solutions of the same start pose: the wrist flipped (A4 + 180, -A5, A6 + 180 deg
    for a spherical wrist with bend joint ``wrist``) and joints of more than a full turn of range
    turned by +-360 deg. Kept only within the limits and when FK gives the same pose."""
    cands: list[Array] = []
    q0 = np.array(q0, dtype=float)
    bases = [q0]
    if wrist is not None and 1 <= wrist < len(q0) - 1:
        for a in (-math.pi, math.pi):
            for b in (-math.pi, math.pi):
                q = q0.copy()
                q[wrist - 1] += a
                q[wrist] = -q[wrist]
                q[wrist + 1] += b
                bases.append(q)
                cands.append(q)
    for base in bases:
        for j in range(len(q0)):
            if kin.upper[j] - kin.lower[j] <= 2 * math.pi:
                continue
            for k in (-1.0, 1.0):
                q = base.copy()
                q[j] += k * 2 * math.pi
                cands.append(q)
    T0 = kin.fk(q0)
    return [q for q in cands if kin.within_limits(q) and np.abs(kin.fk(q) - T0).max() <= 1e-6]


_MAX_SUBSTEPS = 32


def _refine_steps(
    T: Array, t: Array, key: NDArray[np.int64], traj: Any, max_jump: float
) -> tuple[Array, Array, NDArray[np.int64]]:
    """Insert interpolated TCP poses (and times) before every jump waypoint of ``traj``: enough that
    the joint step would be at most half ``max_jump`` if the motion is continuous. ``key`` maps each
    waypoint to its index in the original path (-1 for inserted ones)."""
    out_T, out_t, out_k = [T[0][None]], [t[:1]], [key[:1]]
    jumps = set(traj.jumps)
    for i in range(1, len(T)):
        if i in jumps:
            step = float(np.max(np.abs(traj.q[i] - traj.q[i - 1])))
            m = int(min(_MAX_SUBSTEPS, math.ceil(step / (0.5 * max_jump))))
            s = np.arange(1, m) / m
            q0, q1 = matrix_to_quat(T[i - 1][:3, :3]), matrix_to_quat(T[i][:3, :3])
            mid = np.repeat(np.eye(4)[None], m - 1, axis=0)
            mid[:, :3, 3] = T[i - 1][:3, 3] + s[:, None] * (T[i][:3, 3] - T[i - 1][:3, 3])
            mid[:, :3, :3] = quat_to_matrix(slerp(q0, q1, s))
            out_T.append(mid)
            out_t.append(t[i - 1] + s * (t[i] - t[i - 1]))
            out_k.append(np.full(m - 1, -1))
        out_T.append(T[i][None])
        out_t.append(t[i : i + 1])
        out_k.append(key[i : i + 1])
    return np.concatenate(out_T), np.concatenate(out_t), np.concatenate(out_k)


# ---------------------------------------------------------------------------------- one trial
_POLICY_CACHE: dict[tuple[str, bytes], Any] = {}  # one loaded policy per process


def cached_policy(model_dir: str | Path) -> Any:
    """The :class:`HILPolicy` saved in ``model_dir``, loaded once per process (trials run in-process
    with ``execute.workers=1`` share the one :func:`policy_source` loaded). Keyed by the manifest
    too: a policy re-trained into the same directory is loaded again."""
    from hil.skills.policy import MANIFEST, HILPolicy

    key = (str(model_dir), (Path(model_dir) / MANIFEST).read_bytes())
    if key not in _POLICY_CACHE:
        _POLICY_CACHE.clear()
        _POLICY_CACHE[key] = HILPolicy.load(model_dir)
    return _POLICY_CACHE[key]


@dataclass(frozen=True)
class PolicyDraws:
    """Draw ``k`` of a policy trial, rolled out where it is needed (plain data: it crosses process
    boundaries; each worker loads the policy once). Why: most trials execute their first sample, so
    rolling every further one out up front (``execute.draws`` of them per trial, in the parent
    process) costs more than the trials that use them."""

    model_dir: str
    strategy: int

    def path(
        self, task: Task, pickup: Array, trial_seed: int, k: int, calib: Array, params: Params
    ) -> ObjectPath:
        """The control path of draw ``k`` (the same as :func:`trial_specs` builds for draw 0)."""
        from hil.parallel import single_threaded

        policy = cached_policy(self.model_dir)

        def make(pick: Array, seed: int) -> ObjectPath:
            return _policy_path(policy, task, pick, seed, self.strategy, sample=True)

        with single_threaded():  # two trial workers on two cores: no torch thread pools on top
            return draw_path(make, pickup, trial_seed, k, calib, params)


DRAW_SEED_STEP = 7919  # draw k of a trial rolls the policy out with seed trial_seed + 7919 k


def draw_path(
    make_path: Any, pickup: Array, trial_seed: int, k: int, calib: Array, params: Params
) -> ObjectPath:
    """Draw ``k`` of a trial as the controller follows it: ``make_path``'s tile path for seed
    ``trial_seed + 7919 k``, with the trial's calibration offset after the pick-up."""
    path = make_path(pickup, trial_seed + DRAW_SEED_STEP * k)
    return control_path(offset_after_pickup(path.held(), calib), params)


@dataclass
class TrialSpec:
    """Everything a worker needs for one trial (plain data, so it crosses process boundaries)."""

    trial: int
    seed: int
    task: dict[str, Any]
    path_t: Array
    path_pose: Array
    path_primitive: list[str]
    pickup_pose: Array
    params: dict[str, Any]
    render_dir: str | None = None
    q_start: list[float] | None = None  # IK start joints (from the strategy check's plan), or None
    key_frame: str | None = None  # PNG of the moment of failure (see key_frames)
    key_frame_t: float | None = None  # its simulation time (s); None = the final pose
    # Further latent samples of the same trial (t, pose, primitive), tried in order when the path
    # before them cannot be planned or still touches the grid (see execute.draws).
    redraws: list[tuple[Array, Array, list[str]]] = field(default_factory=list)
    # After those, with ``redraw``, the worker rolls out the trial's further samples (up to
    # execute.draws in all) only when needed, with the trial's calibration offset.
    redraw: PolicyDraws | None = None
    calibration_offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])

    @property
    def more_draws(self) -> int:
        """Samples the worker may still roll out after the first one and ``redraws``."""
        if self.redraw is None:
            return 0
        return max(0, int(self.params["execute"]["draws"]) - 1 - len(self.redraws))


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
    first_contact_t: float | None = None  # simulation time (s) of the first robot-grid contact
    draws: int = 1  # latent samples drawn: the last one was executed (or failed to plan)
    rejected: list[str] = field(default_factory=list)  # why each earlier sample was not executed


# One kinematic model per worker process: loading the URDF costs more than a trial's IK.
_KIN_CACHE: dict[str, Any] = {}


def _kinematics(params: Params) -> Any:
    from hil.robot.kinematics import Kinematics

    key = params.execute.robot.model_dump_json()
    if key not in _KIN_CACHE:
        _KIN_CACHE[key] = Kinematics.from_params(params.execute.robot)
    return _KIN_CACHE[key]


def run_trial(spec: TrialSpec) -> TrialRecord:
    """Plan and simulate one trial; never raises for a failed execution (it is a record)."""
    from hil.robot.kinematics import joint_jerk

    wall0 = time.perf_counter()
    params = Params.model_validate(spec.params)
    ep = params.execute
    task = Task.from_dict(spec.task)
    given = [(spec.path_t, spec.path_pose, spec.path_primitive), *spec.redraws]
    n_candidates = len(given) + spec.more_draws

    def candidate(draw: int) -> ObjectPath:
        if draw < len(given):
            t, pose, prim = given[draw]
            return ObjectPath(np.asarray(t), np.asarray(pose), np.asarray(prim))
        assert spec.redraw is not None  # more_draws > 0 only with a redraw
        calib = np.asarray(spec.calibration_offset, dtype=float)
        return spec.redraw.path(task, np.asarray(spec.pickup_pose), spec.seed, draw, calib, params)

    rejected: list[str] = []
    # One scene per trial: the grid-clearance checks of the path use it before it runs the plan.
    with CeilingScene(task, ep.robot, spec.pickup_pose) as scene:
        kin = _kinematics(params)
        for draw in range(n_candidates):
            path = candidate(draw)
            path, clear = clear_grid(path, task, params, ep.clearance_m, scene=scene)
            path = final_approach(path, ep.final_approach_m)
            last = draw == n_candidates - 1
            # What the robot checks before it moves: the tile's path clears the grid (kinematic,
            # see clear_grid) and the arm can plan the path; otherwise the next sample, if any.
            # A path that touches the grid is rejected before its IK is solved (the costly part).
            if clear["after_m"] < 0 and not last:
                rejected.append(f"tile_grid_clearance: {1000 * clear['after_m']:.1f} mm")
                continue
            rng = np.random.default_rng(spec.seed + draw)
            plan = plan_path(kin, path, ep, rng, spec.q_start)
            if plan.reason is None or last:
                break
            rejected.append(f"{plan.reason}: {plan.detail}")
        scene.place_tile(np.asarray(spec.pickup_pose, dtype=float))  # the clearance checks moved it
        rec = TrialRecord(
            trial=spec.trial, seed=spec.seed, success=False, reason=plan.reason, detail=plan.detail
        )
        rec.draws, rec.rejected = len(rejected) + 1, rejected
        rec.wrist_singular_waypoints, rec.limit_margin_waypoints = plan.singular, plan.limit_hits
        rec.clearance_before_m, rec.clearance_after_m = clear["before_m"], clear["after_m"]
        rec.clearance_shift_m = clear["max_shift_m"]
        if plan.reason is not None:
            if spec.key_frame:
                _plan_failure_frame(spec, task, ep, plan)
            rec.wall_s = time.perf_counter() - wall0
            return rec
        jerk = joint_jerk(plan.q, plan.t)
        rec.jerk_rms, rec.jerk_max, rec.stretched_segments = jerk["rms"], jerk["max"], plan.stretched
        rec.duration_s = float(plan.t[-1] - plan.t[0])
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
        res = scene.execute(
            plan.q,
            plan.t,
            grasp_index=plan.grasp,
            transit_end=plan.transit_end,
            release_index=plan.release,
            snapshots=snapshots,
        )
        if spec.render_dir:
            scene.render(Path(spec.render_dir) / f"trial{spec.trial:03d}_4_final.png")
        if spec.key_frame and spec.key_frame_t is None:
            scene.render(spec.key_frame)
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
    rec.tile_grid_transit_contacts = len(res.tile_grid_transit_contacts)
    rec.max_tracking_error_rad = res.max_tracking_error_rad
    rec.final_tile_pose = [float(v) for v in res.final_tile_pose]
    rec.first_contact_t = res.robot_grid_contacts[0].t if res.robot_grid_contacts else None
    if rec.reason is not None and not rec.detail:
        rec.detail = _describe(rec)
    rec.wall_s = time.perf_counter() - wall0
    return rec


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


def _describe(rec: TrialRecord) -> str:
    if rec.robot_grid_contacts:
        return f"robot touched the grid ({', '.join(rec.robot_contact_links)})"
    return (
        f"tile at {1000 * (rec.placement_error_m or 0):.1f} mm, tilt {rec.tilt_deg or 0:.2f} deg, "
        f"height {1000 * (rec.height_error_m or 0):+.1f} mm"
    )


# ---------------------------------------------------------------------------------- many trials
def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a success proportion ``k / n`` (95 % for ``z = 1.96``)."""
    if n <= 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarize(records: Sequence[TrialRecord]) -> dict[str, Any]:
    """Success rate, Wilson 95 % CI, failures by reason, placement error (median, max), timing."""
    n = len(records)
    k = sum(r.success for r in records)
    errs = [r.placement_error_m for r in records if r.placement_error_m is not None]
    failures = {reason: sum(r.reason == reason for r in records) for reason in FAILURE_REASONS}
    lo, hi = wilson_interval(k, n)
    return {
        "trials": n,
        "successes": k,
        "success_rate": k / n if n else 0.0,
        "ci95": [lo, hi],
        "failures": failures,
        "placement_error_m": {
            "median": float(np.median(errs)) if errs else None,
            "max": float(np.max(errs)) if errs else None,
        },
        # Trials whose first latent sample the robot rejected before moving (see execute.draws).
        "redrawn": sum(r.draws > 1 for r in records),
        "jerk_rms": float(np.median([r.jerk_rms for r in records if r.duration_s > 0] or [0.0])),
        "wall_s_per_trial": float(np.median([r.wall_s for r in records])) if records else 0.0,
    }


def trial_specs(
    params: Params,
    task: Task,
    make_path: Any,
    trials: int,
    seed: int,
    render_dir: Path | None = None,
) -> list[TrialSpec]:
    """Draw the per-trial variations and build the object path of each trial.

    ``make_path(pickup_pose (7,), trial_seed) -> ObjectPath`` gives the tile path for a pick-up pose
    (a policy rollout with ``sample=True``, or a retargeted replay). Per trial, from
    ``numpy.random.default_rng([seed, trial])``: the pick-up offset (``pickup_noise_m``, horizontal,
    plus up to 2 deg of yaw) and a calibration offset (``calibration_noise_m`` per axis).
    """
    ep = params.execute
    specs = []
    for i in range(trials):
        rng = np.random.default_rng([seed, i])
        off = np.array([*rng.normal(0.0, ep.pickup_noise_m, 2), 0.0])
        pickup = stand_pose(ep, task, off, yaw=math.radians(float(rng.normal(0.0, 1.0))))
        trial_seed = int(rng.integers(0, 2**31 - 1))
        calib = rng.normal(0.0, ep.calibration_noise_m, 3)

        # Draw k of this trial: its own latent sample, the same pick-up and calibration error.
        # Draw 0 here; the others, when the make_path says how (``redraw``), by the worker only
        # if the draws before them are rejected, else here.
        n_draws = ep.draws if getattr(make_path, "samples", False) else 1
        redraw = getattr(make_path, "redraw", None)
        paths = [
            draw_path(make_path, pickup, trial_seed, k, calib, params)
            for k in range(1 if redraw is not None else n_draws)
        ]
        path, extra = paths[0], paths[1:]
        specs.append(
            TrialSpec(
                trial=i,
                seed=trial_seed,
                task=task.as_dict(),
                path_t=path.t,
                path_pose=path.pose_world,
                path_primitive=[str(s) for s in path.primitive],
                pickup_pose=pickup,
                params=params.model_dump(mode="json"),
                render_dir=str(render_dir) if render_dir is not None else None,
                q_start=(getattr(make_path, "strategy", None) or {}).get("q_start"),
                redraws=[(p.t, p.pose_world, [str(v) for v in p.primitive]) for p in extra],
                redraw=redraw,
                calibration_offset=[float(v) for v in calib],
            )
        )
    return specs


def run_trials(specs: Sequence[TrialSpec], workers: int) -> list[TrialRecord]:
    """Run trials, in ``workers`` processes when > 1 (each its own pybullet DIRECT client)."""
    if workers <= 1 or len(specs) <= 1:
        return [run_trial(s) for s in specs]
    import multiprocessing as mp

    # spawn: the parent may hold torch threads (policy rollouts), which fork would copy mid-state.
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(specs)), mp_context=ctx) as pool:
        return list(pool.map(run_trial, specs, chunksize=max(1, len(specs) // (4 * workers))))


# ---------------------------------------------------------------------------------- path sources
def replay_source(params: Params, task: Task, demo: str) -> Any:
    """``make_path`` for a demonstration replay: ``demo`` = ``sim[:SEED]`` or a bag file.

    ``sim[:SEED]`` simulates a clean demonstration of ``task`` (:func:`simulate_demo`); a bag is
    ingested (:mod:`hil.ingest`) and its world-frame path used as recorded (it must already be in the
    world frame at ``task``). Each trial retargets the pick-up (:func:`retarget_start`).
    """
    if demo == "sim" or demo.startswith("sim:"):
        from hil.capture.demonstrator import simulate_demo

        seed = int(demo.split(":", 1)[1]) if ":" in demo else params.execute.seed
        base = demo_path(simulate_demo(task, seed))
    else:
        base = _bag_path(Path(demo))

    def make(pickup: Array, trial_seed: int) -> ObjectPath:
        held = base.held()
        return retarget_start(held, pickup)

    return make


def _bag_path(bag: Path) -> ObjectPath:
    """A bag's tile path (:func:`hil.ingest.read_bag`); it must already be in the world frame."""
    if not bag.exists():
        raise FileNotFoundError(f"--demo: no such bag {bag}")
    from hil import ingest

    df = ingest.read_bag(bag)
    frames = sorted({str(f) for f in df["frame"].unique()}) if "frame" in df.columns else []
    if frames and frames != ["world"]:
        raise ValueError(
            f"--demo {bag}: poses are in frame(s) {frames}, not 'world'; replay needs the calibrated "
            "world-frame path (use a dataset's demo or --demo sim[:SEED])"
        )
    cols = ["x", "y", "z", "qx", "qy", "qz", "qw"]
    return ObjectPath(
        df["t"].to_numpy(float), df[cols].to_numpy(float), df["primitive"].astype(str).to_numpy()
    )


def policy_source(model_dir: Path, params: Params | None = None) -> Any:
    """``make_for(task)`` -> ``make_path`` rolling a saved :class:`HILPolicy` out with a fresh latent
    sample per trial, along the demonstrated strategy the robot can execute at ``task``
    (:func:`choose_strategy`; ``make_path.strategy`` holds the choice and its checks)."""
    policy = cached_policy(model_dir)
    params = params or Params()

    def make_for(task: Task) -> Any:
        choice = choose_strategy(policy, task, params)
        way = int(choice["strategy"])

        def make(pickup: Array, trial_seed: int) -> ObjectPath:
            return _policy_path(policy, task, pickup, trial_seed, way, sample=True)

        make.strategy = choice  # type: ignore[attr-defined]
        make.samples = True  # type: ignore[attr-defined]  # each seed is a new latent sample (redraws)
        make.redraw = PolicyDraws(str(model_dir), way)  # type: ignore[attr-defined]  # ... rolled out in the worker
        return make

    return make_for


def _policy_path(
    policy: Any, task: Task, pickup: Array, seed: int, strategy: int, sample: bool
) -> ObjectPath:
    from hil.capture.demonstrator import STAND_POSITION

    # The skills were learned from demonstrations picked up at the worker's stand; a start state far
    # from it is outside what they know. Roll out from there (with this trial's pick-up orientation),
    # then move the pick-up to the robot's stand exactly as a replay does: the installation part of
    # the learned path is untouched.
    worker = np.asarray(pickup, dtype=float).copy()
    worker[:3] = STAND_POSITION
    learned = rollout_path(policy.rollout(task, worker, seed=seed, sample=sample, strategy=strategy))
    return retarget_start(learned.held(), pickup)


def transit_clearance(
    path: ObjectPath, task: Task, params: Params, every: int = 2, scene: CeilingScene | None = None
) -> float:
    """Smallest tile-to-grid distance (m, negative = penetration) over ``path`` before ``lower``
    (kinematic: the tile box against the T-bar boxes, pybullet closest points; in ``scene`` if
    given, whose tile it moves, else in a scene of its own)."""
    if scene is None:
        with CeilingScene(task, params.execute.robot, None) as own:
            return transit_clearance(path, task, params, every, own)
    end = path.first("lower")
    poses = path.pose_world[: end if end is not None else len(path.t)][::every]
    p, c = scene.p, scene.client
    best = math.inf
    for pose in poses:
        scene.place_tile(pose)
        for cp in p.getClosestPoints(scene.tile, scene.grid, 0.05, physicsClientId=c):
            best = min(best, float(cp[8]))
    return best if math.isfinite(best) else 0.05


_CLEAR_PRIMITIVES = ("tilt", "insert", "level")
_PLACE_PRIMITIVES = ("lower", "release")


def final_approach(path: ObjectPath, height_m: float) -> ObjectPath:
    """Make the last ``height_m`` (m) of the descent onto the flanges a straight vertical move.

    Between the T-bar webs a 2x2 tile has ~2.3 mm of play per side, but a learned ``lower`` still
    drifts a few millimetres (and a fraction of a degree of yaw) on its way down to its own end pose,
    so a corner can meet a web's top edge and a stiff position-controlled arm then drives the tile
    down onto it (the tile tilts in the grasp, is forced through the web, and on release ends up
    wedged on it). As in any peg-in-hole insertion, the robot instead aligns first and then
    inserts: in ``lower``/``release``, where the tile is less than ``height_m`` above the path's
    final (release) pose, its horizontal position and orientation are those of that final pose;
    over the next ``height_m`` above it they blend in smoothly (smoothstep in height, held monotone
    in time), so the alignment happens above the webs. Only the path's own end pose is used (no
    target, no grid measurement); heights are unchanged. ``height_m`` <= 0 returns the path as is.
    """
    idx = np.flatnonzero(np.isin(path.primitive, _PLACE_PRIMITIVES))
    if height_m <= 0 or len(idx) == 0:
        return path
    pose = path.pose_world.copy()
    end = pose[-1]
    above = pose[idx, 2] - end[2]
    s = np.clip((2.0 * height_m - above) / height_m, 0.0, 1.0)
    w = np.maximum.accumulate(3 * s**2 - 2 * s**3)  # 0 at 2h above the end, 1 from h above it on
    pose[idx, :2] += w[:, None] * (end[:2] - pose[idx, :2])
    for j, wi in zip(idx, w, strict=True):
        if wi > 0:
            pose[j, 3:7] = slerp(pose[j, 3:7], end[3:7], np.array([wi]))[0]
    return ObjectPath(path.t, pose, path.primitive)


def clear_grid(
    path: ObjectPath,
    task: Task,
    params: Params,
    margin_m: float,
    rounds: int = 6,
    max_shift_m: float = 0.03,
    scene: CeilingScene | None = None,
) -> tuple[ObjectPath, dict[str, float]]:
    """Move the tile's path out of the T-bars where it passes closer than ``margin_m`` (m).

    A learned path is a few millimetres off a demonstrated one; where the grid leaves 1-3 cm of
    room that can be a touch that jams the tile or pulls the wrist into a bar. The robot knows the
    grid of its task, so during ``tilt``/``insert``/``level`` each waypoint closer than the margin is
    pushed along the contact normals by the missing distance (translation only), the push is
    smoothed along the path (Gaussian, 0.15 s) so the motion stays smooth, and that is repeated
    ``rounds`` times. ``lower``/``release`` (resting on the flanges is intended) are not checked;
    a push next to them fades out within 0.45 s into them.
    A path that would need a push of more than ``max_shift_m``, or that ends no clearer, is
    returned unchanged. Returns the path and ``{before_m, after_m, max_shift_m}`` (smallest
    clearance, largest push). The checks move the tile of ``scene`` if given (else of a scene of
    their own): put it back before simulating.
    """
    idx = np.flatnonzero(np.isin(path.primitive, _CLEAR_PRIMITIVES))
    if margin_m <= 0 or len(idx) == 0:
        return path, {"before_m": math.nan, "after_m": math.nan, "max_shift_m": 0.0}
    if scene is None:
        with CeilingScene(task, params.execute.robot, None) as own:
            return clear_grid(path, task, params, margin_m, rounds, max_shift_m, own)
    dt = float(np.median(np.diff(path.t)))
    sigma = max(1.0, 0.15 / dt)
    k = np.arange(-math.ceil(3 * sigma), math.ceil(3 * sigma) + 1)
    kernel = np.exp(-0.5 * (k / sigma) ** 2)
    kernel /= kernel.max()  # peak-preserving: a lone waypoint's push is kept in full
    pose = path.pose_world.copy()
    shift = np.zeros((len(path.t), 3))
    before = after = math.inf
    p, c = scene.p, scene.client

    def pushes() -> tuple[Array, float]:
        need = np.zeros((len(path.t), 3))
        worst = math.inf
        for i in idx:
            scene.place_tile(pose[i] + np.r_[shift[i], 0, 0, 0, 0])
            cps = p.getClosestPoints(scene.tile, scene.grid, margin_m, physicsClientId=c)
            if not cps:
                continue
            # The deepest point only (box-box pairs report several points of one touch).
            cp = min(cps, key=lambda q: q[8])
            worst = min(worst, float(cp[8]))
            n = np.asarray(cp[7], dtype=float)  # on the grid (B), pointing to the tile (A)
            need[i] = (margin_m - float(cp[8])) * n
        return need, worst

    for r in range(rounds + 1):
        need, worst = pushes()
        if r == 0:
            before = worst
        after = worst
        if r == rounds or not np.any(need):
            break
        # Spread each push over its neighbours (max over the kernel, so pushes never shrink).
        spread = np.zeros_like(need)
        for j, w in zip(k, kernel, strict=True):
            rolled = np.roll(need, j, axis=0)
            if j > 0:
                rolled[:j] = 0
            elif j < 0:
                rolled[j:] = 0
            bigger = np.linalg.norm(w * rolled, axis=1) > np.linalg.norm(spread, axis=1)
            spread[bigger] = w * rolled[bigger]
        shift += spread
        if np.max(np.linalg.norm(shift, axis=1)) > max_shift_m:
            break  # wedged: more than a small correction would be a different path
    if not after >= min(before, 0.0) or np.max(np.linalg.norm(shift, axis=1)) > max_shift_m:
        # Never hand on a path made worse, or moved further than a small correction.
        return path, {"before_m": before, "after_m": before, "max_shift_m": 0.0}
    out = path.pose_world.copy()
    out[:, :3] += shift
    info = {
        "before_m": before if math.isfinite(before) else margin_m,
        "after_m": after if math.isfinite(after) else margin_m,
        "max_shift_m": float(np.max(np.linalg.norm(shift, axis=1))),
    }
    return ObjectPath(path.t, out, path.primitive), info


def choose_strategy(policy: Any, task: Task, params: Params) -> dict[str, Any]:
    """Pick the demonstrated strategy to execute at ``task``: the most demonstrated one whose mean
    rollout (from the nominal pick-up) the robot can plan (IK on one branch, within the limits),
    whose tile clears the grid in transit and whose links stay 1 cm from it (kinematic checks);
    if none passes all three, the one with the largest smallest margin.

    Returns ``{strategy, strategies (demos per strategy), q_start, checks: [{strategy, plan,
    clearance_m, robot_clearance_m, q_start}]}`` (``q_start``: the chosen plan's start joints, from
    which every trial's IK starts).
    """
    counts = policy.strategies
    checks: list[dict[str, Any]] = []
    ep = params.execute
    pickup = stand_pose(ep, task)
    kin = _kinematics(params)
    with CeilingScene(task, ep.robot, None) as scene:
        for way in range(len(counts)):
            path = control_path(_policy_path(policy, task, pickup, ep.seed, way, sample=False), params)
            plan = plan_path(kin, path, ep, np.random.default_rng(ep.seed))
            clearance = transit_clearance(path, task, params, scene=scene)
            robot_clear = math.nan
            if plan.reason is None:
                robot_clear = scene.robot_grid_clearance(plan.q[:: max(1, len(plan.q) // 400)])[0]
            checks.append(
                {
                    "strategy": way,
                    "plan": plan.reason or "ok",
                    "clearance_m": clearance,
                    "robot_clearance_m": robot_clear,
                    # The start joints of this plan: trials of this strategy (a few mm and a latent
                    # sample away) start their IK from them, on the same branch and wrist turn.
                    "q_start": plan.q[0].tolist() if plan.reason is None else None,
                }
            )
            ok = plan.reason is None and clearance >= 0.0 and robot_clear >= _ROBOT_MARGIN_M
            if ok or len(counts) == 1:
                return {
                    "strategy": way,
                    "strategies": counts,
                    "checks": checks,
                    "q_start": checks[-1]["q_start"],
                }
    best = max(
        checks,
        key=lambda c: (
            c["plan"] == "ok",
            min(c["clearance_m"], (c["robot_clearance_m"] if c["plan"] == "ok" else -1.0) - _ROBOT_MARGIN_M),
            -c["strategy"],
        ),
    )
    return {"strategy": best["strategy"], "strategies": counts, "checks": checks, "q_start": best["q_start"]}


# The robot's own margin to the grid a strategy's mean path must keep (trials add their variation).
_ROBOT_MARGIN_M = 0.01


# ---------------------------------------------------------------------------------- entry points
def execute_run(
    params: Params,
    task: Task,
    make_path: Any,
    out: Path,
    *,
    trials: int | None = None,
    seed: int | None = None,
    render: bool = False,
    source: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run ``trials`` trials of one task and write ``out/execution.json``; returns the summary.

    ``make_path(pickup_pose, seed) -> ObjectPath`` supplies each trial's object path. The file holds
    the summary (success_rate, ci95, failures by reason, placement error), the task, the source and
    every per-trial record. It is written atomically (a failed run leaves the previous file).
    """
    ep = params.execute
    n = trials if trials is not None else ep.trials
    s = seed if seed is not None else ep.seed
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    specs = trial_specs(params, task, make_path, n, s, out / "frames" if render else None)
    records = run_trials(specs, ep.workers)
    if not render:  # (with render every trial has its frames already)
        key_frames(specs, records, out / "frames", ep.key_frames)
    summary = summarize(records)
    # The file holds what happened, not how long it took: the same inputs give the same bytes.
    # Wall times are run facts, returned here for the metrics file and MLflow.
    doc = {
        **{k: v for k, v in summary.items() if k not in RUN_FACTS},
        "task": task.as_dict(),
        "seed": s,
        "source": source or {},
        "records": [{k: v for k, v in asdict(r).items() if k not in RUN_FACTS} for r in records],
    }
    _write_json(out / EXECUTION_FILE, doc)
    summary["wall_s"] = time.perf_counter() - t0
    return summary


RUN_FACTS = frozenset({"wall_s", "wall_s_per_trial"})  # timings: in the metrics file, not execution.json


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(doc, indent=2, default=_json_default))


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def run_execute(
    params: Params,
    models: Path,
    out: Path,
    *,
    metrics: Path | None = None,
    replay_fallback: bool = True,
) -> dict[str, Any]:
    """The DVC stage: Table-3 equivalent over ``execute.datasets`` x ``execute.locations``.

    For each dataset, the policy in ``models/<name>/`` is executed ``execute.trials`` times at each
    location; ``out/<name>/<location>/execution.json`` holds the trials and ``metrics`` (default
    ``data/metrics/execution.json``) the table with the paper's numbers beside ours. A dataset
    without a model is replayed from a clean simulated demonstration when ``replay_fallback`` (and
    marked ``source: replay``), else it is an error.
    """
    from hil import paths

    ep = params.execute
    metrics = metrics or paths.metrics_dir() / "execution.json"
    table: dict[str, Any] = {}
    for name in ep.datasets:
        model_dir = Path(models) / name
        has_model = (model_dir / "policy.json").exists()
        if not has_model and not replay_fallback:
            raise FileNotFoundError(f"execute.datasets: no trained model for {name} at {model_dir}")
        make_for = policy_source(model_dir, params) if has_model else None
        table[name] = {}
        for loc_name, loc in ep.locations.items():
            task = Task(location=tuple(loc), tile=ep.tile)  # type: ignore[arg-type]
            if make_for is not None:
                make = make_for(task)
                source = {"kind": "policy", "model": str(model_dir), "strategy": make.strategy}
            else:
                make, source = replay_source(params, task, "sim"), {"kind": "replay", "demo": "sim"}
            summary = execute_run(params, task, make, Path(out) / name / loc_name, source=source)
            paper = PAPER_TABLE3.get(name, {}).get(loc_name)
            table[name][loc_name] = {
                "success_rate": summary["success_rate"],
                "ci95": summary["ci95"],
                "trials": summary["trials"],
                "failures": summary["failures"],
                "placement_error_m": summary["placement_error_m"],
                "redrawn": summary["redrawn"],
                "wall_s_per_trial": summary["wall_s_per_trial"],
                "source": source["kind"],
                "strategy": (source.get("strategy") or {}).get("strategy"),
                "strategies": (source.get("strategy") or {}).get("strategies"),
                "paper_success_rate": paper,
                "paper_trials": PAPER_TRIALS if paper is not None else None,
            }
    metrics.parent.mkdir(parents=True, exist_ok=True)
    _write_json(metrics, {"table3": table})
    return {"table3": table, "metrics": str(metrics)}


def replay_admissible(
    demo_world_poses: Array, task: Task, params: Params | None = None, check_collisions: bool = True
) -> bool:
    """Whether the robot can execute this (transformed) demonstration at ``task``.

    ``demo_world_poses (n, 7)`` is the tile path in the world (tile held: no ``approach`` samples).
    Admissible = every pose has an IK solution within the joint limits on one continuous branch
    (from the robot's approach from below to its retract) and, with ``check_collisions``, no robot
    link penetrates the task's T-bar grid at any waypoint (kinematic check, no physics). About
    0.05-0.2 s per resampled demonstration.
    """
    params = params or Params()
    poses = np.asarray(demo_world_poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 7 or len(poses) < 2:
        raise ValueError(f"demo_world_poses must be (n >= 2, 7), got {poses.shape}")
    n = len(poses)
    path = ObjectPath(np.arange(n) / params.execute.control_rate_hz, poses, np.full(n, "transport"))
    plan = plan_path(_kinematics(params), path, params.execute)
    if plan.reason is not None:
        return False
    if not check_collisions:
        return True
    with CeilingScene(task, params.execute.robot, None) as scene:
        clearance, _ = scene.robot_grid_clearance(plan.q)
    return clearance >= 0.0
