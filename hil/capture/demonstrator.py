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
  world by :func:`T_world_dtec`. This is what bags hold and what calibration must recover.

Why the motion looks the way it does (geometry forced): a 2x2 tile (0.603 m) is wider than the
0.586 m opening along both grid axes, so tilting about a grid-aligned edge never lets it pass. The
worker yaws the tile ~45 deg to the grid, tilts it about one of its own edges and slides it *in its
own plane* up through the opening: the plate's plane is fixed during the slide, so its intersection
with the flange plane is a fixed chord (0.603 m long, plus the thickness/sin(tilt) width) lying along
the opening's 0.829 m diagonal. :func:`insert_margin` gives the clearance of that chord, for the
inflated (1 cm) collider, over the whole flange + web band; :func:`passing_tilt_range` the tilts a
careful worker uses. Primitive names are a contract: :data:`PRIMITIVES` (+ :data:`OPTIONAL_PRIMITIVES`).
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np
from numpy.typing import NDArray

import hil
from hil.config import DtecFrame, TrackerNoise
from hil.geometry import (
    Array,
    axis_angle_to_quat,
    make_transform,
    matrix_to_quat,
    normalize_quat,
    quat_mul,
    quat_to_matrix,
    ros_to_unity_pose,
    rot_z,
    se3_inv,
    slerp,
    transform_poses,
    unity_to_ros_pose,
)
from hil.task import (
    FLANGE_THICKNESS,
    FLANGE_WIDTH,
    WEB_HEIGHT,
    WEB_THICKNESS,
    Task,
    TileSpec,
    calibration_points,
    tile_hits_grid,
)

PRIMITIVES: tuple[str, ...] = ("approach", "grasp", "lift", "transport", "tilt", "insert", "level", "lower")
"""The eight contract primitives, in the order a demonstration visits them (per cell)."""
OPTIONAL_PRIMITIVES: tuple[str, ...] = ("adjust", "release")
"""Primitives a demonstrator may add: a corrective re-alignment and a closing dwell. The simulated
worker adjusts exactly when the levelled tile is visibly off the cell centre (see
:func:`adjust_threshold`) and always releases; other demonstrators may omit ``release``."""
ALL_PRIMITIVES: tuple[str, ...] = PRIMITIVES + OPTIONAL_PRIMITIVES

COLLIDER_INFLATE_M = 0.01
"""The DTEC's collider around the tile is 1 cm larger than the tile (the contract's collision signal)."""

STAND_POSITION: tuple[float, float, float] = (2.0, 0.4, 1.0)
"""Site-fixed pick-up stand, world frame (m): the tile lies on it with its bottom face at z = 1.0."""

# Primitives during which the tile is in the hand (or resting in the grid): collision is checked
# only then; during ``approach`` the tracked pose is the empty palm.
_TILE_HELD = frozenset(
    {"grasp", "lift", "transport", "adjust", "tilt", "insert", "level", "lower", "release"}
)
# Resting on the flanges is intended in these, so they use the un-inflated tile.
_UNINFLATED = frozenset({"lower", "release"})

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
# Human imprecision budget on the insert path (how far a careful worker strays from the ideal
# chord), used to pick tilt angles that keep the inflated collider clear.
_YAW_ERR_MAX = np.deg2rad(1.0)
_CHORD_ERR_MAX = 0.003
_SAFETY_M = 0.003
_START_EPOCH = datetime(2025, 1, 6, 8, 0, 0, tzinfo=UTC)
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


@dataclass
class CalibrationRecording:
    """A calibration recording: the tracker held still in a jig at known reference points.

    Attributes:
        t: ``(m,)`` s since the recording start (holds are separated by gaps while the jig moves).
        pose_dtec: ``(m, 7)`` tracker readings, ROS-mapped DTEC frame (jitter, distortion, outliers).
        point_name: ``(m,)`` name of the reference point held at each reading.
        reference: name -> ``(3,)`` world position of each reference point (4 corners + centre).
        holds: ``[(t_start, name), ...]`` when each hold starts.
        pose_world: ``(m, 7)`` noise-free jig pose, world frame (ground truth).
        outlier: ``(m,)`` bool, readings replaced by an occlusion glitch (ground truth).
        task: the task whose grid was used.
        meta: site, seed, room seed, software version, recording start.
    """

    t: Array
    pose_dtec: Array
    point_name: NDArray[np.str_]
    reference: dict[str, Array]
    holds: list[tuple[float, str]]
    pose_world: Array
    outlier: NDArray[np.bool_]
    task: Task
    meta: dict[str, object]


