"""Contract tests over every registered trajectory model, and the sequencers (GRU vs HMM)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

from hil.components import CodecConfig, GRUConfig, VAEConfig  # noqa: E402
from hil.skills import END, MODELS, HMMSequencer, ReactiveSkill, SequentialSkill, position_rmse  # noqa: E402
from hil.skills.policy import QUAT_SLICE, START_COLS, primitive_context  # noqa: E402

FAST = {"vae": {"epochs": 60, "hidden": 32}, "gmr": {"epochs": 20, "n_components": 3}}
N_STEPS = 12


def handwriting(n: int, rng: np.random.Generator) -> np.ndarray:
    """2-D letter-like strokes ``(n, N_STEPS, 2)``: a loop with per-demo scale and wobble."""
    s = np.linspace(0, 2 * np.pi, N_STEPS)
    a = 1 + 0.1 * rng.standard_normal((n, 1))
    return np.stack([a * np.sin(s) + 0.02 * rng.standard_normal((n, N_STEPS)), a * np.sin(2 * s)], axis=-1)


def pose_demos(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """7-D pose trajectories from varying starts to a fixed end, plus their contexts ``(n, 8)``."""
    s = np.linspace(0, 1, N_STEPS)[:, None]
    starts = np.array([0.4, -0.3, -0.5]) + 0.05 * rng.standard_normal((n, 3))
    end = np.array([0.0, 0.0, 0.008])
    trajs = np.zeros((n, N_STEPS, 7))
    for i in range(n):
        trajs[i, :, :3] = starts[i] + (end - starts[i]) * (3 * s**2 - 2 * s**3)
        trajs[i, :, 2] += 0.1 * np.sin(np.pi * s[:, 0]) + 0.003 * rng.standard_normal() * np.sin(
            np.pi * s[:, 0]
        )
        ang = 0.2 * s[:, 0] + 0.01 * rng.standard_normal()
        trajs[i, :, 3] = np.sin(ang / 2)
        trajs[i, :, 6] = np.cos(ang / 2)
    ctx = np.stack([primitive_context(0.603, t[0]) for t in trajs])
    return trajs, ctx


@pytest.fixture(scope="module")
def data() -> dict[str, tuple[np.ndarray, np.ndarray | None, dict]]:
    rng = np.random.default_rng(0)
    trajs, ctx = pose_demos(10, rng)
    return {
        "hand2d": (handwriting(8, rng), None, {}),
        "pose7d": (trajs, ctx, {"start_cols": START_COLS, "quat_slice": QUAT_SLICE}),
    }


def _fit(kind: str, x: np.ndarray, c: np.ndarray | None, kw: dict, seed: int = 0, **config: object):
    """``MODELS[kind]`` fitted with the representation ``kw`` (CodecConfig fields) and its config
    class's FAST settings updated by ``config``."""
    cls = MODELS[kind]
    cfg = cls.config_class(**{**FAST.get(kind, {}), **config})
    return cls.fit(x, c, cfg, codec=CodecConfig(**kw), seed=seed)


