"""Write DTEC recordings as ROS bags through ``rosbags`` (no ROS install): ROS1, ROS2 sqlite3, ROS2 mcap.

Topics (the contract, see ARCHITECTURE.md "Data contracts"):
- ``/dtec/tile/pose`` geometry_msgs/PoseStamped: the tracked tile pose in the ROS-mapped DTEC frame,
  ``header.frame_id = "dtec"``, ``header.stamp = start + t``; one message per *recorded* sample
  (dropouts are simply absent). ROS1 ``header.seq`` is the sample index, so gaps are visible.
- ``/dtec/primitive`` std_msgs/String: the name of the primitive that starts at this stamp.
- ``/dtec/collision`` std_msgs/Bool: published at *every* sample of the simulation clock, including
  the tracker's dropouts (the signal comes from the DTEC's physics, not from the tracker); its stamps
  are a superset of the pose stamps, so readers may join on stamp or forward-fill.
- ``/dtec/task`` std_msgs/String JSON, once at the start stamp: ``task.as_dict()`` + demonstrator, site,
  tile, recorded_at (ISO 8601 UTC), software_version, kind.
- calibration bags: ``/dtec/tile/pose`` (the held tracker), ``/dtec/calibration/point`` std_msgs/String
  JSON ``{"name": ..., "world": [x, y, z]}`` when each hold starts, and ``/dtec/task``.

Bag times (the log time of every message) equal the header stamps (ns since the Unix epoch). The
ROS2 bags are rosbag2 metadata version 8 (rosbags writes only 8 or 9), typed with the Humble typestore.
Writing goes to a temporary sibling and is renamed into place, so a crash never leaves a half bag
under the final name. Bags are byte-reproducible (same recording = same bytes), so writing is
idempotent: an existing bag with identical content is left as it is; a *different* existing bag is
never replaced unless ``overwrite=True`` (FileExistsError otherwise).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from hil.capture.calibration_sim import CalibrationRecording
from hil.capture.demonstrator import Demonstration

BagFormat = Literal["ros1", "ros2", "mcap"]
FORMATS: tuple[str, ...] = ("ros1", "ros2", "mcap")

TOPIC_POSE = "/dtec/tile/pose"
TOPIC_PRIMITIVE = "/dtec/primitive"
TOPIC_COLLISION = "/dtec/collision"
TOPIC_TASK = "/dtec/task"
TOPIC_CALIBRATION_POINT = "/dtec/calibration/point"
FRAME_ID = "dtec"

_POSE_T = "geometry_msgs/msg/PoseStamped"
_STRING_T = "std_msgs/msg/String"
_BOOL_T = "std_msgs/msg/Bool"
_ROS2_VERSION: Literal[8, 9] = 8


def bag_path(path: str | Path, fmt: BagFormat) -> Path:
    """The path a bag of format ``fmt`` gets: ``x.bag`` (a file) for ros1, a directory for ros2/mcap."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {list(FORMATS)}, got {fmt!r}")
    p = Path(path)
    if fmt == "ros1":
        return p if p.suffix == ".bag" else p.with_name(p.name + ".bag")
    return p.with_suffix("") if p.suffix == ".bag" else p


@dataclass(frozen=True)
class _Msg:
    stamp_ns: int
    topic: str
    kind: str  # "pose" | "string" | "bool"
    value: Any
    seq: int = 0


