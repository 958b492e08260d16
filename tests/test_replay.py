"""You see the robot install a tile: a trial of a real (tiny) `hil execute` run replayed in 3-D as one
offline meshcat page, filmed in the pybullet scene as an H.264 MP4, both in the report, and
`hil view` writing the page."""

from __future__ import annotations

import base64
import math
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.config import RobotParams
from hil.geometry import make_transform, matrix_to_quat, rot_z
from hil.robot.export import ExecutedMotion, load_motion
from hil.task import Task

pytest.importorskip("pybullet")
umsgpack = pytest.importorskip("umsgpack")


@pytest.fixture(scope="module")
def evals(replay_evals: Path) -> Path:
    """The eval tree of a tiny real run: ``D1/original`` with two trials of a demonstration replay."""
    return replay_evals


@pytest.fixture(scope="module")
def run_dir(evals: Path) -> Path:
    return evals / "D1" / "original"


def commands_of(page: str) -> list[dict[str, Any]]:
    """The drawing commands of a replay page, decoded as the viewer decodes them (base64, msgpack)."""
    block = page[page.index("var commands = [") : page.index("];", page.index("var commands = ["))]
    return [umsgpack.unpackb(base64.b64decode(b)) for b in re.findall(r'"([A-Za-z0-9+/=]+)"', block)]


def visual_fk(robot: RobotParams, q: np.ndarray) -> dict[str, np.ndarray]:
    """Every visual geometry's world transform at ``q``, straight from Pinocchio."""
    import pinocchio as pin

    from hil import paths

    urdf = paths.kr120_urdf()
    model, geom = pin.buildModelsFromUrdf(
        str(urdf), package_dirs=[str(urdf.parent)], geometry_types=pin.GeometryType.VISUAL
    )
    data, gdata = model.createData(), pin.GeometryData(geom)
    pin.forwardKinematics(model, data, q)
    pin.updateGeometryPlacements(model, data, geom, gdata)
    T = make_transform(rot_z(math.radians(robot.base_yaw_deg)), robot.base)
    return {g.name: T @ gdata.oMg[i].homogeneous for i, g in enumerate(geom.geometryObjects)}


def keys_of(anim: dict[str, Any], path: str, prop: str) -> tuple[np.ndarray, np.ndarray]:
    clip = next(a["clip"] for a in anim["animations"] if a["path"] == path)
    track = next(t for t in clip["tracks"] if t["name"] == f".{prop}")
    return np.array([k["time"] for k in track["keys"]]), np.array([k["value"] for k in track["keys"]])


