"""Dataset assembly: ingested DTEC tables -> world -> smoothed -> admitted -> cell-frame segments.

Reads the ingest stage's ``trajectories.parquet`` (``demo_id, t`` (s), DTEC-frame pose columns
``x, y, z, qx, qy, qz, qw`` (metres, scalar-last quaternions), ``primitive``, ``collision``) and
``demos.parquet``, streamed in batches of whole demos (:mod:`hil.federated.stream`), and builds a
dataset: ``segments.parquet`` (target cell frames,
:mod:`hil.federated.segments`), ``demos.parquet`` (one provenance row per admitted demo),
``stats.json`` (per primitive mean/std of the features and context) and the manifest (counts,
transforms, calibration ids, file sha256s, content hash). The steps are described in
:mod:`hil.federated`; :func:`run_assemble` is the ``assemble`` stage entry.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from hil.calibration import calibration_set_id
from hil.config import AssembleConfig
from hil.federated.grid import tiles_hit_grid
from hil.federated.segments import resampled_segments
from hil.federated.selection import (
    SiteCalibrations,
    dataset_queries,
    select_demos,
    site_calibrations,
    source_task,
)
from hil.federated.stream import NotStreamable, Scan, SegmentSink, demo_batches, read_demos, scan
from hil.federated.transforms import (
    AssemblyError,
    apply_transform,
    target_task_for,
    task_transform,
    transform_record,
)
from hil.geometry import Array
from hil.io import sha256_file
from hil.task import Task
from hil.trajectory import POSE_COLUMNS, smooth_table

UNINFLATED = ("lower", "release")  # contact with the flanges is the goal here
FEATURES = POSE_COLUMNS
CONTEXT = ["tile_side", "duration_s"]
_BATCH_DEMOS = 500  # demos per batch: bounded memory, linear cost
_HMM_TRAIN_DEMOS = 50  # labelled demos the PrimitiveHMM for unlabelled ones is fitted on

# admit(demo_id, target-world table of that demo (t, x..qw, primitive), target task) -> admitted?
AdmitFn = Callable[[str, pd.DataFrame, Task], bool]


_COLUMNS = ["demo_id", "t", *POSE_COLUMNS, "primitive", "collision"]


def _ingested(ingested_dir: Path, ids: list[str]) -> tuple[Path, pd.DataFrame]:
    """The ingested trajectory table's path and the selected demos' rows of ``demos.parquet``."""
    traj_p = Path(ingested_dir) / "trajectories.parquet"
    demos_p = Path(ingested_dir) / "demos.parquet"
    for p in (traj_p, demos_p):
        if not p.exists():
            raise FileNotFoundError(f"{p}: no ingested table (run `hil ingest` first)")
    demos = pd.read_parquet(demos_p)
    return traj_p, demos[demos["demo_id"].isin(ids)].set_index("demo_id")


def _no_rows(traj_p: Path) -> pd.DataFrame:
    """The ingested table's columns, with their types, and no rows."""
    import pyarrow.parquet as pq

    schema = pq.read_schema(traj_p)
    return schema.empty_table().select(_COLUMNS).to_pandas()


def _sorted_batches(traj_p: Path, ids: set[str]) -> Iterator[pd.DataFrame]:
    """The demos ``ids`` of a table that does not keep each demo's rows together and in time order:
    read whole, sorted by demo and time, then cut into batches of ``_BATCH_DEMOS`` demos."""
    traj = pd.read_parquet(traj_p, columns=_COLUMNS, filters=[("demo_id", "in", sorted(ids))])
    traj = traj.sort_values(["demo_id", "t"], kind="stable").reset_index(drop=True)
    demo_col = traj["demo_id"].to_numpy()
    bounds = np.flatnonzero(np.r_[True, demo_col[1:] != demo_col[:-1], True])
    for b0 in range(0, len(bounds) - 1, _BATCH_DEMOS):
        b1 = min(b0 + _BATCH_DEMOS, len(bounds) - 1)
        yield traj.iloc[bounds[b0] : bounds[b1]].reset_index(drop=True)


