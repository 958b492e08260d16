"""Datasets as the train stage reads them: per primitive the segments and their contexts, per demo the
primitive sequence and the sequencer's observations, and the pools sequencers learn from.

Frames and units: every segment is in its target cell's frame (:mod:`hil.task`), poses ``(7,)``
``(x, y, z, qx, qy, qz, qw)`` in metres, quaternions scalar-last. A primitive's context is
:func:`hil.skills.policy.primitive_context` ``[tile side, start pose (7), strategy one-hot]``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.skills.policy import observation, primitive_context
from hil.skills.strategies import DEFAULT_PRIMITIVES as DEFAULT_STRATEGY_PRIMITIVES
from hil.skills.strategies import find_strategies, one_hot

Array = NDArray[np.float64]
POSE_COLS = ["x", "y", "z", "qx", "qy", "qz", "qw"]
SEGMENT_COLS = ["demo_id", "seg", "primitive", "cell", "step", "duration_s", "tile_side", *POSE_COLS]


@dataclass
class PrimitiveData:
    """All segments of one primitive: ``trajs (n, n_steps, 7)`` cell frame, ``context (n, 8)``,
    ``demo_ids (n,)``, ``durations (n,)`` s."""

    name: str
    trajs: Array
    context: Array
    demo_ids: NDArray[np.str_]
    durations: Array


@dataclass
class Dataset:
    """A federated dataset as assembled by ``hil.federated`` (see docs/contracts.md)."""

    name: str
    path: Path
    primitives: dict[str, PrimitiveData]
    demo_ids: list[str]
    sequences: list[list[str]]
    features: list[Array]  # per demo (len(sequence) + 1, 2): see hil.skills.policy.observation
    manifest: dict[str, Any]
    stats: dict[str, Any]
    strategies: dict[str, int] = field(default_factory=dict)  # demo id -> demonstrated strategy
    n_strategies: int = 1

    @property
    def content_hash(self) -> str:
        """The dataset manifest's ``content_hash`` (``unknown`` if absent)."""
        return str(self.manifest.get("content_hash", "unknown"))

    @property
    def calibration_id(self) -> str:
        """The calibration the dataset was assembled with (``unknown`` if absent)."""
        return str(self.manifest.get("calibration_id", "unknown"))


def load_dataset(
    directory: str | Path,
    name: str | None = None,
    strategy_primitives: Sequence[str] = DEFAULT_STRATEGY_PRIMITIVES,
    strategy_threshold_m: float = 0.15,
) -> Dataset:
    """Read ``segments.parquet``, ``demos.parquet``, ``stats.json``, ``manifest.json`` from ``directory``.

    Errors name the file and the problem (missing file or columns, ragged segments, a demo whose
    ``sequence`` disagrees with its segments). Demos are grouped into demonstrated strategies
    (:func:`hil.skills.strategies.find_strategies` over ``strategy_primitives``, cut at
    ``strategy_threshold_m``); each context ends with the one-hot of its demo's strategy.
    """
    d = Path(directory)
    seg, demos, n_steps = read_tables(d)
    manifest = read_json(d / "manifest.json")
    stats = read_json(d / "stats.json") if (d / "stats.json").is_file() else {}
    demo_ids, sequences, features, rows, segments = _demos(d, seg, demos, n_steps)
    strategies = find_strategies(segments, strategy_primitives, strategy_threshold_m)
    n_strategies = max(strategies.values(), default=0) + 1
    prims = {prim: _primitive(prim, rs, strategies, n_strategies) for prim, rs in rows.items()}
    return Dataset(
        name or d.name, d, prims, demo_ids, sequences, features, manifest, stats, strategies, n_strategies
    )


def read_tables(d: Path) -> tuple[Any, Any, int]:
    """The dataset's segments (sorted) and demos tables, checked, and the steps per segment."""
    import pandas as pd

    for f in ("segments.parquet", "demos.parquet", "manifest.json"):
        if not (d / f).is_file():
            raise FileNotFoundError(f"{d / f}: missing dataset file (run `hil assemble` first)")
    seg = pd.read_parquet(d / "segments.parquet")
    missing = [c for c in SEGMENT_COLS if c not in seg.columns]
    if missing:
        raise ValueError(f"{d / 'segments.parquet'}: missing columns {missing}")
    if seg.empty:
        raise ValueError(f"{d / 'segments.parquet'}: no rows")
    demos = pd.read_parquet(d / "demos.parquet")
    if "demo_id" not in demos.columns:
        raise ValueError(f"{d / 'demos.parquet'}: missing column 'demo_id'")
    seg = seg.sort_values(["demo_id", "seg", "step"], kind="stable")
    steps = seg.groupby(["demo_id", "seg"]).size()
    if steps.nunique() != 1:
        raise ValueError(
            f"{d / 'segments.parquet'}: segments have differing step counts {sorted(steps.unique())}"
        )
    return seg, demos, int(steps.iloc[0])


_Row = tuple[Array, float, str, float]  # trajectory (n_steps, 7), tile side, demo id, duration


