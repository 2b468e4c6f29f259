"""The tower: blocks, the tower file format and its validation.

A tower file is JSON (schema: ``stackcause/schema/tower.schema.json``)::

    {"blocks": [
      {"name": "red", "size": [0.05, 0.05, 0.05], "mass": 0.1,
       "position": [0.0, 0.0, 0.025], "orientation": [0, 0, 0, 1], "friction": 0.5}
    ]}

SI units, z up, the table top at z = 0, blocks listed bottom to top. ``size``
is the block's full extent along its own x, y, z axes; ``position`` is its
centre; ``orientation`` a unit quaternion ``[x, y, z, w]`` (default identity)
that must leave the block lying on one of its faces; ``friction`` the sliding
friction coefficient (default 0.5). Optional physical uncertainty (the prior over the
exogenous physical variables, :class:`stackcause.noise.PhysicalPrior`): a block's
``"uncertainty": {"mass_rel_sigma": 0.1, "friction_rel_sigma": 0.2, "com_sigma_m": 0.002}``
(log-normal mass and friction about the given values, the centre of mass off the geometric centre)
and the tower's ``"table": {"friction": 0.5, "friction_rel_sigma": 0.2}``.

:func:`parse_tower` checks the structure (every error names the field) and then
the physics: the tower is *conditioned* (:mod:`stackcause.conditioning`): a tower
as perception reports it, with small tilts, gaps and interpenetrations, becomes
the nearest tower of flat-lying blocks resting exactly on the table or on blocks
listed before them; errors beyond the tolerances name the block and the amount.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from . import geometry, plausibility
from .errors import InvalidInput, InvalidTower, LimitExceeded
from .noise import BlockUncertainty, PhysicalPrior
from .physics import BlockBody, Scene

FLAT_TOLERANCE_DEG = 2.0
"""How far from lying flat on a face a commanded block's orientation may be (a placed block's,
which is not observed; observed blocks are laid flat within :class:`stackcause.conditioning.Tolerances`)."""

DEFAULT_FRICTION = 0.5
MAX_BLOCKS = 32
"""The most blocks a tower may have: the schema's ``maxItems`` and the coordinator's default ``max_blocks``."""
MAX_EXTENT_M = 10.0
MAX_MASS_KG = 1000.0
MAX_FRICTION = 10.0

_BLOCK_FIELDS = {"name", "size", "mass", "position", "orientation", "friction", "uncertainty"}
_BLOCK_REQUIRED = ("name", "size", "mass", "position")
_TOWER_FIELDS = {"blocks", "name", "description", "table"}
_TABLE_FIELDS = ("friction", "friction_rel_sigma")


@dataclass(frozen=True)
class Block:
    """One rigid box. ``size_m`` is the full extent along the block's own axes."""

    name: str
    size_m: tuple[float, float, float]
    mass_kg: float
    position_m: tuple[float, float, float]
    orientation_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    friction: float = DEFAULT_FRICTION
    # the prior over its mass, friction and centre of mass about the values above (the file's "uncertainty")
    uncertainty: BlockUncertainty = BlockUncertainty()

    @property
    def body(self) -> BlockBody:
        return BlockBody(self.name, self.size_m, self.mass_kg, self.friction)

    @property
    def pose(self) -> np.ndarray:
        return np.array(self.position_m + self.orientation_xyzw, dtype=float)

    def with_pose(self, pose: np.ndarray) -> "Block":
        pose = np.asarray(pose, dtype=float)
        return replace(
            self,
            position_m=tuple(float(v) for v in pose[:3]),  # type: ignore[arg-type]
            orientation_xyzw=tuple(float(v) for v in pose[3:7]),  # type: ignore[arg-type]
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "size": list(self.size_m),
            "mass": self.mass_kg,
            "position": list(self.position_m),
            "orientation": list(self.orientation_xyzw),
            "friction": self.friction,
            **({} if self.uncertainty.is_zero else {"uncertainty": self.uncertainty.to_dict()}),
        }


