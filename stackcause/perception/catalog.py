"""The block catalogue: which blocks exist, their physical properties, and where their markers sit.

A catalogue file is JSON (schema: ``stackcause/schema/catalog.schema.json``, example:
``examples/perception/catalog.json``)::

    {"dictionary": "DICT_4X4_50", "marker_side_m": 0.03,
     "blocks": [
       {"name": "red", "size": [0.05, 0.05, 0.05], "mass": 0.1, "friction": 0.5, "colour": "#d62728",
        "markers": [{"id": 0, "face": "+z"},
                    {"id": 1, "face": "+x", "position": [0.0, 0.0], "rotation_deg": 0}]}]}

Per block: ``name``, ``size`` (full extents along the block's own x, y, z axes, metres), ``mass`` (kg),
``friction`` (default 0.5), ``colour`` (a CSS name or ``#rrggbb``; pictures and rendering) and its
``markers``. Per marker: ``dictionary`` (an OpenCV ArUco or AprilTag dictionary such as
``DICT_4X4_50`` or ``DICT_APRILTAG_36H11``; default the catalogue's), ``id``, ``side_m`` (the black
square's outer edge, OpenCV's marker length; default the catalogue's ``marker_side_m``), ``face``
(``+x``, ``-x``, ``+y``, ``-y``, ``+z``, ``-z``: the block face it is stuck on, by its outward normal
in the block's own axes), ``position`` (its centre on the face, metres, in the face's (u, v) axes;
default the face centre) and ``rotation_deg`` (its turn on the face about the outward normal,
counter-clockwise seen from outside; default 0).

Face axes (u, v, outward normal n; right-handed, u x v = n; looking at the face from outside, u points
right and v up): ``+z``: (+x, +y); ``-z``: (+x, -y); ``+x``: (+y, +z); ``-x``: (-y, +z); ``+y``: (-x, +z);
``-y``: (+x, +z). At rotation 0 the marker's top edge points along v.

The marker frame is OpenCV's: origin at the marker centre, x to the right and y up in the marker
image, z out of the face. Its corners, in OpenCV's order (top-left, top-right, bottom-right,
bottom-left), are ``(-s/2, s/2)``, ``(s/2, s/2)``, ``(s/2, -s/2)``, ``(-s/2, -s/2)``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..jsonfile import read_json
from ..errors import InvalidCatalog, InvalidTower
from ..tower import Block, parse_block
from .frames import Transform

# OpenCV's predefined dictionaries and how many ids each holds (cv2.aruco.DICT_*), so the catalogue is
# checked without importing OpenCV.
DICTIONARIES: dict[str, int] = {
    **{f"DICT_{b}X{b}_{n}": n for b in (4, 5, 6, 7) for n in (50, 100, 250, 1000)},
    "DICT_ARUCO_ORIGINAL": 1024,
    "DICT_APRILTAG_16H5": 30,
    "DICT_APRILTAG_25H9": 35,
    "DICT_APRILTAG_36H10": 2320,
    "DICT_APRILTAG_36H11": 587,
    "DICT_ARUCO_MIP_36H12": 250,
}

MAX_MARKER_SIDE_M = 1.0
MAX_MARKERS_PER_BLOCK = 64
FIT_EPS_M = 1e-6

# (u, v, n) of each face in the block's own axes.
FACES: dict[str, tuple[tuple[int, int, int], tuple[int, int, int], tuple[int, int, int]]] = {
    "+z": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "-z": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),
    "+x": ((0, 1, 0), (0, 0, 1), (1, 0, 0)),
    "-x": ((0, -1, 0), (0, 0, 1), (-1, 0, 0)),
    "+y": ((-1, 0, 0), (0, 0, 1), (0, 1, 0)),
    "-y": ((1, 0, 0), (0, 0, 1), (0, -1, 0)),
}

_CATALOG_FIELDS = {"blocks", "dictionary", "marker_side_m", "name", "description"}
_BLOCK_FIELDS = {"name", "size", "mass", "friction", "colour", "markers"}
_MARKER_FIELDS = {"dictionary", "id", "side_m", "face", "position", "rotation_deg"}


def canonical_dictionary(name: Any, field: str) -> str:
    """``"DICT_4X4_50"`` from ``"DICT_4X4_50"``, ``"4x4_50"`` or ``"apriltag_36h11"``; errors list the choices."""
    if not isinstance(name, str):
        raise InvalidCatalog("must be a dictionary name such as 'DICT_4X4_50'", field=field)
    key = name.strip().upper()
    if not key.startswith("DICT_"):
        key = "DICT_" + key
    if key not in DICTIONARIES:
        raise InvalidCatalog(f"unknown marker dictionary {name!r} (known: {', '.join(DICTIONARIES)})", field=field)
    return key


@dataclass(frozen=True)
class MarkerKey:
    """A marker's identity: its dictionary and its id in it."""

    dictionary: str
    id: int

    def __str__(self) -> str:
        return f"{self.dictionary} #{self.id}"


