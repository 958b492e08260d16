"""On-site localisation by AprilTag: where the grid really is, measured from a camera image.

A building model says where each cell should be (:mod:`hil.bim.ifc`); a real grid is installed a few
centimetres off that. Beside every cell hangs a tag36h11 AprilTag (:mod:`hil.bim.design`), fixed
to the grid, so it moves with it. The robot's camera is on its tool; it knows the camera's pose in
the world from its own kinematics (:func:`camera_on_robot`), and the camera's intrinsics are
calibrated. A real detector (OpenCV's AprilTag 36h11 dictionary, corners refined to subpixels)
finds the tags in its image (:func:`detect`, which also gives each tag's pose by a PnP solve, IPPE
for squares). The grid's offset from the model is the translation of the model's tags that best
explains the corners of every tag in view, the camera's pose known (:func:`grid_offset`); the
cell's location is corrected by it (:func:`localise`, :func:`survey`).

:class:`TagScene` renders what the camera sees: the grid's T-bars and its tags, textured onto the
underside of the grid in a pybullet world, shifted by the site's offset from the model, with
pybullet's TinyRenderer (CPU, no display). The tags are visual only: they do not collide.

Frames: world as everywhere; the camera frame is OpenCV's (x right, y down, z along the view); the
tag frame has its origin at the tag's centre, x right and y up on the printed tag, z out of its
face (down, for a ceiling tag).
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.bim.design import TAG_SIZE_M, Cell
from hil.geometry import Array

TEXTURE_CELL_PX = 32  # texture pixels per tag bit cell
MARGIN_CELLS = 1  # white border around the tag's black square, in bit cells (8 per black square)
# How far below the tags the robot's camera looks from when it localises a cell: the first of these
# its arm reaches (the camera is on its tool, looking up along the tool's z).
SURVEY_DISTANCES_M = (1.0, 0.8, 0.6)
SURVEY_SHIFTS_M = (0.0, 0.2, -0.2)  # the camera's point moved across the row (y) when it cannot reach below


class TagError(ValueError):
    """A tag that is not seen, or not seen unambiguously."""


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: ``width`` x ``height`` pixels, vertical field of view ``fov_deg``."""

    width: int = 1280
    height: int = 960
    fov_deg: float = 60.0

    @property
    def K(self) -> Array:
        """The intrinsic matrix ``(3, 3)`` (square pixels, principal point at the centre)."""
        f = (self.height / 2) / math.tan(math.radians(self.fov_deg) / 2)
        # The principal point of pybullet's TinyRenderer images, as a calibration finds it (in
        # OpenCV's pixel coordinates, centres at whole numbers; rows are flipped from OpenGL's)
        cx, cy = self.width / 2, self.height / 2 - 1
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def camera_below(target: Array, distance: float, lateral: Array | None = None) -> Array:
    """``T_world_camera`` ``(4, 4)`` of a camera ``distance`` below ``target`` (plus ``lateral``
    ``(3,)``), looking straight up at it; image x along world +x."""
    eye = np.asarray(target, dtype=float) - np.array([0.0, 0.0, distance])
    if lateral is not None:
        eye = eye + np.asarray(lateral, dtype=float)
    z = np.asarray(target, dtype=float) - eye
    z /= np.linalg.norm(z)
    x = np.array([1.0, 0.0, 0.0]) - z * z[0]
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def tag_image(tag_id: int) -> NDArray[np.uint8]:
    """The tag36h11 image of ``tag_id`` with its white margin, ``uint8`` grayscale."""
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    inner = 8 * TEXTURE_CELL_PX  # 6 x 6 data bits and the black border
    marker = cv2.aruco.generateImageMarker(dictionary, int(tag_id), inner)
    m = MARGIN_CELLS * TEXTURE_CELL_PX
    return np.pad(marker, m, constant_values=255)


@dataclass(frozen=True)
class Detection:
    """A tag found in an image: its id, corners ``(4, 2)`` px, ``T_camera_tag`` and the
    reprojection errors (px) of IPPE's best and second-best pose."""

    tag_id: int
    corners: Array
    T_camera_tag: Array
    error_px: float
    other_error_px: float


