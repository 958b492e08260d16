"""Table-2 / Table-3 style summaries beside the paper's numbers, plots, and the HTML report.

``write_report`` reads only stage outputs (JSON, CSV, parquet, saved policies), draws PNGs with
matplotlib (and pybullet key frames the execute stage rendered), and writes ``reports/index.html``,
readable with no server. Sections whose stage has not run say so instead of showing numbers.
"""

from __future__ import annotations

import html
import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil import paths
from hil.io import atomic_write_text

# The paper's published figures (reference/PAPER-NOTES.md), for side-by-side tables.
PAPER_TABLE2 = {
    "D1": {"demos": 5, "error_mean": 0.389, "error_var": 0.454, "time_mean": 19.356},
    "D2": {"demos": 10, "error_mean": 0.184, "error_var": 0.183, "time_mean": 19.264},
    "D3": {"demos": 15, "error_mean": 0.0639, "error_var": 0.00885, "time_mean": 19.115},
}
PAPER_VAE_ERROR_M = 0.000895
PAPER_CALIBRATION_ERROR_M = 0.0019
PAPER_TABLE3 = {"D1": {"original": 0.8, "new": 0.0}, "D3": {"original": 1.0, "new": 0.8}}


@dataclass
class ReportInputs:
    """Where the report reads from (defaults: the project's data layout)."""

    calibration: Path = field(default_factory=paths.calibration_dir)  # <site>.json per site, or one file
    train_metrics: Path = field(default_factory=lambda: paths.metrics_dir() / "train.json")
    train_curve: Path = field(default_factory=lambda: paths.plots_dir() / "train_error_vs_epochs.csv")
    execution_metrics: Path = field(default_factory=lambda: paths.metrics_dir() / "execution.json")
    datasets: Path = field(default_factory=paths.datasets_dir)
    models: Path = field(default_factory=paths.models_dir)
    evals: Path = field(default_factory=paths.eval_dir)


def _read_json(path: Path) -> Any | None:
    return json.loads(path.read_text()) if path.is_file() else None


def _read_calibrations(path: Path) -> list[dict[str, Any]]:
    """The calibration artifacts at ``path``: every ``*.json`` of a directory (one per site), or one file."""
    files = sorted(path.glob("*.json")) if path.is_dir() else [path]
    return [c for c in (_read_json(f) for f in files) if isinstance(c, dict)]


def _mm(v: Any, digits: int = 3) -> str:
    return "-" if v is None else f"{1000 * float(v):.{digits}f}"


def _pct(v: Any) -> str:
    return "-" if v is None else f"{100 * float(v):.0f}%"


def _table(header: list[str], rows: list[list[Any]]) -> str:
    th = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def table2_rows(train: dict[str, Any]) -> list[list[Any]]:
    """Rows: dataset, demos, our train RMSE (mm), epoch mean/var, held-out, nearest-demo, time, paper."""
    rows = []
    for name in sorted(train):
        r = train[name].get("reactive", {})
        paper = PAPER_TABLE2.get(name, {})
        rows.append(
            [
                name,
                train[name].get("n_demos", "-"),
                _mm(r.get("train_rmse_m")),
                _mm(r.get("train_rmse_epoch_mean_m")),
                "-"
                if r.get("train_rmse_epoch_var_m2") is None
                else f"{1e6 * r['train_rmse_epoch_var_m2']:.4f}",
                _mm(r.get("heldout_rmse_m")),
                _mm(r.get("nearest_demo_rmse_m")),
                "-" if r.get("train_time_s") is None else f"{r['train_time_s']:.2f}",
                paper.get("error_mean", "-"),
                paper.get("error_var", "-"),
                paper.get("time_mean", "-"),
            ]
        )
    return rows


def table2_header() -> list[str]:
    return [
        "dataset",
        "demos",
        "train RMSE (mm)",
        "mean over epochs 10-500 (mm)",
        "variance over epochs (mm²)",
        "held-out RMSE (mm)",
        "nearest-demo RMSE (mm)",
        "train time (s)",
        "paper error mean",
        "paper error variance",
        "paper time mean",
    ]


