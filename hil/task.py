"""The ceiling-grid task: grid cells, tile sizes, T-bar geometry and targets.

Frames and units: world frame, z up, metres. A task cell is given, as in the paper, by its
*upper-left corner* in plan view: the corner with the smallest x and the largest y. The cell spans
``x in [x0, x0 + pitch]`` and ``y in [y0 - pitch, y0]``; ``z`` is the height of the flanges' top
surface, on which a tile rests. Multi-tile tasks put cells in a row along +x.

The cell frame ``T_world_cell`` has its origin at the cell centre on the flange plane and the world's
axes (or the grid's yaw, for rotated grids). A tile resting in its cell has its centre at
``(0, 0, thickness / 2)`` in the cell frame, level.

T-bar cross-section (one bar on every cell edge): a horizontal flange ``flange_width`` wide and
``flange_thickness`` thick whose top is at the flange plane, and a vertical web ``web_thickness`` wide
and ``web_height`` tall on the flange's centre line. The clear opening between flanges is
``pitch - flange_width`` (0.586 m for 2x2), smaller than a 2x2 tile (0.603 m): the tile must be tilted
to pass up through the grid. Between webs there is ``pitch - web_thickness - side`` of slack.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import cast

import numpy as np

from hil.geometry import Array, make_transform, rot_z, se3_inv

FLANGE_WIDTH = 0.0238  # 15/16 in
FLANGE_THICKNESS = 0.002
WEB_HEIGHT = 0.0381  # 1.5 in main tee
WEB_THICKNESS = 0.002


@dataclass(frozen=True)
class TileSpec:
    """A tile size: the grid pitch it needs and the tile's own dimensions (metres, kg)."""

    name: str
    pitch: float
    side: float
    thickness: float
    mass: float

    @property
    def opening(self) -> float:
        """Clear opening between flanges of one cell (m)."""
        return self.pitch - FLANGE_WIDTH

    @property
    def min_tilt(self) -> float:
        """Smallest tilt (rad) about one tile axis at which the tile's width fits the opening."""
        # side*cos(a) + thickness*sin(a) <= opening; solve by bisection (monotone on [0, pi/2]).
        lo, hi = 0.0, np.pi / 2
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if self.side * np.cos(mid) + self.thickness * np.sin(mid) <= self.opening:
                hi = mid
            else:
                lo = mid
        return hi


TILES: dict[str, TileSpec] = {
    "2x2": TileSpec("2x2", pitch=0.6096, side=0.603, thickness=0.016, mass=2.0),
    "1x1": TileSpec("1x1", pitch=0.3048, side=0.299, thickness=0.016, mass=0.6),
}


def tile_spec(name: str) -> TileSpec:
    """The :class:`TileSpec` named ``name``; a clear error for unknown sizes."""
    try:
        return TILES[name]
    except KeyError:
        raise ValueError(f"tile must be one of {sorted(TILES)}, got {name!r}") from None


@dataclass(frozen=True)
class Box:
    """An axis-aligned (in the grid frame) box: centre and half extents, metres, world frame + yaw."""

    center: tuple[float, float, float]
    half_extents: tuple[float, float, float]
    yaw: float = 0.0


@dataclass(frozen=True)
class Task:
    """A ceiling-tile task: where the cell(s) are and which tile goes in.

    ``location`` is the upper-left corner of the first cell (see module docstring); ``n_cells`` cells
    lie in a row along the grid's +x; ``yaw`` rotates the whole grid about the corner (rad).
    """

    location: tuple[float, float, float]
    tile: str = "2x2"
    n_cells: int = 1
    yaw: float = 0.0
    margin_cells: int = 1
    extras: dict[str, str] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        tile_spec(self.tile)
        if len(self.location) != 3 or not all(np.isfinite(self.location)):
            raise ValueError(f"location must be three finite numbers, got {self.location!r}")
        if self.n_cells < 1:
            raise ValueError(f"n_cells must be >= 1, got {self.n_cells}")

    @property
    def spec(self) -> TileSpec:
        return tile_spec(self.tile)

    @property
    def T_world_grid(self) -> Array:
        """Grid frame: origin at the upper-left corner of cell 0, axes rotated by ``yaw``."""
        return make_transform(rot_z(self.yaw), self.location)

    def T_world_cell(self, i: int = 0) -> Array:
        """Frame of cell ``i``: origin at its centre on the flange plane (see module docstring)."""
        p = self.spec.pitch
        return self.T_world_grid @ make_transform(t=[(i + 0.5) * p, -0.5 * p, 0.0])

    def T_cell_world(self, i: int = 0) -> Array:
        return se3_inv(self.T_world_cell(i))

    def cell_center(self, i: int = 0) -> Array:
        """Centre of cell ``i`` on the flange plane, world frame ``(3,)``."""
        return self.T_world_cell(i)[:3, 3].copy()

    def target_pose(self, i: int = 0) -> Array:
        """World pose ``(7,)`` of a tile resting in cell ``i``: centre at thickness/2 above the flanges."""
        from hil.geometry import matrix_to_pose

        T = self.T_world_cell(i) @ make_transform(t=[0.0, 0.0, self.spec.thickness / 2])
        return matrix_to_pose(T)

    def as_dict(self) -> dict[str, object]:
        return {
            "location": [float(v) for v in self.location],
            "tile": self.tile,
            "n_cells": self.n_cells,
            "yaw": float(self.yaw),
        }

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> Task:
        loc = d["location"]
        assert isinstance(loc, (list, tuple))
        return cls(
            location=(float(loc[0]), float(loc[1]), float(loc[2])),
            tile=str(d.get("tile", "2x2")),
            n_cells=int(d.get("n_cells", 1)),  # type: ignore[call-overload]
            yaw=float(d.get("yaw", 0.0)),  # type: ignore[arg-type]
        )

    def tbars(self) -> list[Box]:
        """Collision boxes of every T-bar (flange + web) around the task cells, world frame.

        Covers the task's cells plus ``margin_cells`` of neighbouring cells on every side, so the
        tile's transit near the grid meets real geometry. Returns flanges then webs.
        """
        p = self.spec.pitch
        m = self.margin_cells
        nx, ny = self.n_cells + 2 * m, 1 + 2 * m
        x_lines = [(-m + k) * p for k in range(nx + 1)]  # bars parallel to grid y
        y_lines = [(m - k) * p for k in range(ny + 1)]  # bars parallel to grid x (y <= 0 side)
        x_lo, x_hi = x_lines[0], x_lines[-1]
        y_lo, y_hi = y_lines[-1], y_lines[0]
        boxes_grid: list[tuple[tuple[float, float, float], tuple[float, float, float]]] = []
        fz = -FLANGE_THICKNESS / 2
        wz = WEB_HEIGHT / 2
        fw, ft, wt, wh = FLANGE_WIDTH / 2, FLANGE_THICKNESS / 2, WEB_THICKNESS / 2, WEB_HEIGHT / 2
        for x in x_lines:
            boxes_grid.append(((x, (y_lo + y_hi) / 2, fz), (fw, (y_hi - y_lo) / 2 + fw, ft)))
        for y in y_lines:
            boxes_grid.append((((x_lo + x_hi) / 2, y, fz), ((x_hi - x_lo) / 2 + fw, fw, ft)))
        for x in x_lines:
            boxes_grid.append(((x, (y_lo + y_hi) / 2, wz), (wt, (y_hi - y_lo) / 2 + wt, wh)))
        for y in y_lines:
            boxes_grid.append((((x_lo + x_hi) / 2, y, wz), ((x_hi - x_lo) / 2 + wt, wt, wh)))
        T = self.T_world_grid
        out = []
        for c, h in boxes_grid:
            cw = T[:3, :3] @ np.asarray(c) + T[:3, 3]
            out.append(Box(center=(float(cw[0]), float(cw[1]), float(cw[2])), half_extents=h, yaw=self.yaw))
        return out


