"""The episode format of an explanation: what the robot observed, did and saw happen (docs/explain.md).

An episode holds the observed tower z0, the noise models, the placed block, the
commanded placement, the outcome and optional evidence (a logged release pose,
observed final poses). :func:`parse_episode` validates one with errors that name
the field; :func:`load_episode` reads a file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from stackcause import geometry
from stackcause.jsonfile import read_json
from stackcause.conditioning import ConditionedTower
from stackcause.errors import InvalidInput, LimitExceeded
from stackcause.noise import ActuationNoise, SensorNoise
from stackcause.tower import Block, Tower, parse_block

from .requests import Limits, check_fields, float_field, observation_field

OUTCOMES = ("fell", "stood")
_EPISODE_FIELDS = {"v", "name", "description", "tower", "sensor_noise", "actuation_noise", "block", "action", "outcome", "evidence",
                   "conditioning"}


@dataclass(frozen=True)
class ReleaseEvidence:
    """The logged release pose and how exact the log is (0 = exact)."""

    x_m: float
    y_m: float
    yaw_rad: float
    sigma_m: float = 0.0
    sigma_yaw_rad: float = 0.0


@dataclass(frozen=True)
class FinalPoseEvidence:
    """Observed final positions of named blocks (the placed one included), within ``tolerance_m``."""

    positions: tuple[tuple[int, tuple[float, float, float]], ...]  # (block index in the world, xyz)
    tolerance_m: float


@dataclass(frozen=True)
class Episode:
    tower: Tower  # Z0, the observed tower
    sensor_noise: SensorNoise
    actuation_noise: ActuationNoise
    block: Block  # the placed block (its position is unused)
    action: tuple[float, float, float]  # commanded x, y (m), yaw (rad)
    outcome: str  # "fell" or "stood"
    release: ReleaseEvidence | None = None
    final_poses: FinalPoseEvidence | None = None
    name: str = ""
    observation: ConditionedTower | None = None  # what conditioning changed to get ``tower``

    @property
    def fell(self) -> bool:
        return self.outcome == "fell"


def parse_episode(data: Any, limits: Limits, where: str = "episode") -> Episode:
    """Validate an episode object; every error names its field (``episode.action.x``)."""

    def named(exc: InvalidInput) -> InvalidInput:
        if exc.field and not exc.field.startswith(where + "."):
            exc.field = f"{where}.{exc.field}"
        return exc

    if not isinstance(data, dict):
        raise InvalidInput("must be an episode object", field=where)
    try:
        data = check_fields(data, _EPISODE_FIELDS, {"tower", "block", "action", "outcome"}, where)
        observation = observation_field(data, limits, allow_physical=True)  # physical explanation variables
        tower = observation.tower
        if tower.n_blocks + 1 > limits.max_blocks:
            raise LimitExceeded(f"with the placed block the world has {tower.n_blocks + 1} blocks; the limit is "
                                f"{limits.max_blocks}", field="tower.blocks", limit=limits.max_blocks)
        sensor = SensorNoise.from_dict(data.get("sensor_noise"), "sensor_noise")
        actuation = ActuationNoise.from_dict(data.get("actuation_noise"), "actuation_noise")
        block_data = data["block"]
        if isinstance(block_data, dict) and "position" in block_data:
            raise InvalidInput("the placed block's pose is the action; give size, mass, friction only", field="block.position")
        block = parse_block(block_data, field="block", require_position=False)
        if block.name in {b.name for b in tower.blocks}:
            raise InvalidInput(f"the placed block is named {block.name!r} like a tower block; names must differ",
                               field="block.name")
        action = _planar_pose(data["action"], "action")
        outcome = data["outcome"]
        if outcome not in OUTCOMES:
            raise InvalidInput(f"must be one of {', '.join(OUTCOMES)}, got {outcome!r}", field="outcome")
        release, final = None, None
        evidence = data.get("evidence")
        if evidence is not None:
            check_fields(evidence, {"release_pose", "final_poses"}, set(), "evidence")
            if evidence.get("release_pose") is not None:
                release = _release(evidence["release_pose"], "evidence.release_pose")
            if evidence.get("final_poses") is not None:
                names = [b.name for b in tower.blocks] + [block.name]
                final = _final_poses(evidence["final_poses"], names, "evidence.final_poses")
        name = data.get("name", "")
        if not isinstance(name, str):
            raise InvalidInput("must be a string", field="name")
    except InvalidInput as exc:
        raise named(exc) from None
    episode = Episode(tower, sensor, actuation, block, action, outcome, release, final, name, observation)
    _check_command_on_tower(episode, where)
    return episode


def _planar_pose(value: Any, where: str) -> tuple[float, float, float]:
    if not isinstance(value, dict):
        raise InvalidInput("must be an object with x, y (metres) and optional yaw (radians)", field=where)
    check_fields(value, {"x", "y", "yaw"}, {"x", "y"}, where)
    x = _number(value, "x", where, -100.0, 100.0)
    y = _number(value, "y", where, -100.0, 100.0)
    yaw = _number(value, "yaw", where, -2 * math.pi, 2 * math.pi, default=0.0)
    return (x, y, yaw)


def _number(data: dict, name: str, where: str, lo: float, hi: float, default: float | None = None) -> float:
    if name not in data and default is not None:
        return default
    try:
        return float_field(data, name, default if default is not None else 0.0, lo, hi)
    except InvalidInput as exc:
        exc.field = f"{where}.{name}"
        raise


def _release(value: Any, where: str) -> ReleaseEvidence:
    if not isinstance(value, dict):
        raise InvalidInput("must be an object with x, y, yaw and optional sigma_m, sigma_yaw_rad", field=where)
    check_fields(value, {"x", "y", "yaw", "sigma_m", "sigma_yaw_rad"}, {"x", "y"}, where)
    return ReleaseEvidence(
        _number(value, "x", where, -100.0, 100.0),
        _number(value, "y", where, -100.0, 100.0),
        _number(value, "yaw", where, -2 * math.pi, 2 * math.pi, default=0.0),
        _number(value, "sigma_m", where, 0.0, 0.1, default=0.0),
        _number(value, "sigma_yaw_rad", where, 0.0, math.pi, default=0.0),
    )


def _final_poses(value: Any, names: list[str], where: str) -> FinalPoseEvidence:
    if not isinstance(value, dict):
        raise InvalidInput("must be an object with 'blocks' (name -> [x, y, z]) and 'tolerance_m'", field=where)
    check_fields(value, {"blocks", "tolerance_m"}, {"blocks"}, where)
    tol = _number(value, "tolerance_m", where, 1e-4, 1.0, default=0.01)
    blocks = value["blocks"]
    if not isinstance(blocks, dict) or not blocks:
        raise InvalidInput("must map block names to observed final positions [x, y, z]", field=f"{where}.blocks")
    out = []
    for name, pos in blocks.items():
        if name not in names:
            raise InvalidInput(f"no block named {name!r} (blocks: {', '.join(names)})", field=f"{where}.blocks.{name}")
        if (not isinstance(pos, list) or len(pos) != 3
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in pos)):
            raise InvalidInput("must be a list of 3 finite numbers [x, y, z]", field=f"{where}.blocks.{name}")
        out.append((names.index(name), (float(pos[0]), float(pos[1]), float(pos[2]))))
    return FinalPoseEvidence(tuple(sorted(out)), tol)


def _check_command_on_tower(ep: Episode, where: str) -> None:
    tower = ep.tower
    axes = geometry.footprint_axes(tower.sizes, tower.poses[:, 3:7])
    corners = geometry.footprint_corners(tower.poses[:, :2], axes)
    hull = geometry.convex_hull(corners.reshape(-1, 2))
    reach = max(ep.block.size_m)
    if geometry.signed_distance_inside(np.array(ep.action[:2]), hull) < -reach:
        raise InvalidInput(
            f"the commanded placement ({ep.action[0]:.3f}, {ep.action[1]:.3f}) is more than a block's size "
            f"({reach:.3f} m) from the tower's footprint", field=f"{where}.action")


def load_episode(path: Any, limits: Limits | None = None) -> dict[str, Any]:
    """Read an episode file and validate it (errors name the file and the field); returns the decoded object."""
    data = read_json(path, field="file", error=InvalidInput)
    parse_episode(data, limits or Limits())
    return data
