"""``reports/index.html``: the page, assembled section by section from the stage outputs.

Each ``_*_section`` function returns the HTML fragments of one section (joined by newlines into the
page) and writes that section's PNGs into ``img``. Sections whose stage has not run say so instead
of showing numbers.
"""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

from hil import paths
from hil.config import RobotParams
from hil.io import atomic_write_text
from hil.paper import PAPER_VAE_ERROR_M
from hil.report.inputs import ReportInputs, read_calibrations, read_json
from hil.report.media import CellMedia, cell_media, clear_media
from hil.report.plots import (
    plot_calibration,
    plot_coverage,
    plot_demos_vs_learned,
    plot_error_curves,
    plot_rollout_timeline,
)
from hil.report.rollout import read_rollout
from hil.report.tables import (
    calibration_header,
    calibration_rows,
    comparison_header,
    comparison_rows,
    fmt_pct,
    html_table,
    primitive_header,
    primitive_rows,
    sampled_header,
    sampled_rows,
    table2_header,
    table2_rows,
    table3_header,
    table3_rows,
)
from hil.report.trials import failed_trials, failed_trials_html
from hil.report.video import VIDEO_FPS, VIDEO_SIZE, VIDEO_SPEEDUP, Video

CSS = """
body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:.6em 0 1.4em;font-size:.9em}
td,th{border:1px solid #ccc;padding:.3em .6em;text-align:right}th{background:#f3f3f3}
td:first-child,th:first-child{text-align:left}img{max-width:100%;border:1px solid #ddd}
video{max-width:100%;border:1px solid #ddd;background:#fff}figure{display:inline-block;margin:.4em 1em .4em 0;vertical-align:top}
.note{color:#666;font-size:.9em}
"""


def _note(text: str) -> str:
    return f"<p class='note'>{text}</p>"


def _head() -> list[str]:
    return [
        f"<html><head><meta charset='utf-8'><title>hil-cloud report</title><style>{CSS}</style></head><body>",
        "<h1>hil-cloud: teaching a KR120 to install ceiling tiles</h1>",
    ]


def _calibration_site(cal: dict[str, Any], img: Path) -> list[str]:
    """One site's calibration: its table beside the paper's and its residual plot."""
    site = str(cal.get("site") or "calibration")
    parts = [
        f"<h3>{html.escape(site)} (calibration {html.escape(str(cal.get('id')))})</h3>",
        html_table(calibration_header(), calibration_rows(cal)),
    ]
    if plot_calibration(cal, img / f"calibration-{site}.png"):
        parts.append(f"<img src='img/calibration-{html.escape(site)}.png' alt='calibration residuals'>")
    return parts


def _calibration_section(inp: ReportInputs, img: Path) -> list[str]:
    """Paper Table 1: every site's calibration."""
    cals = read_calibrations(inp.calibration)
    parts = ["<h2>Calibration (paper Table 1)</h2>"]
    for cal in cals:
        parts += _calibration_site(cal, img)
    if not cals:
        parts.append(_note(f"No calibration yet ({inp.calibration})."))
    return parts


def _table2(train: dict[str, Any]) -> list[str]:
    """Paper Table 2: the learned skill's errors and training time per dataset."""
    return [
        html_table(table2_header(), table2_rows(train)),
        _note(
            f"Paper: VAE error {1000 * PAPER_VAE_ERROR_M:.3f} mm after 500 epochs; GRU error 0. "
            "Training error is the reconstruction RMSE (what the paper reports); held-out is k-fold by "
            "demonstration; nearest-demo is what replaying the closest recording would give."
        ),
    ]


def _comparison(train: dict[str, Any]) -> list[str]:
    """The VAE beside the baselines (held-out RMSE given the strategy, and scored on their own
    samples without it), and the sequencers' accuracies."""
    parts = [
        "<h3>Model comparison (held-out position RMSE, mm) and sequencing accuracy</h3>",
        html_table(comparison_header(train), comparison_rows(train)),
        _note(
            "Held-out RMSE here is of each model's mean for the held-out demonstration's own "
            "strategy: the model is told which way the worker went."
        ),
    ]
    rows = sampled_rows(train)
    if rows:
        parts += [
            "<h3>Held-out on the models' own samples, no strategy given</h3>",
            html_table(sampled_header(), rows),
            _note(
                "Each model mixes the strategies it was trained on, weighted by how often they were "
                "demonstrated. NLL: per step, a Gaussian per strategy from its samples (+1 mm); minADE/minFDE: "
                "best of 6 samples; coverage: share of held-out coordinates inside the central 90% "
                "interval of the samples (calibrated: 90%). Scored on the first "
                "train.sampled_folds folds of each primitive (bench/train.py: every fold)."
            ),
        ]
    return parts


