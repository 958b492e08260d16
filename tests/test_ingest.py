"""Ingest: bag -> canonical trajectory table + quality report (hil/ingest/, hil/cli/ingest.py).

Synthetic bags are written here directly with the rosbags writers, so every expectation (values,
labels, counts) is known exactly; the shared real bags check conformance with bags we did not write.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from typer.testing import CliRunner

from hil.ingest import (
    COLUMNS,
    IngestError,
    NoPoseStreamError,
    bag_kind,
    choose_time,
    ingest_bag,
    ingest_many,
    label_latest,
    read_bag,
    read_bag_task,
    sha256_of_bag,
    storage_of,
)

T0 = 1_700_000_000_000_000_000  # ns, an arbitrary wall-clock start
PERIOD = 11_111_111  # ns, 90 Hz

CUSTOM_MSG = """
std_msgs/Header header
string label
geometry_msgs/Pose right_hand_pose
Arm arm
geometry_msgs/Twist velocity
================================================================================
MSG: hil_test_msgs/Arm
geometry_msgs/Pose left_hand_pose
geometry_msgs/Point elbow_position
"""


# ------------------------------------------------------------------------------------------------
# Writing test bags
# ------------------------------------------------------------------------------------------------


def _typestore(fmt: str, custom: bool = False) -> Any:
    ts = get_typestore(Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_HUMBLE)
    if fmt == "ros1":  # the Noetic store has no tf2_msgs
        ts.register(
            get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
        )
    if custom:
        ts.register(get_types_from_msg(CUSTOM_MSG, "hil_test_msgs/msg/Hands"))
    return ts


def build(ts: Any, typ: str, data: dict[str, Any] | None = None) -> Any:
    """A message of type ``typ`` from a nested dict; missing fields take zero/empty defaults."""
    data = data or {}
    kwargs: dict[str, Any] = {}
    for name, (nodetype, spec) in ts.fielddefs[typ][1]:
        val = data.get(name)
        if int(nodetype) == 2:
            kwargs[name] = build(ts, spec, val)
        elif int(nodetype) == 1:
            base = spec[0]
            default: Any = "" if base == "string" else (False if base == "bool" else 0)
            kwargs[name] = val if val is not None else default
        else:
            (sub_node, sub_spec), length = spec
            if int(sub_node) == 2:
                kwargs[name] = [build(ts, sub_spec, v) for v in (val or [])]
            else:
                kwargs[name] = np.asarray(val if val is not None else np.zeros(length), dtype=sub_spec[0])
    return ts.types[typ](**kwargs)


def stamp(ns: int) -> dict[str, int]:
    return {"sec": int(ns // 1_000_000_000), "nanosec": int(ns % 1_000_000_000)}


def pose_dict(p: np.ndarray) -> dict[str, Any]:
    return {
        "position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
        "orientation": {"x": float(p[3]), "y": float(p[4]), "z": float(p[5]), "w": float(p[6])},
    }


def write_bag(
    path: Path, fmt: str, topics: dict[str, tuple[str, list[tuple[int, Any]]]], custom: bool = False
) -> Path:
    """Write ``{topic: (msgtype, [(bag_ns, message dict)])}`` as a ros1 / ros2 (sqlite3) / mcap bag."""
    ts = _typestore(fmt, custom)
    if fmt == "ros1":
        with Writer1(path) as w:
            conns = {t: w.add_connection(t, typ, typestore=ts) for t, (typ, _) in topics.items()}
            rows = sorted((ns, t, typ, d) for t, (typ, msgs) in topics.items() for ns, d in msgs)
            for ns, t, typ, d in rows:
                w.write(conns[t], ns, ts.serialize_ros1(build(ts, typ, d), typ))
        return path
    plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
    with Writer2(path, version=9, storage_plugin=plugin) as w:
        conns = {t: w.add_connection(t, typ, typestore=ts) for t, (typ, _) in topics.items()}
        rows = sorted(
            ((ns, k, t, typ, d) for t, (typ, msgs) in topics.items() for k, (ns, d) in enumerate(msgs)),
            key=lambda r: (r[0], r[2], r[1]),
        )
        for ns, _k, t, typ, d in rows:
            w.write(conns[t], ns, ts.serialize_cdr(build(ts, typ, d), typ))
    return path


def demo_poses(n: int, seed: int = 0) -> np.ndarray:
    """``(n, 7)`` smooth positions and unit quaternions (some with w < 0, which must survive as is)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, n)
    pos = np.stack([1 + t, 2 - 0.5 * t, 0.5 + t**2], axis=1) + rng.normal(0, 1e-3, (n, 3))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.concatenate([pos, q], axis=1)


