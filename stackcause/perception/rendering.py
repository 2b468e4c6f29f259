"""Synthetic camera images of towers with their markers, for tests and the measurement harness.

Not part of perceiving: this module *makes* the images perception is measured on, with a renderer
that owns its own projection code (PyBullet's TinyRenderer: a software rasteriser in the pybullet
wheel, no GPU, no display, no system libraries), so that a convention error in perception's camera
model cannot cancel out against the same error in the pictures it is tested on.

The scene: a grey table top at z = 0, the table board (each marker a textured square on a white
sheet), and every block as a box in its catalogue colour with its markers as textured squares on
its faces, each with a white margin of one marker cell around the black square (as a printed
sticker has). The image is rendered at ``supersample`` times the resolution and reduced by area
averaging (a camera integrates light over each pixel); optionally blurred, given pixel noise, and
passed through the lens distortion of the intrinsics.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..tower import Tower
from .camera import Intrinsics, TableBoard
from .catalog import FACES, Catalog, MarkerKey, MarkerSpec
from .frames import Transform

TABLE_COLOUR = (0.55, 0.55, 0.55, 1.0)
BOARD_SHEET_COLOUR = (1.0, 1.0, 1.0, 1.0)
LIFT_M = 0.0002  # stickers stand this far off their face, so the rasteriser never mixes the two


def look_at(eye_m: Any, target_m: Any, up: Any = (0.0, 0.0, 1.0)) -> Transform:
    """``table_from_camera`` of a camera at ``eye_m`` looking at ``target_m`` (OpenCV axes: x right, y down, z forward)."""
    eye, target = np.asarray(eye_m, dtype=float), np.asarray(target_m, dtype=float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=float))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return Transform(np.column_stack([x, y, z]), eye)


def orbit(distance_m: float, azimuth_deg: float, elevation_deg: float, target_m: Any = (0.0, 0.0, 0.05)) -> Transform:
    """A camera ``distance_m`` from ``target_m``, at a compass angle and an elevation above the table, looking at it."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    target = np.asarray(target_m, dtype=float)
    eye = target + distance_m * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    return look_at(eye, target)


def gl_projection(k: Intrinsics, near_m: float = 0.02, far_m: float = 10.0) -> np.ndarray:
    """The OpenGL projection matrix of OpenCV intrinsics (pixel centres at integers, rows top-down), for TinyRenderer.

    TinyRenderer samples each pixel at its corner rather than its centre and counts rows from one: with
    the textbook matrix (centres at +0.5) its markers land 0.5 px right and 0.5 px up of the projection
    (measured on the board's corners, tests/test_perception_render.py); the offsets below take that out."""
    w, h = k.width_px, k.height_px
    a = 2 * k.cx / w - 1
    b = 1 - 2 * (k.cy + 1.0) / h
    return np.array([
        [2 * k.fx / w, -2 * k.skew / w, -a, 0.0],
        [0.0, 2 * k.fy / h, -b, 0.0],
        [0.0, 0.0, -(far_m + near_m) / (far_m - near_m), -2 * far_m * near_m / (far_m - near_m)],
        [0.0, 0.0, -1.0, 0.0],
    ])


def gl_view(table_from_camera: Transform) -> np.ndarray:
    """The OpenGL view matrix (table to an OpenGL camera: x right, y up, looking along -z)."""
    return np.diag([1.0, -1.0, -1.0, 1.0]) @ table_from_camera.inverse().matrix()


def scaled(k: Intrinsics, factor: int) -> Intrinsics:
    """The same camera at ``factor`` times the resolution (pixel centres kept consistent)."""
    return Intrinsics(k.width_px * factor, k.height_px * factor, k.fx * factor, k.fy * factor,
                      factor * (k.cx + 0.5) - 0.5, factor * (k.cy + 0.5) - 0.5, k.skew * factor, ())


@dataclass(frozen=True)
class ImageEffects:
    """What a real camera adds: blur (Gaussian, pixels), pixel noise (grey levels), and a seed for it."""

    blur_px: float = 0.0
    noise_levels: float = 0.0
    seed: int = 0