# ----------------------------------------------------------------------------------------------
# Frames and the tracker model
# ----------------------------------------------------------------------------------------------


def T_world_dtec(dtec: DtecFrame) -> Array:
    """``(4, 4)`` world from the ROS-mapped DTEC frame: yaw ``dtec.yaw_deg`` about world z, then origin."""
    return make_transform(rot_z(np.deg2rad(dtec.yaw_deg)), dtec.origin)


def room_seed_for(site: str) -> int:
    """A stable room seed from a site name, so demos and calibrations of one site share a distortion."""
    return zlib.crc32(site.encode("utf-8"))


@dataclass(frozen=True)
class RoomDistortion:
    """A smooth systematic position error of the tracking system over the room (world frame).

    Random Fourier features of a Gaussian process with an RBF kernel: ``K`` cosines with wave vectors
    ``~ N(0, I / length^2)``, so the field varies over ~``length_m`` and each axis has std ~``amplitude_m``.
    """

    omega: Array  # (K, 3) rad/m
    phase: Array  # (K,)
    weight: Array  # (K, 3) m

    @classmethod
    def create(cls, room_seed: int, amplitude_m: float, length_m: float, k: int = 16) -> RoomDistortion:
        """The distortion field of room ``room_seed`` (deterministic in the seed)."""
        rng = np.random.default_rng([room_seed, 0xD157])
        omega = rng.normal(size=(k, 3)) / length_m
        phase = rng.uniform(0.0, 2 * np.pi, size=k)
        weight = rng.normal(size=(k, 3)) * amplitude_m * np.sqrt(2.0 / k)
        return cls(omega=omega, phase=phase, weight=weight)

    def __call__(self, p_world: Array) -> Array:
        """Displacement ``(n, 3)`` (m, world frame) at world positions ``(n, 3)``."""
        return np.cos(np.asarray(p_world) @ self.omega.T + self.phase) @ self.weight


def _small_rotations(rng: np.random.Generator, n: int, sigma_rad: float) -> Array:
    """``(n, 4)`` quaternions of random small rotations, rotation vector ~ N(0, sigma^2 I)."""
    rv = rng.normal(scale=sigma_rad, size=(n, 3))
    ang = np.linalg.norm(rv, axis=1)
    axis = np.where(ang[:, None] > 1e-15, rv / np.maximum(ang, 1e-15)[:, None], np.array([0.0, 0.0, 1.0]))
    return axis_angle_to_quat(axis, ang)


def _unit_vectors(rng: np.random.Generator, n: int) -> Array:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def track(
    pose_world: Array,
    rng: np.random.Generator,
    noise: TrackerNoise,
    dtec: DtecFrame,
    room_seed: int,
    glitch_rate: float | None = None,
    dropout_rate: float | None = None,
) -> tuple[Array, NDArray[np.bool_], NDArray[np.bool_]]:
    """What the tracker reports for true world poses ``(n, 7)``.

    Returns ``(pose_dtec (n, 7), recorded (n,) bool, glitch (n,) bool)``. The true pose is expressed in
    the DTEC's Unity frame, the room's distortion (a world-frame displacement) and jitter (position,
    per axis ``jitter_m``; orientation, rotation vector ``jitter_rad``) and glitches (jumps of
    ``glitch_m``) are applied there, and the result is mapped to ROS with ROS#'s rule.
    Dropouts come in short bursts (1-5 samples) so that about ``dropout_rate`` of samples are missing.
    """
    n = len(pose_world)
    glitch_rate = noise.glitch_rate if glitch_rate is None else glitch_rate
    dropout_rate = noise.dropout_rate if dropout_rate is None else dropout_rate
    T_dtec_world = se3_inv(T_world_dtec(dtec))
    distortion = RoomDistortion.create(room_seed, noise.distortion_m, noise.distortion_length_m)
    pose_ros = transform_poses(T_dtec_world, pose_world)
    pose_ros[:, :3] += distortion(pose_world[:, :3]) @ T_dtec_world[:3, :3].T
    pose_unity = ros_to_unity_pose(pose_ros)
    pose_unity[:, :3] += rng.normal(scale=noise.jitter_m, size=(n, 3))
    if noise.jitter_rad > 0:
        pose_unity[:, 3:] = quat_mul(pose_unity[:, 3:], _small_rotations(rng, n, noise.jitter_rad))
    glitch = rng.random(n) < glitch_rate
    k = int(glitch.sum())
    if k:
        pose_unity[glitch, :3] += _unit_vectors(rng, k) * noise.glitch_m * rng.uniform(0.5, 1.5, size=(k, 1))
    recorded = np.ones(n, dtype=bool)
    burst_starts = np.flatnonzero(rng.random(n) < dropout_rate / 3.0)
    for s in burst_starts:
        recorded[s : s + int(rng.integers(1, 6))] = False
    pose_dtec = unity_to_ros_pose(pose_unity)
    pose_dtec[:, 3:] = normalize_quat(pose_dtec[:, 3:])
    return pose_dtec, recorded, glitch & recorded


