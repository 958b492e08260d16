"""Glue shared by the flows: params loading and the project's environment defaults."""

from __future__ import annotations

from hil.cli._common import setup_environment
from hil.config import Params, load_params


def params_for(params_path: str | None, overrides: list[str] | None) -> Params:
    """Validated params for a flow run (a flow takes primitive parameters only, so the UI can set them)."""
    setup_environment()
    return load_params(params_path, overrides)
