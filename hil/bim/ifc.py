"""IFC4 models of a suspended ceiling, written and read with IfcOpenShell.

What a model holds (one storey; world frame = the project's frame, metres):

- a tile per cell: ``IfcCovering`` of type ``CEILING``, placed at the cell centre on the flange
  plane, with a body (the tile, extruded), its material (``IfcMaterial``), its dimensions
  (``Qto_CoveringBaseQuantities``: ``Width`` is the thickness, ``GrossArea`` the face), its state
  (``Pset_CoveringCommon.Status``: ``NEW`` to be installed, ``EXISTING`` installed) and the
  property set ``HIL_CeilingCell`` (``GridId``, ``Row``, ``Column``, ``TagId``, ``TagFamily``,
  ``TagSize``, ``TagX/Y/Z``: the tag's centre, world frame);
- the grid's T-bars: an ``IfcMember`` per main tee (along x, one per row edge) and per cross tee
  (along y, one per column edge).

:func:`write_ifc` gives every entity a GlobalId derived from the design and a fixed time stamp, so
the same design always gives the same file. :func:`read_ifc` reads any IFC4 model with tiles
described this way; what it cannot use is a :class:`BimError` naming the file and the reason.
"""

from __future__ import annotations

import math
import uuid
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.bim.design import TAG_FAMILY, TAG_SIZE_M, CeilingDesign, Cell, _um
from hil.geometry import make_transform, rot_z
from hil.task import FLANGE_WIDTH, TILES, WEB_HEIGHT, tile_spec

CELL_PSET = "HIL_CeilingCell"
TIME_STAMP = "2026-01-01T00:00:00"
_GUID_NAMESPACE = uuid.UUID("6f1c3e52-8f3a-4e1b-9a53-1f1b2d7c9e40")
DIMENSION_TOL_M = 0.002  # a tile's side and thickness match a tile size this closely
LEVEL_TOL_RAD = math.radians(0.1)  # tiles level and the grid along the world axes, this closely


class BimError(ValueError):
    """A building model that cannot be read, or that does not hold what was asked."""


def _guid(design: CeilingDesign, what: str) -> str:
    import ifcopenshell.guid

    return str(ifcopenshell.guid.compress(uuid.uuid5(_GUID_NAMESPACE, f"{design.name}/{what}").hex))


def write_ifc(design: CeilingDesign, path: Path) -> Path:
    """Write ``design`` as an IFC4 model to ``path`` (module docstring); returns ``path``."""
    import ifcopenshell
    import ifcopenshell.api

    run = ifcopenshell.api.run
    model: Any = ifcopenshell.file(schema="IFC4")

    def entity(ifc_class: str, **kw: Any) -> Any:
        return run("root.create_entity", model, ifc_class=ifc_class, **kw)

    project = entity("IfcProject", name=design.name)
    run("unit.assign_unit", model, length={"is_metric": True, "raw": "METERS"})
    model3d = run("context.add_context", model, context_type="Model")
    body = run(
        "context.add_context",
        model,
        context_type="Model",
        context_identifier="Body",
        target_view="MODEL_VIEW",
        parent=model3d,
    )
    site = entity("IfcSite", name="site")
    building = entity("IfcBuilding", name="building")
    storey = entity("IfcBuildingStorey", name=design.storey)
    run("aggregate.assign_object", model, products=[site], relating_object=project)
    run("aggregate.assign_object", model, products=[building], relating_object=site)
    run("aggregate.assign_object", model, products=[storey], relating_object=building)

    def element(ifc_class: str, **kw: Any) -> Any:
        """An element of the storey (contained before it is placed: the placement is then relative
        to the storey's, made once, in file order)."""
        e = entity(ifc_class, **kw)
        run("spatial.assign_container", model, products=[e], relating_structure=storey)
        return e

    material = run("material.add_material", model, name=design.material, category="ceiling tile")

    spec = tile_spec(design.tile)
    h = spec.side / 2
    for cell in design.cells():
        tile = element("IfcCovering", name=f"tile {cell.grid_id}", predefined_type="CEILING")
        run("geometry.edit_object_placement", model, product=tile, matrix=make_transform(t=cell.center))
        rep = run(
            "geometry.add_slab_representation",
            model,
            context=body,
            depth=spec.thickness,
            polyline=[(-h, -h), (h, -h), (h, h), (-h, h), (-h, -h)],
        )
        run("geometry.assign_representation", model, product=tile, representation=rep)
        run("material.assign_material", model, products=[tile], material=material)
        _pset(model, tile, "Pset_CoveringCommon", {"Status": "EXISTING" if cell.covered else "NEW"})
        _pset(
            model,
            tile,
            CELL_PSET,
            {
                "GridId": cell.grid_id,
                "Row": cell.row,
                "Column": cell.col,
                "TagId": cell.tag_id,
                "TagFamily": TAG_FAMILY,
                "TagSize": TAG_SIZE_M,
                "TagX": cell.tag_position[0],
                "TagY": cell.tag_position[1],
                "TagZ": cell.tag_position[2],
            },
        )
        qto = run("pset.add_qto", model, product=tile, name="Qto_CoveringBaseQuantities")
        run(
            "pset.edit_qto",
            model,
            qto=qto,
            properties={"Width": spec.thickness, "GrossArea": spec.side * spec.side},
        )
    _tees(design, element, run, model, body)
    # Every rooted entity (elements and relationships) gets an id from the design and its place in
    # the file, which the same design always gives, instead of a random one.
    for e in model.by_type("IfcRoot"):
        e.GlobalId = _guid(design, f"{e.is_a()}/{e.id()}")
    # IFC sets (the members of a relationship, the units) are written in file order, not in the
    # order of a Python set's hash.
    for e, attr in [
        (r, a) for r in model.by_type("IfcRelationship") for a in ("RelatedElements", "RelatedObjects")
    ] + [(u, "Units") for u in model.by_type("IfcUnitAssignment")]:
        if getattr(e, attr, None):
            setattr(e, attr, sorted(getattr(e, attr), key=lambda x: x.id()))
    model.header.file_name.time_stamp = TIME_STAMP
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    model.write(str(tmp))
    tmp.replace(path)
    return path


