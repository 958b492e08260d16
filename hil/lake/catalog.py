"""The lake's catalog: push/pull of demonstration bags, metadata + provenance, task queries, sufficiency.

Layout (see ``docs/contracts.md`` / ARCHITECTURE "Lake"):

- ``demos/<sha256>.bag`` a ROS1 bag file; ``demos/<sha256>.mcap`` / ``.db3`` a bare ROS2 storage file;
  ``demos/<sha256>/<files...>`` a ROS2 bag directory (``metadata.yaml`` + sqlite3/mcap files).
  The demo id is :func:`hil.ingest.sha256_of_bag`; raw bags are write-once under it.
- ``demos/<sha256>.json`` the metadata + provenance record (:class:`DemoRecord`), written LAST, so a
  demo is listed only once all its bytes are in place. There is no shared index: listing reads the
  ``demos/*.json`` objects (concurrently, with a small thread pool).
- ``calibrations/<id>.json`` and ``knowledge/<model_id>/...``: generic JSON / file helpers below.

Metadata JSON (``schema`` 1; :meth:`DemoRecord.to_json`)::

    {"schema": 1, "demo_id": "<sha256>", "kind": "ros1" | "ros2", "layout": "file" | "dir",
     "source": "<original file or directory name>", "size": <total bytes>,
     "files": [{"key": "demos/<sha256>.bag", "path": "" | "<path inside the bag dir>",
                "size": <bytes>, "sha256": "<hex>"}, ...],
     "site": str | null, "demonstrator": str | null, "tile": "2x2" | "1x1" | null,
     "location": [x, y, z] | null, "n_cells": int | null, "purpose": "demonstration" | ... | null,
     "recorded_at": ISO-8601 | null, "pushed_at": ISO-8601 UTC, "software_version": hil.__version__,
     "task": {the bag's /dtec/task JSON} | null}

Task parameters: ``location`` is the upper-left corner of the task's first grid cell in the world
frame (metres, see :mod:`hil.task`), ``tile`` a tile size name (``"2x2"``, ``"1x1"``). "Similar" demos
have the same tile and a location within ``radius`` metres (Euclidean, world frame).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import shutil
import uuid
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path, PurePosixPath
from typing import Any

import hil
from hil.io import sha256_file
from hil.lake.store import TMP_PREFIX, LakeError, LakeIntegrityError, ObjectStore, validate_key

log = logging.getLogger(__name__)

DEMO_PREFIX = "demos/"
SCHEMA_VERSION = 1
DEFAULT_RADIUS_M = 0.8  # same default as params ``lake.near_radius_m``
_META_KEY = re.compile(r"^demos/([0-9a-f]{64})\.json$")
_DEMO_ID = re.compile(r"^[0-9a-f]{64}$")

Vec3 = tuple[float, float, float]


# --------------------------------------------------------------------------------------------- records


@dataclass(frozen=True)
class DemoFile:
    """One stored object of a demo: its key, its path inside the bag (``""`` for a single-file bag)."""

    key: str
    path: str
    size: int
    sha256: str


@dataclass(frozen=True)
class DemoRecord:
    """A demo's metadata + provenance, as stored in ``demos/<demo_id>.json``.

    ``location``: upper-left corner of the first cell, world frame, metres (``None`` for bags without a
    ``/dtec/task``); ``recorded_at`` / ``pushed_at``: ISO-8601 UTC strings; ``size``: total bytes;
    ``purpose``: the task JSON's ``kind`` (``"demonstration"``, ``"calibration"``; ``None`` if absent).
    """

    demo_id: str
    kind: str
    layout: str  # "file" | "dir"
    source: str
    files: tuple[DemoFile, ...]
    size: int
    site: str | None = None
    demonstrator: str | None = None
    tile: str | None = None
    location: Vec3 | None = None
    n_cells: int | None = None
    recorded_at: str | None = None
    software_version: str = ""
    pushed_at: str = ""
    task: dict[str, Any] | None = None
    purpose: str | None = None
    schema: int = SCHEMA_VERSION

    @property
    def meta_key(self) -> str:
        """Key of this record's metadata object."""
        return meta_key(self.demo_id)

    def distance_to(self, location: Sequence[float]) -> float:
        """Euclidean distance (m) from this demo's task location to ``location``; ``inf`` if unknown."""
        if self.location is None:
            return math.inf
        return math.dist(self.location, [float(v) for v in location])

    def to_json(self) -> dict[str, Any]:
        """The JSON object stored in the lake (files as a list of dicts)."""
        d = asdict(self)
        d["files"] = [asdict(f) for f in self.files]
        d["location"] = list(self.location) if self.location is not None else None
        return d

    @classmethod
    def from_json(cls, d: Any, key: str = "<metadata>") -> DemoRecord:
        """Validate and build a record from a parsed metadata object; errors name ``key`` and the field."""
        if not isinstance(d, dict):
            raise ValueError(f"{key}: metadata must be a JSON object, got {type(d).__name__}")
        try:
            demo_id = str(d["demo_id"])
            if not _DEMO_ID.match(demo_id):
                raise ValueError(f"demo_id must be 64 lowercase hex digits, got {demo_id!r}")
            files = tuple(
                DemoFile(
                    key=validate_key(str(f["key"])),
                    path=_safe_relpath(str(f["path"])) if f["path"] else "",
                    size=int(f["size"]),
                    sha256=str(f["sha256"]),
                )
                for f in d["files"]
            )
            if not files:
                raise ValueError("files is empty")
            loc = d.get("location")
            location = None if loc is None else (float(loc[0]), float(loc[1]), float(loc[2]))
            layout = str(d["layout"])
            if layout not in ("file", "dir"):
                raise ValueError(f"layout must be 'file' or 'dir', got {layout!r}")
            task = d.get("task")
            return cls(
                demo_id=demo_id,
                kind=str(d["kind"]),
                layout=layout,
                source=str(d.get("source", "")),
                files=files,
                size=int(d["size"]),
                site=_opt_str(d.get("site")),
                demonstrator=_opt_str(d.get("demonstrator")),
                tile=_opt_str(d.get("tile")),
                location=location,
                n_cells=None if d.get("n_cells") is None else int(d["n_cells"]),
                recorded_at=_opt_str(d.get("recorded_at")),
                software_version=str(d.get("software_version", "")),
                pushed_at=str(d.get("pushed_at", "")),
                task=task if isinstance(task, dict) else None,
                purpose=_opt_str(d.get("purpose")),
                schema=int(d.get("schema", SCHEMA_VERSION)),
            )
        except KeyError as e:
            raise ValueError(f"{key}: metadata lacks field {e.args[0]!r}") from None
        except (TypeError, IndexError, ValueError) as e:
            raise ValueError(f"{key}: invalid metadata ({e})") from None