@pytest.mark.parametrize("kind", sorted(MODELS))
@pytest.mark.parametrize("case", ["hand2d", "pose7d"])
def test_model_contract(kind: str, case: str, data: dict, tmp_path: Path) -> None:
    x, c, kw = data[case]
    _, s, d = x.shape
    m = _fit(kind, x, c, kw)
    one = None if c is None else c[0]
    g = m.generate(one)
    assert g.shape == (s, d) and np.all(np.isfinite(g))
    smp = m.sample(one, n=16, seed=3)
    assert smp.shape == (16, s, d)
    assert not np.allclose(smp[0], smp[1])  # samples spread
    if c is not None:
        assert m.generate(c[:3]).shape == (3, s, d)
        assert m.sample(c[:2], n=4, seed=0).shape == (2, 4, s, d)
        np.testing.assert_allclose(np.linalg.norm(g[:, 3:7], axis=-1), 1.0, atol=1e-9)
    # Exact save/load round trip of every output.
    m.save(tmp_path / kind)
    assert sorted(p.name for p in (tmp_path / kind).iterdir()) == ["model.json", "model.safetensors"]
    m2 = MODELS[kind].load(tmp_path / kind)
    np.testing.assert_array_equal(m2.generate(one), g)
    np.testing.assert_array_equal(m2.sample(one, n=16, seed=3), smp)
    np.testing.assert_array_equal(m2.reconstruct(x, c), m.reconstruct(x, c))
    # Seeded determinism: same seed -> identical state and outputs.
    m3 = _fit(kind, x, c, kw)
    t1, cfg1 = m.state()
    t3, _ = m3.state()
    assert sorted(t1) == sorted(t3)
    for k in t1:
        np.testing.assert_array_equal(t1[k], t3[k], err_msg=f"{kind}: {k} differs between seeded fits")
    np.testing.assert_array_equal(m3.sample(one, n=4, seed=1), m.sample(one, n=4, seed=1))
    assert cfg1["kind"] == kind


def test_vae_seed_matters_and_wrong_kind_refused(data: dict, tmp_path: Path) -> None:
    x, c, kw = data["pose7d"]
    a = _fit("vae", x, c, kw, seed=0)
    b = _fit("vae", x, c, kw, seed=1)
    assert not np.array_equal(a.state()[0]["net.dec.0.weight"], b.state()[0]["net.dec.0.weight"])
    a.save(tmp_path / "vae")
    with pytest.raises(ValueError, match="kind"):
        MODELS["ppca"].load(tmp_path / "vae")


def test_vae_prior_mean_does_not_depend_on_the_network(data: dict) -> None:
    """The held-out folds rely on this: the prior mean (what ``generate`` returns) is the closed-form
    context trend whatever the decoder's weights, so a fold that trains no network predicts the same;
    samples and reconstructions do use the network."""
    x, c, kw = data["pose7d"]
    trained = _fit("vae", x, c, kw)
    untrained = _fit("vae", x, c, kw, epochs=0)
    np.testing.assert_array_equal(trained.generate(c), untrained.generate(c))
    assert not np.allclose(trained.reconstruct(x, c), untrained.reconstruct(x, c))


def test_vae_samples_vary_as_much_as_the_demos() -> None:
    """The rollout's per-primitive uncertainty and every execution trial's path are VAE samples: they
    must vary about the prior mean as the demos do, not a third as much (``N(0, I)`` with a small KL
    weight); the standard prior stays available."""
    rng = np.random.default_rng(4)
    x = handwriting(12, rng)
    spread = {}
    for prior in ("aggregate", "standard"):
        m = ReactiveSkill.fit(x, None, VAEConfig(epochs=200, hidden=32, sample_prior=prior), seed=0)
        g, smp = m.generate(), m.sample(n=400, seed=1)
        spread[prior] = position_rmse(smp, np.broadcast_to(g, smp.shape), dims=2)
    demos = position_rmse(x, np.broadcast_to(g, x.shape), dims=2)
    assert 0.75 * demos < spread["aggregate"] < 1.25 * demos
    assert spread["standard"] < 0.75 * spread["aggregate"]
    with pytest.raises(ValueError, match="sample_prior"):
        ReactiveSkill.fit(x, None, VAEConfig(epochs=1, sample_prior="wide"))


