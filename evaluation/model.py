"""The evaluation's world and its episodes (pure, except :class:`World`, which runs an engine in this process).

An episode: a true initial tower (K..M blocks, mild offsets) and a sequence of
blocks to place, both drawn from counter-based streams keyed by the evaluation
seed and the episode index, so every strategy sees the same episodes. At each
step the robot observes the true tower with sensor noise (observed = true + Ws,
yaw kept, blocks laid flat and settled) and the commanded placement is executed
in the WORLD with the drawn actuation noise Wa: one rollout on the world backend.
Between steps the world's tower is handed on as the world left it (its final
poses through observation conditioning).
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import numpy as np

from stackcause import equilibrium, geometry
from stackcause.conditioning import MAX_POSITION_TOLERANCE_M, MAX_TILT_TOLERANCE_DEG, Tolerances, condition_observation
from stackcause.coordinator.requests import MAX_SEED
from stackcause.noise import ActuationNoise, SensorNoise, uniforms
from stackcause.physics import BlockBody, PhysicsBackend, RolloutParameters, Scene, SimSettings
from stackcause.tower import Block, Tower, parse_tower

STRATEGIES = ("centroid", "argmax", "centre", "com", "random")
GRID_STRATEGIES = ("centroid", "argmax")
STEP_STRIDE = 1000  # sample index of (episode e, step t) in the evaluation streams: e * STEP_STRIDE + t
FOOTPRINT_M = 0.05
CALIBRATION_BINS = 5

TOWER_STREAM = "evaluation/tower"
BLOCKS_STREAM = "evaluation/blocks"
SENSOR_STREAM = "evaluation/sensor"
ACTUATION_STREAM = "evaluation/actuation"
RANDOM_STREAM = "evaluation/random"
QUERY_STREAM = "evaluation/query"
PREDICT_TOWER_STREAM = "evaluation/predict-tower"
PREDICT_SENSOR_STREAM = "evaluation/predict-sensor"
PREDICT_QUERY_STREAM = "evaluation/predict-query"
PRIOR_TOWER_STREAM = "evaluation/prior-tower"
PRIOR_SENSOR_STREAM = "evaluation/prior-sensor"
WORLD_MASS_STREAM = "evaluation/world-mass"
WORLD_FRICTION_STREAM = "evaluation/world-friction"


@dataclass(frozen=True)
class EvalConfig:
    episodes: int = 10
    blocks: tuple[int, int] = (2, 4)  # initial tower sizes, inclusive
    place: int = 2  # blocks to place per episode
    sensor_sigma_m: float = 0.002
    actuation_sigma_m: float = 0.003
    model_backend: str = "mujoco"
    world_backend: str = "pybullet"
    strategies: tuple[str, ...] = STRATEGIES
    seed: int = 0
    grid: int = 5
    samples_per_candidate: int = 40
    threshold: float = 0.9
    offset_m: float = 0.006  # initial towers: each block's x, y offset from the one below, uniform in +-offset
    yaw_offset_rad: float = 0.05
    # near-limit initial towers: the drawn offsets are scaled so that the tower's static margin
    # (:func:`stackcause.equilibrium.static_margin`) is uniform in lo..hi metres; None: offsets as drawn
    margin_m: tuple[float, float] | None = None
    given_standing: bool = True  # the model's belief is conditioned on the observed tower standing
    # Stability prediction (the paper's accuracy figure): towers of ``blocks`` whose static margin is uniform in
    # predict_margin_m (below zero: they topple), observed with the sensor noise; the model's
    # P(stands | z0, do(NULL)) from ``predict_samples`` rollouts against what the world does.
    predict_towers: int = 0
    predict_margin_m: tuple[float, float] = (-0.006, 0.006)
    predict_samples: int = 100
    # beside the model's predictions: the Bayes limit, the static rule on the model's own belief and the
    # calibrated static rule (evaluation/bayes.py)
    predict_baselines: bool = True
    calibration_towers: int = 100  # the calibrated static rule is fitted on this many other towers
    # Mismatch between the model and the world (all off by default: the model knows everything but the noise)
    model_sensor_scale: float = 1.0  # the model is told sensor sigma x this (0.5, 2: mis-specified noise)
    perception_bias_m: float = 0.0  # block k of a tower is observed this much x k further along +x (a shear)
    world_mass_error: float = 0.0  # the world's masses: each block's x (1 + U(-e, e)), fixed per block name
    world_friction_error: float = 0.0  # likewise its frictions
    # The model's belief in stability predictions: its prior over the true tower ("flat", or "learned" from
    # prior_towers observed towers of the population, noise.TowerPrior.learn) and its physical uncertainty
    # (the stability request's "physical": mass_rel_sigma, friction_rel_sigma, com_sigma_m, ...)
    model_prior: str = "flat"
    prior_towers: int = 100
    model_physical: tuple[tuple[str, float], ...] = ()
    ensemble: tuple[str, ...] = ()  # predictions on each of these backends on the same samples (an ensemble)

    def __post_init__(self) -> None:
        if self.margin_m is not None:
            m_lo, m_hi = self.margin_m
            if not (0 < m_lo <= m_hi < FOOTPRINT_M / 2):
                raise ValueError(f"margin must be LO..HI metres with 0 < LO <= HI < {FOOTPRINT_M / 2:g}, "
                                 f"got {m_lo:g}..{m_hi:g}")
        p_lo, p_hi = self.predict_margin_m
        if not (-FOOTPRINT_M / 2 < p_lo <= p_hi < FOOTPRINT_M / 2):
            raise ValueError(f"prediction margin must be LO..HI metres with {-FOOTPRINT_M / 2:g} < LO <= HI < "
                             f"{FOOTPRINT_M / 2:g}, got {p_lo:g}..{p_hi:g}")
        if self.predict_towers < 0 or self.predict_samples < 1:
            raise ValueError("predict_towers must be at least 0 and predict_samples at least 1")
        lo, hi = self.blocks
        if not (1 <= lo <= hi):
            raise ValueError(f"blocks must be K..M with 1 <= K <= M, got {lo}..{hi}")
        if self.episodes < 0 or self.place < 1 or (self.episodes == 0 and self.predict_towers == 0):
            raise ValueError("place must be at least 1, episodes at least 1 (0 with predictions only)")
        if self.model_prior not in ("flat", "learned"):
            raise ValueError(f"model_prior must be flat or learned, got {self.model_prior!r}")
        if not (0 < self.model_sensor_scale <= 10):
            raise ValueError("model_sensor_scale must be in (0, 10]")
        if not (0 <= self.world_mass_error < 1 and 0 <= self.world_friction_error < 1):
            raise ValueError("world_mass_error and world_friction_error must be in [0, 1)")
        if len(self.ensemble) == 1:
            raise ValueError("an ensemble needs at least two backends")
        unknown = [s for s in self.strategies if s not in STRATEGIES]
        if unknown:
            raise ValueError(f"unknown strategy {unknown[0]!r} (known: {', '.join(STRATEGIES)})")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["blocks"] = list(self.blocks)
        d["strategies"] = list(self.strategies)
        d["margin_m"] = list(self.margin_m) if self.margin_m is not None else None
        d["predict_margin_m"] = list(self.predict_margin_m)
        d["model_physical"] = dict(self.model_physical)
        d["ensemble"] = list(self.ensemble)
        return d

    @property
    def model_sensor_sigma_m(self) -> float:
        """The sensor sigma the model is told (the true one unless mis-specified)."""
        return self.sensor_sigma_m * self.model_sensor_scale


# --- episodes (pure) ----------------------------------------------------------------


@dataclass(frozen=True)
class Episode:
    index: int
    initial: Tower  # the true initial tower as drawn (settled geometrically)
    blocks: tuple[Block, ...]  # the blocks to place, in order (positions unused)


def _u(cfg: EvalConfig, stream: str, index: int, width: int) -> np.ndarray:
    return uniforms(cfg.seed, stream, np.array([index]), width)[0]


def _cube(name: str, height: float, density_scale: float, friction: float = 0.5) -> dict[str, Any]:
    mass = 0.1 * (height / FOOTPRINT_M) * density_scale
    return {"name": name, "size": [FOOTPRINT_M, FOOTPRINT_M, height], "mass": mass, "friction": friction}


def draw_episode(cfg: EvalConfig, e: int) -> Episode:
    """The true initial tower and the blocks to place in episode e: a function of (seed, e) only.

    Each level's x, y offset from the one below is uniform in +-``offset_m``. With ``margin_m`` = (lo, hi)
    the tower is made near its static limit: a target margin is drawn uniformly in lo..hi and all the
    offsets are scaled by one factor s >= 0 (found by bisection) so that the tower's static margin is the
    target (towers of one block keep their margin, the half footprint).
    """
    initial = draw_tower(cfg, TOWER_STREAM, e, cfg.margin_m)
    w = _u(cfg, BLOCKS_STREAM, e, 2 * cfg.place)
    to_place = tuple(
        Block(**{"name": f"p{t}", "size_m": (FOOTPRINT_M, FOOTPRINT_M, 0.045 + 0.01 * w[2 * t]),
                 "mass_kg": _cube("x", 0.045 + 0.01 * w[2 * t], 0.8 + 0.4 * w[2 * t + 1])["mass"],
                 "position_m": (0.0, 0.0, 0.0)})
        for t in range(cfg.place)
    )
    return Episode(e, initial, to_place)


def draw_tower(cfg: EvalConfig, stream: str, index: int, margin_m: tuple[float, float] | None) -> Tower:
    """A tower of ``cfg.blocks`` blocks from ``stream`` at ``index``; see :func:`draw_episode`.

    ``margin_m`` may reach below zero (the prediction towers): a negative target margin makes a tower whose
    combined centre of mass is past an edge, one that topples.
    """
    lo, hi = cfg.blocks
    u = _u(cfg, stream, index, 2 + 5 * hi)  # u[1 + 5 * hi]: the target margin
    n = lo + min(hi - lo, int(u[0] * (hi - lo + 1)))
    specs, steps = [], np.zeros((n, 2))
    for k in range(n):
        a = u[1 + 5 * k: 6 + 5 * k]
        if k > 0:
            steps[k] = ((2 * a[0] - 1) * cfg.offset_m, (2 * a[1] - 1) * cfg.offset_m)
        yaw = (2 * a[2] - 1) * cfg.yaw_offset_rad
        b = _cube(f"b{k}", 0.045 + 0.01 * a[3], 0.8 + 0.4 * a[4])
        b["orientation"] = [float(v) for v in geometry.yaw_quat(np.array(yaw))]
        specs.append(b)

    def build(scale: float) -> Tower:
        xy = np.cumsum(steps * scale, axis=0)
        blocks = [{**b, "position": [float(xy[k, 0]), float(xy[k, 1]), 0.0]} for k, b in enumerate(specs)]
        sizes = np.array([b["size"] for b in blocks])
        poses = geometry.settle_heights(sizes, np.array([b["position"] + b["orientation"] for b in blocks]))
        for b, p in zip(blocks, poses):
            b["position"] = [float(v) for v in p[:3]]
        return parse_tower({"blocks": blocks})

    if margin_m is not None and n > 1 and np.any(steps):
        target = margin_m[0] + u[1 + 5 * hi] * (margin_m[1] - margin_m[0])
        return build(_scale_to_margin(build, target))
    return build(1.0)


def _scale_to_margin(build: Callable[[float], Tower], target: float, iterations: int = 40) -> float:
    """The offset scale s at which the built tower's static margin crosses ``target`` (bisection).

    The margin is continuous in s while every block rests on the one below, target-or-more at s = 0 (a
    straight column) and eventually negative (a block that misses the one below counts as -inf), so
    the bracket [0, S] (S doubled until the margin is below target) holds a crossing; the lower end is kept,
    so the returned tower's margin is at least the target up to the bisection's resolution.
    """
    def margin(s: float) -> float:
        tower = build(s)
        half = geometry.half_height(tower.sizes, tower.poses[:, 3:7])
        bottoms, tops = tower.poses[:, 2] - half, tower.poses[:, 2] + half
        if np.any(np.abs(bottoms[1:] - tops[:-1]) > 1e-9):
            return -np.inf  # offsets so large a block missed the one below: past every limit
        m = equilibrium.static_margin(tower)
        return -np.inf if m is None else float(m)

    lo, hi = 0.0, 1.0
    while margin(hi) >= target:
        lo, hi = hi, hi * 2
        if hi > 1e4:
            return lo
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if margin(mid) >= target else (lo, mid)
    return lo


def yaw_of(q: np.ndarray) -> np.ndarray:
    """Yaw about world z of (nearly flat) orientations: the direction of the block's x axis."""
    r = geometry.quat_to_matrix(q)
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


