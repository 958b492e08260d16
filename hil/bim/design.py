"""A suspended ceiling as designed: a grid of cells, each with its tile and the AprilTag beside it.

This is what a building model says about a ceiling, in the project's own terms (world frame, z up,
metres; a cell located by its upper-left corner as in :mod:`hil.task`). :mod:`hil.bim.ifc` writes a
design to IFC4 and reads one back from any IFC4 model that follows the same conventions.

Cells are numbered row by row from the upper-left corner of the grid (row 0 is the row with the
largest y; column 0 the smallest x): ``C-01, C-02, ...``. The AprilTag of cell ``k`` has id
``first_tag + k - 1`` (family tag36h11). It hangs level and face down ``TAG_DROP_M`` below the
flange plane, at the middle of the cell's -y edge, on the T-bar between the cell and the next row:
the one place beside a cell that is not also beside its row neighbours.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hil.task import Task, tile_spec

Vec3 = tuple[float, float, float]

TAG_FAMILY = "tag36h11"
TAG_SIZE_M = 0.08  # side of the tag's black square
TAG_DROP_M = 0.004  # below the flange plane: the tag plate is clipped under the T-bar's flange
DEFAULT_MATERIAL = "mineral fibre"
# site-a's room, where the default tasks are (hil.task.ORIGINAL_LOCATION is its cell C-06)
DEFAULT_ORIGIN: Vec3 = (2.3404, 2.1096, 2.0)
DEFAULT_ROWS, DEFAULT_COLS = 3, 4
DEFAULT_COVERED = ("C-01", "C-02", "C-03", "C-04")  # the row along the wall is done


def _um(v: tuple[float, float, float]) -> Vec3:
    """``v`` rounded to micrometres: a building model's dimensions, not float noise."""
    return (round(v[0], 6), round(v[1], 6), round(v[2], 6))


def cell_id(index: int) -> str:
    """``C-01`` for ``index`` 1 (ids are 1-based, two digits at least)."""
    return f"C-{index:02d}"


@dataclass(frozen=True)
class Cell:
    """One cell of a ceiling: its id, grid position, where it is, what goes in it, its tag."""

    grid_id: str
    row: int
    col: int
    location: Vec3  # upper-left corner on the flange plane, world frame (m)
    tile: str
    material: str
    tag_id: int
    tag_position: Vec3  # centre of the tag, world frame (m); the tag faces down (-z)
    covered: bool = False

    @property
    def task(self) -> Task:
        """The task of installing this cell's tile."""
        return Task(self.location, self.tile)

    @property
    def center(self) -> Vec3:
        c = self.task.cell_center()
        return (float(c[0]), float(c[1]), float(c[2]))


@dataclass(frozen=True)
class CeilingDesign:
    """A rectangular ceiling grid of ``rows`` x ``cols`` cells of one tile size, aligned with the
    world axes; ``origin`` is the upper-left corner of cell C-01 on the flange plane."""

    origin: Vec3 = DEFAULT_ORIGIN
    rows: int = DEFAULT_ROWS
    cols: int = DEFAULT_COLS
    tile: str = "2x2"
    material: str = DEFAULT_MATERIAL
    covered: tuple[str, ...] = ()
    first_tag: int = 1
    name: str = "ceiling"
    storey: str = "Level 1"
    extras: dict[str, str] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        tile_spec(self.tile)
        if self.rows < 1 or self.cols < 1:
            raise ValueError(
                f"a ceiling needs at least one row and one column, got {self.rows} x {self.cols}"
            )
        if not self.first_tag >= 0 or self.first_tag + self.rows * self.cols - 1 > 586:
            raise ValueError(
                f"tag ids {self.first_tag}..{self.first_tag + self.rows * self.cols - 1} do not fit "
                f"{TAG_FAMILY} (ids 0..586)"
            )
        ids = set(cell_ids(self.rows, self.cols))
        unknown = sorted(set(self.covered) - ids)
        if unknown:
            raise ValueError(f"covered cells {unknown} are not in a {self.rows} x {self.cols} grid")

    def cells(self) -> list[Cell]:
        pitch = tile_spec(self.tile).pitch
        x0, y0, z = self.origin
        out = []
        for r in range(self.rows):
            for c in range(self.cols):
                k = r * self.cols + c + 1
                loc = _um((x0 + c * pitch, y0 - r * pitch, z))
                tag = _um((loc[0] + pitch / 2, loc[1] - pitch, z - TAG_DROP_M))
                gid = cell_id(k)
                out.append(
                    Cell(
                        gid,
                        r,
                        c,
                        loc,
                        self.tile,
                        self.material,
                        self.first_tag + k - 1,
                        tag,
                        gid in self.covered,
                    )
                )
        return out


def cell_ids(rows: int, cols: int) -> list[str]:
    """The cell ids of a ``rows`` x ``cols`` grid, row by row."""
    return [cell_id(k + 1) for k in range(rows * cols)]


# The sample model's design: site-a's room with its wall-side row already covered.
DEFAULT_DESIGN = CeilingDesign(covered=DEFAULT_COVERED)
