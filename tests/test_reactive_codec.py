"""The reactive models' trajectory representation (TrajectoryCodec): start-state anchors chosen by
leave-one-out, mirror canonicalisation of symmetric modes, context clamped to the training range,
and the one-standard-error ridge. Tiny synthetic data; held-out contexts outside the training set."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

from hil.components import CodecConfig, VAEConfig  # noqa: E402
from hil.skills import MODELS, ReactiveSkill, TrajectoryCodec, position_rmse  # noqa: E402
from hil.skills.codec import SLOPE_MAX, mirror_signs  # noqa: E402
from hil.skills.policy import MIRROR_DIMS, QUAT_SLICE, START_COLS, primitive_context  # noqa: E402
from hil.skills.trend import RIDGE_GRID, ridge_fit  # noqa: E402

N_STEPS = 16
POSE = {"start_cols": START_COLS, "quat_slice": QUAT_SLICE}
FAST = {"epochs": 5, "hidden": 16}


def _yaw_quat(yaw: np.ndarray) -> np.ndarray:
    return np.stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)], axis=-1)


def insert_demos(corners: list[tuple[int, int]], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Insert-like moves: from a corner ``(sx, sy) * ~0.26 m`` of the cell through its centre to the
    mirrored side, at a yaw of ``sx * sy * 45 deg``; the corner is the demonstrator's choice."""
    s = np.linspace(0.0, 1.0, N_STEPS)
    phase = 3 * s**2 - 2 * s**3
    trajs = []
    for sx, sy in corners:
        x0 = np.array([sx, sy]) * rng.uniform(0.24, 0.29) + 0.003 * rng.standard_normal(2)
        xy = x0[None, :] * (1.0 - 1.6 * phase[:, None]) + 0.002 * rng.standard_normal((N_STEPS, 2))
        z = -0.2 + 0.34 * phase + 0.02 * np.sin(np.pi * s) * rng.uniform(0.5, 1.5)
        yaw = np.full(N_STEPS, sx * sy * np.pi / 4 + 0.01 * rng.standard_normal())
        trajs.append(np.concatenate([xy, z[:, None], _yaw_quat(yaw)], axis=1))
    x = np.stack(trajs)
    return x, np.stack([primitive_context(0.603, t[0]) for t in x])