@dataclass(frozen=True)
class Tower:
    """Blocks bottom to top. Build with :func:`parse_tower` to get a checked one."""

    blocks: tuple[Block, ...]
    table_friction: float | None = None  # the table's coefficient (None: each block's own); the file's "table"
    table_friction_rel_sigma: float = 0.0

    @property
    def physical_prior(self) -> PhysicalPrior:
        """The prior over the physical parameters this tower's file sets (blocks' uncertainty, the table)."""
        return PhysicalPrior(tuple(b.uncertainty for b in self.blocks), self.table_friction,
                             self.table_friction_rel_sigma)

    @property
    def n_blocks(self) -> int:
        return len(self.blocks)

    @property
    def scene(self) -> Scene:
        return Scene(tuple(b.body for b in self.blocks))

    @property
    def sizes(self) -> np.ndarray:
        return np.array([b.size_m for b in self.blocks], dtype=float)

    @property
    def masses(self) -> np.ndarray:
        return np.array([b.mass_kg for b in self.blocks], dtype=float)

    @property
    def poses(self) -> np.ndarray:
        """``(n, 7)`` poses: position then quaternion."""
        return np.array([b.pose for b in self.blocks], dtype=float)

    def with_poses(self, poses: np.ndarray) -> "Tower":
        return replace(self, blocks=tuple(b.with_pose(p) for b, p in zip(self.blocks, poses)))

    def with_block(self, block: Block) -> "Tower":
        return replace(self, blocks=self.blocks + (block,))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"blocks": [b.to_dict() for b in self.blocks]}
        if self.table_friction is not None:
            out["table"] = {"friction": self.table_friction, "friction_rel_sigma": self.table_friction_rel_sigma}
        return out

    def top_z(self) -> float:
        hz = geometry.half_height(self.sizes, self.poses[:, 3:7])
        return float(np.max(self.poses[:, 2] + hz))


