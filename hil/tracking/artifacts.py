"""Artifacts that move with the project: the ``hil-project:`` artifact store.

MLflow writes an experiment's artifact location into its store as an absolute URI when the
experiment is made (``file:///<clone>/mlartifacts``), so a project directory that is moved or
copied keeps its runs but loses their artifacts. The embedded store is a sqlite file in the project;
its experiments get the location ``hil-project:/mlartifacts`` instead, and this artifact repository
(registered with MLflow under the entry point ``mlflow.artifact_repository``) resolves it against the
directory of the sqlite database it is asked about, or else the project root (``$HIL_ROOT`` or the
current directory: where ``mlflow ui --backend-store-uri sqlite:///mlflow.db`` is started). The files
stay plain local files under ``<project>/mlartifacts/``; only their address is relative.

A tracking server (``MLFLOW_TRACKING_URI=http://...``) keeps its own artifact store and is not
affected. Experiments made before this store existed keep their absolute ``file://`` locations.
"""

from __future__ import annotations

from pathlib import Path
from urllib.parse import urlparse

from mlflow.store.artifact.local_artifact_repo import LocalArtifactRepository

from hil import paths

SCHEME = "hil-project"
ARTIFACT_DIR = "mlartifacts"
SQLITE_PREFIX = "sqlite:///"


def _sqlite_dir(tracking_uri: str | None) -> Path | None:
    if tracking_uri and tracking_uri.startswith(SQLITE_PREFIX):
        return Path(tracking_uri[len(SQLITE_PREFIX) :]).resolve().parent
    return None


def artifact_location(tracking_uri: str) -> str | None:
    """The artifact location for a new experiment in the store at ``tracking_uri``.

    ``hil-project:/mlartifacts`` for a sqlite store in the project root (the embedded default);
    ``<db dir>/mlartifacts`` as an absolute file URI for a sqlite store elsewhere (it does not move
    with the project); ``None`` (the server's own choice) for any other store.
    """
    db_dir = _sqlite_dir(tracking_uri)
    if db_dir is None:
        return None
    if db_dir == paths.root():
        return f"{SCHEME}:/{ARTIFACT_DIR}"
    return (db_dir / ARTIFACT_DIR).as_uri()


def local_path(artifact_uri: str, tracking_uri: str | None = None) -> Path:
    """Where ``hil-project:/<path>`` is on disk: ``<path>`` under the sqlite database's directory
    (from ``tracking_uri``) or the project root."""
    parsed = urlparse(artifact_uri)
    if parsed.scheme != SCHEME:
        raise ValueError(f"not a {SCHEME}: artifact URI: {artifact_uri!r}")
    base = _sqlite_dir(tracking_uri) or paths.root()
    rel = Path(parsed.path.lstrip("/"))
    if rel.is_absolute() or ".." in rel.parts:
        raise ValueError(f"{SCHEME}: artifact URI must stay inside the project: {artifact_uri!r}")
    return base / rel


class ProjectArtifactRepository(LocalArtifactRepository):
    """MLflow's local artifact repository at a ``hil-project:`` URI resolved by :func:`local_path`."""

    def __init__(
        self, artifact_uri: str, tracking_uri: str | None = None, registry_uri: str | None = None
    ) -> None:
        super().__init__(local_path(artifact_uri, tracking_uri).as_uri(), tracking_uri, registry_uri)