# ----------------------------------------------------------------------------------------------
# The insert geometry
# ----------------------------------------------------------------------------------------------


def _chord_limits(spec: TileSpec, inflate: float) -> tuple[float, float]:
    """How far (m) the chord may sit off the cell centre across the diagonal: flange band, web band."""
    half_len = spec.side / 2 + inflate
    a_flange = (spec.pitch - FLANGE_WIDTH) / np.sqrt(2.0) - half_len
    a_web = (spec.pitch - WEB_THICKNESS) / np.sqrt(2.0) - half_len
    return float(a_flange), float(a_web)


def insert_margin(spec: TileSpec, tilt: float, inflate: float = COLLIDER_INFLATE_M) -> float:
    """Clearance (m) of the best in-plane insert at ``tilt`` (rad), tile yawed exactly 45 deg.

    The plate's cross-section with a horizontal plane is a rectangle ``side + 2 inflate`` long (along the
    opening's diagonal) and ``(thickness + 2 inflate) / sin(tilt)`` wide, which shifts by ``cot(tilt)``
    per metre of height through the flange band (must stay inside the 0.586 m opening) and the web band
    (inside the webs). Negative means the inflated tile must touch the grid.
    """
    a_f, a_w = _chord_limits(spec, inflate)
    half_t = spec.thickness / 2 + inflate
    used = (WEB_HEIGHT + FLANGE_THICKNESS) / np.tan(tilt) + 2 * half_t / np.sin(tilt)
    return float((a_f + a_w - used) / 2)


def _solve_tilt(spec: TileSpec, margin: float) -> float:
    """Smallest tilt (rad) whose :func:`insert_margin` reaches ``margin`` (bisection; margin is monotone)."""
    lo, hi = np.deg2rad(1.0), np.deg2rad(89.0)
    if insert_margin(spec, hi) < margin:
        raise ValueError(f"tile {spec.name}: no tilt gives an insert margin of {margin:.4f} m")
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if insert_margin(spec, mid) < margin else (lo, mid)
    return hi


def passing_tilt_range(spec: TileSpec) -> tuple[float, float]:
    """Tilts (rad) a careful worker uses: enough margin for their own imprecision, up to 10 deg more."""
    need = (spec.side / 2 + COLLIDER_INFLATE_M) * np.sin(_YAW_ERR_MAX) + 2 * _CHORD_ERR_MAX + _SAFETY_M
    lo = _solve_tilt(spec, float(need))
    return lo, min(lo + np.deg2rad(10.0), np.deg2rad(80.0))


@dataclass(frozen=True)
class InsertPlan:
    """Via-points of tilt + insert, in the cell frame (m); rotations ``(3, 3)`` cell from tile.

    ``u`` is the tile edge axis (horizontal) the tile tilts about; ``slide`` the in-plane unit direction
    of the insert (up through the opening); ``edge`` a point on the lower edge line at the insert start.
    """

    tilt: float
    yaw: float
    lead: int
    R_pre: Array
    R_tilt: Array
    u: Array
    slide: Array
    edge: Array
    c_pre: Array
    c_start: Array
    c_end: Array
    c_turn: Array
    pivot: Array


# Where the insert hands over to the level (see :func:`plan_insert`): the tool axis (the tile normal
# through its centre) meets the pivot height this far (m) from the cell centre along the slide. Below
# ~0.25 m the tile, turned level about that point, touches the inflated collider; above ~0.32 m a
# wrist under the tile no longer fits inside the opening (its half-diagonal is 0.414 m).
TURN_RANGE_M: tuple[float, float] = (0.26, 0.30)
PIVOT_Z_M = WEB_HEIGHT / 2
"""Height (m, cell frame) of the level pivot: mid-web, inside the band the T-bars occupy."""


