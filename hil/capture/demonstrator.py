"""Simulated digital training environment (DTEC): a worker installs ceiling tiles in VR.

A VIVE-style tracker on the worker's palm is recorded while the worker picks a tile off a pick-up
stand and installs it in a ceiling-grid cell. Once the tile is grasped the tracker is rigidly at the
tile's centre with the tile's axes, so the recorded pose *is* the tile pose; during ``approach`` no
tile is held and the pose is the palm's.

Frames and units: metres, radians, seconds; poses ``(x, y, z, qx, qy, qz, qw)`` (scalar-last).
- ``world``: right-handed, z up (see :mod:`hil.task`).
- cell frame ``T_world_cell(i)``: origin at cell ``i``'s centre on the flange plane, grid axes.
- DTEC: the Unity frame of the training environment (left-handed, y up). The simulator computes
  the tracker pose in Unity coordinates and maps it to ROS as ROS# does
  (:func:`hil.geometry.unity_to_ros_pose`); the result is the "ROS-mapped DTEC frame", related to the
  world by :func:`hil.capture.tracker.T_world_dtec`. This is what bags hold and what calibration must
  recover.

This module composes a demonstration: per cell the primitive segments (:class:`_CellBuilder`), their
sampling on the tracker clock, the DTEC's collision signal and the tracker's readings. Why the motion
looks the way it does (the 45 deg yaw and the in-plane slide the geometry forces) and the segment
builders are in :mod:`hil.capture.motion`, the collision signal in :mod:`hil.capture.collision`, the
tracker model in :mod:`hil.capture.tracker`, calibration recordings in
:mod:`hil.capture.calibration_sim`. Primitive names are a contract: :data:`PRIMITIVES`
(+ :data:`OPTIONAL_PRIMITIVES`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

import hil
from hil.capture.collision import collision_signal
from hil.capture.motion import (
    InsertPlan,
    PoseFn,
    _chain,
    _draw_plan,
    _draw_style,
    _dwell,
    _move,
    _pivot,
    _pose,
    _quat,
    _sample,
    _Segment,
    _Style,
)
from hil.capture.tracker import _clock_meta, _rngs, _start_time, _unit_vectors, room_seed_for, track
from hil.config import DtecFrame, TrackerNoise
from hil.geometry import Array, axis_angle_to_quat, normalize_quat, quat_mul, quat_to_matrix, rot_z
from hil.task import WEB_THICKNESS, Task, TileSpec

PRIMITIVES: tuple[str, ...] = ("approach", "grasp", "lift", "transport", "tilt", "insert", "level", "lower")
"""The eight contract primitives, in the order a demonstration visits them (per cell)."""
OPTIONAL_PRIMITIVES: tuple[str, ...] = ("adjust", "release")
"""Primitives a demonstrator may add: a corrective re-alignment and a closing dwell. The simulated
worker adjusts exactly when the levelled tile is visibly off the cell centre (see
:func:`adjust_threshold`) and always releases; other demonstrators may omit ``release``."""
ALL_PRIMITIVES: tuple[str, ...] = PRIMITIVES + OPTIONAL_PRIMITIVES

STAND_POSITION: tuple[float, float, float] = (2.0, 0.4, 1.0)
"""Site-fixed pick-up stand, world frame (m): the tile lies on it with its bottom face at z = 1.0."""

# Nominal primitive durations (s) of an unhurried worker; each demo scales them.
_BASE_DURATION = {
    "approach": 1.6,
    "grasp": 0.6,
    "lift": 1.0,
    "transport": 2.0,
    "adjust": 0.6,
    "tilt": 1.1,
    "insert": 2.0,
    "level": 1.4,
    "lower": 1.1,
    "release": 0.5,
}
# Distance (m) a primitive covers in its nominal duration; longer moves take proportionally longer.
_REF_DISTANCE = {"approach": 1.2, "transport": 1.8, "insert": 0.9, "level": 0.6}
# Placing the levelled tile over the cell centre: every placement is off by up to PLACEMENT_ERROR_M
# (uniform over that disc); MISPLACE_SHARE of the tiles are instead misplaced by 1-3 cm in a random
# direction. The worker lowers straight when the offset is within adjust_threshold (the tile drops
# between the webs) and otherwise first corrects it with an ``adjust``.
PLACEMENT_ERROR_M = 0.0015
MISPLACE_SHARE = 0.35
MISPLACE_RANGE_M: tuple[float, float] = (0.01, 0.03)


def adjust_threshold(spec: TileSpec) -> float:
    """Default lateral offset (m) of the levelled tile from the cell centre above which the worker
    adjusts: half the slack between the webs (``pitch - web thickness - side``); a tile further off
    would be lowered onto a web instead of between them (2.3 mm for a 2x2, 1.9 mm for a 1x1)."""
    return (spec.pitch - WEB_THICKNESS - spec.side) / 2


# ----------------------------------------------------------------------------------------------
# Data structures
# ----------------------------------------------------------------------------------------------


@dataclass
class Demonstration:
    """One recorded demonstration (see docs/contracts.md).

    Attributes:
        t: ``(n,)`` s since the recording start, uniform at the tracker rate.
        pose_world: ``(n, 7)`` noise-free tracked pose (tile pose once grasped), world frame.
        pose_dtec: ``(n, 7)`` what the tracker reported, ROS-mapped DTEC frame, with jitter,
            room distortion and glitches (values at dropouts are kept but not recorded).
        recorded: ``(n,)`` bool, False where the tracker dropped the sample.
        primitives: ``[(t_start, name), ...]``; ``t_start`` is the time of the primitive's first sample.
        collision: ``(n,)`` bool, the DTEC's collision signal (inflated 1 cm collider touches a T-bar;
            un-inflated tile during ``lower``/``release``).
        poor: whether this is a deliberately poor demonstration (its tile touches the grid).
        task: the task demonstrated.
        meta: demonstrator, site, seed, tile, location, n_cells, software version, recording start.
        cell: ``(n,)`` int, the cell being worked on at each sample (multi-cell tasks).
        glitch: ``(n,)`` bool, samples the tracker reported with a glitch (ground truth for tests).
    """

    t: Array
    pose_world: Array
    pose_dtec: Array
    recorded: NDArray[np.bool_]
    primitives: list[tuple[float, str]]
    collision: NDArray[np.bool_]
    poor: bool
    task: Task
    meta: dict[str, object]
    cell: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    glitch: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def primitive_labels(self) -> NDArray[np.str_]:
        """``(n,)`` primitive name active at each sample (the last primitive started at or before ``t``)."""
        starts = np.array([s for s, _ in self.primitives])
        names = np.array([n for _, n in self.primitives])
        # A tiny tolerance so float round-off in t never shifts a boundary sample.
        idx = np.searchsorted(starts, self.t + 1e-9, side="right") - 1
        return names[np.clip(idx, 0, len(names) - 1)]

    @property
    def duration(self) -> float:
        """Length of the recording (s)."""
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0


class _CellBuilder:
    """Builds the primitive segments of one cell's installation (world frame)."""

    def __init__(
        self,
        task: Task,
        cell: int,
        rng: np.random.Generator,
        style: _Style,
        poor: str | None,
        rate: float,
        scale: float,
        adjust_above: float,
    ) -> None:
        self.task, self.cell, self.rng, self.style, self.poor = task, cell, rng, style, poor
        self.rate, self.scale, self.adjust_above = rate, scale, adjust_above
        self.T = task.T_world_cell(cell)
        self.R = self.T[:3, :3]
        self.segments: list[_Segment] = []

    def _dur(self, name: str, distance: float = 0.0) -> float:
        """Duration (s): the nominal one, stretched for moves longer than ``_REF_DISTANCE[name]``."""
        stretch = max(1.0, distance / _REF_DISTANCE.get(name, np.inf))
        d = _BASE_DURATION[name] * stretch * self.style.speed * float(np.exp(self.rng.normal(0.0, 0.12)))
        return max(d * self.scale, 2.0 / self.rate)

    def _kappa(self) -> float:
        return float(np.clip(self.style.kappa + self.rng.normal(0.0, 0.1), -0.6, 0.6))

    def _add(self, name: str, fn: PoseFn, duration: float | None = None) -> None:
        if duration is None:
            ends = fn(np.array([0.0, 1.0]))
            duration = self._dur(name, float(np.linalg.norm(ends[1, :3] - ends[0, :3])))
        self.segments.append(
            _Segment(name=name, cell=self.cell, n=max(2, round(duration * self.rate)), fn=fn)
        )

    def _cell_p(self, p_cell: Array) -> Array:
        return self.R @ p_cell + self.T[:3, 3]

    def _cell_q(self, R_cell: Array) -> Array:
        return _quat(self.R @ R_cell)

    def build(self, start: Array | None) -> Array:
        """Append this cell's segments; ``start`` is the previous end pose (None: the hand at rest).

        Returns the cell's end pose ``(7,)``: the tile installed in the cell (world frame).
        """
        stand_yaw, p_stand, q_stand = self._stand()
        if start is None:
            start = self._rest_pose(stand_yaw, p_stand)
        p_lift, q_lift = self._pick(start, stand_yaw, p_stand, q_stand)
        plan = _draw_plan(self.rng, self.task.spec, self.style, self.poor)
        p_turn, q_tilt = self._stage_and_insert(plan, p_lift, q_lift)
        return self._level_and_place(plan, p_turn, q_tilt)

    def _stand(self) -> tuple[float, Array, Array]:
        """The tile on the pick-up stand: ``(yaw (rad), position (3,), quaternion (4,))``, world frame.

        The stand is site-fixed; each tile is placed on it a little differently.
        """
        rng = self.rng
        stand_yaw = self.task.yaw + np.deg2rad(rng.normal(0.0, 2.0))
        p_stand = np.array(STAND_POSITION) + np.array(
            [rng.normal(0.0, 0.02), rng.normal(0.0, 0.02), self.task.spec.thickness / 2]
        )
        return stand_yaw, p_stand, _quat(rot_z(stand_yaw))

    def _rest_pose(self, stand_yaw: float, p_stand: Array) -> Array:
        """``(7,)`` the empty hand at rest beside the stand, before the first cell (world frame)."""
        rng = self.rng
        off = rot_z(stand_yaw) @ np.array(
            [rng.uniform(-0.15, 0.05), self.style.side * rng.uniform(0.25, 0.4), rng.uniform(-0.05, 0.2)]
        )
        hand_tilt = axis_angle_to_quat(
            np.array([*_unit_vectors(rng, 1)[0, :2], 0.0]), np.deg2rad(rng.uniform(3, 10))
        )
        q_rest = quat_mul(_quat(rot_z(stand_yaw + np.deg2rad(rng.uniform(-25, 25)))), hand_tilt)
        return _pose(p_stand + off, normalize_quat(q_rest))

    def _pick(self, start: Array, stand_yaw: float, p_stand: Array, q_stand: Array) -> tuple[Array, Array]:
        """Append ``approach`` (``start`` -> the tile on the stand), ``grasp`` and ``lift``; returns the
        lifted tile's position ``(3,)`` and quaternion ``(4,)``."""
        rng = self.rng
        bow = np.array([0.0, 0.0, rng.uniform(0.0, 0.08)])
        self._add("approach", _move(start[:3], start[3:], p_stand, q_stand, self._kappa(), bow))

        d = self._dur("grasp")
        amp = rng.uniform(0.0001, 0.0004, size=3)
        self._add(
            "grasp",
            _dwell(p_stand, q_stand, amp, rng.uniform(1.0, 3.0, 3), rng.uniform(0, 2 * np.pi, 3), d),
            d,
        )

        p_lift = p_stand + np.array([rng.normal(0.0, 0.02), rng.normal(0.0, 0.02), rng.uniform(0.25, 0.35)])
        q_lift = _quat(rot_z(stand_yaw + np.deg2rad(rng.normal(0.0, 3.0))))
        self._add("lift", _move(p_stand, q_stand, p_lift, q_lift, self._kappa()))
        return p_lift, q_lift

    def _stage_and_insert(self, plan: InsertPlan, p_lift: Array, q_lift: Array) -> tuple[Array, Array]:
        """Append ``transport`` (to the staging pose under the cell), ``tilt`` and ``insert``; returns
        where the insert hands over to the level: position ``(3,)`` and quaternion ``(4,)``."""
        p_pre, q_pre = self._cell_p(plan.c_pre), self._cell_q(plan.R_pre)
        # Transport ends at the staging pose; there is no adjust here: that pose's offset from the
        # cell centre is set by the tilt the worker is about to use (0.35-0.43 m for a 2x2 over
        # passing_tilt_range, 0.08-0.12 m for a 1x1), so a 1-3 cm miss could not be told from another
        # tilt by anyone watching the tile, and no sequencer could predict the correction.
        seg = p_pre - p_lift
        side = np.cross(seg, [0.0, 0.0, 1.0])
        side = side / max(np.linalg.norm(side), 1e-9) * self.rng.uniform(-0.06, 0.06)
        self._add("transport", _move(p_lift, q_lift, p_pre, q_pre, self._kappa(), side))

        axis_w = self.R @ plan.u
        self._add(
            "tilt",
            _pivot(p_pre, q_pre, p_pre, axis_w, plan.lead * plan.tilt, self._kappa()),
        )
        q_tilt = self._cell_q(plan.R_tilt)
        p_start, p_turn = self._cell_p(plan.c_start), self._cell_p(plan.c_turn)
        self._add("insert", _move(p_start, q_tilt, p_turn, q_tilt, self._kappa()))
        return p_turn, q_tilt

    def _level_and_place(self, plan: InsertPlan, p_turn: Array, q_tilt: Array) -> Array:
        """Append ``level``, ``adjust`` (only when the levelled tile is too far off the cell centre),
        ``lower`` and ``release``; returns the installed tile's pose ``(7,)``."""
        rng, task = self.rng, self.task
        axis_w = self.R @ plan.u
        # Level: turn the tile flat about the pivot line (the holder keeps passing through the opening
        # there), then carry it, above the web tops, over the cell centre while squaring its yaw.
        pivot_w = self._cell_p(plan.pivot)
        lean = -plan.lead * plan.tilt
        R_flat = quat_to_matrix(axis_angle_to_quat(axis_w, lean))
        p_flat = pivot_w + R_flat @ (p_turn - pivot_w)
        target = task.target_pose(self.cell)
        z_above = p_flat[2] - self.T[2, 3] + rng.uniform(0.0, 0.015)
        p_above = self._cell_p(np.array([0.0, 0.0, z_above]))
        miss = self._placement_error()
        p_level = p_above + miss
        turn = _pivot(p_turn, q_tilt, pivot_w, axis_w, lean, self._kappa())
        q_flat = turn(np.array([1.0]))[0, 3:]
        carry = _move(p_flat, q_flat, p_level, target[3:], self._kappa())
        self._add("level", _chain(turn, carry, float(rng.uniform(0.45, 0.6))))
        # The worker sees how far the tile is off the cell centre (what the sequencer observes at
        # this boundary, hil.skills.policy.observation) and corrects it only when it is too far.
        lower_from = p_level
        if float(np.linalg.norm(miss)) > self.adjust_above:
            self._add("adjust", _move(p_level, target[3:], p_above, target[3:], self._kappa()))
            lower_from = p_above
        self._add("lower", _move(lower_from, target[3:], target[:3], target[3:], self._kappa()))
        self._add("release", _move(target[:3], target[3:], target[:3], target[3:], 0.0))
        return target

    def _placement_error(self) -> Array:
        """Horizontal offset (m, world) of the levelled tile from the cell centre: 1-3 cm in a random
        direction for a share :data:`MISPLACE_SHARE` of tiles, else within :data:`PLACEMENT_ERROR_M`."""
        rng = self.rng
        ang = rng.uniform(0, 2 * np.pi)
        if rng.random() < MISPLACE_SHARE:
            r = rng.uniform(*MISPLACE_RANGE_M)
        else:
            r = PLACEMENT_ERROR_M * np.sqrt(rng.random())
        return r * np.array([np.cos(ang), np.sin(ang), 0.0])


