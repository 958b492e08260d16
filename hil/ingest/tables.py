"""The ingest entry points: a bag -> its canonical table, metadata row and quality report; many bags
-> ``trajectories.parquet``, ``demos.parquet`` and ``quality.json``.

Table columns (:data:`COLUMNS`): ``demo_id`` (sha256 of the bag), ``t`` (s from the first kept sample),
``x, y, z`` (m) and ``qx, qy, qz, qw`` (unit, scalar-last) as recorded, ``primitive`` and ``collision``
(latest event at or before the sample's bag time), ``frame`` (the frame the message names). One
demos row per bag (source, stream, time base, rate, start, task fields); one quality report per input
(what was read, fixed, dropped and why). Files are written all-or-nothing.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from hil.ingest.bagfiles import IngestError, open_reader, sha256_of_bag, storage_of
from hil.ingest.cleaning import _Clean, choose_time, clean, label_latest, timing_report
from hil.ingest.reading import _Raw, _read
from hil.ingest.streams import PoseStream, choose_stream

COLUMNS = ["demo_id", "t", "x", "y", "z", "qx", "qy", "qz", "qw", "primitive", "collision", "frame"]


@dataclass
class IngestResult:
    """One ingested bag: ``table`` (canonical columns, see COLUMNS), ``meta`` (one demos row), ``report``."""

    table: pd.DataFrame
    meta: dict[str, Any]
    report: dict[str, Any]


@dataclass
class IngestSummary:
    """An ``ingest_many`` call: the demos row of each good file (tables are on disk, not kept),
    errors by input path, quality reports, files written."""

    demos: list[dict[str, Any]]
    errors: dict[str, str]
    reports: list[dict[str, Any]]
    outputs: dict[str, Path]

    @property
    def ok(self) -> bool:
        """True when every input ingested."""
        return not self.errors


def _task_fields(task: dict[str, Any] | None) -> dict[str, Any]:
    """Task JSON -> tile, location_x/y/z, site, demonstrator, n_cells, recorded_at (None when absent).

    Keys are looked up at the top level and in a nested ``"task"`` object; ``location`` may be a list
    of three numbers or given as ``location_x/y/z``.
    """
    out: dict[str, Any] = dict.fromkeys(
        ["tile", "location_x", "location_y", "location_z", "site", "demonstrator", "n_cells", "recorded_at"]
    )
    if not task:
        return out
    scopes = [task] + ([task["task"]] if isinstance(task.get("task"), dict) else [])

    def look(key: str) -> Any:
        return next((s[key] for s in scopes if s.get(key) is not None), None)

    loc = look("location")
    if isinstance(loc, (list, tuple)) and len(loc) == 3:
        out["location_x"], out["location_y"], out["location_z"] = (float(v) for v in loc)
    for axis in "xyz":
        if (v := look(f"location_{axis}")) is not None:
            out[f"location_{axis}"] = float(v)
    for key in ("tile", "site", "demonstrator", "recorded_at"):
        if (v := look(key)) is not None:
            out[key] = str(v)
    if (v := look("n_cells")) is not None:
        out["n_cells"] = int(v)
    return out


def _iso_utc(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, tz=UTC).isoformat()


def ingest_bag(
    path: Path, topic: str | None = None, field: str | None = None, child_frame: str | None = None
) -> IngestResult:
    """Read one bag into the canonical trajectory table, its demos-metadata row and a quality report.

    ``topic``: the pose topic (default: ``/dtec/tile/pose``, else the pose stream with most messages).
    ``field``: dotted path to the pose inside a custom message. ``child_frame``: the TF child to take
    (default: the most frequent on the topic). Table times ``t`` are seconds from the first kept
    sample; poses as recorded (metres, quaternions xyzw, unit). Raises IngestError (NoPoseStreamError
    when the bag holds no pose stream) naming the file and the reason.
    """
    path = Path(path)
    storage = storage_of(path)
    demo_id = sha256_of_bag(path)
    stream, others, raw, topics = _read_stream(path, topic, field, child_frame)
    time_ns, time_source, why = choose_time(raw.header_ns, raw.bag_ns)
    c = _clean_samples(path, stream, raw, time_ns)
    table = _table(demo_id, c, raw)
    timing = timing_report(c.time_ns)
    bag = _Bag(path, storage, demo_id, stream, others, topics, raw, time_source, why, c, table, timing)
    return IngestResult(table, _meta(bag), _report(bag, topic))


@dataclass
class _Bag:
    """One bag read, cleaned and tabled: what its quality report and demos row are made from."""

    path: Path
    storage: str
    demo_id: str
    stream: PoseStream
    others: list[str]
    topics: dict[str, int]
    raw: _Raw
    time_source: str
    why: str
    clean: _Clean
    table: pd.DataFrame
    timing: dict[str, Any]

    @property
    def position_only(self) -> bool:
        return self.stream.field.kind == "position"

    @property
    def duration_s(self) -> float:
        return float(self.table["t"].iloc[-1])


def _read_stream(
    path: Path, topic: str | None, field: str | None, child_frame: str | None
) -> tuple[PoseStream, list[str], _Raw, dict[str, int]]:
    """One pass over the bag: the pose stream taken, the other pose topics, its raw samples and the
    message count of every topic."""
    reader = open_reader(path)
    try:
        stream, others = choose_stream(reader, path, topic, field)
        raw = _read(reader, path, stream, child_frame)
        topics = {t: i.msgcount for t, i in reader.topics.items()}
    finally:
        reader.close()
    return stream, others, raw, topics


def _clean_samples(path: Path, stream: PoseStream, raw: _Raw, time_ns: NDArray[np.int64]) -> _Clean:
    """The cleaned samples on the time base ``time_ns (n,)``; IngestError when none is usable."""
    c = clean(time_ns, raw.bag_ns, raw.pose, raw.frames, stream.field.kind == "position")
    if len(c.time_ns) == 0:
        raise IngestError(
            f"{path}: {stream.topic} has no usable pose samples ({len(raw.bag_ns)} read; dropped: "
            f"{c.counts['nan_rows']} NaN/inf, {c.counts['zero_poses']} all-zero, {c.counts['zero_quaternions']} zero quaternions)"
        )
    return c


def _table(demo_id: str, c: _Clean, raw: _Raw) -> pd.DataFrame:
    """The canonical trajectory table (columns :data:`COLUMNS`) of the cleaned samples."""
    # Events carry only bag time, so labels are aligned on each sample's bag time (the same clock).
    primitive = label_latest(c.bag_ns, raw.primitives, "").astype(str)
    collision = label_latest(c.bag_ns, raw.collisions, False).astype(bool)
    return pd.DataFrame(
        {
            "demo_id": demo_id,
            "t": (c.time_ns - c.time_ns[0]).astype(np.float64) / 1e9,
            **{k: c.pose[:, j] for j, k in enumerate(["x", "y", "z", "qx", "qy", "qz", "qw"])},
            "primitive": primitive,
            "collision": collision,
            "frame": c.frames.astype(str),
        },
        columns=COLUMNS,
    )


def _notes(bag: _Bag, topic: str | None) -> list[str]:
    """The report's notes: the reader's, then position-only, bag-time and topic-choice notes."""
    notes = list(bag.raw.notes)
    if bag.position_only:
        notes.append("position only: orientation set to identity")
    if bag.time_source == "bag" and bag.raw.header_ns is not None:
        notes.append(f"bag time used: {bag.why}")
    if topic is None:
        notes.append(f"took topic {bag.stream.topic!r}; other pose topics: {bag.others or 'none'}")
    return notes


def _report(bag: _Bag, topic: str | None) -> dict[str, Any]:
    """The bag's quality report (one ``inputs`` entry of quality.json); ``topic`` as asked for."""
    raw, stream = bag.raw, bag.stream
    return {
        "source": str(bag.path),
        "ok": True,
        "demo_id": bag.demo_id,
        "storage": bag.storage,
        "topic": stream.topic,
        "msgtype": stream.msgtype,
        "field": stream.field.path,
        "child_frame": raw.child_frame,
        "child_frames": raw.child_frames or None,
        "other_pose_topics": bag.others,
        "topics": bag.topics,
        "position_only": bag.position_only,
        "time_source": bag.time_source,
        "time_source_reason": bag.why,
        "n_messages": len(raw.bag_ns),
        "n_samples": len(bag.table),
        "duration_s": bag.duration_s,
        **bag.timing,
        **bag.clean.counts,
        "collision_share": float(np.mean(bag.table["collision"].to_numpy())),
        "primitives": [name for _, name in sorted(raw.primitives, key=lambda e: e[0])],
        "notes": _notes(bag, topic),
    }


