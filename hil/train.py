"""The ``train`` stage: learn the hierarchy per dataset, measure it, store it, track it.

Per dataset (``data/datasets/<name>/``, docs/contracts.md) and per primitive:

- the reactive VAE on all demos; its training (reconstruction) position RMSE in metres, as the
  paper reports it, and the same RMSE against epochs (the paper's Fig. 9 / Table 2);
- held-out RMSE by k-fold over demos (a demo's segments never sit on both sides), for the VAE and
  every baseline in :data:`hil.skills.MODELS`, beside the nearest-demonstration reference (each
  held-out segment against the closest training segment of the same primitive, both already in the
  target cell frame, i.e. after the task transform);
- the GRU sequencer's next-primitive accuracy on held-out demos, beside the HMM's; both learn from
  the dataset's demos and those of the ``train.sequencer_pool`` datasets (:class:`SequencePool`).

Outputs: the policy under ``<out>/<name>/`` (:class:`hil.skills.HILPolicy` files), pushed to the
lake under ``knowledge/<model_id>/``; ``data/metrics/train.json``; ``data/plots/train_error_vs_epochs.csv``;
one MLflow run per dataset with nested runs per primitive (through :mod:`hil.tracking`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil import paths
from hil.config import Params, TrainParams
from hil.io import atomic_write_text
from hil.parallel import Jobs, single_threaded
from hil.parallel import shutdown as shutdown_workers
from hil.skills.policy import MIRROR_DIMS, QUAT_SLICE, START_COLS, HILPolicy, observation, primitive_context
from hil.skills.policy import model_id as policy_model_id
from hil.skills.strategies import DEFAULT_PRIMITIVES as DEFAULT_STRATEGY_PRIMITIVES
from hil.skills.strategies import find_strategies, one_hot

Array = NDArray[np.float64]
POSE_COLS = ["x", "y", "z", "qx", "qy", "qz", "qw"]
SEGMENT_COLS = ["demo_id", "seg", "primitive", "cell", "step", "duration_s", "tile_side", *POSE_COLS]
EPOCH_GRID = (10, 20, 50, 100, 150, 200, 250, 300, 350, 400, 450, 500)
Progress = Callable[[str], None]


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
    import pandas as pd

    d = Path(directory)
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
    manifest = _read_json(d / "manifest.json")
    stats = _read_json(d / "stats.json") if (d / "stats.json").is_file() else {}
    seg = seg.sort_values(["demo_id", "seg", "step"], kind="stable")
    steps = seg.groupby(["demo_id", "seg"]).size()
    if steps.nunique() != 1:
        raise ValueError(
            f"{d / 'segments.parquet'}: segments have differing step counts {sorted(steps.unique())}"
        )
    n_steps = int(steps.iloc[0])
    prim_rows: dict[str, list[tuple[Array, Any, str, float]]] = {}
    demo_segments: dict[str, dict[str, Array]] = {}
    sequences, features, demo_ids = [], [], []
    order = [i for i in demos["demo_id"].astype(str) if i in set(seg["demo_id"].astype(str))]
    by_demo = {str(k): g for k, g in seg.groupby("demo_id", sort=False)}
    for demo_id in order:
        g = by_demo[demo_id]
        poses = g[POSE_COLS].to_numpy(float).reshape(-1, n_steps, 7)
        names = g["primitive"].to_numpy()[::n_steps].astype(str).tolist()
        side = float(g["tile_side"].iloc[0])
        durs = g["duration_s"].to_numpy(float)[::n_steps]
        row = demos.loc[demos["demo_id"].astype(str) == demo_id].iloc[0]
        declared = (
            json.loads(row["sequence"])
            if "sequence" in demos.columns and isinstance(row["sequence"], str)
            else names
        )
        if list(declared) != names:
            raise ValueError(
                f"{d / 'demos.parquet'}: demo {demo_id[:12]} sequence {declared} != its segments {names}"
            )
        n_cells = int(row["n_cells"]) if "n_cells" in demos.columns else int(g["cell"].max()) + 1
        obs = [observation(n_cells, poses[0, 0])] + [observation(n_cells, p[-1]) for p in poses]
        sequences.append(names)
        features.append(np.stack(obs))
        demo_ids.append(demo_id)
        demo_segments[demo_id] = {}
        for prim, traj, dur in zip(names, poses, durs, strict=True):
            demo_segments[demo_id].setdefault(prim, traj)
            prim_rows.setdefault(prim, []).append((traj, side, demo_id, float(dur)))
    strategies = find_strategies(demo_segments, strategy_primitives, strategy_threshold_m)
    n_strategies = max(strategies.values(), default=0) + 1
    prim_rows = {
        prim: [
            (traj, primitive_context(side, traj[0], one_hot(strategies[i], n_strategies)), i, dur)
            for traj, side, i, dur in rows
        ]
        for prim, rows in prim_rows.items()
    }
    prims = {
        prim: PrimitiveData(
            prim,
            np.stack([r[0] for r in rows]),
            np.stack([r[1] for r in rows]),
            np.array([r[2] for r in rows]),
            np.array([r[3] for r in rows]),
        )
        for prim, rows in prim_rows.items()
    }
    return Dataset(
        name or d.name, d, prims, demo_ids, sequences, features, manifest, stats, strategies, n_strategies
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
        load_dataset(_pool_dataset_dir(datasets_dir, n), n) for n in dict.fromkeys(names) if n != ds.name
    ]
    return SequencePool.of(ds, others)


def _pool_dataset_dir(datasets_dir: str | Path, name: str) -> Path:
    """``datasets_dir/<name>``, or a FileNotFoundError saying the pool names a dataset not assembled."""
    d = Path(datasets_dir) / name
    if not (d / "manifest.json").is_file():
        raise FileNotFoundError(
            f"{d}: train.sequencer_pool names dataset {name!r}, which is not assembled here "
            "(run `hil assemble`, or leave it out of train.sequencer_pool)"
        )
    return d


def _read_json(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON: {e}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a JSON object")
    return doc


# ----------------------------------------------------------------------------------------------
# Model construction from params.
# ----------------------------------------------------------------------------------------------


def model_kwargs(kind: str, tp: TrainParams) -> dict[str, Any]:
    """Keyword arguments for ``MODELS[kind].fit`` from the ``train`` params section."""
    common: dict[str, Any] = {"start_cols": START_COLS, "quat_slice": QUAT_SLICE, "mirror_dims": MIRROR_DIMS}
    if kind == "vae":
        return {
            **common,
            "epochs": tp.epochs,
            "latent_dim": tp.latent_dim,
            "hidden": tp.hidden,
            "lr": tp.lr,
            "beta": tp.beta,
            "batch_size": tp.batch_size,
            "ridge": tp.ridge,
            "sample_prior": tp.sample_prior,
        }
    if kind == "ppca":
        return {**common, "latent_dim": tp.latent_dim, "ridge": tp.ridge}
    if kind == "gmr":
        return {**common, "n_components": tp.gmr_components}
    return common


def gru_kwargs(tp: TrainParams) -> dict[str, Any]:
    """Keyword arguments for ``SequentialSkill.fit`` from the ``train`` params section."""
    return {
        "epochs": tp.gru_epochs,
        "seed": tp.seed,
        "hidden": tp.gru_hidden,
        "class_weight": None if tp.gru_class_weight == "none" else tp.gru_class_weight,
    }


def fit_model(kind: str, data: PrimitiveData, idx: Array, tp: TrainParams, **extra: Any) -> Any:
    """Fit ``MODELS[kind]`` on the segments ``idx`` of ``data``."""
    from hil.skills.baselines import model_class

    # Context columns after the tile side and start pose are the strategy one-hot: group indicators.
    free = tuple(range(1 + len(START_COLS), data.context.shape[1]))
    return model_class(kind).fit(
        data.trajs[idx],
        data.context[idx],
        seed=tp.seed,
        **{**model_kwargs(kind, tp), "free_cols": free, **extra},
    )


def demo_folds(demo_ids: Sequence[str], k: int, seed: int) -> list[list[str]]:
    """Split demo ids into ``min(k, n)`` shuffled folds (seeded), sizes differing by at most one."""
    ids = list(demo_ids)
    if len(ids) < 2:
        raise ValueError(f"held-out evaluation needs at least 2 demos, got {len(ids)}")
    rng = np.random.default_rng(seed)
    perm = [ids[i] for i in rng.permutation(len(ids))]
    k = min(k, len(ids))
    return [perm[i::k] for i in range(k)]


# ----------------------------------------------------------------------------------------------
# Evaluation.
# ----------------------------------------------------------------------------------------------


class _SqErr:
    """Accumulates squared position errors (sum over steps, count of points) per key."""

    def __init__(self) -> None:
        self.sum: dict[str, float] = {}
        self.n: dict[str, int] = {}

    def add(self, key: str, pred: Array, true: Array) -> None:
        """Add the errors of ``pred`` against ``true`` (``(..., 7)`` arrays) under ``key``."""
        e = np.sum((np.asarray(pred)[..., :3] - np.asarray(true)[..., :3]) ** 2, axis=-1)
        self.sum[key] = self.sum.get(key, 0.0) + float(e.sum())
        self.n[key] = self.n.get(key, 0) + int(e.size)

    def rmse(self, key: str) -> float:
        """Position RMSE (m) of ``key``."""
        return float(np.sqrt(self.sum[key] / self.n[key]))

    def total(self, keys: Sequence[str]) -> float:
        """Position RMSE (m) pooled over ``keys`` (weighted by their point counts)."""
        return float(np.sqrt(sum(self.sum[k] for k in keys) / sum(self.n[k] for k in keys)))


def fold_mask(data: PrimitiveData, held: Sequence[str]) -> Array | None:
    """The segments of ``data`` held out by the fold ``held`` (demo ids), or ``None`` when that fold
    holds out none of this primitive or leaves fewer than two to train on (the fold skips it)."""
    test = np.isin(data.demo_ids, held)
    return None if not test.any() or (~test).sum() < 2 else test


def _heldout_fit(
    data: PrimitiveData, held: Sequence[str], kinds: Sequence[str], tp: TrainParams, val: bool
) -> tuple[dict[str, Array], list[float] | None]:
    """One (fold, primitive) of :func:`heldout_reactive`: the held-out segments as predicted by the
    nearest training demo and by each model kind trained on the rest; with ``val``, also the VAE's
    per-epoch validation loss (it does not change the fit: no gradient, no random draw)."""
    test = np.isin(data.demo_ids, held)
    train = ~test
    xt, ct = data.trajs[test], data.context[test]
    d = np.sqrt(np.mean(np.sum((xt[:, None, :, :3] - data.trajs[train][None, :, :, :3]) ** 2, -1), -1))
    preds = {"nearest_demo": data.trajs[train][np.argmin(d, axis=1)]}
    curve = None
    for kind in kinds:
        extra: dict[str, Any] = {"val": (xt, ct)} if kind == "vae" and val else {}
        if kind == "vae" and not val:
            # The VAE's prediction is its prior mean, which its centred decoder maps exactly to the
            # closed-form context trend whatever the network weights: only the fold that records
            # the validation curve trains the network (the others would give the same numbers).
            extra["epochs"] = 0
        model = fit_model(kind, data, np.flatnonzero(train), tp, **extra)
        preds[kind] = model.generate(ct)
        if kind == "vae" and val:
            curve = list(model.history.get("val_loss", []))
    return preds, curve


def _c_order(ds: Dataset) -> Dataset:
    """``ds`` with its arrays in C order, the layout a worker process receives them in: the float
    reductions then run in the same order in this process and in a worker (bit-identical results)."""
    prims = {
        n: dataclasses.replace(
            d, trajs=np.ascontiguousarray(d.trajs), context=np.ascontiguousarray(d.context)
        )
        for n, d in ds.primitives.items()
    }
    return dataclasses.replace(ds, primitives=prims, features=[np.ascontiguousarray(f) for f in ds.features])


def _submit_heldout(
    jobs: Jobs, ds: Dataset, tp: TrainParams, kinds: Sequence[str], folds: Sequence[Sequence[str]]
) -> list[tuple[int, str, int]]:
    """Queue every (fold, primitive) fit on ``jobs``; returns ``(fold, primitive, job)`` in fold order.
    The validation curve is kept for each primitive's first fold only, so only that fit records it."""
    out: list[tuple[int, str, int]] = []
    curved: set[str] = set()
    prims = _c_order(ds).primitives
    for fi, held in enumerate(folds):
        for name, data in prims.items():
            if fold_mask(data, held) is None:
                continue
            out.append(
                (fi, name, jobs.submit(_heldout_fit, data, list(held), list(kinds), tp, name not in curved))
            )
            curved.add(name)
    return out