def _opt_str(v: Any) -> str | None:
    return None if v is None else str(v)


def _safe_relpath(p: str) -> str:
    """A relative POSIX path that cannot escape its directory (metadata comes from other sites)."""
    pp = PurePosixPath(p)
    if not p or pp.is_absolute() or "\\" in p or any(part in ("", ".", "..") for part in p.split("/")):
        raise ValueError(f"unsafe file path {p!r} in metadata")
    return p


def meta_key(demo_id: str) -> str:
    """``demos/<demo_id>.json``."""
    return f"{DEMO_PREFIX}{demo_id}.json"


@dataclass(frozen=True)
class DemoQuery:
    """Filters over demos: all given fields must match. ``near``: world location (m), ``radius`` in m."""

    tile: str | None = None
    near: Vec3 | None = None
    radius: float | None = None
    site: str | None = None
    demonstrator: str | None = None
    demo_ids: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.near is not None and len(self.near) != 3:
            raise ValueError(f"near must be three numbers (x, y, z), got {self.near!r}")
        if self.radius is not None and not self.radius > 0:
            raise ValueError(f"radius must be > 0 m, got {self.radius!r}")

    def matches(self, rec: DemoRecord) -> bool:
        """Whether ``rec`` passes every given filter (a demo without task info fails tile/near filters)."""
        if self.demo_ids and not any(rec.demo_id.startswith(p) for p in self.demo_ids):
            return False
        if self.tile is not None and rec.tile != self.tile:
            return False
        if self.site is not None and rec.site != self.site:
            return False
        if self.demonstrator is not None and rec.demonstrator != self.demonstrator:
            return False
        if self.near is not None:
            r = self.radius if self.radius is not None else DEFAULT_RADIUS_M
            if not rec.distance_to(self.near) <= r:
                return False
        return True


