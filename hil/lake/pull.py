"""Pulling demonstrations from the lake: every file verified against its recorded sha256.

Only raw bag bytes and JSON are read: nothing is unpickled or executed. A mismatch leaves nothing of
that demo behind; verified demos are kept even when others fail (:class:`PullError` lists those).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from collections.abc import Sequence
from pathlib import Path, PurePosixPath

from hil.io import sha256_file
from hil.lake.catalog import all_demos, query_demos
from hil.lake.records import DemoFile, DemoQuery, DemoRecord
from hil.lake.store import TMP_PREFIX, LakeError, LakeIntegrityError, ObjectStore


def _pull_file(store: ObjectStore, f: DemoFile, dest: Path, tmp: Path) -> None:
    """Download ``f`` to ``tmp``, verify size + sha256, then move it to ``dest``; never leaves bad bytes."""
    try:
        store.get_file(f.key, tmp)
        got = sha256_file(tmp)
        if got != f.sha256:
            raise LakeIntegrityError(
                f"{store.url}: object {f.key!r} is corrupt: sha256 {got[:16]}... != {f.sha256[:16]}... "
                f"recorded in its metadata; refusing it"
            )
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp, dest)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def _already_good(dest: Path, files: Sequence[DemoFile], layout: str) -> bool:
    if layout == "file":
        return dest.is_file() and sha256_file(dest) == files[0].sha256
    return dest.is_dir() and all(
        (dest / f.path).is_file() and sha256_file(dest / f.path) == f.sha256 for f in files
    )


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def pull_demo(store: ObjectStore, rec: DemoRecord, out_dir: Path) -> Path:
    """Fetch one demo into ``out_dir`` (``<id>.bag`` / ``<id>/``) plus ``<id>.json``; returns the bag path.

    Every file is checked against the sha256 in the metadata; a mismatch raises
    :class:`LakeIntegrityError` naming the key and leaves nothing of that demo in ``out_dir``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if rec.layout == "file":
        dest = out_dir / PurePosixPath(rec.files[0].key).name
        if not _already_good(dest, rec.files, rec.layout):
            _remove(dest)  # a stale or damaged local copy must not survive a failed download
            _pull_file(store, rec.files[0], dest, out_dir / f"{TMP_PREFIX}{uuid.uuid4().hex}")
    else:
        dest = out_dir / rec.demo_id
        if not _already_good(dest, rec.files, rec.layout):
            _remove(dest)
            stage = out_dir / f"{TMP_PREFIX}{uuid.uuid4().hex}"
            try:
                for f in rec.files:
                    _pull_file(store, f, stage / f.path, stage / f"{TMP_PREFIX}{uuid.uuid4().hex}")
                os.replace(stage, dest)
            finally:
                shutil.rmtree(stage, ignore_errors=True)
    meta_tmp = out_dir / f"{TMP_PREFIX}{uuid.uuid4().hex}"
    meta_tmp.write_text(json.dumps(rec.to_json(), indent=1, sort_keys=True))
    os.replace(meta_tmp, out_dir / f"{rec.demo_id}.json")
    return dest


class PullError(LakeError, ValueError):
    """Some demos could not be pulled; ``pulled`` holds the paths that were, ``errors`` the reasons."""

    def __init__(self, message: str, pulled: list[Path], errors: list[str]) -> None:
        super().__init__(message)
        self.pulled = pulled
        self.errors = errors


def pull(
    store: ObjectStore, out_dir: str | Path, filters: DemoQuery | None = None, workers: int = 8
) -> list[Path]:
    """Download every demo matching ``filters`` into ``out_dir``; returns the bag paths (files or dirs).

    Verified demos are kept even when others fail; then :class:`PullError` (a ``ValueError``) lists the
    corrupt or missing keys. Only raw bag bytes and JSON are read: nothing is unpickled or executed.
    """
    recs = query_demos(all_demos(store, workers=workers), filters or DemoQuery())
    pulled: list[Path] = []
    errors: list[str] = []
    for rec in recs:
        try:
            pulled.append(pull_demo(store, rec, Path(out_dir)))
        except (LakeError, OSError) as e:
            errors.append(str(e))
    if errors:
        raise PullError(
            f"{len(errors)} of {len(recs)} demos not pulled: " + "; ".join(errors), pulled, errors
        )
    return pulled
