"""Small file helpers shared by the stages: atomic files and atomically replaced directories.

Every stage output is written so that a reader, a crash or a SIGKILL at any moment sees either the
previous output or the new one, never a mix: files through a temporary sibling and a rename,
directories through a temporary sibling (:func:`staged_dir`) swapped in by one ``renameat2``
``RENAME_EXCHANGE`` call on Linux (both names exist at every instant), or two renames elsewhere.
Temporaries are named ``.<name>.tmp-<pid>-<random>`` (ignored by DVC, see ``.dvcignore``); one left
by a killed process is removed by the next write of the same output.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import hashlib
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

_TMP_TAG = ".tmp-"
_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes (read in 1 MiB chunks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def _tmp_name(path: Path, suffix: str = "") -> Path:
    return path.with_name(f".{path.name}{_TMP_TAG}{os.getpid()}-{uuid.uuid4().hex[:8]}{suffix}")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(path: str | Path) -> list[Path]:
    """Remove ``.<name>.tmp-<pid>-*`` siblings of ``path`` whose process is gone; returns them."""
    path = Path(path)
    removed: list[Path] = []
    if not path.parent.is_dir():
        return removed
    prefix = f".{path.name}{_TMP_TAG}"
    for p in path.parent.iterdir():
        if not p.name.startswith(prefix):
            continue
        pid = p.name[len(prefix) :].split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p)
    return removed


@contextlib.contextmanager
def staged_file(dest: str | Path, suffix: str = "") -> Iterator[Path]:
    """A temporary sibling of the file ``dest`` to write into (``suffix`` ends its name, for writers
    that go by the extension); renamed to ``dest`` when the block ends, removed on any exception
    (also Ctrl-C) with ``dest`` untouched. Stale temporaries of killed runs are removed first."""
    dest = Path(dest)
    remove_stale_temporaries(dest)
    tmp = _tmp_name(dest, suffix)
    try:
        yield tmp
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` via a temporary sibling and a rename (see the module docstring)."""
    path = Path(path)
    with staged_file(path) as tmp:
        tmp.write_bytes(data)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` via a temporary sibling and a rename.

    Readers see the old file or the new one, never a half-written one; a failed write leaves the old
    file and no temporary behind. The temporary name carries the process id, so concurrent writers
    do not clobber each other's temporaries (the last rename wins).
    """
    if not isinstance(text, str):
        raise TypeError(f"atomic_write_text needs a str, got {type(text).__name__}")
    return atomic_write_bytes(path, text.encode())


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two existing paths (Linux ``renameat2``); False where that is unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def replace_dir(new: Path, dest: Path) -> None:
    """Put the complete directory ``new`` in place of ``dest`` (which may not exist); ``new`` is gone
    afterwards. Readers see the old directory or the new one at every instant where the platform can
    swap atomically; elsewhere a crash between the two renames leaves the old one under a temporary
    name, never a mix."""
    new, dest = Path(new), Path(dest)
    if not dest.exists():
        os.replace(new, dest)
        return
    if dest.is_dir() and not dest.is_symlink() and _exchange(new, dest):
        shutil.rmtree(new, ignore_errors=True)  # ``new`` now holds the old directory
        return
    old = _tmp_name(dest)
    os.replace(dest, old)
    os.replace(new, dest)
    if old.is_dir() and not old.is_symlink():
        shutil.rmtree(old, ignore_errors=True)
    else:
        old.unlink(missing_ok=True)


@contextlib.contextmanager
def staged_dir(dest: str | Path) -> Iterator[Path]:
    """A temporary sibling directory of ``dest`` to write a complete output into; on success it
    replaces ``dest`` (:func:`replace_dir`), on any exception (also Ctrl-C) it is removed and
    ``dest`` is untouched. Stale temporaries of killed runs are removed first."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(dest)
    tmp = _tmp_name(dest)
    tmp.mkdir()
    try:
        yield tmp
        replace_dir(tmp, dest)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
