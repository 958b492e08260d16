"""Federated assembly: task transforms, grid clearance, dataset assembly from a tiny lake."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from hil.calibration import (
    artifact_path,
    calibrate,
    calibration_set_id,
    readings_from_recording,
    write_artifact,
)
from hil.capture.calibration_sim import simulate_calibration
from hil.capture.demonstrator import Demonstration, simulate_demo
from hil.capture.record import calibration_seed
from hil.config import Params, params_from_dict
from hil.federated import (
    AssemblyError,
    apply_transform,
    eq1_transform,
    run_assemble,
    se3_transform,
    task_transform,
    tiles_hit_grid,
    transform_record,
)
from hil.geometry import axis_angle_to_quat, quat_angle, quat_mul, se3_inv
from hil.lake import LocalStore, put_json
from hil.task import NEW_LOCATION, ORIGINAL_LOCATION, Task, tile_hits_grid

POSE = ["x", "y", "z", "qx", "qy", "qz", "qw"]


# ------------------------------------------------------------------------------------ transforms


def test_eq1_is_the_translation_only_case_of_se3() -> None:
    src, tgt = Task(ORIGINAL_LOCATION), Task(NEW_LOCATION)
    np.testing.assert_allclose(eq1_transform(src.location, tgt.location), se3_transform(src, tgt), atol=1e-12)
    np.testing.assert_allclose(eq1_transform(src.location, tgt.location)[:3, 3], [0.55, 0.0, 0.0], atol=1e-12)
    rotated = Task(NEW_LOCATION, yaw=0.4)
    assert not np.allclose(task_transform("eq1", src, rotated), task_transform("se3", src, rotated))


def test_se3_round_trip_and_cell_to_cell() -> None:
    src, tgt = Task((1.0, 2.0, 2.4), yaw=0.3, n_cells=2), Task(NEW_LOCATION, yaw=-0.5, n_cells=2)
    T = se3_transform(src, tgt)
    np.testing.assert_allclose(se3_transform(tgt, src) @ T, np.eye(4), atol=1e-12)
    for i in range(2):  # every cell of the source lands on the same cell of the target
        np.testing.assert_allclose(T @ src.T_world_cell(i), tgt.T_world_cell(i), atol=1e-12)
    rng = np.random.default_rng(1)
    poses = np.c_[rng.normal(size=(5, 3)), axis_angle_to_quat(rng.normal(size=(5, 3)), rng.uniform(0, 3, 5))]
    back = apply_transform(se3_inv(T), apply_transform(T, poses))
    np.testing.assert_allclose(back[:, :3], poses[:, :3], atol=1e-12)
    assert np.max(quat_angle(back[:, 3:], poses[:, 3:])) < 1e-6
    rec = transform_record("se3", src, tgt)
    assert rec["kind"] == "se3" and np.allclose(rec["matrix"], T)


def test_vectorised_clearance_matches_the_scalar_test() -> None:
    task = Task(ORIGINAL_LOCATION)
    rng = np.random.default_rng(0)
    n = 400
    c = task.cell_center() + rng.uniform([-0.03, -0.03, -0.15], [0.03, 0.03, 0.15], size=(n, 3))
    tilt = axis_angle_to_quat(np.c_[rng.normal(size=(n, 2)), np.zeros(n)], rng.uniform(0, 0.8, n))
    q = quat_mul(axis_angle_to_quat([0.0, 0.0, 1.0], rng.uniform(0, np.pi, n)), tilt)
    poses = np.c_[c, q]
    inflate = rng.choice([0.0, 0.01], n)
    got = tiles_hit_grid(poses, inflate, task)
    want = np.array([tile_hits_grid(p, task, inflate=i) for p, i in zip(poses, inflate, strict=True)])
    assert 0.1 < want.mean() < 0.9  # the sample exercises both outcomes
    np.testing.assert_array_equal(got, want)
    # A tile resting level in its cell touches but does not collide; 1 mm lower it does.
    rest = task.target_pose()
    assert not tiles_hit_grid(rest[None], 0.0, task)[0]
    assert tiles_hit_grid((rest - [0, 0, 0.001, 0, 0, 0, 0])[None], 0.0, task)[0]


# ------------------------------------------------------------------------------------ a tiny lake


def _demo_id(name: str) -> str:
    return hashlib.sha256(name.encode()).hexdigest()


def _table(d: Demonstration, demo_id: str, truth: bool = False) -> pd.DataFrame:
    """The ingested table of ``d`` (tracker poses; ``truth``: the noise-free world poses instead)."""
    k = d.recorded
    df = pd.DataFrame((d.pose_world if truth else d.pose_dtec)[k], columns=POSE)
    df.insert(0, "t", d.t[k])
    df.insert(0, "demo_id", demo_id)
    df["primitive"] = d.primitive_labels()[k]
    df["collision"] = d.collision[k]
    df["frame"] = "dtec"
    return df


def _record(demo_id: str, d: Demonstration) -> dict[str, Any]:
    return {
        "demo_id": demo_id,
        "kind": "ros1",
        "layout": "file",
        "source": "simulated",
        "size": 1,
        "files": [{"key": f"demos/{demo_id}.bag", "path": "", "size": 1, "sha256": demo_id}],
        "site": d.meta["site"],
        "demonstrator": d.meta["demonstrator"],
        "tile": d.task.tile,
        "location": list(d.task.location),
        "n_cells": d.task.n_cells,
        "recorded_at": d.meta["recorded_at"],
        "task": d.task.as_dict(),
    }


PARAMS = params_from_dict(
    {
        "demos": {
            "sets": [
                {"name": "d1", "location": [2.95, 1.5, 2.0], "tile": "2x2", "count": 2, "seed": 1},
                {
                    "name": "d2",
                    "location": [2.95, 1.5, 2.0],
                    "tile": "1x1",
                    "count": 2,
                    "seed": 2,
                    "demonstrator": "worker-2",
                },
                {
                    "name": "d3",
                    "location": [3.5, 1.5, 2.0],
                    "tile": "2x2",
                    "count": 2,
                    "seed": 3,
                    "site": "site-b",
                    "demonstrator": "worker-3",
                },
            ]
        },
        "trajectory": {"steps_per_primitive": 8},
    }
)


@pytest.fixture(scope="module")
def lake(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Per set: 2 good demos + 1 poor one (simulated, half speed, each in its own site's room),
    ingested tables, one calibration per site (``cal``: the directory of ``<site>.json``)."""
    root = tmp_path_factory.mktemp("fed")
    store = LocalStore(root / "lake")
    tables, truth, demos, ids = [], [], [], {}
    for s in PARAMS.demos.sets:
        task = Task(s.location, s.tile)
        for k in range(s.count + 1):
            d = simulate_demo(
                task,
                100 * s.seed + k,
                PARAMS.demos.noise,
                PARAMS.demos.dtec,
                poor=k == s.count,
                demonstrator=s.demonstrator,
                site=s.site,
                time_scale=0.5,
            )
            did = _demo_id(f"{s.name}-{k}")
            ids[f"{s.name}-{k}"] = did
            tables.append(_table(d, did))
            truth.append(_table(d, did, truth=True))
            put_json(store, f"demos/{did}.json", _record(did, d))
            demos.append({"demo_id": did, "tile": s.tile, "n_cells": 1})
    ing = root / "ingested"
    ing.mkdir()
    pd.concat(tables, ignore_index=True).to_parquet(ing / "trajectories.parquet")
    pd.DataFrame(demos).to_parquet(ing / "demos.parquet")
    ing_truth = root / "ingested-truth"  # the same demos' noise-free world poses (ground truth)
    ing_truth.mkdir()
    pd.concat(truth, ignore_index=True).to_parquet(ing_truth / "trajectories.parquet")
    pd.DataFrame(demos).to_parquet(ing_truth / "demos.parquet")
    cal = root / "calibration"
    for site in PARAMS.demos.sites():  # site-a at (2.95, 1.5, 2.0), site-b at (3.5, 1.5, 2.0)
        cal_task = Task(PARAMS.demos.calibration_location(site))
        rec = simulate_calibration(cal_task, seed=calibration_seed(7, site), site=site)
        write_artifact(
            calibrate(readings_from_recording(rec, cal_task), PARAMS.calibrate), artifact_path(cal, site)
        )
    return {"root": root, "store": store, "ing": ing, "ing_truth": ing_truth, "cal": cal, "ids": ids}


