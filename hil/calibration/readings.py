"""Calibration readings: tracker poses recorded at known reference points, from bags or simulation.

A reading is a tracker pose ``pose_dtec (7,)`` in the DTEC frame (already mapped Unity -> ROS by
:mod:`hil.geometry`), tagged with the name of the reference point it was recorded at (a grid cell's 4
corners and its centre, :func:`hil.task.calibration_points`, world positions ``(3,)``). The jig holds
the tracker level and grid-aligned: its world orientation ``q_world_jig (4,)`` is known. Bags carry
the poses on ``/dtec/tile/pose``, the point being held on ``/dtec/calibration/point`` (JSON ``name``,
``world``) and the site on ``/dtec/task`` (JSON ``site``). Units: metres; quaternions scalar-last
``(x, y, z, w)``. Also :class:`CalibrationError`, the package's error for untrustworthy inputs.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.geometry import Array, matrix_to_quat, rot_z
from hil.task import Task, calibration_points

POSE_TOPIC = "/dtec/tile/pose"
POINT_TOPIC = "/dtec/calibration/point"
TASK_TOPIC = "/dtec/task"
_SITE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")  # a site name is also a file name


class CalibrationError(ValueError):
    """Readings that cannot give a trustworthy transform; the message says which and why."""


@dataclass(frozen=True)
class CalibrationReadings:
    """Tracker readings at reference points.

    ``pose_dtec (m, 7)`` tracker poses in the DTEC frame; ``point_name (m,)`` the reference point
    each reading belongs to; ``ref_points`` world positions ``(3,)`` by name; ``q_world_jig (4,)``
    the jig's known orientation in the world (xyzw); ``sources`` where the readings came from;
    ``site`` the site (room) they were recorded at, if the recording says so.
    """

    pose_dtec: Array
    point_name: NDArray[np.str_]
    ref_points: dict[str, Array]
    q_world_jig: Array
    sources: list[str] = field(default_factory=list)
    site: str | None = None

    def __post_init__(self) -> None:
        if self.pose_dtec.ndim != 2 or self.pose_dtec.shape[1] != 7:
            raise CalibrationError(f"pose_dtec must be (m, 7), got {self.pose_dtec.shape}")
        if len(self.point_name) != len(self.pose_dtec):
            raise CalibrationError(
                f"point_name has {len(self.point_name)} entries for {len(self.pose_dtec)} readings"
            )
        unknown = sorted(set(self.point_name.tolist()) - set(self.ref_points))
        if unknown:
            raise CalibrationError(
                f"readings at unknown reference points {unknown}; known: {sorted(self.ref_points)}"
            )
        if not np.all(np.isfinite(self.pose_dtec)):
            raise CalibrationError("pose_dtec holds non-finite values")

    @property
    def locations(self) -> list[str]:
        """Names of the reference points that have readings, in a stable order."""
        return sorted(set(self.point_name.tolist()))


def jig_orientation(task: Task) -> Array:
    """The jig's orientation in the world ``(4,)``: level and aligned with the grid (yaw only)."""
    return matrix_to_quat(rot_z(task.yaw))


def readings_from_recording(rec: Any, task: Task) -> CalibrationReadings:
    """Readings from a simulated ``CalibrationRecording`` (``pose_dtec (m, 7)``, ``point_name (m,)``).

    Reference points come from :func:`hil.task.calibration_points` for ``task``, never from the
    recording, so a recording of the wrong cell fails the fit instead of silently agreeing.
    """
    pose = np.asarray(rec.pose_dtec, dtype=float)
    names = np.asarray(rec.point_name).astype(str)
    recorded = getattr(rec, "recorded", None)
    if recorded is not None:
        keep = np.asarray(recorded, dtype=bool)
        pose, names = pose[keep], names[keep]
    return CalibrationReadings(
        pose_dtec=pose,
        point_name=names,
        ref_points=calibration_points(task),
        q_world_jig=jig_orientation(task),
        sources=["simulated"],
        site=(getattr(rec, "meta", None) or {}).get("site"),
    )


def check_site_name(site: str) -> str:
    """``site`` if it can name a file (``data/calibration/<site>.json``), else :class:`CalibrationError`."""
    if not isinstance(site, str) or not _SITE_NAME.fullmatch(site):
        raise CalibrationError(
            f"site {site!r}: a site name must be letters, digits, '.', '_' or '-' (it names the artifact file)"
        )
    return site


