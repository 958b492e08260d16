"""The report's replays and videos: for every executed task (a Table-3 cell), the 3-D replay
(:mod:`hil.report.replay`) and the video (:mod:`hil.report.video`) of one successful trial, and the
video of every failed trial the execute stage rendered a key frame of.

They are made from the task's ``execution.json`` and ``trajectories.parquet`` (``hil execute``
keeps every planned trial's joints), into the report directory: ``replay/<dataset>_<location>_trialNNN.html``
and ``video/<dataset>_<location>_trialNNN.mp4``. A task with no successful trial gets the replay
of its first trial that has a joint trajectory; a failed trial without one (no plan) has no video.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from hil.config import RobotParams
    from hil.report.replay import Replay
    from hil.report.video import Video

REPLAY_DIR = "replay"
VIDEO_DIR = "video"


@dataclass
class CellMedia:
    """One task's replay and videos (paths inside the report directory), and what they cost."""

    dataset: str
    location: str
    replay: Replay | None = None
    video: Video | None = None  # the replayed trial's
    failures: list[tuple[dict[str, Any], Video]] = field(default_factory=list)  # (record, video)
    note: str = ""
    wall_s: float = 0.0


def _trials_with_motion(task_dir: Path) -> set[int]:
    import pyarrow.parquet as pq

    from hil.robot.motion import TRAJECTORIES_FILE, ExportError

    path = task_dir / TRAJECTORIES_FILE
    if not path.is_file():
        return set()
    try:
        trials = pq.read_table(path, columns=["trial"]).column("trial").unique().to_pylist()
    except (OSError, ValueError, KeyError) as e:  # pyarrow's errors are OSError / ValueError kinds
        raise ExportError(f"{path}: not a trajectories table ({type(e).__name__}: {e})") from None
    return {int(v) for v in trials}


def cell_media(task_dir: Path, out: Path, robot: RobotParams, dataset: str, location: str) -> CellMedia:
    """Make task ``task_dir``'s replay and videos under ``out`` (the report directory)."""
    from hil.report.replay import write_motion_replay
    from hil.report.video import write_video
    from hil.robot.motion import EXECUTION_FILE, load_motion

    t0 = time.perf_counter()
    cell = CellMedia(dataset, location)
    doc_p = task_dir / EXECUTION_FILE
    records = json.loads(doc_p.read_text()).get("records", []) if doc_p.is_file() else []
    moved = _trials_with_motion(task_dir)
    shown = [r for r in records if int(r["trial"]) in moved]
    if not shown:
        cell.note = "no trial has a joint trajectory (none was planned, or the run predates them)"
        return cell
    chosen = next((r for r in shown if r.get("success")), shown[0])
    stem = f"{dataset}_{location}"
    motion = load_motion(task_dir, int(chosen["trial"]))
    name = f"{stem}_trial{motion.trial:03d}"
    cell.replay = write_motion_replay(
        motion, out / REPLAY_DIR / f"{name}.html", robot, title=f"{dataset} / {location}"
    )
    cell.video = write_video(motion, out / VIDEO_DIR / f"{name}.mp4", robot)
    for r in shown:
        n = int(r["trial"])
        if r.get("success") or not (task_dir / "frames" / f"trial{n:03d}_failure.png").is_file():
            continue
        if n == motion.trial:
            cell.failures.append((r, cell.video))
            continue
        video = write_video(load_motion(task_dir, n), out / VIDEO_DIR / f"{stem}_trial{n:03d}.mp4", robot)
        cell.failures.append((r, video))
    if not chosen.get("success"):
        cell.note = "no trial succeeded: the replay is of the first planned trial"
    cell.wall_s = time.perf_counter() - t0
    return cell


def clear_media(out: Path) -> None:
    """Remove the replays and videos of an earlier report in ``out`` (trials change between runs)."""
    for sub, pattern in ((REPLAY_DIR, "*.html"), (VIDEO_DIR, "*.mp4")):
        for old in (out / sub).glob(pattern):
            old.unlink()