def plan_insert(
    spec: TileSpec,
    tilt: float,
    yaw: float,
    lead: int = 1,
    chord_offset: float = 0.0,
    axis_offset: float = 0.0,
    clear_below: float = 0.04,
    clear_above: float = 0.03,
    turn: float = 0.28,
) -> InsertPlan:
    """Plan the tilt and in-plane insert through a cell (cell frame, metres, radians).

    ``yaw`` is the tile's yaw to the grid during the insert (about +-pi/4), ``lead`` (+1/-1) which of
    the two edges perpendicular to the tilt axis leads upward. ``chord_offset`` / ``axis_offset`` move
    the plate plane off the best chord across / along the diagonal. The insert starts with the tile's
    top ``clear_below`` under the flanges; ``c_end`` is where its lowest edge is ``clear_above`` over the
    web tops (the whole tile is through).

    The demonstrated slide stops earlier, at ``c_turn``: where the tile's normal through its centre
    (the line a hand or tool under the tile lies on) meets the height :data:`PIVOT_Z_M` at ``pivot``,
    ``turn`` m from the cell centre along the slide's horizontal direction. The tile is then turned
    level about the horizontal line through ``pivot`` along ``u``, so whatever holds the tile from
    below keeps passing through the opening at ``pivot``. Sliding on to ``c_end`` would put that line
    0.50-0.55 m off centre, past the opening's corner (0.414 m along the diagonal): every holder
    under the tile would cross the T-bars. Raises when ``turn`` is not on the slide above its start.
    """
    if lead not in (1, -1):
        raise ValueError(f"lead must be +1 or -1, got {lead}")
    a = float(tilt)
    R_pre = rot_z(yaw)
    u = R_pre[:, 0]
    w = lead * R_pre[:, 1]
    R_axis = quat_to_matrix(axis_angle_to_quat(u, lead * a))
    R_tilt = R_axis @ R_pre
    slide = R_axis @ w  # = cos(a) w + sin(a) z
    a_f, a_w = _chord_limits(spec, COLLIDER_INFLATE_M)
    # Centre the swept cross-section between the flange limit (low side) and the web limit (high side).
    s0 = 0.5 * (a_w - a_f - (WEB_HEIGHT - FLANGE_THICKNESS) / np.tan(a)) + chord_offset
    p0 = s0 * w + axis_offset * u  # on the plate mid-plane, at the flange plane (z = 0)
    h, ht = spec.side / 2, spec.thickness / 2
    extent = h * np.sin(a) + ht * np.cos(a)  # half the tilted tile's height
    z_start = -FLANGE_THICKNESS - clear_below - extent
    z_end = WEB_HEIGHT + clear_above + extent
    c_start = p0 + (z_start / np.sin(a)) * slide
    c_end = p0 + (z_end / np.sin(a)) * slide
    edge = c_start - h * slide
    # The tile tilts about its own centre line, already at the insert's start height: the staging
    # stays within ``clear_below`` + the tilted half-height under the grid (pivoting on the lower edge
    # would stage it ``h sin(tilt)`` lower, where the arm under it runs out of joint range).
    c_pre = c_start.copy()
    # The normal line through c_start + k slide meets z = PIVOT_Z_M at a w-coordinate linear in k.
    n = R_tilt[:, 2]

    def crossing(c: Array) -> Array:
        return c - ((c[2] - PIVOT_Z_M) / n[2]) * n

    x0, x1 = crossing(c_start) @ w, crossing(c_end) @ w
    k = (turn - x0) / (x1 - x0)
    if not 0.0 < k <= 1.0:
        raise ValueError(
            f"turn={turn:.3f} m is not on the slide (its normal line spans {x0:.3f}..{x1:.3f} m)"
        )
    c_turn = c_start + k * (c_end - c_start)
    pivot = crossing(c_turn)
    return InsertPlan(
        a, float(yaw), lead, R_pre, R_tilt, u, slide, edge, c_pre, c_start, c_end, c_turn, pivot
    )


# ----------------------------------------------------------------------------------------------
# Motion segments
# ----------------------------------------------------------------------------------------------

PoseFn = Callable[[Array], Array]  # s (m,) in [0, 1] -> world poses (m, 7)


@dataclass(frozen=True)
class _Segment:
    name: str
    cell: int
    n: int  # samples (at the tracker rate) this primitive lasts
    fn: PoseFn


def _profile(s: Array, kappa: float) -> Array:
    """Minimum-jerk progress in [0, 1] with a skew ``kappa`` in (-1, 1) (human speed asymmetry)."""
    b = s + kappa * s * (1.0 - s)
    return b**3 * (10.0 - 15.0 * b + 6.0 * b * b)


