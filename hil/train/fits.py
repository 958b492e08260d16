"""The fits of the train stage as independent jobs: the final model of each primitive, every
(fold, primitive) held-out fit, the sequencers. Each job is plain data in and plain data out (arrays,
JSON-ready dicts, model states), so a flow can run them on any task runner (in this process, in
worker processes, on a Dask cluster) and combine the outputs in a fixed order: the results do not
depend on where or in which order the jobs ran.

Held-out errors are k-fold over demos (a demo's segments never sit on both sides); beside every
model's is the nearest-demonstration reference (the training segment of the same primitive closest
to the held-out one, picked with the held-out one in hand, so a reference, not a model). Errors are
position RMSE in metres over all steps; trajectories ``(n, n_steps, 7)`` in the cell frame.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from hil.components import CodecConfig, ComponentConfig
from hil.config import TrainParams
from hil.skills.policy import MIRROR_DIMS, QUAT_SLICE, START_COLS
from hil.train.data import Dataset, PrimitiveData, SequencePool

if TYPE_CHECKING:
    from hil.tracking import LiveRun

# What a primitive's fits log live (hil.tracking.LiveRun): (key of the fit's epoch logs, metric name).
FINAL_METRICS = (("loss", "train_loss"), ("train_rmse", "train_rmse_m_vs_epoch"))
VAL_METRICS = (("val_loss", "val_loss"),)

Array = NDArray[np.float64]
EPOCH_GRID = (10, 20, 50, 100, 150, 200, 250, 300, 350, 400, 450, 500)


# Every reactive model's representation of a primitive (hil.skills.policy.primitive_context): the
# trajectory relative to the start pose in the context, its quaternion renormalised, x and y mirrorable.
POSE_CODEC = CodecConfig(start_cols=START_COLS, quat_slice=QUAT_SLICE, mirror_dims=MIRROR_DIMS)


def fit_model(
    kind: str,
    data: PrimitiveData,
    idx: NDArray[np.intp],
    tp: TrainParams,
    config: ComponentConfig | None = None,
    **extra: Any,
) -> Any:
    """Fit the registered reactive model ``kind`` on the segments ``idx`` of ``data``, configured by
    ``config`` (default: the ``train`` params' config of it, :meth:`TrainParams.reactive`), seeded by
    ``train.seed``; ``extra``: data-dependent fit arguments (``val``, ``eval_epochs``)."""
    from hil.skills.base import model_class

    # The strategy one-hot columns of the context are group indicators.
    return model_class(kind).fit(
        data.trajs[idx],
        data.context[idx],
        config if config is not None else tp.reactive(kind),
        codec=POSE_CODEC,
        seed=tp.seed,
        free_cols=strategy_cols(data),
        **extra,
    )


def fit_sequencer(
    kind: str, sequences: Sequence[Sequence[str]], features: Sequence[Array] | None, tp: TrainParams
) -> Any:
    """Fit the registered sequencer ``kind`` with the ``train`` params' config of it
    (:meth:`TrainParams.sequencer`), seeded by ``train.seed``."""
    from hil.skills.base import sequencer_class

    return sequencer_class(kind).fit(sequences, features, tp.sequencer(kind), seed=tp.seed)


def demo_folds(demo_ids: Sequence[str], k: int, seed: int) -> list[list[str]]:
    """Split demo ids into ``min(k, n)`` shuffled folds (seeded), sizes differing by at most one."""
    ids = list(demo_ids)
    if len(ids) < 2:
        raise ValueError(f"held-out evaluation needs at least 2 demos, got {len(ids)}")
    rng = np.random.default_rng(seed)
    perm = [ids[i] for i in rng.permutation(len(ids))]
    k = min(k, len(ids))
    return [perm[i::k] for i in range(k)]


class SqErr:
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


def fold_mask(data: PrimitiveData, held: Sequence[str]) -> NDArray[np.bool_] | None:
    """The segments of ``data`` held out by the fold ``held`` (demo ids), or ``None`` when that fold
    holds out none of this primitive or leaves fewer than two to train on (the fold skips it)."""
    test = np.isin(data.demo_ids, held)
    return None if not test.any() or (~test).sum() < 2 else test


def c_order(ds: Dataset) -> Dataset:
    """``ds`` with its arrays in C order, the layout a worker process receives them in: the float
    reductions then run in the same order in this process and in a worker (bit-identical results)."""
    prims = {
        n: dataclasses.replace(
            d, trajs=np.ascontiguousarray(d.trajs), context=np.ascontiguousarray(d.context)
        )
        for n, d in ds.primitives.items()
    }
    return dataclasses.replace(ds, primitives=prims, features=[np.ascontiguousarray(f) for f in ds.features])


# ----------------------------------------------------------------------------------------- jobs


@dataclass(frozen=True)
class FinalFit:
    """The final VAE of one primitive, on all its segments (``eval_epochs``: the epochs at which its
    training RMSE is recorded)."""

    data: PrimitiveData
    tp: TrainParams
    eval_epochs: tuple[int, ...]
    live: LiveRun | None = None  # where the fit logs its loss while it trains (changes no result)

    @property
    def name(self) -> str:
        return f"final/{self.data.name}"


@dataclass(frozen=True)
class HeldoutFit:
    """One (fold, primitive): every model kind fitted without the fold's demos, predicting them;
    ``val``: the VAE records its per-epoch validation loss on them (one fold per primitive);
    ``scored``: every kind is also scored on its samples, no strategy given (:mod:`hil.train.scores`;
    the first ``train.sampled_folds`` folds of each primitive)."""

    fold: int
    data: PrimitiveData
    held: tuple[str, ...]
    kinds: tuple[str, ...]
    tp: TrainParams
    val: bool
    live: LiveRun | None = None  # where the fit that records the validation loss logs it
    scored: bool = False

    @property
    def name(self) -> str:
        return f"heldout/{self.data.name}/fold{self.fold}"


@dataclass(frozen=True)
class SequencerFit:
    """The final GRU, on the sequence pool."""

    pool: SequencePool
    tp: TrainParams

    @property
    def name(self) -> str:
        return "sequencer/final"


@dataclass(frozen=True)
class SequencerHeldout:
    """One fold of the k-fold held-out next-primitive accuracies of the GRU and the HMM
    (:func:`sequencer_fold`; :func:`combine_sequential` adds the folds up)."""

    fold: int
    held: tuple[str, ...]
    mine: SequencePool  # the dataset's own demos (its sequences only: no trajectories to ship)
    pool: SequencePool
    tp: TrainParams

    @property
    def name(self) -> str:
        return f"sequencer/heldout/fold{self.fold}"


Job = FinalFit | HeldoutFit | SequencerFit | SequencerHeldout


@dataclass(frozen=True)
class FinalOutput:
    """A fitted final primitive model: its state (arrays + JSON, :meth:`ReactiveModel.state`), its
    training errors as sums and counts (so primitives pool exactly) and its training history."""

    primitive: str
    arrays: dict[str, Any]
    config: dict[str, Any]
    recon: tuple[float, int]  # squared position error sum (m^2), points
    spread: tuple[float, int]  # of the samples about the prior mean
    demo_spread: tuple[float, int]  # of the demos about the prior mean
    loss: list[float]
    train_rmse: list[float]  # at the eval epochs
    train_time_s: float
    n_segments: int


@dataclass(frozen=True)
class HeldoutOutput:
    """The held-out segments of one (fold, primitive) as each model kind (and the nearest demo)
    predicts them, and the VAE's validation curve when this fit recorded it."""

    fold: int
    primitive: str
    preds: dict[str, Array]
    val_loss: list[float] | None
    scores: dict[str, tuple[float, ...]] = dataclasses.field(
        default_factory=dict
    )  # kind -> ScoreSums.as_tuple()


@dataclass(frozen=True)
class SequencerOutput:
    """The fitted final GRU's state."""

    arrays: dict[str, Any]
    config: dict[str, Any]


@dataclass(frozen=True)
class SequencerHeldoutOutput:
    """One fold's counts of right next-primitive predictions (:class:`FoldTally`)."""

    tally: FoldTally


Output = FinalOutput | HeldoutOutput | SequencerOutput | SequencerHeldoutOutput


def run_job(job: Job) -> Output:
    """Run one job in this process, single-threaded (torch and BLAS: the matrices are small, and
    workers run side by side), and return its plain-data output."""
    from hil.threads import single_threaded

    with single_threaded():
        if isinstance(job, FinalFit):
            return _final_fit(job)
        if isinstance(job, HeldoutFit):
            preds, curve, scores = _heldout_fit(
                job.data, job.held, job.kinds, job.tp, job.val, job.live, job.scored
            )
            return HeldoutOutput(job.fold, job.data.name, preds, curve, scores)
        if isinstance(job, SequencerFit):
            arrays, config = fit_sequencer("gru", job.pool.sequences, job.pool.features, job.tp).state()
            return SequencerOutput(arrays, config)
        return SequencerHeldoutOutput(sequencer_fold(job.mine, job.tp, job.pool, job.held))


def _final_fit(job: FinalFit) -> FinalOutput:
    from hil.progress import Progress

    data, tp = job.data, job.tp
    hook = job.live.logger() if job.live is not None else None
    # An epoch bar where the fit runs in the command's own process on a terminal (hil.progress).
    with Progress(tp.vae().epochs, f"fit {data.name}", "epoch", lines=False) as bar:

        def on_epoch(epoch: int, logs: dict[str, float]) -> None:
            bar.advance(note=f"loss {logs['loss']:.4g}")
            if hook is not None:
                hook(epoch, logs)

        model = fit_model(
            "vae", data, np.arange(len(data.trajs)), tp, eval_epochs=job.eval_epochs, on_epoch=on_epoch
        )
    if hook is not None:
        hook.flush()
    sq, spread, demo_spread = SqErr(), SqErr(), SqErr()
    sq.add("x", model.reconstruct(data.trajs, data.context), data.trajs)
    # How far samples vary about the prior mean at the demos' contexts, beside how far the demos do:
    # the rollout's uncertainty is calibrated when the two agree.
    mean = model.generate(data.context)
    smp = model.sample(data.context, n=tp.samples, seed=tp.seed)
    spread.add("x", smp, np.broadcast_to(mean[:, None], smp.shape))
    demo_spread.add("x", data.trajs, mean)
    arrays, config = model.state()
    return FinalOutput(
        data.name,
        arrays,
        config,
        (sq.sum["x"], sq.n["x"]),
        (spread.sum["x"], spread.n["x"]),
        (demo_spread.sum["x"], demo_spread.n["x"]),
        list(model.history["loss"]),
        list(model.history["train_rmse"]),
        model.train_time_s,
        len(data.trajs),
    )


def _hooked(hook: Any | None) -> dict[str, Any]:
    return {} if hook is None else {"on_epoch": hook}


def _heldout_fit(
    data: PrimitiveData,
    held: Sequence[str],
    kinds: Sequence[str],
    tp: TrainParams,
    val: bool,
    live: LiveRun | None = None,
    scored: bool = False,
) -> tuple[dict[str, Array], list[float] | None, dict[str, tuple[float, ...]]]:
    """One (fold, primitive) of :func:`heldout_reactive`: the held-out segments as predicted by the
    nearest training demo and by each model kind trained on the rest; with ``val``, also the VAE's
    per-epoch validation loss (it does not change the fit: no gradient, no random draw); with
    ``scored``, every kind's sampled scores without the strategy (:func:`hil.train.scores.score`)."""
    from hil.train.scores import score, strategy_modes

    test = np.isin(data.demo_ids, held)
    train = ~test
    xt, ct = data.trajs[test], data.context[test]
    d = np.sqrt(np.mean(np.sum((xt[:, None, :, :3] - data.trajs[train][None, :, :, :3]) ** 2, -1), -1))
    preds = {"nearest_demo": data.trajs[train][np.argmin(d, axis=1)]}
    curve = None
    scores: dict[str, tuple[float, ...]] = {}
    modes = strategy_modes(ct, data.context[train], strategy_cols(data)) if scored else None
    for kind in kinds:
        extra: dict[str, Any] = {"val": (xt, ct)} if kind == "vae" and val else {}
        hook = live.logger() if live is not None and extra else None
        extra.update(_hooked(hook))
        config = None
        if kind == "vae" and not (val or scored):
            # The VAE's prediction is its prior mean, which its centred decoder maps exactly to the
            # closed-form context trend whatever the network weights: only the folds that record
            # the validation curve or score samples train the network (the others would give the
            # same numbers).
            config = tp.vae().model_copy(update={"epochs": 0})
        model = fit_model(kind, data, np.flatnonzero(train), tp, config, **extra)
        preds[kind] = model.generate(ct)
        if hook is not None:
            hook.flush()
        if kind == "vae" and val:
            curve = list(model.history.get("val_loss", []))
        if modes is not None:
            scores[kind] = score(model, xt, modes, seed=tp.seed).as_tuple()
    return preds, curve, scores


def strategy_cols(data: PrimitiveData) -> tuple[int, ...]:
    """The context columns after the tile side and start pose: the strategy one-hot."""
    return tuple(range(1 + len(START_COLS), data.context.shape[1]))


def plan_jobs(
    ds: Dataset,
    tp: TrainParams,
    kinds: Sequence[str],
    pool: SequencePool,
    eval_epochs: Sequence[int] = EPOCH_GRID,
    live: Callable[[str], LiveRun | None] | None = None,
) -> list[Job]:
    """Every fit of one dataset, in the order their outputs are combined: the final sequencer, its
    held-out accuracies fold by fold, the final model per primitive, then the held-out fits fold by fold (the
    validation curve is kept for each primitive's first fold only, so only that fit records it; the
    first ``train.sampled_folds`` folds of each primitive are scored on samples too).

    ``live(primitive)``: the run a primitive's fits log to while they train (the final fit its
    training loss and RMSE, the first fold its validation loss); logging changes no result."""
    ds = c_order(ds)
    grid = tuple(sorted({e for e in eval_epochs if e <= tp.epochs} | {tp.epochs}))

    def logged(name: str, names: tuple[tuple[str, str], ...]) -> LiveRun | None:
        run = live(name) if live is not None else None
        return None if run is None else dataclasses.replace(run, names=names)

    folds = demo_folds(ds.demo_ids, tp.folds, tp.seed)
    mine = SequencePool.of(ds)
    jobs: list[Job] = [SequencerFit(pool, tp)]
    jobs += [SequencerHeldout(fi, tuple(held), mine, pool, tp) for fi, held in enumerate(folds)]
    jobs += [FinalFit(data, tp, grid, logged(n, FINAL_METRICS)) for n, data in ds.primitives.items()]
    done: dict[str, int] = {}  # held-out fits planned per primitive so far
    for fi, held in enumerate(folds):
        for name, data in ds.primitives.items():
            if fold_mask(data, held) is None:
                continue
            rank = done.get(name, 0)
            run = logged(name, VAL_METRICS) if rank == 0 else None
            scored = rank < tp.sampled_folds
            jobs.append(HeldoutFit(fi, data, tuple(held), tuple(kinds), tp, rank == 0, run, scored))
            done[name] = rank + 1
    return jobs


@dataclass(frozen=True)
class FoldTally:
    """One fold's next-token positions and how many each sequencer predicted right (``hmm``: its
    accuracy times the positions; ``own``: the GRU of the dataset's own demos, when asked for)."""

    gru: float
    hmm: float
    own: float | None
    total: int
    seen_hits: int
    unseen: int


def sequencer_fold(
    mine: SequencePool, tp: TrainParams, pool: SequencePool, held: Sequence[str], own: bool = False
) -> FoldTally:
    """One fold of :func:`heldout_sequential`: the GRU and the HMM learn from ``pool`` without the
    ``held`` demos (left out wherever the pool holds them) and predict the held demos' next tokens;
    ``mine``: the dataset's own demos (``SequencePool.of(ds)``), the held ones among them."""
    pooled = len(pool.demo_ids) > len(mine.demo_ids)
    idx = {d: i for i, d in enumerate(mine.demo_ids)}
    te = [idx[d] for d in held]
    seq_tr, feat_tr = pool.without(held)
    seq_te = [mine.sequences[i] for i in te]
    feat_te = [mine.features[i] for i in te]
    n_pos = sum(len(s) + 1 for s in seq_te)
    gru = fit_sequencer("gru", seq_tr, feat_tr, tp)
    hmm = fit_sequencer("hmm", seq_tr, None, tp)
    own_hits = None
    if own and pooled:
        own_hits = fit_sequencer("gru", *mine.without(held), tp).accuracy(seq_te, feat_te) * n_pos
    # A step no training demo took (e.g. the only `adjust` of a dataset is held out) cannot be
    # predicted by any sequencer, nor can what follows it (a history never seen): those positions
    # are counted apart, beside the accuracy over the others.
    known = {pair for s in seq_tr for pair in _transitions(s)}
    hits = 0.0
    seen_hits = unseen = 0
    for s, pred in zip(seq_te, gru.predictions(seq_te, feat_te), strict=True):
        off = False
        for pair, p in zip(_transitions(s), pred, strict=True):
            hits += p == pair[1]
            off = off or pair not in known
            if off:
                unseen += 1
            else:
                seen_hits += p == pair[1]
    if own and not pooled:
        own_hits = hits
    return FoldTally(hits, hmm.accuracy(seq_te) * n_pos, own_hits, n_pos, seen_hits, unseen)


def combine_sequential(
    mine: SequencePool, pool: SequencePool, tallies: Sequence[FoldTally]
) -> dict[str, float]:
    """The held-out accuracies of :func:`heldout_sequential` from its folds' tallies, in fold order
    (``accuracy_own`` when the tallies have it); ``mine``: the dataset's own demos."""
    hits = {"gru": 0.0, "hmm": 0.0, "own": 0.0}
    total = seen_hits = unseen = 0
    for t in tallies:
        hits["gru"] += t.gru
        hits["hmm"] += t.hmm
        hits["own"] += t.own or 0.0
        total += t.total
        seen_hits += t.seen_hits
        unseen += t.unseen
    out = {
        "accuracy": hits["gru"] / total,
        "hmm_accuracy": hits["hmm"] / total,
        "accuracy_seen": seen_hits / max(total - unseen, 1),
        "unseen_positions": float(unseen),
        "pool_demos": float(len(pool.demo_ids) - len(mine.demo_ids)),
        "folds": float(len(tallies)),
    }
    if tallies and tallies[0].own is not None:
        out["accuracy_own"] = hits["own"] / total
    return out


def heldout_sequential(
    ds: Dataset, tp: TrainParams, pool: SequencePool | None = None, own: bool = False
) -> dict[str, float]:
    """k-fold (over ``ds``'s demos) next-primitive accuracy (incl. end-of-task) of the GRU and the HMM.

    Both learn from ``pool`` (default: ``ds``'s own demos) without the fold's held-out demos, which
    are left out wherever the pool holds them. With ``own``, also ``accuracy_own``: the GRU's from the
    dataset's own training demos alone (a second GRU per fold when the pool adds demos). Training
    runs each fold as its own job (:class:`SequencerHeldout`); the sums are the same."""
    mine = SequencePool.of(ds)
    pool = pool or mine
    folds = demo_folds(ds.demo_ids, tp.folds, tp.seed)
    return combine_sequential(mine, pool, [sequencer_fold(mine, tp, pool, held, own) for held in folds])


def _transitions(seq: Sequence[str]) -> list[tuple[str, str]]:
    """``(previous, next)`` per next-token position of ``seq``: from the start, to the end."""
    from hil.skills.sequential import END, START

    return list(zip([START, *seq], [*seq, END], strict=True))