def _cal_ids(lake: dict[str, Any]) -> dict[str, str]:
    return {p.stem: json.loads(p.read_text())["id"] for p in sorted(lake["cal"].glob("*.json"))}


def _assemble(
    lake: dict[str, Any], name: str, params: Params = PARAMS, **kw: Any
) -> tuple[dict[str, Any], Path]:
    out = lake["root"] / "out" / f"{name}-{len(list((lake['root']).glob('out/*')))}"
    summary = run_assemble(params, name, out, lake["ing"], lake["cal"], store=lake["store"], **kw)
    return summary, out


def test_datasets_d1_d2_d3(lake: dict[str, Any]) -> None:
    sizes = {}
    for name, n_sets in (("D1", 1), ("D2", 2), ("D3", 3)):
        summary, out = _assemble(lake, name)
        assert summary["selected"] == 3 * n_sets
        assert summary["poor_left_out"] == n_sets
        assert summary["admitted"] == 2 * n_sets and summary["admission_rate"] == 1.0
        manifest = json.loads((out / "manifest.json").read_text())
        assert set(manifest["poor_ids"]) == {lake["ids"][f"d{i}-2"] for i in range(1, n_sets + 1)}
        # Each demo is calibrated with its own site's calibration; the dataset id combines those used.
        used = {"site-a": _cal_ids(lake)["site-a"]} if n_sets < 3 else _cal_ids(lake)
        assert manifest["calibration_ids"] == used == summary["calibration_ids"]
        assert manifest["calibration_id"] == calibration_set_id(used) == summary["calibration_id"]
        demos_n = pd.read_parquet(out / "demos.parquet").set_index("demo_id")
        for d, cid in manifest["demo_calibration_ids"].items():
            assert cid == used[demos_n.loc[d, "site"]] == demos_n.loc[d, "calibration_id"]
        sizes[name] = summary["admitted"]
    assert sizes == {"D1": 2, "D2": 4, "D3": 6}

    seg = pd.read_parquet(out / "segments.parquet")
    demos = pd.read_parquet(out / "demos.parquet")
    assert list(seg.columns) == [
        "demo_id",
        "seg",
        "primitive",
        "cell",
        "step",
        "duration_s",
        "tile_side",
        *POSE,
    ]
    assert (seg.groupby(["demo_id", "seg"]).size() == 8).all()
    assert set(seg["tile_side"]) == {0.603, 0.299}
    # Target cell frame: every demo ends resting level at the cell centre, whichever location it came from.
    last = seg[seg["primitive"].isin(["lower", "release"])].groupby("demo_id").tail(1)
    assert np.abs(last[["x", "y"]].to_numpy()).max() < 0.006
    np.testing.assert_allclose(last["z"], 0.008, atol=0.004)
    seq = json.loads(demos["sequence"].iloc[0])
    assert seq[:3] == ["approach", "grasp", "lift"] and "lower" in seq
    stats = json.loads((out / "stats.json").read_text())
    assert {"insert", "lower"} <= set(stats) and stats["lower"]["std"]["x"] < 0.01
    d3 = demos.set_index("demo_id").loc[lake["ids"]["d3-0"]]
    assert d3["source_location_x"] == 3.5 and d3["target_location_x"] == 2.95


