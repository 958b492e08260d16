"""Motion of the simulated worker: the insert geometry and the primitive segment builders.

Why the motion looks the way it does (geometry forced): a 2x2 tile (0.603 m) is wider than the
0.586 m opening along both grid axes, so tilting about a grid-aligned edge never lets it pass. The
worker yaws the tile ~45 deg to the grid, tilts it about one of its own edges and slides it *in its
own plane* up through the opening: the plate's plane is fixed during the slide, so its intersection
with the flange plane is a fixed chord (0.603 m long, plus the thickness/sin(tilt) width) lying along
the opening's 0.829 m diagonal. :func:`insert_margin` gives the clearance of that chord, for the
inflated (1 cm) collider, over the whole flange + web band; :func:`passing_tilt_range` the tilts a
careful worker uses; :func:`plan_insert` the via-points of tilt + insert (:class:`InsertPlan`).

Segments: a primitive is a :data:`PoseFn`, progress ``s (m,)`` in [0, 1] -> world poses ``(m, 7)``,
built from minimum-jerk moves (:func:`_move`), rigid turns about a line (:func:`_pivot`), two such
joined at rest (:func:`_chain`) and still holds (:func:`_dwell`); :func:`_sample` evaluates a list of
them on the tracker clock. :class:`_Style` holds one worker's habits for one demonstration.

Frames and units: metres, radians, seconds; poses ``(x, y, z, qx, qy, qz, qw)`` (scalar-last);
rotations ``(3, 3)``. The insert geometry is in the cell frame ``T_world_cell(i)`` (origin at cell
``i``'s centre on the flange plane, grid axes; see :mod:`hil.task`), segments in the world frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import NDArray

from hil.capture.collision import COLLIDER_INFLATE_M
from hil.geometry import (
    Array,
    axis_angle_to_quat,
    matrix_to_quat,
    normalize_quat,
    quat_mul,
    quat_to_matrix,
    rot_z,
    slerp,
)
from hil.task import FLANGE_THICKNESS, FLANGE_WIDTH, WEB_HEIGHT, WEB_THICKNESS, TileSpec

# Human imprecision budget on the insert path (how far a careful worker strays from the ideal
# chord), used to pick tilt angles that keep the inflated collider clear.
_YAW_ERR_MAX = np.deg2rad(1.0)
_CHORD_ERR_MAX = 0.003
_SAFETY_M = 0.003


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
    lo: float = np.deg2rad(1.0)
    hi: float = np.deg2rad(89.0)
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
    R_pre, R_tilt, u, w, slide = _insert_axes(a, yaw, lead)
    p0 = _chord_point(spec, a, u, w, chord_offset, axis_offset)
    c_start, c_end = _slide_ends(spec, a, p0, slide, clear_below, clear_above)
    edge = c_start - (spec.side / 2) * slide
    # The tile tilts about its own centre line, already at the insert's start height: the staging
    # stays within ``clear_below`` + the tilted half-height under the grid (pivoting on the lower edge
    # would stage it ``h sin(tilt)`` lower, where the arm under it runs out of joint range).
    c_pre = c_start.copy()
    c_turn, pivot = _turn_point(c_start, c_end, R_tilt[:, 2], w, turn)
    return InsertPlan(
        a, float(yaw), lead, R_pre, R_tilt, u, slide, edge, c_pre, c_start, c_end, c_turn, pivot
    )


def _insert_axes(tilt: float, yaw: float, lead: int) -> tuple[Array, Array, Array, Array, Array]:
    """``(R_pre, R_tilt, u, w, slide)`` of an insert (cell frame): the yawed and the tilted rotation
    ``(3, 3)``, the horizontal tilt axis ``u``, the horizontal direction ``w`` the leading edge points
    to and the in-plane slide direction (``(3,)`` unit vectors each)."""
    R_pre = rot_z(yaw)
    u = R_pre[:, 0]
    w = lead * R_pre[:, 1]
    R_axis = quat_to_matrix(axis_angle_to_quat(u, lead * tilt))
    return R_pre, R_axis @ R_pre, u, w, R_axis @ w  # slide = cos(tilt) w + sin(tilt) z


def _chord_point(
    spec: TileSpec, tilt: float, u: Array, w: Array, chord_offset: float, axis_offset: float
) -> Array:
    """``(3,)`` a point of the plate's mid-plane on the flange plane (z = 0), cell frame (m).

    The swept cross-section is centred between the flange limit (low side) and the web limit (high
    side), then moved ``chord_offset`` across and ``axis_offset`` along the opening's diagonal.
    """
    a_f, a_w = _chord_limits(spec, COLLIDER_INFLATE_M)
    s0: float = 0.5 * (a_w - a_f - (WEB_HEIGHT - FLANGE_THICKNESS) / np.tan(tilt)) + chord_offset
    return s0 * w + axis_offset * u


def _slide_ends(
    spec: TileSpec, tilt: float, p0: Array, slide: Array, clear_below: float, clear_above: float
) -> tuple[Array, Array]:
    """``(c_start, c_end)`` tile centres ``(3,)`` on the slide line through ``p0``: the tile's top
    ``clear_below`` under the flanges, and its lowest edge ``clear_above`` over the web tops."""
    h, ht = spec.side / 2, spec.thickness / 2
    extent = h * np.sin(tilt) + ht * np.cos(tilt)  # half the tilted tile's height
    z_start = -FLANGE_THICKNESS - clear_below - extent
    z_end = WEB_HEIGHT + clear_above + extent
    return p0 + (z_start / np.sin(tilt)) * slide, p0 + (z_end / np.sin(tilt)) * slide


def _turn_point(c_start: Array, c_end: Array, n: Array, w: Array, turn: float) -> tuple[Array, Array]:
    """``(c_turn, pivot)`` ``(3,)``: the tile centre on the slide whose normal line (unit ``n``) meets
    the height :data:`PIVOT_Z_M` ``turn`` m from the cell centre along ``w``, and that meeting point."""

    def crossing(c: Array) -> Array:
        return cast(Array, c - ((c[2] - PIVOT_Z_M) / n[2]) * n)

    # The normal line through c_start + k slide meets z = PIVOT_Z_M at a w-coordinate linear in k.
    x0, x1 = crossing(c_start) @ w, crossing(c_end) @ w
    k = (turn - x0) / (x1 - x0)
    if not 0.0 < k <= 1.0:
        raise ValueError(
            f"turn={turn:.3f} m is not on the slide (its normal line spans {x0:.3f}..{x1:.3f} m)"
        )
    c_turn = c_start + k * (c_end - c_start)
    return c_turn, crossing(c_turn)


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


def _draw_plan(rng: np.random.Generator, spec: TileSpec, style: _Style, poor: str | None) -> InsertPlan:
    """The insert a worker with ``style`` makes (cell frame): a tilt in :func:`passing_tilt_range` and
    chord, axis and yaw errors within the imprecision budget. ``poor`` ``"shallow"`` tilts too little
    for the chord to fit the opening, ``"offset"`` moves the plate plane off the opening's diagonal."""
    lo, hi = passing_tilt_range(spec)
    tilt = float(rng.uniform(lo, hi))
    chord = float(rng.uniform(-_CHORD_ERR_MAX, _CHORD_ERR_MAX))
    axis = float(rng.uniform(-_CHORD_ERR_MAX, _CHORD_ERR_MAX))
    if poor == "shallow":  # too little tilt: the chord cannot fit the opening
        tilt = _solve_tilt(spec, float(rng.uniform(-0.02, -0.006)))
    elif poor == "offset":  # the plate plane misses the opening's diagonal
        m = insert_margin(spec, tilt)
        chord = float(rng.choice([1.0, -1.0]) * (m + rng.uniform(0.01, 0.03)))
    yaw = style.insert_yaw + float(rng.uniform(-_YAW_ERR_MAX, _YAW_ERR_MAX))
    return plan_insert(
        spec,
        tilt,
        yaw,
        style.lead,
        chord_offset=chord,
        axis_offset=axis,
        clear_below=float(rng.uniform(0.03, 0.06)),
        clear_above=float(rng.uniform(0.025, 0.045)),
        turn=float(rng.uniform(*TURN_RANGE_M)),
    )


def _quat(R: Array) -> Array:
    return matrix_to_quat(R)


def _pose(p: Array, q: Array) -> Array:
    return np.concatenate([p, q])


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
