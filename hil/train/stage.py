"""The train stage for one dataset: plan its fits, run them (on whatever runs jobs), combine them
into the policy and its measurements, save it; plus the stage's outputs and its cache keys.

A *runner* is any callable mapping a list of :mod:`hil.train.fits` jobs to their outputs in the same
order: :func:`run_here` (this process, one after the other) or a flow's task runner (worker
processes, a Dask cluster). Outputs are combined in job order, so the policy and every metric are
the same whatever ran them.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hil import paths
from hil.config import LakeParams, TrainParams
from hil.headline import headline_path, train_headline, write_headline
from hil.io import atomic_write_text
from hil.skills.policy import HILPolicy, join_start
from hil.skills.policy import model_id as policy_model_id
from hil.train.data import Dataset, PrimitiveData, SequencePool, load_dataset, load_sequence_pool, read_json
from hil.train.fits import (
    EPOCH_GRID,
    FinalOutput,
    HeldoutFit,
    HeldoutOutput,
    Job,
    SequencerHeldoutOutput,
    SequencerOutput,
    SqErr,
    combine_sequential,
    plan_jobs,
    run_job,
)
from hil.train.results import (
    HeldoutErrors,
    PrimitiveCurves,
    PrimitiveMetrics,
    ReactiveMetrics,
    SampledScores,
    SequentialMetrics,
    TrainMetrics,
    TrainResult,
)
from hil.train.scores import ScoreSums

if TYPE_CHECKING:
    from hil.tracking import LiveRun

Runner = Callable[[Sequence[Job]], list[Any]]
Progress = Callable[[str], None]


def run_here(jobs: Sequence[Job]) -> list[Any]:
    """Run ``jobs`` in this process, in order."""
    return [run_job(j) for j in jobs]


def train_dataset(
    ds: Dataset,
    tp: TrainParams,
    kinds: Sequence[str] | None = None,
    pool: SequencePool | None = None,
    run: Runner = run_here,
    eval_epochs: Sequence[int] = EPOCH_GRID,
    live: Callable[[str], LiveRun | None] | None = None,
) -> tuple[HILPolicy, TrainMetrics, dict[str, Any]]:
    """Everything for one dataset: the policy, its metrics, and the curves and held-out errors
    (``{"epochs", "train_rmse_vs_epoch_m", "primitives", "heldout"}``) for the run record.
    The sequencer learns from ``pool`` (:func:`load_sequence_pool`; default: ``ds``'s own demos);
    ``live(primitive)``: the run each primitive's fits log to while they train (:func:`plan_jobs`)."""
    from hil.skills.base import model_kinds

    kinds = list(kinds or model_kinds())
    mine = SequencePool.of(ds)
    pool = pool or mine
    jobs = plan_jobs(ds, tp, kinds, pool, eval_epochs, live)
    outputs = run(jobs)
    seq = outputs[0]
    seq_heldout = combine_sequential(
        mine, pool, [o.tally for o in outputs if isinstance(o, SequencerHeldoutOutput)]
    )
    finals = [o for o in outputs if isinstance(o, FinalOutput)]
    held = [(j, o) for j, o in zip(jobs, outputs, strict=True) if isinstance(o, HeldoutOutput)]
    assert isinstance(seq, SequencerOutput)
    ho = combine_heldout(ds, kinds, len({j.fold for j, _ in held if isinstance(j, HeldoutFit)}), held)
    policy = build_policy(ds, tp, pool, finals, seq)
    metrics = assemble_metrics(ds, tp, kinds, finals, seq_heldout, ho, policy)
    # The policy's own copy (its metrics.json, part of the knowledge's content) holds what was
    # learned and measured, not how long it took: the same data and params give the same bytes.
    policy.metrics = metrics.to_json(run_facts=False)
    grid = list(plan_grid(tp, eval_epochs))
    curves = {
        "epochs": grid,
        "train_rmse_vs_epoch_m": _pooled_curve(finals),
        "primitives": {
            o.primitive: PrimitiveCurves(
                o.loss, ho.val_loss.get(o.primitive, []), o.train_time_s, o.n_segments
            )
            for o in finals
        },
        "heldout": ho,
    }
    return policy, metrics, curves


def fit_policy(
    ds: Dataset, tp: TrainParams, pool: SequencePool | None = None, run: Runner = run_here
) -> HILPolicy:
    """The policy alone (the sequencers and the final model of each primitive; no held-out fits):
    the same policy :func:`train_dataset` gives, without its measurements."""
    from hil.train.fits import FinalFit, SequencerFit, c_order

    pool = pool or SequencePool.of(ds)
    ds = c_order(ds)
    grid = plan_grid(tp)
    jobs: list[Job] = [SequencerFit(pool, tp), *(FinalFit(d, tp, grid) for d in ds.primitives.values())]
    outputs = run(jobs)
    return build_policy(ds, tp, pool, [o for o in outputs if isinstance(o, FinalOutput)], outputs[0])


def plan_grid(tp: TrainParams, eval_epochs: Sequence[int] = EPOCH_GRID) -> tuple[int, ...]:
    """The epochs at which the training RMSE is recorded (those of ``eval_epochs`` reached, and the last)."""
    return tuple(sorted({e for e in eval_epochs if e <= tp.epochs} | {tp.epochs}))


def _pooled_curve(finals: Sequence[FinalOutput]) -> list[float]:
    """Training RMSE (m) against epochs, pooled over primitives by their point counts."""
    total = sum(np.asarray(o.train_rmse) ** 2 * o.recon[1] for o in finals)
    curve: list[float] = np.sqrt(total / sum(o.recon[1] for o in finals)).tolist()
    return curve


def combine_heldout(
    ds: Dataset, kinds: Sequence[str], n_folds: int, held: Sequence[tuple[Job, HeldoutOutput]]
) -> HeldoutErrors:
    """Combine the held-out fits in fold order (the same sums whatever ran them)."""
    err = {k: SqErr() for k in [*kinds, "nearest_demo"]}
    by_demo = {k: SqErr() for k in [*kinds, "nearest_demo"]}  # the same errors, per held-out demo
    val_curves: dict[str, list[float]] = {}
    sampled: dict[str, dict[str, ScoreSums]] = {}  # kind -> primitive -> sums
    for job, out in held:
        assert isinstance(job, HeldoutFit)
        data = ds.primitives[out.primitive]
        test = np.isin(data.demo_ids, job.held)
        xt, ids = data.trajs[test], data.demo_ids[test]
        of_demo = {str(demo): ids == demo for demo in np.unique(ids)}
        for k in ["nearest_demo", *kinds]:
            err[k].add(out.primitive, out.preds[k], xt)
            for demo, of in of_demo.items():
                by_demo[k].add(demo, out.preds[k][of], xt[of])
        if out.val_loss is not None:
            val_curves[out.primitive] = out.val_loss
        for k, sums in out.scores.items():
            sampled.setdefault(k, {}).setdefault(out.primitive, ScoreSums()).add(ScoreSums.of(sums))
    names = [n for n in ds.primitives if n in err["nearest_demo"].n]
    if not names:
        raise ValueError(f"{ds.name}: no primitive had both training and held-out segments")
    return HeldoutErrors(
        folds=n_folds,
        rmse_m={k: e.total(names) for k, e in err.items()},
        per_primitive_m={k: {n: e.rmse(n) for n in names} for k, e in err.items()},
        per_demo_m={k: {d: e.rmse(d) for d in sorted(e.n)} for k, e in by_demo.items()},
        val_loss=val_curves,
        sampled={k: _sampled(by_prim, names) for k, by_prim in sampled.items()},
    )


def _sampled(by_prim: dict[str, ScoreSums], names: Sequence[str]) -> SampledScores:
    total = ScoreSums()
    for s in by_prim.values():
        total.add(s)
    per = {n: by_prim[n].means() for n in names if n in by_prim}
    return SampledScores(**total.means(), segments=total.segments, per_primitive=per)


def build_policy(
    ds: Dataset, tp: TrainParams, pool: SequencePool, finals: Sequence[FinalOutput], seq: SequencerOutput
) -> HILPolicy:
    """The policy from the fitted states: the GRU, one VAE per primitive, the learned durations,
    the mean contexts of the most demonstrated strategy (its ``trajectories.csv``)."""
    from hil.skills.base import model_class, sequencer_class

    models = {o.primitive: model_class("vae").from_state(o.arrays, o.config) for o in finals}
    gru = sequencer_class("gru").from_state(seq.arrays, seq.config)
    durations = {n: float(np.mean(d.durations)) for n, d in ds.primitives.items()}
    main = [i for i, k in ds.strategies.items() if k == 0]
    mean_ctx = {}
    for n, d in ds.primitives.items():
        of_main = np.isin(d.demo_ids, main)
        mean_ctx[n] = d.context[of_main if of_main.any() else slice(None)].mean(axis=0).tolist()
    counts = [sum(k == s for k in ds.strategies.values()) for s in range(ds.n_strategies)]
    config = {
        "max_len": 2 * max(len(s) for s in pool.sequences) + 2,
        "samples": tp.samples,
        "mean_context": mean_ctx,
        "dataset": ds.name,
        "strategies": counts,
        "sequencer_pool": pool.sources,
        "feasibility": {"max_penetration_m": tp.max_grid_penetration_m, "candidates": tp.feasible_candidates},
    }
    return HILPolicy(gru, models, durations, config)


def _pooled(parts: Sequence[tuple[float, int]]) -> float:
    return float(np.sqrt(sum(s for s, _ in parts) / sum(n for _, n in parts)))


def assemble_metrics(
    ds: Dataset,
    tp: TrainParams,
    kinds: Sequence[str],
    finals: Sequence[FinalOutput],
    seq_heldout: dict[str, float],
    ho: HeldoutErrors,
    policy: HILPolicy,
) -> TrainMetrics:
    """The dataset's :class:`TrainMetrics` from the combined fits (``seq_heldout``: the sequencers'
    held-out accuracies, :func:`combine_sequential`)."""
    curve = np.asarray(_pooled_curve(finals))
    per = {
        o.primitive: PrimitiveMetrics(
            train_rmse_m=_pooled([o.recon]),
            heldout_rmse_m=ho.per_primitive_m["vae"].get(o.primitive),
            nearest_demo_rmse_m=ho.per_primitive_m["nearest_demo"].get(o.primitive),
            sample_spread_m=_pooled([o.spread]),
            demo_spread_m=_pooled([o.demo_spread]),
            feasible_fraction=feasible_fraction(policy, ds.primitives[o.primitive], tp),
        )
        for o in finals
    }
    reactive = ReactiveMetrics(
        train_rmse_m=_pooled([o.recon for o in finals]),
        heldout_rmse_m=ho.rmse_m["vae"],
        nearest_demo_rmse_m=ho.rmse_m["nearest_demo"],
        train_time_s=float(sum(o.train_time_s for o in finals)),
        sample_spread_m=_pooled([o.spread for o in finals]),
        demo_spread_m=_pooled([o.demo_spread for o in finals]),
        train_rmse_epoch_mean_m=float(curve.mean()),
        train_rmse_epoch_var_m2=float(curve.var()),
        per_primitive=per,
    )
    s = seq_heldout
    sequential = SequentialMetrics(
        accuracy=s["accuracy"],
        hmm_accuracy=s["hmm_accuracy"],
        accuracy_seen=s["accuracy_seen"],
        unseen_positions=s["unseen_positions"],
        pool_demos=s["pool_demos"],
        pool=dict(policy.config["sequencer_pool"]),
        train_accuracy=policy.sequencer.accuracy(ds.sequences, ds.features),
    )
    return TrainMetrics(
        n_demos=len(ds.demo_ids),
        content_hash=ds.content_hash,
        train_params_hash=train_params_hash(tp),
        model_code_hash=model_code_hash(),
        reactive=reactive,
        sequential=sequential,
        baselines={k: ho.rmse_m[k] for k in kinds if k != "vae"},
        folds=ho.folds,
        sampled=ho.sampled,
    )


FEASIBLE_SAMPLES = 64  # raw samples per training context that feasible_fraction checks


def feasible_fraction(policy: HILPolicy, data: PrimitiveData, tp: TrainParams) -> float | None:
    """Of ``FEASIBLE_SAMPLES`` raw samples of the policy's model of ``data``'s primitive at each of its
    training contexts (joined to the demo's start, as a rollout joins them), the fraction within
    ``train.max_grid_penetration_m`` of the cell's T-bars; ``None`` outside the grid or without a
    limit. Seeded: the same policy gives the same figure."""
    from hil.skills.feasibility import GRID_PRIMITIVES, grid_penetration, spec_for_side

    limit = tp.max_grid_penetration_m
    if limit is None or data.name not in GRID_PRIMITIVES:
        return None
    samples = policy.primitives[data.name].sample(data.context, n=FEASIBLE_SAMPLES, seed=tp.seed)
    depth = [
        grid_penetration(np.stack([join_start(t, traj[0]) for t in s]), spec_for_side(c[0]))
        for s, traj, c in zip(samples, data.trajs, data.context, strict=True)
    ]
    return float(np.mean(np.concatenate(depth) <= limit))


def heldout_reactive(
    ds: Dataset, tp: TrainParams, kinds: Sequence[str], run: Runner = run_here
) -> HeldoutErrors:
    """k-fold held-out errors of ``kinds`` on ``ds`` alone (no final fit, no sequencer)."""
    jobs = [j for j in plan_jobs(ds, tp, kinds, SequencePool.of(ds)) if isinstance(j, HeldoutFit)]
    outputs = run(jobs)
    return combine_heldout(ds, kinds, len({j.fold for j in jobs}), list(zip(jobs, outputs, strict=True)))


def train_one(
    tp: TrainParams,
    name: str,
    datasets_dir: str | Path | None = None,
    out: str | Path | None = None,
    run: Runner = run_here,
    live: Callable[[str], LiveRun | None] | None = None,
) -> TrainResult:
    """Train dataset ``name`` from ``datasets_dir/<name>/`` and save its policy to ``out/<name>/``
    (replaced only once the new one is complete); the sequencer also learns from
    ``train.sequencer_pool``'s datasets in ``datasets_dir``. ``live``: see :func:`train_dataset`."""
    ddir = Path(datasets_dir) if datasets_dir is not None else paths.datasets_dir()
    ds = load_dataset(ddir / name, name, tp.strategy_primitives, tp.strategy_threshold_m)
    pool = load_sequence_pool(ds, ddir, tp.sequencer_pool)
    policy, metrics, curves = train_dataset(ds, tp, pool=pool, run=run, live=live)
    pdir = (Path(out) if out is not None else paths.models_dir()) / name
    policy.save(pdir)
    model_id = policy_model_id(name, pdir)
    tags = {
        "dataset": name,
        "dataset_hash": ds.content_hash,
        "calibration_id": ds.calibration_id,
        "model_id": model_id,
    }
    return TrainResult(
        name,
        model_id,
        str(pdir),
        tags,
        metrics,
        curves["epochs"],
        curves["train_rmse_vs_epoch_m"],
        curves["primitives"],
        curves["heldout"],
    )


def push_policy(
    lake: LakeParams, policy_dir: str | Path, model_id: str, lake_url: str | None = None
) -> list[str]:
    """Upload a saved policy to the lake's ``knowledge/<model_id>/`` (manifest last, repairing
    damaged copies; :meth:`HILPolicy.push`); returns the keys."""
    from hil.lake.store import store_from_params

    return HILPolicy.push(Path(policy_dir), store_from_params(lake, lake_url), model_id).keys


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
    "hil.train.data",
    "hil.train.fits",
    "hil.train.stage",
    "hil.geometry",
    "hil.task",
    "hil.skills.base",
    "hil.components",
    "hil.config",  # the train section -> component configs mapping
    "hil.skills.storage",
    "hil.skills.codec",
    "hil.skills.trend",
    "hil.skills.nets",
    "hil.skills.vae",
    "hil.skills.sequential",
    "hil.skills.baselines",
    "hil.skills.policy",
    "hil.skills.strategies",
    "hil.skills.feasibility",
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


def write_train_outputs(
    results: Sequence[TrainResult],
    metrics_path: str | Path | None = None,
    plots_path: str | Path | None = None,
) -> dict[str, str]:
    """Merge the results into ``data/metrics/train.json`` and ``data/plots/train_error_vs_epochs.csv``
    (entries of datasets not in ``results`` are kept), and the headline figures beside the metrics
    (:mod:`hil.headline`); each written atomically."""
    import pandas as pd

    mpath = Path(metrics_path) if metrics_path is not None else paths.metrics_dir() / "train.json"
    ppath = Path(plots_path) if plots_path is not None else paths.plots_dir() / "train_error_vs_epochs.csv"
    all_metrics: dict[str, Any] = read_json(mpath) if mpath.is_file() else {}
    curves: list[dict[str, Any]] = []
    for r in results:
        all_metrics[r.dataset] = r.metrics.to_json()
        curves += [
            {"dataset": r.dataset, "epoch": e, "train_rmse_m": v}
            for e, v in zip(r.epochs, r.train_rmse_vs_epoch_m, strict=True)
        ]
    mpath.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(mpath, json.dumps(all_metrics, indent=1, sort_keys=True))
    write_headline(headline_path("train", mpath.parent), train_headline(all_metrics))
    names = {r.dataset for r in results}
    plot = pd.DataFrame(curves, columns=["dataset", "epoch", "train_rmse_m"])
    if ppath.is_file():
        old = pd.read_csv(ppath)
        old = old[~old["dataset"].isin(names)]
        plot = pd.concat([old, plot], ignore_index=True) if len(old) else plot
    ppath.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(ppath, plot.sort_values(["dataset", "epoch"]).to_csv(index=False, float_format="%.9g"))
    return {"metrics": str(mpath), "plots": str(ppath)}