def _pset(model: Any, product: Any, name: str, properties: dict[str, Any]) -> None:
    import ifcopenshell.api

    pset = ifcopenshell.api.run("pset.add_pset", model, product=product, name=name)
    ifcopenshell.api.run("pset.edit_pset", model, pset=pset, properties=properties)


def _tees(design: CeilingDesign, element: Any, run: Any, model: Any, body: Any) -> None:
    """The grid's T-bars as ``IfcMember``: main tees along x on every row edge, cross tees along y
    on every column edge; each a bar ``FLANGE_WIDTH`` wide and ``WEB_HEIGHT`` tall above the
    flange plane."""
    pitch = tile_spec(design.tile).pitch
    x0, y0, z = design.origin
    # (name, start of the bar, its direction's yaw, length): main tees run along +x, cross tees
    # along -y (the local x axis turned by -90 degrees)
    bars = [
        (f"main tee {r}", (x0, y0 - r * pitch, z), 0.0, design.cols * pitch) for r in range(design.rows + 1)
    ]
    bars += [
        (f"cross tee {c}", (x0 + c * pitch, y0, z), -math.pi / 2, design.rows * pitch)
        for c in range(design.cols + 1)
    ]
    for name, start, yaw, length in bars:
        m = element("IfcMember", name=name, predefined_type="MEMBER")
        run("geometry.edit_object_placement", model, product=m, matrix=make_transform(rot_z(yaw), start))
        # a wall representation runs along its local x from the placement, width centred on it
        rep = run(
            "geometry.add_wall_representation",
            model,
            context=body,
            length=length,
            height=WEB_HEIGHT,
            offset=-FLANGE_WIDTH / 2,
            thickness=FLANGE_WIDTH,
        )
        run("geometry.assign_representation", model, product=m, representation=rep)


@dataclass(frozen=True)
class CeilingModel:
    """The cells of a building model, as read by :func:`read_ifc`."""

    path: Path
    cells: tuple[Cell, ...]

    def ids(self) -> list[str]:
        return [c.grid_id for c in self.cells]

    def cell(self, grid_id: str | None = None, tag: int | None = None) -> Cell:
        """The cell with grid id ``grid_id`` or with AprilTag ``tag`` (exactly one of them)."""
        if (grid_id is None) == (tag is None):
            raise BimError("give a cell id or a tag id (one of them)")
        if grid_id is not None:
            hit = [c for c in self.cells if c.grid_id == grid_id]
            what = f"no cell {grid_id!r}"
        else:
            hit = [c for c in self.cells if c.tag_id == tag]
            what = f"no cell has tag {tag}"
        if not hit:
            raise BimError(
                f"{self.path}: {what} (cells {_span(self.ids())}, tags {_span([str(c.tag_id) for c in self.cells])})"
            )
        if len(hit) > 1:
            raise BimError(
                f"{self.path}: {what.replace('no cell', 'several cells')}: {[c.grid_id for c in hit]}"
            )
        return hit[0]

    def open_cell(self, grid_id: str | None = None, tag: int | None = None) -> Cell:
        """:meth:`cell`, which must not be covered yet."""
        c = self.cell(grid_id, tag)
        if c.covered:
            free = [x.grid_id for x in self.cells if not x.covered]
            raise BimError(
                f"{self.path}: cell {c.grid_id} is already covered (Pset_CoveringCommon.Status EXISTING); "
                f"open cells: {_span(free) if free else 'none'}"
            )
        return c


