"""Fitting ``T_world_dtec``: the paper's method, the robust rigid fit, the GP correction, their errors.

Input: :class:`~hil.calibration.readings.CalibrationReadings` (tracker poses ``pose_dtec (m, 7)`` in
the DTEC frame at named reference points with world positions ``(3,)``). Output of :func:`calibrate`:
the artifact dict (JSON-able; ``T_world_dtec`` a 4x4 list mapping DTEC-frame points to the world,
error fields in metres, the GP correction as ``{"points" (k, 3), "alpha" (k, 3), "length_m"}`` lists
in the world frame). Units: metres, radians; quaternions scalar-last ``(x, y, z, w)``. The two
methods, the correction and the error measures are described in :mod:`hil.calibration`.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.calibration.readings import CalibrationError, CalibrationReadings, check_site_name
from hil.config import CalibrateParams
from hil.geometry import (
    Array,
    make_transform,
    matrix_to_quat,
    normalize_quat,
    pose_to_matrix,
    quat_angle,
    quat_mul,
    quat_to_matrix,
    se3_inv,
    transform_points,
)

# chi distribution with 3 dof: median 1.538 sigma, 99.9 % quantile 4.03 sigma.
_CHI3_MEDIAN = 1.5382
_CHI3_Q999 = 4.03
_MIN_SPAN_M = 0.01  # reference points closer than this to a line are "collinear"
_MAX_ORIENTATION_DISAGREEMENT_DEG = 5.0  # jig + tracker orientation error is a fraction of a degree
_MIN_KEEP_SHARE = 0.5  # a location losing more of its readings than this is inconsistent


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
    d2: Array = np.sum((a[:, None, :] - b[None, :, :]) ** 2, axis=-1)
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
    alpha: Array = np.asarray(correction["alpha"], dtype=float)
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
    paper, rigid, comparison = _comparison_fits(prep, cfg, ours)
    _check_orientation_agreement(ours, paper)
    _check_rigid_residual(rigid, cfg)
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


def _comparison_fits(
    prep: _Prepared, cfg: CalibrateParams, ours: dict[str, Any]
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """The paper's fit and the rigid fit on the same readings as ``ours`` (each ``ours`` itself when
    it is that fit), and the artifact's ``comparison`` record of their errors."""
    paper = ours if cfg.method == "paper" else _errors(prep, _fitter("paper", cfg))
    comparison = {"paper_table1": {k: paper[k] for k in _ERROR_KEYS}}
    rigid = ours
    if ours["correction"] is not None:
        rigid = _errors(prep, _fitter("robust", cfg.model_copy(update={"correction": False})))
        comparison["rigid"] = {k: rigid[k] for k in _ERROR_KEYS}
    return paper, rigid, comparison


def _check_orientation_agreement(ours: dict[str, Any], paper: dict[str, Any]) -> None:
    """:class:`CalibrationError` unless the position fit's rotation agrees with the orientation readings'.

    Planar reference points admit a mirrored fit (e.g. two corners swapped = a 180 deg flip about a
    diagonal), which positions alone cannot tell apart; the jig's known orientation can.
    """
    R_pos = np.asarray(ours["T_world_dtec"])[:3, :3]
    R_ori = np.asarray(paper["T_world_dtec"])[:3, :3]
    disagree = float(quat_angle(matrix_to_quat(R_pos), matrix_to_quat(R_ori)))
    if disagree > np.deg2rad(_MAX_ORIENTATION_DISAGREEMENT_DEG):
        raise CalibrationError(
            f"the position fit's rotation differs from the one the tracker's orientation readings imply "
            f"by {np.rad2deg(disagree):.1f} deg (> {_MAX_ORIENTATION_DISAGREEMENT_DEG} deg): mislabelled "
            "or swapped reference points?"
        )


def _check_rigid_residual(rigid: dict[str, Any], cfg: CalibrateParams) -> None:
    """:class:`CalibrationError` if the rigid fit leaves more than ``cfg.outlier_threshold_m`` anywhere.

    The correction interpolates whatever the rigid fit leaves, so the rigid residuals are checked:
    a correction must never absorb readings that fit no rigid transform.
    """
    if rigid["max_error_m"] > cfg.outlier_threshold_m:
        worst = max(rigid["residuals"].items(), key=lambda kv: kv[1]["error_m"])
        raise CalibrationError(
            f"calibration fit ({cfg.method}) leaves a rigid residual of {worst[1]['error_m'] * 1000:.1f} mm at "
            f"{worst[0]} "
            f"> calibrate.outlier_threshold_m = {cfg.outlier_threshold_m * 1000:.1f} mm: the readings fit "
            "no rigid transform (wrong location, mislabelled points, or a moved jig)"
        )
