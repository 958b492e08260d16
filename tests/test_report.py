"""The report's failed-trials section: every failed trial with its reason and a key frame the execute
stage rendered (pybullet) at the moment of failure, capped per task."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.config import load_params
from hil.robot.execute import EXECUTION_FILE, execute_run
from hil.robot.object_path import ObjectPath, offset_after_pickup
from hil.robot.sources import replay_source
from hil.task import ORIGINAL_LOCATION, Task

pytest.importorskip("pybullet")


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def execution_only(tmp_path: Path, metrics: Path, evals: Path) -> Any:
    """Report inputs with the execution metrics and runs only (no calibration, training, datasets)."""
    from hil.report import ReportInputs

    missing = tmp_path / "missing"
    return ReportInputs(
        calibration=missing,
        train_metrics=missing / "train.json",
        train_curve=missing / "curve.csv",
        execution_metrics=metrics,
        datasets=missing,
        models=missing,
        evals=evals,
    )


def test_a_failed_trial_is_in_the_report_with_its_reason_and_key_frame(tmp_path: Path) -> None:
    from hil.report import failed_trials, write_report

    params = load_params(None, ["runtime.workers=1", "execute.key_frames=1"])
    task = Task(location=ORIGINAL_LOCATION)
    replay = replay_source(params.execute, task, "sim:1")

    def too_low(pickup: np.ndarray, seed: int) -> ObjectPath:
        """The demonstrated path, but aimed 3 cm under the grid: the tile never seats."""
        return offset_after_pickup(replay(pickup, seed), np.array([0.0, 0.0, -0.03]))

    out = tmp_path / "eval" / "D1" / "original"
    stale = out / "frames" / "trial007_failure.png"
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"old")
    summary = execute_run(
        params.execute, params.trajectory, task, too_low, out, trials=2, seed=3, source={"kind": "replay"}
    )
    assert summary.successes == 0 and summary.failures["tile_jammed"] == 2
    doc = json.loads((out / EXECUTION_FILE).read_text())
    assert [r["reason"] for r in doc["records"]] == ["tile_jammed", "tile_jammed"]
    # Only the first failed trial (key_frames=1) is rendered; frames of an earlier run are gone.
    frames = sorted(p.name for p in (out / "frames").iterdir())
    assert frames == ["trial000_failure.png"]
    assert _png_size(out / "frames" / "trial000_failure.png") == (480, 360)

    metrics = tmp_path / "execution.json"
    metrics.write_text(
        json.dumps({"table3": {"D1": {"original": {**summary.to_json(), "source": "replay"}}}})
    )
    inputs = execution_only(tmp_path, metrics, tmp_path / "eval")
    fails = failed_trials(tmp_path / "eval")
    assert [(f["trial"], f["reason"], f["frame"] is not None) for f in fails] == [
        (0, "tile_jammed", True),
        (1, "tile_jammed", False),
    ]
    page = write_report(tmp_path / "report", inputs)
    text = page.read_text()
    section = text[text.index("<h3>Failed trials</h3>") :]
    assert "D1 / original: 2 failed trials" in section
    assert section.count("<td>tile_jammed</td>") == 2
    detail = doc["records"][0]["detail"]
    assert detail.startswith("tile at") and detail in section
    img = page.parent / "img" / "fail_D1_original_000.png"
    assert "src='img/fail_D1_original_000.png'" in section and img.is_file()
    assert img.read_bytes() == (out / "frames" / "trial000_failure.png").read_bytes()
    assert "fail_D1_original_001.png" not in section
    # No trial succeeded: the task's replay is of its first planned trial, and the trial with a key
    # frame is on video (the one without a key frame is not).
    media = text[text.index("See it") : text.index("<h3>Failed trials</h3>")]
    assert "<iframe src='replay/D1_original_trial000.html'" in media and "no trial succeeded" in media
    assert "Failed trial 0: tile_jammed tile at" in media and media.count("<video ") == 1
    assert sorted(p.name for p in (page.parent / "video").iterdir()) == ["D1_original_trial000.mp4"]
    # The frame shows the scene, not a blank image: several distinct colours.
    import matplotlib.image as mpimg

    pixels = mpimg.imread(img)[..., :3].reshape(-1, 3)
    assert len(np.unique(np.round(pixels, 2), axis=0)) > 20


def test_the_learning_section_shows_the_sampled_scores_of_every_model(tmp_path: Path) -> None:
    from hil.report.page import _comparison

    entry = {
        "reactive": {"heldout_rmse_m": 0.07},
        "baselines": {"ppca": {"heldout_rmse_m": 0.08}},
        "sequential": {},
        "sampled": {
            kind: {
                "nll": nll,
                "min_ade_m": 0.035,
                "min_fde_m": 0.05,
                "mode_rmse_m": 0.11,
                "coverage90": 0.63,
                "segments": 45,
                "per_primitive": {},
            }
            for kind, nll in (("vae", 157.9), ("ppca", 1862.6))
        },
    }
    page = "".join(_comparison({"D1": entry}))
    assert "no strategy given" in page
    for cell in ("157.9", "1862.6", "35.0", "50.0", "110.0", "63"):
        assert f"<td>{cell}" in page, cell


def test_the_report_shows_a_coverage_map_when_there_is_one(tmp_path: Path) -> None:
    from hil.report import ReportInputs, write_report

    cells = [
        {"tile": "2x2", "location": [x, y, 2.0], "reachable": x < 3.0, "success_rate": 1.0 if x < 3.0 else None,
         "predicted_success": 0.99 if x < 3.0 else 0.0}
        for x in (2.65, 2.95, 3.25) for y in (1.2, 1.5)
    ]  # fmt: skip
    doc = {"dataset": "D3", "trials_per_cell": 20, "cells": cells}
    doc["summary"] = {"cells": 6, "reachable_cells": 4, "out_of_reach_cells": 2, "min_success_reachable": 1.0,
                      "brier": 0.0001}  # fmt: skip
    (tmp_path / "coverage.json").write_text(json.dumps(doc))
    nowhere = tmp_path / "none"
    inputs = ReportInputs(
        calibration=nowhere, train_metrics=nowhere / "t.json", train_curve=nowhere / "c.csv",
        execution_metrics=nowhere / "e.json", datasets=nowhere, models=nowhere, evals=nowhere,
        coverage=tmp_path / "coverage.json",
    )  # fmt: skip
    page = write_report(tmp_path / "report", inputs).read_text()
    assert "Coverage map of the D3 policy" in page and "4 of 6 cells reachable" in page and "0.0001" in page
    assert _png_size(tmp_path / "report" / "img" / "coverage.png")[0] > 300
    without = write_report(
        tmp_path / "r2", ReportInputs(**{**inputs.__dict__, "coverage": nowhere / "c.json"})
    )
    assert "Coverage map" not in without.read_text()


def test_a_damaged_trajectories_file_is_a_note_and_the_report_is_still_made(
    replay_evals: Path, tmp_path: Path
) -> None:
    import shutil

    from hil.report import write_report
    from hil.robot.execute import TRAJECTORIES_FILE

    evals = tmp_path / "eval"
    shutil.copytree(replay_evals, evals)
    out = evals / "D1" / "original"
    (out / TRAJECTORIES_FILE).write_bytes(b"PAR1 not really a parquet file")
    text = write_report(
        tmp_path / "report", execution_only(tmp_path, evals / "table3.json", evals)
    ).read_text()
    media = text[text.index("See it") : text.index("<h3>Failed trials</h3>")]
    assert f"no replay or video: {out / TRAJECTORIES_FILE}: not a trajectories table" in media
    assert "<iframe" not in media and "<video" not in media
    assert "Table 3" in text  # the rest of the report is there
