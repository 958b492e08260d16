"""An assembled dataset handed to robot-learning tools: ``hil export dataset`` as LeRobot v3.0 and as
robomimic HDF5, read back and compared with the dataset itself.

Readers: neither format's own reader installs here without pulling a second torch build and heavy
stacks (lerobot and lerobot-dataset need torchvision, av and Hugging Face ``datasets``, and 0.5+
Python 3.12; robomimic 0.3.0 is an sdist needing torchvision and egl_probe). So the LeRobot export is
read with pyarrow and checked against its own ``meta/info.json`` (every feature's dtype, shape and
names against the Parquet columns, the totals, the path templates, the episode index ranges against
the rows) with ``meta/stats.json`` recomputed; the robomimic file is read with h5py against
robomimic's documented layout (``data`` attributes, ``demo_<i>`` groups, ``obs``/``next_obs``,
``actions``, ``rewards``, ``dones``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from hil.federated.exports import (
    DatasetExportError,
    export_dataset,
    feature_stats,
    load_episodes,
    write_lerobot,
)
from hil.task import Task

POSE = ["x", "y", "z", "qx", "qy", "qz", "qw"]
ORIGINAL = (2.95, 1.5, 2.0)


@pytest.fixture(scope="module")
def root(datasets_dir: Path) -> Path:
    """The shared tiny D1 (8 demos, 2x2 and 1x1, two locations) and M2: a two-cell demo and a 1x1 one."""
    from tests.test_train import write_dataset

    write_dataset(
        datasets_dir / "M2", [Task(ORIGINAL, "2x2", n_cells=2), Task(ORIGINAL, "1x1")], seed=3, n_steps=6
    )
    return datasets_dir


def dataset_frames(d: Path) -> pd.DataFrame:
    """The dataset's rows in episode order: demos as ``demos.parquet`` lists them, then seg, step."""
    seg = pd.read_parquet(d / "segments.parquet")
    demos = pd.read_parquet(d / "demos.parquet")
    order = {k: i for i, k in enumerate(demos["demo_id"])}
    seg["episode"] = seg["demo_id"].map(order)
    return seg.sort_values(["episode", "seg", "step"]).reset_index(drop=True)


def read_lerobot(out: Path) -> tuple[dict[str, Any], pa.Table, pd.DataFrame, pd.DataFrame]:
    """info.json, every data file's rows (in file order), the episodes and the tasks."""
    info = json.loads((out / "meta" / "info.json").read_text())
    data = pa.concat_tables([pq.read_table(p) for p in sorted((out / "data").glob("chunk-*/file-*.parquet"))])
    episodes = pd.concat(
        [pd.read_parquet(p) for p in sorted((out / "meta" / "episodes").glob("chunk-*/file-*.parquet"))],
        ignore_index=True,
    )
    tasks = pd.read_parquet(out / "meta" / "tasks.parquet")
    return info, data, episodes, tasks


def column(table: pa.Table, name: str) -> np.ndarray:
    """A column as ``(n,)`` or ``(n, d)``."""
    col = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        return col.flatten().to_numpy().reshape(len(col), col.type.list_size)
    return col.to_numpy()


