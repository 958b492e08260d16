"""Process environment every entry point sets: telemetry off, no cloud metadata probes, tool state
kept with the project. Used by the ``hil`` CLI, the flows (also when started from the Prefect UI) and
DVC stages (which run ``hil``)."""

from __future__ import annotations

import os
import re
from pathlib import Path

ENV_DEFAULTS = {
    "DVC_NO_ANALYTICS": "1",
    "DO_NOT_TRACK": "true",
    "MLFLOW_DISABLE_TELEMETRY": "true",
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "AWS_EC2_METADATA_DISABLED": "true",
    # The temporary Prefect server can take longer than Prefect's 20 s default on a busy 2-core machine.
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "90",
}


def setup_environment() -> None:
    """Set :data:`ENV_DEFAULTS` (where unset) and keep Prefect's state in ``./.prefect``."""
    for k, v in ENV_DEFAULTS.items():
        os.environ.setdefault(k, v)
    os.environ.setdefault("PREFECT_HOME", str(Path.cwd() / ".prefect"))


def debug() -> bool:
    """Whether ``--debug`` / ``HIL_DEBUG=1`` asks for tracebacks of expected errors."""
    return os.environ.get("HIL_DEBUG", "").strip().lower() in ("1", "true", "yes", "on")


_USERINFO = re.compile(r"([A-Za-z][A-Za-z0-9+.-]*://)[^/\s@:]*:[^/\s@]*@")


def redact(text: str) -> str:
    """``text`` with the password of every ``scheme://user:password@host`` URL replaced by ``***``
    (endpoint and tracking URLs may carry credentials; error messages repeat URLs)."""
    return _USERINFO.sub(r"\1***@", text)