@dataclass(frozen=True)
class MarkerSpec:
    """One printed marker on one face of a block."""

    key: MarkerKey
    side_m: float
    face: str
    position_m: tuple[float, float] = (0.0, 0.0)
    rotation_deg: float = 0.0

    def block_from_marker(self, size_m: tuple[float, float, float]) -> Transform:
        """The marker's pose in the block frame (block centre, block axes)."""
        u, v, n = (np.array(a, dtype=float) for a in FACES[self.face])
        half = 0.5 * np.asarray(size_m, dtype=float)
        centre = n * float(np.abs(n) @ half) + u * self.position_m[0] + v * self.position_m[1]
        t = math.radians(self.rotation_deg)
        x = math.cos(t) * u + math.sin(t) * v
        y = -math.sin(t) * u + math.cos(t) * v
        return Transform(np.column_stack([x, y, n]), centre)

    def corners_marker(self) -> np.ndarray:
        """The four corners ``(4, 3)`` in the marker frame, OpenCV's order."""
        return marker_corners(self.side_m)

    def to_dict(self) -> dict[str, Any]:
        return {"dictionary": self.key.dictionary, "id": self.key.id, "side_m": self.side_m, "face": self.face,
                "position": list(self.position_m), "rotation_deg": self.rotation_deg}


def marker_corners(side_m: float) -> np.ndarray:
    h = 0.5 * side_m
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class BlockSpec:
    """A catalogue block: what the tower format needs, its colour, and its markers."""

    name: str
    size_m: tuple[float, float, float]
    mass_kg: float
    friction: float
    colour: str | None
    markers: tuple[MarkerSpec, ...]

    def block(self, pose_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
              orientation_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)) -> Block:
        return Block(self.name, self.size_m, self.mass_kg, pose_position_m, orientation_xyzw, self.friction)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "size": list(self.size_m), "mass": self.mass_kg,
                               "friction": self.friction, "markers": [m.to_dict() for m in self.markers]}
        if self.colour is not None:
            out["colour"] = self.colour
        return out


@dataclass(frozen=True)
class Catalog:
    """The blocks a robot may see, by name, and the index from marker to block."""

    blocks: tuple[BlockSpec, ...]

    def block_named(self, name: str) -> BlockSpec:
        for b in self.blocks:
            if b.name == name:
                return b
        raise KeyError(name)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.blocks)

    def marker_index(self) -> dict[MarkerKey, tuple[BlockSpec, MarkerSpec]]:
        return {m.key: (b, m) for b in self.blocks for m in b.markers}

    def dictionaries(self) -> tuple[str, ...]:
        return tuple(sorted({m.key.dictionary for b in self.blocks for m in b.markers}))

    def to_dict(self) -> dict[str, Any]:
        return {"blocks": [b.to_dict() for b in self.blocks]}


def load_catalog(path: str | Path) -> Catalog:
    path = Path(path)
    data = read_json(path, field="catalog", error=InvalidCatalog)
    return parse_catalog(data)