def _per_primitive(train: dict[str, Any]) -> list[str]:
    """Errors and spreads per primitive; nothing when no dataset reports primitives."""
    prims = primitive_rows(train)
    if not prims:
        return []
    return [
        "<h3>Per primitive (position, mm)</h3>",
        html_table(primitive_header(), prims),
        _note(
            "Spreads are RMS about the prior mean over the training contexts: the "
            "samples (each execution trial's path is one) beside the demonstrations themselves. "
            "Held-out is where a new demonstration lands from the prior mean. Within the grid "
            "limit: the share of the model's raw samples at the training contexts whose tile stays "
            "within train.max_grid_penetration_m of the cell's T-bars; the policy redraws the others "
            "(tilt, insert and level only)."
        ),
    ]


def _learning_plots(inp: ReportInputs, train: dict[str, Any], img: Path) -> list[str]:
    """Error against epochs, and per dataset its demonstrations against the learned mean."""
    parts = []
    if plot_error_curves(inp.train_curve, img / "error_vs_epochs.png"):
        parts.append("<img src='img/error_vs_epochs.png' alt='error against epochs'>")
    for name in sorted(train):
        png = img / f"demos_vs_learned_{name}.png"
        if plot_demos_vs_learned(inp.datasets / name, inp.models / name, png):
            parts.append(f"<img src='img/{png.name}' alt='{name} demonstrations vs learned'>")
    return parts


def _learning_section(inp: ReportInputs, img: Path) -> list[str]:
    """Paper Table 2, the model comparison, per-primitive errors and the learning plots."""
    train = read_json(inp.train_metrics)
    parts = ["<h2>Learning (paper Table 2)</h2>"]
    if not train:
        return [*parts, _note(f"No training metrics yet ({inp.train_metrics}).")]
    return [
        *parts,
        *_table2(train),
        *_comparison(train),
        *_per_primitive(train),
        *_learning_plots(inp, train, img),
    ]


def _rollout(inp: ReportInputs, name: str, by_location: dict[str, Any], img: Path) -> list[str]:
    """Dataset ``name``'s policy rolled out at its evaluated task; nothing without an evaluation or policy."""
    shown = read_rollout(inp.evals, name, by_location)
    if shown is None:
        return []
    rollout, where = shown
    way = rollout.get("strategy", 0)
    plot_rollout_timeline(rollout, img / f"rollout_{name}.png")
    return [
        f"<h3>Rollout of the {html.escape(name)} policy at {html.escape(where)} "
        f"(demonstrated strategy {way}, the one executed): primitive timeline and uncertainty</h3>",
        f"<img src='img/rollout_{name}.png' alt='rollout timeline'>",
        _note(
            "Uncertainty: RMS position spread of predictive samples per primitive, "
            "the demonstrators' variability and the learned trend's own error at this task."
        ),
    ]


def _video_figure(out: Path, video: Video, caption: str) -> str:
    src = html.escape(video.path.relative_to(out).as_posix())
    return (
        f"<figure><video src='{src}' controls muted playsinline preload='metadata' width='{video.width}'"
        f" height='{video.height}'></video><figcaption>{html.escape(caption)}</figcaption></figure>"
    )


def _cell_media_html(cell: CellMedia, out: Path) -> list[str]:
    """One task's replay (an iframe of its own page, and a link to open it whole) and videos."""
    parts = [f"<h4>{html.escape(cell.dataset)} / {html.escape(cell.location)}</h4>"]
    if cell.replay is None:
        return [*parts, _note(html.escape(cell.note))]
    rp, state = cell.replay, "succeeded" if cell.replay.success else "failed"
    src = html.escape(rp.path.relative_to(out).as_posix())
    parts += [
        f"<iframe src='{src}' loading='lazy' title='3-D replay of trial {rp.trial}'"
        " style='width:100%;height:460px;border:1px solid #ddd'></iframe>",
        _note(
            f"Trial {rp.trial} ({state}) in 3-D: drag to orbit, scroll to zoom; Open Controls &rarr; "
            f"Animations &rarr; default to play, pause or scrub ({rp.keyframes} keyframes over "
            f"{rp.duration_s:.1f} s). <a href='{src}'>Open it on its own</a> "
            f"({rp.bytes / 1e6:.1f} MB, works offline)."
            + (f" {html.escape(cell.note)}." if cell.note else "")
        ),
    ]
    if cell.video is not None and all(v is not cell.video for _, v in cell.failures):
        v = cell.video
        parts.append(
            _video_figure(out, v, f"Trial {v.trial} ({state}), the pybullet scene, {v.seconds:.1f} s")
        )
    for rec, v in cell.failures:
        reason = f"{rec.get('reason')} {rec.get('detail', '')}".strip()
        parts.append(_video_figure(out, v, f"Failed trial {v.trial}: {reason}"))
    return parts