def comparison_rows(train: dict[str, Any]) -> list[list[Any]]:
    """Held-out RMSE (mm) per model and dataset, plus the sequencer accuracies."""
    rows = []
    for name in sorted(train):
        m = train[name]
        row = [name, _mm(m.get("reactive", {}).get("heldout_rmse_m"))]
        for b in sorted(m.get("baselines", {})):
            row.append(f"{b}: {_mm(m['baselines'][b].get('heldout_rmse_m'))}")
        s = m.get("sequential", {})
        row.append(_pct(s.get("accuracy")))
        row.append(_pct(s.get("hmm_accuracy")))
        # Up to the first held-out step that no training demo took (no sequencer can know it).
        unseen = s.get("unseen_positions")
        row.append(
            "-" if unseen is None else f"{_pct(s.get('accuracy_seen'))} ({unseen:.0f} positions after)"
        )
        # Demos of the train.sequencer_pool datasets the sequencers learned from besides their own.
        extra = s.get("pool_demos")
        others = sorted(set(s.get("pool", {})) - {name})
        row.append("-" if not extra else f"+{extra:.0f} demos ({', '.join(others)})")
        rows.append(row)
    return rows


def primitive_rows(train: dict[str, Any]) -> list[list[Any]]:
    """Per dataset and primitive (mm): training and held-out RMSE, nearest-demo reference, and the
    samples' spread beside the demos' own: which step of the hierarchy is hard to learn, and whether
    its samples vary as the demonstrations did."""
    rows = []
    for name in sorted(train):
        per = train[name].get("reactive", {}).get("per_primitive", {})
        for prim, r in per.items():
            rows.append(
                [
                    name,
                    prim,
                    _mm(r.get("train_rmse_m")),
                    _mm(r.get("heldout_rmse_m")),
                    _mm(r.get("nearest_demo_rmse_m")),
                    _mm(r.get("sample_spread_m")),
                    _mm(r.get("demo_spread_m")),
                ]
            )
    return rows


def table3_rows(execution: dict[str, Any]) -> list[list[Any]]:
    """Rows: dataset, location, success (CI), trials, failures, placement error, paper."""
    rows = []
    for name in sorted(execution):
        for loc, r in execution[name].items():
            lo, hi = r.get("ci95", [None, None])
            fails = (
                ", ".join(f"{k}: {v}" for k, v in sorted((r.get("failures") or {}).items()) if v) or "none"
            )
            pe = r.get("placement_error_m") or {}
            rows.append(
                [
                    name,
                    loc,
                    _pct(r.get("success_rate")),
                    f"[{_pct(lo)}, {_pct(hi)}]",
                    r.get("trials", "-"),
                    fails,
                    _mm(pe.get("median"), 2),
                    _mm(pe.get("max"), 2),
                    _pct(r.get("paper_success_rate"))
                    + (f" of {r.get('paper_trials')}" if r.get("paper_trials") else ""),
                    "-"
                    if r.get("strategy") is None
                    else f"{r['strategy']} ({(r.get('strategies') or [])[r['strategy']]} demos) of {len(r.get('strategies') or [])}",
                    # Trials whose first latent sample the robot rejected (kinematic checks) and redrew.
                    r.get("redrawn", "-"),
                ]
            )
    return rows


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_error_curves(curve_csv: Path, out_png: Path) -> bool:
    """Training RMSE (mm) against epochs per dataset (the paper's Figure 9); False if no data."""
    import pandas as pd

    if not curve_csv.is_file():
        return False
    df = pd.read_csv(curve_csv)
    if df.empty:
        return False
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for name, g in df.groupby("dataset"):
        ax.plot(g["epoch"], 1000 * g["train_rmse_m"], marker="o", ms=3, label=str(name))
    ax.set_xlabel("epochs")
    ax.set_ylabel("training position RMSE (mm)")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return True