class _BagSink:
    """One open bag of any of the three formats; serialises plain values into typed messages."""

    def __init__(self, path: Path, fmt: BagFormat) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.fmt = fmt
        self.ros1 = fmt == "ros1"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if self.ros1:
            from rosbags.rosbag1 import Writer as Writer1

            self.writer: Any = Writer1(path)
        else:
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Writer2

            plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            self.writer = Writer2(path, version=_ROS2_VERSION, storage_plugin=plugin)
        self.conns: dict[str, Any] = {}

    def __enter__(self) -> _BagSink:
        self.writer.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.writer.close()

    def connect(self, topic: str, msgtype: str, latched: bool = False) -> None:
        if self.ros1:
            self.conns[topic] = self.writer.add_connection(
                topic, msgtype, typestore=self.ts, latching=1 if latched else None
            )
        else:
            self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=self.ts)

    def header(self, stamp_ns: int, seq: int = 0, frame_id: str = FRAME_ID) -> Any:
        """A ``std_msgs/Header`` at ``stamp_ns`` (ns since the epoch); ``seq`` only in ROS1."""
        T = self.ts.types
        stamp = T["builtin_interfaces/msg/Time"](
            sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
        )
        if self.ros1:
            return T["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame_id)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def pose(self, p: Any) -> Any:
        """A ``geometry_msgs/Pose`` of a pose ``(7,)`` (position, quaternion scalar-last)."""
        T = self.ts.types
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=T["geometry_msgs/msg/Quaternion"](
                x=float(p[3]), y=float(p[4]), z=float(p[5]), w=float(p[6])
            ),
        )

    def _build(self, m: _Msg) -> tuple[object, str]:
        T = self.ts.types
        if m.kind == "string":
            return T[_STRING_T](data=str(m.value)), _STRING_T
        if m.kind == "bool":
            return T[_BOOL_T](data=bool(m.value)), _BOOL_T
        return T[_POSE_T](header=self.header(m.stamp_ns, m.seq), pose=self.pose(m.value)), _POSE_T

    def put(self, topic: str, stamp_ns: int, msg: object, typename: str) -> None:
        """Serialise typed message ``msg`` and write it on ``topic`` (connected) at ``stamp_ns``."""
        data = self.ts.serialize_ros1(msg, typename) if self.ros1 else self.ts.serialize_cdr(msg, typename)
        self.writer.write(self.conns[topic], stamp_ns, data)

    def write(self, m: _Msg) -> None:
        msg, typename = self._build(m)
        self.put(m.topic, m.stamp_ns, msg, typename)


def _write_atomic(
    path: str | Path, fmt: BagFormat, topics: list[tuple[str, str, bool]], msgs: list[_Msg], overwrite: bool
) -> Path:
    """Write ``msgs`` (sorted by stamp) to a temporary sibling, then rename it to the final bag path."""

    def fill(sink: _BagSink) -> None:
        for m in sorted(msgs, key=lambda m: m.stamp_ns):  # stable: same-stamp order is kept
            sink.write(m)

    return write_staged(bag_path(path, fmt), fmt, topics, fill, overwrite)


