"""Bag files: what kind of bag a path is, its content hash (the demo id), opening it, its task.

A bag is a ROS1 ``.bag`` file, a ROS2 bag directory (``metadata.yaml`` + sqlite3 or mcap storage) or
a bare ``.db3`` / ``.mcap`` file; the kind is decided by content (magic bytes / ``metadata.yaml``),
never by the name alone. Readers come from ``rosbags`` (no ROS install), typed with the ROS2 Humble
typestore where the bag's own definitions fall short. Every failure is an :class:`IngestError` naming
the file and the reason.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Literal

BagKind = Literal["ros1", "ros2"]

TASK_TOPIC = "/dtec/task"

# First bytes of the storage formats we read: used to reject non-bags with a clear reason before
# rosbags fails with a less helpful one.
_ROS1_MAGIC = b"#ROSBAG V2.0\n"
_MCAP_MAGIC = b"\x89MCAP"
_SQLITE_MAGIC = b"SQLite format 3\x00"


class IngestError(ValueError):
    """A bag that cannot be ingested; the message names the file and the reason."""


class NoPoseStreamError(IngestError):
    """A readable bag without any pose stream (the message lists the topics it has)."""


def _head(path: Path, n: int = 16) -> bytes:
    with path.open("rb") as f:
        return f.read(n)


def bag_kind(path: Path) -> BagKind:
    """``"ros1"`` for a ROS1 ``.bag`` file, ``"ros2"`` for a ROS2 bag directory or ``.db3``/``.mcap`` file.

    Decided by content (magic bytes / ``metadata.yaml``), not by name alone. Raises ``IngestError``
    naming the path when it is neither (missing, empty, random bytes, a directory that is not a bag).
    """
    path = Path(path)
    if not path.exists():
        raise IngestError(f"{path}: no such file or directory")
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return "ros2"
        raise IngestError(f"{path}: directory is not a ROS2 bag (no metadata.yaml)")
    if path.stat().st_size == 0:
        raise IngestError(f"{path}: empty file, not a bag")
    head = _head(path)
    if head.startswith(_ROS1_MAGIC[:12]):
        return "ros1"
    if head.startswith(_MCAP_MAGIC) or head.startswith(_SQLITE_MAGIC):
        return "ros2"
    raise IngestError(f"{path}: not a bag (unrecognised content; expected ROS1 .bag, ROS2 sqlite3 or mcap)")


def storage_of(path: Path) -> Literal["ros1", "sqlite3", "mcap"]:
    """Storage format of a bag: ``ros1``, ``sqlite3`` or ``mcap`` (from content or ``metadata.yaml``)."""
    path = Path(path)
    if bag_kind(path) == "ros1":
        return "ros1"
    if path.is_dir():
        import yaml

        try:
            meta = yaml.safe_load((path / "metadata.yaml").read_text())
            ident = meta["rosbag2_bagfile_information"]["storage_identifier"]
        except (OSError, yaml.YAMLError, KeyError, TypeError) as e:
            raise IngestError(f"{path}/metadata.yaml: cannot read storage_identifier ({e})") from None
        if ident not in ("sqlite3", "mcap"):
            raise IngestError(f"{path}/metadata.yaml: unsupported storage_identifier {ident!r}")
        return ident  # type: ignore[no-any-return]
    return "mcap" if _head(path).startswith(_MCAP_MAGIC) else "sqlite3"


def sha256_of_bag(path: Path) -> str:
    """Content hash (hex sha256) of a bag: the demo id.

    A file (``.bag``, ``.db3``, ``.mcap``): sha256 of its bytes. A ROS2 bag directory: one sha256 over
    its regular files in sorted order of their POSIX paths relative to the directory, each fed as
    ``name (utf-8) + b"\\0" + size (8 bytes, little endian) + bytes`` so names and contents cannot
    run into each other.
    """
    path = Path(path)
    h = hashlib.sha256()
    if path.is_dir():
        files = sorted(
            (p for p in path.rglob("*") if p.is_file()), key=lambda p: p.relative_to(path).as_posix()
        )
        for p in files:
            h.update(p.relative_to(path).as_posix().encode("utf-8"))
            h.update(b"\0")
            h.update(p.stat().st_size.to_bytes(8, "little"))
            _feed(h, p)
    elif path.is_file():
        _feed(h, path)
    else:
        raise IngestError(f"{path}: no such file or directory")
    return h.hexdigest()


def _feed(h: Any, path: Path) -> None:
    with path.open("rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)


def open_reader(path: Path) -> Any:
    """An opened ``rosbags`` ``AnyReader`` for ``path``; every failure becomes an ``IngestError``."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    kind = bag_kind(path)
    if kind == "ros1" and path.suffix != ".bag":
        # AnyReader picks ROS1 vs ROS2 by the ".bag" suffix alone.
        raise IngestError(f"{path}: ROS1 bag content but the name does not end in .bag")
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except IngestError:
        raise
    except Exception as e:  # rosbags raises many types for corrupt input; all mean "unreadable"
        raise IngestError(f"{path}: unreadable {kind} bag ({type(e).__name__}: {e})") from None
    _complete_typestore(reader)
    return reader


