"""HILPolicy: the sequencer + one reactive model per primitive, rolled out on a task; dual storage.

Frames: each primitive's trajectory lives in its target cell frame (``hil.task.Task.T_world_cell``),
poses ``(x, y, z, qx, qy, qz, qw)`` in metres, quaternions scalar-last. A primitive's context is
:func:`primitive_context` = ``[tile_side_m, start pose in the cell frame (7), one-hot of the
demonstrated strategy (k, none for k = 1)]`` (:mod:`hil.skills.strategies`); the sequencer's
observation row is :func:`observation` = ``[n_cells, log10(xy offset of the tile from its cell centre
+ 1e-4 m)]`` (log scale: the offsets that call for an ``adjust`` are millimetres, those in transit
metres).

Storage (the paper's "dual storage", pickle-free): ``policy.safetensors`` (every array of every
model), ``policy.json`` (configs, durations), ``trajectories.csv`` (the learned mean trajectory of
each primitive, human- and robot-readable), ``metrics.json`` and ``MANIFEST.sha256`` (sha256 of every
other file, ``sha256sum`` format). :meth:`HILPolicy.load` verifies the manifest before reading.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.geometry import normalize_quat, transform_poses
from hil.io import sha256_file
from hil.lake.knowledge import KnowledgePush
from hil.skills.base import SEQUENCERS, model_class, sequencer_class
from hil.skills.sequential import END
from hil.skills.storage import prefixed, unprefixed
from hil.skills.strategies import one_hot
from hil.task import Task, TileSpec

Array = NDArray[np.float64]

FORMAT = "hil-policy/1"
POLICY_FILES = ("policy.safetensors", "policy.json", "trajectories.csv", "metrics.json")
MANIFEST = "MANIFEST.sha256"
PICKLE_SUFFIXES = (".pkl", ".pickle", ".pt", ".pth", ".ckpt", ".joblib")
START_COLS = tuple(range(1, 8))  # context columns holding the start pose (the trajectory's dims 0..6)
QUAT_SLICE = (3, 7)
# The cell frame is mirror-symmetric in x and y (a square tile in a square opening): the reactive
# models may canonicalise a primitive by the sign of its start along these dims (TrajectoryCodec).
MIRROR_DIMS = (0, 1)
OFFSET_FLOOR_M = 1e-4


class ManifestError(ValueError):
    """A stored policy whose files do not match its manifest (tampered, truncated or incomplete)."""


def primitive_context(
    tile_side: float, start_pose_cell: ArrayLike, strategy: ArrayLike | None = None
) -> Array:
    """Context ``(8 + k,)`` of a primitive: tile side (m), the start pose ``(7,)`` in the cell frame
    and the one-hot ``(k,)`` of the demonstrated strategy (:mod:`hil.skills.strategies`; none for one)."""
    p = np.asarray(start_pose_cell, dtype=float).reshape(7)
    extra = np.zeros(0) if strategy is None else np.asarray(strategy, dtype=float).ravel()
    return np.concatenate([[float(tile_side)], p, extra])


def observation(n_cells: int, pose_cell: ArrayLike) -> Array:
    """Sequencer observation ``(2,)``: task cell count and log10 of the tile's xy offset (m) from the
    cell centre (``pose_cell (7,)`` in the cell frame)."""
    p = np.asarray(pose_cell, dtype=float)
    return np.array([float(n_cells), np.log10(np.hypot(p[0], p[1]) + OFFSET_FLOOR_M)])


def model_id(name: str, policy_dir: str | Path) -> str:
    """The lake / registry id of a saved policy: ``<name>-<sha256 of its MANIFEST.sha256, 16 hex>``
    (:func:`hil.lake.knowledge.knowledge_id`).

    The manifest lists the sha256 of every policy file, so the id names these exact bytes: the same
    policy saved again gets the same id, and any other content (weights, config or metrics) another.
    """
    from hil.lake.knowledge import knowledge_id

    return knowledge_id(name, policy_dir)


def write_manifest(directory: Path, files: tuple[str, ...] = POLICY_FILES) -> str:
    """Write ``MANIFEST.sha256`` over ``files``; returns the manifest's own sha256."""
    from hil.lake.knowledge import write_manifest as write

    return write(directory, files)