def plot_calibration(cal: dict[str, Any], out_png: Path) -> bool:
    """Residual per reference location (mm) for our fit and the paper's method; False if none."""
    ours = cal.get("residuals") or {}
    paper = (cal.get("comparison") or {}).get("paper_table1", {}).get("residuals") or {}
    if not ours:
        return False

    def err(v: Any) -> float:
        return float(v["error_m"]) if isinstance(v, dict) else float(v)

    names = sorted(ours)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.2))
    x = np.arange(len(names))
    ax.bar(x - 0.2, [1000 * err(ours[n]) for n in names], 0.4, label=f"ours ({cal.get('method')})")
    if paper:
        ax.bar(
            x + 0.2, [1000 * err(paper[n]) for n in names if n in paper], 0.4, label="paper Table 1 method"
        )
    ax.axhline(1000 * PAPER_CALIBRATION_ERROR_M, color="k", ls="--", lw=1, label="paper's reported mean")
    ax.set_xticks(x, names)
    ax.set_ylabel("residual (mm)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return True


def plot_demos_vs_learned(dataset_dir: Path, model_dir: Path, out_png: Path) -> bool:
    """3-D cell-frame paths: every demonstration segment (thin) against the learned mean (thick)."""
    import pandas as pd

    seg_file, traj_file = dataset_dir / "segments.parquet", model_dir / "trajectories.csv"
    if not seg_file.is_file() or not traj_file.is_file():
        return False
    seg = pd.read_parquet(seg_file)
    learned = pd.read_csv(traj_file)
    plt = _plt()
    fig = plt.figure(figsize=(6.5, 5))
    ax = fig.add_subplot(projection="3d")
    prims = list(dict.fromkeys(seg["primitive"]))
    colors = {p: plt.cm.tab10(i % 10) for i, p in enumerate(prims)}
    for (_d, _s, prim), g in seg.groupby(["demo_id", "seg", "primitive"], sort=False):
        ax.plot(g["x"], g["y"], g["z"], color=colors[prim], lw=0.5, alpha=0.35)
    for prim, g in learned.groupby("primitive", sort=False):
        if prim in colors:
            ax.plot(g["x"], g["y"], g["z"], color=colors[prim], lw=2.2, label=str(prim))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(f"{dataset_dir.name}: demonstrations (thin) vs learned mean (thick), cell frame")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return True


def rollout_task(evals: Path, name: str, by_location: dict[str, Any]) -> tuple[Any, int, str] | None:
    """The task to show ``name``'s rollout at: its ``original`` location's evaluation if it has one,
    else its first; from that evaluation's ``execution.json`` (the task executed and the strategy
    chosen for it). Returns ``(task, strategy, location key)``, or None without an evaluation."""
    from hil.task import Task

    for where in sorted(by_location, key=lambda k: (k != "original", k)):
        doc = _read_json(evals / name / where / "execution.json")
        if not isinstance(doc, dict) or not isinstance(doc.get("task"), dict):
            continue
        chosen = (doc.get("source") or {}).get("strategy")
        way = chosen.get("strategy") if isinstance(chosen, dict) else by_location[where].get("strategy")
        return Task.from_dict(doc["task"]), int(way or 0), where
    return None


def task_rollout(model_dir: Path, task: Any, strategy: int = 0) -> Any:
    """The saved policy's mean rollout (seed 0) on ``task`` along demonstrated ``strategy``, from the
    pick-up stand the skills were demonstrated at (as the execute stage starts)."""
    from hil.capture.demonstrator import STAND_POSITION
    from hil.skills.policy import HILPolicy

    policy = HILPolicy.load(model_dir)
    return policy.rollout(task, np.array([*STAND_POSITION, 0.0, 0.0, 0.0, 1.0]), seed=0, strategy=strategy)


def plot_rollout_timeline(
    model_dir: Path, task: Any, out_png: Path, strategy: int = 0
) -> dict[str, float] | None:
    """A rollout of the saved policy on ``task`` (a :class:`hil.task.Task`) along demonstrated
    ``strategy``: height and tilt over time, primitive bands and per-primitive uncertainty (mm, spread
    of K predictive samples). Returns the uncertainties, or None without a policy."""
    if not (model_dir / "policy.json").is_file():
        return None
    from hil.geometry import tilt_angle

    ro = task_rollout(model_dir, task, strategy)
    plt = _plt()
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 4.4), sharex=True)
    ax.plot(ro.t, ro.pose_world[:, 2], color="k", lw=1.2)
    ax.set_ylabel("tile z (m)")
    ax2.plot(ro.t, np.degrees(tilt_angle(ro.pose_world[:, 3:7])), color="k", lw=1.2)
    ax2.set_ylabel("tilt (deg)")
    ax2.set_xlabel("time (s)")
    labels = np.asarray(ro.primitive)
    starts = [0] + [i for i in range(1, len(labels)) if labels[i] != labels[i - 1]]
    ends = [*starts[1:], len(labels)]
    for k, (a, b) in enumerate(zip(starts, ends, strict=True)):
        name = str(labels[a])
        for axis in (ax, ax2):
            axis.axvspan(ro.t[a], ro.t[b - 1], color=plt.cm.tab10(k % 10), alpha=0.15)
        u = ro.uncertainty.get(name)
        ax.text(
            0.5 * (ro.t[a] + ro.t[b - 1]),
            ax.get_ylim()[1],
            f"{name}\n±{1000 * u:.1f} mm" if u is not None else name,
            ha="center",
            va="bottom",
            fontsize=6,
        )
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return {k: float(v) for k, v in ro.uncertainty.items()}


