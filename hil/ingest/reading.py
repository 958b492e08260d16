"""Reading a bag: one pass over its pose topic and its side topics into numpy arrays.

The pose topic's fields are pulled with one ``attrgetter`` per message into a growing ``(n, k)``
float64 array (header stamp sec/nanosec when the message has a header, then ``x, y, z`` and, for full
poses, ``qx, qy, qz, qw``); position-only rows get the identity quaternion. For TF topics every child
frame is kept and one is picked afterwards. ``/dtec/primitive`` (String), ``/dtec/collision`` (Bool)
and the first ``/dtec/task`` (String, JSON) are collected on the way with their bag times.

Times are int64 nanoseconds (header stamps and bag log times, both since the Unix epoch); poses
``(n, 7)`` ``(x, y, z, qx, qy, qz, qw)`` as recorded (metres, scalar-last), in the frame the
message names.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from dataclasses import field as dc_field
from operator import attrgetter
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.ingest.bagfiles import TASK_TOPIC, IngestError, NoPoseStreamError
from hil.ingest.streams import (
    BOOL_TYPE,
    COLLISION_TOPIC,
    PRIMITIVE_TOPIC,
    STRING_TYPE,
    PoseField,
    PoseStream,
    _join,
)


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