def parse_catalog(data: Any, field: str = "catalog") -> Catalog:
    """Validate a decoded catalogue; every error names the field (``catalog.blocks[1].markers[0].face``)."""
    if not isinstance(data, dict):
        raise InvalidCatalog("must be an object with a 'blocks' list", field=field)
    _no_unknown(data, _CATALOG_FIELDS, field)
    default_dict = canonical_dictionary(data["dictionary"], f"{field}.dictionary") if "dictionary" in data else None
    default_side = _side(data["marker_side_m"], f"{field}.marker_side_m") if "marker_side_m" in data else None
    blocks_data = data.get("blocks")
    if not isinstance(blocks_data, list) or not blocks_data:
        raise InvalidCatalog("must be a non-empty list of blocks", field=f"{field}.blocks")
    blocks = tuple(_parse_block(b, f"{field}.blocks[{i}]", default_dict, default_side) for i, b in enumerate(blocks_data))
    seen_names: dict[str, int] = {}
    seen_keys: dict[MarkerKey, str] = {}
    for i, b in enumerate(blocks):
        if b.name in seen_names:
            raise InvalidCatalog(f"duplicate block name {b.name!r} (also blocks[{seen_names[b.name]}])",
                                 field=f"{field}.blocks[{i}].name")
        seen_names[b.name] = i
        for k, m in enumerate(b.markers):
            if m.key in seen_keys:
                raise InvalidCatalog(f"marker {m.key} is on block {seen_keys[m.key]!r} already; every marker must be "
                                     "unique, or it cannot say which block it is on", field=f"{field}.blocks[{i}].markers[{k}].id")
            seen_keys[m.key] = b.name
    return Catalog(blocks)


def _parse_block(data: Any, field: str, default_dict: str | None, default_side: float | None) -> BlockSpec:
    if not isinstance(data, dict):
        raise InvalidCatalog("must be an object", field=field)
    _no_unknown(data, _BLOCK_FIELDS, field)
    if "name" not in data:
        raise InvalidCatalog("missing required field 'name'", field=f"{field}.name")
    try:
        body = parse_block({k: data[k] for k in ("name", "size", "mass", "friction") if k in data}, field=field,
                           require_position=False)
    except InvalidTower as exc:
        raise InvalidCatalog(exc.message, field=exc.field, **exc.details) from None
    colour = data.get("colour")
    if colour is not None:
        _check_colour(colour, f"{field}.colour")
    markers_data = data.get("markers")
    if not isinstance(markers_data, list) or not markers_data:
        raise InvalidCatalog("must be a non-empty list: a block without markers cannot be seen", field=f"{field}.markers")
    if len(markers_data) > MAX_MARKERS_PER_BLOCK:
        raise InvalidCatalog(f"has {len(markers_data)} markers; the limit is {MAX_MARKERS_PER_BLOCK}",
                             field=f"{field}.markers", limit=MAX_MARKERS_PER_BLOCK)
    markers = tuple(_parse_marker(m, f"{field}.markers[{k}]", body.size_m, default_dict, default_side)
                    for k, m in enumerate(markers_data))
    for a in range(len(markers)):
        for b in range(a):
            if markers[a].face == markers[b].face and _squares_overlap(markers[a], markers[b]):
                raise InvalidCatalog(f"marker {markers[a].key} overlaps marker {markers[b].key} on face {markers[a].face}",
                                     field=f"{field}.markers[{a}].position")
    return BlockSpec(body.name, body.size_m, body.mass_kg, body.friction, colour, markers)