def _collect_heldout(
    jobs: Jobs,
    submitted: Sequence[tuple[int, str, int]],
    ds: Dataset,
    kinds: Sequence[str],
    folds: Sequence[Sequence[str]],
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Combine the fits of :func:`_submit_heldout` in fold order (the same sums whatever ran them)."""
    err = {k: _SqErr() for k in [*kinds, "nearest_demo"]}
    by_demo = {k: _SqErr() for k in [*kinds, "nearest_demo"]}  # the same errors, per held-out demo
    val_curves: dict[str, list[float]] = {}
    left = {fi: sum(1 for f, _, _ in submitted if f == fi) for fi in range(len(folds))}
    for fi in [f for f, n in left.items() if n == 0 and progress]:
        progress(f"{ds.name}: fold {fi + 1}/{len(folds)} done")
    for fi, name, job in submitted:
        preds, curve = jobs.result(job)
        data = ds.primitives[name]
        test = np.isin(data.demo_ids, folds[fi])
        xt = data.trajs[test]
        ids = data.demo_ids[test]
        of_demo = {str(demo): ids == demo for demo in np.unique(ids)}
        for k in ["nearest_demo", *kinds]:
            err[k].add(name, preds[k], xt)
            for demo, of in of_demo.items():
                by_demo[k].add(demo, preds[k][of], xt[of])
        if curve is not None:
            val_curves[name] = curve
        left[fi] -= 1
        if progress and left[fi] == 0:
            progress(f"{ds.name}: fold {fi + 1}/{len(folds)} done")
    names = [n for n in ds.primitives if n in err["nearest_demo"].n]
    if not names:
        raise ValueError(f"{ds.name}: no primitive had both training and held-out segments")
    return {
        "folds": len(folds),
        "rmse_m": {k: e.total(names) for k, e in err.items()},
        "per_primitive_m": {k: {n: e.rmse(n) for n in names} for k, e in err.items()},
        # Per held-out demo, over all its primitives: for paired comparisons of the models.
        "per_demo_m": {k: {d: e.rmse(d) for d in sorted(e.n)} for k, e in by_demo.items()},
        "val_loss": val_curves,
    }


def heldout_reactive(
    ds: Dataset, tp: TrainParams, kinds: Sequence[str], progress: Progress | None = None
) -> dict[str, Any]:
    """k-fold (over demos) held-out position RMSE (m) per model kind and primitive, plus the
    nearest-demo reference; also the VAE's per-epoch validation loss of the first fold.
    The (fold, primitive) fits run on ``tp.workers`` cores (:class:`hil.parallel.Jobs`)."""
    folds = demo_folds(ds.demo_ids, tp.folds, tp.seed)
    jobs = Jobs(tp.workers)
    with single_threaded():
        return _collect_heldout(jobs, _submit_heldout(jobs, ds, tp, kinds, folds), ds, kinds, folds, progress)


def heldout_sequential(
    ds: Dataset, tp: TrainParams, pool: SequencePool | None = None, own: bool = False
) -> dict[str, float]:
    """k-fold (over ``ds``'s demos) next-primitive accuracy (incl. end-of-task) of the GRU and the HMM.

    Both learn from ``pool`` (default: ``ds``'s own demos) without the fold's held-out demos, which
    are left out wherever the pool holds them. With ``own``, also ``accuracy_own``: the GRU's from the
    dataset's own training demos alone (a second GRU per fold when the pool adds demos)."""
    from hil.skills.sequential import HMMSequencer, SequentialSkill

    mine = SequencePool.of(ds)
    pool = pool or mine
    pooled = len(pool.demo_ids) > len(mine.demo_ids)
    folds = demo_folds(ds.demo_ids, tp.folds, tp.seed)
    idx = {d: i for i, d in enumerate(ds.demo_ids)}
    hits = {"gru": 0.0, "hmm": 0.0, "own": 0.0}
    total = seen_hits = unseen = 0
    for held in folds:
        te = [idx[d] for d in held]
        seq_tr, feat_tr = pool.without(held)
        seq_te = [ds.sequences[i] for i in te]
        feat_te = [ds.features[i] for i in te]
        n_pos = sum(len(s) + 1 for s in seq_te)
        gru = SequentialSkill.fit(seq_tr, feat_tr, **gru_kwargs(tp))
        hmm = HMMSequencer.fit(seq_tr, seed=tp.seed)
        hits["hmm"] += hmm.accuracy(seq_te) * n_pos
        if own and pooled:
            hits["own"] += (
                SequentialSkill.fit(*mine.without(held), **gru_kwargs(tp)).accuracy(seq_te, feat_te) * n_pos
            )
        total += n_pos
        # A step no training demo took (e.g. the only `adjust` of a dataset is held out) cannot be
        # predicted by any sequencer, nor can what follows it (a history never seen): those
        # positions are counted apart, beside the accuracy over the others.
        known = {pair for s in seq_tr for pair in _transitions(s)}
        for s, pred in zip(seq_te, gru.predictions(seq_te, feat_te), strict=True):
            off = False
            for pair, p in zip(_transitions(s), pred, strict=True):
                hits["gru"] += p == pair[1]
                off = off or pair not in known
                if off:
                    unseen += 1
                else:
                    seen_hits += p == pair[1]
    out = {
        "accuracy": hits["gru"] / total,
        "hmm_accuracy": hits["hmm"] / total,
        "accuracy_seen": seen_hits / max(total - unseen, 1),
        "unseen_positions": float(unseen),
        "pool_demos": float(len(pool.demo_ids) - len(mine.demo_ids)),
        "folds": float(len(folds)),
    }
    if own:
        out["accuracy_own"] = (hits["own"] if pooled else hits["gru"]) / total
    return out


def _transitions(seq: Sequence[str]) -> list[tuple[str, str]]:
    """``(previous, next)`` per next-token position of ``seq``: from the start, to the end."""
    from hil.skills.sequential import END, START

    return list(zip([START, *seq], [*seq, END], strict=True))


def train_policy(
    ds: Dataset,
    tp: TrainParams,
    eval_epochs: Sequence[int] = EPOCH_GRID,
    pool: SequencePool | None = None,
) -> tuple[HILPolicy, dict[str, Any]]:
    """Fit the final VAE per primitive on all demos and the GRU on ``pool`` (default: the demos of
    ``ds``); returns the policy and a report (train RMSE per primitive and overall, RMSE against
    epochs, train time, per-epoch losses)."""
    from hil.skills.sequential import SequentialSkill

    grid = sorted({e for e in eval_epochs if e <= tp.epochs} | {tp.epochs})
    models, report_prims = {}, {}
    sq, spread, demo_spread = _SqErr(), _SqErr(), _SqErr()
    curve_sum = np.zeros(len(grid))
    curve_n = 0
    t0 = time.perf_counter()
    for name, data in ds.primitives.items():
        model = fit_model("vae", data, np.arange(len(data.trajs)), tp, eval_epochs=grid)
        models[name] = model
        sq.add(name, model.reconstruct(data.trajs, data.context), data.trajs)
        # How far samples vary about the prior mean at the demos' contexts, beside how far the demos
        # do: the rollout's uncertainty is calibrated when the two agree.
        mean = model.generate(data.context)
        smp = model.sample(data.context, n=tp.samples, seed=tp.seed)
        spread.add(name, smp, np.broadcast_to(mean[:, None], smp.shape))
        demo_spread.add(name, data.trajs, mean)
        n_pts = data.trajs.shape[0] * data.trajs.shape[1]
        curve_sum += np.asarray(model.history["train_rmse"]) ** 2 * n_pts
        curve_n += n_pts
        report_prims[name] = {
            "train_rmse_m": sq.rmse(name),
            "sample_spread_m": spread.rmse(name),
            "demo_spread_m": demo_spread.rmse(name),
            "n_segments": len(data.trajs),
            "train_time_s": model.train_time_s,
            "loss": model.history["loss"],
        }
    train_time = time.perf_counter() - t0
    pool = pool or SequencePool.of(ds)
    gru = SequentialSkill.fit(pool.sequences, pool.features, **gru_kwargs(tp))
    durations = {n: float(np.mean(d.durations)) for n, d in ds.primitives.items()}
    # The mean trajectories (trajectories.csv) are those of the most demonstrated strategy (0).
    main = [i for i, k in ds.strategies.items() if k == 0]
    mean_ctx = {}
    for n, d in ds.primitives.items():
        of_main = np.isin(d.demo_ids, main)
        mean_ctx[n] = d.context[of_main if of_main.any() else slice(None)].mean(axis=0).tolist()
    counts = [sum(k == s for k in ds.strategies.values()) for s in range(ds.n_strategies)]
    max_len = 2 * max(len(s) for s in pool.sequences) + 2
    policy = HILPolicy(
        gru,
        models,
        durations,
        {
            "max_len": max_len,
            "samples": tp.samples,
            "mean_context": mean_ctx,
            "dataset": ds.name,
            "strategies": counts,
            "sequencer_pool": pool.sources,
        },
    )
    report = {
        "train_rmse_m": sq.total(list(ds.primitives)),
        "sample_spread_m": spread.total(list(ds.primitives)),
        "demo_spread_m": demo_spread.total(list(ds.primitives)),
        "train_time_s": train_time,
        "gru_train_accuracy": gru.accuracy(ds.sequences, ds.features),
        "epochs": grid,
        "train_rmse_vs_epoch_m": np.sqrt(curve_sum / curve_n).tolist(),
        "primitives": report_prims,
    }
    return policy, report


def train_params_hash(tp: TrainParams) -> str:
    """Short sha256 of the ``train`` params a policy is learned with (all but ``workers``, which does
    not change results, and ``datasets``, which names what to train): knowledge in the lake is reused
    for a task only when its dataset and these match."""
    doc = {k: v for k, v in tp.model_dump(mode="json").items() if k not in ("workers", "datasets")}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


# The modules whose code decides what a policy learns (a subset of the DVC train stage's deps;
# tests/test_train.py checks that): knowledge learned by other code of these is not reused.
MODEL_SOURCES = (
    "hil.train",
    "hil.geometry",
    "hil.task",
    "hil.skills.reactive",
    "hil.skills.sequential",
    "hil.skills.baselines",
    "hil.skills.policy",
    "hil.skills.strategies",
)


def model_code_hash() -> str:
    """Short sha256 of the source of :data:`MODEL_SOURCES`: knowledge in the lake is reused for a task
    only when it was learned by this code too (as ``dvc repro`` retrains when one of them changes)."""
    import importlib.util

    h = hashlib.sha256()
    for name in MODEL_SOURCES:
        spec = importlib.util.find_spec(name)
        if spec is None or spec.origin is None:
            raise RuntimeError(f"cannot find the source of {name} to hash")
        h.update(name.encode() + b"\0" + Path(spec.origin).read_bytes() + b"\0")
    return h.hexdigest()[:16]


def train_dataset(
    ds: Dataset,
    tp: TrainParams,
    kinds: Sequence[str] | None = None,
    progress: Progress | None = None,
    pool: SequencePool | None = None,
) -> tuple[HILPolicy, dict[str, Any]]:
    """Everything for one dataset: final policy + held-out comparison; returns (policy, metrics).
    The sequencer learns from ``pool`` (:func:`load_sequence_pool`; default: ``ds``'s own demos)."""
    from hil.skills.baselines import MODELS

    kinds = list(kinds or MODELS)
    # The held-out fits go to the other cores first; this process fits the final policy meanwhile,
    # then takes queued fits too (hil.parallel.Jobs). Results combine in a fixed order.
    folds = demo_folds(ds.demo_ids, tp.folds, tp.seed)
    jobs = Jobs(tp.workers)
    try:
        with single_threaded():
            seq_job = jobs.submit(heldout_sequential, _c_order(ds), tp, pool)
            submitted = _submit_heldout(jobs, ds, tp, kinds, folds)
            policy, fit = train_policy(ds, tp, pool=pool)
            if progress:
                progress(f"{ds.name}: trained {len(ds.primitives)} primitives in {fit['train_time_s']:.1f} s")
            ho = _collect_heldout(jobs, submitted, ds, kinds, folds, progress)
            seq = jobs.result(seq_job)
    except BaseException:
        jobs.cancel()
        raise
    curve = np.asarray(fit["train_rmse_vs_epoch_m"])
    metrics = {
        "n_demos": len(ds.demo_ids),
        "content_hash": ds.content_hash,
        "train_params_hash": train_params_hash(tp),
        "model_code_hash": model_code_hash(),
        "reactive": {
            "train_rmse_m": fit["train_rmse_m"],
            "heldout_rmse_m": ho["rmse_m"]["vae"],
            "nearest_demo_rmse_m": ho["rmse_m"]["nearest_demo"],
            "train_time_s": fit["train_time_s"],
            "sample_spread_m": fit["sample_spread_m"],
            "demo_spread_m": fit["demo_spread_m"],
            "train_rmse_epoch_mean_m": float(curve.mean()),
            "train_rmse_epoch_var_m2": float(curve.var()),
            "per_primitive": {
                n: {
                    "train_rmse_m": fit["primitives"][n]["train_rmse_m"],
                    "heldout_rmse_m": ho["per_primitive_m"]["vae"].get(n),
                    "nearest_demo_rmse_m": ho["per_primitive_m"]["nearest_demo"].get(n),
                    "sample_spread_m": fit["primitives"][n]["sample_spread_m"],
                    "demo_spread_m": fit["primitives"][n]["demo_spread_m"],
                }
                for n in ds.primitives
            },
        },
        "sequential": {
            "accuracy": seq["accuracy"],
            "hmm_accuracy": seq["hmm_accuracy"],
            "accuracy_seen": seq["accuracy_seen"],
            "unseen_positions": seq["unseen_positions"],
            "pool_demos": seq["pool_demos"],
            "pool": policy.config["sequencer_pool"],
            "train_accuracy": fit["gru_train_accuracy"],
        },
        "baselines": {k: {"heldout_rmse_m": ho["rmse_m"][k]} for k in kinds if k != "vae"},
        "folds": ho["folds"],
    }
    # The policy's own copy (its metrics.json, part of the knowledge's content) holds what was
    # learned and measured, not how long it took: the same data and params give the same bytes.
    policy.metrics = without_run_facts(metrics)
    details = {"fit": fit, "heldout": ho}
    return policy, {"metrics": metrics, "details": details}


RUN_FACTS = frozenset({"train_time_s"})  # metrics that describe the run, not the model


def without_run_facts(doc: Any) -> Any:
    """``doc`` (nested dicts/lists) without the :data:`RUN_FACTS` keys, at any depth."""
    if isinstance(doc, dict):
        return {k: without_run_facts(v) for k, v in doc.items() if k not in RUN_FACTS}
    if isinstance(doc, list):
        return [without_run_facts(v) for v in doc]
    return doc


# ----------------------------------------------------------------------------------------------
# The stage.
# ----------------------------------------------------------------------------------------------


def train_one(
    params: Params,
    name: str,
    datasets_dir: str | Path | None = None,
    out: str | Path | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Train dataset ``name`` from ``datasets_dir/<name>/`` and save its policy to ``out/<name>/``.

    Returns ``{dataset, model_id, policy_dir, tags, metrics, details}`` (details: per-epoch losses
    and curves for tracking). The policy directory is replaced only once the new one is complete.
    """
    if name not in params.assemble.datasets:
        raise ValueError(
            f"train: dataset {name!r} is not declared in assemble.datasets {sorted(params.assemble.datasets)}"
        )
    ddir = Path(datasets_dir) if datasets_dir is not None else paths.datasets_dir()
    tp = params.train
    ds = load_dataset(ddir / name, name, tp.strategy_primitives, tp.strategy_threshold_m)
    pool = load_sequence_pool(ds, ddir, tp.sequencer_pool)
    policy, res = train_dataset(ds, params.train, progress=progress, pool=pool)
    pdir = (Path(out) if out is not None else paths.models_dir()) / name
    policy.save(pdir)
    model_id = policy_model_id(name, pdir)
    tags = {
        "dataset": name,
        "dataset_hash": ds.content_hash,
        "calibration_id": ds.calibration_id,
        "model_id": model_id,
    }
    return {"dataset": name, "model_id": model_id, "policy_dir": str(pdir), "tags": tags, **res}


def push_policy(
    params: Params, policy_dir: str | Path, model_id: str, lake_url: str | None = None
) -> list[str]:
    """Upload a saved policy to the lake's ``knowledge/<model_id>/`` (manifest last, repairing
    damaged copies; :meth:`HILPolicy.push`); returns the keys."""
    from hil.lake.store import store_from_params

    return HILPolicy.push(Path(policy_dir), store_from_params(params.lake, lake_url), model_id).keys


def track_training(params: Params, result: dict[str, Any]) -> int | None:
    """Log one :func:`train_one` result to MLflow and register its policy; returns the version."""
    from hil.tracking import Tracker

    return Tracker().log_training(
        result["dataset"], params, result, Path(result["policy_dir"]), result["tags"]
    )


def write_train_outputs(
    results: Sequence[dict[str, Any]],
    metrics_path: str | Path | None = None,
    plots_path: str | Path | None = None,
) -> dict[str, str]:
    """Merge the results into ``data/metrics/train.json`` and ``data/plots/train_error_vs_epochs.csv``
    (entries of datasets not in ``results`` are kept); both written atomically."""
    import pandas as pd

    mpath = Path(metrics_path) if metrics_path is not None else paths.metrics_dir() / "train.json"
    ppath = Path(plots_path) if plots_path is not None else paths.plots_dir() / "train_error_vs_epochs.csv"
    all_metrics: dict[str, Any] = _read_json(mpath) if mpath.is_file() else {}
    curves: list[dict[str, Any]] = []
    for r in results:
        all_metrics[r["dataset"]] = r["metrics"]
        fit = r["details"]["fit"]
        curves += [
            {"dataset": r["dataset"], "epoch": e, "train_rmse_m": v}
            for e, v in zip(fit["epochs"], fit["train_rmse_vs_epoch_m"], strict=True)
        ]
    mpath.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(mpath, json.dumps(all_metrics, indent=1, sort_keys=True))
    names = {r["dataset"] for r in results}
    plot = pd.DataFrame(curves, columns=["dataset", "epoch", "train_rmse_m"])
    if ppath.is_file():
        old = pd.read_csv(ppath)
        old = old[~old["dataset"].isin(names)]
        plot = pd.concat([old, plot], ignore_index=True) if len(old) else plot
    ppath.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(ppath, plot.sort_values(["dataset", "epoch"]).to_csv(index=False, float_format="%.9g"))
    return {"metrics": str(mpath), "plots": str(ppath)}


def summarize(result: dict[str, Any]) -> dict[str, Any]:
    """The small per-dataset summary printed by ``hil train``."""
    m = result["metrics"]
    return {
        "model_id": result["model_id"],
        "policy_dir": result["policy_dir"],
        "n_demos": m["n_demos"],
        "train_rmse_m": m["reactive"]["train_rmse_m"],
        "heldout_rmse_m": m["reactive"]["heldout_rmse_m"],
        "nearest_demo_rmse_m": m["reactive"]["nearest_demo_rmse_m"],
        "train_time_s": m["reactive"]["train_time_s"],
        "gru_accuracy": m["sequential"]["accuracy"],
        "hmm_accuracy": m["sequential"]["hmm_accuracy"],
        "baselines_heldout_rmse_m": {k: v["heldout_rmse_m"] for k, v in m["baselines"].items()},
    }


def run_train(
    params: Params,
    datasets: Sequence[str] | None = None,
    datasets_dir: str | Path | None = None,
    out: str | Path | None = None,
    metrics_path: str | Path | None = None,
    plots_path: str | Path | None = None,
    lake_url: str | None = None,
    push: bool = True,
    track: bool = True,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Train every dataset named (default ``params.train.datasets``) from ``datasets_dir/<name>/``.

    Writes ``out/<name>/`` policies, the metrics JSON and the epochs plot CSV, pushes each policy to
    the lake (``push``) and logs to MLflow (``track``). Every dataset is loaded (and checked) before
    any training. Returns ``{name: summary}`` (see :func:`summarize`).
    """
    names = list(datasets or params.train.datasets)
    ddir = Path(datasets_dir) if datasets_dir is not None else paths.datasets_dir()
    for n in names:
        if n not in params.assemble.datasets:
            raise ValueError(
                f"train: dataset {n!r} is not declared in assemble.datasets {sorted(params.assemble.datasets)}"
            )
        load_dataset(ddir / n, n)  # fail before any training if one is bad
    for n in params.train.sequencer_pool:
        if n not in names:
            load_dataset(_pool_dataset_dir(ddir, n), n)
    results = []
    summary: dict[str, Any] = {}
    try:
        for n in names:
            r = train_one(params, n, ddir, out, progress)
            keys = push_policy(params, r["policy_dir"], r["model_id"], lake_url) if push else []
            version = track_training(params, r) if track else None
            summary[n] = {**summarize(r), "lake_keys": len(keys), "registry_version": version}
            results.append(r)
    finally:
        shutdown_workers()  # the held-out workers are kept from one dataset to the next, not longer
    write_train_outputs(results, metrics_path, plots_path)
    return summary