def _meta(bag: _Bag) -> dict[str, Any]:
    """The bag's row of demos.parquet."""
    raw, stream, start_ns = bag.raw, bag.stream, int(bag.clean.time_ns[0])
    return {
        "demo_id": bag.demo_id,
        "source": str(bag.path.resolve()),
        "file_name": bag.path.name,
        "storage": bag.storage,
        "topic": stream.topic,
        "msgtype": stream.msgtype,
        "field": stream.field.path,
        "child_frame": raw.child_frame,
        "time_source": bag.time_source,
        "position_only": bag.position_only,
        "n_samples": len(bag.table),
        "duration_s": bag.duration_s,
        "rate_hz": bag.timing["rate_hz"],
        "start_time_ns": start_ns,
        "start_time": _iso_utc(start_ns),
        **_task_fields(raw.task),
        "task_json": json.dumps(raw.task, sort_keys=True) if raw.task is not None else None,
    }


def read_bag(
    path: Path, topic: str | None = None, field: str | None = None, child_frame: str | None = None
) -> pd.DataFrame:
    """Just the canonical trajectory table of one bag (``ingest_bag(...).table``; columns: COLUMNS)."""
    return ingest_bag(path, topic=topic, field=field, child_frame=child_frame).table


_DEMO_DTYPES: dict[str, Any] = {
    "child_frame": "str",
    "rate_hz": "float64",
    "tile": "str",
    "location_x": "float64",
    "location_y": "float64",
    "location_z": "float64",
    "site": "str",
    "demonstrator": "str",
    "n_cells": "Int64",
    "recorded_at": "str",
    "task_json": "str",
}