def detect(image: NDArray[Any], camera: Camera, tag_size: float = TAG_SIZE_M) -> list[Detection]:
    """Every tag36h11 tag in ``image`` (grayscale or RGB), with its pose."""
    import cv2

    gray = (
        image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image[..., :3]), cv2.COLOR_RGB2GRAY)
    )
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), params
    )
    corners, ids, _ = detector.detectMarkers(np.ascontiguousarray(gray))
    if ids is None:
        return []
    h = tag_size / 2
    # OpenCV's corner order (top-left, top-right, bottom-right, bottom-left of the printed tag), in
    # the tag frame IPPE_SQUARE requires: x right and y up on the printed tag, z out of its face.
    square = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    out = []
    for c, i in zip(corners, ids.ravel(), strict=True):
        pts = np.asarray(c, dtype=float).reshape(4, 2)
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
            square, pts, camera.K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
        if n == 0:
            continue
        errs = np.asarray(errs, dtype=float).ravel()
        best = int(np.argmin(errs))
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvecs[best])[0]
        T[:3, 3] = np.asarray(tvecs[best], dtype=float).ravel()
        other = float(errs[1 - best]) if n > 1 else math.inf
        out.append(Detection(int(i), pts, T, float(errs[best]), other))
    return out


def find_tag(detections: list[Detection], tag_id: int) -> Detection:
    """The one detection of ``tag_id``; :class:`TagError` if it is missing or seen more than once.
    (A tag's own pose may be ambiguous, as IPPE's two solutions for a small tag seen face-on are:
    :func:`grid_offset` does not use it, only the tag's corners.)"""
    hits = [d for d in detections if d.tag_id == tag_id]
    seen = sorted({d.tag_id for d in detections})
    if not hits:
        raise TagError(f"tag {tag_id} is not visible in the camera image (tags seen: {seen or 'none'})")
    if len(hits) > 1:
        raise TagError(
            f"tag {tag_id} is seen {len(hits)} times in the camera image: its position is ambiguous"
        )
    return hits[0]


class TagScene:
    """The grid of ``cells`` (a design's, or those read from a building model) and their tags in a
    pybullet world, installed ``site_offset`` ``(3,)`` m off the model, rendered by :meth:`image`."""

    def __init__(self, cells: Sequence[Cell], site_offset: Array | None = None) -> None:
        import pybullet as p

        self.p = p
        self.cells = list(cells)
        self.offset = np.zeros(3) if site_offset is None else np.asarray(site_offset, dtype=float)
        self.client = p.connect(p.DIRECT)
        self._tmp = tempfile.TemporaryDirectory(prefix="hil-tags-")
        self._build_grid()
        for cell in self.cells:
            self._build_tag(cell)

    def _build_grid(self) -> None:
        """The T-bars of every cell (:meth:`hil.task.Task.tbars`, flanges and webs, the grid where it
        is installed); a bar two cells share is drawn once."""
        p, c = self.p, self.client
        bars = set()
        for cell in self.cells:
            x, y, z = (float(v) for v in np.asarray(cell.location, dtype=float) + self.offset)
            for b in replace(cell.task, location=(x, y, z), margin_cells=0).tbars():
                bars.add((tuple(round(v, 6) for v in b.center), b.half_extents))
        for centre, half in sorted(bars):
            vis = p.createVisualShape(
                p.GEOM_BOX, halfExtents=half, rgbaColor=[0.85, 0.85, 0.85, 1], physicsClientId=c
            )
            p.createMultiBody(0, -1, vis, basePosition=centre, physicsClientId=c)

    def _build_tag(self, cell: Cell) -> None:
        """A textured square ``TAG_SIZE_M`` (plus margin) wide, face down, at the tag's position."""
        import cv2

        p, c = self.p, self.client
        png = Path(self._tmp.name) / f"tag{cell.tag_id}.png"
        cv2.imwrite(str(png), cv2.cvtColor(tag_image(cell.tag_id), cv2.COLOR_GRAY2BGR))  # pybullet reads RGB
        half = TAG_SIZE_M / 2 * (8 + 2 * MARGIN_CELLS) / 8
        obj = Path(self._tmp.name) / "quad.obj"
        if not obj.exists():
            # Seen from below (from -z), the texture reads as printed, not mirrored: u along -x, v along -y.
            obj.write_text(
                "v -1 1 0\nv 1 1 0\nv 1 -1 0\nv -1 -1 0\n"
                "vt 1 1\nvt 0 1\nvt 0 0\nvt 1 0\nvn 0 0 -1\n"
                "f 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n"
            )
        vis = p.createVisualShape(
            p.GEOM_MESH, fileName=str(obj), meshScale=[half, half, 1], physicsClientId=c
        )
        pos = np.asarray(cell.tag_position, dtype=float) + self.offset
        body = p.createMultiBody(0, -1, vis, basePosition=pos.tolist(), physicsClientId=c)
        tex = p.loadTexture(str(png), physicsClientId=c)
        p.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=c)

    def image(self, camera: Camera, T_world_camera: Array) -> NDArray[np.uint8]:
        """What ``camera`` at ``T_world_camera`` sees: RGB ``uint8`` ``(height, width, 3)``."""
        p, c = self.p, self.client
        T = np.asarray(T_world_camera, dtype=float)
        eye, fwd, down = T[:3, 3], T[:3, 2], T[:3, 1]
        view = p.computeViewMatrix(eye.tolist(), (eye + fwd).tolist(), (-down).tolist(), physicsClientId=c)
        proj = p.computeProjectionMatrixFOV(
            fov=camera.fov_deg,
            aspect=camera.width / camera.height,
            nearVal=0.05,
            farVal=10.0,
            physicsClientId=c,
        )
        _, _, rgba, _, _ = p.getCameraImage(
            camera.width, camera.height, view, proj, renderer=p.ER_TINY_RENDERER,
            lightAmbientCoeff=0.9, lightDiffuseCoeff=0.1, lightSpecularCoeff=0.0, shadow=0,
            physicsClientId=c,
        )  # fmt: skip
        return np.asarray(rgba, dtype=np.uint8).reshape(camera.height, camera.width, 4)[..., :3].copy()

    def close(self) -> None:
        try:
            self.p.disconnect(physicsClientId=self.client)
        finally:
            self._tmp.cleanup()

    def __enter__(self) -> TagScene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class Localised:
    """A cell located on site: the grid's offset from the model (world m), the cell's corrected
    upper-left corner, the tags the offset was measured from and the fit's RMS reprojection error."""

    cell: Cell
    offset: tuple[float, float, float]
    location: tuple[float, float, float]
    tags: tuple[int, ...]
    rms_px: float
    camera_distance_m: float | None = None  # how far below the tags the camera was (survey)


