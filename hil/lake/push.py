"""Pushing demonstration bags to the lake: bag objects first, metadata last, verified and repaired.

A push is idempotent: the demo id is the bag's content hash, and a demo already in the lake is not
written again; what it stores is verified against the local bag instead, and damaged or missing
objects are uploaded again (:func:`hil.lake.integrity.ensure_object`). A failed push deletes the
objects it created, so nothing becomes visible (a demo is listed once its metadata exists).

After the metadata, the catalog index (:mod:`hil.lake.index`) gets a new segment with the pushed
records: one per :func:`push_bag` call, one per chunk of :func:`push_bags`. A re-push of a demo that
the index lacks (a push killed between its metadata and its segment) adds it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import hil
from hil.io import sha256_file
from hil.lake.records import DEMO_PREFIX, DemoFile, DemoRecord, meta_key
from hil.lake.store import LakeError, ObjectStore, validate_key

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PushResult:
    """Outcome of :func:`push_bag`: ``created`` is False when the demo was already in the lake;
    ``repaired`` names the objects it found damaged (or missing) and uploaded again."""

    demo_id: str
    created: bool
    keys: tuple[str, ...] = field(default_factory=tuple)
    repaired: tuple[str, ...] = field(default_factory=tuple)  # keys re-uploaded because damaged or missing
    record: DemoRecord | None = None  # the demo's metadata as stored


def _bag_objects(bag: Path, kind: str, demo_id: str) -> tuple[str, list[tuple[str, str, Path]]]:
    """Layout and ``(key, path inside bag, local file)`` triples for a bag file or ROS2 directory."""
    if bag.is_dir():
        files = sorted(
            (p for p in bag.rglob("*") if p.is_file()), key=lambda p: p.relative_to(bag).as_posix()
        )
        if not files:
            raise ValueError(f"{bag}: bag directory holds no files")
        objs = []
        for p in files:
            rel = p.relative_to(bag).as_posix()
            key = f"{DEMO_PREFIX}{demo_id}/{rel}"
            try:
                validate_key(key)
            except ValueError:
                raise ValueError(f"{bag}: file name {rel!r} cannot be stored in the lake") from None
            objs.append((key, rel, p))
        return "dir", objs
    suffix = (
        ".bag" if kind == "ros1" else (bag.suffix.lower() if bag.suffix.lower() in (".mcap", ".db3") else "")
    )
    if kind != "ros1" and not suffix:
        # A bare ROS2 storage file: keep its format visible in the key (readers choose by suffix).
        from hil.ingest import storage_of

        suffix = ".mcap" if storage_of(bag) == "mcap" else ".db3"
    return "file", [(f"{DEMO_PREFIX}{demo_id}{suffix}", "", bag)]


def _ros1_start_ns(bag: Path) -> int | None:
    """Earliest message stamp (ns) of a ROS1 bag from its chunk-info records alone.

    rosbags' reader also loads every per-message index entry (0.4 s for a 20 MB bag); the chunk
    infos at ``index_pos`` already carry each chunk's start time.
    """
    from rosbags.rosbag1.reader import Header, RecordType, read_uint32

    with open(bag, "rb") as f:
        if f.readline() != b"#ROSBAG V2.0\n":
            return None
        head = Header.read(f, RecordType.BAGHEADER)
        index_pos, n_conn, n_chunks = (
            head.get_uint64("index_pos"),
            head.get_uint32("conn_count"),
            head.get_uint32("chunk_count"),
        )
        if index_pos == 0 or n_chunks == 0:
            return None
        f.seek(index_pos)
        for _ in range(n_conn):
            Header.read(f, RecordType.CONNECTION)
            Header.read(f)  # the connection record's data is itself a header block
        starts = []
        for _ in range(n_chunks):
            info = Header.read(f, RecordType.CHUNK_INFO)
            if info.get_uint32("count"):
                starts.append(info.get_time("start_time"))
            f.seek(read_uint32(f), os.SEEK_CUR)
    return min(starts) if starts else None


def _ros2_start_ns(bag: Path) -> int | None:
    """``starting_time`` (ns) from a ROS2 bag directory's ``metadata.yaml``."""
    import yaml

    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return int(info["starting_time"]["nanoseconds_since_epoch"])


def _bag_start_ns(bag: Path, kind: str) -> int | None:
    """Earliest message time of a bag in ns since the epoch, read as cheaply as the format allows."""
    if kind == "ros1":
        return _ros1_start_ns(bag)
    if bag.is_dir():
        return _ros2_start_ns(bag)
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        return int(reader.start_time)


