"""Bounded-memory assembly: the ingested table streamed in batches of whole demos, and the dataset's
segments written as they are made.

Memory is bounded by the batch (``batch_demos`` demos) and by what assembly keeps per demo (its task,
transform and sequence), not by the size of the lake:

- :func:`scan` reads three columns of ``trajectories.parquet`` once (demo id, primitive label,
  collision flag) in record batches: which selected demos have samples, which are poor, which are
  labelled.
- :func:`demo_batches` yields the rows of the wanted demos, ``batch_demos`` whole demos at a time,
  in file order. Ingest writes each demo's rows contiguously and in time order; a table that is not
  (a demo whose rows are split, or out of time order) raises :class:`NotStreamable` and the caller
  reads it whole and sorts it instead.
- :class:`SegmentSink` takes each batch's segments: the first batch stays in memory, from the
  second on every batch is a row group of ``segments.parquet`` on disk. Per-primitive counts,
  means and spreads are combined across batches (Chan et al.'s pairwise update), and with a single
  batch they are exactly pandas' own, so a small dataset is byte-identical to one built in memory.
"""

from __future__ import annotations

import io
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

READ_ROWS = 262_144  # rows per record batch read from the ingested table


class NotStreamable(Exception):
    """The ingested table does not keep each demo's rows together and in time order."""


@dataclass
class Scan:
    """Per selected demo: has samples, any collision flag, any primitive label."""

    present: set[str] = field(default_factory=set)
    poor: set[str] = field(default_factory=set)
    labelled: set[str] = field(default_factory=set)


def scan(traj_path: Path, ids: Sequence[str]) -> Scan:
    """One pass over three columns of ``traj_path`` for the demos ``ids``."""
    import pyarrow as pa
    import pyarrow.compute as pc

    want = set(ids)
    out = Scan()
    for batch in record_batches(traj_path, ["demo_id", "primitive", "collision"]):
        b = _wanted(batch, want)
        if b is None:
            continue
        d = b.column("demo_id")
        out.present.update(pc.unique(d).to_pylist())
        coll = pc.fill_null(pc.cast(b.column("collision"), pa.bool_()), False)
        out.poor.update(pc.unique(d.filter(coll)).to_pylist())
        prim = pc.fill_null(pc.cast(b.column("primitive"), pa.string()), "")
        out.labelled.update(pc.unique(d.filter(pc.not_equal(prim, ""))).to_pylist())
    return out


def record_batches(path: Path, columns: Sequence[str]) -> Iterator[Any]:
    """The record batches (up to ``READ_ROWS`` rows) of ``columns`` of a Parquet file, one row group
    after another. A single ``iter_batches`` over every row group keeps about 1 MB per row group and
    column alive until it ends (pyarrow 26: 0.5 GB of a 150,000-demo table); one call per row group
    frees each group's buffers before the next is read."""
    import pyarrow.parquet as pq

    with pq.ParquetFile(path) as pf:
        for g in range(pf.metadata.num_row_groups):
            yield from pf.iter_batches(batch_size=READ_ROWS, row_groups=[g], columns=list(columns))


def _wanted(batch: Any, want: set[str]) -> Any | None:
    """The rows of a record batch whose demo is in ``want`` (``None`` if none is). The batch's few
    distinct ids are looked up in ``want``, so the cost follows the batch, not the selection."""
    import pyarrow as pa
    import pyarrow.compute as pc

    col = batch.column("demo_id")
    present = pc.unique(col).to_pylist()
    keep = [d for d in present if d in want]
    if not keep:
        return None
    if len(keep) == len(present):
        return batch
    return batch.filter(pc.is_in(col, value_set=pa.array(keep, type=pa.string())))


def read_demos(traj_path: Path, ids: Sequence[str], columns: Sequence[str]) -> pd.DataFrame:
    """The rows of a few demos ``ids`` (whole table filtered on read)."""
    return pd.read_parquet(traj_path, columns=list(columns), filters=[("demo_id", "in", list(ids))])


def demo_batches(
    traj_path: Path, ids: set[str], columns: Sequence[str], batch_demos: int
) -> Iterator[pd.DataFrame]:
    """Rows of the demos ``ids``, ``batch_demos`` whole demos per frame, in file order (module doc)."""
    done: set[str] = set()
    pending: list[pd.DataFrame] = []
    for batch in record_batches(traj_path, columns):
        b = _wanted(batch, ids)
        if b is None:
            continue
        pending.append(b.to_pandas())
        frame = pd.concat(pending, ignore_index=True) if len(pending) > 1 else pending[0]
        d = frame["demo_id"].to_numpy()
        starts = np.flatnonzero(np.r_[True, d[1:] != d[:-1]])
        # All demos but the last are complete (the last may go on in the next record batch); a
        # record batch may complete several batches of demos.
        first = 0
        while len(starts) - 1 - first >= batch_demos:
            a, z = int(starts[first]), int(starts[first + batch_demos])
            yield _checked(frame.iloc[a:z].reset_index(drop=True), done)
            first += batch_demos
        pending = [frame.iloc[int(starts[first]) :].reset_index(drop=True) if first else frame]
    if pending and len(pending[0]):
        yield _checked(pending[0], done)


