"""An executed trial replayed in 3-D: one self-contained HTML file, meshcat's own viewer, no server.

From a ``hil execute --out RUN_DIR`` run (``execution.json`` and ``trajectories.parquet``, read by
:func:`hil.robot.motion.load_motion`), :func:`write_replay` writes one HTML file that opens from
``file://`` in any browser with no network: meshcat's viewer bundle (``meshcat/viewer/dist/main.min.js``,
inlined) followed by the drawing commands. Each command is built from meshcat's own classes
(``meshcat.commands.SetObject`` / ``SetTransform`` / ``SetProperty`` / ``SetAnimation``,
``meshcat.geometry``, ``meshcat.animation``), packed as meshcat's server packs it for its static
HTML (``umsgpack.packb(cmd.lower())``, base64) and handed to ``viewer.handle_command_bytearray``.
Nothing is started: no meshcat ``Visualizer``, no zmq or tornado server, no tunnel. (Importing
``meshcat`` imports its server module and makes an idle zmq context; it opens no socket.) Unlike the
server's page, which ``fetch``es each command from a ``data:`` URL (promises that may settle in any
order), the commands here are decoded in place, one after the other, in the order they were written.

The scene, world frame, metres, z up (meshcat paths):

- ``/hil/robot/<geometry>``: every visual mesh of the URDF, named as Pinocchio's visual
  ``GeometryModel`` names them (``base_link_0``, ``link_1_0``, ``link_1_1``, ...), the mesh files as
  shipped (the KR120's OBJ files, not decimated: 2.5 MB of the 3.8 MB page; COLLADA and STL are
  handed to the viewer's loaders the same way), scaled by the URDF's mesh scale, coloured by its
  materials (else by the file name: ``black`` / ``orange``); placed at each waypoint by Pinocchio's
  forward kinematics of that geometry model (``updateGeometryPlacements``) and the robot's base pose
  (``RobotParams.base``, ``base_yaw_deg``);
- ``/hil/grid/bar_NNN``: the T-bars (:meth:`hil.task.Task.tbars`) where the run had the grid (the task
  moved by its ``site_offset_m``); ``/hil/stand/rail_N``: the pick-up stand
  (:func:`hil.robot.sim.stand_boxes` under the trial's pick-up pose);
- ``/hil/tile``: the tile (a box of the task's ``TileSpec``): on the stand at ``pickup_pose`` before
  the grasp, held by the tool from the grasp to the release (kinematically, at the grip the grasp
  made), where the simulation left it (``final_tile_pose``) after the release;
- ``/hil/tool_path``: the tool centre point's path, every waypoint, as a line.

The page opens looking at the middle of the scene from where the video's camera is
(:func:`view_commands`; meshcat's camera orbits its world origin, so ``/hil`` is drawn shifted by
minus that middle: the poses under it are world poses). A caption names the trial and its events.

Time: one meshcat ``Animation`` whose keyframe times are the trial's waypoint times (s from its
start; the clip's fps is 1, so the viewer's time scrubber reads seconds), about
``keyframes_per_s`` of them per second plus the grasp, the start of lowering, the release and the
last waypoint. It plays once when the page opens; "Open Controls" -> Animations -> default has
play, pause, reset and the time scrubber.
"""

from __future__ import annotations

import base64
import html
import math
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from hil.geometry import Array, make_transform, pose_to_matrix, rot_z

if TYPE_CHECKING:
    from hil.config import RobotParams
    from hil.robot.motion import ExecutedMotion

