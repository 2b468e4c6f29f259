"""The camera file: intrinsics and distortion, where the camera is relative to the table, and the table board.

A camera file is JSON (schema: ``stackcause/schema/camera.schema.json``, example:
``examples/perception/camera.json``)::

    {"image_size": [1280, 720],
     "intrinsics": {"fx": 910.0, "fy": 910.0, "cx": 640.0, "cy": 360.0},
     "distortion": [0.0, 0.0, 0.0, 0.0, 0.0],
     "table_from_camera": {"position": [0.0, -0.6, 0.5], "orientation": [x, y, z, w]},
     "board": {"dictionary": "DICT_APRILTAG_36H11", "markers_x": 4, "markers_y": 3,
               "marker_side_m": 0.04, "separation_m": 0.01, "first_id": 0},
     "sensor_noise": {"sigma_x_m": 0.0007, "sigma_y_m": 0.0007, "sigma_yaw_rad": 0.005}}

``intrinsics`` are OpenCV's pinhole parameters in pixels (pixel centres at integer coordinates, the
top-left pixel's centre at (0, 0)); ``distortion`` OpenCV's coefficients ``[k1, k2, p1, p2, k3, ...]``
(0, 4, 5, 8, 12 or 14 of them). The *table frame* has z up and the table top at z = 0.
``table_from_camera`` is the camera's pose in the table frame (it maps camera-frame points, OpenCV's
camera axes: x right, y down, z forward, into the table frame). Without it, the table frame is found
in every image from the ``board``: a grid of markers lying flat on the table, which defines the frame
(origin at the board's centre, x along its rows to the right, y up its columns towards row 0, z out of
the table) unless ``board.table_from_board`` says where the board lies. Marker (row r, column c)
carries id ``first_id + r * markers_x + c`` (or ``ids[r * markers_x + c]``) as on OpenCV's GridBoard,
row 0 at the top (+y), each marker's top edge towards +y.

``sensor_noise`` is what this set-up's perception is measured to get wrong (``bench/perception.py``
writes it): ``predict`` and ``place`` from an image use it as the model's sensor noise unless told
otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..jsonfile import read_json
from ..errors import InvalidCamera, InvalidCatalog
from .catalog import DICTIONARIES, MarkerKey, canonical_dictionary, marker_corners
from .frames import Transform

MAX_IMAGE_SIDE_PX = 20000
MAX_ASPECT = 2.0  # fx / fy
MAX_FIELD_OF_VIEW_DEG = 170.0
MIN_FIELD_OF_VIEW_DEG = 0.5
DISTORTION_LENGTHS = (0, 4, 5, 8, 12, 14)
DEFAULT_MIN_BOARD_MARKERS = 3

_CAMERA_FIELDS = {"name", "description", "image_size", "intrinsics", "distortion", "table_from_camera", "board",
                  "sensor_noise"}
_BOARD_FIELDS = {"dictionary", "markers_x", "markers_y", "marker_side_m", "separation_m", "first_id", "ids",
                 "table_from_board", "min_markers"}


@dataclass(frozen=True)
class Intrinsics:
    """A calibrated pinhole camera with OpenCV's distortion model."""

    width_px: int
    height_px: int
    fx: float
    fy: float
    cx: float
    cy: float
    skew: float = 0.0
    distortion: tuple[float, ...] = ()

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, self.skew, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def distortion_array(self) -> np.ndarray:
        return np.array(self.distortion if self.distortion else (0.0, 0.0, 0.0, 0.0, 0.0), dtype=float)

    @property
    def pixels_per_radian(self) -> float:
        """About how many pixels one radian of viewing angle spans at the image centre."""
        return 0.5 * (self.fx + self.fy)

    def project(self, points_camera: np.ndarray) -> np.ndarray:
        """Pixel coordinates ``(n, 2)`` of camera-frame points ``(n, 3)``, without distortion."""
        p = np.asarray(points_camera, dtype=float)
        x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
        return np.column_stack([self.fx * x + self.skew * y + self.cx, self.fy * y + self.cy])

    def to_dict(self) -> dict[str, Any]:
        return {"image_size": [self.width_px, self.height_px],
                "intrinsics": {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "skew": self.skew},
                "distortion": list(self.distortion)}


