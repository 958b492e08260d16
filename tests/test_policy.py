"""HILPolicy: rollout on held-out tasks (single and multi-cell), dual storage, manifest, lake push/pull."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

from hil.config import TrainParams  # noqa: E402
from hil.geometry import quat_angle, transform_poses  # noqa: E402
from hil.skills import HILPolicy, ManifestError  # noqa: E402
from hil.task import Task  # noqa: E402
from tests.test_train import NEW, ORIGINAL, STAND_WORLD, small_tasks, write_dataset  # noqa: E402

TP = TrainParams(epochs=60, hidden=32, gru_epochs=150, samples=4)
LEVEL = np.array([0.0, 0.0, 0.0, 1.0])


def stand_pose() -> np.ndarray:
    return np.concatenate([STAND_WORLD, LEVEL])


@pytest.fixture(scope="module")
def policy(tmp_path_factory: pytest.TempPathFactory) -> HILPolicy:
    from hil.train import fit_policy, load_dataset

    d = write_dataset(tmp_path_factory.mktemp("ds") / "D1", small_tasks(), seed=1, n_steps=12)
    return fit_policy(load_dataset(d), TP)


@pytest.fixture(scope="module")
def multi_policy(tmp_path_factory: pytest.TempPathFactory) -> HILPolicy:
    from hil.train import fit_policy, load_dataset

    tasks = [Task(ORIGINAL, "2x2", n_cells=n) for n in (1, 2, 3, 2, 1)] + [
        Task(NEW, "2x2", n_cells=n) for n in (2, 3, 1)
    ]
    d = write_dataset(tmp_path_factory.mktemp("ds") / "D1", tasks, seed=2, n_steps=12)
    return fit_policy(load_dataset(d), TP.model_copy(update={"gru_epochs": 300}))


def test_rollout_on_a_new_cell_ends_at_its_target(policy: HILPolicy) -> None:
    task = Task((3.25, 1.8, 2.05), "2x2")  # a location no demonstration used
    r = policy.rollout(task, stand_pose())
    assert r.sequence[:8] == ["approach", "grasp", "lift", "transport", "tilt", "insert", "level", "lower"]
    assert r.sequence[-1] in ("lower", "adjust")
    n = len(r.t)
    assert (
        r.pose_world.shape == (n, 7)
        and r.pose_cell.shape == (n, 7)
        and r.primitive.shape == (n,)
        and r.cell.shape == (n,)
    )
    assert np.all(np.diff(r.t) > 0)
    target = task.target_pose(0)
    assert np.linalg.norm(r.pose_world[-1, :3] - target[:3]) < 0.004  # within a few mm of the cell's target
    assert quat_angle(r.pose_world[-1, 3:], target[3:]) < np.deg2rad(1.0)
    np.testing.assert_allclose(r.pose_world[0, :3], STAND_WORLD, atol=1e-9)  # starts where the tile is
    np.testing.assert_allclose(r.pose_world, transform_poses(task.T_world_cell(0), r.pose_cell), atol=1e-12)
    steps = np.linalg.norm(np.diff(r.pose_world[:, :3], axis=0), axis=1)
    assert steps.max() < 0.2  # chained primitives: no jumps between segments
    assert set(r.uncertainty) == set(r.sequence) and all(v >= 0 for v in r.uncertainty.values())
    # The durations are the learned mean segment durations.
    first = r.segments[1]
    assert r.t[first[2] - 1] - r.t[first[1] - 1] == pytest.approx(policy.durations["grasp"])


def test_rollout_takes_only_primitives_the_policy_has_a_model_for(policy: HILPolicy) -> None:
    """A sequencer that learned from other datasets' sequences (train.sequencer_pool) may know a step
    this policy has no model for: the rollout takes its most likely next step among those it can do."""
    task = Task(NEW, "2x2")
    assert "lift" in policy.rollout(task, stand_pose()).sequence
    without = HILPolicy(
        policy.sequencer,
        {k: v for k, v in policy.primitives.items() if k != "lift"},
        policy.durations,
        policy.config,
    )
    r = without.rollout(task, stand_pose())
    assert r.sequence and "lift" not in r.sequence
    assert set(r.sequence) <= set(without.primitives)


def test_sampled_rollouts_are_seeded(policy: HILPolicy) -> None:
    task = Task(NEW, "2x2")
    a = policy.rollout(task, stand_pose(), seed=4, sample=True)
    b = policy.rollout(task, stand_pose(), seed=4, sample=True)
    c = policy.rollout(task, stand_pose(), seed=5, sample=True)
    np.testing.assert_array_equal(a.pose_world, b.pose_world)
    assert not np.array_equal(a.pose_world, c.pose_world)


def test_sampled_rollouts_are_truncated_to_what_the_grid_lets_through(
    policy: HILPolicy, tmp_path: Path
) -> None:
    """With a limit, a sampled rollout is the first of the policy's draws whose tile stays within it of
    the cell's T-bars: a first draw that passes is the plain sample, one that does not is replaced.
    The mean rollout is never changed."""
    from hil.skills.policy import grid_depth

    assert policy.config["feasibility"] == {"max_penetration_m": TP.max_grid_penetration_m, "candidates": 16}
    policy.save(tmp_path / "pol")
    plain, truncated = HILPolicy.load(tmp_path / "pol"), HILPolicy.load(tmp_path / "pol")
    plain.config["feasibility"] = {"max_penetration_m": None, "candidates": 16}
    task = Task(NEW, "2x2")
    seeds = range(10)
    drawn = [plain.rollout(task, stand_pose(), seed=s, sample=True) for s in seeds]
    depth = np.array([grid_depth(r, task.spec) for r in drawn])
    limit = float(np.median(depth))  # about half the plain draws pass
    truncated.config["feasibility"] = {"max_penetration_m": limit, "candidates": 16}
    for s, first, d in zip(seeds, drawn, depth, strict=True):
        ro = truncated.rollout(task, stand_pose(), seed=s, sample=True)
        assert ro.grid_penetration_m is not None and ro.grid_penetration_m <= limit
        if d <= limit:
            assert ro.attempts == 1
            np.testing.assert_array_equal(ro.pose_world, first.pose_world)
        else:
            assert ro.attempts > 1 and not np.array_equal(ro.pose_world, first.pose_world)
    np.testing.assert_array_equal(
        truncated.rollout(task, stand_pose(), seed=0).pose_world,
        plain.rollout(task, stand_pose(), seed=0).pose_world,
    )


def test_rollout_uncertainty_includes_the_trends_own_error(policy: HILPolicy, tmp_path: Path) -> None:
    """The reported per-primitive uncertainty is the spread of predictive samples: wider than the
    plain samples' (what the same policy reports once its models lose the trend posterior), while the
    rolled-out path is the same."""
    policy.save(tmp_path / "pol")
    pred, plain = HILPolicy.load(tmp_path / "pol"), HILPolicy.load(tmp_path / "pol")
    for p in (pred, plain):
        p.config["samples"] = 200  # enough samples that the spreads are not noise
    for model in plain.primitives.values():
        model.post = None
    task = Task(NEW, "2x2")
    a, b = pred.rollout(task, stand_pose(), seed=3), plain.rollout(task, stand_pose(), seed=3)
    np.testing.assert_array_equal(a.pose_world, b.pose_world)
    assert all(a.uncertainty[n] >= 0.95 * b.uncertainty[n] for n in a.uncertainty)
    total = {k: np.sqrt(sum(v**2 for v in r.uncertainty.values())) for k, r in (("pred", a), ("plain", b))}
    assert total["pred"] > 1.1 * total["plain"], total


def test_multi_cell_rollout_does_every_cell(multi_policy: HILPolicy) -> None:
    task = Task((3.1, 1.4, 2.0), "2x2", n_cells=2)
    r = multi_policy.rollout(task, stand_pose())
    assert r.sequence.count("approach") == 2 and r.sequence[-1] == "release"
    assert set(r.cell.tolist()) == {0, 1}
    for i in (0, 1):
        last = np.flatnonzero(r.cell == i)[-1]
        assert np.linalg.norm(r.pose_world[last, :3] - task.target_pose(i)[:3]) < 0.005


def test_save_load_round_trip_and_dual_storage(policy: HILPolicy, tmp_path: Path) -> None:
    import pandas as pd

    d = tmp_path / "pol"
    digests = policy.save(d)
    assert sorted(p.name for p in d.iterdir()) == sorted([*digests, "MANIFEST.sha256"])
    loaded = HILPolicy.load(d)
    task = Task(NEW, "2x2")
    a, b = policy.rollout(task, stand_pose(), seed=1), loaded.rollout(task, stand_pose(), seed=1)
    np.testing.assert_array_equal(a.pose_world, b.pose_world)
    assert a.uncertainty == b.uncertainty
    csv = pd.read_csv(d / "trajectories.csv")
    assert list(csv.columns) == ["primitive", "step", "t_s", "x", "y", "z", "qx", "qy", "qz", "qw"]
    assert set(csv["primitive"]) == set(policy.primitives) and len(csv) == 12 * len(policy.primitives)
    lower = csv[csv["primitive"] == "lower"].to_numpy()[:, 3:].astype(float)
    np.testing.assert_allclose(lower, policy.mean_trajectories()["lower"], atol=1e-8)
    doc = json.loads((d / "policy.json").read_text())
    assert doc["format"] == "hil-policy/1" and doc["sequencer"]["kind"] == "gru"


def test_manifest_tampering_is_detected(policy: HILPolicy, tmp_path: Path) -> None:
    d = tmp_path / "pol"
    policy.save(d)
    doc = json.loads((d / "policy.json").read_text())
    doc["durations"]["lower"] = 0.1
    (d / "policy.json").write_text(json.dumps(doc))
    with pytest.raises(ManifestError, match=r"policy\.json.*does not match"):
        HILPolicy.load(d)
    policy.save(d)  # a good save replaces the tampered directory
    HILPolicy.load(d)
    raw = bytearray((d / "policy.safetensors").read_bytes())
    raw[-3] ^= 0xFF
    (d / "policy.safetensors").write_bytes(bytes(raw))
    with pytest.raises(ManifestError, match=r"policy\.safetensors"):
        HILPolicy.load(d)
    policy.save(d)
    (d / "extra.pkl").write_bytes(b"\x80\x04K\x01.")
    with pytest.raises(ManifestError, match="pickle"):
        HILPolicy.load(d)
    (d / "extra.pkl").unlink()
    (d / "MANIFEST.sha256").unlink()
    with pytest.raises(ManifestError, match="missing manifest"):
        HILPolicy.load(d)


@pytest.mark.s3
def test_push_pull_through_s3(policy: HILPolicy, tmp_path: Path, s3_endpoint: str, s3_bucket: str) -> None:
    from hil.lake.store import open_store

    d = tmp_path / "pol"
    policy.save(d)
    store = open_store(f"s3://{s3_bucket}/lake", endpoint_url=s3_endpoint)
    keys = HILPolicy.push(d, store, "d1-test").keys
    assert keys == [
        f"knowledge/d1-test/{n}"
        for n in ("policy.safetensors", "policy.json", "trajectories.csv", "metrics.json", "MANIFEST.sha256")
    ]
    again = HILPolicy.push(d, store, "d1-test")  # identical bytes: a no-op
    assert again.keys == keys and again.created == [] and again.repaired == []
    pulled = HILPolicy.pull(store, "d1-test", tmp_path / "pulled")
    task = Task(ORIGINAL, "1x1")
    np.testing.assert_array_equal(
        pulled.rollout(task, stand_pose()).pose_world, policy.rollout(task, stand_pose()).pose_world
    )
    (d / "metrics.json").write_text('{"edited": true}')
    from hil.skills.policy import write_manifest

    write_manifest(d)
    with pytest.raises(ValueError, match="different bytes"):
        HILPolicy.push(d, store, "d1-test")


def test_a_trials_draws_are_rolled_out_by_its_worker_and_as_up_front(
    policy: HILPolicy, tmp_path: Path
) -> None:
    """A policy trial carries no sample: draw k, rolled out by the worker (the first always, a
    further one when the ones before it are rejected), is the path drawing every sample up front
    gives."""
    from hil.config import load_params
    from hil.robot.object_path import ObjectPath
    from hil.robot.sources import policy_source
    from hil.robot.trials import trial_specs

    policy.save(tmp_path / "pol")
    params = load_params(None, ["execute.draws=3", "runtime.workers=1"])
    ep, tp = params.execute, params.trajectory
    task = Task(ORIGINAL, "2x2")
    lazy = policy_source(tmp_path / "pol", ep, tp)(task)

    def eager(pickup: np.ndarray, seed: int) -> ObjectPath:
        return lazy(pickup, seed)

    eager.samples = True  # type: ignore[attr-defined]
    a, b = trial_specs(ep, tp, task, lazy, 2, 4)[1], trial_specs(ep, tp, task, eager, 2, 4)[1]
    assert a.path_pose is None and a.redraws == [] and a.redraw is not None
    assert a.more_draws == 3 and a.n_draws == 3
    assert b.more_draws == 0 and len(b.redraws) == 2 and b.n_draws == 3
    for k in range(3):
        mine, up_front = a.draw(task, k), b.draw(task, k)
        np.testing.assert_array_equal(mine.pose_world, up_front.pose_world)
        np.testing.assert_array_equal(mine.t, up_front.t)
        assert list(mine.primitive) == list(up_front.primitive)
    assert not np.array_equal(b.redraws[0][1], b.path_pose)  # a new latent sample, another path