def test_lerobot_export_round_trips_the_dataset(root: Path, tmp_path: Path) -> None:
    ref = dataset_frames(root / "D1")
    summary = export_dataset(root, "D1", "lerobot", tmp_path / "d1")
    k = ref["primitive"].nunique()
    assert (
        summary.line() == f"wrote {tmp_path / 'd1'}: 8 episodes, {len(ref)} frames (LeRobot v3.0, {k} tasks)"
    )
    info, data, episodes, tasks = read_lerobot(tmp_path / "d1")
    n, n_ep = len(ref), ref["demo_id"].nunique()

    # info.json describes the files: totals, templates, and every feature against its column
    assert info["codebase_version"] == "v3.0" and info["video_path"] is None
    assert (info["total_frames"], info["total_episodes"], info["total_tasks"]) == (n, n_ep, len(tasks))
    assert info["splits"] == {"train": f"0:{n_ep}"} and info["chunks_size"] == 1000
    assert data.num_rows == n and set(data.column_names) == set(info["features"])
    for name, ft in info["features"].items():
        typ = data.schema.field(name).type
        if ft["shape"] == [1]:
            assert typ == pa.from_numpy_dtype(np.dtype(ft["dtype"])), name
        else:
            assert pa.types.is_fixed_size_list(typ) and typ.list_size == ft["shape"][0], name
            assert typ.value_type == pa.from_numpy_dtype(np.dtype(ft["dtype"])), name
        if ft["names"] is not None:
            assert len(ft["names"]) == ft["shape"][0], name
    assert info["features"]["observation.state"]["names"] == POSE

    # the rows are the dataset's: poses to float32 rounding, primitives as tasks
    state = column(data, "observation.state")
    pose = ref[POSE].to_numpy()
    assert np.abs(state - pose).max() < 5e-7
    assert tasks.index.name == "task" and tasks["task_index"].tolist() == list(range(len(tasks)))
    assert tasks.index.tolist()[:3] == ["approach", "grasp", "lift"]
    task = tasks.index.to_numpy()[column(data, "task_index")]
    assert task.tolist() == ref["primitive"].tolist()
    assert np.allclose(column(data, "observation.tile_side"), ref["tile_side"])

    # episodes: one per demo, in order, covering the rows exactly
    lengths = ref.groupby("episode").size().to_numpy()
    assert episodes["episode_index"].tolist() == list(range(n_ep))
    assert episodes["demo_id"].tolist() == list(dict.fromkeys(ref["demo_id"]))
    assert episodes["length"].tolist() == lengths.tolist()
    assert episodes["dataset_from_index"].tolist() == np.r_[0, np.cumsum(lengths)[:-1]].tolist()
    assert episodes["dataset_to_index"].tolist() == np.cumsum(lengths).tolist()
    for e in episodes.itertuples():
        rows = ref[ref["episode"] == e.episode_index]
        assert list(e.tasks) == list(dict.fromkeys(rows["primitive"]))
    assert np.array_equal(column(data, "index"), np.arange(n))
    assert np.array_equal(column(data, "episode_index"), ref["episode"].to_numpy())
    frame = column(data, "frame_index")
    assert np.array_equal(frame, ref.groupby("episode").cumcount().to_numpy())
    assert np.allclose(column(data, "timestamp"), frame / info["fps"], atol=1e-6)

    # action = the next state, holding on each episode's last frame
    action = column(data, "action")
    last = np.cumsum(lengths) - 1
    inner = np.setdiff1d(np.arange(n - 1), last)
    assert np.array_equal(action[inner], state[inner + 1]) and np.array_equal(action[last], state[last])

    # time_s: the measured seconds, each episode ending at the sum of its primitives' durations
    time_s = column(data, "time_s")
    per_seg = ref.groupby(["episode", "seg"])["duration_s"].first().groupby("episode").sum().to_numpy()
    assert np.allclose(time_s[last], per_seg, atol=1e-5) and np.all(time_s[np.cumsum(lengths) - lengths] == 0)

    # stats.json, recomputed from the rows read back; and one episode's own
    stats = json.loads((tmp_path / "d1" / "meta" / "stats.json").read_text())
    assert set(stats) == set(info["features"])
    for name in stats:
        x = column(data, name).reshape(n, -1).astype(float)
        assert stats[name]["count"] == [n]
        for k, want in (("min", x.min(0)), ("max", x.max(0)), ("mean", x.mean(0)), ("std", x.std(0))):
            assert np.allclose(stats[name][k], want, rtol=1e-9, atol=1e-12), (name, k)
        assert np.allclose(stats[name]["q50"], np.median(x, axis=0)), name
    first = episodes.iloc[0]
    assert np.allclose(first["stats/observation.state/mean"], state[: lengths[0]].mean(0))
    assert list(first["stats/action/count"]) == [lengths[0]]


