"""Forward and inverse kinematics of a serial arm with Pinocchio (robot-agnostic, URDF driven).

Frames and units: metres, radians. The world frame is the room's (z up). The robot's Pinocchio model
is expressed in its URDF root (``base_link`` for the KR120); ``T_world_base`` places that root in
the world (``RobotParams.base`` + ``base_yaw_deg``). The *TCP* is the tool frame
(``RobotParams.tool_frame``, ``tool0`` for the KR120: z out of the flange) moved ``tcp_offset_m``
along its own z: it is the point where the tool holds the tile's centre, with TCP axes = tile axes.

Joint vectors are ``(nq,)`` (``(6,)`` for the KR120), joint trajectories ``(n, nq)``; poses are
``(7,)`` ``(x, y, z, qx, qy, qz, qw)`` (scalar-last) or ``(4, 4)`` transforms ``T_world_tcp``.

IK is damped least squares on the SE(3) log error in the TCP frame (Pinocchio's ``log6`` and its
Jacobian ``Jlog6``). Joint limits are handled by an active set: joints a step would push past a
limit are pinned there and the step is re-solved with the remaining joints, so the solve keeps moving
instead of stalling against a clip. A solve that does not converge restarts from perturbed seeds
(``numpy.random.Generator``, seeded). Nothing fails silently: every solve returns
``(q, success, residual)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from numpy.typing import NDArray

from hil.geometry import Array, make_transform, pose_to_matrix, rot_z, se3_inv

if TYPE_CHECKING:
    from hil.config import RobotParams

TCP_FRAME = "hil_tcp"


@dataclass(frozen=True)
class IKResult:
    """One IK solve: joints ``q (nq,)``, whether it converged, and the final error.

    ``residual`` is the norm of the 6-vector log error (m and rad mixed, as Pinocchio's log6);
    ``pos_err`` (m) and ``rot_err`` (rad) are its parts. ``at_limit`` lists joints pinned at a limit.
    """

    q: Array
    success: bool
    residual: float
    pos_err: float
    rot_err: float
    iterations: int
    restarts: int
    at_limit: tuple[int, ...] = ()


@dataclass
class JointTrajectory:
    """IK of a TCP path: ``q (n, nq)`` rad, per-waypoint ``success``/``residual`` ``(n,)``.

    ``jumps`` are waypoint indices where a joint moved more than the jump threshold from the previous
    waypoint (a branch switch); ``limit_hits`` where a joint is within the limit margin;
    ``singular`` where the wrist is near its singularity (|A5| small). ``failed`` are waypoints
    without an IK solution. Nothing is hidden: callers decide what is fatal.
    """

    q: Array
    success: NDArray[np.bool_]
    residual: Array
    jumps: list[int] = field(default_factory=list)
    limit_hits: list[int] = field(default_factory=list)
    singular: list[int] = field(default_factory=list)

    @property
    def failed(self) -> list[int]:
        return [int(i) for i in np.flatnonzero(~self.success)]

    @property
    def ok(self) -> bool:
        """Every waypoint solved, no branch jump."""
        return bool(self.success.all()) and not self.jumps


def base_transform(robot: RobotParams) -> Array:
    """World transform ``(4, 4)`` of the arm's base: ``robot.base``, turned ``robot.base_yaw_deg``."""
    return make_transform(rot_z(math.radians(robot.base_yaw_deg)), robot.base)


class Kinematics:
    """A Pinocchio model of the arm placed in the world, with a TCP frame; FK and IK.

    Build from :class:`hil.config.RobotParams` via :meth:`from_params`. The model and its workspace
    (``data``) are separate, as in Pinocchio's own examples; one instance is not thread-safe.
    """

    def __init__(
        self,
        urdf: str | Path,
        T_world_base: Array,
        tool_frame: str = "tool0",
        tcp_offset_m: float = 0.0,
        seed: Array | None = None,
        wrist_joint: int | None = 4,
        wrist_singular_rad: float = math.radians(2.0),
        limit_margin_rad: float = math.radians(1.0),
    ) -> None:
        import pinocchio as pin

        self._pin = pin
        urdf = Path(urdf)
        if not urdf.is_file():
            raise FileNotFoundError(f"robot URDF not found: {urdf}")
        self.urdf = urdf
        self.model = pin.buildModelFromUrdf(str(urdf))
        if not self.model.existFrame(tool_frame):
            names = [f.name for f in self.model.frames]
            raise ValueError(
                f"robot.tool_frame: {tool_frame!r} is not a frame of {urdf.name}; frames: {names}"
            )
        tool_id = self.model.getFrameId(tool_frame)
        tool = self.model.frames[tool_id]
        # The TCP is a frame of the model, so FK and Jacobians come straight from Pinocchio.
        placement = tool.placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, tcp_offset_m]))
        self.tcp_id = self.model.addFrame(
            pin.Frame(TCP_FRAME, tool.parentJoint, tool_id, placement, pin.FrameType.OP_FRAME)
        )
        self.tool_frame = tool_frame
        self.tcp_offset_m = float(tcp_offset_m)
        self.data = self.model.createData()
        self.nq = int(self.model.nq)
        self.lower = np.asarray(self.model.lowerPositionLimit, dtype=float).copy()
        self.upper = np.asarray(self.model.upperPositionLimit, dtype=float).copy()
        self.vmax = np.asarray(self.model.velocityLimit, dtype=float).copy()
        self.joint_names = [str(n) for n in self.model.names[1:]]
        self.T_world_base = np.asarray(T_world_base, dtype=float)
        self.T_base_world = se3_inv(self.T_world_base)
        self.seed = np.zeros(self.nq) if seed is None else np.asarray(seed, dtype=float).copy()
        if self.seed.shape != (self.nq,):
            raise ValueError(f"robot.seed_deg: need {self.nq} joint values, got {self.seed.shape}")
        self.wrist_joint = wrist_joint
        self.wrist_singular_rad = float(wrist_singular_rad)
        self.limit_margin_rad = float(limit_margin_rad)
        from scipy.linalg import lapack

        self._dgesv = lapack.dgesv
        self._azimuth: tuple[float, float] | None = None  # (sign, offset) of the base joint's azimuth

    @classmethod
    def from_params(cls, robot: RobotParams) -> Kinematics:
        """The arm described by ``robot`` (URDF default: the shipped KR120)."""
        return cls(
            robot.urdf_path,
            base_transform(robot),
            tool_frame=robot.tool_frame,
            tcp_offset_m=robot.tcp_offset_m,
            seed=np.radians(np.asarray(robot.seed_deg, dtype=float)),
            wrist_joint=robot.wrist_joint,
            wrist_singular_rad=math.radians(robot.wrist_singular_deg),
            limit_margin_rad=math.radians(robot.limit_margin_deg),
        )

    # ------------------------------------------------------------------ forward kinematics
    def fk(self, q: Array, frame: str | None = None) -> Array:
        """World transform ``(4, 4)`` of the TCP (or of URDF ``frame``) at joints ``q (nq,)``."""
        pin = self._pin
        fid = self.tcp_id if frame is None else self.model.getFrameId(frame)
        pin.forwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        M = pin.updateFramePlacement(self.model, self.data, fid)
        return cast(Array, self.T_world_base @ M.homogeneous)  # pinocchio is untyped

    def within_limits(self, q: Array, tol: float = 1e-9) -> bool:
        """Whether ``q (nq,)`` lies within the URDF position limits."""
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))

    # ------------------------------------------------------------------ inverse kinematics
    def ik(
        self,
        T_world_tcp: Array,
        q_seed: Array | None = None,
        *,
        tol: float = 1e-5,
        max_iter: int = 60,
        restarts: int = 4,
        damping: float = 1e-8,
        respect_limits: bool = True,
        rng: np.random.Generator | None = None,
        wide: bool = True,
    ) -> IKResult:
        """Joints that put the TCP at ``T_world_tcp`` (``(4, 4)`` or a ``(7,)`` pose), world frame.

        Converged means position error <= ``tol`` m and rotation error <= ``tol`` rad. Starts from
        ``q_seed`` (default: the nominal seed); when stuck, restarts from the seed perturbed by
        N(0, 0.3 rad) using ``rng`` (default: a fixed-seed generator, so results are reproducible).
        With ``restarts`` and ``wide``, when those fail too, it starts once more from the seed with
        the base joint turned to face the target (:meth:`_aimed_seeds`: a solve whose base joint ran into its limit
        on the way round then gets there from the right side), then from ``restarts`` seeds drawn
        uniformly within the limits (fixed-seed, as TRAC-IK restarts): any branch that reaches the
        pose is better than none, and a path planner sees a branch change as a jump.
        """
        T = np.asarray(T_world_tcp, dtype=float)
        if T.shape == (7,):
            T = pose_to_matrix(T)
        target = self._pin.SE3(self.T_base_world @ T)
        q0 = self.seed if q_seed is None else np.asarray(q_seed, dtype=float)
        best: IKResult | None = None
        for attempt in range(restarts + 1):
            if attempt == 0:
                start = q0
            else:
                rng = rng if rng is not None else np.random.default_rng(attempt)
                start = q0 + rng.normal(0.0, 0.3 * attempt, self.nq)
            if respect_limits:
                start = np.clip(start, self.lower, self.upper)
            res = self._dls(target, start, tol, max_iter, damping, respect_limits, attempt)
            if res.success:
                return res
            if best is None or res.residual < best.residual:
                best = res
        assert best is not None
        if not (restarts and wide):
            return best
        # Then the seed turned to face the target, then seeds drawn across the joint ranges.
        across = np.random.default_rng([restarts, 1])
        starts = [
            *self._aimed_seeds(target, q0),
            *(across.uniform(self.lower, self.upper) for _ in range(restarts)),
        ]
        for attempt, start in enumerate(starts, restarts + 1):
            res = self._dls(target, start, tol, max_iter, damping, respect_limits, attempt)
            if res.success:
                return res
            if res.residual < best.residual:
                best = res
        return best

    def _aimed_seeds(self, target: Any, q0: Array) -> list[Array]:
        """``q0`` with the base joint turned so the TCP faces the target's azimuth about the base
        axis, once per turn of the joint's range that holds that angle (nearest ``q0`` first)."""
        if self._azimuth is None:
            turned = self.seed.copy()
            turned[0] += 0.1
            here, there = ((self.T_base_world @ self.fk(q))[:3, 3] for q in (self.seed, turned))
            az = math.atan2(here[1], here[0])
            sign = 1.0 if _wrap(math.atan2(there[1], there[0]) - az) > 0 else -1.0
            self._azimuth = (sign, az - sign * float(self.seed[0]))
        sign, offset = self._azimuth
        p = np.asarray(target.translation, dtype=float)
        aim = _wrap(sign * (math.atan2(p[1], p[0]) - offset))
        turns = [aim + k * 2 * math.pi for k in (-1, 0, 1)]
        angles = [a for a in turns if self.lower[0] <= a <= self.upper[0]]
        out = []
        for a in sorted(angles, key=lambda a: abs(a - float(q0[0]))):
            q = np.asarray(q0, dtype=float).copy()
            q[0] = a
            out.append(q)
        return out

    def ik_global(
        self,
        T_world_tcp: Array,
        *,
        tol: float = 1e-5,
        starts: int = 16,
        rng: np.random.Generator | None = None,
    ) -> IKResult:
        """IK without a good seed: the nominal seed first, then uniform random seeds within the limits.

        Of all converged solutions, returns the one closest to the nominal seed (joint-space distance,
        wrist joints wrapped), which keeps the nominal branch (elbow-down for ceiling work) whenever
        it can reach the pose. Used for the first waypoint of a path; ``rng`` default is seeded.
        """
        rng = rng if rng is not None else np.random.default_rng(0)
        first = self.ik(T_world_tcp, self.seed, tol=tol, restarts=0, max_iter=80)
        best, best_d = (first, self.branch_distance(first.q)) if first.success else (first, math.inf)
        for _ in range(starts):
            r = self.ik(T_world_tcp, rng.uniform(self.lower, self.upper), tol=tol, restarts=0, max_iter=80)
            if r.success:
                d = self.branch_distance(r.q)
                if d < best_d:
                    best, best_d = r, d
        return best

    def branch_distance(self, q: Array) -> float:
        """How far ``q (nq,)`` is from the nominal seed's branch: the summed joint differences (rad),
        full turns wrapped."""
        return float(np.sum(np.abs(joint_gap(q, self.seed))))

    def _dls(
        self,
        target: Any,
        q: Array,
        tol: float,
        max_iter: int,
        damping: float,
        respect_limits: bool,
        restarts: int,
    ) -> IKResult:
        # This loop is the IK hot path: LAPACK directly and scalar maths, since numpy's per-call
        # overhead (not Pinocchio) dominates a 6x6 solve.
        pin, model, data, fid = self._pin, self.model, self.data, self.tcp_id
        dgesv = self._dgesv
        q = q.copy()
        err = np.zeros(6)
        tol2 = tol * tol
        mid, half = 0.5 * (self.upper + self.lower), 0.5 * (self.upper - self.lower)
        for it in range(max_iter + 1):
            pin.computeJointJacobians(model, data, q)
            M = pin.updateFramePlacement(model, data, fid)
            dM = M.actInv(target)
            err = pin.log6(dM).vector
            ep, er = err[:3], err[3:]
            pe2, re2 = float(ep @ ep), float(er @ er)
            if pe2 <= tol2 and re2 <= tol2:
                return self._result(q, err, True, it, restarts)
            if it == max_iter:
                break
            # Error Jacobian d(log6(M^-1 T))/dq = -Jlog6(dM^-1) J_local; Newton step on it.
            J = pin.Jlog6(dM.inverse()) @ pin.getFrameJacobian(model, data, fid, pin.LOCAL)
            # Levenberg-Marquardt-style damping grows with the error: big steps near the answer only.
            lam = damping + 1e-3 * (pe2 + re2)
            A = J @ J.T
            A.flat[::7] += lam
            dq = J.T @ dgesv(A, err)[2]
            step2 = float(dq @ dq)
            if step2 > 0.25:  # long steps far from the answer leave the branch: cap them at 0.5 rad
                dq *= 0.5 / math.sqrt(step2)
            qn = q + dq
            if respect_limits and (np.abs(qn - mid) > half).any():
                qn = q + self._limit_aware(q, dq, J, err, lam)
                qn = np.clip(qn, self.lower, self.upper)
            q = qn
        return self._result(q, err, False, max_iter, restarts)

    def _result(self, q: Array, err: Array, ok: bool, it: int, restarts: int) -> IKResult:
        # (the norms as numpy's, sqrt of the dot: scalar maths for speed on this hot path)
        ep, er = err[:3], err[3:]
        pe, re = math.sqrt(float(ep @ ep)), math.sqrt(float(er @ er))
        return IKResult(q, ok, math.sqrt(float(err @ err)), pe, re, it, restarts, self._limit_set(q))

    def _limit_aware(self, q: Array, dq: Array, J: Array, err: Array, lam: float) -> Array:
        """Pin joints that ``dq`` pushes past a limit and re-solve the step with the free joints."""
        pinned = np.zeros(self.nq, dtype=bool)
        for _ in range(self.nq):
            q_new = q + dq
            over = (q_new > self.upper) | (q_new < self.lower)
            if not np.any(over & ~pinned):
                break
            pinned |= over
            fixed = np.where(pinned, np.clip(q_new, self.lower, self.upper) - q, 0.0)
            free = ~pinned
            if not np.any(free):
                dq = fixed
                break
            Jf = J[:, free]
            r = err - J @ fixed  # what the free joints still have to correct
            dq = fixed.copy()
            dq[free] = Jf.T @ np.linalg.solve(Jf @ Jf.T + lam * np.eye(6), r)
            step = float(np.max(np.abs(dq[free])))
            if step > 0.5:
                dq[free] *= 0.5 / step
        return dq

    def _limit_set(self, q: Array) -> tuple[int, ...]:
        m = self.limit_margin_rad
        near = (q <= self.lower + m) | (q >= self.upper - m)
        return tuple(np.flatnonzero(near).tolist()) if near.any() else ()

    # ------------------------------------------------------------------ trajectories
    def ik_path(
        self,
        T_world_tcp: Array,
        q_start: Array | None = None,
        *,
        tol: float = 1e-5,
        max_jump_rad: float = math.radians(15.0),
        respect_limits: bool = True,
        rng: np.random.Generator | None = None,
        max_failures: int | None = None,
        keep: JointTrajectory | None = None,
        keep_n: int = 0,
    ) -> JointTrajectory:
        """IK along a TCP path ``(n, 4, 4)`` (or poses ``(n, 7)``), warm-started waypoint to waypoint.

        ``max_failures``: stop solving after that many failed waypoints (the rest are reported
        failed, unsolved); a planner that only needs to know that and where a path fails saves the
        retries of every later waypoint. ``keep``/``keep_n``: the first ``keep_n`` waypoints are the
        same poses as in an earlier solve ``keep``; its solutions are reused, not solved again.

        The first waypoint is seeded with ``q_start`` (default: :meth:`ik_global`, the solution closest
        to the nominal elbow-down seed); every later one with the previous solution, which keeps the
        branch. A failed waypoint keeps the
        previous joints (and is reported), so one bad sample does not derail the rest of the path.
        """
        T = np.asarray(T_world_tcp, dtype=float)
        if T.ndim == 2 and T.shape[1] == 7:
            T = pose_to_matrix(T)
        n = T.shape[0]
        q = np.zeros((n, self.nq))
        success = np.zeros(n, dtype=bool)
        residual = np.zeros(n)
        prev = self.seed if q_start is None else np.asarray(q_start, dtype=float)
        jumps: list[int] = []
        n_failed = 0
        for i in range(n):
            if keep is not None and i < keep_n:
                q[i], success[i], residual[i] = keep.q[i], keep.success[i], keep.residual[i]
            elif max_failures is not None and n_failed >= max_failures:
                q[i], residual[i] = prev, math.inf
                continue
            else:
                r = self._solve_waypoint(
                    T[i],
                    prev,
                    first=i == 0,
                    seeded=q_start is not None,
                    tol=tol,
                    respect_limits=respect_limits,
                    rng=rng,
                )
                q[i], success[i], residual[i] = r.q, r.success, r.residual
            n_failed += not success[i]
            if i and success[i] and (np.abs(q[i] - prev) > max_jump_rad).any():
                jumps.append(i)
            if success[i]:
                prev = q[i]
        limit_hits, singular = self._path_flags(q)
        return JointTrajectory(q, success, residual, jumps=jumps, limit_hits=limit_hits, singular=singular)

    def _solve_waypoint(
        self,
        T: Array,
        prev: Array,
        *,
        first: bool,
        seeded: bool,
        tol: float,
        respect_limits: bool,
        rng: np.random.Generator | None,
    ) -> IKResult:
        """IK of one waypoint ``T (4, 4)`` of :meth:`ik_path`, warm-started at ``prev (nq,)``. The
        ``first`` waypoint, unless ``seeded`` (a given start), gets :meth:`ik_global`; a later one
        that fails is retried with more iterations and a few restarts."""
        # Warm starts need no restarts; a restart from a random seed could switch branch.
        if first and not seeded and respect_limits:
            r = self.ik_global(T, tol=tol, rng=rng)
        else:
            r = self.ik(T, prev, tol=tol, restarts=4 if first else 0, respect_limits=respect_limits, rng=rng)
        if not r.success and not first:  # near the previous joints only: another branch would jump
            r = self.ik(
                T, prev, tol=tol, max_iter=200, restarts=2, respect_limits=respect_limits, rng=rng, wide=False
            )
        return r

    def _path_flags(self, q: Array) -> tuple[list[int], list[int]]:
        """Waypoints of ``q (n, nq)`` with a joint within the limit margin, and those near the wrist
        singularity (none without a ``wrist_joint``)."""
        m = self.limit_margin_rad
        near = np.any((q <= self.lower + m) | (q >= self.upper - m), axis=1)
        singular: list[int] = []
        if self.wrist_joint is not None:
            singular = [
                int(i) for i in np.flatnonzero(np.abs(q[:, self.wrist_joint]) < self.wrist_singular_rad)
            ]
        return [int(i) for i in np.flatnonzero(near)], singular

    def time_parameterize(self, q: Array, t: Array, velocity_scale: float = 0.9) -> tuple[Array, int]:
        """Re-time ``q (n, nq)`` sampled at ``t (n,)`` s so no joint exceeds ``velocity_scale * vmax``.

        Each segment keeps its original duration unless a joint would be too fast, in which case that
        segment alone is stretched. Returns the new times ``(n,)`` (starting at ``t[0]``) and the
        number of stretched segments.
        """
        q = np.asarray(q, dtype=float)
        t = np.asarray(t, dtype=float)
        if q.shape[0] != t.shape[0]:
            raise ValueError(f"q has {q.shape[0]} waypoints but t has {t.shape[0]}")
        if q.shape[0] < 2:
            return t.copy(), 0
        dt = np.diff(t)
        need = np.max(np.abs(np.diff(q, axis=0)) / (velocity_scale * self.vmax), axis=1)
        stretched = need > dt
        dt_new = np.maximum(dt, need)
        return np.concatenate([[t[0]], t[0] + np.cumsum(dt_new)]), int(stretched.sum())


