"""The sequence query's model: the request, the candidate poses of a step, and the worlds a step is rolled out in.

The causal model is the placement query's (docs/placement.md) applied step after step:

- the hidden true tower S0 ~ p(S0 | z0) (stream ``sensor``, as every query), conditioned on the observed tower
  standing unless ``given_standing`` is false;
- step d (0-based) commands a pose *relative to the support block as the robot sees it*: at step 0 the
  observed tower z0 (so the first step is an absolute pose the robot can execute now), at a later step the
  support's outcome pose in that sample re-observed with the sensor noise (stream ``sequence-sensor-<d>``);
- the executed placement is the command plus the actuation noise (stream ``sequence-actuation-<d>``);
- the block is released resting on whatever its footprint overlaps, and the physics engine decides whether
  the tower stands; a step's outcome pose (the engine's final poses) is the next step's world.

Every draw is a counter-based function of (seed, stream, sample index), and the streams are keyed by the step,
not by the candidate or by the steps before it: sample k of every candidate sequence sees the same belief
sample and the same noise at each step (common random numbers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stackcause import defaults, geometry
from stackcause.conditioning import ConditionedTower
from stackcause.errors import InvalidInput, LimitExceeded
from stackcause.noise import ActuationNoise, SensorNoise, perturb_poses
from stackcause.physics import BlockBody, Scene, SimSettings
from stackcause.tower import Block, Tower, parse_block

from ..requests import (
    MAX_SEED,
    Limits,
    backend_field,
    bool_field,
    check_fields,
    float_field,
    int_field,
    observation_field,
    settings_field,
)

MAX_SEQUENCE_BLOCKS = 8
MAX_HORIZON = 8
MAX_BEAM = 16
MAX_SEQUENCE_GRID = 7
MAX_YAWS = 4
DEFAULT_SEQUENCE_GRID = 3
DEFAULT_BEAM = 4
DEFAULT_SEQUENCE_SAMPLES = 64
DEFAULT_BUDGET = 4000
MAX_TIME_LIMIT_S = 600.0  # the farm's default query timeout (coordinator/dispatch.py)
FIRST_LOOK = 4  # samples per candidate in the first elimination round
ORDERS = ("fixed", "free")
OBJECTIVES = ("complete", "height", "target")
FIT_TOLERANCE_M = 1e-9
TARGET_TOLERANCE_M = 1e-3  # a tower reaches the target height if its top is within 1 mm of it


def actuation_stream(depth: int) -> str:
    return f"sequence-actuation-{depth}"


def reobservation_stream(depth: int) -> str:
    return f"sequence-sensor-{depth}"


@dataclass(frozen=True)
class SequenceRequest:
    tower: Tower
    blocks: tuple[Block, ...]
    order: str = "fixed"
    horizon: int = MAX_HORIZON
    objective: str = "complete"
    target_height: float | None = None
    step_threshold: float = 0.0
    budget: int = DEFAULT_BUDGET
    samples: int = DEFAULT_SEQUENCE_SAMPLES
    beam: int = DEFAULT_BEAM
    grid: int = DEFAULT_SEQUENCE_GRID
    yaws: tuple[float, ...] = (0.0,)
    seed: int = 0
    sensor_noise: SensorNoise = field(default_factory=SensorNoise)
    actuation_noise: ActuationNoise = field(default_factory=ActuationNoise)
    backend: str | None = None
    settings: SimSettings = field(default_factory=SimSettings)
    given_standing: bool = True
    observation: ConditionedTower | None = None
    physics_only: bool = False
    time_limit_s: float | None = None  # stop then with the best plan so far (wall clock: not reproducible)

    @property
    def steps(self) -> int:
        """Steps planned: the horizon, or fewer blocks."""
        return min(self.horizon, len(self.blocks))


SEQUENCE_FIELDS = {
    "v", "tower", "blocks", "order", "horizon", "objective", "target_height", "step_threshold", "budget", "samples",
    "beam", "grid", "yaws", "seed", "sensor_noise", "actuation_noise", "backend", "settings", "given_standing",
    "conditioning", "physics_only", "time_limit_s",
}


def parse_sequence(data: Any, limits: Limits) -> SequenceRequest:
    """Validate a sequence request; errors name the field and the limit."""
    data = check_fields(data, SEQUENCE_FIELDS, {"tower", "blocks"})
    observation = observation_field(data, limits)
    tower = observation.tower
    raw_blocks = data.get("blocks")
    if not isinstance(raw_blocks, list) or not raw_blocks:
        raise InvalidInput("must be a non-empty list of blocks to place (size, mass, friction)", field="blocks", limit=1)
    if len(raw_blocks) > MAX_SEQUENCE_BLOCKS:
        raise LimitExceeded(f"{len(raw_blocks)} blocks to place is over the limit of {MAX_SEQUENCE_BLOCKS}",
                            field="blocks", limit=MAX_SEQUENCE_BLOCKS)
    blocks = []
    taken = {b.name for b in tower.blocks}
    for k, raw in enumerate(raw_blocks):
        block = parse_block(raw, field=f"blocks[{k}]", require_position=False)
        name = raw.get("name") if isinstance(raw, dict) and "name" in raw else f"placed{k + 1}"
        block = Block(name, block.size_m, block.mass_kg, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), block.friction)
        if block.name in taken:
            raise InvalidInput(f"the name {block.name!r} is already a block of the tower or of this list",
                               field=f"blocks[{k}].name")
        taken.add(block.name)
        blocks.append(block)
    if tower.n_blocks + len(blocks) > limits.max_blocks:
        raise LimitExceeded(f"the tower and the blocks to place make {tower.n_blocks + len(blocks)} blocks; the "
                            f"configured limit is {limits.max_blocks}", field="blocks", limit=limits.max_blocks)
    order = data.get("order", "fixed")
    if order not in ORDERS:
        raise InvalidInput(f"must be one of {', '.join(ORDERS)}, got {order!r}", field="order")
    horizon = int_field(data, "horizon", min(MAX_HORIZON, len(blocks)), 1, MAX_HORIZON, limit_name="MAX_HORIZON")
    target = data.get("target_height")
    objective = data.get("objective", "target" if target is not None else "complete")
    if objective not in OBJECTIVES:
        raise InvalidInput(f"must be one of {', '.join(OBJECTIVES)}, got {objective!r}", field="objective")
    if objective == "target":
        if target is None:
            raise InvalidInput("the objective 'target' needs target_height (metres above the table)",
                               field="target_height")
        target = float_field(data, "target_height", 0.0, 0.0, 100.0)
        reachable = tower.top_z() + sum(sorted((b.size_m[2] for b in blocks), reverse=True)[:min(horizon, len(blocks))])
        if target > reachable + TARGET_TOLERANCE_M:
            raise InvalidInput(f"{target:.3f} m cannot be reached: the tower's top ({tower.top_z():.3f} m) and the "
                               f"tallest {min(horizon, len(blocks))} blocks make at most {reachable:.3f} m",
                               field="target_height", limit=reachable)
    elif target is not None:
        raise InvalidInput(f"target_height is only used with the objective 'target', not {objective!r}",
                           field="target_height")
    yaws_data = data.get("yaws", [0.0])
    if not isinstance(yaws_data, list) or not yaws_data:
        raise InvalidInput("must be a non-empty list of yaw angles in radians", field="yaws")
    if len(yaws_data) > MAX_YAWS:
        raise LimitExceeded(f"{len(yaws_data)} candidate yaws is over the limit of {MAX_YAWS}", field="yaws",
                            limit=MAX_YAWS)
    yaws = []
    for k, y in enumerate(yaws_data):
        if isinstance(y, bool) or not isinstance(y, (int, float)) or not math.isfinite(y) or abs(y) > 2 * math.pi:
            raise InvalidInput("must be a finite angle in radians within [-2pi, 2pi]", field=f"yaws[{k}]",
                               limit=2 * math.pi)
        yaws.append(float(y))
    if len(set(yaws)) != len(yaws):
        raise InvalidInput("candidate yaws must be distinct", field="yaws")
    samples = int_field(data, "samples", DEFAULT_SEQUENCE_SAMPLES, FIRST_LOOK, limits.max_samples_per_candidate,
                        limit_name="max_samples_per_candidate")
    request = SequenceRequest(
        tower=tower,
        blocks=tuple(blocks),
        order=order,
        horizon=horizon,
        objective=objective,
        target_height=target,
        step_threshold=float_field(data, "step_threshold", 0.0, 0.0, 1.0),
        budget=int_field(data, "budget", min(DEFAULT_BUDGET, limits.max_query_rollouts), 1, limits.max_query_rollouts,
                         limit_name="max_query_rollouts"),
        samples=samples,
        beam=int_field(data, "beam", DEFAULT_BEAM, 1, MAX_BEAM, limit_name="MAX_BEAM"),
        grid=int_field(data, "grid", DEFAULT_SEQUENCE_GRID, 1, min(MAX_SEQUENCE_GRID, limits.max_grid),
                       limit_name="max_grid"),
        yaws=tuple(yaws),
        seed=int_field(data, "seed", defaults.SEED, 0, MAX_SEED),
        sensor_noise=SensorNoise.from_dict(data.get("sensor_noise"), "sensor_noise"),
        actuation_noise=ActuationNoise.from_dict(data.get("actuation_noise"), "actuation_noise"),
        backend=backend_field(data),
        settings=settings_field(data),
        given_standing=bool_field(data, "given_standing", defaults.GIVEN_STANDING),
        observation=observation,
        physics_only=bool_field(data, "physics_only", False),
        time_limit_s=time_limit_field(data),
    )
    check_resting(request)
    first = first_round_rollouts(request)
    if request.budget < first:
        raise InvalidInput(f"a budget of {request.budget} rollouts cannot pay for the first look at every first step "
                           f"({first} rollouts: {first // FIRST_LOOK} candidates x {FIRST_LOOK} samples)",
                           field="budget", limit=first)
    return request


def time_limit_field(data: dict[str, Any]) -> float | None:
    """``time_limit_s``: absent or null (the budget alone bounds the search), else seconds in (0, 600]."""
    if data.get("time_limit_s") is None:
        return None
    value = data["time_limit_s"]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise InvalidInput("must be a positive number of seconds (or null)", field="time_limit_s",
                           limit=MAX_TIME_LIMIT_S)
    if value > MAX_TIME_LIMIT_S:
        raise LimitExceeded(f"{value:g} s is over the limit of {MAX_TIME_LIMIT_S:g} s", field="time_limit_s",
                            limit=MAX_TIME_LIMIT_S)
    return float(value)


# --- geometry of a step ---------------------------------------------------------------


def tower_support(tower: Tower) -> int:
    """The block the first step is placed on: the highest top (among equal tops, within 0.1 mm, the last listed)."""
    tops = tower.poses[:, 2] + geometry.half_height(tower.sizes, tower.poses[:, 3:7])
    best = float(np.max(tops))
    return max(i for i in range(tower.n_blocks) if tops[i] >= best - 1e-4)


def face_half_extents(size: np.ndarray, q: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
    """The top face of a block at orientation q: half extents along its axes and the unit axes in xy."""
    axes = geometry.footprint_axes(np.asarray(size, dtype=float), np.asarray(q, dtype=float))
    hu, hv = float(np.linalg.norm(axes[0])), float(np.linalg.norm(axes[1]))
    return hu, hv, axes[0] / hu, axes[1] / hv


def fits(block: Block, hu: float, hv: float, yaw_rel: float) -> bool:
    """The block's footprint at ``yaw_rel`` in the support's frame stays within the support's top face."""
    a, b = block.size_m[0] / 2, block.size_m[1] / 2
    c, s = abs(math.cos(yaw_rel)), abs(math.sin(yaw_rel))
    return c * a + s * b <= hu + FIT_TOLERANCE_M and s * a + c * b <= hv + FIT_TOLERANCE_M