def test_lerobot_files_roll_over_with_whole_episodes(root: Path, tmp_path: Path) -> None:
    ep = load_episodes(root / "D1")
    row_bytes = 2 * 7 * 4 + 3 * 4 + 5 * 8
    out = write_lerobot(ep, tmp_path / "rolled", max_file_bytes=2.5 * ep.lengths[0] * row_bytes)
    info, data, episodes, _ = read_lerobot(out)
    files = sorted((out / "data").glob("chunk-*/file-*.parquet"))
    assert len(files) > 2 and len(list((out / "meta" / "episodes").glob("chunk-*/*.parquet"))) > 1
    assert data.num_rows == ep.n_frames and np.array_equal(column(data, "index"), np.arange(ep.n_frames))
    held = 0
    for e in episodes.to_dict("records"):
        path = out / info["data_path"].format(
            chunk_index=e["data/chunk_index"], file_index=e["data/file_index"]
        )
        idx = column(pq.read_table(path), "index")
        assert idx[0] <= e["dataset_from_index"] and e["dataset_to_index"] - 1 <= idx[-1], e["episode_index"]
        held += e["length"]
    assert held == sum(pq.read_metadata(p).num_rows for p in files) == ep.n_frames  # whole episodes only
    meta_files = sorted((out / "meta" / "episodes").glob("chunk-*/*.parquet"))
    for k, p in enumerate(meta_files):
        part = pd.read_parquet(p)
        assert set(part["meta/episodes/file_index"]) == {k} and set(part["meta/episodes/chunk_index"]) == {0}


def test_robomimic_export_round_trips_the_dataset(root: Path, tmp_path: Path) -> None:
    ref = dataset_frames(root / "D1")
    summary = export_dataset(root, "D1", "robomimic", tmp_path / "d1")  # .hdf5 is added
    assert summary.path == tmp_path / "d1.hdf5" and summary.frames == len(ref) and summary.episodes == 8
    with h5py.File(tmp_path / "d1.hdf5", "r") as f:
        data = f["data"]
        assert int(data.attrs["total"]) == len(ref) and "mask" not in f
        env = json.loads(data.attrs["env_args"])
        assert env["env_name"] == "hil-ceiling-tile" and env["type"] == 2
        names = env["env_kwargs"]["primitives"]
        assert names[:2] == ["approach", "grasp"] and env["env_kwargs"]["dataset"] == "D1"
        demos = sorted(data, key=lambda k: int(k[5:]))
        assert demos == [f"demo_{i}" for i in range(8)]
        for i, key in enumerate(demos):
            g, rows = data[key], ref[ref["episode"] == i]
            n = int(g.attrs["num_samples"])
            assert n == len(rows) and g.attrs["demo_id"] == rows["demo_id"].iloc[0]
            pos, quat = g["obs/tile_pos"][()], g["obs/tile_quat"][()]
            assert pos.shape == (n, 3) and quat.shape == (n, 4) and g["obs/primitive"].shape == (n, 1)
            assert np.array_equal(np.c_[pos, quat], rows[POSE].to_numpy())  # float64: exact
            assert [names[k] for k in g["obs/primitive"][:, 0]] == rows["primitive"].tolist()
            assert np.array_equal(g["next_obs/tile_pos"][()], np.r_[pos[1:], pos[-1:]])
            actions = g["actions"][()]
            assert actions.shape == (n, 6) and np.all(np.abs(actions) <= 1.0)  # robomimic's action range
            assert np.allclose(pos[:-1] + actions[:-1, :3], pos[1:], atol=1e-12)
            moved = Rotation.from_rotvec(actions[:-1, 3:]) * Rotation.from_quat(quat[:-1])
            assert np.all((moved.inv() * Rotation.from_quat(quat[1:])).magnitude() < 1e-9)
            assert np.array_equal(actions[-1], np.zeros(6))
            end = np.r_[np.zeros(n - 1), 1.0]
            assert np.array_equal(g["rewards"][()], end) and np.array_equal(g["dones"][()], end)


def test_a_new_tile_holds_the_action(root: Path, tmp_path: Path) -> None:
    ref = dataset_frames(root / "M2")
    ep = load_episodes(root / "M2")
    two_cells = ref[ref["episode"] == 0]
    change = int(np.flatnonzero(np.diff(two_cells["cell"].to_numpy()))[0])  # last frame of cell 0's release
    assert (
        two_cells["primitive"].iloc[change] == "release"
        and two_cells["primitive"].iloc[change + 1] == "approach"
    )
    assert ep.hold[change] and np.array_equal(ep.action[change], ep.pose[change])
    assert not ep.hold[change - 1] and np.array_equal(ep.action[change - 1], ep.pose[change])
    export_dataset(root, "M2", "lerobot", tmp_path / "m2")
    _, data, _, _ = read_lerobot(tmp_path / "m2")
    assert np.array_equal(column(data, "observation.cell")[: len(two_cells)], two_cells["cell"].to_numpy())
    assert np.allclose(column(data, "action")[change], ep.pose[change])
    export_dataset(root, "M2", "robomimic", tmp_path / "m2.h5")
    with h5py.File(tmp_path / "m2.h5", "r") as f:
        assert np.array_equal(f["data/demo_0/actions"][change], np.zeros(6))
        assert np.array_equal(f["data/demo_0/obs/cell"][:, 0], two_cells["cell"].to_numpy())