def _move(p0: Array, q0: Array, p1: Array, q1: Array, kappa: float, bow: Array | None = None) -> PoseFn:
    """Minimum-jerk move p0 -> p1 with slerped orientation and an optional sideways bow (m)."""
    bow = np.zeros(3) if bow is None else bow

    def fn(s: Array) -> Array:
        f = _profile(s, kappa)
        p = p0 + np.outer(f, p1 - p0) + np.outer(np.sin(np.pi * f), bow)
        return np.hstack([p, slerp(q0, q1, f)])

    return fn


def _pivot(c0: Array, q0: Array, point: Array, axis: Array, angle: float, kappa: float) -> PoseFn:
    """Rotate rigidly by ``angle`` about the line through ``point`` along unit ``axis`` (world)."""

    def fn(s: Array) -> Array:
        qr = axis_angle_to_quat(np.broadcast_to(axis, (len(s), 3)), angle * _profile(s, kappa))
        p = point + np.einsum("nij,j->ni", quat_to_matrix(qr), c0 - point)
        return np.hstack([p, normalize_quat(quat_mul(qr, np.broadcast_to(q0, qr.shape)))])

    return fn


def _chain(first: PoseFn, second: PoseFn, split: float) -> PoseFn:
    """``first`` over ``s in [0, split]``, then ``second`` (each ends at rest, so the joint is smooth)."""

    def fn(s: Array) -> Array:
        s = np.asarray(s, dtype=float)
        out = np.empty((len(s), 7))
        a = s < split
        if a.any():
            out[a] = first(s[a] / split)
        if (~a).any():
            out[~a] = second((s[~a] - split) / (1.0 - split))
        return out

    return fn


def _dwell(p: Array, q: Array, amp: Array, freq: Array, phase: Array, duration: float) -> PoseFn:
    """Hold still with a smooth sub-mm wobble that starts and ends at zero (no jump into the next move)."""

    def fn(s: Array) -> Array:
        tt = s[:, None] * duration
        wob = amp * np.sin(2 * np.pi * freq * tt + phase) * np.sin(np.pi * s)[:, None]
        return np.hstack([p + wob, np.broadcast_to(q, (len(s), 4))])

    return fn


@dataclass(frozen=True)
class _Style:
    """One worker's habits for one demonstration."""

    speed: float
    kappa: float
    insert_yaw: float
    lead: int
    side: int


def _draw_style(rng: np.random.Generator) -> _Style:
    return _Style(
        speed=float(rng.uniform(0.85, 1.25)),
        kappa=float(rng.uniform(-0.3, 0.3)),
        insert_yaw=float(rng.choice([1.0, -1.0]) * np.pi / 4),
        lead=int(rng.choice([1, -1])),
        side=int(rng.choice([1, -1])),
    )


def _quat(R: Array) -> Array:
    return matrix_to_quat(R)


