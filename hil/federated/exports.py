"""Datasets handed to robot-learning tools: one assembled dataset (``data/datasets/<name>/``,
docs/contracts.md) written as a LeRobot v3.0 dataset or as a robomimic HDF5 file.

**Episodes and frames.** One demonstration is one episode, in the order of ``demos.parquet``; its
frames are the dataset's rows, segment after segment (``seg``, then ``step``), nothing resampled or
dropped: an export has exactly the dataset's rows. Every primitive was resampled to ``S`` steps over
its own measured duration, so the step rate differs between primitives, and a primitive's last step
and the next one's first are the same instant (segments join there). The primitive is each frame's
task: LeRobot's per-frame ``task_index`` (``meta/tasks.parquet`` holds the strings ``approach``,
``transport``, ...), robomimic's ``obs/primitive``. Task indices follow
:data:`hil.trajectory.ALL_PRIMITIVES` (then any other label, sorted), for the primitives the dataset
has.

**Frames and units.** A pose is the tile's ``(x, y, z, qx, qy, qz, qw)``: metres and a scalar-last
unit quaternion, in the target cell frame of the frame's ``cell`` as the dataset holds it
(:meth:`hil.task.Task.T_world_cell`: origin at the cell centre on the flange plane, the grid's axes;
``cell`` is 0 except in multi-cell tasks).

**Actions.** The pose the tile moves to: the next frame's. The last frame of an episode, and of a
cell's tile cycle (the next frame is another tile), holds its own pose.

- LeRobot ``action`` ``(7,)``: that pose, absolute, as LeRobot datasets of position-controlled arms
  record the commanded next state.
- robomimic ``actions`` ``(6,)``: the move to it, position delta (m) and rotation vector of
  ``q_next * q^-1`` (rad), both in the cell frame, as robosuite's OSC_POSE deltas. robomimic's
  policies squash actions into [-1, 1] (tanh) and its ``get_dataset_info.py`` requires that range;
  absolute positions in the cell frame reach about 2 m, per-step moves a few centimetres.

**LeRobot v3.0** (a directory): ``data/chunk-000/file-000.parquet`` (one row per frame:
``observation.state``, ``action``, ``observation.tile_side``, ``observation.cell``, ``time_s``
(measured seconds since the demonstration's first frame), ``timestamp``, ``frame_index``,
``episode_index``, ``index``, ``task_index``; whole episodes per file, a new file past
:data:`DATA_FILES_SIZE_IN_MB`), ``meta/info.json``, ``meta/stats.json`` (per feature ``min``,
``max``, ``mean``, ``std``, ``count`` and the quantiles ``q01 .. q99``), ``meta/tasks.parquet``
(index ``task``, column ``task_index``), ``meta/episodes/chunk-000/file-000.parquet`` (per episode
its ``tasks``, ``length``, data file, ``dataset_from_index`` / ``dataset_to_index``, ``demo_id``
and its own ``stats/<feature>/<stat>``) and ``meta/hil_source.json`` (which dataset, its content
hash). LeRobot assumes frames ``1 / fps`` apart: ``fps`` is the dataset's median step rate and
``timestamp = frame_index / fps`` (the step clock); ``time_s`` keeps the measured time.

**robomimic** (one file): ``data`` with attributes ``total`` (frames) and ``env_args`` (JSON:
``env_name``, ``type``, ``env_kwargs`` with the task and the primitive names), per demonstration
``data/demo_<i>`` with ``num_samples`` and ``demo_id``, ``obs/`` and ``next_obs/`` (``tile_pos``
``(N, 3)``, ``tile_quat`` ``(N, 4)``, ``primitive``, ``cell`` ``(N, 1)`` int, ``tile_side`` ``(N, 1)``
m), ``actions`` ``(N, 6)``, ``rewards`` and ``dones`` ``(N,)`` (1 on the last frame: every admitted
demonstration installs its tile) and ``time_s`` ``(N,)``. No ``mask/``: datasets have no train /
validation split (training's held-out scores come from k folds over the demos). No robomimic
environment simulates the task (``type`` is gym's, for the metadata only): train with rollouts off
and evaluate with ``hil execute``.

Both are written into a temporary sibling of ``out`` renamed into place at the end; an ``out`` that
exists and is not empty is a :class:`DatasetExportError`, never replaced.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.geometry import Array

DATASET_FORMATS: tuple[str, ...] = ("lerobot", "robomimic")
POSE_NAMES: tuple[str, ...] = ("x", "y", "z", "qx", "qy", "qz", "qw")
LEROBOT_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # LeRobot's default: files per chunk directory
DATA_FILES_SIZE_IN_MB = 100  # LeRobot's default: a data (and episodes) file is cut past this size
VIDEO_FILES_SIZE_IN_MB = 200  # LeRobot's default; an export has no videos
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
QUANTILES: tuple[float, ...] = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's q01 .. q99
ROBOMIMIC_ENV_NAME = "hil-ceiling-tile"
ROBOMIMIC_GYM_TYPE = 2  # robomimic's EnvType.GYM_TYPE
FRAME = "target cell frame of the frame's cell (hil.task.Task.T_world_cell)"


class DatasetExportError(ValueError):
    """A dataset that cannot be exported, or an output path that cannot be written."""


@dataclass(frozen=True)
class Episodes:
    """A dataset as episodes, one per demonstration, frames back to back (module docstring).

    Per frame: ``pose (n, 7)`` and ``action (n, 7)`` (the next pose, or the frame's own where
    ``hold (n,)``: the next frame is another tile) in the cell frame, ``task_index (n,)`` into
    ``tasks``, ``cell (n,)``, ``tile_side (n,)`` m, ``time_s (n,)`` s since the episode's first frame.
    Per episode: ``demo_ids``, ``lengths``. ``steps`` per primitive segment; ``fps`` the median step
    rate (frames per second, >= 1); ``tiles`` the tile sizes of the demos.
    """

    name: str
    tasks: tuple[str, ...]
    demo_ids: tuple[str, ...]
    lengths: NDArray[np.int64]
    pose: Array
    action: Array
    hold: NDArray[np.bool_]
    task_index: NDArray[np.int64]
    cell: NDArray[np.int64]
    tile_side: Array
    time_s: Array
    steps: int
    fps: int
    manifest: dict[str, Any]
    tiles: tuple[str, ...] = ()

    @property
    def n_frames(self) -> int:
        return len(self.pose)

    @property
    def bounds(self) -> NDArray[np.int64]:
        """``(n_episodes + 1,)``: episode ``i`` is frames ``bounds[i]:bounds[i + 1]``."""
        return np.concatenate([[0], np.cumsum(self.lengths)]).astype(np.int64)

    @property
    def episode_index(self) -> NDArray[np.int64]:
        """``(n,)``: the episode of each frame."""
        return np.repeat(np.arange(len(self.lengths), dtype=np.int64), self.lengths)

    @property
    def frame_index(self) -> NDArray[np.int64]:
        """``(n,)``: each frame's index within its episode."""
        return np.arange(self.n_frames, dtype=np.int64) - np.repeat(self.bounds[:-1], self.lengths)


