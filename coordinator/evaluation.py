"""Evaluation against a "reality": the sequential stacking task, prediction accuracy and task success.

An episode: a true initial tower (K..M blocks, mild offsets) and a sequence of
blocks to place, both drawn from counter-based streams keyed by the evaluation
seed and the episode index, so every strategy sees the same episodes. At each
step the robot observes the true tower with sensor noise (observed = true + Ws,
yaw kept, blocks laid flat and settled), asks the MODEL for a placement and for
P(stands) of it (a placement query through the farm, model backend), and
executes it in the WORLD: the true tower, the commanded placement plus the
drawn actuation noise Wa, one rollout on the world backend, in this process.
The episode fails when the world's rollout falls; otherwise the world's final
poses are the next true state and the robot re-observes with fresh noise.

Strategies (every one gets its P(stands) from the same model query type, so
accuracy and Brier are comparable):

- ``centroid`` (the paper's threshold-centroid) and ``argmax``: a placement
  query over the grid;
- ``centre``: the centre of the top face;
- ``com``: the static centre-of-mass correction: the position on the top face
  that maximises the smallest static margin (:mod:`stackcause.equilibrium`) of the
  believed tower with the block added, i.e. the combined COM above every
  interface as central as possible;
- ``random``: a uniformly random position of the block's centre on the top face.

The baselines' P(stands) is a placement query with the one explicit candidate
(``candidates``), sampled to the cap with the same common random numbers. Every
placement query's belief is conditioned on the observed tower standing unless
``given_standing`` is off (coordinator/evidence.py).

Stability prediction (``predict_towers``): towers drawn like the episodes' but
with the static margin uniform in ``predict_margin_m`` (below zero they
topple), observed with the sensor noise; the model's P(stands | z0, do(NULL))
(a stability query) against one world rollout of the true tower, beside the
static rule on the observation.

Pure parts (episode draws, observation, execution poses, baseline choices,
metrics) are separate from the loop that talks to the model and the world
(:func:`run_evaluation`) and from the report (:func:`write_report`).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from stackcause import equilibrium, geometry, stats
from stackcause.conditioning import MAX_POSITION_TOLERANCE_M, MAX_TILT_TOLERANCE_DEG, Tolerances, condition_observation
from stackcause.noise import ActuationNoise, SensorNoise, uniforms
from stackcause.physics import BlockBody, PhysicsBackend, Scene, SimSettings
from stackcause.tower import Block, Tower, parse_tower

from .placement import CandidateGrid, PlacementRequest
from .requests import MAX_SEED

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
        if self.episodes < 1 or self.place < 1:
            raise ValueError("episodes and place must be at least 1")
        unknown = [s for s in self.strategies if s not in STRATEGIES]
        if unknown:
            raise ValueError(f"unknown strategy {unknown[0]!r} (known: {', '.join(STRATEGIES)})")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["blocks"] = list(self.blocks)
        d["strategies"] = list(self.strategies)
        d["margin_m"] = list(self.margin_m) if self.margin_m is not None else None
        d["predict_margin_m"] = list(self.predict_margin_m)
        return d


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


def support_grid(observed: Tower, block: Block) -> CandidateGrid:
    """The placement query's frame over the top face (support, centre, yaw, half extents)."""
    return CandidateGrid.build(PlacementRequest(tower=observed, block=block, grid=1))


def _frame_xy(g: CandidateGrid, uv: np.ndarray) -> np.ndarray:
    c, s = math.cos(g.frame_yaw), math.sin(g.frame_yaw)
    uv = np.atleast_2d(uv)
    return g.centre[None, :] + uv[:, :1] * np.array([[c, s]]) + uv[:, 1:] * np.array([[-s, c]])


