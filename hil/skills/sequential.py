"""Sequential skill: which primitive comes next, given the primitives so far (GRU; HMM baseline).

A sequence is a list of primitive names (``approach, grasp, ...``, optional ``adjust``/``release``,
repeats for multi-tile tasks). The models predict the next token, including :data:`END` after the
last primitive. Optional observation features ``(len(seq) + 1, n_feat)`` per sequence (or one static
``(n_feat,)`` row, broadcast): row ``k`` is what is observed when choosing token ``k`` (e.g. the task's
``n_cells`` and the tile's offset from its cell centre at the end of primitive ``k - 1``), row
``len(seq)`` is what is observed when deciding to end. The GRU sees the token history and features;
the HMM sees tokens only (it cannot use the observation that explains an optional ``adjust``).

Configured by :class:`hil.components.GRUConfig` / :class:`hil.components.HMMConfig`,
registered as sequencers ``"gru"`` / ``"hmm"`` (:mod:`hil.skills.base`).
Files: ``model.safetensors`` + ``model.json``; never pickle.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.components import GRUConfig, HMMConfig
from hil.skills.base import Stored, check_kind, fit_config, register_sequencer, stored_config

Array = NDArray[np.float64]

PRIMITIVES = ("approach", "grasp", "lift", "transport", "tilt", "insert", "level", "lower")
OPTIONAL = ("adjust", "release")
START = "<start>"
END = "<end>"


def build_vocab(sequences: Sequence[Sequence[str]]) -> list[str]:
    """Output vocabulary: the known primitives in order, then unseen names sorted, then :data:`END`."""
    known = [*PRIMITIVES, *OPTIONAL]
    seen = {p for s in sequences for p in s}
    for bad in (START, END):
        if bad in seen:
            raise ValueError(f"sequences must not contain the reserved token {bad!r}")
    return known + sorted(seen - set(known)) + [END]


def _features_for(
    sequences: Sequence[Sequence[str]], features: Sequence[ArrayLike] | ArrayLike | None
) -> list[Array]:
    """Per sequence ``(len + 1, n_feat)`` (``n_feat = 0`` without features)."""
    if features is None:
        return [np.zeros((len(s) + 1, 0)) for s in sequences]
    if len(features) != len(sequences):  # type: ignore[arg-type]
        raise ValueError(f"features: {len(features)} entries for {len(sequences)} sequences")  # type: ignore[arg-type]
    out = []
    for i, (s, f) in enumerate(zip(sequences, features, strict=True)):  # type: ignore[arg-type]
        a = np.asarray(f, dtype=float)
        if a.ndim == 1:
            a = np.broadcast_to(a, (len(s) + 1, a.shape[0])).copy()
        if a.ndim != 2 or a.shape[0] != len(s) + 1:
            raise ValueError(
                f"features[{i}] must have shape ({len(s) + 1}, n_feat) or (n_feat,), got {a.shape}"
            )
        out.append(a)
    widths = {a.shape[1] for a in out}
    if len(widths) > 1:
        raise ValueError(f"features have differing widths {sorted(widths)}")
    return out


def _targets(seq: Sequence[str], vocab: list[str]) -> list[int]:
    index = {p: i for i, p in enumerate(vocab)}
    try:
        return [index[p] for p in seq] + [index[END]]
    except KeyError as e:
        raise ValueError(f"primitive {e.args[0]!r} not in the model's vocabulary {vocab}") from None


def _build_gru(n_in: int, hidden: int, n_out: int) -> Any:
    from hil.skills.nets import GRUSeq

    return GRUSeq(n_in, hidden, n_out)


def _class_weights(y: Any, mask: Any, n_classes: int) -> Any:
    """``n / (classes seen * count)`` per next-token class seen over the training positions (as
    scikit-learn's ``"balanced"``), 0 for a class never seen."""
    import torch

    counts = torch.bincount(y[mask], minlength=n_classes).double()
    seen = counts > 0
    return torch.where(seen, counts.sum() / seen.sum() / counts.clamp(min=1), 0.0).float()


@register_sequencer
class SequentialSkill(Stored):
    """GRU over (previous token one-hot, observation features) -> logits of the next token.

    A small ensemble: ``members`` GRUs trained alike from different seeds, their next-token
    probabilities averaged (with a dozen demonstrations one GRU's decision boundary, e.g. where a
    tile's offset calls for an ``adjust``, or when its tile count says "end", depends on its seed).
    ``config``: its :class:`GRUConfig`; ``fitted``: the seed and the feature width ``n_feat``.
    """

    kind: ClassVar[str] = "gru"
    config_class: ClassVar[type[GRUConfig]] = GRUConfig
    fitted_keys: ClassVar[tuple[str, ...]] = ("seed", "n_feat")

    def __init__(
        self,
        net: Any,
        vocab: list[str],
        feat_mean: Array,
        feat_std: Array,
        config: GRUConfig,
        fitted: dict[str, Any],
    ) -> None:
        self.nets: list[Any] = list(net) if isinstance(net, (list, tuple)) else [net]
        self.vocab = vocab
        self.feat_mean = np.asarray(feat_mean, dtype=float)
        self.feat_std = np.asarray(feat_std, dtype=float)
        self.config = config
        self.fitted = fitted
        self.history: dict[str, list[float]] = {}

    @property
    def net(self) -> Any:
        """The first member network."""
        return self.nets[0]

    def _proba(self, x: Any) -> Any:
        """Mean over members of the softmax next-token probabilities ``(batch, steps, vocab)``."""
        import torch

        with torch.no_grad():
            return torch.stack([torch.softmax(n(x), dim=-1) for n in self.nets]).mean(dim=0)

    @property
    def n_in_tokens(self) -> int:
        """Width of the one-hot token input (START shares END's slot)."""
        return len(self.vocab)  # START takes the slot of END (END is never an input)

    def _inputs(self, seq: Sequence[str], feats: Array) -> Array:
        """``(len(seq) + 1, n_tokens + n_feat)``: row k = one-hot of token k-1 (START for k=0) + feats[k]."""
        index = {p: i for i, p in enumerate(self.vocab)}
        oh = np.zeros((len(seq) + 1, self.n_in_tokens))
        oh[0, index[END]] = 1.0  # the END slot doubles as START
        for k, p in enumerate(seq):
            if p not in index:
                raise ValueError(f"primitive {p!r} not in the model's vocabulary {self.vocab}")
            oh[k + 1, index[p]] = 1.0
        f = (feats - self.feat_mean) / self.feat_std if feats.shape[1] else feats
        return np.concatenate([oh, f], axis=1)

    @classmethod
    def fit(
        cls,
        sequences: Sequence[Sequence[str]],
        features: Sequence[ArrayLike] | None = None,
        config: GRUConfig | None = None,
        *,
        seed: int = 0,
    ) -> SequentialSkill:
        """Train by teacher forcing (cross-entropy over every next-token position incl. END).

        ``sequences``: lists of primitive names; ``features``: per sequence ``(len + 1, n_feat)`` or
        ``(n_feat,)``, or ``None``; ``config``: :class:`GRUConfig` (default its defaults). Full-batch
        Adam; seeded (torch RNG forked, nothing global).
        ``feature_noise``: std of Gaussian noise added to the standardised features each epoch (why:
        with a dozen sequences the GRU otherwise keys on incidental feature values, e.g. a tile's
        sub-millimetre offset, instead of counting tiles in its history; small enough, about a quarter
        of a decade of the log10 offset, that a tile off by a few millimetres and one off by a
        centimetre stay apart). ``members``: GRUs in the ensemble; member ``m`` is built and noised
        from ``seed + 7919 m`` (member 0 from ``seed``). ``class_weight``: ``"balanced"`` (default)
        weighs each next-token class by its inverse frequency over the training positions, ``None``
        not at all. Why: an optional step is rare (two ``adjust`` among a dozen ``lower`` after
        ``level``); unweighted, its boundary in the observed offset sits next to the few offsets
        that called for it (a held-out tile 9 mm off, less than any training adjust's 23-31 mm and
        more than any lowered tile's 2.6 mm, was lowered unadjusted); balanced, it lies about
        midway between the two groups (``tests/test_skills.py``).
        """
        import torch

        cfg = fit_config(cls, config)
        if not sequences:
            raise ValueError("no sequences to fit")
        feats = _features_for(sequences, features)
        allf = np.concatenate(feats, axis=0)
        mean = allf.mean(axis=0)
        std = np.maximum(allf.std(axis=0), 1e-6)
        vocab = build_vocab(sequences)
        nets = []
        for m in range(cfg.members):
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed + 7919 * m)
                nets.append(_build_gru(len(vocab) + allf.shape[1], cfg.hidden, len(vocab)))
        model = cls(nets, vocab, mean, std, cfg, {"seed": int(seed), "n_feat": int(allf.shape[1])})
        x, y, mask = model._batch(sequences, feats)
        weight = _class_weights(y, mask, len(vocab)) if cfg.class_weight == "balanced" else None
        seeds = [seed + 7919 * m + 1 for m in range(cfg.members)]
        model.history = {"loss": model._train_members((x, y, mask), weight, seeds).tolist()}
        return model

    def _train_members(self, batch: tuple[Any, Any, Any], weight: Any, seeds: list[int]) -> Array:
        """Train every member on ``batch`` (inputs, targets, mask of :meth:`_batch`), side by side as
        one :class:`hil.skills.nets.StackedGRUs` (each member moves as if trained alone); the
        per-epoch loss, mean over members. Member ``m``'s feature noise is drawn from a generator
        seeded with ``seeds[m]``."""
        import torch

        from hil.skills.nets import StackedGRUs

        x, y, mask = batch
        cfg = self.config
        stacked = StackedGRUs(self.nets)
        opt = torch.optim.Adam(stacked.parameters(), lr=cfg.lr, foreach=True)
        gens = [torch.Generator().manual_seed(s) for s in seeds]
        n_tok = self.n_in_tokens
        noisy = cfg.feature_noise > 0 and x.shape[2] > n_tok
        losses = np.zeros(cfg.epochs)
        for e in range(cfg.epochs):
            xs = []
            for gen in gens:
                xi = x
                if noisy:
                    noise = torch.zeros_like(x)
                    noise[..., n_tok:] = cfg.feature_noise * torch.randn(x[..., n_tok:].shape, generator=gen)
                    xi = x + noise * mask[..., None]
                xs.append(xi)
            member_losses = [
                torch.nn.functional.cross_entropy(logits[mask], y[mask], weight=weight)
                for logits in stacked(xs)
            ]
            opt.zero_grad()
            torch.stack(member_losses).sum().backward()  # type: ignore[no-untyped-call]
            opt.step()
            for loss in member_losses:
                losses[e] += float(loss.detach()) / cfg.members
        stacked.unstack(self.nets)
        for net in self.nets:
            net.eval()
        return losses

    def _batch(self, sequences: Sequence[Sequence[str]], feats: list[Array]) -> tuple[Any, Any, Any]:
        import torch

        L = max(len(s) for s in sequences) + 1
        width = self.n_in_tokens + self.fitted["n_feat"]
        x = np.zeros((len(sequences), L, width))
        y = np.zeros((len(sequences), L), dtype=np.int64)
        mask = np.zeros((len(sequences), L), dtype=bool)
        for i, (s, f) in enumerate(zip(sequences, feats, strict=True)):
            x[i, : len(s) + 1] = self._inputs(s, f)
            y[i, : len(s) + 1] = _targets(s, self.vocab)
            mask[i, : len(s) + 1] = True
        return torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(y), torch.as_tensor(mask)

    def predict_proba(self, history: Sequence[str], features: ArrayLike | None = None) -> dict[str, float]:
        """Probabilities of the next token after ``history`` (features ``(len(history) + 1, n_feat)``
        or ``(n_feat,)``: the observations up to now)."""
        import torch

        f = _features_for([list(history)], None if features is None else [features])[0]
        if f.shape[1] != self.fitted["n_feat"]:
            raise ValueError(f"features must have {self.fitted['n_feat']} columns, got {f.shape[1]}")
        x = torch.as_tensor(self._inputs(history, f)[None], dtype=torch.float32)
        p = self._proba(x)[0, -1].double().numpy()
        return dict(zip(self.vocab, p.tolist(), strict=True))

    def predict_next(self, history: Sequence[str], features: ArrayLike | None = None) -> str:
        """The most likely next primitive name, or :data:`END`."""
        p = self.predict_proba(history, features)
        return max(p, key=lambda k: p[k])

    def predictions(
        self, sequences: Sequence[Sequence[str]], features: Sequence[ArrayLike] | None = None
    ) -> list[list[str]]:
        """Per sequence, the predicted next token at each of its ``len + 1`` positions (teacher
        forcing: position ``k`` sees the true history ``seq[:k]`` and the observations up to it)."""
        feats = _features_for(sequences, features)
        x, _, _ = self._batch(sequences, feats)
        pred = self._proba(x).argmax(dim=-1).numpy()
        return [[self.vocab[int(j)] for j in pred[i, : len(s) + 1]] for i, s in enumerate(sequences)]

    def accuracy(
        self, sequences: Sequence[Sequence[str]], features: Sequence[ArrayLike] | None = None
    ) -> float:
        """Share of next-token positions (incl. END) predicted right by teacher forcing, in [0, 1]."""
        pairs = [
            (p, want)
            for s, pred in zip(sequences, self.predictions(sequences, features), strict=True)
            for p, want in zip(pred, [*s, END], strict=True)
        ]
        return sum(p == want for p, want in pairs) / max(len(pairs), 1)

    def state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Arrays and JSON config to store the model (no pickle)."""
        out = {
            f"net.{m}.{k}": v.detach().cpu().numpy().copy()
            for m, net in enumerate(self.nets)
            for k, v in net.state_dict().items()
        }
        out["feat_mean"] = self.feat_mean
        out["feat_std"] = self.feat_std
        return out, {**self.config.model_dump(), **self.fitted, "vocab": self.vocab}

    @classmethod
    def from_state(cls, tensors: dict[str, np.ndarray], config: dict[str, Any]) -> SequentialSkill:
        """Rebuild from what :meth:`state` returned (inverse of it); the config part validated
        through :class:`GRUConfig` (a :class:`ValueError` naming a bad field)."""
        import torch

        check_kind(cls, config)
        single = "members" not in config  # a single-GRU model stored before ensembles
        stored = {**config, "members": 1} if single else config
        cfg, fitted = stored_config(cls, stored, skip=("vocab",), required=("vocab", "n_feat"))
        vocab = list(config["vocab"])
        nets = []
        for m in range(cfg.members):
            prefix = "net." if single else f"net.{m}."
            net = _build_gru(len(vocab) + fitted["n_feat"], cfg.hidden, len(vocab))
            net.load_state_dict(
                {
                    k[len(prefix) :]: torch.from_numpy(np.array(v))
                    for k, v in tensors.items()
                    if k.startswith(prefix)
                }
            )
            net.eval()
            nets.append(net)
        return cls(nets, vocab, tensors["feat_mean"], tensors["feat_std"], cfg, fitted)


@register_sequencer
class HMMSequencer(Stored):
    """Discrete HMM over token sequences (each ending in END), fitted by hmmlearn's EM.

    Prediction: forward-filter the history, then ``p(next) = alpha @ A @ B``. Features are accepted
    for interface parity and ignored: an HMM over tokens cannot see observations. ``config``: its
    resolved :class:`HMMConfig` (``n_states`` as used); ``fitted``: the seed.
    """

    kind: ClassVar[str] = "hmm"
    config_class: ClassVar[type[HMMConfig]] = HMMConfig
    fitted_keys: ClassVar[tuple[str, ...]] = ("seed",)

    def __init__(
        self,
        startprob: Array,
        transmat: Array,
        emission: Array,
        vocab: list[str],
        config: HMMConfig,
        fitted: dict[str, Any],
    ) -> None:
        self.startprob = np.asarray(startprob, dtype=float)
        self.transmat = np.asarray(transmat, dtype=float)
        self.emission = np.asarray(emission, dtype=float)
        self.vocab = vocab
        self.config = config
        self.fitted = fitted

    @classmethod
    def fit(
        cls,
        sequences: Sequence[Sequence[str]],
        features: Sequence[ArrayLike] | None = None,
        config: HMMConfig | None = None,
        *,
        seed: int = 0,
    ) -> HMMSequencer:
        """EM for ``epochs`` iterations (seeded); ``n_states`` defaults to the number of distinct
        tokens + 1. ``features`` are ignored (parity with the GRU)."""
        from hmmlearn.hmm import CategoricalHMM

        cfg = fit_config(cls, config)
        if not sequences:
            raise ValueError("no sequences to fit")
        vocab = build_vocab(sequences)
        ids = [_targets(s, vocab) for s in sequences]
        distinct = len({i for s in ids for i in s})
        k = int(cfg.n_states or distinct + 1)
        X = np.concatenate(ids).reshape(-1, 1)
        hmm = CategoricalHMM(
            n_components=k, n_features=len(vocab), n_iter=int(cfg.epochs), random_state=int(seed), tol=1e-4
        )
        log = logging.getLogger("hmmlearn")
        level = log.level
        log.setLevel(logging.ERROR)  # its "degenerate solution" warning is expected on few demos
        try:
            hmm.fit(X, lengths=[len(s) for s in ids])
        finally:
            log.setLevel(level)
        resolved = cfg.model_copy(update={"n_states": k})
        return cls(hmm.startprob_, hmm.transmat_, hmm.emissionprob_, vocab, resolved, {"seed": int(seed)})

    def predict_proba(self, history: Sequence[str], features: ArrayLike | None = None) -> dict[str, float]:
        """Next-token probabilities after ``history`` (scaled forward algorithm)."""
        index = {p: i for i, p in enumerate(self.vocab)}
        alpha = self.startprob.copy()
        for p in history:
            if p not in index:
                raise ValueError(f"primitive {p!r} not in the model's vocabulary {self.vocab}")
            alpha = alpha * self.emission[:, index[p]]
            s = alpha.sum()
            alpha = alpha / s if s > 0 else np.full_like(alpha, 1.0 / len(alpha))
            alpha = alpha @ self.transmat
        probs = alpha @ self.emission
        return dict(zip(self.vocab, (probs / probs.sum()).tolist(), strict=True))

    def predict_next(self, history: Sequence[str], features: ArrayLike | None = None) -> str:
        """The most likely next primitive name, or :data:`END` (features ignored)."""
        p = self.predict_proba(history)
        return max(p, key=lambda k: p[k])

    def accuracy(
        self, sequences: Sequence[Sequence[str]], features: Sequence[ArrayLike] | None = None
    ) -> float:
        """Share of next-token positions (incl. END) predicted right, in [0, 1]."""
        hits = total = 0
        for s in sequences:
            for k, want in enumerate([*s, END]):
                hits += self.predict_next(s[:k]) == want
                total += 1
        return hits / max(total, 1)

    def state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Arrays and JSON config to store the model (no pickle)."""
        t = {"startprob": self.startprob, "transmat": self.transmat, "emission": self.emission}
        return t, {**self.config.model_dump(), **self.fitted, "vocab": self.vocab}

    @classmethod
    def from_state(cls, tensors: dict[str, np.ndarray], config: dict[str, Any]) -> HMMSequencer:
        """Rebuild from what :meth:`state` returned (inverse of it); the config part validated
        through :class:`HMMConfig` (a :class:`ValueError` naming a bad field)."""
        cfg, fitted = stored_config(cls, config, skip=("vocab",), required=("vocab",))
        vocab = list(config["vocab"])
        return cls(tensors["startprob"], tensors["transmat"], tensors["emission"], vocab, cfg, fitted)
