"""Engine-level scenes shared by the backend tests: columns of blocks as (n, 7) poses, an independent
static-margin oracle for axis-aligned columns, and staircases scaled to a chosen margin."""

from __future__ import annotations

import numpy as np

from stackcause.physics import BlockBody, Scene

CUBE = 0.05

# Block kinds of the mixed-size towers (footprint x, footprint y, height in metres).
MIXED = {
    "cube": (0.05, 0.05, 0.05),
    "slab": (0.06, 0.06, 0.02),
    "wide": (0.08, 0.08, 0.04),
    "narrow": (0.04, 0.04, 0.04),
}


def cube_scene(n: int) -> Scene:
    return Scene(tuple(BlockBody(f"cube{i}", (CUBE, CUBE, CUBE), 0.1, 0.5) for i in range(n)))


def mixed_scene(kinds: list[str], density: float) -> Scene:
    return Scene(tuple(BlockBody(f"{k}{i}", MIXED[k], density * float(np.prod(MIXED[k])), 0.5)
                       for i, k in enumerate(kinds)))


def column(scene: Scene, xy: np.ndarray | list[tuple[float, float]] | None = None) -> np.ndarray:
    """Poses (n, 7) of an axis-aligned column of flat-lying blocks resting on the table."""
    heights = np.array([b.size_m[2] for b in scene.bodies])
    pose = np.zeros((scene.n_blocks, 7))
    if xy is not None:
        pose[:, :2] = np.asarray(xy, dtype=float)
    pose[:, 2] = np.cumsum(heights) - heights / 2
    pose[:, 6] = 1.0
    return pose


def com_margin_m(scene: Scene, xy: np.ndarray) -> float:
    """Signed static margin of an axis-aligned column (negative: it must fall).

    Written out here on purpose, apart from stackcause.equilibrium, so the engines are checked against an
    oracle that shares no code with the package."""
    sizes = np.array([b.size_m for b in scene.bodies])
    masses = np.array([b.mass_kg for b in scene.bodies])
    margin = np.inf
    for k in range(scene.n_blocks - 1):
        above = masses[k + 1:]
        com = (xy[k + 1:] * above[:, None]).sum(0) / above.sum()
        lo = np.maximum(xy[k] - sizes[k, :2] / 2, xy[k + 1] - sizes[k + 1, :2] / 2)
        hi = np.minimum(xy[k] + sizes[k, :2] / 2, xy[k + 1] + sizes[k + 1, :2] / 2)
        margin = min(margin, float(np.min(np.concatenate([com - lo, hi - com]))))
    return margin


def staircase(scene: Scene, direction: np.ndarray, target_m: float) -> np.ndarray:
    """xy offsets along ``direction`` (per interface) scaled to a COM margin of ``target_m``."""

    def xy_at(scale: float) -> np.ndarray:
        xy = np.zeros((scene.n_blocks, 2))
        xy[1:] = np.cumsum(direction * scale, axis=0)
        return xy

    lo, hi = 0.0, 1.0
    while com_margin_m(scene, xy_at(hi)) > target_m:
        hi *= 2
    for _ in range(50):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if com_margin_m(scene, xy_at(mid)) > target_m else (lo, mid)
    return xy_at((lo + hi) / 2)


def noisy_poses(scene: Scene, rollouts: int, sd_m: float, seed: int) -> np.ndarray:
    """A column with Gaussian x, y noise (sd_m) and yaw noise (0.05 rad) per block: some stand, some fall."""
    rng = np.random.default_rng(seed)
    poses = np.repeat(column(scene)[None], rollouts, axis=0)
    poses[:, :, :2] += rng.normal(0.0, sd_m, size=(rollouts, scene.n_blocks, 2))
    yaw = rng.normal(0.0, 0.05, size=(rollouts, scene.n_blocks))
    poses[:, :, 5] = np.sin(yaw / 2)
    poses[:, :, 6] = np.cos(yaw / 2)
    return poses


def tilted_column(scene: Scene, xy: np.ndarray, tilt_deg: float) -> np.ndarray:
    """A column with every block turned ``tilt_deg`` about x (the kind of residue a solver or a perception
    system leaves), each resting on the tilted block below."""
    poses = column(scene, xy)
    half = np.radians(tilt_deg) / 2
    poses[:, 3:7] = [np.sin(half), 0.0, 0.0, np.cos(half)]
    sizes = np.array([b.size_m for b in scene.bodies])
    hz = 0.5 * (sizes[:, 2] * np.cos(2 * half) + sizes[:, 1] * np.sin(2 * half))
    poses[:, 2] = np.cumsum(2 * hz) - hz
    return poses