# ----------------------------------------------------------------------------------------------- push


@dataclass(frozen=True)
class PushResult:
    """Outcome of :func:`push_bag`: ``created`` is False when the demo was already in the lake;
    ``repaired`` names the objects it found damaged (or missing) and uploaded again."""

    demo_id: str
    created: bool
    keys: tuple[str, ...] = field(default_factory=tuple)
    repaired: tuple[str, ...] = field(default_factory=tuple)  # keys re-uploaded because damaged or missing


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
    inner = task.get("task") if isinstance(task.get("task"), dict) else {}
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
    return datetime.now(tz=UTC).isoformat(timespec="milliseconds")


def push_bag(
    store: ObjectStore, bag_path: str | Path, site: str | None = None, demonstrator: str | None = None
) -> PushResult:
    """Upload one bag (ROS1 file, ROS2 directory or bare .mcap/.db3) and its metadata; idempotent,
    and repairing.

    The demo id is the bag's content hash. Bag objects go first, the metadata JSON last; on failure
    the objects this call created are deleted, so nothing becomes visible. If the demo is already in
    the lake (valid ``demos/<id>.json``), nothing new is written (``created`` False) but every stored
    object is verified against the local bag and a damaged or missing one is uploaded again; a
    metadata object that does not parse (or describes another demo) is rewritten from the bag. What
    was fixed is in ``repaired``. ``site`` / ``demonstrator`` override what the bag's ``/dtec/task``
    says (for a new demo: stored metadata is write-once). Raises ``ValueError``
    (``hil.ingest.IngestError``) naming the bag if it is not a readable bag, :class:`LakeError` if the
    store fails.
    """
    from hil.ingest import bag_kind, read_bag_task, sha256_of_bag
    from hil.lake.integrity import ensure_object

    bag = Path(bag_path)
    kind = bag_kind(bag)
    demo_id = sha256_of_bag(bag)
    mkey = meta_key(demo_id)
    # Read the task before writing anything: an unreadable bag never reaches the lake.
    task = read_bag_task(bag)
    layout, objs = _bag_objects(bag, kind, demo_id)
    # A single-file bag's demo id already is the sha256 of its bytes (hil.ingest.sha256_of_bag).
    sha = {k: demo_id if layout == "file" else sha256_file(p) for k, _rel, p in objs}
    stored = _stored_record(store, mkey, demo_id)
    if isinstance(stored, DemoRecord):
        return _verify_stored(store, stored, bag, objs)
    files = [DemoFile(key=k, path=rel, size=p.stat().st_size, sha256=sha[k]) for k, rel, p in objs]
    fields = _task_fields(task)
    rec = DemoRecord(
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
    created: list[str] = []
    repaired: list[str] = []
    try:
        for key, _rel, path in objs:
            outcome = ensure_object(store, key, path, sha[key])
            (created if outcome == "created" else repaired if outcome == "repaired" else []).append(key)
        body = json.dumps(rec.to_json(), indent=1, sort_keys=True).encode()
        if stored is _INVALID:
            log.warning("lake %s: %s does not parse; rewriting it from %s", store.url, mkey, bag)
            store.replace_bytes(mkey, body)
            repaired.append(mkey)
            wrote_meta = False
        else:
            # A lost answer to our own write (a connection cut after the server stored it) makes the
            # retried conditional write find the key taken: it is ours if it holds our bytes.
            wrote_meta = store.put_bytes(mkey, body) or store.get_bytes(mkey) == body
    except BaseException as e:
        _cleanup(store, created, mkey)
        if isinstance(e, Exception) and not isinstance(e, LakeError):
            raise LakeError(
                f"{bag}: push to {store.url} failed, nothing published ({type(e).__name__}: {e})"
            ) from e
        raise
    return PushResult(
        demo_id, created=wrote_meta, keys=(*(k for k, _r, _p in objs), mkey), repaired=tuple(repaired)
    )


_INVALID = object()  # a metadata object that exists but does not parse


def _stored_record(store: ObjectStore, mkey: str, demo_id: str) -> DemoRecord | object | None:
    """The demo's stored record; ``None`` if there is none, ``_INVALID`` if it is unreadable."""
    from hil.lake.store import ObjectNotFound

    try:
        raw = store.get_bytes(mkey)
    except ObjectNotFound:
        return None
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
        rec.demo_id, created=False, keys=(*(f.key for f in rec.files), rec.meta_key), repaired=tuple(repaired)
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


def push_bags(
    store: ObjectStore,
    bags: Iterable[str | Path],
    site: str | None = None,
    demonstrator: str | None = None,
) -> tuple[list[tuple[Path, PushResult]], list[tuple[Path, str]]]:
    """Push several bags; one bad bag does not stop the others. Returns ``(pushed, errors)``."""
    done: list[tuple[Path, PushResult]] = []
    errors: list[tuple[Path, str]] = []
    for b in bags:
        p = Path(b)
        try:
            done.append((p, push_bag(store, p, site=site, demonstrator=demonstrator)))
        except (ValueError, OSError, LakeError) as e:
            errors.append((p, str(e)))
    return done, errors


# ------------------------------------------------------------------------------------------- listing


def _read_record(store: ObjectStore, key: str, fetch: Callable[[], bytes]) -> DemoRecord | None:
    try:
        rec = DemoRecord.from_json(json.loads(fetch()), key)
    except (ValueError, LakeError) as e:  # json.JSONDecodeError is a ValueError
        log.warning("lake %s: skipping %s: %s", store.url, key, e)
        return None
    m = _META_KEY.match(key)
    if m is None or m.group(1) != rec.demo_id:
        log.warning("lake %s: skipping %s: it describes demo %s", store.url, key, rec.demo_id)
        return None
    return rec


def all_demos(store: ObjectStore, workers: int = 8) -> list[DemoRecord]:
    """Every complete demo in the lake (metadata present and valid), sorted by demo id.

    Reads ``demos/*.json`` with ``workers`` threads (through the store's metadata cache when it has
    one, see :class:`hil.lake.store.S3Store`); an unreadable metadata object is skipped with a
    warning naming its key, so one bad record does not hide the rest.
    """
    get_cached = getattr(store, "get_cached", None)
    if callable(get_cached):
        # S3: the listing carries ETags, so unchanged metadata comes from the local cache, not a GET.
        infos = store.list_info(DEMO_PREFIX)
        keys = [k for k in sorted(infos) if _META_KEY.match(k)]

        def read(k: str) -> DemoRecord | None:
            return _read_record(store, k, lambda: get_cached(k, infos[k].etag))
    else:
        keys = [k for k in store.list(DEMO_PREFIX) if _META_KEY.match(k)]

        def read(k: str) -> DemoRecord | None:
            return _read_record(store, k, lambda: store.get_bytes(k))

    if not keys:
        return []
    if workers <= 1 or len(keys) == 1:
        recs = [read(k) for k in keys]
    else:
        with ThreadPoolExecutor(max_workers=min(workers, len(keys))) as pool:
            recs = list(pool.map(read, keys))
    return [r for r in recs if r is not None]


def list_demos(
    store: ObjectStore,
    tile: str | None = None,
    near: Sequence[float] | None = None,
    radius: float | None = None,
    site: str | None = None,
    demonstrator: str | None = None,
    demo_ids: Sequence[str] = (),
    workers: int = 8,
) -> list[DemoRecord]:
    """Demos matching every given filter ("demos similar to this task": same ``tile``, ``near`` within ``radius``).

    ``near``: world location ``(3,)`` in metres (a task's upper-left cell corner); ``radius`` in metres,
    default 0.8. ``demo_ids`` match by prefix. Sorted nearest first when ``near`` is given, else by
    recording time, then id.
    """
    q = DemoQuery(
        tile=tile,
        near=None if near is None else (float(near[0]), float(near[1]), float(near[2])),
        radius=radius,
        site=site,
        demonstrator=demonstrator,
        demo_ids=tuple(demo_ids),
    )
    return query_demos(all_demos(store, workers=workers), q)


def query_demos(records: Iterable[DemoRecord], q: DemoQuery) -> list[DemoRecord]:
    """Filter and order already-listed records (see :func:`list_demos`)."""
    hits = [r for r in records if q.matches(r)]
    if q.near is not None:
        near = q.near
        return sorted(hits, key=lambda r: (r.distance_to(near), r.demo_id))
    return sorted(hits, key=lambda r: (r.recorded_at or "", r.demo_id))


@dataclass(frozen=True)
class Sufficiency:
    """Is there enough related data for a task? ``need_more`` = demonstrations still to record."""

    enough: bool
    have: int
    need_more: int
    related: list[DemoRecord]
    min_demos: int = 0
    radius: float = DEFAULT_RADIUS_M

    def to_json(self) -> dict[str, Any]:
        """Summary for ``--json`` output: counts plus the related demo ids and their distances."""
        return {
            "enough": self.enough,
            "have": self.have,
            "need_more": self.need_more,
            "min_demos": self.min_demos,
            "radius_m": self.radius,
            "related": [r.demo_id for r in self.related],
        }


def check_sufficiency(
    store: ObjectStore,
    location: Sequence[float],
    tile: str,
    min_demos: int,
    radius: float = DEFAULT_RADIUS_M,
    workers: int = 8,
) -> Sufficiency:
    """Count demos of ``tile`` within ``radius`` m of ``location`` (world, m) against ``min_demos``.

    Calibration recordings (or any bag whose task ``kind`` is not ``"demonstration"``) do not count.
    """
    if min_demos < 1:
        raise ValueError(f"min_demos must be >= 1, got {min_demos}")
    related = [
        r
        for r in list_demos(store, tile=tile, near=location, radius=radius, workers=workers)
        if r.purpose in (None, "demonstration")
    ]
    have = len(related)
    return Sufficiency(
        enough=have >= min_demos,
        have=have,
        need_more=max(0, min_demos - have),
        related=related,
        min_demos=min_demos,
        radius=radius,
    )


# ---------------------------------------------------------------------------------------------- pull


def _pull_file(store: ObjectStore, f: DemoFile, dest: Path, tmp: Path) -> None:
    """Download ``f`` to ``tmp``, verify size + sha256, then move it to ``dest``; never leaves bad bytes."""
    try:
        store.get_file(f.key, tmp)
        got = sha256_file(tmp)
        if got != f.sha256:
            raise LakeIntegrityError(
                f"{store.url}: object {f.key!r} is corrupt: sha256 {got[:16]}... != {f.sha256[:16]}... "
                f"recorded in its metadata; refusing it"
            )
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp, dest)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def _already_good(dest: Path, files: Sequence[DemoFile], layout: str) -> bool:
    if layout == "file":
        return dest.is_file() and sha256_file(dest) == files[0].sha256
    return dest.is_dir() and all(
        (dest / f.path).is_file() and sha256_file(dest / f.path) == f.sha256 for f in files
    )


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def pull_demo(store: ObjectStore, rec: DemoRecord, out_dir: Path) -> Path:
    """Fetch one demo into ``out_dir`` (``<id>.bag`` / ``<id>/``) plus ``<id>.json``; returns the bag path.

    Every file is checked against the sha256 in the metadata; a mismatch raises
    :class:`LakeIntegrityError` naming the key and leaves nothing of that demo in ``out_dir``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if rec.layout == "file":
        dest = out_dir / PurePosixPath(rec.files[0].key).name
        if not _already_good(dest, rec.files, rec.layout):
            _remove(dest)  # a stale or damaged local copy must not survive a failed download
            _pull_file(store, rec.files[0], dest, out_dir / f"{TMP_PREFIX}{uuid.uuid4().hex}")
    else:
        dest = out_dir / rec.demo_id
        if not _already_good(dest, rec.files, rec.layout):
            _remove(dest)
            stage = out_dir / f"{TMP_PREFIX}{uuid.uuid4().hex}"
            try:
                for f in rec.files:
                    _pull_file(store, f, stage / f.path, stage / f"{TMP_PREFIX}{uuid.uuid4().hex}")
                os.replace(stage, dest)
            finally:
                shutil.rmtree(stage, ignore_errors=True)
    meta_tmp = out_dir / f"{TMP_PREFIX}{uuid.uuid4().hex}"
    meta_tmp.write_text(json.dumps(rec.to_json(), indent=1, sort_keys=True))
    os.replace(meta_tmp, out_dir / f"{rec.demo_id}.json")
    return dest


class PullError(LakeError, ValueError):
    """Some demos could not be pulled; ``pulled`` holds the paths that were, ``errors`` the reasons."""

    def __init__(self, message: str, pulled: list[Path], errors: list[str]) -> None:
        super().__init__(message)
        self.pulled = pulled
        self.errors = errors


def pull(
    store: ObjectStore, out_dir: str | Path, filters: DemoQuery | None = None, workers: int = 8
) -> list[Path]:
    """Download every demo matching ``filters`` into ``out_dir``; returns the bag paths (files or dirs).

    Verified demos are kept even when others fail; then :class:`PullError` (a ``ValueError``) lists the
    corrupt or missing keys. Only raw bag bytes and JSON are read: nothing is unpickled or executed.
    """
    recs = query_demos(all_demos(store, workers=workers), filters or DemoQuery())
    pulled: list[Path] = []
    errors: list[str] = []
    for rec in recs:
        try:
            pulled.append(pull_demo(store, rec, Path(out_dir)))
        except (LakeError, OSError) as e:
            errors.append(str(e))
    if errors:
        raise PullError(
            f"{len(errors)} of {len(recs)} demos not pulled: " + "; ".join(errors), pulled, errors
        )
    return pulled


# ------------------------------------------------------------------------------ generic JSON / files


def calibration_key(calibration_id: str) -> str:
    """``calibrations/<id>.json`` (validated)."""
    return validate_key(f"calibrations/{calibration_id}.json")


def knowledge_key(model_id: str, name: str) -> str:
    """``knowledge/<model_id>/<name>`` (validated)."""
    return validate_key(f"knowledge/{model_id}/{name}")


def put_json(store: ObjectStore, key: str, obj: Any) -> bool:
    """Write ``obj`` as JSON under ``key`` (write-once); returns whether it was written."""
    return store.put_bytes(key, json.dumps(obj, indent=1, sort_keys=True, allow_nan=False).encode())


def get_json(store: ObjectStore, key: str) -> Any:
    """Parsed JSON at ``key``; ``ValueError`` naming the key if it is not valid JSON."""
    raw = store.get_bytes(key)
    try:
        return json.loads(raw)
    except ValueError as e:
        raise ValueError(f"{store.url}: {key!r} is not valid JSON ({e})") from None


def put_tree(store: ObjectStore, prefix: str, local_dir: str | Path) -> list[str]:
    """Upload every file under ``local_dir`` to ``<prefix>/<relative path>`` (write-once); returns the keys."""
    root = Path(local_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: not a directory")
    keys = []
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        key = validate_key(f"{prefix.rstrip('/')}/{p.relative_to(root).as_posix()}")
        store.put_file(key, p)
        keys.append(key)
    return keys


def get_tree(store: ObjectStore, prefix: str, out_dir: str | Path) -> list[Path]:
    """Download every object under ``<prefix>/`` into ``out_dir`` keeping relative paths; returns them."""
    base = prefix.rstrip("/") + "/"
    out = Path(out_dir)
    got = []
    for key in store.list(base):
        dest = out / _safe_relpath(key[len(base) :])
        tmp = dest.parent / f"{TMP_PREFIX}{uuid.uuid4().hex}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            store.get_file(key, tmp)
            os.replace(tmp, dest)
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        got.append(dest)
    return got