def com_margins(observed: Tower, block: Block, uv: np.ndarray) -> np.ndarray:
    """The static margin (smallest over interfaces) of the believed tower with the block at each (u, v).

    Equal to :func:`stackcause.equilibrium.static_margin` of the tower with the block added, aligned with the
    support and resting on its top face, but vectorised: the interfaces below the support keep their contact
    regions and only their load's COM moves (the new block's mass at p); the new block's own margin is the
    distance of p inside its footprint's overlap with the top face. Towers with bridges: -inf.
    """
    g = support_grid(observed, block)
    uv = np.atleast_2d(np.asarray(uv, dtype=float))
    p = _frame_xy(g, uv)
    sup = equilibrium.supports(observed)
    if any(len(s) != 1 for s in sup):
        return np.full(len(uv), -np.inf)
    poses, sizes, masses = observed.poses, observed.sizes, observed.masses
    corners = geometry.footprint_corners(poses[:, :2], geometry.footprint_axes(sizes, poses[:, 3:7]))
    above: list[set[int]] = [{i} for i in range(observed.n_blocks)]
    for i in reversed(range(observed.n_blocks)):
        if sup[i][0] is not None:
            above[sup[i][0]] |= above[i]  # type: ignore[index]
    chain, j = set(), g.support
    while j is not None:
        chain.add(j)
        j = sup[j][0]
    m = block.mass_kg
    margin = np.full(len(uv), np.inf)
    for i in range(observed.n_blocks):
        load = sorted(above[i])
        mass = masses[load].sum()
        com = np.average(poses[load, :2], axis=0, weights=masses[load])
        s = sup[i][0]
        region = corners[i] if s is None else geometry.polygon_clip(corners[i], corners[s])
        pts = (mass * com[None, :] + m * p) / (mass + m) if i in chain else np.broadcast_to(com, (len(uv), 2))
        margin = np.minimum(margin, geometry.signed_distance_inside(np.ascontiguousarray(pts), region))
    q = geometry.apply_yaw(np.array(block.orientation_xyzw), np.array(g.frame_yaw))
    axes = geometry.footprint_axes(np.array(block.size_m), q)
    c, s_ = math.cos(g.frame_yaw), math.sin(g.frame_yaw)
    u_hat, v_hat = np.array([c, s_]), np.array([-s_, c])
    bu = float(np.abs(axes @ u_hat).sum())
    bv = float(np.abs(axes @ v_hat).sum())
    hu, hv = g.half_extents
    own = np.minimum.reduce([np.full(len(uv), bu), hu - np.abs(uv[:, 0]), np.full(len(uv), bv), hv - np.abs(uv[:, 1])])
    return np.minimum(margin, own)


def com_choice(observed: Tower, block: Block, resolution: int = 41, refine: int = 2) -> tuple[float, float]:
    """The static centre-of-mass correction: (u, v) on the top face maximising the smallest static margin.

    The margin is the static rule's (:func:`com_margins`): the combined COM of the blocks above each interface
    inside its contact region. Grid search over the face, then ``refine`` finer searches around the best;
    ties: nearest the face centre.
    """
    g = support_grid(observed, block)
    hu, hv = g.half_extents
    centre_uv, span = np.zeros(2), np.array([hu, hv])
    best_uv = np.zeros(2)
    for _ in range(1 + refine):
        us = np.clip(centre_uv[0] + np.linspace(-span[0], span[0], resolution), -hu, hu)
        vs = np.clip(centre_uv[1] + np.linspace(-span[1], span[1], resolution), -hv, hv)
        uv = np.stack(np.meshgrid(us, vs), axis=-1).reshape(-1, 2)
        margins = com_margins(observed, block, uv)
        top = np.flatnonzero(margins >= margins.max() - 1e-12)
        best_uv = uv[top[np.argmin(np.linalg.norm(uv[top], axis=1))]]
        centre_uv, span = best_uv, span * 2.0 / (resolution - 1)
    return float(best_uv[0]), float(best_uv[1])


def placed_at(observed: Tower, block: Block, uv: tuple[float, float]) -> Tower:
    """The believed tower with the block at (u, v) on the top face, aligned with the support, resting on it."""
    g = support_grid(observed, block)
    q = geometry.apply_yaw(np.array(block.orientation_xyzw), np.array(g.frame_yaw))
    xy = _frame_xy(g, np.array(uv))[0]
    top = observed.poses[g.support, 2] + float(geometry.half_height(observed.sizes[g.support], observed.poses[g.support, 3:7]))
    z = top + float(geometry.half_height(np.array(block.size_m), q))
    return observed.with_block(block.with_pose(np.array([xy[0], xy[1], z, *q])))


def random_choice(cfg: EvalConfig, observed: Tower, block: Block, e: int, t: int) -> tuple[float, float]:
    """A uniformly random position of the block's centre on the top face (stream keyed by episode and step)."""
    g = support_grid(observed, block)
    a = _u(cfg, RANDOM_STREAM, e * STEP_STRIDE + t, 2)
    hu, hv = g.half_extents
    return float((2 * a[0] - 1) * hu), float((2 * a[1] - 1) * hv)


# --- metrics (pure) -------------------------------------------------------------------


def brier_score(p: Sequence[float], stood: Sequence[bool]) -> float:
    p_arr, y = np.asarray(p, dtype=float), np.asarray(stood, dtype=float)
    return float(np.mean((p_arr - y) ** 2)) if len(p_arr) else float("nan")


def accuracy(p: Sequence[float], stood: Sequence[bool]) -> float:
    """Share of steps where "stands iff P >= 0.5" matched what happened."""
    p_arr, y = np.asarray(p, dtype=float), np.asarray(stood, dtype=bool)
    return float(np.mean((p_arr >= 0.5) == y)) if len(p_arr) else float("nan")


