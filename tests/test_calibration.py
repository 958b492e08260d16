"""Calibration: Kabsch, both methods (+ the GP correction) on simulated data, failure modes, bags, lake, CLI + flow."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from hil.calibration import (
    CalibrationError,
    CalibrationReadings,
    apply_calibration,
    artifact_path,
    average_quaternions,
    calibrate,
    calibration_set_id,
    kabsch,
    load_calibration,
    load_calibrations,
    read_calibration_bags,
    readings_from_recording,
    run_calibrate,
    write_artifact,
)
from hil.capture.calibration_sim import simulate_calibration
from hil.capture.demonstrator import simulate_demo
from hil.capture.tracker import T_world_dtec, room_seed_for
from hil.config import CalibrateParams, DtecFrame, Params, TrackerNoise
from hil.geometry import (
    axis_angle_to_quat,
    make_transform,
    matrix_to_quat,
    quat_angle,
    rot_z,
    transform_points,
)
from hil.task import NEW_LOCATION, ORIGINAL_LOCATION, Task

TASK = Task(ORIGINAL_LOCATION)
ROOM = room_seed_for("site-a")


def _readings(seed: int = 7, **noise: float) -> tuple[CalibrationReadings, object]:
    rec = simulate_calibration(TASK, seed=seed, noise=TrackerNoise(**noise), room_seed=ROOM)
    return readings_from_recording(rec, TASK), rec


def test_kabsch_recovers_a_known_transform_exactly() -> None:
    rng = np.random.default_rng(0)
    R = rot_z(0.7) @ np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    T = make_transform(R, [1.0, -2.0, 0.5])
    p = rng.normal(size=(20, 3))
    got = kabsch(p, transform_points(T, p), w=rng.uniform(0.5, 2.0, 20))
    np.testing.assert_allclose(got, T, atol=1e-12)
    assert np.linalg.det(got[:3, :3]) == pytest.approx(1.0)


def test_average_quaternions_is_sign_invariant() -> None:
    q = axis_angle_to_quat([0.0, 0.0, 1.0], np.array([0.1, 0.2, 0.3]))
    q[1] *= -1  # same rotation, other sign
    avg = average_quaternions(q)
    assert quat_angle(avg, axis_angle_to_quat([0.0, 0.0, 1.0], 0.2)) < 1e-3


def test_robust_fit_meets_the_target_and_beats_the_paper_method() -> None:
    readings, _ = _readings()
    art = calibrate(readings, CalibrateParams(correction=False))
    paper = art["comparison"]["paper_table1"]
    assert art["method"] == "robust" and art["correction"] is None
    assert "rigid" not in art["comparison"]
    assert art["mean_error_m"] < 1.0e-3  # paper: 1.9 mm
    assert art["mean_error_m"] < paper["mean_error_m"]
    assert art["heldout_mean_error_m"] < paper["heldout_mean_error_m"]
    assert set(art["residuals"]) == {"corner_ul", "corner_ur", "corner_ll", "corner_lr", "center"}
    assert art["n_used"] + art["n_rejected"] == len(readings.pose_dtec)
    # The recovered frame is the simulator's up to what the room distortion shifts (a few mm).
    T_true = T_world_dtec(DtecFrame())
    T = np.asarray(art["T_world_dtec"])
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.015
    assert quat_angle(matrix_to_quat(T[:3, :3]), matrix_to_quat(T_true[:3, :3])) < np.deg2rad(0.5)


def test_without_distortion_the_fit_is_at_the_jitter_level() -> None:
    readings, _ = _readings(distortion_m=0.0, jitter_m=0.0005)
    art = calibrate(readings, CalibrateParams())
    # ~145 readings per location with 0.5 mm jitter: the mean is good to ~0.1 mm.
    assert art["mean_error_m"] < 2e-4
    T = np.asarray(art["T_world_dtec"])
    np.testing.assert_allclose(T, T_world_dtec(DtecFrame()), atol=2e-3)


def test_simulated_glitches_are_rejected() -> None:
    readings, rec = _readings()
    art = calibrate(readings, CalibrateParams())
    big = (
        np.linalg.norm(
            rec.pose_dtec[:, :3]
            - transform_points(np.linalg.inv(T_world_dtec(DtecFrame())), rec.pose_world[:, :3]),
            axis=1,
        )
        > 0.01
    )
    assert big.sum() > 0
    assert art["n_rejected"] >= big.sum()
    assert art["n_rejected"] < 0.1 * len(readings.pose_dtec)


def test_the_default_is_the_corrected_fit_at_half_the_paper_error() -> None:
    readings, _ = _readings()
    corr = calibrate(readings, CalibrateParams())
    rigid = calibrate(readings, CalibrateParams(correction=False))
    assert corr["method"] == "robust+gp" and corr["correction"] is not None
    assert corr["id"] != rigid["id"]
    # Same rigid part; the artifact keeps the rigid fit's errors for comparison.
    np.testing.assert_allclose(corr["T_world_dtec"], rigid["T_world_dtec"], atol=1e-12)
    assert corr["comparison"]["rigid"]["mean_error_m"] == pytest.approx(rigid["mean_error_m"])
    paper = corr["comparison"]["paper_table1"]
    assert corr["mean_error_m"] < rigid["mean_error_m"]
    assert corr["heldout_mean_error_m"] < rigid["heldout_mean_error_m"]  # held out, not just fitted
    assert corr["mean_error_m"] <= 0.5 * paper["mean_error_m"]
    assert corr["heldout_mean_error_m"] <= 0.5 * paper["heldout_mean_error_m"]


def _demo_errors(art: dict, demos: list) -> np.ndarray:
    """Mean position error (m) per demo of ``art`` applied to its tracker poses, vs the truth."""
    out = []
    for d in demos:
        ok = d.recorded & ~d.glitch
        world = apply_calibration(art, d.pose_dtec[ok])
        out.append(np.linalg.norm(world[:, :3] - d.pose_world[ok, :3], axis=1).mean())
    return np.array(out)


@pytest.mark.parametrize("distortion_m", [0.003, 0.0])
def test_corrected_demo_poses_are_closer_to_the_truth(distortion_m: float) -> None:
    # Demonstrations in the calibrated room (default jitter, glitches and dropouts), at the calibrated
    # cell and at the next one. bench/calibration.py measures the same over many rooms.
    noise = TrackerNoise(distortion_m=distortion_m)
    readings, _ = _readings(distortion_m=distortion_m)
    corr = calibrate(readings, CalibrateParams())
    rigid = calibrate(readings, CalibrateParams(correction=False))
    demos = [
        simulate_demo(Task(loc), seed, noise, room_seed=ROOM, time_scale=0.3)
        for loc in (ORIGINAL_LOCATION, NEW_LOCATION)
        for seed in (0, 1)
    ]
    e_corr, e_rigid = _demo_errors(corr, demos), _demo_errors(rigid, demos)
    if distortion_m > 0:
        assert (e_corr < e_rigid).all(), (e_corr, e_rigid)
        assert e_corr.mean() < 0.85 * e_rigid.mean()
    else:
        # Nothing to correct: the correction stays at the level of the fit's noise (~0.1 mm) and
        # the errors are the rigid ones.
        poses = np.concatenate([d.pose_dtec for d in demos])
        shift = np.linalg.norm(
            apply_calibration(corr, poses)[:, :3] - apply_calibration(rigid, poses)[:, :3], axis=1
        )
        assert shift.max() < 2e-4
        np.testing.assert_allclose(e_corr, e_rigid, atol=2e-5)


def test_corrected_artifact_round_trips_as_json(tmp_path: Path) -> None:
    readings, rec = _readings()
    art = calibrate(readings, CalibrateParams())
    out = tmp_path / "cal.json"
    write_artifact(art, out)
    text = out.read_text()
    assert "robust+gp" in text
    loaded = load_calibration(out)
    assert np.asarray(loaded["correction"]["alpha"]).shape == (5, 3)
    np.testing.assert_allclose(
        apply_calibration(loaded, rec.pose_dtec), apply_calibration(art, rec.pose_dtec), atol=1e-12
    )
    # A corrected artifact without its correction, or with a malformed one, is refused by name.
    for bad in (
        {**loaded, "correction": None},
        {**loaded, "correction": {**loaded["correction"], "alpha": [[0.0]]}},
    ):
        write_artifact(bad, out)
        with pytest.raises(CalibrationError, match=r"cal\.json: calibration .*correction"):
            load_calibration(out)


def test_content_id_is_deterministic_and_depends_on_method() -> None:
    readings, _ = _readings()
    a = calibrate(readings, CalibrateParams())
    b = calibrate(readings, CalibrateParams())
    c = calibrate(readings, CalibrateParams(method="paper"))
    assert a["id"] == b["id"] != c["id"]
    assert c["method"] == "paper"
    assert c["mean_error_m"] == pytest.approx(a["comparison"]["paper_table1"]["mean_error_m"])


def _subset(readings: CalibrationReadings, names: list[str]) -> CalibrationReadings:
    sel = np.isin(readings.point_name, names)
    return CalibrationReadings(
        readings.pose_dtec[sel], readings.point_name[sel], readings.ref_points, readings.q_world_jig
    )


def test_too_few_or_collinear_locations_fail_clearly() -> None:
    readings, _ = _readings()
    with pytest.raises(CalibrationError, match=">= 3 reference locations"):
        calibrate(_subset(readings, ["corner_ul", "corner_lr"]), CalibrateParams())
    with pytest.raises(CalibrationError, match="collinear"):
        calibrate(_subset(readings, ["corner_ul", "center", "corner_lr"]), CalibrateParams())
    # Three non-collinear locations are enough.
    art = calibrate(_subset(readings, ["corner_ul", "corner_ur", "corner_ll"]), CalibrateParams())
    assert art["n_locations"] == 3


def _swap(readings: CalibrationReadings, a: str, b: str) -> CalibrationReadings:
    names = readings.point_name.copy()
    names[readings.point_name == a] = b
    names[readings.point_name == b] = a
    return CalibrationReadings(readings.pose_dtec, names, readings.ref_points, readings.q_world_jig)


def test_mislabelled_readings_fit_no_rigid_transform() -> None:
    readings, _ = _readings()
    with pytest.raises(CalibrationError, match="rigid transform"):
        calibrate(_swap(readings, "corner_ul", "center"), CalibrateParams())


@pytest.mark.parametrize("correction", [False, True])
def test_a_moved_jig_is_refused_with_or_without_the_correction(correction: bool) -> None:
    # The correction interpolates residuals, so it could hide a bad location; the rigid fit judges.
    readings, _ = _readings()
    pose = readings.pose_dtec.copy()
    pose[readings.point_name == "center", 2] += 0.015
    moved = CalibrationReadings(pose, readings.point_name, readings.ref_points, readings.q_world_jig)
    with pytest.raises(CalibrationError, match="center fit no rigid transform"):
        calibrate(moved, CalibrateParams(correction=correction))


def test_swapped_corners_are_caught_by_the_orientation_readings() -> None:
    # Swapping two corners of a square is a mirror image: a proper rotation flipping the frame upside
    # down fits the positions exactly, so only the orientations can reveal it.
    readings, _ = _readings()
    with pytest.raises(CalibrationError, match="swapped reference points"):
        calibrate(_swap(readings, "corner_ul", "corner_lr"), CalibrateParams())


def test_apply_calibration_maps_tracker_poses_to_the_world() -> None:
    readings, rec = _readings(distortion_m=0.0)
    art = calibrate(readings, CalibrateParams(correction=False))
    keep = ~rec.outlier
    world = apply_calibration(art, rec.pose_dtec[keep])
    err = np.linalg.norm(world[:, :3] - rec.pose_world[keep, :3], axis=1)
    assert np.median(err) < 1.5e-3
    assert np.median(quat_angle(world[:, 3:], rec.pose_world[keep, 3:])) < 0.01


def test_bag_round_trip_and_lake_copy(tmp_path: Path) -> None:
    from hil.capture.bags import write_calibration_bag
    from hil.lake import LocalStore, get_json

    rec = simulate_calibration(TASK, readings=100, seed=3, room_seed=ROOM)
    bag = write_calibration_bag(rec, tmp_path / "cal.bag")
    got = read_calibration_bags([bag], TASK)
    assert len(got.pose_dtec) == 100
    assert (got.point_name == rec.point_name).all()
    np.testing.assert_allclose(got.pose_dtec, rec.pose_dtec, atol=1e-9)

    store = LocalStore(tmp_path / "lake")
    out = tmp_path / "calibration" / "calibration.json"
    cfg = Params().calibrate
    summary = run_calibrate(cfg, [bag], Task(ORIGINAL_LOCATION), out, store=store)
    art = load_calibration(out)
    assert summary["id"] == art["id"] and summary["lake"]["written"]
    assert get_json(store, f"calibrations/{art['id']}.json") == json.loads(out.read_text())
    # The bag says where it was recorded; the artifact carries that site, and it enters the id.
    assert art["site"] == summary["site"] == "site-a"
    relabelled = readings_from_recording(rec, TASK)
    assert calibrate(relabelled, Params().calibrate, site="site-q")["id"] != art["id"]
    with pytest.raises(CalibrationError, match="recorded at site 'site-a', not 'site-b'"):
        run_calibrate(cfg, [bag], Task(ORIGINAL_LOCATION), tmp_path / "b.json", site="site-b")
    assert not (tmp_path / "b.json").exists()
    # Without --location the site's calibration location is used (site-a: its first set, d1's cell).
    from hil.calibration import bags_site, calibration_task

    demos = Params().demos
    cell = calibration_task(demos.calibration, demos.sets, bags_site([bag], None))
    assert cell.location == ORIGINAL_LOCATION
    again = run_calibrate(cfg, [bag], cell, tmp_path / "a.json")
    assert again["id"] == art["id"]


def test_calibrations_by_site_and_their_combined_id(tmp_path: Path) -> None:
    arts = {}
    for site, loc in (("site-a", ORIGINAL_LOCATION), ("site-b", NEW_LOCATION)):
        task = Task(loc)
        rec = simulate_calibration(task, readings=60, seed=3, site=site)
        arts[site] = calibrate(readings_from_recording(rec, task), Params().calibrate)
        write_artifact(arts[site], artifact_path(tmp_path / "cal", site))
    assert arts["site-a"]["site"] == "site-a" and arts["site-b"]["site"] == "site-b"
    got = load_calibrations(tmp_path / "cal")
    assert {s: a["id"] for s, a in got.items()} == {s: a["id"] for s, a in arts.items()}
    assert list(load_calibrations(artifact_path(tmp_path / "cal", "site-b"))) == ["site-b"]
    ids = {s: a["id"] for s, a in arts.items()}
    assert calibration_set_id({"site-a": ids["site-a"]}) == ids["site-a"]
    both = calibration_set_id(ids)
    assert len(both) == 16 and both not in ids.values()
    assert calibration_set_id(dict(reversed(list(ids.items())))) == both
    # Two artifacts of one site, an artifact naming no site, a bad site name, an empty directory.
    write_artifact(arts["site-a"], tmp_path / "cal" / "copy.json")
    with pytest.raises(CalibrationError, match="two calibrations for site 'site-a'"):
        load_calibrations(tmp_path / "cal")
    write_artifact({**arts["site-a"], "site": None}, tmp_path / "nosite.json")
    with pytest.raises(CalibrationError, match=r"nosite\.json.*names no site"):
        load_calibrations(tmp_path / "nosite.json")
    with pytest.raises(CalibrationError, match="a site name must be"):
        artifact_path(tmp_path, "../elsewhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no calibration artifact"):
        load_calibrations(tmp_path / "empty")


def test_wrong_location_is_named_and_leaves_the_old_artifact(tmp_path: Path) -> None:
    from hil.capture.bags import write_calibration_bag

    rec = simulate_calibration(TASK, readings=60, seed=4, room_seed=ROOM)
    bag = write_calibration_bag(rec, tmp_path / "cal.bag")
    out = tmp_path / "calibration.json"
    out.write_text('{"keep": "me"}')
    with pytest.raises(CalibrationError, match="wrong --location"):
        run_calibrate(Params().calibrate, [bag], Task((3.5, 1.5, 2.0)), out)
    assert out.read_text() == '{"keep": "me"}'


@pytest.mark.flow
def test_cli_runs_the_calibrate_flow(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from typer.testing import CliRunner

    from hil.capture.bags import write_calibration_bag
    from hil.cli import app

    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "prefect"))
    monkeypatch.setenv("PREFECT_API_URL", "")
    rec = simulate_calibration(TASK, readings=200, seed=5, room_seed=ROOM)
    bag = write_calibration_bag(rec, tmp_path / "cal.bag")
    out = tmp_path / "cal.json"
    lake = tmp_path / "lake"
    res = CliRunner().invoke(
        app,
        ["calibrate", str(bag), "--location", "2.95", "1.5", "2.0", "--out", str(out), "--lake", str(lake)],
    )
    assert res.exit_code == 0, res.output
    art = load_calibration(out)
    # The shipped default reaches the artifact: the correction is stored and applied to poses.
    assert art["method"] == "robust+gp" and art["params"]["correction"] is True
    rigid_only = {**art, "method": "robust", "correction": None}
    shift = apply_calibration(art, rec.pose_dtec)[:, :3] - apply_calibration(rigid_only, rec.pose_dtec)[:, :3]
    assert np.linalg.norm(shift, axis=1).max() > 1e-4
    assert (lake / "calibrations" / f"{art['id']}.json").exists()
    assert json.loads(res.output[res.output.index("{") :])["id"] == art["id"]
    bad = CliRunner().invoke(app, ["calibrate", str(tmp_path / "missing.bag"), "--out", str(out)])
    assert bad.exit_code != 0 and "missing.bag" in bad.output
    assert os.path.exists(out)


@pytest.mark.flow
def test_calibrate_stage_writes_one_artifact_per_site(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from typer.testing import CliRunner

    from hil.capture.record import record_calibrations
    from hil.cli import app
    from hil.config import load_params

    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "prefect"))
    monkeypatch.setenv("PREFECT_API_URL", "")
    monkeypatch.setenv("HIL_ROOT", str(tmp_path))
    # The default sets: d1, d2 at site-a (2.95, 1.5, 2.0), d3 at site-b (3.5, 1.5, 2.0).
    small = ["--set", "demos.calibration.readings=60", "--params", str(_empty_params(tmp_path))]
    params = load_params(_empty_params(tmp_path), ["demos.calibration.readings=60"])
    bags = record_calibrations(params.demos, tmp_path / "incoming")
    assert sorted(p.name for p in bags.values()) == ["site-a.bag", "site-b.bag"]
    metrics = tmp_path / "metrics.json"
    res = CliRunner().invoke(
        app,
        [
            "calibrate",
            "--incoming",
            str(tmp_path / "incoming"),
            "--out",
            str(tmp_path / "cal"),
            "--metrics",
            str(metrics),
            "--no-lake",
            *small,
        ],
    )
    assert res.exit_code == 0, res.output
    arts = load_calibrations(tmp_path / "cal")
    assert sorted(arts) == ["site-a", "site-b"] and arts["site-a"]["id"] != arts["site-b"]["id"]
    # Each site from its own room's recording, at its own set's cell.
    assert arts["site-b"]["sources"] == [str(bags["site-b"])]
    centre_b = np.asarray(arts["site-b"]["correction"]["points"]).mean(axis=0)
    assert np.linalg.norm(centre_b[:2] - Task(NEW_LOCATION).cell_center()[:2]) < 0.01
    summary = json.loads(metrics.read_text())
    assert {s: v["id"] for s, v in summary.items()} == {s: a["id"] for s, a in arts.items()}
    # One recording: the site comes from the bag; the default --out is data/calibration/<site>.json.
    one = CliRunner().invoke(app, ["calibrate", str(bags["site-b"]), "--no-lake", *small])
    assert one.exit_code == 0, one.output
    assert load_calibration(tmp_path / "data" / "calibration" / "site-b.json")["id"] == arts["site-b"]["id"]
    # A site's recording missing: the stage names the file and the site.
    bags["site-b"].unlink()
    bad = CliRunner().invoke(
        app,
        [
            "calibrate",
            "--incoming",
            str(tmp_path / "incoming"),
            "--out",
            str(tmp_path / "cal2"),
            "--no-lake",
            *small,
        ],
    )
    assert bad.exit_code == 1 and "site-b.bag" in bad.output and "'site-b'" in bad.output


def _empty_params(tmp_path: Path) -> Path:
    """An empty params file: every section takes its defaults (a named file must exist)."""
    p = tmp_path / "defaults.yaml"
    p.write_text("")
    return p
