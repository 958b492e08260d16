"""What the train stage measured, as typed, frozen records: the DVC metrics, the report, MLflow and
the benchmarks read these fields instead of digging through nested dicts.

:meth:`TrainMetrics.to_json` is the per-dataset entry of ``data/metrics/train.json`` and of a
policy's ``metrics.json`` (there without :data:`RUN_FACTS`); :meth:`TrainMetrics.from_json` reads
either back. Errors are position RMSE in metres; accuracies are shares of next-primitive positions.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

RUN_FACTS = frozenset({"train_time_s"})  # metrics that describe the run, not the model


def without_run_facts(doc: Any) -> Any:
    """``doc`` (nested dicts/lists) without the :data:`RUN_FACTS` keys, at any depth."""
    if isinstance(doc, dict):
        return {k: without_run_facts(v) for k, v in doc.items() if k not in RUN_FACTS}
    if isinstance(doc, list):
        return [without_run_facts(v) for v in doc]
    return doc


@dataclass(frozen=True)
class PrimitiveMetrics:
    """One primitive: training (reconstruction) and held-out errors, and the spreads of the model's
    samples and of the demos about its prior mean."""

    train_rmse_m: float
    heldout_rmse_m: float | None
    nearest_demo_rmse_m: float | None
    sample_spread_m: float
    demo_spread_m: float
    # Of the model's raw samples at the training contexts, the fraction whose tile stays within
    # train.max_grid_penetration_m of the cell's T-bars: what the policy's truncation keeps
    # (hil.skills.feasibility). None: a primitive outside the grid, or no limit.
    feasible_fraction: float | None = None


@dataclass(frozen=True)
class ReactiveMetrics:
    """The reactive skill (one VAE per primitive), pooled over primitives, and per primitive."""

    train_rmse_m: float
    heldout_rmse_m: float
    nearest_demo_rmse_m: float
    train_time_s: float
    sample_spread_m: float
    demo_spread_m: float
    train_rmse_epoch_mean_m: float
    train_rmse_epoch_var_m2: float
    per_primitive: dict[str, PrimitiveMetrics]


@dataclass(frozen=True)
class SequentialMetrics:
    """The sequencer: held-out next-primitive accuracy of the GRU and the HMM (k-fold), the GRU's
    accuracy over positions a training demo had seen, and what the pool added."""

    accuracy: float
    hmm_accuracy: float
    accuracy_seen: float
    unseen_positions: float
    pool_demos: float
    pool: dict[str, str]  # dataset -> content hash of every dataset the sequencer learned from
    train_accuracy: float


@dataclass(frozen=True)
class SampledScores:
    """Held-out scores of one model kind from its own samples, no strategy given
    (:mod:`hil.train.scores`): pooled over the scored folds' held-out segments, and per primitive
    (the same :data:`hil.train.scores.METRICS`)."""

    nll: float  # nats per held-out position
    min_ade_m: float  # best of K = 6
    min_fde_m: float
    mode_rmse_m: float  # the most likely strategy's mean
    coverage90: float  # share of held-out coordinates inside the central 90 % interval
    segments: int
    per_primitive: dict[str, dict[str, float]]


@dataclass(frozen=True)
class TrainMetrics:
    """Everything measured for one dataset (the entry of ``data/metrics/train.json``)."""

    n_demos: int
    content_hash: str
    train_params_hash: str
    model_code_hash: str
    reactive: ReactiveMetrics
    sequential: SequentialMetrics
    baselines: dict[str, float]  # model kind -> held-out RMSE (m), given the strategy (an oracle)
    folds: int
    sampled: dict[str, SampledScores] = field(default_factory=dict)  # model kind -> scores, no strategy given

    def to_json(self, run_facts: bool = True) -> dict[str, Any]:
        """The JSON entry; without ``run_facts`` (the policy's own copy), no timings."""
        doc = asdict(self)
        doc["baselines"] = {k: {"heldout_rmse_m": v} for k, v in self.baselines.items()}
        return doc if run_facts else without_run_facts(doc)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TrainMetrics:
        """Read an entry back (a policy's copy without timings reads ``train_time_s`` as 0)."""
        r = dict(d["reactive"])
        r.setdefault("train_time_s", 0.0)
        r["per_primitive"] = {n: PrimitiveMetrics(**m) for n, m in r["per_primitive"].items()}
        return cls(
            n_demos=int(d["n_demos"]),
            content_hash=str(d["content_hash"]),
            train_params_hash=str(d["train_params_hash"]),
            model_code_hash=str(d["model_code_hash"]),
            reactive=ReactiveMetrics(**r),
            sequential=SequentialMetrics(**d["sequential"]),
            baselines={k: float(v["heldout_rmse_m"]) for k, v in d["baselines"].items()},
            folds=int(d["folds"]),
            sampled={k: SampledScores(**v) for k, v in d.get("sampled", {}).items()},
        )


@dataclass(frozen=True)
class PrimitiveCurves:
    """Per-epoch training loss of a primitive's final model, its validation loss on one held-out
    fold, and how long its fit took (s)."""

    loss: list[float]
    val_loss: list[float]
    train_time_s: float
    n_segments: int


@dataclass(frozen=True)
class HeldoutErrors:
    """k-fold held-out RMSE (m) per model kind (and ``nearest_demo``): pooled, per primitive, and
    per held-out demo over all its primitives (for paired comparisons of the models); and the
    sampled scores of the scored folds, no strategy given."""

    folds: int
    rmse_m: dict[str, float]
    per_primitive_m: dict[str, dict[str, float]]
    per_demo_m: dict[str, dict[str, float]]
    val_loss: dict[str, list[float]]
    sampled: dict[str, SampledScores] = field(default_factory=dict)


@dataclass(frozen=True)
class TrainResult:
    """One trained dataset: where the policy went, what was measured, and the training curves."""

    dataset: str
    model_id: str
    policy_dir: str
    tags: dict[str, str]
    metrics: TrainMetrics
    epochs: list[int]  # the epochs of train_rmse_vs_epoch_m
    train_rmse_vs_epoch_m: list[float]  # pooled over primitives
    primitives: dict[str, PrimitiveCurves] = field(default_factory=dict)
    heldout: HeldoutErrors | None = None

    def summary(self) -> dict[str, Any]:
        """The small per-dataset summary ``hil train`` prints."""
        m = self.metrics
        return {
            "model_id": self.model_id,
            "policy_dir": self.policy_dir,
            "n_demos": m.n_demos,
            "train_rmse_m": m.reactive.train_rmse_m,
            "heldout_rmse_m": m.reactive.heldout_rmse_m,
            "nearest_demo_rmse_m": m.reactive.nearest_demo_rmse_m,
            "train_time_s": m.reactive.train_time_s,
            "gru_accuracy": m.sequential.accuracy,
            "hmm_accuracy": m.sequential.hmm_accuracy,
            "baselines_heldout_rmse_m": dict(m.baselines),
        }