def colour_rgba(colour: str | None, default: tuple[float, float, float, float] = (0.8, 0.8, 0.8, 1.0)) -> tuple[float, ...]:
    if colour is None:
        return default
    if colour.startswith("#"):
        return tuple(int(colour[i:i + 2], 16) / 255 for i in (1, 3, 5)) + (1.0,)
    from matplotlib.colors import to_rgba

    return tuple(to_rgba(colour))


class Renderer:
    """A PyBullet DIRECT client that renders scenes of one camera's intrinsics. Close it (or use ``with``)."""

    def __init__(self, intrinsics: Intrinsics, *, supersample: int = 2, texture_px_per_cell: int = 12):
        import pybullet

        self.p = pybullet
        self.k = intrinsics
        self.supersample = supersample
        self.cell_px = texture_px_per_cell
        self.client = pybullet.connect(pybullet.DIRECT)
        self._dir = tempfile.TemporaryDirectory(prefix="stackcause-render-")
        self._files: dict[tuple[str, int], str] = {}

    def close(self) -> None:
        if self.client is not None:
            self.p.disconnect(self.client)
            self.client = None
            self._dir.cleanup()

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def render(self, tower: Tower, catalog: Catalog, table_from_camera: Transform, board: TableBoard | None = None,
               effects: ImageEffects | None = None) -> np.ndarray:
        """An RGB image ``(height, width, 3)`` uint8 of the tower (blocks named as in the catalogue)."""
        import cv2

        p, cid = self.p, self.client
        p.resetSimulation(physicsClientId=cid)
        self._quad(Transform(np.eye(3), np.array([0.0, 0.0, -0.001])), 4.0, 4.0, rgba=TABLE_COLOUR)
        if board is not None:
            sx, sy = board.size_m()
            sheet = Transform(board.table_from_board.rotation, board.table_from_board.apply(np.array([0.0, 0.0, -0.0005])))
            margin = 2 * board.marker_side_m / 6
            self._quad(sheet, sx + 2 * margin, sy + 2 * margin, rgba=BOARD_SHEET_COLOUR)
            for k, mid in enumerate(board.ids):
                centre = board.marker_centre(k)
                pose = board.table_from_board @ Transform(np.eye(3), centre)
                self._marker(pose, MarkerKey(board.dictionary, mid), board.marker_side_m, margin_m=0.0)
        for block in tower.blocks:
            spec = catalog.block_named(block.name)
            table_from_block = Transform.from_pose(block.position_m, block.orientation_xyzw)
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.5 * s for s in spec.size_m],
                                      rgbaColor=colour_rgba(spec.colour), physicsClientId=cid)
            p.createMultiBody(baseVisualShapeIndex=vis, basePosition=list(table_from_block.translation_m),
                              baseOrientation=list(table_from_block.quaternion()), physicsClientId=cid)
            for m in spec.markers:
                pose = table_from_block @ m.block_from_marker(spec.size_m) @ Transform(np.eye(3), np.array([0, 0, LIFT_M]))
                self._marker(pose, m.key, m.side_m, margin_m=_room_for_margin(spec.size_m, m))
        big = scaled(self.k, self.supersample)
        view = gl_view(table_from_camera)
        proj = gl_projection(big)
        _, _, px, _, _ = p.getCameraImage(
            big.width_px, big.height_px, viewMatrix=view.T.reshape(-1).tolist(), projectionMatrix=proj.T.reshape(-1).tolist(),
            renderer=p.ER_TINY_RENDERER, shadow=0, lightDirection=[0.4, -0.3, 1.0], lightAmbientCoeff=0.65,
            lightDiffuseCoeff=0.35, lightSpecularCoeff=0.0, physicsClientId=cid)
        image = np.asarray(px, dtype=np.uint8).reshape(big.height_px, big.width_px, 4)[:, :, :3]
        if self.supersample > 1:
            image = cv2.resize(image, (self.k.width_px, self.k.height_px), interpolation=cv2.INTER_AREA)
        if any(self.k.distortion):
            image = distort(image, self.k)
        fx = effects or ImageEffects()
        if fx.blur_px > 0:
            image = cv2.GaussianBlur(image, (0, 0), fx.blur_px)
        if fx.noise_levels > 0:
            rng = np.random.default_rng(fx.seed)
            image = np.clip(image + rng.normal(0.0, fx.noise_levels, image.shape), 0, 255).astype(np.uint8)
        return np.ascontiguousarray(image)

    # -- scene parts ------------------------------------------------------------------

    def _quad(self, pose: Transform, sx: float, sy: float, rgba: tuple[float, ...] = (1, 1, 1, 1),
              texture: int | None = None) -> None:
        p, cid = self.p, self.client
        hx, hy = 0.5 * sx, 0.5 * sy
        vertices = [[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]]
        uvs = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]  # OpenGL's: v = 0 is the texture image's bottom row
        vis = p.createVisualShape(p.GEOM_MESH, vertices=vertices, indices=[0, 1, 2, 0, 2, 3], uvs=uvs,
                                  normals=[[0.0, 0.0, 1.0]] * 4, rgbaColor=list(rgba), physicsClientId=cid)
        body = p.createMultiBody(baseVisualShapeIndex=vis, basePosition=list(pose.translation_m),
                                 baseOrientation=list(pose.quaternion()), physicsClientId=cid)
        if texture is not None:
            p.changeVisualShape(body, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1], physicsClientId=cid)

    def _marker(self, pose: Transform, key: MarkerKey, side_m: float, margin_m: float) -> None:
        cells = _cells(key.dictionary)
        margin_cells = margin_m / (side_m / cells)
        path = self._texture_file(key, cells, margin_cells)
        texture = self.p.loadTexture(path, physicsClientId=self.client)
        full = side_m + 2 * margin_m
        self._quad(pose, full, full, texture=texture)

    def _texture_file(self, key: MarkerKey, cells: int, margin_cells: float) -> str:
        import cv2

        margin_px = int(round(margin_cells * self.cell_px))
        name = (key.dictionary, key.id, margin_px)
        if name not in self._files:
            dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, key.dictionary))
            img = cv2.aruco.generateImageMarker(dictionary, key.id, cells * self.cell_px)
            img = cv2.copyMakeBorder(img, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255)
            path = str(Path(self._dir.name) / f"{key.dictionary}-{key.id}-{margin_px}.png")
            cv2.imwrite(path, cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
            self._files[name] = path  # type: ignore[index]
        return self._files[name]  # type: ignore[index]


def _cells(dictionary: str) -> int:
    """Cells across a marker of the dictionary, its black border included (4x4 bits: 6 cells)."""
    import cv2

    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    return int(d.markerSize) + 2


def _room_for_margin(size_m: tuple[float, float, float], m: MarkerSpec) -> float:
    """One marker cell of white around the square, or as much as the face leaves."""
    u, v, _ = (np.array(a, dtype=float) for a in FACES[m.face])
    half_u, half_v = 0.5 * float(np.abs(u) @ np.array(size_m)), 0.5 * float(np.abs(v) @ np.array(size_m))
    reach = 0.5 * m.side_m * (abs(math.cos(math.radians(m.rotation_deg))) + abs(math.sin(math.radians(m.rotation_deg))))
    room = min(half_u - abs(m.position_m[0]) - reach, half_v - abs(m.position_m[1]) - reach)
    return max(0.0, min(m.side_m / _cells(m.key.dictionary), room - 0.0005))


def distort(image: np.ndarray, k: Intrinsics) -> np.ndarray:
    """The pinhole image as the lens of ``k`` would show it (each distorted pixel looked up where it came from)."""
    import cv2

    w, h = k.width_px, k.height_px
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pts, k.matrix(), k.distortion_array(), P=k.matrix()).reshape(h, w, 2)
    return cv2.remap(image, und[..., 0].astype(np.float32), und[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
