"""The lake's catalog index: Parquet files under ``catalog/`` that answer demo queries without reading
every ``demos/*.json``.

The per-demo metadata JSON stays the source of truth; the index is derived from it and can always be
rebuilt (:func:`reindex`). Every object is write-once and uniquely named, so pushers on many sites
append to the index at once without a lock and without losing or duplicating a record:

- ``catalog/segments/<utc time>-<random>.parquet``: the records a push wrote metadata for, appended
  right after those JSONs (one segment per batch of pushes).
- ``catalog/compacted/<generation>-<random>.parquet``: the records of a generation, merged.
- ``catalog/generations/<generation>.json``: ``{"compacted": [keys], "covers": [segment keys]}``, a
  compaction's result. Written with a write-once put: of two compactors racing for the same
  generation, one wins and the other's work is discarded (its files stay unreferenced).

A reader takes the newest generation, reads its compacted files and every segment that generation
does not cover, and keeps one record per demo (the newest ``pushed_at``: metadata rewritten by a
repair). Compaction (:func:`compact`) is safe while pushes run: segments written after it listed them
are simply not covered yet. Covered segments are removed two generations later, so a reader that took
an older generation still finds them; one that does not re-reads the newest generation once.

A segment or generation that cannot be read is reported, never skipped: :class:`IndexUnavailable`
names it, and the caller (:func:`hil.lake.catalog.all_demos`) answers from the metadata JSON instead,
with a warning to run ``hil lake reindex``. A record whose JSON exists but whose segment was never
written (a push killed between the two) is found by ``hil lake check --deep``.

Columns (one row per demo; :data:`SCHEMA`): the record's fields, with ``location`` as ``x, y, z``
(world, m) and ``files`` / ``task`` as JSON text.
"""

from __future__ import annotations

import io
import itertools
import json
import logging
import re
import sys
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from typing import Any

from hil.lake.records import DEFAULT_RADIUS_M, DemoFile, DemoQuery, DemoRecord
from hil.lake.store import LakeError, ObjectNotFound, ObjectStore

log = logging.getLogger(__name__)

PREFIX = "catalog/"
SEGMENTS = "catalog/segments/"
COMPACTED = "catalog/compacted/"
GENERATIONS = "catalog/generations/"
COMPACT_AT = 64  # uncovered segments that make a pusher compact
KEEP_GENERATIONS = 2  # segments covered this many generations ago are still kept for slow readers
_GEN = re.compile(r"^catalog/generations/(\d{10})\.json$")


class IndexUnavailable(LakeError):
    """The index cannot answer (a missing or corrupt file); the message names the object."""


class IndexMissing(IndexUnavailable):
    """The lake has no index at all (a lake written before it, or an empty one)."""


def _schema(columns: Sequence[str] | None = None) -> Any:
    """The index files' schema (``columns``: just those fields, in the schema's order)."""
    import pyarrow as pa

    full = pa.schema(
        [
            ("demo_id", pa.string()),
            ("kind", pa.string()),
            ("layout", pa.string()),
            ("source", pa.string()),
            ("size", pa.int64()),
            ("site", pa.string()),
            ("demonstrator", pa.string()),
            ("tile", pa.string()),
            ("x", pa.float64()),
            ("y", pa.float64()),
            ("z", pa.float64()),
            ("n_cells", pa.int64()),
            ("recorded_at", pa.string()),
            ("software_version", pa.string()),
            ("pushed_at", pa.string()),
            ("purpose", pa.string()),
            ("schema", pa.int64()),
            ("files", pa.string()),
            ("task", pa.string()),
        ]
    )
    if columns is None:
        return full
    return pa.schema([f for f in full if f.name in set(columns)])


def _row(r: DemoRecord) -> dict[str, Any]:
    loc = r.location
    return {
        "demo_id": r.demo_id,
        "kind": r.kind,
        "layout": r.layout,
        "source": r.source,
        "size": r.size,
        "site": r.site,
        "demonstrator": r.demonstrator,
        "tile": r.tile,
        "x": None if loc is None else loc[0],
        "y": None if loc is None else loc[1],
        "z": None if loc is None else loc[2],
        "n_cells": r.n_cells,
        "recorded_at": r.recorded_at,
        "software_version": r.software_version,
        "pushed_at": r.pushed_at,
        "purpose": r.purpose,
        "schema": r.schema,
        "files": json.dumps([asdict(f) for f in r.files], separators=(",", ":")),
        "task": None if r.task is None else json.dumps(r.task, sort_keys=True, separators=(",", ":")),
    }


