"""The lake's catalog index: queries equal the JSON's, concurrent pushers lose and duplicate nothing,
a corrupt or missing index is reported, answered from the JSON and rebuilt."""

from __future__ import annotations

import multiprocessing as mp
import random
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from hil.lake import DemoQuery, DemoRecord, ObjectStore, index, list_demos, push_bag, push_bags
from hil.lake.catalog import json_records, put_json, query_demos
from hil.lake.integrity import deep_check, repair
from hil.lake.records import DemoFile
from tests.test_lake import LakeSpec, make_lake, sha, write_ros1_bag


@pytest.fixture(params=["local", "s3"])
def lake(request: pytest.FixtureRequest, tmp_path: Path) -> LakeSpec:
    return make_lake(request, tmp_path)


def _record(i: int, rng: random.Random) -> DemoRecord:
    demo_id = f"{i:064x}"
    loc = None if i % 17 == 0 else (rng.uniform(0, 8), rng.uniform(0, 4), 2.0)
    return DemoRecord(
        demo_id=demo_id,
        kind="ros1",
        layout="file",
        source=f"d{i}.bag",
        files=(DemoFile(key=f"demos/{demo_id}.bag", path="", size=100 + i, sha256=demo_id),),
        size=100 + i,
        site=rng.choice(["site-a", "site-b", None]),
        demonstrator=rng.choice(["w1", "w2"]),
        tile=rng.choice(["1x1", "2x2", None]),
        location=loc,
        n_cells=1,
        recorded_at=f"2026-01-{1 + i % 28:02d}T00:00:00+00:00",
        software_version="0",
        pushed_at="2026-02-01T00:00:00.000+00:00",
        task={"tile": "2x2"} if i % 3 else None,
        purpose=rng.choice(["demonstration", "calibration", None]),
    )


def _write_json(store: ObjectStore, recs: list[DemoRecord]) -> None:
    for r in recs:
        put_json(store, r.meta_key, r.to_json())


QUERIES = [
    DemoQuery(),
    DemoQuery(tile="2x2"),
    DemoQuery(site="site-b", demonstrator="w1"),
    DemoQuery(near=(3.0, 1.5, 2.0), radius=0.8),
    DemoQuery(near=(3.0, 1.5, 2.0), radius=2.5, tile="1x1"),
    DemoQuery(demo_ids=("00000000000000000000000000000000000000000000000000000000000000", "1f")),
]


def test_a_query_on_the_index_equals_the_same_query_on_the_json(tmp_path: Path) -> None:
    store = LakeSpec("local", str(tmp_path / "lake"), None).open()
    rng = random.Random(0)
    recs = [_record(i, rng) for i in range(300)]
    _write_json(store, recs)
    # Half in the compacted generation, the rest in segments of various sizes.
    index.reindex(store, lambda: recs[:150])
    for a in range(150, 300, 40):
        index.append(store, recs[a : a + 40])
    truth = json_records(store)
    assert len(truth) == 300
    for q in QUERIES:
        want = query_demos(truth, q)
        assert want, q  # every query selects something
        got = query_demos(index.read_records(store, q), q)
        assert got == want, q
        assert list_demos(store, **_kw(q)) == want


def _kw(q: DemoQuery) -> dict[str, Any]:
    return {
        "tile": q.tile,
        "near": q.near,
        "radius": q.radius,
        "site": q.site,
        "demonstrator": q.demonstrator,
        "demo_ids": q.demo_ids,
    }


def _pusher(spec: LakeSpec, paths: list[str], q: Any) -> None:
    done, errors = push_bags(spec.open(), [Path(p) for p in paths], workers=4)
    q.put(([r.demo_id for _, r in done], errors))


def test_eight_concurrent_pushers_lose_and_duplicate_no_index_record(
    s3_endpoint: str, s3_bucket: str, tmp_path: Path
) -> None:
    spec = LakeSpec("s3", f"s3://{s3_bucket}/lake", s3_endpoint)
    paths = [write_ros1_bag(tmp_path / f"b{i}.bag", (2.0 + 0.05 * i, 1.5, 2.0), seed=i) for i in range(48)]
    # Eight pushers, each with 12 bags; every bag is pushed by two of them.
    jobs = [[str(p) for p in (paths[6 * k : 6 * k + 12])] for k in range(7)]
    jobs.append([str(p) for p in paths[42:48] + paths[0:6]])
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    procs = [ctx.Process(target=_pusher, args=(spec, job, q)) for job in jobs]
    for p in procs:
        p.start()
    results = [q.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=30)
        assert p.exitcode == 0
    assert all(not errors for _, errors in results)
    store = spec.open()
    ids = sorted(sha(p) for p in paths)
    got = [r.demo_id for r in index.read_records(store)]
    assert got == ids  # nothing lost, nothing twice
    assert [r.demo_id for r in json_records(store)] == ids
    index.compact(store)
    snap, _ = index.snapshot(store)
    assert not snap.uncovered
    assert index.demo_ids(store) == set(ids)
    assert deep_check(store).ok