@dataclass(frozen=True)
class Candidate:
    """A commanded pose of a block relative to its support: offsets (u, v) along the support's face axes, yaw."""

    u: float
    v: float
    yaw_rel: float


def candidates_for(block: Block, hu: float, hv: float, grid: int, yaws: tuple[float, ...]) -> list[Candidate]:
    """The grid's cell centres over the support's top face, for each candidate yaw at which the block fits."""
    steps = -1.0 + (2.0 * np.arange(grid) + 1.0) / grid
    out = []
    for yaw in yaws:
        if not fits(block, hu, hv, yaw):
            continue
        out.extend(Candidate(float(steps[i] * hu), float(steps[j] * hv), yaw) for j in range(grid) for i in range(grid))
    return out


def block_yaw_size(block: Block) -> np.ndarray:
    return np.array(block.size_m, dtype=float)


def check_resting(req: SequenceRequest) -> None:
    """Every block must be able to rest on something: in a fixed order on the block before it (the first on the
    tower's top), in a free order on the tower's top or on another block of the list."""
    tower = req.tower
    s = tower_support(tower)
    top = face_half_extents(tower.sizes[s], tower.poses[s, 3:7])[:2]
    faces = [top] + [face_half_extents(np.array(b.size_m), np.array([0.0, 0.0, 0.0, 1.0]))[:2] for b in req.blocks]
    names = [tower.blocks[s].name] + [b.name for b in req.blocks]

    def can_rest(b: Block, face: tuple[float, float]) -> bool:
        return any(fits(b, face[0], face[1], y) for y in req.yaws)

    if req.order == "free" and not any(can_rest(b, faces[0]) for b in req.blocks):
        raise InvalidInput(f"no block to place fits the top face of {names[0]!r} ({2 * top[0] * 100:.1f} x "
                           f"{2 * top[1] * 100:.1f} cm), so no sequence can start", field="blocks",
                           limit=[2 * top[0], 2 * top[1]])
    for k, block in enumerate(req.blocks):
        if req.order == "fixed":
            if k >= req.steps:
                break
            face = faces[k]
            if not can_rest(block, face):
                raise InvalidInput(
                    f"{block.name!r} ({block.size_m[0] * 100:.1f} x {block.size_m[1] * 100:.1f} cm) does not fit the "
                    f"top face of {names[k]!r} ({2 * face[0] * 100:.1f} x {2 * face[1] * 100:.1f} cm), the block it "
                    "would rest on in this fixed order, at any candidate yaw", field=f"blocks[{k}].size",
                    limit=[2 * face[0], 2 * face[1]])
        else:
            supports = [faces[0]] + [f for j, f in enumerate(faces[1:]) if j != k]
            if not any(can_rest(block, f) for f in supports):
                widest = max(supports, key=lambda f: f[0] * f[1])
                raise InvalidInput(
                    f"{block.name!r} ({block.size_m[0] * 100:.1f} x {block.size_m[1] * 100:.1f} cm) fits the top face "
                    "of no block it could rest on (the tower's top or another block to place) at any candidate yaw",
                    field=f"blocks[{k}].size", limit=[2 * widest[0], 2 * widest[1]])