@dataclass(frozen=True)
class TableBoard:
    """A grid of markers lying flat on the table, from which the table frame is found in an image."""

    dictionary: str
    markers_x: int
    markers_y: int
    marker_side_m: float
    separation_m: float
    ids: tuple[int, ...]
    table_from_board: Transform = field(default_factory=Transform.identity)
    min_markers: int = DEFAULT_MIN_BOARD_MARKERS

    def keys(self) -> tuple[MarkerKey, ...]:
        return tuple(MarkerKey(self.dictionary, i) for i in self.ids)

    def marker_centre(self, k: int) -> np.ndarray:
        """Centre of the k-th marker (row-major) in the board frame."""
        r, c = divmod(k, self.markers_x)
        pitch = self.marker_side_m + self.separation_m
        return np.array([(c - (self.markers_x - 1) / 2) * pitch, ((self.markers_y - 1) / 2 - r) * pitch, 0.0])

    def corners_board(self, marker_id: int) -> np.ndarray:
        """The four corners ``(4, 3)`` of a board marker in the board frame, OpenCV's corner order."""
        k = self.ids.index(marker_id)
        return marker_corners(self.marker_side_m) + self.marker_centre(k)

    def corners_table(self, marker_id: int) -> np.ndarray:
        return self.table_from_board.apply(self.corners_board(marker_id))

    def size_m(self) -> tuple[float, float]:
        pitch = self.marker_side_m + self.separation_m
        return (self.markers_x * pitch - self.separation_m, self.markers_y * pitch - self.separation_m)

    def describe(self) -> str:
        return (f"{self.markers_x} x {self.markers_y} {self.dictionary} markers, ids {self.ids[0]}..{self.ids[-1]}"
                if list(self.ids) == list(range(self.ids[0], self.ids[0] + len(self.ids)))
                else f"{len(self.ids)} {self.dictionary} markers")


@dataclass(frozen=True)
class SensorNoise:
    """Per-axis standard deviations of a block's perceived x, y and yaw (the model's Ws)."""

    sigma_x_m: float
    sigma_y_m: float
    sigma_yaw_rad: float
    source: str | None = None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"sigma_x_m": self.sigma_x_m, "sigma_y_m": self.sigma_y_m, "sigma_yaw_rad": self.sigma_yaw_rad}
        if self.source:
            out["source"] = self.source
        return out


@dataclass(frozen=True)
class Camera:
    """Everything perception needs to know about the camera that took an image."""

    intrinsics: Intrinsics
    table_from_camera: Transform | None = None
    board: TableBoard | None = None
    sensor_noise: SensorNoise | None = None
    name: str | None = None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = self.intrinsics.to_dict()
        if self.table_from_camera is not None:
            out["table_from_camera"] = self.table_from_camera.to_dict()
        if self.board is not None:
            b = self.board
            out["board"] = {"dictionary": b.dictionary, "markers_x": b.markers_x, "markers_y": b.markers_y,
                            "marker_side_m": b.marker_side_m, "separation_m": b.separation_m, "ids": list(b.ids),
                            "table_from_board": b.table_from_board.to_dict(), "min_markers": b.min_markers}
        if self.sensor_noise is not None:
            out["sensor_noise"] = self.sensor_noise.to_dict()
        if self.name:
            out["name"] = self.name
        return out


def load_camera(path: str | Path) -> Camera:
    path = Path(path)
    data = read_json(path, field="camera", error=InvalidCamera)
    return parse_camera(data)