def write_staged(
    final: Path,
    fmt: BagFormat,
    topics: list[tuple[str, str, bool]],
    fill: Callable[[_BagSink], None],
    overwrite: bool,
) -> Path:
    """Write a bag at ``final``: ``topics`` ``(topic, msgtype, latched)`` connected, then ``fill``
    writes the messages (:meth:`_BagSink.put` / ``write``), into a temporary sibling renamed into place
    once complete. An existing bag with the same bytes is left as it is; a different one is replaced
    only with ``overwrite`` (FileExistsError otherwise)."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".partial", dir=final.parent))
    try:
        # The bag keeps its final name inside the temp dir: rosbag2 names its storage file after the
        # directory, and metadata.yaml records that name.
        inner = tmp / final.name
        with _BagSink(inner, fmt) as sink:
            for topic, msgtype, latched in topics:
                sink.connect(topic, msgtype, latched)
            fill(sink)
        if final.exists():
            if _same_content(inner, final):  # a re-run of the same recording: nothing to do
                return final
            if not overwrite:
                raise FileExistsError(
                    f"{final}: a different bag already exists there (pass overwrite=True to replace it)"
                )
            # Move the old bag aside only now that the new one is complete.
            os.replace(final, tmp / (final.name + ".old"))
        os.replace(inner, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final


def _same_content(a: Path, b: Path) -> bool:
    """Whether two bags (files, or directories of files) hold identical bytes."""
    if a.is_file() or b.is_file():
        return a.is_file() and b.is_file() and a.read_bytes() == b.read_bytes()
    fa = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    fb = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    return fa == fb and all((a / f).read_bytes() == (b / f).read_bytes() for f in fa)


def _stamps(start_ns: int, t: np.ndarray) -> np.ndarray:
    return start_ns + np.round(np.asarray(t) * 1e9).astype(np.int64)


def demo_task_json(demo: Demonstration) -> str:
    """The ``/dtec/task`` JSON of a demonstration (keys sorted, so bags are byte-reproducible)."""
    m = demo.meta
    d = {
        **demo.task.as_dict(),
        "kind": "demonstration",
        "demonstrator": m.get("demonstrator"),
        "site": m.get("site"),
        "tile": demo.task.tile,
        "recorded_at": m.get("recorded_at"),
        "software_version": m.get("software_version"),
        "rate_hz": m.get("rate_hz"),
    }
    return json.dumps(d, sort_keys=True)


def write_demo_bag(
    demo: Demonstration,
    path: str | Path,
    fmt: BagFormat = "ros1",
    start_ns: int | None = None,
    overwrite: bool = False,
) -> Path:
    """Write ``demo`` as a bag of format ``fmt``; returns the bag path (``.bag`` file or a directory).

    ``start_ns`` (ns since the epoch) defaults to ``demo.meta["start_ns"]``. An identical existing bag is
    kept (no-op); a different one raises FileExistsError unless ``overwrite`` is True.
    """
    start = int(demo.meta["start_ns"]) if start_ns is None else int(start_ns)  # type: ignore[call-overload]
    stamps = _stamps(start, demo.t)
    msgs = [_Msg(start, TOPIC_TASK, "string", demo_task_json(demo))]
    msgs += [
        _Msg(int(s), TOPIC_PRIMITIVE, "string", name)
        for s, (_, name) in zip(
            _stamps(start, np.array([p[0] for p in demo.primitives])), demo.primitives, strict=True
        )
    ]
    for k in range(len(demo.t)):
        if demo.recorded[k]:
            msgs.append(_Msg(int(stamps[k]), TOPIC_POSE, "pose", demo.pose_dtec[k], seq=k))
        msgs.append(_Msg(int(stamps[k]), TOPIC_COLLISION, "bool", bool(demo.collision[k])))
    topics = [
        (TOPIC_TASK, _STRING_T, True),
        (TOPIC_PRIMITIVE, _STRING_T, False),
        (TOPIC_POSE, _POSE_T, False),
        (TOPIC_COLLISION, _BOOL_T, False),
    ]
    return _write_atomic(path, fmt, topics, msgs, overwrite)


def calibration_task_json(rec: CalibrationRecording) -> str:
    """The ``/dtec/task`` JSON of a calibration recording."""
    m = rec.meta
    d = {
        **rec.task.as_dict(),
        "kind": "calibration",
        "site": m.get("site"),
        "tile": rec.task.tile,
        "recorded_at": m.get("recorded_at"),
        "software_version": m.get("software_version"),
        "rate_hz": m.get("rate_hz"),
    }
    return json.dumps(d, sort_keys=True)


def write_calibration_bag(
    rec: CalibrationRecording,
    path: str | Path,
    fmt: BagFormat = "ros1",
    start_ns: int | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a calibration recording as a bag; returns the bag path (see module docstring for topics)."""
    start = int(rec.meta["start_ns"]) if start_ns is None else int(start_ns)  # type: ignore[call-overload]
    stamps = _stamps(start, rec.t)
    msgs = [_Msg(start, TOPIC_TASK, "string", calibration_task_json(rec))]
    for t0, name in rec.holds:
        point = json.dumps({"name": name, "world": [float(v) for v in rec.reference[name]]})
        msgs.append(_Msg(int(_stamps(start, np.array([t0]))[0]), TOPIC_CALIBRATION_POINT, "string", point))
    msgs += [_Msg(int(s), TOPIC_POSE, "pose", rec.pose_dtec[k], seq=k) for k, s in enumerate(stamps)]
    topics = [
        (TOPIC_TASK, _STRING_T, True),
        (TOPIC_CALIBRATION_POINT, _STRING_T, False),
        (TOPIC_POSE, _POSE_T, False),
    ]
    return _write_atomic(path, fmt, topics, msgs, overwrite)
