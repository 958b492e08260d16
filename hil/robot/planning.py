"""Planning: an object path -> a time-parameterised KR120 joint trajectory on one IK branch.

Frames and units: world frame (z up), metres, radians, seconds. TCP poses are homogeneous
transforms ``(n, 4, 4)`` (the TCP frame = the tile frame, tool z up); joint trajectories are
``q (m, nq)`` rad at ``t (m,)`` s. The robot comes up to the tile from below (``execute.approach_m``
in ``execute.approach_s``), follows the object path and retracts down the same way.

IK is solved by :class:`hil.robot.kinematics.Kinematics` (one per robot description and process,
:func:`cached_kinematics`), warm started along the path. Large joint steps are refined with
interpolated TCP poses (a fast wrist swing becomes a continuous motion, a branch switch stays a
jump); a path a joint limit blocks, or one that still jumps between branches (through the wrist
singularity A4 and A6 may swing any way), is retried from the other joint solutions of its start
pose.
Failure reasons are the exact strings of :mod:`hil.robot.outcome`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.config import ExecuteParams, RobotParams
from hil.geometry import Array, matrix_to_quat, pose_to_matrix, quat_to_matrix, slerp
from hil.robot.kinematics import joint_gap
from hil.robot.object_path import ObjectPath
from hil.robot.outcome import JOINT_LIMIT, UNREACHABLE

_REFINE_ROUNDS = 3
_MAX_FAILURES = 5  # a plan stops at this many failed waypoints (it fails either way)
_MAX_STARTS = 6  # other start configurations tried when a joint limit blocks the path
_MAX_SUBSTEPS = 32

# One kinematic model per worker process: loading the URDF costs more than a trial's IK.
_KIN_CACHE: dict[str, Any] = {}


def cached_kinematics(robot: RobotParams) -> Any:
    """The :class:`hil.robot.kinematics.Kinematics` of ``robot``, built once per process."""
    from hil.robot.kinematics import Kinematics

    key = robot.model_dump_json()
    if key not in _KIN_CACHE:
        _KIN_CACHE[key] = Kinematics.from_params(robot)
    return _KIN_CACHE[key]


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


class _Solved(NamedTuple):
    """An IK solution ``traj`` along TCP poses ``T (m, 4, 4)`` at ``t (m,)``; ``key (m,)`` maps each
    waypoint to its index in the TCP path it was refined from (-1 for inserted waypoints)."""

    traj: Any
    T: Array
    t: Array
    key: NDArray[np.int64]


def plan_path(
    kin: Any,
    path: ObjectPath,
    ep: ExecuteParams,
    rng: np.random.Generator | None = None,
    q_start: ArrayLike | None = None,
) -> Plan:
    """IK along approach (from below) + object path + retract (down); time-parameterised.

    ``kin`` is a :class:`hil.robot.kinematics.Kinematics`. Failed waypoints are diagnosed: if the same
    pose is solvable with the joint limits lifted, the reason is ``joint_limit``, else ``unreachable``;
    a branch jump (no continuous motion on one branch) is ``unreachable`` too. ``q_start``: joints
    to start the IK from (e.g. those of a nearby path already planned), instead of the solution
    closest to the nominal seed; if the path fails from there it is planned afresh.
    """
    robot = ep.robot
    T_all, t_all, n_app = _tcp_waypoints(path, ep)
    grasp = n_app - 1
    lower = path.first("lower")
    transit_end = grasp + (lower if lower is not None else len(path.t) - 1)
    release = grasp + len(path.t) - 1

    sol = _solve(kin, T_all, t_all, None if q_start is None else np.asarray(q_start, dtype=float), robot, rng)
    if sol.traj.failed and q_start is not None:
        sol = _solve(kin, T_all, t_all, None, robot, rng)  # the hint did not carry over: start afresh
    sol, blocked = _around_limits(kin, sol, robot, rng)
    sol = _around_jumps(kin, sol, robot, rng)
    traj, key = sol.traj, sol.key
    grasp, transit_end, release = (int(np.flatnonzero(key == k)[0]) for k in (grasp, transit_end, release))
    plan = Plan(
        q=traj.q,
        t=sol.t,
        grasp=grasp,
        transit_end=transit_end,
        release=release,
        jumps=len(traj.jumps),
        limit_hits=len(traj.limit_hits),
        singular=len(traj.singular),
        ik_residual_max=float(np.max(traj.residual)),
    )
    if traj.failed:
        return _mark_failed(plan, sol, path, n_app, blocked)
    if traj.jumps:
        plan.reason = UNREACHABLE
        plan.failed_at = int(traj.jumps[0])
        plan.detail = f"branch jump at {len(traj.jumps)} waypoints (first t={sol.t[traj.jumps[0]]:.2f} s)"
        return plan
    plan.t, plan.stretched = kin.time_parameterize(traj.q, sol.t, robot.velocity_scale)
    return plan


_BRANCH_STARTS = 48  # fixed-seed uniform IK starts that look for a start pose's other joint solutions
_SAME_BRANCH_RAD = 1e-2  # two solutions this close (every joint, turns wrapped) are one branch


def start_branches(
    kin: Any, path: ObjectPath, ep: ExecuteParams, q_known: ArrayLike | None = None
) -> list[Array]:
    """The joint solutions ``(nq,)`` of the TCP pose ``path``'s plan starts at (the approach from
    below the pick-up) on other IK branches than ``q_known``'s (default: the solution nearest the
    nominal seed, the branch a plan without a start takes): elbow up or down, the wrist flipped.

    A 6R arm with a spherical wrist reaches most poses on up to eight branches; which one the links
    keep off the scene with is a matter of the task (near the pick-up stand, the nominal elbow-down
    branch can bring links 3-5 into it where the elbow-up one does not). Found by IK from
    ``_BRANCH_STARTS`` fixed-seed uniform starts within the limits; a solution counts once per
    branch (joints turned by 360 deg are the same branch: the planner tries those itself). Sorted
    nearest the nominal seed first; deterministic.
    """
    T0 = _tcp_waypoints(path, ep)[0][0]
    tol = ep.robot.ik_tolerance_m
    if q_known is None:
        q_known = kin.ik_global(T0, tol=tol).q
    rng = np.random.default_rng(0)
    found = [np.asarray(q_known, dtype=float)]
    for _ in range(_BRANCH_STARTS):
        r = kin.ik(T0, rng.uniform(kin.lower, kin.upper), tol=tol, restarts=0, max_iter=80)
        if (
            r.success
            and kin.within_limits(r.q)
            and all(np.abs(joint_gap(r.q, q)).max() > _SAME_BRANCH_RAD for q in found)
        ):
            found.append(np.asarray(r.q, dtype=float))
    return sorted(found[1:], key=kin.branch_distance)


def _tcp_waypoints(path: ObjectPath, ep: ExecuteParams) -> tuple[Array, Array, int]:
    """The TCP path ``(m, 4, 4)`` and its times ``(m,)`` s: the approach from ``execute.approach_m``
    below the pick-up, the object path, the retract as far down; plus the approach's sample count."""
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
    return T_all, t_all, n_app


