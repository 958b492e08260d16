"""The task workflow of the paper's Fig. 2, as library functions the ``task`` flow composes.

A robot identifies a task (cell location + tile) -> asks the lake for related demonstrations ->
if there are not enough, requests new ones from a training environment (on the embedded default the
simulated one records and pushes them; the request and who answered it are stored in the lake under
``requests/``) -> assembles a federated dataset for this task from every demonstration near it
(any tile size: heterogeneous but related) -> trains, unless the lake already holds knowledge learned
from exactly this dataset (same content hash) with the same ``train`` params and model code, which is then reused
-> executes -> reports -> pushes the knowledge back to the lake.

Everything for one task lives under ``data/tasks/<name>/`` so it never overwrites the pipeline's
own stage outputs.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from hil import __version__, paths
from hil.config import DemoSet, DemosParams, Params

REQUEST_SITE = "dtec-sim"
REQUEST_DEMONSTRATOR = "sim-worker"


def task_name(location: tuple[float, float, float], tile: str) -> str:
    """A stable, readable name for a task, location in mm: ``task-2x2-3500-1500-2000``.

    No dots: the name is a key in ``--set assemble.datasets.<name>=...`` overrides.
    """
    return f"task-{tile}-" + "-".join(f"{round(1000 * v):d}" for v in location)


def task_dir(name: str) -> Path:
    return paths.data_dir() / "tasks" / name


def task_params(params: Params, name: str, location: tuple[float, float, float], tile: str) -> Params:
    """``params`` for one task's run: its dataset ``name`` declared (every demo of the lake within
    ``lake.near_radius_m`` of the task, any tile, moved to the task's cell) and trained alone, its
    sequencer learning from that dataset's own demos (the project's datasets are not assembled in
    the task's directory)."""
    from hil.config import DatasetSpec

    spec = DatasetSpec(near=location, radius_m=params.lake.near_radius_m, target=location, target_tile=tile)
    assemble = params.assemble.model_copy(update={"datasets": {**params.assemble.datasets, name: spec}})
    train = params.train.model_copy(update={"sequencer_pool": [], "datasets": [name]})
    return params.model_copy(update={"assemble": assemble, "train": train})


@dataclass(frozen=True)
class Request:
    """A request for new demonstrations, and who answered it."""

    request_id: str
    task: dict[str, Any]
    count: int
    answered_by: dict[str, str]
    bags: list[str]
    requested_at: str

    def to_json(self) -> dict[str, Any]:
        return {
            "request_id": self.request_id,
            "task": self.task,
            "count": self.count,
            "answered_by": self.answered_by,
            "bags": self.bags,
            "requested_at": self.requested_at,
            "software_version": __version__,
        }


def record_request(
    demos: DemosParams, location: tuple[float, float, float], tile: str, count: int, have: int, out_dir: Path
) -> Request:
    """Record ``count`` new demonstrations of the task with the simulated training environment.

    The seed depends on the task and on how many related demos the lake already had, so a later
    request for the same task records different demonstrations (new content, new lake objects).
    """
    from hil.capture.record import record_set

    key = json.dumps({"location": location, "tile": tile, "have": have}, sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()
    seed = int(digest[:8], 16)
    s = DemoSet(
        name=f"request-{digest[:10]}",
        location=location,
        tile=tile,
        count=count,
        seed=seed,
        site=REQUEST_SITE,
        demonstrator=REQUEST_DEMONSTRATOR,
    )
    bags = record_set(demos, s, out_dir / s.name)
    return Request(
        request_id=digest[:16],
        task={"location": list(location), "tile": tile},
        count=count,
        answered_by={
            "environment": "simulated training environment (hil.capture)",
            "site": s.site,
            "demonstrator": s.demonstrator,
        },
        bags=[str(b) for b in bags],
        requested_at=datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z"),
    )


def find_knowledge(store: Any, content_hash: str, params_hash: str, code_hash: str) -> str | None:
    """The lake's ``knowledge/<model_id>`` learned from a dataset with ``content_hash`` with the same
    ``train`` params (``hil.train.train_params_hash``) by the same model code
    (``hil.train.model_code_hash``), if any: after a change of the training params (``--set
    train.epochs=...``) or of the model code a task is trained again, not served the old knowledge.
    Only complete knowledge counts (its manifest written, :func:`hil.lake.knowledge.stored_models`)."""
    from hil.lake import get_json
    from hil.lake.knowledge import stored_models
    from hil.lake.store import ObjectNotFound

    for model_id in stored_models(store):
        try:
            metrics = get_json(store, f"knowledge/{model_id}/metrics.json")
        except (ObjectNotFound, ValueError):
            continue  # damaged knowledge is found by `hil lake check --deep`, never reused
        if (
            isinstance(metrics, dict)
            and metrics.get("content_hash") == content_hash
            and metrics.get("train_params_hash") == params_hash
            and metrics.get("model_code_hash") == code_hash
        ):
            return model_id
    return None


def reuse_knowledge(store: Any, model_id: str, out_dir: Path) -> Path:
    """Download ``knowledge/<model_id>/`` into ``out_dir`` and verify it loads (manifest checked)."""
    from hil.skills.policy import HILPolicy

    HILPolicy.pull(store, model_id, out_dir)
    return out_dir