def load_tower(path: str | Path, *, check_physics: bool = True, tolerances: Any = None) -> Tower:
    """Read and validate a tower file; errors name the file and the field.

    With ``check_physics`` the tower is conditioned (:func:`parse_tower`); without, it is the
    observation as written, checked for structure only."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InvalidTower(f"cannot read {path}: {exc.strerror}" + _example_hint(path), field="file") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidTower(f"{path} is not valid JSON: {exc.msg} at line {exc.lineno}", field="file") from None
    try:
        return parse_tower(data, check_physics=check_physics, tolerances=tolerances)
    except InvalidInput as exc:  # name the file: with several towers, which one
        raise type(exc)(exc.message, field=exc.field, **{**exc.details, "file": str(path)}) from None


def _example_hint(path: Path) -> str:
    """For a missing file that is the name of a shipped example: how to get the examples."""
    from stackcause import examples

    if not path.exists() and path.name in examples.names():
        return " (an example of that name ships with stackcause: `stackcause examples --copy DIR` copies them)"
    return ""


def parse_tower(data: Any, *, field: str = "tower", check_physics: bool = True, tolerances: Any = None) -> Tower:
    """Validate a decoded tower object and build a :class:`Tower`.

    With ``check_physics`` the result is the conditioned tower
    (:func:`stackcause.conditioning.condition_observation` with ``tolerances``, a
    :class:`~stackcause.conditioning.Tolerances`); raises beyond the tolerances."""
    if not isinstance(data, dict):
        raise InvalidTower(f"must be an object with a 'blocks' list, got {_type_name(data)}", field=field)
    extra = sorted(set(data) - _TOWER_FIELDS)
    if extra:
        raise InvalidTower(f"unknown field {extra[0]!r} (allowed: blocks, name, description, table)",
                           field=f"{field}.{extra[0]}")
    if "blocks" not in data:
        raise InvalidTower("missing required field 'blocks'", field=f"{field}.blocks")
    blocks_data = data["blocks"]
    if not isinstance(blocks_data, list):
        raise InvalidTower(f"must be a list of blocks, got {_type_name(blocks_data)}", field=f"{field}.blocks")
    if not blocks_data:
        raise InvalidTower("a tower needs at least one block", field=f"{field}.blocks")
    if len(blocks_data) > MAX_BLOCKS:
        raise LimitExceeded(
            f"has {len(blocks_data)} blocks; the limit is {MAX_BLOCKS}", field=f"{field}.blocks", limit=MAX_BLOCKS
        )
    blocks = tuple(parse_block(b, field=f"{field}.blocks[{i}]") for i, b in enumerate(blocks_data))
    names = [b.name for b in blocks]
    for i, name in enumerate(names):
        if name in names[:i]:
            raise InvalidTower(f"duplicate block name {name!r}", field=f"{field}.blocks[{i}].name")
    table_friction, table_sigma = _table(data.get("table"), f"{field}.table")
    tower = Tower(blocks, table_friction, table_sigma)
    if check_physics:
        from .conditioning import condition_observation

        tower = condition_observation(tower, tolerances, field=f"{field}.blocks").tower
    return tower


def parse_block(data: Any, *, field: str = "block", require_position: bool = True) -> Block:
    if not isinstance(data, dict):
        raise InvalidTower(f"must be an object, got {_type_name(data)}", field=field)
    extra = sorted(set(data) - _BLOCK_FIELDS)
    if extra:
        raise InvalidTower(
            f"unknown field {extra[0]!r} (allowed: {', '.join(sorted(_BLOCK_FIELDS))})", field=f"{field}.{extra[0]}"
        )
    required = _BLOCK_REQUIRED if require_position else ("size", "mass")
    for key in required:
        if key not in data:
            raise InvalidTower(f"missing required field {key!r}", field=f"{field}.{key}")
    name = data.get("name", "block")
    if not isinstance(name, str) or not name or len(name) > 64:
        raise InvalidTower("must be a non-empty string of at most 64 characters", field=f"{field}.name")
    size = _vector(data["size"], 3, f"{field}.size")
    for k, v in enumerate(size):
        if v <= 0:
            raise InvalidTower(f"must be positive, got {v}", field=f"{field}.size[{k}]", limit="> 0")
        if v > MAX_EXTENT_M:
            raise InvalidTower(f"{v} m is over the limit" + plausibility.oversize_hint(v), field=f"{field}.size[{k}]",
                               limit=MAX_EXTENT_M)
    mass = _number(data["mass"], f"{field}.mass")
    if mass <= 0:
        raise InvalidTower(f"must be positive, got {mass}", field=f"{field}.mass", limit="> 0")
    if mass > MAX_MASS_KG:
        raise InvalidTower(f"{mass} kg is over the limit", field=f"{field}.mass", limit=MAX_MASS_KG)
    plausibility.check_size_and_mass(size, mass, field=field)
    position = _vector(data["position"], 3, f"{field}.position") if "position" in data else (0.0, 0.0, 0.0)
    for k, v in enumerate(position):
        if abs(v) > 100.0:
            raise InvalidTower(f"{v} m is outside the workspace", field=f"{field}.position[{k}]", limit=100.0)
    orientation: tuple[float, ...] = (0.0, 0.0, 0.0, 1.0)
    if "orientation" in data:
        q = np.array(_vector(data["orientation"], 4, f"{field}.orientation"))
        norm = float(np.linalg.norm(q))
        if not (0.99 <= norm <= 1.01):
            raise InvalidTower(f"must be a unit quaternion [x, y, z, w], norm is {norm:.4g}", field=f"{field}.orientation")
        q = q / norm
        tilt = math.degrees(float(geometry.tilt_from_vertical_rad(q)))
        if not require_position and tilt > FLAT_TOLERANCE_DEG:
            raise InvalidTower(
                f"the block must lie on one of its faces; it is tilted {tilt:.1f} degrees"
                + plausibility.quaternion_order_hint(q, FLAT_TOLERANCE_DEG),
                field=f"{field}.orientation",
                limit=FLAT_TOLERANCE_DEG,
            )
        orientation = tuple(float(v) for v in q)
    friction = DEFAULT_FRICTION
    if "friction" in data:
        friction = _number(data["friction"], f"{field}.friction")
        if not (0 <= friction <= MAX_FRICTION):
            raise InvalidTower(
                f"must be within [0, {MAX_FRICTION}], got {friction}", field=f"{field}.friction", limit=[0, MAX_FRICTION]
            )
    uncertainty = BlockUncertainty.from_dict(data.get("uncertainty"), f"{field}.uncertainty")
    return Block(name, size, mass, position, orientation, friction, uncertainty)  # type: ignore[arg-type]


def _table(data: Any, field: str) -> tuple[float | None, float]:
    """The tower file's ``table``: its ``friction`` and the log-normal ``friction_rel_sigma`` about it."""
    if data is None:
        return None, 0.0
    if not isinstance(data, dict):
        raise InvalidTower(f"must be an object with {', '.join(_TABLE_FIELDS)}, got {_type_name(data)}", field=field)
    unknown = sorted(set(data) - set(_TABLE_FIELDS))
    if unknown:
        raise InvalidTower(f"unknown field {unknown[0]!r} (allowed: {', '.join(_TABLE_FIELDS)})",
                           field=f"{field}.{unknown[0]}")
    if "friction" not in data:
        raise InvalidTower("missing required field 'friction'", field=f"{field}.friction")
    friction = _number(data["friction"], f"{field}.friction")
    if not (0 <= friction <= MAX_FRICTION):
        raise InvalidTower(f"must be within [0, {MAX_FRICTION}], got {friction}", field=f"{field}.friction",
                           limit=[0, MAX_FRICTION])
    sigma = _number(data.get("friction_rel_sigma", 0.0), f"{field}.friction_rel_sigma")
    if not (0 <= sigma <= 1):
        raise InvalidTower(f"must be within [0, 1], got {sigma}", field=f"{field}.friction_rel_sigma", limit=[0, 1])
    return friction, sigma


def _type_name(value: Any) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null"}.get(
        type(value), type(value).__name__
    )


def _number(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InvalidTower(f"must be a number, got {_type_name(value)}", field=field)
    value = float(value)
    if not math.isfinite(value):
        raise InvalidTower(f"must be finite, got {value}", field=field)
    return value


def _vector(value: Any, length: int, field: str) -> tuple[float, ...]:
    if not isinstance(value, list):
        raise InvalidTower(f"must be a list of {length} numbers, got {_type_name(value)}", field=field)
    if len(value) != length:
        raise InvalidTower(f"must have {length} numbers, got {len(value)}", field=field)
    return tuple(_number(v, f"{field}[{k}]") for k, v in enumerate(value))