def test_the_replay_is_one_offline_page_of_the_whole_scene(run_dir: Path, tmp_path: Path) -> None:
    import meshcat
    import pinocchio as pin

    from hil import paths
    from hil.report.replay import KEYFRAMES_PER_S, keyframe_indices, write_replay
    from hil.robot.kinematics import Kinematics
    from hil.robot.sim import stand_boxes

    robot = RobotParams()
    replay = write_replay(run_dir, tmp_path / "r.html", robot=robot)
    motion = load_motion(run_dir)
    assert (replay.trial, replay.success) == (motion.trial, True) and replay.path == tmp_path / "r.html"
    page = replay.path.read_text()
    assert replay.bytes == replay.path.stat().st_size > 1_000_000
    bundle = (Path(meshcat.viewer_assets_path()) / "dist" / "main.min.js").read_text()
    assert bundle in page and "viewer.handle_command_bytearray(bytes)" in page
    # Nothing to fetch: no src/href, no fetch(), no URL outside the bundle and the license comment.
    mine = page.replace(bundle, "")
    mine = mine[mine.index("-->") :]
    assert not re.search(r"src=|href=|fetch\(|https?://|<link", mine)

    cmds = commands_of(page)
    objects = {c["path"]: c["object"] for c in cmds if c["type"] == "set_object"}
    moves = {c["path"]: np.array(c["matrix"]).reshape(4, 4).T for c in cmds if c["type"] == "set_transform"}
    # Every visual mesh of the URDF, the OBJ file as shipped, in the URDF's colour.
    _, geom = pin.buildModelsFromUrdf(
        str(paths.kr120_urdf()), package_dirs=[str(paths.kr120_urdf().parent)],
        geometry_types=pin.GeometryType.VISUAL,
    )  # fmt: skip
    names = [g.name for g in geom.geometryObjects]
    assert len(names) == 9 and sorted(p for p in objects if p.startswith("/hil/robot/")) == sorted(
        f"/hil/robot/{n}" for n in names
    )
    for g in geom.geometryObjects:
        obj = objects[f"/hil/robot/{g.name}"]
        mesh = obj["geometries"][0]
        assert (mesh["type"], mesh["format"]) == ("_meshfile_geometry", "obj")
        assert mesh["data"] == Path(g.meshPath).read_text()
        rgb = np.array([(obj["materials"][0]["color"] >> s) & 0xFF for s in (16, 8, 0)]) / 255
        assert np.allclose(rgb, g.meshColor[:3], atol=1 / 255)
    assert {obj["materials"][0]["color"] for p, obj in objects.items() if "link_2" in p} == {0xF5781A}
    # The grid where the run had it, the stand under the trial's pick-up, the tile, the tool path.
    task = Task.from_dict(motion.task)
    bars = sorted(p for p in objects if p.startswith("/hil/grid/"))
    assert len(bars) == len(task.tbars()) > 8
    for p, b in zip(bars, task.tbars(), strict=True):
        box = objects[p]["geometries"][0]
        assert np.allclose([box["width"], box["height"], box["depth"]], 2 * np.array(b.half_extents))
        assert np.allclose(moves[p][:3, 3], b.center)
    rails = stand_boxes(task.spec, motion.pickup_pose)
    assert [np.allclose(moves[f"/hil/stand/rail_{i}"][:3, 3], r[0]) for i, r in enumerate(rails)] == [
        True
    ] * 2
    tile = objects["/hil/tile"]["geometries"][0]
    assert (tile["type"], tile["width"], tile["height"], tile["depth"]) == (
        "BoxGeometry", task.spec.side, task.spec.side, task.spec.thickness,
    )  # fmt: skip
    line = objects["/hil/tool_path"]
    assert line["object"]["type"] == "Line"
    points = np.frombuffer(line["geometries"][0]["data"]["attributes"]["position"]["array"].data, np.float32)
    kin = Kinematics.from_params(robot)
    assert len(points) == 3 * len(motion.t)
    assert np.allclose(points.reshape(-1, 3)[-1], kin.fk(motion.q[-1])[:3, 3], atol=1e-5)

    # One animation, keyframes at the trial's waypoint times (25 per second plus its events).
    (anim,) = [c for c in cmds if c["type"] == "set_animation"]
    assert anim["options"] == {"play": True, "repetitions": 1}
    idx = keyframe_indices(motion.t, (motion.grasp, motion.transit_end, motion.release), KEYFRAMES_PER_S)
    assert replay.keyframes == len(idx) and abs(len(idx) - KEYFRAMES_PER_S * motion.t[-1]) <= 4
    assert {0, motion.grasp, motion.transit_end, motion.release, len(motion.t) - 1} <= set(idx.tolist())
    animated = {a["path"] for a in anim["animations"]}
    assert animated == {f"/hil/robot/{n}" for n in names if n != "base_link_0"} | {"/hil/tile"}
    for path in animated:
        for prop in ("position", "quaternion"):
            times, _ = keys_of(anim, path, prop)
            assert np.array_equal(times, motion.t[idx]), (path, prop)
    # At a keyframe mid-transit every link is where Pinocchio's FK of that waypoint's joints puts it.
    j = len(idx) // 2
    k = int(idx[j])
    fk = visual_fk(robot, motion.q[k])
    for n in names[1:]:
        _, pos = keys_of(anim, f"/hil/robot/{n}", "position")
        _, quat = keys_of(anim, f"/hil/robot/{n}", "quaternion")
        assert np.allclose(pos[j], fk[n][:3, 3], atol=1e-9), n
        want = matrix_to_quat(fk[n][:3, :3])
        assert min(np.abs(quat[j] - want).max(), np.abs(quat[j] + want).max()) < 1e-9, n
    # ... and the project's own kinematics agrees on the flange-side link.
    assert np.allclose(fk["link_6_0"][:3, 3], kin.fk(motion.q[k], frame="link_6")[:3, 3], atol=1e-9)
    # The tile: on the stand before the grasp, where the simulation left it after the release.
    _, tile_pos = keys_of(anim, "/hil/tile", "position")
    assert np.allclose(tile_pos[0], motion.pickup_pose[:3])
    assert motion.final_tile_pose is not None and np.allclose(tile_pos[-1], motion.final_tile_pose[:3])
    # The same trial gives the same bytes (no uuid1s, no times).
    assert write_replay(run_dir, tmp_path / "again.html", robot=robot).path.read_bytes() == page.encode()


def test_the_view_opens_where_pybullet_would_put_the_camera() -> None:
    import pybullet as p

    from hil.report.replay import eye_offset

    c = p.connect(p.DIRECT)
    try:
        for yaw, pitch in ((-60.0, 12.0), (-125.0, 12.0), (30.0, -20.0)):
            target = np.array([3.0, 0.5, 1.5])
            V = np.array(
                p.computeViewMatrixFromYawPitchRoll(target.tolist(), 3.8, yaw, pitch, 0, 2, physicsClientId=c)
            )
            V = V.reshape(4, 4).T
            eye = -V[:3, :3].T @ V[:3, 3]
            assert np.allclose(eye - target, eye_offset(yaw, pitch, 3.8), atol=1e-5)
    finally:
        p.disconnect(c)


