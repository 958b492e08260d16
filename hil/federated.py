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
:class:`hil.trajectory.PrimitiveHMM` fitted on the dataset's labelled demos. Demos are processed in
batches of 1,000 (bounded memory, linear cost).

A demonstration that needs calibrating (every one that is not poor) from a site without a
calibration, or without a site at all, is an :class:`AssemblyError` naming the demos and sites:
another room's calibration would leave it several mm off (the room distortion differs), and leaving
it out silently would change the dataset without anyone noticing. The manifest records each demo's
calibration id and the calibrations used per site.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from hil.calibration import calibration_set_id
from hil.config import DatasetSpec, Params
from hil.geometry import (
    Array,
    make_transform,
    matrix_to_quat,
    normalize_quat,
    quat_mul,
    quat_to_matrix,
)
from hil.task import FLANGE_THICKNESS, WEB_HEIGHT, Task
from hil.trajectory import POSE_COLUMNS, resample_segment, resample_table, smooth_table

UNINFLATED = ("lower", "release")  # contact with the flanges is the goal here
FEATURES = POSE_COLUMNS
CONTEXT = ["tile_side", "duration_s"]

# admit(demo_id, target-world table of that demo (t, x..qw, primitive), target task) -> admitted?
AdmitFn = Callable[[str, pd.DataFrame, Task], bool]


class AssemblyError(ValueError):
    """A dataset that cannot be assembled; the message names the dataset, file or demos and why."""


class SiteCalibrations:
    """Maps each demo's DTEC poses to the world with the calibration of the demo's own site.

    ``by_site`` are artifacts ``{site: artifact}`` (:func:`hil.calibration.load_calibrations`),
    ``site_of`` the site of every demo to be calibrated.
    """

    def __init__(self, by_site: dict[str, dict[str, Any]], site_of: dict[str, str]) -> None:
        self.by_site, self.site_of = by_site, site_of

    def id_of(self, demo_id: str) -> str:
        return str(self.by_site[self.site_of[demo_id]]["id"])

    def used(self) -> dict[str, str]:
        """``{site: calibration id}`` of every site with a demo here."""
        return {site: str(self.by_site[site]["id"]) for site in sorted(set(self.site_of.values()))}

    def apply(self, traj: pd.DataFrame) -> Array:
        """World poses ``(n, 7)`` of the DTEC rows ``traj`` (``demo_id`` + pose columns)."""
        from hil.calibration import apply_calibration

        pose = traj[POSE_COLUMNS].to_numpy(dtype=float)
        out = np.empty_like(pose)
        site = traj["demo_id"].map(self.site_of).to_numpy()
        for s in pd.unique(site):
            rows = site == s
            out[rows] = apply_calibration(self.by_site[s], pose[rows])
        return out


def site_calibrations(
    name: str, demo_ids: Sequence[str], by_id: dict[str, Any], by_site: dict[str, dict[str, Any]]
) -> SiteCalibrations:
    """The calibration of each demo's site; :class:`AssemblyError` naming every demo whose site has
    no calibration (or that has no site), and the sites that do."""
    site_of: dict[str, str] = {}
    missing: dict[str, list[str]] = {}
    for d in demo_ids:
        site = getattr(by_id[d], "site", None)
        if site and site in by_site:
            site_of[d] = str(site)
        else:
            missing.setdefault(str(site) if site else "", []).append(d)
    if missing:
        parts = [
            f"{len(ids)} demo(s) of {'no site' if not site else f'site {site!r}'} ({', '.join(ids[:3])}"
            f"{', ...' if len(ids) > 3 else ''})"
            for site, ids in sorted(missing.items())
        ]
        raise AssemblyError(
            f"dataset {name}: no calibration for {'; '.join(parts)}; calibrations exist for sites "
            f"{sorted(by_site)}. Each demonstration needs its own room's calibration: record one there "
            "and run `hil calibrate BAG --site SITE` (a demo without a site: push it with --site)"
        )
    return SiteCalibrations(by_site, site_of)


# ------------------------------------------------------------------------------------ transforms


def eq1_transform(source_location: Sequence[float], target_location: Sequence[float]) -> Array:
    """The paper's Eq. 1 as a ``(4, 4)`` transform: translation by ``target - source`` (world, m)."""
    return make_transform(
        t=np.asarray(target_location, dtype=float) - np.asarray(source_location, dtype=float)
    )


def se3_transform(source: Task, target: Task) -> Array:
    """Rigid map ``(4, 4)`` of world coordinates from ``source``'s grid to ``target``'s grid."""
    from hil.geometry import se3_inv

    return target.T_world_grid @ se3_inv(source.T_world_grid)