def _cal_dir(lake: dict[str, Any], key: str, arts: dict[str, dict[str, Any]]) -> Path:
    d = lake["root"] / f"calibration-{key}"
    for site, art in arts.items():
        write_artifact({**art, "site": site}, artifact_path(d, site))
    return d


def _identity_cal_dir(lake: dict[str, Any], name: str, sites: Any) -> Path:
    """Identity calibrations for ``sites`` (the noise-free truth goes through them unchanged)."""
    return _cal_dir(
        lake,
        name,
        {s: {"id": f"identity-{s}", "method": "robust", "T_world_dtec": np.eye(4).tolist()} for s in sites},
    )


def _d3_segments(lake: dict[str, Any], key: str, ing: Path, cal: Path) -> pd.DataFrame:
    out = lake["root"] / "out" / f"D3-{key}"
    summary = run_assemble(PARAMS, "D3", out, ing, cal, store=lake["store"])
    assert summary["calibration_ids"] == {
        site: json.loads(p.read_text())["id"] for site, p in ((p.stem, p) for p in cal.glob("*.json"))
    }
    return pd.read_parquet(out / "segments.parquet").set_index(["demo_id", "seg", "step"]).sort_index()


def _errors_vs_truth(
    segs: dict[str, pd.DataFrame], demo_ids: list[str] | None = None
) -> dict[str, np.ndarray]:
    """Per-step position error (m) of each assembly against the ground-truth assembly ``"truth"``."""
    common = segs["truth"].index
    for v in segs.values():
        common = common.intersection(v.index)
    if demo_ids is not None:
        common = common[common.get_level_values("demo_id").isin(demo_ids)]
    assert len(common) > 0
    xyz = ["x", "y", "z"]
    truth = segs["truth"].loc[common, xyz].to_numpy()
    return {
        k: np.linalg.norm(v.loc[common, xyz].to_numpy() - truth, axis=1)
        for k, v in segs.items()
        if k != "truth"
    }