def test_vae_samples_vary_as_their_own_group_of_demos_does(tmp_path: Path) -> None:
    """Demos of one strategy vary along x, those of the other along y: a sample for a strategy varies
    as that strategy's demos do, not as the two pooled (which would swing one onto the other's path)."""
    rng = np.random.default_rng(5)
    s = np.sin(np.linspace(0, np.pi, N_STEPS))[:, None]
    n = 10
    group = np.repeat([0.0, 1.0], n)
    amp = 0.1 * rng.standard_normal(2 * n)[:, None, None]
    axis = np.where(group[:, None, None] == 0, [1.0, 0.0], [0.0, 1.0])
    x = np.stack([s, 0.5 * s], axis=-1)[..., 0] + amp * s[None] * axis
    ctx = group[:, None]
    m = ReactiveSkill.fit(x, ctx, VAEConfig(epochs=300, hidden=32), seed=0, free_cols=(0,))
    for g, along, across in ((0.0, 0, 1), (1.0, 1, 0)):
        d = m.sample(np.array([g]), n=400, seed=2) - m.generate(np.array([g]))
        assert np.sqrt(np.mean(d[..., across] ** 2)) < 0.3 * np.sqrt(np.mean(d[..., along] ** 2))
    m.save(tmp_path / "vae")
    again = ReactiveSkill.load(tmp_path / "vae")
    np.testing.assert_array_equal(again.sample(ctx[:3], n=4, seed=1), m.sample(ctx[:3], n=4, seed=1))


