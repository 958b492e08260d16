"""Calibration: the transform ``T_world_dtec`` from the training environment's frame to the world.

Inputs are calibration readings: the tracker is held in a jig at known reference points (a grid
cell's 4 corners and its centre, :func:`hil.task.calibration_points`), with a known orientation
(level, grid-aligned) up to a small jig error. Readings are tracker poses ``pose_dtec (m, 7)`` in the
DTEC frame (already mapped Unity -> ROS by :mod:`hil.geometry`), each tagged with the name of the
point it was recorded at. Units: metres; quaternions scalar-last ``(x, y, z, w)``.

Two methods, same readings, same outlier rejection (per location: median + MAD):

- ``"paper"`` -- the paper's Table 1 as written: for every reading ``k`` at reference pose
  ``T_world_ref`` (reference point + jig orientation) the transform
  ``T_world_dtec_k = T_world_ref @ inv(T_dtec_reading_k)``, averaged per location (translation mean,
  quaternion average) and then across locations. It uses the tracker's orientation, so a fraction of
  a degree of orientation error (jig or tracker) times the ~3 m lever arm from the DTEC origin becomes
  millimetres of position error.
- ``"robust"`` -- ours: a least-squares rigid fit (Kabsch/Umeyama without scale) of all readings'
  positions against their reference points, every location weighted equally, followed by an
  iterative trimmed refit. Orientation readings are not needed, so the lever-arm effect vanishes and
  jitter averages over all readings.

``correction`` (``calibrate.correction``, on by default; method ``"robust+gp"`` in the artifact): the
rigid fit cannot absorb the tracker's smooth room distortion; the correction adds a Gaussian-process
(squared-exponential) interpolation of the rigid fit's residuals at the reference points, applied to
positions in the world frame after the rigid map. Far from the reference points (beyond a few length
scales) it fades to zero, i.e. to the rigid map. The room distortion is a displacement field, so
orientations are mapped by the rigid rotation alone. The correction is a property of one room: it
is fitted from readings in the calibration's room and only helps demonstrations recorded there:
every site gets its own calibration (``site`` in the artifact; the ``calibrate`` stage writes
``data/calibration/<site>.json``, one per site of ``demos.sets``) and assembly maps each
demonstration with the calibration of its own site.
Measured on simulated demonstrations against their noise-free ground truth (``bench/calibration.py``)
it lowers the mean position error in the calibrated room (in most rooms, not all: where it loses,
by a fraction of a millimetre) and, with no distortion, equals the rigid map within the jitter. ``correction: false`` gives the rigid fit alone (method ``"robust"``).

Errors are measured at the reference points: the fitted map applied to each location's mean reading
versus the reference point; ``heldout_mean_error_m`` fits on all locations but one and measures on
the left-out one (leave-one-location-out), which is the honest estimate away from the points.

Modules: :mod:`~hil.calibration.readings` (readings from bags or simulation),
:mod:`~hil.calibration.fit` (both methods, the correction, the errors, :func:`calibrate`),
:mod:`~hil.calibration.artifacts` (the artifact JSON, :func:`apply_calibration`, the stage entry
:func:`run_calibrate`). Everything public is re-exported here.
"""

from hil.calibration.artifacts import (
    T_world_dtec_of,
    apply_calibration,
    artifact_path,
    bags_site,
    calibration_set_id,
    calibration_task,
    correction_of,
    load_calibration,
    load_calibrations,
    publish_calibration,
    run_calibrate,
    summary,
    write_artifact,
)
from hil.calibration.fit import (
    Fitter,
    average_quaternions,
    calibrate,
    check_geometry,
    correction_offset,
    fit_correction,
    fit_paper,
    fit_robust,
    kabsch,
    method_name,
    reject_outliers,
)
from hil.calibration.readings import (
    POINT_TOPIC,
    POSE_TOPIC,
    TASK_TOPIC,
    CalibrationError,
    CalibrationReadings,
    check_site_name,
    jig_orientation,
    read_calibration_bags,
    readings_from_recording,
    recorded_site,
)

__all__ = [
    "POINT_TOPIC",
    "POSE_TOPIC",
    "TASK_TOPIC",
    "CalibrationError",
    "CalibrationReadings",
    "Fitter",
    "T_world_dtec_of",
    "apply_calibration",
    "artifact_path",
    "average_quaternions",
    "bags_site",
    "calibrate",
    "calibration_set_id",
    "calibration_task",
    "check_geometry",
    "check_site_name",
    "correction_of",
    "correction_offset",
    "fit_correction",
    "fit_paper",
    "fit_robust",
    "jig_orientation",
    "kabsch",
    "load_calibration",
    "load_calibrations",
    "method_name",
    "publish_calibration",
    "read_calibration_bags",
    "readings_from_recording",
    "recorded_site",
    "reject_outliers",
    "run_calibrate",
    "summary",
    "write_artifact",
]