@dataclass(frozen=True)
class ExportSummary:
    """What an export wrote: ``path`` (the directory or the file), its episodes, frames and tasks."""

    path: Path
    format: str
    episodes: int
    frames: int
    tasks: int

    def line(self) -> str:
        """The one-line summary ``hil export dataset`` prints."""
        kind = f"LeRobot {LEROBOT_VERSION}" if self.format == "lerobot" else "robomimic HDF5"
        return (
            f"wrote {self.path}: {self.episodes} episodes, {self.frames} frames ({kind}, {self.tasks} tasks)"
        )


# ------------------------------------------------------------------------------------------ reading


def dataset_dir(datasets_root: Path, name: str) -> Path:
    """``datasets_root/name``, checked: :class:`DatasetExportError` names a missing root or an
    unknown dataset and lists the datasets that are there."""
    root = Path(datasets_root)
    if not root.is_dir():
        raise DatasetExportError(
            f"{root}: no such directory (no datasets assembled here: run `hil assemble`, or give --datasets DIR)"
        )
    d = root / name
    if not name or Path(name).name != name or name in (".", ".."):
        raise DatasetExportError(f"{d}: not a dataset name (give a name such as D3)")
    if not d.is_dir():
        known = sorted(
            p.name for p in root.iterdir() if not p.name.startswith(".") and (p / "manifest.json").is_file()
        )
        raise DatasetExportError(f"{d}: no such dataset (datasets in {root}: {', '.join(known) or 'none'})")
    return d