def calibration(p: Sequence[float], stood: Sequence[bool], bins: int = CALIBRATION_BINS) -> list[dict[str, Any]]:
    """Equal-width bins of P over [0, 1] (the last one closed): count, mean P, observed frequency of standing."""
    p_arr, y = np.asarray(p, dtype=float), np.asarray(stood, dtype=float)
    which = np.minimum((p_arr * bins).astype(int), bins - 1)
    out = []
    for b in range(bins):
        sel = which == b
        n = int(sel.sum())
        out.append({
            "lo": b / bins, "hi": (b + 1) / bins, "count": n,
            "mean_p": float(p_arr[sel].mean()) if n else None,
            "stood_rate": float(y[sel].mean()) if n else None,
        })
    return out


def metrics(episodes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Metrics of one strategy's episode records (see :func:`run_episode`)."""
    steps = [s for ep in episodes for s in ep["steps"]]
    p = [s["p_stable"] for s in steps]
    y = [s["stood"] for s in steps]
    rollouts = [s["rollouts"] for s in steps]
    times = [s["decision_s"] for s in steps]
    completed = sum(bool(ep["completed"]) for ep in episodes)
    right = sum((pi >= 0.5) == bool(yi) for pi, yi in zip(p, y))
    return {
        "episodes": len(episodes),
        "placements": len(steps),
        "task_success": float(np.mean([ep["completed"] for ep in episodes])) if episodes else float("nan"),
        "task_success_ci": list(stats.wilson_interval(completed, len(episodes))),
        "placement_success": float(np.mean(y)) if y else float("nan"),
        "placement_success_ci": list(stats.wilson_interval(int(sum(map(bool, y))), len(y))),
        "accuracy": accuracy(p, y),
        "accuracy_ci": list(stats.wilson_interval(right, len(y))),
        "brier": brier_score(p, y),
        "mean_p": float(np.mean(p)) if p else float("nan"),
        "calibration": calibration(p, y),
        "rollouts": int(sum(rollouts)),
        "rollouts_per_decision": float(np.mean(rollouts)) if rollouts else float("nan"),
        "seconds_per_decision": float(np.mean(times)) if times else float("nan"),
    }


def prediction_metrics(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stability prediction: the model's P(stands) and the static rule on the observation against the world."""
    p = [r["p_stable"] for r in records]
    y = [r["stood"] for r in records]
    rule = [1.0 if r["static_rule_stands"] else 0.0 for r in records]
    model_right = [(pi >= 0.5) == bool(yi) for pi, yi in zip(p, y)]
    rule_right = [(ri >= 0.5) == bool(yi) for ri, yi in zip(rule, y)]
    wins = sum(a and not b for a, b in zip(model_right, rule_right))
    losses = sum(b and not a for a, b in zip(model_right, rule_right))
    rollouts = [r["rollouts"] for r in records]
    return {
        "towers": len(records),
        "stood": int(sum(map(bool, y))),
        "accuracy": accuracy(p, y),
        "accuracy_ci": list(stats.wilson_interval(int(sum(model_right)), len(y))),
        "brier": brier_score(p, y),
        "mean_p": float(np.mean(p)) if p else float("nan"),
        "calibration": calibration(p, y),
        "static_rule_accuracy": accuracy(rule, y),
        "static_rule_accuracy_ci": list(stats.wilson_interval(int(sum(rule_right)), len(y))),
        "static_rule_brier": brier_score(rule, y),
        "model_vs_static_rule": {"only_model_right": wins, "only_rule_right": losses,
                                 "p_value": sign_test_p(wins, losses)},
        "rollouts_per_prediction": float(np.mean(rollouts)) if rollouts else float("nan"),
        "seconds_per_prediction": float(np.mean([r["decision_s"] for r in records])) if records else float("nan"),
    }


def sign_test_p(wins: int, losses: int) -> float:
    """Exact two-sided sign test (McNemar's exact test) of wins against losses, ties dropped."""
    n = wins + losses
    if n == 0:
        return 1.0
    k = min(wins, losses)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return float(min(1.0, 2 * tail))


def paired_comparison(a: Sequence[dict[str, Any]], b: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Task success of strategy a against b on the same episodes: episodes only a completed (wins), only b
    completed (losses), and the exact sign test's two-sided p-value of that split."""
    done_b = {ep["episode"]: bool(ep["completed"]) for ep in b}
    pairs = [(bool(ep["completed"]), done_b[ep["episode"]]) for ep in a if ep["episode"] in done_b]
    wins = sum(x and not y for x, y in pairs)
    losses = sum(y and not x for x, y in pairs)
    return {"episodes": len(pairs), "wins": wins, "losses": losses, "ties": len(pairs) - wins - losses,
            "p_value": sign_test_p(wins, losses)}


def comparisons(records: dict[str, Sequence[dict[str, Any]]], reference: str = "centroid") -> dict[str, Any]:
    """The reference strategy (the paper's threshold-centroid) paired against every other strategy."""
    if reference not in records:
        return {}
    return {s: paired_comparison(records[reference], records[s]) for s in records if s != reference}


# --- the loop (model through a client, world in-process) --------------------------------------------


class Model(Protocol):
    def placement(self, tower: Any, block: Any, **kw: Any) -> dict[str, Any]: ...

    def stability(self, tower: Any, **kw: Any) -> dict[str, Any]: ...


@dataclass
class World:
    """The world: one in-process backend, every rollout it ran counted."""

    backend: PhysicsBackend
    settings: SimSettings = field(default_factory=lambda: SimSettings(record_final_poses=True))
    rollouts: int = 0

    @property
    def name(self) -> str:
        return self.backend.name

    def run(self, tower: Tower, poses: np.ndarray, extra: Block | None = None) -> tuple[bool, np.ndarray, float]:
        bodies = tower.scene.bodies + ((BlockBody(extra.name, extra.size_m, extra.mass_kg, extra.friction),) if extra else ())
        out = self.backend.simulate(Scene(bodies), np.asarray(poses, dtype=float)[None], self.settings)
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


def decide(cfg: EvalConfig, model: Model, strategy: str, observed: Tower, block: Block, e: int, t: int) -> dict[str, Any]:
    """Ask the model for the strategy's placement and its P(stands); returns the placement answer."""
    common = dict(
        threshold=cfg.threshold, samples_per_candidate=cfg.samples_per_candidate,
        sensor_sigma_m=cfg.sensor_sigma_m, actuation_sigma_m=cfg.actuation_sigma_m,
        seed=query_seed(cfg, e, t), backend=cfg.model_backend, given_standing=cfg.given_standing,
    )
    block_dict = {k: v for k, v in block.to_dict().items() if k != "position" and k != "orientation"}
    if strategy in GRID_STRATEGIES:
        return model.placement(observed, block_dict, grid=cfg.grid, strategy=strategy, **common)
    if strategy == "centre":
        uv = (0.0, 0.0)
    elif strategy == "com":
        uv = com_choice(observed, block)
    elif strategy == "random":
        uv = random_choice(cfg, observed, block, e, t)
    else:
        raise ValueError(f"unknown strategy {strategy!r}")
    return model.placement(observed, block_dict, grid=1, candidates=[list(uv)], strategy="argmax", impute="none",
                           **common)


def run_episode(cfg: EvalConfig, model: Model, world: World, strategy: str, episode: Episode, start: Tower,
                keep_answers: bool = False) -> dict[str, Any]:
    """One strategy on one episode from the world-settled initial tower ``start``."""
    true_tower = start
    steps: list[dict[str, Any]] = []
    completed = True
    for t, block in enumerate(episode.blocks):
        observed = observe(cfg, true_tower, episode.index, t)
        began = time.monotonic()
        answer = decide(cfg, model, strategy, observed, block, episode.index, t)
        decision_s = time.monotonic() - began
        ch = answer["chosen"]
        wa = actuation_draw(cfg, episode.index, t)
        poses, on_tower = executed_poses(true_tower, block, np.array([ch["x"], ch["y"]]), np.array(ch["orientation"]), wa)
        fell, final, disp = world.run(true_tower, poses, block)
        stood = on_tower and not fell
        step = {
            "step": t,
            "blocks_before": true_tower.n_blocks,
            "block": block.name,
            "commanded": {"x": ch["x"], "y": ch["y"], "yaw": ch["yaw"], "u": ch["u"], "v": ch["v"]},
            "actuation": [float(v) for v in wa],
            "p_stable": float(answer["p_stable"]),
            "ci": [float(v) for v in answer["ci"]],
            "cleared": len(answer["cleared"]) if strategy in GRID_STRATEGIES else None,
            "rollouts": int(answer.get("rollouts_simulated", answer["rollouts"])),  # simulated by the model
            "rollouts_certified": int(answer.get("rollouts_certified", 0)),  # settled by the oracle instead
            "decision_s": decision_s,
            "model_backend": answer.get("backend"),
            "given_standing": answer.get("given_standing"),
            "world_backend": world.name,
            "outcome": "stood" if stood else ("missed" if not on_tower else "fell"),
            "stood": stood,
            "max_displacement_m": disp,
        }
        if keep_answers:
            step["observed"] = observed.to_dict()
            step["answer"] = answer
        steps.append(step)
        if not stood:
            completed = False
            break
        true_tower = handed_on(true_tower.with_block(block).with_poses(final))
    return {"episode": episode.index, "strategy": strategy, "initial_blocks": start.n_blocks,
            "completed": completed, "placed": sum(s["stood"] for s in steps), "steps": steps}


def run_predictions(cfg: EvalConfig, model: Model, world: World,
                    log: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """Stability prediction on ``cfg.predict_towers`` drawn towers: model P(stands | z0) against the world."""
    out = []
    for i in range(cfg.predict_towers):
        tower = draw_tower(cfg, PREDICT_TOWER_STREAM, i, cfg.predict_margin_m)
        fell, _, disp = world.run(tower, tower.poses)
        observed = observe(cfg, tower, i, 0, stream=PREDICT_SENSOR_STREAM)
        began = time.monotonic()
        answer = model.stability(observed, samples=cfg.predict_samples, sensor_sigma_m=cfg.sensor_sigma_m,
                                 seed=int(_u(cfg, PREDICT_QUERY_STREAM, i, 1)[0] * (MAX_SEED - 1)),
                                 backend=cfg.model_backend)
        observed_margin = equilibrium.static_margin(observed)
        out.append({
            "tower": i,
            "blocks": tower.n_blocks,
            "static_margin_m": equilibrium.static_margin(tower),
            "observed_static_margin_m": observed_margin,
            "static_rule_stands": observed_margin is not None and observed_margin > 0,
            "p_stable": float(answer["p_stable"]),
            "ci": [float(v) for v in answer["ci"]],
            "rollouts": int(answer["rollouts"]),
            "decision_s": time.monotonic() - began,
            "stood": not fell,
            "max_displacement_m": disp,
        })
        if log and (i + 1) % 10 == 0:
            log(f"prediction: {i + 1}/{cfg.predict_towers} towers")
    return out


def run_evaluation(cfg: EvalConfig, model: Model, world: World, *, examples: int = 0,
                   log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every strategy on the same episodes. ``examples``: keep full answers of the first episodes."""
    started = time.monotonic()
    predictions = run_predictions(cfg, model, world, log=log)
    records: dict[str, list[dict[str, Any]]] = {s: [] for s in cfg.strategies}
    skipped = []
    initial = []
    for e in range(cfg.episodes):
        episode = draw_episode(cfg, e)
        start = settle_in_world(world, episode)
        initial.append({"episode": e, "blocks": episode.initial.n_blocks, "tower": episode.initial.to_dict(),
                        "place": [b.name for b in episode.blocks], "stood_in_world": start is not None})
        if start is None:
            skipped.append(e)
            continue
        for s in cfg.strategies:
            rec = run_episode(cfg, model, world, s, episode, start, keep_answers=e < examples)
            records[s].append(rec)
            if log:
                last = rec["steps"][-1]
                log(f"episode {e + 1}/{cfg.episodes} {s:8s}: {'completed' if rec['completed'] else 'FAILED'} "
                    f"({rec['placed']}/{cfg.place} placed; last P = {last['p_stable']:.2f}, {last['outcome']})")
    return {
        "config": cfg.to_dict(),
        "world_backend": world.name,
        "world_rollouts": world.rollouts,
        "episodes": initial,
        "skipped_episodes": skipped,
        "metrics": {s: metrics(records[s]) for s in cfg.strategies},
        "comparisons": comparisons(records),
        "records": records,
        "predictions": predictions,
        "prediction_metrics": prediction_metrics(predictions) if predictions else None,
        "elapsed_s": time.monotonic() - started,
    }


def strip_answers(results: dict[str, Any]) -> dict[str, Any]:
    """The results without the full placement answers (for --json)."""
    out = dict(results)
    out["records"] = {
        s: [{**ep, "steps": [{k: v for k, v in st.items() if k not in ("answer", "observed")} for st in ep["steps"]]}
            for ep in eps]
        for s, eps in results["records"].items()
    }
    return out


def format_results(results: dict[str, Any]) -> str:
    cfg = results["config"]
    lines = [
        f"evaluation: {cfg['episodes']} episodes, towers of {cfg['blocks'][0]}..{cfg['blocks'][1]} blocks + {cfg['place']} "
        f"to place (offsets +-{cfg['offset_m'] * 1000:g} mm"
        + (f", static margin {cfg['margin_m'][0] * 1000:g}-{cfg['margin_m'][1] * 1000:g} mm" if cfg.get("margin_m") else "")
        + f"); sensor {cfg['sensor_sigma_m'] * 1000:g} mm, actuation {cfg['actuation_sigma_m'] * 1000:g} mm; "
        f"model {cfg['model_backend']}, world {results['world_backend']}; grid {cfg['grid']}x{cfg['grid']}, cap "
        f"{cfg['samples_per_candidate']}, threshold {cfg['threshold']:g}, seed {cfg['seed']}",
        metrics_table(results["metrics"]),
        *([comparisons_table(results["comparisons"])] if results.get("comparisons") else []),
        *([prediction_line(results)] if results.get("prediction_metrics") else []),
        f"{results['world_rollouts']} world rollouts; {results['elapsed_s']:.1f} s"
        + (f"; skipped episodes (initial tower fell in the world): {results['skipped_episodes']}" if results["skipped_episodes"] else ""),
    ]
    return "\n".join(lines)


def prediction_line(results: dict[str, Any]) -> str:
    m, cfg = results["prediction_metrics"], results["config"]
    lo, hi = m["accuracy_ci"]
    rlo, rhi = m["static_rule_accuracy_ci"]
    return (f"stability prediction on {m['towers']} towers (static margin {cfg['predict_margin_m'][0] * 1000:g}.."
            f"{cfg['predict_margin_m'][1] * 1000:g} mm, {m['stood']} stood in the world): model accuracy "
            f"{m['accuracy']:.2f} [{lo:.2f}, {hi:.2f}], Brier {m['brier']:.3f}; static rule on the observation "
            f"{m['static_rule_accuracy']:.2f} [{rlo:.2f}, {rhi:.2f}], Brier {m['static_rule_brier']:.3f}")


def prediction_table(m: dict[str, Any]) -> str:
    lo, hi = m["accuracy_ci"]
    rlo, rhi = m["static_rule_accuracy_ci"]
    vs = m["model_vs_static_rule"]
    return "\n".join([
        "| predictor | towers (stood) | accuracy [95% CI] | Brier | rollouts/prediction | s/prediction |",
        "|---|---|---|---|---|---|",
        f"| model P(stands \\| z0, do(NULL)) >= 0.5 | {m['towers']} ({m['stood']}) | {m['accuracy']:.2f} [{lo:.2f}, {hi:.2f}] | "
        f"{m['brier']:.3f} | {m['rollouts_per_prediction']:.0f} | {m['seconds_per_prediction']:.2f} |",
        f"| static rule on the observation | {m['towers']} ({m['stood']}) | {m['static_rule_accuracy']:.2f} "
        f"[{rlo:.2f}, {rhi:.2f}] | {m['static_rule_brier']:.3f} | 0 | 0 |",
        "",
        f"Paired: only the model right on {vs['only_model_right']} towers, only the static rule on "
        f"{vs['only_rule_right']} (exact sign test p = {vs['p_value']:.3g}).",
    ])


def metrics_table(m: dict[str, dict[str, Any]]) -> str:
    rows = ["| strategy | task success [95% CI] (episodes) | placement success [95% CI] (placements) | "
            "accuracy [95% CI] | Brier | mean P | rollouts/decision | s/decision |",
            "|---|---|---|---|---|---|---|---|"]

    def ci(v: dict[str, Any], key: str) -> str:
        lo, hi = v.get(key + "_ci", (float("nan"), float("nan")))
        return f"{v[key]:.2f} [{lo:.2f}, {hi:.2f}]"

    for s, v in m.items():
        rows.append(
            f"| {s} | {ci(v, 'task_success')} ({v['episodes']}) | {ci(v, 'placement_success')} ({v['placements']}) | "
            f"{ci(v, 'accuracy')} | {v['brier']:.3f} | {v['mean_p']:.2f} | {v['rollouts_per_decision']:.0f} | "
            f"{v['seconds_per_decision']:.2f} |"
        )
    return "\n".join(rows)


def comparisons_table(c: dict[str, dict[str, Any]], reference: str = "centroid") -> str:
    rows = [f"| {reference} against | episodes | only {reference} completed | only the other completed | "
            "both or neither | sign test p (two-sided) |", "|---|---|---|---|---|---|"]
    for s, v in c.items():
        rows.append(f"| {s} | {v['episodes']} | {v['wins']} | {v['losses']} | {v['ties']} | {v['p_value']:.3g} |")
    return "\n".join(rows)


# --- the report ------------------------------------------------------------------------


def _calibration_plot(plt: Any, curves: dict[str, list[dict[str, Any]]], xlabel: str, title: str, path: Path) -> None:
    """Observed frequency of standing against the bin-mean prediction, one curve per name, counts annotated."""
    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.plot([0, 1], [0, 1], color="grey", linestyle="--", linewidth=1, label="perfect calibration")
    for name, calibration in curves.items():
        bins = [b for b in calibration if b["count"]]
        ax.plot([b["mean_p"] for b in bins], [b["stood_rate"] for b in bins], marker="o", label=name)
        for b in bins:
            ax.annotate(str(b["count"]), (b["mean_p"], b["stood_rate"]), fontsize=6, xytext=(3, -8),
                        textcoords="offset points")
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(f"{xlabel} (bin mean)")
    ax.set_ylabel("observed frequency of standing")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(results: dict[str, Any], out: str | Path, sweep: Sequence[dict[str, Any]] = (),
                 sweep_axis: str = "actuation_sigma_m", examples: int = 2, title: str | None = None,
                 command: str | None = None, prediction_sweep: Sequence[dict[str, Any]] = ()) -> Path:
    """report.md with the metrics table, calibration plot, success-versus-noise plot and example heatmaps.

    ``prediction_sweep``: ``{"sensor_sigma_m", "metrics"}`` of the stability prediction at other sensor sigmas.
    """
    from stackcause.pictures import _pyplot, placement_picture
    from stackcause.tower import parse_tower as _parse

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob("example-*.png"):  # an earlier report's examples, which this one may not have
        stale.unlink()
    (out / "results.json").write_text(json.dumps({"results": strip_answers(results),
                                                  "sweep": [strip_answers(r) for r in sweep],
                                                  "prediction_sweep": list(prediction_sweep)}, indent=1))
    plt = _pyplot()
    cfg = results["config"]
    strategies = list(results["metrics"])

    _calibration_plot(plt, {s: results["metrics"][s]["calibration"] for s in strategies}, "predicted P(stands)",
                      f"calibration, {CALIBRATION_BINS} bins (numbers: placements)", out / "calibration.png")

    pm = results.get("prediction_metrics")
    if pm:
        _calibration_plot(plt, {"model": pm["calibration"]}, "predicted P(tower stands)",
                          f"stability prediction, {CALIBRATION_BINS} bins (numbers: towers)",
                          out / "prediction_calibration.png")
        fig, ax = plt.subplots(figsize=(6, 4))
        preds = results["predictions"]
        xs = np.array([r["static_margin_m"] * 1000 for r in preds])
        ax.scatter(xs, [r["p_stable"] for r in preds], c=["tab:green" if r["stood"] else "tab:red" for r in preds],
                   s=14)
        ax.axvline(0.0, color="grey", linewidth=0.8)
        ax.axhline(0.5, color="grey", linewidth=0.8, linestyle=":")
        ax.set_xlabel("true static margin (mm; below 0 the combined COM is past an edge)")
        ax.set_ylabel("model P(stands)")
        ax.set_title("stability prediction per tower (green: stood in the world, red: fell)", fontsize=10)
        fig.tight_layout()
        fig.savefig(out / "prediction_vs_margin.png", dpi=110)
        plt.close(fig)

    sweep_rows = []
    if sweep:
        fig, ax = plt.subplots(figsize=(6, 4.5))
        xs = [r["config"][sweep_axis] * 1000 for r in sweep]
        for k, s in enumerate(strategies):
            ys = np.array([r["metrics"][s]["task_success"] for r in sweep])
            cis = np.array([r["metrics"][s].get("task_success_ci", (y, y)) for r, y in zip(sweep, ys)])
            dx = (k - (len(strategies) - 1) / 2) * 0.06 * (max(xs) - min(xs) or 1) / max(len(xs), 1)
            yerr = np.clip([ys - cis[:, 0], cis[:, 1] - ys], 0.0, None)  # Wilson ends can round past p
            ax.errorbar(np.array(xs) + dx, ys, yerr=yerr, marker="o", capsize=2,
                        linewidth=1, label=s)
        ax.set_xlabel(f"{sweep_axis.replace('_sigma_m', '')} sigma (mm)")
        ax.set_ylabel("task success (towers completed)")
        ax.set_ylim(-0.02, 1.02)
        counts = sorted({r["metrics"][strategies[0]]["episodes"] for r in sweep})
        ax.set_title(f"success versus noise ({'/'.join(map(str, counts))} episodes per point, 95% Wilson)",
                     fontsize=10)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "success_vs_noise.png", dpi=110)
        plt.close(fig)
        for r in sweep:
            sweep_rows.append((r["config"][sweep_axis], r["metrics"]))

    pictures = []
    for s in [x for x in ("centroid", "argmax") if x in strategies][:1]:
        for ep in results["records"][s]:
            for st in ep["steps"]:
                if "answer" not in st or len(pictures) >= 2 * examples:
                    continue
                name = f"example-e{ep['episode']}-s{st['step']}-{s}.png"
                tower = _parse(st["observed"])
                placement_picture(tower, st["answer"], out / name,
                                  title=f"episode {ep['episode']} step {st['step']} ({s}): world {st['outcome']}")
                pictures.append((ep["episode"], st, name))

    md = [f"# {title or 'stackcause evaluation'}", ""]
    if command:
        md += ["Generated by", "", "```sh", command, "```", ""]
    md += [
        f"- episodes: {cfg['episodes']}, initial towers of {cfg['blocks'][0]}..{cfg['blocks'][1]} blocks "
        f"(5 cm footprint, heights 4.5-5.5 cm, x/y offsets up to {cfg['offset_m'] * 1000:g} mm per level, yaw up to "
        f"{cfg['yaw_offset_rad']:g} rad"
        + (f"; offsets scaled so the static margin is uniform in {cfg['margin_m'][0] * 1000:g}-"
           f"{cfg['margin_m'][1] * 1000:g} mm" if cfg.get("margin_m") else "")
        + f"), {cfg['place']} blocks to place per episode",
        f"- noise: sensor {cfg['sensor_sigma_m'] * 1000:g} mm, actuation {cfg['actuation_sigma_m'] * 1000:g} mm (x and y)",
        f"- model: {cfg['model_backend']} on the farm; world: {results['world_backend']} in-process "
        f"({results['world_rollouts']} world rollouts)",
        f"- placement query: {cfg['grid']}x{cfg['grid']} grid, cap {cfg['samples_per_candidate']} samples per candidate, "
        f"threshold {cfg['threshold']:g}; seed {cfg['seed']}; wall time {results['elapsed_s']:.0f} s",
        "- accuracy: predict *stands* iff P >= 0.5; Brier: mean (P - stood)^2; task success: towers completed; "
        "rollouts and seconds per decision are the model's (the COM baseline's search is in its seconds)",
        "",
        "## Metrics per strategy",
        "",
        metrics_table(results["metrics"]),
        "",
        "Intervals: 95% Wilson score intervals. Every strategy sees the same episodes, so the comparison below "
        "pairs them episode by episode (exact sign test on the episodes where exactly one of the two completed).",
        "",
    ]
    if results.get("comparisons"):
        md += ["## Paired comparison (task success)", "", comparisons_table(results["comparisons"]), ""]
    if pm:
        md += ["## Stability prediction", "",
               f"{pm['towers']} towers of {cfg['blocks'][0]}..{cfg['blocks'][1]} blocks drawn like the episodes' but with "
               f"the static margin uniform in {cfg['predict_margin_m'][0] * 1000:g}..{cfg['predict_margin_m'][1] * 1000:g} "
               f"mm (below zero they topple), observed with the same sensor noise; the model's P(stands | z0, do(NULL)) "
               f"from {cfg['predict_samples']} rollouts against one world rollout of the true tower. The static rule "
               "(stands iff the observed tower's static margin is positive) is what a user without the model would do.",
               "", prediction_table(pm), "",
               "![prediction calibration](prediction_calibration.png) ![prediction versus margin](prediction_vs_margin.png)",
               ""]
        if prediction_sweep:
            rows = sorted([{"sensor_sigma_m": cfg["sensor_sigma_m"], "metrics": pm}, *prediction_sweep],
                          key=lambda r: r["sensor_sigma_m"])
            md += ["The same towers observed with other sensor noise (same model, same world):", "",
                   "| sensor sigma (mm) | model accuracy [95% CI] | model Brier | static rule accuracy [95% CI] | "
                   "static rule Brier |", "|---|---|---|---|---|"]
            for r in rows:
                m = r["metrics"]
                md.append(f"| {r['sensor_sigma_m'] * 1000:g} | {m['accuracy']:.2f} [{m['accuracy_ci'][0]:.2f}, "
                          f"{m['accuracy_ci'][1]:.2f}] | {m['brier']:.3f} | {m['static_rule_accuracy']:.2f} "
                          f"[{m['static_rule_accuracy_ci'][0]:.2f}, {m['static_rule_accuracy_ci'][1]:.2f}] | "
                          f"{m['static_rule_brier']:.3f} |")
            md.append("")
    if results["skipped_episodes"]:
        md += [f"Skipped (the drawn initial tower fell in the world): {results['skipped_episodes']}", ""]
    md += ["## Calibration", "", "![calibration](calibration.png)", ""]
    if sweep_rows:
        md += ["## Success versus noise", "", "![success versus noise](success_vs_noise.png)", "",
               "Task success on episodes 0..N-1 of the same seed (N per point in the second column; a point at the "
               "main run's sigma is the main run), 95% Wilson interval in brackets.", "",
               "| " + sweep_axis + " (mm) | episodes | " + " | ".join(strategies) + " |",
               "|---|---|" + "---|" * len(strategies)]
        for x, m in sweep_rows:
            md.append(f"| {x * 1000:g} | {m[strategies[0]]['episodes']} | " + " | ".join(
                f"{m[s]['task_success']:.2f} [{m[s]['task_success_ci'][0]:.2f}, {m[s]['task_success_ci'][1]:.2f}]"
                for s in strategies) + " |")
        md.append("")
    if pictures:
        md += ["## Example episodes", ""]
        for e, st, name in pictures:
            md += [f"Episode {e}, step {st['step']}: P(stands) = {st['p_stable']:.3f}, "
                   f"{st['rollouts']} rollouts, world: **{st['outcome']}**.", "", f"![{name}]({name})", ""]
    (out / "report.md").write_text("\n".join(md))
    return out / "report.md"