# The paper's two task locations (upper-left corner of the cell), metres.
ORIGINAL_LOCATION = (2.95, 1.5, 2.0)
NEW_LOCATION = (3.5, 1.5, 2.0)


def tile_corners(pose: Array, spec: TileSpec, inflate: float = 0.0) -> Array:
    """The 8 corners ``(8, 3)`` of a tile box at world ``pose`` ``(7,)``, optionally inflated (m)."""
    from hil.geometry import quat_to_matrix

    h = np.array([spec.side / 2 + inflate, spec.side / 2 + inflate, spec.thickness / 2 + inflate])
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    R = quat_to_matrix(pose[3:7])
    return cast(Array, (signs * h) @ R.T + pose[:3])


def box_box_overlap(
    c1: Array, R1: Array, h1: Array, c2: Array, R2: Array, h2: Array, tol: float = 1e-6
) -> bool:
    """Separating-axis test for two oriented boxes (centres ``(3,)``, rotations ``(3,3)``, half extents).

    Boxes that merely touch (penetration below ``tol`` m) do not count as overlapping, so a tile
    resting on its flanges is not a collision.
    """
    axes = [R1[:, i] for i in range(3)] + [R2[:, i] for i in range(3)]
    for i in range(3):
        for j in range(3):
            a = np.cross(R1[:, i], R2[:, j])
            n = np.linalg.norm(a)
            if n > 1e-9:
                axes.append(a / n)
    d = c2 - c1
    for a in axes:
        r1 = np.sum(h1 * np.abs(R1.T @ a))
        r2 = np.sum(h2 * np.abs(R2.T @ a))
        if abs(d @ a) > r1 + r2 - tol:
            return False
    return True


def tile_hits_grid(pose: Array, task: Task, inflate: float = 0.0, boxes: list[Box] | None = None) -> bool:
    """Whether a tile at world ``pose`` ``(7,)``, inflated by ``inflate`` m, overlaps any T-bar."""
    from hil.geometry import quat_to_matrix

    spec = task.spec
    c1 = np.asarray(pose[:3], dtype=float)
    R1 = quat_to_matrix(pose[3:7])
    h1 = np.array([spec.side / 2 + inflate, spec.side / 2 + inflate, spec.thickness / 2 + inflate])
    reach = np.linalg.norm(h1)
    for b in boxes if boxes is not None else task.tbars():
        c2 = np.asarray(b.center)
        h2 = np.asarray(b.half_extents)
        if np.linalg.norm(c2 - c1) > reach + np.linalg.norm(h2):
            continue
        if box_box_overlap(c1, R1, h1, c2, rot_z(b.yaw), h2):
            return True
    return False


def calibration_points(task: Task, i: int = 0) -> dict[str, Array]:
    """Reference points for calibration, world frame ``(3,)`` each: cell ``i``'s 4 corners and centre.

    The points lie on the flange plane at the cell's corners (the T-bar crossings) and its centre, as
    in the paper's Table 1 (4 corners + centre of the ceiling grid).
    """
    p = task.spec.pitch
    T = task.T_world_cell(i)
    local = {
        "corner_ul": (-p / 2, p / 2),
        "corner_ur": (p / 2, p / 2),
        "corner_ll": (-p / 2, -p / 2),
        "corner_lr": (p / 2, -p / 2),
        "center": (0.0, 0.0),
    }
    return {k: T[:3, :3] @ np.array([x, y, 0.0]) + T[:3, 3] for k, (x, y) in local.items()}