def joint_gap(a: Array, b: Array) -> Array:
    """Joint differences ``a - b`` ``(nq,)`` rad, each wrapped to (-pi, pi]: how far two
    configurations are apart on the same branch, full turns ignored."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    return cast(Array, np.arctan2(np.sin(d), np.cos(d)))


def _wrap(a: float) -> float:
    """Angle ``a`` wrapped to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


def joint_jerk(q: Array, t: Array, rate_hz: float = 100.0) -> dict[str, float]:
    """Joint-space jerk of ``q (n, nq)`` at times ``t (n,)``: resampled at ``rate_hz``, rad/s^3.

    Returns ``rms`` (over joints and samples) and ``max`` (largest absolute value).
    """
    q = np.asarray(q, dtype=float)
    t = np.asarray(t, dtype=float)
    if len(t) < 4 or t[-1] <= t[0]:
        return {"rms": 0.0, "max": 0.0}
    tu = np.arange(t[0], t[-1], 1.0 / rate_hz)
    if len(tu) < 4:
        return {"rms": 0.0, "max": 0.0}
    qu = np.stack([np.interp(tu, t, q[:, j]) for j in range(q.shape[1])], axis=1)
    jerk = np.diff(qu, n=3, axis=0) * rate_hz**3
    return {"rms": float(np.sqrt(np.mean(jerk**2))), "max": float(np.max(np.abs(jerk)))}


def tcp_path_from_tile(pose_world: Array) -> Array:
    """TCP targets ``(n, 4, 4)`` for tile poses ``(n, 7)``: the tool holds the tile at its centre.

    The TCP frame coincides with the tile frame (tool z = tile z, up when the tile is level); the
    TCP offset along tool z is part of the robot model (:class:`Kinematics`).
    """
    return pose_to_matrix(np.asarray(pose_world, dtype=float))