REPLAY_FILE = "replay.html"
ROOT = "hil"
KEYFRAMES_PER_S = 25.0
_PALETTE = {"black": 0x0D0D0D, "orange": 0xF5781A}  # KUKA colours, for meshes without a URDF material
_DEFAULT_COLOR = 0x999999
_PATH_COLOR = 0x1F77B4
_NAMESPACE = uuid.UUID("6f1c7c36-2f57-4a59-9a0e-6a5f3ad1b0c1")  # element uuids derive from scene paths
# The view of the replay and the video: the middle of the scene (scene_centre) from below the
# ceiling as the key frames' camera (hil.robot.sim), from the side where the stand and the cell are
# apart on screen and the whole arm is in view; VIEW_DISTANCE_M for pybullet's 55 deg field of view.
VIEW_YAW_DEG = -125.0
VIEW_DISTANCE_M = 3.8
MESHCAT_FOV_DEG = 75.0  # meshcat's default camera


@dataclass(frozen=True)
class Replay:
    """A written replay: the file, its trial, outcome, keyframes and size."""

    path: Path
    trial: int
    success: bool
    keyframes: int
    duration_s: float
    bytes: int


class RobotVisuals:
    """The URDF's visual meshes and their world placements (Pinocchio): ``placements(q)`` gives each
    visual geometry's ``(4, 4)`` world transform at joints ``q (nq,)``."""

    def __init__(self, robot: RobotParams) -> None:
        import pinocchio as pin

        from hil.robot.kinematics import base_transform

        self._pin = pin
        urdf = robot.urdf_path
        if not urdf.is_file():
            raise FileNotFoundError(f"robot URDF not found: {urdf}")
        self.model, self.geometry = pin.buildModelsFromUrdf(
            str(urdf), package_dirs=[str(urdf.parent)], geometry_types=pin.GeometryType.VISUAL
        )
        self.data = self.model.createData()
        self.geometry_data = pin.GeometryData(self.geometry)
        self.T_world_base = base_transform(robot)
        self.names = [str(g.name) for g in self.geometry.geometryObjects]
        # Geometry on the root (a fixed base) never moves: one transform, no animation track.
        self.fixed = {str(g.name) for g in self.geometry.geometryObjects if int(g.parentJoint) == 0}
        self.meshes = {str(g.name): Path(str(g.meshPath)) for g in self.geometry.geometryObjects}
        self.colors = {str(g.name): _mesh_color(g) for g in self.geometry.geometryObjects}
        self.scales = {
            str(g.name): np.asarray(g.meshScale, dtype=float) for g in self.geometry.geometryObjects
        }
        self._mesh: dict[str, tuple[str | bytes, str]] = {}

    def placements(self, q: Array) -> dict[str, Array]:
        """World transform ``(4, 4)`` of every visual geometry at joints ``q (nq,)``."""
        pin = self._pin
        pin.forwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        pin.updateGeometryPlacements(self.model, self.data, self.geometry, self.geometry_data)
        return {
            n: self.T_world_base @ self.geometry_data.oMg[i].homogeneous for i, n in enumerate(self.names)
        }

    def mesh(self, name: str) -> tuple[str | bytes, str]:
        """The mesh file of geometry ``name`` (read once) and its format: OBJ and COLLADA as text,
        STL as bytes (the formats meshcat's viewer loads)."""
        if name not in self._mesh:
            path = self.meshes[name]
            fmt = path.suffix.lower().lstrip(".")
            if fmt not in ("obj", "dae", "stl"):
                raise ValueError(f"{path}: the replay draws .obj, .dae and .stl visual meshes, not .{fmt}")
            self._mesh[name] = (path.read_bytes() if fmt == "stl" else path.read_text(), fmt)
        return self._mesh[name]


def _mesh_color(g: Any) -> tuple[int, float]:
    """``(0xRRGGBB, opacity)`` of a Pinocchio geometry: its URDF material, else its file name's colour."""
    if bool(getattr(g, "overrideMaterial", False)):
        r, gr, b, a = (float(v) for v in np.asarray(g.meshColor, dtype=float))
        return (round(255 * r) << 16) | (round(255 * gr) << 8) | round(255 * b), a
    stem = Path(str(g.meshPath)).stem.lower()
    return next((c for word, c in _PALETTE.items() if word in stem), _DEFAULT_COLOR), 1.0