def _sha256(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def _parquet_bytes(df: pd.DataFrame) -> bytes:
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    return buf.getvalue()


@dataclass(frozen=True)
class _Selection:
    """The demos a dataset selected and, per good (non-poor) demo, what assembly maps it with (internal).

    ``ids`` every selected demo, ``poor_ids`` those left out (a collision flag), ``good_ids`` the rest,
    sorted; ``by_id`` their lake records; ``src`` / ``tgt`` source and target task, ``M`` the task
    transform ``(4, 4)`` and ``calibration`` the site calibrations of the good demos.
    """

    ids: list[str]
    poor_ids: list[str]
    good_ids: list[str]
    by_id: dict[str, Any]
    src: dict[str, Task]
    tgt: dict[str, Task]
    M: dict[str, Array]
    calibration: SiteCalibrations


def assemble_dataset(
    params: AssembleConfig,
    name: str,
    records: Sequence[Any],
    ingested_dir: Path,
    calibrations: dict[str, dict[str, Any]],
    admit: AdmitFn | None = None,
    scratch: Path | None = None,
) -> tuple[dict[str, bytes | Path], dict[str, Any]]:
    """Build dataset ``name``: ``({file name: bytes, or the path of a big file}, manifest)`` (see
    module docstring). The ingested table is streamed in batches of whole demos; a dataset of more
    than one batch has its ``segments.parquet`` written to a file under ``scratch`` (default: the
    system's temporary directory), which the caller moves or removes.

    ``records`` are the lake's demo records (:func:`hil.lake.all_demos`), ``calibrations`` the
    calibration artifacts by site (:func:`hil.calibration.load_calibrations`); each demo is mapped
    with its own site's. Nothing is written here.
    """
    chosen = select_demos(params, name, records)
    if not chosen:
        raise AssemblyError(
            f"dataset {name}: its queries {dataset_queries(params, name)} match no demo in the lake"
        )
    ids = [r.demo_id for r in chosen]
    traj_p, ing_demos = _ingested(ingested_dir, ids)
    found = scan(traj_p, ids)
    lacking = [d for d in ids if d not in found.present]
    if lacking:
        raise AssemblyError(f"{traj_p}: no ingested samples for demos {lacking} (ingest their bags first)")
    poor_ids = sorted(found.poor)  # left out before any work is spent on them
    sel = _selection(params, name, chosen, poor_ids, ing_demos, calibrations)
    hmm = _hmm_if_needed(traj_p, found, sel, params, name)
    with tempfile.TemporaryDirectory(dir=scratch) as tmp:
        try:
            batches = demo_batches(traj_p, set(sel.good_ids), _COLUMNS, _BATCH_DEMOS)
            sink, rejected, auto_labelled = _process_batches(batches, sel, params, hmm, admit, Path(tmp))
        except NotStreamable:
            batches = _sorted_batches(traj_p, set(sel.good_ids))
            sink, rejected, auto_labelled = _process_batches(batches, sel, params, hmm, admit, Path(tmp))
        admitted = [d for d in sel.good_ids if d not in rejected]
        transforms = _transform_records(params.assemble.transform, sel.src, sel.tgt, admitted)
        demos_df = _demo_rows(admitted, sel.by_id, sel.src, sel.tgt, transforms, sel.calibration, sink)
        cfg = params.trajectory
        empty = resampled_segments(
            _no_rows(traj_p), sel.src, sel.tgt, sel.M, cfg.steps_per_primitive, cfg.interp
        )
        segments = sink.finish(empty)
        if isinstance(segments, Path):  # a big dataset: the file moves out of the scratch directory
            keep = Path(scratch or tempfile.gettempdir()) / f".hil-segments-{uuid.uuid4().hex}.parquet"
            os.replace(segments, keep)
            segments = keep
    files: dict[str, bytes | Path] = {
        "segments.parquet": segments,
        "demos.parquet": _parquet_bytes(demos_df),
        "stats.json": json.dumps(sink.stats(FEATURES, CONTEXT), indent=1, sort_keys=True).encode(),
    }
    manifest = _manifest(
        params, name, sel, admitted, transforms, rejected, auto_labelled, sink.segments, files
    )
    return files, manifest


def _selection(
    params: AssembleConfig,
    name: str,
    chosen: list[Any],
    poor_ids: list[str],
    ing_demos: pd.DataFrame,
    calibrations: dict[str, dict[str, Any]],
) -> _Selection:
    """Source and target task, task transform and site calibration of every good demo of ``chosen``."""
    spec = params.assemble.datasets[name]
    kind = params.assemble.transform
    ids = [r.demo_id for r in chosen]
    by_id = {r.demo_id: r for r in chosen}
    good_ids = sorted(set(ids) - set(poor_ids))
    # Equal tasks (and their transforms) are one object each: a big lake holds few distinct tasks.
    tasks: dict[Task, Task] = {}
    transforms: dict[tuple[Task, Task], Array] = {}
    src: dict[str, Task] = {}
    tgt: dict[str, Task] = {}
    M: dict[str, Array] = {}
    for d in good_ids:
        r = by_id[d]
        own = None if _task_complete(r) or d not in ing_demos.index else ing_demos.loc[d]
        s = src[d] = _one(tasks, source_task(r, own))
        g = tgt[d] = _one(tasks, target_task_for(s, spec))
        if (s, g) not in transforms:
            transforms[(s, g)] = task_transform(kind, s, g)
        M[d] = transforms[(s, g)]
    calibration = site_calibrations(name, good_ids, by_id, calibrations)
    return _Selection(ids, poor_ids, good_ids, by_id, src, tgt, M, calibration)


def _one(tasks: dict[Task, Task], task: Task) -> Task:
    return tasks.setdefault(task, task)


def _task_complete(rec: Any) -> bool:
    """Whether the lake record alone gives the demo's task (no need to look at its ingest row)."""
    return all(getattr(rec, k, None) is not None for k in ("location", "tile", "n_cells"))


def _process_batches(
    batches: Iterator[pd.DataFrame],
    sel: _Selection,
    params: AssembleConfig,
    hmm: Any | None,
    admit: AdmitFn | None,
    scratch: Path,
) -> tuple[SegmentSink, dict[str, str], list[str]]:
    """Every batch of good demos through :func:`_process_batch` into a :class:`SegmentSink`.

    Batches hold ``_BATCH_DEMOS`` whole demos (:mod:`hil.federated.stream`): memory stays bounded
    for big lakes while every step inside a batch is vectorised. Returns ``(the sink, rejected
    {id: reason}, auto-labelled ids)``.
    """
    sink = SegmentSink(scratch / "segments.parquet", FEATURES + CONTEXT)
    rejected: dict[str, str] = {}
    auto_labelled: list[str] = []
    for part in batches:
        segs_b, rej_b, auto_b = _process_batch(
            part, sel.src, sel.tgt, sel.M, sel.calibration, params, hmm, admit
        )
        sink.add(segs_b)
        rejected.update(rej_b)
        auto_labelled += auto_b
    return sink, rejected, auto_labelled


def _manifest(
    params: AssembleConfig,
    name: str,
    sel: _Selection,
    admitted: list[str],
    transforms: dict[tuple[Task, Task], dict[str, Any]],
    rejected: dict[str, str],
    auto_labelled: list[str],
    n_segments: int,
    files: dict[str, bytes | Path],
) -> dict[str, Any]:
    """The dataset's manifest (docs/contracts.md): selection, provenance, counts, file hashes and
    ``content_hash`` (sha256 over the files' sha256s); ``transforms``: :func:`_transform_records`."""
    kind = params.assemble.transform
    cfg = params.trajectory
    calibration = sel.calibration
    n_considered = len(sel.good_ids)
    manifest = {
        "dataset": name,
        "spec": params.assemble.datasets[name].model_dump(mode="json"),
        "transform_kind": kind,
        "calibration_id": calibration_set_id(calibration.used()),
        "calibration_ids": calibration.used(),
        "demo_calibration_ids": {d: calibration.id_of(d) for d in admitted},
        "demo_ids": admitted,
        "transforms": {d: transforms[(sel.src[d], sel.tgt[d])] for d in admitted},
        "rejected": rejected,
        "poor_ids": sel.poor_ids,
        "auto_labelled_ids": auto_labelled,
        "counts": {
            "selected": len(sel.ids),
            "poor_left_out": len(sel.poor_ids),
            "considered": n_considered,
            "auto_labelled": len(auto_labelled),
            "admitted": len(admitted),
            "rejected": len(rejected),
            "segments": n_segments,
            "steps_per_primitive": cfg.steps_per_primitive,
        },
        "admission_rate": (len(admitted) / n_considered) if n_considered else 0.0,
        "trajectory": cfg.model_dump(mode="json"),
        "files": {k: _sha256(v) if isinstance(v, bytes) else sha256_file(v) for k, v in files.items()},
    }
    manifest["content_hash"] = _sha256(json.dumps(manifest["files"], sort_keys=True).encode())
    return manifest


def _transform_records(
    kind: str, src: dict[str, Task], tgt: dict[str, Task], ids: Sequence[str]
) -> dict[tuple[Task, Task], dict[str, Any]]:
    """The transform record of each distinct (source, target) task pair of the demos ``ids``."""
    out: dict[tuple[Task, Task], dict[str, Any]] = {}
    for d in ids:
        if (src[d], tgt[d]) not in out:
            out[(src[d], tgt[d])] = transform_record(kind, src[d], tgt[d])
    return out


def _world_smoothed(
    traj: pd.DataFrame, calibration: SiteCalibrations, params: AssembleConfig
) -> pd.DataFrame:
    """DTEC rows -> world (each demo's site calibration) -> smoothed per demo (``trajectory.filter``)."""
    out = traj.copy()
    out[POSE_COLUMNS] = calibration.apply(traj)
    return smooth_table(out, params.trajectory)


def _cell_view(traj: pd.DataFrame, d: str, task: Task) -> tuple[Array, Array, NDArray[np.str_]]:
    rows = (traj["demo_id"] == d).to_numpy()
    pose = apply_transform(task.T_cell_world(0), traj.loc[rows, POSE_COLUMNS].to_numpy(dtype=float))
    return traj.loc[rows, "t"].to_numpy(dtype=float), pose, traj.loc[rows, "primitive"].astype(str).to_numpy()


def _hmm_if_needed(
    traj_p: Path, found: Scan, sel: _Selection, params: AssembleConfig, name: str
) -> Any | None:
    """A :class:`hil.trajectory.PrimitiveHMM` fitted on up to 50 labelled demos, if any good demo
    lacks labels.

    Features are computed in each demo's own cell-0 frame (:func:`hil.trajectory.motion_features`);
    a dataset where no demo carries labels cannot be segmented: :class:`AssemblyError`.
    """
    from hil.trajectory import PrimitiveHMM

    if all(d in found.labelled for d in sel.good_ids):
        return None
    have = [d for d in sel.good_ids if d in found.labelled][:_HMM_TRAIN_DEMOS]
    if not have:
        raise AssemblyError(f"dataset {name}: no demo carries primitive labels, so none can be segmented")
    rows = read_demos(traj_p, have, _COLUMNS).sort_values(["demo_id", "t"], kind="stable")
    world = _world_smoothed(rows.reset_index(drop=True), sel.calibration, params)
    return PrimitiveHMM.fit([_cell_view(world, d, sel.src[d]) for d in have])


def _process_batch(
    part: pd.DataFrame,
    src: dict[str, Task],
    tgt: dict[str, Task],
    M: dict[str, Array],
    calibration: SiteCalibrations,
    params: AssembleConfig,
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
    return resampled_segments(traj, src, tgt, M, cfg.steps_per_primitive, cfg.interp), rejected, auto


def _demo_rows(
    admitted: list[str],
    by_id: dict[str, Any],
    src: dict[str, Task],
    tgt: dict[str, Task],
    transforms: dict[tuple[Task, Task], dict[str, Any]],
    calibration: SiteCalibrations,
    sink: SegmentSink,
) -> pd.DataFrame:
    """One provenance row per admitted demo (see docs/contracts.md); ``transforms``:
    :func:`_transform_records`."""
    if not admitted:
        return pd.DataFrame(columns=["demo_id"])
    seq = sink.sequences
    records = {pair: json.dumps(rec, sort_keys=True) for pair, rec in transforms.items()}
    recs = [by_id[d] for d in admitted]
    own = [src[d] for d in admitted]
    target = [tgt[d].location for d in admitted]
    # Column by column: a dataset of 100,000 demos does not build 100,000 row dicts.
    return pd.DataFrame(
        {
            "demo_id": admitted,
            "source": [str(getattr(r, "source", "")) for r in recs],
            "site": [getattr(r, "site", None) for r in recs],
            "demonstrator": [getattr(r, "demonstrator", None) for r in recs],
            "recorded_at": [getattr(r, "recorded_at", None) for r in recs],
            "tile": [s.tile for s in own],
            "tile_side": [s.spec.side for s in own],
            "n_cells": [s.n_cells for s in own],
            **{f"source_location_{a}": [s.location[i] for s in own] for i, a in enumerate("xyz")},
            **{f"target_location_{a}": [loc[i] for loc in target] for i, a in enumerate("xyz")},
            "calibration_id": [calibration.id_of(d) for d in admitted],
            "transform": [records[(s, tgt[d])] for d, s in zip(admitted, own, strict=True)],
            "sequence": [json.dumps(list(seq.get(d, []))) for d in admitted],
        }
    )


def write_dataset(files: dict[str, bytes | Path], manifest: dict[str, Any], out: Path) -> None:
    """Write a dataset directory atomically: all files into a temp sibling, then swap it in
    (:func:`hil.io.staged_dir`). A failed or interrupted assembly never leaves a half-written
    dataset, and the previous one survives until the new one is complete."""
    from hil.io import staged_dir

    with staged_dir(Path(out)) as tmp:
        for k, v in files.items():
            if isinstance(v, Path):
                shutil.move(v, tmp / k)  # a big file written while assembling
            else:
                (tmp / k).write_bytes(v)
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True))


def run_assemble(
    params: AssembleConfig,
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
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    files, manifest = assemble_dataset(
        params, name, records, Path(ingested_dir), calibrations, admit=admit, scratch=out.parent
    )
    try:
        write_dataset(files, manifest, out)
    finally:
        for v in files.values():
            if isinstance(v, Path):
                v.unlink(missing_ok=True)
    return {
        "dataset": name,
        "out": str(out),
        **manifest["counts"],
        "admission_rate": manifest["admission_rate"],
        "calibration_id": manifest["calibration_id"],
        "calibration_ids": manifest["calibration_ids"],
        "content_hash": manifest["content_hash"],
    }
