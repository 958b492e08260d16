"""Segments of a dataset: primitive segments of the smoothed world table, resampled, in target cell frames.

Input tables are sorted by ``demo_id, t`` (``t`` seconds) with world-frame pose columns
``x, y, z, qx, qy, qz, qw`` (metres, scalar-last quaternions) and a ``primitive`` label per sample.
Each segment is resampled to ``steps`` uniform stamps and mapped into the target task's frame of
the cell it ends in (``Task.T_cell_world(cell) @ M``, with ``M (4, 4)`` the demo's task transform).
Output rows: ``demo_id, seg, primitive, cell, step, duration_s, tile_side`` (m) + the pose columns,
``steps`` rows per segment.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from hil.federated.transforms import apply_transform
from hil.geometry import Array
from hil.task import Task
from hil.trajectory import POSE_COLUMNS, resample_segment, resample_table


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
    last: NDArray[Any] = pd.Series(cell_of_seg).groupby(key).transform("last").to_numpy()
    return last.astype(np.intp)


def resampled_segments(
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