def our_bag(path: Path, fmt: str, poses: np.ndarray, header_ns: list[int] | None = None) -> Path:
    """A bag in our DTEC layout: tile pose, primitives, collisions and the task JSON."""
    n = len(poses)
    bag_ns = [T0 + i * PERIOD for i in range(n)]
    hdr = header_ns if header_ns is not None else bag_ns
    pose_msgs = [
        (b, {"header": {"stamp": stamp(h), "frame_id": "dtec"}, "pose": pose_dict(p)})
        for b, h, p in zip(bag_ns, hdr, poses, strict=True)
    ]
    prims = [
        (bag_ns[0], "approach"),
        (bag_ns[3], "grasp"),
        (bag_ns[3] + PERIOD // 2, "lift"),
        (bag_ns[7], "lift"),
    ]
    coll = [(bag_ns[2], True), (bag_ns[5], False)]
    task = {
        "location": [2.95, 1.5, 2.0],
        "tile": "2x2",
        "n_cells": 1,
        "site": "site-a",
        "demonstrator": "worker-1",
        "recorded_at": "2026-12-14T18:00:00+00:00",
    }
    return write_bag(
        path,
        fmt,
        {
            "/dtec/tile/pose": ("geometry_msgs/msg/PoseStamped", pose_msgs),
            "/dtec/primitive": ("std_msgs/msg/String", [(t, {"data": s}) for t, s in prims]),
            "/dtec/collision": ("std_msgs/msg/Bool", [(t, {"data": b}) for t, b in coll]),
            "/dtec/task": ("std_msgs/msg/String", [(bag_ns[0], {"data": json.dumps(task)})]),
        },
    )


def bag_name(fmt: str) -> str:
    return "demo.bag" if fmt == "ros1" else f"demo_{fmt}"


# ------------------------------------------------------------------------------------------------
# Identity and task (the lake's entry points)
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["ros1", "ros2", "mcap"])
def test_kind_storage_hash_and_task(tmp_path: Path, fmt: str) -> None:
    bag = our_bag(tmp_path / bag_name(fmt), fmt, demo_poses(10))
    assert bag_kind(bag) == ("ros1" if fmt == "ros1" else "ros2")
    assert storage_of(bag) == {"ros1": "ros1", "ros2": "sqlite3", "mcap": "mcap"}[fmt]
    task = read_bag_task(bag)
    assert task is not None and task["tile"] == "2x2" and task["location"] == [2.95, 1.5, 2.0]
    h = sha256_of_bag(bag)
    assert len(h) == 64 and h == sha256_of_bag(bag)
    # Any byte changed changes the hash (for a directory, in whichever file it sits).
    target = bag if bag.is_file() else next(p for p in sorted(bag.iterdir()) if p.name != "metadata.yaml")
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0xFF
    target.write_bytes(bytes(data))
    assert sha256_of_bag(bag) != h