def _pose(p: Array, q: Array) -> Array:
    return np.concatenate([p, q])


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

    def _plan(self) -> InsertPlan:
        rng, spec = self.rng, self.task.spec
        lo, hi = passing_tilt_range(spec)
        tilt = float(rng.uniform(lo, hi))
        chord = float(rng.uniform(-_CHORD_ERR_MAX, _CHORD_ERR_MAX))
        axis = float(rng.uniform(-_CHORD_ERR_MAX, _CHORD_ERR_MAX))
        if self.poor == "shallow":  # too little tilt: the chord cannot fit the opening
            tilt = _solve_tilt(spec, float(rng.uniform(-0.02, -0.006)))
        elif self.poor == "offset":  # the plate plane misses the opening's diagonal
            m = insert_margin(spec, tilt)
            chord = float(rng.choice([1.0, -1.0]) * (m + rng.uniform(0.01, 0.03)))
        yaw = self.style.insert_yaw + float(rng.uniform(-_YAW_ERR_MAX, _YAW_ERR_MAX))
        return plan_insert(
            spec,
            tilt,
            yaw,
            self.style.lead,
            chord_offset=chord,
            axis_offset=axis,
            clear_below=float(rng.uniform(0.03, 0.06)),
            clear_above=float(rng.uniform(0.025, 0.045)),
            turn=float(rng.uniform(*TURN_RANGE_M)),
        )

    def build(self, start: Array | None) -> Array:
        """Append this cell's segments; ``start`` is the previous end pose (None: the hand at rest)."""
        rng, spec, task = self.rng, self.task.spec, self.task
        # Pick-up stand: site-fixed, each tile placed a little differently.
        stand_yaw = task.yaw + np.deg2rad(rng.normal(0.0, 2.0))
        q_stand = _quat(rot_z(stand_yaw))
        p_stand = np.array(STAND_POSITION) + np.array(
            [rng.normal(0.0, 0.02), rng.normal(0.0, 0.02), spec.thickness / 2]
        )
        if start is None:
            off = rot_z(stand_yaw) @ np.array(
                [rng.uniform(-0.15, 0.05), self.style.side * rng.uniform(0.25, 0.4), rng.uniform(-0.05, 0.2)]
            )
            hand_tilt = axis_angle_to_quat(
                np.array([*_unit_vectors(rng, 1)[0, :2], 0.0]), np.deg2rad(rng.uniform(3, 10))
            )
            q_rest = quat_mul(_quat(rot_z(stand_yaw + np.deg2rad(rng.uniform(-25, 25)))), hand_tilt)
            start = _pose(p_stand + off, normalize_quat(q_rest))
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

        plan = self._plan()
        p_pre, q_pre = self._cell_p(plan.c_pre), self._cell_q(plan.R_pre)
        # Transport ends at the staging pose; there is no adjust here: that pose's offset from the
        # cell centre is set by the tilt the worker is about to use (0.35-0.43 m for a 2x2 over
        # passing_tilt_range, 0.08-0.12 m for a 1x1), so a 1-3 cm miss could not be told from another
        # tilt by anyone watching the tile, and no sequencer could predict the correction.
        seg = p_pre - p_lift
        side = np.cross(seg, [0.0, 0.0, 1.0])
        side = side / max(np.linalg.norm(side), 1e-9) * rng.uniform(-0.06, 0.06)
        self._add("transport", _move(p_lift, q_lift, p_pre, q_pre, self._kappa(), side))

        axis_w = self.R @ plan.u
        self._add(
            "tilt",
            _pivot(p_pre, q_pre, p_pre, axis_w, plan.lead * plan.tilt, self._kappa()),
        )
        q_tilt = self._cell_q(plan.R_tilt)
        p_start, p_turn = self._cell_p(plan.c_start), self._cell_p(plan.c_turn)
        self._add("insert", _move(p_start, q_tilt, p_turn, q_tilt, self._kappa()))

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


def _sample(
    segments: list[_Segment], rate: float
) -> tuple[Array, Array, list[tuple[float, str]], NDArray[np.int64]]:
    """Evaluate segments on the tracker clock: ``t (n,)``, poses ``(n, 7)``, primitive starts, cells."""
    poses, starts, cells = [], [], []
    k = 0
    for seg in segments:
        s = np.arange(seg.n) / seg.n
        poses.append(seg.fn(s))
        starts.append((k / rate, seg.name))
        cells.append(np.full(seg.n, seg.cell))
        k += seg.n
    # One closing sample at the very end of the last primitive, so the final pose is in the record.
    poses.append(segments[-1].fn(np.array([1.0])))
    cells.append(np.array([segments[-1].cell]))
    pose = np.vstack(poses)
    pose[:, 3:] = normalize_quat(pose[:, 3:])
    return np.arange(k + 1) / rate, pose, starts, np.concatenate(cells).astype(np.int64)


def _labels(t: Array, starts: list[tuple[float, str]]) -> NDArray[np.str_]:
    st = np.array([s for s, _ in starts])
    names = np.array([n for _, n in starts])
    return names[np.searchsorted(st, t + 1e-9, side="right") - 1]


