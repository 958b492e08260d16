"""Bag writing in all three formats, read back with rosbags' AnyReader (not our writer)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from typer.testing import CliRunner

from hil.capture import bags
from hil.capture.bags import (
    TOPIC_CALIBRATION_POINT,
    TOPIC_COLLISION,
    TOPIC_POSE,
    TOPIC_PRIMITIVE,
    TOPIC_TASK,
    bag_path,
    write_calibration_bag,
    write_demo_bag,
)
from hil.capture.calibration_sim import simulate_calibration
from hil.capture.demonstrator import Demonstration, simulate_demo
from hil.config import TrackerNoise
from hil.task import Task

FORMATS = ["ros1", "ros2", "mcap"]
LOC = (2.95, 1.5, 2.0)


@pytest.fixture(scope="module")
def demo() -> Demonstration:
    # Many dropouts, so "one pose per recorded sample" is tested on real gaps.
    noise = TrackerNoise(rate_hz=45.0, dropout_rate=0.05)
    return simulate_demo(
        Task(LOC, "2x2"), 21, noise=noise, demonstrator="worker-9", site="site-z", time_scale=0.5
    )


def _read(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """topic -> [(log time ns, deserialised message)] via AnyReader."""
    out: dict[str, list[tuple[int, Any]]] = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
    return out


@pytest.mark.parametrize("fmt", FORMATS)
def test_demo_bag_round_trip(demo: Demonstration, fmt: str, tmp_path: Path) -> None:
    path = write_demo_bag(demo, tmp_path / "demo", fmt)  # type: ignore[arg-type]
    assert path == bag_path(tmp_path / "demo", fmt)  # type: ignore[arg-type]
    assert path.is_file() if fmt == "ros1" else path.is_dir()
    msgs = _read(path)
    rec = demo.recorded
    assert not rec.all()  # there are gaps to skip
    assert {k: len(v) for k, v in msgs.items()} == {
        TOPIC_TASK: 1,
        TOPIC_PRIMITIVE: len(demo.primitives),
        TOPIC_POSE: int(rec.sum()),
        TOPIC_COLLISION: len(demo.t),
    }
    start = int(demo.meta["start_ns"])  # type: ignore[call-overload]
    stamps = start + np.round(demo.t * 1e9).astype(np.int64)

    poses = msgs[TOPIC_POSE]
    got = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z,
                     m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w]
                    for _, m in poses])  # fmt: skip
    np.testing.assert_array_equal(got, demo.pose_dtec[rec])  # float64 all the way: exact
    header_ns = np.array([m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for _, m in poses])
    np.testing.assert_array_equal(header_ns, stamps[rec])
    np.testing.assert_array_equal(np.array([t for t, _ in poses]), stamps[rec])
    assert {m.header.frame_id for _, m in poses} == {"dtec"}
    if fmt == "ros1":  # seq is the sample index, so dropouts show as gaps
        np.testing.assert_array_equal([m.header.seq for _, m in poses], np.flatnonzero(rec))

    prims = msgs[TOPIC_PRIMITIVE]
    assert [m.data for _, m in prims] == [n for _, n in demo.primitives]
    assert [t for t, _ in prims] == [start + round(t0 * 1e9) for t0, _ in demo.primitives]

    coll = msgs[TOPIC_COLLISION]
    np.testing.assert_array_equal([m.data for _, m in coll], demo.collision)
    np.testing.assert_array_equal([t for t, _ in coll], stamps)

    ((t_task, task_msg),) = msgs[TOPIC_TASK]
    info = json.loads(task_msg.data)
    assert t_task == start
    assert Task.from_dict(info) == demo.task
    assert info["demonstrator"] == "worker-9" and info["site"] == "site-z" and info["tile"] == "2x2"
    assert info["software_version"] == demo.meta["software_version"]
    assert info["recorded_at"] == demo.meta["recorded_at"] and info["recorded_at"].endswith("Z")
    assert "poor" not in info  # quality is for ingest to judge from the collision signal


def test_poor_demo_collision_reaches_the_bag(tmp_path: Path) -> None:
    poor = simulate_demo(Task(LOC), 3, poor=True, noise=TrackerNoise(rate_hz=30.0), time_scale=0.5)
    msgs = _read(write_demo_bag(poor, tmp_path / "poor", "ros2"))
    flags = np.array([m.data for _, m in msgs[TOPIC_COLLISION]])
    assert flags.any() and flags.sum() == poor.collision.sum()


@pytest.mark.parametrize("fmt", FORMATS)
def test_calibration_bag_round_trip(fmt: str, tmp_path: Path) -> None:
    rec = simulate_calibration(Task(LOC), readings=40, seed=2)
    path = write_calibration_bag(rec, tmp_path / "cal", fmt)  # type: ignore[arg-type]
    msgs = _read(path)
    assert {k: len(v) for k, v in msgs.items()} == {TOPIC_TASK: 1, TOPIC_CALIBRATION_POINT: 5, TOPIC_POSE: 40}
    start = int(rec.meta["start_ns"])  # type: ignore[call-overload]
    points = [(t, json.loads(m.data)) for t, m in msgs[TOPIC_CALIBRATION_POINT]]
    assert [p["name"] for _, p in points] == [n for _, n in rec.holds]
    for (t, p), (t0, name) in zip(points, rec.holds, strict=True):
        assert t == start + round(t0 * 1e9)
        np.testing.assert_allclose(p["world"], rec.reference[name], atol=1e-12)
    got = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for _, m in msgs[TOPIC_POSE]])
    np.testing.assert_array_equal(got, rec.pose_dtec[:, :3])
    info = json.loads(msgs[TOPIC_TASK][0][1].data)
    assert info["kind"] == "calibration" and Task.from_dict(info) == rec.task


@pytest.mark.parametrize("fmt", ["ros1", "ros2"])
def test_existing_bag_is_never_destroyed(demo: Demonstration, fmt: str, tmp_path: Path) -> None:
    path = write_demo_bag(demo, tmp_path / "a", fmt)  # type: ignore[arg-type]
    before = _digest(path)
    assert write_demo_bag(demo, path, fmt) == path  # same recording again: an idempotent no-op  # type: ignore[arg-type]
    other = simulate_demo(Task(LOC), 22, noise=TrackerNoise(rate_hz=30.0), time_scale=0.5)
    with pytest.raises(FileExistsError, match="different bag already exists"):
        write_demo_bag(other, path, fmt)  # type: ignore[arg-type]
    assert _digest(path) == before
    write_demo_bag(other, path, fmt, overwrite=True)  # type: ignore[arg-type]
    assert _digest(path) != before
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temp leftovers


@pytest.mark.parametrize("fmt", ["ros1", "mcap"])
def test_crash_mid_write_leaves_no_bag(
    demo: Demonstration, fmt: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    n = {"k": 0}
    real = bags._BagSink.write

    def flaky(self: bags._BagSink, m: bags._Msg) -> None:
        n["k"] += 1
        if n["k"] > 50:
            raise OSError("disk full")
        real(self, m)

    monkeypatch.setattr(bags._BagSink, "write", flaky)
    with pytest.raises(OSError, match="disk full"):
        write_demo_bag(demo, tmp_path / "x", fmt)  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []


def _digest(path: Path) -> str:
    """sha256 over a bag file, or over the sorted files of a bag directory."""
    h = hashlib.sha256()
    for f in [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(f.name.encode() + f.read_bytes())
    return h.hexdigest()


@pytest.mark.parametrize("fmt", FORMATS)
def test_same_demo_same_bag_bytes(demo: Demonstration, fmt: str, tmp_path: Path) -> None:
    """Content-addressed lake keys (and idempotent re-runs) rely on byte-reproducible bags."""
    a = write_demo_bag(demo, tmp_path / "a" / "x", fmt)  # type: ignore[arg-type]
    b = write_demo_bag(demo, tmp_path / "b" / "x", fmt)  # type: ignore[arg-type]
    assert _digest(a) == _digest(b)


def test_bag_path_rules(tmp_path: Path) -> None:
    assert bag_path(tmp_path / "x", "ros1").name == "x.bag"
    assert bag_path(tmp_path / "x.bag", "ros1").name == "x.bag"
    assert bag_path(tmp_path / "x.bag", "mcap").name == "x"
    assert bag_path(tmp_path / "x", "ros2").name == "x"
    with pytest.raises(ValueError, match="format must be one of"):
        bag_path(tmp_path / "x", "hdf5")  # type: ignore[arg-type]


def test_cli_simulate_and_calibration(tmp_path: Path) -> None:
    from hil.cli import app

    runner = CliRunner()
    out = tmp_path / "bags"
    args = ["demo", "simulate", "--location", "2.95", "1.5", "2.0", "--tile", "1x1", "--count", "1",
            "--seed", "5", "--format", "ros2", "--out", str(out), "--poor-share", "1.0",
            "--params", str(_empty_params(tmp_path)), "--set", "demos.noise.rate_hz=30"]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 3 and "1 good, 1 poor, asked for with --poor-share" in lines[-1]
    assert "collision=no" in lines[0] and "collision=yes" in lines[1]
    written = sorted(p for p in out.iterdir())
    assert len(written) == 2 and all(p.is_dir() for p in written)
    assert len(_read(written[0])[TOPIC_TASK]) == 1
    again = runner.invoke(app, args)  # a re-run is a no-op
    assert again.exit_code == 0 and again.output.count("unchanged") == 2, again.output
    changed = runner.invoke(app, [*args, "--set", "demos.noise.jitter_m=0.001"])  # different bags: refused
    assert changed.exit_code == 1 and "different bag already exists" in changed.output
    assert "--overwrite" in changed.output
    res = runner.invoke(app, ["demo", "calibration", "--out", str(out), "--readings", "25", "--format", "mcap",
                              "--params", str(_empty_params(tmp_path))])  # fmt: skip
    assert res.exit_code == 0, res.output
    (cal,) = [p for p in out.iterdir() if p.name.startswith("calibration_")]
    assert len(_read(cal)[TOPIC_POSE]) == 25
    # --count N writes N bags; poor ones only when asked for
    plain = tmp_path / "plain"
    res = runner.invoke(app, [*args[:-8], "--out", str(plain), *args[-4:]])
    assert res.exit_code == 0, res.output
    assert len(list(plain.iterdir())) == 1 and "1 good, no poor ones: ask with --poor N" in res.output
    res = runner.invoke(app, [*args[:-8], "--out", str(tmp_path / "two"), "--poor", "2", *args[-4:]])
    assert res.exit_code == 0 and len(list((tmp_path / "two").iterdir())) == 3, res.output
    assert "1 good, 2 poor, asked for with --poor" in res.output
    both = runner.invoke(app, [*args, "--poor", "1"])
    assert both.exit_code != 0 and "not both" in both.output
    bad = runner.invoke(app, ["demo", "simulate", "--location", "2.95", "1.5", "2.0", "--out", str(out),
                              "--format", "hdf5", "--params", str(_empty_params(tmp_path))])  # fmt: skip
    assert bad.exit_code == 1 and "--format must be one of" in bad.output


def _empty_params(tmp_path: Path) -> Path:
    """An empty params file: every section takes its defaults (a named file must exist)."""
    p = tmp_path / "defaults.yaml"
    p.write_text("")
    return p