def task_names(labels: list[str]) -> tuple[str, ...]:
    """The task strings of the primitive ``labels`` present: in the order of
    :data:`hil.trajectory.ALL_PRIMITIVES`, then any other label, sorted."""
    from hil.trajectory import ALL_PRIMITIVES

    present = set(labels)
    return tuple(p for p in ALL_PRIMITIVES if p in present) + tuple(sorted(present - set(ALL_PRIMITIVES)))


def load_episodes(directory: Path, name: str | None = None) -> Episodes:
    """The dataset in ``directory`` as :class:`Episodes`.

    Read and checked as the train stage reads it (missing files or columns, no rows, ragged
    segments are errors naming the file); demos in the order of ``demos.parquet``, each demo's rows
    by ``seg`` and ``step``.
    """
    import pandas as pd

    from hil.train.data import POSE_COLS, read_json, read_tables

    d = Path(directory)
    seg, demos, steps = read_tables(d)
    manifest = read_json(d / "manifest.json")
    ids = seg["demo_id"].astype(str)
    present = set(ids.unique())
    order = [i for i in dict.fromkeys(demos["demo_id"].astype(str)) if i in present]
    rank = ids.map({demo_id: k for k, demo_id in enumerate(order)})
    seg = seg[rank.notna()].assign(_rank=rank[rank.notna()].astype(np.int64))
    seg = seg.sort_values(["_rank", "seg", "step"], kind="stable")
    prim = seg["primitive"].astype(str)
    tasks = task_names(prim.unique().tolist())
    pose = seg[POSE_COLS].to_numpy(dtype=float)
    lengths = seg.groupby("_rank", sort=True).size().to_numpy().astype(np.int64)
    duration = seg["duration_s"].to_numpy(dtype=float)
    cell = seg["cell"].to_numpy().astype(np.int64)
    bounds = np.r_[0, np.cumsum(lengths)]
    # The action holds where the next frame is another tile: a new episode, another cell, or a
    # new tile cycle (an approach begins).
    hold = np.zeros(len(seg), dtype=bool)
    hold[bounds[1:] - 1] = True
    new_tile = (seg["step"].to_numpy() == 0) & (prim.to_numpy() == "approach")
    hold[:-1] |= (cell[1:] != cell[:-1]) | new_tile[1:]
    nxt = np.r_[np.arange(1, len(seg)), len(seg) - 1]
    return Episodes(
        name=name or d.name,
        tasks=tasks,
        demo_ids=tuple(order),
        lengths=lengths,
        pose=pose,
        action=np.where(hold[:, None], pose, pose[nxt]),
        hold=hold,
        task_index=pd.Categorical(prim, categories=list(tasks)).codes.astype(np.int64),
        cell=cell,
        tile_side=seg["tile_side"].to_numpy(dtype=float),
        time_s=_elapsed(duration, steps, bounds),
        steps=steps,
        fps=_median_rate(duration[::steps], steps),
        manifest=manifest,
        tiles=tuple(sorted(demos["tile"].astype(str).unique())) if "tile" in demos.columns else (),
    )


