"""Bag -> canonical trajectory table + quality report.

Reads any pose bag that ``rosbags`` can open (ROS1 ``.bag``, ROS2 sqlite3 / mcap directories, bare
``.db3`` / ``.mcap`` files) without a ROS install.

Frames and units: poses are copied as recorded (metres, scalar-last quaternions ``(x, y, z, w)``; only
non-unit quaternions are rescaled, signs are kept) in the frame the message names: ``header.frame_id``
(for TF and Odometry the parent frame; the child is in the metadata), the topic name for headerless
messages. No frame change happens here; calibration owns DTEC -> world.

API: ``ingest_bag(path, topic, field, child_frame) -> IngestResult`` (table, meta, report);
``ingest_many(paths, out_dir, ...) -> IngestSummary`` (writes trajectories.parquet, demos.parquet,
quality.json); ``read_bag_task``, ``bag_kind``, ``storage_of``, ``sha256_of_bag`` for the lake;
``IngestError`` (``NoPoseStreamError`` for readable bags without poses).

Labels: each sample gets the latest ``/dtec/primitive`` and ``/dtec/collision`` value logged at or before
its bag time (events have no header, so both sides use the bag clock).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from dataclasses import field as dc_field
from datetime import UTC, datetime
from operator import attrgetter
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from numpy.typing import NDArray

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
    try:
        task = json.loads(text)
    except (json.JSONDecodeError, TypeError) as e:
        raise IngestError(f"{path}: {TASK_TOPIC} is not valid JSON ({e})") from None
    if not isinstance(task, dict):
        raise IngestError(f"{path}: {TASK_TOPIC} JSON must be an object, got {type(task).__name__}")
    return task


# --------------------------------------------------------------------------------------------------
# Where a pose lives in a message type
# --------------------------------------------------------------------------------------------------

POSE_TOPIC = "/dtec/tile/pose"
PRIMITIVE_TOPIC = "/dtec/primitive"
COLLISION_TOPIC = "/dtec/collision"
TF_TYPE = "tf2_msgs/msg/TFMessage"
HEADER_TYPE = "std_msgs/msg/Header"
STRING_TYPE = "std_msgs/msg/String"
BOOL_TYPE = "std_msgs/msg/Bool"

# Leaf types that hold a full pose (position + orientation) and the attribute names of their parts.
_FULL_POSE_TYPES: dict[str, tuple[str, str]] = {
    "geometry_msgs/msg/Pose": ("position", "orientation"),
    "geometry_msgs/msg/Transform": ("translation", "rotation"),
}
_POSITION_TYPES = {"geometry_msgs/msg/Point", "geometry_msgs/msg/Point32", "geometry_msgs/msg/Vector3"}
# A nested Point/Vector3 counts as a position only under a name like these: a Twist's ``linear`` or an
# Imu's ``linear_acceleration`` is a Vector3 too, and is not where anything is.
_POSITION_NAME_HINTS = ("pos", "point", "translation", "location", "xyz")
_MAX_DEPTH = 5
_QUAT_TOL = 1e-6  # |norm - 1| above this counts as non-unit (float32 sources sit near 1e-7)
_GAP_FACTOR = 3.0  # a gap is a period longer than this many median periods
COLUMNS = ["demo_id", "t", "x", "y", "z", "qx", "qy", "qz", "qw", "primitive", "collision", "frame"]


@dataclass(frozen=True)
class PoseField:
    """Where a pose sits in a message type.

    ``path``: dotted attribute path from the message root to a Pose / Transform / Point / Vector3
    (``""`` = the message itself). ``kind``: ``"pose"`` (position + orientation) or ``"position"``
    (orientation unknown: identity is used). ``header``: dotted path to the std_msgs/Header that dates
    the sample (nearest enclosing one), or None. For ``tf2_msgs/TFMessage`` paths are relative to one
    ``TransformStamped`` in ``transforms``.
    """

    path: str
    kind: Literal["pose", "position"]
    header: str | None
    parts: tuple[str, str] | None = None  # (position attr, orientation attr) for full poses


@dataclass(frozen=True)
class PoseStream:
    """A topic carrying poses: message type, where the pose is, message count, TF or not."""

    topic: str
    msgtype: str
    field: PoseField
    count: int
    tf: bool = False


def _fields(typestore: Any, msgtype: str) -> list[tuple[str, Any, Any]]:
    """``[(name, nodetype, spec)]`` of a message type; KeyError when the type is unknown."""
    return [(name, spec[0], spec[1]) for name, spec in typestore.fielddefs[msgtype][1]]


def _is_name(nodetype: Any) -> bool:
    return int(nodetype) == 2  # rosbags Nodetype.NAME: a nested message type


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _leaf(msgtype: str, path: str, header: str | None) -> PoseField | None:
    if msgtype in _FULL_POSE_TYPES:
        return PoseField(path, "pose", header, _FULL_POSE_TYPES[msgtype])
    if msgtype in _POSITION_TYPES:
        return PoseField(path, "position", header)
    return None


def pose_fields(typestore: Any, msgtype: str, prefix: str = "", header: str | None = None) -> list[PoseField]:
    """Every pose-like field of ``msgtype``, best first: full poses before positions, shallow before deep.

    Arrays/sequences are not searched (a PoseArray is not one trajectory). A type the typestore does
    not know yields none.
    """
    found: list[tuple[int, int, PoseField]] = []
    leaf = _leaf(msgtype, prefix, header)
    if leaf is not None:
        return [leaf]
    queue: list[tuple[str, str, str | None, int]] = [(msgtype, prefix, header, 0)]
    while queue:
        typ, path, hdr, depth = queue.pop(0)
        try:
            fields = _fields(typestore, typ)
        except KeyError:
            continue
        for name, nodetype, spec in fields:
            if _is_name(nodetype) and spec == HEADER_TYPE and name == "header":
                hdr = _join(path, name)  # the nearest enclosing header dates everything below it
        for name, nodetype, spec in fields:
            if not _is_name(nodetype) or spec == HEADER_TYPE:
                continue
            sub = _join(path, name)
            leaf = _leaf(spec, sub, hdr)
            if leaf is not None:
                if leaf.kind == "position" and not any(h in name.lower() for h in _POSITION_NAME_HINTS):
                    continue
                found.append((0 if leaf.kind == "pose" else 1, depth, leaf))
            elif depth + 1 < _MAX_DEPTH:
                queue.append((spec, sub, hdr, depth + 1))
    found.sort(key=lambda f: (f[0], f[1]))
    return [f[2] for f in found]


def resolve_field(typestore: Any, msgtype: str, field: str, where: str) -> PoseField:
    """The pose at dotted ``field`` of ``msgtype`` (or a unique field whose last name is ``field``).

    A path that ends at a message holding a pose (e.g. a PoseStamped) takes that message's best pose.
    Raises IngestError naming ``where`` (file and topic) and the fields that exist.
    """
    cands = pose_fields(typestore, msgtype)
    typ, header, path = msgtype, None, ""
    for name in field.split("."):
        try:
            fields = {n: (nt, sp) for n, nt, sp in _fields(typestore, typ)}
        except KeyError:
            raise IngestError(f"{where}: type {typ} has no definition") from None
        if "header" in fields and fields["header"][1] == HEADER_TYPE:
            header = _join(path, "header")
        if name in fields and not _is_name(fields[name][0]):
            raise IngestError(
                f"{where}: field {field!r} of {msgtype} is not a message (at {name!r}), so it holds no pose"
            )
        if name not in fields:
            by_last = [c for c in cands if c.path.split(".")[-1] == field]
            if "." not in field and len(by_last) == 1:
                return by_last[0]
            have = sorted(fields)
            raise IngestError(
                f"{where}: no message field {field!r} in {msgtype} (at {name!r}; fields there: {have}; "
                f"pose fields: {[c.path or '<message>' for c in cands] or 'none'})"
            )
        typ, path = fields[name][1], _join(path, name)
    found = pose_fields(typestore, typ, prefix=path, header=header)
    if not found:
        raise IngestError(
            f"{where}: field {field!r} of {msgtype} is a {typ}, which holds no pose or position"
        )
    return found[0]


def _tf_field() -> PoseField:
    return PoseField("transform", "pose", "header", _FULL_POSE_TYPES["geometry_msgs/msg/Transform"])


def find_pose_streams(reader: Any, field: str | None = None, where: str = "") -> list[PoseStream]:
    """Pose streams of an opened AnyReader, most plausible first.

    Order: ``/dtec/tile/pose`` first, then by message count (descending), then by topic name; static TF
    topics (``*tf_static*``) are left out. With ``field`` only types that have that field qualify.
    """
    streams: list[PoseStream] = []
    for topic, info in reader.topics.items():
        msgtype = info.msgtype
        if msgtype is None:
            continue
        if msgtype == TF_TYPE:
            if "static" in topic or field is not None:
                continue
            streams.append(PoseStream(topic, msgtype, _tf_field(), info.msgcount, tf=True))
            continue
        try:
            pf = (
                resolve_field(reader.typestore, msgtype, field, where)
                if field
                else next(iter(pose_fields(reader.typestore, msgtype)), None)
            )
        except (IngestError, KeyError):
            continue
        if pf is not None:
            streams.append(PoseStream(topic, msgtype, pf, info.msgcount))
    streams.sort(key=lambda s: (s.topic != POSE_TOPIC, -s.count, s.topic))
    return streams


def _topic_listing(reader: Any) -> str:
    items = [f"{t} ({i.msgtype}, {i.msgcount})" for t, i in sorted(reader.topics.items())]
    return ", ".join(items) or "none"


def _field_failures(reader: Any, path: Path, field: str) -> str:
    """Why ``field`` resolves on no topic: one reason per topic of a known type."""
    reasons = []
    for topic, info in sorted(reader.topics.items()):
        if info.msgtype in reader.typestore.fielddefs:
            try:
                resolve_field(reader.typestore, info.msgtype, field, f"{topic}")
            except IngestError as e:
                reasons.append(str(e))
    return "".join(f"; {r}" for r in reasons)


def choose_stream(
    reader: Any, path: Path, topic: str | None, field: str | None
) -> tuple[PoseStream, list[str]]:
    """The pose stream to ingest and the other pose topics present; IngestError when there is none."""
    topics = reader.topics
    if topic is not None:
        if topic not in topics:
            raise IngestError(f"{path}: no topic {topic!r}; topics: {_topic_listing(reader)}")
        msgtype = topics[topic].msgtype
        where = f"{path} topic {topic}"
        if msgtype == TF_TYPE and field is None:
            stream = PoseStream(topic, msgtype, _tf_field(), topics[topic].msgcount, tf=True)
        else:
            if msgtype not in reader.typestore.fielddefs:
                raise IngestError(
                    f"{where}: unknown message type {msgtype} (no definition in the bag or ROS2 Humble)"
                )
            if field is not None:
                pf = resolve_field(reader.typestore, msgtype, field, where)
            else:
                cands = pose_fields(reader.typestore, msgtype)
                if not cands:
                    raise IngestError(f"{where}: type {msgtype} holds no pose; name one with --field")
                pf = cands[0]
            stream = PoseStream(topic, msgtype, pf, topics[topic].msgcount)
        others = [s.topic for s in find_pose_streams(reader) if s.topic != topic]
        return stream, others
    streams = find_pose_streams(reader, field, where=str(path))
    if not streams:
        what = f" with field {field!r}" if field else ""
        why = _field_failures(reader, path, field) if field else ""
        raise NoPoseStreamError(f"no pose stream{what} in {path}; topics: {_topic_listing(reader)}{why}")
    return streams[0], [s.topic for s in streams[1:]]


# --------------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------------


@dataclass
class _Raw:
    """What one pass over a bag yields, before cleaning. Times are int64 ns; pose is ``(n, 7)``."""

    header_ns: NDArray[np.int64] | None
    bag_ns: NDArray[np.int64]
    pose: NDArray[np.float64]
    frames: list[str]
    child_frame: str | None = None
    child_frames: dict[str, int] = dc_field(default_factory=dict)
    primitives: list[tuple[int, str]] = dc_field(default_factory=list)
    collisions: list[tuple[int, bool]] = dc_field(default_factory=list)
    task: dict[str, Any] | None = None
    notes: list[str] = dc_field(default_factory=list)


def _getter(pf: PoseField, prefix: str = "") -> Callable[[Any], tuple[float, ...]]:
    """attrgetter returning ``(sec, nanosec)?`` then ``x, y, z`` then ``qx, qy, qz, qw`` (full poses)."""
    base = _join(prefix, pf.path)
    names: list[str] = []
    if pf.header is not None:
        hdr = _join(prefix, pf.header)
        names += [f"{hdr}.stamp.sec", f"{hdr}.stamp.nanosec"]
    if pf.kind == "pose":
        assert pf.parts is not None
        pos, rot = (_join(base, p) for p in pf.parts)
        names += [f"{pos}.x", f"{pos}.y", f"{pos}.z", f"{rot}.x", f"{rot}.y", f"{rot}.z", f"{rot}.w"]
    else:
        names += [_join(base, a) for a in ("x", "y", "z")]
    return attrgetter(*names)


def _width(pf: PoseField) -> int:
    return (2 if pf.header is not None else 0) + (7 if pf.kind == "pose" else 3)


def _grow(a: NDArray[Any]) -> NDArray[Any]:
    out = np.empty((max(2 * len(a), 16), *a.shape[1:]), dtype=a.dtype)
    out[: len(a)] = a
    return out


def _split(vals: NDArray[np.float64], pf: PoseField) -> tuple[NDArray[np.int64] | None, NDArray[np.float64]]:
    """Raw rows -> header stamps (ns, or None) and poses ``(n, 7)``; position-only rows get identity."""
    if pf.header is not None:
        # sec and nanosec are integers well inside float64's exact range (< 2**53).
        header_ns = vals[:, 0].astype(np.int64) * 1_000_000_000 + vals[:, 1].astype(np.int64)
        body = vals[:, 2:]
    else:
        header_ns, body = None, vals
    if pf.kind == "pose":
        return header_ns, np.ascontiguousarray(body)
    pose = np.zeros((len(body), 7))
    pose[:, :3] = body
    pose[:, 6] = 1.0
    return header_ns, pose


def _read(reader: Any, path: Path, stream: PoseStream, child_frame: str | None) -> _Raw:
    """One pass over the pose, primitive, collision and task topics; fields go into numpy arrays."""
    pf = stream.field
    pose_conns = [c for c in reader.connections if c.topic == stream.topic]
    side = {PRIMITIVE_TOPIC: STRING_TYPE, COLLISION_TOPIC: BOOL_TYPE, TASK_TOPIC: STRING_TYPE}
    side_conns = [c for c in reader.connections if side.get(c.topic) == c.msgtype]
    notes = [
        f"{c.topic} has type {c.msgtype}, expected {side[c.topic]}: ignored"
        for c in reader.connections
        if c.topic in side and c.msgtype != side[c.topic]
    ]
    deser = reader.typestore.deserialize_cdr if reader.is2 else reader.typestore.deserialize_ros1
    n = max(sum(c.msgcount for c in pose_conns), 1)
    vals = np.empty((n, _width(pf)))
    bag_ns = np.empty(n, dtype=np.int64)
    frames: list[str] = []
    raw = _Raw(None, bag_ns, vals, frames, notes=notes)
    get = _getter(pf)
    get_frame = attrgetter(f"{pf.header}.frame_id") if pf.header is not None else None
    tf_rows: dict[str, list[tuple[Any, ...]]] = {}
    task_text: str | None = None
    i = 0
    try:
        for conn, t, data in reader.messages(connections=pose_conns + side_conns):
            msg = deser(data, conn.msgtype)
            if conn.topic != stream.topic:
                if conn.topic == PRIMITIVE_TOPIC:
                    raw.primitives.append((t, msg.data))
                elif conn.topic == COLLISION_TOPIC:
                    raw.collisions.append((t, bool(msg.data)))
                elif task_text is None:
                    task_text = msg.data
                continue
            if stream.tf:
                # Every child is kept (TF streams are small) so the report can list them all.
                for tr in msg.transforms:
                    tf_rows.setdefault(tr.child_frame_id, []).append((t, tr.header.frame_id, get(tr)))
                continue
            if i == len(bag_ns):
                vals, bag_ns = _grow(vals), _grow(bag_ns)
            vals[i] = get(msg)
            bag_ns[i] = t
            frames.append(get_frame(msg) if get_frame is not None else "")
            i += 1
    except IngestError:
        raise
    except Exception as e:  # corrupt chunk, truncated record, undecodable message ...
        raise IngestError(
            f"{path}: cannot read {stream.topic} after {i} samples ({type(e).__name__}: {e}); truncated or corrupt?"
        ) from None
    if stream.tf:
        vals, bag_ns, frames, raw.child_frame = _pick_child(tf_rows, path, stream, child_frame, raw)
        i = len(bag_ns)
    raw.header_ns, raw.pose = _split(vals[:i], pf)
    raw.bag_ns, raw.frames = bag_ns[:i], [f or stream.topic for f in frames]
    raw.task = _parse_task(task_text, path, raw.notes)
    return raw


def _pick_child(
    rows: dict[str, list[tuple[Any, ...]]], path: Path, stream: PoseStream, child: str | None, raw: _Raw
) -> tuple[NDArray[np.float64], NDArray[np.int64], list[str], str]:
    """The TF samples of one child frame: the one asked for, else the most frequent (ties: by name)."""
    raw.child_frames = {k: len(v) for k, v in sorted(rows.items())}
    if child is not None and child not in rows:
        raise IngestError(
            f"{path}: no child frame {child!r} on {stream.topic}; child frames: {raw.child_frames}"
        )
    if child is None:
        if not rows:
            raise NoPoseStreamError(f"no pose stream in {path}: {stream.topic} holds no transforms")
        child = min(rows, key=lambda k: (-len(rows[k]), k))
        others = {k: n for k, n in raw.child_frames.items() if k != child}
        raw.notes.append(
            f"picked child frame {child!r} ({len(rows[child])} samples); others: {others or 'none'}"
        )
    sel = rows[child]
    vals = np.array([r[2] for r in sel], dtype=np.float64).reshape(len(sel), _width(stream.field))
    bag_ns = np.array([r[0] for r in sel], dtype=np.int64)
    return vals, bag_ns, [r[1] for r in sel], child


def _parse_task(text: str | None, path: Path, notes: list[str]) -> dict[str, Any] | None:
    """The task JSON object, or None (absent or unreadable: an unreadable one is noted, not fatal)."""
    if text is None:
        return None
    try:
        task = json.loads(text)
    except json.JSONDecodeError as e:
        notes.append(f"{TASK_TOPIC} in {path} is not valid JSON ({e}): task fields left empty")
        return None
    if not isinstance(task, dict):
        notes.append(f"{TASK_TOPIC} in {path} is not a JSON object: task fields left empty")
        return None
    return task


# --------------------------------------------------------------------------------------------------
# Time, cleaning, labels, quality
# --------------------------------------------------------------------------------------------------

_MAX_BACKWARDS_SHARE = 0.05  # header stamps may step back this often and still count as monotonic


def choose_time(
    header_ns: NDArray[np.int64] | None, bag_ns: NDArray[np.int64]
) -> tuple[NDArray[np.int64], str, str]:
    """``(stamps_ns (n,), "header" | "bag", why)``: header stamps when valid, else bag (log) time.

    Valid header stamps are all non-zero, mostly monotonic (at most 5 % steps back) and not mostly
    one value repeated (at most half of the steps are zero).
    """
    if header_ns is None:
        return bag_ns, "bag", "messages have no header"
    n = len(header_ns)
    if n == 0:
        return bag_ns, "bag", "no samples"
    if np.any(header_ns <= 0):
        return bag_ns, "bag", f"{int(np.sum(header_ns <= 0))} header stamps are zero or negative"
    back = int(np.sum(np.diff(header_ns) < 0))
    if n > 1 and back > _MAX_BACKWARDS_SHARE * (n - 1):
        return bag_ns, "bag", f"header stamps step back {back} times in {n} samples"
    if n > 1 and np.sum(np.diff(header_ns) == 0) > 0.5 * (n - 1):
        return bag_ns, "bag", "header stamps are mostly repeated values"
    return header_ns, "header", "header stamps valid"


@dataclass
class _Clean:
    """Samples kept after cleaning, sorted by time; counts of what was fixed or dropped."""

    time_ns: NDArray[np.int64]
    bag_ns: NDArray[np.int64]
    pose: NDArray[np.float64]
    frames: NDArray[np.object_]
    counts: dict[str, int]


def clean(
    time_ns: NDArray[np.int64],
    bag_ns: NDArray[np.int64],
    pose: NDArray[np.float64],
    frames: list[str],
    position_only: bool,
) -> _Clean:
    """Drop NaN/inf rows, all-zero poses and zero quaternions; normalise non-unit quaternions; sort; dedupe.

    ``pose`` is ``(n, 7)`` ``(x, y, z, qx, qy, qz, qw)``. All-zero means position and quaternion all
    zero (position only: the position is zero), what a tracker that is off reports. Sorting is stable and
    a duplicated stamp keeps its first sample.
    """
    counts: dict[str, int] = {}
    finite = np.isfinite(pose).all(axis=1)
    counts["nan_rows"] = int(np.sum(~finite))
    zero_pos = np.all(pose[:, :3] == 0, axis=1)
    norm = np.linalg.norm(np.where(finite[:, None], pose[:, 3:], 1.0), axis=1)
    zero = finite & zero_pos & (position_only | (norm == 0))
    counts["zero_poses"] = int(np.sum(zero))
    bad_quat = finite & ~zero & (norm == 0)
    counts["zero_quaternions"] = int(np.sum(bad_quat))
    keep = finite & ~zero & ~bad_quat
    time_ns, bag_ns, pose, norm = time_ns[keep], bag_ns[keep], pose[keep].copy(), norm[keep]
    frames_a = np.asarray(frames, dtype=object)[keep]
    nonunit = np.abs(norm - 1.0) > _QUAT_TOL
    counts["nonunit_quaternions"] = int(np.sum(nonunit))
    pose[nonunit, 3:] /= norm[nonunit, None]
    counts["non_monotonic"] = int(np.sum(np.diff(time_ns) < 0))
    order = np.argsort(time_ns, kind="stable")
    time_ns, bag_ns, pose, frames_a = time_ns[order], bag_ns[order], pose[order], frames_a[order]
    first = np.ones(len(time_ns), dtype=bool)
    first[1:] = np.diff(time_ns) != 0
    counts["duplicated"] = int(np.sum(~first))
    return _Clean(time_ns[first], bag_ns[first], pose[first], frames_a[first], counts)


def label_latest(sample_ns: NDArray[np.int64], events: list[tuple[int, Any]], default: Any) -> NDArray[Any]:
    """Per sample, the value of the latest event at or before its time (``default`` before the first).

    ``sample_ns (n,)`` and event times are on the same clock (bag time); events need not be sorted.
    """
    if not events:
        return np.full(len(sample_ns), default, dtype=object)
    ev = sorted(events, key=lambda e: e[0])  # stable: same-stamp events keep bag order, the last wins
    ev_t = np.array([e[0] for e in ev], dtype=np.int64)
    ev_v = np.array([default] + [e[1] for e in ev], dtype=object)
    return ev_v[np.searchsorted(ev_t, sample_ns, side="right")]


def timing_report(time_ns: NDArray[np.int64]) -> dict[str, Any]:
    """Rate (median, Hz), gaps (> 3 median periods: count, max s), dropout estimate (missing samples).

    ``time_ns (n,)`` sorted sample times. The dropout estimate assumes a steady rate at the median
    period: an interval of k periods hides k - 1 samples.
    """
    if len(time_ns) < 2:
        return {
            "rate_hz": None,
            "median_period_s": None,
            "gaps": {"count": 0, "max_s": 0.0},
            "dropouts_estimate": 0,
        }
    dt = np.diff(time_ns).astype(np.float64) / 1e9
    med = float(np.median(dt))
    if med <= 0:
        return {
            "rate_hz": None,
            "median_period_s": med,
            "gaps": {"count": 0, "max_s": 0.0},
            "dropouts_estimate": 0,
        }
    gaps = dt[dt > _GAP_FACTOR * med]
    return {
        "rate_hz": 1.0 / med,
        "median_period_s": med,
        "gaps": {"count": len(gaps), "max_s": float(gaps.max()) if len(gaps) else 0.0},
        # samples a steady stream would have had between kept samples (single misses count too)
        "dropouts_estimate": int(np.sum(np.maximum(np.rint(dt / med) - 1, 0))),
    }


# --------------------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------------------


@dataclass
class IngestResult:
    """One ingested bag: ``table`` (canonical columns, see COLUMNS), ``meta`` (one demos row), ``report``."""

    table: pd.DataFrame
    meta: dict[str, Any]
    report: dict[str, Any]


@dataclass
class IngestSummary:
    """An ``ingest_many`` call: results of the good files, errors by input path, files written."""

    results: list[IngestResult]
    errors: dict[str, str]
    reports: list[dict[str, Any]]
    outputs: dict[str, Path]

    @property
    def ok(self) -> bool:
        """True when every input ingested."""
        return not self.errors


def _task_fields(task: dict[str, Any] | None) -> dict[str, Any]:
    """Task JSON -> tile, location_x/y/z, site, demonstrator, n_cells, recorded_at (None when absent).

    Keys are looked up at the top level and in a nested ``"task"`` object; ``location`` may be a list
    of three numbers or given as ``location_x/y/z``.
    """
    out: dict[str, Any] = dict.fromkeys(
        ["tile", "location_x", "location_y", "location_z", "site", "demonstrator", "n_cells", "recorded_at"]
    )
    if not task:
        return out
    scopes = [task] + ([task["task"]] if isinstance(task.get("task"), dict) else [])

    def look(key: str) -> Any:
        return next((s[key] for s in scopes if s.get(key) is not None), None)

    loc = look("location")
    if isinstance(loc, (list, tuple)) and len(loc) == 3:
        out["location_x"], out["location_y"], out["location_z"] = (float(v) for v in loc)
    for axis in "xyz":
        if (v := look(f"location_{axis}")) is not None:
            out[f"location_{axis}"] = float(v)
    for key in ("tile", "site", "demonstrator", "recorded_at"):
        if (v := look(key)) is not None:
            out[key] = str(v)
    if (v := look("n_cells")) is not None:
        out["n_cells"] = int(v)
    return out


def _iso_utc(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, tz=UTC).isoformat()


def ingest_bag(
    path: Path, topic: str | None = None, field: str | None = None, child_frame: str | None = None
) -> IngestResult:
    """Read one bag into the canonical trajectory table, its demos-metadata row and a quality report.

    ``topic``: the pose topic (default: ``/dtec/tile/pose``, else the pose stream with most messages).
    ``field``: dotted path to the pose inside a custom message. ``child_frame``: the TF child to take
    (default: the most frequent on the topic). Table times ``t`` are seconds from the first kept
    sample; poses as recorded (metres, quaternions xyzw, unit). Raises IngestError (NoPoseStreamError
    when the bag holds no pose stream) naming the file and the reason.
    """
    path = Path(path)
    storage = storage_of(path)
    demo_id = sha256_of_bag(path)
    reader = open_reader(path)
    try:
        stream, others = choose_stream(reader, path, topic, field)
        raw = _read(reader, path, stream, child_frame)
        topics = {t: i.msgcount for t, i in reader.topics.items()}
    finally:
        reader.close()
    position_only = stream.field.kind == "position"
    n_messages = len(raw.bag_ns)
    time_ns, time_source, why = choose_time(raw.header_ns, raw.bag_ns)
    c = clean(time_ns, raw.bag_ns, raw.pose, raw.frames, position_only)
    if len(c.time_ns) == 0:
        raise IngestError(
            f"{path}: {stream.topic} has no usable pose samples ({n_messages} read; dropped: "
            f"{c.counts['nan_rows']} NaN/inf, {c.counts['zero_poses']} all-zero, {c.counts['zero_quaternions']} zero quaternions)"
        )
    # Events carry only bag time, so labels are aligned on each sample's bag time (the same clock).
    primitive = label_latest(c.bag_ns, raw.primitives, "").astype(str)
    collision = label_latest(c.bag_ns, raw.collisions, False).astype(bool)
    table = pd.DataFrame(
        {
            "demo_id": demo_id,
            "t": (c.time_ns - c.time_ns[0]).astype(np.float64) / 1e9,
            **{k: c.pose[:, j] for j, k in enumerate(["x", "y", "z", "qx", "qy", "qz", "qw"])},
            "primitive": primitive,
            "collision": collision,
            "frame": c.frames.astype(str),
        },
        columns=COLUMNS,
    )
    timing = timing_report(c.time_ns)
    duration_s = float(table["t"].iloc[-1])
    notes = list(raw.notes)
    if position_only:
        notes.append("position only: orientation set to identity")
    if time_source == "bag" and raw.header_ns is not None:
        notes.append(f"bag time used: {why}")
    if topic is None:
        notes.append(f"took topic {stream.topic!r}; other pose topics: {others or 'none'}")
    report: dict[str, Any] = {
        "source": str(path),
        "ok": True,
        "demo_id": demo_id,
        "storage": storage,
        "topic": stream.topic,
        "msgtype": stream.msgtype,
        "field": stream.field.path,
        "child_frame": raw.child_frame,
        "child_frames": raw.child_frames or None,
        "other_pose_topics": others,
        "topics": topics,
        "position_only": position_only,
        "time_source": time_source,
        "time_source_reason": why,
        "n_messages": n_messages,
        "n_samples": len(table),
        "duration_s": duration_s,
        **timing,
        **c.counts,
        "collision_share": float(np.mean(collision)),
        "primitives": [name for _, name in sorted(raw.primitives, key=lambda e: e[0])],
        "notes": notes,
    }
    meta: dict[str, Any] = {
        "demo_id": demo_id,
        "source": str(path.resolve()),
        "file_name": path.name,
        "storage": storage,
        "topic": stream.topic,
        "msgtype": stream.msgtype,
        "field": stream.field.path,
        "child_frame": raw.child_frame,
        "time_source": time_source,
        "position_only": position_only,
        "n_samples": len(table),
        "duration_s": duration_s,
        "rate_hz": timing["rate_hz"],
        "start_time_ns": int(c.time_ns[0]),
        "start_time": _iso_utc(int(c.time_ns[0])),
        **_task_fields(raw.task),
        "task_json": json.dumps(raw.task, sort_keys=True) if raw.task is not None else None,
    }
    return IngestResult(table, meta, report)


def read_bag(
    path: Path, topic: str | None = None, field: str | None = None, child_frame: str | None = None
) -> pd.DataFrame:
    """Just the canonical trajectory table of one bag (``ingest_bag(...).table``; columns: COLUMNS)."""
    return ingest_bag(path, topic=topic, field=field, child_frame=child_frame).table


_DEMO_DTYPES: dict[str, Any] = {
    "child_frame": "str",
    "rate_hz": "float64",
    "tile": "str",
    "location_x": "float64",
    "location_y": "float64",
    "location_z": "float64",
    "site": "str",
    "demonstrator": "str",
    "n_cells": "Int64",
    "recorded_at": "str",
    "task_json": "str",
}


def _write_tables(files: dict[Path, Callable[[Path], None]]) -> None:
    """Write every file to a temporary sibling first, then rename them into place one after the
    other: a failure while writing leaves every previous file as it was."""
    from hil.io import remove_stale_temporaries

    tmps: dict[Path, Path] = {}
    try:
        for path, write in files.items():
            remove_stale_temporaries(path)
            tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
            tmps[path] = tmp
            write(tmp)
        for path, tmp in tmps.items():
            os.replace(tmp, path)
    finally:
        for tmp in tmps.values():
            tmp.unlink(missing_ok=True)


def ingest_many(
    paths: list[Path],
    out_dir: Path,
    topic: str | None = None,
    field: str | None = None,
    child_frame: str | None = None,
) -> IngestSummary:
    """Ingest every bag and write ``out_dir/{trajectories.parquet, demos.parquet, quality.json}``.

    A bad file is recorded in ``errors`` (path -> reason) and in quality.json; the good ones are still
    written. The same bag given twice (same sha256) is kept once. When no file ingests, nothing is
    written, so earlier good outputs survive.
    """
    results: list[IngestResult] = []
    reports: list[dict[str, Any]] = []
    errors: dict[str, str] = {}
    seen: dict[str, str] = {}
    for p in map(Path, paths):
        try:
            res = ingest_bag(p, topic=topic, field=field, child_frame=child_frame)
        except (IngestError, OSError) as e:
            msg = str(e) if str(p) in str(e) else f"{p}: {e}"
            errors[str(p)] = msg
            reports.append({"source": str(p), "ok": False, "error": msg})
            continue
        if res.meta["demo_id"] in seen:
            res.report["notes"].append(f"same content as {seen[res.meta['demo_id']]}: not written twice")
            reports.append(res.report)
            continue
        seen[res.meta["demo_id"]] = str(p)
        results.append(res)
        reports.append(res.report)
    outputs: dict[str, Path] = {}
    if results:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        traj = pd.concat([r.table for r in results], ignore_index=True)
        # Fixed dtypes, so a batch whose bags all lack a task still writes numeric/string columns.
        demos = pd.DataFrame([r.meta for r in results]).astype(_DEMO_DTYPES)
        quality = {"n_ok": len(reports) - len(errors), "n_failed": len(errors), "inputs": reports}
        outputs = {
            "trajectories": out_dir / "trajectories.parquet",
            "demos": out_dir / "demos.parquet",
            "quality": out_dir / "quality.json",
        }
        _write_tables(
            {
                outputs["trajectories"]: lambda f: traj.to_parquet(f, index=False),
                outputs["demos"]: lambda f: demos.to_parquet(f, index=False),
                outputs["quality"]: lambda f: f.write_text(
                    json.dumps(quality, indent=2, default=_json_default)
                ),
            }
        )
    return IngestSummary(results, errors, reports, outputs)


def quality_dict(summary: IngestSummary) -> dict[str, Any]:
    """The quality.json content of a summary (JSON-serialisable)."""
    return json.loads(
        json.dumps(
            {
                "n_ok": len(summary.reports) - len(summary.errors),
                "n_failed": len(summary.errors),
                "inputs": summary.reports,
            },
            default=_json_default,
        )
    )


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
