"""Federated datasets: task-parameter transforms and dataset assembly from the lake.

Frames: ``world`` (z up, metres), a demo's own task cells (``Task.T_world_cell``), the target task's
cells. Poses are ``(n, 7)`` ``(x, y, z, qx, qy, qz, qw)``, quaternions scalar-last.

Task-parameter transforms map a demonstration recorded at a source task to a target task:

- ``eq1`` -- the paper's Eq. 1: translate by new minus old location (upper-left cell corner),
  ``T = translate(target.location - source.location)``;
- ``se3`` -- the general rigid map between the two grids, ``T = T_world_grid(target) @
  inv(T_world_grid(source))``: handles rotated grids; for equal yaw it *is* Eq. 1 (tested).

Tile size is a task parameter carried with every demonstration: the target task for a demo keeps
the demo's own tile size and cell count, and takes the dataset's target location and yaw (a 1x1
demo stays a 1x1 demo, placed at the target; ``tile_side`` tells the learner which it is).
Segments are stored in the target cell frame of the demo's own cell index, so a learned skill does
not depend on where the cell is.

Assembly per demo (vectorised over all demos of a dataset with numpy/pandas): ingested DTEC table ->
calibration of the demo's own site (``T_world_dtec`` + correction of that room; the demo's ``site``
comes from the lake catalog) -> world -> smoothing (``trajectory.filter``) -> segment by primitive
label (with the cell index for multi-cell tasks) -> resample every segment to
``trajectory.steps_per_primitive`` steps -> target cell frame. Poor demos (any collision flag) are
left out; a transformed demo is admitted only if the tile, inflated by ``assemble.clearance_m``
before ``lower`` (un-inflated during ``lower``/``release``), stays clear of the target grid's
T-bars; an optional ``admit`` callable adds further checks (e.g. a robot simulation). The check runs
on the measured (calibrated, smoothed) poses, which sit 1-3 mm off the truth near the grid: the
training environment's 1 cm collider flags contact on the true pose, so asking the measured pose for
the full 1 cm would reject good demonstrations that passed within a few mm of that margin. Resting on
the flanges during ``lower``/``release`` is allowed ``assemble.contact_tol_m`` of penetration. Demos without primitive labels are labelled by a
:class:`hil.trajectory.PrimitiveHMM` fitted on the dataset's labelled demos. The ingested table is
streamed in batches of 1,000 whole demos and the segments are written batch by batch
(:mod:`hil.federated.stream`): memory is bounded by the batch, not by the lake, and the cost per demo
stays flat.

A demonstration that needs calibrating (every one that is not poor) from a site without a
calibration, or without a site at all, is an :class:`AssemblyError` naming the demos and sites:
another room's calibration would leave it several mm off (the room distortion differs), and leaving
it out silently would change the dataset without anyone noticing. The manifest records each demo's
calibration id and the calibrations used per site.

Modules: :mod:`~hil.federated.transforms` (task-parameter transforms, :class:`AssemblyError`),
:mod:`~hil.federated.grid` (grid clearance), :mod:`~hil.federated.selection` (which demos, their
tasks and site calibrations), :mod:`~hil.federated.segments` (segments in the target cell frame),
:mod:`~hil.federated.stream` (streamed reading, the segment sink), :mod:`~hil.federated.assembly`
(the per-batch processing, :func:`assemble_dataset`,
:func:`write_dataset`, the stage entry :func:`run_assemble`). Everything public is re-exported here.
"""

from hil.federated.assembly import (
    CONTEXT,
    FEATURES,
    UNINFLATED,
    AdmitFn,
    assemble_dataset,
    run_assemble,
    write_dataset,
)
from hil.federated.grid import (
    tiles_hit_grid,
)
from hil.federated.segments import (
    assign_cells,
    segment_table,
)
from hil.federated.selection import (
    SiteCalibrations,
    dataset_queries,
    select_demos,
    site_calibrations,
    source_task,
)
from hil.federated.transforms import (
    AssemblyError,
    apply_transform,
    eq1_transform,
    se3_transform,
    target_task_for,
    task_transform,
    transform_record,
)

__all__ = [
    "CONTEXT",
    "FEATURES",
    "UNINFLATED",
    "AdmitFn",
    "AssemblyError",
    "SiteCalibrations",
    "apply_transform",
    "assemble_dataset",
    "assign_cells",
    "dataset_queries",
    "eq1_transform",
    "run_assemble",
    "se3_transform",
    "segment_table",
    "select_demos",
    "site_calibrations",
    "source_task",
    "target_task_for",
    "task_transform",
    "tiles_hit_grid",
    "transform_record",
    "write_dataset",
]
