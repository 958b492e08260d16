"""Where the report reads from, and the readers of those stage outputs.

Every reader returns None (or an empty list) for an input whose stage has not run, so a section can
say so instead of failing.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil import paths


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
    # The coverage map, when bench/coverage.py --into-project has written one (no stage makes it).
    coverage: Path = field(default_factory=lambda: paths.metrics_dir() / "coverage.json")


def read_json(path: Path) -> Any | None:
    """The JSON document at ``path``, or None when there is no such file."""
    return json.loads(path.read_text()) if path.is_file() else None


def read_calibrations(path: Path) -> list[dict[str, Any]]:
    """The calibration artifacts at ``path``: every ``*.json`` of a directory (one per site), or one file."""
    files = sorted(path.glob("*.json")) if path.is_dir() else [path]
    return [c for c in (read_json(f) for f in files) if isinstance(c, dict)]