def verify_manifest(directory: Path) -> dict[str, str]:
    """Check every file named in ``MANIFEST.sha256`` (and that the required ones are named and no
    pickle sits beside them); returns ``{file: sha256}``. Raises :class:`ManifestError` naming the file."""
    d = Path(directory)
    mf = d / MANIFEST
    if not mf.is_file():
        raise ManifestError(f"{mf}: missing manifest; refusing to load an unverified policy")
    pickles = sorted(p.name for p in d.iterdir() if p.suffix.lower() in PICKLE_SUFFIXES)
    if pickles:
        raise ManifestError(f"{d}: refusing a policy directory holding pickle-format files {pickles}")
    listed: dict[str, str] = {}
    for i, line in enumerate(mf.read_text().splitlines(), 1):
        parts = line.split()
        if len(parts) != 2 or len(parts[0]) != 64:
            raise ManifestError(f"{mf}:{i}: malformed manifest line {line!r}")
        digest, name = parts
        if "/" in name or name.startswith("."):
            raise ManifestError(f"{mf}:{i}: file name {name!r} must be a plain name in the policy directory")
        listed[name] = digest
    for name in POLICY_FILES:
        if name not in listed:
            raise ManifestError(f"{mf}: does not list {name}")
    for name, digest in listed.items():
        p = d / name
        if not p.is_file():
            raise ManifestError(f"{p}: listed in the manifest but missing")
        got = sha256_file(p)
        if got != digest:
            raise ManifestError(
                f"{p}: sha256 {got[:12]}... does not match the manifest ({digest[:12]}...): tampered or corrupt"
            )
    return listed


@dataclass
class Rollout:
    """One rolled-out task (see docs/contracts.md).

    ``t (n,)`` s; ``pose_world (n, 7)`` tile pose in the world; ``pose_cell (n, 7)`` the same in the
    frame of the cell being worked on; ``primitive (n,)`` names; ``cell (n,)`` ints;
    ``uncertainty``: per primitive, metres (RMS position spread of K samples about their mean;
    predictive samples where the model has them: ``ReactiveSkill.sample(predictive=True)``).
    """

    t: Array
    pose_world: Array
    pose_cell: Array
    primitive: NDArray[np.str_]
    cell: NDArray[np.int64]
    uncertainty: dict[str, float] = field(default_factory=dict)
    segments: list[tuple[str, int, int]] = field(default_factory=list)
    attempts: int = 1  # rollouts the policy drew for this one (its feasibility truncation)
    grid_penetration_m: float | None = None  # its tile's deepest into a T-bar of its cells (checked)

    @property
    def sequence(self) -> list[str]:
        """Primitive names in order, one per executed primitive (``segments``: name, first, end index)."""
        return [name for name, _, _ in self.segments]