def can_stack(blocks: list[Block], hu: float, hv: float, yaws: tuple[float, ...]) -> bool:
    """Whether ``blocks`` can all be stacked, one on the other, on a face of half extents (hu, hv).

    A block fits on another only if its footprint is no larger along both face axes, so any stack that fits has
    non-increasing footprint areas: the blocks sorted by area (largest first) is the only order to check (blocks
    of equal area can only stand on each other if they are congruent, when their order does not matter)."""
    face = (hu, hv)
    for b in sorted(blocks, key=lambda b: -b.size_m[0] * b.size_m[1]):
        if not any(fits(b, face[0], face[1], y) for y in yaws):
            return False
        face = (b.size_m[0] / 2, b.size_m[1] / 2)
    return True


def first_round_rollouts(req: SequenceRequest) -> int:
    """Rollouts of the first elimination round of the first step: the least budget that buys any answer."""
    tower = req.tower
    s = tower_support(tower)
    hu, hv = face_half_extents(tower.sizes[s], tower.poses[s, 3:7])[:2]
    blocks = req.blocks if req.order == "free" else req.blocks[:1]
    n = sum(len(candidates_for(b, hu, hv, req.grid, req.yaws)) for b in blocks)
    return n * min(FIRST_LOOK, req.samples)


# --- worlds ---------------------------------------------------------------------------