def failed_trials(evals: Path, limit: int | None = None) -> list[dict[str, Any]]:
    """Failed trials of every ``execution.json`` under ``evals``, task by task in trial order (at most
    ``limit``): dataset, location, trial, reason, detail, and the key frame the execute stage rendered
    for it (``frames/trialNNN_failure.png``, else the last ``--render`` frame of that trial) or None."""
    out: list[dict[str, Any]] = []
    for f in sorted(evals.glob("*/*/execution.json")):
        doc = json.loads(f.read_text())
        for r in doc.get("records", []):
            if not r.get("success"):
                n = int(r["trial"])
                key = f.parent / "frames" / f"trial{n:03d}_failure.png"
                shots = [key] if key.is_file() else sorted((f.parent / "frames").glob(f"trial{n:03d}_*.png"))
                out.append(
                    {
                        "dataset": f.parent.parent.name,
                        "location": f.parent.name,
                        "trial": n,
                        "reason": r.get("reason"),
                        "detail": r.get("detail", ""),
                        "frame": shots[-1] if shots else None,
                    }
                )
    return out if limit is None else out[:limit]


def failed_trials_html(fails: list[dict[str, Any]], img: Path) -> list[str]:
    """The report's failed-trials section: per task a table of every failed trial and its reason,
    then the key frames (copied into ``img``), each captioned with its trial and reason."""
    if not fails:
        return ["<p>None.</p>"]
    parts: list[str] = []
    tasks = sorted({(f["dataset"], f["location"]) for f in fails})
    for ds, loc in tasks:
        mine = [f for f in fails if (f["dataset"], f["location"]) == (ds, loc)]
        parts.append(f"<h4>{html.escape(ds)} / {html.escape(loc)}: {len(mine)} failed trials</h4>")
        rows = [[f["trial"], f["reason"], f["detail"], "below" if f["frame"] else "-"] for f in mine]
        parts.append(_table(["trial", "reason", "detail", "key frame"], rows))
        for f in [f for f in mine if f["frame"] is not None]:
            dest = img / f"fail_{ds}_{loc}_{f['trial']:03d}.png"
            shutil.copyfile(f["frame"], dest)
            caption = f"{ds} / {loc}, trial {f['trial']}: {f['reason']} {f['detail']}".strip()
            parts.append(
                f"<figure><img src='img/{html.escape(dest.name)}' alt='key frame of trial {f['trial']}'"
                f" style='max-width:420px'><figcaption>{html.escape(caption)}</figcaption></figure>"
            )
    return parts


CSS = """
body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:.6em 0 1.4em;font-size:.9em}
td,th{border:1px solid #ccc;padding:.3em .6em;text-align:right}th{background:#f3f3f3}
td:first-child,th:first-child{text-align:left}img{max-width:100%;border:1px solid #ddd}
.note{color:#666;font-size:.9em}
"""