def _span(values: list[str]) -> str:
    if len(values) <= 6:
        return ", ".join(values)
    return f"{', '.join(values[:3])}, ..., {values[-1]}"


def read_ifc(path: Path) -> CeilingModel:
    """The ceiling cells of the IFC4 model at ``path`` (module docstring)."""
    import ifcopenshell
    import ifcopenshell.util.element as elements
    import ifcopenshell.util.placement as placement
    import ifcopenshell.util.unit as units

    path = Path(path)
    if not path.is_file():
        raise BimError(f"{path}: no such file")
    with path.open("rb") as f:  # IfcOpenShell reads a cut-off file as far as it goes, without a word
        f.seek(max(0, path.stat().st_size - 256))
        if b"END-ISO-10303-21;" not in f.read():
            raise BimError(
                f"{path}: not a readable IFC file (truncated: it does not end with END-ISO-10303-21;)"
            )
    try:
        model: Any = ifcopenshell.open(str(path))
    except Exception as e:  # ifcopenshell raises its own error types, and OSError, for unreadable files
        raise BimError(f"{path}: not a readable IFC file ({type(e).__name__}: {e})") from None
    if model.schema != "IFC4":
        raise BimError(f"{path}: IFC schema {model.schema} is not supported (need IFC4)")
    scale = float(units.calculate_unit_scale(model))
    cells = []
    for tile in model.by_type("IfcCovering"):
        if tile.PredefinedType != "CEILING":
            continue
        psets = elements.get_psets(tile)
        props = psets.get(CELL_PSET)
        if props is None:
            continue  # a ceiling covering that is not one of our grid's cells
        name = f"{path}: covering {tile.GlobalId} ({tile.Name})"
        try:
            gid = str(props["GridId"])
            m = np.asarray(placement.get_local_placement(tile.ObjectPlacement), dtype=float)
            m[:3, 3] *= scale
            q = psets.get("Qto_CoveringBaseQuantities", {})
            thickness = float(q["Width"]) * scale
            side = math.sqrt(float(q["GrossArea"])) * scale
            tag_position = tuple(float(props[k]) * scale for k in ("TagX", "TagY", "TagZ"))
            tag_id = int(props["TagId"])
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise BimError(f"{name}: missing or bad property {e}") from None
        tile_name = _tile_size(name, side, thickness)
        _check_level(name, m)
        pitch = TILES[tile_name].pitch
        centre = m[:3, 3]
        location = _um((float(centre[0] - pitch / 2), float(centre[1] + pitch / 2), float(centre[2])))
        mat = elements.get_material(tile)
        status = str(psets.get("Pset_CoveringCommon", {}).get("Status", "NEW")).upper()
        cells.append(
            Cell(
                gid,
                int(props.get("Row", -1)),
                int(props.get("Column", -1)),
                location,
                tile_name,
                str(getattr(mat, "Name", "") or ""),
                tag_id,
                _um((tag_position[0], tag_position[1], tag_position[2])),
                covered=status == "EXISTING",
            )
        )
    if not cells:
        raise BimError(f"{path}: no ceiling cells (IfcCovering CEILING with property set {CELL_PSET})")
    for what, keys in (("cell id", [c.grid_id for c in cells]), ("tag id", [str(c.tag_id) for c in cells])):
        twice = sorted(k for k, n in Counter(keys).items() if n > 1)
        if twice:
            raise BimError(f"{path}: {what}s {twice} are given to more than one cell")
    cells.sort(key=lambda c: (c.row, c.col, c.grid_id))
    return CeilingModel(path, tuple(cells))


def _tile_size(name: str, side: float, thickness: float) -> str:
    for t, spec in TILES.items():
        if abs(spec.side - side) <= DIMENSION_TOL_M and abs(spec.thickness - thickness) <= DIMENSION_TOL_M:
            return t
    sizes = ", ".join(f"{t} ({s.side:.3f} x {s.thickness:.3f} m)" for t, s in TILES.items())
    raise BimError(
        f"{name}: a {side:.3f} m square tile {thickness:.3f} m thick matches no tile size ({sizes})"
    )


def _check_level(name: str, m: Any) -> None:
    """The tile is level and its grid runs along the world axes (as :class:`hil.task.Task` with
    ``yaw=0`` assumes)."""
    tilt = math.acos(max(-1.0, min(1.0, float(m[2, 2]))))
    yaw = math.atan2(float(m[1, 0]), float(m[0, 0]))
    if tilt > LEVEL_TOL_RAD or abs(yaw) > LEVEL_TOL_RAD:
        raise BimError(
            f"{name}: the tile is tilted {math.degrees(tilt):.2f} deg and turned {math.degrees(yaw):.2f} deg; "
            "only level grids along the world axes are supported"
        )
