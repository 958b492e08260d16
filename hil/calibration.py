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
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.config import CalibrateParams, Params
from hil.geometry import (
    Array,
    make_transform,
    matrix_to_quat,
    normalize_quat,
    pose_to_matrix,
    quat_angle,
    quat_mul,
    quat_to_matrix,
    rot_z,
    se3_inv,
    transform_points,
)
from hil.io import atomic_write_text
from hil.task import Task, calibration_points

POSE_TOPIC = "/dtec/tile/pose"
POINT_TOPIC = "/dtec/calibration/point"
TASK_TOPIC = "/dtec/task"
# chi distribution with 3 dof: median 1.538 sigma, 99.9 % quantile 4.03 sigma.
_CHI3_MEDIAN = 1.5382
_CHI3_Q999 = 4.03
_MIN_SPAN_M = 0.01  # reference points closer than this to a line are "collinear"
_MAX_ORIENTATION_DISAGREEMENT_DEG = 5.0  # jig + tracker orientation error is a fraction of a degree
_MIN_KEEP_SHARE = 0.5  # a location losing more of its readings than this is inconsistent
_SITE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")  # a site name is also a file name


class CalibrationError(ValueError):
    """Readings that cannot give a trustworthy transform; the message says which and why."""


@dataclass(frozen=True)
class CalibrationReadings:
    """Tracker readings at reference points.

    ``pose_dtec (m, 7)`` tracker poses in the DTEC frame; ``point_name (m,)`` the reference point
    each reading belongs to; ``ref_points`` world positions ``(3,)`` by name; ``q_world_jig (4,)``
    the jig's known orientation in the world (xyzw); ``sources`` where the readings came from;
    ``site`` the site (room) they were recorded at, if the recording says so.
    """

    pose_dtec: Array
    point_name: NDArray[np.str_]
    ref_points: dict[str, Array]
    q_world_jig: Array
    sources: list[str] = field(default_factory=list)
    site: str | None = None

    def __post_init__(self) -> None:
        if self.pose_dtec.ndim != 2 or self.pose_dtec.shape[1] != 7:
            raise CalibrationError(f"pose_dtec must be (m, 7), got {self.pose_dtec.shape}")
        if len(self.point_name) != len(self.pose_dtec):
            raise CalibrationError(
                f"point_name has {len(self.point_name)} entries for {len(self.pose_dtec)} readings"
            )
        unknown = sorted(set(self.point_name.tolist()) - set(self.ref_points))
        if unknown:
            raise CalibrationError(
                f"readings at unknown reference points {unknown}; known: {sorted(self.ref_points)}"
            )
        if not np.all(np.isfinite(self.pose_dtec)):
            raise CalibrationError("pose_dtec holds non-finite values")

    @property
    def locations(self) -> list[str]:
        """Names of the reference points that have readings, in a stable order."""
        return sorted(set(self.point_name.tolist()))


def jig_orientation(task: Task) -> Array:
    """The jig's orientation in the world ``(4,)``: level and aligned with the grid (yaw only)."""
    return matrix_to_quat(rot_z(task.yaw))


def readings_from_recording(rec: Any, task: Task) -> CalibrationReadings:
    """Readings from a simulated ``CalibrationRecording`` (``pose_dtec (m, 7)``, ``point_name (m,)``).

    Reference points come from :func:`hil.task.calibration_points` for ``task``, never from the
    recording, so a recording of the wrong cell fails the fit instead of silently agreeing.
    """
    pose = np.asarray(rec.pose_dtec, dtype=float)
    names = np.asarray(rec.point_name).astype(str)
    recorded = getattr(rec, "recorded", None)
    if recorded is not None:
        keep = np.asarray(recorded, dtype=bool)
        pose, names = pose[keep], names[keep]
    return CalibrationReadings(
        pose_dtec=pose,
        point_name=names,
        ref_points=calibration_points(task),
        q_world_jig=jig_orientation(task),
        sources=["simulated"],
        site=(getattr(rec, "meta", None) or {}).get("site"),
    )