def commanded(support_pose: np.ndarray, support_size: np.ndarray, cand: Candidate) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) and yaw of a candidate relative to support poses ``(R, 7)`` (vectorised over R)."""
    axes = geometry.footprint_axes(support_size[None], support_pose[:, 3:7])  # (R, 2, 2)
    u_hat = axes[:, 0] / np.linalg.norm(axes[:, 0], axis=1, keepdims=True)
    v_hat = axes[:, 1] / np.linalg.norm(axes[:, 1], axis=1, keepdims=True)
    xy = support_pose[:, :2] + cand.u * u_hat + cand.v * v_hat
    yaw = np.arctan2(u_hat[:, 1], u_hat[:, 0]) + cand.yaw_rel
    return xy, yaw


def drop_block(world: np.ndarray, sizes: np.ndarray, size: np.ndarray, xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World poses ``(R, n, 7)`` plus a block of ``size`` released at (xy, yaw), resting on the highest top its
    footprint overlaps (or the table): ``(R, n + 1, 7)``."""
    r = world.shape[0]
    new = np.zeros((r, 1, 7))
    new[:, 0, :2] = xy
    new[:, 0, 3:7] = geometry.yaw_quat(yaw)
    axes = geometry.footprint_axes(size[None], new[:, 0, 3:7])
    q = world[..., 3:7]
    tops = world[..., 2] + geometry.half_height(sizes[None], q)
    w_axes = geometry.footprint_axes(sizes[None], q)
    floor = np.zeros(r)
    for j in range(world.shape[1]):
        depth = geometry.footprint_overlap_depth(new[:, 0, :2], axes, world[:, j, :2], w_axes[:, j])
        floor = np.where(depth > geometry.OVERLAP_EPS_M, np.maximum(floor, tops[:, j]), floor)
    new[:, 0, 2] = floor + geometry.half_height(size[None], new[:, 0, 3:7])
    return np.concatenate([world, new], axis=1)