_VISUALS: dict[str, RobotVisuals] = {}


def robot_visuals(robot: RobotParams) -> RobotVisuals:
    """The :class:`RobotVisuals` of ``robot``, built (and its meshes read) once per process."""
    key = robot.model_dump_json()
    if key not in _VISUALS:
        _VISUALS[key] = RobotVisuals(robot)
    return _VISUALS[key]


def keyframe_indices(t: Array, events: tuple[int, ...], per_s: float | None) -> NDArray[np.intp]:
    """Waypoints kept as keyframes: the first waypoint at or after each ``1/per_s`` s tick of
    ``t (m,)``, the ``events`` and the first and last; every waypoint when ``per_s`` is None."""
    n = len(t)
    if per_s is None or n <= 2:
        return np.arange(n)
    ticks = np.arange(0.0, float(t[-1]), 1.0 / per_s)
    idx = np.searchsorted(t, ticks - 1e-9)
    keep = np.concatenate([idx, [0, n - 1], [e for e in events if 0 <= e < n]])
    return np.unique(np.clip(keep, 0, n - 1))


def tile_matrices(motion: ExecutedMotion, robot: RobotParams) -> Array:
    """The tile's world transform ``(m, 4, 4)`` at every waypoint: on the stand before the grasp,
    at the tool's grip from the grasp to the release, the simulated final pose after it."""
    from hil.robot.planning import cached_kinematics

    kin = cached_kinematics(robot)
    T_pick = pose_to_matrix(motion.pickup_pose)
    grip = np.linalg.inv(kin.fk(motion.q[motion.grasp])) @ T_pick
    out = np.empty((len(motion.t), 4, 4))
    held = T_pick
    for k, q in enumerate(motion.q):
        if k < motion.grasp:
            out[k] = T_pick
        elif k <= motion.release:
            out[k] = held = kin.fk(q) @ grip
        else:
            out[k] = held if motion.final_tile_pose is None else pose_to_matrix(motion.final_tile_pose)
    return out


def tool_positions(motion: ExecutedMotion, robot: RobotParams) -> Array:
    """The tool centre point's world position ``(m, 3)`` at every waypoint."""
    from hil.robot.planning import cached_kinematics

    kin = cached_kinematics(robot)
    return np.array([kin.fk(q)[:3, 3] for q in motion.q])


def _named(element: Any, key: str) -> Any:
    """``element`` with a uuid derived from ``key`` (meshcat draws uuid1s: the host's MAC and the
    time, in every file), so the same trial gives the same bytes."""
    element.uuid = str(uuid.uuid5(_NAMESPACE, key))
    return element


def _path(*parts: str) -> Any:
    from meshcat.path import Path as MeshcatPath

    return MeshcatPath((ROOT, *parts))


def _box(key: str, lengths: Sequence[float], rgba: Sequence[float]) -> Any:
    import meshcat.geometry as g

    geometry = _named(g.Box(list(lengths)), f"{key}/geometry")
    material = _named(
        g.MeshPhongMaterial(color=_rgb(rgba), opacity=float(rgba[3]) if len(rgba) > 3 else 1.0),
        f"{key}/material",
    )
    return _named(g.Mesh(geometry, material), key)


def _rgb(rgba: Sequence[float]) -> int:
    r, gr, b = (round(255 * float(v)) for v in rgba[:3])
    return (r << 16) | (gr << 8) | b


def _mesh(key: str, data: str | bytes, fmt: str, scale: Array, color: tuple[int, float]) -> Any:
    import meshcat.geometry as g

    material = _named(g.MeshPhongMaterial(color=color[0], opacity=color[1]), f"{key}/material")
    geometry = MeshFile(
        data, fmt, str(uuid.uuid5(_NAMESPACE, f"{key}/geometry")), tuple(float(v) for v in scale)
    )
    return _named(g.Mesh(geometry, material), key)


