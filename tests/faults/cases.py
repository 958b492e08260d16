"""The fault corpus: bad inputs, misconfiguration, lake damage, S3 faults, interruptions, secrets.

Each :class:`Case` runs one real ``hil`` command in a fresh copy of the golden project
(:mod:`tests.faults.workspace`) and states what a user must see: the exit code, and for a failure
one ``error:`` line on stderr matching ``culprit`` (the file, key, field or URL, and the reason).
Every case also asserts no traceback anywhere, and that the good outputs named in ``protect`` have
the same bytes afterwards. ``check`` adds what "handled with nothing lost" means for that case.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from tests.faults.workspace import Result, Workspace

# Good outputs that no failing command may change.
PROTECT = ("data/lake", "data/models", "data/datasets", "data/calibration", "bags")
SECRET = "hil-secret-Zq81xV"  # set as the AWS secret key in every case: it must never be printed


@dataclass(frozen=True)
class Case:
    id: str
    category: str
    argv: tuple[str, ...]
    code: int
    culprit: str = ""  # regex one stderr "error:" line must match (for code != 0)
    setup: Callable[[Workspace], None] | None = None
    check: Callable[[Workspace, Result], None] | None = None
    env: dict[str, str | None] = field(default_factory=dict)
    protect: tuple[str, ...] = PROTECT
    s3: bool = False  # the case gets its own bucket with the golden bags pushed
    proxy: bool = False  # AWS_ENDPOINT_URL points at the fault proxy instead of moto
    faults: tuple[str, ...] = ()  # forced on the proxy's next requests, in order
    run: Callable[[Workspace], Result] | None = None  # instead of argv: a custom driver (signals)
    flow: bool = False  # runs Prefect flows (slower)


CASES: list[Case] = []


def case(*args: object, **kw: object) -> None:
    CASES.append(Case(*args, **kw))  # type: ignore[arg-type]


# ------------------------------------------------------------------------------ helpers for setups


def write(rel: str, data: bytes | str) -> Callable[[Workspace], None]:
    def go(ws: Workspace) -> None:
        p = ws.root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data if isinstance(data, bytes) else data.encode())

    return go


def first_local(ws: Workspace, suffix: str) -> Path:
    return ws.local_keys(suffix)[0]


def damage_local_bag(ws: Workspace) -> None:
    first_local(ws, ".bag").write_bytes(b"garbage, not the recorded bag")


def break_local_meta(ws: Workspace) -> None:
    first_local(ws, ".json").write_text("{not json")


def delete_local_bag(ws: Workspace) -> None:
    first_local(ws, ".bag").unlink()


def orphan_local(ws: Workspace) -> None:
    (ws.root / "data" / "lake" / "demos" / ("ab" * 32 + ".bag")).write_bytes(b"left by an interrupted push")


def swap_local_meta(ws: Workspace) -> None:
    metas = ws.local_keys(".json")
    metas[1].write_bytes(metas[0].read_bytes())


def damage_s3_bag(ws: Workspace) -> None:
    key = ws.s3_keys(".bag")[0]
    ws.s3_client().put_object(Bucket=ws.bucket, Key=key, Body=b"garbage")


def break_s3_meta(ws: Workspace) -> None:
    key = ws.s3_keys(".json")[0]
    ws.s3_client().put_object(Bucket=ws.bucket, Key=key, Body=b"{broken")


def knowledge_dir(ws: Workspace) -> Path:
    return ws.root / "data" / "lake" / "knowledge" / ws.model_id


def damage_knowledge(ws: Workspace) -> None:
    (knowledge_dir(ws) / "trajectories.csv").write_text("primitive,step\nx,0\n")


def drop_knowledge_manifest(ws: Workspace) -> None:
    (knowledge_dir(ws) / "MANIFEST.sha256").unlink()


def model(ws: Workspace) -> Path:
    return ws.root / "data" / "models" / "D1"


def reseal(ws: Workspace) -> None:
    """Rewrite the model's manifest over its edited files (a consistent but bad policy)."""
    from hil.skills.policy import write_manifest

    write_manifest(model(ws))


def edit_model(name: str, data: bytes | str, seal: bool = False) -> Callable[[Workspace], None]:
    def go(ws: Workspace) -> None:
        p = model(ws) / name
        p.write_bytes(data if isinstance(data, bytes) else data.encode())
        if seal:
            reseal(ws)

    return go


def policy_format(ws: Workspace) -> None:
    p = model(ws) / "policy.json"
    doc = json.loads(p.read_text())
    doc["format"] = "hil-policy/99"
    p.write_text(json.dumps(doc))
    reseal(ws)


def manifest_lists_missing(ws: Workspace) -> None:
    m = model(ws) / "MANIFEST.sha256"
    m.write_text(m.read_text() + "0" * 64 + "  extra.safetensors\n")


def truncate(src: str, dest: str, keep: float = 0.5) -> Callable[[Workspace], None]:
    def go(ws: Workspace) -> None:
        data = (ws.root / src).read_bytes()
        (ws.root / dest).write_bytes(data[: int(len(data) * keep)])

    return go


