"""The rollout a report shows: the execute stage's ``rollout.json`` of a dataset's policy at the task
it executed (see :func:`hil.robot.execute.write_rollout`). The report reads files; it runs no model.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hil.report.inputs import read_json


def read_rollout(evals: Path, name: str, by_location: dict[str, Any]) -> tuple[dict[str, Any], str] | None:
    """``name``'s rollout at its ``original`` location's evaluation if it has one, else at its first:
    ``(rollout.json's content, location key)``, or None when no evaluation wrote one."""
    for where in sorted(by_location, key=lambda k: (k != "original", k)):
        doc = read_json(evals / name / where / "rollout.json")
        if isinstance(doc, dict) and {"t", "z", "tilt_deg", "primitive"} <= set(doc):
            return doc, where
    return None