def _corners_world(tag_position: Array, tag_size: float = TAG_SIZE_M) -> Array:
    """The four corners ``(4, 3)`` of a ceiling tag in OpenCV's detection order. Seen from below
    with image x along world +x, the printed tag's top-left corner is at world (+x, +y): the tag
    faces down, so it is turned half a turn against the view."""
    h = tag_size / 2
    corners: Array = np.asarray(tag_position, dtype=float) + np.array(
        [[h, h, 0.0], [-h, h, 0.0], [-h, -h, 0.0], [h, -h, 0.0]]
    )
    return corners


def _project(points: Array, camera: Camera, T_world_camera: Array) -> Array:
    T = np.linalg.inv(np.asarray(T_world_camera, dtype=float))
    pc = points @ T[:3, :3].T + T[:3, 3]
    uv = pc @ camera.K.T
    return np.asarray(uv[:, :2] / uv[:, 2:3])


def grid_offset(
    detections: list[Detection], tags: dict[int, Array], camera: Camera, T_world_camera: Array
) -> tuple[Array, float, tuple[int, ...]]:
    """The grid's offset ``(3,)`` from the model: the translation of every tag of the model seen in
    the image (``tags``: id -> model centre) that best explains their detected corners, the camera's
    pose known. One tag gives the offset across the view well and along it poorly (the tag's apparent
    size); two or more, seen far apart, give it along the view from their separation too.
    Returns ``(offset, RMS reprojection error px, tag ids used)``."""
    from scipy.optimize import least_squares

    seen = [d for d in detections if d.tag_id in tags]
    if not seen:
        raise TagError("no tag of the building model is visible in the camera image")
    model = np.concatenate([_corners_world(tags[d.tag_id]) for d in seen])
    image = np.concatenate([d.corners for d in seen])

    def residual(off: Array) -> Array:
        return np.asarray((_project(model + off, camera, T_world_camera) - image).ravel())

    fit = least_squares(residual, np.zeros(3), x_scale=0.01, method="lm")
    rms = float(np.sqrt(np.mean(fit.fun**2)))
    return np.asarray(fit.x, dtype=float), rms, tuple(sorted(d.tag_id for d in seen))


def localise(
    cell: Cell,
    image: NDArray[Any],
    camera: Camera,
    T_world_camera: Array,
    tags: dict[int, Array] | None = None,
) -> Localised:
    """Correct ``cell``'s model location by the grid's offset measured in ``image``: from the
    cell's own tag and every other tag of the model in view (``tags``: id -> model centre; default
    the cell's alone). The cell's tag must be seen, and every tag at most once."""
    return localise_detections(cell, detect(image, camera), camera, T_world_camera, tags)