def _recorded_at(bag: Path, kind: str, task: dict[str, Any] | None) -> str | None:
    """When the demo was recorded: the task JSON's ``recorded_at`` if given, else the bag's first stamp."""
    if task:
        for k in ("recorded_at", "recorded", "stamp"):
            if isinstance(task.get(k), str):
                return str(task[k])
    try:
        start = _bag_start_ns(bag, kind)
    except Exception:  # bag time is provenance, not a reason to refuse a bag that ingest can read
        log.warning("%s: cannot read the bag's start time; recorded_at left empty", bag)
        return None
    if start is None or start <= 0 or start >= 2**63 - 1:
        return None
    return datetime.fromtimestamp(start / 1e9, tz=UTC).isoformat()


def _task_fields(task: dict[str, Any] | None) -> dict[str, Any]:
    """tile / location / n_cells / site / demonstrator from a ``/dtec/task`` JSON (flat or nested ``task``)."""
    if not task:
        return {}
    nested = task.get("task")
    inner: dict[str, Any] = nested if isinstance(nested, dict) else {}
    merged = {**inner, **{k: v for k, v in task.items() if k != "task"}}
    out: dict[str, Any] = {}
    loc = merged.get("location")
    if isinstance(loc, (list, tuple)) and len(loc) == 3:
        with contextlib.suppress(TypeError, ValueError):
            out["location"] = (float(loc[0]), float(loc[1]), float(loc[2]))
    for k in ("tile", "site", "demonstrator"):
        if merged.get(k) is not None:
            out[k] = str(merged[k])
    if task.get("kind") is not None:  # top level only: "demonstration" | "calibration"
        out["purpose"] = str(task["kind"])
    if merged.get("n_cells") is not None:
        with contextlib.suppress(TypeError, ValueError):
            out["n_cells"] = int(merged["n_cells"])
    return out


def _now() -> str:
    # Microseconds: two pushers of the same bag write different metadata bytes, so the one whose
    # conditional write lost never mistakes the winner's record for its own.
    return datetime.now(tz=UTC).isoformat(timespec="microseconds")


def push_bag(
    store: ObjectStore,
    bag_path: str | Path,
    site: str | None = None,
    demonstrator: str | None = None,
    update_index: bool = True,
    indexed: Collection[str] | None = None,
) -> PushResult:
    """Upload one bag (ROS1 file, ROS2 directory or bare .mcap/.db3) and its metadata; idempotent,
    and repairing.

    The demo id is the bag's content hash. Bag objects go first, the metadata JSON last; on failure
    the objects this call created are deleted, so nothing becomes visible. If the demo is already in
    the lake (valid ``demos/<id>.json``), nothing new is written (``created`` False) but every stored
    object is verified against the local bag and a damaged or missing one is uploaded again; a
    metadata object that does not parse (or describes another demo) is rewritten from the bag. What
    was fixed is in ``repaired``. ``site`` / ``demonstrator`` override what the bag's ``/dtec/task``
    says (for a new demo: stored metadata is write-once). A record written (or rewritten) goes to the
    catalog index as a segment of its own unless ``update_index`` is False (:func:`push_bags` writes
    one per chunk). A demo not among ``indexed`` (the ids the index lists) skips the first read of the
    metadata: the bag objects and the metadata are written conditionally, and a metadata key found
    taken leads to the same verification. Raises ``ValueError``
    (``hil.ingest.IngestError``) naming the bag if it is not a readable bag, :class:`LakeError` if the
    store fails.
    """
    from hil.ingest import bag_kind, read_bag_task, sha256_of_bag

    bag = Path(bag_path)
    kind = bag_kind(bag)
    demo_id = sha256_of_bag(bag)
    mkey = meta_key(demo_id)
    # Read the task before writing anything: an unreadable bag never reaches the lake.
    task = read_bag_task(bag)
    layout, objs = _bag_objects(bag, kind, demo_id)
    # A single-file bag's demo id already is the sha256 of its bytes (hil.ingest.sha256_of_bag).
    sha = {k: demo_id if layout == "file" else sha256_file(p) for k, _rel, p in objs}
    stored = None if indexed is not None and demo_id not in indexed else _stored_record(store, mkey, demo_id)
    if isinstance(stored, DemoRecord):
        return _verify_stored(store, stored, bag, objs)
    files = [DemoFile(key=k, path=rel, size=p.stat().st_size, sha256=sha[k]) for k, rel, p in objs]
    rec = _new_record(bag, kind, demo_id, layout, files, task, site, demonstrator)
    result = _publish(store, rec, bag, objs, sha, rewrite_meta=stored is _INVALID)
    if update_index and (result.created or mkey in result.repaired):
        _index(store, [rec])
    return result


