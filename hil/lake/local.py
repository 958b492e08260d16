"""A directory as a lake object store (:class:`LocalStore`): the embedded default ``data/lake``.

A lake URL ``file:///abs/dir`` or a plain path opens one (:func:`hil.lake.store.open_store`). Keys
map to files below the root (:func:`hil.lake.store.validate_key`). A write goes to a temporary file
in the target directory and is then hard-linked into place, which is atomic and fails if the key
exists (``os.replace`` would silently overwrite). No retries: a local error is not transient.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path

from hil.io import sha256_file
from hil.lake.store import TMP_PREFIX, ObjectInfo, ObjectNotFound, Verdict, validate_key


class LocalStore:
    """A directory as an object store; keys map to files below ``root``."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()

    def __repr__(self) -> str:
        return f"LocalStore({str(self.root)!r})"

    @property
    def url(self) -> str:
        return self.root.as_uri()

    def _path(self, key: str) -> Path:
        return self.root.joinpath(*validate_key(key).split("/"))

    def _write_once(self, key: str, fill: Callable[[Path], None]) -> bool:
        """Write through a temp file in the target directory, then link it into place atomically."""
        target = self._path(key)
        if target.exists():
            return False
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.parent / f"{TMP_PREFIX}{uuid.uuid4().hex}"
        try:
            fill(tmp)
            try:
                os.link(tmp, target)  # atomic, and refuses to overwrite: the write-once guarantee
            except FileExistsError:
                return False
            except OSError:
                # Filesystems without hard links: check-then-replace. Only a racing writer of the same
                # key can interleave; bag keys are content hashes, so it writes identical bytes.
                if target.exists():
                    return False
                os.replace(tmp, target)
            return True
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()

    def put_bytes(self, key: str, data: bytes) -> bool:
        def fill(tmp: Path) -> None:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())

        return self._write_once(key, fill)

    def put_file(self, key: str, path: Path) -> bool:
        src = Path(path)
        if not src.is_file():
            raise FileNotFoundError(f"{src}: not a file, cannot store it as {key!r}")

        def fill(tmp: Path) -> None:
            # fsync before the link: metadata is written after the bag, so the bag must be durable first.
            with open(src, "rb") as fin, open(tmp, "wb") as fout:
                shutil.copyfileobj(fin, fout, 1 << 20)
                fout.flush()
                os.fsync(fout.fileno())

        return self._write_once(key, fill)

    def get_bytes(self, key: str) -> bytes:
        p = self._path(key)
        try:
            return p.read_bytes()
        except (FileNotFoundError, IsADirectoryError):
            raise ObjectNotFound(f"{self.url}: no object {key!r}") from None

    def get_file(self, key: str, dest: Path) -> Path:
        p = self._path(key)
        if not p.is_file():
            raise ObjectNotFound(f"{self.url}: no object {key!r}")
        dest = Path(dest)
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(p, dest)
        return dest

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def list(self, prefix: str = "") -> list[str]:
        # Walk only the deepest directory the prefix pins down, then filter by string prefix.
        head, _, _ = prefix.rpartition("/")
        start = self.root.joinpath(*head.split("/")) if head else self.root
        if not start.is_dir():
            return []
        base = len(str(self.root)) + 1
        out: list[str] = []
        stack = [str(start)]
        while stack:
            with os.scandir(stack.pop()) as it:
                for e in it:
                    if e.name.startswith(TMP_PREFIX):
                        continue
                    if e.is_dir(follow_symlinks=False):
                        stack.append(e.path)
                    elif e.is_file(follow_symlinks=False):
                        key = e.path[base:].replace(os.sep, "/")
                        if key.startswith(prefix):
                            out.append(key)
        return sorted(out)

    def delete(self, key: str) -> None:
        p = self._path(key)
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
        # Drop directories the delete emptied (ROS2 bag folders), never the root.
        parent = p.parent
        while parent != self.root and parent.is_dir():
            try:
                parent.rmdir()
            except OSError:
                break
            parent = parent.parent

    def head(self, key: str) -> ObjectInfo | None:
        p = self._path(key)
        try:
            st = p.stat()
        except (FileNotFoundError, NotADirectoryError):
            return None
        return ObjectInfo(st.st_size) if p.is_file() else None

    def list_info(self, prefix: str = "") -> dict[str, ObjectInfo]:
        out = {}
        for key in self.list(prefix):
            info = self.head(key)
            if info is not None:
                out[key] = info
        return out

    def verify(self, key: str, local: Path, sha256: str) -> Verdict:
        p = self._path(key)
        if not p.is_file():
            return "missing"
        if p.stat().st_size != Path(local).stat().st_size:
            return "damaged"
        return "ok" if sha256_file(p) == sha256 else "damaged"

    def _replace(self, key: str, fill: Callable[[Path], None]) -> None:
        target = self._path(key)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.parent / f"{TMP_PREFIX}{uuid.uuid4().hex}"
        try:
            fill(tmp)
            os.replace(tmp, target)
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()

    def replace_file(self, key: str, path: Path) -> None:
        src = Path(path)

        def fill(tmp: Path) -> None:
            with open(src, "rb") as fin, open(tmp, "wb") as fout:
                shutil.copyfileobj(fin, fout, 1 << 20)
                fout.flush()
                os.fsync(fout.fileno())

        self._replace(key, fill)

    def replace_bytes(self, key: str, data: bytes) -> None:
        def fill(tmp: Path) -> None:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())

        self._replace(key, fill)