def _record(row: dict[str, Any]) -> DemoRecord:
    x, y, z = row["x"], row["y"], row["z"]
    demo_id = row["demo_id"]
    return DemoRecord(
        demo_id=demo_id,
        kind=sys.intern(row["kind"]),
        layout=sys.intern(row["layout"]),
        source=sys.intern(row["source"]),
        files=tuple(_file(f, demo_id) for f in json.loads(row["files"])),
        size=int(row["size"]),
        site=_shared(row["site"]),
        demonstrator=_shared(row["demonstrator"]),
        tile=_shared(row["tile"]),
        location=None if x is None else (float(x), float(y), float(z)),
        n_cells=None if row["n_cells"] is None else int(row["n_cells"]),
        recorded_at=row["recorded_at"],
        software_version=sys.intern(row["software_version"] or ""),
        pushed_at=row["pushed_at"] or "",
        task=None if row["task"] is None else json.loads(row["task"]),
        purpose=_shared(row["purpose"]),
        schema=int(row["schema"]),
    )


def _shared(v: str | None) -> str | None:
    """One string object for the values many records repeat (sites, tiles, kinds, versions)."""
    return None if v is None else sys.intern(v)


def _file(f: dict[str, Any], demo_id: str) -> DemoFile:
    sha = f["sha256"]
    return DemoFile(
        key=f["key"], path=f["path"], size=int(f["size"]), sha256=demo_id if sha == demo_id else sha
    )


def encode(records: Sequence[DemoRecord]) -> bytes:
    """Parquet bytes of ``records`` (zstd)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pylist([_row(r) for r in records], schema=_schema())
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd")
    return buf.getvalue()


def _now_tag() -> str:
    return datetime.now(tz=UTC).strftime("%Y%m%dT%H%M%S%fZ")


def append(store: ObjectStore, records: Sequence[DemoRecord]) -> str | None:
    """Write ``records`` (whose metadata JSON is already in the lake) as a new segment; returns its key."""
    if not records:
        return None
    key = f"{SEGMENTS}{_now_tag()}-{uuid.uuid4().hex[:12]}.parquet"
    store.put_bytes(key, encode(records))
    return key


@dataclass(frozen=True)
class Snapshot:
    """What the index holds now: the newest generation (0: none), its files, the uncovered segments."""

    generation: int
    compacted: tuple[str, ...]
    covers: frozenset[str]
    segments: tuple[str, ...]  # every segment key present
    generations: tuple[int, ...]  # every generation present

    @property
    def uncovered(self) -> list[str]:
        return [k for k in self.segments if k not in self.covers]

    @property
    def empty(self) -> bool:
        return self.generation == 0 and not self.segments


def _read(store: ObjectStore, key: str, etag: str = "") -> bytes:
    cached = getattr(store, "get_cached", None)
    try:
        return bytes(cached(key, etag) if callable(cached) and etag else store.get_bytes(key))
    except ObjectNotFound:
        raise IndexUnavailable(f"lake index file {key!r} is missing (removed by a compaction?)") from None


def snapshot(store: ObjectStore) -> tuple[Snapshot, dict[str, str]]:
    """The index's current state (one listing of ``catalog/``), and the ETags of its objects."""
    infos = store.list_info(PREFIX)
    etags = {k: i.etag for k, i in infos.items()}
    gens = sorted(int(m.group(1)) for k in infos if (m := _GEN.match(k)))
    segments = tuple(sorted(k for k in infos if k.startswith(SEGMENTS)))
    if not gens:
        return Snapshot(0, (), frozenset(), segments, ()), etags
    key = f"{GENERATIONS}{gens[-1]:010d}.json"
    try:
        doc = json.loads(_read(store, key, etags.get(key, "")))
        compacted = tuple(str(k) for k in doc["compacted"])
        covers = frozenset(str(k) for k in doc["covers"])
    except (ValueError, KeyError, TypeError) as e:
        raise IndexUnavailable(f"lake index generation {key!r} is corrupt ({e})") from None
    return Snapshot(gens[-1], compacted, covers, segments, tuple(gens)), etags


