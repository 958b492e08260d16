"""The report's tables beside the paper's numbers (:mod:`hil.paper`), and their cell formatting.

Each table is a ``*_header()`` (column names) and a ``*_rows(...)`` (one list of cells per row) built
from a stage's metrics document; :func:`html_table` renders the pair. Metrics are in metres and
fractions; the cells show millimetres (:func:`fmt_mm`) and percentages (:func:`fmt_pct`), ``-`` where
a value is missing.
"""

from __future__ import annotations

import html
from typing import Any

from hil.paper import PAPER_CALIBRATION_ERROR_M, PAPER_TABLE2


def fmt_mm(v: Any, digits: int = 3) -> str:
    """Metres ``v`` as millimetres with ``digits`` decimals, or ``-`` for None."""
    return "-" if v is None else f"{1000 * float(v):.{digits}f}"


def fmt_pct(v: Any) -> str:
    """Fraction ``v`` as a whole percentage, or ``-`` for None."""
    return "-" if v is None else f"{100 * float(v):.0f}%"


def html_table(header: list[str], rows: list[list[Any]]) -> str:
    """An HTML table of ``header`` and ``rows``, every cell escaped."""
    th = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def calibration_header() -> list[str]:
    return [
        "method",
        "mean error (mm)",
        "RMS (mm)",
        "max (mm)",
        "leave-one-location-out (mm)",
        "readings used",
        "rejected",
    ]


def calibration_rows(cal: dict[str, Any]) -> list[list[Any]]:
    """Rows (paper Table 1) for one site's calibration artifact: our fit, the paper's procedure on
    the same readings, and the paper as published."""
    pt = (cal.get("comparison") or {}).get("paper_table1", {})
    return [
        [
            cal.get("method"),
            fmt_mm(cal.get("mean_error_m")),
            fmt_mm(cal.get("rms_error_m")),
            fmt_mm(cal.get("max_error_m")),
            fmt_mm(cal.get("heldout_mean_error_m")),
            cal.get("n_used"),
            cal.get("n_rejected"),
        ],
        [
            "paper's procedure, same readings",
            fmt_mm(pt.get("mean_error_m")),
            fmt_mm(pt.get("rms_error_m")),
            fmt_mm(pt.get("max_error_m")),
            fmt_mm(pt.get("heldout_mean_error_m")),
            pt.get("n_used", "-"),
            "-",
        ],
        ["paper, as published", fmt_mm(PAPER_CALIBRATION_ERROR_M), "-", "-", "-", 728, "-"],
    ]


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
                fmt_mm(r.get("train_rmse_m")),
                fmt_mm(r.get("train_rmse_epoch_mean_m")),
                "-"
                if r.get("train_rmse_epoch_var_m2") is None
                else f"{1e6 * r['train_rmse_epoch_var_m2']:.4f}",
                fmt_mm(r.get("heldout_rmse_m")),
                fmt_mm(r.get("nearest_demo_rmse_m")),
                "-" if r.get("train_time_s") is None else f"{r['train_time_s']:.2f}",
                paper.get("error_mean", "-"),
                paper.get("error_var", "-"),
                paper.get("time_mean", "-"),
            ]
        )
    return rows


def comparison_header(train: dict[str, Any]) -> list[str]:
    """Columns of :func:`comparison_rows`: the baselines are those of the first dataset in ``train``."""
    first = next(iter(train.values()))
    return [
        "dataset",
        "VAE",
        *sorted(first.get("baselines", {})),
        "GRU next-primitive",
        "HMM next-primitive",
        "GRU before an unseen step",
        "sequencer pool",
    ]


def comparison_rows(train: dict[str, Any]) -> list[list[Any]]:
    """Held-out RMSE (mm) per model and dataset, plus the sequencer accuracies."""
    rows = []
    for name in sorted(train):
        m = train[name]
        row = [name, fmt_mm(m.get("reactive", {}).get("heldout_rmse_m"))]
        for b in sorted(m.get("baselines", {})):
            row.append(f"{b}: {fmt_mm(m['baselines'][b].get('heldout_rmse_m'))}")
        s = m.get("sequential", {})
        row.append(fmt_pct(s.get("accuracy")))
        row.append(fmt_pct(s.get("hmm_accuracy")))
        # Up to the first held-out step that no training demo took (no sequencer can know it).
        unseen = s.get("unseen_positions")
        row.append(
            "-" if unseen is None else f"{fmt_pct(s.get('accuracy_seen'))} ({unseen:.0f} positions after)"
        )
        # Demos of the train.sequencer_pool datasets the sequencers learned from besides their own.
        extra = s.get("pool_demos")
        others = sorted(set(s.get("pool", {})) - {name})
        row.append("-" if not extra else f"+{extra:.0f} demos ({', '.join(others)})")
        rows.append(row)
    return rows