def _elapsed(duration: Array, steps: int, bounds: NDArray[Any]) -> Array:
    """Seconds since each frame's episode began: a segment's ``steps`` span its ``duration``,
    segments back to back. ``duration (n,)`` per frame (constant within a segment)."""
    n = len(duration)
    seg_dur = duration[::steps]
    frac = np.tile(np.linspace(0.0, 1.0, steps) if steps > 1 else np.zeros(1), n // steps)
    start = np.r_[0.0, np.cumsum(seg_dur)[:-1]]  # over the whole table ...
    first_seg = bounds[:-1] // steps
    episode_of_seg = np.repeat(np.arange(len(first_seg)), np.diff(bounds) // steps)
    start = start - start[first_seg][episode_of_seg]  # ... from each episode's first segment
    return np.asarray(np.repeat(start, steps) + np.repeat(seg_dur, steps) * frac, dtype=float)


def _median_rate(seg_duration: Array, steps: int) -> int:
    """Frames per second of the median step (``steps`` per segment of ``seg_duration`` s), >= 1."""
    dt = seg_duration / max(steps - 1, 1)
    dt = dt[np.isfinite(dt) & (dt > 0)]
    return max(1, round(1.0 / float(np.median(dt)))) if len(dt) else 1


# --------------------------------------------------------------------------------- output paths


def robomimic_path(out: Path) -> Path:
    """The file a robomimic export writes: ``out``, with ``.hdf5`` added unless it ends in
    ``.hdf5`` or ``.h5``."""
    out = Path(out)
    return out if out.suffix in (".hdf5", ".h5") else out.with_name(out.name + ".hdf5")


def check_out(out: Path, fmt: str) -> Path:
    """The path ``fmt`` writes for ``--out``, which must not exist or be empty (a directory for
    ``lerobot``, a file for ``robomimic``); :class:`DatasetExportError` names it and why not."""
    path = Path(out) if fmt == "lerobot" else robomimic_path(out)
    if not (path.exists() or path.is_symlink()):
        return path
    if fmt == "lerobot" and not path.is_dir():
        raise DatasetExportError(f"{path}: exists and is not a directory (a LeRobot export is a directory)")
    if fmt == "robomimic" and path.is_dir():
        raise DatasetExportError(f"{path}: is a directory (give the .hdf5 file to write)")
    if (path.is_dir() and any(path.iterdir())) or (path.is_file() and path.stat().st_size > 0):
        raise DatasetExportError(f"{path}: exists and is not empty (give a new --out, or remove it first)")
    return path


# ------------------------------------------------------------------------------------------ export


def export_dataset(
    datasets_root: Path,
    name: str,
    fmt: str,
    out: Path,
    max_file_bytes: float = DATA_FILES_SIZE_IN_MB * 1e6,
) -> ExportSummary:
    """Export dataset ``name`` of ``datasets_root`` in ``fmt`` (:data:`DATASET_FORMATS`) to ``out``.

    Checks the format, the dataset and ``out`` before reading anything; ``max_file_bytes`` cuts
    LeRobot's files (:func:`write_lerobot`)."""
    if fmt not in DATASET_FORMATS:
        raise DatasetExportError(f"--format must be one of {list(DATASET_FORMATS)}, got {fmt!r}")
    src = dataset_dir(datasets_root, name)
    path = check_out(out, fmt)
    ep = load_episodes(src, name)
    written = write_lerobot(ep, path, max_file_bytes) if fmt == "lerobot" else write_robomimic(ep, path)
    return ExportSummary(written, fmt, len(ep.lengths), ep.n_frames, len(ep.tasks))


# ---------------------------------------------------------------------------------------- LeRobot


def lerobot_features() -> dict[str, dict[str, Any]]:
    """``info.json``'s ``features``: per column its ``dtype``, ``shape`` and ``names``."""
    pose = {"dtype": "float32", "shape": [7], "names": list(POSE_NAMES)}
    scalar = {"shape": [1], "names": None}
    return {
        "observation.state": pose,
        "action": dict(pose),
        "observation.tile_side": {"dtype": "float32", "shape": [1], "names": ["tile_side_m"]},
        "observation.cell": {"dtype": "int64", "shape": [1], "names": ["cell"]},
        "time_s": {"dtype": "float32", **scalar},
        "timestamp": {"dtype": "float32", **scalar},
        "frame_index": {"dtype": "int64", **scalar},
        "episode_index": {"dtype": "int64", **scalar},
        "index": {"dtype": "int64", **scalar},
        "task_index": {"dtype": "int64", **scalar},
    }


def lerobot_frames(ep: Episodes) -> dict[str, NDArray[Any]]:
    """Every frame column ``(n, *shape)`` in its feature's dtype (:func:`lerobot_features`)."""
    frame = ep.frame_index
    cols: dict[str, NDArray[Any]] = {
        "observation.state": ep.pose,
        "action": ep.action,
        "observation.tile_side": ep.tile_side[:, None],
        "observation.cell": ep.cell[:, None],
        "time_s": ep.time_s[:, None],
        "timestamp": (frame / ep.fps)[:, None],
        "frame_index": frame[:, None],
        "episode_index": ep.episode_index[:, None],
        "index": np.arange(ep.n_frames, dtype=np.int64)[:, None],
        "task_index": ep.task_index[:, None],
    }
    feats = lerobot_features()
    return {k: np.ascontiguousarray(v, dtype=feats[k]["dtype"]) for k, v in cols.items()}


def feature_stats(x: NDArray[Any]) -> dict[str, list[float] | list[int]]:
    """LeRobot's statistics of one feature ``x (n, d)``: per dimension ``min``, ``max``, ``mean``,
    ``std`` (population), the :data:`QUANTILES` (``q01`` ...; exact, numpy's linear rule) and
    ``count`` ``[n]``."""
    v = np.asarray(x, dtype=np.float64)
    out: dict[str, list[float] | list[int]] = {
        "min": v.min(axis=0).tolist(),
        "max": v.max(axis=0).tolist(),
        "mean": v.mean(axis=0).tolist(),
        "std": v.std(axis=0).tolist(),
        "count": [len(v)],
    }
    for q, row in zip(QUANTILES, np.quantile(v, QUANTILES, axis=0), strict=True):
        out[f"q{round(q * 100):02d}"] = row.tolist()
    return out


def file_groups(sizes: NDArray[Any], limit: float) -> list[tuple[int, int]]:
    """Consecutive items (``sizes``, one per item) grouped into files of at most ``limit`` each
    (an item larger than ``limit`` gets a file of its own): ``[(first, stop), ...]``."""
    groups: list[tuple[int, int]] = []
    start, total = 0, 0.0
    for i, s in enumerate(sizes):
        if i > start and total + s > limit:
            groups.append((start, i))
            start, total = i, 0.0
        total += float(s)
    if len(sizes):
        groups.append((start, len(sizes)))
    return groups


def chunk_file(k: int) -> tuple[int, int]:
    """The ``(chunk_index, file_index)`` of the ``k``-th file: :data:`CHUNKS_SIZE` files a chunk."""
    return k // CHUNKS_SIZE, k % CHUNKS_SIZE


def _arrow(x: NDArray[Any], shape: list[int]) -> Any:
    """A parquet column for ``x (n, *shape)``: a scalar for shape ``[1]``, else a fixed-size list
    (what ``datasets`` makes of LeRobot's ``Sequence(length=d)``)."""
    import pyarrow as pa

    if shape == [1]:
        return pa.array(x[:, 0])
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), shape[0])