class HILPolicy:
    """Composes a sequencer (``gru`` or ``hmm``) and one trajectory model per primitive."""

    def __init__(
        self,
        sequencer: Any,
        primitives: Mapping[str, Any],
        durations: Mapping[str, float],
        config: dict[str, Any] | None = None,
        metrics: dict[str, Any] | None = None,
    ) -> None:
        self.sequencer = sequencer
        self.primitives = dict(primitives)
        self.durations = {k: float(v) for k, v in durations.items()}
        self.config = {"max_len": 40, "samples": 16, "mean_context": {}, **(config or {})}
        self.metrics = dict(metrics or {})
        missing = [p for p in self.primitives if p not in self.durations]
        if missing:
            raise ValueError(f"no duration for primitives {missing}")

    # -- rollout ----------------------------------------------------------------------------
    @property
    def strategies(self) -> list[int]:
        """Demonstrations per demonstrated strategy (index = strategy; 0 is the most demonstrated)."""
        return [int(c) for c in self.config.get("strategies") or [1]]

    def rollout(
        self,
        task: Task,
        start_pose_world: ArrayLike,
        seed: int | None = None,
        sample: bool = False,
        strategy: int = 0,
    ) -> Rollout:
        """Roll the hierarchy out on ``task`` from the tile's pick-up pose ``start_pose_world (7,)``.

        ``strategy`` picks which demonstrated way of doing the task to follow (see
        :attr:`strategies`); every primitive model is conditioned on it.

        The sequencer picks each next primitive (bounded by ``config["max_len"]``); the primitive's
        model generates its trajectory from the current state (its prior mean, or one sample when
        ``sample``); the start mismatch is faded out over the segment so the chain is continuous and
        the segment's end is kept. After a ``release`` an ``approach`` starts the next tile (next
        cell) from ``start_pose_world`` again.

        A sampled rollout is feasible by construction where the policy has a limit
        (``config["feasibility"]``, from ``train.max_grid_penetration_m``): it is the first of up to
        ``candidates`` rollouts (for ``seed``, then ``[seed, k]``) whose tile passes no deeper than
        the limit into a T-bar of its cells in ``tilt``/``insert``/``level`` (:func:`grid_depth`),
        or, if none does, the shallowest. A first rollout that passes is the plain sample for
        ``seed``. ``Rollout.attempts`` says how many were drawn.
        """
        way = self._strategy_vector(strategy)
        feas = self.config.get("feasibility") or {}
        limit = feas.get("max_penetration_m")
        if not sample or limit is None:
            return self._rollout(task, start_pose_world, np.random.default_rng(seed), sample, way)
        # The model's samples truncated to what the grid lets through: the first of its rollouts
        # (seed, then [seed, k]) whose tile stays within the limit of its cells' T-bars.
        best: Rollout | None = None
        n = int(feas.get("candidates", 1))
        for k in range(n):
            rng = np.random.default_rng(seed if k == 0 or seed is None else [seed, k])
            ro = self._rollout(task, start_pose_world, rng, sample, way)
            ro.attempts, ro.grid_penetration_m = k + 1, grid_depth(ro, task.spec)
            if ro.grid_penetration_m <= limit:
                return ro
            if best is None or ro.grid_penetration_m < cast(float, best.grid_penetration_m):
                best = ro
        assert best is not None
        best.attempts = n
        return best

    def _rollout(
        self, task: Task, start_pose_world: ArrayLike, rng: np.random.Generator, sample: bool, way: Array
    ) -> Rollout:
        """One rollout of :meth:`rollout` drawing from ``rng`` (see there)."""
        start = np.asarray(start_pose_world, dtype=float).reshape(7)
        start = np.concatenate([start[:3], normalize_quat(start[3:])])
        side = task.spec.side
        cell = 0
        pose = transform_poses(task.T_cell_world(cell), start[None])[0]
        history: list[str] = []
        feats: list[Array] = []
        trace = _Trace()
        for _ in range(int(self.config["max_len"])):
            feats.append(observation(task.n_cells, pose))
            nxt = self._next(history, np.array(feats))
            if nxt == END:
                break
            if nxt == "approach" and history and history[-1] == "release":
                cell += 1
                if cell >= task.n_cells:
                    break  # the sequencer asks for more tiles than the task has cells
                pose = transform_poses(task.T_cell_world(cell), start[None])[0]
            traj, u = self._primitive(nxt, primitive_context(side, pose, way), pose, rng, sample)
            trace.add(nxt, cell, traj, task.T_world_cell(cell), self.durations[nxt], u)
            pose = traj[-1]
            history.append(nxt)
        return trace.rollout()

    def _strategy_vector(self, strategy: int) -> Array:
        """One-hot ``(k,)`` of demonstrated strategy ``strategy``; ``ValueError`` if the policy has none such."""
        n_strat = len(self.strategies)
        if not 0 <= int(strategy) < n_strat:
            raise ValueError(f"strategy {strategy} is not one of the policy's 0..{n_strat - 1}")
        return one_hot(int(strategy), n_strat)

    def _primitive(
        self, name: str, ctx: Array, pose: Array, rng: np.random.Generator, sample: bool
    ) -> tuple[Array, float]:
        """Primitive ``name``'s trajectory ``(n, 7)`` from ``pose (7,)`` (cell frame) in context ``ctx``,
        and its uncertainty (m). Draws from ``rng``: one seed for the sample (only if ``sample``), then
        one for the spread samples."""
        model = self.primitives[name]
        traj = model.sample(ctx, n=1, seed=int(rng.integers(2**31 - 1)))[0] if sample else model.generate(ctx)
        traj = join_start(traj, pose)
        # Predictive where the model has it: a new demonstration here could vary as much (the
        # demos' spread and the trend's own error), not only as the training demos did.
        kw = {"predictive": True} if getattr(model, "predictive", False) else {}
        spread = model.sample(ctx, n=int(self.config["samples"]), seed=int(rng.integers(2**31 - 1)), **kw)
        return traj, _position_spread(spread)

    def _next(self, history: list[str], feats: Array) -> str:
        """The sequencer's most likely next token among those the policy can do: :data:`END` or a
        primitive it has a model for (a sequencer that learned from other datasets' sequences, see
        ``train.sequencer_pool``, may know a step none of this dataset's demos took)."""
        p: dict[str, float] = self.sequencer.predict_proba(history, feats)
        doable = [k for k in p if k == END or k in self.primitives]
        return max(doable, key=lambda k: p[k])

    def mean_trajectories(self) -> dict[str, Array]:
        """Each primitive's mean trajectory ``(n_steps, 7)`` at its mean training context (cell frame)."""
        out = {}
        for name, model in self.primitives.items():
            ctx = self.config["mean_context"].get(name)
            out[name] = model.generate(None if ctx is None else np.asarray(ctx, dtype=float))
        return out

    # -- storage ----------------------------------------------------------------------------
    def save(self, directory: str | Path) -> dict[str, str]:
        """Write the five policy files into ``directory``; returns ``{file: sha256}``.

        Files are written to a sibling temp directory and swapped into place only when complete
        (:func:`hil.io.staged_dir`), so a failed or interrupted save never leaves a half-written
        policy over a good one. The bytes depend only on the policy: no time or host is recorded,
        so saving the same policy twice gives the same files (and the same :func:`model_id`).
        """
        from safetensors.numpy import save_file

        from hil.io import staged_dir

        d = Path(directory)
        with staged_dir(d) as tmp:
            tensors, seq_cfg = self.sequencer.state()
            arrays = prefixed(tensors, "seq")
            prim_cfg = {}
            for name, model in self.primitives.items():
                t, c = model.state()
                arrays.update(prefixed(t, f"prim.{name}"))
                prim_cfg[name] = c
            save_file(
                {k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(tmp / "policy.safetensors")
            )
            doc = {
                "format": FORMAT,
                "sequencer": seq_cfg,
                "primitives": prim_cfg,
                "durations": self.durations,
                "config": self.config,
            }
            (tmp / "policy.json").write_text(json.dumps(doc, indent=1, sort_keys=True))
            self._write_csv(tmp / "trajectories.csv")
            (tmp / "metrics.json").write_text(json.dumps(self.metrics, indent=1, sort_keys=True))
            write_manifest(tmp)
        return verify_manifest(d)

    def _write_csv(self, path: Path) -> None:
        import pandas as pd

        rows = []
        for name, traj in self.mean_trajectories().items():
            t = self.durations[name] * np.linspace(0.0, 1.0, len(traj))
            for k, (ti, p) in enumerate(zip(t, traj, strict=True)):
                rows.append(
                    {
                        "primitive": name,
                        "step": k,
                        "t_s": float(ti),
                        **dict(zip(["x", "y", "z", "qx", "qy", "qz", "qw"], map(float, p), strict=True)),
                    }
                )
        pd.DataFrame(rows).to_csv(path, index=False, float_format="%.9g")

    @classmethod
    def load(cls, directory: str | Path) -> HILPolicy:
        """Verify ``MANIFEST.sha256`` and load (safetensors + JSON only; pickle is refused)."""
        from safetensors import SafetensorError
        from safetensors.numpy import load_file

        d = Path(directory)
        verify_manifest(d)
        try:
            doc = json.loads((d / "policy.json").read_text())
        except json.JSONDecodeError as e:
            raise ManifestError(f"{d / 'policy.json'}: not valid JSON: {e}") from None
        if doc.get("format") != FORMAT:
            raise ManifestError(f"{d / 'policy.json'}: format {doc.get('format')!r}, expected {FORMAT!r}")
        try:
            arrays = load_file(str(d / "policy.safetensors"))
        except (SafetensorError, OSError) as e:
            raise ManifestError(f"{d / 'policy.safetensors'}: not a safetensors file: {e}") from None
        seq_kind = doc["sequencer"].get("kind")
        if seq_kind not in SEQUENCERS:
            raise ManifestError(f"{d / 'policy.json'}: unknown sequencer kind {seq_kind!r}")
        seq = sequencer_class(seq_kind).from_state(unprefixed(arrays, "seq"), doc["sequencer"])
        prims = {
            name: model_class(cfg.get("kind", "")).from_state(unprefixed(arrays, f"prim.{name}"), cfg)
            for name, cfg in doc["primitives"].items()
        }
        metrics = json.loads((d / "metrics.json").read_text())
        return cls(seq, prims, doc["durations"], doc.get("config"), metrics)

    # -- the lake ---------------------------------------------------------------------------
    @staticmethod
    def push(directory: str | Path, store: Any, model_id: str) -> KnowledgePush:
        """Upload a saved policy to ``knowledge/<model_id>/``, manifest last, verifying and repairing
        what is already stored (:func:`hil.lake.knowledge.push_knowledge`)."""
        from hil.lake.knowledge import push_knowledge

        d = Path(directory)
        verify_manifest(d)
        return push_knowledge(store, d, model_id, required=POLICY_FILES)

    @classmethod
    def pull(cls, store: Any, model_id: str, dest: str | Path) -> HILPolicy:
        """Download ``knowledge/<model_id>/`` to ``dest`` (verified, :func:`hil.lake.knowledge.
        pull_knowledge`) and load it."""
        from hil.lake.knowledge import pull_knowledge

        return cls.load(pull_knowledge(store, model_id, dest))


def grid_depth(ro: Rollout, spec: TileSpec) -> float:
    """Deepest penetration (m) of the rollout's tile into the T-bars of its cells over its ``tilt``,
    ``insert`` and ``level`` segments (:func:`hil.skills.feasibility.grid_penetration`, each segment
    in its own cell's frame); -inf without such a segment."""
    from hil.skills.feasibility import GRID_PRIMITIVES, grid_penetration

    depths = [
        float(grid_penetration(ro.pose_cell[i:j], spec))
        for name, i, j in ro.segments
        if name in GRID_PRIMITIVES and j > i
    ]
    return max(depths, default=-math.inf)


def join_start(traj: Array, start: Array) -> Array:
    """Shift ``traj (n, 7)`` so it starts exactly at ``start (7,)``; the shift fades linearly to zero
    at the last step (the segment's learned end is kept). Quaternions renormalised."""
    out = np.array(traj, dtype=float)
    w = np.linspace(1.0, 0.0, len(out))[:, None]
    q0 = out[0, 3:]
    sq = start[3:] if np.dot(start[3:], q0) >= 0 else -start[3:]
    out[:, :3] += w * (start[:3] - out[0, :3])
    out[:, 3:] += w * (sq - q0)
    out[:, 3:] = normalize_quat(out[:, 3:])
    return out


def _position_spread(samples: Array) -> float:
    """RMS position spread (m) of trajectory samples ``(K, n, 7)`` about their mean."""
    return float(np.sqrt(np.mean(np.sum((samples[..., :3] - samples[..., :3].mean(axis=0)) ** 2, axis=-1))))


@dataclass
class _Trace:
    """A rollout being built, one primitive segment at a time (see :class:`Rollout`)."""

    t: list[Array] = field(default_factory=list)
    pose_cell: list[Array] = field(default_factory=list)
    pose_world: list[Array] = field(default_factory=list)
    names: list[str] = field(default_factory=list)
    cells: list[int] = field(default_factory=list)
    uncertainty: dict[str, float] = field(default_factory=dict)
    segments: list[tuple[str, int, int]] = field(default_factory=list)
    t0: float = 0.0

    def add(self, name: str, cell: int, traj: Array, T_world_cell: Array, duration: float, u: float) -> None:
        """Append primitive ``name``'s trajectory ``traj (n, 7)`` (cell frame, over ``duration`` s) on
        ``cell``; its uncertainty ``u`` (m) raises the primitive's maximum."""
        self.uncertainty[name] = max(self.uncertainty.get(name, 0.0), u)
        n = traj.shape[0]
        tt = self.t0 + duration * np.linspace(0.0, 1.0, n)
        keep = slice(0, n) if not self.t else slice(1, n)  # the first step repeats the previous end
        self.t.append(tt[keep])
        self.pose_cell.append(traj[keep])
        self.pose_world.append(transform_poses(T_world_cell, traj[keep]))
        first = len(self.names)
        self.names.extend([name] * len(tt[keep]))
        self.segments.append((name, first, len(self.names)))
        self.cells.extend([cell] * len(tt[keep]))
        self.t0 = float(tt[-1])

    def rollout(self) -> Rollout:
        """The finished :class:`Rollout`; ``ValueError`` if no primitive was added."""
        if not self.t:
            raise ValueError("the sequencer ended the task before any primitive")
        return Rollout(
            t=np.concatenate(self.t),
            pose_world=np.concatenate(self.pose_world),
            pose_cell=np.concatenate(self.pose_cell),
            primitive=np.array(self.names),
            cell=np.array(self.cells, dtype=np.int64),
            uncertainty=self.uncertainty,
            segments=self.segments,
        )