def read_records(store: ObjectStore, query: DemoQuery | None = None) -> list[DemoRecord]:
    """The index's records matching ``query`` (all without one), one per demo (the newest
    ``pushed_at``), sorted by demo id. The filter runs on the columns (pyarrow) before any record is
    built, so a query over many records costs little more than reading the index files.

    A file that went missing under a concurrent compaction makes it start again once, from the
    newest generation; anything else unreadable is :class:`IndexUnavailable`."""
    for attempt in range(2):
        snap, etags = snapshot(store)
        if snap.empty:
            raise IndexMissing(f"lake {store.url} has no catalog index")
        try:
            table = _table(store, [*snap.compacted, *snap.uncovered], etags)
        except IndexUnavailable:
            if attempt == 0 and _moved(store, snap):
                continue
            raise
        return _select(table, query)
    raise AssertionError("unreachable")


def demo_ids(store: ObjectStore) -> set[str]:
    """The demo ids the index holds (reads only that column's values)."""
    snap, etags = snapshot(store)
    table = _table(store, [*snap.compacted, *snap.uncovered], etags, columns=["demo_id"])
    return set(table.column("demo_id").to_pylist())


def maybe_compact(store: ObjectStore, at: int = COMPACT_AT) -> int | None:
    """Compact when ``at`` or more segments are uncovered (a pusher calls it after its segments);
    a failure is logged, not raised: the segments stay readable and the next pusher compacts."""
    try:
        snap, _ = snapshot(store)
        if len(snap.uncovered) < at:
            return None
        return compact(store)
    except LakeError as e:
        log.warning("lake %s: index compaction skipped: %s", store.url, e)
        return None


def _moved(store: ObjectStore, snap: Snapshot) -> bool:
    """Whether a newer generation appeared since ``snap`` (then a missing file is a compaction's)."""
    return snapshot(store)[0].generation != snap.generation


def _table(
    store: ObjectStore, keys: Iterable[str], etags: dict[str, str], columns: Sequence[str] | None = None
) -> Any:
    """The index files ``keys`` as one pyarrow table (read concurrently); ``columns``: only those."""
    from concurrent.futures import ThreadPoolExecutor

    import pyarrow as pa

    keys = list(keys)
    if not keys:
        return _schema(columns).empty_table()
    with ThreadPoolExecutor(max_workers=min(16, len(keys))) as pool:
        tables = list(pool.map(lambda k: decode_table(_read(store, k, etags.get(k, "")), k, columns), keys))
    return pa.concat_tables(tables)


def decode_table(data: bytes, key: str, columns: Sequence[str] | None = None) -> Any:
    """An index file as a pyarrow table (``columns``: only those are decoded);
    :class:`IndexUnavailable` naming ``key`` when it does not parse."""
    import pyarrow.parquet as pq

    want = _schema(columns)
    try:
        f = pq.ParquetFile(io.BytesIO(data))
        if f.schema_arrow.names != _schema().names:
            raise ValueError(f"columns {f.schema_arrow.names}")
        return f.read(columns=want.names).cast(want)
    except Exception as e:  # any parse failure of a lake object is a corrupt index file
        raise IndexUnavailable(f"lake index file {key!r} is corrupt ({type(e).__name__}: {e})") from None


