"""Rigid transforms between the frames perception deals with: camera, marker, block, board, table.

A :class:`Transform` named ``a_from_b`` maps coordinates in frame ``b`` to frame ``a``
(``p_a = a_from_b.apply(p_b)``), so chains read right to left:
``table_from_block = table_from_camera @ camera_from_marker @ block_from_marker.inverse()``.
Quaternions are ``[x, y, z, w]`` as in the tower format. numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from .. import geometry


@dataclass(frozen=True, eq=False)
class Transform:
    """A rotation ``rotation`` (3x3, orthonormal, det +1) followed by a translation ``translation_m``."""

    rotation: np.ndarray
    translation_m: np.ndarray

    @classmethod
    def identity(cls) -> "Transform":
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_pose(cls, position_m: Sequence[float], orientation_xyzw: Sequence[float]) -> "Transform":
        q = np.asarray(orientation_xyzw, dtype=float)
        return cls(geometry.quat_to_matrix(q / np.linalg.norm(q)), np.asarray(position_m, dtype=float))

    @classmethod
    def from_matrix(cls, m: np.ndarray) -> "Transform":
        m = np.asarray(m, dtype=float)
        return cls(m[:3, :3].copy(), m[:3, 3].copy())

    @classmethod
    def from_rvec(cls, rvec: Sequence[float], tvec: Sequence[float]) -> "Transform":
        """From an axis-angle vector (OpenCV's ``rvec``) and a translation (``tvec``)."""
        return cls(rotation_from_rotvec(np.asarray(rvec, dtype=float).reshape(3)), np.asarray(tvec, dtype=float).reshape(3))

    def __matmul__(self, other: "Transform") -> "Transform":
        return Transform(self.rotation @ other.rotation, self.rotation @ other.translation_m + self.translation_m)

    def inverse(self) -> "Transform":
        rt = self.rotation.T
        return Transform(rt, -rt @ self.translation_m)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Points ``(..., 3)`` mapped into the target frame."""
        return np.asarray(points, dtype=float) @ self.rotation.T + self.translation_m

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation_m
        return m

    def quaternion(self) -> np.ndarray:
        return matrix_to_quat(self.rotation)

    def to_dict(self) -> dict[str, Any]:
        return {"position": [float(v) for v in self.translation_m], "orientation": [float(v) for v in self.quaternion()]}


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """The unit quaternion ``[x, y, z, w]`` (w >= 0) of a rotation matrix (Shepperd's method)."""
    r = np.asarray(r, dtype=float)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def rotation_from_rotvec(rvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: the rotation by ``|rvec|`` radians about ``rvec``."""
    theta = float(np.linalg.norm(rvec))
    if theta < 1e-12:
        return np.eye(3)
    k = rvec / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


def rotation_about_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_angle_rad(a: np.ndarray, b: np.ndarray) -> float:
    """The angle of the rotation taking ``a`` to ``b``."""
    cos = (np.trace(a.T @ b) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def mean_rotation(rotations: Sequence[np.ndarray], weights: Sequence[float] | None = None) -> np.ndarray:
    """The chordal L2 mean: the rotation nearest (Frobenius) to the weighted sum of the rotations."""
    w = np.ones(len(rotations)) if weights is None else np.asarray(weights, dtype=float)
    m = sum(wi * r for wi, r in zip(w, rotations))
    u, _, vt = np.linalg.svd(m)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    return u @ d @ vt


def fit_rigid(source: np.ndarray, target: np.ndarray) -> Transform:
    """The rigid transform taking points ``source`` (n, 3) closest to ``target`` (n, 3) (Kabsch, least squares)."""
    source = np.asarray(source, dtype=float)
    target = np.asarray(target, dtype=float)
    cs, ct = source.mean(axis=0), target.mean(axis=0)
    h = (source - cs).T @ (target - ct)
    u, _, vt = np.linalg.svd(h)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    r = vt.T @ d @ u.T
    return Transform(r, ct - r @ cs)


def yaw_of(rotation: np.ndarray) -> float:
    """Heading about world z of a block lying on a face: the angle of its first horizontal footprint axis.

    Defined modulo the block's footprint symmetry; compare yaws with :func:`yaw_difference_rad`."""
    r = np.asarray(rotation, dtype=float)
    vertical = int(np.argmax(np.abs(r[2, :])))
    first = [k for k in range(3) if k != vertical][0]
    axis = r[:, first]
    return float(np.arctan2(axis[1], axis[0]))


def yaw_difference_rad(a: float, b: float, period: float = np.pi) -> float:
    """Smallest signed difference ``a - b`` modulo ``period`` (pi: a box looks the same turned half a turn)."""
    d = (a - b + period / 2) % period - period / 2
    return float(d)