def check_site_name(site: str) -> str:
    """``site`` if it can name a file (``data/calibration/<site>.json``), else :class:`CalibrationError`."""
    if not isinstance(site, str) or not _SITE_NAME.fullmatch(site):
        raise CalibrationError(
            f"site {site!r}: a site name must be letters, digits, '.', '_' or '-' (it names the artifact file)"
        )
    return site


def recorded_site(paths: Sequence[Path]) -> str | None:
    """The site the calibration bags say they were recorded at (``/dtec/task`` JSON ``site``), or None.

    Bags of different sites cannot make one calibration: :class:`CalibrationError` naming them.
    """
    from contextlib import closing

    from hil.ingest import open_reader

    sites: dict[str, str] = {}
    for path in paths:
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such calibration bag")
        with closing(open_reader(path)) as reader:  # an unreadable bag: IngestError naming it
            conns = [c for c in reader.connections if c.topic == TASK_TOPIC]
            for conn, _, raw in reader.messages(connections=conns):
                try:
                    site = json.loads(reader.deserialize(raw, conn.msgtype).data).get("site")  # type: ignore[attr-defined]
                except (ValueError, AttributeError):
                    continue  # a task message that is not ours says nothing about the site
                if site:
                    sites[str(path)] = str(site)
                break
    if len(set(sites.values())) > 1:
        raise CalibrationError(f"calibration bags from different sites (one calibration per room): {sites}")
    return next(iter(sites.values()), None)


def read_calibration_bags(paths: Sequence[Path], task: Task) -> CalibrationReadings:
    """Readings from calibration bags (ROS1 ``.bag`` or ROS2 directories / ``.mcap``).

    Every ``/dtec/tile/pose`` message is assigned to the latest ``/dtec/calibration/point`` message
    before it (bag receive time); poses before the first point message are dropped. The point
    message's ``world`` must agree with ``task``'s reference point within 1 mm, else the given
    location is wrong and we say so.
    """
    from contextlib import closing

    from hil.ingest import open_reader

    ref = calibration_points(task)
    site = recorded_site(paths)
    poses: list[Array] = []
    names: list[NDArray[np.str_]] = []
    for path in paths:
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such calibration bag")
        point_t: list[int] = []
        point_n: list[str] = []
        pose_t: list[int] = []
        pose_v: list[list[float]] = []
        with closing(open_reader(path)) as reader:  # an unreadable bag: IngestError naming it
            conns = [c for c in reader.connections if c.topic in (POSE_TOPIC, POINT_TOPIC)]
            if not any(c.topic == POINT_TOPIC for c in conns):
                raise CalibrationError(f"{path}: no {POINT_TOPIC} messages; not a calibration recording")
            for conn, ts, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                if conn.topic == POINT_TOPIC:
                    try:
                        d = json.loads(msg.data)  # type: ignore[attr-defined]
                        name, world = str(d["name"]), np.asarray(d["world"], dtype=float)
                    except (ValueError, KeyError, TypeError) as e:
                        raise CalibrationError(f"{path}: bad {POINT_TOPIC} message {msg!r}: {e}") from None
                    if name not in ref:
                        raise CalibrationError(f"{path}: unknown calibration point {name!r}")
                    if np.linalg.norm(world - ref[name]) > 1e-3:
                        raise CalibrationError(
                            f"{path}: point {name} is at {world.tolist()} in the bag but at "
                            f"{ref[name].round(4).tolist()} for location {list(task.location)} "
                            f"(tile {task.tile}); wrong --location or --tile?"
                        )
                    point_t.append(ts)
                    point_n.append(name)
                else:
                    p, o = msg.pose.position, msg.pose.orientation  # type: ignore[attr-defined]
                    pose_t.append(ts)
                    pose_v.append([p.x, p.y, p.z, o.x, o.y, o.z, o.w])
        if not pose_v:
            raise CalibrationError(f"{path}: no {POSE_TOPIC} messages")
        idx = np.searchsorted(np.asarray(point_t), np.asarray(pose_t), side="right") - 1
        ok = idx >= 0
        poses.append(np.asarray(pose_v, dtype=float)[ok])
        names.append(np.asarray(point_n, dtype=str)[idx[ok]])
    return CalibrationReadings(
        pose_dtec=np.concatenate(poses),
        point_name=np.concatenate(names),
        ref_points=ref,
        q_world_jig=jig_orientation(task),
        sources=[str(p) for p in paths],
        site=site,
    )