def test_a_corrupt_index_segment_is_reported_answered_from_json_and_rebuilt(
    lake: LakeSpec, tmp_path: Path, caplog: Any
) -> None:
    store = lake.open()
    paths = [write_ros1_bag(tmp_path / f"c{i}.bag", (2.95, 1.5, 2.0), seed=50 + i) for i in range(4)]
    for p in paths:
        push_bag(store, p)
    snap = index.snapshot(store)[0]
    assert (snap.generation, len(snap.segments)) == (1, 3)  # the first push builds it, then one segment each
    segments = snap.segments
    lake.tamper(segments[1], b"not parquet")
    ids = sorted(sha(p) for p in paths)
    with caplog.at_level("WARNING"):
        recs = list_demos(store)
    assert [r.demo_id for r in recs] == ids  # never a short answer
    assert segments[1] in caplog.text and "corrupt" in caplog.text and "hil lake reindex" in caplog.text
    report = deep_check(store)
    assert [(f.problem, f.owner) for f in report.findings] == [("index", "index")]
    assert segments[1] in report.findings[0].detail
    from hil.cli import app

    env = {"AWS_ENDPOINT_URL": lake.endpoint} if lake.endpoint else {}
    r = CliRunner().invoke(app, ["lake", "reindex", "--lake", lake.url], env=env, catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert "reindexed 4 demos" in r.output
    caplog.clear()
    with caplog.at_level("WARNING"):
        assert [r.demo_id for r in list_demos(store)] == ids
    assert "reindex" not in caplog.text
    assert deep_check(store).ok


def test_a_demo_the_index_lacks_is_found_by_the_deep_check_and_repaired(
    lake: LakeSpec, tmp_path: Path
) -> None:
    store = lake.open()
    a = write_ros1_bag(tmp_path / "a.bag", seed=70)
    b = write_ros1_bag(tmp_path / "b.bag", seed=71)
    push_bag(store, a)
    push_bag(store, b, update_index=False)  # as a push killed between its metadata and its segment
    assert [r.demo_id for r in list_demos(store)] == [sha(a)]
    findings = deep_check(store).findings
    assert [(f.key, f.problem) for f in findings] == [(f"demos/{sha(b)}.json", "index")]
    out = repair(store, [])
    assert out.ok, out.to_json()
    assert sorted(r.demo_id for r in list_demos(store)) == sorted([sha(a), sha(b)])


def test_a_lake_written_before_the_index_gets_a_complete_one_on_its_next_push(
    lake: LakeSpec, tmp_path: Path, caplog: Any
) -> None:
    store = lake.open()
    old = [write_ros1_bag(tmp_path / f"o{i}.bag", seed=80 + i) for i in range(2)]
    for p in old:
        push_bag(store, p, update_index=False)
    with caplog.at_level("WARNING"):
        assert len(list_demos(store)) == 2  # answered from the JSON, with a warning
    assert "no catalog index" in caplog.text
    new = write_ros1_bag(tmp_path / "n.bag", seed=90)
    push_bag(store, new)
    assert index.demo_ids(store) == {sha(p) for p in [*old, new]}


@pytest.mark.parametrize("n", [1, 130])
def test_compaction_keeps_every_record_and_prunes_old_segments(tmp_path: Path, n: int) -> None:
    store = LakeSpec("local", str(tmp_path / "lake"), None).open()
    rng = random.Random(n)
    recs = [_record(i, rng) for i in range(n)]
    for r in recs:
        index.append(store, [r])
    for _ in range(4):
        index.compact(store)
    assert [r.demo_id for r in index.read_records(store)] == sorted(r.demo_id for r in recs)
    assert index.snapshot(store)[0].segments == ()  # covered segments pruned two generations on