@dataclass(frozen=True)
class MeshFile:
    """A mesh file as a meshcat geometry (the interface ``meshcat.geometry.Object`` lowers), lowered as
    ``_meshfile_geometry`` and scaled by its object's matrix (the URDF's mesh scale). meshcat 0.3.2's
    own ``ObjMeshGeometry`` cannot be constructed, and its ``from_file`` lowers to the deprecated
    ``_meshfile``, which the viewer warns about."""

    data: str | bytes
    format: str
    uuid: str
    scale: tuple[float, ...] = (1.0, 1.0, 1.0)

    def intrinsic_transform(self) -> Array:
        return np.diag([*self.scale, 1.0])

    def lower(self, object_data: Any = None) -> dict[str, Any]:
        return {"type": "_meshfile_geometry", "uuid": self.uuid, "format": self.format, "data": self.data}

    def lower_in_object(self, object_data: dict[str, Any]) -> str:
        object_data.setdefault("geometries", []).append(self.lower(object_data))
        return self.uuid


def scene_centre(robot: RobotParams, pickup_pose: Array, site: Any) -> Array:
    """The middle of what a trial moves through ``(3,)`` (world, m): the mean of the robot's base
    raised 1 m, the tile's pick-up position and the cell centre of ``site`` (a Task). The replay's
    view and the video's camera look at it."""
    base = np.asarray(robot.base, dtype=float) + np.array([0.0, 0.0, 1.0])
    centre: Array = np.mean([base, np.asarray(pickup_pose, dtype=float)[:3], site.cell_center(0)], axis=0)
    return centre


def view_commands(centre: Array) -> list[Any]:
    """The view when the page opens, centred on ``centre (3,)`` (world). meshcat's camera controls
    orbit about, and look at, its world origin (``/Cameras/default`` moves the camera, not what it
    looks at), so the scene is shifted instead: ``/hil`` (and meshcat's floor grid and axes, which
    mark the world's origin and floor) by ``-centre``. The camera is where the video's is
    (:data:`VIEW_YAW_DEG`, the key frames' pitch: from below the ceiling), at the distance that
    frames the scene alike with meshcat's field of view; it sits in ``/Cameras/default/rotated``,
    whose frame is y up (three.js)."""
    from meshcat.commands import SetProperty, SetTransform
    from meshcat.path import Path as MeshcatPath

    from hil.robot.sim import CAMERA_FOV_DEG, CAMERA_PITCH_DEG

    shift = make_transform(t=-np.asarray(centre, dtype=float))
    # As far as the video's camera, scaled to meshcat's wider field of view: the same framing.
    scale = math.tan(math.radians(CAMERA_FOV_DEG) / 2) / math.tan(math.radians(MESHCAT_FOV_DEG) / 2)
    d = eye_offset(VIEW_YAW_DEG, CAMERA_PITCH_DEG, VIEW_DISTANCE_M * scale)
    camera = MeshcatPath(("Cameras", "default", "rotated", "<object>"))
    return [
        SetTransform(shift, _path()),
        SetTransform(shift, MeshcatPath(("Grid",))),
        SetTransform(shift, MeshcatPath(("Axes",))),
        SetProperty("position", [float(d[0]), float(d[2]), float(-d[1])], camera),
    ]


def eye_offset(yaw_deg: float, pitch_deg: float, distance: float) -> Array:
    """Where pybullet's ``computeViewMatrixFromYawPitchRoll`` (z up) puts the eye relative to its
    target ``(3,)``: positive pitch is from below."""
    yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
    return distance * np.array(
        [math.sin(yaw) * math.cos(pitch), -math.cos(yaw) * math.cos(pitch), -math.sin(pitch)]
    )


