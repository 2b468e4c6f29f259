"""True towers built from a catalogue, for the rendering tests and the measurement harness.

Each tower is made of catalogue blocks at chosen x, y, yaw and resting face, then seated exactly
(:func:`stackcause.conditioning.condition_observation`), so it is a tower that can exist and the
truth a reconstruction is scored against.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .. import geometry
from ..conditioning import condition_observation
from ..tower import Block, Tower
from .catalog import Catalog

ON_SIDE_XYZW = (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))  # turned a quarter about x: its z axis lies along y


def placed(catalog: Catalog, name: str, x_m: float, y_m: float, yaw_rad: float = 0.0, level_z_m: float = 0.0,
           face_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0)) -> Block:
    """Catalogue block ``name`` at x, y and yaw, resting on the face ``face_xyzw`` turns down, roughly at ``level_z_m``."""
    spec = catalog.block_named(name)
    q = geometry.quat_multiply(geometry.yaw_quat(np.array(yaw_rad)), np.asarray(face_xyzw, dtype=float))
    hz = float(geometry.half_height(np.array(spec.size_m), q))
    return spec.block((x_m, y_m, level_z_m + hz), tuple(float(v) for v in q))


def seated(blocks: Sequence[Block]) -> Tower:
    """The blocks (listed bottom to top) resting exactly on each other and the table."""
    return condition_observation(Tower(tuple(blocks)), None).tower


def column(catalog: Catalog, names: Sequence[str], offsets_m: Sequence[tuple[float, float]],
           yaws_rad: Sequence[float]) -> Tower:
    blocks, z = [], 0.0
    for name, (x, y), yaw in zip(names, offsets_m, yaws_rad):
        b = placed(catalog, name, x, y, yaw, z)
        blocks.append(b)
        z += 2 * float(geometry.half_height(np.array(b.size_m), np.array(b.orientation_xyzw)))
    return seated(blocks)


def bridge(catalog: Catalog, yaw_rad: float = 0.3) -> Tower:
    """Two cubes 10 cm apart, the plank across them, a cube on the plank (turned by ``yaw_rad`` as a whole)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)

    def at(u: float, v: float) -> tuple[float, float]:
        return (c * u - s * v, s * u + c * v)

    left, right = at(-0.05, 0.0), at(0.05, 0.0)
    top = at(0.004, 0.003)
    return seated([
        placed(catalog, "red", *left, yaw_rad + 0.05),
        placed(catalog, "green", *right, yaw_rad - 0.04),
        placed(catalog, "plank", 0.0, 0.0, yaw_rad, 0.05),
        placed(catalog, "blue", *top, yaw_rad + 0.4, 0.09),
    ])


def brick_on_side(catalog: Catalog, yaw_rad: float = -0.4) -> Tower:
    """The 4 x 4 x 8 cm brick lying on its side on the table, a cube on it, a cube on that."""
    return seated([
        placed(catalog, "brick", 0.0, 0.0, yaw_rad, 0.0, ON_SIDE_XYZW),
        placed(catalog, "orange", 0.006, -0.004, yaw_rad + 0.2, 0.04),
        placed(catalog, "purple", 0.002, 0.008, yaw_rad - 0.3, 0.09),
    ])


def side_by_side(catalog: Catalog) -> Tower:
    """Two cubes side by side on the table, a third on the first."""
    return seated([
        placed(catalog, "yellow", -0.035, 0.0, 0.1),
        placed(catalog, "purple", 0.035, 0.01, -0.25),
        placed(catalog, "orange", -0.03, 0.004, 0.5, 0.05),
    ])


CUBES = ("red", "green", "blue", "orange", "purple", "yellow")


def random_tower(catalog: Catalog, n_blocks: int, rng: np.random.Generator, offset_m: float = 0.012) -> Tower:
    """A tower of ``n_blocks`` (2..8): a column of cubes; from 7 blocks on the plank bridges two of them, and
    the brick lies on its side at the bottom of some."""
    if not 2 <= n_blocks <= 8:
        raise ValueError("n_blocks must be within 2..8")
    yaw0 = float(rng.uniform(-math.pi, math.pi))
    if n_blocks >= 7:
        # a bridge: two cubes, the plank, then cubes on the plank (and the brick on top for 8).
        c, s = math.cos(yaw0), math.sin(yaw0)
        blocks = [placed(catalog, "red", -0.05 * c, -0.05 * s, yaw0 + rng.normal(0, 0.05)),
                  placed(catalog, "green", 0.05 * c, 0.05 * s, yaw0 + rng.normal(0, 0.05)),
                  placed(catalog, "plank", 0.0, 0.0, yaw0, 0.05)]
        z = 0.09
        rest = list(CUBES[2:]) + (["brick"] if n_blocks == 8 else [])
        for name in rest[: n_blocks - 3]:
            x, y = rng.uniform(-offset_m, offset_m, 2)
            b = placed(catalog, name, float(x), float(y), float(rng.uniform(-math.pi, math.pi)), z)
            blocks.append(b)
            z += 2 * float(geometry.half_height(np.array(b.size_m), np.array(b.orientation_xyzw)))
        return seated(blocks)
    names: list[str] = []
    faces: list[Sequence[float]] = []
    if rng.random() < 0.3:
        names.append("brick")
        faces.append(ON_SIDE_XYZW)
    cubes = list(CUBES)
    rng.shuffle(cubes)
    names += cubes[: n_blocks - len(names)]
    faces += [(0.0, 0.0, 0.0, 1.0)] * (n_blocks - len(faces))
    blocks, z = [], 0.0
    x, y = 0.0, 0.0
    for name, face in zip(names, faces):
        b = placed(catalog, name, x, y, yaw0 + float(rng.normal(0, 0.6)), z, face)
        blocks.append(b)
        z += 2 * float(geometry.half_height(np.array(b.size_m), np.array(b.orientation_xyzw)))
        dx, dy = rng.uniform(-offset_m, offset_m, 2)
        x, y = x + float(dx), y + float(dy)
    return seated(blocks)


def absent(catalog: Catalog, tower: Tower) -> tuple[str, ...]:
    """The catalogue blocks not in ``tower`` (what to tell the reconstruction is out of view)."""
    present = {b.name for b in tower.blocks}
    return tuple(n for n in catalog.names if n not in present)
