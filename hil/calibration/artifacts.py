"""Calibration artifacts: the JSON file of one site's fit, how it is applied, loaded, written and shared.

An artifact (written by :func:`run_calibrate` at ``data/calibration/<site>.json``, copied to the lake
as ``calibrations/<id>.json``) holds ``id``, ``site``, ``method``, ``T_world_dtec`` (4x4 list: DTEC
frame -> world), the error fields in metres, ``residuals`` per reference point and ``correction``
(``{"points" (k, 3), "alpha" (k, 3), "length_m"}`` lists, world frame, or null); see
:func:`hil.calibration.fit.calibrate`. :func:`apply_calibration` maps DTEC-frame poses ``(n, 7)``
``(x, y, z, qx, qy, qz, qw)`` to world poses ``(n, 7)``. Units: metres; quaternions scalar-last.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hil.calibration.fit import calibrate, correction_offset
from hil.calibration.readings import CalibrationError, check_site_name, read_calibration_bags, recorded_site
from hil.config import CalibrateParams, CalibrationRecording, DemoSet, calibration_location
from hil.geometry import Array, matrix_to_quat, normalize_quat, quat_mul, transform_points
from hil.io import atomic_write_text
from hil.task import Task


def T_world_dtec_of(artifact: dict[str, Any]) -> Array:
    """The rigid part ``(4, 4)`` of a calibration artifact, validated."""
    T = np.asarray(artifact.get("T_world_dtec"), dtype=float)
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise CalibrationError(
            f"calibration {artifact.get('id')!r}: T_world_dtec is not a 4x4 rigid transform"
        )
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise CalibrationError(f"calibration {artifact.get('id')!r}: T_world_dtec rotation is not proper")
    return T


def correction_of(artifact: dict[str, Any]) -> dict[str, Any] | None:
    """The artifact's position correction (None for a rigid calibration), validated.

    A ``"robust+gp"`` artifact must carry one; ``points`` and ``alpha`` must be ``(k, 3)`` finite
    lists and ``length_m`` positive, else :class:`CalibrationError` naming the artifact.
    """
    corr: dict[str, Any] | None = artifact.get("correction")
    name = artifact.get("id")
    if not corr:
        if artifact.get("method") == "robust+gp":
            raise CalibrationError(f"calibration {name!r}: method robust+gp but no correction recorded")
        return None
    try:
        pts = np.asarray(corr["points"], dtype=float)
        alpha = np.asarray(corr["alpha"], dtype=float)
        length = float(corr["length_m"])
    except (KeyError, TypeError, ValueError) as e:
        raise CalibrationError(
            f"calibration {name!r}: correction must hold points, alpha, length_m ({e})"
        ) from None
    if pts.ndim != 2 or pts.shape[1] != 3 or alpha.shape != pts.shape:
        raise CalibrationError(
            f"calibration {name!r}: correction points {pts.shape} and alpha {alpha.shape} must both be (k, 3)"
        )
    if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(alpha)) and np.isfinite(length) and length > 0):
        raise CalibrationError(f"calibration {name!r}: correction holds non-finite values or length_m <= 0")
    return corr


def apply_calibration(artifact: dict[str, Any], pose_dtec: Array) -> Array:
    """DTEC-frame poses ``(n, 7)`` -> world poses ``(n, 7)`` by the artifact.

    Positions: rigid map, then the correction's world-frame offset (``"robust+gp"``); orientations:
    the rigid rotation (the room distortion displaces positions only).
    """
    T = T_world_dtec_of(artifact)
    corr = correction_of(artifact)
    pose_dtec = np.asarray(pose_dtec, dtype=float)
    p = transform_points(T, pose_dtec[:, :3])
    p = p + correction_offset(corr, p)
    q = quat_mul(np.broadcast_to(matrix_to_quat(T[:3, :3]), pose_dtec[:, 3:7].shape), pose_dtec[:, 3:7])
    return np.concatenate([p, normalize_quat(q)], axis=1)


def load_calibration(path: Path) -> dict[str, Any]:
    """Read and validate a calibration artifact JSON."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no calibration artifact (run `hil calibrate` first)")
    try:
        art: dict[str, Any] = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CalibrationError(f"{path}: not valid JSON: {e}") from None
    for key in ("id", "method", "T_world_dtec"):
        if key not in art:
            raise CalibrationError(f"{path}: calibration artifact lacks {key!r}")
    try:
        T_world_dtec_of(art)
        correction_of(art)
    except CalibrationError as e:
        raise CalibrationError(f"{path}: {e}") from None
    return art


def write_artifact(artifact: dict[str, Any], out: Path) -> None:
    """Write the artifact atomically (tmp + rename): a failed run never leaves a half-written file."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(artifact, indent=2, sort_keys=True))


def artifact_path(out_dir: Path, site: str) -> Path:
    """``<out_dir>/<site>.json``: where the ``calibrate`` stage keeps ``site``'s calibration."""
    return Path(out_dir) / f"{check_site_name(site)}.json"