def _mask(table: Any, q: DemoQuery) -> Any:
    """Rows of ``table`` that may match ``q`` (the same tests as :meth:`DemoQuery.matches`)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    mask = pa.array([True] * table.num_rows)
    for col, want in (("tile", q.tile), ("site", q.site), ("demonstrator", q.demonstrator)):
        if want is not None:
            mask = pc.and_(mask, pc.fill_null(pc.equal(table[col], want), False))
    if q.demo_ids:
        ids = [pc.starts_with(table["demo_id"], p) for p in q.demo_ids]
        hit = ids[0]
        for h in ids[1:]:
            hit = pc.or_(hit, h)
        mask = pc.and_(mask, hit)
    if q.near is not None:
        r = q.radius if q.radius is not None else DEFAULT_RADIUS_M
        d2 = None
        for col, v in zip(("x", "y", "z"), q.near, strict=True):
            term = pc.power(pc.subtract(table[col], float(v)), 2)
            d2 = term if d2 is None else pc.add(d2, term)
        mask = pc.and_(mask, pc.fill_null(pc.less_equal(d2, float(r) ** 2 * (1 + 1e-12)), False))
    return mask


def _merge(rows: Iterable[dict[str, Any]]) -> list[DemoRecord]:
    """One record per demo id (the row with the newest ``pushed_at``), sorted by demo id. Rows
    become records as they come, so only one record per demo is held, never every row."""
    best: dict[str, tuple[str, DemoRecord]] = {}
    for row in rows:
        stamp = row["pushed_at"] or ""
        old = best.get(row["demo_id"])
        if old is None or stamp > old[0]:
            best[row["demo_id"]] = (stamp, _record(row))
    return [best[k][1] for k in sorted(best)]


def _rows(table: Any) -> Iterator[dict[str, Any]]:
    """The rows of ``table`` as dicts, 10,000 at a time (not all at once)."""
    for batch in table.to_batches(max_chunksize=10_000):
        yield from batch.to_pylist()


def _select(table: Any, query: DemoQuery | None) -> list[DemoRecord]:
    import pyarrow.compute as pc

    if query is not None:
        ids = pc.unique(table.filter(_mask(table, query))["demo_id"])
        table = table.filter(pc.is_in(table["demo_id"], value_set=ids))
    records = _merge(_rows(table))
    return [r for r in records if query is None or query.matches(r)]


def compact(
    store: ObjectStore,
    load: Callable[[], Sequence[DemoRecord]] | None = None,
    replace: bool = False,
) -> int | None:
    """Merge the newest generation, the uncovered segments and the records ``load()`` returns into
    generation + 1; with ``replace``, the new generation holds exactly ``load()``'s records (a
    rebuild). Returns the generation written, or None when a concurrent compactor won that
    generation. Files only old generations need are removed.

    The index is listed before ``load`` runs: a segment listed (and so covered) was written after
    its records' metadata, which ``load`` (the metadata JSON, read after) therefore holds."""
    snap, etags = snapshot(store)
    extra = list(load()) if load is not None else []
    if replace:
        merged = _merge(_row(r) for r in extra)
    else:
        table = _table(store, [*snap.compacted, *snap.uncovered], etags)
        merged = _merge(itertools.chain(_rows(table), (_row(r) for r in extra)))
    gen = snap.generation + 1
    key = f"{COMPACTED}{gen:010d}-{uuid.uuid4().hex[:12]}.parquet"
    store.put_bytes(key, encode(merged))
    doc = {
        "compacted": [key],
        "covers": list(snap.segments),
        "records": len(merged),
        "written_at": _now_tag(),
    }
    if not store.put_bytes(f"{GENERATIONS}{gen:010d}.json", json.dumps(doc, indent=1).encode()):
        store.delete(key)
        return None
    _prune(store, gen)
    return gen


def add(store: ObjectStore, records: Sequence[DemoRecord], load: Callable[[], Sequence[DemoRecord]]) -> None:
    """Index ``records`` just pushed (their metadata is written): a new segment, or, in a lake
    without an index, a first generation built from ``load()`` (every metadata JSON, so a lake
    written before the index gets a complete one, never a partial one)."""
    if not records:
        return
    snap, _ = snapshot(store)
    if not snap.empty:
        append(store, records)
        if len(snap.uncovered) + 1 >= COMPACT_AT:
            maybe_compact(store)
        return
    for _ in range(10):  # bounded: retries only while other pushers win the first generations
        if compact(store, load) is not None:
            return
    append(store, records)  # the generations others wrote cover their records; ours are here


def _prune(store: ObjectStore, gen: int) -> None:
    """Remove what only generation ``gen - KEEP_GENERATIONS`` and older need: the segments it covers
    and its compacted files (a reader still on a newer generation has what it reads)."""
    old_gen = gen - KEEP_GENERATIONS
    if old_gen < 1:
        return
    try:
        old = json.loads(store.get_bytes(f"{GENERATIONS}{old_gen:010d}.json"))
        newer = json.loads(store.get_bytes(f"{GENERATIONS}{old_gen + 1:010d}.json"))
    except (ObjectNotFound, ValueError):
        return
    keep = set(newer.get("compacted", []))
    for key in [*old.get("covers", []), *old.get("compacted", [])]:
        if key not in keep:
            store.delete(str(key))


def reindex(store: ObjectStore, load: Callable[[], Sequence[DemoRecord]]) -> int:
    """Rebuild the index from ``load()`` (the metadata JSON, :func:`hil.lake.catalog.json_records`):
    a new generation holding exactly those records, covering every segment present when it
    started. Returns its number."""
    for _ in range(10):  # bounded: a rebuild retries only while other compactors win generations
        gen = compact(store, load, replace=True)
        if gen is not None:
            return gen
    raise IndexUnavailable(f"{store.url}: could not write a new index generation (ten tries lost)")