def _demos(
    d: Path, seg: Any, demos: Any, n_steps: int
) -> tuple[list[str], list[list[str]], list[Array], dict[str, list[_Row]], dict[str, dict[str, Array]]]:
    """Per demo (in the demos table's order): its sequence, sequencer observations and segments;
    per primitive, its rows; per demo, its first segment of each primitive (for the strategies)."""
    rows: dict[str, list[_Row]] = {}
    segments: dict[str, dict[str, Array]] = {}
    sequences, features, demo_ids = [], [], []
    by_demo = {str(k): g for k, g in seg.groupby("demo_id", sort=False)}
    ids = demos["demo_id"].astype(str).tolist()
    first_row = {i: k for k, i in reversed(list(enumerate(ids)))}  # a demo's first row in the table
    order = [i for i in ids if i in by_demo]
    for demo_id in order:
        g = by_demo[demo_id]
        poses = g[POSE_COLS].to_numpy(float).reshape(-1, n_steps, 7)
        names = g["primitive"].to_numpy()[::n_steps].astype(str).tolist()
        side = float(g["tile_side"].iloc[0])
        durs = g["duration_s"].to_numpy(float)[::n_steps]
        row = demos.iloc[first_row[demo_id]]
        _check_sequence(d, demos, row, demo_id, names)
        n_cells = int(row["n_cells"]) if "n_cells" in demos.columns else int(g["cell"].max()) + 1
        obs = [observation(n_cells, poses[0, 0])] + [observation(n_cells, p[-1]) for p in poses]
        sequences.append(names)
        features.append(np.stack(obs))
        demo_ids.append(demo_id)
        segments[demo_id] = {}
        for prim, traj, dur in zip(names, poses, durs, strict=True):
            segments[demo_id].setdefault(prim, traj)
            rows.setdefault(prim, []).append((traj, side, demo_id, float(dur)))
    return demo_ids, sequences, features, rows, segments


def _check_sequence(d: Path, demos: Any, row: Any, demo_id: str, names: list[str]) -> None:
    """A demo's declared ``sequence`` (demos.parquet) must be the primitives of its segments."""
    declared = (
        json.loads(row["sequence"])
        if "sequence" in demos.columns and isinstance(row["sequence"], str)
        else names
    )
    if list(declared) != names:
        raise ValueError(
            f"{d / 'demos.parquet'}: demo {demo_id[:12]} sequence {declared} != its segments {names}"
        )


def _primitive(prim: str, rows: list[_Row], strategies: dict[str, int], n_strategies: int) -> PrimitiveData:
    """One primitive's arrays; each context ends with the one-hot of its demo's strategy."""
    contexts = [
        primitive_context(side, traj[0], one_hot(strategies[i], n_strategies)) for traj, side, i, _ in rows
    ]
    return PrimitiveData(
        prim,
        np.stack([r[0] for r in rows]),
        np.stack(contexts),
        np.array([r[2] for r in rows]),
        np.array([r[3] for r in rows]),
    )


@dataclass
class SequencePool:
    """Primitive sequences the sequencer learns from: a dataset's own demos first, then those of
    the ``train.sequencer_pool`` datasets not already in it (by demo id). ``sources`` maps each
    dataset drawn on to its content hash."""

    demo_ids: list[str]
    sequences: list[list[str]]
    features: list[Array]
    sources: dict[str, str] = field(default_factory=dict)

    @classmethod
    def of(cls, ds: Dataset, others: Sequence[Dataset] = ()) -> SequencePool:
        """``ds``'s demos, then every demo of ``others`` whose id is new."""
        ids, seqs, feats = (
            list(ds.demo_ids),
            list(ds.sequences),
            [np.ascontiguousarray(f) for f in ds.features],
        )
        seen = set(ids)
        for o in others:
            for i, s, f in zip(o.demo_ids, o.sequences, o.features, strict=True):
                if i not in seen:
                    seen.add(i)
                    ids.append(i)
                    seqs.append(s)
                    feats.append(np.ascontiguousarray(f))
        sources = {ds.name: ds.content_hash} | {o.name: o.content_hash for o in others}
        return cls(ids, seqs, feats, sources)

    def without(self, held: Sequence[str]) -> tuple[list[list[str]], list[Array]]:
        """Sequences and features of every demo not in ``held``."""
        out = set(held)
        keep = [k for k, i in enumerate(self.demo_ids) if i not in out]
        return [self.sequences[k] for k in keep], [self.features[k] for k in keep]


def load_sequence_pool(ds: Dataset, datasets_dir: str | Path, names: Sequence[str]) -> SequencePool:
    """:class:`SequencePool` of ``ds`` and the datasets ``names`` under ``datasets_dir/<name>/``
    (``ds`` itself is not read again). A pool dataset that is missing fails, naming its path."""
    others = [
        load_dataset(pool_dataset_dir(datasets_dir, n), n) for n in dict.fromkeys(names) if n != ds.name
    ]
    return SequencePool.of(ds, others)


def pool_dataset_dir(datasets_dir: str | Path, name: str) -> Path:
    """``datasets_dir/<name>``, or a FileNotFoundError saying the pool names a dataset not assembled."""
    d = Path(datasets_dir) / name
    if not (d / "manifest.json").is_file():
        raise FileNotFoundError(
            f"{d}: train.sequencer_pool names dataset {name!r}, which is not assembled here "
            "(run `hil assemble`, or leave it out of train.sequencer_pool)"
        )
    return d


def read_json(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON: {e}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a JSON object")
    return doc
