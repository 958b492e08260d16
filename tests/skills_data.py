"""Tiny synthetic datasets in the ``data/datasets/<name>/`` contract (docs/contracts.md), for the
skill, policy and train tests. Not a demonstrator: just enough structure (start-dependent motion,
smooth human-like variability, an ``adjust`` explained by the tile's offset, multi-cell tasks).

Frames: every segment in its own cell's frame (origin at the cell centre on the flange plane),
metres, quaternions scalar-last.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from hil.geometry import axis_angle_to_quat, normalize_quat, slerp
from hil.task import Task

STAND_WORLD = np.array([3.0, 0.6, 1.0])  # tile on the pick-up stand, world frame
ADJUST_THRESHOLD_M = 0.003


def _minjerk(n: int) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def _segment(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray, n: int, rng: np.random.Generator, wobble: float) -> np.ndarray:
    """Min-jerk move ``p0 -> p1`` with a smooth random bump (zero at both ends) and slerp ``q0 -> q1``."""
    s = _minjerk(n)
    u = np.linspace(0.0, 1.0, n)
    bump = np.sin(np.pi * u)[:, None] * rng.normal(0.0, wobble, 3) + np.sin(2 * np.pi * u)[:, None] * rng.normal(0.0, wobble / 2, 3)
    p = p0 + (p1 - p0) * s[:, None] + bump
    q = slerp(q0, q1, s)
    return np.concatenate([p, normalize_quat(q)], axis=1)


def demo_segments(task: Task, rng: np.random.Generator, n_steps: int = 16, wobble: float = 0.004) -> list[tuple[str, int, np.ndarray, float]]:
    """One demo: ``[(primitive, cell, traj (n_steps, 7) in that cell's frame, duration_s), ...]``."""
    spec = task.spec
    level = np.array([0.0, 0.0, 0.0, 1.0])
    tilt_q = axis_angle_to_quat([1.0, 0.0, 0.0], np.deg2rad(35.0 + rng.normal(0, 1.0)))
    rest_z = spec.thickness / 2
    out = []
    for cell in range(task.n_cells):
        T = task.T_cell_world(cell)
        stand = T[:3, :3] @ (STAND_WORLD + rng.normal(0, 0.01, 3)) + T[:3, 3]
        below = np.array([0.0, 0.0, -0.35]) + rng.normal(0, 0.004, 3)
        above = np.array([0.0, 0.0, 0.06]) + np.r_[rng.normal(0, 0.002, 2), 0.0]
        off = rng.normal(0, 0.003, 2)
        down = np.array([off[0], off[1], rest_z])
        plan = [
            ("approach", stand, stand, level, level, 1.0),
            ("grasp", stand, stand + [0, 0, 0.01], level, level, 0.6),
            ("lift", stand + [0, 0, 0.01], stand + [0, 0, 0.3], level, level, 1.2),
            ("transport", stand + [0, 0, 0.3], below, level, level, 3.0),
            ("tilt", below, below + [0, 0, 0.05], level, tilt_q, 1.0),
            ("insert", below + [0, 0, 0.05], above, tilt_q, tilt_q, 1.5),
            ("level", above, above + [0, 0, 0.01], tilt_q, level, 1.0),
            ("lower", above + [0, 0, 0.01], down, level, level, 1.2),
        ]
        if np.hypot(*off) > ADJUST_THRESHOLD_M:
            plan.append(("adjust", down, np.array([0.0, 0.0, rest_z]), level, level, 0.8))
            down = np.array([0.0, 0.0, rest_z])
        if task.n_cells > 1:
            plan.append(("release", down, down, level, level, 0.5))
        p_prev = None
        for name, p0, p1, q0, q1, dur in plan:
            p0 = np.asarray(p0, dtype=float) if p_prev is None else p_prev
            traj = _segment(p0, np.asarray(p1, dtype=float), q0, q1, n_steps, rng, 0.0 if name in ("approach", "grasp", "release") else wobble)
            if name in ("approach", "release"):
                traj[:, :3] = p0  # the tile waits while the hand comes or goes
            out.append((name, cell, traj, dur * float(np.exp(rng.normal(0, 0.05)))))
            p_prev = traj[-1, :3]
    return out


def write_dataset(
    directory: Path,
    tasks: list[Task],
    seed: int = 0,
    n_steps: int = 16,
    calibration_id: str = "cal-test",
) -> Path:
    """Write ``segments.parquet``, ``demos.parquet``, ``stats.json``, ``manifest.json`` for one demo
    per task in ``tasks`` (each expressed in its own cells' frames). Returns ``directory``."""
    import pandas as pd

    rng = np.random.default_rng(seed)
    directory.mkdir(parents=True, exist_ok=True)
    seg_rows, demo_rows = [], []
    for i, task in enumerate(tasks):
        demo_id = hashlib.sha256(f"{seed}-{i}".encode()).hexdigest()
        segs = demo_segments(task, rng, n_steps)
        for k, (name, cell, traj, dur) in enumerate(segs):
            for s, p in enumerate(traj):
                seg_rows.append({"demo_id": demo_id, "seg": k, "primitive": name, "cell": cell, "step": s, "duration_s": dur,
                                 "tile_side": task.spec.side, **dict(zip(["x", "y", "z", "qx", "qy", "qz", "qw"], p, strict=True))})
        demo_rows.append({"demo_id": demo_id, "tile": task.tile, "tile_side": task.spec.side, "n_cells": task.n_cells,
                          "source_location_x": task.location[0], "source_location_y": task.location[1], "source_location_z": task.location[2],
                          "calibration_id": calibration_id, "transform": json.dumps({"kind": "se3"}),
                          "sequence": json.dumps([s[0] for s in segs])})
    pd.DataFrame(seg_rows).to_parquet(directory / "segments.parquet", index=False)
    pd.DataFrame(demo_rows).to_parquet(directory / "demos.parquet", index=False)
    (directory / "stats.json").write_text(json.dumps({}))
    h = hashlib.sha256()
    for f in ("segments.parquet", "demos.parquet", "stats.json"):
        h.update((directory / f).read_bytes())
    manifest = {"demo_ids": [r["demo_id"] for r in demo_rows], "calibration_id": calibration_id, "content_hash": h.hexdigest(),
                "counts": {"admitted": len(demo_rows), "poor_left_out": 0, "rejected": 0}}
    (directory / "manifest.json").write_text(json.dumps(manifest))
    return directory