def observe(cfg: EvalConfig, true_tower: Tower, e: int, t: int, stream: str = SENSOR_STREAM) -> Tower:
    """The robot's observation z = true + Ws in x, y (yaw observed exactly), blocks laid flat and settled.

    The draw is keyed by (seed, episode, step), so every strategy sees the same sensor noise.
    """
    n = true_tower.n_blocks
    ws = SensorNoise.isotropic(cfg.sensor_sigma_m).draw(cfg.seed, stream, np.array([e * STEP_STRIDE + t]), n)[0]
    poses = true_tower.poses.copy()
    yaw = yaw_of(poses[:, 3:7])
    poses[:, 0:2] += ws[:, 0:2]
    poses[:, 0] += cfg.perception_bias_m * np.arange(n)  # biased perception: a shear growing with the level
    poses[:, 3:7] = geometry.yaw_quat(yaw + ws[:, 2])
    poses = geometry.settle_heights(true_tower.sizes, poses)
    return parse_tower({"blocks": [b.with_pose(p).to_dict() for b, p in zip(true_tower.blocks, poses)]})


def actuation_draw(cfg: EvalConfig, e: int, t: int) -> np.ndarray:
    """Wa of step t of episode e: (dx, dy, dyaw), the same for every strategy."""
    return ActuationNoise.isotropic(cfg.actuation_sigma_m).draw(
        cfg.seed, ACTUATION_STREAM, np.array([e * STEP_STRIDE + t]), 1)[0, 0]