def linear_context_demos(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """3-D paths ``(n, N_STEPS, 3)`` whose shape follows a 3-column context linearly, plus a smooth
    per-demo wobble of about 3 cm RMS (what no context explains)."""
    t = np.linspace(0, 1, N_STEPS)
    c = rng.uniform(-1, 1, (n, 3))
    base = np.stack([t, t**2, np.sin(np.pi * t)], axis=-1)
    trend = 0.1 * np.stack(
        [np.outer(c[:, 0], t), np.outer(c[:, 1], t * (1 - t)), np.outer(0.5 * c[:, 2], t)], -1
    )
    wobble = 0.02 * (
        rng.standard_normal((n, 1, 3)) * np.sin(np.pi * t)[None, :, None]
        + rng.standard_normal((n, 1, 3)) * t[None, :, None]
    )
    return base + trend + wobble, c


def test_vae_predictive_samples_cover_where_new_demos_land(tmp_path: Path) -> None:
    """From 6 demos the trend itself is uncertain: new demonstrations land farther from the prior mean
    than the training demos vary about it. Predictive samples (the trend's own error too: what the
    rollout's uncertainty is the spread of) vary about as much as the new demos are off; plain samples
    much less. Over three draws of the demos, 300 new contexts each."""
    err, plain, pred = [], [], []
    covered: dict[str, list[float]] = {"t": [], "gaussian": []}
    for seed in range(3):
        rng = np.random.default_rng(seed)
        x, c = linear_context_demos(6, rng)
        new_x, new_c = linear_context_demos(300, rng)
        m = ReactiveSkill.fit(x, c, VAEConfig(epochs=200, hidden=32), seed=0)
        mean = m.generate(new_c)
        err.append(position_rmse(mean, new_x) ** 2)
        for out, predictive in ((plain, False), (pred, True)):
            smp = m.sample(new_c, n=8, seed=1, predictive=predictive)
            out.append(position_rmse(smp, np.broadcast_to(mean[:, None], smp.shape)) ** 2)
        # The noise is estimated from 6 demos: the 90 % interval of Student-t draws (5 dof) covers
        # more of the new demos' positions (about 0.81 here) than that of Gaussian ones, which take
        # the noise as known (about 0.74).
        tensors, config = m.state()
        gaussian = ReactiveSkill.from_state({k: v for k, v in tensors.items() if k != "post.dof"}, config)
        for kind, model in (("t", m), ("gaussian", gaussian)):
            lo, hi = np.quantile(model.sample(new_c, n=64, seed=3, predictive=True), [0.05, 0.95], axis=1)
            covered[kind].append(float(np.mean((new_x >= lo) & (new_x <= hi))))
    err_m, plain_m, pred_m = (float(np.sqrt(np.mean(v))) for v in (err, plain, pred))
    assert 0.75 * err_m < pred_m < 1.25 * err_m, (pred_m, err_m)
    assert plain_m < 0.65 * err_m, (plain_m, err_m)
    cov_t, cov_gauss = np.mean(covered["t"]), np.mean(covered["gaussian"])
    assert cov_t > 0.78 and cov_t > cov_gauss + 0.04, covered
    # Stored with the model; a model saved without the trend's posterior samples plainly.
    m.save(tmp_path / "vae")
    again = ReactiveSkill.load(tmp_path / "vae")
    assert again.predictive
    np.testing.assert_array_equal(
        again.sample(new_c[:3], n=4, seed=2, predictive=True),
        m.sample(new_c[:3], n=4, seed=2, predictive=True),
    )
    tensors, config = m.state()
    old = ReactiveSkill.from_state({k: v for k, v in tensors.items() if not k.startswith("post.")}, config)
    assert not old.predictive
    np.testing.assert_array_equal(
        old.sample(new_c[:3], n=4, seed=2, predictive=True), m.sample(new_c[:3], n=4, seed=2)
    )


def test_vae_predictive_spread_of_a_strategy_is_bounded_by_how_strategies_differ() -> None:
    """Strategy offsets are random effects: a demonstrated strategy is about as certain as its demos
    say; one no demo took (strategy 2 of 3) is as uncertain as the strategies differ (14 cm here),
    not without bound as a free offset would be, nor as certain as the others."""
    t = np.linspace(0, 1, N_STEPS)
    rng = np.random.default_rng(0)
    group = np.repeat([0, 1], 4)
    x = np.stack([t, t**2, np.sin(np.pi * t)], -1)[None].repeat(8, 0)
    x[:, :, 0] += 0.2 * group[:, None] * np.sin(np.pi * t)  # strategy 1 swings 20 cm out along x
    x += 0.01 * rng.standard_normal((8, 1, 3)) * np.sin(np.pi * t)[None, :, None]
    m = ReactiveSkill.fit(x, np.eye(3)[group], VAEConfig(epochs=100, hidden=32), seed=0, free_cols=(0, 1, 2))
    spread = {}
    for g in range(3):
        ctx = np.eye(3)[g]
        smp = m.sample(ctx, n=400, seed=1, predictive=True)
        spread[g] = position_rmse(smp, np.broadcast_to(m.generate(ctx), smp.shape))
    offset_rms = 0.2 * np.sqrt(np.mean(np.sin(np.pi * t) ** 2))
    assert spread[0] < 0.03 and spread[1] < 0.03, spread
    assert 0.2 * offset_rms < spread[2] < 1.5 * offset_rms, spread


def test_vae_fits_and_generalises_to_new_starts() -> None:
    rng = np.random.default_rng(1)
    x, c = pose_demos(14, rng)
    train, test = slice(0, 10), slice(10, 14)
    m = ReactiveSkill.fit(
        x[train],
        c[train],
        VAEConfig(epochs=300, hidden=64),
        codec=CodecConfig(start_cols=START_COLS, quat_slice=QUAT_SLICE),
        seed=0,
    )
    assert position_rmse(m.reconstruct(x[train], c[train]), x[train]) < 0.001  # sub-mm training error
    held = position_rmse(m.generate(c[test]), x[test])
    spread = position_rmse(np.broadcast_to(x[train].mean(axis=0), x[test].shape), x[test])
    assert held < 0.006 < 0.02 < spread  # new start states: near the demos' own wobble; the mean is cm off
    np.testing.assert_allclose(m.generate(c[test])[:, -1, :3], x[test][:, -1, :3], atol=0.003)


def test_bad_inputs_name_the_problem(data: dict) -> None:
    x, c, kw = data["pose7d"]
    with pytest.raises(ValueError, match="n_demos, n_steps, dim"):
        ReactiveSkill.fit(x[0], c, VAEConfig(epochs=1))
    m = _fit("mean", x, c, kw)
    with pytest.raises(ValueError, match="needs a context"):
        m.generate(None)
    with pytest.raises(ValueError, match="columns"):
        m.generate(np.zeros(3))


# ----------------------------------------------------------------------------------------------
# Sequencers
# ----------------------------------------------------------------------------------------------

BASE = ["approach", "grasp", "lift", "transport", "tilt", "insert", "level", "lower"]


def task_sequence(n_cells: int, adjust: list[bool]) -> tuple[list[str], np.ndarray]:
    """A multi-tile sequence and its observation rows ``(len + 1, 2)``: [n_cells, offset feature];
    the offset is large at the end of ``level`` exactly when an ``adjust`` follows."""
    seq: list[str] = []
    feats = [[n_cells, -4.0]]
    for k in range(n_cells):
        for p in BASE:
            seq.append(p)
            feats.append([n_cells, -1.7 if (p == "level" and adjust[k]) else -4.0 + 0.1 * (len(seq) % 3)])
            if p == "level" and adjust[k]:
                seq.append("adjust")
                feats.append([n_cells, -4.0])
        seq.append("release")
        feats.append([n_cells, -4.0])
    return seq, np.array(feats, dtype=float)


def sequence_set(
    rng: np.random.Generator, count: int, cells: tuple[int, ...]
) -> tuple[list[list[str]], list[np.ndarray]]:
    seqs, feats = [], []
    for i in range(count):
        n = cells[i % len(cells)]
        s, f = task_sequence(n, list(rng.random(n) < 0.4))
        seqs.append(s)
        feats.append(f)
    return seqs, feats


def test_gru_multitile_perfect_and_beats_hmm(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    tr_s, tr_f = sequence_set(rng, 24, (1, 2, 3))
    te_s, te_f = sequence_set(rng, 12, (1, 2, 3))
    gru = SequentialSkill.fit(tr_s, tr_f, GRUConfig(epochs=1000, hidden=32), seed=0)
    hmm = HMMSequencer.fit(tr_s, seed=0)
    acc, hacc = gru.accuracy(te_s, te_f), hmm.accuracy(te_s)
    assert acc == 1.0
    assert hacc < acc
    # Perceptual aliasing: the same observation after `release` means "next tile" or "end".
    one_done, f = task_sequence(2, [False, False])
    first_release = one_done.index("release") + 1
    assert gru.predict_next(one_done[:first_release], f[: first_release + 1]) == "approach"
    assert gru.predict_next(one_done, f) == END
    gru.save(tmp_path / "gru")
    hmm.save(tmp_path / "hmm")
    g2, h2 = SequentialSkill.load(tmp_path / "gru"), HMMSequencer.load(tmp_path / "hmm")
    assert g2.predict_proba(one_done, f) == gru.predict_proba(one_done, f)
    assert h2.predict_proba(one_done) == hmm.predict_proba(one_done)
    assert g2.accuracy(te_s, te_f) == acc


# The observed log10 offset (m) of the tile from its cell centre at the end of each primitive, as a
# demonstration's: far during the carry, near once inserted, a few millimetres once lowered.
OFFSET_AFTER = {
    "approach": 0.2,
    "grasp": 0.2,
    "lift": 0.2,
    "transport": -1.0,
    "tilt": -1.0,
    "insert": -1.2,
    "adjust": -3.0,
    "lower": -3.3,
    "release": -3.8,
}


def adjust_task(offset: float) -> tuple[list[str], np.ndarray]:
    """One tile; the observed log10 offset at the end of ``level`` is ``offset``, and an ``adjust``
    follows when it is above -2.3 (5 mm off the cell centre)."""
    seq = [*BASE]
    if offset > -2.3:
        seq.insert(seq.index("level") + 1, "adjust")
    seq.append("release")
    feats = [[1.0, 0.1]] + [[1.0, offset if p == "level" else OFFSET_AFTER[p]] for p in seq]
    return seq, np.array(feats)


def test_gru_decides_a_rare_adjust_by_its_observation() -> None:
    # Two adjusts among a dozen demos, as in a dataset of few recordings: a tile off by 9 mm (log10
    # -2.03) lies between the offsets that were adjusted (23-31 mm) and those lowered (<= 2.6 mm),
    # nearer the former; the balanced loss adjusts it instead of letting the rarity decide.
    offsets = [-1.51, -1.63, -2.59, -2.64, -2.66, -2.70, -2.76, -2.85, -2.92, -3.05, -3.2, -3.49]
    tasks = [adjust_task(o) for o in offsets]
    gru = SequentialSkill.fit(
        [s for s, _ in tasks], [f for _, f in tasks], GRUConfig(epochs=1000, hidden=32), seed=0
    )
    assert gru.config.class_weight == "balanced"
    for offset, want in ((-2.03, "adjust"), (-1.7, "adjust"), (-3.0, "lower"), (-2.75, "lower")):
        seq, f = adjust_task(offset)
        at = seq.index("level") + 1
        assert gru.predict_next(seq[:at], f[: at + 1]) == want, offset
    with pytest.raises(ValueError, match="class_weight"):
        SequentialSkill.fit([s for s, _ in tasks], None, GRUConfig(epochs=1, class_weight="inverse"))


def test_stacked_members_train_as_if_each_were_trained_alone() -> None:
    """The ensemble trains its GRUs side by side as one block-diagonal GRU: each member ends where
    training it alone (its own inputs, its own Adam) takes it, and no member's weights reach another's."""
    from copy import deepcopy

    from hil.skills.nets import GRUSeq, StackedGRUs

    gen = torch.Generator().manual_seed(0)
    x = torch.randn(6, 5, 4, generator=gen)
    y = torch.randint(0, 3, (6, 5), generator=gen)
    mask = torch.rand(6, 5, generator=gen) > 0.2
    members = []
    for m in range(3):
        torch.manual_seed(m)
        members.append(GRUSeq(4, 8, 3))
    alone = deepcopy(members)
    for m, net in enumerate(alone):
        opt = torch.optim.Adam(net.parameters(), lr=1e-2, foreach=True)
        for _ in range(100):
            loss = torch.nn.functional.cross_entropy(net(x + 0.1 * m)[mask], y[mask])
            opt.zero_grad()
            loss.backward()
            opt.step()
    stacked = StackedGRUs(members)
    opt = torch.optim.Adam(stacked.parameters(), lr=1e-2, foreach=True)
    for _ in range(100):
        out = stacked([x + 0.1 * m for m in range(3)])
        loss = torch.stack([torch.nn.functional.cross_entropy(o[mask], y[mask]) for o in out]).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    for name, p in stacked.named_parameters():
        assert torch.all(p[stacked.masks[name] == 0] == 0), name  # off the members' blocks: zero
    stacked.unstack(members)
    for a, b in zip(alone, members, strict=True):
        for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
            assert torch.allclose(pa, pb, atol=1e-4)
        assert torch.equal(a(x).argmax(-1), b(x).argmax(-1))


def test_gru_is_seeded_and_checks_features() -> None:
    rng = np.random.default_rng(2)
    s, f = sequence_set(rng, 6, (1, 2))
    a = SequentialSkill.fit(s, f, GRUConfig(epochs=20), seed=5)
    b = SequentialSkill.fit(s, f, GRUConfig(epochs=20), seed=5)
    assert a.predict_proba(s[0], f[0]) == b.predict_proba(s[0], f[0])
    with pytest.raises(ValueError, match="features"):
        SequentialSkill.fit(s, [x[:-1] for x in f], GRUConfig(epochs=1))
    with pytest.raises(ValueError, match="reserved"):
        SequentialSkill.fit([["approach", END]], None, GRUConfig(epochs=1))