def task_transform(kind: str, source: Task, target: Task) -> Array:
    """``T_target_source (4, 4)`` for ``kind`` ``"eq1"`` or ``"se3"`` (see module docstring)."""
    if kind == "eq1":
        return eq1_transform(source.location, target.location)
    if kind == "se3":
        return se3_transform(source, target)
    raise AssemblyError(f"assemble.transform must be 'eq1' or 'se3', got {kind!r}")


def transform_record(kind: str, source: Task, target: Task) -> dict[str, Any]:
    """JSON record of a demo's transform: kind, source/target task parameters, the 4x4 matrix."""
    return {
        "kind": kind,
        "source": source.as_dict(),
        "target": target.as_dict(),
        "matrix": np.round(task_transform(kind, source, target), 12).tolist(),
    }


def apply_transform(T: Array, pose: Array, index: NDArray[np.intp] | None = None) -> Array:
    """Poses ``(n, 7)`` mapped by one ``T (4, 4)``, or by ``T[index[i]]`` for ``T (k, 4, 4)``, ``index (n,)``.

    With ``index`` the rotation's quaternion is computed once per distinct transform, not per row.
    """
    T = np.asarray(T, dtype=float)
    pose = np.asarray(pose, dtype=float)
    if T.ndim == 2:
        T, index = T[None], np.zeros(len(pose), dtype=np.intp)
    elif index is None:
        index = np.arange(len(pose))
    qT = matrix_to_quat(T[:, :3, :3])
    p = np.einsum("nij,nj->ni", T[index, :3, :3], pose[:, :3]) + T[index, :3, 3]
    q = quat_mul(qT[index], pose[:, 3:7])
    return np.concatenate([p, normalize_quat(q)], axis=1)


def target_task_for(source: Task, spec: DatasetSpec) -> Task:
    """The target task of a demo: the dataset's location and yaw, the demo's tile size and cells."""
    return Task(
        location=tuple(float(v) for v in spec.target),  # type: ignore[arg-type]
        tile=source.tile,
        n_cells=source.n_cells,
        yaw=float(np.deg2rad(spec.target_yaw_deg)),
    )


# ------------------------------------------------------------------------------------ grid clearance


def _grid_boxes(task: Task) -> tuple[Array, Array]:
    """T-bar boxes in the grid frame: centres ``(B, 3)``, half extents ``(B, 3)`` (axis-aligned there)."""
    from hil.geometry import se3_inv, transform_points

    boxes = task.tbars()
    c = np.array([b.center for b in boxes], dtype=float)
    h = np.array([b.half_extents for b in boxes], dtype=float)
    return transform_points(se3_inv(task.T_world_grid), c), h


