"""Small file helpers shared by the stages."""

from __future__ import annotations

import os
from pathlib import Path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` via a temporary sibling and a rename.

    Readers see the old file or the new one, never a half-written one; a failed write leaves the old
    file and no temporary behind. The temporary name carries the process id, so concurrent writers
    do not clobber each other's temporaries (the last rename wins).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