def _labels(t: Array, starts: list[tuple[float, str]]) -> NDArray[np.str_]:
    st = np.array([s for s, _ in starts])
    names = np.array([n for _, n in starts])
    return names[np.searchsorted(st, t + 1e-9, side="right") - 1]


def _check_inputs(task: Task, time_scale: float) -> None:
    """ValueError unless ``time_scale`` > 0 and the grid is high enough above the pick-up stand."""
    if time_scale <= 0:
        raise ValueError(f"time_scale must be > 0, got {time_scale}")
    if task.location[2] - STAND_POSITION[2] < 0.8:
        raise ValueError(
            f"task.location z={task.location[2]} m: the grid must be at least 0.8 m above the pick-up "
            f"stand (z={STAND_POSITION[2]} m) for the worker to lift and tilt the tile under it"
        )


def simulate_demo(
    task: Task,
    seed: int | np.random.Generator,
    noise: TrackerNoise = TrackerNoise(),
    dtec: DtecFrame = DtecFrame(),
    poor: bool = False,
    demonstrator: str = "worker-1",
    site: str = "site-a",
    room_seed: int | None = None,
    time_scale: float = 1.0,
    *,
    adjust_threshold_m: float | None = None,
) -> Demonstration:
    """Simulate one demonstration of ``task`` (all cells in order), seeded.

    A good demonstration never trips the collision signal; a poor one (``poor=True``: too shallow a
    tilt or an insert path off the opening's diagonal) always does. ``time_scale`` (> 0) scales every
    primitive's duration (tests use < 1 for fewer samples). ``room_seed`` selects the room's tracker
    distortion; None (default) means :func:`~hil.capture.tracker.room_seed_for` ``(site)``, so demos
    and calibrations of one site share it unless told otherwise.

    Per cell the sequence is ``approach grasp lift transport tilt insert level [adjust] lower release``:
    ``adjust`` follows ``level`` exactly when the levelled tile is more than ``adjust_threshold_m``
    (None: :func:`adjust_threshold` of the tile) off the cell centre, which happens for the tiles the
    worker misplaces by 1-3 cm (a share :data:`MISPLACE_SHARE`).
    """
    _check_inputs(task, time_scale)
    adjust_above = _adjust_above(task, adjust_threshold_m)
    rng_motion, rng_noise, rng_clock = _rngs(seed)
    rate = noise.rate_hz
    m = _draw_motion(task, rng_motion, poor, rate, time_scale, adjust_above)
    room = room_seed_for(site) if room_seed is None else int(room_seed)
    pose_dtec, recorded, glitch = track(m.pose_world, rng_noise, noise, dtec, room)
    meta: dict[str, object] = {
        "demonstrator": demonstrator,
        "site": site,
        "seed": seed if isinstance(seed, int) else None,
        "tile": task.tile,
        "location": [float(v) for v in task.location],
        "n_cells": task.n_cells,
        "software_version": hil.__version__,
        "room_seed": room,
        "poor_kind": m.poor_kind,
        "rate_hz": float(rate),
        **_clock_meta(_start_time(rng_clock)),
    }
    return Demonstration(
        t=m.t,
        pose_world=m.pose_world,
        pose_dtec=pose_dtec,
        recorded=recorded,
        primitives=m.starts,
        collision=m.collision,
        poor=poor,
        task=task,
        meta=meta,
        cell=m.cells,
        glitch=glitch,
    )