def _index(store: ObjectStore, records: Sequence[DemoRecord]) -> None:
    """Add pushed records to the catalog index; a failure says the demos are stored, not indexed."""
    from hil.lake import index
    from hil.lake.catalog import json_records

    try:
        index.add(store, records, lambda: json_records(store, known=records))
    except LakeError as e:
        ids = ", ".join(r.demo_id[:12] for r in records[:5]) + (" ..." if len(records) > 5 else "")
        raise LakeError(
            f"{len(records)} demos ({ids}) are stored but not in the catalog index yet ({e}); "
            "`hil lake push` of the same bags or `hil lake reindex` adds them"
        ) from e


def _new_record(
    bag: Path,
    kind: str,
    demo_id: str,
    layout: str,
    files: Sequence[DemoFile],
    task: dict[str, Any] | None,
    site: str | None,
    demonstrator: str | None,
) -> DemoRecord:
    """The metadata of a demo new to the lake; ``site`` / ``demonstrator`` override the task's."""
    fields = _task_fields(task)
    return DemoRecord(
        demo_id=demo_id,
        kind=kind,
        layout=layout,
        source=bag.name,
        files=tuple(files),
        size=sum(f.size for f in files),
        site=site if site is not None else fields.get("site"),
        demonstrator=demonstrator if demonstrator is not None else fields.get("demonstrator"),
        tile=fields.get("tile"),
        location=fields.get("location"),
        n_cells=fields.get("n_cells"),
        recorded_at=_recorded_at(bag, kind, task),
        software_version=hil.__version__,
        pushed_at=_now(),
        task=task,
        purpose=fields.get("purpose"),
    )


def _publish(
    store: ObjectStore,
    rec: DemoRecord,
    bag: Path,
    objs: Sequence[tuple[str, str, Path]],
    sha: dict[str, str],
    rewrite_meta: bool,
) -> PushResult:
    """Upload the bag objects (verifying and repairing any already there), then the metadata last;
    ``rewrite_meta``: the stored metadata does not parse and is overwritten. On failure the objects
    this call created are deleted and the error is a :class:`LakeError`."""
    from hil.lake.integrity import ensure_object

    mkey = rec.meta_key
    created: list[str] = []
    repaired: list[str] = []
    stored: DemoRecord | None = None
    try:
        for key, _rel, path in objs:
            outcome = ensure_object(store, key, path, sha[key])
            (created if outcome == "created" else repaired if outcome == "repaired" else []).append(key)
        body = json.dumps(rec.to_json(), indent=1, sort_keys=True).encode()
        if rewrite_meta:
            _rewrite_meta(store, mkey, body, bag)
            repaired.append(mkey)
            wrote_meta = False
        else:
            wrote_meta = store.put_bytes(mkey, body)
            if not wrote_meta:
                # Taken: by our own write whose answer was lost (it holds our bytes), by another
                # pusher of the same bag (a valid record: the objects above are verified against it),
                # or by metadata that does not parse (rewritten).
                held = store.get_bytes(mkey)
                wrote_meta = held == body
                if not wrote_meta:
                    parsed = _parse_record(held, mkey, rec.demo_id)
                    if isinstance(parsed, DemoRecord):
                        stored = parsed
                    else:
                        _rewrite_meta(store, mkey, body, bag)
                        repaired.append(mkey)
    except BaseException as e:
        _cleanup(store, created, mkey)
        if isinstance(e, Exception) and not isinstance(e, LakeError):
            raise LakeError(
                f"{bag}: push to {store.url} failed, nothing published ({type(e).__name__}: {e})"
            ) from e
        raise
    return PushResult(
        rec.demo_id,
        created=wrote_meta,
        keys=(*(k for k, _r, _p in objs), mkey),
        repaired=tuple(repaired),
        record=stored or rec,
    )


def _rewrite_meta(store: ObjectStore, mkey: str, body: bytes, bag: Path) -> None:
    log.warning("lake %s: %s does not parse; rewriting it from %s", store.url, mkey, bag)
    store.replace_bytes(mkey, body)


_INVALID = object()  # a metadata object that exists but does not parse