def query_seed(cfg: EvalConfig, e: int, t: int) -> int:
    """The model query's seed at (episode, step): shared by every strategy."""
    return int(_u(cfg, QUERY_STREAM, e * STEP_STRIDE + t, 1)[0] * (MAX_SEED - 1))


def executed_poses(true_tower: Tower, block: Block, xy: np.ndarray, q: np.ndarray,
                   wa: np.ndarray) -> tuple[np.ndarray, bool]:
    """Initial world state: the true tower and the block at commanded (xy, q) + Wa, resting on what it overlaps.

    Returns the (n + 1, 7) poses and whether the block lands on the tower (False: it missed, onto the table).
    """
    pose = np.zeros(7)
    pose[0:2] = np.asarray(xy, dtype=float) + wa[0:2]
    pose[3:7] = geometry.apply_yaw(np.asarray(q, dtype=float), np.array(wa[2]))
    size = np.array(block.size_m)
    axes = geometry.footprint_axes(size, pose[3:7])
    base = true_tower.poses
    tops = base[:, 2] + geometry.half_height(true_tower.sizes, base[:, 3:7])
    t_axes = geometry.footprint_axes(true_tower.sizes, base[:, 3:7])
    floor, on_tower = 0.0, False
    for j in range(true_tower.n_blocks):
        if geometry.footprint_overlap_depth(pose[:2], axes, base[j, :2], t_axes[j]) > geometry.OVERLAP_EPS_M:
            floor, on_tower = max(floor, float(tops[j])), True
    pose[2] = floor + float(geometry.half_height(size, pose[3:7]))
    return np.vstack([base, pose[None]]), on_tower


