"""The building model: `hil bim make` writes an IFC4 ceiling that ifcopenshell reads back with the
entities and properties a site's BIM would have; `hil task --ifc` derives the task from it, and
every bad model or id is one line naming the file and the reason, before anything runs."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("ifcopenshell")

from hil.bim import DEFAULT_DESIGN, BimError, CeilingDesign, read_ifc, sample_model, write_ifc
from hil.task import ORIGINAL_LOCATION, TILES

PROJECT = Path(__file__).resolve().parents[1]


def hil(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).with_name("hil")
    return subprocess.run([str(exe), *args], cwd=cwd, capture_output=True, text=True, timeout=300)


def test_written_model_has_the_entities_and_properties(tmp_path: Path) -> None:
    import ifcopenshell
    import ifcopenshell.util.element as elements

    design = CeilingDesign(rows=2, cols=3, tile="1x1", material="gypsum", covered=("C-02",), first_tag=40)
    write_ifc(design, tmp_path / "c.ifc")
    model = ifcopenshell.open(str(tmp_path / "c.ifc"))
    assert model.schema == "IFC4"
    assert [s.Name for s in model.by_type("IfcBuildingStorey")] == ["Level 1"]
    tiles = model.by_type("IfcCovering")
    assert len(tiles) == 6 and {t.PredefinedType for t in tiles} == {"CEILING"}
    assert len(model.by_type("IfcMember")) == (2 + 1) + (3 + 1)  # row edges + column edges
    by_id = {elements.get_psets(t)["HIL_CeilingCell"]["GridId"]: t for t in tiles}
    assert sorted(by_id) == [f"C-0{k}" for k in range(1, 7)]
    t5 = by_id["C-05"]
    psets = elements.get_psets(t5)
    assert psets["HIL_CeilingCell"]["TagId"] == 44 and psets["HIL_CeilingCell"]["TagFamily"] == "tag36h11"
    assert psets["Pset_CoveringCommon"]["Status"] == "NEW"
    assert elements.get_psets(by_id["C-02"])["Pset_CoveringCommon"]["Status"] == "EXISTING"
    assert elements.get_material(t5).Name == "gypsum"
    assert psets["Qto_CoveringBaseQuantities"]["Width"] == pytest.approx(TILES["1x1"].thickness)
    assert elements.get_container(t5).Name == "Level 1"
    assert t5.Representation is not None


def test_every_cell_of_the_sample_model_is_at_its_design_location() -> None:
    """The shipped sample is what the code writes today, and each cell reads back where designed."""
    design = DEFAULT_DESIGN
    model = read_ifc(sample_model())
    assert len(model.cells) == design.rows * design.cols
    for want, got in zip(design.cells(), model.cells, strict=True):
        assert got.grid_id == want.grid_id and got.tag_id == want.tag_id and got.tile == want.tile
        assert math.dist(got.location, want.location) < 1e-9, got.grid_id
        assert math.dist(got.tag_position, want.tag_position) < 1e-9
        assert got.covered == want.covered and got.material == want.material
    assert model.cell("C-06").location == pytest.approx(ORIGINAL_LOCATION, abs=1e-9)
    assert model.cell(tag=6).grid_id == "C-06"


def test_the_sample_model_is_rebuilt_byte_for_byte(tmp_path: Path) -> None:
    write_ifc(DEFAULT_DESIGN, tmp_path / "again.ifc")
    assert (tmp_path / "again.ifc").read_bytes() == sample_model().read_bytes()


def test_bad_models_and_ids_name_the_file_and_the_reason(tmp_path: Path) -> None:
    import ifcopenshell
    import ifcopenshell.api
    import ifcopenshell.guid

    model = read_ifc(sample_model())
    with pytest.raises(BimError, match=r"no cell 'C-99' \(cells C-01, C-02, C-03, \.\.\., C-12"):
        model.cell("C-99")
    with pytest.raises(BimError, match="no cell has tag 99"):
        model.cell(tag=99)
    with pytest.raises(BimError, match="cell C-02 is already covered"):
        model.open_cell("C-02")

    garbage = tmp_path / "garbage.ifc"
    garbage.write_text("ISO-10303-21;\nthis is not a model\n")
    with pytest.raises(BimError, match=r"garbage\.ifc: not a readable IFC file"):
        read_ifc(garbage)
    with pytest.raises(BimError, match=r"missing\.ifc: no such file"):
        read_ifc(tmp_path / "missing.ifc")

    old = ifcopenshell.file(schema="IFC2X3")  # an IFC2X3 root entity needs an owner history: made bare
    old.create_entity("IfcProject", GlobalId=ifcopenshell.guid.new(), Name="old")
    old.write(str(tmp_path / "old.ifc"))
    with pytest.raises(BimError, match=r"old\.ifc: IFC schema IFC2X3 is not supported \(need IFC4\)"):
        read_ifc(tmp_path / "old.ifc")

    empty = ifcopenshell.file(schema="IFC4")
    ifcopenshell.api.run("root.create_entity", empty, ifc_class="IfcProject", name="empty")
    empty.write(str(tmp_path / "empty.ifc"))
    with pytest.raises(BimError, match=r"empty\.ifc: no ceiling cells"):
        read_ifc(tmp_path / "empty.ifc")

    twice = CeilingDesign(rows=1, cols=2)
    write_ifc(twice, tmp_path / "twice.ifc")
    text = (tmp_path / "twice.ifc").read_text().replace("'C-02'", "'C-01'")
    (tmp_path / "twice.ifc").write_text(text)
    with pytest.raises(BimError, match=r"cell ids \['C-01'\] are given to more than one cell"):
        read_ifc(tmp_path / "twice.ifc")


def test_task_from_the_model_refuses_before_running_anything(tmp_path: Path) -> None:
    """Identification errors are one line with exit 2 or 1; no task directory is created."""
    shutil.copy(PROJECT / "params.yaml", tmp_path / "params.yaml")
    ifc = str(sample_model())
    cases = [
        (["--ifc", ifc], "give --cell ID or --tag N"),
        (["--cell", "C-06"], "--cell and --tag need --ifc"),
        (["--ifc", ifc, "--cell", "C-99"], "no cell 'C-99'"),
        (["--ifc", ifc, "--tag", "3"], "cell C-03 is already covered"),
        (["--ifc", ifc, "--cell", "C-06", "--location", "2.96", "1.5", "2.0"], "is 10.0 mm from cell C-06"),
        (["--ifc", ifc, "--cell", "C-06", "--tile", "1x1"], "differs from cell C-06's tile"),
        (["--ifc", str(tmp_path / "nope.ifc"), "--cell", "C-06"], "nope.ifc: no such file"),
    ]
    for args, want in cases:
        r = hil("task", *args, cwd=tmp_path)
        assert r.returncode in (1, 2), (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and want in lines[0], (args, r.stderr)
    assert not (tmp_path / "data").exists()


def test_bim_make_and_cells_from_the_command_line(tmp_path: Path) -> None:
    r = hil("bim", "make", "--out", "c.ifc", "--rows", "1", "--cols", "2", "--covered", "", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "2 cells (0 covered)" in r.stdout
    r = hil("bim", "cells", "c.ifc", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rows = r.stdout.strip().splitlines()[1:]
    assert [x.split()[0] for x in rows] == ["C-01", "C-02"] and all("open" in x for x in rows)
