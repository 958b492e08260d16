"""Demonstration records: what the lake stores about each demo, and the filters over them.

Layout (see ``docs/contracts.md``):

- ``demos/<sha256>.bag`` a ROS1 bag file; ``demos/<sha256>.mcap`` / ``.db3`` a bare ROS2 storage file;
  ``demos/<sha256>/<files...>`` a ROS2 bag directory (``metadata.yaml`` + sqlite3/mcap files).
  The demo id is :func:`hil.ingest.sha256_of_bag`; raw bags are write-once under it.
- ``demos/<sha256>.json`` the metadata + provenance record (:class:`DemoRecord`), written LAST, so a
  demo is listed only once all its bytes are in place.

Metadata JSON (``schema`` 1; :meth:`DemoRecord.to_json`)::

    {"schema": 1, "demo_id": "<sha256>", "kind": "ros1" | "ros2", "layout": "file" | "dir",
     "source": "<original file or directory name>", "size": <total bytes>,
     "files": [{"key": "demos/<sha256>.bag", "path": "" | "<path inside the bag dir>",
                "size": <bytes>, "sha256": "<hex>"}, ...],
     "site": str | null, "demonstrator": str | null, "tile": "2x2" | "1x1" | null,
     "location": [x, y, z] | null, "n_cells": int | null, "purpose": "demonstration" | ... | null,
     "recorded_at": ISO-8601 | null, "pushed_at": ISO-8601 UTC, "software_version": hil.__version__,
     "task": {the bag's /dtec/task JSON} | null}

Task parameters: ``location`` is the upper-left corner of the task's first grid cell in the world
frame (metres, see :mod:`hil.task`), ``tile`` a tile size name (``"2x2"``, ``"1x1"``). "Similar" demos
have the same tile and a location within ``radius`` metres (Euclidean, world frame).
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import PurePosixPath
from typing import Any

from hil.lake.store import validate_key

log = logging.getLogger(__name__)

DEMO_PREFIX = "demos/"
SCHEMA_VERSION = 1
DEFAULT_RADIUS_M = 0.8  # same default as params ``lake.near_radius_m``
META_KEY = re.compile(r"^demos/([0-9a-f]{64})\.json$")
_DEMO_ID = re.compile(r"^[0-9a-f]{64}$")

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class DemoFile:
    """One stored object of a demo: its key, its path inside the bag (``""`` for a single-file bag)."""

    key: str
    path: str
    size: int
    sha256: str


@dataclass(frozen=True, slots=True)  # slots: a catalog of 150,000 records in memory stays small
class DemoRecord:
    """A demo's metadata + provenance, as stored in ``demos/<demo_id>.json``.

    ``location``: upper-left corner of the first cell, world frame, metres (``None`` for bags without a
    ``/dtec/task``); ``recorded_at`` / ``pushed_at``: ISO-8601 UTC strings; ``size``: total bytes;
    ``purpose``: the task JSON's ``kind`` (``"demonstration"``, ``"calibration"``; ``None`` if absent).
    """

    demo_id: str
    kind: str
    layout: str  # "file" | "dir"
    source: str
    files: tuple[DemoFile, ...]
    size: int
    site: str | None = None
    demonstrator: str | None = None
    tile: str | None = None
    location: Vec3 | None = None
    n_cells: int | None = None
    recorded_at: str | None = None
    software_version: str = ""
    pushed_at: str = ""
    task: dict[str, Any] | None = None
    purpose: str | None = None
    schema: int = SCHEMA_VERSION

    @property
    def meta_key(self) -> str:
        """Key of this record's metadata object."""
        return meta_key(self.demo_id)

    def distance_to(self, location: Sequence[float]) -> float:
        """Euclidean distance (m) from this demo's task location to ``location``; ``inf`` if unknown."""
        if self.location is None:
            return math.inf
        return math.dist(self.location, [float(v) for v in location])

    def to_json(self) -> dict[str, Any]:
        """The JSON object stored in the lake (files as a list of dicts)."""
        d = asdict(self)
        d["files"] = [asdict(f) for f in self.files]
        d["location"] = list(self.location) if self.location is not None else None
        return d

    @classmethod
    def from_json(cls, d: Any, key: str = "<metadata>") -> DemoRecord:
        """Validate and build a record from a parsed metadata object; errors name ``key`` and the field."""
        if not isinstance(d, dict):
            raise ValueError(f"{key}: metadata must be a JSON object, got {type(d).__name__}")
        try:
            demo_id = str(d["demo_id"])
            if not _DEMO_ID.match(demo_id):
                raise ValueError(f"demo_id must be 64 lowercase hex digits, got {demo_id!r}")
            files = tuple(
                DemoFile(
                    key=validate_key(str(f["key"])),
                    path=safe_relpath(str(f["path"])) if f["path"] else "",
                    size=int(f["size"]),
                    sha256=str(f["sha256"]),
                )
                for f in d["files"]
            )
            if not files:
                raise ValueError("files is empty")
            loc = d.get("location")
            location = None if loc is None else (float(loc[0]), float(loc[1]), float(loc[2]))
            layout = str(d["layout"])
            if layout not in ("file", "dir"):
                raise ValueError(f"layout must be 'file' or 'dir', got {layout!r}")
            task = d.get("task")
            return cls(
                demo_id=demo_id,
                kind=str(d["kind"]),
                layout=layout,
                source=str(d.get("source", "")),
                files=files,
                size=int(d["size"]),
                site=_opt_str(d.get("site")),
                demonstrator=_opt_str(d.get("demonstrator")),
                tile=_opt_str(d.get("tile")),
                location=location,
                n_cells=None if d.get("n_cells") is None else int(d["n_cells"]),
                recorded_at=_opt_str(d.get("recorded_at")),
                software_version=str(d.get("software_version", "")),
                pushed_at=str(d.get("pushed_at", "")),
                task=task if isinstance(task, dict) else None,
                purpose=_opt_str(d.get("purpose")),
                schema=int(d.get("schema", SCHEMA_VERSION)),
            )
        except KeyError as e:
            raise ValueError(f"{key}: metadata lacks field {e.args[0]!r}") from None
        except (TypeError, IndexError, ValueError) as e:
            raise ValueError(f"{key}: invalid metadata ({e})") from None