def tiles_hit_grid(
    pose_world: Array, inflate: Array | float, task: Task, tol: Array | float = 1e-6, chunk: int = 20000
) -> NDArray[np.bool_]:
    """Vectorised :func:`hil.task.tile_hits_grid`: which tile poses ``(P, 7)`` overlap a T-bar.

    ``inflate (P,)`` m per pose, ``tol (P,)`` m: penetration up to ``tol`` is touching, not a
    collision. Same separating-axis test (15 axes) done in the grid frame, where every T-bar is axis-aligned; poses whose tile cannot
    reach the grid's height band are skipped first. Cross-checked against the scalar version in
    tests. Returns ``(P,)`` bool.
    """
    from hil.geometry import se3_inv

    pose_world = np.asarray(pose_world, dtype=float)
    P = len(pose_world)
    hit = np.zeros(P, dtype=bool)
    if P == 0:
        return hit
    spec = task.spec
    T_grid_world = se3_inv(task.T_world_grid)
    c1 = pose_world[:, :3] @ T_grid_world[:3, :3].T + T_grid_world[:3, 3]
    R1 = np.einsum("ij,njk->nik", T_grid_world[:3, :3], quat_to_matrix(pose_world[:, 3:7]))
    inflate = np.broadcast_to(np.asarray(inflate, dtype=float), (P,))
    tol_all = np.broadcast_to(np.asarray(tol, dtype=float), (P,))
    h1 = np.stack([np.full(P, spec.side / 2), np.full(P, spec.side / 2), np.full(P, spec.thickness / 2)], 1)
    h1 = h1 + inflate[:, None]
    z_ext = np.sum(np.abs(R1[:, 2, :]) * h1, axis=1)
    reach = np.linalg.norm(h1, axis=1)
    bc, bh = _grid_boxes(task)
    lo, hi = (bc - bh).min(axis=0), (bc + bh).max(axis=0)
    near = (c1[:, 2] - z_ext < WEB_HEIGHT) & (c1[:, 2] + z_ext > -FLANGE_THICKNESS)
    near &= np.all((c1[:, :2] + reach[:, None] > lo[:2]) & (c1[:, :2] - reach[:, None] < hi[:2]), axis=1)
    idx = np.flatnonzero(near)
    eye = np.eye(3)
    for s in range(0, len(idx), chunk):
        sel = idx[s : s + chunk]
        c, R, h = c1[sel], R1[sel], h1[sel]
        # Candidate axes (n, 15, 3): box axes, tile axes, and their cross products.
        tile_axes = np.swapaxes(R, 1, 2)  # rows = tile axes in grid frame
        cross = np.cross(eye[None, :, None, :], tile_axes[:, None, :, :]).reshape(len(sel), 9, 3)
        axes = np.concatenate([np.broadcast_to(eye, (len(sel), 3, 3)), tile_axes, cross], axis=1)
        norm = np.linalg.norm(axes, axis=2, keepdims=True)
        valid = norm[..., 0] > 1e-9
        axes = axes / np.where(norm > 1e-9, norm, 1.0)
        r1 = np.sum(h[:, None, :] * np.abs(np.einsum("nak,nik->nai", axes, tile_axes)), axis=2)  # (n, 15)
        r2 = np.einsum("bk,nak->nba", bh, np.abs(axes))  # (n, B, 15)
        d = np.einsum("nbk,nak->nba", bc[None, :, :] - c[:, None, :], axes)  # (n, B, 15)
        separated = (np.abs(d) > r1[:, None, :] + r2 - tol_all[sel, None, None]) & valid[:, None, :]
        hit[sel] = np.any(~np.any(separated, axis=2), axis=1)
    return hit


# ------------------------------------------------------------------------------------ dataset selection


def source_task(rec: Any, ingested_row: pd.Series | None = None) -> Task:
    """A demo's own task from its lake record (tile, location, n_cells, task yaw), else its ingest row."""
    loc = getattr(rec, "location", None)
    tile = getattr(rec, "tile", None)
    n_cells = getattr(rec, "n_cells", None)
    task_d = getattr(rec, "task", None) or {}
    if ingested_row is not None:
        if loc is None and pd.notna(ingested_row.get("location_x")):
            loc = (ingested_row["location_x"], ingested_row["location_y"], ingested_row["location_z"])
        tile = tile or ingested_row.get("tile")
        if n_cells is None and pd.notna(ingested_row.get("n_cells")):
            n_cells = int(ingested_row["n_cells"])
    if loc is None or tile is None:
        raise AssemblyError(f"demo {rec.demo_id}: no task location/tile in its lake metadata or ingest table")
    return Task(
        location=(float(loc[0]), float(loc[1]), float(loc[2])),
        tile=str(tile),
        n_cells=int(n_cells or 1),
        yaw=float(task_d.get("yaw", 0.0) or 0.0),
    )


def dataset_queries(params: Params, name: str) -> list[dict[str, Any]]:
    """The lake queries a dataset declares: one per named demo set (its location within
    ``assemble.set_radius_m``, tile, site, demonstrator) plus the free query, if it has any filter."""
    try:
        spec = params.assemble.datasets[name]
    except KeyError:
        raise AssemblyError(
            f"dataset {name!r} is not declared in assemble.datasets {sorted(params.assemble.datasets)}"
        ) from None
    sets = {s.name: s for s in params.demos.sets}
    queries: list[dict[str, Any]] = []
    for set_name in spec.sets:
        s = sets[set_name]
        queries.append(
            {
                "set": set_name,
                "tile": s.tile,
                "near": tuple(s.location),
                "radius": params.assemble.set_radius_m,
                "site": s.site,
                "demonstrator": s.demonstrator,
            }
        )
    free = {
        "tile": spec.tile,
        "near": tuple(spec.near) if spec.near is not None else None,
        "radius": spec.radius_m if spec.near is not None else None,
        "site": spec.site,
        "demonstrator": spec.demonstrator,
    }
    if spec.demo_ids or any(v is not None for v in free.values()):
        queries.append({"set": None, **free, "demo_ids": tuple(spec.demo_ids)})
    if not queries:
        raise AssemblyError(f"assemble.datasets.{name} declares neither sets nor a query")
    return queries