def write_lerobot(ep: Episodes, out: Path, max_file_bytes: float = DATA_FILES_SIZE_IN_MB * 1e6) -> Path:
    """Write ``ep`` as a LeRobot v3.0 dataset directory ``out`` (module docstring), staged
    (:func:`hil.io.staged_dir`). Data files hold whole episodes, a new file past ``max_file_bytes``
    (uncompressed). Returns ``out``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from hil.io import staged_dir

    feats = lerobot_features()
    cols = lerobot_frames(ep)
    row_bytes = sum(v.dtype.itemsize * int(np.prod(v.shape[1:])) for v in cols.values())
    bounds = ep.bounds
    data_files = file_groups(ep.lengths * row_bytes, max_file_bytes)
    file_of_episode = np.repeat(np.arange(len(data_files)), [b - a for a, b in data_files])
    with staged_dir(Path(out)) as tmp:
        for k, (a, b) in enumerate(data_files):
            lo, hi = int(bounds[a]), int(bounds[b])
            table = pa.table({c: _arrow(v[lo:hi], feats[c]["shape"]) for c, v in cols.items()})
            chunk, file = chunk_file(k)
            path = tmp / DATA_PATH.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table, path)
        episodes = _episode_rows(ep, cols, [chunk_file(int(k)) for k in file_of_episode])
        _write_episode_files(episodes, tmp, max_file_bytes)
        _write_lerobot_meta(ep, cols, tmp)
    return Path(out)


def _episode_rows(
    ep: Episodes, cols: dict[str, NDArray[Any]], data_file: list[tuple[int, int]]
) -> list[dict[str, Any]]:
    """One ``meta/episodes`` row per episode: its tasks (in order of appearance), length, data file,
    frame range, demo id and per-feature statistics."""
    rows = []
    bounds = ep.bounds
    for i, demo_id in enumerate(ep.demo_ids):
        lo, hi = int(bounds[i]), int(bounds[i + 1])
        seen = dict.fromkeys(ep.task_index[lo:hi].tolist())
        row: dict[str, Any] = {
            "episode_index": i,
            "tasks": [ep.tasks[t] for t in seen],
            "length": hi - lo,
            "data/chunk_index": data_file[i][0],
            "data/file_index": data_file[i][1],
            "dataset_from_index": lo,
            "dataset_to_index": hi,
            "demo_id": demo_id,
        }
        for c, v in cols.items():
            for stat, value in feature_stats(v[lo:hi]).items():
                row[f"stats/{c}/{stat}"] = value
        rows.append(row)
    return rows


def _write_episode_files(rows: list[dict[str, Any]], root: Path, max_file_bytes: float) -> None:
    """``meta/episodes/chunk-*/file-*.parquet``: the rows, a new file past ``max_file_bytes``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    sizes = np.array([len(json.dumps(r)) for r in rows], dtype=float)  # about its size in a file
    for k, (a, b) in enumerate(file_groups(sizes, max_file_bytes)):
        chunk, file = chunk_file(k)
        part = [
            {**r, "meta/episodes/chunk_index": chunk, "meta/episodes/file_index": file} for r in rows[a:b]
        ]
        path = root / EPISODES_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(part), path)