def _write_tables(files: dict[Path, Callable[[Path], object]]) -> None:
    """Write every file to a temporary sibling first, then rename them into place one after the
    other: a failure while writing leaves every previous file as it was."""
    from hil.io import remove_stale_temporaries

    tmps: dict[Path, Path] = {}
    try:
        for path, write in files.items():
            remove_stale_temporaries(path)
            tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
            tmps[path] = tmp
            write(tmp)
        for path, tmp in tmps.items():
            os.replace(tmp, path)
    finally:
        for tmp in tmps.values():
            tmp.unlink(missing_ok=True)


def ingest_one(
    path: Path, topic: str | None = None, field: str | None = None, child_frame: str | None = None
) -> IngestResult | str:
    """One bag of :func:`ingest_many`: its result, or the one-line reason it could not be ingested
    (a pure function of the file: the unit a task runner spreads over workers)."""
    p = Path(path)
    try:
        return ingest_bag(p, topic=topic, field=field, child_frame=child_frame)
    except (IngestError, OSError) as e:
        return str(e) if str(p) in str(e) else f"{p}: {e}"


def ingest_many(
    paths: list[Path],
    out_dir: Path,
    topic: str | None = None,
    field: str | None = None,
    child_frame: str | None = None,
) -> IngestSummary:
    """Ingest every bag and write ``out_dir/{trajectories.parquet, demos.parquet, quality.json}``.

    A bad file is recorded in ``errors`` (path -> reason) and in quality.json; the good ones are still
    written. The same bag given twice (same sha256) is kept once. When no file ingests, nothing is
    written, so earlier good outputs survive.
    """
    outcomes = [ingest_one(Path(p), topic, field, child_frame) for p in paths]
    return write_ingested([Path(p) for p in paths], outcomes, Path(out_dir))