def _cell_media_or_note(task_dir: Path, out: Path, robot: RobotParams, name: str, where: str) -> CellMedia:
    """The task's replay and videos; a run whose files cannot be read back (a damaged
    trajectories.parquet, say) is a note in its place, and the rest of the report is still made."""
    from hil.robot.motion import ExportError

    try:
        return cell_media(task_dir, out, robot, name, where)
    except (ExportError, OSError, ValueError) as e:  # pyarrow's read errors are ValueError kinds
        return CellMedia(name, where, note=f"no replay or video: {e}")


def _media_section(inp: ReportInputs, execution: dict[str, Any], out: Path, robot: RobotParams) -> list[str]:
    """Per executed task: a successful trial in 3-D (meshcat) and on video (pybullet), and a video
    of every failed trial with a key frame (:mod:`hil.report.media`)."""
    parts = ["<h3>See it: one trial of every task in 3-D and on video</h3>"]
    cells = [
        _cell_media_or_note(inp.evals / name / where, out, robot, name, where)
        for name in sorted(execution)
        for where in execution[name]  # Table 3's order
        if (inp.evals / name / where).is_dir()
    ]
    for cell in cells:
        parts += _cell_media_html(cell, out)
    if not cells:
        parts.append(_note(f"No executed trials under {inp.evals}."))
    made = [v for c in cells for v in (c.video, *(v for _, v in c.failures)) if v is not None]
    videos = list({id(v): v for v in made}.values())  # a failed trial replayed is filmed once
    if videos:
        parts.append(
            _note(
                f"Made by the report from each task's trajectories.parquet in {sum(c.wall_s for c in cells):.1f} s "
                f"({len(videos)} videos of {VIDEO_SIZE[0]}x{VIDEO_SIZE[1]} at {VIDEO_FPS} fps, the motion "
                f"{VIDEO_SPEEDUP:g} times as fast, {sum(v.wall_s for v in videos):.1f} s of it). "
                "Videos replay the recorded joints in the pybullet scene; the 3-D pages show the tile held "
                "kinematically, then where the simulation left it."
            )
        )
    return parts


def _execution_section(inp: ReportInputs, img: Path, robot: RobotParams) -> list[str]:
    """Paper Table 3, every task's trial in 3-D and on video, each dataset's rollout and the failed
    trials with their key frames."""
    execution = (read_json(inp.execution_metrics) or {}).get("table3")
    parts = ["<h2>Execution on the KR120 in simulation (paper Table 3)</h2>"]
    if not execution:
        return [*parts, _note(f"No execution metrics yet ({inp.execution_metrics}).")]
    parts.append(html_table(table3_header(), table3_rows(execution)))
    parts += _media_section(inp, execution, img.parent, robot)
    for name in sorted(execution):
        parts += _rollout(inp, name, execution[name], img)
    parts.append("<h3>Failed trials</h3>")
    return parts + failed_trials_html(failed_trials(inp.evals), img)


def _coverage_section(inp: ReportInputs, img: Path) -> list[str]:
    """The coverage map of ``bench/coverage.py`` with its forecast scores; nothing without one."""
    doc = read_json(inp.coverage)
    if not doc or not plot_coverage(doc, img / "coverage.png"):
        return []
    s = doc.get("summary", {})
    worst = s.get("min_success_reachable")
    brier = s.get("brier")
    return [
        f"<h2>Coverage map of the {html.escape(str(doc.get('dataset', '')))} policy</h2>",
        "<img src='img/coverage.png' alt='coverage map'>",
        _note(
            f"{doc.get('trials_per_cell')} trials per reachable cell; {s.get('reachable_cells')} of "
            f"{s.get('cells')} cells reachable ({s.get('out_of_reach_cells')} out of reach by the pre-check, "
            f"no trial run); worst reachable cell {fmt_pct(worst)}; Brier score of the predicted "
            f"P(success) over the trials {'-' if brier is None else f'{brier:.4f}'} (right: its reliability "
            "diagram, the trials grouped by predicted P(success)). Made by bench/coverage.py."
        ),
    ]


def write_report(
    out_dir: Path | None = None, inputs: ReportInputs | None = None, robot: RobotParams | None = None
) -> Path:
    """Write ``out_dir/index.html`` (default ``reports/``) with its PNGs, replays and videos; returns
    the HTML path. ``robot``: the ``execute.robot`` the trials ran on (default: the shipped KR120
    where the defaults put it)."""
    inp = inputs or ReportInputs()
    robot = robot if robot is not None else RobotParams()
    out = Path(out_dir) if out_dir is not None else paths.reports_dir()
    img = out / "img"
    img.mkdir(parents=True, exist_ok=True)
    clear_media(out)  # the replays and videos of an earlier report: its trials may be gone
    parts = [
        *_head(),
        *_calibration_section(inp, img),
        *_learning_section(inp, img),
        *_execution_section(inp, img, robot),
        *_coverage_section(inp, img),
        "</body></html>",
    ]
    return atomic_write_text(out / "index.html", "\n".join(parts))