def write_report(out_dir: Path | None = None, inputs: ReportInputs | None = None) -> Path:
    """Write ``out_dir/index.html`` (default ``reports/``) with its PNGs; returns the HTML path."""
    inp = inputs or ReportInputs()
    out = Path(out_dir) if out_dir is not None else paths.reports_dir()
    img = out / "img"
    img.mkdir(parents=True, exist_ok=True)
    parts = [
        f"<html><head><meta charset='utf-8'><title>hil-cloud report</title><style>{CSS}</style></head><body>"
    ]
    parts.append("<h1>hil-cloud: teaching a KR120 to install ceiling tiles</h1>")

    cals = _read_calibrations(inp.calibration)
    parts.append("<h2>Calibration (paper Table 1)</h2>")
    for cal in cals:
        site = str(cal.get("site") or "calibration")
        parts.append(f"<h3>{html.escape(site)} (calibration {html.escape(str(cal.get('id')))})</h3>")
        pt = (cal.get("comparison") or {}).get("paper_table1", {})
        parts.append(
            _table(
                [
                    "method",
                    "mean error (mm)",
                    "RMS (mm)",
                    "max (mm)",
                    "leave-one-location-out (mm)",
                    "readings used",
                    "rejected",
                ],
                [
                    [
                        cal.get("method"),
                        _mm(cal.get("mean_error_m")),
                        _mm(cal.get("rms_error_m")),
                        _mm(cal.get("max_error_m")),
                        _mm(cal.get("heldout_mean_error_m")),
                        cal.get("n_used"),
                        cal.get("n_rejected"),
                    ],
                    [
                        "paper's procedure, same readings",
                        _mm(pt.get("mean_error_m")),
                        _mm(pt.get("rms_error_m")),
                        _mm(pt.get("max_error_m")),
                        _mm(pt.get("heldout_mean_error_m")),
                        pt.get("n_used", "-"),
                        "-",
                    ],
                    ["paper, as published", _mm(PAPER_CALIBRATION_ERROR_M), "-", "-", "-", 728, "-"],
                ],
            )
        )
        if plot_calibration(cal, img / f"calibration-{site}.png"):
            parts.append(f"<img src='img/calibration-{html.escape(site)}.png' alt='calibration residuals'>")
    if not cals:
        parts.append(f"<p class='note'>No calibration yet ({inp.calibration}).</p>")

    train = _read_json(inp.train_metrics)
    parts.append("<h2>Learning (paper Table 2)</h2>")
    if train:
        parts.append(_table(table2_header(), table2_rows(train)))
        parts.append(
            f"<p class='note'>Paper: VAE error {1000 * PAPER_VAE_ERROR_M:.3f} mm after 500 epochs; GRU error 0. "
            "Training error is the reconstruction RMSE (what the paper reports); held-out is k-fold by "
            "demonstration; nearest-demo is what replaying the closest recording would give.</p>"
        )
        first = next(iter(train.values()))
        bnames = sorted(first.get("baselines", {}))
        parts.append("<h3>Model comparison (held-out position RMSE, mm) and sequencing accuracy</h3>")
        parts.append(
            _table(
                [
                    "dataset",
                    "VAE",
                    *bnames,
                    "GRU next-primitive",
                    "HMM next-primitive",
                    "GRU before an unseen step",
                    "sequencer pool",
                ],
                comparison_rows(train),
            )
        )
        prims = primitive_rows(train)
        if prims:
            parts.append("<h3>Per primitive (position, mm)</h3>")
            parts.append(
                _table(
                    [
                        "dataset",
                        "primitive",
                        "train RMSE",
                        "held-out RMSE",
                        "nearest-demo RMSE",
                        "sample spread",
                        "demos' spread",
                    ],
                    prims,
                )
            )
            parts.append(
                "<p class='note'>Spreads are RMS about the prior mean over the training contexts: the "
                "samples (each execution trial's path is one) beside the demonstrations themselves. "
                "Held-out is where a new demonstration lands from the prior mean.</p>"
            )
        if plot_error_curves(inp.train_curve, img / "error_vs_epochs.png"):
            parts.append("<img src='img/error_vs_epochs.png' alt='error against epochs'>")
        for name in sorted(train):
            png = img / f"demos_vs_learned_{name}.png"
            if plot_demos_vs_learned(inp.datasets / name, inp.models / name, png):
                parts.append(f"<img src='img/{png.name}' alt='{name} demonstrations vs learned'>")
    else:
        parts.append(f"<p class='note'>No training metrics yet ({inp.train_metrics}).</p>")

    execution = (_read_json(inp.execution_metrics) or {}).get("table3")
    parts.append("<h2>Execution on the KR120 in simulation (paper Table 3)</h2>")
    if execution:
        parts.append(
            _table(
                [
                    "dataset",
                    "location",
                    "success",
                    "95% CI (Wilson)",
                    "trials",
                    "failures",
                    "placement median (mm)",
                    "placement max (mm)",
                    "paper",
                    "strategy",
                    "redrawn",
                ],
                table3_rows(execution),
            )
        )
        for name in sorted(execution):
            shown = rollout_task(inp.evals, name, execution[name])
            if shown is None:
                continue
            task, way, where = shown
            unc = plot_rollout_timeline(inp.models / name, task, img / f"rollout_{name}.png", way)
            if unc is not None:
                parts.append(
                    f"<h3>Rollout of the {html.escape(name)} policy at {html.escape(where)} "
                    f"(demonstrated strategy {way}, the one executed): primitive timeline and uncertainty</h3>"
                )
                parts.append(f"<img src='img/rollout_{name}.png' alt='rollout timeline'>")
                parts.append(
                    "<p class='note'>Uncertainty: RMS position spread of predictive samples per primitive, "
                    "the demonstrators' variability and the learned trend's own error at this task.</p>"
                )
        parts.append("<h3>Failed trials</h3>")
        parts += failed_trials_html(failed_trials(inp.evals), img)
    else:
        parts.append(f"<p class='note'>No execution metrics yet ({inp.execution_metrics}).</p>")
    parts.append("</body></html>")
    return atomic_write_text(out / "index.html", "\n".join(parts))