def sampled_header() -> list[str]:
    """Columns of :func:`sampled_rows`."""
    return [
        "dataset",
        "model",
        "held-out segments",
        "NLL (nats/position)",
        "minADE@6 (mm)",
        "minFDE@6 (mm)",
        "most likely strategy RMSE (mm)",
        "90% interval coverage",
    ]


def sampled_rows(train: dict[str, Any]) -> list[list[Any]]:
    """Per dataset and model kind: the held-out scores on its own samples, no strategy given."""
    rows = []
    for name in sorted(train):
        for kind, v in (train[name].get("sampled") or {}).items():
            rows.append(
                [
                    name,
                    kind,
                    v.get("segments", "-"),
                    "-" if v.get("nll") is None else f"{v['nll']:.1f}",
                    fmt_mm(v.get("min_ade_m"), 1),
                    fmt_mm(v.get("min_fde_m"), 1),
                    fmt_mm(v.get("mode_rmse_m"), 1),
                    fmt_pct(v.get("coverage90")),
                ]
            )
    return rows


def primitive_header() -> list[str]:
    return [
        "dataset",
        "primitive",
        "train RMSE",
        "held-out RMSE",
        "nearest-demo RMSE",
        "sample spread",
        "demos' spread",
        "samples within the grid limit",
    ]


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
                    fmt_mm(r.get("train_rmse_m")),
                    fmt_mm(r.get("heldout_rmse_m")),
                    fmt_mm(r.get("nearest_demo_rmse_m")),
                    fmt_mm(r.get("sample_spread_m")),
                    fmt_mm(r.get("demo_spread_m")),
                    fmt_pct(r.get("feasible_fraction")),
                ]
            )
    return rows


def table3_header() -> list[str]:
    return [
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
        "first-sample success",
        "predicted P(success) (first sample)",
    ]


def _failures_cell(r: dict[str, Any]) -> str:
    """The failure reasons that occurred, with their counts, or ``none``."""
    return ", ".join(f"{k}: {v}" for k, v in sorted((r.get("failures") or {}).items()) if v) or "none"


def _strategy_cell(r: dict[str, Any]) -> str:
    """The demonstrated strategy executed, its number of demos, and how many strategies there are."""
    if r.get("strategy") is None:
        return "-"
    ways = r.get("strategies") or []
    return f"{r['strategy']} ({ways[r['strategy']]} demos) of {len(ways)}"


def table3_rows(execution: dict[str, Any]) -> list[list[Any]]:
    """Rows: dataset, location, success (CI), trials, failures, placement error, paper."""
    rows = []
    for name in sorted(execution):
        for loc, r in execution[name].items():
            lo, hi = r.get("ci95", [None, None])
            pe = r.get("placement_error_m") or {}
            rows.append(
                [
                    name,
                    loc,
                    fmt_pct(r.get("success_rate")),
                    f"[{fmt_pct(lo)}, {fmt_pct(hi)}]",
                    r.get("trials", "-"),
                    _failures_cell(r),
                    fmt_mm(pe.get("median"), 2),
                    fmt_mm(pe.get("max"), 2),
                    fmt_pct(r.get("paper_success_rate"))
                    + (f" of {r.get('paper_trials')}" if r.get("paper_trials") else ""),
                    _strategy_cell(r),
                    # Trials whose first latent sample the robot rejected (kinematic checks) and redrew.
                    r.get("redrawn", "-"),
                    fmt_pct(r.get("first_sample_success_rate")),
                    # Before anything moved: the policy's samples through the robot's checks.
                    "-"
                    if r.get("predicted_success") is None
                    else f"{fmt_pct(r['predicted_success'])} ({fmt_pct(r.get('predicted_first_sample'))})",
                ]
            )
    return rows