def test_importing_meshcat_starts_no_server_thread_or_socket() -> None:
    code = """
import os, numpy, threading
def sockets():
    out = []
    for fd in os.listdir('/proc/self/fd'):
        try:
            out.append(os.readlink(f'/proc/self/fd/{fd}'))
        except OSError:
            pass
    return sorted(x for x in out if x.startswith('socket:'))
def threads():
    return int(open('/proc/self/status').read().split('Threads:')[1].split()[0])
before = (threads(), sockets())
import meshcat.animation, meshcat.commands, meshcat.geometry
import hil.report.replay
after = (threads(), sockets())
children = open(f'/proc/self/task/{os.getpid()}/children').read().split()
print(before == after, children, threading.active_count())
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["True", "[]", "1"], out


def test_a_trial_on_video_is_an_h264_mp4_of_the_same_physics(run_dir: Path, tmp_path: Path) -> None:
    import imageio_ffmpeg

    from hil.report.video import VIDEO_SPEEDUP, frame_indices, write_video

    motion: ExecutedMotion = load_motion(run_dir)
    video = write_video(motion, tmp_path / "t.mp4", RobotParams(), size=(320, 240), fps=10, hold_s=0.5)
    # A frame per filmed waypoint, the settled scene, and that held for half a second in all.
    assert video.frames == len(frame_indices(motion.t, 10, VIDEO_SPEEDUP)) + 1 + 4
    assert 3.0 < video.seconds < 5.0 and video.bytes == (tmp_path / "t.mp4").stat().st_size
    reader = imageio_ffmpeg.read_frames(str(tmp_path / "t.mp4"))
    meta = next(reader)
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p")
    assert meta["size"] == (320, 240) and meta["fps"] == 10
    frames = [np.frombuffer(f, np.uint8).reshape(240, 320, 3) for f in reader]
    assert len(frames) == video.frames
    assert len(np.unique(frames[0].reshape(-1, 3) // 16, axis=0)) > 10  # the scene, not a blank image
    assert np.abs(frames[0].astype(int) - frames[len(frames) // 2]).mean() > 1  # and it moves
    # What was filmed is the trial's own physics: the tile ends where the trial left it.
    assert motion.final_tile_pose is not None
    assert np.linalg.norm(video.final_tile_pose[:3] - motion.final_tile_pose[:3]) < 1e-4
    with pytest.raises(ValueError, match="even"):
        write_video(motion, tmp_path / "odd.mp4", RobotParams(), size=(321, 240))
    assert not (tmp_path / "odd.mp4").exists()


def test_the_report_shows_each_task_in_3d_and_on_video(evals: Path, tmp_path: Path) -> None:
    from hil.report import write_report
    from tests.test_report import execution_only

    inputs = execution_only(tmp_path, evals / "table3.json", evals)
    out = tmp_path / "report"
    (out / "video").mkdir(parents=True)
    (out / "video" / "D9_old_trial001.mp4").write_bytes(b"stale")
    text = write_report(out, inputs).read_text()
    section = text[text.index("See it") : text.index("<h3>Failed trials</h3>")]
    assert "<h4>D1 / original</h4>" in section
    assert "<iframe src='replay/D1_original_trial000.html' loading='lazy'" in section
    assert "<video src='video/D1_original_trial000.mp4' controls" in section
    assert (out / "replay" / "D1_original_trial000.html").stat().st_size > 1_000_000
    assert (out / "video" / "D1_original_trial000.mp4").read_bytes()[4:8] == b"ftyp"
    assert sorted(p.name for p in (out / "video").iterdir()) == ["D1_original_trial000.mp4"]  # stale one gone


def test_hil_view_writes_the_page_and_names_what_is_missing(run_dir: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from hil.cli import app

    runner = CliRunner()
    from hil.cli.view import default_page

    before = sorted(p.name for p in run_dir.iterdir())
    res = runner.invoke(app, ["view", str(run_dir), "--no-open"])
    assert res.exit_code == 0, res.output
    page = default_page(run_dir)
    assert f"wrote {page}: trial 0 (succeeded)" in res.output
    assert "MeshCat.Viewer" in page.read_text()
    assert sorted(p.name for p in run_dir.iterdir()) == before  # nothing added to the run (a DVC output)
    res = runner.invoke(
        app, ["view", str(run_dir), "--trial", "1", "--out", str(tmp_path / "t1.html"), "--no-open"]
    )
    assert res.exit_code == 0 and (tmp_path / "t1.html").is_file(), res.output

    def error(args: list[str]) -> str:
        r = runner.invoke(app, ["view", *args, "--no-open"])
        lines = [ln for ln in r.output.splitlines() if ln.startswith("error: ")]
        assert r.exit_code == 1 and len(lines) == 1, r.output
        return lines[0]

    assert f"{tmp_path / 'none' / 'execution.json'}: no such file" in error([str(tmp_path / "none")])
    assert f"{run_dir / 'execution.json'}: no trial 7 (trials 0..1)" in error([str(run_dir), "--trial", "7"])