def parse_camera(data: Any, field: str = "camera") -> Camera:
    """Validate a decoded camera file; impossible intrinsics and inverted transforms are refused by name."""
    if not isinstance(data, dict):
        raise InvalidCamera("must be an object with image_size and intrinsics", field=field)
    _no_unknown(data, _CAMERA_FIELDS, field)
    intrinsics = parse_intrinsics(data, field)
    table_from_camera = None
    if data.get("table_from_camera") is not None:
        table_from_camera = parse_transform(data["table_from_camera"], f"{field}.table_from_camera")
        height = float(table_from_camera.translation_m[2])
        if height <= 0:
            raise InvalidCamera(
                f"puts the camera {-height:.3f} m below the table top; it must be the camera's pose in the table frame "
                "(z up), not the inverse", field=f"{field}.table_from_camera.position")
    board = parse_board(data["board"], f"{field}.board") if data.get("board") is not None else None
    if table_from_camera is None and board is None:
        raise InvalidCamera("needs table_from_camera (the camera's pose in the table frame) or a table board to find "
                            "it from", field=f"{field}.table_from_camera")
    noise = parse_sensor_noise(data["sensor_noise"], f"{field}.sensor_noise") if data.get("sensor_noise") else None
    name = data.get("name")
    return Camera(intrinsics, table_from_camera, board, noise, name if isinstance(name, str) else None)


def parse_intrinsics(data: dict[str, Any], field: str) -> Intrinsics:
    size = data.get("image_size")
    if (not isinstance(size, list) or len(size) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in size)):
        raise InvalidCamera("must be [width, height] in pixels (integers)", field=f"{field}.image_size")
    w, h = size
    for k, v in enumerate((w, h)):
        if not (1 <= v <= MAX_IMAGE_SIDE_PX):
            raise InvalidCamera(f"must be within 1 .. {MAX_IMAGE_SIDE_PX} pixels, got {v}", field=f"{field}.image_size[{k}]",
                                limit=[1, MAX_IMAGE_SIDE_PX])
    raw = data.get("intrinsics")
    if isinstance(raw, list):
        m = raw
        if (len(m) != 3 or not all(isinstance(r, list) and len(r) == 3 and all(_finite(x) for x in r) for r in m)):
            raise InvalidCamera("as a matrix must be 3 x 3 finite numbers", field=f"{field}.intrinsics")
        if m[1][0] != 0 or m[2] != [0, 0, 1]:
            raise InvalidCamera("must be an upper-triangular camera matrix with last row [0, 0, 1]", field=f"{field}.intrinsics")
        fx, skew, cx, fy, cy = float(m[0][0]), float(m[0][1]), float(m[0][2]), float(m[1][1]), float(m[1][2])
    elif isinstance(raw, dict):
        _no_unknown(raw, {"fx", "fy", "cx", "cy", "skew"}, f"{field}.intrinsics")
        values = {}
        for k in ("fx", "fy", "cx", "cy"):
            if k not in raw:
                raise InvalidCamera(f"missing {k!r} (pixels)", field=f"{field}.intrinsics.{k}")
            if not _finite(raw[k]):
                raise InvalidCamera("must be a finite number of pixels", field=f"{field}.intrinsics.{k}")
            values[k] = float(raw[k])
        skew = float(raw.get("skew", 0.0)) if _finite(raw.get("skew", 0.0)) else math.nan
        if not math.isfinite(skew):
            raise InvalidCamera("must be a finite number", field=f"{field}.intrinsics.skew")
        fx, fy, cx, cy = values["fx"], values["fy"], values["cx"], values["cy"]
    else:
        raise InvalidCamera("must be {fx, fy, cx, cy} in pixels or a 3 x 3 camera matrix", field=f"{field}.intrinsics")
    where = f"{field}.intrinsics"
    for name, f, side in (("fx", fx, w), ("fy", fy, h)):
        if f <= 0:
            raise InvalidCamera(f"focal length {name} must be positive, got {f:g} px", field=f"{where}.{name}", limit="> 0")
        fov = math.degrees(2 * math.atan(side / (2 * f)))
        if fov > MAX_FIELD_OF_VIEW_DEG or fov < MIN_FIELD_OF_VIEW_DEG:
            raise InvalidCamera(f"{name} = {f:g} px gives a {fov:.2f} degree field of view over {side} px; a pinhole "
                                f"camera's lies within [{MIN_FIELD_OF_VIEW_DEG:g}, {MAX_FIELD_OF_VIEW_DEG:g}] "
                                "(is it in pixels, for this image size?)", field=f"{where}.{name}",
                                limit=[MIN_FIELD_OF_VIEW_DEG, MAX_FIELD_OF_VIEW_DEG])
    if not (1 / MAX_ASPECT <= fx / fy <= MAX_ASPECT):
        raise InvalidCamera(f"fx / fy = {fx / fy:.3f}: pixels that unequal are not a real sensor", field=f"{where}.fy",
                            limit=[1 / MAX_ASPECT, MAX_ASPECT])
    if not (0 <= cx <= w):
        raise InvalidCamera(f"principal point cx = {cx:g} px lies outside the {w} px wide image", field=f"{where}.cx", limit=[0, w])
    if not (0 <= cy <= h):
        raise InvalidCamera(f"principal point cy = {cy:g} px lies outside the {h} px high image", field=f"{where}.cy", limit=[0, h])
    if abs(skew) > 0.1 * fx:
        raise InvalidCamera(f"skew {skew:g} px is over a tenth of fx", field=f"{where}.skew", limit=0.1 * fx)
    dist = data.get("distortion", [])
    if not isinstance(dist, list) or not all(_finite(v) for v in dist):
        raise InvalidCamera("must be a list of finite numbers [k1, k2, p1, p2, k3, ...]", field=f"{field}.distortion")
    if len(dist) not in DISTORTION_LENGTHS:
        raise InvalidCamera(f"OpenCV takes 0, 4, 5, 8, 12 or 14 distortion coefficients, got {len(dist)}",
                            field=f"{field}.distortion", limit=list(DISTORTION_LENGTHS))
    intrinsics = Intrinsics(w, h, fx, fy, cx, cy, skew, tuple(float(v) for v in dist))
    _check_distortion_monotonic(intrinsics, f"{field}.distortion")
    return intrinsics