def test_dir_hash_covers_names(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    for d, name in ((a, "x.db3"), (b, "y.db3")):
        d.mkdir()
        (d / "metadata.yaml").write_text("m")
        (d / name).write_bytes(b"same bytes")
    assert sha256_of_bag(a) != sha256_of_bag(b)


def test_task_absent_and_unreadable(tmp_path: Path) -> None:
    poses = demo_poses(3)
    msgs = [(T0 + i, {"header": {"stamp": stamp(T0 + i)}, "pose": pose_dict(p)}) for i, p in enumerate(poses)]
    bag = write_bag(tmp_path / "plain.bag", "ros1", {"/p": ("geometry_msgs/msg/PoseStamped", msgs)})
    assert read_bag_task(bag) is None
    junk = tmp_path / "junk.bag"
    junk.write_bytes(np.random.default_rng(0).bytes(4000))
    with pytest.raises(IngestError, match=r"junk\.bag"):
        read_bag_task(junk)
    bad = write_bag(
        tmp_path / "badtask.bag",
        "ros1",
        {"/dtec/task": ("std_msgs/msg/String", [(T0, {"data": "{not json"})])},
    )
    with pytest.raises(IngestError, match=r"badtask\.bag.*not valid JSON"):
        read_bag_task(bad)


# ------------------------------------------------------------------------------------------------
# Our own layout: exact values, labels, collisions, metadata
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["ros1", "ros2", "mcap"])
def test_our_bag_ingests_exactly(tmp_path: Path, fmt: str) -> None:
    poses = demo_poses(10, seed=3)
    bag = our_bag(tmp_path / bag_name(fmt), fmt, poses)
    res = ingest_bag(bag)
    tab = res.table
    assert list(tab.columns) == COLUMNS
    np.testing.assert_array_equal(tab[["x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy(), poses)
    np.testing.assert_allclose(tab["t"].to_numpy(), np.arange(10) * PERIOD / 1e9, atol=1e-12)
    # "lift" starts half a period after sample 3 and again at sample 7 (a repeat).
    assert tab["primitive"].tolist() == ["approach"] * 3 + ["grasp"] + ["lift"] * 6
    assert tab["collision"].tolist() == [False, False, True, True, True, False, False, False, False, False]
    assert set(tab["frame"]) == {"dtec"}
    pd.testing.assert_frame_equal(read_bag(bag), tab)
    assert (tab["demo_id"] == sha256_of_bag(bag)).all()
    rep, meta = res.report, res.meta
    assert rep["topic"] == "/dtec/tile/pose" and rep["time_source"] == "header"
    assert rep["primitives"] == ["approach", "grasp", "lift", "lift"]
    assert rep["collision_share"] == pytest.approx(0.3)
    assert rep["rate_hz"] == pytest.approx(1e9 / PERIOD)
    assert meta["storage"] == {"ros1": "ros1", "ros2": "sqlite3", "mcap": "mcap"}[fmt]
    assert (meta["tile"], meta["site"], meta["demonstrator"], meta["n_cells"]) == (
        "2x2",
        "site-a",
        "worker-1",
        1,
    )
    assert (meta["location_x"], meta["location_y"], meta["location_z"]) == (2.95, 1.5, 2.0)
    assert meta["n_samples"] == 10 and meta["start_time_ns"] == T0
    json.dumps(rep)  # the report is JSON-serialisable as is


def test_quality_counts_and_fixes(tmp_path: Path) -> None:
    n = 40
    poses = demo_poses(n, seed=5)
    hdr = [T0 + i * PERIOD for i in range(n)]
    hdr[10], hdr[11] = hdr[11], hdr[10]  # one step back
    hdr[20] = hdr[19]  # one duplicated stamp
    poses[5, 0] = np.nan
    poses[25] = 0.0  # tracker off
    poses[7, 3:] *= 3.0  # non-unit quaternion
    for k in range(30, n):  # a 5-sample gap before sample 30
        hdr[k] += 5 * PERIOD
    res = ingest_bag(our_bag(tmp_path / "q.bag", "ros1", poses, header_ns=hdr))
    r = res.report
    assert r["time_source"] == "header"
    assert (r["nan_rows"], r["zero_poses"], r["nonunit_quaternions"]) == (1, 1, 1)
    assert (r["non_monotonic"], r["duplicated"]) == (1, 1)
    assert r["n_messages"] == n and r["n_samples"] == n - 3
    assert r["gaps"]["count"] == 1 and r["gaps"]["max_s"] == pytest.approx(6 * PERIOD / 1e9)
    # 5 in the gap + one each where the NaN row, the all-zero row and the duplicate were dropped
    assert r["dropouts_estimate"] == 8
    t = res.table["t"].to_numpy()
    assert np.all(np.diff(t) > 0)
    q = res.table[["qx", "qy", "qz", "qw"]].to_numpy()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(q[6], poses[7, 3:] / np.linalg.norm(poses[7, 3:]))  # one row dropped before it
    assert not np.isnan(res.table[["x", "y", "z"]].to_numpy()).any()


def test_zero_header_stamps_fall_back_to_bag_time(tmp_path: Path) -> None:
    poses = demo_poses(8)
    res = ingest_bag(our_bag(tmp_path / "z.bag", "ros1", poses, header_ns=[0] * 8))
    assert res.report["time_source"] == "bag"
    assert "zero" in res.report["time_source_reason"]
    np.testing.assert_allclose(res.table["t"].to_numpy(), np.arange(8) * PERIOD / 1e9, atol=1e-12)


def test_choose_time_rules() -> None:
    bag = np.arange(10, dtype=np.int64) * 10 + 100
    good = bag + 5
    assert choose_time(good, bag)[1] == "header"
    assert choose_time(None, bag)[1] == "bag"
    shuffled = good[::-1].copy()
    assert choose_time(shuffled, bag)[1] == "bag"
    assert choose_time(np.full(10, 7, dtype=np.int64), bag)[1] == "bag"


def test_label_latest() -> None:
    s = np.array([0, 5, 10, 15], dtype=np.int64)
    assert label_latest(s, [(5, "b"), (1, "a")], "").tolist() == ["", "b", "b", "b"]
    assert label_latest(s, [], "x").tolist() == ["x"] * 4


# ------------------------------------------------------------------------------------------------
# Other people's bags: message types, field paths, TF
# ------------------------------------------------------------------------------------------------


def _stamped(n: int, body: Any) -> list[tuple[int, dict[str, Any]]]:
    return [
        (T0 + i * PERIOD, {"header": {"stamp": stamp(T0 + i * PERIOD), "frame_id": "map"}, **body(i)})
        for i in range(n)
    ]


@pytest.mark.parametrize("fmt", ["ros1", "ros2"])
def test_message_types(tmp_path: Path, fmt: str) -> None:
    poses = demo_poses(6, seed=9)

    def pd_(i: int) -> dict[str, Any]:
        return pose_dict(poses[i])

    def tr(i: int) -> dict[str, Any]:
        p = poses[i]
        return {
            "translation": dict(zip("xyz", p[:3], strict=True)),
            "rotation": dict(zip("xyzw", p[3:], strict=True)),
        }

    topics = {
        "/odom": (
            "nav_msgs/msg/Odometry",
            _stamped(6, lambda i: {"pose": {"pose": pd_(i)}, "twist": {"twist": {"linear": {"x": 9.0}}}}),
        ),
        "/amcl": (
            "geometry_msgs/msg/PoseWithCovarianceStamped",
            _stamped(5, lambda i: {"pose": {"pose": pd_(i)}}),
        ),
        "/ts": (
            "geometry_msgs/msg/TransformStamped",
            _stamped(4, lambda i: {"child_frame_id": "tool", "transform": tr(i)}),
        ),
        "/pt": (
            "geometry_msgs/msg/PointStamped",
            _stamped(3, lambda i: {"point": dict(zip("xyz", poses[i][:3], strict=True))}),
        ),
        "/bare": ("geometry_msgs/msg/Pose", [(T0 + i * PERIOD, pd_(i)) for i in range(2)]),
        "/twist": ("geometry_msgs/msg/Twist", [(T0, {"linear": {"x": 1.0}})] * 1),
    }
    bag = write_bag(tmp_path / ("t.bag" if fmt == "ros1" else "t"), fmt, topics)
    full = ["x", "y", "z", "qx", "qy", "qz", "qw"]
    for topic, n in (("/odom", 6), ("/amcl", 5), ("/ts", 4), ("/bare", 2)):
        res = ingest_bag(bag, topic=topic)
        np.testing.assert_array_equal(res.table[full].to_numpy(), poses[:n], err_msg=topic)
        assert res.report["position_only"] is False
    pt = ingest_bag(bag, topic="/pt")
    assert pt.report["position_only"] is True and pt.report["field"] == "point"
    np.testing.assert_array_equal(pt.table[["x", "y", "z"]].to_numpy(), poses[:3, :3])
    np.testing.assert_array_equal(
        pt.table[["qx", "qy", "qz", "qw"]].to_numpy(), np.tile([0, 0, 0, 1.0], (3, 1))
    )
    auto = ingest_bag(bag)
    assert auto.report["topic"] == "/odom"  # most messages
    assert set(auto.report["other_pose_topics"]) == {"/amcl", "/ts", "/pt", "/bare"}  # a Twist is no pose
    assert ingest_bag(bag, topic="/odom").table["frame"].iloc[0] == "map"
    with pytest.raises(IngestError, match="holds no pose"):
        ingest_bag(bag, topic="/twist")
    with pytest.raises(IngestError, match="no topic '/nope'"):
        ingest_bag(bag, topic="/nope")


@pytest.mark.parametrize("fmt", ["ros1", "ros2"])
def test_custom_message_field_paths(tmp_path: Path, fmt: str) -> None:
    right, left = demo_poses(5, seed=1), demo_poses(5, seed=2)
    msgs = _stamped(
        5,
        lambda i: {
            "label": "x",
            "right_hand_pose": pose_dict(right[i]),
            "arm": {
                "left_hand_pose": pose_dict(left[i]),
                "elbow_position": {"x": 7.0, "y": 8.0, "z": float(i)},
            },
        },
    )
    bag = write_bag(
        tmp_path / ("c.bag" if fmt == "ros1" else "c"),
        fmt,
        {"/hands": ("hil_test_msgs/msg/Hands", msgs)},
        custom=True,
    )
    cols = ["x", "y", "z", "qx", "qy", "qz", "qw"]
    auto = ingest_bag(bag)  # the shallowest full pose
    assert auto.report["field"] == "right_hand_pose" and auto.report["time_source"] == "header"
    np.testing.assert_array_equal(auto.table[cols].to_numpy(), right)
    np.testing.assert_array_equal(ingest_bag(bag, field="arm.left_hand_pose").table[cols].to_numpy(), left)
    np.testing.assert_array_equal(ingest_bag(bag, field="left_hand_pose").table[cols].to_numpy(), left)
    elbow = ingest_bag(bag, field="arm.elbow_position")
    assert elbow.report["position_only"] and elbow.table["z"].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    with pytest.raises(IngestError, match=r"c(\.bag)?.*no message field 'arm.wrist'"):
        ingest_bag(bag, field="arm.wrist")
    with pytest.raises(IngestError, match="holds no pose"):
        ingest_bag(bag, field="velocity")
    with pytest.raises(IngestError, match="'label' of hil_test_msgs/msg/Hands is not a message"):
        ingest_bag(bag, topic="/hands", field="label")


def test_tf_child_frames(tmp_path: Path) -> None:
    base, arm = demo_poses(6, seed=4), demo_poses(3, seed=5)

    def tfm(p: np.ndarray, child: str, ns: int) -> dict[str, Any]:
        return {
            "header": {"stamp": stamp(ns), "frame_id": "odom"},
            "child_frame_id": child,
            "transform": {
                "translation": dict(zip("xyz", p[:3], strict=True)),
                "rotation": dict(zip("xyzw", p[3:], strict=True)),
            },
        }

    tf = []
    for i in range(6):
        ns = T0 + i * PERIOD
        trs = [tfm(base[i], "base", ns)] + ([tfm(arm[i // 2], "arm", ns)] if i % 2 == 0 else [])
        tf.append((ns, {"transforms": trs}))
    static = [(T0, {"transforms": [tfm(base[0], "s1", T0), tfm(base[1], "s2", T0)] * 5})]
    bag = write_bag(
        tmp_path / "tf.bag",
        "ros1",
        {"/tf": ("tf2_msgs/msg/TFMessage", tf), "/tf_static": ("tf2_msgs/msg/TFMessage", static)},
    )
    cols = ["x", "y", "z", "qx", "qy", "qz", "qw"]
    auto = ingest_bag(bag)
    assert auto.report["topic"] == "/tf" and auto.report["child_frame"] == "base"
    assert auto.report["child_frames"] == {"arm": 3, "base": 6}
    np.testing.assert_array_equal(auto.table[cols].to_numpy(), base)
    assert any("picked child frame 'base'" in n for n in auto.report["notes"])
    np.testing.assert_array_equal(ingest_bag(bag, child_frame="arm").table[cols].to_numpy(), arm)
    with pytest.raises(
        IngestError, match=r"no child frame 'hand' on /tf; child frames: \{'arm': 3, 'base': 6\}"
    ):
        ingest_bag(bag, child_frame="hand")


def test_vector3_uses_bag_time(tmp_path: Path) -> None:
    bag_ns = [T0 + k * 1_000_000 for k in (0, 3, 4, 10)]
    msgs = [(ns, {"x": float(k), "y": 1.0, "z": 2.0}) for k, ns in enumerate(bag_ns)]
    res = ingest_bag(
        write_bag(tmp_path / "v.bag", "ros1", {"/HLposition": ("geometry_msgs/msg/Vector3", msgs)})
    )
    assert res.report["time_source"] == "bag" and res.report["position_only"]
    assert any("position only" in n for n in res.report["notes"])
    np.testing.assert_allclose(res.table["t"], [0.0, 0.003, 0.004, 0.010], atol=1e-12)
    assert res.table["frame"].iloc[0] == "/HLposition"


# ------------------------------------------------------------------------------------------------
# Bad inputs
# ------------------------------------------------------------------------------------------------


def _bad_inputs(tmp_path: Path) -> dict[str, Path]:
    good = our_bag(tmp_path / "good.bag", "ros1", demo_poses(12))
    data = good.read_bytes()
    (tmp_path / "truncated.bag").write_bytes(data[: len(data) // 2])
    (tmp_path / "random.bag").write_bytes(np.random.default_rng(1).bytes(5000))
    (tmp_path / "empty.bag").write_bytes(b"")
    (tmp_path / "notabag").mkdir()
    (tmp_path / "notabag" / "readme.txt").write_text("hello")
    nopose = write_bag(
        tmp_path / "nopose.bag", "ros1", {"/chatter": ("std_msgs/msg/String", [(T0, {"data": "hi"})])}
    )
    return {
        "good": good,
        "truncated": tmp_path / "truncated.bag",
        "random": tmp_path / "random.bag",
        "empty": tmp_path / "empty.bag",
        "notabag": tmp_path / "notabag",
        "nopose": nopose,
        "missing": tmp_path / "missing.bag",
    }


def test_bad_inputs_have_clear_errors(tmp_path: Path) -> None:
    b = _bad_inputs(tmp_path)
    expect = {
        "truncated": "truncated.bag: (unreadable|cannot read)",
        "random": "random.bag: not a bag",
        "empty": "empty.bag: empty file",
        "notabag": "notabag: directory is not a ROS2 bag",
        "missing": "missing.bag: no such file",
    }
    for key, pattern in expect.items():
        with pytest.raises(IngestError, match=pattern):
            ingest_bag(b[key])
    with pytest.raises(
        NoPoseStreamError,
        match=r"no pose stream in .*nopose.bag; topics: /chatter \(std_msgs/msg/String, 1\)",
    ):
        ingest_bag(b["nopose"])


def test_ingest_many_keeps_good_files(tmp_path: Path) -> None:
    b = _bad_inputs(tmp_path)
    out = tmp_path / "out"
    inputs = [b["truncated"], b["good"], b["random"], b["empty"], b["notabag"], b["nopose"], b["good"]]
    summary = ingest_many(inputs, out)
    assert not summary.ok
    assert set(summary.errors) == {str(b[k]) for k in ("truncated", "random", "empty", "notabag", "nopose")}
    traj = pd.read_parquet(out / "trajectories.parquet")
    demos = pd.read_parquet(out / "demos.parquet")
    assert list(traj.columns) == COLUMNS and len(traj) == 12  # the repeated good bag is written once
    assert demos["demo_id"].tolist() == [sha256_of_bag(b["good"])]
    assert demos["location_x"].dtype == np.float64 and demos["location_x"].iloc[0] == 2.95
    assert demos["tile"].iloc[0] == "2x2" and demos["n_cells"].iloc[0] == 1
    q = json.loads((out / "quality.json").read_text())
    assert q["n_failed"] == 5 and len(q["inputs"]) == len(inputs)
    # A later call where everything fails leaves the good outputs untouched.
    before = (out / "trajectories.parquet").read_bytes()
    again = ingest_many([b["random"], b["empty"]], out)
    assert len(again.errors) == 2 and not again.outputs
    assert (out / "trajectories.parquet").read_bytes() == before


def test_bad_field_fails_per_file(tmp_path: Path) -> None:
    good = our_bag(tmp_path / "good.bag", "ros1", demo_poses(8))
    summary = ingest_many([good], tmp_path / "out", field="no_such_field")
    assert "no pose stream with field 'no_such_field'" in summary.errors[str(good)]


def test_unknown_type_is_reported(tmp_path: Path) -> None:
    bag = tmp_path / "unknown"
    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg("geometry_msgs/Pose pose", "acme_msgs/msg/Thing"))
    with Writer2(bag, version=9) as w:
        conn = w.add_connection("/mystery", "acme_msgs/msg/Thing", typestore=ts)
        w.write(conn, T0, ts.serialize_cdr(build(ts, "acme_msgs/msg/Thing"), "acme_msgs/msg/Thing"))
    # As an older recorder leaves it: no stored definitions, so the type is unknown to the reader.
    with sqlite3.connect(bag / "unknown.db3") as db:
        db.execute("DELETE FROM message_definitions")
    with pytest.raises(
        NoPoseStreamError, match=r"no pose stream in .*unknown; topics: /mystery \(acme_msgs/msg/Thing, 1\)"
    ):
        ingest_bag(bag)
    with pytest.raises(IngestError, match="unknown message type acme_msgs/msg/Thing"):
        ingest_bag(bag, topic="/mystery")


# ------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------


def test_cli_lines_json_and_exit_code(tmp_path: Path) -> None:
    from hil.cli import app

    b = _bad_inputs(tmp_path)
    out = tmp_path / "out"
    runner = CliRunner()
    ok = runner.invoke(app, ["ingest", str(b["good"]), "--out", str(out), "--json"])
    assert ok.exit_code == 0, ok.output
    doc = json.loads(ok.stdout)
    assert doc["inputs"][0]["n_samples"] == 12 and doc["n_failed"] == 0
    mixed = runner.invoke(app, ["ingest", str(b["good"]), str(b["random"]), "--out", str(out)])
    assert mixed.exit_code == 1
    assert "ok: " in mixed.output and "12 samples from /dtec/tile/pose" in mixed.output
    assert "error: " in mixed.output and "random.bag: not a bag" in mixed.output
    via_params = runner.invoke(
        app, ["ingest", str(b["good"]), "--out", str(out), "--set", "ingest.topic=/nope"]
    )
    assert via_params.exit_code == 1 and "no topic '/nope'" in via_params.output


# ------------------------------------------------------------------------------------------------
# Conformance: the shared real bags
# ------------------------------------------------------------------------------------------------

OPERATOR40 = {
    "abb_square_back.bag": 583,
    "abb_square_back_2.bag": 121,
    "abb_square_front.bag": 752,
    "abb_square_front_2.bag": 627,
    "handCoordinates.bag": 640,
    "handCoordinates2.bag": 461,
    "ur5_square_back.bag": 538,
    "ur5_square_back_2.bag": 512,
    "ur5_square_front.bag": 419,
    "ur5_square_front_2.bag": 762,
}


def test_real_pose_bags(real_bags: Path) -> None:
    evo = real_bags / "evo_pose_bags"
    ros = evo / "ROS_example.bag"
    for topic, n in (("groundtruth", 12765), ("ORB-SLAM", 8362), ("S-PTAM", 5439)):
        r = ingest_bag(ros, topic=topic)
        assert r.report["n_samples"] == n and r.report["time_source"] == "header", topic
    assert ingest_bag(ros).report["topic"] == "groundtruth"
    nav = evo / "nav2_turtlebot.mcap"
    assert ingest_bag(nav, topic="/odom").report["n_samples"] == 2639
    assert ingest_bag(nav, topic="/amcl_pose").report["n_samples"] == 135
    tf = ingest_bag(nav, topic="/tf")
    assert tf.report["child_frame"] == "base_link" and tf.report["n_samples"] == 2639
    odom = ingest_bag(nav, topic="/tf", child_frame="odom")
    assert (odom.report["child_frame"], odom.report["n_samples"]) == ("odom", 921)
    assert set(odom.table["frame"]) == {"map"}


def test_real_tf_ros1_equals_ros2(real_bags: Path) -> None:
    evo = real_bags / "evo_pose_bags"
    a, b = ingest_bag(evo / "tf_example.bag"), ingest_bag(evo / "tf_example")
    assert a.report["n_samples"] == 517 and a.report["child_frame"] == "base_footprint"
    cols = [c for c in COLUMNS if c != "demo_id"]
    pd.testing.assert_frame_equal(a.table[cols], b.table[cols])
    assert a.meta["demo_id"] != b.meta["demo_id"]


def test_real_vector3_bags(real_bags: Path) -> None:
    for name, n in OPERATOR40.items():
        r = ingest_bag(real_bags / "operator40_hololens_hand" / name)
        rep = r.report
        assert (rep["n_messages"], rep["time_source"], rep["position_only"]) == (n, "bag", True), name
        assert rep["n_samples"] == n - rep["zero_poses"] - rep["nan_rows"] - rep["duplicated"], name


def test_real_bags_without_poses(real_bags: Path) -> None:
    res = real_bags / "rosbag2_test_resources"
    dirs = sorted(p for p in res.iterdir() if p.is_dir())
    assert len(dirs) == 4
    for d in dirs:
        with pytest.raises(NoPoseStreamError, match=f"no pose stream in {d}"):
            ingest_bag(d)


# ------------------------------------------------------------------------------------------------
# Round trip with our own bag writer (hil/capture/bags.py), once it exists
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["ros1", "ros2", "mcap"])
def test_round_trip_with_our_bag_writer(tmp_path: Path, fmt: str) -> None:
    bags = pytest.importorskip("hil.capture.bags")
    from hil.capture.demonstrator import simulate_demo
    from hil.config import TrackerNoise
    from hil.task import Task

    noise = TrackerNoise(dropout_rate=0.05)  # enough dropouts to see in a short demo
    demo = simulate_demo(Task(location=(2.95, 1.5, 2.0)), seed=11, noise=noise, poor=True, time_scale=0.25)
    assert demo.collision.any() and not demo.recorded.all()  # the test must see both effects
    bag = bags.write_demo_bag(demo, tmp_path / ("d.bag" if fmt == "ros1" else "d"), fmt)
    res = ingest_bag(bag)
    rec = demo.recorded
    tab = res.table
    assert len(tab) == int(rec.sum()) and res.report["time_source"] == "header"
    np.testing.assert_array_equal(
        tab[["x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy(), demo.pose_dtec[rec]
    )
    t_rec = demo.t[rec]
    np.testing.assert_allclose(tab["t"].to_numpy(), t_rec - t_rec[0], atol=2e-9)  # ns rounding
    starts = np.array([s for s, _ in demo.primitives])
    names = np.array([n for _, n in demo.primitives])
    expected = names[np.searchsorted(starts, t_rec, side="right") - 1]
    assert (tab["primitive"].to_numpy() == expected).all()
    assert (tab["collision"].to_numpy() == demo.collision[rec]).all()
    assert res.report["primitives"] == names.tolist()
    assert res.report["dropouts_estimate"] == int(
        (~rec[np.argmax(rec) : len(rec) - np.argmax(rec[::-1])]).sum()
    )
    meta = res.meta
    assert (meta["tile"], meta["site"], meta["demonstrator"]) == (
        demo.task.tile,
        demo.meta["site"],
        demo.meta["demonstrator"],
    )
    assert (meta["location_x"], meta["location_y"], meta["location_z"]) == tuple(demo.task.location)
    assert read_bag_task(bag)["recorded_at"] == demo.meta["recorded_at"]


def test_ingest_writes_whole_demos_per_row_group(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Tables go to disk as they come: row groups of whole demos (never a demo split across two),
    and the file reads back as the demos' own tables one after the other; assembly streams it."""
    import pyarrow.parquet as pq

    import hil.ingest.tables as tables
    from hil.federated.stream import demo_batches

    monkeypatch.setattr(tables, "ROW_GROUP_ROWS", 20)
    bags = [our_bag(tmp_path / f"d{i}.bag", "ros1", demo_poses(8 + i, seed=i)) for i in range(5)]
    out = tmp_path / "out"
    summary = ingest_many(bags, out)
    assert summary.ok and [m["demo_id"] for m in summary.demos] == [sha256_of_bag(b) for b in bags]
    own = [ingest_bag(b).table for b in bags]
    want, rows, group = [], 0, set()  # a group is cut after the demo that brings it to 20 rows
    for t in own:
        group, rows = group | {t["demo_id"].iloc[0]}, rows + len(t)
        if rows >= 20:
            want, rows, group = [*want, group], 0, set()
    want += [group] if group else []
    f = pq.ParquetFile(out / "trajectories.parquet")
    groups = [
        set(f.read_row_group(i, columns=["demo_id"]).column(0).to_pylist()) for i in range(f.num_row_groups)
    ]
    assert len(groups) > 1 and groups == want
    expected = pd.concat(own, ignore_index=True)
    pd.testing.assert_frame_equal(pd.read_parquet(out / "trajectories.parquet"), expected)
    ids = {sha256_of_bag(b) for b in bags}
    streamed = pd.concat(demo_batches(out / "trajectories.parquet", ids, ["demo_id", "t"], batch_demos=2))
    assert streamed["demo_id"].nunique() == 5 and len(streamed) == len(expected)
    assert not list(out.glob(".*tmp*"))  # no temporary left behind
