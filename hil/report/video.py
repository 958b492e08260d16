"""A trial on video: its recorded joints run again in the pybullet scene, filmed, as an H.264 MP4.

:func:`write_video` replays an :class:`hil.robot.motion.ExecutedMotion` as
:func:`hil.robot.export.replay` does (the same scene, the grid where the run had it, the tile on the
stand at the trial's pick-up pose, position control and physics), so the film shows what the
simulation did, a jammed tile included. Frames are the scene's own offscreen renders
(:meth:`hil.robot.sim.CeilingScene.image`: TinyRenderer, the key frames' camera, aimed at the middle
of the scene, :func:`hil.report.replay.scene_centre`, from the replay's side,
:data:`hil.report.replay.VIEW_YAW_DEG`), taken as the motion reaches the waypoints of
:func:`frame_indices` (``fps`` frames per second of video, the motion ``speedup`` times faster than
it ran), then the settled scene held for ``hold_s``. They are encoded by imageio-ffmpeg's own
ffmpeg: H.264, yuv420p, even frame sizes, ``+faststart`` (plays in a browser as it loads).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from hil.geometry import Array
from hil.robot.sim import CeilingScene

if TYPE_CHECKING:
    from hil.config import RobotParams
    from hil.robot.motion import ExecutedMotion

VIDEO_SIZE = (480, 360)  # the key frames' size
VIDEO_FPS = 10
VIDEO_SPEEDUP = 4.0  # a 13 s trial in about 3 s
HOLD_S = 0.5


@dataclass(frozen=True)
class Video:
    """A written video: the file, its trial and outcome, frames, size, length, and what it took."""

    path: Path
    trial: int
    success: bool
    frames: int
    width: int
    height: int
    fps: int
    seconds: float
    wall_s: float
    bytes: int
    final_tile_pose: Array  # (7,) where the filmed replay left the tile


def frame_indices(t: Array, fps: float, speedup: float) -> NDArray[np.intp]:
    """Waypoints of ``t (m,)`` filmed: the first at or after each ``speedup / fps`` s of motion (one
    per video frame), each once, and the last."""
    ticks = np.arange(0.0, float(t[-1]), speedup / fps)
    idx = np.searchsorted(t, ticks - 1e-9)
    return np.unique(np.clip(np.append(idx, len(t) - 1), 0, len(t) - 1))


class _FilmedScene(CeilingScene):
    """The ceiling scene, its snapshots kept in memory as RGB frames ``(h, w, 3)`` instead of PNGs."""

    def __init__(self, *args: Any, size: tuple[int, int], target: Array, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.size = size
        self.target = target
        self.frames: list[NDArray[np.uint8]] = []

    def render(self, path: str | Path, **_: Any) -> Path:
        from hil.report.replay import VIEW_DISTANCE_M, VIEW_YAW_DEG

        w, h = self.size
        rgba = self.image(
            width=w, height=h, target=self.target, yaw_deg=VIEW_YAW_DEG, distance_m=VIEW_DISTANCE_M
        )
        self.frames.append(np.ascontiguousarray(rgba[..., :3]))
        return Path(path)


def write_video(
    motion: ExecutedMotion,
    out: Path,
    robot: RobotParams,
    *,
    size: tuple[int, int] = VIDEO_SIZE,
    fps: int = VIDEO_FPS,
    speedup: float = VIDEO_SPEEDUP,
    hold_s: float = HOLD_S,
) -> Video:
    """Film ``motion`` (module docstring) into ``out`` (an ``.mp4``, written to a temporary sibling
    and renamed into place); ``robot`` is the ``execute.robot`` of its run."""
    from hil.report.replay import scene_centre

    w, h = size
    if w % 2 or h % 2 or w <= 0 or h <= 0:
        raise ValueError(f"video size must be positive and even (H.264, yuv420p), got {w}x{h}")
    t0 = time.perf_counter()
    site = motion.site()
    centre = scene_centre(robot, motion.pickup_pose, site)
    shots = {int(k): Path(f"frame{k:05d}") for k in frame_indices(motion.t, fps, speedup)}
    scene = _FilmedScene(site, robot, motion.pickup_pose, size=size, target=centre)
    with scene:
        res = motion.execute_in(scene, snapshots=shots)
        scene.render("settled")
        frames = scene.frames + [scene.frames[-1]] * max(0, round(hold_s * fps) - 1)
    out = Path(out)
    _encode(frames, out, size, fps)
    return Video(
        path=out,
        trial=motion.trial,
        success=motion.success,
        frames=len(frames),
        width=w,
        height=h,
        fps=fps,
        seconds=len(frames) / fps,
        wall_s=time.perf_counter() - t0,
        bytes=out.stat().st_size,
        final_tile_pose=np.asarray(res.final_tile_pose, dtype=float),
    )


def _encode(frames: list[NDArray[np.uint8]], out: Path, size: tuple[int, int], fps: int) -> None:
    """H.264 (yuv420p) MP4 of RGB ``frames`` at ``fps``, through a temporary sibling."""
    import imageio_ffmpeg

    from hil.io import staged_file

    out.parent.mkdir(parents=True, exist_ok=True)
    with staged_file(out, suffix=out.suffix) as tmp:  # ffmpeg picks the container by the extension
        writer = imageio_ffmpeg.write_frames(
            str(tmp), size, fps=fps, codec="libx264", pix_fmt_in="rgb24", pix_fmt_out="yuv420p",
            quality=5, macro_block_size=2, ffmpeg_log_level="error",
            output_params=["-preset", "veryfast", "-movflags", "+faststart"],
        )  # fmt: skip
        writer.send(None)  # start ffmpeg
        try:
            for f in frames:
                writer.send(f)
        finally:
            writer.close()  # waits for ffmpeg to finish the file