def select_demos(params: Params, name: str, records: Sequence[Any]) -> list[Any]:
    """Lake records of dataset ``name`` (union of its queries, by demo id, sorted).

    Explicit ``demo_ids`` the lake does not hold raise :class:`AssemblyError` listing them.
    """
    from hil.lake import DemoQuery, query_demos

    spec = params.assemble.datasets[name]
    held = {r.demo_id for r in records}
    missing = [d for d in spec.demo_ids if not any(h.startswith(d) for h in held)]
    if missing:
        raise AssemblyError(f"dataset {name}: demo_ids not in the lake: {missing}")
    chosen: dict[str, Any] = {}
    for q in dataset_queries(params, name):
        dq = DemoQuery(
            tile=q["tile"],
            near=q["near"],
            radius=q["radius"],
            site=q["site"],
            demonstrator=q["demonstrator"],
            demo_ids=tuple(q.get("demo_ids", ())),
        )
        for r in query_demos(records, dq):
            chosen[r.demo_id] = r
    return [chosen[k] for k in sorted(chosen)]


# ------------------------------------------------------------------------------------ assembly


def _read_ingested(ingested_dir: Path, ids: list[str]) -> tuple[pd.DataFrame, pd.DataFrame]:
    traj_p = Path(ingested_dir) / "trajectories.parquet"
    demos_p = Path(ingested_dir) / "demos.parquet"
    for p in (traj_p, demos_p):
        if not p.exists():
            raise FileNotFoundError(f"{p}: no ingested table (run `hil ingest` first)")
    cols = ["demo_id", "t", *POSE_COLUMNS, "primitive", "collision"]
    traj = (
        pd.read_parquet(traj_p, columns=cols, filters=[("demo_id", "in", ids)])
        if ids
        else pd.DataFrame(columns=cols)
    )
    demos = pd.read_parquet(demos_p)
    demos = demos[demos["demo_id"].isin(ids)]
    have = set(traj["demo_id"].unique())
    lacking = [d for d in ids if d not in have]
    if lacking:
        raise AssemblyError(f"{traj_p}: no ingested samples for demos {lacking} (ingest their bags first)")
    # Ingest writes each demo's rows contiguously and in time order; sorting is only paid when not.
    d = traj["demo_id"].to_numpy()
    t = traj["t"].to_numpy()
    change = d[1:] != d[:-1]
    contiguous = int(change.sum()) + 1 == traj["demo_id"].nunique() if len(d) else True
    if not (contiguous and bool(np.all(change | (t[1:] > t[:-1])))):
        traj = traj.sort_values(["demo_id", "t"], kind="stable").reset_index(drop=True)
    return traj, demos.set_index("demo_id")


def segment_table(df: pd.DataFrame) -> pd.DataFrame:
    """Primitive segments of a table sorted by ``demo_id, t``: one row per segment.

    Columns: ``demo_id, seg, primitive, row0, row1`` (rows ``[row0, row1)``), ``t0, t1`` (s; ``t1`` is
    the next segment's first stamp within the demo, so segments join), ``demo`` (demo index).
    Samples without a label ("") belong to no segment.
    """
    demo = df["demo_id"].to_numpy()
    lab = df["primitive"].astype(str).to_numpy()
    t = df["t"].to_numpy(dtype=float)
    n = len(df)
    new_demo = np.r_[True, demo[1:] != demo[:-1]]
    start = np.flatnonzero(new_demo | np.r_[True, lab[1:] != lab[:-1]])
    stop = np.r_[start[1:], n]
    same_demo_next = np.r_[~new_demo[stop[:-1]], False]
    t1 = np.where(same_demo_next, t[np.minimum(stop, n - 1)], t[stop - 1])
    demo_idx = np.cumsum(new_demo) - 1
    seg = pd.DataFrame(
        {
            "demo_id": demo[start],
            "primitive": lab[start],
            "row0": start,
            "row1": stop,
            "t0": t[start],
            "t1": t1,
            "demo": demo_idx[start],
        }
    )
    seg = seg[~seg["primitive"].isin(["", "None", "nan"])].reset_index(drop=True)
    seg["seg"] = seg.groupby("demo_id").cumcount()
    return seg


