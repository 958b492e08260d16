"""The train stage: dataset loading against the contract, held-out metrics, outputs, lake, MLflow, flow.

Also home of the tiny synthetic dataset writer used by the policy tests (:func:`write_dataset`):
datasets in the ``data/datasets/<name>/`` contract with start-dependent motion, smooth human-like
variability, an ``adjust`` explained by the tile's offset, and multi-cell tasks. Every segment is in
its own cell's frame (metres, quaternions scalar-last).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from hil.geometry import axis_angle_to_quat, normalize_quat, slerp
from hil.task import Task

STAND_WORLD = np.array([3.0, 0.6, 1.0])  # tile on the pick-up stand, world frame
ADJUST_THRESHOLD_M = 0.003


def _up(h: float) -> np.ndarray:
    """A vertical offset ``(3,)`` of ``h`` metres."""
    return np.array([0.0, 0.0, h])


def _minjerk(n: int) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def _segment(
    p0: np.ndarray,
    p1: np.ndarray,
    q0: np.ndarray,
    q1: np.ndarray,
    n: int,
    rng: np.random.Generator,
    wobble: float,
) -> np.ndarray:
    """Min-jerk move ``p0 -> p1`` with a smooth random bump (zero at both ends) and slerp ``q0 -> q1``."""
    s = _minjerk(n)
    u = np.linspace(0.0, 1.0, n)
    bump = np.sin(np.pi * u)[:, None] * rng.normal(0.0, wobble, 3) + np.sin(2 * np.pi * u)[
        :, None
    ] * rng.normal(0.0, wobble / 2, 3)
    p = p0 + (p1 - p0) * s[:, None] + bump
    q = slerp(q0, q1, s)
    return np.concatenate([p, normalize_quat(q)], axis=1)


def demo_segments(
    task: Task, rng: np.random.Generator, n_steps: int = 16, wobble: float = 0.004
) -> list[tuple[str, int, np.ndarray, float]]:
    """One demo: ``[(primitive, cell, traj (n_steps, 7) in that cell's frame, duration_s), ...]``."""
    spec = task.spec
    level = np.array([0.0, 0.0, 0.0, 1.0])
    tilt_q = axis_angle_to_quat([1.0, 0.0, 0.0], np.deg2rad(35.0 + rng.normal(0, 1.0)))
    rest_z = spec.thickness / 2
    out = []
    for cell in range(task.n_cells):
        T = task.T_cell_world(cell)
        stand = T[:3, :3] @ (STAND_WORLD + rng.normal(0, 0.01, 3)) + T[:3, 3]
        below = np.array([0.0, 0.0, -0.35]) + rng.normal(0, 0.004, 3)
        above = np.array([0.0, 0.0, 0.06]) + np.r_[rng.normal(0, 0.002, 2), 0.0]
        off = rng.normal(0, 0.003, 2)
        down = np.array([off[0], off[1], rest_z])
        plan = [
            ("approach", stand, stand, level, level, 1.0),
            ("grasp", stand, stand + _up(0.01), level, level, 0.6),
            ("lift", stand + _up(0.01), stand + _up(0.3), level, level, 1.2),
            ("transport", stand + _up(0.3), below, level, level, 3.0),
            ("tilt", below, below + _up(0.05), level, tilt_q, 1.0),
            ("insert", below + _up(0.05), above, tilt_q, tilt_q, 1.5),
            ("level", above, above + _up(0.01), tilt_q, level, 1.0),
            ("lower", above + _up(0.01), down, level, level, 1.2),
        ]
        if np.hypot(*off) > ADJUST_THRESHOLD_M:
            plan.append(("adjust", down, np.array([0.0, 0.0, rest_z]), level, level, 0.8))
            down = np.array([0.0, 0.0, rest_z])
        if task.n_cells > 1:
            plan.append(("release", down, down, level, level, 0.5))
        p_prev = None
        for name, p0, p1, q0, q1, dur in plan:
            p0 = np.asarray(p0, dtype=float) if p_prev is None else p_prev
            traj = _segment(
                p0,
                np.asarray(p1, dtype=float),
                q0,
                q1,
                n_steps,
                rng,
                0.0 if name in ("approach", "grasp", "release") else wobble,
            )
            if name in ("approach", "release"):
                traj[:, :3] = p0  # the tile waits while the hand comes or goes
            out.append((name, cell, traj, dur * float(np.exp(rng.normal(0, 0.05)))))
            p_prev = traj[-1, :3]
    return out


def write_dataset(
    directory: Path,
    tasks: list[Task],
    seed: int = 0,
    n_steps: int = 16,
    calibration_id: str = "cal-test",
) -> Path:
    """Write ``segments.parquet``, ``demos.parquet``, ``stats.json``, ``manifest.json`` for one demo
    per task in ``tasks`` (each expressed in its own cells' frames). Returns ``directory``."""
    import pandas as pd

    rng = np.random.default_rng(seed)
    directory.mkdir(parents=True, exist_ok=True)
    seg_rows, demo_rows = [], []
    for i, task in enumerate(tasks):
        demo_id = hashlib.sha256(f"{seed}-{i}".encode()).hexdigest()
        segs = demo_segments(task, rng, n_steps)
        for k, (name, cell, traj, dur) in enumerate(segs):
            for s, p in enumerate(traj):
                seg_rows.append(
                    {
                        "demo_id": demo_id,
                        "seg": k,
                        "primitive": name,
                        "cell": cell,
                        "step": s,
                        "duration_s": dur,
                        "tile_side": task.spec.side,
                        **dict(zip(["x", "y", "z", "qx", "qy", "qz", "qw"], p, strict=True)),
                    }
                )
        demo_rows.append(
            {
                "demo_id": demo_id,
                "tile": task.tile,
                "tile_side": task.spec.side,
                "n_cells": task.n_cells,
                "source_location_x": task.location[0],
                "source_location_y": task.location[1],
                "source_location_z": task.location[2],
                "calibration_id": calibration_id,
                "transform": json.dumps({"kind": "se3"}),
                "sequence": json.dumps([s[0] for s in segs]),
            }
        )
    pd.DataFrame(seg_rows).to_parquet(directory / "segments.parquet", index=False)
    pd.DataFrame(demo_rows).to_parquet(directory / "demos.parquet", index=False)
    (directory / "stats.json").write_text(json.dumps({}))
    h = hashlib.sha256()
    for f in ("segments.parquet", "demos.parquet", "stats.json"):
        h.update((directory / f).read_bytes())
    manifest = {
        "demo_ids": [r["demo_id"] for r in demo_rows],
        "calibration_id": calibration_id,
        "content_hash": h.hexdigest(),
        "counts": {"admitted": len(demo_rows), "poor_left_out": 0, "rejected": 0},
    }
    (directory / "manifest.json").write_text(json.dumps(manifest))
    return directory


# ----------------------------------------------------------------------------------------------
# Tests
# ----------------------------------------------------------------------------------------------

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

ORIGINAL = (2.95, 1.5, 2.0)
NEW = (3.5, 1.5, 2.0)
FAST_TRAIN = {
    "epochs": 50,
    "hidden": 16,
    "folds": 2,
    "gru_epochs": 60,
    "samples": 4,
    "gmr_components": 2,
    "sequencer_pool": [],
}


def fast_params(**train: object):
    from hil.config import params_from_dict

    return params_from_dict({"train": {**FAST_TRAIN, **train}, "lake": {"url": "unused"}})


def small_tasks() -> list[Task]:
    return [Task(ORIGINAL, "2x2")] * 3 + [Task(ORIGINAL, "1x1")] * 2 + [Task(NEW, "2x2")] * 3


def test_load_dataset_follows_the_contract(datasets_dir: Path) -> None:
    from hil.train import load_dataset

    ds = load_dataset(datasets_dir / "D1")
    assert ds.name == "D1" and len(ds.demo_ids) == 8
    assert ds.content_hash != "unknown" and ds.calibration_id == "cal-test"
    lift = ds.primitives["lift"]
    assert lift.trajs.shape == (8, 12, 7) and lift.context.shape == (8, 8)
    np.testing.assert_allclose(lift.context[:, 1:], lift.trajs[:, 0])  # context = tile side + start pose
    assert set(lift.context[:, 0]) == {0.603, 0.299}
    for seq, f in zip(ds.sequences, ds.features, strict=True):
        assert seq[:8] == ["approach", "grasp", "lift", "transport", "tilt", "insert", "level", "lower"]
        assert f.shape == (len(seq) + 1, 2) and np.all(f[:, 0] == 1)


def test_load_dataset_errors_name_file_and_problem(datasets_dir: Path, tmp_path: Path) -> None:
    import shutil

    import pandas as pd

    from hil.train import load_dataset

    with pytest.raises(FileNotFoundError, match=r"segments\.parquet"):
        load_dataset(tmp_path / "nothing")
    bad = tmp_path / "bad"
    shutil.copytree(datasets_dir / "D1", bad)
    demos = pd.read_parquet(bad / "demos.parquet")
    demos.loc[0, "sequence"] = json.dumps(["approach", "lower"])
    demos.to_parquet(bad / "demos.parquet")
    with pytest.raises(ValueError, match=r"demos\.parquet.*sequence"):
        load_dataset(bad)
    seg = pd.read_parquet(bad / "segments.parquet").drop(columns=["qw"])
    seg.to_parquet(bad / "segments.parquet")
    with pytest.raises(ValueError, match=r"segments.parquet: missing columns \['qw'\]"):
        load_dataset(bad)


def test_demo_folds_partition_the_demos() -> None:
    from hil.train import demo_folds

    ids = [f"d{i}" for i in range(11)]
    folds = demo_folds(ids, 4, seed=3)
    assert len(folds) == 4 and sorted(i for f in folds for i in f) == sorted(ids)
    assert {len(f) for f in folds} <= {2, 3}
    assert demo_folds(ids, 4, seed=3) == folds
    with pytest.raises(ValueError, match="at least 2"):
        demo_folds(["a"], 3, 0)


def _in_spawned_workers(jobs: list) -> list:
    """A runner like a flow's: every job in one of two spawned worker processes, submitted last
    first (results come back in job order, as a task runner's futures do)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from hil.train import run_job

    with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as pool:
        futures = {i: pool.submit(run_job, j) for i, j in reversed(list(enumerate(jobs)))}
        return [futures[i].result() for i in range(len(jobs))]


def test_metrics_do_not_depend_on_where_the_fits_run(datasets_dir: Path) -> None:
    from hil.train import heldout_sequential, load_dataset, train_dataset

    ds = load_dataset(datasets_dir / "D1")
    tp = fast_params(epochs=30, gru_epochs=30).train
    runs = {}
    for where, run in (("here", None), ("workers", _in_spawned_workers)):
        policy, metrics, curves = train_dataset(ds, tp, **({"run": run} if run else {}))
        doc = metrics.to_json(run_facts=False)  # wall clock aside
        runs[where] = (doc, curves["heldout"], policy.mean_trajectories()["transport"].tobytes())
    assert runs["here"] == runs["workers"]  # bit for bit: same fits, combined in the same order
    # The sequencer's folds run as separate jobs; added up they are the k-fold accuracies.
    assert runs["here"][0]["sequential"]["accuracy"] == heldout_sequential(ds, tp)["accuracy"]
    ho = runs["workers"][1]
    assert ho.folds == 2 and set(ho.val_loss) == set(ds.primitives)
    assert all(len(v) == 30 for v in ho.val_loss.values())  # one validation curve per primitive


def _sequence_dataset(name: str, ids: list[str], offsets_after_level: list[float | None]) -> object:
    """An in-memory dataset of sequences only: demo ``k`` adjusts (its tile visibly off after
    `level`, log10 offset ``offsets_after_level[k]``) unless that is None. Per position the
    observation is (n_cells, log10 of the tile's offset from its cell), the same noise for the
    same demo position in every dataset (a demo shared by two datasets is the same recording)."""
    from hil.train import Dataset

    plain = ["approach", "grasp", "lift", "transport", "tilt", "insert", "level", "lower", "release"]
    rng = np.random.default_rng(0)
    seqs, feats = [], []
    for off in offsets_after_level:
        s = plain if off is None else [*plain[:7], "adjust", *plain[7:]]
        f = np.c_[np.ones(len(s) + 1), -3.0 + 0.2 * rng.standard_normal(len(s) + 1)]
        if off is not None:
            f[7, 1] = off
        seqs.append(s)
        feats.append(f)
    return Dataset(name, Path(name), {}, ids, seqs, feats, {"content_hash": f"hash-{name}"}, {})


def test_a_held_out_step_no_training_demo_took_is_counted_apart() -> None:
    """With the only `adjust` of a dataset held out, nothing can predict it, nor be sure of what
    follows it: from there on positions count as unseen; the GRU is right on every other one."""
    from hil.train import heldout_sequential

    ds = _sequence_dataset("D", [f"d{i}" for i in range(5)], [None, None, None, None, -1.5])
    tp = fast_params(folds=5, gru_epochs=150).train
    out = heldout_sequential(ds, tp)
    assert out["unseen_positions"] == 4  # level->adjust and the 3 positions after it
    assert out["accuracy_seen"] == 1.0
    assert (51 - 4) / 51 <= out["accuracy"] <= 50 / 51  # the adjust itself is always missed


def test_the_sequencer_pool_teaches_a_held_out_step_without_leaking_the_held_out_demo() -> None:
    """D1's only `adjust` is held out in one fold: from D1's other demos no sequencer can predict it;
    from the pool (another dataset's demos, whose workers adjusted twice) the GRU does, and the
    held-out demo is left out of the pool too, even where the other dataset holds a copy of it."""
    from hil.train import SequencePool, heldout_sequential

    ids = [f"d{i}" for i in range(5)]
    d1 = _sequence_dataset("D1", ids, [None, None, None, None, -1.5])
    d2 = _sequence_dataset("D2", [*ids, "e0", "e1", "e2"], [None, None, None, None, -1.5, -1.4, -1.7, None])
    tp = fast_params(folds=5, gru_epochs=150).train
    pooled = heldout_sequential(d1, tp, SequencePool.of(d1, [d2]), own=True)
    assert pooled["pool_demos"] == 3 and pooled["unseen_positions"] == 0
    assert pooled["accuracy"] == 1.0  # the adjust, decided by the offset seen after `level`
    assert pooled["accuracy_own"] <= 50 / 51  # D1's own demos alone miss it
    # The same demos under another dataset's name teach nothing: the held-out demo stays held out.
    copy = _sequence_dataset("D1copy", ids, [None, None, None, None, -1.5])
    leaky = heldout_sequential(d1, tp, SequencePool.of(d1, [copy]))
    assert leaky["pool_demos"] == 0 and leaky["unseen_positions"] == 4
    assert leaky["accuracy"] <= 50 / 51
    assert SequencePool.of(d1, [d2]).sources == {"D1": "hash-D1", "D2": "hash-D2"}


def test_train_one_learns_the_sequencer_from_the_pool(datasets_dir: Path, tmp_path: Path) -> None:
    """``train.sequencer_pool`` reaches the policy: its sequencer saw the other dataset's demos, and
    the metrics and policy config say which datasets (by content hash) it learned from."""
    import shutil

    from hil.train import load_dataset, train_one

    ddir = tmp_path / "datasets"
    shutil.copytree(datasets_dir / "D1", ddir / "D1")
    write_dataset(ddir / "D2", [Task(NEW, "2x2")] * 3, seed=5, n_steps=12)
    d2 = load_dataset(ddir / "D2")
    params = fast_params(epochs=10, gru_epochs=10, sequencer_pool=["D1", "D2"])
    r = train_one(params.train, "D1", ddir, tmp_path / "models")
    seq = r.metrics.sequential
    assert seq.pool_demos == 3 and seq.pool["D2"] == d2.content_hash
    policy_doc = json.loads((tmp_path / "models" / "D1" / "policy.json").read_text())
    assert policy_doc["config"]["sequencer_pool"]["D2"] == d2.content_hash
    # A pool dataset that is not assembled fails before anything is trained, naming it.
    from flows.train import check_task
    from hil.config import ConfigError, params_from_dict

    shutil.rmtree(ddir / "D2")
    with pytest.raises(FileNotFoundError, match=r"D2.*train\.sequencer_pool"):
        check_task.fn(params.train, ["D1"], list(params.assemble.datasets), str(ddir))
    with pytest.raises(ConfigError, match=r"train\.sequencer_pool names undeclared datasets \['D9'\]"):
        params_from_dict({"train": {"sequencer_pool": ["D9"]}})


def test_train_one_writes_policy_metrics_plot_and_lake(datasets_dir: Path, tmp_path: Path) -> None:
    from hil.lake.store import open_store
    from hil.skills import HILPolicy
    from hil.train import push_policy, train_one, write_train_outputs

    params = fast_params()
    lake = tmp_path / "lake"
    result = train_one(params.train, "D1", datasets_dir, tmp_path / "models")
    keys = push_policy(params.lake, result.policy_dir, result.model_id, str(lake))
    write_train_outputs([result], tmp_path / "m.json", tmp_path / "p.csv")
    s = {**result.summary(), "lake_keys": len(keys)}
    m = json.loads((tmp_path / "m.json").read_text())["D1"]
    r = m["reactive"]
    # Training error is the reconstruction error: well below the held-out error of the same model.
    assert 0 < r["train_rmse_m"] < r["heldout_rmse_m"]
    assert r["nearest_demo_rmse_m"] > 0 and r["train_time_s"] > 0
    # The samples' spread about the prior mean is reported beside the demos' (calibration of the
    # rollout's uncertainty; tests/test_skills.py checks that they agree on a fully trained model).
    assert r["sample_spread_m"] > 0 and r["demo_spread_m"] > 0
    assert r["per_primitive"]["transport"]["demo_spread_m"] > 0
    # How much of the raw samples the policy's grid limit keeps, for the primitives that pass the grid.
    per = r["per_primitive"]
    assert per["transport"]["feasible_fraction"] is None
    assert all(0.0 <= per[n]["feasible_fraction"] <= 1.0 for n in ("tilt", "insert", "level") if n in per)
    assert set(m["baselines"]) == {"mean", "ppca", "gmr"}
    assert all(v["heldout_rmse_m"] > 0 for v in m["baselines"].values())
    # Every model is also scored on its own samples, no strategy given, over the same segments.
    assert set(m["sampled"]) == {"vae", "mean", "ppca", "gmr"}
    assert len({v["segments"] for v in m["sampled"].values()}) == 1
    for v in m["sampled"].values():
        assert np.isfinite(v["nll"]) and min(v["min_ade_m"], v["min_fde_m"], v["mode_rmse_m"]) > 0
        assert 0.0 <= v["coverage90"] <= 1.0 and set(v["per_primitive"]) <= set(r["per_primitive"])
    assert 0.0 <= m["sequential"]["hmm_accuracy"] <= 1.0 and 0.0 <= m["sequential"]["accuracy"] <= 1.0
    assert s["heldout_rmse_m"] == r["heldout_rmse_m"]
    # The conditional mean predicts a held-out demo better than replaying the closest recording.
    assert r["heldout_rmse_m"] < r["nearest_demo_rmse_m"]
    import pandas as pd

    plot = pd.read_csv(tmp_path / "p.csv")
    assert list(plot.columns) == ["dataset", "epoch", "train_rmse_m"]
    assert (
        plot["epoch"].tolist() == [10, 20, 50]
        and plot["train_rmse_m"].iloc[-1] < plot["train_rmse_m"].iloc[0]
    )
    store = open_store(str(lake))
    keys = store.list(f"knowledge/{s['model_id']}/")
    assert len(keys) == 5 and s["lake_keys"] == 5
    pulled = HILPolicy.pull(store, s["model_id"], tmp_path / "pulled")
    assert pulled.metrics["reactive"]["heldout_rmse_m"] == r["heldout_rmse_m"]
    # A task reuses this knowledge only for the same data, train params and model code.
    from hil.train import model_code_hash, train_params_hash
    from hil.workflow import find_knowledge

    same = (m["content_hash"], train_params_hash(params.train), model_code_hash())
    assert find_knowledge(store, *same) == s["model_id"]
    assert find_knowledge(store, same[0], same[1], "0" * 16) is None
    assert find_knowledge(store, same[0], "0" * 16, same[2]) is None
    # Re-writing keeps the other datasets' metrics and replaces this one's.
    import dataclasses

    from hil.train import TrainMetrics

    assert TrainMetrics.from_json(m) == result.metrics  # the file reads back into the same record
    (tmp_path / "m.json").write_text(json.dumps({"D9": {"kept": 1}, "D1": {}}))
    short = dataclasses.replace(result, epochs=[10], train_rmse_vs_epoch_m=[0.1])
    write_train_outputs([short], tmp_path / "m.json", tmp_path / "p.csv")
    again = json.loads((tmp_path / "m.json").read_text())
    assert again == {"D9": {"kept": 1}, "D1": m}
    assert pd.read_csv(tmp_path / "p.csv")["epoch"].tolist() == [10]


def test_the_train_flow_checks_every_dataset_before_training(datasets_dir: Path, tmp_path: Path) -> None:
    from flows.train import check_task

    params = fast_params()
    declared = list(params.assemble.datasets)
    with pytest.raises(ValueError, match="not declared"):
        check_task.fn(params.train, ["D7"], declared, str(datasets_dir))
    with pytest.raises(FileNotFoundError, match="D2"):
        check_task.fn(params.train, ["D1", "D2"], declared, str(datasets_dir))


def test_mlflow_run_nested_runs_and_registry(datasets_dir: Path, tmp_path: Path) -> None:
    pytest.importorskip("mlflow")
    from mlflow.tracking import MlflowClient

    from hil.tracking import REGISTERED_MODEL, Tracker
    from hil.train import train_one

    params = fast_params(epochs=10, folds=2, gru_epochs=10)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    r = train_one(params.train, "D1", datasets_dir, tmp_path / "models")
    tracker = Tracker(uri=uri)
    from hil.config import flatten

    v1 = tracker.log_training(r, flatten(params))
    v2 = tracker.log_training(r, flatten(params))
    assert (v1, v2) == (1, 2)
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("hil-train").experiment_id])
    parents = [x for x in runs if "mlflow.parentRunId" not in x.data.tags]
    children = [x for x in runs if "mlflow.parentRunId" in x.data.tags]
    assert len(parents) == 2 and len(children) == 2 * len(r.primitives)
    top = parents[0]
    assert (
        top.data.tags["dataset_hash"] == r.tags["dataset_hash"]
        and top.data.tags["calibration_id"] == "cal-test"
    )
    assert top.data.tags["git_commit"]
    assert top.data.params["train.epochs"] == "10"
    assert top.data.metrics["reactive.heldout_rmse_m"] == pytest.approx(r.metrics.reactive.heldout_rmse_m)
    loss = client.get_metric_history(children[0].info.run_id, "train_loss")
    assert len(loss) == 10
    # The policy is the run's MLflow model (tests/test_pyfunc.py): its files are the model's artifact.
    arts = {a.path for a in client.list_artifacts(top.info.run_id, "model/artifacts/policy")}
    assert {"model/artifacts/policy/policy.safetensors", "model/artifacts/policy/MANIFEST.sha256"} <= arts
    assert not any(a.endswith((".pkl", ".pt")) for a in arts)
    assert client.get_model_version(REGISTERED_MODEL, "2").run_id in {p.info.run_id for p in parents}


@pytest.mark.flow
def test_train_flow_runs(datasets_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "prefect"))
    params_file = tmp_path / "params.yaml"
    import yaml

    params_file.write_text(
        yaml.safe_dump({"train": {**FAST_TRAIN, "epochs": 20, "gru_epochs": 20, "folds": 2}})
    )
    from flows.train import train_flow
    from hil.config import load_params

    out = train_flow(
        params=load_params(params_file, ["train.seed=1"]),
        datasets=["D1"],
        datasets_dir=str(datasets_dir),
        out=str(tmp_path / "models"),
        metrics_path=str(tmp_path / "m.json"),
        plots_path=str(tmp_path / "p.csv"),
        lake_url=str(tmp_path / "lake"),
        track=False,
    )
    assert out["D1"]["lake_keys"] == 5
    assert (tmp_path / "models" / "D1" / "MANIFEST.sha256").is_file()
    assert "D1" in json.loads((tmp_path / "m.json").read_text())


def test_model_code_hash_follows_the_model_sources(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Knowledge is keyed by the code that learned it: every module in the key is a dependency of
    the DVC train stage (so `dvc repro` retrains whenever reuse is refused), and editing one changes
    the key."""
    import importlib.util

    import yaml

    import hil.train.stage as stage

    repo = Path(__file__).resolve().parents[1]
    deps = set(yaml.safe_load((repo / "dvc.yaml").read_text())["stages"]["train"]["deps"])
    files = {str(Path(importlib.util.find_spec(n).origin).relative_to(repo)) for n in stage.MODEL_SOURCES}  # type: ignore[arg-type, union-attr]
    assert files <= deps, sorted(files - deps)
    assert stage.model_code_hash() == stage.model_code_hash()

    (tmp_path / "hil_keyed_model.py").write_text("A = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(stage, "MODEL_SOURCES", ("hil_keyed_model",))
    before = stage.model_code_hash()
    (tmp_path / "hil_keyed_model.py").write_text("A = 2\n")
    assert stage.model_code_hash() != before
    monkeypatch.setattr(stage, "MODEL_SOURCES", ("hil_no_such_model_module",))
    with pytest.raises(RuntimeError, match="hil_no_such_model_module"):
        stage.model_code_hash()


def test_gru_class_weight_param_reaches_the_sequencer() -> None:
    from hil.config import TrainParams
    from hil.train import fit_sequencer

    seqs = [["approach", "lower"], ["approach", "adjust", "lower"], ["approach", "lower"]]
    for value, want in (("balanced", "balanced"), ("none", None)):
        tp = TrainParams(gru_class_weight=value, gru_epochs=2)
        assert fit_sequencer("gru", seqs, None, tp).config.class_weight == want