def step_initial_poses(req: SequenceRequest, depth: int, world: np.ndarray, sizes: np.ndarray, support: int,
                       block: Block, cand: Candidate, idx: np.ndarray) -> np.ndarray:
    """Initial states of step ``depth`` on samples ``idx``: the sample's world, the block commanded relative to
    the support as seen (z0 at step 0, the re-observed outcome later) and executed with the actuation noise."""
    if depth == 0:
        seen = np.broadcast_to(req.tower.poses[support], (len(idx), 7)).copy()
    else:
        seen = world[:, support, :]
        if not req.sensor_noise.is_zero:
            seen = perturb_poses(seen[:, None, :], req.sensor_noise.draw(req.seed, reobservation_stream(depth), idx, 1))[:, 0]
    xy, yaw = commanded(seen, sizes[support], cand)
    if not req.actuation_noise.is_zero:
        wa = req.actuation_noise.draw(req.seed, actuation_stream(depth), idx, 1)[:, 0, :]
        xy = xy + wa[:, :2]
        yaw = yaw + wa[:, 2]
    return drop_block(world, sizes, block_yaw_size(block), xy, yaw)


def scene_for(tower: Tower, blocks: list[Block]) -> Scene:
    return Scene(tower.scene.bodies + tuple(BlockBody(b.name, b.size_m, b.mass_kg, b.friction) for b in blocks))


def tops_of(poses: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """The highest top of each world ``(R, n, 7)``."""
    return np.max(poses[..., 2] + geometry.half_height(sizes[None], poses[..., 3:7]), axis=-1)