# ---------------------------------------------------------------------------------------- building blocks


def average_quaternions(q: Array, w: Array | None = None) -> Array:
    """Markley's weighted quaternion average of ``q (n, 4)`` (sign-invariant), ``(4,)`` xyzw."""
    q = normalize_quat(q)
    w = np.ones(len(q)) if w is None else np.asarray(w, dtype=float)
    M = np.einsum("n,ni,nj->ij", w, q, q)
    _, vecs = np.linalg.eigh(M)
    return normalize_quat(vecs[:, -1])


def kabsch(p_src: Array, p_dst: Array, w: Array | None = None) -> Array:
    """Weighted least-squares rigid transform ``T (4, 4)`` with ``p_dst ~= T @ p_src``, ``(n, 3)`` each.

    Umeyama's solution without scale; the determinant correction keeps it a proper rotation.
    """
    w = np.ones(len(p_src)) if w is None else np.asarray(w, dtype=float)
    w = w / w.sum()
    mu_s = w @ p_src
    mu_d = w @ p_dst
    H = (p_src - mu_s).T @ ((p_dst - mu_d) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return make_transform(R, mu_d - R @ mu_s)


def check_geometry(ref: Array, names: Sequence[str]) -> None:
    """Raise :class:`CalibrationError` unless the points ``ref (k, 3)`` span a plane (>= 3 non-collinear)."""
    if len(ref) < 3:
        raise CalibrationError(f"need >= 3 reference locations, got {len(ref)}: {list(names)}")
    s = np.linalg.svd(ref - ref.mean(axis=0), compute_uv=False)
    if s[1] < _MIN_SPAN_M:
        raise CalibrationError(
            f"reference locations {list(names)} are collinear (spread off their line {s[1]:.4f} m "
            f"< {_MIN_SPAN_M} m): a rotation about that line is undetermined"
        )


def reject_outliers(pos: Array, loc: NDArray[np.intp], n_loc: int, threshold_m: float) -> NDArray[np.bool_]:
    """Keep-mask ``(m,)`` of readings within ``min(threshold_m, 4.03 sigma)`` of their location's median.

    ``pos (m, 3)``, ``loc (m,)`` location index per reading. ``sigma`` is each location's robust
    jitter (median distance / 1.538: the chi-3 median), so glitches and transit readings go and
    still readings stay whatever the jitter; ``threshold_m`` caps the radius absolutely.
    """
    keep = np.zeros(len(pos), dtype=bool)
    for j in range(n_loc):
        sel = np.flatnonzero(loc == j)
        if len(sel) == 0:
            continue
        d = np.linalg.norm(pos[sel] - np.median(pos[sel], axis=0), axis=1)
        sigma = max(float(np.median(d)) / _CHI3_MEDIAN, 1e-6)
        keep[sel] = d <= min(threshold_m, _CHI3_Q999 * sigma)
    return keep


@dataclass(frozen=True)
class _Prepared:
    """Readings indexed by location, after outlier rejection (internal)."""

    names: list[str]
    loc: NDArray[np.intp]  # (m,)
    pose: Array  # (m, 7)
    ref: Array  # (k, 3) per location
    keep: NDArray[np.bool_]  # (m,)
    q_world_jig: Array

    def mean_reading(self, keep: NDArray[np.bool_] | None = None) -> Array:
        """Per-location mean kept position ``(k, 3)`` (DTEC frame)."""
        keep = self.keep if keep is None else keep
        out = np.full((len(self.names), 3), np.nan)
        for j in range(len(self.names)):
            sel = keep & (self.loc == j)
            if sel.any():
                out[j] = self.pose[sel, :3].mean(axis=0)
        return out


def _prepare(readings: CalibrationReadings, threshold_m: float) -> _Prepared:
    names = readings.locations
    index = {n: i for i, n in enumerate(names)}
    loc = np.array([index[n] for n in readings.point_name.tolist()], dtype=np.intp)
    ref = np.stack([readings.ref_points[n] for n in names])
    check_geometry(ref, names)
    keep = reject_outliers(readings.pose_dtec[:, :3], loc, len(names), threshold_m)
    return _Prepared(names, loc, readings.pose_dtec, ref, keep, normalize_quat(readings.q_world_jig))


def _location_weights(loc: NDArray[np.intp], keep: NDArray[np.bool_], n_loc: int) -> Array:
    """Per-reading weights ``(m,)`` giving every location the same total weight among kept readings."""
    counts = np.bincount(loc[keep], minlength=n_loc).astype(float)
    w = np.zeros(len(loc))
    w[keep] = 1.0 / counts[loc[keep]]
    return w


def fit_paper(prep: _Prepared, locs: Sequence[int]) -> Array:
    """Table 1: average of per-reading ``T_world_ref @ inv(T_dtec_k)``, per location then across, ``(4, 4)``."""
    t_loc, q_loc = [], []
    R_world_jig = quat_to_matrix(prep.q_world_jig)
    for j in locs:
        sel = prep.keep & (prep.loc == j)
        T_world_ref = make_transform(R_world_jig, prep.ref[j])
        T_k = T_world_ref @ se3_inv(pose_to_matrix(prep.pose[sel]))  # (n, 4, 4)
        t_loc.append(T_k[:, :3, 3].mean(axis=0))
        q_loc.append(average_quaternions(matrix_to_quat(T_k[:, :3, :3])))
    q = average_quaternions(np.stack(q_loc))
    return make_transform(quat_to_matrix(q), np.mean(t_loc, axis=0))


def fit_robust(prep: _Prepared, locs: Sequence[int], max_iter: int = 10) -> tuple[Array, NDArray[np.bool_]]:
    """Equal-weight-per-location Kabsch fit with iterative trimming; ``(T (4, 4), keep (m,))``.

    Trimming rejects readings whose residual exceeds the median residual by more than 4.03 robust
    sigmas (MAD); it stops when the kept set no longer changes. A location that would lose more
    than half its readings is inconsistent with the others: :class:`CalibrationError`.
    """
    in_fit = np.isin(prep.loc, np.asarray(locs))
    keep = prep.keep & in_fit
    ref_k = prep.ref[prep.loc]
    T = np.eye(4)
    for _ in range(max_iter):
        w = _location_weights(prep.loc, keep, len(prep.names))
        T = kabsch(prep.pose[keep, :3], ref_k[keep], w[keep])
        r = np.linalg.norm(transform_points(T, prep.pose[:, :3]) - ref_k, axis=1)
        base = r[prep.keep & in_fit]
        med = float(np.median(base))
        mad = 1.4826 * float(np.median(np.abs(base - med)))
        new_keep = prep.keep & in_fit & (r <= med + max(_CHI3_Q999 * mad, 1e-5))
        for j in locs:
            n0 = int(np.sum(prep.keep & (prep.loc == j)))
            n1 = int(np.sum(new_keep & (prep.loc == j)))
            if n1 < _MIN_KEEP_SHARE * n0:
                rj = float(np.median(r[prep.keep & (prep.loc == j)]))
                raise CalibrationError(
                    f"readings at {prep.names[j]} fit no rigid transform consistent with the other "
                    f"locations (median residual {rj * 1000:.1f} mm vs {med * 1000:.2f} mm overall): "
                    "wrong point label, moved jig, or a different cell?"
                )
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return T, keep


# ---------------------------------------------------------------------------------------- correction


def _se_kernel(a: Array, b: Array, length_m: float) -> Array:
    d2 = np.sum((a[:, None, :] - b[None, :, :]) ** 2, axis=-1)
    return np.exp(-0.5 * d2 / length_m**2)


def fit_correction(
    p_world: Array, residual: Array, length_m: float, amplitude_m: float, noise_m: float
) -> dict[str, Any]:
    """GP (squared-exponential) interpolation of world-frame residuals ``(k, 3)`` at points ``(k, 3)``.

    Returns a JSON-able record ``{"points", "alpha", "length_m"}``: the correction at ``x`` is
    ``k(x, points) @ alpha`` metres, added after the rigid map.
    """
    # GP posterior mean with prior amplitude a and noise n: k(x, X) (K + (n/a)^2 I)^-1 y.
    K = _se_kernel(p_world, p_world, length_m) + (noise_m / amplitude_m) ** 2 * np.eye(len(p_world))
    alpha = np.linalg.solve(K, residual)
    return {"points": p_world.tolist(), "alpha": alpha.tolist(), "length_m": float(length_m)}


def correction_offset(correction: dict[str, Any] | None, p_world: Array) -> Array:
    """World-frame offset ``(n, 3)`` the correction adds at points ``p_world (n, 3)`` (zeros if none)."""
    p_world = np.atleast_2d(p_world)
    if not correction:
        return np.zeros_like(p_world)
    pts = np.asarray(correction["points"], dtype=float)
    alpha = np.asarray(correction["alpha"], dtype=float)
    return _se_kernel(p_world, pts, float(correction["length_m"])) @ alpha


# ---------------------------------------------------------------------------------------- evaluation


Fitter = Callable[[_Prepared, Sequence[int]], tuple[Array, NDArray[np.bool_], dict[str, Any] | None]]


def _map(T: Array, correction: dict[str, Any] | None, p_dtec: Array) -> Array:
    p = transform_points(T, p_dtec)
    return p + correction_offset(correction, p)


def _fitter(method: str, cfg: CalibrateParams) -> Fitter:
    def paper(prep: _Prepared, locs: Sequence[int]) -> tuple[Array, NDArray[np.bool_], dict[str, Any] | None]:
        return fit_paper(prep, locs), prep.keep & np.isin(prep.loc, np.asarray(locs)), None

    def robust(
        prep: _Prepared, locs: Sequence[int]
    ) -> tuple[Array, NDArray[np.bool_], dict[str, Any] | None]:
        T, keep = fit_robust(prep, locs)
        corr = None
        if cfg.correction:
            m = prep.mean_reading(keep)[list(locs)]
            p = transform_points(T, m)
            corr = fit_correction(
                p,
                prep.ref[list(locs)] - p,
                cfg.correction_length_m,
                cfg.correction_amplitude_m,
                cfg.correction_noise_m,
            )
        return T, keep, corr

    if method == "paper":
        return paper  # the paper's method has no correction: calibrate.correction does not apply
    if method == "robust":
        return robust
    raise CalibrationError(f"calibrate.method must be 'robust' or 'paper', got {method!r}")


def _errors(prep: _Prepared, fit: Fitter) -> dict[str, Any]:
    all_locs = list(range(len(prep.names)))
    T, keep, corr = fit(prep, all_locs)
    mean_r = prep.mean_reading(keep)
    res = _map(T, corr, mean_r) - prep.ref
    err = np.linalg.norm(res, axis=1)
    # Orientation: the mapped mean tracker orientation against the jig's.
    q_dtec = [average_quaternions(prep.pose[keep & (prep.loc == j), 3:7]) for j in all_locs]
    q_world = quat_mul(matrix_to_quat(T[:3, :3]), np.stack(q_dtec))
    ang = quat_angle(q_world, np.broadcast_to(prep.q_world_jig, q_world.shape))
    heldout = []
    for j in all_locs:
        rest = [i for i in all_locs if i != j]
        ref_rest = prep.ref[rest]
        s = np.linalg.svd(ref_rest - ref_rest.mean(axis=0), compute_uv=False)
        if len(rest) < 3 or s[1] < _MIN_SPAN_M:
            continue  # the rest cannot determine a transform; this fold says nothing
        Tj, _, cj = fit(prep, rest)
        heldout.append(float(np.linalg.norm(_map(Tj, cj, mean_r[j : j + 1])[0] - prep.ref[j])))
    return {
        "T_world_dtec": T,
        "correction": corr,
        "keep": keep,
        "mean_error_m": float(err.mean()),
        "rms_error_m": float(np.sqrt(np.mean(err**2))),
        "max_error_m": float(err.max()),
        "mean_orientation_error_rad": float(np.mean(ang)),
        "heldout_mean_error_m": float(np.mean(heldout)) if heldout else None,
        "residuals": {
            n: {
                "error_m": float(err[j]),
                "residual_m": res[j].tolist(),
                "n_used": int(np.sum(keep & (prep.loc == j))),
            }
            for j, n in enumerate(prep.names)
        },
    }


def method_name(cfg: CalibrateParams) -> str:
    """The artifact's ``method``: ``"paper"``, ``"robust"`` (rigid only) or ``"robust+gp"`` (corrected)."""
    return "robust+gp" if cfg.method == "robust" and cfg.correction else cfg.method


def _content_id(readings: CalibrationReadings, method: str, cfg: CalibrateParams, site: str | None) -> str:
    h = hashlib.sha256()
    if site is not None:
        h.update(f"site:{site}\n".encode())
    h.update(np.ascontiguousarray(readings.pose_dtec, dtype="<f8").tobytes())
    h.update("\n".join(readings.point_name.tolist()).encode())
    h.update(json.dumps({k: np.asarray(v).tolist() for k, v in sorted(readings.ref_points.items())}).encode())
    h.update(np.ascontiguousarray(readings.q_world_jig, dtype="<f8").tobytes())
    h.update(json.dumps({"method": method, **cfg.model_dump(mode="json")}, sort_keys=True).encode())
    return h.hexdigest()[:16]


_ERROR_KEYS = (
    "mean_error_m",
    "rms_error_m",
    "max_error_m",
    "heldout_mean_error_m",
    "mean_orientation_error_rad",
)


def calibrate(readings: CalibrationReadings, cfg: CalibrateParams, site: str | None = None) -> dict[str, Any]:
    """Fit ``T_world_dtec`` by ``cfg.method`` and compare with the paper's method on the same readings.

    ``site`` (default ``readings.site``) is the room the readings were recorded in; it goes into the
    artifact and its id. Returns the artifact (JSON-able dict, see module docstring and the CLI):
    ``id``, ``site``, ``method``
    (:func:`method_name`), ``T_world_dtec`` (4x4 list), error fields in metres, ``residuals`` per
    location, ``n_used``, ``n_rejected``, ``correction`` (``{"points", "alpha", "length_m"}`` as
    lists, or null), ``comparison.paper_table1`` and, for ``"robust+gp"``, ``comparison.rigid`` (the
    same fit without the correction). Raises
    :class:`CalibrationError` for too few / collinear locations or a fit whose residual at any
    reference point exceeds ``cfg.outlier_threshold_m`` (readings that fit no rigid transform).
    """
    site = site if site is not None else readings.site
    if site is not None:
        check_site_name(site)
    prep = _prepare(readings, cfg.outlier_threshold_m)
    method = method_name(cfg)
    ours = _errors(prep, _fitter(cfg.method, cfg))
    paper = ours if cfg.method == "paper" else _errors(prep, _fitter("paper", cfg))
    comparison = {"paper_table1": {k: paper[k] for k in _ERROR_KEYS}}
    rigid = ours
    if ours["correction"] is not None:
        rigid = _errors(prep, _fitter("robust", cfg.model_copy(update={"correction": False})))
        comparison["rigid"] = {k: rigid[k] for k in _ERROR_KEYS}
    # Planar reference points admit a mirrored fit (e.g. two corners swapped = a 180 deg flip about a
    # diagonal), which positions alone cannot tell apart; the jig's known orientation can.
    R_pos = np.asarray(ours["T_world_dtec"])[:3, :3]
    R_ori = np.asarray(paper["T_world_dtec"])[:3, :3]
    disagree = float(quat_angle(matrix_to_quat(R_pos), matrix_to_quat(R_ori)))
    if disagree > np.deg2rad(_MAX_ORIENTATION_DISAGREEMENT_DEG):
        raise CalibrationError(
            f"the position fit's rotation differs from the one the tracker's orientation readings imply "
            f"by {np.rad2deg(disagree):.1f} deg (> {_MAX_ORIENTATION_DISAGREEMENT_DEG} deg): mislabelled "
            "or swapped reference points?"
        )
    # The correction interpolates whatever the rigid fit leaves, so the rigid residuals are checked:
    # a correction must never absorb readings that fit no rigid transform.
    if rigid["max_error_m"] > cfg.outlier_threshold_m:
        worst = max(rigid["residuals"].items(), key=lambda kv: kv[1]["error_m"])
        raise CalibrationError(
            f"calibration fit ({cfg.method}) leaves a rigid residual of {worst[1]['error_m'] * 1000:.1f} mm at "
            f"{worst[0]} "
            f"> calibrate.outlier_threshold_m = {cfg.outlier_threshold_m * 1000:.1f} mm: the readings fit "
            "no rigid transform (wrong location, mislabelled points, or a moved jig)"
        )
    keep = ours["keep"]
    T = ours["T_world_dtec"]
    return {
        "id": _content_id(readings, method, cfg, site),
        "site": site,
        "method": method,
        "T_world_dtec": np.asarray(T).tolist(),
        **{k: ours[k] for k in _ERROR_KEYS},
        "residuals": ours["residuals"],
        "n_used": int(keep.sum()),
        "n_rejected": int(len(keep) - keep.sum()),
        "n_locations": len(prep.names),
        "correction": ours["correction"],
        "params": cfg.model_dump(mode="json"),
        "sources": readings.sources,
        "comparison": comparison,
    }


# ---------------------------------------------------------------------------------------- artifacts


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
    corr = artifact.get("correction")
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
        art = json.loads(path.read_text())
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
    params: Params,
    bags: Sequence[Path],
    location: tuple[float, float, float] | None,
    out: Path,
    tile: str | None = None,
    store: Any | None = None,
    site: str | None = None,
) -> dict[str, Any]:
    """One recording: calibration bags -> artifact JSON at ``out`` (and ``calibrations/<id>.json`` in ``store``).

    ``site`` is the room the bags were recorded in (default: what the bags' ``/dtec/task`` says; a
    different ``site`` than the bags' is an error). ``location`` (world, m) is the calibrated cell's
    upper-left corner (default: the site's calibration location,
    :meth:`hil.config.DemosParams.calibration_location`); ``tile`` its size (default
    ``demos.calibration.tile``). ``store`` is a lake store (``hil.lake``) or None to skip the lake
    copy. Returns a summary.
    """
    if not bags:
        raise CalibrationError("no calibration bags given")
    paths_ = [Path(b) for b in bags]
    in_bags = recorded_site(paths_)
    if site is not None and in_bags is not None and site != in_bags:
        raise CalibrationError(
            f"{paths_[0]}: recorded at site {in_bags!r}, not {site!r}: a calibration belongs to its own room"
        )
    site = site if site is not None else in_bags
    if location is not None:
        loc = tuple(location)
    elif site is not None:
        try:
            loc = params.demos.calibration_location(site)
        except ValueError as e:
            raise CalibrationError(f"{e}: pass --location") from None
    else:
        raise CalibrationError(f"{paths_[0]}: the bags name no site; pass --site or --location")
    task = Task(
        location=(float(loc[0]), float(loc[1]), float(loc[2])), tile=tile or params.demos.calibration.tile
    )
    readings = read_calibration_bags(paths_, task)
    artifact = calibrate(readings, params.calibrate, site=site)
    write_artifact(artifact, out)
    result = summary(artifact, out)
    if store is not None:
        result["lake"] = publish_calibration(out, store)
    return result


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