def _checked(frame: pd.DataFrame, done: set[str]) -> pd.DataFrame:
    """``frame`` if its demos are contiguous, new and in time order, else :class:`NotStreamable`."""
    d = frame["demo_id"].to_numpy()
    t = frame["t"].to_numpy()
    change = d[1:] != d[:-1]
    uniques = pd.unique(d)
    if int(change.sum()) + 1 != len(uniques) or not bool(np.all(change | (t[1:] > t[:-1]))):
        raise NotStreamable("demo rows are not contiguous and time-ordered")
    if done.intersection(uniques.tolist()):
        raise NotStreamable("a demo's rows are split")
    done.update(uniques.tolist())
    return frame


@dataclass
class _Moments:
    n: int
    mean: np.ndarray
    m2: np.ndarray  # sum of squared deviations


class SegmentSink:
    """Collects a dataset's segments batch by batch (module docstring); ``path`` is where
    ``segments.parquet`` goes once there is more than one batch."""

    def __init__(self, path: Path, columns: Sequence[str]) -> None:
        self.path = Path(path)
        self.columns = list(columns)
        self.first: pd.DataFrame | None = None
        self.batches = 0
        self.segments = 0
        self.sequences: dict[str, list[str]] = {}
        self._single: dict[str, tuple[int, pd.Series, pd.Series]] | None = None
        self._moments: dict[str, _Moments] = {}
        self._writer: Any = None
        self._schema: Any = None

    def add(self, segs: pd.DataFrame) -> None:
        """Take one batch's segments (its demos appear in no other batch)."""
        self.segments += int(segs[["demo_id", "seg"]].drop_duplicates().shape[0])
        seq = segs[segs["step"] == 0].groupby("demo_id", sort=False)["primitive"].agg(list)
        self.sequences.update({str(k): [str(p) for p in v] for k, v in seq.items()})
        self._add_moments(segs)
        if self.batches == 0:
            self.first = segs
        else:
            if self._writer is None:
                assert self.first is not None
                self._open(self.first)
                self.first = None
            self._write(segs)
        self.batches += 1

    def _open(self, first: pd.DataFrame) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pandas(first, preserve_index=False)
        self._schema = table.schema
        self._writer = pq.ParquetWriter(self.path, self._schema, compression="snappy")
        self._writer.write_table(table)

    def _write(self, segs: pd.DataFrame) -> None:
        import pyarrow as pa

        self._writer.write_table(pa.Table.from_pandas(segs, schema=self._schema, preserve_index=False))

    def _add_moments(self, segs: pd.DataFrame) -> None:
        g = segs.groupby("primitive")[self.columns]
        mean, std, count = g.mean(), g.std(ddof=0), segs.groupby("primitive").size()
        if self.batches == 0:
            self._single = {str(p): (int(count[p]), mean.loc[p], std.loc[p]) for p in mean.index}
        for p in mean.index:
            n_b = int(count[p])
            mean_b = mean.loc[p].to_numpy(dtype=float)
            m2_b = (std.loc[p].to_numpy(dtype=float) ** 2) * n_b
            old = self._moments.get(str(p))
            if old is None:
                self._moments[str(p)] = _Moments(n_b, mean_b, m2_b)
                continue
            n = old.n + n_b
            delta = mean_b - old.mean
            self._moments[str(p)] = _Moments(
                n, old.mean + delta * (n_b / n), old.m2 + m2_b + delta**2 * (old.n * n_b / n)
            )

    def stats(self, features: Sequence[str], context: Sequence[str]) -> dict[str, Any]:
        """Per primitive ``n_steps`` and mean/std of features and context (as ``stats.json``)."""
        out: dict[str, Any] = {}
        if self.batches == 1 and self._single is not None:
            for p, (n, mean, std) in sorted(self._single.items()):
                out[p] = _stat(
                    n,
                    features,
                    context,
                    {c: float(mean[c]) for c in self.columns},
                    {c: float(std[c]) for c in self.columns},
                )
            return out
        for p, m in sorted(self._moments.items()):
            std = np.sqrt(m.m2 / m.n)
            out[p] = _stat(
                m.n,
                features,
                context,
                dict(zip(self.columns, map(float, m.mean), strict=True)),
                dict(zip(self.columns, map(float, std), strict=True)),
            )
        return out

    def finish(self, empty: pd.DataFrame) -> bytes | Path:
        """``segments.parquet``: its bytes (one batch, or ``empty`` when there was none), or the
        file written on disk."""
        if self._writer is not None:
            self._writer.close()
            return self.path
        frame = self.first if self.first is not None else empty
        buf = io.BytesIO()
        frame.to_parquet(buf, index=False)
        return buf.getvalue()


def _stat(
    n: int, features: Sequence[str], context: Sequence[str], mean: dict[str, float], std: dict[str, float]
) -> dict[str, Any]:
    return {"n_steps": n, "features": list(features), "context": list(context), "mean": mean, "std": std}
