"""Every default path in one place. Relative paths are resolved against the project root.

The project root is the working directory (where ``params.yaml`` lives) unless ``HIL_ROOT`` says
otherwise, so ``hil`` commands behave the same from the CLI, DVC and Prefect.
"""

from __future__ import annotations

import os
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
ROBOTS_DIR = PACKAGE_DIR / "robots"


def root() -> Path:
    """The project root: ``$HIL_ROOT`` or the current directory."""
    return Path(os.environ.get("HIL_ROOT", os.getcwd())).resolve()


def params_file() -> Path:
    return root() / "params.yaml"


def data_dir() -> Path:
    return root() / "data"


def lake_dir() -> Path:
    """Embedded default lake: a directory (``file://``) store."""
    return data_dir() / "lake"


def incoming_dir() -> Path:
    """Where simulated demonstrations are recorded before they are pushed to the lake."""
    return data_dir() / "incoming"


def ingested_dir() -> Path:
    return data_dir() / "ingested"


def calibration_dir() -> Path:
    return data_dir() / "calibration"


def datasets_dir() -> Path:
    return data_dir() / "datasets"


def models_dir() -> Path:
    return data_dir() / "models"


def eval_dir() -> Path:
    return data_dir() / "eval"


def metrics_dir() -> Path:
    return data_dir() / "metrics"


def plots_dir() -> Path:
    return data_dir() / "plots"


def reports_dir() -> Path:
    return root() / "reports"


def mlflow_uri() -> str:
    """MLflow tracking URI: ``$MLFLOW_TRACKING_URI`` or a sqlite store at the project root."""
    return os.environ.get("MLFLOW_TRACKING_URI", f"sqlite:///{root() / 'mlflow.db'}")


def kr120_urdf() -> Path:
    """The KUKA KR120 R2500 PRO URDF shipped with the package."""
    return ROBOTS_DIR / "kuka_kr120" / "kr120r2500pro.urdf"