def _parse_marker(data: Any, field: str, size_m: tuple[float, float, float], default_dict: str | None,
                  default_side: float | None) -> MarkerSpec:
    if not isinstance(data, dict):
        raise InvalidCatalog("must be an object", field=field)
    _no_unknown(data, _MARKER_FIELDS, field)
    if "dictionary" in data:
        dictionary = canonical_dictionary(data["dictionary"], f"{field}.dictionary")
    elif default_dict is not None:
        dictionary = default_dict
    else:
        raise InvalidCatalog("missing 'dictionary' (give it here or once for the whole catalogue)", field=f"{field}.dictionary")
    if "id" not in data:
        raise InvalidCatalog("missing required field 'id'", field=f"{field}.id")
    mid = data["id"]
    if isinstance(mid, bool) or not isinstance(mid, int) or not (0 <= mid < DICTIONARIES[dictionary]):
        raise InvalidCatalog(f"must be an integer id of {dictionary}, 0 .. {DICTIONARIES[dictionary] - 1}; got {mid!r}",
                             field=f"{field}.id", limit=[0, DICTIONARIES[dictionary] - 1])
    if "side_m" in data:
        side = _side(data["side_m"], f"{field}.side_m")
    elif default_side is not None:
        side = default_side
    else:
        raise InvalidCatalog("missing 'side_m' (give it here or 'marker_side_m' for the whole catalogue)", field=f"{field}.side_m")
    face = data.get("face")
    if face not in FACES:
        raise InvalidCatalog(f"must be one of {', '.join(FACES)} (the face's outward normal in the block's axes); got {face!r}",
                             field=f"{field}.face")
    position = (0.0, 0.0)
    if "position" in data:
        p = data["position"]
        if not isinstance(p, list) or len(p) != 2 or not all(_finite(v) for v in p):
            raise InvalidCatalog("must be two finite numbers [u, v] in metres", field=f"{field}.position")
        position = (float(p[0]), float(p[1]))
    rotation = 0.0
    if "rotation_deg" in data:
        if not _finite(data["rotation_deg"]) or abs(data["rotation_deg"]) > 360:
            raise InvalidCatalog("must be a number of degrees within [-360, 360]", field=f"{field}.rotation_deg")
        rotation = float(data["rotation_deg"])
    marker = MarkerSpec(MarkerKey(dictionary, mid), side, face, position, rotation)
    # The marker's square must lie on the face.
    u, v, n = (np.array(a, dtype=float) for a in FACES[face])
    face_half = (0.5 * float(np.abs(u) @ np.array(size_m)), 0.5 * float(np.abs(v) @ np.array(size_m)))
    corners = _square_on_face(marker)
    over = max(float(np.max(np.abs(corners[:, 0]) - face_half[0])), float(np.max(np.abs(corners[:, 1]) - face_half[1])))
    if over > FIT_EPS_M:
        raise InvalidCatalog(
            f"marker {marker.key} ({side * 1000:g} mm at {position}) reaches {over * 1000:.1f} mm beyond face {face} "
            f"({2 * face_half[0] * 1000:g} x {2 * face_half[1] * 1000:g} mm)", field=f"{field}.position")
    return marker


def _square_on_face(m: MarkerSpec) -> np.ndarray:
    """The marker's corners ``(4, 2)`` in the face's (u, v) coordinates."""
    t = math.radians(m.rotation_deg)
    rot = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    return marker_corners(m.side_m)[:, :2] @ rot.T + np.array(m.position_m)


def _squares_overlap(a: MarkerSpec, b: MarkerSpec) -> bool:
    from .. import geometry

    pa, pb = _square_on_face(a), _square_on_face(b)
    axes_a = np.array([(pa[1] - pa[0]) / 2, (pa[3] - pa[0]) / 2])
    axes_b = np.array([(pb[1] - pb[0]) / 2, (pb[3] - pb[0]) / 2])
    return float(geometry.footprint_overlap_depth(pa.mean(0), axes_a, pb.mean(0), axes_b)) > FIT_EPS_M


_HEX = re.compile(r"^#[0-9a-fA-F]{6}$")


def _check_colour(colour: Any, field: str) -> None:
    if isinstance(colour, str) and _HEX.match(colour):
        return
    try:
        from matplotlib.colors import CSS4_COLORS
    except ImportError:  # without matplotlib: any plain name is taken on trust
        if isinstance(colour, str) and colour.isalpha():
            return
    else:
        if isinstance(colour, str) and colour.lower() in CSS4_COLORS:
            return
    raise InvalidCatalog(f"must be a CSS colour name or '#rrggbb', got {colour!r}", field=field)


def _side(value: Any, field: str) -> float:
    if not _finite(value) or not (0 < value <= MAX_MARKER_SIDE_M):
        raise InvalidCatalog(f"must be a marker side in metres within (0, {MAX_MARKER_SIDE_M}], got {value!r}",
                             field=field, limit=[0, MAX_MARKER_SIDE_M])
    return float(value)


def _finite(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


def _no_unknown(data: dict[str, Any], allowed: set[str], field: str) -> None:
    extra = sorted(set(data) - allowed)
    if extra:
        raise InvalidCatalog(f"unknown field {extra[0]!r} (allowed: {', '.join(sorted(allowed))})", field=f"{field}.{extra[0]}")