def collision_signal(pose_world: Array, labels: NDArray[np.str_], task: Task) -> NDArray[np.bool_]:
    """The DTEC collision signal ``(n,)`` for world tile poses ``(n, 7)`` and primitive labels ``(n,)``.

    True where the tile's collider, inflated by :data:`COLLIDER_INFLATE_M` (un-inflated during
    ``lower``/``release``, where resting on the flanges is intended), overlaps a T-bar. Samples where no
    tile is held (``approach``) are False.
    """
    boxes = task.tbars()
    spec = task.spec
    inflate = np.where(np.isin(labels, list(_UNINFLATED)), 0.0, COLLIDER_INFLATE_M)
    # Exact pre-filter: every T-bar lies in the band [-flange thickness, web height] about the flange
    # plane, so a tile whose (inflated) vertical extent misses that band cannot touch any of them.
    R = quat_to_matrix(pose_world[:, 3:])
    half = np.stack([spec.side / 2 + inflate, spec.side / 2 + inflate, spec.thickness / 2 + inflate], axis=1)
    z_half = np.sum(np.abs(R[:, 2, :]) * half, axis=1)
    dz = pose_world[:, 2] - task.location[2]
    near = (dz + z_half > -FLANGE_THICKNESS) & (dz - z_half < WEB_HEIGHT) & np.isin(labels, list(_TILE_HELD))
    # World AABBs: a box pair whose AABBs are apart cannot overlap, so only the rest go to the exact
    # separating-axis test; identical poses (dwells) are tested once.
    box_c = np.array([b.center for b in boxes])
    box_h = np.array([np.abs(rot_z(b.yaw)) @ np.asarray(b.half_extents) for b in boxes])
    out = np.zeros(len(pose_world), dtype=bool)
    seen: dict[bytes, bool] = {}
    for k in np.flatnonzero(near):
        key = pose_world[k].tobytes() + inflate[k].tobytes()
        if key not in seen:
            tile_h = np.abs(R[k]) @ half[k]
            apart = np.any(np.abs(box_c - pose_world[k, :3]) > box_h + tile_h, axis=1)
            cand = [b for b, a in zip(boxes, apart, strict=True) if not a]
            seen[key] = bool(cand) and tile_hits_grid(
                pose_world[k], task, inflate=float(inflate[k]), boxes=cand
            )
        out[k] = seen[key]
    return out


def _rngs(
    seed: int | np.random.Generator,
) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """Independent motion / tracker-noise / clock streams, so noise settings never change the motion."""
    base = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    a, b, c = base.spawn(3)
    return a, b, c


def _start_time(rng: np.random.Generator) -> datetime:
    """A reproducible recording start (within 2025), so the same seed gives the same bag bytes."""
    return datetime.fromtimestamp(_START_EPOCH.timestamp() + int(rng.integers(0, 300 * 86400)), tz=UTC)


def _check_task(task: Task) -> None:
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
    distortion; None (default) means :func:`room_seed_for` ``(site)``, so demos and calibrations of one
    site share it unless told otherwise.

    Per cell the sequence is ``approach grasp lift transport tilt insert level [adjust] lower release``:
    ``adjust`` follows ``level`` exactly when the levelled tile is more than ``adjust_threshold_m``
    (None: :func:`adjust_threshold` of the tile) off the cell centre, which happens for the tiles the
    worker misplaces by 1-3 cm (a share :data:`MISPLACE_SHARE`).
    """
    if time_scale <= 0:
        raise ValueError(f"time_scale must be > 0, got {time_scale}")
    _check_task(task)
    slack = adjust_threshold(task.spec)
    adjust_above = slack if adjust_threshold_m is None else float(adjust_threshold_m)
    if not 0.0 < adjust_above <= slack:
        raise ValueError(
            f"adjust_threshold_m={adjust_threshold_m}: must be in (0, {slack:.4f}] m for a {task.tile} tile; "
            "a tile lowered from further off the cell centre lands on a web instead of between them"
        )
    rng_motion, rng_noise, rng_clock = _rngs(seed)
    rate = noise.rate_hz
    for _attempt in range(50):
        style = _draw_style(rng_motion)
        poor_kind = str(rng_motion.choice(["shallow", "offset"])) if poor else None
        segments: list[_Segment] = []
        end: Array | None = None
        for i in range(task.n_cells):
            b = _CellBuilder(task, i, rng_motion, style, poor_kind, rate, time_scale, adjust_above)
            end = b.build(end)
            segments.extend(b.segments)
        t, pose_world, starts, cells = _sample(segments, rate)
        collision = collision_signal(pose_world, _labels(t, starts), task)
        # Rejection keeps the contract exact: human variation occasionally lands on the wrong side.
        if bool(collision.any()) == poor:
            break
    else:
        raise RuntimeError(f"could not draw a {'poor' if poor else 'good'} demonstration in 50 attempts")
    room = room_seed_for(site) if room_seed is None else int(room_seed)
    pose_dtec, recorded, glitch = track(pose_world, rng_noise, noise, dtec, room)
    started = _start_time(rng_clock)
    meta: dict[str, object] = {
        "demonstrator": demonstrator,
        "site": site,
        "seed": seed if isinstance(seed, int) else None,
        "tile": task.tile,
        "location": [float(v) for v in task.location],
        "n_cells": task.n_cells,
        "software_version": hil.__version__,
        "room_seed": room,
        "poor_kind": poor_kind,
        "rate_hz": float(rate),
        "recorded_at": started.isoformat().replace("+00:00", "Z"),
        "start_ns": int(started.timestamp()) * 1_000_000_000,
    }
    return Demonstration(
        t=t,
        pose_world=pose_world,
        pose_dtec=pose_dtec,
        recorded=recorded,
        primitives=starts,
        collision=collision,
        poor=poor,
        task=task,
        meta=meta,
        cell=cells,
        glitch=glitch,
    )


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
) -> list[Demonstration]:
    """``count`` good demonstrations plus ``round(poor_share * count)`` poor ones (good first).

    Each demo gets its own seed from :func:`demo_seeds` (stored in ``meta["seed"]``, so any one can be
    re-simulated alone). ``room_seed`` defaults to :func:`room_seed_for` ``(site)``;
    ``adjust_threshold_m`` as in :func:`simulate_demo`.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    if not 0.0 <= poor_share <= 1.0:
        raise ValueError(f"poor_share must be in [0, 1], got {poor_share}")
    n_poor = round(poor_share * count)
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