def _linear_tcp(T_from: Array, dz: float, n: int) -> Array:
    """``n`` TCP poses ``(n, 4, 4)`` moving ``dz`` m along world z from ``T_from``."""
    out = np.repeat(T_from[None], n, axis=0)
    out[:, 2, 3] += np.linspace(0.0, dz, n)
    return out


def _solve(
    kin: Any, T: Array, t: Array, q_start: Array | None, robot: RobotParams, rng: np.random.Generator | None
) -> _Solved:
    """IK along the TCP poses ``T (m, 4, 4)`` from ``q_start`` (None: the seed's closest solution),
    with up to ``_REFINE_ROUNDS`` refinements of the large joint steps."""
    max_jump = math.radians(robot.max_jump_deg)
    key = np.arange(len(T))
    traj = kin.ik_path(
        T, q_start, tol=robot.ik_tolerance_m, max_jump_rad=max_jump, rng=rng, max_failures=_MAX_FAILURES
    )
    # A large joint step between two waypoints is either a fast swing (near the wrist
    # singularity A4 and A6 turn against each other while the tool barely moves) or a branch
    # switch. Put interpolated tool poses into the step and solve again: a swing becomes a
    # continuous motion (re-timed within the velocity limits by plan_path), a switch stays a jump.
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
    return _Solved(traj, T, t, key)