def _adjust_above(task: Task, adjust_threshold_m: float | None) -> float:
    """The offset (m) of the levelled tile above which the worker adjusts: ``adjust_threshold_m``, or
    :func:`adjust_threshold` of the tile when None; ValueError when it is not in (0, that default]."""
    slack = adjust_threshold(task.spec)
    adjust_above = slack if adjust_threshold_m is None else float(adjust_threshold_m)
    if not 0.0 < adjust_above <= slack:
        raise ValueError(
            f"adjust_threshold_m={adjust_threshold_m}: must be in (0, {slack:.4f}] m for a {task.tile} tile; "
            "a tile lowered from further off the cell centre lands on a web instead of between them"
        )
    return adjust_above


@dataclass(frozen=True)
class _Motion:
    """The noise-free motion of one demonstration: ``t (n,)`` s, world poses ``(n, 7)``, primitive
    starts ``[(t_start, name), ...]``, cell per sample ``(n,)``, collision signal ``(n,)`` and the kind
    of poor demonstration (None for a good one)."""

    t: Array
    pose_world: Array
    starts: list[tuple[float, str]]
    cells: NDArray[np.int64]
    collision: NDArray[np.bool_]
    poor_kind: str | None


def _draw_motion(
    task: Task, rng: np.random.Generator, poor: bool, rate: float, time_scale: float, adjust_above: float
) -> _Motion:
    """Draw the worker's style and every cell's segments, sampled at ``rate`` Hz, until the collision
    signal agrees with ``poor`` (at most 50 draws; RuntimeError after that)."""
    for _attempt in range(50):
        style = _draw_style(rng)
        poor_kind = str(rng.choice(["shallow", "offset"])) if poor else None
        segments: list[_Segment] = []
        end: Array | None = None
        for i in range(task.n_cells):
            b = _CellBuilder(task, i, rng, style, poor_kind, rate, time_scale, adjust_above)
            end = b.build(end)
            segments.extend(b.segments)
        t, pose_world, starts, cells = _sample(segments, rate)
        collision = collision_signal(pose_world, _labels(t, starts), task)
        # Rejection keeps the contract exact: human variation occasionally lands on the wrong side.
        if bool(collision.any()) == poor:
            return _Motion(t, pose_world, starts, cells, collision, poor_kind)
    raise RuntimeError(f"could not draw a {'poor' if poor else 'good'} demonstration in 50 attempts")