def lower_demos(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Lower-like moves: from a varying height above the cell straight down to the same seat."""
    s = np.linspace(0.0, 1.0, N_STEPS)[:, None]
    phase = 3 * s**2 - 2 * s**3
    end = np.array([0.0, 0.0, 0.008])
    x = np.zeros((n, N_STEPS, 7))
    for i in range(n):
        start = np.array([0.002, -0.001, 0.0]) * rng.standard_normal(3) + [0.0, 0.0, rng.uniform(0.13, 0.3)]
        x[i, :, :3] = start + (end - start) * phase
        x[i, :, 6] = 1.0
    return x, np.stack([primitive_context(0.603, t[0]) for t in x])


def test_mirrored_corner_never_demonstrated_is_predicted() -> None:
    """Trained on three corners, a demo from the fourth is predicted to millimetres: the codec mirrors
    x and y by the start's signs (one mode instead of four) and scales the path with its start. The
    plain start-relative representation extrapolates it decimetres off."""
    rng = np.random.default_rng(3)
    train = [(1, 1), (1, -1), (-1, 1)] * 3
    x, c = insert_demos(train, rng)
    xt, ct = insert_demos([(-1, -1), (-1, -1)], rng)
    m = ReactiveSkill.fit(x, c, VAEConfig(**FAST), codec=CodecConfig(**POSE, mirror_dims=MIRROR_DIMS), seed=0)
    assert m.codec.mirror == [0, 1]
    err = position_rmse(m.generate(ct), xt)
    plain = ReactiveSkill.fit(x, c, VAEConfig(**FAST, ridge=1e6), codec=CodecConfig(**POSE), seed=0)
    plain.codec = TrajectoryCodec.fit(x, c, **POSE, anchor="start")
    plain_err = position_rmse(plain.codec.decode(np.zeros((2, N_STEPS, 7)), ct), xt)
    assert err < 0.01 < 0.1 < plain_err, (err, plain_err)
    # The orientation follows the reflection: the unseen corner's yaw is +45 deg, not -45 deg.
    q = m.generate(ct)[:, -1, 3:7]
    np.testing.assert_allclose(np.abs(q @ xt[:, -1, 3:7].T).diagonal(), 1.0, atol=2e-3)


def test_start_on_a_side_no_demo_took_is_read_by_symmetry() -> None:
    """Trained on demos that all start at y > 0 (nothing to measure a reflection in y by), a start at
    y < 0 is read through the task's mirror symmetry: predicted to millimetres, not decimetres off
    (the clamp to the training range would otherwise hold it on the demonstrated side)."""
    rng = np.random.default_rng(5)
    x, c = insert_demos([(1, 1), (-1, 1)] * 3, rng)
    xt, ct = insert_demos([(1, -1), (-1, -1)], rng)
    m = ReactiveSkill.fit(x, c, VAEConfig(**FAST), codec=CodecConfig(**POSE, mirror_dims=MIRROR_DIMS), seed=0)
    assert 1 in m.codec.mirror
    assert position_rmse(m.generate(ct), xt) < 0.01
    # The same when every demo starts at y < 0 and the new start is at y > 0.
    m = ReactiveSkill.fit(
        xt, ct, VAEConfig(**FAST), codec=CodecConfig(**POSE, mirror_dims=MIRROR_DIMS), seed=0
    )
    assert 1 in m.codec.mirror
    assert position_rmse(m.generate(c), x) < 0.01


@pytest.mark.parametrize("kind", ["vae", "ppca"])
def test_trend_is_followed_only_as_far_as_the_training_contexts_reach(kind: str, tmp_path: Path) -> None:
    """Two context values that always moved together in the demos, and a path that depends on their
    small difference (as a start orientation carries the tilt): a context where they part, each
    value within its own training range, gets a trajectory within the demonstrated envelope, where
    the plain linear trend lands ten times beyond it. At the training contexts nothing changes, and
    the gate survives save/load."""
    rng = np.random.default_rng(0)
    n, s = 12, 8
    c1 = rng.uniform(0.0, 1.0, n)
    c2 = c1 + 0.01 * rng.standard_normal(n)
    c = np.c_[c1, c2]
    ramp = np.linspace(0.0, 1.0, s)[None, :, None]
    x = ((c1 + c2) / 2 + 10.0 * (c2 - c1))[:, None, None] * ramp * np.ones((1, 1, 3))
    x = x + 0.01 * rng.standard_normal((n, s, 3))
    far = np.array([[1.0, 0.0], [0.0, 1.0]])
    m = MODELS[kind].fit(x, c, MODELS[kind].config_class(**(FAST if kind == "vae" else {})), seed=0)
    gated = m.generate(far)
    assert np.abs(gated).max() <= np.abs(x).max()
    if kind == "vae":
        plain = ReactiveSkill(m.codec, m.net, m.config, m.fitted, m.trend, gate=None)
        assert np.abs(plain.generate(far)).max() > 5 * np.abs(x).max()
        np.testing.assert_array_equal(plain.generate(c), m.generate(c))
    m.save(tmp_path / kind)
    np.testing.assert_array_equal(MODELS[kind].load(tmp_path / kind).generate(far), gated)


def test_groups_share_a_mean_unless_they_differ() -> None:
    """Strategy groups as context one-hots (free columns). Where the groups' moves are the same up
    to noise, a group of two demos is predicted with the mean of all twelve (pooled, closer to the
    truth than its own two-demo mean); where they differ by decimetres, or the tile turns the other
    way along the same path, every group keeps its own."""
    rng = np.random.default_rng(4)
    n, s = 12, 8
    groups = np.array([0] * 8 + [1] * 2 + [2] * 2)
    onehot = np.eye(3)[groups]
    ramp = np.linspace(0.0, 1.0, s)[None, :, None]

    def demos(offsets: np.ndarray, k: int) -> np.ndarray:
        return offsets[:, None, :] * ramp + 0.02 * rng.standard_normal((k, s, 3))

    same = demos(np.zeros((n, 3)) + 0.3, n)
    far = np.array([[0.3, 0, 0], [-0.3, 0, 0], [0, 0.3, 0]])
    apart = demos(far[groups], n)
    for x, kept in ((same, False), (apart, True)):
        m = ReactiveSkill.fit(x, onehot, VAEConfig(**FAST), seed=0, free_cols=(0, 1, 2))
        f = m.fitted["group_factors"]
        assert (min(f) > 0.9) if kept else (max(f[1:]) < 0.5), f
    # The same positions, but the tile turns one way or the other by group: the groups differ.
    yaw = np.array([0.6, -0.6, 0.0])[groups][:, None] * ramp[..., 0] + 0.01 * rng.standard_normal((n, s))
    turning = np.concatenate([same, _yaw_quat(yaw)], axis=2)
    m = ReactiveSkill.fit(
        turning,
        onehot,
        VAEConfig(**FAST),
        codec=CodecConfig(quat_slice=QUAT_SLICE),
        seed=0,
        free_cols=(0, 1, 2),
    )
    assert min(m.fitted["group_factors"]) > 0.9, m.fitted["group_factors"]
    truth = 0.3 * ramp[0] * np.ones((1, 3))  # the noise-free move of every group
    m = ReactiveSkill.fit(same, onehot, VAEConfig(**FAST), seed=0, free_cols=(0, 1, 2))
    own = ReactiveSkill.fit(same, onehot, VAEConfig(**FAST, pool=False), seed=0, free_cols=(0, 1, 2))
    small = np.eye(3)[[1, 2]]
    assert position_rmse(m.generate(small), truth[None]) < position_rmse(own.generate(small), truth[None])


@pytest.mark.parametrize("kind", sorted(MODELS))
def test_far_context_gives_bounded_trajectory_ending_at_the_cell(kind: str) -> None:
    """Every model, given a context far outside the training range (a start 3 m up, a tile 5 m wide),
    still ends at the demonstrated seat and stays within the straight path's bounds: the context is
    clamped to the training range and the start enters only through a bounded anchor."""
    rng = np.random.default_rng(0)
    x, c = lower_demos(10, rng)
    kw = {"epochs": 20, "n_components": 2} if kind == "gmr" else FAST if kind == "vae" else {}
    m = MODELS[kind].fit(
        x, c, MODELS[kind].config_class(**kw), codec=CodecConfig(**POSE, mirror_dims=MIRROR_DIMS), seed=0
    )
    far = primitive_context(5.0, np.array([0.01, -0.01, 3.0, 0.0, 0.0, 0.0, 1.0]))
    g = m.generate(far)
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g[-1, :3], [0.0, 0.0, 0.008], atol=0.003)  # every demo ends there
    assert np.all(g[:, 2] <= 3.0 * SLOPE_MAX + 0.3) and np.all(np.abs(g[:, :2]) < 0.05)
    # Inside the training range the clamp changes nothing.
    tensors, cfg = m.codec.state()
    unclamped = TrajectoryCodec.from_state(
        {k: v for k, v in tensors.items() if k not in ("ctx_lo", "ctx_hi")}, cfg
    )
    np.testing.assert_array_equal(m.codec.encode_context(c, len(c)), unclamped.encode_context(c, len(c)))
    assert not np.array_equal(m.codec.encode_context(far, 1), unclamped.encode_context(far, 1))


def test_anchor_choice_and_exact_round_trip(tmp_path: Path) -> None:
    """Lower-like demos end at the seat whatever their start, so z is anchored on the path from the start
    to the learned end with the demos' own progress profile (goal); encode/decode and save/load are exact with mirroring and the clamp in place; a model
    saved with a per-step anchor (n_steps,) still loads."""
    rng = np.random.default_rng(1)
    x, c = lower_demos(8, rng)
    codec = TrajectoryCodec.fit(x, c, **POSE)
    t = np.linspace(0.0, 1.0, N_STEPS)
    np.testing.assert_allclose(codec.anchor[:, 2], 1.0 - (3 * t**2 - 2 * t**3), atol=1e-9)
    np.testing.assert_allclose(codec.decode(codec.encode(x, c), c), x, atol=1e-12)
    xi, ci = insert_demos([(1, 1), (-1, 1), (1, -1), (-1, -1)] * 2, rng)
    mc = TrajectoryCodec.fit(xi, ci, mirror_dims=MIRROR_DIMS, **POSE)
    assert mc.mirror  # the round trip below goes through the reflection
    y = mc.encode(xi, ci)
    np.testing.assert_allclose(mc.decode(y, ci)[..., :3], xi[..., :3], atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(mc.decode(y, ci)[..., 3:] * xi[..., 3:], -1)), 1.0, atol=1e-12)
    back = TrajectoryCodec.from_state(*mc.state())
    np.testing.assert_array_equal(back.encode(xi, ci), y)
    np.testing.assert_array_equal(back.encode_context(ci * 3, len(ci)), mc.encode_context(ci * 3, len(ci)))
    tensors, cfg = codec.state()
    legacy = {k: v for k, v in tensors.items() if k not in ("ctx_lo", "ctx_hi")}
    legacy["anchor"] = tensors["anchor"][:, 0]
    old = TrajectoryCodec.from_state(legacy, {k: v for k, v in cfg.items() if k != "mirror"})
    assert old.anchor.shape == (N_STEPS, 7) and old.mirror == []
    with pytest.raises(ValueError, match="mirror_dims"):
        TrajectoryCodec.fit(x, c, start_cols=(1, 2), mirror_dims=(4,))


def test_mirror_signs_reflect_the_rotation() -> None:
    """Reflecting x maps a yaw to minus that yaw; reflecting x and y (a half turn) keeps it."""
    q = _yaw_quat(np.array([0.3, 0.3, 0.3]))
    x0 = np.array([[-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, 1.0, 0.0]])
    sg = mirror_signs(x0, [0, 1], 7, (3, 7))
    pose = np.concatenate([x0, q], axis=1) * sg
    np.testing.assert_allclose(pose[0, 3:], _yaw_quat(np.array([-0.3]))[0])
    np.testing.assert_allclose(pose[1, 3:], q[1])
    np.testing.assert_allclose(pose[:, :2], np.abs(x0[:, :2]))


def test_ridge_one_standard_error_rule() -> None:
    """A context that is pure noise gets the strongest penalty (the mean); a real linear effect a small one."""
    rng = np.random.default_rng(2)
    c = rng.standard_normal((12, 3))
    noise = rng.standard_normal((12, 5))
    _, lam = ridge_fit(c, noise, "auto")
    assert lam == RIDGE_GRID[-1]
    _, lam = ridge_fit(c, c @ rng.standard_normal((3, 5)) + 0.01 * noise, "auto")
    assert lam <= 1e-2