def string_only_bag(ws: Workspace) -> None:
    """A real ROS1 bag with one std_msgs/String topic and no pose stream."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    msg = ts.types["std_msgs/msg/String"](data="hello")
    with Writer(ws.root / "strings.bag") as w:
        conn = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        for i in range(5):
            w.write(conn, 1_000_000_000 + i, ts.serialize_ros1(msg, "std_msgs/msg/String"))


def corrupt_segments(ws: Workspace) -> None:
    (ws.root / "data" / "datasets" / "D1" / "segments.parquet").write_bytes(b"PAR1 not really")


def drop_columns(ws: Workspace) -> None:
    import pandas as pd

    p = ws.root / "data" / "datasets" / "D1" / "segments.parquet"
    pd.read_parquet(p).drop(columns=["primitive"]).to_parquet(p)


# ------------------------------------------------------------------------------ helpers for checks


def stdout_has(pattern: str) -> Callable[[Workspace, Result], None]:
    import re

    def go(ws: Workspace, r: Result) -> None:
        assert re.search(pattern, r.stdout), f"stdout lacks {pattern!r}: {r.stdout[-800:]}"

    return go


def all_of(*checks: Callable[[Workspace, Result], None]) -> Callable[[Workspace, Result], None]:
    def go(ws: Workspace, r: Result) -> None:
        for c in checks:
            c(ws, r)

    return go


def pulled(n: int, out: str = "out") -> Callable[[Workspace, Result], None]:
    def go(ws: Workspace, r: Result) -> None:
        got = (
            [p for p in (ws.root / out).iterdir() if not p.name.endswith(".json")]
            if (ws.root / out).is_dir()
            else []
        )
        assert len(got) == n, f"{len(got)} demos pulled, expected {n}"

    return go


def lake_sound(s3: bool = False) -> Callable[[Workspace, Result], None]:
    def go(ws: Workspace, r: Result) -> None:
        from hil.lake.integrity import deep_check
        from hil.lake.local import LocalStore
        from hil.lake.store import open_store

        store = (
            open_store(ws.s3_url, endpoint_url=ws.servers.s3) if s3 else LocalStore(ws.root / "data" / "lake")
        )
        rep = deep_check(store)
        assert rep.ok, [f.line() for f in rep.findings]
        assert rep.demos == 4, f"{rep.demos} demos in the lake, expected the 4 pushed"

    return go


def s3_demos(n: int) -> Callable[[Workspace, Result], None]:
    def go(ws: Workspace, r: Result) -> None:
        assert len(ws.s3_keys(".json")) == n, ws.s3_keys()

    return go


def no_dir(rel: str) -> Callable[[Workspace, Result], None]:
    def go(ws: Workspace, r: Result) -> None:
        assert not (ws.root / rel).exists(), f"{rel} was created"

    return go


def no_secret(ws: Workspace, r: Result) -> None:
    assert SECRET not in r.text and "SECRETPW" not in r.text, "a secret was printed"


# ================================================================================== the cases

# -- params: every bad params file or override exits 2 naming the file/field ------------------
P = ("lake", "ls")  # a fast command that loads params
case(
    "params-missing-file",
    "params",
    (*P, "--params", "missing.yaml"),
    2,
    r"missing\.yaml: no such params file",
)
case("params-train-missing-file", "params", ("train", "--params", "missing.yaml"), 2, r"missing\.yaml")
case("params-is-directory", "params", (*P, "--params", "data"), 2, r"data: is a directory")
case(
    "params-not-utf8",
    "params",
    (*P, "--params", "bad.yaml"),
    2,
    r"bad\.yaml: not UTF-8",
    write("bad.yaml", b"\xff\xfe\x00t"),
)
case(
    "params-invalid-yaml",
    "params",
    (*P, "--params", "bad.yaml"),
    2,
    r"bad\.yaml: not valid YAML",
    write("bad.yaml", "train: [1, 2\n"),
)
case(
    "params-top-level-list",
    "params",
    (*P, "--params", "bad.yaml"),
    2,
    r"bad\.yaml: top level must be a mapping",
    write("bad.yaml", "- a\n- b\n"),
)
case(
    "params-unknown-section",
    "params",
    (*P, "--params", "bad.yaml"),
    2,
    r"bad\.yaml: trian",
    write("bad.yaml", "trian: {epochs: 3}\n"),
)
case(
    "params-unknown-key",
    "params",
    (*P, "--params", "bad.yaml"),
    2,
    r"train\.epoch\b",
    write("bad.yaml", "train: {epoch: 3}\n"),
)
case(
    "params-section-not-mapping",
    "params",
    (*P, "--params", "bad.yaml"),
    2,
    r"bad\.yaml: train",
    write("bad.yaml", "train: 5\n"),
)
case(
    "params-binary",
    "params",
    (*P, "--params", "bad.yaml"),
    2,
    r"bad\.yaml",
    write("bad.yaml", os.urandom(64) + b"\x00\xff"),
)
case(
    "params-default-broken",
    "params",
    P,
    2,
    r"params\.yaml: not valid YAML",
    write("params.yaml", "lake: {url: [\n"),
)
case("set-wrong-type", "params", (*P, "--set", "train.epochs=abc"), 2, r"train\.epochs.*'abc'")
case("set-negative", "params", (*P, "--set", "train.epochs=-3"), 2, r"train\.epochs.*-3")
case("set-bad-tile", "params", (*P, "--set", "execute.tile=3x3"), 2, r"execute\.tile.*3x3")
case("set-no-equals", "params", (*P, "--set", "train.epochs"), 2, r"--set 'train\.epochs': must look like")
case("set-bad-yaml", "params", (*P, "--set", "x=[1"), 2, r"--set 'x=\[1': the value is not valid YAML")
case("set-empty-key", "params", (*P, "--set", "=3"), 2, r"--set '=3'")
case("set-not-a-section", "params", (*P, "--set", "train.epochs.x=1"), 2, r"train\.epochs: .*\{'x': 1\}")
case("set-undeclared-dataset", "params", (*P, "--set", "train.datasets=[D9]"), 2, r"train\.datasets.*D9")
case(
    "set-pool-undeclared",
    "params",
    (*P, "--set", "train.sequencer_pool=[DX]"),
    2,
    r"train\.sequencer_pool.*DX",
)
case(
    "set-vector-length",
    "params",
    (*P, "--set", "execute.locations.original=[1,2]"),
    2,
    r"execute\.locations\.original",
)
case("set-bool", "params", (*P, "--set", "calibrate.correction=maybe"), 2, r"calibrate\.correction.*maybe")
case(
    "set-unknown-set",
    "params",
    (*P, "--set", "assemble.datasets.D1.sets=[zz]"),
    2,
    r"assemble\.datasets\.D1\.sets.*zz",
)
case("dataset-undeclared-cli", "params", ("train", "--dataset", "D9"), 2, r"--dataset \['D9'\] not declared")
case("assemble-undeclared-cli", "params", ("assemble", "--dataset", "D7"), 2, r"D7")

# -- lake URLs: a directory path or s3://bucket/prefix; a misspelt scheme is never a directory ----
for i, (url, culprit) in enumerate(
    [
        ("s3//lake/hil", r"'s3//lake/hil' looks like a URL with a misspelt scheme"),
        ("S3://lake/hil", r"'S3://lake/hil'.*lower case"),
        ("s3:lake", r"'s3:lake'.*misspelt scheme"),
        ("s3:/lake/hil", r"'s3:/lake/hil'.*misspelt scheme"),
        ("https://127.0.0.1:9/hil", r"https://127\.0\.0\.1:9/hil.*AWS_ENDPOINT_URL"),
        ("gs://bucket/hil", r"'gs://bucket/hil'.*unsupported scheme 'gs'"),
        ("file://otherhost/lake", r"file://otherhost/lake.*must be local"),
        ("s3:///prefix", r"s3:///prefix.*needs a bucket"),
        ("s3://Bad_Bucket/x", r"'Bad_Bucket' is not an S3 bucket name"),
        ("params.yaml", r"params\.yaml is a file, not a directory"),
    ]
):
    case(f"lake-url-{i}", "lake-url", ("lake", "ls", "--lake", url), 2, culprit, check=no_dir("s3"))
case("lake-url-env", "lake-url", ("lake", "ls"), 2, r"'s3//x' looks like", env={"HIL_LAKE_URL": "s3//x"})
case("lake-url-param", "lake-url", ("lake", "ls", "--set", "lake.url=s3//x"), 2, r"'s3//x' looks like")
case(
    "lake-url-push-makes-no-dir",
    "lake-url",
    ("lake", "push", "bags/demo0.bag", "--lake", "s3//lake/hil"),
    2,
    r"s3//lake/hil",
    check=no_dir("s3"),
)
case(
    "lake-url-pull",
    "lake-url",
    ("lake", "pull", "--out", "o", "--lake", "s3:x"),
    2,
    r"'s3:x'",
    check=no_dir("o"),
)

# -- S3: endpoint down, missing bucket or credentials, 5xx, cut connections, stalls ------------
DOWN = {"AWS_ENDPOINT_URL": "http://127.0.0.1:9", "AWS_SECRET_ACCESS_KEY": SECRET}
case(
    "s3-down-ls",
    "s3",
    ("lake", "ls", "--lake", "s3://lake-down/hil"),
    1,
    r"s3://lake-down/hil: list .*Could not connect",
    env=DOWN,
    check=no_secret,
)
case(
    "s3-down-push",
    "s3",
    ("lake", "push", "bags/demo0.bag", "--lake", "s3://lake-down/hil"),
    1,
    r"s3://lake-down/hil.*Could not connect",
    env=DOWN,
    check=no_secret,
)
case(
    "s3-down-pull",
    "s3",
    ("lake", "pull", "--out", "o", "--lake", "s3://lake-down/hil"),
    1,
    r"s3://lake-down/hil",
    env=DOWN,
    check=no_dir("o"),
)
case(
    "s3-down-check",
    "s3",
    ("lake", "check", "--location", "2.95", "1.5", "2", "--tile", "2x2", "--lake", "s3://lake-down/hil"),
    1,
    r"s3://lake-down/hil",
    env=DOWN,
)
case(
    "s3-down-deep",
    "s3",
    ("lake", "check", "--deep", "--lake", "s3://lake-down/hil"),
    1,
    r"s3://lake-down/hil",
    env=DOWN,
)
case(
    "s3-down-repair",
    "s3",
    ("lake", "repair", "bags", "--lake", "s3://lake-down/hil"),
    1,
    r"s3://lake-down/hil",
    env=DOWN,
)
case(
    "s3-down-userinfo",
    "secrets",
    ("lake", "ls", "--lake", "s3://lake-down/hil"),
    1,
    r"s3://lake-down/hil",
    env={"AWS_ENDPOINT_URL": "http://user:SECRETPW@127.0.0.1:9"},
    check=no_secret,
)
case(
    "s3-down-ingest-flow",
    "s3",
    ("ingest", "--from-lake", "--lake", "s3://lake-down/hil"),
    1,
    r"s3://lake-down/hil",
    env=DOWN,
    flow=True,
    check=no_secret,
)
case(
    "s3-down-calibrate-publish",
    "s3",
    (
        "calibrate",
        "data/incoming/calibration/site-a.bag",
        "--site",
        "site-a",
        "--out",
        "cal.json",
        "--lake",
        "s3://lake-down/hil",
    ),
    1,
    r"s3://lake-down/hil",
    env=DOWN,
    flow=True,
)
case(
    "s3-down-train-push",
    "s3",
    ("train", "--no-track", "--lake", "s3://lake-down/hil"),
    1,
    r"s3://lake-down/hil.*Could not connect",
    env=DOWN,
    flow=True,
    check=no_secret,
)
case(
    "s3-down-assemble",
    "s3",
    ("assemble", "--lake", "s3://lake-down/hil"),
    1,
    r"s3://lake-down/hil",
    env=DOWN,
    flow=True,
)
case(
    "s3-no-bucket",
    "s3",
    ("lake", "ls", "--lake", "s3://no-such-bucket-x/hil"),
    1,
    r"s3://no-such-bucket-x/hil.*NoSuchBucket",
)
case(
    "s3-no-credentials",
    "s3",
    ("lake", "ls", "--lake", "s3://lake-x/hil"),
    1,
    r"s3://lake-x/hil: no AWS credentials",
    env={
        "AWS_ACCESS_KEY_ID": None,
        "AWS_SECRET_ACCESS_KEY": None,
        "HOME": "/nonexistent",
        "AWS_SHARED_CREDENTIALS_FILE": "/nonexistent",
        "AWS_CONFIG_FILE": "/nonexistent",
    },
)
case(
    "s3-503-persistent",
    "s3",
    ("lake", "ls"),
    1,
    r"s3://.*(503|SlowDown|reduce your request rate)",
    s3=True,
    proxy=True,
    faults=("http_503",) * 8,
)
case(
    "s3-500-persistent-push",
    "s3",
    ("lake", "push", "bags/demo0.bag"),
    1,
    r"s3://.*(500|InternalError|internal error)",
    s3=True,
    proxy=True,
    faults=("http_500",) * 12,
)
case(
    "s3-503-burst-retried",
    "s3",
    ("lake", "push", "bags/demo0.bag"),
    0,
    s3=True,
    proxy=True,
    faults=("http_503",) * 3,
    check=all_of(stdout_has("already in lake"), s3_demos(4)),
)
case(
    "s3-reset-before-retried",
    "s3",
    ("lake", "ls"),
    0,
    s3=True,
    proxy=True,
    faults=("reset_before", "reset_before"),
    check=stdout_has("4 demos in"),
)
case(
    "s3-reset-after-put",
    "s3",
    ("lake", "push", "new/demo.bag"),
    0,
    s3=True,
    proxy=True,
    faults=("pass", "reset_after"),
    setup=lambda ws: _new_bag(ws),
    check=all_of(stdout_has("1 pushed"), s3_demos(5)),
)
case(
    "s3-reset-after-meta",
    "s3",
    ("lake", "push", "new/demo.bag"),
    0,
    s3=True,
    proxy=True,
    faults=("pass", "pass", "reset_after"),
    setup=lambda ws: _new_bag(ws),
    check=all_of(stdout_has("1 pushed"), s3_demos(5)),
)
case(
    "s3-stall-timeout",
    "s3",
    ("lake", "ls", "--set", "lake.timeout_s=1", "--set", "lake.retries=0"),
    1,
    r"s3://.*(timed out|Read timeout)",
    s3=True,
    proxy=True,
    faults=("stall",),
)
case(
    "s3-stall-retried",
    "s3",
    ("lake", "ls", "--set", "lake.timeout_s=1"),
    0,
    s3=True,
    proxy=True,
    faults=("stall",),
    check=stdout_has("4 demos in"),
)
case(
    "s3-pull-through-faults",
    "s3",
    ("lake", "pull", "--out", "out"),
    0,
    s3=True,
    proxy=True,
    faults=("pass", "http_503", "pass", "reset_before", "pass", "reset_after"),
    check=pulled(4),
)


def _new_bag(ws: Workspace) -> None:
    from hil.capture.bags import write_demo_bag
    from hil.capture.demonstrator import simulate_demo
    from hil.task import Task

    write_demo_bag(simulate_demo(Task((3.5, 1.5, 2.0), "2x2"), 77), ws.root / "new" / "demo.bag", "ros1")


# -- lake integrity: damage found, refused, repaired -----------------------------------------
LAKE = ("data/models", "data/datasets", "data/calibration", "bags")  # the lake itself is the target
case(
    "lake-damaged-bag-pull",
    "lake",
    ("lake", "pull", "--out", "out"),
    1,
    r"demos/[0-9a-f]{64}\.bag' is corrupt: sha256",
    damage_local_bag,
    pulled(3),
    protect=LAKE,
)
case(
    "lake-damaged-bag-repush",
    "lake",
    ("lake", "push", "bags/demo0.bag", "bags/demo1.bag", "bags/demo2.bag", "bags/demo_ros2"),
    0,
    setup=damage_local_bag,
    check=all_of(stdout_has(r"repaired: demos/"), lake_sound()),
    protect=LAKE,
)
case(
    "lake-damaged-bag-deep",
    "lake",
    ("lake", "check", "--deep"),
    1,
    r"",
    damage_local_bag,
    check=lambda ws, r: _stderr_has(r, r"damaged: demos/[0-9a-f]{64}\.bag"),
    protect=LAKE,
)
case(
    "lake-broken-meta-ls",
    "lake",
    ("lake", "ls"),
    0,
    setup=break_local_meta,
    check=stdout_has("4 demos in"),  # the catalog index still lists it; `check --deep` reports it
    protect=LAKE,
)
case(
    "lake-broken-meta-deep",
    "lake",
    ("lake", "check", "--deep"),
    1,
    setup=break_local_meta,
    check=lambda ws, r: _stderr_has(r, r"invalid-metadata: demos/[0-9a-f]{64}\.json"),
    protect=LAKE,
)
case(
    "lake-broken-meta-repush",
    "lake",
    ("lake", "push", "bags/demo0.bag", "bags/demo1.bag", "bags/demo2.bag", "bags/demo_ros2"),
    0,
    setup=break_local_meta,
    check=lake_sound(),
    protect=LAKE,
)
case(
    "lake-missing-bag-pull",
    "lake",
    ("lake", "pull", "--out", "out"),
    1,
    r"no object 'demos/[0-9a-f]{64}\.bag'",
    delete_local_bag,
    pulled(3),
    protect=LAKE,
)
case(
    "lake-missing-bag-deep",
    "lake",
    ("lake", "check", "--deep"),
    1,
    setup=delete_local_bag,
    check=lambda ws, r: _stderr_has(r, r"missing: demos/[0-9a-f]{64}\.bag"),
    protect=LAKE,
)
case(
    "lake-orphan-deep",
    "lake",
    ("lake", "check", "--deep"),
    1,
    setup=orphan_local,
    check=lambda ws, r: _stderr_has(r, r"orphan: demos/(ab){32}\.bag"),
    protect=LAKE,
)
case(
    "lake-swapped-meta-deep",
    "lake",
    ("lake", "check", "--deep"),
    1,
    setup=swap_local_meta,
    check=lambda ws, r: _stderr_has(r, r"invalid-metadata: .*describes demo"),
    protect=LAKE,
)
case(
    "lake-repair-all",
    "lake",
    ("lake", "repair"),
    0,
    setup=lambda ws: (
        damage_local_bag(ws),
        break_local_meta(ws),
        damage_knowledge(ws),
        _copy_bags_to_incoming(ws),
    ),
    check=all_of(stdout_has("repaired: "), lake_sound()),
    protect=LAKE,
)
case(
    "lake-repair-no-copy",
    "lake",
    ("lake", "repair", "data/datasets"),
    1,
    r"",
    damage_local_bag,
    check=lambda ws, r: _stderr_has(r, r"not repaired \(no local copy\): damaged: demos/"),
    protect=LAKE,
)
case(
    "lake-repair-missing-source",
    "lake",
    ("lake", "repair", "nowhere"),
    2,
    r"no such local copies \['nowhere'\]",
)
case(
    "lake-knowledge-damaged-deep",
    "lake",
    ("lake", "check", "--deep"),
    1,
    setup=damage_knowledge,
    check=lambda ws, r: _stderr_has(r, r"damaged: knowledge/d1-[0-9a-f]{16}/trajectories\.csv"),
    protect=LAKE,
)
case(
    "lake-knowledge-incomplete-deep",
    "lake",
    ("lake", "check", "--deep"),
    1,
    setup=drop_knowledge_manifest,
    check=lambda ws, r: _stderr_has(r, r"incomplete: knowledge/d1-[0-9a-f]{16}/"),
    protect=LAKE,
)
case(
    "lake-knowledge-repair",
    "lake",
    ("lake", "repair", "data/models"),
    0,
    setup=damage_knowledge,
    check=all_of(stdout_has(r"repaired: knowledge/"), lake_sound()),
    protect=LAKE,
)
case(
    "lake-s3-damaged-pull",
    "lake",
    ("lake", "pull", "--out", "out"),
    1,
    r"s3://.*demos/[0-9a-f]{64}\.bag' is corrupt",
    damage_s3_bag,
    pulled(3),
    s3=True,
)
case(
    "lake-s3-damaged-repush",
    "lake",
    ("lake", "push", "bags/demo0.bag", "bags/demo1.bag", "bags/demo2.bag", "bags/demo_ros2"),
    0,
    setup=damage_s3_bag,
    check=all_of(stdout_has("repaired: demos/"), lake_sound(s3=True)),
    s3=True,
)
case(
    "lake-s3-broken-meta-repair",
    "lake",
    ("lake", "repair", "bags"),
    0,
    setup=break_s3_meta,
    check=lake_sound(s3=True),
    s3=True,
)
case(
    "lake-s3-deep-json",
    "lake",
    ("lake", "check", "--deep", "--json"),
    1,
    setup=damage_s3_bag,
    check=lambda ws, r: _json_findings(r, 1),
    s3=True,
)


def _stderr_has(r: Result, pattern: str) -> None:
    import re

    assert re.search(pattern, r.stderr), f"stderr lacks {pattern!r}: {r.stderr[-800:]}"


def _json_findings(r: Result, n: int) -> None:
    doc = json.loads(r.stdout)
    assert len(doc["findings"]) == n and doc["ok"] is False, doc


def _copy_bags_to_incoming(ws: Workspace) -> None:
    shutil.copytree(ws.root / "bags", ws.root / "data" / "incoming" / "d1")


# -- ingest: every bad file is named; good files are still written ----------------------------
ING = ("ingest", "--out", "ing")
case("ingest-nonexistent", "ingest", (*ING, "nope.bag"), 1, r"nope\.bag: no such file", check=no_dir("ing"))
case(
    "ingest-empty-file",
    "ingest",
    (*ING, "empty.bag"),
    1,
    r"empty\.bag",
    write("empty.bag", b""),
    no_dir("ing"),
)
case(
    "ingest-garbage",
    "ingest",
    (*ING, "junk.bag"),
    1,
    r"junk\.bag",
    write("junk.bag", os.urandom(4096)),
    no_dir("ing"),
)
case(
    "ingest-truncated-ros1",
    "ingest",
    (*ING, "half.bag"),
    1,
    r"half\.bag",
    truncate("bags/demo0.bag", "half.bag"),
    no_dir("ing"),
)
case(
    "ingest-ros2-no-metadata",
    "ingest",
    (*ING, "bagdir"),
    1,
    r"bagdir",
    write("bagdir/data.db3", b"SQLite format 3\x00 but not really"),
    no_dir("ing"),
)
case(
    "ingest-mcap-garbage",
    "ingest",
    (*ING, "x.mcap"),
    1,
    r"x\.mcap",
    write("x.mcap", b"\x89MCAP0\r\n" + os.urandom(100)),
    no_dir("ing"),
)
case(
    "ingest-no-pose-stream",
    "ingest",
    (*ING, "strings.bag"),
    1,
    r"strings\.bag.*(pose|topic)",
    string_only_bag,
    no_dir("ing"),
)
case(
    "ingest-missing-topic",
    "ingest",
    (*ING, "bags/demo0.bag", "--topic", "/nope"),
    1,
    r"demo0\.bag.*/nope",
    check=no_dir("ing"),
)
case(
    "ingest-bad-field",
    "ingest",
    (*ING, "bags/demo0.bag", "--field", "pose.nothing"),
    1,
    r"demo0\.bag.*pose\.nothing",
    check=no_dir("ing"),
)
case("ingest-out-is-file", "ingest", ("ingest", "bags/demo0.bag", "--out", "params.yaml"), 1, r"params\.yaml")
case(
    "ingest-out-under-file",
    "ingest",
    ("ingest", "bags/demo0.bag", "--out", "params.yaml/sub"),
    1,
    r"params\.yaml",
)
case(
    "ingest-out-too-long",
    "ingest",
    ("ingest", "bags/demo0.bag", "--out", "x" * 300),
    1,
    r"(File name too long|x{20})",
)
case(
    "ingest-mixed",
    "ingest",
    (*ING, "bags/demo0.bag", "junk.bag", "bags/demo1.bag"),
    1,
    r"junk\.bag",
    write("junk.bag", b"not a bag"),
    lambda ws, r: _ingested(ws, 2),
)
case("ingest-no-args", "ingest", ("ingest",), 2, r"give BAG paths, or --from-lake")
case(
    "ingest-lake-damaged-flow",
    "ingest",
    ("ingest", "--from-lake", "--out", "ing"),
    1,
    r"demos/[0-9a-f]{64}\.bag' is corrupt",
    damage_local_bag,
    no_dir("ing/trajectories.parquet"),
    protect=LAKE,
    flow=True,
)


def _ingested(ws: Workspace, n: int) -> None:
    import pandas as pd

    demos = pd.read_parquet(ws.root / "ing" / "demos.parquet")
    assert len(demos) == n, f"{len(demos)} demos ingested, expected {n}"


# -- models and execution: a missing or unloadable model is named, never replaced ---------------
EX = ("execute", "--location", "2.95", "1.5", "2.0", "--trials", "1", "--out", "ev")
case(
    "execute-model-missing",
    "models",
    (*EX, "--model", "does/not/exist"),
    2,
    r"does/not/exist",
    check=no_dir("ev"),
)
case(
    "execute-model-is-file", "models", (*EX, "--model", "params.yaml"), 2, r"params\.yaml", check=no_dir("ev")
)
case(
    "execute-no-manifest",
    "models",
    (*EX, "--model", "data/models/D1"),
    1,
    r"MANIFEST\.sha256",
    lambda ws: (model(ws) / "MANIFEST.sha256").unlink(),
    no_dir("ev"),
    protect=("data/lake", "bags"),
    flow=True,
)
case(
    "execute-tampered-weights",
    "models",
    (*EX, "--model", "data/models/D1"),
    1,
    r"policy\.safetensors: sha256 .* does not match the manifest",
    edit_model("policy.safetensors", b"\x00" * 64),
    no_dir("ev"),
    protect=("data/lake", "bags"),
    flow=True,
)
case(
    "execute-policy-json",
    "models",
    (*EX, "--model", "data/models/D1"),
    1,
    r"policy\.json: not valid JSON",
    edit_model("policy.json", "{oops", seal=True),
    no_dir("ev"),
    protect=("data/lake", "bags"),
    flow=True,
)
case(
    "execute-pickle",
    "models",
    (*EX, "--model", "data/models/D1"),
    1,
    r"pickle",
    lambda ws: (model(ws) / "extra.pkl").write_bytes(b"\x80\x04K\x01."),
    no_dir("ev"),
    protect=("data/lake", "bags"),
    flow=True,
)
case(
    "execute-manifest-lists-missing",
    "models",
    (*EX, "--model", "data/models/D1"),
    1,
    r"extra\.safetensors: listed in the manifest but missing",
    manifest_lists_missing,
    no_dir("ev"),
    protect=("data/lake", "bags"),
    flow=True,
)
case(
    "execute-format",
    "models",
    (*EX, "--model", "data/models/D1"),
    1,
    r"format 'hil-policy/99'",
    policy_format,
    no_dir("ev"),
    protect=("data/lake", "bags"),
    flow=True,
)
case(
    "execute-bad-tile",
    "models",
    (*EX, "--model", "data/models/D1", "--tile", "3x3"),
    2,
    r"--tile.*3x3",
    check=no_dir("ev"),
)
case(
    "execute-demo-missing",
    "models",
    (*EX, "--replay", "nope.bag"),
    1,
    r"nope\.bag",
    check=no_dir("ev"),
    flow=True,
)
case(
    "execute-stage-no-model",
    "models",
    ("execute", "--models", "empty"),
    1,
    r"empty/D1",
    lambda ws: (ws.root / "empty").mkdir(),
    flow=True,
)
case(
    "execute-out-missing",
    "models",
    ("execute", "--location", "2.95", "1.5", "2.0", "--model", "data/models/D1"),
    2,
    r"--out is required",
)
case(
    "train-dataset-missing",
    "models",
    ("train", "--no-track", "--no-push", "--datasets", "nowhere"),
    1,
    r"nowhere/D1/segments\.parquet: missing dataset file",
    flow=True,
)
case(
    "train-corrupt-segments",
    "models",
    ("train", "--no-track", "--no-push"),
    1,
    r"segments\.parquet",
    corrupt_segments,
    protect=("data/lake", "data/models", "bags"),
    flow=True,
)
case(
    "train-missing-columns",
    "models",
    ("train", "--no-track", "--no-push"),
    1,
    r"segments\.parquet: missing columns \['primitive'\]",
    drop_columns,
    protect=("data/lake", "data/models", "bags"),
    flow=True,
)
case(
    "train-out-is-file",
    "models",
    ("train", "--no-track", "--no-push", "--out", "params.yaml"),
    1,
    r"params\.yaml",
    flow=True,
)

# -- calibration ------------------------------------------------------------------------------
case(
    "calibrate-missing-bag",
    "calibrate",
    ("calibrate", "nope.bag", "--no-lake"),
    1,
    r"nope\.bag: no such calibration bag",
)
case(
    "calibrate-garbage-bag",
    "calibrate",
    ("calibrate", "junk.bag", "--site", "site-a", "--no-lake", "--out", "c.json"),
    1,
    r"junk\.bag",
    write("junk.bag", b"junk"),
    no_dir("c.json"),
    flow=True,
)
case(
    "calibrate-demo-not-calibration",
    "calibrate",
    ("calibrate", "bags/demo0.bag", "--site", "site-a", "--no-lake", "--out", "c.json"),
    1,
    r"demo0\.bag",
    check=no_dir("c.json"),
    flow=True,
)
case(
    "calibrate-site-without-bags",
    "calibrate",
    ("calibrate", "--site", "site-a", "--no-lake"),
    1,
    r"--site / --location describe given calibration bags",
)
case(
    "assemble-calibration-corrupt",
    "calibrate",
    ("assemble",),
    1,
    r"site-a\.json",
    write("data/calibration/site-a.json", "{broken"),
    protect=("data/lake", "data/models", "data/datasets", "bags"),
    flow=True,
)

# -- outputs that cannot be written --------------------------------------------------------------
SIM = ("demo", "simulate", "--location", "2.95", "1.5", "2.0", "--count", "1")
case("simulate-out-is-file", "outputs", (*SIM, "--out", "params.yaml"), 1, r"params\.yaml")
case("simulate-out-too-long", "outputs", (*SIM, "--out", "y" * 300), 1, r"(File name too long|y{20})")
case("pull-out-is-file", "outputs", ("lake", "pull", "--out", "params.yaml"), 1, r"params\.yaml")
case(
    "execute-out-is-file",
    "outputs",
    (*EX[:-1], "params.yaml", "--model", "data/models/D1"),
    1,
    r"params\.yaml",
    flow=True,
)
case("report-out-is-file", "outputs", ("report", "--out", "params.yaml"), 1, r"params\.yaml")

# -- the simulated training environment ----------------------------------------------------------
case(
    "simulate-count-zero",
    "demo",
    ("demo", "simulate", "--location", "2.95", "1.5", "2.0", "--count", "0", "--out", "o"),
    1,
    r"count",
    check=no_dir("o"),
)
case("simulate-bad-tile", "demo", (*SIM, "--tile", "3x3", "--out", "o"), 1, r"3x3", check=no_dir("o"))
case(
    "simulate-bad-format",
    "demo",
    (*SIM, "--format", "hdf5", "--out", "o"),
    1,
    r"--format.*hdf5",
    check=no_dir("o"),
)
case(
    "simulate-short-location",
    "demo",
    ("demo", "simulate", "--location", "2.95", "--out", "o"),
    2,
    r"--location",
    check=no_dir("o"),
)
case("simulate-poor-share", "demo", (*SIM, "--poor-share", "2", "--out", "o"), 1, r"poor", check=no_dir("o"))
case(
    "calibration-readings",
    "demo",
    ("demo", "calibration", "--readings", "2", "--out", "o"),
    1,
    r"readings",
    check=no_dir("o"),
)


# -- interruption: Ctrl-C and SIGTERM stop within 5 s, one line, code 130/143, outputs intact ------
def _children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (Linux ``/proc``)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _interrupt(sig: int, group: bool) -> Callable[[Workspace], Result]:
    """Start a long ``hil train``; once its held-out worker process runs (training is under way),
    signal it (the process, or its whole process group as a terminal's Ctrl-C does)."""

    def go(ws: Workspace) -> Result:
        argv = ["train", "--no-track", "--set", "train.epochs=3000", "--set", "runtime.workers=2"]
        proc = ws.start(argv, env={"PREFECT_API_URL": None})
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            # The temporary server (its own session, under hil.childguard) and the training worker.
            if any("multiprocessing" in _cmdline(c) for c in _children(proc.pid)):
                break
            time.sleep(0.2)
        time.sleep(1.0)
        t0 = time.monotonic()
        (os.killpg if group else os.kill)(proc.pid, sig)
        out, err = proc.communicate(timeout=60)
        return Result(proc.returncode, out, err, time.monotonic() - t0)

    return go


def _pids() -> list[int]:
    return [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()]


def _environ(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/environ").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _fast(limit: float) -> Callable[[Workspace, Result], None]:
    def go(ws: Workspace, r: Result) -> None:
        assert r.seconds <= limit, f"took {r.seconds:.1f} s to stop"
        lines = [ln for ln in r.stderr.splitlines() if ln.startswith("interrupted (")]
        assert len(lines) == 1, r.stderr[-1500:]
        left = [p.name for p in (ws.root / "data" / "models").iterdir() if p.name != "D1"]
        assert not left, f"partial outputs left: {left}"
        time.sleep(1.0)  # the temporary Prefect server is stopped, not left to its own guard
        servers = [pid for pid in _pids() if "uvicorn" in _cmdline(pid) and str(ws.root) in _environ(pid)]
        assert not servers, f"the temporary Prefect server is still running: {servers}"

    return go


def _killed_then_rerun(ws: Workspace) -> Result:
    proc = ws.start(
        ["train", "--no-track", "--no-push", "--set", "train.epochs=3000"], env={"PREFECT_API_URL": None}
    )
    time.sleep(14)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=30)
    return ws.run(["train", "--no-track", "--no-push"])


def _rerun_same(ws: Workspace, r: Result) -> None:
    from tests.faults.workspace import tree_hashes

    assert tree_hashes(ws.root, "data/models") == _golden_models(ws), "the rerun did not give the same policy"


def _golden_models(ws: Workspace) -> dict[str, str]:
    from tests.faults.workspace import tree_hashes

    return tree_hashes(Path(ws.env["HIL_GOLDEN"]), "data/models")


case(
    "interrupt-sigint",
    "interrupt",
    (),
    130,
    run=_interrupt(signal.SIGINT, False),
    check=_fast(5.0),
    flow=True,
)
case(
    "interrupt-sigint-group",
    "interrupt",
    (),
    130,
    run=_interrupt(signal.SIGINT, True),
    check=_fast(5.0),
    flow=True,
)
case(
    "interrupt-sigterm",
    "interrupt",
    (),
    143,
    run=_interrupt(signal.SIGTERM, False),
    check=_fast(5.0),
    flow=True,
)
case(
    "interrupt-sigkill-then-rerun",
    "interrupt",
    (),
    0,
    run=_killed_then_rerun,
    check=_rerun_same,
    protect=("data/lake", "data/datasets", "bags"),
    flow=True,
)


# -- reruns: a stage re-run with the same inputs succeeds with the same bytes ---------------------
def _train_twice(ws: Workspace) -> Result:
    first = ws.run(["train", "--no-track"])
    assert first.code == 0, first.stderr[-2000:]
    once = _golden_models(ws)
    second = ws.run(["train", "--no-track"])
    from tests.faults.workspace import tree_hashes

    assert tree_hashes(ws.root, "data/models") == once, "the second run wrote other policy bytes"
    return second


def _repush_then_pull(ws: Workspace) -> Result:
    push = ws.run(["lake", "push", "bags/demo0.bag", "bags/demo1.bag", "bags/demo2.bag", "bags/demo_ros2"])
    assert push.code == 0 and "repaired: demos/" in push.stdout, push.stdout + push.stderr
    pull = ws.run(["lake", "pull", "--out", "out"])
    return Result(
        pull.code, push.stdout + pull.stdout, push.stderr + pull.stderr, push.seconds + pull.seconds
    )


case(
    "rerun-train-same-bytes",
    "rerun",
    (),
    0,
    run=_train_twice,
    check=_rerun_same,
    protect=("data/lake", "data/datasets", "bags"),
    flow=True,
)
case(
    "lake-s3-repush-then-pull",
    "lake",
    (),
    0,
    setup=damage_s3_bag,
    run=_repush_then_pull,
    check=all_of(pulled(4), lake_sound(s3=True)),
    s3=True,
)


# -- building model: a bad model, id or tag is one line naming the file or tag; nothing runs ---------
def _sample_ifc(ws: Workspace) -> None:
    from hil.bim import sample_model

    shutil.copy(sample_model(), ws.root / "ceiling.ifc")


def _truncated_ifc(ws: Workspace) -> None:
    _sample_ifc(ws)
    truncate("ceiling.ifc", "ceiling.ifc", 0.3)(ws)


def _ifc_with_cell_twice(ws: Workspace) -> None:
    _sample_ifc(ws)
    p = ws.root / "ceiling.ifc"
    p.write_text(p.read_text().replace("'C-07'", "'C-06'"))


def _ifc_without_quantities(ws: Workspace) -> None:
    _sample_ifc(ws)
    p = ws.root / "ceiling.ifc"
    p.write_text(p.read_text().replace("'Qto_CoveringBaseQuantities'", "'Qto_Other'"))


T = ("task", "--ifc", "ceiling.ifc")
case(
    "bim-not-ifc",
    "bim",
    (*T, "--cell", "C-06"),
    1,
    r"ceiling\.ifc: not a readable IFC file",
    write("ceiling.ifc", "not a building model"),
    check=no_dir("data/tasks"),
)
case(
    "bim-truncated",
    "bim",
    (*T, "--cell", "C-06"),
    1,
    r"ceiling\.ifc: not a readable IFC file",
    _truncated_ifc,
    check=no_dir("data/tasks"),
)
case(
    "bim-missing-file",
    "bim",
    (*T, "--cell", "C-06"),
    1,
    r"ceiling\.ifc: no such file",
    check=no_dir("data/tasks"),
)
case(
    "bim-unknown-cell",
    "bim",
    (*T, "--cell", "C-99"),
    1,
    r"ceiling\.ifc: no cell 'C-99' \(cells C-01, C-02, C-03, \.\.\., C-12",
    _sample_ifc,
    check=no_dir("data/tasks"),
)
case(
    "bim-unknown-tag",
    "bim",
    (*T, "--tag", "99"),
    1,
    r"ceiling\.ifc: no cell has tag 99",
    _sample_ifc,
    check=no_dir("data/tasks"),
)
case(
    "bim-covered-cell",
    "bim",
    (*T, "--cell", "C-02"),
    1,
    r"cell C-02 is already covered .*open cells: C-05",
    _sample_ifc,
    check=no_dir("data/tasks"),
)
case(
    "bim-cell-twice",
    "bim",
    (*T, "--cell", "C-06"),
    1,
    r"ceiling\.ifc: cell ids \['C-06'\] are given to more than one cell",
    _ifc_with_cell_twice,
    check=no_dir("data/tasks"),
)
case(
    "bim-no-dimensions",
    "bim",
    (*T, "--cell", "C-06"),
    1,
    r"ceiling\.ifc: covering .*\(tile C-01\): missing or bad property 'Width'",
    _ifc_without_quantities,
    check=no_dir("data/tasks"),
)
case(
    "bim-location-disagrees",
    "bim",
    (*T, "--cell", "C-06", "--location", "2.9", "1.5", "2.0"),
    1,
    r"--location .* is 50\.0 mm from cell C-06 of ceiling\.ifc",
    _sample_ifc,
    check=no_dir("data/tasks"),
)
case(
    "bim-tag-out-of-view",
    "bim",
    (*T, "--cell", "C-06", "--set", "execute.site_offset_m=[3.0,3.0,0.0]"),
    1,
    r"cell C-06: tag 6 is not visible from any of the \d+ camera positions the arm reaches",
    _sample_ifc,
    check=no_dir("data/tasks"),
)


# -- export: what cannot be exported is named; nothing is written ---------------------------------
E = ("export", "trajectory")


def _run_with_damaged_trajectories(ws: Workspace) -> None:
    write("run/execution.json", json.dumps({"task": {}, "records": [{"trial": 0, "success": True}]}))(ws)
    write("run/trajectories.parquet", b"PAR1 cut short")(ws)


case(
    "export-no-run",
    "export",
    (*E, "nowhere", "--format", "csv", "--out", "t.csv"),
    1,
    r"nowhere/execution\.json: no such file \(give the --out directory of a `hil execute` run\)",
    check=no_dir("t.csv"),
)
case(
    "export-run-without-joints",
    "export",
    (*E, "run", "--format", "ros1", "--out", "t.bag"),
    1,
    r"run/trajectories\.parquet: no such file",
    write("run/execution.json", json.dumps({"task": {}, "records": [{"trial": 0, "success": True}]})),
    check=no_dir("t.bag"),
)
case(
    "export-bad-execution-json",
    "export",
    (*E, "run", "--format", "csv", "--out", "t.csv"),
    1,
    r"run/execution\.json: not an execution record",
    write("run/execution.json", "{not json"),
    check=no_dir("t.csv"),
)
case(
    "export-damaged-trajectories",
    "export",
    (*E, "run", "--format", "csv", "--out", "t.csv"),
    1,
    r"run/trajectories\.parquet: not a trajectories table",
    _run_with_damaged_trajectories,
    check=no_dir("t.csv"),
)
case(
    "view-no-run",
    "export",
    ("view", "nowhere", "--no-open"),
    1,
    r"nowhere/execution\.json: no such file \(give the --out directory of a `hil execute` run\)",
)
case(
    "export-unknown-format",
    "export",
    (*E, "run", "--format", "xml", "--out", "t.xml"),
    2,
    r"--format must be one of \['ros1', 'ros2', 'csv'\], got 'xml'",
)


# -- export dataset: an unknown dataset, a damaged one, an --out in use: named; nothing is written --
D = ("export", "dataset")


def _drop_segments(ws: Workspace) -> None:
    (ws.root / "data" / "datasets" / "D1" / "segments.parquet").unlink()


case(
    "export-dataset-unknown",
    "export",
    (*D, "D9", "--format", "lerobot", "--out", "d9"),
    1,
    r"data/datasets/D9: no such dataset \(datasets in \S*data/datasets: D1\)",
    check=no_dir("d9"),
)
case(
    "export-dataset-out-not-empty",
    "export",
    (*D, "D1", "--format", "lerobot", "--out", "mine"),
    1,
    r"mine: exists and is not empty \(give a new --out, or remove it first\)",
    write("mine/notes.txt", "not an export: keep me"),
    protect=(*PROTECT, "mine"),
)
case(
    "export-dataset-damaged",
    "export",
    (*D, "D1", "--format", "robomimic", "--out", "d1.hdf5"),
    1,
    r"data/datasets/D1/segments\.parquet: missing dataset file \(run `hil assemble` first\)",
    _drop_segments,
    check=no_dir("d1.hdf5"),
)
