"""Task identification from a building model: the ceiling's design (:mod:`hil.bim.design`) and its
IFC4 model (:mod:`hil.bim.ifc`), from which ``hil task --ifc`` reads a task."""

from __future__ import annotations

from pathlib import Path

from hil.bim.design import DEFAULT_DESIGN, CeilingDesign, Cell
from hil.bim.ifc import BimError, CeilingModel, read_ifc, write_ifc

__all__ = [
    "DEFAULT_DESIGN",
    "BimError",
    "CeilingDesign",
    "CeilingModel",
    "Cell",
    "read_ifc",
    "sample_model",
    "write_ifc",
]


def sample_model() -> Path:
    """The sample building model shipped with the package: :data:`DEFAULT_DESIGN` written by
    :func:`write_ifc` (``hil bim make`` with no options writes the same file)."""
    return Path(__file__).resolve().parent / "ceiling.ifc"
