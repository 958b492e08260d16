"""The demonstration lake: stores, push/pull, queries, integrity, failure cleanup, concurrency.

Every behavioural test runs twice: against a directory (LocalStore) and against the real moto S3
server from conftest (S3Store). Bags are tiny ROS1/ROS2 files written with rosbags directly.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import shutil
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from hil.ingest import sha256_of_bag
from hil.lake import (
    DemoQuery,
    DemoRecord,
    LakeError,
    LocalStore,
    ObjectNotFound,
    ObjectStore,
    PullError,
    S3Store,
    check_sufficiency,
    get_json,
    get_tree,
    json_records,
    list_demos,
    open_store,
    pull,
    push_bag,
    push_bags,
    put_json,
    put_tree,
)

T0_NS = 1_700_000_000_000_000_000


# ------------------------------------------------------------------------------------------ bag helpers


def _task_json(location: tuple[float, float, float], tile: str, site: str, demonstrator: str) -> str:
    return json.dumps(
        {
            "location": list(location),
            "tile": tile,
            "n_cells": 1,
            "yaw": 0.0,
            "site": site,
            "demonstrator": demonstrator,
        }
    )


def write_ros1_bag(
    path: Path,
    location: tuple[float, float, float] = (2.95, 1.5, 2.0),
    tile: str = "2x2",
    site: str = "site-a",
    demonstrator: str = "worker-1",
    seed: int = 0,
    n: int = 20,
) -> Path:
    """A tiny ROS1 demo bag: ``/dtec/task`` JSON + ``n`` PoseStamped on ``/dtec/tile/pose`` (seeded)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    m = ts.types
    rng = np.random.default_rng(seed)
    with Writer(path) as w:
        c_pose = w.add_connection("/dtec/tile/pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        c_task = w.add_connection("/dtec/task", "std_msgs/msg/String", typestore=ts)
        task = m["std_msgs/msg/String"](data=_task_json(location, tile, site, demonstrator))
        w.write(c_task, T0_NS, ts.serialize_ros1(task, "std_msgs/msg/String"))
        for i in range(n):
            t = T0_NS + i * 11_111_111
            xyz = rng.normal(size=3) * 0.01 + np.array(location)
            msg = m["geometry_msgs/msg/PoseStamped"](
                header=m["std_msgs/msg/Header"](
                    seq=i,
                    stamp=m["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9),
                    frame_id="dtec",
                ),
                pose=m["geometry_msgs/msg/Pose"](
                    position=m["geometry_msgs/msg/Point"](x=xyz[0], y=xyz[1], z=xyz[2]),
                    orientation=m["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                ),
            )
            w.write(c_pose, t, ts.serialize_ros1(msg, "geometry_msgs/msg/PoseStamped"))
    return path


def write_ros2_bag(
    path: Path, location: tuple[float, float, float] = (3.5, 1.5, 2.0), tile: str = "2x2"
) -> Path:
    """A tiny ROS2 sqlite3 bag directory with the same topics as :func:`write_ros1_bag`."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    m = ts.types
    with Writer(path, version=8) as w:
        c_task = w.add_connection("/dtec/task", "std_msgs/msg/String", typestore=ts)
        c_pose = w.add_connection("/dtec/tile/pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        task = m["std_msgs/msg/String"](data=_task_json(location, tile, "site-c", "worker-9"))
        w.write(c_task, T0_NS, ts.serialize_cdr(task, "std_msgs/msg/String"))
        for i in range(10):
            t = T0_NS + i * 11_111_111
            msg = m["geometry_msgs/msg/PoseStamped"](
                header=m["std_msgs/msg/Header"](
                    stamp=m["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9), frame_id="dtec"
                ),
                pose=m["geometry_msgs/msg/Pose"](
                    position=m["geometry_msgs/msg/Point"](x=float(i), y=0.0, z=0.0),
                    orientation=m["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                ),
            )
            w.write(c_pose, t, ts.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped"))
    return path


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ------------------------------------------------------------------------------------------- fixtures


@dataclass(frozen=True)
class LakeSpec:
    """How to (re)open the same lake, also from another process."""

    kind: str
    url: str
    endpoint: str | None
    root: Path | None = None  # LocalStore directory, for tampering behind the store's back

    def open(self) -> ObjectStore:
        return open_store(self.url, self.endpoint, retries=1)

    def tamper(self, key: str, data: bytes) -> None:
        """Overwrite an object's bytes without going through the (write-once) store."""
        if self.kind == "local":
            assert self.root is not None
            (self.root / key).write_bytes(data)
        else:
            import boto3

            bucket, _, prefix = self.url.removeprefix("s3://").partition("/")
            boto3.client("s3", endpoint_url=self.endpoint).put_object(
                Bucket=bucket, Key=f"{prefix}/{key}", Body=data
            )


@pytest.fixture(params=["local", "s3"])
def lake(request: pytest.FixtureRequest, tmp_path: Path) -> LakeSpec:
    return make_lake(request, tmp_path)


def make_lake(request: pytest.FixtureRequest, tmp_path: Path) -> LakeSpec:
    """The lake of a ``lake`` fixture: a directory, or a fresh bucket on the test S3 server."""
    if request.param == "local":
        root = tmp_path / "lake"
        return LakeSpec("local", str(root), None, root=root)
    endpoint = request.getfixturevalue("s3_endpoint")
    bucket = request.getfixturevalue("s3_bucket")
    return LakeSpec("s3", f"s3://{bucket}/lake", endpoint)


@pytest.fixture()
def store(lake: LakeSpec) -> ObjectStore:
    return lake.open()


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Four demos of two tasks, two tiles, two sites (written once per module)."""
    d = tmp_path_factory.mktemp("bags")
    return {
        "a": write_ros1_bag(d / "a.bag", (2.95, 1.5, 2.0), "2x2", "site-a", "worker-1", seed=1),
        "b": write_ros1_bag(d / "b.bag", (2.95, 1.5, 2.0), "1x1", "site-a", "worker-2", seed=2),
        "c": write_ros1_bag(d / "c.bag", (3.5, 1.5, 2.0), "2x2", "site-b", "worker-3", seed=3),
        "far": write_ros1_bag(d / "far.bag", (6.0, 1.5, 2.0), "2x2", "site-b", "worker-3", seed=4),
    }


# ---------------------------------------------------------------------------------------------- store


def test_store_is_write_once_and_lists_by_prefix(store: ObjectStore, tmp_path: Path) -> None:
    assert isinstance(store, ObjectStore)
    assert store.put_bytes("calibrations/x.json", b"first") is True
    assert store.put_bytes("calibrations/x.json", b"second") is False  # write-once: original kept
    assert store.get_bytes("calibrations/x.json") == b"first"
    src = tmp_path / "f.bin"
    src.write_bytes(b"\x00\x01" * 1000)
    assert store.put_file("knowledge/m1/policy.safetensors", src) is True
    assert store.put_file("knowledge/m1/policy.safetensors", src) is False
    assert store.exists("knowledge/m1/policy.safetensors")
    assert not store.exists("knowledge/m1/missing")
    assert store.list("knowledge/") == ["knowledge/m1/policy.safetensors"]
    assert store.list("") == ["calibrations/x.json", "knowledge/m1/policy.safetensors"]
    assert store.list("knowledge/m") == ["knowledge/m1/policy.safetensors"]
    assert store.list("nothing/") == []
    out = store.get_file("knowledge/m1/policy.safetensors", tmp_path / "dl" / "p.bin")
    assert out.read_bytes() == src.read_bytes()
    with pytest.raises(ObjectNotFound, match="nope"):
        store.get_bytes("calibrations/nope.json")
    store.delete("calibrations/x.json")
    assert not store.exists("calibrations/x.json")
    assert store.put_bytes("calibrations/x.json", b"again") is True


@pytest.mark.parametrize("bad", ["../escape", "/abs/key", "a//b", "a/./b", "a\\b", "", "demos/.hil-tmp-x"])
def test_store_rejects_unsafe_keys(store: ObjectStore, bad: str) -> None:
    with pytest.raises(ValueError, match="invalid lake key"):
        store.put_bytes(bad, b"x")


def test_open_store_urls(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    s3 = open_store("s3://bucket/some/prefix/", endpoint_url="http://127.0.0.1:9")
    assert isinstance(s3, S3Store) and s3.bucket == "bucket" and s3.prefix == "some/prefix"
    assert s3.url == "s3://bucket/some/prefix"
    assert s3.client.meta.config.retries == {"total_max_attempts": 4, "mode": "standard"}  # 3 retries
    assert isinstance(open_store(f"file://{tmp_path}/l"), LocalStore)
    assert open_store(f"file://{tmp_path}/l").url == (tmp_path / "l").as_uri()
    monkeypatch.setenv("HIL_ROOT", str(tmp_path))
    rel = open_store("data/lake")
    assert isinstance(rel, LocalStore) and rel.root == tmp_path / "data" / "lake"
    monkeypatch.setenv("HIL_LAKE_URL", str(tmp_path / "from-env"))
    assert open_store(None).url == (tmp_path / "from-env").as_uri()
    with pytest.raises(ValueError, match="unsupported scheme 'ftp'"):
        open_store("ftp://host/x")
    with pytest.raises(ValueError, match="needs a bucket"):
        open_store("s3:///prefix")


def test_store_from_params_precedence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from hil.config import LakeParams
    from hil.lake import store_from_params

    lp = LakeParams(url="s3://from-params/p", endpoint_url="http://127.0.0.1:1", retries=0, cache_dir=None)
    s = store_from_params(lp)
    assert isinstance(s, S3Store) and s.url == "s3://from-params/p" and s.endpoint_url == "http://127.0.0.1:1"
    assert s.client.meta.config.retries["total_max_attempts"] == 1
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:2")
    monkeypatch.setenv("HIL_LAKE_URL", "s3://from-env/q")
    s = store_from_params(lp)
    assert isinstance(s, S3Store) and s.url == "s3://from-env/q" and s.endpoint_url == "http://127.0.0.1:2"
    assert store_from_params(lp, str(tmp_path / "flag")).url == (tmp_path / "flag").as_uri()  # --lake wins


def test_pull_replaces_a_damaged_local_copy(
    store: ObjectStore, bags: dict[str, Path], tmp_path: Path
) -> None:
    demo_id = push_bag(store, bags["a"]).demo_id
    out = tmp_path / "out"
    out.mkdir()
    (out / f"{demo_id}.bag").write_bytes(b"left over from an interrupted copy")
    (path,) = pull(store, out)
    assert sha(path) == demo_id


def test_s3_prefixes_are_isolated(s3_endpoint: str, s3_bucket: str) -> None:
    a = open_store(f"s3://{s3_bucket}/a", s3_endpoint)
    b = open_store(f"s3://{s3_bucket}/b", s3_endpoint)
    a.put_bytes("calibrations/k.json", b"A")
    assert b.list("") == [] and not b.exists("calibrations/k.json")
    assert a.list("") == ["calibrations/k.json"]


# ----------------------------------------------------------------------------------------- push / ls


def test_push_writes_bag_and_metadata(store: ObjectStore, bags: dict[str, Path]) -> None:
    res = push_bag(store, bags["a"])
    assert res.created and res.demo_id == sha(bags["a"]) == sha256_of_bag(bags["a"])
    assert store.list("demos/") == [f"demos/{res.demo_id}.bag", f"demos/{res.demo_id}.json"]
    assert store.get_bytes(f"demos/{res.demo_id}.bag") == bags["a"].read_bytes()
    meta = json.loads(store.get_bytes(f"demos/{res.demo_id}.json"))
    assert meta["demo_id"] == res.demo_id and meta["kind"] == "ros1" and meta["layout"] == "file"
    assert meta["source"] == "a.bag" and meta["size"] == bags["a"].stat().st_size
    assert meta["files"] == [
        {
            "key": f"demos/{res.demo_id}.bag",
            "path": "",
            "size": bags["a"].stat().st_size,
            "sha256": res.demo_id,
        }
    ]
    assert (meta["tile"], meta["location"], meta["n_cells"]) == ("2x2", [2.95, 1.5, 2.0], 1)
    assert (meta["site"], meta["demonstrator"]) == ("site-a", "worker-1")
    assert meta["task"]["tile"] == "2x2"
    import hil

    assert meta["software_version"] == hil.__version__
    assert datetime.fromisoformat(meta["recorded_at"]).timestamp() == pytest.approx(T0_NS / 1e9)
    assert datetime.fromisoformat(meta["pushed_at"]).year >= 2024


def test_push_is_idempotent(store: ObjectStore, bags: dict[str, Path]) -> None:
    first = push_bag(store, bags["a"])
    meta_before = store.get_bytes(f"demos/{first.demo_id}.json")
    again = push_bag(store, bags["a"], site="elsewhere")
    assert first.created and not again.created and again.demo_id == first.demo_id
    assert len(store.list("demos/")) == 2
    assert store.get_bytes(f"demos/{first.demo_id}.json") == meta_before  # the first record stands


def test_push_site_override(store: ObjectStore, bags: dict[str, Path]) -> None:
    push_bag(store, bags["c"], site="site-z", demonstrator="worker-z")
    (rec,) = list_demos(store)
    assert (rec.site, rec.demonstrator, rec.tile) == ("site-z", "worker-z", "2x2")


def test_ls_filters(store: ObjectStore, bags: dict[str, Path]) -> None:
    ids = {k: push_bag(store, p).demo_id for k, p in bags.items()}
    assert {r.demo_id for r in list_demos(store)} == set(ids.values())
    assert {r.demo_id for r in list_demos(store, tile="2x2")} == {ids["a"], ids["c"], ids["far"]}
    near = list_demos(store, tile="2x2", near=(2.95, 1.5, 2.0), radius=0.8)
    assert [r.demo_id for r in near] == [ids["a"], ids["c"]]  # nearest first; "far" is 3.05 m away
    assert [r.demo_id for r in list_demos(store, tile="2x2", near=(2.95, 1.5, 2.0), radius=0.5)] == [ids["a"]]
    assert {r.demo_id for r in list_demos(store, site="site-b")} == {ids["c"], ids["far"]}
    assert [r.demo_id for r in list_demos(store, demonstrator="worker-2")] == [ids["b"]]
    assert list_demos(store, tile="1x1", site="site-b") == []
    assert [r.demo_id for r in list_demos(store, demo_ids=[ids["b"][:10]])] == [ids["b"]]


def test_check_sufficiency(store: ObjectStore, bags: dict[str, Path]) -> None:
    for p in bags.values():
        push_bag(store, p)
    s = check_sufficiency(store, (3.5, 1.5, 2.0), "2x2", min_demos=5, radius=0.8)
    assert (s.enough, s.have, s.need_more) == (False, 2, 3)
    assert {r.source for r in s.related} == {"a.bag", "c.bag"}
    s2 = check_sufficiency(store, (3.5, 1.5, 2.0), "2x2", min_demos=2, radius=0.8)
    assert (s2.enough, s2.have, s2.need_more) == (True, 2, 0)
    s3 = check_sufficiency(store, (2.95, 1.5, 2.0), "1x1", min_demos=1, radius=0.1)
    assert (s3.enough, s3.have) == (True, 1)
    with pytest.raises(ValueError, match="min_demos"):
        check_sufficiency(store, (0, 0, 0), "2x2", min_demos=0)


def test_listing_skips_bad_metadata(store: ObjectStore, bags: dict[str, Path], caplog: Any) -> None:
    good = push_bag(store, bags["a"]).demo_id
    store.put_bytes("demos/" + "0" * 64 + ".json", b"{not json")
    store.put_bytes("demos/" + "1" * 64 + ".json", json.dumps({"demo_id": "1" * 64}).encode())
    assert [r.demo_id for r in list_demos(store)] == [good]  # the index holds pushed records only
    with caplog.at_level("WARNING"):
        recs = json_records(store)  # the JSON itself, as a rebuild of the index reads it
    assert [r.demo_id for r in recs] == [good]
    assert "0" * 64 in caplog.text and "lacks field" in caplog.text


def test_metadata_with_path_traversal_is_refused() -> None:
    d = {
        "demo_id": "a" * 64,
        "kind": "ros2",
        "layout": "dir",
        "size": 1,
        "files": [
            {"key": "demos/" + "a" * 64 + "/x.db3", "path": "../../etc/passwd", "size": 1, "sha256": "0"}
        ],
    }
    with pytest.raises(ValueError, match="unsafe file path"):
        DemoRecord.from_json(d, "demos/aaa.json")


def test_s3_metadata_cache_is_keyed_by_etag(
    s3_endpoint: str, s3_bucket: str, bags: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    url = f"s3://{s3_bucket}/cached"
    store = open_store(url, s3_endpoint, cache_dir=tmp_path / "cache")
    ids = sorted(push_bag(store, p).demo_id for p in bags.values())
    assert sorted(r.demo_id for r in json_records(store)) == ids  # fills the cache
    assert len(list((tmp_path / "cache").rglob("demos/*.json.*"))) == len(ids)

    def no_get(key: str) -> bytes:
        raise AssertionError(f"unexpected GET of {key}")

    monkeypatch.setattr(store, "get_bytes", no_get)
    assert sorted(r.demo_id for r in json_records(store)) == ids  # served from the cache, no GET
    monkeypatch.undo()
    # Rewriting a metadata object behind the store's back changes its ETag: the copy is not used.
    spec = LakeSpec("s3", url, s3_endpoint)
    meta = json.loads(store.get_bytes(f"demos/{ids[0]}.json"))
    meta["site"] = "rewritten"
    spec.tamper(f"demos/{ids[0]}.json", json.dumps(meta).encode())
    assert {r.demo_id: r.site for r in json_records(store)}[ids[0]] == "rewritten"


def test_simulated_demo_and_calibration_bags(store: ObjectStore, tmp_path: Path) -> None:
    """Bags from the project's own writer (hil.capture.bags) carry provenance the catalog picks up."""
    from hil.capture.bags import write_calibration_bag, write_demo_bag
    from hil.capture.calibration_sim import simulate_calibration
    from hil.capture.demonstrator import simulate_demo
    from hil.task import Task

    task = Task(location=(3.5, 1.5, 2.0), tile="2x2")
    demo = simulate_demo(task, seed=3, site="site-b", demonstrator="worker-3")
    bag = write_demo_bag(demo, tmp_path / "d.bag")
    cal = write_calibration_bag(simulate_calibration(task, readings=20), tmp_path / "cal.bag")
    push_bag(store, bag)
    push_bag(store, cal)
    (rec,) = list_demos(store, demonstrator="worker-3")
    assert (rec.tile, rec.location, rec.site, rec.purpose) == (
        "2x2",
        (3.5, 1.5, 2.0),
        "site-b",
        "demonstration",
    )
    assert rec.recorded_at == demo.meta["recorded_at"]
    assert len(list_demos(store, tile="2x2", near=(3.5, 1.5, 2.0), radius=0.1)) == 2
    s = check_sufficiency(store, (3.5, 1.5, 2.0), "2x2", min_demos=2, radius=0.1)
    assert (s.have, s.need_more) == (1, 1)  # the calibration recording is not a demonstration


# ---------------------------------------------------------------------------------------------- pull


def test_pull_roundtrip_with_filters(store: ObjectStore, bags: dict[str, Path], tmp_path: Path) -> None:
    ids = {k: push_bag(store, p).demo_id for k, p in bags.items()}
    got = pull(store, tmp_path / "out", DemoQuery(tile="1x1"))
    assert got == [tmp_path / "out" / f"{ids['b']}.bag"]
    assert got[0].read_bytes() == bags["b"].read_bytes()
    side = json.loads((tmp_path / "out" / f"{ids['b']}.json").read_text())
    assert side["demo_id"] == ids["b"] and side["tile"] == "1x1"
    everything = pull(store, tmp_path / "all")
    assert sorted(p.name for p in everything) == sorted(f"{i}.bag" for i in ids.values())
    assert all(sha(p) == p.stem for p in everything)


def test_ros2_directory_roundtrip(store: ObjectStore, tmp_path: Path) -> None:
    bag = write_ros2_bag(tmp_path / "r2")
    res = push_bag(store, bag)
    assert res.created and res.demo_id == sha256_of_bag(bag)
    keys = store.list(f"demos/{res.demo_id}")
    assert f"demos/{res.demo_id}/metadata.yaml" in keys and f"demos/{res.demo_id}.json" in keys
    assert any(k.endswith(".db3") for k in keys)
    (rec,) = list_demos(store, tile="2x2", near=(3.5, 1.5, 2.0), radius=0.1)
    assert (rec.kind, rec.layout, rec.site) == ("ros2", "dir", "site-c")
    assert rec.recorded_at is not None
    assert datetime.fromisoformat(rec.recorded_at).timestamp() == pytest.approx(T0_NS / 1e9)
    (out,) = pull(store, tmp_path / "out")
    assert out.is_dir() and out.name == res.demo_id
    assert sha256_of_bag(out) == res.demo_id  # byte-identical directory
    assert not push_bag(store, bag).created


def test_corrupt_object_is_refused_on_pull(
    lake: LakeSpec, store: ObjectStore, bags: dict[str, Path], tmp_path: Path
) -> None:
    bad = push_bag(store, bags["a"]).demo_id
    good = push_bag(store, bags["b"]).demo_id
    tampered = bytearray(bags["a"].read_bytes())
    tampered[len(tampered) // 2] ^= 0xFF
    lake.tamper(f"demos/{bad}.bag", bytes(tampered))
    out = tmp_path / "out"
    with pytest.raises(PullError, match=f"demos/{bad}.bag") as err:
        pull(store, out)
    assert "corrupt" in str(err.value)
    assert err.value.pulled == [out / f"{good}.bag"]  # the good demo still arrives
    names = sorted(p.name for p in out.iterdir())
    assert names == [f"{good}.bag", f"{good}.json"]  # no corrupt file, no temp file left


class FlakyStore:
    """Fault injection: delegates to a real store but the ``fail_on``-th put raises (a dropped connection)."""

    def __init__(self, inner: ObjectStore, fail_on: int) -> None:
        self.inner = inner
        self.fail_on = fail_on
        self.puts = 0

    @property
    def url(self) -> str:
        return self.inner.url

    def _tick(self) -> None:
        self.puts += 1
        if self.puts == self.fail_on:
            raise ConnectionError("injected: connection reset during upload")

    def put_bytes(self, key: str, data: bytes) -> bool:
        self._tick()
        return self.inner.put_bytes(key, data)

    def put_file(self, key: str, path: Path) -> bool:
        self._tick()
        return self.inner.put_file(key, path)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def test_failed_upload_leaves_nothing_visible(
    store: ObjectStore, bags: dict[str, Path], tmp_path: Path
) -> None:
    # ROS1: the bag object lands, then the metadata put fails.
    with pytest.raises(LakeError, match=r"a\.bag.*nothing published.*injected"):
        push_bag(FlakyStore(store, fail_on=2), bags["a"])  # type: ignore[arg-type]
    assert store.list("") == [] and list_demos(store) == []
    # ROS2 directory: the second file fails.
    r2 = write_ros2_bag(tmp_path / "r2")
    with pytest.raises(LakeError, match="injected"):
        push_bag(FlakyStore(store, fail_on=2), r2)  # type: ignore[arg-type]
    assert store.list("") == [] and list_demos(store) == []
    # A later clean push of the same bags works and reports them as new.
    assert push_bag(store, bags["a"]).created and push_bag(store, r2).created
    assert len(list_demos(store)) == 2


def test_push_bags_reports_bad_bag_and_pushes_the_rest(
    store: ObjectStore, bags: dict[str, Path], tmp_path: Path
) -> None:
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"this is not a bag")
    done, errors = push_bags(store, [bags["a"], junk, tmp_path / "missing.bag", bags["b"]])
    assert [p.name for p, r in done if r.created] == ["a.bag", "b.bag"]
    assert [p.name for p, _ in errors] == ["junk.bag", "missing.bag"]
    assert "junk.bag" in errors[0][1] and "not a bag" in errors[0][1]
    assert len(list_demos(store)) == 2


# --------------------------------------------------------------------------------------- concurrency


def _push_worker(spec: LakeSpec, paths: list[str], q: Any) -> None:
    st = spec.open()
    q.put([(r.demo_id, r.created) for r in (push_bag(st, Path(p)) for p in paths)])


def _run_pushers(spec: LakeSpec, jobs: list[list[Path]]) -> list[tuple[str, bool]]:
    ctx = mp.get_context("fork")  # fast, and every child opens its own store (no shared client)
    q = ctx.Queue()
    procs = [ctx.Process(target=_push_worker, args=(spec, [str(p) for p in job], q)) for job in jobs]
    for p in procs:
        p.start()
    results = [q.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(timeout=30)
        assert p.exitcode == 0
    return [x for r in results for x in r]


def test_four_processes_push_distinct_and_overlapping_bags(lake: LakeSpec, tmp_path: Path) -> None:
    paths = [
        write_ros1_bag(tmp_path / f"p{i}.bag", (2.95 + 0.1 * i, 1.5, 2.0), seed=10 + i) for i in range(8)
    ]
    jobs = [paths[0:4], paths[2:6], paths[4:8], [paths[0], paths[3], paths[5], paths[7]]]
    results = _run_pushers(lake, jobs)
    ids = {sha(p) for p in paths}
    assert {d for d, _ in results} == ids
    store = lake.open()
    assert {r.demo_id for r in list_demos(store)} == ids  # nothing lost
    assert len(store.list("demos/")) == 2 * len(ids)  # one bag + one metadata each, no strays
    created = {d: sum(c for dd, c in results if dd == d) for d in ids}
    assert all(n == 1 for n in created.values()), created  # each demo "created" by exactly one pusher
    assert all(sha(p) == p.stem for p in pull(store, tmp_path / "out"))


def test_concurrent_pushes_of_one_bag_make_one_object(lake: LakeSpec, tmp_path: Path) -> None:
    bag = write_ros1_bag(tmp_path / "same.bag", seed=99)
    results = _run_pushers(lake, [[bag]] * 4)
    store = lake.open()
    assert store.list("demos/") == [f"demos/{sha(bag)}.bag", f"demos/{sha(bag)}.json"]
    assert sum(c for _, c in results) == 1
    assert [r.source for r in list_demos(store)] == ["same.bag"]


# ------------------------------------------------------------------------------------ JSON / knowledge


def test_json_and_tree_helpers(store: ObjectStore, tmp_path: Path) -> None:
    cal = {"id": "cal-1", "T_world_dtec": [[1.0, 0.0], [0.0, 1.0]], "residual_m": 0.0004}
    assert put_json(store, "calibrations/cal-1.json", cal) is True
    assert put_json(store, "calibrations/cal-1.json", {"other": 1}) is False
    assert get_json(store, "calibrations/cal-1.json") == cal
    store.put_bytes("calibrations/broken.json", b"{")
    with pytest.raises(ValueError, match=r"broken\.json"):
        get_json(store, "calibrations/broken.json")
    model = tmp_path / "model"
    (model / "sub").mkdir(parents=True)
    (model / "policy.json").write_text('{"a": 1}')
    (model / "sub" / "metrics.json").write_text("[]")
    keys = put_tree(store, "knowledge/m-1", model)
    assert keys == ["knowledge/m-1/policy.json", "knowledge/m-1/sub/metrics.json"]
    got = get_tree(store, "knowledge/m-1", tmp_path / "back")
    assert sorted(p.relative_to(tmp_path / "back").as_posix() for p in got) == [
        "policy.json",
        "sub/metrics.json",
    ]
    assert (tmp_path / "back" / "policy.json").read_text() == '{"a": 1}'


# ----------------------------------------------------------------------------------------------- CLI


def test_cli_push_ls_check_pull(
    lake: LakeSpec, bags: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from hil.cli import app

    monkeypatch.chdir(tmp_path)  # no params.yaml here: defaults apply
    if lake.endpoint:
        monkeypatch.setenv("AWS_ENDPOINT_URL", lake.endpoint)
    runner = CliRunner()
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"nope")
    r = runner.invoke(app, ["lake", "push", str(bags["a"]), str(junk), str(bags["c"]), "--lake", lake.url])
    assert r.exit_code == 1, r.output
    assert "junk.bag" in r.output and "not a bag" in r.output
    assert r.output.count("pushed: ") == 2
    r = runner.invoke(app, ["lake", "push", str(bags["a"]), "--lake", lake.url, "--site", "s"])
    assert r.exit_code == 0 and "already in lake" in r.output
    r = runner.invoke(
        app, ["lake", "ls", "--lake", lake.url, "--json", "--tile", "2x2", "--near", "3.5", "1.5", "2"]
    )
    assert r.exit_code == 0, r.output
    assert [d["source"] for d in json.loads(r.stdout)] == ["c.bag", "a.bag"]
    r = runner.invoke(
        app, ["lake", "check", "--lake", lake.url, "--location", "3.5", "1.5", "2", "--tile", "2x2"]
    )
    assert r.exit_code == 0 and "NOT ENOUGH: 2 related" in r.output and "record 3 more" in r.output
    check_json = [
        "lake",
        "check",
        "--lake",
        lake.url,
        "--location",
        "3.5",
        "1.5",
        "2",
        "--tile",
        "2x2",
        "--json",
    ]
    r = runner.invoke(app, [*check_json, "--set", "lake.min_demos=2"])
    assert r.exit_code == 0 and json.loads(r.stdout)["enough"] is True
    r = runner.invoke(
        app, ["lake", "check", "--lake", lake.url, "--location", "0", "0", "0", "--tile", "3x3"]
    )
    assert r.exit_code == 1 and "3x3" in r.output
    r = runner.invoke(
        app, ["lake", "pull", "--lake", lake.url, "--out", str(tmp_path / "o"), "--site", "site-b"]
    )
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "o").glob("*.bag")) == [f"{sha(bags['c'])}.bag"]


# ------------------------------------------------------------------------------------------ real bags


def test_real_bags_roundtrip(real_bags: Path, tmp_path: Path) -> None:
    store = LocalStore(tmp_path / "lake")
    sources = [
        real_bags / "evo_pose_bags" / "tf_example.bag",
        real_bags / "evo_pose_bags" / "tf_example",
        real_bags / "evo_pose_bags" / "nav2_turtlebot.mcap",
    ]
    results = [push_bag(store, p) for p in sources]
    assert all(r.created for r in results)
    keys = store.list("demos/")
    assert f"demos/{results[2].demo_id}.mcap" in keys
    recs = {r.demo_id: r for r in list_demos(store)}
    assert all(recs[r.demo_id].task is None and recs[r.demo_id].tile is None for r in results)
    assert list_demos(store, tile="2x2") == []
    got = pull(store, tmp_path / "out")
    assert sorted(sha256_of_bag(p) for p in got) == sorted(r.demo_id for r in results)
    # The cheap start-time readers agree with rosbags' full reader (multi-chunk ROS1 and ROS2 dir).
    from rosbags.highlevel import AnyReader

    from hil.lake.push import _bag_start_ns

    for p, kind in [
        (real_bags / "evo_pose_bags" / "ROS_example.bag", "ros1"),
        (sources[0], "ros1"),
        (sources[1], "ros2"),
    ]:
        with AnyReader([p]) as r:
            assert _bag_start_ns(p, kind) == r.start_time, p


# ------------------------------------------------------------------------------------ integrity


@pytest.mark.parametrize(
    ("url", "why"),
    [
        ("s3//lake/hil", "misspelt scheme"),
        ("S3://lake/hil", "lower case"),
        ("s3:lake", "misspelt scheme"),
        ("https://minio.example:9000/lake", "AWS_ENDPOINT_URL"),
        ("gs://bucket/x", "unsupported scheme 'gs'"),
        ("s3://", "needs a bucket"),
        ("s3://UPPER/x", "not an S3 bucket name"),
        ("", "empty"),
    ],
)
def test_a_lake_url_that_looks_misspelt_is_a_config_error_never_a_directory(
    url: str, why: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from hil.config import ConfigError

    monkeypatch.setenv("HIL_ROOT", str(tmp_path))
    monkeypatch.delenv("HIL_LAKE_URL", raising=False)
    with pytest.raises(ConfigError, match=why):
        open_store(url or " ")
    assert list(tmp_path.iterdir()) == []
    assert isinstance(open_store("s3-archive/lake"), LocalStore)  # a directory that starts with s3 is fine


def test_verify_tells_sound_damaged_and_missing_objects_apart(store: ObjectStore, tmp_path: Path) -> None:
    import hashlib

    src = tmp_path / "obj.bin"
    src.write_bytes(os.urandom(5000))
    sha = hashlib.sha256(src.read_bytes()).hexdigest()
    assert store.verify("demos/x.bin", src, sha) == "missing"
    store.put_file("demos/x.bin", src)
    assert store.verify("demos/x.bin", src, sha) == "ok"
    store.replace_bytes("demos/x.bin", b"other bytes, same key")
    assert store.verify("demos/x.bin", src, sha) == "damaged"
    same_size = bytes(b ^ 1 for b in src.read_bytes()[:10]) + src.read_bytes()[10:]
    store.replace_bytes("demos/x.bin", same_size)
    assert store.verify("demos/x.bin", src, sha) == "damaged"  # the size alone does not pass
    store.replace_file("demos/x.bin", src)
    assert store.verify("demos/x.bin", src, sha) == "ok"
    assert store.head("demos/x.bin").size == 5000  # type: ignore[union-attr]
    assert store.list_info("demos/")["demos/x.bin"].size == 5000


@pytest.mark.s3
def test_the_multipart_etag_of_a_local_file_matches_the_servers(
    s3_endpoint: str, s3_bucket: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A large bag is verified by its multipart ETag without downloading it (same part size)."""
    import hashlib

    from hil.lake import store as store_mod

    monkeypatch.setattr(store_mod, "MULTIPART_THRESHOLD", 6 * 1024 * 1024)
    monkeypatch.setattr(store_mod, "MULTIPART_CHUNK", 5 * 1024 * 1024)  # S3's smallest part
    s3 = open_store(f"s3://{s3_bucket}/lake", endpoint_url=s3_endpoint)
    big = tmp_path / "big.bag"
    big.write_bytes(os.urandom(12 * 1024 * 1024))
    assert s3.put_file("demos/big.bag", big)
    info = s3.head("demos/big.bag")
    assert info is not None and info.etag.endswith("-3")  # three parts
    assert store_mod.local_etag(big, info.etag) == info.etag
    got = []
    monkeypatch.setattr(s3, "get_bytes", lambda key: got.append(key) or b"")
    assert s3.verify("demos/big.bag", big, hashlib.sha256(big.read_bytes()).hexdigest()) == "ok"
    assert got == []  # decided by the ETag, nothing downloaded


def test_a_repush_repairs_a_damaged_bag_and_rewrites_broken_metadata(
    lake: LakeSpec, store: ObjectStore, bags: dict[str, Path]
) -> None:
    first = push_bag(store, bags["a"])
    assert first.created and first.repaired == ()
    again = push_bag(store, bags["a"])
    assert not again.created and again.repaired == ()  # sound: nothing rewritten
    lake.tamper(f"demos/{first.demo_id}.bag", b"garbage")
    fixed = push_bag(store, bags["a"])
    assert fixed.repaired == (f"demos/{first.demo_id}.bag",) and not fixed.created
    lake.tamper(f"demos/{first.demo_id}.json", b"{broken")
    assert json_records(store) == []  # the source of truth no longer shows it...
    assert [r.demo_id for r in list_demos(store)] == [first.demo_id]  # ...the index still does
    fixed = push_bag(store, bags["a"])
    assert f"demos/{first.demo_id}.json" in fixed.repaired
    assert [r.demo_id for r in list_demos(store)] == [first.demo_id]
    from hil.lake.integrity import deep_check

    assert deep_check(store).ok


def test_deep_check_and_repair_report_what_they_found_and_fixed(
    lake: LakeSpec, store: ObjectStore, bags: dict[str, Path], tmp_path: Path
) -> None:
    from hil.lake.integrity import deep_check, repair

    ids = [push_bag(store, bags[k]).demo_id for k in ("a", "b", "c")]
    assert deep_check(store).ok and deep_check(store).demos == 3
    lake.tamper(f"demos/{ids[0]}.bag", b"garbage")
    lake.tamper(f"demos/{ids[1]}.json", b"[]")
    store.delete(f"demos/{ids[2]}.bag")
    found = deep_check(store)
    assert sorted((f.problem, f.key) for f in found.findings) == sorted(
        [
            ("damaged", f"demos/{ids[0]}.bag"),
            ("invalid-metadata", f"demos/{ids[1]}.json"),
            ("orphan", f"demos/{ids[1]}.bag"),  # its metadata is broken: not visible
            ("missing", f"demos/{ids[2]}.bag"),
            ("index", "catalog/"),  # the index still lists the demo whose metadata broke
        ]
    )
    only_a = tmp_path / "copies"
    only_a.mkdir()
    shutil.copy(bags["a"], only_a / "renamed.bag")  # found by content, not by name
    partial = repair(store, [only_a])
    # The index is rebuilt from the metadata: the broken demo leaves it until its bag is found.
    assert set(partial.repaired) == {f"demos/{ids[0]}.bag", "catalog/"} and not partial.ok
    assert {f.owner for f in partial.unrepaired} == {f"demo:{ids[1]}", f"demo:{ids[2]}"}
    full = repair(store, [bags["a"].parent])
    assert full.ok and deep_check(store).ok