def assign_cells(seg: pd.DataFrame, end_xy_grid: Array, tasks: dict[str, Task]) -> NDArray[np.intp]:
    """Cell index per segment: a tile cycle starts at each ``approach``; its cell is the one nearest
    (in plan, grid frame) to where the cycle's last segment ends. ``end_xy_grid (n_seg, 2)``."""
    starts_cycle = (seg["primitive"] == "approach").astype(int)
    cycle = (starts_cycle.groupby(seg["demo_id"]).cumsum().clip(lower=1) - 1).astype(int)
    pitch = np.array([tasks[d].spec.pitch for d in seg["demo_id"]])
    n_cells = np.array([tasks[d].n_cells for d in seg["demo_id"]])
    cell_of_seg = np.clip(np.floor(end_xy_grid[:, 0] / pitch).astype(int), 0, n_cells - 1)
    demo_code = pd.factorize(seg["demo_id"])[0]
    key = demo_code.astype(np.int64) * 1_000_000 + cycle.to_numpy()
    last = pd.Series(cell_of_seg).groupby(key).transform("last").to_numpy()
    return last.astype(np.intp)


def _stats(segs: pd.DataFrame) -> dict[str, Any]:
    """Per primitive mean/std of features and context (normalisation lives outside the networks)."""
    out: dict[str, Any] = {}
    cols = FEATURES + CONTEXT
    g = segs.groupby("primitive")[cols]
    mean, std, count = g.mean(), g.std(ddof=0), segs.groupby("primitive").size()
    for prim in mean.index:
        out[str(prim)] = {
            "n_steps": int(count[prim]),
            "features": FEATURES,
            "context": CONTEXT,
            "mean": {c: float(mean.loc[prim, c]) for c in cols},
            "std": {c: float(std.loc[prim, c]) for c in cols},
        }
    return out