@dataclass
class World:
    """The world: one in-process backend, every rollout it ran counted."""

    backend: PhysicsBackend
    settings: SimSettings = field(default_factory=lambda: SimSettings(record_final_poses=True))
    rollouts: int = 0
    # the world's physics off the catalogue's: each block's mass and friction x (1 + U(-e, e)), a factor fixed
    # per block name and seed (the same block is as heavy at every step); the model is not told
    mass_error: float = 0.0
    friction_error: float = 0.0
    seed: int = 0

    @classmethod
    def for_config(cls, backend: PhysicsBackend, cfg: EvalConfig) -> "World":
        """The world of an evaluation: ``backend`` with the configuration's mass and friction errors."""
        return cls(backend, mass_error=cfg.world_mass_error, friction_error=cfg.world_friction_error, seed=cfg.seed)

    @property
    def name(self) -> str:
        return self.backend.name

    def factor(self, stream: str, name: str, error: float) -> float:
        key = int.from_bytes(hashlib.blake2b(name.encode(), digest_size=4).digest(), "little")
        return 1.0 + error * (2.0 * float(uniforms(self.seed, stream, np.array([key]), 1)[0, 0]) - 1.0)

    def parameters(self, bodies: tuple[BlockBody, ...]) -> RolloutParameters | None:
        """The world's own masses and frictions of ``bodies`` (None when it follows the catalogue)."""
        if not (self.mass_error or self.friction_error):
            return None
        mass = np.array([[b.mass_kg * self.factor(WORLD_MASS_STREAM, b.name, self.mass_error) for b in bodies]])
        friction = np.array([[b.friction * self.factor(WORLD_FRICTION_STREAM, b.name, self.friction_error)
                              for b in bodies]])
        return RolloutParameters(mass_kg=mass, friction=friction)

    def run(self, tower: Tower, poses: np.ndarray, extra: Block | None = None) -> tuple[bool, np.ndarray, float]:
        bodies = tower.scene.bodies + ((BlockBody(extra.name, extra.size_m, extra.mass_kg, extra.friction),) if extra else ())
        params = self.parameters(bodies)
        args = () if params is None else (params,)
        out = self.backend.simulate(Scene(bodies), np.asarray(poses, dtype=float)[None], self.settings, *args)
        self.rollouts += 1
        assert out.final_poses is not None
        return bool(out.fell[0]), out.final_poses[0], float(out.max_displacement_m[0])


# A world's standing tower is real: every block within the fall thresholds, however far it moved.
WORLD_HAND_ON = Tolerances(tilt_deg=MAX_TILT_TOLERANCE_DEG, position_m=MAX_POSITION_TOLERANCE_M)


def handed_on(tower: Tower) -> Tower:
    """The world's tower as the robot will observe it next: the final poses of a world rollout through
    observation conditioning (:func:`stackcause.conditioning.condition_observation`), like every
    observed tower: the contact solver's residue (micro-tilts, micron interpenetrations) laid flat and
    re-seated, x, y and yaw kept."""
    return condition_observation(tower, WORLD_HAND_ON).tower


def settle_in_world(world: World, episode: Episode) -> Tower | None:
    """The drawn initial tower after one world rollout (where its blocks came to rest); None if it fell."""
    fell, final, _ = world.run(episode.initial, episode.initial.poses)
    return None if fell else handed_on(episode.initial.with_poses(final))