def localise_detections(
    cell: Cell,
    dets: list[Detection],
    camera: Camera,
    T_world_camera: Array,
    tags: dict[int, Array] | None = None,
) -> Localised:
    """:func:`localise` from the tags already detected in the image (:func:`detect`)."""
    find_tag(dets, cell.tag_id)
    twice = sorted({d.tag_id for d in dets if sum(e.tag_id == d.tag_id for e in dets) > 1})
    if twice:
        raise TagError(
            f"tags {twice} are seen more than once in the camera image: the grid's position is ambiguous"
        )
    known = dict(tags or {})
    known[cell.tag_id] = np.asarray(cell.tag_position, dtype=float)
    off, rms, used = grid_offset(dets, known, camera, T_world_camera)
    loc = np.asarray(cell.location, dtype=float) + off
    return Localised(cell, _v(off), _v(loc), used, rms)


def survey_targets(cells: Sequence[Cell], cell: Cell) -> list[Array]:
    """Points the camera may look up at when it localises ``cell``, best first: midway between
    the cell's tag and another tag of ``cells`` (its row neighbours' first, nearest first: two tags
    a pitch apart along the image's long side), then the cell's own tag; each also moved
    ``SURVEY_SHIFTS_M`` across the row (the tags stay in view while the arm stands where it can
    reach)."""
    own = np.asarray(cell.tag_position, dtype=float)
    others = [np.asarray(c.tag_position, dtype=float) for c in cells if c.tag_id != cell.tag_id]
    others.sort(key=lambda t: (abs(float(t[1] - own[1])) > 0.01, float(np.linalg.norm(t - own))))
    centres = [(own + t) / 2 for t in others[:4]] + [own]
    return [c + np.array([0.0, dy, 0.0]) for dy in SURVEY_SHIFTS_M for c in centres]


def camera_on_robot(
    kin: Any, target: Array, distances: Sequence[float] = SURVEY_DISTANCES_M
) -> tuple[Array, float]:
    """``(T_world_camera, distance)``: the robot's camera, on its tool and looking up along the
    tool's z (image x along the tool's x), brought the first of ``distances`` below ``target`` that
    the arm reaches (``kin``: its :class:`hil.robot.kinematics.Kinematics`). The pose is the forward
    kinematics of the joints the IK found, as the robot knows it; :class:`TagError` when it reaches
    none."""
    for d in distances:
        r = kin.ik_global(camera_below(target, d))
        if r.success:
            return kin.fk(r.q), float(d)
    where = tuple(round(float(v), 3) for v in target)
    tried = ", ".join(f"{d:g}" for d in distances)
    raise TagError(f"the robot cannot bring its camera below {where} (tried {tried} m below)")


def survey(
    cells: Sequence[Cell],
    cell: Cell,
    site_offset: Array | None,
    robot: Any | None = None,
    camera: Camera | None = None,
) -> Localised:
    """Localise ``cell`` with the robot's camera: for each of :func:`survey_targets` in turn, bring
    the camera below it (:func:`camera_on_robot`; ``robot`` default: the default
    :class:`hil.config.RobotParams`), render its view of the grid of ``cells`` installed
    ``site_offset`` off the model, and fit the grid's offset. The first view that shows the cell's
    tag and another is taken, else the first that shows the cell's tag; :class:`TagError` when
    the arm reaches no view, or none shows the cell's tag."""
    from hil.config import RobotParams
    from hil.robot.planning import cached_kinematics

    cam = camera or Camera()
    kin = cached_kinematics(robot if robot is not None else RobotParams())
    known = {c.tag_id: np.asarray(c.tag_position) for c in cells}
    alone: Localised | None = None
    views, seen = 0, set[int]()
    targets = survey_targets(cells, cell)
    with TagScene(cells, site_offset) as scene:
        for target in targets:
            try:
                T, distance = camera_on_robot(kin, target)
            except TagError:
                continue  # out of the arm's reach: the next point
            views += 1
            dets = detect(scene.image(cam, T), cam)
            seen.update(d.tag_id for d in dets)
            if not any(d.tag_id == cell.tag_id for d in dets):
                continue
            found = replace(localise_detections(cell, dets, cam, T, known), camera_distance_m=distance)
            if len(found.tags) >= 2:
                return found
            alone = alone or found
    if alone is not None:
        return alone
    if not views:
        raise TagError(
            f"cell {cell.grid_id}: the robot cannot bring its camera below its tag {cell.tag_id} "
            f"(tried {len(targets)} points, {', '.join(f'{d:g}' for d in SURVEY_DISTANCES_M)} m below)"
        )
    raise TagError(
        f"cell {cell.grid_id}: tag {cell.tag_id} is not visible from any of the {views} camera positions "
        f"the arm reaches (tags seen: {sorted(seen) or 'none'})"
    )


def _v(a: Any) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))