def simulate_calibration(
    task: Task,
    readings: int = 728,
    seed: int | np.random.Generator = 7,
    noise: TrackerNoise = TrackerNoise(),
    dtec: DtecFrame = DtecFrame(),
    outlier_rate: float = 0.01,
    room_seed: int | None = None,
    hold_rotation_deg: float = 0.15,
    site: str = "site-a",
) -> CalibrationRecording:
    """Simulate a calibration recording at ``calibration_points(task)`` (4 corners + centre).

    The tracker sits in a jig at each point, level with its axes along the grid's up to a per-hold
    orientation error (rotation vector std ``hold_rotation_deg`` per axis). ``readings`` samples are
    split as evenly as possible over the 5 holds; holds are 4-8 s apart. Readings carry jitter, the
    room's distortion (same ``room_seed`` = same field as the demos) and ``outlier_rate`` occlusion
    glitches of ~``noise.glitch_m``; there are no dropouts (every reading is kept). ``room_seed`` None
    (default) means :func:`room_seed_for` ``(site)``, the same room as that site's demos.
    """
    if readings < 5:
        raise ValueError(f"readings must be >= 5 (one per reference point), got {readings}")
    if not 0.0 <= outlier_rate <= 0.5:
        raise ValueError(f"outlier_rate must be in [0, 0.5], got {outlier_rate}")
    rng_motion, rng_noise, rng_clock = _rngs(seed)
    points = calibration_points(task)
    names = list(points)
    per_hold = np.full(len(names), readings // len(names))
    per_hold[: readings % len(names)] += 1
    q_grid = _quat(rot_z(task.yaw))
    dt = 1.0 / noise.rate_hz
    t_parts, pose_parts, name_parts, holds = [], [], [], []
    t0 = 0.0
    for name, m in zip(names, per_hold, strict=True):
        q_err = _small_rotations(rng_motion, 1, np.deg2rad(hold_rotation_deg))[0]
        q = normalize_quat(quat_mul(q_err, q_grid))
        holds.append((t0, name))
        t_parts.append(t0 + np.arange(m) * dt)
        pose_parts.append(np.tile(np.concatenate([points[name], q]), (m, 1)))
        name_parts.append(np.full(m, name))
        t0 = t0 + m * dt + float(rng_motion.uniform(4.0, 8.0))
    pose_world = np.vstack(pose_parts)
    room = room_seed_for(site) if room_seed is None else int(room_seed)
    pose_dtec, _, outlier = track(
        pose_world, rng_noise, noise, dtec, room, glitch_rate=outlier_rate, dropout_rate=0.0
    )
    started = _start_time(rng_clock)
    meta: dict[str, object] = {
        "site": site,
        "seed": seed if isinstance(seed, int) else None,
        "room_seed": room,
        "tile": task.tile,
        "location": [float(v) for v in task.location],
        "software_version": hil.__version__,
        "rate_hz": float(noise.rate_hz),
        "recorded_at": started.isoformat().replace("+00:00", "Z"),
        "start_ns": int(started.timestamp()) * 1_000_000_000,
    }
    return CalibrationRecording(
        t=np.concatenate(t_parts),
        pose_dtec=pose_dtec,
        point_name=np.concatenate(name_parts),
        reference={k: np.asarray(v, dtype=float) for k, v in points.items()},
        holds=holds,
        pose_world=pose_world,
        outlier=outlier,
        task=task,
        meta=meta,
    )