def load_calibrations(path: Path) -> dict[str, dict[str, Any]]:
    """Calibrations by site: every ``*.json`` artifact in the directory ``path`` (the ``calibrate``
    stage's ``data/calibration/<site>.json``), or the single artifact file ``path``.

    Every artifact must name its ``site`` and no site may have two: :class:`CalibrationError` naming
    the files. A missing path or an empty directory is a :class:`FileNotFoundError`.
    """
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.glob("*.json") if p.is_file())
        if not files:
            raise FileNotFoundError(f"{path}: no calibration artifact (run `hil calibrate` first)")
    else:
        files = [path]
    out: dict[str, dict[str, Any]] = {}
    where: dict[str, Path] = {}
    for f in files:
        art = load_calibration(f)
        site = art.get("site")
        if not site:
            raise CalibrationError(
                f"{f}: calibration {art['id']!r} names no site, so no demonstration can be matched to it "
                "(re-run `hil calibrate ... --site SITE`)"
            )
        if site in out:
            raise CalibrationError(f"two calibrations for site {site!r}: {where[site]} and {f}")
        out[site], where[site] = art, f
    return out


def calibration_set_id(ids: dict[str, str]) -> str:
    """One id for the calibrations ``{site: id}`` a dataset used: the id itself when there is one,
    else a sha256 (16 hex) over the sorted ``site:id`` pairs; ``"none"`` for none."""
    if not ids:
        return "none"
    if len(ids) == 1:
        return next(iter(ids.values()))
    text = "\n".join(f"{site}:{ids[site]}" for site in sorted(ids))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def run_calibrate(
    cfg: CalibrateParams,
    bags: Sequence[Path],
    task: Task,
    out: Path,
    store: Any | None = None,
    site: str | None = None,
) -> dict[str, Any]:
    """One recording: calibration bags of the cell ``task`` -> artifact JSON at ``out`` (and
    ``calibrations/<id>.json`` in ``store``, a lake store, or None to skip the lake copy).

    ``site`` is the room the bags were recorded in (default: what the bags' ``/dtec/task`` says; a
    different ``site`` than the bags' is an error). Where the cell is when it is not given:
    :func:`calibration_task`. Returns a summary.
    """
    if not bags:
        raise CalibrationError("no calibration bags given")
    paths_ = [Path(b) for b in bags]
    site = bags_site(paths_, site)
    readings = read_calibration_bags(paths_, task)
    artifact = calibrate(readings, cfg, site=site)
    write_artifact(artifact, out)
    result = summary(artifact, out)
    if store is not None:
        result["lake"] = publish_calibration(out, store)
    return result


def bags_site(bags: Sequence[Path], site: str | None) -> str | None:
    """The site of calibration ``bags``: ``site`` if given (it must agree with what the bags say),
    else the bags' own."""
    in_bags = recorded_site([Path(b) for b in bags])
    if site is not None and in_bags is not None and site != in_bags:
        raise CalibrationError(
            f"{bags[0]}: recorded at site {in_bags!r}, not {site!r}: a calibration belongs to its own room"
        )
    return site if site is not None else in_bags


def calibration_task(
    recording: CalibrationRecording,
    sets: Sequence[DemoSet],
    site: str | None,
    location: Sequence[float] | None = None,
    tile: str | None = None,
    default: Sequence[float] | None = None,
) -> Task:
    """The calibrated cell: at ``location`` (world, m) if given, else the site's calibration location
    (``demos.calibration.locations``, else its first demo set's location, else ``default``), with
    ``tile`` (default ``demos.calibration.tile``)."""
    if location is not None:
        loc = tuple(float(v) for v in location)
    elif site is not None:
        try:
            loc = calibration_location(recording, sets, site, default)
        except ValueError as e:
            raise CalibrationError(f"{e}: pass --location") from None
    else:
        raise CalibrationError("the bags name no site; pass --site or --location")
    return Task(location=(loc[0], loc[1], loc[2]), tile=tile or recording.tile)


def _mm(v: float | None) -> float | None:
    return None if v is None else round(v * 1000, 3)


def summary(artifact: dict[str, Any], out: Path | None = None) -> dict[str, Any]:
    """The small summary a stage returns and the CLI prints."""
    paper = artifact["comparison"]["paper_table1"]
    rigid = artifact["comparison"].get("rigid")
    extra = (
        {
            "rigid_mean_error_mm": _mm(rigid["mean_error_m"]),
            "rigid_heldout_mean_error_mm": _mm(rigid["heldout_mean_error_m"]),
        }
        if rigid
        else {}
    )
    return {
        "id": artifact["id"],
        "site": artifact.get("site"),
        "method": artifact["method"],
        "out": str(out) if out is not None else None,
        "mean_error_mm": round(artifact["mean_error_m"] * 1000, 3),
        "heldout_mean_error_mm": _mm(artifact["heldout_mean_error_m"]),
        "paper_mean_error_mm": _mm(paper["mean_error_m"]),
        "paper_heldout_mean_error_mm": _mm(paper["heldout_mean_error_m"]),
        **extra,
        "n_used": artifact["n_used"],
        "n_rejected": artifact["n_rejected"],
    }


def publish_calibration(artifact_path: Path, store: Any) -> dict[str, Any]:
    """Copy the artifact at ``artifact_path`` to the lake as ``calibrations/<id>.json`` (write-once).

    Returns ``{"key", "written"}``; ``written`` is False when the lake already holds that id (same
    content hash, so the same fit).
    """
    from hil.lake import calibration_key, put_json

    art = load_calibration(Path(artifact_path))
    key = calibration_key(art["id"])
    return {"key": key, "written": bool(put_json(store, key, art))}