def _sha256(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def _parquet_bytes(df: pd.DataFrame) -> bytes:
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    return buf.getvalue()


def assemble_dataset(
    params: Params,
    name: str,
    records: Sequence[Any],
    ingested_dir: Path,
    calibrations: dict[str, dict[str, Any]],
    admit: AdmitFn | None = None,
) -> tuple[dict[str, bytes], dict[str, Any]]:
    """Build dataset ``name`` in memory: ``({file name: bytes}, manifest)`` (see module docstring).

    ``records`` are the lake's demo records (:func:`hil.lake.all_demos`), ``calibrations`` the
    calibration artifacts by site (:func:`hil.calibration.load_calibrations`); each demo is mapped
    with its own site's. Nothing is written here.
    """
    spec = params.assemble.datasets[name]
    kind = params.assemble.transform
    cfg = params.trajectory
    chosen = select_demos(params, name, records)
    if not chosen:
        raise AssemblyError(
            f"dataset {name}: its queries {dataset_queries(params, name)} match no demo in the lake"
        )
    ids = [r.demo_id for r in chosen]
    traj, ing_demos = _read_ingested(ingested_dir, ids)

    # Poor demonstrations (any collision flag) are left out before any work is spent on them.
    poor_ids = sorted(traj.loc[traj["collision"].astype(bool), "demo_id"].unique().tolist())
    traj = traj[~traj["demo_id"].isin(poor_ids)].reset_index(drop=True)
    by_id = {r.demo_id: r for r in chosen}
    good_ids = sorted(set(ids) - set(poor_ids))
    src = {d: source_task(by_id[d], ing_demos.loc[d] if d in ing_demos.index else None) for d in good_ids}
    tgt = {d: target_task_for(src[d], spec) for d in good_ids}
    M = {d: task_transform(kind, src[d], tgt[d]) for d in good_ids}
    calibration = site_calibrations(name, good_ids, by_id, calibrations)
    hmm = _hmm_if_needed(traj, src, calibration, params, name)

    # Demos are processed in batches of contiguous rows (the table is sorted by demo id), which
    # bounds memory for big lakes while every step inside a batch stays vectorised.
    demo_col = traj["demo_id"].to_numpy()
    bounds = np.flatnonzero(np.r_[True, demo_col[1:] != demo_col[:-1], True])
    seg_parts: list[pd.DataFrame] = []
    rejected: dict[str, str] = {}
    auto_labelled: list[str] = []
    for b0 in range(0, len(bounds) - 1, _BATCH_DEMOS):
        b1 = min(b0 + _BATCH_DEMOS, len(bounds) - 1)
        part = traj.iloc[bounds[b0] : bounds[b1]].reset_index(drop=True)
        segs_b, rej_b, auto_b = _process_batch(part, src, tgt, M, calibration, params, hmm, admit)
        seg_parts.append(segs_b)
        rejected.update(rej_b)
        auto_labelled += auto_b
    admitted = [d for d in good_ids if d not in rejected]
    segs = (
        pd.concat(seg_parts, ignore_index=True)
        if seg_parts
        else _resampled_segments(traj.iloc[:0], src, tgt, M, cfg.steps_per_primitive, cfg.interp)
    )
    demos_df = _demo_rows(admitted, by_id, src, tgt, kind, calibration, segs, ing_demos)
    stats = _stats(segs)
    files = {
        "segments.parquet": _parquet_bytes(segs),
        "demos.parquet": _parquet_bytes(demos_df),
        "stats.json": json.dumps(stats, indent=1, sort_keys=True).encode(),
    }
    n_considered = len(good_ids)
    manifest = {
        "dataset": name,
        "spec": spec.model_dump(mode="json"),
        "transform_kind": kind,
        "calibration_id": calibration_set_id(calibration.used()),
        "calibration_ids": calibration.used(),
        "demo_calibration_ids": {d: calibration.id_of(d) for d in admitted},
        "demo_ids": admitted,
        "transforms": {d: transform_record(kind, src[d], tgt[d]) for d in admitted},
        "rejected": rejected,
        "poor_ids": poor_ids,
        "auto_labelled_ids": auto_labelled,
        "counts": {
            "selected": len(ids),
            "poor_left_out": len(poor_ids),
            "considered": n_considered,
            "auto_labelled": len(auto_labelled),
            "admitted": len(admitted),
            "rejected": len(rejected),
            "segments": int(segs[["demo_id", "seg"]].drop_duplicates().shape[0]),
            "steps_per_primitive": cfg.steps_per_primitive,
        },
        "admission_rate": (len(admitted) / n_considered) if n_considered else 0.0,
        "trajectory": cfg.model_dump(mode="json"),
        "files": {k: _sha256(v) for k, v in files.items()},
    }
    manifest["content_hash"] = _sha256(json.dumps(manifest["files"], sort_keys=True).encode())
    return files, manifest


_BATCH_DEMOS = 1000
_HMM_TRAIN_DEMOS = 50


def _world_smoothed(traj: pd.DataFrame, calibration: SiteCalibrations, params: Params) -> pd.DataFrame:
    """DTEC rows -> world (each demo's site calibration) -> smoothed per demo (``trajectory.filter``)."""
    out = traj.copy()
    out[POSE_COLUMNS] = calibration.apply(traj)
    return smooth_table(out, params.trajectory)


def _cell_view(traj: pd.DataFrame, d: str, task: Task) -> tuple[Array, Array, NDArray[np.str_]]:
    rows = (traj["demo_id"] == d).to_numpy()
    pose = apply_transform(task.T_cell_world(0), traj.loc[rows, POSE_COLUMNS].to_numpy(dtype=float))
    return traj.loc[rows, "t"].to_numpy(dtype=float), pose, traj.loc[rows, "primitive"].astype(str).to_numpy()


def _hmm_if_needed(
    traj: pd.DataFrame, src: dict[str, Task], calibration: SiteCalibrations, params: Params, name: str
) -> Any | None:
    """A :class:`hil.trajectory.PrimitiveHMM` fitted on up to 50 labelled demos, if any demo lacks labels.

    Features are computed in each demo's own cell-0 frame (:func:`hil.trajectory.motion_features`);
    a dataset where no demo carries labels cannot be segmented: :class:`AssemblyError`.
    """
    from hil.trajectory import PrimitiveHMM

    labelled = traj["primitive"].astype(str).ne("").groupby(traj["demo_id"]).any()
    if labelled.all():
        return None
    have = labelled.index[labelled].tolist()[:_HMM_TRAIN_DEMOS]
    if not have:
        raise AssemblyError(f"dataset {name}: no demo carries primitive labels, so none can be segmented")
    world = _world_smoothed(traj[traj["demo_id"].isin(have)].reset_index(drop=True), calibration, params)
    return PrimitiveHMM.fit([_cell_view(world, d, src[d]) for d in have])


def _process_batch(
    part: pd.DataFrame,
    src: dict[str, Task],
    tgt: dict[str, Task],
    M: dict[str, Array],
    calibration: SiteCalibrations,
    params: Params,
    hmm: Any | None,
    admit: AdmitFn | None,
) -> tuple[pd.DataFrame, dict[str, str], list[str]]:
    """One batch of good demos: world, smoothing, labels, clearance + admit, segments in the cell frame.

    Returns ``(segments, rejected {id: reason}, auto-labelled ids)``.
    """
    cfg = params.trajectory
    traj = _world_smoothed(part, calibration, params)
    auto: list[str] = []
    if hmm is not None:
        labelled = traj["primitive"].astype(str).ne("").groupby(traj["demo_id"]).any()
        for d in labelled.index[~labelled]:
            t, pose, _ = _cell_view(traj, d, src[d])
            traj.loc[(traj["demo_id"] == d).to_numpy(), "primitive"] = hmm.predict(t, pose)
            auto.append(str(d))

    # Admission: the transformed tile must clear the target grid (by clearance_m before lower).
    demo_codes, demo_uniques = pd.factorize(traj["demo_id"], sort=False)
    M_stack = np.stack([M[d] for d in demo_uniques])
    pose_target = apply_transform(M_stack, traj[POSE_COLUMNS].to_numpy(dtype=float), demo_codes)
    resting = traj["primitive"].isin(UNINFLATED).to_numpy()
    inflate = np.where(resting, 0.0, params.assemble.clearance_m)
    # Resting on the flanges is the goal of lower/release; measured poses sit ~1-3 mm off the truth
    # (tracker distortion left after calibration), so contact there is allowed that much penetration.
    tol = np.where(resting, params.assemble.contact_tol_m, 1e-6)
    hit = np.zeros(len(traj), dtype=bool)
    task_key = np.array([json.dumps(tgt[d].as_dict(), sort_keys=True) for d in demo_uniques])
    for key in np.unique(task_key):
        rows = np.isin(demo_codes, np.flatnonzero(task_key == key))
        hit[rows] = tiles_hit_grid(
            pose_target[rows], inflate[rows], Task.from_dict(json.loads(key)), tol[rows]
        )
    hit_ids = set(traj.loc[hit, "demo_id"].unique().tolist())
    rejected = {str(d): "touches the target grid" for d in demo_uniques if d in hit_ids}
    if admit is not None:
        for d in demo_uniques:
            if d in rejected:
                continue
            rows = demo_codes == demo_uniques.get_loc(d)
            sub = pd.DataFrame(pose_target[rows], columns=POSE_COLUMNS)
            sub.insert(0, "t", traj.loc[rows, "t"].to_numpy())
            sub["primitive"] = traj.loc[rows, "primitive"].to_numpy()
            if not admit(str(d), sub, tgt[d]):
                rejected[str(d)] = "refused by the admit check"
    keep = ~traj["demo_id"].isin(list(rejected)).to_numpy()
    traj = traj[keep].reset_index(drop=True)
    return _resampled_segments(traj, src, tgt, M, cfg.steps_per_primitive, cfg.interp), rejected, auto


def _resampled_segments(
    traj: pd.DataFrame,
    src: dict[str, Task],
    tgt: dict[str, Task],
    M: dict[str, Array],
    steps: int,
    interp: str,
) -> pd.DataFrame:
    """Segments of the admitted, smoothed world table, resampled and expressed in the target cell frame."""
    cols = ["demo_id", "seg", "primitive", "cell", "step", "duration_s", "tile_side", *POSE_COLUMNS]
    if len(traj) == 0:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in cols})
    seg = segment_table(traj)
    t = traj["t"].to_numpy(dtype=float)
    pose = traj[POSE_COLUMNS].to_numpy(dtype=float)
    demo_start = np.flatnonzero(
        np.r_[True, traj["demo_id"].to_numpy()[1:] != traj["demo_id"].to_numpy()[:-1]]
    )
    t0, t1 = seg["t0"].to_numpy(), seg["t1"].to_numpy()
    if interp == "linear":
        res = resample_table(t, pose, demo_start, seg["demo"].to_numpy(), t0, t1, steps)
    else:  # cubic: one scipy spline per segment (per segment, not per sample)
        stop = np.r_[demo_start[1:], len(t)]
        res = np.concatenate(
            [
                resample_segment(
                    t[demo_start[d] : stop[d]], pose[demo_start[d] : stop[d]], a, b, steps, interp
                )
                for d, a, b in zip(seg["demo"].to_numpy(), t0, t1, strict=True)
            ]
        )
    # Cell per segment from where it ends (source grid frame), then the per-(demo, cell) map to the
    # target cell frame: T_cell_world(target, cell) @ M(demo).
    end = res[steps - 1 :: steps, :3]
    ids = seg["demo_id"].to_numpy()
    demo_codes, demo_uniques = pd.factorize(pd.Series(ids))
    T_grid_world = np.stack([np.linalg.inv(src[d].T_world_grid) for d in demo_uniques])[demo_codes]
    end_grid = np.einsum("nij,nj->ni", T_grid_world[:, :3, :3], end) + T_grid_world[:, :3, 3]
    cell = assign_cells(seg, end_grid[:, :2], src)
    # One transform per distinct (demo, cell), applied by index.
    pair_codes, pairs = pd.factorize(pd.Series(ids).astype(str) + "#" + pd.Series(cell).astype(str))
    T_pair = np.stack(
        [tgt[p.split("#")[0]].T_cell_world(int(p.split("#")[1])) @ M[p.split("#")[0]] for p in pairs]
    )
    pose_cell = apply_transform(T_pair, res, np.repeat(pair_codes, steps))
    n_seg = len(seg)
    out = pd.DataFrame(
        {
            "demo_id": np.repeat(ids, steps),
            "seg": np.repeat(seg["seg"].to_numpy(), steps),
            "primitive": np.repeat(seg["primitive"].to_numpy(), steps),
            "cell": np.repeat(cell, steps),
            "step": np.tile(np.arange(steps), n_seg),
            "duration_s": np.repeat(t1 - t0, steps),
            "tile_side": np.repeat([src[d].spec.side for d in ids], steps),
        }
    )
    out[POSE_COLUMNS] = pose_cell
    return out[cols]


