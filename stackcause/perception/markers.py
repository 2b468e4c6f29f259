"""Marker sightings: what a detector reports about one marker, and the marker-pose file of other detectors.

A :class:`MarkerSighting` is one marker seen once: its identity, one or more candidate poses in the
camera frame (a single square marker's pose is ambiguous; OpenCV's IPPE solver returns both
solutions with their reprojection errors) and, from an image, the unit viewing rays (bearings) of
its four corners, which the reconstruction fits blocks to.

A marker-pose file lets an existing perception stack feed the reconstruction (schema:
``stackcause/schema/markers.schema.json``)::

    {"frame": "camera",
     "markers": [{"dictionary": "DICT_4X4_50", "id": 3,
                  "position": [0.01, -0.02, 0.71], "orientation": [x, y, z, w]}]}

``frame`` is ``camera`` (OpenCV's camera axes; the camera file's ``table_from_camera`` or the table
board's markers in the same list give the table) or ``table``. Each marker's pose is OpenCV's marker
frame (centre of the black square, x right and y up in the marker image, z out of the marker).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..jsonfile import read_json
from ..errors import PerceptionError
from .catalog import MarkerKey, canonical_dictionary
from .frames import Transform

MAX_MARKERS = 4096


@dataclass(frozen=True, eq=False)
class PoseCandidate:
    """One solution for a marker's pose, ``camera_from_marker``, and how well it explains the corners seen."""

    camera_from_marker: Transform
    reprojection_px: float | None = None


@dataclass(frozen=True, eq=False)
class MarkerSighting:
    """One marker seen: identity, candidate poses (best first), and, from an image, its corners."""

    key: MarkerKey
    candidates: tuple[PoseCandidate, ...]
    corners_px: np.ndarray | None = None  # (4, 2), OpenCV's corner order
    bearings_camera: np.ndarray | None = None  # (4, 3) unit rays of the corners, camera frame

    def where(self) -> str:
        if self.corners_px is None:
            return ""
        c = self.corners_px.mean(axis=0)
        return f" at pixel ({c[0]:.0f}, {c[1]:.0f})"


@dataclass(frozen=True)
class MarkerPoseList:
    """Marker sightings from a marker-pose file, and the frame their poses are in."""

    frame: str
    sightings: tuple[MarkerSighting, ...]


def load_marker_poses(path: str | Path) -> MarkerPoseList:
    path = Path(path)
    data = read_json(path, field="markers", error=PerceptionError)
    return parse_marker_poses(data)


def parse_marker_poses(data: Any, field: str = "markers") -> MarkerPoseList:
    from ..errors import InvalidCatalog

    if not isinstance(data, dict):
        raise PerceptionError("must be an object with 'frame' and 'markers'", field=field)
    extra = sorted(set(data) - {"frame", "markers", "description"})
    if extra:
        raise PerceptionError(f"unknown field {extra[0]!r} (allowed: description, frame, markers)", field=f"{field}.{extra[0]}")
    frame = data.get("frame", "camera")
    if frame not in ("camera", "table"):
        raise PerceptionError(f"must be 'camera' or 'table', got {frame!r}", field=f"{field}.frame")
    items = data.get("markers")
    if not isinstance(items, list):
        raise PerceptionError("must be a list of marker poses", field=f"{field}.markers")
    if len(items) > MAX_MARKERS:
        raise PerceptionError(f"has {len(items)} markers; the limit is {MAX_MARKERS}", field=f"{field}.markers",
                              limit=MAX_MARKERS)
    sightings = []
    for k, m in enumerate(items):
        where = f"{field}.markers[{k}]"
        if not isinstance(m, dict):
            raise PerceptionError("must be an object", field=where)
        extra = sorted(set(m) - {"dictionary", "id", "position", "orientation"})
        if extra:
            raise PerceptionError(f"unknown field {extra[0]!r} (allowed: dictionary, id, orientation, position)",
                                  field=f"{where}.{extra[0]}")
        try:
            dictionary = canonical_dictionary(m.get("dictionary"), f"{where}.dictionary")
        except InvalidCatalog as exc:
            raise PerceptionError(exc.message, field=exc.field) from None
        mid = m.get("id")
        if isinstance(mid, bool) or not isinstance(mid, int) or mid < 0:
            raise PerceptionError("must be a non-negative integer", field=f"{where}.id")
        pos = m.get("position")
        if not isinstance(pos, list) or len(pos) != 3 or not all(_finite(v) for v in pos):
            raise PerceptionError("must be three finite numbers (metres)", field=f"{where}.position")
        q = m.get("orientation")
        if not isinstance(q, list) or len(q) != 4 or not all(_finite(v) for v in q):
            raise PerceptionError("must be a quaternion [x, y, z, w]", field=f"{where}.orientation")
        norm = math.sqrt(sum(v * v for v in q))
        if not (0.99 <= norm <= 1.01):
            raise PerceptionError(f"must be a unit quaternion [x, y, z, w], norm is {norm:.4g}", field=f"{where}.orientation")
        sightings.append(MarkerSighting(MarkerKey(dictionary, mid), (PoseCandidate(Transform.from_pose(pos, q)),)))
    return MarkerPoseList(frame, tuple(sightings))


def marker_poses_to_dict(sightings: tuple[MarkerSighting, ...] | list[MarkerSighting], frame: str = "camera") -> dict[str, Any]:
    """The marker-pose file of sightings (each one's first candidate)."""
    out = []
    for s in sightings:
        pose = s.candidates[0].camera_from_marker.to_dict()
        out.append({"dictionary": s.key.dictionary, "id": s.key.id, **pose})
    return {"frame": frame, "markers": out}


def is_marker_pose_file(path: str | Path) -> bool:
    """A JSON file whose top level has a 'markers' list (a tower file has 'blocks')."""
    path = Path(path)
    if path.suffix.lower() != ".json":
        return False
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return isinstance(data, dict) and "markers" in data and "blocks" not in data


def _finite(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


__all__ = ["MarkerPoseList", "MarkerSighting", "PoseCandidate", "is_marker_pose_file", "load_marker_poses",
           "marker_poses_to_dict", "parse_marker_poses"]