def _complete_typestore(reader: Any) -> None:
    """Add standard ROS2 types the bag's own definitions lack (e.g. mcap files with partial schemas)."""
    from rosbags.typesys import Stores, get_typestore

    missing = {c.msgtype for c in reader.connections} - set(reader.typestore.fielddefs)
    if not missing:
        return
    humble = get_typestore(Stores.ROS2_HUMBLE)
    extra = {k: v for k, v in humble.fielddefs.items() if k not in reader.typestore.fielddefs}
    if extra:
        reader.typestore.register(extra)


def read_bag_task(path: Path) -> dict[str, Any] | None:
    """Parsed JSON of the first ``/dtec/task`` std_msgs/String message, or None when the bag has none.

    Raises ``IngestError`` naming the file when the bag is unreadable or the task is not a JSON object.
    """
    path = Path(path)
    if bag_kind(path) == "ros1" and path.suffix == ".bag":
        text = _ros1_task_text(path)
        return None if text is None else _parse_task(path, text)
    reader = open_reader(path)
    try:
        conns = [c for c in reader.connections if c.topic == TASK_TOPIC]
        if not conns:
            return None
        try:
            for conn, _t, raw in reader.messages(connections=conns):
                text = reader.deserialize(raw, conn.msgtype).data
                break
            else:
                return None
        except Exception as e:
            raise IngestError(f"{path}: cannot read {TASK_TOPIC} ({type(e).__name__}: {e})") from None
    finally:
        reader.close()
    return _parse_task(path, text)


def _ros1_task_text(path: Path) -> str | None:
    """The first ``/dtec/task`` string of a ROS1 bag, read with the plain ROS1 reader: a
    ``std_msgs/String`` is a length-prefixed UTF-8 string, no type system needed (35x faster than
    the high-level reader on a small bag, which a lake push of many bags feels)."""
    from rosbags.rosbag1 import Reader

    try:
        reader = Reader(path)
        reader.open()
    except Exception as e:  # rosbags raises many types for corrupt input; all mean "unreadable"
        raise IngestError(f"{path}: unreadable ros1 bag ({type(e).__name__}: {e})") from None
    try:
        conns = [c for c in reader.connections if c.topic == TASK_TOPIC]
        if not conns:  # (no connections given would mean every message)
            return None
        for conn, _t, raw in reader.messages(connections=conns):
            if conn.msgtype != "std_msgs/msg/String":
                raise ValueError(f"it has type {conn.msgtype}, not std_msgs/String")
            n = int.from_bytes(raw[:4], "little")
            if n > len(raw) - 4:
                raise ValueError("truncated string")
            return bytes(raw[4 : 4 + n]).decode()
    except Exception as e:
        raise IngestError(f"{path}: cannot read {TASK_TOPIC} ({type(e).__name__}: {e})") from None
    finally:
        reader.close()
    return None


def _parse_task(path: Path, text: str) -> dict[str, Any]:
    try:
        task = json.loads(text)
    except (json.JSONDecodeError, TypeError) as e:
        raise IngestError(f"{path}: {TASK_TOPIC} is not valid JSON ({e})") from None
    if not isinstance(task, dict):
        raise IngestError(f"{path}: {TASK_TOPIC} JSON must be an object, got {type(task).__name__}")
    return task