def _demo_rows(
    admitted: list[str],
    by_id: dict[str, Any],
    src: dict[str, Task],
    tgt: dict[str, Task],
    kind: str,
    calibration: SiteCalibrations,
    segs: pd.DataFrame,
    ing_demos: pd.DataFrame,
) -> pd.DataFrame:
    """One provenance row per admitted demo (see docs/contracts.md)."""
    seq = segs[segs["step"] == 0].groupby("demo_id", sort=False)["primitive"].agg(list)
    rows = []
    for d in admitted:
        r, s = by_id[d], src[d]
        rows.append(
            {
                "demo_id": d,
                "source": str(getattr(r, "source", "")),
                "site": getattr(r, "site", None),
                "demonstrator": getattr(r, "demonstrator", None),
                "recorded_at": getattr(r, "recorded_at", None),
                "tile": s.tile,
                "tile_side": s.spec.side,
                "n_cells": s.n_cells,
                "source_location_x": s.location[0],
                "source_location_y": s.location[1],
                "source_location_z": s.location[2],
                "target_location_x": tgt[d].location[0],
                "target_location_y": tgt[d].location[1],
                "target_location_z": tgt[d].location[2],
                "calibration_id": calibration.id_of(d),
                "transform": json.dumps(transform_record(kind, s, tgt[d]), sort_keys=True),
                "sequence": json.dumps(list(seq.get(d, []))),
            }
        )
    return pd.DataFrame(rows, columns=None if rows else ["demo_id"])


