"""The lake's catalog: listing demo records, task queries, sufficiency, and JSON / file helpers.

Listing and queries read the catalog index (:mod:`hil.lake.index`, Parquet under ``catalog/``), with
the query's filters applied on its columns. When the index cannot answer (a lake without one, or a
missing or corrupt index file) the answer comes from the ``demos/*.json`` records themselves
(:func:`json_records`), with a warning that names the problem and ``hil lake reindex``; it is never
a silently short answer. :func:`json_records` reads concurrently, through the S3 store's metadata
cache where it has one; an unreadable record is skipped with a warning naming its key
(``hil lake check --deep`` reports it). ``calibrations/<id>.json`` and ``knowledge/<model_id>/``
are written with the helpers at the end (:mod:`hil.lake.knowledge` for a model's files).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import uuid
from collections.abc import Callable, Collection, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.lake.records import (
    DEFAULT_RADIUS_M,
    DEMO_PREFIX,
    META_KEY,
    DemoQuery,
    DemoRecord,
    meta_key,
    safe_relpath,
)
from hil.lake.store import TMP_PREFIX, LakeError, ObjectStore, validate_key

log = logging.getLogger(__name__)


def _read_record(store: ObjectStore, key: str, fetch: Callable[[], bytes]) -> DemoRecord | None:
    try:
        rec = DemoRecord.from_json(json.loads(fetch()), key)
    except (ValueError, LakeError) as e:  # json.JSONDecodeError is a ValueError
        log.warning("lake %s: skipping %s: %s", store.url, key, e)
        return None
    m = META_KEY.match(key)
    if m is None or m.group(1) != rec.demo_id:
        log.warning("lake %s: skipping %s: it describes demo %s", store.url, key, rec.demo_id)
        return None
    return rec


def all_demos(store: ObjectStore, workers: int = 8, query: DemoQuery | None = None) -> list[DemoRecord]:
    """Every demo in the lake (matching ``query`` if given), sorted by demo id: from the catalog
    index, or from the metadata JSON when the index cannot answer (module docstring)."""
    from hil.lake import index

    try:
        return index.read_records(store, query)
    except index.IndexMissing:
        recs = json_records(store, workers=workers)
        if recs:
            log.warning(
                "lake %s has no catalog index; read %d metadata objects instead (run `hil lake reindex`)",
                store.url,
                len(recs),
            )
    except index.IndexUnavailable as e:
        log.warning("%s; answering from the metadata JSON (run `hil lake reindex`)", e)
        recs = json_records(store, workers=workers)
    return recs if query is None else [r for r in recs if query.matches(r)]


def json_records(
    store: ObjectStore, workers: int = 8, known: Collection[DemoRecord] = ()
) -> list[DemoRecord]:
    """Every complete demo in the lake (metadata present and valid), sorted by demo id, read from
    the ``demos/*.json`` objects themselves (the source of truth the index is built from).

    Reads ``demos/*.json`` with ``workers`` threads (through the store's metadata cache when it has
    one, see :class:`hil.lake.s3.S3Store`); an unreadable metadata object is skipped with a
    warning naming its key, so one bad record does not hide the rest. ``known``: records whose
    metadata the caller has just written or read (a pusher's own), taken as they are when their key
    is listed, not read again.
    """
    mine = {meta_key(r.demo_id): r for r in known}
    get_cached = getattr(store, "get_cached", None)
    if callable(get_cached):
        # S3: the listing carries ETags, so unchanged metadata comes from the local cache, not a GET.
        infos = store.list_info(DEMO_PREFIX)
        keys = [k for k in sorted(infos) if META_KEY.match(k)]

        def read(k: str) -> DemoRecord | None:
            return _read_record(store, k, lambda: get_cached(k, infos[k].etag))
    else:
        keys = [k for k in store.list(DEMO_PREFIX) if META_KEY.match(k)]

        def read(k: str) -> DemoRecord | None:
            return _read_record(store, k, lambda: store.get_bytes(k))

    todo = [k for k in keys if k not in mine]
    if not todo:
        recs: list[DemoRecord | None] = []
    elif workers <= 1 or len(todo) == 1:
        recs = [read(k) for k in todo]
    else:
        with ThreadPoolExecutor(max_workers=min(workers, len(todo))) as pool:
            recs = list(pool.map(read, todo))
    found = [r for r in recs if r is not None] + [mine[k] for k in keys if k in mine]
    return sorted(found, key=lambda r: r.demo_id)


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
    return query_demos(all_demos(store, workers=workers, query=q), q)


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
        dest = out / safe_relpath(key[len(base) :])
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