def test_assembly_applies_the_calibration_correction(lake: dict[str, Any]) -> None:
    # The default calibrations (robust+gp) against the same fits without their correction and against
    # the ground truth (noise-free world poses through identity calibrations), all through assembly.
    arts = {p.stem: json.loads(p.read_text()) for p in lake["cal"].glob("*.json")}
    assert all(a["method"] == "robust+gp" and a["correction"] is not None for a in arts.values())
    rigid = _cal_dir(
        lake,
        "rigid",
        {s: {**a, "id": a["id"] + "-rigid", "method": "robust", "correction": None} for s, a in arts.items()},
    )
    identity = _identity_cal_dir(lake, "identity", arts)
    segs = {
        "corr": _d3_segments(lake, "corr", lake["ing"], lake["cal"]),
        "rigid": _d3_segments(lake, "rigid", lake["ing"], rigid),
        "truth": _d3_segments(lake, "truth", lake["ing_truth"], identity),
    }
    err = _errors_vs_truth(segs)
    assert len(err["corr"]) > 0.9 * len(segs["truth"])
    assert err["corr"].mean() < 0.85 * err["rigid"].mean(), {k: v.mean() for k, v in err.items()}


def test_each_site_is_calibrated_with_its_own_room(lake: dict[str, Any]) -> None:
    # site-b's demonstrations (d3) through site-b's own calibration against through site-a's (the one
    # calibration the pipeline used to make), measured against their noise-free ground truth.
    arts = {p.stem: json.loads(p.read_text()) for p in lake["cal"].glob("*.json")}
    borrowed = _cal_dir(lake, "borrowed", {"site-a": arts["site-a"], "site-b": arts["site-a"]})
    identity = _identity_cal_dir(lake, "identity-b", arts)
    segs = {
        "own": _d3_segments(lake, "own", lake["ing"], lake["cal"]),
        "borrowed": _d3_segments(lake, "borrowed", lake["ing"], borrowed),
        "truth": _d3_segments(lake, "truth-b", lake["ing_truth"], identity),
    }
    d3 = [lake["ids"]["d3-0"], lake["ids"]["d3-1"]]
    site_a = [lake["ids"][f"d{i}-{k}"] for i in (1, 2) for k in (0, 1)]
    err_b = {k: float(v.mean()) for k, v in _errors_vs_truth(segs, d3).items()}
    err_a = {k: float(v.mean()) for k, v in _errors_vs_truth(segs, site_a).items()}
    # Measured on this fixture: own 1.6 mm, borrowed (site-a's calibration) 4.7 mm.
    assert err_b["own"] < 0.003, err_b
    assert err_b["borrowed"] > 2.5 * err_b["own"], err_b
    assert err_a["own"] == pytest.approx(err_a["borrowed"], abs=1e-12)  # site-a's demos: same calibration


def test_a_site_without_calibration_is_an_error_naming_demos_and_site(lake: dict[str, Any]) -> None:
    only_a = _cal_dir(
        lake, "only-a", {"site-a": json.loads(artifact_path(lake["cal"], "site-a").read_text())}
    )
    out = lake["root"] / "out" / "D3-only-a"
    with pytest.raises(AssemblyError, match="site 'site-b'") as e:
        run_assemble(PARAMS, "D3", out, lake["ing"], only_a, store=lake["store"])
    assert lake["ids"]["d3-0"] in str(e.value) and "['site-a']" in str(e.value)
    assert not out.exists()
    # A dataset of site-a's demos alone needs only site-a's calibration.
    summary = run_assemble(
        PARAMS, "D1", lake["root"] / "out" / "D1-only-a", lake["ing"], only_a, store=lake["store"]
    )
    assert summary["admitted"] == 2 and list(summary["calibration_ids"]) == ["site-a"]


def test_assembly_is_reproducible_and_hash_tracks_content(lake: dict[str, Any]) -> None:
    a, out_a = _assemble(lake, "D1")
    b, _ = _assemble(lake, "D1")
    assert a["content_hash"] == b["content_hash"]
    more = PARAMS.model_copy(
        update={"trajectory": PARAMS.trajectory.model_copy(update={"steps_per_primitive": 9})}
    )
    c, _ = _assemble(lake, "D1", params=more)
    assert c["content_hash"] != a["content_hash"]
    files = json.loads((out_a / "manifest.json").read_text())["files"]
    assert files["segments.parquet"] == hashlib.sha256((out_a / "segments.parquet").read_bytes()).hexdigest()