def _around_limits(
    kin: Any, sol: _Solved, robot: RobotParams, rng: np.random.Generator | None
) -> tuple[_Solved, bool]:
    """``sol``, or a better solution from another start configuration when a joint limit is what
    failed; plus whether a limit (not the reach) blocks the returned solution.

    Near the wrist singularity A4 and A6 may have to turn through most of a circle; from one start
    configuration that runs into a limit, from another with the same start pose (the wrist flipped,
    or a joint turned by 360 deg) it may not: try those. Each retry solves along the waypoints of
    the solution it would replace.
    """
    blocked = bool(sol.traj.failed) and _limit_blocks(kin, sol.T, sol.traj, robot, rng)
    if not blocked:
        return sol, blocked
    first = sol
    for q0 in _turned_starts(kin, sol.traj.q[0], robot.wrist_joint)[:_MAX_STARTS]:
        alt = _solve_again(kin, sol, q0, robot, rng)
        if len(alt.traj.failed) < len(sol.traj.failed):
            sol = alt
        if not sol.traj.failed:
            break
    if sol.traj.failed and sol is not first:
        blocked = _limit_blocks(kin, sol.T, sol.traj, robot, rng)
    return sol, blocked


def _around_jumps(kin: Any, sol: _Solved, robot: RobotParams, rng: np.random.Generator | None) -> _Solved:
    """``sol``, or a solution without its branch jumps from another start configuration.

    A path through the wrist singularity (A5 = 0) leaves A4 and A6 free to share the turn in any
    way, so the IK may swing them by more than ``robot.max_jump_deg`` in one step, which no
    refinement turns into a continuous motion. With the wrist flipped (or a joint turned by 360 deg)
    the same start pose may keep clear of it: try those, keep the first without a jump (or a failed
    waypoint)."""
    if sol.traj.failed or not sol.traj.jumps:
        return sol
    for q0 in _turned_starts(kin, sol.traj.q[0], robot.wrist_joint)[:_MAX_STARTS]:
        alt = _solve_again(kin, sol, q0, robot, rng)
        if not alt.traj.failed and not alt.traj.jumps:
            return alt
    return sol


def _solve_again(
    kin: Any, sol: _Solved, q0: Array, robot: RobotParams, rng: np.random.Generator | None
) -> _Solved:
    """IK along ``sol``'s waypoints from ``q0``: its ``key`` still maps to the original TCP path
    (waypoints the refinement inserts, here or in ``sol``, are -1)."""
    alt = _solve(kin, sol.T, sol.t, q0, robot, rng)
    key = np.where(alt.key >= 0, sol.key[np.maximum(alt.key, 0)], -1)
    return alt._replace(key=key)


def _mark_failed(plan: Plan, sol: _Solved, path: ObjectPath, n_app: int, blocked: bool) -> Plan:
    """``plan`` marked ``joint_limit`` (``blocked``) or ``unreachable`` at the first failed waypoint
    of ``sol``, with where along the motion that is."""
    traj, key = sol.traj, sol.key
    i = traj.failed[0]
    plan.reason = JOINT_LIMIT if blocked else UNREACHABLE
    plan.failed_at = int(i)
    k = int(key[: i + 1][key[: i + 1] >= 0][-1]) - (n_app - 1)  # index into the object path
    where = "approach" if i < plan.grasp else ("retract" if i > plan.release else str(path.primitive[k]))
    count = f"{len(traj.failed)}" if len(traj.failed) < _MAX_FAILURES else f">= {_MAX_FAILURES}"
    plan.detail = f"{count} waypoints without IK solution, first at {where} (t={sol.t[i]:.2f} s)"
    return plan


def _limit_blocks(kin: Any, T: Array, traj: Any, robot: RobotParams, rng: np.random.Generator | None) -> bool:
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
