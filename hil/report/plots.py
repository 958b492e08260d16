"""The report's matplotlib figures, each written to one PNG (110 dpi, Agg backend).

Every ``plot_*`` returns a false value (and writes nothing) when its stage output is missing. Axes
show millimetres for errors, metres for cell-frame positions, degrees for tilt. Matplotlib and pandas
are imported only when a figure is drawn.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hil.paper import PAPER_CALIBRATION_ERROR_M


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt: Any, fig: Any, out_png: Path) -> None:
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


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
    _save(plt, fig, out_png)
    return True


def _residual_m(v: Any) -> float:
    """A residual entry's error (m): a calibration's ``{"error_m": ...}`` record or a bare number."""
    return float(v["error_m"]) if isinstance(v, dict) else float(v)


def plot_calibration(cal: dict[str, Any], out_png: Path) -> bool:
    """Residual per reference location (mm) for our fit and the paper's method; False if none."""
    ours = cal.get("residuals") or {}
    paper = (cal.get("comparison") or {}).get("paper_table1", {}).get("residuals") or {}
    if not ours:
        return False
    names = sorted(ours)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.2))
    x = np.arange(len(names))
    ax.bar(x - 0.2, [1000 * _residual_m(ours[n]) for n in names], 0.4, label=f"ours ({cal.get('method')})")
    if paper:
        ax.bar(
            x + 0.2,
            [1000 * _residual_m(paper[n]) for n in names if n in paper],
            0.4,
            label="paper Table 1 method",
        )
    ax.axhline(1000 * PAPER_CALIBRATION_ERROR_M, color="k", ls="--", lw=1, label="paper's reported mean")
    ax.set_xticks(x, names)
    ax.set_ylabel("residual (mm)")
    ax.legend(fontsize=8)
    _save(plt, fig, out_png)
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
    _save(plt, fig, out_png)
    return True


def _primitive_bands(plt: Any, ax: Any, ax2: Any, ro: dict[str, Any]) -> None:
    """Shade each primitive's span of the rollout on both axes; label it with its uncertainty (mm)."""
    labels = np.asarray(ro["primitive"])
    t = np.asarray(ro["t"], dtype=float)
    starts = [0] + [i for i in range(1, len(labels)) if labels[i] != labels[i - 1]]
    ends = [*starts[1:], len(labels)]
    for k, (a, b) in enumerate(zip(starts, ends, strict=True)):
        name = str(labels[a])
        for axis in (ax, ax2):
            axis.axvspan(t[a], t[b - 1], color=plt.cm.tab10(k % 10), alpha=0.15)
        u = (ro.get("uncertainty_m") or {}).get(name)
        ax.text(
            0.5 * (t[a] + t[b - 1]),
            ax.get_ylim()[1],
            f"{name}\n±{1000 * u:.1f} mm" if u is not None else name,
            ha="center",
            va="bottom",
            fontsize=6,
        )


def plot_rollout_timeline(rollout: dict[str, Any], out_png: Path) -> dict[str, float]:
    """A policy's rollout (the execute stage's ``rollout.json``): height and tilt over time, primitive
    bands and per-primitive uncertainty (mm, spread of K predictive samples). Returns the
    uncertainties."""
    plt = _plt()
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 4.4), sharex=True)
    ax.plot(rollout["t"], rollout["z"], color="k", lw=1.2)
    ax.set_ylabel("tile z (m)")
    ax2.plot(rollout["t"], rollout["tilt_deg"], color="k", lw=1.2)
    ax2.set_ylabel("tilt (deg)")
    ax2.set_xlabel("time (s)")
    _primitive_bands(plt, ax, ax2, rollout)
    _save(plt, fig, out_png)
    return {k: float(v) for k, v in (rollout.get("uncertainty_m") or {}).items()}


def plot_coverage(doc: dict[str, Any], out_png: Path) -> bool:
    """The coverage map (``bench/coverage.py``): success rate per target cell, one panel per tile
    and ceiling height, each cell labelled with its success and predicted P(success) (grey: out of
    reach by the pre-check); then the reliability diagram (the trials grouped by predicted
    P(success): mean predicted against the share that succeeded, with the Brier score) when the
    document has its summary. False when there are no cells."""
    cells = doc.get("cells") or []
    if not cells:
        return False
    plt = _plt()
    xs = sorted({c["location"][0] for c in cells})
    ys = sorted({c["location"][1] for c in cells})
    dx = (xs[-1] - xs[0]) / max(len(xs) - 1, 1) or 0.3
    dy = (ys[-1] - ys[0]) / max(len(ys) - 1, 1) or 0.3
    extent = (xs[0] - dx / 2, xs[-1] + dx / 2, ys[0] - dy / 2, ys[-1] + dy / 2)
    panels = sorted({(c["tile"], c["location"][2]) for c in cells})
    reliability = (doc.get("summary") or {}).get("reliability") or []
    n_ax = len(panels) + (1 if reliability else 0)
    fig, axes = plt.subplots(1, n_ax, figsize=(3.6 * n_ax, 3.2), squeeze=False)
    im = None
    for ax, (tile, z) in zip(axes[0], panels, strict=False):
        mine = [c for c in cells if (c["tile"], c["location"][2]) == (tile, z)]
        grid = np.full((len(ys), len(xs)), np.nan)
        for c in mine:
            if c["reachable"]:
                grid[ys.index(c["location"][1]), xs.index(c["location"][0])] = c["success_rate"]
        ax.set_facecolor("0.8")
        im = ax.imshow(grid, origin="lower", vmin=0, vmax=1, cmap="RdYlGn", extent=extent, aspect="auto")
        for c in mine:
            x, y = c["location"][:2]
            label = (
                f"{100 * c['success_rate']:.0f}%\np {c['predicted_success']:.2f}"
                if c["reachable"]
                else "out of\nreach"
            )
            ax.text(x, y, label, ha="center", va="center", fontsize=7)
        ax.set_title(f"{tile} tile, ceiling {z:.1f} m")
        ax.set_xlabel("x (m)")
        if ax is axes[0][0]:
            ax.set_ylabel("y (m)")
    fig.colorbar(im, ax=axes[0][: len(panels)].tolist(), label="success rate")
    if reliability:
        ax = axes[0][-1]
        pred = [r["mean_predicted"] for r in reliability]
        seen = [r["observed"] for r in reliability]
        n = np.array([r["trials"] for r in reliability], dtype=float)
        ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--")
        ax.plot(pred, seen, color="tab:blue", lw=1)
        ax.scatter(pred, seen, s=20 + 180 * n / n.max(), color="tab:blue", zorder=3)
        for x, y, k in zip(pred, seen, n, strict=True):
            ax.annotate(f"{k:.0f}", (x, y), textcoords="offset points", xytext=(6, -10), fontsize=7)
        brier = (doc.get("summary") or {}).get("brier")
        ax.set_title("reliability" + (f" (Brier {brier:.3f})" if brier is not None else ""))
        ax.set_xlabel("predicted P(success)")
        ax.set_ylabel("observed success (trials)")
        ax.set_xlim(-0.02, 1.02)
        ax.set_ylim(-0.02, 1.02)
    fig.savefig(out_png, dpi=110, bbox_inches="tight")  # (tight_layout does not place a shared colour bar)
    plt.close(fig)
    return True
