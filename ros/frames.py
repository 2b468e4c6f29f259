"""Frames: ROS poses in any frame with a known transform to the table frame, or a clear refusal.

stackcause's tower format is in the table frame (z up, the table top at z = 0). A ROS request names its
frame in ``header.frame_id``; the shell is given the pose of each frame it accepts in the table frame
(``--frame base_link=x,y,z,qx,qy,qz,qw``), and refuses any other frame with an error naming it and the frames
it knows. Answers go back in the request's frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from stackcause.errors import InvalidInput, UnknownFrame
from stackcause.geometry import quat_multiply, quat_to_matrix

IDENTITY = (0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class Transform:
    """The pose of a frame F in the table frame: p_table = R p_F + t."""

    translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_xyzw: tuple[float, float, float, float] = IDENTITY

    def apply(self, position: np.ndarray, orientation_xyzw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = quat_to_matrix(np.array(self.rotation_xyzw))
        return r @ np.asarray(position, float) + np.array(self.translation_m), \
            quat_multiply(np.array(self.rotation_xyzw), np.asarray(orientation_xyzw, float))

    def rotate(self, vector: np.ndarray) -> np.ndarray:
        return quat_to_matrix(np.array(self.rotation_xyzw)) @ np.asarray(vector, float)

    def inverse(self) -> "Transform":
        x, y, z, w = self.rotation_xyzw
        conj = np.array([-x, -y, -z, w])
        t = -(quat_to_matrix(conj) @ np.array(self.translation_m))
        return Transform(tuple(float(v) for v in t), tuple(float(v) for v in conj))

    @property
    def is_identity(self) -> bool:
        return self.translation_m == (0.0, 0.0, 0.0) and self.rotation_xyzw == IDENTITY


@dataclass(frozen=True)
class Frames:
    """The table frame's name and the frames with a static transform to it."""

    table_frame: str = "table"
    transforms: dict[str, Transform] = field(default_factory=dict)

    def to_table(self, frame_id: str, field_name: str) -> Transform:
        if frame_id == self.table_frame:
            return Transform()
        if frame_id in self.transforms:
            return self.transforms[frame_id]
        known = ", ".join(repr(f) for f in [self.table_frame, *sorted(self.transforms)])
        what = "is empty" if not frame_id else f"{frame_id!r} has no transform to the table frame"
        raise UnknownFrame(f"the frame {what}; this server knows {known} (give the ROS shell --frame "
                           f"NAME=x,y,z,qx,qy,qz,qw for another)", field=field_name, frame=frame_id)


def parse_frame(spec: str) -> tuple[str, Transform]:
    """``NAME=x,y,z`` or ``NAME=x,y,z,yaw`` or ``NAME=x,y,z,qx,qy,qz,qw``: the frame's pose in the table frame."""
    name, sep, values = spec.partition("=")
    try:
        numbers = [float(v) for v in values.split(",")] if sep else []
    except ValueError:
        numbers = []
    if not name or len(numbers) not in (3, 4, 7) or not all(math.isfinite(v) for v in numbers):
        raise InvalidInput(f"expected NAME=x,y,z[,yaw | ,qx,qy,qz,qw] (metres, radians), got {spec!r}", field="frame")
    if len(numbers) == 4:
        yaw = numbers[3]
        rotation = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    elif len(numbers) == 7:
        q = np.array(numbers[3:])
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > 1e-3:
            raise InvalidInput(f"the rotation of frame {name!r} is not a unit quaternion (norm {norm:.4f})",
                               field="frame")
        rotation = tuple(float(v) for v in q / norm)
    else:
        rotation = IDENTITY
    return name, Transform(tuple(numbers[:3]), rotation)


def yaw_and_tilt(orientation_xyzw: np.ndarray) -> tuple[float, float]:
    """The yaw about the table's z axis and the tilt (radians) of an orientation."""
    r = quat_to_matrix(np.asarray(orientation_xyzw, float))
    yaw = math.atan2(r[1, 0], r[0, 0])
    tilt = math.acos(max(-1.0, min(1.0, float(r[2, 2]))))
    return yaw, tilt