def recorded_site(paths: Sequence[Path]) -> str | None:
    """The site the calibration bags say they were recorded at (``/dtec/task`` JSON ``site``), or None.

    Bags of different sites cannot make one calibration: :class:`CalibrationError` naming them.
    """
    from contextlib import closing

    from hil.ingest import open_reader

    sites: dict[str, str] = {}
    for path in paths:
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such calibration bag")
        with closing(open_reader(path)) as reader:  # an unreadable bag: IngestError naming it
            conns = [c for c in reader.connections if c.topic == TASK_TOPIC]
            for conn, _, raw in reader.messages(connections=conns):
                try:
                    site = json.loads(reader.deserialize(raw, conn.msgtype).data).get("site")
                except (ValueError, AttributeError):
                    continue  # a task message that is not ours says nothing about the site
                if site:
                    sites[str(path)] = str(site)
                break
    if len(set(sites.values())) > 1:
        raise CalibrationError(f"calibration bags from different sites (one calibration per room): {sites}")
    return next(iter(sites.values()), None)


def read_calibration_bags(paths: Sequence[Path], task: Task) -> CalibrationReadings:
    """Readings from calibration bags (ROS1 ``.bag`` or ROS2 directories / ``.mcap``).

    Every ``/dtec/tile/pose`` message is assigned to the latest ``/dtec/calibration/point`` message
    before it (bag receive time); poses before the first point message are dropped. The point
    message's ``world`` must agree with ``task``'s reference point within 1 mm, else the given
    location is wrong and we say so.
    """
    ref = calibration_points(task)
    site = recorded_site(paths)
    poses: list[Array] = []
    names: list[NDArray[np.str_]] = []
    for path in paths:
        pose, name = _bag_readings(Path(path), ref, task)
        poses.append(pose)
        names.append(name)
    return CalibrationReadings(
        pose_dtec=np.concatenate(poses),
        point_name=np.concatenate(names),
        ref_points=ref,
        q_world_jig=jig_orientation(task),
        sources=[str(p) for p in paths],
        site=site,
    )


def _bag_readings(path: Path, ref: dict[str, Array], task: Task) -> tuple[Array, NDArray[np.str_]]:
    """One bag's tracker poses ``(m, 7)`` and the reference point ``(m,)`` each was recorded at.

    A pose belongs to the latest point message at or before its receive time; earlier poses go.
    """
    from contextlib import closing

    from hil.ingest import open_reader

    if not path.exists():
        raise FileNotFoundError(f"{path}: no such calibration bag")
    point_t: list[int] = []
    point_n: list[str] = []
    pose_t: list[int] = []
    pose_v: list[list[float]] = []
    with closing(open_reader(path)) as reader:  # an unreadable bag: IngestError naming it
        conns = [c for c in reader.connections if c.topic in (POSE_TOPIC, POINT_TOPIC)]
        if not any(c.topic == POINT_TOPIC for c in conns):
            raise CalibrationError(f"{path}: no {POINT_TOPIC} messages; not a calibration recording")
        for conn, ts, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == POINT_TOPIC:
                name = _point_name(path, msg, ref, task)
                point_t.append(ts)
                point_n.append(name)
            else:
                p, o = msg.pose.position, msg.pose.orientation
                pose_t.append(ts)
                pose_v.append([p.x, p.y, p.z, o.x, o.y, o.z, o.w])
    if not pose_v:
        raise CalibrationError(f"{path}: no {POSE_TOPIC} messages")
    idx = np.searchsorted(np.asarray(point_t), np.asarray(pose_t), side="right") - 1
    ok = idx >= 0
    return np.asarray(pose_v, dtype=float)[ok], np.asarray(point_n, dtype=str)[idx[ok]]


def _point_name(path: Path, msg: Any, ref: dict[str, Array], task: Task) -> str:
    """The reference point a ``/dtec/calibration/point`` message names, checked against ``task``'s."""
    try:
        d = json.loads(msg.data)
        name, world = str(d["name"]), np.asarray(d["world"], dtype=float)
    except (ValueError, KeyError, TypeError) as e:
        raise CalibrationError(f"{path}: bad {POINT_TOPIC} message {msg!r}: {e}") from None
    if name not in ref:
        raise CalibrationError(f"{path}: unknown calibration point {name!r}")
    if np.linalg.norm(world - ref[name]) > 1e-3:
        raise CalibrationError(
            f"{path}: point {name} is at {world.tolist()} in the bag but at "
            f"{ref[name].round(4).tolist()} for location {list(task.location)} "
            f"(tile {task.tile}); wrong --location or --tile?"
        )
    return name