def write_dataset(files: dict[str, bytes], manifest: dict[str, Any], out: Path) -> None:
    """Write a dataset directory atomically: all files into a temp sibling, then swap it in
    (:func:`hil.io.staged_dir`). A failed or interrupted assembly never leaves a half-written
    dataset, and the previous one survives until the new one is complete."""
    from hil.io import staged_dir

    with staged_dir(Path(out)) as tmp:
        for k, v in files.items():
            (tmp / k).write_bytes(v)
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True))


def run_assemble(
    params: Params,
    name: str,
    out: Path,
    ingested_dir: Path,
    calibration: Path,
    store: Any | None = None,
    records: Sequence[Any] | None = None,
    admit: AdmitFn | None = None,
) -> dict[str, Any]:
    """Stage entry: assemble dataset ``name`` into ``out/`` (segments, demos, stats, manifest).

    ``calibration`` is the directory of per-site artifacts (``data/calibration``) or one artifact
    file (:func:`hil.calibration.load_calibrations`). Demo records come from ``records`` if given,
    else from ``store`` (a lake, :mod:`hil.lake`). Returns a summary: counts, admission rate,
    calibration ids, content hash.
    """
    from hil.calibration import load_calibrations

    calibrations = load_calibrations(Path(calibration))
    if records is None:
        if store is None:
            raise AssemblyError("run_assemble needs a lake store or the demo records")
        from hil.lake import all_demos

        records = all_demos(store)
    files, manifest = assemble_dataset(params, name, records, Path(ingested_dir), calibrations, admit=admit)
    write_dataset(files, manifest, Path(out))
    return {
        "dataset": name,
        "out": str(out),
        **manifest["counts"],
        "admission_rate": manifest["admission_rate"],
        "calibration_id": manifest["calibration_id"],
        "calibration_ids": manifest["calibration_ids"],
        "content_hash": manifest["content_hash"],
    }
