"""Perception: from a camera image (or another detector's marker poses) to the tower the model reasons about.

    from stackcause.perception import load_camera, load_catalog, perceive
    seen = perceive("image.png", load_camera("camera.json"), load_catalog("blocks.json"))
    seen.tower                    # the conditioned tower, blocks bottom to top, table frame
    seen.reconstruction.text()    # per block: pose, markers, what it rests on, what conditioning changed

Layout: the formats (:mod:`.catalog`, :mod:`.camera`, :mod:`.markers`) and the pure core
(:mod:`.frames`, :mod:`.reconstruction`: marker geometry, fusion, ordering, conditioning, refinement)
need numpy and scipy only; :mod:`.detection` is the OpenCV shell (markers in an image, their poses,
the table board); :mod:`.pictures` draws what was seen; :mod:`.rendering` makes synthetic images for
tests and the measurement harness (``bench/perception.py``). Method and measured errors:
docs/perception.md.
"""

from .camera import Camera, Intrinsics, SensorNoise, TableBoard, load_camera, parse_camera
from .catalog import BlockSpec, Catalog, MarkerKey, MarkerSpec, load_catalog, parse_catalog
from .frames import Transform
from .markers import MarkerPoseList, MarkerSighting, PoseCandidate, load_marker_poses, parse_marker_poses
from .reconstruction import Reconstruction, ReconstructionOptions, View, reconstruct


def perceive(source, camera, catalog, options=None):  # type: ignore[no-untyped-def]
    """The tower in an image (file or RGB array) or a marker-pose file; see :func:`.detection.perceive`."""
    from .detection import perceive as _perceive

    return _perceive(source, camera, catalog, options)


__all__ = [
    "BlockSpec", "Camera", "Catalog", "Intrinsics", "MarkerKey", "MarkerPoseList", "MarkerSighting", "MarkerSpec",
    "PoseCandidate", "Reconstruction", "ReconstructionOptions", "SensorNoise", "TableBoard", "Transform", "View",
    "load_camera", "load_catalog", "load_marker_poses", "parse_camera", "parse_catalog", "parse_marker_poses",
    "perceive", "reconstruct",
]