def scene_commands(
    motion: ExecutedMotion, robot: RobotParams, *, keyframes_per_s: float | None = KEYFRAMES_PER_S
) -> tuple[list[Any], NDArray[np.intp]]:
    """The meshcat commands of the replay of ``motion`` (module docstring), in drawing order, and
    the waypoint indices ``(k,)`` the animation has keyframes at."""
    import meshcat.geometry as g
    from meshcat.animation import Animation, AnimationFrameVisualizer
    from meshcat.commands import SetAnimation, SetObject, SetTransform

    from hil.robot.sim import GRID_RGBA, STAND_RGBA, TILE_RGBA, stand_boxes

    vis = robot_visuals(robot)
    site = motion.site()
    spec = site.spec
    cmds: list[Any] = []
    for name in vis.names:
        key = f"robot/{name}"
        data, fmt = vis.mesh(name)
        mesh = _mesh(key, data, fmt, vis.scales[name], vis.colors[name])
        cmds.append(SetObject(mesh, path=_path("robot", name)))
    for i, b in enumerate(site.tbars()):
        key = f"grid/bar_{i:03d}"
        cmds.append(SetObject(_box(key, [2 * v for v in b.half_extents], GRID_RGBA), path=_path(key)))
        cmds.append(SetTransform(make_transform(rot_z(b.yaw), b.center), _path(key)))
    for i, (center, half, quat) in enumerate(stand_boxes(spec, motion.pickup_pose)):
        key = f"stand/rail_{i}"
        cmds.append(SetObject(_box(key, [2 * v for v in half], STAND_RGBA), path=_path(key)))
        cmds.append(SetTransform(pose_to_matrix([*center, *quat]), _path(key)))
    cmds.append(
        SetObject(_box("tile", (spec.side, spec.side, spec.thickness), TILE_RGBA), path=_path("tile"))
    )
    tcp = tool_positions(motion, robot)
    line = g.Line(
        _named(g.PointsGeometry(tcp.T.astype(np.float32)), "tool_path/geometry"),
        _named(g.LineBasicMaterial(color=_PATH_COLOR), "tool_path/material"),
    )
    cmds.append(SetObject(_named(line, "tool_path"), path=_path("tool_path")))

    idx = keyframe_indices(motion.t, (motion.grasp, motion.transit_end, motion.release), keyframes_per_s)
    tiles = tile_matrices(motion, robot)
    first = vis.placements(motion.q[0])
    cmds += [SetTransform(first[n], _path("robot", n)) for n in vis.names]
    cmds.append(SetTransform(tiles[0], _path("tile")))
    anim = Animation(default_framerate=1)  # keyframe "frames" are seconds
    root = _path()
    for k in idx:
        frame = AnimationFrameVisualizer(anim, root, float(motion.t[k]))
        placed = vis.placements(motion.q[k])
        for n in vis.names:
            if n not in vis.fixed:
                frame[f"robot/{n}"].set_transform(placed[n])
        frame["tile"].set_transform(tiles[k])
    cmds += view_commands(scene_centre(robot, motion.pickup_pose, site))
    cmds.append(SetAnimation(anim, play=True, repetitions=1))
    return cmds, idx


def encode(command: Any) -> str:
    """One meshcat command as its server encodes it for a static page: msgpack of ``lower()``, base64."""
    import umsgpack

    return base64.b64encode(umsgpack.packb(command.lower())).decode("ascii")


def viewer_bundle() -> tuple[str, str]:
    """meshcat's viewer bundle (``main.min.js``) and its third-party license notices."""
    import meshcat

    dist = Path(meshcat.viewer_assets_path()) / "dist"
    js = (dist / "main.min.js").read_text(encoding="utf-8")
    notices = dist / "main.min.js.LICENSE.txt"
    return js, notices.read_text(encoding="utf-8") if notices.is_file() else ""


