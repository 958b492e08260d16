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

Modules: :mod:`hil.ingest.bagfiles` (what a bag is, its id, opening it, its task),
:mod:`hil.ingest.streams` (which topic and field hold the poses), :mod:`hil.ingest.reading` (one pass
over a bag into arrays), :mod:`hil.ingest.cleaning` (time base, cleaning, labels, timing quality),
:mod:`hil.ingest.tables` (the entry points and the files they write).
"""

from hil.ingest.bagfiles import (
    TASK_TOPIC,
    BagKind,
    IngestError,
    NoPoseStreamError,
    bag_kind,
    open_reader,
    read_bag_task,
    sha256_of_bag,
    storage_of,
)
from hil.ingest.cleaning import choose_time, clean, label_latest, timing_report
from hil.ingest.streams import (
    BOOL_TYPE,
    COLLISION_TOPIC,
    HEADER_TYPE,
    POSE_TOPIC,
    PRIMITIVE_TOPIC,
    STRING_TYPE,
    TF_TYPE,
    PoseField,
    PoseStream,
    choose_stream,
    find_pose_streams,
    pose_fields,
    resolve_field,
)
from hil.ingest.tables import (
    COLUMNS,
    IngestResult,
    IngestSummary,
    ingest_bag,
    ingest_many,
    ingest_one,
    quality_dict,
    read_bag,
    write_ingested,
)

__all__ = [
    "BOOL_TYPE",
    "COLLISION_TOPIC",
    "COLUMNS",
    "HEADER_TYPE",
    "POSE_TOPIC",
    "PRIMITIVE_TOPIC",
    "STRING_TYPE",
    "TASK_TOPIC",
    "TF_TYPE",
    "BagKind",
    "IngestError",
    "IngestResult",
    "IngestSummary",
    "NoPoseStreamError",
    "PoseField",
    "PoseStream",
    "bag_kind",
    "choose_stream",
    "choose_time",
    "clean",
    "find_pose_streams",
    "ingest_bag",
    "ingest_many",
    "ingest_one",
    "label_latest",
    "open_reader",
    "pose_fields",
    "quality_dict",
    "read_bag",
    "read_bag_task",
    "resolve_field",
    "sha256_of_bag",
    "storage_of",
    "timing_report",
    "write_ingested",
]