def write_ingested(paths: list[Path], outcomes: Iterable[IngestResult | str], out_dir: Path) -> IngestSummary:
    """Combine the outcomes of :func:`ingest_one` for ``paths`` (in their order) and write the
    tables, as :func:`ingest_many` describes.

    ``outcomes`` may be a generator: each table goes to disk as it comes (:class:`_TrajectoryWriter`)
    and is let go of, so memory holds one row group, not the whole ingest. The files appear only once
    every outcome is in.
    """
    out_dir = Path(out_dir)
    traj_path = out_dir / "trajectories.parquet"
    metas: list[dict[str, Any]] = []
    reports: list[dict[str, Any]] = []
    errors: dict[str, str] = {}
    seen: dict[str, str] = {}
    writer: _TrajectoryWriter | None = None
    try:
        for p, res in zip(paths, outcomes, strict=True):
            if isinstance(res, str):
                errors[str(p)] = res
                reports.append({"source": str(p), "ok": False, "error": res})
                continue
            if res.meta["demo_id"] in seen:
                res.report["notes"].append(f"same content as {seen[res.meta['demo_id']]}: not written twice")
                reports.append(res.report)
                continue
            if writer is None:
                from hil.io import remove_stale_temporaries

                out_dir.mkdir(parents=True, exist_ok=True)
                remove_stale_temporaries(traj_path)
                writer = _TrajectoryWriter(traj_path.with_name(f".{traj_path.name}.tmp-{os.getpid()}-rows"))
            writer.add(res.table)
            seen[res.meta["demo_id"]] = str(p)
            metas.append(res.meta)
            reports.append(res.report)
        if writer is None:  # nothing ingested: earlier outputs stay as they are
            return IngestSummary(metas, errors, reports, {})
        writer.close()
        # Fixed dtypes, so a batch whose bags all lack a task still writes numeric/string columns.
        demos = pd.DataFrame(metas).astype(_DEMO_DTYPES)
        quality = {"n_ok": len(reports) - len(errors), "n_failed": len(errors), "inputs": reports}
        outputs = {
            "trajectories": traj_path,
            "demos": out_dir / "demos.parquet",
            "quality": out_dir / "quality.json",
        }
        rows = writer.path
        _write_tables(
            {
                outputs["trajectories"]: lambda f: os.replace(rows, f),
                outputs["demos"]: lambda f: demos.to_parquet(f, index=False),
                outputs["quality"]: lambda f: f.write_text(
                    json.dumps(quality, indent=2, default=_json_default)
                ),
            }
        )
    finally:
        if writer is not None:
            writer.discard()
    return IngestSummary(metas, errors, reports, outputs)


ROW_GROUP_ROWS = 131_072  # a row group of trajectories.parquet is cut after the demo that reaches this

_TRAJECTORY_SCHEMA_FIELDS: list[tuple[str, str]] = [
    ("demo_id", "string"),
    ("t", "float64"),
    *((k, "float64") for k in ("x", "y", "z", "qx", "qy", "qz", "qw")),
    ("primitive", "string"),
    ("collision", "bool"),
    ("frame", "string"),
]


class _TrajectoryWriter:
    """``trajectories.parquet`` written demo by demo to ``path`` (a temporary): each demo's rows
    contiguous and in time order, whole demos per row group (cut once it holds ROW_GROUP_ROWS rows),
    one fixed schema. Assembly streams it back in batches of whole demos (:mod:`hil.federated.stream`).

    One file rather than a file per demo: a lake of 150,000 demos would otherwise be 150,000 small
    files to list and open; row groups give the same unit of reading without that cost.
    """

    def __init__(self, path: Path) -> None:
        import pyarrow as pa

        self.path = path
        self.schema = pa.schema([pa.field(n, pa.type_for_alias(t)) for n, t in _TRAJECTORY_SCHEMA_FIELDS])
        self._pending: list[pd.DataFrame] = []
        self._rows = 0
        self._writer: Any = None

    def add(self, table: pd.DataFrame) -> None:
        self._pending.append(table)
        self._rows += len(table)
        if self._rows >= ROW_GROUP_ROWS:
            self._flush()

    def _flush(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        frame = pd.concat(self._pending, ignore_index=True) if len(self._pending) > 1 else self._pending[0]
        table = pa.Table.from_pandas(frame[COLUMNS], schema=self.schema, preserve_index=False)
        if self._writer is None:
            self._writer = pq.ParquetWriter(self.path, table.schema, compression="snappy")
        self._writer.write_table(table, row_group_size=len(frame))
        self._pending, self._rows = [], 0

    def close(self) -> None:
        if self._pending:
            self._flush()
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def discard(self) -> None:
        """Close and remove the temporary (a no-op once it has been moved into place)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        self.path.unlink(missing_ok=True)


def quality_dict(summary: IngestSummary) -> dict[str, Any]:
    """The quality.json content of a summary (JSON-serialisable)."""
    quality: dict[str, Any] = json.loads(
        json.dumps(
            {
                "n_ok": len(summary.reports) - len(summary.errors),
                "n_failed": len(summary.errors),
                "inputs": summary.reports,
            },
            default=_json_default,
        )
    )
    return quality


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