_PAGE = """<!DOCTYPE html>
<html>
<head>
<meta charset="utf-8">
<title>{title}</title>
<!-- The viewer is meshcat's (MIT License, Copyright (c) 2018 Robin Deits; https://github.com/meshcat-dev/meshcat).
Its bundle's third-party notices:
{notices}
-->
<style>
body {{margin: 0; font-family: system-ui, sans-serif;}}
#meshcat-pane {{width: 100vw; height: 100vh; overflow: hidden;}}
#caption {{position: absolute; left: 0; top: 0; margin: 0; padding: .4em .7em; background: rgba(255,255,255,.8);
  font-size: 13px; max-width: 60vw;}}
</style>
</head>
<body>
<div id="meshcat-pane"></div>
<p id="caption">{caption}</p>
<script>
{bundle}
</script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
var commands = [
{commands}
];
commands.forEach(function (b64) {{
  var raw = atob(b64), bytes = new Uint8Array(raw.length);
  for (var i = 0; i < raw.length; i++) bytes[i] = raw.charCodeAt(i);
  viewer.handle_command_bytearray(bytes);
}});
</script>
</body>
</html>
"""


def replay_html(commands: list[Any], title: str, caption: str) -> str:
    """The page: meshcat's viewer bundle inlined, then ``commands`` decoded in order."""
    js, notices = viewer_bundle()
    return _PAGE.format(
        title=html.escape(title),
        notices=notices.replace("--", "- -"),
        caption=html.escape(caption),
        bundle=js,
        commands=",\n".join(f'"{encode(c)}"' for c in commands),
    )


def describe(motion: ExecutedMotion) -> str:
    """One line on the trial: number, outcome, task, duration and the events' times."""
    loc = ", ".join(f"{float(v):.2f}" for v in motion.task.get("location", []))
    state = "succeeded" if motion.success else "failed"
    return (
        f"trial {motion.trial} ({state}); {motion.task.get('tile', '')} tile at ({loc}) m; "
        f"{motion.t[-1]:.1f} s: grasp {motion.t[motion.grasp]:.1f} s, lowering {motion.t[motion.transit_end]:.1f} s, "
        f"release {motion.t[motion.release]:.1f} s"
    )


def write_replay(
    run_dir: Path,
    out: Path | None = None,
    trial: int | None = None,
    robot: RobotParams | None = None,
    *,
    title: str | None = None,
    keyframes_per_s: float | None = KEYFRAMES_PER_S,
) -> Replay:
    """Write the replay of trial ``trial`` (default: the first successful) of the ``hil execute``
    run in ``run_dir`` to ``out`` (default ``run_dir/replay.html``); ``robot``: the
    ``execute.robot`` the run used (default: the shipped KR120 where the defaults put it). A missing
    run, file or trial is a :class:`hil.robot.motion.ExportError` naming it."""
    from hil.config import RobotParams
    from hil.robot.motion import load_motion

    motion = load_motion(Path(run_dir), trial)
    out = Path(out) if out is not None else Path(run_dir) / REPLAY_FILE
    robot = robot if robot is not None else RobotParams()
    return write_motion_replay(motion, out, robot, title=title, keyframes_per_s=keyframes_per_s)


def write_motion_replay(
    motion: ExecutedMotion,
    out: Path,
    robot: RobotParams,
    *,
    title: str | None = None,
    keyframes_per_s: float | None = KEYFRAMES_PER_S,
) -> Replay:
    """:func:`write_replay` of a loaded ``motion``: the page written atomically to ``out``."""
    from hil.io import atomic_write_text

    cmds, idx = scene_commands(motion, robot, keyframes_per_s=keyframes_per_s)
    caption = describe(motion) if title is None else f"{title}: {describe(motion)}"
    page = replay_html(cmds, title or f"hil replay: trial {motion.trial}", caption)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    path = atomic_write_text(Path(out), page)
    return Replay(
        path=path,
        trial=motion.trial,
        success=motion.success,
        keyframes=len(idx),
        duration_s=float(motion.t[-1]),
        bytes=path.stat().st_size,
    )