def test_feature_stats_are_lerobots() -> None:
    s = feature_stats(np.array([[0.0, 1.0], [2.0, 1.0], [4.0, 1.0]]))
    assert s["min"] == [0.0, 1.0] and s["max"] == [4.0, 1.0] and s["mean"] == [2.0, 1.0]
    assert np.allclose(s["std"], [np.sqrt(8 / 3), 0.0]) and s["count"] == [3] and s["q50"] == [2.0, 1.0]
    assert set(s) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}


def _no_temporaries(parent: Path) -> bool:
    return not [p for p in parent.iterdir() if ".tmp-" in p.name]


def test_cli_export_and_what_a_user_can_get_wrong(root: Path, tmp_path: Path) -> None:
    from hil.cli import app

    runner = CliRunner()
    base = ["export", "dataset", "--datasets", str(root)]
    res = runner.invoke(app, [*base, "D1", "--format", "robomimic", "--out", str(tmp_path / "d1.hdf5")])
    assert res.exit_code == 0, res.output
    assert res.output.strip().startswith(f"wrote {tmp_path / 'd1.hdf5'}: 8 episodes, ")

    def error(args: list[str], code: int) -> str:
        r = runner.invoke(app, args)
        lines = [ln for ln in r.output.splitlines() if ln.startswith("error: ")]
        assert r.exit_code == code and len(lines) == 1, r.output
        return lines[0]

    assert f"{root / 'D9'}: no such dataset (datasets in {root}: D1, M2)" in error(
        [*base, "D9", "--out", str(tmp_path / "x")], 1
    )
    assert f"{tmp_path / 'none'}: no such directory" in error(
        ["export", "dataset", "D1", "--datasets", str(tmp_path / "none"), "--out", str(tmp_path / "x")], 1
    )
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("mine")
    assert f"{full}: exists and is not empty" in error([*base, "D1", "--out", str(full)], 1)
    assert (full / "keep.txt").read_text() == "mine" and len(list(full.iterdir())) == 1
    assert f"{tmp_path / 'd1.hdf5'}: exists and is not empty" in error(
        [*base, "D1", "--format", "robomimic", "--out", str(tmp_path / "d1.hdf5")], 1
    )
    r = runner.invoke(app, [*base, "D1", "--format", "zarr", "--out", str(tmp_path / "z")])  # a usage error
    assert r.exit_code == 2 and "--format must be one of ['lerobot', 'robomimic'], got 'zarr'" in r.output
    bad = tmp_path / "broken"
    (bad / "D1").mkdir(parents=True)
    assert f"{bad / 'D1' / 'segments.parquet'}: missing dataset file" in error(
        ["export", "dataset", "D1", "--datasets", str(bad), "--out", str(tmp_path / "b")], 1
    )
    assert not (tmp_path / "x").exists() and not (tmp_path / "b").exists() and _no_temporaries(tmp_path)
    empty = tmp_path / "empty"
    empty.mkdir()  # an empty directory is taken
    assert runner.invoke(app, [*base, "D1", "--out", str(empty)]).exit_code == 0
    assert (empty / "meta" / "info.json").is_file() and _no_temporaries(tmp_path)


def test_a_failed_export_leaves_nothing_behind(
    root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import hil.federated.exports as exports

    def boom(*a: object, **k: object) -> None:
        raise RuntimeError("disk full")

    monkeypatch.setattr(exports, "_write_lerobot_meta", boom)
    monkeypatch.setattr(exports, "env_args", boom)
    for fmt, out in (("lerobot", tmp_path / "lr"), ("robomimic", tmp_path / "rm.hdf5")):
        with pytest.raises(RuntimeError, match="disk full"):
            export_dataset(root, "D1", fmt, out)
        assert not out.exists(), fmt
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(DatasetExportError, match=r"--format must be one of"):
        export_dataset(root, "D1", "csv", tmp_path / "c")
    with pytest.raises(DatasetExportError, match=r"not a dataset name"):
        export_dataset(root, "../D1", "lerobot", tmp_path / "c")
