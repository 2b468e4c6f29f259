"""The OpenCV shell of perception: find markers in an image, estimate their poses, find the table.

OpenCV's ArUco detector (``cv2.aruco.ArucoDetector``, in the main modules since OpenCV 4.7) finds
the markers of every dictionary the catalogue and the board use, ArUco and AprilTag families alike,
with sub-pixel corner refinement. Each marker's pose comes from ``cv2.solvePnPGeneric`` with the
IPPE square solver, which returns both poses a square can have with their reprojection errors (the
reconstruction picks between them). The corners' viewing rays come from ``cv2.undistortPoints``.
The table frame comes from the camera file, or from the board's corners in the image
(``cv2.solvePnP``, IPPE for a plane, then Levenberg-Marquardt refinement).

Everything after that is the pure core (:mod:`stackcause.perception.reconstruction`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from ..errors import BackendUnavailable, InvalidCamera, NoTableBoard, PerceptionError
from .camera import Camera, Intrinsics, TableBoard
from .catalog import Catalog, MarkerKey, marker_corners
from .frames import Transform
from .markers import MarkerPoseList, MarkerSighting, PoseCandidate, is_marker_pose_file, load_marker_poses
from .reconstruction import Reconstruction, ReconstructionOptions, View, reconstruct, table_from_board_markers

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")


def cv2_module() -> Any:
    try:
        import cv2
    except ImportError:
        raise BackendUnavailable("perception from images needs OpenCV: pip install 'stackcause[perception]'",
                                 field="perception") from None
    if not hasattr(cv2, "aruco") or not hasattr(cv2.aruco, "ArucoDetector"):
        raise BackendUnavailable(f"OpenCV {cv2.__version__} has no cv2.aruco.ArucoDetector; 4.7 or newer is needed: "
                                 "pip install 'stackcause[perception]'", field="perception")
    return cv2


@dataclass(frozen=True, eq=False)
class Detection:
    """A marker found in an image: identity and its four corners in pixels (OpenCV's order)."""

    key: MarkerKey
    corners_px: np.ndarray
    role: str = "block"  # "block", "board" or "unknown"


@dataclass(frozen=True, eq=False)
class Perception:
    """A reconstruction and what it was made from (for pictures and reports)."""

    reconstruction: Reconstruction
    camera: Camera | None
    detections: tuple[Detection, ...] = ()
    image: np.ndarray | None = None  # RGB
    source: str = ""
    catalog: Catalog | None = None

    @property
    def tower(self) -> Any:
        return self.reconstruction.tower

    def to_dict(self) -> dict[str, Any]:
        out = {"source": self.source, **self.reconstruction.to_dict()}
        if self.detections:
            out["detections"] = [{"dictionary": d.key.dictionary, "id": d.key.id, "role": d.role,
                                  "corners_px": np.round(d.corners_px, 2).tolist()} for d in self.detections]
        return out


def load_image(path: str | Path) -> np.ndarray:
    """An image file as an RGB array."""
    cv2 = cv2_module()
    path = Path(path)
    if not path.is_file():
        raise PerceptionError(f"no image file {path}", field="image")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise PerceptionError(f"{path} is not an image OpenCV can read", field="image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def detect_markers(image: np.ndarray, dictionaries: Iterable[str]) -> list[Detection]:
    """Every marker of the named dictionaries in an RGB or grey image, corners refined to sub-pixel."""
    cv2 = cv2_module()
    grey = image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    out: list[Detection] = []
    for name in sorted(set(dictionaries)):
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementWinSize = 3
        params.cornerRefinementMinAccuracy = 0.01
        corners, ids, _ = cv2.aruco.ArucoDetector(dictionary, params).detectMarkers(grey)
        if ids is None:
            continue
        for c, i in zip(corners, ids.reshape(-1)):
            out.append(Detection(MarkerKey(name, int(i)), np.asarray(c, dtype=float).reshape(4, 2)))
    return out


def marker_sighting(detection: Detection, side_m: float, intrinsics: Intrinsics) -> MarkerSighting:
    """Both IPPE poses of a square marker with their reprojection errors, and its corners' rays."""
    cv2 = cv2_module()
    k, dist = intrinsics.matrix(), intrinsics.distortion_array()
    corners = detection.corners_px.reshape(4, 1, 2).astype(np.float64)
    n, rvecs, tvecs, errors = cv2.solvePnPGeneric(marker_corners(side_m), corners, k, dist,
                                                  flags=cv2.SOLVEPNP_IPPE_SQUARE)
    errors = np.asarray(errors).reshape(-1) if errors is not None else [None] * n
    cands = sorted((PoseCandidate(Transform.from_rvec(r, t), float(e) if e is not None else None)
                    for r, t, e in zip(rvecs, tvecs, errors)), key=lambda c: c.reprojection_px or 0.0)
    cands = [c for c in cands if c.camera_from_marker.translation_m[2] > 0]  # in front of the camera
    return MarkerSighting(detection.key, tuple(cands), detection.corners_px, bearings(detection.corners_px, intrinsics))


def bearings(pixels: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Unit viewing rays ``(n, 3)`` in the camera frame of pixel positions ``(n, 2)``, distortion removed."""
    cv2 = cv2_module()
    pts = cv2.undistortPoints(np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2), intrinsics.matrix(),
                              intrinsics.distortion_array()).reshape(-1, 2)
    rays = np.column_stack([pts, np.ones(len(pts))])
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def table_from_board_image(detections: Sequence[Detection], board: TableBoard, intrinsics: Intrinsics) -> tuple[Transform, str]:
    """The camera's pose in the table frame from the board markers' corners in the image."""
    cv2 = cv2_module()
    keys = set(board.keys())
    seen = [d for d in detections if d.key in keys]
    if len(seen) < board.min_markers:
        raise NoTableBoard(
            f"{len(seen)} marker(s) of the table board ({board.describe()}) in the image; at least {board.min_markers} are "
            "needed to find the table. Bring the board into view, or give table_from_camera in the camera file",
            field="camera.board", seen=len(seen), limit=board.min_markers)
    obj = np.vstack([board.corners_board(d.key.id) for d in seen])
    img = np.vstack([d.corners_px for d in seen]).reshape(-1, 1, 2)
    k, dist = intrinsics.matrix(), intrinsics.distortion_array()
    ok, rvec, tvec = cv2.solvePnP(obj, img, k, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise NoTableBoard("the table board's corners admit no camera pose", field="camera.board")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, k, dist, rvec, tvec)
    projected, _ = cv2.projectPoints(obj, rvec, tvec, k, dist)
    rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - img.reshape(-1, 2)) ** 2, axis=1))))
    camera_from_board = Transform.from_rvec(rvec, tvec)
    table_from_camera = board.table_from_board @ camera_from_board.inverse()
    return table_from_camera, f"the table board ({len(seen)} of {len(board.ids)} markers, {rms:.2f} px rms)"


def perceive_image(image: np.ndarray | str | Path, camera: Camera, catalog: Catalog,
                   options: ReconstructionOptions | None = None) -> Perception:
    """Detect, estimate and reconstruct the tower in one image (an RGB array or an image file)."""
    source = ""
    if not isinstance(image, np.ndarray):
        source = str(image)
        image = load_image(image)
    k = camera.intrinsics
    h, w = image.shape[:2]
    if (w, h) != (k.width_px, k.height_px):
        raise InvalidCamera(f"the image is {w} x {h} px but the camera file is calibrated for {k.width_px} x {k.height_px}",
                            field="camera.image_size")
    board = camera.board
    dictionaries = set(catalog.dictionaries()) | ({board.dictionary} if board is not None else set())
    detections = detect_markers(image, dictionaries)
    index = catalog.marker_index()
    board_keys = set(board.keys()) if board is not None else set()
    labelled = tuple(Detection(d.key, d.corners_px, "board" if d.key in board_keys else
                               "block" if d.key in index else "unknown") for d in detections)
    if camera.table_from_camera is not None:
        table_from_camera, how = camera.table_from_camera, "the camera file"
    elif board is not None:
        table_from_camera, how = table_from_board_image(labelled, board, k)
    else:  # parse_camera refuses this; a Camera built by hand may not
        raise NoTableBoard("no table_from_camera and no table board in the camera", field="camera")
    sightings = [marker_sighting(d, index[d.key][1].side_m, k) if d.key in index else
                 MarkerSighting(d.key, (), d.corners_px) for d in labelled if d.role != "board"]
    view = View(table_from_camera, how, k.pixels_per_radian)
    reconstruction = reconstruct(sightings, catalog, view, options, board)
    return Perception(reconstruction, camera, labelled, image, source, catalog)


def perceive_marker_poses(markers: MarkerPoseList | str | Path, camera: Camera | None, catalog: Catalog,
                          options: ReconstructionOptions | None = None) -> Perception:
    """Reconstruct from marker poses another detector estimated (no image, no rays: no refinement)."""
    source = ""
    if not isinstance(markers, MarkerPoseList):
        source = str(markers)
        markers = load_marker_poses(markers)
    if markers.frame == "table":
        table_from_camera, how = Transform.identity(), "the marker poses (given in the table frame)"
    elif camera is not None and camera.table_from_camera is not None:
        table_from_camera, how = camera.table_from_camera, "the camera file"
    elif camera is not None and camera.board is not None:
        table_from_camera, how = table_from_board_markers(markers.sightings, camera.board)
    else:
        raise NoTableBoard("marker poses in the camera frame need the camera's table_from_camera, or the table board's "
                           "markers among them and the board in the camera file", field="camera")
    sightings = list(markers.sightings)
    pixels_per_radian = None
    if markers.frame == "camera" and camera is not None:
        # Another detector's marker pose is least certain along the line of sight, as the corners it came from
        # are: fit blocks to the rays to the corners the poses imply, weighted as pixels of this camera.
        index = catalog.marker_index()
        pixels_per_radian = camera.intrinsics.pixels_per_radian
        sightings = [_with_rays(s, index[s.key][1].side_m) if s.key in index else s for s in sightings]
    view = View(table_from_camera, how, pixels_per_radian)
    board = camera.board if camera is not None else None
    reconstruction = reconstruct(sightings, catalog, view, options, board)
    return Perception(reconstruction, camera, (), None, source, catalog)


def _with_rays(s: MarkerSighting, side_m: float) -> MarkerSighting:
    corners = s.candidates[0].camera_from_marker.apply(marker_corners(side_m))
    return MarkerSighting(s.key, s.candidates, s.corners_px, corners / np.linalg.norm(corners, axis=1, keepdims=True))


def perceive(source: str | Path | np.ndarray | MarkerPoseList, camera: Camera, catalog: Catalog,
             options: ReconstructionOptions | None = None) -> Perception:
    """The tower in an image (array or file) or a marker-pose file (``.json`` with a ``markers`` list)."""
    if isinstance(source, MarkerPoseList):
        return perceive_marker_poses(source, camera, catalog, options)
    if isinstance(source, (str, Path)) and Path(source).suffix.lower() == ".json":
        if not is_marker_pose_file(source):
            raise PerceptionError(f"{source} is not a marker-pose file (a JSON object with a 'markers' list)",
                                  field="markers")
        return perceive_marker_poses(source, camera, catalog, options)
    return perceive_image(source, camera, catalog, options)


def is_perception_input(path: str | Path) -> bool:
    """An image file, or a marker-pose file: something ``perceive`` reads rather than a tower file."""
    path = Path(path)
    return path.suffix.lower() in IMAGE_SUFFIXES or is_marker_pose_file(path)
