"""Model storage shared by every model: safetensors for arrays, JSON for config; never pickle.

A model directory holds ``model.safetensors`` (float32/float64 arrays) + ``model.json`` (its config,
keys sorted). Several models packed into one safetensors file (a policy) keep their arrays apart by
key prefix (:func:`prefixed` / :func:`unprefixed`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

MODEL_FILE = "model.safetensors"
CONFIG_FILE = "model.json"


def save_state(directory: str | Path, tensors: dict[str, np.ndarray], config: dict[str, Any]) -> None:
    """Write ``model.safetensors`` + ``model.json`` into ``directory`` (created if needed)."""
    from safetensors.numpy import save_file

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, str(d / MODEL_FILE))
    (d / CONFIG_FILE).write_text(json.dumps(config, indent=1, sort_keys=True))


def load_state(directory: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read what :func:`save_state` wrote; clear errors naming the missing or bad file."""
    from safetensors.numpy import load_file

    d = Path(directory)
    for name in (MODEL_FILE, CONFIG_FILE):
        if not (d / name).is_file():
            raise FileNotFoundError(f"{d / name}: missing model file")
    try:
        config = json.loads((d / CONFIG_FILE).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{d / CONFIG_FILE}: not valid JSON: {e}") from None
    return load_file(str(d / MODEL_FILE)), config


def prefixed(tensors: dict[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    """``{"w": a}`` -> ``{"<prefix>.w": a}`` (to pack several models into one safetensors file)."""
    return {f"{prefix}.{k}": v for k, v in tensors.items()}


def unprefixed(tensors: dict[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    """Inverse of :func:`prefixed`: the entries under ``prefix.``, prefix stripped."""
    p = prefix + "."
    return {k[len(p) :]: v for k, v in tensors.items() if k.startswith(p)}