def _check_distortion_monotonic(k: Intrinsics, field: str) -> None:
    """Radial distortion must not fold the image over itself anywhere inside it."""
    d = list(k.distortion) + [0.0] * (8 - len(k.distortion))
    if not any(d):
        return
    k1, k2, _, _, k3, k4, k5, k6 = d[:8]
    corner = max(math.hypot(x - k.cx, y - k.cy) for x in (0, k.width_px) for y in (0, k.height_px))
    r_image = corner / min(k.fx, k.fy)  # the corner's distorted radius, normalised
    r = np.linspace(0.0, 2.0 * r_image, 2001)  # undistorted radii enough to reach past the corner
    r2 = r * r
    rd = r * (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    inc = np.diff(rd)
    bad = np.flatnonzero(inc <= 0)
    if bad.size and rd[bad[0]] < r_image:
        fold_px = rd[bad[0]] * min(k.fx, k.fy)
        raise InvalidCamera(f"the radial distortion folds the image over {fold_px:.0f} px from the principal point, "
                            f"inside the image (corner at {corner:.0f} px): not a real lens", field=field)
    if rd[-1] < r_image:
        raise InvalidCamera("the radial distortion never reaches the image corners: not a real lens", field=field)


def parse_transform(data: Any, field: str) -> Transform:
    if not isinstance(data, dict):
        raise InvalidCamera("must be {position: [x, y, z], orientation: [x, y, z, w]}", field=field)
    _no_unknown(data, {"position", "orientation"}, field)
    pos = data.get("position")
    if not isinstance(pos, list) or len(pos) != 3 or not all(_finite(v) for v in pos):
        raise InvalidCamera("must be three finite numbers (metres)", field=f"{field}.position")
    if max(abs(v) for v in pos) > 100:
        raise InvalidCamera("is more than 100 m away (metres, not millimetres?)", field=f"{field}.position", limit=100)
    q = data.get("orientation", [0, 0, 0, 1])
    if not isinstance(q, list) or len(q) != 4 or not all(_finite(v) for v in q):
        raise InvalidCamera("must be a quaternion [x, y, z, w]", field=f"{field}.orientation")
    norm = math.sqrt(sum(v * v for v in q))
    if not (0.99 <= norm <= 1.01):
        raise InvalidCamera(f"must be a unit quaternion [x, y, z, w], norm is {norm:.4g}", field=f"{field}.orientation")
    return Transform.from_pose(pos, q)


def parse_board(data: Any, field: str) -> TableBoard:
    if not isinstance(data, dict):
        raise InvalidCamera("must be an object", field=field)
    _no_unknown(data, _BOARD_FIELDS, field)
    try:
        dictionary = canonical_dictionary(data.get("dictionary"), f"{field}.dictionary")
    except InvalidCatalog as exc:
        raise InvalidCamera(exc.message, field=exc.field) from None
    counts = []
    for k in ("markers_x", "markers_y"):
        v = data.get(k)
        if isinstance(v, bool) or not isinstance(v, int) or not (1 <= v <= 100):
            raise InvalidCamera("must be an integer number of markers within 1 .. 100", field=f"{field}.{k}", limit=[1, 100])
        counts.append(v)
    nx, ny = counts
    side = data.get("marker_side_m")
    if not _finite(side) or not (0 < side <= 2.0):
        raise InvalidCamera("must be the markers' side in metres, within (0, 2]", field=f"{field}.marker_side_m")
    sep = data.get("separation_m", 0.0)
    if not _finite(sep) or not (0 <= sep <= 2.0):
        raise InvalidCamera("must be the gap between markers in metres, within [0, 2]", field=f"{field}.separation_m")
    n = nx * ny
    if "ids" in data:
        ids = data["ids"]
        if not isinstance(ids, list) or len(ids) != n or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
            raise InvalidCamera(f"must be {n} integer ids, row by row", field=f"{field}.ids")
        if len(set(ids)) != n:
            raise InvalidCamera("ids must be distinct", field=f"{field}.ids")
    else:
        first = data.get("first_id", 0)
        if isinstance(first, bool) or not isinstance(first, int) or first < 0:
            raise InvalidCamera("must be a non-negative integer", field=f"{field}.first_id")
        ids = list(range(first, first + n))
    if max(ids) >= DICTIONARIES[dictionary] or min(ids) < 0:
        raise InvalidCamera(f"{dictionary} holds ids 0 .. {DICTIONARIES[dictionary] - 1}; the board needs up to {max(ids)}",
                            field=f"{field}.ids", limit=[0, DICTIONARIES[dictionary] - 1])
    table_from_board = Transform.identity()
    if data.get("table_from_board") is not None:
        table_from_board = parse_transform(data["table_from_board"], f"{field}.table_from_board")
    min_markers = data.get("min_markers", DEFAULT_MIN_BOARD_MARKERS)
    if isinstance(min_markers, bool) or not isinstance(min_markers, int) or not (1 <= min_markers <= n):
        raise InvalidCamera(f"must be an integer within 1 .. {n}", field=f"{field}.min_markers", limit=[1, n])
    return TableBoard(dictionary, nx, ny, float(side), float(sep), tuple(ids), table_from_board, min_markers)


def parse_sensor_noise(data: Any, field: str) -> SensorNoise:
    if not isinstance(data, dict):
        raise InvalidCamera("must be {sigma_x_m, sigma_y_m, sigma_yaw_rad}", field=field)
    _no_unknown(data, {"sigma_x_m", "sigma_y_m", "sigma_yaw_rad", "source"}, field)
    values = {}
    for k, hi in (("sigma_x_m", 0.1), ("sigma_y_m", 0.1), ("sigma_yaw_rad", math.pi)):
        v = data.get(k, 0.0)
        if not _finite(v) or not (0 <= v <= hi):
            raise InvalidCamera(f"must be within [0, {hi:g}]", field=f"{field}.{k}", limit=[0, hi])
        values[k] = float(v)
    source = data.get("source")
    return SensorNoise(values["sigma_x_m"], values["sigma_y_m"], values["sigma_yaw_rad"],
                       source if isinstance(source, str) else None)


def _finite(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


def _no_unknown(data: dict[str, Any], allowed: set[str], field: str) -> None:
    extra = sorted(set(data) - allowed)
    if extra:
        raise InvalidCamera(f"unknown field {extra[0]!r} (allowed: {', '.join(sorted(allowed))})", field=f"{field}.{extra[0]}")