def _with_dataset(**spec: Any) -> Params:
    raw = PARAMS.model_dump(mode="json")
    raw["assemble"]["datasets"]["X"] = spec
    return params_from_dict(raw)


def test_unknown_demo_ids_are_listed(lake: dict[str, Any]) -> None:
    params = _with_dataset(demo_ids=[lake["ids"]["d1-0"], "ab" * 32])
    with pytest.raises(AssemblyError, match="ab" * 32):
        _assemble(lake, "X", params=params)


def test_free_query_and_rotated_target(lake: dict[str, Any]) -> None:
    params = _with_dataset(
        tile="2x2", near=[3.5, 1.5, 2.0], radius_m=0.1, target=[4.0, 0.5, 2.2], target_yaw_deg=30.0
    )
    summary, out = _assemble(lake, "X", params=params)
    assert summary["selected"] == 3 and summary["admitted"] == 2
    seg = pd.read_parquet(out / "segments.parquet")
    # Cell-frame skills do not depend on where (or how rotated) the target cell is.
    base = _with_dataset(tile="2x2", near=[3.5, 1.5, 2.0], radius_m=0.1)
    _, out0 = _assemble(lake, "X", params=base)
    seg0 = pd.read_parquet(out0 / "segments.parquet")
    np.testing.assert_allclose(seg[POSE].to_numpy()[:, :3], seg0[POSE].to_numpy()[:, :3], atol=1e-9)
    rec = json.loads(pd.read_parquet(out / "demos.parquet")["transform"].iloc[0])
    assert rec["target"]["yaw"] == pytest.approx(np.deg2rad(30.0))


def test_poor_demo_without_its_flag_fails_the_clearance_check(lake: dict[str, Any]) -> None:
    traj = pd.read_parquet(lake["ing"] / "trajectories.parquet")
    poor = lake["ids"]["d1-2"]
    traj.loc[traj["demo_id"] == poor, "collision"] = False
    ing2 = lake["root"] / "ingested-noflag"
    ing2.mkdir(exist_ok=True)
    traj.to_parquet(ing2 / "trajectories.parquet")
    (ing2 / "demos.parquet").write_bytes((lake["ing"] / "demos.parquet").read_bytes())
    out = lake["root"] / "noflag"
    summary = run_assemble(PARAMS, "D1", out, ing2, lake["cal"], store=lake["store"])
    manifest = json.loads((out / "manifest.json").read_text())
    assert summary["poor_left_out"] == 0
    assert manifest["rejected"] == {poor: "touches the target grid"}
    assert summary["admission_rate"] == pytest.approx(2 / 3)


def test_admit_hook_and_unlabelled_demo(lake: dict[str, Any]) -> None:
    traj = pd.read_parquet(lake["ing"] / "trajectories.parquet")
    unl = lake["ids"]["d1-1"]
    traj.loc[traj["demo_id"] == unl, "primitive"] = ""
    ing2 = lake["root"] / "ingested-unlabelled"
    ing2.mkdir(exist_ok=True)
    traj.to_parquet(ing2 / "trajectories.parquet")
    (ing2 / "demos.parquet").write_bytes((lake["ing"] / "demos.parquet").read_bytes())
    seen: list[str] = []

    def admit(demo_id: str, table: pd.DataFrame, task: Task) -> bool:
        seen.append(demo_id)
        assert list(table.columns) == ["t", *POSE, "primitive"] and task.location == (2.95, 1.5, 2.0)
        return demo_id != lake["ids"]["d2-0"]

    out = lake["root"] / "hook"
    summary = run_assemble(PARAMS, "D2", out, ing2, lake["cal"], store=lake["store"], admit=admit)
    manifest = json.loads((out / "manifest.json").read_text())
    assert sorted(seen) == sorted(lake["ids"][k] for k in ("d1-0", "d1-1", "d2-0", "d2-1"))
    assert manifest["rejected"] == {lake["ids"]["d2-0"]: "refused by the admit check"}
    assert manifest["auto_labelled_ids"] == [unl] and summary["admitted"] == 3
    demos = pd.read_parquet(out / "demos.parquet").set_index("demo_id")
    seq = json.loads(demos.loc[unl, "sequence"])
    assert seq[0] == "approach" and "insert" in seq and seq.index("insert") > seq.index("lift")


