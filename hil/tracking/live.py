"""What a fit logs through from any process (:class:`LiveRun`, :class:`EpochLogger`), and what
ties a run to its code, DVC experiment and dataset (:func:`run_facts`, :func:`log_dataset_input`)."""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil import paths
from hil.tracking.client import git_commit, log_metric_batches

log = logging.getLogger(__name__)

LIVE_EVERY_S = 1.0  # seconds between a fit's live metric writes


@dataclass(frozen=True)
class LiveRun:
    """A run a fit logs to while it trains, from whichever process runs the fit: a worker is handed
    this (tracking URI and run id) and logs through its own client. ``names``: ``(key in the fit's
    epoch logs, metric name)`` pairs; what the epochs logged is written once ``every_s`` seconds
    have passed since the last write, and at the end (a handful of writes per fit, whatever its
    number of epochs)."""

    uri: str
    run_id: str
    names: tuple[tuple[str, str], ...] = ()
    every_s: float = LIVE_EVERY_S

    def logger(self) -> EpochLogger:
        return EpochLogger(self)


_CLIENTS: dict[str, Any] = {}  # one MLflow client per tracking URI and process (a worker runs many fits)


def _client(uri: str) -> Any:
    if uri not in _CLIENTS:
        from mlflow.tracking import MlflowClient

        _CLIENTS[uri] = MlflowClient(uri)
    return _CLIENTS[uri]


class EpochLogger:
    """The ``on_epoch`` hook of a fit logging to a :class:`LiveRun`. Tracking never stops a fit: a
    failed write is logged once and later ones are skipped."""

    def __init__(self, live: LiveRun) -> None:
        self.live = live
        self.pending: list[tuple[str, float, int, int]] = []
        self._broken = False
        self._last = time.monotonic()

    def __call__(self, epoch: int, logs: Mapping[str, float]) -> None:
        now = int(time.time() * 1000)
        for key, name in self.live.names:
            if key in logs:
                self.pending.append((name, float(logs[key]), now, int(epoch)))
        if time.monotonic() - self._last >= self.live.every_s:
            self.flush()

    def flush(self) -> None:
        """Write what is pending (the fit calls it once more when it ends)."""
        self._last = time.monotonic()
        if not self.pending or self._broken:
            self.pending = []
            return
        try:
            from mlflow.entities import Metric

            log_metric_batches(_client(self.live.uri), self.live.run_id, [Metric(*p) for p in self.pending])
        except Exception as e:  # tracking must not fail training
            self._broken = True
            log.warning("live metrics of MLflow run %s stopped: %s", self.live.run_id, e)
        self.pending = []


def run_facts(root: Path | None = None) -> dict[str, str]:
    """Tags that tie a run to its code and pipeline state: ``git_commit``, ``dvc_lock_sha256`` and,
    under ``dvc exp run``, the experiment (:func:`dvc_tags`)."""
    root = root or paths.root()
    lock = root / "dvc.lock"
    facts = {"git_commit": git_commit(root)}
    if lock.is_file():
        from hil.io import sha256_file

        facts["dvc_lock_sha256"] = sha256_file(lock)
    return {**facts, **dvc_tags()}


def dvc_tags() -> dict[str, str]:
    """The DVC experiment a run belongs to, from the variables ``dvc exp run`` sets for its stages
    (``DVC_EXP_NAME``, ``DVC_EXP_BASELINE_REV``); empty outside an experiment."""
    import os

    out = {}
    for var, tag in (("DVC_EXP_NAME", "dvc.exp_name"), ("DVC_EXP_BASELINE_REV", "dvc.exp_baseline_rev")):
        if os.environ.get(var):
            out[tag] = os.environ[var]
    return out


DIGEST_CHARS = 16  # of a dataset's content hash, as its MLflow digest (the store keeps at most 36)


def log_dataset_input(
    client: Any, run_id: str, name: str, dataset_dir: Path, source: str | None, context: str
) -> None:
    """Log dataset ``name`` (its ``manifest.json`` in ``dataset_dir``) as an input of the run: digest
    = the first :data:`DIGEST_CHARS` of its content hash, source = where it was assembled from,
    profile = its counts, context tag ``training`` / ``evaluation``."""
    import json

    from mlflow.entities import Dataset, DatasetInput, InputTag

    try:
        manifest = json.loads((Path(dataset_dir) / "manifest.json").read_text())
    except (OSError, ValueError):
        log.warning("%s: no readable manifest.json; the run has no dataset input", dataset_dir)
        return
    counts = manifest.get("counts", {})
    ds = Dataset(
        name=name,
        digest=str(manifest.get("content_hash", ""))[:DIGEST_CHARS],
        source_type="hil-lake",
        source=json.dumps({"lake": source, "dataset": str(dataset_dir)}),
        profile=json.dumps({k: counts[k] for k in ("admitted", "segments") if k in counts}),
    )
    client.log_inputs(run_id, datasets=[DatasetInput(ds, [InputTag("mlflow.data.context", context)])])