def _stored_record(store: ObjectStore, mkey: str, demo_id: str) -> DemoRecord | object | None:
    """The demo's stored record; ``None`` if there is none, ``_INVALID`` if it is unreadable."""
    from hil.lake.store import ObjectNotFound

    try:
        raw = store.get_bytes(mkey)
    except ObjectNotFound:
        return None
    return _parse_record(raw, mkey, demo_id)


def _parse_record(raw: bytes, mkey: str, demo_id: str) -> DemoRecord | object:
    """The record in ``raw``, or ``_INVALID`` if it does not parse or describes another demo."""
    try:
        rec = DemoRecord.from_json(json.loads(raw), mkey)
    except ValueError:
        return _INVALID
    return rec if rec.demo_id == demo_id else _INVALID


def _verify_stored(
    store: ObjectStore, rec: DemoRecord, bag: Path, objs: Sequence[tuple[str, str, Path]]
) -> PushResult:
    """A re-push of a demo already in the lake: verify each object its metadata lists against the
    local bag and upload again what is damaged or missing."""
    from hil.lake.integrity import ensure_object

    local = {rel: p for _k, rel, p in objs}
    repaired = []
    for f in rec.files:
        src = local.get(f.path) if rec.layout == "dir" else bag
        if src is None:
            raise LakeError(f"{bag}: the lake's {rec.meta_key} lists {f.path!r}, which this bag lacks")
        if ensure_object(store, f.key, src, f.sha256) != "present":
            repaired.append(f.key)
    return PushResult(
        rec.demo_id,
        created=False,
        keys=(*(f.key for f in rec.files), rec.meta_key),
        repaired=tuple(repaired),
        record=rec,
    )


def _cleanup(store: ObjectStore, created: list[str], mkey: str) -> None:
    """Delete the bag objects a failed push created, unless its metadata made it (then they are live)."""
    try:
        if store.exists(mkey):
            return
    except Exception:
        log.warning(
            "lake %s: cannot tell whether %s exists; leaving %d objects", store.url, mkey, len(created)
        )
        return
    for key in created:
        try:
            store.delete(key)
        except Exception as e:  # keep cleaning; an orphan object is invisible without its metadata
            log.warning("lake %s: could not delete partial object %s: %s", store.url, key, e)


INDEX_CHUNK = 500  # records per index segment written by push_bags


def push_bags(
    store: ObjectStore,
    bags: Iterable[str | Path],
    site: str | None = None,
    demonstrator: str | None = None,
    workers: int = 8,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[list[tuple[Path, PushResult]], list[tuple[Path, str]]]:
    """Push several bags with ``workers`` threads; one bad bag does not stop the others. Returns
    ``(pushed, errors)`` in the bags' order. Each chunk of :data:`INDEX_CHUNK` pushes ends with one
    index segment holding the records that the index lacks; ``progress(done, total)`` follows."""
    from concurrent.futures import ThreadPoolExecutor

    from hil.lake import index

    paths = [Path(b) for b in bags]
    indexed = _indexed_ids(store)
    known = frozenset(indexed)
    outcomes: list[PushResult | str] = []

    def one(p: Path) -> PushResult | str:
        try:
            return push_bag(store, p, site=site, demonstrator=demonstrator, update_index=False, indexed=known)
        except (ValueError, OSError, LakeError) as e:
            return str(e)

    with ThreadPoolExecutor(max_workers=max(1, min(workers, len(paths) or 1))) as pool:
        for start in range(0, len(paths), INDEX_CHUNK):
            chunk = list(pool.map(one, paths[start : start + INDEX_CHUNK]))
            outcomes += chunk
            new = {r.record.demo_id: r.record for r in chunk if isinstance(r, PushResult) and r.record}
            _index(store, [rec for k, rec in sorted(new.items()) if k not in indexed])
            indexed |= set(new)
            if progress is not None:
                progress(len(outcomes), len(paths))
    index.maybe_compact(store)
    done = [(p, r) for p, r in zip(paths, outcomes, strict=True) if isinstance(r, PushResult)]
    errors = [(p, r) for p, r in zip(paths, outcomes, strict=True) if isinstance(r, str)]
    return done, errors


def _indexed_ids(store: ObjectStore) -> set[str]:
    """The demo ids the index holds (empty when it cannot answer: then every pushed record is
    appended again, which readers merge)."""
    from hil.lake import index

    try:
        return index.demo_ids(store)
    except index.IndexMissing:
        return set()
    except LakeError as e:
        log.warning("lake %s: %s; pushed records are indexed again", store.url, e)
        return set()
