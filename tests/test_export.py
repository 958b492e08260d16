"""Executed motions leave the simulator: a trial's joint trajectory exported as a ROS1 or ROS2 bag
(read back with rosbags) or a CSV, and replayed in the pybullet scene, puts the tile where the trial
did."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from hil.config import load_params
from hil.robot.execute import EXECUTION_FILE, TRAJECTORIES_FILE
from hil.robot.export import ExportError, load_motion, read_bag, replay, tool_path, write_bag, write_csv


@pytest.fixture(scope="module")
def run_dir(replay_evals: Path) -> Path:
    return replay_evals / "D1" / "original"


def test_an_exported_bag_replays_to_the_same_tile_pose(run_dir: Path, tmp_path: Path) -> None:
    robot = load_params(None, []).execute.robot
    doc = json.loads((run_dir / EXECUTION_FILE).read_text())
    assert all("motion" not in r for r in doc["records"])  # the joints live beside, not in the record
    motion = load_motion(run_dir)  # the first successful trial
    assert motion.success and motion.joint_names[0].endswith("1") and len(motion.joint_names) == 6
    tcp = tool_path(motion, robot)
    for fmt in ("ros1", "ros2"):
        path = write_bag(motion, tmp_path / f"trial_{fmt}", fmt, tcp)  # type: ignore[arg-type]
        back = read_bag(path)
        assert back.joint_names == motion.joint_names
        assert np.array_equal(back.q, motion.q) and np.allclose(back.t, motion.t, atol=1e-9)
        assert (back.grasp, back.transit_end, back.release) == (
            motion.grasp,
            motion.transit_end,
            motion.release,
        )
        final = replay(back, robot)
        assert motion.final_tile_pose is not None
        assert np.linalg.norm(final[:3] - motion.final_tile_pose[:3]) < 1e-4, fmt


def test_a_csv_export_has_one_row_per_waypoint(run_dir: Path, tmp_path: Path) -> None:
    robot = load_params(None, []).execute.robot
    motion = load_motion(run_dir, trial=1)
    write_csv(motion, tmp_path / "t.csv", tool_path(motion, robot))
    df = pd.read_csv(tmp_path / "t.csv")
    assert len(df) == len(motion.t)
    assert list(df.columns[:2]) == ["k", "t"] and all(n in df.columns for n in motion.joint_names)
    assert np.array_equal(df[list(motion.joint_names)].to_numpy(), motion.q)  # no digits lost
    assert df["phase"].iloc[0] == "approach" and df["phase"].iloc[-1] == "retract"
    assert set(df["phase"]) == {"approach", "transit", "lower", "retract"}
    traj = pd.read_parquet(run_dir / TRAJECTORIES_FILE)
    assert sorted(traj["trial"].unique()) == [0, 1]


def test_what_cannot_be_exported_is_named(run_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(ExportError, match=r"execution\.json: no such file"):
        load_motion(tmp_path)
    with pytest.raises(ExportError, match=r"no trial 7 \(trials 0\.\.1\)"):
        load_motion(run_dir, trial=7)