def demo_seeds(seed: int, count: int) -> list[int]:
    """``count`` independent per-demo seeds derived from a set seed (stable across runs)."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(count, dtype=np.uint32)]


def simulate_set(
    task: Task,
    count: int,
    seed: int,
    poor_share: float = 0.2,
    noise: TrackerNoise = TrackerNoise(),
    dtec: DtecFrame = DtecFrame(),
    demonstrator: str = "worker-1",
    site: str = "site-a",
    room_seed: int | None = None,
    time_scale: float = 1.0,
    *,
    adjust_threshold_m: float | None = None,
    poor: int | None = None,
) -> list[Demonstration]:
    """``count`` good demonstrations plus ``round(poor_share * count)`` poor ones (good first), or
    plus exactly ``poor`` poor ones when it is given.

    Each demo gets its own seed from :func:`demo_seeds` (stored in ``meta["seed"]``, so any one can be
    re-simulated alone). ``room_seed`` defaults to
    :func:`~hil.capture.tracker.room_seed_for` ``(site)``; ``adjust_threshold_m`` as in
    :func:`simulate_demo`.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    if not 0.0 <= poor_share <= 1.0:
        raise ValueError(f"poor_share must be in [0, 1], got {poor_share}")
    if poor is not None and poor < 0:
        raise ValueError(f"poor must be >= 0, got {poor}")
    n_poor = round(poor_share * count) if poor is None else int(poor)
    room = room_seed_for(site) if room_seed is None else room_seed
    seeds = demo_seeds(seed, count + n_poor)
    out = []
    for k, s in enumerate(seeds):
        d = simulate_demo(
            task,
            s,
            noise,
            dtec,
            k >= count,
            demonstrator,
            site,
            room,
            time_scale,
            adjust_threshold_m=adjust_threshold_m,
        )
        d.meta["set_seed"] = seed
        d.meta["index"] = k
        out.append(d)
    return out