def _write_lerobot_meta(ep: Episodes, cols: dict[str, NDArray[Any]], root: Path) -> None:
    """``meta/info.json``, ``meta/stats.json``, ``meta/tasks.parquet``, ``meta/hil_source.json``."""
    import pandas as pd

    meta = root / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    n_episodes = len(ep.lengths)
    info = {
        "codebase_version": LEROBOT_VERSION,
        "robot_type": None,  # human demonstrations of the tile's pose, no robot's joints
        "total_episodes": n_episodes,
        "total_frames": ep.n_frames,
        "total_tasks": len(ep.tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
        "fps": ep.fps,
        "splits": {"train": f"0:{n_episodes}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": lerobot_features(),
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    stats = {c: feature_stats(v) for c, v in cols.items()}
    (meta / "stats.json").write_text(json.dumps(stats, indent=4))
    tasks = pd.DataFrame(
        {"task_index": np.arange(len(ep.tasks), dtype=np.int64)}, index=pd.Index(list(ep.tasks), name="task")
    )
    tasks.to_parquet(meta / "tasks.parquet")
    (meta / "hil_source.json").write_text(json.dumps(source_record(ep), indent=1, sort_keys=True))


def source_record(ep: Episodes) -> dict[str, Any]:
    """Where an export comes from and what its columns mean (JSON-ready)."""
    m = ep.manifest
    spec = m.get("spec") if isinstance(m.get("spec"), dict) else None
    return {
        "dataset": ep.name,
        "content_hash": m.get("content_hash"),
        "calibration_id": m.get("calibration_id"),
        "task": None
        if spec is None
        else {
            "location": spec.get("target"),
            "tile": spec.get("target_tile"),
            "yaw_deg": spec.get("target_yaw_deg"),
        },
        "tiles": list(ep.tiles),
        "primitives": list(ep.tasks),
        "steps_per_primitive": ep.steps,
        "frame": FRAME,
        "pose": list(POSE_NAMES),
        "action": "the next frame's pose; the last frame of an episode or of a cell's cycle holds its own",
        "timestamp": "frame_index / fps (fps: the median step rate); time_s: measured seconds since the demonstration began",
    }


# -------------------------------------------------------------------------------------- robomimic


def delta_actions(pose: Array, target: Array) -> Array:
    """The moves ``(n, 6)`` from ``pose (n, 7)`` to ``target (n, 7)``: position delta (m) and the
    rotation vector of ``q_target * q^-1`` (rad), both in the poses' frame."""
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_quat(target[:, 3:]) * Rotation.from_quat(pose[:, 3:]).inv()
    return np.concatenate([target[:, :3] - pose[:, :3], rot.as_rotvec()], axis=1)


def env_args(ep: Episodes) -> dict[str, Any]:
    """robomimic's ``env_args``: ``env_name``, ``type`` and ``env_kwargs`` (the task, the primitive
    names ``obs/primitive`` indexes, the frame and the action convention)."""
    src = source_record(ep)
    kwargs = {k: src[k] for k in ("dataset", "content_hash", "calibration_id", "task", "tiles", "primitives")}
    kwargs |= {
        "steps_per_primitive": ep.steps,
        "frame": FRAME,
        "actions": "position delta (m) and rotation vector (rad) to the next frame's pose, cell frame; "
        "zero on the last frame of an episode or of a cell's cycle",
    }
    return {"env_name": ROBOMIMIC_ENV_NAME, "type": ROBOMIMIC_GYM_TYPE, "env_kwargs": kwargs}


def _robomimic_obs(ep: Episodes, idx: NDArray[Any]) -> dict[str, NDArray[Any]]:
    """The observations of frames ``idx``: tile position, quaternion, primitive, cell, tile side."""
    return {
        "tile_pos": ep.pose[idx, :3],
        "tile_quat": ep.pose[idx, 3:],
        "primitive": ep.task_index[idx, None],
        "cell": ep.cell[idx, None],
        "tile_side": ep.tile_side[idx, None],
    }


def write_robomimic(ep: Episodes, out: Path) -> Path:
    """Write ``ep`` as one robomimic HDF5 file ``out`` (module docstring), staged
    (:func:`hil.io.staged_file`). Returns ``out``."""
    import h5py

    from hil.io import staged_file

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    actions = delta_actions(ep.pose, ep.action)
    bounds = ep.bounds
    with staged_file(out) as tmp, h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        data.attrs["total"] = ep.n_frames
        data.attrs["env_args"] = json.dumps(env_args(ep), indent=4)
        for i, demo_id in enumerate(ep.demo_ids):
            lo, hi = int(bounds[i]), int(bounds[i + 1])
            n = hi - lo
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = n
            g.attrs["demo_id"] = demo_id
            here = np.arange(lo, hi)
            for key, idx in (("obs", here), ("next_obs", np.r_[here[1:], hi - 1])):
                for k, v in _robomimic_obs(ep, idx).items():
                    g.create_dataset(f"{key}/{k}", data=v)
            end = np.zeros(n)
            end[-1] = 1.0
            g.create_dataset("actions", data=actions[lo:hi])
            g.create_dataset("rewards", data=end)
            g.create_dataset("dones", data=end.astype(np.int64))
            g.create_dataset("time_s", data=ep.time_s[lo:hi])
    return out