def test_a_failed_assembly_keeps_the_previous_dataset(lake: dict[str, Any]) -> None:
    _, out = _assemble(lake, "D1")
    before = (out / "manifest.json").read_text()
    with pytest.raises(FileNotFoundError, match="no calibration artifact"):
        run_assemble(PARAMS, "D1", out, lake["ing"], lake["root"] / "missing.json", store=lake["store"])
    assert (out / "manifest.json").read_text() == before


def test_streamed_batches_give_the_dataset_built_in_one_batch(
    lake: dict[str, Any], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Assembly streams the ingested table in batches of whole demos and writes the segments batch
    by batch: two demos per batch give the same dataset as one batch (stats to rounding), and a table
    whose demo rows are not kept together is read whole and sorted instead."""
    import hil.federated.assembly as asm

    _, out_one = _assemble(lake, "D3")
    monkeypatch.setattr(asm, "_BATCH_DEMOS", 2)
    _, out_many = _assemble(lake, "D3")
    seg_one = pd.read_parquet(out_one / "segments.parquet")
    seg_many = pd.read_parquet(out_many / "segments.parquet")
    pd.testing.assert_frame_equal(seg_one, seg_many)
    assert pq_row_groups(out_many / "segments.parquet") > 1  # written batch by batch
    assert (out_one / "demos.parquet").read_bytes() == (out_many / "demos.parquet").read_bytes()
    s1, s2 = (json.loads((o / "stats.json").read_text()) for o in (out_one, out_many))
    assert s1.keys() == s2.keys()
    for p in s1:
        assert s1[p]["n_steps"] == s2[p]["n_steps"]
        for k in ("mean", "std"):
            for c, v in s1[p][k].items():
                assert s2[p][k][c] == pytest.approx(v, rel=1e-9, abs=1e-12)
    m1, m2 = (json.loads((o / "manifest.json").read_text()) for o in (out_one, out_many))
    assert (m1["counts"], m1["demo_ids"], m1["rejected"]) == (m2["counts"], m2["demo_ids"], m2["rejected"])

    # Rows of the demos interleaved: not streamable, so read whole and sorted (same segments by demo).
    traj = pd.read_parquet(lake["ing"] / "trajectories.parquet")
    shuffled = tmp_path / "ingested"
    shuffled.mkdir()
    traj.iloc[np.r_[0 : len(traj) : 2, 1 : len(traj) : 2]].to_parquet(shuffled / "trajectories.parquet")
    (shuffled / "demos.parquet").write_bytes((lake["ing"] / "demos.parquet").read_bytes())
    monkeypatch.setattr(asm, "_BATCH_DEMOS", 1000)
    out = lake["root"] / "out" / "D3-shuffled"
    run_assemble(PARAMS, "D3", out, shuffled, lake["cal"], store=lake["store"])
    by_demo = ["demo_id", "seg", "step"]
    pd.testing.assert_frame_equal(
        pd.read_parquet(out / "segments.parquet").sort_values(by_demo, kind="stable").reset_index(drop=True),
        seg_one.sort_values(by_demo, kind="stable").reset_index(drop=True),
    )
    assert not list(lake["root"].glob("out/.hil-segments-*"))  # no scratch file left behind


def pq_row_groups(path: Path) -> int:
    import pyarrow.parquet as pq

    return pq.ParquetFile(path).num_row_groups


def test_demo_batches_hold_at_most_batch_demos(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """However many demos one read of the file holds, every batch holds ``batch_demos`` whole demos
    (the last one fewer): memory follows the batch, not the file."""
    import hil.federated.stream as stream

    n_demos, rows = 23, 7
    ids = [f"{i:02d}" * 32 for i in range(n_demos)]
    traj = pd.DataFrame(
        {"demo_id": np.repeat(ids, rows), "t": np.tile(np.arange(rows, dtype=float), n_demos)}
    )
    traj.to_parquet(tmp_path / "t.parquet", row_group_size=60)
    # a read ending inside a demo, and reads of whole row groups (60 rows) holding several batches
    for read_rows in (50, 10_000):
        monkeypatch.setattr(stream, "READ_ROWS", read_rows)
        sizes = [
            b["demo_id"].nunique()
            for b in stream.demo_batches(tmp_path / "t.parquet", set(ids), ["demo_id", "t"], batch_demos=3)
        ]
        assert sizes == [3] * 7 + [2], read_rows