def _opt_str(v: Any) -> str | None:
    return None if v is None else str(v)


def safe_relpath(p: str) -> str:
    """A relative POSIX path that cannot escape its directory (metadata comes from other sites)."""
    pp = PurePosixPath(p)
    if not p or pp.is_absolute() or "\\" in p or any(part in ("", ".", "..") for part in p.split("/")):
        raise ValueError(f"unsafe file path {p!r} in metadata")
    return p


def meta_key(demo_id: str) -> str:
    """``demos/<demo_id>.json``."""
    return f"{DEMO_PREFIX}{demo_id}.json"


@dataclass(frozen=True)
class DemoQuery:
    """Filters over demos: all given fields must match. ``near``: world location (m), ``radius`` in m."""

    tile: str | None = None
    near: Vec3 | None = None
    radius: float | None = None
    site: str | None = None
    demonstrator: str | None = None
    demo_ids: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.near is not None and len(self.near) != 3:
            raise ValueError(f"near must be three numbers (x, y, z), got {self.near!r}")
        if self.radius is not None and not self.radius > 0:
            raise ValueError(f"radius must be > 0 m, got {self.radius!r}")

    def matches(self, rec: DemoRecord) -> bool:
        """Whether ``rec`` passes every given filter (a demo without task info fails tile/near filters)."""
        if self.demo_ids and not any(rec.demo_id.startswith(p) for p in self.demo_ids):
            return False
        if self.tile is not None and rec.tile != self.tile:
            return False
        if self.site is not None and rec.site != self.site:
            return False
        if self.demonstrator is not None and rec.demonstrator != self.demonstrator:
            return False
        if self.near is not None:
            r = self.radius if self.radius is not None else DEFAULT_RADIUS_M
            if not rec.distance_to(self.near) <= r:
                return False
        return True
