"""Pose streams: which topic of a bag holds poses, and where in its message type the pose is.

A pose is a ``geometry_msgs`` Pose or Transform (position + orientation) or, failing that, a Point /
Point32 / Vector3 under a position-like name (position only). :func:`pose_fields` searches a message
type for them (nested messages, not arrays), :func:`resolve_field` follows a dotted field path the user
names, :func:`find_pose_streams` ranks a bag's pose topics and :func:`choose_stream` picks the one to
ingest. TF topics (``tf2_msgs/TFMessage``) count as pose streams of their ``transform`` field.

Frames and units are not touched here: a :class:`PoseField` only says where ``(x, y, z)`` (m) and
``(qx, qy, qz, qw)`` (scalar-last) sit and which header dates them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from hil.ingest.bagfiles import IngestError, NoPoseStreamError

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
