"""The headline figures of the pipeline, numbers only: what ``dvc exp show`` lists.

Each stage's full record (``data/metrics/calibration.json``, ``train.json``, ``execution.json``:
ids, lake keys, paths, methods beside the numbers) is one of its outputs; its headline file under
``data/metrics/headline/`` is its DVC metrics file and holds only the figures experiments are
compared by, so ``dvc exp show --only-changed`` leads with them (in stage order):

- ``calibration.json``: per site, the calibration error and its held-out error (mm);
- ``train.json``: per dataset, the held-out and training error (mm), the sequencer's accuracy;
- ``execution.json``: per dataset and location, the Table-3 success rate and the first-sample
  success rate (no redraw of the latent sample).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hil import paths
from hil.io import atomic_write_text


def headline_path(stage: str, metrics_dir: Path | None = None) -> Path:
    """``data/metrics/headline/<stage>.json`` (``metrics_dir``: another metrics directory)."""
    return (
        (Path(metrics_dir) if metrics_dir is not None else paths.metrics_dir()) / "headline" / f"{stage}.json"
    )


def calibration_headline(results: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """Per site: ``error_mm`` and ``heldout_error_mm`` of its calibration."""
    return {
        site: _numbers(
            {"error_mm": r.get("mean_error_mm"), "heldout_error_mm": r.get("heldout_mean_error_mm")}
        )
        for site, r in sorted(results.items())
    }


def train_headline(metrics: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """Per dataset (entries of ``train.json``): held-out and training error (mm), GRU accuracy, and
    the skill's sampled held-out scores without the strategy (minADE@6 in mm, NLL, 90 % coverage)."""
    out = {}
    for name, m in sorted(metrics.items()):
        reactive, sequential = m.get("reactive", {}), m.get("sequential", {})
        sampled = (m.get("sampled") or {}).get("vae", {})
        out[name] = _numbers(
            {
                "heldout_error_mm": _mm(reactive.get("heldout_rmse_m")),
                "train_error_mm": _mm(reactive.get("train_rmse_m")),
                "sequencer_accuracy": sequential.get("accuracy"),
                "heldout_min_ade6_mm": _mm(sampled.get("min_ade_m")),
                "heldout_nll": sampled.get("nll"),
                "heldout_coverage90": sampled.get("coverage90"),
            }
        )
    return out


def execution_headline(table3: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> dict[str, Any]:
    """Per dataset and location: ``success`` and ``first_sample_success`` (rates, 0-1)."""
    return {
        name: {
            where: _numbers(
                {
                    "success": cell.get("success_rate"),
                    "first_sample_success": cell.get("first_sample_success_rate"),
                }
            )
            for where, cell in cells.items()
        }
        for name, cells in sorted(table3.items())
    }


def write_headline(path: Path, doc: Mapping[str, Any]) -> Path:
    """Write a headline file atomically (sorted keys: the same figures give the same bytes)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(Path(path), json.dumps(doc, indent=1, sort_keys=True))
    return Path(path)


def _mm(v: Any) -> float | None:
    return None if v is None else round(1000.0 * float(v), 4)


def _numbers(d: Mapping[str, Any]) -> dict[str, float]:
    """The entries of ``d`` that are numbers (a figure a run could not measure is left out)."""
    return {k: float(v) for k, v in d.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
